"""RatSLAM: batched == separate, determinism, save/load continuation, bad input, map files."""

from __future__ import annotations

import json
import math
import struct

import pytest
import torch

from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig
from torchrl_ratslam.ratslam.io import FORMAT_VERSION

pytestmark = pytest.mark.usefixtures("backend")  # numba kernels and tensor path alike

CFG = RatSLAMConfig(
    template_x_size=32,
    template_y_size=8,
    vt_shift_match=3,
    vt_step_match=1,
    vt_match_threshold=0.04,
    pc_dim_xy=11,
    pc_dim_th=36,
    pc_cell_x_size=0.25,
    exp_delta_pc_threshold=2.0,
    exp_loops=5,
    pc_vt_inject_energy=0.15,
    vtrans_scaling=1.0,
    vtrans_max=1.0,
    camera_fov_deg=90.0,
    camera_hz=10.0,
)


def _loop_frames(n_places: int, seed: int, laps: float = 2.0, h: int = 16, w: int = 64) -> list[torch.Tensor]:
    """Frames of a camera driving around a loop of ``n_places`` distinct places (uint8 ``(h, w)``)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, 4, n_places * 4, generator=g)
    strip = torch.nn.functional.interpolate(coarse, size=(h, n_places * 8), mode="bilinear")[0, 0]
    strip = (0.8 * strip + 0.2 * torch.rand(strip.shape, generator=g)) * 255
    frames = []
    for i in range(int(n_places * laps)):
        cols = (torch.arange(w) + 8 * (i % n_places)) % strip.shape[1]
        frames.append(strip[:, cols].to(torch.uint8))
    return frames


def _odometry(i: int, n_places: int) -> tuple[float, float]:
    """Drive a polygon: forward 1 m/s for 0.1 s per frame, turning 2*pi per lap."""
    return 1.0, 2 * math.pi / n_places * 10.0


def _run(slam: RatSLAM, frames, start: int = 0, stop: int | None = None, n_places: int = 12):
    outs = []
    for i in range(start, len(frames) if stop is None else stop):
        vt, vr = _odometry(i, n_places)
        outs.append(slam.step(frames[i], vtrans=vt, vrot=vr, dt=0.1))
    return outs


def test_loop_revisits_reuse_experiences_and_close_loop():
    frames = _loop_frames(12, seed=0, laps=3)
    slam = RatSLAM(CFG)
    outs = _run(slam, frames)
    assert int(slam.num_templates) == 12  # one template per distinct place, reused on later laps
    new_late = sum(bool(o["new_exp"]) for o in outs[24:])
    assert new_late == 0  # third lap: nothing new
    assert any(bool(o["closed_loop"]) for o in outs[12:])
    exp_ids = [int(o["exp_id"]) for o in outs]
    assert exp_ids[24:36] == exp_ids[12:24]  # same place -> same experience


def test_batched_equals_separate_streams():
    seqs = [_loop_frames(12, seed=s, laps=2) for s in (1, 2, 3)]
    # stream 2 sees a shorter loop: templates/experiences appear at different times per stream
    seqs[2] = _loop_frames(7, seed=4, laps=24 / 7)[:24]
    batched = RatSLAM(CFG, batch_size=(3,))
    singles = [RatSLAM(CFG) for _ in range(3)]
    vtrans = torch.tensor([1.0, 0.5, 1.5])
    vrot = torch.tensor([0.3, -0.2, 0.9])
    for i in range(24):
        img = torch.stack([s[i] for s in seqs])
        ob = batched.step(img, vtrans=vtrans, vrot=vrot, dt=0.1)
        for b, slam in enumerate(singles):
            os_ = slam.step(seqs[b][i], vtrans=float(vtrans[b]), vrot=float(vrot[b]), dt=0.1)
            for key in ("template_id", "new_template", "exp_id", "new_exp", "num_templates", "num_exps"):
                assert ob[key][b].item() == os_[key].item(), (i, b, key)
            for key in ("pc_centre", "pose"):
                assert torch.allclose(ob[key][b], os_[key], atol=1e-5), (i, b, key)
    assert batched.num_templates.tolist() != [batched.num_templates[0].item()] * 3


def test_visual_odometry_used_without_odometry():
    frames = _loop_frames(12, seed=5, laps=1)
    slam = RatSLAM(CFG)
    outs = [slam.step(f) for f in frames]
    assert float(outs[0]["vtrans"]) == 0.0
    # frame i+1 is frame i with its content moved 8 pixels left (a clockwise pan):
    # vrot = -8 * 90/64 deg * 10 Hz
    assert float(outs[3]["vrot"]) == pytest.approx(-8 * 90 / 64 * 10 * math.pi / 180, rel=1e-5)


def test_deterministic():
    frames = _loop_frames(12, seed=6, laps=2)
    a = _run(RatSLAM(CFG), frames)
    b = _run(RatSLAM(CFG), frames)
    for x, y in zip(a, b, strict=True):
        for k in x.keys():
            assert torch.equal(x[k], y[k])


def test_save_load_continues_bit_exactly(tmp_path):
    frames = _loop_frames(12, seed=7, laps=3)
    ref = RatSLAM(CFG, batch_size=(2,))
    pair = [torch.stack([f, f.flip(1)]) for f in frames]
    ref_out = [ref.step(p, vtrans=1.0, vrot=0.5, dt=0.1) for p in pair]
    first = RatSLAM(CFG, batch_size=(2,))
    for p in pair[:17]:
        first.step(p, vtrans=1.0, vrot=0.5, dt=0.1)
    path = first.save(tmp_path / "map.safetensors")
    assert [p.name for p in tmp_path.iterdir()] == ["map.safetensors"]  # no temporary file left
    resumed = RatSLAM.load(path)
    for i, p in enumerate(pair[17:], start=17):
        out = resumed.step(p, vtrans=1.0, vrot=0.5, dt=0.1)
        for k in out.keys():
            assert torch.equal(out[k], ref_out[i][k]), (i, k)
    assert torch.equal(resumed.pose_cells.activity, ref.pose_cells.activity)


def _state_copy(slam: RatSLAM) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in slam.state_dict().items()}


def _same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(image=torch.zeros(16, 64, dtype=torch.uint8)), "image: shape"),
        (dict(image=torch.zeros(3, 16, 64, dtype=torch.uint8)), "image: shape"),
        (dict(image=torch.zeros(2, 16, 64, 4, dtype=torch.uint8)), "3 channels"),
        (dict(image=torch.zeros(2, 16, 64, dtype=torch.int32)), "dtype"),
        (dict(image=torch.full((2, 16, 64), float("nan"))), "NaN"),
        (dict(image=torch.full((2, 16, 64), 200.0)), r"\[0, 1\]"),
        (dict(image=torch.zeros(2, 16, 32, dtype=torch.uint8)), "differs from the first frame"),
        (dict(vtrans=torch.tensor([1.0, float("nan")])), "vtrans: contains NaN"),
        (dict(vrot=float("inf")), "vrot: contains NaN or inf"),
        (dict(dt=-0.1), "dt: negative"),
        (dict(vtrans=torch.ones(3)), "vtrans: shape"),
        (dict(frozen=torch.tensor([1, 0])), "frozen"),
    ],
)
def test_bad_input_raises_and_leaves_state_unchanged(kwargs, match):
    slam = RatSLAM(CFG, batch_size=(2,))
    frames = _loop_frames(12, seed=8, laps=1)
    for f in frames[:5]:
        slam.step(torch.stack([f, f]), vtrans=1.0, vrot=0.1, dt=0.1)
    before = _state_copy(slam)
    args = dict(image=torch.stack([frames[5], frames[5]]), vtrans=1.0, vrot=0.1, dt=0.1)
    args.update(kwargs)
    image = args.pop("image")
    with pytest.raises(ValueError, match=match):
        slam.step(image, **args)
    assert _same_state(before, slam.state_dict())


def test_frozen_map_localises_without_growing():
    frames = _loop_frames(12, seed=9, laps=1)
    slam = RatSLAM(CFG)
    _run(slam, frames)
    n_t, n_e = int(slam.num_templates), int(slam.num_exps)
    others = _loop_frames(12, seed=10, laps=1)
    for f in others[:5] + frames[:5]:
        out = slam.step(f, vtrans=1.0, vrot=0.5, dt=0.1, frozen=True)
        assert not bool(out["new_template"]) and not bool(out["new_exp"])
    assert (int(slam.num_templates), int(slam.num_exps)) == (n_t, n_e)


def test_teleport_makes_no_link_and_relocalises():
    frames = _loop_frames(12, seed=11, laps=1)
    slam = RatSLAM(CFG)
    outs = _run(slam, frames)
    links_before = int(slam.experience_map.num_links[0])
    exps_before = int(slam.num_exps)
    slam.teleport()
    out = slam.step(frames[6], vtrans=0.0, vrot=0.0, dt=0.1)  # dropped at place 6, far from where it was
    assert int(out["exp_id"]) == int(outs[6]["exp_id"]) and not bool(out["new_exp"])
    assert int(slam.experience_map.num_links[0]) == links_before  # no link across the jump
    assert int(slam.num_exps) == exps_before
    cell = slam.pose_cells.vt_cell[0, int(out["template_id"])]
    half = torch.tensor([5.5, 5.5, 18.0])
    d = torch.remainder(out["pc_centre"] - cell + half, 2 * half) - half
    assert float(d.abs().max()) < 1.0  # packet re-seeded at the view's cell
    nxt = slam.step(frames[7], vtrans=1.0, vrot=2 * math.pi / 12 * 10.0, dt=0.1)  # drives on: linked again
    assert int(slam.experience_map.num_links[0]) == links_before + 1
    assert slam.experience_map.links(0)[-1].tolist() == [int(outs[6]["exp_id"]), int(nxt["exp_id"])]


# ------------------------------------------------------------------------------------ map files
def _saved(tmp_path):
    slam = RatSLAM(CFG)
    _run(slam, _loop_frames(12, seed=12, laps=1))
    return slam, slam.save(tmp_path / "map.safetensors")


def test_truncated_file_raises(tmp_path):
    _, path = _saved(tmp_path)
    data = path.read_bytes()
    for cut in (4, 40, len(data) // 2, len(data) - 3):
        bad = tmp_path / f"cut{cut}.safetensors"
        bad.write_bytes(data[:cut])
        with pytest.raises(ValueError, match="truncated|corrupt"):
            RatSLAM.load(bad)


def test_corrupted_header_raises(tmp_path):
    _, path = _saved(tmp_path)
    data = bytearray(path.read_bytes())
    data[10:20] = b"\xff" * 10
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupt|not a torchrl_ratslam map"):
        RatSLAM.load(bad)


def test_foreign_and_newer_files_raise(tmp_path):
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"weight": torch.zeros(3)}, str(foreign), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="not a torchrl_ratslam map"):
        RatSLAM.load(foreign)
    _, path = _saved(tmp_path)
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"]["format_version"] = str(FORMAT_VERSION + 1)
    raw = json.dumps(header).encode()
    raw += b" " * ((8 - len(raw) % 8) % 8)
    newer = tmp_path / "newer.safetensors"
    newer.write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + n :])
    with pytest.raises(ValueError, match="newer than this package"):
        RatSLAM.load(newer)
    with pytest.raises(ValueError, match="does not exist"):
        RatSLAM.load(tmp_path / "missing.safetensors")


def test_failed_save_keeps_previous_file(tmp_path, monkeypatch):
    slam, path = _saved(tmp_path)
    before = path.read_bytes()
    import torchrl_ratslam.ratslam.io as io

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(io, "save_file", boom)
    with pytest.raises(OSError):
        slam.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.safetensors"]


def test_map_file_holds_no_pickle(tmp_path):
    _, path = _saved(tmp_path)
    data = path.read_bytes()
    assert b"\x80\x04" not in data[:64] and b"pickle" not in data
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    assert header["__metadata__"]["format"] == "torchrl_ratslam.map"
    assert "local_view.templates" in header and "experience_map.link_src" in header


def test_float64_and_rgb_and_float_images():
    slam = RatSLAM(CFG, dtype=torch.float64)
    f = _loop_frames(12, seed=13, laps=1)[0]
    rgb = torch.stack([f, f, f], -1)
    out = slam.step(rgb, vtrans=0.0, vrot=0.0, dt=0.1)
    assert out["pose"].dtype == torch.float64
    out2 = slam.step(rgb.float() / 255.0, vtrans=0.0, vrot=0.0, dt=0.1)
    assert int(out2["template_id"]) == 0 and float(out2["vt_error"]) < 1e-6


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_map_is_in_metres_and_radians_in_both_dtypes(dtype):
    """A first lap of distinct places never closes a loop, so the links form a chain whose lengths sum
    to the distance driven between the first and the last experience: 0.1 m per frame. The reported
    ``vtrans``/``vrot`` are the odometry given (float64 maps once reported pose-cell units)."""
    n = 12
    frames = _loop_frames(n, seed=3, laps=1.0)
    slam = RatSLAM(CFG, dtype=dtype)
    outs = _run(slam, frames, n_places=n)
    em = slam.experience_map
    links = em.links(0)
    assert links[:, 1].tolist() == list(range(1, int(em.num_exps[0])))  # a chain, no loop closure
    created = [i for i, o in enumerate(outs) if bool(o["new_exp"])]
    driven = 0.1 * (created[-1] - created[0])  # metres between the first and the last creation
    assert float(em.link_d[0, : len(links)].sum()) == pytest.approx(driven, rel=1e-5)
    vt, vr = _odometry(0, n)
    assert float(outs[-1]["vtrans"]) == pytest.approx(vt, rel=1e-6)
    assert float(outs[-1]["vrot"]) == pytest.approx(vr, rel=1e-6)
    # the map turned by the odometry's rotation: 2 pi / n per frame between consecutive experiences
    th = em.poses(0)[:, 2].double()
    steps = torch.remainder(th[1:] - th[:-1], 2 * math.pi)
    turn = 2 * math.pi / n * (created[1] - created[0])
    assert torch.allclose(steps, torch.full_like(steps, turn), atol=1e-4)


def test_plot_pose_cells_draws_into_given_axes():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    slam = RatSLAM(CFG)
    _run(slam, _loop_frames(12, seed=2, laps=0.5), n_places=12)
    fig, axes = plt.subplots(1, 3)
    got_fig, got_axes = slam.plot_pose_cells(0, ax=axes)
    assert got_fig is fig and list(got_axes) == list(axes)
    assert all(len(a.images) == 1 for a in axes)  # one max projection in each given axis
    plt.close(fig)


def test_python_float_odometry_keeps_double_precision():
    slam = RatSLAM(CFG, dtype=torch.float64)
    out = slam.step(_loop_frames(12, seed=1)[0], vtrans=0.1, vrot=0.3, dt=0.1)
    assert float(out["vtrans"]) == 0.1 and float(out["vrot"]) == 0.3  # not 0.10000000149 (float32 0.1)
    assert float(slam.experience_map.accum_time[0]) in (0.0, 0.1)


def test_default_configuration_is_warning_free():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RatSLAM()
        slam = RatSLAM("openratslam", dtype=torch.float64)
        slam.step(None, vtrans=0.1, vrot=0.0, dt=0.1)
        slam.step(torch.zeros(60, 80, dtype=torch.uint8), vtrans=0.1, vrot=0.0, dt=0.1)


def test_inactive_streams_are_untouched_and_clear_restarts():
    frames = _loop_frames(12, seed=14, laps=1)
    slam = RatSLAM(CFG, batch_size=(2,))
    ref = RatSLAM(CFG)
    for i, f in enumerate(frames):
        other = frames[(i * 5) % 12]
        active = torch.tensor([True, i % 3 != 0])
        slam.step(torch.stack([f, other]), vtrans=1.0, vrot=0.5, dt=0.1, active=active)
        if i % 3 != 0:
            ref.step(other, vtrans=1.0, vrot=0.5, dt=0.1)
    # stream 1 equals a single instance that only ever saw the active frames
    assert int(slam.num_templates[1]) == int(ref.num_templates)
    assert int(slam.num_exps[1]) == int(ref.num_exps)
    assert torch.allclose(slam.pose_cells.activity[1], ref.pose_cells.activity[0], atol=1e-6)
    n0 = int(slam.num_exps[0])
    slam.clear(torch.tensor([False, True]))
    assert slam.num_templates.tolist()[1] == 0 and slam.num_exps.tolist() == [n0, 0]
    out = slam.step(torch.stack([frames[0], frames[0]]), vtrans=0.0, vrot=0.0, dt=0.1)
    assert out["new_template"].tolist() == [False, True] and out["exp_id"][1].item() == 0


def test_step_odometry_equals_odometry_only_steps():
    frames = _loop_frames(12, seed=8, laps=1)
    pair = [torch.stack([f, f.flip(1)]) for f in frames]
    g = torch.Generator().manual_seed(8)
    vt = torch.rand(2, 5, generator=g) * 2
    vr = torch.rand(2, 5, generator=g) - 0.5
    act = torch.tensor([True, False])
    ref, fast = RatSLAM(CFG, batch_size=(2,)), RatSLAM(CFG, batch_size=(2,))
    for i in range(4):
        for slam in (ref, fast):
            slam.step(pair[i], vtrans=1.0, vrot=0.3, dt=0.1)
        for f in range(5):
            ref.step(None, vtrans=vt[:, f], vrot=vr[:, f], dt=0.1, active=act if i == 2 else None)
        centre = fast.step_odometry(vt, vr, 0.1, active=act if i == 2 else None)
        assert _same_state(_state_copy(ref), _state_copy(fast)), i
        assert torch.equal(centre, ref.pose_cells.centre)
    assert ref.frame.tolist() == [4 + 20, 4 + 15]  # stream 1 was inactive for one batch of 5 frames


def test_step_odometry_rejects_bad_input_before_changing_state():
    slam = RatSLAM(CFG, batch_size=(2,))
    slam.step(torch.stack(_loop_frames(12, seed=9, laps=1)[:2]), vtrans=1.0, vrot=0.0, dt=0.1)
    before = _state_copy(slam)
    for kwargs, match in (
        (dict(vtrans=torch.ones(2, 3), vrot=torch.ones(2, 4)), "vrot"),
        (dict(vtrans=torch.ones(3, 3), vrot=torch.ones(3, 3)), "vtrans"),
        (dict(vtrans=torch.ones(2, 3), vrot=torch.ones(2, 3), dt=-1.0), "dt"),
        (dict(vtrans=torch.full((2, 3), float("nan")), vrot=torch.ones(2, 3)), "vtrans"),
    ):
        with pytest.raises(ValueError, match=match):
            slam.step_odometry(**kwargs)
        assert _same_state(before, _state_copy(slam))


def test_step_flat_matches_step():
    frames = _loop_frames(12, seed=10, laps=1)
    a, b = RatSLAM(CFG, batch_size=(2, 1)), RatSLAM(CFG, batch_size=(2, 1))
    for f in frames[:6]:
        img = torch.stack([f, f.flip(1)])[:, None]
        td = a.step(img, vtrans=1.0, vrot=0.2, dt=0.1)
        flat = b.step_flat(img, vtrans=1.0, vrot=0.2, dt=0.1)
        assert td.batch_size == torch.Size([2, 1]) and set(flat) == set(td.keys())
        for k, v in flat.items():
            assert v.shape[0] == 2 and torch.equal(v, td[k].reshape(2, *v.shape[1:])), k
