"""Tabular SR (Eq. 2.25-2.26) and Dyna-Q against closed forms and hand-worked updates."""

from __future__ import annotations

import pytest
import torch

from torchrl_ratslam.agents import DynaQ, TabularSR


def _graph():
    """4-node chain, actions right/up/left/down; blocked moves are self-loops. next[s, a]."""
    nxt = torch.tensor([[1, 0, 0, 0], [2, 1, 0, 1], [3, 2, 1, 2], [3, 3, 2, 3]])
    return nxt


def test_tabular_sr_random_walk_converges_to_closed_form():
    nxt, gamma = _graph(), 0.6
    t_mat = torch.zeros(4, 4, dtype=torch.float64)
    for s in range(4):
        for a in range(4):
            t_mat[s, nxt[s, a]] += 0.25
    m_true = torch.linalg.inv(torch.eye(4, dtype=torch.float64) - gamma * t_mat)
    agent = TabularSR(4, alpha=0.05, gamma=gamma, dtype=torch.float64)
    schedule = ((0.05, 6000), (0.01, 6000), (0.002, 6000), (0.0005, 12000))  # decreasing step size
    gen = torch.Generator().manual_seed(1)
    acts = torch.randint(0, 4, (sum(k for _, k in schedule),), generator=gen).tolist()
    s, path_s, path_n = 0, [], []
    for a in acts:
        s2 = int(nxt[s, a])
        path_s.append(s)
        path_n.append(s2)
        s = s2
    i = 0
    for alpha, k in schedule:
        agent.alpha = alpha
        agent.learn(
            torch.tensor([path_s[i : i + k]]),
            torch.tensor([acts[i : i + k]]),
            torch.zeros(1, k),
            torch.tensor([path_n[i : i + k]]),
            torch.zeros(1, k, dtype=torch.bool),
        )
        i += k
    err = (agent.sr_matrix() - m_true).abs().max().item()
    assert err < 0.02, err


def test_tabular_sr_hand_update_terminal_and_q():
    agent = TabularSR(3, alpha=0.5, gamma=0.9)
    # (0, right, r=0, 1): M[0] = I0 + .5 (e0 + .9 I1 - I0) = [1, .45, 0]
    agent.learn(
        torch.tensor([[0]]),
        torch.tensor([[0]]),
        torch.tensor([[0.0]]),
        torch.tensor([[1]]),
        torch.tensor([[False]]),
    )
    assert torch.allclose(agent.sr_matrix()[0], torch.tensor([1.0, 0.45, 0.0]))
    # terminal (1, right, r=1, 2): no bootstrap -> M[1] = I1 + .5 (e1 - I1) = I1 ; R[2] = .5
    agent.learn(
        torch.tensor([[1]]),
        torch.tensor([[0]]),
        torch.tensor([[1.0]]),
        torch.tensor([[2]]),
        torch.tensor([[True]]),
    )
    assert torch.allclose(agent.sr_matrix()[1], torch.tensor([0.0, 1.0, 0.0]))
    assert torch.allclose(agent.reward_vector(), torch.tensor([0.0, 0.0, 0.5]))
    # Q(1, right) = V(2) = M[2] . R = 0.5 ; Q(1, up) = V(1) (untried: self-loop) = 0
    q = agent.q_table()
    assert q[1, 0].item() == pytest.approx(0.5) and q[1, 1].item() == pytest.approx(0.0)
    ignoring = TabularSR(3, alpha=0.5, gamma=0.9, ignore_terminal=True)
    ignoring.learn(
        torch.tensor([[1]]),
        torch.tensor([[0]]),
        torch.tensor([[1.0]]),
        torch.tensor([[2]]),
        torch.tensor([[True]]),
    )
    assert torch.allclose(ignoring.sr_matrix()[1], torch.tensor([0.0, 1.0, 0.45]))


def test_tabular_sr_grows_with_identity_rows():
    agent = TabularSR(2, alpha=0.5, gamma=0.9)
    agent.learn(
        torch.tensor([[0]]),
        torch.tensor([[0]]),
        torch.tensor([[0.0]]),
        torch.tensor([[1]]),
        torch.tensor([[False]]),
    )
    old = agent.sr_matrix().clone()
    agent.learn(
        torch.tensor([[1]]),
        torch.tensor([[0]]),
        torch.tensor([[0.0]]),
        torch.tensor([[4]]),
        torch.tensor([[False]]),
    )
    m = agent.sr_matrix()
    assert m.shape[0] >= 5 and torch.allclose(m[0, :2], old[0]) and m[4, 4] == 1 and m[3, 3] == 1


def test_dyna_q_hand_updates_and_batched_equals_separate():
    agent = DynaQ(3, alpha=0.5, gamma=0.9)
    agent.Q[0, 1] = torch.tensor([0.0, 2.0, 0.0, 0.0])
    agent.learn(
        torch.tensor([[0]]),
        torch.tensor([[0]]),
        torch.tensor([[1.0]]),
        torch.tensor([[1]]),
        torch.tensor([[False]]),
    )
    assert agent.q_table()[0, 0].item() == pytest.approx(0.5 * (1.0 + 0.9 * 2.0))
    agent.learn(
        torch.tensor([[0]]),
        torch.tensor([[3]]),
        torch.tensor([[1.0]]),
        torch.tensor([[1]]),
        torch.tensor([[True]]),
    )
    assert agent.q_table()[0, 3].item() == pytest.approx(0.5)  # terminal: no bootstrap
    gen = torch.Generator().manual_seed(1)
    s, a = torch.randint(0, 5, (3, 40), generator=gen), torch.randint(0, 4, (3, 40), generator=gen)
    r, s2 = torch.randn(3, 40, generator=gen), torch.randint(0, 5, (3, 40), generator=gen)
    term = torch.zeros(3, 40, dtype=torch.bool)
    batched = DynaQ(5, batch_size=(3,))
    batched.learn(s, a, r, s2, term)
    for b in range(3):
        single = DynaQ(5)
        single.learn(s[b : b + 1], a[b : b + 1], r[b : b + 1], s2[b : b + 1], term[b : b + 1])
        assert torch.allclose(single.q_table(), batched.q_table()[b])


def test_alpha_defaults_have_one_source_of_truth():
    """The factory's ``alpha: null`` (and the yaml files) defer to each class's own default."""
    import inspect
    from pathlib import Path

    from omegaconf import OmegaConf

    import torchrl_ratslam
    from torchrl_ratslam.agents.factory import AgentConfig, build_agent

    defaults = {cls: inspect.signature(cls).parameters["alpha"].default for cls in (DynaQ, TabularSR)}
    assert defaults == {DynaQ: 0.9, TabularSR: 0.1} and AgentConfig().alpha is None
    conf = Path(torchrl_ratslam.__file__).parent / "conf" / "agent"
    for name, cls in (("dyna_q", DynaQ), ("tabular_sr", TabularSR)):
        assert DynaQ(4).alpha == 0.9 and build_agent({"name": name}, 4).alpha == defaults[cls]
        assert build_agent(OmegaConf.load(conf / f"{name}.yaml"), 4).alpha == defaults[cls]
        assert build_agent({"name": name, "alpha": 0.3}, 4).alpha == 0.3
    with pytest.raises(ValueError, match="agent.alpha"):
        build_agent({"name": "dyna_q", "alpha": 1.5}, 4)


@pytest.mark.parametrize("cls", [TabularSR, DynaQ])
def test_tabular_learn_validates_input(cls):
    agent = cls(3)
    t = torch.tensor
    with pytest.raises(ValueError, match=r"node: expected shape \(B, K\)"):
        agent.learn(t([0]), t([0]), t([1.0]), t([1]), t([False]))
    with pytest.raises(ValueError, match=r"action: expected values in \[0, 4\)"):
        agent.learn(t([[0]]), t([[7]]), t([[1.0]]), t([[1]]), t([[False]]))
    with pytest.raises(ValueError, match="reward: expected shape"):
        agent.learn(t([[0]]), t([[0]]), t([[1.0, 2.0]]), t([[1]]), t([[False]]))


def test_agents_table_and_policy_share_one_growth_rule():
    """Capacity doubles, or jumps to the need when doubling is not enough (agents.growth.grown_capacity),
    for the agents, the transition table and the inhibition matrix alike."""
    from tensordict import TensorDict

    from torchrl_ratslam.agents import InhibitionGreedy, TransitionTable

    for need, expected in ((5, 8), (8, 8), (21, 21)):
        for agent in (TabularSR(4), DynaQ(4)):
            agent.q_values(torch.tensor(need - 1))
            assert agent.n_states == expected
        table = TransitionTable(4)
        table.ensure_capacity(need - 1)
        assert table.capacity == expected
        pol = InhibitionGreedy(max_nodes=4)
        pol(TensorDict({"action_value": torch.zeros(4), "node": torch.tensor(0)}, []))
        pol(TensorDict({"action_value": torch.zeros(4), "node": torch.tensor(need - 1)}, []))
        assert pol.inhibition.shape[1] == expected
    grown = TabularSR(2)
    grown.q_values(torch.tensor(4))
    assert torch.equal(grown.sr_matrix(), torch.eye(5)) and grown.T[0, :, 0].tolist() == [0, 1, 2, 3, 4]
