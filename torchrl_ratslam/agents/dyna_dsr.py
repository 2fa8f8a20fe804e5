"""Dyna-DSR (deep successor representation with a Dyna memory; CoBeL-RL semantics, docs/agents.md)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from ..backends import resolve_backend
from .base import NodeAgent, agent_seeds
from .networks import BatchedSRNetworks
from .optim import BlockAdam
from .sr_kernels import ReplayIndex, grouped_sr_grads, reward_grads, sr_targets
from .sr_numba import KernelViews, q_numba, replay_numba

#: targets at terminal transitions (with ``ignore_terminal=False``): ``phi(s)`` / CoBeL-RL's
#: ``phi(s) + gamma phi(s')``
TERMINAL_TARGETS = ("phi", "cobel")


class DynaDSRLoss(LossModule):
    """SR and reward-model losses of Dyna-DSR for B agents at once.

    For a sampled ``(s, a, r, s')``: target ``y = phi(s) + gamma psi_target[a*](s')`` with
    ``a* = argmax_a' R(psi_target[a'](s'))`` (no bootstrap at terminal transitions only when
    ``ignore_terminal=False``: then ``y = phi(s)`` there, or ``phi(s) + gamma phi(s')`` with
    ``terminal_target="cobel"``, as CoBeL-RL 3.0.1 computes it); the SR loss of each action network is
    the MSE over the samples of that action (Keras ``train_on_batch`` per network); the reward model's
    loss is the MSE of ``R(phi(s'))`` against ``r``. Losses are summed over agents, so gradients stay per
    agent.

    Args:
        networks: online :class:`BatchedSRNetworks` (trainable). target: target networks.
        gamma: discount. ignore_terminal: bootstrap at terminal transitions too (CoBeL-RL default True).
        follow_up_state: use ``phi(s')`` instead of ``phi(s)`` in the target (CoBeL-RL's option).
        terminal_target: ``"phi"`` (default) or ``"cobel"``: the target at a terminal transition when
            ``ignore_terminal=False`` (see above; with ``follow_up_state`` both give ``phi(s')``).

    Example:
        >>> nets = BatchedSRNetworks(4, seeds=[0]); tgt = BatchedSRNetworks(4, seeds=[0], trainable=False)
        >>> loss = DynaDSRLoss(nets, tgt, gamma=0.9)
        >>> td = TensorDict({"node": torch.tensor([0, 1]), "action": torch.tensor([0, 2]),
        ...                  "next": {"node": torch.tensor([1, 2]), "reward": torch.zeros(2, 1),
        ...                           "terminated": torch.zeros(2, 1, dtype=torch.bool)}}, [2])
        >>> sorted(loss(td).keys())
        ['loss_reward', 'loss_sr']
    """

    def __init__(
        self,
        networks: BatchedSRNetworks,
        target: BatchedSRNetworks,
        *,
        gamma: float = 0.9,
        ignore_terminal: bool = True,
        follow_up_state: bool = False,
        terminal_target: str = "phi",
    ) -> None:
        super().__init__()
        if not 0.0 <= float(gamma) < 1.0:
            raise ValueError(f"gamma: expected in [0, 1), got {gamma}")
        if terminal_target not in TERMINAL_TARGETS:
            raise ValueError(
                f"terminal_target: expected one of {list(TERMINAL_TARGETS)}, got {terminal_target!r}"
            )
        self.networks = networks
        self.target = target
        self.gamma = float(gamma)
        self.ignore_terminal = bool(ignore_terminal)
        self.follow_up_state = bool(follow_up_state)
        self.terminal_target = terminal_target

    def _index(self, node: torch.Tensor) -> ReplayIndex:
        if not hasattr(self, "_index_cache"):
            self._index_cache = {}
        return ReplayIndex.of(self.networks, node.shape[1], node.device, self._index_cache)

    @torch.no_grad()
    def targets(self, node, next_node, terminal) -> torch.Tensor:
        """SR targets (B, K, n) for (B, K) transitions."""
        return sr_targets(
            self.networks,
            self.target,
            node,
            next_node,
            terminal,
            gamma=self.gamma,
            ignore_terminal=self.ignore_terminal,
            follow_up_state=self.follow_up_state,
            terminal_target=self.terminal_target,
            index=self._index(node),
        )

    def per_agent_losses(self, params: dict[str, torch.Tensor], node, action, reward, next_node, terminal):
        """(loss_sr (B,), loss_reward (B,), counts (B, A)) with the given parameter views."""
        nets = self.networks
        y = self.targets(node, next_node, terminal)  # (B, K, n)
        psi = nets.sr_nodes(node, params)  # (B, A, K, n)
        onehot = torch.nn.functional.one_hot(action, nets.num_actions).to(psi.dtype)  # (B, K, A)
        counts = onehot.sum(1)  # (B, A)
        sq = (psi - y.unsqueeze(1)).pow(2).mean(-1)  # (B, A, K)
        per_action = (sq * onehot.transpose(1, 2)).sum(-1) / counts.clamp(min=1)
        loss_sr = per_action.sum(-1)
        pred_r = nets.reward_nodes(next_node, params)  # (B, K)
        loss_rw = (pred_r - reward.to(pred_r.dtype)).pow(2).mean(-1)
        return loss_sr, loss_rw, counts

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        node = tensordict.get("node")
        lead = node.shape
        b = self.networks.n_agents

        def bk(x):
            return x.reshape(b, -1)

        action = tensordict.get("action")
        if action.shape == lead + (self.networks.num_actions,):
            action = action.float().argmax(-1)
        loss_sr, loss_rw, _ = self.per_agent_losses(
            self.networks.views(*self.networks.blocks()),
            bk(node.long()),
            bk(action.long()),
            bk(tensordict.get(("next", "reward")).reshape(lead)),
            bk(tensordict.get(("next", "node")).long()),
            bk(tensordict.get(("next", "terminated")).reshape(lead).bool()),
        )
        return TensorDict({"loss_sr": loss_sr.sum(), "loss_reward": loss_rw.sum()}, [])

    def gradient_blocks(self) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Preallocated gradient blocks ``(g_sr (B, A, P_sr), g_rw (B, 1, P_rw), per-layer views)``,
        rebuilt when the networks grow or change dtype/device; the padding entries stay zero."""
        nets = self.networks
        cache = getattr(self, "_grad_cache", None)
        key = (tuple(nets.sr_flat.shape), tuple(nets.rw_flat.shape), nets.sr_flat.dtype, nets.sr_flat.device)
        if cache is None or cache[0] != key:
            g_sr, g_rw = torch.zeros_like(nets.sr_flat.detach()), torch.zeros_like(nets.rw_flat.detach())
            cache = (key, g_sr, g_rw, nets.views(g_sr, g_rw))
            self._grad_cache = cache
        return cache[1], cache[2], cache[3]

    @torch.no_grad()
    def gradients(self, node, action, reward, next_node, terminal, max_group: int | None = None):
        """Fast path (hand-written backward, :mod:`~torchrl_ratslam.agents.sr_kernels`): ``(loss_sr (B,),
        loss_reward (B,), grad_sr (B, A, P_sr), grad_rw (B, 1, P_rw), active_sr (B, A))``;
        ``active_sr[b, a]`` is False when no sample of action ``a`` was drawn. The gradient blocks are
        reused by the next call. ``max_group``: fixed per-network group size (default: the largest group
        on CPU, ``K`` elsewhere so that no host sync is needed)."""
        nets = self.networks
        g_sr, g_rw, views = self.gradient_blocks()
        if max_group is None and node.device.type != "cpu":
            max_group = node.shape[1]
        idx = self._index(node)
        y = self.targets(node, next_node, terminal)
        loss_sr, counts = grouped_sr_grads(nets, views, node, action, y, max_group, idx)
        loss_rw = reward_grads(nets, views, next_node, reward, idx)
        return loss_sr, loss_rw, g_sr, g_rw, counts > 0


class DynaDSR(NodeAgent):
    """Dyna-DSR agent (docs/agents.md): one SR network per action (online + target, initialised
    identically), a reward model on ``phi(s')``, ``Q(s, a) = R(psi_a(s))``, soft target update ``tau``
    after every replay, Adam (Keras form) on the MSE losses.

    Args:
        n_states: initial node capacity (input/output size; grows by doubling, keeping what was learned).
        batch_size: ``()`` or ``(B,)`` independent agents in one tensor program.
        seed: int (agent b gets ``seed + b``) or one seed per agent; drives the Glorot initialisation.
        gamma, lr, tau, hidden, reward_model, ignore_terminal, follow_up_state, terminal_target: see
            :class:`DynaDSRLoss`.
        adam_eps: Adam's epsilon (default 1e-7, Keras's, which the thesis used; CoBeL-RL's torch backend
            uses torch's 1e-8).
        identical_init: the A action networks start from one Glorot draw (default; CoBeL-RL's ``clone()``
            semantics). ``False``: drawn one after the other (the earlier default, same numbers as then).
        dtype: float32 or float64 (the thesis's networks ran in float64).
        backend: ``"auto"`` (default), ``"numba"`` or ``"torch"``, as everywhere in the package
            (:mod:`torchrl_ratslam.backends`): ``"numba"`` replays through the compiled CPU kernel
            (:mod:`~torchrl_ratslam.agents.sr_numba`, same numbers as the torch path) and raises where it
            cannot run; ``"auto"`` uses it on the CPU unless ``TORCHRL_RATSLAM_BACKEND=torch``, in float64
            only up to 4 agents (above that the torch path is faster). The kernel splits the agents over
            ``torch.get_num_threads()`` threads (results do not depend on it).

    The target networks have no reward model (the targets rank ``a*`` with the online one); checkpoints
    written when they had one still load.

    Example:
        >>> agent = DynaDSR(6, seed=0)
        >>> agent.q_values(torch.tensor(2)).shape
        torch.Size([4])
        >>> agent.learn(torch.tensor([[0, 1]]), torch.tensor([[0, 0]]), torch.tensor([[0.0, 1.0]]),
        ...             torch.tensor([[1, 2]]), torch.tensor([[False, False]]))["loss_sr"].shape
        torch.Size([1])
        >>> cobel = DynaDSR(6, ignore_terminal=False, terminal_target="cobel", adam_eps=1e-8)
    """

    def __init__(
        self,
        n_states: int,
        *,
        seed: int | Sequence[int] = 0,
        gamma: float = 0.9,
        lr: float = 1e-3,
        tau: float = 0.01,
        hidden: int = 64,
        reward_model: str = "mlp",
        ignore_terminal: bool = True,
        follow_up_state: bool = False,
        terminal_target: str = "phi",
        adam_eps: float = 1e-7,
        identical_init: bool = True,
        dtype=torch.float32,
        backend: str = "auto",
        **kwargs,
    ) -> None:
        super().__init__(n_states, **kwargs)
        if not 0.0 < float(tau) <= 1.0:
            raise ValueError(f"tau: expected in (0, 1], got {tau}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        if not float(adam_eps) > 0.0:
            raise ValueError(f"adam_eps: expected > 0, got {adam_eps}")
        self.seeds = agent_seeds(seed, self.batch_size)
        self.tau = float(tau)
        self.backend = resolve_backend(backend, self.device, "DynaDSR")
        if backend == "auto" and dtype == torch.float64 and self.n_agents > 4:
            self.backend = "torch"  # the kernel's float64 tanh is libm's scalar one: torch is faster here
        self.use_numba = self.backend == "numba"
        self.kernel_views = KernelViews()  # the numpy views the numba kernels work on
        common = dict(
            seeds=self.seeds,
            reward_model=reward_model,
            identical_init=identical_init,
            dtype=dtype,
            device=self.device,
        )
        self.networks = BatchedSRNetworks(n_states, self.num_actions, hidden, **common)
        self.target_networks = BatchedSRNetworks(
            n_states, self.num_actions, hidden, trainable=False, reward=False, **common
        )
        self.loss_module = DynaDSRLoss(
            self.networks,
            self.target_networks,
            gamma=gamma,
            ignore_terminal=ignore_terminal,
            follow_up_state=follow_up_state,
            terminal_target=terminal_target,
        )
        self.optimizer_sr = BlockAdam(
            tuple(self.networks.sr_flat.shape), lr=lr, eps=adam_eps, dtype=dtype, device=self.device
        )
        self.optimizer_reward = BlockAdam(
            tuple(self.networks.rw_flat.shape), lr=lr, eps=adam_eps, dtype=dtype, device=self.device
        )

    @property
    def n_states(self) -> int:
        return self.networks.n_states

    def _grow(self, n_new: int) -> None:
        nets = self.networks
        sr_m, rw_m = nets.grown_blocks(
            self.optimizer_sr.exp_avg, self.optimizer_reward.exp_avg, n_new, fill_new=False
        )
        sr_v, rw_v = nets.grown_blocks(
            self.optimizer_sr.exp_avg_sq, self.optimizer_reward.exp_avg_sq, n_new, fill_new=False
        )
        self.optimizer_sr.exp_avg, self.optimizer_sr.exp_avg_sq = sr_m, sr_v
        self.optimizer_reward.exp_avg, self.optimizer_reward.exp_avg_sq = rw_m, rw_v
        nets.grow(n_new)
        self.target_networks.grow(n_new)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        state_dict.pop(prefix + "target_networks.rw_flat", None)  # earlier checkpoints: never read
        blocks = ("networks.", "target_networks.", "optimizer_sr.exp_avg", "optimizer_sr.exp_avg_sq")
        sr_keys = [prefix + k + ("sr_flat" if k.endswith(".") else "") for k in blocks]
        rw_keys = [prefix + "networks.rw_flat"] + [
            prefix + "optimizer_reward." + k for k in ("exp_avg", "exp_avg_sq")
        ]
        self.networks.pad_saved_blocks(state_dict, sr_keys, rw_keys)  # checkpoints without padding
        n_saved = self.networks.saved_state_count(state_dict, prefix + "networks.")
        if n_saved is not None and n_saved > self.n_states:
            self._grow(n_saved)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _q(self, node: torch.Tensor) -> torch.Tensor:
        if self.use_numba and node.device.type == "cpu":
            return q_numba(self, node)
        return self.networks.q_nodes(node)

    def _q_active(self, node: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        if self.use_numba and node.device.type == "cpu":
            return q_numba(self, node, active)  # the inactive agents are not computed
        return super()._q_active(node, active)

    @torch.no_grad()
    def learn(self, node, action, reward, next_node, terminal, active=None):
        """One replay update from (B, K) transitions (online step, then soft target update).

        ``node``, ``action``, ``reward``, ``next_node``, ``terminal``: ``(B, K)`` (``B = 1`` for one
        unbatched agent); ``action`` in ``[0, num_actions)`` (else ``ValueError``, on both paths).
        ``active (B,)``: agents with False are left unchanged and report NaN losses (the compiled path
        does not compute them at all)."""
        node, action, reward, next_node, terminal = self._check_transitions(
            node, action, reward, next_node, terminal
        )
        act = None if active is None else self._active(active)
        all_active = act is None or bool(act.all())
        if self.use_numba and node.device.type == "cpu":
            loss_sr, loss_rw = replay_numba(
                self, node, action, reward, next_node, terminal,
                None if all_active else act, threads=min(torch.get_num_threads(), max(1, self.n_agents // 4)),
            )  # fmt: skip
            return {"loss_sr": loss_sr, "loss_reward": loss_rw}
        loss_sr, loss_rw, g_sr, g_rw, groups = self.loss_module.gradients(
            node, action, reward, next_node, terminal
        )
        nets, tgt = self.networks, self.target_networks
        sr, rw = nets.sr_flat.detach(), nets.rw_flat.detach()
        BlockAdam.step_many(
            (self.optimizer_sr, self.optimizer_reward),
            (sr, rw),
            (g_sr, g_rw),
            (groups if all_active else groups & act[:, None], None if all_active else act[:, None]),
        )
        if all_active:
            tgt.sr_flat.lerp_(sr, self.tau)
        else:
            tgt.sr_flat.lerp_(sr, (self.tau * act.to(sr.dtype)).view(-1, 1, 1))
            nan = torch.full_like(loss_sr, math.nan)
            loss_sr, loss_rw = torch.where(act, loss_sr, nan), torch.where(act, loss_rw, nan)
        return {"loss_sr": loss_sr, "loss_reward": loss_rw}

    # ------------------------------------------------------------------ read-outs
    def _squeeze(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.batch_size else x[0]

    @torch.no_grad()
    def sr_matrix(self, action: int | None = None, *, target: bool = False) -> torch.Tensor:
        """Deep SR rows of every node: (*batch_size, A, n, n), or (*batch_size, n, n) for one action."""
        nets = self.target_networks if target else self.networks
        nodes = torch.arange(self.n_states, device=self.device).expand(self.n_agents, -1)
        psi = nets.sr_nodes(nodes)  # (B, A, n, n)
        return self._squeeze(psi if action is None else psi[:, int(action)])

    @torch.no_grad()
    def greedy_sr_matrix(self) -> torch.Tensor:
        """SR rows along the greedy action of each node (thesis Fig. 33): (*batch_size, n, n)."""
        nodes = torch.arange(self.n_states, device=self.device).expand(self.n_agents, -1)
        psi = self.networks.sr_nodes(nodes)
        best = self.networks.reward_features(psi).argmax(1)  # (B, n)
        rows = psi.gather(1, best[:, None, :, None].expand(-1, 1, -1, psi.shape[-1])).squeeze(1)
        return self._squeeze(rows)

    @torch.no_grad()
    def q_table(self) -> torch.Tensor:
        """Q(s, a) = R(psi_a(s)) for every node: (*batch_size, n, A)."""
        nodes = torch.arange(self.n_states, device=self.device).expand(self.n_agents, -1)
        return self._squeeze(self.networks.q_nodes(nodes))

    @torch.no_grad()
    def state_values(self) -> torch.Tensor:
        """V(s) = max_a Q(s, a): (*batch_size, n)."""
        return self.q_table().amax(-1)

    @torch.no_grad()
    def reward_vector(self) -> torch.Tensor:
        """Reward model on each one-hot node, R(phi(s)): (*batch_size, n)."""
        nodes = torch.arange(self.n_states, device=self.device).expand(self.n_agents, -1)
        return self._squeeze(self.networks.reward_nodes(nodes))
