"""The (state, action) table memory of docs/agents.md, and its replay-buffer face.

:class:`TransitionTable` keeps, for every agent ``b``, node ``s`` and action ``a``, the latest next node,
terminal flag and a running reward (``R <- R + rate (r - R)``, rate 0.9). Unvisited pairs are self-loops
with reward 0. Batches are drawn uniformly over all pairs of the states known so far
(``num_states * num_actions`` pairs, per agent, ``num_states`` = highest node index seen + 1, or the env's
``num_nodes`` when larger), not over a fixed capacity. ``replay_states="all"`` samples over all
``max_nodes * num_actions`` pairs from the first replay instead, and ``unvisited_terminal=True`` flags
unvisited pairs as terminal: both as CoBeL-RL 3.0.1's ``DynaQMemory``.

:class:`TransitionTableStorage`, :class:`TransitionTableWriter` and :class:`KnownPairSampler` plug the
table into :class:`torchrl.data.TensorDictReplayBuffer`; :func:`make_table_buffer` builds that buffer and
:func:`make_fifo_buffer` the plain FIFO alternative on a :class:`torchrl.data.LazyTensorStorage`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.writers import Writer

from .growth import grow_to, grown_capacity, self_loops
from .rng import BatchedRNG

#: what replays sample over: the pairs of the states known so far, or of all ``max_nodes`` states
REPLAY_STATES = ("known", "all")

#: keys a transition tensordict carries (collector layout)
NODE_KEY = "node"
ACTION_KEY = "action"
NEXT_NODE_KEY = ("next", "node")
NUM_NODES_KEY = ("next", "num_nodes")
REWARD_KEY = ("next", "reward")
TERMINATED_KEY = ("next", "terminated")
DONE_KEY = ("next", "done")
WRITE_MASK_KEY = "write_mask"


def as_batch_size(batch_size: int | Sequence[int] | torch.Size) -> torch.Size:
    """Agent batch size: ``()`` (one agent, unbatched tensors) or ``(B,)``."""
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    bs = torch.Size(batch_size)
    if len(bs) > 1 or (len(bs) == 1 and bs[0] < 1):
        raise ValueError(f"batch_size: expected () or (B,) with B >= 1, got {tuple(bs)}")
    return bs


def action_index(action: torch.Tensor, num_actions: int, lead_shape: torch.Size) -> torch.Tensor:
    """Categorical int64 ``lead_shape`` from a categorical ``lead_shape`` (or ``lead_shape + (1,)``) or a
    one-hot ``lead_shape + (A,)`` action."""
    lead_shape = torch.Size(lead_shape)
    if action.shape == lead_shape + (num_actions,) and num_actions > 1:
        return action.to(torch.float32).argmax(-1)
    if action.shape == lead_shape + (1,):
        action = action.squeeze(-1)
    if action.shape != lead_shape:
        raise ValueError(
            f"action: expected shape {tuple(lead_shape)} (categorical) or "
            f"{tuple(lead_shape) + (num_actions,)} (one-hot), got {tuple(action.shape)}"
        )
    return action.long()


class TransitionTable(nn.Module):
    """Per-agent ``(max_nodes, num_actions)`` table of latest next node, terminal flag and reward.

    Args:
        max_nodes: initial node capacity (grows by doubling when a larger node index arrives).
        num_actions: actions per node (4: right, up, left, down).
        batch_size: ``()`` for one agent or ``(B,)`` for B independent agents.
        reward_rate: running-average rate of the stored reward (CoBeL-RL: 0.9).
        grow: allow growing past ``max_nodes`` (else a larger node raises ``ValueError``).
        replay_states: ``"known"`` (default): replays sample the pairs of the states known so far
            (``num_states``: highest node index seen + 1, or the env's ``num_nodes`` when larger; on
            RatSLAM's graph, numbered in discovery order, these are the visited nodes). ``"all"``: the
            pairs of at least ``max_nodes`` states from the first replay (set ``max_nodes`` to the env's
            state count; CoBeL-RL's memory samples all states x actions).
        unvisited_terminal: unvisited pairs carry ``terminal=True`` (CoBeL-RL's memory stores
            ``1 - end_trial`` with 0 as the initial value, so its unvisited pairs count as terminal); only
            matters with ``ignore_terminal=False``. Default ``False``.
        device: where the table lives.

    Buffers (``B = 1`` when ``batch_size == ()``): ``next_node (B, n, A)`` int64, ``reward (B, n, A)``,
    ``terminal (B, n, A)`` bool, ``visited (B, n, A)`` bool, ``num_states (B,)`` int64.

    Example:
        >>> table = TransitionTable(max_nodes=4)
        >>> _ = table.write(node=torch.tensor([0]), action=torch.tensor([0]), reward=torch.tensor([1.0]),
        ...             next_node=torch.tensor([1]), terminal=torch.tensor([False]))
        >>> table.next_node[0, 0].tolist(), round(table.reward[0, 0, 0].item(), 2)
        ([1, 0, 0, 0], 0.9)
        >>> table.replay_pairs().tolist(), TransitionTable(4, replay_states="all").replay_pairs().tolist()
        ([8], [16])
    """

    def __init__(
        self,
        max_nodes: int = 64,
        num_actions: int = 4,
        *,
        batch_size=(),
        reward_rate: float = 0.9,
        grow: bool = True,
        replay_states: str = "known",
        unvisited_terminal: bool = False,
        device=None,
    ) -> None:
        super().__init__()
        if int(max_nodes) < 1:
            raise ValueError(f"max_nodes: expected >= 1, got {max_nodes}")
        if replay_states not in REPLAY_STATES:
            raise ValueError(f"replay_states: expected one of {list(REPLAY_STATES)}, got {replay_states!r}")
        if int(num_actions) < 1:
            raise ValueError(f"num_actions: expected >= 1, got {num_actions}")
        if not 0.0 < float(reward_rate) <= 1.0:
            raise ValueError(f"reward_rate: expected in (0, 1], got {reward_rate}")
        self.batch_size = as_batch_size(batch_size)
        self.num_actions = int(num_actions)
        self.reward_rate = float(reward_rate)
        self.allow_grow = bool(grow)
        self.replay_states = replay_states
        self.unvisited_terminal = bool(unvisited_terminal)
        b = self.batch_size[0] if self.batch_size else 1
        n, a = int(max_nodes), self.num_actions
        #: states sampled at least (``replay_states="all"``: ``max_nodes``; ``"known"``: 1)
        self.min_replay_states = n if replay_states == "all" else 1
        self.register_buffer("next_node", self_loops(0, n, b, a, device))
        self.register_buffer("reward", torch.zeros(b, n, a, device=device))
        self.register_buffer(
            "terminal", torch.full((b, n, a), self.unvisited_terminal, dtype=torch.bool, device=device)
        )
        self.register_buffer("visited", torch.zeros(b, n, a, dtype=torch.bool, device=device))
        self.register_buffer("num_states", torch.zeros(b, dtype=torch.int64, device=device))

    # ------------------------------------------------------------------ shape helpers
    @property
    def n_agents(self) -> int:
        return self.next_node.shape[0]

    @property
    def capacity(self) -> int:
        return self.next_node.shape[1]

    def _agent_major(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """(*batch, T...) -> (B, T) flattening extra trailing dims."""
        if self.batch_size:
            if x.ndim < 1 or x.shape[0] != self.batch_size[0]:
                raise ValueError(
                    f"{name}: expected leading dim {self.batch_size[0]} (agents), got shape {tuple(x.shape)}"
                )
            return x.reshape(x.shape[0], -1)
        return x.reshape(1, -1)

    # ------------------------------------------------------------------ growth
    def grow(self, new_capacity: int) -> None:
        """Enlarge the node capacity to ``new_capacity`` (new pairs are unvisited self-loops)."""
        n_old, n_new = self.capacity, int(new_capacity)
        if n_new <= n_old:
            return
        if not self.allow_grow:
            raise ValueError(f"node index needs capacity {n_new} > max_nodes {n_old} and grow=False")
        loops = self_loops(n_old, n_new, self.n_agents, self.num_actions, self.next_node.device)
        self.next_node = torch.cat([self.next_node, loops], 1)
        self.reward = grow_to(self.reward, 1, n_new)
        self.terminal = grow_to(self.terminal, 1, n_new, self.unvisited_terminal)
        self.visited = grow_to(self.visited, 1, n_new, False)

    def ensure_capacity(self, max_index: int) -> None:
        """Grow so that node ``max_index`` fits (:func:`~torchrl_ratslam.agents.growth.grown_capacity`)."""
        self.grow(grown_capacity(self.capacity, max_index + 1))

    # ------------------------------------------------------------------ writing
    def write(
        self,
        node: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_node: torch.Tensor,
        terminal: torch.Tensor,
        num_nodes: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Store transitions; tensors have shape ``(*batch_size, T)`` or ``(*batch_size,)``.

        ``action`` is categorical; ``reward``/``terminal`` may carry a trailing singleton dim. ``active``
        ``(*batch_size,)`` bool skips agents. Returns the flat pair indices ``s * A + a``, shape (B, T).
        Steps within T are applied in order (a repeated pair keeps the latest next node).
        """
        s = self._agent_major(node.long(), "node")
        t = s.shape[1]
        a = self._agent_major(action.long(), "action")
        s2 = self._agent_major(next_node.long(), "next_node")
        r = self._agent_major(reward.to(self.reward.dtype), "reward")
        term = self._agent_major(terminal.bool(), "terminal")
        for name, x in (("action", a), ("next_node", s2), ("reward", r), ("terminal", term)):
            if x.shape != s.shape:
                raise ValueError(
                    f"{name}: expected {t} entries per agent like node, got shape {tuple(x.shape)}"
                )
        known = torch.maximum(s, s2).amax(1) + 1  # (B,)
        if num_nodes is not None:
            known = torch.maximum(known, self._agent_major(num_nodes.long(), "num_nodes").amax(1))
        lo_a, hi_a = torch.aminmax(a)
        lo_a, hi_a, lo_s, hi = torch.stack([lo_a, hi_a, torch.minimum(s, s2).min(), known.max()]).tolist()
        if lo_a < 0 or hi_a >= self.num_actions:
            raise ValueError(f"action: expected values in [0, {self.num_actions}), got {a.unique().tolist()}")
        if lo_s < 0:
            raise ValueError("node/next_node: node indices must be >= 0")
        act = None if active is None else self._agent_major(active.bool(), "active").reshape(-1)
        self.ensure_capacity(int(hi) - 1)
        base = self._agent_base()
        rv, nv, tv, vv = (x.view(-1) for x in (self.reward, self.next_node, self.terminal, self.visited))
        for k in range(t):  # time steps are sequential writes, agents are vectorised
            f = torch.add(base, s[:, k], alpha=self.num_actions).add_(a[:, k])  # (B,) flat (b, s, a)
            old_r = rv.index_select(0, f)
            new_r = old_r + self.reward_rate * (r[:, k] - old_r)
            if act is None:
                rv.index_copy_(0, f, new_r)
                nv.index_copy_(0, f, s2[:, k])
                tv.index_copy_(0, f, term[:, k])
                vv.index_fill_(0, f, True)
            else:
                rv.index_copy_(0, f, torch.where(act, new_r, old_r))
                nv.index_copy_(0, f, torch.where(act, s2[:, k], nv.index_select(0, f)))
                tv.index_copy_(0, f, torch.where(act, term[:, k], tv.index_select(0, f)))
                vv.index_copy_(0, f, vv.index_select(0, f) | act)
        if act is None:
            torch.maximum(self.num_states, known, out=self.num_states)
        else:
            self.num_states.copy_(torch.where(act, torch.maximum(self.num_states, known), self.num_states))
        return s * self.num_actions + a

    def _agent_base(self) -> torch.Tensor:
        """(B,) offset of agent b's table in the flattened (B * n * A) buffers (cached per capacity)."""
        key = (self.n_agents, self.capacity, self.num_actions, self.next_node.device)
        cache = getattr(self, "_base_cache", None)
        if cache is None or cache[0] != key:
            step = self.capacity * self.num_actions
            cache = (key, torch.arange(self.n_agents, device=self.next_node.device) * step)
            self._base_cache = cache
        return cache[1]

    def write_tensordict(self, data: TensorDictBase) -> torch.Tensor:
        """Store a collector tensordict: ``node``, ``action``, ``("next", "node")``, ``("next", "reward")``,
        ``("next", "terminated")`` (or ``done``), optional ``("next", "num_nodes")`` and ``write_mask``."""
        node = data.get(NODE_KEY)
        action = action_index(data.get(ACTION_KEY), self.num_actions, node.shape)
        term = data.get(TERMINATED_KEY, None)
        if term is None:
            term = data.get(DONE_KEY)
        reward = data.get(REWARD_KEY)
        num_nodes = data.get(NUM_NODES_KEY, None)
        mask = data.get(WRITE_MASK_KEY, None)
        if mask is not None:
            mask = mask.reshape(self.n_agents, -1)[:, 0] if self.batch_size else mask.reshape(-1)[:1]
        return self.write(
            node,
            action,
            reward.reshape(node.shape),
            data.get(NEXT_NODE_KEY),
            term.reshape(node.shape),
            None if num_nodes is None else num_nodes.reshape(node.shape),
            mask,
        )

    # ------------------------------------------------------------------ reading
    def replay_pairs(self) -> torch.Tensor:
        """(B,) number of pairs replays sample from (see ``replay_states``)."""
        return self.num_states.clamp(min=self.min_replay_states) * self.num_actions

    def pair_indices(self, u: torch.Tensor) -> torch.Tensor:
        """u: (B, K) uniforms -> flat pair indices (B, K) uniform over the replayed pairs of each agent
        (the known pairs, or all ``max_nodes`` states' pairs with ``replay_states="all"``)."""
        pairs = self.replay_pairs().to(torch.float64)
        return torch.minimum((u * pairs[:, None]).long(), (pairs[:, None] - 1).long())

    def gather(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """flat pair indices (B, K) -> dict of (B, K) tensors: node, action, next_node, reward, terminal."""
        s = torch.div(flat, self.num_actions, rounding_mode="floor")
        a = flat - s * self.num_actions
        f = (self._agent_base()[:, None] + flat).view(-1)
        shape = flat.shape
        return {
            "node": s,
            "action": a,
            "next_node": self.next_node.view(-1).index_select(0, f).view(shape),
            "reward": self.reward.view(-1).index_select(0, f).view(shape),
            "terminal": self.terminal.view(-1).index_select(0, f).view(shape),
        }

    def to_tensordict(self, flat: torch.Tensor) -> TensorDict:
        """flat (B, K) -> transition TensorDict of batch ``(*batch_size, K)`` (collector key layout)."""
        g = self.gather(flat)
        if not self.batch_size:
            g = {k: v[0] for k, v in g.items()}
        shape = g["node"].shape
        return TensorDict(
            {
                NODE_KEY: g["node"],
                ACTION_KEY: g["action"],
                "next": {
                    "node": g["next_node"],
                    "reward": g["reward"].unsqueeze(-1),
                    "terminated": g["terminal"].unsqueeze(-1),
                    "done": g["terminal"].unsqueeze(-1),
                },
            },
            batch_size=shape,
            device=self.next_node.device,
        )

    def reset(self) -> None:
        """Forget everything (back to self-loops, no known states)."""
        self.next_node.copy_(
            self_loops(0, self.capacity, self.n_agents, self.num_actions, self.next_node.device)
        )
        self.reward.zero_()
        self.terminal.fill_(self.unvisited_terminal)
        self.visited.zero_()
        self.num_states.zero_()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "next_node"
        if key in state_dict and state_dict[key].shape[1] > self.capacity:
            self.allow_grow, old = True, self.allow_grow
            self.grow(state_dict[key].shape[1])
            self.allow_grow = old
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class TransitionTableStorage(Storage):
    """A replay-buffer :class:`~torchrl.data.replay_buffers.Storage` backed by a :class:`TransitionTable`.

    Indices are flat pair indices ``s * A + a`` with shape ``(B, K)`` (one row per agent) or ``(K,)``.

    Example:
        >>> rb = make_table_buffer(TransitionTable(max_nodes=8), batch_size=32, seed=0)
        >>> isinstance(rb.storage, TransitionTableStorage)
        True
    """

    def __init__(self, table: TransitionTable) -> None:
        super().__init__(max_size=table.capacity * table.num_actions)
        self.table = table

    @property
    def device(self):
        return self.table.next_node.device

    def set(self, cursor: Any, data: TensorDictBase, *, set_cursor: bool = True):
        index = self.table.write_tensordict(data)
        self.max_size = self.table.capacity * self.table.num_actions
        return index

    def get(self, index: torch.Tensor) -> TensorDict:
        index = torch.as_tensor(index, device=self.device)
        if not self.table.batch_size:
            index = index.reshape(1, -1)
        return self.table.to_tensordict(index)

    def __len__(self) -> int:
        t = self.table
        n = int(t.num_states.max().item())
        return (max(n, t.min_replay_states) if t.replay_states == "all" else n) * t.num_actions

    def state_dict(self) -> dict[str, Any]:
        return {k: v.clone() for k, v in self.table.state_dict().items()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.table.load_state_dict(state_dict)

    def _empty(self):
        self.table.reset()

    def contains(self, item) -> bool:
        return bool((torch.as_tensor(item) < len(self)).all())


class TransitionTableWriter(Writer):
    """Writes collector tensordicts into a :class:`TransitionTableStorage` at their (state, action) slot."""

    def add(self, data: TensorDictBase) -> torch.Tensor:
        return self.extend(data.unsqueeze(-1))

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        index = self._storage.set(None, data)
        self._write_count += int(data.numel())
        return index.reshape(data.batch_size)

    def _empty(self, empty_write_count: bool = True) -> None:
        if empty_write_count:
            self._write_count = 0

    def dumps(self, path):
        return None

    def loads(self, path):
        return None

    def state_dict(self) -> dict[str, Any]:
        return {"_write_count": self._write_count}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._write_count = int(state_dict.get("_write_count", 0))

    @property
    def _write_count(self) -> int:
        return getattr(self, "_wc", 0)

    @_write_count.setter
    def _write_count(self, value: int) -> None:
        self._wc = int(value)


class KnownPairSampler(Sampler):
    """Uniform over all (state, action) pairs of the states each agent knows; one random stream per agent.

    Args:
        seed: agent ``b`` uses seed ``seed + b`` (so a batched run equals separate runs).
    """

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        self.seed = int(seed)
        self.rng: BatchedRNG | None = None

    def _ensure_rng(self, table: TransitionTable) -> BatchedRNG:
        if self.rng is None:
            seeds = self.seed + torch.arange(table.n_agents)
            self.rng = BatchedRNG(seeds, stream=7, device=table.next_node.device)
        return self.rng

    def sample(self, storage: TransitionTableStorage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if not isinstance(storage, TransitionTableStorage):
            raise ValueError("KnownPairSampler: storage must be a TransitionTableStorage")
        table = storage.table
        flat = table.pair_indices(self._ensure_rng(table).uniform(int(batch_size)))
        if not table.batch_size:
            flat = flat[0]
        return flat, {}

    def _empty(self):
        return None

    def dumps(self, path):
        return None

    def loads(self, path):
        return None

    def state_dict(self) -> dict[str, Any]:
        return {} if self.rng is None else {k: v.clone() for k, v in self.rng.state_dict().items()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict:
            seeds = state_dict["seeds"]
            self.rng = BatchedRNG(seeds, stream=7, device=seeds.device)
            self.rng.load_state_dict(state_dict)


def _identity(x):
    return x


def make_table_buffer(table: TransitionTable, batch_size: int = 32, seed: int = 0) -> TensorDictReplayBuffer:
    """TensorDictReplayBuffer over a :class:`TransitionTable` (the memory of docs/agents.md).

    Example:
        >>> rb = make_table_buffer(TransitionTable(max_nodes=8, batch_size=(3,)), batch_size=32)
        >>> rb.sample().batch_size
        torch.Size([3, 32])
    """
    if int(batch_size) < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    return TensorDictReplayBuffer(
        storage=TransitionTableStorage(table),
        sampler=KnownPairSampler(seed),
        writer=TransitionTableWriter(),
        batch_size=int(batch_size),
        collate_fn=_identity,
    )


def make_fifo_buffer(
    capacity: int = 10_000, batch_size: int = 32, seed: int = 0, device=None
) -> TensorDictReplayBuffer:
    """Plain FIFO replay of whole transitions on a :class:`~torchrl.data.LazyTensorStorage`.

    Extend it with collector data of shape ``(T,)`` or ``(B, T)``; with ``B`` agents each slot holds the
    ``B`` transitions of one time step (all agents draw the same slots). :func:`memory_extend` and
    :func:`memory_sample` handle the layout and give ``(B, K)`` samples.

    Example:
        >>> rb = make_fifo_buffer(100, batch_size=8)
    """
    if int(capacity) < 1:
        raise ValueError(f"capacity: expected >= 1, got {capacity}")
    if int(batch_size) < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    gen = torch.Generator().manual_seed(int(seed))
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(capacity), device=device or "cpu"),
        sampler=RandomSampler(),
        batch_size=int(batch_size),
        generator=gen,
    )


def is_table_buffer(rb: TensorDictReplayBuffer) -> bool:
    """True for a buffer built by :func:`make_table_buffer`."""
    return isinstance(rb.storage, TransitionTableStorage)


def memory_extend(rb: TensorDictReplayBuffer, data: TensorDictBase, agent_batch: torch.Size) -> None:
    """Write collector data of shape ``(*agent_batch, T)`` to a table or FIFO buffer."""
    if is_table_buffer(rb) or not agent_batch:
        rb.extend(data)
    else:
        rb.extend(data.transpose(0, 1))  # (T, B): one FIFO slot per time step


def memory_sample(rb: TensorDictReplayBuffer, agent_batch: torch.Size) -> TensorDictBase:
    """One replay batch with shape ``(*agent_batch, K)`` from a table or FIFO buffer."""
    sample = rb.sample()
    if agent_batch and not is_table_buffer(rb):
        sample = sample.transpose(0, 1)
    return sample
