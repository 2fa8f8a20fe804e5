"""torchrl-ratslam against OpenRatSLAM's own output (``tests/data/openratslam``, see its README.md).

OpenRatSLAM's C++ classes were driven frame by frame on recorded inputs; these tests drive our pose cells
and experience map on the same inputs, in OpenRatSLAM's per-frame order (view template -> pose-cell
odometry -> experience-map odometry -> create / link / jump -> relaxation), with
``OPENRATSLAM_SEMANTICS`` (OpenRatSLAM's choices; the project's defaults differ for reasons given in
docs/fidelity.md). Axis mapping: our (x, y, th) = OpenRatSLAM's (pc_y, pc_x, pc_th). Both backends,
float32 and float64.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from openratslam_traces import TRACE_DIR, read_bin, read_ini, read_out

from torchrl_ratslam.ratslam import OPENRATSLAM_SEMANTICS, ExperienceMap, PoseCellNetwork

DIMS = np.array([21.0, 21.0, 36.0])
ODO_TRACES = ["circle", "figure_eight", "reverse", "rot_exact_cell", "rot_neg_2p3_cells"]
VIEW_TRACES = ["n9", "n10", "n11", "decay", "corridor", "corridor_offset", "loop_bias4pct", "loop_rad0.5"]
# In float32 a packet that sits exactly on a cell reads out as 17.9999999 or 18.0000001 instead of 18, and
# a template stores the truncated cell (as OpenRatSLAM does): these traces create templates there, so the
# float32 run injects one cell away from OpenRatSLAM's (float64) one; the others agree in float32 too.
F32_VIEW_TRACES = ["decay", "corridor_offset", "loop_bias4pct", "loop_rad0.5"]
# Every trace in float64 and float32 on the compiled kernels; the tensor path (float64) on the shorter
# traces, to keep the suite fast (its per-frame Python overhead is ~10x the kernels'; it equals the
# kernels to 1e-12 in float64 and 1e-6 in float32 step by step, tests/test_cpu_kernels.py).
TORCH_TRACES = {"reverse", "rot_exact_cell", "rot_neg_2p3_cells", "n9", "n10", "n11", "decay", "corridor"}


def _cases(traces: list[str], f32: list[str]) -> list[tuple[str, str, torch.dtype]]:
    cases = [(t, "numba", torch.float64) for t in traces] + [(t, "numba", torch.float32) for t in f32]
    return cases + [(t, "torch", torch.float64) for t in traces if t in TORCH_TRACES]


ODO_CASES = _cases(ODO_TRACES, ODO_TRACES)
VIEW_CASES = _cases(VIEW_TRACES, F32_VIEW_TRACES)


def _ids(cases) -> list[str]:
    return [f"{t}-{b}-{str(d)[-7:]}" for t, b, d in cases]
# OpenRatSLAM's translation loops drop a corner term at the torus seam (20-26 % of an edge cell's mass per
# step); the figure-eight's packet first reaches an edge cell at frame 443.
SEAM_FRAME = {"figure_eight": 443}
SEAM_BOUND = 1.5  # cells: the largest difference after the seam (measured 1.34)
TOL = {torch.float64: 1e-9, torch.float32: 2e-4}  # cells (float32: measured <= 4.2e-5)


def _config(ini: str):
    return read_ini(TRACE_DIR / ini).replace(**OPENRATSLAM_SEMANTICS)


def _ref_centres(out) -> np.ndarray:
    return np.stack([out["pc_y"], out["pc_x"], out["pc_th"]], axis=1)


def _torus_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(a - b) % DIMS
    return np.minimum(d, DIMS - d).max(axis=1)


def _scalar(x: float, dtype) -> torch.Tensor:
    return torch.tensor([x], dtype=dtype)


def _drive(name: str, ini: str, backend: str, dtype, with_map: bool):
    """Run one trace; per frame: centre (3,), injected energy, and (with the map) exp id, action code,
    experience and link counts. Returns the records and the map."""
    inp = read_bin(TRACE_DIR / f"{name}.bin")
    cfg = _config(ini)
    pc = PoseCellNetwork(cfg, 1, dtype=dtype, backend=backend)
    em = ExperienceMap(cfg, 1, dtype=dtype, backend=backend) if with_map else None
    rec = {k: [] for k in ("centre", "injected", "exp_id", "action", "num_exps", "num_links")}
    for i in range(inp.n):
        vt, rad = torch.tensor([int(inp.vt_id[i])]), _scalar(float(inp.vt_rad[i]), torch.float64)
        if inp.has_view[i]:
            pc.on_view_template(vt, rad)
        rec["injected"].append(float(pc.injected[0]) if inp.has_view[i] else 0.0)
        odo = [_scalar(float(v[i]), dtype) for v in (inp.vtrans, inp.vrot, inp.dt)]
        rec["centre"].append(pc.step(*odo)[0].double().numpy().copy())
        if em is not None:
            em.integrate_odometry(*odo)
            out = em.update(pc.centre, vt, rad.to(dtype), pc_vt_rad=pc.vt_delta_rad.to(dtype))
            # OpenRatSLAM's action codes: 0 none, 1 create node, 2 link/jump to an existing experience
            code = 1 if bool(out["new_exp"][0]) else (2 if bool(out["closed_loop"][0]) else 0)
            rec["exp_id"].append(int(out["exp_id"][0]))
            rec["action"].append(code)
            rec["num_exps"].append(int(em.num_exps[0]))
            rec["num_links"].append(int(em.num_links[0]))
    return {k: np.array(v) for k, v in rec.items()}, em


@pytest.mark.parametrize(("trace", "backend", "dtype"), ODO_CASES, ids=_ids(ODO_CASES))
def test_packet_centres_follow_openratslam_odometry(trace, backend, dtype):
    out = read_out(TRACE_DIR / f"pc_odo_{trace}.out")
    rec, _ = _drive(f"pc_odo_{trace}", "pc_odo.ini", backend, dtype, with_map=False)
    err = _torus_error(rec["centre"], _ref_centres(out))
    seam = SEAM_FRAME.get(trace, len(err))
    assert err[:seam].max() < TOL[dtype], f"frame {int(err[:seam].argmax())}: {err[:seam].max():.3g} cells"
    if seam < len(err):  # documented bound after OpenRatSLAM's seam loss starts
        assert err[seam:].max() < SEAM_BOUND
        assert err[seam:].max() > 0.1  # the deviation is real: if this fails, update docs/fidelity.md


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_above_one_cell_per_frame_we_move_the_commanded_distance(backend):
    """OpenRatSLAM's bilinear weights go negative above one cell per frame (``pc_odo_fast_1p5_cells``:
    15 m/s * 0.1 s = 1.5 cells), so its packet lags; ours sub-steps and moves 1.5 cells per frame."""
    inp = read_bin(TRACE_DIR / "pc_odo_fast_1p5_cells.bin")
    rec, _ = _drive("pc_odo_fast_1p5_cells", "pc_odo.ini", backend, torch.float64, with_map=False)
    ref = _ref_centres(read_out(TRACE_DIR / "pc_odo_fast_1p5_cells.out"))

    def speed(c: np.ndarray) -> np.ndarray:  # cells per frame in the x-y plane, over the first 40 frames
        d = np.diff(c[:40, :2], axis=0)
        d = (d + DIMS[:2] / 2) % DIMS[:2] - DIMS[:2] / 2
        return np.hypot(d[:, 0], d[:, 1])

    commanded = float(inp.vtrans[0] * inp.dt[0])  # pc_cell_x_size = 1 m
    assert commanded == pytest.approx(1.5)
    # medians: the read-out jitters (up to 0.24 cells in a frame), and wrapping at the seam adds jumps
    assert abs(np.median(speed(rec["centre"])) - commanded) < 0.03
    assert np.median(speed(ref)) < 1.35  # OpenRatSLAM's packet lags (measured 1.28 cells per frame)


@pytest.mark.parametrize(("trace", "backend", "dtype"), VIEW_CASES, ids=_ids(VIEW_CASES))
def test_scripted_views_pose_cells_and_experience_map(trace, backend, dtype):
    """Pose-cell centres, view-injection energies, and the experience-map decisions on every frame."""
    out = read_out(TRACE_DIR / f"pc_views_{trace}.out")
    rec, em = _drive(f"pc_views_{trace}", "pc_views.ini", backend, dtype, with_map=True)
    err = _torus_error(rec["centre"], _ref_centres(out))
    assert err.max() < TOL[dtype], f"frame {int(err.argmax())}: {err.max():.3g} cells"
    atol = 1e-12 if dtype == torch.float64 else 1e-6
    np.testing.assert_allclose(rec["injected"], out["injected"], atol=atol)
    for key in ("exp_id", "action", "num_exps", "num_links"):
        bad = np.nonzero(rec[key] != out[key])[0]
        assert bad.size == 0, f"{key} differs first at frame {bad[:1]}"
    # the map itself: every link (ends, length, heading, facing) and every experience pose
    ref_links, ref_exps = out["LINK"], out["EXP"]
    n = len(ref_links)
    np.testing.assert_array_equal(em.links(0).numpy(), ref_links[:, 1:3].astype(np.int64))
    geometry = torch.stack([em.link_d[0, :n], em.link_heading[0, :n], em.link_facing[0, :n]], 1)
    atol = 1e-9 if dtype == torch.float64 else 1e-4
    np.testing.assert_allclose(_diff(geometry.double().numpy(), ref_links[:, 3:6], [1, 2]), 0, atol=atol)
    poses = em.poses(0).double().numpy()
    np.testing.assert_allclose(_diff(poses, ref_exps[:, 1:4], [2]), 0, atol=atol)


def _diff(a: np.ndarray, b: np.ndarray, angles: list[int]) -> np.ndarray:
    """``a - b`` with the ``angles`` columns wrapped to ``[-pi, pi)``."""
    d = a - b
    d[:, angles] = (d[:, angles] + np.pi) % (2 * np.pi) - np.pi
    return d


def test_trace_totals_match_openratslam():
    """The run the fidelity table quotes (``pc_views_corridor_offset``): 73 experiences, 77 links,
    41 loop-closure jumps, in both engines."""
    out = read_out(TRACE_DIR / "pc_views_corridor_offset.out")
    rec, _ = _drive("pc_views_corridor_offset", "pc_views.ini", "torch", torch.float64, with_map=True)
    assert (rec["num_exps"][-1], rec["num_links"][-1], int((rec["action"] == 2).sum())) == (73, 77, 41)
    assert (out["num_exps"][-1], out["num_links"][-1], int((out["action"] == 2).sum())) == (73, 77, 41)
