"""Mazes refuse what they cannot honour: every MazeConfig field, start / goal connectivity with the doors
in force, doors that can never be passed, steps without a valid action (and no state change on refusal).

Reachability is recomputed here from the ASCII text by an independent breadth-first search over the
documented door rule (a move out of an arrow cell against its arrow is blocked), not from the package's
transition tables.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from torchrl_ratslam.envs import (
    LAYOUTS,
    BatchedMazeEnv,
    GraphEnv,
    GridLayout,
    LayoutError,
    MazeConfig,
    MazeCore,
    MazeEnv,
    MazeOptionError,
    SensorNoise,
)

SMALL = dict(height=2, width=8, frames_per_step=1)  # cheap renders: the tests look at cells, not pixels

# ---------------------------------------------------------------------------------------------------------
# 1. every MazeConfig field validated

#: one bad value per MazeConfig field: a new field must get a row here (test_every_field_has_a_bad_value)
BAD_VALUE = {
    "layout": "tolmen",  # neither a layout name nor valid ASCII
    "doors": "nope",
    "cell_size": math.nan,
    "frames_per_step": 1.5,
    "render_frames": "first",
    "frame_dt": 0.0,
    "height": True,
    "width": "256",
    "fov_deg": 361.0,
    "max_range": math.inf,
    "step_reward": math.nan,
    "goal_reward": "5",
    "rewarded": "nope",
    "mode": "sometimes",
    "start_cells": [1.5],
    "goal_cells": [[0, 0]],  # a wall
    "max_steps": 0,
    "seed": -1,
    "noise": {"image_std": math.nan},
    "render_cache": 2.0,
}
FIELD_NAMES = [f.name for f in dataclasses.fields(MazeConfig)]


def test_every_field_has_a_bad_value():
    assert sorted(BAD_VALUE) == sorted(FIELD_NAMES), "add a bad value for each new MazeConfig field"


@pytest.mark.parametrize("name", FIELD_NAMES)
def test_one_bad_value_per_field_is_refused_naming_the_field(name):
    kwargs = {"layout": "blodgett", name: BAD_VALUE[name]}
    with pytest.raises(ValueError, match=rf"MazeConfig\.{name}\b"):
        MazeConfig(**kwargs)


def _kind(name: str) -> str:
    return str(next(f.type for f in dataclasses.fields(MazeConfig) if f.name == name))


BOOL_FIELDS = [n for n in FIELD_NAMES if _kind(n) == "bool"]
INT_FIELDS = [n for n in FIELD_NAMES if _kind(n) == "int"]
FLOAT_FIELDS = [n for n in FIELD_NAMES if _kind(n).startswith("float")]


def test_field_kinds_are_found():
    assert BOOL_FIELDS == ["doors", "rewarded"]
    assert set(INT_FIELDS) == {"frames_per_step", "height", "width", "max_steps", "seed", "render_cache"}
    assert set(FLOAT_FIELDS) == {
        "cell_size",
        "frame_dt",
        "fov_deg",
        "max_range",
        "step_reward",
        "goal_reward",
    }


@pytest.mark.parametrize("name", BOOL_FIELDS)
@pytest.mark.parametrize("value", ["nope", "true", "false", 2, 1, 0, 1.0, None, np.True_])
def test_bools_are_strict(name, value):
    # hydra passes typed YAML (true / false are bools already): strings and numbers are refused
    with pytest.raises(ValueError, match=rf"MazeConfig\.{name} = .*(expected a bool|not null)"):
        MazeConfig(layout="blodgett", **{name: value})


@pytest.mark.parametrize("name", INT_FIELDS)
@pytest.mark.parametrize("value", [1.5, 2.0, True, "8", None, math.nan])
def test_ints_are_strict(name, value):
    with pytest.raises(ValueError, match=rf"MazeConfig\.{name} = .*expected (an integer|a value)"):
        MazeConfig(layout="blodgett", **{name: value})


@pytest.mark.parametrize("name", FLOAT_FIELDS)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "1.0", True])
def test_floats_are_finite_numbers(name, value):
    with pytest.raises(ValueError, match=rf"MazeConfig\.{name} = .*expected (a finite number|a number)"):
        MazeConfig(layout="blodgett", **{name: value})


@pytest.mark.parametrize(
    "name, value, words",
    [
        ("max_steps", 0, ">= 1"),
        ("frames_per_step", -3, ">= 1"),
        ("height", 1, ">= 2"),
        ("width", 0, ">= 1"),
        ("cell_size", -1.0, "> 0.0"),
        ("frame_dt", 0, "> 0.0"),
        ("fov_deg", 0.0, "> 0.0 and <= 360.0"),
        ("max_range", 0.0, "> 0.0"),
        ("seed", -1, ">= 0"),
        ("render_cache", -1, ">= 0"),
        ("mode", "time-fixed", "'single_trial', 'time_fixed'"),
        ("mode", None, "'single_trial', 'time_fixed'"),
    ],
)
def test_ranges_and_choices(name, value, words):
    with pytest.raises(ValueError, match=rf"MazeConfig\.{name} = .*{words}"):
        MazeConfig(layout="blodgett", **{name: value})


def test_valid_edge_values_are_kept():
    cfg = MazeConfig(
        layout="blodgett",
        step_reward=0,
        goal_reward=-1.5,
        max_steps=1,
        frames_per_step=np.int64(1),
        height=2,
        width=1,
        fov_deg=360,
        max_range=None,
        render_cache=0,
        noise={"image_std": 2},
    )
    assert cfg.frames_per_step == 1 and type(cfg.frames_per_step) is int
    assert cfg.noise == SensorNoise(image_std=2.0) and cfg.step_reward == 0


@pytest.mark.parametrize(
    "noise, words",
    [
        ({"image_std": True}, r"noise\.image_std = True: expected a number"),
        ({"range_std": -0.1}, r"noise\.range_std = -0\.1: expected a number >= 0"),
        ({"vtrans_std": "0.1"}, r"noise\.vtrans_std = '0\.1'"),
        ({"vrot_std": math.inf}, r"noise\.vrot_std = inf: expected a finite number"),
        ({"image_sd": 1.0}, r"noise: unknown key\(s\) 'image_sd'"),
        (3, r"noise = 3: expected a SensorNoise or a dict"),
        (SensorNoise(image_std=True), r"noise\.image_std = True"),  # SensorNoise itself lets bools by
    ],
)
def test_noise_fields(noise, words):
    with pytest.raises(ValueError, match=rf"MazeConfig\.{words}"):
        MazeConfig(layout="blodgett", noise=noise)


def test_noise_checks_cover_every_sensor_noise_field():
    for f in dataclasses.fields(SensorNoise):
        with pytest.raises(ValueError, match=rf"MazeConfig\.noise\.{f.name} = nan"):
            MazeConfig(layout="blodgett", noise={f.name: math.nan})


@pytest.mark.parametrize(
    "value, words",
    [
        ([], "non-empty list"),
        (5, "non-empty list"),
        ("0", "non-empty list"),
        ({0}, "non-empty list"),
        ({"a": 0}, "non-empty list"),
        ([1.5], r"\[0\] = 1\.5: expected a free-cell index \(an integer\)"),
        (["3"], r"\[0\] = '3'"),
        ([True], r"\[0\] = True"),
        ([0, 20], r"\[1\] = 20: expected a free-cell index in \[0, 20\)"),
        ([-1], r"\[0\] = -1: expected a free-cell index in \[0, 20\)"),
        ([[1, 5, 0]], r"\[0\] = \[1, 5, 0\]: expected a free-cell index \(an integer\) or a \[row, col\]"),
        ([[1.0, 5]], r"\[0\] = \[1\.0, 5\]"),
        ([[0, 0]], r"\(row 0, col 0\) is a wall"),
        ([[99, 1]], r"\(row 99, col 1\) lies outside the \d+ x \d+ grid"),
        ([[1, -1]], r"\(row 1, col -1\) lies outside"),
    ],
)
@pytest.mark.parametrize("name", ["start_cells", "goal_cells"])
def test_cell_lists_are_well_formed(name, value, words):
    with pytest.raises(ValueError, match=rf"MazeConfig\.{name}.*{words}"):
        MazeConfig(layout="blodgett", **{name: value})


def test_layout_values():
    with pytest.raises(ValueError, match=r"MazeConfig\.layout = 5: expected a layout name"):
        MazeConfig(layout=5)
    with pytest.raises(LayoutError, match=r"MazeConfig\.layout = 'tolmen': not a layout name \['blodgett'"):
        MazeConfig(layout="tolmen")
    with pytest.raises(LayoutError, match=r"MazeConfig\.layout = <ASCII layout of 3 lines>: .*ragged"):
        MazeConfig(layout="####\n#S.G#\n####")
    with pytest.raises(LayoutError, match=r"MazeConfig\.layout = .*no goal cell 'G'"):
        MazeConfig(layout="#####\n#S..#\n#####")
    # a layout without 'S' / 'G' is fine when the config names its own cells
    cfg = MazeConfig(layout="#####\n#...#\n#####", start_cells=[0], goal_cells=[2])
    assert cfg.cells().starts.tolist() == [0] and cfg.cells().goals.tolist() == [2]


def test_from_kwargs_and_from_dict_are_strict():
    with pytest.raises(MazeOptionError, match="'rewarded_'"):
        MazeConfig.from_kwargs(rewarded_=True)
    with pytest.raises(MazeOptionError, match="option names must be strings"):
        MazeConfig.from_dict({1: 2})
    with pytest.raises(ValueError, match="expected a mapping"):
        MazeConfig.from_dict([("layout", "blodgett")])
    with pytest.raises(ValueError, match=r"MazeConfig\.rewarded = 'nope'"):
        MazeConfig.from_dict({"layout": "blodgett", "rewarded": "nope"})
    assert MazeConfig.from_dict({"layout": "open_field", "doors": True}).doors is True


_MAKE_MAZE_ENV_KEYS = {"_target_", "backend", "batch_size", "device", "seed"}


ENV_CONFS = sorted((Path(__file__).parents[1] / "torchrl_ratslam" / "conf" / "env").glob("*.yaml"))


@pytest.mark.parametrize("path", ENV_CONFS, ids=lambda p: p.stem)
def test_the_shipped_env_configs_are_valid(path):
    options = {k: v for k, v in yaml.safe_load(path.read_text()).items() if k not in _MAKE_MAZE_ENV_KEYS}
    cfg = MazeConfig.from_dict(options)
    assert cfg.layout == path.stem and cfg.cells().goals.size == 1


def test_a_field_assigned_after_construction_is_checked_by_the_core():
    cfg = MazeConfig(layout="blodgett", **SMALL)
    cfg.step_reward = math.nan
    with pytest.raises(ValueError, match=r"MazeConfig\.step_reward = nan"):
        MazeCore(cfg)
    cfg.step_reward, cfg.goal_cells = -0.05, [0]
    assert MazeCore(cfg).goals.tolist() == [0]  # blodgett without doors: (1, 5) is reachable from S
    with pytest.raises(TypeError, match="expected a MazeConfig"):
        MazeCore({"layout": "blodgett"})


@pytest.mark.parametrize("bad", [True, 0, 1.0, "2", None])
def test_batch_size_is_an_integer_at_least_one(bad):
    with pytest.raises(ValueError, match=r"batch_size = .*expected an integer >= 1"):
        MazeCore(MazeConfig(layout="blodgett", **SMALL), batch_size=bad)
    with pytest.raises(ValueError, match=r"batch_size = .*expected an integer >= 1"):
        BatchedMazeEnv(batch_size=bad, layout="blodgett", **SMALL)


@pytest.mark.parametrize("bad", [True, -1, 1.5, 2.0, "2"])
def test_stream_seeds_are_null_or_integers_at_least_zero(bad):
    with pytest.raises(ValueError, match=r"seed = .*expected null or an integer >= 0"):
        BatchedMazeEnv(batch_size=1, seed=bad, layout="blodgett", **SMALL)
    with pytest.raises(ValueError, match=r"rng_seed = .*expected null or an integer >= 0"):
        MazeCore(MazeConfig(layout="blodgett", **SMALL), rng_seed=bad)


# ---------------------------------------------------------------------------------------------------------
# 2. connectivity with the doors in force, against an independent BFS

#: a ring of 14 cells with two one-way doors, both passed moving right ('>'): the top corridor is
#: one-way eastwards at (1, 3), the bottom one at (3, 4); so the west side cannot be reached from the
#: east side with the doors on (both ways round are barred), but can with them off.
RING = """\
########
#S.>..G#
#.####.#
#...>..#
########"""
_D = {0: (0, 1), 1: (-1, 0), 2: (0, -1), 3: (1, 0)}  # right, up, left, down
_ARROW = {">": 0, "^": 1, "<": 2, "v": 3}


def _grid(text):
    rows = text.split("\n")
    free = [(r, c) for r, row in enumerate(rows) for c, ch in enumerate(row) if ch != "#"]
    return rows, free


def _move(rows, cell, a, doors):
    """Independent statement of the documented door rule: the next cell or None when blocked."""
    r, c = cell
    nr, nc = r + _D[a][0], c + _D[a][1]
    if not (0 <= nr < len(rows) and 0 <= nc < len(rows[0])) or rows[nr][nc] == "#":
        return None
    here = rows[r][c]
    if doors and here in _ARROW and a == (_ARROW[here] + 2) % 4:  # out of an arrow cell against its arrow
        return None
    return (nr, nc)


def _bfs(text, src, doors, terminal=()):
    """Shortest action sequences from ``src`` to every reachable cell ((row, col) keys); ``terminal``
    cells are entered but not left."""
    rows, _ = _grid(text)
    paths, queue = {src: []}, deque([src])
    while queue:
        u = queue.popleft()
        if u in terminal and u != src:
            continue
        for a in range(4):
            v = _move(rows, u, a, doors)
            if v is not None and v not in paths:
                paths[v] = paths[u] + [a]
                queue.append(v)
    return paths


def test_the_ring_is_what_the_comment_says():
    east, west = (1, 6), (1, 1)
    assert west not in _bfs(RING, east, doors=True) and west in _bfs(RING, east, doors=False)
    assert east in _bfs(RING, west, doors=True)
    assert len(_grid(RING)[1]) == 14


@pytest.mark.parametrize("doors", [True, False])
def test_the_env_moves_by_the_same_door_rule(doors):
    core = MazeCore(MazeConfig(layout=RING, doors=doors, **SMALL))
    rows, free = _grid(RING)
    for i, cell in enumerate(free):
        for a in range(4):
            v = _move(rows, cell, a, doors)
            assert core.passable[i, a] == (v is not None)
            assert tuple(core.free_cells[core.next_cell[i, a]]) == (cell if v is None else v)


@pytest.mark.parametrize("doors", [True, False])
def test_every_start_goal_pair_is_accepted_exactly_when_reachable(doors):
    """All 14 x 13 ordered (start, goal) pairs of the ring: the config is accepted iff the independent
    BFS reaches the goal with the doors chosen; a refusal names both cells and the doors setting."""
    _, free = _grid(RING)
    accepted = refused = 0
    for s in free:
        reach = _bfs(RING, s, doors)
        for g in free:
            if g == s:
                continue
            kw = dict(layout=RING, doors=doors, start_cells=[list(s)], goal_cells=[list(g)])
            if g in reach:
                MazeConfig(**kw)
                accepted += 1
            else:
                with pytest.raises(LayoutError) as err:
                    MazeConfig(**kw)
                msg = str(err.value)
                assert f"(row {g[0]}, col {g[1]}) is unreachable from start cell" in msg
                assert f"(row {s[0]}, col {s[1]})" in msg and f"doors={doors}" in msg
                refused += 1
    # hand count: doors off, the ring is connected; doors on, the 6 cells west of the doors, (1, 1)
    # (1, 2) (2, 1) (3, 1) (3, 2) (3, 3), cannot be reached from the 8 others: 8 * 6 pairs refused
    assert accepted + refused == 14 * 13 and refused == (8 * 6 if doors else 0)


def test_a_one_way_door_makes_the_goal_unreachable_only_with_the_doors_on():
    kw = dict(layout=RING, start_cells=[[1, 6]], goal_cells=[[1, 1]])
    with pytest.raises(LayoutError, match=r"goal cell 0 \(row 1, col 1\) is unreachable from start cell 5 "):
        MazeConfig(doors=True, **kw)
    env = MazeEnv(doors=False, **kw, **SMALL)  # doors off: the refused pair is fine and walkable
    env.reset(seed=0)
    for a in _bfs(RING, (1, 6), doors=False)[(1, 1)]:
        _, r, term, *_ = env.step(a)
    assert term and r == pytest.approx(5.0) and env.ground_truth()["true_cell"] == 0


def test_accepted_pairs_are_walkable_in_the_env_with_the_doors_on():
    env = MazeEnv(layout=RING, doors=True, start_cells=[[3, 2]], goal_cells=[[1, 6]], **SMALL)
    env.reset(seed=0)
    path = _bfs(RING, (3, 2), doors=True)[(1, 6)]
    assert path == [0, 0, 0, 0, 1, 1]  # hand count: right 4 along the bottom (door at (3, 4)), up 2
    for a in path:
        _, _, term, _, info = env.step(a)
        assert not info["blocked"]
    assert term and tuple(env.free_cells[info["true_cell"]]) == (1, 6)


def test_default_cells_use_the_doors_chosen():
    text = "#####\n#S<G#\n#####"  # the door bars S -> G
    with pytest.raises(LayoutError, match=r"goal cell 2 \(row 1, col 3\).*start cell 0 \(row 1, col 1\)"):
        MazeConfig(layout=text, doors=True)
    assert MazeConfig(layout=text, doors=False).cells().goals.tolist() == [2]  # was refused before
    for name in LAYOUTS:  # the thesis mazes are connected both ways
        for doors in (True, False):
            MazeConfig(layout=name, doors=doors)


def test_every_start_must_reach_every_goal():
    # blodgett, doors on: the start S (cell 17) reaches every cell, but cell 2 (row 1, col 7) is the
    # door cell in front of the goal: from there only the goal (1, 8) is reachable, not (1, 5)
    with pytest.raises(LayoutError) as err:
        MazeConfig(layout="blodgett", doors=True, mode="time_fixed", start_cells=[17, 2], goal_cells=[0])
    msg = str(err.value)
    assert "goal cell 0 (row 1, col 5) is unreachable from start cell 2 (row 1, col 7)" in msg
    assert "start cell 17" not in msg and msg.endswith("check start_cells, goal_cells, doors, layout")
    MazeConfig(layout="blodgett", doors=False, mode="time_fixed", start_cells=[17, 2], goal_cells=[0])


def test_goals_are_terminal_in_single_trial():
    corridor = "######\n#S.GG#\n######"  # (1, 4) lies behind the goal (1, 3)
    with pytest.raises(LayoutError, match=r"goal cell 3 \(row 1, col 4\).*a goal ends the trial"):
        MazeConfig(layout=corridor, goal_cells=[2, 3])
    cfg = MazeConfig(layout=corridor, goal_cells=[2, 3], mode="time_fixed")  # goals not terminal
    assert cfg.cells().goals.tolist() == [2, 3]
    assert set(_bfs(corridor, (1, 1), doors=False, terminal={(1, 3), (1, 4)})) == {(1, 1), (1, 2), (1, 3)}


def test_starts_that_are_goals_and_repeated_goals_are_refused():
    with pytest.raises(ValueError, match=r"start cell\(s\) 3 \(row 1, col 8\) also goal cell"):
        MazeConfig(layout="blodgett", start_cells=[0, 3])
    with pytest.raises(ValueError, match=r"goal_cells = \[3, \[1, 8\]\]: expected each goal once"):
        MazeConfig(layout="blodgett", goal_cells=[3, [1, 8]])
    cfg = MazeConfig(layout="blodgett", mode="time_fixed", start_cells=[0, 0, 8])  # starts may repeat
    assert cfg.cells().starts.tolist() == [0, 0, 8]


def test_row_col_cells_are_the_row_major_free_cell_index():
    text = LAYOUTS["blodgett"]
    _, free = _grid(text)
    for rc in ((1, 5), (3, 3), free[-1]):
        cfg = MazeConfig(layout="blodgett", start_cells=[list(rc)])
        assert cfg.cells().starts.tolist() == [free.index(tuple(rc))]
    env = MazeEnv(layout="blodgett", start_cells=[[5, 1]], **SMALL)
    assert tuple(env.free_cells[env.reset(seed=0)[1]["true_cell"]]) == (5, 1)


def _core_state(core):
    return (
        core.cell.copy(),
        core.heading.copy(),
        core.steps.copy(),
        core.start_ptr.copy(),
        core.last_blocked.copy(),
        {k: v.copy() for k, v in core.last_obs.items()},
        core.rng.bit_generator.state,
        core.cached_renders,
        core.cfg.rewarded,
    )


def _same(a, b):
    for x, y in zip(a, b, strict=True):
        if isinstance(x, dict):
            assert x.keys() == y.keys()
            if "pixels" in x or "odometry" in x:
                assert all(np.array_equal(x[k], y[k]) for k in x)
            else:
                assert x == y
        elif isinstance(x, np.ndarray):
            assert np.array_equal(x, y)
        else:
            assert x == y


@pytest.mark.parametrize(
    "start, words",
    [
        (3, r"start_cell = 3: cell 3 \(row 1, col 8\) is a goal cell"),
        (1.0, r"start_cell = 1\.0: expected a free-cell index \(an integer\) in \[0, 20\)"),
        (True, r"start_cell = True"),
        (20, r"start_cell = 20"),
        ("2", r"start_cell = '2'"),
    ],
)
def test_reset_start_cell_is_checked_and_changes_nothing(start, words):
    env = MazeEnv(layout="blodgett", noise={"vtrans_std": 0.1}, **SMALL)
    env.reset(seed=3)
    env.step(0)
    before = _core_state(env.core)
    with pytest.raises(ValueError, match=words):
        env.reset(seed=5, options={"start_cell": start})
    _same(before, _core_state(env.core))


def test_reset_start_cell_must_reach_the_goal_with_the_doors_on():
    # ring cells in row-major order: 0 (1, 1) ... 5 (1, 6), 6 (2, 1), 7 (2, 6), 8 (3, 1) ... 13 (3, 6)
    env = MazeEnv(layout=RING, doors=True, start_cells=[[1, 2]], goal_cells=[[1, 1]], **SMALL)
    env.reset(seed=0)
    before = _core_state(env.core)
    with pytest.raises(ValueError, match=r"start_cell = 5: goal cell 0 \(row 1, col 1\) is unreachable"):
        env.reset(options={"start_cell": 5})  # east of both doors
    _same(before, _core_state(env.core))
    assert env.reset(options={"start_cell": 8})[1]["true_cell"] == 8  # (3, 1): up twice to the goal
    with pytest.raises(ValueError, match=r"options = \{'start': 2\}: expected None or a dict"):
        env.reset(options={"start": 2})


# ---------------------------------------------------------------------------------------------------------
# 3. doors that can never be passed


@pytest.mark.parametrize("arrow, back", [(">", (2, 1)), ("^", (3, 2)), ("<", (2, 3)), ("v", (1, 2))])
def test_a_door_whose_entry_edge_is_a_wall_is_refused(arrow, back):
    rows = [list(r) for r in "#####\n#S..#\n#...#\n#..G#\n#####".split("\n")]
    rows[2][2] = arrow
    ok = "\n".join("".join(r) for r in rows)
    GridLayout.parse(ok)  # the cell behind the arrow is free: a usable door
    rows[back[0]][back[1]] = "#"
    bad = "\n".join("".join(r) for r in rows)
    where = rf"\(entered from row {back[0]}, col {back[1]}: a wall\)"
    words = rf"door\(s\) '{re.escape(arrow)}' at \(row 2, col 2\) {where}"
    with pytest.raises(LayoutError, match=words):
        GridLayout.parse(bad)
    with pytest.raises(LayoutError, match=r"MazeConfig\.layout = <ASCII layout of 5 lines>: one-way door"):
        MazeConfig(layout=bad, doors=False)  # refused whatever the doors setting: the layout is wrong


def test_a_door_at_the_edge_of_the_grid_is_refused():
    with pytest.raises(LayoutError, match=r"'>' at \(row 0, col 0\) \(entered from row 0, col -1: outside"):
        GridLayout.parse(">SG")


def test_graph_env_from_layout_uses_its_doors_setting():
    text = "#####\n#S<G#\n#####"
    with pytest.raises(LayoutError, match="unreachable"):
        GraphEnv.from_layout(text)
    env = GraphEnv.from_layout(text, doors=False)
    assert env.shortest_path_lengths()[0].item() == 2
    with pytest.raises(ValueError, match="doors = 'no'"):
        GraphEnv.from_layout("blodgett", doors="no")


# ---------------------------------------------------------------------------------------------------------
# 4. a step without a valid action: a clear error, nothing changes


@pytest.mark.parametrize(
    "actions, words",
    [
        (None, "actions = None: missing"),
        ([1.0, 0.0], "got dtype float64"),
        ([True, False], "got dtype bool"),
        (["0", "1"], "got dtype <U1"),
        ([0, 4], r"actions = \[0, 4\]: expected"),
        ([-1, 0], r"actions = \[-1, 0\]: expected"),
        ([0], r"got shape \(1,\)"),
        ([[0, 1]], r"got shape \(1, 2\)"),
    ],
)
def test_core_step_refuses_bad_actions_and_changes_nothing(actions, words):
    core = MazeCore(MazeConfig(layout="blodgett", noise={"vrot_std": 0.1}, **SMALL), batch_size=2, rng_seed=0)
    core.reset()
    core.step(np.array([0, 1]))
    before = _core_state(core)
    expected = r"integer actions in 0\.\.3 \(0 right, 1 up, 2 left, 3 down\) of shape \(2,\)"
    with pytest.raises(ValueError) as err:
        core.step(actions)
    assert re.search(words, str(err.value)) and re.search(expected, str(err.value)), str(err.value)
    _same(before, _core_state(core))


GYM_BAD = [None, 4, -1, 1.5, 1.0, np.float32(2.0), True, "1", [0, 1], np.array([[0]]), np.array([1.0])]


@pytest.mark.parametrize("action", GYM_BAD, ids=repr)
def test_gym_env_refuses_bad_actions_and_changes_nothing(action):
    env = MazeEnv(layout="blodgett", noise={"image_std": 3.0}, **SMALL)
    ref = MazeEnv(layout="blodgett", noise={"image_std": 3.0}, **SMALL)
    for e in (env, ref):
        e.reset(seed=1)
        e.step(0)
    before = _core_state(env.core)
    with pytest.raises(ValueError, match=r"action.*expected an integer in 0\.\.3 \(0 right, 1 up, 2 left"):
        env.step(action)
    _same(before, _core_state(env.core))
    a, b = env.step(1), ref.step(1)  # the refused call left no trace: the next step matches a clean env
    assert np.array_equal(a[0]["pixels"], b[0]["pixels"]) and a[4]["true_cell"] == b[4]["true_cell"]


def test_gym_env_accepts_integer_scalars():
    env = MazeEnv(layout="blodgett", **SMALL)
    env.reset(seed=0)
    for a in (0, np.int64(2), np.array(0), np.array([2], dtype=np.int32), torch.tensor(0)):
        env.step(a)
    assert env.core.steps.tolist() == [5]


BATCHED_BAD = {
    "missing": (None, "no 'action' entry"),
    "float": (torch.tensor([1.0, 0.0]), "dtype torch.float32"),
    "bool": (torch.tensor([True, False]), "dtype torch.bool"),
    "out of range": (torch.tensor([4, 0]), r"action = \[4, 0\]"),
    "negative": (torch.tensor([0, -1]), r"action = \[0, -1\]"),
    "wrong shape": (torch.tensor([[0, 1, 2], [0, 1, 2]]), r"shape \(2, 3\)"),
    "not one-hot": (torch.tensor([[0, 1, 0, 0], [0, 0, 1, 1]]), "not one-hot"),
    "zero one-hot": (torch.zeros(2, 4, dtype=torch.long), "not one-hot"),
    "float one-hot": (torch.tensor([[0.0, 1, 0, 0], [1, 0, 0, 0]]), "dtype torch.float32"),
}


@pytest.mark.parametrize("case", sorted(BATCHED_BAD))
def test_batched_env_refuses_bad_actions_and_changes_nothing(case):
    action, words = BATCHED_BAD[case]
    env = BatchedMazeEnv(batch_size=2, layout="blodgett", seed=0, noise={"range_std": 0.1}, **SMALL)
    td = env.reset()
    td["action"] = torch.tensor([0, 1])
    bad = env.step(td)["next"].clone()
    before = _core_state(env.core)
    if action is not None:
        bad["action"] = action
    expected = r"expected integer actions in \[0, 4\) of shape \(2,\) or one-hot of shape \(2, 4\)"
    with pytest.raises(ValueError, match=rf"BatchedMazeEnv\.step: .*{words}.*{expected}"):
        env.step(bad)
    _same(before, _core_state(env.core))


def test_batched_env_accepts_categorical_and_one_hot():
    env = BatchedMazeEnv(batch_size=2, layout="blodgett", **SMALL)
    td = env.reset()
    for a in (torch.tensor([0, 1]), torch.tensor([[2], [3]]), torch.tensor([[1, 0, 0, 0], [0, 0, 0, 1]])):
        td["action"] = a
        td = env.step(td)["next"].clone()
    # from the start (7, 1): stream 0 right, left, right -> (7, 2); stream 1 up (wall), down (wall),
    # down (wall) -> stays at (7, 1)
    assert [tuple(env.free_cells[c]) for c in env.core.cell] == [(7, 2), (7, 1)]
    assert env.core.steps.tolist() == [3, 3]


GRAPH_BAD = {
    "missing": (None, "no 'action' entry"),
    "float": (torch.tensor(1.5), "dtype torch.float32"),
    "integral float": (torch.tensor(1.0), "dtype torch.float32"),
    "bool": (torch.tensor(True), "dtype torch.bool"),
    "out of range": (torch.tensor(4), "action = 4"),
    "wrong shape": (torch.tensor([0, 1]), r"shape \(2,\)"),
    "not one-hot": (torch.tensor([1, 1, 0, 0]), "not one-hot"),
}


@pytest.mark.parametrize("case", sorted(GRAPH_BAD))
def test_graph_env_refuses_bad_actions_and_changes_nothing(case):
    action, words = GRAPH_BAD[case]
    env = GraphEnv.open_field(3, 3, goal=8, start=[0, 1], seed=2)
    td = env.reset()
    td["action"] = torch.tensor(3)
    env.step(td)

    def state():
        tensors = (env._pos, env._steps, env._tried, env._visited)
        return [t.clone() for t in tensors], [r.bit_generator.state for r in env._rngs]

    before = state()
    bad = td.clone()
    bad.pop("next", None)
    if action is None:
        bad.pop("action")
    else:
        bad["action"] = action
    with pytest.raises(ValueError, match=rf"GraphEnv\.step: .*{words}.*expected integer actions in \[0, 4\)"):
        env.step(bad)
    after = state()
    assert all(torch.equal(x, y) for x, y in zip(before[0], after[0], strict=True))
    assert before[1] == after[1]


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(max_steps=1.5), r"max_steps = 1\.5"),
        (dict(max_steps=True), r"max_steps = True"),
        (dict(goal_reward=math.nan), r"goal_reward = nan: expected a finite number"),
        (dict(step_reward="0"), r"step_reward = '0'"),
        (dict(one_hot_actions="no"), r"one_hot_actions = 'no': expected a bool"),
        (dict(seed=-1), r"seed = -1"),
        (dict(seed=1.5), r"seed = 1\.5"),
        (dict(goal=1.5), r"goal = 1\.5: expected a node index"),
        (dict(goal=[1.0]), r"goal: expected node indices \(integers\)"),
        (dict(goal=True), r"goal"),
        (dict(start=["0"]), r"start: expected node indices"),
    ],
)
def test_graph_env_arguments_are_strict(kwargs, words):
    kw = dict(goal=3, start=0) | kwargs
    with pytest.raises(ValueError, match=words):
        GraphEnv.open_field(2, 2, **kw)


def test_graph_env_transitions_and_sizes_are_integers():
    with pytest.raises(ValueError, match="integer next nodes, got dtype float64"):
        GraphEnv([[1.5, 0.0], [1.0, 1.0]], goal=1, start=0)
    with pytest.raises(ValueError, match="height/width"):
        GraphEnv.open_field(2.5, 2)


def test_set_rewarded_is_strict():
    env = MazeEnv(layout="blodgett", **SMALL)
    for bad in ("false", 0, None, np.False_):
        with pytest.raises(ValueError, match="set_rewarded: rewarded = .*expected a bool"):
            env.set_rewarded(bad)
    assert env.config.rewarded is True
    env.set_rewarded(False)
    assert env.config.rewarded is False


def test_gym_reset_seed_is_checked():
    env = MazeEnv(layout="blodgett", **SMALL)
    env.reset(seed=0)
    before = _core_state(env.core)
    for bad in (1.5, -1, True, "0"):
        with pytest.raises(ValueError, match=r"seed = .*expected null or an integer >= 0"):
            env.reset(seed=bad)
    _same(before, _core_state(env.core))


def test_batched_set_seed_is_checked():
    env = BatchedMazeEnv(batch_size=1, layout="blodgett", **SMALL)
    with pytest.raises(ValueError, match=r"seed = 1\.5: expected null or an integer >= 0"):
        env.set_seed(1.5)
    env.set_seed(3)
