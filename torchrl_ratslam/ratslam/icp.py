"""2-D ICP (iterative closest point, Besl & McKay 1992, point to point) for comparing experience maps.

Two maps of the same place, built in different sessions, have different numbers of nodes, no known
correspondences and frames that may be rotated by any angle. :func:`icp` finds the rigid 2-D transform
(rotation and translation, no scale) that aligns a ``source`` map onto a ``target`` map and reports the
RMSE of the source nodes' nearest-neighbour distances after alignment; :func:`map_rmse` is that number
alone, the thesis's evaluation of a multisession map against a single-session map.

Convention: ``result.apply(source) ~ target``, i.e. ``p -> R @ p + t``.

Example:
    >>> import numpy as np
    >>> from torchrl_ratslam.ratslam.icp import icp
    >>> rng = np.random.default_rng(0)
    >>> target = rng.uniform(0.0, 4.0, size=(60, 2))
    >>> c, s = np.cos(0.3), np.sin(0.3)
    >>> source = (target - [1.0, 0.5]) @ np.array([[c, -s], [s, c]])  # target moved into another frame
    >>> res = icp(source, target)
    >>> round(res.angle, 9), res.translation.round(9).tolist(), res.rmse < 1e-9, res.converged
    (0.3, [1.0, 0.5], True, True)
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from torchrl_ratslam.angles import wrap_angle
from torchrl_ratslam.metrics import rigid_align

__all__ = ["ICPResult", "densify", "icp", "map_rmse"]

_MIN_POINTS = 3


def _to_numpy(a) -> np.ndarray:
    if hasattr(a, "detach") and hasattr(a, "cpu"):  # a torch tensor, on any device
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)


def _as_points(name: str, a, min_rows: int = _MIN_POINTS) -> np.ndarray:
    p = _to_numpy(a)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3) (x, y[, th]), got {p.shape}")
    if p.shape[0] < min_rows:
        raise ValueError(f"{name} must have at least {min_rows} points, got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains non-finite values")
    return p


def _rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)  # a copy
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ICPResult:
    """The rigid transform ``p -> rotation @ p + translation`` that aligns a source map onto a target
    map, with its quality.

    Attributes:
        rotation: ``(2, 2)`` rotation matrix (det +1).
        translation: ``(2,)`` translation (m).
        angle: the rotation angle (rad) in ``(-pi, pi]``.
        rmse: root mean square of the nearest-neighbour distances (m) from *every* source point, after
            the transform, to the target (outliers and trimmed points included, so the number is
            comparable across ``max_distance`` / ``trim`` options).
        iterations: the number of fit steps taken (of the start kept, with ``rotations > 1``).
        converged: True when the fit's RMSE improved by at most ``tolerance``, False when ICP stopped at
            ``max_iterations`` (or had no pair to fit).

    Example:
        >>> import numpy as np
        >>> res = ICPResult(rotation=[[0.0, -1.0], [1.0, 0.0]], translation=[1.0, 0.0], angle=np.pi / 2,
        ...                 rmse=0.0, iterations=1, converged=True)
        >>> res.apply([[1.0, 0.0, 3.0]]).round(6).tolist()  # x, y rotated a quarter turn; th wrapped
        [[1.0, 1.0, -1.712389]]
        >>> res.matrix.round(6).tolist()
        [[0.0, -1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """

    rotation: np.ndarray
    translation: np.ndarray
    angle: float
    rmse: float
    iterations: int
    converged: bool

    def __post_init__(self):
        rot, t = _frozen(self.rotation), _frozen(self.translation)
        if rot.shape != (2, 2) or t.shape != (2,):
            raise ValueError(f"rotation must be (2, 2) and translation (2,), got {rot.shape} and {t.shape}")
        object.__setattr__(self, "rotation", rot)
        object.__setattr__(self, "translation", t)
        object.__setattr__(self, "angle", float(self.angle))
        object.__setattr__(self, "rmse", float(self.rmse))
        object.__setattr__(self, "iterations", int(self.iterations))
        object.__setattr__(self, "converged", bool(self.converged))

    @property
    def matrix(self) -> np.ndarray:
        """The ``(3, 3)`` homogeneous matrix ``[[R, t], [0, 0, 1]]`` (acts on column vectors ``(x, y, 1)``).

        Example:
            >>> ICPResult(np.eye(2), [2.0, 3.0], 0.0, 0.0, 1, True).matrix[:2, 2].tolist()
            [2.0, 3.0]
        """
        m = np.eye(3)
        m[:2, :2] = self.rotation
        m[:2, 2] = self.translation
        return m

    def apply(self, points):
        """Transform ``(N, 2)`` positions or ``(N, 3)`` poses ``(x, y, th)``: ``x, y -> R @ (x, y) + t``
        and, for poses, ``th -> th + angle`` wrapped to ``(-pi, pi]``. A torch tensor comes back as a
        tensor of its dtype and device; anything else as a float64 numpy array.

        Example:
            >>> ICPResult(np.eye(2), [1.0, -1.0], 0.0, 0.0, 1, True).apply([[0.0, 0.0], [2.0, 2.0]]).tolist()
            [[1.0, -1.0], [3.0, 1.0]]
        """
        p = _as_points("points", points, min_rows=0)
        out = p.copy()
        out[:, :2] = p[:, :2] @ self.rotation.T + self.translation
        if p.shape[1] == 3:
            out[:, 2] = wrap_angle(p[:, 2] + self.angle)
        if hasattr(points, "detach") and hasattr(points, "cpu"):
            import torch

            return torch.as_tensor(out, dtype=points.dtype, device=points.device)
        return out


def _initial_transform(initial) -> tuple[np.ndarray, np.ndarray] | None:
    if initial is None:
        return None
    if isinstance(initial, (tuple, list)) and len(initial) == 2:
        rot, t = _to_numpy(initial[0]), _to_numpy(initial[1])
        if rot.shape != (2, 2) or t.shape != (2,):
            raise ValueError(f"initial must be (R (2, 2), t (2,)), got shapes {rot.shape} and {t.shape}")
    else:
        m = _to_numpy(initial)
        if m.shape != (3, 3):
            raise ValueError(
                f"initial must be None, an (R (2, 2), t (2,)) pair or a (3, 3) matrix, got shape {m.shape}"
            )
        if not np.allclose(m[2], [0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(f"initial (3, 3) matrix must have last row [0, 0, 1], got {m[2].tolist()}")
        rot, t = m[:2, :2], m[:2, 2]
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(t))):
        raise ValueError("initial contains non-finite values")
    if not np.allclose(rot.T @ rot, np.eye(2), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ValueError(f"initial rotation must be orthonormal with det +1, got {rot.tolist()}")
    return rot.copy(), t.copy()


def _is_int(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _validate_options(max_iterations, tolerance, rotations, max_distance, trim) -> None:
    if not _is_int(max_iterations) or max_iterations < 1:
        raise ValueError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
    if (
        isinstance(tolerance, bool)
        or not isinstance(tolerance, numbers.Real)
        or not (math.isfinite(tolerance) and tolerance >= 0)
    ):
        raise ValueError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    if not _is_int(rotations) or rotations < 1:
        raise ValueError(f"rotations must be an integer >= 1, got {rotations!r}")
    if max_distance is not None and (
        isinstance(max_distance, bool)
        or not isinstance(max_distance, numbers.Real)
        or not (math.isfinite(max_distance) and max_distance > 0)
    ):
        raise ValueError(f"max_distance must be None or a finite number > 0, got {max_distance!r}")
    if trim is not None and (
        isinstance(trim, bool) or not isinstance(trim, numbers.Real) or not (0.0 < trim <= 1.0)
    ):
        raise ValueError(f"trim must be None or a number in (0, 1], got {trim!r}")


def _select(d: np.ndarray, max_distance, keep: int | None) -> tuple[np.ndarray, float]:
    """The pairs to fit, the ``keep`` closest (all when None) that lie within ``max_distance``, and the
    objective ICP descends: the root mean of ``min(d, max_distance)^2`` over the ``keep`` closest pairs.

    That objective (trimmed, truncated least squares) cannot grow from one iteration to the next: the fit
    lowers it for fixed pairs, re-matching and re-selecting only lower it further, so ``tolerance``
    compares like with like even when pairs enter or leave the fit.
    """
    n = d.shape[0]
    closest = np.arange(n) if keep is None or keep >= n else np.sort(np.argpartition(d, keep - 1)[:keep])
    dc = d[closest]
    if max_distance is None:
        return closest, float(np.sqrt(np.mean(dc**2)))
    return closest[dc <= max_distance], float(np.sqrt(np.mean(np.minimum(dc, max_distance) ** 2)))


def _run(src, tgt, tree, rot, t, max_iterations, tolerance, max_distance, keep):
    """One ICP descent from ``(rot, t)``: ``(rot, t, rmse over all points, iterations, converged)``."""
    d, idx = tree.query(src @ rot.T + t)
    sel, err = _select(d, max_distance, keep)
    converged = False
    it = 0
    while sel.size and it < max_iterations:
        it += 1
        rot, t = rigid_align(src[sel], tgt[idx[sel]])
        d, idx = tree.query(src @ rot.T + t)
        sel, new_err = _select(d, max_distance, keep)
        improvement, err = err - new_err, new_err
        if improvement <= tolerance:
            converged = True
            break
    return rot, t, float(np.sqrt(np.mean(d**2))), it, converged


def icp(
    source,
    target,
    *,
    max_iterations: int = 100,
    tolerance: float = 1e-10,
    initial=None,
    rotations: int = 1,
    max_distance: float | None = None,
    trim: float | None = None,
) -> ICPResult:
    """Align ``source`` onto ``target`` by point-to-point ICP (Besl & McKay 1992): ``apply(source) ~ target``.

    Each iteration matches every source point to its nearest target point (a KD-tree built once on the
    target), then solves the best rigid transform for those pairs in closed form
    (:func:`torchrl_ratslam.metrics.rigid_align`). It stops when the fit's RMSE improves by at most
    ``tolerance`` (``converged=True``) or after ``max_iterations`` (``converged=False``). The fit's RMSE
    is over the pairs ``trim`` keeps, with distances capped at ``max_distance``; it never grows from one
    iteration to the next. ICP finds a local minimum: from a start far off (more than some 20 degrees
    for the clouds in the tests) it may settle elsewhere, hence ``rotations``.

    Args:
        source: ``(N, 2)`` positions or ``(N, 3)`` poses (only x, y are used), ``N >= 3``; array-like or a
            torch tensor, e.g. ``em.exp_pose[b, :em.num_exps[b]]``.
        target: ``(M, 2)`` or ``(M, 3)``, ``M >= 3``; ``M`` need not equal ``N``.
        max_iterations: the most fit steps per start (>= 1).
        tolerance: ICP stops once an iteration improves the fit's RMSE (m) by no more than this (>= 0;
            0 runs to a fixed point or ``max_iterations``).
        initial: the starting transform: None (no rotation, centroids matched), an ``(R (2, 2), t (2,))``
            pair or a ``(3, 3)`` homogeneous matrix.
        rotations: ``K >= 1`` starts: the initial transform followed by rotations by ``2 pi k / K``,
            ``k = 0..K-1``, about the transformed source centroid. The start with the lowest final
            ``rmse`` is kept (starts within ``1e-12`` of each other, relative to the map size, count as
            ties, and the first one wins). Use ``K >= 8`` for maps in arbitrary frames.
        max_distance: pairs farther apart than this (m) are left out of the fit (outlier rejection). Keep
            it above the start's misalignment: points still that far off are left out too, and ICP can
            settle short of the alignment. If no pair is within it at the start, ICP stops
            (``iterations=0``, ``converged=False``).
        trim: in ``(0, 1]``: fit only the ``round(trim * N)`` closest pairs (at least 3) each iteration
            (trimmed ICP, Chetverikov et al. 2002). With ``max_distance`` too, a pair must pass both.

    Returns:
        :class:`ICPResult`; its ``rmse`` is over *all* source points, whatever was fitted.

    Raises:
        ValueError: naming the argument, for a bad shape, fewer than 3 points, non-finite values or an
            option out of range.

    Example:
        >>> import numpy as np
        >>> target = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
        >>> res = icp(target + [1.0, 0.0], target)  # the source is the target shifted by (1, 0)
        >>> np.allclose(res.translation, [-1.0, 0.0]), np.allclose(res.rotation, np.eye(2)), res.rmse < 1e-12
        (True, True, True)
    """
    src = _as_points("source", source)[:, :2]
    tgt = _as_points("target", target)[:, :2]
    _validate_options(max_iterations, tolerance, rotations, max_distance, trim)
    init = _initial_transform(initial)
    if init is None:
        init = (np.eye(2), tgt.mean(axis=0) - src.mean(axis=0))
    rot0, t0 = init
    centre = rot0 @ src.mean(axis=0) + t0  # the source centroid after the initial transform
    keep = None if trim is None else min(src.shape[0], max(_MIN_POINTS, int(round(trim * src.shape[0]))))
    tree = cKDTree(tgt)
    scale = max(1.0, float(np.max(np.ptp(tgt, axis=0))))
    best = None
    for k in range(int(rotations)):
        rk = _rot(2.0 * math.pi * k / rotations)
        rot, t = rk @ rot0, rk @ (t0 - centre) + centre
        run = _run(src, tgt, tree, rot, t, int(max_iterations), float(tolerance), max_distance, keep)
        if best is None or run[2] < best[2] - 1e-12 * scale:
            best = run
    rot, t, rmse, it, converged = best
    angle = float(wrap_angle(math.atan2(rot[1, 0], rot[0, 0])))
    return ICPResult(rotation=rot, translation=t, angle=angle, rmse=rmse, iterations=it, converged=converged)


def map_rmse(a, b, **icp_kwargs) -> float:
    """The ICP RMSE (m) of map ``a`` aligned onto map ``b``: ``icp(a, b, **icp_kwargs).rmse``. Not
    symmetric: the thesis aligns the multisession map (``a``) onto the single-session map (``b``). Pass
    positions, e.g. ``em.exp_pose[b, :n]`` for an experience map.

    Example:
        >>> import numpy as np
        >>> b = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.0], [0.0, 2.0]])
        >>> a = b @ np.array([[0.0, 1.0], [-1.0, 0.0]]) + [5.0, 5.0]  # b turned a quarter turn and moved
        >>> map_rmse(a, b, rotations=8) < 1e-12
        True
    """
    return icp(a, b, **icp_kwargs).rmse


def densify(points, edges, spacing: float):
    """Points every ``spacing`` (m) along the segments ``edges (L, 2)`` (index pairs into
    ``points (N, 2|3)``), the end points included: an experience map as the path of its links, for
    comparing two maps by their shape rather than by where their nodes happen to lie. Two samplings of
    one curve with nodes ``s`` apart are up to ``s / 2`` from each other's nearest node (RMSE about
    ``s / sqrt(12)`` when offset at random), while each node stays on the other's path: aligning a map's
    nodes onto the other's densified links measures how far the maps differ, not their spacing.

    Example:
        >>> import numpy as np
        >>> p = densify([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], [[0, 1], [1, 2]], spacing=0.25)
        >>> p.shape, sorted(p[p[:, 1] == 0.0, 0].tolist())  # the nodes, then 3 points inside each link
        ((9, 2), [0.0, 0.25, 0.5, 0.75, 1.0])
    """
    pts = _as_points("points", points, min_rows=1)[:, :2]
    e = np.asarray(_to_numpy(edges), dtype=np.float64)
    if (
        e.ndim != 2
        or e.shape[1] != 2
        or (e.size and (not np.all(e == np.round(e)) or e.min() < 0 or e.max() >= len(pts)))
    ):
        raise ValueError(f"edges must be (L, 2) indices into the {len(pts)} points, got shape {e.shape}")
    if (
        isinstance(spacing, bool)
        or not isinstance(spacing, numbers.Real)
        or not (math.isfinite(spacing) and spacing > 0)
    ):
        raise ValueError(f"spacing must be a finite number > 0 (m), got {spacing!r}")
    e = e.astype(np.int64)
    out = [pts]
    for a, b in e:
        n = int(math.ceil(np.hypot(*(pts[b] - pts[a])) / spacing))
        if n > 1:
            f = np.arange(1, n)[:, None] / n
            out.append(pts[a] + f * (pts[b] - pts[a]))
    return np.concatenate(out, axis=0)
