"""What pass 1 of track and park takes: decoded frames, a marker detector, a store
for the log's pictures.

Both pipelines (skygraph.paving.track, skygraph.parking.park) read the video once
through these protocols, so a test can hand them plain objects instead of a video
decoder, an OpenCV detector or an MCAP image spool.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from skygraph.frontend.types import FrameDetections


class Frame(Protocol):
    """A decoded video frame (skygraph.datasets.video.iter_frames gives them)."""

    frame: int
    """0-based index in the video."""
    stamp_ns: int
    """Time from the first frame, ns."""
    image: np.ndarray
    """BGR, as decoded."""


class Detector(Protocol):
    """Finds the markers of one frame (skygraph.frontend.markers.MarkerDetector,
    skygraph.frontend.roi_detection.RoiDetector)."""

    def detect(self, image: np.ndarray, frame: int, stamp_ns: int, known_ids) -> FrameDetections: ...


class ImageStore(Protocol):
    """Where pass 1 leaves the pictures the log will show (skygraph.logs.base.ImageSpool)."""

    def offer(self, frame: int, stamp_ns: int, image: np.ndarray) -> bool:
        """Keep this frame's picture if the log wants it; True when it was kept."""
        ...

    def jpeg(self, frame: int) -> bytes | None:
        """The kept picture of `frame`, None when it was not kept."""
        ...
