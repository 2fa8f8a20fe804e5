"""Parameter tuning (thesis 4.2.5): the Eq. 4.10 / 4.11 objective against hand-worked values, the symmetric
ICP error against closed forms, failure scoring, the tour settings' validation, populations against separate
runs, and the hydra Optuna sweep end to end (outputs, determinism, the population launcher)."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from torchrl_ratslam.experiments.tuning import TuneSettings, evaluate, run_population, tour_data
from torchrl_ratslam.ratslam import RatSLAMConfig
from torchrl_ratslam.ratslam.icp import icp
from torchrl_ratslam.ratslam.tuning import (
    FAILURE_SCORE,
    map_error,
    ratio_penalty,
    regularised_error,
    score_map,
)

REPO = Path(__file__).resolve().parent.parent
SMALL = {"laps": 0.5, "fps": 2.0, "height": 32, "width": 128, "progress": False}


def _square(half: float, n_side: int = 400) -> np.ndarray:
    """The closed square path of half-side ``half`` around the origin, ``4 * n_side`` points in order."""
    c = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    return np.concatenate([np.linspace(c[i], c[(i + 1) % 4], n_side, endpoint=False) for i in range(4)])


RING = [[0, 1], [1, 2], [2, 3], [3, 0]]


# ------------------------------------------------------------------------------ Eq. 4.11's factors
@pytest.mark.parametrize(
    "templates, exps, band, printed",
    [
        (7, 10, 0.0, 0.2),  # R = 0.7: inside the band; printed: max(0.2, 0.2)
        (5, 10, 0.0, 0.4),  # R = a exactly: 0; printed: b - R = 0.4
        (9, 10, 0.0, 0.4),  # R = b exactly
        (12, 10, 0.3, 0.7),  # R = 1.2: 1.2 - 0.9; printed 1.2 - 0.5
        (1, 10, 0.4, 0.8),  # R = 0.1: 0.5 - 0.1; printed 0.9 - 0.1
        (0, 4, 0.5, 0.9),  # no template at all
    ],
)
def test_ratio_penalty_hand_worked(templates, exps, band, printed):
    assert ratio_penalty(templates, exps) == pytest.approx(band, abs=1e-12)
    assert ratio_penalty(templates, exps, form="printed") == pytest.approx(printed, abs=1e-12)


def test_regularised_error_closed_form():
    # R = 9 / 90 = 0.1: penalty 0.4; log10(90 + 10) = 2  ->  0.3 * 1.4 * 2
    assert regularised_error(0.3, 9, 90) == pytest.approx(0.84, abs=1e-12)
    # inside the band only the node count counts: log10(990 + 10) = 3
    assert regularised_error(0.5, 700, 990) == pytest.approx(1.5, abs=1e-12)
    # a custom band [0.2, 0.4] with R = 0.7: penalty 0.3, log10(20) = 1.30103
    assert regularised_error(1.0, 7, 10, a=0.2, b=0.4) == pytest.approx(1.3 * math.log10(20), abs=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"templates": -1, "experiences": 3}, "templates"),
        ({"templates": 1, "experiences": 0}, "experiences"),
        ({"templates": 1, "experiences": 3, "a": 0.9, "b": 0.5}, "a <= b"),
        ({"templates": 1, "experiences": 3, "form": "typo"}, "form"),
        ({"templates": 1.5, "experiences": 3}, "templates"),
    ],
)
def test_ratio_penalty_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ratio_penalty(**kwargs)


def test_regularised_error_rejects_nan():
    with pytest.raises(ValueError, match="icp_error"):
        regularised_error(float("nan"), 3, 4)


# ------------------------------------------------------------------------------ the ICP error
def test_map_error_is_zero_for_a_moved_and_turned_copy():
    sq = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    c, s = math.cos(2.5), math.sin(2.5)  # 143 degrees: needs the rotated ICP starts
    moved = sq @ np.array([[c, -s], [s, c]]).T + [7.0, -3.0]
    assert map_error(moved, RING, _square(1.0)) < 0.005


def test_map_error_of_concentric_squares_matches_the_closed_form():
    # inner square (half-side 1) against the true path (half-side 1.1): every map point is 0.1 from the
    # path; path points are 0.1 away except within 0.1 of a corner, sqrt(x^2 + 0.01) there. Mean square
    # path -> map: (2.0 * 0.01 + 2 * (0.1^3 / 3 + 0.01 * 0.1)) / 2.2 per side.
    inner = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    back = (2.0 * 0.01 + 2 * (0.1**3 / 3 + 0.001)) / 2.2
    expected = math.sqrt(0.5 * (0.01 + back))
    assert map_error(inner, RING, _square(1.1)) == pytest.approx(expected, abs=2e-3)


def test_map_error_charges_a_collapsed_map():
    truth = _square(1.0)
    piece = np.array([[-1.0, -1.0], [-0.5, -1.0], [0.0, -1.0]])  # a quarter of one side, on the path
    one_way = icp(piece, truth).rmse
    assert one_way < 0.01  # the one-way RMSE of the thesis calls this map perfect
    # the way back: most of the 8 m path is about a metre or more from the piece
    assert map_error(piece, [[0, 1], [1, 2]], truth) > 0.7


def test_map_error_rejects_bad_shapes():
    with pytest.raises(ValueError, match="nodes"):
        map_error(np.zeros((4,)), [], _square(1.0))
    with pytest.raises(ValueError, match="truth"):
        map_error(np.eye(3), [[0, 1], [1, 2]], np.zeros((2, 2)))


def test_score_map_failures_get_the_failure_score():
    truth = _square(1.0)
    bad = np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 1.0]])
    s = score_map(bad, [[0, 1], [1, 2]], 2, truth)
    assert s.failed.startswith("non-finite") and s.objective == FAILURE_SCORE and math.isnan(s.icp_error)
    s = score_map(np.zeros((2, 3)), [[0, 1]], 2, truth, failure_score=55.0)
    assert s.failed == "only 2 experiences (at least 3 are needed)" and s.objective == 55.0
    assert json.loads(json.dumps(s.to_dict()))["icp_error"] is None


def test_score_map_combines_error_ratio_and_count():
    inner = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    s = score_map(inner, RING, templates=1, truth=_square(1.1))  # R = 0.25: penalty 0.25
    assert s.ratio == 0.25
    assert s.objective == pytest.approx(s.icp_error * 1.25 * math.log10(14), rel=1e-12)


# ------------------------------------------------------------------------------ settings and tours
@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"tours": ("nowhere",)}, "tune.tours"),
        ({"tours": ()}, "tune.tours"),
        ({"tours": "lab_eight"}, "tune.tours"),
        ({"test_tours": ("x",)}, "tune.test_tours"),
        ({"laps": 0}, "tune.laps"),
        ({"fps": -1.0}, "tune.fps"),
        ({"height": 10.5}, "tune.height"),
        ({"odometry": "lidar"}, "tune.odometry"),
        ({"penalty": "none"}, "tune.penalty"),
        ({"objective": "max"}, "tune.objective"),
        ({"a": 0.9, "b": 0.5}, "tune.a"),
        ({"failure_score": float("inf")}, "tune.failure_score"),
    ],
)
def test_tune_settings_name_the_bad_key(kwargs, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        TuneSettings(**kwargs)


def test_tune_settings_refuse_unknown_keys():
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['lapz'\]"):
        TuneSettings.from_dict({"lapz": 2})


# ------------------------------------------------------------------------------ running parameter sets
def test_failing_parameter_sets_are_scored_not_raised():
    s = TuneSettings(tours=("lab_small_ccw",), **SMALL)
    base = RatSLAMConfig.from_preset("virtual_tour")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        # a template wider than the 128-column image: RatSLAM refuses the first frame
        res = evaluate([base.replace(template_x_size=256), base.replace(template_x_size=64)], s)
    assert res[0].failed and res[0].objective == FAILURE_SCORE
    assert "smaller than the template" in res[0].tours["lab_small_ccw"].failed
    assert not res[1].failed and res[1].objective < 10.0 and math.isfinite(res[1].unregularised)


def test_population_equals_separate_runs():
    data = tour_data("lab_small_ccw", 0.5, 2.0, 32, 128)
    base = RatSLAMConfig.from_preset("virtual_tour").replace(template_x_size=64, template_y_size=16)
    cfgs = [
        base.replace(vt_match_threshold=0.02, exp_delta_pc_threshold=1.0),
        base.replace(vt_match_threshold=0.2, pc_vt_inject_energy=0.5, vtrans_scaling=40.0),
        base.replace(vt_shift_match=3),  # differs in a key that cannot vary per stream: its own group
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        together = run_population(cfgs, data, "visual")
        alone = [run_population([c], data, "visual")[0] for c in cfgs]
    for a, b in zip(together, alone):
        assert a.failed is None and a.templates == b.templates
        np.testing.assert_array_equal(a.edges, b.edges)
        np.testing.assert_allclose(a.nodes, b.nodes, rtol=0, atol=1e-6)
    assert together[0].templates > together[1].templates  # the thresholds really differ


# ------------------------------------------------------------------------------ the hydra sweep
def _sweep(tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable,
        "-m",
        "torchrl_ratslam.tune",
        "-m",
        f"hydra.sweep.dir={tmp}",
        "hydra.sweeper.n_trials=4",
        "hydra.sweeper.n_jobs=2",
        "hydra.sweeper.sampler.n_startup_trials=2",
        "tune.laps=0.5",
        "tune.fps=2.0",
        "tune.height=32",
        "tune.width=128",
        "tune.progress=false",
        "tune.test_tours=[lab_small_cw]",
        "ratslam.template_y_size=16",
        "ratslam.template_x_size=choice(32,64)",  # a sweep override replaces the config's range
        *extra,
    ]
    env = {**os.environ, "PYTHONWARNINGS": "ignore::UserWarning"}
    return subprocess.run(cmd, cwd=tmp.parent, capture_output=True, text=True, env=env, timeout=300)


def _trials(sweep: Path) -> list[dict]:
    with open(sweep / "trials.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("launcher", ["basic", "population"])
def test_sweep_writes_best_preset_and_reports(tmp_path, launcher):
    sweep = tmp_path / "sweep"
    r = _sweep(sweep, f"hydra/launcher={launcher}")
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _trials(sweep)
    assert len(rows) == 4
    objectives = [float(t["objective"]) for t in rows]
    best = yaml.safe_load((sweep / "best_preset.yaml").read_text())
    cfg = RatSLAMConfig.from_dict(best)  # a ready-to-use preset: every field, valid
    i = int(np.argmin(objectives))
    assert cfg.vt_match_threshold == pytest.approx(float(rows[i]["vt_match_threshold"]))
    assert cfg.template_x_size == int(rows[i]["template_x_size"])
    gen = json.loads((sweep / "generalisation.json").read_text())
    assert gen["best_trial"] == i and gen["best_objective"] == pytest.approx(min(objectives))
    splits = {n: v["split"] for n, v in gen["tours"].items()}
    assert splits == {"lab_small_ccw": "train", "lab_small_cw": "test"}
    # the re-evaluated tuned set scores what its trial scored (the same tour, the same parameters)
    assert gen["tours"]["lab_small_ccw"]["tuned"]["objective"] == pytest.approx(min(objectives), rel=1e-9)
    assert (sweep / "objective_history.png").stat().st_size > 1000
    assert (sweep / "maps.png").stat().st_size > 1000
    assert "| lab_small_cw | test |" in (sweep / "generalisation.md").read_text()
    opt = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert opt["best_value"] == pytest.approx(min(objectives))


def test_sweep_is_deterministic_and_the_launchers_agree(tmp_path):
    runs = []
    for name, launcher in (("a", "basic"), ("b", "basic"), ("c", "population")):
        sweep = tmp_path / name
        r = _sweep(sweep, f"hydra/launcher={launcher}")
        assert r.returncode == 0, r.stderr[-3000:]
        runs.append(_trials(sweep))
    assert runs[0] == runs[1]  # same seed: the same parameters and the same scores
    # a population runs as one batched RatSLAM, with the same results as one RatSLAM per trial
    assert runs[2] == runs[0]


def test_bad_tune_config_fails_before_any_trial(tmp_path):
    sweep = tmp_path / "bad"
    r = _sweep(sweep, "tune.odometry=sonar")
    assert r.returncode != 0 and "tune.odometry" in r.stderr
    assert not list(sweep.glob("*/trial.json"))


def test_an_invalid_sampled_value_is_a_failed_trial(tmp_path):
    from omegaconf import open_dict

    from torchrl_ratslam.tune import compose_tune_config, run_trials

    cfg = compose_tune_config([*(f"tune.{k}={v}" for k, v in SMALL.items()), "tune.tours=[lab_small_ccw]"])
    bad = compose_tune_config([*(f"tune.{k}={v}" for k, v in SMALL.items()), "tune.tours=[lab_small_ccw]"])
    with open_dict(bad):
        bad.ratslam.pc_vt_inject_energy = -1.0
    vals = run_trials([bad], [tmp_path / "0"], [["ratslam.pc_vt_inject_energy=-1.0"]], multirun=True)
    rec = json.loads((tmp_path / "0" / "trial.json").read_text())
    assert vals == [FAILURE_SCORE] and rec["failed"] and "pc_vt_inject_energy" in rec["error"]
    assert rec["params"] == {"pc_vt_inject_energy": -1.0}
    with pytest.raises(ValueError, match="pc_vt_inject_energy"):
        run_trials([bad], [tmp_path / "1"], [[]], multirun=False)
    assert cfg.hydra.sweeper.sampler.seed == 0


# ------------------------------------------------------------------------------ your own recordings
def _write_recording(root: Path, data: dict, with_pose: bool) -> tuple[Path, Path]:
    import cv2

    img_dir = root / "frames"
    img_dir.mkdir(parents=True)
    for i, im in enumerate(data["image"]):
        cv2.imwrite(str(img_dir / f"{i:04d}.png"), im)
    t = np.cumsum(data["dt"])
    cols = ["time", "vtrans", "vrot"] + (["x", "y", "th"] if with_pose else [])
    rows = [t, data["vtrans"], data["vrot"]] + ([*data["truth"].T] if with_pose else [])
    csv_path = root / "odometry.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in zip(*rows):
            w.writerow([repr(float(v)) for v in r])
    return img_dir, csv_path


@pytest.mark.parametrize("with_pose", [True, False])
def test_a_recording_scores_like_the_tour_it_records(tmp_path, with_pose):
    built_in = TuneSettings(tours=("lab_small_ccw",), odometry="wheel", **SMALL)
    data = built_in.data("lab_small_ccw")
    src, odo = _write_recording(tmp_path, data, with_pose)
    mine = TuneSettings(
        tours=("mine",),
        odometry="wheel",
        datasets={"mine": {"source": str(src), "odometry": str(odo)}},
        **SMALL,
    )
    rec = mine.data("mine")
    np.testing.assert_array_equal(rec["image"], data["image"])  # PNG is lossless
    if not with_pose:  # no true poses: the ground truth is the odometry integrated (exact here, up to frame)
        def spread(p):
            return np.linalg.norm(p[:, :2] - p[:1, :2], axis=1)

        np.testing.assert_allclose(spread(rec["truth"]), spread(data["truth"]), atol=1e-6)
    cfg = RatSLAMConfig.from_preset("virtual_tour", template_x_size=64, template_y_size=16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        a = evaluate([cfg], built_in)[0].tours["lab_small_ccw"]
        b = evaluate([cfg], mine)[0].tours["mine"]
    assert (a.templates, a.experiences) == (b.templates, b.experiences)
    assert b.icp_error == pytest.approx(a.icp_error, abs=1e-4)


def test_recordings_are_validated(tmp_path):
    with pytest.raises(ValueError, match=r"tune\.datasets\.x\.source"):
        TuneSettings(
            tours=("x",), datasets={"x": {"source": str(tmp_path / "no"), "odometry": str(tmp_path)}}
        )
    with pytest.raises(ValueError, match=r"tune\.datasets\.x = "):
        TuneSettings(tours=("x",), datasets={"x": {"video": "a.avi"}})
    with pytest.raises(ValueError, match="built-in tour"):
        TuneSettings(datasets={"lab_eight": {"source": str(tmp_path), "odometry": str(tmp_path)}})
