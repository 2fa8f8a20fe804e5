"""Renderer and ray casting: conventions, exact rotation equivariance, geometry against closed forms; the
sign of the panoramic view-template angle on rendered panoramas."""

import math

import numpy as np
import pytest
import torch

from torchrl_ratslam.envs import (
    TOLMAN_LAYOUT,
    GridLayout,
    PanoramaRenderer,
    PoseError,
    SensorNoise,
    World,
    cast_grid,
    cast_segments,
)
from torchrl_ratslam.ratslam import LocalViewCells, RatSLAMConfig


@pytest.fixture(scope="module")
def tolman():
    lay = GridLayout.parse(TOLMAN_LAYOUT)
    world = World.from_layout(lay, seed=0)
    return lay, world, PanoramaRenderer(world)


def _cell_poses(lay, world, th=0.0):
    c = world.cell_center(lay.free_cells[:, 0], lay.free_cells[:, 1])
    return np.concatenate([c, np.full((len(c), 1), th)], axis=1)


def test_cell_centre_convention(tolman):
    lay, world, _ = tolman
    # row 0 is the top: cell (row, col) centre = ((col + .5), (n_rows - 1 - row + .5)) for cell_size 1
    assert world.cell_center(15, 1).tolist() == [1.5, 2.5]
    assert world.cell_center(0, 0).tolist() == [0.5, 17.5]


@pytest.mark.parametrize("quarter, shift", [(1, 64), (2, 128), (-1, -64), (3, 192)])
def test_turn_is_exact_circular_shift(tolman, quarter, shift):
    lay, world, r = tolman
    poses = _cell_poses(lay, world)[[0, 7, 20, 42]]
    base = r.render(poses)
    turned = poses.copy()
    turned[:, 2] = quarter * np.pi / 2
    assert np.array_equal(r.render(turned), np.roll(base, shift, axis=2))


def test_rendering_is_a_pure_function_of_pose(tolman):
    lay, world, r = tolman
    p = np.array([[1.5, 2.5, 0.3], [2.1, 2.5, 1.0]])
    again = PanoramaRenderer(World.from_layout(lay, seed=0))
    assert np.array_equal(r.render(p), again.render(p))
    assert np.array_equal(r.render(p[1:]), r.render(p)[1:])  # independent of the batch
    assert not np.array_equal(r.render(p), PanoramaRenderer(World.from_layout(lay, seed=1)).render(p))


def test_place_distinctiveness_tolman(tolman):
    lay, world, r = tolman
    imgs = r.render(_cell_poses(lay, world)).astype(np.float64) / 255.0
    small = imgs.reshape(len(imgs), 16, 4, 64, 4).mean(axis=(2, 4))
    best = np.full((len(small), len(small)), np.inf)
    for s in range(64):
        d = np.abs(small[:, None] - np.roll(small, s, axis=2)[None]).mean(axis=(2, 3))
        best = np.minimum(best, d)
    off = best[~np.eye(len(small), dtype=bool)]
    assert off.min() >= 0.04
    # same cell, another heading: distance 0 at the right shift (a quarter turn = 16 columns of 64)
    turned = r.render(_cell_poses(lay, world, th=np.pi / 2)).astype(np.float64) / 255.0
    ts = turned.reshape(len(turned), 16, 4, 64, 4).mean(axis=(2, 4))
    assert np.abs(ts - np.roll(small, 16, axis=2)).max() == 0.0


def _march(wall, cs, o, d, step=2e-4, tmax=40.0):
    """Independent reference: march along the ray until a wall cell is entered."""
    r, c = wall.shape
    t = np.arange(0, tmax, step)
    x, y = o[0] + t * d[0], o[1] + t * d[1]
    col, row = np.floor(x / cs).astype(int), r - 1 - np.floor(y / cs).astype(int)
    out = (row < 0) | (row >= r) | (col < 0) | (col >= c)
    hit = out | wall[np.clip(row, 0, r - 1), np.clip(col, 0, c - 1)]
    return t[np.argmax(hit)]


def test_grid_cast_matches_ray_marching(tolman):
    lay, world, _ = tolman
    rng = np.random.default_rng(3)
    poses = _cell_poses(lay, world)[rng.choice(43, 6, replace=False)]
    poses[:, :2] += rng.uniform(-0.3, 0.3, size=(6, 2))
    ang = rng.uniform(0, 2 * np.pi, size=(6, 5))
    dirs = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    t, _ = cast_grid(world, poses[:, :2], dirs)
    ref = np.array([[_march(lay.wall, 1.0, poses[i, :2], dirs[i, k]) for k in range(5)] for i in range(6)])
    np.testing.assert_allclose(t, ref, atol=5e-4)
    # axis-aligned rays from the start cell (1.5, 2.5): right 1.5 (one free cell), up / left / down 0.5
    axis = np.array([[[1, 0], [0, 1], [-1, 0], [0, -1]]], dtype=float)
    np.testing.assert_allclose(cast_grid(world, np.array([[1.5, 2.5]]), axis)[0], [[1.5, 0.5, 0.5, 0.5]])


def test_column_convention_and_segments_closed_form():
    world = World.rectangle_room(4.0, 2.0, seed=0)
    for fov in (360.0, 120.0):
        r = PanoramaRenderer(world, height=16, width=64, fov_deg=fov)
        x, y, th = 1.0, 0.5, 0.4
        depth = r.depth(np.array([[x, y, th]]))["room"][0]
        f = np.deg2rad(fov)
        ang = th + f / 2 - (np.arange(64) + 0.5) * f / 64
        dx, dy = np.cos(ang), np.sin(ang)
        with np.errstate(divide="ignore"):
            tx = np.where(dx > 0, (4.0 - x) / dx, np.where(dx < 0, -x / dx, np.inf))
            ty = np.where(dy > 0, (2.0 - y) / dy, np.where(dy < 0, -y / dy, np.inf))
        np.testing.assert_allclose(depth, np.minimum(tx, ty), rtol=1e-9)
    t, col = cast_segments(world, np.array([[2.0, 1.0]]), np.array([[[1.0, 0.0]]]))
    assert t[0, 0] == pytest.approx(2.0) and 0 <= col[0, 0] < world.seg_tex.shape[0]


def test_image_geometry_floor_below_ceiling_above():
    world = World.rectangle_room(2.0, 2.0, seed=0)
    r = PanoramaRenderer(world, height=32, width=64)
    img = r.render(np.array([[1.0, 1.0, 0.0]]))
    assert img.shape == (1, 32, 64) and img.dtype == np.uint8
    # walls 1 m away, 2.5 m tall, camera 0.25 m: bottom rows (tan < -0.25) see the floor shade
    floor_rows = r.row_tan < -0.25 / 0.99
    assert np.all(img[0, floor_rows] < 80)


def test_poses_inside_walls_raise(tolman):
    _, _, r = tolman
    with pytest.raises(PoseError, match="inside a wall"):
        r.render(np.array([[0.5, 0.5, 0.0]]))
    with pytest.raises(ValueError, match="outside the room"):
        PanoramaRenderer(World.rectangle_room(1.0, 1.0)).render(np.array([[2.0, 0.5, 0.0]]))


def test_image_noise_is_seeded():
    n = SensorNoise(image_std=8.0)
    img = np.full((2, 8, 8), 128, np.uint8)
    a = n.image(img, np.random.default_rng(0))
    b = n.image(img, np.random.default_rng(0))
    assert np.array_equal(a, b) and not np.array_equal(a, img)
    assert abs(a.astype(float).std() - 8.0) < 2.0
    assert SensorNoise().image(img, np.random.default_rng(0)) is img
    with pytest.raises(ValueError, match="image_std"):
        SensorNoise(image_std=-1.0)


@pytest.mark.parametrize("k", [1, 5, 16, -7, 32])
def test_turn_gives_vt_rad_plus_delta_under_the_maze_preset(tolman, k):
    """The renderer's columns run clockwise (``th + fov/2 - (c + 0.5) pitch``), so a turn by +delta
    (counter-clockwise) moves the panorama to higher columns. The maze preset reads panoramas in that
    order (``vt_panoramic_column_order="cw"``) and reports vt_rad = +delta, the heading change the pose
    cells add to the template's stored heading; OpenRatSLAM's comparison ("ccw") gives -delta on them."""
    lay, world, r = tolman
    cfg = RatSLAMConfig.from_preset("maze")
    assert cfg.vt_panoramic_column_order == "cw" and cfg.template_x_size == r.width // 4
    delta = k * 4 * r.col_pitch  # k template columns of 4 image columns
    poses = _cell_poses(lay, world, th=0.7)[[0, 11, 30]]
    turned = poses.copy()
    turned[:, 2] += delta
    before, after = torch.from_numpy(r.render(poses)), torch.from_numpy(r.render(turned))

    def wrap(a):  # to (-pi, pi]
        a = math.remainder(a, 2 * math.pi)
        return a + 2 * math.pi if a <= -math.pi else a

    for order, want in (("cw", wrap(delta)), ("ccw", wrap(-delta))):
        lv = LocalViewCells(cfg.replace(vt_panoramic_column_order=order), 3, dtype=torch.float64)
        lv.step(before)
        out = lv.step(after)
        assert out["template_id"].tolist() == [0, 0, 0] and not out["new_template"].any()
        assert float(out["vt_error"].max()) < 1e-12  # whole column pitches: the same rays, rolled
        assert out["vt_rad"].tolist() == pytest.approx([want] * 3, abs=1e-12), order
    assert wrap(delta) == pytest.approx(k / 64 * 2 * math.pi if k != 32 else math.pi)


def test_plot_world_returns_fig_and_ax_with_every_layer(tolman):
    """plot_world(..., ax=None) -> (fig, ax): walls image, experience nodes and links (one segment per
    link), a trajectory line and the pose; with ax given it draws into that axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PathCollection

    from torchrl_ratslam.envs import plot_world

    lay, world, _ = tolman
    nodes = world.cell_center(lay.free_cells[:5, 0], lay.free_cells[:5, 1])
    edges = np.array([[0, 1], [1, 2], [3, 4]])
    traj = np.stack([nodes[:, 0], nodes[:, 1]], axis=1)
    fig, ax = plot_world(world, pose=(*nodes[0], 0.0), trajectory=traj, exp_nodes=nodes, exp_edges=edges)
    assert fig is ax.figure and len(ax.images) == 1
    (links,) = [c for c in ax.collections if type(c) is LineCollection]
    assert len(links.get_segments()) == len(edges)
    scatters = [c for c in ax.collections if type(c) is PathCollection]
    assert [len(c.get_offsets()) for c in scatters] == [len(nodes)]
    assert any(line.get_label() == "trajectory" for line in ax.lines)
    plt.close(fig)
    fig2, ax2 = plt.subplots()
    assert plot_world(World.rectangle_room(2.0, 1.0, seed=0), ax=ax2) == (fig2, ax2)
    assert len(ax2.lines) == 1  # the room polygon
    plt.close(fig2)
