"""kill -9 at any moment, then ``resume=true``: the run ends with the files of a run never interrupted.

Each case runs the real main job in a subprocess (``tests/kill_driver.py``) that SIGKILLs itself at a
chosen point: before the first checkpoint, in the middle of a trial after a checkpoint, inside a save
after the snapshot is complete but before it is committed, and half-way through writing a snapshot. The
same run directory is then resumed with ``resume=true`` alone (the run's own overrides come from its
``run.json``), and ``results.csv`` must be byte-identical to that of an uninterrupted run, the TorchRL
CSV logs too, and the final map equal tensor for tensor. The simulations of the B = 2 runs end their
trials at different steps (a goal next to the start, epsilon 0.5), so a checkpoint is taken while one
simulation is in the middle of a trial.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from torchrl_ratslam.experiments.checkpoint import read_checkpoint

DRIVER = Path(__file__).with_name("kill_driver.py")
RUN = [
    "env=open_field",
    "env.frames_per_step=2",
    "env.height=16",
    "env.width=64",
    "env.goal_cells=[44]",
    "max_steps=20",
    "trials=4",
    "policy.epsilon=0.5",
    "plots=false",
    "progress=false",
]


def _main_job(run_dir: Path, *args: str, mode: str = "none", n: int = 0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(DRIVER), mode, str(n), *args, f"hydra.run.dir={run_dir}"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def _outputs(run_dir: Path) -> dict[str, bytes]:
    files = {"results.csv": (run_dir / "results.csv").read_bytes()}
    for p in sorted((run_dir / "train").rglob("*.csv")):
        files[str(p.relative_to(run_dir))] = p.read_bytes()
    return files


def _assert_same_run(run_dir: Path, ref_dir: Path) -> None:
    assert _outputs(run_dir) == _outputs(ref_dir)
    got, want = load_file(run_dir / "map.safetensors"), load_file(ref_dir / "map.safetensors")
    assert got.keys() == want.keys()
    for key in want:
        assert torch.equal(got[key], want[key]), key
    snapshots = list((run_dir / "checkpoints").iterdir())
    assert len(snapshots) == 1 and not snapshots[0].name.startswith(".")  # leftovers were cleaned up


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Uninterrupted runs, B = 2 and B = 1."""
    refs = {}
    for b in (2, 1):
        ref = tmp_path_factory.mktemp(f"ref{b}")
        proc = _main_job(ref, *RUN, f"simulations={b}")
        assert proc.returncode == 0, proc.stderr[-3000:]
        refs[b] = ref
    rows = (refs[2] / "results.csv").read_text().splitlines()[1:]
    lat = {(r.split(",")[0], r.split(",")[1]): int(r.split(",")[2]) for r in rows}
    assert any(lat[("0", t)] != lat[("1", t)] for t in "0123")  # the simulations are out of step
    return refs


@pytest.mark.parametrize(
    ("b", "mode", "n"),
    [
        (2, "step", 5),  # before the first checkpoint: resume starts the run from its beginning
        (2, "step", 47),  # mid-trial, after a checkpoint
        (2, "commit", 2),  # the 2nd save's snapshot is complete, its commit record is not written
        (2, "write", 2),  # half-way through writing the 2nd snapshot's state
        (1, "step", 31),
    ],
    ids=["B2-before-first-checkpoint", "B2-mid-trial", "B2-during-commit", "B2-during-write", "B1-mid-trial"],
)
def test_kill_9_then_resume_gives_the_uninterrupted_run(tmp_path, reference, b, mode, n):
    run_dir = tmp_path / "run"
    killed = _main_job(run_dir, *RUN, f"simulations={b}", mode=mode, n=n)
    assert killed.returncode == -9, killed.stderr[-3000:]
    assert not (run_dir / "results.csv").exists()
    if n > 5 or mode != "step":  # a checkpoint was committed before the kill
        steps = read_checkpoint(run_dir)[0]["stats"]["steps"]
        if (b, mode, n) == (2, "step", 47):  # ... taken while one simulation was in the middle of a trial
            assert bool((steps > 0).any()), steps
    else:
        assert not (run_dir / "checkpoint.json").exists() and (run_dir / "run.json").exists()
    resumed = _main_job(run_dir, "resume=true")  # the run's own overrides come from run.json
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    _assert_same_run(run_dir, reference[b])
