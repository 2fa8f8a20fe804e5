"""The compiled CPU kernels equal the tensor-operation reference (the CUDA path) step for step."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_ratslam.ratslam import ExperienceMap, LocalViewCells, PoseCellNetwork, RatSLAM, RatSLAMConfig
from torchrl_ratslam.ratslam.cpu_kernels import resolve_backend

pytest.importorskip("numba")


def _drive_pair(preset: str, B: int, dtype, frames: int, seed: int = 0, many: int = 1):
    """The same random odometry and view-template sequence through both backends; returns the largest
    activity and centre differences seen."""
    cfg = RatSLAMConfig.from_preset(preset)
    nets = [PoseCellNetwork(cfg, batch_size=B, dtype=dtype, backend=b) for b in ("numba", "torch")]
    assert [n.backend for n in nets] == ["numba", "torch"]
    g = torch.Generator().manual_seed(seed)
    worst_a = worst_c = 0.0
    for i in range(frames):
        vt = (torch.rand(B, many, generator=g) * 2.5 - 0.5) * cfg.pc_cell_x_size
        vr = (torch.rand(B, many, generator=g) - 0.5) * 4 * cfg.pc_c_size_th
        dt = torch.ones(B, many)
        if i % 5 == 2:
            vid = torch.minimum(torch.randint(0, 6, (B,), generator=g), nets[0].num_vt)  # known or next new
            rad = torch.rand(B, generator=g, dtype=torch.float64) * math.pi
            for n in nets:
                n.on_view_template(vid, rad)
        if many == 1:
            cs = [n.step(vt[:, 0], vr[:, 0], dt[:, 0]) for n in nets]
        else:
            cs = [n.step_many(vt, vr, dt) for n in nets]
        worst_a = max(worst_a, float((nets[0].activity - nets[1].activity).abs().max()))
        d = (cs[0] - cs[1]).abs()
        dims = torch.tensor(nets[0].shape, dtype=d.dtype)
        worst_c = max(worst_c, float(torch.minimum(d, dims - d).max()))
        for n in nets:  # both keep a unit of activity
            assert abs(float(n.activity.sum()) - B) < 1e-4 * B
    return worst_a, worst_c


@pytest.mark.parametrize(
    ("preset", "B", "dtype", "tol"),
    [
        ("irat", 2, torch.float32, 1e-6),
        ("openratslam", 3, torch.float32, 1e-6),
        ("openratslam", 2, torch.float64, 1e-12),
        ("maze", 2, torch.float64, 1e-12),
    ],
)
def test_pose_cell_kernel_equals_tensor_path(preset, B, dtype, tol):
    act, centre = _drive_pair(preset, B, dtype, frames=40)
    assert act < tol
    assert centre < (1e-4 if dtype == torch.float32 else 1e-9)


def test_pose_cell_kernel_sub_torus_equals_tensor_path():
    """80 x 80 x 35 runs on the sub-torus around the packet in both implementations."""
    act, centre = _drive_pair("virtual_tour", 2, torch.float64, frames=25, seed=3)
    assert act < 1e-12 and centre < 1e-9


def test_pose_cell_kernel_step_many_equals_tensor_path():
    act, centre = _drive_pair("maze", 3, torch.float64, frames=12, seed=5, many=8)
    assert act < 1e-12 and centre < 1e-9


def test_relaxation_kernel_equals_tensor_path():
    """A random map (chain plus loop-closure links, noisy geometry, three streams of different sizes)
    relaxed for 30 passes by both implementations, one stream masked out."""
    g = torch.Generator().manual_seed(1)
    cfg = RatSLAMConfig(exp_loops=30)
    maps = [ExperienceMap(cfg, batch_size=3, dtype=torch.float64, backend=b) for b in ("numba", "torch")]
    for b, n in enumerate((12, 30, 5)):
        pose = torch.randn(n, 3, generator=g, dtype=torch.float64)
        pose[:, 2] = torch.remainder(pose[:, 2], 2 * math.pi) - math.pi
        src = torch.cat([torch.arange(n - 1), torch.randint(0, n, (n // 2,), generator=g)])
        dst = torch.cat([torch.arange(1, n), torch.randint(0, n, (n // 2,), generator=g)])
        L = src.numel()
        geo = torch.rand(3, L, generator=g, dtype=torch.float64)
        for m in maps:
            m.state.grow("N", n)
            m.state.grow("L", L)
            m.exp_pose[b, :n] = pose
            m.num_exps[b] = n
            m.link_src[b, :L], m.link_dst[b, :L] = src, dst
            m.link_d[b, :L] = geo[0] * 2
            m.link_heading[b, :L] = (geo[1] - 0.5) * 2 * math.pi
            m.link_facing[b, :L] = (geo[2] - 0.5) * 2 * math.pi
            m.num_links[b] = L
    before = maps[0].exp_pose.clone()
    mask = torch.tensor([True, True, False])
    for m in maps:
        m.relax(mask=mask)
    a, b = maps[0].exp_pose, maps[1].exp_pose
    diff = (a - b).abs()
    diff[..., 2] = torch.minimum(diff[..., 2], 2 * math.pi - diff[..., 2])
    assert float(diff.max()) < 1e-10
    assert float((a[:2] - before[:2]).abs().max()) > 1e-3  # relaxation did move the active streams
    assert torch.equal(a[2], before[2])  # the masked stream is untouched
    assert float(a[..., 2].max()) <= math.pi and float(a[..., 2].min()) > -math.pi


def test_full_slam_backends_agree():
    """Whole RatSLAM frames (images, templates, map decisions) with both backends: same ids, poses."""
    g = torch.Generator().manual_seed(2)
    views = torch.randint(0, 255, (6, 16, 64), generator=g, dtype=torch.uint8)
    slams = [RatSLAM("maze", batch_size=2, dtype=torch.float64, backend=b) for b in ("numba", "torch")]
    vtrans, vrot = torch.tensor([0.3, 0.5]), torch.tensor([0.1, -0.2])
    for i in range(60):
        img = views[torch.tensor([i % 6, (i * 2) % 6])]
        outs = [s.step(img, vtrans=vtrans, vrot=vrot, dt=1.0) for s in slams]
        assert torch.equal(outs[0]["exp_id"], outs[1]["exp_id"])
        assert torch.equal(outs[0]["template_id"], outs[1]["template_id"])
        assert float((outs[0]["pose"] - outs[1]["pose"]).abs().max()) < 1e-8
    assert int(slams[0].experience_map.num_links.min()) >= 3


def test_backend_choice_and_errors(monkeypatch):
    assert resolve_backend("auto", torch.device("cpu"), "X") == "numba"
    assert resolve_backend("torch", torch.device("cpu"), "X") == "torch"
    assert resolve_backend("auto", torch.device("cuda"), "X") == "torch"
    with pytest.raises(ValueError, match="backend='numba' runs on the CPU only"):
        resolve_backend("numba", torch.device("cuda"), "X")
    with pytest.raises(ValueError, match="PoseCellNetwork: backend='fast'"):
        PoseCellNetwork(RatSLAMConfig(), backend="fast")
    monkeypatch.setenv("TORCHRL_RATSLAM_BACKEND", "torch")
    assert PoseCellNetwork(RatSLAMConfig()).backend == "torch"
    monkeypatch.setenv("TORCHRL_RATSLAM_BACKEND", "gpu")
    with pytest.raises(ValueError, match="TORCHRL_RATSLAM_BACKEND='gpu'"):
        resolve_backend("auto", torch.device("cpu"), "X")


@pytest.mark.parametrize("shape", [(3, 64, 256), (2, 64, 256, 3), (2, 240, 320)])
def test_block_means_kernel_equals_tensor_path(shape):
    """uint8 images (grey or RGB, also a strided frame slice) give bit-identical template views."""
    preset = "irat" if shape[1] == 240 else "maze"
    cfg = RatSLAMConfig.from_preset(preset)
    fast = LocalViewCells(cfg, shape[0], backend="numba")
    ref = LocalViewCells(cfg, shape[0], backend="torch")
    g = torch.Generator().manual_seed(4)
    frames = torch.randint(0, 256, (shape[0], 2, *shape[1:]), generator=g, dtype=torch.uint8)
    for x in (frames[:, 0].contiguous(), frames[:, 1]):
        assert torch.equal(fast.preprocess(x), ref.preprocess(x))
    # the block mean of a constant image is that constant / 255, exactly as a hand computation says
    const = torch.full(shape, 51, dtype=torch.uint8)
    view = fast.preprocess(const) if cfg.vt_normalisation == 0 else None
    if view is not None:
        assert torch.allclose(view, torch.full_like(view, 0.2))


def test_l1_bounds_kernel_equals_cdist():
    """Column lower bounds of the local-view match against torch.cdist (p=1), both layouts, with a
    pre-filtered template reported as inf."""
    from torchrl_ratslam.ratslam.cpu_kernels import l1_bounds

    g = torch.Generator().manual_seed(6)
    B, T, n_off, w = 2, 5, 7, 12
    ok = torch.ones(B, T, dtype=torch.bool)
    ok[1, 3] = False
    q1 = torch.rand(B, 1, w, generator=g, dtype=torch.float64)  # one query, per-offset windows
    p1 = torch.rand(B, T, n_off, w, generator=g, dtype=torch.float64)
    out = torch.empty(B, T, n_off, dtype=torch.float64)
    l1_bounds(q1.numpy(), p1.numpy(), ok.numpy(), out.numpy())
    ref = torch.cdist(q1, p1.reshape(B, T * n_off, w), p=1).reshape(B, T, n_off) / w
    assert torch.isinf(out[1, 3]).all()
    ref[1, 3] = math.inf
    assert torch.allclose(out, ref, rtol=1e-12)
    qn = torch.rand(B, n_off, w, generator=g, dtype=torch.float64)  # per-offset queries, one profile
    pn = torch.rand(B, T, 1, w, generator=g, dtype=torch.float64)
    l1_bounds(qn.numpy(), pn.numpy(), ok.numpy(), out.numpy())
    ref = torch.cdist(qn, pn[:, :, 0], p=1).transpose(1, 2) / w
    ref[1, 3] = math.inf
    assert torch.allclose(out, ref, rtol=1e-12)


def test_parallel_pose_cell_frames_are_bitwise_serial(monkeypatch):
    """Streams spread over two threads give exactly the serial numbers, also when two Python threads
    step networks at the same time (the second one then runs the serial kernel)."""
    import threading

    cfg = RatSLAMConfig.from_preset("maze")
    g = torch.Generator().manual_seed(7)
    vt = torch.rand(6, 8, generator=g) * 0.3
    vr = (torch.rand(6, 8, generator=g) - 0.5) * 0.2
    dt = torch.ones(6, 8)
    results = {}

    def run(name: str, threads: int) -> None:
        torch.set_num_threads(threads)  # process-wide; both workers ask for 2
        pc = PoseCellNetwork(cfg, batch_size=6, backend="numba")
        for _ in range(5):
            pc.step_many(vt, vr, dt)
        results[name] = (pc.activity.clone(), pc.centre.clone())

    old = torch.get_num_threads()
    try:
        run("serial", 1)
        workers = [threading.Thread(target=run, args=(f"t{i}", 2)) for i in range(2)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
    finally:
        torch.set_num_threads(old)
    for name in ("t0", "t1"):
        assert torch.equal(results[name][0], results["serial"][0])
        assert torch.equal(results[name][1], results["serial"][1])


@pytest.mark.parametrize("many", [1, 8])
def test_paused_pose_cell_streams_cost_nothing_and_stay_exact(many):
    """Streams with ``active`` False keep their activity and centre bit for bit; the running streams get
    exactly the numbers of a network that holds only them (the compiled engine steps only those), and the
    tensor engine (which steps all and puts the paused ones back) agrees."""
    cfg = RatSLAMConfig.from_preset("maze")
    g = torch.Generator().manual_seed(11)
    vt = torch.rand(10, 5, many, generator=g, dtype=torch.float64) * 1.5 * cfg.pc_cell_x_size
    vr = (torch.rand(10, 5, many, generator=g, dtype=torch.float64) - 0.5) * 3 * cfg.pc_c_size_th
    dt = torch.ones(5, many, dtype=torch.float64)
    active = torch.tensor([True, False, True, False, True])
    nets = {b: PoseCellNetwork(cfg, batch_size=5, dtype=torch.float64, backend=b) for b in ("numba", "torch")}
    alone = PoseCellNetwork(cfg, batch_size=3, dtype=torch.float64, backend="numba")

    def step(net, v, w, d, mask):
        if many == 1:
            net.step(v[:, 0], w[:, 0], d[:, 0], active=mask)
        else:
            net.step_many(v, w, d, active=mask)

    for i in range(10):
        if i == 4:  # pause after four steps of motion: the paused streams are away from their start
            frozen = {b: (n.activity.clone(), n.centre.clone()) for b, n in nets.items()}
        for n in nets.values():
            step(n, vt[i], vr[i], dt, active if i >= 4 else None)
        step(alone, vt[i, active], vr[i, active], dt[active], None)
    for b, n in nets.items():
        assert torch.equal(n.activity[~active], frozen[b][0][~active]), b
        assert torch.equal(n.centre[~active], frozen[b][1][~active]), b
    assert torch.equal(nets["numba"].activity[active], alone.activity)
    assert torch.equal(nets["numba"].centre[active], alone.centre)
    assert float((nets["numba"].activity - nets["torch"].activity).abs().max()) < 1e-12
    assert float((nets["numba"].centre - nets["torch"].centre).abs().max()) < 1e-9


def test_paused_local_view_streams_are_not_searched():
    """``step_view(active=...)``: a paused stream reports no match (id -1, error inf, angle 0) and gains no
    template; the running ones get the same result as an unpaused step, on both backends."""
    cfg = RatSLAMConfig.from_preset("maze")
    g = torch.Generator().manual_seed(3)
    shape = (3, cfg.template_y_size, cfg.template_x_size)
    views = [torch.rand(shape, generator=g, dtype=torch.float64) for _ in range(4)]
    out = {}
    for backend in ("numba", "torch"):
        paused, full = (LocalViewCells(cfg, 3, backend=backend, dtype=torch.float64) for _ in range(2))
        for v in views:  # four templates per stream
            paused.step_view(v)
            full.step_view(v)
        seen = views[2].roll(5, dims=2)  # a turned copy of template 2: matched with an angle
        active = torch.tensor([True, False, True])
        out[backend] = paused.step_view(seen, active=active)
        ref = full.step_view(seen)
        assert paused.num_templates.tolist() == [4, 4, 4]
        o = out[backend]
        assert o["template_id"].tolist() == [2, -1, 2]
        assert o["vt_error"][1] == math.inf and o["vt_rad"][1] == 0.0
        for key in ("template_id", "vt_rad", "vt_error"):
            assert torch.equal(o[key][active], ref[key][active]), (backend, key)
    for key in ("template_id", "vt_rad", "vt_error", "new_template"):
        assert torch.equal(out["numba"][key], out["torch"][key]), key
