"""Env + RatSLAMTransform steps per second on the Tolman maze (F frames per move).

Prints a table. Usage::

    python benchmarks/bench_transform.py                 # B = 1 and B = 30, F = 8, 1 thread
    python benchmarks/bench_transform.py --batch 1 8 30 --frames 8 --steps 300

Each row: pre-map the maze (the thesis's fixed exploration order), then time random moves. Also reports
the bare env (no transform) so the transform's own cost is visible.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch
from torchrl.envs import TransformedEnv

from torchrl_ratslam.envs import BatchedMazeEnv
from torchrl_ratslam.transforms import RatSLAMTransform, premap


def _time_steps(env, steps: int, seed: int = 0) -> float:
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    for _ in range(5):  # warm-up
        td = env.step(td.set("action", torch.randint(0, 4, env.batch_size, generator=g)))["next"]
    t = time.perf_counter()
    for _ in range(steps):
        td = env.step(td.set("action", torch.randint(0, 4, env.batch_size, generator=g)))["next"]
        if bool(td["done"].any()):
            td = env.reset()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 30])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for B in args.batch:
        base = BatchedMazeEnv(batch_size=B, layout="tolman", frames_per_step=args.frames, seed=0)
        dt = _time_steps(base, args.steps)
        rows.append(("env only", B, args.steps * B / dt))
        env = TransformedEnv(
            BatchedMazeEnv(batch_size=B, layout="tolman", frames_per_step=args.frames, seed=0),
            RatSLAMTransform("maze"),
        )
        premap(env, progress=False)
        dt = _time_steps(env, args.steps)
        rows.append(("env + RatSLAMTransform", B, args.steps * B / dt))
    print(
        f"# Tolman maze, F = {args.frames}, {platform.machine()}, torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}"
    )
    print(f"| {'what':<24} | {'B':>3} | {'steps/s (aggregate)':>20} |")
    print(f"|{'-' * 26}|{'-' * 5}|{'-' * 22}|")
    for what, B, sps in rows:
        print(f"| {what:<24} | {B:>3} | {sps:>20.0f} |")


if __name__ == "__main__":
    main()
