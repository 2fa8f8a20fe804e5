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

import numbers
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from torchrl_ratslam.config_fields import check_field, check_fields, choice_field, config_field

from .exploration import exploration_actions, exploration_order
from .layouts import ACTION_DELTAS, LAYOUTS, GridLayout, LayoutError
from .noise import SensorNoise
from .renderer import PanoramaRenderer
from .run_state import RunState
from .world import World

__all__ = ["MazeCells", "MazeConfig", "MazeCore", "MazeOptionError", "TURN_ANGLES"]

#: signed shortest turn for (target - current) heading index mod 4; 180 degrees turns go +pi
TURN_ANGLES = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2])
_MODES = ("single_trial", "time_fixed")


class MazeOptionError(ValueError, TypeError):
    """An unknown maze option was passed (a ValueError; also a TypeError like any bad keyword argument)."""


_field = config_field  # the package's one declaration style (torchrl_ratslam.config_fields)
_choice = choice_field

#: SensorNoise fields as MazeConfig.noise checks them (each a finite number >= 0)
_NOISE_DOCS = {
    "image_std": "image noise std (grey levels)",
    "range_std": "range noise std (metres)",
    "vtrans_std": "vtrans noise std (m/s)",
    "vrot_std": "vrot noise std (rad/s)",
}
_CELLS_TEXT = "a non-empty list of cells, each a free-cell index or a [row, col] pair"


class MazeCells(NamedTuple):
    """A config's maze: the parsed layout, start and goal cells as (k,) / (g,) free-cell indices."""

    layout: GridLayout
    starts: np.ndarray
    goals: np.ndarray


def _check_noise(value) -> SensorNoise:
    """``MazeConfig.noise`` as a :class:`SensorNoise`: known keys only, each a finite number >= 0."""
    names = tuple(_NOISE_DOCS)
    if isinstance(value, SensorNoise):
        items = {n: getattr(value, n) for n in names}
    elif isinstance(value, Mapping):
        items = dict(value)
        unknown = [k for k in items if k not in names]
        if unknown:
            raise ValueError(
                f"MazeConfig.noise: unknown key(s) {', '.join(map(repr, unknown))}; "
                f"expected some of {list(names)}"
            )
    else:
        raise ValueError(
            f"MazeConfig.noise = {value!r}: expected a SensorNoise or a dict with keys from {list(names)}"
        )
    for name, v in items.items():
        meta = config_field(0.0, _NOISE_DOCS[name], lo=0.0).metadata
        check_field("MazeConfig.noise", name, "float", meta, v, coerce=False)
    return value if isinstance(value, SensorNoise) else SensorNoise(**items)


def _layout_shown(layout: str) -> str:
    """How messages show ``MazeConfig.layout``: a name or short text as is, a longer layout by its size."""
    if "\n" not in layout and len(layout) <= 40:
        return repr(layout)
    return f"<ASCII layout of {layout.count(chr(10)) + 1} lines>"


def _parse_layout(cfg: MazeConfig) -> GridLayout:
    """The config's layout (a name in LAYOUTS or ASCII text); a LayoutError names ``MazeConfig.layout``."""
    text = LAYOUTS.get(cfg.layout, cfg.layout)
    try:
        return GridLayout.parse(
            text, require_goal=cfg.goal_cells is None, require_start=cfg.start_cells is None, doors=None
        )
    except LayoutError as e:
        name_like = cfg.layout not in LAYOUTS and "\n" not in cfg.layout
        hint = f"not a layout name {sorted(LAYOUTS)}, and as an ASCII layout: " if name_like else ""
        raise LayoutError(f"MazeConfig.layout = {_layout_shown(cfg.layout)}: {hint}{e}") from None


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def check_seed(name: str, seed) -> int | None:
    """``seed`` for ``numpy.random.default_rng``: None or an integer >= 0 (not a bool or a float)."""
    if seed is not None and not (_is_int(seed) and seed >= 0):
        raise ValueError(f"{name} = {seed!r}: expected null or an integer >= 0")
    return None if seed is None else int(seed)


def _cell_index(name: str, i: int, v, lay: GridLayout) -> int:
    """Element ``i`` of ``MazeConfig.<name>``: a free-cell index or a [row, col] pair, as an index."""
    where = f"MazeConfig.{name}[{i}] = {v!r}"
    n = lay.num_free_cells
    if _is_int(v):
        if not 0 <= int(v) < n:
            raise ValueError(f"{where}: expected a free-cell index in [0, {n}) or a [row, col] pair")
        return int(v)
    pair = isinstance(v, (Sequence, np.ndarray)) and not isinstance(v, (str, bytes)) and len(v) == 2
    if not (pair and _is_int(v[0]) and _is_int(v[1])):
        raise ValueError(f"{where}: expected a free-cell index (an integer) or a [row, col] pair of integers")
    r, c = int(v[0]), int(v[1])
    rows, cols = lay.shape
    if not (0 <= r < rows and 0 <= c < cols):
        raise ValueError(f"{where}: (row {r}, col {c}) lies outside the {rows} x {cols} grid")
    if lay.wall[r, c]:
        raise ValueError(f"{where}: (row {r}, col {c}) is a wall, not a free cell")
    return int(lay.cell_index_grid()[r, c])


def _cell_list(name: str, value, default: np.ndarray, lay: GridLayout) -> np.ndarray:
    """``MazeConfig.start_cells`` / ``goal_cells`` as (k,) free-cell indices (``default`` for None)."""
    if value is None:
        return np.asarray(default, dtype=np.int64)
    listlike = isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, (str, bytes))
    if not listlike or len(value) == 0:
        raise ValueError(f"MazeConfig.{name} = {value!r}: expected null or {_CELLS_TEXT}")
    return np.array([_cell_index(name, i, v, lay) for i, v in enumerate(value)], dtype=np.int64)


@dataclass
class MazeConfig:
    """Maze environment configuration: every field is documented (``metadata["doc"]`` of its dataclass
    field) and checked on construction; a bad value raises ``ValueError`` naming the field and what it
    expects (types are strict: ``"true"`` or ``1`` is not a bool, ``2.0`` not an integer, NaN not a number).

    Steps: a step into a goal cell earns ``goal_reward``, every other step ``step_reward``. Modes:
    ``'single_trial'`` (goal terminal, fixed start ``start_cells[0]``) or ``'time_fixed'`` (goal not
    terminal, the starts cycle). ``start_cells`` / ``goal_cells`` hold free-cell indices (row-major order
    of the free cells, see :class:`~torchrl_ratslam.envs.layouts.GridLayout`) or ``[row, col]`` pairs;
    every goal must be reachable from every start with the doors the config chooses (``doors``; in
    ``'single_trial'`` a goal ends the trial, so a path through another goal does not count), and no start
    may be a goal (:meth:`cells`). A layout's one-way door that can never be passed is refused.

    Example:
        >>> MazeConfig(layout="blodgett").max_steps
        1000
        >>> MazeConfig(layout="blodgett", start_cells=[[1, 5]]).cells().starts.tolist()  # (row, col) -> index
        [0]
        >>> MazeConfig(frames_per_step=0)
        Traceback (most recent call last):
        ...
        ValueError: MazeConfig.frames_per_step = 0: expected an integer >= 1 (frames per step: ...)
        >>> MazeConfig(layout="blodgett", doors=True, start_cells=[3], goal_cells=[0])
        Traceback (most recent call last):
        ...
        torchrl_ratslam.envs.layouts.LayoutError: MazeConfig: goal cell 0 (row 1, col 5) is unreachable ...
    """

    layout: str = _field(
        "tolman", "a name in LAYOUTS ('tolman', 'blodgett', 'open_field') or an ASCII layout"
    )
    doors: bool = _field(False, "switch the layout's one-way doors on")
    cell_size: float = _field(1.0, "metres per cell", lo=0.0, lo_open=True)
    frames_per_step: int = _field(8, "frames per step: the first F // 2 turn, the rest drive", lo=1)
    render_frames: str = _choice(
        "all",
        "which frames of a step are rendered: 'all' (pixels (B, F, H, W)) or 'last' (pixels (B, 1, H, W), "
        "the view after the move; odometry and dt keep their F frames). A RatSLAMTransform with "
        "view_frames='last' and the env's odometry matches only the last frame, so its results are the "
        "same either way (image noise draws the same numbers) and 'last' saves rendering F - 1 frames",
        ("all", "last"),
    )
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
    start_cells: list[int | list[int]] | None = _field(
        None, "starts: free-cell indices or [row, col] pairs, may repeat (None: the layout's 'S' cells)"
    )
    goal_cells: list[int | list[int]] | None = _field(
        None, "goals: free-cell indices or [row, col] pairs, each once (None: the layout's 'G' cells)"
    )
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
        self.check()

    def check(self) -> MazeCells:
        """Check every field (again: :class:`MazeCore` calls this, so a field assigned after construction
        is checked too) and return the maze's :class:`MazeCells`; raises ``ValueError`` naming the field."""
        if not isinstance(self.layout, str):
            raise ValueError(
                f"MazeConfig.layout = {self.layout!r}: expected a layout name {sorted(LAYOUTS)} or an ASCII "
                "layout string"
            )
        check_fields(self, "MazeConfig", coerce=False)
        self.noise = _check_noise(self.noise)
        return self.cells()

    def cells(self) -> MazeCells:
        """The parsed layout and the start / goal cells as free-cell indices, checked: cells inside the
        grid and free, goals distinct, no start a goal, every goal reachable from every start with the
        doors in force (``doors``; in ``'single_trial'`` goals are terminal)."""
        lay = _parse_layout(self)
        starts = _cell_list("start_cells", self.start_cells, lay.start_cells, lay)
        goals = _cell_list("goal_cells", self.goal_cells, lay.goal_cells, lay)
        repeated = sorted({int(g) for g in goals if np.count_nonzero(goals == g) > 1})
        if repeated:
            raise ValueError(
                f"MazeConfig.goal_cells = {self.goal_cells!r}: expected each goal once, got "
                f"{', '.join(lay.cell_text(g) for g in repeated)} more than once"
            )
        both = sorted(set(starts.tolist()) & set(goals.tolist()))
        if both:
            raise ValueError(
                f"MazeConfig.start_cells / goal_cells: start cell(s) {', '.join(map(lay.cell_text, both))} "
                "also goal cell(s); expected starts that are not goals"
            )
        try:
            lay.check_connected(starts, goals, doors=self.doors, goals_terminal=self.mode == "single_trial")
        except LayoutError as e:
            which = [k for k in ("start_cells", "goal_cells") if getattr(self, k) is not None]
            raise LayoutError(f"MazeConfig: {e}; check {', '.join([*which, 'doors', 'layout'])}") from None
        return MazeCells(lay, starts, goals)

    @classmethod
    def from_kwargs(cls, **kwargs) -> MazeConfig:
        """Build from keyword arguments; an unknown one raises :class:`MazeOptionError` naming it."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise MazeOptionError(
                f"unexpected keyword argument {unknown[0]!r} (unknown maze option(s) {unknown}; "
                f"known: {sorted(names)})"
            )
        return cls(**kwargs)

    @classmethod
    def from_dict(cls, options: Mapping) -> MazeConfig:
        """Build from a mapping of field values (a hydra ``env`` group without its ``make_maze_env`` keys),
        strictly: unknown keys raise :class:`MazeOptionError`, bad values ``ValueError`` naming the field.

        Example:
            >>> MazeConfig.from_dict({"layout": "blodgett", "rewarded": False}).rewarded
            False
        """
        if not isinstance(options, Mapping):
            raise ValueError(f"MazeConfig.from_dict: expected a mapping of maze options, got {options!r}")
        bad = [k for k in options if not isinstance(k, str)]
        if bad:
            raise MazeOptionError(f"MazeConfig.from_dict: option names must be strings, got {bad}")
        return cls.from_kwargs(**dict(options))


class MazeCore(RunState):
    """B independent maze streams advanced together (see module docstring).

    Attributes:
        layout, world, renderer; free_cells (n, 2); centers (n, 2) metres (the envs' ``cell_centres``);
        next_cell / passable (n, 4); range_table (n, 4); state arrays cell (B,), heading (B,) index 0..3,
        steps (B,), start_ptr (B,). ``run_state()`` / ``load_run_state()`` copy and restore the state
        arrays, the last observation and the noise generator (what an exact resume needs, see
        :class:`~torchrl_ratslam.envs.run_state.RunState`; the render cache is a cache, not state).
    """

    RUN_STATE = (
        "rng", "cell", "heading", "steps", "start_ptr", "last_obs", "last_blocked",
        "rewarded", "time_fixed", "schedule", "pre_starts",
    )  # fmt: skip

    def load_run_state(self, state: dict) -> None:
        """:meth:`RunState.load_run_state`, also for a run saved while the maze rendered all ``F`` frames
        of a move (before ``render_frames="last"`` became the default): its saved last panoramas
        ``(B, F, H, W)`` keep their last frame, the one ``"last"`` renders (the same pixels, noise
        included), so such a run resumes and continues exactly."""
        obs = state.get("last_obs") if isinstance(state, dict) else None
        pix = obs.get("pixels") if isinstance(obs, dict) else None
        cur = (self.last_obs or {}).get("pixels")
        if (
            pix is not None and cur is not None and self.cfg.render_frames == "last" and pix.ndim == 4
            and cur.shape[1] == 1 and pix.shape[1] == self.cfg.frames_per_step and pix.shape[1] > 1
            and tuple(pix.shape[2:]) == tuple(cur.shape[2:])
        ):  # fmt: skip
            state = dict(state, last_obs=dict(obs, pixels=pix[:, -1:]))
        super().load_run_state(state)

    def __init__(self, config: MazeConfig, batch_size: int = 1, rng_seed: int | None = None) -> None:
        if not isinstance(config, MazeConfig):
            raise TypeError(f"config: expected a MazeConfig, got {type(config).__name__}")
        if not (_is_int(batch_size) and batch_size >= 1):
            raise ValueError(f"batch_size = {batch_size!r}: expected an integer >= 1")
        check_seed("rng_seed", rng_seed)
        self.cfg = cfg = config
        self.layout, self.starts, self.goals = cfg.check()
        n = self.layout.num_free_cells
        batch_size = int(batch_size)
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
        # per-stream task switches (from the config; a trial schedule changes them per stream)
        self.rewarded = np.full(batch_size, bool(cfg.rewarded))
        self.time_fixed = np.full(batch_size, cfg.mode == "time_fixed")
        #: per-stream trial schedule (:meth:`set_schedule`): unrewarded trials, pre-exposure time-fixed
        #: (0/1), trials started so far; all -1 while no schedule is set
        self.schedule = np.full((batch_size, 3), -1, dtype=np.int64)
        self.pre_starts = self.starts.copy()  # the time-fixed cycle (a schedule may give its own)

    # ------------------------------------------------------------------ static maze facts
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
        """``actions`` as (B,) int64, or ``ValueError`` naming them and the expected shape and range (no
        state changes): integers (not floats, bools or strings) in 0..3, shape (B,)."""
        expected = f"integer actions in 0..3 (0 right, 1 up, 2 left, 3 down) of shape ({self.batch_size},)"
        if actions is None:
            raise ValueError(f"actions = None: missing; expected {expected}")
        a = np.asarray(actions)
        if a.shape != (self.batch_size,):
            raise ValueError(f"actions: expected {expected}, got shape {a.shape}")
        if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"actions = {a.tolist()}: expected {expected}, got dtype {a.dtype}")
        if np.any((a < 0) | (a > 3)):
            raise ValueError(f"actions = {a.tolist()}: expected {expected}")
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
        if cfg.render_frames == "last":  # the noise of all F frames is drawn, the last frame's applied
            pix = self.render(poses[:, -1]).reshape(b, 1, cfg.height, cfg.width)
            pix = cfg.noise.image(pix, self.rng, draw_shape=(b, f, cfg.height, cfg.width))
        else:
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

    def _reset_mask(self, mask) -> np.ndarray:
        m = np.asarray(mask)
        if m.dtype != np.bool_ or m.size != self.batch_size:
            raise ValueError(f"mask: expected {self.batch_size} bools, got {m.dtype} of shape {m.shape}")
        return m.reshape(self.batch_size)

    def check_start_cell(self, cell) -> int:
        """A reset's ``start_cell``: held to the rules of ``MazeConfig.start_cells`` (a free-cell index
        that is not a goal and reaches every goal with the doors in force)."""
        n = self.num_free_cells
        if not (_is_int(cell) and 0 <= int(cell) < n):
            raise ValueError(f"start_cell = {cell!r}: expected a free-cell index (an integer) in [0, {n})")
        cell = int(cell)
        if self.is_goal[cell]:
            raise ValueError(f"start_cell = {cell}: cell {self.layout.cell_text(cell)} is a goal cell")
        try:
            self.layout.check_connected(
                [cell], self.goals, doors=self.cfg.doors, goals_terminal=self.cfg.mode == "single_trial"
            )
        except LayoutError as e:
            raise ValueError(f"start_cell = {cell}: {e}") from None
        return cell

    def reset(self, mask: np.ndarray | None = None, start_cell: int | None = None) -> dict[str, np.ndarray]:
        """Reset streams where ``mask`` (B,) bool is True (all by default), at their starts or at
        ``start_cell`` (a free-cell index, checked like ``MazeConfig.start_cells``)."""
        b = self.batch_size
        mask = np.ones(b, dtype=bool) if mask is None else self._reset_mask(mask)
        idx = np.flatnonzero(mask)
        self._advance_schedule(idx)
        if start_cell is not None:
            start = np.full(b, self.check_start_cell(start_cell))
        else:
            cycle = self.pre_starts if self.schedule[0, 0] >= 0 else self.starts
            start = np.where(self.time_fixed, cycle[self.start_ptr % len(cycle)], self.starts[0])
            cycling = idx[self.time_fixed[idx]]
            self.start_ptr[cycling] += 1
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
        reward = np.where(at_goal & self.rewarded, self.cfg.goal_reward, self.cfg.step_reward)
        terminated = at_goal & ~self.time_fixed
        truncated = (self.steps >= self.cfg.max_steps) & ~terminated
        out = {k: v.copy() for k, v in obs.items()}
        out.update(reward=reward, terminated=terminated, truncated=truncated, blocked=mo["blocked"])
        return out

    def set_schedule(self, unrewarded_trials, pre_mode: str = "single_trial", pre_starts=None) -> None:
        """A per-stream latent-learning schedule: stream ``b``'s first ``unrewarded_trials[b]`` trials
        (counted from the next reset on) are unrewarded pre-exposure in ``pre_mode`` (one for all streams,
        or one per stream: ``'single_trial'`` or ``'time_fixed'``: starts cycle through ``pre_starts``,
        free-cell indices that may include the goal, default ``start_cells``; the goal is not terminal),
        every later trial
        is rewarded single-trial from ``start_cells[0]``. The switch is made by the reset that starts a
        trial, so the trial a stream is in never changes its task. ``unrewarded_trials``: one integer
        >= 0 per stream (or one for all). Everything is checked first."""
        b, n = self.batch_size, self.num_free_cells
        starts = self.starts if pre_starts is None else np.asarray(pre_starts)
        if (
            starts.ndim != 1 or not len(starts) or not np.issubdtype(starts.dtype, np.integer)
            or (starts < 0).any() or (starts >= n).any()
        ):  # fmt: skip
            raise ValueError(
                f"set_schedule: pre_starts = {np.asarray(pre_starts).tolist()!r}: expected free-cell "
                f"indices in [0, {n})"
            )
        modes = [pre_mode] * b if isinstance(pre_mode, str) else list(pre_mode)
        if len(modes) != b or any(m not in _MODES for m in modes):
            raise ValueError(
                f"set_schedule: pre_mode = {pre_mode!r}: expected one of {list(_MODES)} (or one per stream)"
            )
        u = np.asarray(unrewarded_trials)
        if u.ndim == 0:
            u = np.full(b, u)
        if u.shape != (b,) or not np.issubdtype(u.dtype, np.integer) or (u < 0).any():
            raise ValueError(
                f"set_schedule: unrewarded_trials = {np.asarray(unrewarded_trials).tolist()!r}: expected "
                f"{b} integers >= 0 (one per stream)"
            )
        self.schedule[:, 0] = u
        self.schedule[:, 1] = [int(m == "time_fixed") for m in modes]
        self.schedule[:, 2] = 0
        self.start_ptr[:] = 0
        self.pre_starts = starts.astype(np.int64).copy()

    def _advance_schedule(self, idx: np.ndarray) -> None:
        """A reset of streams ``idx`` starts their next scheduled trial: set its reward and mode."""
        if self.schedule[0, 0] < 0 or not len(idx):
            return
        sched = self.schedule[idx]
        pre = sched[:, 2] < sched[:, 0]
        self.rewarded[idx] = ~pre
        self.time_fixed[idx] = pre & (sched[:, 1] == 1)
        self.schedule[idx, 2] += 1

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

    #: How :class:`~torchrl_ratslam.transforms.RatSLAMTransform` reads ``pixels``: ``F`` grey frames per
    #: step (so ``frames_per_step`` 3 or 4 is not mistaken for RGB or RGBA channels).
    pixel_layouts = {"pixels": "FHW"}

    @property
    def ratslam_preset(self) -> str | None:
        """The RatSLAM preset for these images that :class:`~torchrl_ratslam.transforms.RatSLAMTransform`
        takes when it is given none: ``"maze"`` (tuned to these renders) for 360-degree panoramas, else
        ``None`` (its ``auto`` preset, sized from the frames)."""
        return "maze" if self.core.cfg.fov_deg == 360.0 else None

    def run_state(self) -> dict:
        """The streams' positions, step counters, last observation and noise generator (for checkpoints)."""
        return self.core.run_state()

    def load_run_state(self, state: dict) -> None:
        """Restore :meth:`run_state` (checked first: a mismatch changes nothing)."""
        self.core.load_run_state(state)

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
        """Switch the goal reward on/off for every stream (unrewarded pre-exposure); ``rewarded`` must
        be a bool (``"false"`` or ``0`` raise ``ValueError``)."""
        if not isinstance(rewarded, bool):
            raise ValueError(f"set_rewarded: rewarded = {rewarded!r}: expected a bool (True or False)")
        self.core.cfg.rewarded = rewarded
        self.core.rewarded[:] = rewarded

    def set_schedule(self, unrewarded_trials, pre_mode: str = "single_trial", pre_starts=None) -> None:
        """Per-stream unrewarded pre-exposure, then rewarded trials (see :meth:`MazeCore.set_schedule`).

        Example:
            >>> from torchrl_ratslam.envs import BatchedMazeEnv
            >>> env = BatchedMazeEnv(batch_size=2, layout="blodgett", frames_per_step=1)
            >>> env.set_schedule([1, 0])               # stream 0: one unrewarded trial first
            >>> _ = env.reset()
            >>> env.core.rewarded.tolist()
            [False, True]
        """
        self.core.set_schedule(unrewarded_trials, pre_mode, pre_starts)
