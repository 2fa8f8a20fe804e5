"""Typed agent/policy configs and the ``build_agent`` / ``build_policy`` helpers for hydra config nodes.

Both configs are declared like :class:`~torchrl_ratslam.ratslam.RatSLAMConfig`: every field carries its
documentation and its valid range or choices (:func:`_field`, :func:`_choice`) and is checked when the
config is built, with an error naming ``agent.<field>`` / ``policy.<field>`` and what was expected.
Defaults are the agent and policy classes' own (a test checks they agree); ``None`` where a field's
default depends on the agent class.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch

from torchrl_ratslam.config_fields import check_fields, choice_field, config_field

from .base import NodeAgent
from .dqn import DQNAgent
from .dyna_dsr import TERMINAL_TARGETS, DynaDSR
from .memory import REPLAY_STATES
from .policies import ActionPolicy, EpsilonGreedy, Greedy, InhibitionGreedy, Softmax, TrueExploration
from .tabular import DynaQ, TabularSR

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_AGENTS = ("tabular_sr", "dyna_dsr", "dyna_q", "dqn")
_POLICIES = ("greedy", "epsilon_greedy", "softmax", "inhibition_greedy")


_field = config_field  # the package's one declaration style (torchrl_ratslam.config_fields)
_choice = choice_field


@dataclass
class AgentConfig:
    """Agent config (hydra group ``agent``); every field is checked at construction.

    Example:
        >>> build_agent({"name": "dyna_q", "alpha": 0.5}, n_states=10).alpha
        0.5
        >>> build_agent({"name": "dyna_q"}, n_states=10).alpha  # None: the agent class's own default
        0.9
        >>> build_agent({"name": "tabular_sr"}, n_states=10).alpha
        0.1
        >>> AgentConfig(gamma=1.0)
        Traceback (most recent call last):
        ...
        ValueError: agent.gamma = 1.0: expected a number >= 0.0 and < 1.0 (discount)
    """

    name: str = _choice("dyna_dsr", "agent class", _AGENTS)
    gamma: float = _field(0.9, "discount", lo=0.0, hi=1.0, hi_open=True)
    alpha: float | None = _field(
        None, "tabular learning rate; null: the class's own (TabularSR 0.1, DynaQ 0.9)", lo=0.0, hi=1.0,
        lo_open=True,
    )  # fmt: skip
    lr: float = _field(1e-3, "Adam learning rate (dyna_dsr, dqn)", lo=0.0, lo_open=True)
    tau: float = _field(0.01, "soft target update rate (dyna_dsr, dqn)", lo=0.0, hi=1.0, lo_open=True)
    hidden: int = _field(64, "hidden units per layer (dyna_dsr, dqn)", lo=1)
    reward_model: str = _choice(
        "mlp", "dyna_dsr reward model: mlp (n-H-H-1) | linear (Q = psi . w)", ("mlp", "linear")
    )
    ignore_terminal: bool | None = _field(
        None, "bootstrap at terminal transitions too; null: the class's own (dyna_dsr True, tabular False)"
    )
    follow_up_state: bool = _field(False, "dyna_dsr: phi(s') in place of phi(s) in the SR target")
    terminal_target: str = _choice(
        "phi", "dyna_dsr, with ignore_terminal=false: phi | cobel (phi(s) + gamma phi(s'))", TERMINAL_TARGETS
    )
    adam_eps: float = _field(
        1e-7, "dyna_dsr Adam eps (Keras's 1e-7; CoBeL-RL's torch: 1e-8)", lo=0.0, lo_open=True
    )
    identical_init: bool = _field(True, "dyna_dsr: all action networks start from one draw (CoBeL-RL)")
    double_dqn: bool = _field(False, "dqn: double DQN targets")
    dtype: str = _choice("float32", "float dtype of the agent's tensors", tuple(_DTYPES))
    grow: bool = _field(True, "grow the node capacity when a larger node arrives (not dqn)")
    replay_batch_size: int = _field(32, "transitions per replay", lo=1)
    replays_per_step: int = _field(1, "replays per env step", lo=0)
    memory: str = _choice("table", "replay memory: table ((state, action) table) | fifo", ("table", "fifo"))
    memory_capacity: int = _field(10000, "fifo memory: transitions kept", lo=1)
    replay_states: str = _choice(
        "known", "table: replay the states known so far | all (max_nodes states, CoBeL-RL)", REPLAY_STATES
    )
    unvisited_terminal: bool = _field(False, "table: unvisited pairs count as terminal (CoBeL-RL)")
    seed: int | None = _field(None, "seed of agent 0 (agent b: seed + b); null: the run's seed (0 alone)")
    max_nodes: int = _field(64, "node capacity of the dqn network (no growth) and of the training run", lo=1)

    def __post_init__(self) -> None:
        check_fields(self, "agent")


@dataclass
class PolicyConfig:
    """Policy config (hydra group ``policy``); every field is checked at construction. ``tau`` not null
    wraps the policy in true exploration (thesis 5.1).

    Example:
        >>> type(build_policy({"name": "inhibition_greedy", "beta": 10, "tau": 0.5})).__name__
        'TrueExploration'
    """

    name: str = _choice("epsilon_greedy", "policy class", _POLICIES)
    epsilon: float = _field(0.3, "epsilon_greedy, inhibition_greedy: exploration probability", lo=0.0, hi=1.0)
    beta: float = _field(5.0, "softmax, inhibition_greedy: inverse temperature", lo=0.0)
    inhibition: float = _field(-5.0, "inhibition_greedy: I[s, a] after choosing a in s")
    decay: float = _field(0.98, "inhibition_greedy: I <- decay * I every step", lo=0.0, hi=1.0)
    tau: float | None = _field(None, "true-exploration probability; null: off", lo=0.0, hi=1.0)
    mask_key: str = _field("action_mask", "tensordict key of the boolean action mask")
    seed: int | None = _field(None, "seed of row 0 (row b: seed + b); null: the run's seed (0 alone)")
    max_nodes: int = _field(64, "inhibition_greedy: initial node capacity of I", lo=1)

    def __post_init__(self) -> None:
        check_fields(self, "policy")


def _to_dict(cfg: Any) -> dict:
    if cfg is None:
        return {}
    if isinstance(cfg, (AgentConfig, PolicyConfig)):
        return {f.name: getattr(cfg, f.name) for f in fields(cfg)}
    try:  # omegaconf DictConfig without importing it at module load
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return dict(OmegaConf.to_container(cfg, resolve=True))
    except ImportError:  # pragma: no cover
        pass
    if isinstance(cfg, Mapping):
        return dict(cfg)
    raise ValueError(f"config: expected a mapping, dataclass or DictConfig, got {type(cfg).__name__}")


def _parse(cls, cfg: Any, group: str):
    d = _to_dict(cfg)
    d.pop("_target_", None)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{group}: unknown key(s) {unknown}; expected some of {sorted(names)}")
    return cls(**d)


def agent_config(cfg: Any) -> AgentConfig:
    """Validate an agent config node into an :class:`AgentConfig` (raises ``ValueError`` naming the key)."""
    return _parse(AgentConfig, cfg, "agent")


def policy_config(cfg: Any) -> PolicyConfig:
    """Validate a policy config node into a :class:`PolicyConfig`."""
    return _parse(PolicyConfig, cfg, "policy")


def build_agent(cfg: Any, n_states: int, *, batch_size=(), seed: int | None = None, device=None) -> NodeAgent:
    """Agent from a hydra ``agent`` node: ``n_states`` initial capacity, ``batch_size`` () or (B,) agents,
    ``seed`` overrides ``cfg.seed`` (agent b uses ``seed + b``)."""
    c = agent_config(cfg)
    s = int(seed) if seed is not None else (c.seed or 0)
    common = {"batch_size": batch_size, "device": device}
    # null fields: the agent class's own default
    class_default = {k: v for k, v in (("ignore_terminal", c.ignore_terminal),) if v is not None}
    dtype = _DTYPES[c.dtype]
    if c.name in ("tabular_sr", "dyna_q"):
        if c.alpha is not None:
            class_default["alpha"] = c.alpha
        return (TabularSR if c.name == "tabular_sr" else DynaQ)(
            n_states, gamma=c.gamma, dtype=dtype, grow=c.grow, **class_default, **common
        )
    if c.name == "dyna_dsr":
        return DynaDSR(
            n_states,
            seed=s,
            gamma=c.gamma,
            lr=c.lr,
            tau=c.tau,
            hidden=c.hidden,
            reward_model=c.reward_model,
            follow_up_state=c.follow_up_state,
            terminal_target=c.terminal_target,
            adam_eps=c.adam_eps,
            identical_init=c.identical_init,
            dtype=dtype,
            grow=c.grow,
            **class_default,
            **common,
        )
    return DQNAgent(
        max(n_states, c.max_nodes),
        seed=s,
        gamma=c.gamma,
        lr=c.lr,
        tau=c.tau,
        hidden=c.hidden,
        double_dqn=c.double_dqn,
        dtype=dtype,
        **common,
    )


def build_policy(cfg: Any, *, seed: int | None = None) -> ActionPolicy:
    """Policy from a hydra ``policy`` node (``seed`` overrides ``cfg.seed``; row b uses ``seed + b``)."""
    c = policy_config(cfg)
    s = int(seed) if seed is not None else (c.seed or 0)
    kw = {"seed": s, "mask_key": c.mask_key}
    if c.name == "greedy":
        pol: ActionPolicy = Greedy(**kw)
    elif c.name == "epsilon_greedy":
        pol = EpsilonGreedy(c.epsilon, **kw)
    elif c.name == "softmax":
        pol = Softmax(c.beta, **kw)
    else:
        pol = InhibitionGreedy(
            c.epsilon, c.beta, inhibition=c.inhibition, decay=c.decay, max_nodes=c.max_nodes, **kw
        )
    if c.tau is not None:
        pol = TrueExploration(pol, tau=float(c.tau))
    return pol


def build_memory(cfg: Any, n_states: int, *, batch_size=(), seed: int = 0, device=None):
    """Replay buffer of an ``agent`` node: the (state, action) table (default) or a FIFO buffer.

    ``n_states``: the table's initial capacity; with ``replay_states: all`` the number of states replays
    sample over from the first replay (the env's state count).

    Example:
        >>> rb = build_memory({"replay_states": "all", "unvisited_terminal": True}, n_states=49)
        >>> len(rb.storage), bool(rb.sample()["next", "terminated"].all())  # 49 x 4 pairs, none visited
        (196, True)
    """
    from .memory import TransitionTable, make_fifo_buffer, make_table_buffer

    c = agent_config(cfg)
    if c.memory == "fifo":
        return make_fifo_buffer(c.memory_capacity, c.replay_batch_size, seed=seed, device=device)
    table = TransitionTable(
        max(n_states, 1),
        batch_size=batch_size,
        replay_states=c.replay_states,
        unvisited_terminal=c.unvisited_terminal,
        device=device,
    )
    return make_table_buffer(table, c.replay_batch_size, seed=seed)
