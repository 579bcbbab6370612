"""The rolling-shutter model: corners projected at their own row's time (a fixed
point of the row the corner lands on), brought back to the frame's time, and the
smoother solving on them as well as a global shutter lets it."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from skygraph.estimation import factors
from skygraph.estimation.rolling_shutter import (
    camera_motion, frame_time_corners, motion_of, refine_readout, smooth_rolling_shutter,
)
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import CameraState, SmootherOptions
from skygraph.frontend.types import CameraModel, FeatureMarker, FrameDetections, MarkerDetection, Site, Target

FPS = 30.0
READOUT_S = 0.03
CAMERA = CameraModel(1920, 1080, [[1600.0, 0, 960.0], [0, 1600.0, 540.0], [0, 0, 1]],
                     [-0.08, 0.03, 0.0005, -0.0003, 0.0], readout_time_s=READOUT_S)
DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def camera_at(t: float) -> np.ndarray:
    """A drone flying east at 4 m/s, 20 m up, yawing and pitching a little."""
    return _pose(_rz(0.15 * np.sin(0.8 * t)) @ DOWN @ _rx(0.04 * np.sin(1.3 * t)), [-4.0 + 4.0 * t, 0.0, 20.0])


def target_at(t: float) -> np.ndarray:
    """A car's roof marker driving east at 3 m/s, turning slowly."""
    return _pose(_rz(0.3 + 0.2 * t), [-3.0 + 3.0 * t, 1.0 + 0.5 * np.sin(0.5 * t), 1.5])


FEATURES = {10 + i: _pose(_rz(0.4 * i), [x, y, 0.0])
            for i, (x, y) in enumerate([(x, y) for x in np.arange(-12.0, 16.0, 4.0) for y in (-4.0, 4.0)])}
SITE = Site("DICT_6X6_250", 0.5, tuple(FeatureMarker(i, T[:3, 3], 0.002) for i, T in FEATURES.items()),
            (Target("car", 100, 1.5, 0.5, kind="vehicle"),))


def project_at_rows(camera: CameraModel, pose_at, t: float, site_T_marker_at, size: float) -> np.ndarray | None:
    """4x2 pixels of a marker's corners, each at its own row's time: v = pi(t + v / H x readout)
    solved by fixed-point iteration (it contracts: the image moves far less than a row per row)."""
    local = np.c_[factors.marker_corners_local(size), np.ones(4)]
    pixels = np.zeros((4, 2))
    rows = np.zeros(4)
    for _ in range(8):
        for k in range(4):
            when = t + camera.row_delay_s(rows[k])
            W = (site_T_marker_at(when) @ local[k])[:3]
            cam_T_site = np.linalg.inv(pose_at(when))
            p = cam_T_site[:3, :3] @ W + cam_T_site[:3, 3]
            if p[2] <= 0:
                return None
            px, _ = cv2.projectPoints(p.reshape(1, 1, 3), np.zeros(3), np.zeros(3), camera.camera_matrix,
                                      camera.dist_coeffs)
            pixels[k] = px.ravel()
        rows = pixels[:, 1].copy()
    if np.any(pixels < 0) or np.any(pixels[:, 0] > camera.width_px - 1) or np.any(pixels[:, 1] > camera.height_px - 1):
        return None
    return pixels


def flight(camera: CameraModel, n_frames: int = 60, pixel_sigma: float = 0.2, seed: int = 3):
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n_frames):
        t = i / FPS
        markers = []
        for marker_id, at in [*((m, (lambda _t, T=T: T)) for m, T in FEATURES.items()), (100, target_at)]:
            px = project_at_rows(camera, camera_at, t, at, 0.5)
            if px is not None:
                markers.append(MarkerDetection(marker_id, px + rng.normal(0, pixel_sigma, px.shape)))
        frames.append(FrameDetections(i, int(round(t * 1e9)), tuple(markers)))
    return tuple(frames)


def _errors_m(result):
    cams = np.array([np.linalg.norm(c.site_t_cam - camera_at(c.stamp_ns * 1e-9)[:3, 3]) for c in result.cameras])
    cars = np.array([np.linalg.norm(s.site_t_target - target_at(s.stamp_ns * 1e-9)[:3, 3])
                     for s in result.targets[0].states])
    return cams, cars


OPTIONS = SmootherOptions(pixel_sigma_px=0.2)


def _solve(frames, initial):
    return smooth(frames, SITE, CAMERA, OPTIONS, initial)


def test_row_time_projection_puts_a_corner_where_its_row_saw_it():
    """The known answer: a corner on row v of a camera moving at 4 m/s, 20 m up, f = 1600 px,
    lies 4 / 20 x 1600 x (v / 1080 x 30 ms) px further back than the frame-time projection
    (the ground flows against the flight, x decreasing)."""
    still = replace(CAMERA, readout_time_s=0.0)
    marker = FEATURES[12]
    t = 0.5
    rolling = project_at_rows(CAMERA, lambda s: _pose(DOWN, [4.0 * s, 0.0, 20.0]), t, lambda _s: marker, 0.5)
    glob = project_at_rows(still, lambda s: _pose(DOWN, [4.0 * s, 0.0, 20.0]), t, lambda _s: marker, 0.5)
    # Undistorted: the shift is 1600 px / 20 m x 4 m/s x delay, in x only (no distortion here).
    flat = replace(CAMERA, dist_coeffs=np.zeros(5))
    rolling = project_at_rows(flat, lambda s: _pose(DOWN, [4.0 * s, 0.0, 20.0]), t, lambda _s: marker, 0.5)
    glob = project_at_rows(replace(flat, readout_time_s=0.0), lambda s: _pose(DOWN, [4.0 * s, 0.0, 20.0]), t,
                           lambda _s: marker, 0.5)
    expected = -1600.0 / 20.0 * 4.0 * glob[:, 1] / 1080 * READOUT_S
    np.testing.assert_allclose(rolling[:, 0] - glob[:, 0], expected, rtol=2e-3)
    np.testing.assert_allclose(rolling[:, 1], glob[:, 1], atol=1e-9)


def test_corners_moved_with_the_true_motion_are_the_global_shutter_corners():
    """Given the true motion, the move takes each rolling-shutter corner to its frame-time
    projection to a small fraction of a pixel (constant twist over 30 ms)."""
    rolling = flight(CAMERA, n_frames=20, pixel_sigma=0.0)
    glob = flight(replace(CAMERA, readout_time_s=0.0), n_frames=20, pixel_sigma=0.0)
    states = []
    for i in range(20):
        T = camera_at(i / FPS)
        states.append(CameraState(i, int(round(i / FPS * 1e9)), T, None, 0, 0.0))
    from skygraph.estimation.rolling_shutter import Motion, target_motion
    from skygraph.estimation.types import TargetState, TargetTrack
    track = TargetTrack("car", 100, tuple(
        TargetState(i, int(round(i / FPS * 1e9)), target_at(i / FPS)[:3, 3],
                    float(np.arctan2(target_at(i / FPS)[1, 0], target_at(i / FPS)[0, 0])), None, True)
        for i in range(20)))
    corners = {i: (T[:3, :3] @ factors.marker_corners_local(0.5).T).T + T[:3, 3] for i, T in FEATURES.items()}
    motion = Motion(camera_motion(states), {s.frame: s.site_T_cam for s in states}, target_motion(track, 100), corners)
    moved = frame_time_corners(rolling, SITE, CAMERA, motion)
    before, after = [], []
    for r, m, g in zip(rolling, moved, glob):
        # A marker at the image's edge may be in one image and not the other.
        seen = g.by_id()
        for dr, dm in zip(r.markers, m.markers):
            if dr.marker_id in seen:
                before.append(np.abs(dr.corners_px - seen[dr.marker_id].corners_px).max())
                after.append(np.abs(dm.corners_px - seen[dr.marker_id].corners_px).max())
    assert max(before) > 3.0  # the rolling shutter moves corners by pixels here
    assert max(after) < 0.05


def test_the_smoother_on_moved_corners_is_as_accurate_as_on_a_global_shutter():
    rolling = flight(CAMERA)
    glob = flight(replace(CAMERA, readout_time_s=0.0))
    unaware = smooth(rolling, SITE, CAMERA, OPTIONS)
    aware = smooth_rolling_shutter(rolling, SITE, CAMERA, _solve)
    reference = smooth(glob, SITE, replace(CAMERA, readout_time_s=0.0), OPTIONS)
    for result in (unaware, aware, reference):
        assert result.ok
    cam_u, car_u = _errors_m(unaware)
    cam_a, car_a = _errors_m(aware)
    cam_g, car_g = _errors_m(reference)
    # Ignored, 30 ms of readout at 4 m/s costs centimetres; modelled, no more than a
    # global shutter's error (within noise).
    assert np.percentile(car_u, 95) > 3 * np.percentile(car_g, 95)
    assert np.percentile(car_a, 95) < 1.3 * np.percentile(car_g, 95) + 0.002
    # The camera, weakly fixed in position at 20 m (a shift trades against a tilt),
    # moves by a few millimetres with hundredths of a pixel in the moved corners.
    assert np.percentile(cam_u, 95) > 4 * np.percentile(cam_g, 95)
    assert np.percentile(cam_a, 95) < 1.6 * np.percentile(cam_g, 95)


def test_refine_readout_finds_the_readout_from_the_flight():
    rolling = flight(CAMERA)
    unknown = replace(CAMERA, readout_time_s=0.0)
    estimate = refine_readout(rolling, SITE, unknown, _solve, prior_s=0.0, prior_sigma_s=0.05)
    assert abs(estimate.readout_time_s - READOUT_S) < 0.1 * READOUT_S
    assert 0 < estimate.sigma_s < 0.01
    assert abs(estimate.readout_time_s - READOUT_S) < 4 * estimate.sigma_s


def test_a_track_measured_at_row_times_is_moved_to_its_frame_times():
    """pnp and the filter correct the target's time: a car braking from 5 m/s at 2 m/s^2,
    measured 5 to 25 ms after each frame, comes back to its frame-time positions."""
    from skygraph.estimation.row_time import frame_time_positions

    t = np.arange(40) / FPS
    at = lambda s: np.c_[5.0 * s - s ** 2, 0.2 * s, np.full_like(s, 1.5)]  # noqa: E731
    delays = np.linspace(0.005, 0.025, 40)
    measured = at(t + delays)
    measured[7] = np.nan  # a frame without the target
    moved = frame_time_positions(t, measured, delays)
    assert np.all(np.isnan(moved[7]))
    ok = np.arange(40) != 7
    assert np.abs(measured[ok] - at(t)[ok]).max() > 0.02
    np.testing.assert_allclose(moved[ok], at(t)[ok], atol=1e-9)


@pytest.mark.slow
def test_track_models_the_readout_camera_yaml_gives_and_refines_it_on_request(tmp_path, capsys):
    """From the CLI: a rolling-shutter render's camera.yaml carries its readout, which
    `track` uses as given; with --refine-readout and the readout left out of camera.yaml
    summary.json reports the estimate with a sigma that covers the truth."""
    from skygraph.cli import main

    flight = tmp_path / "flight"
    assert main(["simulate", "paving", "--out", str(flight), "--follow", "--width", "960", "--frames", "60",
                 "--speed", "4", "--readout", "0.03", "--seed", "2"]) == 0
    assert "readout_time_s" in (flight / "camera.yaml").read_text()
    assert main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site",
                 str(flight / "site.yaml"), "--out", str(tmp_path / "given"), "--no-report"]) == 0
    given = json.loads((tmp_path / "given" / "summary.json").read_text())["solver"]["rolling_shutter"]
    assert given == {"readout_time_s": 0.03, "refined": False}

    unknown = tmp_path / "camera_without_readout.yaml"
    unknown.write_text("".join(line for line in (flight / "camera.yaml").read_text().splitlines(keepends=True)
                               if not line.startswith("readout_time_s")))
    assert main(["track", str(flight / "video.mp4"), "--camera", str(unknown), "--site", str(flight / "site.yaml"),
                 "--out", str(tmp_path / "refined"), "--refine-readout", "--no-report"]) == 0
    refined = json.loads((tmp_path / "refined" / "summary.json").read_text())["solver"]["rolling_shutter"]
    assert refined["refined"] and refined["prior_s"] == 0.0
    assert 0 < refined["readout_sigma_s"] < 0.02  # the flight tells more than the prior
    assert abs(refined["readout_time_s"] - 0.03) < 3 * refined["readout_sigma_s"]

    capsys.readouterr()
    assert main(["track", str(flight / "video.mp4"), "--camera", str(unknown), "--site", str(flight / "site.yaml"),
                 "--out", str(tmp_path / "pnp"), "--method", "pnp", "--refine-readout"]) != 0
    assert capsys.readouterr().err.strip().startswith("skygraph: error: --refine-readout: expected --method smoother")


def test_the_online_smoother_moves_each_new_frames_corners_by_their_image_velocity_since_the_frame_before():
    from skygraph.estimation.online import smooth_online

    rolling = flight(CAMERA)
    glob = flight(replace(CAMERA, readout_time_s=0.0))
    aware = smooth_online(rolling, SITE, CAMERA, OPTIONS)
    unaware = smooth_online(rolling, SITE, replace(CAMERA, readout_time_s=0.0), OPTIONS)
    reference = smooth_online(glob, SITE, replace(CAMERA, readout_time_s=0.0), OPTIONS)
    car_a, car_u, car_g = (_errors_m(r)[1] for r in (aware, unaware, reference))
    assert len(car_a) == len(car_g)  # the first frame waits for the second, and is reported
    assert np.percentile(car_u, 95) > 5 * np.percentile(car_g, 95)
    assert np.percentile(car_a, 95) < 1.3 * np.percentile(car_g, 95) + 0.002


def test_a_flights_markers_are_moved_to_their_frames_times_by_their_image_velocity():
    """The parking smoother's move: each frame's corners by their image velocity to the
    frame before (the first frame's to the frame after)."""
    from skygraph.estimation.rolling_shutter import frame_time_markers

    rolling = flight(CAMERA, n_frames=12, pixel_sigma=0.0)
    glob = flight(replace(CAMERA, readout_time_s=0.0), n_frames=12, pixel_sigma=0.0)
    moved = frame_time_markers(rolling, CAMERA)
    for r, m, g in zip(rolling, moved, glob):
        car_r, car_m, car_g = (f.by_id()[100].corners_px for f in (r, m, g))
        assert np.abs(car_r - car_g).max() > 0.5  # the car sits in the upper rows: a smaller delay
        assert np.abs(car_m - car_g).max() < 0.05
    assert frame_time_markers(glob, replace(CAMERA, readout_time_s=0.0)) == list(glob)
