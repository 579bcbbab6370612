"""Degenerate geometry: too few feature markers, collinear ones, markers a few pixels
wide. track says why it cannot estimate those frames (counts per cause in
summary.json, a warning) and goes on; the smoother's std grows where the geometry is
weak instead of claiming the confidence of the good frames."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from skygraph.frontend.pnp import PnPConfig, estimate_frame
from skygraph.frontend.types import CameraModel, FeatureMarker, FrameDetections, MarkerDetection, Site, Target
from skygraph.paving.run import geometry_warnings, weak_geometry
from skygraph.estimation.types import SmootherAids
from skygraph.paving.solve import SolveOptions, solve
from skygraph.paving.track import Timing, TrackOptions, TrackRun, summary

FPS = 25.0
N_FRAMES = 40
CAMERA = CameraModel(1920, 1080, [[2000.0, 0, 960.0], [0, 2000.0, 540.0], [0, 0, 1]])
DOWN = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
"""A nadir camera's axes in the site frame: x east, y south, z down."""
MARKER_M = 0.5
#: Feature markers on two rows, y = -3 and y = +3 m: either row alone is a line.
FEATURES = {1 + i: np.array([x, y, 0.0]) for i, (x, y) in enumerate(
    [(x, y) for y in (-3.0, 3.0) for x in (-7.5, -2.5, 2.5, 7.5)])}
ROW = [i for i, p in FEATURES.items() if p[1] > 0]
TOO_FEW = range(12, 20)
"""Frames in which only two feature markers are seen."""
COLLINEAR = range(24, 32)
"""Frames in which only the four markers of one row are seen."""


def _corners(site_T_cam: np.ndarray, centre: np.ndarray) -> np.ndarray:
    half = MARKER_M / 2
    local = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    cam_T_site = np.linalg.inv(site_T_cam)
    rvec, _ = cv2.Rodrigues(cam_T_site[:3, :3])
    pixels, _ = cv2.projectPoints(local + centre, rvec, cam_T_site[:3, 3], CAMERA.camera_matrix, CAMERA.dist_coeffs)
    return pixels.reshape(4, 2)


def _flight(rng, seen=lambda frame: FEATURES):
    """Detections of a drone hovering 20 m over the markers (drifting slowly) while a
    roller drives past; `seen(frame)` says which feature markers the frame shows."""
    site = Site("DICT_6X6_250", MARKER_M, tuple(FeatureMarker(i, p, 0.01) for i, p in FEATURES.items()),
                (Target("roller1", 0, marker_height_m=1.1, marker_size_m=MARKER_M, kind="roller"),))
    frames = []
    for k in range(N_FRAMES):
        t = k / FPS
        site_T_cam = np.eye(4)
        site_T_cam[:3, :3], site_T_cam[:3, 3] = DOWN, [0.3 * np.sin(0.5 * t), 0.2 * t, 20.0]
        roller = np.array([-4.0 + 1.5 * t, 0.5, 1.1])
        markers = [MarkerDetection(i, _corners(site_T_cam, p) + rng.normal(0, 0.3, (4, 2)))
                   for i, p in FEATURES.items() if i in seen(k)]
        markers.append(MarkerDetection(0, _corners(site_T_cam, roller) + rng.normal(0, 0.3, (4, 2))))
        frames.append(FrameDetections(k, round(t * 1e9), tuple(markers)))
    return site, tuple(frames)


def _weak_views(frame: int):
    if frame in TOO_FEW:
        return {ROW[0], ROW[1]}
    if frame in COLLINEAR:
        return set(ROW)
    return set(FEATURES)


def _run(site, frames, method: str):
    estimates = tuple(estimate_frame(d, CAMERA, site, PnPConfig()) for d in frames)
    run = TrackRun(frames, estimates, tuple(() for _ in frames), FPS, Timing(0.0, 0.0))
    solution = solve(method, frames, estimates, CAMERA, site, SolveOptions(), SmootherAids())
    return run, solution


@pytest.fixture(scope="module")
def weak_flight():
    return _flight(np.random.default_rng(7), _weak_views)


def test_pnp_names_the_cause_of_every_frame_it_cannot_estimate_and_goes_on(weak_flight):
    site, frames = weak_flight
    run, solution = _run(site, frames, "pnp")
    geometry = weak_geometry(run, solution, site)
    assert geometry["frames_without_camera_by_cause"] == {"too_few_markers": len(TOO_FEW),
                                                          "degenerate": len(COLLINEAR)}
    record = summary(run, solution, site, TrackOptions(), {"pass1": Timing(0.0, 0.0)})
    assert record["missing"]["camera"] == {
        "2 feature markers in view, need 4": len(TOO_FEW),
        "degenerate geometry: the 4 feature markers in view are (nearly) collinear": len(COLLINEAR)}
    with_camera = [f.frame for f in solution.frames if f.camera is not None]
    assert with_camera == [k for k in range(N_FRAMES) if k not in TOO_FEW and k not in COLLINEAR]
    (line,) = geometry_warnings(geometry, run.frames_read, site)
    assert line == (f"no camera estimate in {len(TOO_FEW) + len(COLLINEAR)} of {N_FRAMES} frames: 8 with too few "
                    "feature markers in view, 8 with feature markers in view (nearly) collinear")


def test_the_smoother_std_grows_where_the_geometry_is_weak(weak_flight):
    site, frames = weak_flight
    _, weak = _run(site, frames, "smoother")
    _, good = _run(*_flight(np.random.default_rng(7)), "smoother")
    assert weak.method == "smoother" and good.method == "smoother"

    def horizontal_std(solution, selected):
        return np.array([np.hypot(*solution.frames[k].targets[0].std_m[:2]) for k in selected])

    strong = [k for k in range(N_FRAMES) if k not in TOO_FEW and k not in COLLINEAR and 4 <= k < N_FRAMES - 4]
    # Measured: 1.7x (two markers) and 1.3x (one row: its markers' own corners still
    # span half a metre across the line) the good frames' std, with errors of 0.3-0.4 sigma.
    for weak_frames, factor in ((TOO_FEW, 1.5), (COLLINEAR, 1.2)):
        middle = list(weak_frames)[2:-2]  # away from the good frames' support either side
        # Weaker than the good frames of the same flight, and than the same frames seen whole.
        assert horizontal_std(weak, middle).min() > factor * np.median(horizontal_std(weak, strong))
        assert np.all(horizontal_std(weak, middle) > factor * horizontal_std(good, middle))
        # And the larger std is still honest: the errors stay within it.
        for k in middle:
            target = weak.frames[k].targets[0]
            error = target.site_t_target - [-4.0 + 1.5 * k / FPS, 0.5, 1.1]
            assert np.all(np.abs(error) < 3 * target.std_m), (k, error, target.std_m)


@pytest.mark.slow
def test_markers_a_few_pixels_wide_are_named_as_the_cause(tmp_path):
    flight = tmp_path / "high"
    done = subprocess.run([sys.executable, "-m", "skygraph", "simulate", "paving", "--out", str(flight),
                           "--frames", "3", "--width", "640", "--altitude", "60"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "skygraph", "track", str(flight / "video.mp4"), "--camera",
                           str(flight / "camera.yaml"), "--site", str(flight / "site.yaml"), "--out", str(out),
                           "--no-report"], capture_output=True, text=True)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    warnings = [line for line in done.stderr.splitlines() if line.startswith("skygraph: warning: ")]
    assert any("no camera estimate in 3 of 3 frames: 3 with too few feature markers in view" in w for w in warnings)
    assert any("no marker detected in any of the 3 frames: markers too small in the image (drone too high?)" in w
               for w in warnings)
    geometry = json.loads((out / "summary.json").read_text())["geometry"]
    assert geometry == {"frames_without_camera_by_cause": {"too_few_markers": 3}, "frames_without_any_marker": 3,
                        "feature_marker_side_px_median": None}


def test_small_but_detected_markers_are_warned_about():
    site, _ = _flight(np.random.default_rng(1))
    geometry = {"frames_without_camera_by_cause": {}, "frames_without_any_marker": 0,
                "feature_marker_side_px_median": 8.4}
    assert geometry_warnings(geometry, 10, site) == [
        "feature markers are 8.4 px wide (median): corners that small are noisy; fly lower or use larger markers "
        "(at least 12 px)"]
