"""Numba CPU fast path of one whole Dyna-DSR replay (targets, grouped forward/backward, reward model,
Adam, soft target update) for ``B`` agents in one compiled call per replay.

It computes exactly what the torch path does (:mod:`~torchrl_ratslam.agents.sr_kernels` +
:class:`~torchrl_ratslam.agents.optim.BlockAdam` + the ``lerp`` of the target blocks), which stays the
reference and the path off CPU; a test checks both give the same parameters, moments and losses after
several replays (1e-5 relative in float32, 1e-10 in float64). The work is done agent by agent in the
memory of the torch parameter blocks (``tensor.numpy()`` views, no copies), so the blocks of one agent
stay in the core's cache from the target pass to the soft update and no small-op dispatch is paid.

Differences in *how*, not *what*: every sample still goes through its own action's network, but no
padding rows are computed; the target networks and the reward model run once per *distinct* ``s'`` of an
agent's replay (a row of the torch batch depends only on ``s'``, so the values are the same); float32
``tanh`` is a rational approximation accurate to ~4e-7 relative (torch's is ~1e-7), float64 uses libm.
Loops are sequential (no ``parallel=True``): agent ``b`` depends only on its own blocks, so results are
deterministic and do not depend on how agents are split between threads (:func:`replay_numba` can split
them over threads; each thread runs a disjoint range of agents).

Choice: ``DynaDSR(..., backend="auto" | "numba" | "torch")``, with the meaning every module of the
package gives it (:mod:`torchrl_ratslam.backends`; the environment variable ``TORCHRL_RATSLAM_BACKEND``
is shared with the RatSLAM core).

Example:
    >>> from torchrl_ratslam.agents import DynaDSR
    >>> agent = DynaDSR(6, seed=0, backend="numba")
    >>> agent.learn(torch.tensor([[0, 1]]), torch.tensor([[0, 0]]), torch.tensor([[0.0, 1.0]]),
    ...             torch.tensor([[1, 2]]), torch.tensor([[False, False]]))["loss_sr"].shape
    torch.Size([1])
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

try:  # optional at import time: without numba the torch path is used
    import numba
except ImportError:  # pragma: no cover - numba is a core dependency
    numba = None

def _njit(fn):
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


def _njit_contract(fn):
    """Matrix products: FMA contraction allowed (rounding-level differences, like any BLAS)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})(fn)


if numba is not None:

    @_njit
    def _tanh_rows(x, rows, fast):
        """x[:rows] <- tanh(x[:rows]); ``fast``: float32 rational approximation (vectorises)."""
        width = x.shape[1]
        if fast:
            c = np.float32(7.90531110763549805)
            tiny = np.float32(1.6e-7)
            for i in range(rows):
                xi = x[i]
                for j in range(width):
                    v = xi[j]
                    xc = c if v > c else v
                    xc = -c if xc < -c else xc
                    x2 = xc * xc
                    p = x2 * np.float32(-2.76076847742355e-16) + np.float32(2.00018790482477e-13)
                    p = p * x2 + np.float32(-8.60467152213735e-11)
                    p = p * x2 + np.float32(5.12229709037114e-08)
                    p = p * x2 + np.float32(1.48572235717979e-05)
                    p = p * x2 + np.float32(6.37261928875436e-04)
                    p = p * x2 + np.float32(4.89352455891786e-03)
                    q = x2 * np.float32(1.19825839466702e-06) + np.float32(1.18534705686654e-04)
                    q = q * x2 + np.float32(2.26843463243900e-03)
                    q = q * x2 + np.float32(4.89352518554385e-03)
                    r = p * xc / q
                    xi[j] = v if x2 < tiny else r
        else:
            for i in range(rows):
                xi = x[i]
                for j in range(width):
                    xi[j] = np.tanh(xi[j])

    @_njit_contract
    def _mm_acc(x, w, out, rows):
        """out[:rows] += x[:rows] @ w; x (R, Kd), w (Kd, N), out (R, N); eight ``k`` per pass over a row."""
        kd, nd = w.shape
        k8 = kd - kd % 8
        for i in range(rows):
            o, xi = out[i], x[i]
            for k in range(0, k8, 8):
                a0, a1, a2, a3 = xi[k], xi[k + 1], xi[k + 2], xi[k + 3]
                a4, a5, a6, a7 = xi[k + 4], xi[k + 5], xi[k + 6], xi[k + 7]
                w0, w1, w2, w3 = w[k], w[k + 1], w[k + 2], w[k + 3]
                w4, w5, w6, w7 = w[k + 4], w[k + 5], w[k + 6], w[k + 7]
                for j in range(nd):
                    o[j] += (a0 * w0[j] + a1 * w1[j] + a2 * w2[j] + a3 * w3[j]) + (
                        a4 * w4[j] + a5 * w5[j] + a6 * w6[j] + a7 * w7[j]
                    )
            for k in range(k8, kd):
                a, wk = xi[k], w[k]
                for j in range(nd):
                    o[j] += a * wk[j]

    @_njit
    def _bias_mm(x, w, bias, out, rows):
        """out[:rows] = bias + x[:rows] @ w; x (R, Kd), w (Kd, N), bias (N,), out (R, N)."""
        for i in range(rows):
            out[i] = bias
        _mm_acc(x, w, out, rows)

    @_njit
    def _mm(x, w, out, rows):
        """out[:rows] = x[:rows] @ w."""
        out[:rows] = 0
        _mm_acc(x, w, out, rows)

    @_njit_contract
    def _outer_acc(x, d, out, rows):
        """out = x[:rows].T @ d[:rows]; x (R, Kd), d (R, N), out (Kd, N); four rows per pass over out."""
        kd, nd = out.shape
        out[:] = 0
        r4 = rows - rows % 4
        for i in range(0, r4, 4):
            x0, x1, x2, x3 = x[i], x[i + 1], x[i + 2], x[i + 3]
            d0, d1, d2, d3 = d[i], d[i + 1], d[i + 2], d[i + 3]
            for k in range(kd):
                a0, a1, a2, a3 = x0[k], x1[k], x2[k], x3[k]
                ok = out[k]
                for j in range(nd):
                    ok[j] += (a0 * d0[j] + a1 * d1[j]) + (a2 * d2[j] + a3 * d3[j])
        for i in range(r4, rows):
            xi, di = x[i], d[i]
            for k in range(kd):
                a = xi[k]
                ok = out[k]
                for j in range(nd):
                    ok[j] += a * di[j]

    @_njit
    def _transpose(w, out):
        kd, nd = w.shape
        for k in range(kd):
            for j in range(nd):
                out[j, k] = w[k, j]

    @_njit
    def _dtanh(d, h, rows):
        """d[:rows] <- d * (1 - h * h) (tanh backward from the output h)."""
        one = _cast(1.0, h)
        for i in range(rows):
            di, hi = d[i], h[i]
            for j in range(d.shape[1]):
                di[j] = di[j] * (one - hi[j] * hi[j])

    @_njit
    def _col_sum(d, rows, out):
        for j in range(d.shape[1]):
            out[j] = 0
        for i in range(rows):
            di = d[i]
            for j in range(d.shape[1]):
                out[j] += di[j]

    @_njit
    def _cast(value, like):
        a = np.empty(1, like.dtype)
        a[0] = value
        return a[0]

    @_njit
    def _adam(p, g, m, v, step, lr, beta1, beta2, eps):
        """PyTorch's fused Adam formula on one block (``step`` = the new step count)."""
        bc1 = 1.0 - beta1**step
        bc2_sqrt = np.sqrt(1.0 - beta2**step)
        neg_step = _cast(-(lr / bc1), p)
        c1, b2, c2 = _cast(1.0 - beta1, p), _cast(beta2, p), _cast(1.0 - beta2, p)
        bc2, e = _cast(bc2_sqrt, p), _cast(eps, p)
        for i in range(p.shape[0]):
            gi = g[i]
            mi = m[i] + c1 * (gi - m[i])
            vi = v[i] * b2 + c2 * gi * gi
            m[i] = mi
            v[i] = vi
            p[i] = p[i] + neg_step * mi / (np.sqrt(vi) / bc2 + e)

    @_njit
    def _lerp(t, p, tau):
        """t <- lerp(t, p, tau) with torch's two-sided formula."""
        w = _cast(tau, t)
        if tau < 0.5:
            for i in range(t.shape[0]):
                t[i] = t[i] + w * (p[i] - t[i])
        else:
            w1 = _cast(1.0 - tau, t)
            for i in range(t.shape[0]):
                t[i] = p[i] - (p[i] - t[i]) * w1

    @_njit
    def _reward_values(rw, lay, x, rows, z1, z2, out, linear, fast):
        """Online reward model on feature rows x[:rows] (n wide) -> out[:rows]."""
        n, hd = x.shape[1], z1.shape[1]
        if linear:
            w = rw[lay[12] : lay[12] + n]
            for i in range(rows):
                acc = _cast(0.0, x)
                for j in range(n):
                    acc += x[i, j] * w[j]
                out[i] = acc
            return
        w1 = rw[lay[6] : lay[6] + n * hd].reshape((n, hd))
        w2 = rw[lay[8] : lay[8] + hd * hd].reshape((hd, hd))
        _bias_mm(x, w1, rw[lay[7] : lay[7] + hd], z1, rows)
        _tanh_rows(z1, rows, fast)
        _bias_mm(z1, w2, rw[lay[9] : lay[9] + hd], z2, rows)
        _tanh_rows(z2, rows, fast)
        w3, b3 = rw[lay[10] : lay[10] + hd], rw[lay[11]]
        for i in range(rows):
            acc = b3
            for j in range(hd):
                acc += z2[i, j] * w3[j]
            out[i] = acc

    @_njit
    def _replay_agents(
        node, action, reward, next_node, terminal, active,
        sr, rw, tsr, m_sr, v_sr, m_rw, v_rw, st_sr, st_rw, loss_sr, loss_rw,
        lay, hd, linear, ignore_terminal, cobel_terminal, follow_up, gamma, lr, beta1, beta2, eps, tau, fast,
    ):  # fmt: skip
        b_n, k_n = node.shape
        a_n = sr.shape[1]
        n = lay[13]
        p_sr, p_rw = sr.shape[2], rw.shape[2]
        dt = sr[0, 0, :1]
        zero, one = _cast(0.0, dt), _cast(1.0, dt)
        gam = _cast(gamma, dt)
        two_over_k = _cast(2.0 / k_n, dt)
        # work buffers, reused by every agent
        x1 = np.empty((a_n * k_n, hd), sr.dtype)
        x2 = np.empty((a_n * k_n, hd), sr.dtype)
        psi = np.empty((a_n * k_n, n), sr.dtype)
        z1 = np.empty((a_n * k_n, hd), sr.dtype)
        z2 = np.empty((a_n * k_n, hd), sr.dtype)
        vals = np.empty(a_n * k_n, sr.dtype)
        y = np.empty((k_n, n), sr.dtype)
        h1 = np.empty((k_n, hd), sr.dtype)
        h2 = np.empty((k_n, hd), sr.dtype)
        dout = np.empty((k_n, n), sr.dtype)
        dz = np.empty((k_n, hd), sr.dtype)
        w3t = np.empty((n, hd), sr.dtype)
        w2t = np.empty((hd, hd), sr.dtype)
        g_sr = np.zeros(p_sr, sr.dtype)
        g_rw = np.zeros(p_rw, sr.dtype)
        rdo = np.empty(k_n, sr.dtype)
        uniq = np.empty(k_n, np.int64)
        inv = np.empty(k_n, np.int64)
        stamp = np.full(n, -1, np.int64)
        members = np.empty(k_n, np.int64)
        for b in range(b_n):
            # distinct next states of this replay (first-occurrence order)
            u_n = 0
            for k in range(k_n):
                s = next_node[b, k]
                if stamp[s] < 0:
                    stamp[s] = u_n
                    uniq[u_n] = s
                    u_n += 1
                inv[k] = stamp[s]
            for u in range(u_n):
                stamp[uniq[u]] = -1
            # ---- target pass: every target network on every distinct s'
            for a in range(a_n):
                t = tsr[b, a]
                tw1 = t[: n * hd].reshape((n, hd))
                tb1 = t[lay[1] : lay[1] + hd]
                for u in range(u_n):
                    row, src = x1[a * k_n + u], tw1[uniq[u]]
                    for j in range(hd):
                        row[j] = src[j] + tb1[j]
                xa = x1[a * k_n : a * k_n + u_n]
                _tanh_rows(xa, u_n, fast)
                ha = x2[a * k_n : a * k_n + u_n]
                _bias_mm(xa, t[lay[2] : lay[2] + hd * hd].reshape((hd, hd)), t[lay[3] : lay[3] + hd], ha, u_n)
                _tanh_rows(ha, u_n, fast)
                pa = psi[a * k_n : a * k_n + u_n]
                _bias_mm(ha, t[lay[4] : lay[4] + hd * n].reshape((hd, n)), t[lay[5] : lay[5] + n], pa, u_n)
                if a > 0:  # pack the psi rows of all actions densely for the reward model
                    for u in range(u_n):
                        psi[a * u_n + u] = psi[a * k_n + u]
            _reward_values(rw[b, 0], lay, psi, a_n * u_n, z1, z2, vals, linear, fast)
            for k in range(k_n):
                u = inv[k]
                best = 0
                for a in range(1, a_n):
                    if vals[a * u_n + u] > vals[best * u_n + u]:
                        best = a
                src, yk = psi[best * u_n + u], y[k]
                for j in range(n):
                    yk[j] = src[j] * gam
                if not ignore_terminal and terminal[b, k]:  # torch: y * (~terminal)
                    for j in range(n):
                        yk[j] = yk[j] * zero
                    if cobel_terminal and not follow_up:  # CoBeL-RL: phi(s) + gamma phi(s')
                        yk[next_node[b, k]] += gam
                f = next_node[b, k] if follow_up else node[b, k]
                yk[f] += one
            # ---- online SR networks: each sample through its own action's network
            total = zero
            for a in range(a_n):
                c = 0
                for k in range(k_n):
                    if action[b, k] == a:
                        members[c] = k
                        c += 1
                if c == 0:
                    continue
                p = sr[b, a]
                w1 = p[: n * hd].reshape((n, hd))
                b1 = p[lay[1] : lay[1] + hd]
                w2 = p[lay[2] : lay[2] + hd * hd].reshape((hd, hd))
                w3 = p[lay[4] : lay[4] + hd * n].reshape((hd, n))
                scale = (one / _cast(c, dt)) * _cast(2.0 / n, dt)
                for i in range(c):
                    src = w1[node[b, members[i]]]
                    for j in range(hd):
                        h1[i, j] = src[j] + b1[j]
                _tanh_rows(h1, c, fast)
                _bias_mm(h1, w2, p[lay[3] : lay[3] + hd], h2, c)
                _tanh_rows(h2, c, fast)
                _bias_mm(h2, w3, p[lay[5] : lay[5] + n], dout, c)
                sq = zero
                for i in range(c):
                    yk, di = y[members[i]], dout[i]
                    for j in range(n):
                        d = di[j] - yk[j]
                        sq += scale * d * d
                        di[j] = d * scale
                total += sq * _cast(0.5, dt)
                # backward into g_sr (w1 rows: only the sampled ones are non-zero)
                g_sr[:] = 0
                _outer_acc(h2, dout, g_sr[lay[4] : lay[4] + hd * n].reshape((hd, n)), c)
                _col_sum(dout, c, g_sr[lay[5] : lay[5] + n])
                _transpose(w3, w3t)
                _mm(dout, w3t, dz, c)
                _dtanh(dz, h2, c)
                _outer_acc(h1, dz, g_sr[lay[2] : lay[2] + hd * hd].reshape((hd, hd)), c)
                _col_sum(dz, c, g_sr[lay[3] : lay[3] + hd])
                _transpose(w2, w2t)
                _mm(dz, w2t, h2, c)  # h2 is free now: it holds d z1
                _dtanh(h2, h1, c)
                _col_sum(h2, c, g_sr[lay[1] : lay[1] + hd])
                gw1 = g_sr[: n * hd].reshape((n, hd))
                for i in range(c):
                    row, src = gw1[node[b, members[i]]], h2[i]
                    for j in range(hd):
                        row[j] += src[j]
                if active[b]:
                    st_sr[b, a] += 1
                    _adam(p, g_sr, m_sr[b, a], v_sr[b, a], float(st_sr[b, a]), lr, beta1, beta2, eps)
            loss_sr[b] = total
            # ---- reward model on phi(s') against r (once per distinct s')
            r_blk = rw[b, 0]
            g_rw[:] = 0
            rsum = zero
            if linear:
                w = r_blk[lay[12] : lay[12] + n]
                gw = g_rw[lay[12] : lay[12] + n]
                for k in range(k_n):
                    d = w[next_node[b, k]] - reward[b, k]
                    rsum += d * d
                    gw[next_node[b, k]] += d * two_over_k
            else:
                rw1 = r_blk[lay[6] : lay[6] + n * hd].reshape((n, hd))
                rb1 = r_blk[lay[7] : lay[7] + hd]
                rw2 = r_blk[lay[8] : lay[8] + hd * hd].reshape((hd, hd))
                rw3, rb3 = r_blk[lay[10] : lay[10] + hd], r_blk[lay[11]]
                for u in range(u_n):
                    src = rw1[uniq[u]]
                    for j in range(hd):
                        h1[u, j] = src[j] + rb1[j]
                _tanh_rows(h1, u_n, fast)
                _bias_mm(h1, rw2, r_blk[lay[9] : lay[9] + hd], h2, u_n)
                _tanh_rows(h2, u_n, fast)
                for u in range(u_n):
                    acc = rb3
                    for j in range(hd):
                        acc += h2[u, j] * rw3[j]
                    vals[u] = acc
                    rdo[u] = zero
                for k in range(k_n):
                    d = vals[inv[k]] - reward[b, k]
                    rsum += d * d
                    rdo[inv[k]] += d * two_over_k
                gw3 = g_rw[lay[10] : lay[10] + hd]
                gb3 = zero
                for u in range(u_n):
                    gb3 += rdo[u]
                    for j in range(hd):
                        gw3[j] += h2[u, j] * rdo[u]
                        dz[u, j] = rdo[u] * rw3[j] * (one - h2[u, j] * h2[u, j])
                g_rw[lay[11]] = gb3
                _outer_acc(h1, dz, g_rw[lay[8] : lay[8] + hd * hd].reshape((hd, hd)), u_n)
                _col_sum(dz, u_n, g_rw[lay[9] : lay[9] + hd])
                _transpose(rw2, w2t)
                _mm(dz, w2t, h2, u_n)
                _dtanh(h2, h1, u_n)
                _col_sum(h2, u_n, g_rw[lay[7] : lay[7] + hd])
                gw1 = g_rw[lay[6] : lay[6] + n * hd].reshape((n, hd))
                for u in range(u_n):
                    row, src = gw1[uniq[u]], h2[u]
                    for j in range(hd):
                        row[j] += src[j]
            loss_rw[b] = rsum / _cast(k_n, dt)
            if active[b]:
                st_rw[b, 0] += 1
                _adam(r_blk, g_rw, m_rw[b, 0], v_rw[b, 0], float(st_rw[b, 0]), lr, beta1, beta2, eps)
                for a in range(a_n):
                    _lerp(tsr[b, a], sr[b, a], tau)


if numba is not None:

    @_njit
    def _q_agents(node, sr, rw, lay, hd, linear, fast, out):
        """Q(s, a) = R(psi_a(s)) of the online networks: node (B, K) -> out (B, K, A)."""
        b_n, k_n = node.shape
        a_n, n = sr.shape[1], lay[13]
        x1 = np.empty((a_n * k_n, hd), sr.dtype)
        x2 = np.empty((a_n * k_n, hd), sr.dtype)
        psi = np.empty((a_n * k_n, n), sr.dtype)
        z1 = np.empty((a_n * k_n, hd), sr.dtype)
        z2 = np.empty((a_n * k_n, hd), sr.dtype)
        vals = np.empty(a_n * k_n, sr.dtype)
        for b in range(b_n):
            for a in range(a_n):
                p = sr[b, a]
                w1, b1 = p[: n * hd].reshape((n, hd)), p[lay[1] : lay[1] + hd]
                xa = x1[a * k_n : (a + 1) * k_n]
                for k in range(k_n):
                    src = w1[node[b, k]]
                    for j in range(hd):
                        xa[k, j] = src[j] + b1[j]
                _tanh_rows(xa, k_n, fast)
                ha = x2[a * k_n : (a + 1) * k_n]
                _bias_mm(xa, p[lay[2] : lay[2] + hd * hd].reshape((hd, hd)), p[lay[3] : lay[3] + hd], ha, k_n)
                _tanh_rows(ha, k_n, fast)
                pa = psi[a * k_n : (a + 1) * k_n]
                _bias_mm(ha, p[lay[4] : lay[4] + hd * n].reshape((hd, n)), p[lay[5] : lay[5] + n], pa, k_n)
            _reward_values(rw[b, 0], lay, psi, a_n * k_n, z1, z2, vals, linear, fast)
            for a in range(a_n):
                for k in range(k_n):
                    out[b, k, a] = vals[a * k_n + k]


def layout_array(layout) -> np.ndarray:
    """Offsets of an :class:`~torchrl_ratslam.agents.networks.SRNetworkLayout` as the kernel's int64 array:
    ``[sr w1, b1, w2, b2, w3, b3, rw w1, b1, w2, b2, w3, b3, rw w (linear), n]`` (-1 where absent)."""
    out = np.full(14, -1, dtype=np.int64)
    for i, name in enumerate(("w1", "b1", "w2", "b2", "w3", "b3")):
        out[i] = layout.sr[name][0]
        if name in layout.rw:
            out[6 + i] = layout.rw[name][0]
    if "w" in layout.rw:
        out[12] = layout.rw["w"][0]
    out[13] = layout.n
    return out


_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1))
    return _POOL


class KernelViews:
    """The numpy views (no copies) of a :class:`~torchrl_ratslam.agents.DynaDSR`'s parameter, moment and
    step-count blocks that the kernels work on, rebuilt only when a block is replaced (growth, loading).
    The agent owns one (``agent.kernel_views``); the kernels only read through it.

    Example:
        >>> from torchrl_ratslam.agents import DynaDSR
        >>> agent = DynaDSR(4, seed=0)
        >>> blocks, layout = agent.kernel_views.get(agent)
        >>> len(blocks), blocks[0].shape == tuple(agent.networks.sr_flat.shape)
        (9, True)
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._blocks: list[np.ndarray] = []
        self._layout: np.ndarray | None = None

    def get(self, agent) -> tuple[list[np.ndarray], np.ndarray]:
        """``(blocks, layout_array)`` of ``agent``, refreshed if any block changed."""
        nets, tgt = agent.networks, agent.target_networks
        opt_sr, opt_rw = agent.optimizer_sr, agent.optimizer_reward
        tensors = (
            nets.sr_flat, nets.rw_flat, tgt.sr_flat, opt_sr.exp_avg, opt_sr.exp_avg_sq,
            opt_rw.exp_avg, opt_rw.exp_avg_sq, opt_sr.steps, opt_rw.steps,
        )  # fmt: skip
        lay = nets.layout
        key = tuple((t.data_ptr(), tuple(t.shape), t.dtype) for t in tensors) + (lay.n, lay.reward_model)
        if self._key != key:
            for t in tensors:
                if not t.is_contiguous():
                    raise ValueError("numba path: expected contiguous parameter and moment blocks")
            self._blocks = [t.detach().numpy() for t in tensors]
            self._layout = layout_array(lay)
            self._key = key
        return self._blocks, self._layout


def q_numba(agent, node: torch.Tensor) -> torch.Tensor:
    """Q-values of the online networks through the numba kernel: node (B, K) int64 -> (B, K, A)."""
    nets = agent.networks
    blocks, lay_arr = agent.kernel_views.get(agent)
    b, k = node.shape
    out = torch.empty(b, k, nets.num_actions, dtype=nets.sr_flat.dtype)
    _q_agents(
        node.contiguous().numpy(), blocks[0], blocks[1], lay_arr, nets.layout.hidden,
        nets.layout.reward_model == "linear", nets.sr_flat.dtype == torch.float32, out.numpy(),
    )  # fmt: skip
    return out


def replay_numba(agent, node, action, reward, next_node, terminal, active, threads: int = 1):
    """One replay of a :class:`~torchrl_ratslam.agents.DynaDSR` on CPU through the numba kernel.

    node, action, next_node: (B, K) int64; reward: (B, K); terminal: (B, K) bool; active: (B,) bool or
    None. Updates the online blocks, the Adam moments and step counts, and the target blocks in place.
    ``threads > 1`` splits the agents into that many contiguous ranges run concurrently (same numbers).
    Returns ``(loss_sr (B,), loss_rw (B,))``.
    """
    nets, loss = agent.networks, agent.loss_module
    opt_sr, opt_rw = agent.optimizer_sr, agent.optimizer_reward
    if opt_sr.hyper_parameters() != opt_rw.hyper_parameters():
        raise ValueError("numba path: the two optimizers need equal hyper-parameters")
    dtype = nets.sr_flat.dtype
    b = nets.n_agents
    lay = nets.layout
    blocks, lay_arr = agent.kernel_views.get(agent)
    act = np.ones(b, dtype=np.bool_) if active is None else active.reshape(b).numpy()
    ints = [x.contiguous().numpy() for x in (node, action, next_node)]
    r = reward.to(dtype).contiguous().numpy()
    term = terminal.to(torch.bool).contiguous().numpy()
    loss_sr = torch.empty(b, dtype=dtype)
    loss_rw = torch.empty(b, dtype=dtype)
    outs = (loss_sr.numpy(), loss_rw.numpy())
    lr, beta1, beta2, eps = opt_sr.hyper_parameters()
    scalars = (
        lay_arr, lay.hidden, lay.reward_model == "linear", loss.ignore_terminal,
        loss.terminal_target == "cobel", loss.follow_up_state,
        loss.gamma, lr, beta1, beta2, eps, agent.tau, dtype == torch.float32,
    )  # fmt: skip

    def run(lo: int, hi: int) -> None:
        _replay_agents(
            ints[0][lo:hi], ints[1][lo:hi], r[lo:hi], ints[2][lo:hi], term[lo:hi], act[lo:hi],
            *(x[lo:hi] for x in blocks), *(o[lo:hi] for o in outs), *scalars,
        )  # fmt: skip

    threads = max(1, min(int(threads), b))
    if threads == 1:
        _replay_agents(ints[0], ints[1], r, ints[2], term, act, *blocks, *outs, *scalars)
    else:
        cuts = [b * i // threads for i in range(threads + 1)]
        futures = [_pool().submit(run, cuts[i], cuts[i + 1]) for i in range(threads)]
        for f in futures:
            f.result()
    return loss_sr, loss_rw
