"""The checkpoint format (safetensors + JSON tree, committed by checkpoint.json) and the run record."""

from __future__ import annotations

import errno
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_ratslam.experiments import checkpoint as ck
from torchrl_ratslam.experiments.checkpoint import (
    CheckpointError,
    decode_tree,
    encode_tree,
    read_checkpoint,
    write_checkpoint,
)
from torchrl_ratslam.experiments.run_record import (
    config_differences,
    merged_overrides,
    read_run_record,
    trim_csv_logs,
    write_run_record,
)


def test_the_tree_keeps_every_kind_of_value_it_accepts():
    g = torch.Generator().manual_seed(5)
    torch.rand(7, generator=g)  # a generator that has moved on
    sd = OrderedDict(w=torch.arange(6, dtype=torch.int16).reshape(2, 3))
    sd._metadata = OrderedDict({"": {"version": 1}})  # what module and TensorDict state dicts carry
    value = {
        "sd": sd,
        "tuple": (1, "a", None, True),
        "size": torch.Size([3, 4]),
        "dtype": torch.float64,
        "device": torch.device("cpu"),
        "nan": float("nan"),
        "inf": float("-inf"),
        "array": np.array([[1.5, 2.5]], dtype=np.float32),
        "big": 2**100 + 7,  # a PCG64 state word
        "int_keys": {3: "three", (1, 2): "pair"},
        "dotted.key": 1,
        "gen": g,
        "empty": torch.zeros(0, 3),
        "bools": torch.tensor([True, False]),
    }
    tensors: dict[str, torch.Tensor] = {}
    tree = json.loads(json.dumps(encode_tree(value, tensors)))  # survives JSON
    back = decode_tree(tree, tensors)
    assert torch.equal(back["sd"]["w"], sd["w"]) and back["sd"]._metadata == sd._metadata
    assert back["tuple"] == (1, "a", None, True) and isinstance(back["tuple"], tuple)
    assert back["size"] == torch.Size([3, 4]) and back["dtype"] is torch.float64
    assert back["device"] == torch.device("cpu")
    assert np.isnan(back["nan"]) and back["inf"] == float("-inf")
    assert back["array"].dtype == np.float32 and back["array"].tolist() == [[1.5, 2.5]]
    assert back["big"] == 2**100 + 7
    assert back["int_keys"] == {3: "three", (1, 2): "pair"} and back["dotted.key"] == 1
    assert torch.equal(torch.rand(3, generator=back["gen"]), torch.rand(3, generator=g))  # same place
    assert back["empty"].shape == (0, 3) and back["bools"].tolist() == [True, False]


def test_a_save_on_a_full_disk_says_so_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    write_checkpoint(tmp_path, {"step": 1, "w": torch.ones(3)})

    def full_disk(tensors, path, metadata):
        path.write_bytes(b"\0" * 100)  # some bytes made it before the disk filled up
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ck, "atomic_save_tensors", full_disk)
    with pytest.raises(OSError, match="no space left on the device .* the previous checkpoint is kept"):
        write_checkpoint(tmp_path, {"step": 2, "w": torch.zeros(3)})
    state, _ = read_checkpoint(tmp_path)
    assert state["step"] == 1 and state["w"].tolist() == [1.0, 1.0, 1.0]
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["000001"]  # no temporary left


def test_a_map_save_on_a_full_disk_says_so_and_keeps_the_old_map(tmp_path, monkeypatch):
    """What safetensors raises on a full disk (seen on a 64 KiB tmpfs): the old map stays, whole."""
    from safetensors import SafetensorError

    from torchrl_ratslam.ratslam import RatSLAM
    from torchrl_ratslam.ratslam import io as map_io

    slam = RatSLAM("irat")
    slam.step(torch.zeros(120, 160, dtype=torch.uint8), vtrans=0.1, vrot=0.0, dt=0.1)
    path = slam.save(tmp_path / "map.safetensors")
    before = path.read_bytes()

    def full_disk(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\0" * 64)
        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(map_io, "save_file", full_disk)
    slam.step(torch.full((120, 160), 200, dtype=torch.uint8), vtrans=0.1, vrot=0.0, dt=0.1)
    with pytest.raises(OSError, match="no space left on the device while writing .*the old file is kept"):
        slam.save(path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["map.safetensors"]


def test_leftovers_of_killed_saves_are_removed_by_the_next_save(tmp_path):
    write_checkpoint(tmp_path, {"step": 1})
    snaps = tmp_path / "checkpoints"
    (snaps / ".tmp-000002-abc").mkdir()  # a save killed while writing
    (snaps / ".tmp-000002-abc" / "state.safetensors").write_bytes(b"\0" * 5000)
    (snaps / "000002").mkdir()  # a save killed after its rename, before its commit
    (tmp_path / ".checkpoint.json.x1.tmp").write_text("{")
    assert read_checkpoint(tmp_path)[0]["step"] == 1  # the committed one is read, leftovers ignored
    write_checkpoint(tmp_path, {"step": 2})
    assert sorted(p.name for p in snaps.iterdir()) == ["000002"]
    assert read_checkpoint(tmp_path)[0]["step"] == 2
    assert not list(tmp_path.glob(".checkpoint.json.*"))


def test_the_tree_must_match_the_tensors_it_names():
    with pytest.raises(CheckpointError, match="refers to a tensor 'gone'"):
        decode_tree({"x": {"__tensor__": "gone"}}, {})
    with pytest.raises(CheckpointError, match="damaged entry"):
        decode_tree({"x": {"__size__": "abc", "y": 1}, "z": {"__dtype__": "no_such_dtype"}}, {})


def test_run_record_merges_overrides_and_lists_every_difference(tmp_path):
    write_run_record(
        tmp_path, {"seed": 0, "trials": 5, "env": {"layout": "tolman"}}, ["env=tolman", "seed=0"]
    )
    record = read_run_record(tmp_path)
    assert merged_overrides(record, ["trials=9", "resume=true", "seed=0"]) == [
        "env=tolman",
        "seed=0",
        "trials=9",
    ]
    diff = config_differences(record["config"], {"seed": 1, "trials": 30, "env": {"layout": "blodgett"}})
    assert diff == [
        "env.layout: run has 'tolman', now 'blodgett'",
        "seed: run has 0, now 1",
    ]  # trials may change
    (tmp_path / "run.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="is not a torchrl-ratslam run record"):
        read_run_record(tmp_path)
    with pytest.raises(ValueError, match="nothing to resume: .* holds no run.json"):
        read_run_record(tmp_path / "nowhere")


def test_csv_logs_lose_the_rows_after_the_checkpoint_and_torn_lines(tmp_path):
    f = tmp_path / "train" / "scalars" / "reward.csv"
    f.parent.mkdir(parents=True)
    f.write_text("0,1.5\n1,-2.0\n2,3.0\n3,4.")  # a kill tore the last line
    trim_csv_logs(tmp_path, logged=2)
    assert f.read_text() == "0,1.5\n1,-2.0\n"
    trim_csv_logs(tmp_path, logged=0)
    assert f.read_text() == ""
    f.write_text("trial,reward\n0,1.5\n1,-2.0\n2,3")  # the header stays
    trim_csv_logs(tmp_path, logged=1)
    assert f.read_text() == "trial,reward\n0,1.5\n"
