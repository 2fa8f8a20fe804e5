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
* :func:`relax_links`: ``loops`` degree-normalised Jacobi relaxation passes over every link of every
  active stream (:class:`~torchrl_ratslam.ratslam.ExperienceMap`).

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

import math
import os
import threading

import numpy as np

try:  # numba is a core dependency; the torch path still works where it cannot be imported
    import numba
    from numba import njit, prange

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only on installs without numba
    _HAVE_NUMBA = False
    prange = range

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
    "experience_rule",
    "relax_links",
]

_BACKENDS = ("auto", "numba", "torch")


def available() -> bool:
    """True when numba can be imported (the compiled CPU kernels exist)."""
    return _HAVE_NUMBA


def resolve_backend(backend: str, device, owner: str) -> str:
    """``"numba"`` or ``"torch"`` for a module on ``device``.

    ``"auto"`` picks numba on the CPU when it is importable and ``TORCHRL_RATSLAM_BACKEND`` is not
    ``"torch"``; ``"numba"`` insists (error without numba or off the CPU); ``"torch"`` always uses the
    tensor-operation path (any device)."""
    if backend not in _BACKENDS:
        raise ValueError(f"{owner}: backend={backend!r}, expected one of {_BACKENDS}")
    on_cpu = getattr(device, "type", str(device)) == "cpu"
    if backend == "torch":
        return "torch"
    if backend == "numba":
        if not _HAVE_NUMBA:
            raise ValueError(f"{owner}: backend='numba' but numba cannot be imported: pip install numba")
        if not on_cpu:
            raise ValueError(f"{owner}: backend='numba' runs on the CPU only, got device {device}")
        return "numba"
    env = os.environ.get("TORCHRL_RATSLAM_BACKEND", "auto")
    if env not in _BACKENDS:
        raise ValueError(f"TORCHRL_RATSLAM_BACKEND={env!r}: expected one of {_BACKENDS}")
    if env == "torch" or not on_cpu or not _HAVE_NUMBA:
        return "torch"
    return "numba"


def _jit(fn):
    return njit(cache=True, nogil=True)(fn) if _HAVE_NUMBA else fn


def _jit_parallel(fn):
    return njit(cache=True, nogil=True, parallel=True)(fn) if _HAVE_NUMBA else fn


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
    import torch

    n = max(1, min(torch.get_num_threads(), batch, numba.config.NUMBA_NUM_THREADS))
    if n > 1:
        numba.set_num_threads(n)
    return n


def _jit_inline(fn):
    return njit(cache=True, nogil=True, inline="always")(fn) if _HAVE_NUMBA else fn


@_jit_inline
def _wrap(i, n):
    """``i mod n`` for ``i`` a few periods off at most (no integer division on the hot paths)."""
    while i < 0:
        i += n
    while i >= n:
        i -= n
    return i


# ------------------------------------------------------------------------------------------------------
# pose cells. A block (nx, ny, nt) is processed as nx * ny theta rows with a row flag each: a row whose
# flag is False is zero, whatever its memory holds, and is never read; only the final write-back
# materialises the zeros. Work is therefore proportional to the rows the packet occupies.
@_jit
def _conv_t(src, flag, w, dst, buf):
    """``dst[x, y] = circular correlation of src[x, y, :] with w`` for flagged rows."""
    nx, ny, nt = src.shape
    width = w.shape[0]
    h = width // 2
    for x in range(nx):
        for y in range(ny):
            if not flag[x, y]:
                continue
            s = src[x, y]
            if nt >= width:  # buf = row[-h:] + row + row[:width - 1 - h], as three contiguous copies
                for t in range(h):
                    buf[t] = s[nt - h + t]
                for t in range(nt):
                    buf[h + t] = s[t]
                for t in range(width - 1 - h):
                    buf[h + nt + t] = s[t]
            else:
                for j in range(nt + width - 1):
                    buf[j] = s[_wrap(j - h, nt)]
            row = dst[x, y]
            w0 = w[0]
            for t in range(nt):
                row[t] = w0 * buf[t]
            for k in range(1, width):
                wk = w[k]
                for t in range(nt):
                    row[t] += wk * buf[t + k]


@_jit
def _conv_y(src, flag_in, w, dst, flag_out, pad):
    """Circular correlation along y, one x-plane at a time: the plane's rows are copied into ``pad``
    (``(ny + width - 1, nt)``, wrapped, unflagged rows as zeros) so that each tap is one contiguous
    multiply-add over the whole plane. Output planes are dense (every row written); ``flag_out`` marks
    the rows that have at least one flagged tap."""
    nx, ny, nt = src.shape
    width = w.shape[0]
    h = width // 2
    n = ny * nt
    pf = pad.reshape(pad.size)
    for x in range(nx):
        hit = False
        for y in range(ny):
            if flag_in[x, y]:
                hit = True
                break
        if not hit:
            for y in range(ny):
                flag_out[x, y] = False
            continue
        for j in range(ny + width - 1):
            yy = _wrap(j - h, ny)
            if flag_in[x, yy]:
                for t in range(nt):
                    pad[j, t] = src[x, yy, t]
            else:
                for t in range(nt):
                    pad[j, t] = 0.0
        o = dst[x].reshape(n)
        w0 = w[0]
        for i in range(n):
            o[i] = w0 * pf[i]
        for k in range(1, width):
            wk = w[k]
            off = k * nt
            for i in range(n):
                o[i] += wk * pf[off + i]
        for y in range(ny):
            any_tap = False
            for k in range(width):
                if flag_in[x, _wrap(y + k - h, ny)]:
                    any_tap = True
                    break
            flag_out[x, y] = any_tap


@_jit
def _conv_x(src, flag_in, w, dst, flag_out, plane):
    """Circular correlation along x, one whole (ny, nt) plane per tap. ``src`` must hold valid (dense)
    planes wherever a row of the plane is flagged (the output of :func:`_conv_y`). Output planes with at
    least one flagged input plane are dense; ``flag_out`` marks rows with a flagged tap. ``plane``:
    (nx,) bool scratch."""
    nx, ny, nt = src.shape
    width = w.shape[0]
    h = width // 2
    n = ny * nt
    for x in range(nx):
        hit = False
        for y in range(ny):
            if flag_in[x, y]:
                hit = True
                break
        plane[x] = hit
    for x in range(nx):
        o = dst[x].reshape(n)
        first = True
        for k in range(width):
            xx = _wrap(x + k - h, nx)
            if not plane[xx]:
                continue
            wk = w[k]
            sp = src[xx].reshape(n)
            if first:
                for i in range(n):
                    o[i] = wk * sp[i]
                first = False
            else:
                for i in range(n):
                    o[i] += wk * sp[i]
        for y in range(ny):
            any_tap = False
            if not first:
                for k in range(width):
                    if flag_in[_wrap(x + k - h, nx), y]:
                        any_tap = True
                        break
            flag_out[x, y] = any_tap


@_jit
def _attract(P, f_in, ke, ki, g, out, f_out, s1, s2, f1, f3, buf, pad, plane):
    """``out = max(E - K_i * E - g, 0)`` with ``E = K_e * P`` (rows of ``P`` flagged in ``f_in``); returns
    the total (float64) and the rows of ``out`` in ``f_out``. ``P`` may be ``out`` itself (it is read
    before ``out`` is written). ``s1``, ``s2``: scratch blocks; ``f1``, ``f3``: scratch flags; ``buf``:
    row scratch; ``pad``: (ny + width - 1, nt) scratch; ``plane``: (nx,) bool scratch."""
    nx, ny, nt = P.shape
    _conv_t(P, f_in, ke, s1, buf)
    _conv_y(s1, f_in, ke, s2, f1, pad)
    _conv_x(s2, f1, ke, out, f_out, plane)  # out = E, rows flagged in f_out
    _conv_t(out, f_out, ki, s1, buf)
    _conv_y(s1, f_out, ki, s2, f3, pad)  # s2 = K_i along (th, y) of E, dense planes
    for x in range(nx):
        hit = False
        for y in range(ny):
            if f3[x, y]:
                hit = True
                break
        plane[x] = hit
    width = ki.shape[0]
    h = width // 2
    n = ny * nt
    acc = pad.reshape(pad.size)[:n]
    g32 = P.dtype.type(g)
    total = 0.0
    for x in range(nx):
        rows = False
        for y in range(ny):
            if f_out[x, y]:
                rows = True
                break
        if not rows:  # E = 0 on this plane, so E - K_i * E - g < 0: clipped to 0
            continue
        for i in range(n):
            acc[i] = 0.0
        for k in range(width):
            xx = _wrap(x + k - h, nx)
            if plane[xx]:
                wk = ki[k]
                sp = s2[xx].reshape(n)
                for i in range(n):
                    acc[i] += wk * sp[i]
        for y in range(ny):
            if not f_out[x, y]:
                continue
            row = out[x, y]
            base = y * nt
            zero = row.dtype.type(0.0)
            rsum = zero
            for t in range(nt):  # branch-free, so it vectorises
                v = max(row[t] - acc[base + t] - g32, zero)
                row[t] = v
                rsum += v
            total += rsum
            f_out[x, y] = rsum > zero
    return total


@_jit
def _normalise_rotate(P, flag, total, rot, buf):
    """Divide by ``total`` (no rotation) or shift along theta by ``rot`` cells with the normalisation
    folded into the two interpolation weights, on flagged rows."""
    nx, ny, nt = P.shape
    one = P.dtype.type(1.0)
    tot = P.dtype.type(total)
    if rot == 0.0:
        for x in range(nx):
            for y in range(ny):
                if flag[x, y]:
                    row = P[x, y]
                    for t in range(nt):
                        row[t] = row[t] / tot
        return
    fl = math.floor(rot)
    s = int(fl) % nt
    frac = P.dtype.type(rot - fl)
    scale = one / tot
    w_lo = (one - frac) * scale
    w_hi = frac * scale
    lo = nt - s  # buf holds the row twice: row[(t - s) mod nt] = buf[t + lo]
    for x in range(nx):
        for y in range(ny):
            if not flag[x, y]:
                continue
            row = P[x, y]
            for t in range(nt):
                buf[t] = row[t]
                buf[t + nt] = row[t]
            for t in range(nt):
                row[t] = w_lo * buf[t + lo] + w_hi * buf[t + lo - 1]


@_jit
def _shift(P, flag, keep, pos, neg, axis, dst, flag_out):
    """Linear-interpolation circular shift by at most one cell along ``axis`` (0: x, 1: y) with per-theta
    weights: ``dst = keep * P + pos * P[.. - 1] + neg * P[.. + 1]`` (row flags propagate)."""
    nx, ny, nt = P.shape
    for x in range(nx):
        for y in range(ny):
            if axis == 0:
                xm, ym, xp, yp = _wrap(x - 1, nx), y, _wrap(x + 1, nx), y
            else:
                xm, ym, xp, yp = x, _wrap(y - 1, ny), x, _wrap(y + 1, ny)
            a, b, c = flag[x, y], flag[xm, ym], flag[xp, yp]
            flag_out[x, y] = a or b or c
            if not (a or b or c):
                continue
            row = dst[x, y]
            if a:
                src = P[x, y]
                for t in range(nt):
                    row[t] = src[t] * keep[t]
            else:
                for t in range(nt):
                    row[t] = 0.0
            if b:
                src = P[xm, ym]
                for t in range(nt):
                    row[t] += src[t] * pos[t]
            if c:
                src = P[xp, yp]
                for t in range(nt):
                    row[t] += src[t] * neg[t]


@_jit
def _translate(P, flag, trans, cw, tmp, f_tmp, w3):
    """Move each theta slot by ``trans`` cells along its heading in ``ceil(|trans|)`` sub-steps of at most
    one cell; ``cw (2, 3, 2, nt)`` float64: per direction (forward, backwards) ``max(c, 0)``,
    ``max(-c, 0)``, ``|c|`` of ``c = (cos, sin)(heading)``. Each sub-step shifts along x into ``tmp``
    and along y back into ``P``; flags in ``flag``. ``w3 (3, nt)``: weight scratch."""
    speed = abs(trans)
    if speed == 0.0:
        return
    nt = P.shape[2]
    back = 1 if trans < 0 else 0
    n_sub = max(int(math.ceil(speed)), 1)
    v = speed / n_sub
    one = P.dtype.type(1.0)
    keep, pos, neg = w3[0], w3[1], w3[2]
    for _ in range(n_sub):
        for axis in range(2):
            for t in range(nt):
                pos[t] = P.dtype.type(v * cw[back, 0, axis, t])
                neg[t] = P.dtype.type(v * cw[back, 1, axis, t])
                keep[t] = one - P.dtype.type(v * cw[back, 2, axis, t])
            if axis == 0:
                _shift(P, flag, keep, pos, neg, 0, tmp, f_tmp)
            else:
                _shift(tmp, f_tmp, keep, pos, neg, 1, P, flag)


@_jit
def _centre(P, flag, r, out):
    """Packet centre of one stream's full grid ``P (X, Y, TH)`` (rows flagged in ``flag``) into
    ``out (3,)``: first maximum in flat order, the wrapped +-r window around it, its three marginals and
    their circular means (cells)."""
    nx, ny, nt = P.shape
    best = -1.0
    cx = cy = ct = 0
    for x in range(nx):
        for y in range(ny):
            if not flag[x, y]:
                continue
            row = P[x, y]
            for t in range(nt):
                if row[t] > best:
                    best = row[t]
                    cx, cy, ct = x, y, t
    w = 2 * r + 1
    mx = np.zeros(w)
    my = np.zeros(w)
    mt = np.zeros(w)
    for i in range(w):
        xi = (cx + i - r) % nx
        for j in range(w):
            yj = (cy + j - r) % ny
            if not flag[xi, yj]:
                continue
            for k in range(w):
                v = P[xi, yj, (ct + k - r) % nt]
                mx[i] += v
                my[j] += v
                mt[k] += v
    for a in range(3):
        n = (nx, ny, nt)[a]
        c = (cx, cy, ct)[a]
        m = mx if a == 0 else (my if a == 1 else mt)
        s_sum = 0.0
        c_sum = 0.0
        for i in range(w):
            ang = ((c + i - r) % n) * (2.0 * math.pi / n)
            s_sum += m[i] * math.sin(ang)
            c_sum += m[i] * math.cos(ang)
        val = math.atan2(s_sum, c_sum) * (n / (2.0 * math.pi))
        val = val % n
        if val >= n:
            val -= n
        out[a] = val


@_jit
def _row_flags(P, flag):
    """``flag[x, y]``: row ``P[x, y, :]`` has a non-zero entry."""
    nx, ny, nt = P.shape
    for x in range(nx):
        for y in range(ny):
            row = P[x, y]
            m = abs(row[0])
            for t in range(1, nt):  # a branch-free max vectorises; an early exit does not
                m = max(m, abs(row[t]))
            flag[x, y] = m != 0.0


@_jit
def _write_back(src, flag, dst):
    """``dst = src`` on flagged rows, zero elsewhere."""
    nx, ny, nt = src.shape
    for x in range(nx):
        for y in range(ny):
            row = dst[x, y]
            if flag[x, y]:
                s = src[x, y]
                for t in range(nt):
                    row[t] = s[t]
            else:
                for t in range(nt):
                    row[t] = 0.0


@_jit
def _scratch(P, width):
    """Work arrays for blocks shaped like ``P (nx, ny, nt)`` and kernels up to ``width`` taps: three
    blocks, four row-flag arrays, a row buffer, a plane pad, a plane-flag array and weight rows."""
    nx, ny, nt = P.shape
    dt = P.dtype
    blocks = (np.empty((nx, ny, nt), dt), np.empty((nx, ny, nt), dt), np.empty((nx, ny, nt), dt))
    flags = (
        np.empty((nx, ny), np.bool_),
        np.empty((nx, ny), np.bool_),
        np.empty((nx, ny), np.bool_),
        np.empty((nx, ny), np.bool_),
    )
    buf = np.empty(2 * nt + width, dt)
    pad = np.empty((max(ny + width - 1, 1), nt), dt)
    return (*blocks, *flags, buf, pad, np.empty(nx, np.bool_), np.empty((3, nt), dt))


@_jit
def _stream_frames(P, centre, ke, ki, g, trans, rot, cw, r, stale):
    """``F`` frames of one stream, in place on ``P (X, Y, TH)`` and ``centre (3,)``; ``trans``,
    ``rot (F,)`` (see :func:`pose_cell_frames`)."""
    nx, ny, nt = P.shape
    F = trans.shape[0]
    if F == 0:
        return
    out, s1, s2, f_in, f_out, f1, f3, buf, pad, plane, w3 = _scratch(P, max(ke.shape[0], ki.shape[0]))
    prev = np.empty_like(out)
    _row_flags(P, f_in)
    src = P  # the activity before this frame (with rows f_in); frames alternate between out and prev
    for f in range(F):
        if f > 0:
            src, out = out, prev if f == 1 else src
            f_in[:, :] = f_out
        total = _attract(src, f_in, ke, ki, g, out, f_out, s1, s2, f1, f3, buf, pad, plane)
        if total <= 0.0:
            if f > 0 or stale:  # re-seed at the centre of the activity before this frame
                _centre(src, f_in, r, centre)
            f_out[:, :] = False
            ix = int(np.rint(centre[0])) % nx
            iy = int(np.rint(centre[1])) % ny
            it = int(np.rint(centre[2])) % nt
            out[ix, iy, :] = 0.0
            out[ix, iy, it] = 1.0
            f_out[ix, iy] = True
            total = 1.0
        _normalise_rotate(out, f_out, total, rot[f], buf)
        _translate(out, f_out, trans[f], cw, s1, f1, w3)
    _write_back(out, f_out, P)
    _centre(P, f_out, r, centre)


@_jit
def pose_cell_frames(activity, centre, ke, ki, g, trans, rot, cw, r, stale):
    """``F`` full-grid pose-cell frames for ``B`` streams, in place.

    Args:
        activity: ``(B, X, Y, TH)`` float32/float64 C-contiguous; replaced by the new activity.
        centre: ``(B, 3)`` packet centres (cells); replaced by the centre after the last frame.
        ke, ki: excitation / inhibition 1-D kernels (activity dtype).
        g: global inhibition. trans, rot: ``(B, F)`` float64 translation / rotation in cells per frame.
        cw: ``(2, 3, 2, TH)`` float64 heading weights (see :func:`_translate`). r: read-out radius.
        stale: the stored centre is out of date (recompute it before it is needed for a re-seed).

    A stream whose activity dies (total <= 0 after global inhibition) restarts with one unit at the
    rounded centre of its activity before that frame, as the torch path does."""
    for b in range(activity.shape[0]):
        _stream_frames(activity[b], centre[b], ke, ki, g, trans[b], rot[b], cw, r, stale)


@_jit_parallel
def pose_cell_frames_parallel(activity, centre, ke, ki, g, trans, rot, cw, r, stale):
    """:func:`pose_cell_frames` with the streams spread over numba's threads. Each stream is computed
    whole by one thread, so the result does not depend on the thread count or scheduling."""
    for b in prange(activity.shape[0]):
        _stream_frames(activity[b], centre[b], ke, ki, g, trans[b], rot[b], cw, r, stale)


@_jit
def pose_cell_block(block, ke, ki, g, trans, rot, cw, totals):
    """One attractor + path-integration step on a sub-torus block per stream, in place.

    ``block (B, sx, sy, st)`` (C-contiguous), ``trans``/``rot (B,)`` float64 cells, ``cw (B, 2, 3, 2, st)``
    float64 heading weights of each theta slot. ``totals (B,)`` receives the activity total after global
    inhibition; a stream with total <= 0 is left unchanged (the caller falls back to the full grid)."""
    B, nx, ny, nt = block.shape
    out, s1, s2, f_in, f_out, f1, f3, buf, pad, plane, w3 = _scratch(block[0], max(ke.shape[0], ki.shape[0]))
    for b in range(B):
        _row_flags(block[b], f_in)
        total = _attract(block[b], f_in, ke, ki, g, out, f_out, s1, s2, f1, f3, buf, pad, plane)
        totals[b] = total
        if total <= 0.0:
            continue
        _normalise_rotate(out, f_out, total, rot[b], buf)
        _translate(out, f_out, trans[b], cw[b], s1, f1, w3)
        _write_back(out, f_out, block[b])


@_jit
def pose_cell_centres(activity, r, centre):
    """Packet centres ``centre (B, 3)`` of full grids ``activity (B, X, Y, TH)`` (see :func:`_centre`)."""
    nx, ny = activity.shape[1], activity.shape[2]
    flag = np.empty((nx, ny), np.bool_)
    for b in range(activity.shape[0]):
        _row_flags(activity[b], flag)
        _centre(activity[b], flag, r, centre[b])


@_jit
def view_template_injection(
    activity,
    centre,
    vt_cell,
    vt_decay,
    num_vt,
    current_vt,
    vt_id,
    vt_rad,
    active,
    decay0,
    restore,
    energy0,
    excl,
):
    """:meth:`PoseCellNetwork.on_view_template` for every active stream, in place (the tables must already
    hold a slot for each new template). ``vt_id (B,)`` int64, ``vt_rad (B,)`` float64 rad, ``active (B,)``
    bool; ``decay0`` = ``vt_active_decay``, ``restore`` = ``pc_vt_restore``, ``energy0`` =
    ``pc_vt_inject_energy``, ``excl`` = ``pc_vt_recent_exclusion``."""
    B, nx, ny, nt = activity.shape
    dt = activity.dtype
    cap = vt_decay.shape[1]
    for b in range(B):
        if not active[b]:
            continue
        vt = vt_id[b]
        slot = min(max(vt, 0), cap - 1)
        if vt >= num_vt[b]:  # new template: remember where the packet is
            for a in range(3):
                vt_cell[b, slot, a] = centre[b, a]
            vt_decay[b, slot] = decay0
            num_vt[b] += 1
        else:
            n = num_vt[b]
            old_enough = n <= excl or vt < n - excl
            dec = vt_decay[b, slot]
            if vt == current_vt[b]:
                dec = dt.type(dec + dt.type(decay0))
            vt_decay[b, slot] = dec
            energy = dt.type(energy0 * (30.0 - math.exp(1.2 * dec)) / 30.0)
            if old_enough and energy > 0:
                th = vt_cell[b, slot, 2] + dt.type(vt_rad[b]) / dt.type(2 * math.pi) * dt.type(nt)
                th = th % nt
                ix = int(vt_cell[b, slot, 0]) % nx
                iy = int(vt_cell[b, slot, 1]) % ny
                ith = int(th) % nt
                activity[b, ix, iy, ith] += energy
        for i in range(num_vt[b]):
            vt_decay[b, i] = max(vt_decay[b, i] - dt.type(restore), dt.type(decay0))
        current_vt[b] = vt


# ------------------------------------------------------------------------------------------------------
# local view
@_jit
def block_means_u8(images, y0, x0, by, bx, out):
    """Template view of uint8 images: ``out[n, i, j]`` = mean of the ``by x bx`` pixel block (and, for
    ``images (N, H, W, 3)``, the three channels) at row ``y0 + i * by``, column ``x0 + j * bx``, over
    255. ``images (N, H, W)`` or ``(N, H, W, 3)`` (any strides); ``out (N, ty, tx)`` float. Block sums
    are exact integers (the ``by`` rows are first added column-wise, a contiguous vectorised loop);
    one division per cell."""
    N, ty, tx = out.shape
    nc = 1 if images.ndim == 3 else images.shape[3]
    denom = out.dtype.type(255.0 * by * bx * nc)
    width = tx * bx
    cols = np.zeros(width * nc, np.int32)
    for n in range(N):
        for i in range(ty):
            cols[:] = 0
            for yy in range(y0 + i * by, y0 + (i + 1) * by):
                if images.ndim == 3:
                    row = images[n, yy, x0 : x0 + width]
                    for c in range(width):
                        cols[c] += row[c]
                else:
                    img = images[n, yy, x0 : x0 + width]
                    for c in range(width):
                        for ch in range(nc):
                            cols[c * nc + ch] += img[c, ch]
            step = bx * nc
            for j in range(tx):
                acc = 0
                for c in range(j * step, (j + 1) * step):
                    acc += cols[c]
                out[n, i, j] = out.dtype.type(acc) / denom


@_jit
def l1_bounds(q, prof, ok, out):
    """Column lower bounds of the local-view match: ``out[b, t, o] = sum_c |q[b, o', c] - prof[b, t, o'',
    c]| / w`` (``o' = o`` when ``q`` has one row per offset, else 0; ``o''`` likewise for ``prof``), and
    ``inf`` where ``ok[b, t]`` is False (template pre-filtered out).

    ``q (B, Q, w)``, ``prof (B, T, R, w)`` (any strides), ``ok (B, T)`` bool, ``out (B, T, n_off)``."""
    B, T, n_off = out.shape
    w = q.shape[2]
    per_q = q.shape[1] > 1
    per_p = prof.shape[2] > 1
    inv = out.dtype.type(1.0 / w)
    for b in range(B):
        for t in range(T):
            if not ok[b, t]:
                for o in range(n_off):
                    out[b, t, o] = math.inf
                continue
            for o in range(n_off):
                qa = q[b, o if per_q else 0]
                pa = prof[b, t, o if per_p else 0]
                acc = out.dtype.type(0.0)
                for c in range(w):
                    acc += abs(qa[c] - pa[c])
                out[b, t, o] = acc * inv


# ------------------------------------------------------------------------------------------------------
# experience map
@_jit_inline
def _wrap_angle(x):
    """(-pi, pi], as :func:`~torchrl_ratslam.ratslam.experience_map.wrap_angle`."""
    return x - 2.0 * math.pi * math.ceil((x - math.pi) / (2.0 * math.pi))


@_jit
def experience_rule(
    pc, vt, vt_rad, allow, act,
    exp_pc, exp_vt, exp_pose, num_exps,
    link_src, link_dst, link_d, link_heading, link_facing, link_dt, num_links,
    current, prev_vt, last_current, accum_x, accum_y, accum_facing, accum_time,
    new_exp, closed_loop, dims, thr, initial_th,
):  # fmt: skip
    """The create / link / jump rule of :class:`~torchrl_ratslam.ratslam.ExperienceMap` for every stream,
    in place (the storage must hold one more experience and link than the largest counts).

    ``pc (B, 3)`` centres, ``vt (B,)`` template ids, ``vt_rad (B,)``, ``allow``/``act (B,)`` bool; the
    map state arrays as in the class; ``new_exp``/``closed_loop (B,)`` bool outputs; ``dims (3,)`` the
    pose-cell grid; ``thr`` = ``exp_delta_pc_threshold``; ``initial_th`` the first experience's th."""
    B = pc.shape[0]
    two_pi = 2.0 * math.pi
    for b in range(B):
        new_exp[b] = False
        closed_loop[b] = False
        if not act[b]:
            continue
        n = num_exps[b]
        cur = current[b]
        has_cur = cur >= 0
        v = vt[b]
        # toroidal distances to the experiences of this template; the closest, and the closest other one
        c0 = pc[b, 0] % dims[0]
        c1 = pc[b, 1] % dims[1]
        c2 = (pc[b, 2] - vt_rad[b] / two_pi * dims[2]) % dims[2]
        best_any, best_any_d = 0, math.inf
        best_o, best_o_d = 0, math.inf
        has_tpl = False
        delta_cur = math.inf
        for i in range(n):
            d0 = abs(c0 - exp_pc[b, i, 0])
            d1 = abs(c1 - exp_pc[b, i, 1])
            d2 = abs(c2 - exp_pc[b, i, 2])
            d0 = min(d0, dims[0] - d0)
            d1 = min(d1, dims[1] - d1)
            d2 = min(d2, dims[2] - d2)
            delta = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if i == cur:
                delta_cur = delta
            if exp_vt[b, i] != v:
                continue
            has_tpl = True
            if delta < best_any_d:
                best_any, best_any_d = i, delta
            if i != cur and delta < best_o_d:
                best_o, best_o_d = i, delta
        first = not has_cur and n == 0
        tele_jump = not has_cur and n > 0 and has_tpl
        tele_create = not has_cur and n > 0 and not has_tpl
        new_tpl = has_cur and not has_tpl
        moved = has_cur and has_tpl and (delta_cur > thr or v != prev_vt[b])
        loop = moved and best_o_d < thr
        moved_create = moved and not loop
        ok = allow[b]
        create = ok and (first or tele_create or new_tpl or moved_create)
        link_new = ok and (new_tpl or moved_create)
        exists = False
        if loop:
            for l_ in range(num_links[b]):
                s_, d_ = link_src[b, l_], link_dst[b, l_]
                if (s_ == cur and d_ == best_o) or (s_ == best_o and d_ == cur):
                    exists = True
                    break
        add_link = link_new or (ok and loop and not exists)
        new_cur = n if create else cur
        if tele_jump or (not ok and moved_create):
            new_cur = best_any
        if loop:
            new_cur = best_o
        event = create or new_cur != cur
        # geometry of a new experience / link, from the accumulated odometry
        ax, ay, af = accum_x[b], accum_y[b], accum_facing[b]
        if create:
            if first:
                px, py, pth = 0.0, 0.0, initial_th
            else:
                base = cur if has_cur else last_current[b]
                bx = exp_pose[b, base, 0] if base >= 0 else 0.0
                by = exp_pose[b, base, 1] if base >= 0 else 0.0
                px, py, pth = bx + ax, by + ay, _wrap_angle(af - vt_rad[b])
            exp_pc[b, n, 0] = pc[b, 0] % dims[0]
            exp_pc[b, n, 1] = pc[b, 1] % dims[1]
            exp_pc[b, n, 2] = pc[b, 2] % dims[2]
            exp_vt[b, n] = v
            exp_pose[b, n, 0] = px
            exp_pose[b, n, 1] = py
            exp_pose[b, n, 2] = pth
            num_exps[b] = n + 1
        if add_link:
            th_cur = exp_pose[b, max(cur, 0), 2]
            slot = num_links[b]
            link_src[b, slot] = cur
            link_dst[b, slot] = n if link_new else best_o
            link_d[b, slot] = math.hypot(ax, ay)
            link_heading[b, slot] = _wrap_angle(math.atan2(ay, ax) - th_cur)
            link_facing[b, slot] = _wrap_angle(af - vt_rad[b] - th_cur)
            link_dt[b, slot] = accum_time[b]
            num_links[b] = slot + 1
        current[b] = new_cur
        if event:
            accum_x[b] = 0.0
            accum_y[b] = 0.0
            accum_time[b] = 0.0
            if new_cur >= 0:
                accum_facing[b] = _wrap_angle(exp_pose[b, new_cur, 2] + vt_rad[b])
        new_exp[b] = create
        closed_loop[b] = loop


@_jit
def relax_links(pose, src, dst, d, heading, facing, n_links, active, alpha, loops):
    """``loops`` degree-normalised Jacobi passes per active stream, in place on ``pose (B, N, 3)``.

    Each pass computes, from the same poses, every link ``i -> j``'s position error
    ``p_j - p_i - d (cos, sin)(th_i + heading)`` and facing error ``wrap(th_j - th_i - facing)``, then
    moves node ``k`` by ``alpha / deg(k)`` times the sum of its links' errors (``+`` as source, ``-`` as
    destination); headings are wrapped to ``(-pi, pi]`` after the last pass (as ``wrap_angle``).
    ``src, dst (B, L)`` int64, ``d, heading, facing (B, L)``, ``n_links (B,)``, ``active (B,)`` bool."""
    B, N = pose.shape[0], pose.shape[1]
    two_pi = 2.0 * math.pi
    corr = np.empty((N, 3))
    deg = np.empty(N)
    for b in range(B):
        L = n_links[b]
        if not active[b] or L == 0 or loops == 0:
            continue
        deg[:] = 0.0
        for l_ in range(L):
            deg[src[b, l_]] += 1.0
            deg[dst[b, l_]] += 1.0
        for k in range(N):
            deg[k] = alpha / max(deg[k], 1.0)
        P = pose[b]
        for _ in range(loops):
            corr[:, :] = 0.0
            for l_ in range(L):
                i = src[b, l_]
                j = dst[b, l_]
                ang = P[i, 2] + heading[b, l_]
                ex = P[j, 0] - P[i, 0] - d[b, l_] * math.cos(ang)
                ey = P[j, 1] - P[i, 1] - d[b, l_] * math.sin(ang)
                ef = P[j, 2] - P[i, 2] - facing[b, l_]
                ef -= two_pi * np.rint(ef / two_pi)
                si, sj = deg[i], deg[j]
                corr[i, 0] += si * ex
                corr[i, 1] += si * ey
                corr[i, 2] += si * ef
                corr[j, 0] -= sj * ex
                corr[j, 1] -= sj * ey
                corr[j, 2] -= sj * ef
            for k in range(N):
                P[k, 0] += corr[k, 0]
                P[k, 1] += corr[k, 1]
                P[k, 2] += corr[k, 2]
        for k in range(N):
            th = P[k, 2]
            P[k, 2] = th - two_pi * math.ceil((th - math.pi) / two_pi)  # (-pi, pi], as wrap_angle
