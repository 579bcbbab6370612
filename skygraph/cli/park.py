"""`skygraph park`: map the parking spots of a flight and measure car-to-spot distances.

The options become a `ParkRequest` (skygraph.parking.request); `run_park`
(skygraph.parking.run) does the work. Options not given are left out of the
request, so every default is the request's own.
"""

from __future__ import annotations

import argparse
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
    parser.add_argument("--method", choices=["scale", "smoother"],
                        help="scale (default): the parking thesis's method, the ground's pixels per centimetre "
                             "from the roof marker's perimeter (Equation 3.1) and distances measured in the "
                             "(undistorted) image, no std; smoother: a factor graph over every spot corner and "
                             "roof-marker corner of the flight (GTSAM), with a 1-sigma per distance")
    parser.add_argument("--spot-size", metavar="WxD",
                        help="spot width (separator centre to centre) and depth (entrance to the back line's "
                             "centre), metres; default 2.5x5")
    parser.add_argument("--perimeter-law", metavar="A,B|FILE.json",
                        help="Equation 3.1 for this camera, m_px = a / h^b (h: camera to roof marker, metres; "
                             "m_px: the marker's perimeter in undistorted pixels of the video): two numbers, or "
                             "the JSON that scripts/fit_perimeter_law.py writes; default: the ideal pinhole's, "
                             "a = 4 * marker_size * focal length, b = 1")
    parser.add_argument("--tracker", choices=["homography", "centre"],
                        help="spot ids: homography (default: centres compared in the map's ground plane, through "
                             "SIFT ground homographies with the car masked; a spot keeps its id out of view) or "
                             "centre (centre distance between consecutive frames)")
    parser.add_argument("--working-width", metavar="PX", type=int,
                        help="spots are found on frames downscaled to this width (default 1920; never upscaled)")
    parser.add_argument("--params", metavar="detector.yaml", type=Path,
                        help="marker detector settings: cv2.aruco.DetectorParameters fields by OpenCV's names")
    parser.add_argument("--backend", choices=["auto", "opencv", "apriltag"],
                        help="marker detector backend (as for skygraph detect)")
    parser.add_argument("--max-frames", metavar="N", type=int, help="stop after the first N frames")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory (created if missing)")
    from skygraph.cli.log_options import add_log_arguments

    add_log_arguments(parser)


def parse_perimeter_law(text: str):
    """--perimeter-law A,B as (a, b), or FILE.json as its Path (read by run_park)."""
    from skygraph.errors import InputError

    parts = text.split(",")
    if len(parts) == 2:
        try:
            return tuple(float(p) for p in parts)
        except ValueError:
            pass
    if not Path(text).is_file():
        raise InputError("--perimeter-law", f"expected A,B (two numbers) or a JSON file, got {text!r}")
    return Path(text)


#: argparse dest -> the ParkRequest field it sets, for the options given as they are.
FIELD_OF_OPTION = {
    "video": "video", "camera": "camera", "vehicle": "vehicle", "out": "out", "method": "method",
    "tracker": "tracker", "working_width": "working_width_px", "params": "detector_params",
    "backend": "detector_backend", "max_frames": "max_frames", "log_image_rate": "log_image_rate_hz",
    "log_image_width": "log_image_width_px",
}


def park_request(args: argparse.Namespace):
    """The ParkRequest of `skygraph park ...`; options not given keep the request's defaults."""
    from skygraph.cli.log_options import log_start_time_ns
    from skygraph.cli.specs import parse_spot_size
    from skygraph.parking.request import ParkRequest

    fields = {name: getattr(args, dest) for dest, name in FIELD_OF_OPTION.items() if getattr(args, dest) is not None}
    if args.spot_size is not None:
        fields["spot_size_m"] = parse_spot_size(args.spot_size)
    if args.perimeter_law is not None:
        fields["perimeter_law"] = parse_perimeter_law(args.perimeter_law)
    return ParkRequest(**fields, log_start_time_ns=log_start_time_ns(args))


def run(args: argparse.Namespace) -> int:
    import sys

    from skygraph.parking.run import run_park

    outcome = run_park(park_request(args))
    print(outcome.status_line, file=sys.stderr)
    if outcome.partial:
        raise KeyboardInterrupt  # the outputs are written and say so; the command exits as interrupted
    return 0
