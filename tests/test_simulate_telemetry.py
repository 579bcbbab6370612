"""The simulator's sensor logs: each target's GNSS rover log and the drone's DJI SRT,
read back with the loaders the tracker uses and held against the truth."""

from __future__ import annotations

import datetime as dt
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skygraph.datasets.gps import FIX_RTK_FIXED, FIX_RTK_FLOAT, geodetic_to_enu, load_gps
from skygraph.datasets.paving import PavingConfig, simulate_paving
from skygraph.datasets.srt import load_srt, write_srt
from skygraph.config import load_site
from skygraph.outputs import read_camera_csv, read_target_csv
from skygraph.paving.simulate import (
    GEOID_SEPARATION_M, VIDEO_START_UTC, GpsLogConfig, SensorLogs, SrtConfig, drone_telemetry, outage_mask,
    write_sensor_logs, write_truth,
)

ROOT = Path(__file__).resolve().parents[1]
ORIGIN = (52.23631, 6.86102, 85.0)


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", "simulate", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def _epoch_ns(moment: dt.datetime) -> int:
    return round((moment - dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)).total_seconds() * 1e6) * 1000


def _assert_unbiased_with_sigma(errors: np.ndarray, sigma: float) -> None:
    """White noise of this sigma: mean within 3 sigma / sqrt(n), sample std within 20 %
    (over 4 standard errors of the sample std for n > 150)."""
    n = len(errors)
    assert abs(errors.mean()) < 3 * sigma / math.sqrt(n)
    assert 0.8 * sigma < errors.std(ddof=1) < 1.2 * sigma


def test_outages_take_the_stated_share_of_epochs_in_runs_of_the_stated_mean_length():
    lost = outage_mask(200_000, 0.25, 5.0, np.random.default_rng(1))
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert lost.mean() == pytest.approx(0.25, abs=0.01)
    assert runs.mean() == pytest.approx(5.0, rel=0.05)
    assert 0.1 < np.mean(runs == 1) < 0.3  # geometric: single lost fixes too
    assert not outage_mask(1000, 0.0, 5.0, np.random.default_rng(1)).any()


def test_nmea_rover_log_with_outages_reads_back_to_the_marker_centre(tmp_path):
    """60 s at 5 Hz with 25 % of the epochs in outages: the file holds every epoch (GGA
    without a fix during outages, as a receiver writes them), the loader keeps the fixes,
    and converted through site.yaml's origin they are the marker centre plus RTK noise."""
    flight = simulate_paving(PavingConfig(seed=3, frames=1500, width_px=640))
    write_truth(flight, tmp_path)
    config = GpsLogConfig("nmea", rate_hz=5.0, dropout=0.25, outage_s=1.0)
    written = write_sensor_logs(flight, tmp_path, SensorLogs(gps=config))
    path = tmp_path / "gps" / "roller1.nmea"
    assert written.gps_files == {"roller1": path}

    start_ns, period = _epoch_ns(VIDEO_START_UTC), 200_000_000
    grid = np.arange(-(-start_ns // period) * period, start_ns + round(flight.t_s[-1] * 1e9) + 1, period)
    track = load_gps(path)
    assert path.read_text().count("GGA,") == len(grid)  # every epoch, fix or not
    assert written.gps_fixes["roller1"] == (len(track), len(grid))
    assert track.time_reference == "utc" and np.all(np.isin(track.stamp_ns, grid))
    assert 0.55 < len(track) / len(grid) < 0.95  # 0.75 +- 0.06 for outages of 5 epochs on average
    gaps = np.diff(track.stamp_ns) // period
    assert gaps.max() >= 3  # contiguous outages, not just single lost fixes
    assert np.all(track.fix_quality == FIX_RTK_FIXED)
    np.testing.assert_allclose(track.sigma_h_m, 0.02)  # from GST
    np.testing.assert_allclose(track.sigma_v_m, 0.04)

    site = load_site(tmp_path / "site.yaml")
    assert site.origin_lla == ORIGIN
    enu = track.enu_m(site.origin_lla)
    truth = flight.targets[0].path.site_t_marker((track.stamp_ns - start_ns) / 1e9)
    error = enu - truth
    _assert_unbiased_with_sigma(error[:, 0], 0.02)
    _assert_unbiased_with_sigma(error[:, 1], 0.02)
    _assert_unbiased_with_sigma(error[:, 2], 0.04)


@pytest.fixture(scope="module")
def cli_flight(tmp_path_factory):
    """3 s followed at 640 px with a float-RTK CSV rover log at 10 Hz and the SRT."""
    out = tmp_path_factory.mktemp("telemetry") / "flight"
    result = _run_cli("paving", "--out", str(out), "--frames", "75", "--width", "640", "--seed", "7", "--follow",
                      "--gps", "csv", "--gps-rate", "10", "--gps-sigma", "0.3", "--srt", "--origin", "47.3769,8.5417,450")
    assert result.returncode == 0, result.stderr
    return out, result.stdout


@pytest.mark.slow
def test_cli_prints_where_the_logs_went(cli_flight):
    out, stdout = cli_flight
    assert "S_m" in stdout
    assert f"{out}/gps/roller1.csv" in stdout and "antenna at the marker centre" in stdout
    assert f"{out}/video.SRT" in stdout and "75 entries" in stdout
    info = json.loads((out / "truth" / "simulation.json").read_text())["sensors"]
    assert info["gps"]["files"] == {"roller1": "gps/roller1.csv"} and info["gps"]["fix_quality"] == FIX_RTK_FLOAT
    assert info["video_start_utc"] == VIDEO_START_UTC.isoformat()


@pytest.mark.slow
def test_csv_rover_log_matches_the_truth_through_the_configured_origin(cli_flight):
    out, _ = cli_flight
    site = load_site(out / "site.yaml")
    assert site.origin_lla == (47.3769, 8.5417, 450.0)
    track = load_gps(out / "gps" / "roller1.csv")
    t_video = (track.stamp_ns - _epoch_ns(VIDEO_START_UTC)) / 1e9
    assert len(track) == 30  # 0.613 s .. 2.913 s of a 2.96 s video, every 0.1 s
    np.testing.assert_allclose(np.diff(t_video), 0.1, atol=1e-6)
    assert 0 < t_video[0] <= 0.1 and t_video[-1] <= 74 / 25
    truth = read_target_csv(out / "truth" / "roller1.csv")
    expected = np.column_stack([np.interp(t_video, truth["t"], truth[k]) for k in ("x", "y", "z")])
    error = track.enu_m(site.origin_lla) - expected
    assert np.all(np.abs(error[:, :2]) < 4 * 0.3) and np.all(np.abs(error[:, 2]) < 4 * 0.6)
    assert np.sqrt(np.mean(error[:, :2] ** 2)) == pytest.approx(0.3, rel=0.35)
    assert np.all(track.fix_quality == FIX_RTK_FLOAT)


@pytest.mark.slow
def test_srt_has_one_entry_per_frame_with_the_drone_position_and_a_bounded_altitude_bias(cli_flight):
    out, _ = cli_flight
    telemetry = load_srt(out / "video.SRT")
    assert telemetry.warnings == ()
    t, frames, site_T_cam = read_camera_csv(out / "truth" / "camera.csv")
    assert len(telemetry) == len(frames) == 75
    np.testing.assert_allclose(telemetry.start_ns / 1e9, np.arange(75) / 25.0, atol=5e-4)
    np.testing.assert_allclose(telemetry.end_ns / 1e9, np.arange(1, 76) / 25.0, atol=5e-4)
    clock = np.array([(e.datetime - VIDEO_START_UTC.replace(tzinfo=None)).total_seconds() for e in telemetry.entries])
    np.testing.assert_allclose(clock, np.arange(75) / 25.0, atol=1e-6)
    camera = telemetry.entries[0].camera
    assert (camera.iso, camera.f_number, camera.shutter_s, camera.focal_len_mm) == (100, 2.8, 1 / 500, 24.0)

    origin = load_site(out / "site.yaml").origin_lla
    enu = geodetic_to_enu(telemetry.column("lat_deg"), telemetry.column("lon_deg"), np.full(75, origin[2]), origin)
    error = enu[:, :2] - site_T_cam[:, :2, 3]
    assert np.all(np.abs(error) < 4 * 1.5)
    assert np.abs(np.diff(error, axis=0)).max() < 0.3  # a slow wander (plus the file's 1e-6 deg rounding)

    altitude_error = telemetry.column("abs_alt_m") + GEOID_SEPARATION_M - origin[2] - site_T_cam[:, 2, 3]
    assert np.all(np.abs(altitude_error) <= 2.0 + 1e-6)
    # A bias drifting over minutes, not noise: the drift (amplitudes summing to 2 m / 4,
    # periods of 2 minutes or more) changes it by at most 0.5 m x 2 pi / 120 s per second.
    assert np.ptp(altitude_error) < 0.5 * 2 * math.pi / 120 * 3.0


def test_srt_noise_model_over_many_flights(tmp_path):
    """Written and read back: the horizontal error is unbiased with the stated 1.5 m per
    axis, the altitude bias never beyond its bound and really a couple of metres."""
    config, n = SrtConfig(), 300
    site_t_drone = np.array([[3.0, -2.0, 20.0], [3.1, -2.0, 20.0]])
    errors, biases = [], []
    for k in range(n):
        telemetry = drone_telemetry(np.array([0.0, 0.04]), site_t_drone, ORIGIN, config, np.random.default_rng(k), 25.0)
        write_srt(tmp_path / "x.SRT", telemetry.entries)
        read = load_srt(tmp_path / "x.SRT")
        enu = geodetic_to_enu(read.column("lat_deg"), read.column("lon_deg"), np.zeros(2), ORIGIN)
        errors.append(enu[0, :2] - site_t_drone[0, :2])
        biases.append(read.column("abs_alt_m")[0] + GEOID_SEPARATION_M - ORIGIN[2] - 20.0)
    errors, biases = np.array(errors), np.array(biases)
    for axis in (0, 1):
        assert abs(errors[:, axis].mean()) < 3 * 1.5 / math.sqrt(n)
        assert errors[:, axis].std(ddof=1) == pytest.approx(1.5, rel=0.12)
    assert np.all(np.abs(biases) <= 2.0 + 1e-6) and biases.std() > 0.5


def test_srt_position_error_is_a_slow_random_walk():
    """Gauss-Markov with a 60 s correlation time: frame-to-frame steps of
    sigma sqrt(2 (1 - exp(-dt / tau))), the stated sigma over the long run."""
    t = np.arange(30_000) / 25.0
    telemetry = drone_telemetry(t, np.zeros((len(t), 3)), ORIGIN, SrtConfig(), np.random.default_rng(1), 25.0)
    error = telemetry.horizontal_error_m
    step = np.diff(error, axis=0).std()
    assert step == pytest.approx(1.5 * math.sqrt(2 * (1 - math.exp(-0.04 / 60.0))), rel=0.05)
    assert 0.7 < error.std() < 2.3  # 20 minutes hold ~10 correlation times: a loose check of sigma


@pytest.mark.slow
def test_sensor_options_are_checked_with_one_line(tmp_path):
    cases = ((["--gps", "nmea", "--gps-rate", "3"], "--gps-rate", "hundredths"),
             (["--gps", "csv", "--gps-dropout", "0.95"], "--gps-dropout", "0..0.9"),
             (["--gps-sigma", "0.1"], "--gps-sigma", "needs --gps"),
             (["--srt-altitude-bias", "3"], "--srt-altitude-bias", "needs --srt"),
             (["--origin", "52.2,6.8"], "--origin", "LAT,LON,ALT"),
             (["--origin", "95,6.8,0"], "--origin", "latitude"))
    for args, where, what in cases:
        result = _run_cli("paving", "--out", str(tmp_path / "x"), "--frames", "2", "--width", "640", *args)
        assert result.returncode == 2, args
        last = result.stderr.strip().splitlines()[-1]
        assert last.startswith(f"skygraph: error: {where}: ") and what in last, last
