"""2-D wall geometry with textures: grid mazes and free-form polygon rooms.

A world has up to two layers:

* a **grid layer** (mazes): wall cells of a :class:`GridLayout`, ``grid_height`` tall (low walls), each
  exposed wall face textured with its own seeded pattern;
* a **segment layer** (rooms): tall textured wall segments (a room polygon plus optional obstacle
  polygons). Around a grid maze a rectangular room is added so distant landmark posters are visible
  above the maze walls.

World frame: x right, y up, metres. Cell (row, col) centre = ((col + .5) * cs, (n_rows - 1 - row + .5) * cs).

Example::

    >>> from torchrl_ratslam.envs.layouts import GridLayout, TOLMAN_LAYOUT
    >>> w = World.from_layout(GridLayout.parse(TOLMAN_LAYOUT), seed=0)
    >>> w.cell_center(15, 1).tolist()
    [1.5, 2.5]
    >>> room = World.rectangle_room(1.0, 1.0, seed=0)
    >>> room.segments.shape
    (4, 4)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .layouts import GridLayout
from .textures import face_textures, strip_texture

__all__ = ["World", "PoseError"]


class PoseError(ValueError):
    """A pose lies inside a wall or outside the world."""


@dataclass
class World:
    """Wall geometry, textures and camera geometry (see module docstring).

    Attributes:
        camera_height: camera height above the floor (m).
        grid_wall: (R, C) bool or None; grid_height (m); cell_size (m).
        face_tex: (n_tex, TU, TV) uint8 face textures; face_lookup: ((R+2)*(C+2)*4,) int64 face -> texture.
        segments: (S, 4) float64 rows (x0, y0, x1, y1) of tall walls; segment_height (m).
        seg_tex: (n_cols, TV2) uint8 texture columns of all segments; seg_offset: (S,) first column;
            seg_ncols: (S,) number of columns; seg_cols_per_m: columns per metre.
        layout: the GridLayout for grid worlds (None for rooms).
        derived: lookup tables derived from the geometry, built on first use by the module that needs them
            and kept with the world (``raycast.cast_grid``: ``"cast_grid"``, the padded wall grid).
    """

    camera_height: float
    segments: np.ndarray
    segment_height: float
    seg_tex: np.ndarray
    seg_offset: np.ndarray
    seg_ncols: np.ndarray
    seg_cols_per_m: float
    grid_wall: np.ndarray | None = None
    grid_height: float = 0.5
    cell_size: float = 1.0
    face_tex: np.ndarray | None = None
    face_lookup: np.ndarray | None = None
    layout: GridLayout | None = None
    polygons: list[np.ndarray] = field(default_factory=list)
    derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    # ------------------------------------------------------------------ constructors
    @staticmethod
    def from_layout(
        layout: GridLayout,
        cell_size: float = 1.0,
        wall_height: float = 0.5,
        camera_height: float = 0.25,
        room_margin: float = 2.0,
        room_height: float = 12.0,
        seed: int = 0,
    ) -> World:
        """Grid maze world: low textured maze walls inside a tall textured room (distal cues)."""
        _check_pos("cell_size", cell_size)
        _check_pos("wall_height", wall_height)
        _check_pos("room_height", room_height)
        if not 0 < camera_height < min(wall_height, room_height):
            raise ValueError(f"camera_height must lie in (0, wall_height={wall_height}), got {camera_height}")
        if room_margin < 0:
            raise ValueError(f"room_margin must be >= 0, got {room_margin}")
        rng = np.random.default_rng(seed)
        r, c = layout.wall.shape
        pad = np.ones((r + 2, c + 2), dtype=bool)
        pad[1:-1, 1:-1] = layout.wall
        # exposed faces: face k of wall cell (i, j) is exposed when the neighbour on that side is free
        exposed = np.zeros((r + 2, c + 2, 4), dtype=bool)
        free = ~pad
        # face order: 0 east (+x), 1 north (+y), 2 west (-x), 3 south (-y)
        exposed[:, :-1, 0] = pad[:, :-1] & free[:, 1:]
        exposed[1:, :, 1] = pad[1:, :] & free[:-1, :]
        exposed[:, 1:, 2] = pad[:, 1:] & free[:, :-1]
        exposed[:-1, :, 3] = pad[:-1, :] & free[1:, :]
        flat = exposed.reshape(-1)
        lookup = np.zeros(flat.shape[0], dtype=np.int64)
        n_exp = int(flat.sum())
        lookup[flat] = np.arange(1, n_exp + 1)
        tex = face_textures(n_exp + 1, rng)
        w, h = c * cell_size, r * cell_size
        m = room_margin
        room = np.array([[-m, -m], [w + m, -m], [w + m, h + m], [-m, h + m]], dtype=np.float64)
        world = World._segment_world(
            [room], room_height, camera_height, rng, cols_per_m=2, n_posters=2, closed_room=True
        )
        world.grid_wall = layout.wall.copy()
        world.grid_height = float(wall_height)
        world.cell_size = float(cell_size)
        world.face_tex = tex
        world.face_lookup = lookup
        world.layout = layout
        return world

    @staticmethod
    def room(
        polygon: Sequence[Sequence[float]] | np.ndarray,
        obstacles: Sequence[Sequence[Sequence[float]]] = (),
        height: float = 2.5,
        camera_height: float = 0.25,
        cols_per_m: int = 4,
        seed: int = 0,
    ) -> World:
        """Free-form room: a closed polygon (V, 2) of tall textured walls plus optional obstacle polygons."""
        _check_pos("height", height)
        if not 0 < camera_height < height:
            raise ValueError(f"camera_height must lie in (0, height={height}), got {camera_height}")
        polys = [np.asarray(polygon, dtype=np.float64)] + [np.asarray(o, dtype=np.float64) for o in obstacles]
        for i, p in enumerate(polys):
            if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
                raise ValueError(f"polygon {i} must have shape (V >= 3, 2), got {p.shape}")
        rng = np.random.default_rng(seed)
        return World._segment_world(polys, height, camera_height, rng, cols_per_m=cols_per_m, n_posters=1)

    @staticmethod
    def rectangle_room(width: float, depth: float, **kwargs) -> World:
        """Rectangular room [0, width] x [0, depth] (see :meth:`room` for kwargs)."""
        _check_pos("width", width)
        _check_pos("depth", depth)
        return World.room([[0, 0], [width, 0], [width, depth], [0, depth]], **kwargs)

    @staticmethod
    def _segment_world(polys, height, camera_height, rng, cols_per_m, n_posters, closed_room=False) -> World:
        segs = np.concatenate([np.concatenate([p, np.roll(p, -1, axis=0)], axis=1) for p in polys], axis=0)
        lengths = np.hypot(segs[:, 2] - segs[:, 0], segs[:, 3] - segs[:, 1])
        if np.any(lengths <= 0):
            raise ValueError("polygons contain zero-length edges (repeated vertices)")
        strips = [strip_texture(float(L), rng, cols_per_m=cols_per_m, n_posters=n_posters) for L in lengths]
        ncols = np.array([s.shape[0] for s in strips], dtype=np.int64)
        offset = np.concatenate([[0], np.cumsum(ncols)[:-1]]).astype(np.int64)
        return World(
            camera_height=float(camera_height),
            segments=segs,
            segment_height=float(height),
            seg_tex=np.concatenate(strips, axis=0),
            seg_offset=offset,
            seg_ncols=ncols,
            seg_cols_per_m=float(cols_per_m),
            polygons=[p.copy() for p in polys],
        )

    # ------------------------------------------------------------------ geometry helpers
    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of all geometry."""
        xs = np.concatenate([self.segments[:, 0], self.segments[:, 2]])
        ys = np.concatenate([self.segments[:, 1], self.segments[:, 3]])
        return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())

    def cell_center(self, row, col) -> np.ndarray:
        """(..., 2) world coordinates of cell centres for integer arrays ``row``, ``col``."""
        if self.grid_wall is None:
            raise ValueError("cell_center needs a grid world (World.from_layout)")
        n_rows = self.grid_wall.shape[0]
        row, col = np.asarray(row), np.asarray(col)
        return np.stack([(col + 0.5) * self.cell_size, (n_rows - 1 - row + 0.5) * self.cell_size], axis=-1)

    def check_poses(self, poses: np.ndarray) -> None:
        """Raise :class:`PoseError` if a pose (B, 3) is non-finite, inside a grid wall or outside the room."""
        poses = np.asarray(poses)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise PoseError(f"poses must have shape (B, 3) (x, y, th), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise PoseError("poses contain non-finite values")
        if self.grid_wall is not None:
            r, c = self.grid_wall.shape
            col = np.floor(poses[:, 0] / self.cell_size).astype(np.int64)
            row = r - 1 - np.floor(poses[:, 1] / self.cell_size).astype(np.int64)
            inside = (row >= 0) & (row < r) & (col >= 0) & (col < c)
            bad = ~inside | self.grid_wall[np.clip(row, 0, r - 1), np.clip(col, 0, c - 1)]
            if np.any(bad):
                i = int(np.flatnonzero(bad)[0])
                raise PoseError(
                    f"pose {i} {poses[i].tolist()} lies inside a wall cell or outside the maze grid"
                )
        if self.polygons:
            inside = _point_in_polygon(poses[:, :2], self.polygons[0])
            for obs in self.polygons[1:]:
                inside &= ~_point_in_polygon(poses[:, :2], obs)
            if not np.all(inside):
                i = int(np.flatnonzero(~inside)[0])
                raise PoseError(f"pose {i} {poses[i].tolist()} lies outside the room or inside an obstacle")


def _check_pos(name: str, value: float) -> None:
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not (number and np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _point_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) bool even-odd rule test of points (N, 2) in polygon (V, 2)."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[None, :, 0], poly[None, :, 1]
    x1, y1 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (np.sum(cond & (x < xc), axis=1) % 2) == 1
