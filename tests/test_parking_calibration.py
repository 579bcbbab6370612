"""The smoother's stated distance std against its errors on a rendered parking
flight, and the roof-marker corner sigma against the detector's measured noise."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from skygraph.datasets.parking import ParkingConfig, simulate_parking
from skygraph.estimation.parking.types import ParkingOptions, marker_corner_sigma_px
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.parking.park import ParkOptions, park_frames, solve_park
from skygraph.paving.simulate import camera_model
from skygraph.parking.simulate import vehicle_of

pytestmark = pytest.mark.slow


def _project(points_map: np.ndarray, map_T_cam: np.ndarray, camera) -> np.ndarray:
    cam_T_map = np.linalg.inv(map_T_cam)
    rvec, _ = cv2.Rodrigues(cam_T_map[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(points_map, dtype=np.float64).reshape(-1, 3), rvec, cam_T_map[:3, 3],
                              camera.camera_matrix, camera.dist_coeffs)
    return uv.reshape(-1, 2)


@pytest.fixture(scope="module")
def flight():
    # The standstill and the drive along the aisle, 8 s at 5 fps (the frame rate
    # scripts/compare_parking.py judges the calibration at).
    return simulate_parking(ParkingConfig(width_px=960, fps=5.0, frames=40, seed=11, altitude_m=21.0))


@pytest.fixture(scope="module")
def run(flight, tmp_path_factory):
    """Pass 1 on the H.264 video, as `skygraph park` reads it (compression is part of the noise)."""
    from skygraph.datasets.video import iter_frames
    from skygraph.parking.simulate import write_parking

    out = tmp_path_factory.mktemp("calibration")
    write_parking(flight, out)
    camera, vehicle = camera_model(flight.reported_camera), vehicle_of(flight)
    detector = MarkerDetector(DetectorConfig(vehicle.dictionary), camera)
    return park_frames(iter_frames(out / "video.mp4"), detector, camera, vehicle, ParkOptions(), 5.0)


def test_roof_marker_sigma_is_the_detectors_measured_corner_noise(flight, run):
    """The stated sigma is above the noise measured on the video (0.016 px per axis
    on a 5 fps flight) but within five times it, not the 1.1 px of the old 0.5 px *
    160 / perimeter law."""
    camera = camera_model(flight.camera)
    errors, stated = [], []
    for record in run.records:
        marker = record.markers.by_id().get(flight.vehicle.marker_id)
        if marker is None:
            continue
        errors.append(marker.corners_px - _project(flight.marker_corners_map(record.frame),
                                                   flight.map_T_cam[record.frame], camera))
        stated.append(marker_corner_sigma_px(marker.perimeter_px, ParkingOptions()))
    assert len(errors) >= 0.9 * len(run.records)
    rms_per_axis = float(np.sqrt(np.mean(np.square(errors))))
    sigma = float(np.median(stated))
    assert rms_per_axis <= sigma <= 5.0 * max(rms_per_axis, 0.005), (rms_per_axis, sigma)


def test_smoother_distance_std_contains_its_errors_as_a_gaussian_would(flight, run):
    camera, vehicle = camera_model(flight.reported_camera), vehicle_of(flight)
    solution, _ = solve_park(run, camera, vehicle, ParkOptions(method="smoother"))
    assert solution.label == "smoother", solution.fallback_reason
    # Tool ids to truth spots: each mapped corner's nearest truth corner.
    corners = {(s, c): np.array([x, y]) for s, c, x, y, _ in solution.spots}
    truth_of = {}
    for (s, c), xy in corners.items():
        d = np.linalg.norm(flight.spot_corners_map[:, c] - xy, axis=1)
        i = int(np.argmin(d))
        if d[i] < 0.1:
            truth_of[(s, c)] = i
    assert len(truth_of) >= 0.95 * len(corners)
    errors, stds = [], []
    for f, _, s, c, distance, std, _ in solution.distances:
        if (s, c) not in truth_of:
            continue
        true = np.linalg.norm(flight.spot_corners_map[truth_of[(s, c)], c] - flight.vehicle_xy_yaw[f, :2])
        if true <= 10.0:
            errors.append(distance - true)
            stds.append(std)
    errors, stds = np.array(errors), np.array(stds)
    assert len(errors) > 800 and np.all(np.isfinite(stds))
    z = np.abs(errors) / stds
    rms = float(np.sqrt(np.mean(errors ** 2)))
    assert rms < 0.015, rms
    # One short flight's rows share its map-frame error and its few corners'
    # biases, so its containment says little on its own (measured here: 0.93 within
    # 1 sigma, std 0.68 cm against 0.42 cm RMS); the pooled target (60-76 %, 2 sigma
    # >= 90 %) is judged by scripts/compare_parking.py. The old marker law stated
    # about four times the error.
    assert np.mean(z <= 1) >= 0.6, (np.mean(z <= 1), rms, np.median(stds))
    assert np.mean(z <= 2) >= 0.9, np.mean(z <= 2)
    assert 0.5 * rms <= np.median(stds) <= 2.0 * rms, (np.median(stds), rms)
