"""The training loop of a chapter-5 experiment: the arms of an :class:`~.protocol.ExperimentSpec` side by
side in one batch, with what the analyses need recorded as the run goes.

On top of :class:`~torchrl_ratslam.experiments.training.TrainingLoop` (trial tables, memory, replays,
checkpoints) an :class:`ExperimentLoop` keeps, per stream:

* ``success (rows, B)``: whether the goal was entered during the trial (1/0; -1 not run). In a
  single-trial trial that is the trial ending at the goal; a time-fixed trial runs on past it;
* ``visits (B, max_nodes, cells)``: how often each map node was the robot's node in each true cell
  (from the env's ``ground_truth`` key), the node-to-state map of the analyses;
* SR and Q snapshots at the start of the ``snapshot_trials`` (relative to the reward onset; ``trials``
  means after the last one; an arm that starts later takes its initial state for earlier ones): the SR
  along the greedy action (``sr (K, B, n, n)``), the agent's Q-values (``q (K, B, n, A)``) and, for
  agents with one SR per action, the Q-values that SR gives with the true reward put at the goal node
  (``q_true (K, B, n, A)``, thesis Fig. 38). NaN where not taken.

All of it is part of the checkpoint, so a resumed run ends with the same records.

Example:
    >>> from torchrl_ratslam.experiments.protocol import Arm, ExperimentSpec
    >>> spec = ExperimentSpec("latent_vs_direct", (Arm("latent", 1), Arm("direct")), trials=1, simulations=1)
    >>> spec.rows, spec.start_rows().tolist()
    (2, [0, 1])
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from torchrl_ratslam.experiments.checkpoint import CheckpointError
from torchrl_ratslam.experiments.protocol import ExperimentSpec
from torchrl_ratslam.experiments.training import TrainingLoop

__all__ = ["ExperimentLoop", "agent_snapshot"]

_TRUE_CELL = ("next", "ground_truth", "true_cell")


def agent_snapshot(agent, goal_nodes: torch.Tensor, goal_reward: float) -> dict[str, torch.Tensor]:
    """The SR along the greedy action ``(B, n, n)``, the Q-values ``(B, n, A)`` and the SR's Q-values for
    the true reward (``goal_reward`` at ``goal_nodes (B,)``, -1: not mapped yet) ``(B, n, A)`` of every
    agent; keys are missing for agents without that read-out (Dyna-Q and DQN have no SR).

    Example:
        >>> import torch
        >>> from torchrl_ratslam.agents import TabularSR
        >>> snap = agent_snapshot(TabularSR(3, batch_size=(2,)), torch.tensor([2, -1]), 5.0)
        >>> sorted(snap), tuple(snap["sr"].shape)
        (['q', 'sr'], (2, 3, 3))
    """
    out: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        if hasattr(agent, "greedy_sr_matrix"):
            out["sr"] = agent.greedy_sr_matrix().reshape(-1, agent.n_states, agent.n_states)
        elif hasattr(agent, "sr_matrix"):
            out["sr"] = agent.sr_matrix().reshape(-1, agent.n_states, agent.n_states)
        if hasattr(agent, "q_table"):
            out["q"] = agent.q_table().reshape(-1, agent.n_states, agent.num_actions)
        if hasattr(agent, "greedy_sr_matrix") and hasattr(agent, "sr_matrix"):
            psi = agent.sr_matrix().reshape(-1, agent.num_actions, agent.n_states, agent.n_states)
            n = agent.n_states
            reward = torch.zeros(psi.shape[0], n, dtype=psi.dtype)
            ok = (goal_nodes >= 0) & (goal_nodes < n)
            reward[ok.nonzero().reshape(-1), goal_nodes[ok]] = float(goal_reward)
            out["q_true"] = torch.einsum("bans,bs->bna", psi, reward)
    return {k: v.detach().to(torch.float32).cpu() for k, v in out.items()}


class ExperimentLoop(TrainingLoop):
    """:class:`TrainingLoop` over the rows of ``spec`` (its arms' streams side by side), recording
    success, the node-to-cell visits and the SR / Q snapshots (module docstring).

    Args:
        env, agent, policy, **kwargs: as :class:`TrainingLoop` (``trials`` and ``start_trials`` come from
            ``spec``).
        spec: the checked :class:`~torchrl_ratslam.experiments.protocol.ExperimentSpec`.
        goal_cells: the maze's goal cells (free-cell indices). num_cells: its free cells.
        goal_reward: the reward put at the goal for ``q_true``. max_nodes: node capacity of ``visits``.

    Example:
        >>> import torch
        >>> from torchrl_ratslam.agents import DynaDSR, EpsilonGreedy
        >>> from torchrl_ratslam.experiments.protocol import Arm, ExperimentSpec
        >>> from torchrl_ratslam.envs import BatchedMazeEnv
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_ratslam.transforms import RatSLAMTransform
        >>> arms = (Arm("latent", 1), Arm("direct"))
        >>> spec = ExperimentSpec("doors", arms, trials=1, simulations=1, snapshot_trials=(-1, 0, 1))
        >>> maze = BatchedMazeEnv(batch_size=2, layout="blodgett", frames_per_step=2, max_steps=10)
        >>> maze.set_schedule(spec.unrewarded_trials().tolist())
        >>> env = TransformedEnv(maze, RatSLAMTransform("maze"))
        >>> loop = ExperimentLoop(env, DynaDSR(32, batch_size=(2,)), EpsilonGreedy(0.3), spec=spec,
        ...                       goal_cells=maze.goal_cells, num_cells=maze.num_free_cells, progress=False)
        >>> res = loop.run()
        >>> res.escape_latency[:, 1].tolist()   # the direct stream starts at the reward onset (row 1)
        [-1, 10]
        >>> bool(torch.isnan(loop.snapshots["sr"][2]).any())   # after the last trial: taken for both
        False
    """

    def __init__(
        self,
        env,
        agent,
        policy=None,
        *,
        spec: ExperimentSpec,
        goal_cells,
        num_cells: int,
        goal_reward: float = 5.0,
        max_nodes: int = 128,
        **kwargs,
    ) -> None:
        if spec.num_streams != (env.batch_size[0] if len(env.batch_size) else 1):
            raise ValueError(
                f"ExperimentLoop: the env has batch {tuple(env.batch_size)}, the spec needs "
                f"{spec.num_streams} "
                f"streams ({len(spec.arms)} arms x {spec.simulations} simulations)"
            )
        super().__init__(env, agent, policy, trials=spec.rows, start_trials=spec.start_rows(), **kwargs)
        self.spec = spec
        B = self.n_env
        self.num_cells, self.max_nodes, self.goal_reward = int(num_cells), int(max_nodes), float(goal_reward)
        self.goal_mask = torch.zeros(self.num_cells, dtype=torch.bool)
        self.goal_mask[torch.as_tensor(goal_cells, dtype=torch.long)] = True
        self.success = torch.full((spec.rows, B), -1, dtype=torch.int64)
        self.reached = torch.zeros(B, dtype=torch.bool)
        self.visits = torch.zeros(B, self.max_nodes, self.num_cells, dtype=torch.int32)
        self.snapshot_rows = [spec.row_of_trial(t) for t in spec.snapshot_trials]
        self.snapshots: dict[str, torch.Tensor] = {}
        self.snapshot_taken = torch.zeros(len(self.snapshot_rows), B, dtype=torch.bool)
        start = self.start_trials
        for k, row in enumerate(self.snapshot_rows):  # rows before a stream's start: its initial state
            self._snapshot(k, start >= row)

    # ------------------------------------------------------------------------------ recording
    def goal_nodes(self) -> torch.Tensor:
        """``(B,)`` the node most often occupied in a goal cell so far (-1: none yet)."""
        at_goal = self.visits[:, :, self.goal_mask].sum(-1)  # (B, nodes)
        node = at_goal.argmax(-1)
        return torch.where(at_goal.amax(-1) > 0, node, torch.full_like(node, -1))

    def add_visits(self, node: torch.Tensor, cell: torch.Tensor) -> None:
        """Count ``(T, B)`` node / true-cell pairs (e.g. the pre-mapping tour) into ``visits``."""
        B = self.n_env
        node, cell = node.reshape(-1, B).long().cpu(), cell.reshape(-1, B).long().cpu()
        stream = torch.arange(B).expand_as(node)
        ok = (node >= 0) & (node < self.max_nodes) & (cell >= 0) & (cell < self.num_cells)
        self.visits.index_put_(
            (stream[ok], node[ok], cell[ok]), torch.ones(int(ok.sum()), dtype=torch.int32), accumulate=True
        )

    def _snapshot(self, k: int, streams: torch.Tensor) -> None:
        """Snapshot ``k`` of ``streams (B,)`` bool (the agent's read-outs, see :func:`agent_snapshot`)."""
        if not bool(streams.any()):
            return
        snap = agent_snapshot(self.agent, self.goal_nodes(), self.goal_reward)
        for key, value in snap.items():
            store = self._store(key, value.shape[1:])
            n = value.shape[1]
            store[k, streams, :n, : value.shape[2]] = value[streams]
        self.snapshot_taken[k] |= streams

    def _store(self, key: str, shape: torch.Size) -> torch.Tensor:
        """The ``(K, B, *shape)`` NaN-filled store of ``key``, padded when the agent has grown."""
        K, B = len(self.snapshot_rows), self.n_env
        old = self.snapshots.get(key)
        if old is not None and all(o >= s for o, s in zip(old.shape[2:], shape, strict=True)):
            return old
        size = (
            shape if old is None else torch.Size(max(o, s) for o, s in zip(old.shape[2:], shape, strict=True))
        )
        new = torch.full((K, B, *size), math.nan, dtype=torch.float32)
        if old is not None:
            new[(slice(None), slice(None), *(slice(0, o) for o in old.shape[2:]))] = old
        self.snapshots[key] = new
        return new

    def account_trials(self, data: TensorDictBase, active: torch.Tensor) -> None:
        """Record goal entries and node-to-cell visits of the step, then account the trials."""
        B = self.n_env
        cell = data.get(_TRUE_CELL, None)
        if cell is not None:
            cell = cell.reshape(B, -1)[:, -1].long().cpu()
            node = data.get(("next", "node")).reshape(B, -1)[:, -1].long().cpu()
            ok = active & (node >= 0) & (node < self.max_nodes) & (cell >= 0) & (cell < self.num_cells)
            idx = ok.nonzero().reshape(-1)
            self.visits[idx, node[idx], cell[idx]] += 1
            self.reached |= active & self.goal_mask[cell.clamp(0, self.num_cells - 1)]
        term = data.get(("next", "terminated"), None)
        if term is not None:
            self.reached |= active & term.reshape(B, -1).any(-1).cpu()
        super().account_trials(data, active)

    def on_trial_end(self, info: dict) -> None:
        """Close the success of the ended trials and take the snapshots due at the start of the next."""
        envs, rows = info["env"], info["trial"]
        self.success[rows, envs] = self.reached[envs].long()
        self.reached[envs] = False
        for k, row in enumerate(self.snapshot_rows):
            due = torch.zeros(self.n_env, dtype=torch.bool)
            due[envs[rows + 1 == row]] = True
            self._snapshot(k, due)
        super().on_trial_end(info)

    # ------------------------------------------------------------------------------ checkpoints
    def checkpoint_state(self) -> dict:
        state = super().checkpoint_state()
        state["experiment"] = {
            "success": self.success.clone(),
            "reached": self.reached.clone(),
            "visits": self.visits.clone(),
            "snapshot_taken": self.snapshot_taken.clone(),
            "snapshots": {k: v.clone() for k, v in self.snapshots.items()},
        }
        return state

    def load_checkpoint_state(self, state: dict, files: dict | None = None) -> None:
        exp = state.get("experiment")
        where = f"checkpoint in {str(self.checkpoint_dir)!r}"
        if not isinstance(exp, dict) or not {
            "success",
            "reached",
            "visits",
            "snapshot_taken",
            "snapshots",
        } <= set(exp):
            raise CheckpointError(
                f"{where} holds no experiment records (was it written by a plain training run?)"
            )
        shapes = {
            "success": self.success.shape,
            "reached": self.reached.shape,
            "visits": self.visits.shape,
            "snapshot_taken": self.snapshot_taken.shape,
        }
        for key, shape in shapes.items():
            v = exp[key]
            if not isinstance(v, torch.Tensor) or v.shape != shape:
                raise CheckpointError(
                    f"{where}: experiment record {key!r} is missing or not of shape {tuple(shape)}"
                )
        super().load_checkpoint_state(state, files)
        self.success, self.reached = exp["success"].clone(), exp["reached"].clone()
        self.visits, self.snapshot_taken = exp["visits"].clone(), exp["snapshot_taken"].clone()
        self.snapshots = {k: v.clone() for k, v in exp["snapshots"].items()}
