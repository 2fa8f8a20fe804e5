"""One backend choice for the whole package: compiled numba CPU kernels or tensor operations.

Every module with a compiled fast path (the RatSLAM core's :class:`~torchrl_ratslam.ratslam.PoseCellNetwork`,
:class:`~torchrl_ratslam.ratslam.LocalViewCells`, :class:`~torchrl_ratslam.ratslam.ExperienceMap`,
:class:`~torchrl_ratslam.ratslam.RatSLAM`, and the agents' :class:`~torchrl_ratslam.agents.DynaDSR`) takes
``backend="auto" | "numba" | "torch"`` with one meaning:

* ``"auto"`` (default): numba on the CPU when it can be imported and the environment variable
  ``TORCHRL_RATSLAM_BACKEND`` is not ``"torch"``; tensor operations otherwise (any device, CUDA included);
* ``"numba"``: insist; ``ValueError`` without numba or off the CPU (the environment variable does not
  override an explicit request);
* ``"torch"``: always the tensor-operation path, the reference implementation.

Both backends compute the same numbers up to float rounding (tested module by module).

Example:
    >>> from torchrl_ratslam.backends import resolve_backend
    >>> resolve_backend("torch", "cpu", "MyModule")
    'torch'
    >>> resolve_backend("numba", "cuda", "MyModule")
    Traceback (most recent call last):
    ...
    ValueError: MyModule: backend='numba' runs on the CPU only, got device cuda
"""

from __future__ import annotations

import importlib.util
import os

__all__ = ["BACKENDS", "ENV_FLAG", "numba_available", "resolve_backend"]

BACKENDS = ("auto", "numba", "torch")
ENV_FLAG = "TORCHRL_RATSLAM_BACKEND"
_HAVE_NUMBA = importlib.util.find_spec("numba") is not None


def numba_available() -> bool:
    """True when numba can be imported (the compiled CPU kernels exist)."""
    return _HAVE_NUMBA


def resolve_backend(backend: str, device, owner: str) -> str:
    """``"numba"`` or ``"torch"`` for a module ``owner`` (named in errors) whose state lives on ``device``."""
    if backend not in BACKENDS:
        raise ValueError(f"{owner}: backend={backend!r}, expected one of {BACKENDS}")
    on_cpu = getattr(device, "type", str(device)) == "cpu"
    if backend == "torch":
        return "torch"
    if backend == "numba":
        if not _HAVE_NUMBA:
            raise ValueError(f"{owner}: backend='numba' but numba cannot be imported: pip install numba")
        if not on_cpu:
            raise ValueError(f"{owner}: backend='numba' runs on the CPU only, got device {device}")
        return "numba"
    env = os.environ.get(ENV_FLAG, "auto").strip().lower()
    if env not in BACKENDS:
        raise ValueError(f"{ENV_FLAG}={env!r}: expected one of {BACKENDS}")
    if env == "torch" or not on_cpu or not _HAVE_NUMBA:
        return "torch"
    return "numba"
