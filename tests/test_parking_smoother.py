"""skygraph.estimation.parking.smooth_parking on observations made by projecting the
simulator's true geometry (spot corners, roof-marker corners) through its true
camera with cv2.projectPoints, plus seeded pixel noise, with corners missing
where cars hide them and at random."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from skygraph.datasets.parking import ParkingConfig, simulate_parking
from skygraph.estimation.parking.smoother import smooth_parking
from skygraph.estimation.parking.types import ParkingOptions, marker_corner_sigma_px
from skygraph.estimation.parking.metrics import rigid_2d
from skygraph.estimation.types import NO_DATA
from skygraph.frontend.types import CameraModel, FrameDetections, FrameSpots, MarkerDetection, SpotObservation
from skygraph.parking.simulate import vehicle_of

FRAMES = 40
#: 40 frames over 24 s: the whole manoeuvre, standstills, the turn and the car
#: parked, so the 0-2 m bin has rows.
FPS = 1.65
SPOT_SIGMA_PX = 0.3
"""At 960 px, i.e. 1.2 px at 4K: line-corner intersections are less sharp than markers."""
MARKER_SIGMA_PX = 0.1
"""Per-axis sigma of the roof-marker corners at its ~70 px perimeter (ParkingOptions' law), above the measured 0.016 px."""
#: The simulator's gimbal wanders by 0.3 deg RMS about nadir.
OPTIONS = ParkingOptions(marker_sigma_px=MARKER_SIGMA_PX, camera_tilt_sigma_rad=math.radians(0.35))
#: The simulated world as it is: a flat lot, a car that does not tilt, Gaussian
#: pixel noise without outliers. The defaults allow for real cars and lots (5 mrad
#: of body roll, 1 cm of paint and camber) and for outliers (Huber), which on this
#: world make the stated std some 10 % larger than the errors.
MATCHED = replace(OPTIONS, robust_kernel="none", vehicle_tilt_sigma_rad=0.001, vehicle_height_sigma_m=0.001,
                  ground_sigma_m=0.001)
K3 = 0.01
"""Added to the simulator's lens, so the k3 path (factors.cal3ds2_pixels) is exercised."""


def _project(points_map: np.ndarray, map_T_cam: np.ndarray, camera: CameraModel) -> np.ndarray:
    cam_T_map = np.linalg.inv(map_T_cam)
    rvec, _ = cv2.Rodrigues(cam_T_map[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(points_map, dtype=np.float64).reshape(-1, 3), rvec, cam_T_map[:3, 3],
                              camera.camera_matrix, camera.dist_coeffs)
    return uv.reshape(-1, 2)


def _marker_sigma(corners_px: np.ndarray) -> float:
    """The sigma the smoother assumes for this marker (skygraph.estimation.noise.corner_sigma_px)."""
    perimeter = MarkerDetection(0, corners_px).perimeter_px
    return marker_corner_sigma_px(perimeter, OPTIONS)


class Scenario:
    """The truth of one simulated flight and observations of it."""

    def __init__(self, seed: int, drop: float = 0.1, only_in: dict | None = None):
        flight = simulate_parking(ParkingConfig(width_px=960, frames=FRAMES, fps=FPS, seed=seed))
        rng = np.random.default_rng(seed + 7000)
        dist = np.array(flight.camera.dist_coeffs, dtype=float)
        dist[4] += K3
        self.camera = CameraModel(flight.camera.width_px, flight.camera.height_px, flight.camera.camera_matrix, dist)
        self.flight, self.vehicle = flight, vehicle_of(flight)
        # The tool's own spot ids: unrelated to the truth's.
        self.tool_ids = 300 + rng.permutation(len(flight.spot_ids)) * 3
        self.truth_of = {int(t): i for i, t in enumerate(self.tool_ids)}
        _, visible = flight.corner_visibility
        ground = np.concatenate([flight.spot_corners_map, np.zeros((*flight.spot_corners_map.shape[:2], 1))], axis=2)
        self.spots, self.markers = [], []
        for f in range(flight.frames):
            stamp = int(round(flight.t_s[f] * 1e9))
            observations = []
            for i in range(len(flight.spot_ids)):
                seen = [c for c in range(4) if visible[f, i, c] and rng.random() >= drop]
                if only_in is not None:
                    seen = [c for c in seen if (i, c) not in only_in or f in only_in[(i, c)]]
                if seen:
                    uv = _project(ground[i, seen], flight.map_T_cam[f], self.camera)
                    uv += rng.normal(0.0, SPOT_SIGMA_PX, uv.shape)
                    observations.append(SpotObservation(int(self.tool_ids[i]), tuple(seen), uv, SPOT_SIGMA_PX))
            self.spots.append(FrameSpots(f, stamp, tuple(observations)))
            markers = ()
            if f not in (17, 18):  # the marker missed in two frames: bridged by the motion model
                uv = _project(flight.marker_corners_map(f), flight.map_T_cam[f], self.camera)
                uv += rng.normal(0.0, _marker_sigma(uv), uv.shape)
                markers = (MarkerDetection(self.vehicle.marker_id, uv),)
            self.markers.append(FrameDetections(f, stamp, markers))

    def solve(self, options: ParkingOptions = OPTIONS):
        return smooth_parking(self.spots, self.markers, self.camera, self.vehicle, options)

    def truth_xy(self, corner) -> np.ndarray:
        return self.flight.spot_corners_map[self.truth_of[corner.spot_id], corner.corner]

    def distance_errors(self, result) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(signed error, true distance, stated std) of every distance row."""
        d = result.distances
        truth = np.array([self.flight.spot_corners_map[self.truth_of[int(s)], int(c)] for s, c in zip(d.spot_id, d.corner)])
        true = np.linalg.norm(truth - self.flight.vehicle_xy_yaw[d.frame, :2], axis=1)
        return d.distance_m - true, true, d.std_m


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return Scenario(seed=0)


@pytest.fixture(scope="module")
def result(scenario):
    return scenario.solve()


def test_solve_converges_with_every_frame_and_corner(scenario, result):
    assert result.ok, result.reason
    assert [v.frame for v in result.vehicle] == list(range(FRAMES))
    assert [v.observed for v in result.vehicle] == [f not in (17, 18) for f in range(FRAMES)]
    seen = {(o.spot_id, c) for fs in scenario.spots for o in fs.spots for c in o.corner_index}
    assert {(c.spot_id, c.corner) for c in result.corners} == seen
    # Every mapped corner in every frame, once.
    assert len(result.distances) == FRAMES * len(result.corners)
    assert result.outlier_corners == 0


def test_map_frame_is_the_first_car_pose(result):
    first = result.vehicle[0]
    assert (first.x_m, first.y_m, first.yaw_rad) == pytest.approx((0.0, 0.0, 0.0), abs=1e-3)
    assert np.all(first.std < 1e-3)


def test_spot_corners_mapped_to_a_centimetre(scenario, result):
    estimate = np.array([c.map_xy for c in result.corners])
    truth = np.array([scenario.truth_xy(c) for c in result.corners])
    # In the map frame the whole map carries the first car pose's error (its yaw is
    # one small marker's); the map's shape is what the corners themselves fix.
    R, t = rigid_2d(estimate, truth)
    shape_error = np.linalg.norm(estimate @ R.T + t - truth, axis=1)
    assert np.sqrt(np.mean(shape_error**2)) < 0.012
    assert np.max(shape_error) < 0.03
    raw = np.linalg.norm(estimate - truth, axis=1)
    assert np.max(raw) < 0.3
    # The raw error is the gauge's: within 3 sigma of each corner's stated map covariance.
    mahalanobis = [math.sqrt(e @ np.linalg.solve(c.covariance, e)) for e, c in zip(estimate - truth, result.corners)]
    assert np.median(mahalanobis) < 3.0


def test_distances_within_two_centimetres_rms(scenario, result):
    error, true, _ = scenario.distance_errors(result)
    near = true < 10.0
    assert near.sum() > 1000 and np.any(true < 2.0)
    assert np.sqrt(np.mean(error[near] ** 2)) <= 0.02
    assert np.max(np.abs(error[near])) < 0.08


def test_vehicle_trajectory_bridges_missed_marker(scenario, result):
    truth = scenario.flight.vehicle_xy_yaw
    xy = np.array([[v.x_m, v.y_m] for v in result.vehicle])
    error = np.linalg.norm(xy - truth[:, :2], axis=1)
    # The map frame's yaw error moves a car 7 m away by centimetres; bridged frames are no worse.
    assert np.max(error) < 0.15
    assert error[17] < 0.15 and error[18] < 0.15
    std = np.array([v.std for v in result.vehicle])
    assert np.all(np.isfinite(std)) and std[17, 0] > 0


@pytest.mark.slow
def test_distance_std_calibrated_over_seeds(scenario):
    """Pooled over four flights (the rows of one flight share its scale and tilt
    errors, so one flight says little). Measured: 0.77 within 1 sigma, 0.98 within
    2 (a Monte Carlo over pixel noise on one flight gives 0.72): the motion model
    allows harder manoeuvres than the simulator's smooth ramps."""
    z = []
    for s in (scenario, Scenario(seed=1), Scenario(seed=2), Scenario(seed=3)):
        r = s.solve(MATCHED)
        assert r.ok, r.reason
        error, true, std = s.distance_errors(r)
        near = true < 10.0
        z.append(np.abs(error[near]) / std[near])
    z = np.concatenate(z)
    assert 0.60 <= np.mean(z <= 1) <= 0.80
    assert np.mean(z <= 2) >= 0.93


def test_distance_std_keeps_the_car_corner_correlation(scenario, result):
    """The car and a corner are both placed through the same cameras, so their
    map-frame errors (the first pose's yaw, the scale) largely cancel in the
    distance: its std is far below that of independent errors."""
    vehicle = {v.frame: v for v in result.vehicle}
    corners = {(c.spot_id, c.corner): c for c in result.corners}
    d = result.distances
    ratios = []
    for row in range(0, len(d), 37):
        v, c = vehicle[int(d.frame[row])], corners[(int(d.spot_id[row]), int(d.corner[row]))]
        u = (c.map_xy - [v.x_m, v.y_m]) / d.distance_m[row]
        independent = math.sqrt(u @ v.covariance[:2, :2] @ u + u @ c.covariance @ u)
        ratios.append(d.std_m[row] / independent)
    assert np.median(ratios) < 0.7


def test_corner_seen_in_few_frames_has_larger_std(scenario, result):
    """The car's own uncertainty (one small marker a frame) dominates every distance's
    std, so a corner's sightings change it by some per cent (the two solves also
    linearise at slightly different points, hence the loose per-frame bound)."""
    counts = {(c.spot_id, c.corner): c.frames_seen for c in result.corners}
    key = max(counts, key=counts.get)  # the corner seen most
    truth_key = (scenario.truth_of[key[0]], key[1])
    frames = [fs.frame for fs in scenario.spots if any(o.spot_id == key[0] and key[1] in o.corner_index for o in fs.spots)]
    sparse = Scenario(seed=0, only_in={truth_key: set(frames[:2])})
    r = sparse.solve()
    assert r.ok, r.reason
    before = next(c for c in result.corners if (c.spot_id, c.corner) == key)
    after = next(c for c in r.corners if (c.spot_id, c.corner) == key)
    assert after.frames_seen == 2 and before.frames_seen > 20
    assert np.trace(after.covariance) > 1.03 * np.trace(before.covariance)

    def distance_std(res, corner):
        d = res.distances
        return d.std_m[(d.spot_id == corner[0]) & (d.corner == corner[1])]

    ratio = distance_std(r, key) / distance_std(result, key)
    assert np.mean(ratio) > 1.04 and np.mean(ratio > 1.0) > 0.9 and np.min(ratio) > 0.97
    # ... while another corner's distances keep their std.
    other = next(k for k in counts if k != key and k[0] != key[0])
    assert np.mean(distance_std(r, other) / distance_std(result, other)) == pytest.approx(1.0, abs=0.03)


def test_without_the_roof_marker_there_is_no_scale(scenario):
    markers = [FrameDetections(m.frame, m.stamp_ns, ()) for m in scenario.markers]
    r = smooth_parking(scenario.spots, markers, scenario.camera, scenario.vehicle, OPTIONS)
    assert r.status == NO_DATA and "roof marker" in r.reason
    assert not r.vehicle and len(r.distances) == 0


def test_without_spots_there_is_nothing_to_map(scenario):
    spots = [FrameSpots(s.frame, s.stamp_ns, ()) for s in scenario.spots]
    r = smooth_parking(spots, scenario.markers, scenario.camera, scenario.vehicle, OPTIONS)
    assert r.status == NO_DATA and "spot" in r.reason


def test_inconsistent_stamps_are_refused(scenario):
    markers = list(scenario.markers)
    markers[3] = FrameDetections(3, markers[3].stamp_ns + 1, markers[3].markers)
    with pytest.raises(ValueError, match="stamp_ns"):
        smooth_parking(scenario.spots, markers, scenario.camera, scenario.vehicle, OPTIONS)


def test_options_refuse_nonsense():
    with pytest.raises(ValueError, match="lateral_speed_sigma_mps"):
        ParkingOptions(lateral_speed_sigma_mps=0.0)
    with pytest.raises(ValueError, match="robust_kernel"):
        ParkingOptions(robust_kernel="tukey")
