"""The chapter-5 suite (``python -m torchrl_ratslam +experiment=suite``): its points are the thesis's
conditions, each one the same config as the documented single-experiment command, and a small suite run
writes every point into one sweep directory with the report across them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_ratslam.__main__ import other_config, with_default_experiment
from torchrl_ratslam.train import CONF_DIR, check_config, compose_config

#: every condition of thesis chapter 5, written out by hand: point -> the standalone command's overrides
#: (the epsilon-greedy policies points are the latent_vs_direct runs: the same config)
THESIS_POINTS = {
    **{f"rewarded_tau-blodgett-tau{t}": ["+experiment=rewarded_tau", "env=blodgett", f"policy.tau={t}"]
       for t in ("0.1", "0.5", "1.0")},
    **{f"rewarded_tau-tolman-tau{t}": ["+experiment=rewarded_tau", "env=tolman", f"policy.tau={t}"]
       for t in ("0.1", "0.5", "0.8", "1.0")},
    **{f"{e}-{m}": [f"+experiment={e}", f"env={m}"]
       for e in ("latent_vs_direct", "single_vs_timefixed", "doors") for m in ("blodgett", "tolman")},
    **{f"policies-{m}-{p}": ["+experiment=policies", f"env={m}", f"policy={p}", f"++policy.beta={b}"]
       for m, b in (("blodgett", 5), ("tolman", 10)) for p in ("softmax", "inhibition_greedy")},
}  # fmt: skip


def _suite_point(name: str, *extra: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose(config_name="suite", overrides=[f"+chapter5={name}", *extra], return_hydra_config=True)


def test_the_suite_holds_exactly_the_thesis_conditions():
    points = sorted(p.stem for p in (Path(CONF_DIR) / "chapter5").glob("*.yaml"))
    assert points == sorted(THESIS_POINTS) and len(points) == 17


@pytest.mark.parametrize("name", sorted(THESIS_POINTS))
def test_each_point_is_its_documented_command_and_writes_into_the_suite_dir(name):
    cfg = _suite_point(name)
    check_config(cfg)
    assert cfg.hydra.sweep.dir == "multirun/suite"
    subdir = OmegaConf.to_container(cfg.hydra.sweep, resolve=False)["subdir"]
    assert subdir == "${hydra:runtime.choices.chapter5}"
    assert cfg.hydra.runtime.choices.chapter5 == name
    alone = compose_config(THESIS_POINTS[name])
    mine = {k: v for k, v in OmegaConf.to_container(cfg, resolve=False).items() if k != "hydra"}
    mine = OmegaConf.to_container(OmegaConf.create(mine), resolve=True)
    assert mine == OmegaConf.to_container(alone, resolve=True)
    assert cfg.simulations == 30 and cfg.seed == 0


def test_suite_is_its_own_primary_config():
    assert other_config(["+experiment=suite", "threads=1"]) == ["--config-name", "suite", "threads=1"]
    assert other_config(["+experiment=doors"]) is None
    assert with_default_experiment(["--config-name", "suite"]) == ["--config-name", "suite"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        base = compose(config_name="suite", return_hydra_config=True)
    assert str(base.hydra.mode) == "RunMode.MULTIRUN"
    assert base.hydra.sweep.dir == "multirun/suite"  # where the launcher and the sweep summary look
    from hydra.core.override_parser.overrides_parser import OverridesParser

    sweep = OverridesParser.create().parse_overrides([f"+chapter5={base.hydra.sweeper.params['+chapter5']}"])
    order = list(sweep[0].sweep_string_iterator())
    assert sorted(order) == sorted(THESIS_POINTS)  # every point once, the longest first
    longest = ["single_vs_timefixed-tolman", "latent_vs_direct-tolman", "policies-tolman-inhibition_greedy"]
    assert order[:3] == longest
    assert "sweep_summary" in base.hydra.callbacks


def test_a_small_suite_runs_its_points_into_one_dir_with_the_report(tmp_path):
    sweep = tmp_path / "suite"
    cmd = [sys.executable, "-m", "torchrl_ratslam", "+experiment=suite",
           "+chapter5=rewarded_tau-blodgett-tau0.1,rewarded_tau-blodgett-tau0.5",
           "simulations=2", "trials=2", "max_steps=30", "plots=false", "progress=false", "threads=1",
           f"hydra.sweep.dir={sweep}"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    points = sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert points == ["rewarded_tau-blodgett-tau0.1", "rewarded_tau-blodgett-tau0.5"]
    for p in points:
        rows = (sweep / p / "results.csv").read_text().splitlines()
        assert len(rows) == 1 + 2 * 2  # header + simulations x trials
    table = (sweep / "results.md").read_text()
    condition = "rewarded_tau-blodgett-tau0.1 simulations=2 trials=2 max_steps=30"  # the point, then the rest
    assert f"| rewarded_tau | blodgett | {condition} |" in table
    assert "| rewarded_tau | blodgett | tau 0.1 vs 0.5 | tau 0.1 escapes more slowly than tau 0.5 |" in table
    assert (sweep / "sweep_summary.csv").is_file()
    # the same command again resumes every point (finished: outputs only) and changes no result
    before = {p: (sweep / p / "results.csv").read_bytes() for p in points}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert {p: (sweep / p / "results.csv").read_bytes() for p in points} == before
    assert "already holds a run" not in again.stderr
