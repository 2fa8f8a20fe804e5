"""The hydra launcher configs (conf/hydra/launcher): they compose without their plugins, with the plugins'
own class paths and fields, and a joblib sweep of a trivial task really runs in parallel worker processes
and ends with the sweep summary."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_ratslam.train import CONF_DIR, compose_config

#: the plugins' own class paths (hydra-joblib-launcher 1.2.0, hydra-submitit-launcher 1.2.0,
#: hydra-ray-launcher 1.2.2: their config.py / _config.py)
TARGETS = {
    "joblib": "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher",
    "submitit_slurm": "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher",
    "ray": "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher",
}
#: every field of the plugins' dataclasses (JobLibLauncherConf, SlurmQueueConf, RayLauncherConf)
FIELDS = {
    "joblib": {
        "_target_", "n_jobs", "backend", "prefer", "require", "verbose", "timeout", "pre_dispatch",
        "batch_size", "temp_folder", "max_nbytes", "mmap_mode",
    },
    "submitit_slurm": {
        "_target_", "submitit_folder", "timeout_min", "cpus_per_task", "gpus_per_node", "tasks_per_node",
        "mem_gb", "nodes", "name", "stderr_to_stdout", "partition", "qos", "comment", "constraint",
        "exclude", "gres", "cpus_per_gpu", "gpus_per_task", "mem_per_gpu", "mem_per_cpu", "account",
        "signal_delay_s", "max_num_timeout", "additional_parameters", "array_parallelism", "setup",
    },
    "ray": {"_target_", "ray"},
}  # fmt: skip


def launcher(name: str, *overrides: str):
    """``hydra.launcher`` of ``train`` composed with ``hydra/launcher=name`` (the hydra node needs
    ``return_hydra_config``, which :func:`compose_config` does not pass)."""
    with warnings.catch_warnings():  # with the plugin installed hydra warns that it matched its schema
        warnings.simplefilter("ignore", UserWarning)
        with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
            cfg = compose("train", overrides=[f"hydra/launcher={name}", *overrides], return_hydra_config=True)
    return cfg.hydra.launcher


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_launcher_config_has_the_plugins_target_and_fields(name):
    cfg = launcher(name)
    assert cfg._target_ == TARGETS[name]
    assert set(cfg) == FIELDS[name]


def test_launcher_choice_leaves_the_job_config_alone():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        cfg = compose_config(["hydra/launcher=joblib", "env=blodgett"])
    assert "hydra" not in cfg and cfg.env.layout == "blodgett"


def test_joblib_fields():
    cfg = launcher("joblib")
    assert cfg.n_jobs == 2 and cfg.prefer == "processes" and cfg.backend is None and cfg.timeout is None
    assert launcher("joblib", "hydra.launcher.n_jobs=4").n_jobs == 4


def test_slurm_fields():
    cfg = launcher("submitit_slurm", "hydra.sweep.dir=/scratch/sweep", "hydra.job.name=tau")
    assert (cfg.timeout_min, cfg.cpus_per_task, cfg.mem_gb, cfg.array_parallelism) == (60, 2, 8, 64)
    assert cfg.partition is None and cfg.additional_parameters == {}
    assert cfg.submitit_folder == "/scratch/sweep/.submitit/%j"  # interpolated from hydra.sweep.dir
    assert cfg.name == "tau"
    assert launcher("submitit_slurm", "hydra.launcher.partition=gpu").partition == "gpu"


def test_ray_fields():
    cfg = launcher("ray")
    assert cfg.ray.init.address is None  # a local Ray
    assert dict(cfg.ray.remote) == {"num_cpus": 1, "max_calls": 1}


APP = """
import json, os, sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig


@hydra.main(version_base=None, config_path={conf!r}, config_name="train")
def main(cfg):
    out = Path(HydraConfig.get().runtime.output_dir)
    if cfg.seed == {fail}:
        raise RuntimeError("this point fails")
    import torch

    arms = {{"latent": {{"stabilisation_trial": 10 + cfg.seed, "stabilisation_ci": [8, 17]}}}}
    finding = {{"claim": "c", "ours": str(cfg.seed), "thesis": "1", "reproduced": cfg.seed == 1}}
    summary = {{"experiment": "trivial", "maze": cfg.env.layout, "simulations": 2, "arms": arms,
               "pid": os.getpid(), "threads": torch.get_num_threads(), "findings": [finding]}}
    (out / "summary.json").write_text(json.dumps(summary))
    rows = "".join(f"latent,{{s}},{{t}},rewarded,{{10 * (s + 1) + t + cfg.seed}},1,1.0,5\\n"
                   for s in range(2) for t in range(3))
    head = "arm,simulation,trial,phase,escape_latency,success,reward,known_states\\n"
    (out / "results.csv").write_text(head + rows)


if __name__ == "__main__":
    main()
"""


def run_sweep(tmp_path: Path, *overrides: str, fail: int = -1) -> tuple[subprocess.CompletedProcess, Path]:
    app = tmp_path / "app.py"
    app.write_text(textwrap.dedent(APP.format(conf=CONF_DIR, fail=fail)))
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable, str(app), "-m", "seed=0,1", f"hydra.sweep.dir={sweep}",
        "+hydra.callbacks.sweep_summary._target_=torchrl_ratslam.experiments.sweep_summary.SweepSummary",
        *overrides,
    ]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    env["PYTHONWARNINGS"] = "ignore::UserWarning"
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    return proc, sweep


def test_joblib_sweep_runs_points_in_parallel_workers_and_summarises(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    from joblib import cpu_count

    tic = time.perf_counter()
    proc, sweep = run_sweep(tmp_path, "hydra/launcher=joblib")
    wall = time.perf_counter() - tic
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Joblib.Parallel(n_jobs=2" in proc.stderr + proc.stdout
    summaries = [json.loads((sweep / p / "summary.json").read_text()) for p in ("0", "1")]
    assert summaries[0]["pid"] != summaries[1]["pid"] != os.getpid()  # loky worker processes
    # joblib gives each of its n_jobs = 2 workers cpu_count // 2 threads (at least 1): 1 on 2 cores
    assert [s["threads"] for s in summaries] == [max(1, cpu_count() // 2)] * 2
    md = (sweep / "results.md").read_text()
    assert "| trivial | tolman | seed=0 | c | 0 | 1 | — | **no** | not reproduced |" in md
    assert "| trivial | tolman | seed=1 | c | 1 | 1 | — | yes |  |" in md
    assert (sweep / "report_trivial.png").stat().st_size > 0
    lines = (sweep / "sweep_summary.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[1].split(",")[-1] == "0" and lines[2].split(",")[-1] == "1"  # seed
    assert wall < 60


def test_a_failed_point_still_gets_the_sweep_summary(tmp_path):
    proc, sweep = run_sweep(tmp_path, fail=1)  # the basic (sequential) launcher; point 1 raises
    assert proc.returncode == 1 and "this point fails" in proc.stderr
    md = (sweep / "results.md").read_text()
    assert "| trivial | tolman | seed=0 |" in md
    assert md.rstrip().endswith(f"- {sweep / '1'}")  # listed under the points without a summary
    assert "Points without a summary" in md
