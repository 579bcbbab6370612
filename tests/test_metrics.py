"""Metrics on arrays with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skygraph.estimation.metrics import (
    ELLIPSE_RADIUS_1SIGMA,
    ELLIPSE_RADIUS_2SIGMA,
    calibration,
    error_stats,
    evaluate_camera,
    evaluate_target,
    frame_rate_hz,
    join_by_frame,
    rotation_angle_deg,
    update_rate_hz,
)


def test_error_stats_of_1_to_100_use_linear_percentiles():
    stats = error_stats(np.arange(1.0, 101.0))
    assert stats.n == 100
    assert (stats.p50, stats.p75, stats.p95) == pytest.approx((50.5, 75.25, 95.05))
    assert stats.rms == pytest.approx(math.sqrt(np.mean(np.arange(1.0, 101.0) ** 2)))
    assert stats.mean == pytest.approx(50.5) and stats.max == 100.0


def test_error_stats_of_nothing_is_nan_and_null_in_json():
    stats = error_stats([np.nan])
    assert stats.n == 0 and math.isnan(stats.rms)
    assert json.loads(json.dumps(stats.to_dict()))["p95"] is None


def test_ellipse_radii_hold_the_one_axis_probabilities_in_2d():
    assert ELLIPSE_RADIUS_1SIGMA == pytest.approx(1.5152, abs=1e-4)
    assert ELLIPSE_RADIUS_2SIGMA == pytest.approx(2.4860, abs=1e-4)


def test_gaussian_errors_with_their_true_std_are_contained_68_and_95_percent(rng):
    std = np.column_stack([np.full(20000, 0.02), np.full(20000, 0.05), rng.uniform(0.01, 0.1, 20000)])
    errors = rng.normal(0.0, 1.0, std.shape) * std
    calib = calibration(errors, std)
    assert calib.n == 20000
    assert calib.axis_within_1sigma == pytest.approx(0.6827, abs=0.01)
    assert calib.axis_within_2sigma == pytest.approx(0.9545, abs=0.005)
    assert calib.horizontal_within_1sigma == pytest.approx(0.6827, abs=0.01)
    assert calib.horizontal_within_2sigma == pytest.approx(0.9545, abs=0.005)


def test_overconfident_std_is_exposed(rng):
    errors = rng.normal(0.0, 0.05, (5000, 3))
    calib = calibration(errors, np.full((5000, 3), 0.025))  # claims half the real spread
    assert calib.axis_within_1sigma == pytest.approx(math.erf(0.5 / math.sqrt(2)), abs=0.015)  # 0.383
    assert calib.horizontal_within_2sigma < 0.6


def test_rows_without_std_are_left_out_of_calibration():
    errors = np.array([[0.01, 0.0, 0.0], [1.0, 1.0, 1.0]])
    calib = calibration(errors, np.array([[0.02, 0.02, 0.02], [np.nan, np.nan, np.nan]]))
    assert calib.n == 1 and calib.axis_within_1sigma == 1.0


def test_join_by_frame_matches_frames_and_refuses_duplicates():
    est_idx, truth_idx = join_by_frame([5, 2, 9], [0, 1, 2, 3, 4, 5, 6])
    assert sorted(zip(est_idx.tolist(), truth_idx.tolist())) == [(0, 5), (1, 2)]
    with pytest.raises(ValueError, match="frame 2 appears more than once"):
        join_by_frame([2, 2], [0, 1, 2])


def test_update_rate_is_equation_5():
    assert update_rate_hz(150, 600, 30.0) == pytest.approx(7.5)
    assert frame_rate_hz(np.arange(100) / 25.0) == pytest.approx(25.0)


def _truth(n=100, fps=25.0):
    frames = np.arange(n)
    xyz = np.column_stack([0.1 * frames, np.zeros(n), np.full(n, 1.1)])
    return frames, xyz, frames / fps


def test_target_metrics_known_offsets_and_coverage_over_all_frames():
    frames, truth_xyz, t = _truth()
    est_frames = frames[::4]  # 25 of 100 frames
    est_xyz = truth_xyz[est_frames] + [0.03, 0.04, -0.12]  # 5 cm horizontal, 13 cm 3-D
    m = evaluate_target("roller1", est_frames, est_xyz, frames, truth_xyz, t)
    assert m.n_truth == 100 and m.n_in_view == 100 and m.n_estimated == 25 and m.n_unmatched == 0
    assert m.coverage == pytest.approx(0.25)
    assert m.update_rate_hz == pytest.approx(6.25)
    assert m.horizontal.p50 == pytest.approx(0.05) and m.horizontal.max == pytest.approx(0.05)
    assert m.vertical.rms == pytest.approx(0.12)
    assert m.error_3d.rms == pytest.approx(0.13)
    assert m.calibration.n == 0
    json.dumps(m.to_dict())  # strict JSON, nested


def test_coverage_counts_only_frames_with_the_target_in_view():
    frames, truth_xyz, t = _truth()
    visible = frames < 40
    est_frames = np.array([0, 1, 2, 3, 50])  # 4 in view, one outside the truth visibility
    m = evaluate_target("roller1", est_frames, truth_xyz[est_frames], frames, truth_xyz, t, truth_visible=visible)
    assert m.n_in_view == 40 and m.coverage == pytest.approx(4 / 40)
    assert m.n_estimated == 5  # errors still use every matched frame


def test_estimates_outside_truth_are_unmatched():
    frames, truth_xyz, t = _truth(10)
    m = evaluate_target("r", np.array([8, 9, 10, 11]), np.zeros((4, 3)), frames, truth_xyz, t)
    assert m.n_estimated == 2 and m.n_unmatched == 2


def test_rotation_angle_is_accurate_for_small_and_large_angles():
    a = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    for angle_deg in (1e-4, 0.05, 30.0, 179.0):
        b = a @ Rotation.from_rotvec(np.radians(angle_deg) * np.array([0.0, 0.6, 0.8])).as_matrix()
        assert rotation_angle_deg(a, b)[0] == pytest.approx(angle_deg, rel=1e-6)


def test_camera_metrics_position_and_rotation_errors():
    n = 50
    frames = np.arange(n)
    truth = np.tile(np.eye(4), (n, 1, 1))
    truth[:, :3, 3] = np.column_stack([frames * 0.5, np.zeros(n), np.full(n, 20.0)])
    est = truth[10:].copy()
    est[:, :3, 3] += [0.0, 0.3, 0.4]
    est[:, :3, :3] = Rotation.from_euler("x", 0.5, degrees=True).as_matrix()
    m = evaluate_camera(frames[10:], est, frames, truth, frames / 30.0)
    assert m.n_estimated == 40 and m.coverage == pytest.approx(0.8)
    assert m.update_rate_hz == pytest.approx(24.0)
    assert m.position_3d.max == pytest.approx(0.5) and m.horizontal.mean == pytest.approx(0.3)
    assert m.rotation_deg.p95 == pytest.approx(0.5)
