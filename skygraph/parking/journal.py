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
moved into place whole. The journal is also the run's ImageStore
(skygraph.journal.Journal): `offer` encodes the log's JPEGs, and `logged_images`
reads them back for the final log.
"""

from __future__ import annotations

from typing import Any, Mapping

from skygraph.frontend.types import CameraModel, Vehicle
from skygraph.journal import Journal
from skygraph.logs.base import LogSettings, PendingImages
from skygraph.logs.park import ParkLog
from skygraph.outputs import GrowingCsv
from skygraph.parking.park import DISTANCE_COLUMNS, VEHICLE_COLUMNS, FrameRecord
from skygraph.rundir import RunFolder

#: The first line of pass 1's CSVs.
PASS1_NOTE = ("pass 1 of the run, written as the video is read: the scale method's estimates of the frames read so "
              "far; the run's own estimates replace this file when it ends")


class ParkJournal(Journal):
    """Pass 1's files in `folder` (see the module docstring)."""

    def __init__(self, folder: RunFolder, camera: CameraModel, vehicle: Vehicle, settings: LogSettings,
                 frame_rate_hz: float, run_config: Mapping[str, Any], attachments: Mapping[str, bytes]):
        log = ParkLog(folder.path("run.mcap"), camera, vehicle, "scale", frame_rate_hz, settings,
                      {**run_config, "pass": "1 (the scale method's view, written as the video is read)"}, attachments)
        self._vehicle_csv = GrowingCsv(folder.path("vehicle.csv"), VEHICLE_COLUMNS, PASS1_NOTE)
        self._distances_csv = GrowingCsv(folder.path("distances.csv"), DISTANCE_COLUMNS, PASS1_NOTE)
        super().__init__(folder, log, PendingImages(camera, settings, frame_rate_hz),
                         (self._vehicle_csv, self._distances_csv))

    def record(self, record: FrameRecord) -> None:
        """One frame kept by pass 1: into run.mcap (with the picture `offer` kept for it) and the CSVs."""
        jpeg = self.take_image(record.frame, record.stamp_ns)
        distances = [(spot, corner, d, float("nan"), seen) for spot, corner, d, seen in record.distances]
        self._log.frame(record, record.vehicle_xy_yaw, record.map_so_far if jpeg is not None else None, jpeg,
                        distances)
        t_s = record.stamp_ns * 1e-9
        if record.vehicle_xy_yaw is not None:
            self._vehicle_csv.row((t_s, record.frame, *record.vehicle_xy_yaw))
        for spot, corner, d, std, seen in distances:
            self._distances_csv.row((t_s, record.frame, spot, corner, d, std, int(seen)))
        self.maybe_flush()

    def close(self, interrupted: bool, reason: str = "pass 1 only: the scale method") -> None:
        super().close(interrupted, reason)
