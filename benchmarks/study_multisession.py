"""Study: the thesis's multisession experiments (Virtual Tour, Lab Tour, many sessions; thesis 4.3) with
``Multisession``, writing the figures of the README into ``docs/figures``.

The studies live in :mod:`torchrl_ratslam.experiments.multisession_studies` (see its docstring for the
sessions of each) and run as hydra runs too (``python -m torchrl_ratslam.multisession study=lab_tour``).
This script prints a study's table and merge events and writes ``multisession_<tour>_tour.png`` and
``multisession_<tour>_stages.png`` (two-session studies) or ``multisession_rat_sessions.png``.

Usage::

    python benchmarks/study_multisession.py                  # Virtual Tour, about 6 s
    python benchmarks/study_multisession.py --tour lab       # Lab Tour, about 20 s
    python benchmarks/study_multisession.py --tour rat       # five rat sessions, about 25 s
    python benchmarks/study_multisession.py --laps 1.5 --out /tmp/figs
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
from pathlib import Path

import torch

from torchrl_ratslam.experiments.multisession_studies import run, study_table

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
#: the default laps of session 2 (Virtual Tour) or of each session (Lab Tour)
DEFAULT_LAPS = {"virtual": 3.0, "lab": 2.0}
NAMES = {"virtual": "Virtual Tour", "lab": "Lab Tour", "rat": "Many sessions (Sargolini rat)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tour", choices=sorted(NAMES), default="virtual", help="which study")
    ap.add_argument(
        "--laps", type=float, default=None, help="laps of session 2 (virtual: 3) or of each session (lab: 2)"
    )
    ap.add_argument("--start", type=float, default=0.4, help="lab: session 2's start (fraction of a lap)")
    ap.add_argument("--fps", type=float, default=5.0, help="frames per second of the tours")
    ap.add_argument("--out", type=Path, default=FIGURES)
    args = ap.parse_args()
    laps = DEFAULT_LAPS.get(args.tour, 1.0) if args.laps is None else args.laps
    if not (laps > 0 and args.fps > 0):
        raise ValueError(f"--laps and --fps: expected positive numbers, got {laps}, {args.fps}")
    kwargs = {"fps": args.fps}
    if args.tour != "rat":
        kwargs["laps"] = laps
    if args.tour == "lab":
        kwargs["start"] = args.start
    with tempfile.TemporaryDirectory() as tmp:
        res = run(args.tour, tmp, **kwargs)
        args.out.mkdir(parents=True, exist_ok=True)
        names = {
            "maps.png": f"multisession_{args.tour}_tour.png",
            "stages.png": f"multisession_{args.tour}_stages.png",
        }
        if args.tour == "rat":
            names = {"maps.png": "multisession_rat_sessions.png"}
        written = []
        for src, dst in names.items():
            shutil.copyfile(Path(tmp) / src, args.out / dst)
            written.append(str(args.out / dst))
    print(
        f"# {NAMES[args.tour]} multisession ({platform.machine()}, torch {torch.__version__}, "
        f"{res['wall_s']:.0f} s)\n"
    )
    print(f"merges (frame, loaded template, loaded experience[, partial experiences]): {res['merges']}\n")
    print(study_table(res))
    print(f"extent {res['extent_m']:.2f} m (1 % = {res['extent_m'] / 100:.4f} m)")
    checks = {
        k: res[k]
        for k in ("within_1_percent", "count_within_2_percent", "ablation_10_percent_more")
        if k in res
    }
    print(f"acceptance: {checks}")
    print(f"figures: {', '.join(written)}")


if __name__ == "__main__":
    main()
