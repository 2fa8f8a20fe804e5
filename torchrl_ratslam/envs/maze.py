"""Batched maze simulation shared by :class:`MazeEnv` (gymnasium) and :class:`BatchedMazeEnv` (TorchRL).

``MazeCore`` holds the layout, world, renderer and the per-stream state (B streams) as numpy arrays and
advances all of them with one set of array operations.

Step semantics (action a in 0..3 = right, up, left, down): turn to heading a * pi / 2 by the signed
shortest angle (180 degrees turns go +pi), then drive one cell. With F frames the first F // 2 frames are
the turn, the rest the drive; F = 1 combines both. Blocked moves (wall, or a one-way door passed the wrong
way) still turn but do not translate.

Example::

    >>> core = MazeCore(MazeConfig(layout="blodgett", frames_per_step=4), batch_size=2)
    >>> obs = core.reset()
    >>> obs["pixels"].shape, obs["odometry"].shape
    ((2, 4, 64, 256), (2, 4, 2))
    >>> out = core.step(np.array([0, 1]))
    >>> out["blocked"].tolist()
    [False, True]
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from torchrl_ratslam.config_fields import check_fields, choice_field, config_field

from .exploration import exploration_actions, exploration_order
from .layouts import ACTION_DELTAS, LAYOUTS, GridLayout
from .noise import SensorNoise
from .renderer import PanoramaRenderer
from .world import World

__all__ = ["MazeConfig", "MazeCore", "MazeOptionError", "TURN_ANGLES"]

#: signed shortest turn for (target - current) heading index mod 4; 180 degrees turns go +pi
TURN_ANGLES = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2])
_MODES = ("single_trial", "time_fixed")


class MazeOptionError(ValueError, TypeError):
    """An unknown maze option was passed (a ValueError; also a TypeError like any bad keyword argument)."""


_field = config_field  # the package's one declaration style (torchrl_ratslam.config_fields)
_choice = choice_field


@dataclass
class MazeConfig:
    """Maze environment configuration: every field is documented (``metadata["doc"]`` of its dataclass
    field) and checked on construction; a bad value raises ``ValueError`` naming the field and its range.

    Steps: a step into a goal cell earns ``goal_reward``, every other step ``step_reward``. Modes:
    ``'single_trial'`` (goal terminal, fixed start ``start_cells[0]``) or ``'time_fixed'`` (goal not
    terminal, the starts cycle). ``start_cells`` / ``goal_cells`` are checked against the layout by
    :class:`MazeCore`.

    Example:
        >>> MazeConfig(layout="blodgett").max_steps
        1000
        >>> MazeConfig(frames_per_step=0)
        Traceback (most recent call last):
        ...
        ValueError: MazeConfig.frames_per_step = 0: expected an integer >= 1 (frames per step: ...)
    """

    layout: str = _field(
        "tolman", "a name in LAYOUTS ('tolman', 'blodgett', 'open_field') or an ASCII layout"
    )
    doors: bool = _field(False, "switch the layout's one-way doors on")
    cell_size: float = _field(1.0, "metres per cell", lo=0.0, lo_open=True)
    frames_per_step: int = _field(8, "frames per step: the first F // 2 turn, the rest drive", lo=1)
    frame_dt: float = _field(0.1, "seconds per frame", lo=0.0, lo_open=True)
    height: int = _field(64, "panorama height (pixels)", lo=2)
    width: int = _field(256, "panorama width (pixels)", lo=1)
    fov_deg: float = _field(360.0, "horizontal field of view (degrees)", lo=0.0, hi=360.0, lo_open=True)
    max_range: float | None = _field(
        None, "range-sensor clip in metres (None: 10 * cell_size)", lo=0.0, lo_open=True
    )
    step_reward: float = _field(-0.05, "reward of a step that does not enter a goal cell")
    goal_reward: float = _field(5.0, "reward of a step into a goal cell (while rewarded)")
    rewarded: bool = _field(True, "goal reward on; False: pre-exposure, goal steps earn step_reward")
    mode: str = _choice(
        "single_trial", "'single_trial' (goal terminal, fixed start) or 'time_fixed' (starts cycle)", _MODES
    )
    start_cells: list[int] | None = _field(None, "free-cell indices used as starts (None: the layout's 'S')")
    goal_cells: list[int] | None = _field(None, "free-cell indices of goals (None: the layout's 'G' cells)")
    max_steps: int = _field(1000, "truncation limit per trial (steps)", lo=1)
    seed: int = _field(0, "texture seed of the world (rendering is a pure function of the pose)", lo=0)
    noise: SensorNoise | dict = _field(doc="SensorNoise or a dict of its fields", default_factory=SensorNoise)
    render_cache: int = _field(
        4096,
        "rendered panoramas kept, keyed by pose (a maze revisits the same few hundred poses, so steps "
        "mostly skip rendering; image noise is added afterwards); 0 disables",
        lo=0,
    )

    def __post_init__(self) -> None:
        if isinstance(self.noise, Mapping):
            self.noise = SensorNoise(**dict(self.noise))
        if not isinstance(self.noise, SensorNoise):
            raise ValueError(
                f"MazeConfig.noise: expected a SensorNoise or dict, got {type(self.noise).__name__}"
            )
        if not isinstance(self.layout, str):
            raise ValueError(
                f"MazeConfig.layout = {self.layout!r}: expected a layout name {sorted(LAYOUTS)} or an ASCII "
                "layout string"
            )
        check_fields(self, "MazeConfig", coerce=False)

    @classmethod
    def from_kwargs(cls, **kwargs) -> MazeConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise MazeOptionError(
                f"unexpected keyword argument {unknown[0]!r} (unknown maze option(s) {unknown}; "
                f"known: {sorted(names)})"
            )
        return cls(**kwargs)


class MazeCore:
    """B independent maze streams advanced together (see module docstring).

    Attributes:
        layout, world, renderer; free_cells (n, 2); centers (n, 2) metres (the envs' ``cell_centres``);
        next_cell / passable (n, 4); range_table (n, 4); state arrays cell (B,), heading (B,) index 0..3,
        steps (B,), start_ptr (B,).
    """

    def __init__(self, config: MazeConfig, batch_size: int = 1, rng_seed: int | None = None) -> None:
        if not (isinstance(batch_size, int) and batch_size >= 1):
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        self.cfg = cfg = config
        text = LAYOUTS.get(cfg.layout, cfg.layout)
        self.layout = GridLayout.parse(text)
        n = self.layout.num_free_cells
        self.starts = self._cells_arg("start_cells", cfg.start_cells, self.layout.start_cells, n)
        self.goals = self._cells_arg("goal_cells", cfg.goal_cells, self.layout.goal_cells, n)
        self.max_range = float(cfg.max_range if cfg.max_range is not None else 10.0 * cfg.cell_size)
        self.world = World.from_layout(self.layout, cell_size=cfg.cell_size, seed=cfg.seed)
        self.renderer = PanoramaRenderer(
            self.world, height=cfg.height, width=cfg.width, fov_deg=cfg.fov_deg, check_poses=False
        )
        self.free_cells = self.layout.free_cells
        self.centers = self.world.cell_center(self.free_cells[:, 0], self.free_cells[:, 1])  # (n, 2)
        self.next_cell, self.passable = self.layout.transitions(doors=cfg.doors)
        self.is_goal = np.zeros(n, dtype=bool)
        self.is_goal[self.goals] = True
        self.range_table = self._ranges_table()
        self.batch_size = batch_size
        self.rng = np.random.default_rng(rng_seed)
        self.cell = np.zeros(batch_size, dtype=np.int64)
        self.heading = np.zeros(batch_size, dtype=np.int64)
        self.steps = np.zeros(batch_size, dtype=np.int64)
        self.start_ptr = np.zeros(batch_size, dtype=np.int64)
        self.last_obs: dict[str, np.ndarray] | None = None
        self._render_cache: OrderedDict[tuple[float, float, float], np.ndarray] = OrderedDict()
        self.last_blocked = np.zeros(batch_size, dtype=bool)

    # ------------------------------------------------------------------ static maze facts
    @staticmethod
    def _cells_arg(name, value, default, n) -> np.ndarray:
        """``MazeConfig.start_cells`` / ``goal_cells`` checked against the ``n`` free cells."""
        if value is None:
            return np.asarray(default, dtype=np.int64)
        arr = np.asarray(list(value), dtype=np.int64)
        if arr.ndim != 1 or arr.size == 0 or np.any(arr < 0) or np.any(arr >= n):
            raise ValueError(
                f"MazeConfig.{name} = {value!r}: expected a non-empty list of free-cell indices in [0, {n})"
            )
        return arr

    def _ranges_table(self) -> np.ndarray:
        """(n, 4) metres from each cell centre to the nearest wall along each action direction."""
        wall = self.layout.wall
        r, c = wall.shape
        cs = self.cfg.cell_size
        out = np.zeros((self.layout.num_free_cells, 4))
        rows, cols = self.free_cells[:, 0], self.free_cells[:, 1]
        for a in range(4):
            dist = np.zeros(len(rows))
            alive = np.ones(len(rows), dtype=bool)
            for k in range(1, max(r, c) + 1):
                rr, cc = rows + k * ACTION_DELTAS[a, 0], cols + k * ACTION_DELTAS[a, 1]
                inside = (rr >= 0) & (rr < r) & (cc >= 0) & (cc < c)
                free = inside & ~wall[np.clip(rr, 0, r - 1), np.clip(cc, 0, c - 1)]
                alive &= free
                dist += alive
            out[:, a] = np.minimum((dist + 0.5) * cs, self.max_range)
        return out

    @property
    def num_free_cells(self) -> int:
        return self.layout.num_free_cells

    def cell_index(self, row: int, col: int) -> int:
        """Index of free cell (row, col) in ``free_cells``; ValueError for walls / outside."""
        hit = np.flatnonzero((self.free_cells[:, 0] == row) & (self.free_cells[:, 1] == col))
        if hit.size == 0:
            raise ValueError(f"(row, col) = ({row}, {col}) is not a free cell of the layout")
        return int(hit[0])

    def exploration_actions(self) -> list[int]:
        """Pre-mapping tour from the first start cell (see :mod:`exploration`)."""
        return exploration_actions(self.layout, int(self.starts[0]), doors=self.cfg.doors)

    def exploration_order(self) -> list[int]:
        """Free-cell indices in first-visit order of :meth:`exploration_actions`."""
        return exploration_order(self.layout, int(self.starts[0]), doors=self.cfg.doors)

    def pose_of(self, cell: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """(B, 3) poses (x, y, th) for cell indices and heading indices."""
        return np.concatenate([self.centers[cell], (heading * (np.pi / 2))[:, None]], axis=1)

    # ------------------------------------------------------------------ dynamics
    def validate_actions(self, actions) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (self.batch_size,):
            raise ValueError(f"actions must have shape ({self.batch_size},), got {a.shape}")
        if not np.issubdtype(a.dtype, np.integer):
            if np.issubdtype(a.dtype, np.floating) and np.all(a == np.round(a)):
                a = a.astype(np.int64)
            else:
                raise ValueError(f"actions must be integers in 0..3, got dtype {a.dtype}")
        if np.any((a < 0) | (a > 3)):
            raise ValueError(f"actions must lie in 0..3 (0 right, 1 up, 2 left, 3 down), got {a.tolist()}")
        return a.astype(np.int64)

    def motion(self, cell, heading, action) -> dict[str, np.ndarray]:
        """Frames of one step for (B,) arrays: poses (B, F, 3), odometry (B, F, 2), dt (B, F), next cell..."""
        f = self.cfg.frames_per_step
        dt = self.cfg.frame_dt
        cs = self.cfg.cell_size
        angle = TURN_ANGLES[(action - heading) % 4]  # (B,)
        nxt = self.next_cell[cell, action]
        blocked = ~self.passable[cell, action]
        p0, p1 = self.centers[cell], self.centers[nxt]
        th0 = heading * (np.pi / 2)
        th1 = action * (np.pi / 2)
        dist = np.where(blocked, 0.0, cs)
        if f == 1:
            poses = np.concatenate([p1, th1[:, None]], axis=1)[:, None, :]
            odo = np.stack([dist / dt, angle / dt], axis=1)[:, None, :]
        else:
            n_turn, n_drive = f // 2, f - f // 2
            ft = np.arange(1, n_turn + 1) / n_turn  # (T,)
            fd = np.arange(1, n_drive + 1) / n_drive  # (D,)
            th_turn = th0[:, None] + angle[:, None] * ft[None, :]
            th_turn[:, -1] = th1  # exact final heading
            turn = np.concatenate(
                [np.broadcast_to(p0[:, None, :], (len(cell), n_turn, 2)), th_turn[..., None]], axis=2
            )
            pos = p0[:, None, :] + (p1 - p0)[:, None, :] * fd[None, :, None]
            drive = np.concatenate(
                [pos, np.broadcast_to(th1[:, None, None], (len(cell), n_drive, 1))], axis=2
            )
            poses = np.concatenate([turn, drive], axis=1)
            odo = np.zeros((len(cell), f, 2))
            odo[:, :n_turn, 1] = (angle / (n_turn * dt))[:, None]
            odo[:, n_turn:, 0] = (dist / (n_drive * dt))[:, None]
        return {
            "poses": poses,
            "odometry": odo,
            "dt": np.full((len(cell), f), dt),
            "next_cell": nxt,
            "blocked": blocked,
        }

    def _observe(self, poses: np.ndarray, odo: np.ndarray, dt: np.ndarray, cell: np.ndarray) -> dict:
        b, f = poses.shape[:2]
        cfg = self.cfg
        pix = self.render(poses.reshape(-1, 3)).reshape(b, f, cfg.height, cfg.width)
        pix = cfg.noise.image(pix, self.rng)
        odo = cfg.noise.odometry(odo, self.rng)
        rng_ = cfg.noise.ranges(self.range_table[cell], self.max_range, self.rng)
        return {
            "pixels": pix,
            "odometry": odo.astype(np.float32),
            "dt": dt.astype(np.float32),
            "ranges": rng_.astype(np.float32),
        }

    @property
    def cached_renders(self) -> int:
        """How many noise-free panoramas the render cache holds (at most ``MazeConfig.render_cache``)."""
        return len(self._render_cache)

    def render(self, poses: np.ndarray) -> np.ndarray:
        """Noise-free panoramas ``(N, H, W)`` for ``poses (N, 3)``, through the pose-keyed LRU cache."""
        size = self.cfg.render_cache
        if size == 0:
            return self.renderer.render(poses)
        th = np.mod(poses[:, 2], 2 * np.pi)
        keys = [
            (round(float(x), 6), round(float(y), 6), round(float(t), 6) % round(2 * np.pi, 6))
            for x, y, t in zip(poses[:, 0], poses[:, 1], th, strict=True)
        ]
        cache = self._render_cache
        missing = list(dict.fromkeys(k for k in keys if k not in cache))
        if missing:
            idx = [keys.index(k) for k in missing]
            for k, img in zip(missing, self.renderer.render(poses[idx]), strict=True):
                cache[k] = img
            while len(cache) > size:
                cache.popitem(last=False)
        out = np.empty((len(keys), self.cfg.height, self.cfg.width), dtype=np.uint8)
        for i, k in enumerate(keys):
            out[i] = cache[k]
            cache.move_to_end(k)
        return out

    def reset(self, mask: np.ndarray | None = None, start_cell: int | None = None) -> dict[str, np.ndarray]:
        """Reset streams where ``mask`` (B,) is True (all by default)."""
        b = self.batch_size
        mask = np.ones(b, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(b)
        if start_cell is not None:
            if not 0 <= int(start_cell) < self.num_free_cells:
                raise ValueError(f"start_cell must be a free-cell index in [0, {self.num_free_cells})")
            start = np.full(b, int(start_cell))
        elif self.cfg.mode == "time_fixed":
            start = self.starts[self.start_ptr % len(self.starts)]
        else:
            start = np.full(b, self.starts[0])
        idx = np.flatnonzero(mask)
        if self.cfg.mode == "time_fixed" and start_cell is None:
            self.start_ptr[idx] += 1
        self.cell[idx] = start[idx]
        self.heading[idx] = 0
        self.steps[idx] = 0
        f = self.cfg.frames_per_step
        poses = np.repeat(self.pose_of(self.cell[idx], self.heading[idx])[:, None, :], f, axis=1)
        obs = self._observe(poses, np.zeros((len(idx), f, 2)), np.zeros((len(idx), f)), self.cell[idx])
        if self.last_obs is None or len(idx) == b:
            self.last_obs = obs
        else:
            for k, v in obs.items():
                self.last_obs[k][idx] = v
        self.last_blocked[idx] = False
        return {k: v.copy() for k, v in self.last_obs.items()}

    def step(self, actions) -> dict[str, np.ndarray]:
        """Advance all streams; returns observation keys plus reward, terminated, truncated, blocked (B,)."""
        a = self.validate_actions(actions)
        mo = self.motion(self.cell, self.heading, a)
        self.cell = mo["next_cell"].astype(np.int64)
        self.heading = a
        self.steps += 1
        obs = self._observe(mo["poses"], mo["odometry"], mo["dt"], self.cell)
        self.last_obs = obs
        self.last_blocked = mo["blocked"]
        at_goal = self.is_goal[self.cell]
        reward = np.where(at_goal & self.cfg.rewarded, self.cfg.goal_reward, self.cfg.step_reward)
        terminated = at_goal & (self.cfg.mode == "single_trial")
        truncated = (self.steps >= self.cfg.max_steps) & ~terminated
        out = {k: v.copy() for k, v in obs.items()}
        out.update(reward=reward, terminated=terminated, truncated=truncated, blocked=mo["blocked"])
        return out

    def ground_truth(self) -> dict[str, np.ndarray]:
        """Evaluation-only ground truth: true_cell (B,), true_pose (B, 3), blocked (B,)."""
        return {
            "true_cell": self.cell.copy(),
            "true_pose": self.pose_of(self.cell, self.heading),
            "blocked": self.last_blocked.copy(),
        }


class MazeFacts:
    """Maze facts and switches shared by :class:`~torchrl_ratslam.envs.MazeEnv` and
    :class:`~torchrl_ratslam.envs.BatchedMazeEnv` (both keep their :class:`MazeCore` in ``self.core``).

    Example:
        >>> from torchrl_ratslam.envs import MazeEnv
        >>> env = MazeEnv(layout="blodgett")
        >>> env.num_free_cells, env.exploration_order()[19] == int(env.goal_cells[0])
        (20, True)
        >>> env.start_pose().tolist(), env.cell_centres[int(env.start_cells[0])].tolist()
        ([1.5, 2.5, 0.0], [1.5, 2.5])
    """

    core: MazeCore

    @property
    def free_cells(self) -> np.ndarray:
        """(n, 2) row/col of the free cells, row-major (the ``true_cell`` index)."""
        return self.core.free_cells

    @property
    def num_free_cells(self) -> int:
        return self.core.num_free_cells

    @property
    def goal_cells(self) -> np.ndarray:
        return self.core.goals

    @property
    def start_cells(self) -> np.ndarray:
        return self.core.starts

    @property
    def world(self):
        """The :class:`~torchrl_ratslam.envs.World` (walls, textures) the env renders."""
        return self.core.world

    @property
    def cell_centres(self) -> np.ndarray:
        """``(n, 2)`` world (x, y) in metres of the free cells' centres, in ``free_cells`` order."""
        return self.core.centers

    def start_pose(self) -> np.ndarray:
        """``(3,)`` world pose (x, y, th) of the first start cell's centre, heading 0 (right): where a
        trial starts (``mode='single_trial'``; the first start of the ``'time_fixed'`` cycle). Map poses
        of RatSLAM are relative to it."""
        return self.core.pose_of(self.core.starts[:1], np.zeros(1, dtype=np.int64))[0]

    def cell_index(self, row: int, col: int) -> int:
        return self.core.cell_index(row, col)

    def exploration_actions(self) -> list[int]:
        """The fixed exploration tour (every cell and passable move) used to pre-map the maze."""
        return self.core.exploration_actions()

    def exploration_order(self) -> list[int]:
        """Free-cell indices in first-visit order of the tour (the thesis's state numbers)."""
        return self.core.exploration_order()

    def set_rewarded(self, rewarded: bool) -> None:
        """Switch the goal reward on/off for every stream (unrewarded pre-exposure)."""
        self.core.cfg.rewarded = bool(rewarded)
