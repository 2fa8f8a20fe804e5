"""GraphEnv: a plain graph / gridworld env the SR agents run on without RatSLAM."""

from __future__ import annotations

import weakref

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_ratslam.agents import DynaDSR, DynaQ, EpsilonGreedy, TrueExploration
from torchrl_ratslam.envs import GraphEnv
from torchrl_ratslam.experiments.training import train


@pytest.mark.parametrize(
    "env",
    [
        lambda: GraphEnv.open_field(4, 4, goal=15, start=0),
        lambda: GraphEnv.open_field(3, 5, batch_size=(3,), one_hot_actions=True, max_steps=6),
        lambda: GraphEnv.from_layout("blodgett", step_reward=-0.01),
    ],
)
def test_specs(env):
    check_env_specs(env())


_LAST: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # env -> its last output


def _step(env, action):
    td = _LAST[env] if env in _LAST else env.reset()
    td["action"] = torch.as_tensor(action)
    out = env.step(td)["next"]
    _LAST[env] = out.clone()
    return out


def test_open_field_keys_masks_reward_and_termination():
    env = GraphEnv.open_field(3, 3, goal=8, start=0, step_reward=-0.1)
    assert env.transitions[4].tolist() == [5, 1, 3, 7] and env.transitions[0].tolist() == [1, 0, 0, 3]
    td = env.reset()
    assert td["node"].item() == 0 and td["num_nodes"].item() == 1
    assert td["action_mask"].tolist() == [True, False, False, True]
    assert not td["known_action_mask"].any() and td["possible_action_mask"].tolist() == [
        True,
        False,
        False,
        True,
    ]
    out = _step(env, 1)  # up: blocked, stays at 0
    assert out["node"].item() == 0 and out["reward"].item() == pytest.approx(-0.1) and not out["done"].item()
    out = _step(env, 0)  # right -> 1
    assert out["node"].item() == 1 and out["num_nodes"].item() == 2
    out = _step(env, 2)  # back left -> 0: right is now known there, down still possible
    assert out["known_action_mask"].tolist() == [True, False, False, False]
    assert out["possible_action_mask"].tolist() == [False, False, False, True]
    for a in (3, 3, 0):  # 0 -> 3 -> 6 -> 7
        out = _step(env, a)
    assert out["node"].item() == 7 and not out["terminated"].item()
    out = _step(env, 0)  # enters the goal 8
    assert out["node"].item() == 8 and out["reward"].item() == 1.0
    assert out["terminated"].item() and out["done"].item() and not out["truncated"].item()
    assert out["num_nodes"].item() == 6  # 0, 1, 3, 6, 7, 8
    assert env.reset()["num_nodes"].item() == 6  # the map of visited nodes persists across resets


def test_truncation_random_starts_and_batch_equals_separate_envs():
    env = GraphEnv.open_field(5, 5, goal=0, batch_size=(4,), max_steps=3, seed=7)
    starts = [env.reset()["node"].tolist() for _ in range(20)]
    flat = {s for row in starts for s in row}
    assert 0 not in flat and len(flat) > 15  # CoBeL-RL's default: any non-goal node
    for b in range(4):
        single = GraphEnv.open_field(5, 5, goal=0, max_steps=3, seed=7 + b)
        assert [single.reset()["node"].item() for _ in range(20)] == [row[b] for row in starts]
    env = GraphEnv.open_field(5, 5, goal=0, start=24, max_steps=3)
    td = env.rollout(10, break_when_any_done=True)
    assert td.shape == (3,) and td["next", "truncated"][-1].item() and not td["next", "terminated"].any()


def test_shortest_paths_layouts_and_bad_arguments():
    env = GraphEnv.open_field(7, 7)  # CoBeL-RL's open field: goal 0
    d = env.shortest_path_lengths()
    assert d[0] == 0 and d[48] == 12 and d[8] == 2
    tolman = GraphEnv.from_layout("tolman")
    assert (
        tolman.num_states == 43 and tolman.shortest_path_lengths()[40].item() == 28
    )  # forward BFS from S: 28
    chain = GraphEnv([[1, 0], [1, 1]], goal=0, start=1)  # node 1 cannot reach the goal
    assert chain.shortest_path_lengths().tolist() == [0, -1]
    assert chain.reset()["action_mask"].tolist() == [True, True]  # no exit at all: every action allowed
    with pytest.raises(ValueError, match="transitions"):
        GraphEnv([[0, 5]], goal=0)
    with pytest.raises(ValueError, match="goal"):
        GraphEnv.open_field(2, 2, goal=4)
    with pytest.raises(ValueError, match="start"):
        GraphEnv.open_field(2, 2, goal=1, start=1)
    with pytest.raises(ValueError, match="batch_size"):
        GraphEnv.open_field(2, 2, batch_size=(2, 2))
    env = GraphEnv.open_field(2, 2, goal=3, start=0)
    td = env.reset()
    td["action"] = torch.tensor(4)
    with pytest.raises(ValueError, match="action"):
        env.step(td)


def test_agents_learn_on_the_graph_env_faster_than_a_random_walk():
    """5x5 open field, start 0, goal 24 (8 moves), 30 trials of <= 200 steps, epsilon-greedy 0.1.
    Measured: random walk 61 steps over the last 10 trials (2,826 over all 30); Dyna-DSR 15.8 (1,088),
    Dyna-Q 8.6 (354)."""
    kw = dict(trials=30, max_steps=200, progress=False)

    def run(agent, policy, **extra):
        env = GraphEnv.open_field(5, 5, goal=24, start=0)
        lat = train(env, agent, policy, **kw, **extra).escape_latency.float()
        return lat[-10:].mean().item(), lat.sum().item()

    random_last, random_total = run(DynaQ(25), EpsilonGreedy(1.0, seed=0), replays_per_step=0)
    dsr_last, dsr_total = run(DynaDSR(25, seed=0), EpsilonGreedy(0.1, seed=0))
    q_last, _ = run(DynaQ(25), EpsilonGreedy(0.1, seed=0))
    assert random_last > 40 and random_total > 2000
    assert dsr_last < 25 and dsr_total < 0.5 * random_total
    assert q_last < 12


def test_true_exploration_reads_the_env_masks():
    """TrueExploration(tau=1) takes an exit not taken yet whenever there is one and never a wall: the
    env's known/possible masks drive it; after 12 steps (with resets) every exit of the 3x3 field's
    start corner has been taken."""
    env = GraphEnv.open_field(3, 3, goal=8, start=0)
    pol = TrueExploration(EpsilonGreedy(0.0), tau=1.0)
    td, untried_taken = env.reset(), 0
    for _ in range(12):
        td.set("action_value", torch.zeros(4))
        a = pol(td)["action"].item()
        assert td["action_mask"][a].item()  # never into a wall
        if td["possible_action_mask"].any():
            assert td["possible_action_mask"][a].item()
            untried_taken += 1
        td = env.step(td)["next"]
        if td["done"].item():
            td = env.reset()
    assert untried_taken >= 6 and env.tried_actions[0, 0].tolist() == [True, False, False, True]
