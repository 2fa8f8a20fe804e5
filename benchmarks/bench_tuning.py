"""Benchmark: tuning trials per minute, one RatSLAM per trial against populations (one batched RatSLAM per
batch of trials, :meth:`~torchrl_ratslam.ratslam.RatSLAM.from_configs`).

Parameter sets are drawn at random (seeded) from the search space of ``conf/tune.yaml`` (log-uniform where
it says ``log``) around its default ``virtual_tour`` preset, and scored on the default training tour (two
laps of ``lab_small_ccw`` at 5 fps, 347 frames, visual odometry) with
:func:`~torchrl_ratslam.experiments.tuning.evaluate`, exactly as a sweep's trials are. Two spaces:

* ``per-stream``: only the keys of ``PER_STREAM_KEYS`` vary, so a batch is one RatSLAM;
* ``full``: the whole default space; ``vt_shift_match`` and ``template_x_size`` split a batch into groups.

The tour is rendered (and the kernels compiled) before timing. Usage::

    python benchmarks/bench_tuning.py                      # 16 trials per way, batches of 8
    python benchmarks/bench_tuning.py --trials 32 --batch 16
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
import warnings

import numpy as np
import torch

from torchrl_ratslam.experiments.tuning import TuneSettings, evaluate, tour_data
from torchrl_ratslam.ratslam import PER_STREAM_KEYS, RatSLAMConfig

#: conf/tune.yaml's search space: (low, high, log) or a tuple of choices
SPACE = {
    "vt_match_threshold": (0.01, 0.2, True),
    "pc_vt_inject_energy": (0.01, 1.0, True),
    "exp_delta_pc_threshold": (0.5, 8.0, False),
    "pc_cell_x_size": (0.1, 2.0, True),
    "vtrans_scaling": (1.0, 300.0, True),
    "vtrans_max": (0.05, 2.0, True),
    "vt_shift_match": (2, 10),
    "template_x_size": (64, 128),
}


def draw(rng: np.random.Generator, space: str) -> dict:
    """One random parameter set of ``space`` (``per-stream`` or ``full``)."""
    out = {}
    for key, spec in SPACE.items():
        if space == "per-stream" and key not in PER_STREAM_KEYS:
            continue
        if len(spec) == 3:
            lo, hi, log = spec
            u = rng.uniform(math.log(lo), math.log(hi)) if log else rng.uniform(lo, hi)
            out[key] = float(math.exp(u) if log else u)
        elif key == "vt_shift_match":
            out[key] = int(rng.integers(spec[0], spec[1] + 1))
        else:
            out[key] = int(rng.choice(spec))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=16, help="trials per way and space")
    ap.add_argument("--batch", type=int, default=8, help="trials per population")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.trials < 1 or args.batch < 1:
        raise ValueError(f"--trials and --batch must be >= 1, got {args.trials}, {args.batch}")
    warnings.simplefilter("ignore", UserWarning)
    settings = TuneSettings(progress=False)
    base = RatSLAMConfig.from_preset("virtual_tour")
    tour_data("lab_small_ccw", settings.laps, settings.fps, settings.height, settings.width)
    evaluate([base, base.replace(vt_match_threshold=0.1)], settings)  # compile the kernels
    print(
        f"# tuning trials per minute ({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads)\n"
    )
    print("| space | way | trials | wall (s) | trials / min | best objective |")
    print("|---|---|---|---|---|---|")
    for space in ("per-stream", "full"):
        rng = np.random.default_rng(args.seed)
        cfgs = [base.replace(**draw(rng, space)) for _ in range(args.trials)]
        n = args.batch
        ways = {
            "one RatSLAM per trial": [[c] for c in cfgs],
            f"populations of {n}": [cfgs[i : i + n] for i in range(0, len(cfgs), n)],
        }
        scores = {}
        for way, batches in ways.items():
            t0 = time.perf_counter()
            res = [r for b in batches for r in evaluate(b, settings)]
            wall = time.perf_counter() - t0
            scores[way] = [r.objective for r in res]
            print(
                f"| {space} | {way} | {len(cfgs)} | {wall:.1f} | {60 * len(cfgs) / wall:.1f} | "
                f"{min(scores[way]):.4f} |"
            )
        a, b = scores.values()
        if a != b:
            print(f"\nWARNING: the two ways scored the {space} trials differently")


if __name__ == "__main__":
    main()
