"""`skygraph detect` end to end: real photos, a video made here, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from skygraph.cli import main

GOLD = yaml.safe_load((Path(__file__).parent / "data" / "markers" / "aruco_opencv_tutorial.yaml").read_text())


def _tutorial(realdata: Path, name: str) -> str:
    return str(realdata / "aruco_opencv_tutorial" / name)


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _error_line(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_images_with_opencvs_own_params_file_give_the_expected_markers(realdata, tmp_path, capsys):
    out = tmp_path / "detections.jsonl"
    images = ["singlemarkersoriginal.jpg", "choriginal.jpg"]
    code = main(["detect", *(_tutorial(realdata, n) for n in images), "--dictionary", "DICT_6X6_250",
                 "--params", _tutorial(realdata, "detector_params.yml"), "--out", str(out)])
    assert code == 0
    records = _lines(out)
    assert [r["frame"] for r in records] == [0, 1]
    for record, name in zip(records, images):
        gold = GOLD["images"][name]["markers"]
        assert record["source"].endswith(name)
        assert "t" not in record  # images carry no time
        assert record["image_size"] == [640, 480]
        found = {m["id"]: m for m in record["markers"]}
        assert sorted(found) == sorted(gold) and record["rejected_ids"] == []
        for marker_id, corners in gold.items():
            marker = found[marker_id]
            # detector_params.yml asks for no refinement, like OpenCV's own test.
            assert np.abs(np.array(marker["corners"]) - np.reshape(corners, (4, 2))).max() <= 1.0
            assert np.allclose(marker["centre"], np.mean(marker["corners"], axis=0), atol=1.0)
            assert marker["perimeter_px"] > 0 and 0 < marker["area_ratio"] < 0.05
    assert "ignoring adaptiveThreshWinSize" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*tmp*"))


def test_custom_dictionary_file_and_stdout(realdata, capsys):
    code = main(["detect", _tutorial(realdata, "gboriginal.jpg"), "--dictionary", _tutorial(realdata, "tutorial_dict.yml")])
    assert code == 0
    (record,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert sorted(m["id"] for m in record["markers"]) == list(range(35))


def _marker_video(path: Path, rng, frames=8, fps=10.0) -> list[np.ndarray]:
    """A DICT_6X6_250 id 42 marker (96 px) drifting over a textured background,
    mp4v-encoded; returns the true corners of each frame (OpenCV convention)."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    marker = cv2.cvtColor(cv2.aruco.generateImageMarker(dictionary, 42, 96), cv2.COLOR_GRAY2BGR)
    background = cv2.GaussianBlur(rng.integers(90, 200, (240, 320, 3)).astype(np.uint8), (0, 0), 3)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (320, 240))
    assert writer.isOpened()
    truths = []
    for i in range(frames):
        x, y = 40 + 12 * i, 60 + 5 * i
        image = background.copy()
        image[y - 16:y + 112, x - 16:x + 112] = 255  # quiet zone
        image[y:y + 96, x:x + 96] = marker
        writer.write(image)
        truths.append(np.array([[x - 0.5, y - 0.5], [x + 95.5, y - 0.5], [x + 95.5, y + 95.5], [x - 0.5, y + 95.5]]))
    writer.release()
    return truths


def test_a_video_gives_one_line_per_frame_with_times(tmp_path, rng):
    video = tmp_path / "flight.mp4"
    truths = _marker_video(video, rng)
    out = tmp_path / "out" / "video.jsonl"
    assert main(["detect", str(video), "--dictionary", "DICT_6X6_250", "--out", str(out)]) == 0
    records = _lines(out)
    assert [r["frame"] for r in records] == list(range(8))
    assert [r["t"] for r in records] == pytest.approx([i / 10 for i in range(8)], abs=1e-3)
    for record, truth in zip(records, truths):
        (marker,) = record["markers"]
        assert marker["id"] == 42
        assert np.abs(np.array(marker["corners"]) - truth).max() < 1.0


def test_site_rejects_ids_that_are_not_its_markers(realdata, tmp_path):
    site = tmp_path / "site.yaml"
    site.write_text(yaml.safe_dump({
        "dictionary": "DICT_6X6_250", "marker_size": 0.5, "frame": "enu",
        "feature_markers": [{"id": i, "position": p} for i, p in
                            [(40, [0, 0, 0]), (98, [10, 0, 0]), (62, [0, 10, 0]), (23, [10, 10, 0])]],
        "targets": [{"name": "roller1", "marker_id": 124, "marker_height": 1.1}],
    }))
    out = tmp_path / "d.jsonl"
    assert main(["detect", _tutorial(realdata, "singlemarkersoriginal.jpg"), "--site", str(site), "--out", str(out)]) == 0
    (record,) = _lines(out)
    assert sorted(m["id"] for m in record["markers"]) == [23, 40, 62, 98, 124]
    assert record["rejected_ids"] == [203]


def test_refine_and_backend_options(realdata, tmp_path, capsys):
    image = _tutorial(realdata, "singlemarkersoriginal.jpg")
    corners = {}
    for refine in ("none", "subpix"):
        out = tmp_path / f"{refine}.jsonl"
        assert main(["detect", image, "--dictionary", "DICT_6X6_250", "--refine", refine, "--out", str(out)]) == 0
        corners[refine] = np.array([m["corners"] for m in _lines(out)[0]["markers"]])
    assert np.all(corners["none"] == np.round(corners["none"]))  # contour points: whole pixels
    assert 0.05 < np.abs(corners["subpix"] - corners["none"]).mean() < 1.0
    nasa = str(next((realdata / "apriltag_36h11_nasa").glob("*.jpg")))
    for backend in ("auto", "opencv"):
        out = tmp_path / f"{backend}.jsonl"
        assert main(["detect", nasa, "--dictionary", "DICT_APRILTAG_36h11", "--backend", backend, "--out", str(out)]) == 0
        record = _lines(out)[0]  # every tag on those cubes is id 0: without --site each is reported
        assert record["rejected_ids"] == [] and {m["id"] for m in record["markers"]} == {0}
    capsys.readouterr()
    params = _tutorial(realdata, "detector_params.yml")
    assert main(["detect", nasa, "--dictionary", "DICT_APRILTAG_36h11", "--params", params, "--out", str(tmp_path / "p.jsonl")]) == 0
    assert "the apriltag backend ignores adaptiveThreshConstant" in capsys.readouterr().err


def test_an_unreadable_image_is_skipped_with_a_warning(realdata, tmp_path, capsys):
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    out = tmp_path / "d.jsonl"
    good = _tutorial(realdata, "choriginal.jpg")
    assert main(["detect", str(broken), good, "--dictionary", "DICT_6X6_250", "--out", str(out)]) == 0
    assert "warning: 1 of 2 images could not be read" in capsys.readouterr().err
    (record,) = _lines(out)
    assert record["frame"] == 1 and len(record["markers"]) == 17


@pytest.mark.parametrize("case, expected", [
    ("unknown_dictionary", "--dictionary: unknown marker dictionary 'DICT_6X6_25'"),
    ("missing_input", "missing.jpg: no such file"),
    ("malformed_filestorage", "bad.yml: malformed OpenCV FileStorage file: line 2"),
    ("malformed_yaml", "bad.yaml: malformed YAML at line 2"),
    ("unknown_parameter", "typo.yaml: minMarkerPerimeterRat: not an OpenCV DetectorParameters field (did you mean minMarkerPerimeterRate?)"),
    ("bad_value", "value.yaml: adaptiveThreshWinSizeMin: expected an integer, got 'three'"),
    ("opencv_rejects", "small.yaml: detector parameters rejected by OpenCV: params.adaptiveThreshWinSizeMin >= 3"),
    ("no_readable_input", "none of the 2 inputs is an image OpenCV can read"),
    ("not_media", "notes.txt: not an image or video OpenCV can read"),
    ("video_among_images", "clip.mp4: expected image files or one video"),
    ("apriltag_backend_on_aruco", "backend apriltag: pupil-apriltags cannot read DICT_6X6_250"),
    ("no_dictionary", "--dictionary NAME is required"),
    ("dictionary_conflict", "site.yaml: dictionary: the site uses DICT_6X6_250, --dictionary says DICT_4X4_50"),
])
def test_bad_input_gives_one_line_error_and_exit_2(realdata, tmp_path, capsys, case, expected):
    image = _tutorial(realdata, "choriginal.jpg")
    (tmp_path / "bad.yml").write_text("%YAML:1.0\nminMarkerPerimeterRate: [1, 2\n")
    (tmp_path / "bad.yaml").write_text("minMarkerPerimeterRate: [1, 2\n")
    (tmp_path / "typo.yaml").write_text("minMarkerPerimeterRat: 0.01\n")
    (tmp_path / "value.yaml").write_text("adaptiveThreshWinSizeMin: three\n")
    (tmp_path / "small.yaml").write_text("adaptiveThreshWinSizeMin: 1\n")
    (tmp_path / "a.png").write_bytes(b"junk")
    (tmp_path / "b.png").write_bytes(b"junk")
    (tmp_path / "notes.txt").write_text("not a picture\n")
    (tmp_path / "clip.mp4").write_bytes(b"junk")
    (tmp_path / "site.yaml").write_text("dictionary: DICT_6X6_250\nmarker_size: 0.5\nfeature_markers: [{id: 1, position: [0, 0, 0]}]\n")
    d6 = ["--dictionary", "DICT_6X6_250"]
    argv = {
        "unknown_dictionary": [image, "--dictionary", "DICT_6X6_25"],
        "missing_input": [image, str(tmp_path / "missing.jpg"), *d6],
        "malformed_filestorage": [image, *d6, "--params", str(tmp_path / "bad.yml")],
        "malformed_yaml": [image, *d6, "--params", str(tmp_path / "bad.yaml")],
        "unknown_parameter": [image, *d6, "--params", str(tmp_path / "typo.yaml")],
        "bad_value": [image, *d6, "--params", str(tmp_path / "value.yaml")],
        "opencv_rejects": [image, *d6, "--params", str(tmp_path / "small.yaml")],
        "no_readable_input": [str(tmp_path / "a.png"), str(tmp_path / "b.png"), *d6],
        "not_media": [str(tmp_path / "notes.txt"), *d6],
        "video_among_images": [image, str(tmp_path / "clip.mp4"), *d6],
        "apriltag_backend_on_aruco": [image, *d6, "--backend", "apriltag"],
        "no_dictionary": [image],
        "dictionary_conflict": [image, "--site", str(tmp_path / "site.yaml"), "--dictionary", "DICT_4X4_50"],
    }[case]
    out = tmp_path / "out.jsonl"
    assert main(["detect", *argv, "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert line.startswith("skygraph: error: ") and expected in line, line
    assert not out.exists() and not list(tmp_path.glob(".out.jsonl.tmp*"))


@pytest.mark.slow
def test_console_script_reports_an_unreadable_video_in_one_line(tmp_path):
    video = tmp_path / "flight.mp4"
    video.write_bytes(b"\x00" * 2048)
    result = subprocess.run([sys.executable, "-m", "skygraph", "detect", str(video), "--dictionary", "DICT_6X6_250"],
                            capture_output=True, text=True, timeout=60, cwd=Path(__file__).parents[1])
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].startswith(f"skygraph: error: {video}: ")
    assert "Traceback" not in result.stderr and result.stdout == ""


def test_params_files_read_as_opencvs_readDetectorParameters_reads_them(realdata):
    from skygraph.config.detector import load_detector_config

    path = realdata / "aruco_opencv_tutorial" / "detector_params.yml"
    ours = load_detector_config(path)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    opencv = cv2.aruco.DetectorParameters()
    assert opencv.readDetectorParameters(storage.root())
    storage.release()
    assert len(ours) == 23
    for name, value in ours.items():
        assert getattr(opencv, name) == pytest.approx(value, rel=1e-6), name


def test_params_in_filestorage_yaml_xml_and_plain_yaml_agree(tmp_path):
    from skygraph.config.detector import load_detector_config

    params = cv2.aruco.DetectorParameters()
    params.minMarkerPerimeterRate = 0.01
    params.adaptiveThreshWinSizeMax = 53
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    for suffix in ("yml", "xml"):
        storage = cv2.FileStorage(str(tmp_path / f"p.{suffix}"), cv2.FILE_STORAGE_WRITE)
        assert params.writeDetectorParameters(storage)
        storage.release()
    (tmp_path / "plain.yaml").write_text("minMarkerPerimeterRate: 0.01\nadaptiveThreshWinSizeMax: 53\ncornerRefinementMethod: subpix\n")
    from_yml, from_xml = load_detector_config(tmp_path / "p.yml"), load_detector_config(tmp_path / "p.xml")
    assert from_yml == from_xml
    plain = load_detector_config(tmp_path / "plain.yaml")
    assert plain == {"minMarkerPerimeterRate": 0.01, "adaptiveThreshWinSizeMax": 53, "cornerRefinementMethod": 1}
    assert all(from_yml[k] == pytest.approx(v) for k, v in plain.items())


# the pipeline API: DetectRequest -> run_detect -> DetectOutcome

def test_a_detect_request_without_a_dictionary_or_a_site_raises_the_commands_line():
    from skygraph.detect import DetectRequest
    from skygraph.errors import SkygraphError

    with pytest.raises(SkygraphError) as raised:
        DetectRequest(inputs=("photo.jpg",))
    assert str(raised.value) == "--dictionary NAME is required (or --site, whose dictionary is then used)"
    with pytest.raises(SkygraphError, match="--refine: expected one of"):
        DetectRequest(inputs=("photo.jpg",), dictionary="DICT_6X6_250", refine="best")


def test_run_detect_writes_what_the_command_writes(realdata, tmp_path, capsys):
    from skygraph.detect import DetectRequest, run_detect

    images = [_tutorial(realdata, n) for n in ("singlemarkersoriginal.jpg", "choriginal.jpg")]
    assert main(["detect", *images, "--dictionary", "DICT_6X6_250", "--refine", "subpix",
                 "--out", str(tmp_path / "cli.jsonl")]) == 0
    outcome = run_detect(DetectRequest(inputs=tuple(images), dictionary="DICT_6X6_250", refine="subpix",
                                       out=tmp_path / "api.jsonl"))
    assert (tmp_path / "api.jsonl").read_bytes() == (tmp_path / "cli.jsonl").read_bytes()
    assert (outcome.frames, outcome.frames_with_markers, outcome.warnings) == (2, 2, ())
    assert f"{outcome.markers} markers -> {tmp_path / 'cli.jsonl'}" in capsys.readouterr().err
