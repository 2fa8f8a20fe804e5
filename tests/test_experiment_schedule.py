"""The per-stream trial schedule of the maze, the loop's start rows and paused streams (the machinery the
chapter-5 experiments run on), against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_ratslam.agents import EpsilonGreedy, TabularSR
from torchrl_ratslam.envs import BatchedMazeEnv, GraphEnv
from torchrl_ratslam.envs.maze import MazeConfig, MazeCore
from torchrl_ratslam.experiments.training import TrainingLoop
from torchrl_ratslam.transforms import RatSLAMTransform

# a corridor S . . G (free cells 0..3 in a row, start 0, goal 3)
CORRIDOR = "######\n#S..G#\n######"


def _core(batch: int = 2) -> MazeCore:
    return MazeCore(MazeConfig(layout=CORRIDOR, frames_per_step=1, height=4, width=16, max_steps=5), batch)


def _walk_right(core: MazeCore, steps: int) -> list[dict]:
    return [core.step(np.zeros(core.batch_size, dtype=np.int64)) for _ in range(steps)]


def test_schedule_switches_reward_at_the_reset_that_starts_the_rewarded_trial():
    core = _core()
    core.set_schedule([1, 0])  # stream 0: one unrewarded trial first; stream 1: rewarded from the start
    core.reset()
    out = _walk_right(core, 3)[-1]  # both enter the goal on the 3rd move
    assert out["reward"].tolist() == [-0.05, 5.0]  # stream 0 is pre-exposed, stream 1 is rewarded
    assert out["terminated"].tolist() == [True, True]  # single-trial: the goal ends both trials
    core.reset()  # trial 1 of both streams
    assert core.rewarded.tolist() == [True, True]
    out = _walk_right(core, 3)[-1]
    assert out["reward"].tolist() == [5.0, 5.0]


def test_time_fixed_pre_exposure_cycles_starts_goal_not_terminal_then_single_trial_from_the_start():
    core = _core(1)
    core.set_schedule([2], "time_fixed", pre_starts=[2, 3])  # starts may include the goal in TF
    core.reset()
    assert core.cell.tolist() == [2]
    out = _walk_right(core, 1)[-1]
    assert out["terminated"].tolist() == [False] and core.cell.tolist() == [3]  # at the goal, not terminal
    assert out["reward"].tolist() == [-0.05]  # and unrewarded
    out = _walk_right(core, 4)[-1]
    assert out["truncated"].tolist() == [True]  # a TF trial ends at the step limit (5)
    core.reset()
    assert core.cell.tolist() == [3]  # second TF start
    core.reset()  # the first rewarded trial: single-trial from the start cell
    assert core.cell.tolist() == [0] and not core.time_fixed[0] and core.rewarded[0]


def test_schedule_is_part_of_the_run_state_and_checked():
    core = _core()
    core.set_schedule([2, 1])
    core.reset()
    state = core.run_state()
    core.reset()
    core.reset()
    assert core.rewarded.tolist() == [True, True]
    core.load_run_state(state)
    assert core.rewarded.tolist() == [False, False] and core.schedule[:, 2].tolist() == [1, 1]
    with pytest.raises(ValueError, match="unrewarded_trials"):
        core.set_schedule([1, -1])
    with pytest.raises(ValueError, match="pre_mode"):
        core.set_schedule([1, 1], "sometimes")
    with pytest.raises(ValueError, match="pre_starts"):
        core.set_schedule([1, 1], "time_fixed", pre_starts=[9])


def test_start_rows_leave_earlier_rows_unrun_and_logs_average_the_simulations_that_ran():
    env = GraphEnv.open_field(1, 3, goal=2, start=0, batch_size=(2,), goal_reward=1.0)
    loop = TrainingLoop(
        env,
        TabularSR(3, batch_size=(2,)),
        EpsilonGreedy(0.0, seed=0),
        trials=3,
        max_steps=10,
        start_trials=[0, 2],
        progress=False,
        seed=0,
    )
    res = loop.run()
    lat = res.escape_latency
    assert lat[:, 1].tolist()[:2] == [-1, -1] and lat[2, 1] >= 2  # the shortest path is 2 moves
    assert (lat[:, 0] >= 2).all()
    assert [r["trial"] for r in res.rows() if r["env"] == 1] == [2]
    with pytest.raises(ValueError, match="start_trials"):
        TrainingLoop(env, TabularSR(3, batch_size=(2,)), trials=3, start_trials=[0, 3], progress=False)


def test_paused_streams_are_not_stepped_and_bad_masks_are_refused():
    maze = BatchedMazeEnv(batch_size=2, layout="blodgett", frames_per_step=2, height=16, width=64)
    env = TransformedEnv(maze, RatSLAMTransform("maze"))
    td = env.reset()
    env.transform.set_active_streams(torch.tensor([True, False]))
    cells = {int(td["ground_truth", "true_cell"][0])}
    for a in (0, 1, 1):  # right, up, up: the maze's first corridor (the map gets a node per new cell)
        td = env.step(td.set("action", torch.tensor([a, a])))["next"]
        cells.add(int(td["ground_truth", "true_cell"][0]))
    assert len(cells) >= 3
    assert env.transform.graph.num_nodes.tolist() == [len(cells), 1]  # stream 1 kept its one start node
    assert int(td["node"][1]) == 0
    env.transform.set_active_streams(None)
    td = env.step(td.set("action", torch.tensor([0, 0])))["next"]
    assert int(env.transform.graph.num_nodes[1]) == 2  # stepped again: its first move makes a node
    with pytest.raises(ValueError, match="set_active_streams"):
        env.transform.set_active_streams(torch.tensor([1, 0]))
