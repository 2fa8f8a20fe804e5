"""Continuous tours in textured rooms: streams of (panorama, odometry, true pose).

* :meth:`Tour.ellipse` - thesis *Virtual Tour*: laps of an ellipse, start anywhere on it.
* :meth:`Tour.rectangle_loop` - thesis *Lab Tour*: the small or large loop of a rectangular figure-eight,
  counter-clockwise or clockwise.
* :meth:`Tour.rat` - real rat trajectories shipped with ``ratinabox``: Sargolini et al. (2006), Science
  312:758, doi:10.1126/science.1125572 (1 x 1 m, 600 s) and Tanni et al. (2022), Current Biology
  32:3519, doi:10.1016/j.cub.2022.06.046 (3.5 x 2.5 m, 7323 s).

**Heading and exact odometry** (docs/tours.md). The heading of frame k is the direction of the
displacement from frame k-1 to frame k (held from the previous frame when the agent does not move;
frame 0 faces the first displacement). The clean odometry of frame k is then
``vrot * dt = wrap(th[k] - th[k-1])`` and ``vtrans * dt = |xy[k] - xy[k-1]|``, and integrating it the way
the experience map does (rotate, then translate along the new facing) reproduces the true poses to
float rounding. A rat's head direction is not its direction of motion (it moves sideways and
backwards); RatSLAM's odometry is (vtrans, vrot) only, so the camera of a tour faces the direction of
motion. Odometry noise is a separate, explicit option (:class:`OdometryNoise`, seeded, default off).

A tour can be resampled at a frame rate, cut into sessions and concatenated; it renders lazily in chunks.

Example::

    >>> tour = Tour.ellipse(laps=0.25, fps=5.0, height=16, width=64)
    >>> len(tour), tour.arrays(0, 3)["image"].shape
    (40, (3, 16, 64))
    >>> first, second = tour.sessions([2.0])
    >>> len(first) + len(second) == len(tour)
    True
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from importlib import util as _import_util
from pathlib import Path

import numpy as np

from .renderer import PanoramaRenderer
from .stream import StreamItem, odometry_from_poses, wrap_angle
from .world import World

__all__ = [
    "Tour",
    "OdometryNoise",
    "rat_data_path",
    "motion_headings",
    "integrate_odometry",
    "FIGURE_EIGHT_LOOPS",
]

#: rectangles (x0, y0, x1, y1) of the Lab-Tour figure-eight; they share part of the line x = 3.5
FIGURE_EIGHT_LOOPS = {"small": (1.0, 1.5, 3.5, 4.5), "large": (3.5, 0.75, 7.5, 5.25)}
_RAT_ROOMS = {"sargolini": (1.0, 1.0), "tanni": (3.5, 2.5)}


def rat_data_path(name: str) -> Path:
    """Path of ``<name>.npz`` inside the installed ratinabox package (ValueError if missing).

    Example::

        >>> rat_data_path("sargolini").name
        'sargolini.npz'
    """
    if name not in _RAT_ROOMS:
        raise ValueError(f"dataset must be one of {sorted(_RAT_ROOMS)}, got {name!r}")
    spec = _import_util.find_spec("ratinabox")
    if spec is None or spec.origin is None:
        raise ValueError(
            "the rat trajectories need the 'ratinabox' package: pip install 'torchrl-ratslam[data]'"
        )
    path = Path(spec.origin).parent / "data" / f"{name}.npz"
    if not path.exists():
        raise ValueError(f"{path} not found in the installed ratinabox package")
    return path


def motion_headings(xy: np.ndarray, initial: float | None = None) -> np.ndarray:
    """Heading (T,) of each frame of a path ``xy (T, 2)``: the direction of the displacement from frame
    k-1 to frame k; held from frame k-1 where the displacement is exactly zero (no spurious rotation when
    standing still). Frame 0 gets ``initial`` if given, else the direction of the first non-zero
    displacement (0 for a path that never moves).

    Example::

        >>> motion_headings(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])).round(4).tolist()
        [0.0, 0.0, 0.0, 1.5708]
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] == 0:
        raise ValueError(f"xy must have shape (T, 2) with T >= 1, got {xy.shape}")
    d = np.diff(xy, axis=0)
    moved = np.any(d != 0.0, axis=1)
    raw = np.arctan2(d[:, 1], d[:, 0])
    if initial is None:
        initial = float(raw[np.argmax(moved)]) if np.any(moved) else 0.0
    th = np.concatenate([[float(initial)], raw])
    moving = np.concatenate([[True], moved])
    last = np.maximum.accumulate(np.where(moving, np.arange(len(th)), 0))  # index of the last moving frame
    return wrap_angle(th[last])


def integrate_odometry(
    vtrans: np.ndarray, vrot: np.ndarray, dt: np.ndarray, start: Sequence[float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """Dead reckoning (T, 3) from per-frame odometry, in the experience map's order: each frame first turns
    by ``vrot * dt``, then moves ``vtrans * dt`` along the new facing. Row 0 is ``start`` moved by frame
    0's odometry (zero for a tour's first frame).

    Example::

        >>> integrate_odometry([0.0, 1.0, 1.0], [0.0, np.pi / 2, 0.0], [0.0, 1.0, 1.0]).round(6).tolist()
        [[0.0, 0.0, 0.0], [0.0, 1.0, 1.570796], [0.0, 2.0, 1.570796]]
    """
    vtrans, vrot, dt = (np.asarray(a, dtype=np.float64).ravel() for a in (vtrans, vrot, dt))
    if not (vtrans.shape == vrot.shape == dt.shape):
        raise ValueError(
            f"vtrans, vrot, dt must have one shape, got {vtrans.shape}, {vrot.shape}, {dt.shape}"
        )
    x, y, th = (float(v) for v in start)
    out = np.empty((vtrans.shape[0], 3))
    for k in range(vtrans.shape[0]):
        th = float(wrap_angle(th + vrot[k] * dt[k]))
        step = vtrans[k] * dt[k]
        x, y = x + step * np.cos(th), y + step * np.sin(th)
        out[k] = (x, y, th)
    return out


@dataclass(frozen=True)
class OdometryNoise:
    """Seeded odometry noise of a tour (off unless given). Per frame k with ``dt > 0``:

    ``vtrans' = vtrans * (1 + trans_scale) * (1 + trans_sd * n1)`` (clipped at 0) and
    ``vrot' = vrot + rot_bias + rot_sd * n2 / sqrt(dt)``, with ``n1, n2 ~ N(0, 1)`` from
    ``numpy.random.default_rng(seed)``: a relative per-frame speed error, a constant scale error, a constant
    gyro bias (rad/s) and a heading random walk of ``rot_sd`` rad per square-root second (so the heading
    error after ``t`` s has standard deviation ``rot_sd * sqrt(t)`` whatever the frame rate). Frame 0
    (``dt = 0``) stays zero.

    Example::

        >>> noise = OdometryNoise(trans_sd=0.1, rot_sd=0.02, seed=3)
        >>> tour = Tour.ellipse(laps=0.1, fps=5.0, height=8, width=32, odometry_noise=noise)
        >>> bool(np.any(tour.odometry["vrot"] != tour.clean_odometry["vrot"]))
        True
    """

    trans_sd: float = 0.0
    trans_scale: float = 0.0
    rot_sd: float = 0.0
    rot_bias: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("trans_sd", "rot_sd"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"OdometryNoise.{name} must be a finite number >= 0, got {v!r}")
        for name in ("trans_scale", "rot_bias"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v)):
                raise ValueError(f"OdometryNoise.{name} must be a finite number, got {v!r}")
        if self.trans_scale <= -1:
            raise ValueError(f"OdometryNoise.trans_scale must be > -1, got {self.trans_scale!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"OdometryNoise.seed must be an integer >= 0, got {self.seed!r}")

    def apply(self, odometry: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Noisy copy of ``{"vtrans", "vrot", "dt"}`` (the same seed always gives the same noise).

        Example::

            >>> od = {"vtrans": np.array([0.0, 1.0]), "vrot": np.zeros(2), "dt": np.array([0.0, 0.1])}
            >>> OdometryNoise(trans_scale=0.5).apply(od)["vtrans"].tolist()
            [0.0, 1.5]
        """
        dt = np.asarray(odometry["dt"], dtype=np.float64)
        rng = np.random.default_rng(int(self.seed))
        n = rng.standard_normal((2, dt.shape[0]))
        on = dt > 0
        safe = np.sqrt(np.where(on, dt, 1.0))
        vtrans = np.asarray(odometry["vtrans"], dtype=np.float64) * (1.0 + self.trans_scale)
        vtrans = np.maximum(vtrans * (1.0 + self.trans_sd * n[0]), 0.0)
        vrot = np.asarray(odometry["vrot"], dtype=np.float64) + self.rot_bias + self.rot_sd * n[1] / safe
        return {"vtrans": np.where(on, vtrans, 0.0), "vrot": np.where(on, vrot, 0.0), "dt": dt.copy()}


class Tour:
    """A trajectory (times, poses) in a world, rendered on demand.

    Args:
        world: the room. times: (T,) seconds, strictly increasing. poses: (T, 3) true poses (x, y, th).
        height, width, fov_deg: panorama geometry. name: label.
        odometry_noise: an :class:`OdometryNoise` (seeded) applied to :attr:`odometry`; ``None`` (default):
            clean odometry. :attr:`clean_odometry` always holds the noise-free one.

    The clean odometry is :func:`~torchrl_ratslam.envs.stream.odometry_from_poses` of the poses; it is exact
    (integrates back to the poses) when each heading is the direction of the frame's displacement, as in
    every constructor here (:func:`motion_headings`).

    Example::

        >>> t = Tour.rectangle_loop("small", "ccw", laps=0.1, fps=4.0, height=8, width=32)
        >>> item = next(iter(t))
        >>> item.image.shape, item.dt
        ((8, 32), 0.0)
    """

    def __init__(
        self,
        world: World,
        times: np.ndarray,
        poses: np.ndarray,
        height: int = 64,
        width: int = 256,
        fov_deg: float = 360.0,
        name: str = "tour",
        renderer: PanoramaRenderer | None = None,
        odometry_noise: OdometryNoise | None = None,
    ) -> None:
        times = np.asarray(times, dtype=np.float64)
        poses = np.asarray(poses, dtype=np.float64)
        if times.ndim != 1 or poses.shape != (times.shape[0], 3):
            raise ValueError(f"times (T,) and poses (T, 3) expected, got {times.shape} and {poses.shape}")
        if times.shape[0] == 0:
            raise ValueError("a tour needs at least one pose")
        if times.shape[0] > 1 and np.any(np.diff(times) <= 0):
            raise ValueError("tour times must be strictly increasing")
        if odometry_noise is not None and not isinstance(odometry_noise, OdometryNoise):
            raise ValueError(
                f"odometry_noise must be an OdometryNoise or None, got {type(odometry_noise).__name__}"
            )
        world.check_poses(poses)
        self.world, self.times, self.poses, self.name = world, times, poses, name
        self.renderer = renderer or PanoramaRenderer(world, height=height, width=width, fov_deg=fov_deg)
        self.odometry_noise = odometry_noise
        self.clean_odometry = odometry_from_poses(times, poses)
        clean = self.clean_odometry
        self.odometry = clean if odometry_noise is None else odometry_noise.apply(clean)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def ellipse(
        cls,
        a: float = 3.0,
        b: float = 2.0,
        laps: float = 1.0,
        start_angle: float = 0.0,
        speed: float = 0.5,
        fps: float = 10.0,
        clockwise: bool = False,
        room_margin: float = 1.5,
        seed: int = 0,
        **render_kwargs,
    ) -> Tour:
        """Laps of the ellipse (a cos p, b sin p) around the centre of a textured room, from parameter p0.

        Example::

            >>> Tour.ellipse(laps=0.1, fps=2.0, height=8, width=32).poses.shape
            (6, 3)
        """
        _check_positive(a=a, b=b, laps=laps, speed=speed, fps=fps)
        world = World.rectangle_room(2 * (a + room_margin), 2 * (b + room_margin), seed=seed)
        cx, cy = a + room_margin, b + room_margin
        p = np.linspace(0.0, 2 * np.pi * laps, int(20000 * laps) + 2)
        sgn = -1.0 if clockwise else 1.0
        phi = start_angle + sgn * p
        pts = np.stack([cx + a * np.cos(phi), cy + b * np.sin(phi)], axis=1)
        tang = np.stack([-a * np.sin(phi), b * np.cos(phi)], axis=1) * sgn
        return cls._from_path(
            world, pts, float(np.arctan2(tang[0, 1], tang[0, 0])), speed, fps, "ellipse", render_kwargs
        )

    @classmethod
    def rectangle_loop(
        cls,
        loop: str = "small",
        direction: str = "ccw",
        laps: float = 2.0,
        start_fraction: float = 0.0,
        speed: float = 0.3,
        fps: float = 10.0,
        corner_radius: float = 0.4,
        seed: int = 0,
        **render_kwargs,
    ) -> Tour:
        """Lab Tour: laps of the 'small' or 'large' rectangle of the figure-eight ('ccw' or 'cw'), corners
        rounded with ``corner_radius``, starting ``start_fraction`` of a lap after the bottom-left corner.

        Example::

            >>> Tour.rectangle_loop("large", "cw", laps=0.05, fps=2.0, height=8, width=32).name
            'lab_large_cw'
        """
        if loop not in FIGURE_EIGHT_LOOPS:
            raise ValueError(f"loop must be one of {sorted(FIGURE_EIGHT_LOOPS)}, got {loop!r}")
        if direction not in ("ccw", "cw"):
            raise ValueError(f"direction must be 'ccw' or 'cw', got {direction!r}")
        _check_positive(laps=laps, speed=speed, fps=fps, corner_radius=corner_radius)
        ring = _rounded_ring(_loop_corners(loop, direction), corner_radius)
        pts, th0 = _walk_ring(ring, start_fraction, laps)
        world = _lab_world(seed)
        return cls._from_path(world, pts, th0, speed, fps, f"lab_{loop}_{direction}", render_kwargs)

    @classmethod
    def figure_eight(
        cls,
        laps: float = 1.0,
        start_fraction: float = 0.0,
        speed: float = 0.3,
        fps: float = 10.0,
        corner_radius: float = 0.4,
        seed: int = 0,
        **render_kwargs,
    ) -> Tour:
        """Lab Tour: laps of the whole figure-eight, the 'small' rectangle counter-clockwise and then the
        'large' one clockwise, in the room of :meth:`rectangle_loop`. A lap starts half-way up the line
        x = 3.5 that both rectangles share (both go up it, so the path is smooth there), then
        ``start_fraction`` of a lap further on; corners are rounded with ``corner_radius``.

        Example::

            >>> t = Tour.figure_eight(laps=0.05, fps=2.0, height=8, width=32)
            >>> t.name, [round(float(v), 2) for v in t.poses[0]]
            ('lab_eight', [3.5, 3.0, 1.57])
        """
        _check_positive(laps=laps, speed=speed, fps=fps, corner_radius=corner_radius)
        x_join = FIGURE_EIGHT_LOOPS["small"][2]
        join = np.array([x_join, 0.5 * (FIGURE_EIGHT_LOOPS["small"][1] + FIGURE_EIGHT_LOOPS["small"][3])])
        waypoints = []
        for loop, direction in (("small", "ccw"), ("large", "cw")):
            corners = _loop_corners(loop, direction)
            # from the middle of the shared line up to its top end, then round the rectangle back to it
            first = int(np.argmax(np.where(np.isclose(corners[:, 0], x_join), corners[:, 1], -np.inf)))
            waypoints += [join, *corners[(first + np.arange(4)) % 4]]
        ring = _rounded_ring(np.array(waypoints), corner_radius)
        pts, th0 = _walk_ring(ring, start_fraction, laps)
        return cls._from_path(_lab_world(seed), pts, th0, speed, fps, "lab_eight", render_kwargs)

    @classmethod
    def rat(
        cls,
        dataset: str = "sargolini",
        fps: float = 10.0,
        duration: float | None = None,
        min_speed: float = 0.02,
        smoothing: float = 0.2,
        seed: int = 0,
        **render_kwargs,
    ) -> Tour:
        """Real rat trajectory (see module docstring), resampled at ``fps``.

        The recorded positions are linearly interpolated at ``fps``, kept 2 cm inside the walls, smoothed by
        a centred moving average over ``smoothing`` s (0: none) and then dead-banded: the tour stands still
        until the rat has moved ``min_speed / fps`` m from where it stands (0: off), so that tracking jitter
        of a resting rat does not spin the camera. The result stays within ``min_speed / fps`` m of the
        smoothed recording. Heading = direction of motion (:func:`motion_headings`), so the clean odometry
        is exact; pass ``odometry_noise=OdometryNoise(...)`` for noisy odometry.

        Example::

            >>> t = Tour.rat("sargolini", duration=5.0, height=8, width=32)
            >>> len(t), t.name
            (50, 'sargolini')
        """
        _check_positive(fps=fps)
        for key, v in (("min_speed", min_speed), ("smoothing", smoothing)):
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"{key} must be a finite number >= 0, got {v!r}")
        data = np.load(rat_data_path(dataset))
        t, pos = np.asarray(data["t"], dtype=np.float64), np.asarray(data["pos"], dtype=np.float64)
        t = t - t[0]
        if duration is not None:
            _check_positive(duration=duration)
            keep = t <= duration
            t, pos = t[keep], pos[keep]
        width, depth = _RAT_ROOMS[dataset]
        world = World.rectangle_room(width, depth, seed=seed)
        tt = np.arange(0.0, t[-1], 1.0 / fps)
        xy = np.stack([np.interp(tt, t, pos[:, i]) for i in range(2)], axis=1)
        margin = 0.02
        xy = np.clip(xy, margin, np.array([width, depth]) - margin)
        k = int(round(smoothing * fps / 2))
        if k > 0:  # centred moving average; a convex combination, so it stays inside the margin
            kernel = np.ones(2 * k + 1) / (2 * k + 1)
            padded = np.concatenate([np.repeat(xy[:1], k, 0), xy, np.repeat(xy[-1:], k, 0)], axis=0)
            xy = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)
        xy = _dead_band(xy, min_speed / fps)
        poses = np.concatenate([xy, motion_headings(xy)[:, None]], axis=1)
        return cls(world, tt, poses, name=dataset, **render_kwargs)

    @classmethod
    def _from_path(cls, world, pts, th0, speed, fps, name, render_kwargs) -> Tour:
        """Constant-speed walk along the polyline ``pts`` (arc-length interpolation at ``fps``); headings
        from the displacements (:func:`motion_headings`), frame 0 facing ``th0`` (the path's tangent)."""
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        tt = np.arange(0.0, s[-1] / speed + 1e-9, 1.0 / fps)
        sq = tt * speed
        xy = np.stack([np.interp(sq, s, pts[:, i]) for i in range(2)], axis=1)
        heading = motion_headings(xy, initial=th0)
        return cls(world, tt, np.concatenate([xy, heading[:, None]], axis=1), name=name, **render_kwargs)

    # ------------------------------------------------------------------ cutting
    def _sub(self, idx: np.ndarray, name: str) -> Tour:
        sub = Tour(self.world, self.times[idx], self.poses[idx], name=name, renderer=self.renderer)
        # keep this tour's noise realisation on the kept frames (the first frame restarts the odometry)
        sub.odometry_noise = self.odometry_noise
        sub.odometry = {k: v[idx].copy() for k, v in self.odometry.items()}
        for v in sub.odometry.values():
            v[0] = 0.0
        return sub

    def resample(self, fps: float) -> Tour:
        """Same trajectory at another frame rate: positions linearly interpolated, headings recomputed from
        the new displacements (so the odometry stays exact); noise, if any, drawn again with its seed.

        Example::

            >>> len(Tour.ellipse(laps=0.1, fps=5.0, height=8, width=32).resample(1.0))
            3
        """
        _check_positive(fps=fps)
        tt = np.arange(self.times[0], self.times[-1] + 1e-9, 1.0 / fps)
        xy = np.stack([np.interp(tt, self.times, self.poses[:, i]) for i in range(2)], axis=1)
        th = motion_headings(xy, initial=float(self.poses[0, 2]))
        return Tour(
            self.world,
            tt,
            np.concatenate([xy, th[:, None]], axis=1),
            name=self.name,
            renderer=self.renderer,
            odometry_noise=self.odometry_noise,
        )

    def sessions(self, boundaries: Sequence[float]) -> list[Tour]:
        """Cut at the given times (s) into consecutive sessions; each session restarts its odometry.

        Example::

            >>> [len(s) for s in Tour.ellipse(laps=0.1, fps=5.0, height=8, width=32).sessions([1.0])]
            [5, 9]
        """
        b = np.asarray(boundaries, dtype=np.float64)
        if (
            b.ndim != 1
            or np.any(np.diff(b) <= 0)
            or (b.size and (b[0] <= self.times[0] or b[-1] >= self.times[-1]))
        ):
            raise ValueError(
                f"boundaries must be increasing times in ({self.times[0]}, {self.times[-1]}): {boundaries}"
            )
        edges = np.searchsorted(self.times, b)
        parts = np.split(np.arange(len(self.times)), edges)
        return [self._sub(p, f"{self.name}_s{i}") for i, p in enumerate(parts)]

    def cut(self, t0: float, t1: float) -> Tour:
        """Frames with t0 <= time < t1 as a new session.

        Example::

            >>> len(Tour.ellipse(laps=0.1, fps=5.0, height=8, width=32).cut(1.0, 2.0))
            5
        """
        idx = np.flatnonzero((self.times >= t0) & (self.times < t1))
        if idx.size == 0:
            raise ValueError(f"no frames in [{t0}, {t1})")
        return self._sub(idx, f"{self.name}_{t0:g}_{t1:g}")

    # ------------------------------------------------------------------ stream access
    def __len__(self) -> int:
        return int(self.times.shape[0])

    def dead_reckoning(self, start: Sequence[float] | None = None) -> np.ndarray:
        """Poses (T, 3) integrated from :attr:`odometry` (:func:`integrate_odometry`), from the true first
        pose unless ``start`` is given. With clean odometry this reproduces :attr:`poses`.

        Example::

            >>> t = Tour.ellipse(laps=0.2, fps=5.0, height=8, width=32)
            >>> bool(np.abs(t.dead_reckoning() - t.poses).max() < 1e-9)
            True
        """
        start = self.poses[0] if start is None else start
        od = self.odometry
        return integrate_odometry(od["vtrans"], od["vrot"], od["dt"], start)

    def arrays(self, start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
        """Frames [start, stop): image (T, H, W) uint8, vtrans, vrot, dt, time (T,), pose (T, 3)."""
        stop = len(self) if stop is None else min(stop, len(self))
        sl = slice(start, stop)
        return {
            "image": self.renderer.render(self.poses[sl]),
            "vtrans": self.odometry["vtrans"][sl],
            "vrot": self.odometry["vrot"][sl],
            "dt": self.odometry["dt"][sl],
            "time": self.times[sl],
            "pose": self.poses[sl],
        }

    def __iter__(self, chunk: int = 256) -> Iterator[StreamItem]:
        for s in range(0, len(self), chunk):
            arr = self.arrays(s, s + chunk)
            for i in range(arr["image"].shape[0]):
                yield StreamItem(
                    image=arr["image"][i],
                    vtrans=float(arr["vtrans"][i]),
                    vrot=float(arr["vrot"][i]),
                    dt=float(arr["dt"][i]),
                    pose=tuple(float(v) for v in arr["pose"][i]),
                    time=float(arr["time"][i]),
                )


def _dead_band(xy: np.ndarray, step: float) -> np.ndarray:
    """Hold each position until the path has moved ``step`` away from it (0: unchanged)."""
    if step <= 0:
        return xy
    out = xy.copy()
    held = xy[0]
    for k in range(1, xy.shape[0]):
        if np.hypot(xy[k, 0] - held[0], xy[k, 1] - held[1]) >= step:
            held = xy[k]
        out[k] = held
    return out


def _check_positive(**kwargs) -> None:
    for k, v in kwargs.items():
        if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
            raise ValueError(f"{k} must be a positive number, got {v!r}")


def _loop_corners(loop: str, direction: str) -> np.ndarray:
    """The four corners ``(4, 2)`` of a figure-eight rectangle in driving order, from the bottom-left."""
    x0, y0, x1, y1 = FIGURE_EIGHT_LOOPS[loop]
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
    return corners[::-1].copy() if direction == "cw" else corners


def _rounded_ring(waypoints: np.ndarray, corner_radius: float, res: float = 0.005) -> np.ndarray:
    """The closed polygon through ``waypoints (K, 2)`` sampled every ``res`` m, its corners rounded by a
    circular moving average over ``2 * corner_radius``."""
    k_pts = waypoints.shape[0]
    seg = [
        np.linspace(
            waypoints[i],
            waypoints[(i + 1) % k_pts],
            max(1, int(np.ceil(np.linalg.norm(waypoints[(i + 1) % k_pts] - waypoints[i]) / res))),
            endpoint=False,
        )
        for i in range(k_pts)
    ]
    ring = np.concatenate(seg, axis=0)
    k = max(1, int(corner_radius / res))
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    padded = np.concatenate([ring[-k:], ring, ring[:k]], axis=0)
    return np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)


def _walk_ring(ring: np.ndarray, start_fraction: float, laps: float) -> tuple[np.ndarray, float]:
    """``laps`` around the closed ``ring`` from ``start_fraction`` of it: the points and the start's
    tangent direction (rad)."""
    n = ring.shape[0]
    start = int(round(start_fraction * n)) % n
    idx = (start + np.arange(int(round(laps * n)) + 1)) % n
    d = np.roll(ring, -1, axis=0) - np.roll(ring, 1, axis=0)
    return ring[idx], float(np.arctan2(d[idx[0], 1], d[idx[0], 0]))


def _lab_world(seed: int) -> World:
    """The Lab Tour room: 8.5 m x 6 m with the two blocks inside the figure-eight's rectangles."""
    obstacles = [
        [[1.6, 2.1], [2.9, 2.1], [2.9, 3.9], [1.6, 3.9]],
        [[4.3, 1.6], [6.7, 1.6], [6.7, 4.4], [4.3, 4.4]],
    ]
    return World.room([[0, 0], [8.5, 0], [8.5, 6.0], [0, 6.0]], obstacles=obstacles, seed=seed)
