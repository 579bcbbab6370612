"""`skygraph simulate`: render a simulated flight with exact ground truth."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

HELP = "render a simulated flight with exact ground truth"

#: Scenarios that exist; parking is written by skygraph.parking.simulate.
SCENARIOS = ("paving", "parking")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from skygraph.paving.simulate import CALIBRATION_HELP, NOISE_HELP

    parser.description = (
        "Render a drone flight over a marker-surveyed site exactly (every surface a plane, real lens "
        "distortion) and write DIR/video.mp4, DIR/camera.yaml, DIR/site.yaml (surveyed, noisy positions) and "
        "the ground truth under DIR/truth/; with --gps and --srt also each target's GNSS rover log (DIR/gps/) and "
        "the drone's DJI telemetry (DIR/video.SRT), times from frame 0 at 2024-06-12 09:30:00.387 UTC. Prints "
        "seconds per frame, S_m (marker area / image area) and where the logs went."
    )
    parser.add_argument("scenario", choices=SCENARIOS, help="paving: the paving paper's field test (a roller on an 8 m road); "
                        "parking: the parking thesis's car park (a car with a roof marker parks; DIR/vehicle.yaml, "
                        "truth in the map frame: truth/vehicle.csv, spots.csv, camera.csv, spot_visibility.csv)")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="random seed (layout, survey noise, flight, sensor noise); default 0")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames to render (default: paving 250, 10 s at 25 fps; parking the whole manoeuvre)")
    parser.add_argument("--altitude", type=float, default=None, metavar="M",
                        help="camera height above the ground, metres (default: paving 20, the paper flew 13-27; parking 22)")
    parser.add_argument("--follow", action="store_true", help="follow the target instead of hovering over the marked section")
    parser.add_argument("--follow-mode", choices=("pid", "smooth"), default=None,
                        help="with --follow: pid (default), the parking thesis's decoupled PID follower on the target's "
                             "marker (dead bands, output limits, virtual-stick lag, gusts, altitude wander up to 1 m; the "
                             "drone yaws as the controller says, image top kept north; nadir camera only); smooth, an "
                             "idealised follower with velocity feed-forward at an exact height, kept because it can tilt "
                             "the gimbal (--gimbal-pitch) and keeps the target centred at cruise")
    parser.add_argument("--width", type=int, default=3840, metavar="PX",
                        help="image width; the 4K camera is scaled to it, K included (default 3840; e.g. 960 for quick runs)")
    parser.add_argument("--fps", type=float, default=25.0, help="frame rate (default 25)")
    parser.add_argument("--speed", type=float, default=1.5, metavar="M/S", help="target cruising speed, m/s (default 1.5)")
    parser.add_argument("--target", choices=("roller", "trolley"), default="roller",
                        help="roller (marker 1.10 m up, kind roller) or trolley (0.85 m, kind other)")
    parser.add_argument("--calibration-error", default="none", metavar="SPEC", help=CALIBRATION_HELP)
    parser.add_argument("--noise", default="none", metavar="SPEC", help=NOISE_HELP)
    parser.add_argument("--survey-sigma", type=float, default=0.05, metavar="M", help="survey noise 1-sigma per axis, metres (default 0.05)")
    parser.add_argument("--dictionary", default="DICT_6X6_250", help="cv2.aruco predefined dictionary (default DICT_6X6_250)")
    parser.add_argument("--pass-length", type=float, default=None, metavar="M", help="length of a pass (default: fits the hover view; 25 m following)")
    parser.add_argument("--gimbal-pitch", type=float, default=-90.0, metavar="DEG", help="camera pitch, -90 straight down (default)")
    parser.add_argument("--supersample", type=int, default=4, metavar="N",
                        help="sub-samples per pixel per axis on markers (default 4; 2, 4 and 8 are exact on remap's grid)")
    parser.add_argument("--crf", type=int, default=18, help="H.264 quality, lower is better (default 18)")
    parser.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                        help="WGS84 origin of the site's ENU frame (degrees, ellipsoidal metres), written into site.yaml "
                             "as origin (frame stays enu; the truth stays in ENU); default 52.23631,6.86102,85.0")
    parser.add_argument("--gps", choices=("nmea", "csv"), default=None, metavar="FORMAT",
                        help="write each target's GNSS rover log to DIR/gps/<target>.nmea or .csv (nmea or csv): the "
                             "antenna at the marker centre, white noise, UTC on whole multiples of the period")
    parser.add_argument("--gps-rate", type=float, default=None, metavar="HZ", help="with --gps: fixes per second (default 1)")
    parser.add_argument("--gps-sigma", type=float, default=None, metavar="M",
                        help="with --gps: 1-sigma per horizontal axis, metres, vertical twice it (default 0.02, RTK fixed)")
    parser.add_argument("--gps-dropout", type=float, default=None, metavar="P",
                        help="with --gps: probability that an epoch has no fix, 0..0.9 (default 0); outages of random length")
    parser.add_argument("--gps-outage", type=float, default=None, metavar="S",
                        help="with --gps: mean length of an outage, seconds (default 3)")
    parser.add_argument("--srt", action="store_true",
                        help="write the drone's DJI telemetry to DIR/video.SRT, one entry per frame: its GNSS position "
                             "with a slowly wandering error (1.5 m per axis), altitude above sea level with a drifting "
                             "barometric bias (up to 2 m), camera settings")
    parser.add_argument("--srt-sigma", type=float, default=None, metavar="M",
                        help="with --srt: 1-sigma of the drone's GNSS error per horizontal axis, metres (default 1.5)")
    parser.add_argument("--srt-altitude-bias", type=float, default=None, metavar="M",
                        help="with --srt: largest barometric altitude error, metres (default 2)")
    parser.add_argument("--occupancy", type=float, default=0.6, metavar="F", help="parking: fraction of spots taken by parked cars (default 0.6)")
    parser.add_argument("--wear", type=float, default=0.3, metavar="F",
                        help="parking: paint wear, 0 fresh .. 1 (broken, faded, flecked lines; default 0.3)")
    parser.add_argument("--spot-size", default=None, metavar="WxD", help="parking: spot width (line centres) x depth, metres (default 2.5x5)")


def _origin(text: str | None) -> dict:
    """--origin LAT,LON,ALT as PavingConfig's origin_lla (nothing: its default)."""
    from skygraph.errors import ConfigError

    if text is None:
        return {}
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError("--origin", f"expected LAT,LON,ALT (degrees, degrees, metres), got {text!r}")
    return {"origin_lla": values}


def _sensor_logs(args: argparse.Namespace):
    """--gps*/--srt* as SensorLogs; a --gps-* or --srt-* option without its log is an error, not ignored."""
    from skygraph.errors import ConfigError
    from skygraph.paving.simulate import sensor_logs

    def given(enabled: bool, needs: str, options: dict[str, str]) -> dict:
        out = {}
        for option, field_name in options.items():
            value = getattr(args, option[2:].replace("-", "_"))
            if value is None:
                continue
            if not enabled:
                raise ConfigError(option, f"needs {needs}")
            if not math.isfinite(value):
                raise ConfigError(option, f"expected a finite number, got {value}")
            out[field_name] = value
        return out

    gps = given(args.gps is not None, "--gps nmea|csv", {"--gps-rate": "rate_hz", "--gps-sigma": "sigma_m",
                                                         "--gps-dropout": "dropout", "--gps-outage": "outage_s"})
    srt = given(args.srt, "--srt", {"--srt-sigma": "sigma_m", "--srt-altitude-bias": "altitude_bias_m"})
    return sensor_logs(None if args.gps is None else {"format": args.gps, **gps}, srt if args.srt else None)


def run(args: argparse.Namespace) -> int:
    from skygraph.errors import ConfigError
    from skygraph.paving.simulate import parse_calibration_error, parse_noise, paving_config, simulate_and_write

    if args.scenario == "parking":
        from skygraph.parking.simulate import run_parking

        return run_parking(args)
    for option, value, default in (("--occupancy", args.occupancy, 0.6), ("--wear", args.wear, 0.3), ("--spot-size", args.spot_size, None)):
        if value != default:
            raise ConfigError(option, "applies to the parking scenario only")
    args.frames = 250 if args.frames is None else args.frames
    args.altitude = 20.0 if args.altitude is None else args.altitude
    for option, value in (("--altitude", args.altitude), ("--fps", args.fps), ("--speed", args.speed)):
        if not math.isfinite(value):
            raise ConfigError(option, f"expected a finite number, got {value}")
    height = round(2160 * args.width / 3840)
    if args.width % 2 or height % 2:
        raise ConfigError("--width", f"expected a width giving an even 16:9 image (H.264), e.g. 640, 960, 1920, 3840; got {args.width}")
    if not 0 <= args.crf <= 51:
        raise ConfigError("--crf", f"expected 0..51, got {args.crf}")
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(args.out, "exists and is not a directory")
    if args.follow_mode is not None and not args.follow:
        raise ConfigError("--follow-mode", "needs --follow")
    logs = _sensor_logs(args)
    config = paving_config(
        seed=args.seed, frames=args.frames, fps=args.fps, width_px=args.width, altitude_m=args.altitude,
        follow=args.follow, target=args.target, speed_mps=args.speed, survey_sigma_m=args.survey_sigma,
        dictionary=args.dictionary, pass_length_m=args.pass_length, gimbal_pitch_deg=args.gimbal_pitch,
        supersample=args.supersample, degradations=parse_noise(args.noise),
        calibration_error=parse_calibration_error(args.calibration_error, args.width),
        follow_mode=args.follow_mode or "pid", **_origin(args.origin),
    )
    report = simulate_and_write(config, args.out, crf=args.crf, logs=logs)
    mode = f"following ({config.follow_mode})" if config.follow else "hovering"
    print(f"simulated {report.frames} frames ({args.width}x{height} at {config.fps:g} fps, {mode} at {config.altitude_m:g} m): "
          f"{report.seconds_per_frame:.3f} s per frame")
    targets = ", ".join(f"{name} {value:.3g}" for name, value in report.target_area_ratio.items())
    print(f"S_m (marker area / image area) at {config.altitude_m:g} m: feature markers {report.feature_area_ratio:.3g}, {targets}")
    print(f"wrote {args.out}/ (video.mp4 via {report.video_backend}, camera.yaml, site.yaml, truth/)")
    for name, path in report.logs.gps_files.items():
        fixes, epochs = report.logs.gps_fixes[name]
        print(f"GPS of {name} (antenna at the marker centre): {path} ({fixes} fixes of {epochs} epochs at "
              f"{logs.gps.rate_hz:g} Hz, sigma {logs.gps.sigma_m:g} m per horizontal axis)")
    if report.logs.srt_file is not None:
        print(f"drone telemetry: {report.logs.srt_file} ({report.frames} entries, one per frame; GNSS error "
              f"{logs.srt.sigma_m:g} m per axis, altitude bias up to {logs.srt.altitude_bias_m:g} m)")
    return 0
