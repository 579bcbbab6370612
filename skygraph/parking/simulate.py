"""Writing a simulated parking flight in the contract's layout (`skygraph simulate parking`).

DIR/video.mp4, DIR/camera.yaml (what the operator believes: the true camera
unless a calibration error is asked for), DIR/vehicle.yaml, and under
DIR/truth/, all in the map frame (the vehicle origin at frame 0, x forward,
y left): vehicle.csv (t,frame,x,y,yaw: the vehicle origin, yaw in radians),
spots.csv (spot_id,corner,x,y: the four inner corners of every spot, plus
`paint`, the paint coverage left at the corner, 0 where worn through),
camera.csv (as skygraph track writes it), spot_visibility.csv
(frame,spot_id,corner,visible: in the image and not hidden by a car, plus
`in_view`), camera_true.yaml and simulation.json (configuration, target spot,
figures).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skygraph.datasets.parking import ParkingConfig, ParkingFlight, simulate_parking
from skygraph.datasets.parking_lot import LotLayout
from skygraph.datasets.scene import invert, marker_area_ratio
from skygraph.datasets.video_writer import VideoWriter
from skygraph.frontend.types import Vehicle
from skygraph.config import save_camera, vehicle_to_yaml
from skygraph.errors import ConfigError
from skygraph.outputs import atomic_write_text, write_camera_csv, write_csv, write_json
from skygraph.paving.simulate import camera_model, parse_calibration_error, parse_noise

VEHICLE_TRUTH_COLUMNS = ("t", "frame", "x", "y", "yaw")
SPOT_COLUMNS = ("spot_id", "corner", "x", "y")
VISIBILITY_COLUMNS = ("frame", "spot_id", "corner", "visible")


def vehicle_of(flight: ParkingFlight) -> Vehicle:
    v = flight.vehicle
    return Vehicle(v.dictionary, v.marker_id, v.marker_size_m, v.marker_height_m, v.length_m, v.width_m,
                   v.rear_overhang_m, tuple(float(c) for c in v.marker_offset_m), float(v.marker_yaw_deg))


@dataclass(frozen=True)
class ParkingReport:
    out_dir: Path
    frames: int
    seconds_per_frame: float
    """Wall time per frame, rendering and encoding."""
    marker_area_ratio: float
    """Mean S_m (roof marker image area / image area) while wholly in view; NaN if never."""
    marker_in_view: float
    """Fraction of frames with the whole roof marker in the image."""
    corners_visible: float
    """Mean spot corners visible per frame (in view, not hidden by a car)."""
    video_backend: str


def write_parking_truth(flight: ParkingFlight, out_dir: Path) -> None:
    """Everything but the video: known before a frame is rendered, so an interrupted
    run still leaves consistent configuration and truth."""
    truth = out_dir / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    note = "simulated 4K camera, 55 deg horizontal field of view (skygraph simulate parking)"
    if not flight.config.calibration_error.is_zero:
        note += "; deliberately wrong calibration, see truth/camera_true.yaml"
    save_camera(out_dir / "camera.yaml", camera_model(flight.reported_camera), note)
    save_camera(truth / "camera_true.yaml", camera_model(flight.camera), "the camera the frames were rendered with")
    atomic_write_text(out_dir / "vehicle.yaml", vehicle_to_yaml(vehicle_of(flight)))

    frames = np.arange(flight.frames)
    write_camera_csv(truth / "camera.csv", flight.t_s, frames, flight.map_T_cam)
    write_csv(truth / "vehicle.csv", VEHICLE_TRUTH_COLUMNS,
              ((float(t), int(f), *pose) for t, f, pose in zip(flight.t_s, frames, flight.vehicle_xy_yaw)))
    corners, paint = flight.spot_corners_map, flight.spot_paint
    write_csv(truth / "spots.csv", (*SPOT_COLUMNS, "paint"),
              ((int(spot_id), c, *corners[i, c], float(paint[i, c]))
               for i, spot_id in enumerate(flight.spot_ids) for c in range(4)))
    in_view, visible = flight.corner_visibility
    ids = flight.spot_ids
    write_csv(truth / "spot_visibility.csv", (*VISIBILITY_COLUMNS, "in_view"),
              ((f, int(ids[i]), c, int(visible[f, i, c]), int(in_view[f, i, c]))
               for f in range(flight.frames) for i in range(len(ids)) for c in range(4)))


def marker_figures(flight: ParkingFlight) -> tuple[float, float]:
    """(mean S_m of the roof marker while wholly in view, fraction of frames it is)."""
    ratios = np.array([marker_area_ratio(flight.camera, invert(flight.map_T_cam[f]), flight.marker_corners_map(f))
                       for f in range(flight.frames)])
    seen = np.isfinite(ratios)
    return (float(ratios[seen].mean()) if seen.any() else float("nan")), float(seen.mean())


def write_parking(flight: ParkingFlight, out_dir: str | Path, crf: int = 18) -> ParkingReport:
    from tqdm import tqdm

    out_dir = Path(out_dir)
    write_parking_truth(flight, out_dir)
    camera = flight.camera
    started = time.perf_counter()
    with VideoWriter(out_dir / "video.mp4", camera.width_px, camera.height_px, flight.config.fps, crf=crf) as video:
        for frame in tqdm(range(flight.frames), desc="simulate", unit="frame", file=sys.stderr, disable=None):
            video.write(flight.render_frame(frame))
    elapsed = time.perf_counter() - started

    ratio, in_view = marker_figures(flight)
    visible = float(flight.corner_visibility[1].reshape(flight.frames, -1).sum(axis=1).mean())
    report = ParkingReport(out_dir, flight.frames, elapsed / flight.frames, ratio, in_view, visible, video.backend)
    write_json(out_dir / "truth" / "simulation.json", {
        "scenario": "parking",
        "config": dataclasses.asdict(flight.config),
        "image_size": [camera.width_px, camera.height_px],
        "target_spot_id": flight.target_spot_id,
        "parked_cars": len(flight.lot.cars),
        "stray_marker_ids": list(flight.stray_marker_ids),
        "manoeuvre_end_s": flight.manoeuvre.end_s,
        "seconds_per_frame": report.seconds_per_frame,
        "marker_area_ratio": report.marker_area_ratio,
        "marker_in_view": report.marker_in_view,
        "corners_visible_per_frame": report.corners_visible,
        "video_backend": report.video_backend,
    })
    return report


# ---------------------------------------------------------------------------
# the CLI's parking branch

#: ParkingConfig (and LotLayout) field -> the CLI option that sets it.
OPTION_OF_FIELD = {
    "seed": "--seed", "frames": "--frames", "fps": "--fps", "width_px": "--width", "altitude_m": "--altitude",
    "speed_mps": "--speed", "occupancy": "--occupancy", "wear": "--wear", "supersample": "--supersample",
    "dictionary": "--dictionary", "marker_id": "--dictionary", "spot_width_m": "--spot-size",
    "spot_depth_m": "--spot-size", "layout": "--spot-size", "turn_radius_m": "--spot-size",
}
DEFAULT_ALTITUDE_M = ParkingConfig.altitude_m

#: Options of paving alone, with their defaults: given to parking, they are an error.
_PAVING_ONLY = (
    ("target", "--target", "roller"), ("pass_length", "--pass-length", None), ("gimbal_pitch", "--gimbal-pitch", -90.0),
    ("survey_sigma", "--survey-sigma", 0.05), ("origin", "--origin", None), ("gps", "--gps", None),
    ("gps_rate", "--gps-rate", None), ("gps_sigma", "--gps-sigma", None), ("gps_dropout", "--gps-dropout", None),
    ("gps_outage", "--gps-outage", None), ("srt", "--srt", False), ("srt_sigma", "--srt-sigma", None),
    ("srt_altitude_bias", "--srt-altitude-bias", None),
)


def _config_error(exc: ValueError) -> ConfigError:
    field_name, _, message = str(exc).partition(": ")
    option = OPTION_OF_FIELD.get(field_name)
    return ConfigError(option, message) if option else ConfigError("simulate parking", str(exc))


def parse_spot_size(text: str) -> tuple[float, float]:
    """'2.5x5' -> (2.5, 5.0): spot width (separator centre to centre) and depth, metres."""
    width, sep, depth = text.lower().partition("x")
    try:
        values = (float(width), float(depth)) if sep else None
    except ValueError:
        values = None
    if values is None or not all(math.isfinite(v) for v in values):
        raise ConfigError("--spot-size", f"expected WIDTHxDEPTH in metres, e.g. 2.5x5, got {text!r}")
    return values


def parking_config(**options) -> ParkingConfig:
    """ParkingConfig from CLI-level options, with ConfigError naming the option."""
    from skygraph.datasets.parking import EgoVehicle

    spot_size = options.pop("spot_size", None)
    dictionary = options.pop("dictionary", None)
    try:
        if spot_size is not None:
            options["layout"] = LotLayout(spot_width_m=spot_size[0], spot_depth_m=spot_size[1])
        if dictionary is not None:
            options["vehicle"] = EgoVehicle(dictionary=dictionary)
        return ParkingConfig(**options)
    except ValueError as exc:
        raise _config_error(exc) from None


def run_parking(args: argparse.Namespace) -> int:
    """`skygraph simulate parking`: options already parsed by skygraph.cli.simulate."""
    for name, option, default in _PAVING_ONLY:
        if getattr(args, name, default) != default:
            raise ConfigError(option, "applies to the paving scenario only")
    if getattr(args, "follow_mode", None) not in (None, "pid"):
        raise ConfigError("--follow-mode", "parking follows with the PID follower only (pid)")
    if getattr(args, "follow_mode", None) is not None and not args.follow:
        raise ConfigError("--follow-mode", "needs --follow")
    altitude = DEFAULT_ALTITUDE_M if args.altitude is None else args.altitude
    for option, value in (("--altitude", altitude), ("--fps", args.fps), ("--speed", args.speed),
                          ("--occupancy", args.occupancy), ("--wear", args.wear)):
        if not math.isfinite(value):
            raise ConfigError(option, f"expected a finite number, got {value}")
    height = round(2160 * args.width / 3840)
    if args.width % 2 or height % 2:
        raise ConfigError("--width", f"expected a width giving an even 16:9 image (H.264), e.g. 640, 960, 1920, 3840; got {args.width}")
    if not 0 <= args.crf <= 51:
        raise ConfigError("--crf", f"expected 0..51, got {args.crf}")
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(args.out, "exists and is not a directory")
    config = parking_config(
        seed=args.seed, frames=args.frames, fps=args.fps, width_px=args.width, altitude_m=altitude,
        follow=args.follow, speed_mps=args.speed, occupancy=args.occupancy, wear=args.wear,
        supersample=args.supersample, dictionary=args.dictionary,
        spot_size=parse_spot_size(args.spot_size) if args.spot_size else None,
        degradations=parse_noise(args.noise), calibration_error=parse_calibration_error(args.calibration_error, args.width),
    )
    try:
        flight = simulate_parking(config)
    except ValueError as exc:
        raise _config_error(exc) from None
    report = write_parking(flight, args.out, crf=args.crf)
    mode = "following" if config.follow else "hovering"
    print(f"simulated {report.frames} frames ({args.width}x{height} at {config.fps:g} fps, {mode} at {config.altitude_m:g} m): "
          f"{report.seconds_per_frame:.3f} s per frame")
    print(f"roof marker in view in {100 * report.marker_in_view:.0f} % of frames, S_m {report.marker_area_ratio:.3g}; "
          f"{len(flight.lot.spots)} spots, {report.corners_visible:.1f} inner corners visible per frame; "
          f"parks in spot {flight.target_spot_id}")
    print(f"wrote {args.out}/ (video.mp4 via {report.video_backend}, camera.yaml, vehicle.yaml, truth/)")
    return 0
