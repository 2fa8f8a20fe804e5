"""Pose cell network: attractor invariants, path integration, wrap-around, injection, reference conv."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_ratslam.ratslam import PoseCellNetwork, RatSLAMConfig
from torchrl_ratslam.ratslam.pose_cells import circulant, gaussian_kernel_1d

pytestmark = pytest.mark.usefixtures("backend")  # numba kernels and tensor path alike

CFG = RatSLAMConfig()  # OpenRatSLAM defaults: 21 x 21 x 36


def _wrapped_delta(a: torch.Tensor, b: torch.Tensor, n: float) -> torch.Tensor:
    d = torch.remainder(b - a + n / 2, n) - n / 2
    return d


def _drive(pc: PoseCellNetwork, vtrans: float, vrot: float, steps: int) -> torch.Tensor:
    """Run ``steps`` steps and return the accumulated (unwrapped) centre displacement (B, 3)."""
    X, _, TH = pc.shape
    total = torch.zeros(pc.num_streams, 3, dtype=torch.float64)
    prev = pc.centre.clone().double()
    for _ in range(steps):
        c = pc.step(
            torch.full((pc.num_streams,), vtrans),
            torch.full((pc.num_streams,), vrot),
            torch.ones(pc.num_streams),
        ).double()
        total[:, 0] += _wrapped_delta(prev[:, 0], c[:, 0], X)
        total[:, 1] += _wrapped_delta(prev[:, 1], c[:, 1], X)
        total[:, 2] += _wrapped_delta(prev[:, 2], c[:, 2], TH)
        prev = c
    return total


def test_kernel_constants_match_design():
    ke = gaussian_kernel_1d(7, 1.0)
    ki = gaussian_kernel_1d(5, 2.0)
    assert float(ke[3]) == pytest.approx(0.3990, abs=5e-4)
    assert float(ki[2]) == pytest.approx(0.2514, abs=5e-4)
    assert float(ke[3] ** 3) == pytest.approx(0.0635, abs=5e-4)  # centre of the 7^3 kernel
    assert float(ki[2] ** 3) == pytest.approx(0.0159, abs=5e-4)
    C = circulant(ke, 9)
    assert torch.allclose(C.sum(1), torch.ones(9, dtype=torch.float64))
    assert float(C[0, 8]) == pytest.approx(float(ke[2]))  # left neighbour wraps around


@settings(max_examples=25, deadline=None)
@given(
    vtrans=st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=6),
    vrot=st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=6),
)
def test_activity_sums_to_one_and_non_negative(vtrans, vrot):
    pc = PoseCellNetwork(RatSLAMConfig.from_preset("irat"), batch_size=1)
    for i in range(max(len(vtrans), len(vrot))):
        vt = vtrans[i % len(vtrans)] * 0.015  # cells of 1.5 cm
        vr = vrot[i % len(vrot)]
        pc.step(torch.tensor([vt]), torch.tensor([vr]), torch.tensor([1.0]))
        assert float(pc.activity.min()) >= 0.0
        assert float(pc.activity.sum()) == pytest.approx(1.0, abs=1e-5)


def test_lone_packet_stays_one_packet_for_1000_steps():
    pc = PoseCellNetwork(CFG, batch_size=1)
    start = pc.centre.clone()
    z = torch.zeros(1)
    for i in range(1000):
        pc.step(z, z, torch.ones(1))
        if i % 100 == 99:
            assert pc.packet_count(0) == 1
    assert torch.allclose(pc.centre, start, atol=1e-4)  # no drift without input


@pytest.mark.parametrize("layer", [0, 4, 9, 13, 18, 22, 27, 31])
def test_translation_moves_centre_along_layer_heading(layer):
    pc = PoseCellNetwork(CFG, batch_size=1, dtype=torch.float64)
    pc.reset(cell=torch.tensor([[10, 10, layer]]))
    for _ in range(20):  # let the single-cell seed settle into a packet
        pc.step(torch.zeros(1), torch.zeros(1), torch.ones(1))
    v, k = 0.5, 24  # cells per step, steps
    moved = _drive(pc, vtrans=v, vrot=0.0, steps=k)[0]
    heading = layer * 2 * math.pi / 36
    expect = torch.tensor([k * v * math.cos(heading), k * v * math.sin(heading)], dtype=torch.float64)
    err = float(torch.linalg.norm(moved[:2] - expect))
    assert err <= 0.05 * k * v, (moved, expect)
    assert abs(float(moved[2])) < 0.2  # heading unchanged (neighbouring layers drift apart slightly)


def test_negative_speed_moves_backwards():
    pc = PoseCellNetwork(CFG, batch_size=1)
    pc.reset(cell=torch.tensor([[10, 10, 0]]))
    moved = _drive(pc, vtrans=-0.5, vrot=0.0, steps=10)[0]
    assert float(moved[0]) == pytest.approx(-5.0, rel=0.05)
    assert abs(float(moved[1])) < 0.1


def test_speed_above_one_cell_is_sub_stepped():
    pc = PoseCellNetwork(CFG, batch_size=1)
    pc.reset(cell=torch.tensor([[10, 10, 9]]))  # heading 90 degrees: +y
    moved = _drive(pc, vtrans=2.5, vrot=0.0, steps=4)[0]
    assert float(moved[1]) == pytest.approx(10.0, rel=0.05)
    assert abs(float(moved[0])) < 0.2


def test_rotation_by_90_degrees_moves_theta_by_quarter():
    pc = PoseCellNetwork(CFG, batch_size=1)
    moved = _drive(pc, vtrans=0.0, vrot=math.pi / 2 / 10, steps=10)[0]  # 90 degrees over 10 steps
    assert float(moved[2]) == pytest.approx(36 / 4, abs=0.2)
    assert float(moved[:2].abs().max()) < 1e-3


def test_fractional_rotation_conserves_mass_and_blends():
    pc = PoseCellNetwork(CFG, batch_size=1, dtype=torch.float64)
    P = torch.zeros(1, 21, 21, 36, dtype=torch.float64)
    P[0, 3, 4, 5] = 1.0
    out = pc._rotate(P, torch.tensor([2.25], dtype=torch.float64))
    assert float(out[0, 3, 4, 7]) == pytest.approx(0.75)
    assert float(out[0, 3, 4, 8]) == pytest.approx(0.25)
    assert float(out.sum()) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "axis,layer,vtrans,vrot",
    [
        (0, 0, 0.5, 0.0),
        (0, 18, 0.5, 0.0),
        (1, 9, 0.5, 0.0),
        (1, 27, 0.5, 0.0),
        (2, 0, 0.0, 0.5),
        (2, 0, 0.0, -0.5),
    ],
)
def test_wrap_around_every_face(axis, layer, vtrans, vrot):
    pc = PoseCellNetwork(CFG, batch_size=1)
    start = [10, 10, layer]
    start[axis] = 19 if (vtrans > 0 and layer in (0, 9)) or vrot > 0 else 1
    if axis == 2:
        start[2] = 34 if vrot > 0 else 1
    pc.reset(cell=torch.tensor([start]))
    rot_cells = vrot / (2 * math.pi / 36)
    steps = 12
    moved = _drive(pc, vtrans=vtrans, vrot=vrot, steps=steps)[0]
    n = 36 if axis == 2 else 21
    expected = steps * (rot_cells if axis == 2 else vtrans * (1 if layer in (0, 9) else -1))
    assert float(moved[axis]) == pytest.approx(expected, rel=0.05)
    end = float(pc.centre[0, axis])
    crossed = (start[axis] + expected) % n
    assert abs(_wrapped_delta(torch.tensor(end), torch.tensor(crossed), n)) < 0.3
    assert pc.packet_count(0) == 1


@pytest.mark.parametrize("kicks,wins", [(2, False), (8, True)])
def test_injection_at_distant_cell_moves_packet_there(kicks, wins):
    """Kicks of 0.1 at a distant cell, each followed by a normalising step. Neglecting the (weak) global
    inhibition, the kicked packet's share after k kicks is m_k = 1 - 1.1**-k: a majority needs
    k >= ln 2 / ln 1.1 = 7.3 kicks. With 8 kicks the packet must end up there (and alone); with 2 kicks
    (m = 0.17) the old packet must win back."""
    pc = PoseCellNetwork(RatSLAMConfig(), batch_size=1)
    old = torch.tensor([3.0, 3.0, 3.0])
    pc.reset(cell=old.long()[None])
    z, one = torch.zeros(1), torch.ones(1)
    for _ in range(10):
        pc.step(z, z, one)
    target = torch.tensor([14, 12, 20])
    for _ in range(kicks):
        pc.activity[0, target[0], target[1], target[2]] += 0.1
        pc.step(z, z, one)
    for _ in range(400):
        pc.step(z, z, one)
    assert pc.packet_count(0) == 1
    where = target.float() if wins else old
    assert float(torch.linalg.norm(pc.centre[0] - where)) < 0.5


def _reference_attractor(P: torch.Tensor, cfg: RatSLAMConfig) -> torch.Tensor:
    """Dense 3-D circular convolution written out cell offset by cell offset (float64)."""

    def dense(P, width, std):
        h = width // 2
        d = torch.arange(-h, h + 1, dtype=torch.float64)
        w = torch.exp(-(d[:, None, None] ** 2 + d[None, :, None] ** 2 + d[None, None, :] ** 2) / (2 * std**2))
        w = w / w.sum()
        out = torch.zeros_like(P)
        for i in range(width):
            for j in range(width):
                for k in range(width):
                    out += w[i, j, k] * torch.roll(P, shifts=(i - h, j - h, k - h), dims=(1, 2, 3))
        return out

    Pe = dense(P, cfg.pc_w_e_dim, cfg.pc_w_e_var)
    Pi = Pe - dense(Pe, cfg.pc_w_i_dim, cfg.pc_w_i_var)
    Pg = torch.clamp(Pi - cfg.pc_global_inhib, min=0)
    return Pg / Pg.sum(dim=(1, 2, 3), keepdim=True)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_separable_update_equals_dense_reference(dtype):
    cfg = RatSLAMConfig(pc_dim_xy=9, pc_dim_th=12)
    g = torch.Generator().manual_seed(0)
    P = torch.rand(2, 9, 9, 12, generator=g, dtype=torch.float64) ** 8  # peaked, non-uniform
    P = P / P.sum(dim=(1, 2, 3), keepdim=True)
    ref = _reference_attractor(P, cfg)
    pc = PoseCellNetwork(cfg, batch_size=2, dtype=dtype, method="full")
    pc.activity = P.to(dtype)
    pc.step(torch.zeros(2), torch.zeros(2), torch.ones(2))
    assert float((pc.activity.double() - ref).abs().max()) < 1e-6


def test_sparse_region_update_equals_full_grid():
    cfg = RatSLAMConfig.from_preset("virtual_tour")  # 80 x 80 x 35: uses the packet sub-torus
    a = PoseCellNetwork(cfg, batch_size=2, method="auto", dtype=torch.float64)
    b = PoseCellNetwork(cfg, batch_size=2, method="full", dtype=torch.float64)
    b.reset(cell=torch.tensor([[79, 0, 34], [40, 40, 0]]))  # packets straddling faces too
    a.reset(cell=torch.tensor([[79, 0, 34], [40, 40, 0]]))
    used = []
    orig = a._packet_region
    a._packet_region = lambda t, r: used.append(orig(t, r) is not None) or orig(t, r)
    for i in range(30):
        vt = torch.tensor([0.7, 1.6]) * (1 if i < 15 else -1)
        vr = torch.tensor([0.05, -0.12])
        a.step(vt, vr, torch.ones(2))
        b.step(vt, vr, torch.ones(2))
    assert all(used)
    assert float((a.activity - b.activity).abs().max()) < 1e-9
    assert torch.allclose(a.centre, b.centre, atol=1e-7)


def test_zero_activity_reseeds_at_last_centre():
    pc = PoseCellNetwork(CFG, batch_size=1)
    pc.reset(cell=torch.tensor([[4, 5, 6]]))
    pc.activity = torch.full_like(pc.activity, 1.0 / pc.activity.numel())  # uniform: inhibition kills it
    pc.step(torch.zeros(1), torch.zeros(1), torch.ones(1))
    assert float(pc.activity.sum()) == pytest.approx(1.0, abs=1e-5)
    assert torch.allclose(pc.centre[0], torch.tensor([4.0, 5.0, 6.0]), atol=1e-3)


def test_view_template_energy_decay_and_recent_exclusion():
    cfg = RatSLAMConfig()  # inject 0.15, decay 1.0, restore 0.05
    pc = PoseCellNetwork(cfg, batch_size=1, dtype=torch.float64)
    pc.on_view_template(torch.tensor([0]), torch.zeros(1))  # new template: stores the centre (10, 10, 18)
    assert pc.vt_cell[0, 0].tolist() == [10.0, 10.0, 18.0]
    assert float(pc.vt_decay[0, 0]) == pytest.approx(1.0)  # 1.0 - 0.05 floored at 1.0
    before = float(pc.activity.sum())
    pc.on_view_template(torch.tensor([0]), torch.tensor([math.pi / 2]))  # repeat: decay 2.0
    energy = 0.15 * (30 - math.exp(1.2 * 2.0)) / 30
    assert float(pc.activity.sum()) - before == pytest.approx(energy, abs=1e-12)
    assert float(pc.activity[0, 10, 10, (18 + 9) % 36]) == pytest.approx(energy, abs=1e-12)  # theta + 90 deg
    assert float(pc.vt_decay[0, 0]) == pytest.approx(1.95)
    # with more than 10 templates, the 10 most recent never inject
    for t in range(1, 12):
        pc.on_view_template(torch.tensor([t]), torch.zeros(1))
    s0 = float(pc.activity.sum())
    pc.on_view_template(torch.tensor([5]), torch.zeros(1))  # 12 templates: ids 2..11 are recent
    assert float(pc.activity.sum()) == pytest.approx(s0)
    pc.on_view_template(torch.tensor([1]), torch.zeros(1))  # old enough: injects (decay restored to 1)
    e1 = 0.15 * (30 - math.exp(1.2 * 1.0)) / 30
    assert float(pc.activity.sum()) - s0 == pytest.approx(e1, abs=1e-12)


def test_view_injection_unsigned_recent_window_and_decay_growth():
    """OpenRatSLAM's ``vt < size() - 10`` is unsigned: below 10 templates all inject, at exactly 10 none
    does, and a repeat grows the decay only where the template may inject."""
    cfg = RatSLAMConfig()  # inject 0.15, decay 1.0, restore 0.05

    def net_with(n: int) -> PoseCellNetwork:
        pc = PoseCellNetwork(cfg, batch_size=1, dtype=torch.float64)
        for t in range(n):
            pc.on_view_template(torch.tensor([t]), torch.zeros(1))
        return pc

    e1 = 0.15 * (30 - math.exp(1.2 * 1.0)) / 30  # a template seen again (not a repeat): decay 1.0
    pc = net_with(9)
    pc.on_view_template(torch.tensor([8]), torch.zeros(1))  # 9 templates: 9 - 10 wraps, all inject
    e2 = 0.15 * (30 - math.exp(1.2 * 2.0)) / 30  # repeat of the current template: decay 2.0
    assert float(pc.injected[0]) == pytest.approx(e2, abs=1e-12)
    pc = net_with(10)
    s0 = float(pc.activity.sum())
    pc.on_view_template(torch.tensor([0]), torch.zeros(1))  # exactly 10: 10 - 10 == 0, nothing injects
    assert float(pc.activity.sum()) == s0 and float(pc.injected[0]) == 0.0
    pc = net_with(11)
    pc.on_view_template(torch.tensor([0]), torch.zeros(1))  # 11: only template 0 is old enough
    assert float(pc.injected[0]) == pytest.approx(e1, abs=1e-12)
    # a repeat inside the recent window does not grow the decay (OpenRatSLAM grows it inside the test)
    pc = net_with(11)
    pc.on_view_template(torch.tensor([10]), torch.zeros(1))  # current template again, recent
    assert float(pc.vt_decay[0, 10]) == pytest.approx(1.0)  # 1.0 floor, never 2.0 - 0.05
    assert float(pc.injected[0]) == 0.0


def test_view_injection_records_the_angle_it_injected_at():
    cfg = RatSLAMConfig()
    pc = PoseCellNetwork(cfg, batch_size=2, dtype=torch.float64)
    pc.on_view_template(torch.tensor([0, 0]), torch.zeros(2))
    pc.on_view_template(torch.tensor([0, 0]), torch.tensor([0.5, -1.0]))
    assert pc.vt_delta_rad.tolist() == [0.5, -1.0]
    for t in range(1, 11):  # stream 0 keeps adding templates; stream 1 idles
        only_0 = torch.tensor([True, False])
        pc.on_view_template(torch.tensor([t, 0]), torch.tensor([0.0, 0.25]), active=only_0)
    # stream 0: template 10 is recent, no injection; stream 1: repeating template 0 raises its decay to
    # 1.95 + 1 = 2.95, exp(1.2 * 2.95) > 30, so the energy is negative and nothing is injected either
    pc.on_view_template(torch.tensor([10, 0]), torch.tensor([2.0, 0.25]))
    assert pc.vt_delta_rad.tolist() == [0.5, -1.0] and pc.injected.tolist() == [0.0, 0.0]


@pytest.mark.parametrize("bad", [-1, 2])
def test_view_template_id_must_be_known_or_next(bad):
    pc = PoseCellNetwork(RatSLAMConfig(), batch_size=2, dtype=torch.float64)
    pc.on_view_template(torch.tensor([0, 0]), torch.zeros(2))
    before = (pc.activity.clone(), pc.num_vt.clone(), pc.vt_decay.clone())
    with pytest.raises(ValueError, match=r"vt_id\[1\] = .*expected a known template id or the next new one"):
        pc.on_view_template(torch.tensor([1, bad]), torch.zeros(2))
    assert torch.equal(pc.activity, before[0]) and torch.equal(pc.num_vt, before[1])
    assert torch.equal(pc.vt_decay, before[2])
    pc.on_view_template(torch.tensor([1, bad]), torch.zeros(2), active=torch.tensor([True, False]))  # ignored


def test_step_leaves_the_callers_float64_tensors_alone():
    pc = PoseCellNetwork(RatSLAMConfig(), batch_size=1, dtype=torch.float64)
    vtrans, vrot, dt = (
        torch.tensor([0.5], dtype=torch.float64),
        torch.tensor([0.2], dtype=torch.float64),
        (torch.tensor([0.1], dtype=torch.float64)),
    )
    pc.step(vtrans, vrot, dt)
    assert vtrans.tolist() == [0.5] and vrot.tolist() == [0.2] and dt.tolist() == [0.1]


@pytest.mark.parametrize("order", ["rotate_translate", "translate_rotate"])
def test_path_integration_order(order):
    """Turn by a quarter and drive one cell in the same frame: rotate-then-translate drives along the
    new heading, translate-then-rotate (OpenRatSLAM) along the old one. Hand-worked: layer 18 (heading
    pi) -> layer 27 (heading 3 pi / 2); the spread packet's layers move along slightly different headings,
    so the centre moves by about (not exactly) one cell."""
    cfg = RatSLAMConfig(pc_path_integration_order=order, pc_global_inhib=0.0)
    pc = PoseCellNetwork(cfg, batch_size=1, dtype=torch.float64)
    c0 = pc.centre[0].clone()  # (10, 10, 18)
    c = pc.step(torch.tensor([1.0]), torch.tensor([math.pi / 2]), torch.tensor([1.0]))[0]
    assert float(c[2]) == pytest.approx(27.0, abs=0.05)
    if order == "rotate_translate":  # moved along -y
        assert float(c[0]) == pytest.approx(float(c0[0]), abs=0.05)
        assert float(c[1]) == pytest.approx(float(c0[1]) - 1, abs=0.05)
    else:  # moved along -x
        assert float(c[0]) == pytest.approx(float(c0[0]) - 1, abs=0.05)
        assert float(c[1]) == pytest.approx(float(c0[1]), abs=0.05)


def test_batched_equals_separate():
    cfg = RatSLAMConfig.from_preset("irat")
    speeds = torch.tensor([[0.01, 0.2], [0.03, -0.4], [0.0, 0.0]])
    batched = PoseCellNetwork(cfg, batch_size=3)
    singles = [PoseCellNetwork(cfg, batch_size=1) for _ in range(3)]
    for step in range(25):
        s = speeds * (1 + 0.1 * step)
        batched.step(s[:, 0], s[:, 1], torch.ones(3))
        for i, p in enumerate(singles):
            p.step(s[i : i + 1, 0], s[i : i + 1, 1], torch.ones(1))
    for i, p in enumerate(singles):
        assert float((batched.activity[i] - p.activity[0]).abs().max()) < 1e-6
        assert torch.allclose(batched.centre[i], p.centre[0], atol=1e-5)


def test_step_many_equals_repeated_steps():
    cfg = RatSLAMConfig.from_preset("irat")
    g = torch.Generator().manual_seed(3)
    vt = torch.rand(2, 6, generator=g) * 0.04 - 0.01  # cells of 1.5 cm: up to ~2 cells per frame
    vr = torch.rand(2, 6, generator=g) - 0.5
    dt = torch.ones(2, 6)
    a, b = PoseCellNetwork(cfg, batch_size=2), PoseCellNetwork(cfg, batch_size=2)
    for pc in (a, b):  # stream 1 starts from a uniform field: its first frame dies and re-seeds
        pc.reset(cell=torch.tensor([[2, 3, 4], [7, 1, 30]]))
        pc.activity[1] = 1.0 / pc.activity[1].numel()
    for f in range(6):
        a.step(vt[:, f], vr[:, f], dt[:, f])
    centre = b.step_many(vt, vr, dt)
    assert torch.equal(a.activity, b.activity)
    assert torch.equal(a.centre, centre) and torch.equal(b.centre, centre)
    # the re-seeded stream restarted from its stored centre: one unit moved by the 6 frames only
    assert float(b.activity[1].sum()) == pytest.approx(1.0, abs=1e-5)


def test_sparse_region_with_two_distant_packets_equals_full_grid():
    cfg = RatSLAMConfig.from_preset("virtual_tour")  # 80 x 80 x 35
    a = PoseCellNetwork(cfg, batch_size=1, method="auto", dtype=torch.float64)
    b = PoseCellNetwork(cfg, batch_size=1, method="full", dtype=torch.float64)
    for pc in (a, b):  # a second packet 40 cells away in x and y, same theta: only theta can be windowed
        pc.reset(cell=torch.tensor([[5, 5, 10]]))
        pc.activity[0, 45, 45, 10] = 0.8
    regions = []
    orig = a._packet_region
    a._packet_region = lambda t, r: regions.append(orig(t, r)) or regions[-1]
    for i in range(8):
        vt = torch.tensor([0.6 if i % 2 else -0.9])
        vr = torch.tensor([0.1])
        a.step(vt, vr, torch.ones(1))
        b.step(vt, vr, torch.ones(1))
    used = [r for r in regions if r is not None]
    assert used and all(r[0].shape[1:3] == (80, 80) and r[0].shape[3] < 35 for r in used)
    assert float((a.activity - b.activity).abs().max()) < 1e-9
    assert a.packet_count() == 2


def test_sparse_region_is_no_larger_than_packet_plus_margins():
    cfg = RatSLAMConfig.from_preset("virtual_tour")
    pc = PoseCellNetwork(cfg, batch_size=1)
    pc.reset(cell=torch.tensor([[40, 40, 17]]))
    pc.step(torch.zeros(1), torch.zeros(1), torch.ones(1))  # one attractor step from a single cell
    zero = torch.zeros(1, dtype=torch.float64)
    flat, th_index = pc._packet_region(zero, zero)
    # the block spans the packet's support (read off the non-zero cells) + kernel margin 3 + 2 + 1 cell
    nz = pc.activity[0].nonzero()
    ext = int((nz - torch.tensor([40, 40, 17])).abs().max())
    assert 1 <= ext <= 5  # a point spreads at most 3 + 2 cells in one step; global inhibition trims it
    size = 2 * (ext + 6) + 1
    assert tuple(flat.shape) == (1, size, size, size)
    assert th_index[0].tolist() == [(17 - size // 2 + k) % 35 for k in range(size)]
    assert int(flat[0, size // 2, size // 2, size // 2]) == (40 * 80 + 40) * 35 + 17  # centred on the peak


def test_state_dict_round_trip_growth_and_load_checks():
    """Keys, shapes and dtypes of the saved state; the view-template tables grow past their capacity
    keeping every entry; ``vt_delta_rad`` may be absent (older map files); bad states are refused naming
    the key and change nothing."""
    pc = PoseCellNetwork(RatSLAMConfig(), batch_size=2, capacity=2)
    for t in range(5):  # stream 0 registers 5 templates, stream 1 two
        pc.on_view_template(torch.tensor([t, min(t, 1)]), torch.full((2,), 0.1, dtype=torch.float64))
        pc.step(torch.tensor([0.2, 0.1]), torch.tensor([0.1, 0.0]), torch.ones(2))
    assert pc.vt_cell.shape[1] >= 5 and pc.num_vt.tolist() == [5, 2]
    sd = pc.state_dict()
    assert list(sd) == ["activity", "centre", "vt_cell", "vt_decay", "num_vt", "current_vt", "vt_delta_rad"]
    assert sd["vt_cell"].shape == (2, 5, 3) and sd["vt_decay"].shape == (2, 5)
    assert sd["vt_delta_rad"].dtype == torch.float64 and sd["num_vt"].dtype == torch.int64
    other = PoseCellNetwork(RatSLAMConfig(), batch_size=2)
    other.load_state_dict(sd)
    for k, v in other.state_dict().items():
        assert torch.equal(v, sd[k]), k
    old = {k: v for k, v in sd.items() if k != "vt_delta_rad"}
    other.load_state_dict(old)
    assert other.vt_delta_rad.tolist() == [0.0, 0.0] and other.injected.tolist() == [0.0, 0.0]
    before = {k: v.clone() for k, v in other.state_dict().items()}
    bad_states = {
        "activity": {**sd, "activity": sd["activity"].double()},
        "vt_decay": {**sd, "vt_decay": sd["vt_decay"][:, :3]},
        "num_vt": {**sd, "num_vt": torch.tensor([6, 2])},
        "current_vt": {**sd, "current_vt": torch.tensor([-2, 0])},
        "vt_delta_rad": {**sd, "vt_delta_rad": sd["vt_delta_rad"].float()},
    }
    for key, bad in bad_states.items():
        with pytest.raises(ValueError, match=f"PoseCellNetwork.load_state_dict: '{key}'"):
            other.load_state_dict(bad)
    with pytest.raises(ValueError, match="missing key 'centre'"):
        other.load_state_dict({k: v for k, v in sd.items() if k != "centre"})
    assert all(torch.equal(before[k], v) for k, v in other.state_dict().items())
