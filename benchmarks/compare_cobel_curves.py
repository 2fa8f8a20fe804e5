"""Learning curves of our Dyna-DSR against CoBeL-RL 3.0.1's on CoBeL's 7x7 open field, over seeds.

Not part of the test suite (CoBeL-RL runs ~150 steps/s). CoBeL-RL lives in its own environment::

    python3 -m venv cobel-venv && cobel-venv/bin/pip install "cobel[torch]==3.0.1"
    python benchmarks/compare_cobel_curves.py --cobel-python cobel-venv/bin/python --seeds 30 --trials 60

Both sides: ``make_open_field(7, 7, goal_state=0, reward=1)`` (our ``GraphEnv.open_field(7, 7)``: same
numbering, random non-goal start), epsilon-greedy over all 4 actions (``--epsilon``, no wall mask),
float64 networks 49-64-64-49 and 49-64-64-1 (tanh, Glorot, zero biases), Adam lr 1e-3, gamma 0.9, soft
target update 0.01, one replay of 32 per step, ``--max-steps`` per trial. Our side runs the seeds as one
batched agent, three variants:

* ``cobel``: the options that reproduce CoBeL (``replay_states="all"``, ``adam_eps=1e-8``, identical
  initialisation, ``ignore_terminal=True``);
* ``known``: the same but our default replay sampling (the states known so far);
* ``default``: our defaults (``known`` sampling, ``adam_eps=1e-7``), float64.

Output: total steps over all trials (mean over seeds), per-trial Mann-Whitney U tests of each variant
against CoBeL with Holm's correction (the smallest adjusted p and the number of trials below 0.05), and a
JSON file with every latency (``--out``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HEIGHT, WIDTH, GOAL = 7, 7, 0


def run_cobel(seeds: int, trials: int, max_steps: int, epsilon: float) -> list[list[int]]:
    """Escape latencies (seeds x trials) of CoBeL-RL's DynaDSR (needs the cobel package)."""
    import numpy as np
    import torch
    from cobel.agent import DynaDSR
    from cobel.interface import Gridworld
    from cobel.memory import DynaQMemory
    from cobel.misc.gridworld_tools import make_open_field
    from cobel.network import TorchNetwork
    from cobel.policy import EpsilonGreedy

    torch.set_num_threads(1)

    from record_cobel_replay import mlp as _mlp  # same folder: the networks of the recorded replay

    def mlp(n_in, n_out, gen):
        return _mlp(n_in, 64, n_out, gen)

    out = []
    for seed in range(seeds):
        rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
        world = make_open_field(HEIGHT, WIDTH, GOAL, 1.0)
        env = Gridworld(world, rng=rng)
        n = int(world["states"])
        lat: list[int] = []
        callbacks = {"on_trial_end": [lambda logs, lat=lat: lat.append(int(logs["steps"]) + 1)]}
        agent = DynaDSR(
            env.observation_space, env.action_space, EpsilonGreedy(epsilon, rng=rng),
            TorchNetwork(mlp(n, n, gen)), TorchNetwork(mlp(n, 1, gen)), gamma=0.9,
            memory=DynaQMemory(n, 4, rng=rng), custom_callbacks=callbacks,
        )  # fmt: skip
        agent.train(env, trials, max_steps, batch_size=32)
        out.append(lat)
        print(f"cobel seed {seed}: {sum(lat)} steps", file=sys.stderr, flush=True)
    return out


def run_ours(variant: str, seeds: int, trials: int, max_steps: int, epsilon: float) -> list[list[int]]:
    """Escape latencies (seeds x trials) of our DynaDSR, all seeds in one batched agent."""
    import torch

    from torchrl_ratslam.agents import DynaDSR, EpsilonGreedy, TransitionTable, make_table_buffer
    from torchrl_ratslam.envs import GraphEnv
    from torchrl_ratslam.experiments.training import train

    torch.set_num_threads(1)
    n = HEIGHT * WIDTH
    env = GraphEnv.open_field(HEIGHT, WIDTH, goal=GOAL, batch_size=(seeds,), seed=0)
    opts = {"adam_eps": 1e-7} if variant == "default" else {"adam_eps": 1e-8}
    agent = DynaDSR(n, seed=0, batch_size=(seeds,), dtype=torch.float64, **opts)
    table = TransitionTable(n, batch_size=(seeds,), replay_states="all" if variant == "cobel" else "known")
    res = train(
        env,
        agent,
        EpsilonGreedy(epsilon, seed=0, mask_key="no_mask"),  # no mask: walls are self-loops, as in CoBeL
        trials=trials,
        max_steps=max_steps,
        memory=make_table_buffer(table, 32, seed=0),
        progress=False,
    )
    return res.escape_latency.T.tolist()


def holm(pvalues: list[float]) -> list[float]:
    order = sorted(range(len(pvalues)), key=pvalues.__getitem__)
    adjusted, running = [0.0] * len(pvalues), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(pvalues) - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--side", choices=["both", "cobel"], default="both")
    ap.add_argument("--cobel-python", default=None, help="python of an environment with cobel[torch]==3.0.1")
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--epsilon", type=float, default=0.1)
    ap.add_argument("--out", default="cobel_curves.json")
    args = ap.parse_args()
    sizes = (args.seeds, args.trials, args.max_steps, args.epsilon)
    if args.side == "cobel":
        json.dump(run_cobel(*sizes), sys.stdout)
        return
    from scipy.stats import mannwhitneyu, wilcoxon

    t0 = time.time()
    if args.cobel_python is None:
        cobel = run_cobel(*sizes)
    else:
        sizes_args = ["--seeds", str(args.seeds), "--trials", str(args.trials), "--max-steps",
                      str(args.max_steps), "--epsilon", str(args.epsilon)]  # fmt: skip
        cmd = [args.cobel_python, __file__, "--side", "cobel", *sizes_args]
        cobel = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    results = {"cobel": cobel, "seconds_cobel": time.time() - t0}
    for variant in ("cobel", "known", "default"):
        t0 = time.time()
        results[f"ours_{variant}"] = run_ours(variant, *sizes)
        results[f"seconds_ours_{variant}"] = time.time() - t0
    results["config"] = vars(args)
    Path(args.out).write_text(json.dumps(results))

    def total(curves):
        return sum(map(sum, curves)) / len(curves)

    def stuck(curves):  # seeds that never reached the goal
        return sum(all(x >= args.max_steps for x in c) for c in curves)

    print(f"{args.seeds} seeds x {args.trials} trials, max {args.max_steps} steps, epsilon {args.epsilon}")
    print(
        f"CoBeL-RL 3.0.1: {total(cobel):8.1f} steps per seed over all trials; "
        f"{stuck(cobel)} seeds never at the goal"
    )
    for variant in ("cobel", "known", "default"):
        ours = results[f"ours_{variant}"]
        p = [
            mannwhitneyu([c[t] for c in cobel], [o[t] for o in ours], alternative="two-sided").pvalue
            for t in range(args.trials)
        ]
        adj = holm(p)
        p_total = mannwhitneyu([sum(c) for c in cobel], [sum(o) for o in ours]).pvalue
        print(
            f"ours ({variant:7s}): {total(ours):8.1f} steps per seed; {stuck(ours)} seeds never at the goal; "
            f"Holm-adjusted per-trial p: min {min(adj):.3f}, trials with p < 0.05: "
            f"{sum(a < 0.05 for a in adj)}; totals p {p_total:.2f}"
        )
    every, known = ([sum(c) for c in results[f"ours_{v}"]] for v in ("cobel", "known"))
    print(
        f"replay_states all vs known, paired by seed: {sum(every) / len(every):.1f} vs "
        f"{sum(known) / len(known):.1f} steps per seed, Wilcoxon p {wilcoxon(every, known).pvalue:.2f}"
    )


if __name__ == "__main__":
    main()
