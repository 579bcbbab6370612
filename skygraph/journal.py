"""What the pass-1 journals of track and park share: a run's log and CSVs written into its
folder as the video is read (skygraph.paving.journal, skygraph.parking.journal).

`Journal` owns the log (a skygraph.logs.base.RunLog writing DIR/run.mcap), the log's
pictures (PendingImages: encoded as frames come, logged with them, read back later)
and the CSVs that grow a row at a time. Every `FLUSH_PERIOD_S` it hands them all to
the OS (a chunk of run.mcap each time), so a run killed at any moment leaves what it
had read until then. `close` finishes run.mcap, its end record saying partial: pass
1's estimates are never the run's last word.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from skygraph.logs.base import LoggedImages, PendingImages, RunLog
from skygraph.outputs import GrowingCsv
from skygraph.rundir import RunFolder, held_interrupts

#: Seconds between two hand-overs of pass 1's files to the OS (a chunk of run.mcap each).
FLUSH_PERIOD_S = 1.0


class Journal:
    """A pipeline's pass-1 files (see the module docstring); a subclass adds `record`,
    which logs a frame (with `take_image`) and calls `maybe_flush`. It is also the run's
    ImageStore: `offer` encodes the log's pictures."""

    def __init__(self, folder: RunFolder, log: RunLog, images: PendingImages, growing: Sequence[GrowingCsv]):
        self._log_path = folder.path("run.mcap")
        self._log = log
        self._images = images
        self._growing = tuple(growing)
        for name in ("run.mcap", *(g.path.name for g in self._growing)):
            folder.wrote(name, partial=True)
        self.closed = False
        self._flushed_at = time.monotonic()

    def offer(self, frame: int, stamp_ns: int, image: np.ndarray) -> bool:
        """Encode the frame's picture if the log's schedule wants one; True when it did."""
        return self._images.offer(frame, stamp_ns, image)

    def jpeg(self, frame: int) -> bytes | None:
        raise RuntimeError("pass 1's pictures are read back with logged_images() once the journal is closed")

    @property
    def failed(self) -> int:
        """Frames whose JPEG encoding failed (no image is logged for them)."""
        return self._images.failed

    def take_image(self, frame: int, stamp_ns: int) -> bytes | None:
        """The picture `offer` kept for this frame, for the log (None when none)."""
        return self._images.take(frame, stamp_ns)

    def maybe_flush(self) -> None:
        """Hand run.mcap (a chunk) and the CSVs to the OS if FLUSH_PERIOD_S has passed."""
        if time.monotonic() - self._flushed_at >= FLUSH_PERIOD_S:
            self._log.flush()
            for growing in self._growing:
                growing.flush()
            self._flushed_at = time.monotonic()

    def close(self, interrupted: bool, reason: str) -> None:
        """Finish run.mcap (summary, indexes; its end says partial, with `reason`, or
        "interrupted") and close the CSVs."""
        if self.closed:
            return
        self.closed = True
        try:
            with held_interrupts():  # a Ctrl-C now would leave run.mcap without its summary
                self._log.end(partial=True, reason="interrupted" if interrupted else reason)
                self._log.finish()
        finally:
            for growing in self._growing:
                growing.close()

    def logged_images(self) -> LoggedImages:
        """Pass 1's pictures, read back from run.mcap in video order (after `close`)."""
        return self._images.logged_images(self._log_path)

    def __len__(self) -> int:
        return len(self._images)
