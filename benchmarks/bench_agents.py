"""Dyna-DSR agent steps per second: action selection (agent + epsilon-greedy policy on a TensorDict),
one memory write and one replay of 32 from the (state, action) table, on a 50-state grid maze (5 x 10).

Usage: python benchmarks/bench_agents.py [--threads 1] [--steps 300] [--repeat 3] [--device cpu]
[--backends numba,torch]
(``--repeat``: the best of that many timed runs is printed, which damps noise on a shared machine;
``--backends``: ``numba`` = the numba CPU replay kernel (the default on CPU), ``torch`` = the torch path.)
For scale (brief): CoBeL-RL 3.0.1's DynaDSR does about 156 steps/s on a 49-state open field (one thread,
float64). Targets: >= 1,000 steps/s at B = 1 and >= 10,000 aggregate at B = 30.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch
from tensordict import TensorDict

from torchrl_ratslam.agents import BatchedRNG, DynaDSR, EpsilonGreedy, TransitionTable
from torchrl_ratslam.backends import numba_available


def grid_next(h: int = 5, w: int = 10) -> torch.Tensor:
    """next[s, a] of an h x w grid (0 right, 1 up, 2 left, 3 down; walls are self-loops)."""
    s = torch.arange(h * w)
    r, c = s // w, s % w
    right = torch.where(c < w - 1, s + 1, s)
    up = torch.where(r > 0, s - w, s)
    left = torch.where(c > 0, s - 1, s)
    down = torch.where(r < h - 1, s + w, s)
    return torch.stack([right, up, left, down], 1)


def bench(b: int, dtype, steps: int, device, repeat: int = 1, backend: str = "numba") -> float:
    nxt = grid_next().to(device)
    n = nxt.shape[0]
    agent = DynaDSR(
        n, seed=0, batch_size=(b,), dtype=dtype, device=device, policy=EpsilonGreedy(0.3), backend=backend
    )
    table = TransitionTable(n, batch_size=(b,), device=device)
    table.num_states.fill_(n)
    rng = BatchedRNG(list(range(b)), stream=5, device=device)
    node = torch.zeros(b, dtype=torch.int64, device=device)
    goal = n - 1

    def step():
        nonlocal node
        td = TensorDict({"node": node}, [b], device=device)
        action = agent(td)["action"]
        s2 = nxt[node, action]
        r = (s2 == goal).float()
        table.write(node, action, r, s2, s2 == goal)
        g = table.gather(table.pair_indices(rng.uniform(32)))
        agent.learn(g["node"], g["action"], g["reward"], g["next_node"], g["terminal"])
        node = torch.where(s2 == goal, torch.zeros_like(s2), s2)

    for _ in range(20):
        step()
    best = 0.0
    for _ in range(max(1, repeat)):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batches", default="1,30")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--backends", default="numba,torch")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    print(f"device={device} ({name}), torch threads={torch.get_num_threads()}, torch {torch.__version__}")
    head = f"{'backend':>8} {'B':>4} {'dtype':>8}"
    print(f"{head} {'steps/s (per agent)':>20} {'agent-steps/s (aggregate)':>26}")
    for backend in args.backends.split(","):
        if backend not in ("numba", "torch"):
            raise ValueError(f"--backends: expected 'numba' and/or 'torch', got {backend!r}")
        if backend == "numba" and not numba_available():
            print("numba: not available, skipped")
            continue
        for dtype in (torch.float32, torch.float64):
            for b in [int(x) for x in args.batches.split(",")]:
                sps = bench(b, dtype, args.steps, device, args.repeat, backend=backend)
                name = str(dtype).split(".")[-1]
                print(f"{backend:>8} {b:>4} {name:>8} {sps:>20.0f} {sps * b:>26.0f}")


if __name__ == "__main__":
    main()
