"""How the agents, the (state, action) table and the inhibition matrix grow with the map.

They use the package's one capacity rule, :func:`torchrl_ratslam.state.grown_capacity` (double, or grow
to the need when doubling is not enough), and :func:`~torchrl_ratslam.state.grow_to` to extend a tensor;
the rule matters here beyond memory, because the capacity is part of what the agents compute (a
Dyna-DSR network has one output per state, its MSE averages over them). :func:`self_loops` builds the
"unvisited pair = self-loop" rows of the transition tables (initial ones and those added by growth).

Example:
    >>> grown_capacity(4, 5), grown_capacity(4, 11), grown_capacity(4, 3)
    (8, 11, 4)
    >>> grow_to(torch.ones(1, 2), 1, 4).tolist(), self_loops(2, 4, 1, 2, "cpu").tolist()
    ([[1.0, 1.0, 0.0, 0.0]], [[[2, 2], [3, 3]]])
"""

from __future__ import annotations

import torch

from torchrl_ratslam.state import grow_to, grown_capacity

__all__ = ["grown_capacity", "grow_to", "self_loops"]


def self_loops(start: int, stop: int, batch: int, num_actions: int, device) -> torch.Tensor:
    """``(batch, stop - start, num_actions)`` int64: node ``s`` for every action of nodes ``start..stop-1``
    (the next node of a (state, action) pair that was never taken)."""
    nodes = torch.arange(start, stop, device=device)
    return nodes.view(1, -1, 1).expand(batch, -1, num_actions).clone()
