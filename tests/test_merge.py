"""Multisession merges (thesis ch. 4, Algorithm 1): hand-worked merges, no false merges, type (i)
localisation, batched and multi-map sessions, refusals and mapping after a merge.

The fixtures are tiny on purpose: the ``openratslam`` preset (a 21x21x36 pose-cell grid, 1x1 templates,
so a template is the mean grey level of the frame) and uniform grey frames. Two frames whose levels
differ by more than ``vt_match_threshold * 255`` (7.65) are two places; equal levels are one place.
Expected numbers are worked out by hand (Eq. 4.1-4.9 written out in the test), never by merge.py.
"""

from __future__ import annotations

import hashlib
import math

import pytest
import torch

from torchrl_ratslam.ratslam import Multisession, RatSLAM, RatSLAMConfig, merge_into

pytestmark = pytest.mark.usefixtures("backend")

F64 = torch.float64
SHAPE = (60, 80)
CFG = RatSLAMConfig.from_preset("openratslam")
GRID = (21, 21, 36)  # openratslam's pose-cell grid (X, Y, TH)
THRESHOLD_LEVELS = CFG.vt_match_threshold * 255  # grey levels under which two uniform frames match


def grey(levels) -> torch.Tensor:
    """A uniform grey frame ``(60, 80)`` for an int level, ``(B, 60, 80)`` for a list of levels."""
    if isinstance(levels, int):
        return torch.full(SHAPE, levels, dtype=torch.uint8)
    return torch.stack([grey(v) for v in levels])


def make_map(levels, moves, batch_size=(), config=CFG, frame=None) -> RatSLAM:
    """A float64 map: for each ``(level, move)``, an odometry-only frame driving ``move`` m (when not 0),
    then the view ``frame(level)`` (default :func:`grey`) standing still (so the view's stored cell is
    where it was seen)."""
    frame = frame or grey
    slam = RatSLAM(config, batch_size=batch_size, dtype=F64)
    for level, move in zip(levels, moves, strict=True):
        if move:
            slam.step(None, vtrans=float(move), vrot=0.0, dt=1.0)
        slam.step(frame(level), vtrans=0.0, vrot=0.0, dt=1.0)
    return slam


def stream_state(slam: RatSLAM, b: int) -> dict[str, torch.Tensor]:
    """Every saved state tensor of stream ``b``, slot dimensions cut to that stream's own counts (so
    streams of different batches, with different paddings, compare tensor for tensor)."""
    states = {
        "local_view": slam.local_view.state,
        "pose_cells": slam.pose_cells.state,
        "experience_map": slam.experience_map.state,
        "visual_odometry": slam.visual_odometry.state,
        "slam": slam.state,
    }
    out = {}
    for prefix, st in states.items():
        counts = {dim: int(st[count][b]) for dim, count in st.spec.slots.items()}
        for k, f in st.spec.fields.items():
            if not f.saved:
                continue
            t = st[k][b]
            for axis, d in enumerate(f.shape[1:]):
                if d in counts:
                    t = t.narrow(axis, 0, counts[d])
            out[f"{prefix}.{k}"] = t
    return out


def assert_same_stream(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape, k
        assert a[k].dtype == b[k].dtype, k
        if a[k].dtype.is_floating_point:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-12, msg=k)
        else:
            assert torch.equal(a[k], b[k]), k


def argmax_cell(activity: torch.Tensor) -> tuple[int, int, int]:
    """The (x, y, th) cell of the largest activity of a ``(X, Y, TH)`` grid."""
    i = int(activity.reshape(-1).argmax())
    X, Y, TH = activity.shape
    return i // (Y * TH), (i // TH) % Y, i % TH


def file_hash(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------------------------------
# 1. a merge worked out by hand
# ----------------------------------------------------------------------------------------------------
TH_Z = -17 * math.pi / 18  # e_z's heading: pi + pi/18, wrapped
VT_RAD = 2 * math.pi / 36  # one theta cell of the 36


def _hand_maps() -> tuple[RatSLAM, RatSLAM]:
    """The loaded map L (levels 10, 60, 110) and the partial map P (levels 160, 210, 60: its newest
    template, level 60, is L's template 1), with poses, cells and activity overwritten by hand."""
    L = make_map([10, 60, 110], [0, 1, 1])
    P = make_map([160, 210, 60], [0, 1, 1])
    assert int(L.num_templates) == 3 and int(L.num_exps) == 3
    assert int(P.num_templates) == 3 and int(P.num_exps) == 3
    Lem, Lpc = L.experience_map, L.pose_cells
    # L's experience 2 is the first one made with template u = 1, so e_u = 2
    Lem.exp_vt[0, :3] = torch.tensor([0, 2, 1])
    Lem.exp_pose[0, :3] = torch.tensor(
        [[0.0, 0.0, 0.0], [4.0, 5.0, math.pi / 2], [4.0, 3.0, math.pi / 2]], dtype=F64
    )
    Lpc.vt_cell[0, :3] = torch.tensor([[1.0, 1.0, 1.0], [19.0, 2.0, 30.0], [0.0, 0.0, 0.0]], dtype=F64)
    em, pc = P.experience_map, P.pose_cells
    em.exp_vt[0, :3] = torch.tensor([1, 0, 2])  # the newest experience e_z = 2 has the newest template
    em.exp_pose[0, :3] = torch.tensor([[-1.0, 2.0, -2.0], [1.0, 0.0, 1.0], [2.0, 0.0, TH_Z]], dtype=F64)
    cells = torch.tensor([[10.0, 10.0, 20.0], [2.0, 3.0, 4.0], [3.0, 18.0, 4.0]], dtype=F64)
    pc.vt_cell[0, :3] = cells
    em.exp_pc[0, :3] = cells
    act = torch.zeros_like(pc.activity)
    act[0, 4, 17, 6] = 1.0
    pc.activity = act
    pc.centre = torch.tensor([[4.0, 17.0, 6.0]], dtype=F64)
    em.accum_x = torch.tensor([1.0], dtype=F64)
    em.accum_y = torch.tensor([0.5], dtype=F64)
    em.accum_facing = torch.tensor([0.3], dtype=F64)
    return L, P


@pytest.mark.parametrize("shift_associations", [True, False])
def test_hand_worked_merge(shift_associations):
    """A quarter-turn merge: the partial frame is turned by -90 degrees and shifted onto the loaded one,
    in the experience map and in the pose-cell grid alike."""
    L, P = _hand_maps()
    before_L = {k: v.clone() for k, v in L.state_dict().items()}
    links_P = {k: P.experience_map.state[k][0, :2].clone() for k in ("link_d", "link_heading", "link_facing")}
    for m in (P, L):  # both as driven: 0 -> 1 -> 2
        assert m.experience_map.link_src[0, :2].tolist() == [0, 1]
        assert m.experience_map.link_dst[0, :2].tolist() == [1, 2]
    info = merge_into(
        P, L, torch.tensor([True]), torch.tensor([1]), torch.tensor([VT_RAD], dtype=F64),
        shift_associations=shift_associations,
    )  # fmt: skip
    lv, pc, em = P.local_view, P.pose_cells, P.experience_map

    # (i) templates (Eq. 4.1): L's three, then P's but the newest: n_vl + n_vp - 1 = 5
    assert int(P.num_templates) == 5 and pc.num_vt.tolist() == [5]
    levels = torch.tensor([10, 60, 110, 160, 210], dtype=F64) / 255
    torch.testing.assert_close(lv.templates[0, :5, 0, 0], levels, rtol=0, atol=1e-12)
    assert int(lv.current_id[0]) == 1 and int(pc.current_vt[0]) == 1

    # (iv) poses: dth = th_u + vt_rad - th_z = pi/2 + pi/18 + 17 pi/18 = 3 pi/2 = -pi/2 (wrapped), and
    # p' = R(-pi/2)(p - p_z) + p_u, with p_z = (2, 0), p_u = (4, 3), R(-pi/2)(dx, dy) = (dy, -dx):
    # (-1, 2) -> d (-3, 2) -> (2, 3) -> (6, 6);  (1, 0) -> d (-1, 0) -> (0, 1) -> (4, 4);
    # headings -2 - pi/2 (wrapped: -2 - pi/2 + 2 pi) and 1 - pi/2
    expected_poses = torch.tensor(
        [
            [0.0, 0.0, 0.0], [4.0, 5.0, math.pi / 2], [4.0, 3.0, math.pi / 2],  # L's, unchanged
            [6.0, 6.0, -2.0 - math.pi / 2 + 2 * math.pi], [4.0, 4.0, 1.0 - math.pi / 2],
        ],
        dtype=F64,
    )  # fmt: skip
    assert int(P.num_exps) == 5  # n_el + n_ep - 1
    torch.testing.assert_close(em.exp_pose[0, :5], expected_poses, rtol=0, atol=1e-9)
    assert float(em.exp_pose[0, 3, 2]) > 0  # wrapped into (-pi, pi]

    # exp_vt: L's as they were, P's t -> n_vl + t = 3 + t
    assert em.exp_vt[0, :5].tolist() == [0, 2, 1, 4, 3]
    # links: L's (0->1, 1->2), then P's 0->1, 1->e_z=2 as 3->4, 4->e_u=2; lengths and angles unchanged
    assert em.num_links.tolist() == [4]  # n_ll + n_lp
    assert em.link_src[0, :4].tolist() == [0, 1, 3, 4]
    assert em.link_dst[0, :4].tolist() == [1, 2, 4, 2]
    for k in ("link_d", "link_heading"):
        torch.testing.assert_close(em.state[k][0, 2:4], links_P[k], rtol=0, atol=0, msg=k)
    torch.testing.assert_close(em.link_facing[0, 2], links_P["link_facing"][0], rtol=0, atol=0)
    for k in ("link_d", "link_heading", "link_facing", "link_dt"):
        torch.testing.assert_close(em.state[k][0, :2], before_L[f"experience_map.{k}"][0, :2], rtol=0, atol=0)
    assert int(em.current[0]) == 2 and int(em.prev_vt[0]) == 1
    # odometry since the last event turned by -pi/2: (1, 0.5) -> (0.5, -1); facing - pi/2
    torch.testing.assert_close(em.accum_x, torch.tensor([0.5], dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(em.accum_y, torch.tensor([-1.0], dtype=F64), rtol=0, atol=1e-12)
    facing = torch.tensor([0.3 - math.pi / 2], dtype=F64)
    torch.testing.assert_close(em.accum_facing, facing, rtol=0, atol=1e-12)

    # (ii) + (iii): target = u's cell (19, 2, 30) with theta turned by vt_rad = 1 cell: (19, 2, 31);
    # delta = target - P_z = (19 - 3, 2 - 18, 31 - 4) mod (21, 21, 36) = (16, 5, 27): a theta offset of
    # 27 = -9 cells, -90 degrees. Partial cells: target + R(-90)(minimal image of cell - P_z), th + 27:
    # (10, 10, 20): d (7, -8, 16) -> (-8, -7) -> (11, -5, 47) = (11, 16, 11)       [y and th wrap]
    # (2, 3, 4):    d (-1, -15 = 6, 0) -> (6, 1) -> (25, 3, 31) = (4, 3, 31)       [x wraps]
    loaded_cells = torch.tensor([[1.0, 1.0, 1.0], [19.0, 2.0, 30.0], [0.0, 0.0, 0.0]], dtype=F64)
    torch.testing.assert_close(pc.vt_cell[0, :3], loaded_cells, rtol=0, atol=0)
    if shift_associations:
        partial_cells = torch.tensor([[11.0, 16.0, 11.0], [4.0, 3.0, 31.0]], dtype=F64)
    else:
        partial_cells = torch.tensor([[10.0, 10.0, 20.0], [2.0, 3.0, 4.0]], dtype=F64)
    torch.testing.assert_close(pc.vt_cell[0, 3:5], partial_cells, rtol=0, atol=1e-9)
    torch.testing.assert_close(em.exp_pc[0, 3:5], partial_cells, rtol=0, atol=1e-9)
    # the activity rolled by round(delta) = (16, 5, 27): its peak (4, 17, 6) -> (20, 22 - 21, 33)
    assert argmax_cell(pc.activity[0]) == (20, 1, 33)
    assert float(pc.activity.sum()) == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(pc.centre, torch.tensor([[20.0, 1.0, 33.0]], dtype=F64), rtol=0, atol=1e-12)

    assert info["experience"].tolist() == [2]
    assert info["cell_offset"].tolist() == [[16.0, 5.0, 27.0]]
    torch.testing.assert_close(info["transform"], torch.tensor([[2.0, 3.0, -math.pi / 2]], dtype=F64))
    assert [int(info[k][0]) for k in ("loaded_templates", "loaded_experiences")] == [3, 3]
    assert [int(info[k][0]) for k in ("partial_templates", "partial_experiences")] == [3, 3]
    # the loaded map is read, never written
    after_L = L.state_dict()
    assert before_L.keys() == after_L.keys()
    for k in before_L:
        assert torch.equal(before_L[k], after_L[k]), k


def test_merge_into_refuses_a_stale_stream():
    """Only right after the frame that made the matched template: a partial map whose newest template
    is not its current experience's is refused instead of merged wrongly."""
    L, P = _hand_maps()
    P.experience_map.current = torch.tensor([0])
    with pytest.raises(RuntimeError, match="stream 0"):
        merge_into(P, L, torch.tensor([True]), torch.tensor([1]), torch.zeros(1, dtype=F64))


# ----------------------------------------------------------------------------------------------------
# 2. no match, no merge
# ----------------------------------------------------------------------------------------------------
def test_no_match_never_merges():
    loaded = make_map([10, 40, 70], [0, 1, 1])
    levels, moves = [120, 160, 200, 240, 120], [0.0, 1.0, 1.0, 0.5, -1.0]
    gap = min(abs(a - b) for a in levels for b in (10, 40, 70))
    assert gap > THRESHOLD_LEVELS  # every view differs from every loaded template
    ms = Multisession(RatSLAM(CFG, dtype=F64), [loaded])
    plain = RatSLAM(CFG, dtype=F64)
    for level, move in zip(levels, moves, strict=True):
        out = ms.step(grey(level), vtrans=move, vrot=0.1, dt=1.0)
        ref = plain.step(grey(level), vtrans=move, vrot=0.1, dt=1.0)
        assert not bool(out["merged"])
        for k in ref.keys():
            assert torch.equal(out[k], ref[k]) or torch.isnan(ref[k]).all(), k
    assert not bool(ms.merged.any()) and ms.events == []
    assert int(plain.num_templates) == 4  # 120 seen twice
    assert_same_stream(stream_state(ms.slam, 0), stream_state(plain, 0))


# ----------------------------------------------------------------------------------------------------
# 3. type (i): the first view is a loaded view
# ----------------------------------------------------------------------------------------------------
def test_first_view_known_localises_on_the_loaded_map():
    loaded = make_map([10, 40, 70], [0, 1, 1])
    Lem = loaded.experience_map
    ms = Multisession(RatSLAM(CFG, dtype=F64), [loaded])
    out = ms.step(grey(40), vtrans=0.0, vrot=0.0, dt=1.0)
    assert bool(out["merged"]) and ms.merged.tolist() == [[True]]
    assert int(out["template_id"]) == 1 and not bool(out["new_template"])
    assert int(out["exp_id"]) == 1 and not bool(out["new_exp"])
    assert int(out["num_templates"]) == 3 and int(out["num_exps"]) == 3
    em = ms.slam.experience_map
    assert em.num_links.tolist() == [2] and int(em.current[0]) == 1
    torch.testing.assert_close(out["pose"], Lem.exp_pose[0, 1], rtol=0, atol=1e-12)
    torch.testing.assert_close(em.exp_pose[0, :3], Lem.exp_pose[0, :3], rtol=0, atol=0)
    # the packet sits on template 1's stored cell (whole cells)
    want = tuple(int(round(float(c))) % n for c, n in zip(loaded.pose_cells.vt_cell[0, 1], GRID, strict=True))
    assert argmax_cell(ms.slam.pose_cells.activity[0]) == want
    (ev,) = ms.events
    assert (ev.stream, ev.frame, ev.map_index, ev.template, ev.experience) == (0, 1, 0, 1, 1)
    assert (ev.partial_templates, ev.partial_experiences) == (1, 1)
    # the next frame at the loaded map's next place is recognised, not created
    out = ms.step(grey(70), vtrans=1.0, vrot=0.0, dt=1.0)
    assert int(out["template_id"]) == 2 and not bool(out["new_template"])


# ----------------------------------------------------------------------------------------------------
# 4. batched sessions
# ----------------------------------------------------------------------------------------------------
# stream 0 meets loaded template 0 at frame 2, stream 1 template 1 at frame 4, stream 2 never
STREAM_LEVELS = [
    [200, 10, 160, 120, 90],
    [200, 230, 160, 40, 90],
    [200, 230, 160, 120, 90],
]


def _run(session, levels_per_frame):
    for level in levels_per_frame:
        session.step(grey(level), vtrans=1.0, vrot=0.05, dt=1.0)


def test_batched_streams_merge_on_their_own_frames(tmp_path):
    one = make_map([10, 40], [0, 1])
    path = one.save(tmp_path / "one.safetensors")  # a 1-stream map serves all three streams
    ms = Multisession(RatSLAM(CFG, batch_size=3, dtype=F64), [path])
    merged_at = []
    for f in range(5):
        out = ms.step(grey([STREAM_LEVELS[b][f] for b in range(3)]), vtrans=1.0, vrot=0.05, dt=1.0)
        merged_at.append(out["merged"].tolist())
    assert merged_at == [
        [False, False, False], [True, False, False], [False, False, False], [False, True, False],
        [False, False, False],
    ]  # fmt: skip
    assert ms.merged.tolist() == [[True], [True], [False]]
    assert [(e.stream, e.frame, e.template) for e in ms.events] == [(0, 2, 0), (1, 4, 1)]
    # stream 0: 2 + 2 - 1 = 3 at its merge, then 160, 120, 90; stream 1: 2 + 4 - 1 = 5, then 90
    assert ms.slam.num_templates.tolist() == [6, 6, 5]
    assert ms.slam.num_exps.tolist() == [6, 6, 5]
    # each stream equals its own 1-stream session; the one that never merged, a plain run
    for b in range(3):
        single = Multisession(RatSLAM(CFG, dtype=F64), [one])
        _run(single, STREAM_LEVELS[b])
        assert single.merged.tolist() == [[b < 2]]
        assert_same_stream(stream_state(ms.slam, b), stream_state(single.slam, 0))
    plain = RatSLAM(CFG, dtype=F64)
    for level in STREAM_LEVELS[2]:
        plain.step(grey(level), vtrans=1.0, vrot=0.05, dt=1.0)
    assert_same_stream(stream_state(ms.slam, 2), stream_state(plain, 0))


def test_streams_merging_on_the_same_frame_onto_different_templates():
    one = make_map([10, 40], [0, 1])
    levels = [[200, 10, 90], [230, 40, 90]]  # both meet the loaded map at frame 2: templates 0 and 1
    ms = Multisession(RatSLAM(CFG, batch_size=2, dtype=F64), [one])
    for f in range(3):
        out = ms.step(grey([levels[0][f], levels[1][f]]), vtrans=1.0, vrot=-0.1, dt=1.0)
        assert out["merged"].tolist() == [f == 1, f == 1]
    assert [(e.stream, e.frame, e.template, e.experience) for e in ms.events] == [(0, 2, 0, 0), (1, 2, 1, 1)]
    for b in range(2):
        single = Multisession(RatSLAM(CFG, dtype=F64), [one])
        for level in levels[b]:
            single.step(grey(level), vtrans=1.0, vrot=-0.1, dt=1.0)
        assert_same_stream(stream_state(ms.slam, b), stream_state(single.slam, 0))


# ----------------------------------------------------------------------------------------------------
# 5. refusals, map files
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "key, value", [("pc_dim_xy", 15), ("pc_dim_th", 24), ("template_x_size", 2), ("template_y_size", 2)]
)
def test_incompatible_map_is_refused(key, value):
    base = CFG.replace(vt_shift_match=0)  # 2-column templates need 2 * vt_shift_match < 2
    other = RatSLAM(base.replace(**{key: value}), dtype=F64)
    other.step(grey(10), vtrans=0.0, vrot=0.0, dt=1.0)
    with pytest.raises(ValueError, match=f"{key} = {value}"):
        Multisession(RatSLAM(base, dtype=F64), [other])
    Multisession(RatSLAM(base.replace(**{key: value}), dtype=F64), [other])  # the same key: accepted


def test_stream_count_must_be_one_or_the_sessions():
    two = RatSLAM(CFG, batch_size=2, dtype=F64)
    two.step(grey([10, 40]), vtrans=0.0, vrot=0.0, dt=1.0)
    with pytest.raises(ValueError, match="2 streams"):
        Multisession(RatSLAM(CFG, batch_size=3, dtype=F64), [two])
    Multisession(RatSLAM(CFG, batch_size=2, dtype=F64), [two])  # one map per stream is fine


def test_map_without_templates_is_refused():
    with pytest.raises(ValueError, match="at least one template"):
        Multisession(RatSLAM(CFG, dtype=F64), [RatSLAM(CFG, dtype=F64)])


def test_map_file_is_read_not_written(tmp_path):
    loaded = make_map([10, 40, 70], [0, 1, 1])
    path = loaded.save(tmp_path / "loaded.safetensors")
    digest = file_hash(path)
    from_file = Multisession(RatSLAM(CFG, dtype=F64), str(path))  # a bare path works too
    from_object = Multisession(RatSLAM(CFG, dtype=F64), [loaded])
    for level, move in [(200, 0.0), (40, 1.0), (70, 1.0), (230, 1.0)]:
        a = from_file.step(grey(level), vtrans=move, vrot=0.0, dt=1.0)
        b = from_object.step(grey(level), vtrans=move, vrot=0.0, dt=1.0)
        assert a["merged"].tolist() == b["merged"].tolist()
    assert from_file.merged.tolist() == [[True]]
    assert_same_stream(stream_state(from_file.slam, 0), stream_state(from_object.slam, 0))
    assert file_hash(path) == digest
    assert int(RatSLAM.load(path).num_exps) == 3


# ----------------------------------------------------------------------------------------------------
# 6. several loaded maps
# ----------------------------------------------------------------------------------------------------
def test_two_maps_merge_in_turn():
    A = make_map([10, 40], [0, 1])
    B = make_map([100, 130], [0, 1])
    ms = Multisession(RatSLAM(CFG, dtype=F64), [A, B])
    merged = []
    for level in [200, 10, 70, 100]:
        merged.append(bool(ms.step(grey(level), vtrans=1.0, vrot=0.0, dt=1.0)["merged"]))
    assert merged == [False, True, False, True]
    assert [(e.map_index, e.frame, e.template) for e in ms.events] == [(0, 2, 0), (1, 4, 0)]
    assert ms.merged.tolist() == [[True, True]]
    # templates: B's (100, 130), then the live map but its newest: A's (10, 40), 200, 70
    lv = ms.slam.local_view
    assert int(lv.num_templates) == 6  # 2 + 2 + 4 - 2 duplicates
    levels = torch.tensor([100, 130, 10, 40, 200, 70], dtype=F64) / 255
    torch.testing.assert_close(lv.templates[0, :6, 0, 0], levels, rtol=0, atol=1e-12)
    em = ms.slam.experience_map
    assert int(em.num_exps) == 6  # 2 + 2 + 4 - 2
    assert em.num_links.tolist() == [5]  # A's 1 + B's 1 + the session's 3 (200->10->70->100)
    assert int(em.current[0]) == 0 and int(lv.current_id[0]) == 0  # on B's first place
    assert em.exp_vt[0, :6].tolist() == [0, 1, 2, 3, 4, 5]
    # the session's path 200 -> 10 (A0) -> 70 -> 100 (B0), in merged ids: 4 -> 2 -> 5 -> 0
    links = set(zip(em.link_src[0, :5].tolist(), em.link_dst[0, :5].tolist(), strict=True))
    assert links == {(0, 1), (2, 3), (4, 2), (2, 5), (5, 0)}
    # poses, in B's frame (every map starts at the origin facing +y, 1 m per step along it): the session
    # drove 200 -> 10 -> 70 -> 100 = B0, 1 m apart, so 200, 10 (= A0), 70 lie 3, 2, 1 m before B0; A1 lies
    # 1 m past A0 (A's own link), where 70 is
    y = {0: 0.0, 1: 1.0, 2: -2.0, 3: -1.0, 4: -3.0, 5: -1.0}
    want = torch.tensor([[0.0, y[k], math.pi / 2] for k in range(6)], dtype=F64)
    torch.testing.assert_close(em.exp_pose[0, :6], want, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------------------------------
# 7. mapping goes on after a merge
# ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shift_associations", [True, False])
def test_place_seen_before_the_merge_is_recognised_after_it(shift_associations):
    loaded = make_map([150, 10], [0, 5])  # L's place 10 lies 5 m from its start
    ms = Multisession(RatSLAM(CFG, dtype=F64), [loaded], shift_associations=shift_associations)
    out = ms.step(grey(200), vtrans=0.0, vrot=0.0, dt=1.0)  # a place only the partial map knows
    assert int(out["exp_id"]) == 0 and bool(out["new_exp"])
    ms.step(None, vtrans=1.0, vrot=0.0, dt=1.0)
    out = ms.step(grey(10), vtrans=0.0, vrot=0.0, dt=1.0)  # L's place, 1 m from the start: merge
    assert bool(out["merged"]) and int(out["exp_id"]) == 1
    # the partial map's place is 5 - 1 = 4 cells from where L would put it: delta is 4 cells
    assert ms.events[0].cell_offset == (17.0, 0.0, 0.0)
    ms.step(None, vtrans=-1.0, vrot=0.0, dt=1.0)
    out = ms.step(grey(200), vtrans=0.0, vrot=0.0, dt=1.0)  # back at the partial map's place
    assert int(out["template_id"]) == 2 and not bool(out["new_template"])  # n_vl + 0
    if shift_associations:  # its experience n_el + 0 = 2 is found where the packet now is: a loop closure
        assert int(out["exp_id"]) == 2 and not bool(out["new_exp"]) and bool(out["closed_loop"])
        assert int(out["num_exps"]) == 3
    else:  # its cells stayed in the partial frame, 4 cells off: a new experience
        assert bool(out["new_exp"]) and int(out["num_exps"]) == 4


# ----------------------------------------------------------------------------------------------------
# more: per-stream maps, precision, capacity growth
# ----------------------------------------------------------------------------------------------------
def test_one_map_per_stream():
    """A B-stream map: stream b merges only with stream b of the map."""
    two = make_map([[10, 100], [40, 130]], [0, 1], batch_size=2)
    ms = Multisession(RatSLAM(CFG, batch_size=2, dtype=F64), [two])
    first = ms.step(grey([10, 10]), vtrans=0.0, vrot=0.0, dt=1.0)  # 10 is a place of stream 0's map only
    assert first["merged"].tolist() == [True, False]
    second = ms.step(grey([70, 100]), vtrans=1.0, vrot=0.0, dt=1.0)  # 100: stream 1's map
    assert second["merged"].tolist() == [False, True]
    assert [(e.stream, e.frame, e.template) for e in ms.events] == [(0, 1, 0), (1, 2, 0)]
    assert ms.slam.num_templates.tolist() == [3, 3]  # stream 0: 2 + 1 - 1, then 70; stream 1: 2 + 2 - 1
    lv = ms.slam.local_view
    torch.testing.assert_close(lv.templates[0, :3, 0, 0], torch.tensor([10, 40, 70], dtype=F64) / 255)
    torch.testing.assert_close(lv.templates[1, :3, 0, 0], torch.tensor([100, 130, 10], dtype=F64) / 255)


def test_float32_map_serves_a_float64_session():
    loaded = RatSLAM(CFG, dtype=torch.float32)
    loaded.step(grey(10), vtrans=0.0, vrot=0.0, dt=1.0)
    loaded.step(None, vtrans=2.0, vrot=0.0, dt=1.0)
    loaded.step(grey(40), vtrans=0.0, vrot=0.0, dt=1.0)
    ms = Multisession(RatSLAM(CFG, dtype=F64), [loaded])
    out = ms.step(grey(40), vtrans=0.0, vrot=0.0, dt=1.0)
    assert bool(out["merged"]) and int(out["exp_id"]) == 1
    assert ms.slam.experience_map.exp_pose.dtype == F64
    torch.testing.assert_close(out["pose"], loaded.experience_map.exp_pose[0, 1].double(), rtol=0, atol=0)


BLOCKS = CFG.replace(template_x_size=8, template_y_size=4, vt_shift_match=1, vt_step_match=1)


def blocks(place: int) -> torch.Tensor:
    """Frame of place ``place``: 4 x 8 blocks of random grey levels (seeded by the place), so two places'
    templates differ by about 85 / 255 on average, far above the 0.03 threshold."""
    g = torch.Generator().manual_seed(1000 + place)
    levels = torch.randint(0, 256, (4, 8), generator=g, dtype=torch.uint8)
    return levels.repeat_interleave(15, 0).repeat_interleave(10, 1)


def test_merge_beyond_the_initial_capacity():
    """A loaded map of 66 places (the slot capacities start at 64) merges, and mapping goes on: a
    loaded place is recognised and closes the loop, a new one is appended."""
    loaded = RatSLAM(BLOCKS, dtype=F64)
    for place in range(66):  # 1 m apart on a line (the move is integrated in the frame of the view)
        loaded.step(blocks(place), vtrans=1.0, vrot=0.0, dt=1.0)
    assert int(loaded.num_templates) == 66 and int(loaded.num_exps) == 66
    ms = Multisession(RatSLAM(BLOCKS, dtype=F64), [loaded])
    for place in (100, 101, 102):  # three places of this session only, 1 m apart
        ms.step(blocks(place), vtrans=1.0, vrot=0.0, dt=1.0)
    out = ms.step(blocks(35), vtrans=1.0, vrot=0.0, dt=1.0)
    assert bool(out["merged"]) and int(out["template_id"]) == 35 and int(out["exp_id"]) == 35
    assert int(out["num_templates"]) == 69 and int(out["num_exps"]) == 69  # 66 + 4 - 1 > 64
    em = ms.slam.experience_map
    # the session's places lie 3, 2, 1 m before loaded place 35, on its line (L's poses: 1 m apart)
    Lp = loaded.experience_map.exp_pose[0]
    step = Lp[36, :2] - Lp[35, :2]
    torch.testing.assert_close(step.norm(), torch.tensor(1.0, dtype=F64), rtol=0, atol=1e-9)
    for k, back in ((66, 3), (67, 2), (68, 1)):
        torch.testing.assert_close(em.exp_pose[0, k, :2], Lp[35, :2] - back * step, rtol=0, atol=1e-9)
    out = ms.step(blocks(36), vtrans=1.0, vrot=0.0, dt=1.0)
    assert int(out["template_id"]) == 36 and int(out["exp_id"]) == 36 and not bool(out["new_exp"])
    out = ms.step(blocks(103), vtrans=1.0, vrot=0.0, dt=1.0)
    assert bool(out["new_template"]) and int(out["template_id"]) == 69 and int(out["exp_id"]) == 69
    assert int(out["num_templates"]) == 70 and int(out["num_exps"]) == 70


# ----------------------------------------------------------------------------------------------------
# turned merges: the partial frame is rotated onto the loaded one, poses and pose cells alike
# ----------------------------------------------------------------------------------------------------
def _there_and_back(maps, turn: float):
    """Place 200, turn by ``turn``, drive 3 m to place 10, drive back 3 m, turn back, place 200 again."""
    ms = Multisession(RatSLAM(CFG, dtype=F64), maps)
    ms.step(grey(200), vtrans=0.0, vrot=0.0, dt=1.0)
    ms.step(None, vtrans=0.0, vrot=turn, dt=1.0)
    ms.step(None, vtrans=3.0, vrot=0.0, dt=1.0)
    ms.step(grey(10), vtrans=0.0, vrot=0.0, dt=1.0)
    ms.step(None, vtrans=-3.0, vrot=0.0, dt=1.0)
    ms.step(None, vtrans=0.0, vrot=-turn, dt=1.0)
    return ms, ms.step(grey(200), vtrans=0.0, vrot=0.0, dt=1.0)


def test_there_and_back_closes_the_loop_without_maps():
    """The control of the next test: without loaded maps the turned path closes its loop."""
    ms, out = _there_and_back([], math.pi / 2)
    assert int(out["template_id"]) == 0 and int(out["exp_id"]) == 0 and not bool(out["new_exp"])


@pytest.mark.parametrize("turn", [0.0, math.pi / 2, -math.pi / 2, math.pi])
def test_partial_place_closes_its_loop_after_a_turned_merge(turn):
    """The session's frame at the merge is turned by ``-turn`` against the loaded map's (it faced
    ``turn`` further at the loaded place than the loaded session did). Its poses are rotated rigidly,
    so its first place must be found again where it drives back to."""
    loaded = make_map([150, 10], [0, 5])
    ms, out = _there_and_back([loaded], turn)
    ev = ms.events[0]
    assert abs(math.remainder(ev.transform[2] + turn, 2 * math.pi)) < 1e-12  # dth = -turn, wrapped
    # the grids are turned against each other by the same angle: -turn in theta cells (10 degrees each)
    assert math.remainder(ev.cell_offset[2] + turn * 36 / (2 * math.pi), 36) == pytest.approx(0.0, abs=1e-9)
    assert int(out["template_id"]) == 2  # n_vl + 0
    # the robot is back on the place's (rotated) pose ...
    torch.testing.assert_close(out["pose"][:2], ms.slam.experience_map.exp_pose[0, 2, :2], rtol=0, atol=1e-9)
    # ... so RatSLAM must recognise the experience there, as it does without a merge
    assert int(out["exp_id"]) == 2 and not bool(out["new_exp"]) and int(out["num_exps"]) == 3


# ----------------------------------------------------------------------------------------------------
# links against poses after the merge, and refusals of differently preprocessed maps
# ----------------------------------------------------------------------------------------------------
def _hand_links(P: RatSLAM) -> None:
    """P's two links written to agree exactly with its hand poses: (-1, 2, -2) -> (1, 0, 1) ->
    (2, 0, TH_Z)."""
    em = P.experience_map
    em.link_d[0, :2] = torch.tensor([2 * math.sqrt(2), 1.0], dtype=F64)
    em.link_heading[0, :2] = torch.tensor([-math.pi / 4 + 2.0, 0.0 - 1.0], dtype=F64)
    em.link_facing[0, :2] = torch.tensor([1.0 + 2.0, TH_Z - 1.0], dtype=F64)


def _link_residuals(em, links) -> list[tuple[float, float]]:
    """(position error, facing error) of each link: how far its destination lies from where the link
    puts it (source pose + d at heading, source th + facing)."""
    res = []
    for i in links:
        s, d = int(em.link_src[0, i]), int(em.link_dst[0, i])
        ps, pd = em.exp_pose[0, s], em.exp_pose[0, d]
        ang = float(ps[2] + em.link_heading[0, i])
        x = float(ps[0]) + float(em.link_d[0, i]) * math.cos(ang)
        y = float(ps[1]) + float(em.link_d[0, i]) * math.sin(ang)
        f = float(pd[2] - ps[2] - em.link_facing[0, i])
        res.append((math.hypot(float(pd[0]) - x, float(pd[1]) - y), abs(math.remainder(f, 2 * math.pi))))
    return res


@pytest.mark.parametrize("vt_rad", [0.0, 0.25])
def test_merged_links_agree_with_the_merged_poses(vt_rad):
    """Links that agreed with the partial poses agree with the merged ones: the transform is rigid, and
    the link into e_z now ends at e_u (whose th is the facing its view was stored at)."""
    L, P = _hand_maps()
    _hand_links(P)
    assert max(max(r) for r in _link_residuals(P.experience_map, [0, 1])) < 1e-12
    merge_into(P, L, torch.tensor([True]), torch.tensor([1]), torch.tensor([vt_rad], dtype=F64))
    for pos, facing in _link_residuals(P.experience_map, [2, 3]):
        assert pos < 1e-9 and facing < 1e-9


@pytest.mark.parametrize(
    "key, value",
    [("vt_normalisation", 0.5), ("vt_patch_normalise", 1), ("image_crop_x_max", 40), ("pc_cell_x_size", 0.5)],
)
def test_maps_of_other_preprocessing_or_cell_size_are_refused(key, value):
    """E.g. with vt_normalisation=0.5 every 1x1 template of the loaded map is 0.5, so this session's
    first view of level 128 (a place the loaded map never saw) would merge onto its first place."""
    other = make_map([10, 40], [0, 1], config=CFG.replace(**{key: value}))
    with pytest.raises(ValueError, match=key):
        Multisession(RatSLAM(CFG, dtype=F64), [other])
