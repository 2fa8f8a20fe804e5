"""Tests of the batched experience map: creation rule, links, relaxation, paths, persistence.

Expected values are hand-worked (odometry, link geometry, toroidal distances), closed forms (2-node
relaxation, least-squares ring) or independent simulations (dead reckoning in numpy).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrl_ratslam.ratslam.config import RatSLAMConfig
from torchrl_ratslam.ratslam.experience_map import ExperienceMap, wrap_angle

pytestmark = pytest.mark.usefixtures("backend")  # numba kernels and tensor path alike

PI = math.pi


def cfg(**kw) -> RatSLAMConfig:
    base = dict(pc_dim_xy=20, pc_dim_th=36, exp_delta_pc_threshold=1.0, exp_loops=0, exp_initial_em_deg=90.0)
    base.update(kw)
    return RatSLAMConfig(**base)


def step(em: ExperienceMap, pc, vt, rad=0.0, allow=None):
    B = em.num_streams
    pc_t = torch.tensor(pc, dtype=torch.float64).reshape(B, 3)
    vt_t = torch.tensor(vt, dtype=torch.int64).reshape(B)
    rad_t = torch.full((B,), float(rad), dtype=torch.float64) if np.isscalar(rad) else torch.tensor(rad)
    a = None if allow is None else torch.tensor(allow, dtype=torch.bool).reshape(B)
    return em.update(pc_t, vt_t, rad_t, a)


def odo(em: ExperienceMap, vtrans, vrot, dt=1.0):
    B = em.num_streams
    em.integrate_odometry(
        torch.tensor(vtrans, dtype=torch.float64).reshape(B),
        torch.tensor(vrot, dtype=torch.float64).reshape(B),
        torch.tensor(dt, dtype=torch.float64).expand(B),
    )


# ---------------------------------------------------------------------------------------------------
# odometry, wrapping, toroidal distance
def test_wrap_angle_range():
    x = torch.tensor([-PI, PI, 3 * PI, -3 * PI + 0.1, 0.5, 7.0], dtype=torch.float64)
    w = wrap_angle(x)
    expected = [PI, PI, PI, -PI + 0.1, 0.5, 7.0 - 2 * PI]
    assert torch.allclose(w, torch.tensor(expected, dtype=torch.float64), atol=1e-12)


def test_integrate_odometry_rotates_then_translates():
    em = ExperienceMap(cfg(exp_initial_em_deg=90.0), dtype=torch.float64)
    assert em.accum_facing.item() == pytest.approx(PI / 2)
    # turn +90 deg (to facing pi) then move 2 m: (-2, 0)
    odo(em, 2.0, PI / 2, 1.0)
    assert em.accum_facing.item() == pytest.approx(PI)
    assert em.accum_x.item() == pytest.approx(-2.0)
    assert em.accum_y.item() == pytest.approx(0.0, abs=1e-12)
    # half a second at 1 rad/s turning (facing pi + 0.5 wraps to -pi + 0.5) and 4 m/s
    odo(em, 4.0, 1.0, 0.5)
    f = -PI + 0.5
    assert em.accum_facing.item() == pytest.approx(f)
    assert em.accum_x.item() == pytest.approx(-2.0 + 2.0 * math.cos(f))
    assert em.accum_y.item() == pytest.approx(2.0 * math.sin(f))
    assert em.accum_time.item() == pytest.approx(1.5)


def test_delta_pc_is_toroidal_and_theta_corrected():
    em = ExperienceMap(cfg(pc_dim_xy=10, pc_dim_th=36), dtype=torch.float64)
    step(em, [0.5, 9.5, 35.0], 0)  # first experience's cell
    # x: 9.5 vs 0.5 -> 1 ; y: 0.5 vs 9.5 -> 1 ; th: 1 - 3 (vt_rad = 3 cells) = -2 -> 34 vs 35 -> 1
    d = em.delta_pc(
        torch.tensor([[9.5, 0.5, 1.0]], dtype=torch.float64),
        torch.tensor([2 * PI * 3 / 36], dtype=torch.float64),
    )
    assert d[0, 0].item() == pytest.approx(math.sqrt(3.0))
    d = em.delta_pc(
        torch.tensor([[3.0, 9.5, 17.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    )
    assert d[0, 0].item() == pytest.approx(math.sqrt(2.5**2 + 18.0**2))


# ---------------------------------------------------------------------------------------------------
# creation rule
def test_first_experience_and_linked_creation_geometry():
    em = ExperienceMap(cfg(exp_initial_em_deg=90.0), dtype=torch.float64)
    odo(em, 3.0, 1.0, 1.0)  # odometry before the first experience is discarded
    out = step(em, [5, 5, 9], 0)
    assert out["exp_id"].tolist() == [0] and out["new_exp"].tolist() == [True]
    assert out["closed_loop"].tolist() == [False]
    assert torch.allclose(out["pose"], torch.tensor([[0.0, 0.0, PI / 2]], dtype=torch.float64))
    assert int(em.num_links[0]) == 0
    assert em.accum_facing.item() == pytest.approx(PI / 2) and em.accum_x.item() == 0.0
    # straight ahead (facing 90 deg) 1 m in 2 s -> new template -> experience at (0, 1)
    odo(em, 0.5, 0.0, 2.0)
    out = step(em, [5, 6, 9], 1)
    assert out["exp_id"].tolist() == [1] and out["new_exp"].tolist() == [True]
    assert torch.allclose(out["pose"], torch.tensor([[0.0, 1.0, PI / 2]], dtype=torch.float64), atol=1e-12)
    assert em.links(0).tolist() == [[0, 1]]
    assert em.link_d[0, 0].item() == pytest.approx(1.0)
    assert em.link_heading[0, 0].item() == pytest.approx(0.0, abs=1e-12)
    assert em.link_facing[0, 0].item() == pytest.approx(0.0, abs=1e-12)
    assert em.link_dt[0, 0].item() == pytest.approx(2.0)
    # turn left 90 deg (facing pi), move 2 m -> (-2, 1, pi); heading/facing relative to th = pi/2
    odo(em, 2.0, PI / 2, 1.0)
    out = step(em, [3, 6, 18], 2)
    assert torch.allclose(out["pose"], torch.tensor([[-2.0, 1.0, PI]], dtype=torch.float64), atol=1e-12)
    assert em.link_src[0, 1].item() == 1 and em.link_dst[0, 1].item() == 2
    assert em.link_d[0, 1].item() == pytest.approx(2.0)
    assert em.link_heading[0, 1].item() == pytest.approx(PI / 2)
    assert em.link_facing[0, 1].item() == pytest.approx(PI / 2)
    # accumulators reset to the new experience's facing
    assert em.accum_x.item() == 0.0 and em.accum_time.item() == 0.0
    assert em.accum_facing.item() == pytest.approx(PI)


def test_stay_when_close_and_same_template():
    em = ExperienceMap(cfg(exp_delta_pc_threshold=2.0), dtype=torch.float64)
    step(em, [5, 5, 0], 0)
    odo(em, 1.0, 0.0)
    out = step(em, [6.5, 5, 0], 0)  # delta 1.5 < 2, same template: nothing happens
    assert out["exp_id"].tolist() == [0] and not out["new_exp"].item() and not out["closed_loop"].item()
    assert int(em.num_exps[0]) == 1 and em.accum_y.item() == pytest.approx(1.0)  # accumulators kept
    out = step(em, [7.5, 5, 0], 0)  # delta 2.5 > 2, no other experience of template 0 -> create
    assert out["new_exp"].item() and out["exp_id"].item() == 1
    assert em.links(0).tolist() == [[0, 1]]
    assert torch.allclose(out["pose"][0, :2], torch.tensor([0.0, 1.0], dtype=torch.float64), atol=1e-12)


def test_loop_closure_links_once_and_jumps():
    em = ExperienceMap(cfg(exp_delta_pc_threshold=1.0, exp_initial_em_deg=0.0), dtype=torch.float64)
    step(em, [5, 5, 0], 0)  # e0 at (0, 0, 0)
    odo(em, 1.0, 0.0)
    step(em, [6, 5, 0], 1)  # e1 at (1, 0, 0)
    odo(em, 1.0, PI / 2)
    step(em, [6, 6, 9], 2)  # e2 at (1, 1, pi/2)
    odo(em, math.sqrt(2), 3 * PI / 4)  # facing 5pi/4 = -3pi/4, back to (0, 0)
    out = step(em, [5.2, 5, 0], 0)  # template 0 again, 0.2 cells from e0 -> loop closure e2 -> e0
    assert out["closed_loop"].item() and not out["new_exp"].item() and out["exp_id"].item() == 0
    assert em.links(0).tolist() == [[0, 1], [1, 2], [2, 0]]
    assert em.link_d[0, 2].item() == pytest.approx(math.sqrt(2))
    assert em.link_heading[0, 2].item() == pytest.approx(3 * PI / 4)  # -3pi/4 - pi/2, wrapped
    assert em.link_facing[0, 2].item() == pytest.approx(3 * PI / 4)
    assert em.link_dt[0, 2].item() == pytest.approx(1.0)
    assert em.accum_facing.item() == pytest.approx(0.0, abs=1e-12)  # reset to e0's th
    # e0 -> e1 -> e2 -> e0 again, then e0 -> e2: every pair is linked already (either direction)
    for pc, vt, expected in (([6, 5, 0], 1, 1), ([6, 6, 9], 2, 2), ([5, 5, 0], 0, 0), ([6, 6, 9], 2, 2)):
        odo(em, 1.0, 0.0)
        out = step(em, pc, vt)
        assert out["closed_loop"].item() and out["exp_id"].item() == expected
        assert int(em.num_links[0]) == 3
        assert em.accum_x.item() == 0.0 and em.accum_time.item() == 0.0


def test_template_with_far_experiences_creates_new_one():
    em = ExperienceMap(cfg(exp_delta_pc_threshold=1.0), dtype=torch.float64)
    step(em, [5, 5, 0], 0)
    odo(em, 1.0, 0.0)
    step(em, [6, 5, 0], 1)
    odo(em, 1.0, 0.0)
    out = step(em, [12, 5, 0], 0)  # template 0 seen again but 7 cells from e0: a new experience
    assert out["new_exp"].item() and not out["closed_loop"].item() and out["exp_id"].item() == 2
    assert em.exp_vt[0, :3].tolist() == [0, 1, 0]
    assert em.links(0).tolist() == [[0, 1], [1, 2]]


def test_closest_of_several_experiences_is_chosen():
    em = ExperienceMap(cfg(exp_delta_pc_threshold=1.0), dtype=torch.float64)
    step(em, [5, 5, 0], 0)  # e0 (vt 0)
    step(em, [10, 5, 0], 1)  # e1 (vt 1)
    step(em, [15, 5, 0], 0)  # e2 (vt 0, far from e0)
    step(em, [15, 10, 0], 2)  # e3 (vt 2)
    step(em, [15, 15, 0], 3)  # e4 (vt 3)
    out = step(em, [14.6, 5.1, 0], 0)  # vt 0 again: e2 at 0.41 cells, e0 at 9.6 -> closure to e2
    assert out["closed_loop"].item() and out["exp_id"].item() == 2
    assert em.links(0)[-1].tolist() == [4, 2]


def test_teleport_makes_no_link():
    em = ExperienceMap(cfg(exp_initial_em_deg=0.0), dtype=torch.float64)
    step(em, [5, 5, 0], 0)
    odo(em, 2.0, 0.0)
    step(em, [7, 5, 0], 1)  # e1 at (2, 0)
    odo(em, 5.0, 0.0)
    em.teleport(torch.tensor([True]))
    assert em.current.item() == -1 and em.accum_x.item() == 0.0 and em.accum_time.item() == 0.0
    # a known template: jump to its (only) experience, no threshold, no link
    out = step(em, [15, 15, 20], 0)
    assert out["exp_id"].item() == 0 and not out["new_exp"].item() and not out["closed_loop"].item()
    assert int(em.num_links[0]) == 1
    # teleport again, then an unknown template: unlinked experience at last pose + odometry since
    em.teleport(torch.tensor([True]))
    odo(em, 1.0, PI / 2)  # facing: reset to e0's th (0), turn to pi/2, move 1 -> (0, 1)
    out = step(em, [1, 1, 1], 7)
    assert out["new_exp"].item() and out["exp_id"].item() == 2
    assert torch.allclose(out["pose"], torch.tensor([[0.0, 1.0, PI / 2]], dtype=torch.float64), atol=1e-12)
    assert int(em.num_links[0]) == 1
    # afterwards linking resumes normally
    odo(em, 1.0, 0.0)
    step(em, [1, 2, 1], 8)
    assert em.links(0).tolist() == [[0, 1], [2, 3]]


def test_frozen_stream_adds_nothing():
    em = ExperienceMap(cfg(exp_delta_pc_threshold=1.0, exp_loops=5), dtype=torch.float64)
    step(em, [5, 5, 0], 0)
    odo(em, 1.0, 0.0)
    step(em, [6, 5, 0], 1)
    odo(em, 1.0, 0.0)
    step(em, [7, 5, 0], 2)
    before = em.state_dict()
    # unknown template: stay on e2
    out = step(em, [8, 5, 0], 9, allow=[False])
    assert out["exp_id"].item() == 2 and not out["new_exp"].item()
    # template 0 far from e0 (would create): jump without link to e0, the closest of template 0
    out = step(em, [12, 5, 0], 0, allow=[False])
    assert out["exp_id"].item() == 0 and not out["new_exp"].item() and not out["closed_loop"].item()
    # template 1 near e1 (would close a loop): jump, but no link is added
    out = step(em, [6, 5, 0], 1, allow=[False])
    assert out["exp_id"].item() == 1 and out["closed_loop"].item()
    after = em.state_dict()
    for k in ("exp_pc", "exp_vt", "exp_pose", "num_exps", "link_src", "link_dst", "link_d", "num_links"):
        assert torch.equal(before[k], after[k]), k


def test_inactive_stream_is_untouched():
    em = ExperienceMap(cfg(exp_loops=5, exp_initial_em_deg=0.0), batch_size=2, dtype=torch.float64)
    step(em, [[5, 5, 0], [5, 5, 0]], [0, 0])
    odo(em, [1.0, 1.0], [0.0, 0.0])
    step(em, [[6, 5, 0], [6, 5, 0]], [1, 1])
    before = em.state_dict()
    odo(em, [1.0, 1.0], [0.0, 0.0])
    acc_before = em.accum_x.clone()
    out = em.update(
        torch.tensor([[9.0, 5, 0], [9.0, 5, 0]], dtype=torch.float64),
        torch.tensor([2, 2]),
        torch.zeros(2),
        active=torch.tensor([True, False]),
    )
    assert out["new_exp"].tolist() == [True, False] and out["exp_id"].tolist() == [2, 1]
    after = em.state_dict()
    assert after["prev_vt"].tolist() == [2, 1]
    assert em.accum_x[1].item() == acc_before[1].item() == pytest.approx(1.0)  # accumulators kept
    n = int(before["num_exps"][1])
    assert int(after["num_exps"][1]) == n and int(after["num_links"][1]) == 1
    assert torch.equal(after["exp_pose"][1, :n], before["exp_pose"][1, :n])
    torch.testing.assert_close(out["pose"][1], before["exp_pose"][1, 1])
    with pytest.raises(ValueError, match="active"):
        em.update(torch.zeros(2, 3), torch.tensor([0, 0]), torch.zeros(2), active=torch.tensor([1, 1]))


# ---------------------------------------------------------------------------------------------------
# relaxation
def _two_node_map(dtype=torch.float64, loops=2):
    em = ExperienceMap(cfg(exp_loops=loops, exp_correction=0.5), dtype=dtype)
    st = em.state_dict()
    st.update(
        exp_pc=torch.zeros(1, 2, 3),
        exp_vt=torch.tensor([[0, 1]]),
        exp_pose=torch.tensor([[[0.0, 0.0, 0.1], [2.0, 1.0, 0.5]]], dtype=torch.float64),
        num_exps=torch.tensor([2]),
        link_src=torch.tensor([[0]]),
        link_dst=torch.tensor([[1]]),
        link_d=torch.tensor([[1.0]]),
        link_heading=torch.tensor([[0.2]]),
        link_facing=torch.tensor([[0.3]]),
        link_dt=torch.tensor([[1.0]]),
        num_links=torch.tensor([1]),
        current=torch.tensor([1]),
        last_current=torch.tensor([-1]),
        prev_vt=torch.tensor([1]),
    )
    em.load_state_dict(st)
    return em


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_two_node_relaxation_matches_closed_form(dtype):
    em = _two_node_map(dtype)
    em.relax(2)
    # conserved: th_i + th_j and p_i + p_j; fixed point: th_j = th_i + facing, p_j = p_i + d u(th_i + h)
    th_i = (0.1 + 0.5 - 0.3) / 2
    th_j = th_i + 0.3
    c = np.array([1.0, 0.5])
    u = np.array([math.cos(th_i + 0.2), math.sin(th_i + 0.2)])
    expected = np.array([[*(c - 0.5 * u), th_i], [*(c + 0.5 * u), th_j]])
    tol = 1e-6 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(em.poses(0).double().numpy(), expected, atol=tol)
    em.relax(10)  # and it stays there
    np.testing.assert_allclose(em.poses(0).double().numpy(), expected, atol=tol)


def _load_graph(em, poses, src, dst, d, heading, facing, dt=None):
    n, m = len(poses), len(src)
    st = {
        "exp_pc": torch.zeros(1, n, 3),
        "exp_vt": torch.arange(n)[None],
        "exp_pose": torch.tensor([poses]),
        "num_exps": torch.tensor([n]),
        "link_src": torch.tensor([src]),
        "link_dst": torch.tensor([dst]),
        "link_d": torch.tensor([d], dtype=torch.float64),
        "link_heading": torch.tensor([heading]),
        "link_facing": torch.tensor([facing]),
        "link_dt": torch.tensor([dt if dt is not None else [1.0] * m], dtype=torch.float64),
        "num_links": torch.tensor([m]),
        "current": torch.tensor([0]),
        "prev_vt": torch.tensor([0]),
        "last_current": torch.tensor([-1]),
        "accum_x": torch.zeros(1),
        "accum_y": torch.zeros(1),
        "accum_facing": torch.zeros(1),
        "accum_time": torch.zeros(1),
    }
    em.load_state_dict(st)


def test_consistent_map_is_fixed_point():
    rng = np.random.default_rng(3)
    n = 12
    poses = np.column_stack([rng.normal(size=(n, 2)) * 3, rng.uniform(-PI, PI, n)])
    pairs = [(i, i + 1) for i in range(n - 1)] + [(11, 0), (3, 8), (5, 1), (2, 9)]
    src, dst, d, h, f = [], [], [], [], []
    for i, j in pairs:
        v = poses[j, :2] - poses[i, :2]
        src.append(i)
        dst.append(j)
        d.append(float(np.hypot(*v)))
        h.append(float(math.atan2(v[1], v[0]) - poses[i, 2]))
        f.append(float(poses[j, 2] - poses[i, 2]))
    em = ExperienceMap(cfg(exp_loops=20), dtype=torch.float64)
    _load_graph(em, poses.tolist(), src, dst, d, h, f)
    em.relax(50)
    got = em.poses(0).numpy()
    np.testing.assert_allclose(got[:, :2], poses[:, :2], atol=1e-6)
    dth = (got[:, 2] - poses[:, 2] + PI) % (2 * PI) - PI
    np.testing.assert_allclose(dth, 0.0, atol=1e-6)


def test_inconsistent_ring_converges_to_least_squares():
    # square ring, headings all 0 and consistent (facing 0); the four link displacements sum to (0.4, -0.2)
    disp = np.array([[1.0, 0.0], [0.0, 1.0], [-0.8, 0.0], [0.2, -1.2]])
    src, dst = [0, 1, 2, 3], [1, 2, 3, 0]
    d = np.hypot(disp[:, 0], disp[:, 1]).tolist()
    h = np.arctan2(disp[:, 1], disp[:, 0]).tolist()
    start = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.2, 1.0]])  # dead-reckoned from links 0-2
    poses = np.column_stack([start, np.zeros(4)]).tolist()
    em = ExperienceMap(cfg(), dtype=torch.float64)
    _load_graph(em, poses, src, dst, d, h, [0.0] * 4)
    em.relax(400)
    # least squares: min sum |p_j - p_i - disp|^2 with the centroid fixed (all degrees equal: conserved)
    A = np.zeros((5, 4))
    for k, (i, j) in enumerate(zip(src, dst)):
        A[k, i], A[k, j] = -1.0, 1.0
    A[4] = 1.0 / 4
    expected = np.linalg.lstsq(A, np.vstack([disp, start.mean(0)]), rcond=None)[0]
    got = em.poses(0).numpy()
    np.testing.assert_allclose(got[:, :2], expected, atol=1e-6)
    np.testing.assert_allclose(got[:, 2], 0.0, atol=1e-9)
    # each link carries a quarter of the inconsistency
    res = got[dst, :2] - got[src, :2] - disp
    np.testing.assert_allclose(res, np.tile([[-0.1, 0.05]], (4, 1)), atol=1e-6)


def test_high_degree_hub_is_stable():
    # a star with 8 leaves, all links inconsistent: the summed (unnormalised) Jacobi step would diverge
    n = 9
    poses = [[0.0, 0.0, 0.0]] + [[math.cos(k) * 3, math.sin(k) * 3, 0.0] for k in range(8)]
    src = [0] * 8 + [1]
    dst = list(range(1, 9)) + [2]
    em = ExperienceMap(cfg(exp_correction=0.5), dtype=torch.float64)
    _load_graph(em, poses, src, dst, [1.0] * 9, [0.0] * 9, [0.0] * 9)
    em.relax(300)
    p = em.poses(0).numpy()
    assert np.all(np.isfinite(p)) and np.abs(p).max() < 10
    # fixed point: summed signed link errors vanish at every node (with zero headings: a linear system)
    err = p[dst, :2] - p[src, :2] - np.array([[1.0, 0.0]])
    net = np.zeros((n, 2))
    np.add.at(net, src, err)
    np.add.at(net, dst, -err)
    np.testing.assert_allclose(net, 0.0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_square_loop_closes_and_relaxation_cuts_error(dtype):
    """4 sides x 10 steps of 1 m with biased heading noise; back at the start (step 40) the robot faces
    270 deg and sees a new view; turning in place to 0 deg (step 41) shows the start view again."""
    c = cfg(pc_dim_xy=30, pc_dim_th=36, exp_delta_pc_threshold=1.0, exp_loops=20, exp_initial_em_deg=0.0)
    em = ExperienceMap(c, dtype=dtype)
    rng = np.random.default_rng(7)
    true, dr = [np.zeros(2)], [np.zeros(2)]
    th_true = th_dr = 0.0
    step(em, [5, 5, 0], 0)
    for k in range(1, 42):
        turn = PI / 2 if k in (11, 21, 31, 41) else 0.0
        v = 0.0 if k == 41 else 1.0
        th_true += turn
        true.append(true[-1] + v * np.array([math.cos(th_true), math.sin(th_true)]))
        vrot = turn + 0.015 + rng.normal(0, 0.005)  # biased heading noise (0.6 rad over the loop)
        vtrans = v * (1.0 + rng.normal(0, 0.03))
        th_dr += vrot
        dr.append(dr[-1] + vtrans * np.array([math.cos(th_dr), math.sin(th_dr)]))
        odo(em, vtrans, vrot, 1.0)
        pc = [5 + true[-1][0], 5 + true[-1][1], (th_true / (2 * PI) * 36) % 36]
        out = step(em, pc, 0 if k == 41 else k)
        if k <= 40:
            assert out["new_exp"].item() and out["exp_id"].item() == k
    assert out["closed_loop"].item() and out["exp_id"].item() == 0
    assert em.links(0)[-1].tolist() == [40, 0]
    assert int(em.num_exps[0]) == 41
    for _ in range(10):  # stay at the start for a few frames (same view): 20 relaxation passes each
        out = step(em, [5, 5, 0], 0)
        assert not out["new_exp"].item() and out["exp_id"].item() == 0
    p = em.poses(0).double().numpy()
    # start-end error: experience 40 and experience 0 are at the same true place
    dr_err = np.linalg.norm(dr[40] - dr[0])
    map_err = np.linalg.norm(p[40, :2] - p[0, :2])
    assert dr_err > 2.0  # the noise is large enough to matter
    assert map_err <= 0.1 * dr_err, (map_err, dr_err)

    # the whole map: after the best rigid alignment the error is far below dead reckoning's
    def rmse_aligned(est, ref):
        e, r = est - est.mean(0), ref - ref.mean(0)
        u, _, vt = np.linalg.svd(e.T @ r)
        rot = u @ vt
        return float(np.sqrt((((e @ rot) - r) ** 2).sum(1).mean()))

    ref = np.stack(true[:41])
    assert rmse_aligned(p[:41, :2], ref) < 0.3 * rmse_aligned(np.stack(dr[:41]), ref)


# ---------------------------------------------------------------------------------------------------
# batching, growth, persistence
def _scenario(seed: int, T: int = 60):
    rng = np.random.default_rng(seed)
    frames = []
    pc = rng.uniform(0, 20, 3)
    for t in range(T):
        pc = pc + rng.normal(0, 0.7, 3)
        frames.append(
            dict(
                pc=pc.copy(),
                vt=int(rng.integers(0, 6)),
                rad=float(rng.uniform(-0.3, 0.3)),
                allow=bool(rng.random() > 0.15) or t < 3,
                tele=bool(rng.random() < 0.05),
                vtrans=float(rng.uniform(0, 1)),
                vrot=float(rng.normal(0, 0.4)),
                dt=float(rng.uniform(0.5, 1.5)),
            )
        )
    return frames


def test_batched_equals_separate():
    c = cfg(exp_delta_pc_threshold=1.5, exp_loops=5)
    scen = [_scenario(s) for s in (1, 2, 3)]
    # stream 2 starts its map later: it only sees frames from t = 10 on (same inputs, no updates before)
    B = 3
    batched = ExperienceMap(c, batch_size=B, capacity=2, link_capacity=2)
    singles = [ExperienceMap(c, capacity=2, link_capacity=2) for _ in range(B)]
    for t in range(60):
        fr = [s[t] for s in scen]
        tele = torch.tensor([f["tele"] for f in fr])
        batched.teleport(tele)
        batched.integrate_odometry(
            torch.tensor([f["vtrans"] for f in fr]),
            torch.tensor([f["vrot"] for f in fr]),
            torch.tensor([f["dt"] for f in fr]),
        )
        allow = torch.tensor([f["allow"] for f in fr])
        vts = torch.tensor([f["vt"] if not (b == 2 and t < 10) else 0 for b, f in enumerate(fr)])
        if t < 10:
            # stream 2 is held frozen on an empty map: nothing can be created
            allow[2] = False
        out = batched.update(
            torch.tensor(np.stack([f["pc"] for f in fr]), dtype=torch.float32),
            vts,
            torch.tensor([f["rad"] for f in fr]),
            allow,
        )
        for b in range(B):
            f = fr[b]
            sm = singles[b]
            sm.teleport(torch.tensor([f["tele"]]))
            sm.integrate_odometry(
                torch.tensor([f["vtrans"]]), torch.tensor([f["vrot"]]), torch.tensor([f["dt"]])
            )
            o = sm.update(
                torch.tensor(f["pc"][None], dtype=torch.float32),
                vts[b : b + 1],
                torch.tensor([f["rad"]]),
                allow[b : b + 1],
            )
            for k in ("exp_id", "new_exp", "closed_loop"):
                assert o[k].item() == out[k][b].item(), (t, b, k)
            torch.testing.assert_close(o["pose"][0], out["pose"][b], atol=1e-6, rtol=0, equal_nan=True)
    assert len({int(n) for n in batched.num_exps}) > 1  # streams really differ
    assert batched.capacity > 2 and batched.link_capacity > 2  # storage grew
    for b in range(B):
        torch.testing.assert_close(singles[b].poses(0), batched.poses(b), atol=1e-6, rtol=0)
        assert torch.equal(singles[b].links(0), batched.links(b))
        m = int(batched.num_links[b])
        for k in ("link_d", "link_heading", "link_facing", "link_dt"):
            torch.testing.assert_close(
                getattr(singles[b], k)[0, :m], getattr(batched, k)[b, :m], atol=1e-6, rtol=0
            )
        for k in ("accum_x", "accum_y", "accum_facing", "accum_time"):
            torch.testing.assert_close(getattr(singles[b], k)[0], getattr(batched, k)[b], atol=1e-6, rtol=0)
    assert int(batched.num_exps[2]) > 0


def test_growth_keeps_content():
    em = ExperienceMap(cfg(exp_initial_em_deg=0.0), capacity=1, link_capacity=1, dtype=torch.float64)
    for k in range(9):
        odo(em, 1.0, 0.0)
        step(em, [k, 0, 0], k)
    assert em.capacity == 16 and em.link_capacity == 8
    np.testing.assert_allclose(em.poses(0)[:, 0].numpy(), np.arange(9.0))
    assert em.links(0).tolist() == [[i, i + 1] for i in range(8)]
    assert em.exp_vt[0, :9].tolist() == list(range(9))


def test_state_dict_roundtrip_and_clone():
    c = cfg(exp_delta_pc_threshold=1.5, exp_loops=3)
    em = ExperienceMap(c, batch_size=2)
    fr = [_scenario(5, 30), _scenario(6, 30)]

    def run(m, t0, t1):
        outs = []
        for t in range(t0, t1):
            f = [fr[0][t], fr[1][t]]
            m.integrate_odometry(
                torch.tensor([x["vtrans"] for x in f]), torch.tensor([x["vrot"] for x in f]), 1.0
            )
            outs.append(
                m.update(
                    torch.tensor(np.stack([x["pc"] for x in f]), dtype=torch.float32),
                    torch.tensor([x["vt"] for x in f]),
                    torch.tensor([x["rad"] for x in f]),
                )
            )
        return outs

    run(em, 0, 15)
    sd = em.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    assert sd["exp_pose"].shape == (2, int(em.num_exps.max()), 3)
    assert sd["link_src"].shape == (2, int(em.num_links.max()))
    other = ExperienceMap(c, batch_size=2)
    other.load_state_dict(sd)
    twin = em.clone()
    a, b, cl = run(em, 15, 30), run(other, 15, 30), run(twin, 15, 30)
    for oa, ob, oc in zip(a, b, cl):
        for k in oa:
            assert torch.equal(oa[k].nan_to_num(-9), ob[k].nan_to_num(-9)), k
            assert torch.equal(oa[k].nan_to_num(-9), oc[k].nan_to_num(-9)), k
    # the clone is independent: changing it leaves the original alone
    n0 = em.num_exps.clone()
    twin.teleport(torch.tensor([True, True]))
    twin.update(torch.zeros(2, 3), torch.tensor([99, 99]), torch.zeros(2))
    assert torch.equal(em.num_exps, n0) and not torch.equal(twin.num_exps, n0)


def test_load_state_dict_validation():
    em = ExperienceMap(cfg(), batch_size=1)
    step(em, [1, 1, 1], 0)
    odo(em, 1.0, 0.0)
    step(em, [3, 1, 1], 1)
    good = em.state_dict()
    cases = {
        "exp_vt": good["exp_vt"].float(),
        "exp_pose": good["exp_pose"][:, :1],
        "link_dst": torch.tensor([[5]]),
        "num_exps": torch.tensor([7]),
        "current": torch.tensor([3]),
        "accum_x": torch.zeros(2),
    }
    fresh = ExperienceMap(cfg(), batch_size=1)
    before = fresh.state_dict()
    for key, bad in cases.items():
        with pytest.raises(ValueError, match=key):
            fresh.load_state_dict({**good, key: bad})
    with pytest.raises(ValueError, match="link_dt"):
        fresh.load_state_dict({k: v for k, v in good.items() if k != "link_dt"})
    after = fresh.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


# ---------------------------------------------------------------------------------------------------
# paths
def test_shortest_paths_on_hand_built_graph():
    #   0 --1-- 1 --1-- 2 --1-- 3       link times: 0-1: 5, 1-2: 5, 0-2: 1 (distance 3), 2-3: 1
    #    \_______3_____/                 node 4 isolated; 3->2 duplicate with distance 0.5
    em = ExperienceMap(cfg())
    poses = [[0.0, 0.0, 0.0]] * 5
    _load_graph(
        em,
        poses,
        src=[0, 2, 0, 2, 3],
        dst=[1, 1, 2, 3, 2],
        d=[1.0, 1.0, 3.0, 1.0, 0.5],
        heading=[0.0] * 5,
        facing=[0.0] * 5,
        dt=[5.0, 5.0, 1.0, 1.0, 2.0],
    )
    assert em.shortest_path(0, 0, 3) == [0, 1, 2, 3]
    assert em.shortest_path(0, 3, 0, weight="time") == [3, 2, 0]
    assert em.shortest_path(0, 0, 4) == []
    assert em.shortest_path(0, 2, 2) == [2]
    dist = em.distances_from(0, 0)
    np.testing.assert_allclose(dist.numpy(), [0.0, 1.0, 2.0, 2.5, np.inf])
    np.testing.assert_allclose(em.distances_from(0, 3, weight="time").numpy(), [2.0, 6.0, 1.0, 0.0, np.inf])
    with pytest.raises(ValueError, match="weight"):
        em.shortest_path(0, 0, 1, weight="hops")
    with pytest.raises(ValueError, match="dst"):
        em.shortest_path(0, 0, 5)
    with pytest.raises(ValueError, match="stream"):
        em.distances_from(1, 0)


# ---------------------------------------------------------------------------------------------------
# validation, read-outs
def test_input_validation_leaves_state_unchanged():
    em = ExperienceMap(cfg(), batch_size=2)
    em.update(torch.zeros(2, 3), torch.tensor([0, 1]), torch.zeros(2))
    before = em.state_dict()
    bad_calls = [
        ("pc_centre", lambda: em.update(torch.zeros(2, 2), torch.tensor([0, 1]), torch.zeros(2))),
        (
            "pc_centre",
            lambda: em.update(
                torch.tensor([[0.0, float("nan"), 0], [0, 0, 0]]), torch.tensor([0, 1]), torch.zeros(2)
            ),
        ),
        ("vt_id", lambda: em.update(torch.zeros(2, 3), torch.tensor([0, -1]), torch.zeros(2))),
        ("vt_id", lambda: em.update(torch.zeros(2, 3), torch.tensor([0.0, 1.0]), torch.zeros(2))),
        (
            "vt_rad",
            lambda: em.update(torch.zeros(2, 3), torch.tensor([0, 1]), torch.tensor([0.0, float("inf")])),
        ),
        (
            "allow_create",
            lambda: em.update(torch.zeros(2, 3), torch.tensor([0, 1]), torch.zeros(2), torch.tensor([1, 0])),
        ),
        ("vtrans", lambda: em.integrate_odometry(torch.zeros(3), torch.zeros(2), torch.ones(2))),
        (
            "vrot",
            lambda: em.integrate_odometry(torch.zeros(2), torch.tensor([0.0, float("nan")]), torch.ones(2)),
        ),
        ("dt", lambda: em.integrate_odometry(torch.zeros(2), torch.zeros(2), torch.tensor([1.0, -1.0]))),
        ("mask", lambda: em.teleport(torch.tensor([1, 0]))),
    ]
    for name, call in bad_calls:
        with pytest.raises(ValueError, match=name):
            call()
    after = em.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_constructor_validation():
    with pytest.raises(ValueError, match="batch_size"):
        ExperienceMap(cfg(), batch_size=0)
    with pytest.raises(ValueError, match="dtype"):
        ExperienceMap(cfg(), dtype=torch.int64)
    with pytest.raises(ValueError, match="config"):
        ExperienceMap({"exp_loops": 3})


def test_plot_draws_experiences_and_links():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    em = ExperienceMap(cfg(exp_initial_em_deg=0.0))
    for k in range(4):
        odo(em, 1.0, 0.0)
        step(em, [k, 0, 0], k)
    fig, ax = em.plot(0)
    assert ax.figure is fig
    lines = ax.collections[0]
    assert len(lines.get_segments()) == 3
    assert ax.collections[1].get_offsets().shape == (4, 2)
    plt.close(fig)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.gpu
def test_cuda_matches_cpu():
    c = cfg(exp_delta_pc_threshold=1.5, exp_loops=5)
    maps = [ExperienceMap(c, batch_size=2, device=d, dtype=torch.float64) for d in ("cpu", "cuda")]
    fr = [_scenario(8, 40), _scenario(9, 40)]
    for t in range(40):
        f = [fr[0][t], fr[1][t]]
        outs = []
        for m in maps:
            m.integrate_odometry(
                torch.tensor([x["vtrans"] for x in f]), torch.tensor([x["vrot"] for x in f]), 1.0
            )
            outs.append(
                m.update(
                    torch.tensor(np.stack([x["pc"] for x in f])),
                    torch.tensor([x["vt"] for x in f]),
                    torch.tensor([x["rad"] for x in f]),
                )
            )
        assert torch.equal(outs[0]["exp_id"], outs[1]["exp_id"].cpu())
        torch.testing.assert_close(outs[0]["pose"], outs[1]["pose"].cpu(), atol=1e-9, rtol=0, equal_nan=True)


def test_one_pass_hand_worked_with_wrapped_facing_error_and_hub():
    """One relaxation pass on a 3-node star (hub 0 of degree 2), hand-worked: link 0->1 with a facing
    error that wraps (th_1 - th_0 - facing = 4.0 -> 4.0 - 2 pi), link 0->2 with a position error only."""
    em = ExperienceMap(cfg(exp_correction=0.5), 1, dtype=torch.float64)
    poses = [[0.0, 0.0, 0.0], [1.0, 0.0, 4.5], [0.0, 2.5, 0.0]]
    _load_graph(em, poses, [0, 0], [1, 2], [1.0, 2.0], [0.0, PI / 2], [0.5, 0.0])
    em.relax(1)
    f1 = 4.0 - 2 * PI  # wrapped facing error of link 0->1; its position error is zero
    e2 = np.array([0.0, 0.5])  # p_2 - (p_0 + 2 (cos, sin)(0 + pi/2))
    hub = np.array([0.0, 0.0, 0.0]) + 0.5 / 2 * (np.array([0.0, 0.0, f1]) + np.array([*e2, 0.0]))
    n1 = np.array([1.0, 0.0, 4.5]) - 0.5 * np.array([0.0, 0.0, f1])
    n2 = np.array([0.0, 2.5, 0.0]) - 0.5 * np.array([*e2, 0.0])
    expected = np.stack([hub, n1, n2])
    expected[:, 2] = (expected[:, 2] + PI) % (2 * PI) - PI  # th stored in (-pi, pi]
    np.testing.assert_allclose(em.poses(0).numpy(), expected, atol=1e-7)  # heading loads as float32


# ---------------------------------------------------------------------------------------------------
# decided, then applied: the action codes
def test_action_codes_follow_the_rule_case_by_case():
    """A hand-driven walk through every case of the rule, with the MapAction each frame must report."""
    from torchrl_ratslam.ratslam import MapAction as A

    em = ExperienceMap(cfg(), batch_size=1, dtype=torch.float64)

    def act(pc, vt, allow=None):
        return A(int(step(em, pc, vt, allow=allow)["action"][0]))

    assert act([1, 1, 1], 0) is A.CREATE  # the first experience
    assert act([1, 1, 1], 0) is A.NOTHING  # same view, same cell
    odo(em, 1.0, 0.0)
    assert act([5, 1, 1], 1) is A.CREATE_LINKED  # a new view
    assert act([9, 1, 1], 1) is A.CREATE_LINKED  # same view, moved past the threshold: no close one
    assert act([1.2, 1, 1], 0) is A.CLOSE_LOOP  # back at experience 0: loop closure, new link 2 -> 0
    assert em.links(0).tolist() == [[0, 1], [1, 2], [2, 0]]
    assert act([9, 1, 1], 1) is A.REVISIT  # back at 2: close, but 0 and 2 are linked already
    assert int(em.current[0]) == 2 and int(em.num_links[0]) == 3
    assert act([15, 1, 1], 7, allow=[False]) is A.NOTHING  # frozen: a new view adds nothing
    assert act([6.5, 1, 1], 1, allow=[False]) is A.JUMP  # frozen, moved on: the closest of view 1
    assert int(em.current[0]) == 1 and int(em.num_exps[0]) == 3
    em.teleport(torch.tensor([True]))
    assert act([3, 3, 3], 0) is A.JUMP  # after a teleport a seen view re-localises, without a link
    em.teleport(torch.tensor([True]))
    assert act([3, 3, 3], 9) is A.CREATE  # ... and an unseen one starts an unlinked experience
    assert int(em.num_exps[0]) == 4 and int(em.num_links[0]) == 3
    out = em.update(torch.zeros(1, 3), torch.tensor([0]), torch.zeros(1), active=torch.tensor([False]))
    assert int(out["action"][0]) == A.NOTHING and not bool(out["new_exp"][0] | out["closed_loop"][0])
