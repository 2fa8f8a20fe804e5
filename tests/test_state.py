"""The state container: declared fields, grow-by-doubling, trimmed saves, checked loads, clear, merge."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_ratslam.state import Field, StateSpec, grow_dim, state_fields

SPEC = StateSpec(
    "Toy",
    {
        "pos": Field(("B", "N", 2), doc="positions"),
        "tag": Field(("B", "N"), "int64", fill=-1, minimum=0),
        "n": Field(("B",), "int64", count_of="N"),
        "src": Field(("B", "L"), "int64", minimum=0, index_of="n"),
        "m": Field(("B",), "int64", count_of="L"),
        "cur": Field(("B",), "int64", fill=-1, minimum=-1, index_of="n"),
        "grid": Field(("B", "X"), "float64"),
        "late": Field(("B",), "bool", optional=True),
        "cache": Field(("B",), saved=False),
    },
    slots={"N": "n", "L": "m"},
)


def _filled() -> dict[str, torch.Tensor]:
    s = SPEC.allocate(2, {"N": 4, "L": 2, "X": 3})
    s["pos"][0, :3] = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    s["tag"][0, :3] = torch.tensor([7, 8, 9])
    s["n"] = torch.tensor([3, 1])
    s["tag"][1, 0] = 5
    s["src"][0, :2] = torch.tensor([0, 2])
    s["m"] = torch.tensor([2, 0])
    s["cur"] = torch.tensor([2, -1])
    return s


@given(have=st.integers(1, 40), need=st.integers(0, 200))
@settings(max_examples=60, deadline=None)
def test_grow_dim_follows_the_one_capacity_rule_and_keeps_the_contents(have, need):
    t = torch.arange(have * 2).reshape(2, have)
    g = grow_dim(t, 1, need, fill=-7)
    expect = have if need <= have else max(2 * have, need)  # double, or exactly the need
    assert g.shape == (2, expect)
    assert torch.equal(g[:, :have], t)
    assert bool((g[:, have:] == -7).all())


def test_allocate_fills_and_grow_moves_every_field_of_the_dimension():
    s = SPEC.allocate(2, {"N": 2, "L": 1, "X": 3})
    assert s["tag"].tolist() == [[-1, -1], [-1, -1]] and s["cur"].tolist() == [-1, -1]
    assert s["grid"].dtype == torch.float64 and s["pos"].dtype == torch.float32
    s["tag"][1, 1] = 4
    s.grow("N", 3)  # 2 -> 4
    assert s.size("N") == 4
    s.grow("N", 9)  # doubling is not enough: exactly 9
    assert s.size("N") == 9 and s["pos"].shape == (2, 9, 2) and s["tag"].shape == (2, 9)
    assert s["tag"][1].tolist() == [-1, 4] + [-1] * 7
    assert s.size("L") == 1  # other slot dimension untouched


def test_state_dict_trims_to_the_largest_count_and_round_trips():
    s = _filled()
    sd = s.state_dict()
    assert "cache" not in sd  # unsaved field
    assert sd["pos"].shape == (2, 3, 2) and sd["src"].shape == (2, 2) and sd["grid"].shape == (2, 3)
    sd["pos"][0, 0, 0] = 99.0  # a copy
    assert float(s["pos"][0, 0, 0]) == 1.0
    t = SPEC.allocate(2, {"N": 16, "L": 2, "X": 3})
    t.load_state_dict(s.state_dict())
    assert t.size("N") == 16  # the larger of the saved and the initial capacity
    for k, v in s.state_dict().items():
        assert torch.equal(t.state_dict()[k], v), k


@pytest.mark.parametrize(
    "key,bad,message",
    [
        ("pos", torch.zeros(2, 3), r"'pos' has shape \(2, 3\): expected \(2, N, 2\)"),
        ("tag", torch.zeros(2, 2, dtype=torch.int64), r"'tag' has shape \(2, 2\): expected \(2, 3\)"),
        ("pos", torch.zeros(2, 3, 2, dtype=torch.int64), "'pos' has dtype torch.int64: expected a floating"),
        ("tag", torch.zeros(2, 3), "'tag' has dtype torch.float32: expected torch.int64"),
        ("grid", torch.zeros(2, 4, dtype=torch.float64), r"'grid' has shape \(2, 4\): expected \(2, 3\)"),
        ("n", torch.tensor([4, 1]), "'n' = 4 exceeds the 3 stored slots of 'N'"),
        ("n", torch.tensor([-1, 1]), "'n' has negative counts"),
        ("src", torch.tensor([[0, 3], [0, 0]]), "'src' refers to entries that do not exist"),
        ("cur", torch.tensor([3, -1]), "'cur' refers to entries that do not exist"),
        ("cur", torch.tensor([0, -2]), "'cur' has values below -1"),
        ("tag", torch.tensor([[7, -1, 9], [5, 0, 0]]), "'tag' has values below 0"),
        ("pos", torch.full((2, 3, 2), float("nan")), "'pos' contains non-finite values"),
        ("cur", [2, -1], "'cur' is a list: expected a tensor"),
    ],
)
def test_bad_states_are_refused_by_name_and_change_nothing(key, bad, message):
    s = _filled()
    good = s.state_dict()
    target = SPEC.allocate(2, {"N": 4, "L": 2, "X": 3})
    before = target.state_dict()
    with pytest.raises(ValueError, match=message):
        target.load_state_dict({**good, key: bad})
    assert all(torch.equal(before[k], v) for k, v in target.state_dict().items())


def test_unused_slots_are_not_checked_and_missing_or_unknown_keys_are_named():
    s = _filled()
    good = s.state_dict()
    tag = good["tag"].clone()
    tag[1, 2] = -5  # stream 1 has one experience: slot 2 is padding
    target = SPEC.allocate(2, {"N": 1, "L": 1, "X": 3})
    target.load_state_dict({**good, "tag": tag})
    with pytest.raises(ValueError, match="missing key 'src'"):
        target.load_state_dict({k: v for k, v in good.items() if k != "src"})
    with pytest.raises(ValueError, match="unknown key 'cache'"):
        target.load_state_dict({**good, "cache": torch.zeros(2)})
    del good["late"]  # optional: states written before it existed load with its fill value
    target.load_state_dict(good)
    assert target["late"].tolist() == [False, False]


def test_reset_streams_and_append_slots():
    s = _filled()
    s.reset_streams(torch.tensor([False, True]), ("tag", "n", "cur"))
    assert s["n"].tolist() == [3, 0] and s["tag"][1].tolist() == [-1] * 4 and s["tag"][0, 0] == 7
    a, b = _filled(), _filled()
    offsets = a.append_slots(b, "N")
    assert offsets.tolist() == [3, 1] and a["n"].tolist() == [6, 2]
    assert a["tag"][0, :6].tolist() == [7, 8, 9, 7, 8, 9] and a["tag"][1, :2].tolist() == [5, 5]
    assert torch.equal(a["pos"][0, 3:6], b["pos"][0, :3])
    assert a["m"].tolist() == [2, 0]  # other slot dimensions untouched (ids are the caller's to shift)


def test_state_fields_decorator_reads_and_assigns_the_container():
    @state_fields(SPEC)
    class Owner:
        def __init__(self):
            self.state = SPEC.allocate(1, {"N": 2, "L": 1, "X": 1})

    o = Owner()
    o.n = torch.tensor([1])
    assert o.state["n"] is o.n and "positions" in Owner.pos.__doc__


def test_the_agents_grow_by_the_same_rule():
    from torchrl_ratslam.agents import growth
    from torchrl_ratslam.state import grown_capacity

    assert growth.grown_capacity is grown_capacity
    assert [grown_capacity(4, n) for n in (3, 4, 5, 8, 9, 20)] == [4, 4, 8, 8, 9, 20]
