"""The factory's configs: defaults equal the agent / policy classes' own, the yaml files spell out the
same values, and every field is range-checked at construction with an error naming it."""

from __future__ import annotations

import inspect
import re
from dataclasses import fields
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

import torchrl_ratslam
from torchrl_ratslam.agents import (
    DQNAgent,
    DynaDSR,
    DynaQ,
    EpsilonGreedy,
    InhibitionGreedy,
    Softmax,
    TabularSR,
    TransitionTable,
    make_fifo_buffer,
    make_table_buffer,
)
from torchrl_ratslam.agents.base import NodeAgent
from torchrl_ratslam.agents.factory import AgentConfig, PolicyConfig, build_agent, build_policy
from torchrl_ratslam.agents.policies import ActionPolicy

CONF = Path(torchrl_ratslam.__file__).parent / "conf"


def _defaults(fn) -> dict:
    return {
        k: p.default
        for k, p in inspect.signature(fn).parameters.items()
        if p.default is not inspect.Parameter.empty
    }


#: config field -> the constructor parameter it feeds (same name unless given)
_AGENT_TARGETS = {
    TabularSR: ("gamma",),
    DynaQ: ("gamma",),
    DynaDSR: (
        "gamma",
        "lr",
        "tau",
        "hidden",
        "reward_model",
        "follow_up_state",
        "terminal_target",
        "adam_eps",
        "identical_init",
        "seed",
    ),  # fmt: skip
    DQNAgent: ("gamma", "lr", "tau", "hidden", "double_dqn", "seed"),
    NodeAgent: ("grow",),  # the tabular agents and DynaDSR pass it on
    TransitionTable: ("replay_states", "unvisited_terminal", "max_nodes"),
}


def test_agent_config_defaults_equal_the_constructors_defaults():
    cfg = AgentConfig()
    for cls, names in _AGENT_TARGETS.items():
        own = _defaults(cls.__init__)
        for name in names:
            if name == "seed":  # null: the run's seed in the main job, the class's 0 when built alone
                assert cfg.seed is None and own["seed"] == 0, cls.__name__
                continue
            assert getattr(cfg, name) == own[name], (cls.__name__, name)
    # fields the factory passes under another name, or resolves per class
    assert _defaults(make_fifo_buffer) == {
        "capacity": cfg.memory_capacity,
        "batch_size": 32,
        "seed": 0,
        "device": None,
    }
    assert _defaults(make_table_buffer)["batch_size"] == cfg.replay_batch_size
    for cls in (TabularSR, DynaQ, DynaDSR, DQNAgent):
        assert _defaults(cls.__init__)["dtype"] == torch.float32 and cfg.dtype == "float32"
    assert cfg.alpha is None and cfg.ignore_terminal is None  # null: the class's own default, checked below
    for name, cls in (("tabular_sr", TabularSR), ("dyna_q", DynaQ), ("dyna_dsr", DynaDSR)):
        agent, own = build_agent({"name": name}, 4), _defaults(cls.__init__)
        assert agent.loss_module.ignore_terminal if name == "dyna_dsr" else agent.ignore_terminal is False
        assert own["ignore_terminal"] is (name == "dyna_dsr")
        if name != "dyna_dsr":
            assert agent.alpha == own["alpha"]
    assert isinstance(build_agent({}, 4), DynaDSR)  # default name


def test_policy_config_defaults_equal_the_constructors_defaults():
    cfg = PolicyConfig()
    assert cfg.epsilon == _defaults(EpsilonGreedy.__init__)["epsilon"]
    assert cfg.beta == _defaults(Softmax.__init__)["beta"]
    inhib = _defaults(InhibitionGreedy.__init__)
    for name in ("epsilon", "beta", "inhibition", "decay", "max_nodes"):
        assert getattr(cfg, name) == inhib[name], name
    base = _defaults(ActionPolicy.__init__)
    assert cfg.mask_key == base["mask_key"] and cfg.seed is None and base["seed"] == 0
    assert cfg.tau is None and isinstance(build_policy({}), EpsilonGreedy)
    assert build_policy({}).seed == 0 and build_policy({"seed": 4}).seed == 4  # null alone: the class's 0
    assert build_policy({"seed": 4}, seed=9).seed == 9  # the caller's seed (the main job's) wins


@pytest.mark.parametrize("group,cls", [("agent", AgentConfig), ("policy", PolicyConfig)])
def test_yaml_files_spell_out_the_defaults(group, cls):
    """Every value in the shipped yaml files is the config's default (``ignore_terminal``, null by
    default: the agent class's own, which the yaml files write out)."""
    default = cls()
    classes = {"dyna_dsr": DynaDSR, "dyna_q": DynaQ, "tabular_sr": TabularSR}
    resolved = {(k, "ignore_terminal"): _defaults(c.__init__)["ignore_terminal"] for k, c in classes.items()}
    for path in sorted((CONF / group).glob("*.yaml")):
        for key, value in OmegaConf.to_container(OmegaConf.load(path)).items():
            if key == "name":
                continue
            assert value == resolved.get((path.stem, key), getattr(default, key)), (path.name, key)


@pytest.mark.parametrize(
    "group,cls,key,value,expected",
    [
        ("agent", AgentConfig, "gamma", 1.0, "a number >= 0.0 and < 1.0"),
        ("agent", AgentConfig, "tau", 0.0, "a number > 0.0 and <= 1.0"),
        ("agent", AgentConfig, "lr", -1e-3, "a number > 0.0"),
        ("agent", AgentConfig, "hidden", 0, "an integer >= 1"),
        ("agent", AgentConfig, "hidden", 2.5, "an integer"),
        ("agent", AgentConfig, "replays_per_step", -1, "an integer >= 0"),
        ("agent", AgentConfig, "alpha", 0.0, "null or a number > 0.0 and <= 1.0"),
        ("agent", AgentConfig, "grow", 1, "a bool"),
        ("agent", AgentConfig, "memory", "ring", "one of ['table', 'fifo']"),
        ("agent", AgentConfig, "gamma", None, "a value, not null"),
        ("policy", PolicyConfig, "epsilon", 1.5, "a number >= 0.0 and <= 1.0"),
        ("policy", PolicyConfig, "decay", -0.1, "a number >= 0.0 and <= 1.0"),
        ("policy", PolicyConfig, "beta", float("nan"), "a finite number"),
        ("policy", PolicyConfig, "mask_key", 3, "a string"),
        ("policy", PolicyConfig, "name", "boltzmann", "one of"),
    ],
)
def test_fields_are_range_checked_at_construction(group, cls, key, value, expected):
    with pytest.raises(ValueError, match=rf"^{group}\.{key} = .*: expected {re.escape(expected)}") as err:
        cls(**{key: value})
    assert str(err.value).endswith(")")  # the field's documentation closes the message
    assert all(f.metadata.get("doc") for f in fields(cls))  # every field documented


def test_integral_floats_are_integers_and_valid_values_pass():
    cfg = AgentConfig(hidden=16.0, replay_batch_size=8, alpha=1.0, tau=1.0, ignore_terminal=False)
    assert cfg.hidden == 16 and isinstance(cfg.hidden, int)
    assert PolicyConfig(epsilon=0, beta=10, tau=0.0).beta == 10
