"""``MazeConfig.render_frames="last"``: the maze renders only the view after each move, and a
RatSLAMTransform with ``view_frames="last"`` gives exactly what it gives on all frames (the motion frames
are only path-integrated; image noise draws the same numbers), at a fraction of the rendering."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_ratslam.envs import BatchedMazeEnv, MazeEnv
from torchrl_ratslam.transforms import RatSLAMTransform

NOISE = {"image_std": 6.0, "range_std": 0.02, "vtrans_std": 0.01, "vrot_std": 0.01}
KEYS = ("node", "num_nodes", "known_action_mask", "possible_action_mask", "action_mask", "node_pose")


def _run(render_frames: str, noise: dict, steps: int = 60):
    base = BatchedMazeEnv(
        batch_size=2, layout="blodgett", frames_per_step=4, noise=noise, seed=3, render_frames=render_frames
    )
    env = TransformedEnv(base, RatSLAMTransform("maze", view_frames="last"))
    g = torch.Generator().manual_seed(11)
    td = env.reset()
    outs = [td.select(*KEYS).clone()]
    for _ in range(steps):
        td = env.step(td.set("action", torch.randint(0, 4, (2,), generator=g)))["next"]
        outs.append(td.select(*KEYS).clone())
    return outs, env.transform.slam.state_dict(), td["pixels"].shape


@pytest.mark.parametrize("noise", [{}, NOISE], ids=["clean", "noisy"])
def test_rendering_only_the_last_frame_changes_nothing_but_the_pixels(noise):
    every, state_all, shape_all = _run("all", noise)
    last, state_last, shape_last = _run("last", noise)
    assert shape_all == (2, 4, 64, 256) and shape_last == (2, 1, 64, 256)
    for a, b in zip(every, last, strict=True):
        for k in KEYS:
            assert torch.equal(a[k], b[k]), k
    assert state_all.keys() == state_last.keys()
    for k in state_all:
        assert torch.equal(state_all[k], state_last[k]), k
    assert int(last[-1]["num_nodes"].max()) > 5  # the walk mapped something


def test_the_last_rendered_frame_is_the_last_of_all_frames():
    kw = {"batch_size": 2, "layout": "tolman", "frames_per_step": 3, "noise": NOISE, "seed": 0}
    a, b = BatchedMazeEnv(**kw), BatchedMazeEnv(render_frames="last", **kw)
    assert tuple(b.observation_spec["pixels"].shape) == (2, 1, 64, 256)
    for env in (a, b):
        env.reset()
    act = torch.tensor([1, 2])
    ta, tb = a.step(a.reset().set("action", act))["next"], b.step(b.reset().set("action", act))["next"]
    assert torch.equal(ta["pixels"][:, -1:], tb["pixels"])
    assert torch.equal(ta["odometry"], tb["odometry"]) and tb["odometry"].shape == (2, 3, 2)
    gym = MazeEnv(layout="blodgett", frames_per_step=4, render_frames="last")
    obs, _ = gym.reset(seed=0)
    assert obs["pixels"].shape == (1, 64, 256) and gym.observation_space["pixels"].shape == (1, 64, 256)
    assert obs["odometry"].shape == (4, 2)


def test_render_frames_is_validated():
    with pytest.raises(ValueError, match="render_frames"):
        BatchedMazeEnv(batch_size=1, layout="blodgett", render_frames="some")


def test_a_run_recorded_before_render_frames_resumes_exactly(tmp_path):
    """A run recorded by an earlier version (its run.json has neither env.render_frames, rendering all F
    frames, nor transform.initial_map) resumes under today's defaults (render_frames="last") and gives the
    results of an uninterrupted run."""
    import json

    from torchrl_ratslam.train import compose_config, run

    fast = ["env=blodgett", "env.frames_per_step=3", "max_steps=30", "progress=false", "simulations=2"]
    whole = run(compose_config([*fast, "trials=3"]), tmp_path / "whole")
    old = tmp_path / "old"
    run(compose_config([*fast, "trials=2", "+env.render_frames=all"]), old)  # 3 frames per move rendered
    record = json.loads((old / "run.json").read_text())
    del record["config"]["env"]["render_frames"], record["config"]["transform"]["initial_map"]
    record["overrides"] = [o for o in record["overrides"] if "render_frames" not in o]
    (old / "run.json").write_text(json.dumps(record))
    more = run(compose_config([*fast, "trials=3", "resume=true"]), old)
    assert torch.equal(more.escape_latency, whole.escape_latency)
    assert (old / "results.csv").read_bytes() == (tmp_path / "whole" / "results.csv").read_bytes()
