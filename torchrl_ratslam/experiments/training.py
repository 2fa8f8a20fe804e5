"""The generic trial loop: any TorchRL env whose observations carry ``node`` (+ masks) -> agent learning.

``train`` steps the env through :class:`torchrl.collectors.Collector` one step per env at a time, writes
each transition to the replay memory (the (state, action) table by default), makes the agent learn
(online update, then ``replays_per_step`` replays of ``replay_batch_size``), and keeps per-trial
statistics (escape latency = steps to the goal or ``max_steps``, total reward, known states). A trial is
an episode. With an env batch ``[B]`` (B simulations, B agents in one tensor program) every simulation
runs its own trials; a simulation that finished ``trials`` trials is frozen (no more memory writes or
updates) until the others finish.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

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

__all__ = ["TrainResult", "train", "build_agent", "build_policy", "build_memory", "agent_config"]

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


def _outer_policy(agent):
    return agent.policy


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
    batch = torch.Size(env.batch_size)
    if tuple(batch) != tuple(agent.batch_size):
        raise ValueError(
            f"env.batch_size {tuple(batch)} must equal agent.batch_size {tuple(agent.batch_size)} "
            "(one agent per simulation)"
        )
    if policy is not None:
        agent.policy = policy
    n_env = batch[0] if batch else 1
    if memory is None:
        memory = make_table_buffer(
            TransitionTable(agent.n_states, agent.num_actions, batch_size=batch, device=agent.device),
            replay_batch_size,
            seed=memory_seed,
        )
    table_memory = is_table_buffer(memory)

    trials = int(trials)
    stats = _TrialStats.empty(trials, n_env)
    lat, rew, known = stats.lat, stats.rew, stats.known
    ckpt_path = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir is not None else None
    if resume and ckpt_path is not None and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location=agent.device, weights_only=False)
        agent.load_state_dict(state["agent"])
        memory.load_state_dict(state["memory"])
        t_saved = state["escape_latency"].shape[0]
        if t_saved > trials or state["escape_latency"].shape[1] != n_env:
            raise ValueError(
                f"checkpoint {ckpt_path} holds {t_saved} trials x {state['escape_latency'].shape[1]} "
                f"envs; cannot resume into trials={trials} with {n_env} envs"
            )
        lat[:t_saved], rew[:t_saved], known[:t_saved] = (
            state["escape_latency"],
            state["reward"],
            state["known_states"],
        )
        stats.done = state["trials_completed"].clone()

    if seed is not None:
        env.set_seed(int(seed))
    outer = _outer_policy(agent)
    own_encoding = outer.action_encoding  # the env's encoding while training; the policy's own afterwards
    outer.action_encoding = _action_encoding(env)
    try:
        collector = Collector(
            env,
            agent,
            frames_per_batch=n_env,
            total_frames=-1,
            max_frames_per_traj=max_steps if max_steps is not None else None,
            use_buffers=False,
            auto_register_policy_transforms=False,
        )
    except BaseException:
        outer.action_encoding = own_encoding
        raise
    done_trials = stats.done
    logged = int(done_trials.min())
    last_ckpt = logged
    bar = tqdm(
        total=trials * n_env,
        initial=int(done_trials.clamp(max=trials).sum()),
        disable=not progress,
        desc="trials",
        unit="trial",
    )

    def save_checkpoint() -> None:
        ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save(
            {
                "agent": agent.state_dict(),
                "memory": memory.state_dict(),
                "escape_latency": lat,
                "reward": rew,
                "known_states": known,
                "trials_completed": done_trials,
            },
            tmp,
        )
        os.replace(tmp, ckpt_path)

    try:
        for data in collector:
            if bool((done_trials >= trials).all()):
                break
            active = done_trials < trials  # (B,)
            data = _agent_major(data, batch)  # (*batch, 1)
            if table_memory:
                data.set(
                    WRITE_MASK_KEY, (active if batch else active[0]).reshape(*batch, 1).expand(data.shape)
                )
            memory_extend(memory, data, batch)
            act_arg = active if batch else active[0]
            agent.observe(data, act_arg)
            for _ in range(int(replays_per_step)):
                agent.update(memory_sample(memory, batch), act_arg)
            stats.account(data, active, _known_states(data, n_env, memory, table_memory), on_trial_end, bar)
            new_min = int(done_trials.min().clamp(max=trials))
            if logger is not None:
                for t in range(logged, new_min):
                    logger.log_scalar("escape_latency", float(lat[t].double().mean()), step=t)
                    logger.log_scalar("reward", float(rew[t].mean()), step=t)
                    logger.log_scalar("known_states", float(known[t].double().mean()), step=t)
                    if log_per_env:
                        for b in range(n_env):
                            logger.log_scalar(f"env{b}/escape_latency", int(lat[t, b]), step=t)
                            logger.log_scalar(f"env{b}/reward", float(rew[t, b]), step=t)
                            logger.log_scalar(f"env{b}/known_states", int(known[t, b]), step=t)
            logged = max(logged, new_min)
            if (
                ckpt_path is not None
                and (new_min - last_ckpt >= int(checkpoint_every) or new_min == trials)
                and new_min > last_ckpt
            ):
                save_checkpoint()
                last_ckpt = new_min
            if bool((done_trials >= trials).all()):
                break
    finally:
        collector.shutdown()
        bar.close()
        outer.action_encoding = own_encoding
    shape = (trials, *batch)
    return TrainResult(
        lat.reshape(shape),
        rew.reshape(shape),
        known.reshape(shape),
        done_trials.reshape(batch) if batch else done_trials[0],
    )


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

    def account(self, data, active: torch.Tensor, n_known: torch.Tensor, on_trial_end, bar) -> None:
        """Add one step (``data (*batch, 1)``) for the ``active (n_env,)`` simulations; close the trials
        that ended (done) and report them to ``on_trial_end``."""
        n_env = active.shape[0]
        r = data.get(("next", "reward")).reshape(n_env, -1).sum(-1).double()
        ended = data.get(("next", "done")).reshape(n_env, -1).any(-1) & active
        self.steps += active.long()
        self.reward_sum += r * active.double()
        if not bool(ended.any()):
            return
        envs = ended.nonzero().reshape(-1)
        tr = self.done[envs]
        self.lat[tr, envs] = self.steps[envs]
        self.rew[tr, envs] = self.reward_sum[envs].float()
        self.known[tr, envs] = n_known[envs]
        if on_trial_end is not None:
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
        bar.update(int(envs.numel()))
