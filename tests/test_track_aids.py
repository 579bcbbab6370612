"""`skygraph track --method smoother` with its aids: a target's rover log (--gps), the
drone's DJI SRT (--telemetry) and the ground homographies pass 1 computes where fewer
than four feature markers are seen, on small rendered paving flights whose logs the
simulator wrote (RTK fixes at 5 Hz on UTC, an SRT on the drone's clock).

The hover flight (12 m, 640 px) sees four feature markers in every frame; its 5 cm survey
noise leaves the marker-only smoother a few centimetres off, which the RTK fixes (2 cm)
remove. The follow flight sees two, so every frame is paired.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from skygraph.datasets.video import iter_frames, probe_video
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.types import Site, Target
from skygraph.paving.aids import (
    GroundPairing, PairingConfig, epoch_ns, homography_config, join_fixes, load_drone_log, load_target_log,
    log_offset_ns, parse_video_start,
)
from skygraph.cli import main
from skygraph.config import load_camera, load_site
from skygraph.outputs import read_csv, read_target_csv
from skygraph.paving.simulate import VIDEO_START_UTC
from skygraph.estimation.types import SmootherAids
from skygraph.paving.solve import SolveOptions, solve
from skygraph.paving.track import TrackOptions, track_frames

pytestmark = pytest.mark.slow

HOVER_FRAMES = 60
FOLLOW_FRAMES = 40


def _simulate(out: Path, frames: int, *extra: str) -> Path:
    assert main(["simulate", "paving", "--out", str(out), "--seed", "3", "--frames", str(frames), "--width", "640",
                 "--altitude", "12", "--gps", "nmea", "--gps-rate", "5", "--srt", *extra]) == 0
    return out


@pytest.fixture(scope="module")
def hover(tmp_path_factory) -> Path:
    return _simulate(tmp_path_factory.mktemp("hover") / "flight", HOVER_FRAMES)


@pytest.fixture(scope="module")
def follow(follow_flight) -> Path:
    """tests/conftest.py's follow flight: FOLLOW_FRAMES frames, as the hover above but following."""
    return follow_flight


def _track(flight: Path, out: Path, *extra: str) -> int:
    return main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                 "--site", str(flight / "site.yaml"), "--method", "smoother", "--out", str(out), *extra])


def _aid_args(flight: Path) -> list[str]:
    return ["--gps", f"roller1={flight / 'gps' / 'roller1.nmea'}", "--telemetry", str(flight / "video.SRT")]


def _truth(flight: Path) -> dict[int, np.ndarray]:
    table = read_target_csv(flight / "truth" / "roller1.csv")
    return {int(f): np.array([x, y, z]) for f, x, y, z in zip(table["frame"], table["x"], table["y"], table["z"])}


def _rms_xy(flight: Path, out: Path) -> tuple[float, int]:
    truth = _truth(flight)
    estimate = read_csv(out / "roller1.csv", ["frame", "x", "y"])
    errors = [np.hypot(x - truth[int(f)][0], y - truth[int(f)][1])
              for f, x, y in zip(estimate["frame"], estimate["x"], estimate["y"])]
    return float(np.sqrt(np.mean(np.square(errors)))), len(errors)


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def hover_runs(hover, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hover_runs")
    assert _track(hover, root / "plain") == 0
    assert _track(hover, root / "aided", *_aid_args(hover)) == 0
    return {"plain": root / "plain", "aided": root / "aided"}


def test_gps_and_telemetry_make_the_target_no_worse_and_are_counted(hover, hover_runs):
    plain, plain_n = _rms_xy(hover, hover_runs["plain"])
    aided, aided_n = _rms_xy(hover, hover_runs["aided"])
    assert aided_n == plain_n == HOVER_FRAMES
    # The survey offset the markers share is what the 2 cm fixes take out (6 cm -> 2 cm measured).
    assert aided <= plain
    assert aided < 0.03
    record = _summary(hover_runs["aided"])
    assert record["estimates_from"] == "smoother"
    gps = record["aids"]["gps"]["roller1"]
    assert gps["time_reference"] == "utc" and gps["fixes"] == gps["joined"] == 12  # 2.4 s at 5 Hz
    assert record["aids"]["telemetry"]["joined"] == HOVER_FRAMES
    assert record["aids"]["video_start_utc_ns"] == epoch_ns(VIDEO_START_UTC)  # from the SRT's clock
    # Every rover fix, and the drone's thinned to one a second (frames 0 and 25, 50).
    assert record["solver"]["gps_fixes"] == 12 + 3
    assert record["aids"]["homographies"]["frames_needing"] == 0 and record["aids"]["homographies"]["made"] == 0
    # The drone's z is sea level (geoid 47 m below the ellipsoid here) plus a baro bias: learnt as offset.
    assert -50 < record["solver"]["camera_gps_bias_m"][2] < -44
    assert "aids" not in _summary(hover_runs["plain"]) or "gps" not in _summary(hover_runs["plain"])["aids"]


def test_the_filter_warns_that_it_ignores_gps(hover, tmp_path, capsys):
    assert _track(hover, tmp_path / "out", *_aid_args(hover), "--method", "filter") == 0
    err = capsys.readouterr().err
    assert ("skygraph: warning: --method filter does not use GPS: --gps roller1, --telemetry ignored "
            "(use --method smoother)") in err
    record = _summary(tmp_path / "out")
    assert record["method"] == "filter" and "aids" not in record


def test_a_gps_log_for_an_unknown_target_is_a_one_line_error(hover, tmp_path, capsys):
    code = _track(hover, tmp_path / "out", "--gps", f"paver={hover / 'gps' / 'roller1.nmea'}")
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert lines[-1] == "skygraph: error: --gps: expected a target of the site (roller1), got 'paver'"


def test_gps_with_a_site_without_origin_is_a_one_line_error(hover, tmp_path, capsys):
    site = tmp_path / "site.yaml"
    site.write_text("".join(line for line in (hover / "site.yaml").read_text().splitlines(keepends=True)
                            if not line.startswith("origin")))
    for aid in (["--gps", f"roller1={hover / 'gps' / 'roller1.nmea'}", "--video-start", "2024-06-12T09:30:00Z"],
                ["--telemetry", str(hover / "video.SRT")]):
        code = main(["track", str(hover / "video.mp4"), "--camera", str(hover / "camera.yaml"), "--site", str(site),
                     "--method", "smoother", "--out", str(tmp_path / "out"), *aid])
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert code == 2
        assert last.startswith(f"skygraph: error: {site}: origin is required to use GPS")


def test_a_utc_log_without_a_video_start_says_what_is_needed(hover, tmp_path, capsys):
    code = _track(hover, tmp_path / "out", "--gps", f"roller1={hover / 'gps' / 'roller1.nmea'}")
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2
    assert "times are UTC" in last and "--video-start" in last and "--telemetry" in last
    assert not (tmp_path / "out" / "roller1.csv").exists()  # refused before the video is read


def test_the_video_start_comes_from_the_option_or_the_srt_clock_and_its_utc_offset(hover):
    site = load_site(hover / "site.yaml")
    start = epoch_ns(VIDEO_START_UTC)
    assert parse_video_start("2024-06-12T09:30:00.387Z") == start
    assert parse_video_start("2024-06-12T11:30:00.387+02:00") == start
    assert parse_video_start("2024-06-12T09:30:00.387") == start  # no zone: UTC
    assert load_drone_log(hover / "video.SRT", site, hover / "site.yaml").video_start_ns == start
    # A DJI clock on CEST (UTC+2) reads 09:30 two hours after 07:30 UTC.
    shifted = load_drone_log(hover / "video.SRT", site, hover / "site.yaml", utc_offset_h=2.0).video_start_ns
    assert start - shifted == 2 * 3600 * 10**9


@pytest.fixture(scope="module")
def hover_pass1(hover):
    camera, site = load_camera(hover / "camera.yaml"), load_site(hover / "site.yaml")
    detector = MarkerDetector(DetectorConfig(site.dictionary, {}, "auto", hover))
    run = track_frames(iter_frames(hover / "video.mp4"), detector, camera, site, TrackOptions(),
                       probe_video(hover / "video.mp4").fps)
    assert run.frames_read == HOVER_FRAMES
    return run, camera, site


def test_rover_fixes_carry_the_target_past_its_last_sighting(hover, hover_pass1):
    """The roller's marker hidden from frame 30 on: the marker-only smoother ends the
    track at frame 29; with the rover log it goes on to the last fix, centimetres
    from the truth, with a sigma that says so."""
    run, camera, site = hover_pass1
    roller = site.targets[0].marker_id
    hidden = [dataclasses.replace(d, markers=tuple(m for m in d.markers if m.marker_id != roller))
              if d.frame >= 30 else d for d in run.detections]
    log = load_target_log("roller1", hover / "gps" / "roller1.nmea", site, hover / "site.yaml")
    frames, stamps = [e.frame for e in run.estimates], [e.stamp_ns for e in run.estimates]
    fixes, report = join_fixes(log, frames, stamps, run.frame_rate_hz, log_offset_ns(log, epoch_ns(VIDEO_START_UTC)))
    assert report.joined == len(fixes) == 12 and np.all(np.diff(fixes.frames) == 5)  # 5 Hz on 25 fps

    without = solve("smoother", hidden, run.estimates, camera, site, SolveOptions())
    with_gps = solve("smoother", hidden, run.estimates, camera, site, SolveOptions(),
                     SmootherAids(target_gps={"roller1": fixes}))
    assert without.method == with_gps.method == "smoother"
    assert [f.frame for f in without.frames if f.targets[0] is not None] == list(range(30))
    truth = _truth(hover)
    stretch = [f for f in with_gps.frames if f.frame >= 30]
    last_fix = int(fixes.frames[-1])
    assert [f.frame for f in stretch if f.targets[0] is not None] == list(range(30, last_fix + 1))
    errors = np.array([f.targets[0].site_t_target[:2] - truth[f.frame][:2] for f in stretch if f.frame <= last_fix])
    std = np.array([f.targets[0].std_m[:2] for f in stretch if f.frame <= last_fix])
    assert {f.targets[0].status for f in stretch if f.frame <= last_fix} == {"bridged"}
    assert np.max(np.hypot(errors[:, 0], errors[:, 1])) < 0.05
    assert np.all(std < 0.03) and np.all(np.abs(errors) < 4 * std)


@pytest.mark.parametrize("method", ["klt", "sift"])
def test_pass1_pairs_the_frames_with_few_feature_markers_and_their_neighbours(hover, hover_pass1, method):
    """Feature markers removed from frames 10-19 of the hover flight: frame 9 is the
    first keyframe, frames 10-20 are paired (20 closes the stretch on a frame PnP fixes),
    and no other frame is."""
    run, camera, site = hover_pass1
    features = {m.marker_id for m in site.feature_markers}
    few = range(10, 20)
    pairing = GroundPairing(site, camera, PairingConfig(homography_config(method)))
    for frame, detections in zip(iter_frames(hover / "video.mp4"), run.detections):
        if detections.frame in few:
            detections = dataclasses.replace(
                detections, markers=tuple(m for m in detections.markers if m.marker_id not in features))
        pairing.offer(detections, frame.image)
    counts = pairing.counts()
    assert counts["frames_needing"] == len(few)
    assert counts["made"] == counts["attempts"] == 11 and counts["failed"] == 0
    assert [h.frame_b for h in pairing.observations] == list(range(10, 21))
    assert pairing.observations[0].frame_a == 9
    # Pairs go back to a keyframe, never further than the keyframe interval.
    assert all(0 < h.frame_b - h.frame_a <= PairingConfig().keyframe_interval_frames for h in pairing.observations)
    assert all(h.pairs >= 30 and h.method == method for h in pairing.observations)


def test_homographies_are_made_where_few_feature_markers_are_seen_and_counted(follow, tmp_path):
    assert _track(follow, tmp_path / "out") == 0
    record = _summary(tmp_path / "out")
    counts = record["aids"]["homographies"]
    assert counts["method"] == "klt" and counts["min_feature_markers"] == 4
    # Following at 12 m shows two feature markers a frame: every frame needs a pair,
    # the first is the first keyframe.
    assert counts["frames_needing"] == FOLLOW_FRAMES
    assert counts["attempts"] == FOLLOW_FRAMES - 1
    assert counts["made"] + counts["failed"] == counts["attempts"] and counts["made"] >= 0.9 * counts["attempts"]
    assert record["estimates_from"] == "smoother"
    assert record["solver"]["homographies"] == counts["made"]
    assert record["solver"]["ground_pairs"] >= 25 * counts["made"]
    assert record["solver"]["ground_outlier_pairs"] <= 0.05 * record["solver"]["ground_pairs"]
    assert record["timings"]["pass1"]["wall_s"] > counts["wall_s"] > 0


def test_a_relative_time_log_joins_each_fix_once_moved_to_its_frame_time(tmp_path):
    """A local (x, y, z) CSV on relative time, moving at (1.5, -0.5) m/s, 10 Hz against
    25 fps video: each fix lands on its nearest frame (within half a frame), once, and at
    the position of that frame's time; no site origin is needed for local coordinates."""
    t_s = np.arange(0.013, 2.0, 0.1)
    lines = ["t,x,y,z,std_h,std_v"] + [f"{t:.3f},{10 + 1.5 * t:.4f},{5 - 0.5 * t:.4f},1.1,0.02,0.04" for t in t_s]
    path = tmp_path / "rover.csv"
    path.write_text("\n".join(lines) + "\n")
    site = Site("DICT_6X6_250", 0.5, (), (Target("roller1", 100, 1.1, 0.5, "roller"),))  # no origin
    log = load_target_log("roller1", path, site, "site.yaml")
    assert log.time_reference == "video" and log_offset_ns(log, None) == 0
    frames = np.arange(50)
    fixes, report = join_fixes(log, frames, np.round(frames * 4e7).astype(np.int64), 25.0)
    assert report.joined == len(fixes) == len(t_s)
    np.testing.assert_array_equal(fixes.frames, np.round(t_s * 25).astype(int))
    frame_t = fixes.frames / 25.0
    np.testing.assert_allclose(fixes.site_t[:, 0], 10 + 1.5 * frame_t, atol=2e-4)
    np.testing.assert_allclose(fixes.site_t[:, 1], 5 - 0.5 * frame_t, atol=2e-4)
    np.testing.assert_allclose(fixes.sigma_m, np.tile([0.02, 0.02, 0.04], (len(t_s), 1)))
