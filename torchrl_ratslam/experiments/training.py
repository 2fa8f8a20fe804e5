"""The generic trial loop: any TorchRL env whose observations carry ``node`` (+ masks) -> agent learning.

``train`` (a thin wrapper around :class:`TrainingLoop`, whose methods are the loop's steps) steps the
env through :class:`torchrl.collectors.Collector` one step per env at a time, writes each transition to
the replay memory (the (state, action) table by default), makes the agent learn (online update, then
``replays_per_step`` replays of ``replay_batch_size``), and keeps per-trial statistics (escape latency =
steps to the goal or ``max_steps``, total reward, known states). A trial is an episode. With an env batch
``[B]`` (B simulations, B agents in one tensor program) every simulation runs its own trials; a simulation
that finished ``trials`` trials is frozen (no more memory writes or updates) until the others finish.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import OneHot
from tqdm.auto import tqdm

from torchrl_ratslam.agents.factory import agent_config, build_agent, build_memory, build_policy
from torchrl_ratslam.agents.memory import (
    WRITE_MASK_KEY,
    TransitionTable,
    is_table_buffer,
    make_table_buffer,
    memory_extend,
    memory_sample,
)
from torchrl_ratslam.ratslam.io import fsync_dir

__all__ = [
    "TrainResult",
    "TrainingLoop",
    "train",
    "build_agent",
    "build_policy",
    "build_memory",
    "agent_config",
]

CHECKPOINT_NAME = "checkpoint.pt"


@dataclass
class TrainResult:
    """Per-trial statistics, each ``(trials, *batch_size)``; ``-1`` marks trials that were not run."""

    escape_latency: torch.Tensor
    reward: torch.Tensor
    known_states: torch.Tensor
    trials_completed: torch.Tensor

    def rows(self) -> list[dict]:
        """One dict per (env, trial) for CSV/pandas: env, trial, escape_latency, reward, known_states."""
        lat = self.escape_latency.reshape(self.escape_latency.shape[0], -1)
        rew = self.reward.reshape(lat.shape)
        known = self.known_states.reshape(lat.shape)
        return [
            {
                "env": b,
                "trial": t,
                "escape_latency": int(lat[t, b]),
                "reward": float(rew[t, b]),
                "known_states": int(known[t, b]),
            }
            for b in range(lat.shape[1])
            for t in range(lat.shape[0])
            if lat[t, b] >= 0
        ]


def _action_encoding(env) -> str:
    spec = env.full_action_spec[env.action_key]
    return "one_hot" if isinstance(spec, OneHot) else "categorical"


class TrainingLoop:
    """The trial loop behind :func:`train`, one method per step (see the module docstring).

    :meth:`run` reads as the sequence: :meth:`resume_from_checkpoint`, seed the env, then for every
    collector batch :meth:`step` (:meth:`learn`: memory write, online update, replays; then
    :meth:`account_trials`), :meth:`log_trials` and :meth:`checkpoint_if_due`, and finally :meth:`result`.

    Extension points for subclasses (e.g. experiments that change the task between trials):

    * :meth:`on_trial_end` is called once per batch of trials that just ended (default: the
      ``on_trial_end`` callback);
    * :meth:`checkpoint_state` / :meth:`load_checkpoint_state` add entries to ``checkpoint.pt``;
    * :meth:`log_trials` writes the per-trial scalars of completed trials.

    Args:
        env: a TorchRL env (batch ``[]`` or ``[B]``, matching ``agent.batch_size``) whose observations carry
            ``node`` (int64), optionally ``num_nodes`` and the masks used by the policy.
        agent: a :class:`~torchrl_ratslam.agents.NodeAgent` (``TabularSR``, ``DynaDSR``, ``DynaQ``,
            ``DQNAgent``).
        policy: replaces ``agent.policy`` when given (an :class:`~torchrl_ratslam.agents.ActionPolicy`).
        trials: trials per simulation. max_steps: step limit per trial (a ``StepCounter`` added by the
            collector); ``None`` relies on the env's own truncation.
        memory: a ``TensorDictReplayBuffer`` (default: the (state, action) table with
            ``replay_batch_size``); see ``make_table_buffer`` / ``make_fifo_buffer``.
        replays_per_step: replays after each env step (the thesis: 1).
        logger: a TorchRL logger (e.g. ``torchrl.record.loggers.csv.CSVLogger``): per trial
            ``escape_latency``, ``reward``, ``known_states`` (means over simulations), ``env{b}/...`` if
            ``log_per_env``.
        checkpoint_dir: where ``checkpoint.pt`` is written every ``checkpoint_every`` trials;
            ``resume=True`` continues from it (agent, policy, memory, random streams, trial counters).
        seed: seeds the env (``env.set_seed``) when given. memory_seed: seed of the replay sampler.
        on_trial_end: called with ``{"env": (k,), "trial": (k,), "escape_latency": (k,), "reward": (k,),
            "known_states": (k,)}`` for the trials that just ended.

    Example:
        >>> from torchrl_ratslam.agents import EpsilonGreedy, TabularSR
        >>> from torchrl_ratslam.envs import GraphEnv
        >>> class CountingLoop(TrainingLoop):
        ...     ended = 0
        ...     def on_trial_end(self, info):
        ...         self.ended += len(info["trial"])
        >>> loop = CountingLoop(GraphEnv.open_field(3, 3, goal=8, start=0), TabularSR(9), EpsilonGreedy(0.1),
        ...                     trials=2, max_steps=50, progress=False)
        >>> loop.run().escape_latency.shape, loop.ended
        (torch.Size([2]), 2)
    """

    def __init__(
        self,
        env,
        agent,
        policy=None,
        *,
        trials: int,
        max_steps: int | None = None,
        memory=None,
        replay_batch_size: int = 32,
        replays_per_step: int = 1,
        logger=None,
        checkpoint_dir: str | os.PathLike | None = None,
        checkpoint_every: int = 1,
        resume: bool = False,
        progress: bool = True,
        seed: int | None = None,
        memory_seed: int = 0,
        on_trial_end: Callable[[dict], None] | None = None,
        log_per_env: bool = False,
    ) -> None:
        _check_arguments(trials, max_steps, replay_batch_size, replays_per_step, checkpoint_every)
        self.batch = torch.Size(env.batch_size)
        if tuple(self.batch) != tuple(agent.batch_size):
            raise ValueError(
                f"env.batch_size {tuple(self.batch)} must equal agent.batch_size {tuple(agent.batch_size)} "
                "(one agent per simulation)"
            )
        if policy is not None:
            agent.policy = policy
        self.env, self.agent = env, agent
        self.n_env = self.batch[0] if self.batch else 1
        self.trials = int(trials)
        self.max_steps = max_steps
        self.memory = memory if memory is not None else self._table_memory(replay_batch_size, memory_seed)
        self.table_memory = is_table_buffer(self.memory)
        self.replays_per_step = int(replays_per_step)
        self.logger, self.log_per_env = logger, log_per_env
        self.checkpoint_path = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir is not None else None
        self.checkpoint_every = int(checkpoint_every)
        self.resume, self.progress, self.seed = resume, progress, seed
        self.trial_end_callback = on_trial_end
        self.stats = _TrialStats.empty(self.trials, self.n_env)
        self.logged = 0  # trials [0, logged) of every simulation are logged
        self.checkpointed = 0  # ... and saved in the checkpoint
        self.bar = None

    def _table_memory(self, replay_batch_size: int, memory_seed: int):
        table = TransitionTable(
            self.agent.n_states, self.agent.num_actions, batch_size=self.batch, device=self.agent.device
        )
        return make_table_buffer(table, replay_batch_size, seed=memory_seed)

    # ------------------------------------------------------------------------------------- the loop
    def run(self) -> TrainResult:
        """Resume, seed the env, run the collector until every simulation finished its trials."""
        self.resume_from_checkpoint()
        if self.seed is not None:
            self.env.set_seed(int(self.seed))
        with self._acting_with_env_encoding():
            collector = self._collector()
            self.logged = self.checkpointed = self.completed_by_all()
            self.bar = self._progress_bar()
            try:
                for data in collector:
                    if self.finished:
                        break
                    self.step(data)
                    self.log_trials()
                    self.checkpoint_if_due()
                    if self.finished:
                        break
            finally:
                collector.shutdown()
                self.bar.close()
        return self.result()

    @property
    def finished(self) -> bool:
        """Every simulation completed its ``trials``."""
        return bool((self.stats.done >= self.trials).all())

    def completed_by_all(self) -> int:
        """Trials completed by every simulation (the slowest one), at most ``trials``."""
        return int(self.stats.done.min().clamp(max=self.trials))

    def step(self, data: TensorDictBase) -> None:
        """One collector batch (one env step per simulation): learn from it, then account the trials."""
        active = self.stats.done < self.trials  # (n_env,): finished simulations are frozen
        data = _agent_major(data, self.batch)  # (*batch, 1)
        self.learn(data, active)
        self.account_trials(data, active)

    def learn(self, data: TensorDictBase, active: torch.Tensor) -> None:
        """Write the transitions of the ``active`` simulations to memory, observe them, then replay."""
        act_arg = active if self.batch else active[0]
        if self.table_memory:
            data.set(WRITE_MASK_KEY, act_arg.reshape(*self.batch, 1).expand(data.shape))
        memory_extend(self.memory, data, self.batch)
        self.agent.observe(data, act_arg)
        for _ in range(self.replays_per_step):
            self.agent.update(memory_sample(self.memory, self.batch), act_arg)

    def account_trials(self, data: TensorDictBase, active: torch.Tensor) -> None:
        """Add the step to the running trials; close the ones that ended (escape latency, reward, known
        states) and report them to :meth:`on_trial_end`."""
        n_known = _known_states(data, self.n_env, self.memory, self.table_memory)
        ended = self.stats.account(data, active, n_known, self.on_trial_end)
        if ended:
            self.bar.update(ended)

    def on_trial_end(self, info: dict) -> None:
        """Hook, called with the trials that just ended (see ``on_trial_end`` in the class docstring)."""
        if self.trial_end_callback is not None:
            self.trial_end_callback(info)

    # ------------------------------------------------------------------------------- logging
    def log_trials(self) -> None:
        """Log the trials every simulation completed since the last call."""
        completed = self.completed_by_all()
        if self.logger is not None:
            for t in range(self.logged, completed):
                self._log_trial(t)
        self.logged = max(self.logged, completed)

    def _log_trial(self, t: int) -> None:
        lat, rew, known = self.stats.lat, self.stats.rew, self.stats.known
        self.logger.log_scalar("escape_latency", float(lat[t].double().mean()), step=t)
        self.logger.log_scalar("reward", float(rew[t].mean()), step=t)
        self.logger.log_scalar("known_states", float(known[t].double().mean()), step=t)
        if self.log_per_env:
            for b in range(self.n_env):
                self.logger.log_scalar(f"env{b}/escape_latency", int(lat[t, b]), step=t)
                self.logger.log_scalar(f"env{b}/reward", float(rew[t, b]), step=t)
                self.logger.log_scalar(f"env{b}/known_states", int(known[t, b]), step=t)

    # --------------------------------------------------------------------------- checkpoints
    def checkpoint_if_due(self) -> None:
        """Save every ``checkpoint_every`` trials completed by all simulations, and after the last one."""
        completed = self.completed_by_all()
        due = completed - self.checkpointed >= self.checkpoint_every or completed == self.trials
        if self.checkpoint_path is not None and due and completed > self.checkpointed:
            self.save_checkpoint()
            self.checkpointed = completed

    def save_checkpoint(self) -> None:
        """Write :meth:`checkpoint_state` to ``checkpoint.pt`` atomically: a temporary file in the same
        folder, flushed to disk, renamed over the old checkpoint, then the folder flushed too (a crash
        leaves the old or the new checkpoint, never a partial one)."""
        path = self.checkpoint_path
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        try:
            with open(tmp, "wb") as f:
                torch.save(self.checkpoint_state(), f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        fsync_dir(path.parent)

    def checkpoint_state(self) -> dict:
        """What a checkpoint holds; a subclass adds its own entries to this dict."""
        return {
            "agent": self.agent.state_dict(),
            "memory": self.memory.state_dict(),
            "escape_latency": self.stats.lat,
            "reward": self.stats.rew,
            "known_states": self.stats.known,
            "trials_completed": self.stats.done,
        }

    def resume_from_checkpoint(self) -> None:
        """With ``resume=True`` and an existing ``checkpoint.pt``, continue from it."""
        path = self.checkpoint_path
        if self.resume and path is not None and path.exists():
            self.load_checkpoint_state(read_checkpoint(path, self.agent.device))

    def load_checkpoint_state(self, state: dict) -> None:
        """Restore agent, memory and trial statistics from :meth:`checkpoint_state`'s dict."""
        self.agent.load_state_dict(state["agent"])
        self.memory.load_state_dict(state["memory"])
        t_saved, n_saved = state["escape_latency"].shape[:2]
        if t_saved > self.trials or n_saved != self.n_env:
            raise ValueError(
                f"checkpoint {self.checkpoint_path} holds {t_saved} trials x {n_saved} "
                f"envs; cannot resume into trials={self.trials} with {self.n_env} envs"
            )
        self.stats.lat[:t_saved] = state["escape_latency"]
        self.stats.rew[:t_saved] = state["reward"]
        self.stats.known[:t_saved] = state["known_states"]
        self.stats.done = state["trials_completed"].clone()

    # ---------------------------------------------------------------------------------- helpers
    def result(self) -> TrainResult:
        """The statistics so far, shaped ``(trials, *batch)``."""
        shape = (self.trials, *self.batch)
        done = self.stats.done
        return TrainResult(
            self.stats.lat.reshape(shape),
            self.stats.rew.reshape(shape),
            self.stats.known.reshape(shape),
            done.reshape(self.batch) if self.batch else done[0],
        )

    @contextmanager
    def _acting_with_env_encoding(self):
        """The policy acts with the env's action encoding inside, and gets its own back afterwards."""
        outer = self.agent.policy
        own_encoding = outer.action_encoding
        outer.action_encoding = _action_encoding(self.env)
        try:
            yield
        finally:
            outer.action_encoding = own_encoding

    def _collector(self) -> Collector:
        return Collector(
            self.env,
            self.agent,
            frames_per_batch=self.n_env,
            total_frames=-1,
            max_frames_per_traj=self.max_steps,
            use_buffers=False,
            auto_register_policy_transforms=False,
        )

    def _progress_bar(self):
        return tqdm(
            total=self.trials * self.n_env,
            initial=int(self.stats.done.clamp(max=self.trials).sum()),
            disable=not self.progress,
            desc="trials",
            unit="trial",
        )


def train(
    env,
    agent,
    policy=None,
    *,
    trials: int,
    max_steps: int | None = None,
    memory=None,
    replay_batch_size: int = 32,
    replays_per_step: int = 1,
    logger=None,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_every: int = 1,
    resume: bool = False,
    progress: bool = True,
    seed: int | None = None,
    memory_seed: int = 0,
    on_trial_end: Callable[[dict], None] | None = None,
    log_per_env: bool = False,
) -> TrainResult:
    """Run ``trials`` trials of ``agent`` on ``env`` and return the per-trial statistics.

    ``TrainingLoop(...).run()`` with the same arguments (documented there); subclass
    :class:`TrainingLoop` to change a step of the loop.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_ratslam.agents import DynaDSR, EpsilonGreedy
        >>> from torchrl_ratslam.envs import BatchedMazeEnv
        >>> from torchrl_ratslam.transforms import RatSLAMTransform
        >>> maze = BatchedMazeEnv(batch_size=1, layout="blodgett", frames_per_step=2, max_steps=20)
        >>> env = TransformedEnv(maze, RatSLAMTransform("maze"))
        >>> result = train(env, DynaDSR(32, batch_size=(1,)), EpsilonGreedy(0.3), trials=2, progress=False)
        >>> result.escape_latency.shape
        torch.Size([2, 1])
    """
    loop = TrainingLoop(
        env,
        agent,
        policy,
        trials=trials,
        max_steps=max_steps,
        memory=memory,
        replay_batch_size=replay_batch_size,
        replays_per_step=replays_per_step,
        logger=logger,
        checkpoint_dir=checkpoint_dir,
        checkpoint_every=checkpoint_every,
        resume=resume,
        progress=progress,
        seed=seed,
        memory_seed=memory_seed,
        on_trial_end=on_trial_end,
        log_per_env=log_per_env,
    )
    return loop.run()


def _check_arguments(trials, max_steps, replay_batch_size, replays_per_step, checkpoint_every) -> None:
    if int(trials) < 1:
        raise ValueError(f"trials: expected >= 1, got {trials}")
    if max_steps is not None and int(max_steps) < 1:
        raise ValueError(f"max_steps: expected >= 1 or None, got {max_steps}")
    if int(replay_batch_size) < 1:
        raise ValueError(f"replay_batch_size: expected >= 1, got {replay_batch_size}")
    if int(replays_per_step) < 0:
        raise ValueError(f"replays_per_step: expected >= 0, got {replays_per_step}")
    if int(checkpoint_every) < 1:
        raise ValueError(f"checkpoint_every: expected >= 1, got {checkpoint_every}")


def _agent_major(data: TensorDictBase, batch: torch.Size) -> TensorDictBase:
    """Collector output -> (*batch, T)."""
    if batch:
        if data.batch_size[0] != batch[0]:
            data = data.transpose(0, 1)
        return data.reshape(batch[0], -1)
    return data.reshape(-1)


def _known_states(data, n_env: int, memory, table_memory: bool) -> torch.Tensor:
    """Known states per simulation (n_env,): the transform's ``num_nodes`` if present, else the table
    memory's state count, else one more than the largest node index seen in this step."""
    num_nodes = data.get(("next", "num_nodes"), None)
    if num_nodes is not None:
        return num_nodes.reshape(n_env, -1)[:, -1].long()
    if table_memory:
        return memory.storage.table.num_states.reshape(-1).clone()
    return (
        torch.maximum(
            data.get("node").reshape(n_env, -1).amax(-1),
            data.get(("next", "node")).reshape(n_env, -1).amax(-1),
        )
        + 1
    )


@dataclass
class _TrialStats:
    """Per-simulation trial bookkeeping: results ``lat, rew, known (trials, n_env)`` (-1 / NaN: not run),
    completed trials ``done (n_env,)`` and the running trial's ``steps`` and ``reward_sum (n_env,)``."""

    lat: torch.Tensor
    rew: torch.Tensor
    known: torch.Tensor
    done: torch.Tensor
    steps: torch.Tensor
    reward_sum: torch.Tensor

    @classmethod
    def empty(cls, trials: int, n_env: int) -> _TrialStats:
        return cls(
            lat=torch.full((trials, n_env), -1, dtype=torch.int64),
            rew=torch.full((trials, n_env), float("nan")),
            known=torch.full((trials, n_env), -1, dtype=torch.int64),
            done=torch.zeros(n_env, dtype=torch.int64),
            steps=torch.zeros(n_env, dtype=torch.int64),
            reward_sum=torch.zeros(n_env, dtype=torch.float64),
        )

    def account(
        self, data, active: torch.Tensor, n_known: torch.Tensor, on_trial_end: Callable[[dict], None]
    ) -> int:
        """Add one step (``data (*batch, 1)``) for the ``active (n_env,)`` simulations; close the trials
        that ended (done), report them to ``on_trial_end`` and return how many ended."""
        n_env = active.shape[0]
        r = data.get(("next", "reward")).reshape(n_env, -1).sum(-1).double()
        ended = data.get(("next", "done")).reshape(n_env, -1).any(-1) & active
        self.steps += active.long()
        self.reward_sum += r * active.double()
        if not bool(ended.any()):
            return 0
        envs = ended.nonzero().reshape(-1)
        tr = self.done[envs]
        self.lat[tr, envs] = self.steps[envs]
        self.rew[tr, envs] = self.reward_sum[envs].float()
        self.known[tr, envs] = n_known[envs]
        on_trial_end(
            {
                "env": envs.clone(),
                "trial": tr.clone(),
                "escape_latency": self.steps[envs].clone(),
                "reward": self.reward_sum[envs].clone(),
                "known_states": n_known[envs].clone(),
            }
        )
        self.done[envs] += 1
        self.steps[envs] = 0
        self.reward_sum[envs] = 0.0
        return int(envs.numel())


def read_checkpoint(path: str | os.PathLike, device: Any = "cpu") -> dict:
    """The dict of a ``checkpoint.pt``, read with ``torch.load(weights_only=True)``: tensors, numbers,
    strings and containers only, so a file from elsewhere cannot run code (a pickled object or
    function is refused). Raises ``ValueError`` naming the file when it is not a checkpoint."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # UnpicklingError for foreign objects, RuntimeError / EOFError for damage
        raise ValueError(
            f"checkpoint {str(path)!r} is not a torchrl-ratslam checkpoint or is damaged "
            f"(only tensors, numbers, strings and containers are read): {type(e).__name__}: {e}"
        ) from None
    if not isinstance(state, dict) or not {"agent", "memory", "escape_latency"} <= set(state):
        raise ValueError(f"checkpoint {str(path)!r} does not hold a training checkpoint")
    return state
