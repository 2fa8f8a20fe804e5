"""The tuning objective of RatSLAM parameters: a map's ICP error against the true path (thesis Eq. 4.10) and
its regularised form (Eq. 4.11, Gomes et al. 2022).

For a parameter set ``p`` and tours ``v_k``:

* Eq. 4.10: ``sum_k er(p, v_k)``, with ``er`` the ICP error (m) between the experience map that RatSLAM
  builds with ``p`` on tour ``v_k`` and the tour's true path;
* Eq. 4.11: ``sum_k er(p, v_k) * (1 + pen(R)) * log10(N_x + 10)``, with ``R`` = templates / experiences
  and ``N_x`` = experiences of that map; the last factor prefers maps with fewer nodes.

**The ratio penalty** ``pen(R)`` (:func:`ratio_penalty`). The thesis describes it as growing "only if R
is out of the recommended interval" ``[a, b]`` (OpenRatSLAM's advice: ``a = 0.5``, ``b = 0.9``), i.e.
``max(R - b, a - R, 0)``: 0 inside the band, the distance to it outside (``band``, the default). Eq. 4.11
as printed has ``max(R - a, b - R, 0)``, which is never 0 inside the band (its least value,
``(b - a) / 2``, is at the band's middle) and so prefers ``R = (a + b) / 2`` everywhere; it is available
as ``printed``.

**The ICP error** (:func:`map_error`). The map's links, sampled every ``spacing`` m
(:func:`~torchrl_ratslam.ratslam.icp.densify`), are aligned onto the true path by point-to-point ICP
(several starting rotations: the map's frame is arbitrary). The error is the RMS of the nearest-point
distances *both ways*, map to path and path to map: ``sqrt((e_mp^2 + e_pm^2) / 2)``. The one-way RMSE
alone rewards a map that collapsed onto a piece of the path (a map of one short link lies on the path:
error 0); the way back charges the part of the path the map misses. For a map that follows the whole
path the two directions agree.

**Failures.** A parameter set whose map is unusable (non-finite poses, or fewer than 3 experiences, too
few to align) is not an error: :func:`score_map` returns a :class:`MapScore` with ``failed`` set (the
reason) and ``objective = failure_score``, worse than any real map's, so a sweep goes on and the sampler
learns to avoid that region.

Example:
    >>> round(regularised_error(0.2, templates=35, experiences=50), 4)  # R = 0.7: 0.2 * log10(60)
    0.3556
    >>> round(regularised_error(0.2, templates=50, experiences=50), 4)  # R = 1.0: * (1 + 0.1)
    0.3912
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from torchrl_ratslam.ratslam.icp import densify, icp

__all__ = [
    "FAILURE_SCORE",
    "PENALTIES",
    "MapScore",
    "map_error",
    "ratio_penalty",
    "regularised_error",
    "score_map",
]

#: the objective of a parameter set whose map is unusable (see the module docstring)
FAILURE_SCORE = 1.0e4
#: each side of a nearest-point query is sampled this many times finer than the other, so that sampling adds
#: at most about ``spacing / (_FINE * sqrt(12))`` (RMS) to the error
_FINE = 10
#: the forms of Eq. 4.11's ratio penalty (see the module docstring)
PENALTIES = ("band", "printed")


def _real(name: str, value, lo: float | None = None, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    return float(value)


def _count(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def ratio_penalty(
    templates: int, experiences: int, a: float = 0.5, b: float = 0.9, form: str = "band"
) -> float:
    """``pen(R)`` of Eq. 4.11 for ``R = templates / experiences`` (without the ``1 +``):
    ``max(R - b, a - R, 0)`` (``form="band"``) or ``max(R - a, b - R, 0)`` (``form="printed"``).

    Example:
        >>> [round(ratio_penalty(t, 10), 3) for t in (7, 10, 2)]  # R = 0.7, 1.0, 0.2
        [0.0, 0.1, 0.3]
        >>> [round(ratio_penalty(t, 10, form="printed"), 3) for t in (7, 10, 2)]
        [0.2, 0.5, 0.7]
    """
    t, e = _count("templates", templates, 0), _count("experiences", experiences, 1)
    a, b = _real("a", a, lo=0.0), _real("b", b, lo=0.0)
    if a > b:
        raise ValueError(f"the band [a, b] needs a <= b, got a={a}, b={b}")
    if form not in PENALTIES:
        raise ValueError(f"form must be one of {PENALTIES}, got {form!r}")
    r = t / e
    return max(r - b, a - r, 0.0) if form == "band" else max(r - a, b - r, 0.0)


def regularised_error(
    icp_error: float,
    templates: int,
    experiences: int,
    a: float = 0.5,
    b: float = 0.9,
    form: str = "band",
) -> float:
    """One tour's term of Eq. 4.11: ``icp_error * (1 + pen(R)) * log10(experiences + 10)``.

    Example:
        >>> round(regularised_error(1.0, templates=5, experiences=90), 4)  # R = 0.056: (1 + 0.444) * 2
        2.8889
    """
    err = _real("icp_error", icp_error, lo=0.0)
    pen = ratio_penalty(templates, experiences, a, b, form)
    return err * (1.0 + pen) * math.log10(int(experiences) + 10)


def map_error(
    nodes,
    edges,
    truth,
    spacing: float = 0.05,
    rotations: int = 8,
    max_iterations: int = 100,
    tolerance: float = 1e-7,
) -> float:
    """The symmetric ICP error (m) of a map against the true path (see the module docstring).

    Args:
        nodes: ``(N, 2|3)`` map positions (an experience map's ``exp_pose``), ``N >= 3``.
        edges: ``(L, 2)`` links (indices into ``nodes``); the map is compared as the path of its links.
        truth: ``(M, 2|3)`` true positions along the tour, ``M >= 3`` (a frame's pose each).
        spacing: sampling step (m) of the links (:func:`densify`) and, by arc length, of the true path;
            each nearest-point query goes to the other curve sampled 10 times finer.
        rotations, max_iterations, tolerance: ICP's starts, iterations per start and stopping
            improvement (m) (:func:`~torchrl_ratslam.ratslam.icp.icp`); a 0.1 um improvement is far below
            what separates two parameter sets, and stops ICP long before 100 iterations.

    Example:
        >>> import numpy as np
        >>> sq = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
        >>> ring = [[0, 1], [1, 2], [2, 3], [3, 0]]
        >>> truth = np.concatenate([np.linspace(sq[i], sq[i - 3], 200, endpoint=False) for i in range(4)])
        >>> c, s = np.cos(1.0), np.sin(1.0)
        >>> map_error(sq @ np.array([[c, -s], [s, c]]).T + 5.0, ring, truth) < 0.005  # moved and turned
        True
        >>> round(map_error(sq[:2], [[0, 1]], truth), 2) > 0.5   # one side only: most of the path missed
        True
    """
    pts = np.asarray(nodes, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"nodes must have shape (N, 2) or (N, 3), got {pts.shape}")
    pts = pts[:, :2]
    src = densify(pts, edges, spacing)
    if src.shape[0] < 3:
        raise ValueError(f"the map gives {src.shape[0]} points; at least 3 are needed to align it")
    tru = np.asarray(truth, dtype=np.float64)
    if tru.ndim != 2 or tru.shape[1] < 2 or tru.shape[0] < 3:
        raise ValueError(f"truth must have shape (M >= 3, 2) or (M, 3), got {tru.shape}")
    fine = spacing / _FINE
    # the starts on the path sampled as the map is, then one descent on the fine path from the best
    path = _resample(tru[:, :2], spacing)
    coarse = icp(src, path, rotations=rotations, max_iterations=max_iterations, tolerance=tolerance)
    fit = icp(
        src,
        _resample(tru[:, :2], fine),
        initial=(coarse.rotation, coarse.translation),
        max_iterations=max_iterations,
        tolerance=tolerance,
    )
    aligned_map = densify(fit.apply(pts), edges, fine)
    back, _ = cKDTree(aligned_map).query(_resample(tru[:, :2], spacing))
    return float(math.sqrt(0.5 * (fit.rmse**2 + float(np.mean(back**2)))))


def _resample(path: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` m of arc length along the polyline ``path (M, 2)``, both ends included (a
    robot that stands still or slows down does not weigh more)."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    q = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(q, s, path[:, i]) for i in range(2)], axis=1)


@dataclass(frozen=True)
class MapScore:
    """One map's score on one tour (:func:`score_map`).

    ``icp_error`` (m; Eq. 4.10's ``er``), ``templates``, ``experiences``, ``ratio`` (``R``), ``objective``
    (Eq. 4.11's term, or ``failure_score``), ``failed`` (``None``, or why the map is unusable; then
    ``icp_error`` is ``nan``).

    Example:
        >>> s = MapScore(icp_error=0.1, templates=7, experiences=10, ratio=0.7, objective=0.13, failed=None)
        >>> s.to_dict()["ratio"]
        0.7
    """

    icp_error: float
    templates: int
    experiences: int
    ratio: float
    objective: float
    failed: str | None = None

    def to_dict(self) -> dict:
        """A JSON-ready dict (NaN as ``None``)."""
        items = asdict(self).items()
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in items}


def score_map(
    nodes,
    edges,
    templates: int,
    truth,
    a: float = 0.5,
    b: float = 0.9,
    form: str = "band",
    spacing: float = 0.05,
    failure_score: float = FAILURE_SCORE,
) -> MapScore:
    """Score one experience map (``nodes (N, 2|3)``, ``edges (L, 2)``, ``templates`` count) against the
    true path ``truth (M, 2|3)``: :func:`map_error` and :func:`regularised_error`, or a failure (module
    docstring).

    Example:
        >>> import numpy as np
        >>> truth = np.stack([np.linspace(0, 4, 81), np.zeros(81)], 1)
        >>> nodes = np.stack([np.linspace(0, 4, 5), np.zeros(5)], 1)
        >>> s = score_map(nodes, [[i, i + 1] for i in range(4)], templates=3, truth=truth)
        >>> round(s.icp_error, 6), s.ratio, round(s.objective, 6)
        (0.0, 0.6, 0.0)
        >>> score_map(nodes[:2], [[0, 1]], templates=2, truth=truth).failed
        'only 2 experiences (at least 3 are needed)'
    """
    fail = _real("failure_score", failure_score, lo=0.0, lo_open=True)
    pts = np.asarray(nodes, dtype=np.float64)
    n = int(pts.shape[0]) if pts.ndim == 2 else 0
    t = _count("templates", templates, 0)
    ratio = t / n if n else float("nan")
    reason = None
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"nodes must have shape (N, 2) or (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts[:, :2])):
        reason = "non-finite experience poses (the map diverged)"
    elif n < 3:
        reason = f"only {n} experiences (at least 3 are needed)"
    if reason is not None:
        return MapScore(float("nan"), t, n, ratio, fail, reason)
    err = map_error(pts, edges, truth, spacing=spacing)
    return MapScore(err, t, n, ratio, min(regularised_error(err, t, n, a, b, form), fail), None)
