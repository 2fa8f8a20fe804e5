"""Statistics over simulations against hand-worked values: t intervals, the stabilisation trial, the
bootstrap interval and the Mann-Whitney U test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torchrl_ratslam.experiments.stats import (
    curve_summary,
    mann_whitney,
    stabilisation_ci,
    stabilisation_trial,
    summarize,
)


def test_summary_is_the_student_t_interval():
    s = summarize([1.0, 2.0, 3.0, 4.0])
    sd = math.sqrt(((1.5**2) * 2 + (0.5**2) * 2) / 3)  # sample sd, by hand: 1.2910
    assert s.mean == 2.5 and s.n == 4
    assert s.sem == pytest.approx(sd / 2, rel=1e-12)
    t = 3.182446305284263  # t_{0.975, 3} from tables
    assert s.ci_low == pytest.approx(2.5 - t * sd / 2, rel=1e-9)
    assert s.ci_high == pytest.approx(2.5 + t * sd / 2, rel=1e-9)
    one = summarize([7.0])
    assert one.mean == 7.0 and math.isnan(one.sem) and math.isnan(one.ci_low)


def test_curve_summary_per_trial():
    c = curve_summary([[10.0, 4.0, 1.0], [20.0, 6.0, 1.0]])
    assert c["mean"].tolist() == [15.0, 5.0, 1.0]
    assert c["sem"].tolist() == pytest.approx([5.0, 1.0, 0.0])  # sd(ddof=1) / sqrt(2)
    assert int(c["n"]) == 2


def test_stabilisation_trial_closed_form():
    # L_t = 10 + 90 * 0.5^t over 30 trials: plateau P = mean of the last 10 (~10), drop D = 100 - P; the
    # first t with 90 * 0.5^t <= (P - 10) + 0.1 * D, i.e. 0.5^t <= ~0.1, is t = 4 (0.5^3 = 0.125 > 0.1)
    t = np.arange(30)
    assert stabilisation_trial(10.0 + 90.0 * 0.5**t) == 4
    # a relapse late in the run moves the trial past it
    curve = 10.0 + 90.0 * 0.5**t
    curve[12] = 60.0
    assert stabilisation_trial(curve) == 13
    # a curve that ends out of the band has not stabilised within the run
    rising = np.r_[np.full(25, 100.0), np.full(5, 10.0)]
    rising[-1] = 80.0
    assert stabilisation_trial(rising, tail=5) == 30
    assert stabilisation_trial([5.0, 6.0, 7.0], tail=1) == 0  # no drop: stable from the start


def test_stabilisation_ci_brackets_the_spread_of_simulations():
    rng = np.random.default_rng(1)
    t = np.arange(40)
    fast = 10.0 + 90.0 * 0.5**t  # stabilises at trial 4
    slow = 10.0 + 90.0 * 0.8**t  # 0.8^t <= ~0.1: trial 11
    assert stabilisation_trial(fast) == 4 and stabilisation_trial(slow) == 11
    curves = np.stack([fast if rng.random() < 0.5 else slow for _ in range(30)])
    trial, lo, hi = stabilisation_ci(curves, seed=0)
    assert lo <= trial <= hi and 4 <= lo and hi <= 11
    assert hi > lo  # resampling the simulations moves the mean curve
    assert stabilisation_ci(curves, seed=0) == (trial, lo, hi)  # seeded


def test_mann_whitney_exact_small_samples():
    r = mann_whitney([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert r.statistic == 0.0 and r.n_a == 3 and r.n_b == 3
    assert r.p_value == pytest.approx(2 / 20)  # both extreme orderings of C(6, 3) = 20
    same = mann_whitney([1.0, 4.0, 5.0], [2.0, 3.0, 6.0])
    assert same.statistic == 4.0  # pairs a > b: 4>2, 4>3, 5>2, 5>3
    assert same.p_value == pytest.approx(1.0)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="values: expected a non-empty 1-D"):
        summarize([])
    with pytest.raises(ValueError, match="curves: expected finite"):
        curve_summary([[1.0, float("nan")]])
    with pytest.raises(ValueError, match="tail=0"):
        stabilisation_trial([3.0, 2.0], tail=0)
    with pytest.raises(ValueError, match="confidence=1.5"):
        summarize([1.0, 2.0], confidence=1.5)
