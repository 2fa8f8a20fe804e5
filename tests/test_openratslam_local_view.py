"""Local view cells against OpenRatSLAM's own ``LocalViewMatch`` on recorded frames.

693 noisy rendered 64x256 frames (two laps of a small loop) through four OpenRatSLAM configs
(``tests/data/openratslam/lv_*.ini``): non-panoramic with step 1 and 2 (the step-2 one skips the unshifted
comparison), panoramic with ``vt_normalisation`` and panoramic with patch normalisation. Every frame, on
both backends and in float32 and float64: the template id equals OpenRatSLAM's; where a template matched,
``vt_rad`` equals OpenRatSLAM's (float64: bit-equal; float32: its float32 rounding) and the error agrees
(float64 to 1e-12, float32 to 1e-6; measured at most 4.3e-16 and 6.5e-8); where none matched, the
reported error is a lower bound of OpenRatSLAM's exhaustive best error, ``inf`` where OpenRatSLAM had no
candidate (``DBL_MAX``, or ``DBL_MAX / template size`` when every template failed the mean pre-filter;
here only frame 0).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from openratslam_traces import NO_TEMPLATE_ERR, TRACE_DIR, read_bin, read_ini, read_out

from torchrl_ratslam.ratslam import LocalViewCells

CONFIGS = ("nonpano", "nonpano_step2", "pano", "pano_patch")
ERR_TOL = {torch.float64: 1e-12, torch.float32: 1e-6}


@pytest.fixture(scope="module")
def frames():
    """The 693 frames (decoded once per module) as a uint8 tensor ``(N, 64, 256)``."""
    inp = read_bin(TRACE_DIR / "lv_labtour_noisy.bin.gz")
    assert inp.images is not None and bool(inp.has_image.all()) and inp.images.shape == (693, 64, 256)
    return torch.from_numpy(inp.images)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: the per-frame tensors are tiny, and a shared machine's spare cores are slower
    than none."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _run(frames: torch.Tensor, cfg, backend: str, dtype: torch.dtype):
    if backend == "numba":
        pytest.importorskip("numba")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # nonpano_step2: shift 5 is not a multiple of step 2 (intended)
        lv = LocalViewCells(cfg, 1, dtype=dtype, backend=backend)
    ids, rads, errs, new = [], [], [], []
    for i in range(frames.shape[0]):
        out = lv.step(frames[i : i + 1])
        ids.append(int(out["template_id"]))
        rads.append(float(out["vt_rad"]))
        errs.append(float(out["vt_error"]))
        new.append(bool(out["new_template"]))
    return np.array(ids), np.array(rads), np.array(errs), np.array(new)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("name", CONFIGS)
def test_local_view_matches_openratslam_trace(frames, name, backend, dtype):
    cfg = read_ini(TRACE_DIR / f"lv_{name}.ini")
    ref = read_out(TRACE_DIR / f"lv_labtour_noisy_{name}.out")
    ids, rads, errs, new = _run(frames, cfg, backend, dtype)
    assert len(ref["vt"]) == len(ids) == 693
    np.testing.assert_array_equal(ids, ref["vt"])  # 100 % of the frames
    r_err = ref["lv_err"]
    matched = r_err <= cfg.vt_match_threshold
    assert np.array_equal(~new, matched)
    assert 200 < matched.sum() < 693 and ref["vt"].max() > 50  # both outcomes, many templates
    # vt_rad: OpenRatSLAM's double (0 for non-panoramic configs), exactly or as its float32 rounding
    want = ref["vt_rad"][matched].astype(np.float32 if dtype == torch.float32 else np.float64)
    np.testing.assert_array_equal(rads[matched], want.astype(np.float64))
    assert np.all(rads[~matched] == 0.0)
    if cfg.vt_panoramic:
        assert np.count_nonzero(want) > 100  # turns are seen
    np.testing.assert_allclose(errs[matched], r_err[matched], rtol=0, atol=ERR_TOL[dtype])
    # unmatched: the reported error is a lower bound of OpenRatSLAM's best error (inf: no candidate)
    none = ~matched & (r_err > NO_TEMPLATE_ERR / 1e4)  # DBL_MAX, or DBL_MAX / size: mean pre-filter
    some = ~matched & ~none
    assert np.all(np.isinf(errs[none]))
    assert np.all(errs[some] <= r_err[some] + ERR_TOL[dtype])
    assert np.all(errs[some] > 0)
