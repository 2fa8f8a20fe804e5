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
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import OneHot
from torchrl.envs import TransformedEnv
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
from torchrl_ratslam.experiments.checkpoint import (
    LEGACY_NAME,
    CheckpointError,
    has_checkpoint,
    read_checkpoint,
    read_pointer,
    write_checkpoint,
)
from torchrl_ratslam.experiments.eta import StepTimeModel

__all__ = [
    "TrainResult",
    "TrainingLoop",
    "train",
    "build_agent",
    "build_policy",
    "build_memory",
    "agent_config",
]

#: the RatSLAM map's file inside a checkpoint snapshot
MAP_FILE = "map.safetensors"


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

    :meth:`run` reads as the sequence: :meth:`read_resume_state`, seed the env, build the collector,
    :meth:`load_checkpoint_state` (when resuming), then for every collector batch :meth:`step`
    (:meth:`learn`: memory write, online update, replays; then :meth:`account_trials`),
    :meth:`log_trials` and :meth:`checkpoint_if_due`, and finally :meth:`result`.

    Extension points for subclasses (e.g. experiments that change the task between trials):

    * :meth:`on_trial_end` is called once per batch of trials that just ended (default: the
      ``on_trial_end`` callback);
    * :meth:`checkpoint_state` / :meth:`load_checkpoint_state` add entries to the checkpoint;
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
        checkpoint_dir: where the checkpoint (``checkpoint.json`` + ``checkpoints/<n>/``, safetensors +
            JSON, see :mod:`~torchrl_ratslam.experiments.checkpoint`) is written every ``checkpoint_every``
            trials completed by every simulation, and after the last; ``resume=True`` continues from it
            exactly (a folder without one: a fresh start). The snapshot is taken between two env steps:
            agent with its policy and random streams, memory, trial tables with the running trials, the
            torch random state, the RatSLAM map, the collector's pending observation and the base env's
            ``run_state()`` (an env with ``run_state()`` / ``load_run_state(state)``, as the package's
            envs have, resumes exactly; one without resumes with the restored observation but its own
            internal state as the fresh collector's reset left it).
        seed: seeds the env (``env.set_seed``) when given. memory_seed: seed of the replay sampler.
        on_trial_end: called with ``{"env": (k,), "trial": (k,), "escape_latency": (k,), "reward": (k,),
            "known_states": (k,)}`` for the trials that just ended.
        start_trials: per simulation, the trial row it starts at (default 0): rows before it are not run
            (``-1`` in the tables), e.g. direct agents next to latent ones whose first rows are unrewarded
            pre-exposure, so that row ``t`` is the same task for every simulation.
        pause_finished: finished simulations are also left out of the RatSLAM steps of the env's
            :class:`~torchrl_ratslam.transforms.RatSLAMTransform` and of the agent's Q-values (both
            ``set_active_streams``), so a batch whose simulations run different numbers of trials pays
            little for the finished ones.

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
        start_trials=None,
        pause_finished: bool = True,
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
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.checkpoint_info: dict[str, Any] = {}  # extra JSON for checkpoint.json (e.g. the run's config)
        self.checkpoint_every = int(checkpoint_every)
        self.resume, self.progress, self.seed = resume, progress, seed
        self.trial_end_callback = on_trial_end
        self.stats = _TrialStats.empty(self.trials, self.n_env)
        self.start_trials = _start_trials(start_trials, self.n_env, self.trials)
        self.stats.done = self.start_trials.clone()
        self.pause_finished = bool(pause_finished)
        self.agent_steps = 0  # agent-steps of the running simulations so far (the progress bar's count)
        self._ended_now = 0
        self._transform = None  # the env's RatSLAMTransform, found once (see _pause_finished)
        self.logged = 0  # trials [0, logged) of every simulation are logged
        self.checkpointed = 0  # ... and saved in the checkpoint
        self.bar = None
        self.eta = StepTimeModel()  # the progress bar's ETA (wall time per batched step vs running streams)
        self._last_step_at: float | None = None
        self._seconds_before = 0.0  # training time of earlier invocations (from the checkpoint)
        self.train_seconds_known = True  # False: resumed from a checkpoint that did not keep it
        self._run_started: float | None = None
        self._run_seconds = 0.0
        self._bar_refreshed_at = 0.0
        self.collector: Collector | None = None

    def _table_memory(self, replay_batch_size: int, memory_seed: int):
        table = TransitionTable(
            self.agent.n_states, self.agent.num_actions, batch_size=self.batch, device=self.agent.device
        )
        return make_table_buffer(table, replay_batch_size, seed=memory_seed)

    # ------------------------------------------------------------------------------------- the loop
    def run(self) -> TrainResult:
        """Read the checkpoint (``resume``), seed the env, build the collector, restore the snapshot into
        it, then run the collector until every simulation finished its trials."""
        resumed = self.read_resume_state()
        if self.seed is not None:
            self.env.set_seed(int(self.seed))
        with self._acting_with_env_encoding():
            self.collector = self._collector()
            if resumed is not None:
                self.load_checkpoint_state(*resumed)
            else:
                self.logged = self.checkpointed = self.completed_by_all()
            if self.resume:
                _trim_logs(self.logger, self.logged)
            self._pause_finished()  # a resumed run leaves its finished simulations out from the start
            self.bar = self._progress_bar()
            self._run_started = time.perf_counter()
            try:
                batches = iter(self.collector)
                while not self.finished:
                    self.step(next(batches))
                    self.log_trials()
                    self.checkpoint_if_due()
            finally:
                self._run_seconds = self.train_seconds - self._seconds_before
                self._run_started = None
                self.collector.shutdown()
                self.bar.close()
                self._resume_all_streams()
        return self.result()

    @property
    def train_seconds(self) -> float:
        """Wall seconds spent training this run, over every invocation that led to the current state: those
        of the checkpoint it resumed from (work lost to a crash after that checkpoint is not counted) plus
        this invocation's so far."""
        now = self._run_seconds if self._run_started is None else time.perf_counter() - self._run_started
        return self._seconds_before + now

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
        n_active = int(active.sum())
        now = time.perf_counter()  # a loop iteration: the previous step's work and this collector batch
        if self._last_step_at is not None:
            self.eta.add(now - self._last_step_at, n_active)
        self._last_step_at = now
        data = _agent_major(data, self.batch)  # (*batch, 1)
        self.learn(data, active)
        self.account_trials(data, active)
        self.agent_steps += n_active
        self._pause_finished()
        self._update_bar(n_active)

    def _pause_finished(self) -> None:
        """Leave the finished simulations out of the transform's next RatSLAM step and of the agent's
        Q-values (``pause_finished``; their actions are never used)."""
        if not self.pause_finished:
            return
        if self._transform is None:
            self._transform = _ratslam_transform(self.env) or False
        running = self.stats.done < self.trials
        mask = None if bool(running.all()) else running.reshape(self.batch)
        transform = self._transform
        if transform and hasattr(transform, "set_active_streams"):
            transform.set_active_streams(mask)
        if hasattr(self.agent, "set_active_streams"):
            self.agent.set_active_streams(mask)

    def _resume_all_streams(self) -> None:
        """After the run: the env's transform and the agent act on every stream again."""
        for owner in (self._transform, self.agent):
            if owner is not None and owner is not False and hasattr(owner, "set_active_streams"):
                owner.set_active_streams(None)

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
        self._ended_now = self.stats.account(data, active, n_known, self.on_trial_end)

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
        ran = lat[t] >= 0  # simulations that start at a later row did not run this one
        if not bool(ran.any()):
            return
        self.logger.log_scalar("escape_latency", float(lat[t][ran].double().mean()), step=t)
        self.logger.log_scalar("reward", float(rew[t][ran].mean()), step=t)
        self.logger.log_scalar("known_states", float(known[t][ran].double().mean()), step=t)
        if self.log_per_env:
            for b in ran.nonzero().reshape(-1).tolist():
                self.logger.log_scalar(f"env{b}/escape_latency", int(lat[t, b]), step=t)
                self.logger.log_scalar(f"env{b}/reward", float(rew[t, b]), step=t)
                self.logger.log_scalar(f"env{b}/known_states", int(known[t, b]), step=t)

    # --------------------------------------------------------------------------- checkpoints
    def checkpoint_if_due(self) -> None:
        """Save every ``checkpoint_every`` trials completed by all simulations, and after the last one."""
        completed = self.completed_by_all()
        due = completed - self.checkpointed >= self.checkpoint_every or completed == self.trials
        if self.checkpoint_dir is not None and due and completed > self.checkpointed:
            self.checkpointed = completed
            self.save_checkpoint()

    def save_checkpoint(self) -> None:
        """Write :meth:`checkpoint_state` (and the RatSLAM map, when the env has a
        :class:`~torchrl_ratslam.transforms.RatSLAMTransform`) as one checkpoint of ``checkpoint_dir``,
        atomically (:func:`~torchrl_ratslam.experiments.checkpoint.write_checkpoint`): killed at any
        moment, the folder holds the old or the new snapshot, whole."""
        transform = _ratslam_transform(self.env)
        files = {MAP_FILE: transform.save} if transform is not None and transform.slam is not None else {}
        info = {
            "trials": self.trials,
            "simulations": self.n_env,
            "trials_completed": self.stats.done.tolist(),
            **self.checkpoint_info,
        }
        write_checkpoint(self.checkpoint_dir, self.checkpoint_state(), files, info)

    def checkpoint_state(self) -> dict:
        """What a checkpoint holds: one consistent snapshot between two env steps (agent with its policy
        and random streams, replay memory, trial tables including the running trials, the torch random
        state, the env's own run state and the collector's pending observation). A subclass adds its own
        entries to this dict (tensors, numbers, strings and containers of them)."""
        return {
            "agent": self.agent.state_dict(),
            "memory": self.memory.state_dict(),
            "stats": self.stats.state(),
            "loop": {
                "trials": self.trials,
                "n_env": self.n_env,
                "logged": self.logged,
                "checkpointed": self.checkpointed,
                "agent_steps": self.agent_steps,
                "train_seconds": self.train_seconds,
            },
            "rng": {"torch": torch.get_rng_state()},
            "env": _env_run_state(self.env),
            "carrier": _carrier_state(self.collector),
        }

    def read_resume_state(self) -> tuple[dict, dict] | None:
        """With ``resume=True``: the checkpoint of ``checkpoint_dir`` (state, extra file paths), read and
        checked before anything is built; None when there is none yet (a fresh start)."""
        if not self.resume or self.checkpoint_dir is None:
            return None
        if not has_checkpoint(self.checkpoint_dir):
            if (self.checkpoint_dir / LEGACY_NAME).exists():
                read_pointer(self.checkpoint_dir)  # an old pickle checkpoint.pt is refused, not ignored
            return None
        state, files = read_checkpoint(self.checkpoint_dir)
        loop = state.get("loop")
        if not isinstance(loop, dict) or not {"trials", "n_env", "logged", "checkpointed"} <= set(loop):
            raise CheckpointError(f"checkpoint in {str(self.checkpoint_dir)!r} holds no training-loop state")
        if int(loop["n_env"]) != self.n_env or int(loop["trials"]) > self.trials:
            raise CheckpointError(
                f"checkpoint in {str(self.checkpoint_dir)!r} holds {loop['trials']} trials x {loop['n_env']} "
                f"envs; cannot resume into trials={self.trials} with {self.n_env} envs"
            )
        return state, files

    def load_checkpoint_state(self, state: dict, files: dict | None = None) -> None:
        """Restore :meth:`checkpoint_state`'s dict (and the map file among ``files``) after the collector
        was built: the env and the collector continue exactly where the snapshot was taken."""
        self.agent.load_state_dict(state["agent"])
        self.memory.load_state_dict(state["memory"])
        self.stats.load_state(state["stats"], self.trials, f"checkpoint in {str(self.checkpoint_dir)!r}")
        self.logged, self.checkpointed = int(state["loop"]["logged"]), int(state["loop"]["checkpointed"])
        self.agent_steps = int(state["loop"].get("agent_steps", 0))
        before = state["loop"].get("train_seconds")  # None: a checkpoint from before it was kept
        self._seconds_before = float(before or 0.0)
        self.train_seconds_known = before is not None
        torch.set_rng_state(state["rng"]["torch"])
        transform = _ratslam_transform(self.env)
        if transform is not None and MAP_FILE in (files or {}):
            transform.load(files[MAP_FILE])
        _load_env_run_state(self.env, state.get("env"))
        _load_carrier_state(self.collector, state.get("carrier"))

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
        """Agent-steps of the whole batch (every running simulation's env steps), with a total that is
        re-estimated as trials end (:meth:`estimated_total_steps`). The ETA is the fitted
        :class:`~torchrl_ratslam.experiments.eta.StepTimeModel` applied to each running simulation's
        remaining steps (:meth:`remaining_steps`), so it counts the tail that the slowest simulation runs
        alone; the postfix also shows the trials done by the slowest simulation."""
        bar = tqdm(
            total=self.estimated_total_steps(),
            initial=self.agent_steps,
            disable=not self.progress,
            desc="agent-steps",
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]",
        )
        bar.set_postfix_str(self._bar_postfix(), refresh=False)
        return bar

    def _bar_postfix(self) -> str:
        left = self.eta.remaining_seconds(self.remaining_steps().tolist())
        eta = "ETA ?" if left is None else f"ETA {tqdm.format_interval(left)}"
        return f"{eta}, trials {self.completed_by_all()}/{self.trials} (slowest simulation)"

    def remaining_steps(self) -> torch.Tensor:
        """``(n_env,)`` int64: the estimated env steps left to each simulation, its remaining trials at the
        mean latency of its last (up to 5) completed trials (the env's ``max_steps`` when it has none) minus
        the running trial's steps so far (0 for a finished simulation)."""
        st = self.stats
        base = _base_env(self.env)
        cap = getattr(getattr(base, "config", None), "max_steps", None) or getattr(base, "max_steps", None)
        cap = int(self.max_steps or cap or 1000)
        done = st.done.clamp(max=self.trials)
        out = torch.zeros(self.n_env, dtype=torch.int64)
        for b in range(self.n_env):
            left = self.trials - int(done[b])
            if left <= 0:
                continue
            rows = st.lat[max(int(self.start_trials[b]), int(done[b]) - 5) : int(done[b]), b]
            mean = float(rows.double().mean()) if len(rows) else float(cap)
            out[b] = max(0, int(round(mean * left)) - int(st.steps[b]))
        return out

    def estimated_total_steps(self) -> int:
        """Agent-steps of the whole run: those taken so far plus every simulation's
        :meth:`remaining_steps`."""
        return self.agent_steps + int(self.remaining_steps().sum())

    def _update_bar(self, steps: int) -> None:
        if self.bar is None or self.bar.disable:
            return
        now = time.monotonic()
        if self._ended_now or now - self._bar_refreshed_at >= 2.0:  # trials ended, and every 2 s
            self._bar_refreshed_at = now
            self.bar.total = self.estimated_total_steps()
            self.bar.set_postfix_str(self._bar_postfix(), refresh=False)
        self.bar.update(steps)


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


def _start_trials(start_trials, n_env: int, trials: int) -> torch.Tensor:
    """``start_trials`` as ``(n_env,)`` int64 in ``[0, trials)`` (None: all 0), checked."""
    if start_trials is None:
        return torch.zeros(n_env, dtype=torch.int64)
    st = torch.as_tensor(start_trials)
    if st.dim() == 0:
        st = st.expand(n_env)
    if st.is_floating_point() or st.dtype == torch.bool or st.shape != (n_env,):
        raise ValueError(f"start_trials: expected {n_env} integers (one per simulation), got {st.tolist()}")
    if bool(((st < 0) | (st >= trials)).any()):
        raise ValueError(f"start_trials: expected rows in [0, {trials}), got {st.tolist()}")
    return st.to(torch.int64).clone()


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

    def state(self) -> dict[str, torch.Tensor]:
        """Every table and running counter (for checkpoints)."""
        return {k: getattr(self, k).clone() for k in self.__dataclass_fields__}

    def load_state(self, state: dict, trials: int, where: str) -> None:
        """Install :meth:`state` of a run with at most ``trials`` trials (the tables are extended to
        ``trials`` rows); checked first, so a mismatch changes nothing."""
        n_env = self.done.shape[0]
        want = {
            "lat": torch.int64,
            "rew": torch.float32,
            "known": torch.int64,
            "done": torch.int64,
            "steps": torch.int64,
            "reward_sum": torch.float64,
        }
        for key, dtype in want.items():
            v = state.get(key)
            table = key in ("lat", "rew", "known")
            ok = (
                isinstance(v, torch.Tensor)
                and v.dtype == dtype
                and (
                    (v.dim() == 2 and v.shape[1] == n_env and v.shape[0] <= trials)
                    if table
                    else v.shape == (n_env,)
                )
            )
            if not ok:
                raise CheckpointError(
                    f"{where}: trial table 'stats.{key}' is missing or of the wrong shape/dtype"
                )
        for key in want:
            v = state[key]
            if key in ("lat", "rew", "known"):
                getattr(self, key)[: v.shape[0]] = v
            else:
                setattr(self, key, v.clone())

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


# ------------------------------------------------------------------------------ snapshot helpers
def _ratslam_transform(env):
    """The env's RatSLAMTransform, or None."""
    from torchrl_ratslam.transforms import find_ratslam_transform

    try:
        return find_ratslam_transform(env)
    except ValueError:
        return None


def _base_env(env):
    return env.base_env if isinstance(env, TransformedEnv) else env


def _env_run_state(env) -> dict | None:
    """The base env's ``run_state()`` (positions, step counters, random generator: what an exact resume
    needs), or None for an env without one (it then resumes with fresh episodes, see ``TrainingLoop``)."""
    base = _base_env(env)
    get = getattr(base, "run_state", None)
    if get is None:
        warnings.warn(
            f"{type(base).__name__} has no run_state(): a resumed run restarts from the checkpoint with the "
            "env's internal state (positions, random generator) as a fresh reset leaves it, so it is not "
            "exact; give the env run_state() / load_run_state(state) for an exact resume",
            stacklevel=3,
        )
        return None
    return get()


def _load_env_run_state(env, state: dict | None) -> None:
    base = _base_env(env)
    if state is None:
        return
    load = getattr(base, "load_run_state", None)
    if load is None:
        raise CheckpointError(
            f"the checkpoint holds an env run state but {type(base).__name__} has no load_run_state()"
        )
    load(state)


def _carrier_state(collector: Collector | None) -> dict | None:
    """The collector's pending observation (what the policy acts on next), as nested tensors."""
    carrier = getattr(collector, "_carrier", None)
    if carrier is None:
        return None
    return {
        "/".join(k if isinstance(k, tuple) else (k,)): v
        for k, v in carrier.items(include_nested=True, leaves_only=True)
    }


def _load_carrier_state(collector: Collector, state: dict | None) -> None:
    """Put a saved pending observation back into a fresh collector (built with a reset, which the env's
    restored run state and map have replaced)."""
    if state is None:
        return
    carrier = getattr(collector, "_carrier", None)
    if carrier is None:
        raise CheckpointError(
            "this torchrl Collector keeps no _carrier: cannot restore its pending observation"
        )
    for key, value in state.items():
        nested = tuple(key.split("/"))
        carrier.set(nested if len(nested) > 1 else nested[0], value.to(carrier.device or value.device))


def _trim_logs(logger, logged: int) -> None:
    """A resumed run re-logs the trials after its checkpoint: drop them (and torn lines) from a TorchRL
    CSV logger's files first, so the logs equal those of an uninterrupted run."""
    from torchrl.record.loggers.csv import CSVLogger

    from torchrl_ratslam.experiments.run_record import trim_csv_logs

    if isinstance(logger, CSVLogger):
        trim_csv_logs(Path(logger.experiment.log_dir), logged)
