"""Per-stream RatSLAM parameters: a population of parameter sets as the streams of one batched RatSLAM.

The key property, on both backends: stream ``b`` of ``RatSLAM(cfg, batch_size=3, stream_params=...)``
computes exactly (bit for bit) what a separate ``RatSLAM(slam.stream_config(b))`` computes on the same
frames, while the streams' parameter values make them behave clearly differently.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchrl_ratslam.envs.tours import Tour
from torchrl_ratslam.ratslam import PER_STREAM_KEYS, Multisession, RatSLAM, RatSLAMConfig, merge_into

pytestmark = pytest.mark.usefixtures("backend")  # numba kernels and tensor path alike

#: small grid and templates so a 52-frame tour runs in well under a second per RatSLAM
CFG = RatSLAMConfig(
    template_x_size=32,
    template_y_size=8,
    vt_shift_match=3,
    vt_step_match=1,
    vt_match_threshold=0.03,
    pc_dim_xy=21,
    pc_cell_x_size=0.1,
    pc_vt_inject_energy=0.15,
    exp_delta_pc_threshold=2.0,
    exp_loops=5,
    camera_fov_deg=360.0,
    camera_hz=5.0,
    vtrans_scaling=1.0,
    vtrans_max=1.0,
)

#: three values of each key, chosen so that the streams behave clearly differently
VALUES = {
    "vt_match_threshold": [0.01, 0.03, 0.08],
    "pc_vt_inject_energy": [0.02, 0.15, 0.6],
    "exp_delta_pc_threshold": [0.5, 2.0, 5.0],
    "pc_cell_x_size": [0.05, 0.1, 0.3],
    "vtrans_scaling": [0.5, 3.0, 20.0],
    "vtrans_max": [0.005, 0.03, 2.0],  # profile errors here are ~0.01: streams 0 and 1 are capped at times
}
_VO_KEYS = ("vtrans_scaling", "vtrans_max")  # used only without given odometry (visual odometry)
_FLOATS = ("vt_rad", "vt_error", "pc_centre", "pose", "vtrans", "vrot")


@pytest.fixture(scope="module")
def tour() -> dict[str, np.ndarray]:
    """52 frames (32 x 128 panoramas) of 0.3 laps of the small lab loop, with their odometry."""
    return Tour.rectangle_loop("small", "ccw", laps=0.3, fps=5.0, height=32, width=128).arrays()


def _same(x: torch.Tensor, y: torch.Tensor) -> bool:
    """Equal bit for bit, NaN where the other has NaN."""
    return (
        x.shape == y.shape
        and torch.equal(torch.isnan(x), torch.isnan(y))
        and torch.equal(x.nan_to_num(0.0), y.nan_to_num(0.0))
    )


def _run_population(tour, stream_params: dict, odometry: bool) -> tuple[RatSLAM, list[RatSLAM], list]:
    """The B=3 population and three separate B=1 runs of its stream configs on the same frames; asserts
    that every output of every frame is the same bit for bit, and returns both and the batched outputs."""
    pop = RatSLAM(CFG, batch_size=3, stream_params=stream_params)
    singles = [RatSLAM(pop.stream_config(b)) for b in range(3)]
    outs = []
    for i in range(tour["image"].shape[0]):
        img = torch.from_numpy(tour["image"][i])
        kw = {}
        if odometry:
            kw = {
                "vtrans": float(tour["vtrans"][i]),
                "vrot": float(tour["vrot"][i]),
                "dt": float(tour["dt"][i]),
            }
        ob = pop.step(img.expand(3, *img.shape).contiguous(), **kw)
        outs.append(ob)
        for b, single in enumerate(singles):
            os_ = single.step(img, **kw)
            for key in os_.keys():
                x, y = ob[key][b], os_[key]
                ok = _same(x, y) if key in _FLOATS else torch.equal(x, y)
                assert ok, (i, b, key, x, y)
    for b, single in enumerate(singles):
        _assert_same_final_map(pop, b, single)
    return pop, singles, outs


def _assert_same_final_map(pop: RatSLAM, b: int, single: RatSLAM) -> None:
    lv, em, pc = pop.local_view, pop.experience_map, pop.pose_cells
    lv1, em1, pc1 = single.local_view, single.experience_map, single.pose_cells
    assert int(lv.num_templates[b]) == int(lv1.num_templates[0])
    n, nl = int(em1.num_exps[0]), int(em1.num_links[0])
    assert int(em.num_exps[b]) == n and int(em.num_links[b]) == nl
    assert torch.equal(em.exp_pose[b, :n], em1.exp_pose[0, :n])
    assert torch.equal(em.exp_pc[b, :n], em1.exp_pc[0, :n])
    for f in ("link_src", "link_dst", "link_d", "link_heading", "link_facing"):
        assert torch.equal(em.state[f][b, :nl], em1.state[f][0, :nl]), f
    assert torch.equal(pc.activity[b], pc1.activity[0])
    nt = int(lv1.num_templates[0])
    assert torch.equal(lv.templates[b, :nt], lv1.templates[0, :nt])


def test_keys_are_the_documented_six():
    assert PER_STREAM_KEYS == (
        "vt_match_threshold",
        "pc_vt_inject_energy",
        "exp_delta_pc_threshold",
        "pc_cell_x_size",
        "vtrans_scaling",
        "vtrans_max",
    )


def test_all_keys_at_once_equal_separate_runs(tour):
    """Odometry given: the four keys that act with it, all at once."""
    sp = {k: v for k, v in VALUES.items() if k not in _VO_KEYS}
    pop, singles, _ = _run_population(tour, sp, odometry=True)
    for b in range(3):
        for k, v in sp.items():
            assert getattr(pop.stream_config(b), k) == v[b]
    # the thresholds make clearly different maps: fewer templates and experiences as they grow
    nt, ne = pop.num_templates.tolist(), pop.num_exps.tolist()
    assert nt[0] > nt[1] > nt[2] and ne[0] > ne[1] > ne[2], (nt, ne)


@pytest.mark.parametrize("key", [k for k in PER_STREAM_KEYS if k not in _VO_KEYS])
def test_each_key_alone_equals_separate_runs_and_changes_behaviour(tour, key):
    pop, singles, outs = _run_population(tour, {key: VALUES[key]}, odometry=True)
    centres = torch.stack([o["pc_centre"] for o in outs])  # (T, 3, 3)
    if key == "vt_match_threshold":
        assert len(set(pop.num_templates.tolist())) == 3
    elif key == "exp_delta_pc_threshold":
        assert len(set(pop.num_exps.tolist())) == 3
    else:  # the packet moves differently: no two streams share their centre trajectory
        for a, b in ((0, 1), (0, 2), (1, 2)):
            assert not torch.equal(centres[:, a], centres[:, b]), (key, a, b)


def test_path_integration_uses_each_streams_cell_size():
    """One frame of pure translation from the grid centre, heading layer 0 (+x): the packet moves
    ``vtrans * dt / pc_cell_x_size`` cells along x (hand-worked: 0.1 m / 0.05, 0.1, 0.2 m per cell)."""
    cfg = CFG.replace(pc_dim_th=36, pc_vt_inject_energy=0.0)
    slam = RatSLAM(cfg, batch_size=3, stream_params={"pc_cell_x_size": [0.05, 0.1, 0.2]})
    start = torch.tensor([[10, 10, 0]] * 3)
    slam.pose_cells.reset(cell=start)
    before = slam.pose_cells.step(torch.zeros(3), torch.zeros(3), torch.ones(3))  # settle the packet
    after = slam.pose_cells.step(torch.full((3,), 0.1), torch.zeros(3), torch.ones(3))
    moved = (after[:, 0] - before[:, 0]).tolist()
    assert moved == pytest.approx([2.0, 1.0, 0.5], abs=0.05)


def test_visual_odometry_keys_equal_separate_runs_and_follow_the_closed_form(tour):
    """Without odometry: each stream's vtrans is ``min(e * vtrans_scaling, vtrans_max)`` of the same
    profile error ``e`` (the frames are the same for all streams)."""
    sp = {k: VALUES[k] for k in _VO_KEYS}
    pop, singles, outs = _run_population(tour, sp, odometry=False)
    vt = torch.stack([o["vtrans"] for o in outs]).double()  # (T, 3)
    # stream 2 has the largest cap: where it is not capped, its vtrans / 20 is the profile error e
    err = vt[:, 2] / 20.0
    free = vt[:, 2] < 2.0
    assert int(free.sum()) > 10
    for b in range(2):
        s, m = VALUES["vtrans_scaling"][b], VALUES["vtrans_max"][b]
        expect = torch.clamp(err[free] * s, max=m)
        assert torch.allclose(vt[free, b], expect, rtol=1e-5, atol=1e-7), b
        capped = vt[:, b] == torch.tensor(m, dtype=torch.float32).double()
        assert 0 < int(capped.sum()) < len(capped) - 1, b  # the cap acts on some frames, not all
        assert bool((vt[:, b] <= m + 1e-7).all())


def test_no_stream_params_matches_default_and_from_equal_configs():
    slam = RatSLAM(CFG, batch_size=2)
    assert slam.stream_params == {} and slam.stream_config(1) is CFG
    same = RatSLAM.from_configs([CFG, CFG.replace()])
    assert same.stream_params == {} and same.num_streams == 2 and same.config == CFG


# ------------------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "stream_params,match",
    [
        (
            {"exp_loops": [1, 2, 3]},
            r"'exp_loops' cannot vary per stream; allowed keys: \['vt_match_threshold'",
        ),
        ({"vt_match_threshold": [0.01, 0.02]}, r"stream_params\['vt_match_threshold'\].*expected 3 values"),
        ({"vtrans_max": np.zeros((3, 1))}, r"stream_params\['vtrans_max'\].*expected 3 values"),
        ({"vt_match_threshold": [0.01, -0.02, 0.03]}, r"\[1\]: RatSLAMConfig.vt_match_threshold = -0.02"),
        (
            {"pc_cell_x_size": [0.1, 0.1, 0.0]},
            r"\[2\]: RatSLAMConfig.pc_cell_x_size = 0.0: expected a number > 0",
        ),
        (
            {"pc_vt_inject_energy": [0.1, float("nan"), 0.1]},
            r"stream_params\['pc_vt_inject_energy'\]\[1\] is NaN",
        ),
        ({"vtrans_scaling": [1.0, math.inf, 1.0]}, r"RatSLAMConfig.vtrans_scaling = inf: expected a finite"),
        ({"vtrans_scaling": ["a", "b", "c"]}, r"stream_params\['vtrans_scaling'\] has dtype"),
        ({"vtrans_scaling": [True, False, True]}, r"stream_params\['vtrans_scaling'\] has dtype bool"),
        ([("vt_match_threshold", [0.1] * 3)], r"stream_params must be a mapping"),
    ],
)
def test_bad_stream_params_raise_naming_the_key(stream_params, match):
    with pytest.raises(ValueError, match=match):
        RatSLAM(CFG, batch_size=3, stream_params=stream_params)


def test_stream_params_accept_lists_arrays_tensors_scalars_and_the_batch_shape():
    slam = RatSLAM(
        CFG,
        batch_size=(2, 2),
        stream_params={
            "vt_match_threshold": [0.01, 0.02, 0.03, 0.04],
            "vtrans_max": np.array([[1.0, 2.0], [3.0, 4.0]]),
            "pc_cell_x_size": torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float32),
            "exp_delta_pc_threshold": 3,
        },
    )
    sp = slam.stream_params
    assert list(sp) == ["vt_match_threshold", "exp_delta_pc_threshold", "pc_cell_x_size", "vtrans_max"]
    assert sp["vtrans_max"].tolist() == [1.0, 2.0, 3.0, 4.0]
    assert sp["exp_delta_pc_threshold"].tolist() == [3.0] * 4
    assert slam.stream_config(3).pc_cell_x_size == float(np.float32(0.4))
    assert slam.stream_config(2).vt_match_threshold == 0.03
    with pytest.raises(ValueError, match=r"stream_config: b = 4: expected a stream index in \[0, 4\)"):
        slam.stream_config(4)


def test_from_configs():
    configs = [CFG.replace(vt_match_threshold=t, vtrans_max=1.0) for t in (0.01, 0.05, 0.02)]
    pop = RatSLAM.from_configs(configs, backend="torch")
    assert pop.config == configs[0] and pop.num_streams == 3 and pop.backend == "torch"
    assert list(pop.stream_params) == ["vt_match_threshold"]  # vtrans_max is the same everywhere
    assert [pop.stream_config(b) for b in range(3)] == configs
    assert tuple(RatSLAM.from_configs(configs + configs[:1], batch_size=(2, 2)).batch_size) == (2, 2)
    with pytest.raises(ValueError, match=r"configs\[2\].exp_loops = 3 .* exp_loops cannot vary per stream"):
        RatSLAM.from_configs([CFG, CFG, CFG.replace(exp_loops=3)])
    with pytest.raises(ValueError, match="non-empty sequence"):
        RatSLAM.from_configs([])
    with pytest.raises(ValueError, match=r"configs\[1\] is a str"):
        RatSLAM.from_configs([CFG, "irat"])
    with pytest.raises(ValueError, match="batch_size"):
        RatSLAM.from_configs(configs, batch_size=2)


# ------------------------------------------------------------------------------------ files and merging
def test_save_load_keeps_stream_params_and_continues_exactly(tour, tmp_path):
    sp = {k: v for k, v in VALUES.items() if k not in _VO_KEYS}
    imgs = torch.from_numpy(tour["image"][:30])
    kw = [{"vtrans": float(tour["vtrans"][i]), "vrot": float(tour["vrot"][i]), "dt": 0.2} for i in range(30)]
    ref = RatSLAM(CFG, batch_size=3, stream_params=sp)
    ref_out = [ref.step(imgs[i].expand(3, -1, -1).contiguous(), **kw[i]) for i in range(30)]
    first = RatSLAM(CFG, batch_size=3, stream_params=sp)
    for i in range(15):
        first.step(imgs[i].expand(3, -1, -1).contiguous(), **kw[i])
    path = first.save(tmp_path / "pop.safetensors")
    resumed = RatSLAM.load(path)
    assert {k: v.tolist() for k, v in resumed.stream_params.items()} == sp
    for i in range(15, 30):
        out = resumed.step(imgs[i].expand(3, -1, -1).contiguous(), **kw[i])
        for k in out.keys():
            assert _same(out[k].double(), ref_out[i][k].double()), (i, k)
    # a map without stream_params carries no such entry (the format of earlier files) and loads without
    plain = RatSLAM(CFG)
    plain.step(imgs[0], **kw[0])
    from torchrl_ratslam.ratslam.io import read_metadata

    assert "stream_params" not in read_metadata(plain.save(tmp_path / "plain.safetensors"))
    assert RatSLAM.load(tmp_path / "plain.safetensors").stream_params == {}
    assert json.loads(read_metadata(path)["stream_params"])["pc_cell_x_size"] == VALUES["pc_cell_x_size"]


def test_merging_refuses_maps_with_stream_params(tour):
    img = torch.from_numpy(tour["image"][0])
    pop = RatSLAM(CFG, batch_size=2, stream_params={"vt_match_threshold": [0.01, 0.05]})
    pop.step(img.expand(2, -1, -1).contiguous(), vtrans=0.0, vrot=0.0, dt=0.2)
    plain = RatSLAM(CFG)
    plain.step(img, vtrans=0.0, vrot=0.0, dt=0.2)
    with pytest.raises(ValueError, match=r"this session has per-stream parameters.*cannot be merged"):
        Multisession(pop, [plain])
    with pytest.raises(ValueError, match=r"the loaded map has per-stream parameters.*cannot be merged"):
        Multisession(RatSLAM(CFG, batch_size=2), [pop])
    with pytest.raises(ValueError, match=r"merge_into: this session has per-stream parameters"):
        merge_into(pop, plain, torch.ones(2, dtype=torch.bool), torch.zeros(2), torch.zeros(2))


def test_map_file_stream_params_are_checked(tmp_path):
    """A file whose ``stream_params`` metadata was changed is refused: by the metadata checksum, and, with
    the checksum recomputed, by the same checks as the constructor's (naming the entry and the key)."""
    from safetensors.torch import load_file, save_file

    from torchrl_ratslam.ratslam.io import metadata_checksum, read_metadata

    slam = RatSLAM(CFG, batch_size=2, stream_params={"vtrans_max": [0.5, 1.5]})
    path = slam.save(tmp_path / "pop.safetensors")
    tensors, meta = load_file(str(path)), read_metadata(path)

    def write(stream_params: str, recompute: bool):
        m = {**meta, "stream_params": stream_params}
        if recompute:
            m["metadata_checksum"] = metadata_checksum(m)
        out = tmp_path / "bad.safetensors"
        save_file(tensors, str(out), metadata=m)
        return out

    with pytest.raises(ValueError, match="is damaged: its metadata"):
        RatSLAM.load(write('{"vtrans_max": [0.5, 2.5]}', recompute=False))
    with pytest.raises(ValueError, match=r"metadata 'stream_params'.*\['vtrans_max'\].*expected 2 values"):
        RatSLAM.load(write('{"vtrans_max": [0.5, 1.5, 2.5]}', recompute=True))
    with pytest.raises(ValueError, match=r"metadata 'stream_params'.*'exp_loops' cannot vary per stream"):
        RatSLAM.load(write('{"exp_loops": [1, 2]}', recompute=True))
    with pytest.raises(ValueError, match=r"metadata 'stream_params' is not a JSON object of number lists"):
        RatSLAM.load(write('{"vtrans_max": "fast"}', recompute=True))
    ok = RatSLAM.load(write('{"vtrans_max": [0.25, 3.0]}', recompute=True))
    assert ok.stream_params["vtrans_max"].tolist() == [0.25, 3.0]
