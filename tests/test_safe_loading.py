"""Nothing the package reads runs code from the file: checkpoints and map files are safetensors + JSON
(nothing is unpickled), an old pickle ``checkpoint.pt`` is refused without being opened, and no module
uses an unsafe loader."""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path

import pytest
import torch

from torchrl_ratslam.agents import EpsilonGreedy, TabularSR
from torchrl_ratslam.envs import GraphEnv
from torchrl_ratslam.experiments.checkpoint import (
    CheckpointError,
    encode_tree,
    read_checkpoint,
    write_checkpoint,
)
from torchrl_ratslam.experiments.training import train

PACKAGE = Path(__file__).parents[1] / "torchrl_ratslam"


class _Payload:
    """Unpickling this calls ``os.system`` (the classic malicious checkpoint)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _resume(run_dir: Path):
    env = GraphEnv.open_field(3, 3, goal=8, start=0)
    return train(
        env,
        TabularSR(9),
        EpsilonGreedy(0.1),
        trials=2,
        max_steps=30,
        progress=False,
        checkpoint_dir=run_dir,
        resume=True,
    )


def test_a_malicious_pickle_checkpoint_is_refused_and_its_payload_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    run.mkdir()
    torch.save(
        {"agent": _Payload(marker), "memory": {}, "escape_latency": torch.zeros(1)}, run / "checkpoint.pt"
    )
    with pytest.raises(ValueError, match=r"checkpoint.pt' is a checkpoint of an earlier torchrl-ratslam"):
        _resume(run)
    (run / "checkpoint.pt").write_bytes(pickle.dumps(_Payload(marker)))  # a bare pickle
    with pytest.raises(ValueError, match=r"checkpoint.pt"):
        _resume(run)
    assert not marker.exists()


def test_the_state_tree_refuses_objects_it_would_have_to_pickle():
    for bad in (_Payload(Path("x")), {"f": print}, [object()]):
        with pytest.raises(CheckpointError, match="cannot save a"):
            encode_tree(bad, {})


def test_damaged_forged_or_foreign_checkpoints_are_named(tmp_path):
    run = tmp_path / "run"
    write_checkpoint(run, {"w": torch.arange(1000.0)}, {"map.safetensors": lambda p: p.write_bytes(b"map")})
    pointer = json.loads((run / "checkpoint.json").read_text())
    snap = run / pointer["snapshot"]
    state = snap / "state.safetensors"
    data = bytearray(state.read_bytes())
    data[-7] ^= 0x10  # one bit of the tensor data
    state.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"state.safetensors' is damaged \(its SHA-256"):
        read_checkpoint(run)
    (snap / "map.safetensors").unlink()
    with pytest.raises(ValueError, match=r"map.safetensors' is missing"):
        read_checkpoint(run)
    for forged in ("../../etc", "checkpoints/../..", "/tmp"):
        (run / "checkpoint.json").write_text(json.dumps({**pointer, "snapshot": forged}))
        with pytest.raises(ValueError, match="is not a folder of checkpoints/"):
            read_checkpoint(run)
    for text in ("{", "[]", '{"format": "other"}', json.dumps({**pointer, "format_version": 99})):
        (run / "checkpoint.json").write_text(text)
        with pytest.raises(ValueError, match="checkpoint.json"):
            read_checkpoint(run)


_UNSAFE = [
    (r"weights_only\s*=\s*False", "torch.load with weights_only=False"),
    (r"\bpickle\.loads?\(", "pickle.load"),
    (r"allow_pickle\s*=\s*True", "numpy allow_pickle=True"),
    (r"\byaml\.load\((?![^)]*SafeLoader)", "yaml.load without SafeLoader"),
    (r"\b(eval|exec)\(", "eval / exec"),
    (r"\bmarshal\.loads?\(|\bshelve\.open\(|\bdill\.", "marshal / shelve / dill"),
]


def test_no_module_of_the_package_uses_an_unsafe_loader():
    found = []
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        for pattern, what in _UNSAFE:
            for m in re.finditer(pattern, text):
                line = text.count("\n", 0, m.start()) + 1
                found.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {what}")
    assert not found, "\n".join(found)
    loads = [
        p.name
        for p in PACKAGE.rglob("*.py")
        if re.search(r"torch\.load\(|import pickle|pickle\.", p.read_text())
    ]
    assert loads == []  # checkpoints are safetensors + JSON: the package never unpickles
