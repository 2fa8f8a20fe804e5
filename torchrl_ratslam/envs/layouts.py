"""ASCII maze layouts: parsing, validation and the built-in thesis mazes.

Characters
----------
``#`` wall, ``.`` free cell, ``S`` start (free), ``G`` goal (free), ``>`` ``^`` ``<`` ``v`` free cell with a
one-way door on its *back* edge: the door is passed moving in the arrow's direction (into the arrow cell);
the move out of the arrow cell against the arrow is blocked. Row 0 is the top of the maze (largest y).
Cells outside the text are walls. A door whose back (entry) edge is a wall could never be passed and is
refused; every start must reach every goal with the doors in force (:meth:`GridLayout.unreachable`).

Example::

    >>> lay = GridLayout.parse('''
    ... #####
    ... #S.G#
    ... #####''')
    >>> lay.free_cells.tolist(), lay.start_cells.tolist(), lay.goal_cells.tolist()
    ([[1, 1], [1, 2], [1, 3]], [0], [2])
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ACTION_DELTAS",
    "BLODGETT_LAYOUT",
    "GridLayout",
    "LAYOUTS",
    "LayoutError",
    "OPEN_FIELD_LAYOUT",
    "TOLMAN_LAYOUT",
]

#: (d_row, d_col) of actions 0 right, 1 up, 2 left, 3 down.
ACTION_DELTAS = np.array([[0, 1], [-1, 0], [0, -1], [1, 0]], dtype=np.int64)
_ARROWS = {">": 0, "^": 1, "<": 2, "v": 3}
_KNOWN = set("#.SG") | set(_ARROWS)


class LayoutError(ValueError):
    """A maze layout is malformed (ragged rows, unknown characters, no start, unreachable goal...)."""


def _staircase(n_units: int, goal_after: int | None = None) -> str:
    """Build the thesis-style T-maze: a start cell then ``n_units`` T-units (junction, one-cell dead end,
    one connector cell with a one-way door), as a staircase going up and to the right.

    With ``goal_after = k`` the maze stops after unit k and the goal is the next junction position.
    """
    deltas = [(0, 1), (-1, 0), (0, -1), (1, 0)]
    cells: dict[tuple[int, int], str] = {(0, 0): "S"}
    d, pos = 0, (0, 0)
    junction = (pos[0] + deltas[d][0], pos[1] + deltas[d][1])
    last_units = n_units if goal_after is None else goal_after
    turn = 1
    for unit in range(last_units):
        cells[junction] = "."
        cont, dead = (d + turn) % 4, (d - turn) % 4
        cells[(junction[0] + deltas[dead][0], junction[1] + deltas[dead][1])] = "."
        conn = (junction[0] + deltas[cont][0], junction[1] + deltas[cont][1])
        cells[conn] = ">^<v"[cont]
        nxt = (conn[0] + deltas[cont][0], conn[1] + deltas[cont][1])
        if unit == last_units - 1:
            if goal_after is None:
                cells[conn] = "G"
            else:
                cells[nxt] = "G"
        junction, d, turn = nxt, cont, -turn
    rows = [r for r, _ in cells]
    cols = [c for _, c in cells]
    r0, c0 = min(rows) - 1, min(cols) - 1
    h, w = max(rows) - r0 + 2, max(cols) - c0 + 2
    grid = [["#"] * w for _ in range(h)]
    for (r, c), ch in cells.items():
        grid[r - r0][c - c0] = ch
    return "\n".join("".join(row) for row in grid)


#: Tolman & Honzik's 14-unit T-maze: 43 free cells, goal at the end (state 42 in exploration order).
TOLMAN_LAYOUT = _staircase(14)
#: Blodgett's 6-unit maze: the first six units of the same maze, goal right after unit 6 (20 cells, state 19).
BLODGETT_LAYOUT = _staircase(14, goal_after=6)
#: A 7 x 7 open field, start bottom-left, goal top-right.
OPEN_FIELD_LAYOUT = """\
#########
#......G#
#.......#
#.......#
#.......#
#.......#
#.......#
#S......#
#########"""

LAYOUTS = {"tolman": TOLMAN_LAYOUT, "blodgett": BLODGETT_LAYOUT, "open_field": OPEN_FIELD_LAYOUT}


@dataclass(frozen=True)
class GridLayout:
    """A parsed, validated grid maze.

    Attributes:
        text: the ASCII source.
        wall: (R, C) bool, True where a wall cell is.
        free_cells: (n, 2) int64 (row, col) of free cells in row-major order (the cell index order).
        start_cells: (k,) int64 indices into ``free_cells`` of 'S' cells, in row-major order.
        goal_cells: (g,) int64 indices of 'G' cells.
        door_dir: (n,) int64 per free cell: the arrow direction (0..3) of a one-way door on its back edge,
            or -1 when the cell has no door.

    Example::

        >>> lay = GridLayout.parse(TOLMAN_LAYOUT)
        >>> lay.num_free_cells, len(lay.goal_cells)
        (43, 1)
    """

    text: str
    wall: np.ndarray
    free_cells: np.ndarray
    start_cells: np.ndarray
    goal_cells: np.ndarray
    door_dir: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.wall.shape

    @property
    def num_free_cells(self) -> int:
        return int(self.free_cells.shape[0])

    @staticmethod
    def parse(
        text: str, require_goal: bool = True, *, require_start: bool = True, doors: bool | None = True
    ) -> GridLayout:
        """Parse and validate an ASCII layout; raises :class:`LayoutError` naming the problem.

        ``doors``: the door setting under which every 'S' cell must reach every 'G' cell (True: the
        one-way doors in force); ``None`` skips that check (for callers that check their own start and
        goal cells, as ``MazeConfig`` does). ``require_start`` / ``require_goal``: an 'S' / 'G' cell must
        exist.

        Example:
            >>> text = "#####\\n#S<G#\\n#####"  # the door '<' is passed leftwards only
            >>> GridLayout.parse(text, doors=False).num_free_cells
            3
            >>> try:
            ...     GridLayout.parse(text)
            ... except LayoutError as e:
            ...     print(e)  # doctest: +NORMALIZE_WHITESPACE
            goal cell 2 (row 1, col 3) is unreachable from start cell 0 (row 1, col 1) with doors=True
            (the one-way doors in force)
        """
        if not isinstance(text, str):
            raise LayoutError(f"layout must be a str, got {type(text).__name__}")
        lines = [ln.rstrip("\r") for ln in text.strip("\n").split("\n")]
        lines = [ln for ln in lines if ln.strip() != ""]
        if not lines:
            raise LayoutError("layout is empty")
        widths = {len(ln) for ln in lines}
        if len(widths) != 1:
            raise LayoutError(
                f"layout has ragged rows: row lengths {sorted(widths)} (all rows must be equal)"
            )
        for r, ln in enumerate(lines):
            for c, ch in enumerate(ln):
                if ch not in _KNOWN:
                    raise LayoutError(
                        f"layout has unknown character {ch!r} at row {r}, col {c}; "
                        f"allowed: '#', '.', 'S', 'G', '>', '^', '<', 'v'"
                    )
        arr = np.array([list(ln) for ln in lines])
        wall = arr == "#"
        free = np.argwhere(~wall).astype(np.int64)
        chars = arr[~wall]
        start = np.flatnonzero(chars == "S").astype(np.int64)
        goal = np.flatnonzero(chars == "G").astype(np.int64)
        door = np.full(len(free), -1, dtype=np.int64)
        for ch, a in _ARROWS.items():
            door[chars == ch] = a
        if require_start and len(start) == 0:
            raise LayoutError("layout has no start cell 'S'")
        if require_goal and len(goal) == 0:
            raise LayoutError("layout has no goal cell 'G'")
        lay = GridLayout(
            text=text, wall=wall, free_cells=free, start_cells=start, goal_cells=goal, door_dir=door
        )
        lay._check_doors()
        if doors is not None:
            lay.check_connected(start, goal, doors=doors)
        return lay

    def _check_doors(self) -> None:
        """Refuse doors that can never be passed: the cell behind the arrow (the entry edge) is a wall."""
        r_max, c_max = self.wall.shape
        bad = []
        for i in np.flatnonzero(self.door_dir >= 0):
            d = int(self.door_dir[i])
            r, c = (int(v) for v in self.free_cells[i])
            br, bc = r - int(ACTION_DELTAS[d, 0]), c - int(ACTION_DELTAS[d, 1])
            inside = 0 <= br < r_max and 0 <= bc < c_max
            if not inside or self.wall[br, bc]:
                what = "a wall" if inside else "outside the grid"
                bad.append(f"'{'>^<v'[d]}' at (row {r}, col {c}) (entered from row {br}, col {bc}: {what})")
        if bad:
            raise LayoutError(
                f"one-way door(s) {', '.join(bad)} can never be passed: a door is passed moving in its "
                "arrow's direction, from the free cell behind the arrow"
            )

    def cell_text(self, cell: int) -> str:
        """``"<index> (row r, col c)"``: how error messages name a free cell."""
        r, c = (int(v) for v in self.free_cells[int(cell)])
        return f"{int(cell)} (row {r}, col {c})"

    def unreachable(
        self, starts, goals, doors: bool = True, goals_terminal: bool = False
    ) -> list[tuple[int, int]]:
        """``(start, goal)`` pairs of free-cell indices where ``goal`` cannot be reached from ``start``
        (breadth-first search over the moves :meth:`transitions` allows with ``doors``). With
        ``goals_terminal`` a goal ends the walk (a trial ends there), so paths through another goal do
        not count.

        Example:
            >>> lay = GridLayout.parse("######\\n#S.GG#\\n######")
            >>> lay.unreachable([0], [2, 3]), lay.unreachable([0], [2, 3], goals_terminal=True)
            ([], [(0, 3)])
        """
        goals = [int(g) for g in goals]
        stop = goals if goals_terminal else None
        out = []
        for s in dict.fromkeys(int(v) for v in starts):
            seen = self.reachable_from(s, doors, stop=stop)
            out += [(s, g) for g in goals if not seen[g]]
        return out

    def check_connected(self, starts, goals, doors: bool = True, goals_terminal: bool = False) -> None:
        """Raise :class:`LayoutError` naming the cells when a goal is unreachable from a start (see
        :meth:`unreachable`)."""
        pairs = self.unreachable(starts, goals, doors, goals_terminal)
        if not pairs:
            return
        shown = "; ".join(
            f"goal cell {self.cell_text(g)} is unreachable from start cell {self.cell_text(s)}"
            for s, g in pairs[:5]
        )
        more = f" (and {len(pairs) - 5} more pairs)" if len(pairs) > 5 else ""
        how = "the one-way doors in force" if doors else "the doors off"
        terminal = (
            "; a goal ends the trial, so paths through another goal do not count"
            if goals_terminal and len(set(int(g) for g in goals)) > 1
            else ""
        )
        raise LayoutError(f"{shown}{more} with doors={bool(doors)} ({how}{terminal})")

    def cell_index_grid(self) -> np.ndarray:
        """(R, C) int64: index into ``free_cells`` per grid cell, -1 on walls."""
        idx = np.full(self.wall.shape, -1, dtype=np.int64)
        idx[self.free_cells[:, 0], self.free_cells[:, 1]] = np.arange(self.num_free_cells)
        return idx

    def transitions(self, doors: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Return ``next_cell: (n, 4)`` int64 (self on blocked moves) and ``passable: (n, 4)`` bool."""
        grid = self.cell_index_grid()
        r, c = self.free_cells[:, 0:1], self.free_cells[:, 1:2]
        nr, nc = r + ACTION_DELTAS[None, :, 0], c + ACTION_DELTAS[None, :, 1]
        inside = (nr >= 0) & (nr < grid.shape[0]) & (nc >= 0) & (nc < grid.shape[1])
        target = np.where(
            inside, grid[np.clip(nr, 0, grid.shape[0] - 1), np.clip(nc, 0, grid.shape[1] - 1)], -1
        )
        passable = target >= 0
        if doors:
            acts = np.arange(4)[None, :]
            # leaving an arrow cell against its arrow is blocked
            passable &= ~((self.door_dir[:, None] >= 0) & (acts == (self.door_dir[:, None] + 2) % 4))
        nxt = np.where(passable, target, np.arange(self.num_free_cells)[:, None])
        return nxt.astype(np.int64), passable

    def reachable_from(self, cell: int, doors: bool = True, stop=None) -> np.ndarray:
        """(n,) bool: cells reachable from ``cell`` (breadth-first search over passable moves); the
        walk enters but does not leave the cells in ``stop`` (terminal cells; ``cell`` itself excepted)."""
        nxt, ok = self.transitions(doors)
        halt = np.zeros(self.num_free_cells, dtype=bool)
        if stop is not None:
            halt[np.asarray(list(stop), dtype=np.int64)] = True
        seen = np.zeros(self.num_free_cells, dtype=bool)
        seen[cell] = True
        queue = deque([cell])
        while queue:
            u = queue.popleft()
            if halt[u] and u != cell:
                continue
            for a in range(4):
                v = int(nxt[u, a])
                if ok[u, a] and not seen[v]:
                    seen[v] = True
                    queue.append(v)
        return seen
