"""Dyna-DSR: convergence on deterministic chains, the docs/agents.md semantics, growth, batching."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import DQNLoss, LossModule

from torchrl_ratslam.agents import BatchedRNG, DQNAgent, DynaDSR, TransitionTable
from torchrl_ratslam.agents.factory import build_agent


def _fill_chain(table: TransitionTable, n: int, all_right: bool, goal_reward: float = 0.0):
    """Write every (s, a) of an n-chain into the table. all_right: every action moves right (last state
    loops); else right=+1, left=-1, up/down blocked; entering node n-1 gives ``goal_reward``."""
    for s in range(n):
        for a in range(4):
            if all_right:
                s2 = min(s + 1, n - 1)
            else:
                s2 = {0: min(s + 1, n - 1), 2: max(s - 1, 0)}.get(a, s)
            r = goal_reward if (s2 == n - 1 and s != n - 1) else 0.0
            table.write(
                torch.tensor([s]),
                torch.tensor([a]),
                torch.tensor([r]),
                torch.tensor([s2]),
                torch.tensor([False]),
            )


def _replay(agent, table, steps, batch=32, seed=0):
    rng = BatchedRNG([seed + b for b in range(table.n_agents)], stream=99)
    for _ in range(steps):
        g = table.gather(table.pair_indices(rng.uniform(batch)))
        agent.learn(g["node"], g["action"], g["reward"], g["next_node"], g["terminal"])


def test_sr_rows_converge_to_discounted_occupancy_on_chain():
    n, gamma = 5, 0.5
    table = TransitionTable(n)
    _fill_chain(table, n, all_right=True)
    agent = DynaDSR(n, seed=0, gamma=gamma, lr=3e-3, tau=0.05)
    _replay(agent, table, 2500)
    expected = torch.zeros(n, n)
    for s in range(n):
        for j in range(s, n - 1):
            expected[s, j] = gamma ** (j - s)
        expected[s, n - 1] = gamma ** (n - 1 - s) / (1 - gamma)  # absorbing last node (self-loop)
    sr = agent.sr_matrix()  # (A, n, n)
    err = (sr - expected).abs().max().item()
    assert err < 0.06, err


def test_q_prefers_goal_direction_after_reward():
    n = 6
    table = TransitionTable(n)
    _fill_chain(table, n, all_right=False, goal_reward=1.0)
    agent = DynaDSR(n, seed=1, gamma=0.9, lr=3e-3, tau=0.05)
    _replay(agent, table, 1500)
    q = agent.q_table()
    assert bool((q[: n - 1, 0] > q[: n - 1, 2]).all()), q
    assert bool((q[: n - 1, 0] > q[: n - 1, 1]).all())


def _reference_sr(nets, flat_sr, node, a):
    """Dense one-hot forward of SR net ``a`` of agent 0 written independently of the batched code."""
    lay = nets.layout

    def part(name):
        off, shape = lay.sr[name]
        return flat_sr[0, a, off : off + math.prod(shape)].reshape(shape)

    x = torch.nn.functional.one_hot(node, lay.n).to(flat_sr.dtype)
    h = torch.tanh(x @ part("w1") + part("b1"))
    h = torch.tanh(h @ part("w2") + part("b2"))
    return h @ part("w3") + part("b3")


def test_target_terminal_flag_and_greedy_bootstrap():
    agent = DynaDSR(4, seed=3, gamma=0.9)
    loss = agent.loss_module
    node, nxt = torch.tensor([[0, 1]]), torch.tensor([[1, 3]])
    term = torch.tensor([[False, True]])
    y = loss.targets(node, nxt, term)
    nets, tgt = agent.networks, agent.target_networks
    q_next = torch.stack(
        [nets.reward_features(_reference_sr(nets, tgt.sr_flat, nxt[0], a)[None])[0] for a in range(4)]
    )  # (A, K)
    best = q_next.argmax(0)
    boot = torch.stack(
        [_reference_sr(nets, tgt.sr_flat, nxt[0, k : k + 1], int(best[k]))[0] for k in range(2)]
    )
    phi = torch.nn.functional.one_hot(node[0], 4).float()
    assert torch.allclose(y[0], phi + 0.9 * boot, atol=1e-6)  # ignore_terminal=True: bootstraps
    loss.ignore_terminal = False
    y2 = loss.targets(node, nxt, term)
    assert torch.allclose(y2[0, 1], phi[1]) and torch.allclose(y2[0, 0], y[0, 0])


def test_soft_target_update_and_untouched_action_networks():
    agent = DynaDSR(4, seed=0, tau=0.01)
    assert torch.equal(agent.networks.sr_flat.data, agent.target_networks.sr_flat)  # identical init
    old_online, old_target = agent.networks.sr_flat.detach().clone(), agent.target_networks.sr_flat.clone()
    agent.learn(
        torch.tensor([[0, 1, 2]]),
        torch.tensor([[0, 0, 0]]),
        torch.zeros(1, 3),
        torch.tensor([[1, 2, 3]]),
        torch.zeros(1, 3, dtype=torch.bool),
    )
    new_online = agent.networks.sr_flat.detach()
    assert not torch.equal(new_online[:, 0], old_online[:, 0])
    assert torch.equal(new_online[:, 1:], old_online[:, 1:])  # actions without samples: no step
    assert torch.allclose(agent.target_networks.sr_flat, 0.99 * old_target + 0.01 * new_online, atol=1e-7)


def test_reward_model_trained_on_next_state():
    agent = DynaDSR(3, seed=0, lr=1e-2)
    for _ in range(300):
        agent.learn(
            torch.tensor([[0, 1]]),
            torch.tensor([[0, 2]]),
            torch.tensor([[1.0, 0.0]]),
            torch.tensor([[1, 0]]),
            torch.zeros(1, 2, dtype=torch.bool),
        )
    r = agent.reward_vector()
    assert abs(r[1].item() - 1.0) < 0.05 and abs(r[0].item()) < 0.05  # R(phi(s')) -> r


def test_glorot_init_bounds():
    agent = DynaDSR(50, seed=0)
    w1 = agent.networks.views()["sr_w1"]
    lim = math.sqrt(6 / (50 + 64))
    assert w1.abs().max() <= lim and abs(w1.var().item() - lim**2 / 3) < 0.1 * lim**2 / 3
    assert agent.networks.views()["sr_b1"].abs().max() == 0


def test_fast_gradients_equal_loss_module_autograd():
    agent = DynaDSR(5, seed=2, batch_size=(2,))
    assert isinstance(agent.loss_module, LossModule)
    gen = torch.Generator().manual_seed(0)
    s, a = torch.randint(0, 5, (2, 16), generator=gen), torch.randint(0, 4, (2, 16), generator=gen)
    s2, r = torch.randint(0, 5, (2, 16), generator=gen), torch.randn(2, 16, generator=gen)
    term = torch.zeros(2, 16, dtype=torch.bool)
    td = TensorDict(
        {
            "node": s,
            "action": a,
            "next": {"node": s2, "reward": r.unsqueeze(-1), "terminated": term.unsqueeze(-1)},
        },
        [2, 16],
    )
    out = agent.loss_module(td)
    (out["loss_sr"] + out["loss_reward"]).backward()
    _, _, g_sr, g_rw, _ = agent.loss_module.gradients(s, a, r, s2, term)
    assert torch.allclose(agent.networks.sr_flat.grad, g_sr, atol=1e-6)
    assert torch.allclose(agent.networks.rw_flat.grad, g_rw, atol=1e-6)


def test_growth_keeps_learned_values_and_state_dict_roundtrip():
    table = TransitionTable(4)
    _fill_chain(table, 4, all_right=False, goal_reward=1.0)
    agent = DynaDSR(4, seed=0)
    _replay(agent, table, 30)
    q_old, sr_old = agent.q_table().clone(), agent.sr_matrix().clone()
    agent.q_values(torch.tensor(6))  # node 6 arrives: grows to 8
    assert agent.n_states == 8
    assert torch.allclose(agent.q_table()[:4], q_old, atol=1e-6)
    assert torch.allclose(agent.sr_matrix()[:, :4, :4], sr_old, atol=1e-6)
    _replay(agent, table, 5)
    fresh = DynaDSR(4, seed=0)
    fresh.load_state_dict(agent.state_dict())
    assert fresh.n_states == 8 and torch.equal(fresh.q_table(), agent.q_table())


def test_batched_agents_equal_separate_agents():
    table_b = TransitionTable(6, batch_size=(3,))
    gen = torch.Generator().manual_seed(5)
    s, a = torch.randint(0, 6, (3, 30), generator=gen), torch.randint(0, 4, (3, 30), generator=gen)
    s2 = torch.randint(0, 6, (3, 30), generator=gen)
    table_b.write(s, a, torch.randn(3, 30, generator=gen), s2, torch.zeros(3, 30, dtype=torch.bool))
    batched = DynaDSR(6, seed=[4, 5, 6], batch_size=(3,))
    _replay(batched, table_b, 40, seed=10)
    for b in range(3):
        table = TransitionTable(6)
        table.load_state_dict({k: v[b : b + 1] for k, v in table_b.state_dict().items()})
        single = DynaDSR(6, seed=4 + b)
        _replay(single, table, 40, seed=10 + b)
        assert torch.allclose(single.q_table(), batched.q_table()[b], atol=1e-5)
        assert torch.allclose(single.sr_matrix(), batched.sr_matrix()[b], atol=1e-5)


def test_float64_and_readouts_shapes():
    agent = DynaDSR(5, seed=0, dtype=torch.float64, batch_size=(2,))
    agent.learn(
        torch.tensor([[0], [1]]),
        torch.tensor([[0], [1]]),
        torch.zeros(2, 1),
        torch.tensor([[1], [2]]),
        torch.zeros(2, 1, dtype=torch.bool),
    )
    assert agent.q_table().dtype == torch.float64 and agent.q_table().shape == (2, 5, 4)
    assert agent.sr_matrix().shape == (2, 4, 5, 5) and agent.greedy_sr_matrix().shape == (2, 5, 5)
    assert agent.state_values().shape == (2, 5) and agent.reward_vector().shape == (2, 5)


def test_dqn_baseline_uses_torchrl_dqnloss_and_learns_chain():
    n = 5
    agent = build_agent({"name": "dqn", "lr": 3e-3, "tau": 0.05, "max_nodes": 8}, n_states=n)
    assert isinstance(agent, DQNAgent) and isinstance(agent.loss_module, DQNLoss)
    table = TransitionTable(n)
    _fill_chain(table, n, all_right=False, goal_reward=1.0)
    table.terminal[0, n - 2, 0] = True  # entering the goal ends the trial
    _replay(agent, table, 800)
    q = agent.q_table()[: n - 1]
    assert bool((q[:, 0] > q[:, 2]).all()), q


def _reference_reward(nets, x):
    """Reward model of agent 0 on feature rows x (R, n), written from the layout (independent)."""
    lay, flat = nets.layout, nets.rw_flat.detach()

    def part(name):
        off, shape = lay.rw[name]
        return flat[0, 0, off : off + math.prod(shape)].reshape(shape)

    if lay.reward_model == "linear":
        return x @ part("w")
    h = torch.tanh(x @ part("w1") + part("b1"))
    h = torch.tanh(h @ part("w2") + part("b2"))
    return h @ part("w3") + part("b3")


def _reference_losses(agent, node, action, reward, next_node, terminal):
    """Dense per-sample losses of agent 0 from the one-hot reference forward (independent of the kernels):
    (loss_sr, loss_reward) with the SR loss = sum over actions of the MSE over that action's samples."""
    nets, tgt, lay = agent.networks, agent.target_networks, agent.networks.layout
    loss = agent.loss_module
    k = node.shape[1]
    psi_next = torch.stack([_reference_sr(nets, tgt.sr_flat, next_node[0], a) for a in range(4)])  # (A, K, n)
    best = torch.stack([_reference_reward(nets, psi_next[a]) for a in range(4)]).argmax(0)
    boot = psi_next[best, torch.arange(k)]
    if not loss.ignore_terminal:
        boot = boot * (~terminal[0]).to(boot.dtype)[:, None]
    feat = next_node[0] if loss.follow_up_state else node[0]
    y = torch.nn.functional.one_hot(feat, lay.n).to(boot.dtype) + loss.gamma * boot
    total = 0.0
    for a in range(4):
        sel = action[0] == a
        if sel.any():
            out = _reference_sr(nets, nets.sr_flat.detach(), node[0][sel], a)
            total = total + (out - y[sel]).pow(2).mean()
    pred_r = _reference_reward(nets, torch.nn.functional.one_hot(next_node[0], lay.n).to(boot.dtype))
    return total, (pred_r - reward[0].to(pred_r.dtype)).pow(2).mean()


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"dtype": torch.float64, "reward_model": "linear"},
        {"ignore_terminal": False, "follow_up_state": True},
        {"dtype": torch.float64, "hidden": 8},
    ],
)
def test_hand_written_gradients_match_autograd_and_reference_losses(kw):
    b, n, k = 3, 7, 20
    agent = DynaDSR(n, seed=11, batch_size=(b,), **kw)
    dt = agent.networks.sr_flat.dtype
    gen = torch.Generator().manual_seed(3)
    s, s2 = torch.randint(0, n, (b, k), generator=gen), torch.randint(0, n, (b, k), generator=gen)
    a = torch.randint(0, 3, (b, k), generator=gen)  # action 3 never drawn: its networks get no step
    a[1, :4] = 3
    r = torch.randn(b, k, generator=gen)
    term = torch.rand(b, k, generator=gen) < 0.3
    td = TensorDict(
        {"node": s, "action": a, "next": {"node": s2, "reward": r[..., None], "terminated": term[..., None]}},
        [b, k],
    )
    out = agent.loss_module(td)
    (out["loss_sr"] + out["loss_reward"]).backward()
    loss_sr, loss_rw, g_sr, g_rw, active = agent.loss_module.gradients(s, a, r, s2, term)
    tol = 1e-10 if dt == torch.float64 else 1e-6
    assert torch.allclose(agent.networks.sr_flat.grad, g_sr, atol=tol, rtol=1e-5)
    assert torch.allclose(agent.networks.rw_flat.grad, g_rw, atol=tol, rtol=1e-5)
    expected_active = torch.stack([torch.bincount(a[i], minlength=4) > 0 for i in range(b)])
    assert torch.equal(active, expected_active) and active[1, 3] and not active[0, 3]
    ref_sr, ref_rw = _reference_losses(agent, s, a, r, s2, term)
    assert abs(loss_sr[0].item() - float(ref_sr)) < 1e-5 * max(1.0, float(ref_sr))
    assert abs(loss_rw[0].item() - float(ref_rw)) < 1e-5 * max(1.0, float(ref_rw))


def test_fixed_group_size_gives_same_update():
    """max_group pads every per-action group to a fixed size (the no-sync path used off CPU)."""
    gen = torch.Generator().manual_seed(1)
    s, a = torch.randint(0, 6, (2, 32), generator=gen), torch.randint(0, 4, (2, 32), generator=gen)
    s2, r = torch.randint(0, 6, (2, 32), generator=gen), torch.randn(2, 32, generator=gen)
    term = torch.zeros(2, 32, dtype=torch.bool)
    agent = DynaDSR(6, seed=0, batch_size=(2,), dtype=torch.float64)
    l1, _, g1, _, _ = agent.loss_module.gradients(s, a, r, s2, term)
    g1 = g1.clone()
    l2, _, g2, _, _ = agent.loss_module.gradients(s, a, r, s2, term, max_group=32)
    assert torch.allclose(l1, l2, atol=1e-12) and torch.allclose(g1, g2, atol=1e-12)


def test_unpadded_checkpoint_of_earlier_layout_loads():
    """Blocks saved before the row padding (length 2 n H + H^2 + 2 H + n) load into the padded layout."""
    agent = DynaDSR(5, seed=0)
    table = TransitionTable(5)
    _fill_chain(table, 5, all_right=False, goal_reward=1.0)
    _replay(agent, table, 10)
    lay = agent.networks.layout
    h, n = lay.hidden, 5
    raw_sr = 2 * n * h + h * h + 2 * h + n  # SR MLP: w1, b1, w2, b2, w3, b3
    raw_rw = n * h + h + h * h + h + h + 1  # reward MLP: w1, b1, w2, b2, w3, b3
    assert lay.sr_size % h == 0 and lay.sr_size - raw_sr < h and lay.rw_size - raw_rw < h
    old = {}
    for key, v in agent.state_dict().items():
        if key.endswith(("sr_flat", "optimizer_sr.exp_avg", "optimizer_sr.exp_avg_sq")):
            v = v[..., :raw_sr]
        elif key.endswith(("rw_flat", "optimizer_reward.exp_avg", "optimizer_reward.exp_avg_sq")):
            v = v[..., :raw_rw]
        old[key] = v.clone()
    fresh = DynaDSR(5, seed=1)
    fresh.load_state_dict(old)
    assert torch.equal(fresh.q_table(), agent.q_table())
    assert torch.equal(fresh.optimizer_sr.exp_avg, agent.optimizer_sr.exp_avg)


def test_action_networks_start_identical_and_grow_identically():
    """CoBeL-RL's clone(): the A online and A target networks start from one draw (also the input rows
    that growth adds); identical_init=False keeps the earlier separate draws (network 0 is the same)."""
    agent = DynaDSR(5, seed=3, batch_size=(2,))
    sr = agent.networks.sr_flat.detach()
    assert torch.equal(sr, sr[:, :1].expand_as(sr)) and torch.equal(agent.target_networks.sr_flat, sr)
    assert not torch.equal(sr[0], sr[1])  # agents still differ (seeds 3 and 4)
    old = DynaDSR(5, seed=3, batch_size=(2,), identical_init=False)
    old_sr = old.networks.sr_flat.detach()
    assert torch.equal(old_sr[:, 0], sr[:, 0]) and not torch.equal(old_sr[:, 1], old_sr[:, 0])
    agent.learn(torch.tensor([[0, 1]] * 2), torch.tensor([[0, 2]] * 2), torch.zeros(2, 2),
                torch.tensor([[1, 2]] * 2), None)  # fmt: skip
    agent.q_values(torch.tensor([7, 7]))  # grows to 10 states
    w1 = agent.networks.views()["sr_w1"]  # (B, A, n, H)
    assert agent.n_states == 10 and torch.equal(w1[:, :, 5:], w1[:, :1, 5:].expand_as(w1[:, :, 5:]))
    assert not torch.equal(w1[0, 0, :2], w1[0, 1, :2])  # trained rows moved apart
    assert torch.equal(agent.target_networks.views()["sr_w1"][:, :, 5:], w1[:, :, 5:])


def test_target_networks_have_no_reward_model_and_old_checkpoints_load():
    agent = DynaDSR(5, seed=0)
    assert agent.target_networks.rw_flat is None
    assert not any(k.startswith("target_networks.rw") for k in agent.state_dict())
    table = TransitionTable(5)
    _fill_chain(table, 5, all_right=False, goal_reward=1.0)
    _replay(agent, table, 5)
    old = dict(agent.state_dict())
    old["target_networks.rw_flat"] = agent.networks.rw_flat.detach().clone()  # written by earlier versions
    fresh = DynaDSR(5, seed=1)
    fresh.load_state_dict(old)  # strict
    assert torch.equal(fresh.q_table(), agent.q_table())
    assert torch.equal(fresh.target_networks.sr_flat, agent.target_networks.sr_flat)
    assert fresh.target_networks.rw_flat is None


@pytest.mark.parametrize("numba", [False, True])
def test_terminal_target_option_and_adam_eps(numba):
    """With ignore_terminal=False the target at a terminal (s, a, r, s') is phi(s) ("phi") or
    phi(s) + gamma phi(s') ("cobel", CoBeL-RL 3.0.1); both paths give the same update."""
    loss = DynaDSR(4, seed=0, ignore_terminal=False, terminal_target="cobel").loss_module
    node, nxt, term = (
        torch.tensor([[0, 1, 2]]),
        torch.tensor([[1, 3, 2]]),
        torch.tensor([[False, True, True]]),
    )
    y = loss.targets(node, nxt, term)
    assert torch.allclose(y[0, 1], torch.tensor([0.0, 1.0, 0.0, 0.9]))
    assert torch.allclose(y[0, 2], torch.tensor([0.0, 0.0, 1.9, 0.0]))  # self-loop: (1 + gamma) phi(s)
    loss.terminal_target = "phi"
    y_phi = loss.targets(node, nxt, term)
    assert torch.equal(y_phi[0, 0], y[0, 0]) and torch.allclose(
        y_phi[0, 1], torch.tensor([0.0, 1.0, 0.0, 0.0])
    )
    kw = dict(seed=0, ignore_terminal=False, terminal_target="cobel", adam_eps=1e-8, dtype=torch.float64)
    ref, fast = DynaDSR(4, backend="torch", **kw), DynaDSR(4, backend="numba" if numba else "torch", **kw)
    assert ref.optimizer_sr.eps == fast.optimizer_reward.eps == 1e-8
    for agent in (ref, fast):
        agent.learn(node, torch.tensor([[0, 1, 1]]), torch.tensor([[0.0, 1.0, 0.0]]), nxt, term)
    assert torch.allclose(ref.networks.sr_flat, fast.networks.sr_flat, rtol=0, atol=1e-12)
    assert DynaDSR(4).optimizer_sr.eps == 1e-7  # Keras's default
    with pytest.raises(ValueError, match="terminal_target"):
        DynaDSR(4, terminal_target="zero")
    with pytest.raises(ValueError, match="adam_eps"):
        DynaDSR(4, adam_eps=0.0)


@pytest.mark.parametrize("numba", [False, True])
def test_learn_rejects_bad_actions_and_shapes_on_both_paths(numba):
    """An action outside [0, 4) raises ValueError on the numba path too (it used to drop the sample
    silently), and 1-D input raises a ValueError naming the argument instead of a bare IndexError."""
    agent = DynaDSR(4, seed=0, backend="numba" if numba else "torch")
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    s, s2, r, t = (
        torch.tensor([[0, 1]]),
        torch.tensor([[1, 2]]),
        torch.zeros(1, 2),
        torch.zeros(1, 2, dtype=torch.bool),
    )
    for bad in (torch.tensor([[0, 4]]), torch.tensor([[-1, 0]])):
        with pytest.raises(ValueError, match=r"action: expected values in \[0, 4\)"):
            agent.learn(s, bad, r, s2, t)
    with pytest.raises(ValueError, match=r"node: expected shape \(B, K\) with B = 1"):
        agent.learn(s[0], torch.tensor([0, 0]), r[0], s2[0], t[0])
    with pytest.raises(ValueError, match="next_node: expected shape"):
        agent.learn(s, torch.tensor([[0, 0]]), r, s2[:, :1], t)
    for key, value in agent.state_dict().items():  # nothing was applied
        assert torch.equal(value, before[key]), key
    out = agent.learn(s, torch.tensor([[0, 3]]), r.unsqueeze(-1), s2, t.unsqueeze(-1))  # (B, K, 1) is fine
    assert out["loss_sr"].shape == (1,)
