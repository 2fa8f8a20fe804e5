"""Local view at scale: the search equals a brute force whatever the chunking (ties and chunk edges
included), its working set does not grow with the number of templates, bad inputs are refused, and
(slow) a long RatSLAM run keeps its resident memory in proportion to its state."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from torchrl_ratslam.ratslam import LocalViewCells, RatSLAMConfig, local_view

pytestmark = pytest.mark.usefixtures("backend")  # numba kernel and tensor path alike

ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------------------ reference
def _offsets(cfg: RatSLAMConfig) -> np.ndarray:
    """The compared column offsets (module docstring of ``local_view``)."""
    tx = cfg.template_x_size
    if cfg.vt_panoramic:
        return np.arange(0, tx, cfg.vt_step_match)
    return np.arange(0, 2 * cfg.vt_shift_match + 1, cfg.vt_step_match)


def _pair_cells(cfg: RatSLAMConfig, cur: np.ndarray, tmpl: np.ndarray):
    """The compared cells at every offset, ``(rows, n_off, columns)`` each, by index arithmetic."""
    tx = cfg.template_x_size
    offs = _offsets(cfg)
    if cfg.vt_panoramic:
        idx = (np.arange(tx)[None, :] + offs[:, None]) % tx  # (n_off, tx): (c + o) mod X
        if cfg.vt_panoramic_column_order == "ccw":  # current[c] against template[(c + o) mod X]
            return np.broadcast_to(cur[:, None, :], (cur.shape[0], len(offs), tx)), tmpl[:, idx]
        return cur[:, idx], np.broadcast_to(tmpl[:, None, :], (tmpl.shape[0], len(offs), tx))
    S = cfg.vt_shift_match
    idx = offs[:, None] + np.arange(tx - 2 * S)[None, :]  # template columns [o, o + X - 2S)
    a = cur[:, S : tx - S]
    return np.broadcast_to(a[:, None, :], (a.shape[0], len(offs), a.shape[1])), tmpl[:, idx]


def brute_force(cfg: RatSLAMConfig, templates: np.ndarray, view: np.ndarray):
    """Every template x every offset in float64: ``(id, error, offset, least column bound)``. The error
    is the mean absolute difference over the compared cells; a template takes part when its mean is
    within ``threshold + 0.005`` of the view's; the least error wins, ties to the lowest template, then
    the lowest offset; no match (id -1) when it exceeds the threshold. The column bound compares the
    column means (mean over the rows) the same way."""
    thr = cfg.vt_match_threshold
    best = (math.inf, -1, 0)
    least_bound = math.inf
    for t, tmpl in enumerate(templates):
        if abs(tmpl.mean() - view.mean()) > thr + 0.005:
            continue
        a, b = _pair_cells(cfg, view, tmpl)
        err = np.abs(a - b).mean(axis=(0, 2))
        pa, pb = _pair_cells(cfg, view.mean(axis=0, keepdims=True), tmpl.mean(axis=0, keepdims=True))
        least_bound = min(least_bound, float(np.abs(pa - pb).mean(axis=(0, 2)).min()))
        o = int(np.argmin(err))  # first of the least: lowest offset
        if err[o] < best[0]:  # strict: an equal error of a later template loses
            best = (float(err[o]), t, o)
    if best[0] > thr:
        return -1, best[0], 0, least_bound
    return best[1], best[0], int(_offsets(cfg)[best[2]]), least_bound


def _rad(cfg: RatSLAMConfig, offset: int) -> float:
    rad = offset / cfg.template_x_size * 2.0 * math.pi
    return rad - 2.0 * math.pi if rad > math.pi else rad


def _check(lv: LocalViewCells, view: torch.Tensor, tol: float) -> list[str]:
    """Match ``view`` and compare every stream with :func:`brute_force`; returns each stream's outcome."""
    tid, err, rad = lv.match(view)
    kinds = []
    for s in range(lv.num_streams):
        n = int(lv.num_templates[s])
        ref_id, ref_err, ref_off, ref_bound = brute_force(
            lv.config, lv.templates[s, :n].double().numpy(), view[s].double().numpy()
        )
        assert int(tid[s]) == ref_id, (s, int(tid[s]), ref_id)
        if ref_id >= 0:
            kinds.append("matched")
            assert float(err[s]) == pytest.approx(ref_err, abs=tol)
            assert float(rad[s]) == pytest.approx(
                _rad(lv.config, ref_off) if lv.config.vt_panoramic else 0.0, abs=tol
            )
        elif math.isfinite(ref_bound):
            kinds.append("unmatched")
            assert float(err[s]) == pytest.approx(ref_bound, abs=tol)  # the least column bound
            assert float(err[s]) <= ref_err + tol and float(rad[s]) == 0.0
        else:
            kinds.append("no candidate")
            assert math.isinf(float(err[s]))
    return kinds


def _noise_views(g: torch.Generator, n: int, B: int, ty: int, tx: int, amp: float, dtype) -> torch.Tensor:
    """``n`` views ``(n, B, ty, tx)`` of independent cells, uniform of width ``amp`` around 0.5."""
    return (0.5 + amp * (torch.rand(n, B, ty, tx, generator=g, dtype=torch.float64) - 0.5)).to(dtype)


CONFIGS = {
    "pano ccw, coarse bound": dict(vt_panoramic=True, template_x_size=32, template_y_size=4, vt_step_match=1),
    "pano cw, step 2": dict(
        vt_panoramic=True,
        vt_panoramic_column_order="cw",
        template_x_size=30,
        template_y_size=3,
        vt_step_match=2,
    ),
    "pano prime width": dict(vt_panoramic=True, template_x_size=31, template_y_size=3, vt_step_match=1),
    "shifted, step 1": dict(template_x_size=24, template_y_size=4, vt_shift_match=3, vt_step_match=1),
    "shifted, step 2": dict(template_x_size=24, template_y_size=5, vt_shift_match=4, vt_step_match=2),
    # the compared windows overlap only partly (width 8, offsets 0..12) or leave gaps (width 4, step 5)
    "shifted, wide shift": dict(template_x_size=20, template_y_size=3, vt_shift_match=6, vt_step_match=2),
    "shifted, gaps": dict(template_x_size=24, template_y_size=3, vt_shift_match=10, vt_step_match=5),
}


# --------------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_chunked_search_equals_brute_force(name, dtype, monkeypatch):
    """Chunks of 7 templates (of 53 and 40 per stream: not multiples) on the tensor path; revisits
    (also turned and noisy), near-threshold novel views and a flat white view, each stream against the
    brute force: the same template, error, angle; unmatched streams report the least column bound.
    (A flat view is not used as a near candidate: its errors tie at every panoramic offset up to
    rounding, so the winning offset would depend on the summation order.)"""
    monkeypatch.setattr(local_view, "_CHUNK_PAIRS", 7 * 2 * len(_offsets(RatSLAMConfig(**CONFIGS[name]))))
    monkeypatch.setattr(local_view, "_GATHER_CELLS", 64)  # gathered pairs in several batches too
    cfg = RatSLAMConfig(vt_match_threshold=0.05, **CONFIGS[name])
    g = torch.Generator().manual_seed(1)
    ty, tx = cfg.template_y_size, cfg.template_x_size
    lv = LocalViewCells(cfg, 2, dtype=dtype)
    # errors between two such views ~amp / 3: novel, just (wider noise where a pair compares few cells)
    amp = 0.2 if ty * (tx if cfg.vt_panoramic else tx - 2 * cfg.vt_shift_match) >= 64 else 0.6
    store = _noise_views(g, 53, 2, ty, tx, amp, dtype)
    for i in range(53):
        lv._add(store[i], torch.tensor([True, i < 40]))
    kinds = []
    for i in range(30):
        src = store[(7 * i + 52) % 53].clone()  # from every chunk, the last one (52) first
        if i % 5 == 1:
            src = torch.roll(src, int(_offsets(cfg)[i % len(_offsets(cfg))]), dims=2)
        if i % 5 == 2:
            src = src + 0.02 * (torch.rand(src.shape, generator=g, dtype=torch.float64) - 0.5).to(dtype)
        if i % 5 == 3:
            src = _noise_views(g, 1, 2, ty, tx, amp, dtype)[0]
        if i % 5 == 4:
            src[1] = 1.0  # a flat white view: its mean is out of every template's reach
        kinds += _check(lv, src, 1e-12 if dtype == torch.float64 else 2e-6)
    assert {"matched", "unmatched", "no candidate"} <= set(kinds), kinds


@pytest.mark.parametrize("name", ["pano ccw, coarse bound", "shifted, step 1"])
def test_ties_go_to_the_lowest_template_then_offset_across_chunks(name, monkeypatch):
    """The same template stored at 3, 17 and 40 (three chunks of 7): a revisit matches 3, also with the
    current hint on 40. A template constant along its columns has equal errors at every offset: offset
    0 wins (vt_rad 0)."""
    monkeypatch.setattr(local_view, "_CHUNK_PAIRS", 7 * len(_offsets(RatSLAMConfig(**CONFIGS[name]))))
    cfg = RatSLAMConfig(vt_match_threshold=0.05, **CONFIGS[name])
    g = torch.Generator().manual_seed(2)
    ty, tx = cfg.template_y_size, cfg.template_x_size
    lv = LocalViewCells(cfg, 1, dtype=torch.float64)
    store = _noise_views(g, 45, 1, ty, tx, 0.2, torch.float64)
    twin = store[3].clone()
    for i in (17, 40):
        store[i] = twin
    flat_cols = torch.linspace(0.3, 0.7, ty, dtype=torch.float64)[None, :, None].expand(1, ty, tx).clone()
    store[44] = flat_cols
    for v in store:
        lv._add(v, torch.ones(1, dtype=torch.bool))
    for hint in (-1, 40):
        lv.current_id = torch.tensor([hint])
        tid, err, rad = lv.match(twin)
        assert (int(tid), float(err), float(rad)) == (3, 0.0, 0.0)
    near = flat_cols + 0.01  # every offset of template 44 errs by exactly 0.01
    tid, err, rad = lv.match(near)
    assert int(tid) == 44 and float(err) == pytest.approx(0.01, abs=1e-12) and float(rad) == 0.0
    _check(lv, near, 1e-12)


def test_only_match_in_the_last_chunk(monkeypatch):
    """22 templates in chunks of 5 (the last holds 2); only the last template matches."""
    cfg = RatSLAMConfig(vt_match_threshold=0.05, **CONFIGS["pano cw, step 2"])
    monkeypatch.setattr(local_view, "_CHUNK_PAIRS", 5 * len(_offsets(cfg)))
    g = torch.Generator().manual_seed(3)
    lv = LocalViewCells(cfg, 1, dtype=torch.float64)
    store = _noise_views(g, 22, 1, cfg.template_y_size, cfg.template_x_size, 0.3, torch.float64)
    for v in store:
        lv._add(v, torch.ones(1, dtype=torch.bool))
    turned = torch.roll(store[21], 6, dims=2)  # "cw": current[(c + o) mod X] = template[c] at o = 6
    tid, err, rad = lv.match(turned)
    assert (int(tid), float(err)) == (21, 0.0)
    assert float(rad) == _rad(cfg, 6)
    assert _check(lv, turned, 1e-12) == ["matched"]


def test_kernel_errors_are_bitwise_those_of_exact_errors():
    """The numba match kernel adds each pair's differences in the order of ``exact_errors`` (the
    previous search's kernel): the matched error is that kernel's value bit for bit, float32 and
    float64, panoramic and shifted."""
    pytest.importorskip("numba")
    from torchrl_ratslam.ratslam.cpu_kernels import exact_errors

    g = torch.Generator().manual_seed(4)
    for name in ("pano cw, step 2", "shifted, step 2"):
        cfg = RatSLAMConfig(vt_match_threshold=0.2, **CONFIGS[name])
        for dtype in (torch.float32, torch.float64):
            lv = LocalViewCells(cfg, 1, dtype=dtype, backend="numba")
            store = _noise_views(g, 20, 1, cfg.template_y_size, cfg.template_x_size, 0.6, dtype)
            for v in store:
                lv._add(v, torch.ones(1, dtype=torch.bool))
            for k in range(10):
                q = (store[k] + 0.1 * (torch.rand(store[k].shape, generator=g) - 0.5).to(dtype)).clamp(0, 1)
                tid, err, _ = lv.match(q)
                o = _match_offset_number(lv, q, int(tid))
                tx = cfg.template_x_size
                if cfg.vt_panoramic:
                    start = [
                        o * cfg.vt_step_match
                        if cfg.vt_panoramic_column_order == "cw"
                        else tx - o * cfg.vt_step_match
                    ]
                    pairs, w = (
                        (np.zeros(1, np.int64), np.array([int(tid)]), np.array(start), np.zeros(1, np.int64)),
                        tx,
                    )
                else:
                    S = cfg.vt_shift_match
                    pairs = (
                        np.zeros(1, np.int64),
                        np.array([int(tid)]),
                        np.array([S]),
                        np.array([o * cfg.vt_step_match]),
                    )
                    w = tx - 2 * S
                out = np.empty(1, dtype=lv._limits.dtype)
                exact_errors(q.numpy(), lv.templates.numpy(), pairs, w, np.full(1, np.inf), out)
                assert float(err) == float(out[0])


def _match_offset_number(lv: LocalViewCells, view: torch.Tensor, t: int) -> int:
    """Offset number of the brute force's best offset of template ``t``."""
    a, b = _pair_cells(lv.config, view[0].double().numpy(), lv.templates[0, t].double().numpy())
    return int(np.argmin(np.abs(a - b).mean(axis=(0, 2))))


# ------------------------------------------------------------------------------- memory bound
class _Allocations(TorchDispatchMode):
    """Records the size (elements) of every tensor a torch operation allocates, i.e. every output that
    shares no storage with an input (views and in-place results do)."""

    def __init__(self):
        super().__init__()
        self.sizes: list[tuple[int, str]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        inputs = {
            t.untyped_storage().data_ptr()
            for t in tree_flatten((args, kwargs))[0]
            if isinstance(t, torch.Tensor) and t.untyped_storage().nbytes()
        }
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and t.untyped_storage().data_ptr() not in inputs:
                self.sizes.append((t.untyped_storage().nbytes() // max(1, t.element_size()), str(func)))
        return out


def _largest_allocation(lv: LocalViewCells, views: torch.Tensor) -> tuple[int, str]:
    with _Allocations() as rec:
        for v in views:
            lv.match(v)
    return max(rec.sizes)


def _numba_allocations(lv: LocalViewCells, views: torch.Tensor) -> tuple[int, int]:
    """Allocations and frees by numba's runtime during the matches (each array passed to a kernel
    counts one: its wrapper)."""
    from numba.core.runtime import _nrt_python, rtsys

    _nrt_python.memsys_enable_stats()
    try:
        before = rtsys.get_allocation_stats()
        for v in views:
            lv.match(v)
        after = rtsys.get_allocation_stats()
        return after.alloc - before.alloc, after.free - before.free
    finally:
        _nrt_python.memsys_disable_stats()


@pytest.mark.parametrize("name", ["pano ccw, coarse bound", "shifted, step 1"])
def test_search_working_set_does_not_grow_with_templates(name, monkeypatch):
    """The largest tensor any operation of a match allocates is the same with 4x the templates and never
    more than ``_CHUNK_PAIRS x 3`` (a chunk's pair indices) or ``_GATHER_CELLS`` (gathered cells) or the
    view's ``offsets x pixels`` per stream (its shifted copies); the numba kernel allocates nothing but
    the wrappers of its array arguments.
    The templates are near-threshold noise, so nearly every pair is a candidate (the search used to
    hold them all: ``templates x offsets`` indices and, on the tensor path, their cells)."""
    chunk, gather = 256, 2048
    monkeypatch.setattr(local_view, "_CHUNK_PAIRS", chunk)
    monkeypatch.setattr(local_view, "_GATHER_CELLS", gather)
    cfg = RatSLAMConfig(vt_match_threshold=0.05, **CONFIGS[name])
    ty, tx = cfg.template_y_size, cfg.template_x_size
    n_off = len(_offsets(cfg))
    g = torch.Generator().manual_seed(5)
    store = _noise_views(g, 1200, 2, ty, tx, 0.2, torch.float32)
    views = torch.cat([_noise_views(g, 2, 2, ty, tx, 0.2, torch.float32), store[[5, 1100]]])
    largest, numba_allocs = {}, {}
    for count in (300, 1200):
        lv = LocalViewCells(cfg, 2)
        for i in range(count):
            lv._add(store[i], torch.ones(2, dtype=torch.bool))
        lv.match(views[0])  # compile / warm up
        largest[count] = _largest_allocation(lv, views)
        if lv.backend == "numba":
            numba_allocs[count] = _numba_allocations(lv, views)
    bound = max(3 * chunk, gather, 2 * n_off * ty * tx)
    assert largest[1200][0] == largest[300][0], largest
    if numba_allocs:  # the argument wrappers only: as many with 4x the templates, all freed
        assert numba_allocs[1200] == numba_allocs[300] and numba_allocs[300][0] == numba_allocs[300][1]
        assert numba_allocs[300][0] <= 20 * len(views)
    assert largest[1200][0] <= bound, (largest, bound)
    assert 1200 * n_off > 4 * bound  # the old search's pair list would not fit


# --------------------------------------------------------------------------------- bad inputs
def test_bad_views_and_masks_are_refused_and_change_nothing():
    """Wrong types, dtypes, shapes and non-finite values of ``view``, ``allow_create`` and ``active``
    raise naming the argument; the module's state is unchanged afterwards."""
    cfg = RatSLAMConfig(vt_match_threshold=0.05, **CONFIGS["shifted, step 1"])
    lv = LocalViewCells(cfg, 2)
    g = torch.Generator().manual_seed(6)
    good = _noise_views(g, 1, 2, cfg.template_y_size, cfg.template_x_size, 0.2, torch.float32)[0]
    lv.step_view(good)
    before = {k: v.clone() for k, v in lv.state_dict().items()}
    nan = good.clone()
    nan[1, 0, 0] = float("nan")
    inf = good.clone()
    inf[0, 2, 3] = float("inf")
    bad_views = [
        (good.tolist(), TypeError, "view must be a torch.Tensor"),
        ((good * 255).to(torch.uint8), TypeError, "view has dtype torch.uint8"),
        (good[:1], ValueError, r"view has shape \(1, 4, 24\), expected \(2, 4, 24\)"),
        (good[:, :, :20], ValueError, "view has shape"),
        (good[0], ValueError, "view has shape"),
        (nan, ValueError, "view contains NaN or inf"),
        (inf, ValueError, "view contains NaN or inf"),
    ]
    refused = 0
    for view, err, msg in bad_views:
        for call in (lv.match, lv.step_view):
            with pytest.raises(err, match=msg):
                call(view)
            refused += 1
    bad_masks = [
        (torch.tensor([1, 0]), TypeError, "must be a bool tensor, got torch.int64"),
        ([True, False], TypeError, "must be a bool tensor, got list"),
        (torch.tensor([True]), ValueError, r"has shape \(1,\), expected \(2,\)"),
        (torch.ones(2, 1, dtype=torch.bool), ValueError, "has shape"),
    ]
    for mask, err, msg in bad_masks:
        for name in ("allow_create", "active"):
            with pytest.raises(err, match=f"LocalViewCells.step_view: {name} {msg}"):
                lv.step_view(good, **{name: mask})
            refused += 1
    assert refused == 22
    after = lv.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    out = lv.step_view(good + 0.0, allow_create=torch.tensor([True, False]))  # valid input still works
    assert out["template_id"].tolist() == [0, 0]


# ------------------------------------------------------------------------------ long-run study
def _study():
    spec = importlib.util.spec_from_file_location("study_long_run", ROOT / "benchmarks" / "study_long_run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
@pytest.mark.parametrize(
    ("preset", "steps", "texture"), [("maze", 6000, "smooth"), ("virtual_tour", 1500, "noise")]
)
def test_long_run_memory_grows_with_the_state_only(preset, steps, texture, backend):
    """Shortened long-run studies (a new place every 4th step): the panoramic maze preset on the README
    study's smooth frames, and the shifted 128x32 virtual_tour preset on pixel-noise frames, where
    nearly every (template, offset) pair is a candidate (and every frame a new template: the unshifted
    comparison is skipped). From the end of the first window (kernels compiled) on, resident memory and
    its peak within every window stay within 3 times the final state's bytes (capacity doubling keeps
    at most 2x, a growing copy briefly 3x) plus 48 MB of allocator slack above the first window's. A
    search that holds every candidate pair's compared cells at once, as the tensor path once did, needs
    about 50 KB per virtual_tour template per copy: several hundred MB here. Also checks the study's
    bookkeeping and that it refuses bad arguments."""
    study = _study()
    with pytest.raises(ValueError, match="novel_every=0"):
        study.run_study(steps=10, novel_every=0)
    with pytest.raises(ValueError, match="texture='sand'"):
        study.run_study(steps=10, texture="sand")
    result = study.run_study(
        steps=steps, novel_every=4, record_every=250, preset=preset, progress=False, texture=texture
    )
    rec = result["records"]
    assert [r["step"] for r in rec] == list(range(250, steps + 1, 250))
    assert rec[-1]["templates"] >= 0.9 * steps / 4  # at least the new places
    assert result["config"]["backend"] == ("numba" if backend == "numba" else "torch")
    state = result["state_bytes"]
    assert 0 < state / rec[-1]["templates"] < 64 * 1024
    allowed = 3 * state / 2**20 + 48
    for r in rec[1:]:
        assert r["rss_mb"] - rec[0]["rss_mb"] <= allowed, (r, allowed)
        assert r["peak_mb"] - rec[0]["rss_mb"] <= allowed, (r, allowed)
