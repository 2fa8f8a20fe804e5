"""SR agents, exploration policies and the (state, action) table memory.

An agent sees node indices and action masks only; it never imports the SLAM core.
"""

from .base import NodeAgent
from .dqn import BatchedQNetwork, DQNAgent
from .dyna_dsr import DynaDSR, DynaDSRLoss
from .factory import AgentConfig, PolicyConfig, build_agent, build_memory, build_policy
from .memory import (
    KnownPairSampler,
    TransitionTable,
    TransitionTableStorage,
    TransitionTableWriter,
    make_fifo_buffer,
    make_table_buffer,
)
from .networks import BatchedSRNetworks
from .optim import BlockAdam
from .policies import ActionPolicy, EpsilonGreedy, Greedy, InhibitionGreedy, Softmax, TrueExploration
from .rng import BatchedRNG
from .tabular import DynaQ, TabularSR

__all__ = [
    "ActionPolicy",
    "AgentConfig",
    "BatchedQNetwork",
    "BatchedRNG",
    "DQNAgent",
    "PolicyConfig",
    "build_agent",
    "build_memory",
    "build_policy",
    "BatchedSRNetworks",
    "BlockAdam",
    "DynaDSR",
    "DynaDSRLoss",
    "DynaQ",
    "EpsilonGreedy",
    "Greedy",
    "InhibitionGreedy",
    "KnownPairSampler",
    "NodeAgent",
    "Softmax",
    "TabularSR",
    "TransitionTable",
    "TransitionTableStorage",
    "TransitionTableWriter",
    "TrueExploration",
    "make_fifo_buffer",
    "make_table_buffer",
]
