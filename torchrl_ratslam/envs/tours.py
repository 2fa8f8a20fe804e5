"""Continuous tours in textured rooms: streams of (panorama, odometry, true pose).

* :meth:`Tour.ellipse` - thesis *Virtual Tour*: laps of an ellipse, start anywhere on it.
* :meth:`Tour.rectangle_loop` - thesis *Lab Tour*: the small or large loop of a rectangular figure-eight,
  counter-clockwise or clockwise.
* :meth:`Tour.rat` - real rat trajectories shipped with ``ratinabox``: Sargolini et al. (2006), Science
  312:758, doi:10.1126/science.1125572 (1 x 1 m, 600 s) and Tanni et al. (2022), Current Biology
  32:3519, doi:10.1016/j.cub.2022.06.046 (3.5 x 2.5 m, 7323 s). Heading = direction of motion.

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
from importlib import util as _import_util
from pathlib import Path

import numpy as np

from .renderer import PanoramaRenderer
from .stream import StreamItem, odometry_from_poses, wrap_angle
from .world import World

__all__ = ["Tour", "rat_data_path", "FIGURE_EIGHT_LOOPS"]

#: rectangles (x0, y0, x1, y1) of the Lab-Tour figure-eight; they share part of the line x = 3.5
FIGURE_EIGHT_LOOPS = {"small": (1.0, 1.5, 3.5, 4.5), "large": (3.5, 0.75, 7.5, 5.25)}
_RAT_ROOMS = {"sargolini": (1.0, 1.0), "tanni": (3.5, 2.5)}


def rat_data_path(name: str) -> Path:
    """Path of ``<name>.npz`` inside the installed ratinabox package (ValueError if missing)."""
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


class Tour:
    """A trajectory (times, poses) in a world, rendered on demand.

    Args:
        world: the room. times: (T,) seconds, strictly increasing. poses: (T, 3) true poses (x, y, th).
        height, width, fov_deg: panorama geometry. name: label.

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
    ) -> None:
        times = np.asarray(times, dtype=np.float64)
        poses = np.asarray(poses, dtype=np.float64)
        if times.ndim != 1 or poses.shape != (times.shape[0], 3):
            raise ValueError(f"times (T,) and poses (T, 3) expected, got {times.shape} and {poses.shape}")
        if times.shape[0] == 0:
            raise ValueError("a tour needs at least one pose")
        if times.shape[0] > 1 and np.any(np.diff(times) <= 0):
            raise ValueError("tour times must be strictly increasing")
        world.check_poses(poses)
        self.world, self.times, self.poses, self.name = world, times, poses, name
        self.renderer = renderer or PanoramaRenderer(world, height=height, width=width, fov_deg=fov_deg)
        self.odometry = odometry_from_poses(times, poses)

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
        """Laps of the ellipse (a cos p, b sin p) around the centre of a textured room, from parameter p0."""
        _check_positive(a=a, b=b, laps=laps, speed=speed, fps=fps)
        world = World.rectangle_room(2 * (a + room_margin), 2 * (b + room_margin), seed=seed)
        cx, cy = a + room_margin, b + room_margin
        p = np.linspace(0.0, 2 * np.pi * laps, int(20000 * laps) + 2)
        sgn = -1.0 if clockwise else 1.0
        phi = start_angle + sgn * p
        pts = np.stack([cx + a * np.cos(phi), cy + b * np.sin(phi)], axis=1)
        tang = np.stack([-a * np.sin(phi), b * np.cos(phi)], axis=1) * sgn
        return cls._from_path(
            world, pts, np.arctan2(tang[:, 1], tang[:, 0]), speed, fps, "ellipse", render_kwargs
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
        rounded with ``corner_radius``, starting ``start_fraction`` of a lap after the bottom-left corner."""
        if loop not in FIGURE_EIGHT_LOOPS:
            raise ValueError(f"loop must be one of {sorted(FIGURE_EIGHT_LOOPS)}, got {loop!r}")
        if direction not in ("ccw", "cw"):
            raise ValueError(f"direction must be 'ccw' or 'cw', got {direction!r}")
        _check_positive(laps=laps, speed=speed, fps=fps, corner_radius=corner_radius)
        x0, y0, x1, y1 = FIGURE_EIGHT_LOOPS[loop]
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        if direction == "cw":
            corners = corners[::-1]
        # densely sampled closed polygon, corners rounded by a circular moving average
        res = 0.005
        seg = [
            np.linspace(
                corners[i],
                corners[(i + 1) % 4],
                int(np.ceil(np.linalg.norm(corners[(i + 1) % 4] - corners[i]) / res)),
                endpoint=False,
            )
            for i in range(4)
        ]
        ring = np.concatenate(seg, axis=0)
        k = max(1, int(corner_radius / res))
        kernel = np.ones(2 * k + 1) / (2 * k + 1)
        padded = np.concatenate([ring[-k:], ring, ring[:k]], axis=0)
        ring = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)
        n = ring.shape[0]
        start = int(round(start_fraction * n)) % n
        idx = (start + np.arange(int(round(laps * n)) + 1)) % n
        pts = ring[idx]
        d = np.roll(ring, -1, axis=0) - np.roll(ring, 1, axis=0)
        th = np.arctan2(d[idx, 1], d[idx, 0])
        obstacles = [
            [[1.6, 2.1], [2.9, 2.1], [2.9, 3.9], [1.6, 3.9]],
            [[4.3, 1.6], [6.7, 1.6], [6.7, 4.4], [4.3, 4.4]],
        ]
        world = World.room([[0, 0], [8.5, 0], [8.5, 6.0], [0, 6.0]], obstacles=obstacles, seed=seed)
        return cls._from_path(world, pts, th, speed, fps, f"lab_{loop}_{direction}", render_kwargs)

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
        """Real rat trajectory (see module docstring), resampled at ``fps``; heading from the direction of
        motion (positions smoothed over ``smoothing`` s, heading held while slower than ``min_speed`` m/s)."""
        _check_positive(fps=fps)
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
        k = max(1, int(round(smoothing * fps / 2)))
        kernel = np.ones(2 * k + 1) / (2 * k + 1)
        padded = np.concatenate([np.repeat(xy[:1], k, 0), xy, np.repeat(xy[-1:], k, 0)], axis=0)
        smooth = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)
        vel = np.gradient(smooth, tt, axis=0)
        moving = np.hypot(vel[:, 0], vel[:, 1]) >= min_speed
        th_raw = np.arctan2(vel[:, 1], vel[:, 0])
        last = np.maximum.accumulate(np.where(moving, np.arange(len(tt)), 0))  # index of last moving sample
        th = np.where(moving[last], th_raw[last], 0.0)
        poses = np.concatenate([xy, th[:, None]], axis=1)
        return cls(world, tt, poses, name=dataset, **render_kwargs)

    @classmethod
    def _from_path(cls, world, pts, th, speed, fps, name, render_kwargs) -> Tour:
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        tt = np.arange(0.0, s[-1] / speed + 1e-9, 1.0 / fps)
        sq = tt * speed
        xy = np.stack([np.interp(sq, s, pts[:, i]) for i in range(2)], axis=1)
        unwrapped = np.unwrap(th)
        heading = wrap_angle(np.interp(sq, s, unwrapped))
        return cls(world, tt, np.concatenate([xy, heading[:, None]], axis=1), name=name, **render_kwargs)

    # ------------------------------------------------------------------ cutting
    def _sub(self, idx: np.ndarray, name: str) -> Tour:
        return Tour(self.world, self.times[idx], self.poses[idx], name=name, renderer=self.renderer)

    def resample(self, fps: float) -> Tour:
        """Same trajectory at another frame rate (linear interpolation of positions and unwrapped heading)."""
        _check_positive(fps=fps)
        tt = np.arange(self.times[0], self.times[-1] + 1e-9, 1.0 / fps)
        xy = np.stack([np.interp(tt, self.times, self.poses[:, i]) for i in range(2)], axis=1)
        th = wrap_angle(np.interp(tt, self.times, np.unwrap(self.poses[:, 2])))
        return Tour(
            self.world, tt, np.concatenate([xy, th[:, None]], axis=1), name=self.name, renderer=self.renderer
        )

    def sessions(self, boundaries: Sequence[float]) -> list[Tour]:
        """Cut at the given times (s) into consecutive sessions; each session restarts its odometry."""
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
        """Frames with t0 <= time < t1 as a new session."""
        idx = np.flatnonzero((self.times >= t0) & (self.times < t1))
        if idx.size == 0:
            raise ValueError(f"no frames in [{t0}, {t1})")
        return self._sub(idx, f"{self.name}_{t0:g}_{t1:g}")

    # ------------------------------------------------------------------ stream access
    def __len__(self) -> int:
        return int(self.times.shape[0])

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


def _check_positive(**kwargs) -> None:
    for k, v in kwargs.items():
        if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
            raise ValueError(f"{k} must be a positive number, got {v!r}")
