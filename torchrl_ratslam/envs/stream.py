"""Stream items shared by tours and dataset readers, plus helpers deriving odometry from poses.

Example::

    >>> it = StreamItem(image=np.zeros((2, 3), np.uint8), vtrans=0.1, vrot=0.0, dt=0.1, pose=None, time=0.0)
    >>> it.image.shape
    (2, 3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchrl_ratslam.angles import wrap_angle

__all__ = ["StreamItem", "odometry_from_poses", "wrap_angle"]


@dataclass
class StreamItem:
    """One frame of a stream.

    Attributes:
        image: (H, W) or (H, W, 3) uint8. vtrans: m/s; vrot: rad/s (motion since the previous frame).
        dt: seconds since the previous frame (0 for the first one). pose: (x, y, th) true pose or None.
        time: seconds.
    """

    image: np.ndarray
    vtrans: float
    vrot: float
    dt: float
    pose: tuple[float, float, float] | None
    time: float


def odometry_from_poses(times: np.ndarray, poses: np.ndarray) -> dict[str, np.ndarray]:
    """vtrans, vrot, dt (T,) from times (T,) and poses (T, 3): motion from frame k-1 to k; zeros at k = 0."""
    times = np.asarray(times, dtype=np.float64)
    dt = np.concatenate([[0.0], np.diff(times)])
    if np.any(dt[1:] <= 0):
        raise ValueError("times must be strictly increasing")
    dist = np.concatenate([[0.0], np.hypot(*np.diff(poses[:, :2], axis=0).T)])
    dth = np.concatenate([[0.0], wrap_angle(np.diff(poses[:, 2]))])
    safe = np.where(dt > 0, dt, 1.0)
    return {"vtrans": np.where(dt > 0, dist / safe, 0.0), "vrot": np.where(dt > 0, dth / safe, 0.0), "dt": dt}
