"""The results report: every experiment run (or sweep of runs) put next to the thesis's numbers.

    python -m torchrl_ratslam.report multirun/2026-12-16/12-00-00 [more runs or sweeps] [--out DIR]

A *run directory* is one written by ``python -m torchrl_ratslam +experiment=NAME``: it holds
``summary.json`` (the condition's statistics, its comparisons and its findings against the thesis) and
``results.csv`` (one row per arm, simulation and trial). Each path given is a run directory or any folder
below which run directories lie (a hydra sweep: ``<sweep>/<num>/``, each with ``.hydra/overrides.yaml``).
The report writes into ``--out`` (default: the current directory), and prints ``results.md``:

- ``results.md``: one table row per finding of every run (experiment, maze, condition, claim, ours,
  thesis, test, reproduced, note), a caption naming the statistic and the number of simulations, the
  runs it was made from, and the figures;
- ``report_<experiment>.png``: escape latency, mean +- SEM per trial, one line per (point, arm) and one
  panel per maze, pre-exposure trials negative and the reward onset marked (the thesis's layout);
- ``sweep_summary.csv``: one row per run and arm (:data:`SWEEP_COLUMNS`, one column per override key of
  the points and one ``p_<a>_vs_<b>`` column per comparison).

A path that does not exist, or holds no ``summary.json``, stops the report before it writes anything.

Example:
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> from torchrl_ratslam.report import gather, results_table
    >>> run = Path(tempfile.mkdtemp())
    >>> finding = {"claim": "latent stabilises first", "thesis": "~15", "ours": "12 [8, 17]",
    ...            "reproduced": True}
    >>> _ = (run / "summary.json").write_text(json.dumps(
    ...     {"experiment": "latent_vs_direct", "maze": "tolman", "simulations": 30,
    ...      "arms": {"latent": {}, "direct": {}}, "findings": [finding]}))
    >>> runs = gather([run])
    >>> row = [line for line in results_table(runs).splitlines() if "latent stabilises" in line][0]
    >>> row.split(" | ")[1:5]
    ['tolman', 'latent, direct', 'latent stabilises first', '12 [8, 17]']
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from torchrl_ratslam.experiments.sweep_findings import sweep_findings

__all__ = [
    "SWEEP_COLUMNS",
    "TABLE_HEADER",
    "comparison_text",
    "condition",
    "experiment_figure",
    "figures",
    "find_points",
    "gather",
    "latency_curves",
    "main",
    "read_run",
    "report_markdown",
    "results_table",
    "sweep_csv",
    "sweep_rows",
    "table_rows",
    "write_report",
]

SUMMARY = "summary.json"
RESULTS = "results.csv"
OVERRIDES = Path(".hydra") / "overrides.yaml"
#: the fixed columns of ``sweep_summary.csv`` (override keys and ``p_<a>_vs_<b>`` columns follow)
SWEEP_COLUMNS = (
    "run",
    "overrides",
    "experiment",
    "maze",
    "arm",
    "simulations",
    "stabilisation_trial",
    "stabilisation_ci_low",
    "stabilisation_ci_high",
    "mean_rewarded_latency",
    "mean_rewarded_latency_sem",
    "mean_rewarded_latency_ci_low",
    "mean_rewarded_latency_ci_high",
    "mean_rewarded_latency_n",
    "goal_run_mean",
    "goal_run_sem",
    "goal_run_of_mean_q",
    "greedy_run_mean",
    "greedy_run_sem",
    "cosine_to_target_mean",
    "cosine_to_target_sem",
)
_EXPERIMENT_KEYS = ("experiment", "+experiment", "++experiment")
#: overrides that say how a point ran, not what it is (left out of its condition and legend label)
_RUN_ONLY_KEYS = ("threads", "progress", "plots", "resume", "checkpoint_every", "logger")
#: the override that picks a point of the chapter-5 suite (``+experiment=suite``); its value names the point
_SUITE_POINT_KEY = "chapter5"


def _kept_overrides(run: dict[str, Any]) -> list[str]:
    """A run's overrides without the experiment choice and the run-only keys; a suite point's
    ``+chapter5=NAME`` is kept as ``NAME``."""
    keys = _EXPERIMENT_KEYS + _RUN_ONLY_KEYS
    kept = []
    for o in run.get("overrides") or []:
        key = o.split("=", 1)[0].lstrip("+~")
        if key == _SUITE_POINT_KEY:
            kept.append(o.split("=", 1)[1])
        elif key not in keys:
            kept.append(o)
    return kept


# --------------------------------------------------------------------------------------------- reading
def read_run(run_dir: str | Path) -> dict[str, Any]:
    """One run directory as a dict: ``dir``, ``summary`` (its ``summary.json``), ``overrides`` (the
    point's ``.hydra/overrides.yaml``, a list of strings, or None) and ``results`` (the path of its
    ``results.csv``, or None). Raises ValueError naming the file when ``summary.json`` is missing or
    not a JSON object with ``experiment`` and ``arms``.

    Example:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "summary.json").write_text(json.dumps({"experiment": "e", "arms": {"a": {}}}))
        >>> r = read_run(d)
        >>> r["summary"]["experiment"], r["overrides"], r["results"]
        ('e', None, None)
    """
    d = Path(run_dir)
    path = d / SUMMARY
    try:
        summary = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (expected the run's summary.json)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: expected a JSON object, could not read it ({e})") from e
    if (
        not isinstance(summary, dict)
        or "experiment" not in summary
        or not isinstance(summary.get("arms"), dict)
    ):
        raise ValueError(f"{path}: expected a JSON object with 'experiment' and 'arms' (an object of arms)")
    overrides = None
    if (d / OVERRIDES).is_file():
        import yaml

        try:
            loaded = yaml.safe_load((d / OVERRIDES).read_text())
        except yaml.YAMLError as e:
            raise ValueError(f"{d / OVERRIDES}: expected a YAML list of strings ({e})") from e
        if loaded is None:
            loaded = []
        if not isinstance(loaded, list):
            raise ValueError(f"{d / OVERRIDES}: expected a YAML list of strings, got {type(loaded).__name__}")
        overrides = [str(o) for o in loaded]
    results = d / RESULTS
    return {
        "dir": d,
        "summary": summary,
        "overrides": overrides,
        "results": results if results.is_file() else None,
    }


def find_points(root: str | Path) -> tuple[list[Path], list[Path]]:
    """The run directories at or below ``root`` (those holding ``summary.json``) and the sweep points
    without one (directories holding ``.hydra/`` but no ``summary.json``: failed or unfinished points),
    each sorted (numbered points in numeric order).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> sweep = Path(tempfile.mkdtemp())
        >>> for p in ("0", "1", "10", "2"):
        ...     (sweep / p / ".hydra").mkdir(parents=True)
        >>> for p in ("0", "10", "2"):
        ...     _ = (sweep / p / "summary.json").write_text("{}")
        >>> runs, missing = find_points(sweep)
        >>> [r.name for r in runs], [m.name for m in missing]
        (['0', '2', '10'], ['1'])
    """
    root = Path(root)
    runs = {p.parent for p in root.rglob(SUMMARY) if p.is_file()}
    if (root / SUMMARY).is_file():
        runs.add(root)
    points = {p.parent for p in root.rglob(".hydra") if p.is_dir()}
    missing = points - runs
    return sorted(runs, key=_path_key), sorted(missing, key=_path_key)


def _path_key(p: Path) -> tuple:
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in p.parts)


def gather(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    """Every run directory at or below each of ``paths`` (:func:`read_run` dicts, in the order given,
    each path's runs sorted). Raises SystemExit naming the path when one does not exist, holds no
    ``summary.json``, or holds an unreadable one.

    Example:
        >>> gather(["/no/such/run"])
        Traceback (most recent call last):
        ...
        SystemExit: report: /no/such/run: no such file or directory
    """
    runs: list[dict[str, Any]] = []
    seen: set[Path] = set()
    paths = list(paths)
    if not paths:
        raise SystemExit("report: no run or sweep directory given")
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise SystemExit(f"report: {p}: no such file or directory")
        if p.is_file():
            if p.name != SUMMARY:
                raise SystemExit(f"report: {p}: expected a run or sweep directory (or a {SUMMARY})")
            p = p.parent
        found, _ = find_points(p)
        if not found:
            raise SystemExit(f"report: {p}: holds no {SUMMARY} (not a run directory, no runs below it)")
        for d in found:
            key = d.resolve()
            if key in seen:
                continue
            seen.add(key)
            try:
                runs.append(read_run(d))
            except ValueError as e:
                raise SystemExit(f"report: {e}") from e
    return runs


def condition(run: dict[str, Any]) -> str:
    """What distinguishes a run: its point's overrides (without the ``experiment`` choice, which has its
    own column) when it has ``.hydra/overrides.yaml``, else its arms.

    Example:
        >>> condition({"overrides": ["+experiment=tau_sweep", "policy.tau=0.5", "threads=1"], "summary": {}})
        'policy.tau=0.5'
        >>> condition({"overrides": ["+chapter5=doors-tolman", "threads=1"], "summary": {}})
        'doors-tolman'
        >>> condition({"overrides": None, "summary": {"arms": {"latent": {}, "direct": {}}}})
        'latent, direct'
    """
    kept = _kept_overrides(run)
    if kept:
        return " ".join(kept)
    return ", ".join(run["summary"].get("arms", {}))


# ------------------------------------------------------------------------------------------ formatting
def _num(x: Any, digits: int = 3) -> str:
    if x is None:
        return ""
    if isinstance(x, bool):
        return str(int(x))
    if isinstance(x, int):
        return str(x)
    x = float(x)
    if math.isnan(x):
        return "nan"
    return f"{x:.{digits}g}"


def _p(p: float) -> str:
    """A p-value short: ``4e-4`` below 0.001, else three significant digits."""
    p = float(p)
    if p != 0.0 and p < 1e-3:
        mantissa, exponent = f"{p:.1e}".split("e")
        mantissa = mantissa.rstrip("0").rstrip(".")
        return f"{mantissa}e{int(exponent)}"
    return f"{p:.3g}"


def comparison_text(c: dict[str, Any]) -> str:
    """A comparison as one phrase, e.g. ``Mann-Whitney U = 120, p = 4e-4, n = 30 + 30``.

    Example:
        >>> comparison_text({"test": "Mann-Whitney U", "U": 120.0, "p": 0.0004, "n_a": 30, "n_b": 30})
        'Mann-Whitney U = 120, p = 4e-4, n = 30 + 30'
    """
    name = str(c.get("test", "test"))
    head = name
    if "U" in c:
        u = _num(c["U"], 4)
        head = f"{name} = {u}" if name.rstrip().endswith("U") else f"{name}, U = {u}"
    elif "statistic" in c:
        head = f"{name}, statistic = {_num(c['statistic'], 4)}"
    parts = [head]
    if c.get("p") is not None:
        parts.append(f"p = {_p(c['p'])}")
    if c.get("n_a") is not None and c.get("n_b") is not None:
        parts.append(f"n = {c['n_a']} + {c['n_b']}")
    return ", ".join(parts)


def _comparisons_for(finding: dict[str, Any], summary: dict[str, Any]) -> list[dict[str, Any]]:
    """The comparisons a finding rests on: its ``comparison`` index (or list of indices) when given, else
    those whose two arms the claim names."""
    comps = [c for c in summary.get("comparisons") or [] if isinstance(c, dict)]
    idx = finding.get("comparison")
    if idx is not None:
        idx = [idx] if isinstance(idx, int) else list(idx)
        return [comps[i] for i in idx if isinstance(i, int) and 0 <= i < len(comps)]
    words = set(str(finding.get("claim", "")).replace(",", " ").split())
    return [c for c in comps if str(c.get("a")) in words and str(c.get("b")) in words]


def _cell(x: Any) -> str:
    return " ".join(str(x).split()).replace("|", "\\|") if x is not None else ""


def _reproduced(value: Any) -> str:
    if value is True:
        return "yes"
    if value is False:
        return "**no**"
    return "n/a"


TABLE_HEADER = ("experiment", "maze", "condition", "claim", "ours", "thesis", "test", "reproduced", "note")


def table_rows(runs: Sequence[dict[str, Any]]) -> list[list[str]]:
    """The cells of :func:`results_table`, one list per finding (:data:`TABLE_HEADER`); a run without
    findings gets one row saying so. Then the findings that compare sweep points (``tau``, doors against no
    doors, the policies; :func:`~torchrl_ratslam.experiments.sweep_findings.sweep_findings`).

    Example:
        >>> run = {"overrides": None, "summary": {"experiment": "e", "maze": "tolman", "arms": {"a": {}},
        ...        "findings": [{"claim": "c", "ours": "1", "thesis": "2", "reproduced": False}]}}
        >>> table_rows([run])[0][-2:]
        ['**no**', 'not reproduced']
    """
    rows = []
    for run in runs:
        s = run["summary"]
        head = [_cell(s.get("experiment")), _cell(s.get("maze", "")), _cell(condition(run))]
        findings = [f for f in s.get("findings") or [] if isinstance(f, dict)]
        if not findings:
            rows.append(head + ["(no findings recorded)", "", "", "", "n/a", ""])
            continue
        for f in findings:
            tests = "; ".join(comparison_text(c) for c in _comparisons_for(f, s)) or "—"
            note = str(f.get("note") or "")
            if f.get("reproduced") is False and "not reproduced" not in note.lower():
                note = "not reproduced" + (f": {note}" if note else "")
            rows.append(
                head
                + [_cell(f.get("claim")), _cell(f.get("ours")), _cell(f.get("thesis")), _cell(tests)]
                + [_reproduced(f.get("reproduced")), _cell(note)]
            )
    for f in sweep_findings(runs):  # the claims that compare sweep points (tau, doors, policies)
        head = [_cell(f["experiment"]), _cell(f["maze"]), _cell(f["condition"])]
        note = "; ".join(n for n in ("" if f["reproduced"] else "not reproduced", f.get("note") or "") if n)
        rows.append(
            head
            + [_cell(f["claim"]), _cell(f["ours"]), _cell(f["thesis"]), _cell(comparison_text(f["test"]))]
            + [_reproduced(f["reproduced"]), _cell(note)]
        )
    return rows


def _caption(runs: Sequence[dict[str, Any]]) -> str:
    ns = sorted(
        {int(r["summary"]["simulations"]) for r in runs if r["summary"].get("simulations") is not None}
    )
    n = " / ".join(str(v) for v in ns) if ns else "the"
    quantities = []
    for r in runs:
        for c in r["summary"].get("comparisons") or []:
            q = f"{c.get('test', 'test')} on {c['quantity']}" if c.get("quantity") else str(c.get("test", ""))
            if q and q not in quantities:
                quantities.append(q)
    text = f"Ours: mean [95 % CI] over N = {n} simulations per arm (stabilisation trial: bootstrap 95 % CI)."
    if quantities:
        text += " Test: two-sided " + "; ".join(quantities) + " (one value per simulation)."
    return text


def results_table(runs: Sequence[dict[str, Any]]) -> str:
    """The markdown table of every finding of ``runs`` (:func:`gather`), with its caption line.

    Example:
        >>> run = {"overrides": None, "summary": {"experiment": "e", "maze": "m", "simulations": 3,
        ...        "arms": {"a": {}}, "findings": [{"claim": "c", "ours": "1", "thesis": "2",
        ...        "reproduced": True}]}}
        >>> print(results_table([run]))  # doctest: +NORMALIZE_WHITESPACE
        Ours: mean [95 % CI] over N = 3 simulations per arm (stabilisation trial: bootstrap 95 % CI).
        <BLANKLINE>
        | experiment | maze | condition | claim | ours | thesis | test | reproduced | note |
        | --- | --- | --- | --- | --- | --- | --- | --- | --- |
        | e | m | a | c | 1 | 2 | — | yes |  |
    """
    lines = [_caption(runs), "", "| " + " | ".join(TABLE_HEADER) + " |", "|" + " --- |" * len(TABLE_HEADER)]
    lines += ["| " + " | ".join(row) + " |" for row in table_rows(runs)]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ sweep CSV
def _override_items(run: dict[str, Any]) -> dict[str, str]:
    out = {}
    for o in run.get("overrides") or []:
        key, _, value = o.partition("=")
        key = key.lstrip("+~")
        if key != "experiment":
            out[key] = value
    return out


def _comparison_key(c: dict[str, Any]) -> str:
    return f"p_{c.get('a')}_vs_{c.get('b')}"


def sweep_rows(runs: Sequence[dict[str, Any]]) -> tuple[list[str], list[dict[str, Any]]]:
    """The columns and rows of ``sweep_summary.csv``: one row per run and arm, :data:`SWEEP_COLUMNS`, then
    one column per override key of the points, then one ``p_<a>_vs_<b>`` column per comparison (the
    run's p-value on each of its arms' rows); an absent value is an empty cell.

    Example:
        >>> run = {"dir": "r0", "overrides": ["policy.tau=0.5"], "summary": {"experiment": "e", "arms": {
        ...        "latent": {"stabilisation_trial": 12, "stabilisation_ci": [8, 17]}},
        ...        "comparisons": [{"a": "latent", "b": "direct", "p": 0.01}]}}
        >>> cols, rows = sweep_rows([run])
        >>> cols[-2:], rows[0]["stabilisation_ci_high"], rows[0]["policy.tau"], rows[0]["p_latent_vs_direct"]
        (['policy.tau', 'p_latent_vs_direct'], 17, '0.5', 0.01)
    """
    keys: list[str] = []
    pcols: list[str] = []
    rows = []
    for run in runs:
        s = run["summary"]
        items = _override_items(run)
        keys += [k for k in items if k not in keys]
        pvals: dict[str, Any] = {}
        for c in s.get("comparisons") or []:
            k, i = _comparison_key(c), 2
            while k in pvals:
                k, i = f"{_comparison_key(c)}_{i}", i + 1
            pvals[k] = c.get("p")
        pcols += [k for k in pvals if k not in pcols]
        for arm, a in s["arms"].items():
            a = a if isinstance(a, dict) else {}
            ci = a.get("stabilisation_ci") or [None, None]
            lat = a.get("mean_rewarded_latency") or {}
            greedy = a.get("greedy_run") or {}
            goal = a.get("goal_run") or {}
            cos = a.get("cosine_to_target") or {}
            row = {
                "run": str(run["dir"]),
                "overrides": " ".join(run.get("overrides") or []),
                "experiment": s.get("experiment"),
                "maze": s.get("maze"),
                "arm": arm,
                "simulations": s.get("simulations"),
                "stabilisation_trial": a.get("stabilisation_trial"),
                "stabilisation_ci_low": ci[0],
                "stabilisation_ci_high": ci[1],
                "mean_rewarded_latency": lat.get("mean"),
                "mean_rewarded_latency_sem": lat.get("sem"),
                "mean_rewarded_latency_ci_low": lat.get("ci_low"),
                "mean_rewarded_latency_ci_high": lat.get("ci_high"),
                "mean_rewarded_latency_n": lat.get("n"),
                "goal_run_mean": goal.get("mean"),
                "goal_run_sem": goal.get("sem"),
                "goal_run_of_mean_q": goal.get("of_mean_q"),
                "greedy_run_mean": greedy.get("mean"),
                "greedy_run_sem": greedy.get("sem"),
                "cosine_to_target_mean": cos.get("mean"),
                "cosine_to_target_sem": cos.get("sem"),
            }
            row.update(items)
            row.update(pvals)
            rows.append(row)
    return list(SWEEP_COLUMNS) + keys + pcols, rows


def sweep_csv(runs: Sequence[dict[str, Any]]) -> str:
    """``sweep_summary.csv`` as text (:func:`sweep_rows`).

    Example:
        >>> sweep_csv([]).splitlines()[0].split(",")[:3]
        ['run', 'overrides', 'experiment']
    """
    cols, rows = sweep_rows(runs)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: "" if row.get(k) is None else row[k] for k in cols})
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------- figures
def latency_curves(run: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Escape latency per trial of each arm of a run: ``{arm: {"trial", "mean", "sem", "n"}}`` (numpy
    arrays; ``n`` the number of simulations). From ``results.csv`` (mean and SEM over the simulations of
    each trial) when the run has one, else from the curves in ``summary.json``.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> p = Path(tempfile.mkdtemp()) / "results.csv"
        >>> _ = p.write_text("arm,simulation,trial,phase,escape_latency,success,reward,known_states\\n"
        ...                  "latent,0,0,rewarded,10,1,1.0,5\\nlatent,1,0,rewarded,20,1,1.0,5\\n")
        >>> c = latency_curves({"results": p, "summary": {"arms": {}}})["latent"]
        >>> c["trial"].tolist(), c["mean"].tolist(), round(float(c["sem"][0]), 3), c["n"]
        ([0], [15.0], 5.0, 2)
    """
    import numpy as np

    if run.get("results") is not None:
        per: dict[str, dict[int, list[float]]] = {}
        sims: dict[str, set] = {}
        path = Path(run["results"])
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            need = {"arm", "simulation", "trial", "escape_latency"}
            if not need <= set(reader.fieldnames or ()):
                raise ValueError(f"{path}: expected columns {sorted(need)}, got {reader.fieldnames}")
            for row in reader:
                try:
                    trial, lat = int(row["trial"]), float(row["escape_latency"])
                except ValueError as e:
                    raise ValueError(f"{path}: trial and escape_latency must be numbers ({e})") from e
                per.setdefault(row["arm"], {}).setdefault(trial, []).append(lat)
                sims.setdefault(row["arm"], set()).add(row["simulation"])
        out = {}
        for arm, by_trial in per.items():
            trials = np.array(sorted(by_trial))
            vals = [np.asarray(by_trial[t]) for t in trials]
            mean = np.array([v.mean() for v in vals])
            sem = np.array([v.std(ddof=1) / math.sqrt(v.size) if v.size > 1 else math.nan for v in vals])
            out[arm] = {"trial": trials, "mean": mean, "sem": sem, "n": len(sims[arm])}
        return out
    out = {}
    n = run["summary"].get("simulations")
    for arm, a in run["summary"].get("arms", {}).items():
        parts = [a.get(k) for k in ("pre_latency", "latency") if isinstance(a, dict) and a.get(k)]
        if not parts:
            continue
        trial = np.concatenate([np.asarray(p["trial"], dtype=float) for p in parts])
        mean = np.concatenate([np.asarray(p["mean"], dtype=float) for p in parts])
        sem = np.concatenate(
            [np.asarray(p.get("sem", [math.nan] * len(p["mean"])), dtype=float) for p in parts]
        )
        order = np.argsort(trial, kind="stable")
        out[arm] = {"trial": trial[order].astype(int), "mean": mean[order], "sem": sem[order], "n": n}
    return out


def _point_label(run: dict[str, Any]) -> str:
    """A run's name in a legend: its overrides, else (a run started without any) its directory's name."""
    kept = _kept_overrides(run)
    return " ".join(kept) if kept else Path(str(run.get("dir", "run"))).name


def experiment_figure(experiment: str, runs: Sequence[dict[str, Any]]):
    """The figure of one experiment (a matplotlib Figure): one panel per maze, in each the escape latency
    mean +- SEM per trial (:func:`latency_curves`) of every (point, arm), labelled with its condition
    (when the panel has several points) and N, and the reward onset as a dashed line at trial -0.5.

    Example:
        >>> fig = experiment_figure("e", [{"summary": {"maze": "tolman", "simulations": 2, "arms": {
        ...     "latent": {"latency": {"trial": [0, 1], "mean": [9.0, 5.0], "sem": [1.0, 1.0]}}}}}])
        >>> ax = fig.axes[0]
        >>> ax.get_legend().get_texts()[0].get_text(), ax.get_ylabel()
        ('latent (N = 2)', 'escape latency (steps)')
    """
    import numpy as np
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    mazes = list(dict.fromkeys(str(r["summary"].get("maze", "")) for r in runs))
    fig = Figure(figsize=(6.5 * len(mazes), 4.2))  # no pyplot: no backend switch, nothing to close
    axes = fig.subplots(1, len(mazes), squeeze=False)
    for ax, maze in zip(axes[0], mazes):
        here = [r for r in runs if str(r["summary"].get("maze", "")) == maze]
        several = len(here) > 1
        for run in here:
            for arm, c in latency_curves(run).items():
                n = c["n"]
                label = (f"{_point_label(run)} · " if several else "") + f"{arm} (N = {n})"
                (line,) = ax.plot(c["trial"], c["mean"], lw=1.3, label=label)
                sem = np.nan_to_num(c["sem"], nan=0.0)
                ax.fill_between(
                    c["trial"], c["mean"] - sem, c["mean"] + sem, color=line.get_color(), alpha=0.2
                )
        ax.axvline(-0.5, color="0.3", ls="--", lw=1.0, label="reward onset")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True, steps=[1, 2, 2.5, 5, 10]))
        ax.set_xlabel("trial (relative to reward onset; pre-exposure < 0)")
        ax.set_ylabel("escape latency (steps)")
        ax.set_ylim(bottom=0)
        ax.set_title(f"{experiment}: {maze}" if maze else experiment)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle("escape latency per trial, mean ± SEM over simulations", fontsize=10)
    fig.tight_layout()
    return fig


def figures(runs: Sequence[dict[str, Any]]) -> dict[str, bytes]:
    """``report_<experiment>.png`` (PNG bytes) per experiment of ``runs``: escape latency mean +- SEM per
    trial, one line per (point, arm), one panel per maze, the reward onset marked at trial -0.5.

    Example:
        >>> figures([])
        {}
    """
    by_exp: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        by_exp.setdefault(str(r["summary"]["experiment"]), []).append(r)
    out = {}
    for exp, here in by_exp.items():
        fig = experiment_figure(exp, here)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=120)
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in exp)
        out[f"report_{safe}.png"] = buf.getvalue()
    return out


# ---------------------------------------------------------------------------------------------- writing
def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def report_markdown(
    runs: Sequence[dict[str, Any]], figure_names: Sequence[str] = (), missing: Sequence[str | Path] = ()
) -> str:
    """``results.md``: the table (:func:`results_table`), the runs it was made from, the sweep points
    without a summary (``missing``) and the figures.

    Example:
        >>> report_markdown([], missing=["sweep/3"]).splitlines()[-1]
        '- sweep/3'
    """
    lines = ["# Results against the thesis (chapter 5)", "", results_table(runs), "", "## Runs", ""]
    for r in runs:
        s = r["summary"]
        if s.get("train_s") is not None:  # over every invocation of a resumed run
            wall = f", {_num(s['train_s'], 4)} s of training"
        elif s.get("wall_s") is not None:
            wall = f", {_num(s['wall_s'], 4)} s (last invocation)"
        else:
            wall = ""
        lines.append(
            f"- `{r['dir']}`: {s.get('experiment')} ({condition(r)}; {s.get('simulations', '?')} "
            f"simulations, seed {s.get('seed', '?')}, backend {s.get('backend', '?')}{wall})"
        )
    if not runs:
        lines.append("- (none: no point wrote a summary.json)")
    if figure_names:
        lines += ["", "## Figures", ""] + [f"![{name}]({name})" for name in figure_names]
    if missing:
        lines += ["", "## Points without a summary (failed or unfinished)", ""] + [f"- {m}" for m in missing]
    return "\n".join(lines) + "\n"


def write_report(
    runs: Sequence[dict[str, Any]], out: str | Path, missing: Sequence[str | Path] = (), plots: bool = True
) -> dict[str, Path]:
    """Write ``results.md``, ``sweep_summary.csv`` and (``plots``) ``report_<experiment>.png`` for
    ``runs`` (:func:`gather`) into ``out`` (created if needed). Everything is built in memory first and
    each file is replaced whole, so a failure leaves no half-written report. Returns ``{name: path}``.

    Example:
        >>> import tempfile
        >>> sorted(write_report([], tempfile.mkdtemp()))
        ['results.md', 'sweep_summary.csv']
    """
    files = figures(runs) if plots else {}
    text = {
        "results.md": report_markdown(runs, list(files), missing),
        "sweep_summary.csv": sweep_csv(runs),
    }
    blobs = {k: v.encode() for k, v in text.items()} | files
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, data in blobs.items():
        _atomic_write(out / name, data)
        written[name] = out / name
    return written


def main(argv: Sequence[str] | None = None) -> str:
    """``python -m torchrl_ratslam.report RUN_OR_SWEEP_DIRS... [--out DIR] [--no-plots]``: write the
    report (:func:`write_report`) and print ``results.md``; returns its text.

    Example:
        >>> main(["/no/such/sweep"])
        Traceback (most recent call last):
        ...
        SystemExit: report: /no/such/sweep: no such file or directory
    """
    ap = argparse.ArgumentParser(
        prog="python -m torchrl_ratslam.report", description="The results report against the thesis."
    )
    ap.add_argument("paths", nargs="+", help="run directories (holding summary.json) or folders above them")
    ap.add_argument("--out", default=".", help="where results.md, sweep_summary.csv, report_*.png go")
    ap.add_argument("--no-plots", action="store_true", help="skip the figures")
    args = ap.parse_args(argv)
    runs = gather(args.paths)
    missing = []
    for p in args.paths:
        if Path(p).is_dir():
            missing += [str(m) for m in find_points(p)[1]]
    try:
        written = write_report(runs, args.out, missing=missing, plots=not args.no_plots)
    except ValueError as e:  # a malformed results.csv: name it, write nothing
        raise SystemExit(f"report: {e}") from e
    md = written["results.md"].read_text()
    print(md)
    return md


if __name__ == "__main__":
    main()
