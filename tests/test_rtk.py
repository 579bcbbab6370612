"""RTK drones (issue 18, part 5): a DJI SRT's RTK records read with their fix quality and
sigma, as absolute camera positions in the graph (white noise, the antenna's lever arm
estimated about its prior, no barometric bias), the simulator's RTK telemetry, and bad
input refused in one line.

What RTK can and cannot do in a hover (tests/test_rtk.py's end-to-end test pins it):
the fixes hold the camera's centre, not its attitude; the survey's common offset can
still move the target by turning the whole flight about the camera, so a hover's
horizontal floor drops only as far as the markers' heights and spread tell that turn
(results/rtk.json)."""

from __future__ import annotations

import json
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from skygraph.cli import main
from skygraph.datasets.srt import fix_quality_of, load_srt, parse_srt
from skygraph.estimation import gps_factors, keys
from skygraph.estimation.types import GpsFixes, SmootherOptions
from skygraph.frontend.types import Site
from skygraph.outputs import read_csv, read_target_csv
from skygraph.paving.aids import DRONE_WHITE_SIGMA_M, load_drone_log

REAL = Path("/work/shared/realdata/dji_srt")
ORIGIN = (52.23631, 6.86102, 85.0)


def _block(number: int, lat: float, lon: float, alt: float, rtk: str) -> str:
    start_ms = (number - 1) * 40
    return (f"{number}\n00:00:{start_ms // 1000:02d},{start_ms % 1000:03d} --> 00:00:{(start_ms + 40) // 1000:02d},"
            f"{(start_ms + 40) % 1000:03d}\n<font size=\"28\">SrtCnt : {number}, DiffTime : 40ms\n"
            f"2024-06-12 09:30:00.{387 + start_ms:03d}\n[iso : 100] [shutter : 1/500.0] [fnum : 2.8] [ev : 0] "
            f"[ct : 5500] [color_md : default] [focal_len : 24.00] [latitude: {lat:.9f}] [longitude: {lon:.9f}] "
            f"[rel_alt: 20.000 abs_alt: {alt:.3f}] {rtk}</font>\n")


# One of each state: fixed with its sigmas, float without, single, none (DJI's codes).
STATES = ("[RtkFlag: 50] [RtkStdLon: 0.012] [RtkStdLat: 0.015] [RtkStdHgt: 0.030]", "[RtkFlag: 34]",
          "[RtkFlag: 16]", "[RtkFlag: 0]")


def _mixed_srt(path: Path) -> Path:
    lat, lon = ORIGIN[0] + 1e-5, ORIGIN[1] + 2e-5
    path.write_text("\n".join(_block(k + 1, lat, lon, ORIGIN[2] + 20.0, s) for k, s in enumerate(STATES)))
    return path


def _site() -> Site:
    from skygraph.frontend.types import FeatureMarker

    return Site("DICT_6X6_250", 0.5, (FeatureMarker(10, np.zeros(3), 0.05),), (), ORIGIN)


# ---------------------------------------------------------------------------
# reading


def test_an_rtk_srt_s_fix_flags_and_sigmas_are_read_in_the_documented_fields(tmp_path):
    telemetry = load_srt(_mixed_srt(tmp_path / "rtk.SRT"))
    assert [e.rtk_flag for e in telemetry.entries] == [50, 34, 16, 0]
    assert [e.fix_quality for e in telemetry.entries] == ["fixed", "float", "single", "none"]
    assert telemetry.entries[0].rtk_std_m == (0.012, 0.015, 0.030) and telemetry.entries[1].rtk_std_m is None
    assert telemetry.entries[0].position_decimals == 9 and telemetry.entries[0].height_is_rtk
    assert not telemetry.entries[2].height_is_rtk
    # Other spellings of the same fields, and DJI's codes.
    other = parse_srt("1\n00:00:00,000 --> 00:00:00,040\n[latitude: 52.1] [longitude: 6.8] [altitude: 90.0] "
                      "[rtk_flag : 50] [rtk_std_lon: 0.02] [rtk_std_lat: 0.02] [rtk_std_hgt: 0.04]\n")
    assert other.entries[0].fix_quality == "fixed" and other.entries[0].rtk_std_m == (0.02, 0.02, 0.04)
    assert [fix_quality_of(c) for c in (50, 49, 32, 16, 0, 7)] == ["fixed", "float", "float", "single", "none",
                                                                   "single"]


def test_the_real_p4_rtk_srt_still_reads_as_a_consumer_drone_s():
    """The real Phantom 4 RTK sample carries no fix flag: its entries read as before."""
    telemetry = load_srt(REAL / "p4_rtk.SRT")
    assert len(telemetry) > 10 and all(e.rtk_flag is None and e.fix_quality is None for e in telemetry.entries)
    assert telemetry.entries[0].lat_deg == pytest.approx(-34.237922) and telemetry.entries[0].frame_pry_deg
    assert not any(e.height_is_rtk for e in telemetry.entries)


def test_each_record_s_fix_quality_sets_its_sigma_and_kind(tmp_path, capsys):
    """fixed: its RtkStd sigmas (the 9 decimals written add nothing); float: decimetres,
    absolute; single: the consumer path; none: left out, with a warning."""
    path = _mixed_srt(tmp_path / "rtk.SRT")
    log = load_drone_log(path, _site(), "site.yaml").fixes
    assert "1 of 4 entries say RtkFlag 0 (no position): left out" in capsys.readouterr().err
    assert len(log) == 3 and log.absolute.tolist() == [True, True, False]
    np.testing.assert_allclose(log.sigma_m[0], [0.012, 0.015, 0.030], atol=1e-4)
    np.testing.assert_allclose(log.sigma_m[1], [0.3, 0.3, 0.5], atol=1e-6)
    assert log.sigma_m[2].tolist() == list(DRONE_WHITE_SIGMA_M)
    # An RTK height is ellipsoidal, as the origin's: 20 m above it.
    assert log.site_t[0, 2] == pytest.approx(20.0, abs=1e-3)


def test_six_decimals_of_a_degree_widen_an_rtk_fix_s_sigma(tmp_path):
    text = _mixed_srt(tmp_path / "rtk.SRT").read_text().replace(f"{ORIGIN[0] + 1e-5:.9f}", f"{ORIGIN[0] + 1e-5:.6f}")
    text = text.replace(f"{ORIGIN[1] + 2e-5:.9f}", f"{ORIGIN[1] + 2e-5:.6f}")
    (tmp_path / "coarse.SRT").write_text(text)
    log = load_drone_log(tmp_path / "coarse.SRT", _site(), "site.yaml").fixes
    # 1e-6 degree: 0.11 m of latitude, a uniform rounding of 3.2 cm 1-sigma.
    assert 0.033 < log.sigma_m[0, 1] < 0.036 and log.sigma_m[0, 2] == pytest.approx(0.030)


def test_rtk_positions_without_a_site_origin_are_a_one_line_error(tmp_path, capsys):
    srt = _mixed_srt(tmp_path / "rtk.SRT")
    site = tmp_path / "site.yaml"
    site.write_text("dictionary: DICT_6X6_250\nmarker_size: 0.5\nfeature_markers:\n  - {id: 10, position: [0, 0, 0]}\n"
                    "targets:\n  - {name: roller1, marker_id: 0, marker_height: 1.1}\n")
    (tmp_path / "camera.yaml").write_text("%YAML:1.0\n")
    code = main(["track", str(tmp_path / "video.mp4"), "--camera", str(tmp_path / "camera.yaml"), "--site", str(site),
                 "--telemetry", str(srt), "--out", str(tmp_path / "out")])
    line = [line for line in capsys.readouterr().err.strip().splitlines() if line][-1]
    assert code != 0 and line.startswith("skygraph: error: ")


def test_rtk_positions_without_a_site_origin_name_the_site(tmp_path):
    from skygraph.errors import ConfigError

    site = Site("DICT_6X6_250", 0.5, _site().feature_markers, (), None)
    with pytest.raises(ConfigError, match="origin is required to use .*RTK positions"):
        load_drone_log(_mixed_srt(tmp_path / "rtk.SRT"), site, "site.yaml")


@pytest.mark.parametrize("argv, words", [
    (["--srt-rtk"], "--srt-rtk: needs --srt"),
    (["--srt", "--srt-rtk", "--srt-sigma", "-1"], "--srt-sigma: expected 0..100 metres"),
])
def test_bad_rtk_options_for_simulate_are_one_line_errors(tmp_path, capsys, argv, words):
    assert main(["simulate", "paving", "--out", str(tmp_path / "flight"), "--frames", "2", *argv]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("skygraph: error: ") and words in line


def test_a_bad_antenna_sigma_for_track_is_a_one_line_error(tmp_path, capsys):
    code = main(["track", str(tmp_path / "video.mp4"), "--camera", "camera.yaml", "--site", "site.yaml",
                 "--telemetry", "x.SRT", "--telemetry-antenna-sigma", "-0.1", "--out", str(tmp_path / "out")])
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and line.startswith("skygraph: error: --telemetry-antenna-sigma: expected 0")


# ---------------------------------------------------------------------------
# the graph


def test_the_rtk_factor_puts_the_antenna_at_the_corrected_lever_arm_with_the_right_jacobians(rng):
    measured = np.array([3.0, -2.0, 21.0])
    lever = np.array([0.02, -0.05, -0.15])
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.uniform(-3, 3, 3)), rng.normal(0, 5, 3))
    correction = rng.normal(0, 0.02, 3)
    fix = gps_factors.CameraFix(0, 7, 0, measured, np.full(3, 0.02), lever, True, 0.01)
    graph = gps_factors.camera_gps_factors([fix], SmootherOptions())
    assert graph.size() == 2  # the antenna's prior, one fix
    factor = graph.at(1)

    def h(x: gtsam.Pose3, a: np.ndarray) -> np.ndarray:
        v = gtsam.Values()
        v.insert(keys.camera_key(7), x)
        v.insert(keys.camera_gps_bias_key(0), a)
        return gps_factors.camera_rtk_error(measured, lever, factor, v, None)

    values = gtsam.Values()
    values.insert(keys.camera_key(7), pose)
    values.insert(keys.camera_gps_bias_key(0), correction)
    jacobians = [np.zeros((3, 6)), np.zeros((3, 3))]
    error = gps_factors.camera_rtk_error(measured, lever, factor, values, jacobians)
    np.testing.assert_allclose(error, pose.transformFrom(lever + correction) - measured)
    np.testing.assert_allclose(jacobians[0], numericalDerivative21(h, pose, correction), atol=1e-7)
    np.testing.assert_allclose(jacobians[1], numericalDerivative22(h, pose, correction), atol=1e-7)


def test_rtk_fixes_are_thinned_at_their_own_rate_and_share_the_antenna_s_index():
    """25 fps for 2 s, alternating stretches: RTK fixes one per 0.2 s, consumer ones one per
    second, RTK first with the index after the consumer biases."""
    frames = np.arange(50)
    absolute = (frames // 10) % 2 == 0  # 0-9 RTK, 10-19 single, ...
    fixes = GpsFixes(frames, np.zeros((50, 3)), np.full((50, 3), 0.02), (0.0, 0.0, -0.15), absolute, 0.01)
    stamps = {int(f): int(f) * 40_000_000 for f in frames}
    used = gps_factors.camera_fixes_used(fixes, frames, stamps, 1.0)
    rtk = [u for u in used if u.absolute]
    consumer = [u for u in used if not u.absolute]
    assert [u.frame for u in rtk] == [0, 5, 20, 25, 40, 45]
    assert [u.frame for u in consumer] == [10, 35]
    assert used[:len(rtk)] == tuple(rtk)
    assert {u.bias_index for u in rtk} == {2} and [u.bias_index for u in consumer] == [0, 1]
    assert all(u.lever_arm_sigma_m == 0.01 for u in rtk)
    graph = gps_factors.camera_gps_factors(used, SmootherOptions())
    # consumer: a prior, one walk, two fixes; RTK: the antenna's prior and six fixes
    assert graph.size() == 1 + 1 + 2 + 1 + 6


# ---------------------------------------------------------------------------
# end to end: an RTK hover


def _simulate(out: Path, *extra: str) -> Path:
    assert main(["simulate", "paving", "--out", str(out), "--seed", "3", "--frames", "100", "--width", "960",
                 "--altitude", "18", "--srt", "--srt-rtk", *extra]) == 0
    return out


def _track(flight: Path, out: Path, site: Path, *extra: str) -> dict:
    assert main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site", str(site),
                 "--no-report", "--log-image-rate", "0", *extra, "--out", str(out)]) == 0
    return json.loads((out / "summary.json").read_text())


def _mean_error(flight: Path, out: Path, name: str) -> np.ndarray:
    truth = read_target_csv(flight / "truth" / "roller1.csv") if name == "roller1" else read_csv(
        flight / "truth" / "camera.csv", ["frame", "x", "y", "z"])
    by_frame = {int(f): np.array([x, y, z]) for f, x, y, z in zip(truth["frame"], truth["x"], truth["y"], truth["z"])}
    estimate = read_csv(out / f"{name}.csv", ["frame", "x", "y", "z"])
    return np.mean([np.array([x, y, z]) - by_frame[int(f)]
                    for f, x, y, z in zip(estimate["frame"], estimate["x"], estimate["y"], estimate["z"])], axis=0)


@pytest.mark.slow
def test_an_rtk_hover_takes_the_camera_off_the_survey_and_the_target_below_its_offset(tmp_path):
    """Every feature marker surveyed 10 cm east of the truth (a common offset: the survey
    floor is 10 cm east). Without telemetry the camera and the target sit on it. With the
    RTK SRT (antenna 15 cm above the camera and 2 cm aside, given) the camera comes within
    a centimetre of the truth, and the target below the offset: the rest is the turn about
    the camera the fixes cannot see (results/rtk.json); the clock offset (0.05 s) is left
    to the prior. Taken at the camera centre (lever arm known as zero), the antenna's 15 cm
    go into the camera's height."""
    flight = _simulate(tmp_path / "flight", "--srt-lever-arm", "0.02,0,-0.15", "--srt-offset", "0.05")
    assert "[RtkFlag: 50]" in (flight / "video.SRT").read_text()
    truth = yaml.safe_load((flight / "truth" / "site_true.yaml").read_text())
    for marker in truth["feature_markers"]:
        marker["position"][0] += 0.10
    shifted = tmp_path / "site_shifted.yaml"
    shifted.write_text(yaml.safe_dump(truth))
    _track(flight, tmp_path / "plain", shifted)
    record = _track(flight, tmp_path / "rtk", shifted, "--telemetry", str(flight / "video.SRT"),
                    "--telemetry-antenna", "0.02,0,-0.15", "--telemetry-offset", "0+-0.2")
    telemetry = record["aids"]["telemetry"]
    assert telemetry["rtk_entries"] == 100 and telemetry["rtk_joined"] > 90 and telemetry["antenna_sigma_m"] == 0.0
    plain_target, plain_camera = _mean_error(flight, tmp_path / "plain", "roller1"), _mean_error(
        flight, tmp_path / "plain", "camera")
    rtk_target, rtk_camera = _mean_error(flight, tmp_path / "rtk", "roller1"), _mean_error(
        flight, tmp_path / "rtk", "camera")
    assert plain_target[0] > 0.09 and plain_camera[0] > 0.09
    assert np.all(np.abs(rtk_camera) < 0.01)
    assert rtk_target[0] < 0.85 * 0.10
    # The antenna taken at the camera centre: its 15 cm above go into the camera's height.
    _track(flight, tmp_path / "no_arm", shifted, "--telemetry", str(flight / "video.SRT"),
           "--telemetry-antenna", "0,0,0", "--telemetry-offset", "0.05")
    assert _mean_error(flight, tmp_path / "no_arm", "camera")[2] > 0.1


def test_rtk_positions_far_from_the_markers_cameras_warn_that_the_origin_does_not_tie_the_survey(capsys):
    from skygraph.paving.aids import FixLog, check_rtk_tie

    stamps = np.arange(10) * 40_000_000
    cameras = np.column_stack([np.zeros(10), np.zeros(10), np.full(10, 18.0)])
    fixes = cameras + [3.0, 4.0, 0.0]
    log = FixLog("drone", "x.SRT", stamps.copy(), "video", fixes, np.full((10, 3), 0.02), np.ones(10, bool))
    assert check_rtk_tie(log, stamps, cameras, "x.SRT") == pytest.approx(5.0)
    assert "x.SRT: its RTK positions lie 5 m (median) from the cameras the markers give" in capsys.readouterr().err
    near = FixLog("drone", "x.SRT", stamps.copy(), "video", cameras + 0.1, np.full((10, 3), 0.02), np.ones(10, bool))
    assert check_rtk_tie(near, stamps, cameras, "x.SRT") < 1 and "RTK" not in capsys.readouterr().err
    consumer = FixLog("drone", "x.SRT", stamps.copy(), "video", fixes, np.full((10, 3), 0.5))
    assert check_rtk_tie(consumer, stamps, cameras, "x.SRT") is None
