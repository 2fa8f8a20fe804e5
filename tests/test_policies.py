"""Policies: empirical action frequencies vs the formulas, inhibition bookkeeping, true exploration."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

import torchrl_ratslam
from torchrl_ratslam.agents import EpsilonGreedy, Greedy, InhibitionGreedy, Softmax, TrueExploration
from torchrl_ratslam.agents.factory import build_policy

N = 20000  # rows drawn at once: each row is an independent stream, so one call gives N draws


def _freq(policy, q, mask=None, extra=None):
    td = {"action_value": q.expand(N, 4).clone()}
    if mask is not None:
        td["action_mask"] = mask.expand(N, 4).clone()
    for k, v in (extra or {}).items():
        td[k] = v.expand(N, *v.shape).clone()
    a = policy(TensorDict(td, [N]))["action"]
    return torch.bincount(a, minlength=4).double() / N


def _close(f, p, tol=0.015):
    assert torch.allclose(f, torch.tensor(p, dtype=torch.float64), atol=tol), (f.tolist(), p)


def test_greedy_ties_uniform_and_mask():
    _close(_freq(Greedy(), torch.tensor([1.0, 3.0, 3.0, 0.0])), [0, 0.5, 0.5, 0])
    _close(
        _freq(Greedy(), torch.tensor([1.0, 3.0, 3.0, 3.0]), torch.tensor([True, False, True, True])),
        [0, 0, 0.5, 0.5],
    )
    _close(_freq(Greedy(), torch.zeros(4)), [0.25] * 4)


def test_epsilon_greedy_frequencies():
    q, mask = torch.tensor([0.0, 1.0, 5.0, 0.0]), torch.tensor([True, True, False, True])
    _close(_freq(EpsilonGreedy(0.3), q, mask), [0.1, 0.8, 0.0, 0.1])
    _close(_freq(EpsilonGreedy(1.0), q, mask), [1 / 3, 1 / 3, 0.0, 1 / 3])
    # tie between 0 and 1 on the greedy branch: 0.35 + 0.1 each
    _close(_freq(EpsilonGreedy(0.3), torch.tensor([1.0, 1.0, 5.0, 0.0]), mask), [0.45, 0.45, 0.0, 0.1])


def test_softmax_frequencies_follow_beta():
    q, mask = torch.tensor([0.0, 1.0, 2.0, 9.0]), torch.tensor([True, True, True, False])
    for beta in (0.0, 1.0, 2.0):
        w = torch.exp(beta * torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))
        p = (w / w.sum()).tolist() + [0.0]
        _close(_freq(Softmax(beta), q, mask), p)


def test_inhibition_matrix_after_scripted_sequence():
    pol = InhibitionGreedy(epsilon=0.0, beta=5.0, max_nodes=3)
    script = [(0, 1), (2, 3), (0, 1), (1, 0)]
    for node, action in script:
        q = torch.zeros(4)
        q[action] = 1.0  # greedy branch picks the scripted action
        out = pol(TensorDict({"action_value": q, "node": torch.tensor(node)}, []))
        assert out["action"].item() == action
    expected = torch.zeros(1, 3, 4)
    expected[0, 0, 1] = -5 * 0.98**2  # set at step 3, decayed at steps 3, 4
    expected[0, 2, 3] = -5 * 0.98**3  # set at step 2, decayed at steps 2, 3, 4
    expected[0, 1, 0] = -5 * 0.98  # set at step 4
    assert torch.allclose(pol.inhibition, expected)


def test_inhibition_exploration_branch_is_softmax_of_inhibition():
    pol = InhibitionGreedy(epsilon=1.0, beta=2.0, max_nodes=2)
    pol._ensure(N, 1, torch.device("cpu"))
    pol.inhibition[:, 1] = torch.tensor([-1.0, 0.0, -0.5, -3.0])
    mask = torch.tensor([True, True, True, False])
    freq = _freq(pol, torch.tensor([9.0, 0.0, 0.0, 0.0]), mask, {"node": torch.tensor(1)})
    w = torch.exp(2.0 * torch.tensor([-1.0, 0.0, -0.5], dtype=torch.float64))
    _close(freq, (w / w.sum()).tolist() + [0.0])


def test_inhibition_grows_and_is_saved():
    pol = InhibitionGreedy(epsilon=0.0, max_nodes=2)
    pol(TensorDict({"action_value": torch.tensor([1.0, 0, 0, 0]), "node": torch.tensor(5)}, []))
    assert pol.inhibition.shape == (1, 6, 4) and pol.inhibition[0, 5, 0] == pytest.approx(-4.9)
    fresh = InhibitionGreedy(epsilon=0.0, max_nodes=2)
    fresh.load_state_dict(pol.state_dict())
    assert torch.equal(fresh.inhibition, pol.inhibition)
    assert torch.equal(fresh.rng.counter, pol.rng.counter)


def test_true_exploration_rate_tau():
    known = torch.tensor([True, True, False, False])
    possible = torch.tensor([False, False, True, True])
    q = torch.tensor([1.0, 0.0, 0.0, 0.0])
    extra = {"known_action_mask": known, "possible_action_mask": possible}
    pol = TrueExploration(Greedy(), tau=0.4)
    _close(_freq(pol, q, None, extra), [0.6, 0.0, 0.2, 0.2])
    # no possible action: always the wrapped policy over the known actions
    extra_none = {"known_action_mask": known, "possible_action_mask": torch.zeros(4, dtype=torch.bool)}
    _close(_freq(TrueExploration(Greedy(), tau=0.9), q, None, extra_none), [1.0, 0, 0, 0])
    # nothing known yet: always a possible action
    extra_new = {"known_action_mask": torch.zeros(4, dtype=torch.bool), "possible_action_mask": possible}
    _close(_freq(TrueExploration(Greedy(), tau=0.1), q, None, extra_new), [0, 0, 0.5, 0.5])


def test_one_hot_output_and_chosen_value_and_determinism():
    pol = EpsilonGreedy(0.3, seed=3, action_encoding="one_hot")
    td = TensorDict({"action_value": torch.tensor([[0.0, 2.0, 1.0, 0.0]] * 3)}, [3])
    out = pol(td)
    assert out["action"].shape == (3, 4) and (out["action"].sum(-1) == 1).all()
    idx = out["action"].argmax(-1)
    assert torch.equal(out["chosen_action_value"].squeeze(-1), td["action_value"][torch.arange(3), idx])
    again = EpsilonGreedy(0.3, seed=3, action_encoding="one_hot")(td.clone())
    assert torch.equal(again["action"], out["action"])


def test_batched_rows_equal_separate_policies():
    q = torch.randn(5, 4, generator=torch.Generator().manual_seed(0))
    pol = EpsilonGreedy(0.5, seed=7)
    batched = [pol(TensorDict({"action_value": q}, [5]))["action"] for _ in range(10)]
    for b in range(5):
        single = EpsilonGreedy(0.5, seed=7 + b)
        seq = [single(TensorDict({"action_value": q[b]}, []))["action"].item() for _ in range(10)]
        assert seq == [x[b].item() for x in batched]


def test_build_policy_from_yaml_and_validation():
    conf = Path(torchrl_ratslam.__file__).parent / "conf" / "policy"
    names = sorted(p.stem for p in conf.glob("*.yaml"))
    assert {"epsilon_greedy", "softmax", "inhibition_greedy", "greedy"} <= set(names)
    cfg = OmegaConf.load(conf / "inhibition_greedy.yaml")
    cfg.beta = 10
    pol = build_policy(cfg)
    assert isinstance(pol, InhibitionGreedy) and pol.beta == 10 and pol.epsilon == 0.3
    cfg.tau = 0.5
    assert isinstance(build_policy(cfg), TrueExploration)
    with pytest.raises(ValueError, match="policy.epsilon"):
        build_policy({"name": "epsilon_greedy", "epsilon": 1.5})
    with pytest.raises(ValueError, match="policy.name"):
        build_policy({"name": "nope"})
    with pytest.raises(ValueError, match="unknown key"):
        build_policy({"name": "softmax", "temperature": 1.0})


def test_epsilon_greedy_choice_from_given_uniforms():
    """u0 < eps: the floor(u1 * count)-th allowed action; else the floor(u2 * ties)-th best allowed one."""
    from torchrl_ratslam.agents.selection import epsilon_greedy

    q = torch.tensor([[1.0, 5.0, 5.0, 5.0]] * 4 + [[0.0, 0.0, 0.0, 0.0]])
    mask = torch.tensor([[True, False, True, True]] * 4 + [[False, False, False, False]])
    u = torch.tensor(
        [[0.1, 0.0, 0.9], [0.1, 0.99, 0.0], [0.5, 0.4, 0.49], [0.5, 0.0, 0.5], [0.9, 0.0, 0.76]],
        dtype=torch.float64,
    )
    # rows 0-1 explore among {0, 2, 3}; rows 2-3 break the tie {2, 3}; row 4: empty mask = all allowed
    assert epsilon_greedy(q, mask, u, 0.3).tolist() == [0, 3, 2, 3, 3]


def test_true_exploration_rejects_non_policies_with_value_error():
    for bad in (None, "greedy", TrueExploration(Greedy())):
        with pytest.raises(ValueError, match="policy"):
            TrueExploration(bad)
