"""The one home of the package's numba decorators and their settings (RatSLAM core and agent kernels).

Every compiled kernel is built by :func:`jit` or one of its variants, so all share one set of options:

* ``cache=True``: compiled code is cached on disk next to the module (first use compiles);
* ``nogil=True``: the GIL is released, so Python threads can run kernels side by side;
* ``error_model="numpy"``: a zero divisor gives ``inf`` / ``nan`` (integers: 0) as numpy and torch do,
  instead of raising ``ZeroDivisionError``; every other result is the same as with numba's default
  ``"python"`` model (which also keeps divisions out of vectorised loops).

Variants add one option each: :func:`jit_parallel` (``prange`` loops over numba's threads),
:func:`jit_inline` (inlined into its callers) and :func:`jit_contract` (floating-point multiply-adds
may be fused into FMA instructions: rounding-level differences, as in any BLAS; only for the agents'
matrix-product loops). ``jit(fn, parallel=..., inline=..., contract=...)`` combines them.

Without numba the decorators leave the functions as plain Python; they are never called then (the
modules check :data:`HAVE_NUMBA`, e.g. :func:`~torchrl_ratslam.backends.resolve_backend` picks the torch
path).

Example:
    >>> JIT_OPTIONS["error_model"], wrap_index(-1, 5), wrap_index(7, 5)
    ('numpy', 4, 2)
"""

from __future__ import annotations

try:  # numba is a core dependency; the torch paths still work where it cannot be imported
    import numba
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only on installs without numba
    numba = None
    njit = None
    HAVE_NUMBA = False
    prange = range

__all__ = [
    "HAVE_NUMBA",
    "JIT_OPTIONS",
    "numba",
    "prange",
    "jit",
    "jit_parallel",
    "jit_inline",
    "jit_contract",
    "wrap_index",
]

#: the options every kernel of the package is compiled with (see the module docstring)
JIT_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy"}


def jit(fn=None, *, parallel: bool = False, inline: bool = False, contract: bool = False):
    """Compile ``fn`` with :data:`JIT_OPTIONS` (no Python objects, GIL released, cached on disk).

    ``parallel``: ``prange`` loops run on numba's threads. ``inline``: inlined into its callers.
    ``contract``: multiply-adds may be fused (FMA). Usable as ``@jit`` or ``@jit(contract=True)``.
    """
    if fn is None:
        return lambda f: jit(f, parallel=parallel, inline=inline, contract=contract)
    if not HAVE_NUMBA:
        return fn
    options = dict(JIT_OPTIONS)
    if parallel:
        options["parallel"] = True
    if inline:
        options["inline"] = "always"
    if contract:
        options["fastmath"] = {"contract"}
    return njit(**options)(fn)


def jit_parallel(fn):
    """As :func:`jit`, with ``prange`` loops spread over numba's threads."""
    return jit(fn, parallel=True)


def jit_inline(fn):
    """As :func:`jit`, inlined into its callers."""
    return jit(fn, inline=True)


def jit_contract(fn):
    """As :func:`jit`, with FMA contraction of multiply-adds allowed (the agents' matrix products)."""
    return jit(fn, contract=True)


@jit_inline
def wrap_index(i, n):
    """``i mod n`` for ``i`` a few periods off at most (no integer division on the hot paths)."""
    while i < 0:
        i += n
    while i >= n:
        i -= n
    return i
