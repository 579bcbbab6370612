"""Inputs that used to give a wrong or silent answer (issue 16), each now an error or a
counted warning: GNSS logs of another place or time, merge's reference map, a foreign
file given as a configuration, a variable-frame-rate video, implausible intrinsics,
repeated keys, an SRT with bytes that are not text, a truncated video's libav noise."""

from __future__ import annotations

import datetime as dt
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skygraph.config import load_camera, load_site, load_vehicle, save_camera
from skygraph.config.detector import load_detector_config
from skygraph.datasets.errors import DataFileError
from skygraph.datasets.srt import parse_srt
from skygraph.datasets.video import VideoDamage, iter_frames
from skygraph.errors import ConfigError, InputError, collect_warnings
from skygraph.frontend.types import CameraModel
from skygraph.paving.aids import FixLog, check_log_times, load_drone_log, load_target_log

ORIGIN = (52.23631, 6.86102, 85.0)
WIDTH, HEIGHT = 320, 240
SECRET = "root:$6$abcdefSECRETHASH:19000:0:99999:7:::"

needs_ffmpeg = pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs the ffmpeg command")

SITE = f"""
dictionary: DICT_6X6_250
marker_size: 0.5
frame: enu
origin: [{ORIGIN[0]}, {ORIGIN[1]}, {ORIGIN[2]}]
feature_markers:
  - {{id: 10, position: [0.0, 0.0, 0.0]}}
  - {{id: 11, position: [40.0, 0.0, 0.0]}}
  - {{id: 12, position: [40.0, 10.0, 0.0]}}
  - {{id: 13, position: [0.0, 10.0, 0.0]}}
targets:
  - {{name: roller1, marker_id: 0, marker_height: 1.1}}
"""


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd)


def _last_line(result: subprocess.CompletedProcess) -> str:
    return result.stderr.strip().splitlines()[-1]


def _ffmpeg(*args: str) -> None:
    subprocess.run(["ffmpeg", "-loglevel", "error", "-y", *args], check=True, timeout=60)


def _srt(lat_deg: float, lon_deg: float, entries: int = 5, period_ms: int = 40) -> str:
    """A DJI Air 2 style SRT: one entry per frame at (lat, lon)."""
    blocks = []
    start = dt.datetime(2024, 6, 12, 9, 30, 0, 387000)
    for i in range(entries):
        a, b = i * period_ms, (i + 1) * period_ms
        clock = start + dt.timedelta(milliseconds=a)
        blocks.append(
            f"{i + 1}\n00:00:{a // 1000:02d},{a % 1000:03d} --> 00:00:{b // 1000:02d},{b % 1000:03d}\n"
            f'<font size="36">SrtCnt : {i + 1}, DiffTime : {period_ms}ms\n'
            f"{clock:%Y-%m-%d %H:%M:%S},{clock.microsecond // 1000:03d},000\n"
            f"[iso : 100] [shutter : 1/500.0] [fnum : 280] [ev : 0] [ct : 5500] [color_md : default] "
            f"[focal_len : 240] [latitude: {lat_deg:.6f}] [longitude: {lon_deg:.6f}] [altitude: 60.0] </font>\n")
    return "\n".join(blocks)


@pytest.fixture(scope="module")
def field(tmp_path_factory) -> Path:
    """camera.yaml, site.yaml (with origin), a 5-frame video of the camera's size."""
    root = tmp_path_factory.mktemp("field")
    K = np.array([[300.0, 0, WIDTH / 2], [0, 300.0, HEIGHT / 2], [0, 0, 1]])
    save_camera(root / "camera.yaml", CameraModel(WIDTH, HEIGHT, K, np.zeros(5)))
    (root / "site.yaml").write_text(SITE)
    if shutil.which("ffmpeg"):
        _ffmpeg("-f", "lavfi", "-i", f"testsrc=size={WIDTH}x{HEIGHT}:rate=25", "-frames:v", "5",
                "-pix_fmt", "yuv420p", str(root / "video.mp4"))
    return root


def _track(field: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return _cli("track", str(field / "video.mp4"), "--camera", str(field / "camera.yaml"), "--site",
                str(field / "site.yaml"), "--out", str(out), "--no-report", *extra)


def _site(field: Path):
    return load_site(field / "site.yaml")


# ---------------------------------------------------------------------------
# 1. GNSS logs of another place, or of another time


@needs_ffmpeg
def test_track_refuses_an_srt_recorded_thousands_of_km_from_the_site(field, tmp_path):
    srt = tmp_path / "far.SRT"
    srt.write_text(_srt(12.2363, 6.8613))  # 40 degrees of latitude south: 4,085 km in the site's tangent plane
    result = _track(field, tmp_path / "out", "--telemetry", str(srt))
    assert result.returncode != 0
    line = _last_line(result)
    assert line.startswith(f"skygraph: error: {srt}: none of its 5 positions lies within 1.0 km of the site's "
                           f"surveyed markers (the nearest is "), line
    assert re.search(r"the nearest is 4,\d{3} km away\): a log of another place", line), line


@needs_ffmpeg
def test_track_refuses_a_gnss_csv_from_another_continent(field, tmp_path):
    log = tmp_path / "roller1.csv"
    log.write_text("time,lat,lon,alt,std_h,std_v,fix\n"
                   + "".join(f"2024-06-12T09:30:0{i}.000000Z,-33.8688,151.2093,86.0,0.02,0.04,4\n" for i in range(3)))
    result = _track(field, tmp_path / "out", "--gps", f"roller1={log}", "--video-start", "2024-06-12T09:30:00Z")
    assert result.returncode != 0
    assert _last_line(result).startswith(f"skygraph: error: {log}: none of its 3 fixes lies within 1.0 km of the "
                                         f"site's surveyed markers"), result.stderr


def test_a_log_with_some_fixes_far_from_the_site_keeps_the_others_and_says_how_many(field, tmp_path):
    log = tmp_path / "roller1.csv"
    rows = [(ORIGIN[0] + 1e-5 * i, ORIGIN[1]) for i in range(4)] + [(ORIGIN[0] + 0.5, ORIGIN[1])]  # 55 km north
    log.write_text("time,lat,lon,alt,std_h,std_v,fix\n" + "".join(
        f"2024-06-12T09:30:0{i}.000000Z,{lat},{lon},86.0,0.02,0.04,4\n" for i, (lat, lon) in enumerate(rows)))
    with collect_warnings() as warnings:
        fixes = load_target_log("roller1", log, _site(field), field / "site.yaml")
    assert len(fixes) == 4
    assert [w for w in warnings if "1 of 5 fixes lie more than 1.0 km from the site's surveyed markers "
                                   "(up to 56 km): left out" in w], warnings


def test_the_site_check_measures_from_the_markers_box_not_the_origin(field, tmp_path):
    # 900 m beyond the far marker (40 m east) is within 1 km of the site; 1,100 m is not.
    lon_per_m = 1 / (111_320 * np.cos(np.radians(ORIGIN[0])))
    near, far = tmp_path / "near.SRT", tmp_path / "far.SRT"
    near.write_text(_srt(ORIGIN[0], ORIGIN[1] + 940 * lon_per_m))
    far.write_text(_srt(ORIGIN[0], ORIGIN[1] + 1140 * lon_per_m))
    assert len(load_drone_log(near, _site(field), field / "site.yaml").fixes) == 5
    with pytest.raises(InputError, match=r"the nearest is 1\.1 km away"):
        load_drone_log(far, _site(field), field / "site.yaml")


def _log(name: str, seconds, reference: str = "video") -> FixLog:
    seconds = np.asarray(seconds, dtype=float)
    n = len(seconds)
    return FixLog(name, f"{name}.log", (seconds * 1e9).astype(np.int64), reference, np.zeros((n, 3)),
                  np.full((n, 3), 0.02))


def test_a_log_that_does_not_overlap_the_video_in_time_is_an_error_naming_it():
    # A rover log of the same site, an hour after the 20-second video.
    log = _log("roller1", np.arange(3600.0, 3660.0))
    with pytest.raises(InputError, match=r"roller1\.log: none of its 60 fixes falls within the video's 0\.0 to "
                                         r"20\.0 s \(the log runs from 3600\.0 s to 3659\.0 s of video time\)"):
        check_log_times(log, 0, 20.0)


def test_a_log_covering_part_of_the_video_is_a_warning_with_the_uncovered_time():
    with collect_warnings() as warnings:
        check_log_times(_log("roller1", np.arange(12.0, 80.0), "utc"), 0, 60.0)
    assert warnings == ["roller1.log: its fixes cover only 12.0 s to 60.0 s of the video's 0.0 to 60.0 s "
                        "(12.0 s of video without one)"]


def test_a_rover_log_longer_than_the_video_is_normal_but_an_srt_longer_than_it_is_counted():
    with collect_warnings() as warnings:
        check_log_times(_log("roller1", np.arange(-300.0, 300.0)), 0, 60.0)
    assert warnings == []
    with collect_warnings() as warnings:
        check_log_times(_log("drone", np.arange(0.0, 90.0, 0.04)), 0, 60.0)
    assert len(warnings) == 1 and "entries lie outside the video's 0.0 to 60.0 s" in warnings[0]
    assert warnings[0].startswith("drone.log: 700 of 2250 entries")


# ---------------------------------------------------------------------------
# 2. merge: the reference map is the reference, not an ambiguous registration


def _lattice(rows: int = 2, spots: int = 6) -> np.ndarray:
    """(rows x spots) x 4 x 2 corners of a lot of 2.5 x 5 m spots, rows facing across a 7 m aisle,
    the lattice made uneven so that only one pose fits."""
    corners = []
    for r in range(rows):
        y0 = r * 12.0
        for s in range(spots):
            x0 = s * 2.5 + 0.4 * s * s / spots
            corners.append([[x0, y0], [x0 + 2.4, y0], [x0 + 2.4, y0 + 5.0], [x0, y0 + 5.0]])
    return np.array(corners)


def _write_spots(path: Path, corners: np.ndarray, T: np.ndarray) -> None:
    path.mkdir(parents=True)
    inverse = np.linalg.inv(T)
    lines = ["spot_id,corner,x,y,frames_seen"]
    for i, spot in enumerate(corners):
        for c, xy in enumerate(spot):
            x, y = (inverse @ np.r_[xy, 1.0])[:2]
            lines.append(f"{i + 1},{c},{x:.4f},{y:.4f},10")
    (path / "spots.csv").write_text("\n".join(lines) + "\n")


def test_merge_reports_the_first_map_as_the_reference_never_as_ambiguous(tmp_path):
    from skygraph.estimation.parking.merge import planar

    corners = _lattice()
    _write_spots(tmp_path / "a", corners, np.eye(3))
    _write_spots(tmp_path / "b", corners[:9], planar(1.5, -0.5, np.radians(11.0)))
    result = _cli("merge", str(tmp_path / "a"), str(tmp_path / "b"), "--hint=1.5,-0.5,11",
                  "--out", str(tmp_path / "merged"))
    assert result.returncode == 0, result.stderr
    assert f"{tmp_path / 'a'}: registration ambiguous" not in result.stderr
    reference = json.loads((tmp_path / "merged" / "merge.json").read_text())["maps"][0]
    assert reference["reference"] is True and reference["ambiguous"] is False


# ---------------------------------------------------------------------------
# 3. a foreign file given as a configuration: its content never echoed


def _shadow(tmp_path: Path) -> Path:
    path = tmp_path / "shadow"
    path.write_text(f"{SECRET}\ndaemon:*:19000:0:99999:7:::\n")
    return path


def test_params_of_a_foreign_file_names_its_line_but_never_quotes_it(tmp_path):
    with pytest.raises(ConfigError) as caught:
        load_detector_config(_shadow(tmp_path))
    message = str(caught.value)
    assert "SECRET" not in message and "$6$" not in message
    assert message.startswith(f"{tmp_path / 'shadow'}: line 1: expected OpenCV DetectorParameters names as keys")


def test_detect_with_a_foreign_params_file_prints_nothing_of_it(tmp_path):
    image = tmp_path / "blank.png"
    import cv2

    cv2.imwrite(str(image), np.full((64, 64), 255, np.uint8))
    result = _cli("detect", str(image), "--dictionary", "DICT_6X6_250", "--params", str(_shadow(tmp_path)))
    assert result.returncode != 0
    assert "SECRET" not in result.stderr + result.stdout
    assert _last_line(result).startswith("skygraph: error: ")


def test_a_foreign_yaml_as_site_yaml_warns_of_unknown_keys_without_quoting_them(tmp_path):
    with collect_warnings() as warnings, pytest.raises(ConfigError, match="missing"):
        load_site(_shadow(tmp_path))
    assert warnings and not any("SECRET" in w for w in warnings)
    assert "ignoring unknown field(s) 2 key(s) that are not names" in warnings[0]


def test_malformed_yaml_names_line_and_column_but_not_the_text(tmp_path):
    path = tmp_path / "site.yaml"
    path.write_text("dictionary: *SECRETALIAS\n")
    with pytest.raises(ConfigError, match=r"malformed YAML at line 1, column 13: found undefined alias '\.\.\.'$"):
        load_site(path)


# ---------------------------------------------------------------------------
# 4. a variable-frame-rate video


@needs_ffmpeg
def test_a_variable_frame_rate_video_is_detected_with_counts_and_its_largest_gap(tmp_path):
    # 25 frames at 25 fps, and a 1.24 s pause after frame 9 (the container's times say so).
    video = tmp_path / "vfr.mp4"
    _ffmpeg("-f", "lavfi", "-i", "testsrc=size=160x120:rate=25", "-frames:v", "25",
            "-vf", "setpts='if(gte(N,10),PTS+1.24/TB,PTS)'", "-fps_mode", "vfr", "-pix_fmt", "yuv420p", str(video))
    damage = VideoDamage(video)
    assert len(list(iter_frames(video, damage=damage))) == 25
    assert damage.variable_frame_rate
    assert damage.spacings == 24 and damage.irregular_spacings > 0
    assert damage.largest_gap_frame == 10 and damage.largest_gap_s == pytest.approx(1.28, abs=0.01)
    (line,) = damage.messages()
    assert line.startswith(f"{video}: variable frame rate: ") and "1.28 s gap before frame 10" in line


@needs_ffmpeg
def test_a_constant_frame_rate_video_says_nothing_of_its_rate(field):
    damage = VideoDamage(field / "video.mp4")
    assert len(list(iter_frames(field / "video.mp4", damage=damage))) == 5
    assert damage.spacings == 4 and not damage.variable_frame_rate and damage.messages() == []


# ---------------------------------------------------------------------------
# 5. implausible intrinsics, repeated keys


def _camera_text(field: Path) -> str:
    return (field / "camera.yaml").read_text()


@pytest.mark.parametrize("change, message", [
    (("[ 300., 0., 160.", "[ 1.0000000000000001e-09, 0., 160."), "camera_matrix: fx: expected a focal length of "
                                                                 "1 to 1e+06 pixels, got 1e-09"),
    (("[ 300., 0., 160.", "[ 300., 0., 5000."), "camera_matrix: cx: expected a principal point within half an image"),
    (("[ 300., 0., 160.", "[ .Nan, 0., 160."), "camera_matrix: expected finite numbers"),
    (("image_height: 240\n", "image_height: 240\nrms: -1.\n"), "rms: expected a number >= 0, got -1.0"),
    (("image_height: 240\n", "image_height: 240\nimage_width: 640\n"), "line 5: image_width given twice"),
])
def test_camera_yaml_with_implausible_or_repeated_fields_is_refused_naming_the_field(field, tmp_path, change,
                                                                                   message):
    text = _camera_text(field)
    assert change[0] in text
    path = tmp_path / "camera.yaml"
    path.write_text(text.replace(*change))
    with pytest.raises(ConfigError) as caught:
        load_camera(path)
    assert str(caught.value).startswith(f"{path}: "), caught.value
    assert message in str(caught.value)


def test_a_repeated_key_in_vehicle_yaml_or_detector_yaml_is_refused_with_its_lines(tmp_path):
    vehicle = tmp_path / "vehicle.yaml"
    vehicle.write_text("dictionary: DICT_6X6_250\nmarker_id: 7\nmarker_size: 0.4\nmarker_id: 8\n")
    with pytest.raises(ConfigError, match=r"line 4: marker_id given twice \(lines 2 and 4\)"):
        load_vehicle(vehicle)
    params = tmp_path / "detector.yaml"
    params.write_text("minMarkerPerimeterRate: 0.01\nminMarkerPerimeterRate: 0.2\n")
    with pytest.raises(ConfigError, match=r"line 2: minMarkerPerimeterRate given twice"):
        load_detector_config(params)
    storage = tmp_path / "detector.yml"
    storage.write_text("%YAML:1.0\nminMarkerPerimeterRate: 0.01\nadaptiveThreshConstant: 7\n"
                       "minMarkerPerimeterRate: 0.2\n")
    with pytest.raises(ConfigError, match=r"line 4: minMarkerPerimeterRate given twice \(OpenCV would read the "
                                          r"first\)"):
        load_detector_config(storage)


# ---------------------------------------------------------------------------
# 6. an SRT with bytes that are not UTF-8


def test_srt_bytes_that_are_not_utf8_are_reported_as_such_with_their_offset():
    data = _srt(*ORIGIN[:2]).encode()
    second = data.index(b"\n2\n") + 1
    damaged_at = data.index(b"]", second)
    damaged = data[:damaged_at] + b"\xff" + data[damaged_at + 1:]
    telemetry = parse_srt(damaged, "flight.SRT")
    assert len(telemetry.entries) == 4
    assert telemetry.warnings == (f"line 7: not UTF-8 text at byte {damaged_at}: block skipped",)


def test_a_binary_file_given_as_srt_is_not_utf8_text_not_a_cut_off_field():
    with pytest.raises(DataFileError, match=r"x\.SRT: not UTF-8 text at byte 2: expected a DJI SRT"):
        parse_srt(b"1\n\x89PNG\r\n\x1a\n" + bytes(range(128, 256)), "x.SRT")


# ---------------------------------------------------------------------------
# 7. a truncated video: our one line, not libav's


@needs_ffmpeg
def test_a_truncated_video_gives_only_our_lines_on_stderr(tmp_path):
    whole = tmp_path / "whole.mp4"
    _ffmpeg("-f", "lavfi", "-i", "testsrc=size=320x240:rate=25", "-frames:v", "40", "-g", "5",
            "-movflags", "+faststart", "-pix_fmt", "yuv420p", str(whole))
    data = whole.read_bytes()
    truncated = tmp_path / "truncated.mp4"
    truncated.write_bytes(data[:len(data) * 6 // 10])
    result = _cli("detect", str(truncated), "--dictionary", "DICT_6X6_250", "--out", str(tmp_path / "d.jsonl"))
    lines = result.stderr.strip().splitlines()
    assert lines and all(line.startswith("skygraph: ") for line in lines), result.stderr
    assert sum("truncated file?" in line for line in lines) == 1
