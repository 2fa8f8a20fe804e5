"""torchrl_ratslam.envs: worlds, renderer, maze and tour environments, dataset readers.

Gymnasium ids (registered by ``import torchrl_ratslam``): ``torchrl_ratslam/TolmanMaze-v0``,
``torchrl_ratslam/BlodgettMaze-v0``, ``torchrl_ratslam/OpenField-v0``.

Example::

    >>> import gymnasium as gym
    >>> env = gym.make("torchrl_ratslam/BlodgettMaze-v0", frames_per_step=1)
    >>> obs, info = env.reset(seed=0)
    >>> obs["pixels"].shape
    (1, 64, 256)
"""

from __future__ import annotations

from typing import Any

from torchrl_ratslam.registration import ENV_IDS, register_envs

from .batched_env import BatchedMazeEnv
from .datasets import DatasetError, RosBagDataset, VideoOdometryDataset, read_odometry_csv
from .exploration import exploration_actions, exploration_order
from .graph_env import GraphEnv
from .gym_env import MazeEnv
from .layouts import (
    ACTION_DELTAS,
    BLODGETT_LAYOUT,
    LAYOUTS,
    OPEN_FIELD_LAYOUT,
    TOLMAN_LAYOUT,
    GridLayout,
    LayoutError,
)
from .maze import MazeConfig, MazeCore, MazeOptionError
from .noise import SensorNoise
from .raycast import cast_grid, cast_segments
from .renderer import PanoramaRenderer
from .stream import StreamItem, odometry_from_poses, wrap_angle
from .topdown import plot_world
from .tours import FIGURE_EIGHT_LOOPS, OdometryNoise, Tour, integrate_odometry, motion_headings, rat_data_path
from .world import PoseError, World

__all__ = [
    "ENV_IDS",
    "OdometryNoise",
    "integrate_odometry",
    "motion_headings",
    "ACTION_DELTAS",
    "BLODGETT_LAYOUT",
    "BatchedMazeEnv",
    "DatasetError",
    "FIGURE_EIGHT_LOOPS",
    "GraphEnv",
    "GridLayout",
    "LAYOUTS",
    "LayoutError",
    "MazeConfig",
    "MazeCore",
    "MazeEnv",
    "MazeOptionError",
    "OPEN_FIELD_LAYOUT",
    "PanoramaRenderer",
    "PoseError",
    "RosBagDataset",
    "SensorNoise",
    "StreamItem",
    "TOLMAN_LAYOUT",
    "Tour",
    "VideoOdometryDataset",
    "World",
    "cast_grid",
    "cast_segments",
    "exploration_actions",
    "exploration_order",
    "make_maze_env",
    "odometry_from_poses",
    "plot_world",
    "rat_data_path",
    "read_odometry_csv",
    "wrap_angle",
]


def make_maze_env(
    backend: str = "gym", batch_size: int = 1, device: str = "cpu", seed: int | None = None, **kwargs: Any
):
    """Factory used by the hydra env configs.

    backend 'gym' -> :class:`MazeEnv`; 'torchrl' -> :class:`BatchedMazeEnv` (batch_size, device, seed);
    'gymenv' -> TorchRL ``GymEnv`` wrapping the gymnasium env. Other kwargs: :class:`MazeConfig` fields.
    """
    if backend == "gym":
        return MazeEnv(**kwargs)
    if backend == "torchrl":
        return BatchedMazeEnv(batch_size=batch_size, device=device, seed=seed, **kwargs)
    if backend == "gymenv":
        from torchrl.envs import GymWrapper

        return GymWrapper(MazeEnv(**kwargs), device=device)
    raise ValueError(f"backend must be 'gym', 'torchrl' or 'gymenv', got {backend!r}")


register_envs()  # also done by ``import torchrl_ratslam``
