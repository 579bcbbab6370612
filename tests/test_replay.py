"""`skygraph track` writes run.mcap; `skygraph replay` lists it and writes the CSV outputs
again from it alone; bad and truncated logs give one line, not a traceback."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import IndexType
from mcap.writer import Writer as McapWriter

import skygraph.datasets.video
from skygraph.frontend.pnp import estimate_frame, rvec_tvec_from_site_T_cam
from skygraph.frontend.types import CameraModel, FeatureMarker, FrameDetections, MarkerDetection, Site, Target
from skygraph.cli import main
from skygraph.config import save_camera, site_to_yaml
from skygraph.logs.track import TrackLog
from skygraph.logs.base import END_METADATA, LogSettings
from skygraph.outputs import read_csv
from skygraph.logs.replay import export_csvs, iter_decoded, read_info
from skygraph.paving.solve import SolvedCamera, SolvedFrame, SolvedTarget

WIDTH, HEIGHT, FPS = 640, 480, 10.0
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
ALTITUDE_M, MARKER_SIZE_M, ROLLER_HEIGHT_M, ROLLER_ID = 8.0, 0.5, 1.0, 10
FEATURES = {0: [-3.0, -2.0, 0.0], 1: [3.0, -2.2, 0.0], 2: [3.2, 2.0, 0.0], 3: [-2.8, 2.1, 0.0],
            4: [0.5, -2.5, 0.0], 5: [-0.5, 2.4, 0.0]}
DICTIONARY = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
N_FRAMES = 8
OFF_VIEW_FRAME = 6       # the roller is out of the picture
THREE_MARKER_FRAME = 7   # three feature markers only: no camera
CSVS = ("camera.csv", "roller1.csv", "roller1.tum")


def _site_T_cam(frame: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # nadir: image right = east, image down = south
    pose[:3, 3] = [0.1 * frame, -0.05 * frame, ALTITUDE_M]
    return pose


def _roller(frame: int) -> list[float]:
    return [25.0, 0.3, ROLLER_HEIGHT_M] if frame == OFF_VIEW_FRAME else [-1.5 + 0.4 * frame, 0.3, ROLLER_HEIGHT_M]


def _render(frame: int) -> np.ndarray:
    """Grey ground and flat ArUco tiles (white quiet zone), pinhole camera."""
    image = np.full((HEIGHT, WIDTH), 110.0)
    rvec, tvec = rvec_tvec_from_site_T_cam(_site_T_cam(frame))
    markers = {i: p for i, p in FEATURES.items() if frame != THREE_MARKER_FRAME or i < 3}
    markers[ROLLER_ID] = _roller(frame)
    bits_px, margin_px = 60, 12
    for marker_id, centre in markers.items():
        tile = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(DICTIONARY, marker_id, bits_px),
                                  margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
        half = MARKER_SIZE_M * (bits_px + 2 * margin_px) / bits_px / 2
        corners = np.asarray(centre) + half * np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]])
        image_px, _ = cv2.projectPoints(corners, rvec, tvec, K, None)
        side = tile.shape[0] - 0.5
        src = np.float32([[-0.5, -0.5], [side, -0.5], [side, side], [-0.5, side]])
        homography = cv2.getPerspectiveTransform(src, image_px.reshape(4, 2).astype(np.float32))
        warped = cv2.warpPerspective(tile, homography, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)
        alpha = cv2.warpPerspective(np.full_like(tile, 255), homography, (WIDTH, HEIGHT)) / 255.0
        image = image * (1 - alpha) + warped * alpha
    return cv2.cvtColor(image.round().astype(np.uint8), cv2.COLOR_GRAY2BGR)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("flight")
    writer = cv2.VideoWriter(str(root / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
    for frame in range(N_FRAMES):
        writer.write(_render(frame))
    writer.release()
    save_camera(root / "camera.yaml", CameraModel(WIDTH, HEIGHT, K))
    site = Site("DICT_4X4_50", MARKER_SIZE_M, tuple(FeatureMarker(i, p, 0.01) for i, p in FEATURES.items()),
                (Target("roller1", ROLLER_ID, ROLLER_HEIGHT_M, MARKER_SIZE_M, kind="roller"),))
    (root / "site.yaml").write_text(site_to_yaml(site))
    return root


def _track(flight: Path, out: Path, *extra: str) -> int:
    return main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                 "--site", str(flight / "site.yaml"), "--method", "pnp", *extra, "--out", str(out)])


@pytest.fixture(scope="module")
def tracked(flight, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tracked")
    assert _track(flight, out) == 0
    return out


def _counts(log: Path) -> dict[str, int]:
    return {t.topic: t.message_count for t in read_info(log).topics}


@pytest.mark.slow
def test_track_writes_run_mcap_with_every_topic(tracked, flight):
    info = read_info(tracked / "run.mcap")
    assert info.indexed and not info.truncated
    assert _counts(tracked / "run.mcap") == {
        "/tf_static": 1, "/map/markers": 1,
        "/tf": N_FRAMES - 1, "/camera/pose": N_FRAMES - 1, "/equipment/roller1/pose": N_FRAMES - 2,
        "/camera/image/compressed": N_FRAMES // 2, "/camera/calibration": N_FRAMES // 2,
        "/camera/annotations": N_FRAMES // 2, "/diagnostics/frame": N_FRAMES,
        "/equipment/roller1/trajectory/pnp": 1,
        "/log": 5,  # start, camera lost at 7, roller lost at 6, roller's reason changes at 7, finished
    }
    schemas = {t.topic: t.schema for t in info.topics}
    assert schemas["/diagnostics/frame"] == "skygraph.FrameDiagnostics"
    assert schemas["/camera/image/compressed"] == "foxglove.CompressedImage"
    times = {t.topic: (t.start_ns, t.end_ns) for t in info.topics}
    assert times["/diagnostics/frame"] == (0, round((N_FRAMES - 1) * 1e9 / FPS))
    assert times["/equipment/roller1/pose"][1] == round((OFF_VIEW_FRAME - 1) * 1e9 / FPS)
    assert info.attachments == ("camera.yaml", "site.yaml")
    assert info.metadata["skygraph.run"]["method"] == "pnp"
    attached = {a.name: a.data for a in make_reader(io.BytesIO((tracked / "run.mcap").read_bytes())).iter_attachments()}
    assert attached["site.yaml"] == (flight / "site.yaml").read_bytes()
    assert attached["camera.yaml"] == (flight / "camera.yaml").read_bytes()


@pytest.mark.slow
def test_replay_prints_count_schema_and_time_range_per_topic(tracked, capsys):
    assert main(["replay", str(tracked / "run.mcap")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"{tracked / 'run.mcap'}: ") and "read from the summary" in out[0]
    rows = {line.split()[0]: line.split()[1:] for line in out if line.startswith("/")}
    assert rows["/camera/pose"] == ["foxglove.PoseInFrame", str(N_FRAMES - 1), "0.000000", "0.600000"]
    assert rows["/diagnostics/frame"] == ["skygraph.FrameDiagnostics", str(N_FRAMES), "0.000000", "0.700000"]


@pytest.mark.slow
def test_replay_export_writes_the_csvs_of_track_again_byte_for_byte(tracked, tmp_path, capsys):
    assert main(["replay", str(tracked / "run.mcap"), "--export", str(tmp_path / "again")]) == 0
    for name in (*CSVS, "roller1_passes.csv", "roller1_speed.csv", "qc.json"):  # the QC files too
        assert (tmp_path / "again" / name).read_bytes() == (tracked / name).read_bytes(), name
    assert "wrote 6 files" in capsys.readouterr().out


@pytest.mark.slow
def test_interrupted_track_leaves_a_finished_mcap_that_exports_the_partial_csvs(flight, tmp_path, monkeypatch):
    real = skygraph.datasets.video.iter_frames

    def interrupted_after_4(*args, **kwargs):
        for frame in real(*args, **kwargs):
            if frame.frame == 4:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(skygraph.datasets.video, "iter_frames", interrupted_after_4)
    out = tmp_path / "partial"
    assert _track(flight, out) == 130
    info = read_info(out / "run.mcap")
    assert info.indexed and not info.truncated
    assert info.metadata[END_METADATA] == {"frames": "4", "partial": "true",
                                              "reason": "interrupted after 4 frames of the video; pnp estimates"}
    assert _counts(out / "run.mcap")["/diagnostics/frame"] == 4
    export_csvs(out / "run.mcap", tmp_path / "again")
    for name in CSVS:
        assert (tmp_path / "again" / name).read_bytes() == (out / name).read_bytes(), name
    assert read_csv(out / "roller1.csv", ["frame"])["frame"].tolist() == [0, 1, 2, 3]


@pytest.mark.slow
def test_a_truncated_log_is_read_up_to_the_cut_with_a_warning(tracked, tmp_path, capsys):
    data = (tracked / "run.mcap").read_bytes()
    reader = make_reader(io.BytesIO(data))
    first_chunk = reader.get_summary().chunk_indexes[0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: first_chunk.chunk_start_offset + first_chunk.chunk_length + 10])  # chunk 1 whole
    assert main(["replay", str(cut), "--export", str(tmp_path / "again")]) == 0
    captured = capsys.readouterr()
    assert "skygraph: warning:" in captured.err and "truncated MCAP" in captured.err
    assert "scanned (no summary), TRUNCATED" in captured.out
    info = read_info(cut)
    assert info.truncated and not info.indexed
    assert sum(t.message_count for t in info.topics) == reader.get_summary().statistics.message_count
    for name in CSVS:  # all frames were in the one chunk: nothing is lost
        assert (tmp_path / "again" / name).read_bytes() == (tracked / name).read_bytes(), name

    assert main(["replay", str(tracked / "run.mcap")]) == 0
    capsys.readouterr()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: first_chunk.chunk_start_offset + first_chunk.chunk_length // 2])
    assert main(["replay", str(half)]) == 0  # the chunk is cut: what is before it is still listed
    captured = capsys.readouterr()
    assert "truncated MCAP" in captured.err.splitlines()[-1]
    assert read_info(half).message_count == 0


def test_a_log_without_summary_is_scanned(tmp_path):
    path = tmp_path / "plain.mcap"
    with path.open("wb") as stream:
        writer = McapWriter(stream, index_types=IndexType.NONE, use_chunking=False, use_statistics=False,
                            use_summary_offsets=False, repeat_channels=False, repeat_schemas=False)
        writer.start()
        channel = writer.register_channel("/numbers", "json", 0)
        for i in range(3):
            writer.add_message(channel, log_time=1000 * i, data=json.dumps({"i": i}).encode(), publish_time=1000 * i)
        writer.finish()
    info = read_info(path)
    assert not info.indexed and not info.truncated
    assert [(t.topic, t.schema, t.message_count, t.start_ns, t.end_ns) for t in info.topics] == [
        ("/numbers", "", 3, 0, 2000)]
    assert [m.message for m in iter_decoded(path)] == [{"i": 0}, {"i": 1}, {"i": 2}]


def test_export_keeps_the_sigmas_a_method_states(tmp_path):
    camera = CameraModel(WIDTH, HEIGHT, K)
    site = Site("DICT_4X4_50", MARKER_SIZE_M, tuple(FeatureMarker(i, p, 0.01) for i, p in FEATURES.items()),
                (Target("roller1", ROLLER_ID, ROLLER_HEIGHT_M, MARKER_SIZE_M),))
    rvec, tvec = rvec_tvec_from_site_T_cam(_site_T_cam(0))
    half = MARKER_SIZE_M / 2
    square = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    markers = []
    for marker_id, centre in {**FEATURES, ROLLER_ID: _roller(0)}.items():
        corners, _ = cv2.projectPoints(np.asarray(centre) + square, rvec, tvec, K, None)
        markers.append(MarkerDetection(marker_id, corners.reshape(4, 2)))
    with TrackLog(tmp_path / "run.mcap", camera, site, "filter", FPS, LogSettings(image_rate_hz=0)) as log:
        for frame in range(3):
            detections = FrameDetections(frame, frame * 100_000_000, tuple(markers))
            estimate = estimate_frame(detections, camera, site)
            std = [0.004, 0.005, 0.0123456] if frame != 1 else [np.nan] * 3
            solved = SolvedFrame(frame, detections.stamp_ns, SolvedCamera(estimate.camera.site_T_cam),
                                 (SolvedTarget(estimate.targets[0].site_t_target, std),))
            log.frame(detections, estimate, solved)
        log.end()  # a whole run: its export carries no partial line
    export_csvs(tmp_path / "run.mcap", tmp_path / "again")
    lines = (tmp_path / "again" / "roller1.csv").read_text().splitlines()
    assert lines[1].endswith(",0.004000,0.005000,0.012346") and lines[2].endswith(",,,")
    assert [line.split(",")[1] for line in lines[1:]] == ["0", "1", "2"]


@pytest.mark.parametrize("make, message", [
    (lambda p: None, "no such file"),
    (lambda p: p.write_text("t,frame,x\n0,0,1\n"), "not an MCAP file"),
    (lambda p: p.write_bytes(b"\x89MC"), "not an MCAP file"),
])
def test_bad_input_is_a_one_line_error(tmp_path, capsys, make, message):
    path = tmp_path / "run.mcap"
    make(path)
    assert main(["replay", str(path)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"skygraph: error: {path}: {message}" + (
        "" if message == "no such file" else " (it does not start with the MCAP magic bytes)")


def test_export_needs_a_skygraph_log(tmp_path, capsys):
    path = tmp_path / "other.mcap"
    with path.open("wb") as stream:
        writer = McapWriter(stream)
        writer.start()
        writer.finish()
    assert main(["replay", str(path), "--export", str(tmp_path / "x")]) == 2
    assert "not a skygraph track or park log" in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("option, value, expected", [
    ("--log-image-rate", "-1", "skygraph: error: --log-image-rate: image rate: expected >= 0 Hz, got -1.0"),
    ("--log-image-width", "8", "skygraph: error: --log-image-width: image width: expected at least 16 px, got 8"),
    ("--log-start-time", "2024-05-06 12:00", "skygraph: error: --log-start-time: expected a time zone"),
])
@pytest.mark.slow
def test_bad_log_options_of_track_are_one_line_errors(flight, tmp_path, capsys, option, value, expected):
    assert _track(flight, tmp_path / "o", option, value) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith(expected)
    assert not (tmp_path / "o" / "run.mcap").exists()
