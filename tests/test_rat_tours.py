"""Rat trajectories: exact clean odometry, seeded noise, ATE / rigid alignment, the ``rat_room`` preset."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from torchrl_ratslam.envs.tours import OdometryNoise, Tour, motion_headings
from torchrl_ratslam.metrics import absolute_trajectory_error, path_extent, rigid_align
from torchrl_ratslam.ratslam import PRESETS, RatSLAM, RatSLAMConfig

SMALL = dict(height=16, width=64)


@pytest.fixture(scope="module")
def sargolini() -> Tour:
    return Tour.rat("sargolini", fps=10.0, **SMALL)  # all 600 s


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


# ------------------------------------------------------------------ exact odometry
def test_clean_odometry_integrates_to_the_true_poses(sargolini):
    """Rotate by vrot*dt, then translate vtrans*dt along the new facing (the experience map's order),
    written out here by hand: the whole 600 s come back to float rounding."""
    od, truth = sargolini.odometry, sargolini.poses
    assert len(sargolini) == 5997  # 600 s at 10 fps (the recording ends 0.3 s before 600 s)
    x, y, th = truth[0]
    worst_xy = worst_th = 0.0
    for k in range(1, len(sargolini)):
        th = th + od["vrot"][k] * od["dt"][k]
        step = od["vtrans"][k] * od["dt"][k]
        x, y = x + step * math.cos(th), y + step * math.sin(th)
        worst_xy = max(worst_xy, math.hypot(x - truth[k, 0], y - truth[k, 1]))
        worst_th = max(worst_th, abs(float(_wrap(th - truth[k, 2]))))
    assert worst_xy < 1e-9 and worst_th < 1e-9
    # the path is long (~60 m): an error that grew per frame could not hide
    assert np.sum(np.hypot(*np.diff(truth[:, :2], axis=0).T)) > 30.0
    np.testing.assert_allclose(sargolini.dead_reckoning(), truth, atol=1e-9)


def test_every_frame_moves_along_its_heading_and_standing_does_not_turn(sargolini):
    d = np.diff(sargolini.poses[:, :2], axis=0)
    step = np.hypot(d[:, 0], d[:, 1])
    moving = step > 0
    off = _wrap(np.arctan2(d[:, 1], d[:, 0]) - sargolini.poses[1:, 2])
    assert np.max(np.abs(off[moving])) < 1e-9  # was a median of 13-16 degrees, 2 % beyond 90 degrees
    standing = ~moving
    assert standing.sum() > 100  # the rat rests: the case is exercised
    od = sargolini.odometry
    assert np.all(od["vrot"][1:][standing] == 0.0) and np.all(od["vtrans"][1:][standing] == 0.0)
    # dead band: the tour moves in steps of at least min_speed / fps = 2 mm, or not at all
    assert step[moving].min() >= 0.002 - 1e-12


def test_motion_headings_by_hand():
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
    np.testing.assert_allclose(
        motion_headings(xy), [np.pi / 4, np.pi / 4, np.pi / 4, np.pi / 4, np.pi, np.pi]
    )
    np.testing.assert_allclose(motion_headings(xy, initial=1.0)[:2], [1.0, 1.0])
    assert motion_headings(np.zeros((3, 2))).tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="xy"):
        motion_headings(np.zeros((3, 3)))


def test_a_pause_gives_zero_odometry():
    # walk 1 m along +y at 0.1 m/s, stand 2 s, walk back along -x
    t = np.arange(0.0, 22.0, 0.5)
    xy = np.where(t[:, None] <= 10, np.stack([0.5 + 0 * t, 0.2 + 0.08 * t], 1), 0)
    xy[(t > 10) & (t <= 12)] = [0.5, 1.0]
    back = t > 12
    xy[back] = np.stack([0.5 - 0.04 * (t[back] - 12), 1.0 + 0 * t[back]], 1)
    from torchrl_ratslam.envs.world import World

    poses = np.concatenate([xy, motion_headings(xy)[:, None]], axis=1)
    tour = Tour(World.rectangle_room(1.2, 1.2), t, poses, **SMALL)
    od = tour.odometry
    pause = (t > 10) & (t <= 12)
    assert np.all(od["vrot"][pause] == 0) and np.all(od["vtrans"][pause] == 0)
    turn = np.flatnonzero(od["vrot"] != 0)
    assert turn.tolist() == [int(np.flatnonzero(back)[0])]  # the one turn happens when it walks off
    assert od["vrot"][turn[0]] * 0.5 == pytest.approx(np.pi / 2)  # from +y to -x: a left quarter turn


# ------------------------------------------------------------------ noise
def test_noise_is_off_by_default_and_seeded():
    clean = Tour.rat("sargolini", duration=60.0, **SMALL)
    assert clean.odometry_noise is None
    for k in ("vtrans", "vrot", "dt"):
        assert np.array_equal(clean.odometry[k], clean.clean_odometry[k])
    n0 = OdometryNoise(trans_sd=0.1, rot_sd=0.02, seed=0)
    a = Tour.rat("sargolini", duration=60.0, odometry_noise=n0, **SMALL)
    b = Tour.rat("sargolini", duration=60.0, odometry_noise=OdometryNoise(trans_sd=0.1, rot_sd=0.02, seed=0))
    c = Tour.rat("sargolini", duration=60.0, odometry_noise=OdometryNoise(trans_sd=0.1, rot_sd=0.02, seed=1))
    assert np.array_equal(a.odometry["vrot"], b.odometry["vrot"]) and np.array_equal(a.poses, clean.poses)
    assert not np.array_equal(a.odometry["vrot"], c.odometry["vrot"])
    assert not np.array_equal(a.odometry["vtrans"], c.odometry["vtrans"])
    assert np.array_equal(a.odometry["dt"], clean.odometry["dt"])
    assert a.odometry["vtrans"][0] == 0 and a.odometry["vrot"][0] == 0
    # the cut of a noisy tour keeps its noise on the kept frames
    part = a.cut(10.0, 20.0)
    k = np.flatnonzero((a.times >= 10.0) & (a.times < 20.0))
    assert (
        np.array_equal(part.odometry["vrot"][1:], a.odometry["vrot"][k[1:]]) and part.odometry["vrot"][0] == 0
    )


def test_noise_statistics():
    """Per-frame heading noise rot_sd * sqrt(dt); speed noise relative; scale and bias constant."""
    tour = Tour.ellipse(laps=2.0, fps=10.0, **SMALL)  # 0.05 m per frame, ~ 500 frames
    clean = tour.clean_odometry
    noise = OdometryNoise(trans_sd=0.1, trans_scale=0.05, rot_sd=0.03, rot_bias=0.01, seed=7)
    od = noise.apply(clean)
    ratio = od["vtrans"][1:] / clean["vtrans"][1:]
    n = ratio.size
    assert ratio.mean() == pytest.approx(1.05, abs=4 * 0.105 / math.sqrt(n))
    assert ratio.std() == pytest.approx(0.105, rel=0.15)
    dth = (od["vrot"][1:] - clean["vrot"][1:]) * 0.1  # per-frame angle error
    assert dth.mean() == pytest.approx(0.001, abs=4 * 0.03 * math.sqrt(0.1) / math.sqrt(n))
    assert dth.std() == pytest.approx(0.03 * math.sqrt(0.1), rel=0.15)
    for bad in (dict(trans_sd=-0.1), dict(rot_sd=float("nan")), dict(seed=-1), dict(trans_scale=-1.0)):
        with pytest.raises(ValueError, match="OdometryNoise"):
            OdometryNoise(**bad)
    with pytest.raises(ValueError, match="odometry_noise"):
        Tour.ellipse(laps=0.1, odometry_noise=0.1, **SMALL)


# ------------------------------------------------------------------ metrics
def test_rigid_alignment_hand_worked():
    truth = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 3.0]])
    c, s = math.cos(2.5), math.sin(2.5)
    # rows times [[c, s], [-s, c]] = each point rotated by +2.5 rad; then moved
    est = (truth - [1.0, 1.0]) @ np.array([[c, s], [-s, c]]) + [5.0, -3.0]
    rot, t = rigid_align(est, truth)
    np.testing.assert_allclose(rot, [[c, s], [-s, c]], atol=1e-12)  # the alignment turns back by -2.5 rad
    np.testing.assert_allclose(est @ rot.T + t, truth, atol=1e-12)
    assert absolute_trajectory_error(est, truth) == pytest.approx(0.0, abs=1e-12)
    # no scale: a copy twice as large, centred on the truth's centroid, is off by |p - centroid| per point
    two = np.array([[-1.0, 0.0], [1.0, 0.0]])
    assert absolute_trajectory_error(2 * two @ np.array([[c, s], [-s, c]]) + 7.0, two) == pytest.approx(1.0)
    # without alignment: a constant (3, 4) offset is 5 m
    assert absolute_trajectory_error(truth + [3.0, 4.0], truth, align=False) == pytest.approx(5.0)
    # headings in a third column are ignored
    assert absolute_trajectory_error(np.c_[est, np.ones(4)], np.c_[truth, np.zeros(4)]) < 1e-12
    with pytest.raises(ValueError, match="same number"):
        rigid_align(truth, truth[:3])
    with pytest.raises(ValueError, match="estimate"):
        absolute_trajectory_error(np.zeros(4), truth)


def test_rigid_alignment_is_the_best_rotation():
    """Against a brute-force search over rotations (the best translation for a rotation maps centroids)."""
    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 1, (30, 2))
    est = np.fliplr(truth) + rng.normal(0, 0.05, (30, 2))  # a mirror image: no rotation fits it exactly
    best = np.inf
    for a in np.linspace(-np.pi, np.pi, 20001):
        r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        p = (est - est.mean(0)) @ r.T + truth.mean(0)
        best = min(best, float(np.sqrt(np.mean(np.sum((p - truth) ** 2, 1)))))
    got = absolute_trajectory_error(est, truth)
    assert got == pytest.approx(best, abs=1e-6) and got > 0.1
    assert np.linalg.det(rigid_align(est, truth)[0]) == pytest.approx(1.0)


def test_path_extent_of_a_square_and_a_point():
    g = np.stack(np.meshgrid(np.linspace(0, 2, 401), np.linspace(0, 2, 401)), -1).reshape(-1, 2)
    assert path_extent(g) == pytest.approx(2.0, rel=0.01)  # sqrt(6) r_g of a filled square = its side
    assert path_extent([[0.3, 0.4]]) == 0.0


# ------------------------------------------------------------------ rat_room preset
def test_rat_room_preset_loads_validates_and_matches_its_yaml():
    import yaml

    import torchrl_ratslam

    cfg = RatSLAMConfig.from_preset("rat_room")
    assert "rat_room" in PRESETS
    path = Path(torchrl_ratslam.__file__).parent / "conf" / "ratslam" / "rat_room.yaml"
    values = yaml.safe_load(path.read_text())
    assert set(values) == set(RatSLAMConfig().to_dict())
    assert RatSLAMConfig.from_dict(values) == cfg
    # the room (1 m) fits on the pose-cell torus; a new experience every 4 cm
    assert cfg.pc_dim_xy * cfg.pc_cell_x_size > 1.0
    assert cfg.exp_delta_pc_threshold * cfg.pc_cell_x_size == pytest.approx(0.04)
    assert cfg.vt_panoramic and cfg.vt_panoramic_column_order == "cw"


def _map_of(cfg: RatSLAMConfig, tour: Tour) -> tuple[np.ndarray, np.ndarray]:
    slam = RatSLAM(cfg, batch_size=(1,))
    arr = tour.arrays()
    ids = np.empty(len(tour), dtype=np.int64)
    for k in range(len(tour)):
        out = slam.step_flat(arr["image"][k][None], arr["vtrans"][k], arr["vrot"][k], arr["dt"][k])
        ids[k] = int(out["exp_id"][0])
    em = slam.experience_map
    return em.exp_pose[0, : int(em.num_exps[0])].double().numpy(), ids


def test_rat_room_map_is_not_a_blob():
    """30 s of the Sargolini box (64x256 panoramas, clean odometry): the rat crosses the box, and the map
    spans its path within 15 % (the thesis's ``virtual_tour`` preset shrinks it to ~0.2 of it: the study),
    with a per-frame ATE of a few cm and about one experience per 4 cm of path."""
    tour = Tour.rat("sargolini", duration=30.0)
    truth = path_extent(tour.poses)
    assert truth > 0.9
    length = float(np.sum(np.hypot(*np.diff(tour.poses[:, :2], axis=0).T)))
    poses, ids = _map_of(RatSLAMConfig.from_preset("rat_room"), tour)
    assert 0.85 < path_extent(poses) / truth < 1.15
    assert absolute_trajectory_error(poses[ids], tour.poses) < 0.04
    assert 0.5 * length / 0.04 < poses.shape[0] < 2.0 * length / 0.04  # not one per frame (300)


# ------------------------------------------------------------------ the study (slow)
@pytest.mark.slow
def test_study_ratslam_beats_dead_reckoning_with_noise():
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "study_rat_trajectories.py"
    spec = importlib.util.spec_from_file_location("study_rat_trajectories", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    rows, _ = study.run_study({"sargolini": None}, presets=("rat_room",), progress=False)
    by_case = {r["case"]: r for r in rows}
    noisy, clean = by_case["noisy"], by_case["clean"]
    assert noisy["rat_room"]["ate_frames"] < noisy["ate_dead_reckoning"]
    assert noisy["rat_room"]["ate_nodes"] < noisy["ate_dead_reckoning"]
    assert clean["ate_dead_reckoning"] < 1e-9
    assert clean["rat_room"]["extent"] > 0.8 * clean["extent_truth"]
