"""`run_track`: one TrackRequest through the track pipeline, its files written in DIR.

1. The inputs are read and checked before the video is: camera.yaml, site.yaml,
   the video's size, the detector settings, the GPS logs and the SRT; a problem
   raises SkygraphError naming its file.
2. Pass 1 (skygraph.paving.track.track_frames) reads the video once, its frames
   decoded and searched ahead in threads (skygraph.paving.frames) unless
   `full_frame`; then the method solves (solve_run) with the smoother's aids.
3. The CSVs, TUMs, run.mcap, summary.json and the QC files are written into a
   staging directory and moved into DIR together (skygraph.outputs.StagedOutputs),
   so DIR holds one whole run; report.html is written from them afterwards.

Ctrl-C (or SIGTERM) during pass 1 or while run.mcap is written ends the run with
what it read: every file is written, marked partial, and the outcome says so.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skygraph.config import load_camera, load_site
from skygraph.config.detector import load_detector_config
from skygraph.datasets import video as video_io
from skygraph.errors import ConfigError, InputError, collect_warnings, sigterm_as_interrupt, warn
from skygraph.estimation.metrics import update_rate_hz
from skygraph.estimation.types import SmootherAids, SmootherOptions
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.roi_detection import RoiDetector
from skygraph.logs.track import ImageSpool, open_run_log
from skygraph.outputs import StagedOutputs
from skygraph.paving import track
from skygraph.paving.aids import (
    GroundPairing, PairingConfig, homography_config, join_fixes, load_drone_log, load_target_log, log_offset_ns,
)
from skygraph.paving.frames import FramePipeline
from skygraph.paving.qc import write_qc
from skygraph.paving.request import TrackRequest
from skygraph.paving.solve import SolveOptions
from skygraph.timing import Stopwatch

#: Feature markers narrower than this (pixels, the median side) give corners too noisy
#: for centimetres: the drone is too high for the markers' size.
SMALL_MARKER_PX = 12.0

#: summary.json's words for the per-frame PnP's status of a frame without a camera.
CAUSES = {"too_few_markers": "too few feature markers in view", "degenerate": "feature markers in view (nearly) "
          "collinear", "pnp_failed": "PnP failed"}


@dataclass(frozen=True)
class TrackOutcome:
    """What a track run wrote, and how it went."""

    request: TrackRequest
    written: tuple[Path, ...]
    """Every file the run wrote in the output directory, report.html last when written."""
    summary: dict
    """The content of DIR/summary.json."""
    partial: bool
    """True when Ctrl-C or SIGTERM cut the run short: the files hold the frames read until then."""
    warnings: tuple[str, ...]
    """The run's warnings, in order (each printed by the CLI after `skygraph: warning: `)."""
    report: Path | None
    """DIR/report.html; None when the request asked for none."""
    status_line: str
    """The run in one line: frames read, method, each stage's wall time, the update rates."""

    def closing_lines(self) -> list[str]:
        """What `skygraph track` prints on stderr when the run is written."""
        return ([f"report: {self.report}"] if self.report is not None else []) + [self.status_line]


def run_track(request: TrackRequest, progress: bool | None = None) -> TrackOutcome:
    """Track the camera and every target of the site through the request's video, and
    write the outputs in `request.out` (skygraph track's files). Raises SkygraphError
    (or skygraph.datasets.errors.DataFileError) naming the file on bad input, before
    pass 1 when it can. Ctrl-C and SIGTERM end the run with what it read (`partial`);
    a second one, or one outside pass 1 and the log, raises KeyboardInterrupt.
    `progress`: progress bars on stderr (None: when stderr is a terminal)."""
    with sigterm_as_interrupt(), collect_warnings() as warnings:
        return _track(request, progress, warnings)


def _track(request: TrackRequest, progress: bool | None, warnings: list[str]) -> TrackOutcome:
    if request.out.exists() and not request.out.is_dir():
        raise InputError(request.out, "exists and is not a directory")
    camera = load_camera(request.camera)
    site = load_site(request.site)
    if not site.targets and not site.feature_markers:
        raise ConfigError(request.site, "no feature_markers and no targets: nothing to track")
    video = video_io.probe_video(request.video)
    if (camera.width_px, camera.height_px) != (video.width_px, video.height_px):
        raise ConfigError(
            request.camera,
            f"image size {camera.width_px}x{camera.height_px} does not match the video's "
            f"{video.width_px}x{video.height_px} ({request.video}); calibrate at the video's resolution",
        )
    log_settings = request.log_settings()
    detector = _detector(request, site, camera)
    smoother = SmootherOptions(refine_intrinsics=request.refine_intrinsics)
    options = track.TrackOptions(method=request.method, plane_z0=request.plane_z0,
                                 solve=SolveOptions(rts=request.rts, online=request.online, smoother=smoother))
    gps_logs, drone = _load_aids(request, site)
    pairing = None
    if request.online and (request.gps or request.telemetry):
        warn("--online: GPS and telemetry are not used by the incremental smoother yet; ignored")
        gps_logs, drone = [], None
    if request.method == "smoother" and request.homography != "off":
        pairing = GroundPairing(site, camera, PairingConfig(homography_config(request.homography)))
    sources = {"video": str(request.video), "camera": str(request.camera), "site": str(request.site),
               **{f"gps:{log.name}": log.source for log in gps_logs},
               **({"telemetry": str(request.telemetry)} if request.telemetry else {})}
    total = (video.frame_count if request.max_frames is None
             else min(request.max_frames, video.frame_count or request.max_frames))
    out = request.out
    out.mkdir(parents=True, exist_ok=True)

    log_interrupted = False
    damage = video_io.VideoDamage(request.video)
    with StagedOutputs(out) as staged, ImageSpool(camera, log_settings, video.fps, directory=out) as spool:
        staging = staged.directory
        frames = video_io.iter_frames(request.video, stop=request.max_frames, damage=damage)
        if not request.full_frame:
            frames = FramePipeline(frames, detector, site.known_ids())
        run = track.track_frames(frames, detector, camera, site, options, video.fps, total, spool, pairing,
                                 progress=progress)
        for line in damage.messages():
            warn(line)
        if spool.failed:
            warn(f"JPEG encoding failed for {spool.failed} frames: run.mcap has no image of them")
        aids, aid_record = _join_aids(run, gps_logs, drone, request)
        try:
            solution, solve_time = track.solve_run(run, camera, site, options, aids)
        except ValueError as exc:
            raise InputError(request.video, str(exc)) from None
        if solution.fallback_reason:
            warn(f"--method {solution.requested}: {solution.fallback_reason}")
        if track.rejected_warning(solution):
            warn(track.rejected_warning(solution))
        track.write_outputs(staging, solution, site)
        log_clock = Stopwatch()
        run_config = {"options": track.options_record(options), "sources": sources,
                      "requested_method": options.method,
                      **({"fallback": solution.fallback_reason} if solution.fallback_reason else {})}
        try:
            # The log's context finishes run.mcap (summary, indexes) however the writing ends.
            with open_run_log(staging / "run.mcap", camera, site, solution.label, video.fps, log_settings,
                              run_config, {"camera.yaml": request.camera, "site.yaml": request.site}) as log:
                track.log_run(log, run, solution, spool, progress=progress)
        except KeyboardInterrupt:
            log_interrupted = True  # the CSVs are whole; run.mcap is finished and says it was cut short
        log_time = log_clock.read()
        timings = {"pass1": run.timing, "solve": solve_time, "log": log_time}
        record = track.summary(run, solution, site, options, timings, sources, aid_record)
        if hasattr(detector, "counts"):
            record["frontend"] = {"search": "predicted regions", **detector.counts().as_dict()}
        else:
            record["frontend"] = {"search": "full frame"}
        if log_interrupted:
            record["log_interrupted"] = True
        record["geometry"] = weak_geometry(run, solution, site)
        for line in geometry_warnings(record["geometry"], run.frames_read, site):
            warn(line)
        if damage.undecodable or damage.missing_at_end:
            record["video_damage"] = {"corrupt_frames_skipped": list(damage.undecodable),
                                      "frames_missing_at_end": damage.missing_at_end,
                                      "frames_claimed": damage.claimed_frames}
        track.write_summary(staging, record)
        write_qc(staging, site)
        written = [out / name for name in staged.commit(track_output_names(site))]
    report = _write_report(out, site) if request.report else None
    return TrackOutcome(request, tuple(written + ([report] if report is not None else [])), record,
                        run.partial or log_interrupted, tuple(warnings), report,
                        _status_line(run, solution, site, timings))


def weak_geometry(run, solution, site) -> dict:
    """summary.json's `geometry`: the frames the method left without a camera, counted
    by cause (the per-frame PnP's status: too_few_markers, degenerate for collinear
    markers, pnp_failed), the frames where no marker was detected at all, and the
    feature markers' median side in pixels (None when none was seen)."""
    causes: Counter = Counter()
    for measured, solved in zip(run.estimates, solution.frames):
        if solved.camera is None:
            causes[measured.camera.status] += 1
    features = {m.marker_id for m in site.feature_markers}
    sides = [m.perimeter_px / 4 for d in run.detections for m in d.markers if m.marker_id in features]
    return {
        "frames_without_camera_by_cause": dict(causes.most_common()),
        "frames_without_any_marker": sum(not d.markers for d in run.detections),
        "feature_marker_side_px_median": round(float(np.median(sides)), 2) if sides else None,
    }


def geometry_warnings(geometry: dict, frames_read: int, site) -> list[str]:
    """Why frames have no camera, with counts, and whether the markers are too small."""
    lines = []
    causes = geometry["frames_without_camera_by_cause"]
    if causes:
        parts = ", ".join(f"{n} with {CAUSES.get(cause, cause)}" for cause, n in causes.items())
        lines.append(f"no camera estimate in {sum(causes.values())} of {frames_read} frames: {parts}")
    if frames_read and geometry["frames_without_any_marker"] == frames_read:
        lines.append(f"no marker detected in any of the {frames_read} frames: markers too small in the image "
                     f"(drone too high?), out of view, or not of {site.dictionary}")
    side = geometry["feature_marker_side_px_median"]
    if side is not None and side < SMALL_MARKER_PX:
        lines.append(f"feature markers are {side:.1f} px wide (median): corners that small are noisy; fly lower "
                     f"or use larger markers (at least {SMALL_MARKER_PX:g} px)")
    return lines


def track_output_names(site) -> list[str]:
    """Every file a track run may write in DIR: a rerun removes the previous run's
    that it does not write itself (a smoother's features.csv, a report.html)."""
    names = ["camera.csv", "features.csv", "qc.json", "report.html", "run.mcap", "summary.json"]
    for target in site.targets:
        names += [f"{target.name}{suffix}" for suffix in (".csv", ".tum", "_passes.csv", "_speed.csv")]
    return names


def _load_aids(request: TrackRequest, site):
    """The GPS logs and the drone's telemetry, read and checked before the video is:
    ([skygraph.paving.aids.FixLog per target], DroneLog or None); [] and None for a method
    that does not use them (with a warning)."""
    names = [t.name for t in site.targets]
    for name, _ in request.gps:
        if name not in names:
            raise InputError("--gps", f"expected a target of the site ({', '.join(names) or 'the site has none'}), "
                                      f"got {name!r}")
    if request.method != "smoother":
        given = [f"--gps {name}" for name, _ in request.gps] + (["--telemetry"] if request.telemetry else [])
        if given:
            warn(f"--method {request.method} does not use GPS: {', '.join(given)} ignored (use --method smoother)")
        if request.homography == "sift":
            warn(f"--method {request.method} computes no ground homographies: --homography {request.homography} "
                 f"ignored")
        return [], None
    logs = [load_target_log(name, path, site, request.site) for name, path in request.gps]
    drone = (None if request.telemetry is None
             else load_drone_log(request.telemetry, site, request.site, request.srt_utc_offset_h))
    start = _video_start_ns(request, drone)
    for log in logs:
        log_offset_ns(log, start)  # a UTC log without a known video start fails before pass 1
    return logs, drone


def _video_start_ns(request: TrackRequest, drone) -> int | None:
    if request.video_start_utc_ns is not None:
        return request.video_start_utc_ns
    return None if drone is None else drone.video_start_ns


def _join_aids(run, gps_logs, drone, request: TrackRequest):
    """(SmootherAids, their record for summary.json) on the frames pass 1 read."""
    frames = [e.frame for e in run.estimates]
    stamps = [e.stamp_ns for e in run.estimates]
    start = _video_start_ns(request, drone)
    record: dict = {}
    target_gps = {}
    for log in gps_logs:
        fixes, report = join_fixes(log, frames, stamps, run.frame_rate_hz, log_offset_ns(log, start))
        target_gps[log.name] = fixes
        record.setdefault("gps", {})[log.name] = {"file": log.source, "time_reference": log.time_reference,
                                                  **report.as_dict()}
        if report.fixes and not report.joined:
            span = report.log_span_s
            warn(f"{log.source}: none of its {report.fixes} fixes falls within the {len(frames)} frames read "
                 f"(the log runs from {span[0]:.1f} s to {span[1]:.1f} s of video time): check --video-start "
                 f"or --srt-utc-offset")
    camera_gps = None
    if drone is not None:
        camera_gps, report = join_fixes(drone.fixes, frames, stamps, run.frame_rate_hz)
        record["telemetry"] = {"file": drone.fixes.source, "white_sigma_m": list(drone.fixes.sigma_m[0]),
                               **report.as_dict()}
        if not report.joined:
            warn(f"{drone.fixes.source}: no entry falls on a frame read: the drone's GPS is not used")
            camera_gps = None
    if start is not None and (gps_logs or drone is not None):
        record["video_start_utc_ns"] = int(start)
    if gps_logs or drone is not None:
        record["gps_join"] = "nearest frame within half a frame period, each fix once, moved to the frame time"
    return SmootherAids(target_gps=target_gps, camera_gps=camera_gps), record


def _detector(request: TrackRequest, site, camera):
    overrides = {} if request.detector_params is None else load_detector_config(request.detector_params)
    try:
        # The camera lets the edge refinement straighten marker sides that the lens curves.
        config = DetectorConfig(site.dictionary, overrides, request.detector_backend, request.site.parent)
        detector = MarkerDetector(config, camera) if request.full_frame else RoiDetector(config, camera)
    except ValueError as exc:
        raise ConfigError(request.detector_params or request.site, str(exc)) from None
    if detector.ignored_overrides:
        warn(f"{request.detector_params}: the apriltag backend ignores {', '.join(detector.ignored_overrides)} "
             "(OpenCV detector settings; use --backend opencv to apply them)")
    return detector


def _status_line(run, solution, site, timings) -> str:
    def rate(n: int) -> str:
        return f"{n}/{run.frames_read} ({update_rate_hz(n, run.frames_read, run.frame_rate_hz):.1f} Hz)"

    parts = [f"camera {rate(solution.frames_with_camera)}"]
    parts += [f"{target.name} {rate(solution.frames_with_target(k))}" for k, target in enumerate(site.targets)]
    stages = ", ".join(f"{name} {t.wall_s:.1f} s" for name, t in timings.items())
    return f"tracked {run.frames_read} frames with {solution.label} ({stages}): " + ", ".join(parts)


def _write_report(out: Path, site) -> Path:
    """DIR/report.html from the committed outputs (skygraph.report.track): a view of
    them, so written after they are in place."""
    # Imported here: the report's plotting is needed only when a report is asked for.
    from skygraph.report.track import write_report

    return write_report(out, site)
