"""Run one chapter-5 experiment point: ``python -m torchrl_ratslam +experiment=NAME [overrides]``.

The run (:func:`run_experiment`) builds the maze with ``arms x simulations`` streams and its
RatSLAMTransform (:func:`torchrl_ratslam.train.build_env`), pre-maps it when the experiment says so
(``premap``: the fixed exploration order, so node ``k`` is the thesis's state ``k`` in every stream),
gives the maze each stream's trial schedule (:meth:`~torchrl_ratslam.envs.BatchedMazeEnv.set_schedule`),
trains every arm side by side in one :class:`~torchrl_ratslam.experiments.experiment_loop.ExperimentLoop`
and writes into the run directory:

* ``results.csv``: ``arm, simulation, trial, phase, escape_latency, success, reward, known_states``, one row
  per simulation and trial (``trial`` relative to the reward onset: pre-exposure trials are negative);
* ``summary.json``: the statistics, comparisons and findings (:func:`~.analysis.summarize_run`);
* ``records.safetensors``: the per-trial tables, node-to-cell visits and SR / Q snapshots behind them;
* the figures of :mod:`~torchrl_ratslam.experiments.figures`, ``map.safetensors`` (the final maps),
  ``run.json``, ``train.log`` and the checkpoint.

Runs are crash-safe: the experiment configs set ``resume: auto`` and a run directory named by the
overrides, so the same command again after a kill continues from the last checkpoint (a finished run
only rewrites its outputs) and the CSV is byte-identical to an uninterrupted run's.

Example:
    >>> from torchrl_ratslam.train import compose_config
    >>> cfg = compose_config(["+experiment=latent_vs_direct", "env=blodgett", "simulations=2"])
    >>> spec = experiment_spec(cfg)
    >>> [a.name for a in spec.arms], spec.num_streams, spec.rows
    (['latent', 'direct'], 4, 100)
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from safetensors.torch import save_file

from torchrl_ratslam.experiments.analysis import _fmt, summarize_run
from torchrl_ratslam.experiments.checkpoint import atomic_write_text
from torchrl_ratslam.experiments.experiment_loop import ExperimentLoop
from torchrl_ratslam.experiments.protocol import ExperimentSpec, experiment_spec
from torchrl_ratslam.experiments.run_record import results_csv, write_if_changed

__all__ = ["run_experiment", "experiment_spec", "result_rows", "RECORDS_NAME", "SUMMARY_NAME"]

log = logging.getLogger(__name__)

RECORDS_NAME = "records.safetensors"
SUMMARY_NAME = "summary.json"


def result_rows(spec: ExperimentSpec, lat, rew, known, success) -> list[dict]:
    """The rows of ``results.csv`` from the ``(rows, B)`` tables (trials not run are left out)."""
    out = []
    lat, rew, known, success = (t.reshape(spec.rows, -1) for t in (lat, rew, known, success))
    for b in range(spec.num_streams):
        arm, sim = spec.arm_of_stream(b), b % spec.simulations
        for r in range(spec.rows):
            if int(lat[r, b]) < 0:
                continue
            t = spec.trial_of_row(r)
            out.append(
                {
                    "arm": arm,
                    "simulation": sim,
                    "trial": t,
                    "phase": "pre" if t < 0 else "rewarded",
                    "escape_latency": int(lat[r, b]),
                    "success": int(success[r, b]),
                    "reward": round(float(rew[r, b]), 6),
                    "known_states": int(known[r, b]),
                }
            )
    return out


def _info(cfg: DictConfig, spec: ExperimentSpec) -> dict:
    from torchrl_ratslam.backends import resolve_backend

    designs = sorted({a.pre_design for a in spec.arms if a.pre_trials})
    return {
        "experiment": spec.name,
        "maze": str(cfg.env.layout),
        "doors": bool(cfg.env.doors),
        "design": designs[0] if len(designs) == 1 else ("+".join(designs) or "single_trial"),
        "policy": str(cfg.policy.name),
        "tau": None if cfg.policy.get("tau") is None else float(cfg.policy.tau),
        "agent": str(cfg.agent.name),
        "simulations": spec.simulations,
        "trials": spec.trials,
        "seed": int(cfg.seed),
        "backend": resolve_backend("auto", torch.device("cpu"), "experiment"),
        "statistic": f"mean [95 % CI] over {spec.simulations} simulations",
    }


def run_experiment(
    cfg: DictConfig, env, out: Path, loop_kwargs: dict, premap_log: dict | None = None
) -> dict:
    """Train the arms of ``cfg.experiment`` on ``env`` (built by :func:`torchrl_ratslam.train.build_env`
    with ``arms x simulations`` streams; pre-mapped by the caller when ``premap``) and write the outputs
    into ``out``; returns the summary. ``loop_kwargs``: the :class:`~torchrl_ratslam.experiments.training.
    TrainingLoop` arguments of the run (agent, policy, memory, logger, checkpointing). ``premap_log``
    (what :func:`~torchrl_ratslam.transforms.premap` returned) seeds the node-to-cell visits, so every
    pre-mapped state has its cell even in a stream that never went back there."""
    spec = experiment_spec(cfg)
    base = env.base_env
    order = base.exploration_order()
    n_cells = base.num_free_cells
    bad = [s for s in spec.tf_starts if not 0 <= s < n_cells]
    if bad:
        raise ValueError(
            f"experiment.tf_starts: states {bad} are not states of {cfg.env.layout} (0..{n_cells - 1})"
        )
    base.set_schedule(
        spec.unrewarded_trials().numpy(), spec.pre_designs(), [order[s] for s in spec.tf_starts]
    )
    started = time.perf_counter()
    loop = ExperimentLoop(
        env,
        spec=spec,
        goal_cells=base.goal_cells,
        num_cells=n_cells,
        goal_reward=float(cfg.env.goal_reward),
        max_nodes=int(cfg.transform.max_nodes),
        **loop_kwargs,
    )
    if premap_log is not None and "true_cell" in premap_log:
        loop.add_visits(premap_log["node"], premap_log["true_cell"])
    result = loop.run()
    wall = time.perf_counter() - started
    rows = result_rows(spec, result.escape_latency, result.reward, result.known_states, loop.success)
    write_if_changed(out / "results.csv", results_csv(rows))
    tables = {
        "lat": result.escape_latency.reshape(spec.rows, -1),
        "success": loop.success,
        "known": result.known_states.reshape(spec.rows, -1),
        "visits": loop.visits,
        **loop.snapshots,
    }
    records = {k: v.contiguous() for k, v in tables.items()}
    records["snapshot_trials"] = torch.tensor(list(spec.snapshot_trials) or [0], dtype=torch.int64)
    tmp = out / (RECORDS_NAME + ".tmp")
    save_file(
        records, str(tmp), metadata={"format": "torchrl_ratslam.experiment_records", "experiment": spec.name}
    )
    tmp.replace(out / RECORDS_NAME)
    maze = {
        "next_cell": base.core.next_cell,
        "goals": [int(g) for g in base.goal_cells],
        "start": int(base.start_cells[0]),
        "num_cells": n_cells,
    }
    info = _info(cfg, spec) | {
        "wall_s": round(wall, 1),  # this invocation (a resumed run: since the resume)
        # training time over every invocation (see TrainingLoop); None: resumed from an older checkpoint
        "train_s": round(loop.train_seconds, 1) if loop.train_seconds_known else None,
        "agent_steps": int(loop.agent_steps),
    }
    fit = loop.eta.coefficients()  # the progress bar's step-time model, mostly the run's last 10,000 steps
    if fit is not None:
        fixed, per_simulation = round(1e3 * fit[0], 3), round(1e3 * fit[1], 4)
        info["step_time_ms"] = {"fixed": fixed, "per_running_simulation": per_simulation}
    summary = summarize_run(spec, tables, maze, info)
    atomic_write_text(out / SUMMARY_NAME, json.dumps(summary, indent=1, default=_json_default) + "\n")
    if bool(cfg.plots):
        from torchrl_ratslam.experiments.figures import experiment_figures

        experiment_figures(out, spec, tables, summary, env, loop.agent)
    log.info("%s", printed_summary(summary))
    return summary


def _json_default(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def printed_summary(summary: dict) -> str:
    """A few lines for the terminal: per arm the mean rewarded latency and stabilisation trial, the
    tests, and each finding with its verdict."""
    if summary.get("train_s") is not None:
        seconds = f"{summary['train_s']:.0f} s of training"
    else:
        seconds = f"{summary.get('wall_s', 0):.0f} s (last invocation)"
    lines = [
        f"{summary['experiment']} on {summary['maze']} ({summary['agent']}, {summary['policy']}, "
        f"{summary['simulations']} simulations per arm, {seconds}):"
    ]
    for name, e in summary["arms"].items():
        lo, hi = e["stabilisation_ci"]
        lines.append(
            f"  {name:10s} mean escape latency over the rewarded trials {_fmt(e['mean_rewarded_latency'])} "
            f"steps; stabilises at trial {e['stabilisation_trial']} [{lo:.0f}, {hi:.0f}]"
        )
    for c in summary["comparisons"]:
        lines.append(
            f"  {c['a']} vs {c['b']} ({c['quantity']}): {c['test']} U = {c['U']:.1f}, p = {c['p']:.2g}"
        )
    for f in summary["findings"]:
        lines.append(
            f"  [{'reproduced' if f['reproduced'] else 'NOT reproduced'}] {f['claim']}: {f['ours']} "
            f"(thesis: {f['thesis']})"
        )
    return "\n".join(lines)
