"""RatSLAMTransform refuses bad input before any state changes; MaxNodesExceeded leaves the map as it was.

Every test replays one recorded maze script (the base env's reset and its steps, F = 8 frames) through
the transform's hooks, so that a refused step can be compared with a twin transform that never saw it:
the state (every tensor of RatSLAM's and the graph's state containers, the current nodes and the last
outputs) must be ``torch.equal`` to before, and the next good step must give exactly what it gives
without the refused one.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_ratslam.envs import BatchedMazeEnv
from torchrl_ratslam.transforms import MaxNodesExceeded, RatSLAMTransform

torch.set_num_threads(1)

B, F, GOOD = 2, 8, 3  # streams, frames per step, good steps before the bad one


def _record(steps: int, batch: int = B) -> tuple[TensorDict, list[tuple[TensorDict, TensorDict]]]:
    """The blodgett maze's reset and ``steps`` exploration moves (new cells), as (action, next) pairs."""
    base = BatchedMazeEnv(batch_size=batch, layout="blodgett", frames_per_step=F, seed=0)
    acts = torch.as_tensor(base.exploration_actions(), dtype=torch.long)[:steps]
    td = base.reset()
    reset = td.clone()
    pairs = []
    for a in acts:
        action = TensorDict({"action": a.repeat(batch)}, batch_size=(batch,))
        nxt = base.step(td.clone().update(action))["next"]
        pairs.append((action, nxt.clone()))
        td = nxt
    return reset, pairs


@pytest.fixture(scope="module")
def script():
    return _record(GOOD + 2)


def _replay(script, steps: int, **kw) -> RatSLAMTransform:
    reset, pairs = script
    t = RatSLAMTransform("maze", **kw)
    t._reset(None, reset.clone())
    for action, nxt in pairs[:steps]:
        t._step(action.clone(), nxt.clone())
    return t


def _state(t: RatSLAMTransform) -> dict[str, torch.Tensor]:
    """Every tensor the transform holds: the raw state containers (unsaved fields and capacities too),
    the saved state_dict() and the graph / node / last outputs."""
    out = {}
    for prefix, st in t.slam._states().items():
        out.update({f"raw.{prefix}.{k}": v.clone() for k, v in st.tensors.items()})
    out.update({f"slam.{k}": v.clone() for k, v in t.slam.state_dict().items()})
    out.update({f"graph.{k}": v.clone() for k, v in t.graph.state.tensors.items()})
    extra = t.get_extra_state()["extra"]
    out.update({k: v.clone() for k, v in extra.items()})
    return out


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape and a[k].dtype == b[k].dtype, k
        assert torch.equal(a[k], b[k]), k


def _outputs(td: TensorDict) -> dict[str, torch.Tensor]:
    keys = ("node", "num_nodes", "known_action_mask", "possible_action_mask", "action_mask", "node_pose")
    return {k: td[k].clone() for k in keys}


@pytest.fixture(scope="module")
def reference(script):
    """The state after ``GOOD`` steps, and the outputs and state after one more good step."""
    t = _replay(script, GOOD)
    before = _state(t)
    action, nxt = script[1][GOOD]
    out = _outputs(t._step(action.clone(), nxt.clone()))
    return before, out, _state(t)


def _float_pixels(nxt: TensorDict) -> torch.Tensor:
    return nxt["pixels"].float() / 255.0


# ------------------------------------------------------------------------------ bad values in one frame
def _px_value(v):
    def edit(action, nxt, f):
        px = _float_pixels(nxt)
        px[:, f, 10, 20] = v
        nxt.set("pixels", px)

    return edit


def _odo_value(col, v):
    def edit(action, nxt, f):
        odo = nxt["odometry"].clone()
        odo[:, f, col] = v
        nxt.set("odometry", odo)

    return edit


def _dt_value(v):
    def edit(action, nxt, f):
        dt = nxt["dt"].clone()
        dt[1, f] = v
        nxt.set("dt", dt)

    return edit


FRAME_CASES = {
    "pixels-nan": (_px_value(math.nan), "pixels"),
    "pixels-inf": (_px_value(math.inf), "pixels"),
    "pixels-above-1": (_px_value(1.5), "pixels"),
    "pixels-negative": (_px_value(-0.25), "pixels"),
    "odometry-vtrans-nan": (_odo_value(0, math.nan), "odometry"),
    "odometry-vrot-inf": (_odo_value(1, math.inf), "odometry"),
    "odometry-vtrans-minus-inf": (_odo_value(0, -math.inf), "odometry"),
    "dt-negative": (_dt_value(-0.1), "dt"),
    "dt-nan": (_dt_value(math.nan), "dt"),
    "dt-inf": (_dt_value(math.inf), "dt"),
}


@pytest.mark.parametrize("frame", [0, F - 1])
@pytest.mark.parametrize("case", sorted(FRAME_CASES))
def test_bad_value_in_any_frame_is_refused_and_changes_nothing(script, reference, case, frame):
    before, ref_out, ref_after = reference
    edit, key = FRAME_CASES[case]
    t = _replay(script, GOOD)
    _assert_same(_state(t), before)
    action, nxt = script[1][GOOD]
    bad = nxt.clone()
    edit(action, bad, frame)
    with pytest.raises(ValueError, match=rf"^{key}: .*{key}_key\)"):
        t._step(action.clone(), bad)
    _assert_same(_state(t), before)
    out = _outputs(t._step(action.clone(), nxt.clone()))  # the good step, as if the bad one never came
    _assert_same(out, ref_out)
    _assert_same(_state(t), ref_after)


@pytest.mark.parametrize("frame", [0, F - 1])
def test_view_frames_all_maps_nothing_before_a_bad_frame(script, frame):
    """With view_frames="all" every frame is a full RatSLAM step: a NaN in any frame is refused before
    the first one is mapped."""
    t = _replay(script, GOOD, view_frames="all")
    twin = _replay(script, GOOD, view_frames="all")
    before = _state(t)
    action, nxt = script[1][GOOD]
    bad = nxt.clone()
    _px_value(math.nan)(action, bad, frame)
    with pytest.raises(ValueError, match=rf"^pixels: frame {frame} of stream 0 contains NaN"):
        t._step(action.clone(), bad)
    _assert_same(_state(t), before)
    _assert_same(_outputs(t._step(action.clone(), nxt.clone())), _outputs(twin._step(action, nxt.clone())))
    _assert_same(_state(t), _state(twin))


# ------------------------------------------------------------------------------ other bad inputs
def _replace(key, make):
    def edit(action, nxt, f):
        nxt.set(key, make(nxt))

    return edit


def _action(make):
    def edit(action, nxt, f):
        action.set("action", make(action["action"]))

    return edit


def _one_hot(rows):
    return _action(lambda a: torch.tensor(rows))


CASES = {
    # pixels: dtype, shape, frame size
    "pixels-float16": (_replace("pixels", lambda n: _float_pixels(n).half()), ValueError, "pixels: dtype"),
    "pixels-bfloat16": (
        _replace("pixels", lambda n: _float_pixels(n).bfloat16()),
        ValueError,
        "pixels: dtype",
    ),
    "pixels-int32": (_replace("pixels", lambda n: n["pixels"].int()), ValueError, "pixels: dtype"),
    "pixels-bool": (_replace("pixels", lambda n: n["pixels"] > 0), ValueError, "pixels: dtype"),
    "pixels-0-frames": (_replace("pixels", lambda n: n["pixels"][:, :0]), ValueError, "pixels: shape"),
    "pixels-2-channels": (
        _replace("pixels", lambda n: n["pixels"][..., None].expand(-1, -1, -1, -1, 2).clone()),
        ValueError,
        "pixels: shape",
    ),
    "pixels-narrower": (
        _replace("pixels", lambda n: n["pixels"][..., :-1].clone()),
        ValueError,
        "pixels: frame shape",
    ),
    "pixels-rgb-after-grey": (
        _replace("pixels", lambda n: n["pixels"][..., None].expand(-1, -1, -1, -1, 3).clone()),
        ValueError,
        r"pixels: shape \(2, 8, 64, 256, 3\) for batch \(2,\), expected \(\*\(2,\), F, H, W\) \(layout 'FHW'",
    ),
    "pixels-0-to-255-floats": (
        _replace("pixels", lambda n: n["pixels"].float()),
        ValueError,
        "pixels: float images",
    ),
    "pixels-missing": (lambda a, n, f: n.del_("pixels"), KeyError, "pixels_key"),
    # odometry / dt: shape and dtype
    "odometry-7-frames": (
        _replace("odometry", lambda n: n["odometry"][:, :7]),
        ValueError,
        "odometry: shape",
    ),
    "odometry-3-columns": (
        _replace("odometry", lambda n: torch.zeros(B, F, 3)),
        ValueError,
        "odometry: shape",
    ),
    "odometry-flat": (
        _replace("odometry", lambda n: n["odometry"].reshape(B, 2 * F)),
        ValueError,
        "odometry: shape",
    ),
    "odometry-bool": (_replace("odometry", lambda n: n["odometry"] > 0), ValueError, "odometry: dtype"),
    "dt-7-frames": (_replace("dt", lambda n: n["dt"][:, :7]), ValueError, "dt: shape"),
    "dt-per-frame-column": (_replace("dt", lambda n: n["dt"][..., None]), ValueError, "dt: shape"),
    "dt-bool": (_replace("dt", lambda n: n["dt"] > 0), ValueError, "dt: dtype"),
    # ranges
    "ranges-nan": (
        _replace("ranges", lambda n: n["ranges"].index_fill(1, torch.tensor([2]), math.nan)),
        ValueError,
        "ranges: stream 0, action 2",
    ),
    "ranges-negative": (
        _replace("ranges", lambda n: n["ranges"] - 100.0),
        ValueError,
        "ranges: stream 0, action 0",
    ),
    "ranges-minus-inf": (
        _replace("ranges", lambda n: torch.full((B, 4), -math.inf)),
        ValueError,
        "ranges: stream 0",
    ),
    "ranges-3-actions": (_replace("ranges", lambda n: n["ranges"][:, :3]), ValueError, "ranges: shape"),
    "ranges-bool": (_replace("ranges", lambda n: n["ranges"] > 1), ValueError, "ranges: dtype"),
    # env mask
    "env-mask-float": (_replace("action_mask", lambda n: torch.ones(B, 4)), ValueError, "action_mask: dtype"),
    "env-mask-int": (
        _replace("action_mask", lambda n: torch.ones(B, 4, dtype=torch.long)),
        ValueError,
        "action_mask: dtype",
    ),
    "env-mask-3-actions": (
        _replace("action_mask", lambda n: torch.ones(B, 3, dtype=torch.bool)),
        ValueError,
        "action_mask: shape",
    ),
    "env-mask-extra-axis": (
        _replace("action_mask", lambda n: torch.ones(B, 4, 1, dtype=torch.bool)),
        ValueError,
        "action_mask: shape",
    ),
    # action
    "action-4": (
        _action(lambda a: torch.full_like(a, 4)),
        ValueError,
        r"action: stream 0 has action 4, expected an index in \[0, 4\)",
    ),
    "action-minus-1": (
        _action(lambda a: torch.tensor([0, -1])),
        ValueError,
        "action: stream 1 has action -1",
    ),
    "action-float-1.5": (
        _action(lambda a: torch.tensor([1.5, 0.0])),
        ValueError,
        "action: stream 0 has action 1.5, expected a whole number",
    ),
    "action-float-nan": (
        _action(lambda a: torch.tensor([0.0, math.nan])),
        ValueError,
        "action: stream 1 has action nan",
    ),
    "action-bool": (_action(lambda a: torch.tensor([True, False])), ValueError, "action: dtype torch.bool"),
    "action-one-hot-no-one": (
        _one_hot([[0, 0, 0, 0], [1, 0, 0, 0]]),
        ValueError,
        "action: one-hot action of stream 0 has 0 ones",
    ),
    "action-one-hot-two-ones": (
        _one_hot([[1, 0, 0, 0], [0, 1, 1, 0]]),
        ValueError,
        "action: one-hot action of stream 1 has 2 ones",
    ),
    "action-one-hot-entry-2": (
        _one_hot([[2, 0, 0, 0], [1, 0, 0, 0]]),
        ValueError,
        "action: one-hot action of stream 0 has entry 2",
    ),
    "action-one-hot-float-half": (_one_hot([[0.5, 0.5, 0, 0], [1.0, 0, 0, 0]]), ValueError, "entry 0.5"),
    "action-one-hot-bool-two": (
        _one_hot([[True, True, False, False], [True, False, False, False]]),
        ValueError,
        "has 2 ones",
    ),
    "action-3-columns": (_action(lambda a: torch.zeros(B, 3, dtype=torch.long)), ValueError, "action: shape"),
    "action-missing": (lambda a, n, f: a.del_("action"), KeyError, "action_key"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_refused_naming_the_key_and_changes_nothing(script, reference, case):
    before, ref_out, ref_after = reference
    edit, exc, match = CASES[case]
    t = _replay(script, GOOD)
    action, nxt = script[1][GOOD]
    bad_action, bad = action.clone(), nxt.clone()
    edit(bad_action, bad, 0)
    with pytest.raises(exc, match=match):
        t._step(bad_action, bad)
    _assert_same(_state(t), before)
    _assert_same(_outputs(t._step(action.clone(), nxt.clone())), ref_out)
    _assert_same(_state(t), ref_after)


def test_bad_reset_changes_nothing(script):
    """A reset is checked before its teleport: a refused reset leaves the map (and a never-reset
    transform) exactly as it was."""
    reset, pairs = script
    bad = reset.clone().set("pixels", _float_pixels(reset).index_fill(1, torch.tensor([0]), math.nan))
    fresh = RatSLAMTransform("maze")
    with pytest.raises(ValueError, match="pixels: frame 0 of stream 0 contains NaN"):
        fresh._reset(None, bad.clone())
    assert fresh.slam is None and fresh.graph is None and fresh.get_extra_state() == {}
    t = _replay(script, GOOD)
    before = _state(t)
    with pytest.raises(ValueError, match="pixels: frame 0"):
        t._reset(None, bad.clone())
    _assert_same(_state(t), before)
    twin = _replay(script, GOOD)
    _assert_same(_outputs(t._reset(None, reset.clone())), _outputs(twin._reset(None, reset.clone())))
    _assert_same(_state(t), _state(twin))


def test_accepted_input_forms_give_the_canonical_result(script, reference):
    """What is accepted besides the env's own form gives exactly the canonical step: a float action
    holding a whole number, a bool one-hot, one dt per stream, uint8 and float32 pixels of the same
    image; +inf ranges mean "nothing in range" (possible)."""
    _, ref_out, ref_after = reference
    action, nxt = script[1][GOOD]
    a = action["action"]
    variants = {
        "float-action": (action.clone().set("action", a.double()), nxt.clone()),
        "one-hot-bool": (action.clone().set("action", torch.nn.functional.one_hot(a, 4).bool()), nxt.clone()),
        "one-hot-float": (
            action.clone().set("action", torch.nn.functional.one_hot(a, 4).float()),
            nxt.clone(),
        ),
    }
    dt = nxt["dt"]
    assert bool((dt == dt[:, :1]).all())  # the maze's frames share one dt: the shorter forms are equal
    variants["dt-(B,1)"] = (action.clone(), nxt.clone().set("dt", dt[:, :1].clone()))
    variants["dt-(B,)"] = (action.clone(), nxt.clone().set("dt", dt[:, 0].clone()))
    for act, n in variants.values():
        t = _replay(script, GOOD)
        _assert_same(_outputs(t._step(act, n)), ref_out)
        _assert_same(_state(t), ref_after)
    t = _replay(script, GOOD)
    far = nxt.clone().set("ranges", torch.full((B, 4), math.inf))
    out = t._step(action.clone(), far)
    taken = t.graph.taken_mask(t._node)
    assert torch.equal(out["possible_action_mask"], ~taken)  # every untaken direction is open


def test_zero_dt_is_accepted_like_ratslam_accepts_it(script):
    """``dt = 0`` (an instant: no travel) is accepted, as RatSLAM.step accepts it; only dt < 0 is refused."""
    t = _replay(script, GOOD)
    action, nxt = script[1][GOOD]
    n = nxt.clone().set("dt", torch.zeros(B, F))
    frames = int(t.slam.state_dict()["slam.frame"][0])
    t._step(action.clone(), n)
    assert int(t.slam.state_dict()["slam.frame"][0]) == frames + F


# ------------------------------------------------------------------------------ constructor
@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(num_actions=0), ValueError, r"num_actions=0, expected an integer >= 1"),
        (dict(num_actions=-3), ValueError, "num_actions=-3"),
        (dict(num_actions=2.5), TypeError, "num_actions=2.5"),
        (dict(num_actions=4.0), TypeError, "num_actions=4.0"),
        (dict(num_actions="4"), TypeError, "num_actions='4'"),
        (dict(num_actions=True), TypeError, "num_actions=True"),
        (dict(max_nodes=0), ValueError, "max_nodes=0"),
        (dict(max_nodes=1.5), TypeError, "max_nodes=1.5"),
        (dict(min_range=-1.0), ValueError, "min_range=-1.0"),
        (dict(min_range=math.nan), ValueError, "min_range=nan"),
        (dict(min_range=math.inf), ValueError, "min_range=inf"),
        (dict(min_move=-0.1), ValueError, "min_move=-0.1"),
        (dict(min_move="far"), TypeError, "min_move='far'"),
        (dict(grow="yes"), TypeError, "grow='yes'"),
        (dict(frozen=1), TypeError, "frozen=1"),
        (dict(pixels_key=3), TypeError, "pixels_key=3"),
        (dict(action_key=""), TypeError, "action_key=''"),
        (dict(env_mask_key=("next", 2)), TypeError, "env_mask_key="),
        (dict(dtype=torch.float16), ValueError, "dtype=torch.float16"),
        (dict(device="nowhere"), ValueError, "device='nowhere'"),
        (dict(view_frames="first"), ValueError, "view_frames='first'"),
    ],
)
def test_constructor_refuses_bad_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        RatSLAMTransform("maze", **kwargs)


def test_constructor_accepts_numpy_scalars_and_nested_keys():
    import numpy as np

    t = RatSLAMTransform(
        "maze", num_actions=np.int64(4), max_nodes=np.int32(8), grow=np.bool_(False),
        pixels_key=("obs", "pixels"), min_range=np.float32(0.5),
    )  # fmt: skip
    assert (t.num_actions, t.max_nodes, t.grow, t.pixels_key) == (4, 8, False, ("obs", "pixels"))


# ------------------------------------------------------------------------------ MaxNodesExceeded
def test_max_nodes_exceeded_leaves_the_map_as_it_was():
    """max_nodes=4: the reset and the first four exploration moves (three of them make an experience)
    fill the graph; the fifth move's new experience is refused with MaxNodesExceeded, three times, and
    every refusal leaves the whole state as it was (RatSLAM used to keep the experience the graph
    refused, one more per retry). A transform that never saw the refused step is in the same state."""
    reset, pairs = _record(5, batch=1)
    t = RatSLAMTransform("maze", max_nodes=4)
    twin = RatSLAMTransform("maze", max_nodes=4)
    for x in (t, twin):
        x._reset(None, reset.clone())
        for action, nxt in pairs[:4]:
            x._step(action.clone(), nxt.clone())
    assert t.slam.num_exps.tolist() == [4] and t.num_nodes.tolist() == [4]
    before = _state(t)
    action, nxt = pairs[4]
    for _ in range(3):
        with pytest.raises(MaxNodesExceeded, match=r"the map has 5 nodes but max_nodes=4"):
            t._step(action.clone(), nxt.clone())
        assert t.slam.num_exps.tolist() == [4]
        _assert_same(_state(t), before)
    _assert_same(_state(t), _state(twin))
    # the same step once the graph may grow: exactly what the twin does
    for x in (t, twin):
        x.grow = x.graph.grow = True
    _assert_same(
        _outputs(t._step(action.clone(), nxt.clone())), _outputs(twin._step(action.clone(), nxt.clone()))
    )
    _assert_same(_state(t), _state(twin))
    assert t.slam.num_exps.tolist() == [5]


def test_max_nodes_exceeded_at_reset_and_with_view_frames_all():
    """The snapshot also covers a reset's teleport and the several experiences view_frames="all"
    may create in one step."""
    reset, pairs = _record(3, batch=1)
    t = RatSLAMTransform("maze", max_nodes=1, view_frames="all")
    t._reset(None, reset.clone())
    before = _state(t)
    for _ in range(2):
        with pytest.raises(MaxNodesExceeded, match="max_nodes=1"):
            t._step(pairs[0][0].clone(), pairs[0][1].clone())
        _assert_same(_state(t), before)
    with pytest.raises(MaxNodesExceeded, match="max_nodes=1"):  # a reset that lands in a new cell
        t._reset(None, pairs[0][1].clone())
    _assert_same(_state(t), before)


# ------------------------------------------------------------------------------ map files
def test_a_graph_node_outside_the_map_is_refused_on_load(script, tmp_path):
    """A map file or checkpoint whose graph has more nodes than the map has experiences (or whose
    current node is not a node) is refused, and nothing is installed."""
    t = _replay(script, GOOD)
    n = t.slam.num_exps.clone()
    good_sd = t.state_dict()
    t.graph.ensure_nodes(n + torch.tensor([0, 1]))  # stream 1: one node more than experiences
    bad_file = t.save(tmp_path / "outside.safetensors")
    bad_sd = t.state_dict()
    u = _replay(script, GOOD)
    u._node = torch.tensor([0, int(n[1]) + 2])  # stream 1's current node is not a node
    bad_node_file = u.save(tmp_path / "node.safetensors")
    for how, src, match in (
        ("file", bad_file, r"'extra.graph.num_nodes' = \d+ in stream 1, .*\(a node outside the map\)"),
        ("checkpoint", bad_sd, "a node outside the map"),
        ("file", bad_node_file, r"'extra.node' = \d+ in stream 1, expected -1 \(none\) or one of"),
    ):
        fresh = RatSLAMTransform("maze")
        with pytest.raises(ValueError, match=match):
            fresh.load(src) if how == "file" else fresh.load_state_dict(src)
        assert fresh.slam is None and fresh.graph is None  # nothing installed
        loaded = _replay(script, GOOD)
        before = _state(loaded)
        with pytest.raises(ValueError, match=match):
            loaded.load(src) if how == "file" else loaded.load_state_dict(src)
        _assert_same(_state(loaded), before)
    ok = RatSLAMTransform("maze")
    ok.load_state_dict(good_sd)
    assert ok.num_nodes.tolist() == n.tolist()


def test_transformed_env_step_refuses_and_continues():
    """Through TorchRL: a bad action passed to env.step raises, the transform keeps its state and the
    env can go on."""
    env = TransformedEnv(BatchedMazeEnv(batch_size=1, layout="blodgett", seed=0), RatSLAMTransform("maze"))
    td = env.reset()
    before = _state(env.transform)
    with pytest.raises(ValueError, match="action: stream 0 has action 7"):
        env.transform._step(td.clone().set("action", torch.tensor([7])), td.clone())
    _assert_same(_state(env.transform), before)
    out = env.step(td.set("action", torch.tensor([0])))["next"]
    assert out["num_nodes"].tolist() == [2]
