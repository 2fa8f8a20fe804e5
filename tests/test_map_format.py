"""Map files of format version 1 (committed, written by the version-1 code) still load and continue
exactly as the current code does without stopping."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_slam import CFG, _loop_frames
from test_transform import _maze_env, _walk

from torchrl_ratslam.ratslam import RatSLAM
from torchrl_ratslam.ratslam.io import read_metadata, tensors_checksum

V1 = Path(__file__).parent / "data" / "map_v1"


def test_v1_slam_map_loads_and_continues_as_an_uninterrupted_run():
    path = V1 / "slam_b2_f32.safetensors"
    assert read_metadata(path)["format_version"] == "1"
    frames = [torch.stack([f, f.flip(1)]) for f in _loop_frames(12, seed=7, laps=3)]
    ref = RatSLAM(CFG, batch_size=(2,))
    ref_out = [ref.step(p, vtrans=1.0, vrot=0.5, dt=0.1) for p in frames]
    resumed = RatSLAM.load(path)
    assert resumed.num_templates.tolist() == ref_out[16]["num_templates"].tolist()
    assert resumed.num_exps.tolist() == ref_out[16]["num_exps"].tolist()
    for i, p in enumerate(frames[17:], start=17):
        out = resumed.step(p, vtrans=1.0, vrot=0.5, dt=0.1)
        for k in out.keys():
            assert torch.equal(out[k], ref_out[i][k]), (i, k)
    assert int(resumed.num_exps.sum()) > 10  # the continuation did map something
    assert torch.equal(resumed.experience_map.exp_pose, ref.experience_map.exp_pose)


def test_v1_transform_map_loads_and_continues_as_an_uninterrupted_run():
    acts = torch.randint(0, 4, (60,), generator=torch.Generator().manual_seed(6))
    ref = _maze_env("blodgett")
    _, ref_nodes = _walk(ref, ref.reset(), acts)
    env = _maze_env("blodgett")
    td = env.reset()
    env.transform.load(V1 / "transform_blodgett.safetensors")
    robot = json.loads((V1 / "transform_blodgett_cells.json").read_text())
    for name, value in robot.items():  # put the robot where the version-1 run left it
        getattr(env.base_env.core, name)[:] = value
    _, nodes = _walk(env, td, acts[30:])
    assert nodes == ref_nodes[30:]
    assert len(set(nodes)) > 3


def _rewrite(path, out, edit_meta=None, drop=None):
    """A copy of map file ``path`` with its metadata edited and / or tensor ``drop`` removed."""
    from safetensors.torch import load_file, save_file

    from torchrl_ratslam.ratslam.io import read_metadata

    meta = dict(read_metadata(path))
    if edit_meta:
        edit_meta(meta)
    tensors = {k: v for k, v in load_file(str(path)).items() if k != drop}
    if "checksum" in meta:
        meta["checksum"] = tensors_checksum(tensors)
    save_file(tensors, str(out), metadata=meta)
    return out


def test_version_2_files_describe_every_field_and_must_hold_them_all(tmp_path):
    slam = RatSLAM(CFG, batch_size=(2,))
    frames = [torch.stack([f, f.flip(1)]) for f in _loop_frames(12, seed=7, laps=1)]
    for p in frames:
        slam.step(p, vtrans=1.0, vrot=0.5, dt=0.1)
    path = slam.save(tmp_path / "map.safetensors")
    meta = read_metadata(path)
    assert meta["format_version"] == "2"
    fields = json.loads(meta["fields"])
    assert set(fields) == set(slam.state_dict())
    assert fields["experience_map.exp_pose"].startswith("(B, N, 3) float: map pose")
    assert fields["slam.frame"].startswith("(B,) int64")
    # a version-2 file without a declared field is refused (a version-1 file may lack vt_delta_rad)
    short = _rewrite(path, tmp_path / "short.safetensors", drop="pose_cells.vt_delta_rad")
    with pytest.raises(ValueError, match="disagree on 'pose_cells.vt_delta_rad'"):
        RatSLAM.load(short)

    def undescribe(m):
        f = json.loads(m["fields"])
        del f["pose_cells.vt_delta_rad"]
        m["fields"] = json.dumps(f)

    consistent = _rewrite(path, tmp_path / "c.safetensors", undescribe, drop="pose_cells.vt_delta_rad")
    with pytest.raises(ValueError, match=r"\(format_version 2\) is missing 'pose_cells.vt_delta_rad'"):
        RatSLAM.load(consistent)

    def as_v1(m):
        m["format_version"] = "1"
        del m["fields"]

    v1 = _rewrite(path, tmp_path / "v1.safetensors", as_v1, drop="pose_cells.vt_delta_rad")
    assert RatSLAM.load(v1).pose_cells.vt_delta_rad.tolist() == [0.0, 0.0]
    nofields = _rewrite(path, tmp_path / "nofields.safetensors", lambda m: m.pop("fields"))
    with pytest.raises(ValueError, match="needs the 'fields' metadata"):
        RatSLAM.load(nofields)


def test_every_flipped_data_bit_is_refused_and_stale_temporaries_go(tmp_path):
    import os
    import random
    import stat

    slam = RatSLAM(CFG)
    for f in _loop_frames(12, seed=3, laps=1):
        slam.step(f, vtrans=1.0, vrot=0.5, dt=0.1)
    stale = tmp_path / ".map.safetensors.abc123.tmp"  # left by a save that was killed
    stale.write_bytes(b"x" * 1000)
    path = slam.save(tmp_path / "map.safetensors")
    assert not stale.exists()
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask  # not mkstemp's 0600
    data = path.read_bytes()
    header_end = 8 + int.from_bytes(data[:8], "little")
    rng = random.Random(0)
    for i in range(20):
        pos = rng.randrange(header_end, len(data))
        bad = bytearray(data)
        bad[pos] ^= 1 << rng.randrange(8)
        p = tmp_path / f"flip{i}.safetensors"
        p.write_bytes(bytes(bad))
        with pytest.raises(ValueError, match="is damaged: its data do not match the checksum"):
            RatSLAM.load(p)
