"""Bad input through the real console script: one line naming the file, exit 2, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SKYGRAPH = [sys.executable, "-m", "skygraph"]


def run(*argv, cwd):
    return subprocess.run([*SKYGRAPH, *argv], capture_output=True, text=True, cwd=cwd, timeout=120)


def assert_one_line_error(result, *fragments):
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("skygraph: error: "), last
    for fragment in fragments:
        assert fragment in last, last


@pytest.fixture
def camera_yaml(tmp_path):
    from skygraph.frontend.types import CameraModel
    from skygraph.config import save_camera

    path = tmp_path / "camera.yaml"
    save_camera(path, CameraModel(640, 480, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]]))
    return path


@pytest.mark.parametrize(
    "site_text, fragment",
    [
        ("dictionary: DICT_5X5_1001\nmarker_size: 0.5\n", "dictionary: unknown marker dictionary 'DICT_5X5_1001'"),
        ("dictionary: DICT_4X4_50\nmarker_size: 0.5\nframe: wgs84\n", "origin: required when frame is wgs84"),
        ("dictionary: DICT_4X4_50\nmarker_size: -2\n", "marker_size: expected a positive number, got -2"),
        ("dictionary: DICT_4X4_50\nmarker_size: 0.5\nfeature_markers:\n  - {id: 1, position: [0, 0, 0]}\n"
         "  - {id: 1, position: [5, 0, 0]}\n", "feature_markers[1].id: marker id 1 is used twice"),
        ("dictionary: [DICT\n", "malformed YAML"),
    ],
)
def test_track_names_the_site_file_and_its_field(tmp_path, camera_yaml, site_text, fragment):
    site = tmp_path / "site.yaml"
    site.write_text(site_text)
    video = tmp_path / "video.mp4"
    video.write_bytes(b"")
    result = run("track", str(video), "--camera", str(camera_yaml), "--site", str(site), "--out", str(tmp_path / "o"),
                 cwd=tmp_path)
    assert_one_line_error(result, str(site), fragment)


def test_missing_files_are_named(tmp_path, camera_yaml):
    result = run("track", "nope.mp4", "--camera", str(camera_yaml), "--site", "missing.yaml", "--out", "o", cwd=tmp_path)
    assert_one_line_error(result, "missing.yaml: no such file")
    result = run("evaluate", "--estimate", "nothing", "--truth", "nowhere", cwd=tmp_path)
    assert_one_line_error(result)


def test_unreadable_video_is_named(tmp_path, camera_yaml):
    site = tmp_path / "site.yaml"
    site.write_text("dictionary: DICT_4X4_50\nmarker_size: 0.5\ntargets:\n  - {name: r, marker_id: 3, marker_height: 1}\n")
    video = tmp_path / "video.mp4"
    video.write_bytes(b"this is not a video")
    result = run("track", str(video), "--camera", str(camera_yaml), "--site", str(site), "--out", "o", cwd=tmp_path)
    assert_one_line_error(result, str(video))


def test_unknown_command_and_missing_options_are_usage_errors(tmp_path):
    assert_one_line_error(run("fly", cwd=tmp_path), "invalid choice: 'fly'")
    assert_one_line_error(run("track", cwd=tmp_path), "required")


def test_help_lists_every_command(tmp_path):
    result = run("--help", cwd=tmp_path)
    assert result.returncode == 0
    for command in ("calibrate", "detect", "simulate", "track", "evaluate", "replay", "demo"):
        assert command in result.stdout
        sub = run(command, "--help", cwd=tmp_path)
        assert sub.returncode == 0 and "usage: skygraph" in sub.stdout
