"""Study: the thesis's Virtual Tour multisession experiment (thesis 4.3, Figs. 17-20) with ``Multisession``.

An ellipse tour (``Tour.ellipse``: a = 3 m, b = 2 m, 0.5 m/s, 5 fps) in a textured room, the
``virtual_tour`` preset, clean odometry:

* **session 1** drives three quarters of a lap from ellipse angle 0 and saves its map;
* **session 2** starts at angle 1.75 pi (outside session 1's path), drives three laps with session 1's map
  loaded (:class:`~torchrl_ratslam.ratslam.merge.Multisession`) and merges when it reaches session 1's start;
* the **ablation** repeats session 2 without operation (iii) (``shift_associations=False``);
* the **single session** drives the whole 3.75 laps from angle 0 in one go.

Printed: experiences and templates of each map, the merge events, ICP RMSE
(:func:`~torchrl_ratslam.ratslam.icp`, 8 starts) of the multisession map onto the single-session map and of
each map onto the true path, with the tour's extent (metres) for scale. Figure
``docs/figures/multisession_virtual_tour.png``: the maps (ICP-aligned onto the single-session map).

Usage::

    python benchmarks/study_multisession.py                  # about 10 s
    python benchmarks/study_multisession.py --laps 1.5 --out /tmp/figs
"""

from __future__ import annotations

import argparse
import math
import platform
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

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"


def drive(session, tour: Tour, label: str) -> None:
    """Every frame of ``tour`` through ``session`` (a RatSLAM or a Multisession), with a progress bar."""
    arr = tour.arrays()
    for i in tqdm(range(len(tour)), desc=label, unit="frame", leave=False):
        dt = float(arr["dt"][i])
        session.step(
            torch.from_numpy(arr["image"][i]),
            vtrans=float(arr["vtrans"][i]),
            vrot=float(arr["vrot"][i]),
            dt=dt if dt > 0 else 1.0 / 10.0,
        )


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


def run_study(laps: float = 3.0, fps: float = 5.0, preset: str = "virtual_tour") -> dict:
    """Run the four sessions; returns the numbers and the maps (see the module docstring)."""
    first = Tour.ellipse(laps=0.75, start_angle=0.0, fps=fps)
    second = Tour.ellipse(laps=laps, start_angle=1.75 * math.pi, fps=fps)
    whole = Tour.ellipse(laps=0.75 + laps, start_angle=0.0, fps=fps)
    truth = Tour.ellipse(laps=1.0, fps=fps).poses[:, :2]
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
            drive(ms, second, f"session 2 ({name})")
            out[name] = ms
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


def plot(out: dict, path: Path) -> None:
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
    fig.suptitle("Virtual Tour: session 1 = 3/4 lap, session 2 = 3 laps from elsewhere, merged")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=float, default=3.0, help="laps of session 2")
    ap.add_argument("--fps", type=float, default=5.0, help="frames per second of the tours")
    ap.add_argument("--out", type=Path, default=FIGURES)
    args = ap.parse_args()
    if not (args.laps > 0 and args.fps > 0):
        raise ValueError(f"--laps and --fps: expected positive numbers, got {args.laps}, {args.fps}")
    t0 = time.perf_counter()
    out = run_study(args.laps, args.fps)
    wall = time.perf_counter() - t0
    print(f"# Virtual Tour multisession ({platform.machine()}, torch {torch.__version__}, {wall:.0f} s)\n")
    print(f"frames: session 1 {out['frames'][0]}, session 2 {out['frames'][1]}, single {out['frames'][2]}")
    for name in ("multisession", "ablation"):
        ev = [(e.frame, e.template, e.experience, e.partial_experiences) for e in out[name].events]
        print(f"{name}: merges (frame, loaded template, loaded experience, partial experiences) {ev}")
    print(
        "\n| map | experiences | templates | ICP RMSE onto the single-session nodes (m) | onto its links (m) "
        "| onto the true path (m) |"
    )
    print("|---|---|---|---|---|---|")
    s1 = out["session1"]
    print(f"| session 1 | {int(s1.num_exps)} | {int(s1.num_templates)} | | | |")
    sg = out["single"]
    truth = out["single_truth_rmse"]
    print(f"| single session | {int(sg.num_exps)} | {int(sg.num_templates)} | 0 | 0 | {truth:.4f} |")
    for name in ("multisession", "ablation"):
        sl = out[name].slam
        print(
            f"| {name} | {int(sl.num_exps)} | {int(sl.num_templates)} | {out[f'{name}_rmse']:.4f} | "
            f"{out[f'{name}_path_rmse']:.4f} | {out[f'{name}_truth_rmse']:.4f} |"
        )
    print(f"\ntour extent {out['extent']:.2f} m (1 % = {out['extent'] / 100:.3f} m)")
    plot(out, args.out / "multisession_virtual_tour.png")
    print(f"figure: {args.out / 'multisession_virtual_tour.png'}")


if __name__ == "__main__":
    main()
