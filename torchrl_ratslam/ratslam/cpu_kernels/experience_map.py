"""Experience-map kernels: the create / link / jump rule and the relaxation passes."""

from __future__ import annotations

import math

import numpy as np

from torchrl_ratslam.ratslam.cpu_kernels._jit import jit, jit_inline


@jit_inline
def _wrap_angle(x):
    """(-pi, pi], as :func:`~torchrl_ratslam.ratslam.experience_map.wrap_angle`."""
    return x - 2.0 * math.pi * math.ceil((x - math.pi) / (2.0 * math.pi))


@jit
def experience_rule(
    pc, vt, vt_rad, pc_rad, allow, act,
    exp_pc, exp_vt, exp_pose, num_exps,
    link_src, link_dst, link_d, link_heading, link_facing, link_dt, num_links,
    current, prev_vt, last_current, accum_x, accum_y, accum_facing, accum_time,
    new_exp, closed_loop, dims, thr, initial_th, injection, first_by_odometry,
):  # fmt: skip
    """The create / link / jump rule of :class:`~torchrl_ratslam.ratslam.ExperienceMap` for every stream,
    in place (the storage must hold one more experience and link than the largest counts).

    ``pc (B, 3)`` centres, ``vt (B,)`` template ids, ``vt_rad (B,)`` the view's relative angle (map
    geometry), ``pc_rad (B,)`` the angle that corrects the packet's theta, ``allow``/``act (B,)`` bool; the
    map state arrays as in the class; ``new_exp``/``closed_loop (B,)`` bool outputs; ``dims (3,)`` the
    pose-cell grid; ``thr`` = ``exp_delta_pc_threshold``; ``initial_th`` the first experience's th;
    ``injection``: ``exp_view_angle == "injection"`` (``pc_rad`` also enters loop links and jumps, new
    experiences face the accumulated facing); ``first_by_odometry``: ``exp_first_experience ==
    "odometry"`` (the first experience sits at the accumulated odometry, which is kept)."""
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
        c2 = (pc[b, 2] - pc_rad[b] / two_pi * dims[2]) % dims[2]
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
        keep_accum = first and first_by_odometry
        if create:
            if first and not first_by_odometry:
                px, py, pth = 0.0, 0.0, initial_th
            else:
                base = cur if has_cur else last_current[b]
                bx = exp_pose[b, base, 0] if base >= 0 else 0.0
                by = exp_pose[b, base, 1] if base >= 0 else 0.0
                pth = _wrap_angle(af) if injection else _wrap_angle(af - vt_rad[b])
                px, py = bx + ax, by + ay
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
            if injection:  # OpenRatSLAM: creation links take no angle, loop-closure links the injection's
                link_facing[b, slot] = _wrap_angle(af + (0.0 if link_new else pc_rad[b]) - th_cur)
            else:
                link_facing[b, slot] = _wrap_angle(af - vt_rad[b] - th_cur)
            link_dt[b, slot] = accum_time[b]
            num_links[b] = slot + 1
        current[b] = new_cur
        if event and not keep_accum:
            accum_x[b] = 0.0
            accum_y[b] = 0.0
            accum_time[b] = 0.0
            if new_cur >= 0:
                if injection:
                    rel = 0.0 if create else pc_rad[b]
                else:
                    rel = vt_rad[b]
                accum_facing[b] = _wrap_angle(exp_pose[b, new_cur, 2] + rel)
        new_exp[b] = create
        closed_loop[b] = loop


@jit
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


@jit
def relax_links_sequential(pose, src, dst, d, heading, facing, n_links, active, alpha, loops):
    """``loops`` in-place Gauss-Seidel passes per active stream (OpenRatSLAM's ``iterate``), on
    ``pose (B, N, 3)``: links are applied one at a time, ordered by source experience and then by
    creation; each moves its source by ``+alpha`` and its destination by ``-alpha`` times its position
    error ``p_j - p_i - d (cos, sin)(th_i + heading)`` (computed once, before either end moves) and its
    facing error ``wrap(th_j - th_i - facing)``; headings stay in ``(-pi, pi]``. Arguments as
    :func:`relax_links`."""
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
