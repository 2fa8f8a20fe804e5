"""The (state, action) table memory, its replay-buffer face, and the counter-based random streams."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_ratslam.agents import BatchedRNG, TransitionTable, make_fifo_buffer, make_table_buffer
from torchrl_ratslam.agents.memory import memory_extend, memory_sample
from torchrl_ratslam.agents.rng import splitmix64

M64 = (1 << 64) - 1


def _py_splitmix(x: int) -> int:
    z = (x + 0x9E3779B97F4A7C15) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def test_splitmix_matches_reference():
    xs = [0, 1, 12345, (1 << 63) + 5, M64]
    signed = [x - (1 << 64) if x >= (1 << 63) else x for x in xs]
    got = splitmix64(torch.tensor(signed, dtype=torch.int64)).tolist()
    assert [g & M64 for g in got] == [_py_splitmix(x) for x in xs]


def test_rng_rows_are_independent_streams():
    rng = BatchedRNG([5, 6, 7])
    a, b = rng.uniform(4), rng.uniform(2, 3)
    single = BatchedRNG([6])
    assert torch.equal(single.uniform(4)[0], a[1]) and torch.equal(single.uniform(2, 3)[0], b[1])
    u = BatchedRNG(list(range(200))).uniform(500)
    assert 0.0 <= u.min() and u.max() < 1.0 and abs(u.mean().item() - 0.5) < 0.005


def _step(node, action, next_node, reward, term=False):
    b = len(node)
    return TensorDict(
        {
            "node": torch.tensor(node).view(b, 1),
            "action": torch.tensor(action).view(b, 1),
            "next": {
                "node": torch.tensor(next_node).view(b, 1),
                "reward": torch.tensor(reward, dtype=torch.float32).view(b, 1, 1),
                "terminated": torch.full((b, 1, 1), term),
                "done": torch.full((b, 1, 1), term),
            },
        },
        [b, 1],
    )


def test_table_reward_rate_latest_next_state_and_self_loops():
    t = TransitionTable(4, batch_size=(2,))
    t.write_tensordict(_step([0, 1], [1, 2], [1, 0], [1.0, 2.0]))
    t.write_tensordict(_step([0, 1], [1, 2], [2, 0], [0.0, 2.0], term=True))
    assert t.reward[0, 0, 1].item() == pytest.approx(0.9 + 0.9 * (0.0 - 0.9))  # 0.09
    assert t.reward[1, 1, 2].item() == pytest.approx(1.8 + 0.9 * (2.0 - 1.8))  # 1.98
    assert t.next_node[0, 0, 1].item() == 2 and bool(t.terminal[0, 0, 1])
    assert t.next_node[0, 3].tolist() == [3, 3, 3, 3] and t.reward[0, 3].abs().sum() == 0  # self-loops
    assert t.num_states.tolist() == [3, 2]


def test_table_grows_keeping_entries_and_rejects_bad_input():
    t = TransitionTable(2)
    t.write(
        torch.tensor([0]), torch.tensor([3]), torch.tensor([1.0]), torch.tensor([1]), torch.tensor([False])
    )
    t.write(
        torch.tensor([1]), torch.tensor([0]), torch.tensor([0.0]), torch.tensor([6]), torch.tensor([False])
    )
    assert t.capacity >= 7 and t.next_node[0, 0, 3] == 1 and t.next_node[0, 6, 2] == 6
    before = t.next_node.clone()
    with pytest.raises(ValueError, match="action"):
        t.write(
            torch.tensor([0]),
            torch.tensor([4]),
            torch.tensor([0.0]),
            torch.tensor([1]),
            torch.tensor([False]),
        )
    assert torch.equal(before, t.next_node)
    with pytest.raises(ValueError, match="max_nodes"):
        TransitionTable(2, grow=False).write(
            torch.tensor([0]),
            torch.tensor([0]),
            torch.tensor([0.0]),
            torch.tensor([5]),
            torch.tensor([False]),
        )


def test_sampler_uniform_over_known_pairs_only():
    t = TransitionTable(64, batch_size=(2,))
    t.num_states.copy_(torch.tensor([3, 5]))
    rb = make_table_buffer(t, batch_size=6000, seed=1)
    s = rb.sample()
    assert s.batch_size == (2, 6000)
    flat = s["node"] * 4 + s["action"]
    f0 = torch.bincount(flat[0], minlength=12).double() / 6000
    f1 = torch.bincount(flat[1], minlength=20).double() / 6000
    assert f0.numel() == 12 and f1.numel() == 20  # never beyond the known states
    assert (f0 - 1 / 12).abs().max() < 0.02 and (f1 - 1 / 20).abs().max() < 0.02
    assert torch.equal(s["next", "node"], s["node"])  # unvisited: self-loops


def test_replay_buffer_roundtrip_and_state_dict():
    t = TransitionTable(8, batch_size=(2,))
    rb = make_table_buffer(t, batch_size=16, seed=0)
    rb.extend(_step([0, 2], [0, 3], [1, 5], [0.5, -1.0]))
    s = rb.sample()
    hit = (s["node"] == 0) & (s["action"] == 0)
    assert (s["next", "node"][0][hit[0]] == 1).all()
    rb2 = make_table_buffer(TransitionTable(8, batch_size=(2,)), batch_size=16, seed=0)
    rb2.load_state_dict(rb.state_dict())
    assert torch.equal(rb2.storage.table.next_node, t.next_node)
    assert torch.equal(rb2.sample()["node"], rb.sample()["node"])  # sampler stream restored


def test_fifo_buffer_layout():
    rb = make_fifo_buffer(10, batch_size=4)
    for k in range(3):
        memory_extend(rb, _step([k, 10 + k], [0, 1], [k + 1, 11 + k], [0.0, 0.0]), torch.Size([2]))
    s = memory_sample(rb, torch.Size([2]))
    assert s.batch_size == (2, 4)
    assert (s["node"][0] < 10).all() and (s["node"][1] >= 10).all()  # each agent sees its own data


def _py_uniform(seed: int, stream: int, counter: int, index: int) -> float:
    """Draw ``index`` (0-based) of call ``counter`` of a stream, from the SplitMix64 definition in rng.py."""
    golden, mul1, stream_mul = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0xD1B54A32D192ED03
    base = _py_splitmix((seed * golden + ((stream * stream_mul) & M64)) & M64)
    base = _py_splitmix(base ^ ((counter * mul1) & M64))
    word = _py_splitmix((base + (index + 1) * golden) & M64)
    return (word >> 11) * 2.0**-53


def test_rng_prefetched_blocks_equal_the_counter_definition():
    rng = BatchedRNG([3, 9], stream=7)
    calls = [4, 4, 2, 4, 4, 4]  # size changes drop the prefetched block
    counter = 0
    for i, size in enumerate(calls * 3):
        if i == 8:
            rng.counter.add_(5)  # edited from outside: the block must be recomputed
            counter += 5
        if i == 13:
            state = {k: v.clone() for k, v in rng.state_dict().items()}
            state["counter"] += 2
            rng.load_state_dict(state)
            counter += 2
        u = rng.uniform(size)
        expected = [[_py_uniform(s, 7, counter, j) for j in range(size)] for s in (3, 9)]
        assert u.tolist() == expected, i
        counter += 1
    assert rng.counter.tolist() == [counter, counter]


def test_table_write_with_inactive_agents_leaves_them_untouched():
    t = TransitionTable(4, batch_size=(3,))
    t.write(
        torch.tensor([0, 1, 2]),
        torch.tensor([1, 1, 1]),
        torch.tensor([1.0, 1.0, 1.0]),
        torch.tensor([1, 2, 3]),
        torch.tensor([False, True, False]),
        active=torch.tensor([True, False, True]),
    )
    expected_r = torch.tensor([[0.9, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0.9, 0]])
    assert torch.allclose(t.reward[:, :, 1], expected_r)
    assert t.next_node[0, 0, 1] == 1 and t.next_node[1, 1, 1] == 1 and t.next_node[2, 2, 1] == 3
    assert not t.terminal.any() and t.visited.sum() == 2 and t.num_states.tolist() == [2, 0, 4]
    flat = torch.tensor([[1, 5], [5, 0], [9, 9]])  # pairs (s, a) = (0, 1), (1, 1), (2, 1)
    g = t.gather(flat)
    assert g["node"].tolist() == [[0, 1], [1, 0], [2, 2]] and g["action"].tolist() == [[1, 1], [1, 0], [1, 1]]
    assert g["next_node"].tolist() == [[1, 1], [1, 0], [3, 3]]
    assert g["reward"].tolist() == [[pytest.approx(0.9), 0.0], [0.0, 0.0], [pytest.approx(0.9)] * 2]


def test_replay_states_all_samples_every_state_from_the_first_replay():
    """CoBeL-RL's memory: uniform over all max_nodes x 4 pairs from the first replay, not only the known
    ones; the default keeps to the states known so far (highest index seen + 1)."""
    known, every = (
        TransitionTable(49, batch_size=(2,)),
        TransitionTable(49, batch_size=(2,), replay_states="all"),
    )
    for t in (known, every):
        t.write_tensordict(_step([0, 3], [0, 1], [1, 4], [0.0, 0.0]))
    assert known.replay_pairs().tolist() == [8, 20] and every.replay_pairs().tolist() == [196, 196]
    s = make_table_buffer(every, batch_size=20000, seed=2).sample()
    freq = torch.bincount((s["node"] * 4 + s["action"]).reshape(-1), minlength=196).double() / 40000
    assert freq.numel() == 196 and (freq - 1 / 196).abs().max() < 0.003
    assert int(make_table_buffer(known, batch_size=20000).sample()["node"].max()) == 4
    assert len(make_table_buffer(TransitionTable(49, replay_states="all")).storage) == 196  # empty table
    every.write_tensordict(_step([60, 0], [0, 0], [61, 1], [0.0, 0.0]))  # growth past max_nodes: known
    assert every.replay_pairs().tolist() == [62 * 4, 196]
    with pytest.raises(ValueError, match="replay_states"):
        TransitionTable(4, replay_states="visited")


def test_unvisited_pairs_terminal_option():
    t = TransitionTable(3, unvisited_terminal=True)
    assert bool(t.terminal.all())
    t.write(
        torch.tensor([0]), torch.tensor([0]), torch.tensor([0.0]), torch.tensor([1]), torch.tensor([False])
    )
    assert not bool(t.terminal[0, 0, 0]) and bool(t.terminal[0, 0, 1:].all())
    t.grow(6)
    assert bool(t.terminal[0, 3:].all())
    t.reset()
    assert bool(t.terminal.all())
    assert not bool(TransitionTable(3).terminal.any())  # default: unvisited pairs are not terminal


def test_factory_memory_options():
    from torchrl_ratslam.agents import build_memory

    rb = build_memory({"replay_states": "all", "unvisited_terminal": True}, n_states=25, batch_size=(2,))
    table = rb.storage.table
    assert table.replay_states == "all" and table.replay_pairs().tolist() == [100, 100]
    assert bool(table.terminal.all())
    default = build_memory({"name": "dyna_dsr"}, n_states=25).storage.table
    assert default.replay_states == "known" and not bool(default.terminal.any())
    with pytest.raises(ValueError, match="agent.replay_states"):
        build_memory({"replay_states": "everything"}, n_states=4)
