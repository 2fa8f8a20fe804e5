"""The progress bar's ETA: the batched-step time model a + b * n and the remaining time of a batch whose
simulations finish at different times (closed form checked against stepping the batch one step at a time)."""

from __future__ import annotations

import random

import pytest

from torchrl_ratslam.agents import EpsilonGreedy, TabularSR
from torchrl_ratslam.envs import GraphEnv
from torchrl_ratslam.experiments.eta import StepTimeModel, remaining_seconds
from torchrl_ratslam.experiments.training import TrainingLoop


def _stepped(a: float, b: float, remaining: list[int]) -> float:
    """Seconds to run the batch to the end, one batched step at a time."""
    left, total = list(remaining), 0.0
    while any(r > 0 for r in left):
        n = sum(r > 0 for r in left)
        total += a + b * n
        left = [r - 1 if r > 0 else 0 for r in left]
    return total


def test_remaining_seconds_equals_stepping_the_batch():
    rng = random.Random(0)
    for _ in range(50):
        remaining = [rng.randrange(0, 40) for _ in range(rng.randrange(1, 8))]
        a, b = rng.uniform(0, 3), rng.uniform(0, 2)
        assert remaining_seconds(a, b, remaining) == pytest.approx(_stepped(a, b, remaining))
    assert remaining_seconds(1.0, 1.0, []) == 0.0 and remaining_seconds(1.0, 1.0, [0, -3]) == 0.0


def test_fit_recovers_fixed_and_per_simulation_cost():
    """Noise-free steps while simulations finish one by one: a and b exactly; with 10 % noise, close."""
    model = StepTimeModel(window=10)
    for n in range(12, 0, -1):
        for _ in range(30):
            model.add(0.008 + 0.0005 * n, n)
    a, b = model.coefficients()
    assert a == pytest.approx(0.008, rel=1e-9) and b == pytest.approx(0.0005, rel=1e-9)
    noisy, rng = StepTimeModel(window=10), random.Random(1)
    for n in range(12, 0, -1):
        for _ in range(100):
            noisy.add((0.008 + 0.0005 * n) * rng.uniform(0.9, 1.1), n)
    a, b = noisy.coefficients()
    assert a == pytest.approx(0.008, rel=0.05) and b == pytest.approx(0.0005, rel=0.1)


def test_without_variation_the_model_is_proportional():
    """Every simulation still running: a and b cannot be separated, so the whole step is per simulation."""
    model = StepTimeModel(window=5)
    assert model.coefficients() is None and model.remaining_seconds([10]) is None
    for _ in range(4):
        model.add(0.03, 60)
    assert model.coefficients() is None  # the first window is not full yet
    model.add(0.03, 60)
    assert model.coefficients() == pytest.approx((0.0, 0.0005))
    model.add(float("nan"), 60)
    model.add(0.03, 0)  # ignored: nothing ran
    assert model.coefficients() == pytest.approx((0.0, 0.0005))


def test_negative_fits_fall_back():
    """A step that gets slower as simulations finish (b < 0) is all fixed cost."""
    model = StepTimeModel(window=1)
    for n, dt in ((4, 1.0), (2, 2.0)):
        model.add(dt, n)
    a, b = model.coefficients()
    assert b == 0.0 and a == pytest.approx(1.5, rel=0.01)


def test_forgetting_follows_a_run_that_slows_down():
    model = StepTimeModel(window=1, forget=0.9)
    for _ in range(200):
        for n in (4, 2):
            model.add(1.0 + 0.5 * n, n)
    for _ in range(200):
        for n in (4, 2):
            model.add(2.0 + 1.0 * n, n)  # the steps got twice as slow
    a, b = model.coefficients()
    assert a == pytest.approx(2.0, rel=1e-3) and b == pytest.approx(1.0, rel=1e-3)


@pytest.mark.parametrize("kw, match", [({"window": 0}, "window"), ({"forget": 0.0}, "forget"),
                                       ({"forget": 1.5}, "forget")])  # fmt: skip
def test_bad_arguments_name_the_argument(kw, match):
    with pytest.raises(ValueError, match=match):
        StepTimeModel(**kw)


def test_training_loop_fits_its_steps_and_shows_the_eta():
    """A batch of 3 simulations on a 3x3 open field: the loop times its steps and the bar shows an ETA."""
    env = GraphEnv.open_field(3, 3, goal=8, start=0, batch_size=(3,))
    agent = TabularSR(9, batch_size=(3,))
    loop = TrainingLoop(env, agent, EpsilonGreedy(0.3), trials=3, max_steps=40, progress=False)
    loop.eta.window = 2
    result = loop.run()
    assert result.escape_latency.shape == (3, 3)
    a, b = loop.eta.coefficients()
    assert a >= 0.0 and b >= 0.0 and a + b > 0.0
    assert loop.remaining_steps().tolist() == [0, 0, 0]
    assert loop._bar_postfix().startswith("ETA 00:00, trials 3/3")
