"""Panoramic grey-image renderer: batches of poses -> (B, H, W) uint8 images by ray casting.

Projection: a cylindrical camera at ``world.camera_height``. Column c looks along world angle
``th + fov/2 - (c + 0.5) * fov / W``; rows are uniform in tan(elevation) over ``[-tan_max, tan_max]``
(square pixels by default). Per column the renderer finds the nearest low grid wall and the nearest tall
room wall; the column picture for a (texture column, quantised inverse distance) pair comes from a
precomputed look-up table, so per-pixel work is two row gathers and one select.

With ``fov = 360`` and W divisible by 4 a turn by +90 degrees circularly shifts the image by exactly W/4
columns (headings that are multiples of the column pitch reuse identical ray directions).

Example::

    >>> from torchrl_ratslam.envs.layouts import GridLayout, TOLMAN_LAYOUT
    >>> from torchrl_ratslam.envs.world import World
    >>> r = PanoramaRenderer(World.from_layout(GridLayout.parse(TOLMAN_LAYOUT)))
    >>> img = r.render(np.array([[1.5, 2.5, 0.0]]))
    >>> img.shape, img.dtype
    ((1, 64, 256), dtype('uint8'))
"""

from __future__ import annotations

import numpy as np

from .raycast import cast_grid, cast_segments
from .world import World

__all__ = ["PanoramaRenderer"]


class PanoramaRenderer:
    """Vectorised panoramic renderer for a :class:`World`.

    Args:
        world: geometry and textures.
        height, width: image size H x W (default 64 x 256, as the thesis's virtual robot).
        fov_deg: horizontal field of view in (0, 360].
        vfov_deg: vertical field of view; default keeps square pixels.
        n_bins: inverse-distance quantisation bins of the look-up tables (grid layer, room layer).
        check_poses: validate that poses are in free space (raise ``PoseError``).

    Example::

        >>> from torchrl_ratslam.envs.world import World
        >>> r = PanoramaRenderer(World.rectangle_room(2.0, 2.0), height=32, width=128)
        >>> r.render(np.array([[1.0, 1.0, 0.0], [0.5, 0.5, 1.0]])).shape
        (2, 32, 128)
    """

    def __init__(
        self,
        world: World,
        height: int = 64,
        width: int = 256,
        fov_deg: float = 360.0,
        vfov_deg: float | None = None,
        n_bins: tuple[int, int] = (160, 512),
        check_poses: bool = True,
    ) -> None:
        if not (isinstance(height, int) and height >= 2):
            raise ValueError(f"height must be an int >= 2, got {height!r}")
        if not (isinstance(width, int) and width >= 1):
            raise ValueError(f"width must be an int >= 1, got {width!r}")
        if not 0 < fov_deg <= 360:
            raise ValueError(f"fov_deg must lie in (0, 360], got {fov_deg}")
        self.world = world
        self.height, self.width = height, width
        self.fov = np.deg2rad(float(fov_deg))
        self.full_circle = fov_deg == 360.0
        if vfov_deg is None:
            tan_max = (height / 2) * (self.fov / width)
        else:
            if not 0 < vfov_deg < 180:
                raise ValueError(f"vfov_deg must lie in (0, 180), got {vfov_deg}")
            tan_max = float(np.tan(np.deg2rad(vfov_deg) / 2))
        self.tan_max = float(tan_max)
        self.check = check_poses
        self.col_pitch = self.fov / width
        # base column angles at heading 0
        self.col_angle = self.fov / 2 - (np.arange(width) + 0.5) * self.col_pitch  # (W,)
        self._cos, self._sin = np.cos(self.col_angle), np.sin(self.col_angle)
        rows = np.arange(height)
        self.row_tan = self.tan_max * (1.0 - 2.0 * (rows + 0.5) / height)  # (H,) top row looks up
        fr = np.clip((-self.row_tan) / self.tan_max, 0, 1)
        self.floor_shade = (70 - 45 * fr).astype(np.float64)  # darker near the robot's feet
        cr = np.clip(self.row_tan / self.tan_max, 0, 1)
        self.ceil_shade = (175 + 60 * cr).astype(np.float64)
        self._build_luts(n_bins)

    # ------------------------------------------------------------------ look-up tables
    def _qsat(self, wall_h: float) -> float:
        hc = self.world.camera_height
        return self.tan_max / min(hc, wall_h - hc) * 1.0001

    def _column_lut(self, tex: np.ndarray, wall_h: float, n_bins: int, with_floor: bool):
        """LUT (n_cols * n_bins, H) uint8 and the above-wall mask (n_bins, H) bool (bin 0 = no hit)."""
        hc = self.world.camera_height
        qsat = self._qsat(wall_h)
        q = np.concatenate([[0.0], (np.arange(n_bins - 1) + 0.5) * qsat / (n_bins - 1)])  # (Q,)
        with np.errstate(divide="ignore"):
            t = np.where(q > 0, 1.0 / np.maximum(q, 1e-300), np.inf)
            z = np.where(q[:, None] > 0, hc + self.row_tan[None, :] / np.maximum(q[:, None], 1e-300), 0.0)
        z = np.where(q[:, None] > 0, z, np.sign(self.row_tan)[None, :] * np.inf)
        in_wall = (z >= 0) & (z <= wall_h)
        above = z > wall_h
        tv = tex.shape[1]
        vi = np.clip(
            ((wall_h - np.where(in_wall, z, 0.0)) / wall_h * tv).astype(np.int64), 0, tv - 1
        )  # (Q, H)
        bright = 0.45 + 0.55 / (1.0 + 0.12 * np.where(np.isfinite(t), t, 1e9))  # (Q,)
        cols = tex[:, vi].astype(np.float64) * bright[None, :, None]  # (n_cols, Q, H)
        back = np.where(z < 0, self.floor_shade[None, :], self.ceil_shade[None, :])  # (Q, H)
        lut = np.where(in_wall[None], cols, back[None])
        if not with_floor:
            above = above.copy()
            above[0] = True  # no grid hit: the room layer provides the whole column
        return np.clip(lut, 0, 255).astype(np.uint8).reshape(-1, self.height), above, qsat

    def _build_luts(self, n_bins: tuple[int, int]) -> None:
        w = self.world
        self.n_bins = (int(n_bins[0]), int(n_bins[1]))
        if min(self.n_bins) < 2:
            raise ValueError(f"n_bins must be >= 2 per layer, got {n_bins}")
        self.lut_room, _, self.qsat_room = self._column_lut(w.seg_tex, w.segment_height, self.n_bins[1], True)
        if w.grid_wall is not None:
            tex = w.face_tex.reshape(-1, w.face_tex.shape[2])
            self.lut_grid, self.above_grid, self.qsat_grid = self._column_lut(
                tex, w.grid_height, self.n_bins[0], False
            )

    @staticmethod
    def _bin(t: np.ndarray, qsat: float, n_bins: int) -> np.ndarray:
        q = 1.0 / np.maximum(t, 1e-9)
        idx = 1 + np.minimum((q * ((n_bins - 1) / qsat)).astype(np.int64), n_bins - 2)
        return np.where(np.isfinite(t), idx, 0)

    # ------------------------------------------------------------------ rendering
    def ray_directions(self, th: np.ndarray) -> np.ndarray:
        """(B, W, 2) unit ray directions for headings ``th: (B,)``.

        With a 360-degree fov the heading is split into a whole number of column pitches (applied as an exact
        circular shift of the base directions) and a remainder rotation, so turns by multiples of the
        pitch give bit-identical rays.
        """
        th = np.asarray(th, dtype=np.float64)
        if self.full_circle:
            n = np.round(th / self.col_pitch)
            rem = th - n * self.col_pitch
            rem = np.where(np.abs(rem) < 1e-9, 0.0, rem)
            idx = (np.arange(self.width)[None, :] - n.astype(np.int64)[:, None]) % self.width
            bc, bs = self._cos[idx], self._sin[idx]
        else:
            rem = th
            bc, bs = self._cos[None, :], self._sin[None, :]
        cr, sr = np.cos(rem)[:, None], np.sin(rem)[:, None]
        return np.stack([bc * cr - bs * sr, bc * sr + bs * cr], axis=-1)

    def depth(self, poses: np.ndarray) -> dict[str, np.ndarray]:
        """Per-column nearest-wall distances: {'grid': (B, W) or None, 'room': (B, W)} in metres."""
        poses = self._as_poses(poses)
        dirs = self.ray_directions(poses[:, 2])
        t_room, _ = cast_segments(self.world, poses[:, :2], dirs)
        t_grid = cast_grid(self.world, poses[:, :2], dirs)[0] if self.world.grid_wall is not None else None
        return {"grid": t_grid, "room": t_room}

    def _as_poses(self, poses) -> np.ndarray:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim == 1:
            poses = poses[None]
        if self.check:
            self.world.check_poses(poses)
        return poses

    def render(self, poses: np.ndarray) -> np.ndarray:
        """Render panoramas for ``poses: (B, 3)`` (x, y, th) -> ``(B, H, W)`` uint8."""
        poses = self._as_poses(poses)
        b = poses.shape[0]
        dirs = self.ray_directions(poses[:, 2])
        t_room, col_room = cast_segments(self.world, poses[:, :2], dirs)
        qb = self._bin(t_room, self.qsat_room, self.n_bins[1])
        img = np.take(self.lut_room, (col_room * self.n_bins[1] + qb).reshape(-1), axis=0)  # (B*W, H)
        if self.world.grid_wall is not None:
            t_grid, col_grid = cast_grid(self.world, poses[:, :2], dirs)
            qg = self._bin(t_grid, self.qsat_grid, self.n_bins[0]).reshape(-1)
            low = np.take(self.lut_grid, col_grid.reshape(-1) * self.n_bins[0] + qg, axis=0)
            keep_room = np.take(self.above_grid, qg, axis=0)
            np.copyto(img, low, where=~keep_room)
        return np.ascontiguousarray(img.reshape(b, self.width, self.height).transpose(0, 2, 1))
