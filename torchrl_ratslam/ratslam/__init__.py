"""The RatSLAM core: torch, with compiled numba kernels on the CPU; batched over B streams; no RL imports.

Example:
    >>> import torch
    >>> from torchrl_ratslam.ratslam import RatSLAM
    >>> slam = RatSLAM("irat", batch_size=4)
    >>> out = slam.step(torch.zeros(4, 120, 160, dtype=torch.uint8), vtrans=0.1, vrot=0.0, dt=0.1)
    >>> out.batch_size
    torch.Size([4])
"""

from torchrl_ratslam.ratslam.config import OPENRATSLAM_SEMANTICS, PER_STREAM_KEYS, PRESETS, RatSLAMConfig
from torchrl_ratslam.ratslam.examples import example_config_path
from torchrl_ratslam.ratslam.experience_map import ExperienceMap, MapAction
from torchrl_ratslam.ratslam.icp import ICPResult, icp, map_rmse
from torchrl_ratslam.ratslam.local_view import LocalViewCells
from torchrl_ratslam.ratslam.merge import MergeEvent, Multisession, merge_into
from torchrl_ratslam.ratslam.pose_cells import PoseCellNetwork
from torchrl_ratslam.ratslam.slam import RatSLAM
from torchrl_ratslam.ratslam.visual_odometry import VisualOdometry

__all__ = [
    "OPENRATSLAM_SEMANTICS",
    "PER_STREAM_KEYS",
    "PRESETS",
    "ExperienceMap",
    "ICPResult",
    "MapAction",
    "LocalViewCells",
    "MergeEvent",
    "Multisession",
    "PoseCellNetwork",
    "RatSLAM",
    "RatSLAMConfig",
    "VisualOdometry",
    "example_config_path",
    "icp",
    "map_rmse",
    "merge_into",
]
