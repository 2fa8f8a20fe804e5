"""Where the time of one training step of the main job goes (``python -m torchrl_ratslam``), per component.

Builds the job's pieces the way :func:`torchrl_ratslam.train.run` does (hydra compose of ``conf/train.yaml``
with ``simulations=B``: Tolman maze, RatSLAMTransform, Dyna-DSR, epsilon-greedy, table memory), drives the
real :class:`~torchrl_ratslam.experiments.training.TrainingLoop` step by step (collector batch, then
``loop.step``, ``loop.log_trials``, ``loop.checkpoint_if_due``) and times each component with
``time.perf_counter`` through wrappers monkeypatched in this script only (exclusive times: a component's
time excludes the wrapped components it calls). After a warm-up (numba kernels compiled, render cache
filled along the visited poses) it times ``--steps`` steps and prints a markdown table: seconds per 1,000
env steps, share of the step, and the aggregate agent-steps/s (B x steps / wall). The checkpoint, which a
run writes once per trial completed by all simulations, is timed separately (``save_checkpoint`` on the
state reached) and amortised over a run of ``--run-steps`` env steps with ``trials / checkpoint_every``
checkpoints. ``--cprofile`` adds a cProfile table (top 25 by cumulative time) of further steps.

Usage::

    python benchmarks/profile_training.py                       # B = 30 and B = 4, 300 timed steps
    python benchmarks/profile_training.py --batch 30 --steps 500 --cprofile
    python benchmarks/profile_training.py --override premap=true --override agent.max_nodes=128
    python benchmarks/profile_training.py --threads 1                  # what-if: 1 torch thread
    python benchmarks/profile_training.py --warmup 1500 --batch 30     # later in a run (more templates)

The machine's load average (``os.getloadavg``) is printed before and after every measurement, with the
process's CPU time / wall (below the thread count means the process waited for a core).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import platform
import pstats
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from tqdm.auto import tqdm

import torchrl_ratslam.experiments.training as training_mod
from torchrl_ratslam.envs.maze import MazeCore
from torchrl_ratslam.envs.renderer import PanoramaRenderer
from torchrl_ratslam.experiments.training import TrainingLoop
from torchrl_ratslam.train import build_env, check_config, compose_config
from torchrl_ratslam.train import build_loop as build_run_loop
from torchrl_ratslam.transforms import RatSLAMTransform, find_ratslam_transform

#: table rows in order: (label, timer names summed into it)
ROWS = [
    ("env step (motion, observation; excl. rendering)", ("env_step",)),
    ("rendering: render-cache lookup (MazeCore.render)", ("render_cache",)),
    ("rendering: ray-cast on cache miss (PanoramaRenderer.render)", ("raycast",)),
    ("RatSLAMTransform step", ("transform_step",)),
    ("env + transform reset (trial ends)", ("env_reset", "transform_reset")),
    ("collector overhead (Collector iteration, step_mdp, ...)", ("collector",)),
    ("policy / action selection (agent.forward: Q + eps-greedy)", ("policy",)),
    ("replay-memory write (memory_extend)", ("memory_write",)),
    ("agent online update (agent.observe)", ("observe",)),
    ("replay sample (memory_sample)", ("replay_sample",)),
    ("replay update (agent.update: unpack + learn)", ("replay_update",)),
    ("trial bookkeeping / stats / logging", ("loop_step", "account", "log")),
    ("checkpoint (in the timed window)", ("checkpoint",)),
    ("driver residual (untimed glue)", ("residual",)),
]


class Timers:
    """Exclusive wall times of nested, named sections (a section's time excludes its timed children).

    Example:
        >>> t = Timers()
        >>> with t.section("outer"):
        ...     with t.section("inner"):
        ...         pass
        >>> sorted(t.total)
        ['inner', 'outer']
    """

    def __init__(self) -> None:
        self.total: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._stack: list[list] = []
        self.enabled = True

    @contextmanager
    def section(self, name: str):
        if not self.enabled:
            yield
            return
        frame = [name, 0.0]
        self._stack.append(frame)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            self._stack.pop()
            self.total[name] = self.total.get(name, 0.0) + dt - frame[1]
            self.calls[name] = self.calls.get(name, 0) + 1
            if self._stack:
                self._stack[-1][1] += dt

    def reset(self) -> None:
        self.total.clear()
        self.calls.clear()

    def wrap(self, name: str, fn):
        """``fn`` timed as section ``name``."""

        def wrapped(*args, **kwargs):
            with self.section(name):
                return fn(*args, **kwargs)

        wrapped.__wrapped__ = fn
        wrapped.__name__ = getattr(fn, "__name__", name)
        wrapped.__doc__ = getattr(fn, "__doc__", None)
        return wrapped


@contextmanager
def patched(timers: Timers, base_cls, agent_cls):
    """Wrap the components' methods (classes of this run) with timers; restore them on exit."""
    targets = [
        (base_cls, "_step", "env_step"),
        (base_cls, "_reset", "env_reset"),
        (MazeCore, "render", "render_cache"),
        (PanoramaRenderer, "render", "raycast"),
        (RatSLAMTransform, "_step", "transform_step"),
        (RatSLAMTransform, "_reset", "transform_reset"),
        (agent_cls, "forward", "policy"),
        (agent_cls, "observe", "observe"),
        (agent_cls, "update", "replay_update"),
        (training_mod, "memory_extend", "memory_write"),
        (training_mod, "memory_sample", "replay_sample"),
        (TrainingLoop, "step", "loop_step"),
        (TrainingLoop, "account_trials", "account"),
        (TrainingLoop, "log_trials", "log"),
        (TrainingLoop, "checkpoint_if_due", "checkpoint"),
    ]
    saved = []
    for owner, attr, name in targets:
        had_own = attr in vars(owner)
        orig = getattr(owner, attr)
        saved.append((owner, attr, had_own, vars(owner).get(attr)))
        setattr(owner, attr, timers.wrap(name, orig))
    try:
        yield
    finally:
        for owner, attr, had_own, own in reversed(saved):
            if had_own:
                setattr(owner, attr, own)
            else:
                delattr(owner, attr)


def build_loop(B: int, overrides: list[str], out: Path) -> TrainingLoop:
    """The main job's env, agent, policy, memory and TrainingLoop (as ``train.run`` builds them), B sims
    (the job's env drops the panoramas after the RatSLAM transform, so the collector never carries them)."""
    cfg = compose_config([f"simulations={B}", "progress=false", "plots=false", *overrides])
    check_config(cfg)
    torch.manual_seed(int(cfg.seed))
    env = build_env(cfg)
    if bool(cfg.premap):
        from torchrl_ratslam.transforms import premap

        premap(env, progress=False)
    loop = build_run_loop(cfg, env, out)
    loop.cfg = cfg
    return loop


def load_str() -> str:
    return "load avg (1/5/15 min) " + " / ".join(f"{v:.2f}" for v in os.getloadavg())


def measure(
    B: int,
    steps: int,
    warmup: int,
    overrides: list[str],
    run_steps: int,
    cprofile_steps: int,
    cprofile_sort: str = "cumulative",
    cprofile_lines: int = 25,
    finished: int = 0,
) -> dict:
    """Warm up, time ``steps`` steps of the real loop at batch B; returns the measurement."""
    with tempfile.TemporaryDirectory() as tmp:
        loop = build_loop(B, overrides, Path(tmp))
        timers = Timers()
        timers.enabled = False
        base = loop.env.base_env
        load_before = load_str()
        with patched(timers, type(base), type(loop.agent)), loop._acting_with_env_encoding():
            loop.env.set_seed(int(loop.seed))
            loop.collector = loop._collector()
            loop.logged = loop.checkpointed = loop.completed_by_all()
            loop.bar = loop._progress_bar()
            batches = iter(loop.collector)
            ended = 0

            def one_step():
                with timers.section("collector"):
                    data = next(batches)
                loop.step(data)
                loop.log_trials()
                loop.checkpoint_if_due()

            try:
                for _ in tqdm(range(warmup), desc=f"B={B} warm-up", unit="step", leave=False):
                    one_step()
                if finished:  # the tail of a run: the first `finished` simulations are done and frozen
                    loop.stats.done[:finished] = loop.trials
                    loop._pause_finished()
                done0 = int(loop.stats.done.sum())
                timers.enabled = True
                timers.reset()
                c0, t0 = time.process_time(), time.perf_counter()
                for _ in tqdm(range(steps), desc=f"B={B} timed", unit="step", leave=False):
                    with timers.section("residual"):
                        one_step()
                wall = time.perf_counter() - t0
                cpu = time.process_time() - c0
                ended = int(loop.stats.done.sum()) - done0
                timers.enabled = False
                prof_text = None
                if cprofile_steps:
                    prof = cProfile.Profile()
                    prof.enable()
                    for _ in tqdm(range(cprofile_steps), desc=f"B={B} cProfile", unit="step", leave=False):
                        one_step()
                    prof.disable()
                    s = io.StringIO()
                    pstats.Stats(prof, stream=s).sort_stats(cprofile_sort).print_stats(cprofile_lines)
                    prof_text = s.getvalue()
                ck = []
                for _ in range(3):
                    t = time.perf_counter()
                    loop.save_checkpoint()
                    ck.append(time.perf_counter() - t)
            finally:
                loop.collector.shutdown()
                loop.bar.close()
        load_after = load_str()
        n_ck = int(loop.cfg.trials) // int(loop.cfg.checkpoint_every)
        return {
            "B": B,
            "steps": steps,
            "wall": wall,
            "cpu": cpu,
            "timers": dict(timers.total),
            "calls": dict(timers.calls),
            "trials_ended": ended,
            "nodes": find_ratslam_transform(loop.env).num_nodes.reshape(-1).float().mean().item(),
            "ckpt": min(ck),
            "ckpt_per_1000": min(ck) * n_ck / run_steps * 1000,
            "n_ck": n_ck,
            "load_before": load_before,
            "load_after": load_after,
            "profile": prof_text,
        }


def print_table(m: dict, run_steps: int) -> None:
    """The markdown table of one measurement."""
    B, steps, wall = m["B"], m["steps"], m["wall"]
    tim = m["timers"]
    per_k = 1000.0 / steps
    print(f"\n## B = {B}: {steps} timed env steps ({B * steps} agent-steps) after warm-up\n")
    print(f"- {m['load_before']} (before) -> {m['load_after']} (after)")
    print(f"- process CPU time / wall: {m['cpu'] / wall:.2f} (torch threads {torch.get_num_threads()})")
    print(
        f"- trials ended in the window: {m['trials_ended']}; mean RatSLAM nodes per simulation: "
        f"{m['nodes']:.1f}"
    )
    print(f"- **aggregate: {B * steps / wall:,.0f} agent-steps/s** ({steps / wall:,.1f} env steps/s)\n")
    print(f"| {'component':<62} | {'s / 1,000 steps':>15} | {'share':>6} |")
    print(f"|{'-' * 64}|{'-' * 17}|{'-' * 8}|")
    accounted = 0.0
    for label, names in ROWS:
        s = sum(tim.get(n, 0.0) for n in names)
        accounted += s
        print(f"| {label:<62} | {s * per_k:>15.3f} | {100 * s / wall:>5.1f}% |")
    print(f"| {'**total (timed wall)**':<62} | {wall * per_k:>15.3f} | {100 * accounted / wall:>5.1f}% |")
    label = f"checkpoint, amortised ({m['n_ck']} x {m['ckpt'] * 1000:.0f} ms per {run_steps:,}-step run)"
    share = 100 * m["ckpt_per_1000"] / (wall * per_k)
    print(f"| {label:<62} | {m['ckpt_per_1000']:>15.3f} | {share:>5.1f}% |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[30, 4], help="simulations B (one table each)")
    ap.add_argument("--steps", type=int, default=300, help="timed env steps per B")
    ap.add_argument("--warmup", type=int, default=40, help="untimed env steps first (numba compile etc.)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    ap.add_argument(
        "--run-steps",
        type=int,
        default=23_333,
        help="env steps of one run, for amortising checkpoints (default: 1.4 M agent-steps / 2 runs / 30)",
    )
    ap.add_argument("--cprofile", action="store_true", help="also profile --cprofile-steps steps (top 25)")
    ap.add_argument("--cprofile-steps", type=int, default=150)
    ap.add_argument(
        "--cprofile-sort", default="cumulative", help="pstats sort key (cumulative, tottime, ...)"
    )
    ap.add_argument("--cprofile-lines", type=int, default=25, help="rows of the cProfile table")
    ap.add_argument(
        "--finished",
        type=int,
        default=0,
        help="mark this many simulations finished after warm-up (the tail of a run, where they are frozen)",
    )
    ap.add_argument("--override", action="append", default=[], help="hydra override, e.g. premap=true")
    args = ap.parse_args()
    for name in ("steps", "warmup", "run_steps", "cprofile_steps"):
        if getattr(args, name) < (1 if name in ("steps", "run_steps") else 0):
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag}: expected a positive integer, got {getattr(args, name)}")
    if any(b < 1 for b in args.batch):
        raise ValueError(f"--batch: expected integers >= 1, got {args.batch}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(
        f"# Training-step profile: main job (conf/train.yaml: tolman, dyna_dsr, epsilon_greedy, table memory)"
        f"{' + ' + ' '.join(args.override) if args.override else ''}"
        "\n"
        f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"python {platform.python_version()}"
    )
    for B in args.batch:
        n_prof = args.cprofile_steps if args.cprofile else 0
        m = measure(
            B,
            args.steps,
            args.warmup,
            args.override,
            args.run_steps,
            n_prof,
            args.cprofile_sort,
            args.cprofile_lines,
            args.finished,
        )
        print_table(m, args.run_steps)
        if m["profile"]:
            print(
                f"\n### cProfile, B = {B}, {args.cprofile_steps} steps "
                f"(top {args.cprofile_lines} by {args.cprofile_sort})\n"
            )
            print("```")
            print(m["profile"].strip())
            print("```")


if __name__ == "__main__":
    main()
