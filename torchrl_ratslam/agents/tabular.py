"""Tabular agents: the successor representation (thesis Eq. 2.25-2.26) and the Dyna-Q baseline."""

from __future__ import annotations

import torch

from .base import NodeAgent
from .growth import grow_to, self_loops


def _bk_index(b: int, device) -> torch.Tensor:
    return torch.arange(b, device=device)


def _learning_rates(alpha: float, gamma: float, ignore_terminal: bool) -> tuple[float, float, bool]:
    """Validated (alpha, gamma, ignore_terminal) of the tabular learners."""
    if not 0.0 < float(alpha) <= 1.0:
        raise ValueError(f"alpha: expected in (0, 1], got {alpha}")
    if not 0.0 <= float(gamma) < 1.0:
        raise ValueError(f"gamma: expected in [0, 1), got {gamma}")
    return float(alpha), float(gamma), bool(ignore_terminal)


class TabularSR(NodeAgent):
    """Tabular SR: ``M <- I``; for ``(s, a, r, s')``: ``M[s] += alpha (e_s + gamma M[s'] - M[s])`` and
    ``R[s'] += alpha (r - R[s'])``; ``V = M R``; ``Q(s, a) = V(T[s, a])`` through the learned transitions
    ``T`` (latest next node per (s, a), self-loop until tried).

    Replayed batches (``update``) are applied one sample after the other (Dyna style), all agents at once.

    Args:
        n_states: initial node capacity (grows by doubling, new rows of M are identity rows).
        alpha: learning rate. gamma: discount. ignore_terminal: bootstrap even at terminal transitions.
        batch_size: ``()`` or ``(B,)`` independent agents.

    Example:
        >>> agent = TabularSR(3, alpha=0.5, gamma=0.9)
        >>> t = torch.tensor
        >>> _ = agent.learn(t([[0]]), t([[0]]), t([[1.0]]), t([[1]]), t([[False]]))
        >>> [round(x, 3) for x in agent.sr_matrix()[0].tolist()]
        [1.0, 0.45, 0.0]
    """

    def __init__(
        self,
        n_states: int,
        *,
        alpha: float = 0.1,
        gamma: float = 0.9,
        ignore_terminal: bool = False,
        dtype=torch.float32,
        **kwargs,
    ) -> None:
        super().__init__(n_states, **kwargs)
        self.alpha, self.gamma, self.ignore_terminal = _learning_rates(alpha, gamma, ignore_terminal)
        b, n, a = self.n_agents, int(n_states), self.num_actions
        eye = torch.eye(n, dtype=dtype, device=self.device)
        self.register_buffer("M", eye.expand(b, n, n).clone())
        self.register_buffer("R", torch.zeros(b, n, dtype=dtype, device=self.device))
        self.register_buffer("T", self_loops(0, n, b, a, self.device))

    @property
    def n_states(self) -> int:
        return self.M.shape[1]

    def _grow(self, n_new: int) -> None:
        """Enlarge to ``n_new`` nodes: new rows of M are identity rows, new R entries 0, new T self-loops."""
        n = self.n_states
        m = grow_to(grow_to(self.M, 1, n_new), 2, n_new)
        new = torch.arange(n, n_new, device=self.device)
        m[:, new, new] = 1
        self.M = m
        self.R = grow_to(self.R, 1, n_new)
        self.T = torch.cat([self.T, self_loops(n, n_new, self.n_agents, self.num_actions, self.device)], 1)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "M"
        if key in state_dict and state_dict[key].shape[1] > self.n_states:
            self._grow(state_dict[key].shape[1])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _q(self, node: torch.Tensor) -> torch.Tensor:
        v = torch.einsum("bij,bj->bi", self.M, self.R)  # (B, n)
        bi = _bk_index(node.shape[0], node.device)[:, None]
        nxt = self.T[bi, node]  # (B, K, A)
        return v[bi[..., None], nxt]

    @torch.no_grad()
    def learn(self, node, action, reward, next_node, terminal, active=None):
        """TD updates from (B, K) transitions, applied in order along K."""
        node, action, reward, next_node, terminal = self._check_transitions(
            node, action, reward, next_node, terminal
        )
        act = self._active(active)
        bi = _bk_index(self.n_agents, self.device)
        n = self.n_states
        for k in range(node.shape[1]):  # sequential replay samples; agents vectorised
            s, a, s2 = node[:, k], action[:, k], next_node[:, k]
            r, term = reward[:, k].to(self.M.dtype), terminal[:, k]
            boot = self.M[bi, s2]
            if not self.ignore_terminal:
                boot = boot * (~term).to(boot.dtype)[:, None]
            e_s = torch.nn.functional.one_hot(s, n).to(self.M.dtype)
            new_row = self.M[bi, s] + self.alpha * (e_s + self.gamma * boot - self.M[bi, s])
            self.M[bi, s] = torch.where(act[:, None], new_row, self.M[bi, s])
            new_r = self.R[bi, s2] + self.alpha * (r - self.R[bi, s2])
            self.R[bi, s2] = torch.where(act, new_r, self.R[bi, s2])
            self.T[bi, s, a] = torch.where(act, s2, self.T[bi, s, a])
        return {}

    def observe(self, transition, active=None):
        """Online TD update from the real transitions of one env step."""
        t = self.unpack(transition)
        self.learn(**t, active=active)

    # ------------------------------------------------------------------ read-outs
    def _squeeze(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.batch_size else x[0]

    def sr_matrix(self) -> torch.Tensor:
        """M: (*batch_size, n, n)."""
        return self._squeeze(self.M.clone())

    def reward_vector(self) -> torch.Tensor:
        """R: (*batch_size, n)."""
        return self._squeeze(self.R.clone())

    def state_values(self) -> torch.Tensor:
        """V = M R: (*batch_size, n)."""
        return self._squeeze(torch.einsum("bij,bj->bi", self.M, self.R))

    def q_table(self) -> torch.Tensor:
        """Q for every node: (*batch_size, n, A)."""
        nodes = torch.arange(self.n_states, device=self.device).expand(self.n_agents, -1)
        return self._squeeze(self._q(nodes))


class DynaQ(NodeAgent):
    """Dyna-Q baseline: ``Q[s, a] += alpha (r + gamma max_a' Q[s', a'] - Q[s, a])`` online and on replays
    from the same (state, action) memory; terminal transitions do not bootstrap unless
    ``ignore_terminal``.

    Example:
        >>> agent = DynaQ(2, alpha=0.9, gamma=0.9)
        >>> t = torch.tensor
        >>> _ = agent.learn(t([[0]]), t([[1]]), t([[1.0]]), t([[1]]), t([[True]]))
        >>> round(agent.q_table()[0, 1].item(), 3)
        0.9
    """

    def __init__(
        self,
        n_states: int,
        *,
        alpha: float = 0.9,
        gamma: float = 0.9,
        ignore_terminal: bool = False,
        dtype=torch.float32,
        **kwargs,
    ) -> None:
        super().__init__(n_states, **kwargs)
        self.alpha, self.gamma, self.ignore_terminal = _learning_rates(alpha, gamma, ignore_terminal)
        self.register_buffer(
            "Q", torch.zeros(self.n_agents, int(n_states), self.num_actions, dtype=dtype, device=self.device)
        )

    @property
    def n_states(self) -> int:
        return self.Q.shape[1]

    def _grow(self, n_new: int) -> None:
        self.Q = grow_to(self.Q, 1, n_new)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "Q"
        if key in state_dict and state_dict[key].shape[1] > self.n_states:
            self._grow(state_dict[key].shape[1])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _q(self, node: torch.Tensor) -> torch.Tensor:
        bi = _bk_index(node.shape[0], node.device)[:, None]
        return self.Q[bi, node]

    @torch.no_grad()
    def learn(self, node, action, reward, next_node, terminal, active=None):
        """Q-learning updates from (B, K) transitions, applied in order along K."""
        node, action, reward, next_node, terminal = self._check_transitions(
            node, action, reward, next_node, terminal
        )
        act = self._active(active)
        bi = _bk_index(self.n_agents, self.device)
        for k in range(node.shape[1]):  # sequential replay samples; agents vectorised
            s, a, s2 = node[:, k], action[:, k], next_node[:, k]
            boot = self.Q[bi, s2].amax(-1)
            if not self.ignore_terminal:
                boot = boot * (~terminal[:, k]).to(boot.dtype)
            old = self.Q[bi, s, a]
            new = old + self.alpha * (reward[:, k].to(old.dtype) + self.gamma * boot - old)
            self.Q[bi, s, a] = torch.where(act, new, old)
        return {}

    def observe(self, transition, active=None):
        t = self.unpack(transition)
        self.learn(**t, active=active)

    def q_table(self) -> torch.Tensor:
        """Q: (*batch_size, n, A)."""
        return self.Q.clone() if self.batch_size else self.Q[0].clone()

    def state_values(self) -> torch.Tensor:
        """V(s) = max_a Q(s, a): (*batch_size, n)."""
        return self.q_table().amax(-1)
