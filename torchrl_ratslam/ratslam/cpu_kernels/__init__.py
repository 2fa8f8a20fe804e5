"""Compiled CPU kernels (numba) for the per-frame hot paths of the RatSLAM core.

On the CPU, a pose-cell step written as tensor operations costs about sixty small torch calls, and an
experience-map relaxation ten per pass: at one stream the dispatch overhead of those calls, not the
arithmetic, sets the frame rate. The kernels here run the same algorithms as one compiled loop nest per
call, on the numpy views of the (contiguous, CPU) tensors, without copies:

* :func:`pose_cell_frames`: ``F`` complete pose-cell frames of ``B`` streams (excitation, inhibition,
  global inhibition, normalisation, rotation, translation, packet-centre read-out), the semantics of
  :class:`~torchrl_ratslam.ratslam.PoseCellNetwork` (module docstring there). The separable circular
  convolutions skip theta rows that are exactly zero, so a compact packet costs a fraction of the grid;
  the result equals the dense convolution up to float rounding.
* :func:`pose_cell_block`: the same attractor + path integration step on one sub-torus block per stream
  (large grids), without the read-out.
* :func:`view_template_injection`: the view-cell decay bookkeeping and energy injection.
* :func:`experience_rule` and :func:`relax_links`: the create / link / jump rule (decided as a
  :class:`MapAction` per stream, then applied) and ``loops``
  degree-normalised Jacobi relaxation passes over every link of every active stream
  (:class:`~torchrl_ratslam.ratslam.ExperienceMap`); :func:`relax_links_sequential`: OpenRatSLAM's
  in-place Gauss-Seidel passes (``exp_relaxation="gauss_seidel"``).
* :func:`block_means_u8` and :func:`l1_bounds`: template views of uint8 images and the column lower
  bounds of local-view matching (:class:`~torchrl_ratslam.ratslam.LocalViewCells`);
  :func:`patch_normalise` (OpenRatSLAM's clamped-window patch normalisation) and :func:`exact_errors`
  (the exact errors of the candidate pairs).

The kernels live in ``pose_cells.py``, ``experience_map.py`` and ``local_view.py`` of this package,
named after the modules they serve; the choice between them and the tensor path is
:func:`torchrl_ratslam.backends.resolve_backend` (one meaning for the whole package).

The torch implementations stay the reference (and the CUDA path); the tests check that both agree.
Set the environment variable ``TORCHRL_RATSLAM_BACKEND=torch`` (or pass ``backend="torch"``) to use the
torch path on the CPU too. Kernels are compiled on first use and cached on disk (``cache=True``).

Example:
    >>> import torch
    >>> from torchrl_ratslam.ratslam import RatSLAMConfig, PoseCellNetwork
    >>> from torchrl_ratslam.ratslam.cpu_kernels import available
    >>> fast = PoseCellNetwork(RatSLAMConfig.from_preset("irat"), backend="auto")
    >>> ref = PoseCellNetwork(RatSLAMConfig.from_preset("irat"), backend="torch")
    >>> v, w, dt = torch.tensor([0.1]), torch.tensor([0.2]), torch.ones(1)
    >>> for _ in range(5):
    ...     a, b = fast.step(v, w, dt), ref.step(v, w, dt)
    >>> same = torch.allclose(fast.activity, ref.activity, atol=1e-6)
    >>> same, fast.backend == ("numba" if available() else "torch")
    (True, True)
"""

from __future__ import annotations

import threading

import torch

from torchrl_ratslam.backends import resolve_backend
from torchrl_ratslam.jit import HAVE_NUMBA as _HAVE_NUMBA
from torchrl_ratslam.jit import numba
from torchrl_ratslam.ratslam.cpu_kernels.experience_map import (
    ExperienceArrays,
    FrameArrays,
    LinkArrays,
    MapAction,
    RuleConstants,
    experience_rule,
    relax_links,
    relax_links_sequential,
)
from torchrl_ratslam.ratslam.cpu_kernels.local_view import (
    block_means_u8,
    exact_errors,
    l1_bounds,
    patch_normalise,
)
from torchrl_ratslam.ratslam.cpu_kernels.pose_cells import (
    pose_cell_block,
    pose_cell_centres,
    pose_cell_frames,
    pose_cell_frames_parallel,
    view_template_injection,
)

__all__ = [
    "available",
    "resolve_backend",
    "pose_cell_frames",
    "pose_cell_frames_parallel",
    "threads_for",
    "run_pose_cell_frames",
    "pose_cell_block",
    "pose_cell_centres",
    "view_template_injection",
    "block_means_u8",
    "l1_bounds",
    "patch_normalise",
    "exact_errors",
    "ExperienceArrays",
    "FrameArrays",
    "LinkArrays",
    "MapAction",
    "RuleConstants",
    "experience_rule",
    "relax_links",
    "relax_links_sequential",
]


def available() -> bool:
    """True when numba can be imported (the compiled CPU kernels exist)."""
    return _HAVE_NUMBA


_PARALLEL = threading.Lock()  # numba's default threading layer takes one parallel call at a time


def run_pose_cell_frames(threads: int, *args) -> None:
    """:func:`pose_cell_frames_parallel` when ``threads > 1`` and no other Python thread is inside a
    parallel kernel (numba's ``workqueue`` layer must not be entered concurrently), otherwise the serial
    :func:`pose_cell_frames`. Both give identical results."""
    if threads > 1 and _PARALLEL.acquire(blocking=False):
        try:
            pose_cell_frames_parallel(*args)
        finally:
            _PARALLEL.release()
    else:
        pose_cell_frames(*args)


def threads_for(batch: int) -> int:
    """Threads for a call over ``batch`` streams: torch's intra-op thread count (``torch.set_num_threads``),
    at most one per stream and at most numba's pool; sets numba's count and returns it."""
    n = max(1, min(torch.get_num_threads(), batch, numba.config.NUMBA_NUM_THREADS))
    if n > 1:
        numba.set_num_threads(n)
    return n
