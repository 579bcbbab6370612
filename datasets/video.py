"""Reading video files frame by frame, with the container's own frame times.

libav (OpenCV's FFmpeg backend) prints its own complaints about a damaged file
straight to stderr, a line per bad packet; we silence it (OPENCV_FFMPEG_LOGLEVEL,
read when OpenCV first opens a video, unless the user set it) and report the
damage ourselves, counted, in `VideoDamage.messages`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from skygraph.datasets.errors import DataFileError

#: libav's AV_LOG_QUIET: OpenCV passes the number to av_log_set_level.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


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


@dataclass
class VideoDamage:
    """What `iter_frames` could not decode, filled in as it reads (an accumulator the
    caller reads after the loop, since a generator cannot return it alongside frames)."""

    path: Path
    claimed_frames: int = 0
    """Frames the container claims (0 when it does not say)."""
    undecodable: list[int] = field(default_factory=list)
    """Frame indices the decoder failed on and skipped (a corrupt frame mid-stream)."""
    frames_reached: int = 0
    """One past the last frame index decoded."""
    ended: bool = False
    """True once the stream ended by itself (not stopped by `stop` or the caller)."""
    fps: float = 0.0
    """The container's nominal frame rate, the one frame times are computed from."""
    spacings: int = 0
    """Consecutive frame pairs whose container times were compared (`irregular_spacings`)."""
    irregular_spacings: int = 0
    """Of those, pairs whose container times are more than half a period off 1 / fps
    apart: a variable-frame-rate video, whose frame / fps times are wrong."""
    largest_gap_s: float = 0.0
    """The longest container-time step between consecutive frames, seconds."""
    largest_gap_frame: int = -1
    """The frame that follows that step."""
    clock_error_s: float = 0.0
    """The largest difference between a frame's container time and frame / fps, seconds."""

    @property
    def variable_frame_rate(self) -> bool:
        """Some frames are not 1 / fps apart in the container's own times."""
        return self.irregular_spacings > 0

    @property
    def missing_at_end(self) -> int:
        """Frames the container claims beyond the last one decoded (a truncated file)."""
        missing = self.claimed_frames - self.frames_reached
        # Some containers estimate their count from the duration: one frame short is no damage.
        return missing if self.ended and missing > 1 else 0

    def messages(self) -> list[str]:
        """One line per kind of damage, with counts, for skygraph.errors.warn."""
        lines = []
        if self.undecodable:
            shown = ", ".join(str(i) for i in self.undecodable[:5]) + (", ..." if len(self.undecodable) > 5 else "")
            lines.append(f"{self.path}: {len(self.undecodable)} corrupt frame(s) could not be decoded and were "
                         f"skipped (frame {shown})")
        if self.variable_frame_rate:
            period_ms = 1000.0 / self.fps
            lines.append(f"{self.path}: variable frame rate: {self.irregular_spacings} of {self.spacings} frame "
                         f"spacings differ from 1/fps ({period_ms:.1f} ms at {self.fps:.3g} fps) by more than half a "
                         f"period, the largest a {self.largest_gap_s:.2f} s gap before frame {self.largest_gap_frame}; "
                         f"frame times (frame / fps) are off the container's by up to {self.clock_error_s:.2f} s")
        if self.missing_at_end:
            lines.append(f"{self.path}: the video ends after frame {self.frames_reached - 1}, but its container "
                         f"claims {self.claimed_frames} frames: {self.missing_at_end} frame(s) missing at the end "
                         f"(truncated file?)")
        return lines


#: Failed reads in a row after which the stream is taken to have ended. A corrupt
#: frame fails once and the decoder resumes at the next one; the end fails for ever.
_MAX_FAILED_READS = 12


def iter_frames(path: str | Path, start: int = 0, stop: int | None = None, step: int = 1,
                damage: VideoDamage | None = None) -> Iterator[VideoFrame]:
    """Frames [start, stop) every `step`, decoded in order (grab() skips cheaply).

    A frame the decoder fails on is skipped, and reading goes on with the next one;
    a file that ends early just ends. Both are recorded in `damage` when given. A
    video with no decodable frame at all raises DataFileError.
    """
    capture, info = open_video(path)
    clock = _FrameClock(info.fps, damage)
    if damage is not None:
        damage.claimed_frames = info.frame_count
        damage.fps = info.fps
    try:
        index, yielded, failed, attempted = 0, 0, 0, 0
        first_ms: float | None = None
        while stop is None or index < stop:
            ok = capture.grab()
            if not ok:
                failed += 1
                if failed >= _MAX_FAILED_READS:
                    if damage is not None:
                        damage.ended = True
                    break
                continue
            pos_ms = capture.get(cv2.CAP_PROP_POS_MSEC)
            if failed:
                index = _index_after_failure(index, pos_ms, first_ms, info.fps, damage)
                failed = 0
                clock.restart()
                if stop is not None and index >= stop:
                    break
            clock.add(index, pos_ms)
            wanted = index >= start and (index - start) % step == 0
            if wanted:
                attempted += 1
                ok, image = capture.retrieve()
                if ok and image is not None:
                    stamp_ns = _stamp_ns(index, info.fps, pos_ms, first_ms)
                    if first_ms is None and pos_ms is not None and pos_ms >= 0:
                        first_ms = pos_ms - index * 1000.0 / info.fps
                    yielded += 1
                    if damage is not None:
                        damage.frames_reached = index + 1
                    yield VideoFrame(index, stamp_ns, image)
                elif damage is not None:
                    damage.undecodable.append(index)
            elif damage is not None:
                damage.frames_reached = index + 1
            index += 1
        if index == 0 or (attempted and not yielded):
            raise DataFileError(path, "the video has no decodable frames")
    finally:
        capture.release()


class _FrameClock:
    """Compares the container time of each frame grabbed with the one before and with
    frame / fps, into `damage`'s variable-frame-rate fields. Container times that never
    advance (a backend that reports none) are no evidence, and say nothing."""

    def __init__(self, fps: float, damage: VideoDamage | None):
        self._period_ms = 1000.0 / fps
        self._damage = damage
        self._previous: tuple[int, float] | None = None
        self._first_ms: float | None = None
        self._steps: list[tuple[int, float]] = []  # (frame after the step, ms), until times advance
        self._advanced = False

    def restart(self) -> None:
        """Frames were lost: the next spacing is not one frame's."""
        self._previous = None

    def add(self, index: int, pos_ms: float) -> None:
        if self._damage is None or pos_ms is None or not np.isfinite(pos_ms) or pos_ms < 0:
            return
        if self._first_ms is None:
            self._first_ms = pos_ms - index * self._period_ms
        if self._previous is not None and self._previous[0] == index - 1:
            step_ms = pos_ms - self._previous[1]
            self._advanced = self._advanced or step_ms > 0
            self._steps.append((index, step_ms))
            if self._advanced:
                for frame, step in self._steps:
                    self._count(frame, step)
                self._steps.clear()
        if self._advanced:
            error_s = abs(pos_ms - self._first_ms - index * self._period_ms) / 1000.0
            self._damage.clock_error_s = max(self._damage.clock_error_s, error_s)
        self._previous = (index, pos_ms)

    def _count(self, frame: int, step_ms: float) -> None:
        damage = self._damage
        damage.spacings += 1
        if abs(step_ms - self._period_ms) > 0.5 * self._period_ms:
            damage.irregular_spacings += 1
        if step_ms / 1000.0 > damage.largest_gap_s:
            damage.largest_gap_s, damage.largest_gap_frame = step_ms / 1000.0, frame


def _index_after_failure(index: int, pos_ms: float, first_ms: float | None, fps: float,
                         damage: VideoDamage | None) -> int:
    """The index of the frame just grabbed after failed reads: from its container time
    when that is usable (the failures may have swallowed frames), else the next one."""
    if pos_ms is not None and np.isfinite(pos_ms) and pos_ms >= 0 and first_ms is not None:
        by_time = int(round((pos_ms - first_ms) * fps / 1000.0))
        if by_time > index:
            if damage is not None:
                damage.undecodable.extend(range(index, by_time))
            return by_time
    return index


def _stamp_ns(index: int, fps: float, pos_ms: float, first_ms: float | None) -> int:
    nominal_ns = round(index * 1e9 / fps)
    if pos_ms is None or not np.isfinite(pos_ms) or pos_ms < 0:
        return nominal_ns
    base = first_ms if first_ms is not None else pos_ms - index * 1000.0 / fps
    stamp_ns = round((pos_ms - base) * 1e6)
    # Trust the container only where it is consistent with the frame rate (some
    # backends report the time of the *next* frame, or zero throughout).
    return stamp_ns if abs(stamp_ns - nominal_ns) < 0.5e9 / fps else nominal_ns
