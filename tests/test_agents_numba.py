"""The numba CPU replay kernel of Dyna-DSR equals the torch path (the reference, itself tested against
autograd) on parameters, Adam moments, step counts, target blocks, losses and Q-values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("numba")

from torchrl_ratslam.agents import DynaDSR, sr_numba  # noqa: E402
from torchrl_ratslam.backends import ENV_FLAG  # noqa: E402


def _pair(dtype, b=3, n=9, **kw):
    kw = dict(seed=[3, 7, 11][:b], batch_size=(b,), dtype=dtype, **kw)
    ref, fast = DynaDSR(n, backend="torch", **kw), DynaDSR(n, backend="numba", **kw)
    assert fast.use_numba and not ref.use_numba
    return ref, fast


def _batches(b, n, k, steps, seed=0):
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        yield (
            torch.randint(0, n, (b, k), generator=gen),
            torch.randint(0, 4, (b, k), generator=gen),
            (torch.rand(b, k, generator=gen) < 0.3).float(),
            torch.randint(0, n, (b, k), generator=gen),
            torch.rand(b, k, generator=gen) < 0.3,
        )


def _assert_same_state(ref, fast, dtype):
    rtol = 1e-10 if dtype == torch.float64 else 1e-5
    for (key, v_ref), v_fast in zip(ref.state_dict().items(), fast.state_dict().values(), strict=True):
        if not v_ref.is_floating_point():
            assert torch.equal(v_ref, v_fast), key
            continue
        # relative to the block's scale: Adam divides by sqrt(v), so float32 rounding in a near-zero
        # gradient moves single entries by ~lr * 1e-3; the block as a whole agrees to rtol
        scale = float(v_ref.abs().max()) or 1.0
        torch.testing.assert_close(v_fast, v_ref, rtol=rtol, atol=rtol * scale, msg=key)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"reward_model": "linear"},
        {"ignore_terminal": False, "follow_up_state": True},
        {"tau": 0.7, "gamma": 0.5},
    ],
)
def test_numba_replays_equal_torch_path(dtype, kw):
    ref, fast = _pair(dtype, **kw)
    for i, (s, a, r, s2, term) in enumerate(_batches(3, 9, 32, 5, seed=1)):
        active = None if i % 2 == 0 else torch.tensor([True, False, True])
        out_ref = ref.learn(s, a, r, s2, term, active=active)
        out_fast = fast.learn(s, a, r, s2, term, active=active)
        rtol = 1e-10 if dtype == torch.float64 else 1e-5
        for key in ("loss_sr", "loss_reward"):
            torch.testing.assert_close(out_fast[key], out_ref[key], rtol=rtol, atol=rtol, equal_nan=True)
            # a paused agent is not computed: NaN losses on both paths, finite ones for the others
            assert torch.isnan(out_fast[key]).tolist() == (
                [False] * 3 if active is None else [False, True, False]
            )
    _assert_same_state(ref, fast, dtype)
    # agent 1 was inactive in 2 of 5 replays: its step counts show it (3 replays of 32 samples)
    assert fast.optimizer_reward.steps[:, 0].tolist() == [5.0, 3.0, 5.0]
    nodes = torch.arange(9).expand(3, -1)
    tol = 1e-10 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(fast._q(nodes), ref.networks.q_nodes(nodes), rtol=tol, atol=tol)


def test_numba_skips_networks_without_samples_and_survives_growth():
    ref, fast = _pair(torch.float64, b=2, n=5)
    s, a = torch.tensor([[0, 1, 2], [3, 3, 4]]), torch.tensor([[0, 0, 2], [1, 1, 1]])
    r, s2 = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), torch.tensor([[1, 2, 3], [4, 4, 0]])
    term = torch.zeros(2, 3, dtype=torch.bool)
    for agent in (ref, fast):
        agent.learn(s, a, r, s2, term)
    # networks (0, 1), (0, 3), (1, 0), (1, 2), (1, 3) had no sample: not stepped, parameters unchanged
    assert fast.optimizer_sr.steps.tolist() == [[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
    untouched = DynaDSR(5, seed=[3, 7], batch_size=(2,), dtype=torch.float64).networks.sr_flat
    assert torch.equal(fast.networks.sr_flat[0, 1], untouched[0, 1])
    assert not torch.equal(fast.networks.sr_flat[0, 0], untouched[0, 0])
    for agent in (ref, fast):
        agent.learn(s + 4, a, r, s2 + 4, term)  # node 8 arrives: both grow to 10 states
    assert fast.n_states == ref.n_states == 10
    _assert_same_state(ref, fast, torch.float64)


def test_numba_thread_split_and_reruns_are_bitwise_identical():
    """Also with paused agents, where the split balances the active ones (agents 3 and 4 here)."""
    runs = []
    masks = [None, torch.tensor([False, False, False, True, True]), None, torch.tensor([True] + [False] * 4)]
    for threads in (1, 2, 1, 3):
        agent = DynaDSR(9, seed=0, batch_size=(5,), backend="numba")
        for (s, a, r, s2, term), active in zip(_batches(5, 9, 32, 4, seed=4), masks, strict=True):
            sr_numba.replay_numba(agent, s, a, r, s2, term, active, threads=threads)
        runs.append(agent.state_dict())
    assert runs[0]["optimizer_reward.steps"][:, 0].tolist() == [3.0, 2.0, 2.0, 3.0, 3.0]
    for other in runs[1:]:
        for key, value in runs[0].items():
            assert torch.equal(value, other[key]), key


def test_fast_tanh_matches_libm_tanh():
    x = np.concatenate([np.linspace(-12, 12, 20001), np.logspace(-9, 1.2, 3000)]).astype(np.float32)
    rows = np.concatenate([x, -x]).reshape(-1, 2).copy()
    out = rows.copy()
    sr_numba._tanh_rows(out, out.shape[0], True)
    exact = np.array([math.tanh(float(v)) for v in rows.reshape(-1)]).reshape(rows.shape)
    rel = np.abs(out.astype(np.float64) - exact) / np.maximum(np.abs(exact), 1e-30)
    assert rel.max() < 1e-6


def test_backend_choice_has_the_package_wide_meaning(monkeypatch):
    """``auto`` follows TORCHRL_RATSLAM_BACKEND; an explicit ``numba`` insists (it used to fall back
    silently) and raises where it cannot run; float64 ``auto`` above 4 agents picks torch (faster)."""
    monkeypatch.setenv(ENV_FLAG, "torch")
    assert not DynaDSR(4, seed=0).use_numba
    assert DynaDSR(4, seed=0, backend="numba").use_numba  # explicit request wins, as in the core
    monkeypatch.setenv(ENV_FLAG, "auto")
    assert DynaDSR(4, seed=0).use_numba and DynaDSR(4, seed=0).backend == "numba"
    assert not DynaDSR(4, seed=0, backend="torch").use_numba
    assert DynaDSR(4, seed=0, batch_size=(5,), dtype=torch.float64).backend == "torch"
    assert DynaDSR(4, seed=0, batch_size=(5,), dtype=torch.float64, backend="numba").use_numba
    with pytest.raises(ValueError, match="backend='numba' runs on the CPU only"):
        DynaDSR(4, seed=0, device="meta", backend="numba")
    with pytest.raises(ValueError, match="backend='cuda', expected one of"):
        DynaDSR(4, seed=0, backend="cuda")


@pytest.mark.parametrize("reward_model", ["mlp", "linear"])
def test_kernel_layout_names_the_block_offsets(reward_model):
    """The kernels read the layers through named offsets (KernelLayout), -1 where the model has none."""
    lay = DynaDSR(7, hidden=8, reward_model=reward_model).networks.layout
    named = sr_numba.kernel_layout(lay)
    assert (named.n, named.hidden, named.linear) == (7, 8, reward_model == "linear")
    for key in ("w1", "b1", "w2", "b2", "w3", "b3"):
        assert getattr(named, "sr_" + key) == lay.sr[key][0]
        assert getattr(named, "rw_" + key) == (lay.rw[key][0] if key in lay.rw else -1)
    assert named.rw_w == (lay.rw["w"][0] if "w" in lay.rw else -1)
