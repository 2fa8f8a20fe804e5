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

The kernels take named tuples (numba compiles them as structs, attribute access costs nothing):
:data:`Transitions` (the replay batch), :data:`AgentBlocks` (parameters, targets and the two
:data:`AdamState`), :data:`Losses` (outputs), :data:`KernelLayout` (named offsets of the layers in a
block) and :data:`ReplaySettings` (scalars). One replay of one agent is the sequence of steps in
:func:`_replay_agents`: distinct ``s'`` -> target pass -> TD targets -> per action network: forward, loss,
backward, Adam -> reward model: forward, loss, backward, Adam -> soft target update. Compiled with the
package's one set of options (:mod:`torchrl_ratslam.jit`; the matrix-product loops allow FMA contraction).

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
from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from ..jit import jit, jit_contract, jit_inline

# ================================================================================= named kernel state

#: One replay batch, numpy views: ``node``, ``action``, ``next_node`` (B, K) int64; ``reward`` (B, K)
#: float; ``terminal`` (B, K) bool; ``active`` (B,) bool (inactive agents compute losses, update nothing).
Transitions = namedtuple("Transitions", "node action reward next_node terminal active")

#: Adam state of one ``(B, G, P)`` block: first / second moments ``(B, G, P)``, step counts ``(B, G)``.
AdamState = namedtuple("AdamState", "exp_avg exp_avg_sq steps")

#: The blocks a replay reads and updates in place: online SR networks ``sr (B, A, P_sr)``, reward models
#: ``reward (B, 1, P_rw)``, target SR networks ``target_sr (B, A, P_sr)`` and their :data:`AdamState`.
AgentBlocks = namedtuple("AgentBlocks", "sr reward target_sr sr_adam reward_adam")

#: Outputs of a replay: per-agent SR loss ``sr (B,)`` and reward-model loss ``reward (B,)``.
Losses = namedtuple("Losses", "sr reward")

#: Offsets of the layers in one SR block (``sr_*``) and one reward block (``rw_*``, -1 where the reward
#: model has no such layer: ``rw_w`` is the linear model's weight vector, the others the MLP's), the
#: state count ``n``, the hidden width and whether the reward model is linear.
KernelLayout = namedtuple(
    "KernelLayout",
    "n hidden linear sr_w1 sr_b1 sr_w2 sr_b2 sr_w3 sr_b3 rw_w1 rw_b1 rw_w2 rw_b2 rw_w3 rw_b3 rw_w",
)

#: Scalars of a replay: the loss options of :class:`~torchrl_ratslam.agents.DynaDSRLoss` (``gamma``,
#: ``ignore_terminal``, ``cobel_terminal`` = ``terminal_target == "cobel"``, ``follow_up_state``), Adam's
#: hyper-parameters, the soft-update rate ``tau`` and ``fast_tanh`` (float32: the rational ``tanh``).
ReplaySettings = namedtuple(
    "ReplaySettings",
    "gamma ignore_terminal cobel_terminal follow_up_state lr beta1 beta2 eps tau fast_tanh",
)

#: Forward buffers of the ``A`` networks of one agent on up to ``K`` inputs each (network ``a`` uses
#: rows ``a * K ...``): hidden layers ``h1``, ``h2`` (A K, H), SR rows ``psi`` (A K, n), the reward model's
#: hidden layers on them ``z1``, ``z2`` (A K, H) and its output ``values`` (A K,).
ForwardBuffers = namedtuple("ForwardBuffers", "h1 h2 psi z1 z2 values")

#: Buffers of one agent's training step, reused by every agent of a replay: the distinct ``s'``
#: (``distinct``, ``distinct_of`` per sample, ``first_seen`` per state, -1 when unseen), the samples of
#: one action (``members`` and their ``member_nodes``), targets ``y`` (K, n), one network's hidden layers
#: ``h1``, ``h2`` (K, H), output (then its gradient) ``d_out`` (K, n), hidden-layer gradient ``d_hidden``
#: (K, H), transposed weights ``w3t`` (n, H) and ``w2t`` (H, H), gradient blocks ``grad_sr`` (P_sr,) and
#: ``grad_reward`` (P_rw,), and the reward model's output gradient per distinct ``s'`` ``d_reward`` (K,).
TrainBuffers = namedtuple(
    "TrainBuffers",
    "distinct distinct_of first_seen members member_nodes y h1 h2 d_out d_hidden w3t w2t grad_sr "
    "grad_reward d_reward",
)

# ================================================================================= primitives


@jit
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


@jit_contract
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


@jit
def _bias_mm(x, w, bias, out, rows):
    """out[:rows] = bias + x[:rows] @ w; x (R, Kd), w (Kd, N), bias (N,), out (R, N)."""
    for i in range(rows):
        out[i] = bias
    _mm_acc(x, w, out, rows)


@jit
def _mm(x, w, out, rows):
    """out[:rows] = x[:rows] @ w."""
    out[:rows] = 0
    _mm_acc(x, w, out, rows)


@jit_contract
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


@jit
def _transpose(w, out):
    kd, nd = w.shape
    for k in range(kd):
        for j in range(nd):
            out[j, k] = w[k, j]


@jit
def _dtanh(d, h, rows):
    """d[:rows] <- d * (1 - h * h) (tanh backward from the output h)."""
    one = _cast(1.0, h)
    for i in range(rows):
        di, hi = d[i], h[i]
        for j in range(d.shape[1]):
            di[j] = di[j] * (one - hi[j] * hi[j])


@jit
def _col_sum(d, rows, out):
    for j in range(d.shape[1]):
        out[j] = 0
    for i in range(rows):
        di = d[i]
        for j in range(d.shape[1]):
            out[j] += di[j]


@jit
def _cast(value, like):
    a = np.empty(1, like.dtype)
    a[0] = value
    return a[0]


@jit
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


@jit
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


# ================================================================================= layers and buffers


@jit_inline
def _sr_layers(block, lay):
    """``(w1 (n, H), b1, w2 (H, H), b2, w3 (H, n), b3)``: views of one SR network's (or gradient's) block."""
    n, hd = lay.n, lay.hidden
    return (
        block[lay.sr_w1 : lay.sr_w1 + n * hd].reshape((n, hd)),
        block[lay.sr_b1 : lay.sr_b1 + hd],
        block[lay.sr_w2 : lay.sr_w2 + hd * hd].reshape((hd, hd)),
        block[lay.sr_b2 : lay.sr_b2 + hd],
        block[lay.sr_w3 : lay.sr_w3 + hd * n].reshape((hd, n)),
        block[lay.sr_b3 : lay.sr_b3 + n],
    )


@jit_inline
def _reward_mlp_layers(block, lay):
    """``(w1 (n, H), b1, w2 (H, H), b2, w3 (H,), b3 (1,))``: views of a reward MLP's (or gradient's) block."""
    n, hd = lay.n, lay.hidden
    return (
        block[lay.rw_w1 : lay.rw_w1 + n * hd].reshape((n, hd)),
        block[lay.rw_b1 : lay.rw_b1 + hd],
        block[lay.rw_w2 : lay.rw_w2 + hd * hd].reshape((hd, hd)),
        block[lay.rw_b2 : lay.rw_b2 + hd],
        block[lay.rw_w3 : lay.rw_w3 + hd],
        block[lay.rw_b3 : lay.rw_b3 + 1],
    )


@jit
def _forward_buffers(like, n_actions, k_n, lay):
    """:data:`ForwardBuffers` for ``n_actions`` networks on ``k_n`` inputs, of ``like``'s dtype."""
    rows, n, hd, dt = n_actions * k_n, lay.n, lay.hidden, like.dtype
    return ForwardBuffers(
        np.empty((rows, hd), dt), np.empty((rows, hd), dt), np.empty((rows, n), dt),
        np.empty((rows, hd), dt), np.empty((rows, hd), dt), np.empty(rows, dt),
    )  # fmt: skip


@jit
def _train_buffers(blocks, k_n, lay):
    """:data:`TrainBuffers` for replays of ``k_n`` samples on ``blocks``' networks."""
    n, hd, dt = lay.n, lay.hidden, blocks.sr.dtype
    return TrainBuffers(
        np.empty(k_n, np.int64), np.empty(k_n, np.int64), np.full(n, -1, np.int64),
        np.empty(k_n, np.int64), np.empty(k_n, np.int64), np.empty((k_n, n), dt),
        np.empty((k_n, hd), dt), np.empty((k_n, hd), dt), np.empty((k_n, n), dt),
        np.empty((k_n, hd), dt), np.empty((n, hd), dt), np.empty((hd, hd), dt),
        np.zeros(blocks.sr.shape[2], dt), np.zeros(blocks.reward.shape[2], dt), np.empty(k_n, dt),
    )  # fmt: skip


# ================================================================================= network passes


@jit_inline
def _hidden_layers(w1, b1, w2, b2, rows, count, h1, h2, fast):
    """h1 = tanh(w1[rows] + b1), h2 = tanh(h1 @ w2 + b2) for the one-hot inputs ``rows[:count]``."""
    hd = b1.shape[0]
    for i in range(count):
        out, src = h1[i], w1[rows[i]]
        for j in range(hd):
            out[j] = src[j] + b1[j]
    _tanh_rows(h1, count, fast)
    _bias_mm(h1, w2, b2, h2, count)
    _tanh_rows(h2, count, fast)


@jit
def _hidden_backward(w2, h1, h2, d_z2, w2t, rows, count, g_w1, g_b1, g_w2, g_b2):
    """Backward through the two hidden layers of :func:`_hidden_layers` from ``d_z2`` (the gradient at the
    second layer's input): gradients of w2, b2, b1 and of the input rows ``rows[:count]`` of w1 (added).
    ``h2`` is overwritten (it then holds the gradient at the first layer's input)."""
    _outer_acc(h1, d_z2, g_w2, count)
    _col_sum(d_z2, count, g_b2)
    _transpose(w2, w2t)
    _mm(d_z2, w2t, h2, count)
    _dtanh(h2, h1, count)
    _col_sum(h2, count, g_b1)
    hd = g_b1.shape[0]
    for i in range(count):
        row, src = g_w1[rows[i]], h2[i]
        for j in range(hd):
            row[j] += src[j]


@jit_inline
def _reward_head(h, w3, b3, count, out):
    """out[:count] = h[:count] @ w3 + b3 (the reward MLP's linear output unit)."""
    for i in range(count):
        acc = b3[0]
        for j in range(h.shape[1]):
            acc += h[i, j] * w3[j]
        out[i] = acc


@jit_inline
def _sr_forward(block, lay, rows, count, fwd, a, k_n, fast):
    """SR rows of network ``block`` on the one-hot inputs ``rows[:count]`` into ``fwd.psi[a * k_n :]``."""
    w1, b1, w2, b2, w3, b3 = _sr_layers(block, lay)
    lo = a * k_n
    h1, h2 = fwd.h1[lo : lo + count], fwd.h2[lo : lo + count]
    _hidden_layers(w1, b1, w2, b2, rows, count, h1, h2, fast)
    _bias_mm(h2, w3, b3, fwd.psi[lo : lo + count], count)


@jit_inline
def _reward_of_features(block, lay, x, count, fwd, fast):
    """Online reward model on feature rows ``x[:count]`` (n wide) -> ``fwd.values[:count]``."""
    values = fwd.values
    if lay.linear:
        n = lay.n
        w = block[lay.rw_w : lay.rw_w + n]
        for i in range(count):
            acc = _cast(0.0, x)
            for j in range(n):
                acc += x[i, j] * w[j]
            values[i] = acc
        return
    w1, b1, w2, b2, w3, b3 = _reward_mlp_layers(block, lay)
    _bias_mm(x, w1, b1, fwd.z1, count)
    _tanh_rows(fwd.z1, count, fast)
    _bias_mm(fwd.z1, w2, b2, fwd.z2, count)
    _tanh_rows(fwd.z2, count, fast)
    _reward_head(fwd.z2, w3, b3, count, values)


# ================================================================================= the steps of a replay


@jit
def _distinct_next_states(next_node, buf):
    """The distinct ``s'`` of one agent's replay in first-occurrence order (``buf.distinct``, and per
    sample its position ``buf.distinct_of``); returns how many there are."""
    first_seen, distinct, distinct_of = buf.first_seen, buf.distinct, buf.distinct_of
    count = 0
    for k in range(next_node.shape[0]):
        s = next_node[k]
        if first_seen[s] < 0:
            first_seen[s] = count
            distinct[count] = s
            count += 1
        distinct_of[k] = first_seen[s]
    for u in range(count):
        first_seen[distinct[u]] = -1
    return count


@jit
def _target_pass(target_sr, reward_block, lay, buf, fwd, n_distinct, fast):
    """Every target network on every distinct ``s'``; the SR rows of all actions packed densely (row
    ``a * n_distinct + u``), then the online reward model on them (``fwd.values``, same rows)."""
    n_actions, k_n, psi = target_sr.shape[0], buf.distinct.shape[0], fwd.psi
    for a in range(n_actions):
        _sr_forward(target_sr[a], lay, buf.distinct, n_distinct, fwd, a, k_n, fast)
        if a > 0:
            for u in range(n_distinct):
                psi[a * n_distinct + u] = psi[a * k_n + u]
    _reward_of_features(reward_block, lay, psi, n_actions * n_distinct, fwd, fast)


@jit
def _td_targets(b, batch, buf, fwd, n_distinct, n_actions, settings):
    """``y = phi(s) + gamma psi_target[a*](s')``, ``a* = argmax_a R(psi_target[a](s'))`` (first action on
    ties), into ``buf.y``; at terminal transitions (unless ``ignore_terminal``) ``y = phi(s)``, or CoBeL-RL's
    ``phi(s) + gamma phi(s')``; ``follow_up_state`` puts ``phi(s')`` in place of ``phi(s)``."""
    y, values, psi, distinct_of = buf.y, fwd.values, fwd.psi, buf.distinct_of
    node, next_node, terminal = batch.node[b], batch.next_node[b], batch.terminal[b]
    bootstrap_terminal, follow_up = settings.ignore_terminal, settings.follow_up_state
    cobel = settings.cobel_terminal and not follow_up
    dt = y[0, :1]
    zero, one, gamma = _cast(0.0, dt), _cast(1.0, dt), _cast(settings.gamma, dt)
    n = y.shape[1]
    for k in range(y.shape[0]):
        u = distinct_of[k]
        best = 0
        for a in range(1, n_actions):
            if values[a * n_distinct + u] > values[best * n_distinct + u]:
                best = a
        src, yk = psi[best * n_distinct + u], y[k]
        for j in range(n):
            yk[j] = src[j] * gamma
        if not bootstrap_terminal and terminal[k]:  # torch: y * (~terminal)
            for j in range(n):
                yk[j] = yk[j] * zero
            if cobel:
                yk[next_node[k]] += gamma
        feature = next_node[k] if follow_up else node[k]
        yk[feature] += one


@jit
def _samples_of_action(b, batch, a, buf):
    """The samples of action ``a`` (``buf.members``) and their ``s`` (``buf.member_nodes``); their count."""
    actions, nodes, members, member_nodes = batch.action[b], batch.node[b], buf.members, buf.member_nodes
    count = 0
    for k in range(actions.shape[0]):
        if actions[k] == a:
            members[count] = k
            member_nodes[count] = nodes[k]
            count += 1
    return count


@jit
def _sr_loss_forward(block, lay, buf, count, fast):
    """One network on its ``count`` samples; ``buf.d_out`` <- d loss / d output. Returns its loss (MSE
    over the samples and the ``n`` outputs)."""
    y, members, d_out = buf.y, buf.members, buf.d_out
    w1, b1, w2, b2, w3, b3 = _sr_layers(block, lay)
    _hidden_layers(w1, b1, w2, b2, buf.member_nodes, count, buf.h1, buf.h2, fast)
    _bias_mm(buf.h2, w3, b3, d_out, count)
    dt = y[0, :1]
    n = lay.n
    scale = (_cast(1.0, dt) / _cast(count, dt)) * _cast(2.0 / n, dt)
    squares = _cast(0.0, dt)
    for i in range(count):
        yk, di = y[members[i]], d_out[i]
        for j in range(n):
            d = di[j] - yk[j]
            squares += scale * d * d
            di[j] = d * scale
    return squares * _cast(0.5, dt)


@jit
def _sr_backward(block, lay, buf, count):
    """Gradient of one network's loss from ``buf.d_out`` into ``buf.grad_sr`` (of w1 only the sampled
    rows are non-zero)."""
    buf.grad_sr[:] = 0
    g_w1, g_b1, g_w2, g_b2, g_w3, g_b3 = _sr_layers(buf.grad_sr, lay)
    _, _, w2, _, w3, _ = _sr_layers(block, lay)
    _outer_acc(buf.h2, buf.d_out, g_w3, count)
    _col_sum(buf.d_out, count, g_b3)
    _transpose(w3, buf.w3t)
    _mm(buf.d_out, buf.w3t, buf.d_hidden, count)
    _dtanh(buf.d_hidden, buf.h2, count)
    _hidden_backward(
        w2, buf.h1, buf.h2, buf.d_hidden, buf.w2t, buf.member_nodes, count, g_w1, g_b1, g_w2, g_b2
    )


@jit
def _adam_step(param, grad, adam, b, g, settings):
    """Advance block ``(b, g)``'s step count and apply Adam to it."""
    adam.steps[b, g] += 1
    _adam(
        param, grad, adam.exp_avg[b, g], adam.exp_avg_sq[b, g], float(adam.steps[b, g]),
        settings.lr, settings.beta1, settings.beta2, settings.eps,
    )  # fmt: skip


@jit
def _train_sr_networks(b, batch, blocks, lay, buf, settings):
    """Each online SR network of agent ``b`` on the samples of its action (networks without samples are
    skipped): forward, loss, backward, Adam (active agents). Returns the agent's summed SR loss."""
    total = _cast(0.0, buf.y)
    for a in range(blocks.sr.shape[1]):
        count = _samples_of_action(b, batch, a, buf)
        if count == 0:
            continue
        block = blocks.sr[b, a]
        total += _sr_loss_forward(block, lay, buf, count, settings.fast_tanh)
        _sr_backward(block, lay, buf, count)
        if batch.active[b]:
            _adam_step(block, buf.grad_sr, blocks.sr_adam, b, a, settings)
    return total


@jit
def _linear_reward_loss(block, lay, next_node, reward, grad):
    """Linear reward model ``w[s']`` against ``r``: summed squared error; gradient into ``grad``."""
    dt = block[:1]
    two_over_k = _cast(2.0 / next_node.shape[0], dt)
    w, g_w = block[lay.rw_w : lay.rw_w + lay.n], grad[lay.rw_w : lay.rw_w + lay.n]
    squares = _cast(0.0, dt)
    for k in range(next_node.shape[0]):
        d = w[next_node[k]] - reward[k]
        squares += d * d
        g_w[next_node[k]] += d * two_over_k
    return squares


@jit
def _mlp_reward_loss(block, lay, reward, buf, fwd, n_distinct, fast):
    """Reward MLP on ``phi(s')`` (once per distinct ``s'``) against ``r``: summed squared error; its
    gradient into ``buf.grad_reward``."""
    dt = block[:1]
    zero, one, two_over_k = _cast(0.0, dt), _cast(1.0, dt), _cast(2.0 / reward.shape[0], dt)
    w1, b1, w2, b2, w3, b3 = _reward_mlp_layers(block, lay)
    h1, h2, d_out, d_z2 = buf.h1, buf.h2, buf.d_reward, buf.d_hidden
    values, distinct_of, hd = fwd.values, buf.distinct_of, lay.hidden
    _hidden_layers(w1, b1, w2, b2, buf.distinct, n_distinct, h1, h2, fast)
    _reward_head(h2, w3, b3, n_distinct, values)
    for u in range(n_distinct):
        d_out[u] = zero
    squares = zero
    for k in range(reward.shape[0]):
        d = values[distinct_of[k]] - reward[k]
        squares += d * d
        d_out[distinct_of[k]] += d * two_over_k
    g_w1, g_b1, g_w2, g_b2, g_w3, g_b3 = _reward_mlp_layers(buf.grad_reward, lay)
    g_bias = zero
    for u in range(n_distinct):
        g_bias += d_out[u]
        for j in range(hd):
            g_w3[j] += h2[u, j] * d_out[u]
            d_z2[u, j] = d_out[u] * w3[j] * (one - h2[u, j] * h2[u, j])
    g_b3[0] = g_bias
    _hidden_backward(w2, h1, h2, d_z2, buf.w2t, buf.distinct, n_distinct, g_w1, g_b1, g_w2, g_b2)
    return squares


@jit
def _train_reward_model(b, batch, blocks, lay, buf, fwd, n_distinct, settings):
    """Agent ``b``'s reward model on ``phi(s')`` against ``r`` (MSE), then Adam (active agents); its loss."""
    block = blocks.reward[b, 0]
    buf.grad_reward[:] = 0
    if lay.linear:
        squares = _linear_reward_loss(block, lay, batch.next_node[b], batch.reward[b], buf.grad_reward)
    else:
        squares = _mlp_reward_loss(block, lay, batch.reward[b], buf, fwd, n_distinct, settings.fast_tanh)
    if batch.active[b]:
        _adam_step(block, buf.grad_reward, blocks.reward_adam, b, 0, settings)
    return squares / _cast(batch.reward.shape[1], block)


@jit
def _soft_update(b, blocks, tau):
    """Target networks of agent ``b`` <- lerp(target, online, tau)."""
    target, online = blocks.target_sr[b], blocks.sr[b]
    for a in range(online.shape[0]):
        _lerp(target[a], online[a], tau)


@jit
def _named_blocks(blocks):
    """The :data:`AgentBlocks` of their plain tuple (numba's dispatcher types plain tuples several
    microseconds faster than named ones, so the Python side passes those)."""
    sr, reward, target_sr, sr_adam, reward_adam = blocks
    return AgentBlocks(sr, reward, target_sr, AdamState(*sr_adam), AdamState(*reward_adam))


@jit
def _replay_agents(batch, blocks, losses, lay, settings):
    """One replay of every agent of ``batch`` (:data:`Transitions`) on ``blocks`` (:data:`AgentBlocks`,
    updated in place); per-agent losses into ``losses`` (:data:`Losses`). Takes them as :func:`plain`
    tuples (fields in the named tuples' order). Inactive agents are skipped whole (losses NaN)."""
    batch, blocks, losses = Transitions(*batch), _named_blocks(blocks), Losses(*losses)
    lay, settings = KernelLayout(*lay), ReplaySettings(*settings)
    n_agents, k_n = batch.node.shape
    n_actions = blocks.sr.shape[1]
    buf = _train_buffers(blocks, k_n, lay)
    fwd = _forward_buffers(blocks.sr, n_actions, k_n, lay)
    for b in range(n_agents):
        if not batch.active[b]:  # a paused agent: nothing is computed, its losses are NaN
            losses.sr[b] = np.nan
            losses.reward[b] = np.nan
            continue
        n_distinct = _distinct_next_states(batch.next_node[b], buf)
        _target_pass(blocks.target_sr[b], blocks.reward[b, 0], lay, buf, fwd, n_distinct, settings.fast_tanh)
        _td_targets(b, batch, buf, fwd, n_distinct, n_actions, settings)
        losses.sr[b] = _train_sr_networks(b, batch, blocks, lay, buf, settings)
        losses.reward[b] = _train_reward_model(b, batch, blocks, lay, buf, fwd, n_distinct, settings)
        if batch.active[b]:
            _soft_update(b, blocks, settings.tau)


@jit
def _q_agents(node, sr, reward, lay, fast, rows, out):
    """Q(s, a) = R(psi_a(s)) of the online networks ``sr`` (B, A, P_sr) and reward models ``reward``
    (B, 1, P_rw): node (B, K) -> out (B, K, A) for the agents ``rows`` (int64, the others' rows of ``out``
    are left as they are); ``lay``: the :data:`KernelLayout` as a plain tuple."""
    lay = KernelLayout(*lay)
    k_n = node.shape[1]
    n_actions = sr.shape[1]
    fwd = _forward_buffers(sr, n_actions, k_n, lay)
    values = fwd.values
    for b in rows:
        for a in range(n_actions):
            _sr_forward(sr[b, a], lay, node[b], k_n, fwd, a, k_n, fast)
        _reward_of_features(reward[b, 0], lay, fwd.psi, n_actions * k_n, fwd, fast)
        for a in range(n_actions):
            for k in range(k_n):
                out[b, k, a] = values[a * k_n + k]


# ================================================================================= Python side


def kernel_layout(layout) -> KernelLayout:
    """The :data:`KernelLayout` of an :class:`~torchrl_ratslam.agents.networks.SRNetworkLayout`."""
    names = ("w1", "b1", "w2", "b2", "w3", "b3")
    sr = {"sr_" + k: layout.sr[k][0] for k in names}
    rw = {"rw_" + k: layout.rw[k][0] if k in layout.rw else -1 for k in names}
    rw["rw_w"] = layout.rw["w"][0] if "w" in layout.rw else -1
    return KernelLayout(n=layout.n, hidden=layout.hidden, linear=layout.reward_model == "linear", **sr, **rw)


def plain(args: tuple) -> tuple:
    """``args`` with every named tuple in it made a plain tuple (what the kernels take)."""
    return tuple(plain(x) if isinstance(x, tuple) else x for x in args)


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

    After :meth:`refresh`: ``blocks`` (:data:`AgentBlocks`), ``layout`` (:data:`KernelLayout`) and the
    same as :func:`plain` tuples, ``plain_blocks`` and ``plain_layout`` (what the kernels take).

    Example:
        >>> from torchrl_ratslam.agents import DynaDSR
        >>> agent = DynaDSR(4, seed=0)
        >>> blocks, layout = agent.kernel_views.get(agent)
        >>> blocks.sr.shape == tuple(agent.networks.sr_flat.shape), blocks.sr_adam.steps.shape, layout.n
        (True, (1, 4), 4)
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self.blocks: AgentBlocks | None = None
        self.layout: KernelLayout | None = None
        self.plain_blocks: tuple | None = None
        self.plain_layout: tuple | None = None

    def get(self, agent) -> tuple[AgentBlocks, KernelLayout]:
        """``(blocks, layout)`` of ``agent``, refreshed if any block changed."""
        self.refresh(agent)
        return self.blocks, self.layout

    def refresh(self, agent) -> KernelViews:
        """Rebuild the views if any block of ``agent`` changed; returns ``self``."""
        nets, tgt = agent.networks, agent.target_networks
        opt_sr, opt_rw = agent.optimizer_sr, agent.optimizer_reward
        tensors = (
            nets.sr_flat, nets.rw_flat, tgt.sr_flat, opt_sr.exp_avg, opt_sr.exp_avg_sq, opt_sr.steps,
            opt_rw.exp_avg, opt_rw.exp_avg_sq, opt_rw.steps,
        )  # fmt: skip
        lay = nets.layout
        key = tuple((t.data_ptr(), tuple(t.shape), t.dtype) for t in tensors) + (lay.n, lay.reward_model)
        if self._key != key:
            for t in tensors:
                if not t.is_contiguous():
                    raise ValueError("numba path: expected contiguous parameter and moment blocks")
            sr, rw, target, *moments = (t.detach().numpy() for t in tensors)
            self.blocks = AgentBlocks(sr, rw, target, AdamState(*moments[:3]), AdamState(*moments[3:]))
            self.layout = kernel_layout(lay)
            self.plain_blocks, self.plain_layout = plain((self.blocks, self.layout))
            self._key = key
        return self


def _agents(arrays: tuple, lo: int, hi: int) -> tuple:
    """The rows ``lo .. hi - 1`` (agents) of every array in the (nested) tuple ``arrays`` (views)."""
    return tuple(_agents(x, lo, hi) if isinstance(x, tuple) else x[lo:hi] for x in arrays)


def q_numba(agent, node: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
    """Q-values of the online networks through the numba kernel: node (B, K) int64 -> (B, K, A).
    ``active`` (B,) bool: only those agents are computed, the others' Q-values are 0."""
    nets = agent.networks
    views = agent.kernel_views.refresh(agent)
    b, k = node.shape
    if active is None:
        out, rows = torch.empty(b, k, nets.num_actions, dtype=nets.sr_flat.dtype), np.arange(b)
    else:
        out = torch.zeros(b, k, nets.num_actions, dtype=nets.sr_flat.dtype)
        rows = np.flatnonzero(active.reshape(b).numpy())
    fast = nets.sr_flat.dtype == torch.float32
    blocks, lay = views.blocks, views.plain_layout
    _q_agents(node.contiguous().numpy(), blocks.sr, blocks.reward, lay, fast, rows, out.numpy())
    return out


def replay_numba(agent, node, action, reward, next_node, terminal, active, threads: int = 1):
    """One replay of a :class:`~torchrl_ratslam.agents.DynaDSR` on CPU through the numba kernel.

    node, action, next_node: (B, K) int64; reward: (B, K); terminal: (B, K) bool; active: (B,) bool or
    None. Updates the online blocks, the Adam moments and step counts, and the target blocks in place.
    ``threads > 1`` splits the agents into that many contiguous ranges, with equal numbers of active
    agents, run concurrently (same numbers). Inactive agents are not computed at all.
    Returns ``(loss_sr (B,), loss_rw (B,))``, NaN for the inactive agents.
    """
    nets, loss = agent.networks, agent.loss_module
    opt_sr, opt_rw = agent.optimizer_sr, agent.optimizer_reward
    if opt_sr.hyper_parameters() != opt_rw.hyper_parameters():
        raise ValueError("numba path: the two optimizers need equal hyper-parameters")
    dtype = nets.sr_flat.dtype
    b = nets.n_agents
    views = agent.kernel_views.refresh(agent)
    blocks, layout = views.plain_blocks, views.plain_layout
    batch = Transitions(
        node.contiguous().numpy(), action.contiguous().numpy(), reward.to(dtype).contiguous().numpy(),
        next_node.contiguous().numpy(), terminal.to(torch.bool).contiguous().numpy(),
        np.ones(b, dtype=np.bool_) if active is None else active.reshape(b).numpy(),
    )  # fmt: skip
    loss_sr, loss_rw = torch.empty(b, dtype=dtype), torch.empty(b, dtype=dtype)
    losses = Losses(loss_sr.numpy(), loss_rw.numpy())  # written by the kernel
    settings = ReplaySettings(
        loss.gamma, loss.ignore_terminal, loss.terminal_target == "cobel", loss.follow_up_state,
        *opt_sr.hyper_parameters(), agent.tau, dtype == torch.float32,
    )  # fmt: skip

    batch, losses, settings = tuple(batch), tuple(losses), tuple(settings)  # plain tuples (faster dispatch)

    def run(lo: int, hi: int) -> None:
        _replay_agents(*_agents((batch, blocks, losses), lo, hi), layout, settings)

    running = np.flatnonzero(batch[5])  # the active agents, in order
    threads = max(1, min(int(threads), b, running.shape[0]))
    if threads == 1:
        _replay_agents(batch, blocks, losses, layout, settings)
    else:  # contiguous ranges holding equal numbers of active agents
        n = running.shape[0]
        cuts = [0] + [int(running[n * i // threads]) for i in range(1, threads)] + [b]
        futures = [_pool().submit(run, cuts[i], cuts[i + 1]) for i in range(threads)]
        for f in futures:
            f.result()
    return loss_sr, loss_rw
