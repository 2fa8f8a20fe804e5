"""The experience map built through the transform is metric: node poses match the true cell centres."""

from __future__ import annotations

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from torchrl_ratslam.envs import BatchedMazeEnv
from torchrl_ratslam.transforms import RatSLAMTransform, premap


def test_premapped_node_poses_are_the_true_cell_centres():
    env = TransformedEnv(BatchedMazeEnv(batch_size=1, layout="blodgett", seed=0), RatSLAMTransform("maze"))
    log = premap(env, progress=False)
    node2cell = {}
    for n, c in zip(log["node"][:, 0].tolist(), log["true_cell"][:, 0].tolist(), strict=True):
        node2cell.setdefault(n, c)
    poses = env.transform.node_poses(0).double().numpy()
    core = env.base_env.core
    start = core.centers[core.starts[0]]  # map origin = start cell, map heading 0 = +x (exp_initial_em_deg 0)
    err = [np.linalg.norm(poses[n, :2] + start - core.centers[c]) for n, c in node2cell.items()]
    assert len(err) == 20 and max(err) < 1e-4  # exact odometry: the map is the maze, to float precision
    # facings: every experience faces the way the robot first faced when it stored the view
    th = torch.tensor(poses[:, 2])
    assert bool(
        ((torch.remainder(th, np.pi / 2) < 1e-4) | (torch.remainder(th, np.pi / 2) > np.pi / 2 - 1e-4)).all()
    )


def test_premap_drives_one_hot_gym_envs_too():
    from torchrl.envs import GymWrapper

    from torchrl_ratslam.envs import MazeEnv

    maze = MazeEnv(layout="blodgett", frames_per_step=2)
    env = TransformedEnv(GymWrapper(maze), RatSLAMTransform("maze"))  # GymWrapper default: one-hot actions
    log = premap(env, actions=maze.exploration_actions(), progress=False, ground_truth_key=None)
    assert int(log["num_nodes"][-1]) == maze.num_free_cells == 20
