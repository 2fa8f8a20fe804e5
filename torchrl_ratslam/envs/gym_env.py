"""Gymnasium maze environment (one stream) on top of :class:`MazeCore`.

Example::

    >>> env = MazeEnv(layout="blodgett", frames_per_step=2)
    >>> obs, info = env.reset(seed=0)
    >>> sorted(obs), obs["pixels"].shape, info["true_cell"]
    (['dt', 'odometry', 'pixels', 'ranges'], (2, 64, 256), 17)
    >>> obs, r, term, trunc, info = env.step(0)
    >>> round(float(r), 2), info["blocked"]
    (-0.05, False)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .maze import MazeConfig, MazeCore, MazeFacts, check_seed

__all__ = ["MazeEnv", "observation_space"]


def observation_space(core: MazeCore) -> spaces.Dict:
    f, h, w = core.cfg.frames_per_step, core.cfg.height, core.cfg.width
    return spaces.Dict(
        {
            "pixels": spaces.Box(
                0, 255, (1 if core.cfg.render_frames == "last" else f, h, w), dtype=np.uint8
            ),
            "odometry": spaces.Box(-np.inf, np.inf, (f, 2), dtype=np.float32),
            "dt": spaces.Box(0.0, np.inf, (f,), dtype=np.float32),
            "ranges": spaces.Box(0.0, core.max_range, (4,), dtype=np.float32),
        }
    )


class MazeEnv(MazeFacts, gym.Env):
    """Discrete(4) maze with panoramic frames, odometry and range sensors (see :class:`MazeConfig`).

    Ground truth (``true_cell``, ``true_pose``, ``blocked``) is only in ``info``. ``render()`` returns the
    last panoramic frame as an RGB array.

    Example::

        >>> env = MazeEnv(layout="tolman", frames_per_step=1, mode="time_fixed", start_cells=[0, 5])
        >>> [env.reset()[1]["true_cell"] for _ in range(3)]
        [0, 5, 0]
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.config = MazeConfig.from_kwargs(**kwargs)
        self.core = MazeCore(self.config, batch_size=1)
        self.action_space = spaces.Discrete(4)
        self.observation_space = observation_space(self.core)
        self._obs: dict[str, np.ndarray] | None = None

    def ground_truth(self) -> dict[str, Any]:
        """true_cell (int), true_pose (3,) and blocked (bool) of the current state (evaluation only)."""
        gt = self.core.ground_truth()
        return {
            "true_cell": int(gt["true_cell"][0]),
            "true_pose": gt["true_pose"][0].copy(),
            "blocked": bool(gt["blocked"][0]),
        }

    def ranges(self) -> np.ndarray:
        """(4,) noiseless ranges at the current cell."""
        return self.core.range_table[self.core.cell[0]].astype(np.float32)

    # gymnasium API --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """gymnasium reset; ``options={"start_cell": i}`` starts at free cell ``i`` (checked like
        ``MazeConfig.start_cells``); other option keys raise ``ValueError``."""
        check_seed("seed", seed)
        if options is not None and (not isinstance(options, dict) or set(options) - {"start_cell"}):
            raise ValueError(f"options = {options!r}: expected None or a dict with the key 'start_cell'")
        start = None if options is None else options.get("start_cell")
        if start is not None:
            self.core.check_start_cell(start)  # refuse before the seed or the state changes
        super().reset(seed=seed)
        if seed is not None:
            self.core.rng = np.random.default_rng(seed)
            self.core.start_ptr[:] = 0
        obs = self.core.reset(start_cell=start)
        self._obs = {k: v[0] for k, v in obs.items()}
        return self._obs, self.ground_truth()

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        expected = "an integer in 0..3 (0 right, 1 up, 2 left, 3 down)"
        if action is None:
            raise ValueError(f"action = None: missing; expected {expected}")
        a = np.asarray(action)
        if a.shape not in ((), (1,)):
            raise ValueError(f"action: expected {expected} (a scalar), got shape {a.shape}")
        if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"action = {action!r}: expected {expected}, got dtype {a.dtype}")
        if not 0 <= int(a.reshape(-1)[0]) <= 3:
            raise ValueError(f"action = {action!r}: expected {expected}")
        out = self.core.step(a.reshape(1))
        self._obs = {k: out[k][0] for k in ("pixels", "odometry", "dt", "ranges")}
        return (
            self._obs,
            float(out["reward"][0]),
            bool(out["terminated"][0]),
            bool(out["truncated"][0]),
            self.ground_truth(),
        )

    def render(self):
        if self._obs is None:
            return None
        frame = self._obs["pixels"][-1]
        return np.repeat(frame[..., None], 3, axis=2)
