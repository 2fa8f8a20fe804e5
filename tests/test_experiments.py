"""The chapter-5 experiments: configs, validation, the analyses against hand-worked cases, a whole small
run with its outputs, and crash safety (kill -9, then the same command again)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.errors import HydraException
from scipy.stats import mannwhitneyu

from torchrl_ratslam.__main__ import with_default_experiment
from torchrl_ratslam.experiments.analysis import (
    cosine_to_target,
    goal_run,
    goal_run_path,
    greedy_run,
    summarize_run,
)
from torchrl_ratslam.experiments.protocol import EXPERIMENTS, Arm, ExperimentSpec, experiment_spec
from torchrl_ratslam.train import compose_config, run

DRIVER = Path(__file__).with_name("kill_driver.py")
SMALL = [
    "+experiment=latent_vs_direct",
    "env=open_field",
    "env.frames_per_step=2",
    "env.height=16",
    "env.width=64",
    "env.goal_cells=[10]",
    "max_steps=15",
    "simulations=2",
    "trials=3",
    "experiment.arms=[{name:latent,pre_trials:2},{name:direct}]",
    "experiment.snapshot_trials=[-2,0,3]",
    "checkpoint_every=1",
    "policy.epsilon=0.5",
    "progress=false",
]


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes_with_the_thesis_defaults(name):
    cfg = compose_config([f"+experiment={name}"])
    spec = experiment_spec(cfg)
    assert spec.name == name and spec.simulations == 30 and spec.trials == 50
    assert cfg.env.layout == "tolman" and cfg.resume == "auto"
    pre = {a.name: a.pre_trials for a in spec.arms}
    expected = {
        "rewarded_tau": {"direct": 0},
        "latent_vs_direct": {"latent": 50, "direct": 0},
        "doors": {"latent": 50, "direct": 0},
        "policies": {"latent": 50, "direct": 0},
        "single_vs_timefixed": {"latent_st": 50, "latent_tf": 50, "direct": 0},
    }[name]
    assert pre == expected
    assert bool(cfg.premap) == (name != "rewarded_tau")
    assert bool(cfg.env.doors) == (name == "doors")
    # the command line wins over the experiment's own choices
    cfg = compose_config([f"+experiment={name}", "env=blodgett", "policy=softmax", "simulations=3"])
    assert (cfg.env.layout, cfg.policy.name, cfg.simulations, cfg.env.max_steps) == (
        "blodgett",
        "softmax",
        3,
        500,
    )
    assert experiment_spec(cfg).tf_starts == (0, 8, 14, 19)


def test_main_job_defaults_to_latent_vs_direct():
    assert with_default_experiment([]) == ["+experiment=latent_vs_direct"]
    assert with_default_experiment(["+experiment=doors", "env=blodgett"]) == [
        "+experiment=doors",
        "env=blodgett",
    ]


def test_unknown_experiment_fails_before_any_work_naming_the_choices():
    with pytest.raises(HydraException) as e:
        compose_config(["+experiment=nope"])
    msg = str(e.value)
    assert "experiment/nope" in msg and all(n in msg for n in EXPERIMENTS)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("experiment.name=other", r"experiment\.name='other': expected one of"),
        ("experiment.arms=[{name:latent,pre_trials:-1}]", r"experiment\.arms\[0\]\.pre_trials=-1"),
        ("experiment.arms=[{name:latent,pre_design:sometimes}]", r"pre_design='sometimes': expected one of"),
        ("experiment.arms=[{name:a},{name:a}]", "names must differ"),
        ("experiment.snapshot_trials=[-60]", r"snapshot_trials=\[-60\]: expected integers in \[-50, 50\]"),
        ("experiment.target_arm=nobody", r"target_arm='nobody'"),
        ("trials=-2", r"trials=-2: expected an integer >= 1"),
        ("+experiment.extra=1", r"unknown key\(s\) \['extra'\]"),
    ],
)
def test_bad_experiment_configs_name_the_key(override, match):
    cfg = compose_config(["+experiment=latent_vs_direct", override])
    with pytest.raises(ValueError, match=match):
        experiment_spec(cfg)


def test_bad_values_fail_before_anything_is_written(tmp_path):
    cfg = compose_config([*SMALL, "policy.tau=1.5"])
    with pytest.raises(ValueError, match="tau"):
        run(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_greedy_run_and_cosine_hand_worked():
    # corridor 0-1-2-3, goal 3; Q says right at 0 and 1, left at 2: the run is 2 moves
    nxt = np.array([[1, 0, 0, 0], [2, 1, 0, 1], [3, 2, 1, 2], [3, 3, 2, 3]])
    dist = np.array([3, 2, 1, 0])
    q = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 0]])
    assert greedy_run(q, nxt, dist, start=0) == 2
    assert goal_run(q, nxt, dist, 0) == 0  # cell 2 turns back: not even the last move is greedy
    q[2] = [1.0, 0, 0, 0]
    assert greedy_run(q, nxt, dist, start=0) == 3
    assert goal_run(q, nxt, dist, 0) == 3
    q[0] = [0, 0, 1.0, 0]  # the start turns back: nothing from the start, 2 moves into the goal from 1
    assert greedy_run(q, nxt, dist, start=0) == 0 and goal_run_path(q, nxt, dist, 0) == [1, 2, 3]
    # a branch: cell 4 hangs below cell 1 (down from 1 is 4, up from 4 is 1), goal 3, start 0. Its greedy
    # move leads into the goal in 3 moves, but it is off the optimal path 0-1-2-3: it does not count
    nxt = np.array([[1, 0, 0, 0], [2, 1, 0, 4], [3, 2, 1, 2], [3, 3, 2, 3], [4, 1, 4, 4]])
    dist = np.array([3, 2, 1, 0, 3])
    q = np.array([[0, 0, 1.0, 0], [1.0, 0, 0, 0], [1.0, 0, 0, 0], [0, 0, 0, 0], [0, 1.0, 0, 0]])
    assert goal_run_path(q, nxt, dist, 0) == [1, 2, 3] and goal_run(q, nxt, dist, 0) == 2
    assert goal_run_path(q, nxt, dist, 4) == [4, 1, 2, 3]  # from cell 4 it is the optimal path
    q[1] = [np.nan] * 4  # a cell without a node makes no move: the run stops at it
    assert goal_run_path(q, nxt, dist, 0) == [2, 3]
    sr = np.array([[1.0, 0.0], [1.0, 1.0]])
    target = np.array([[1.0, 1.0], [0.0, 2.0]])
    np.testing.assert_allclose(cosine_to_target(sr, target), [1 / np.sqrt(2), 1 / np.sqrt(2)])


def test_summary_statistics_hand_worked():
    """Two arms x 3 simulations, 2 pre + 12 rewarded rows; latent 10 steps per rewarded trial, direct 40."""
    spec = ExperimentSpec("latent_vs_direct", (Arm("latent", 2), Arm("direct")), trials=12, simulations=3)
    lat = torch.full((14, 6), -1, dtype=torch.int64)
    lat[:2, :3] = 100
    lat[2:, :3] = 10
    lat[2:, 3:] = torch.tensor([[100] * 3] * 2 + [[40] * 3] * 10)  # direct: 2 slow trials, then 40
    lat[2:, 3] += 1  # the 3 direct simulations differ a little
    success = (lat > 0).long()
    known = torch.full((14, 6), 5)
    tables = {
        "lat": lat,
        "success": success,
        "known": known,
        "visits": torch.zeros(6, 8, 5, dtype=torch.int32),
    }
    maze = {"next_cell": np.tile(np.arange(5)[:, None], (1, 4)), "goals": [4], "start": 0, "num_cells": 5}
    s = summarize_run(spec, tables, maze, {"experiment": "latent_vs_direct", "maze": "tolman"})
    lat_arm = s["arms"]["latent"]
    assert lat_arm["mean_rewarded_latency"]["mean"] == pytest.approx(10.0)
    d = s["arms"]["direct"]["mean_rewarded_latency"]
    assert d["mean"] == pytest.approx((2 * 100 + 10 * 40) / 12 + 1 / 3)  # simulation 3 is 1 step slower
    assert s["arms"]["direct"]["stabilisation_trial"] == 2 and lat_arm["stabilisation_trial"] == 0
    assert lat_arm["all_states_known_trial"] == {"mean": 0.0, "never": 0}
    (c,) = s["comparisons"]
    assert c["U"] == 0.0 and c["n_a"] == c["n_b"] == 3  # every latent simulation beats every direct one
    # ties (latent 10, 10, 10; direct 50, 50, 51): normal approximation with tie and continuity corrections,
    # sigma^2 = 9/12 * (7 - (24 + 6) / 30) = 4.5, z = (4.5 - 0.5) / sqrt(4.5), p = 2 (1 - Phi(z)) = 0.0593
    assert c["p"] == pytest.approx(0.0593, abs=2e-4)
    claims = {f["claim"]: f["reproduced"] for f in s["findings"]}
    assert claims["latent agents stabilise earlier than direct agents"] is True
    assert (
        claims["latent agents escape faster than direct agents over the rewarded trials"] is False
    )  # p > 0.05


@pytest.mark.parametrize("policy, claimed", [("epsilon_greedy", True), ("softmax", False)])
def test_pre_exposure_claim_only_where_the_thesis_makes_it(policy, claimed):
    """'No visible learning during pre-exposure' is the thesis's claim for epsilon-greedy latent agents; of
    softmax (and inhibition-greedy) pre-exposure it claims only that they reach the goal sooner."""
    spec = ExperimentSpec("policies", (Arm("latent", 20), Arm("direct")), trials=4, simulations=2)
    lat = torch.full((24, 4), 30, dtype=torch.int64)
    lat[:20, 2:] = -1
    lat[:20, :2] = torch.linspace(400, 200, 20).long()[:, None]  # pre-exposure latency halves
    tables = {"lat": lat, "success": (lat > 0).long(), "known": torch.full((24, 4), 5),
              "visits": torch.zeros(4, 8, 5, dtype=torch.int32)}  # fmt: skip
    maze = {"next_cell": np.tile(np.arange(5)[:, None], (1, 4)), "goals": [4], "start": 0, "num_cells": 5}
    s = summarize_run(spec, tables, maze, {"experiment": "policies", "maze": "blodgett", "policy": policy})
    found = {f["claim"]: f["reproduced"] for f in s["findings"]}
    assert ("no visible learning during pre-exposure" in found) is claimed
    if claimed:
        assert found["no visible learning during pre-exposure"] is False  # 400 -> 200 steps is learning


def test_single_vs_timefixed_goal_run_hand_worked():
    """Corridor 0-1-2-3 (goal 3), 4 simulations per arm. At the reward onset the ST agents' Q (from the SR
    and the true reward) points right everywhere: goal run 3; the TF agents' points left at cell 0: 2."""
    arms = (Arm("latent_st", 2), Arm("latent_tf", 2, "time_fixed"), Arm("direct"))
    spec = ExperimentSpec("single_vs_timefixed", arms, trials=3, simulations=4, snapshot_trials=(0,))
    rows, streams = spec.rows, spec.num_streams
    lat = torch.full((rows, streams), 20, dtype=torch.int64)
    lat[:2, 8:] = -1  # direct agents run no pre-exposure
    visits = torch.zeros(streams, 4, 4, dtype=torch.int32)
    visits[:, torch.arange(4), torch.arange(4)] = 1  # node i is cell i
    right = torch.tensor([[1.0, 0, 0, 0]] * 4)
    q = right.expand(1, streams, 4, 4).clone()
    q[0, 4:8, 0] = torch.tensor([0, 0, 1.0, 0])  # TF: cell 0 turns back
    tables = {"lat": lat, "success": (lat > 0).long(), "known": torch.full((rows, streams), 4),
              "visits": visits, "q_true": q}  # fmt: skip
    nxt = np.array([[1, 0, 0, 0], [2, 1, 0, 1], [3, 2, 1, 2], [3, 3, 2, 3]])
    maze = {"next_cell": nxt, "goals": [3], "start": 0, "num_cells": 4}
    s = summarize_run(spec, tables, maze, {"experiment": "single_vs_timefixed", "maze": "blodgett"})
    st, tf = s["arms"]["latent_st"], s["arms"]["latent_tf"]
    assert (st["goal_run"]["values"], tf["goal_run"]["values"]) == ([3] * 4, [2] * 4)
    assert (st["goal_run"]["of_mean_q"], tf["goal_run"]["of_mean_q"]) == (3, 2)
    assert (st["greedy_run"]["mean"], tf["greedy_run"]["mean"]) == (3.0, 0.0)  # from the start
    (c,) = [c for c in s["comparisons"] if c["quantity"] == "goal run" and c["b"] == "latent_tf"]
    assert c["U"] == 16.0 and c["p"] == pytest.approx(mannwhitneyu([3] * 4, [2] * 4).pvalue)
    (f,) = [f for f in s["findings"] if f["claim"].startswith("the greedy sequence that reaches the goal")]
    assert f["reproduced"] is True and f["thesis"] == "9 vs 6 moves" and f["note"] == ""
    assert "mean Q map 3 vs 2" in f["ours"]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp") / "run"
    summary = run(compose_config(SMALL), out)
    return out, summary


def test_small_run_writes_the_results_summary_and_figures(small_run):
    out, summary = small_run
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert list(rows[0]) == [
        "arm",
        "simulation",
        "trial",
        "phase",
        "escape_latency",
        "success",
        "reward",
        "known_states",
    ]
    by_arm = {a: [r for r in rows if r["arm"] == a] for a in ("latent", "direct")}
    assert sorted({int(r["trial"]) for r in by_arm["latent"]}) == [-2, -1, 0, 1, 2]
    assert sorted({int(r["trial"]) for r in by_arm["direct"]}) == [0, 1, 2]
    assert len(rows) == 2 * 5 + 2 * 3
    for r in rows:
        lat, ok = int(r["escape_latency"]), int(r["success"])
        assert 1 <= lat <= 15 and (ok == 1 or lat == 15)  # a failed single trial runs to the limit
        assert (r["phase"] == "pre") == (int(r["trial"]) < 0)
        # reward: -0.05 a step, +5 at the goal in the rewarded phase only
        want = -0.05 * lat + (5.05 if ok and r["phase"] == "rewarded" else 0.0)
        assert float(r["reward"]) == pytest.approx(want, abs=1e-4)
    saved = json.loads((out / "summary.json").read_text())
    assert saved["arms"]["latent"]["pre_trials"] == 2 and saved["simulations"] == 2
    assert 0 < saved["train_s"] <= saved["wall_s"] + 0.1  # a fresh run: its one invocation's training loop
    assert saved["arms"]["direct"]["latency"]["trial"] == [0, 1, 2]
    mean0 = np.mean([int(r["escape_latency"]) for r in by_arm["direct"] if r["trial"] == "0"])
    assert saved["arms"]["direct"]["latency"]["mean"][0] == pytest.approx(mean0)
    goal = saved["arms"]["latent"]["goal_run"]
    assert len(goal["values"]) == 2 and isinstance(goal["of_mean_q"], int) and 0 <= goal["of_mean_q"] <= 20
    for name in ("escape_latency.png", "success_rate.png", "sr_matrices.png", "sr_rows.png", "q_values.png",
                 "goal_runs.png", "experience_map.png", "train.log", "map.safetensors",
                 "records.safetensors"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    assert "mean escape latency over the rewarded trials" in (out / "train.log").read_text()


def test_finished_run_rerun_changes_nothing(small_run):
    out, _ = small_run
    before = (out / "results.csv").read_bytes()
    run(compose_config([*SMALL, "plots=false"]), out)  # the same command again: nothing left to run
    assert (out / "results.csv").read_bytes() == before


def _cmd(run_dir: Path, *args: str, mode: str = "none", n: int = 0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(DRIVER), mode, str(n), *args, "plots=false", f"hydra.run.dir={run_dir}"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def test_kill_9_then_the_same_command_gives_the_same_csv(tmp_path, small_run):
    ref, _ = small_run
    run_dir = tmp_path / "run"
    killed = _cmd(run_dir, *SMALL, mode="step", n=60)
    assert killed.returncode == -9, killed.stderr[-3000:]
    assert (run_dir / "checkpoint.json").exists() and not (run_dir / "results.csv").exists()
    again = _cmd(run_dir, *SMALL)
    assert again.returncode == 0, again.stderr[-3000:]
    assert (run_dir / "results.csv").read_bytes() == (ref / "results.csv").read_bytes()
    assert (
        json.loads((run_dir / "summary.json").read_text())["arms"]
        == json.loads((ref / "summary.json").read_text())["arms"]
    )


def test_a_sweep_restarted_after_a_crash_skips_finished_points_and_resumes_the_interrupted_one(tmp_path):
    sweep = tmp_path / "sweep"
    args = ["-m", *SMALL, "seed=0,1", f"hydra.sweep.dir={sweep}", "plots=false"]
    base = [sys.executable, str(DRIVER)]
    ref = subprocess.run([*base, "none", "0", *args[:-2], "seed=0,1", f"hydra.sweep.dir={tmp_path / 'ref'}",
                          "plots=false"], capture_output=True, text=True, timeout=600)  # fmt: skip
    assert ref.returncode == 0, ref.stderr[-3000:]
    # killed in the second point: the loop steps of the first are its slowest stream's steps
    per_stream: dict[tuple[str, str], int] = {}
    for r in csv.DictReader(next((tmp_path / "ref").glob("*seed=0*")).joinpath("results.csv").open()):
        key = (r["arm"], r["simulation"])
        per_stream[key] = per_stream.get(key, 0) + int(r["escape_latency"])
    n = max(per_stream.values()) + 30
    killed = subprocess.run([*base, "step", str(n), *args], capture_output=True, text=True, timeout=600)
    assert killed.returncode == -9, killed.stderr[-3000:]
    done = next(sweep.glob("*seed=0*"))
    first = (done / "results.csv").read_bytes()
    again = subprocess.run([*base, "none", "0", *args], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert (done / "results.csv").read_bytes() == first  # the finished point was not run again
    for point in ("seed=0", "seed=1"):
        got = next(sweep.glob(f"*{point}*")) / "results.csv"
        want = next((tmp_path / "ref").glob(f"*{point}*")) / "results.csv"
        assert got.read_bytes() == want.read_bytes(), point


@pytest.mark.slow
def test_the_two_backends_reach_the_same_conclusion(tmp_path):
    """The compiled kernels and the torch path round floats differently, so single streams can diverge;
    the statistics over simulations must not: per arm, the 95 % intervals of the mean rewarded latency of
    the two backends overlap (about 4 min on 2 cores, the torch path most of it: ``pytest -m slow``)."""
    args = [*SMALL[:-5], "simulations=6", "trials=6", "max_steps=25",
            "experiment.arms=[{name:latent,pre_trials:4},{name:direct}]", "experiment.snapshot_trials=[0]",
            "checkpoint_every=50", "progress=false", "plots=false"]  # fmt: skip
    summaries = {}
    for backend in ("numba", "torch"):
        out = tmp_path / backend
        env = {**__import__("os").environ, "TORCHRL_RATSLAM_BACKEND": backend}
        proc = subprocess.run([sys.executable, str(DRIVER), "none", "0", *args, f"hydra.run.dir={out}"],
                              capture_output=True, text=True, timeout=900, env=env)  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        summaries[backend] = json.loads((out / "summary.json").read_text())
    assert summaries["numba"]["backend"] == "numba" and summaries["torch"]["backend"] == "torch"
    for arm in ("latent", "direct"):
        a, b = (summaries[k]["arms"][arm]["mean_rewarded_latency"] for k in ("numba", "torch"))
        assert a["ci_low"] <= b["ci_high"] and b["ci_low"] <= a["ci_high"], (arm, a, b)


def test_snapshot_titles_name_untrained_arms():
    """A direct arm has no trial -50: its panel at that snapshot is its untrained networks."""
    from torchrl_ratslam.experiments.figures import _snap_title
    from torchrl_ratslam.experiments.protocol import Arm, ExperimentSpec

    spec = ExperimentSpec("latent_vs_direct", (Arm("latent", 50), Arm("direct")), trials=50, simulations=2)
    latent, direct = spec.arms
    titles = [_snap_title(latent, t, spec) for t in (-50, 0, 49, 50)]
    assert titles == ["trial -50", "trial 0", "trial 49", "end"]
    titles = [_snap_title(direct, t, spec) for t in (-50, -1, 0, 50)]
    assert titles == ["initial", "initial", "trial 0", "end"]


def _readme_experiment_commands():
    """The ``python -m torchrl_ratslam ...`` lines of the README's bash blocks, sweeps expanded into their
    points (``a,b`` lists; hydra/launcher choices dropped: the launchers have their own tests)."""
    import fnmatch
    import itertools
    import re
    import shlex

    from torchrl_ratslam.train import CONF_DIR

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            line = line.split(" #")[0].strip()
            if not re.match(r"python -m torchrl_ratslam( |$)", line) or line.endswith("\\"):
                continue
            args = [a for a in shlex.split(line)[3:] if a != "-m" and not a.startswith("hydra")]
            config = "train"
            if "+experiment=suite" in args:  # the suite's own config; its points: +chapter5=, default glob(*)
                config, args = "suite", [a for a in args if a != "+experiment=suite"]
                pick = next((a for a in args if a.startswith("+chapter5=")), "+chapter5=glob(*)")
                names = sorted(p.stem for p in (Path(CONF_DIR) / "chapter5").glob("*.yaml"))
                glob = re.fullmatch(r"\+chapter5=glob\((.*)\)", pick)
                picked = fnmatch.filter(names, glob[1]) if glob else pick.split("=", 1)[1].split(",")
                assert picked, line
                args = [a for a in args if a != pick] + ["+chapter5=" + ",".join(picked)]
            choices = [[f"{a.split('=', 1)[0]}={v}" for v in a.split("=", 1)[1].split(",")]
                       if "=" in a and "[" not in a else [a] for a in args]  # fmt: skip
            for point in itertools.product(*choices):
                yield line, list(point), config


def test_every_readme_experiment_command_composes_and_checks():
    """Each documented command (each point of each documented sweep) composes and passes the config
    checks, so a copy-pasted line never fails on its first point or its last."""
    from torchrl_ratslam.train import check_config

    seen = 0
    for line, point, config in _readme_experiment_commands():
        try:
            args = with_default_experiment(point) if config == "train" else point
            check_config(compose_config(args, config_name=config))
        except Exception as e:  # noqa: BLE001 - the failing line is the message
            raise AssertionError(f"README command {line!r}, point {point}: {e}") from e
        seen += 1
    assert seen >= 15  # the main job, the five experiments and their sweep points
