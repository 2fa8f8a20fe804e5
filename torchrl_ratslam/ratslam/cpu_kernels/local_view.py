"""Local-view kernels: template pre-processing (uint8 block means, patch normalisation), the lower bounds
and the exact errors of matching."""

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
