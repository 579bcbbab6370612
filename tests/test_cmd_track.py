"""`skygraph track --method pnp` on a small video rendered here (ArUco tiles warped
onto a nadir view), and its argument errors."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import skygraph.paving.track
from skygraph.frontend.pnp import rvec_tvec_from_site_T_cam
from skygraph.frontend.types import CameraModel, FeatureMarker, Site, Target
from skygraph.cli import main
from skygraph.config import save_camera, site_to_yaml
from skygraph.outputs import read_camera_csv, read_target_csv

pytestmark = pytest.mark.slow

WIDTH, HEIGHT, FPS = 640, 480, 10.0
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
ALTITUDE_M = 8.0
MARKER_SIZE_M = 0.5
ROLLER_HEIGHT_M = 1.0
ROLLER_ID = 10
FEATURES = {0: [-3.0, -2.0, 0.0], 1: [3.0, -2.2, 0.0], 2: [3.2, 2.0, 0.0], 3: [-2.8, 2.1, 0.0],
            4: [0.5, -2.5, 0.0], 5: [-0.5, 2.4, 0.0]}
DICTIONARY = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
N_FRAMES = 8
OFF_VIEW_FRAME = 6   # the roller has driven out of the picture
THREE_MARKER_FRAME = 7  # only three feature markers are visible


def _nadir(x: float, y: float) -> np.ndarray:
    site_T_cam = np.eye(4)
    site_T_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # image right = east, image down = south
    site_T_cam[:3, 3] = [x, y, ALTITUDE_M]
    return site_T_cam


def _render(site_T_cam: np.ndarray, markers: dict[int, list[float]]) -> np.ndarray:
    """Grey ground with flat markers (a white quiet zone round each), pinhole camera, no blur."""
    frame = np.full((HEIGHT, WIDTH), 110.0)
    rvec, tvec = rvec_tvec_from_site_T_cam(site_T_cam)
    bits_px, margin_px = 60, 12
    for marker_id, centre in markers.items():
        tile = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(DICTIONARY, marker_id, bits_px),
                                  margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
        half = MARKER_SIZE_M * (bits_px + 2 * margin_px) / bits_px / 2
        corners = np.asarray(centre) + np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
        image_px, _ = cv2.projectPoints(corners, rvec, tvec, K, None)
        side = tile.shape[0] - 0.5
        src = np.float32([[-0.5, -0.5], [side, -0.5], [side, side], [-0.5, side]])
        homography = cv2.getPerspectiveTransform(src, image_px.reshape(4, 2).astype(np.float32))
        warped = cv2.warpPerspective(tile, homography, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)
        alpha = cv2.warpPerspective(np.full_like(tile, 255), homography, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR) / 255.0
        frame = frame * (1 - alpha) + warped * alpha
    return cv2.cvtColor(frame.round().astype(np.uint8), cv2.COLOR_GRAY2BGR)


def roller_truth(frame: int) -> np.ndarray:
    if frame == OFF_VIEW_FRAME:
        return np.array([25.0, 0.3, ROLLER_HEIGHT_M])
    return np.array([-1.5 + 0.4 * frame, 0.3, ROLLER_HEIGHT_M])


def camera_truth(frame: int) -> np.ndarray:
    return _nadir(0.1 * frame, -0.05 * frame)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("flight")
    writer = cv2.VideoWriter(str(root / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
    for frame in range(N_FRAMES):
        features = {i: p for i, p in FEATURES.items() if frame != THREE_MARKER_FRAME or i < 3}
        writer.write(_render(camera_truth(frame), {**features, ROLLER_ID: roller_truth(frame).tolist()}))
    writer.release()
    save_camera(root / "camera.yaml", CameraModel(WIDTH, HEIGHT, K))
    site = Site("DICT_4X4_50", MARKER_SIZE_M, tuple(FeatureMarker(i, p, 0.01) for i, p in FEATURES.items()),
                (Target("roller1", ROLLER_ID, ROLLER_HEIGHT_M, MARKER_SIZE_M, kind="roller"),))
    (root / "site.yaml").write_text(site_to_yaml(site))
    return root


def _track(flight: Path, out: Path, *extra: str) -> int:
    return main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                 "--site", str(flight / "site.yaml"), "--method", "pnp", *extra, "--out", str(out)])


def test_track_pnp_writes_contract_files_with_centimetre_targets(flight, tmp_path):
    out = tmp_path / "pnp"
    assert _track(flight, out) == 0

    roller = read_target_csv(out / "roller1.csv")
    with (out / "roller1.csv").open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["t", "frame", "x", "y", "z", "std_x", "std_y", "std_z"]
    assert all(row[5:] == ["", "", ""] for row in rows[1:])  # the per-frame method states no std
    expected_frames = [f for f in range(N_FRAMES) if f not in (OFF_VIEW_FRAME, THREE_MARKER_FRAME)]
    assert roller["frame"].astype(int).tolist() == expected_frames
    assert np.allclose(roller["t"], roller["frame"] / FPS, atol=1e-3)
    truth = np.array([roller_truth(f) for f in expected_frames])
    horizontal = np.hypot(roller["x"] - truth[:, 0], roller["y"] - truth[:, 1])
    assert horizontal.max() < 0.01
    assert np.allclose(roller["z"], ROLLER_HEIGHT_M)

    _, frames, site_T_cam = read_camera_csv(out / "camera.csv")
    assert frames.tolist() == [f for f in range(N_FRAMES) if f != THREE_MARKER_FRAME]
    centre_error = [np.linalg.norm(p[:3, 3] - camera_truth(f)[:3, 3]) for f, p in zip(frames, site_T_cam)]
    assert max(centre_error) < 0.02
    assert len((out / "roller1.tum").read_text().splitlines()) == len(expected_frames)
    assert (out / "run.mcap").is_file()

    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "pnp" and summary["partial"] is False
    assert summary["frames_read"] == N_FRAMES and summary["frames_with_camera"] == N_FRAMES - 1
    assert summary["frames_with_estimate"] == {"roller1": N_FRAMES - 2}
    assert summary["update_rate_hz"]["roller1"] == pytest.approx((N_FRAMES - 2) / N_FRAMES * FPS)
    assert summary["missing"]["camera"] == {"3 feature markers in view, need 4": 1}
    assert summary["missing"]["roller1"] == {"target not seen": 1, "no camera estimate": 1}
    assert summary["wall_time_s"] > 0 and summary["cpu_time_s"] > 0


def test_track_plane_z0_pushes_the_roller_away_from_the_nadir(flight, tmp_path):
    out = tmp_path / "z0"
    assert _track(flight, out, "--plane-z0", "--max-frames", "3") == 0
    roller = read_target_csv(out / "roller1.csv")
    assert roller["frame"].astype(int).tolist() == [0, 1, 2]
    for row, frame in enumerate(range(3)):
        truth, nadir = roller_truth(frame), camera_truth(frame)[:2, 3]
        expected = truth[:2] + (truth[:2] - nadir) * ROLLER_HEIGHT_M / (ALTITUDE_M - ROLLER_HEIGHT_M)
        assert np.hypot(roller["x"][row] - expected[0], roller["y"][row] - expected[1]) < 0.01
        assert roller["z"][row] == 0.0
    assert json.loads((out / "summary.json").read_text())["frames_read"] == 3


def test_interrupted_track_writes_partial_outputs_and_exits_130(flight, tmp_path, monkeypatch):
    real = skygraph.paving.track.estimate_frame

    def interrupt_at_frame_4(detections, *args, **kwargs):
        if detections.frame == 4:
            raise KeyboardInterrupt
        return real(detections, *args, **kwargs)

    monkeypatch.setattr(skygraph.paving.track, "estimate_frame", interrupt_at_frame_4)
    out = tmp_path / "partial"
    assert _track(flight, out) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["partial"] is True and summary["frames_read"] == 4
    assert read_target_csv(out / "roller1.csv")["frame"].astype(int).tolist() == [0, 1, 2, 3]


def _last_error(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_missing_video_is_a_one_line_error(flight, tmp_path, capsys):
    code = main(["track", str(tmp_path / "nope.mp4"), "--camera", str(flight / "camera.yaml"),
                 "--site", str(flight / "site.yaml"), "--out", str(tmp_path / "o")])
    assert code == 2
    assert _last_error(capsys) == f"skygraph: error: {tmp_path / 'nope.mp4'}: no such file"


def test_camera_image_size_must_match_the_video(flight, tmp_path, capsys):
    save_camera(tmp_path / "camera.yaml", CameraModel(1280, 720, K))
    code = main(["track", str(flight / "video.mp4"), "--camera", str(tmp_path / "camera.yaml"),
                 "--site", str(flight / "site.yaml"), "--out", str(tmp_path / "o")])
    assert code == 2
    last = _last_error(capsys)
    assert last.startswith(f"skygraph: error: {tmp_path / 'camera.yaml'}: image size 1280x720")
    assert "video's 640x480" in last
    assert not (tmp_path / "o").exists()


def test_unknown_method_is_a_usage_error(flight, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _track(flight, tmp_path / "o", "--method", "ransac")
    assert exit_info.value.code == 2
    assert "invalid choice: 'ransac'" in capsys.readouterr().err


@pytest.mark.parametrize("extra, expected", [
    (["--rts"], "skygraph: error: --rts: expected --method filter"),
    (["--method", "filter", "--plane-z0"], "skygraph: error: --plane-z0: expected --method pnp"),
    (["--method", "smoother", "--plane-z0"], "skygraph: error: --plane-z0: expected --method pnp"),
])
def test_options_of_another_method_are_one_line_errors(flight, tmp_path, capsys, extra, expected):
    assert _track(flight, tmp_path / "o", *extra) == 2
    assert _last_error(capsys).startswith(expected)
    assert not (tmp_path / "o").exists()


def test_bad_detector_field_names_the_params_file(flight, tmp_path, capsys):
    params = tmp_path / "detector.yaml"
    params.write_text("adaptiveThreshWinSizeMinn: 5\n")
    assert _track(flight, tmp_path / "o", "--params", str(params)) == 2
    last = _last_error(capsys)
    assert last.startswith(f"skygraph: error: {params}: adaptiveThreshWinSizeMinn") and "adaptiveThreshWinSizeMin" in last


def test_detector_params_written_by_opencv_are_used(flight, tmp_path):
    params = cv2.aruco.DetectorParameters()
    params.minMarkerPerimeterRate = 0.5  # larger than any marker in the video: nothing is found
    storage = cv2.FileStorage(str(tmp_path / "detector.yaml"), cv2.FILE_STORAGE_WRITE)
    params.writeDetectorParameters(storage)
    storage.release()
    out = tmp_path / "o"
    assert _track(flight, out, "--params", str(tmp_path / "detector.yaml"), "--max-frames", "2") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_with_camera"] == 0
    assert summary["missing"]["camera"] == {"0 feature markers in view, need 4": 2}


def test_run_track_writes_the_files_the_command_writes(flight, tmp_path):
    from skygraph.pipelines import TrackRequest, run_track

    cli, api = tmp_path / "cli", tmp_path / "api"
    assert _track(flight, cli, "--method", "filter", "--rts", "--no-report") == 0
    outcome = run_track(TrackRequest(video=flight / "video.mp4", camera=flight / "camera.yaml",
                                     site=flight / "site.yaml", out=api, method="filter", rts=True, report=False))
    names = sorted(p.name for p in cli.iterdir() if not p.name.startswith("."))  # not the lock file
    assert sorted(p.name for p in api.iterdir() if not p.name.startswith(".")) == names
    assert sorted(p.name for p in outcome.written) == names and all(p.parent == api for p in outcome.written)
    for name in names:
        if name.endswith((".csv", ".tum")):
            assert (api / name).read_bytes() == (cli / name).read_bytes(), name
    assert outcome.summary == json.loads((api / "summary.json").read_text())
    assert not outcome.partial and outcome.report is None
    assert outcome.status_line.startswith(f"tracked {N_FRAMES} frames with filter_rts (")
    # The frame with three feature markers has no camera: the one warning, kept in the outcome.
    assert outcome.warnings == (f"no camera estimate in 1 of {N_FRAMES} frames: 1 with too few feature markers "
                                f"in view",)


def test_an_interrupted_run_track_returns_its_partial_outcome(flight, tmp_path, monkeypatch):
    from skygraph.pipelines import TrackRequest, run_track

    real = skygraph.paving.track.estimate_frame

    def interrupt_at_frame_4(detections, *args, **kwargs):
        if detections.frame == 4:
            raise KeyboardInterrupt
        return real(detections, *args, **kwargs)

    monkeypatch.setattr(skygraph.paving.track, "estimate_frame", interrupt_at_frame_4)
    outcome = run_track(TrackRequest(video=flight / "video.mp4", camera=flight / "camera.yaml",
                                     site=flight / "site.yaml", out=tmp_path / "partial", method="pnp",
                                     report=False))
    assert outcome.partial and outcome.summary["partial"] is True and outcome.summary["frames_read"] == 4
