"""Fisheye lenses (OpenCV's equidistant model): the lens module's round trip, GTSAM's
Cal3Fisheye against cv2.fisheye, camera.yaml, the renderer, calibrate, track and park."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import gtsam
import numpy as np
import pytest

from skygraph.config.camera import load_camera, save_camera
from skygraph.datasets.render import undistorted_rays
from skygraph.datasets.scene import fisheye_4k_camera
from skygraph.estimation import factors
from skygraph.frontend import lens
from skygraph.frontend.types import CameraModel
from skygraph.frontend.undistort import undistort_px
from skygraph.simulation import camera_model

SIM = fisheye_4k_camera().scaled(0.25)  # 960 x 540
CAMERA = camera_model(SIM)


def _image_points(camera: CameraModel, rng, n=400) -> np.ndarray:
    return np.column_stack([rng.uniform(-0.5, camera.width_px - 0.5, n), rng.uniform(-0.5, camera.height_px - 0.5, n)])


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", *args], capture_output=True, text=True, cwd=cwd)


def test_the_simulators_fisheye_is_wide_and_monotonic():
    assert CAMERA.distortion_model == "equidistant" and CAMERA.is_fisheye
    corners = np.array([[-0.5, -0.5], [SIM.width_px - 0.5, SIM.height_px - 0.5], [-0.5, CAMERA.cy], [SIM.width_px - 0.5, CAMERA.cy]])
    theta = np.degrees(np.arctan(np.linalg.norm(undistorted_rays(SIM, corners), axis=1)))
    assert theta[2] + theta[3] == pytest.approx(100.0, abs=0.5)  # across the width
    assert 110 < 2 * theta[0] < 120  # across the diagonal
    k1, k2, k3, k4 = SIM.dist_coeffs
    t2 = np.linspace(0, np.radians(80), 200) ** 2
    assert np.all(1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4))) > 0)


def test_fisheye_round_trip_pixels_rays_pixels(rng):
    """Project with the lens module, undistort, and back: the same points to 1e-9."""
    pixels = _image_points(CAMERA, rng)
    rays = lens.undistort_points(CAMERA, pixels)
    np.testing.assert_allclose(lens.project_rays(CAMERA, np.column_stack([rays, np.ones(len(rays))])), pixels, atol=1e-9)
    # ... through the ideal pinhole pixels of the same K, as the frontend uses them
    ideal = undistort_px(CAMERA, pixels)
    np.testing.assert_allclose(lens.distort_ideal_px(CAMERA, ideal), pixels, atol=1e-9)
    # ... and from rays: points in front of the camera to pixels and back to the same rays
    points = np.column_stack([rng.uniform(-1.0, 1.0, (50, 2)), np.ones(50)]) * rng.uniform(2, 30, (50, 1))
    uv = lens.project_points(CAMERA, points, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(lens.undistort_points(CAMERA, uv), points[:, :2] / points[:, 2:], atol=1e-9)
    # The estimation's numpy model is the same lens
    np.testing.assert_allclose(factors.undistort_normalised(CAMERA, pixels), rays, atol=1e-10)
    back = factors.normalised_to_pixels(CAMERA, factors.distort(CAMERA, rays))
    np.testing.assert_allclose(back, pixels, atol=1e-9)


def test_gtsam_cal3fisheye_projects_as_cv2_fisheye(rng):
    points = np.column_stack([rng.uniform(-1.1, 1.1, (60, 2)), np.ones(60)]) * rng.uniform(1, 40, (60, 1))
    site_T_cam = np.eye(4)
    site_T_cam[:3, :3] = cv2.Rodrigues(rng.normal(0, 0.1, 3))[0]
    site_T_cam[:3, 3] = rng.normal(0, 1, 3)
    site_points = points @ site_T_cam[:3, :3].T + site_T_cam[:3, 3]
    cam_T_site = np.linalg.inv(site_T_cam)
    rvec = cv2.Rodrigues(cam_T_site[:3, :3])[0]
    opencv, _ = cv2.fisheye.projectPoints(site_points.reshape(-1, 1, 3), rvec, cam_T_site[:3, 3].reshape(3, 1).copy(),
                                          CAMERA.camera_matrix, CAMERA.dist_coeffs.reshape(4, 1))
    calibration = factors.calibration(CAMERA)
    assert isinstance(calibration, gtsam.Cal3Fisheye)
    camera = gtsam.PinholeCameraCal3Fisheye(factors.pose3_from_matrix(site_T_cam), calibration)
    predicted = np.array([camera.project(p) for p in site_points])
    np.testing.assert_allclose(predicted, opencv.reshape(-1, 2), atol=1e-6)
    # the numpy projection the gate uses, and the projection factor, agree
    in_camera = (site_points - site_T_cam[:3, 3]) @ site_T_cam[:3, :3]
    numpy_px, ahead = factors.project_cal3ds2(calibration, in_camera)
    assert ahead.all()
    np.testing.assert_allclose(numpy_px, predicted, atol=1e-6)
    values = gtsam.Values()
    values.insert(1, factors.pose3_from_matrix(site_T_cam))
    values.insert(2, site_points[0])
    factor = factors.projection_factor(predicted[0], gtsam.noiseModel.Isotropic.Sigma(2, 1.0), 1, 2, calibration)
    assert isinstance(factor, gtsam.GenericProjectionFactorCal3Fisheye)
    assert np.abs(factor.unwhitenedError(values)).max() < 1e-9
    # a fisheye's pixels go into the graph as measured
    pixels = _image_points(CAMERA, rng, 10)
    np.testing.assert_array_equal(factors.cal3ds2_pixels(CAMERA, pixels), pixels)


def test_the_renderers_rays_invert_cv2_fisheye_over_the_whole_image():
    u, v = np.meshgrid(np.arange(-1, SIM.width_px + 1, 7.0), np.arange(-1, SIM.height_px + 1, 7.0))
    pixels = np.column_stack([u.ravel(), v.ravel()])
    rays = undistorted_rays(SIM, pixels)
    back = SIM.project(np.column_stack([rays, np.ones(len(rays))]), np.eye(4))
    assert np.abs(back - pixels).max() < 1e-6


def test_camera_yaml_fisheye_round_trip(tmp_path):
    path = tmp_path / "camera.yaml"
    save_camera(path, CAMERA)
    assert "distortion_model: equidistant" in path.read_text()
    loaded = load_camera(path)
    assert loaded.distortion_model == "equidistant"
    np.testing.assert_array_equal(loaded.camera_matrix, CAMERA.camera_matrix)
    np.testing.assert_array_equal(loaded.dist_coeffs, CAMERA.dist_coeffs)
    # Kalibr's and OpenCV users' word for it, and a 4x1 D as cv2.fisheye gives it
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 960)
    storage.write("image_height", 540)
    storage.write("camera_matrix", np.asarray(CAMERA.camera_matrix))
    storage.write("distortion_coefficients", np.asarray(CAMERA.dist_coeffs).reshape(4, 1))
    storage.write("distortion_model", "fisheye")
    storage.release()
    assert load_camera(path).is_fisheye


def test_camera_yaml_without_a_model_stays_plumb_bob(tmp_path):
    path = tmp_path / "camera.yaml"
    pinhole = CameraModel(640, 480, [[500, 0, 320], [0, 500, 240], [0, 0, 1]], [-0.1, 0.01, 0, 0, 0])
    save_camera(path, pinhole)
    assert "distortion_model" not in path.read_text()
    assert load_camera(path).distortion_model == "plumb_bob"


@pytest.mark.parametrize("line, message", [
    ("distortion_model: kannala_brandt",
     "distortion_model: expected one of plumb_bob, radtan, equidistant, fisheye, got 'kannala_brandt'"),
    ("distortion_model: equidistant",  # with five coefficients
     "distortion_coefficients: expected 4 numbers (k1 k2 k3 k4) for distortion_model equidistant, got 5"),
])
def test_a_bad_distortion_model_is_a_one_line_error(tmp_path, monkeypatch, capsys, line, message):
    from skygraph.cli import main

    path = tmp_path / "camera.yaml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 640)
    storage.write("image_height", 480)
    storage.write("camera_matrix", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
    storage.write("distortion_coefficients", np.array([[-0.1, 0.01, 0.0, 0.0, 0.0]]))
    storage.release()
    path.write_text(path.read_text() + line + "\n")
    (tmp_path / "site.yaml").write_text("dictionary: DICT_6X6_250\nmarker_size: 0.5\n")
    monkeypatch.chdir(tmp_path)
    assert main(["track", "video.mp4", "--camera", "camera.yaml", "--site", "site.yaml", "--out", "run"]) != 0
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"skygraph: error: camera.yaml: {message}"


@pytest.mark.slow
def test_calibrate_model_fisheye_recovers_the_rendered_lens(tmp_path, capsys):
    from skygraph.cli import main
    from skygraph.datasets.boards import chessboard_views

    camera = fisheye_4k_camera().scaled(1280 / 3840)
    for i, image in enumerate(chessboard_views(camera, 9, 6, 0.025, 12, np.random.default_rng(5))):
        cv2.imwrite(str(tmp_path / f"view_{i:02d}.png"), image)
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", "--images", str(tmp_path / "view_*.png"), "--chessboard", "9x6", "--square", "0.025",
                 "--model", "fisheye", "--out", str(out)]) == 0
    assert "k1 k2 k3 k4, equidistant" in capsys.readouterr().out
    fitted = load_camera(out)
    assert fitted.distortion_model == "equidistant" and fitted.rms_px < 0.2
    K = camera.camera_matrix
    for got, true in ((fitted.fx, K[0, 0]), (fitted.fy, K[1, 1]), (fitted.cx, K[0, 2]), (fitted.cy, K[1, 2])):
        assert abs(got - true) / true < 0.005
    # k1..k4 trade off against each other; the lens they describe is the same where the
    # boards were (the image's corners, beyond every view, are extrapolated)
    u, v = np.meshgrid(np.linspace(0.15, 0.85, 15) * camera.width_px, np.linspace(0.15, 0.85, 9) * camera.height_px)
    pixels = np.column_stack([u.ravel(), v.ravel()])
    points = np.column_stack([undistorted_rays(camera, pixels), np.ones(len(pixels))])
    assert np.abs(lens.project_rays(fitted, points) - pixels).max() < 0.5


@pytest.fixture(scope="module")
def fisheye_flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("fisheye") / "flight"
    done = _cli("simulate", "paving", "--out", str(out), "--lens", "fisheye", "--width", "640", "--frames", "15",
                "--altitude", "12", "--seed", "3")
    assert done.returncode == 0, done.stderr
    return out


@pytest.mark.slow
def test_a_fisheye_flight_is_tracked_end_to_end(fisheye_flight, tmp_path):
    camera = load_camera(fisheye_flight / "camera.yaml")
    assert camera.is_fisheye
    run = tmp_path / "run"
    done = _cli("track", str(fisheye_flight / "video.mp4"), "--camera", str(fisheye_flight / "camera.yaml"),
                "--site", str(fisheye_flight / "site.yaml"), "--out", str(run))
    assert done.returncode == 0, done.stderr
    done = _cli("evaluate", "--estimate", str(run), "--truth", str(fisheye_flight / "truth"))
    assert done.returncode == 0, done.stderr
    roller = json.loads((run / "metrics.json").read_text())["targets"]["roller1"]
    assert roller["coverage"] > 0.8
    assert roller["horizontal"]["p95"] < 0.15  # survey noise (5 cm) dominates at this size
    refused = _cli("track", str(fisheye_flight / "video.mp4"), "--camera", str(fisheye_flight / "camera.yaml"),
                   "--site", str(fisheye_flight / "site.yaml"), "--refine-intrinsics", "--out", str(tmp_path / "r2"))
    assert refused.returncode != 0
    assert refused.stderr.strip().splitlines()[-1].startswith("skygraph: error: --refine-intrinsics: not supported for a fisheye")


@pytest.mark.slow
def test_park_runs_on_a_fisheye_parking_render(tmp_path):
    flight = tmp_path / "parking"
    done = _cli("simulate", "parking", "--out", str(flight), "--lens", "fisheye", "--width", "960", "--frames", "6",
                "--altitude", "10")
    assert done.returncode == 0, done.stderr
    assert load_camera(flight / "camera.yaml").is_fisheye
    done = _cli("park", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                "--vehicle", str(flight / "vehicle.yaml"), "--out", str(tmp_path / "run"))
    assert done.returncode == 0, done.stderr
    with open(tmp_path / "run" / "spots.csv") as f:
        rows = [r for r in csv.reader(line for line in f if not line.startswith("#"))][1:]
    assert len({r[0] for r in rows}) >= 5  # spots found through the fisheye's undistorted working view
