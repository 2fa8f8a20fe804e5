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

import numpy as np

try:  # numba is a core dependency; the torch path still works where it cannot be imported
    from numba import njit

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only on installs without numba
    _HAVE_NUMBA = False

__all__ = [
    "available",
    "resolve_backend",
    "pose_cell_frames",
    "pose_cell_block",
    "pose_cell_centres",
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


# ------------------------------------------------------------------------------------------------------
# pose cells: row-wise separable circular convolutions on one (nx, ny, nt) block
@_jit
def _conv_t(src, flag, w, dst, buf):
    """``dst[x, y] = circular correlation of src[x, y, :] with w`` for flagged rows, zero elsewhere."""
    nx, ny, nt = src.shape
    width = w.shape[0]
    h = width // 2
    for x in range(nx):
        for y in range(ny):
            if not flag[x, y]:
                for t in range(nt):
                    dst[x, y, t] = 0.0
                continue
            for j in range(nt + width - 1):
                buf[j] = src[x, y, (j - h) % nt]
            for t in range(nt):
                acc = 0.0
                for k in range(width):
                    acc += w[k] * buf[t + k]
                dst[x, y, t] = acc


@_jit
def _conv_y(src, flag_in, w, dst, flag_out, acc):
    """Circular correlation along y, row by row; rows whose every tap is an unflagged (zero) row are
    zero and unflagged in ``flag_out``."""
    nx, ny, nt = src.shape
    width = w.shape[0]
    h = width // 2
    for x in range(nx):
        for y in range(ny):
            hit = False
            for t in range(nt):
                acc[t] = 0.0
            for k in range(width):
                yy = (y + k - h) % ny
                if flag_in[x, yy]:
                    hit = True
                    wk = w[k]
                    for t in range(nt):
                        acc[t] += wk * src[x, yy, t]
            flag_out[x, y] = hit
            for t in range(nt):
                dst[x, y, t] = acc[t]


@_jit
def _conv_x(src, flag_in, w, dst, flag_out, acc):
    """Circular correlation along x, row by row (as :func:`_conv_y`)."""
    nx, ny, nt = src.shape
    width = w.shape[0]
    h = width // 2
    for x in range(nx):
        for y in range(ny):
            hit = False
            for t in range(nt):
                acc[t] = 0.0
            for k in range(width):
                xx = (x + k - h) % nx
                if flag_in[xx, y]:
                    hit = True
                    wk = w[k]
                    for t in range(nt):
                        acc[t] += wk * src[xx, y, t]
            flag_out[x, y] = hit
            for t in range(nt):
                dst[x, y, t] = acc[t]


@_jit
def _attract(P, ke, ki, g, out, s1, s2, f0, f1, f2, f3, buf, acc):
    """``out = max(E - K_i * E - g, 0)`` with ``E = K_e * P`` on one block; returns the total (float64)
    and leaves the non-zero-row flags of ``out`` in ``f2``. ``s1``, ``s2``: scratch blocks; ``f*``:
    (nx, ny) bool scratch; ``buf``, ``acc``: row scratch."""
    nx, ny, nt = P.shape
    for x in range(nx):
        for y in range(ny):
            nz = False
            for t in range(nt):
                if P[x, y, t] != 0.0:
                    nz = True
                    break
            f0[x, y] = nz
    _conv_t(P, f0, ke, s1, buf)
    _conv_y(s1, f0, ke, s2, f1, acc)
    _conv_x(s2, f1, ke, out, f2, acc)  # out = E, rows flagged in f2
    _conv_t(out, f2, ki, s1, buf)
    _conv_y(s1, f2, ki, s2, f3, acc)  # s2 = (K_i along th, y) * E; f3 its rows
    width = ki.shape[0]
    h = width // 2
    total = 0.0
    for x in range(nx):
        for y in range(ny):
            if not f2[x, y]:  # E = 0 here, so E - K_i * E - g < 0: the cell is clipped to 0
                for t in range(nt):
                    out[x, y, t] = 0.0
                continue
            for t in range(nt):
                acc[t] = 0.0
            for k in range(width):
                xx = (x + k - h) % nx
                if f3[xx, y]:
                    wk = ki[k]
                    for t in range(nt):
                        acc[t] += wk * s2[xx, y, t]
            nz = False
            for t in range(nt):
                v = out[x, y, t] - acc[t] - g
                if v > 0.0:
                    out[x, y, t] = v
                    total += v
                    nz = True
                else:
                    out[x, y, t] = 0.0
            f2[x, y] = nz
    return total


@_jit
def _normalise_rotate(P, flag, total, rot, buf):
    """Divide by ``total`` (no rotation) or shift along theta by ``rot`` cells with the normalisation
    folded into the two interpolation weights, on flagged rows (others are zero)."""
    nx, ny, nt = P.shape
    one = P.dtype.type(1.0)
    tot = P.dtype.type(total)
    if rot == 0.0:
        for x in range(nx):
            for y in range(ny):
                if flag[x, y]:
                    for t in range(nt):
                        P[x, y, t] = P[x, y, t] / tot
        return
    fl = math.floor(rot)
    s = int(fl)
    frac = P.dtype.type(rot - fl)
    scale = one / tot
    w_lo = (one - frac) * scale
    w_hi = frac * scale
    for x in range(nx):
        for y in range(ny):
            if not flag[x, y]:
                continue
            for t in range(nt):
                buf[t] = P[x, y, t]
            for t in range(nt):
                P[x, y, t] = w_lo * buf[(t - s) % nt] + w_hi * buf[(t - s - 1) % nt]


@_jit
def _shift(P, flag, keep, pos, neg, axis, dst, flag_out):
    """Linear-interpolation circular shift by at most one cell along ``axis`` (0: x, 1: y) with per-theta
    weights: ``dst = keep * P + pos * P[.. - 1] + neg * P[.. + 1]`` (row flags propagate)."""
    nx, ny, nt = P.shape
    for x in range(nx):
        for y in range(ny):
            if axis == 0:
                xm, ym, xp, yp = (x - 1) % nx, y, (x + 1) % nx, y
            else:
                xm, ym, xp, yp = x, (y - 1) % ny, x, (y + 1) % ny
            a, b, c = flag[x, y], flag[xm, ym], flag[xp, yp]
            flag_out[x, y] = a or b or c
            for t in range(nt):
                v = P.dtype.type(0.0)
                if a:
                    v = P[x, y, t] * keep[t]
                if b:
                    v += P[xm, ym, t] * pos[t]
                if c:
                    v += P[xp, yp, t] * neg[t]
                dst[x, y, t] = v


@_jit
def _translate(P, flag, trans, cw, tmp, f_tmp):
    """Move each theta slot by ``trans`` cells along its heading in ``ceil(|trans|)`` sub-steps of at most
    one cell; ``cw (2, 3, 2, nt)`` float64: per direction (forward, backwards) ``max(c, 0)``,
    ``max(-c, 0)``, ``|c|`` of ``c = (cos, sin)(heading)``. Result in ``P``; flags in ``flag``."""
    speed = abs(trans)
    if speed == 0.0:
        return
    nt = P.shape[2]
    back = 1 if trans < 0 else 0
    n_sub = max(int(math.ceil(speed)), 1)
    v = speed / n_sub
    keep = np.empty(nt, P.dtype)
    pos = np.empty(nt, P.dtype)
    neg = np.empty(nt, P.dtype)
    one = P.dtype.type(1.0)
    for _ in range(n_sub):
        for axis in range(2):
            for t in range(nt):
                pos[t] = P.dtype.type(v * cw[back, 0, axis, t])
                neg[t] = P.dtype.type(v * cw[back, 1, axis, t])
                keep[t] = one - P.dtype.type(v * cw[back, 2, axis, t])
            _shift(P, flag, keep, pos, neg, axis, tmp, f_tmp)
            P[:, :, :] = tmp
            flag[:, :] = f_tmp


@_jit
def _centre(P, r, out):
    """Packet centre of one stream's full grid ``P (X, Y, TH)`` into ``out (3,)``: first maximum in flat
    order, the wrapped +-r window around it, its three marginals and their circular means (cells)."""
    nx, ny, nt = P.shape
    best = -1.0
    cx = cy = ct = 0
    for x in range(nx):
        for y in range(ny):
            for t in range(nt):
                if P[x, y, t] > best:
                    best = P[x, y, t]
                    cx, cy, ct = x, y, t
    w = 2 * r + 1
    mx = np.zeros(w)
    my = np.zeros(w)
    mt = np.zeros(w)
    for i in range(w):
        xi = (cx + i - r) % nx
        for j in range(w):
            yj = (cy + j - r) % ny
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
def pose_cell_frames(activity, centre, ke, ki, g, trans, rot, cw, r, stale):
    """``F`` full-grid pose-cell frames for ``B`` streams, in place.

    Args:
        activity: ``(B, X, Y, TH)`` float32/float64 C-contiguous; replaced by the new activity.
        centre: ``(B, 3)`` packet centres (cells); replaced by the centre after the last frame.
        ke, ki: excitation / inhibition 1-D kernels (activity dtype).
        g: global inhibition. trans, rot: ``(B, F)`` float64 translation / rotation in cells per frame.
        cw: ``(2, 3, 2, TH)`` float64 heading weights (see :func:`_translate`). r: read-out radius.
        stale: the stored centre is out of date (recompute it before it is needed for a re-seed).

    A stream whose activity dies (total <= 0 after global inhibition) restarts with one unit at its
    rounded current centre, as the torch path does."""
    B, nx, ny, nt = activity.shape
    F = trans.shape[1]
    dt = activity.dtype
    out = np.empty((nx, ny, nt), dt)
    s1 = np.empty((nx, ny, nt), dt)
    s2 = np.empty((nx, ny, nt), dt)
    f0 = np.empty((nx, ny), np.bool_)
    f1 = np.empty((nx, ny), np.bool_)
    f2 = np.empty((nx, ny), np.bool_)
    f3 = np.empty((nx, ny), np.bool_)
    width = max(ke.shape[0], ki.shape[0])
    buf = np.empty(nt + width, dt)
    acc = np.empty(nt, dt)
    for b in range(B):
        P = activity[b]
        for f in range(F):
            total = _attract(P, ke, ki, g, out, s1, s2, f0, f1, f2, f3, buf, acc)
            if total <= 0.0:
                if stale or f > 0:
                    _centre(P, r, centre[b])
                for x in range(nx):
                    for y in range(ny):
                        f2[x, y] = False
                out[:, :, :] = 0.0
                ix = int(np.rint(centre[b, 0])) % nx
                iy = int(np.rint(centre[b, 1])) % ny
                it = int(np.rint(centre[b, 2])) % nt
                out[ix, iy, it] = 1.0
                f2[ix, iy] = True
                total = 1.0
            _normalise_rotate(out, f2, total, rot[b, f], buf)
            _translate(out, f2, trans[b, f], cw, s1, f1)
            P[:, :, :] = out
        if F > 0:
            _centre(P, r, centre[b])


@_jit
def pose_cell_block(block, ke, ki, g, trans, rot, cw, totals):
    """One attractor + path-integration step on a sub-torus block per stream, in place.

    ``block (B, sx, sy, st)`` (C-contiguous), ``trans``/``rot (B,)`` float64 cells, ``cw (B, 2, 3, 2, st)``
    float64 heading weights of each theta slot. ``totals (B,)`` receives the activity total after global
    inhibition; a stream with total <= 0 is left unnormalised (the caller falls back to the full grid)."""
    B, nx, ny, nt = block.shape
    dt = block.dtype
    out = np.empty((nx, ny, nt), dt)
    s1 = np.empty((nx, ny, nt), dt)
    s2 = np.empty((nx, ny, nt), dt)
    f0 = np.empty((nx, ny), np.bool_)
    f1 = np.empty((nx, ny), np.bool_)
    f2 = np.empty((nx, ny), np.bool_)
    f3 = np.empty((nx, ny), np.bool_)
    width = max(ke.shape[0], ki.shape[0])
    buf = np.empty(nt + width, dt)
    acc = np.empty(nt, dt)
    for b in range(B):
        total = _attract(block[b], ke, ki, g, out, s1, s2, f0, f1, f2, f3, buf, acc)
        totals[b] = total
        if total <= 0.0:
            continue
        _normalise_rotate(out, f2, total, rot[b], buf)
        _translate(out, f2, trans[b], cw[b], s1, f1)
        block[b] = out


@_jit
def pose_cell_centres(activity, r, centre):
    """Packet centres ``centre (B, 3)`` of full grids ``activity (B, X, Y, TH)`` (see :func:`_centre`)."""
    for b in range(activity.shape[0]):
        _centre(activity[b], r, centre[b])


# ------------------------------------------------------------------------------------------------------
# experience map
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
