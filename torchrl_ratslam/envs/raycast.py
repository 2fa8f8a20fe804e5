"""Vectorised ray casting against grid walls and wall segments (numpy, no loops over rays or cells).

``cast_grid`` intersects every ray with all vertical and horizontal grid lines ahead of it in one set of
array operations and keeps the first line crossing that enters a wall cell. ``cast_segments`` is a
brute-force ray / segment intersection for the (few) tall room walls.

Example::

    >>> from torchrl_ratslam.envs.layouts import GridLayout
    >>> from torchrl_ratslam.envs.world import World
    >>> w = World.from_layout(GridLayout.parse("#####\\n#S.G#\\n#####"))
    >>> o = np.array([[1.5, 1.5]]); d = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    >>> t, _ = cast_grid(w, o, d)
    >>> t.round(6).tolist()
    [[2.5, 0.5]]
"""

from __future__ import annotations

import numpy as np

from .world import World

__all__ = ["cast_grid", "cast_segments"]

_EPS = 1e-12


def _cast_lines(g0, g1, d0, d1, n_lines, hi_other, wall_flat, stride_other, stride_main, margin):
    """First wall crossing along grid lines g0 = k (k integer), for both line families at once.

    Per ray (N,): g0 / g1 origin along / across its line family (grid units), d0 / d1 direction parts,
    stride_main / stride_other flat-index strides of the main and the other axis, hi_other the largest
    padded index of the other axis. ``wall_flat`` is the wall grid padded by ``margin`` cells on every side.
    Returns t (N,) grid units (inf when d0 == 0), flat index (N,) of the hit cell, u (N,) in [0, 1).
    """
    n = g0.shape[0]
    pos = d0 > 0
    moving = np.abs(d0) > _EPS
    safe_d0 = np.where(moving, d0, 1.0)
    k0 = np.where(pos, np.floor(g0) + 1.0, np.ceil(g0) - 1.0)
    a = (k0 - g0) / safe_d0  # >= 0
    b = 1.0 / np.abs(safe_d0)
    base = (g1 + a * d1 + margin).astype(np.float32)
    step = (b * d1).astype(np.float32)
    entered = (k0 + np.where(pos, 0.0, -1.0) + margin).astype(np.intp) * stride_main  # (N,) entered cell
    sgn = np.where(pos, stride_main, -stride_main).astype(np.intp)
    hi = hi_other.astype(np.float32)
    first = np.zeros(n, dtype=np.intp)
    flat_hit = np.zeros(n, dtype=np.intp)
    todo = np.arange(n)
    # most rays hit a wall within a few lines: test the nearest lines for all rays, the rest only for the
    # rays still flying (chunks of growing length; one chunk for small batches; no loop over rays)
    chunks = (n_lines + 1,) if n * (n_lines + 1) < 40000 else (3, 6, n_lines + 1)
    j0 = 0
    for size in chunks:
        if todo.size == 0 or j0 > n_lines:
            break
        j = np.arange(j0, min(j0 + size, n_lines + 1))
        sub = todo if todo.size < n else slice(None)
        across = base[sub, None] + j.astype(np.float32)[None, :] * step[sub, None]  # (n', J')
        np.minimum(np.maximum(across, 0.0, out=across), hi[sub, None], out=across)
        flat = across.astype(np.intp) * stride_other[sub, None]
        flat += (entered[sub])[:, None] + sgn[sub, None] * j[None, :]
        hit = np.take(wall_flat, flat)
        k = np.argmax(hit, axis=1)
        found = hit[np.arange(todo.size), k]
        done = todo[found]
        first[done] = j[k[found]]
        flat_hit[done] = flat[np.flatnonzero(found), k[found]]
        todo = todo[~found]
        j0 += size
    t_hit = np.where(moving, a + first * b, np.inf)
    across_hit = np.where(moving, g1 + np.where(moving, t_hit, 0.0) * d1, 0.0)
    return t_hit, flat_hit, across_hit - np.floor(across_hit)


def _padded_grid(world: World):
    cache = world.derived.get("cast_grid")
    if cache is None:
        r, c = world.grid_wall.shape
        m = max(r, c) + 3  # padding so that every candidate index stays inside the padded grid
        pad = np.ones((r + 2 * m, c + 2 * m), dtype=bool)
        pad[m:-m, m:-m] = world.grid_wall
        cache = (
            m,
            pad[::-1].reshape(-1).copy(),
        )  # y-up rows: index = (floor(gy) + m) * stride + floor(gx) + m
        world.derived["cast_grid"] = cache
    return cache


def cast_grid(world: World, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cast rays against the grid walls.

    Args:
        origins: (B, 2) ray origins in metres (must be in free space).
        dirs: (B, W, 2) unit ray directions.

    Returns:
        t: (B, W) distance in metres to the first wall (doors are not walls).
        tex_col: (B, W) int64 texture column index into ``world.face_tex.reshape(-1, TV)``.
    """
    if world.grid_wall is None:
        raise ValueError("cast_grid needs a grid world")
    b, w = dirs.shape[:2]
    n = b * w
    r, c = world.grid_wall.shape
    cs = world.cell_size
    m, pad_up = _padded_grid(world)
    stride = c + 2 * m
    gx = np.repeat(origins[:, 0] / cs, w)
    gy = np.repeat(origins[:, 1] / cs, w)
    dx = dirs[..., 0].reshape(-1)
    dy = dirs[..., 1].reshape(-1)
    # first half: vertical lines x = k (main axis columns); second half: horizontal lines y = k (rows)
    one = np.ones(n, dtype=np.intp)
    t2, i2, u2 = _cast_lines(
        np.concatenate([gx, gy]),
        np.concatenate([gy, gx]),
        np.concatenate([dx, dy]),
        np.concatenate([dy, dx]),
        max(r, c) + 1,
        np.concatenate([one * (r + 2 * m - 1), one * (c + 2 * m - 1)]),
        pad_up,
        np.concatenate([one * stride, one]),
        np.concatenate([one, one * stride]),
        m,
    )
    tv, th = t2[:n], t2[n:]
    use_v = tv <= th
    t = np.where(use_v, tv, th)
    cell_up = np.where(use_v, i2[:n], i2[n:])
    u = np.where(use_v, u2[:n], u2[n:])
    yrow, colm = np.divmod(cell_up, stride)
    # back to the 1-cell padded, top-down grid used by face_lookup
    prow = np.clip((r + 2 * m - 1 - yrow) - (m - 1), 0, r + 1)
    colp = np.clip(colm - (m - 1), 0, c + 1)
    # face hit: vertical line moving +x hits the west face (2) of the entered cell, -x the east face (0);
    # horizontal moving +y hits the south face (3), -y the north face (1)
    face = np.where(use_v, np.where(dx > 0, 2, 0), np.where(dy > 0, 3, 1))
    # orient u so that textures read left-to-right for the viewer
    flip = np.where(use_v, dx < 0, dy > 0)
    u = np.where(flip, 1.0 - u, u)
    face_id = (prow * (c + 2) + colp) * 4 + face
    tex_id = world.face_lookup[face_id]
    tu = world.face_tex.shape[1]
    tcol = tex_id * tu + np.clip((u * tu).astype(np.int64), 0, tu - 1)
    return (t * cs).reshape(b, w), tcol.reshape(b, w)


def cast_segments(world: World, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cast rays against the tall wall segments.

    Args:
        origins: (B, 2); dirs: (B, W, 2) unit directions.

    Returns:
        t: (B, W) metres to the nearest segment (inf if none); tex_col: (B, W) int64 column of ``seg_tex``.
    """
    segs = world.segments  # (S, 4)
    ax, ay = segs[:, 0], segs[:, 1]
    ex, ey = segs[:, 2] - ax, segs[:, 3] - ay
    px, py = origins[:, 0, None, None], origins[:, 1, None, None]  # (B, 1, 1)
    dx, dy = dirs[..., 0, None], dirs[..., 1, None]  # (B, W, 1)
    den = dx * ey - dy * ex  # (B, W, S)
    wx, wy = ax - px, ay - py  # (B, 1, S)
    num_t = wx * ey - wy * ex
    num_s = wx * dy - wy * dx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num_t / den
        s = num_s / den
    ok = (np.abs(den) > _EPS) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
    t = np.where(ok, t, np.inf)
    n_seg = segs.shape[0]
    k = np.argmin(t, axis=-1)  # (B, W)
    flat = k + n_seg * np.arange(k.size).reshape(k.shape)
    t_hit = np.take(t, flat)
    s_hit = np.take(s, flat)
    ncols = world.seg_ncols[k]
    col = world.seg_offset[k] + np.clip((s_hit * ncols).astype(np.int64), 0, ncols - 1)
    return t_hit, col
