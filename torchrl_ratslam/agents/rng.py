"""Counter-based random numbers, one independent stream per batched agent.

A batch of ``B`` agents that draws ``(B, k)`` uniforms with :class:`BatchedRNG` gets, in row ``b``,
exactly the numbers a single agent seeded with ``seeds[b]`` gets when it draws ``(1, k)``. That is
what lets 30 simulations run in one tensor program and still equal 30 separate runs.
The generator is SplitMix64 (Steele et al. 2014) evaluated on ``(seed, stream, counter, index)``,
written in int64 torch ops (multiplication wraps modulo 2**64, shifts are made logical by masking).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

_MASK64 = (1 << 64) - 1


def _signed(x: int) -> int:
    """Python int in [0, 2**64) -> the int64 value with the same bits."""
    x &= _MASK64
    return x - (1 << 64) if x >= (1 << 63) else x


_GOLDEN = _signed(0x9E3779B97F4A7C15)
_MUL1 = _signed(0xBF58476D1CE4E5B9)
_MUL2 = _signed(0x94D049BB133111EB)
_STREAM = _signed(0xD1B54A32D192ED03)


def _srl(z: torch.Tensor, k: int) -> torch.Tensor:
    """Logical right shift of int64 bits (torch's >> is arithmetic)."""
    return (z >> k) & ((1 << (64 - k)) - 1)


def splitmix64(z: torch.Tensor) -> torch.Tensor:
    """SplitMix64 finaliser of int64 tensor ``z`` (bitwise, wraps modulo 2**64).

    Example:
        >>> splitmix64(torch.tensor([0])).item() == _signed(0xE220A8397B1DCDAF)
        True
    """
    z = z + _GOLDEN
    z = (z ^ _srl(z, 30)) * _MUL1
    z = (z ^ _srl(z, 27)) * _MUL2
    return z ^ _srl(z, 31)


class BatchedRNG(nn.Module):
    """Independent uniform streams for ``B`` agents; state is two int64 buffers (saved in checkpoints).

    Args:
        seeds: one seed per agent, shape ``(B,)`` (an int gives ``B = 1``).
        stream: stream id, so two consumers with the same seeds draw different numbers.
        device: where the state lives.

    Example:
        >>> rng = BatchedRNG([3, 4])
        >>> u = rng.uniform(5)          # (2, 5) float64 in [0, 1)
        >>> BatchedRNG([4]).uniform(5)[0].equal(u[1])
        True
    """

    def __init__(self, seeds: int | Sequence[int] | torch.Tensor, stream: int = 0, device=None) -> None:
        super().__init__()
        seeds_t = torch.as_tensor(seeds, dtype=torch.int64, device=device).reshape(-1)
        if seeds_t.numel() == 0:
            raise ValueError("BatchedRNG: `seeds` must hold at least one seed")
        self.register_buffer("seeds", seeds_t.clone())
        self.register_buffer("counter", torch.zeros_like(seeds_t))
        self.stream = int(stream)
        self._stream_key = _signed(self.stream * (_STREAM & _MASK64))

    @property
    def batch(self) -> int:
        return self.seeds.numel()

    def _keys(self, n: int) -> torch.Tensor:
        """(B, n) int64 random words, advancing the counter by one."""
        base = splitmix64(self.seeds * _GOLDEN + self._stream_key)
        base = splitmix64(base ^ (self.counter * _MUL1))
        idx = torch.arange(1, n + 1, dtype=torch.int64, device=self.seeds.device) * _GOLDEN
        self.counter.add_(1)
        return splitmix64(base[:, None] + idx[None, :])

    def uniform(self, *shape: int) -> torch.Tensor:
        """Uniforms in [0, 1), float64, shape ``(B, *shape)``."""
        n = 1
        for s in shape:
            n *= int(s)
        words = self._keys(max(n, 1))[:, :n]
        return (_srl(words, 11).to(torch.float64) * (2.0**-53)).reshape(self.batch, *shape)

    def integers(self, high: torch.Tensor, n: int) -> torch.Tensor:
        """Integers uniform in ``[0, high_b)`` per agent, shape ``(B, n)``; ``high``: (B,) int64 >= 1."""
        u = self.uniform(n)
        return torch.minimum((u * high[:, None].to(torch.float64)).long(), high[:, None] - 1)
