"""Seeded Gaussian sensor noise on images, range readings and odometry (as CoBeL-RL's observation module).

Example::

    >>> n = SensorNoise(image_std=5.0, range_std=0.01, vtrans_std=0.02, vrot_std=0.01)
    >>> rng = np.random.default_rng(0)
    >>> img = n.image(np.full((1, 4, 4), 100, np.uint8), rng)
    >>> img.dtype, bool(img.std() > 0)
    (dtype('uint8'), True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SensorNoise"]


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of additive Gaussian noise; 0 switches a channel off.

    Args:
        image_std: grey levels (image is clipped back to 0..255).
        range_std: metres (ranges clipped to [0, max_range]).
        vtrans_std: m/s on reported vtrans; vrot_std: rad/s on reported vrot (true motion stays exact).
    """

    image_std: float = 0.0
    range_std: float = 0.0
    vtrans_std: float = 0.0
    vrot_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("image_std", "range_std", "vtrans_std", "vrot_std"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"noise.{name} must be a finite number >= 0, got {v!r}")

    def image(
        self, img: np.ndarray, rng: np.random.Generator, draw_shape: tuple[int, ...] | None = None
    ) -> np.ndarray:
        """Noisy copy of ``img`` (any shape, uint8). ``draw_shape``: draw the noise of that larger shape
        ``(B, F, H, W)`` and add its last frames to ``img (B, 1, H, W)``, so that rendering only the last
        frame of a step consumes ``rng`` and noises that frame exactly as rendering all ``F`` would."""
        if self.image_std == 0:
            return img
        if draw_shape is not None:
            noise = rng.standard_normal(draw_shape, dtype=np.float32)[:, -img.shape[1] :]
        else:
            noise = rng.standard_normal(img.shape, dtype=np.float32)
        noisy = img.astype(np.float32) + noise * self.image_std
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    def ranges(self, r: np.ndarray, max_range: float, rng: np.random.Generator) -> np.ndarray:
        """Noisy ranges (..., 4), clipped to [0, max_range]."""
        if self.range_std == 0:
            return r
        return np.clip(r + rng.standard_normal(r.shape) * self.range_std, 0.0, max_range)

    def odometry(self, odo: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy odometry (..., 2) = (vtrans, vrot)."""
        if self.vtrans_std == 0 and self.vrot_std == 0:
            return odo
        return odo + rng.standard_normal(odo.shape) * np.array([self.vtrans_std, self.vrot_std])
