"""The paving flight: its truth, its frames and `skygraph simulate paving`."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from skygraph.datasets.paving import PavingConfig, simulate_paving
from skygraph.datasets.render import Degradations
from skygraph.datasets.scene import CalibrationError, invert, marker_corners_site
from skygraph.datasets.video import iter_frames, probe_video
from skygraph.datasets.video_writer import VideoWriter
from skygraph.config import feature_spread, load_camera, load_site
from skygraph.outputs import read_camera_csv, read_target_csv
from skygraph.cli.specs import parse_calibration_error, parse_noise
from skygraph.paving.simulate import PavingSimulationRequest, paving_config, run_paving_simulation, sensor_logs

ROOT = Path(__file__).resolve().parents[1]


def _detect(image: np.ndarray) -> dict[int, np.ndarray]:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), params)
    corners, ids, _ = detector.detectMarkers(image)
    return {} if ids is None else {int(i): c.reshape(4, 2).astype(np.float64) for i, c in zip(ids.ravel(), corners)}


def _rotation_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def flight():
    """A short hover at 13 m, 960 px wide: markers ~23 px across."""
    return simulate_paving(PavingConfig(seed=4, frames=40, width_px=960, altitude_m=13.0))


@pytest.mark.slow
def test_solvepnp_on_rendered_corners_recovers_the_true_pose(flight):
    """Truth and rendering agree: PnP on the detected feature-marker corners against
    the TRUE marker corners gives back the camera pose the frame was rendered from."""
    truth = {m.marker_id: m.corners_site() for m in flight.markers}
    K, dist = flight.camera.camera_matrix, flight.camera.dist_coeffs
    for frame in (0, 19, 39):
        found = {k: v for k, v in _detect(flight.render_frame(frame)).items() if k in truth}
        assert len(found) >= 4
        object_points = np.concatenate([truth[k] for k in found])
        image_points = np.concatenate(list(found.values()))
        ok, rvec, tvec = cv2.solvePnP(object_points, image_points, K, dist, flags=cv2.SOLVEPNP_SQPNP)
        ok, rvec, tvec = cv2.solvePnP(object_points, image_points, K, dist, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        cam_R_site = cv2.Rodrigues(rvec)[0]
        centre = -cam_R_site.T @ tvec.ravel()
        true = flight.site_T_cam[frame]
        assert np.linalg.norm(centre - true[:3, 3]) < 0.03
        assert _rotation_deg(cam_R_site.T, true[:3, :3]) < 0.1


@pytest.mark.slow
def test_target_marker_is_rendered_where_its_truth_says(flight):
    target = flight.targets[0]
    for frame in (0, 39):
        found = _detect(flight.render_frame(frame))
        assert target.marker_id in found
        expected = flight.camera.project(marker_corners_site(target.site_T_marker(frame), target.marker_size_m),
                                         invert(flight.site_T_cam[frame]))
        assert np.abs(found[target.marker_id] - expected).max() < 1.2  # ~23 px marker: cornerSubPix's own bias
        np.testing.assert_allclose(found[target.marker_id].mean(axis=0), expected.mean(axis=0), atol=0.3)


def test_site_layout_survey_and_target_motion():
    config = PavingConfig(seed=11, frames=1500, width_px=640, altitude_m=20.0, speed_mps=2.0)
    flight = simulate_paving(config)
    true = np.array([m.site_t_marker for m in flight.markers])
    surveyed = np.array([m.surveyed_site_t_marker for m in flight.markers])
    assert len(flight.markers) == 10
    np.testing.assert_allclose(np.diff(true[:, 0]), 5.0, atol=0.6)
    assert np.all(np.abs(true[:, 1]) > 4.0) and set(np.sign(true[:, 1])) == {-1.0, 1.0}  # both road edges
    assert np.all(true[:, 2] == 0)
    noise = surveyed - true
    assert 0.02 < noise.std() < 0.09 and np.all([m.sigma_m == 0.05 for m in flight.markers])

    target = flight.targets[0]
    assert (target.kind, target.marker_height_m) == ("roller", 1.10)
    assert np.all(target.site_t_target[:, 2] == 1.10)
    dt = 1 / config.fps
    velocity = np.diff(target.site_t_target[:, :2], axis=0) / dt
    speed = np.linalg.norm(velocity, axis=1)
    assert speed.max() == pytest.approx(2.0, abs=0.1)
    accel = np.linalg.norm(np.diff(velocity, axis=0), axis=1) / dt
    assert accel.max() < 0.8  # smooth: no jumps in speed, raised-cosine ramps of 0.6 m/s^2
    direction = np.sign(velocity[speed > 0.5, 0])
    assert np.count_nonzero(np.diff(direction)) >= 2  # back and forth (60 s of passes)
    assert np.ptp(target.site_t_target[:, 1]) > 1.0  # lane changes across the road
    assert np.all(np.abs(target.site_t_target[:, 1]) < 4.0)  # on the road
    assert np.all(np.abs(np.degrees(target.yaw_rad)) < 20)  # rollers reverse without turning


def test_trolley_target_is_a_low_marker_of_kind_other():
    flight = simulate_paving(PavingConfig(seed=1, frames=50, width_px=640, target="trolley", speed_mps=1.0))
    target = flight.targets[0]
    assert (target.name, target.kind, target.marker_height_m) == ("trolley1", "other", 0.85)
    speed = np.linalg.norm(np.diff(target.site_t_target[:, :2], axis=0), axis=1) * 25
    assert speed.max() == pytest.approx(1.0, abs=0.05)


def test_hover_jitter_is_a_slow_wander_of_centimetres_and_half_a_degree():
    flight = simulate_paving(PavingConfig(seed=2, frames=1000, width_px=640, altitude_m=20.0))
    positions = flight.site_T_cam[:, :3, 3]
    assert 0.01 < positions[:, 0].std() < 0.08 and 0.01 < positions[:, 1].std() < 0.08
    assert positions[:, 2].mean() == pytest.approx(20.0, abs=0.05)
    nadir = np.array([0.0, 0.0, -1.0])
    tilt = np.degrees(np.arccos(np.clip(flight.site_T_cam[:, :3, 2] @ nadir, -1, 1)))
    assert 0.2 < np.sqrt(np.mean(tilt ** 2)) < 1.5
    step = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert step.max() < 0.01  # slow: under 25 cm/s


def test_follow_keeps_the_target_near_the_image_centre():
    flight = simulate_paving(PavingConfig(seed=5, frames=750, width_px=640, altitude_m=20.0, follow=True, follow_mode="smooth",
                                          speed_mps=2.5))
    target = flight.targets[0]
    lag = np.linalg.norm(flight.site_T_cam[:, :2, 3] - target.site_t_target[:, :2], axis=1)
    assert lag.max() < 1.5  # lags only while the target speeds up, slows or reverses
    assert flight.target_visible(target).all()
    assert np.ptp(flight.site_T_cam[:, 0, 3]) > 10  # it really moves along the road


def test_marker_area_ratio_falls_as_one_over_altitude_squared():
    """S_m (marker image area / image area), the paving paper's Table 1 trend."""
    altitudes = np.array([13.0, 17.0, 22.0, 27.0])
    ratios = np.array([simulate_paving(PavingConfig(seed=1, frames=1, width_px=640, altitude_m=h)).feature_area_ratio()
                       for h in altitudes])
    assert np.all(np.diff(ratios) < 0)
    scaled = ratios * altitudes ** 2
    assert np.ptp(scaled) / scaled.mean() < 0.08
    # A 0.5 m marker seen by an 84 deg 16:9 camera from 20 m covers ~4e-4 of the image.
    assert 3e-4 < np.interp(20.0, altitudes, ratios) < 6e-4


@pytest.mark.slow
def test_render_frame_is_deterministic_in_any_order():
    flight = simulate_paving(PavingConfig(seed=3, frames=5, width_px=640, altitude_m=15.0,
                                          degradations=Degradations(sensor_noise_dn=2.0)))
    later = flight.render_frame(4)
    first = flight.render_frame(0)
    assert np.array_equal(flight.render_frame(4), later)
    assert not np.array_equal(first, later)


@pytest.mark.slow
def test_degradations_change_the_image_and_detection_still_works():
    base = dict(seed=7, frames=5, width_px=960, altitude_m=13.0)
    clean = simulate_paving(PavingConfig(**base))
    harsh = simulate_paving(PavingConfig(**base, degradations=parse_noise("harsh,occluders=1,distractors=10")))
    site_ids = {m.marker_id for m in clean.markers} | {t.marker_id for t in clean.targets}
    frame = 2
    a, b = clean.render_frame(frame), harsh.render_frame(frame)
    assert np.abs(a.astype(float) - b.astype(float)).mean() > 3
    in_view = set(clean.area_ratios(frame))
    found_clean = set(_detect(a))
    found_harsh = set(_detect(b))
    assert in_view <= found_clean
    assert len(in_view & found_harsh) >= len(in_view) - 1  # one marker may be under the occluder
    assert clean.targets[0].marker_id in found_harsh
    strays = found_harsh - site_ids
    assert strays and strays <= set(harsh.distractor_ids)  # markers the site does not know are in view
    assert not set(harsh.distractor_ids) & site_ids


def test_calibration_error_reports_a_wrong_camera():
    config = PavingConfig(seed=1, frames=1, width_px=960, calibration_error=parse_calibration_error("f=0.5%,cx=2,k1=0.01", 960))
    flight = simulate_paving(config)
    true, reported = flight.camera.camera_matrix, flight.reported_camera.camera_matrix
    assert reported[0, 0] / true[0, 0] == pytest.approx(1.005)
    assert reported[0, 2] - true[0, 2] == pytest.approx(2.0)
    assert flight.reported_camera.dist_coeffs[0] - flight.camera.dist_coeffs[0] == pytest.approx(0.01)
    assert parse_calibration_error("none", 960).is_zero
    assert parse_calibration_error("mild", 3840) == CalibrationError(0.003, 4.0, -3.0, (0.006,))


def test_noise_spec_parsing():
    assert parse_noise("none") == Degradations()
    spec = parse_noise("mild,exposure=1/250,jpeg=80")
    assert spec.exposure_s == pytest.approx(0.004) and spec.jpeg_quality == 80 and spec.sensor_noise_dn > 0


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["ffmpeg", "opencv"])
def test_video_writer_round_trip_and_interrupted_run(tmp_path, rng, backend):
    frames = [np.clip(rng.normal(120, 30, (90, 160, 3)), 0, 255).astype(np.uint8) for _ in range(6)]
    frames = [cv2.GaussianBlur(f, (0, 0), 2) for f in frames]
    path = tmp_path / f"{backend}.mp4"
    with pytest.raises(KeyboardInterrupt):
        with VideoWriter(path, 160, 90, 25, backend=backend) as video:
            for i, frame in enumerate(frames):
                if i == 4:
                    raise KeyboardInterrupt  # an interrupted run still leaves a playable file
                video.write(frame)
    assert video.backend == backend
    info = probe_video(path)
    assert (info.width_px, info.height_px) == (160, 90) and info.fps == pytest.approx(25)
    decoded = [f.image for f in iter_frames(path)]
    assert len(decoded) == 4
    psnr = [cv2.PSNR(d, f) for d, f in zip(decoded, frames)]
    assert min(psnr) > (34 if backend == "ffmpeg" else 25)


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", "simulate", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


@pytest.mark.slow
def test_cli_writes_a_contract_directory(tmp_path):
    out = tmp_path / "flight"
    result = _run_cli("paving", "--out", str(out), "--frames", "6", "--width", "960", "--seed", "3",
                      "--altitude", "15", "--calibration-error", "mild", "--noise", "mild")
    assert result.returncode == 0, result.stderr
    assert "s per frame" in result.stdout and "S_m" in result.stdout and "at 15 m" in result.stdout

    info = probe_video(out / "video.mp4")
    assert (info.width_px, info.height_px, info.fps) == (960, 540, 25.0)
    assert len(list(iter_frames(out / "video.mp4"))) == 6

    camera, true_camera = load_camera(out / "camera.yaml"), load_camera(out / "truth" / "camera_true.yaml")
    assert (camera.width_px, camera.height_px) == (960, 540)
    assert camera.fx / true_camera.fx == pytest.approx(1.003)

    site, site_true = load_site(out / "site.yaml"), load_site(out / "truth" / "site_true.yaml")
    assert site.dictionary == "DICT_6X6_250" and site.marker_size_m == 0.5
    assert len(site.feature_markers) == 10 and feature_spread(site)[1] > 1.0
    assert [t.name for t in site.targets] == ["roller1"] and site.targets[0].marker_height_m == 1.10
    offsets = [np.linalg.norm(a.site_t_marker - b.site_t_marker) for a, b in zip(site.feature_markers, site_true.feature_markers)]
    assert 0 < np.mean(offsets) < 0.25 and all(m.sigma_m == 0.05 for m in site.feature_markers)

    t, frames, site_T_cam = read_camera_csv(out / "truth" / "camera.csv")
    np.testing.assert_allclose(t, np.arange(6) / 25.0)
    np.testing.assert_array_equal(frames, np.arange(6))
    assert np.all(site_T_cam[:, 2, 2] < -0.99)  # the optical axis points down
    assert site_T_cam[0, 2, 3] == pytest.approx(15.0, abs=0.1)
    target = read_target_csv(out / "truth" / "roller1.csv")
    assert len(target) == 6 and np.all(target["z"] == 1.10) and np.all(target["visible"] == 1)

    # The written truth matches the video: the target marker is detected where truth/ puts it.
    image = next(iter_frames(out / "video.mp4")).image
    found = _detect(image)
    assert 0 in found
    rvec, _ = cv2.Rodrigues(invert(site_T_cam[0])[:3, :3])
    centre_px, _ = cv2.projectPoints(np.array([[target["x"][0], target["y"][0], target["z"][0]]]), rvec,
                                     invert(site_T_cam[0])[:3, 3], true_camera.camera_matrix, true_camera.dist_coeffs)
    assert np.linalg.norm(found[0].mean(axis=0) - centre_px.ravel()) < 0.5


@pytest.mark.slow
def test_cli_rejects_bad_options_with_one_line(tmp_path):
    for args, where in ((["--width", "961"], "--width"), (["--noise", "fog=3"], "--noise"),
                        (["--altitude", "1"], "--altitude"), (["--calibration-error", "f=abc"], "--calibration-error")):
        result = _run_cli("paving", "--out", str(tmp_path / "x"), "--frames", "2", *args)
        assert result.returncode == 2
        last = result.stderr.strip().splitlines()[-1]
        assert last.startswith(f"skygraph: error: {where}: "), last


# ---------------------------------------------------------------------------
# the pipeline API: PavingSimulationRequest -> run_paving_simulation


@pytest.mark.parametrize("build, line", [
    (lambda out: PavingSimulationRequest(out=out, crf=99), "--crf: expected 0..51, got 99"),
    (lambda out: PavingSimulationRequest(out=out, flight=PavingConfig(width_px=961)),
     "--width: expected a width giving an even 16:9 image (H.264), e.g. 640, 960, 1920, 3840; got 961"),
    (lambda out: paving_config(altitude_m=math.nan), "--altitude: expected a finite number, got nan"),
    (lambda out: paving_config(frames=0), "--frames: expected at least 1, got 0"),
    (lambda out: sensor_logs({"format": "csv", "rate_hz": 0.3}, None),
     "--gps-rate: expected 0.01..100 Hz with a period of whole hundredths of a second (NMEA time), e.g. 1, 2, 5, "
     "10, 20; got 0.3"),
])
def test_a_bad_simulation_request_raises_the_commands_one_line_error(tmp_path, build, line):
    from skygraph.errors import ConfigError

    with pytest.raises(ConfigError) as raised:
        build(tmp_path / "x")
    assert str(raised.value) == line


@pytest.mark.slow
def test_run_paving_simulation_writes_what_the_command_writes(tmp_path):
    cli_out, api_out = tmp_path / "cli", tmp_path / "api"
    result = _run_cli("paving", "--out", str(cli_out), "--frames", "3", "--width", "640", "--seed", "2",
                      "--noise", "mild", "--gps", "csv", "--srt")
    assert result.returncode == 0, result.stderr
    request = PavingSimulationRequest(out=api_out, flight=paving_config(seed=2, frames=3, width_px=640,
                                                                        degradations=parse_noise("mild")),
                                      logs=sensor_logs({"format": "csv"}, {}))
    outcome = run_paving_simulation(request)
    assert outcome.frames == 3 and set(outcome.logs.gps_files) == {"roller1"}
    files = sorted(p.relative_to(cli_out) for p in cli_out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(api_out) for p in api_out.rglob("*") if p.is_file())
    for name in files:
        # simulation.json holds the seconds per frame; manifest.json and the lock, the process and the time.
        if name not in (Path("truth/simulation.json"), Path("manifest.json"), Path(".skygraph.lock")):
            assert (api_out / name).read_bytes() == (cli_out / name).read_bytes(), name
