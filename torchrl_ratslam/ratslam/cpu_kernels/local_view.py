"""Local-view kernels: template pre-processing (uint8 block means, patch normalisation) and the lower
bounds of matching."""

from __future__ import annotations

import math

import numpy as np

from torchrl_ratslam.ratslam.cpu_kernels._jit import jit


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
    """OpenRatSLAM's patch normalisation (the semantics of ``local_view._patch_normalise``): per cell of
    ``view (B, ty, tx)`` float64, over the ``(2p+1)^2`` window whose row and column indices are clamped to
    the template (edge cells repeat), ``mu = sum / (2p+1)^2``, ``sigma = sqrt(sum (v - mu)^2 / (2p+1)^2)``
    and ``out = clip(((v - mu) / sigma + 3) / 6, 0, 1)``; 0.5 where ``sigma < min_std`` or every cell of
    the window is equal. ``out`` has ``view``'s shape and must not alias it."""
    B, ty, tx = view.shape
    n = float((2 * p + 1) * (2 * p + 1))
    for b in range(B):
        for y in range(ty):
            for x in range(tx):
                s = 0.0
                lo = view[b, y, x]
                hi = lo
                for yy in range(y - p, y + p + 1):
                    cy = min(max(yy, 0), ty - 1)
                    for xx in range(x - p, x + p + 1):
                        v = view[b, cy, min(max(xx, 0), tx - 1)]
                        s += v
                        lo = min(lo, v)
                        hi = max(hi, v)
                if lo == hi:
                    out[b, y, x] = 0.5
                    continue
                mu = s / n
                ss = 0.0
                for yy in range(y - p, y + p + 1):
                    cy = min(max(yy, 0), ty - 1)
                    for xx in range(x - p, x + p + 1):
                        d = view[b, cy, min(max(xx, 0), tx - 1)] - mu
                        ss += d * d
                sigma = math.sqrt(ss / n)
                if sigma < min_std:
                    out[b, y, x] = 0.5
                else:
                    out[b, y, x] = min(1.0, max(0.0, ((view[b, y, x] - mu) / sigma + 3.0) / 6.0))
