"""Ground homographies between rendered frames of a paving flight
(skygraph.datasets.paving: the road's texture, the feature markers and a roller, drawn
exactly), checked against the homography the true poses induce on the ground."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from skygraph.datasets.paving import PavingConfig, simulate_paving
from skygraph.datasets.render import Degradations
from skygraph.datasets.scene import invert
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import CONVERGED, SmootherAids, SmootherOptions
from skygraph.frontend.homography import (
    HomographyConfig,
    HomographyFailure,
    equipment_mask,
    ground_features,
    ground_homography,
)
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.types import CameraModel, FeatureMarker, HomographyObservation, Site, Target
from skygraph.frontend.undistort import undistort_px

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene():
    """A 960x540 flight following the roller at 1.5 m/s, 5 frames a second (9 px of
    ground motion a frame), with sensor noise; its frames, detections and masks."""
    flight = simulate_paving(PavingConfig(width_px=960, frames=6, fps=5.0, follow=True,
                                          degradations=Degradations(sensor_noise_dn=1.5)))
    true = flight.camera
    camera = CameraModel(true.width_px, true.height_px, true.camera_matrix, true.dist_coeffs)
    site = Site(flight.config.dictionary, flight.config.marker_size_m,
                tuple(FeatureMarker(m.marker_id, m.surveyed_site_t_marker, m.sigma_m) for m in flight.markers),
                tuple(Target(t.name, t.marker_id, t.marker_height_m, t.marker_size_m, t.kind) for t in flight.targets))
    detector = MarkerDetector(DetectorConfig(site.dictionary))
    images = [flight.render_frame(i) for i in range(flight.frames)]
    detections = [detector.detect(image, i, int(round(flight.t_s[i] * 1e9)), site.known_ids())
                  for i, image in enumerate(images)]
    target_ids = [t.marker_id for t in site.targets]
    masks = [equipment_mask(image.shape, d.markers, target_ids) for image, d in zip(images, detections)]
    return flight, camera, site, images, detections, masks


def _ground_transfer(flight, camera, a: int, b: int, ideal_a: np.ndarray) -> np.ndarray:
    """Undistorted pixels of frame a -> undistorted pixels of frame b, through the
    ground z = 0 and the true poses."""
    K = camera.camera_matrix
    site_T_a, site_T_b = flight.site_T_cam[a], flight.site_T_cam[b]
    rays = site_T_a[:3, :3] @ np.linalg.solve(K, np.c_[ideal_a, np.ones(len(ideal_a))].T)
    ground = site_T_a[:3, 3] + (-site_T_a[2, 3] / rays[2])[:, None] * rays.T
    in_b = (invert(site_T_b) @ np.c_[ground, np.ones(len(ground))].T)[:3]
    return (K @ (in_b / in_b[2]))[:2].T


def _grid_error_px(flight, camera, observation: HomographyObservation) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, camera.width_px - 1, 12), np.linspace(0, camera.height_px - 1, 8))
    grid = np.c_[u.ravel(), v.ravel()]
    homogeneous = np.c_[grid, np.ones(len(grid))] @ observation.b_H_a.T
    mapped = homogeneous[:, :2] / homogeneous[:, 2:]
    return np.linalg.norm(mapped - _ground_transfer(flight, camera, observation.frame_a, observation.frame_b, grid), axis=1)


@pytest.mark.parametrize("method", ["sift", "klt"])
def test_homography_agrees_with_the_one_the_true_poses_induce_on_the_ground(scene, method):
    """Frames 0 and 3 (27 px of motion), the roller masked: a grid over the whole
    image maps within 0.5 px of where the ground really goes (measured: 0.03 px
    SIFT, 0.02 px KLT; a clean render, so the bound is the point, not the figure)."""
    flight, camera, _, images, _, masks = scene
    found = ground_homography(images[0], images[3], masks[0], masks[3], HomographyConfig(method=method),
                              frame_a=0, frame_b=3, camera=camera)
    assert isinstance(found, HomographyObservation), found
    assert (found.frame_a, found.frame_b, found.method, found.undistorted) == (0, 3, method, True)
    assert found.inlier_count >= 100 and found.inlier_ratio > 0.8
    assert np.max(_grid_error_px(flight, camera, found)) < 0.5
    assert found.transfer_rms_px < 0.3


def test_point_pairs_are_distorted_pixels_of_one_ground_point_spread_over_the_image(scene):
    flight, camera, _, images, _, masks = scene
    config = HomographyConfig(max_pairs=40)
    found = ground_homography(images[1], images[4], masks[1], masks[4], config, frame_a=1, frame_b=4, camera=camera)
    assert isinstance(found, HomographyObservation), found
    assert found.pairs == 40
    # Through the lens both ways: distorted a -> ground -> distorted b.
    ideal_b = _ground_transfer(flight, camera, 1, 4, undistort_px(camera, found.inliers_a_px))
    expected_b = flight.camera.project(_lift(flight, camera, 4, ideal_b), invert(flight.site_T_cam[4]))
    assert np.max(np.linalg.norm(found.inliers_b_px - expected_b, axis=1)) < 0.5
    cols, rows = config.grid
    cells = {(int(u / camera.width_px * cols), int(v / camera.height_px * rows)) for u, v in found.inliers_a_px}
    assert len(cells) >= 20


def _lift(flight, camera, frame, ideal_px):
    """Undistorted pixels of a frame back to their ground points (z = 0)."""
    site_T_cam = flight.site_T_cam[frame]
    rays = site_T_cam[:3, :3] @ np.linalg.solve(camera.camera_matrix, np.c_[ideal_px, np.ones(len(ideal_px))].T)
    return site_T_cam[:3, 3] + (-site_T_cam[2, 3] / rays[2])[:, None] * rays.T


def test_equipment_mask_covers_the_roller_and_no_pair_falls_on_it(scene):
    flight, camera, _, images, detections, masks = scene
    preset = flight.config.preset
    half_drum, half_width = preset.drum_diameter_m / 2, preset.working_width_m / 2
    drum_x = preset.body_length_m / 2 + half_drum + 0.05
    outline = [(preset.body_offset_m + sx * preset.body_length_m / 2, sy * preset.body_width_m / 2)
               for sx in (-1, 1) for sy in (-1, 1)]
    outline += [(preset.body_offset_m + sd * drum_x + sx * half_drum, sy * half_width)
                for sd in (-1, 1) for sx in (-1, 1) for sy in (-1, 1)]
    for frame in (0, 3):
        assert 0 in detections[frame].by_id()  # the roller's marker, which the mask is drawn from
        site_T_body = flight.targets[0].path.site_T_body(float(flight.t_s[frame]))
        body = np.array([[x, y, z, 1.0] for x, y in outline for z in (0.0, preset.marker_height_m)])
        pixels = flight.camera.project((site_T_body @ body.T).T[:, :3], invert(flight.site_T_cam[frame]))
        cols, rows = np.round(pixels).astype(int).T
        assert np.all(masks[frame][rows, cols] == 0)
    found = ground_homography(images[0], images[3], masks[0], masks[3], frame_a=0, frame_b=3, camera=camera)
    for points, mask in ((found.inliers_a_px, masks[0]), (found.inliers_b_px, masks[3])):
        cols, rows = np.round(points).astype(int).T
        assert np.all(mask[rows, cols] != 0)


def test_features_found_at_a_lower_working_resolution_come_back_in_full_resolution_pixels(scene):
    flight, camera, _, images, _, masks = scene
    config = HomographyConfig(working_width_px=480, min_inliers=20)
    found = ground_homography(images[0], images[2], masks[0], masks[2], config, frame_a=0, frame_b=2, camera=camera)
    assert isinstance(found, HomographyObservation), found
    assert np.max(_grid_error_px(flight, camera, found)) < 1.0
    # A keyframe's features computed once give the same answer.
    reused = ground_homography(images[0], images[2], masks[0], masks[2], config, frame_a=0, frame_b=2, camera=camera,
                               features_a=ground_features(images[0], masks[0], config))
    np.testing.assert_allclose(reused.b_H_a, found.b_H_a)


def test_frames_without_shared_texture_give_a_failure_with_its_reason(scene):
    _, camera, _, images, _, _ = scene
    blank = np.full_like(images[0], 90)
    failed = ground_homography(images[0], blank, frame_a=0, frame_b=9, camera=camera)
    assert isinstance(failed, HomographyFailure) and "texture" in failed.reason
    assert (failed.frame_a, failed.frame_b) == (0, 9)
    nothing = np.zeros(images[0].shape[:2], np.uint8)
    assert isinstance(ground_homography(images[0], images[1], nothing, nothing, HomographyConfig(method="klt")),
                      HomographyFailure)


def test_bad_arguments_are_value_errors(scene):
    _, camera, _, images, _, masks = scene
    with pytest.raises(ValueError, match="image_b: expected the size"):
        ground_homography(images[0], images[1][:100])
    with pytest.raises(ValueError, match="8-bit"):
        ground_homography(images[0].astype(np.float32), images[1])
    with pytest.raises(ValueError, match="mask_a"):
        ground_homography(images[0], images[1], masks[0][:10])
    with pytest.raises(ValueError, match="camera: expected a model of 960x540"):
        ground_homography(images[0], images[1], camera=camera.scaled(0.5))
    with pytest.raises(ValueError, match="features_a"):
        ground_homography(images[0], images[1], features_a=ground_features(images[0], config=HomographyConfig(method="klt")))
    with pytest.raises(ValueError, match="method"):
        HomographyConfig(method="orb")
    with pytest.raises(ValueError, match="ratio"):
        HomographyConfig(ratio=1.5)


def test_homography_observation_checks_its_arrays():
    with pytest.raises(ValueError, match="as many points"):
        HomographyObservation(0, 1, np.eye(3), np.zeros((5, 2)), np.zeros((4, 2)), 0.9)
    with pytest.raises(ValueError, match="two different frames"):
        HomographyObservation(2, 2, np.eye(3), np.zeros((5, 2)), np.zeros((5, 2)), 0.9)
    with pytest.raises(ValueError, match="inlier_ratio"):
        HomographyObservation(0, 1, np.eye(3), np.zeros((5, 2)), np.zeros((5, 2)), 1.5)


def test_rendered_homographies_hold_the_smoothed_camera_where_feature_markers_are_dropped(scene):
    """Detected markers and SIFT homographies of consecutive rendered frames into
    the smoother, feature markers dropped in frames 2 and 3 (the roller's kept):
    the frontend's pixel conventions are the factors', the camera there is held
    to a fraction of the std the roller's marker alone leaves (measured 0.23 m
    against 1.2 m at 960 px, where a feature marker is 15 px wide)."""
    flight, camera, site, images, detections, masks = scene
    features = [ground_features(image, mask) for image, mask in zip(images, masks)]
    homographies = [ground_homography(images[i], images[i + 1], masks[i], masks[i + 1], frame_a=i, frame_b=i + 1,
                                      camera=camera, features_a=features[i], features_b=features[i + 1])
                    for i in range(len(images) - 1)]
    assert all(isinstance(h, HomographyObservation) for h in homographies)
    frames = [replace(d, markers=tuple(m for m in d.markers if m.marker_id == 0)) if d.frame in (2, 3) else d
              for d in detections]
    alone = smooth(frames, site, camera, SmootherOptions())
    aided = smooth(frames, site, camera, SmootherOptions(), aids=SmootherAids(homographies=homographies))
    assert aided.status == CONVERGED, aided.reason
    assert aided.ground_outlier_pairs == 0
    for frame in (2, 3):
        with_h, without = aided.camera_by_frame()[frame], alone.camera_by_frame()[frame]
        std = np.sqrt(np.diag(with_h.cov_site_t_cam))
        assert np.linalg.norm(std) < 0.4 * np.linalg.norm(np.sqrt(np.diag(without.cov_site_t_cam)))
        assert np.all(np.abs(with_h.site_t_cam - flight.site_T_cam[frame][:3, 3]) < 3.5 * std)
