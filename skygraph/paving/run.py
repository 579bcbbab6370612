"""`run_track`: one TrackRequest through the track pipeline, its files written in DIR.

1. The inputs are read and checked before the video is: camera.yaml, site.yaml,
   the video's size, the detector settings, the GPS logs and the SRT; a problem
   raises SkygraphError naming its file. Then DIR is taken (skygraph.rundir.RunFolder:
   refused if it holds an input or another command's files, locked, the previous
   run's files removed, manifest.json kept).
2. Pass 1 (skygraph.paving.track.track_frames) reads the video once, its frames
   decoded and searched ahead in threads (skygraph.paving.frames) unless
   `full_frame`, and writes what it finds into DIR as it goes
   (skygraph.paving.journal: run.mcap and the CSVs of the per-frame pnp estimates,
   marked partial); then the method solves (solve_run) with the smoother's aids.
3. The method's CSVs and TUMs replace pass 1's (each moved in whole, the set with
   Ctrl-C held off), then run.mcap (written beside pass 1's, which it reads its
   pictures from, and moved over it), the QC files, summary.json and report.html.

Ctrl-C (or SIGTERM) at any moment leaves what was done: during pass 1 or the
solve the run goes on to write the estimates it has (the frames read; pnp's when
the solve was cut), every file marked partial, and the outcome says so; a second
one, or one while the files are written, stops at once with pass 1's files (or
the method's already in place) and DIR/manifest.json saying partial. A SIGKILL
leaves pass 1's files as far as they were flushed.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skygraph.config import load_camera, load_site
from skygraph.config.detector import load_detector_config
from skygraph.datasets import video as video_io
from skygraph.errors import ConfigError, InputError, collect_warnings, sigterm_as_interrupt, warn
from skygraph.estimation.metrics import update_rate_hz
from skygraph.estimation.types import SmootherOptions
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.roi_detection import RoiDetector
from skygraph.logs.track import open_run_log
from skygraph.outputs import temporary_name
from skygraph.paving import track
from skygraph.paving.aids import (
    GroundPairing, PairingConfig, check_log_times, check_rtk_tie, homography_config, load_drone_log, load_target_log,
    log_offset_ns,
)
from skygraph.paving.frames import FramePipeline
from skygraph.estimation.clock_offset import OffsetPrior
from skygraph.paving.journal import Pass1Journal
from skygraph.paving.offsets import ClockedLog, solve_with_offsets
from skygraph.paving.qc import write_qc
from skygraph.paving.request import TrackRequest, telemetry_antenna_sigma
from skygraph.paving.solve import SolveOptions, TrackSolution
from skygraph.rundir import MANIFEST, RUNNING_REASON, RunFolder, held_interrupts
from skygraph.timing import Stopwatch, Timing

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
    """Every file the run wrote in the output directory (manifest.json too), report.html last when written."""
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
    if request.refine_intrinsics and camera.is_fisheye:
        raise InputError("--refine-intrinsics", f"not supported for a fisheye camera ({request.camera}: "
                                                "distortion_model equidistant); calibrate it instead")
    detector = _detector(request, site, camera)
    smoother = SmootherOptions(refine_intrinsics=request.refine_intrinsics)
    options = track.TrackOptions(method=request.method, plane_z0=request.plane_z0,
                                 solve=SolveOptions(rts=request.rts, online=request.online, smoother=smoother,
                                                   refine_readout=request.refine_readout))
    gps_logs, drone = _load_aids(request, site, video)
    pairing = None
    if request.online and (request.gps or request.telemetry):
        warn("--online: GPS and telemetry are not used by the incremental smoother yet; ignored")
        gps_logs, drone = [], None
    # Outputs carry UTC (a `utc` column, run.mcap's log times) when the video's start is known.
    video_start_utc_ns = _video_start_ns(request, drone)
    log_settings = request.log_settings(video_start_utc_ns)
    if not site.feature_markers and not gps_logs and drone is None:
        raise ConfigError(request.site, "no feature_markers, and no GPS log (--gps) or drone telemetry "
                                        "(--telemetry) for the smoother: nothing can place the camera or a target; "
                                        "survey some fixed markers into feature_markers")
    if request.method == "smoother" and request.homography != "off":
        pairing = GroundPairing(site, camera, PairingConfig(homography_config(request.homography)))
    sources = {"video": str(request.video), "camera": str(request.camera), "site": str(request.site),
               **{f"gps:{log.name}": log.source for log in gps_logs},
               **({"telemetry": str(request.telemetry)} if request.telemetry else {})}
    total = (video.frame_count if request.max_frames is None
             else min(request.max_frames, video.frame_count or request.max_frames))
    inputs = {"video": request.video, "camera.yaml": request.camera, "site.yaml": request.site,
              "detector settings (--params)": request.detector_params, "telemetry (--telemetry)": request.telemetry,
              **{f"GPS log of {name} (--gps)": path for name, path in request.gps}}
    attachments = {"camera.yaml": request.camera, "site.yaml": request.site}
    run_config = {"options": track.options_record(options), "sources": sources, "requested_method": options.method}
    # A previous run's metrics.json (skygraph evaluate's) scored files this run replaces.
    with RunFolder(request.out, "track", inputs, [*track_output_names(site), "metrics.json"]) as folder:
        track.write_summary(request.out, {"partial": True, "state": "pass 1: reading the video", "reason": RUNNING_REASON})
        folder.wrote("summary.json", partial=True)
        solved = _pass1_and_solve(request, camera, site, detector, options, video, total, pairing, folder,
                                  log_settings, run_config, attachments, gps_logs, drone, progress)
        run, solution = solved.run, solved.solution
        partial = run.partial or solution.interrupted
        note = _partial_note(run, solution) if partial else ""
        with held_interrupts():  # the CSVs of one solution, never some of them
            track.write_outputs(request.out, solution, site, video_start_utc_ns)
            folder.wrote_present(_solution_files(site), partial, note)
        log_clock = Stopwatch()
        if solution.fallback_reason:
            run_config = {**run_config, "fallback": solution.fallback_reason}
        log_interrupted = _write_log(folder, solved, camera, site, video.fps, log_settings, run_config,
                                     attachments, progress, note)
        log_time = log_clock.read()
        timings = {"pass1": run.timing, "solve": solved.solve_time, "log": log_time}
        record = track.summary(run, solution, site, options, timings, sources, solved.aid_record)
        if hasattr(detector, "counts"):
            record["frontend"] = {"search": "predicted regions", **detector.counts().as_dict()}
        else:
            record["frontend"] = {"search": "full frame"}
        if log_interrupted:
            record["log_interrupted"] = True
        record["geometry"] = weak_geometry(run, solution, site)
        for line in geometry_warnings(record["geometry"], run.frames_read, site):
            warn(line)
        damage = solved.damage
        if damage.undecodable or damage.missing_at_end:
            record["video_damage"] = {"corrupt_frames_skipped": list(damage.undecodable),
                                      "frames_missing_at_end": damage.missing_at_end,
                                      "frames_claimed": damage.claimed_frames}
        with held_interrupts():
            write_qc(request.out, site)
            folder.wrote_present(_qc_files(site), partial, note)
            track.write_summary(request.out, record)
            folder.wrote("summary.json", partial or log_interrupted)
        report = None
        if request.report and not log_interrupted:  # a second Ctrl-C stops now, without the report
            report = _write_report(request.out, site)
            folder.wrote(report.name, partial or log_interrupted)
        folder.finish(partial or log_interrupted, note or ("log interrupted" if log_interrupted else ""))
    written = [request.out / name for name in (*folder.files, MANIFEST) if name != "report.html"]
    return TrackOutcome(request, tuple(written + ([report] if report is not None else [])), record,
                        partial or log_interrupted, tuple(warnings), report,
                        _status_line(run, solution, site, timings))


@dataclass(frozen=True)
class _Solved:
    """Pass 1 and the method's solve, as the outputs need them."""

    run: track.TrackRun
    solution: TrackSolution
    solve_time: Timing
    journal: Pass1Journal
    """Pass 1's files, closed: the final log shows its pictures again."""
    damage: video_io.VideoDamage
    aid_record: dict
    """The aids' record for summary.json (skygraph.paving.run._join_aids)."""


def _pass1_and_solve(request, camera, site, detector, options, video, total, pairing, folder, log_settings,
                     run_config, attachments, gps_logs, drone, progress) -> _Solved:
    """Pass 1 with its journal in DIR (closed whatever happens), then the method's solve."""
    damage = video_io.VideoDamage(request.video)
    journal = Pass1Journal(folder, camera, site, log_settings, video.fps, run_config, attachments)
    run = None
    try:
        frames = video_io.iter_frames(request.video, stop=request.max_frames, damage=damage)
        if not request.full_frame:
            frames = FramePipeline(frames, detector, site.known_ids())
        run = track.track_frames(frames, detector, camera, site, options, video.fps, total, journal, pairing,
                                 progress=progress)
    finally:
        journal.close(interrupted=run is None or run.partial)
    track.write_summary(request.out, {"partial": True, "state": f"pass 1 done ({run.frames_read} frames read): "
                                      f"solving with {options.method}", "frames_read": run.frames_read, "reason": RUNNING_REASON})
    for line in damage.messages():
        warn(line)
    if journal.failed:
        warn(f"JPEG encoding failed for {journal.failed} frames: run.mcap has no image of them")
    clocked = _clocked_logs(gps_logs, drone, request, site)
    if drone is not None:
        check_rtk_tie(drone.fixes, [e.stamp_ns for e in run.estimates],
                      np.array([e.camera.site_T_cam[:3, 3] if e.camera.ok else np.full(3, np.nan)
                                for e in run.estimates]).reshape(-1, 3), str(request.telemetry))
        if drone.fixes.absolute.any() and not request.refine_intrinsics and not camera.is_fisheye:
            warn(f"{request.telemetry}: RTK camera heights meet camera.yaml's focal length as it is: a calibration "
                 f"error of 0.3 % is 4 cm at 13 m, which the markers then carry to the target; "
                 f"--refine-intrinsics lets the RTK heights correct it (results/rtk.json)")
    try:
        solved = solve_with_offsets(run, camera, site, options, clocked)
    except ValueError as exc:
        raise InputError(request.video, str(exc)) from None
    solution, solve_time = solved.solution, solved.timing
    aid_record = _aid_record(run, clocked, solved, request, drone)
    if solution.fallback_reason:
        warn(f"--method {solution.requested}: {solution.fallback_reason}")
    if track.rejected_warning(solution):
        warn(track.rejected_warning(solution))
    return _Solved(run, solution, solve_time, journal, damage, aid_record)


def _write_log(folder, solved: _Solved, camera, site, frame_rate_hz, log_settings, run_config, attachments,
               progress, note: str) -> bool:
    """The method's run.mcap, written beside pass 1's and moved over it when finished; its
    pictures read back from pass 1's; a partial run's end record says why (`note`, as its
    CSVs do). True when Ctrl-C cut it short (it is kept, and says so)."""
    final = folder.path("run.mcap")
    temporary = temporary_name(final)
    run, solution = solved.run, solved.solution
    interrupted = False
    try:
        with solved.journal.logged_images() as images:
            try:
                # The log's context finishes run.mcap (summary, indexes) however the writing ends.
                with open_run_log(temporary, camera, site, solution.label, frame_rate_hz, log_settings, run_config,
                                  attachments) as log:
                    track.log_run(log, run, solution, images, interrupted=solution.interrupted, progress=progress,
                                  reason=note or "interrupted")
            except KeyboardInterrupt:
                interrupted = True  # the CSVs are whole; run.mcap is finished and says it was cut short
        with held_interrupts():
            os.replace(temporary, final)
            folder.wrote("run.mcap", run.partial or solution.interrupted or interrupted)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return interrupted


def _partial_note(run, solution) -> str:
    if run.partial:
        return (f"interrupted after {run.frames_read} frames of the video"
                + (f"; {solution.method} estimates" if solution.method == solution.requested else
                   f"; per-frame pnp estimates (the {solution.requested} is not run on part of a flight)"))
    return f"interrupted during the {solution.requested} solve: per-frame pnp estimates of all {run.frames_read} frames"


def _solution_files(site) -> list[str]:
    return ["camera.csv", "features.csv", *(f"{t.name}{suffix}" for t in site.targets for suffix in (".csv", ".tum"))]


def _qc_files(site) -> list[str]:
    return ["qc.json", *(f"{t.name}{suffix}" for t in site.targets for suffix in ("_passes.csv", "_speed.csv"))]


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


def _load_aids(request: TrackRequest, site, video):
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
    duration_s = video.frame_count / video.fps if video.frame_count and video.fps > 0 else None
    means_ns = {name: round(mean * 1e9) for name, mean, _ in request.gps_offsets}
    for log in logs:
        # A UTC log without a known video start fails here, before pass 1; so does one of another day.
        check_log_times(log, log_offset_ns(log, start) - means_ns.get(log.name, 0), duration_s)
    if drone is not None:
        check_log_times(drone.fixes, -round((request.telemetry_offset or (0.0,))[0] * 1e9), duration_s)
    return logs, drone


def _video_start_ns(request: TrackRequest, drone) -> int | None:
    if request.video_start_utc_ns is not None:
        return request.video_start_utc_ns
    return None if drone is None else drone.video_start_ns


def _clocked_logs(gps_logs, drone, request: TrackRequest, site) -> list[ClockedLog]:
    """Each log with its clock (its offset's prior: --gps-offset, --telemetry-offset, else
    0 +- 1 s) and its antenna (site.yaml's gps_antenna, --telemetry-antenna)."""
    start = _video_start_ns(request, drone)
    priors = {name: OffsetPrior(mean, sigma) for name, mean, sigma in request.gps_offsets}
    antennas = {t.name: t.gps_antenna_m for t in site.targets}
    clocked = [ClockedLog(log, log_offset_ns(log, start), priors.get(log.name, OffsetPrior()), antennas[log.name])
               for log in gps_logs]
    if drone is not None:
        prior = OffsetPrior() if request.telemetry_offset is None else OffsetPrior(*request.telemetry_offset)
        clocked.append(ClockedLog(drone.fixes, 0, prior, request.telemetry_antenna_m or (0.0, 0.0, 0.0), drone=True,
                                  lever_arm_sigma_m=telemetry_antenna_sigma(request)))
    return clocked


def _aid_record(run, clocked: list[ClockedLog], solved, request: TrackRequest, drone) -> dict:
    """summary.json's record of the GNSS logs: how each met the frames read, its clock
    offset (estimated with its sigma, or as given) and its antenna; warnings for a log
    that met none."""
    frames = len(run.estimates)
    start = _video_start_ns(request, drone)
    record: dict = {}
    for c in clocked:
        fixes, report = solved.joins[c.log.name]
        clock = {"clock_offset": solved.estimates[c.log.name].as_dict(), "antenna_m": list(c.lever_arm_m)}
        if c.drone:
            consumer = ~c.log.absolute
            record["telemetry"] = {"file": c.log.source,
                                   "white_sigma_m": list(c.log.sigma_m[consumer][0]) if consumer.any() else None,
                                   "rtk_entries": int(c.log.absolute.sum()),
                                   **({"rtk_sigma_m_median": [round(float(v), 4) for v in
                                                              np.median(c.log.sigma_m[c.log.absolute], axis=0)],
                                       "rtk_joined": int(fixes.absolute.sum()),
                                       "antenna_sigma_m": c.lever_arm_sigma_m} if c.log.absolute.any() else {}),
                                   **report.as_dict(), **clock}
            if not report.joined:
                warn(f"{c.log.source}: no entry falls on a frame read: the drone's GPS is not used")
            continue
        record.setdefault("gps", {})[c.log.name] = {"file": c.log.source, "time_reference": c.log.time_reference,
                                                    **report.as_dict(), **clock}
        if report.fixes and not report.joined:
            span = report.log_span_s
            warn(f"{c.log.source}: none of its {report.fixes} fixes falls within the {frames} frames read "
                 f"(the log runs from {span[0]:.1f} s to {span[1]:.1f} s of video time): check --video-start, "
                 f"--srt-utc-offset or --gps-offset")
    if start is not None and clocked:
        record["video_start_utc_ns"] = int(start)
    if clocked:
        record["gps_join"] = "nearest frame within half a frame period, each fix once, moved to the frame time"
        record["clock_offset_convention"] = "video time = log time + offset"
    return record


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
