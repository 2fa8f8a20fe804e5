"""Fixed exploration order for pre-mapping a maze (thesis 5.3: states mapped in a predefined order).

Depth-first tour from the start: at each cell it takes untried passable actions, new cells first, dead
ends before corridors, then by action index; moves that could not be undone (one-way doors) only when
nothing reversible is left; backtracks along shortest paths. Every reachable free cell and every
passable (cell, action) pair is visited; the tour returns to the start when the start is reachable.

Example::

    >>> from torchrl_ratslam.envs.layouts import GridLayout
    >>> lay = GridLayout.parse("#####\\n#S.G#\\n#####")
    >>> exploration_actions(lay)
    [0, 0, 2, 2]
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .layouts import GridLayout

__all__ = ["exploration_actions", "exploration_order", "goal_distances"]


def goal_distances(next_cell, goals) -> np.ndarray:
    """Fewest moves from every cell to a goal through ``next_cell (n, A)`` (the next cell of each cell
    under each action; itself for a blocked move): BFS on the reversed moves, 0 at the goals, -1 where no
    goal is reachable.

    Example:
        >>> goal_distances(np.array([[1, 0], [2, 0], [2, 1]]), [2]).tolist()   # a corridor 0 - 1 - 2
        [2, 1, 0]
    """
    nxt = np.asarray(next_cell)
    n = nxt.shape[0]
    back: list[list[int]] = [[] for _ in range(n)]
    for c in range(n):
        for d in nxt[c]:
            if int(d) != c:
                back[int(d)].append(c)
    dist = np.full(n, -1, dtype=np.int64)
    queue = deque(int(g) for g in goals)
    for g in queue:
        dist[g] = 0
    while queue:
        u = queue.popleft()
        for v in back[u]:
            if dist[v] < 0:
                dist[v] = dist[u] + 1
                queue.append(v)
    return dist


def _reach_matrix(nxt: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(n, n) bool: reach[u, v] = v reachable from u (transitive closure by repeated squaring)."""
    n = nxt.shape[0]
    adj = np.eye(n, dtype=bool)
    src = np.repeat(np.arange(n), 4)[ok.reshape(-1)]
    adj[src, nxt.reshape(-1)[ok.reshape(-1)]] = True
    reach = adj
    while True:
        new = (reach.astype(np.float32) @ reach.astype(np.float32)) > 0
        if np.array_equal(new, reach):
            return reach
        reach = new


def _path(nxt, ok, src: int, targets: set[int]) -> list[int] | None:
    """Actions of a shortest path from ``src`` to the nearest cell in ``targets`` (BFS), or None."""
    prev = {src: (-1, -1)}
    queue = deque([src])
    while queue:
        u = queue.popleft()
        if u in targets:
            acts = []
            while prev[u][0] >= 0:
                p, a = prev[u]
                acts.append(a)
                u = p
            return acts[::-1]
        for a in range(4):
            v = int(nxt[u, a])
            if ok[u, a] and v not in prev:
                prev[v] = (u, a)
                queue.append(v)
    return None


def exploration_actions(layout: GridLayout, start: int | None = None, doors: bool = True) -> list[int]:
    """Action sequence of the exploration tour from ``start`` (default: the first 'S' cell)."""
    nxt, ok = layout.transitions(doors)
    start = int(layout.start_cells[0]) if start is None else int(start)
    reach = _reach_matrix(nxt, ok)
    degree = ok.sum(axis=1)
    is_goal = np.zeros(layout.num_free_cells, dtype=bool)
    is_goal[layout.goal_cells] = True
    tried = ~ok.copy()  # impassable pairs count as done
    visited = np.zeros(layout.num_free_cells, dtype=bool)
    visited[start] = True
    cur, actions = start, []

    def choose(u: int) -> int | None:
        cand = [a for a in range(4) if not tried[u, a]]
        if not cand:
            return None
        safe = [a for a in cand if reach[int(nxt[u, a]), u]]
        pool = safe if safe else None
        if pool is None:
            return None
        return min(
            pool, key=lambda a: (visited[int(nxt[u, a])], is_goal[int(nxt[u, a])], degree[int(nxt[u, a])], a)
        )

    while True:
        a = choose(cur)
        if a is None:
            safe_cells = {
                u
                for u in range(layout.num_free_cells)
                if reach[cur, u] and choose(u) is not None and u != cur
            }
            path = _path(nxt, ok, cur, safe_cells) if safe_cells else None
            if path is None:
                # only irreversible moves left: take the nearest untried one
                open_cells = {u for u in range(layout.num_free_cells) if reach[cur, u] and not tried[u].all()}
                if not open_cells:
                    break
                path = _path(nxt, ok, cur, open_cells)
                for step in path:
                    tried[cur, step] = True
                    cur = int(nxt[cur, step])
                    visited[cur] = True
                actions += path
                a = min(b for b in range(4) if not tried[cur, b])
            else:
                for step in path:
                    tried[cur, step] = True
                    cur = int(nxt[cur, step])
                    visited[cur] = True
                actions += path
                continue
        tried[cur, a] = True
        cur = int(nxt[cur, a])
        visited[cur] = True
        actions.append(a)
    if cur != start and reach[cur, start]:
        back = _path(nxt, ok, cur, {start})
        actions += back
    return actions


def exploration_order(layout: GridLayout, start: int | None = None, doors: bool = True) -> list[int]:
    """Free-cell indices in first-visit order of :func:`exploration_actions`."""
    nxt, _ = layout.transitions(doors)
    cur = int(layout.start_cells[0]) if start is None else int(start)
    order, seen = [cur], {cur}
    for a in exploration_actions(layout, cur, doors):
        cur = int(nxt[cur, a])
        if cur not in seen:
            seen.add(cur)
            order.append(cur)
    return order
