"""The hydra training entry point: config composition, a short run, outputs, resume, bad config."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest
import torch

from torchrl_ratslam.train import compose_config, run

FAST = ["env=blodgett", "env.frames_per_step=2", "max_steps=40", "progress=false"]


def test_compose_swaps_groups_from_the_command_line():
    cfg = compose_config(["env=tolman", "agent=tabular_sr", "policy=inhibition_greedy", "policy.beta=10"])
    assert cfg.env.layout == "tolman" and cfg.agent.name == "tabular_sr"
    assert cfg.policy.name == "inhibition_greedy" and cfg.policy.beta == 10
    assert cfg.ratslam.pc_dim_xy == 16  # the maze preset, every key overridable
    assert cfg.policy.tau == 0.5 and cfg.simulations == 4  # main-job defaults (thesis rewarded task)
    cfg = compose_config(["ratslam=irat", "ratslam.vt_match_threshold=0.05"])
    assert cfg.ratslam.pc_dim_xy == 11 and cfg.ratslam.vt_match_threshold == 0.05


CALLS: list[dict] = []


def recording_env(**kwargs):
    """A user's own env factory for ``env._target_``: records its arguments, builds the maze."""
    from torchrl_ratslam.envs import make_maze_env

    CALLS.append(kwargs)
    return make_maze_env(**kwargs)


def test_env_target_is_instantiated():
    """``conf/env``'s ``_target_`` is honoured (hydra ``instantiate``), with the run's batch and seed."""
    from torchrl_ratslam.train import build_env

    CALLS.clear()
    cfg = compose_config([*FAST, "simulations=3", "seed=7", f"env._target_={__name__}.recording_env"])
    env = build_env(cfg)
    assert len(CALLS) == 1 and CALLS[0]["batch_size"] == 3 and CALLS[0]["seed"] == 7
    assert CALLS[0]["backend"] == "torchrl" and isinstance(CALLS[0]["noise"], dict)
    assert tuple(env.batch_size) == (3,)
    with pytest.raises(Exception, match="no_such_factory"):
        build_env(compose_config([*FAST, "env._target_=torchrl_ratslam.envs.no_such_factory"]))


def test_short_run_writes_logs_map_figures_and_resumes(tmp_path):
    cfg = compose_config([*FAST, "trials=2", "simulations=2", "plots=true"])
    result = run(cfg, tmp_path)
    assert result.escape_latency.shape == (2, 2)
    assert bool((result.escape_latency > 0).all()) and bool((result.escape_latency <= 40).all())
    for name in (
        "results.csv",
        "checkpoint.pt",
        "map.safetensors",
        "learning_curve.png",
        "experience_map.png",
        "sr_matrix.png",
    ):
        assert (tmp_path / name).exists(), name
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert len(rows) == 4 and {r["trial"] for r in rows} == {"0", "1"}
    assert any(p.suffix == ".csv" for p in (tmp_path / "train").rglob("*"))  # TorchRL CSV logger
    more = run(compose_config([*FAST, "trials=3", "simulations=2", "resume=true", "plots=false"]), tmp_path)
    assert torch.equal(more.escape_latency[:2], result.escape_latency)  # earlier trials kept
    assert bool((more.escape_latency[2] > 0).all())


def test_bad_config_names_the_key(tmp_path):
    with pytest.raises(ValueError, match="policy.epsilon"):
        run(compose_config([*FAST, "trials=1", "policy.epsilon=1.5"]), tmp_path)
    with pytest.raises(ValueError, match="vt_match_threshold"):
        run(compose_config([*FAST, "trials=1", "ratslam.vt_match_threshold=-1"]), tmp_path)
    with pytest.raises(ValueError, match="simulations"):
        run(compose_config([*FAST, "simulations=0"]), tmp_path)
    with pytest.raises(ValueError, match="logger"):
        run(compose_config([*FAST, "trials=1", "logger=wandb"]), tmp_path)


@pytest.mark.parametrize("module", ["torchrl_ratslam.train", "torchrl_ratslam"])  # the README main job
def test_cli_module_runs(tmp_path, module):
    cmd = [
        sys.executable,
        "-m",
        module,
        *FAST,
        "trials=1",
        "plots=false",
        f"hydra.run.dir={tmp_path}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "escape latency per trial" in proc.stdout
    assert (tmp_path / "results.csv").exists()
