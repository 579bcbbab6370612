"""Pass 1 of `park`, written into DIR as it goes: a run killed at any moment keeps the frames it read.

While the video is read, `ParkJournal` writes, frame by frame, into the run's folder:

- run.mcap: the park log (skygraph.logs.park.ParkLog) of the scale method's view of
  each frame (the car where the roof marker puts it, the map as it grows, the
  picture), in zstd chunks as they fill: after a SIGKILL an MCAP reader reads it
  to its last complete chunk;
- vehicle.csv and distances.csv: the scale method's rows, flushed every few frames,
  each starting with `# partial: ...`.

Every file is listed partial in DIR/manifest.json. `close` finishes run.mcap (its
end record says partial); the run then writes the method's files over these, each
moved into place whole. The journal is also the run's ImageStore: `offer` encodes
the log's JPEGs, and `logged_images` reads them back for the final log.
"""

from __future__ import annotations

import time
from typing import Any, Mapping

import numpy as np

from skygraph.frontend.types import CameraModel, Vehicle
from skygraph.logs.base import ImageSchedule, LoggedImages, LogSettings, encode_log_image, logged_image_size
from skygraph.logs.park import ParkLog
from skygraph.outputs import GrowingCsv
from skygraph.parking.park import DISTANCE_COLUMNS, VEHICLE_COLUMNS, FrameRecord
from skygraph.rundir import RunFolder

#: Seconds between two hand-overs of pass 1's files to the OS (a chunk of run.mcap each).
FLUSH_PERIOD_S = 1.0

#: The first line of pass 1's CSVs.
PASS1_NOTE = ("pass 1 of the run, written as the video is read: the scale method's estimates of the frames read so "
              "far; the run's own estimates replace this file when it ends")


class ParkJournal:
    """Pass 1's files in `folder` (see the module docstring)."""

    def __init__(self, folder: RunFolder, camera: CameraModel, vehicle: Vehicle, settings: LogSettings,
                 frame_rate_hz: float, run_config: Mapping[str, Any], attachments: Mapping[str, bytes]):
        self._log_path = folder.path("run.mcap")
        self._log = ParkLog(self._log_path, camera, vehicle, "scale", frame_rate_hz, settings,
                            {**run_config, "pass": "1 (the scale method's view, written as the video is read)"},
                            attachments)
        folder.wrote("run.mcap", partial=True)
        self._size = logged_image_size(camera, settings)
        self._quality = settings.jpeg_quality
        self._schedule = ImageSchedule(settings.image_rate_hz, frame_rate_hz)
        self._base_ns = settings.base_time_ns
        self._pending: tuple[int, bytes] | None = None
        self._image_times_ns: dict[int, int] = {}
        self.failed = 0
        """Frames whose JPEG encoding failed (no image is logged for them)."""
        self._vehicle_csv = GrowingCsv(folder.path("vehicle.csv"), VEHICLE_COLUMNS, PASS1_NOTE)
        self._distances_csv = GrowingCsv(folder.path("distances.csv"), DISTANCE_COLUMNS, PASS1_NOTE)
        for name in ("vehicle.csv", "distances.csv"):
            folder.wrote(name, partial=True)
        self.closed = False
        self._flushed_at = time.monotonic()

    def offer(self, frame: int, stamp_ns: int, image: np.ndarray) -> bool:
        """Encode the frame's picture if the log's schedule wants one; True when it did."""
        if not self._schedule.due(stamp_ns):
            return False
        jpeg = encode_log_image(image, self._size, self._quality)
        if jpeg is None:
            self.failed += 1
            return False
        self._pending = (frame, jpeg)
        return True

    def jpeg(self, frame: int) -> bytes | None:
        raise RuntimeError("pass 1's pictures are read back with logged_images() once the journal is closed")

    def record(self, record: FrameRecord) -> None:
        """One frame kept by pass 1: into run.mcap (with the picture `offer` kept for it) and the CSVs."""
        jpeg = None
        if self._pending is not None and self._pending[0] == record.frame:
            jpeg = self._pending[1]
            self._image_times_ns[record.frame] = self._base_ns + int(record.stamp_ns)
        self._pending = None
        distances = [(spot, corner, d, float("nan"), seen) for spot, corner, d, seen in record.distances]
        self._log.frame(record, record.vehicle_xy_yaw, record.map_so_far if jpeg is not None else None, jpeg,
                        distances)
        t_s = record.stamp_ns * 1e-9
        if record.vehicle_xy_yaw is not None:
            self._vehicle_csv.row((t_s, record.frame, *record.vehicle_xy_yaw))
        for spot, corner, d, std, seen in distances:
            self._distances_csv.row((t_s, record.frame, spot, corner, d, std, int(seen)))
        if time.monotonic() - self._flushed_at >= FLUSH_PERIOD_S:
            self._flush()

    def _flush(self) -> None:
        """Hand run.mcap (a chunk) and the CSVs to the OS: what a SIGKILL leaves."""
        self._log.flush()
        self._vehicle_csv.flush()
        self._distances_csv.flush()
        self._flushed_at = time.monotonic()

    def close(self, interrupted: bool) -> None:
        """Finish run.mcap (summary, indexes; its end says partial) and close the CSVs."""
        if self.closed:
            return
        self.closed = True
        try:
            self._log.end(partial=True, reason="interrupted" if interrupted else "pass 1 only: the scale method")
            self._log.finish()
        finally:
            self._vehicle_csv.close()
            self._distances_csv.close()

    def logged_images(self) -> LoggedImages:
        """Pass 1's pictures, read back from run.mcap in video order (after `close`)."""
        return LoggedImages(self._log_path, self._image_times_ns)

    def __len__(self) -> int:
        return len(self._image_times_ns)
