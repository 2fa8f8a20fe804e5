"""Pose-cell kernels: the semantics of :class:`~torchrl_ratslam.ratslam.PoseCellNetwork` as compiled loops.

A block (nx, ny, nt) is processed as nx * ny theta rows with a row flag each: a row whose
flag is False is zero, whatever its memory holds, and is never read; only the final write-back
materialises the zeros. Work is therefore proportional to the rows the packet occupies.

The entry points take their state and constants as tuples of arrays and numbers in the field order of
the named tuples :class:`AttractorParams`, :class:`ViewCells` and :class:`InjectionParams`, and name them
on entry: callers may pass the named tuples or, a microsecond faster per call (numba dispatches a plain
tuple as fast as separate arguments, a named one through a slower path), plain ``tuple(...)`` copies.
The internal steps share their work arrays as one :class:`Scratch`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from torchrl_ratslam.jit import jit, jit_inline, jit_parallel, prange, wrap_index


class AttractorParams(NamedTuple):
    """The constants of the attractor and path-integration step (``PoseCellNetwork``'s config)."""

    ke: np.ndarray  # excitation 1-D kernel (activity dtype)
    ki: np.ndarray  # inhibition 1-D kernel (activity dtype)
    g: float  # global inhibition
    heading_w: np.ndarray  # float64 heading weights (2, 3, 2, TH), or (B, 2, 3, 2, st) per block slot
    r: int  # packet read-out radius (pc_cells_to_avg)
    translate_first: bool  # OpenRatSLAM's path-integration order (translate, then rotate)


class Scratch(NamedTuple):
    """Work arrays for blocks shaped ``(nx, ny, nt)`` (built by :func:`_scratch`)."""

    out: np.ndarray  # (nx, ny, nt) block
    s1: np.ndarray  # (nx, ny, nt) block
    s2: np.ndarray  # (nx, ny, nt) block
    f_in: np.ndarray  # (nx, ny) row flags
    f_out: np.ndarray  # (nx, ny) row flags
    f1: np.ndarray  # (nx, ny) row flags
    f3: np.ndarray  # (nx, ny) row flags
    buf: np.ndarray  # (2 nt + width,) row buffer
    pad: np.ndarray  # (ny + width - 1, nt) plane pad
    plane: np.ndarray  # (nx,) plane flags
    w3: np.ndarray  # (3, nt) shift weights


class ViewCells(NamedTuple):
    """The per-stream state :func:`view_template_injection` reads and updates in place (the fields of
    ``PoseCellNetwork.state`` of the same names)."""

    activity: np.ndarray  # (B, X, Y, TH)
    centre: np.ndarray  # (B, 3)
    vt_cell: np.ndarray  # (B, T, 3)
    vt_decay: np.ndarray  # (B, T)
    num_vt: np.ndarray  # (B,) int64
    current_vt: np.ndarray  # (B,) int64
    vt_delta_rad: np.ndarray  # (B,) float64
    injected: np.ndarray  # (B,)


class InjectionParams(NamedTuple):
    """The view-cell constants of :func:`view_template_injection`."""

    decay0: float  # vt_active_decay
    restore: float  # pc_vt_restore
    energy0: np.ndarray  # (B,) float64: pc_vt_inject_energy of each stream
    excl: int  # pc_vt_recent_exclusion


@jit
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
                    buf[j] = s[wrap_index(j - h, nt)]
            row = dst[x, y]
            w0 = w[0]
            for t in range(nt):
                row[t] = w0 * buf[t]
            for k in range(1, width):
                wk = w[k]
                for t in range(nt):
                    row[t] += wk * buf[t + k]


@jit_inline
def _plane_hit(flag, x):
    """Some row of x-plane ``x`` is flagged in ``flag (nx, ny)``."""
    for y in range(flag.shape[1]):
        if flag[x, y]:
            return True
    return False


@jit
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
        if not _plane_hit(flag_in, x):
            for y in range(ny):
                flag_out[x, y] = False
            continue
        for j in range(ny + width - 1):
            yy = wrap_index(j - h, ny)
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
                if flag_in[x, wrap_index(y + k - h, ny)]:
                    any_tap = True
                    break
            flag_out[x, y] = any_tap


@jit
def _plane_flags(flag, plane):
    """``plane[x]``: some row of x-plane ``x`` is flagged in ``flag (nx, ny)``."""
    for x in range(flag.shape[0]):
        plane[x] = _plane_hit(flag, x)


@jit
def _conv_x(src, flag_in, w, dst, flag_out, plane):
    """Circular correlation along x, one whole (ny, nt) plane per tap. ``src`` must hold valid (dense)
    planes wherever a row of the plane is flagged (the output of :func:`_conv_y`). Output planes with at
    least one flagged input plane are dense; ``flag_out`` marks rows with a flagged tap. ``plane``:
    (nx,) bool scratch."""
    nx, ny, nt = src.shape
    width = w.shape[0]
    h = width // 2
    n = ny * nt
    _plane_flags(flag_in, plane)
    for x in range(nx):
        o = dst[x].reshape(n)
        first = True
        for k in range(width):
            xx = wrap_index(x + k - h, nx)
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
                    if flag_in[wrap_index(x + k - h, nx), y]:
                        any_tap = True
                        break
            flag_out[x, y] = any_tap


@jit
def _attract(P, f_in, out, f_out, net, sc):
    """``out = max(E - K_i * E - g, 0)`` with ``E = K_e * P`` (rows of ``P`` flagged in ``f_in``; ``net``:
    :class:`AttractorParams`); returns the total (float64) and the rows of ``out`` in ``f_out``. ``P`` may
    be ``out`` itself (it is read before ``out`` is written). Uses ``sc.s1``, ``s2``, ``f1``, ``f3``,
    ``buf``, ``pad`` and ``plane`` of :class:`Scratch` ``sc``."""
    ke, ki, g = net.ke, net.ki, net.g
    s1, s2, f1, f3, buf, pad, plane = sc.s1, sc.s2, sc.f1, sc.f3, sc.buf, sc.pad, sc.plane
    nx, ny, nt = P.shape
    _conv_t(P, f_in, ke, s1, buf)
    _conv_y(s1, f_in, ke, s2, f1, pad)
    _conv_x(s2, f1, ke, out, f_out, plane)  # out = E, rows flagged in f_out
    _conv_t(out, f_out, ki, s1, buf)
    _conv_y(s1, f_out, ki, s2, f3, pad)  # s2 = K_i along (th, y) of E, dense planes
    _plane_flags(f3, plane)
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
            xx = wrap_index(x + k - h, nx)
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


@jit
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


@jit
def _shift(P, flag, keep, pos, neg, axis, dst, flag_out):
    """Linear-interpolation circular shift by at most one cell along ``axis`` (0: x, 1: y) with per-theta
    weights: ``dst = keep * P + pos * P[.. - 1] + neg * P[.. + 1]`` (row flags propagate)."""
    nx, ny, nt = P.shape
    for x in range(nx):
        for y in range(ny):
            if axis == 0:
                xm, ym, xp, yp = wrap_index(x - 1, nx), y, wrap_index(x + 1, nx), y
            else:
                xm, ym, xp, yp = x, wrap_index(y - 1, ny), x, wrap_index(y + 1, ny)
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


@jit
def _translate(P, flag, trans, heading_w, tmp, f_tmp, w3):
    """Move each theta slot by ``trans`` cells along its heading in ``ceil(|trans|)`` sub-steps of at most
    one cell; ``heading_w (2, 3, 2, nt)`` float64: per direction (forward, backwards) ``max(c, 0)``,
    ``max(-c, 0)``, ``|c|`` of ``c = (cos, sin)(heading)``. Each sub-step shifts along x into ``tmp``
    and along y back into ``P``; flags in ``flag``. ``w3 (3, nt)``: weight scratch.

    The cost is linear in ``|trans|``: callers bound it. ``PoseCellNetwork._cells`` clips the translation
    to ``pc_max_cells_per_frame`` cells (and reduces the rotation modulo the theta size) before the
    frames reach this module, for the tensor path and these kernels alike."""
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
                pos[t] = P.dtype.type(v * heading_w[back, 0, axis, t])
                neg[t] = P.dtype.type(v * heading_w[back, 1, axis, t])
                keep[t] = one - P.dtype.type(v * heading_w[back, 2, axis, t])
            if axis == 0:
                _shift(P, flag, keep, pos, neg, 0, tmp, f_tmp)
            else:
                _shift(tmp, f_tmp, keep, pos, neg, 1, P, flag)


@jit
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
            ang = (((c + i - r) % n) + 1) * 2.0 * math.pi / n  # cell k at angle (k + 1) 2 pi / n
            s_sum += m[i] * math.sin(ang)
            c_sum += m[i] * math.cos(ang)
        val = math.atan2(s_sum, c_sum) * n / (2.0 * math.pi) - 1.0
        if val < 0.0:
            val += n
        if val >= n:
            val -= n
        out[a] = val


@jit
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


@jit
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


@jit
def _scratch(P, width):
    """:class:`Scratch` for blocks shaped like ``P (nx, ny, nt)`` and kernels up to ``width`` taps: three
    blocks, four row-flag arrays, a row buffer, a plane pad, a plane-flag array and weight rows."""
    nx, ny, nt = P.shape
    dt = P.dtype
    return Scratch(
        np.empty((nx, ny, nt), dt),
        np.empty((nx, ny, nt), dt),
        np.empty((nx, ny, nt), dt),
        np.empty((nx, ny), np.bool_),
        np.empty((nx, ny), np.bool_),
        np.empty((nx, ny), np.bool_),
        np.empty((nx, ny), np.bool_),
        np.empty(2 * nt + width, dt),
        np.empty((max(ny + width - 1, 1), nt), dt),
        np.empty(nx, np.bool_),
        np.empty((3, nt), dt),
    )


@jit
def _path_integrate(P, flag, total, trans, rot, heading_w, translate_first, sc):
    """Normalise by ``total`` and path-integrate one frame: rotation then translation (the normalisation
    folded into the rotation weights), or with ``translate_first`` OpenRatSLAM's order (normalise,
    translate, rotate). Uses ``sc.s1``, ``f1``, ``w3`` and ``buf`` of :class:`Scratch` ``sc``."""
    if translate_first:
        _normalise_rotate(P, flag, total, 0.0, sc.buf)
        _translate(P, flag, trans, heading_w, sc.s1, sc.f1, sc.w3)
        if rot != 0.0:
            _normalise_rotate(P, flag, 1.0, rot, sc.buf)
    else:
        _normalise_rotate(P, flag, total, rot, sc.buf)
        _translate(P, flag, trans, heading_w, sc.s1, sc.f1, sc.w3)


@jit
def _reseed(out, f_out, centre):
    """``out`` (rows in ``f_out``) becomes one unit at the rounded ``centre (3,)``."""
    nx, ny, nt = out.shape
    f_out[:, :] = False
    ix = int(np.rint(centre[0])) % nx
    iy = int(np.rint(centre[1])) % ny
    it = int(np.rint(centre[2])) % nt
    out[ix, iy, :] = 0.0
    out[ix, iy, it] = 1.0
    f_out[ix, iy] = True


@jit
def _stream_frames(P, centre, trans, rot, net, stale):
    """``F`` frames of one stream, in place on ``P (X, Y, TH)`` and ``centre (3,)``; ``trans``,
    ``rot (F,)`` (see :func:`pose_cell_frames`)."""
    F = trans.shape[0]
    if F == 0:
        return
    sc = _scratch(P, max(net.ke.shape[0], net.ki.shape[0]))
    out, f_in, f_out = sc.out, sc.f_in, sc.f_out
    prev = np.empty_like(out)
    _row_flags(P, f_in)
    src = P  # the activity before this frame (with rows f_in); frames alternate between out and prev
    for f in range(F):
        if f > 0:
            src, out = out, prev if f == 1 else src
            f_in[:, :] = f_out
        total = _attract(src, f_in, out, f_out, net, sc)
        if total <= 0.0:
            if f > 0 or stale:  # re-seed at the centre of the activity before this frame
                _centre(src, f_in, net.r, centre)
            _reseed(out, f_out, centre)
            total = 1.0
        _path_integrate(out, f_out, total, trans[f], rot[f], net.heading_w, net.translate_first, sc)
    _write_back(out, f_out, P)
    _centre(P, f_out, net.r, centre)


@jit
def pose_cell_frames(activity, centre, trans, rot, net, stale, streams):
    """``F`` full-grid pose-cell frames for ``B`` streams, in place.

    Args:
        activity: ``(B, X, Y, TH)`` float32/float64 C-contiguous; replaced by the new activity.
        centre: ``(B, 3)`` packet centres (cells); replaced by the centre after the last frame.
        trans, rot: ``(B, F)`` float64 translation / rotation in cells per frame (bounded by the caller,
            see :func:`_translate`: a frame costs ``ceil(|trans|)`` sub-steps).
        net: :class:`AttractorParams` with ``heading_w (2, 3, 2, TH)`` (see :func:`_translate`).
        stale: the stored centre is out of date (recompute it before it is needed for a re-seed).

        streams: ``(S,)`` int64, the streams to step (in any order, each once); the others are left
            exactly as they are (their ``trans`` / ``rot`` rows are not read). A batch whose finished
            streams are paused costs only its running ones.

    A stream whose activity dies (total <= 0 after global inhibition) restarts with one unit at the
    rounded centre of its activity before that frame, as the torch path does."""
    net = AttractorParams(*net)
    for i in range(streams.shape[0]):
        b = streams[i]
        _stream_frames(activity[b], centre[b], trans[b], rot[b], net, stale)


@jit_parallel
def pose_cell_frames_parallel(activity, centre, trans, rot, net, stale, streams):
    """:func:`pose_cell_frames` with the streams spread over numba's threads. Each stream is computed
    whole by one thread, so the result does not depend on the thread count or scheduling."""
    net = AttractorParams(*net)
    for i in prange(streams.shape[0]):
        b = streams[i]
        _stream_frames(activity[b], centre[b], trans[b], rot[b], net, stale)


@jit
def pose_cell_block(block, trans, rot, net, totals):
    """One attractor + path-integration step on a sub-torus block per stream, in place.

    ``block (B, sx, sy, st)`` (C-contiguous), ``trans``/``rot (B,)`` float64 cells, ``net``:
    :class:`AttractorParams` with ``heading_w (B, 2, 3, 2, st)``, the float64 heading weights of each
    theta slot. ``totals (B,)`` receives the activity total after global inhibition; a stream with
    total <= 0 is left unchanged (the caller falls back to the full grid)."""
    net = AttractorParams(*net)
    sc = _scratch(block[0], max(net.ke.shape[0], net.ki.shape[0]))
    for b in range(block.shape[0]):
        _row_flags(block[b], sc.f_in)
        total = _attract(block[b], sc.f_in, sc.out, sc.f_out, net, sc)
        totals[b] = total
        if total <= 0.0:
            continue
        _path_integrate(sc.out, sc.f_out, total, trans[b], rot[b], net.heading_w[b], net.translate_first, sc)
        _write_back(sc.out, sc.f_out, block[b])


@jit
def pose_cell_centres(activity, r, centre):
    """Packet centres ``centre (B, 3)`` of full grids ``activity (B, X, Y, TH)`` (see :func:`_centre`)."""
    nx, ny = activity.shape[1], activity.shape[2]
    flag = np.empty((nx, ny), np.bool_)
    for b in range(activity.shape[0]):
        _row_flags(activity[b], flag)
        _centre(activity[b], flag, r, centre[b])


@jit
def view_template_injection(cells, vt_id, vt_rad, active, params):
    """:meth:`PoseCellNetwork.on_view_template` for every active stream, in place on the arrays of
    :class:`ViewCells` ``cells`` (the tables must already hold a slot for each new template). ``vt_id
    (B,)`` int64, ``vt_rad (B,)`` float64 rad, ``active (B,)`` bool; ``params``: :class:`InjectionParams`.
    ``cells.vt_delta_rad`` receives the relative angle of an injection, ``cells.injected`` the energy
    injected (0 when none)."""
    cells, params = ViewCells(*cells), InjectionParams(*params)
    dt = cells.activity.dtype
    decay0, restore = dt.type(params.decay0), dt.type(params.restore)
    for b in range(cells.activity.shape[0]):
        if not active[b]:
            continue
        cells.injected[b] = 0.0
        vt = vt_id[b]
        slot = min(max(vt, 0), cells.vt_decay.shape[1] - 1)
        if vt >= cells.num_vt[b]:  # new template: remember where the packet is
            for a in range(3):
                cells.vt_cell[b, slot, a] = cells.centre[b, a]
            cells.vt_decay[b, slot] = params.decay0
            cells.num_vt[b] += 1
        else:
            _inject_known(cells, b, vt, slot, vt_rad[b], params)
        for i in range(cells.num_vt[b]):
            cells.vt_decay[b, i] = max(cells.vt_decay[b, i] - restore, decay0)
        cells.current_vt[b] = vt


@jit
def _inject_known(cells, b, vt, slot, rad, params):
    """A known template ``vt`` (table row ``slot``) of stream ``b`` seen at ``rad``: outside the recent
    window, decay bookkeeping, then energy at its stored cell, theta shifted by ``rad``."""
    nx, ny, nt = cells.activity.shape[1], cells.activity.shape[2], cells.activity.shape[3]
    dt = cells.activity.dtype
    n = cells.num_vt[b]
    if not (n < params.excl or vt < n - params.excl):  # OpenRatSLAM's unsigned ``vt < size - 10``
        return
    dec = cells.vt_decay[b, slot]
    if vt == cells.current_vt[b]:
        dec = dt.type(dec + dt.type(params.decay0))
    cells.vt_decay[b, slot] = dec
    energy = dt.type(params.energy0[b] * (30.0 - math.exp(1.2 * dec)) / 30.0)
    if energy > 0:
        th = cells.vt_cell[b, slot, 2] + dt.type(rad) / dt.type(2 * math.pi) * dt.type(nt)
        th = th % nt
        ix = int(cells.vt_cell[b, slot, 0]) % nx
        iy = int(cells.vt_cell[b, slot, 1]) % ny
        ith = int(th) % nt
        cells.activity[b, ix, iy, ith] += energy
        cells.vt_delta_rad[b] = rad
        cells.injected[b] = energy
