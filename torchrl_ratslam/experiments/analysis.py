"""What a finished experiment run reports: per-arm statistics over simulations, the thesis's SR analyses,
the comparisons with their tests, and the findings set next to the thesis's (``summary.json``).

Definitions (docs/experiments.md):

* **escape latency** per trial: steps to the goal, or the step limit;
* **stabilisation trial**: :func:`~torchrl_ratslam.experiments.stats.stabilisation_trial` of the mean
  rewarded-trial curve, with its bootstrap interval over simulations;
* **mean rewarded latency** of a simulation: its mean escape latency over the rewarded trials; two arms
  are compared with a two-sided Mann-Whitney U test on it;
* **all states known**: the first trial (from the reward onset) at whose end the map holds every state;
* **goal run** (thesis Fig. 39, "the longest optimal action sequence associated with the optimal path"):
  the Q-values the SR gives for the true reward (``q_true``) at the reward onset; the longest stretch of
  the optimal path, ending at the goal, along which every greedy move is the path's move
  (:func:`goal_run`), per simulation and on the Q map averaged over the arm's simulations (the thesis's
  one map, Fig. 38);
* **greedy run from the start**: the same greedy moves from the start state, counted up to the first move
  that is not one step closer (:func:`greedy_run`);
* **cosine similarity to the target** (Fig. 37): per state, the cosine between an agent's SR row at the
  reward onset and the target arm's mean SR row after its last trial, averaged over the states.

Example:
    >>> import numpy as np
    >>> nxt = np.array([[1, 0, 0, 0], [2, 1, 0, 1], [2, 2, 1, 2]])   # a corridor 0 - 1 - 2, goal 2
    >>> dist = goal_distances(nxt, [2])
    >>> dist.tolist(), greedy_run(np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]), nxt, dist, start=0)
    ([2, 1, 0], 2)
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from torchrl_ratslam.envs.exploration import goal_distances
from torchrl_ratslam.experiments import stats
from torchrl_ratslam.experiments.protocol import ExperimentSpec
from torchrl_ratslam.experiments.thesis import THESIS

__all__ = [
    "goal_run",
    "goal_run_path",
    "greedy_run",
    "optimal_path",
    "node_cells",
    "summarize_run",
    "cosine_to_target",
]


def greedy_run(q_cells: np.ndarray, next_cell: np.ndarray, dist: np.ndarray, start: int) -> int:
    """Moves along a shortest path to the goal made by following ``argmax_a q_cells[c]`` (``(n, A)``,
    per cell; a NaN row ends the run) from ``start``, up to the first move that is not on one."""
    c, run = int(start), 0
    while dist[c] > 0:
        q = q_cells[c]
        if not np.all(np.isfinite(q)):
            break
        a = int(np.argmax(q))
        nxt = int(next_cell[c, a])
        if nxt == c or dist[nxt] != dist[c] - 1:
            break
        run += 1
        c = nxt
    return run


def optimal_path(next_cell: np.ndarray, dist: np.ndarray, start: int) -> list[int]:
    """The cells of a shortest path from ``start`` to the goal (each move the first action that gets one
    step closer; in the thesis's T-mazes the only one), ``start`` first; ``[start]`` when no goal is
    reachable."""
    path, c = [int(start)], int(start)
    while dist[c] > 0:
        c = next(int(d) for d in next_cell[c] if dist[int(d)] == dist[c] - 1)
        path.append(c)
    return path


def goal_run_path(q_cells: np.ndarray, next_cell: np.ndarray, dist: np.ndarray, start: int) -> list[int]:
    """The cells of the longest sequence of greedy moves (``argmax_a q_cells[c]``, ``(n, A)`` per cell; a
    NaN row makes no move) along the optimal path from ``start`` that reaches the goal, every move one step
    closer to it (``dist``: moves to the goal, -1 unreachable): from its first cell to the goal; ``[]``
    when not even the last move into the goal is greedy."""
    path = optimal_path(next_cell, dist, start)
    tail = [path[-1]]  # the goal; walk back while the greedy move of the previous cell is the path's move
    for c, nxt in zip(path[-2::-1], path[:0:-1], strict=True):
        q = q_cells[c]
        if not np.all(np.isfinite(q)) or int(next_cell[c, int(np.argmax(q))]) != nxt:
            break
        tail.append(c)
    return tail[::-1] if len(tail) > 1 else []


def goal_run(q_cells: np.ndarray, next_cell: np.ndarray, dist: np.ndarray, start: int) -> int:
    """The moves of :func:`goal_run_path`: the longest sequence of greedy moves along the optimal path that
    reaches the goal (thesis Fig. 39, "the longest optimal action sequence associated with the optimal
    path"); 0 when not even the last move into the goal is greedy.

    Example:
        >>> nxt = np.array([[1, 0, 0, 0], [2, 0, 1, 1], [3, 1, 2, 2], [3, 2, 3, 3]])   # a corridor 0-1-2-3
        >>> dist = goal_distances(nxt, [3])
        >>> q = np.array([[0, 1.0, 0, 0], [1.0, 0, 0, 0], [1.0, 0, 0, 0], [0, 0, 0, 0]])  # cell 0 turns back
        >>> goal_run(q, nxt, dist, 0), goal_run_path(q, nxt, dist, 0), greedy_run(q, nxt, dist, start=0)
        (2, [1, 2, 3], 0)
    """
    return max(len(goal_run_path(q_cells, next_cell, dist, start)) - 1, 0)


def node_cells(visits: torch.Tensor) -> torch.Tensor:
    """``(B, nodes)`` the cell each node was most often at (-1: never occupied), from ``visits (B, nodes,
    cells)``."""
    cell = visits.argmax(-1)
    return torch.where(visits.sum(-1) > 0, cell, torch.full_like(cell, -1))


def _per_cell(values: torch.Tensor, cells_of_nodes: torch.Tensor, num_cells: int) -> np.ndarray:
    """``values (nodes, ...)`` of one stream moved to its cells ``(num_cells, ...)`` (NaN: no node); a
    cell with several nodes takes the most visited one's (the first node mapped there)."""
    out = np.full((num_cells, *values.shape[1:]), np.nan)
    v = values.double().numpy()
    for node in range(min(len(cells_of_nodes), v.shape[0]) - 1, -1, -1):  # lowest node index wins
        c = int(cells_of_nodes[node])
        if c >= 0:
            out[c] = v[node]
    return out


def cosine_to_target(sr: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per state, the cosine similarity of ``sr (n, n)`` rows with ``target (n, n)`` rows (NaN for an
    all-zero or missing row)."""
    num = np.nansum(sr * target, axis=1)
    den = np.sqrt(np.nansum(sr * sr, axis=1) * np.nansum(target * target, axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _summary(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "sem": None, "ci_low": None, "ci_high": None, "n": 0}
    s = stats.summarize(v)
    return {k: (None if not np.isfinite(x) else float(x)) for k, x in s._asdict().items() if k != "n"} | {
        "n": int(s.n)
    }


def _curve(values: np.ndarray, trials: np.ndarray) -> dict:
    c = stats.curve_summary(values)
    return {"trial": trials.tolist()} | {
        k: [None if not np.isfinite(x) else round(float(x), 4) for x in c[k]]
        for k in ("mean", "sem", "ci_low", "ci_high")
    }


def _fmt(s: dict) -> str:
    """``mean [ci_low, ci_high]`` of a summary dict (``n/a`` without values, the mean alone for n = 1)."""
    if s.get("mean") is None:
        return "n/a"
    if s.get("ci_low") is None:
        return f"{s['mean']:.1f}"
    return f"{s['mean']:.1f} [{s['ci_low']:.1f}, {s['ci_high']:.1f}]"


def summarize_run(spec: ExperimentSpec, tables: dict[str, torch.Tensor], maze: dict, info: dict) -> dict:
    """The ``summary.json`` dict of a finished run.

    ``tables``: ``lat``, ``success``, ``known`` ``(rows, B)``, ``visits (B, nodes, cells)`` and the
    snapshots ``sr``, ``q``, ``q_true`` ``(K, B, ...)`` (those the agent has). ``maze``: ``next_cell (n, A)``,
    ``goals``, ``start`` (cell), ``num_cells``. ``info``: the run's descriptive keys (experiment, maze,
    policy, ...), copied to the top of the summary.
    """
    rows, max_pre = spec.rows, spec.max_pre
    lat = tables["lat"].double().numpy()
    succ = tables["success"].double().numpy()
    known = tables["known"].numpy()
    arms: dict[str, dict] = {}
    rewarded = np.arange(max_pre, rows)
    dist = goal_distances(maze["next_cell"], maze["goals"])
    cells = node_cells(tables["visits"])
    snaps = list(spec.snapshot_trials)
    k_onset = snaps.index(0) if 0 in snaps else None
    k_end = snaps.index(spec.trials) if spec.trials in snaps else None
    num_cells = int(maze["num_cells"])
    target = None
    if spec.target_arm is not None and k_end is not None and "sr" in tables:
        sl = spec.streams_of(spec.target_arm)
        rows_t = [_per_cell(tables["sr"][k_end, b], cells[b], num_cells) for b in range(sl.start, sl.stop)]
        # columns too: node -> cell for the successor states
        rows_t = [
            _cols_to_cells(r, cells[b], num_cells)
            for r, b in zip(rows_t, range(sl.start, sl.stop), strict=True)
        ]
        target = np.nanmean(np.stack(rows_t), axis=0)
    for arm in spec.arms:
        sl = spec.streams_of(arm.name)
        a_lat, a_succ = lat[rewarded, sl].T, succ[rewarded, sl].T  # (S, trials)
        entry: dict = {"pre_trials": arm.pre_trials, "pre_design": arm.pre_design}
        entry["latency"] = _curve(a_lat, rewarded - max_pre)
        if arm.pre_trials:
            pre = np.arange(max_pre - arm.pre_trials, max_pre)
            entry["pre_latency"] = _curve(lat[pre, sl].T, pre - max_pre)
            entry["pre_success"] = {
                "trial": (pre - max_pre).tolist(),
                "mean": succ[pre, sl].mean(1).round(4).tolist(),
            }
        entry["success"] = {"trial": (rewarded - max_pre).tolist(), "mean": a_succ.mean(0).round(4).tolist()}
        tail = min(10, spec.trials)
        trial, lo, hi = stats.stabilisation_ci(a_lat, tail=tail, seed=0)
        entry["stabilisation_trial"] = int(trial)
        entry["stabilisation_ci"] = [float(lo), float(hi)]
        entry["mean_rewarded_latency"] = _summary(a_lat.mean(1))
        entry["final_success_rate"] = _summary(a_succ[:, -tail:].mean(1))
        # the first rewarded trial at whose end every state is known (from the reward onset on)
        all_known = known[rewarded, sl] >= num_cells  # (trials, S)
        first = [int(np.argmax(col)) if col.any() else None for col in all_known.T]
        got = [f for f in first if f is not None]
        entry["all_states_known_trial"] = {
            "mean": float(np.mean(got)) if got else None,
            "never": first.count(None),
        }
        if k_onset is not None and "q_true" in tables:
            runs, to_goal, maps = [], [], []
            for b in range(sl.start, sl.stop):
                qc = _per_cell(tables["q_true"][k_onset, b], cells[b], num_cells)
                runs.append(greedy_run(qc, maze["next_cell"], dist, int(maze["start"])))
                to_goal.append(goal_run(qc, maze["next_cell"], dist, int(maze["start"])))
                maps.append(qc)
            entry["greedy_run"] = _summary(runs) | {"values": runs}
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # a cell no simulation mapped: NaN row
                mean_q = np.nanmean(np.stack(maps), axis=0)
            entry["goal_run"] = _summary(to_goal) | {
                "values": to_goal,
                "of_mean_q": goal_run(mean_q, maze["next_cell"], dist, int(maze["start"])),
            }
        if target is not None and k_onset is not None and arm.name != spec.target_arm:
            cos, per_state = [], []
            for b in range(sl.start, sl.stop):
                sr = _cols_to_cells(
                    _per_cell(tables["sr"][k_onset, b], cells[b], num_cells), cells[b], num_cells
                )
                c = cosine_to_target(sr, target)
                per_state.append(c)
                cos.append(float(np.nanmean(c)) if np.isfinite(c).any() else np.nan)
            entry["cosine_to_target"] = _summary(cos) | {"values": cos}
            entry["cosine_per_state"] = np.nanmean(np.stack(per_state), axis=0).round(4).tolist()
        arms[arm.name] = entry
    comparisons = []
    names = [a.name for a in spec.arms]
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            a, b = names[i], names[j]
            x = lat[rewarded, spec.streams_of(a)].mean(0)
            y = lat[rewarded, spec.streams_of(b)].mean(0)
            t = stats.mann_whitney(x, y)
            comparisons.append(
                {
                    "a": a,
                    "b": b,
                    "quantity": "mean escape latency over the rewarded trials",
                    "test": "Mann-Whitney U",
                    "U": t.statistic,
                    "p": t.p_value,
                    "n_a": t.n_a,
                    "n_b": t.n_b,
                }
            )
            for key in ("goal_run", "greedy_run", "cosine_to_target"):
                va, vb = arms[a].get(key, {}).get("values"), arms[b].get(key, {}).get("values")
                if va and vb and np.isfinite(va).all() and np.isfinite(vb).all():
                    t = stats.mann_whitney(va, vb)
                    comparisons.append(
                        {
                            "a": a,
                            "b": b,
                            "quantity": key.replace("_", " "),
                            "test": "Mann-Whitney U",
                            "U": t.statistic,
                            "p": t.p_value,
                            "n_a": t.n_a,
                            "n_b": t.n_b,
                        }
                    )
    summary = dict(info) | {"arms": arms, "comparisons": comparisons}
    summary["findings"] = _findings(spec, summary, str(info.get("maze", "")))
    return summary


def _known_mean(entry: dict) -> str:
    """The mean trial at which all states were known, to one decimal ('none' when no simulation did)."""
    return "none" if entry["mean"] is None else f"{entry['mean']:.1f}"


def _cols_to_cells(rows_by_cell: np.ndarray, cells_of_nodes: torch.Tensor, num_cells: int) -> np.ndarray:
    """An SR ``(cells, nodes)`` (rows already per cell) with its successor columns moved to cells too."""
    return _per_cell(torch.from_numpy(np.nan_to_num(rows_by_cell.T, nan=0.0)), cells_of_nodes, num_cells).T


def _p(comparisons, a, b, quantity="mean escape latency over the rewarded trials"):
    for c in comparisons:
        if {c["a"], c["b"]} == {a, b} and c["quantity"] == quantity:
            return c
    return None


def _significant(comparisons, a, b, quantity) -> bool:
    """The comparison of ``a`` and ``b`` on ``quantity`` exists and gives p < 0.05."""
    c = _p(comparisons, a, b, quantity)
    return c is not None and c["p"] < 0.05


def _index(comparisons, a, b, quantity="mean escape latency over the rewarded trials") -> int | None:
    """Index of the comparison of ``a`` and ``b`` on ``quantity`` (a finding's ``comparison``)."""
    c = _p(comparisons, a, b, quantity)
    return None if c is None else comparisons.index(c)


def _findings(spec: ExperimentSpec, summary: dict, maze: str) -> list[dict]:
    """The thesis's claims for this experiment, each with our numbers and whether they agree."""
    arms, comps = summary["arms"], summary["comparisons"]
    thesis = THESIS.get(spec.name, {}).get(maze, {})
    out = []

    def stab(arm):
        e = arms[arm]
        lo, hi = e["stabilisation_ci"]
        return f"{arm} {e['stabilisation_trial']} [{lo:.0f}, {hi:.0f}]"

    if {"latent", "direct"} <= set(arms):
        c = _p(comps, "latent", "direct")
        lat_l, lat_d = arms["latent"]["mean_rewarded_latency"], arms["direct"]["mean_rewarded_latency"]
        ok = c is not None and c["p"] < 0.05 and (lat_l["mean"] or 0) < (lat_d["mean"] or 0)
        t = thesis.get("stabilisation")
        out.append(
            {
                "claim": "latent agents escape faster than direct agents over the rewarded trials",
                "thesis": "latent below direct"
                + (f" (stabilise near {t['latent']} vs {t['direct']})" if t else ""),
                "ours": f"mean latency latent {_fmt(lat_l)} vs direct {_fmt(lat_d)} steps",
                "reproduced": bool(ok),
                "note": "",
                "comparison": _index(comps, "latent", "direct"),
            }
        )
        earlier = arms["latent"]["stabilisation_trial"] < arms["direct"]["stabilisation_trial"]
        out.append(
            {
                "claim": "latent agents stabilise earlier than direct agents",
                "thesis": f"latent ~{t['latent']}, direct ~{t['direct']}" if t else "latent earlier",
                "ours": f"{stab('latent')}, {stab('direct')}",
                "reproduced": bool(earlier),
                "note": "",
                "comparison": _index(comps, "latent", "direct"),
            }
        )
        pre = arms["latent"].get("pre_latency")
        # the thesis claims no pre-exposure learning for epsilon-greedy latent agents (5.3, 5.5 doors); of
        # softmax and inhibition-greedy it only says that they reach the goal sooner (a sweep finding)
        claimed = spec.name != "policies" or summary.get("policy") == "epsilon_greedy"
        if pre and len(pre["mean"]) >= 20 and claimed:
            first, last = float(np.mean(pre["mean"][:10])), float(np.mean(pre["mean"][-10:]))
            flat = abs(last - first) <= 0.1 * max(first, 1.0)
            out.append(
                {
                    "claim": "no visible learning during pre-exposure",
                    "thesis": "latency and success rate do not improve before the reward",
                    "ours": f"pre-exposure latency, first 10 trials {first:.0f}, last 10 {last:.0f} steps",
                    "reproduced": bool(flat),
                    "note": "",
                }
            )
    if {"latent_st", "latent_tf"} <= set(arms):
        g = thesis.get("greedy_run", {})
        gs, gt = arms["latent_st"].get("goal_run"), arms["latent_tf"].get("goal_run")
        if gs and gt:
            c = _p(comps, "latent_st", "latent_tf", "goal run")
            longer = c is not None and c["p"] < 0.05 and (gs["mean"] or 0) > (gt["mean"] or 0)
            map_longer = gs["of_mean_q"] > gt["of_mean_q"]
            note = ""
            if map_longer != longer:  # the one-map reading (the thesis's figure) disagrees with the test
                note = f"on the mean Q map ST is {'' if map_longer else 'not '}longer: {gs['of_mean_q']} vs "
                note += f"{gt['of_mean_q']} moves"
            out.append(
                {
                    "claim": "the greedy sequence that reaches the goal is longer after single-trial than "
                    "time-fixed pre-exposure (Fig. 39)",
                    "thesis": f"{g.get('latent_st', '?')} vs {g.get('latent_tf', '?')} moves",
                    "ours": f"per simulation {_fmt(gs)} vs {_fmt(gt)} moves; mean Q map {gs['of_mean_q']} vs "
                    f"{gt['of_mean_q']}",
                    "reproduced": bool(longer),
                    "note": note,
                    "comparison": _index(comps, "latent_st", "latent_tf", "goal run"),
                }
            )
        cs, ct = arms["latent_st"].get("cosine_to_target"), arms["latent_tf"].get("cosine_to_target")
        if cs and ct:
            out.append(
                {
                    "claim": "single-trial SR rows are closer to the target SR than time-fixed ones",
                    "thesis": "higher cosine similarity for ST (Fig. 37)",
                    "ours": f"{cs['mean']:.3f} vs {ct['mean']:.3f}",
                    "reproduced": _significant(comps, "latent_st", "latent_tf", "cosine to target")
                    and bool((cs["mean"] or 0) > (ct["mean"] or 0)),
                    "note": "",
                    "comparison": _index(comps, "latent_st", "latent_tf", "cosine to target"),
                }
            )
        c = _p(comps, "latent_st", "latent_tf")
        if c is not None:
            st, tf = arms["latent_st"]["mean_rewarded_latency"], arms["latent_tf"]["mean_rewarded_latency"]
            out.append(
                {
                    "claim": "single-trial pre-exposure learns faster than time-fixed",
                    "thesis": "ST drops and stabilises faster",
                    "ours": f"mean latency ST {_fmt(st)} vs TF {_fmt(tf)} steps",
                    "reproduced": c["p"] < 0.05 and bool((st["mean"] or 0) < (tf["mean"] or 0)),
                    "note": "",
                    "comparison": _index(comps, "latent_st", "latent_tf"),
                }
            )
    if spec.name == "rewarded_tau":
        for name, e in arms.items():
            known = e["all_states_known_trial"]
            out.append(
                {
                    "claim": f"{name}: escape latency falls with training",
                    "thesis": thesis.get("claim", ""),
                    "ours": f"stabilises at {stab(name)}; all states known at trial "
                    f"{_known_mean(known)} ({known['never']} never)",
                    "reproduced": bool(e["latency"]["mean"][-1] < e["latency"]["mean"][0]),
                    "note": "",
                }
            )
    return out
