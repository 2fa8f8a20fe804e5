"""Automatic RatSLAM parameter tuning (thesis 4.2.5): run parameter sets over recorded tours and score the
maps with the regularised objective of Eq. 4.11 (:mod:`torchrl_ratslam.ratslam.tuning`).

The hydra entry point is :mod:`torchrl_ratslam.tune` (``python -m torchrl_ratslam.tune -m``: an Optuna
sweep); this module holds what it runs:

* :class:`TuneSettings`: the ``tune:`` config section (tours, odometry, objective), validated;
* :func:`tour_data`: a named tour (:data:`TOURS`) rendered once per process and kept;
* :func:`run_population`: B parameter sets over one tour. Sets that differ only in
  :data:`~torchrl_ratslam.ratslam.PER_STREAM_KEYS` run as the B streams of one batched RatSLAM
  (:meth:`~torchrl_ratslam.ratslam.RatSLAM.from_configs`); other differences (template size,
  ``vt_shift_match``) split the population into groups;
* :func:`evaluate`: the per-tour :class:`~torchrl_ratslam.ratslam.tuning.MapScore` and the totals of Eq.
  4.10 and Eq. 4.11 for each parameter set;
* :func:`write_summary`: the end of a sweep: ``trials.csv``, ``best_preset.yaml`` (a ready-to-use RatSLAM
  preset), ``generalisation.md`` / ``.json`` (best and default parameters on the training and the
  held-out tours), ``objective_history.png`` and ``maps.png``.

A parameter set that makes RatSLAM raise or diverge, or leaves fewer than 3 experiences, is scored
``failure_score`` on that tour (the reason is kept), never crashing the sweep.

Example:
    >>> from torchrl_ratslam.ratslam import RatSLAMConfig
    >>> s = TuneSettings(tours=("lab_small_ccw",), laps=0.5, fps=2.0, height=32, width=128, progress=False)
    >>> res = evaluate([RatSLAMConfig.from_preset("virtual_tour")], s)[0]
    >>> sorted(res.tours), res.failed
    (['lab_small_ccw'], False)
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from torchrl_ratslam.envs.tours import Tour
from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig
from torchrl_ratslam.ratslam.tuning import FAILURE_SCORE, PENALTIES, MapScore, score_map

__all__ = [
    "ODOMETRY",
    "TOURS",
    "TrialResult",
    "TuneSettings",
    "evaluate",
    "run_population",
    "tour_data",
    "write_summary",
]

log = logging.getLogger(__name__)

#: the tours a tuning run can use, by name: ``(laps, fps, height, width) -> Tour``
TOURS: dict[str, Callable[..., Tour]] = {
    "lab_small_ccw": lambda laps, fps, **r: Tour.rectangle_loop("small", "ccw", laps=laps, fps=fps, **r),
    "lab_small_cw": lambda laps, fps, **r: Tour.rectangle_loop("small", "cw", laps=laps, fps=fps, **r),
    "lab_large_ccw": lambda laps, fps, **r: Tour.rectangle_loop("large", "ccw", laps=laps, fps=fps, **r),
    "lab_large_cw": lambda laps, fps, **r: Tour.rectangle_loop("large", "cw", laps=laps, fps=fps, **r),
    "lab_eight": lambda laps, fps, **r: Tour.figure_eight(laps=laps, fps=fps, **r),
    "virtual_tour": lambda laps, fps, **r: Tour.ellipse(laps=laps, fps=fps, **r),
}
#: ``visual``: RatSLAM's visual odometry from the images (its ``vtrans_*`` / ``vrot_*`` parameters matter);
#: ``wheel``: the tour's exact odometry
ODOMETRY = ("visual", "wheel")
OBJECTIVES = ("regularised", "unregularised")


def _positive(name: str, value: Any, integer: bool = False) -> None:
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok or not math.isfinite(value) or value <= 0:
        raise ValueError(f"tune.{name} = {value!r}: expected a {'whole ' if integer else ''}number > 0")


@dataclass(frozen=True)
class TuneSettings:
    """The ``tune:`` section of ``conf/tune.yaml`` (every field is a key there), validated on construction
    (``ValueError`` naming ``tune.<key>`` and what is allowed).

    ``tours``: the training tours v_k (names of :data:`TOURS`); ``test_tours``: held-out tours, scored at
    the end of a sweep for the best and the default parameters; ``laps``, ``fps``, ``height``, ``width``:
    how the tours are driven and rendered; ``odometry`` (:data:`ODOMETRY`); ``a``, ``b``: the band of
    ``R = templates / experiences``; ``penalty``: ``band`` or ``printed`` (see
    :mod:`torchrl_ratslam.ratslam.tuning`); ``objective``: ``regularised`` (Eq. 4.11, the default) or
    ``unregularised`` (Eq. 4.10), the value a trial returns to the sweeper; ``spacing``: ICP sampling (m);
    ``failure_score``: a failed tour's score; ``progress``: progress bars; ``datasets``: your own
    recordings as tours, ``{name: {source, odometry, fps}}`` (:func:`dataset_data`), usable by name in
    ``tours`` and ``test_tours``.

    Example:
        >>> TuneSettings(tours=("lab_eight",)).odometry
        'visual'
        >>> try:
        ...     TuneSettings(tours=("nowhere",))
        ... except ValueError as e:
        ...     print(str(e)[:52])
        tune.tours: unknown tour 'nowhere'; expected names f
    """

    tours: tuple[str, ...] = ("lab_small_ccw",)
    test_tours: tuple[str, ...] = ("lab_small_cw", "lab_eight")
    laps: float = 2.0
    fps: float = 5.0
    height: int = 64
    width: int = 256
    odometry: str = "visual"
    a: float = 0.5
    b: float = 0.9
    penalty: str = "band"
    objective: str = "regularised"
    spacing: float = 0.05
    failure_score: float = FAILURE_SCORE
    progress: bool = True
    datasets: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.datasets, dict):
            raise ValueError(
                f"tune.datasets = {self.datasets!r}: expected a mapping {{name: {{source, odometry}}}}"
            )
        for name, spec in self.datasets.items():
            if name in TOURS:
                raise ValueError(f"tune.datasets.{name}: the name of a built-in tour; choose another")
            keys = set(spec) if isinstance(spec, dict) else set()
            if not {"source", "odometry"} <= keys or keys - {"source", "odometry", "fps"}:
                raise ValueError(
                    f"tune.datasets.{name} = {spec!r}: expected keys source (a video or image folder), "
                    "odometry (its CSV) and optionally fps"
                )
            for key in ("source", "odometry"):
                if not Path(str(spec[key])).exists():
                    raise ValueError(f"tune.datasets.{name}.{key}: {spec[key]} does not exist")
        known = sorted(TOURS) + sorted(self.datasets)
        for key in ("tours", "test_tours"):
            names = getattr(self, key)
            if isinstance(names, str) or not isinstance(names, (tuple, list)):
                raise ValueError(f"tune.{key} = {names!r}: expected a list of tour names")
            object.__setattr__(self, key, tuple(names))
            for n in names:
                if n not in known:
                    raise ValueError(f"tune.{key}: unknown tour {n!r}; expected names from {known}")
        if not self.tours:
            raise ValueError("tune.tours is empty: expected at least one training tour")
        for key in ("laps", "fps", "spacing", "failure_score"):
            _positive(key, getattr(self, key))
        for key in ("height", "width"):
            _positive(key, getattr(self, key), integer=True)
        for key, allowed in (("odometry", ODOMETRY), ("penalty", PENALTIES), ("objective", OBJECTIVES)):
            if getattr(self, key) not in allowed:
                raise ValueError(f"tune.{key} = {getattr(self, key)!r}: expected one of {list(allowed)}")
        for key in ("a", "b"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"tune.{key} = {v!r}: expected a number >= 0")
        if self.a > self.b:
            raise ValueError(f"tune.a = {self.a} > tune.b = {self.b}: the band [a, b] needs a <= b")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TuneSettings:
        """From the ``tune:`` mapping; unknown keys raise ``ValueError`` naming them.

        Example:
            >>> TuneSettings.from_dict({"tours": ["lab_eight"], "fps": 4}).fps
            4
        """
        known = set(cls.__dataclass_fields__)
        extra = sorted(set(d) - known)
        if extra:
            raise ValueError(f"tune: unknown key(s) {extra}; expected keys from {sorted(known)}")
        return cls(**d)

    def __hash__(self) -> int:  # datasets is a dict: hash its items
        items = tuple((k, tuple(sorted(v.items()))) for k, v in sorted(self.datasets.items()))
        return hash((self.tours, self.test_tours, self.laps, self.fps, self.odometry, items))

    def data(self, name: str) -> dict[str, np.ndarray]:
        """The tour ``name``: a built-in one (:func:`tour_data`) or one of :attr:`datasets`
        (:func:`dataset_data`)."""
        if name in self.datasets:
            spec = self.datasets[name]
            fps = spec.get("fps")
            return dataset_data(
                str(spec["source"]), str(spec["odometry"]), None if fps is None else float(fps)
            )
        return tour_data(name, self.laps, self.fps, self.height, self.width)


@lru_cache(maxsize=16)
def tour_data(
    name: str, laps: float, fps: float, height: int = 64, width: int = 256
) -> dict[str, np.ndarray]:
    """The tour ``name`` (:data:`TOURS`) rendered once per process: ``image (T, H, W)`` uint8, ``vtrans``,
    ``vrot``, ``dt`` (T,) and ``truth (T, 3)`` (the true poses). Arrays are read-only.

    Example:
        >>> d = tour_data("lab_small_ccw", 0.1, 2.0, 8, 32)
        >>> d["image"].shape, d["truth"].shape
        ((7, 8, 32), (7, 3))
    """
    if name not in TOURS:
        raise ValueError(f"tour {name!r}: expected one of {sorted(TOURS)}")
    tour = TOURS[name](laps, fps, height=height, width=width)
    arr = tour.arrays()
    out = {k: np.ascontiguousarray(arr[k]) for k in ("image", "vtrans", "vrot", "dt")}
    out["truth"] = np.ascontiguousarray(tour.poses)
    for v in out.values():
        v.setflags(write=False)
    return out


@lru_cache(maxsize=8)
def dataset_data(source: str, odometry: str, fps: float | None = None) -> dict[str, np.ndarray]:
    """A recording as a tour (:class:`~torchrl_ratslam.envs.datasets.VideoOdometryDataset`: a video or an
    image folder and an odometry CSV with ``vtrans, vrot`` and optionally ``time``, ``x, y, th``), read
    once per process, in the arrays of :func:`tour_data`. The ground truth is the CSV's true poses ``x, y,
    th`` when it has them, else the odometry integrated (the thesis's ground truth for recorded data).
    Frames must all have one size; colour frames are made grey.

    Example:
        >>> import os, tempfile, cv2
        >>> d = tempfile.mkdtemp(); os.mkdir(os.path.join(d, "img"))
        >>> for i in range(4):
        ...     _ = cv2.imwrite(os.path.join(d, "img", f"{i:03d}.png"), np.full((8, 32), 20 * i, np.uint8))
        >>> with open(os.path.join(d, "odo.csv"), "w") as f:
        ...     _ = f.write("time,vtrans,vrot\\n0,0,0\\n1,1,0\\n2,1,0\\n3,1,0\\n")
        >>> data = dataset_data(os.path.join(d, "img"), os.path.join(d, "odo.csv"))
        >>> data["image"].shape, data["truth"][:, 0].tolist()   # dead reckoning: 1 m a frame along x
        ((4, 8, 32), [0.0, 1.0, 2.0, 3.0])
    """
    from torchrl_ratslam.envs.datasets import VideoOdometryDataset
    from torchrl_ratslam.envs.tours import integrate_odometry

    ds = VideoOdometryDataset(source, odometry, fps=fps, grayscale=True)
    items = list(ds)
    shapes = {it.image.shape for it in items}
    if len(shapes) != 1:
        raise ValueError(f"dataset {source}: frames of several sizes {sorted(shapes)}; expected one size")
    out = {
        "image": np.stack([it.image for it in items]),
        "vtrans": np.array([it.vtrans for it in items]),
        "vrot": np.array([it.vrot for it in items]),
        "dt": np.array([it.dt for it in items]),
    }
    if ds.has_pose:
        out["truth"] = np.array([it.pose for it in items], dtype=np.float64)
    else:
        out["truth"] = integrate_odometry(out["vtrans"], out["vrot"], out["dt"])
    for v in out.values():
        v.setflags(write=False)
    return out


@dataclass
class _Map:
    """One stream's final experience map: positions ``(N, 3)``, links ``(L, 2)``, templates."""

    nodes: np.ndarray
    edges: np.ndarray
    templates: int
    failed: str | None = None


def _groups(configs: Sequence[RatSLAMConfig]) -> list[list[int]]:
    """Indices of ``configs`` that may share one batched RatSLAM (equal outside the per-stream keys)."""
    from torchrl_ratslam.ratslam import PER_STREAM_KEYS

    keys: dict[tuple, list[int]] = {}
    for i, c in enumerate(configs):
        d = c.to_dict()
        k = tuple(sorted((n, repr(v)) for n, v in d.items() if n not in PER_STREAM_KEYS))
        keys.setdefault(k, []).append(i)
    return list(keys.values())


def _drive(slam: RatSLAM, data: dict[str, np.ndarray], odometry: str, desc: str, progress: bool) -> None:
    """Every frame of ``data`` through ``slam`` (all streams see the same frame). With ``wheel`` odometry
    each frame has the tour's ``vtrans``, ``vrot`` and ``dt``; with ``visual`` RatSLAM's visual odometry
    measures them, and ``dt`` is left to RatSLAM (``1 / camera_hz``, the frame period the visual odometry
    assumes: its rotation from a 360-degree panorama is then exact, and ``vtrans_scaling`` absorbs
    the frame rate)."""
    B = slam.num_streams
    img = torch.from_numpy(np.array(data["image"]))
    dts = data["dt"]
    for i in tqdm(range(img.shape[0]), desc=desc, unit="frame", leave=False, disable=not progress):
        frame = img[i].expand(B, *img.shape[1:])
        if odometry == "wheel":
            dt = torch.full((B,), float(dts[i]), dtype=torch.float64)
            v = torch.full((B,), float(data["vtrans"][i]), dtype=torch.float64)
            w = torch.full((B,), float(data["vrot"][i]), dtype=torch.float64)
            slam.step_flat(frame, v, w, dt)
        else:  # visual odometry gives rates for frames 1 / camera_hz apart: its dt is the default
            slam.step_flat(frame, None, None, None)


def _maps(slam: RatSLAM) -> list[_Map]:
    em = slam.experience_map
    out = []
    for b in range(slam.num_streams):
        n, nl = int(em.num_exps[b]), int(em.num_links[b])
        edges = torch.stack([em.link_src[b, :nl], em.link_dst[b, :nl]], 1).numpy().astype(np.int64)
        nodes = em.exp_pose[b, :n].double().numpy().copy()
        out.append(_Map(nodes, edges, int(slam.local_view.num_templates[b])))
    return out


def run_population(
    configs: Sequence[RatSLAMConfig],
    data: dict[str, np.ndarray],
    odometry: str = "visual",
    progress: bool = False,
    desc: str = "tour",
) -> list[_Map]:
    """Each parameter set of ``configs`` over the tour ``data`` (:func:`tour_data`); returns the final maps
    in order. Sets equal outside :data:`~torchrl_ratslam.ratslam.PER_STREAM_KEYS` run as one batched
    RatSLAM. A group whose RatSLAM raises gets ``failed`` set (the error), not an exception.

    Example:
        >>> from torchrl_ratslam.ratslam import RatSLAMConfig
        >>> base = RatSLAMConfig.from_preset("virtual_tour", template_x_size=64, template_y_size=16)
        >>> cfgs = [base.replace(vt_match_threshold=t) for t in (0.01, 0.2)]
        >>> maps = run_population(cfgs, tour_data("lab_small_ccw", 0.5, 2.0, 32, 128))
        >>> maps[0].templates > maps[1].templates   # a strict threshold stores more templates
        True
    """
    if odometry not in ODOMETRY:
        raise ValueError(f"odometry = {odometry!r}: expected one of {list(ODOMETRY)}")
    out: list[_Map | None] = [None] * len(configs)
    for idx in _groups(configs):
        try:
            slam = RatSLAM.from_configs([configs[i] for i in idx])
            _drive(slam, data, odometry, desc, progress)
            maps = _maps(slam)
        except (ValueError, RuntimeError, FloatingPointError) as e:
            reason = f"{type(e).__name__}: {e}"
            maps = [_Map(np.zeros((0, 3)), np.zeros((0, 2), np.int64), 0, reason) for _ in idx]
        for i, m in zip(idx, maps):
            out[i] = m
    return out  # type: ignore[return-value]


@dataclass
class TrialResult:
    """One parameter set's scores: ``tours`` (name -> :class:`MapScore`), ``objective`` (the sum of the
    chosen form, what a trial returns), ``regularised`` (Eq. 4.11), ``unregularised`` (Eq. 4.10, over
    the tours that did not fail; ``nan`` if all failed), ``failed`` (any tour failed) and the maps."""

    tours: dict[str, MapScore]
    objective: float
    regularised: float
    unregularised: float
    failed: bool
    maps: dict[str, Any] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (without the maps)."""
        fin = math.isfinite(self.unregularised)
        return {
            "objective": self.objective,
            "regularised": self.regularised,
            "unregularised": self.unregularised if fin else None,
            "failed": self.failed,
            "tours": {k: v.to_dict() for k, v in self.tours.items()},
        }


def evaluate(
    configs: Sequence[RatSLAMConfig], settings: TuneSettings, tours: Sequence[str] | None = None
) -> list[TrialResult]:
    """Score each parameter set on ``tours`` (default ``settings.tours``); see the module docstring."""
    names = settings.tours if tours is None else tuple(tours)
    per: list[dict[str, MapScore]] = [{} for _ in configs]
    maps: list[dict[str, Any]] = [{} for _ in configs]
    for name in names:
        data = settings.data(name)
        for i, m in enumerate(run_population(configs, data, settings.odometry, settings.progress, name)):
            if m.failed is not None:
                s = MapScore(float("nan"), 0, 0, float("nan"), settings.failure_score, m.failed)
            else:
                s = score_map(
                    m.nodes,
                    m.edges,
                    m.templates,
                    data["truth"],
                    settings.a,
                    settings.b,
                    settings.penalty,
                    settings.spacing,
                    settings.failure_score,
                )
            per[i][name] = s
            maps[i][name] = m
    results = []
    for i in range(len(configs)):
        scores = per[i]
        reg = float(sum(s.objective for s in scores.values()))
        ok = [s.icp_error for s in scores.values() if s.failed is None]
        failed = len(ok) < len(scores)
        unreg = float(sum(ok)) if ok else float("nan")
        if settings.objective == "regularised":
            obj = reg
        else:  # Eq. 4.10; a failed tour still counts failure_score
            fail = settings.failure_score
            obj = float(sum(s.icp_error if s.failed is None else fail for s in scores.values()))
        results.append(TrialResult(scores, obj, reg, unreg, failed, maps[i]))
    return results


# ---------------------------------------------------------------------------------------------- summary
def _read_trials(sweep: Path) -> list[dict[str, Any]]:
    trials = []
    for p in sorted(sweep.glob("*/trial.json"), key=lambda q: (len(q.parent.name), q.parent.name)):
        try:
            t = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            log.warning("tuning summary: skipped %s (%s)", p, e)
            continue
        t["dir"] = str(p.parent)
        trials.append(t)
    return trials


def _preset_yaml(cfg: RatSLAMConfig, header: str) -> str:
    lines = [f"# {h}" for h in header.splitlines()]
    for k, v in cfg.to_dict().items():
        lines.append(f"{k}: {json.dumps(v) if not isinstance(v, str) else v}")
    return "\n".join(lines) + "\n"


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_summary(
    sweep_dir: str | Path, default: RatSLAMConfig, settings: TuneSettings, plots: bool = True
) -> dict[str, Any]:
    """The end of a tuning sweep (the ``trial.json`` of each job below ``sweep_dir``): writes
    ``trials.csv``, ``best_preset.yaml``, ``generalisation.json`` / ``.md``, and with ``plots``
    ``objective_history.png`` and ``maps.png``; returns the summary dict (also ``generalisation.json``).
    Raises ``ValueError`` if no trial finished."""
    sweep = Path(sweep_dir)
    trials = _read_trials(sweep)
    if not trials:
        raise ValueError(f"no trial.json below {sweep}: no trial of the sweep finished")
    keys = sorted({k for t in trials for k in t.get("params", {})})
    with open(sweep / "trials.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "objective", "regularised", "unregularised", "failed", *keys])
        for i, t in enumerate(trials):
            w.writerow(
                [i, t["objective"], t["regularised"], t["unregularised"], int(t["failed"])]
                + [t["params"].get(k, "") for k in keys]
            )
    best_i = int(np.argmin([t["objective"] for t in trials]))
    best_t = trials[best_i]
    best = RatSLAMConfig.from_dict(best_t["ratslam"])
    tuned = ", ".join(f"{k}={best_t['params'][k]}" for k in keys if k in best_t["params"])
    header = (
        f"RatSLAM preset tuned by python -m torchrl_ratslam.tune (trial {best_i} of {len(trials)}; "
        f"objective {best_t['objective']:.6g} on {list(settings.tours)}, {settings.odometry} odometry).\n"
        f"Tuned: {tuned}.\n"
        "Use it: copy it to conf/ratslam/<name>.yaml and pass ratslam=<name>, or "
        "RatSLAMConfig.from_dict(yaml.safe_load(open(path)))."
    )
    _atomic_write(sweep / "best_preset.yaml", _preset_yaml(best, header))
    t0 = time.perf_counter()
    every = tuple(dict.fromkeys(settings.tours + settings.test_tours))
    both = evaluate([default, best], settings, every)
    rows = {}
    for name in every:
        d, b = both[0].tours[name], both[1].tours[name]
        rows[name] = {
            "split": "train" if name in settings.tours else "test",
            "default": d.to_dict(),
            "tuned": b.to_dict(),
        }
    summary = {
        "trials": len(trials),
        "failed_trials": int(sum(bool(t["failed"]) for t in trials)),
        "best_trial": best_i,
        "best_params": best_t["params"],
        "best_objective": best_t["objective"],
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.__dict__.items()},
        "tours": rows,
        "evaluation_s": round(time.perf_counter() - t0, 2),
    }
    _atomic_write(sweep / "generalisation.json", json.dumps(summary, indent=2) + "\n")
    _atomic_write(sweep / "generalisation.md", _generalisation_md(rows))
    if plots:
        from torchrl_ratslam.experiments.tuning_plots import plot_history, plot_maps

        plot_history(trials, sweep / "objective_history.png")
        plot_maps(both, every, settings, sweep / "maps.png")
    return summary


def _generalisation_md(rows: dict[str, dict[str, Any]]) -> str:
    def f(v: Any, nd: int = 4) -> str:
        return "failed" if v is None else f"{v:.{nd}f}"

    out = [
        "| tour | split | ICP error default (m) | ICP error tuned (m) | Eq. 4.11 default | Eq. 4.11 tuned "
        "| experiences default / tuned | R default / tuned |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        d, t = r["default"], r["tuned"]
        out.append(
            f"| {name} | {r['split']} | {f(d['icp_error'])} | {f(t['icp_error'])} | {f(d['objective'])} | "
            f"{f(t['objective'])} | {d['experiences']} / {t['experiences']} | "
            f"{f(d['ratio'], 2)} / {f(t['ratio'], 2)} |"
        )
    return "\n".join(out) + "\n"
