"""Nothing the package reads runs code from the file: checkpoints are read with
``torch.load(weights_only=True)``, map files are safetensors + JSON, and no module uses an unsafe
loader."""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import pytest
import torch

from torchrl_ratslam.experiments.training import read_checkpoint

PACKAGE = Path(__file__).parents[1] / "torchrl_ratslam"


class _Payload:
    """Unpickling this calls ``os.system`` (the classic malicious checkpoint)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_malicious_checkpoint_is_refused_and_its_payload_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "checkpoint.pt"
    torch.save({"agent": _Payload(marker), "memory": {}, "escape_latency": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match=r"checkpoint '.*checkpoint.pt' is not a torchrl-ratslam checkpoint"):
        read_checkpoint(path)
    assert not marker.exists()
    raw = tmp_path / "raw.pt"  # a bare pickle, not even a torch file
    raw.write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ValueError, match="raw.pt"):
        read_checkpoint(raw)
    assert not marker.exists()


def test_damaged_or_foreign_checkpoints_are_named():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        cut = Path(d) / "cut.pt"
        torch.save({"agent": {}, "memory": {}, "escape_latency": torch.zeros(3)}, cut)
        cut.write_bytes(cut.read_bytes()[:40])
        with pytest.raises(ValueError, match="cut.pt"):
            read_checkpoint(cut)
        other = Path(d) / "weights.pt"
        torch.save({"w": torch.zeros(2)}, other)
        with pytest.raises(ValueError, match="does not hold a training checkpoint"):
            read_checkpoint(other)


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
    loads = [p for p in PACKAGE.rglob("*.py") if "torch.load(" in p.read_text()]
    assert [p.name for p in loads] == ["training.py"]  # the one torch.load, inside read_checkpoint
