"""RatSLAMTransform on an env nobody tuned it to: MiniGrid FourRooms seen from the agent.

The agent sees only its 56x56 RGB egocentric view (no odometry, no range sensors) and has three
actions (turn left, turn right, forward). The transform gets no preset (``auto``: sized from the frames)
and, for one of the two settings, an action-to-motion table. A random walk of ``--steps`` steps (episodes
of 100 steps, the same four rooms at every reset) is scored against the true state (cell, direction):

- nodes per true state visited (one node per state is ideal; identical views of different states can
  only be told apart by odometry, so a purely visual map has at most as many nodes as distinct images);
- consistency: the fraction of steps whose node is the node most often seen at their true state;
- whether the node count levels off: nodes created in the last quarter of the run, and how many of
  them at states already visited before it (new states explain the others).

Run: ``python benchmarks/study_minigrid.py [--steps 20000] [--seeds 0 1 2] [--figure PATH]``. Prints a
table (markdown) and draws nodes, states and distinct views against steps.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import torch

#: MiniGrid's turn left / turn right / forward, as (metres forward, radians counter-clockwise).
MINIGRID_MOTION = {0: (0.0, math.pi / 2), 1: (0.0, -math.pi / 2), 2: (1.0, 0.0)}


def make_fourrooms(seed: int = 0, action_odometry: bool = True):
    """FourRooms (the same layout at every reset), 56x56 RGB POV, actions 0..2, wrapped for TorchRL with a
    :class:`~torchrl_ratslam.transforms.RatSLAMTransform` on the ``auto`` preset. Returns ``(env, world)``,
    ``world`` the unwrapped MiniGrid env (for the true state)."""
    import gymnasium as gym
    import minigrid  # noqa: F401
    from minigrid.wrappers import ImgObsWrapper, ReseedWrapper, RGBImgPartialObsWrapper
    from torchrl.envs import GymWrapper, TransformedEnv

    from torchrl_ratslam.transforms import RatSLAMTransform

    class TurnOrForward(gym.ActionWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.action_space = gym.spaces.Discrete(3)

        def action(self, action):
            return int(action)

    world = ReseedWrapper(gym.make("MiniGrid-FourRooms-v0"), seeds=[seed])
    base = GymWrapper(
        TurnOrForward(ImgObsWrapper(RGBImgPartialObsWrapper(world))), categorical_action_encoding=True
    )
    motion = MINIGRID_MOTION if action_odometry else None
    env = TransformedEnv(base, RatSLAMTransform(max_nodes=8192, action_odometry=motion))
    return env, world.unwrapped


def walk(steps: int, seed: int = 0, action_odometry: bool = True, progress: bool = True) -> dict:
    """A random walk of ``steps`` steps; returns per-step nodes, true states, view hashes and timing."""
    from tqdm import tqdm

    env, world = make_fourrooms(seed, action_odometry)
    rng = np.random.default_rng(seed)
    td = env.reset()
    nodes, states, views = [], [], []

    def record(t):
        nodes.append(int(t["node"]))
        states.append((int(world.agent_pos[0]), int(world.agent_pos[1]), int(world.agent_dir)))
        views.append(hash(t["pixels"].numpy().tobytes()))

    record(td)
    t0 = time.perf_counter()
    for _ in tqdm(range(steps), disable=not progress, desc=f"FourRooms seed {seed}", unit="step"):
        td["action"] = torch.tensor(int(rng.integers(3)))
        out = env.step(td)
        nxt = out["next"]
        if bool(nxt["done"]):
            nxt = env.reset()
        record(nxt)
        td = nxt.exclude("done", "terminated", "truncated", "reward")
    wall = time.perf_counter() - t0
    return dict(nodes=nodes, states=states, views=views, wall_s=wall, steps=steps)


def score(run: dict) -> dict:
    """Nodes per state, consistency and the node count over the run (see the module docstring)."""
    nodes, states, views = run["nodes"], run["states"], run["views"]
    by_state = defaultdict(Counter)
    for s, n in zip(states, nodes):
        by_state[s][n] += 1
    modal = sum(c.most_common(1)[0][1] for c in by_state.values())
    n = len(nodes)
    q = n * 3 // 4
    n_nodes = len(set(nodes))
    seen_states, seen_nodes, splits = set(states[:q]), set(nodes[:q]), 0
    for s, node in zip(states[q:], nodes[q:]):
        if node not in seen_nodes and s in seen_states:
            splits += 1  # a new node at a state already visited before the last quarter
        seen_nodes.add(node)
    return dict(
        steps=run["steps"],
        new_nodes_at_known_states_last_quarter=splits,
        states=len(by_state),
        views=len(set(views)),
        nodes=n_nodes,
        nodes_per_state=n_nodes / len(by_state),
        consistency=modal / n,
        new_nodes_last_quarter=n_nodes - len(set(nodes[:q])),
        new_states_last_quarter=len(by_state) - len(set(states[:q])),
        steps_per_s=run["steps"] / run["wall_s"],
    )


def curves(run: dict, every: int = 100) -> dict[str, np.ndarray]:
    """Distinct nodes, true states and views seen after each ``every`` steps."""
    out = {k: [] for k in ("step", "nodes", "states", "views")}
    seen = {k: set() for k in ("nodes", "states", "views")}
    for i, (n, s, v) in enumerate(zip(run["nodes"], run["states"], run["views"])):
        seen["nodes"].add(n)
        seen["states"].add(s)
        seen["views"].add(v)
        if i % every == 0 or i == len(run["nodes"]) - 1:
            out["step"].append(i)
            for k in seen:
                out[k].append(len(seen[k]))
    return {k: np.asarray(v) for k, v in out.items()}


def figure(runs: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), constrained_layout=True)
    for i, (label, run) in enumerate(runs.items()):
        c = curves(run)
        ax.plot(c["step"], c["nodes"], color=f"C{i}", label=f"nodes: {label}")
        if i == 0:
            ax.plot(c["step"], c["states"], "k--", label="true states visited (cell, direction)")
            ax.plot(c["step"], c["views"], "k:", label="distinct views seen")
    ax.set_xlabel("env step")
    ax.set_ylabel("count")
    ax.set_title("RatSLAMTransform (auto preset) on MiniGrid FourRooms, seed 0")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument(
        "--figure", type=str, default="docs/figures/minigrid_fourrooms.png", help="'' draws none"
    )
    ap.add_argument(
        "--visual-steps", type=int, default=3000,
        help="steps of the views-only comparison (visual odometry is ~6x slower); 0 skips it",
    )  # fmt: skip
    args = ap.parse_args()
    rows, first = [], {}
    for seed in args.seeds:
        settings = [("action_odometry", True, args.steps)]
        if args.visual_steps:
            settings.append(("views only (visual odometry)", False, args.visual_steps))
        for label, motion, steps in settings:
            run = walk(steps, seed, motion)
            if seed == args.seeds[0]:
                first[label] = run
            rows.append((seed, label, score(run)))
    print(f"\nMiniGrid FourRooms, random walks, torch {torch.__version__}\n")
    print(
        "| seed | setting | steps | states | views | nodes | nodes/state | consistency "
        "| new nodes, last quarter | of them at states seen before | new states, last quarter | steps/s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed, label, r in rows:
        print(
            f"| {seed} | {label} | {r['steps']} | {r['states']} | {r['views']} | {r['nodes']} "
            f"| {r['nodes_per_state']:.2f} "
            f"| {100 * r['consistency']:.1f} % | {r['new_nodes_last_quarter']} "
            f"| {r['new_nodes_at_known_states_last_quarter']} | "
            f"{r['new_states_last_quarter']} | {r['steps_per_s']:.0f} |"
        )
    if args.figure:
        path = Path(args.figure)
        path.parent.mkdir(parents=True, exist_ok=True)
        figure(first, path)
        print(f"\nfigure: {args.figure}")


if __name__ == "__main__":
    main()
