"""The thesis's multisession studies (:mod:`torchrl_ratslam.experiments.multisession_studies`) against the
acceptance bounds: the multisession map within 1 % of the tour's extent of the single-session map (ICP onto
its links), experience counts within 2 % of the single session's, and, without operation (iii), at least
10 % more experiences than the full merge; and the studies as hydra runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from torchrl_ratslam.experiments import multisession_studies as studies
from torchrl_ratslam.multisession import study_arguments


def test_lab_tour_multisession_meets_the_bounds():
    out = studies.run_study(laps=2.0, fps=5.0, tour="lab")
    res = studies.study_results("lab", out)
    single, multi = res["single"]["experiences"], res["multisession"]["experiences"]
    assert len(out["multisession"].events) == 1  # session 2 merged once, on the shared line
    assert abs(multi - single) <= 0.02 * single
    assert res["ablation"]["experiences"] >= 1.10 * multi
    assert res["multisession"]["icp_links_m"] <= 0.01 * res["extent_m"]
    assert res["extent_m"] == pytest.approx(6.5, abs=0.05)  # x from 1 m to 7.5 m
    assert res["within_1_percent"] and res["count_within_2_percent"] and res["ablation_10_percent_more"]
    # the stage snapshots: the partial map before the merge is smaller than the merged map right after
    st = out["multisession_stages"]
    assert st.frame == res["merges"]["multisession"][0][0]
    assert len(st.before["nodes"]) < len(st.after["nodes"])
    assert st.after["templates"] == st.before["templates"] + res["session1"]["templates"]  # Eq. 4.1
    table = studies.study_table(res)
    assert f"| multisession | {multi} |" in table and "| without operation (iii) |" in table


@pytest.mark.slow
def test_virtual_tour_multisession_meets_the_bounds():
    res = studies.study_results("virtual", studies.run_study(laps=3.0, fps=5.0, tour="virtual"))
    assert res["within_1_percent"] and res["count_within_2_percent"] and res["ablation_10_percent_more"]


@pytest.mark.slow
def test_five_rat_sessions_merge_in_turn():
    res = studies.study_results("rat", studies.run_sessions(fps=5.0))
    assert [len(ev) for ev in res["merges"]] == [1, 1, 1, 1]  # every later session merged
    assert res["within_1_percent"] and res["count_within_2_percent"]


@pytest.mark.parametrize(
    "study, key",
    [
        ({"tour": "moon"}, "study.tour"),
        ({"tour": "lab", "laps": 0}, "study.laps"),
        ({"tour": "lab", "laps": 2.0, "sessions": 3}, "unknown key"),
        ({"tour": "rat", "sessions": 1}, "study.sessions"),
        ({"tour": "lab", "start": 1.5}, "study.start"),
    ],
)
def test_study_configs_are_checked(study, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        study_arguments(study)


def test_hydra_run_writes_the_study_outputs(tmp_path):
    env = {**os.environ, "PYTHONWARNINGS": "ignore::UserWarning"}
    cmd = [
        sys.executable,
        "-m",
        "torchrl_ratslam",
        "+experiment=multisession",
        "study=virtual_tour",
        "study.laps=1.0",
        f"hydra.run.dir={tmp_path}",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["study"] == "virtual" and res["merges"]["multisession"]  # session 2 merged
    assert {"results.md", "maps.png", "stages.png"} <= {p.name for p in tmp_path.iterdir()}
    assert "acceptance:" in r.stdout
    bad = subprocess.run([*cmd[:4], "study.tour=moon"], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert bad.returncode != 0 and "study.tour" in bad.stderr
