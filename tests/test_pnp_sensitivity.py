"""How the per-frame PnP target position follows the survey (skygraph.frontend.pnp_sensitivity),
on synthetic detections: cv2.projectPoints of the true corners through a tilted,
distorted camera 20 m up, the site given with its survey errors."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from skygraph.frontend.pnp import estimate_frame, rvec_tvec_from_site_T_cam
from skygraph.frontend.pnp_sensitivity import INTRINSICS, pose_survey_sensitivity, target_survey_sensitivity
from skygraph.frontend.types import CameraModel, FeatureMarker, FrameDetections, MarkerDetection, Site, Target

K = np.array([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])
CAMERA = CameraModel(1280, 720, K, [-0.1, 0.02, 0.0, 0.0, 0.0])
ROLLER = Target("roller1", 100, 1.1, 0.5, "roller")
FEATURE_XY = np.array([[-9.0, -5.0], [-4.5, 4.0], [0.0, -5.5], [3.5, 5.0], [9.0, -4.0], [8.0, 4.5]])


def tilted_site_T_cam() -> np.ndarray:
    """20 m up, looking down with a 4 degree tilt about the east axis."""
    nadir = np.column_stack([[1, 0, 0], [0, -1, 0], [0, 0, -1]]).astype(float)
    tilt, _ = cv2.Rodrigues(np.array([np.radians(4.0), 0.0, 0.0]))
    pose = np.eye(4)
    pose[:3, :3] = nadir @ tilt
    pose[:3, 3] = [0.4, -0.3, 20.0]
    return pose


def frame(true_xyz: dict[int, np.ndarray]) -> FrameDetections:
    rvec, tvec = rvec_tvec_from_site_T_cam(tilted_site_T_cam())
    markers = []
    for marker_id, centre in true_xyz.items():
        corners = centre + np.array([[-0.25, 0.25, 0], [0.25, 0.25, 0], [0.25, -0.25, 0], [-0.25, -0.25, 0]])
        px, _ = cv2.projectPoints(corners, rvec, tvec, CAMERA.camera_matrix, CAMERA.dist_coeffs)
        markers.append(MarkerDetection(marker_id, px.reshape(4, 2)))
    return FrameDetections(0, 0, tuple(markers))


@pytest.fixture
def scene(rng):
    """(detections, true site, surveyed site): survey errors of 5 cm per axis."""
    true = Site("DICT_6X6_250", 0.5, tuple(FeatureMarker(i, [x, y, 0.0]) for i, (x, y) in enumerate(FEATURE_XY)),
                (ROLLER,))
    surveyed = replace(true, feature_markers=tuple(replace(m, site_t_marker=m.site_t_marker + rng.normal(0, 0.05, 3))
                                                   for m in true.feature_markers))
    positions = {m.marker_id: m.site_t_marker for m in true.feature_markers}
    positions[ROLLER.marker_id] = np.array([2.0, 1.0, ROLLER.marker_height_m])
    return frame(positions), true, surveyed


def sensitivity(detections, estimate, site):
    pose = pose_survey_sensitivity(detections, estimate.camera, CAMERA, site)
    return target_survey_sensitivity(detections, pose, estimate.targets[0], CAMERA, ROLLER)


def moved(site: Site, shift: dict[int, np.ndarray]) -> Site:
    return replace(site, feature_markers=tuple(replace(m, site_t_marker=m.site_t_marker + shift.get(m.marker_id, 0.0))
                                               for m in site.feature_markers))


def test_the_sensitivity_predicts_where_pnp_puts_the_target_when_the_survey_moves(scene, rng):
    detections, _, surveyed = scene
    estimate = estimate_frame(detections, CAMERA, surveyed)
    J = sensitivity(detections, estimate, surveyed)
    assert J.marker_ids == tuple(range(len(FEATURE_XY))) and J.jacobian.shape == (3, 3 * len(FEATURE_XY))
    for _ in range(5):
        shift = {i: rng.normal(0, 0.03, 3) for i in J.marker_ids}
        again = estimate_frame(detections, CAMERA, moved(surveyed, shift)).targets[0].site_t_target
        predicted = estimate.targets[0].site_t_target + J.jacobian @ np.concatenate([shift[i] for i in J.marker_ids])
        actual_move = np.linalg.norm((again - estimate.targets[0].site_t_target)[:2])
        assert actual_move > 0.005  # centimetres ...
        # ... predicted to a millimetre or better: what is left is the solve's own
        # curvature over 3 cm (measured: 2 % of the move at most on this view)
        assert np.linalg.norm((again - predicted)[:2]) < 0.04 * actual_move
    # the target stays on its plane, whatever the survey
    np.testing.assert_allclose(J.jacobian[2], 0.0, atol=1e-9)


def test_a_survey_shifted_as_a_whole_shifts_the_target_by_the_same(scene):
    """A rigid east/north translation of every surveyed marker moves the PnP camera and
    so the target by exactly that: each axis' columns sum to that axis."""
    detections, _, surveyed = scene
    estimate = estimate_frame(detections, CAMERA, surveyed)
    J = sensitivity(detections, estimate, surveyed).jacobian
    by_axis = J.reshape(3, -1, 3).sum(axis=1)  # target axis x surveyed axis
    np.testing.assert_allclose(by_axis[:2, :2], np.eye(2), atol=1e-4)


def test_the_survey_errors_through_the_sensitivity_are_the_pnp_error(scene):
    """With exact pixels, PnP's error is the survey's, and J of the surveyed solve maps
    the survey errors (5 cm per axis) onto it to first order: within 6 % here."""
    detections, true, surveyed = scene
    truth = np.array([2.0, 1.0, ROLLER.marker_height_m])
    estimate = estimate_frame(detections, CAMERA, surveyed)
    J = sensitivity(detections, estimate, surveyed)
    delta = np.concatenate([surveyed.feature_by_id()[i].site_t_marker - true.feature_by_id()[i].site_t_marker
                            for i in J.marker_ids])
    error = estimate.targets[0].site_t_target - truth
    assert np.linalg.norm(error[:2]) > 0.01
    assert np.linalg.norm(error[:2] - (J.jacobian @ delta)[:2]) < 0.06 * np.linalg.norm(error[:2])


def test_no_camera_or_another_frame_raises_value_error(scene):
    detections, _, surveyed = scene
    estimate = estimate_frame(detections, CAMERA, surveyed)
    few = FrameDetections(0, 0, detections.markers[:3] + detections.markers[-1:])
    blind = estimate_frame(few, CAMERA, surveyed)
    with pytest.raises(ValueError, match="expected a camera estimate"):
        pose_survey_sensitivity(few, blind.camera, CAMERA, surveyed)
    later = FrameDetections(1, 40_000_000, detections.markers)
    with pytest.raises(ValueError, match="expected frame 1"):
        pose_survey_sensitivity(later, estimate.camera, CAMERA, surveyed)
    pose = pose_survey_sensitivity(detections, estimate.camera, CAMERA, surveyed)
    with pytest.raises(ValueError, match="expected frame 1"):
        target_survey_sensitivity(later, pose, estimate.targets[0], CAMERA, ROLLER)


def test_the_intrinsics_sensitivity_predicts_where_pnp_puts_the_target_under_another_calibration(scene):
    """camera.yaml 0.3 % long in f, 2 px off in cx, 0.006 off in k1 (the simulator's
    'mild' error): the target moves by about a centimetre, as J predicts."""
    detections, _, surveyed = scene
    estimate = estimate_frame(detections, CAMERA, surveyed)
    pose = pose_survey_sensitivity(detections, estimate.camera, CAMERA, surveyed, intrinsics=True)
    J = target_survey_sensitivity(detections, pose, estimate.targets[0], CAMERA, ROLLER)
    assert J.d_target_d_intrinsics.shape == (3, len(INTRINSICS)) and pose.d_misfit_d_intrinsics.shape[1] == 6
    error = np.array([0.003 * CAMERA.fx, 0.003 * CAMERA.fy, 2.0, 0.0, 0.006, 0.0])
    K = np.array(CAMERA.camera_matrix)
    K[0, 0], K[1, 1], K[0, 2] = K[0, 0] + error[0], K[1, 1] + error[1], K[0, 2] + error[2]
    wrong = replace(CAMERA, camera_matrix=K, dist_coeffs=np.array(CAMERA.dist_coeffs) + [error[4], 0, 0, 0, 0])
    again = estimate_frame(detections, wrong, surveyed).targets[0].site_t_target
    move = again - estimate.targets[0].site_t_target
    assert np.linalg.norm(move[:2]) > 0.003
    np.testing.assert_allclose(move[:2], (J.d_target_d_intrinsics @ error)[:2], atol=0.05 * np.linalg.norm(move[:2]))
    # without intrinsics the sensitivities say nothing about them
    plain = pose_survey_sensitivity(detections, estimate.camera, CAMERA, surveyed)
    assert plain.intrinsics_solves == () and plain.d_residual_d_intrinsics.shape == (2 * len(FEATURE_XY), 0)


def test_the_misfit_is_the_survey_error_the_pose_cannot_absorb(scene):
    """Exact pixels: PnP's misfit is the survey's, through d_misfit_d_survey, and a
    rigid shift of the whole survey leaves it unchanged."""
    detections, true, surveyed = scene
    estimate = estimate_frame(detections, CAMERA, surveyed)
    pose = pose_survey_sensitivity(detections, estimate.camera, CAMERA, surveyed)
    delta = np.concatenate([surveyed.feature_by_id()[i].site_t_marker - true.feature_by_id()[i].site_t_marker
                            for i in pose.marker_ids])
    assert np.linalg.norm(pose.misfit_px) > 1.0  # pixels
    np.testing.assert_allclose(pose.misfit_px, pose.d_misfit_d_survey @ delta, atol=0.1 * np.linalg.norm(pose.misfit_px))
    rigid = np.tile([0.02, -0.01, 0.0], len(pose.marker_ids))
    assert np.linalg.norm(pose.d_misfit_d_survey @ rigid) < 1e-3
