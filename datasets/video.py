"""Reading video files frame by frame, with the container's own frame times.

Decoding is PyAV's (FFmpeg's libavformat and libavcodec: H.264, H.265/HEVC and
whatever else FFmpeg reads), threaded (`thread_type = "AUTO"`). A frame's time is
its presentation timestamp: `(pts - first pts) * time_base`, exact in integer
nanoseconds, so variable frame rates, dropped frames and rates such as 30000/1001
need no guess. The decoder gives frames in presentation order (B-frames
reordered). Images are BGR as OpenCV's were (see `_bgr`).

PyAV leaves FFmpeg's own log quiet (its default level); the damage a file has is
reported by us instead, counted, in `VideoDamage.messages`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import cv2
import numpy as np

from skygraph.datasets.errors import DataFileError

#: The rate assumed when the container states none: the common DJI rate (the
#: callers state the rate they used in summary.json).
_FALLBACK_FPS = 25.0


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    width_px: int
    height_px: int
    fps: float
    """Nominal frame rate from the container (frames per second): its average rate,
    else FFmpeg's guess. Frame times never come from it (see `VideoFrame.stamp_ns`)."""
    frame_count: int
    """Frames the container claims (else duration x fps); a truncated file may hold fewer."""


@dataclass(frozen=True)
class VideoFrame:
    frame: int
    """0-based index of the frame in the video (its place in presentation order)."""
    stamp_ns: int
    """Presentation time from the container, nanoseconds from the first frame:
    (pts - first pts) x time_base, rounded once to the nanosecond. A frame without a
    pts takes FFmpeg's best-effort timestamp, else the time of the last frame that had
    one plus 1 / fps a frame since (a raw H.264 stream: k / fps)."""
    image: np.ndarray
    """BGR uint8, height x width x 3."""


def open_video(path: str | Path) -> tuple[av.container.InputContainer, VideoInfo]:
    """The opened container (its first video stream is the one read) and its info;
    the caller closes the container."""
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, "no such file")
    if not path.is_file():
        raise DataFileError(path, "not a file")
    try:
        container = av.open(str(path), metadata_errors="ignore")
    except PermissionError:
        raise DataFileError(path, "permission denied") from None
    except (av.FFmpegError, OSError, UnicodeDecodeError, ValueError):
        raise DataFileError(path, "not a video FFmpeg can read") from None
    try:
        if not container.streams.video:
            raise DataFileError(path, "no video stream in the file")
        stream = container.streams.video[0]
        width, height = stream.codec_context.width, stream.codec_context.height
        if width <= 0 or height <= 0:
            raise DataFileError(path, "the video has no readable frames")
        # A stream without timestamps (raw H.264) has a made-up average: its codec's rate is the one.
        rate = (stream.average_rate if stream.start_time is not None else None) or stream.guessed_rate
        fps = float(rate) if rate else _FALLBACK_FPS
        return container, VideoInfo(path, width, height, fps, _claimed_frames(container, stream, fps))
    except BaseException:
        container.close()
        raise


def _claimed_frames(container, stream, fps: float) -> int:
    if stream.frames > 0:
        return int(stream.frames)
    # Matroska and raw streams state no count: estimate it from the duration, as FFmpeg's tools do.
    if stream.duration is not None and stream.time_base is not None:
        return max(int(round(float(stream.duration * stream.time_base) * fps)), 0)
    if container.duration is not None:
        return max(int(round(container.duration / av.time_base * fps)), 0)
    return 0


def probe_video(path: str | Path) -> VideoInfo:
    container, info = open_video(path)
    container.close()
    return info


@dataclass
class VideoDamage:
    """What `iter_frames` could not decode, filled in as it reads (an accumulator the
    caller reads after the loop, since a generator cannot return it alongside frames)."""

    path: Path
    claimed_frames: int = 0
    """Frames the container claims (0 when it does not say)."""
    undecodable: list[int] = field(default_factory=list)
    """Frame indices the decoder failed on and skipped (a corrupt frame mid-stream).
    A failed packet takes the next index in decode order, which is the frame's own in
    intra-only video (MJPEG) and may be a neighbour's across reordered B-frames."""
    frames_reached: int = 0
    """One past the last frame index decoded."""
    ended: bool = False
    """True once the stream ended by itself (not stopped by `stop` or the caller)."""
    fps: float = 0.0
    """The rate spacings are compared with: the stream's base rate (FFmpeg's guessed
    rate), which a file with gaps or dropped frames averages below."""
    spacings: int = 0
    """Consecutive frame pairs whose container times were compared (`irregular_spacings`)."""
    irregular_spacings: int = 0
    """Of those, pairs whose container times are more than half a period off 1 / fps
    apart: a variable-frame-rate video (or dropped frames)."""
    largest_gap_s: float = 0.0
    """The longest container-time step between consecutive frames, seconds."""
    largest_gap_frame: int = -1
    """The frame that follows that step."""
    clock_error_s: float = 0.0
    """The largest difference between a frame's container time and frame / fps,
    seconds: how far a clock counting frames would be off (frame times are the
    container's, so none of ours is)."""
    times_out_of_order: int = 0
    """Frames whose container time is before the previous frame's (a broken muxer):
    each is given the previous frame's time, so times never go back."""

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
                         f"frame times are the container's (frame / fps would be off by up to "
                         f"{self.clock_error_s:.2f} s)")
        if self.times_out_of_order:
            lines.append(f"{self.path}: {self.times_out_of_order} frame(s) have a container time before the "
                         f"previous frame's; each was given the previous frame's time")
        if self.missing_at_end:
            lines.append(f"{self.path}: the video ends after frame {self.frames_reached - 1}, but its container "
                         f"claims {self.claimed_frames} frames: {self.missing_at_end} frame(s) missing at the end "
                         f"(truncated file?)")
        return lines


def iter_frames(path: str | Path, start: int = 0, stop: int | None = None, step: int = 1,
                damage: VideoDamage | None = None) -> Iterator[VideoFrame]:
    """Frames [start, stop) every `step`, in presentation order (every frame is
    decoded; only the wanted ones are converted to BGR).

    A frame the decoder fails on is skipped, and reading goes on with the next one;
    a file that ends early (or whose demuxer fails mid-file) just ends. Both are
    recorded in `damage` when given. A video with no decodable frame at all raises
    DataFileError.
    """
    container, info = open_video(path)
    damage = damage if damage is not None else VideoDamage(info.path)
    damage.claimed_frames = info.frame_count
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"  # frame and slice threads
    # Spacings are compared with the stream's base rate (FFmpeg's guess, its r_frame_rate
    # mostly), not the average, which dropped frames and gaps pull below it.
    rate = Fraction(stream.guessed_rate) if stream.guessed_rate else Fraction(info.fps).limit_denominator(100_000)
    damage.fps = float(rate)
    clock = _FrameClock(stream.time_base, rate, damage)
    try:
        index, yielded, attempted, ended = 0, 0, 0, True
        frames = _decoded_frames(container, stream, path) if stop is None or stop > 0 else iter(())
        for decoded in frames:
            wanted = index >= start and (index - start) % step == 0
            attempted += wanted
            if decoded is None:
                damage.undecodable.append(index)
            else:
                stamp_ns = clock.stamp_ns(index, decoded)
                damage.frames_reached = index + 1
                image = _bgr(decoded) if wanted else None
                if wanted and image is None:
                    damage.undecodable.append(index)
                elif wanted:
                    yielded += 1
                    yield VideoFrame(index, stamp_ns, image)
            index += 1
            if stop is not None and index >= stop:
                ended = False
                break
        damage.ended = ended
        if index == 0 or (attempted and not yielded):
            raise DataFileError(path, "the video has no decodable frames")
    finally:
        container.close()


def _decoded_frames(container, stream, path: Path) -> Iterator[av.VideoFrame | None]:
    """The stream's frames in presentation order, None for a packet the decoder
    rejected; ends quietly where the demuxer fails (a truncated or damaged file),
    after flushing the frames the decoder still holds, and after `_tail_again`."""
    sent: list[int] = []  # pts of the packets sent
    out: list[int] = []  # pts of the frames that came out
    for decoded in _decode(container.demux(stream), stream, sent):
        if decoded is not None and decoded.pts is not None:
            out.append(int(decoded.pts))
        yield decoded
    if out and len(set(sent)) > len(out):
        yield from _tail_again(path, out)


def _decode(packets, stream, sent: list[int]) -> Iterator[av.VideoFrame | None]:
    """Frames of the packets (None for one the decoder rejected), the decoder flushed
    at the end; each packet's pts is added to `sent`."""
    flushed = False
    while True:
        try:
            packet = next(packets)
        except StopIteration:
            break
        except (av.FFmpegError, OSError):
            break
        flushed = packet.size == 0  # the demuxer's last packet of a stream flushes the decoder
        if packet.size and packet.pts is not None:
            sent.append(int(packet.pts))
        try:
            frames = packet.decode()
        except (av.FFmpegError, OSError):
            yield None
            continue
        yield from frames
    if not flushed:
        try:
            yield from stream.codec_context.decode(None)
        except (av.FFmpegError, OSError):
            pass


def _tail_again(path: Path, out: list[int]) -> Iterator[av.VideoFrame]:
    """The frames after the last one given (pts out[-1]) that a threaded decoder lost
    at the end of a truncated file: frame threads hold several frames in flight, and
    the packet the cut left incomplete takes them with it. Read again in one thread
    from the keyframe before, and given while each follows the one before by a
    regular spacing: past a frame never demuxed a frame would take its index."""
    spacing = int(np.median(np.diff(sorted(out[-16:])))) if len(out) > 1 else None
    if not spacing:
        return
    last = out[-1]
    try:
        with av.open(str(path)) as again:
            stream = again.streams.video[0]
            stream.thread_type = "NONE"
            again.seek(last, backward=True, any_frame=False, stream=stream)
            for decoded in _decode(again.demux(stream), stream, []):
                if decoded is None:  # the packet the cut left incomplete; its frame counts as missing
                    continue
                if decoded.pts is None:
                    return
                if decoded.pts <= last:
                    continue
                if decoded.pts - last > 1.5 * spacing:
                    return
                last = int(decoded.pts)
                yield decoded
    except (av.FFmpegError, OSError):
        return


#: AVColorRange's full ("JPEG") range: FFmpeg's own conversion handles it.
_FULL_RANGE = 2


def _bgr(frame: av.VideoFrame) -> np.ndarray | None:
    """The frame as BGR uint8, C-contiguous.

    8-bit 4:2:0 video-range frames (H.264 and HEVC as drones record them) go through
    OpenCV's I420 conversion, BT.601 as cv2.VideoCapture's was, into an array numpy
    owns: to_ndarray("bgr24") gives a view of a new FFmpeg buffer every frame, whose
    page faults cost a fifth more CPU than decoding with OpenCV did
    (scripts/bench_decode.py). Every other format (10-bit, full range, odd sizes)
    takes FFmpeg's conversion, copied whole where FFmpeg pads its rows.
    """
    try:
        if frame.format.name == "yuv420p" and frame.color_range != _FULL_RANGE and not (frame.width | frame.height) & 1:
            return cv2.cvtColor(frame.to_ndarray(), cv2.COLOR_YUV2BGR_I420)
        return np.ascontiguousarray(frame.to_ndarray(format="bgr24"))
    except (av.FFmpegError, ValueError, cv2.error):
        return None


class _FrameClock:
    """Frame times from pts and time base, and the spacing checks of `damage`: each
    pair of consecutive frames is compared with 1 / rate."""

    def __init__(self, time_base: Fraction | None, rate: Fraction, damage: VideoDamage):
        self._time_base_ns = Fraction(time_base or Fraction(1, 90_000)) * 1_000_000_000
        self._period_ns = Fraction(1_000_000_000) / rate
        self._damage = damage
        self._first_pts: int | None = None
        self._anchor = (0, 0)  # (index, stamp_ns) of the last frame with a timestamp
        self._previous: tuple[int, int] | None = None  # (index, stamp_ns)

    def stamp_ns(self, index: int, frame: av.VideoFrame) -> int:
        pts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
        if pts is None:
            stamp = self._anchor[1] + round((index - self._anchor[0]) * self._period_ns)
        else:
            if self._first_pts is None:
                self._first_pts = int(pts)
            stamp = round((int(pts) - self._first_pts) * self._time_base_ns)
            self._anchor = (index, stamp)
        if self._previous is not None and stamp < self._previous[1]:
            self._damage.times_out_of_order += 1
            stamp = self._previous[1]
        self._count(index, stamp)
        self._previous = (index, stamp)
        return stamp

    def _count(self, index: int, stamp: int) -> None:
        damage, period_ns = self._damage, float(self._period_ns)
        damage.clock_error_s = max(damage.clock_error_s, abs(stamp - index * period_ns) * 1e-9)
        if self._previous is None or self._previous[0] != index - 1:
            return  # the first frame, or frames lost between: no one-frame spacing
        step_ns = stamp - self._previous[1]
        damage.spacings += 1
        if abs(step_ns - period_ns) > 0.5 * period_ns:
            damage.irregular_spacings += 1
        if step_ns * 1e-9 > damage.largest_gap_s:
            damage.largest_gap_s, damage.largest_gap_frame = step_ns * 1e-9, index
