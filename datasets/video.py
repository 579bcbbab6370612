"""Reading video files frame by frame, with the container's own frame times."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from datasets.errors import DataFileError


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    width_px: int
    height_px: int
    fps: float
    """Nominal frame rate from the container (frames per second)."""
    frame_count: int
    """Frames the container claims; a truncated file may hold fewer."""


@dataclass(frozen=True)
class VideoFrame:
    frame: int
    """0-based index of the frame in the video."""
    stamp_ns: int
    """Presentation time from the container, nanoseconds from the first frame
    (frame / fps when the container has no usable timestamps)."""
    image: np.ndarray
    """BGR uint8, height x width x 3."""


def open_video(path: str | Path) -> tuple[cv2.VideoCapture, VideoInfo]:
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, "no such file")
    if not path.is_file():
        raise DataFileError(path, "not a file")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise DataFileError(path, "not a video OpenCV can read")
    width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
    height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    if width <= 0 or height <= 0:
        capture.release()
        raise DataFileError(path, "the video has no readable frames")
    if not (fps > 0 and np.isfinite(fps)):
        fps = 25.0  # containers without a rate: the common DJI rate, stated in summary.json by the caller
    return capture, VideoInfo(path, width, height, fps, max(count, 0))


def probe_video(path: str | Path) -> VideoInfo:
    capture, info = open_video(path)
    capture.release()
    return info


def iter_frames(path: str | Path, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[VideoFrame]:
    """Frames [start, stop) every `step`, decoded in order (grab() skips cheaply).

    A file that ends early just ends; a video with no decodable frame at all
    raises DataFileError.
    """
    capture, info = open_video(path)
    try:
        index, yielded = 0, 0
        first_ms: float | None = None
        while stop is None or index < stop:
            wanted = index >= start and (index - start) % step == 0
            ok = capture.grab()
            if not ok:
                break
            if wanted:
                ok, image = capture.retrieve()
                if ok and image is not None:
                    pos_ms = capture.get(cv2.CAP_PROP_POS_MSEC)
                    stamp_ns = _stamp_ns(index, info.fps, pos_ms, first_ms)
                    if first_ms is None and pos_ms is not None and pos_ms >= 0:
                        first_ms = pos_ms - index * 1000.0 / info.fps
                    yielded += 1
                    yield VideoFrame(index, stamp_ns, image)
            index += 1
        if yielded == 0 and index == 0:
            raise DataFileError(path, "the video has no decodable frames")
    finally:
        capture.release()


def _stamp_ns(index: int, fps: float, pos_ms: float, first_ms: float | None) -> int:
    nominal_ns = round(index * 1e9 / fps)
    if pos_ms is None or not np.isfinite(pos_ms) or pos_ms < 0:
        return nominal_ns
    base = first_ms if first_ms is not None else pos_ms - index * 1000.0 / fps
    stamp_ns = round((pos_ms - base) * 1e6)
    # Trust the container only where it is consistent with the frame rate (some
    # backends report the time of the *next* frame, or zero throughout).
    return stamp_ns if abs(stamp_ns - nominal_ns) < 0.5e9 / fps else nominal_ns
