"""The paving paper's per-frame method on synthetic detections (cv2.projectPoints of known corners)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from skygraph.frontend.pnp import (
    CAMERA_OK,
    DEGENERATE,
    NO_CAMERA,
    NOT_SEEN,
    PNP_FAILED,
    TARGET_OK,
    TOO_FEW_MARKERS,
    CameraEstimate,
    PnPConfig,
    estimate_camera,
    estimate_frame,
    ideal_centre_px,
    ray_plane_distance,
    rvec_tvec_from_site_T_cam,
    site_T_cam_from_rvec_tvec,
)
from skygraph.frontend.types import CameraModel, FeatureMarker, FrameDetections, MarkerDetection, Site, Target, diagonal_intersection
from skygraph.frontend.undistort import normalised_rays, undistort_px

K = np.array([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.03, 0.0005, -0.0003, 0.0])
CAMERA = CameraModel(1280, 720, K, DIST)
MARKER_SIZE_M = 0.5
ALTITUDE_M = 20.0
ROLLER_HEIGHT_M = 1.1
ROLLER_ID = 100

# Ten feature markers spread over the 25 m x 14 m footprint of the camera at 20 m.
FEATURE_XY = np.array(
    [[-9.0, -5.0], [-4.5, 4.0], [0.0, -5.5], [3.5, 5.0], [9.0, -4.0],
     [8.0, 4.5], [-8.5, 1.0], [1.5, 0.5], [5.0, -1.5], [-3.0, -2.0]]
)
SITE = Site(
    "DICT_6X6_250",
    MARKER_SIZE_M,
    tuple(FeatureMarker(i, [x, y, 0.0]) for i, (x, y) in enumerate(FEATURE_XY)),
    (Target("roller1", ROLLER_ID, ROLLER_HEIGHT_M, MARKER_SIZE_M, kind="roller"),),
)


def nadir_site_T_cam(x: float = 0.3, y: float = -0.2, z: float = ALTITUDE_M) -> np.ndarray:
    """Camera looking straight down: image right = east, image down = south."""
    site_T_cam = np.eye(4)
    site_T_cam[:3, :3] = np.column_stack([[1, 0, 0], [0, -1, 0], [0, 0, -1]])
    site_T_cam[:3, 3] = [x, y, z]
    return site_T_cam


def marker_corners_site(centre, size_m: float = MARKER_SIZE_M) -> np.ndarray:
    """4x3 corners of a flat marker, OpenCV order as seen from above (top-left first)."""
    h = size_m / 2
    return np.asarray(centre, dtype=float) + np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])


def project(site_T_cam: np.ndarray, points_site: np.ndarray, camera: CameraModel = CAMERA) -> np.ndarray:
    rvec, tvec = rvec_tvec_from_site_T_cam(site_T_cam)
    px, _ = cv2.projectPoints(np.asarray(points_site, dtype=float), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
    return px.reshape(-1, 2)


def detections(site_T_cam, site_positions: dict[int, np.ndarray], noise_px: float = 0.0, rng=None, frame: int = 0):
    markers = []
    for marker_id, centre in site_positions.items():
        corners = project(site_T_cam, marker_corners_site(centre))
        if noise_px:
            corners = corners + rng.normal(0.0, noise_px, corners.shape)
        markers.append(MarkerDetection(marker_id, corners))
    return FrameDetections(frame, frame * 40_000_000, tuple(markers))


def feature_positions(ids=None) -> dict[int, np.ndarray]:
    return {m.marker_id: m.site_t_marker for m in SITE.feature_markers if ids is None or m.marker_id in ids}


ROLLER_SITE = np.array([2.0, 1.0, ROLLER_HEIGHT_M])


# --- conventions -----------------------------------------------------------


def test_site_T_cam_from_rvec_tvec_inverts_opencvs_cam_T_site(rng):
    rvec = rng.normal(0, 1, 3)
    tvec = rng.normal(0, 10, 3)
    site_T_cam = site_T_cam_from_rvec_tvec(rvec, tvec)
    cam_R_site, _ = cv2.Rodrigues(rvec)
    x_site = rng.normal(0, 5, 3)
    x_cam = cam_R_site @ x_site + tvec  # OpenCV's meaning of (rvec, tvec)
    assert np.allclose(site_T_cam @ [*x_cam, 1.0], [*x_site, 1.0], atol=1e-12)
    assert np.allclose(site_T_cam[:3, 3], -cam_R_site.T @ tvec)
    back_r, back_t = rvec_tvec_from_site_T_cam(site_T_cam)
    assert np.allclose(cv2.Rodrigues(back_r)[0], cam_R_site) and np.allclose(back_t, tvec)


def test_nadir_camera_sees_site_east_as_image_right():
    px = project(nadir_site_T_cam(0, 0), np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), CameraModel(1280, 720, K))
    assert np.allclose(px[0], [639.5, 359.5])
    assert px[1, 0] > px[0, 0] and abs(px[1, 1] - px[0, 1]) < 1e-9  # east -> right
    assert px[2, 1] < px[0, 1]  # north -> up


# --- undistortion ----------------------------------------------------------


def test_undistort_px_inverts_projectpoints_under_strong_distortion(rng):
    camera = CameraModel(1280, 720, K, [-0.35, 0.15, 0.001, -0.001, -0.03])
    cam_points = np.column_stack([rng.uniform(-0.62, 0.62, 200), rng.uniform(-0.35, 0.35, 200), np.ones(200)])
    distorted, _ = cv2.projectPoints(cam_points, np.zeros(3), np.zeros(3), K, camera.dist_coeffs)
    ideal = undistort_px(camera, distorted.reshape(-1, 2))
    assert np.abs(ideal - (cam_points[:, :2] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2])).max() < 1e-6
    assert np.abs(normalised_rays(camera, distorted.reshape(-1, 2)) - cam_points).max() < 1e-9


def test_undistort_px_is_identity_without_distortion():
    points = np.array([[0.0, 0.0], [1279.0, 719.0], [640.2, 100.7]])
    assert np.array_equal(undistort_px(CameraModel(1280, 720, K), points), points)


def test_marker_centre_is_diagonal_intersection_of_undistorted_corners():
    site_T_cam = nadir_site_T_cam()
    centre = np.array([9.0, -5.0, 0.0])  # near the image corner, where distortion is strongest
    corners = project(site_T_cam, marker_corners_site(centre))
    true_centre_ideal = project(site_T_cam, centre[None], CameraModel(1280, 720, K))[0]
    assert np.linalg.norm(ideal_centre_px(CAMERA, corners) - true_centre_ideal) < 1e-6
    # The distorted corners' own diagonal intersection is measurably off the projected centre.
    distorted_centre = project(site_T_cam, centre[None])[0]
    assert np.linalg.norm(diagonal_intersection(corners) - distorted_centre) > 1e-3


# --- the camera --------------------------------------------------------------


def test_pnp_recovers_nadir_pose_within_a_millimetre_without_noise():
    truth = nadir_site_T_cam()
    estimate = estimate_camera(detections(truth, feature_positions()), CAMERA, SITE)
    assert estimate.status == CAMERA_OK and estimate.reason == ""
    assert estimate.markers_used == 10
    assert np.linalg.norm(estimate.site_t_cam - truth[:3, 3]) < 1e-3
    assert np.abs(estimate.site_T_cam[:3, :3] - truth[:3, :3]).max() < 1e-6
    assert estimate.reprojection_rms_px < 1e-3


def test_pnp_with_0p2px_corner_noise_keeps_camera_within_centimetres(rng):
    truth = nadir_site_T_cam()
    camera_err, target_err, rms = [], [], []
    positions = {**feature_positions(), ROLLER_ID: ROLLER_SITE}
    for _ in range(40):
        result = estimate_frame(detections(truth, positions, 0.2, rng), CAMERA, SITE)
        assert result.camera.ok and result.targets[0].ok
        camera_err.append(np.linalg.norm(result.camera.site_t_cam - truth[:3, 3]))
        target_err.append(np.linalg.norm(result.targets[0].site_t_target[:2] - ROLLER_SITE[:2]))
        rms.append(result.camera.reprojection_rms_px)
    # Camera centre and tilt trade off (0.1 deg of tilt is 3.5 cm at 20 m); the
    # target, seen through the same pose, keeps most of its accuracy.
    assert np.median(camera_err) < 0.03 and max(camera_err) < 0.06
    assert max(target_err) < 0.02
    assert 0.05 < np.median(rms) < 0.3  # the centre of four 0.2 px corners: ~0.1 px per axis


def test_fewer_than_four_feature_markers_gives_reason_and_no_pose():
    truth = nadir_site_T_cam()
    frame = detections(truth, {**feature_positions({0, 4, 7}), ROLLER_ID: ROLLER_SITE})
    result = estimate_frame(frame, CAMERA, SITE)
    assert result.camera.status == TOO_FEW_MARKERS
    assert result.camera.reason == "3 feature markers in view, need 4"
    assert result.camera.site_T_cam is None and result.camera.markers_used == 0
    assert result.camera.marker_ids == (0, 4, 7)  # the target marker never counts as a feature
    assert result.targets[0].status == NO_CAMERA and result.targets[0].site_t_target is None


def test_collinear_feature_markers_are_degenerate():
    line = Site("DICT_6X6_250", MARKER_SIZE_M, tuple(FeatureMarker(i, [-6.0 + 3 * i, 0.5, 0.0]) for i in range(5)), ())
    truth = nadir_site_T_cam()
    frame = detections(truth, {m.marker_id: m.site_t_marker for m in line.feature_markers})
    estimate = estimate_camera(frame, CAMERA, line)
    assert estimate.status == DEGENERATE and "collinear" in estimate.reason


def test_misidentified_marker_fails_pnp_on_reprojection():
    truth = nadir_site_T_cam()
    positions = feature_positions({0, 1, 2, 3, 4})
    positions[0], positions[4] = positions[4], positions[0]  # two ids read the wrong way round
    estimate = estimate_camera(detections(truth, positions), CAMERA, SITE, PnPConfig(max_reprojection_rms_px=5.0))
    assert estimate.status == PNP_FAILED and estimate.reason.startswith("PnP failed")


def test_camera_estimate_refuses_a_pose_without_ok_status():
    with pytest.raises(ValueError):
        CameraEstimate(0, 0, TOO_FEW_MARKERS, "2 feature markers in view, need 4", (1, 2), np.eye(4))
    with pytest.raises(ValueError):
        CameraEstimate(0, 0, CAMERA_OK, "", (1, 2, 3, 4))


# --- the targets ------------------------------------------------------------


def test_target_on_its_height_plane_is_exact_and_z0_plane_pins_the_papers_error():
    truth = nadir_site_T_cam(0.3, -0.2)
    frame = detections(truth, {**feature_positions(), ROLLER_ID: ROLLER_SITE})
    at_height = estimate_frame(frame, CAMERA, SITE).targets[0]
    assert at_height.status == TARGET_OK and at_height.plane_z_m == ROLLER_HEIGHT_M
    assert np.linalg.norm(at_height.site_t_target - ROLLER_SITE) < 1e-4

    on_ground = estimate_frame(frame, CAMERA, SITE, plane_z0=True).targets[0]
    assert on_ground.site_t_target[2] == 0.0
    # Similar triangles: the ray through a marker h above the ground, d from the
    # nadir, meets z = 0 at d * H / (H - h), i.e. h * d / (H - h) further out.
    offset = ROLLER_SITE[:2] - truth[:2, 3]
    expected_error = offset * ROLLER_HEIGHT_M / (ALTITUDE_M - ROLLER_HEIGHT_M)
    assert np.allclose(on_ground.site_t_target[:2] - ROLLER_SITE[:2], expected_error, atol=1e-4)
    assert np.linalg.norm(expected_error) == pytest.approx(0.1211, abs=1e-4)  # 1.1 m roller, 2.08 m off nadir, 20 m up


def test_target_not_in_view_is_not_seen():
    frame = detections(nadir_site_T_cam(), feature_positions())
    target = estimate_frame(frame, CAMERA, SITE).targets[0]
    assert target.status == NOT_SEEN and target.reason == "target not seen"


def test_ray_parallel_to_plane_has_no_distance():
    assert np.isnan(ray_plane_distance(np.array([0, 0, 20.0]), np.array([1.0, 0, 0]), 1.1))
    assert ray_plane_distance(np.array([0, 0, 20.0]), np.array([0.1, 0, -1.0]), 1.1) == pytest.approx(18.9)
