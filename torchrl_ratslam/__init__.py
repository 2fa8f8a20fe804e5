"""torchrl-ratslam: RatSLAM as a batched torch SLAM library and a TorchRL transform."""

__version__ = "0.1.0"

from torchrl_ratslam.registration import register_envs as _register_envs  # noqa: E402

_register_envs()  # gym.make("torchrl_ratslam/TolmanMaze-v0") works after ``import torchrl_ratslam``
