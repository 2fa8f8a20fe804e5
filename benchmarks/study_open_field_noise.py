"""Study: experience-map nodes per place under odometry noise (``maze`` preset, open field and Tolman).

A batch of ``B`` streams (each its own random walk and noise draws) drives
``TransformedEnv(BatchedMazeEnv(layout, noise), RatSLAMTransform(config))`` with uniformly random actions
for ``steps`` steps (Tolman: after the pre-mapping tour). The study records

* the node count of every stream every ``record_every`` steps (the table's columns);
* what made each experience after the first (the map's decision, instrumented): a **new view** (no
  template matched), a **known view with the packet far** from every experience of that view (more than
  ``exp_delta_pc_threshold`` pose cells: pose-cell drift), or a **new view after a reset** (teleport);
* the **drift**: the pose-cell distance from the packet to the closest experience of the seen view at
  every map decision (median, 99th percentile, largest), and the share of decisions whose view did not
  inject energy into the pose cells (``pc_vt_recent_exclusion``: the newest templates never inject; a
  template decayed by repeats, ``vt_active_decay``, injects nothing);
* the **node accuracy**: after the first step by which a stream has visited every free cell, the share of
  steps whose node is the most frequent node of its true cell.

Settings (:data:`SETTINGS`): the ``maze`` preset before this study (``old``), its three changed values one
at a time, and the preset now (``new``). ``legacy_theta`` replays the experience-map input of the code
before the fix in ``RatSLAM`` (a second experience of a known view stored the packet's raw theta instead
of the theta in the view's frame): docs/maze_preset.md.

Usage::

    python benchmarks/study_open_field_noise.py                                    # old vs new, 50,000 steps
    python benchmarks/study_open_field_noise.py --steps 3000 --noise 0.05 0.5 1.0 --settings old new
    python benchmarks/study_open_field_noise.py --layout tolman --steps 10000 --json /tmp/tolman.json
    python benchmarks/study_open_field_noise.py --aliasing                         # view distances only

:func:`run_walk` returns one record; :func:`view_aliasing` the smallest distinct-cell view distance.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from typing import Any

import numpy as np
import torch
from torchrl.envs import TransformedEnv
from tqdm.auto import tqdm

from torchrl_ratslam.envs import LAYOUTS, BatchedMazeEnv, GridLayout, PanoramaRenderer, World
from torchrl_ratslam.ratslam import LocalViewCells, RatSLAMConfig
from torchrl_ratslam.transforms import RatSLAMTransform, premap

#: The ``maze`` preset values this study changed, as they were.
OLD_MAZE = dict(vt_active_decay=1.0, pc_vt_recent_exclusion=10, exp_delta_pc_threshold=3.0)
#: name -> (overrides of the current ``maze`` preset, legacy_theta)
SETTINGS: dict[str, tuple[dict[str, Any], bool]] = {
    "old": (OLD_MAZE, True),
    "old+theta fix": (OLD_MAZE, False),
    "old+theta fix+exclusion 0": ({**OLD_MAZE, "pc_vt_recent_exclusion": 0}, False),
    "old+theta fix+exclusion 0+decay 0.1": (
        {**OLD_MAZE, "pc_vt_recent_exclusion": 0, "vt_active_decay": 0.1},
        False,
    ),
    "new": ({}, False),
    "new, legacy theta": ({}, True),
}
CAUSES = ("new view", "known view, packet far", "new view after reset")


class MapDecisionRecorder:
    """Wraps one ``RatSLAM``'s experience-map update (this instance only) to record, per map decision,
    what made an experience and how far the packet was from the seen view's experiences.

    ``legacy_theta=True`` hands the experience map what the code before the theta fix handed it: the raw
    packet centre with the view's angle as the correction angle (the same decisions, but a new
    experience stores the raw theta).

    Example:
        >>> from torchrl_ratslam.ratslam import RatSLAM
        >>> slam = RatSLAM("maze")
        >>> rec = MapDecisionRecorder(slam)
        >>> _ = slam.step(torch.zeros(64, 256, dtype=torch.uint8), vtrans=0.0, vrot=0.0, dt=1.0)
        >>> dict(rec.causes), len(rec.drift)
        ({'new view': 1}, 0)
    """

    def __init__(self, slam: Any, legacy_theta: bool = False) -> None:
        self.slam, self.legacy_theta = slam, legacy_theta
        self.causes: Counter = Counter()
        self.drift: list[float] = []  # packet -> closest experience of the seen (known) view, cells
        self.no_injection = 0  # decisions on a known view whose injection added no energy
        self.decisions = 0
        self.teleported = torch.zeros(slam.num_streams, dtype=torch.bool)
        em = slam.experience_map
        self._update = em.update_validated
        em.update_validated = self._wrapped

    def _wrapped(self, pc, vt, vt_rad, allow, act, pc_rad=None):
        em, cfg = self.slam.experience_map, self.slam.config
        pc_rad = vt_rad if pc_rad is None else pc_rad
        if self.legacy_theta and cfg.exp_view_angle == "frame":  # undo the fix: raw theta, vt_rad correction
            k = vt_rad / (2 * math.pi) * cfg.pc_dim_th
            pc = torch.stack([pc[:, 0], pc[:, 1], torch.remainder(pc[:, 2] + k, cfg.pc_dim_th)], 1)
            pc_rad = vt_rad
        n = max(int(em.num_exps.max()), 1)
        delta = em.delta_pc(pc, pc_rad)[:, :n]
        same = (em.exp_vt[:, :n] == vt[:, None]) & (torch.arange(n)[None] < em.num_exps[:, None])
        known = same.any(1) & act & (em.current >= 0)
        out = self._update(pc, vt, vt_rad, allow, act, pc_rad)
        injected = self.slam.pose_cells.injected
        for b in known.nonzero().flatten().tolist():
            self.decisions += 1
            self.drift.append(float(delta[b][same[b]].min()))
            self.no_injection += int(float(injected[b]) <= 0.0)
        for b in out["new_exp"].nonzero().flatten().tolist():
            if bool(same[b].any()):
                self.causes["known view, packet far"] += 1
            else:
                self.causes["new view after reset" if bool(self.teleported[b]) else "new view"] += 1
        self.teleported = self.teleported & ~act.cpu()
        return out


def node_accuracy(nodes: np.ndarray, cells: np.ndarray, num_cells: int) -> tuple[float, int]:
    """Share of the steps after the first full coverage whose node is the modal node of its true cell.

    ``nodes``, ``cells``: ``(T,)`` per-step node and true cell of one stream. Returns ``(accuracy, t0)``
    with ``t0`` the first step by which every one of ``num_cells`` cells was visited (``nan``, ``T`` if
    never).

    Example:
        >>> node_accuracy(np.array([0, 1, 0, 1, 2]), np.array([0, 1, 0, 1, 1]), 2)
        (0.75, 1)
    """
    seen: set[int] = set()
    t0 = len(cells)
    for t, c in enumerate(cells.tolist()):
        seen.add(c)
        if len(seen) == num_cells:
            t0 = t
            break
    if t0 >= len(cells):
        return float("nan"), t0
    post = Counter(zip(cells[t0:].tolist(), nodes[t0:].tolist(), strict=True))
    modal: dict[int, int] = {}
    for (c, _), k in post.items():
        modal[c] = max(modal.get(c, 0), k)
    return sum(modal.values()) / (len(cells) - t0), t0


def run_walk(
    layout: str = "open_field",
    noise: float = 0.05,
    steps: int = 50_000,
    batch: int = 4,
    overrides: dict[str, Any] | None = None,
    legacy_theta: bool = False,
    seed: int = 0,
    record_every: int = 5000,
    progress: bool = True,
) -> dict[str, Any]:
    """One setting: ``batch`` streams, ``steps`` random steps; see the module docstring for the record.

    ``noise``: the odometry noise (``vtrans_std`` m/s and ``vrot_std`` rad/s, 0: none). ``overrides``:
    ``maze``-preset values to change. Tolman is pre-mapped first (the README's protocol).

    Example:
        >>> r = run_walk(steps=20, batch=1, record_every=10, progress=False)
        >>> r["steps"], len(r["nodes"][0])
        ([10, 20], 1)
    """
    if layout not in LAYOUTS:
        raise ValueError(f"run_walk: layout = {layout!r}: expected one of {sorted(LAYOUTS)}")
    if not (isinstance(steps, int) and steps >= 1 and isinstance(record_every, int) and record_every >= 1):
        raise ValueError(
            f"run_walk: steps = {steps!r}, record_every = {record_every!r}: expected integers >= 1"
        )
    torch.set_num_threads(1)
    cfg = RatSLAMConfig.from_preset("maze", **(overrides or {}))
    nz = {"vtrans_std": noise, "vrot_std": noise} if noise else {}
    base = BatchedMazeEnv(batch_size=batch, layout=layout, noise=nz, seed=seed)
    env = TransformedEnv(base, RatSLAMTransform(cfg, max_nodes=8192, grow=True))
    g = torch.Generator().manual_seed(seed + 1)
    td = env.reset()
    rec = MapDecisionRecorder(env.transform.slam, legacy_theta)
    if layout == "tolman":
        premap(env, progress=False)
        rec.teleported[:] = True
        td = env.reset()
    premapped = int(env.transform.num_nodes.min())
    nodes, cells, record, at = [], [], [], []
    for s in tqdm(range(steps), desc=f"{layout} noise {noise}", disable=not progress, mininterval=2):
        a = torch.randint(0, 4, env.batch_size, generator=g)
        nxt = env.step(td.set("action", a))["next"]
        nodes.append(nxt["node"].reshape(-1).clone())
        cells.append(nxt["ground_truth", "true_cell"].reshape(-1).clone())
        if (s + 1) % record_every == 0 or s + 1 == steps:
            at.append(s + 1)
            record.append(env.transform.num_nodes.reshape(-1).tolist())
        if bool(nxt["done"].any()):
            rec.teleported[:] = True
            td = env.reset()
        else:
            td = nxt.clone()
    N, C = torch.stack(nodes).numpy(), torch.stack(cells).numpy()
    acc = [node_accuracy(N[:, b], C[:, b], base.num_free_cells) for b in range(batch)]
    drift = np.array(rec.drift) if rec.drift else np.zeros(1)
    return {
        "layout": layout, "noise": noise, "batch": batch, "overrides": overrides or {},
        "legacy_theta": legacy_theta, "free_cells": base.num_free_cells, "premapped_nodes": premapped,
        "steps": at, "nodes": record, "causes": dict(rec.causes),
        "accuracy": [a for a, _ in acc], "coverage_step": [t for _, t in acc],
        "drift_p50": float(np.median(drift)), "drift_p99": float(np.quantile(drift, 0.99)),
        "drift_max": float(drift.max()),
        "no_injection_share": rec.no_injection / max(rec.decisions, 1),
    }  # fmt: skip


def view_aliasing(layout: str = "open_field", world_seed: int = 0) -> dict[str, float]:
    """Smallest and mean distance between the views of distinct free cells (min over circular shifts of
    the mean absolute difference), raw 16x64 block means and after the ``maze`` preset's normalisation.

    Example:
        >>> round(view_aliasing("blodgett")["raw_min"], 3)
        0.117
    """
    lay = GridLayout.parse(LAYOUTS[layout])
    world = World.from_layout(lay, seed=world_seed)
    c = world.cell_center(lay.free_cells[:, 0], lay.free_cells[:, 1])
    imgs = PanoramaRenderer(world).render(np.concatenate([c, np.zeros((len(c), 1))], 1))
    raw = imgs.astype(np.float64).reshape(len(imgs), 16, 4, 64, 4).mean(axis=(2, 4)) / 255.0
    lv = LocalViewCells(RatSLAMConfig.from_preset("maze"), len(imgs))
    norm = lv.preprocess(torch.from_numpy(imgs)).double().numpy()
    out = {}
    for name, v in (("raw", raw), ("norm", norm)):
        best = np.full((len(v), len(v)), np.inf)
        for k in range(v.shape[2]):
            best = np.minimum(best, np.abs(v[:, None] - np.roll(v, k, axis=2)[None]).mean(axis=(2, 3)))
        off = best[~np.eye(len(v), dtype=bool)]
        out[f"{name}_min"], out[f"{name}_mean"] = float(off.min()), float(off.mean())
    return out


def table(records: list[dict[str, Any]]) -> str:
    """A markdown table of the records: nodes (mean over streams, largest) at every recorded step."""
    head = ["setting", "layout", "noise", *[f"{s:,}" for s in records[0]["steps"]], "accuracy", "causes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        cols = [f"{np.mean(n):.1f} ({max(n)})" for n in r["nodes"]]
        acc = np.nanmin(r["accuracy"]) if not np.all(np.isnan(r["accuracy"])) else float("nan")
        causes = ", ".join(f"{k}: {v}" for k, v in sorted(r["causes"].items()))
        lines.append(
            "| " + " | ".join([r["name"], r["layout"], str(r["noise"]), *cols, f"{acc:.4f}", causes]) + " |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--layout", default="open_field", choices=sorted(LAYOUTS))
    p.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.05])
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--every", type=int, default=None, help="record every N steps (default steps / 10)")
    p.add_argument("--settings", nargs="+", default=["old", "new"], choices=sorted(SETTINGS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the records here")
    p.add_argument("--aliasing", action="store_true", help="only print the view distances of each layout")
    a = p.parse_args(argv)
    for layout in LAYOUTS:
        d = view_aliasing(layout)
        print(
            f"{layout}: smallest distinct-cell view distance raw {d['raw_min']:.3f} "
            f"(mean {d['raw_mean']:.3f}), normalised {d['norm_min']:.3f} (mean {d['norm_mean']:.3f})"
        )
    if a.aliasing:
        return
    every = a.every or max(a.steps // 10, 1)
    records = []
    for name in a.settings:
        overrides, legacy = SETTINGS[name]
        for noise in a.noise:
            r = run_walk(a.layout, noise, a.steps, a.batch, overrides, legacy, a.seed, every)
            r["name"] = name
            records.append(r)
            print(
                f"{name}, noise {noise}: nodes {r['nodes'][-1]}, causes {r['causes']}, accuracy "
                f"{[round(x, 4) for x in r['accuracy']]}, drift p50/p99/max {r['drift_p50']:.2f}/"
                f"{r['drift_p99']:.2f}/{r['drift_max']:.2f} cells, no-injection share "
                f"{r['no_injection_share']:.3f}",
                flush=True,
            )
    print(table(records))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1:])
