"""The batch smoother on synthetic flights: corners projected with OpenCV's own
cv2.projectPoints (an independent lens model), seeded pixel noise."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import gtsam
import numpy as np
import pytest

from skygraph.estimation import factors, keys
from skygraph.estimation.noise import DEFAULT_MOTION_NOISE, corner_sigma_px
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import CONVERGED, DEGENERATE, MAX_ITERATIONS, NO_DATA, SmootherOptions
from skygraph.frontend.types import CameraModel, FeatureMarker, FrameDetections, MarkerDetection, Site, Target

FPS = 30.0
DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
"""Camera axes in the site frame for a nadir view: x east, y south, z down."""


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


CAMERA = CameraModel(
    1920, 1080, [[2000.0, 0, 965.0], [0, 2000.0, 535.0], [0, 0, 1]], [-0.12, 0.05, 0.001, -0.0005, 0.01]
)


@dataclass(frozen=True)
class Flight:
    frames: tuple[FrameDetections, ...]
    site: Site
    """As surveyed (what the smoother is given)."""
    true_markers: dict[int, np.ndarray]
    """marker id -> true site_T_marker (4x4)."""
    site_T_cam: dict[int, np.ndarray]
    target_path: dict[int, np.ndarray]
    """frame -> true site_t_target of the single target."""


def make_flight(
    rng,
    n_frames=30,
    *,
    pixel_sigma=0.3,
    survey_sigma=0.0,
    n_features=6,
    altitude=20.0,
    camera_drift=1.0,
    target_speed=1.5,
    wobble=1.0,
    tilt_rad=0.05,
    camera=CAMERA,
    camera_path=None,
    fps=FPS,
) -> Flight:
    """A drone hovering `altitude` m over a grid of feature markers, drifting by
    `camera_drift` m and tilting by a few degrees (times `wobble`), while one
    roller drives past at `target_speed` m/s, weaving by 0.3 m (times `wobble`).
    With wobble=0 and camera_drift=0 the camera stands still and the target runs
    straight at constant speed: the motion models are then exact. `camera_path`
    (time s -> site_T_cam) replaces the hovering drone."""
    grid = [(x, y) for y in (-3.0, 3.0) for x in (-6.0, 0.0, 6.0)] + [(-3.0, 0.0), (3.0, 0.0)]
    true_markers, features = {}, []
    for i, (x, y) in enumerate(grid[:n_features]):
        marker_id = 10 + i
        t = np.array([x, y, rng.normal(0, 0.05)])
        true_markers[marker_id] = _pose(_rot("z", rng.uniform(-np.pi, np.pi)), t)
        survey = t + (rng.normal(0, survey_sigma, 3) if survey_sigma else 0.0)
        features.append(FeatureMarker(marker_id, survey, sigma_m=max(survey_sigma, 0.002)))
    target = Target("roller1", 100, marker_height_m=1.1, marker_size_m=0.5, kind="roller")
    site = Site("DICT_6X6_250", 0.5, tuple(features), (target,))
    heading = rng.uniform(-0.3, 0.3)
    frames, cams, path = [], {}, {}
    for i in range(n_frames):
        t = i / FPS
        # A tilted camera stands back (south) so that it still looks at the site.
        centre = np.array([camera_drift * np.sin(0.4 * t), 0.5 * camera_drift * np.cos(0.3 * t) - altitude * np.tan(tilt_rad - 0.05), altitude])
        R = (_rot("z", wobble * 0.1 * np.sin(0.2 * t)) @ DOWN
             @ _rot("x", tilt_rad + wobble * 0.03 * np.sin(0.5 * t)) @ _rot("y", 0.02 + wobble * 0.02 * np.cos(0.4 * t)))
        site_T_cam = _pose(R, centre) if camera_path is None else camera_path(t)
        cams[i] = site_T_cam
        along = -3.0 + target_speed * t
        weave = wobble * 0.3 * np.sin(0.5 * t)
        target_t = np.array([along * np.cos(heading) - weave * np.sin(heading), 1.0 + along * np.sin(heading) + weave * np.cos(heading), 1.1])
        path[i] = target_t
        target_pose = _pose(_rot("z", heading + wobble * 0.05 * np.sin(0.5 * t) + 0.4), target_t)
        markers = []
        for marker_id, pose in [*true_markers.items(), (100, target_pose)]:
            corners = project(camera, site_T_cam, pose, 0.5)
            if corners is None:
                continue
            markers.append(MarkerDetection(marker_id, corners + rng.normal(0, pixel_sigma, corners.shape)))
        frames.append(FrameDetections(i, int(round(t * 1e9)), tuple(markers)))
    return Flight(tuple(frames), site, true_markers, cams, path)


def look_at(centre, target) -> np.ndarray:
    """site_T_cam of a camera at `centre` with its optical axis on `target`, image
    x axis horizontal."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return _pose(np.c_[x, np.cross(z, x), z], centre)


def project(camera: CameraModel, site_T_cam, site_T_marker, size) -> np.ndarray | None:
    """OpenCV's projection of a marker's corners; None unless all four are in the image."""
    corners_site = (site_T_marker @ np.c_[factors.marker_corners_local(size), np.ones(4)].T).T[:, :3]
    cam_T_site = np.linalg.inv(site_T_cam)
    in_cam = (cam_T_site @ np.c_[corners_site, np.ones(4)].T).T[:, :3]
    if np.any(in_cam[:, 2] <= 0):
        return None
    rvec, _ = cv2.Rodrigues(cam_T_site[:3, :3])
    pixels, _ = cv2.projectPoints(corners_site, rvec, cam_T_site[:3, 3], camera.camera_matrix, camera.dist_coeffs)
    pixels = pixels.reshape(4, 2)
    if np.any(pixels < 0) or np.any(pixels[:, 0] > camera.width_px - 1) or np.any(pixels[:, 1] > camera.height_px - 1):
        return None
    return pixels


def _without_target(frames, first, last):
    """The flight with the target's detections removed from frames first..last."""
    return tuple(
        replace(f, markers=tuple(m for m in f.markers if not (m.marker_id == 100 and first <= f.frame <= last)))
        for f in frames
    )


def _max_error_m(result, flight) -> tuple[float, float, float]:
    cams = max(np.linalg.norm(c.site_t_cam - flight.site_T_cam[c.frame][:3, 3]) for c in result.cameras)
    target = max(np.linalg.norm(s.site_t_target - flight.target_path[s.frame]) for s in result.targets[0].states)
    features = max(np.linalg.norm(f.site_t_marker - flight.true_markers[f.marker_id][:3, 3]) for f in result.features)
    return cams, target, features


# --------------------------------------------------------------------------------------
# Conventions


def test_marker_corners_follow_opencv_order_seen_from_a_nadir_camera():
    """Corner 0 of a marker lying flat with yaw 0 (its x east, y north) appears at
    the top-left of a north-up nadir image, then clockwise: ArUco's order."""
    site_T_cam = _pose(DOWN, [0.0, 0.0, 10.0])
    pixels = project(CAMERA, site_T_cam, np.eye(4), 1.0)
    u, v = pixels[:, 0], pixels[:, 1]
    assert u[0] < u[1] and v[0] < v[3]  # 0 left of 1, above 3
    assert u[2] > u[3] and v[2] > v[1]  # 2 right of 3, below 1
    np.testing.assert_allclose(factors.marker_corners_local(0.5)[0], [-0.25, 0.25, 0.0])


def test_bearing_range_tie_puts_each_corner_at_site_T_marker_times_its_local_point():
    site_T_marker = gtsam.Pose3(gtsam.Rot3.Yaw(0.7), np.array([3.0, 4.0, 0.5]))
    corner_keys = [keys.feature_corner_key(0, k) for k in range(4)]
    graph = factors.rigid_corners(keys.feature_key(0), corner_keys, 0.5)
    values = gtsam.Values()
    values.insert(keys.feature_key(0), site_T_marker)
    for key, local in zip(corner_keys, factors.marker_corners_local(0.5)):
        values.insert(key, site_T_marker.transformFrom(local))
    assert graph.error(values) < 1e-12
    values.update(corner_keys[2], site_T_marker.transformTo(factors.marker_corners_local(0.5)[2]))
    assert graph.error(values) > 1e3


def test_cal3ds2_with_remapped_pixels_reproduces_opencv_projection_with_k3(rng):
    site_T_cam = _pose(DOWN @ _rot("x", 0.2), [0.0, 0.0, 15.0])
    points = np.c_[rng.uniform(-12, 12, (50, 2)), rng.uniform(-1, 1, 50)]
    cam_T_site = np.linalg.inv(site_T_cam)
    rvec, _ = cv2.Rodrigues(cam_T_site[:3, :3])
    opencv_px, _ = cv2.projectPoints(points, rvec, cam_T_site[:3, 3], CAMERA.camera_matrix, CAMERA.dist_coeffs)
    opencv_px = opencv_px.reshape(-1, 2)
    gtsam_camera = gtsam.PinholeCameraCal3DS2(factors.pose3_from_matrix(site_T_cam), factors.cal3ds2(CAMERA))
    predicted = np.array([gtsam_camera.project(p) for p in points])
    np.testing.assert_allclose(factors.cal3ds2_pixels(CAMERA, opencv_px), predicted, atol=1e-6)
    assert np.max(np.abs(opencv_px - predicted)) > 0.05  # k3 matters here, so the remap is tested
    in_cam = (cam_T_site @ np.c_[points, np.ones(50)].T).T[:, :3]
    np.testing.assert_allclose(factors.undistort_normalised(CAMERA, opencv_px), in_cam[:, :2] / in_cam[:, 2:], atol=1e-10)


def test_corner_sigma_grows_for_small_markers():
    options = SmootherOptions(pixel_sigma_px=0.4, full_quality_perimeter_px=160)
    square = lambda edge: MarkerDetection(1, [[0, 0], [edge, 0], [edge, edge], [0, edge]])  # noqa: E731
    assert corner_sigma_px(square(60), options) == pytest.approx(0.4)
    assert corner_sigma_px(square(20), options) == pytest.approx(0.8)


# --------------------------------------------------------------------------------------
# Known answers


EXACT_MOTION = SmootherOptions(
    # The first-velocity prior (zero mean, the roller's top speed) would pull a
    # noise-free answer off truth; a huge top speed leaves only exact models.
    motion_noise=(("roller", replace(DEFAULT_MOTION_NOISE["roller"], max_speed_mps=1e3)),)
)


@pytest.mark.parametrize("seeded", [False, True], ids=["homography_start", "given_start"])
def test_exact_observations_give_the_exact_answer(rng, seeded):
    flight = make_flight(rng, 4, pixel_sigma=0.0, wobble=0.0, camera_drift=0.0)
    given = None
    if seeded:  # a PnP-like start, decimetres and degrees off
        given = {f: T @ _pose(_rot("z", 0.03) @ _rot("x", -0.02), [0.2, -0.1, 0.3]) for f, T in flight.site_T_cam.items()}
    result = smooth(flight.frames, flight.site, CAMERA, EXACT_MOTION, initial_site_T_cam=given)
    assert result.status == CONVERGED, result.reason
    assert max(_max_error_m(result, flight)) < 1e-6
    assert max(c.reprojection_rms_px for c in result.cameras) < 1e-5
    for c in result.cameras:
        np.testing.assert_allclose(c.site_T_cam, flight.site_T_cam[c.frame], atol=1e-7)
    assert result.outlier_corners == 0


def test_noisy_flight_matches_truth_to_centimetres_with_honest_reprojection(rng):
    flight = make_flight(rng, 30, pixel_sigma=0.3)
    result = smooth(flight.frames, flight.site, CAMERA, SmootherOptions(pixel_sigma_px=0.3))
    assert result.status == CONVERGED, result.reason
    cams, target, features = _max_error_m(result, flight)
    assert cams < 0.10 and target < 0.02 and features < 0.01
    # 0.3 px per axis: the 2-D RMS of a residual is 0.42 px less the fitted share.
    rms = np.sqrt(np.mean([c.reprojection_rms_px**2 for c in result.cameras]))
    assert 0.3 < rms < 0.45


# --------------------------------------------------------------------------------------
# Motion model, robustness, calibration of the std


def test_target_dropout_is_bridged_with_std_growing_into_the_gap(rng):
    flight = make_flight(rng, 40, pixel_sigma=0.3)
    frames = _without_target(flight.frames, 15, 24)
    result = smooth(frames, flight.site, CAMERA, SmootherOptions(pixel_sigma_px=0.3))
    assert result.status == CONVERGED, result.reason
    track = result.target("roller1")
    assert track.frames == tuple(range(40))
    assert [s.observed for s in track.states] == [not 15 <= f <= 24 for f in range(40)]
    horizontal = np.array([np.hypot(*s.std_m[:2]) for s in track.states])
    assert np.all(np.diff(horizontal[14:20]) > 0) and np.all(np.diff(horizontal[20:26]) < 0)
    assert horizontal[19] > 3 * np.median(horizontal[:14])
    errors = np.array([np.linalg.norm(s.site_t_target[:2] - flight.target_path[s.frame][:2]) for s in track.states])
    assert np.all(errors < 3 * horizontal)


def test_corner_off_by_30px_is_rejected_by_the_robust_kernel(rng):
    flight = make_flight(rng, 20, pixel_sigma=0.3)
    frames = list(flight.frames)
    bad = frames[10].by_id()[100]
    shifted = bad.corners_px.copy()
    shifted[1] += [30.0, -10.0]
    frames[10] = replace(frames[10], markers=tuple(
        MarkerDetection(100, shifted) if m.marker_id == 100 else m for m in frames[10].markers))

    def target_error(options):
        result = smooth(frames, flight.site, CAMERA, options)
        state = {s.frame: s for s in result.target("roller1").states}[10]
        return result, np.linalg.norm(state.site_t_target - flight.target_path[10])

    # The kernel alone (the consistency gate off, which would leave the marker out).
    robust, robust_error = target_error(SmootherOptions(pixel_sigma_px=0.3, gate_sigma=None))
    plain, plain_error = target_error(SmootherOptions(pixel_sigma_px=0.3, robust_kernel="none", gate_sigma=None))
    assert robust.status == CONVERGED, robust.reason
    assert robust.outlier_corners >= 1
    assert robust_error < 0.01
    assert plain_error > 2 * robust_error
    gated, gated_error = target_error(SmootherOptions(pixel_sigma_px=0.3))
    assert gated.rejected_detections == ((10, 100),) and gated.outlier_corners == 0
    assert gated_error < 0.01


def test_misread_id_is_outvoted_by_the_rest_of_the_flight(rng):
    """In one frame the target's marker is read as feature marker 12: four corners
    metres from where marker 12 lies."""
    flight = make_flight(rng, 20, pixel_sigma=0.3)
    frames = list(flight.frames)
    misread = frames[7].by_id()[100]
    frames[7] = replace(frames[7], markers=tuple(
        m for m in frames[7].markers if m.marker_id not in (12, 100)) + (MarkerDetection(12, misread.corners_px),))
    for options in (SmootherOptions(pixel_sigma_px=0.3, robust_kernel="cauchy", gate_sigma=None),
                    SmootherOptions(pixel_sigma_px=0.3)):
        result = smooth(frames, flight.site, CAMERA, options)
        assert result.status == CONVERGED, result.reason
        if options.gate_sigma is None:
            assert result.outlier_corners >= 4  # outvoted by the kernel, still in the graph
        else:
            assert result.rejected_detections == ((7, 12),) and result.outlier_corners == 0
        cams, target, features = _max_error_m(result, flight)
        assert features < 0.01 and target < 0.02
        camera_7 = result.camera_by_frame()[7]
        assert np.linalg.norm(camera_7.site_t_cam - flight.site_T_cam[7][:3, 3]) < 0.15


def test_flight_improves_on_the_survey_and_reports_calibrated_std():
    """Five-centimetre survey errors: the whole flight fixes the markers' relative
    layout, so the estimate beats the survey; over a few seeds about 68 % of the
    normalised errors lie within one reported sigma."""
    estimate_errors, survey_errors, normalised = [], [], []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        flight = make_flight(rng, 25, pixel_sigma=0.3, survey_sigma=0.05)
        result = smooth(flight.frames, flight.site, CAMERA, SmootherOptions(pixel_sigma_px=0.3))
        assert result.status == CONVERGED, result.reason
        survey = {m.marker_id: m.site_t_marker for m in flight.site.feature_markers}
        for feature in result.features:
            truth = flight.true_markers[feature.marker_id][:3, 3]
            estimate_errors.append(feature.site_t_marker - truth)
            survey_errors.append(survey[feature.marker_id] - truth)
            normalised.extend((feature.site_t_marker - truth) / feature.std_m)
        for camera in result.cameras[::4]:
            error = camera.site_t_cam - flight.site_T_cam[camera.frame][:3, 3]
            normalised.extend(error / np.sqrt(np.diag(camera.cov_site_t_cam)))
        for state in result.target("roller1").states[::4]:
            normalised.extend((state.site_t_target - flight.target_path[state.frame])[:2] / state.std_m[:2])
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert rms(estimate_errors) < 0.7 * rms(survey_errors)
    normalised = np.abs(np.array(normalised))
    assert 0.58 < np.mean(normalised < 1) < 0.85
    assert np.mean(normalised < 2) > 0.88


def test_refining_intrinsics_recovers_a_wrong_radial_distortion(rng):
    """k1 off by 0.03 (6 px at the image corners): the corners of markers all over
    the image pin it. (The focal length is another matter: from a flat site it
    trades against altitude, and a 1 % error barely moves, even on an orbit.)"""
    flight = make_flight(rng, 20, pixel_sigma=0.3)
    dist = CAMERA.dist_coeffs.copy()
    dist[0] += 0.03
    wrong = CameraModel(CAMERA.width_px, CAMERA.height_px, CAMERA.camera_matrix, dist)
    fixed = smooth(flight.frames, flight.site, wrong, SmootherOptions(pixel_sigma_px=0.3))
    refined = smooth(flight.frames, flight.site, wrong, SmootherOptions(pixel_sigma_px=0.3, refine_intrinsics=True))
    assert refined.status == CONVERGED, refined.reason
    assert fixed.intrinsics is None
    assert abs(refined.intrinsics[5] - CAMERA.dist_coeffs[0]) < 0.005
    assert _max_error_m(refined, flight)[2] < 0.3 * _max_error_m(fixed, flight)[2]
    assert refined.final_error < fixed.final_error


# --------------------------------------------------------------------------------------
# Degenerate geometry and bad input


def test_single_feature_marker_is_reported_degenerate(rng):
    """Yaw about a lone marker is fixed by nothing but its (free) yaw prior."""
    flight = make_flight(rng, 10, pixel_sigma=0.3, n_features=1)
    result = smooth(flight.frames, flight.site, CAMERA, SmootherOptions(pixel_sigma_px=0.3))
    assert result.status == DEGENERATE
    assert "1 feature markers seen" in result.reason
    assert not result.ok


def test_two_feature_markers_hovering_give_large_but_honest_std(rng):
    options = SmootherOptions(pixel_sigma_px=0.3)
    six = smooth(*_hover(rng, 6), CAMERA, options)
    two = smooth(*_hover(rng, 2), CAMERA, options)
    assert six.status == CONVERGED and two.status in (CONVERGED, DEGENERATE), two.reason
    std = lambda r: np.median([np.sqrt(np.trace(c.cov_site_t_cam)) for c in r.cameras])  # noqa: E731
    assert std(two) > 2 * std(six)
    flight = _hover.last
    for camera in two.cameras:
        error = camera.site_t_cam - flight.site_T_cam[camera.frame][:3, 3]
        assert np.all(np.abs(error) < 4 * np.sqrt(np.diag(camera.cov_site_t_cam)))


def _hover(rng, n_features):
    flight = make_flight(rng, 10, pixel_sigma=0.3, n_features=n_features, camera_drift=0.0, wobble=0.0,
                         target_speed=0.0)
    _hover.last = flight
    return flight.frames, flight.site


def test_no_feature_marker_in_view_is_no_data(rng):
    flight = make_flight(rng, 5, pixel_sigma=0.3)
    only_target = tuple(replace(f, markers=tuple(m for m in f.markers if m.marker_id == 100)) for f in flight.frames)
    result = smooth(only_target, flight.site, CAMERA)
    assert result.status == NO_DATA and "feature marker" in result.reason
    assert smooth((), flight.site, CAMERA).status == NO_DATA


def test_frames_out_of_time_order_are_rejected(rng):
    flight = make_flight(rng, 3, pixel_sigma=0.3)
    frames = (flight.frames[0], replace(flight.frames[1], stamp_ns=flight.frames[0].stamp_ns))
    with pytest.raises(ValueError, match="stamp_ns"):
        smooth(frames, flight.site, CAMERA)


def test_iteration_limit_is_reported_as_such(rng):
    flight = make_flight(rng, 10, pixel_sigma=0.3)
    result = smooth(flight.frames, flight.site, CAMERA, SmootherOptions(pixel_sigma_px=0.3, max_iterations=1))
    assert result.status == MAX_ITERATIONS and result.iterations == 1
    assert "max_iterations=1" in result.reason
    assert result.ok and result.final_error < result.initial_error


def _built_flight(rng, n_frames, **options):
    from skygraph.estimation import graph as graphs

    flight = make_flight(rng, n_frames, pixel_sigma=0.3)
    opts = SmootherOptions(pixel_sigma_px=0.3, **options)
    problem = graphs.index_problem(flight.frames, flight.site, CAMERA, opts)
    initial = graphs.initial_values(problem, None, opts)
    graph, projections = graphs.build_graph(problem, initial, opts)
    return flight, problem, initial, graph, projections


@pytest.mark.parametrize("refine", [False, True])
def test_numpy_corner_residuals_equal_each_projection_factors_error(rng, refine):
    """gate.corner_residuals_px projects every corner in numpy; each must be the
    norm of its GTSAM factor's unwhitenedError (fixed Cal3DS2, and K(0) refined), at
    a perturbed point so that the residuals are pixels, not noise."""
    from skygraph.estimation.gate import corner_residuals_px

    _, problem, initial, graph, projections = _built_flight(rng, 12, refine_intrinsics=refine)
    values = gtsam.Values(initial)
    for frame in problem.camera_frames:
        key = keys.camera_key(frame)
        values.update(key, values.atPose3(key).retract(rng.normal(0, [0.01] * 3 + [0.2] * 3)))
    calibration = None if refine else factors.cal3ds2(CAMERA)
    ours = corner_residuals_px(values, projections, calibration)
    reference = np.array([[np.linalg.norm(graph.at(i).unwhitenedError(values)) for i in range(first, first + 4)]
                          for _, first in projections])
    assert ours.shape == (len(projections), 4) and np.median(reference) > 1.0
    np.testing.assert_allclose(ours, reference, rtol=1e-9, atol=1e-9)


def test_corner_behind_the_camera_has_an_infinite_residual(rng):
    from skygraph.estimation.gate import corner_residuals_px

    _, problem, initial, _, projections = _built_flight(rng, 3)
    values = gtsam.Values(initial)
    flipped = problem.camera_frames[1]
    pose = values.atPose3(keys.camera_key(flipped))
    # Turned about its x axis by pi: every marker now lies behind it.
    values.update(keys.camera_key(flipped), pose.compose(gtsam.Pose3(gtsam.Rot3.Rx(np.pi), np.zeros(3))))
    residuals = corner_residuals_px(values, projections, factors.cal3ds2(CAMERA))
    behind = np.array([o.frame == flipped for o, _ in projections])
    assert np.all(np.isinf(residuals[behind])) and np.all(np.isfinite(residuals[~behind]))


def test_batched_homographies_equal_one_at_a_time_and_recover_the_camera(rng):
    from skygraph.estimation import graph as graphs

    cases, truths = [], []
    for count in (4, 4, 7, 24):
        site_T_cam = factors.pose3_from_matrix(look_at(np.r_[rng.normal(0, 2, 2), 20.0], np.r_[rng.normal(0, 2, 2), 0.3]))
        plane = rng.uniform(-8, 8, (count, 2))
        in_camera = np.array([site_T_cam.transformTo(np.r_[xy, 0.3]) for xy in plane])
        cases.append((plane, in_camera[:, :2] / in_camera[:, 2:]))
        truths.append(site_T_cam.matrix())
    for (plane, image), truth in zip(cases, truths):
        H = graphs.homography_dlt(plane, image)
        np.testing.assert_allclose(graphs.camera_from_homography(H, 0.3).matrix(), truth, atol=1e-8)
    H, ok = graphs.homography_dlt_batch(np.stack([p for p, _ in cases[:2]]), np.stack([i for _, i in cases[:2]]))
    poses, finite = graphs.cameras_from_homographies(H, 0.3)
    assert np.all(ok) and np.all(finite)
    np.testing.assert_allclose(poses, np.stack(truths[:2]), atol=1e-8)
    collinear = np.c_[np.arange(5.0), np.arange(5.0)]
    assert graphs.homography_dlt(collinear, collinear * 0.01) is None


def test_vectorised_corner_sigmas_equal_the_per_detection_rule(rng):
    from skygraph.estimation import graph as graphs

    options = SmootherOptions(pixel_sigma_px=0.3)
    corners = np.array([rng.uniform(0, 40) + rng.uniform(0, 120, (4, 2)) for _ in range(50)])
    ours = graphs.corner_sigmas_px(corners, options)
    reference = [corner_sigma_px(MarkerDetection(1, c), options) for c in corners]
    np.testing.assert_allclose(ours, reference, rtol=1e-12)
    assert np.min(ours) >= 0.3 and np.max(ours) > 0.3


def test_batched_rays_meet_the_plane_where_one_at_a_time_do(rng):
    from skygraph.estimation import graph as graphs

    poses = [factors.pose3_from_matrix(look_at(np.r_[rng.normal(0, 3, 2), 20.0], np.r_[rng.normal(0, 3, 2), 1.1]))
             for _ in range(5)]
    ideal = rng.normal(0, 0.2, (5, 4, 2))
    ideal[3, 2] = [0.0, -50.0]  # a ray nearly along the image plane: it meets z = 1.1 behind the camera
    points, hit = graphs._rays_on_plane(np.array([p.matrix() for p in poses]), ideal, 1.1)
    for pose, xy, p, ok in zip(poses, ideal, points, hit):
        reference = graphs.ray_plane(pose, xy, 1.1)
        assert ok == (reference is not None)
        if ok:
            np.testing.assert_allclose(p, reference, atol=1e-9)
    assert not hit[3] and np.sum(hit) == 4
