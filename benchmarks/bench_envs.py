"""Benchmark: panoramic rendering (frames/s) and maze-env steps/s. Prints a table.

Usage: python benchmarks/bench_envs.py [--seconds 1.5] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from torchrl_ratslam.envs import TOLMAN_LAYOUT, BatchedMazeEnv, GridLayout, MazeEnv, PanoramaRenderer, World


def _rate(fn, seconds: float) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=1.5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    lay = GridLayout.parse(TOLMAN_LAYOUT)
    world = World.from_layout(lay)
    rend = PanoramaRenderer(world, check_poses=False)
    centers = world.cell_center(lay.free_cells[:, 0], lay.free_cells[:, 1])
    rng = np.random.default_rng(0)
    rows = []
    for b in (1, 32):
        idx = rng.integers(0, len(centers), b)
        poses = np.concatenate(
            [centers[idx] + rng.uniform(-0.3, 0.3, (b, 2)), rng.uniform(0, 6.3, (b, 1))], 1
        )
        r = _rate(lambda poses=poses: rend.render(poses), args.seconds)
        rows.append((f"render 64x256, B={b}", "frames/s", r * b))
    env = MazeEnv(layout="tolman", frames_per_step=1)
    env.reset(seed=0)
    acts = iter(np.tile(env.exploration_actions(), 1000))
    rows.append(("MazeEnv (gym) F=1, B=1", "steps/s", _rate(lambda: env.step(int(next(acts))), args.seconds)))
    for b, f in ((1, 1), (1, 8), (30, 8)):
        benv = BatchedMazeEnv(batch_size=b, layout="tolman", frames_per_step=f)
        td = benv.reset()
        gen = torch.Generator().manual_seed(0)

        def step(benv=benv, td=td, b=b, gen=gen):
            td["action"] = torch.randint(0, 4, (b,), generator=gen)
            benv.step(td)

        r = _rate(step, args.seconds)
        rows.append((f"BatchedMazeEnv F={f}, B={b}", "steps/s", r * b))
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch threads {torch.get_num_threads()}, numpy {np.__version__}"
    )
    print(f"{'case':<32}{'unit':<12}{'rate':>12}")
    for name, unit, v in rows:
        print(f"{name:<32}{unit:<12}{v:>12.0f}")


if __name__ == "__main__":
    main()
