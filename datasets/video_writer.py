"""Writing frames to an H.264 MP4, as a drone records them.

Debian's ffmpeg encodes (libx264, yuv420p, CRF 18: visually lossless, what a
4K drone stores at ~100 Mbit/s), fed raw BGR frames through a pipe. Without
ffmpeg (or without libx264 in it), OpenCV's own mp4v writer is the fallback.

Use it as a context manager: however the block ends (an exception, Ctrl-C),
the encoder is closed properly and the frames written so far make a playable
file. ffmpeg runs in its own session so that Ctrl-C reaches only us, and we
then finish the file instead of ffmpeg dying half-way; if we are killed
outright, ffmpeg sees its input end and finishes the file all the same.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from skygraph.datasets.errors import DataFileError

BACKENDS = ("auto", "ffmpeg", "opencv")


@lru_cache(maxsize=1)
def ffmpeg_with_x264() -> str | None:
    """Path of an ffmpeg that has libx264, else None."""
    exe = shutil.which("ffmpeg")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, "-hide_banner", "-encoders"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return exe if "libx264" in out else None


class VideoWriter:
    """Frames (HxWx3 uint8 BGR, all the same size) to an MP4 file."""

    def __init__(self, path: str | Path, width_px: int, height_px: int, fps: float,
                 crf: int = 18, preset: str = "veryfast", backend: str = "auto"):
        self.path = Path(path)
        self.width_px, self.height_px, self.fps = int(width_px), int(height_px), float(fps)
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
        if self.width_px % 2 or self.height_px % 2:
            raise ValueError(f"video size: H.264 in yuv420p needs even sizes, got {self.width_px}x{self.height_px}")
        if not self.fps > 0:
            raise ValueError(f"fps: expected > 0, got {fps}")
        self.frames_written = 0
        self._process: subprocess.Popen | None = None
        self._cv_writer: cv2.VideoWriter | None = None
        self._stderr = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        exe = ffmpeg_with_x264() if backend in ("auto", "ffmpeg") else None
        if backend == "ffmpeg" and exe is None:
            raise DataFileError(self.path, "ffmpeg with libx264 not found (install Debian's ffmpeg)")
        if exe is not None:
            self.backend = "ffmpeg"
            self._stderr = tempfile.TemporaryFile()
            command = [
                exe, "-hide_banner", "-loglevel", "error", "-y",
                "-f", "rawvideo", "-pix_fmt", "bgr24", "-s", f"{self.width_px}x{self.height_px}", "-r", f"{self.fps:g}",
                "-i", "pipe:0", "-an", "-c:v", "libx264", "-preset", preset, "-crf", str(int(crf)),
                "-pix_fmt", "yuv420p", "-movflags", "+faststart", str(self.path),
            ]
            self._process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                             stderr=self._stderr, start_new_session=True)
        else:
            self.backend = "opencv"
            self._cv_writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                              (self.width_px, self.height_px))
            if not self._cv_writer.isOpened():
                raise DataFileError(self.path, "OpenCV cannot write an mp4v video here")

    def write(self, image_bgr: np.ndarray) -> None:
        image = np.ascontiguousarray(image_bgr)
        if image.shape != (self.height_px, self.width_px, 3) or image.dtype != np.uint8:
            raise ValueError(f"frame: expected {self.height_px}x{self.width_px}x3 uint8, got {image.shape} {image.dtype}")
        if self._process is not None:
            try:
                self._process.stdin.write(image.tobytes())
            except BrokenPipeError:
                raise DataFileError(self.path, f"ffmpeg stopped: {self._ffmpeg_message()}") from None
        else:
            self._cv_writer.write(image)
        self.frames_written += 1

    def close(self) -> None:
        """Finish the file (idempotent)."""
        if self._process is not None:
            process, self._process = self._process, None
            try:
                process.stdin.close()
            except BrokenPipeError:
                pass
            code = process.wait()
            message = self._ffmpeg_message()
            self._stderr.close()
            if code != 0:
                raise DataFileError(self.path, f"ffmpeg failed ({code}): {message}")
        if self._cv_writer is not None:
            self._cv_writer.release()
            self._cv_writer = None

    def _ffmpeg_message(self) -> str:
        if self._stderr is None or self._stderr.closed:
            return ""
        self._stderr.seek(0)
        text = self._stderr.read().decode("utf-8", "replace").strip()
        return text.splitlines()[-1] if text else "no message"

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except DataFileError:
            if exc_type is None:
                raise
