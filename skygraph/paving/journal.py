"""Pass 1 of `track`, written into DIR as it goes: a run killed at any moment keeps the frames it read.

While the video is read, `Pass1Journal` writes, frame by frame, into the run's folder:

- run.mcap: the track log (skygraph.logs.track.TrackLog) with each frame's markers,
  its per-frame pnp estimates and its picture, in zstd chunks as they fill: after a
  SIGKILL an MCAP reader reads it to its last complete chunk;
- camera.csv, <target>.csv and <target>.tum: the per-frame pnp estimates, a row per
  frame, flushed every few frames, each starting with `# partial: ...`.

Every file is listed partial in DIR/manifest.json. `close` finishes run.mcap (its
end record says partial: these are pass 1's estimates, not the method's); the
run then writes the method's files over these, each moved into place whole.
The journal is also the run's ImageStore: `offer` encodes the log's JPEGs, and
`logged_images` reads them back for the final log.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from skygraph.frontend.pnp import FrameEstimate
from skygraph.frontend.types import CameraModel, FrameDetections, Site
from skygraph.logs.base import ImageSchedule, LoggedImages, LogSettings, encode_log_image, logged_image_size
from skygraph.logs.track import open_run_log
from skygraph.outputs import CAMERA_COLUMNS, TARGET_COLUMNS, GrowingCsv, quaternion_xyzw, tum_line
from skygraph.paving.solve import pnp_frame
from skygraph.rundir import RunFolder

#: Seconds between two hand-overs of pass 1's files to the OS (a chunk of run.mcap each).
FLUSH_PERIOD_S = 1.0

#: The first line of pass 1's CSVs and TUMs.
PASS1_NOTE = ("pass 1 of the run, written as the video is read: per-frame pnp estimates of the frames read so far; "
              "the run's own estimates replace this file when it ends")


class Pass1Journal:
    """Pass 1's files in `folder` (see the module docstring)."""

    def __init__(self, folder: RunFolder, camera: CameraModel, site: Site, settings: LogSettings,
                 frame_rate_hz: float, run_config: Mapping[str, Any], attachment_paths: Mapping[str, Path]):
        self._folder = folder
        self._site = site
        self._log_path = folder.path("run.mcap")
        self._log = open_run_log(self._log_path, camera, site, "pnp", frame_rate_hz, settings,
                                 {**run_config, "pass": "1 (per-frame pnp estimates, written as the video is read)"},
                                 attachment_paths)
        folder.wrote("run.mcap", partial=True)
        self._size = logged_image_size(camera, settings)
        self._quality = settings.jpeg_quality
        self._schedule = ImageSchedule(settings.image_rate_hz, frame_rate_hz)
        self._base_ns = settings.base_time_ns
        self._pending: tuple[int, bytes] | None = None
        self._image_times_ns: dict[int, int] = {}
        self.failed = 0
        """Frames whose JPEG encoding failed (no image is logged for them)."""
        self._camera_csv = GrowingCsv(folder.path("camera.csv"), CAMERA_COLUMNS, PASS1_NOTE)
        self._target_csvs = [GrowingCsv(folder.path(f"{t.name}.csv"), TARGET_COLUMNS, PASS1_NOTE) for t in site.targets]
        self._target_tums = [GrowingCsv(folder.path(f"{t.name}.tum"), (), PASS1_NOTE) for t in site.targets]
        for name in ["camera.csv", *(f"{t.name}{s}" for t in site.targets for s in (".csv", ".tum"))]:
            folder.wrote(name, partial=True)
        self.closed = False
        self._flushed_at = time.monotonic()

    # -- the ImageStore side -------------------------------------------------------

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

    # -- pass 1's frames -------------------------------------------------------------

    def record(self, detections: FrameDetections, estimate: FrameEstimate, stages) -> None:
        """One frame read: into run.mcap (with the picture `offer` kept for it) and the CSVs."""
        jpeg = None
        if self._pending is not None and self._pending[0] == detections.frame:
            jpeg = self._pending[1]
            self._image_times_ns[detections.frame] = self._base_ns + int(detections.stamp_ns)
        self._pending = None
        solved = pnp_frame(estimate)
        self._log.frame(detections, estimate, solved, jpeg, dict(stages))
        t_s = solved.stamp_ns * 1e-9
        if solved.camera is not None:
            site_T_cam = solved.camera.site_T_cam
            self._camera_csv.row((t_s, solved.frame, *site_T_cam[:3, 3], *quaternion_xyzw(site_T_cam[:3, :3])))
        for target, csv, tum in zip(solved.targets, self._target_csvs, self._target_tums):
            if target is not None:
                csv.row((t_s, solved.frame, *target.site_t_target, None, None, None))
                tum.line(tum_line(t_s, target.site_t_target))
        if time.monotonic() - self._flushed_at >= FLUSH_PERIOD_S:
            self._flush()

    def _flush(self) -> None:
        """Hand run.mcap (a chunk) and the CSVs to the OS: what a SIGKILL leaves."""
        self._log.flush()
        for growing in (self._camera_csv, *self._target_csvs, *self._target_tums):
            growing.flush()
        self._flushed_at = time.monotonic()

    def close(self, interrupted: bool) -> None:
        """Finish run.mcap (summary, indexes; its end says partial) and close the CSVs."""
        if self.closed:
            return
        self.closed = True
        try:
            reason = "interrupted" if interrupted else "pass 1 only: per-frame pnp estimates"
            self._log.end(partial=True, reason=reason)
            self._log.finish()
        finally:
            for growing in (self._camera_csv, *self._target_csvs, *self._target_tums):
                growing.close()

    def logged_images(self) -> LoggedImages:
        """Pass 1's pictures, read back from run.mcap in video order (after `close`)."""
        return LoggedImages(self._log_path, self._image_times_ns)

    def __len__(self) -> int:
        return len(self._image_times_ns)
