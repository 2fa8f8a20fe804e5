"""The progress bar's ETA for a batch of simulations that finish at different times.

A batched step costs roughly ``a + b * n`` seconds while ``n`` simulations run: ``a`` is the work done for the
whole batch whatever runs (env, policy, collector and Python overhead), ``b`` the work per running simulation
(RatSLAM, replay). Finished simulations cost little, so the batch speeds up as they finish, and the slowest
simulation decides when the run ends. tqdm's own ETA (remaining agent-steps / recent rate) ignores both: it is
too short while every simulation runs and the tail is still to come.

:class:`StepTimeModel` fits ``a`` and ``b`` online from the measured wall time of each batched step, by least
squares over windows of steps with exponential forgetting. Given each running simulation's remaining steps
``r_1 .. r_S``, the remaining time is the sum over the future batched steps ``t`` of ``a + b * n(t)`` with
``n(t) = #{s : r_s > t}``, which is exactly ``a * max(r) + b * sum(r)``.

Example:
    >>> model = StepTimeModel(window=1)
    >>> for n in (4, 4, 2, 2):                 # a batched step costs 1 s + 0.5 s per running simulation
    ...     model.add(1.0 + 0.5 * n, n)
    >>> [round(c, 6) for c in model.coefficients()]
    [1.0, 0.5]
    >>> round(model.remaining_seconds([3, 10]), 6)   # 10 batched steps at 1 s, 13 simulation-steps at 0.5 s
    16.5
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["StepTimeModel", "remaining_seconds"]


def remaining_seconds(a: float, b: float, remaining_steps: Sequence[int]) -> float:
    """Seconds left for simulations with ``remaining_steps`` steps each, at ``a + b * n`` seconds per batched
    step while ``n`` run: ``a * max + b * sum`` (0 when none is left).

    Example:
        >>> remaining_seconds(2.0, 1.0, [3, 5, 10])   # 10 batched steps: 2 * 10 + (3 + 5 + 10)
        38.0
    """
    r = [max(0, int(x)) for x in remaining_steps]
    if not r:
        return 0.0
    return float(a) * max(r) + float(b) * sum(r)


class StepTimeModel:
    """Online fit of the batched-step wall time ``dt = a + b * n`` (``n``: running simulations).

    Steps are grouped in windows of ``window`` steps; each window adds its mean ``(n, dt)`` to a weighted
    least-squares fit whose older windows are down-weighted by ``forget`` per window (so the fit follows a run
    whose steps grow slower as maps and networks grow). While ``n`` has not varied (every simulation still
    running) the fit cannot separate ``a`` from ``b``; the model is then proportional (``a = 0``,
    ``b = dt / n``, what an agent-step rate assumes). A fit with ``a < 0`` or ``b < 0`` falls back the same
    way (proportional, or all fixed cost).

    Args:
        window: batched steps per window (>= 1).
        forget: weight factor per window, in (0, 1].

    Example:
        >>> model = StepTimeModel(window=2)
        >>> for _ in range(4):
        ...     model.add(3.0, 6)             # n never varied: proportional, 0.5 s per simulation-step
        >>> model.coefficients()
        (0.0, 0.5)
    """

    def __init__(self, window: int = 50, forget: float = 0.995) -> None:
        if int(window) < 1:
            raise ValueError(f"window: expected an integer >= 1, got {window}")
        if not 0.0 < float(forget) <= 1.0:
            raise ValueError(f"forget: expected a value in (0, 1], got {forget}")
        self.window, self.forget = int(window), float(forget)
        self._n = self._dt = 0.0  # sums over the open window
        self._k = 0
        # weighted sums over closed windows: w, w n, w n^2, w dt, w n dt
        self._s = [0.0] * 5

    def add(self, dt: float, n: int) -> None:
        """One batched step that took ``dt`` seconds with ``n`` running simulations (``n = 0`` is ignored)."""
        if n <= 0 or not math.isfinite(dt) or dt < 0:
            return
        self._n += n
        self._dt += dt
        self._k += 1
        if self._k >= self.window:
            n_mean, dt_mean = self._n / self._k, self._dt / self._k
            s = [x * self.forget for x in self._s]
            s[0] += 1.0
            s[1] += n_mean
            s[2] += n_mean * n_mean
            s[3] += dt_mean
            s[4] += n_mean * dt_mean
            self._s = s
            self._n = self._dt = 0.0
            self._k = 0

    def coefficients(self) -> tuple[float, float] | None:
        """``(a, b)`` in seconds, or ``None`` before the first full window."""
        w, wn, wnn, wdt, wndt = self._s
        if w <= 0.0:
            return None
        n_mean, dt_mean = wn / w, wdt / w
        var = wnn / w - n_mean * n_mean
        if var > 0.25:  # n varied by about a simulation or more: both terms are identified
            b = (wndt / w - n_mean * dt_mean) / var
            a = dt_mean - b * n_mean
            if a >= 0.0 and b >= 0.0:
                return a, b
            if b < 0.0:
                return dt_mean, 0.0
        return 0.0, dt_mean / n_mean

    def remaining_seconds(self, remaining_steps: Sequence[int]) -> float | None:
        """:func:`remaining_seconds` with the fitted coefficients (``None`` before the first window)."""
        c = self.coefficients()
        return None if c is None else remaining_seconds(c[0], c[1], remaining_steps)
