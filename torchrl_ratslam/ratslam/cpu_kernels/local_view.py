"""Local-view kernels: template pre-processing (uint8 block means, patch normalisation), the lower bounds
and the exact errors of matching (:func:`l1_bounds`, :func:`exact_errors`), and the whole match of a frame
in a working set that does not grow with the number of templates (:func:`best_matches`)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from torchrl_ratslam.jit import jit


@jit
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


@jit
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


@jit
def patch_normalise(view, p, min_std, out):
    """OpenRatSLAM's patch normalisation (the semantics and the operations of
    ``local_view._patch_normalise``): per cell ``v`` of ``view (B, ty, tx)`` float64, over the ``(2p+1)^2``
    window whose row and column indices are clamped to the template (edge cells repeat), the deviations
    ``y = cell - v`` give ``m = sum(y) / (2p+1)^2``, ``sigma^2 = sum((y - m)^2) / (2p+1)^2`` and ``out =
    clip((-m / sigma + 3) / 6, 0, 1)``; 0.5 where ``sigma^2 == 0`` (a flat window: exactly then) or
    ``sigma < min_std``. ``out`` has ``view``'s shape and must not alias it."""
    B, ty, tx = view.shape
    n = float((2 * p + 1) * (2 * p + 1))
    for b in range(B):
        for y in range(ty):
            for x in range(tx):
                v = view[b, y, x]
                s = 0.0
                for yy in range(y - p, y + p + 1):
                    row = view[b, min(max(yy, 0), ty - 1)]
                    for xx in range(x - p, x + p + 1):
                        s += row[min(max(xx, 0), tx - 1)] - v
                m = s / n
                ss = 0.0
                for yy in range(y - p, y + p + 1):
                    row = view[b, min(max(yy, 0), ty - 1)]
                    for xx in range(x - p, x + p + 1):
                        d = (row[min(max(xx, 0), tx - 1)] - v) - m
                        ss += d * d
                var = ss / n
                sigma = math.sqrt(var)
                if var == 0.0 or sigma < min_std:
                    out[b, y, x] = 0.5
                else:
                    out[b, y, x] = min(1.0, max(0.0, (-m / sigma + 3.0) / 6.0))


class MatchPairs(NamedTuple):
    """The ``K`` (stream, template, offset) pairs whose exact errors :func:`exact_errors` computes, each
    ``(K,)`` int64: the pair compares ``view[stream]``'s columns from ``cur_start`` on (wrapping round the
    view) with ``templates[stream, template]``'s columns from ``tmpl_start`` on."""

    stream: np.ndarray
    template: np.ndarray
    cur_start: np.ndarray
    tmpl_start: np.ndarray


@jit
def exact_errors(view, templates, pairs, w, bound, out):
    """Mean absolute errors of the local-view match for the ``K`` pairs of ``pairs`` (:class:`MatchPairs`):
    ``out[k] = sum_{y, c < w} |view[b, y, (cur_start[k] + c) mod tx] - templates[b, t, y, tmpl_start[k] +
    c]| / (ty * w)`` with ``b = stream[k]``, ``t = template[k]``, accumulated in float64.

    ``view (B, ty, tx)``, ``templates (B, T, ty, tx)`` (any strides), ``bound (B,)`` float64 and
    ``out (K,)``. Like OpenRatSLAM's fast break, a pair stops after the row where its partial error
    exceeds ``bound[b]``; ``out`` is then that partial error (above the bound, a lower bound of the exact
    one). ``bound = inf`` gives every error in full. ``pairs`` may also be a plain tuple in the field
    order of :class:`MatchPairs` (numba dispatches it faster than the named tuple)."""
    pairs = MatchPairs(*pairs)
    K = out.shape[0]
    ty, tx = view.shape[1], view.shape[2]
    size = float(ty * w)
    for k in range(K):
        b, t = pairs.stream[k], pairs.template[k]
        cs, ts = pairs.cur_start[k], pairs.tmpl_start[k]
        lim = bound[b] * size
        acc = 0.0
        n1 = min(w, tx - cs)  # columns before the current view wraps round
        for y in range(ty):
            cur = view[b, y]
            tm = templates[b, t, y]
            for c in range(n1):
                acc += abs(float(cur[cs + c]) - float(tm[ts + c]))
            for c in range(n1, w):
                acc += abs(float(cur[cs + c - tx]) - float(tm[ts + c]))
            if acc > lim:
                break
        out[k] = acc / size


class MatchGeometry(NamedTuple):
    """What :func:`best_matches` compares at each of the ``n_off`` offsets (the semantics of
    ``LocalViewCells``): ``panoramic`` compares ``view[y, (cur_start[o] + c) mod tx]`` with ``template[y, c]``
    for ``c < width = tx``; otherwise ``view[y, shift + c]`` with ``template[y, o * step + c]`` for ``c <
    width = tx - 2 shift``. ``cur_start`` is ``(n_off,)`` int64; offset number ``o`` is the column offset
    ``o * step``."""

    panoramic: bool
    cur_start: np.ndarray
    shift: int
    step: int
    width: int


class MatchScratch(NamedTuple):
    """Working arrays of :func:`best_matches`, sized by the template geometry only (never by the number
    of templates): ``table (ty, tx, n_off)`` (panoramic: the compared view cells of every offset, offsets
    contiguous; ``(1, 1, 1)`` otherwise), ``profile (w, n_off)`` (the compared columns of the view's
    column means), ``columns (tx,)`` (one template's column means), ``bounds (n_off,)``, all four in the
    templates' dtype, and ``sums (n_off,)`` float64. The cells keep the storage dtype so the differences
    round as :func:`exact_errors`' do."""

    table: np.ndarray
    profile: np.ndarray
    columns: np.ndarray
    bounds: np.ndarray
    sums: np.ndarray


class MatchResult(NamedTuple):
    """Per-stream output of :func:`best_matches`: ``ints (3, B)`` int64 (the matched template, -1 for
    none; its offset number; the number of near-least pairs found), ``reals (2, B)`` in the templates'
    dtype (the match's exact error, else the least column bound, ``inf`` when no template passes the mean
    pre-filter; ``vt_rad``) and ``near (B, M, 2)`` int64: the first ``M`` (template, offset) pairs whose
    column bound is within a relative ``near_rel`` of the least one."""

    ints: np.ndarray
    reals: np.ndarray
    near: np.ndarray


@jit
def _profile_table(cur_prof, geom, qt):
    """``qt[c, o]``: the view's column mean compared with template column ``c`` (panoramic:
    ``cur_prof[(cur_start[o] + c) mod tx]``) or ``o * step + c`` (otherwise: ``cur_prof[shift + c]``) at
    offset ``o``; ``cur_prof (tx,)``."""
    w, n_off = qt.shape
    tx = cur_prof.shape[0]
    for c in range(w):
        for o in range(n_off):
            if geom.panoramic:
                j = geom.cur_start[o] + c  # cur_start in [0, tx]: one wrap at most
                qt[c, o] = cur_prof[j - tx if j >= tx else j]
            else:
                qt[c, o] = cur_prof[geom.shift + c]


@jit
def _view_table(view, geom, table):
    """``table[y, c, o] = view[y, (cur_start[o] + c) mod tx]`` (panoramic; ``view (ty, tx)``)."""
    ty, tx, n_off = table.shape
    for y in range(ty):
        for c in range(tx):
            for o in range(n_off):
                j = geom.cur_start[o] + c  # cur_start in [0, tx]: one wrap at most
                table[y, c, o] = view[y, j - tx if j >= tx else j]


@jit
def _column_bounds(qt, prof_t, geom, inv, cols, cb):
    """Column lower bound of every offset of one template: ``cb[o] = sum_c |qt[c, o] - p_o[c]| * inv``,
    summed in order over ``c`` in the dtype of ``cb`` (so each equals :func:`l1_bounds`), with ``p_o``
    the template's column means (panoramic, ``prof_t (1, w)``) or its compared window at offset ``o``
    (``prof_t (n_off, w)``, windows ``[o * step, o * step + w)`` of the column means, which are first
    put back together in ``cols``); the offsets run side by side (vectorised)."""
    w, n_off = qt.shape
    cb[:] = 0.0
    if geom.panoramic:
        for c in range(w):
            p = prof_t[0, c]
            for o in range(n_off):
                cb[o] += abs(qt[c, o] - p)
    else:
        end = 0
        for o in range(n_off):  # each compared column once, from the first window holding it
            base = o * geom.step
            for j in range(max(base, end), base + w):
                cols[j] = prof_t[o, j - base]
            end = base + w
        step = np.uint64(geom.step)
        for c in range(w):
            q = qt[c, 0]
            uc = np.uint64(c)  # unsigned indices: no negative-index wrap, so the offsets vectorise
            for o in range(n_off):
                cb[o] += abs(q - cols[uc + np.uint64(o) * step])
    for o in range(n_off):
        cb[o] = cb[o] * inv


@jit
def _offset_sums(view, tmpl, scratch, geom, limit):
    """Sums ``scratch.sums (n_off,)`` of absolute differences of one template at every offset, as
    :func:`exact_errors` adds them (float64, row by row, columns in order: bit-equal), the offsets side by
    side. Stops after the first row at which every sum exceeds ``limit`` and returns False; True when
    every sum is complete."""
    ty = tmpl.shape[0]
    sums, table = scratch.sums, scratch.table
    n_off = sums.shape[0]
    w, step = geom.width, np.uint64(geom.step)
    sums[:] = 0.0
    for y in range(ty):
        if geom.panoramic:
            for c in range(w):
                tv = float(tmpl[y, c])
                row = table[y, c]
                for o in range(n_off):
                    sums[o] += abs(float(row[o]) - tv)
        else:
            row = tmpl[y]
            for c in range(w):
                cv = float(view[y, geom.shift + c])
                uc = np.uint64(c)  # unsigned indices: no negative-index wrap, so the offsets vectorise
                for o in range(n_off):
                    sums[o] += abs(cv - float(row[uc + np.uint64(o) * step]))
        least = sums[0]
        for o in range(1, n_off):
            least = min(least, sums[o])
        if least > limit:
            return False
    return True


@jit
def _least_bound_template(prof_b, means_b, n, cm, pre, qt, geom, inv, cols, cb):
    """Pass 1 of :func:`best_matches` for one stream: the least column bound over the ``n`` templates that
    pass the pre-filter and the template holding it (-1: none passes)."""
    n_off = cb.shape[0]
    least = cb.dtype.type(math.inf)
    t1 = -1
    for t in range(n):
        if not abs(means_b[t] - cm) <= pre:
            continue
        _column_bounds(qt, prof_b[t], geom, inv, cols, cb)
        for o in range(n_off):
            if cb[o] < least:
                least = cb[o]
                t1 = t
    return least, t1


@jit
def _upper_bound(view, tmpl, scratch, geom, size):
    """The least exact error of one template over its offsets: an upper bound of the best error."""
    _offset_sums(view, tmpl, scratch, geom, math.inf)
    return scratch.sums.min() / size


@jit
def _list_near(result, b, t, cb, near_max):
    """Append template ``t``'s offsets whose column bound ``cb`` is at most ``near_max`` to stream
    ``b``'s near-least list (the count goes on past the list's length)."""
    for o in range(cb.shape[0]):
        if cb[o] <= near_max:
            k = result.ints[2, b]
            if k < result.near.shape[1]:
                result.near[b, k, 0] = t
                result.near[b, k, 1] = o
            result.ints[2, b] = k + 1


@jit
def best_matches(
    views,
    templates,
    means,
    prof,
    cur_prof,
    cur_mean,
    counts,
    hints,
    geom,
    limits,
    slack,
    near_rel,
    scratch,
    result,
    streams,
):
    """The local-view match of ``B`` streams, exhaustive in effect, in a working set that does not grow
    with the number of templates (:class:`MatchScratch`).

    For stream ``b``, over the templates ``t < counts[b]`` whose mean passes the pre-filter ``|means[b, t]
    - cur_mean[b]| <= limits[b, 0]`` (compared in the templates' dtype): an upper bound ``e1`` of the best
    error comes from the exact errors of template ``hints[b]`` (the last one seen, when it passes the
    pre-filter) or, when that does not match, of the template holding the least column bound (pass 1,
    :func:`_least_bound_template`; that bound is what an unmatched stream reports). Pass 2: a template
    whose least column bound (:func:`_column_bounds`) exceeds ``min(e1, best so far, threshold) + slack``
    can neither win nor tie and is skipped; the others get their exact errors (:func:`_offset_sums`,
    stopped once every offset exceeds that limit). The best error (in the dtype; ties: lowest template,
    then lowest offset) matches when ``<= limits[b, 1]``; its ``vt_rad`` is computed in float64 in
    OpenRatSLAM's order of operations.

    ``limits (B, 2)``: each stream's pre-filter limit and match threshold (``vt_match_threshold +
    0.005`` and ``vt_match_threshold`` of that stream). ``geom`` is a :class:`MatchGeometry`, ``scratch``
    a :class:`MatchScratch`, ``result`` a :class:`MatchResult` (all as plain tuples); ``views (B, ty,
    tx)``, ``templates (B, T, ty, tx)``, ``means (B, T)``, ``prof (B, T, R, w)`` (the lower-bound bank),
    ``cur_prof (B, tx)``, ``cur_mean (B,)`` and ``hints (B,)`` int64 (-1: none); ``slack`` absolute,
    ``near_rel`` relative (float64). Returns the number of unmatched streams with a finite bound (their
    near-least pairs are listed when ``M > 0``).
    Only the streams listed in ``streams`` (int64 indices) are searched; the caller fills the results of
    the others."""
    geom = MatchGeometry(*geom)
    scratch = MatchScratch(*scratch)
    result = MatchResult(*result)
    qt, cb = scratch.profile, scratch.bounds
    n_off = cb.shape[0]
    ty, tx, w = templates.shape[2], templates.shape[3], geom.width
    size = float(ty * w)
    inv = cb.dtype.type(1.0 / w)
    unmatched = 0
    for i in range(streams.shape[0]):
        b = streams[i]
        pre, thr = limits[b, 0], limits[b, 1]
        _profile_table(cur_prof[b], geom, qt)
        if geom.panoramic:
            _view_table(views[b], geom, scratch.table)
        cm, h = cur_mean[b], hints[b]
        result.ints[:, b] = 0
        result.ints[0, b] = -1
        result.reals[1, b] = 0.0
        e1 = math.inf
        if 0 <= h < counts[b] and abs(means[b, h] - cm) <= pre:
            e1 = _upper_bound(views[b], templates[b, h], scratch, geom, size)
        sure = cb.dtype.type(e1) <= thr  # the hint matches, so the stream matches: no bound to report
        least = cb.dtype.type(math.inf)
        if not sure:
            cols = scratch.columns
            least, t1 = _least_bound_template(prof[b], means[b], counts[b], cm, pre, qt, geom, inv, cols, cb)
            result.reals[0, b] = least
            if t1 < 0:
                continue
            e1 = min(e1, _upper_bound(views[b], templates[b, t1], scratch, geom, size))
        limit = min(e1, float(thr)) + slack
        near_max = float(least) * (1.0 + near_rel) if result.near.shape[1] and not sure else -math.inf
        best = cb.dtype.type(math.inf)
        best_t, best_o = -1, 0
        for t in range(counts[b]):
            if not abs(means[b, t] - cm) <= pre:
                continue
            _column_bounds(qt, prof[b, t], geom, inv, scratch.columns, cb)
            lo = cb.min()
            if lo <= near_max:
                _list_near(result, b, t, cb, near_max)
            if lo > limit or not _offset_sums(views[b], templates[b, t], scratch, geom, limit * size):
                continue
            for o in range(n_off):
                e = scratch.sums[o] / size
                ed = cb.dtype.type(e)
                if ed < best:
                    best, best_t, best_o = ed, t, o
                    limit = min(limit, e + slack)
        if best_t >= 0 and best <= thr:
            result.ints[0, b] = best_t
            result.ints[1, b] = best_o
            result.reals[0, b] = best
            if geom.panoramic:
                rad = float(best_o * geom.step) / tx * 2.0 * math.pi
                if rad > math.pi:
                    rad = rad - 2.0 * math.pi
                result.reals[1, b] = rad
        else:
            unmatched += 1
    return unmatched
