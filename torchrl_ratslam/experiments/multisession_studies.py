"""The thesis's multisession studies (thesis 4.3, Figs. 17-23) with
:class:`~torchrl_ratslam.ratslam.merge.Multisession`: two sessions merged (Virtual Tour, Lab Tour) and many
sessions merged in turn (a rat trajectory), each against one session over the same path.

**Virtual Tour** (``virtual``). An ellipse tour (``Tour.ellipse``: a = 3 m, b = 2 m, 0.5 m/s, 5 fps) in a
textured room, the ``virtual_tour`` preset, clean odometry:

* **session 1** drives three quarters of a lap from ellipse angle 0 and saves its map;
* **session 2** starts at angle 1.75 pi (outside session 1's path), drives three laps with session 1's map
  loaded and merges when it reaches session 1's start;
* the **ablation** repeats session 2 without operation (iii) (``shift_associations=False``);
* the **single session** drives the whole 3.75 laps from angle 0 in one go.

**Lab Tour** (``lab``). The figure-eight room (``Tour.rectangle_loop``, 0.3 m/s, 5 fps), the same preset:

* **session 1** drives two laps of the small loop (counter-clockwise) and saves its map;
* **session 2** drives two laps of the large loop (clockwise, so that it goes up the line x = 3.5 the loops
  share the way session 1 did), starting on its far side (``start`` = 0.4 of a lap from its top-left
  corner), with session 1's map loaded; it merges on the shared line;
* the **ablation** as above;
* the **single session** drives two laps of the whole figure-eight (``Tour.figure_eight``).

**Many sessions** (``rat``). The Sargolini et al. (2006) rat trajectory (``Tour.rat``, 1 m box, the
``rat_room`` preset, 5 fps), its first 300 s cut into five 60-s sessions. Each session loads the map the
previous one saved (merged by then) and merges into it; the **single session** drives the 300 s at once.
The thesis merged five iRat sessions this way.

:func:`run` writes ``results.json`` (experiences and templates of each map, the merge events, ICP RMSE of
the multisession map onto the single-session map's nodes and links and of each map onto the true path, the
extent, and the acceptance checks), ``results.md`` and the figures ``maps.png`` (ICP-aligned onto the
single-session map) and ``stages.png`` (maps and pose-cell activity before, at and after the merge). Run
the studies with hydra (:mod:`torchrl_ratslam.multisession`) or ``benchmarks/study_multisession.py``::

    python -m torchrl_ratslam.multisession study=lab_tour    # or virtual_tour, rat_sessions
    python -m torchrl_ratslam.multisession -m study=virtual_tour,lab_tour,rat_sessions

Example:
    >>> first, second, whole, truth = tours("lab", laps=2.0, fps=5.0)
    >>> first.name, second.name, whole.name, len(first), len(second), len(whole)
    ('lab_small_ccw', 'lab_large_cw', 'lab_eight', 347, 547, 893)
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from torchrl_ratslam.envs.tours import Tour
from torchrl_ratslam.ratslam import Multisession, RatSLAM, icp
from torchrl_ratslam.ratslam.icp import densify

__all__ = [
    "Stages",
    "drive",
    "plot",
    "plot_sessions",
    "plot_stages",
    "run",
    "run_sessions",
    "run_study",
    "snapshot",
    "study_results",
    "study_table",
    "tours",
]

log = logging.getLogger(__name__)


def drive(session, tour: Tour, label: str, watch=None) -> None:
    """Every frame of ``tour`` through ``session`` (a RatSLAM or a Multisession), with a progress bar;
    ``watch(i, out)``, if given, after each frame ``i`` with that frame's output."""
    arr = tour.arrays()
    for i in tqdm(range(len(tour)), desc=label, unit="frame", leave=False):
        dt = float(arr["dt"][i])
        out = session.step(
            torch.from_numpy(arr["image"][i]),
            vtrans=float(arr["vtrans"][i]),
            vrot=float(arr["vrot"][i]),
            dt=dt if dt > 0 else 1.0 / 10.0,
        )
        if watch is not None:
            watch(i, out)


def snapshot(slam: RatSLAM) -> dict:
    """Stream 0's map (nodes, links) and the x-y max projection of its pose-cell activity, copied."""
    em = slam.experience_map
    n_l = int(em.num_links[0])
    return {
        "nodes": nodes(slam).copy(),
        "edges": torch.stack([em.link_src[0, :n_l], em.link_dst[0, :n_l]], 1).numpy().copy(),
        "activity": slam.pose_cells.activity[0].amax(2).T.double().numpy().copy(),
        "templates": int(slam.num_templates),
    }


class Stages:
    """A ``watch`` for :func:`drive` that keeps the snapshots of the frame before and the frame of the
    first merge of a :class:`Multisession`."""

    def __init__(self, session: Multisession) -> None:
        self.session, self.last, self.before, self.after, self.frame = session, None, None, None, None

    def __call__(self, i: int, out) -> None:
        if self.after is None and bool(out["merged"]):
            # the frame as the merge event counts it (the session's frame counter)
            frame = self.session.events[-1].frame if self.session.events else i
            self.before, self.after, self.frame = self.last, snapshot(self.session.slam), frame
        elif self.after is None:
            self.last = snapshot(self.session.slam)


def nodes(slam: RatSLAM) -> np.ndarray:
    """Map positions ``(N, 2)`` of stream 0's experiences."""
    n = int(slam.experience_map.num_exps[0])
    return slam.experience_map.exp_pose[0, :n, :2].double().numpy()


def link_path(slam: RatSLAM, spacing: float = 0.01) -> np.ndarray:
    """Stream 0's map as points every ``spacing`` m along its links (:func:`densify`)."""
    em = slam.experience_map
    n_l = int(em.num_links[0])
    edges = torch.stack([em.link_src[0, :n_l], em.link_dst[0, :n_l]], 1).numpy()
    return densify(nodes(slam), edges, spacing)


#: the default laps of session 2 (Virtual Tour) or of each session (Lab Tour)
DEFAULT_LAPS = {"virtual": 3.0, "lab": 2.0, "rat": 0.0}


def tours(tour: str, laps: float, fps: float, start: float = 0.4) -> tuple[Tour, Tour, Tour, np.ndarray]:
    """Session 1, session 2, the single session and the true path ``(M, 2)`` of the study ``tour``."""
    if tour == "virtual":
        first = Tour.ellipse(laps=0.75, start_angle=0.0, fps=fps)
        second = Tour.ellipse(laps=laps, start_angle=1.75 * math.pi, fps=fps)
        whole = Tour.ellipse(laps=0.75 + laps, start_angle=0.0, fps=fps)
        return first, second, whole, Tour.ellipse(laps=1.0, fps=fps).poses[:, :2]
    if tour == "lab":
        first = Tour.rectangle_loop("small", "ccw", laps=laps, fps=fps)
        second = Tour.rectangle_loop("large", "cw", laps=laps, start_fraction=start, fps=fps)
        whole = Tour.figure_eight(laps=laps, fps=fps)
        return first, second, whole, Tour.figure_eight(laps=1.0, fps=fps).poses[:, :2]
    raise ValueError(f"tour must be 'virtual' or 'lab', got {tour!r}")


def run_study(
    laps: float = 3.0,
    fps: float = 5.0,
    preset: str = "virtual_tour",
    tour: str = "virtual",
    start: float = 0.4,
) -> dict:
    """Run the four sessions; returns the numbers and the maps (see the module docstring)."""
    first, second, whole, truth = tours(tour, laps, fps, start)
    out: dict = {"frames": (len(first), len(second), len(whole))}
    with warnings.catch_warnings(), tempfile.TemporaryDirectory() as tmp:
        warnings.simplefilter("ignore", UserWarning)  # the preset's vt_shift_match / vt_step_match note
        s1 = RatSLAM(preset)
        drive(s1, first, "session 1")
        path = Path(tmp) / "session1.safetensors"
        s1.save(path)
        out["session1"] = s1
        for name, shift in (("multisession", True), ("ablation", False)):
            ms = Multisession(RatSLAM(preset), [path], shift_associations=shift)
            stages = Stages(ms)
            drive(ms, second, f"session 2 ({name})", watch=stages)
            out[name], out[f"{name}_stages"] = ms, stages
        single = RatSLAM(preset)
        drive(single, whole, "single session")
        out["single"] = single
    ref, ref_path = nodes(single), link_path(single)
    out["extent"] = float(max(np.ptp(truth[:, 0]), np.ptp(truth[:, 1])))
    for name in ("multisession", "ablation"):
        pts = nodes(out[name].slam)
        out[f"{name}_rmse"] = icp(pts, ref, rotations=8).rmse
        out[f"{name}_path_rmse"] = icp(pts, ref_path, rotations=8).rmse
        out[f"{name}_truth_rmse"] = icp(pts, truth, rotations=8).rmse
    out["single_truth_rmse"] = icp(ref, truth, rotations=8).rmse
    return out


def run_sessions(fps: float = 5.0, seconds: float = 300.0, n: int = 5, preset: str = "rat_room") -> dict:
    """The many-sessions study (module docstring): ``n`` sessions of the rat trajectory merged in turn."""
    whole = Tour.rat("sargolini", fps=fps).cut(0.0, seconds)
    parts = whole.sessions(list(np.linspace(0.0, whole.times[-1], n + 1)[1:-1]))
    out: dict = {"frames": [len(p) for p in parts], "sessions": [], "events": []}
    with warnings.catch_warnings(), tempfile.TemporaryDirectory() as tmp:
        warnings.simplefilter("ignore", UserWarning)
        prev = None
        for k, part in enumerate(parts):
            slam = RatSLAM(preset)
            session = slam if prev is None else Multisession(slam, [prev])
            drive(session, part, f"session {k + 1}")
            if prev is not None:
                out["events"].append([(e.frame, e.template, e.experience) for e in session.events])
            prev = Path(tmp) / f"session{k + 1}.safetensors"
            slam.save(prev)
            out["sessions"].append((int(slam.num_exps), int(slam.num_templates)))
        single = RatSLAM(preset)
        drive(single, whole, "single session")
    out["single"], out["multisession"] = single, slam
    ref, truth = nodes(single), whole.poses[:, :2]
    out["extent"] = float(max(np.ptp(truth[:, 0]), np.ptp(truth[:, 1])))
    pts = nodes(slam)
    out["multisession_rmse"] = icp(pts, ref, rotations=8).rmse
    out["multisession_path_rmse"] = icp(pts, link_path(single), rotations=8).rmse
    out["multisession_truth_rmse"] = icp(pts, truth, rotations=8).rmse
    out["single_truth_rmse"] = icp(ref, truth, rotations=8).rmse
    return out


def plot_sessions(out: dict, path: Path) -> None:
    """The many-sessions figure: the single-session map and the final multisession map ICP-aligned on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = nodes(out["single"])
    pts = nodes(out["multisession"])
    pts = icp(pts, ref, rotations=8).apply(pts)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.4))
    for ax, (xy, label) in zip(
        axes, ((ref, "single session"), (pts, "multisession, ICP-aligned")), strict=True
    ):
        ax.plot(ref[:, 0], ref[:, 1], ".", color="0.75", ms=3, label="single-session map")
        ax.plot(xy[:, 0], xy[:, 1], ".", ms=2, label=f"{label} ({len(xy)} experiences)")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(label)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Rat trajectory: {len(out['sessions'])} sessions merged in turn vs one session")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_stages(out: dict, path: Path, tour: str = "virtual") -> None:
    """Thesis Figs. 18-19: the maps (top) and the x-y pose-cell activity (bottom) of the loaded map, of the
    partial map on the frame before the merge, of the merged map on the merge frame, and at the end."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_ratslam.plotting import draw_experience_map

    st = out["multisession_stages"]
    if st.after is None:
        log.warning("no merge happened: no stage figure")
        return
    loaded = snapshot(out["session1"])
    final = snapshot(out["multisession"].slam)
    cols = (
        (loaded, "loaded map (session 1)"),
        (st.before, f"partial map, frame {st.frame - 1} (before the merge)"),
        (st.after, f"merged map, frame {st.frame} (right after)"),
        (final, "merged map at the end"),
    )
    fig, axes = plt.subplots(2, 4, figsize=(16, 7.6))
    for k, (snap, title) in enumerate(cols):
        ax = axes[0, k]
        draw_experience_map(ax, snap["nodes"], snap["edges"], node_kw={"s": 6, "label": None})
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{title}\n{len(snap['nodes'])} experiences, {snap['templates']} templates", fontsize=9)
        im = axes[1, k].imshow(snap["activity"], origin="lower", cmap="viridis")
        axes[1, k].set_xlabel("pose cell x")
        axes[1, k].set_ylabel("pose cell y")
        axes[1, k].set_title("pose-cell activity (max over theta)", fontsize=9)
        fig.colorbar(im, ax=axes[1, k], fraction=0.046, pad=0.04, label="activity")
    fig.suptitle(f"{TITLES[tour]}: the merge, stage by stage")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


TITLES = {
    "virtual": "Virtual Tour: session 1 = 3/4 lap, session 2 = 3 laps from elsewhere, merged",
    "lab": "Lab Tour: session 1 = 2 small loops, session 2 = 2 large loops from elsewhere, merged",
}


def plot(out: dict, path: Path, tour: str = "virtual") -> None:
    """The single-session map, the multisession map and the ablation's, ICP-aligned on the first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = nodes(out["single"])
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4))
    for ax, name in zip(axes, ("single", "multisession", "ablation"), strict=True):
        slam = out[name] if name == "single" else out[name].slam
        pts = nodes(slam)
        if name != "single":
            pts = icp(pts, ref, rotations=8).apply(pts)
        ax.plot(ref[:, 0], ref[:, 1], ".", color="0.75", ms=5, label="single-session map")
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=4, label=f"{name} map ({len(pts)} experiences)")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(name if name == "single" else f"{name}, ICP-aligned")
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(TITLES[tour])
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def study_results(kind: str, out: dict) -> dict:
    """The numbers of a study (``kind``: ``virtual``, ``lab`` or ``rat``) as a JSON-ready dict, with the
    acceptance bounds checked: ``within_1_percent`` (ICP onto the single-session links <= 1 % of the
    extent), ``count_within_2_percent`` and, for two-session studies, ``ablation_10_percent_more``."""
    single = int(out["single"].num_exps)
    res: dict = {"study": kind, "extent_m": out["extent"], "single": {"experiences": single}}
    res["single"]["templates"] = int(out["single"].num_templates)
    res["single"]["icp_truth_m"] = out["single_truth_rmse"]
    maps = ("multisession",) if kind == "rat" else ("multisession", "ablation")
    for name in maps:
        slam = out[name] if kind == "rat" else out[name].slam
        res[name] = {
            "experiences": int(slam.num_exps),
            "templates": int(slam.num_templates),
            "icp_nodes_m": out[f"{name}_rmse"],
            "icp_links_m": out[f"{name}_path_rmse"],
            "icp_truth_m": out[f"{name}_truth_rmse"],
        }
    if kind == "rat":
        res["sessions"] = [{"experiences": e, "templates": t} for e, t in out["sessions"]]
        res["merges"] = [[list(m) for m in ev] for ev in out["events"]]
    else:
        s1 = out["session1"]
        res["session1"] = {"experiences": int(s1.num_exps), "templates": int(s1.num_templates)}
        res["merges"] = {
            name: [[e.frame, e.template, e.experience, e.partial_experiences] for e in out[name].events]
            for name in maps
        }
    multi = res["multisession"]["experiences"]
    res["within_1_percent"] = bool(res["multisession"]["icp_links_m"] <= 0.01 * out["extent"])
    res["count_within_2_percent"] = bool(abs(multi - single) <= 0.02 * single)
    if kind != "rat":
        res["ablation_10_percent_more"] = bool(res["ablation"]["experiences"] >= 1.10 * multi)
    return res


def study_table(res: dict) -> str:
    """The markdown table of :func:`study_results` (the README's)."""
    lines = [
        "| map | experiences | templates | ICP RMSE onto the single-session nodes (m) | onto its links (m) "
        "| onto the true path (m) |",
        "|---|---|---|---|---|---|",
    ]
    if res["study"] == "rat":
        for k, s in enumerate(res["sessions"][:-1]):
            lines.append(f"| after session {k + 1} | {s['experiences']} | {s['templates']} | | | |")
    else:
        s1 = res["session1"]
        lines.append(f"| session 1 | {s1['experiences']} | {s1['templates']} | | | |")
    sg = res["single"]
    lines.append(
        f"| single session | {sg['experiences']} | {sg['templates']} | 0 | 0 | {sg['icp_truth_m']:.4f} |"
    )
    for name in ("multisession", "ablation"):
        if name in res:
            r = res[name]
            label = "without operation (iii)" if name == "ablation" else name
            lines.append(
                f"| {label} | {r['experiences']} | {r['templates']} | {r['icp_nodes_m']:.4f} | "
                f"{r['icp_links_m']:.4f} | {r['icp_truth_m']:.4f} |"
            )
    return "\n".join(lines) + "\n"


def run(kind: str, out_dir: str | Path, **kwargs) -> dict:
    """Run the study ``kind`` (``virtual``, ``lab`` or ``rat``; ``kwargs`` go to :func:`run_study` or
    :func:`run_sessions`) and write ``results.json``, ``results.md`` and its figures (``maps.png``, and
    ``stages.png`` for two-session studies) into ``out_dir``. Returns :func:`study_results`."""
    if kind not in ("virtual", "lab", "rat"):
        raise ValueError(f"study tour must be 'virtual', 'lab' or 'rat', got {kind!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    out = run_sessions(**kwargs) if kind == "rat" else run_study(tour=kind, **kwargs)
    res = study_results(kind, out)
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    if kind == "rat":
        plot_sessions(out, out_dir / "maps.png")
    else:
        plot(out, out_dir / "maps.png", kind)
        plot_stages(out, out_dir / "stages.png", kind)
    (out_dir / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    (out_dir / "results.md").write_text(study_table(res))
    return res
