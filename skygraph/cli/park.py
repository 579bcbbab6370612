"""`skygraph park`: map the parking spots of a flight and measure car-to-spot distances."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "map parking spots and measure car-to-spot distances"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Find the parking spots of a drone video and the car with the roof marker of vehicle.yaml, map the spots' "
        "inner corners and measure, frame by frame, the distance from the vehicle origin (rear-axle midpoint on "
        "the ground) to each corner. Writes, in --out, spots.csv (spot_id,corner,x,y,frames_seen; the map frame: "
        "the ground, origin at the vehicle origin in the first frame with the roof marker, x forward, y left, "
        "metres), vehicle.csv (t,frame,x,y,yaw), distances.csv (t,frame,spot_id,corner,distance,std,seen: "
        "seen 1 for a corner seen in that frame, 0 for one mapped before), summary.json, run.mcap (Foxglove) and "
        "report.html (lot map, car path, distances over time)."
    )
    parser.add_argument("video", metavar="VIDEO", type=Path, help="the flight video")
    parser.add_argument("--camera", metavar="camera.yaml", type=Path, required=True,
                        help="camera intrinsics (OpenCV FileStorage, as skygraph calibrate writes it)")
    parser.add_argument("--vehicle", metavar="vehicle.yaml", type=Path, required=True,
                        help="the car: roof marker dictionary, id, size and height, body size, marker offset")
    parser.add_argument("--method", choices=["scale", "smoother"], default="scale",
                        help="scale (default): the parking thesis's method, the ground's pixels per centimetre "
                             "from the roof marker's perimeter (Equation 3.1) and distances measured in the "
                             "(undistorted) image, no std; smoother: a factor graph over every spot corner and "
                             "roof-marker corner of the flight (GTSAM), with a 1-sigma per distance")
    parser.add_argument("--spot-size", metavar="WxD", default="2.5x5",
                        help="spot width (separator centre to centre) and depth (entrance to the back line's "
                             "centre), metres; default 2.5x5")
    parser.add_argument("--perimeter-law", metavar="A,B|FILE.json",
                        help="Equation 3.1 for this camera, m_px = a / h^b (h: camera to roof marker, metres; "
                             "m_px: the marker's perimeter in undistorted pixels of the video): two numbers, or "
                             "the JSON that scripts/fit_perimeter_law.py writes; default: the ideal pinhole's, "
                             "a = 4 * marker_size * focal length, b = 1")
    parser.add_argument("--tracker", choices=["homography", "centre"], default="homography",
                        help="spot ids: homography (default: centres compared in the map's ground plane, through "
                             "SIFT ground homographies with the car masked; a spot keeps its id out of view) or "
                             "centre (centre distance between consecutive frames)")
    parser.add_argument("--working-width", metavar="PX", type=int, default=1920,
                        help="spots are found on frames downscaled to this width (default 1920; never upscaled)")
    parser.add_argument("--params", metavar="detector.yaml", type=Path,
                        help="marker detector settings: cv2.aruco.DetectorParameters fields by OpenCV's names")
    parser.add_argument("--backend", choices=["auto", "opencv", "apriltag"], default="auto",
                        help="marker detector backend (as for skygraph detect)")
    parser.add_argument("--max-frames", metavar="N", type=int, help="stop after the first N frames")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory (created if missing)")
    from skygraph.logs.track import add_log_arguments

    add_log_arguments(parser)


def parse_perimeter_law(text: str | None, camera, vehicle):
    """The --perimeter-law option as a PerimeterLaw (the pinhole's when not given)."""
    from skygraph.frontend.vehicle_pose import PerimeterLaw
    from skygraph.errors import ConfigError, InputError

    if text is None:
        return PerimeterLaw.pinhole(camera, vehicle.marker_size_m)
    parts = text.split(",")
    if len(parts) == 2:
        try:
            a, b = (float(p) for p in parts)
        except ValueError:
            a = b = None
        if a is not None:
            try:
                return PerimeterLaw(a, b, None, "given")
            except ValueError as exc:
                raise ConfigError("--perimeter-law", str(exc)) from None
    path = Path(text)
    if not path.is_file():
        raise InputError("--perimeter-law", f"expected A,B (two numbers) or a JSON file, got {text!r}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        law = PerimeterLaw(float(data["a"]), float(data["b"]), data.get("r2"), str(path))
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        detail = f"missing {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0]
        raise ConfigError(path, f"expected JSON with numbers a and b (scripts/fit_perimeter_law.py), "
                                f"{detail}") from None
    return law


#: Every file a park run may write in DIR: a rerun removes the previous run's that it
#: does not write itself.
PARK_OUTPUTS = ("spots.csv", "vehicle.csv", "distances.csv", "run.mcap", "summary.json", "report.html")


def run(args: argparse.Namespace) -> int:
    import contextlib

    # The outputs are staged and replace DIR's as one set (as track's): a rerun stopped
    # anywhere leaves DIR holding one consistent run.
    with contextlib.ExitStack() as stack:
        return _run(args, stack)


def _run(args: argparse.Namespace, stack) -> int:
    import sys

    from skygraph.datasets.video import VideoDamage, iter_frames, probe_video
    from skygraph.outputs import StagedOutputs
    from skygraph.config import load_camera, load_vehicle
    from skygraph.errors import ConfigError, InputError, warn
    from skygraph.logs.track import ImageSpool, log_settings_from_args
    from skygraph.parking.park import ParkOptions, Stopwatch, park_frames, solve_park, summary, write_outputs, write_summary
    from skygraph.logs.park import ParkLog, log_park
    from skygraph.parking.simulate import parse_spot_size

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError("--max-frames", f"expected a positive number of frames, got {args.max_frames}")
    if args.working_width < 64:
        raise InputError("--working-width", f"expected at least 64 pixels, got {args.working_width}")
    if args.out.exists() and not args.out.is_dir():
        raise InputError(args.out, "exists and is not a directory")
    camera = load_camera(args.camera)
    vehicle = load_vehicle(args.vehicle)
    width, depth = parse_spot_size(args.spot_size)
    law = parse_perimeter_law(args.perimeter_law, camera, vehicle)
    video = probe_video(args.video)
    if (camera.width_px, camera.height_px) != (video.width_px, video.height_px):
        raise ConfigError(args.camera, f"image size {camera.width_px}x{camera.height_px} does not match the video's "
                                       f"{video.width_px}x{video.height_px} ({args.video}); calibrate at the video's "
                                       "resolution")
    log_settings = log_settings_from_args(args)
    detector = _detector(args, vehicle, camera)
    from skygraph.frontend.spots import SpotGeometry
    from skygraph.frontend.spot_tracking import TrackerConfig

    try:
        options = ParkOptions(method=args.method, geometry=SpotGeometry(width, depth),
                              tracker=TrackerConfig(method=args.tracker), working_width_px=args.working_width, law=law)
    except ValueError as exc:
        raise ConfigError("--spot-size", str(exc)) from None
    sources = {"video": str(args.video), "camera": str(args.camera), "vehicle": str(args.vehicle)}
    total = video.frame_count if args.max_frames is None else min(args.max_frames, video.frame_count or args.max_frames)
    args.out.mkdir(parents=True, exist_ok=True)
    staged = stack.enter_context(StagedOutputs(args.out))
    staging = staged.directory

    log_interrupted = False
    damage = VideoDamage(args.video)
    with ImageSpool(camera, log_settings, video.fps, directory=args.out) as spool:
        run_ = park_frames(iter_frames(args.video, stop=args.max_frames, damage=damage), detector, camera, vehicle,
                           options, video.fps, total, spool)
        for line in damage.messages():
            warn(line)
        if not run_.records:
            if run_.partial:
                raise KeyboardInterrupt
            raise InputError(args.video, f"roof marker {vehicle.marker_id} ({vehicle.dictionary}) not found in any of "
                                         f"the {run_.frames_read} frames read: check vehicle.yaml's dictionary and "
                                         "marker_id")
        if run_.skipped_before_marker:
            warn(f"the roof marker first shows in frame {run_.records[0].frame}: the {run_.skipped_before_marker} "
                 "frames before it are left out, and the map frame starts there")
        if spool.failed:
            warn(f"JPEG encoding failed for {spool.failed} frames: run.mcap has no image of them")
        no_marker = sum(r.scale is None for r in run_.records)
        if no_marker:
            warn(f"roof marker not found in {no_marker} frames after the first: the car is not placed in them")
        solution, solve_time = solve_park(run_, camera, vehicle, options)
        if solution.fallback_reason:
            warn(f"--method {solution.requested}: {solution.fallback_reason}")
        write_outputs(staging, solution)
        log_clock = Stopwatch()
        run_config = {"options": _options_record(options, law), "sources": sources,
                      **({"fallback": solution.fallback_reason} if solution.fallback_reason else {})}
        attachments = {"camera.yaml": args.camera.read_bytes(), "vehicle.yaml": args.vehicle.read_bytes()}
        try:
            with ParkLog(staging / "run.mcap", camera, vehicle, solution.label, video.fps, log_settings, run_config,
                         attachments) as log:
                log_park(log, run_.records, solution, spool, partial=run_.partial)
        except KeyboardInterrupt:
            log_interrupted = True  # the CSVs are whole; run.mcap is finished and says it was cut short
        log_time = log_clock.read()
    timings = {"pass1": run_.timing, "solve": solve_time, "log": log_time}
    record = summary(run_, solution, options, timings, sources, law)
    if log_interrupted:
        record["log_interrupted"] = True
    if damage.undecodable or damage.missing_at_end:
        record["video_damage"] = {"corrupt_frames_skipped": list(damage.undecodable),
                                  "frames_missing_at_end": damage.missing_at_end,
                                  "frames_claimed": damage.claimed_frames}
    write_summary(staging, record)
    staged.commit(PARK_OUTPUTS)
    from skygraph.report.park import write_park_report

    write_park_report(args.out, vehicle=vehicle)
    stages = ", ".join(f"{name} {t.wall_s:.1f} s" for name, t in timings.items())
    print(f"parked {run_.frames_read} frames with {solution.label} ({stages}): {record['spots_found']} spots, "
          f"{record['corners_mapped']} corners mapped, {record['corners_per_frame']['mean']} corners a frame, "
          f"car placed in {record['frames_with_vehicle']} frames", file=sys.stderr)
    if run_.partial or log_interrupted:
        raise KeyboardInterrupt
    return 0


def _options_record(options, law) -> dict:
    from dataclasses import asdict

    return {"method": options.method, "tracker": options.tracker.method, "spot_size_m": [options.geometry.width_m,
            options.geometry.depth_m], "working_width_px": options.working_width_px,
            "perimeter_law": {"a": law.a, "b": law.b, "r2": law.r2, "source": law.source},
            "preprocess": asdict(options.preprocess)}


def _detector(args: argparse.Namespace, vehicle, camera):
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.config.detector import load_detector_config
    from skygraph.errors import ConfigError, warn

    overrides = {} if args.params is None else load_detector_config(args.params)
    try:
        detector = MarkerDetector(DetectorConfig(vehicle.dictionary, overrides, args.backend, args.vehicle.parent),
                                  camera)
    except ValueError as exc:
        raise ConfigError(args.params or args.vehicle, str(exc)) from None
    if detector.ignored_overrides:
        warn(f"{args.params}: the apriltag backend ignores {', '.join(detector.ignored_overrides)}")
    return detector
