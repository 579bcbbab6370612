"""`skygraph track`: camera poses and target trajectories from a flight video."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "estimate camera poses and target trajectories from a flight"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Track the camera and every target of the site through a video. Writes, in --out, "
        "<target>.csv (t,frame,x,y,z,std_x,std_y,std_z; site frame, metres; the marker centre), "
        "<target>.tum, camera.csv (t,frame,x,y,z,qx,qy,qz,qw), summary.json and run.mcap (replay it in Foxglove, "
        "Lichtblick or Rerun, or with skygraph replay)."
    )
    parser.add_argument("video", metavar="VIDEO", type=Path, help="the flight video")
    parser.add_argument("--camera", metavar="camera.yaml", type=Path, required=True,
                        help="camera intrinsics (OpenCV FileStorage, as skygraph calibrate writes it)")
    parser.add_argument("--site", metavar="site.yaml", type=Path, required=True,
                        help="marker dictionary, surveyed feature markers and targets")
    parser.add_argument("--method", choices=["pnp", "filter", "smoother"], default="smoother",
                        help="smoother (default): a factor graph over every marker corner of the whole flight "
                             "(GTSAM), cameras, targets and the feature markers together, with a 1-sigma per axis; "
                             "pnp: the paving paper's per-frame method (solvePnP on at least four feature-marker "
                             "centres, then each target through the plane at its marker height); filter: a "
                             "constant-velocity Kalman filter per target on the pnp positions, bridging short gaps, "
                             "with a 1-sigma per axis")
    parser.add_argument("--rts", action="store_true",
                        help="with --method filter: add the Rauch-Tung-Striebel backward pass (each estimate then "
                             "uses the later frames too)")
    parser.add_argument("--online", action="store_true",
                        help="with --method smoother: run the graph incrementally (fixed-lag iSAM2), one update "
                             "per frame, and report each frame's causal estimate, as an online user would have "
                             "had it (with the ground homographies; GPS and telemetry aids are batch-only for now)")
    parser.add_argument("--refine-intrinsics", action="store_true",
                        help="smoother: estimate the intrinsics (f, principal point, k1 k2 p1 p2) with camera.yaml "
                             "as their prior; pays off when the drone moves over the site (follow), little in a hover, "
                             "where the intrinsics trade off against the markers' poses")
    parser.add_argument("--plane-z0", action="store_true",
                        help="with --method pnp: intersect target rays with the ground plane z = 0 instead of the "
                             "marker's height, as the paving paper did (biased for raised markers)")
    parser.add_argument("--params", metavar="detector.yaml", type=Path,
                        help="marker detector settings: cv2.aruco.DetectorParameters fields by OpenCV's names, "
                             "plain YAML or as writeDetectorParameters writes them (as for skygraph detect)")
    parser.add_argument("--backend", choices=["auto", "opencv", "apriltag"], default="auto",
                        help="marker detector: auto (default: the AprilTag library for AprilTag families, "
                             "else OpenCV), opencv or apriltag")
    parser.add_argument("--full-frame", action="store_true",
                        help="search every frame whole at full resolution, in one thread (the old way: the same "
                             "corners, 0.3 %% more markers where they enter the view, twice the CPU on 4K video). "
                             "Default: decoding in its own "
                             "thread, full-resolution search only round each marker's predicted position, and the "
                             "whole frame at half resolution every 5 frames and whenever a marker is not where "
                             "predicted (skygraph.frontend.roi_detection)")
    parser.add_argument("--max-frames", metavar="N", type=int, help="stop after the first N frames")
    aids = parser.add_argument_group(
        "smoother aids", "used by --method smoother only (the other methods warn and ignore them)")
    aids.add_argument("--gps", metavar="TARGET=FILE", action="append",
                      help="a target's GNSS rover log, NMEA or CSV (repeatable, one per target): its antenna taken "
                           "at the marker centre, converted to the site frame through site.yaml's origin; each fix "
                           "goes to the frame nearest in time (within half a frame period), moved to that frame's "
                           "time along the log's velocity")
    aids.add_argument("--telemetry", metavar="FILE.SRT", type=Path,
                      help="the drone's DJI SRT file: its GNSS position and abs_alt per frame as loose camera fixes "
                           "(0.5 m white noise on a learnt, wandering offset; needs site.yaml's origin)")
    aids.add_argument("--video-start", metavar="UTC-ISO",
                      help="UTC of the first video frame (ISO 8601, e.g. 2024-06-12T09:30:00.387Z), to put UTC GPS "
                           "logs on video time; default: from the SRT's clock when --telemetry is given")
    aids.add_argument("--srt-utc-offset", metavar="HOURS", type=float, default=0.0,
                      help="the SRT clock's offset from UTC, hours (local = UTC + HOURS): real DJI files hold the "
                           "drone's local time, e.g. 2 for Central European Summer Time; default 0 (a UTC clock, "
                           "as skygraph simulate writes)")
    aids.add_argument("--homography", choices=["klt", "sift", "off"], default="klt",
                      help="ground homographies for frames with fewer than 4 feature markers (and the frames either "
                           "side), each to the last keyframe, with the equipment masked out: klt (default; small motion, "
                           "10-30 ms a pair at 640 px), sift (copes with larger motion; 0.1 s a pair at 640 px, "
                           "~0.3 s from 960 px up) or off")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory (created if missing)")
    from skygraph.logs.track import add_log_arguments

    add_log_arguments(parser)
    parser.add_argument("--no-report", action="store_true",
                        help="do not write report.html (the paving QC files, qc.json and <target>_passes.csv / "
                             "_speed.csv, are written anyway)")


def run(args: argparse.Namespace) -> int:
    import contextlib

    from skygraph.errors import sigterm_as_interrupt

    # SIGTERM takes Ctrl-C's path; the outputs are staged and replace DIR's as one set.
    with sigterm_as_interrupt(), contextlib.ExitStack() as stack:
        return _run(args, stack)


def _run(args: argparse.Namespace, stack) -> int:
    from skygraph.datasets.video import VideoDamage, iter_frames, probe_video
    from skygraph.config import load_camera, load_site
    from skygraph.errors import ConfigError, InputError, warn
    from skygraph.logs.track import ImageSpool, log_settings_from_args, open_run_log
    from skygraph.outputs import StagedOutputs
    from skygraph.estimation.types import SmootherOptions
    from skygraph.paving.solve import SolveOptions
    from skygraph.paving.track import (
        Stopwatch, TrackOptions, log_run, options_record, rejected_warning, solve_run, summary, track_frames,
        write_outputs, write_summary,
    )

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError("--max-frames", f"expected a positive number of frames, got {args.max_frames}")
    if args.rts and args.method != "filter":
        raise InputError("--rts", f"expected --method filter (the RTS pass smooths the filter), "
                                  f"got --method {args.method}")
    if args.online and args.method != "smoother":
        raise InputError("--online", f"expected --method smoother (the filter is online already), "
                                     f"got --method {args.method}")
    if args.plane_z0 and args.method != "pnp":
        raise InputError("--plane-z0", f"expected --method pnp (the paper's z = 0 plane would bias the "
                                       f"{args.method}'s measurements), got --method {args.method}")
    if args.out.exists() and not args.out.is_dir():
        raise InputError(args.out, "exists and is not a directory")
    camera = load_camera(args.camera)
    site = load_site(args.site)
    if not site.targets and not site.feature_markers:
        raise ConfigError(args.site, "no feature_markers and no targets: nothing to track")
    video = probe_video(args.video)
    if (camera.width_px, camera.height_px) != (video.width_px, video.height_px):
        raise ConfigError(
            args.camera,
            f"image size {camera.width_px}x{camera.height_px} does not match the video's "
            f"{video.width_px}x{video.height_px} ({args.video}); calibrate at the video's resolution",
        )
    log_settings = log_settings_from_args(args)
    detector = _detector(args, site, camera)
    if args.refine_intrinsics and args.method != "smoother":
        raise InputError("--refine-intrinsics", f"expected --method smoother (only the factor graph refines the "
                                                f"intrinsics), got --method {args.method}")
    smoother = SmootherOptions(refine_intrinsics=args.refine_intrinsics)
    options = TrackOptions(method=args.method, plane_z0=args.plane_z0,
                           solve=SolveOptions(rts=args.rts, online=args.online, smoother=smoother))
    gps_logs, drone = _load_aids(args, site)
    pairing = None
    if args.online and (args.gps or args.telemetry):
        warn("--online: GPS and telemetry are not used by the incremental smoother yet; ignored")
        gps_logs, drone = [], None
    if args.method == "smoother" and args.homography != "off":
        from skygraph.paving.aids import GroundPairing, PairingConfig, homography_config

        pairing = GroundPairing(site, camera, PairingConfig(homography_config(args.homography)))
    sources = {"video": str(args.video), "camera": str(args.camera), "site": str(args.site),
               **{f"gps:{log.name}": log.source for log in gps_logs},
               **({"telemetry": str(args.telemetry)} if args.telemetry else {})}
    total = video.frame_count if args.max_frames is None else min(args.max_frames, video.frame_count or args.max_frames)
    args.out.mkdir(parents=True, exist_ok=True)
    staged = stack.enter_context(StagedOutputs(args.out))
    staging = staged.directory

    log_interrupted = False
    damage = VideoDamage(args.video)
    with ImageSpool(camera, log_settings, video.fps, directory=args.out) as spool:
        frames = iter_frames(args.video, stop=args.max_frames, damage=damage)
        if not args.full_frame:
            from skygraph.paving.frames import FramePipeline

            frames = FramePipeline(frames, detector, site.known_ids())
        run = track_frames(frames, detector, camera, site, options, video.fps, total, spool, pairing)
        for line in damage.messages():
            warn(line)
        if spool.failed:
            warn(f"JPEG encoding failed for {spool.failed} frames: run.mcap has no image of them")
        aids, aid_record = _join_aids(run, gps_logs, drone, args)
        try:
            solution, solve_time = solve_run(run, camera, site, options, aids)
        except ValueError as exc:
            raise InputError(args.video, str(exc)) from None
        if solution.fallback_reason:
            warn(f"--method {solution.requested}: {solution.fallback_reason}")
        if rejected_warning(solution):
            warn(rejected_warning(solution))
        write_outputs(staging, solution, site)
        log_clock = Stopwatch()
        run_config = {"options": options_record(options), "sources": sources, "requested_method": options.method,
                      **({"fallback": solution.fallback_reason} if solution.fallback_reason else {})}
        try:
            # The log's context finishes run.mcap (summary, indexes) however the writing ends.
            with open_run_log(staging / "run.mcap", camera, site, solution.label, video.fps, log_settings,
                              run_config, {"camera.yaml": args.camera, "site.yaml": args.site}) as log:
                log_run(log, run, solution, spool)
        except KeyboardInterrupt:
            log_interrupted = True  # the CSVs are whole; run.mcap is finished and says it was cut short
        log_time = log_clock.read()
    timings = {"pass1": run.timing, "solve": solve_time, "log": log_time}
    record = summary(run, solution, site, options, timings, sources, aid_record)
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
    write_summary(staging, record)
    _write_qc(staging, site)
    staged.commit(_track_output_names(site))
    _write_report(args, site)
    _report(run, solution, site, timings)
    if run.partial or log_interrupted:
        raise KeyboardInterrupt  # everything is written: the CLI's one line and exit status 130
    return 0


#: Feature markers narrower than this (pixels, the median side) give corners too noisy
#: for centimetres: the drone is too high for the markers' size.
SMALL_MARKER_PX = 12.0

#: summary.json's words for the per-frame PnP's status of a frame without a camera.
CAUSES = {"too_few_markers": "too few feature markers in view", "degenerate": "feature markers in view (nearly) "
          "collinear", "pnp_failed": "PnP failed"}


def weak_geometry(run, solution, site) -> dict:
    """summary.json's `geometry`: the frames the method left without a camera, counted
    by cause (the per-frame PnP's status: too_few_markers, degenerate for collinear
    markers, pnp_failed), the frames where no marker was detected at all, and the
    feature markers' median side in pixels (None when none was seen)."""
    from collections import Counter

    import numpy as np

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


def _load_aids(args: argparse.Namespace, site):
    """The GPS logs and the drone's telemetry, read and checked before the video is:
    ([skygraph.paving.aids.FixLog per target], DroneLog or None); [] and None for a method
    that does not use them (with a warning)."""
    from skygraph.paving.aids import load_drone_log, load_target_log, log_offset_ns, parse_gps_options, parse_video_start
    from skygraph.errors import InputError, warn

    named = parse_gps_options(args.gps, site)
    if args.video_start is not None:
        parse_video_start(args.video_start)  # a malformed time fails now, not after pass 1
    if args.method != "smoother":
        given = [f"--gps {name}" for name, _ in named] + (["--telemetry"] if args.telemetry else [])
        if given:
            warn(f"--method {args.method} does not use GPS: {', '.join(given)} ignored (use --method smoother)")
        if args.homography == "sift":
            warn(f"--method {args.method} computes no ground homographies: --homography {args.homography} ignored")
        return [], None
    if not -14 <= args.srt_utc_offset <= 14:
        raise InputError("--srt-utc-offset", f"expected hours between -14 and 14, got {args.srt_utc_offset:g}")
    logs = [load_target_log(name, path, site, args.site) for name, path in named]
    drone = None if args.telemetry is None else load_drone_log(args.telemetry, site, args.site, args.srt_utc_offset)
    start = _video_start_ns(args, drone)
    for log in logs:
        log_offset_ns(log, start)  # a UTC log without a known video start fails before pass 1
    return logs, drone


def _video_start_ns(args: argparse.Namespace, drone) -> int | None:
    from skygraph.paving.aids import parse_video_start

    if args.video_start is not None:
        return parse_video_start(args.video_start)
    return None if drone is None else drone.video_start_ns


def _join_aids(run, gps_logs, drone, args: argparse.Namespace):
    """(SmootherAids, their record for summary.json) on the frames pass 1 read."""
    from skygraph.paving.aids import join_fixes, log_offset_ns
    from skygraph.errors import warn
    from skygraph.paving.solve import SmootherAids

    frames = [e.frame for e in run.estimates]
    stamps = [e.stamp_ns for e in run.estimates]
    start = _video_start_ns(args, drone)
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


def _detector(args: argparse.Namespace, site, camera):
    # Imported here: the detector backends are heavy, and `--help` should stay fast.
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.frontend.roi_detection import RoiDetector
    from skygraph.config.detector import load_detector_config
    from skygraph.errors import ConfigError, warn

    overrides = {} if args.params is None else load_detector_config(args.params)
    try:
        # The camera lets the edge refinement straighten marker sides that the lens curves.
        config = DetectorConfig(site.dictionary, overrides, args.backend, args.site.parent)
        detector = MarkerDetector(config, camera) if args.full_frame else RoiDetector(config, camera)
    except ValueError as exc:
        raise ConfigError(args.params or args.site, str(exc)) from None
    if detector.ignored_overrides:
        warn(f"{args.params}: the apriltag backend ignores {', '.join(detector.ignored_overrides)} "
             "(OpenCV detector settings; use --backend opencv to apply them)")
    return detector


def _report(run, solution, site, timings) -> None:
    import sys

    from skygraph.estimation.metrics import update_rate_hz

    def rate(n: int) -> str:
        return f"{n}/{run.frames_read} ({update_rate_hz(n, run.frames_read, run.frame_rate_hz):.1f} Hz)"

    parts = [f"camera {rate(solution.frames_with_camera)}"]
    parts += [f"{target.name} {rate(solution.frames_with_target(k))}" for k, target in enumerate(site.targets)]
    stages = ", ".join(f"{name} {t.wall_s:.1f} s" for name, t in timings.items())
    print(f"tracked {run.frames_read} frames with {solution.label} ({stages}): " + ", ".join(parts), file=sys.stderr)


def _write_qc(directory, site) -> None:
    """qc.json and the paving QC CSVs in `directory` (the staged outputs), from the
    files the run has written there (skygraph.paving.qc)."""
    from skygraph.paving.qc import write_qc

    write_qc(directory, site)


def _write_report(args: argparse.Namespace, site) -> None:
    """DIR/report.html unless --no-report, from the committed outputs (skygraph.report.track):
    a view of them, so written after they are in place."""
    import sys

    if not args.no_report:
        from skygraph.report.track import write_report

        print(f"report: {write_report(args.out, site)}", file=sys.stderr)


def _track_output_names(site) -> list[str]:
    """Every file a track run may write in DIR: a rerun removes the previous run's
    that it does not write itself (a smoother's features.csv, a report.html)."""
    names = ["camera.csv", "features.csv", "qc.json", "report.html", "run.mcap", "summary.json"]
    for target in site.targets:
        names += [f"{target.name}{suffix}" for suffix in (".csv", ".tum", "_passes.csv", "_speed.csv")]
    return names
