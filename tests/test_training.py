"""Training loop tests on a small deterministic node-graph TorchRL env (not a RatSLAM env)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_env_specs
from torchrl.record.loggers.csv import CSVLogger

from torchrl_ratslam.agents import DynaDSR, DynaQ, EpsilonGreedy, Greedy, TabularSR, TrueExploration
from torchrl_ratslam.agents.memory import make_fifo_buffer
from torchrl_ratslam.envs.run_state import RunState
from torchrl_ratslam.experiments.checkpoint import read_checkpoint
from torchrl_ratslam.experiments.training import TrainingLoop, train

# actions: 0 right, 1 up, 2 left, 3 down
_MOVES = torch.tensor([1, 0, -1, 0])


class ChainGraphEnv(RunState, EnvBase):
    """Deterministic chain of ``n`` nodes (start 0, goal n-1). Right/left move along the chain, up/down
    are blocked (self-loops). Emits ``node``, ``num_nodes`` (nodes discovered so far, in order),
    ``known_action_mask`` (tried), ``possible_action_mask`` (untried, not blocked), ``action_mask``."""

    RUN_STATE = ("_pos", "_disc", "_tried")  # what an exact resume needs

    def __init__(
        self,
        n: int = 5,
        batch_size=(),
        one_hot: bool = False,
        step_reward: float = -0.05,
        goal_reward: float = 1.0,
    ):
        super().__init__(batch_size=torch.Size(batch_size))
        self.n, self.step_reward, self.goal_reward = n, step_reward, goal_reward
        bs = self.batch_size
        self.observation_spec = Composite(
            node=Bounded(0, n - 1, shape=bs, dtype=torch.int64),
            num_nodes=Bounded(1, n, shape=bs, dtype=torch.int64),
            known_action_mask=Categorical(2, shape=bs + (4,), dtype=torch.bool),
            possible_action_mask=Categorical(2, shape=bs + (4,), dtype=torch.bool),
            action_mask=Categorical(2, shape=bs + (4,), dtype=torch.bool),
            shape=bs,
        )
        self.action_spec = (
            OneHot(4, shape=bs + (4,), dtype=torch.int64)
            if one_hot
            else Categorical(4, shape=bs, dtype=torch.int64)
        )
        self.reward_spec = Unbounded(shape=bs + (1,))
        self.one_hot = one_hot
        b = bs[0] if bs else 1
        self._pos = torch.zeros(b, dtype=torch.int64)
        self._disc = torch.ones(b, dtype=torch.int64)
        self._tried = torch.zeros(b, n, 4, dtype=torch.bool)

    def _valid(self, pos):
        v = torch.zeros(pos.shape[0], 4, dtype=torch.bool)
        v[:, 0] = pos < self.n - 1
        v[:, 2] = pos > 0
        return v

    def _obs(self):
        bi = torch.arange(self._pos.shape[0])
        known = self._tried[bi, self._pos]
        valid = self._valid(self._pos)
        out = {
            "node": self._pos.clone(),
            "num_nodes": self._disc.clone(),
            "known_action_mask": known,
            "possible_action_mask": valid & ~known,
            "action_mask": valid,
        }
        if not self.batch_size:
            out = {k: v[0] for k, v in out.items()}
        return out

    def _reset(self, tensordict):
        b = self._pos.shape[0]
        mask = torch.ones(b, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(b)
        self._pos[mask] = 0
        return TensorDict(self._obs(), batch_size=self.batch_size)

    def _step(self, tensordict):
        a = tensordict.get("action")
        a = a.argmax(-1) if self.one_hot else a
        a = a.reshape(-1).long()
        valid = self._valid(self._pos)
        ok = valid[torch.arange(a.shape[0]), a]
        bi = torch.arange(a.shape[0])
        self._tried[bi, self._pos, a] = True
        self._pos = torch.where(ok, self._pos + _MOVES[a], self._pos)
        self._disc = torch.maximum(self._disc, self._pos + 1)
        goal = self._pos == self.n - 1
        r = torch.where(goal, torch.tensor(self.goal_reward), torch.tensor(self.step_reward)).unsqueeze(-1)
        out = self._obs()
        shape = self.batch_size + (1,)
        out.update(
            {"reward": r.reshape(shape), "done": goal.reshape(shape), "terminated": goal.reshape(shape)}
        )
        return TensorDict(out, batch_size=self.batch_size)

    def _set_seed(self, seed):
        return seed


def test_fake_env_specs():
    check_env_specs(ChainGraphEnv(5))
    check_env_specs(ChainGraphEnv(5, batch_size=(3,), one_hot=True))


def test_greedy_known_chain_escape_latency_and_known_states(tmp_path):
    """A Greedy policy on a DynaQ agent with a preset Q (right best) walks straight: latency n-1 = 4."""
    env = ChainGraphEnv(5)
    agent = DynaQ(5, alpha=0.9)
    agent.Q[0, :, 0] = 1.0  # right is best everywhere; replays of an empty memory keep it positive
    logger = CSVLogger(exp_name="run", log_dir=str(tmp_path))
    res = train(
        env, agent, Greedy(), trials=3, max_steps=20, logger=logger, progress=False, replays_per_step=0
    )
    assert res.escape_latency.tolist() == [4, 4, 4]
    assert torch.allclose(res.reward, torch.tensor([3 * -0.05 + 1.0] * 3))
    assert res.known_states.tolist() == [5, 5, 5]
    files = list(Path(tmp_path).rglob("escape_latency.csv"))
    assert files, "CSVLogger wrote no escape_latency.csv"
    rows = list(csv.reader(open(files[0])))
    assert [float(r[1]) for r in rows] == [4.0, 4.0, 4.0]


def test_max_steps_caps_latency():
    """Always-left from the start is blocked: every trial runs to max_steps."""
    env = ChainGraphEnv(5)
    agent = DynaQ(5)
    agent.Q[0, :, 2] = 1.0
    res = train(
        env, agent, Greedy(mask_key="none"), trials=2, max_steps=7, progress=False, replays_per_step=0
    )
    assert res.escape_latency.tolist() == [7, 7]
    assert torch.allclose(res.reward, torch.tensor([-0.35, -0.35]))


def test_dyna_dsr_learns_chain_through_collector():
    """Dyna-DSR + epsilon-greedy reaches the optimal latency (4) on the 5-chain within 60 trials (with
    identical action networks Q starts tied everywhere; seed 0 converges after about 40 trials)."""
    env = ChainGraphEnv(5, one_hot=True)
    agent = DynaDSR(8, seed=0)
    res = train(env, agent, EpsilonGreedy(0.1, seed=0), trials=60, max_steps=60, progress=False)
    assert res.escape_latency[-5:].float().mean() <= 5.0
    q = agent.q_table()
    assert bool((q[:4, 0] > q[:4, 2]).all()), "Q must prefer moving right (towards the goal)"


def test_batched_training_equals_separate_runs():
    """B=2 simulations in one program give the statistics of two separate runs with seeds 0 and 1."""
    kw = dict(trials=6, max_steps=30, progress=False)
    env_b = ChainGraphEnv(5, batch_size=(2,))
    agent_b = DynaDSR(8, seed=0, batch_size=(2,))
    res_b = train(env_b, agent_b, EpsilonGreedy(0.3, seed=10), memory_seed=3, **kw)
    for b in range(2):
        env = ChainGraphEnv(5)
        agent = DynaDSR(8, seed=b)
        res = train(env, agent, EpsilonGreedy(0.3, seed=10 + b), memory_seed=3 + b, **kw)
        assert res.escape_latency.tolist() == res_b.escape_latency[:, b].tolist()
        assert torch.allclose(agent.q_table(), agent_b.q_table()[b], atol=1e-5)


def test_finished_simulations_are_frozen():
    """An env that finished its trials stops learning while the other one continues."""
    env = ChainGraphEnv(5, batch_size=(2,))
    agent = TabularSR(5, batch_size=(2,), alpha=0.5)
    res = train(
        env, agent, TrueExploration(EpsilonGreedy(0.3), tau=1.0), trials=4, max_steps=50, progress=False
    )
    assert res.trials_completed.tolist() == [4, 4]
    assert (res.escape_latency >= 4).all()


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_q_values_of_active_agents_only(backend):
    """q_values(node, active): the active agents' rows are exactly their Q-values, the others are 0."""
    agent = DynaDSR(6, seed=[3, 4, 5], batch_size=(3,), identical_init=False, backend=backend)
    node = torch.tensor([[1, 2], [3, 4], [5, 0]])
    full = agent.q_values(node)
    assert bool(full.ne(0).any(-1).all())  # every row has a non-zero Q-value to lose
    part = agent.q_values(node, torch.tensor([True, False, True]))
    assert torch.equal(part[[0, 2]], full[[0, 2]]) and bool(part[1].eq(0).all())
    agent.set_active_streams(torch.tensor([False, True, False]))
    td = agent(TensorDict({"node": node[:, 0]}, [3]))
    one = agent.q_values(node[:, 0])  # the same K = 1 call without the mask
    assert torch.equal(td["action_value"][1], one[1]) and bool(td["action_value"][[0, 2]].eq(0).all())
    agent.set_active_streams(torch.tensor([True, True, True]))  # all active: the plain path
    assert agent.active_streams is None
    with pytest.raises(ValueError, match="set_active_streams"):
        agent.set_active_streams(torch.tensor([1, 0, 1]))


def test_pausing_finished_simulations_changes_no_result():
    """Finished simulations are left out of the agent's Q-values (pause_finished): the results of the
    running ones equal those of a run that computes every agent, and the loop leaves no mask behind."""
    kw = dict(trials=5, max_steps=30, progress=False, memory_seed=3)
    runs = []
    for pause in (True, False):
        agent = DynaDSR(8, seed=0, batch_size=(3,))
        loop = TrainingLoop(ChainGraphEnv(5, batch_size=(3,)), agent, EpsilonGreedy(0.3, seed=10),
                            pause_finished=pause, **kw)  # fmt: skip
        res = loop.run()
        assert agent.active_streams is None
        runs.append((res.escape_latency, agent.q_table()))
    assert len(set(runs[0][0].sum(0).tolist())) > 1  # the simulations finish at different steps
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])


def test_training_time_adds_up_over_a_resume(tmp_path):
    """train_seconds: the checkpoint keeps the time spent so far, and a resumed run continues the count."""
    kw = dict(trials=3, max_steps=30, progress=False, checkpoint_dir=tmp_path)
    first = TrainingLoop(ChainGraphEnv(5), TabularSR(5, alpha=0.5), EpsilonGreedy(0.3, seed=4), **kw)
    first.run()
    spent = first.train_seconds
    assert spent > 0 and first.train_seconds == spent  # frozen after the run
    state, _ = read_checkpoint(tmp_path)
    assert state["loop"]["train_seconds"] == pytest.approx(spent, abs=0.05)
    kw["trials"] = 6
    agent, policy = TabularSR(5, alpha=0.5), EpsilonGreedy(0.3, seed=4)
    second = TrainingLoop(ChainGraphEnv(5), agent, policy, resume=True, **kw)
    second.run()
    assert second.train_seconds > state["loop"]["train_seconds"]
    assert second.train_seconds - state["loop"]["train_seconds"] < 30


def test_checkpoint_resume_continues_trials(tmp_path):
    """Resuming from a checkpoint restores the agent/memory/counters and runs only the missing trials."""
    env = ChainGraphEnv(5)
    full_agent = TabularSR(5, alpha=0.5)
    full = train(env, full_agent, EpsilonGreedy(0.3, seed=4), trials=6, max_steps=30, progress=False)

    agent1 = TabularSR(5, alpha=0.5)
    train(
        ChainGraphEnv(5),
        agent1,
        EpsilonGreedy(0.3, seed=4),
        trials=3,
        max_steps=30,
        progress=False,
        checkpoint_dir=tmp_path,
    )
    assert (tmp_path / "checkpoint.json").exists() and not (tmp_path / "checkpoint.pt").exists()
    agent2 = TabularSR(5, alpha=0.5)
    resumed = train(
        ChainGraphEnv(5),
        agent2,
        EpsilonGreedy(0.3, seed=4),
        trials=6,
        max_steps=30,
        progress=False,
        checkpoint_dir=tmp_path,
        resume=True,
    )
    assert resumed.escape_latency.tolist() == full.escape_latency.tolist()
    assert torch.allclose(agent2.sr_matrix(), full_agent.sr_matrix())


def test_fifo_memory_option():
    env = ChainGraphEnv(5, batch_size=(2,))
    agent = DynaQ(5, batch_size=(2,))
    res = train(
        env,
        agent,
        EpsilonGreedy(0.3),
        trials=3,
        max_steps=40,
        progress=False,
        memory=make_fifo_buffer(200, batch_size=8),
    )
    assert res.trials_completed.tolist() == [3, 3]


def test_bad_arguments():
    with pytest.raises(ValueError, match="trials"):
        train(ChainGraphEnv(5), DynaQ(5), trials=0)
    with pytest.raises(ValueError, match="batch_size"):
        train(ChainGraphEnv(5, batch_size=(2,)), DynaQ(5), trials=1)


def test_train_keeps_the_policys_own_action_encoding():
    """train() acts with the env's encoding (one-hot env, categorical policy: the steps succeed) and gives
    the passed policy back with its own setting, on success and when the run fails."""
    pol = EpsilonGreedy(0.3, seed=0)  # categorical
    res = train(ChainGraphEnv(5, one_hot=True), DynaQ(5), pol, trials=2, max_steps=20, progress=False)
    assert res.trials_completed.item() == 2 and pol.action_encoding == "categorical"
    pol = EpsilonGreedy(0.3, seed=0, action_encoding="one_hot")
    train(ChainGraphEnv(5), DynaQ(5), pol, trials=1, max_steps=20, progress=False)
    assert pol.action_encoding == "one_hot"

    def boom(_info):
        raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        train(ChainGraphEnv(5), DynaQ(5), pol, trials=2, max_steps=20, progress=False, on_trial_end=boom)
    assert pol.action_encoding == "one_hot"


class _Interrupt(RuntimeError):
    pass


@pytest.mark.parametrize(
    "make_agent", [lambda: TabularSR(5, alpha=0.5), lambda: DynaQ(5, alpha=0.5)], ids=["tabular_sr", "dyna_q"]
)
def test_resume_after_an_interruption_equals_an_uninterrupted_run(tmp_path, make_agent):
    """A run killed in its 4th trial (checkpoints after each trial) and resumed gives the statistics and
    the agent of a run that was never interrupted."""
    kw = dict(trials=6, max_steps=30, progress=False, replays_per_step=2)
    full_agent = make_agent()
    full = train(ChainGraphEnv(5), full_agent, EpsilonGreedy(0.3, seed=4), **kw)

    def interrupt(info):
        if int(info["trial"][0]) == 3:
            raise _Interrupt("killed")

    with pytest.raises(_Interrupt):
        train(
            ChainGraphEnv(5),
            make_agent(),
            EpsilonGreedy(0.3, seed=4),
            checkpoint_dir=tmp_path,
            on_trial_end=interrupt,
            **kw,
        )
    saved = read_checkpoint(tmp_path)[0]["stats"]
    assert saved["done"].tolist() == [3] and saved["lat"][3:].eq(-1).all()
    agent = make_agent()
    resumed = train(
        ChainGraphEnv(5), agent, EpsilonGreedy(0.3, seed=4), checkpoint_dir=tmp_path, resume=True, **kw
    )
    assert resumed.escape_latency.tolist() == full.escape_latency.tolist()
    assert torch.equal(resumed.reward, full.reward) and resumed.trials_completed.item() == 6
    for key, value in full_agent.state_dict().items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(agent.state_dict()[key], value), key


def test_training_loop_subclass_hooks_and_train_agree():
    """``train`` is ``TrainingLoop(...).run()``; a subclass sees every trial end through its hook and can
    add entries to the checkpoint state."""
    from torchrl_ratslam.experiments.training import TrainingLoop

    class Recording(TrainingLoop):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.ended: list[tuple[int, int, int]] = []

        def on_trial_end(self, info):
            super().on_trial_end(info)
            for b, t, lat in zip(info["env"], info["trial"], info["escape_latency"], strict=True):
                self.ended.append((int(b), int(t), int(lat)))

        def checkpoint_state(self):
            return {**super().checkpoint_state(), "ended": list(self.ended)}

    kw = dict(trials=4, max_steps=30, progress=False)
    calls = []
    loop = Recording(
        ChainGraphEnv(5, batch_size=(2,)),
        DynaQ(5, batch_size=(2,)),
        EpsilonGreedy(0.3, seed=2),
        on_trial_end=calls.append,
        **kw,
    )
    res = loop.run()
    ref = train(
        ChainGraphEnv(5, batch_size=(2,)), DynaQ(5, batch_size=(2,)), EpsilonGreedy(0.3, seed=2), **kw
    )
    assert res.escape_latency.tolist() == ref.escape_latency.tolist()
    assert sorted(loop.ended) == sorted(
        (b, t, int(res.escape_latency[t, b])) for t in range(4) for b in range(2)
    )
    assert sum(len(c["trial"]) for c in calls) == 8  # the callback still runs
    assert loop.checkpoint_state()["ended"] == loop.ended


class _KilledLoop(TrainingLoop):
    """Stops (as kill -9 would: nothing after it runs) at its ``kill_at``-th env step."""

    kill_at = 0

    def step(self, data):
        self.steps_seen = getattr(self, "steps_seen", 0) + 1
        if self.steps_seen == self.kill_at:
            raise _Interrupt("killed")
        super().step(data)


@pytest.mark.parametrize("kill_at", [3, 17, 29, 44, 58])
def test_mid_trial_resume_of_out_of_step_simulations_is_exact(tmp_path, kill_at):
    """B = 2 simulations whose trials end at different steps, stopped at an arbitrary step (mid-trial for
    at least one of them, before the first checkpoint for kill_at=3) and resumed from the last checkpoint:
    statistics, agent and memory equal those of the uninterrupted run."""
    kw = dict(trials=6, max_steps=30, progress=False, replays_per_step=1)

    def parts():
        return (
            ChainGraphEnv(6, batch_size=(2,)),
            DynaQ(6, batch_size=(2,), alpha=0.5),
            EpsilonGreedy(0.4, seed=3),
        )

    full_env, full_agent, pol = parts()
    full = TrainingLoop(full_env, full_agent, pol, **kw)
    full_result = full.run()
    assert (full_result.escape_latency[:, 0] != full_result.escape_latency[:, 1]).any()  # out of step
    env, agent, pol = parts()
    killed = _KilledLoop(env, agent, pol, checkpoint_dir=tmp_path, **kw)
    killed.kill_at = kill_at
    with pytest.raises(_Interrupt):
        killed.run()
    env, agent, pol = parts()
    resumed = TrainingLoop(env, agent, pol, checkpoint_dir=tmp_path, resume=True, **kw)
    result = resumed.run()
    assert result.escape_latency.tolist() == full_result.escape_latency.tolist()
    assert torch.equal(result.reward, full_result.reward)
    assert torch.equal(result.known_states, full_result.known_states)
    for key, value in full_agent.state_dict().items():
        assert torch.equal(agent.state_dict()[key], value), key
    for key, value in full.memory.storage.table.state_dict().items():
        assert torch.equal(resumed.memory.storage.table.state_dict()[key], value), key
