"""2-D ICP for map evaluation: recovered transforms against the known ones, the RMSE against brute-force
nearest neighbours and closed forms, multi-start, outlier rejection, trimming, apply() and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_ratslam.ratslam.icp import ICPResult, icp, map_rmse

SHIFT = np.array([2.0, -1.0])


def _rot(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _move(points: np.ndarray, angle: float, shift=SHIFT) -> np.ndarray:
    return points @ _rot(angle).T + shift


def _brute_nn_rmse(source: np.ndarray, target: np.ndarray) -> float:
    """RMSE of every source point's distance to its nearest target point, all pairs by numpy."""
    d2 = ((source[:, None, :] - target[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.min(axis=1).mean()))


def _l_shape(seed: int = 0) -> np.ndarray:
    """Points at random along an L (arms 4 m and 2 m): asymmetric, so only one alignment fits."""
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0.0, 4.0, 50), rng.uniform(0.0, 2.0, 25)
    return np.r_[np.c_[a, np.zeros_like(a)], np.c_[np.zeros_like(b), b]]


def _cloud(seed: int, n: int = 100) -> np.ndarray:
    """An anisotropic Gaussian cloud (sd 2 m by 1 m): no symmetry, and denser in the middle."""
    return np.random.default_rng(seed).normal(size=(n, 2)) * [2.0, 1.0]


def test_recovers_a_small_rotation_and_shift():
    src = _cloud(0)
    res = icp(src, _move(src, 0.4))
    np.testing.assert_allclose(res.rotation, _rot(0.4), atol=1e-9)
    np.testing.assert_allclose(res.translation, SHIFT, atol=1e-9)
    assert res.angle == pytest.approx(0.4, abs=1e-9)
    assert res.rmse < 1e-9 and res.converged and 1 <= res.iterations < 100
    np.testing.assert_allclose(
        res.matrix, [[*_rot(0.4)[0], 2.0], [*_rot(0.4)[1], -1.0], [0, 0, 1]], atol=1e-9
    )


def test_large_rotation_needs_multi_start():
    src = _l_shape()
    tgt = _move(src, math.radians(170.0))
    single = icp(src, tgt)  # one start at 0 rad, 170 degrees away: a local minimum
    assert single.rmse > 0.1
    assert abs(single.angle - math.radians(170.0)) > 0.1
    multi = icp(src, tgt, rotations=8)  # a start at 180 degrees, 10 degrees away
    assert multi.angle == pytest.approx(math.radians(170.0), abs=1e-9)
    np.testing.assert_allclose(multi.translation, SHIFT, atol=1e-9)
    assert multi.rmse < 1e-9
    # the starts turn about the centroids: a map far from the origin, turned half a turn about its
    # centroid, is met exactly by the second of two starts, so one fit step ends it
    far = src + [100.0, 50.0]
    half = 2.0 * far.mean(axis=0) - far
    res = icp(far, half, rotations=2)
    assert res.angle == pytest.approx(math.pi, abs=1e-9) and res.rmse < 1e-9 and res.iterations == 1
    # an initial guess near the truth does it with a single start, as a pair or a 3x3 matrix
    guess = (_rot(math.radians(175.0)), np.array([2.2, -0.8]))
    m = np.eye(3)
    m[:2, :2], m[:2, 2] = guess
    for initial in (guess, m, torch.as_tensor(m)):
        res = icp(src, tgt, initial=initial)
        assert res.angle == pytest.approx(math.radians(170.0), abs=1e-9) and res.rmse < 1e-9


def test_subsampled_target_rmse_is_the_closed_form():
    # target: 40 points; source: the same 40 in another frame plus, for 10 of them, a pair q + e, q - e.
    # Both of a pair match q, and |R(q+e)+t-q|^2 + |R(q-e)+t-q|^2 = 2|Rq+t-q|^2 + 2|e|^2: the pairs do not
    # pull on the fit, the true transform stays the optimum and rmse = sqrt(sum 2|e_j|^2 / N).
    rng = np.random.default_rng(3)
    base = rng.uniform(0.0, 5.0, size=(40, 2))
    gap = np.min(np.linalg.norm(base[:, None] - base[None], axis=-1) + np.eye(40) * 1e9)
    e = rng.normal(size=(10, 2))
    e *= (0.2 * gap / np.linalg.norm(e, axis=1))[:, None]  # well inside half the closest spacing
    src = np.r_[base, base[:10] + e, base[:10] - e]
    tgt = _move(base, 0.4)
    n, m = len(src), len(tgt)
    assert (n, m) == (60, 40)
    res = icp(src, tgt)
    np.testing.assert_allclose(res.rotation, _rot(0.4), atol=1e-9)
    np.testing.assert_allclose(res.translation, SHIFT, atol=1e-9)
    closed = math.sqrt(2.0 * float((e**2).sum()) / n)
    assert res.rmse == pytest.approx(closed, rel=1e-9)
    assert res.rmse == pytest.approx(_brute_nn_rmse(_move(src, 0.4), tgt), rel=1e-9)


def test_rmse_is_over_all_source_points_by_brute_force():
    # a noisy random half of a cloud against the whole cloud moved: ICP lands near, not on, the truth
    rng = np.random.default_rng(4)
    full = _cloud(4, 120)
    tgt = _move(full, 0.3)
    src = full[rng.permutation(120)[:60]] + rng.normal(0.0, 0.02, size=(60, 2))
    guess = (_rot(0.25), SHIFT + 0.05)
    for kwargs in ({}, {"trim": 0.5}, {"max_distance": 0.1}):
        res = icp(src, tgt, initial=guess, **kwargs)
        assert res.rmse == pytest.approx(_brute_nn_rmse(res.apply(src), tgt), rel=1e-12)
        assert abs(res.angle - 0.3) < 0.02
    plain = icp(src, tgt, initial=guess)
    assert plain.rmse <= _brute_nn_rmse(_move(src, 0.3), tgt)  # at least as good as the true transform


def _with_outliers(seed: int = 0):
    """A uniform 4 m square of 100 points, the target turned by 0.2 rad, and in the source 10 % of the
    points moved 5 m straight out from the centre, so they end >= 5 - 2 sqrt(2) m outside the square."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-2.0, 2.0, size=(100, 2))
    tgt = _move(src, 0.2)
    moved = src.copy()
    idx = rng.choice(100, 10, replace=False)
    out = src[idx] / np.linalg.norm(src[idx], axis=1, keepdims=True)
    moved[idx] += 5.0 * out
    return moved, tgt, idx


def test_trimmed_icp_ignores_outliers():
    src, tgt, idx = _with_outliers()
    d_out = np.sqrt(((_move(src[idx], 0.2)[:, None] - tgt[None]) ** 2).sum(-1)).min(axis=1)
    assert d_out.min() > 2.0  # the premise: at the truth every outlier is farther than max_distance
    plain = icp(src, tgt)
    off = max(np.abs(plain.rotation - _rot(0.2)).max(), np.abs(plain.translation - SHIFT).max())
    assert off > 1e-3  # the outliers pull the plain fit away
    for kwargs in ({"trim": 0.9}, {"max_distance": 1.0}):
        res = icp(src, tgt, **kwargs)
        np.testing.assert_allclose(res.rotation, _rot(0.2), atol=1e-6)
        np.testing.assert_allclose(res.translation, SHIFT, atol=1e-6)
        # the rmse still counts the outliers: at the truth, exactly their distances over all 100 points
        assert res.rmse == pytest.approx(math.sqrt((d_out**2).sum() / 100), rel=1e-6)


def test_hand_worked_three_points():
    tgt = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    res = icp(tgt + [1.0, 0.0], tgt)  # source = target shifted by (1, 0): apply(source) ~ target
    np.testing.assert_allclose(res.translation, [-1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(res.rotation, np.eye(2), atol=1e-12)
    assert res.angle == pytest.approx(0.0, abs=1e-12) and res.rmse < 1e-12 and res.converged
    np.testing.assert_allclose(res.apply(tgt + [1.0, 0.0]), tgt, atol=1e-12)


def test_no_pair_within_max_distance_stops():
    tgt = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    src = tgt * 3.0  # centroids matched, the nearest pairs are > 0.5 m apart
    res = icp(src, tgt, max_distance=0.1)
    assert res.iterations == 0 and not res.converged
    np.testing.assert_allclose(res.rotation, np.eye(2))
    np.testing.assert_allclose(res.translation, tgt.mean(0) - src.mean(0))


def test_ties_keep_the_first_start():
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # fits itself at 0, 90, 180, 270 deg
    res = icp(sq, sq, rotations=4)
    assert res.angle == pytest.approx(0.0, abs=1e-12) and res.rmse < 1e-12


def test_apply_wraps_heading_and_keeps_torch():
    res = ICPResult(_rot(math.pi / 2), [1.0, 2.0], math.pi / 2, 0.0, 1, True)
    poses = np.array([[1.0, 0.0, 3.0], [0.0, 0.0, -3.0]])
    out = res.apply(poses)
    # (1, 0) turned a quarter turn is (0, 1), plus (1, 2); 3 + pi/2 = 4.5708 -> 4.5708 - 2 pi
    np.testing.assert_allclose(out[0], [1.0, 3.0, 3.0 + math.pi / 2 - 2 * math.pi], atol=1e-12)
    np.testing.assert_allclose(out[1], [1.0, 2.0, -3.0 + math.pi / 2], atol=1e-12)
    assert np.all((out[:, 2] > -math.pi) & (out[:, 2] <= math.pi))
    half = ICPResult(np.eye(2), [0.0, 0.0], math.pi, 0.0, 1, True).apply([[0.0, 0.0, 0.0]])
    assert half[0, 2] == pytest.approx(math.pi)  # pi stays pi, not -pi
    t = res.apply(torch.tensor(poses, dtype=torch.float32))
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    np.testing.assert_allclose(t.numpy(), out, atol=1e-6)
    hom = np.c_[poses[:, :2], np.ones(2)] @ res.matrix.T
    np.testing.assert_allclose(hom[:, :2], out[:, :2], atol=1e-12)
    with pytest.raises(ValueError, match="points"):
        res.apply(np.zeros((3, 4)))


def test_torch_input_map_rmse_and_determinism():
    src = _l_shape(1)
    tgt = _move(src, -2.0)
    a = icp(torch.as_tensor(src, dtype=torch.float64), torch.as_tensor(tgt), rotations=8)
    b = icp(src, tgt, rotations=8)
    assert a.angle == b.angle and a.rmse == b.rmse and np.array_equal(a.rotation, b.rotation)
    assert a.angle == pytest.approx(-2.0, abs=1e-9)
    assert map_rmse(src, tgt, rotations=8) == b.rmse
    poses = np.c_[src, np.zeros(len(src))]  # (N, 3): th is ignored by the fit
    assert icp(poses, tgt, rotations=8).angle == b.angle
    with pytest.raises(ValueError, match="rotations"):
        map_rmse(src, tgt, rotations=0)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"source": np.zeros((2, 2))}, "source"),
        ({"target": np.zeros((2, 3))}, "target"),
        ({"source": np.r_[np.zeros((4, 2)), [[np.nan, 0.0]]]}, "source"),
        ({"target": np.r_[np.zeros((4, 2)), [[np.inf, 0.0]]]}, "target"),
        ({"source": np.zeros((5, 4))}, "source"),
        ({"target": np.zeros(5)}, "target"),
        ({"trim": 0.0}, "trim"),
        ({"trim": 1.5}, "trim"),
        ({"rotations": 0}, "rotations"),
        ({"rotations": 2.5}, "rotations"),
        ({"max_distance": 0.0}, "max_distance"),
        ({"max_distance": -1.0}, "max_distance"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"tolerance": -1.0}, "tolerance"),
        ({"initial": np.eye(2)}, "initial"),
        ({"initial": (2 * np.eye(2), np.zeros(2))}, "initial"),
        ({"initial": (np.diag([1.0, -1.0]), np.zeros(2))}, "initial"),
        ({"initial": np.ones((3, 3))}, "initial"),
    ],
)
def test_bad_input_names_the_argument(kwargs, name):
    args = {"source": _cloud(0, 10), "target": _cloud(1, 10)}
    args.update(kwargs)
    src, tgt = args.pop("source"), args.pop("target")
    with pytest.raises(ValueError, match=name):
        icp(src, tgt, **args)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(20, 60),
    angle=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-10.0, 10.0), st.floats(-10.0, 10.0)),
)
def test_multi_start_recovers_any_angle(seed, n, angle, shift):
    # an anisotropic Gaussian cloud: no symmetry, so one rotation fits
    src = np.random.default_rng(seed).normal(size=(n, 2)) * [3.0, 1.0]
    res = icp(src, _move(src, angle, np.array(shift)), rotations=8)
    err = math.remainder(res.angle - angle, 2.0 * math.pi)
    assert abs(err) < 1e-6
    assert res.rmse < 1e-6


def test_densify_compares_maps_by_their_links_not_their_node_spacing():
    """Two samplings of one square path (nodes 0.5 m apart, the second offset by 0.25 m along it): node to
    node every second-sampling node is 0.25 m from the nearest first-sampling node (hand-worked), but it
    lies on the first sampling's links, so onto the densified links the RMSE is below the spacing."""
    from torchrl_ratslam.ratslam.icp import densify

    def square(offset):
        s = np.arange(32) * 0.5 + offset  # arc length along the 16 m perimeter of a 4 m square
        side, f = (s // 4.0).astype(int) % 4, s % 4.0
        corners = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])
        return corners[side] + (corners[side + 1] - corners[side]) * (f / 4.0)[:, None]

    a, b = square(0.0), square(0.25)
    d = np.sqrt(((b[:, None, :] - a[None, :, :]) ** 2).sum(-1)).min(1)
    assert np.allclose(d, 0.25)  # by hand: halfway between two nodes of one side
    path = densify(a, np.stack([np.arange(32), (np.arange(32) + 1) % 32], 1), spacing=0.01)
    assert path.shape == (32 + 32 * 49, 2)  # 0.5 m links: 49 points inside each
    assert icp(b, path, max_iterations=1).rmse < 0.01 / 2 + 1e-12
    with pytest.raises(ValueError, match="edges"):
        densify(a, [[0, 32]], 0.1)
    with pytest.raises(ValueError, match="spacing"):
        densify(a, [[0, 1]], 0.0)
