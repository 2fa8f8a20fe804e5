"""numba decorators shared by the kernels; without numba they leave the functions as plain Python (never
called then: :func:`~torchrl_ratslam.ratslam.cpu_kernels.resolve_backend` picks the torch path)."""

from __future__ import annotations

try:  # numba is a core dependency; the torch path still works where it cannot be imported
    import numba
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only on installs without numba
    numba = None
    HAVE_NUMBA = False
    prange = range

__all__ = ["HAVE_NUMBA", "numba", "prange", "jit", "jit_parallel", "jit_inline", "wrap_index"]


def jit(fn):
    """Compiled (no Python objects, GIL released), cached on disk."""
    return njit(cache=True, nogil=True)(fn) if HAVE_NUMBA else fn


def jit_parallel(fn):
    """As :func:`jit`, with ``prange`` loops spread over numba's threads."""
    return njit(cache=True, nogil=True, parallel=True)(fn) if HAVE_NUMBA else fn


def jit_inline(fn):
    """As :func:`jit`, inlined into its callers."""
    return njit(cache=True, nogil=True, inline="always")(fn) if HAVE_NUMBA else fn


@jit_inline
def wrap_index(i, n):
    """``i mod n`` for ``i`` a few periods off at most (no integer division on the hot paths)."""
    while i < 0:
        i += n
    while i >= n:
        i -= n
    return i
