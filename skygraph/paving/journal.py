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
The journal is also the run's ImageStore (skygraph.journal.Journal): `offer`
encodes the log's JPEGs, and `logged_images` reads them back for the final log.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from skygraph.frontend.pnp import FrameEstimate
from skygraph.frontend.types import CameraModel, FrameDetections, Site
from skygraph.journal import Journal
from skygraph.logs.base import LogSettings, PendingImages
from skygraph.logs.track import open_run_log
from skygraph.outputs import CAMERA_COLUMNS, TARGET_COLUMNS, GrowingCsv, quaternion_xyzw, tum_line
from skygraph.paving.solve import pnp_frame
from skygraph.rundir import RunFolder

#: The first line of pass 1's CSVs and TUMs.
PASS1_NOTE = ("pass 1 of the run, written as the video is read: per-frame pnp estimates of the frames read so far; "
              "the run's own estimates replace this file when it ends")


class Pass1Journal(Journal):
    """Pass 1's files in `folder` (see the module docstring)."""

    def __init__(self, folder: RunFolder, camera: CameraModel, site: Site, settings: LogSettings,
                 frame_rate_hz: float, run_config: Mapping[str, Any], attachment_paths: Mapping[str, Path]):
        log = open_run_log(folder.path("run.mcap"), camera, site, "pnp", frame_rate_hz, settings,
                           {**run_config, "pass": "1 (per-frame pnp estimates, written as the video is read)"},
                           attachment_paths)
        self._camera_csv = GrowingCsv(folder.path("camera.csv"), CAMERA_COLUMNS, PASS1_NOTE)
        self._target_csvs = [GrowingCsv(folder.path(f"{t.name}.csv"), TARGET_COLUMNS, PASS1_NOTE) for t in site.targets]
        self._target_tums = [GrowingCsv(folder.path(f"{t.name}.tum"), (), PASS1_NOTE) for t in site.targets]
        super().__init__(folder, log, PendingImages(camera, settings, frame_rate_hz),
                         (self._camera_csv, *self._target_csvs, *self._target_tums))

    def record(self, detections: FrameDetections, estimate: FrameEstimate, stages) -> None:
        """One frame read: into run.mcap (with the picture `offer` kept for it) and the CSVs."""
        solved = pnp_frame(estimate)
        self._log.frame(detections, estimate, solved, self.take_image(detections.frame, detections.stamp_ns),
                        dict(stages))
        t_s = solved.stamp_ns * 1e-9
        if solved.camera is not None:
            site_T_cam = solved.camera.site_T_cam
            self._camera_csv.row((t_s, solved.frame, *site_T_cam[:3, 3], *quaternion_xyzw(site_T_cam[:3, :3])))
        for target, csv, tum in zip(solved.targets, self._target_csvs, self._target_tums):
            if target is not None:
                csv.row((t_s, solved.frame, *target.site_t_target, None, None, None))
                tum.line(tum_line(t_s, target.site_t_target))
        self.maybe_flush()

    def close(self, interrupted: bool, reason: str = "pass 1 only: per-frame pnp estimates") -> None:
        super().close(interrupted, reason)
