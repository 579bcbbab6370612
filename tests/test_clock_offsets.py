"""Clock offsets and lever arms of GNSS logs (skygraph.estimation.clock_offset,
skygraph.paving.offsets): an offset recovered with an honest sigma, a lever arm removed,
the simulator's logs written with them, and bad values refused in one line.

Convention: video time = log time + offset (a fix the log stamps t was taken at t + offset)."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import gtsam
import numpy as np
import pytest

from skygraph.cli import main
from skygraph.estimation import gps_factors
from skygraph.estimation.clock_offset import (
    OffsetPrior, ProfileSettings, coarse_offset, offset_information, profile_offset,
)
from skygraph.estimation.types import GpsFixes, SmootherOptions
from skygraph.outputs import read_csv, read_target_csv
from skygraph.paving.aids import FixLog, join_fixes
from skygraph.paving.request import gps_offset, parse_offset

FRAMES = 300
"""12 s of a roller's passes: the offset's sigma ~3 ms at 5 Hz (150 frames: ~8 ms)."""
LEVER_FRAMES = 100


# ---------------------------------------------------------------------------
# the pieces


def test_the_profile_finds_a_quadratic_cost_s_vertex_and_its_curvature_as_the_sigma():
    rng = np.random.default_rng(4)
    truth, sigma = 0.31, 0.002

    def cost(offset_s, centre_s):
        return 1e4 + 0.5 * ((offset_s - truth) / sigma) ** 2 + rng.normal(0.0, 0.02)  # the solver's noise

    estimate = profile_offset(cost, OffsetPrior(), 0.30, ProfileSettings(first_step_s=0.02))
    assert estimate.estimated and estimate.solves <= 9
    assert estimate.offset_s == pytest.approx(truth, abs=2e-4)
    # The prior (1 s) adds 4e-6 of the information: the sigma is the cost's own.
    assert estimate.sigma_s == pytest.approx(sigma, rel=0.05)


def test_a_flat_profile_leaves_the_prior_as_it_is():
    rng = np.random.default_rng(5)
    estimate = profile_offset(lambda offset_s, centre_s: 50.0 + rng.normal(0.0, 0.02), OffsetPrior(0.1, 0.5), 0.1,
                              ProfileSettings(first_step_s=0.25, max_step_s=0.5))
    assert not estimate.estimated
    assert (estimate.offset_s, estimate.sigma_s) == (0.1, 0.5)
    assert "prior" in estimate.note


def test_the_coarse_match_finds_a_moving_track_s_offset_and_none_for_a_still_one():
    t = np.arange(0.0, 12.0, 0.04)
    x = 3 * np.sin(t / 1.5)  # back and forth
    track = np.column_stack([x, 0.2 * t])
    log_t = np.arange(0.0, 12.0, 0.2)
    truth = 0.3
    log_xy = np.column_stack([3 * np.sin((log_t + truth) / 1.5), 0.2 * (log_t + truth)])
    found = coarse_offset(log_t, log_xy, t, track, OffsetPrior(), 0.01, 0.3, remove_bias=True)
    assert found == pytest.approx(truth, abs=0.01)
    still = np.zeros_like(track)
    assert coarse_offset(log_t, np.zeros_like(log_xy), t, still, OffsetPrior(), 0.01, 0.3, True) is None
    assert offset_information(log_t, np.full(len(log_t), 0.02), t, still) == 0.0
    assert offset_information(log_t, np.full(len(log_t), 0.02), t, track) > 1e4


def test_a_fix_joined_at_an_offset_is_taken_that_much_later_and_moved_to_its_frame():
    """A target moving east at 1 m/s, a fix every 0.2 s at x = log time: at an offset of
    +0.3 s the fix stamped 1.0 s is the target at video time 1.3 s, x = 1.0 m; it goes to
    the frame at 1.28 s (25 fps) moved back 2 cm along the log's velocity."""
    stamps = np.arange(0, 3_000_000_000, 200_000_000, dtype=np.int64)
    site_t = np.column_stack([stamps * 1e-9, np.zeros(len(stamps)), np.zeros(len(stamps))])
    log = FixLog("roller1", "rover.csv", stamps, "video", site_t, np.full((len(stamps), 3), 0.02))
    frames = np.arange(75)
    frame_ns = frames * 40_000_000
    fixes, report = join_fixes(log, frames, frame_ns, 25.0, 0, clock_offset_s=0.3, lever_arm_m=(0, 0.3, 0))
    row = list(fixes.frames).index(32)  # 1.28 s
    assert fixes.site_t[row, 0] == pytest.approx(1.0 - 0.02)
    assert report.log_span_s[0] == pytest.approx(0.3)
    assert list(fixes.lever_arm_m) == [0, 0.3, 0]
    # Assigned at another offset, the fix keeps that frame and moves along its velocity instead.
    kept, _ = join_fixes(log, frames, frame_ns, 25.0, 0, clock_offset_s=0.31, assign_at_s=0.3)
    assert list(kept.frames) == list(fixes.frames)
    assert kept.site_t[row, 0] == pytest.approx(1.0 - 0.03)


def test_the_camera_fix_factor_puts_the_antenna_at_its_lever_arm_with_the_right_jacobian():
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.2, -0.1, 0.7), np.array([1.0, 2.0, 30.0]))
    lever = np.array([0.1, -0.05, -0.2])
    measured = np.array([1.0, 2.0, 30.0])
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [1, 2],
                                partial(gps_factors.camera_gps_error, measured, lever_arm_m=lever))
    values = gtsam.Values()
    values.insert(1, pose)
    values.insert(2, np.zeros(3))
    jacobians = [np.zeros((3, 6)), np.zeros((3, 3))]
    error = gps_factors.camera_gps_error(measured, factor, values, jacobians, lever)
    assert error == pytest.approx(pose.transformFrom(lever) - measured)
    numerical = np.zeros((3, 6))
    for i in range(6):
        step = np.zeros(6)
        step[i] = 1e-6
        moved = gtsam.Values()
        moved.insert(1, pose.retract(step))
        moved.insert(2, np.zeros(3))
        numerical[:, i] = (gps_factors.camera_gps_error(measured, factor, moved, None, lever) - error) / 1e-6
    assert np.abs(numerical - jacobians[0]).max() < 1e-5


def test_a_target_fix_with_a_lever_arm_is_a_built_in_gps_factor_arm_on_the_antenna():
    fixes = GpsFixes([3], [[1.0, 2.0, 1.1]], [[0.02, 0.02, 0.04]], (0.0, 0.3, 0.0))
    graph = gps_factors.target_gps_factors(0, fixes, [3], SmootherOptions())
    assert graph.size() == 1 and isinstance(graph.at(0), gtsam.GPSFactorArm)
    plain = gps_factors.target_gps_factors(0, fixes.subset(np.array([True])).__class__(
        fixes.frames, fixes.site_t, fixes.sigma_m), [3], SmootherOptions())
    assert isinstance(plain.at(0), gtsam.GPSFactor)
    assert list(fixes.subset(np.array([True])).lever_arm_m) == [0.0, 0.3, 0.0]


@pytest.mark.parametrize("text, expected", [("0.3", (0.3, 0.0)), ("-0.25+-0.5", (-0.25, 0.5)), ("0+-1", (0.0, 1.0))])
def test_an_offset_is_s_or_s_plus_minus_sigma(text, expected):
    assert parse_offset("--telemetry-offset", text) == expected
    assert gps_offset(f"roller1={text}") == ("roller1", *expected)


# ---------------------------------------------------------------------------
# bad values: one line each


def _last_error(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, words", [
    (["--gps-offset", "roller1=soon"], "--gps-offset: expected S or S+-SIGMA"),
    (["--gps-offset", "roller1=0.2+--1"], "--gps-offset: expected a sigma of 0"),
    (["--gps-offset", "paver=0.2"], "--gps-offset: expected a target given a log with --gps"),
    (["--telemetry-offset", "0.1"], "--telemetry-offset: needs --telemetry"),
    (["--telemetry", "x.SRT", "--telemetry-antenna", "0,0"], "--telemetry-antenna: expected X,Y,Z in metres"),
    (["--telemetry", "x.SRT", "--telemetry-antenna", "0,0,150"], "--telemetry-antenna: expected X,Y,Z in metres"),
])
def test_bad_offsets_and_antennas_for_track_are_one_line_errors(tmp_path, capsys, argv, words):
    code = main(["track", str(tmp_path / "video.mp4"), "--camera", "camera.yaml", "--site", "site.yaml",
                 "--gps", "roller1=rover.csv", *argv, "--out", str(tmp_path / "out")])
    assert code == 2
    line = _last_error(capsys)
    assert line.startswith("skygraph: error: ") and words in line


@pytest.mark.parametrize("argv, words", [
    (["--gps-offset", "0.2"], "--gps-offset: needs --gps"),
    (["--gps", "csv", "--gps-lever-arm", "0,0.3"], "--gps-lever-arm: expected X,Y,Z in metres"),
    (["--gps", "csv", "--gps-offset", "30"], "--gps-offset: expected a clock offset within 10 seconds"),
    (["--srt-lever-arm", "0,0,0.1"], "--srt-lever-arm: needs --srt"),
])
def test_bad_offsets_and_lever_arms_for_simulate_are_one_line_errors(tmp_path, capsys, argv, words):
    assert main(["simulate", "paving", "--out", str(tmp_path / "flight"), "--frames", "2", *argv]) == 2
    line = _last_error(capsys)
    assert line.startswith("skygraph: error: ") and words in line


def test_a_site_s_antenna_in_millimetres_names_its_field(tmp_path):
    from skygraph.config import load_site
    from skygraph.errors import ConfigError

    text = ("dictionary: DICT_6X6_250\nmarker_size: 0.5\nfeature_markers:\n  - {id: 10, position: [0, 0, 0]}\n"
            "targets:\n  - {name: roller1, marker_id: 0, marker_height: 1.1, gps_antenna: [0, 300, 0]}\n")
    site = tmp_path / "site.yaml"
    site.write_text(text)
    with pytest.raises(ConfigError, match=r"targets\[0\]\.gps_antenna: expected each of x, y, z within 10 m"):
        load_site(site)
    site.write_text(text.replace("[0, 300, 0]", "[0, -0.3, 0.1]"))
    assert load_site(site).targets[0].gps_antenna_m == (0.0, -0.3, 0.1)


# ---------------------------------------------------------------------------
# end to end: simulate, track, compare


def _simulate(out: Path, frames: int, *extra: str) -> Path:
    assert main(["simulate", "paving", "--out", str(out), "--seed", "3", "--frames", str(frames), "--width", "640",
                 "--altitude", "12", "--gps", "csv", "--gps-rate", "5", *extra]) == 0
    return out


def _track(flight: Path, out: Path, site: Path | None = None, *extra: str) -> dict:
    assert main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                 "--site", str(site or flight / "site.yaml"), "--gps", f"roller1={flight / 'gps' / 'roller1.csv'}",
                 "--video-start", "2024-06-12T09:30:00.387Z", "--no-report", *extra, "--out", str(out)]) == 0
    return json.loads((out / "summary.json").read_text())


def _mean_error_xy(flight: Path, out: Path) -> np.ndarray:
    truth = read_target_csv(flight / "truth" / "roller1.csv")
    by_frame = {int(f): (x, y) for f, x, y in zip(truth["frame"], truth["x"], truth["y"])}
    estimate = read_csv(out / "roller1.csv", ["frame", "x", "y"])
    errors = [(x - by_frame[int(f)][0], y - by_frame[int(f)][1])
              for f, x, y in zip(estimate["frame"], estimate["x"], estimate["y"])]
    return np.mean(errors, axis=0)


@pytest.mark.slow
def test_an_offset_of_a_third_of_a_second_is_recovered_within_5_ms_with_an_honest_sigma(tmp_path):
    """A rover at 5 Hz whose clock runs 0.3 s behind the video's, on a roller making its
    passes under a hovering drone: from the default prior (0 +- 1 s) the offset comes back
    within 5 ms, the truth within 3 of its sigmas, and summary.json says so."""
    flight = _simulate(tmp_path / "flight", FRAMES, "--gps-offset", "0.3")
    simulation = json.loads((flight / "truth" / "simulation.json").read_text())
    assert simulation["sensors"]["gps"]["offset_s"] == 0.3
    record = _track(flight, tmp_path / "run")
    clock = record["aids"]["gps"]["roller1"]["clock_offset"]
    assert clock["estimated"] and clock["prior"] == {"mean_s": 0.0, "sigma_s": 1.0}
    assert abs(clock["offset_s"] - 0.3) < 0.005
    assert 0.0005 < clock["sigma_s"] < 0.005
    assert abs(clock["offset_s"] - 0.3) < 3 * clock["sigma_s"]
    assert record["aids"]["clock_offset_convention"] == "video time = log time + offset"
    # Given as known, it is used as it is.
    known = _track(flight, tmp_path / "known", None, "--gps-offset", "roller1=0.3")
    assert known["aids"]["gps"]["roller1"]["clock_offset"] == {
        "offset_s": 0.3, "sigma_s": 0.0, "estimated": False, "prior": {"mean_s": 0.3, "sigma_s": 0.0},
        "solves": 0, "coarse_s": None}


@pytest.mark.slow
def test_a_lever_arm_of_0_3_m_is_removed_by_the_site_s_antenna_and_biases_the_target_without_it(tmp_path):
    """The rover's antenna 0.3 m north of the marker (its y, the roller facing east): with
    site.yaml's gps_antenna (the simulator writes it) the marker centre is unbiased; taken
    at the marker, the 2 cm fixes pull it ~0.3 m north."""
    flight = _simulate(tmp_path / "flight", LEVER_FRAMES, "--gps-lever-arm", "0,0.3,0")
    site_text = (flight / "site.yaml").read_text()
    assert "gps_antenna: [0.0, 0.3, 0.0]" in site_text
    with_arm = _track(flight, tmp_path / "with", None, "--gps-offset", "roller1=0")
    assert with_arm["aids"]["gps"]["roller1"]["antenna_m"] == [0.0, 0.3, 0.0]
    bias_with = _mean_error_xy(flight, tmp_path / "with")
    bare = tmp_path / "bare_site.yaml"
    bare.write_text(site_text.replace("  gps_antenna: [0.0, 0.3, 0.0]\n", ""))
    _track(flight, tmp_path / "without", bare, "--gps-offset", "roller1=0")
    bias_without = _mean_error_xy(flight, tmp_path / "without")
    assert np.hypot(*bias_with) < 0.02
    assert 0.2 < bias_without[1] < 0.32 and abs(bias_without[0]) < 0.02
