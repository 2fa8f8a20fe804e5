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


def _same(a: tuple | None, b: tuple) -> bool:
    """Cache keys ``(n, seeds, counter, seeds version, counter version)``: same tensors, same versions."""
    return a is not None and a[0] == b[0] and a[1] is b[1] and a[2] is b[2] and a[3:] == b[3:]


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

    #: target size (random words) of one prefetched block of draws
    prefetch_words = 1 << 15

    def __init__(self, seeds: int | Sequence[int] | torch.Tensor, stream: int = 0, device=None) -> None:
        super().__init__()
        seeds_t = torch.as_tensor(seeds, dtype=torch.int64, device=device).reshape(-1)
        if seeds_t.numel() == 0:
            raise ValueError("BatchedRNG: `seeds` must hold at least one seed")
        self.register_buffer("seeds", seeds_t.clone())
        self.register_buffer("counter", torch.zeros_like(seeds_t))
        self.stream = int(stream)
        self._stream_key = _signed(self.stream * (_STREAM & _MASK64))
        self._cache = None

    @property
    def batch(self) -> int:
        return self.seeds.numel()

    def _words(self, n: int, draws: int) -> torch.Tensor:
        """(B, draws, n) int64 random words of counters ``counter + 0 .. counter + draws - 1``."""
        dev = self.seeds.device
        base = splitmix64(self.seeds * _GOLDEN + self._stream_key)  # (B,)
        ctr = self.counter[:, None] + torch.arange(draws, dtype=torch.int64, device=dev)  # (B, draws)
        base = splitmix64(base[:, None] ^ (ctr * _MUL1))
        idx = torch.arange(1, n + 1, dtype=torch.int64, device=dev) * _GOLDEN
        return splitmix64(base[:, :, None] + idx)

    def _cache_key(self, n: int) -> tuple | None:
        s, c = self.seeds, self.counter
        try:
            return (n, s, c, s._version, c._version)
        except RuntimeError:  # inference tensors keep no version counter: never reuse a block
            return None

    def uniform(self, *shape: int) -> torch.Tensor:
        """Uniforms in [0, 1), float64, shape ``(B, *shape)``.

        Draw ``c`` of a row depends only on ``(seed, stream, counter = c, index)``, so blocks of future
        draws are computed ahead in one vectorised pass (fewer small ops per call); a block is dropped
        whenever ``counter`` or ``seeds`` are changed or replaced from outside (``load_state_dict``,
        in-place edits) or a draw of another size is asked for, so the numbers never depend on the
        prefetching.
        """
        size = 1
        for d in shape:
            size *= int(d)
        n = max(size, 1)
        cache = self._cache
        key = self._cache_key(n)
        if key is None or cache is None or not _same(cache[0], key) or cache[2] >= cache[1].shape[1]:
            draws = max(1, min(256, self.prefetch_words // (n * self.batch)))
            block = _srl(self._words(n, draws), 11).to(torch.float64) * (2.0**-53)  # (B, draws, n)
            cache = [None, block, 0]
        out = cache[1][:, cache[2]]
        self.counter.add_(1)
        cache[2] += 1
        cache[0] = self._cache_key(n)
        self._cache = cache
        if size != n:
            out = out[:, :size]
        return out if len(shape) == 1 else out.reshape(self.batch, *shape)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        self._cache = None
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def integers(self, high: torch.Tensor, n: int) -> torch.Tensor:
        """Integers uniform in ``[0, high_b)`` per agent, shape ``(B, n)``; ``high``: (B,) int64 >= 1."""
        u = self.uniform(n)
        return torch.minimum((u * high[:, None].to(torch.float64)).long(), high[:, None] - 1)
