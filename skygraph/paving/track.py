"""The `track` pipeline: video -> detections and per-frame PnP (pass 1) -> solve -> contract files and run.mcap.

1. `track_frames` streams the video once: markers, the per-frame PnP estimate
   (the pnp method's answer, the filter's measurement, the smoother's initial
   guess), the log's downscaled JPEGs into an ImageStore (pass 1's journal in DIR), and, for the
   smoother, the ground homographies of the frames with few feature markers
   (skygraph.paving.aids.GroundPairing). It keeps every FrameDetections and
   FrameEstimate (a few kB a frame), never a frame (the pairing keeps two).
   Ctrl-C ends it early with what it has (`TrackRun.partial`).
2. `solve_run` runs the method (skygraph.paving.solve) on what pass 1 kept, with the
   smoother's aids (homographies, GPS fixes); a partial run or a Ctrl-C during
   a slow solve falls back to pnp, and says so.
3. `write_outputs` (CSV, TUM) and `log_run` (run.mcap, in log-time order) read
   only the TrackSolution; `summary` adds the counts and times of each stage.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Protocol

import numpy as np

from skygraph.estimation.metrics import update_rate_hz
from skygraph.estimation.types import SmootherAids
from skygraph.frontend.pnp import FrameEstimate, PnPConfig, estimate_frame
from skygraph.frontend.types import CameraModel, FrameDetections, HomographyObservation, Site
from skygraph.outputs import write_camera_csv, write_features_csv, write_json, write_target_csv, write_tum
from skygraph.frames import Detector, Frame, ImageStore
from skygraph.timing import Stopwatch, Timing
from skygraph.paving.solve import (
    METHODS, SolvedFrame, SolveOptions, TrackSolution, absence_reason, pnp_solution, solve,
)

#: Methods whose solve is quick enough to run on what an interrupted pass 1 read.
QUICK_METHODS = ("pnp", "filter")


class Pairing(Protocol):
    """What pass 1 offers each frame for ground homographies (skygraph.paving.aids.GroundPairing)."""

    observations: list[HomographyObservation]

    def offer(self, detections: FrameDetections, image: np.ndarray) -> float: ...

    def counts(self) -> dict: ...


class FrameLog(Protocol):
    """Where a solved run is logged (skygraph.logs.track.RunLog writes run.mcap)."""

    def frame(self, detections: FrameDetections, measured: FrameEstimate, solved: SolvedFrame,
              jpeg: bytes | None = None, timings_s: dict[str, float] | None = None) -> None: ...

    def warn(self, text: str) -> None: ...

    def end(self, partial: bool = False, reason: str = "", features=()) -> None: ...


@dataclass(frozen=True)
class TrackOptions:
    method: str = "pnp"
    """Estimation method; one of skygraph.paving.solve.METHODS."""
    plane_z0: bool = False
    """Intersect target rays with z = 0 instead of the marker's height (the paper's way; pnp only)."""
    pnp: PnPConfig = field(default_factory=PnPConfig)
    solve: SolveOptions = field(default_factory=SolveOptions)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if self.plane_z0 and self.method != "pnp":
            raise ValueError(f"plane_z0: the paper's z = 0 intersection is for the pnp method only, got "
                             f"method {self.method} (it would bias the measurements the {self.method} uses)")


@dataclass(frozen=True)
class TrackRun:
    """What pass 1 kept of the video."""

    detections: tuple[FrameDetections, ...]
    """One per frame read, in video order."""
    estimates: tuple[FrameEstimate, ...]
    """The per-frame PnP estimate of each frame read."""
    timings_s: tuple[tuple[tuple[str, float], ...], ...]
    """Per frame read, (stage, seconds) of detect, estimate and (when an image was kept) jpeg."""
    frame_rate_hz: float
    """The video's nominal frame rate (R of Equation 5)."""
    timing: Timing
    partial: bool = False
    """True when Ctrl-C ended pass 1 before the end of the video."""
    homographies: tuple[HomographyObservation, ...] = ()
    """Ground homographies between frames read (when pass 1 was given a pairing)."""
    homography_counts: dict | None = None
    """The pairing's counts (skygraph.paving.aids.GroundPairing.counts), None without one."""

    @property
    def frames_read(self) -> int:
        return len(self.estimates)


def options_record(options: TrackOptions) -> dict:
    """The options that shaped the estimates, for run.mcap's metadata (JSON-ready):
    PnP's always, the filter's or the smoother's when that method ran."""
    from dataclasses import asdict

    record = {"method": options.method, "plane_z0": options.plane_z0, "pnp": asdict(options.pnp)}
    if options.method == "filter":
        record.update(rts=options.solve.rts, marker_height_sigma_m=options.solve.marker_height_sigma_m,
                      filter=asdict(options.solve.filter))
    elif options.method == "smoother":
        record["smoother"] = asdict(options.solve.smoother)
    return record


def track_frames(
    frames: Iterable[Frame],
    detector: Detector,
    camera: CameraModel,
    site: Site,
    options: TrackOptions,
    frame_rate_hz: float,
    total_frames: int | None = None,
    images: ImageStore | None = None,
    pairing: Pairing | None = None,
    progress: bool | None = None,
) -> TrackRun:
    """Pass 1 over `frames`: detections and per-frame PnP for each, and the frame offered
    to `images` and to `pairing`; an `images` with a `record` method (a
    skygraph.paving.journal.Pass1Journal) gets each frame's detections, estimate and
    stage times as well. Ctrl-C stops it: the run so far comes back with partial=True.
    `progress`: a progress bar on stderr (None: when it is a terminal)."""
    from tqdm import tqdm

    known_ids = site.known_ids()
    record = getattr(images, "record", None)
    # One append per frame: a Ctrl-C can never leave a frame half recorded.
    rows: list[tuple[FrameDetections, FrameEstimate, tuple[tuple[str, float], ...]]] = []
    clock = Stopwatch()
    partial = False
    cameras = 0
    progress_bar = tqdm(total=total_frames or None, unit="frame", desc="track", file=sys.stderr,
                        disable=_tqdm_disable(progress), dynamic_ncols=True)
    try:
        for video_frame in frames:
            started = time.perf_counter()
            # A frame from skygraph.paving.frames comes with its markers, found in another thread.
            found = getattr(video_frame, "detections", None)
            if found is None:
                found = detector.detect(video_frame.image, video_frame.frame, video_frame.stamp_ns, known_ids)
            detected = time.perf_counter()
            detect_s = getattr(video_frame, "detect_s", detected - started)
            estimate = estimate_frame(found, camera, site, options.pnp, options.plane_z0)
            estimated = time.perf_counter()
            stages = (("detect", detect_s), ("estimate", estimated - detected))
            if images is not None and images.offer(video_frame.frame, video_frame.stamp_ns, video_frame.image):
                stages += (("jpeg", time.perf_counter() - estimated),)
            if pairing is not None:
                stages += (("homography", pairing.offer(found, video_frame.image)),)
            if record is not None:
                record(found, estimate, stages)
            rows.append((found, estimate, stages))
            cameras += estimate.camera.ok
            progress_bar.update(1)
            if len(rows) % 25 == 0:
                progress_bar.set_postfix(camera=f"{cameras}/{len(rows)}", refresh=False)
    except KeyboardInterrupt:
        partial = True
    finally:
        progress_bar.close()
        close = getattr(frames, "close", None)
        if close is not None:
            close()  # releases the video decoder now, not whenever the generator is collected
    homographies: tuple[HomographyObservation, ...] = ()
    if pairing is not None and rows:
        # A Ctrl-C inside offer() may leave a pair to a frame that was never recorded.
        last = rows[-1][0].frame
        homographies = tuple(h for h in pairing.observations if h.frame_b <= last)
    return TrackRun(tuple(r[0] for r in rows), tuple(r[1] for r in rows), tuple(r[2] for r in rows), frame_rate_hz,
                    clock.read(), partial, homographies, None if pairing is None else pairing.counts())


def solve_run(run: TrackRun, camera: CameraModel, site: Site, options: TrackOptions,
              aids: SmootherAids | None = None) -> tuple[TrackSolution, Timing]:
    """The method's solution of what pass 1 read, and how long it took. A partial run
    is solved only by a quick method (pnp, filter); a slow one (the smoother) gives way
    to pnp then, as it does when Ctrl-C stops it. The smoother gets `aids` (GPS
    fixes) and the run's homographies. Raises ValueError on inconsistent input (see
    skygraph.paving.solve.solve); KeyboardInterrupt only from the pnp fallback itself."""
    clock = Stopwatch()
    if run.partial and options.method not in QUICK_METHODS:
        solution = pnp_solution(run.estimates, site, options.method,
                                f"interrupted after {run.frames_read} frames: the {options.method} is not run on a "
                                f"partial flight; these are the per-frame pnp estimates")
        return solution, clock.read()
    aids = SmootherAids() if aids is None else aids
    if run.homographies:
        from dataclasses import replace

        aids = replace(aids, homographies=aids.homographies + run.homographies)
    try:
        solution = solve(options.method, run.detections, run.estimates, camera, site, options.solve, aids)
    except KeyboardInterrupt:
        solution = pnp_solution(run.estimates, site, options.method,
                                f"interrupted during the {options.method} solve; these are the per-frame pnp estimates",
                                interrupted=True)
    return solution, clock.read()


def log_run(log: FrameLog, run: TrackRun, solution: TrackSolution, images: ImageStore | None = None,
            interrupted: bool = False, progress: bool | None = None, reason: str = "interrupted") -> None:
    """Every frame of the run into `log`, in video (so log-time) order, then its end
    (partial, with `reason`, when the run or its solve was interrupted). `progress`: a
    progress bar on stderr (None: when it is a terminal)."""
    from tqdm import tqdm

    if len(solution.frames) != run.frames_read:
        raise ValueError(f"solution: expected {run.frames_read} frames, got {len(solution.frames)}")
    rows = zip(run.detections, run.estimates, solution.frames, run.timings_s)
    for k, (detections, measured, solved, stages) in enumerate(
            tqdm(rows, total=run.frames_read, unit="frame", desc="log", file=sys.stderr,
                 disable=_tqdm_disable(progress), dynamic_ncols=True)):
        log.frame(detections, measured, solved, None if images is None else images.jpeg(detections.frame),
                  dict(stages))
        if k == 0 and solution.fallback_reason:
            log.warn(f"{solution.requested} gave no estimates: {solution.fallback_reason}")
        if k == 0 and rejected_warning(solution):
            log.warn(rejected_warning(solution))
    if run.partial or interrupted:
        log.end(partial=True, reason=reason, features=solution.features)
    else:
        log.end(features=solution.features)


def _tqdm_disable(progress: bool | None) -> bool | None:
    """tqdm's `disable` for a progress wish: None leaves it to tqdm (off unless stderr is a terminal)."""
    return None if progress is None else not progress


def rejected_warning(solution: TrackSolution) -> str:
    """The smoother's consistency gate in words ("" when it left nothing out)."""
    rejected = solution.details.get("rejected", ())
    if not rejected:
        return ""
    shown = ", ".join(f"id {r['marker_id']} in frame {r['frame']}" for r in rejected[:5])
    more = solution.details["rejected_detections"] - min(5, len(rejected))
    return (f"{solution.details['rejected_detections']} detections inconsistent with the rest of the flight left out "
            f"(misread or misplaced markers): {shown}" + (f" and {more} more" if more > 0 else ""))


def summary(run: TrackRun, solution: TrackSolution, site: Site, options: TrackOptions,
            timings: dict[str, Timing], sources: dict[str, str] | None = None, aids: dict | None = None) -> dict:
    """summary.json: the method's counts and Equation 5 update rates (Hz) from the frames
    with an estimate, why the others have none, what pass 1 measured, the aids
    (`aids`: GPS joins as the caller reports them; the homography counts of pass 1),
    and the wall and CPU time of each stage (`timings`: stage name -> Timing)."""
    missing: dict[str, Counter] = {"camera": Counter(), **{t.name: Counter() for t in site.targets}}
    for measured, solved in zip(run.estimates, solution.frames):
        if solved.camera is None:
            missing["camera"][absence_reason(measured.camera.reason, "", solution.label)] += 1
        status = solved.target_status or ("",) * len(site.targets)
        for target, answer, word in zip(measured.targets, solved.targets, status):
            if answer is None:
                missing[target.name][absence_reason(target.reason, word, solution.label)] += 1
    frames_with = {t.name: solution.frames_with_target(k) for k, t in enumerate(site.targets)}
    camera_ok = [e.camera for e in run.estimates if e.camera.ok]

    def rate(count: int) -> float:
        return update_rate_hz(count, run.frames_read, run.frame_rate_hz)

    rms = [c.reprojection_rms_px for c in camera_ok]
    wall = sum(t.wall_s for t in timings.values())
    cpu = sum(t.cpu_s for t in timings.values())
    aid_record = dict(aids or {})
    if run.homography_counts is not None:
        aid_record["homographies"] = run.homography_counts
    return {
        "method": options.method,
        **({"rts": options.solve.rts} if options.method == "filter" else {}),
        "estimates_from": solution.label,
        **({"fallback": solution.fallback_reason} if solution.fallback_reason else {}),
        "plane_z0": options.plane_z0,
        "partial": run.partial or solution.interrupted,
        **({"interrupted": "pass 1" if run.partial else "solve"} if run.partial or solution.interrupted else {}),
        **({"sources": sources} if sources else {}),
        "frames_read": run.frames_read,
        "frame_rate_hz": run.frame_rate_hz,
        "frames_with_camera": solution.frames_with_camera,
        "frames_with_estimate": frames_with,
        "update_rate_hz": {"camera": rate(solution.frames_with_camera),
                           **{name: rate(n) for name, n in frames_with.items()}},
        "missing": {name: dict(counts.most_common()) for name, counts in missing.items()},
        "pnp": {
            "frames_with_camera": len(camera_ok),
            "frames_with_estimate": {t.name: sum(e.targets[k].ok for e in run.estimates)
                                     for k, t in enumerate(site.targets)},
        },
        **({"aids": aid_record} if aid_record else {}),
        **({"solver": dict(solution.details)} if solution.details else {}),
        "reprojection_rms_px_median": float(np.median(rms)) if rms else None,
        "feature_markers_used_mean": float(np.mean([c.markers_used for c in camera_ok])) if camera_ok else None,
        "timings": {name: t.as_dict() for name, t in timings.items()},
        "wall_time_s": round(wall, 3),
        "cpu_time_s": round(cpu, 3),
        "frames_per_second_processed": round(run.frames_read / wall, 2) if wall > 0 else None,
    }


def write_outputs(out_dir: str | Path, solution: TrackSolution, site: Site,
                  video_start_utc_ns: int | None = None) -> None:
    """DIR/<target>.csv and .tum for every target (header only when never estimated),
    DIR/camera.csv, and DIR/features.csv when the method estimated the feature markers
    (the smoother), from the solution. Frames without an estimate are left out; a std
    cell is empty where the method states no 1-sigma. With the video's UTC start
    (nanoseconds since the Unix epoch), the CSVs end with a `utc` column."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cameras = [f for f in solution.frames if f.camera is not None]
    write_camera_csv(
        out / "camera.csv",
        np.array([f.stamp_ns * 1e-9 for f in cameras]),
        np.array([f.frame for f in cameras], dtype=int),
        np.array([f.camera.site_T_cam for f in cameras]).reshape(-1, 4, 4),
        video_start_utc_ns,
    )
    no_std = np.full(3, np.nan)
    for index, target in enumerate(site.targets):
        found = [f for f in solution.frames if f.targets[index] is not None]
        t_s = np.array([f.stamp_ns * 1e-9 for f in found])
        position = np.array([f.targets[index].site_t_target for f in found]).reshape(-1, 3)
        std = np.array([no_std if f.targets[index].std_m is None else f.targets[index].std_m for f in found])
        write_target_csv(out / f"{target.name}.csv", t_s, [f.frame for f in found], position, std.reshape(-1, 3),
                         video_start_utc_ns)
        write_tum(out / f"{target.name}.tum", t_s, position)
    if solution.features:
        write_features_csv(out / "features.csv", solution.features)


def write_summary(out_dir: str | Path, data: dict) -> None:
    write_json(Path(out_dir) / "summary.json", data)
