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


def kth_true(mask: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Pick one True entry per row uniformly: mask (..., A) bool, u (...) -> index (...) int64.

    Example:
        >>> kth_true(torch.tensor([[False, True, True, False]]), torch.tensor([0.7])).item()
        2
    """
    mask = _valid(mask)
    count = mask.sum(-1)
    k = torch.minimum((u * count.to(u.dtype)).long(), count - 1)
    hit = (mask.cumsum(-1) == (k + 1).unsqueeze(-1)) & mask
    return hit.to(torch.int8).argmax(-1)


def random_argmax(values: torch.Tensor, mask: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Argmax over the allowed actions, ties broken uniformly at random.

    values: (..., A) float, mask: (..., A) bool, u: (...) uniforms -> (...) int64.

    Example:
        >>> random_argmax(torch.tensor([[1.0, 3.0, 3.0, 9.0]]),
        ...               torch.tensor([[True, True, True, False]]), torch.tensor([0.9])).item()
        2
    """
    mask = _valid(mask)
    v = values.masked_fill(~mask, float("-inf"))
    best = v.max(-1, keepdim=True).values
    return kth_true((v == best) & mask, u)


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
