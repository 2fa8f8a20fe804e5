"""A plain graph / gridworld TorchRL env over node indices: the SR agents without RatSLAM.

:class:`GraphEnv` walks a user-given graph (the next node of every node under every action) and emits
exactly the keys the agents and policies read, so ``TabularSR`` / ``DynaDSR`` / ``DynaQ`` / ``DQNAgent``,
the masked policies and :func:`~torchrl_ratslam.experiments.training.train` run on it as they do on a
RatSLAM-transformed maze:

* ``node`` (int64): the current node (the graph's own numbering);
* ``num_nodes`` (int64): distinct nodes visited so far (the map persists across resets, as RatSLAM's does);
* ``action_mask`` (bool, A): moves that leave the node (a self-loop in the graph is a blocked move;
  a node without any exit allows every action);
* ``known_action_mask`` / ``possible_action_mask`` (bool, A): exits already taken from this node / exits
  not taken yet (for :class:`~torchrl_ratslam.agents.TrueExploration`);
* ``reward``, ``done``, ``terminated``, ``truncated`` (``(*batch, 1)``): entering a goal node gives
  ``goal_reward`` and ends the trial (terminated); every other step gives ``step_reward``; ``max_steps``
  truncates.

Actions follow the package's convention: 0 right, 1 up, 2 left, 3 down (categorical, or one-hot with
``one_hot_actions=True``). Neuro-nav's ``GraphEnv`` and CoBeL-RL's ``Gridworld`` are the models; CoBeL's
open field numbers its states the same way (``row * width + col``, row 0 at the top) but orders its
actions left, up, right, down.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from .exploration import goal_distances
from .layouts import ACTION_DELTAS, LAYOUTS, GridLayout
from .run_state import RunState

__all__ = ["GraphEnv"]


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _node_list(value, n: int, name: str) -> list[int]:
    if _is_int(value):
        value = [value]
    if isinstance(value, torch.Tensor):
        value = [value] if value.dtype.is_floating_point else value.reshape(-1).tolist()
    if not isinstance(value, (Sequence, np.ndarray)) or isinstance(value, (str, bytes)):
        raise ValueError(f"{name} = {value!r}: expected a node index or a list of node indices")
    vals = list(value)
    if not vals:
        raise ValueError(f"{name}: expected at least one node, got none")
    bad = [v for v in vals if not (_is_int(v) and 0 <= v < n)]
    if bad:
        raise ValueError(f"{name}: expected node indices (integers) in [0, {n}), got {bad}")
    return [int(v) for v in vals]


def _check_seed(seed) -> int | None:
    if seed is not None and not (_is_int(seed) and seed >= 0):
        raise ValueError(f"seed = {seed!r}: expected null or an integer >= 0")
    return seed


def _number(name: str, value) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} = {value!r}: expected a finite number")
    if not np.isfinite(value):
        raise ValueError(f"{name} = {value!r}: expected a finite number")
    return float(value)


def read_action(
    tensordict: TensorDictBase, num_actions: int, batch_size: torch.Size, owner: str
) -> torch.Tensor:
    """The categorical int64 action of shape ``batch_size`` in ``tensordict["action"]``: integers in
    ``[0, num_actions)`` of shape ``batch_size`` (or ``batch_size + (1,)``), or one-hot ``batch_size +
    (num_actions,)`` (integer or bool, exactly one 1 per row). Anything else (a missing entry, floats,
    another shape, an out-of-range value) raises ``ValueError`` naming the action and what was expected.

    Example:
        >>> td = TensorDict({"action": torch.tensor([[0, 0, 1, 0]])}, batch_size=[1])
        >>> read_action(td, 4, torch.Size([1]), "Env").tolist()
        [2]
    """
    lead = torch.Size(batch_size)
    expected = (
        f"integer actions in [0, {num_actions}) of shape {tuple(lead)} or one-hot of shape "
        f"{tuple(lead) + (num_actions,)}"
    )
    action = tensordict.get("action", None)
    if action is None:
        raise ValueError(f"{owner}.step: the tensordict has no 'action' entry; expected {expected}")
    if not isinstance(action, torch.Tensor):
        raise ValueError(f"{owner}.step: action = {action!r}: expected {expected}")
    if action.dtype.is_floating_point or action.dtype.is_complex:
        raise ValueError(f"{owner}.step: action has dtype {action.dtype}; expected {expected}")
    if num_actions > 1 and action.shape == lead + (num_actions,):
        if not (((action == 0) | (action == 1)).all() and (action.long().sum(-1) == 1).all()):
            raise ValueError(
                f"{owner}.step: action = {action.tolist()} is not one-hot (one 1 per row); "
                f"expected {expected}"
            )
        return action.long().argmax(-1)
    if action.dtype == torch.bool:
        raise ValueError(f"{owner}.step: action has dtype torch.bool; expected {expected}")
    if action.shape == lead + (1,):
        action = action.squeeze(-1)
    if action.shape != lead:
        raise ValueError(f"{owner}.step: action has shape {tuple(action.shape)}; expected {expected}")
    action = action.long()
    if action.numel() and (int(action.min()) < 0 or int(action.max()) >= num_actions):
        raise ValueError(f"{owner}.step: action = {action.tolist()}: expected {expected}")
    return action


class GraphEnv(RunState, EnvBase):
    """Deterministic graph env: ``transitions[s, a]`` is the node reached from ``s`` with action ``a``.

    Args:
        transitions: ``(n, A)`` int (tensor, array or nested lists); ``transitions[s, a] == s`` is a
            blocked move.
        goal: goal node(s); entering one gives ``goal_reward`` and terminates the trial.
        start: start node(s), drawn uniformly at every reset; ``None`` (default): every non-goal node
            (CoBeL-RL's gridworld default).
        goal_reward: reward for entering a goal node (1.0). step_reward: reward of every other step (0.0).
        max_steps: truncate a trial after this many steps (``None``: only the goal ends it; ``train`` has
            its own ``max_steps``).
        one_hot_actions: ``OneHot(A)`` action spec instead of ``Categorical(A)`` (both are accepted).
        batch_size: ``()`` or ``(B,)`` independent copies (copy ``b`` draws its starts with seed
            ``seed + b``, so a batch equals separate envs).
        seed: seed of the start draws (also ``env.set_seed``).
        device: where the outputs live.

    Example:
        >>> from torchrl_ratslam.agents import EpsilonGreedy, TabularSR
        >>> from torchrl_ratslam.experiments.training import train
        >>> env = GraphEnv.open_field(4, 4, goal=15, start=0)        # 16 nodes, goal in the far corner
        >>> env.num_states, env.shortest_path_lengths()[0].item()   # 6 moves from the start to the goal
        (16, 6)
        >>> td = env.reset()
        >>> td["node"].item(), td["action_mask"].tolist()           # top-left corner: right and down
        (0, [True, False, False, True])
        >>> res = train(env, TabularSR(16, alpha=0.5), EpsilonGreedy(0.1), trials=3, max_steps=200,
        ...             progress=False)
        >>> res.escape_latency.shape, int(res.known_states[-1]) <= 16
        (torch.Size([3]), True)
    """

    #: what an exact resume needs (``run_state()`` / ``load_run_state()``, see ``envs.run_state``)
    RUN_STATE = ("_pos", "_steps", "_tried", "_visited", "_rngs")

    def __init__(
        self,
        transitions,
        goal: int | Sequence[int],
        start: int | Sequence[int] | None = None,
        *,
        goal_reward: float = 1.0,
        step_reward: float = 0.0,
        max_steps: int | None = None,
        one_hot_actions: bool = False,
        batch_size: int | Sequence[int] = (),
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        bs = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        if len(bs) > 1 or (len(bs) == 1 and bs[0] < 1):
            raise ValueError(f"batch_size: expected () or (B,) with B >= 1, got {tuple(bs)}")
        if max_steps is not None and not (_is_int(max_steps) and max_steps >= 1):
            raise ValueError(f"max_steps = {max_steps!r}: expected null or an integer >= 1")
        if not isinstance(one_hot_actions, bool):
            raise ValueError(f"one_hot_actions = {one_hot_actions!r}: expected a bool")
        goal_reward, step_reward = _number("goal_reward", goal_reward), _number("step_reward", step_reward)
        _check_seed(seed)
        super().__init__(batch_size=bs, device=device)
        as_tensor = isinstance(transitions, torch.Tensor)
        table = transitions.cpu().numpy() if as_tensor else np.asarray(transitions)
        if table.dtype == np.bool_ or not np.issubdtype(table.dtype, np.integer):
            raise ValueError(
                f"transitions: expected an (n, A) table of integer next nodes, got dtype {table.dtype}"
            )
        t = torch.as_tensor(table, dtype=torch.int64)
        if t.ndim != 2 or t.shape[0] < 1 or t.shape[1] < 1:
            raise ValueError(
                f"transitions: expected an (n, A) table of next nodes, got shape {tuple(t.shape)}"
            )
        n, a = t.shape
        if int(t.min()) < 0 or int(t.max()) >= n:
            raise ValueError(
                f"transitions: expected next nodes in [0, {n}), got {int(t.min())}..{int(t.max())}"
            )
        self.transitions = t.to(self.device)
        self.num_states, self.num_actions = int(n), int(a)
        goals = _node_list(goal, n, "goal")
        self.goal_mask = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.goal_mask[goals] = True
        starts = (
            [s for s in range(n) if s not in set(goals)] if start is None else _node_list(start, n, "start")
        )
        if not starts:
            raise ValueError("start: every node is a goal; give start nodes explicitly")
        if any(s in set(goals) for s in starts):
            raise ValueError(f"start: expected non-goal nodes, got {sorted(set(starts) & set(goals))}")
        self.start_nodes = torch.tensor(starts, dtype=torch.int64)
        self.goal_reward, self.step_reward = goal_reward, step_reward
        self.max_steps = None if max_steps is None else int(max_steps)
        self.one_hot_actions = one_hot_actions
        self.exits = self.transitions != torch.arange(n, device=self.device)[:, None]  # (n, A)
        b = bs[0] if bs else 1
        self._b = b
        self._pos = torch.zeros(b, dtype=torch.int64, device=self.device)
        self._steps = torch.zeros(b, dtype=torch.int64, device=self.device)
        self._tried = torch.zeros(b, n, a, dtype=torch.bool, device=self.device)
        self._visited = torch.zeros(b, n, dtype=torch.bool, device=self.device)
        self._set_seed(seed)
        dev = self.device
        self.observation_spec = Composite(
            node=Bounded(0, n - 1, shape=bs, dtype=torch.int64, device=dev),
            num_nodes=Bounded(0, n, shape=bs, dtype=torch.int64, device=dev),
            action_mask=Binary(n=a, shape=bs + (a,), dtype=torch.bool, device=dev),
            known_action_mask=Binary(n=a, shape=bs + (a,), dtype=torch.bool, device=dev),
            possible_action_mask=Binary(n=a, shape=bs + (a,), dtype=torch.bool, device=dev),
            shape=bs,
            device=dev,
        )
        self.action_spec = (
            OneHot(a, shape=bs + (a,), dtype=torch.int64, device=dev)
            if self.one_hot_actions
            else Categorical(a, shape=bs, dtype=torch.int64, device=dev)
        )
        self.reward_spec = Unbounded(shape=bs + (1,), dtype=torch.float32, device=dev)
        flag = Categorical(2, shape=bs + (1,), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            {k: flag.clone() for k in ("done", "terminated", "truncated")}, shape=bs, device=dev
        )

    # ------------------------------------------------------------------ constructors
    @classmethod
    def open_field(
        cls, height: int, width: int, goal: int | Sequence[int] = 0, start=None, **kwargs
    ) -> GraphEnv:
        """``height x width`` open field, node ``row * width + col`` (row 0 at the top), walls at the
        border (blocked moves); ``goal`` defaults to node 0 as in CoBeL-RL's ``make_open_field``.

        Example:
            >>> GraphEnv.open_field(2, 3).transitions.tolist()  # next node: right, up, left, down
            [[1, 0, 0, 3], [2, 1, 0, 4], [2, 2, 1, 5], [4, 0, 3, 3], [5, 1, 3, 4], [5, 2, 4, 5]]
        """
        if not (_is_int(height) and _is_int(width) and height >= 1 and width >= 1):
            raise ValueError(f"height/width = {height!r}/{width!r}: expected integers >= 1")
        h, w = int(height), int(width)
        rows, cols = np.divmod(np.arange(h * w), w)
        nr = np.clip(rows[:, None] + ACTION_DELTAS[None, :, 0], 0, h - 1)
        nc = np.clip(cols[:, None] + ACTION_DELTAS[None, :, 1], 0, w - 1)
        return cls(nr * w + nc, goal, start, **kwargs)

    @classmethod
    def from_layout(cls, layout: str | GridLayout, doors: bool = True, **kwargs) -> GraphEnv:
        """The free cells of an ASCII maze (``"tolman"``, ``"blodgett"``, ``"open_field"`` or layout text,
        see :mod:`~torchrl_ratslam.envs.layouts`) as a graph: start ``S``, goal ``G``, the one-way doors
        kept (``doors=False``: passable both ways; every 'S' must reach every 'G' with that setting).

        Example:
            >>> env = GraphEnv.from_layout("tolman")
            >>> env.num_states, env.start_nodes.tolist(), int(env.shortest_path_lengths()[40])
            (43, [40], 28)
        """
        if not isinstance(doors, bool):
            raise ValueError(f"doors = {doors!r}: expected a bool")
        if isinstance(layout, GridLayout):
            lay = layout
            lay.check_connected(lay.start_cells, lay.goal_cells, doors=doors)
        else:
            lay = GridLayout.parse(LAYOUTS.get(layout, layout), doors=doors)
        nxt, _ = lay.transitions(doors=doors)
        kwargs.setdefault("start", lay.start_cells.tolist())
        return cls(nxt, lay.goal_cells.tolist(), **kwargs)

    # ------------------------------------------------------------------ read-outs
    @property
    def tried_actions(self) -> torch.Tensor:
        """``(B, n, A)`` bool (B = 1 for an unbatched env): exits already taken from each node, the
        memory behind ``known_action_mask`` (kept across resets). A copy."""
        return self._tried.clone()

    def shortest_path_lengths(self) -> torch.Tensor:
        """(n,) int64: fewest steps from each node to a goal (0 at goals, -1 if no goal is reachable)."""
        goals = torch.nonzero(self.goal_mask).reshape(-1).tolist()
        return torch.from_numpy(goal_distances(self.transitions.cpu().numpy(), goals))

    # ------------------------------------------------------------------ TorchRL API
    def _observation(self) -> dict[str, torch.Tensor]:
        bi = torch.arange(self._b, device=self.device)
        exits = self.exits[self._pos]  # (B, A)
        tried = self._tried[bi, self._pos] & exits
        mask = torch.where(exits.any(-1, keepdim=True), exits, torch.ones_like(exits))
        out = {
            "node": self._pos.clone(),
            "num_nodes": self._visited.sum(-1),
            "action_mask": mask,
            "known_action_mask": tried,
            "possible_action_mask": exits & ~tried,
        }
        return out if self.batch_size else {k: v[0] for k, v in out.items()}

    def _flags(self, term: torch.Tensor, trunc: torch.Tensor) -> dict[str, torch.Tensor]:
        shape = self.batch_size + (1,)
        return {
            "terminated": term.reshape(shape),
            "truncated": trunc.reshape(shape),
            "done": (term | trunc).reshape(shape),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = torch.ones(self._b, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self._b).cpu()
        k = len(self.start_nodes)
        for b in torch.nonzero(mask).reshape(-1).tolist():  # one draw per reset env, from its own stream
            self._pos[b] = self.start_nodes[int(self._rngs[b].integers(k))]
            self._steps[b] = 0
        self._visited[torch.arange(self._b, device=self.device), self._pos] = True
        zeros = torch.zeros(self._b, dtype=torch.bool, device=self.device)
        return TensorDict({**self._observation(), **self._flags(zeros, zeros)}, batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = read_action(tensordict, self.num_actions, self.batch_size, "GraphEnv")
        action = action.reshape(self._b).to(self.device)
        bi = torch.arange(self._b, device=self.device)
        self._tried[bi, self._pos, action] = True
        self._pos = self.transitions[self._pos, action]
        self._visited[bi, self._pos] = True
        self._steps += 1
        term = self.goal_mask[self._pos]
        if self.max_steps is None:
            trunc = torch.zeros_like(term)
        else:
            trunc = ~term & (self._steps >= self.max_steps)
        reward = torch.where(term, self.goal_reward, self.step_reward).to(torch.float32)
        out = {
            **self._observation(),
            **self._flags(term, trunc),
            "reward": reward.reshape(self.batch_size + (1,)),
        }
        return TensorDict(out, batch_size=self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        base = 0 if _check_seed(seed) is None else int(seed)
        self._rngs = [np.random.default_rng(base + b) for b in range(self._b)]
