"""The online smoother (skygraph.estimation.online) against the batch smoother and the truth,
on tests/test_smoother.py's synthetic flights (cv2.projectPoints, seeded noise)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from skygraph.estimation import incremental
from skygraph.estimation.online import OnlineSmoother, smooth_online
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import (CONVERGED, FAILED, NO_DATA, GpsFixes, SmootherAids, SmootherOptions,
                                       SmootherResult)
from tests.test_graph_aids import ground_observation
from tests.test_smoother import CAMERA, DOWN, _pose, _rot, _without_target, make_flight

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = SmootherOptions(pixel_sigma_px=0.3)
DROPOUT = (100, 129)
"""Frames without the target's marker (one second)."""
BLACKOUT = (200, 203)
"""Frames without any detection (no camera there, in either smoother)."""


def _errors_m(result, flight):
    cameras = np.array([np.linalg.norm(c.site_t_cam - flight.site_T_cam[c.frame][:3, 3]) for c in result.cameras])
    states = result.target("roller1").states
    observed = np.array([np.linalg.norm(s.site_t_target[:2] - flight.target_path[s.frame][:2]) for s in states if s.observed])
    return cameras, observed


@pytest.fixture(scope="module")
def paired():
    """A 300-frame flight with 5 cm survey errors, a target dropout and a blackout,
    solved by both smoothers."""
    flight = make_flight(np.random.default_rng(3), 300, pixel_sigma=0.3, survey_sigma=0.05, target_speed=0.3)
    frames = _without_target(flight.frames, *DROPOUT)
    frames = tuple(replace(f, markers=()) if BLACKOUT[0] <= f.frame <= BLACKOUT[1] else f for f in frames)
    return flight, smooth(frames, flight.site, CAMERA, OPTIONS), smooth_online(frames, flight.site, CAMERA, OPTIONS)


@pytest.mark.slow
def test_online_result_has_the_batch_structure(paired):
    _, batch, online_result = paired
    assert isinstance(online_result, SmootherResult)
    assert online_result.status == CONVERGED == batch.status, online_result.reason
    assert [c.frame for c in online_result.cameras] == [c.frame for c in batch.cameras]
    assert not any(BLACKOUT[0] <= c.frame <= BLACKOUT[1] for c in online_result.cameras)
    assert [t.name for t in online_result.targets] == [t.name for t in batch.targets]
    online_track, batch_track = online_result.target("roller1"), batch.target("roller1")
    assert online_track.frames == batch_track.frames == tuple(range(300))
    assert [s.observed for s in online_track.states] == [s.observed for s in batch_track.states]
    assert [f.marker_id for f in online_result.features] == [f.marker_id for f in batch.features]
    assert online_result.corners == batch.corners
    assert [f for f, _ in online_result.frame_latency_s] == list(range(300))
    assert all(0 < seconds < 1.0 for _, seconds in online_result.frame_latency_s)


@pytest.mark.slow
def test_online_errors_are_within_one_and_a_half_times_the_batch_p95(paired):
    """Causal estimates know less than the whole flight: the issue allows 1.5x the
    batch smoother's 95th percentile (cameras, and the target where it is seen)."""
    flight, batch, online_result = paired
    batch_cameras, batch_target = _errors_m(batch, flight)
    online_cameras, online_target = _errors_m(online_result, flight)
    assert np.percentile(online_cameras, 95) <= 1.5 * np.percentile(batch_cameras, 95)
    assert np.percentile(online_target, 95) <= 1.5 * np.percentile(batch_target, 95)
    assert np.percentile(online_target, 95) < 0.03


@pytest.mark.slow
def test_feature_markers_keep_learning_the_survey_errors(paired):
    """The markers are never marginalised: at the end they beat the 5 cm survey as
    the batch solution does, and their std has shrunk below the survey's."""
    flight, batch, online_result = paired
    truth = {m: T[:3, 3] for m, T in flight.true_markers.items()}
    survey = np.array([m.site_t_marker - truth[m.marker_id] for m in flight.site.feature_markers])
    online_errors = np.array([f.site_t_marker - truth[f.marker_id] for f in online_result.features])
    batch_errors = np.array([f.site_t_marker - truth[f.marker_id] for f in batch.features])
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert rms(online_errors) < 0.7 * rms(survey)
    assert rms(online_errors) < 1.3 * rms(batch_errors)
    assert all(np.all(f.std_m[:2] < 0.05) for f in online_result.features)


@pytest.mark.slow
def test_dropout_is_bridged_by_the_motion_model_with_the_std_growing(paired):
    flight, _, online_result = paired
    states = {s.frame: s for s in online_result.target("roller1").states}
    first, last = DROPOUT
    horizontal = np.array([np.hypot(*states[f].std_m[:2]) for f in range(first - 1, last + 2)])
    # Causal: the std grows through the whole gap, and falls at the first sighting after it.
    assert np.all(np.diff(horizontal[:-1]) > 0)
    assert horizontal[-1] < 0.2 * horizontal[-2]
    seen_std = np.median([np.hypot(*s.std_m[:2]) for s in states.values() if s.observed])
    assert horizontal[-2] > 5 * seen_std
    for f in range(first, last + 1):
        error = np.linalg.norm(states[f].site_t_target[:2] - flight.target_path[f][:2])
        assert error < 3 * np.hypot(*states[f].std_m[:2])
    # The blackout: no camera, the target still carried (and observed right after).
    assert not any(states[f].observed for f in range(BLACKOUT[0], BLACKOUT[1] + 1))
    assert states[BLACKOUT[1] + 1].observed


@pytest.mark.slow
def test_per_frame_std_is_honest():
    """Over a few flights, about 68 % of the per-frame normalised errors (cameras,
    the target) and of the final markers' lie within one reported sigma."""
    normalised = []
    for seed in range(8):
        flight = make_flight(np.random.default_rng(seed), 40, pixel_sigma=0.3, survey_sigma=0.05)
        result = smooth_online(flight.frames, flight.site, CAMERA, OPTIONS)
        assert result.status == CONVERGED, result.reason
        for camera in result.cameras[::4]:
            error = camera.site_t_cam - flight.site_T_cam[camera.frame][:3, 3]
            normalised.extend(error / np.sqrt(np.diag(camera.cov_site_t_cam)))
        for state in result.target("roller1").states[::4]:
            normalised.extend((state.site_t_target - flight.target_path[state.frame])[:2] / state.std_m[:2])
        for feature in result.features:
            normalised.extend((feature.site_t_marker - flight.true_markers[feature.marker_id][:3, 3]) / feature.std_m)
    normalised = np.abs(np.array(normalised))
    assert 0.55 < np.mean(normalised < 1) < 0.80
    assert np.mean(normalised < 2) > 0.88


@pytest.mark.slow
def test_estimates_do_not_depend_on_the_lag():
    """Relinearisation is off in fixed-lag mode, so marginalising is exact: the lag
    changes the cost, not the answer. Full-history iSAM2 (relinearising) agrees
    to centimetres."""
    flight = make_flight(np.random.default_rng(4), 60, pixel_sigma=0.3, survey_sigma=0.05)
    short = smooth_online(flight.frames, flight.site, CAMERA, OPTIONS, lag_s=0.05)
    long = smooth_online(flight.frames, flight.site, CAMERA, OPTIONS, lag_s=1.5)
    full = smooth_online(flight.frames, flight.site, CAMERA, OPTIONS, lag_s=None)
    assert short.lag_s == 0.05 and full.lag_s is None and full.status == CONVERGED
    for a, b, c in zip(short.cameras, long.cameras, full.cameras):
        np.testing.assert_allclose(a.site_T_cam, b.site_T_cam, atol=1e-8)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-6, atol=1e-12)
        assert np.linalg.norm(a.site_t_cam - c.site_t_cam) < 0.03
    for a, b in zip(short.target("roller1").states, long.target("roller1").states):
        np.testing.assert_allclose(a.site_t_target, b.site_t_target, atol=1e-8)


def test_given_start_poses_are_refined_not_trusted():
    """PnP-like starts 5 cm off: the resection moves each camera to where the
    known markers put it, so the result matches the unseeded run."""
    flight = make_flight(np.random.default_rng(6), 40, pixel_sigma=0.3, survey_sigma=0.05)
    rng = np.random.default_rng(60)
    given = {}
    for frame, site_T_cam in flight.site_T_cam.items():
        offset = np.eye(4)
        offset[:3, 3] = rng.normal(0, 0.05, 3)
        given[frame] = site_T_cam @ offset
    seeded = smooth_online(flight.frames, flight.site, CAMERA, OPTIONS, initial_site_T_cam=given)
    plain = smooth_online(flight.frames, flight.site, CAMERA, OPTIONS)
    assert seeded.status == CONVERGED, seeded.reason
    for a, b in zip(seeded.cameras[1:], plain.cameras[1:]):
        assert np.linalg.norm(a.site_t_cam - b.site_t_cam) < 2e-3


def test_frames_before_the_first_feature_marker_wait_for_it(rng):
    """The first five frames show only the target: nothing places the camera yet.
    They are released with frame 5, in the batch smoother's structure."""
    flight = make_flight(rng, 20, pixel_sigma=0.3)
    frames = tuple(replace(f, markers=tuple(m for m in f.markers if m.marker_id == 100)) if f.frame < 5 else f
                   for f in flight.frames)
    smoother = OnlineSmoother(flight.site, CAMERA, OPTIONS)
    released = [smoother.add(f) for f in frames]
    assert released[:5] == [()] * 5
    assert [e.frame for e in released[5]] == [0, 1, 2, 3, 4, 5]
    assert all(len(r) == 1 for r in released[6:])
    result = smoother.result()
    batch = smooth(frames, flight.site, CAMERA, OPTIONS)
    assert result.status == CONVERGED, result.reason
    assert [c.frame for c in result.cameras] == [c.frame for c in batch.cameras] == list(range(20))
    assert result.target("roller1").frames == batch.target("roller1").frames
    cameras, target = _errors_m(result, flight)
    assert np.max(cameras[5:]) < 0.15 and np.max(target[5:]) < 0.03
    # Only the random walk ties the first five cameras (and so the target) to frame 5:
    # loose, and said so.
    for camera in result.cameras[:5]:
        error = camera.site_t_cam - flight.site_T_cam[camera.frame][:3, 3]
        assert np.all(np.abs(error) < 3 * np.sqrt(np.diag(camera.cov_site_t_cam)))
    for state in result.target("roller1").states[:5]:
        assert np.all(np.abs(state.site_t_target - flight.target_path[state.frame])[:2] < 3 * state.std_m[:2])


def test_no_feature_marker_is_no_data(rng):
    flight = make_flight(rng, 5, pixel_sigma=0.3)
    only_target = tuple(replace(f, markers=tuple(m for m in f.markers if m.marker_id == 100)) for f in flight.frames)
    result = smooth_online(only_target, flight.site, CAMERA)
    assert result.status == NO_DATA and "feature marker" in result.reason
    assert smooth_online((), flight.site, CAMERA).status == NO_DATA


def test_gps_fixes_are_refused_not_ignored(rng):
    """The online smoother has no GPS factors: fixes given to it are an error, not dropped unseen."""
    flight = make_flight(rng, 3, pixel_sigma=0.3)
    fixes = GpsFixes([0, 1], [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], [[1.0, 1.0, 1.0]] * 2)
    with pytest.raises(ValueError, match="GPS"):
        smooth_online(flight.frames, flight.site, CAMERA, aids=SmootherAids(camera_gps=fixes))


def test_frames_out_of_order_are_rejected(rng):
    flight = make_flight(rng, 3, pixel_sigma=0.3)
    smoother = OnlineSmoother(flight.site, CAMERA)
    smoother.add(flight.frames[1])
    with pytest.raises(ValueError, match="increasing frame"):
        smoother.add(flight.frames[0])
    with pytest.raises(ValueError, match="stamp_ns"):
        smoother.add(replace(flight.frames[2], stamp_ns=flight.frames[1].stamp_ns))
    with pytest.raises(ValueError, match="twice"):
        smooth_online((flight.frames[0], flight.frames[0]), flight.site, CAMERA)
    with pytest.raises(ValueError, match="lag_s"):
        OnlineSmoother(flight.site, CAMERA, lag_s=0.0)


def test_a_failed_update_is_reported_and_earlier_frames_kept(rng, monkeypatch):
    flight = make_flight(rng, 12, pixel_sigma=0.3)
    update = incremental.IncrementalSolver.update
    calls = []

    def failing(self, graph, values, stamps_s):
        calls.append(1)
        if len(calls) == 8:
            raise RuntimeError("Indeterminate linear system detected while working near variable\n42 (Symbol: x7).")
        return update(self, graph, values, stamps_s)

    monkeypatch.setattr(incremental.IncrementalSolver, "update", failing)
    result = smooth_online(flight.frames, flight.site, CAMERA, OPTIONS)
    assert result.status != CONVERGED and not result.ok
    assert "frame 7" in result.reason and "Symbol: x7" in result.reason
    assert [c.frame for c in result.cameras] == list(range(7))


def test_median_residual_check_fails_a_wrong_camera_model(rng):
    """Focal length 10 % off: no pose fits the corners, as the batch smoother reports too."""
    flight = make_flight(rng, 10, pixel_sigma=0.3)
    K = CAMERA.camera_matrix.copy()
    K[0, 0] *= 1.1
    wrong = replace(CAMERA, camera_matrix=K)
    result = smooth_online(flight.frames, flight.site, wrong, OPTIONS)
    assert result.status == FAILED and "median corner residual" in result.reason


@pytest.mark.slow
def test_bench_quick_mode_writes_its_report(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_online.py"), "--quick", "--out", str(out)],
                   check=True, capture_output=True, timeout=120)
    report = json.loads(out.read_text())
    run = report["fixed_lag"]
    assert run["status"] == CONVERGED and run["frames"] == 300
    assert set(run["latency_ms"]) >= {"p50", "p95", "max", "first_tenth_mean", "last_tenth_mean", "last_over_first"}
    assert run["latency_ms"]["p50"] <= run["latency_ms"]["p95"] <= run["latency_ms"]["max"]
    assert run["wall_s"] > 0 and run["cpu_s"] > 0
    assert report["full_history_isam2"]["lag_s"] is None


# --------------------------------------------------------------------------------------
# Ground homographies


FOLLOW_BLIND = (15, 44)
"""Frames in which the follow drone sees no feature marker, only the roller."""
FOLLOW_PAIRS = 20
"""Point pairs per homography."""


def _follow_drone(t_s: float) -> np.ndarray:
    """18 m over the roller's start, following it east at 1.5 m/s, a little tilt and yaw wander."""
    R = _rot("z", 0.05 * np.sin(0.7 * t_s)) @ DOWN @ _rot("x", 0.03 * np.sin(0.9 * t_s)) @ _rot("y", 0.02)
    return _pose(R, [-3.0 + 1.5 * t_s, 1.0 + 0.2 * np.sin(0.5 * t_s), 18.0])


def _pairing_chain(rng, flight, first: int, last: int, interval: int = 10):
    """Homographies as skygraph.paving.aids.GroundPairing makes them for a stretch first..last:
    each frame (and the one after the stretch) paired to the current keyframe,
    the frame before the stretch at first, a new keyframe every `interval` frames."""
    out, key = [], first - 1
    for b in range(first, last + 2):
        out.append(ground_observation(rng, flight, key, b, n=FOLLOW_PAIRS))
        if b - key >= interval:
            key = b
    return out


@pytest.fixture(scope="module")
def follow():
    """60 frames of a follow flight with 3 cm survey errors; frames 15..44 lose every
    feature marker; the chain of homographies over them; the online smoother with
    and without it."""
    rng = np.random.default_rng(11)
    flight = make_flight(rng, 60, pixel_sigma=0.3, survey_sigma=0.03, camera_path=_follow_drone)
    first, last = FOLLOW_BLIND
    frames = tuple(replace(f, markers=tuple(m for m in f.markers if not (
        first <= f.frame <= last and m.marker_id != 100))) for f in flight.frames)
    homographies = _pairing_chain(rng, flight, first, last)
    options = replace(OPTIONS, ground_pixel_sigma_px=0.5)
    aided = smooth_online(frames, flight.site, CAMERA, options, aids=SmootherAids(homographies=homographies))
    alone = smooth_online(frames, flight.site, CAMERA, options)
    return flight, frames, homographies, aided, alone


def _stretch_errors_m(result, flight):
    cameras = result.camera_by_frame()
    states = {s.frame: s for s in result.target("roller1").states}
    blind = range(FOLLOW_BLIND[0], FOLLOW_BLIND[1] + 1)
    camera = np.array([np.linalg.norm(cameras[f].site_t_cam - flight.site_T_cam[f][:3, 3]) for f in blind])
    target = np.array([np.hypot(*(states[f].site_t_target - flight.target_path[f])[:2]) for f in blind])
    return camera, target


@pytest.mark.slow
def test_homographies_carry_the_online_camera_where_the_feature_markers_are_lost(follow):
    """A keyframe up to 10 frames back (far outside the 0.1 s lag) still anchors
    each homography: through the blind stretch the online camera stays within
    15 cm (without them only the roller's marker and the random walk hold it:
    decimetres), and the roller within 2.5 cm."""
    flight, _, homographies, aided, alone = follow
    assert aided.status == CONVERGED, aided.reason
    assert aided.homographies_unused == 0
    assert aided.ground_pairs == FOLLOW_PAIRS * len(homographies) and aided.ground_outlier_pairs == 0
    camera, target = _stretch_errors_m(aided, flight)
    alone_camera, alone_target = _stretch_errors_m(alone, flight)
    assert np.max(camera) < 0.15 and np.max(target) < 0.025
    assert np.percentile(alone_camera, 95) > 5 * np.percentile(camera, 95)
    assert np.percentile(alone_target, 95) > 1.5 * np.percentile(target, 95)


@pytest.mark.slow
def test_online_with_homographies_stays_within_one_and_a_half_times_the_batch(follow):
    flight, frames, homographies, aided, _ = follow
    batch = smooth(frames, flight.site, CAMERA, replace(OPTIONS, ground_pixel_sigma_px=0.5),
                   aids=SmootherAids(homographies=homographies))
    _, online_target = _stretch_errors_m(aided, flight)
    _, batch_target = _stretch_errors_m(batch, flight)
    assert np.percentile(online_target, 95) <= 1.5 * np.percentile(batch_target, 95)


@pytest.mark.slow
def test_stated_std_covers_the_error_through_the_stretch(follow):
    flight, _, _, aided, _ = follow
    cameras = aided.camera_by_frame()
    states = {s.frame: s for s in aided.target("roller1").states}
    for f in range(FOLLOW_BLIND[0], FOLLOW_BLIND[1] + 1):
        error = cameras[f].site_t_cam - flight.site_T_cam[f][:3, 3]
        assert np.all(np.abs(error) < 3.5 * np.sqrt(np.diag(cameras[f].cov_site_t_cam)))
        assert np.all(np.abs(states[f].site_t_target - flight.target_path[f])[:2] < 3.5 * states[f].std_m[:2])


def test_a_homography_from_a_frame_without_a_camera_is_left_out_and_counted(rng):
    """Frame 5 shows nothing, so it has no camera: its homography to frame 6 cannot
    be used; frame 6's markers still place it."""
    flight = make_flight(rng, 10, pixel_sigma=0.3)
    frames = tuple(replace(f, markers=()) if f.frame == 5 else f for f in flight.frames)
    result = smooth_online(frames, flight.site, CAMERA, OPTIONS,
                           aids=SmootherAids(homographies=[ground_observation(rng, flight, 5, 6),
                                                           ground_observation(rng, flight, 6, 7)]))
    assert result.status == CONVERGED, result.reason
    assert result.homographies_unused == 1 and result.ground_pairs == 30
    assert 5 not in result.camera_by_frame() and 6 in result.camera_by_frame()


def test_homographies_must_end_at_the_frame_they_are_given_with(rng):
    flight = make_flight(rng, 4, pixel_sigma=0.3)
    smoother = OnlineSmoother(flight.site, CAMERA, OPTIONS)
    smoother.add(flight.frames[0])
    with pytest.raises(ValueError, match="homographies: expected frame_b 1"):
        smoother.add(flight.frames[1], homographies=[ground_observation(rng, flight, 0, 2)])
    with pytest.raises(ValueError, match="homographies: expected frames among those given"):
        smooth_online(flight.frames[:2], flight.site, CAMERA,
                      aids=SmootherAids(homographies=[ground_observation(rng, flight, 1, 3)]))
