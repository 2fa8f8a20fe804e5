"""Statistics over simulations: mean, SEM and 95 % confidence intervals, the trial at which a latency
curve stabilises, and the Mann-Whitney U test between two conditions.

Every reported number of an experiment is a statistic over its simulations (30, as in the thesis), so a
headline does not hang on one stream's float rounding.

**When a curve stabilises** (one definition, used everywhere): take the mean escape latency per trial
over the simulations, ``L_0 .. L_{T-1}``, its plateau ``P`` (the mean of the last ``tail`` trials,
default 10) and the drop ``D = max(L_0 - P, 0)``. The curve has stabilised at the first trial ``t`` from
which every later mean stays within ``P + band * D`` (default ``band`` 0.1: 90 % of the drop is done and
never undone). A curve that never drops (``D = 0``) is stable from trial 0. The confidence interval of
that trial comes from a seeded bootstrap over simulations.

Example:
    >>> import numpy as np
    >>> s = summarize([1.0, 2.0, 3.0, 4.0])
    >>> round(s.mean, 3), round(s.sem, 3), s.n
    (2.5, 0.645, 4)
    >>> stabilisation_trial(np.array([100.0, 40.0, 12.0, 10.0, 11.0, 10.0]), tail=3)
    2
    >>> round(mann_whitney([1, 2, 3], [4, 5, 6]).p_value, 3)
    0.1
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import stats as sps

__all__ = [
    "Summary",
    "TestResult",
    "curve_summary",
    "mann_whitney",
    "stabilisation_ci",
    "stabilisation_trial",
    "summarize",
]


class Summary(NamedTuple):
    """Mean, standard error of the mean and the two-sided 95 % Student-t confidence interval of ``n``
    values (``sem`` and the interval are NaN for ``n = 1``)."""

    mean: float
    sem: float
    ci_low: float
    ci_high: float
    n: int


class TestResult(NamedTuple):
    """A two-sided test of two samples: the statistic, its p-value, and the sample sizes."""

    statistic: float
    p_value: float
    n_a: int
    n_b: int


def _values(name: str, x, ndim: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != ndim or a.size == 0:
        raise ValueError(f"{name}: expected a non-empty {ndim}-D array of numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite numbers, got NaN or inf")
    return a


def summarize(values, confidence: float = 0.95) -> Summary:
    """:class:`Summary` of one value per simulation (``(n,)``): mean, SEM (sample standard deviation /
    sqrt(n)) and the Student-t interval ``mean +- t_{(1+c)/2, n-1} * SEM``.

    Example:
        >>> summarize([2.0, 2.0, 2.0]).ci_high
        2.0
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence!r}: expected a number in (0, 1)")
    x = _values("values", values, 1)
    n = x.size
    mean = float(x.mean())
    if n == 1:
        return Summary(mean, math.nan, math.nan, math.nan, 1)
    sem = float(x.std(ddof=1) / math.sqrt(n))
    half = float(sps.t.ppf(0.5 + confidence / 2, n - 1)) * sem
    return Summary(mean, sem, mean - half, mean + half, n)


def curve_summary(curves, confidence: float = 0.95) -> dict[str, np.ndarray]:
    """Per-trial statistics of ``curves (n_simulations, n_trials)``: ``mean``, ``sem``, ``ci_low``,
    ``ci_high`` (each ``(n_trials,)``) and ``n``.

    Example:
        >>> curve_summary([[10.0, 4.0], [20.0, 6.0]])["mean"].tolist()
        [15.0, 5.0]
    """
    c = _values("curves", curves, 2)
    cols = [summarize(c[:, t], confidence) for t in range(c.shape[1])]
    out = {k: np.array([getattr(s, k) for s in cols]) for k in ("mean", "sem", "ci_low", "ci_high")}
    out["n"] = np.array(c.shape[0])
    return out


def stabilisation_trial(mean_curve, tail: int = 10, band: float = 0.1) -> int:
    """The trial (0-based) at which a mean latency curve ``(n_trials,)`` stabilises (module docstring);
    ``n_trials`` when its last trial is still out of the band (not stable within the run).

    Example:
        >>> stabilisation_trial([50.0, 50.0, 50.0], tail=1)  # never dropped: stable from the start
        0
    """
    m = _values("mean_curve", mean_curve, 1)
    if not (isinstance(tail, int) and not isinstance(tail, bool) and 1 <= tail <= m.size):
        raise ValueError(f"tail={tail!r}: expected an integer in [1, {m.size}] (trials of the plateau)")
    if not 0.0 <= band < 1.0:
        raise ValueError(f"band={band!r}: expected a number in [0, 1)")
    plateau = float(m[-tail:].mean())
    drop = max(float(m[0]) - plateau, 0.0)
    if drop == 0.0:
        return 0
    ok = m <= plateau + band * drop
    later_all_ok = np.flip(np.logical_and.accumulate(np.flip(ok)))  # ok from t to the end
    if not later_all_ok[-1]:
        return int(m.size)  # the last trial is out of the band: not stable within the run
    return int(np.argmax(later_all_ok))


def stabilisation_ci(
    curves, tail: int = 10, band: float = 0.1, confidence: float = 0.95, resamples: int = 2000, seed: int = 0
) -> tuple[int, float, float]:
    """The stabilisation trial of the mean of ``curves (n_simulations, n_trials)`` and its percentile
    bootstrap interval over simulations (``resamples`` draws with replacement, ``numpy`` generator
    ``seed``): ``(trial, ci_low, ci_high)``.

    Example:
        >>> import numpy as np
        >>> curve = 10.0 + 90.0 * 0.5 ** np.arange(20)
        >>> stabilisation_ci(np.tile(curve, (5, 1)))  # identical simulations: no spread
        (4, 4.0, 4.0)
    """
    c = _values("curves", curves, 2)
    trial = stabilisation_trial(c.mean(axis=0), tail, band)
    rng = np.random.default_rng(seed)
    n = c.shape[0]
    idx = rng.integers(0, n, size=(int(resamples), n))
    boot = np.array([stabilisation_trial(c[i].mean(axis=0), tail, band) for i in idx], dtype=np.float64)
    lo, hi = np.quantile(boot, [(1 - confidence) / 2, (1 + confidence) / 2])
    return trial, float(lo), float(hi)


def mann_whitney(a, b) -> TestResult:
    """Two-sided Mann-Whitney U test of two samples (e.g. each simulation's mean latency over the
    rewarded trials, latent against direct). ``statistic`` is U of ``a``; the p-value is exact for small
    samples without ties and asymptotic otherwise (scipy's ``method="auto"``).

    Example:
        >>> mann_whitney([1.0, 2.0], [3.0, 4.0]).statistic
        0.0
    """
    x, y = _values("a", a, 1), _values("b", b, 1)
    res = sps.mannwhitneyu(x, y, alternative="two-sided", method="auto")
    return TestResult(float(res.statistic), float(res.pvalue), int(x.size), int(y.size))
