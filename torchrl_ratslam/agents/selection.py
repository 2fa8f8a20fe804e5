"""Masked action choice from given uniforms (pure functions, batched over any leading shape).

Every function takes its randomness as an explicit uniform tensor ``u`` in [0, 1) so that the callers
decide which random stream is used (see :mod:`torchrl_ratslam.agents.rng`). An all-False mask row is
treated as "every action allowed" so that a choice is always defined.
"""

from __future__ import annotations

import torch


def _valid(mask: torch.Tensor) -> torch.Tensor:
    """mask: (..., A) bool -> the same, with all-False rows replaced by all-True."""
    return mask | ~mask.any(-1, keepdim=True)


def _kth(valid: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """kth_true on a mask with at least one True per row (the running count first exceeds k at the
    (k+1)-th True entry, so its index is the number of entries whose running count is <= k)."""
    cum = valid.cumsum(-1)
    count = cum[..., -1]
    k = torch.minimum((u * count.to(u.dtype)).long(), count - 1)
    return (cum <= k.unsqueeze(-1)).sum(-1)


def kth_true(mask: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Pick one True entry per row uniformly: mask (..., A) bool, u (...) -> index (...) int64.

    Entry ``floor(u * count)`` (0-based) of the True entries of each row is chosen.

    Example:
        >>> kth_true(torch.tensor([[False, True, True, False]]), torch.tensor([0.7])).item()
        2
    """
    return _kth(_valid(mask), u)


def random_argmax(values: torch.Tensor, mask: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Argmax over the allowed actions, ties broken uniformly at random.

    values: (..., A) float, mask: (..., A) bool, u: (...) uniforms -> (...) int64.

    Example:
        >>> random_argmax(torch.tensor([[1.0, 3.0, 3.0, 9.0]]),
        ...               torch.tensor([[True, True, True, False]]), torch.tensor([0.9])).item()
        2
    """
    return _random_argmax_valid(values, _valid(mask), u)


def _random_argmax_valid(values: torch.Tensor, valid: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    v = values.masked_fill(~valid, float("-inf"))
    best = v.amax(-1, keepdim=True)
    return _kth((v == best) & valid, u)


def epsilon_greedy(values: torch.Tensor, mask: torch.Tensor, u: torch.Tensor, epsilon: float) -> torch.Tensor:
    """``kth_true(mask, u[..., 1])`` where ``u[..., 0] < epsilon``, else ``random_argmax(values, mask,
    u[..., 2])``: values, mask (..., A); u (..., 3) -> (...) int64 (both branches from one valid mask)."""
    valid = _valid(mask)
    v = values.masked_fill(~valid, float("-inf"))
    ties = (v == v.amax(-1, keepdim=True)) & valid
    both = _kth(torch.stack([valid, ties]), u[..., 1:].movedim(-1, 0))  # (2, ...): explore, greedy
    return torch.where(u[..., 0] < epsilon, both[0], both[1])


def sample_categorical(probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Inverse-CDF draw: probs (..., A) >= 0 (need not sum to 1), u (...) -> (...) int64.

    Zero-probability entries are never drawn.

    Example:
        >>> sample_categorical(torch.tensor([[0.5, 0.0, 0.5, 0.0]]), torch.tensor([0.6])).item()
        2
    """
    p = probs.to(torch.float64)
    cdf = p.cumsum(-1)
    target = u.to(torch.float64) * cdf[..., -1]
    idx = (cdf <= target.unsqueeze(-1)).sum(-1)
    last = (p > 0).to(torch.int8).flip(-1).argmax(-1)
    last = p.shape[-1] - 1 - last
    return torch.minimum(idx, last)


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax over the allowed actions: logits (..., A), mask (..., A) -> probs (..., A), 0 off-mask."""
    mask = _valid(mask)
    z = logits.masked_fill(~mask, float("-inf"))
    return torch.softmax(z, dim=-1)
