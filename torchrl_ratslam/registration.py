"""Gymnasium ids of the package's mazes, registered when ``torchrl_ratslam`` is imported.

Registration needs only gymnasium: the env classes load when ``gym.make`` first builds one (a string
entry point), so ``import torchrl_ratslam`` stays light. This is how minigrid and other env packages do
it (gymnasium 1.x has no plugin entry points).

Example:
    >>> import gymnasium as gym
    >>> import torchrl_ratslam
    >>> "torchrl_ratslam/TolmanMaze-v0" in gym.registry
    True
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_IDS", "register_envs"]

#: id -> the MazeEnv keyword arguments it stands for
ENV_IDS = {
    "torchrl_ratslam/TolmanMaze-v0": {"layout": "tolman", "max_steps": 1000},
    "torchrl_ratslam/BlodgettMaze-v0": {"layout": "blodgett", "max_steps": 500},
    "torchrl_ratslam/OpenField-v0": {"layout": "open_field", "max_steps": 500},
}


def register_envs() -> None:
    """Register :data:`ENV_IDS` with gymnasium (ids already registered are left as they are)."""
    for env_id, kwargs in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="torchrl_ratslam.envs.gym_env:MazeEnv", kwargs=kwargs)
