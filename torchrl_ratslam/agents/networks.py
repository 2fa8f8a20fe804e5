"""Batched Dyna-DSR networks: per agent, one SR MLP per action and one reward model.

Parameters live in two contiguous blocks: ``sr_flat: (B, A, P_sr)`` holds the SR network of every
(agent, action) (``n -> H -> H -> n``, tanh hidden units, linear output) and ``rw_flat: (B, 1, P_rw)``
the reward model of every agent (``"mlp"``: ``n -> H -> H -> 1`` with tanh, as in CoBeL-RL's DSR demos;
``"linear"``: ``R(x) = w . x``, which makes ``Q = psi . w`` exactly Eq. 2.23). Weights use
Glorot-uniform initialisation and biases start at zero (Keras defaults). Every per-layer tensor is a view
into a block, so one Adam step and one soft target update touch two tensors, and the batched matrix
products see ``(B * A)`` stacked matrices without copies. Each block is padded (zeros, never trained)
to a whole number of ``H``-wide rows and starts with the ``(n, H)`` input weights, so the input weights of
every network are rows of one ``(-1, H)`` view of the block tensor: a one-hot input is one
``index_select`` row, with no copy of the weights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from .growth import grow_to


def _glorot(gen: torch.Generator, fan_in: int, fan_out: int, shape: Sequence[int], dtype) -> torch.Tensor:
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    return ((torch.rand(tuple(shape), generator=gen, dtype=torch.float64) * 2 - 1) * limit).to(dtype)


def _grow_generator(seed: int, n_new: int) -> torch.Generator:
    return torch.Generator().manual_seed((int(seed) * 2654435761 + 97 * int(n_new) + 12345) % (2**63))


def _offsets(entries) -> tuple[dict[str, tuple[int, tuple[int, ...]]], int]:
    out, off = {}, 0
    for name, shape in entries:
        out[name] = (off, tuple(shape))
        off += math.prod(shape)
    return out, off


def _round_up(size: int, width: int) -> int:
    return -(-size // width) * width


class SRNetworkLayout:
    """Offsets ``name -> (offset, shape)`` of each layer inside one SR block and one reward block.

    ``sr_size`` / ``rw_size`` are the block lengths, padded to a multiple of ``hidden`` (``sr_rows`` /
    ``rw_rows`` rows of width ``hidden``); ``w1`` sits at offset 0. ``sr_raw_size`` / ``rw_raw_size`` are
    the unpadded lengths (the layout of checkpoints written before the padding; they load).

    Example:
        >>> lay = SRNetworkLayout(50, 64, 4, "mlp")
        >>> lay.sr["w1"], lay.sr_raw_size, lay.sr_size, lay.sr_rows
        ((0, (50, 64)), 10674, 10688, 167)
    """

    def __init__(self, n: int, hidden: int, num_actions: int, reward_model: str) -> None:
        h = hidden
        self.n, self.hidden, self.num_actions, self.reward_model = n, h, num_actions, reward_model
        self.sr, self.sr_raw_size = _offsets(
            [("w1", (n, h)), ("b1", (h,)), ("w2", (h, h)), ("b2", (h,)), ("w3", (h, n)), ("b3", (n,))]
        )
        if reward_model == "mlp":
            self.rw, self.rw_raw_size = _offsets(
                [("w1", (n, h)), ("b1", (h,)), ("w2", (h, h)), ("b2", (h,)), ("w3", (h,)), ("b3", (1,))]
            )
        else:
            self.rw, self.rw_raw_size = _offsets([("w", (n,))])
        self.sr_size = _round_up(self.sr_raw_size, h)
        self.rw_size = _round_up(self.rw_raw_size, h)
        self.sr_rows, self.rw_rows = self.sr_size // h, self.rw_size // h

    def resized(self, n: int) -> SRNetworkLayout:
        return SRNetworkLayout(n, self.hidden, self.num_actions, self.reward_model)


class BatchedSRNetworks(nn.Module):
    """SR networks and reward models of ``B`` agents in two parameter blocks.

    Args:
        n_states: one-hot input size / SR output size (node capacity).
        num_actions: A, one SR network per action.
        hidden: hidden units (64).
        seeds: one seed per agent (Glorot initialisation draws from ``torch.Generator(seed)``).
        reward_model: ``"mlp"`` or ``"linear"``.
        trainable: register the blocks as Parameters (online nets) or buffers (target nets).
        identical_init: all A SR networks of an agent start from the same weights (one Glorot draw, then
            the reward model; CoBeL-RL's ``clone()`` semantics), also for the input rows added by growth.
            ``False``: each action network is drawn separately (the earlier default).
        reward: keep a reward model (``False`` for target networks: their reward model is never read;
            ``rw_flat`` is then ``None`` and a saved ``rw_flat`` is ignored on load).

    Example:
        >>> nets = BatchedSRNetworks(5, seeds=[0, 1])
        >>> nets.sr_nodes(torch.tensor([[0, 3], [1, 1]])).shape   # (B, A, K, n)
        torch.Size([2, 4, 2, 5])
        >>> nets.q_nodes(torch.tensor([[0], [1]])).shape           # (B, K, A)
        torch.Size([2, 1, 4])
        >>> bool((nets.sr_flat[:, 1:] == nets.sr_flat[:, :1]).all())  # identical per-action networks
        True
    """

    def __init__(
        self,
        n_states: int,
        num_actions: int = 4,
        hidden: int = 64,
        *,
        seeds: Sequence[int] = (0,),
        reward_model: str = "mlp",
        trainable: bool = True,
        identical_init: bool = True,
        reward: bool = True,
        dtype=torch.float32,
        device=None,
    ) -> None:
        super().__init__()
        if reward_model not in ("mlp", "linear"):
            raise ValueError(f"reward_model: expected 'mlp' or 'linear', got {reward_model!r}")
        if int(n_states) < 1 or int(hidden) < 1 or int(num_actions) < 1:
            raise ValueError(
                f"n_states/hidden/num_actions: expected >= 1, got {n_states}/{hidden}/{num_actions}"
            )
        self.seeds = [int(s) for s in seeds]
        n, h, a = int(n_states), int(hidden), int(num_actions)
        self.layout = SRNetworkLayout(n, h, a, reward_model)
        self.identical_init = bool(identical_init)
        b = len(self.seeds)
        sr = torch.zeros(b, a, self.layout.sr_size, dtype=dtype)
        rw = torch.zeros(b, 1, self.layout.rw_size, dtype=dtype)
        for bb, seed in enumerate(self.seeds):  # initialisation only, not a hot path
            gen = torch.Generator().manual_seed(seed)
            for aa in range(1 if self.identical_init else a):
                for name, fi, fo in (("w1", n, h), ("w2", h, h), ("w3", h, n)):
                    off, shape = self.layout.sr[name]
                    sr[bb, aa, off : off + math.prod(shape)] = _glorot(gen, fi, fo, shape, dtype).reshape(-1)
            if self.identical_init:
                sr[bb, 1:] = sr[bb, :1]
            entries = (("w1", n, h), ("w2", h, h), ("w3", h, 1)) if reward_model == "mlp" else (("w", n, 1),)
            for name, fi, fo in entries:
                off, shape = self.layout.rw[name]
                rw[bb, 0, off : off + math.prod(shape)] = _glorot(gen, fi, fo, shape, dtype).reshape(-1)
        self.trainable = bool(trainable)
        self.has_reward = bool(reward)
        self._set_blocks(sr.to(device), rw.to(device) if self.has_reward else None)

    def _set_blocks(self, sr: torch.Tensor, rw: torch.Tensor | None) -> None:
        if self.trainable:
            self.sr_flat = nn.Parameter(sr)
            if rw is None:
                self.register_parameter("rw_flat", None)
            else:
                self.rw_flat = nn.Parameter(rw)
        else:
            if "sr_flat" not in self._buffers:
                self.register_buffer("sr_flat", sr)
                self.register_buffer("rw_flat", rw)
            else:
                self.sr_flat = sr
                self.rw_flat = rw
        self._view_cache = None

    # ------------------------------------------------------------------ views
    @property
    def n_states(self) -> int:
        return self.layout.n

    @property
    def num_actions(self) -> int:
        return self.layout.num_actions

    @property
    def n_agents(self) -> int:
        return self.sr_flat.shape[0]

    def blocks(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.sr_flat, self.rw_flat

    def views(
        self, sr_flat: torch.Tensor | None = None, rw_flat: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Per-layer views: ``sr_*`` with shape (B, A, ...), ``rw_*`` with shape (B, ...).

        Without arguments: cached views of the detached blocks (no gradient tracking).
        """
        if sr_flat is None:
            rw = self.rw_flat
            key = (
                id(self.sr_flat),
                self.sr_flat.data_ptr(),
                tuple(self.sr_flat.shape),
                None if rw is None else rw.data_ptr(),
            )
            cache = self._view_cache
            if cache is None or cache[0] != key:
                cache = (key, self._make_views(self.sr_flat.detach(), None if rw is None else rw.detach()))
                self._view_cache = cache
            return cache[1]
        return self._make_views(sr_flat, rw_flat)

    def _make_views(self, sr: torch.Tensor, rw: torch.Tensor | None) -> dict[str, torch.Tensor]:
        b, a, h = sr.shape[0], self.num_actions, self.layout.hidden
        # (B * A * sr_rows, H) and (B * rw_rows, H): row g * sr_rows + s is w1[s] of network g
        out = {"sr_rows": sr.view(-1, h)}
        for name, (off, shape) in self.layout.sr.items():
            out["sr_" + name] = sr[:, :, off : off + math.prod(shape)].view(b, a, *shape)
        if rw is not None:  # networks without a reward model (targets) have only the sr_* views
            out["rw_rows"] = rw.view(-1, h)
            for name, (off, shape) in self.layout.rw.items():
                out["rw_" + name] = rw[:, 0, off : off + math.prod(shape)].view(b, *shape)
        return out

    # ------------------------------------------------------------------ maths
    def _row_base(self, b: int, device) -> torch.Tensor:
        """(B, A, 1): row of ``w1[0]`` of every network in the ``sr_rows`` view (cached)."""
        key = (b, self.num_actions, self.layout.sr_rows, device)
        cache = getattr(self, "_row_base_cache", None)
        if cache is None or cache[0] != key:
            base = torch.arange(b * self.num_actions, device=device) * self.layout.sr_rows
            cache = (key, base.view(b, self.num_actions, 1))
            self._row_base_cache = cache
        return cache[1]

    def sr_nodes(self, node: torch.Tensor, p: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """SR of one-hot nodes through every action network: node (B, K) -> psi (B, A, K, n)."""
        p = self.views() if p is None else p
        b, k = node.shape
        a, n, h = self.num_actions, self.n_states, self.layout.hidden
        rows = (self._row_base(b, node.device) + node[:, None, :]).reshape(-1)  # (B*A*K,)
        x = torch.index_select(p["sr_rows"], 0, rows).view(b * a, k, h) + p["sr_b1"].reshape(b * a, 1, h)
        x = torch.tanh(x)
        x = torch.tanh(torch.baddbmm(p["sr_b2"].reshape(b * a, 1, h), x, p["sr_w2"].reshape(b * a, h, h)))
        out = torch.baddbmm(p["sr_b3"].reshape(b * a, 1, n), x, p["sr_w3"].reshape(b * a, h, n))
        return out.view(b, a, k, n)

    def reward_features(self, x: torch.Tensor, p: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Reward model on feature vectors: x (B, ..., n) -> (B, ...)."""
        p = self.views() if p is None else p
        b, n = x.shape[0], x.shape[-1]
        flat_x = x.reshape(b, -1, n)
        if self.layout.reward_model == "linear":
            out = torch.bmm(flat_x, p["rw_w"].unsqueeze(-1)).squeeze(-1)
        else:
            h = torch.tanh(torch.baddbmm(p["rw_b1"].unsqueeze(1), flat_x, p["rw_w1"]))
            h = torch.tanh(torch.baddbmm(p["rw_b2"].unsqueeze(1), h, p["rw_w2"]))
            out = torch.bmm(h, p["rw_w3"].unsqueeze(-1)).squeeze(-1) + p["rw_b3"]
        return out.reshape(x.shape[:-1])

    def reward_nodes(self, node: torch.Tensor, p: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Reward model on one-hot nodes: node (B, K) -> (B, K)."""
        p = self.views() if p is None else p
        b, k = node.shape
        if self.layout.reward_model == "linear":
            return torch.gather(p["rw_w"], 1, node)
        rows = (torch.arange(b, device=node.device).view(b, 1) * self.layout.rw_rows + node).reshape(-1)
        h_dim = self.layout.hidden
        x = torch.index_select(p["rw_rows"], 0, rows).view(b, k, h_dim)
        h = torch.tanh(x + p["rw_b1"].unsqueeze(1))
        h = torch.tanh(torch.baddbmm(p["rw_b2"].unsqueeze(1), h, p["rw_w2"]))
        return torch.bmm(h, p["rw_w3"].unsqueeze(-1)).squeeze(-1) + p["rw_b3"]

    def q_nodes(self, node: torch.Tensor, p: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Q(s, a) = R(psi_a(s)): node (B, K) -> (B, K, A)."""
        p = self.views() if p is None else p
        return self.reward_features(self.sr_nodes(node, p), p).transpose(1, 2)

    # ------------------------------------------------------------------ growth
    def grown_blocks(
        self, sr: torch.Tensor, rw: torch.Tensor | None, n_new: int, *, fill_new: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Copies of the blocks laid out for ``n_new`` states (``rw=None`` gives ``None`` back).

        Old weights keep their values. With ``fill_new``: new SR input rows and new reward-MLP input rows
        get Glorot values (drawn from the agent's seed and ``n_new``; one draw shared by the A action
        networks with ``identical_init``); new SR output columns and new linear-reward weights start at
        zero, so every old state's SR, reward and Q are unchanged. Without ``fill_new`` every new entry
        is zero (Adam moments).
        """
        old, new = self.layout, self.layout.resized(n_new)
        b, h, n0 = sr.shape[0], old.hidden, old.n
        gens = [_grow_generator(s, n_new) for s in self.seeds] if fill_new else None
        out = []
        for block, lay_old, lay_new, size_new, glorot_names in (
            (sr, old.sr, new.sr, new.sr_size, ("w1",)),
            (rw, old.rw, new.rw, new.rw_size, ("w1",)),
        ):
            if block is None:
                out.append(None)
                continue
            g = block.shape[1]
            g_draw = 1 if self.identical_init else g
            dst_block = block.new_zeros(b, g, size_new)
            for name, (off, shape) in lay_old.items():
                off_new, shape_new = lay_new[name]
                dst = block[:, :, off : off + math.prod(shape)].reshape(b, g, *shape)
                for axis, size in enumerate(shape_new):  # the state dimensions: new entries zero
                    dst = grow_to(dst, 2 + axis, size)
                if fill_new and name in glorot_names:
                    for bb, gen in enumerate(gens):  # growth events are rare; not a hot path
                        vals = _glorot(gen, n_new, h, (g_draw, n_new - n0, h), block.dtype)
                        dst[bb, :, n0:] = vals.to(block.device)  # (1, ...) broadcasts over the A nets
                dst_block[:, :, off_new : off_new + math.prod(shape_new)] = dst.reshape(b, g, -1)
            out.append(dst_block)
        return out[0], out[1]

    @torch.no_grad()
    def grow(self, n_new: int) -> None:
        """Enlarge to ``n_new`` states, keeping every learned value (see :meth:`grown_blocks`)."""
        if n_new <= self.n_states:
            return
        rw = None if self.rw_flat is None else self.rw_flat.detach()
        sr, rw = self.grown_blocks(self.sr_flat.detach(), rw, n_new, fill_new=True)
        self.layout = self.layout.resized(n_new)
        self._set_blocks(sr, rw)

    def _saved_layout(self, state_dict, key: str) -> SRNetworkLayout | None:
        if key not in state_dict:
            return None
        size = state_dict[key].shape[-1]
        h = self.layout.hidden
        guess = int((size - h * h - 2 * h) // (2 * h + 1))  # raw sr size = 2 n h + h^2 + 2 h + n
        for n in range(max(1, guess - 1), guess + 2):
            lay = self.layout.resized(n)
            if size in (lay.sr_size, lay.sr_raw_size):
                return lay
        raise ValueError(f"{key}: saved block of size {size} matches no state count for hidden={h}")

    def saved_state_count(self, state_dict, prefix: str) -> int | None:
        """Node capacity of a saved state dict (None if it has no SR block)."""
        lay = self._saved_layout(state_dict, prefix + "sr_flat")
        return None if lay is None else lay.n

    def pad_saved_blocks(self, state_dict, sr_keys: Sequence[str], rw_keys: Sequence[str]) -> None:
        """Pad blocks saved in the unpadded layout (checkpoints of earlier versions) in ``state_dict``."""
        lay = self._saved_layout(state_dict, sr_keys[0])
        if lay is None:
            return
        sizes = ((sr_keys, lay.sr_raw_size, lay.sr_size), (rw_keys, lay.rw_raw_size, lay.rw_size))
        for keys, raw, size in sizes:
            for key in keys:
                t = state_dict.get(key)
                if t is not None and t.shape[-1] == raw and raw != size:
                    state_dict[key] = torch.nn.functional.pad(t, (0, size - raw))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        if self.rw_flat is None:  # checkpoints that still hold the (never read) target reward model
            state_dict.pop(prefix + "rw_flat", None)
        self.pad_saved_blocks(state_dict, [prefix + "sr_flat"], [prefix + "rw_flat"])
        n_saved = self.saved_state_count(state_dict, prefix)
        if n_saved is not None and n_saved > self.n_states:
            self.grow(n_saved)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
