"""The `track` pipeline: video frames -> marker detections -> per-frame estimates -> contract files.

Only the per-frame PnP method of the paving paper exists so far. The loop
keeps every FrameEstimate, so an interrupted run can still write what it did
(`TrackInterrupted` carries it); the CSV/TUM/JSON files are written by
`write_outputs` through `skygraph.outputs`.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Protocol

import numpy as np

from estimation.metrics import update_rate_hz
from frontend.pnp import FrameEstimate, PnPConfig, estimate_frame
from frontend.types import CameraModel, FrameDetections, Site
from skygraph.outputs import write_camera_csv, write_json, write_target_csv, write_tum

METHODS = ("pnp",)


class Detector(Protocol):
    def detect(self, image: np.ndarray, frame: int, stamp_ns: int, known_ids) -> FrameDetections: ...


class Frame(Protocol):
    frame: int
    stamp_ns: int
    image: np.ndarray


class FrameLog(Protocol):
    """Where a run is logged as it goes (skygraph.mcap_log.RunLog writes run.mcap)."""

    def frame(self, image: np.ndarray, detections: FrameDetections, estimate: FrameEstimate,
              timings_s: dict[str, float]) -> None: ...

    def end(self, partial: bool = False, reason: str = "") -> None: ...


@dataclass(frozen=True)
class TrackOptions:
    method: str = "pnp"
    """Estimation method; one of METHODS."""
    plane_z0: bool = False
    """Intersect target rays with z = 0 instead of the marker's height (the paper's way)."""
    pnp: PnPConfig = field(default_factory=PnPConfig)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")


@dataclass(frozen=True)
class TrackRun:
    """What one run of the pipeline produced."""

    estimates: tuple[FrameEstimate, ...]
    """One per frame read, in video order."""
    frames_read: int
    frame_rate_hz: float
    """The video's nominal frame rate (R of Equation 5)."""
    wall_time_s: float
    cpu_time_s: float
    partial: bool = False
    """True when the run was interrupted before the end of the video."""


class TrackInterrupted(KeyboardInterrupt):
    """Ctrl-C during tracking; `run` holds the frames processed so far."""

    def __init__(self, run: TrackRun):
        super().__init__("interrupted")
        self.run = run


def track_frames(
    frames: Iterable[Frame],
    detector: Detector,
    camera: CameraModel,
    site: Site,
    options: TrackOptions,
    frame_rate_hz: float,
    total_frames: int | None = None,
    log: FrameLog | None = None,
) -> TrackRun:
    """Run the per-frame method over frames; raises TrackInterrupted on Ctrl-C.
    `log`, when given, is told about every frame and about the end of the run."""
    from tqdm import tqdm

    known_ids = site.known_ids()
    estimates: list[FrameEstimate] = []
    wall0, cpu0 = time.perf_counter(), time.process_time()

    def result(partial: bool) -> TrackRun:
        return TrackRun(tuple(estimates), len(estimates), frame_rate_hz,
                        time.perf_counter() - wall0, time.process_time() - cpu0, partial)

    progress = tqdm(total=total_frames or None, unit="frame", desc="track", file=sys.stderr, disable=None,
                    dynamic_ncols=True)
    try:
        for video_frame in frames:
            started = time.perf_counter()
            detections = detector.detect(video_frame.image, video_frame.frame, video_frame.stamp_ns, known_ids)
            detected = time.perf_counter()
            estimates.append(estimate_frame(detections, camera, site, options.pnp, options.plane_z0))
            if log is not None:
                log.frame(video_frame.image, detections, estimates[-1],
                          {"detect": detected - started, "estimate": time.perf_counter() - detected})
            progress.update(1)
            if len(estimates) % 25 == 0:
                progress.set_postfix(camera=f"{sum(e.camera.ok for e in estimates)}/{len(estimates)}", refresh=False)
    except KeyboardInterrupt:
        if log is not None:
            log.end(partial=True, reason="interrupted")
        raise TrackInterrupted(result(partial=True)) from None
    finally:
        progress.close()
    if log is not None:
        log.end()
    return result(partial=False)


def summary(run: TrackRun, site: Site, options: TrackOptions, sources: dict[str, str] | None = None) -> dict:
    """summary.json: counts, Equation 5 update rates (Hz), times, and why frames lack an estimate."""
    camera_ok = [e.camera for e in run.estimates if e.camera.ok]
    frames_with = {t.name: 0 for t in site.targets}
    missing: dict[str, Counter] = {"camera": Counter(e.camera.reason for e in run.estimates if not e.camera.ok)}
    for t in site.targets:
        missing[t.name] = Counter()
    for estimate in run.estimates:
        for target in estimate.targets:
            if target.ok:
                frames_with[target.name] += 1
            else:
                missing[target.name][target.reason] += 1

    def rate(count: int) -> float:
        return update_rate_hz(count, run.frames_read, run.frame_rate_hz)

    rms = [c.reprojection_rms_px for c in camera_ok]
    return {
        "method": options.method,
        "plane_z0": options.plane_z0,
        "partial": run.partial,
        **({"sources": sources} if sources else {}),
        "frames_read": run.frames_read,
        "frame_rate_hz": run.frame_rate_hz,
        "frames_with_camera": len(camera_ok),
        "frames_with_estimate": frames_with,
        "update_rate_hz": {"camera": rate(len(camera_ok)), **{name: rate(n) for name, n in frames_with.items()}},
        "missing": {name: dict(counts.most_common()) for name, counts in missing.items()},
        "reprojection_rms_px_median": float(np.median(rms)) if rms else None,
        "feature_markers_used_mean": float(np.mean([c.markers_used for c in camera_ok])) if camera_ok else None,
        "wall_time_s": round(run.wall_time_s, 3),
        "cpu_time_s": round(run.cpu_time_s, 3),
        "frames_per_second_processed": round(run.frames_read / run.wall_time_s, 2) if run.wall_time_s > 0 else None,
    }


def write_outputs(out_dir: str | Path, run: TrackRun, site: Site, options: TrackOptions,
                  sources: dict[str, str] | None = None) -> None:
    """DIR/<target>.csv and .tum for every target (header only when never estimated),
    DIR/camera.csv and DIR/summary.json. Frames without an estimate are left out."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cameras = [e.camera for e in run.estimates if e.camera.ok]
    write_camera_csv(
        out / "camera.csv",
        np.array([c.stamp_ns * 1e-9 for c in cameras]),
        np.array([c.frame for c in cameras], dtype=int),
        np.array([c.world_T_cam for c in cameras]).reshape(-1, 4, 4),
    )
    for index, target in enumerate(site.targets):
        found = [e.targets[index] for e in run.estimates if e.targets[index].ok]
        t_s = np.array([f.stamp_ns * 1e-9 for f in found])
        position = np.array([f.site_t_target for f in found]).reshape(-1, 3)
        # The per-frame method states no uncertainty: the std cells stay empty.
        write_target_csv(out / f"{target.name}.csv", t_s, [f.frame for f in found], position,
                         np.full((len(found), 3), np.nan))
        write_tum(out / f"{target.name}.tum", t_s, position)
    write_json(out / "summary.json", summary(run, site, options, sources))
