"""`--follow` through the parking thesis's PID follower (datasets/drone.py) in the paving flight."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from skygraph.datasets.drone import REFERENCE_FX_PX, FollowerConfig
from skygraph.datasets.paving import PavingConfig, PidFollowPath, simulate_paving
from skygraph.datasets.video import iter_frames
from skygraph.config import load_camera, load_site
from skygraph.outputs import read_camera_csv, read_target_csv

ROOT = Path(__file__).resolve().parents[1]


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", "simulate", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def _image_up_heading_deg(site_T_cam: np.ndarray) -> np.ndarray:
    """Direction of the image top (minus camera y) on the ground, counter-clockwise from east."""
    up = -site_T_cam[:, :3, 1]
    return np.degrees(np.arctan2(up[:, 1], up[:, 0]))


@pytest.mark.slow
@pytest.mark.parametrize("seed, altitude_m, speed_mps", [(5, 20.0, 1.5), (2, 13.0, 1.5), (4, 27.0, 2.0)])
def test_pid_follower_keeps_the_target_in_view_with_a_bounded_lag(seed, altitude_m, speed_mps):
    """30 s of back-and-forth passes (reversals included): the roller marker is wholly in
    the image in every frame, and the lag stays within 1.5x the P loop's steady lag at
    cruise, v / (kp metres per second per metre) = v (h - marker) / (kp fx_ref)."""
    flight = simulate_paving(PavingConfig(seed=seed, frames=750, width_px=640, altitude_m=altitude_m, follow=True,
                                          speed_mps=speed_mps))
    assert isinstance(flight.camera_path, PidFollowPath)
    target = flight.targets[0]
    assert flight.target_visible(target).all()
    lag = np.linalg.norm(flight.site_T_cam[:, :2, 3] - target.site_t_target[:, :2], axis=1)
    steady_lag = speed_mps * (altitude_m - target.marker_height_m) / (FollowerConfig().x.kp * REFERENCE_FX_PX)
    assert lag.max() < 1.5 * steady_lag
    assert lag.mean() > 0.3 * steady_lag  # a P-dominated follower without feed-forward really lags
    assert np.ptp(flight.site_T_cam[:, 0, 3]) > 10  # it flies along the road


def test_pid_follower_obeys_the_thesis_limits_yaws_and_wanders_in_height():
    flight = simulate_paving(PavingConfig(seed=3, frames=750, width_px=640, altitude_m=20.0, follow=True))
    result = flight.camera_path.result
    limits = FollowerConfig()
    forward, left, up, yaw_rate = np.abs(result.commands).T
    assert forward.max() <= limits.y.output_limit and left.max() <= limits.x.output_limit
    assert up.max() <= limits.height.output_limit and yaw_rate.max() <= limits.yaw.output_limit
    assert left.max() > 1.0  # the along-road loop does the work (image top north, road east)

    # The camera pose is the drone's nadir camera: optical axis straight down (level gimbal),
    # image top kept north while the roller faces east, turning as the yaw loop says.
    np.testing.assert_allclose(flight.site_T_cam[:, :3, 2], np.tile([0.0, 0.0, -1.0], (750, 1)), atol=1e-12)
    heading = _image_up_heading_deg(flight.site_T_cam)
    assert np.all(np.abs(heading - 90.0) < 5.0) and np.ptp(heading) > 0.2

    # Altitude: the disturbance's wander (up to 1 m) against the height loop's 0.25 m dead band.
    height = flight.site_T_cam[:, 2, 3]
    assert np.all(np.abs(height - 20.0) < 1.0) and np.ptp(height) > 0.05


def test_smooth_follow_mode_is_still_there_and_tilts():
    flight = simulate_paving(PavingConfig(seed=5, frames=250, width_px=640, altitude_m=20.0, follow=True,
                                          follow_mode="smooth", gimbal_pitch_deg=-80.0))
    assert not isinstance(flight.camera_path, PidFollowPath)
    assert flight.target_visible(flight.targets[0]).all()
    with pytest.raises(ValueError, match="gimbal_pitch_deg: expected -90 with the pid follower"):
        PavingConfig(follow=True, gimbal_pitch_deg=-80.0)


def _centre_px(corners: np.ndarray) -> np.ndarray:
    """Where the marker's diagonals cross: the image of its centre under any homography."""
    a, b, c, d = (np.append(p, 1.0) for p in corners)
    point = np.cross(np.cross(a, c), np.cross(b, d))
    return point[:2] / point[2]


@pytest.mark.slow
def test_truth_camera_csv_is_the_pose_the_follow_frames_were_rendered_from(tmp_path):
    """PnP-free: every marker detected in the video sits, within a fraction of a pixel,
    where truth/camera.csv and truth/camera_true.yaml project its true centre."""
    out = tmp_path / "follow"
    result = _run_cli("paving", "--out", str(out), "--follow", "--frames", "8", "--width", "960", "--altitude", "13",
                      "--seed", "6")
    assert result.returncode == 0, result.stderr
    assert "following (pid)" in result.stdout

    camera = load_camera(out / "truth" / "camera_true.yaml")
    site = load_site(out / "truth" / "site_true.yaml")
    t, frames, site_T_cam = read_camera_csv(out / "truth" / "camera.csv")
    target = read_target_csv(out / "truth" / "roller1.csv")
    assert abs(_image_up_heading_deg(site_T_cam) - 90.0).max() < 5.0

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), params)
    errors, features_seen = [], 0
    for frame in iter_frames(out / "video.mp4"):
        k = frame.frame
        truth = {m.marker_id: m.site_t_marker for m in site.feature_markers}
        truth[0] = np.array([target["x"][k], target["y"][k], target["z"][k]])
        cam_T_site = np.linalg.inv(site_T_cam[k])
        corners, ids, _ = detector.detectMarkers(frame.image)
        assert ids is not None and 0 in ids.ravel()
        for marker_id, c in zip(ids.ravel(), corners):
            if int(marker_id) not in truth:
                continue
            features_seen += int(marker_id) != 0
            expected, _ = cv2.projectPoints(truth[int(marker_id)][None], cv2.Rodrigues(cam_T_site[:3, :3])[0],
                                            cam_T_site[:3, 3], camera.camera_matrix, camera.dist_coeffs)
            errors.append(np.linalg.norm(_centre_px(c.reshape(4, 2).astype(float)) - expected.ravel()))
    assert features_seen >= 8  # at least one feature marker per frame
    assert max(errors) < 1.0 and np.median(errors) < 0.3


@pytest.mark.slow
def test_follow_options_are_checked_with_one_line(tmp_path):
    for args, where, what in ((["--follow", "--gimbal-pitch", "-80"], "--gimbal-pitch", "pid follower"),
                              (["--follow-mode", "smooth"], "--follow-mode", "needs --follow"),
                              (["--follow", "--follow-mode", "fast"], None, "invalid choice")):
        result = _run_cli("paving", "--out", str(tmp_path / "x"), "--frames", "2", "--width", "640", *args)
        assert result.returncode == 2
        last = result.stderr.strip().splitlines()[-1]
        if where is not None:
            assert last.startswith(f"skygraph: error: {where}: "), last
        assert what in last, last
