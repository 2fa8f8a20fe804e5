"""Local-view kernels: template pre-processing of uint8 images and the lower bounds of matching."""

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
