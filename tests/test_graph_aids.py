"""The smoother's aids on synthetic flights (tests/test_smoother.py's drone over a
grid of feature markers, corners through cv2.projectPoints): ground
homographies where few markers are seen, a target's RTK fixes where its marker
is not, and the drone's own metre-level GPS."""

from __future__ import annotations

from dataclasses import replace

import cv2
import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from skygraph.estimation import gps_factors, keys
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import CONVERGED, DEGENERATE, GpsFixes, SmootherAids, SmootherOptions
from skygraph.frontend.types import HomographyObservation
from skygraph.frontend.undistort import undistort_px
from test_smoother import CAMERA, _without_target, make_flight


def ground_observation(rng, flight, a: int, b: int, n: int = 30, sigma_px: float = 0.5) -> HomographyObservation:
    """What skygraph.frontend.homography reports for frames a and b: ground points (z = 0)
    seen in both, at random pixels of a, in distorted pixels with `sigma_px` noise."""
    K = CAMERA.camera_matrix
    site_T_a, site_T_b = flight.site_T_cam[a], flight.site_T_cam[b]
    pixels = np.c_[rng.uniform(0, CAMERA.width_px - 1, 4 * n), rng.uniform(0, CAMERA.height_px - 1, 4 * n)]
    rays = site_T_a[:3, :3] @ np.linalg.solve(K, np.c_[undistort_px(CAMERA, pixels), np.ones(len(pixels))].T)
    ground = site_T_a[:3, 3] + (-site_T_a[2, 3] / rays[2])[:, None] * rays.T
    b_T_site = np.linalg.inv(site_T_b)
    rvec, _ = cv2.Rodrigues(b_T_site[:3, :3])
    in_b, _ = cv2.projectPoints(ground, rvec, b_T_site[:3, 3], K, CAMERA.dist_coeffs)
    in_b = in_b.reshape(-1, 2)
    inside = np.all((in_b >= 0) & (in_b <= [CAMERA.width_px - 1, CAMERA.height_px - 1]), axis=1)
    pa = pixels[inside][:n] + rng.normal(0, sigma_px, (n, 2))
    pb = in_b[inside][:n] + rng.normal(0, sigma_px, (n, 2))
    H, _ = cv2.findHomography(undistort_px(CAMERA, pa), undistort_px(CAMERA, pb), 0)
    return HomographyObservation(a, b, H / H[2, 2], pa, pb, 1.0, n, n)


def _keep_features(frames, first: int, last: int, keep=()):
    """The flight with feature detections in frames first..last removed, but for `keep`."""
    return tuple(replace(f, markers=tuple(m for m in f.markers if not (
        first <= f.frame <= last and m.marker_id != 100 and m.marker_id not in keep))) for f in frames)


def _camera_errors(result, flight, frames):
    cameras = result.camera_by_frame()
    error = np.array([cameras[f].site_t_cam - flight.site_T_cam[f][:3, 3] for f in frames])
    std = np.array([np.sqrt(np.diag(cameras[f].cov_site_t_cam)) for f in frames])
    return error, std


def _target_errors(result, flight, frames):
    states = {s.frame: s for s in result.target("roller1").states}
    error = np.array([states[f].site_t_target[:2] - flight.target_path[f][:2] for f in frames])
    std = np.array([states[f].std_m[:2] for f in frames])
    return error, std


# --------------------------------------------------------------------------------------
# Keys and factors


def test_ground_and_bias_keys_round_trip_and_stay_apart_from_the_other_families():
    for h, j in [(0, 0), (1, 39), (123_456, keys.MAX_PAIRS - 1), (keys.MAX_HOMOGRAPHIES - 1, 7)]:
        assert keys.unpack_ground_key(keys.ground_point_key(h, j)) == (h, j)
    ground = {keys.ground_point_key(h, j) for h in range(20) for j in range(40)}
    assert len(ground) == 800
    others = {keys.camera_key(f) for f in range(50)} | {keys.target_pose_key(0, f) for f in range(50)}
    others |= {keys.camera_gps_bias_key(k) for k in range(50)} | {keys.feature_corner_key(m, 0) for m in range(10)}
    assert not ground & others
    with pytest.raises(ValueError):
        keys.ground_point_key(0, keys.MAX_PAIRS)
    with pytest.raises(ValueError):
        keys.unpack_ground_key(keys.camera_key(3))


def test_camera_gps_factor_jacobians_match_numerical_derivatives(rng):
    measured = np.array([3.0, -2.0, 21.0])
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.uniform(-3, 3, 3)), rng.normal(0, 5, 3))
    bias = rng.normal(0, 2, 3)
    factor = gps_factors.camera_gps_factors([gps_factors.CameraFix(0, 7, 0, measured, np.ones(3))],
                                            SmootherOptions()).at(1)
    values = gtsam.Values()
    values.insert(keys.camera_key(7), pose)
    values.insert(keys.camera_gps_bias_key(0), bias)
    jacobians = [np.zeros((3, 6)), np.zeros((3, 3))]
    error = gps_factors.camera_gps_error(measured, factor, values, jacobians)
    np.testing.assert_allclose(error, pose.translation() + bias - measured)

    def h(x: gtsam.Pose3, b: np.ndarray) -> np.ndarray:
        v = gtsam.Values()
        v.insert(keys.camera_key(7), x)
        v.insert(keys.camera_gps_bias_key(0), b)
        return gps_factors.camera_gps_error(measured, factor, v, None)

    np.testing.assert_allclose(jacobians[0], numericalDerivative21(h, pose, bias), atol=1e-7)
    np.testing.assert_allclose(jacobians[1], numericalDerivative22(h, pose, bias), atol=1e-7)


# --------------------------------------------------------------------------------------
# Ground homographies


@pytest.mark.parametrize("kept", [(10, 11), ()], ids=["two_feature_markers", "target_marker_only"])
def test_ground_homographies_hold_the_camera_through_a_stretch_with_few_markers(rng, kept):
    """Frames 10..29 of 40 show only `kept` feature markers (and the roller);
    homographies between consecutive frames (30 pairs of 0.5 px) keep the camera
    to a fraction of the std the markers alone leave, and the target with it;
    errors stay within the std reported."""
    flight = make_flight(rng, 40, pixel_sigma=0.3)
    frames = _keep_features(flight.frames, 10, 29, kept)
    homographies = [ground_observation(rng, flight, i, i + 1) for i in range(39)]
    options = SmootherOptions(pixel_sigma_px=0.3, ground_pixel_sigma_px=0.5)
    alone = smooth(frames, flight.site, CAMERA, options)
    aided = smooth(frames, flight.site, CAMERA, options, aids=SmootherAids(homographies=homographies))
    assert aided.status == CONVERGED, aided.reason
    assert aided.ground_pairs == 39 * 30 and aided.ground_outlier_pairs == 0
    stretch = range(10, 30)
    alone_error, alone_std = _camera_errors(alone, flight, stretch)
    error, std = _camera_errors(aided, flight, stretch)
    camera_std = lambda s: float(np.median(np.linalg.norm(s, axis=1)))  # noqa: E731
    assert camera_std(std) < (0.5 if kept else 0.2) * camera_std(alone_std)
    assert np.all(np.abs(error) < 3.5 * std)
    target_error, target_std = _target_errors(aided, flight, stretch)
    _, alone_target_std = _target_errors(alone, flight, stretch)
    assert np.median(target_std) < 0.6 * np.median(alone_target_std)
    assert np.all(np.abs(target_error) < 3.5 * target_std)
    assert np.max(np.linalg.norm(target_error, axis=1)) < 0.02


def test_frames_without_any_marker_get_a_camera_from_the_homographies(rng):
    """Nothing at all is detected in frames 12..19: without homographies those
    frames have no camera; with them each is resected along the chain and
    refined, to centimetres."""
    flight = make_flight(rng, 30, pixel_sigma=0.3)
    frames = tuple(replace(f, markers=()) if 12 <= f.frame <= 19 else f for f in flight.frames)
    options = SmootherOptions(pixel_sigma_px=0.3, ground_pixel_sigma_px=0.5)
    alone = smooth(frames, flight.site, CAMERA, options)
    assert not set(range(12, 20)) & set(alone.camera_by_frame())
    aided = smooth(frames, flight.site, CAMERA, options,
                   aids=SmootherAids(homographies=[ground_observation(rng, flight, i, i + 1) for i in range(29)]))
    assert aided.status == CONVERGED, aided.reason
    error, std = _camera_errors(aided, flight, range(12, 20))
    assert np.max(np.linalg.norm(error, axis=1)) < 0.25
    assert np.all(np.abs(error) < 3.5 * std)
    assert all(aided.camera_by_frame()[f].markers_seen == 0 for f in range(12, 20))


def test_pairs_on_something_that_moved_are_outvoted(rng):
    """A quarter of one homography's pairs sit on a machine that moved 15 px between
    the frames: Huber keeps the camera where the other pairs put it."""
    flight = make_flight(rng, 20, pixel_sigma=0.3)
    frames = _keep_features(flight.frames, 5, 14)
    homographies = [ground_observation(rng, flight, i, i + 1) for i in range(19)]
    bad = homographies[9]
    moved = np.array(bad.inliers_b_px)
    moved[:8] += [15.0, -5.0]
    homographies[9] = replace(bad, inliers_b_px=moved)
    options = SmootherOptions(pixel_sigma_px=0.3, ground_pixel_sigma_px=0.5)
    result = smooth(frames, flight.site, CAMERA, options, aids=SmootherAids(homographies=homographies))
    assert result.status == CONVERGED, result.reason
    assert result.ground_outlier_pairs >= 8
    error, std = _camera_errors(result, flight, [9, 10])
    assert np.all(np.abs(error) < 3.5 * std) and np.max(np.linalg.norm(error, axis=1)) < 0.25


def test_a_homography_of_an_unknown_frame_is_rejected(rng):
    flight = make_flight(rng, 5, pixel_sigma=0.3)
    observation = ground_observation(rng, flight, 1, 2)
    with pytest.raises(ValueError, match="homographies: expected frames among those given"):
        smooth(flight.frames[:2], flight.site, CAMERA, aids=SmootherAids(homographies=[observation]))


# --------------------------------------------------------------------------------------
# GPS


def _rtk_fixes(rng, flight, frames, sigma_m=0.02) -> GpsFixes:
    truth = np.array([flight.target_path[f] for f in frames])
    return GpsFixes.from_frames(frames, truth + rng.normal(0, 1, truth.shape) * [sigma_m, sigma_m, 2 * sigma_m],
                                sigma_m, 2 * sigma_m)


def test_rtk_fixes_carry_a_target_through_50_frames_without_its_marker(rng):
    """At 1 Hz (every 30th frame) 2 cm fixes hold the roller to about 2 cm where
    they fall (a little more where Huber down-weights a 2-sigma fix), and well
    below the motion model's bridge between them."""
    flight = make_flight(rng, 100, pixel_sigma=0.3)
    frames = _without_target(flight.frames, 30, 79)
    fixes = _rtk_fixes(rng, flight, range(0, 100, 30))
    options = SmootherOptions(pixel_sigma_px=0.3)
    alone = smooth(frames, flight.site, CAMERA, options)
    aided = smooth(frames, flight.site, CAMERA, options, aids=SmootherAids(target_gps={"roller1": fixes}))
    assert aided.status == CONVERGED, aided.reason
    assert aided.gps_fixes == 4
    states = {s.frame: s for s in aided.target("roller1").states}
    assert not any(states[f].observed for f in range(30, 80))
    at_fix = np.hypot(*states[60].std_m[:2]) / np.sqrt(2)
    assert 0.5 * 0.02 < at_fix < 1.5 * 0.02
    gap = range(30, 80)
    error, std = _target_errors(aided, flight, gap)
    _, alone_std = _target_errors(alone, flight, gap)
    assert np.max(std) < 0.6 * np.max(alone_std)
    assert np.all(np.abs(error) < 3.5 * std)


def test_rtk_fixes_extend_a_track_past_its_last_sighting_and_make_one_for_an_unseen_target(rng):
    flight = make_flight(rng, 60, pixel_sigma=0.3)
    options = SmootherOptions(pixel_sigma_px=0.3)
    lost = smooth(_without_target(flight.frames, 30, 59), flight.site, CAMERA, options,
                  aids=SmootherAids(target_gps={"roller1": _rtk_fixes(rng, flight, range(0, 60, 10))}))
    assert lost.status == CONVERGED, lost.reason
    assert lost.target("roller1").frames == tuple(range(51))  # to the last fix
    unseen = smooth(_without_target(flight.frames, 0, 59), flight.site, CAMERA, options,
                    aids=SmootherAids(target_gps={"roller1": _rtk_fixes(rng, flight, range(0, 60, 3))}))
    assert unseen.status == CONVERGED, unseen.reason
    track = unseen.target("roller1")
    assert not any(s.observed for s in track.states)
    error, std = _target_errors(unseen, flight, track.frames)
    assert np.all(std < 0.03) and np.all(np.abs(error) < 3.5 * std)


def test_target_gps_for_a_name_the_site_lacks_is_rejected(rng):
    flight = make_flight(rng, 5, pixel_sigma=0.3)
    with pytest.raises(ValueError, match="target_gps: expected names of the site's targets"):
        smooth(flight.frames, flight.site, CAMERA,
               aids=SmootherAids(target_gps={"paver9": _rtk_fixes(rng, flight, [0, 1])}))


def _drone_fixes(rng, flight, bias_m, white_m) -> GpsFixes:
    """Video-rate fixes of the camera centre with a constant offset and white noise."""
    frames = np.arange(len(flight.frames))
    truth = np.array([flight.site_T_cam[f][:3, 3] for f in frames])
    return GpsFixes.from_frames(frames, truth + bias_m + rng.normal(0, 1, truth.shape) * white_m, white_m[0], white_m[2])


def test_drone_gps_alone_gives_a_metre_level_camera_not_a_centimetre_one(rng):
    """Feature markers in frames 0..4 only; then the roller's marker and the
    drone's fixes (video rate, 0.5 m white, a 2 m offset, baro 8 m off). The
    camera position is metres good and says so; the attitude, which no fix
    gives, leaves the solve DEGENERATE."""
    flight = make_flight(rng, 90, pixel_sigma=0.3)
    frames = _keep_features(flight.frames, 5, 89)
    fixes = _drone_fixes(rng, flight, np.array([1.2, -1.5, 8.0]), np.array([0.5, 0.5, 0.3]))
    options = SmootherOptions(pixel_sigma_px=0.3)
    result = smooth(frames, flight.site, CAMERA, options, aids=SmootherAids(camera_gps=fixes))
    assert result.gps_fixes == 3  # one a second of the 30 Hz fixes
    assert result.status == DEGENERATE and "rotation std" in result.reason
    error, std = _camera_errors(result, flight, range(5, 90))
    assert np.all(std[:, :2] > 0.25) and np.all(std[:, :2] < 3.0)
    assert np.all(np.abs(error) < 3.5 * std)
    # The fixes do inform: where they fall, the std is below what the roller's
    # marker and its motion model leave.
    _, unaided_std = _camera_errors(smooth(frames, flight.site, CAMERA, options), flight, [30, 60])
    _, aided_std = _camera_errors(result, flight, [30, 60])
    assert np.all(aided_std[:, :2] < 0.85 * unaided_std[:, :2])


def test_drone_gps_learns_its_offset_where_markers_fix_the_camera_and_leaves_them_in_charge(rng):
    flight = make_flight(rng, 60, pixel_sigma=0.3)
    bias = np.array([1.2, -1.5, 8.0])
    fixes = _drone_fixes(rng, flight, bias, np.array([0.5, 0.5, 0.3]))
    options = SmootherOptions(pixel_sigma_px=0.3, camera_gps_interval_s=0.1)
    markers = smooth(flight.frames, flight.site, CAMERA, options)
    both = smooth(flight.frames, flight.site, CAMERA, options, aids=SmootherAids(camera_gps=fixes))
    assert both.status == CONVERGED, both.reason
    assert both.gps_fixes == 20
    np.testing.assert_allclose(both.camera_gps_bias_m, bias, atol=0.4)
    a, _ = _camera_errors(markers, flight, range(60))
    b, std = _camera_errors(both, flight, range(60))
    assert np.max(np.linalg.norm(b - a, axis=1)) < 0.005
    assert np.median(np.linalg.norm(std, axis=1)) < 0.1


def test_gps_fixes_check_their_arrays():
    with pytest.raises(ValueError, match="increasing"):
        GpsFixes([3, 2], np.zeros((2, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="sigmas"):
        GpsFixes([1], np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="as many"):
        GpsFixes([1, 2], np.zeros((1, 3)), np.ones((1, 3)))
    joined = GpsFixes.from_frames([0, 1, 2], [[0, 0, np.nan], [np.nan, np.nan, np.nan], [1, 2, 3]], 0.02, 0.04)
    assert joined.frames.tolist() == [0, 2] and joined.sigma_m.tolist() == [[0.02, 0.02, 0.04]] * 2
