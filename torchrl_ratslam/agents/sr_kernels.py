"""Hand-written forward/backward of one Dyna-DSR replay for ``B`` agents (the fast path of
:meth:`~torchrl_ratslam.agents.DynaDSRLoss.gradients`; the autograd path of ``DynaDSRLoss.forward`` is the
reference it is tested against).

Notation: ``B`` agents, ``A`` actions, ``G = B * A`` SR networks, ``K`` samples per agent, ``n`` states,
``H`` hidden units. The SR networks are ``n -> H -> H -> n`` MLPs with tanh hidden units on one-hot
inputs, so their first layer is a row look-up (``index_select`` on the ``(-1, H)`` row view of the block,
see :mod:`torchrl_ratslam.agents.networks`).

* :func:`sr_targets`: the ``A`` target networks on ``s'`` as one batched product over all ``G``
  networks, the reward model on all ``A * K`` SR rows, ``a* = argmax``, ``y = phi + gamma psi[a*]``.
* :func:`grouped_sr_grads`: each sample goes through *its own* action's network only. Samples are
  scattered into fixed-size groups ``(G, M, .)`` (``M`` = the largest group of the replay); padding rows
  carry zero loss weight, so they contribute exact zeros to every gradient. Gradients are written straight
  into the ``(B, A, P)`` gradient block.
* :func:`reward_grads`: the reward model on ``phi(s')`` against ``r`` (MSE), gradients into ``(B, 1, P)``.

Example:
    >>> from torchrl_ratslam.agents import BatchedSRNetworks
    >>> nets = BatchedSRNetworks(5, seeds=[0, 1])
    >>> tgt = BatchedSRNetworks(5, seeds=[0, 1], trainable=False)
    >>> node, nxt = torch.tensor([[0, 1], [2, 3]]), torch.tensor([[1, 2], [3, 4]])
    >>> y = sr_targets(nets, tgt, node, nxt, None, gamma=0.9)
    >>> y.shape
    torch.Size([2, 2, 5])
    >>> grads = nets.views(torch.zeros_like(nets.sr_flat.detach()), torch.zeros_like(nets.rw_flat.detach()))
    >>> loss, counts = grouped_sr_grads(nets, grads, node, torch.tensor([[0, 0], [1, 3]]), y)
    >>> counts.tolist()
    [[2, 0, 0, 0], [0, 1, 0, 1]]
"""

from __future__ import annotations

import torch

_tanh_backward = torch.ops.aten.tanh_backward


class ReplayIndex:
    """Constant index tensors of one replay shape ``(B, A, K)`` and network layout, built once and reused
    by every replay of that shape (fewer small ops per step).

    Example:
        >>> from torchrl_ratslam.agents import BatchedSRNetworks
        >>> nets = BatchedSRNetworks(5, hidden=4, seeds=[0, 1])  # 69 parameters -> 18 rows of 4
        >>> idx = ReplayIndex.of(nets, k=3, device=torch.device("cpu"))
        >>> idx.sr_base.tolist()  # first row of each network's input weights in the (-1, H) row view
        [[0, 18, 36, 54], [72, 90, 108, 126]]
    """

    def __init__(self, nets, k: int, device, dtype) -> None:
        lay = nets.layout
        b, a, n = nets.n_agents, nets.num_actions, lay.n
        self.key = (b, a, k, n, lay.sr_rows, lay.rw_rows, device, dtype)

        def ar(m):
            return torch.arange(m, device=device)

        self.sr_base = (ar(b * a) * lay.sr_rows).view(b, a)  # (B, A)
        self.pick = ar(b).view(b, 1) * (a * k) + ar(k)  # (B, K): row (b * A + a*) * K + k is pick + a* K
        self.phi = ar(b * k).view(b, k) * n  # (B, K): flat (b, k, s) index into (B, K, n) is phi + s
        self.rw_base = ar(b).view(b, 1) * lay.rw_rows  # (B, 1)
        self.group = ar(b).view(b, 1) * a  # (B, 1)
        self.actions = ar(a)
        self.ones = torch.ones(b * k, dtype=dtype, device=device)
        self._pad_base: dict[int, torch.Tensor] = {}

    def pad_base(self, m: int) -> torch.Tensor:
        """(G * m,) first input-weight row of the network of each padded group row."""
        out = self._pad_base.get(m)
        if out is None:
            out = self._pad_base[m] = self.sr_base.reshape(-1).repeat_interleave(m)
        return out

    @staticmethod
    def of(nets, k: int, device, cache: dict | None = None) -> ReplayIndex:
        """The index of ``nets`` for K samples, reused from ``cache`` (a dict) when the shape matches."""
        lay, dtype = nets.layout, nets.sr_flat.dtype
        key = (nets.n_agents, nets.num_actions, k, lay.n, lay.sr_rows, lay.rw_rows, device, dtype)
        if cache is not None and key in cache:
            return cache[key]
        idx = ReplayIndex(nets, k, device, dtype)
        if cache is not None:
            if len(cache) > 8:
                cache.clear()
            cache[key] = idx
        return idx


def _reward_on_features(nets, x: torch.Tensor) -> torch.Tensor:
    """Online reward model on feature rows: x (B, R, n) -> (B, R)."""
    p = nets.views()
    if nets.layout.reward_model == "linear":
        return torch.bmm(x, p["rw_w"].unsqueeze(-1)).squeeze(-1)
    h = torch.baddbmm(p["rw_b1"].unsqueeze(1), x, p["rw_w1"]).tanh_()
    h = torch.baddbmm(p["rw_b2"].unsqueeze(1), h, p["rw_w2"]).tanh_()
    return torch.baddbmm(p["rw_b3"].unsqueeze(1), h, p["rw_w3"].unsqueeze(-1)).view(x.shape[0], x.shape[1])


@torch.no_grad()
def sr_targets(
    nets,
    target,
    node: torch.Tensor,
    next_node: torch.Tensor,
    terminal: torch.Tensor | None,
    *,
    gamma: float,
    ignore_terminal: bool = True,
    follow_up_state: bool = False,
    terminal_target: str = "phi",
    index: ReplayIndex | None = None,
) -> torch.Tensor:
    """SR targets ``y = phi + gamma psi_target[a*](s')`` with ``a* = argmax_a' R(psi_target[a'](s'))``.

    nets: online :class:`BatchedSRNetworks` (its reward model ranks the actions); target: target networks.
    node, next_node: (B, K) int64; terminal: (B, K) bool (used only when ``ignore_terminal=False``: the
    target of a terminal transition is ``phi``, or ``phi(s) + gamma phi(s')`` with
    ``terminal_target="cobel"`` and ``follow_up_state=False``, CoBeL-RL 3.0.1's).
    Returns y: (B, K, n). Ties in ``argmax`` go to the first action.
    """
    b, k = node.shape
    a, n, h = target.num_actions, target.n_states, target.layout.hidden
    g = b * a
    idx = index if index is not None else ReplayIndex.of(nets, k, node.device)
    p = target.views()
    rows = (idx.sr_base.unsqueeze(-1) + next_node.unsqueeze(1)).view(-1)  # (G*K,)
    x = torch.index_select(p["sr_rows"], 0, rows).view(g, k, h).add_(p["sr_b1"].reshape(g, 1, h)).tanh_()
    x = torch.baddbmm(p["sr_b2"].reshape(g, 1, h), x, p["sr_w2"].reshape(g, h, h)).tanh_()
    psi = torch.baddbmm(p["sr_b3"].reshape(g, 1, n), x, p["sr_w3"].reshape(g, h, n))  # (G, K, n)
    values = _reward_on_features(nets, psi.view(b, a * k, n)).view(b, a, k)
    pick = torch.add(idx.pick, values.argmax(1), alpha=k).view(-1)  # (B*K,) rows of a* in psi
    y = torch.index_select(psi.view(g * k, n), 0, pick).view(b, k, n).mul_(gamma)
    if not ignore_terminal:
        y.mul_((~terminal).to(y.dtype).unsqueeze(-1))
        if terminal_target == "cobel" and not follow_up_state:
            y.view(-1).index_add_(0, (idx.phi + next_node).view(-1), terminal.to(y.dtype).view(-1) * gamma)
    feat = next_node if follow_up_state else node
    y.view(-1).index_add_(0, (idx.phi + feat).view(-1), idx.ones)
    return y


def group_slots(action: torch.Tensor, num_actions: int, max_group: int | None = None, index=None):
    """Slots of the samples in fixed-size per-network groups.

    action: (B, K) int64 -> ``(slot (B * K,) int64, counts (B, A) int64, M)``: sample ``(b, k)`` of
    action ``a`` goes to row ``slot`` of a ``(B * A * M)`` layout, i.e. group ``b * A + a``, position =
    its rank among the samples of that group. ``M`` = the largest group (``max_group`` if given, >= it).

    Example:
        >>> slot, counts, m = group_slots(torch.tensor([[2, 0, 2]]), 3)
        >>> slot.tolist(), counts.tolist(), m
        ([4, 0, 5], [[1, 0, 2]], 2)
    """
    b, k = action.shape
    dev = action.device
    actions = index.actions if index is not None else torch.arange(num_actions, device=dev)
    group = index.group if index is not None else torch.arange(b, device=dev).view(b, 1) * num_actions
    cum = (action.unsqueeze(-1) == actions).cumsum(1)  # (B, K, A): running count per action
    counts = cum[:, -1]
    m = max(int(counts.max().item()), 1) if max_group is None else int(max_group)
    rank = cum.gather(2, action.unsqueeze(-1)).view(b, k)  # 1-based rank within the group
    return torch.add(rank, group + action, alpha=m).sub_(1).view(-1), counts, m


def grouped_sr_grads(
    nets,
    grads: dict[str, torch.Tensor],
    node: torch.Tensor,
    action: torch.Tensor,
    y: torch.Tensor,
    max_group: int | None = None,
    index: ReplayIndex | None = None,
):
    """Loss and gradients of the online SR networks, each sample through its own action's network.

    nets: online :class:`BatchedSRNetworks`; grads: ``nets.views(g_sr, g_rw)`` of the gradient blocks
    (the ``sr_*`` parts are overwritten); node, action: (B, K); y: (B, K, n) targets.
    The loss of network ``(b, a)`` is the MSE over its samples and the ``n`` outputs (zero without
    samples); ``max_group``: fixed group size (default: the largest group, one host sync).
    Returns ``(loss_sr (B,), counts (B, A))``.
    """
    b, k = node.shape
    a, n, h = nets.num_actions, nets.n_states, nets.layout.hidden
    g = b * a
    idx = index if index is not None else ReplayIndex.of(nets, k, node.device)
    p = nets.views()
    dev, dt = node.device, y.dtype
    slot, counts, m = group_slots(action, a, max_group, idx)
    scale = counts.clamp(min=1).to(dt).reciprocal_().mul_(2.0 / n)  # (B, A): d MSE / d out = scale diff
    w_row = torch.zeros(g * m, dtype=dt, device=dev).index_copy_(0, slot, scale.gather(1, action).view(-1))
    node_pad = torch.zeros(g * m, dtype=node.dtype, device=dev).index_copy_(0, slot, node.view(-1))
    rows = idx.pad_base(m) + node_pad  # padding rows read node 0 of their network (weight 0)
    y_pad = torch.zeros(g * m, n, dtype=dt, device=dev).index_copy_(0, slot, y.view(b * k, n))
    # forward
    h1 = torch.index_select(p["sr_rows"], 0, rows).view(g, m, h).add_(p["sr_b1"].reshape(g, 1, h)).tanh_()
    w2, w3 = p["sr_w2"].reshape(g, h, h), p["sr_w3"].reshape(g, h, n)
    h2 = torch.baddbmm(p["sr_b2"].reshape(g, 1, h), h1, w2).tanh_()
    diff = torch.baddbmm(p["sr_b3"].reshape(g, 1, n), h2, w3).sub_(y_pad.view(g, m, n))  # (G, M, n)
    w_row = w_row.view(g, m, 1)
    loss = diff.square().mul_(w_row).view(b, -1).sum(-1).mul_(0.5)
    d_out = diff.mul_(w_row)
    # backward, straight into the gradient block
    torch.bmm(h2.transpose(1, 2), d_out, out=grads["sr_w3"].view(g, h, n))
    torch.sum(d_out, 1, out=grads["sr_b3"].view(g, n))
    d_z2 = _tanh_backward(torch.bmm(d_out, w3.transpose(1, 2)), h2)
    torch.bmm(h1.transpose(1, 2), d_z2, out=grads["sr_w2"].view(g, h, h))
    torch.sum(d_z2, 1, out=grads["sr_b2"].view(g, h))
    d_z1 = _tanh_backward(torch.bmm(d_z2, w2.transpose(1, 2)), h1)
    torch.sum(d_z1, 1, out=grads["sr_b1"].view(g, h))
    grads["sr_w1"].zero_()
    grads["sr_rows"].index_add_(0, rows, d_z1.view(g * m, h))  # padding rows add exact zeros
    return loss, counts


def reward_grads(
    nets,
    grads: dict[str, torch.Tensor],
    next_node: torch.Tensor,
    reward: torch.Tensor,
    index: ReplayIndex | None = None,
):
    """MSE of the reward model ``R(phi(s'))`` against ``r`` and its gradients (``rw_*`` parts of
    ``grads`` are overwritten). next_node: (B, K) int64; reward: (B, K). Returns loss_reward (B,)."""
    b, k = next_node.shape
    h = nets.layout.hidden
    p = nets.views()
    r = reward.to(nets.sr_flat.dtype)
    if nets.layout.reward_model == "linear":
        diff = torch.gather(p["rw_w"], 1, next_node).sub_(r)  # (B, K)
        grads["rw_w"].zero_()
        grads["rw_w"].scatter_add_(1, next_node, diff * (2.0 / k))
        return diff.square_().mean(-1)
    idx = index if index is not None else ReplayIndex.of(nets, k, next_node.device)
    rows = (idx.rw_base + next_node).view(-1)
    h1 = torch.index_select(p["rw_rows"], 0, rows).view(b, k, h).add_(p["rw_b1"].unsqueeze(1)).tanh_()
    h2 = torch.baddbmm(p["rw_b2"].unsqueeze(1), h1, p["rw_w2"]).tanh_()
    w3 = p["rw_w3"].unsqueeze(-1)  # (B, H, 1)
    diff = torch.baddbmm(p["rw_b3"].unsqueeze(1), h2, w3).sub_(r.unsqueeze(-1))  # (B, K, 1)
    loss = diff.square().mean((1, 2))
    d_out = diff.mul_(2.0 / k)  # (B, K, 1)
    torch.bmm(h2.transpose(1, 2), d_out, out=grads["rw_w3"].unsqueeze(-1))
    torch.sum(d_out, 1, out=grads["rw_b3"])
    d_z2 = _tanh_backward(d_out * w3.transpose(1, 2), h2)  # (B, K, H)
    torch.bmm(h1.transpose(1, 2), d_z2, out=grads["rw_w2"])
    torch.sum(d_z2, 1, out=grads["rw_b2"])
    d_z1 = _tanh_backward(torch.bmm(d_z2, p["rw_w2"].transpose(1, 2)), h1)
    torch.sum(d_z1, 1, out=grads["rw_b1"])
    grads["rw_w1"].zero_()
    grads["rw_rows"].index_add_(0, rows, d_z1.view(b * k, h))
    return loss
