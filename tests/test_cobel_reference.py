"""Dyna-DSR against a replay recorded with CoBeL-RL 3.0.1 itself (``benchmarks/record_cobel_replay.py``).

The recording holds CoBeL's initial weights, 8 consecutive replay batches of 32 drawn by CoBeL's memory on
its 7x7 open field, and the weights after them (float64). Fed the same weights and batches, ``DynaDSR.learn``
must give the same online, target and reward-model weights, on the torch path and on the numba path.
CoBeL-RL itself is not needed to run this test.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from torchrl_ratslam.agents import DynaDSR

DATA = Path(__file__).parent / "data"
TOL = 1e-12  # measured: <= 5.2e-15 on both paths (docs/agents.md, "Against CoBeL-RL")


def _load(name: str):
    path = DATA / f"{name}.safetensors"
    with safe_open(str(path), "pt") as f:
        meta = json.loads(f.metadata()["json"])
    return load_file(str(path)), meta


def _ours(t: dict, prefix: str, layer: str) -> torch.Tensor:
    """CoBeL's ``nn.Sequential`` (Linear(0), Tanh, Linear(2), Tanh, Linear(4)) -> our layer layout:
    ``w1 = W0.T, b1 = b0, w2 = W2.T, b2 = b2, w3 = W4.T, b3 = b4`` (ours multiply ``x @ w``)."""
    idx, kind = {"w1": (0, "weight"), "b1": (0, "bias"), "w2": (2, "weight"), "b2": (2, "bias"),
                 "w3": (4, "weight"), "b3": (4, "bias")}[layer]  # fmt: skip
    x = t[f"{prefix}.{idx}.{kind}"]
    return x.T if kind == "weight" else x


def _agent(t: dict, meta: dict, **kw) -> DynaDSR:
    kw = {
        "hidden": meta["hidden"],
        "gamma": meta["gamma"],
        "lr": meta["lr"],
        "tau": meta["tau"],
        "adam_eps": meta["eps"],
        "ignore_terminal": meta["ignore_terminality"],
        "terminal_target": "cobel",
        "dtype": torch.float64,
        **kw,
    }
    agent = DynaDSR(meta["states"], seed=0, **kw)
    with torch.no_grad():
        for nets in (agent.networks, agent.target_networks):
            v = nets.views()
            for layer in ("w1", "b1", "w2", "b2", "w3", "b3"):
                v["sr_" + layer][0].copy_(_ours(t, "init.sr", layer).expand_as(v["sr_" + layer][0]))
        v = agent.networks.views()
        for layer in ("w1", "b1", "w2", "b2"):
            v["rw_" + layer][0].copy_(_ours(t, "init.reward", layer))
        v["rw_w3"][0].copy_(t["init.reward.4.weight"][0])
        v["rw_b3"][0].copy_(t["init.reward.4.bias"])
    return agent


def _replay(agent: DynaDSR, t: dict) -> None:
    for r in range(t["batch.state"].shape[0]):
        agent.learn(
            t["batch.state"][r : r + 1],
            t["batch.action"][r : r + 1],
            t["batch.reward"][r : r + 1],
            t["batch.next_state"][r : r + 1],
            t["batch.cobel_terminal"][r : r + 1] == 0,  # CoBeL stores 1 - end_trial; unvisited pairs: 0
        )


def _max_diff(agent: DynaDSR, t: dict) -> dict[str, float]:
    """Largest absolute difference to CoBeL's final weights: online SR, target SR, reward model, Q."""
    out = {"online": 0.0, "target": 0.0, "reward": 0.0}
    for kind, nets in (("online", agent.networks), ("target", agent.target_networks)):
        v = nets.views()
        for a in range(4):
            for layer in ("w1", "b1", "w2", "b2", "w3", "b3"):
                ref = _ours(t, f"final.{kind}.{a}", layer)
                out[kind] = max(out[kind], float((v["sr_" + layer][0, a] - ref).abs().max()))
    v = agent.networks.views()
    refs = {layer: _ours(t, "final.reward", layer) for layer in ("w1", "b1", "w2", "b2")}
    refs["w3"], refs["b3"] = t["final.reward.4.weight"][0], t["final.reward.4.bias"]
    for layer, ref in refs.items():
        out["reward"] = max(out["reward"], float((v["rw_" + layer][0] - ref).abs().max()))
    out["q"] = float((agent.q_table() - t["final.q"]).abs().max())
    return out


@pytest.mark.parametrize("name", ["cobel_dsr_replay", "cobel_dsr_replay_terminal"])
def test_learn_reproduces_cobel_replay(name, backend):
    t, meta = _load(name)
    assert meta["cobel"] == "3.0.1" and meta["dtype"] == "float64" and meta["replays"] == 8
    agent = _agent(t, meta)
    assert agent.use_numba == (backend == "numba")
    _replay(agent, t)
    diff = _max_diff(agent, t)
    assert max(diff.values()) < TOL, diff
    # the replays moved the weights far beyond the tolerance (the comparison is not vacuous)
    moved = (t["final.online.0.0.weight"] - t["init.sr.0.weight"]).abs().max().item()
    assert moved > 1e-4, moved
    assert agent.optimizer_sr.steps.sum().item() == 32  # 8 replays x 4 action networks, all sampled


def test_each_cobel_option_matters(backend):
    """The recording tells the options apart: our defaults (Adam eps 1e-7; "phi" terminal target) do not
    reproduce CoBeL, so the test above would catch a regression of either option."""
    t, meta = _load("cobel_dsr_replay")
    agent = _agent(t, meta, adam_eps=1e-7)
    _replay(agent, t)
    assert _max_diff(agent, t)["online"] > 1e-4  # measured 1.6e-3
    t, meta = _load("cobel_dsr_replay_terminal")
    assert int((t["batch.cobel_terminal"] == 0).sum()) > 0 and not meta["ignore_terminality"]
    agent = _agent(t, meta, terminal_target="phi")
    _replay(agent, t)
    assert _max_diff(agent, t)["online"] > 1e-3  # measured 9.9e-3


def test_recording_is_small_and_documented():
    for name in ("cobel_dsr_replay", "cobel_dsr_replay_terminal"):
        assert (DATA / f"{name}.safetensors").stat().st_size < 1_000_000
        meta = json.loads((DATA / f"{name}.json").read_text())
        assert meta["eps"] == 1e-8 and meta["lr"] == 1e-3 and meta["gamma"] == 0.9 and meta["tau"] == 0.01
