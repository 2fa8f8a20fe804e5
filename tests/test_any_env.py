"""RatSLAMTransform on envs from other packages: it reads their specs, refuses what it cannot map, and
gives stable nodes on MiniGrid FourRooms with the ``auto`` preset and an action-to-motion table."""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import Compose, GymEnv, GymWrapper, TransformedEnv
from torchrl.envs.transforms import ActionDiscretizer, ToTensorImage
from torchrl.envs.utils import check_env_specs

from torchrl_ratslam.envs import BatchedMazeEnv
from torchrl_ratslam.ratslam import RatSLAMConfig
from torchrl_ratslam.ratslam.auto_config import auto_config
from torchrl_ratslam.transforms import RatSLAMTransform
from torchrl_ratslam.transforms.env_specs import infer_layout, to_frames

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _study():
    spec = importlib.util.spec_from_file_location("study_minigrid", ROOT / "benchmarks" / "study_minigrid.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Pixels(gym.ObservationWrapper):
    """The env's render as its only observation, ``{"pixels": (h, w, 3) uint8}`` (or channels first)."""

    def __init__(self, env, size=(48, 64), channels_first=False):
        super().__init__(env)
        self.size, self.channels_first = size, channels_first
        shape = (3, *size) if channels_first else (*size, 3)
        self.observation_space = gym.spaces.Dict({"pixels": gym.spaces.Box(0, 255, shape, dtype=np.uint8)})

    def observation(self, observation):
        img = cv2.resize(self.env.render(), self.size[::-1], interpolation=cv2.INTER_AREA)
        return {"pixels": np.ascontiguousarray(img.transpose(2, 0, 1)) if self.channels_first else img}


def _frozen_lake(**kw):
    return _Pixels(gym.make("FrozenLake-v1", render_mode="rgb_array", is_slippery=False), **kw)


# ------------------------------------------------------------------------------------------- registration
def test_import_torchrl_ratslam_registers_the_gym_ids_and_stays_light():
    code = (
        "import sys, gymnasium as gym, torchrl_ratslam\n"
        "assert 'torchrl_ratslam/TolmanMaze-v0' in gym.registry\n"
        "assert 'torchrl_ratslam.envs' not in sys.modules and 'torch' not in sys.modules\n"
        "env = gym.make('torchrl_ratslam/BlodgettMaze-v0', frames_per_step=1)\n"
        "print(env.reset(seed=0)[0]['pixels'].shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(1, 64, 256)"


# ------------------------------------------------------------------------------------------- layouts
@pytest.mark.parametrize(
    "shape, layout",
    [
        ((64, 64), "HW"),
        ((64, 64, 3), "HWC"),
        ((56, 56, 4), "HWC"),
        ((1, 84, 84), "CHW"),
        ((8, 64, 256), "FHW"),
        ((4, 64, 64, 3), "FHWC"),
        ((4, 3, 64, 64), "FCHW"),
    ],
)
def test_layout_read_from_the_shape(shape, layout):
    assert infer_layout(shape, "pixels") == layout


@pytest.mark.parametrize("lead", [3, 4])
def test_channels_or_frames_first_is_ambiguous_and_the_error_names_the_way_out(lead):
    with pytest.raises(ValueError, match=r"pixels: an image of shape .* is ambiguous.*pixel_layout='CHW'"):
        infer_layout((lead, 84, 84), "pixels")
    assert infer_layout((lead, 84, 84), "pixels", declared="FHW") == "FHW"
    with pytest.raises(ValueError, match="pixel_layout='HWC' has 3 axes"):
        infer_layout((84, 84), "pixels", declared="HWC")
    with pytest.raises(ValueError, match="puts 84 channels"):
        infer_layout((84, 84, 3), "pixels", declared="CHW")
    with pytest.raises(ValueError, match="pixel_layout='XYZ'"):
        RatSLAMTransform(pixel_layout="XYZ")


def test_to_frames_moves_channels_last_and_drops_alpha():
    img = torch.arange(2 * 4 * 5 * 6, dtype=torch.float32).reshape(2, 4, 5, 6)  # (B, C=4, H=5, W=6)
    f = to_frames(img, 1, "CHW")
    assert f.shape == (2, 1, 5, 6, 3)
    assert float(f[1, 0, 2, 3, 1]) == float(img[1, 1, 2, 3])  # channel 1 of pixel (2, 3)
    grey = to_frames(torch.zeros(2, 7, 1, 5, 6), 1, "FCHW")
    assert grey.shape == (2, 7, 5, 6)


def _nodes(env, actions):
    td = env.reset()
    nodes = [int(td["node"])]
    for a in actions:
        td = env.step(td.set("action", torch.nn.functional.one_hot(torch.tensor(a), 4)))["next"]
        nodes.append(int(td["node"]))
    return nodes


def test_channels_first_images_give_the_same_nodes_as_channels_last():
    """A wrong layout (channels first read as 3 grey frames) would change the templates and the nodes."""
    actions = [2, 2, 1, 1, 0, 0, 3, 3, 2, 1, 2, 1, 0, 3, 0, 3]
    hwc = TransformedEnv(GymWrapper(_frozen_lake()), RatSLAMTransform(max_nodes=64))
    ref = _nodes(hwc, actions)
    assert len(set(ref)) >= 5
    totensor = TransformedEnv(
        GymWrapper(_frozen_lake()), Compose(ToTensorImage(in_keys=["pixels"]), RatSLAMTransform(max_nodes=64))
    )
    assert _nodes(totensor, actions) == ref  # read as CHW because of ToTensorImage
    assert totensor.transform[1]._layout == "CHW"
    chw = GymWrapper(_frozen_lake(channels_first=True))
    with pytest.raises(ValueError, match="ambiguous"):
        TransformedEnv(chw, RatSLAMTransform(max_nodes=64)).reset()
    explicit = TransformedEnv(
        GymWrapper(_frozen_lake(channels_first=True)), RatSLAMTransform(max_nodes=64, pixel_layout="CHW")
    )
    assert _nodes(explicit, actions) == ref


# ------------------------------------------------------------------------------------------- actions
def test_number_of_actions_comes_from_the_action_spec():
    env = TransformedEnv(GymEnv("CartPole-v1", from_pixels=True, pixels_only=True), RatSLAMTransform())
    check_env_specs(env, seed=0)
    t = env.transform
    assert t.num_actions == 2
    roll = env.rollout(6)
    assert roll["next", "action_mask"].shape == (6, 2)
    assert roll["next", "known_action_mask"].shape == (6, 2)
    # auto preset sized from the 400x600 frames: factor ceil(600 / 32) = 19
    assert (t.config.template_y_size, t.config.template_x_size) == (400 // 19, 600 // 19)
    assert t.config.image_crop_x_max == 600
    pixels_only = GymEnv("CartPole-v1", from_pixels=True, pixels_only=True)
    wrong = TransformedEnv(pixels_only, RatSLAMTransform(num_actions=4))
    for _ in range(2):  # refused, and refused again (nothing half-set by the first refusal)
        with pytest.raises(ValueError, match=r"num_actions=4, but the env's action spec 'action' has 2"):
            wrong.reset()


def test_continuous_actions_are_refused_with_the_way_out_and_the_way_out_works():
    env = TransformedEnv(GymEnv("Pendulum-v1", from_pixels=True, pixels_only=True), RatSLAMTransform())
    with pytest.raises(ValueError, match=r"action: the env's action spec is continuous.*ActionDiscretizer"):
        env.reset()
    env = TransformedEnv(
        GymEnv("Pendulum-v1", from_pixels=True, pixels_only=True),
        Compose(ActionDiscretizer(num_intervals=5), RatSLAMTransform()),
    )
    torch.manual_seed(0)
    roll = env.rollout(8)
    assert env.transform[1].num_actions == 5
    assert roll["next", "action_mask"].shape == (8, 5)
    # the graph records the agent's action index (a torque such as -0.8 would be refused), at its node
    graph, first = env.transform[1].graph, roll["node"][:1]
    assert bool(graph.taken_mask(first)[0, int(roll["action"][0])])


# ------------------------------------------------------------------------------------------- presets
def test_auto_preset_values_by_hand():
    c = auto_config(56, 56, odometry="action", step_length=1.0)
    assert (c.template_x_size, c.template_y_size, c.vt_shift_match) == (28, 28, 0)
    assert (c.image_crop_x_max, c.image_crop_y_max, c.pc_cell_x_size, c.pc_dim_th) == (56, 56, 1.0, 36)
    c = auto_config(480, 640)
    assert (c.template_x_size, c.template_y_size, c.vt_shift_match) == (32, 24, 2)  # round(0.07 * 32)
    assert auto_config(64, 64, step_length=0.25, pc_dim_xy=11).pc_cell_x_size == 0.25
    for bad, match in (
        (dict(height=0, width=5), "height=0"),
        (dict(height=5, width=5, odometry="gps"), "odometry='gps'"),
        (dict(height=5, width=5, step_length=float("nan")), "step_length=nan"),
    ):
        with pytest.raises(ValueError, match=match):
            auto_config(**bad)


def test_our_maze_envs_recommend_the_maze_preset():
    maze = BatchedMazeEnv(batch_size=1, layout="blodgett", frames_per_step=3)
    env = TransformedEnv(maze, RatSLAMTransform())
    td = env.reset()  # frames_per_step=3: (1, 3, 64, 256) is read as 3 grey frames (the env declares FHW)
    assert env.transform.config == RatSLAMConfig.from_preset("maze")
    assert env.transform._layout == "FHW"
    assert td["node"].tolist() == [0]


# ------------------------------------------------------------------------------------------- action odometry
def test_action_odometry_table_is_checked():
    for table, match in (
        ([(0.0, 1.0)], "expected a non-empty dict"),
        ({-1: (0.0, 1.0)}, "key -1"),
        ({0: (0.0,)}, r"action_odometry\[0\]"),
        ({0: (0.0, float("inf"))}, r"action_odometry\[0\]"),
        ({5: (1.0, 0.0)}, "below num_actions=4"),
    ):
        with pytest.raises((TypeError, ValueError), match=match):
            RatSLAMTransform(action_odometry=table, num_actions=4)
    env = TransformedEnv(
        BatchedMazeEnv(batch_size=1, layout="blodgett", frames_per_step=2),
        RatSLAMTransform("maze", action_odometry={0: (1.0, 0.0)}),
    )
    with pytest.raises(ValueError, match="the env gives odometry and action_odometry was given too"):
        env.reset()
    mg = _study()
    env, _ = mg.make_fourrooms(0)
    env.transform.action_odometry[7] = (1.0, 0.0)  # an action the 3-action spec does not have
    env.transform._specs_read = False
    with pytest.raises(ValueError, match="action_odometry has action 7, but the env's action spec"):
        env.reset()


def test_action_odometry_moves_the_map_by_the_table():
    """Four left turns come back to the start node, each node a quarter turn on; a free forward step puts
    the next node 1 m ahead of the last one, along its heading (closed form, no loop closed yet)."""
    mg = _study()
    env, world = mg.make_fourrooms(0)
    td = env.reset()
    start = int(td["node"])
    nodes, poses = [start], [td["node_pose"].clone()]
    for _ in range(4):
        td = env.step(td.set("action", torch.tensor(0)))["next"]
        nodes.append(int(td["node"]))
        poses.append(td["node_pose"].clone())
    assert nodes[-1] == start and len(set(nodes[:4])) == 4
    for k in range(4):
        th = math.remainder(float(poses[k][2]) + math.pi / 2, 2 * math.pi)
        assert abs(math.remainder(float(poses[k + 1][2]) - th, 2 * math.pi)) < 1e-5
        assert torch.allclose(poses[k + 1][:2], poses[0][:2], atol=1e-5)
    while world.grid.get(*world.front_pos) is not None:  # face a free cell
        td = env.step(td.set("action", torch.tensor(1)))["next"]
    before = td["node_pose"].clone()
    td = env.step(td.set("action", torch.tensor(2)))["next"]
    after = td["node_pose"]
    th = float(before[2])
    assert abs(float(after[0] - before[0]) - math.cos(th)) < 1e-5
    assert abs(float(after[1] - before[1]) - math.sin(th)) < 1e-5


def test_minigrid_fourrooms_nodes_are_stable_and_consistent():
    """2,000 random steps (seed 0): >= 90 % of steps on the modal node of their true state, at most one node
    per true state, and at least as many nodes as 60 % of the distinct views (identical views of different
    states can only merge). Without the action table (views only) the same walk scores far lower."""
    mg = _study()
    r = mg.score(mg.walk(2000, seed=0, progress=False))
    assert r["consistency"] >= 0.90, r
    assert r["nodes"] <= r["states"], r
    assert r["nodes"] >= 0.6 * r["views"], r


@pytest.mark.slow
def test_minigrid_fourrooms_node_count_levels_off():
    mg = _study()
    for seed in (0, 1, 2):
        r = mg.score(mg.walk(20000, seed=seed, progress=False))
        assert r["consistency"] >= 0.90, (seed, r)
        assert r["nodes_per_state"] <= 1.0, (seed, r)
        assert r["new_nodes_last_quarter"] <= max(10, 2 * r["new_states_last_quarter"]), (seed, r)


FROZEN_LAKE_MOVES = {0: (1.0, math.pi), 1: (1.0, -math.pi / 2), 2: (1.0, 0.0), 3: (1.0, math.pi / 2)}


def _lake_with_compass_moves(**kw):
    lake = GymWrapper(_frozen_lake(size=(64, 64)), categorical_action_encoding=True)
    return TransformedEnv(
        lake, RatSLAMTransform(action_odometry=FROZEN_LAKE_MOVES, action_frame="allocentric", **kw)
    )


def test_allocentric_table_turns_to_the_compass_heading_then_moves():
    """FrozenLake from the top-left cell: right, right, down, down, left. The map's x axis is heading 0
    (auto preset), so the nodes sit at (1, 0), (2, 0), (2, -1), (2, -2), (1, -2) with the move's heading."""
    env = _lake_with_compass_moves()
    td = env.reset()
    want = [(1, 0, 0.0), (2, 0, 0.0), (2, -1, -math.pi / 2), (2, -2, -math.pi / 2), (1, -2, math.pi)]
    for a, (x, y, th) in zip([2, 2, 1, 1, 0], want):
        td = env.step(td.set("action", torch.tensor(a)))["next"]
        p = td["node_pose"].double()
        assert abs(float(p[0]) - x) < 1e-5 and abs(float(p[1]) - y) < 1e-5
        assert abs(math.remainder(float(p[2]) - th, 2 * math.pi)) < 1e-5
    with pytest.raises(ValueError, match="action_frame='world'"):
        RatSLAMTransform(action_odometry=FROZEN_LAKE_MOVES, action_frame="world")


def test_allocentric_turns_start_from_the_maps_facing_after_a_reset_and_a_reload(tmp_path):
    """After right, down the robot faces -pi/2; a reset teleports it to the start, where the map
    re-localises on the start view (stored facing 0), so the next 'right' must not turn at all: the map's
    facing is 0 after it (a heading kept by the transform would have turned it by +pi/2). A map saved and
    loaded in between gives the same nodes and facing."""
    env = _lake_with_compass_moves()
    td = env.reset()
    for a in (2, 1):
        td = env.step(td.set("action", torch.tensor(a)))["next"]
    em = env.transform.slam.experience_map
    assert abs(float(em.accum_facing[0]) + math.pi / 2) < 1e-6
    env.transform.save(tmp_path / "lake.safetensors")
    td = env.reset()
    assert int(td["node"]) == 0
    td = env.step(td.set("action", torch.tensor(2)))["next"]
    assert int(td["node"]) == 1  # the node of the first 'right'
    assert abs(float(env.transform.slam.experience_map.accum_facing[0])) < 1e-6
    other = _lake_with_compass_moves()
    td = other.reset()
    other.transform.load(tmp_path / "lake.safetensors")
    td = other.reset()
    td = other.step(td.set("action", torch.tensor(2)))["next"]
    assert int(td["node"]) == 1
    assert abs(float(other.transform.slam.experience_map.accum_facing[0])) < 1e-6
