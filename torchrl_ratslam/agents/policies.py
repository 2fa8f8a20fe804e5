"""Exploration policies over masked Q-values (thesis 5.1, 5.5; docs/agents.md).

Every policy is a :class:`~tensordict.nn.TensorDictModuleBase` that reads ``action_value`` ``(*batch, A)``
and a boolean mask ``(*batch, A)``, and writes ``action`` (categorical ``(*batch,)`` or one-hot
``(*batch, A)``) and ``chosen_action_value`` ``(*batch, 1)``. ``*batch`` is ``()`` or ``(B,)``; row ``b``
draws from its own random stream (seed ``seed + b``), so batched runs equal separate ones. Ties are
broken uniformly at random; an all-False mask row means "any action".
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .growth import grow_to, grown_capacity
from .rng import BatchedRNG
from .selection import epsilon_greedy, kth_true, masked_softmax, random_argmax, sample_categorical


class ActionPolicy(TensorDictModuleBase):
    """Base class of the masked policies (lazy per-row random streams, encoding of the action).

    Args:
        mask_key: boolean mask entry restricting the choice (missing entry: all actions allowed).
        seed: row ``b`` uses seed ``seed + b``.
        action_encoding: ``"categorical"`` or ``"one_hot"`` (set it from the env's action spec).
        num_actions: A.
    """

    num_uniforms = 1
    _stream = 11

    def __init__(
        self,
        *,
        mask_key: str = "action_mask",
        seed: int = 0,
        action_encoding: str = "categorical",
        num_actions: int = 4,
        node_key: str = "node",
        action_value_key: str = "action_value",
        action_key: str = "action",
    ) -> None:
        super().__init__()
        if action_encoding not in ("categorical", "one_hot"):
            raise ValueError(f"action_encoding: expected 'categorical' or 'one_hot', got {action_encoding!r}")
        if int(num_actions) < 1:
            raise ValueError(f"num_actions: expected >= 1, got {num_actions}")
        self.mask_key, self.node_key = mask_key, node_key
        self.action_value_key, self.action_key = action_value_key, action_key
        self.seed = int(seed)
        self.action_encoding = action_encoding
        self.num_actions = int(num_actions)
        self.rng: BatchedRNG | None = None
        self.in_keys = [action_value_key, mask_key]
        self.out_keys = [action_key, "chosen_action_value"]

    # ------------------------------------------------------------------ randomness
    def uniforms(self, batch: int, device) -> torch.Tensor:
        """(B, num_uniforms) uniforms from this policy's streams (created on first use)."""
        if self.rng is None:
            self.rng = BatchedRNG(self.seed + torch.arange(batch), stream=self._stream, device=device)
        if self.rng.batch != batch:
            raise ValueError(
                f"policy was used with batch {self.rng.batch}, now {batch}: one policy per agent batch"
            )
        return self.rng.uniform(self.num_uniforms)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "rng.seeds"
        if key in state_dict and self.rng is None:
            self.rng = BatchedRNG(state_dict[key], stream=self._stream, device=state_dict[key].device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------ selection
    def _select(self, q: torch.Tensor, mask: torch.Tensor, node: torch.Tensor | None) -> torch.Tensor:
        """q (B, A), mask (B, A) bool, node (B,) or None -> action (B,) int64."""
        raise NotImplementedError

    def _after(self, node: torch.Tensor | None, action: torch.Tensor) -> None:
        """Hook after the final action of each row is known (stateful policies)."""
        return None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = tensordict.get(self.action_value_key)
        lead = q.shape[:-1]
        if len(lead) > 1 or q.shape[-1] != self.num_actions:
            raise ValueError(
                f"{self.action_value_key}: expected shape (A,) or (B, A) with A={self.num_actions}, "
                f"got {tuple(q.shape)}"
            )
        q2 = q.reshape(-1, self.num_actions)
        mask = tensordict.get(self.mask_key, None)
        mask2 = (
            torch.ones_like(q2, dtype=torch.bool)
            if mask is None
            else mask.reshape(-1, self.num_actions).bool()
        )
        node = tensordict.get(self.node_key, None)
        node2 = None if node is None else node.reshape(-1).long()
        action = self._select(q2, mask2, node2)
        self._after(node2, action)
        chosen = q2.gather(-1, action[:, None]).reshape(*lead, 1)
        if self.action_encoding == "one_hot":
            out = torch.nn.functional.one_hot(action, self.num_actions).reshape(*lead, self.num_actions)
        else:
            out = action.reshape(lead)
        tensordict.set(self.action_key, out)
        tensordict.set("chosen_action_value", chosen)
        return tensordict


class Greedy(ActionPolicy):
    """Argmax of Q over the mask, ties broken uniformly at random.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action_value": torch.tensor([1.0, 5.0, 5.0, 0.0]),
        ...                  "action_mask": torch.tensor([True, True, False, True])}, [])
        >>> Greedy()(td)["action"].item()
        1
    """

    def _select(self, q, mask, node):
        u = self.uniforms(q.shape[0], q.device)
        return random_argmax(q, mask, u[:, 0])


class EpsilonGreedy(ActionPolicy):
    """With probability ``epsilon`` a uniformly random allowed action, else the greedy one (thesis: 0.3).

    Example:
        >>> from tensordict import TensorDict
        >>> pol = EpsilonGreedy(epsilon=0.3, seed=1)
        >>> pol(TensorDict({"action_value": torch.zeros(2, 4)}, [2]))["action"].shape
        torch.Size([2])
    """

    num_uniforms = 3

    def __init__(self, epsilon: float = 0.3, **kwargs) -> None:
        super().__init__(**kwargs)
        if not 0.0 <= float(epsilon) <= 1.0:
            raise ValueError(f"epsilon: expected in [0, 1], got {epsilon}")
        self.epsilon = float(epsilon)

    def _select(self, q, mask, node):
        return epsilon_greedy(q, mask, self.uniforms(q.shape[0], q.device), self.epsilon)


class Softmax(ActionPolicy):
    """Sample ``a`` with probability ``exp(beta Q(s, a)) / sum_k exp(beta Q(s, k))`` over the mask.

    Example:
        >>> from tensordict import TensorDict
        >>> Softmax(beta=5.0)(TensorDict({"action_value": torch.zeros(4)}, []))["action"].shape
        torch.Size([])
    """

    def __init__(self, beta: float = 5.0, **kwargs) -> None:
        super().__init__(**kwargs)
        if not float(beta) >= 0.0:
            raise ValueError(f"beta: expected >= 0, got {beta}")
        self.beta = float(beta)

    def _select(self, q, mask, node):
        u = self.uniforms(q.shape[0], q.device)
        return sample_categorical(masked_softmax(self.beta * q.to(torch.float64), mask), u[:, 0])


class InhibitionGreedy(ActionPolicy):
    """Thesis Eq. 5.1-5.2: with probability ``epsilon`` sample from ``softmax(beta I[s, :])`` over the mask,
    else the greedy action; afterwards ``I[s, a] = inhibition`` (-5) and ``I <- decay * I`` (0.98).

    The inhibition matrix ``I: (B, n, A)`` is a buffer (saved with checkpoints) that grows with the map.

    Example:
        >>> from tensordict import TensorDict
        >>> pol = InhibitionGreedy(epsilon=0.3, beta=10.0, max_nodes=4)
        >>> td = TensorDict({"action_value": torch.zeros(4), "node": torch.tensor(2)}, [])
        >>> a = pol(td)["action"].item()
        >>> round(pol.inhibition[0, 2, a].item(), 3)
        -4.9
    """

    num_uniforms = 3

    def __init__(
        self,
        epsilon: float = 0.3,
        beta: float = 5.0,
        inhibition: float = -5.0,
        decay: float = 0.98,
        max_nodes: int = 64,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if not 0.0 <= float(epsilon) <= 1.0:
            raise ValueError(f"epsilon: expected in [0, 1], got {epsilon}")
        if not float(beta) >= 0.0:
            raise ValueError(f"beta: expected >= 0, got {beta}")
        if not 0.0 <= float(decay) <= 1.0:
            raise ValueError(f"decay: expected in [0, 1], got {decay}")
        if int(max_nodes) < 1:
            raise ValueError(f"max_nodes: expected >= 1, got {max_nodes}")
        self.epsilon, self.beta = float(epsilon), float(beta)
        self.inhibition_value, self.decay = float(inhibition), float(decay)
        self.max_nodes = int(max_nodes)
        self.register_buffer("inhibition", None)

    def _ensure(self, batch: int, max_node: int, device) -> None:
        if self.inhibition is None:
            self.inhibition = torch.zeros(
                batch, max(self.max_nodes, max_node + 1), self.num_actions, device=device
            )
        if self.inhibition.shape[0] != batch:
            raise ValueError(f"inhibition matrix is for batch {self.inhibition.shape[0]}, got {batch}")
        self.inhibition = grow_to(self.inhibition, 1, grown_capacity(self.inhibition.shape[1], max_node + 1))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "inhibition"
        if key in state_dict:
            self.inhibition = torch.empty_like(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _select(self, q, mask, node):
        if node is None:
            raise ValueError(
                f"InhibitionGreedy: the tensordict needs the current node under {self.node_key!r}"
            )
        if node.numel() and int(node.min().item()) < 0:
            raise ValueError(f"{self.node_key}: node indices must be >= 0")
        u = self.uniforms(q.shape[0], q.device)
        self._ensure(q.shape[0], int(node.max().item()), q.device)
        rows = self.inhibition[torch.arange(q.shape[0], device=q.device), node]  # (B, A)
        soft = sample_categorical(masked_softmax(self.beta * rows.to(torch.float64), mask), u[:, 1])
        return torch.where(u[:, 0] < self.epsilon, soft, random_argmax(q, mask, u[:, 2]))

    def _after(self, node, action):
        bi = torch.arange(action.shape[0], device=action.device)
        self.inhibition[bi, node, action] = self.inhibition_value
        self.inhibition.mul_(self.decay)


class TrueExploration(ActionPolicy):
    """Thesis 5.1 "true exploration": with probability ``tau`` a uniformly random *possible* (never taken)
    action if there is one, else the wrapped policy over the *known* actions.

    A node without known actions but with possible ones always explores; with neither, the wrapped
    policy chooses among all actions.

    Example:
        >>> from tensordict import TensorDict
        >>> pol = TrueExploration(EpsilonGreedy(0.3), tau=1.0)
        >>> td = TensorDict({"action_value": torch.zeros(4),
        ...                  "known_action_mask": torch.tensor([True, False, False, False]),
        ...                  "possible_action_mask": torch.tensor([False, False, True, False])}, [])
        >>> pol(td)["action"].item()
        2
    """

    num_uniforms = 2
    _stream = 13

    def __init__(
        self,
        policy: ActionPolicy,
        tau: float = 1.0,
        *,
        possible_key: str = "possible_action_mask",
        known_key: str = "known_action_mask",
        **kwargs,
    ) -> None:
        if not isinstance(policy, ActionPolicy):  # before reading its attributes below
            raise ValueError(f"policy: expected an ActionPolicy, got {type(policy).__name__}")
        if isinstance(policy, TrueExploration):
            raise ValueError("policy: TrueExploration cannot wrap another TrueExploration")
        kwargs.setdefault("seed", policy.seed)
        kwargs.setdefault("action_encoding", policy.action_encoding)
        kwargs.setdefault("num_actions", policy.num_actions)
        kwargs.setdefault("node_key", policy.node_key)
        super().__init__(mask_key=known_key, **kwargs)
        if not 0.0 <= float(tau) <= 1.0:
            raise ValueError(f"tau: expected in [0, 1], got {tau}")
        self.policy = policy
        self.tau = float(tau)
        self.possible_key, self.known_key = possible_key, known_key
        self.in_keys = [self.action_value_key, known_key, possible_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        possible = tensordict.get(self.possible_key, None)
        q = tensordict.get(self.action_value_key)
        self._possible = (
            torch.zeros(q.reshape(-1, self.num_actions).shape, dtype=torch.bool, device=q.device)
            if possible is None
            else possible.reshape(-1, self.num_actions).bool()
        )
        return super().forward(tensordict)

    def _select(self, q, known, node):
        possible = self._possible
        u = self.uniforms(q.shape[0], q.device)
        has_known, has_possible = known.any(-1), possible.any(-1)
        explore = has_possible & ((u[:, 0] < self.tau) | ~has_known)
        base = self.policy._select(q, known, node)
        return torch.where(explore, kth_true(possible, u[:, 1]), base)

    def _after(self, node, action):
        self.policy._after(node, action)
