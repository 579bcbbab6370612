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
    parser.add_argument("--method", choices=["pnp", "filter", "smoother"], default="pnp",
                        help="pnp (default): the paving paper's per-frame method (solvePnP on at least four "
                             "feature-marker centres, then each target through the plane at its marker height); "
                             "filter: a constant-velocity Kalman filter per target on the pnp positions, bridging "
                             "short gaps, with a 1-sigma per axis; smoother: a factor graph over every marker corner "
                             "of the whole flight (GTSAM), cameras and targets together, with a 1-sigma per axis")
    parser.add_argument("--rts", action="store_true",
                        help="with --method filter: add the Rauch-Tung-Striebel backward pass (each estimate then "
                             "uses the later frames too)")
    parser.add_argument("--plane-z0", action="store_true",
                        help="with --method pnp: intersect target rays with the ground plane z = 0 instead of the "
                             "marker's height, as the paving paper did (biased for raised markers)")
    parser.add_argument("--params", metavar="detector.yaml", type=Path,
                        help="marker detector settings: cv2.aruco.DetectorParameters fields by OpenCV's names, "
                             "plain YAML or as writeDetectorParameters writes them (as for skygraph detect)")
    parser.add_argument("--backend", choices=["auto", "opencv", "apriltag"], default="auto",
                        help="marker detector: auto (default: the AprilTag library for AprilTag families, "
                             "else OpenCV), opencv or apriltag")
    parser.add_argument("--max-frames", metavar="N", type=int, help="stop after the first N frames")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory (created if missing)")
    from skygraph.mcap_log import add_log_arguments

    add_log_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from datasets.video import iter_frames, probe_video
    from skygraph.config import load_camera, load_site
    from skygraph.errors import ConfigError, InputError, warn
    from skygraph.mcap_log import ImageSpool, log_settings_from_args, open_run_log
    from skygraph.solve import SolveOptions
    from skygraph.track import (
        Stopwatch, TrackOptions, log_run, options_record, solve_run, summary, track_frames, write_outputs,
        write_summary,
    )

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError("--max-frames", f"expected a positive number of frames, got {args.max_frames}")
    if args.rts and args.method != "filter":
        raise InputError("--rts", f"expected --method filter (the RTS pass smooths the filter), "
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
    detector = _detector(args, site)
    options = TrackOptions(method=args.method, plane_z0=args.plane_z0, solve=SolveOptions(rts=args.rts))
    sources = {"video": str(args.video), "camera": str(args.camera), "site": str(args.site)}
    total = video.frame_count if args.max_frames is None else min(args.max_frames, video.frame_count or args.max_frames)
    args.out.mkdir(parents=True, exist_ok=True)

    log_interrupted = False
    with ImageSpool(camera, log_settings, video.fps, directory=args.out) as spool:
        run = track_frames(iter_frames(args.video, stop=args.max_frames), detector, camera, site, options,
                           video.fps, total, spool)
        if spool.failed:
            warn(f"JPEG encoding failed for {spool.failed} frames: run.mcap has no image of them")
        try:
            solution, solve_time = solve_run(run, camera, site, options)
        except ValueError as exc:
            raise InputError(args.video, str(exc)) from None
        if solution.fallback_reason:
            warn(f"--method {solution.requested}: {solution.fallback_reason}")
        write_outputs(args.out, solution, site)
        log_clock = Stopwatch()
        run_config = {"options": options_record(options), "sources": sources, "requested_method": options.method,
                      **({"fallback": solution.fallback_reason} if solution.fallback_reason else {})}
        try:
            # The log's context finishes run.mcap (summary, indexes) however the writing ends.
            with open_run_log(args.out / "run.mcap", camera, site, solution.label, video.fps, log_settings,
                              run_config, {"camera.yaml": args.camera, "site.yaml": args.site}) as log:
                log_run(log, run, solution, spool)
        except KeyboardInterrupt:
            log_interrupted = True  # the CSVs are whole; run.mcap is finished and says it was cut short
        log_time = log_clock.read()
    timings = {"pass1": run.timing, "solve": solve_time, "log": log_time}
    record = summary(run, solution, site, options, timings, sources)
    if log_interrupted:
        record["log_interrupted"] = True
    write_summary(args.out, record)
    _report(run, solution, site, timings)
    if run.partial or log_interrupted:
        raise KeyboardInterrupt  # everything is written: the CLI's one line and exit status 130
    return 0


def _detector(args: argparse.Namespace, site):
    # Imported here: the detector backends are heavy, and `--help` should stay fast.
    from frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.detector_config import load_detector_config
    from skygraph.errors import ConfigError, warn

    overrides = {} if args.params is None else load_detector_config(args.params)
    try:
        detector = MarkerDetector(DetectorConfig(site.dictionary, overrides, args.backend, args.site.parent))
    except ValueError as exc:
        raise ConfigError(args.params or args.site, str(exc)) from None
    if detector.ignored_overrides:
        warn(f"{args.params}: the apriltag backend ignores {', '.join(detector.ignored_overrides)} "
             "(OpenCV detector settings; use --backend opencv to apply them)")
    return detector


def _report(run, solution, site, timings) -> None:
    import sys

    from estimation.metrics import update_rate_hz

    def rate(n: int) -> str:
        return f"{n}/{run.frames_read} ({update_rate_hz(n, run.frames_read, run.frame_rate_hz):.1f} Hz)"

    parts = [f"camera {rate(solution.frames_with_camera)}"]
    parts += [f"{target.name} {rate(solution.frames_with_target(k))}" for k, target in enumerate(site.targets)]
    stages = ", ".join(f"{name} {t.wall_s:.1f} s" for name, t in timings.items())
    print(f"tracked {run.frames_read} frames with {solution.label} ({stages}): " + ", ".join(parts), file=sys.stderr)
