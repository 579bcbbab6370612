"""`skygraph track`: camera poses and target trajectories from a flight video.

The options become a `skygraph.paving.request.TrackRequest`; `skygraph.paving.run.run_track`
does the work. `add_batch_wide_arguments` gives `skygraph batch` the same options.
"""

from __future__ import annotations

import argparse
from pathlib import Path

# Light (dataclasses only): the request's choices and defaults are the options'.
from skygraph.paving.request import DETECTOR_BACKENDS, HOMOGRAPHY_METHODS, METHODS, TrackRequest, gps_pair

HELP = "estimate camera poses and target trajectories from a flight"

AIDS_GROUP = ("smoother aids", "used by --method smoother only (the other methods warn and ignore them)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from skygraph.cli.log_options import add_log_arguments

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
    add_method_arguments(parser)
    aids = parser.add_argument_group(*AIDS_GROUP)
    add_flight_aid_arguments(aids)
    add_aid_arguments(aids)
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory (created if "
                                                                               "missing)")
    add_log_arguments(parser)
    add_report_argument(parser)


def add_batch_wide_arguments(container) -> None:
    """track's options that `skygraph batch` takes once for every flight, in track's order:
    all but the flight's files (VIDEO, --camera, --site, --out), its logs and its clocks
    (--gps, --telemetry, --video-start, --log-start-time), which flight.yaml gives."""
    from skygraph.cli.log_options import add_log_options

    add_method_arguments(container)
    add_aid_arguments(container)
    add_log_options(container, start_time=False)
    add_report_argument(container)


def add_method_arguments(container) -> None:
    """--method and the options of the methods and the detector, --max-frames."""
    container.add_argument("--method", choices=METHODS, default=TrackRequest.method,
                           help="smoother (default): a factor graph over every marker corner of the whole flight "
                                "(GTSAM), cameras, targets and the feature markers together, with a 1-sigma per "
                                "axis; pnp: the paving paper's per-frame method (solvePnP on at least four "
                                "feature-marker centres, then each target through the plane at its marker height); "
                                "filter: a constant-velocity Kalman filter per target on the pnp positions, "
                                "bridging short gaps, with a 1-sigma per axis")
    container.add_argument("--rts", action="store_true",
                           help="with --method filter: add the Rauch-Tung-Striebel backward pass (each estimate then "
                                "uses the later frames too)")
    container.add_argument("--online", action="store_true",
                           help="with --method smoother: run the graph incrementally (fixed-lag iSAM2), one update "
                                "per frame, and report each frame's causal estimate, as an online user would have "
                                "had it (with the ground homographies; GPS and telemetry aids are batch-only for "
                                "now)")
    container.add_argument("--refine-intrinsics", action="store_true",
                           help="smoother: estimate the intrinsics (f, principal point, k1 k2 p1 p2) with "
                                "camera.yaml as their prior; pays off when the drone moves over the site (follow), "
                                "little in a hover, where the intrinsics trade off against the markers' poses")
    container.add_argument("--refine-readout", action="store_true",
                           help="smoother, batch: estimate the rolling shutter's readout time from the flight "
                                "(camera.yaml's readout_time_s, or 0, as its prior, 1-sigma 20 ms); it is reported "
                                "with its sigma in summary.json. Without it, camera.yaml's readout_time_s is used "
                                "as given")
    container.add_argument("--plane-z0", action="store_true",
                           help="with --method pnp: intersect target rays with the ground plane z = 0 instead of the "
                                "marker's height, as the paving paper did (biased for raised markers)")
    container.add_argument("--params", metavar="detector.yaml", type=Path,
                           help="marker detector settings: cv2.aruco.DetectorParameters fields by OpenCV's names, "
                                "plain YAML or as writeDetectorParameters writes them (as for skygraph detect)")
    container.add_argument("--backend", choices=DETECTOR_BACKENDS, default=TrackRequest.detector_backend,
                           help="marker detector: auto (default: the AprilTag library for AprilTag families, "
                                "else OpenCV), opencv or apriltag")
    container.add_argument("--full-frame", action="store_true",
                           help="search every frame whole at full resolution, in one thread (the old way: the same "
                                "corners, 0.3 %% more markers where they enter the view, twice the CPU on 4K video). "
                                "Default: decoding in its own "
                                "thread, full-resolution search only round each marker's predicted position, and the "
                                "whole frame at half resolution every 5 frames and whenever a marker is not where "
                                "predicted (skygraph.frontend.roi_detection)")
    container.add_argument("--max-frames", metavar="N", type=int, help="stop after the first N frames")


def add_flight_aid_arguments(container) -> None:
    """The aids that name one flight's files or clock: --gps, --telemetry, --video-start."""
    container.add_argument("--gps", metavar="TARGET=FILE", action="append",
                           help="a target's GNSS rover log, NMEA or CSV (repeatable, one per target): its antenna "
                                "at the marker centre (or at site.yaml's gps_antenna), converted to the site frame "
                                "through site.yaml's "
                                "origin; each fix goes to the frame nearest in time (within half a frame period), "
                                "moved to that frame's time along the log's velocity")
    container.add_argument("--telemetry", metavar="FILE.SRT", type=Path,
                           help="the drone's DJI SRT file: its GNSS position and abs_alt per frame as loose camera "
                                "fixes (0.5 m white noise on a learnt, wandering offset; needs site.yaml's origin); "
                                "RTK records (RtkFlag fixed or float) as centimetre camera positions with the "
                                "antenna's lever arm")
    container.add_argument("--gps-offset", metavar="TARGET=S[+-SIGMA]", action="append",
                           help="the clock offset of a target's rover log, seconds (video time = log time + S: a "
                                "log whose clock runs 0.3 s behind the video's has S = 0.3): S alone is known and "
                                "used as it is; S+-SIGMA is a prior the flight refines (estimated with its 1-sigma, "
                                "reported in summary.json). Default for every --gps log: 0+-1, unknown within a "
                                "second")
    container.add_argument("--telemetry-offset", metavar="S[+-SIGMA]",
                           help="the same for the SRT's positions (video time = SRT time + S); default 0+-1")
    container.add_argument("--telemetry-antenna", metavar="X,Y,Z",
                           help="the drone's GNSS antenna from the camera, metres, in the camera's axes (x right, "
                                "y down, z along the optical axis: 0,0,-0.15 is 15 cm above a nadir camera); "
                                "default 0,0,0. A target's antenna is site.yaml's targets[].gps_antenna")
    container.add_argument("--telemetry-antenna-sigma", metavar="M", type=float,
                           help="1-sigma per axis of --telemetry-antenna, metres, for the SRT's RTK records (the "
                                "antenna is then estimated about it; in a hover it bounds what RTK adds); default "
                                "0 (known) with --telemetry-antenna, 0.15 without")
    container.add_argument("--video-start", metavar="UTC-ISO",
                           help="UTC of the first video frame (ISO 8601, e.g. 2024-06-12T09:30:00.387Z), to put UTC "
                                "GPS logs on video time; default: from the SRT's clock when --telemetry is given")


def add_aid_arguments(container) -> None:
    """The aids' options that hold for any flight: --srt-utc-offset, --homography."""
    container.add_argument("--srt-utc-offset", metavar="HOURS", type=float, default=TrackRequest.srt_utc_offset_h,
                           help="the SRT clock's offset from UTC, hours (local = UTC + HOURS): real DJI files hold "
                                "the drone's local time, e.g. 2 for Central European Summer Time; default 0 (a UTC "
                                "clock, as skygraph simulate writes)")
    container.add_argument("--homography", choices=HOMOGRAPHY_METHODS, default=TrackRequest.homography,
                           help="ground homographies for frames with fewer than 4 feature markers (and the frames "
                                "either side), each to the last keyframe, with the equipment masked out: klt "
                                "(default; small motion, 10-30 ms a pair at 640 px), sift (copes with larger "
                                "motion; 0.1 s a pair at 640 px, ~0.3 s from 960 px up) or off")


def add_report_argument(container) -> None:
    container.add_argument("--no-report", action="store_true",
                           help="do not write report.html (the paving QC files, qc.json and <target>_passes.csv / "
                                "_speed.csv, are written anyway)")


def request_from_args(args: argparse.Namespace) -> TrackRequest:
    """The TrackRequest of the parsed options; InputError for a malformed --gps,
    --video-start or --log-start-time, or options that do not go together."""
    from skygraph.cli.log_options import log_start_time_ns
    from skygraph.paving.aids import parse_video_start
    from skygraph.paving.request import gps_offset, parse_antenna, parse_offset

    return TrackRequest(
        video=args.video, camera=args.camera, site=args.site, out=args.out,
        gps=tuple(gps_pair(text) for text in args.gps or ()), telemetry=args.telemetry,
        gps_offsets=tuple(gps_offset(text) for text in args.gps_offset or ()),
        telemetry_offset=(None if args.telemetry_offset is None
                          else parse_offset("--telemetry-offset", args.telemetry_offset)),
        telemetry_antenna_m=(None if args.telemetry_antenna is None
                             else parse_antenna("--telemetry-antenna", args.telemetry_antenna)),
        telemetry_antenna_sigma_m=args.telemetry_antenna_sigma,
        video_start_utc_ns=None if args.video_start is None else parse_video_start(args.video_start),
        log_start_time_ns=log_start_time_ns(args), **_batch_wide_values(args),
    )


def batch_wide_fields(args: argparse.Namespace) -> dict:
    """TrackRequest field -> value of each batch-wide option (add_batch_wide_arguments)
    that the command line set to other than its default, a relative --params made
    absolute (the flights run elsewhere)."""
    values = _batch_wide_values(args)
    if values["detector_params"] is not None:
        values["detector_params"] = values["detector_params"].absolute()
    return {name: value for name, value in values.items() if value != getattr(TrackRequest, name)}


def _batch_wide_values(args: argparse.Namespace) -> dict:
    return {
        "method": args.method, "rts": args.rts, "online": args.online, "refine_intrinsics": args.refine_intrinsics,
        "refine_readout": args.refine_readout,
        "plane_z0": args.plane_z0, "detector_params": args.params, "detector_backend": args.backend,
        "full_frame": args.full_frame, "max_frames": args.max_frames, "srt_utc_offset_h": args.srt_utc_offset,
        "homography": args.homography, "log_image_rate_hz": args.log_image_rate,
        "log_image_width_px": args.log_image_width, "report": not args.no_report,
    }


def run(args: argparse.Namespace) -> int:
    import sys

    from skygraph.paving.run import run_track

    outcome = run_track(request_from_args(args))
    for line in outcome.closing_lines():
        print(line, file=sys.stderr)
    if outcome.partial:
        raise KeyboardInterrupt  # everything is written: the CLI's one line and exit status 130
    return 0
