"""The results report against hand-made run directories: the table rows (and the "no" of an unreproduced
finding), the sweep CSV's columns and values, the figures' curves, the errors on bad input, and the sweep
callback on a sweep with a failed point."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from torchrl_ratslam import report
from torchrl_ratslam.experiments.sweep_summary import SweepSummary, summarize_sweep

HEADER = "arm,simulation,trial,phase,escape_latency,success,reward,known_states\n"
MW = "mean escape latency over the rewarded trials"


def arm(stab, ci, lat_mean, **extra):
    a = {
        "pre_trials": 0,
        "stabilisation_trial": stab,
        "stabilisation_ci": ci,
        "mean_rewarded_latency": {
            "mean": lat_mean,
            "sem": 5.5,
            "ci_low": lat_mean - 11,
            "ci_high": lat_mean + 11,
            "n": 30,
        },
    }
    a.update(extra)
    return a


def make_run(
    d: Path,
    *,
    overrides=None,
    findings=(),
    comparisons=(),
    maze="tolman",
    experiment="latent_vs_direct",
    arms=None,
    rows=None,
) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    summary = {
        "experiment": experiment,
        "maze": maze,
        "doors": False,
        "design": "single_trial",
        "simulations": 30,
        "trials": 50,
        "seed": 0,
        "backend": "numba",
        "wall_s": 512.3,
        "arms": arms
        if arms is not None
        else {"latent": arm(12, [8, 17], 123.4), "direct": arm(31, [25, 38], 240.0)},
        "comparisons": list(comparisons),
        "findings": list(findings),
    }
    (d / "summary.json").write_text(json.dumps(summary))
    if overrides is not None:
        (d / ".hydra").mkdir(exist_ok=True)
        (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if rows is not None:
        (d / "results.csv").write_text(HEADER + "".join(",".join(map(str, r)) + "\n" for r in rows))
    return d


COMPARISON = {
    "a": "latent",
    "b": "direct",
    "quantity": MW,
    "test": "Mann-Whitney U",
    "U": 120.0,
    "p": 0.0004,
    "n_a": 30,
    "n_b": 30,
}
STABILISES = {
    "claim": "latent agents stabilise earlier than direct agents",
    "thesis": "latent ~15, direct ~40 (Tolman)",
    "ours": "latent 12 [8, 17], direct 31 [25, 38]",
    "reproduced": True,
    "note": "",
}
NO_PRE_LEARNING = {
    "claim": "no visible learning in pre-exposure",
    "thesis": "flat",
    "ours": "drops 40 %",
    "reproduced": False,
    "note": "pre-exposure latency falls",
}


def table_lines(runs):
    return [
        line
        for line in report.results_table(runs).splitlines()
        if line.startswith("| ") and "---" not in line
    ]


def test_table_rows_per_finding_with_condition_test_and_reproduced(tmp_path):
    sweep = tmp_path / "sweep"
    make_run(
        sweep / "0",
        overrides=["+experiment=latent_vs_direct", "env=tolman"],
        findings=[STABILISES, NO_PRE_LEARNING],
        comparisons=[COMPARISON],
    )
    runs = report.gather([sweep])
    lines = table_lines(runs)
    assert lines[0] == "| experiment | maze | condition | claim | ours | thesis | test | reproduced | note |"
    assert lines[1] == (
        "| latent_vs_direct | tolman | env=tolman | latent agents stabilise earlier than direct agents "
        "| latent 12 [8, 17], direct 31 [25, 38] | latent ~15, direct ~40 (Tolman) "
        "| Mann-Whitney U = 120, p = 4e-4, n = 30 + 30 | yes |  |"
    )
    # the claim names no comparison's arms: no test; not reproduced: a bold no and a note saying so
    assert lines[2] == (
        "| latent_vs_direct | tolman | env=tolman | no visible learning in pre-exposure | drops 40 % | flat "
        "| — | **no** | not reproduced: pre-exposure latency falls |"
    )
    assert len(lines) == 3


def test_caption_names_n_and_the_statistic(tmp_path):
    runs = report.gather([make_run(tmp_path / "r", findings=[STABILISES], comparisons=[COMPARISON])])
    caption = report.results_table(runs).splitlines()[0]
    assert "mean [95 % CI] over N = 30 simulations" in caption
    assert f"Mann-Whitney U on {MW}" in caption


def test_condition_without_overrides_is_the_arms_and_cells_are_escaped(tmp_path):
    finding = dict(STABILISES, ours="a | b", reproduced=None, comparison=0)
    runs = report.gather(
        [make_run(tmp_path / "r", findings=[finding], comparisons=[dict(COMPARISON, p=0.0312)])]
    )
    row = table_lines(runs)[1]
    assert row.startswith("| latent_vs_direct | tolman | latent, direct | ")
    assert "| a \\| b |" in row  # a pipe in a cell does not split the row
    assert "Mann-Whitney U = 120, p = 0.0312, n = 30 + 30 | n/a |" in row  # the finding's comparison index


def test_run_without_findings_still_has_a_row(tmp_path):
    runs = report.gather([make_run(tmp_path / "r")])
    assert "(no findings recorded)" in table_lines(runs)[1]


def test_sweep_csv_columns_and_values(tmp_path):
    sweep = tmp_path / "sweep"
    greedy = {"mean": 9.1, "sem": 0.8, "n": 30}
    goal = {"mean": 6.5, "sem": 0.5, "of_mean_q": 9}
    make_run(
        sweep / "0",
        overrides=["+experiment=tau", "policy.tau=0.1"],
        comparisons=[COMPARISON],
        arms={
            "latent": arm(12, [8, 17], 123.4, greedy_run=greedy, goal_run=goal),
            "direct": arm(31, [25, 38], 240.0),
        },
    )
    make_run(
        sweep / "1",
        overrides=["+experiment=tau", "policy.tau=1.0"],
        comparisons=[dict(COMPARISON, p=0.5)],
        arms={"latent": arm(5, [4, 7], 80.0)},
    )
    out = tmp_path / "out"
    report.write_report(report.gather([sweep]), out)
    text = (out / "sweep_summary.csv").read_text()
    rows = list(csv.DictReader(text.splitlines()))
    cols = text.splitlines()[0].split(",")
    assert cols == [*report.SWEEP_COLUMNS, "policy.tau", "p_latent_vs_direct"]
    assert [(r["run"], r["arm"], r["policy.tau"]) for r in rows] == [
        (str(sweep / "0"), "latent", "0.1"),
        (str(sweep / "0"), "direct", "0.1"),
        (str(sweep / "1"), "latent", "1.0"),
    ]
    r0, r1, r2 = rows
    assert r0["overrides"] == "+experiment=tau policy.tau=0.1"
    assert (r0["stabilisation_trial"], r0["stabilisation_ci_low"], r0["stabilisation_ci_high"]) == (
        "12",
        "8",
        "17",
    )
    assert float(r0["mean_rewarded_latency"]) == 123.4 and float(r0["mean_rewarded_latency_ci_low"]) == 112.4
    assert (r0["greedy_run_mean"], r0["greedy_run_sem"]) == ("9.1", "0.8")
    assert (r0["goal_run_mean"], r0["goal_run_sem"], r0["goal_run_of_mean_q"]) == ("6.5", "0.5", "9")
    assert r1["greedy_run_mean"] == "" and r1["cosine_to_target_mean"] == ""  # absent: empty
    assert (r0["p_latent_vs_direct"], r1["p_latent_vs_direct"], r2["p_latent_vs_direct"]) == (
        "0.0004",
        "0.0004",
        "0.5",
    )
    assert r2["stabilisation_trial"] == "5" and r2["simulations"] == "30"


def test_figure_curves_from_results_csv(tmp_path):
    # latent: pre-exposure trial -1 and rewarded 0, three simulations; direct: rewarded 0 only, two
    rows = [
        ("latent", s, t, "pre" if t < 0 else "rewarded", lat, 1, 0.0, 5)
        for s, (a, b) in enumerate([(10, 4), (20, 6), (30, 8)])
        for t, lat in ((-1, a), (0, b))
    ]
    rows += [("direct", s, 0, "rewarded", lat, 0, 0.0, 5) for s, lat in enumerate([100, 200])]
    run = report.read_run(make_run(tmp_path / "r", rows=rows))
    curves = report.latency_curves(run)
    lat = curves["latent"]
    assert lat["trial"].tolist() == [-1, 0] and lat["n"] == 3
    assert lat["mean"].tolist() == [20.0, 6.0]
    assert lat["sem"][0] == pytest.approx(10.0 / math.sqrt(3))  # sample std 10, n 3
    assert lat["sem"][1] == pytest.approx(2.0 / math.sqrt(3))
    assert curves["direct"]["mean"].tolist() == [150.0] and curves["direct"]["sem"][0] == pytest.approx(50.0)

    fig = report.experiment_figure("latent_vs_direct", [run])
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["latent (N = 3)", "direct (N = 2)", "reward onset"]
    assert ax.lines[0].get_xdata().tolist() == [-1, 0] and ax.lines[0].get_ydata().tolist() == [20.0, 6.0]
    assert list(ax.lines[2].get_xdata()) == [-0.5, -0.5]  # the reward onset, between trials -1 and 0
    assert ax.get_ylabel() == "escape latency (steps)" and "trial" in ax.get_xlabel()
    assert all(float(t).is_integer() for t in ax.get_xticks())


def test_figure_per_experiment_and_panel_per_maze(tmp_path):
    sweep = tmp_path / "sweep"
    make_run(sweep / "0", overrides=["env=blodgett"], maze="blodgett")
    make_run(sweep / "1", overrides=["env=tolman"], maze="tolman")
    make_run(sweep / "2", overrides=["policy=softmax"], experiment="policies", maze="tolman")
    for d in ("0", "1", "2"):  # curves from summary.json when a run has no results.csv
        s = json.loads((sweep / d / "summary.json").read_text())
        s["arms"]["latent"]["latency"] = {"trial": [0, 1], "mean": [50.0, 20.0], "sem": [2.0, 1.0]}
        (sweep / d / "summary.json").write_text(json.dumps(s))
    out = tmp_path / "out"
    written = report.write_report(report.gather([sweep]), out)
    assert sorted(written) == [
        "report_latent_vs_direct.png",
        "report_policies.png",
        "results.md",
        "sweep_summary.csv",
    ]
    assert (out / "report_policies.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    runs = report.gather([sweep])
    fig = report.experiment_figure("latent_vs_direct", runs[:2])
    assert [a.get_title() for a in fig.axes] == ["latent_vs_direct: blodgett", "latent_vs_direct: tolman"]
    md = (out / "results.md").read_text()
    assert "![report_policies.png](report_policies.png)" in md


def test_missing_path_exits_naming_it_and_writes_nothing(tmp_path):
    good = make_run(tmp_path / "good", findings=[STABILISES])
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match=r"report: .*nope: no such file or directory"):
        report.main([str(good), str(tmp_path / "nope"), "--out", str(out)])
    empty = tmp_path / "empty"
    (empty / "a").mkdir(parents=True)
    with pytest.raises(SystemExit, match=rf"report: {empty}: holds no summary.json"):
        report.main([str(good), str(empty), "--out", str(out)])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text("{not json")
    with pytest.raises(SystemExit, match=r"bad/summary.json: expected a JSON object"):
        report.main([str(bad), "--out", str(out)])
    broken = make_run(tmp_path / "broken", rows=[])
    (broken / "results.csv").write_text("arm,trial\nlatent,0\n")
    with pytest.raises(SystemExit, match=r"broken/results.csv: expected columns"):
        report.main([str(good), str(broken), "--out", str(out)])
    assert not out.exists()


def test_main_prints_and_writes_results_md(tmp_path, capsys):
    good = make_run(tmp_path / "good", findings=[NO_PRE_LEARNING])
    out = tmp_path / "out"
    md = report.main([str(good), "--out", str(out), "--no-plots"])
    assert capsys.readouterr().out.strip() == md.strip() == (out / "results.md").read_text().strip()
    assert "| **no** |" in md and sorted(p.name for p in out.iterdir()) == ["results.md", "sweep_summary.csv"]


def fake_sweep(root: Path) -> Path:
    sweep = root / "sweep"
    for i, tau in enumerate(("0.1", "0.5", "1.0")):
        make_run(
            sweep / str(i),
            overrides=["+experiment=tau", f"policy.tau={tau}"],
            experiment="tau",
            findings=[STABILISES],
            comparisons=[COMPARISON],
        )
    (sweep / "1" / "summary.json").unlink()  # point 1 failed before writing its summary
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    return sweep


def test_callback_on_a_sweep_with_a_failed_point(tmp_path):
    from omegaconf import OmegaConf

    sweep = fake_sweep(tmp_path)
    cfg = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}})
    cb = SweepSummary(plots=False)
    cb.on_multirun_start(config=cfg)
    cb.on_multirun_end(config=cfg)
    assert cb.last["runs"] == [str(sweep / "0"), str(sweep / "2")]
    assert cb.last["missing"] == [str(sweep / "1")]
    md = (sweep / "results.md").read_text()
    assert "| tau | tolman | policy.tau=0.1 |" in md and "| tau | tolman | policy.tau=1.0 |" in md
    assert "policy.tau=0.5" not in md.split("## Points without a summary")[0]
    assert md.split("## Points without a summary (failed or unfinished)")[1].split() == [
        "-",
        str(sweep / "1"),
    ]
    rows = list(csv.DictReader((sweep / "sweep_summary.csv").read_text().splitlines()))
    assert [r["policy.tau"] for r in rows] == ["0.1", "0.1", "1.0", "1.0"]
    cb._at_exit()  # on_multirun_end ran: nothing left to do at exit
    assert cb.last["runs"] == [str(sweep / "0"), str(sweep / "2")]


def test_callback_never_raises(tmp_path):
    sweep = fake_sweep(tmp_path)
    (sweep / "2" / "summary.json").write_text("[1, 2]")  # unreadable summary: reported, not raised
    (sweep / "0" / "results.csv").write_text("garbage\n")  # bad results.csv: table still written, no figure
    done = summarize_sweep(sweep)
    assert "error" not in done and done["runs"] == [str(sweep / "0")]
    assert done["missing"][0] == str(sweep / "1") and done["missing"][1].startswith(str(sweep / "2"))
    assert sorted(done["written"]) == ["results.md", "sweep_summary.csv"]
    assert "error" in summarize_sweep(tmp_path / "no_such_sweep")
    empty = tmp_path / "all_failed"
    (empty / "0" / ".hydra").mkdir(parents=True)
    done = summarize_sweep(empty)
    assert done["runs"] == [] and done["missing"] == [str(empty / "0")]
    assert "no point wrote a summary.json" in (empty / "results.md").read_text()


def test_legend_names_the_point_when_a_panel_has_several(tmp_path):
    latency = {"trial": [0, 1], "mean": [50.0, 20.0], "sem": [2.0, 1.0]}
    arms = {"latent": dict(arm(1, [1, 1], 35.0), latency=latency)}
    make_run(
        tmp_path / "sweep" / "0", overrides=["+experiment=latent_vs_direct", "policy.tau=0.1"], arms=arms
    )
    make_run(
        tmp_path / "sweep" / "1", overrides=["+experiment=latent_vs_direct", "policy.tau=1.0"], arms=arms
    )
    make_run(tmp_path / "plain_run", arms=arms)  # no overrides: named by its directory
    fig = report.experiment_figure(
        "latent_vs_direct", report.gather([tmp_path / "sweep", tmp_path / "plain_run"])
    )
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == [
        "policy.tau=0.1 · latent (N = 30)",
        "policy.tau=1.0 · latent (N = 30)",
        "plain_run · latent (N = 30)",
        "reward onset",
    ]


def test_committed_results_are_the_report_of_the_committed_runs(monkeypatch):
    """docs/results/results.md (whose numbers the README quotes) is exactly what the report writes for the
    runs kept in docs/results/runs, and every one of them is a 30-simulation run."""
    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    runs = report.gather(["docs/results/runs"])
    assert len(runs) >= 8 and {r["summary"]["simulations"] for r in runs} == {30}
    figures = sorted(p.name for p in (root / "docs" / "results").glob("report_*.png"))
    text = report.report_markdown(runs, figures, [])
    assert text == (root / "docs" / "results" / "results.md").read_text()
