"""Findings that compare the points of a sweep: the thesis claims no single run can test.

Some chapter-5 results compare conditions that run as separate points: exploration ``tau`` (5.2, Figs. 30-31),
doors against no doors and the three policies (5.5, Figs. 40-41). :func:`sweep_findings` takes finished runs
(as :func:`torchrl_ratslam.report.gather` reads them), groups them by maze, and tests each claim with a
two-sided Mann-Whitney U test on one value per simulation, read from each run's ``results.csv``:

* **rewarded_tau**: each simulation's mean escape latency over the rewarded trials, between neighbouring
  ``tau`` values (Blodgett: 0.1 slower than 0.5, 0.5 and 1.0 alike; Tolman: latency grows as ``tau`` falls),
  and the trial at which it first knew every state (a simulation that never did counts as the last trial
  + 1), lowest against highest ``tau``;
* **doors**: a ``doors`` run against the ``latent_vs_direct`` run of the same maze and policy, per arm, on
  the mean rewarded latency (doors speed up both agents);
* **policies**: softmax and inhibition-greedy against epsilon-greedy, the latent agents' mean pre-exposure
  latency (they reach the goal sooner) and the direct agents' mean rewarded latency (they beat direct
  epsilon-greedy), and the latent epsilon-greedy agents' mean rewarded latency against the others' (they
  drop and stabilise fastest). Without an epsilon-greedy ``policies`` point, the maze's epsilon-greedy
  ``latent_vs_direct`` run stands in when it ran the same arms, agent, simulations, trials, seed, design,
  tau and backend: its config is the same, so is its ``results.csv`` (the chapter-5 suite runs it once).

A claim is reproduced when the difference has the thesis's sign and ``p < 0.05`` ("alike": ``p >= 0.05``).
Each finding is a dict with the keys of a run's findings (``claim``, ``ours``, ``thesis``, ``reproduced``,
``note``) plus ``experiment``, ``maze``, ``condition`` and ``test`` (the comparison, as in a run's
``comparisons``).

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> def run(tau, lats):
    ...     p = Path(tempfile.mkdtemp()) / "results.csv"
    ...     rows = [f"direct,{s},{t},rewarded,{lat},1,0.0,20" for s, lat in enumerate(lats) for t in (0, 1)]
    ...     _ = p.write_text("arm,simulation,trial,phase,escape_latency,success,reward,known_states\\n"
    ...                      + "\\n".join(rows) + "\\n")
    ...     return {"results": p, "summary": {"experiment": "rewarded_tau", "maze": "blodgett", "tau": tau,
    ...             "policy": "epsilon_greedy", "trials": 2, "num_cells": 20, "arms": {"direct": {}}}}
    >>> rows = sweep_findings([run(0.1, range(50, 60)), run(0.5, range(10, 20)), run(1.0, range(11, 21))])
    >>> [(f["claim"], f["reproduced"]) for f in rows][:2]
    [('tau 0.1 escapes more slowly than tau 0.5', True), ('tau 0.5 and tau 1.0 learn alike', True)]
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_ratslam.experiments import stats

__all__ = ["sweep_findings", "per_simulation"]

ALPHA = 0.05
_ORDER = ("epsilon_greedy", "softmax", "inhibition_greedy")


def _num_cells(summary: dict[str, Any]) -> int | None:
    """The maze's states: ``num_cells`` of the summary, else the named layout's free cells."""
    if summary.get("num_cells") is not None:
        return int(summary["num_cells"])
    from torchrl_ratslam.envs.layouts import LAYOUTS, GridLayout

    text = LAYOUTS.get(str(summary.get("maze")))
    return None if text is None else GridLayout.parse(text, doors=None).num_free_cells


def per_simulation(run: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    """Per arm, one value per simulation (ordered by simulation) from the run's ``results.csv``:
    ``rewarded`` (mean escape latency over the rewarded trials), ``pre`` (over the pre-exposure trials;
    empty for an arm without) and ``all_known`` (the first rewarded trial after which every state was
    known; ``trials`` when never). Raises ``ValueError`` naming the file when it is missing or malformed."""
    path = run.get("results")
    if path is None:
        raise ValueError(f"{run.get('dir', 'run')}: no results.csv (needed for the sweep findings)")
    path = Path(path)
    need = {"arm", "simulation", "trial", "phase", "escape_latency", "known_states"}
    per: dict[str, dict[int, dict[str, list]]] = {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if not need <= set(reader.fieldnames or ()):
            raise ValueError(f"{path}: expected columns {sorted(need)}, got {reader.fieldnames}")
        for row in reader:
            try:
                sim, trial = int(row["simulation"]), int(row["trial"])
                lat, known = float(row["escape_latency"]), int(row["known_states"])
            except ValueError as e:
                msg = "simulation, trial, escape_latency and known_states must be numbers"
                raise ValueError(f"{path}: {msg} ({e})") from e
            d = per.setdefault(row["arm"], {}).setdefault(sim, {"rewarded": [], "pre": [], "known": []})
            if row["phase"] == "pre":
                d["pre"].append(lat)
            else:
                d["rewarded"].append(lat)
                d["known"].append((trial, known))
    n_cells = _num_cells(run["summary"])
    trials = int(run["summary"].get("trials") or 0)
    out = {}
    for arm, sims in per.items():
        order = sorted(sims)
        first = []
        for s in order:
            hits = sorted(t for t, k in sims[s]["known"] if n_cells is not None and k >= n_cells)
            first.append(hits[0] if hits else max(trials, len(sims[s]["known"])))
        out[arm] = {
            "rewarded": np.array([np.mean(sims[s]["rewarded"]) for s in order if sims[s]["rewarded"]]),
            "pre": np.array([np.mean(sims[s]["pre"]) for s in order if sims[s]["pre"]]),
            "all_known": np.array(first, dtype=float),
        }
    return out


def _test(a_name: str, b_name: str, quantity: str, x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    t = stats.mann_whitney(x, y)
    return {
        "a": a_name,
        "b": b_name,
        "quantity": quantity,
        "test": "Mann-Whitney U",
        "U": t.statistic,
        "p": t.p_value,
        "n_a": t.n_a,
        "n_b": t.n_b,
    }


def _mean_ci(x: np.ndarray) -> str:
    s = stats.summarize(x)
    return f"{s.mean:.1f} [{s.ci_low:.1f}, {s.ci_high:.1f}]"


def _finding(run, condition: str, claim: str, ours: str, thesis: str, test: dict, ok) -> dict[str, Any]:
    s = run["summary"]
    return {
        "experiment": s.get("experiment"),
        "maze": s.get("maze"),
        "condition": condition,
        "claim": claim,
        "ours": ours,
        "thesis": thesis,
        "test": test,
        "reproduced": bool(ok),
        "note": "",
    }


def _t(tau: float) -> str:
    """A tau as written in the configs: 0.1, 0.5, 1.0."""
    return repr(float(tau))


def _slower(x, y, test) -> bool:
    """``x`` is larger than ``y`` on average, significantly."""
    return float(np.mean(x)) > float(np.mean(y)) and test["p"] < ALPHA


_LATENCY = "mean escape latency over the rewarded trials"
_PRE = "mean escape latency over the pre-exposure trials"


def _tau_findings(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    pts = sorted(
        ((float(r["summary"]["tau"]), r) for r in runs if r["summary"].get("tau") is not None),
        key=lambda p: p[0],
    )
    pts = [p for i, p in enumerate(pts) if i == 0 or p[0] != pts[i - 1][0]]  # one run per tau
    if len(pts) < 2:
        return []
    maze = str(pts[0][1]["summary"].get("maze"))
    data = {tau: per_simulation(r) for tau, r in pts}
    arm = next(iter(data[pts[0][0]]))
    out = []
    for (lo, run_lo), (hi, _) in zip(pts, pts[1:], strict=False):
        x, y = data[lo][arm]["rewarded"], data[hi][arm]["rewarded"]
        test = _test(f"tau {_t(lo)}", f"tau {_t(hi)}", _LATENCY, x, y)
        ours = f"mean latency tau {_t(lo)} {_mean_ci(x)} vs tau {_t(hi)} {_mean_ci(y)} steps"
        cond = f"tau {_t(lo)} vs {_t(hi)}"
        if maze == "blodgett" and lo >= 0.5:  # the thesis: 0.5 and 1.0 learn alike
            claim, thesis = f"tau {_t(lo)} and tau {_t(hi)} learn alike", "0.5 and 1.0 alike (Fig. 30)"
            ok = test["p"] >= ALPHA
        else:
            claim, ok = f"tau {_t(lo)} escapes more slowly than tau {_t(hi)}", _slower(x, y, test)
            thesis = "tau 0.1 slower (Fig. 30)" if maze == "blodgett" else "grows as tau falls (Fig. 31)"
        out.append(_finding(run_lo, cond, claim, ours, thesis, test, ok))
    (lo, run_lo), (hi, _) = pts[0], pts[-1]
    x, y = data[lo][arm]["all_known"], data[hi][arm]["all_known"]
    test = _test(f"tau {_t(lo)}", f"tau {_t(hi)}", "first rewarded trial with every state known", x, y)
    trials = int(run_lo["summary"].get("trials") or 0)
    never = ", ".join(f"tau {_t(t)} {int((data[t][arm]['all_known'] >= trials).sum())}" for t, _ in pts)
    ours = f"trial tau {_t(lo)} {_mean_ci(x)} vs tau {_t(hi)} {_mean_ci(y)} (never, as {trials}: {never})"
    thesis = "lower tau knows all states later (Figs. 30b, 31b)"
    claim, ok = "lower tau knows every state later", _slower(x, y, test)
    out.append(_finding(run_lo, f"tau {_t(lo)} vs {_t(hi)}", claim, ours, thesis, test, ok))
    return out


def _doors_findings(doors: list[dict[str, Any]], plain: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for d in doors:
        same = [p for p in plain if p["summary"].get("policy") == d["summary"].get("policy")]
        if not same:
            continue
        dd, pp = per_simulation(d), per_simulation(same[0])
        for arm in (a for a in dd if a in pp):
            x, y = dd[arm]["rewarded"], pp[arm]["rewarded"]
            test = _test(f"{arm} with doors", f"{arm} without", _LATENCY, x, y)
            ours = f"mean latency {arm} with doors {_mean_ci(x)} vs without {_mean_ci(y)} steps"
            thesis = "doors speed up both agents (Fig. 40)"
            claim = f"doors speed up the {arm} agents"
            ok = _slower(y, x, test)
            out.append(_finding(d, f"doors vs no doors ({arm})", claim, ours, thesis, test, ok))
    return out


#: what a ``latent_vs_direct`` run must share with a ``policies`` sweep to stand in for its epsilon-greedy
#: point (the two configs are then identical and give the same ``results.csv``)
_SAME_RUN_KEYS = ("agent", "simulations", "trials", "seed", "design", "tau", "doors", "backend")


def _arms(run: dict[str, Any]) -> dict[str, Any]:
    return {a: v.get("pre_trials") for a, v in run["summary"].get("arms", {}).items()}


def _epsilon_greedy_reference(runs: list[dict[str, Any]], plain: list[dict[str, Any]]) -> dict | None:
    """The ``latent_vs_direct`` epsilon-greedy run of ``plain`` that matches the ``policies`` ``runs``
    in every key of :data:`_SAME_RUN_KEYS` and in its arms, else None."""
    s0 = runs[0]["summary"]
    for r in plain:
        s = r["summary"]
        if (
            s.get("experiment") == "latent_vs_direct"
            and s.get("policy") == "epsilon_greedy"
            and all(s.get(k) == s0.get(k) for k in _SAME_RUN_KEYS)
            and _arms(r) == _arms(runs[0])
        ):
            return r
    return None


def _policy_findings(runs: list[dict[str, Any]], plain: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by: dict[str, dict[str, Any]] = {}
    for r in runs:
        by.setdefault(str(r["summary"].get("policy")), r)
    note = ""
    if by and "epsilon_greedy" not in by:  # the suite runs it once, as latent_vs_direct
        ref = _epsilon_greedy_reference(list(by.values()), plain)
        if ref is not None:
            by["epsilon_greedy"] = ref
            name = Path(str(ref.get("dir", ""))).name
            note = f"epsilon-greedy: the identical latent_vs_direct run ({name})"
    if "epsilon_greedy" not in by or len(by) < 2:
        return []
    data = {p: per_simulation(r) for p, r in by.items()}
    eps = data["epsilon_greedy"]
    out = []
    for p in [q for q in _ORDER[1:] if q in by] + sorted(set(by) - set(_ORDER)):
        for arm, key, eps_first, quantity, label, cond, claim, thesis in _POLICY_CLAIMS:
            if arm not in data[p] or arm not in eps:
                continue
            mine, base = (data[p][arm][key], p), (eps[arm][key], "epsilon-greedy")
            if not len(mine[0]) or not len(base[0]):
                continue
            (x, nx), (y, ny) = (base, mine) if eps_first else (mine, base)
            test = _test(f"{arm} {nx.replace('-', '_')}", f"{arm} {ny.replace('-', '_')}", quantity, x, y)
            ours = f"{label} {nx} {_mean_ci(x)} vs {ny} {_mean_ci(y)} steps"
            ok = _slower(y, x, test)
            found = _finding(by[p], cond.format(p=p), claim.format(p=p), ours, thesis, test, ok)
            found["note"] = note
            out.append(found)
    return out


#: the policy claims of Fig. 41: (arm, per-simulation value, epsilon-greedy expected lower, test quantity,
#: label, condition, claim, thesis); the first of the two compared is the one the thesis expects lower
_POLICY_CLAIMS = (
    ("latent", "pre", False, _PRE, "mean pre-exposure latency",
     "{p} vs epsilon_greedy (latent, pre-exposure)",
     "in pre-exposure, {p} reaches the goal sooner than epsilon-greedy",
     "softmax and inhibition-greedy reach the goal in fewer steps (Fig. 41)"),
    ("direct", "rewarded", False, _LATENCY, "mean latency", "{p} vs epsilon_greedy (direct)",
     "direct {p} agents beat direct epsilon-greedy",
     "direct softmax / inhibition-greedy beat direct epsilon-greedy (Fig. 41)"),
    ("latent", "rewarded", True, _LATENCY, "mean latency", "epsilon_greedy vs {p} (latent)",
     "latent epsilon-greedy agents escape faster than latent {p} agents",
     "the latent epsilon-greedy agent drops and stabilises fastest (Fig. 41)"),
)  # fmt: skip


def sweep_findings(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cross-point findings of ``runs`` (see the module docstring), per maze in the order rewarded_tau,
    doors, policies. ``latent_vs_direct`` and epsilon-greedy ``policies`` runs without doors serve as the
    no-doors reference of a ``doors`` run. Runs without a ``results.csv`` are left out."""
    out: list[dict[str, Any]] = []
    runs = [r for r in runs if r.get("results") is not None]  # the tests need one value per simulation
    for maze in sorted({str(r["summary"].get("maze")) for r in runs}):
        here = [r for r in runs if str(r["summary"].get("maze")) == maze]

        def of(name: str, here=here) -> list[dict[str, Any]]:
            return [r for r in here if r["summary"].get("experiment") == name]

        out += _tau_findings(of("rewarded_tau"))
        plain = [r for r in of("latent_vs_direct") + of("policies") if not r["summary"].get("doors")]
        out += _doors_findings([r for r in of("doors") if r["summary"].get("doors")], plain)
        out += _policy_findings(of("policies"), plain)
    return out
