"""Experience-map kernels: the create / link / jump rule (decided, then applied) and the relaxation passes.

The map state travels as one named tuple of arrays (:data:`ExperienceArrays`, the numpy views of the
:class:`~torchrl_ratslam.ratslam.ExperienceMap`'s state fields), the frame's inputs as another
(:data:`FrameArrays`) and the configuration as a third (:data:`RuleConstants`).
"""

from __future__ import annotations

import math
from collections import namedtuple
from enum import IntEnum

import numpy as np

from torchrl_ratslam.jit import jit, jit_inline

__all__ = [
    "MapAction",
    "ExperienceArrays",
    "FrameArrays",
    "RuleConstants",
    "LinkArrays",
    "experience_rule",
    "relax_links",
    "relax_links_sequential",
]


class MapAction(IntEnum):
    """What the experience map does for one stream on one frame: decided first from the frame and the
    map, then applied (OpenRatSLAM's ``PosecellAction``: ``NO_ACTION``, ``CREATE_NODE``,
    ``CREATE_EDGE``, ``SET_NODE``, with its two special cases named).

    Example:
        >>> MapAction(2).name
        'CREATE_LINKED'
    """

    NOTHING = 0  #: stay at the current experience (also: an inactive stream)
    CREATE = 1  #: a new, unlinked experience (the first one, or after a teleport to an unseen view)
    CREATE_LINKED = 2  #: a new experience linked from the current one (a new view, or moved too far)
    CLOSE_LOOP = 3  #: loop closure: link the current experience to a known one and make it current
    REVISIT = 4  #: loop closure without a new link (the two are linked already, or the map is frozen)
    JUMP = 5  #: re-localise on a known experience without a link (after a teleport, or a frozen map)


_NOTHING, _CREATE, _CREATE_LINKED = (
    int(MapAction.NOTHING),
    int(MapAction.CREATE),
    int(MapAction.CREATE_LINKED),
)
_CLOSE_LOOP, _REVISIT, _JUMP = int(MapAction.CLOSE_LOOP), int(MapAction.REVISIT), int(MapAction.JUMP)

#: The experience map's state fields (``(B, ...)`` arrays, named as the class's fields).
ExperienceArrays = namedtuple(
    "ExperienceArrays",
    "exp_pc exp_vt exp_pose num_exps link_src link_dst link_d link_heading link_facing link_dt num_links "
    "current prev_vt last_current accum_x accum_y accum_facing accum_time",
)
#: One frame's inputs: ``pc (B, 3)`` packet centres, ``vt (B,)`` template ids, ``vt_rad (B,)`` the view's
#: relative angle (map geometry), ``pc_rad (B,)`` the angle that corrects the packet's theta,
#: ``allow`` / ``act (B,)`` bool.
FrameArrays = namedtuple("FrameArrays", "pc vt vt_rad pc_rad allow act")
#: ``dims (3,)`` the pose-cell grid, ``thr (B,)`` float64 each stream's ``exp_delta_pc_threshold``,
#: ``initial_th`` the first experience's th, ``injection``: ``exp_view_angle == "injection"``
#: (``pc_rad`` also enters loop links and jumps; new experiences face the accumulated facing),
#: ``first_by_odometry``: ``exp_first_experience == "odometry"`` (the first experience sits at the
#: accumulated odometry, kept).
RuleConstants = namedtuple("RuleConstants", "dims thr initial_th injection first_by_odometry")
#: The links relaxation reads: ``src, dst (B, L)`` int64, ``d, heading, facing (B, L)`` and the
#: ``count (B,)`` of links to use per stream.
LinkArrays = namedtuple("LinkArrays", "src dst d heading facing count")


@jit_inline
def _wrap_angle(x):
    """(-pi, pi], as :func:`~torchrl_ratslam.angles.wrap_angle`."""
    return x - 2.0 * math.pi * math.ceil((x - math.pi) / (2.0 * math.pi))


@jit
def _nearest_of_template(b, f, m, c):
    """For stream ``b``: whether the map holds experiences of the frame's template, the closest of
    them (``best_any``), the closest other than the current one (``best_other`` and its distance), and
    the current experience's distance; distances are toroidal, in cells, to the packet centre whose
    theta is corrected by ``pc_rad``."""
    dims = c.dims
    two_pi = 2.0 * math.pi
    c0 = f.pc[b, 0] % dims[0]
    c1 = f.pc[b, 1] % dims[1]
    c2 = (f.pc[b, 2] - f.pc_rad[b] / two_pi * dims[2]) % dims[2]
    cur, v = m.current[b], f.vt[b]
    best_any, best_any_d = 0, math.inf
    best_other, best_other_d = 0, math.inf
    has_tpl = False
    delta_cur = math.inf
    for i in range(m.num_exps[b]):
        d0 = abs(c0 - m.exp_pc[b, i, 0])
        d1 = abs(c1 - m.exp_pc[b, i, 1])
        d2 = abs(c2 - m.exp_pc[b, i, 2])
        d0 = min(d0, dims[0] - d0)
        d1 = min(d1, dims[1] - d1)
        d2 = min(d2, dims[2] - d2)
        delta = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if i == cur:
            delta_cur = delta
        if m.exp_vt[b, i] != v:
            continue
        has_tpl = True
        if delta < best_any_d:
            best_any, best_any_d = i, delta
        if i != cur and delta < best_other_d:
            best_other, best_other_d = i, delta
    return has_tpl, best_any, best_other, best_other_d, delta_cur


@jit
def _linked(b, m, i, j):
    """Whether stream ``b``'s map has a link between experiences ``i`` and ``j`` in either direction."""
    for k in range(m.num_links[b]):
        s, d = m.link_src[b, k], m.link_dst[b, k]
        if (s == i and d == j) or (s == j and d == i):
            return True
    return False


@jit
def decide(b, f, m, c):
    """``(action, target)`` of active stream ``b`` (see :class:`MapAction`); ``target`` is the experience
    that is current afterwards (``num_exps`` for a new one)."""
    cur, n = m.current[b], m.num_exps[b]
    has_tpl, best_any, best_other, best_other_d, delta_cur = _nearest_of_template(b, f, m, c)
    allow = f.allow[b]
    if cur < 0:  # the first frame, or the first after a teleport
        if has_tpl:
            return _JUMP, best_any
        return (_CREATE, n) if allow else (_NOTHING, cur)
    if not has_tpl:
        return (_CREATE_LINKED, n) if allow else (_NOTHING, cur)
    thr = c.thr[b]
    if not (delta_cur > thr or f.vt[b] != m.prev_vt[b]):
        return _NOTHING, cur
    if best_other_d < thr:
        if allow and not _linked(b, m, cur, best_other):
            return _CLOSE_LOOP, best_other
        return _REVISIT, best_other
    if allow:
        return _CREATE_LINKED, n
    return (_JUMP, best_any) if best_any != cur else (_NOTHING, cur)


@jit
def _add_experience(b, f, m, c):
    """Store stream ``b``'s new experience in slot ``num_exps``: the packet's cell and template, and the
    map pose reached from the current experience (or, after a teleport, the last current one) by the
    accumulated odometry; the very first one at the origin unless ``first_by_odometry``."""
    n, cur = m.num_exps[b], m.current[b]
    if cur < 0 and n == 0 and not c.first_by_odometry:
        px, py, pth = 0.0, 0.0, c.initial_th
    else:
        base = cur if cur >= 0 else m.last_current[b]
        bx = m.exp_pose[b, base, 0] if base >= 0 else 0.0
        by = m.exp_pose[b, base, 1] if base >= 0 else 0.0
        af = m.accum_facing[b]
        pth = _wrap_angle(af) if c.injection else _wrap_angle(af - f.vt_rad[b])
        px, py = bx + m.accum_x[b], by + m.accum_y[b]
    for k in range(3):
        m.exp_pc[b, n, k] = f.pc[b, k] % c.dims[k]
    m.exp_vt[b, n] = f.vt[b]
    m.exp_pose[b, n, 0] = px
    m.exp_pose[b, n, 1] = py
    m.exp_pose[b, n, 2] = pth
    m.num_exps[b] = n + 1


@jit
def _add_link(b, action, target, f, m, c):
    """Link stream ``b``'s current experience to ``target`` with the accumulated odometry: distance,
    heading and change of facing relative to the current experience's th, and the elapsed time."""
    cur, slot = m.current[b], m.num_links[b]
    ax, ay, af = m.accum_x[b], m.accum_y[b], m.accum_facing[b]
    th_cur = m.exp_pose[b, cur, 2]
    m.link_src[b, slot] = cur
    m.link_dst[b, slot] = target
    m.link_d[b, slot] = math.hypot(ax, ay)
    m.link_heading[b, slot] = _wrap_angle(math.atan2(ay, ax) - th_cur)
    if c.injection:  # OpenRatSLAM: creation links take no angle, loop-closure links the injection's
        m.link_facing[b, slot] = _wrap_angle(af + (0.0 if action == _CREATE_LINKED else f.pc_rad[b]) - th_cur)
    else:
        m.link_facing[b, slot] = _wrap_angle(af - f.vt_rad[b] - th_cur)
    m.link_dt[b, slot] = m.accum_time[b]
    m.num_links[b] = slot + 1


@jit
def apply(b, action, target, f, m, c):
    """Carry out stream ``b``'s decided ``action``: add the experience and / or the link, make ``target``
    current, and restart the odometry accumulators from it (except after the first experience when it
    was placed by odometry)."""
    created = action == _CREATE or action == _CREATE_LINKED
    first = action == _CREATE and m.current[b] < 0 and m.num_exps[b] == 0
    if created:
        _add_experience(b, f, m, c)
    if action == _CREATE_LINKED or action == _CLOSE_LOOP:
        _add_link(b, action, target, f, m, c)
    m.current[b] = target
    if first and c.first_by_odometry:
        return
    m.accum_x[b] = 0.0
    m.accum_y[b] = 0.0
    m.accum_time[b] = 0.0
    if c.injection:
        rel = 0.0 if created else f.pc_rad[b]
    else:
        rel = f.vt_rad[b]
    m.accum_facing[b] = _wrap_angle(m.exp_pose[b, target, 2] + rel)


@jit
def experience_rule(f, m, c, action):
    """The create / link / jump rule of :class:`~torchrl_ratslam.ratslam.ExperienceMap` for every stream,
    in place on ``m`` (:data:`ExperienceArrays`; the storage must hold one more experience and link than
    the largest counts): per active stream :func:`decide`, then :func:`apply`. ``f``:
    :data:`FrameArrays`; ``c``: :data:`RuleConstants`; ``action (B,)`` int64 output
    (:class:`MapAction`). The three may be passed as plain tuples (numba types those faster) and are
    named here."""
    f, m, c = FrameArrays(*f), ExperienceArrays(*m), RuleConstants(*c)
    for b in range(f.pc.shape[0]):
        if not f.act[b]:
            action[b] = _NOTHING
            continue
        code, target = decide(b, f, m, c)
        action[b] = code
        if code != _NOTHING:
            apply(b, code, target, f, m, c)


@jit
def relax_links(pose, links, active, alpha, loops):
    """``loops`` degree-normalised Jacobi passes per active stream, in place on ``pose (B, N, 3)``.

    Each pass computes, from the same poses, every link ``i -> j``'s position error
    ``p_j - p_i - d (cos, sin)(th_i + heading)`` and facing error ``wrap(th_j - th_i - facing)``, then
    moves node ``k`` by ``alpha / deg(k)`` times the sum of its links' errors (``+`` as source, ``-`` as
    destination); headings are wrapped to ``(-pi, pi]`` after the last pass (as ``wrap_angle``).
    ``links``: :data:`LinkArrays`; ``active (B,)`` bool."""
    src, dst, d, heading, facing, n_links = links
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


@jit
def relax_links_sequential(pose, links, active, alpha, loops):
    """``loops`` in-place Gauss-Seidel passes per active stream (OpenRatSLAM's ``iterate``), on
    ``pose (B, N, 3)``: links are applied one at a time, ordered by source experience and then by
    creation; each moves its source by ``+alpha`` and its destination by ``-alpha`` times its position
    error ``p_j - p_i - d (cos, sin)(th_i + heading)`` (computed once, before either end moves) and its
    facing error ``wrap(th_j - th_i - facing)``; headings stay in ``(-pi, pi]``. Arguments as
    :func:`relax_links`."""
    src, dst, d, heading, facing, n_links = links
    B, L_cap = src.shape[0], src.shape[1]
    order = np.empty(L_cap, np.int64)
    for b in range(B):
        L = n_links[b]
        if not active[b] or L == 0 or loops == 0:
            continue
        # links by source id, creation order within a source (a stable counting sort)
        top = 0
        for l_ in range(L):
            top = max(top, src[b, l_])
        count = np.zeros(top + 2, np.int64)
        for l_ in range(L):
            count[src[b, l_] + 1] += 1
        for k in range(1, top + 2):
            count[k] += count[k - 1]
        for l_ in range(L):
            order[count[src[b, l_]]] = l_
            count[src[b, l_]] += 1
        P = pose[b]
        for _ in range(loops):
            for k in range(L):
                l_ = order[k]
                i = src[b, l_]
                j = dst[b, l_]
                ang = P[i, 2] + heading[b, l_]
                ex = P[j, 0] - (P[i, 0] + d[b, l_] * math.cos(ang))
                ey = P[j, 1] - (P[i, 1] + d[b, l_] * math.sin(ang))
                df = _wrap_angle(P[j, 2] - (P[i, 2] + facing[b, l_]))
                P[i, 0] += ex * alpha
                P[i, 1] += ey * alpha
                P[j, 0] -= ex * alpha
                P[j, 1] -= ey * alpha
                P[i, 2] = _wrap_angle(P[i, 2] + df * alpha)
                P[j, 2] = _wrap_angle(P[j, 2] - df * alpha)
