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
    parser.add_argument("--method", choices=["pnp"], default="pnp",
                        help="pnp: the paving paper's per-frame method (solvePnP on at least four feature-marker "
                             "centres, then each target through the plane at its marker height)")
    parser.add_argument("--plane-z0", action="store_true",
                        help="intersect target rays with the ground plane z = 0 instead of the marker's height, "
                             "as the paving paper did (biased for raised markers)")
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
    from dataclasses import asdict

    from datasets.video import iter_frames, probe_video
    from skygraph.config import load_camera, load_site
    from skygraph.errors import ConfigError, InputError
    from skygraph.mcap_log import log_settings_from_args, open_run_log
    from skygraph.track import TrackInterrupted, TrackOptions, track_frames, write_outputs

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError("--max-frames", f"expected a positive number of frames, got {args.max_frames}")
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
    detector = _detector(args, site)
    options = TrackOptions(method=args.method, plane_z0=args.plane_z0)
    sources = {"video": str(args.video), "camera": str(args.camera), "site": str(args.site)}
    total = video.frame_count if args.max_frames is None else min(args.max_frames, video.frame_count or args.max_frames)
    log_settings = log_settings_from_args(args)
    # The log's context finishes run.mcap (summary, indexes) however the run ends.
    with open_run_log(args.out / "run.mcap", camera, site, options.method, video.fps, log_settings,
                      {"options": asdict(options), "sources": sources},
                      {"camera.yaml": args.camera, "site.yaml": args.site}) as log:
        try:
            result = track_frames(iter_frames(args.video, stop=args.max_frames), detector, camera, site, options,
                                  video.fps, total, log)
        except TrackInterrupted as interrupted:
            write_outputs(args.out, interrupted.run, site, options, sources)
            raise
        write_outputs(args.out, result, site, options, sources)
    _report(result, site)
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


def _report(result, site) -> None:
    import sys

    from estimation.metrics import update_rate_hz

    cameras = sum(e.camera.ok for e in result.estimates)
    parts = [f"camera {cameras}/{result.frames_read} frames "
             f"({update_rate_hz(cameras, result.frames_read, result.frame_rate_hz):.1f} Hz)"]
    for index, target in enumerate(site.targets):
        n = sum(e.targets[index].ok for e in result.estimates)
        parts.append(f"{target.name} {n}/{result.frames_read} ({update_rate_hz(n, result.frames_read, result.frame_rate_hz):.1f} Hz)")
    print(f"tracked {result.frames_read} frames in {result.wall_time_s:.1f} s: " + ", ".join(parts), file=sys.stderr)
