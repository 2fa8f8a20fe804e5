"""DQN baseline on node states through TorchRL's own :class:`~torchrl.objectives.DQNLoss` (configuration,
no new algorithm code): a batched one-hot MLP ``n -> H -> H -> A`` per agent, TD(0) targets from a
soft-updated target copy (:class:`~torchrl.objectives.SoftUpdate`), Adam."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from .base import NodeAgent, agent_seeds


class BatchedQNetwork(nn.Module):
    """Q-networks of B agents on one-hot nodes: node (B, ...) or (...) for B = 1 -> (..., A).

    Example:
        >>> net = BatchedQNetwork(5, seeds=[0, 1])
        >>> net(torch.tensor([[0, 4, 2], [1, 1, 1]])).shape
        torch.Size([2, 3, 4])
    """

    def __init__(
        self,
        n_states: int,
        num_actions: int = 4,
        hidden: int = 64,
        *,
        seeds: Sequence[int] = (0,),
        dtype=torch.float32,
        device=None,
    ) -> None:
        super().__init__()
        n, h, a, b = int(n_states), int(hidden), int(num_actions), len(seeds)
        shapes = {"w1": (n, h), "b1": (h,), "w2": (h, h), "b2": (h,), "w3": (h, a), "b3": (a,)}
        fans = {"w1": (n, h), "w2": (h, h), "w3": (h, a)}
        vals = {k: torch.zeros(b, *s, dtype=torch.float64) for k, s in shapes.items()}
        for bb, seed in enumerate(seeds):  # initialisation only
            gen = torch.Generator().manual_seed(int(seed))
            for k, (fi, fo) in fans.items():
                lim = math.sqrt(6.0 / (fi + fo))
                vals[k][bb] = (torch.rand(shapes[k], generator=gen, dtype=torch.float64) * 2 - 1) * lim
        for k, v in vals.items():
            setattr(self, k, nn.Parameter(v.to(dtype=dtype, device=device)))
        self.n_states, self.hidden = n, h

    def forward(self, node: torch.Tensor) -> torch.Tensor:
        b = self.w1.shape[0]
        lead = node.shape
        x = node.reshape(b, -1).long()
        if x.numel() and (int(x.max().item()) >= self.n_states or int(x.min().item()) < 0):
            raise ValueError(
                f"node: indices must be in [0, {self.n_states}) for this DQN (sized by max_nodes)"
            )
        rows = (torch.arange(b, device=x.device).view(b, 1) * self.n_states + x).reshape(-1)
        h = torch.index_select(self.w1.reshape(b * self.n_states, -1), 0, rows).view(b, x.shape[1], -1)
        h = torch.tanh(h + self.b1.unsqueeze(1))
        h = torch.tanh(torch.baddbmm(self.b2.unsqueeze(1), h, self.w2))
        q = torch.baddbmm(self.b3.unsqueeze(1), h, self.w3)
        return q.reshape(*lead, q.shape[-1])


class DQNAgent(NodeAgent):
    """DQN on node states with TorchRL's ``DQNLoss`` + ``SoftUpdate``, B agents in one set of tensors.

    Sized by ``n_states`` (= ``max_nodes``); a larger node raises ``ValueError`` (no growth).

    Example:
        >>> agent = DQNAgent(8, seed=0)
        >>> agent.q_values(torch.tensor(3)).shape
        torch.Size([4])
    """

    def __init__(
        self,
        n_states: int,
        *,
        seed: int | Sequence[int] = 0,
        gamma: float = 0.9,
        lr: float = 1e-3,
        tau: float = 0.01,
        hidden: int = 64,
        double_dqn: bool = False,
        dtype=torch.float32,
        **kwargs,
    ) -> None:
        kwargs["grow"] = False
        super().__init__(n_states, **kwargs)
        if not 0.0 <= float(gamma) < 1.0:
            raise ValueError(f"gamma: expected in [0, 1), got {gamma}")
        if not 0.0 < float(tau) <= 1.0:
            raise ValueError(f"tau: expected in (0, 1], got {tau}")
        if not float(lr) > 0:
            raise ValueError(f"lr: expected > 0, got {lr}")
        self.seeds = agent_seeds(seed, self.batch_size)
        self.value_net = BatchedQNetwork(
            n_states, self.num_actions, hidden, seeds=self.seeds, dtype=dtype, device=self.device
        )
        actor = QValueActor(
            TensorDictModule(self.value_net, in_keys=[self.node_key], out_keys=["action_value"]),
            in_keys=["action_value"],
            action_space="categorical",
        )
        self.loss_module = DQNLoss(
            actor,
            delay_value=True,
            double_dqn=bool(double_dqn),
            action_space="categorical",
            loss_function="l2",
        )
        self.loss_module.make_value_estimator(gamma=float(gamma))
        self.target_updater = SoftUpdate(self.loss_module, tau=float(tau))
        self.optimizer = torch.optim.Adam(self.loss_module.parameters(), lr=float(lr), eps=1e-7)
        self._n = int(n_states)

    @property
    def n_states(self) -> int:
        return self._n

    def _q(self, node: torch.Tensor) -> torch.Tensor:
        with self.loss_module.value_network_params.to_module(self.loss_module.value_network):
            return self.value_net(node)

    def _state_tensors(self) -> list[torch.Tensor]:
        out = [p.data for p in self.loss_module.parameters()]
        out += [b for b in self.loss_module.target_value_network_params.values(True, True)]
        for st in self.optimizer.state.values():
            out += [v for k, v in st.items() if torch.is_tensor(v) and v.ndim > 0]
        return out

    def learn(self, node, action, reward, next_node, terminal, active=None):
        from tensordict import TensorDict

        node, action, reward, next_node, terminal = self._check_transitions(
            node, action, reward, next_node, terminal
        )
        act = self._active(active)
        lead = node.shape if self.batch_size else node.shape[1:]

        def sq(x):
            return x if self.batch_size else x[0]

        td = TensorDict(
            {
                self.node_key: sq(node),
                "action": sq(action),
                "next": {
                    self.node_key: sq(next_node),
                    "reward": sq(reward).unsqueeze(-1).float(),
                    "terminated": sq(terminal).unsqueeze(-1),
                    "done": sq(terminal).unsqueeze(-1),
                },
            },
            batch_size=lead,
        )
        frozen = None
        if not bool(act.all()):
            frozen = [(t, t.clone()) for t in self._state_tensors() if t.shape[:1] == (self.n_agents,)]
        loss = self.loss_module(td)["loss"] * self.n_agents  # mean over (B, K) -> sum of per-agent means
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.target_updater.step()
        if frozen is not None:
            with torch.no_grad():
                for t, old in frozen:
                    t.copy_(torch.where(act.view(-1, *([1] * (t.ndim - 1))), t, old))
        return {"loss": loss.detach() / self.n_agents}

    @torch.no_grad()
    def q_table(self) -> torch.Tensor:
        """Q for every node: (*batch_size, n, A)."""
        nodes = torch.arange(self.n_states, device=self.device).expand(self.n_agents, -1)
        q = self._q(nodes)
        return q if self.batch_size else q[0]
