"""Typed agent/policy configs and the ``build_agent`` / ``build_policy`` helpers for hydra config nodes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch

from .base import NodeAgent
from .dqn import DQNAgent
from .dyna_dsr import TERMINAL_TARGETS, DynaDSR
from .memory import REPLAY_STATES
from .policies import ActionPolicy, EpsilonGreedy, Greedy, InhibitionGreedy, Softmax, TrueExploration
from .tabular import DynaQ, TabularSR

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass
class AgentConfig:
    """Agent config (hydra group ``agent``). ``name``: tabular_sr | dyna_dsr | dyna_q | dqn.

    Example:
        >>> build_agent({"name": "dyna_q", "alpha": 0.5}, n_states=10).alpha
        0.5
        >>> build_agent({"name": "dyna_q"}, n_states=10).alpha  # None: the agent class's own default
        0.9
        >>> build_agent({"name": "tabular_sr"}, n_states=10).alpha
        0.1
    """

    name: str = "dyna_dsr"
    gamma: float = 0.9
    alpha: float | None = None  # tabular learning rate; None: the class default (TabularSR 0.1, DynaQ 0.9)
    lr: float = 1e-3  # Adam (dyna_dsr, dqn)
    tau: float = 0.01  # soft target update (dyna_dsr, dqn)
    hidden: int = 64
    reward_model: str = "mlp"  # dyna_dsr: mlp | linear
    ignore_terminal: bool | None = None  # None: dyna_dsr True (CoBeL-RL), tabular agents False
    follow_up_state: bool = False
    terminal_target: str = "phi"  # dyna_dsr, with ignore_terminal=False: phi | cobel
    adam_eps: float = 1e-7  # dyna_dsr: Keras's default (CoBeL-RL's torch backend: 1e-8)
    identical_init: bool = True  # dyna_dsr: all action networks start from one draw (CoBeL-RL)
    double_dqn: bool = False
    dtype: str = "float32"
    grow: bool = True
    replay_batch_size: int = 32
    replays_per_step: int = 1
    memory: str = "table"  # table | fifo
    memory_capacity: int = 10000  # fifo only
    replay_states: str = "known"  # table: known (states seen so far) | all (max_nodes states, CoBeL-RL)
    unvisited_terminal: bool = False  # table: unvisited pairs count as terminal (CoBeL-RL)
    seed: int = 0
    max_nodes: int = 64


@dataclass
class PolicyConfig:
    """Policy config (hydra group ``policy``).

    ``name``: greedy | epsilon_greedy | softmax | inhibition_greedy;
    ``tau`` not None wraps it in true exploration (thesis 5.1).

    Example:
        >>> type(build_policy({"name": "inhibition_greedy", "beta": 10, "tau": 0.5})).__name__
        'TrueExploration'
    """

    name: str = "epsilon_greedy"
    epsilon: float = 0.3
    beta: float = 5.0
    inhibition: float = -5.0
    decay: float = 0.98
    tau: float | None = None
    mask_key: str = "action_mask"
    seed: int = 0
    max_nodes: int = 64


_AGENTS = ("tabular_sr", "dyna_dsr", "dyna_q", "dqn")
_POLICIES = ("greedy", "epsilon_greedy", "softmax", "inhibition_greedy")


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
    c = _parse(AgentConfig, cfg, "agent")
    if c.name not in _AGENTS:
        raise ValueError(f"agent.name: expected one of {list(_AGENTS)}, got {c.name!r}")
    if c.dtype not in _DTYPES:
        raise ValueError(f"agent.dtype: expected one of {list(_DTYPES)}, got {c.dtype!r}")
    if c.reward_model not in ("mlp", "linear"):
        raise ValueError(f"agent.reward_model: expected 'mlp' or 'linear', got {c.reward_model!r}")
    if c.memory not in ("table", "fifo"):
        raise ValueError(f"agent.memory: expected 'table' or 'fifo', got {c.memory!r}")
    if c.replay_states not in REPLAY_STATES:
        raise ValueError(
            f"agent.replay_states: expected one of {list(REPLAY_STATES)}, got {c.replay_states!r}"
        )
    if c.terminal_target not in TERMINAL_TARGETS:
        raise ValueError(
            f"agent.terminal_target: expected one of {list(TERMINAL_TARGETS)}, got {c.terminal_target!r}"
        )
    if not float(c.adam_eps) > 0.0:
        raise ValueError(f"agent.adam_eps: expected > 0, got {c.adam_eps}")
    if c.alpha is not None and not 0.0 < float(c.alpha) <= 1.0:
        raise ValueError(f"agent.alpha: expected null or in (0, 1], got {c.alpha}")
    for key in ("replay_batch_size", "hidden", "max_nodes", "memory_capacity"):
        if int(getattr(c, key)) < 1:
            raise ValueError(f"agent.{key}: expected >= 1, got {getattr(c, key)}")
    if int(c.replays_per_step) < 0:
        raise ValueError(f"agent.replays_per_step: expected >= 0, got {c.replays_per_step}")
    if not 0.0 <= float(c.gamma) < 1.0:
        raise ValueError(f"agent.gamma: expected in [0, 1), got {c.gamma}")
    return c


def policy_config(cfg: Any) -> PolicyConfig:
    """Validate a policy config node into a :class:`PolicyConfig`."""
    c = _parse(PolicyConfig, cfg, "policy")
    if c.name not in _POLICIES:
        raise ValueError(f"policy.name: expected one of {list(_POLICIES)}, got {c.name!r}")
    if not 0.0 <= float(c.epsilon) <= 1.0:
        raise ValueError(f"policy.epsilon: expected in [0, 1], got {c.epsilon}")
    if not float(c.beta) >= 0.0:
        raise ValueError(f"policy.beta: expected >= 0, got {c.beta}")
    if c.tau is not None and not 0.0 <= float(c.tau) <= 1.0:
        raise ValueError(f"policy.tau: expected null or in [0, 1], got {c.tau}")
    return c


def build_agent(cfg: Any, n_states: int, *, batch_size=(), seed: int | None = None, device=None) -> NodeAgent:
    """Agent from a hydra ``agent`` node: ``n_states`` initial capacity, ``batch_size`` () or (B,) agents,
    ``seed`` overrides ``cfg.seed`` (agent b uses ``seed + b``)."""
    c = agent_config(cfg)
    s = c.seed if seed is None else int(seed)
    common = {"batch_size": batch_size, "device": device}
    dtype = _DTYPES[c.dtype]
    if c.name in ("tabular_sr", "dyna_q"):
        alpha = {} if c.alpha is None else {"alpha": c.alpha}  # None: the class's default
        return (TabularSR if c.name == "tabular_sr" else DynaQ)(
            n_states,
            gamma=c.gamma,
            dtype=dtype,
            grow=c.grow,
            ignore_terminal=bool(c.ignore_terminal),
            **alpha,
            **common,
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
            ignore_terminal=True if c.ignore_terminal is None else bool(c.ignore_terminal),
            follow_up_state=c.follow_up_state,
            terminal_target=c.terminal_target,
            adam_eps=c.adam_eps,
            identical_init=c.identical_init,
            dtype=dtype,
            grow=c.grow,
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
    s = c.seed if seed is None else int(seed)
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
