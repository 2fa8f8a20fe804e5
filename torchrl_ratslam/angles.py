"""Angles: one wrapping convention for the whole package, ``(-pi, pi]``, for torch tensors and numpy.

Example:
    >>> import math, numpy as np, torch
    >>> from torchrl_ratslam.angles import wrap_angle
    >>> float(wrap_angle(torch.tensor(-math.pi, dtype=torch.float64))), float(wrap_angle(3 * math.pi))
    (3.141592653589793, 3.141592653589793)
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["wrap_angle"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(x):
    """Wrap angles (rad) to ``(-pi, pi]``, elementwise: a torch tensor in, a tensor out; anything else
    (numbers, numpy arrays) through numpy. The compiled kernels use the same formula."""
    if isinstance(x, torch.Tensor):
        return x - _TWO_PI * torch.ceil((x - math.pi) / _TWO_PI)
    a = np.asarray(x, dtype=np.float64)
    return a - _TWO_PI * np.ceil((a - math.pi) / _TWO_PI)
