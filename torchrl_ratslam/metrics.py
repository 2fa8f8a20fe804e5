"""Trajectory metrics: closed-form rigid alignment (Kabsch / Umeyama without scale) and absolute
trajectory error (ATE), for comparing an estimated path or map with the ground truth.

Example::

    >>> import numpy as np
    >>> truth = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    >>> c, s = np.cos(0.3), np.sin(0.3)
    >>> est = truth @ np.array([[c, -s], [s, c]]).T + [2.0, -1.0]
    >>> round(absolute_trajectory_error(est, truth), 12)
    0.0
"""

from __future__ import annotations

import numpy as np

__all__ = ["rigid_align", "absolute_trajectory_error", "path_extent"]


def _points(name: str, a) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3) (x, y[, th]), got {p.shape}")
    p = p[:, :2]
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains non-finite values")
    return p


def rigid_align(estimate, truth) -> tuple[np.ndarray, np.ndarray]:
    """The rotation ``R (2, 2)`` (det +1) and translation ``t (2,)`` that minimise
    ``sum |R @ estimate_i + t - truth_i|^2`` (closed form: Kabsch / Umeyama without scale).

    ``estimate`` and ``truth`` are ``(N, 2)`` or ``(N, 3)`` (a third column, a heading, is ignored), row i
    of one matched with row i of the other, ``N >= 1``. With one point, or all points equal, the rotation
    is the identity.

    Example::

        >>> R, t = rigid_align([[0.0, 0.0], [1.0, 0.0]], [[1.0, 1.0], [1.0, 2.0]])
        >>> R.round(6).tolist(), t.round(6).tolist()
        ([[0.0, -1.0], [1.0, 0.0]], [1.0, 1.0])
    """
    p, q = _points("estimate", estimate), _points("truth", truth)
    if p.shape != q.shape or p.shape[0] == 0:
        raise ValueError(
            f"estimate and truth must have the same number (>= 1) of rows, got {p.shape} and {q.shape}"
        )
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    h = (p - mp).T @ (q - mq)  # cross-covariance
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d if d != 0 else 1.0]) @ u.T
    return rot, mq - rot @ mp


def absolute_trajectory_error(estimate, truth, align: bool = True) -> float:
    """Root-mean-square distance (m) between matched positions after the best rigid alignment of the
    estimate onto the truth (:func:`rigid_align`; no scale), or without alignment (``align=False``).

    Example::

        >>> est = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
        >>> absolute_trajectory_error(est, [[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])  # a pure shift: aligned away
        0.0
        >>> absolute_trajectory_error(est, [[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]], align=False)
        1.0
    """
    p, q = _points("estimate", estimate), _points("truth", truth)
    if align:
        rot, t = rigid_align(p, q)
        p = p @ rot.T + t
    elif p.shape != q.shape or p.shape[0] == 0:
        raise ValueError(
            f"estimate and truth must have the same number (>= 1) of rows, got {p.shape} and {q.shape}"
        )
    return float(np.sqrt(np.mean(np.sum((p - q) ** 2, axis=1))))


def path_extent(points) -> float:
    """Size (m) of a set of positions, independent of rotation: ``sqrt(6) * r_g``, with ``r_g`` the radius
    of gyration (RMS distance from the centroid). A uniformly filled square of side ``L`` has
    ``r_g = L / sqrt(6)``, so a path that covers a square room evenly has the room's side as extent.

    Example::

        >>> g = np.stack(np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201)), -1).reshape(-1, 2)
        >>> round(path_extent(g), 2)
        1.0
    """
    p = _points("points", points)
    if p.shape[0] == 0:
        raise ValueError("points must have at least one row")
    rg = np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))
    return float(np.sqrt(6.0) * rg)
