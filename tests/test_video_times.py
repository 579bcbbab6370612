"""Frame times from the container (skygraph.datasets.video, PyAV): each frame's
stamp_ns is its pts time, (pts - first pts) x time_base, to the nanosecond, on small
videos made here with the ffmpeg CLI: variable frame rate with dropped frames and a
1 s gap, 29.97 and 23.976 fps, HEVC beside its H.264 twin, truncated and corrupt
files; and `skygraph track`'s `t` on a re-timed copy of a simulated flight."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from skygraph.cli import main
from skygraph.datasets.video import VideoDamage, iter_frames, probe_video
from skygraph.outputs import read_camera_csv

pytestmark = pytest.mark.skipif(shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None,
                                reason="needs the ffmpeg and ffprobe commands")

SIZE = "96x64"


def _ffmpeg(*args: str) -> None:
    subprocess.run(["ffmpeg", "-loglevel", "error", "-nostdin", "-y", *args], check=True, timeout=60)


def _pts(path: Path) -> list[Fraction]:
    """Each frame's presentation time in seconds, as ffprobe decodes it (exact: pts x time_base)."""
    done = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries",
                           "stream=time_base:frame=pts,pts_time", "-of", "json", str(path)],
                          check=True, capture_output=True, text=True, timeout=60)
    probed = json.loads(done.stdout)
    time_base = Fraction(probed["streams"][0]["time_base"])
    return [frame["pts"] * time_base for frame in probed["frames"]]


def _stamps_ns(times: list[Fraction]) -> list[int]:
    return [round((t - times[0]) * 10**9) for t in times]


def _vfr(path: Path, codec: str = "libx264") -> Path:
    """40 frames of 25 fps test pattern, frames 5, 6 and 17 dropped and a 1 s pause
    before the 12th frame left, timestamps kept as they are (B-frames on)."""
    _ffmpeg("-f", "lavfi", "-i", f"testsrc=size={SIZE}:rate=25:duration=1.6",
            "-vf", "select='not(eq(n\\,5)+eq(n\\,6)+eq(n\\,17))',setpts='PTS+gte(N\\,12)*1.0/TB'",
            "-fps_mode", "passthrough", "-c:v", codec, "-pix_fmt", "yuv420p", str(path))
    return path


def test_a_vfr_files_times_are_its_pts_times_with_dropped_frames_and_a_1_s_gap(tmp_path):
    video = _vfr(tmp_path / "vfr.mp4")
    times = _pts(video)
    damage = VideoDamage(video)
    frames = list(iter_frames(video, damage=damage))
    assert [f.frame for f in frames] == list(range(37)) == list(range(len(times)))
    assert [f.stamp_ns for f in frames] == _stamps_ns(times)
    stamps_s = np.array([f.stamp_ns for f in frames]) * 1e-9
    steps = np.diff(stamps_s)
    # Where frames were dropped the step is two or three periods; before frame 12, 1 s more than one.
    assert steps[4] == pytest.approx(0.12) and steps[14] == pytest.approx(0.08)
    assert steps[11] == pytest.approx(1.04) and stamps_s[-1] == pytest.approx(39 * 0.04 + 1.0)
    assert damage.variable_frame_rate and damage.largest_gap_frame == 12
    assert damage.largest_gap_s == pytest.approx(1.04)
    # Frames picked with start/stop/step keep the times counted from frame 0.
    picked = list(iter_frames(video, start=3, stop=20, step=4))
    assert [(f.frame, f.stamp_ns) for f in picked] == [(f.frame, f.stamp_ns) for f in frames[3:20:4]]


@pytest.mark.parametrize("rate, container", [("30000/1001", "mp4"), ("24000/1001", "mp4"),
                                             ("30000/1001", "mkv"), ("24000/1001", "mkv")])
def test_ntsc_rates_are_exact_to_the_nanosecond(tmp_path, rate, container):
    video = tmp_path / f"ntsc.{container}"
    _ffmpeg("-f", "lavfi", "-i", f"testsrc=size={SIZE}:rate={rate}", "-frames:v", "30", "-c:v", "libx264",
            "-pix_fmt", "yuv420p", str(video))
    frames = list(iter_frames(video))
    times = _pts(video)
    assert len(frames) == len(times) == 30
    assert [f.stamp_ns for f in frames] == _stamps_ns(times)
    assert probe_video(video).fps == pytest.approx(float(Fraction(rate)))
    if container == "mp4":
        # A time base of 1/30000 or 1/24000: pts k x 1001, so the times are k x 1001 / rate's numerator.
        assert [f.stamp_ns for f in frames] == [round(Fraction(k * 1001, int(rate.split("/")[0])) * 10**9)
                                                for k in range(30)]
    else:
        # Matroska keeps milliseconds: the container's times, not k / fps, are the frames' times.
        assert all(f.stamp_ns % 1_000_000 == 0 for f in frames)
        assert max(abs(f.stamp_ns - f.frame * 1e9 / float(Fraction(rate))) for f in frames) <= 0.5e6 + 1


def test_a_raw_stream_without_times_counts_frames_at_its_codec_rate(tmp_path):
    video = tmp_path / "raw.h264"
    _ffmpeg("-f", "lavfi", "-i", f"testsrc=size={SIZE}:rate=30000/1001", "-frames:v", "10", "-c:v", "libx264",
            "-pix_fmt", "yuv420p", str(video))
    assert probe_video(video).fps == pytest.approx(30000 / 1001)
    assert [f.stamp_ns for f in iter_frames(video)] == [round(Fraction(k * 1001, 30000) * 10**9) for k in range(10)]


def test_hevc_decodes_with_the_times_and_images_of_its_h264_twin(tmp_path):
    h264, hevc = tmp_path / "h264.mp4", tmp_path / "hevc.mp4"
    source = ["-f", "lavfi", "-i", "testsrc2=size=128x96:rate=30000/1001", "-frames:v", "12", "-pix_fmt", "yuv420p"]
    _ffmpeg(*source, "-c:v", "libx264", "-qp", "0", str(h264))
    _ffmpeg(*source, "-c:v", "libx265", "-x265-params", "lossless=1:log-level=error", "-tag:v", "hvc1", str(hevc))
    a, b = list(iter_frames(h264)), list(iter_frames(hevc))
    assert [f.stamp_ns for f in a] == [f.stamp_ns for f in b] == _stamps_ns(_pts(hevc))
    assert len(a) == 12
    for x, y in zip(a, b):
        assert x.image.shape == y.image.shape == (96, 128, 3)
        assert np.abs(x.image.astype(int) - y.image.astype(int)).max() <= 1


def test_a_truncated_file_yields_its_first_frames_and_says_how_many_are_missing(tmp_path):
    whole = tmp_path / "whole.mp4"
    _ffmpeg("-f", "lavfi", "-i", f"testsrc2=size={SIZE}:rate=25", "-frames:v", "40", "-c:v", "libx264",
            "-pix_fmt", "yuv420p", "-movflags", "+faststart", str(whole))
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(whole.read_bytes()[: int(whole.stat().st_size * 0.6)])
    damage = VideoDamage(cut)
    frames = list(iter_frames(cut, damage=damage))
    assert 5 <= len(frames) < 40 and [f.frame for f in frames] == list(range(len(frames)))
    assert [f.stamp_ns for f in frames] == [f.stamp_ns for f in iter_frames(whole)][: len(frames)]
    assert damage.ended and damage.missing_at_end == 40 - len(frames)
    (line,) = damage.messages()
    assert line.startswith(f"{cut}: the video ends after frame {len(frames) - 1}")


@pytest.mark.parametrize("kept", [0.6, 0.8, 0.93])
def test_a_truncated_file_loses_no_frame_a_single_thread_decodes_before_the_cut(tmp_path, kept):
    """Frame threads hold frames in flight that the cut packet takes with it; they are
    read again, as far as the frames run on without a gap."""
    whole = tmp_path / "whole.mp4"
    _ffmpeg("-f", "lavfi", "-i", f"testsrc2=size={SIZE}:rate=25", "-frames:v", "40", "-c:v", "libx264",
            "-pix_fmt", "yuv420p", "-movflags", "+faststart", str(whole))
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(whole.read_bytes()[: int(whole.stat().st_size * kept)])
    with av.open(str(cut)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "NONE"
        pts = []
        try:
            for packet in container.demux(stream):
                try:
                    pts += [f.pts for f in packet.decode()]
                except av.FFmpegError:
                    pass
        except av.FFmpegError:
            pass
    step = pts[1] - pts[0]
    run = next((i for i, (a, b) in enumerate(zip(pts, pts[1:]), 1) if b - a != step), len(pts))
    frames = list(iter_frames(cut))
    assert len(frames) >= run and [f.frame for f in frames] == list(range(len(frames)))
    assert [f.stamp_ns for f in frames] == [f.stamp_ns for f in iter_frames(whole)][: len(frames)]


def test_a_corrupt_frame_is_skipped_and_the_others_keep_their_times(tmp_path):
    avi = tmp_path / "mjpeg.avi"
    _ffmpeg("-f", "lavfi", "-i", "testsrc2=size=128x96:rate=25", "-frames:v", "8", "-c:v", "mjpeg", "-q:v", "3",
            str(avi))
    data = bytearray(avi.read_bytes())
    chunks, at = [], data.find(b"movi")
    while (at := data.find(b"00dc", at + 4)) >= 0:
        size = int.from_bytes(data[at + 4: at + 8], "little")
        if size > 500:  # a frame, not the index's record of one
            chunks.append((at, size))
            at += size
    start, size = chunks[3]
    data[start + 8: start + 8 + size] = bytes(size)
    avi.write_bytes(bytes(data))
    damage = VideoDamage(avi)
    frames = list(iter_frames(avi, damage=damage))
    assert [(f.frame, f.stamp_ns) for f in frames] == [(k, k * 40_000_000) for k in range(8) if k != 3]
    assert damage.undecodable == [3] and damage.spacings == 5 and not damage.variable_frame_rate


@pytest.mark.slow
def test_track_writes_the_pts_time_of_each_frame_of_a_retimed_flight(hover_flight, tmp_path):
    # The hover flight re-encoded with frames 6 and 7 dropped and a 1 s pause after its 12th frame left.
    video = tmp_path / "video.mp4"
    _ffmpeg("-i", str(hover_flight / "video.mp4"),
            "-vf", "select='not(eq(n\\,6)+eq(n\\,7))',setpts='PTS+gte(N\\,12)*1.0/TB'", "-fps_mode", "passthrough",
            "-c:v", "libx264", "-preset", "ultrafast", "-crf", "12", str(video))
    times = _pts(video)
    out = tmp_path / "out"
    assert main(["track", str(video), "--camera", str(hover_flight / "camera.yaml"), "--site",
                 str(hover_flight / "site.yaml"), "--method", "pnp", "--no-report", "--out", str(out)]) == 0
    t_s, frames, _ = read_camera_csv(out / "camera.csv")
    assert len(frames) >= 15
    expected = np.array([float(times[f] - times[0]) for f in frames])
    assert np.abs(t_s - expected).max() <= 1e-6
    assert t_s[frames.tolist().index(12)] - t_s[frames.tolist().index(11)] == pytest.approx(1.04, abs=1e-6)


def test_images_are_bgr_and_whole_at_a_width_ffmpeg_pads(tmp_path):
    import cv2

    video = tmp_path / "odd.mp4"
    _ffmpeg("-f", "lavfi", "-i", "testsrc2=size=100x50:rate=25", "-frames:v", "3", "-c:v", "libx264", "-qp", "0",
            "-pix_fmt", "yuv420p", str(video))
    capture = cv2.VideoCapture(str(video))
    for frame in iter_frames(video):
        ok, expected = capture.read()
        assert ok and frame.image.flags.c_contiguous and frame.image.shape == expected.shape == (50, 100, 3)
        # OpenCV's own reader (BGR) and ours differ by no more than the colour conversion's rounding.
        assert np.abs(frame.image.astype(int) - expected.astype(int)).mean() < 2.0
    capture.release()


def test_a_10_bit_hevc_frame_has_the_colour_of_its_8_bit_twin(tmp_path):
    # DJI's D-Log and HLG modes record 10-bit HEVC; FFmpeg's own conversion takes those.
    images = []
    for pix_fmt in ("yuv420p", "yuv420p10le"):
        video = tmp_path / f"{pix_fmt}.mp4"
        _ffmpeg("-f", "lavfi", "-i", "color=c=0x3366CC:size=64x48:rate=25", "-frames:v", "2", "-pix_fmt", pix_fmt,
                "-c:v", "libx265", "-x265-params", "lossless=1:log-level=error", str(video))
        images.append(next(iter_frames(video)).image.astype(int))
    assert np.abs(images[0] - [204, 102, 51]).max() <= 3 and np.abs(images[1] - images[0]).max() <= 3


@pytest.mark.slow
def test_with_the_videos_utc_start_outputs_carry_utc_and_the_log_runs_on_utc(hover_flight, tmp_path):
    from mcap.reader import make_reader

    from skygraph.outputs import utc_text

    out = tmp_path / "out"
    assert main(["track", str(hover_flight / "video.mp4"), "--camera", str(hover_flight / "camera.yaml"), "--site",
                 str(hover_flight / "site.yaml"), "--method", "pnp", "--no-report", "--max-frames", "10",
                 "--video-start", "2024-06-12T09:30:00.387Z", "--out", str(out)]) == 0
    start_ns = 1718184600_387_000_000
    for name in ("camera.csv", "roller1.csv"):
        with (out / name).open() as handle:
            rows = list(csv.DictReader(handle))
        assert rows and list(rows[0])[-1] == "utc"
        for row in rows:
            assert row["utc"] == utc_text(start_ns + round(float(row["t"]) * 1e9))
    assert rows[0]["utc"].startswith("2024-06-12T09:30:00.")
    t_s, frames, _ = read_camera_csv(out / "camera.csv")  # our own reader reads past the text column
    with (out / "run.mcap").open("rb") as handle:
        times = {m.log_time for _, _, m in make_reader(handle).iter_messages()}
    assert min(times) >= start_ns and {start_ns + round(t * 1e9) for t in t_s} <= times
