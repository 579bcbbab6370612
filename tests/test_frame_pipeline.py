"""skygraph.paving.frames: frames decoded and detected in other threads arrive in order
with the detector's answers, errors surface in the caller's loop, and closing stops
every thread; `skygraph track` gives the same outputs through it as with --full-frame."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from skygraph.datasets.errors import DataFileError
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.roi_detection import RoiDetector
from skygraph.cli import main
from skygraph.paving.frames import FramePipeline
from skygraph.outputs import read_camera_csv, read_target_csv

ARUCO = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)


@dataclass(frozen=True)
class _Frame:
    frame: int
    stamp_ns: int
    image: np.ndarray


def _image(frame: int) -> np.ndarray:
    image = np.full((480, 640), 120, np.uint8)
    for marker_id, (x, y) in {1: (40 + 5 * frame, 60), 2: (400, 200 + 3 * frame), 3: (200, 300)}.items():
        tile = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(ARUCO, marker_id, 48), 10, 10, 10, 10,
                                  cv2.BORDER_CONSTANT, value=255)
        image[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
    return cv2.cvtColor(cv2.GaussianBlur(image, (0, 0), 0.7), cv2.COLOR_GRAY2BGR)


class _Source:
    """Frames 0..n-1, optionally failing at one; records whether it was closed and where it ran."""

    def __init__(self, n: int, fail_at: int | None = None, error: BaseException | None = None):
        self.n, self.fail_at, self.error = n, fail_at, error
        self.closed = False
        self.yielded = 0
        self.thread: str | None = None

    def __iter__(self):
        self.thread = threading.current_thread().name
        try:
            for k in range(self.n):
                if k == self.fail_at:
                    raise self.error
                self.yielded += 1
                yield _Frame(k, k * 40_000_000, _image(k))
        finally:
            self.closed = True


def _skygraph_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("skygraph-")]


def test_frames_arrive_in_order_with_the_detectors_answers_from_other_threads():
    source = _Source(12)
    roi = RoiDetector(DetectorConfig("DICT_6X6_250"))
    with FramePipeline(source, roi, known_ids={1, 2, 3}) as frames:
        items = list(frames)
    full = MarkerDetector(DetectorConfig("DICT_6X6_250"))
    assert [item.frame for item in items] == list(range(12))
    for item in items:
        expected = full.detect(item.image, item.frame, item.stamp_ns, {1, 2, 3})
        assert item.detections.frame == item.frame and item.detections.stamp_ns == item.stamp_ns
        assert [m.marker_id for m in item.detections.markers] == [m.marker_id for m in expected.markers] == [1, 2, 3]
        for a, b in zip(item.detections.markers, expected.markers):
            np.testing.assert_allclose(a.corners_px, b.corners_px, atol=1e-9)
        assert item.detect_s > 0
    assert source.thread == "skygraph-decode" and source.closed
    assert roi.counts().coarse_searches < 12
    assert not _skygraph_threads()


class _Recording(RoiDetector):
    """Which thread searched and which finished each frame, and how many frames
    were searched when each was finished."""

    def __init__(self):
        super().__init__(DetectorConfig("DICT_6X6_250"))
        self.calls: list[tuple[str, int, str, int]] = []
        self.searched = 0

    def search(self, image, frame=0, stamp_ns=0, known_ids=None, map_fn=map):
        result = super().search(image, frame, stamp_ns, known_ids, map_fn)
        self.searched += 1
        self.calls.append(("search", frame, threading.current_thread().name, self.searched))
        return result

    def finish(self, search):
        time.sleep(0.01)  # a slow refinement: the search runs ahead
        self.calls.append(("finish", search.frame, threading.current_thread().name, self.searched))
        return super().finish(search)


def test_a_frames_refinement_runs_in_its_own_thread_while_later_frames_are_searched():
    detector = _Recording()
    with FramePipeline(_Source(8), detector, known_ids={1, 2, 3}) as frames:
        items = list(frames)
    assert [item.frame for item in items] == list(range(8))
    assert all([m.marker_id for m in item.detections.markers] == [1, 2, 3] for item in items)
    threads = {(stage, name) for stage, _, name, _ in detector.calls}
    assert threads == {("search", "skygraph-search"), ("finish", "skygraph-finish")}
    finished = [(frame, searched) for stage, frame, _, searched in detector.calls if stage == "finish"]
    assert [frame for frame, _ in finished] == list(range(8))
    assert any(searched > frame + 1 for frame, searched in finished)


def test_a_detector_without_a_pool_parameter_is_called_as_it_is():
    with FramePipeline(_Source(3), MarkerDetector(DetectorConfig("DICT_6X6_250")), workers=2) as frames:
        assert [len(item.detections.markers) for item in frames] == [3, 3, 3]


def test_a_source_error_is_raised_in_the_callers_loop_after_the_frames_before_it():
    source = _Source(10, fail_at=4, error=DataFileError("video.mp4", "corrupt stream"))
    seen = []
    with pytest.raises(DataFileError, match="corrupt stream"):
        for item in FramePipeline(source, RoiDetector(DetectorConfig("DICT_6X6_250"))):
            seen.append(item.frame)
    assert seen == [0, 1, 2, 3]
    assert not _skygraph_threads()


def test_leaving_the_loop_early_stops_decoding_and_closes_the_source():
    source = _Source(200)
    pipeline = FramePipeline(source, RoiDetector(DetectorConfig("DICT_6X6_250")), queue_frames=2)
    for item in pipeline:
        if item.frame == 2:
            break
    pipeline.close()
    deadline = time.monotonic() + 5
    while _skygraph_threads() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not _skygraph_threads()
    assert source.closed and source.yielded < 12  # bounded queues: it never ran far ahead


def test_a_ctrl_c_in_the_callers_loop_stops_the_threads():
    source = _Source(200)
    with pytest.raises(KeyboardInterrupt):
        with FramePipeline(source, RoiDetector(DetectorConfig("DICT_6X6_250"))) as frames:
            for item in frames:
                if item.frame == 3:
                    raise KeyboardInterrupt
    assert not _skygraph_threads() and source.closed


@pytest.mark.slow
def test_track_through_the_pipeline_writes_what_full_frame_track_writes(hover_flight, tmp_path):
    flight = hover_flight
    outputs = {}
    for name, extra in (("fast", []), ("full", ["--full-frame"])):
        out = tmp_path / name
        assert main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site",
                     str(flight / "site.yaml"), "--method", "pnp", "--no-report", "--out", str(out), *extra]) == 0
        outputs[name] = {f: (out / f).read_text() for f in ("camera.csv", "roller1.csv")}
    assert len(read_camera_csv(tmp_path / "full/camera.csv")[1]) >= 10
    assert len(read_target_csv(tmp_path / "full/roller1.csv")) >= 10
    assert outputs["fast"] == outputs["full"]
