"""Findings across sweep points (tau, doors, policies): hand-made results.csv files whose per-simulation
values make each thesis claim hold or fail, checked against Mann-Whitney U computed independently (scipy)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from torchrl_ratslam.experiments.sweep_findings import per_simulation, sweep_findings
from torchrl_ratslam.report import gather, results_table

HEADER = "arm,simulation,trial,phase,escape_latency,success,reward,known_states\n"


def _run(tmp_path, name, summary, arms):
    """A run directory: ``arms`` maps an arm to per-simulation ``(pre latencies, rewarded latencies, known)``
    lists; every trial of a simulation gets the same latency, ``known`` states from the first rewarded
    trial given by ``known`` (None: never all)."""
    d = tmp_path / name
    d.mkdir()
    rows = []
    for arm, sims in arms.items():
        for s, (pre, rew, known_at) in enumerate(sims):
            for t in range(-len(pre), 0):
                rows.append(f"{arm},{s},{t},pre,{pre[t]},0,0.0,20")
            for t, lat in enumerate(rew):
                k = 20 if known_at is not None and t >= known_at else 19
                rows.append(f"{arm},{s},{t},rewarded,{lat},1,0.0,{k}")
    (d / "results.csv").write_text(HEADER + "\n".join(rows) + "\n")
    n = len(next(iter(arms.values())))
    base = {"maze": "blodgett", "policy": "epsilon_greedy", "doors": False, "trials": 4, "num_cells": 20,
            "simulations": n, "arms": {a: {} for a in arms}, "findings": []}  # fmt: skip
    (d / "summary.json").write_text(json.dumps(base | summary))
    return d


def _sims(level, n=8, pre=(), known_at=1, spread=1.0):
    return [(list(pre), [level + spread * s] * 4, known_at) for s in range(n)]


def test_per_simulation_means_and_all_known_trial(tmp_path):
    d = _run(tmp_path, "a", {"experiment": "latent_vs_direct"},
             {"latent": [([400, 300], [10, 20, 30, 40], 2), ([500, 500], [5, 5, 5, 5], None)]})  # fmt: skip
    v = per_simulation(gather([d])[0])["latent"]
    assert v["rewarded"].tolist() == [25.0, 5.0] and v["pre"].tolist() == [350.0, 500.0]
    assert v["all_known"].tolist() == [2.0, 4.0]  # never: counted as the trial count


def test_tau_claims_follow_the_thesis_per_maze(tmp_path):
    slow, fast, fast2 = _sims(100, known_at=3), _sims(20, known_at=0), _sims(21, known_at=0)
    dirs = [_run(tmp_path, f"t{t}", {"experiment": "rewarded_tau", "tau": t}, {"direct": sims})
            for t, sims in ((0.1, slow), (0.5, fast), (1.0, fast2))]  # fmt: skip
    rows = sweep_findings(gather(dirs))
    by = {f["claim"]: f for f in rows}
    slower = by["tau 0.1 escapes more slowly than tau 0.5"]
    x, y = [100 + s for s in range(8)], [20 + s for s in range(8)]
    assert slower["reproduced"] and slower["test"]["p"] == pytest.approx(mannwhitneyu(x, y).pvalue)
    assert slower["test"]["U"] == 64.0 and slower["test"]["n_a"] == 8
    assert by["tau 0.5 and tau 1.0 learn alike"]["reproduced"]  # shifted by 1 of 7: p well above 0.05
    assert by["lower tau knows every state later"]["reproduced"]
    known = by["lower tau knows every state later"]
    assert "tau 0.1 3.0 [3.0, 3.0] vs tau 1.0 0.0 [0.0, 0.0]" in known["ours"]


def test_tau_on_tolman_expects_every_step_slower(tmp_path):
    tolman = {"experiment": "rewarded_tau", "maze": "tolman", "num_cells": 43}
    dirs = [_run(tmp_path, f"t{t}", tolman | {"tau": t}, {"direct": _sims(level)})
            for t, level in ((0.5, 50), (1.0, 50))]  # fmt: skip
    (row,) = [f for f in sweep_findings(gather(dirs)) if "escapes" in f["claim"]]
    assert row["claim"] == "tau 0.5 escapes more slowly than tau 1.0" and row["reproduced"] is False


def test_doors_against_the_no_doors_run_per_arm(tmp_path):
    plain = _run(tmp_path, "plain", {"experiment": "latent_vs_direct"},
                 {"latent": _sims(50), "direct": _sims(80)})  # fmt: skip
    doors = _run(tmp_path, "doors", {"experiment": "doors", "doors": True},
                 {"latent": _sims(20), "direct": _sims(81)})  # fmt: skip
    rows = {f["condition"]: f for f in sweep_findings(gather([plain, doors]))}
    assert rows["doors vs no doors (latent)"]["reproduced"] is True
    assert rows["doors vs no doors (direct)"]["reproduced"] is False  # no faster with doors
    other = _run(tmp_path, "softmax", {"experiment": "latent_vs_direct", "policy": "softmax"},
                 {"latent": _sims(50)})  # fmt: skip
    assert sweep_findings(gather([other, doors])) == []  # no reference run with the same policy


def test_policy_claims(tmp_path):
    eps = _run(tmp_path, "eps", {"experiment": "policies"},
               {"latent": _sims(20, pre=[400, 400]), "direct": _sims(60)})  # fmt: skip
    soft = _run(tmp_path, "soft", {"experiment": "policies", "policy": "softmax"},
                {"latent": _sims(40, pre=[200, 200]), "direct": _sims(30)})  # fmt: skip
    rows = {f["claim"]: f["reproduced"] for f in sweep_findings(gather([eps, soft]))}
    assert rows == {
        "in pre-exposure, softmax reaches the goal sooner than epsilon-greedy": True,
        "direct softmax agents beat direct epsilon-greedy": True,
        "latent epsilon-greedy agents escape faster than latent softmax agents": True,
    }


def test_policies_without_an_epsilon_greedy_point_use_the_identical_latent_vs_direct_run(tmp_path):
    """The chapter-5 suite runs epsilon-greedy once, as latent_vs_direct: that run stands in for the
    policies sweep's epsilon-greedy point when it ran the same arms, simulations, trials and seed, and
    only then."""
    soft = _run(tmp_path, "soft", {"experiment": "policies", "policy": "softmax", "seed": 0},
                {"latent": _sims(40, pre=[200, 200]), "direct": _sims(30)})  # fmt: skip
    ref = _run(tmp_path, "latent_vs_direct-blodgett", {"experiment": "latent_vs_direct", "seed": 0},
               {"latent": _sims(20, pre=[400, 400]), "direct": _sims(60)})  # fmt: skip
    rows = [f for f in sweep_findings(gather([soft, ref])) if f["experiment"] == "policies"]
    assert len(rows) == 3 and all(f["reproduced"] for f in rows)
    assert all("identical latent_vs_direct run (latent_vs_direct-blodgett)" in f["note"] for f in rows)
    pre = next(f for f in rows if "pre-exposure" in f["claim"])
    x, y = [200.0] * 8, [400.0] * 8  # softmax's and epsilon-greedy's mean pre-exposure latencies
    assert pre["test"]["p"] == pytest.approx(mannwhitneyu(x, y).pvalue)
    table = results_table(gather([soft, ref]))
    assert "| yes | epsilon-greedy: the identical latent_vs_direct run (latent_vs_direct-blodgett) |" in table
    for i, other in enumerate(({"seed": 1}, {"trials": 5}, {"policy": "softmax"})):  # another config: none
        d = _run(tmp_path, f"ref{i}", {"experiment": "latent_vs_direct", "seed": 0} | other,
                 {"latent": _sims(20, pre=[400, 400]), "direct": _sims(60)})  # fmt: skip
        assert [f for f in sweep_findings(gather([soft, d])) if f["experiment"] == "policies"] == []
    one_arm = _run(tmp_path, "one_arm", {"experiment": "latent_vs_direct", "seed": 0}, {"latent": _sims(20)})
    assert [f for f in sweep_findings(gather([soft, one_arm])) if f["experiment"] == "policies"] == []


def test_report_table_has_the_sweep_rows_and_runs_without_results_are_left_out(tmp_path):
    dirs = [_run(tmp_path, f"t{t}", {"experiment": "rewarded_tau", "tau": t}, {"direct": _sims(lv)})
            for t, lv in ((0.1, 90), (0.5, 20))]  # fmt: skip
    table = results_table(gather(dirs))
    assert "| rewarded_tau | blodgett | tau 0.1 vs 0.5 | tau 0.1 escapes more slowly than tau 0.5 |" in table
    (dirs[0] / "results.csv").unlink()
    assert sweep_findings(gather(dirs)) == []


def test_malformed_results_name_the_file(tmp_path):
    d = _run(tmp_path, "bad", {"experiment": "rewarded_tau", "tau": 0.1}, {"direct": _sims(10)})
    (d / "results.csv").write_text(HEADER + "direct,0,x,rewarded,10,1,0.0,20\n")
    with pytest.raises(ValueError, match="results.csv: simulation, trial"):
        per_simulation(gather([d])[0])
    ok = _run(tmp_path, "ok", {"experiment": "doors"}, {"latent": _sims(5)})
    assert np.isfinite(per_simulation(gather([ok])[0])["latent"]["rewarded"]).all()
