"""Bounded path integration: one frame costs constant time whatever the odometry, on both backends.

The translation is clipped to ``pc_max_cells_per_frame`` cells (default ``pc_dim_xy``) with a one-time
warning; the rotation is reduced modulo ``pc_dim_th``. Speeds within the cap are integrated exactly as
before: checked against a closed form (a whole-cell move along heading 0 is a pure shift of that theta
layer) and against a network whose cap is never reached.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torchrl_ratslam.ratslam import PoseCellNetwork, RatSLAM, RatSLAMConfig
from torchrl_ratslam.ratslam.cpu_kernels import available

BACKENDS = ["torch", pytest.param("numba", marks=pytest.mark.skipif(not available(), reason="no numba"))]


def _net(cfg: RatSLAMConfig, backend: str, dtype=torch.float32, warm: int = 3) -> PoseCellNetwork:
    """A network whose packet has spread over a few frames of slow diagonal motion and turning."""
    pc = PoseCellNetwork(cfg, batch_size=2, backend=backend, dtype=dtype)
    for _ in range(warm):
        pc.step(torch.tensor([0.3, -0.2]), torch.tensor([0.05, 0.1]), torch.ones(2))
    return pc


def _frame(pc: PoseCellNetwork, vtrans, vrot, dt=1.0) -> tuple[torch.Tensor, torch.Tensor]:
    v = torch.as_tensor(vtrans, dtype=torch.float64)
    w = torch.as_tensor(vrot, dtype=torch.float64)
    centre = pc.step(v, w, torch.full((2,), dt, dtype=torch.float64))
    return pc.activity.clone(), centre.clone()


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_glitch_frame_equals_the_frame_at_the_cap_and_warns_once(backend):
    """1e5 m/s (and -1e5) is integrated as exactly the cap speed, pc_dim_xy = 16 cells per frame by
    default; one RuntimeWarning names the field, a second glitch does not warn again."""
    cfg = RatSLAMConfig.from_preset("maze")  # 16 x 16 x 24 cells of 1 m
    assert cfg.pc_max_cells_per_frame is None and cfg.pc_cell_x_size == 1.0
    glitch, cap = _net(cfg, backend), _net(cfg, backend)
    with pytest.warns(RuntimeWarning, match=r"pc_max_cells_per_frame = 16 cells; clipped to 16") as rec:
        a = _frame(glitch, [1e5, -1e5], [0.2, -0.1])
    assert len(rec) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = _frame(cap, [16.0, -16.0], [0.2, -0.1])  # at the cap: no warning
        a2 = _frame(glitch, [3e7, -1e5], [0.0, 0.0])  # the warning is shown once per network
        b2 = _frame(cap, [16.0, -16.0], [0.0, 0.0])
    for x, y in ((a, b), (a2, b2)):
        assert torch.equal(x[0], y[0]) and torch.equal(x[1], y[1])
    assert torch.isclose(glitch.activity.sum(dim=(1, 2, 3)), torch.ones(2)).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_whole_cells_under_the_cap_are_a_pure_shift_of_heading_zero(backend):
    """Closed form: with the packet on theta layer 0 (heading +x, cos = 1 and sin = 0 exactly), a
    translation of n whole cells shifts that layer by exactly n cells along x (n one-cell sub-steps with
    weights 1 and 0): n = cap - 1 = 4 in stream 0, n = 2 in stream 1 (which then idles two sub-steps)."""
    cfg = RatSLAMConfig.from_preset("maze", pc_max_cells_per_frame=5.0)
    moved = PoseCellNetwork(cfg, batch_size=2, backend=backend)
    still = PoseCellNetwork(cfg, batch_size=2, backend=backend)
    cell = torch.tensor([[8, 8, 0], [3, 12, 0]])
    for pc in (moved, still):
        pc.reset(cell=cell)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _frame(moved, [4.0, 2.0], [0.0, 0.0])
    _frame(still, [0.0, 0.0], [0.0, 0.0])
    assert torch.equal(moved.activity[0, :, :, 0], torch.roll(still.activity[0, :, :, 0], 4, dims=0))
    assert torch.equal(moved.activity[1, :, :, 0], torch.roll(still.activity[1, :, :, 0], 2, dims=0))
    assert not torch.equal(moved.activity[0, :, :, 0], still.activity[0, :, :, 0])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("order", ["rotate_translate", "translate_rotate"])
def test_speeds_just_under_the_cap_are_unchanged(backend, order):
    """4.999 cells per frame under a cap of 5 is integrated bit for bit as by a network whose cap is
    never reached (the behaviour before the cap existed); 5.001 is clipped to 5."""
    base = dict(pc_path_integration_order=order)
    capped = RatSLAMConfig.from_preset("maze", pc_max_cells_per_frame=5.0, **base)
    free = RatSLAMConfig.from_preset("maze", pc_max_cells_per_frame=1e9, **base)
    a, b = _net(capped, backend), _net(free, backend)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x, y = _frame(a, [4.999, -4.999], [0.3, 0.0]), _frame(b, [4.999, -4.999], [0.3, 0.0])
    assert torch.equal(x[0], y[0]) and torch.equal(x[1], y[1])
    with pytest.warns(RuntimeWarning, match="pc_max_cells_per_frame"):
        x = _frame(a, [5.001, 0.0], [0.0, 0.0])
    y = _frame(b, [5.0, 0.0], [0.0, 0.0])
    assert torch.equal(x[0], y[0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_rotation_is_reduced_by_whole_turns(backend):
    """A rotation of 0.3 cells plus 7 whole turns per frame gives the frame of 0.3 cells (up to the
    rounding of vrot * dt / cell size), and an absurd one (1e300 rad/s) gives a finite, normalised
    activity that both backends agree on."""
    cfg = RatSLAMConfig.from_preset("maze")
    TH, c = cfg.pc_dim_th, cfg.pc_c_size_th
    turns, small = _net(cfg, backend, torch.float64), _net(cfg, backend, torch.float64)
    x = _frame(turns, [0.5, 0.5], [(0.3 + 7 * TH) * c, -(0.3 + 7 * TH) * c])
    y = _frame(small, [0.5, 0.5], [0.3 * c, -0.3 * c])
    assert torch.allclose(x[0], y[0], rtol=0, atol=1e-12) and torch.allclose(x[1], y[1], rtol=0, atol=1e-9)
    huge = _frame(turns, [0.5, 0.5], [1e300, -1e300])
    assert bool(torch.isfinite(huge[0]).all()) and torch.allclose(
        huge[0].sum(dim=(1, 2, 3)), torch.ones(2, dtype=torch.float64)
    )


def test_backends_agree_on_glitch_frames():
    if not available():
        pytest.skip("no numba")
    cfg = RatSLAMConfig.from_preset("openratslam")
    t, n = _net(cfg, "torch", torch.float64), _net(cfg, "numba", torch.float64)
    with pytest.warns(RuntimeWarning):
        x = _frame(t, [1e5, -3e4], [1e9, 2.0])
    with pytest.warns(RuntimeWarning):
        y = _frame(n, [1e5, -3e4], [1e9, 2.0])
    assert torch.allclose(x[0], y[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_sub_torus_path_uses_the_clipped_translation(backend):
    """On a large grid (the sub-torus method) the region around the packet is sized from the clipped
    translation: a glitch equals the cap speed there too."""
    cfg = RatSLAMConfig.from_preset("virtual_tour", pc_max_cells_per_frame=3.0)  # 80 x 80 x 35 cells
    pcs = [PoseCellNetwork(cfg, batch_size=1, backend=backend) for _ in range(2)]
    with pytest.warns(RuntimeWarning):
        pcs[0].step(torch.tensor([1e5]), torch.tensor([0.1]), torch.ones(1))
    pcs[1].step(torch.tensor([3.0]), torch.tensor([0.1]), torch.ones(1))
    assert torch.equal(pcs[0].activity, pcs[1].activity)


def test_ratslam_runs_a_glitch_frame_and_keeps_the_raw_odometry_in_the_map():
    """Through RatSLAM: the pose cells move by the cap, the experience map's odometry is the raw value."""
    slam = RatSLAM("maze", batch_size=(1,))
    with pytest.warns(RuntimeWarning, match="pc_max_cells_per_frame"):
        slam.step_odometry(torch.tensor([[1e5]]), torch.tensor([[0.0]]), 1.0)
    ref = RatSLAM("maze", batch_size=(1,))
    ref.step_odometry(torch.tensor([[16.0]]), torch.tensor([[0.0]]), 1.0)
    assert torch.equal(slam.pose_cells.activity, ref.pose_cells.activity)
    assert math.isclose(
        float(slam.experience_map.accum_x[0] ** 2 + slam.experience_map.accum_y[0] ** 2), 1e10
    )


@pytest.mark.parametrize("value", [0, -1.0, math.nan, math.inf, "x", True])
def test_the_cap_field_is_validated(value):
    with pytest.raises(ValueError, match="pc_max_cells_per_frame"):
        RatSLAMConfig(pc_max_cells_per_frame=value)
