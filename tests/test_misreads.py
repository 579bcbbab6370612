"""Wrong detections do not move the smoother: misread ids are found and left out.

A rendered paving flight is detected once; then detections are corrupted the way
field data corrupts them (glare, a marker half hidden, a look-alike on a machine):
a feature id seen where that marker is not, the roller's id on a distractor, and a
swapped pair of feature ids. The Huber kernel alone only bounds their pull; the
consistency gate (SmootherOptions.gate_sigma) leaves them out and solves again,
so the estimates stay where the clean flight puts them, and summary.json counts
what was rejected.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from skygraph.datasets.video import iter_frames, probe_video
from skygraph.estimation.types import SmootherOptions
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.types import FrameDetections, MarkerDetection
from skygraph.cli import main
from skygraph.config import load_camera, load_site
from skygraph.paving.solve import SolveOptions, solve
from skygraph.paving.track import TrackOptions, rejected_warning, track_frames

pytestmark = pytest.mark.slow

FRAMES = 16


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("flight")
    assert main(["simulate", "paving", "--out", str(out), "--seed", "5", "--frames", str(FRAMES),
                 "--width", "640", "--altitude", "12"]) == 0
    return out


@pytest.fixture(scope="module")
def pass1(flight):
    camera, site = load_camera(flight / "camera.yaml"), load_site(flight / "site.yaml")
    detector = MarkerDetector(DetectorConfig(site.dictionary), camera)
    run = track_frames(iter_frames(flight / "video.mp4"), detector, camera, site, TrackOptions(method="smoother"),
                       probe_video(flight / "video.mp4").fps)
    return camera, site, run


def _relabelled(frame: FrameDetections, mapping: dict[int, int]) -> FrameDetections:
    return replace(frame, markers=tuple(replace(m, marker_id=mapping.get(m.marker_id, m.marker_id))
                                        for m in frame.markers))


def _corrupted(detections, site):
    """The flight's detections with misreads injected, and the (frame, id) injected."""
    feature_ids = {m.marker_id for m in site.feature_markers}
    roller = site.targets[0].marker_id
    frames = list(detections)
    injected = []
    # 1. A feature id seen where that marker is not: the first feature marker of
    #    frame 3 reported a second time, 60 px away, under an id this frame lacks.
    f = frames[3]
    seen = [m for m in f.markers if m.marker_id in feature_ids]
    absent = sorted(feature_ids - {m.marker_id for m in f.markers})[0]
    ghost = MarkerDetection(absent, seen[0].corners_px + np.array([60.0, 25.0]))
    frames[3] = replace(f, markers=f.markers + (ghost,))
    injected.append((3, absent))
    # 2. The roller's id on a distractor 70 px from the roller, three frames running.
    for k in (7, 8, 9):
        f = frames[k]
        frames[k] = replace(f, markers=tuple(replace(m, corners_px=m.corners_px + np.array([70.0, -40.0]))
                                             if m.marker_id == roller else m for m in f.markers))
        injected.append((k, roller))
    # 3. Two feature ids swapped in frame 12.
    a, b = [m.marker_id for m in frames[12].markers if m.marker_id in feature_ids][:2]
    frames[12] = _relabelled(frames[12], {a: b, b: a})
    injected += [(12, a), (12, b)]
    return tuple(frames), set(injected)


def _targets_xy(solution) -> np.ndarray:
    return np.array([f.targets[0].site_t_target[:2] for f in solution.frames])


def _solve(pass1, detections, gate_sigma, online=False):
    camera, site, run = pass1
    options = SolveOptions(smoother=SmootherOptions(gate_sigma=gate_sigma), online=online)
    return solve("smoother", detections, run.estimates, camera, site, options)


def test_the_gate_rejects_every_injected_misread_and_nothing_else(pass1):
    camera, site, run = pass1
    clean = _solve(pass1, run.detections, 10.0)
    assert clean.details["rejected_detections"] == 0
    corrupted, injected = _corrupted(run.detections, site)
    solution = _solve(pass1, corrupted, 10.0)
    assert solution.method == "smoother"
    rejected = {(r["frame"], r["marker_id"]) for r in solution.details["rejected"]}
    assert rejected == injected
    assert "inconsistent with the rest of the flight" in rejected_warning(solution)


def test_misreads_do_not_move_the_estimates_beyond_the_noise(pass1):
    camera, site, run = pass1
    clean = _solve(pass1, run.detections, 10.0)
    corrupted, _ = _corrupted(run.detections, site)
    gated = _solve(pass1, corrupted, 10.0)
    robust_only = _solve(pass1, corrupted, None)
    std_xy = np.array([f.targets[0].std_m[:2] for f in clean.frames])
    moved_gated = np.abs(_targets_xy(gated) - _targets_xy(clean))
    moved_robust = np.abs(_targets_xy(robust_only) - _targets_xy(clean))
    # Left out, a misread costs only its frame's information: well inside 1 sigma.
    assert np.all(moved_gated < 0.2 * std_xy)
    # The kernel alone lets the distractor drag the roller (the gate is what helps).
    assert moved_robust.max() > 3 * moved_gated.max()


def test_the_online_gate_rejects_each_misread_as_it_comes_and_nothing_else(pass1):
    """Online, a frame is judged by the past alone (the markers mapped so far, the
    survey, the target's prediction), and before its factors enter the solver."""
    camera, site, run = pass1
    clean = _solve(pass1, run.detections, 10.0, online=True)
    assert clean.details["rejected_detections"] == 0
    corrupted, injected = _corrupted(run.detections, site)
    gated = _solve(pass1, corrupted, 10.0, online=True)
    assert {(r["frame"], r["marker_id"]) for r in gated.details["rejected"]} == injected
    robust_only = _solve(pass1, corrupted, None, online=True)
    std_xy = np.array([f.targets[0].std_m[:2] for f in clean.frames])
    moved_gated = np.abs(_targets_xy(gated) - _targets_xy(clean))
    moved_robust = np.abs(_targets_xy(robust_only) - _targets_xy(clean))
    # A sighting left out is bridged by the motion model: the roller stays where it was.
    assert np.all(moved_gated < 0.2 * std_xy)
    assert moved_robust.max() > 3 * moved_gated.max()


def test_track_counts_the_rejected_detections_in_its_summary(flight, tmp_path, pass1, monkeypatch, capsys):
    """The same corruption through the CLI: summary.json says what the gate left out."""
    import skygraph.paving.track as track

    camera, site, _ = pass1
    original = track.track_frames

    def corrupting(*args, **kwargs):
        run = original(*args, **kwargs)
        detections, _ = _corrupted(run.detections, site)
        return replace(run, detections=detections)

    monkeypatch.setattr(track, "track_frames", corrupting)
    out = tmp_path / "out"
    assert main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site",
                 str(flight / "site.yaml"), "--method", "smoother", "--homography", "off", "--no-report",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"]["rejected_detections"] == 6
    assert "6 detections inconsistent with the rest of the flight left out" in capsys.readouterr().err
