"""Maze dynamics, odometry, rewards, task modes and the gymnasium / TorchRL APIs."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import GymWrapper
from torchrl.envs.utils import check_env_specs

import torchrl_ratslam.envs  # noqa: F401  (registers the gymnasium ids)
from torchrl_ratslam.envs import BatchedMazeEnv, MazeEnv, SensorNoise

DT = 0.1


@pytest.fixture(scope="module")
def env8():
    return MazeEnv(layout="tolman", frames_per_step=8)


def test_reset_observation_and_ground_truth(env8):
    obs, info = env8.reset(seed=0)
    assert set(obs) == {"pixels", "odometry", "dt", "ranges"}  # no ground truth for the agent
    assert obs["pixels"].shape == (8, 64, 256) and np.all(obs["pixels"] == obs["pixels"][0])
    assert np.all(obs["odometry"] == 0)
    assert info["true_cell"] == env8.cell_index(15, 1)
    np.testing.assert_allclose(info["true_pose"], [1.5, 2.5, 0.0])
    # start (15, 1): right one free cell then wall; up / left / down walls
    np.testing.assert_allclose(obs["ranges"], [1.5, 0.5, 0.5, 0.5])


def test_drive_without_turn(env8):
    env8.reset(seed=0)
    obs, r, term, trunc, info = env8.step(0)
    od = obs["odometry"]
    np.testing.assert_allclose(od[:4], 0.0)  # no turn needed: robot stands
    np.testing.assert_allclose(od[4:, 0], 1.0 / (4 * DT), rtol=1e-6)
    np.testing.assert_allclose(od[4:, 1], 0.0)
    np.testing.assert_allclose(obs["dt"], DT)
    np.testing.assert_allclose(info["true_pose"], [2.5, 2.5, 0.0])
    assert not info["blocked"] and r == pytest.approx(-0.05) and not term and not trunc
    # frame f is rendered at the pose after its motion: the last frame is the panorama at the new cell
    ref = env8.core.renderer.render(np.array([[2.5, 2.5, 0.0], [1.5 + 0.25, 2.5, 0.0]]))
    assert np.array_equal(obs["pixels"][-1], ref[0]) and np.array_equal(obs["pixels"][4], ref[1])


def test_blocked_move_turns_but_stays(env8):
    env8.reset(seed=0)
    obs, _, _, _, info = env8.step(1)  # up from the start: wall
    od = obs["odometry"]
    np.testing.assert_allclose(od[:4, 1], (np.pi / 2) / (4 * DT), rtol=1e-6)
    np.testing.assert_allclose(od[:, 0], 0.0)
    np.testing.assert_allclose(od[4:, 1], 0.0)
    assert info["blocked"] and info["true_cell"] == env8.cell_index(15, 1)
    np.testing.assert_allclose(info["true_pose"], [1.5, 2.5, np.pi / 2])
    # turn frames: pure rotation of the start panorama by 22.5 deg = 16 columns each
    base = env8.core.renderer.render(np.array([[1.5, 2.5, 0.0]]))[0]
    for f in range(4):
        assert np.array_equal(obs["pixels"][f], np.roll(base, 16 * (f + 1), axis=1))


def test_half_turn_goes_positive_and_quarter_back_negative(env8):
    env8.reset(seed=0)
    obs, *_ = env8.step(2)  # heading 0 -> pi: +pi
    np.testing.assert_allclose(obs["odometry"][:4, 1], np.pi / (4 * DT), rtol=1e-6)
    obs, *_ = env8.step(1)  # heading pi -> pi/2: -pi/2
    np.testing.assert_allclose(obs["odometry"][:4, 1], -(np.pi / 2) / (4 * DT), rtol=1e-6)


def test_single_frame_step_combines_turn_and_drive():
    env = MazeEnv(layout="tolman", frames_per_step=1)
    env.reset(seed=0)
    env.step(0)  # to the first junction (15, 2), heading 0
    obs, _, _, _, info = env.step(1)  # turn +90 and drive up
    np.testing.assert_allclose(obs["odometry"][0], [1.0 / DT, (np.pi / 2) / DT], rtol=1e-6)
    assert info["true_cell"] == env.cell_index(14, 2)
    _, _, _, _, info = env.step(3)  # back down: doors are off by default
    assert not info["blocked"] and info["true_cell"] == env.cell_index(15, 2)


def test_doors_pass_forward_only():
    env = MazeEnv(layout="blodgett", frames_per_step=1, doors=True)
    env.reset(seed=0)
    env.step(0)
    _, _, _, _, info = env.step(1)  # through the door of unit 1
    assert not info["blocked"]
    obs, _, _, _, info = env.step(3)  # back through it: blocked, still turns
    assert info["blocked"] and obs["odometry"][0, 0] == 0.0
    assert obs["odometry"][0, 1] == pytest.approx(np.pi / DT)
    # doors are invisible to the range sensors: down reads 2.5 m (junction, dead end, then wall)
    assert obs["ranges"][3] == pytest.approx(2.5)


def _walk_to_goal(env):
    acts = env.exploration_actions()
    nxt = env.core.next_cell
    cur, out = int(env.core.starts[0]), []
    for a in acts:
        out.append(a)
        cur = int(nxt[cur, a])
        if cur in env.goal_cells:
            return out
    raise AssertionError("tour never reaches the goal")


def test_rewards_terminal_and_reward_switch_off():
    env = MazeEnv(layout="blodgett", frames_per_step=1)
    env.reset(seed=0)
    acts = _walk_to_goal(env)
    rewards = [env.step(a)[1] for a in acts[:-1]]
    assert np.allclose(rewards, -0.05)
    _, r, term, trunc, info = env.step(acts[-1])
    assert r == pytest.approx(5.0) and term and not trunc and info["true_cell"] in env.goal_cells
    env.set_rewarded(False)
    env.reset(seed=0)
    for a in acts[:-1]:
        env.step(a)
    assert env.step(acts[-1])[1] == pytest.approx(-0.05)


def test_time_fixed_mode_cycles_starts_and_truncates():
    env = MazeEnv(
        layout="blodgett", frames_per_step=1, mode="time_fixed", start_cells=[0, 8, 17], max_steps=5
    )
    starts = [env.reset(seed=0)[1]["true_cell"]] + [env.reset()[1]["true_cell"] for _ in range(3)]
    assert starts == [0, 8, 17, 0]
    assert env.goal_cells.tolist() == [3]  # row-major: (1, 5), (1, 6), (1, 7), goal (1, 8)
    env.reset(seed=0, options={"start_cell": 2})  # left of the goal
    _, r, term, trunc, _ = env.step(0)
    assert r == pytest.approx(5.0) and not term  # goal not terminal
    flags = [env.step(2)[2:4] for _ in range(4)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])


def test_bad_actions_raise_without_state_change(env8):
    env8.reset(seed=0)
    before = env8.ground_truth()
    for bad in (4, -1, 1.5):
        with pytest.raises(ValueError, match="0..3|integers"):
            env8.step(bad)
    assert env8.ground_truth()["true_cell"] == before["true_cell"]
    with pytest.raises(ValueError, match="mode"):
        MazeEnv(mode="sometimes")
    with pytest.raises(ValueError, match="frames_per_step"):
        MazeEnv(frames_per_step=0)


def test_gymnasium_checker_and_registration():
    check_env(MazeEnv(layout="blodgett", frames_per_step=2), skip_render_check=True)
    env = gym.make("torchrl_ratslam/TolmanMaze-v0", frames_per_step=1)
    assert env.reset(seed=0)[0]["pixels"].shape == (1, 64, 256)
    for name in ("torchrl_ratslam/BlodgettMaze-v0", "torchrl_ratslam/OpenField-v0"):
        assert name in gym.registry


def test_seeded_noise_reproducible():
    kw = dict(layout="blodgett", frames_per_step=2, noise=SensorNoise(1.0, 0.05, 0.1, 0.1))
    a, b = MazeEnv(**kw), MazeEnv(**kw)
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    for act in (0, 1, 1, 2):
        oa = a.step(act)[0]
        ob = b.step(act)[0]
        for k in oa:
            assert np.array_equal(oa[k], ob[k])
    assert np.all(oa["ranges"] >= 0)


def test_torchrl_wrappers_pass_spec_checks():
    check_env_specs(GymWrapper(MazeEnv(layout="blodgett", frames_per_step=2)))
    env = BatchedMazeEnv(batch_size=3, layout="blodgett", frames_per_step=2, seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert "true_cell" not in td.keys() and ("next", "ground_truth", "true_cell") in td.keys(True)


def test_batched_env_matches_gym_env_and_partial_reset():
    benv = BatchedMazeEnv(batch_size=2, layout="blodgett", frames_per_step=2)
    genv = MazeEnv(layout="blodgett", frames_per_step=2)
    td = benv.reset()
    genv.reset(seed=0)
    for a in (0, 1, 1):
        td["action"] = torch.tensor([a, 0])
        td = benv.step(td)["next"].clone()
        go = genv.step(a)[0]
        assert np.array_equal(td["pixels"][0].numpy(), go["pixels"])
        np.testing.assert_allclose(td["odometry"][0].numpy(), go["odometry"])
    # one-hot actions are accepted
    td["action"] = torch.nn.functional.one_hot(torch.tensor([3, 0]), 4)
    td = benv.step(td)["next"].clone()
    cells = td["ground_truth", "true_cell"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    out = benv.reset(td)
    assert out["ground_truth", "true_cell"][0] == benv.start_cells[0]
    assert out["ground_truth", "true_cell"][1] == cells[1]


def test_render_cache_gives_the_renderer_images_and_keeps_noise_fresh():
    import numpy as np

    from torchrl_ratslam.envs import MazeConfig, MazeCore

    cached = MazeCore(MazeConfig(layout="blodgett", frames_per_step=4), batch_size=2, rng_seed=0)
    plain = MazeCore(
        MazeConfig(layout="blodgett", frames_per_step=4, render_cache=0), batch_size=2, rng_seed=0
    )
    cached.reset()
    plain.reset()
    for a in ([0, 1], [1, 1], [2, 0], [0, 3], [1, 2]):
        oc, op = cached.step(a), plain.step(a)
        assert np.array_equal(oc["pixels"], op["pixels"])
    assert 0 < cached.cached_renders <= 4096 and plain.cached_renders == 0
    noisy = MazeCore(MazeConfig(layout="blodgett", noise={"image_std": 5.0}), batch_size=1, rng_seed=0)
    a, b = noisy.reset()["pixels"], noisy.reset()["pixels"]
    assert not np.array_equal(a, b)  # same pose, fresh noise on the cached image
