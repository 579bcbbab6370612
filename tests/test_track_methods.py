"""`skygraph track --method {pnp,filter,smoother}` on a small rendered paving flight: one
pass over the video, one solve step, and the same outputs and run.mcap from each method.

The flight (640 px wide, 12 m up: at 20 m the roller's marker is too small to decode at
this width) has 5 cm survey noise on the feature markers, so every method's error is
dominated by one offset common to all frames (about sigma / sqrt(markers in view), 3 cm
here) that filtering on the frames' own positions cannot remove (the filter's survey states
learn only what changes of the marker set show); what filtering does reduce is the jitter.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import skygraph.datasets.video
from skygraph.datasets.video import iter_frames, probe_video
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.pnp import estimate_frame
from skygraph.frontend.types import FrameDetections
from skygraph.cli import main
from skygraph.config import load_camera, load_site
from skygraph.outputs import read_csv, read_target_csv
from skygraph.logs.replay import export_csvs, iter_decoded, read_info
from skygraph.paving.solve import solve
from skygraph.paving.track import TrackOptions, track_frames

pytestmark = pytest.mark.slow

FRAMES = 20
FPS = 25.0
METHOD_ARGS = {
    "pnp": ["--method", "pnp"],
    "filter": ["--method", "filter"],
    "filter_rts": ["--method", "filter", "--rts"],
    "smoother": ["--method", "smoother"],
    "smoother_online": ["--method", "smoother", "--online"],
}
OUTPUTS = ("camera.csv", "roller1.csv", "roller1.tum")
GAP = range(12, 16)  # frames whose roller detections a test removes (0.16 s at 25 fps; PnP has frame 7 no camera)


@pytest.fixture(scope="module")
def flight(hover_flight) -> Path:
    """tests/conftest.py's hover flight: FRAMES frames, 640 px, 12 m up, seed 3."""
    return hover_flight


def _track(flight: Path, out: Path, *extra: str) -> int:
    return main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                 "--site", str(flight / "site.yaml"), "--out", str(out), *extra])


@pytest.fixture(scope="module")
def tracked(flight, tmp_path_factory):
    """method key -> output directory of `skygraph track` with METHOD_ARGS[key] (run once each)."""
    root = tmp_path_factory.mktemp("tracked")
    done: dict[str, Path] = {}

    def get(key: str) -> Path:
        if key not in done:
            assert _track(flight, root / key, *METHOD_ARGS[key]) == 0
            done[key] = root / key
        return done[key]

    return get


@pytest.fixture(scope="module")
def pass1(flight):
    """(detections, PnP estimates, camera, site) of the flight, from pass 1 through the API."""
    camera, site = load_camera(flight / "camera.yaml"), load_site(flight / "site.yaml")
    detector = MarkerDetector(DetectorConfig(site.dictionary, {}, "auto", flight))
    run = track_frames(iter_frames(flight / "video.mp4"), detector, camera, site, TrackOptions(),
                       probe_video(flight / "video.mp4").fps)
    assert run.frames_read == FRAMES and not run.partial
    return run.detections, run.estimates, camera, site


def _truth(flight: Path) -> dict[int, np.ndarray]:
    table = read_target_csv(flight / "truth" / "roller1.csv")
    return {int(f): np.array([x, y, z]) for f, x, y, z in zip(table["frame"], table["x"], table["y"], table["z"])}


def _errors_xy(flight: Path, out: Path) -> np.ndarray:
    """(n, 2) horizontal errors of roller1.csv against the truth, metres."""
    truth = _truth(flight)
    estimate = read_csv(out / "roller1.csv", ["frame", "x", "y"])
    return np.array([[x - truth[int(f)][0], y - truth[int(f)][1]]
                     for f, x, y in zip(estimate["frame"], estimate["x"], estimate["y"])])


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))


def _jitter(errors: np.ndarray) -> float:
    """RMS of the error's change from one row to the next: the white part. (The
    filter's offset is no longer PnP's: it moves as the survey states learn.)"""
    return _rms(np.diff(errors, axis=0))


def test_filter_states_its_sigma_and_is_as_accurate_as_pnp(flight, tracked):
    pnp, filtered = _errors_xy(flight, tracked("pnp")), _errors_xy(flight, tracked("filter"))
    with (tracked("filter") / "roller1.csv").open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["t", "frame", "x", "y", "z", "std_x", "std_y", "std_z"]
    std = np.array([[float(v) for v in row[5:]] for row in rows[1:]])
    assert std.shape == (len(filtered), 3) and np.all(np.isfinite(std)) and np.all(std > 0)
    assert np.allclose(std[:, 2], 0.01)  # the marker height's 1-sigma, SolveOptions.marker_height_sigma_m
    # The std carries the survey offset (sigma / sqrt(markers), a few cm), so it contains the error.
    assert np.all(np.abs(filtered) < 3 * std[:, :2])
    assert len(filtered) >= len(pnp)  # the frame without a camera is bridged
    assert _rms(filtered) < _rms(pnp) + 0.005
    # No noisier than PnP, within 20 %: the jitter here is 19 steps of about 1 mm, mostly
    # the video encoder's rounding, and so is the ratio of the two. Measured filter / pnp
    # on this flight: 0.76-1.01 over x264 CRF 14-28, presets ultrafast to slow and OpenCV's
    # mp4v (1.12 at most over seeds 0-7). A filter 20 % noisier than its input fails.
    assert _jitter(filtered) < 1.2 * _jitter(pnp)


def test_rts_smooths_the_filter(flight, tracked):
    filtered, smoothed = _errors_xy(flight, tracked("filter")), _errors_xy(flight, tracked("filter_rts"))
    assert len(smoothed) == len(filtered)
    assert _jitter(smoothed) <= _jitter(filtered)
    assert _rms(smoothed) < _rms(filtered) + 0.002  # the common offset is the same for both
    std = read_csv(tracked("filter_rts") / "roller1.csv", ["std_x"])["std_x"]
    assert np.all(np.isfinite(std)) and np.all(std > 0)
    assert np.mean(std) <= np.mean(read_csv(tracked("filter") / "roller1.csv", ["std_x"])["std_x"])


def test_smoother_estimates_every_frame_with_a_sigma(flight, tracked):
    errors = _errors_xy(flight, tracked("smoother"))
    estimate = read_csv(tracked("smoother") / "roller1.csv", ["frame", "std_x", "std_y", "std_z"])
    assert estimate["frame"].astype(int).tolist() == list(range(FRAMES))
    stds = np.column_stack([estimate[c] for c in ("std_x", "std_y", "std_z")])
    assert np.all(np.isfinite(stds)) and np.all(stds > 0)
    assert np.all(np.abs(errors) < 3 * stds[:, :2])
    assert _rms(errors) < 0.06
    summary = json.loads((tracked("smoother") / "summary.json").read_text())
    assert summary["estimates_from"] == "smoother" and summary["solver"]["status"] == "converged"


def test_smoother_writes_the_feature_markers_it_learnt_and_evaluate_scores_them_against_the_survey(flight, tracked):
    features = read_csv(tracked("smoother") / "features.csv", ["marker_id", "x", "y", "std_x", "survey_x", "frames_seen"])
    site = load_site(flight / "site.yaml")
    surveyed = {m.marker_id: m.site_t_marker for m in site.feature_markers}
    assert set(features["marker_id"].astype(int)) <= set(surveyed) and len(features) >= 4
    for row, marker_id in enumerate(features["marker_id"].astype(int)):
        assert features["survey_x"][row] == pytest.approx(surveyed[marker_id][0], abs=1e-6)
        assert 0 < features["std_x"][row] < 0.05  # the survey's 5 cm sigma, tightened by the flight
    assert main(["evaluate", "--estimate", str(tracked("smoother")), "--truth", str(flight)]) == 0
    metrics = json.loads((tracked("smoother") / "metrics.json").read_text())["features"]
    assert metrics["markers"] == len(features)
    # What the flight teaches is the markers' layout: each marker's error shrinks
    # towards the offset common to all of them, which no camera can see.
    assert metrics["estimate_rms_m"] < metrics["survey_rms_m"]
    assert "features" not in json.loads((tracked("smoother") / "metrics.json").read_text())["targets"]
    assert not (tracked("pnp") / "features.csv").exists()


def test_refine_intrinsics_reports_the_refined_camera_and_needs_the_smoother(flight, tmp_path, capsys):
    assert _track(flight, tmp_path / "k", "--method", "smoother", "--refine-intrinsics", "--no-report") == 0
    refined = json.loads((tmp_path / "k" / "summary.json").read_text())["solver"]["intrinsics"]
    given = load_camera(flight / "camera.yaml")
    assert set(refined) >= {"fx", "cx", "k1"}
    assert refined["fx"] == pytest.approx(given.fx, rel=0.02)  # a prior-held refinement, not a free fit
    assert _track(flight, tmp_path / "p", "--method", "pnp", "--refine-intrinsics") == 2
    assert "--refine-intrinsics: expected --method smoother" in capsys.readouterr().err


def test_online_smoother_reports_causal_estimates_with_a_sigma_and_its_latency(flight, tracked):
    out = tracked("smoother_online")
    errors = _errors_xy(flight, out)
    estimate = read_csv(out / "roller1.csv", ["frame", "std_x", "std_y"])
    assert estimate["frame"].astype(int).tolist() == list(range(FRAMES))
    stds = np.column_stack([estimate["std_x"], estimate["std_y"]])
    assert np.all(np.isfinite(stds)) and np.all(stds > 0)
    assert np.all(np.abs(errors) < 4 * stds)
    # Causal estimates use only the past: no better than the batch smoother's, and not far off.
    assert _rms(errors) < 1.5 * _rms(_errors_xy(flight, tracked("smoother"))) + 0.01
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"]["online_latency_ms"]["p95"] > 0


def test_online_needs_the_smoother(flight, tmp_path, capsys):
    assert _track(flight, tmp_path / "x", "--method", "filter", "--online") == 2
    assert "--online: expected --method smoother" in capsys.readouterr().err


def test_summary_counts_the_methods_estimates_and_times_each_stage(tracked):
    pnp = json.loads((tracked("pnp") / "summary.json").read_text())
    filtered = json.loads((tracked("filter") / "summary.json").read_text())
    assert filtered["method"] == "filter" and filtered["rts"] is False and filtered["estimates_from"] == "filter"
    assert filtered["pnp"] == pnp["pnp"]  # one pass 1, whatever the method
    n = filtered["frames_with_estimate"]["roller1"]
    assert n >= pnp["frames_with_estimate"]["roller1"] == pnp["pnp"]["frames_with_estimate"]["roller1"]
    assert filtered["update_rate_hz"]["roller1"] == pytest.approx(n / FRAMES * FPS)  # Equation 5
    counts = filtered["solver"]["targets"]["roller1"]
    assert counts["updated"] + counts["predicted"] + counts["rejected"] == n
    # The frames it bridges count too: one here (7, where PnP has no camera), none where the
    # encoder's rounding leaves frame 7's markers decodable (x264's slow preset, OpenCV's mp4v).
    assert n - pnp["frames_with_estimate"]["roller1"] == counts["predicted"]
    for summary in (pnp, filtered):
        assert set(summary["timings"]) == {"pass1", "solve", "log"}
        assert all(t["wall_s"] >= 0 and t["cpu_s"] >= 0 for t in summary["timings"].values())
        assert summary["timings"]["pass1"]["wall_s"] > 0
        assert summary["wall_time_s"] == pytest.approx(sum(t["wall_s"] for t in summary["timings"].values()),
                                                       abs=0.01)
    assert json.loads((tracked("filter_rts") / "summary.json").read_text())["estimates_from"] == "filter_rts"


@pytest.mark.parametrize("key", list(METHOD_ARGS))
def test_run_mcap_replays_to_the_same_csvs(tracked, tmp_path, key):
    out = tracked(key)
    written = export_csvs(out / "run.mcap", tmp_path)
    # The smoother's feature markers come back too, from the log's last /map/markers.
    expected = OUTPUTS + (("features.csv",) if key.startswith("smoother") else ())
    # And the run's QC files, by the run's own QC code from the exported trajectories.
    expected += tuple(name for name in ("qc.json", "roller1_passes.csv", "roller1_speed.csv") if (out / name).is_file())
    assert sorted(p.name for p in written) == sorted(expected)
    for name in expected:
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name
    info = read_info(out / "run.mcap")
    assert info.metadata["skygraph.run"]["method"] == key
    topics = {t.topic: t.message_count for t in info.topics}
    assert topics[f"/equipment/roller1/trajectory/{key}"] == 1
    assert topics["/diagnostics/frame"] == FRAMES
    rows = len(read_csv(out / "roller1.csv", ["frame"]))
    assert topics["/equipment/roller1/pose"] == rows


def _without_roller(detections: FrameDetections, marker_id: int) -> FrameDetections:
    return FrameDetections(detections.frame, detections.stamp_ns,
                           tuple(m for m in detections.markers if m.marker_id != marker_id), detections.rejected_ids)


def _with_gap(pass1):
    detections, estimates, camera, site = pass1
    roller_id = site.targets[0].marker_id
    detections = [_without_roller(d, roller_id) if d.frame in GAP else d for d in detections]
    estimates = [estimate_frame(d, camera, site) if d.frame in GAP else e for d, e in zip(detections, estimates)]
    return detections, estimates, camera, site


def test_filter_bridges_frames_where_the_target_is_hidden(flight, pass1):
    detections, estimates, camera, site = _with_gap(pass1)
    assert all(estimates[k].targets[0].status == "not_seen" for k in GAP)
    assert all(solve("pnp", detections, estimates, camera, site).frames[k].targets[0] is None for k in GAP)

    solution = solve("filter", detections, estimates, camera, site)
    truth = _truth(flight)
    gap = [solution.frames[k].targets[0] for k in GAP]
    assert all(t is not None and t.status == "predicted" for t in gap)
    before = solution.frames[GAP.start - 1].targets[0]
    assert before.status == "updated"
    sigma_x = [before.std_m[0]] + [t.std_m[0] for t in gap]
    assert np.all(np.diff(sigma_x) > 0)  # the prediction grows less certain through the gap
    for k, t in zip(GAP, gap):
        error = t.site_t_target[:2] - truth[k][:2]
        assert np.hypot(*error) < 0.06 and np.all(np.abs(error) < 3 * t.std_m[:2])
    assert solution.frames[GAP.stop].targets[0].status == "updated"


def test_smoother_bridges_the_same_gap(flight, pass1):
    detections, estimates, camera, site = _with_gap(pass1)
    solution = solve("smoother", detections, estimates, camera, site)
    assert solution.method == "smoother" and not solution.fallback_reason
    truth = _truth(flight)
    for k in GAP:
        target = solution.frames[k].targets[0]
        assert target is not None and target.status == "bridged" and target.std_m is not None
        assert np.hypot(*(target.site_t_target[:2] - truth[k][:2])) < 0.08
    assert all(f.camera is not None and f.camera.std_site_t_cam_m is not None for f in solution.frames)


def test_a_smoother_without_feature_markers_falls_back_to_pnp(pass1):
    detections, estimates, camera, site = pass1
    features = {m.marker_id for m in site.feature_markers}
    blind = [FrameDetections(d.frame, d.stamp_ns, tuple(m for m in d.markers if m.marker_id not in features))
             for d in detections]
    solution = solve("smoother", blind, [estimate_frame(d, camera, site) for d in blind], camera, site)
    assert solution.requested == "smoother" and solution.method == "pnp" and solution.label == "pnp"
    assert solution.fallback_reason.startswith("smoother no_data: no feature marker seen")
    assert solution.details["smoother"]["status"] == "no_data"
    assert solution.frames_with_camera == 0


def test_solve_refuses_estimates_of_other_frames(pass1):
    detections, estimates, camera, site = pass1
    with pytest.raises(ValueError, match="one PnP estimate per frame"):
        solve("filter", detections, estimates[:-1], camera, site)
    with pytest.raises(ValueError, match="expected frame 0, got frame 1"):
        solve("pnp", detections[:2], estimates[1:3], camera, site)
    with pytest.raises(ValueError, match="method: expected one of pnp, filter, smoother"):
        solve("kalman", detections, estimates, camera, site)


@pytest.fixture
def interrupted_at_frame_10(monkeypatch):
    real = skygraph.datasets.video.iter_frames

    def frames(*args, **kwargs):
        for frame in real(*args, **kwargs):
            if frame.frame == 10:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(skygraph.datasets.video, "iter_frames", frames)


def test_an_interrupted_filter_run_solves_what_it_read(flight, tmp_path, interrupted_at_frame_10, capsys):
    out = tmp_path / "filter"
    assert _track(flight, out, "--method", "filter") == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "skygraph: error: interrupted"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["partial"] is True and summary["frames_read"] == 10 and summary["estimates_from"] == "filter"
    estimate = read_csv(out / "roller1.csv", ["frame", "std_x"])
    assert estimate["frame"].astype(int).tolist() == list(range(10))
    assert np.all(np.isfinite(estimate["std_x"]))
    info = read_info(out / "run.mcap")
    assert info.indexed and info.metadata["skygraph.end"] == {
        "frames": "10", "partial": "true", "reason": "interrupted after 10 frames of the video; filter estimates"}
    export_csvs(out / "run.mcap", tmp_path / "again")
    for name in OUTPUTS:
        assert (tmp_path / "again" / name).read_bytes() == (out / name).read_bytes(), name


def test_an_interrupted_smoother_run_falls_back_to_pnp_and_says_so(flight, tmp_path, interrupted_at_frame_10,
                                                                    capsys):
    out = tmp_path / "smoother"
    assert _track(flight, out, "--method", "smoother") == 130
    err = capsys.readouterr().err
    assert "skygraph: warning: --method smoother: interrupted after 10 frames" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["partial"] is True and summary["method"] == "smoother" and summary["estimates_from"] == "pnp"
    assert summary["fallback"].startswith("interrupted after 10 frames: the smoother is not run")
    with (out / "roller1.csv").open() as handle:
        assert handle.readline().startswith("# partial: interrupted after 10 frames")
        assert all(row[5:] == ["", "", ""] for row in list(csv.reader(handle))[1:])
    logs = [m.message.message for m in iter_decoded(out / "run.mcap", ["/log"])]
    assert any(text.startswith("smoother gave no estimates: interrupted after 10 frames") for text in logs)
    assert logs[-1] == ("run cut short after 10 frames: interrupted after 10 frames of the video; per-frame pnp "
                        "estimates (the smoother is not run on part of a flight)")
    assert read_info(out / "run.mcap").metadata["skygraph.run"]["method"] == "pnp"
    export_csvs(out / "run.mcap", tmp_path / "again")
    for name in OUTPUTS:
        assert (tmp_path / "again" / name).read_bytes() == (out / name).read_bytes(), name
