"""Top-down picture of a world with the agent, its trajectory and an optional experience-map overlay.

Example::

    >>> import matplotlib
    >>> matplotlib.use("Agg")
    >>> from torchrl_ratslam.envs.layouts import GridLayout, BLODGETT_LAYOUT
    >>> from torchrl_ratslam.envs.world import World
    >>> w = World.from_layout(GridLayout.parse(BLODGETT_LAYOUT))
    >>> fig, ax = plot_world(w, pose=(1.5, 2.5, 0.0), exp_nodes=np.array([[1.5, 2.5], [2.5, 2.5]]),
    ...                      exp_edges=np.array([[0, 1]]))
    >>> fig is ax.figure, ax.get_xlabel()
    (True, 'x (m)')
"""

from __future__ import annotations

import numpy as np

from ..plotting import FigAx, draw_experience_map, figure_and_axes
from .world import World

__all__ = ["plot_world"]


def plot_world(
    world: World,
    pose=None,
    trajectory: np.ndarray | None = None,
    exp_nodes: np.ndarray | None = None,
    exp_edges: np.ndarray | None = None,
    ax=None,
    show_room: bool = False,
    doors: bool = True,
) -> FigAx:
    """Draw walls (grid cells / polygons), one-way doors, the agent pose (x, y, th), a trajectory (T, 2+),
    and experience-map nodes (N, 2) with edges (E, 2) (index pairs; drawn by
    :func:`~torchrl_ratslam.plotting.draw_experience_map`). ``doors=False``: the layout's one-way doors are
    not in force (``MazeConfig.doors``), so they are not drawn. Returns ``(fig, ax)``."""
    fig, ax = figure_and_axes(ax, figsize=(5, 5))
    if world.grid_wall is not None:
        _draw_grid(ax, world, doors)
    if world.grid_wall is None or show_room:
        for p in world.polygons:
            closed = np.concatenate([p, p[:1]], axis=0)
            ax.plot(closed[:, 0], closed[:, 1], color="k", lw=1.5)
    if trajectory is not None:
        tr = np.asarray(trajectory)
        ax.plot(tr[:, 0], tr[:, 1], color="tab:blue", lw=1.0, alpha=0.8, label="trajectory")
    if exp_nodes is not None:
        draw_experience_map(
            ax,
            exp_nodes,
            exp_edges,
            node_kw={"s": 12, "c": "tab:red", "zorder": 3},
            link_kw={"colors": "tab:orange"},
        )
    if pose is not None:
        x, y, th = (float(v) for v in pose)
        ax.quiver([x], [y], [np.cos(th)], [np.sin(th)], color="tab:purple", zorder=4, scale=15)
        ax.plot([x], [y], "o", color="tab:purple", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return FigAx(fig, ax)


def _draw_grid(ax, world: World, doors: bool = True) -> None:
    """Grid walls as an image, one-way doors as green arrows (``door_dir``)."""
    r, c = world.grid_wall.shape
    cs = world.cell_size
    ax.imshow(world.grid_wall, cmap="Greys", extent=(0, c * cs, 0, r * cs), origin="upper", vmin=0, vmax=1.3)
    lay = world.layout
    if doors and lay is not None and np.any(lay.door_dir >= 0):
        dd = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=float)
        idx = np.flatnonzero(lay.door_dir >= 0)
        ctr = world.cell_center(lay.free_cells[idx, 0], lay.free_cells[idx, 1])
        vec = dd[lay.door_dir[idx]] * 0.3 * cs
        ax.quiver(
            ctr[:, 0] - vec[:, 0],
            ctr[:, 1] - vec[:, 1],
            vec[:, 0],
            vec[:, 1],
            color="tab:green",
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.006,
        )
