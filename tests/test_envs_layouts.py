"""Layouts, doors and the exploration tour (checked against hand-worked mazes and graph facts)."""

import numpy as np
import pytest

from torchrl_ratslam.envs import (
    BLODGETT_LAYOUT,
    OPEN_FIELD_LAYOUT,
    TOLMAN_LAYOUT,
    GridLayout,
    LayoutError,
    exploration_actions,
    exploration_order,
)


def test_builtin_sizes_and_goal_states():
    tol = GridLayout.parse(TOLMAN_LAYOUT)
    blo = GridLayout.parse(BLODGETT_LAYOUT)
    assert tol.num_free_cells == 43 and blo.num_free_cells == 20
    # thesis: goal is state 42 (Tolman) / 19 (Blodgett) in the mapping order
    assert exploration_order(tol).index(int(tol.goal_cells[0])) == 42
    assert exploration_order(blo).index(int(blo.goal_cells[0])) == 19
    # 14 / 6 one-way doors minus the Tolman goal cell (the last connector is the goal)
    assert (tol.door_dir >= 0).sum() == 13 and (blo.door_dir >= 0).sum() == 6
    assert GridLayout.parse(OPEN_FIELD_LAYOUT).num_free_cells == 49


def test_row_major_cell_order_and_lookup():
    lay = GridLayout.parse("#####\n#.G.#\n#S#.#\n#####")
    assert lay.free_cells.tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 3]]
    assert lay.start_cells.tolist() == [3] and lay.goal_cells.tolist() == [1]
    assert lay.cell_index_grid()[2, 3] == 4 and lay.cell_index_grid()[2, 2] == -1


@pytest.mark.parametrize(
    "text, words",
    [
        ("####\n#S.G#\n####", "ragged"),
        ("#####\n#S.X#\n#####", "unknown character 'X'"),
        ("#####\n#..G#\n#####", "no start"),
        ("######\n#S#.G#\n######", "unreachable"),
        ("#######\n#S.<.G#\n#######", "unreachable"),  # door against the way to the goal
    ],
)
def test_malformed_layouts(text, words):
    with pytest.raises(LayoutError, match=words):
        GridLayout.parse(text)
    assert issubclass(LayoutError, ValueError)


def test_one_way_door_semantics():
    # cells: S=0, door cell '>'=1, 2, G=3; door on the edge between 0 and 1, passable rightwards only
    lay = GridLayout.parse("######\n#S>.G#\n######")
    nxt, ok = lay.transitions(doors=True)
    assert ok[0, 0] and nxt[0, 0] == 1  # through the door
    assert not ok[1, 2] and nxt[1, 2] == 1  # back through the door: blocked, stays
    assert ok[2, 2] and nxt[2, 2] == 1  # entering the door cell from the far side is fine
    _, ok_off = lay.transitions(doors=False)
    assert ok_off[1, 2]


def _simulate(lay, actions, doors):
    nxt, ok = lay.transitions(doors)
    cur = int(lay.start_cells[0])
    visited, pairs = {cur}, set()
    for a in actions:
        assert ok[cur, a], "exploration tour must never bump into a wall"
        pairs.add((cur, a))
        cur = int(nxt[cur, a])
        visited.add(cur)
    return cur, visited, pairs, ok


@pytest.mark.parametrize("text", [TOLMAN_LAYOUT, BLODGETT_LAYOUT, OPEN_FIELD_LAYOUT])
def test_exploration_covers_everything_and_returns(text):
    lay = GridLayout.parse(text)
    acts = exploration_actions(lay, doors=False)
    end, visited, pairs, ok = _simulate(lay, acts, doors=False)
    assert end == lay.start_cells[0]
    assert len(visited) == lay.num_free_cells
    assert pairs == {(int(c), int(a)) for c, a in zip(*np.nonzero(ok))}
    if text != OPEN_FIELD_LAYOUT:  # tree mazes: every corridor walked exactly twice
        assert len(acts) == 2 * (lay.num_free_cells - 1)


def test_exploration_with_doors_visits_all_cells():
    lay = GridLayout.parse(TOLMAN_LAYOUT)
    acts = exploration_actions(lay, doors=True)
    _, visited, pairs, ok = _simulate(lay, acts, doors=True)
    assert len(visited) == 43
    assert pairs == {(int(c), int(a)) for c, a in zip(*np.nonzero(ok))}
