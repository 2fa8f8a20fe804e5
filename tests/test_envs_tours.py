"""Tours: geometry of the paths, odometry derived from poses, sessions, rat trajectories."""

import math

import numpy as np
import pytest

from torchrl_ratslam.envs import Tour, rat_data_path

SMALL = dict(height=16, width=64)


def test_figure_eight_turns_each_loop_its_own_way():
    t = Tour.figure_eight(laps=1.0, fps=4.0, height=8, width=32)
    th = np.unwrap(t.poses[:, 2])
    # one loop counter-clockwise, the other clockwise: no net turn over a lap, a full turn each way
    assert abs(th[-1] - th[0]) < 0.05
    assert th.max() - th.min() == pytest.approx(2 * math.pi, abs=0.15)
    assert t.poses[0, :2].tolist() == [3.5, 3.0] and t.poses[0, 2] == pytest.approx(math.pi / 2)
    assert t.poses[:, 0].min() < 1.2 and t.poses[:, 0].max() > 7.3  # both rectangles are driven
    length = np.hypot(*np.diff(t.poses[:, :2], axis=0).T).sum()
    assert 24.0 < length < 28.0  # 11 m + 17 m of rectangle sides, less the rounded corners
    assert np.allclose(t.dead_reckoning()[:, :2], t.poses[:, :2], atol=1e-6)  # exact odometry


def test_ellipse_geometry_speed_and_turning():
    a, b, speed, fps = 3.0, 2.0, 0.5, 5.0
    tour = Tour.ellipse(a=a, b=b, laps=1.0, speed=speed, fps=fps, **SMALL)
    cx, cy = a + 1.5, b + 1.5
    x, y = tour.poses[:, 0] - cx, tour.poses[:, 1] - cy
    np.testing.assert_allclose((x / a) ** 2 + (y / b) ** 2, 1.0, atol=1e-3)
    # Ramanujan's perimeter approximation
    h = ((a - b) / (a + b)) ** 2
    perim = np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
    assert len(tour) == pytest.approx(perim / speed * fps, abs=2)
    od = tour.odometry
    assert od["dt"][0] == 0 and od["vtrans"][0] == 0
    np.testing.assert_allclose(od["vtrans"][1:], speed, rtol=2e-3)
    # frame 0 faces the tangent, the last frame its arriving chord and it falls up to one step short of the
    # lap: one lap minus between 0.5 and 1.5 steps' turn (curvature at (a, 0) is a / b^2, a step speed / fps)
    step_turn = (a / b**2) * speed / fps
    deficit = 2 * np.pi - np.sum(od["vrot"] * od["dt"])
    assert 0.5 * step_turn - 1e-3 <= deficit <= 1.5 * step_turn
    cw = Tour.ellipse(a=a, b=b, laps=1.0, speed=speed, fps=fps, clockwise=True, start_angle=1.0, **SMALL)
    assert np.sum(cw.odometry["vrot"] * cw.odometry["dt"]) == pytest.approx(-2 * np.pi, abs=0.05)
    np.testing.assert_allclose(cw.poses[0, :2], [cx + a * np.cos(1.0), cy + b * np.sin(1.0)], atol=1e-6)


@pytest.mark.parametrize("loop, direction, sign", [("small", "ccw", 1), ("large", "cw", -1)])
def test_lab_loops_turn_two_full_circles(loop, direction, sign):
    tour = Tour.rectangle_loop(loop, direction, laps=2.0, fps=4.0, **SMALL)
    total = np.sum(tour.odometry["vrot"] * tour.odometry["dt"])
    # frame 0 faces the tangent in the rounded start corner, the last frame its arriving chord (lags by
    # about half a step's turn in the corner: 0.075 m steps on a ~0.3 m radius)
    assert total == pytest.approx(sign * 4 * np.pi, abs=0.2)
    assert total == pytest.approx(np.unwrap(tour.poses[:, 2])[-1] - tour.poses[0, 2], abs=1e-9)
    np.testing.assert_allclose(tour.odometry["vtrans"][1:], 0.3, rtol=0.02)


def test_heading_follows_motion_and_sessions():
    tour = Tour.ellipse(laps=0.5, fps=5.0, **SMALL)
    step = np.diff(tour.poses[:, :2], axis=0)
    ang = np.arctan2(step[:, 1], step[:, 0])
    # each frame faces the displacement that brought it there (exact odometry), frame 0 the tangent
    assert np.max(np.abs(np.angle(np.exp(1j * (ang - tour.poses[1:, 2]))))) < 1e-12
    assert tour.poses[0, 2] == pytest.approx(np.pi / 2)  # start (a, 0) counter-clockwise: facing +y
    parts = tour.sessions([5.0, 10.0])
    assert [len(p) for p in parts] == [25, 25, len(tour) - 50]
    assert all(p.odometry["dt"][0] == 0 for p in parts)
    assert parts[1].times[0] == pytest.approx(5.0)
    arr = parts[2].arrays(0, 3)
    items = [it for _, it in zip(range(3), parts[2])]
    assert all(np.array_equal(arr["image"][i], items[i].image) for i in range(3))
    assert items[1].vtrans == pytest.approx(arr["vtrans"][1]) and items[0].pose == tuple(arr["pose"][0])
    slow = tour.resample(1.0)
    assert len(slow) == int(tour.times[-1]) + 1
    with pytest.raises(ValueError, match="boundaries"):
        tour.sessions([5.0, 2.0])


@pytest.mark.parametrize(
    "name, room, duration", [("sargolini", (1.0, 1.0), 600.0), ("tanni", (3.5, 2.5), 7323.0)]
)
def test_rat_trajectories(name, room, duration):
    raw = np.load(rat_data_path(name))
    assert raw["t"][-1] - raw["t"][0] == pytest.approx(duration, rel=0.01)
    tour = Tour.rat(name, fps=10.0, duration=60.0, **SMALL)
    assert len(tour) == pytest.approx(600, abs=2)
    assert np.all(tour.poses[:, 0] > 0) and np.all(tour.poses[:, 0] < room[0])
    assert np.all(tour.poses[:, 1] > 0) and np.all(tour.poses[:, 1] < room[1])
    # vtrans integrates to the path length of the resampled positions
    path = np.sum(np.hypot(*np.diff(tour.poses[:, :2], axis=0).T))
    assert np.sum(tour.odometry["vtrans"] * tour.odometry["dt"]) == pytest.approx(path, rel=1e-9)
    assert tour.arrays(0, 2)["image"].shape == (2, 16, 64)
    with pytest.raises(ValueError, match="dataset"):
        Tour.rat("nonexistent")
