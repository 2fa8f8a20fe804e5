"""The thesis's multisession studies (``benchmarks/study_multisession.py``) against the acceptance bounds:
the multisession map within 1 % of the tour's extent of the single-session map (ICP onto its links),
experience counts within 2 % of the single session's, and, without operation (iii), at least 10 % more
experiences than the full merge."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _study():
    spec = importlib.util.spec_from_file_location(
        "study_multisession", ROOT / "benchmarks" / "study_multisession.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _exps(slam) -> int:
    return int(slam.num_exps)


def test_lab_tour_multisession_meets_the_bounds():
    out = _study().run_study(laps=2.0, fps=5.0, tour="lab")
    single, multi, ablation = (
        _exps(out["single"]),
        _exps(out["multisession"].slam),
        _exps(out["ablation"].slam),
    )
    assert len(out["multisession"].events) == 1  # session 2 merged once, on the shared line
    assert abs(multi - single) <= 0.02 * single
    assert ablation >= 1.10 * multi
    assert out["multisession_path_rmse"] <= 0.01 * out["extent"]
    assert out["extent"] == pytest.approx(6.5, abs=0.05)  # x from 1 m to 7.5 m


@pytest.mark.slow
def test_virtual_tour_multisession_meets_the_bounds():
    out = _study().run_study(laps=3.0, fps=5.0, tour="virtual")
    single, multi, ablation = (
        _exps(out["single"]),
        _exps(out["multisession"].slam),
        _exps(out["ablation"].slam),
    )
    assert abs(multi - single) <= 0.02 * single
    assert ablation >= 1.10 * multi
    assert out["multisession_path_rmse"] <= 0.01 * out["extent"]


@pytest.mark.slow
def test_five_rat_sessions_merge_in_turn():
    out = _study().run_sessions(fps=5.0)
    assert [len(ev) for ev in out["events"]] == [1, 1, 1, 1]  # every later session merged
    multi, single = out["sessions"][-1][0], _exps(out["single"])
    assert abs(multi - single) <= 0.02 * single
    assert out["multisession_path_rmse"] <= 0.01 * out["extent"]
