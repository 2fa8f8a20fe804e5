"""The RatSLAM core: pure torch, batched over B independent streams, no RL imports."""

from torchrl_ratslam.ratslam.config import PRESETS, RatSLAMConfig

__all__ = ["PRESETS", "RatSLAMConfig"]
