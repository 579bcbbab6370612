"""Parking frontend: spot corners on rendered frames, the roof marker's car pose and
scale (Equation 3.1), ids across frames, the undistorted working view."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math

import cv2
import numpy as np
import pytest

from skygraph.datasets.parking import ParkingConfig, simulate_parking
from skygraph.datasets.render import Degradations
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.preprocess import Preprocessed, PreprocessConfig, WorkingView, polygon_mask, preprocess
from skygraph.frontend.spot_tracking import SpotMap, SpotTracker, TrackerConfig, fit_rigid
from skygraph.frontend.spots import (
    DetectedSpot, EndConfig, LineConfig, RootConfig, SpotDetectorConfig, SpotGeometry, StripeConfig, detect_spots,
)
from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.types import CameraModel, MarkerDetection, Vehicle
from skygraph.frontend.undistort import normalised_rays
from skygraph.frontend.vehicle_pose import (
    PerimeterLaw, cam_T_vehicle, fit_perimeter_law, marker_perimeter_px, marker_pose, scale_car_outline_px,
    scale_frame, vehicle_T_marker,
)
from skygraph.paving.simulate import camera_model
from skygraph.parking.simulate import vehicle_of

FRAMES = (0, 150, 300, 450, 600)
"""Standing, driving along the aisle, turning in, entering the spot, parked."""
MATCH_M = 0.15


class Frontend:
    """What skygraph.parking.park does to a frame before tracking, on a simulated flight."""

    def __init__(self, flight):
        self.flight = flight
        self.camera = camera_model(flight.reported_camera)
        self.vehicle = vehicle_of(flight)
        self.view = WorkingView(self.camera)
        self.detector = MarkerDetector(DetectorConfig(self.vehicle.dictionary), self.camera)
        self.law = PerimeterLaw.pinhole(self.camera, self.vehicle.marker_size_m)

    def frame(self, f: int):
        image = self.flight.render_frame(f)
        marker = self.detector.detect(image, known_ids=[self.vehicle.marker_id]).by_id()[self.vehicle.marker_id]
        scale = scale_frame(self.view.to_working(marker.corners_px), marker_perimeter_px(marker, self.camera),
                            self.law, self.vehicle, self.view.camera, self.view.working_per_input_px())
        car = scale_car_outline_px(scale, self.vehicle)
        ground = preprocess(self.view.undistort(image), scale.gsd_m, PreprocessConfig(), self.view.valid, car)
        return detect_spots(ground, SpotDetectorConfig()), scale, car

    def on_ground(self, f: int, working_px) -> np.ndarray:
        """Working pixels -> map-frame metres through the TRUE camera pose (ray meets z = 0)."""
        rays = normalised_rays(self.camera, self.view.to_input(working_px))
        T = self.flight.map_T_cam[f]
        d = rays @ T[:3, :3].T
        s = -T[2, 3] / d[:, 2]
        return T[:2, 3] + s[:, None] * d[:, :2]


def score(frontend: Frontend, frames=FRAMES):
    """Recall of the visible corners with paint, precision, and map-frame errors (m)."""
    flight = frontend.flight
    _, visible = flight.corner_visibility
    truth = flight.spot_corners_map
    wanted = found = reported = correct = 0
    errors = []
    for f in frames:
        result, _, _ = frontend.frame(f)
        corners = [(c, p) for s in result.spots for c, p in zip(s.corner_index, frontend.on_ground(f, s.corners_px))]
        for c, p in corners:
            reported += 1
            correct += np.min(np.linalg.norm(truth[:, c] - p, axis=1)) < MATCH_M
        want = visible[f] & (flight.spot_paint > 0)
        for i, c in zip(*np.nonzero(want)):
            wanted += 1
            distances = [np.linalg.norm(p - truth[i, c]) for k, p in corners if k == c]
            if distances and min(distances) < MATCH_M:
                found += 1
                errors.append(min(distances))
    return found / wanted, correct / reported, np.array(errors)


@pytest.fixture(scope="module")
def hover():
    return Frontend(simulate_parking(ParkingConfig(width_px=960)))


@pytest.mark.slow
def test_visible_painted_corners_are_found_to_a_centimetre_in_the_map_frame(hover):
    recall, precision, errors = score(hover)
    assert recall >= 0.95, recall
    assert precision >= 0.98, precision
    assert np.median(errors) < 0.01 and np.percentile(errors, 95) < 0.025, (np.median(errors), errors.max())


@pytest.mark.slow
def test_worn_lines_joined_across_breaks_still_give_most_corners():
    worn = Frontend(simulate_parking(ParkingConfig(width_px=960, wear=0.8)))
    # Every frame of FRAMES: on three, one corner decides the threshold (0.03 m car
    # mask margin: 0.858 recall over five frames, 0.884 with the old 0.1 m).
    recall, precision, errors = score(worn)
    assert recall >= 0.85, recall
    assert precision >= 0.9, precision
    assert np.median(errors) < 0.015


@pytest.mark.slow
def test_leaves_and_litter_on_the_lines_cost_no_corners():
    littered = Frontend(simulate_parking(ParkingConfig(width_px=960, degradations=Degradations(occluders=40))))
    recall, precision, _ = score(littered, FRAMES[::2])
    assert recall >= 0.93, recall
    assert precision >= 0.98, precision


@pytest.mark.slow
def test_spots_cut_by_the_image_border_give_their_visible_corners(hover):
    result, _, _ = hover.frame(0)
    partial = [s for s in result.spots if len(s.corner_index) < 4]
    assert partial, "expected spots half out of view at the image's top and bottom"
    truth = hover.flight.spot_corners_map
    for spot in partial:
        for c, p in zip(spot.corner_index, hover.on_ground(0, spot.corners_px)):
            assert np.min(np.linalg.norm(truth[:, c] - p, axis=1)) < 0.03
        # The unseen corners are completed from the nominal size for tracking only.
        assert spot.outline_px.shape == (4, 2)


@pytest.mark.slow
def test_no_corner_is_reported_under_the_masked_car(hover):
    for f in (300, 600):  # turning over the spot's entrance; parked in it
        result, _, car = hover.frame(f)
        mask = polygon_mask((hover.view.camera.height_px, hover.view.camera.width_px), car)
        for spot in result.spots:
            for u, v in np.round(spot.corners_px).astype(int):
                assert mask[v, u] == 0


@pytest.mark.slow
def test_corner_order_is_the_drivers_view_entrance_left_first(hover):
    result, _, _ = hover.frame(0)
    full = [s for s in result.spots if s.corner_index == (0, 1, 2, 3)]
    assert len(full) >= 6
    for spot in full:
        ground = hover.on_ground(0, spot.corners_px)
        into = (ground[3] + ground[2]) / 2 - (ground[0] + ground[1]) / 2
        right = ground[1] - ground[0]
        # Entering along `into`, corner 1 lies to the right: into x right < 0 (counter-clockwise map).
        assert into[0] * right[1] - into[1] * right[0] < 0
        assert 4.8 < np.linalg.norm(into) < 5.1 and 2.3 < np.linalg.norm(right) < 2.5


# ---------------------------------------------------------------------------
# the car from its roof marker


def _nadir_camera(f=1000.0, size=1000) -> CameraModel:
    return CameraModel(size, size, [[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])


def _project_nadir(camera: CameraModel, height_m: float, points_xyz) -> np.ndarray:
    """A camera height_m above the map origin looking straight down, image top along map +x."""
    p = np.asarray(points_xyz, dtype=float)
    # Camera axes: x right = map -y, y down = map -x, z = down.
    x_c, y_c, z_c = -p[:, 1], -p[:, 0], height_m - p[:, 2]
    return np.column_stack([camera.cx + camera.fx * x_c / z_c, camera.cy + camera.fy * y_c / z_c])


VEHICLE = Vehicle("DICT_6X6_250", 7, 0.40, 1.45, 4.70, 1.85, 0.95, (1.30, 0.20), 90.0)


def _marker_corners_map(x, y, yaw_deg, vehicle=VEHICLE) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    map_T_vehicle = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    h = vehicle.marker_size_m / 2
    local = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1.0]])
    return (map_T_vehicle @ vehicle_T_marker(vehicle) @ local.T).T[:, :3]


def test_vehicle_origin_lies_at_the_marker_offset_below_and_behind_the_roof_marker():
    camera = _nadir_camera()
    height = 21.45  # the camera above the ground: 20 m above the roof marker
    x, y, yaw = 2.0, 1.0, 30.0
    corners = _project_nadir(camera, height, _marker_corners_map(x, y, yaw))
    law = PerimeterLaw.pinhole(camera, VEHICLE.marker_size_m)
    perimeter = float(np.sum(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))
    frame = scale_frame(corners, perimeter, law, VEHICLE, camera, 1.0)
    assert frame.height_m == pytest.approx(20.0, abs=1e-9)
    assert frame.px_per_m == pytest.approx(1000.0 / 21.45, rel=1e-12)
    expected_origin = _project_nadir(camera, height, [[x, y, 0.0]])[0]
    np.testing.assert_allclose(frame.origin_px, expected_origin, atol=1e-9)
    # The map's +x is the image's top, so the car's heading in the top view is yaw + 90 deg.
    assert math.degrees(frame.heading_rad) == pytest.approx(yaw + 90.0, abs=1e-9)
    # A ground point 3 m ahead and 1 m to the left of the car, in its own frame.
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    point = np.array([x + 3 * c - 1 * s, y + 3 * s + 1 * c, 0.0])
    np.testing.assert_allclose(frame.to_vehicle(_project_nadir(camera, height, [point])), [[3.0, 1.0]], atol=1e-9)
    np.testing.assert_allclose(frame.to_image([[3.0, 1.0]]), _project_nadir(camera, height, [point]), atol=1e-9)


def test_ippe_marker_pose_gives_the_vehicle_frame_in_the_camera():
    camera = _nadir_camera()
    height, x, y, yaw = 21.45, -1.5, 2.5, -40.0
    corners = _project_nadir(camera, height, _marker_corners_map(x, y, yaw))
    cam_T_marker = marker_pose(MarkerDetection(VEHICLE.marker_id, corners), camera, VEHICLE.marker_size_m)
    pose = cam_T_vehicle(cam_T_marker, VEHICLE)
    # The vehicle origin (map x, y, 0) in camera axes: (-y, -x, height).
    np.testing.assert_allclose(pose[:3, 3], [-y, -x, height], atol=2e-3)
    # Its forward axis, map (cos yaw, sin yaw, 0), in camera axes: (-sin, -cos, 0).
    forward = pose[:3, 0]
    np.testing.assert_allclose(forward, [-math.sin(math.radians(yaw)), -math.cos(math.radians(yaw)), 0.0], atol=1e-3)


def test_perimeter_law_fit_recovers_the_thesis_constants(rng):
    heights = np.linspace(8.0, 40.0, 25)
    perimeters = 6978.9 / heights ** 1.012 + rng.normal(0.0, 0.2, heights.size)
    law = fit_perimeter_law(heights, perimeters)
    assert law.a == pytest.approx(6978.9, rel=0.01) and law.b == pytest.approx(1.012, abs=0.003)
    assert law.r2 > 0.9999
    assert law.height_m(law.perimeter_px(17.3)) == pytest.approx(17.3)
    with pytest.raises(ValueError, match="more than one height"):
        fit_perimeter_law([20.0, 20.0, 20.0], [70.0, 71.0, 69.0])


# ---------------------------------------------------------------------------
# ids and the map


def _spot(centre, into=(0.0, 1.0), corners=(0, 1, 2, 3)) -> DetectedSpot:
    """A detection whose pixels are map metres (the tests give the identity plane)."""
    into = np.asarray(into, float) / np.linalg.norm(into)
    left = np.array([-into[1], into[0]])
    entrance = np.asarray(centre, float) - 2.45 * into
    outline = np.array([entrance + 1.2 * left, entrance - 1.2 * left, entrance - 1.2 * left + 4.9 * into,
                        entrance + 1.2 * left + 4.9 * into])
    return DetectedSpot(tuple(corners), outline[list(corners)], outline, 2)


def test_homography_tracker_gives_a_spot_its_id_back_after_it_left_the_view():
    tracker = SpotTracker(TrackerConfig(method="homography", max_missed_frames=5))
    plane = np.eye(3)
    first = tracker.update(0, [_spot((0, 0)), _spot((2.5, 0))], plane)
    for f in range(1, 40):  # the second spot out of view for a long while
        assert tracker.update(f, [_spot((0.02, 0.01))], plane) == [first[0]]
    assert tracker.update(40, [_spot((2.47, 0.03)), _spot((0, 0))], plane) == [first[1], first[0]]
    # A half-seen spot (two corners) is completed from the nominal size: the same spot.
    assert tracker.update(41, [_spot((2.5, 0), corners=(2, 3))], plane) == [first[1]]
    # A spot across the aisle, facing the other way, is another spot even where centres are close.
    assert tracker.update(42, [_spot((2.5, 0.5), into=(0, -1))], plane) == [3]


def test_centre_tracker_forgets_a_spot_unseen_too_long():
    tracker = SpotTracker(TrackerConfig(method="centre", max_missed_frames=5))
    plane = np.eye(3)
    a, b = tracker.update(0, [_spot((0, 0)), _spot((2.5, 0))], plane)
    # Between frames the spots drift across the image (the drone moves): still matched.
    for f in range(1, 4):
        assert tracker.update(f, [_spot((0.1 * f, 0)), _spot((2.5 + 0.1 * f, 0))], plane) == [a, b]
    assert tracker.update(20, [_spot((0.3, 0))], plane) == [3]


def test_map_averages_corners_and_rigid_fit_rejects_an_outlier(rng):
    spot_map = SpotMap()
    for _ in range(50):
        spot_map.add(4, (0, 2), np.array([[1.0, 2.0], [3.0, 4.0]]) + rng.normal(0, 0.01, (2, 2)))
    mapped = spot_map.spots()[0]
    np.testing.assert_allclose(mapped.corners_m[0], [1.0, 2.0], atol=0.005)
    assert mapped.observations == {0: 50, 2: 50} and 0.005 < mapped.spread_m[2] < 0.02
    src = rng.uniform(-10, 10, (12, 2))
    yaw, t = math.radians(17.0), np.array([3.0, -2.0])
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    dst = src @ R.T + t + rng.normal(0, 0.005, src.shape)
    dst[5] += [0.8, -0.5]  # a corner given the wrong spot's id
    fit = fit_rigid(src, dst)
    assert math.degrees(fit.yaw_rad) == pytest.approx(17.0, abs=0.05)
    np.testing.assert_allclose(fit.t, t, atol=0.01)
    assert fit.inliers == 11 and fit.rms_m < 0.01


def test_working_view_round_trips_pixels_of_the_video(hover):
    view = hover.view
    rng = np.random.default_rng(4)
    points = rng.uniform([0, 0], [hover.camera.width_px - 1, hover.camera.height_px - 1], (200, 2))
    np.testing.assert_allclose(view.to_input(view.to_working(points)), points, atol=1e-4)
    # Every pixel of the video lands inside the working image (nothing cropped).
    border = np.array([[0, 0], [959, 0], [959, 539], [0, 539], [480, 0], [0, 270]], dtype=float)
    inside = view.to_working(border)
    assert np.all(inside >= -0.5) and np.all(inside <= [view.size[0] - 0.5, view.size[1] - 0.5])
    # Straight lines in the site are straight in the working image: the truth's separator ends.
    flight = hover.flight
    from skygraph.datasets.scene import invert

    uv = flight.camera.project(np.column_stack([flight.spot_corners_map[:, 0], np.zeros(len(flight.spot_ids))]),
                               invert(flight.map_T_cam[0]))
    row = view.to_working(uv[flight.lot.spots[0].row == np.array([s.row for s in flight.lot.spots])])
    line = cv2.fitLine(row.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
    offsets = (row - line[2:]) @ np.array([-line[1], line[0]])
    assert np.max(np.abs(offsets)) < 0.05


@pytest.mark.slow
def test_corners_beside_a_car_parked_against_the_line_are_found(hover):
    """A car parked close to a separator hides the line's near edge, not its far one:
    the neighbour spot's corners there are found (the car mask grown by 3 cm, not 10:
    measured on a hover flight, 21 of 43 such corners missed at 10 cm, 9 at 3 cm)."""
    flight = hover.flight
    _, visible = flight.corner_visibility
    truth = flight.spot_corners_map
    v = hover.vehicle
    wanted = found = 0
    for f in (540, 600):  # entering the spot; parked in it
        result, _, _ = hover.frame(f)
        corners = [(c, p) for s in result.spots for c, p in zip(s.corner_index, hover.on_ground(f, s.corners_px))]
        x, y, yaw = flight.vehicle_xy_yaw[f]
        c_, s_ = math.cos(yaw), math.sin(yaw)
        for i, c in zip(*np.nonzero(visible[f] & (flight.spot_paint > 0))):
            dx, dy = truth[i, c] - (x, y)
            lx, ly = c_ * dx + s_ * dy, -s_ * dx + c_ * dy
            outside = np.hypot(max(-v.rear_overhang_m - lx, lx - (v.length_m - v.rear_overhang_m), 0.0),
                               max(abs(ly) - v.width_m / 2, 0.0))
            if outside > 0.6:
                continue
            wanted += 1
            found += any(k == c and np.linalg.norm(p - truth[i, c]) < MATCH_M for k, p in corners)
    assert wanted >= 4
    assert found / wanted >= 0.75, (found, wanted)


# ---------------------------------------------------------------------------
# the detector's configuration

UNIT_SUFFIXES = ("_m", "_px", "_gray", "_deg", "_line_widths", "_spot_widths", "_spacings", "_segments", "_fraction",
                 "_fractions", "_cos", "_sigmas", "_percentile", "_divisor")


def _config_groups(config=SpotDetectorConfig()):
    """The configuration and every stage group in it (depth first)."""
    yield config
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            yield from _config_groups(value)


def test_every_detector_threshold_names_its_unit_and_has_a_docstring():
    import skygraph.frontend.spots.config as module

    documented = {}  # class name -> fields followed by a docstring
    for node in ast.parse(inspect.getsource(module)).body:
        if isinstance(node, ast.ClassDef):
            body = node.body
            documented[node.name] = {a.target.id for a, b in zip(body, body[1:]) if isinstance(a, ast.AnnAssign)
                                     and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}
    groups = list(_config_groups())
    assert len(groups) >= 10, "a group of thresholds per stage"
    for group in groups:
        for f in dataclasses.fields(group):
            value = getattr(group, f.name)
            if dataclasses.is_dataclass(value) or isinstance(value, (bool, int)):
                continue  # a stage's group, a switch, a count
            assert f.name.endswith(UNIT_SUFFIXES), f"{type(group).__name__}.{f.name}: no unit in the name"
            assert f.name in documented[type(group).__name__], f"{type(group).__name__}.{f.name}: no docstring"


@pytest.mark.parametrize("make, field", [
    (lambda: LineConfig(min_segment_m=0.0), "LineConfig.min_segment_m"),
    (lambda: StripeConfig(line_width_range_m=(0.2, 0.1)), "StripeConfig.line_width_range_m"),
    (lambda: RootConfig(flank_px=-1.0), "RootConfig.flank_px"),
    (lambda: EndConfig(fine_step_px=float("nan")), "EndConfig.fine_step_px"),
    (lambda: SpotDetectorConfig(size_tolerance_m=0.0), "SpotDetectorConfig.size_tolerance_m"),
])
def test_a_bad_threshold_is_an_error_naming_its_group_and_field(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make()


def test_the_frame_context_turns_metres_into_the_frames_pixels():
    size = (60, 80)
    blank = np.zeros(size, np.uint8)
    ground = Preprocessed(np.full(size, 90, np.uint8), blank, blank, np.full(size, 255, np.uint8), 0.025)
    frame = FrameContext.of(ground, SpotDetectorConfig(geometry=SpotGeometry(line_width_m=0.1)))
    assert frame.px_per_m == pytest.approx(40.0) and frame.px(0.5) == pytest.approx(20.0)
    assert frame.asphalt_gray == 90.0  # nothing is called paint: every usable pixel is asphalt
    assert frame.line_width_px == pytest.approx(4.0)  # the nominal width until the frame's lines are measured
    assert frame.with_line_width(5.5).line_width_px == 5.5 and frame.line_width_px == pytest.approx(4.0)
