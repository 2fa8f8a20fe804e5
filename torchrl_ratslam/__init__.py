"""torchrl-ratslam: RatSLAM as a batched torch SLAM library and a TorchRL transform."""

__version__ = "0.1.0"
