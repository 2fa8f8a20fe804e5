"""Map files of format version 1 (committed, written by the version-1 code) still load and continue
exactly as the current code does without stopping."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from test_slam import CFG, _loop_frames
from test_transform import _maze_env

from torchrl_ratslam.ratslam import RatSLAM
from torchrl_ratslam.ratslam.io import read_metadata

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
    td = ref.reset()
    ref_nodes = []
    for a in acts:
        td = ref.step(td.set("action", a[None]))["next"]
        ref_nodes.append(int(td["node"]))
    env = _maze_env("blodgett")
    td = env.reset()
    env.transform.load(V1 / "transform_blodgett.safetensors")
    robot = json.loads((V1 / "transform_blodgett_cells.json").read_text())
    for name, value in robot.items():  # put the robot where the version-1 run left it
        getattr(env.base_env.core, name)[:] = value
    nodes = []
    for a in acts[30:]:
        td = env.step(td.set("action", a[None]))["next"]
        nodes.append(int(td["node"]))
    assert nodes == ref_nodes[30:]
    assert len(set(nodes)) > 3
