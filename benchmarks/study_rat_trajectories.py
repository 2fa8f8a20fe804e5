"""Study: RatSLAM on the real rat trajectories (``Tour.rat``), against dead reckoning.

For each dataset (Sargolini et al. 2006, the 1 m box, all 600 s; Tanni et al. 2022, the 3.5 x 2.5 m room,
its first 600 s) and each odometry case, (a) clean (exact: it integrates back to the true poses) and
(b) noisy (:data:`NOISE`, seed 0), this runs RatSLAM with the ``rat_room`` preset and with the
``virtual_tour`` preset (the thesis's Virtual Tour settings, the old state) on the same 64x256 panoramas and
odometry, and integrates the same odometry as dead reckoning. Metrics (:mod:`torchrl_ratslam.metrics`):

* **ATE (frames)**: RMSE (m) between each frame's true position and the map position of RatSLAM's current
  experience at that frame (positions of the final, relaxed map), after the best rigid alignment
  (Kabsch, no scale). For dead reckoning: its integrated position per frame.
* **ATE (nodes)**: the same for the map nodes: each experience's final position against the true position
  of the frame that created it.
* **extent**: ``sqrt(6) x`` radius of gyration of the map nodes (of the true path for the truth column):
  a square room covered evenly has its side as extent, whatever the map's rotation.

Figures ``docs/figures/rat_<dataset>.png``: per case, each map (experiences and links, aligned onto the
truth) over the true path, and the dead-reckoning path.

Usage::

    python benchmarks/study_rat_trajectories.py                       # both datasets, ~6 min on 1 CPU core
    python benchmarks/study_rat_trajectories.py --datasets sargolini --duration 120 --out /tmp/figs

:func:`run_study` returns the rows (also used by the slow test in ``tests/test_rat_tours.py``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from torchrl_ratslam.envs.tours import OdometryNoise, Tour
from torchrl_ratslam.metrics import absolute_trajectory_error, path_extent, rigid_align
from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"

#: Noisy case: 10 % per-frame speed noise and a 2 % scale error; heading random walk 0.02 rad/sqrt(s)
#: (sd 28 degrees after 10 min) plus a 0.002 rad/s (0.11 deg/s) bias. Dead reckoning then drifts by about a
#: fifth of the 1 m room in 10 min, the order of a rodent's path-integration error without cues.
NOISE = OdometryNoise(trans_sd=0.1, trans_scale=0.02, rot_sd=0.02, rot_bias=0.002, seed=0)
#: dataset -> seconds studied (None: all of it)
DATASETS = {"sargolini": None, "tanni": 600.0}
PRESET_NAMES = ("rat_room", "virtual_tour")
CASES = ("clean", "noisy")


def make_tours(dataset: str, duration: float | None = None, fps: float = 10.0) -> dict[str, Tour]:
    """``{"clean": tour, "noisy": tour}`` of one dataset (same poses and images; only the odometry differs).

    Example::

        >>> tours = make_tours("sargolini", duration=2.0)
        >>> bool(np.array_equal(tours["clean"].poses, tours["noisy"].poses))
        True
    """
    return {
        "clean": Tour.rat(dataset, fps=fps, duration=duration),
        "noisy": Tour.rat(dataset, fps=fps, duration=duration, odometry_noise=NOISE),
    }


def run_ratslam(
    config: RatSLAMConfig, tours: list[Tour], progress: bool = True, desc: str = ""
) -> list[dict]:
    """Run one RatSLAM over the tours as a batch (same frames, their own odometry): per tour the current
    experience of every frame ``exp_id (T,)``, the final map ``exp_pose (N, 3)`` and ``links (L, 2)``,
    and ``num_templates``.

    Example::

        >>> out = run_ratslam(RatSLAMConfig.from_preset("rat_room"), [Tour.rat(duration=1.0)], progress=False)
        >>> out[0]["exp_id"].shape, int(out[0]["exp_id"][0])
        ((10,), 0)
    """
    n = len(tours[0])
    if any(len(t) != n for t in tours):
        raise ValueError("tours: all tours must have the same number of frames")
    slam = RatSLAM(config, batch_size=(len(tours),))
    exp_id = np.full((n, len(tours)), -1, dtype=np.int64)
    odo = {
        k: torch.as_tensor(np.stack([t.odometry[k] for t in tours], axis=1)) for k in ("vtrans", "vrot", "dt")
    }
    bar = tqdm(total=n, desc=desc, disable=not progress, leave=False)
    for s in range(0, n, 256):
        img = torch.as_tensor(tours[0].renderer.render(tours[0].poses[s : s + 256]))
        for i in range(img.shape[0]):
            k = s + i
            frame = img[i].unsqueeze(0).expand(len(tours), *img.shape[1:])
            out = slam.step_flat(frame, odo["vtrans"][k], odo["vrot"][k], odo["dt"][k])
            exp_id[k] = out["exp_id"].numpy()
        bar.update(img.shape[0])
    bar.close()
    em = slam.experience_map
    result = []
    for b in range(len(tours)):
        ne, nl = int(em.num_exps[b]), int(em.num_links[b])
        result.append(
            {
                "exp_id": exp_id[:, b],
                "exp_pose": em.exp_pose[b, :ne].double().numpy(),
                "links": torch.stack([em.link_src[b, :nl], em.link_dst[b, :nl]], 1).numpy(),
                "num_templates": int(slam.local_view.num_templates[b]),
            }
        )
    return result


def evaluate(tour: Tour, run: dict) -> dict:
    """ATE (frames, nodes), number of experiences and map extent of one run (see the module docstring).

    Example::

        >>> t = Tour.rat(duration=1.0)
        >>> ev = evaluate(t, run_ratslam(RatSLAMConfig.from_preset("rat_room"), [t], progress=False)[0])
        >>> sorted(ev)
        ['ate_frames', 'ate_nodes', 'extent', 'num_exps', 'num_templates']
    """
    ids, poses, truth = run["exp_id"], run["exp_pose"], tour.poses
    seen = ids >= 0
    first = np.array([int(np.argmax(ids == i)) for i in range(poses.shape[0])], dtype=np.int64)
    return {
        "ate_frames": absolute_trajectory_error(poses[ids[seen]], truth[seen]),
        "ate_nodes": absolute_trajectory_error(poses, truth[first]),
        "num_exps": int(poses.shape[0]),
        "num_templates": int(run["num_templates"]),
        "extent": path_extent(poses),
    }


def run_study(
    datasets: dict[str, float | None] = DATASETS,
    presets: tuple[str, ...] = PRESET_NAMES,
    progress: bool = True,
) -> tuple[list[dict], dict]:
    """Rows ``{dataset, case, preset -> metrics, dead reckoning, truth extent}`` and the raw runs (for the
    figures): ``(rows, runs)`` with ``runs[(dataset, case, preset)] = run`` and ``runs[(dataset, case)] =
    (tour, dead reckoning (T, 3))``.

    Example::

        >>> rows, _ = run_study({"sargolini": 2.0}, presets=("rat_room",), progress=False)
        >>> [r["case"] for r in rows]
        ['clean', 'noisy']
    """
    rows, runs = [], {}
    for dataset, duration in datasets.items():
        tours = make_tours(dataset, duration)
        for preset in presets:
            t0 = time.perf_counter()
            out = run_ratslam(
                RatSLAMConfig.from_preset(preset), [tours[c] for c in CASES], progress, f"{dataset} {preset}"
            )
            secs = time.perf_counter() - t0
            for case, run in zip(CASES, out):
                runs[(dataset, case, preset)] = run
                runs[(dataset, case, preset, "seconds")] = secs
        for case in CASES:
            tour = tours[case]
            dr = tour.dead_reckoning()
            runs[(dataset, case)] = (tour, dr)
            row = {
                "dataset": dataset,
                "case": case,
                "frames": len(tour),
                "seconds_of_tour": float(tour.times[-1]),
                "ate_dead_reckoning": absolute_trajectory_error(dr, tour.poses),
                "extent_truth": path_extent(tour.poses),
                "extent_dead_reckoning": path_extent(dr),
            }
            for preset in presets:
                row[preset] = evaluate(tour, runs[(dataset, case, preset)])
                row[preset]["run_seconds_batch_of_2"] = runs[(dataset, case, preset, "seconds")]
            rows.append(row)
    return rows, runs


def table(rows: list[dict], presets: tuple[str, ...] = PRESET_NAMES) -> str:
    """Markdown table of the rows: ATE (frames / nodes) per preset, dead reckoning, experiences, extent."""
    head = ["dataset", "case"]
    for p in presets:
        head += [f"ATE {p} frames / nodes (m)"]
    head += ["ATE dead reckoning (m)"]
    head += [f"experiences {p}" for p in presets]
    head += [f"extent {p} (m)" for p in presets] + ["extent truth (m)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["dataset"], r["case"]]
        cells += [f"{r[p]['ate_frames']:.3f} / {r[p]['ate_nodes']:.3f}" for p in presets]
        cells += [f"{r['ate_dead_reckoning']:.3f}"]
        cells += [str(r[p]["num_exps"]) for p in presets]
        cells += [f"{r[p]['extent']:.2f}" for p in presets] + [f"{r['extent_truth']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows: list[dict], runs: dict, out: Path, presets: tuple[str, ...] = PRESET_NAMES) -> list[Path]:
    """One figure per dataset, ``out/rat_<dataset>.png``: rows = cases, columns = the presets' maps
    (aligned onto the truth) and dead reckoning, each over the true path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_ratslam.plotting import draw_experience_map

    paths = []
    for dataset in dict.fromkeys(r["dataset"] for r in rows):
        ncol = len(presets) + 1
        fig, axes = plt.subplots(len(CASES), ncol, figsize=(3.6 * ncol, 3.6 * len(CASES)), squeeze=False)
        for i, case in enumerate(CASES):
            tour, dr = runs[(dataset, case)]
            row = next(r for r in rows if r["dataset"] == dataset and r["case"] == case)
            w, h = tour.world.bounds[2:]
            for j in range(ncol):
                ax = axes[i, j]
                ax.plot(*tour.poses[:, :2].T, color="0.8", lw=0.6, zorder=0, label="true path")
                if j < len(presets):
                    run = runs[(dataset, case, presets[j])]
                    ids = run["exp_id"]
                    seen = ids >= 0
                    rot, t = rigid_align(run["exp_pose"][ids[seen]], tour.poses[seen])
                    xy = run["exp_pose"][:, :2] @ rot.T + t
                    draw_experience_map(ax, xy, run["links"], node_kw={"s": 3}, link_kw={"linewidths": 0.4})
                    ev = row[presets[j]]
                    ax.set_title(
                        f"{presets[j]}, {case}: ATE {ev['ate_frames']:.3f} m\n"
                        f"{ev['num_exps']} experiences, extent {ev['extent']:.2f} m",
                        fontsize=8,
                    )
                else:
                    rot, t = rigid_align(dr, tour.poses)
                    ax.plot(*(dr[:, :2] @ rot.T + t).T, color="tab:orange", lw=0.6, label="dead reckoning")
                    ax.set_title(f"dead reckoning, {case}: ATE {row['ate_dead_reckoning']:.3f} m", fontsize=8)
                ax.set_aspect("equal")
                ax.set_xlim(-0.1 * w, 1.1 * w)
                ax.set_ylim(-0.1 * h, 1.1 * h)
                ax.tick_params(labelsize=6)
        fig.suptitle(f"{dataset}: maps (aligned onto the truth, grey) and dead reckoning", fontsize=9)
        fig.tight_layout()
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"rat_{dataset}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=sorted(DATASETS))
    ap.add_argument(
        "--duration", type=float, default=None, help="seconds of each dataset (default: DATASETS)"
    )
    ap.add_argument("--out", type=Path, default=FIGURES, help="folder of the figures")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    datasets = {d: (args.duration if args.duration is not None else DATASETS[d]) for d in args.datasets}
    t0 = time.perf_counter()
    rows, runs = run_study(datasets)
    print(table(rows))
    print(f"\nnoise: {NOISE}")
    print(
        f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{args.threads} thread(s); {time.perf_counter() - t0:.0f} s"
    )
    for p in plot(rows, runs, args.out):
        print("wrote", p)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
