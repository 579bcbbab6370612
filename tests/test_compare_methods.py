"""scripts/compare_methods.py: one tiny rendered flight through simulate, track (two
methods) and the comparison; and its pooling and target rules on known numbers."""

from __future__ import annotations

import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skygraph.config import load_site
from skygraph.outputs import read_target_csv, write_csv, write_target_csv

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "compare_methods.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("compare_methods", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["compare_methods"] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


cm = _load_script()


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """The --quick run (hover, 13 m, 640 px, 15 frames; pnp and smoother): (json, stdout, dir)."""
    directory = tmp_path_factory.mktemp("compare")
    out = directory / "compare.json"
    done = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--scratch", str(directory / "scratch"),
                           "--out", str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(out.read_text()), done.stdout, directory


@pytest.mark.slow
def test_quick_run_tracks_one_flight_with_two_methods_within_centimetres(quick):
    data, _, _ = quick
    assert [c["name"] for c in data["cases"]] == ["hover_13m"]
    case = data["cases"][0]
    assert set(case["methods"]) == {"pnp", "smoother"}
    for name, record in case["methods"].items():
        roller = record["targets"]["roller1"]
        # 13 m over 5 cm-surveyed markers at 640 px: centimetres, not decimetres.
        assert 0 < roller["horizontal_cm"]["p50"] < 10, (name, roller)
        assert roller["horizontal_cm"]["p50"] <= roller["horizontal_cm"]["p95"] <= roller["horizontal_cm"]["max"]
        assert record["time_s"]["process_wall"] > 0 and record["time_s"]["process_cpu"] > 0
    assert case["methods"]["smoother"]["estimates_from"] == "smoother"
    assert case["methods"]["pnp"]["targets"]["roller1"]["calibration"] is None  # pnp states no sigma
    assert 0 < case["methods"]["smoother"]["targets"]["roller1"]["calibration"]["axis_2sigma"] <= 1


@pytest.mark.slow
def test_coverage_counts_the_truths_in_view_frames(quick):
    data, _, directory = quick
    truth = read_target_csv(directory / "scratch" / "hover_13m" / "flight" / "truth" / "roller1.csv")
    estimate = read_target_csv(directory / "scratch" / "hover_13m" / "pnp" / "roller1.csv")
    visible = set(truth["frame"][truth["visible"] == 1].astype(int))
    roller = data["cases"][0]["methods"]["pnp"]["targets"]["roller1"]
    assert roller["n_in_view"] == len(visible)
    assert roller["n_covered"] == len(visible & set(estimate["frame"].astype(int)))
    assert roller["coverage"] == pytest.approx(roller["n_covered"] / roller["n_in_view"], abs=1e-4)
    assert roller["update_rate_hz"] == pytest.approx(25.0 * len(estimate) / len(truth), abs=1e-6)


@pytest.mark.slow
def test_targets_are_judged_on_the_pooled_numbers_they_report(quick):
    data, stdout, _ = quick
    hover = data["pooled"]["hover"]
    target = data["targets"]["smoother_p95_vs_pnp"]["hover"]
    assert target["smoother_p95_cm"] == hover["smoother"]["horizontal_cm"]["p95"]
    assert target["met"] == (target["smoother_p95_cm"] <= 0.5 * target["pnp_p95_cm"])
    one_sigma = data["targets"]["smoother_1sigma_containment"]["hover"]
    assert one_sigma["met"] == (0.60 <= hover["smoother"]["calibration"]["axis_1sigma"] <= 0.76)
    # filter was not run: its target cannot be judged, and says so rather than pass.
    assert data["targets"]["filter_between_pnp_and_smoother"]["met"] is None
    assert "| method | hover p50 (cm) | hover p95 (cm) | hover coverage | hover 1σ |" in stdout


@pytest.mark.slow
def test_plots_are_written_beside_the_json(quick):
    data, _, directory = quick
    for name in data["plots"].values():
        assert (directory / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


@pytest.mark.slow
def test_survey_errors_are_the_site_files_distances(quick):
    data, _, directory = quick
    flight = directory / "scratch" / "hover_13m" / "flight"
    truth = {m.marker_id: m.site_t_marker for m in load_site(flight / "truth" / "site_true.yaml").feature_markers}
    survey = {m.marker_id: m.site_t_marker for m in load_site(flight / "site.yaml").feature_markers}
    record = data["cases"][0]["feature_markers"]
    # skygraph track --method smoother writes features.csv: its markers are scored too.
    assert record["smoother_source"].endswith("features.csv") and record["note"] is None
    assert record["smoother_horizontal_rms_cm"] is not None
    for marker in record["markers"]:
        delta = survey[marker["marker_id"]] - truth[marker["marker_id"]]
        assert marker["survey"]["3d_cm"] == pytest.approx(100 * np.linalg.norm(delta), abs=1e-3)


@pytest.mark.slow
def test_smoother_feature_markers_are_compared_when_features_csv_exists(quick, tmp_path):
    _, _, directory = quick
    flight = directory / "scratch" / "hover_13m" / "flight"
    truth = load_site(flight / "truth" / "site_true.yaml").feature_markers
    smoother = tmp_path / "smoother"
    smoother.mkdir()
    offset = np.array([0.03, -0.04, 0.01])  # 5 cm horizontally
    write_csv(smoother / "features.csv", ("marker_id", "x", "y", "z"),
              [(m.marker_id, *(m.site_t_marker + offset)) for m in truth[:3]])
    record = cm.feature_marker_record(flight, smoother)
    estimated = [m for m in record["markers"] if "smoother" in m]
    assert [m["marker_id"] for m in estimated] == [m.marker_id for m in truth[:3]]
    assert all(m["smoother"]["horizontal_cm"] == pytest.approx(5.0) for m in estimated)
    assert record["smoother_horizontal_rms_cm"] == pytest.approx(5.0)


def test_pooling_counts_frames_not_shares(tmp_path, rng):
    truth_rows = [(i / 25, i, 0.0, 0.0, 1.1, int(i < 8)) for i in range(10)]
    write_csv(tmp_path / "truth.csv", ("t", "frame", "x", "y", "z", "visible"), truth_rows)
    frames = [0, 1, 2, 9]  # three of the eight in-view frames, and one out of view
    error = rng.normal(0, 0.02, (4, 3))
    write_target_csv(tmp_path / "est.csv", np.array(frames) / 25, frames, error + [0, 0, 1.1], np.full((4, 3), 0.02))
    run = cm.read_target_run(tmp_path / "est.csv", tmp_path / "truth.csv")
    assert (run.n_in_view, run.n_covered) == (8, 3)
    np.testing.assert_allclose(run.error_xyz_m, error, atol=1e-6)

    full = cm.TargetRun(np.zeros((2, 3)) + 0.01, np.full((2, 3), 0.02), 2, 2)
    pooled = cm.accuracy_record([run, full])
    assert pooled["coverage"] == pytest.approx(5 / 10)  # not the mean of 3/8 and 2/2
    horizontal = np.concatenate([np.hypot(error[:, 0], error[:, 1]), np.full(2, math.hypot(0.01, 0.01))])
    assert pooled["horizontal_cm"]["p95"] == pytest.approx(100 * np.percentile(horizontal, 95), abs=1e-3)
    assert pooled["calibration"]["n"] == 6


def _pooled(p95: dict[str, float], one_sigma: float = 0.7, two_sigma: float = 0.95) -> dict:
    record = {"n_covered": 10, "n_in_view": 10, "coverage": 1.0, "calibration": None}
    out = {}
    for mode in ("hover", "follow"):
        out[mode] = {name: {**record, "horizontal_cm": {"p95": value}} for name, value in p95.items()}
        out[mode]["smoother"]["calibration"] = {"axis_1sigma": one_sigma, "axis_2sigma": two_sigma}
    return out


def test_target_rules_at_their_boundaries():
    met = cm.issue_targets(_pooled({"pnp": 4.0, "filter": 3.0, "smoother": 2.0, "smoother_online": 3.0}))
    assert met["smoother_p95_vs_pnp"]["met"] is True  # exactly half
    assert met["filter_between_pnp_and_smoother"]["met"] is True
    assert met["online_within_1_5x_smoother"]["met"] is True  # exactly 1.5 x
    assert met["filter_rts_between_pnp_and_smoother"]["met"] is None  # not run

    missed = cm.issue_targets(_pooled({"pnp": 4.0, "filter": 4.5, "smoother": 2.1, "smoother_online": 3.2},
                                      one_sigma=0.77, two_sigma=0.89))
    for name in ("smoother_p95_vs_pnp", "filter_between_pnp_and_smoother", "online_within_1_5x_smoother",
                 "smoother_1sigma_containment", "smoother_2sigma_containment"):
        assert missed[name]["met"] is False, name
    assert cm.issue_targets(_pooled({"pnp": 4.0, "smoother": 2.0}, one_sigma=0.59))[
        "smoother_1sigma_containment"]["met"] is False


def test_a_mode_that_misses_fails_the_target():
    pooled = _pooled({"pnp": 4.0, "smoother": 1.0})
    pooled["follow"]["smoother"]["horizontal_cm"]["p95"] = 3.0
    target = cm.issue_targets(pooled)["smoother_p95_vs_pnp"]
    assert (target["hover"]["met"], target["follow"]["met"], target["met"]) == (True, False, False)


def test_resume_reuses_only_the_same_command_line(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    step = cm.Step(("track", "a"), 0, 1.5, 1.0)
    (out / cm.STEP_RECORD).write_text(json.dumps(step.to_dict()))
    assert cm._reusable(out, ["track", "a"]).wall_s == 1.5
    assert cm._reusable(out, ["track", "b"]) is None
    shutil.rmtree(out)
    assert cm._reusable(out, ["track", "a"]) is None


def test_like_for_like_numbers_use_only_the_frames_pnp_estimated():
    frames = np.arange(10)
    # The smoother's error grows with the frame; pnp answered only frames 0-4.
    smoother = cm.TargetRun(np.column_stack([frames * 0.01, np.zeros((10, 2))]), np.full((10, 3), 0.05), 10, 10,
                            frames)
    pnp = cm.TargetRun(np.full((5, 3), 0.02), np.full((5, 3), np.nan), 10, 5, frames[:5])
    record = {"targets": {"roller1": {"update_rate_hz": 25.0}}, "time_s": {"process_wall": 1.0, "process_cpu": 1.0}}
    result = cm.CaseResult(cm.Case("follow", 13.0, 1), record={"methods": {"pnp": record, "smoother": record}},
                           runs={"pnp": {"roller1": pnp}, "smoother": {"roller1": smoother}})
    methods = tuple(m for m in cm.METHODS if m.name in ("pnp", "smoother"))
    pooled = cm.pooled_records([result], methods)["follow"]
    assert pooled["smoother"]["horizontal_cm"]["p95"] == pytest.approx(100 * np.percentile(frames * 0.01, 95))
    on_pnp = pooled["smoother"]["horizontal_cm_on_pnp_frames"]
    assert on_pnp["n"] == 5 and on_pnp["p95"] == pytest.approx(100 * np.percentile(frames[:5] * 0.01, 95))
    assert (pooled["pnp"]["coverage"], pooled["smoother"]["coverage"]) == (0.5, 1.0)


def test_detector_params_reach_track_and_keep_their_runs_apart(tmp_path):
    params = tmp_path / "subpix.yaml"
    smoother = next(m for m in cm.METHODS if m.name == "smoother")
    argv = cm.track_argv(tmp_path / "flight", tmp_path / "out", smoother, params)
    assert argv[argv.index("--params") + 1] == str(params)
    assert "--params" not in cm.track_argv(tmp_path / "flight", tmp_path / "out", smoother)
    assert (cm.track_dir_name(smoother, None), cm.track_dir_name(smoother, params)) == ("smoother", "smoother@subpix")
