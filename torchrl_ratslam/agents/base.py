"""Shared plumbing of the node-state agents: batching, growth, Q -> action through a policy module."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from .growth import grown_capacity
from .memory import (
    ACTION_KEY,
    NEXT_NODE_KEY,
    NODE_KEY,
    NUM_NODES_KEY,
    REWARD_KEY,
    TERMINATED_KEY,
    action_index,
    as_batch_size,
)
from .policies import Greedy

ACTION_VALUE_KEY = "action_value"


def agent_seeds(seed: int | Sequence[int], batch_size: torch.Size) -> list[int]:
    """Seeds of the agents: an int gives ``seed + b`` for agent ``b``; a sequence is used as is."""
    n = batch_size[0] if batch_size else 1
    if isinstance(seed, int):
        return [int(seed) + b for b in range(n)]
    seeds = [int(s) for s in seed]
    if len(seeds) != n:
        raise ValueError(f"seed: expected an int or {n} seeds (one per agent), got {len(seeds)}")
    return seeds


class NodeAgent(TensorDictModuleBase):
    """Base class: reads ``node`` (and masks through its policy), writes ``action_value`` and ``action``.

    Subclasses implement ``_q(node: (B, K)) -> (B, K, A)``, ``_grow(n)``, ``_learn(...)``.
    Tensors given to the public methods carry the agent batch shape first: ``()`` or ``(B,)``.
    """

    def __init__(
        self,
        n_states: int,
        *,
        num_actions: int = 4,
        batch_size=(),
        policy: nn.Module | None = None,
        grow: bool = True,
        node_key: str = NODE_KEY,
        device=None,
    ) -> None:
        super().__init__()
        if int(n_states) < 1:
            raise ValueError(f"n_states: expected >= 1, got {n_states}")
        if int(num_actions) < 1:
            raise ValueError(f"num_actions: expected >= 1, got {num_actions}")
        self.batch_size = as_batch_size(batch_size)
        self.num_actions = int(num_actions)
        self.allow_grow = bool(grow)
        self.node_key = node_key
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.policy = policy if policy is not None else Greedy()
        self.in_keys = [node_key]
        self.out_keys = [ACTION_VALUE_KEY, ACTION_KEY, "chosen_action_value"]
        self._active_streams: torch.Tensor | None = None  # see set_active_streams

    # ------------------------------------------------------------------ batching helpers
    @property
    def n_agents(self) -> int:
        return self.batch_size[0] if self.batch_size else 1

    def _to_bk(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """(*batch_size, ...) -> (B, K)."""
        if self.batch_size:
            if x.ndim < 1 or x.shape[0] != self.batch_size[0]:
                raise ValueError(
                    f"{name}: expected leading dim {self.batch_size[0]} (agents), got {tuple(x.shape)}"
                )
            return x.reshape(x.shape[0], -1)
        return x.reshape(1, -1)

    def _from_bk(self, y: torch.Tensor, lead: torch.Size) -> torch.Tensor:
        """(B, K, ...) -> (*lead, ...) where lead = (*batch_size, ...) is the original node shape."""
        return y.reshape(*lead, *y.shape[2:])

    # ------------------------------------------------------------------ capacity
    @property
    def n_states(self) -> int:
        raise NotImplementedError

    def ensure_capacity(self, max_index: int) -> None:
        """Grow so that node ``max_index`` fits (:func:`~torchrl_ratslam.agents.growth.grown_capacity`:
        doubling, or to ``max_index + 1`` if doubling is not enough); raises if growth is off."""
        if max_index < self.n_states:
            return
        if not self.allow_grow:
            raise ValueError(f"node {max_index} >= n_states {self.n_states} and grow=False")
        self._grow(grown_capacity(self.n_states, max_index + 1))

    def _check_nodes(self, node: torch.Tensor, name: str = "node") -> None:
        if not node.numel():
            return
        lo, hi = torch.stack(torch.aminmax(node)).tolist()  # one host read
        if lo < 0:
            raise ValueError(f"{name}: node indices must be >= 0")
        self.ensure_capacity(int(hi))

    def _check_transitions(self, node, action, reward, next_node, terminal):
        """Validate the ``(B, K)`` tensors of :meth:`learn` (``B`` = agents, also 1 for an unbatched agent):
        shapes, ``action`` in ``[0, num_actions)``, node indices ``>= 0`` (growing to fit the largest) in one
        host read. ``reward`` / ``terminal`` may carry a trailing singleton dim; ``terminal=None`` means no
        terminal transition. Returns ``(node, action, reward, next_node, terminal)``, ints as int64,
        ``reward`` and ``terminal`` shaped ``(B, K)``. Raises ``ValueError`` naming the argument."""
        b = self.n_agents
        tensors = {"node": node, "action": action, "reward": reward, "next_node": next_node}
        for name, x in tensors.items():
            if not torch.is_tensor(x):
                raise ValueError(f"{name}: expected a tensor, got {type(x).__name__}")
        if node.ndim != 2 or node.shape[0] != b:
            raise ValueError(
                f"node: expected shape (B, K) with B = {b} agent(s) (learn() takes agent-major 2-D tensors, "
                f"also for one unbatched agent), got {tuple(node.shape)}"
            )
        shape = tuple(node.shape)
        if terminal is None:
            terminal = torch.zeros(shape, dtype=torch.bool, device=node.device)
        elif not torch.is_tensor(terminal):
            raise ValueError(f"terminal: expected a tensor or None, got {type(terminal).__name__}")
        for name, x in (
            ("action", action),
            ("next_node", next_node),
            ("reward", reward),
            ("terminal", terminal),
        ):
            ok = tuple(x.shape) == shape or (
                name in ("reward", "terminal") and tuple(x.shape) == shape + (1,)
            )
            if not ok:
                raise ValueError(f"{name}: expected shape {shape} like node, got {tuple(x.shape)}")
        node, action, next_node = node.long(), action.long(), next_node.long()
        if node.numel():
            lo, hi = torch.stack([node, next_node, action]).view(3, -1).aminmax(dim=1)
            lo_n, lo_n2, lo_a, hi_n, hi_n2, hi_a = torch.cat([lo, hi]).tolist()  # the one host read
            lo_s, hi_s = min(lo_n, lo_n2), max(hi_n, hi_n2)
            if lo_a < 0 or hi_a >= self.num_actions:
                raise ValueError(
                    f"action: expected values in [0, {self.num_actions}), got values from {lo_a} to {hi_a}"
                )
            if lo_s < 0:
                raise ValueError(f"node/next_node: node indices must be >= 0, got {lo_s}")
            self.ensure_capacity(int(hi_s))
        if reward.ndim == 3:
            reward = reward.reshape(shape)
        if terminal.ndim == 3 or terminal.dtype != torch.bool:
            terminal = terminal.reshape(shape).bool()
        return node, action, reward, next_node, terminal

    # ------------------------------------------------------------------ public API
    @torch.no_grad()
    def q_values(self, node: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
        """Q-values of nodes: node (*batch_size, ...) -> (*batch_size, ..., A).

        ``active`` ((*batch_size,) bool, default: all): the agents whose Q-values are wanted; the others'
        are 0 (the compiled Dyna-DSR path does not compute them at all)."""
        node = torch.as_tensor(node, device=self.device).long()
        self._check_nodes(node)
        node_bk = self._to_bk(node, "node")
        if active is None:
            return self._from_bk(self._q(node_bk), node.shape)
        act = self._active(active)
        return self._from_bk(self._q_active(node_bk, act), node.shape)

    def set_active_streams(self, mask) -> None:
        """:meth:`forward` computes Q-values only for the agents where ``mask`` ((*batch_size,) bool) is
        True; the others get Q = 0 (``None``: every agent, the default). Their policy still draws an action
        from its own random stream, so the active agents' actions are exactly those of a run without the
        mask. A training loop leaves its finished simulations out this way (their actions are never used;
        :class:`~torchrl_ratslam.experiments.training.TrainingLoop`). Not saved (the caller's schedule).

        Example:
            >>> import torch
            >>> from torchrl_ratslam.agents import DynaDSR
            >>> agent = DynaDSR(4, batch_size=(2,), seed=0)
            >>> agent.set_active_streams(torch.tensor([True, False]))
            >>> q = agent.q_values(torch.tensor([1, 2]), agent.active_streams)
            >>> bool(q[1].eq(0).all()), torch.equal(q[0], agent.q_values(torch.tensor([1, 2]))[0])
            (True, True)
        """
        if mask is None:
            self._active_streams = None
            return
        m = torch.as_tensor(mask)
        if m.dtype != torch.bool or tuple(m.shape) != tuple(self.batch_size):
            raise ValueError(
                f"set_active_streams: expected a bool mask of shape {tuple(self.batch_size)} (the agent "
                f"batch), got {m.dtype} {tuple(m.shape)}"
            )
        self._active_streams = None if bool(m.all()) else m.to(self.device).clone()

    @property
    def active_streams(self) -> torch.Tensor | None:
        """The mask of :meth:`set_active_streams` (``None``: every agent)."""
        return self._active_streams

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        node = tensordict.get(self.node_key)
        if tuple(node.shape) != tuple(self.batch_size):
            raise ValueError(
                f"{self.node_key}: agent batch_size {tuple(self.batch_size)} needs node shape "
                f"{tuple(self.batch_size)}, got {tuple(node.shape)} (env batch must match agents)"
            )
        tensordict.set(ACTION_VALUE_KEY, self.q_values(node, self._active_streams))
        return self.policy(tensordict)

    def unpack(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Transition tensordict (*batch_size, K) -> dict of (B, K) tensors."""
        node = batch.get(NODE_KEY)
        out = {
            "node": self._to_bk(node.long(), "node"),
            "action": self._to_bk(
                action_index(batch.get(ACTION_KEY), self.num_actions, node.shape), "action"
            ),
            "next_node": self._to_bk(batch.get(NEXT_NODE_KEY).long(), "next node"),
            "reward": self._to_bk(batch.get(REWARD_KEY).reshape(node.shape), "reward"),
            "terminal": self._to_bk(batch.get(TERMINATED_KEY).reshape(node.shape).bool(), "terminated"),
        }
        nn_ = batch.get(NUM_NODES_KEY, None)
        if nn_ is not None:
            self.ensure_capacity(int(nn_.max().item()) - 1)
        return out

    def _active(self, active: torch.Tensor | None) -> torch.Tensor:
        if active is None:
            return torch.ones(self.n_agents, dtype=torch.bool, device=self.device)
        return self._to_bk(torch.as_tensor(active, device=self.device).bool(), "active").reshape(-1)

    def update(self, batch: TensorDictBase, active: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """One replay update from a sampled batch ``(*batch_size, K)``; ``active`` masks agents."""
        t = self.unpack(batch)
        self._check_nodes(torch.cat([t["node"], t["next_node"]], 1))
        return self.learn(**t, active=active)

    def observe(self, transition: TensorDictBase, active: torch.Tensor | None = None) -> None:
        """Online update from the real transitions of one env step (default: none)."""
        return None

    def learn(self, node, action, reward, next_node, terminal, active=None) -> dict[str, torch.Tensor]:
        """Replay update from (B, K) tensors."""
        raise NotImplementedError

    def _q(self, node: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _q_active(self, node: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """:meth:`_q` for the agents where ``active`` (B,) is True, 0 for the others (this default computes
        every agent; agents with a cheaper way override it)."""
        return self._q(node).masked_fill(~active.view(-1, 1, 1), 0)

    def _grow(self, n_new: int) -> None:
        raise NotImplementedError
