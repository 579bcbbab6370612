"""`skygraph simulate`: render a simulated flight with exact ground truth.

One command line for both scenarios, `skygraph simulate {paving,parking} --out
DIR ...`; its options come in three argument groups (both scenarios, paving
only, parking only). The tables below say which request field each option sets;
an option of the other scenario's table is refused. An option not given is left
out of the request, so every default is the configuration's own.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

HELP = "render a simulated flight with exact ground truth"

#: Scenarios that exist.
SCENARIOS = ("paving", "parking")

#: Options of both scenarios: argparse dest -> the configuration field (PavingConfig, ParkingConfig) it sets.
#: --noise, --calibration-error, --follow-mode, --crf and --out are read apart.
SHARED_FIELDS = {
    "seed": "seed", "frames": "frames", "altitude": "altitude_m", "follow": "follow", "width": "width_px",
    "fps": "fps", "speed": "speed_mps", "supersample": "supersample", "dictionary": "dictionary",
    "readout": "readout_time_s", "lens": "lens",
}
#: Options of paving alone -> their PavingConfig field (None: a sensor log's option, read by _sensor_logs).
PAVING_FIELDS = {
    "target": "target", "pass_length": "pass_length_m", "gimbal_pitch": "gimbal_pitch_deg",
    "survey_sigma": "survey_sigma_m", "origin": "origin_lla", "gps": None, "gps_rate": None, "gps_sigma": None,
    "gps_dropout": None, "gps_outage": None, "srt": None, "srt_sigma": None, "srt_altitude_bias": None,
    "gps_offset": None, "gps_lever_arm": None, "srt_offset": None, "srt_lever_arm": None, "srt_rtk": None,
}
#: Options of parking alone -> the parking_config argument they set.
PARKING_FIELDS = {"occupancy": "occupancy", "wear": "wear", "spot_size": "spot_size_m", "lot": "lot_kind",
                  "follow_yaw": "follow_yaw", "reverse": "reverse"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from skygraph.cli.specs import CALIBRATION_HELP, NOISE_HELP

    # Defaults stay None here: an option not given is left to the scenario's configuration.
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
    both = parser.add_argument_group("both scenarios")
    both.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory")
    both.add_argument("--seed", type=int, help="random seed (layout, survey noise, flight, sensor noise); default 0")
    both.add_argument("--frames", type=int,
                      help="frames to render (default: paving 250, 10 s at 25 fps; parking the whole manoeuvre)")
    both.add_argument("--altitude", type=float, metavar="M",
                      help="camera height above the ground, metres (default: paving 20, the paper flew 13-27; parking 22)")
    both.add_argument("--follow", action="store_true", default=None,
                      help="follow the target instead of hovering over the marked section")
    both.add_argument("--follow-mode", choices=("pid", "smooth"),
                      help="with --follow: pid (default), the parking thesis's decoupled PID follower on the target's "
                           "marker (dead bands, output limits, virtual-stick lag, gusts, altitude wander up to 1 m; the "
                           "drone yaws as the controller says, image top kept north; nadir camera only); smooth, an "
                           "idealised follower with velocity feed-forward at an exact height, kept because it can tilt "
                           "the gimbal (--gimbal-pitch) and keeps the target centred at cruise (paving only)")
    both.add_argument("--width", type=int, metavar="PX",
                      help="image width; the 4K camera is scaled to it, K included (default 3840; e.g. 960 for quick runs)")
    both.add_argument("--fps", type=float, help="frame rate (default 25)")
    both.add_argument("--readout", type=float, metavar="S",
                      help="rolling shutter: the frame's readout, seconds (row r of H exposed r/H x S after row 0, "
                           "rendered exactly at that time; 0 <= S < 1/fps; default 0, a global shutter); "
                           "camera.yaml carries it as readout_time_s, the truth stays at each frame's time (row 0)")
    both.add_argument("--lens", choices=("pinhole", "fisheye"),
                      help="pinhole (default): the scenario's camera, OpenCV's radial-tangential distortion; fisheye: "
                           "a wide DJI-like lens, 100 deg across the width (about 115 diagonally), OpenCV's "
                           "equidistant model (cv2.fisheye), camera.yaml with distortion_model: equidistant")
    both.add_argument("--speed", type=float, metavar="M/S", help="target cruising speed, m/s (default 1.5)")
    both.add_argument("--calibration-error", default="none", metavar="SPEC", help=CALIBRATION_HELP)
    both.add_argument("--noise", default="none", metavar="SPEC", help=NOISE_HELP)
    both.add_argument("--dictionary", help="cv2.aruco predefined dictionary (default DICT_6X6_250)")
    both.add_argument("--supersample", type=int, metavar="N",
                      help="sub-samples per pixel per axis on markers (default 4; 2, 4 and 8 are exact on remap's grid)")
    both.add_argument("--crf", type=int, help="H.264 quality, lower is better (default 18)")

    paving = parser.add_argument_group("paving only")
    paving.add_argument("--target", choices=("roller", "trolley"),
                        help="roller (marker 1.10 m up, kind roller) or trolley (0.85 m, kind other)")
    paving.add_argument("--survey-sigma", type=float, metavar="M",
                        help="survey noise 1-sigma per axis, metres (default 0.05)")
    paving.add_argument("--pass-length", type=float, metavar="M",
                        help="length of a pass (default: fits the hover view; 25 m following)")
    paving.add_argument("--gimbal-pitch", type=float, metavar="DEG", help="camera pitch, -90 straight down (default)")
    paving.add_argument("--origin", metavar="LAT,LON,ALT",
                        help="WGS84 origin of the site's ENU frame (degrees, ellipsoidal metres), written into site.yaml "
                             "as origin (frame stays enu; the truth stays in ENU); default 52.23631,6.86102,85.0")
    paving.add_argument("--gps", choices=("nmea", "csv"), metavar="FORMAT",
                        help="write each target's GNSS rover log to DIR/gps/<target>.nmea or .csv (nmea or csv): the "
                             "antenna at the marker centre, white noise, UTC on whole multiples of the period")
    paving.add_argument("--gps-rate", type=float, metavar="HZ", help="with --gps: fixes per second (default 1)")
    paving.add_argument("--gps-sigma", type=float, metavar="M",
                        help="with --gps: 1-sigma per horizontal axis, metres, vertical twice it (default 0.02, RTK fixed)")
    paving.add_argument("--gps-dropout", type=float, metavar="P",
                        help="with --gps: probability that an epoch has no fix, 0..0.9 (default 0); outages of random length")
    paving.add_argument("--gps-outage", type=float, metavar="S",
                        help="with --gps: mean length of an outage, seconds (default 3)")
    paving.add_argument("--gps-offset", type=float, metavar="S",
                        help="with --gps: the rover's clock offset, seconds (video time = log time + S: the fix the "
                             "log stamps t was taken at video time t + S); default 0. skygraph track estimates it")
    paving.add_argument("--gps-lever-arm", metavar="X,Y,Z",
                        help="with --gps: the rover's antenna in the marker's frame, metres (x right, y to the "
                             "marker's top, z up out of it), turning with the machine; written into site.yaml as "
                             "targets[].gps_antenna; default 0,0,0 (the marker centre)")
    paving.add_argument("--srt", action="store_true", default=None,
                        help="write the drone's DJI telemetry to DIR/video.SRT, one entry per frame: its GNSS position "
                             "with a slowly wandering error (1.5 m per axis), altitude above sea level with a drifting "
                             "barometric bias (up to 2 m), camera settings")
    paving.add_argument("--srt-rtk", action="store_true", default=None,
                        help="with --srt: an RTK drone's telemetry (Phantom 4 RTK, Matrice RTK): every entry a fixed "
                             "solution ([RtkFlag: 50] with its RtkStd sigmas), white noise of --srt-sigma (default "
                             "0.02 m; 1.75 times it in height), heights above the ellipsoid, no barometer")
    paving.add_argument("--srt-sigma", type=float, metavar="M",
                        help="with --srt: 1-sigma of the drone's GNSS error per horizontal axis, metres (default 1.5; "
                             "0.02 with --srt-rtk)")
    paving.add_argument("--srt-altitude-bias", type=float, metavar="M",
                        help="with --srt: largest barometric altitude error, metres (default 2)")
    paving.add_argument("--srt-offset", type=float, metavar="S",
                        help="with --srt: the positions' clock offset, seconds (entry k, on screen from k/fps, holds "
                             "the drone at k/fps + S); default 0")
    paving.add_argument("--srt-lever-arm", metavar="X,Y,Z",
                        help="with --srt: the drone's GNSS antenna in the camera's axes, metres (x right, y down, z "
                             "along the optical axis; give skygraph track the same as --telemetry-antenna); default "
                             "0,0,0")

    parking = parser.add_argument_group("parking only")
    parking.add_argument("--occupancy", type=float, metavar="F", help="fraction of spots taken by parked cars (default 0.6)")
    parking.add_argument("--wear", type=float, metavar="F",
                         help="paint wear, 0 fresh .. 1 (broken, faded, flecked lines; default 0.3)")
    parking.add_argument("--spot-size", metavar="WxD", help="spot width (line centres) x depth, metres (default 2.5x5)")
    parking.add_argument("--lot", choices=("open", "closed", "double", "angled"),
                         help="kind of spot: open (default; no line across the entrance), closed (a line along the "
                              "aisle side too), double (each separator two lines 0.3 m apart), angled (herringbone, "
                              "separators at 60 deg to the aisle)")
    parking.add_argument("--follow-yaw", action="store_true", default=None,
                         help="with --follow: the drone's heading held on the car's, so the car stays upright in the "
                              "image and the lot turns under it (plain --follow yaws after the marker with the PID "
                              "follower's lag)")
    parking.add_argument("--reverse", action="store_true", default=None,
                         help="the car drives past the spot, stops and backs into it")


def _option(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _given(args: argparse.Namespace, fields: dict[str, str | None]) -> dict[str, object]:
    """field -> value of the options in `fields` that were given (their dests are not None)."""
    return {name: getattr(args, dest) for dest, name in fields.items()
            if name is not None and getattr(args, dest) is not None}


def _refuse_options_of(args: argparse.Namespace, scenario: str, fields: dict[str, str | None]) -> None:
    from skygraph.errors import ConfigError

    for dest in fields:
        if getattr(args, dest) is not None:
            raise ConfigError(_option(dest), f"applies to the {scenario} scenario only")


def _origin(text: str) -> tuple[float, float, float]:
    """--origin LAT,LON,ALT as PavingConfig's origin_lla."""
    from skygraph.errors import ConfigError

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError("--origin", f"expected LAT,LON,ALT (degrees, degrees, metres), got {text!r}")
    return values


def _vector3(option: str, text: str) -> tuple[float, float, float]:
    """X,Y,Z (metres) of a lever-arm option."""
    from skygraph.errors import ConfigError

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError(option, f"expected X,Y,Z in metres, e.g. 0,-0.3,0.1, got {text!r}")
    return values


def _sensor_logs(args: argparse.Namespace):
    """--gps*/--srt* as SensorLogs; a --gps-* or --srt-* option without its log is an error, not ignored."""
    from skygraph.errors import ConfigError
    from skygraph.paving.simulate import sensor_logs

    def given(enabled: bool, needs: str, options: dict[str, str]) -> dict:
        out = {}
        for dest, field_name in options.items():
            value = getattr(args, dest)
            if value is None:
                continue
            if not enabled:
                raise ConfigError(_option(dest), f"needs {needs}")
            if not math.isfinite(value):
                raise ConfigError(_option(dest), f"expected a finite number, got {value}")
            out[field_name] = value
        return out

    gps = given(args.gps is not None, "--gps nmea|csv", {"gps_rate": "rate_hz", "gps_sigma": "sigma_m",
                                                         "gps_dropout": "dropout", "gps_outage": "outage_s",
                                                         "gps_offset": "offset_s"})
    srt = given(bool(args.srt), "--srt", {"srt_sigma": "sigma_m", "srt_altitude_bias": "altitude_bias_m",
                                          "srt_offset": "offset_s"})
    for dest, enabled, needs, fields in (("gps_lever_arm", args.gps is not None, "--gps nmea|csv", gps),
                                         ("srt_lever_arm", bool(args.srt), "--srt", srt)):
        text = getattr(args, dest)
        if text is None:
            continue
        if not enabled:
            raise ConfigError(_option(dest), f"needs {needs}")
        fields["lever_arm_m"] = _vector3(_option(dest), text)
    if args.srt_rtk:
        if not args.srt:
            raise ConfigError(_option("srt_rtk"), "needs --srt")
        srt["rtk"] = True
    return sensor_logs(None if args.gps is None else {"format": args.gps, **gps}, srt if args.srt else None)


def _image_options(args: argparse.Namespace, width_px: int) -> dict[str, object]:
    from skygraph.cli.specs import parse_calibration_error, parse_noise

    return {"degradations": parse_noise(args.noise),
            "calibration_error": parse_calibration_error(args.calibration_error, width_px)}


def _crf(args: argparse.Namespace) -> dict[str, int]:
    return {} if args.crf is None else {"crf": args.crf}


def paving_request(args: argparse.Namespace):
    """The PavingSimulationRequest of `skygraph simulate paving ...`."""
    from skygraph.datasets.paving import PavingConfig
    from skygraph.errors import ConfigError
    from skygraph.paving.simulate import PavingSimulationRequest, paving_config

    _refuse_options_of(args, "parking", PARKING_FIELDS)
    if args.follow_mode is not None and not args.follow:
        raise ConfigError("--follow-mode", "needs --follow")
    logs = _sensor_logs(args)
    fields = {**_given(args, SHARED_FIELDS), **_given(args, PAVING_FIELDS)}
    if "origin_lla" in fields:
        fields["origin_lla"] = _origin(fields["origin_lla"])
    if args.follow_mode is not None:
        fields["follow_mode"] = args.follow_mode
    fields.update(_image_options(args, fields.get("width_px", PavingConfig.width_px)))
    return PavingSimulationRequest(out=args.out, flight=paving_config(**fields), logs=logs, **_crf(args))


def parking_request(args: argparse.Namespace):
    """The ParkingSimulationRequest of `skygraph simulate parking ...`."""
    from skygraph.cli.specs import parse_spot_size
    from skygraph.datasets.parking import ParkingConfig
    from skygraph.errors import ConfigError
    from skygraph.parking.simulate import ParkingSimulationRequest, parking_config

    _refuse_options_of(args, "paving", PAVING_FIELDS)
    if args.follow_mode not in (None, "pid"):
        raise ConfigError("--follow-mode", "parking follows with the PID follower only (pid)")
    if args.follow_mode is not None and not args.follow:
        raise ConfigError("--follow-mode", "needs --follow")
    fields = {**_given(args, SHARED_FIELDS), **_given(args, PARKING_FIELDS)}
    if "spot_size_m" in fields:
        fields["spot_size_m"] = parse_spot_size(fields["spot_size_m"])
    fields.update(_image_options(args, fields.get("width_px", ParkingConfig.width_px)))
    return ParkingSimulationRequest(out=args.out, flight=parking_config(**fields), **_crf(args))


def run(args: argparse.Namespace) -> int:
    if args.scenario == "parking":
        return _run_parking(parking_request(args))
    return _run_paving(paving_request(args))


def _run_paving(request) -> int:
    from skygraph.paving.simulate import run_paving_simulation

    for line in paving_lines(request, run_paving_simulation(request)):
        print(line)
    return 0


def paving_lines(request, outcome) -> list[str]:
    """What `skygraph simulate paving` prints of the flight it wrote (skygraph demo prints it too)."""
    from skygraph.simulation import frame_height_px

    config, logs = request.flight, request.logs
    mode = f"following ({config.follow_mode})" if config.follow else "hovering"
    lines = [f"simulated {outcome.frames} frames ({config.width_px}x{frame_height_px(config.width_px)} at "
             f"{config.fps:g} fps, {mode} at {config.altitude_m:g} m): {outcome.seconds_per_frame:.3f} s per frame"]
    targets = ", ".join(f"{name} {value:.3g}" for name, value in outcome.target_area_ratio.items())
    lines.append(f"S_m (marker area / image area) at {config.altitude_m:g} m: feature markers "
                 f"{outcome.feature_area_ratio:.3g}, {targets}")
    lines.append(f"wrote {request.out}/ (video.mp4 via {outcome.video_backend}, camera.yaml, site.yaml, truth/)")
    for name, path in outcome.logs.gps_files.items():
        fixes, epochs = outcome.logs.gps_fixes[name]
        antenna = ("at the marker centre" if not any(logs.gps.lever_arm_m) else
                   "at " + ",".join(f"{v:g}" for v in logs.gps.lever_arm_m) + " m in the marker's frame")
        clock = f", clock offset {logs.gps.offset_s:g} s" if logs.gps.offset_s else ""
        lines.append(f"GPS of {name} (antenna {antenna}{clock}): {path} ({fixes} fixes of {epochs} epochs at "
                     f"{logs.gps.rate_hz:g} Hz, sigma {logs.gps.sigma_m:g} m per horizontal axis)")
    if outcome.logs.srt_file is not None:
        if logs.srt.rtk:
            lines.append(f"drone telemetry: {outcome.logs.srt_file} ({outcome.frames} entries, one per frame; RTK "
                         f"fixed, white error {logs.srt.sigma_m:g} m per horizontal axis, ellipsoidal heights)")
        else:
            lines.append(f"drone telemetry: {outcome.logs.srt_file} ({outcome.frames} entries, one per frame; GNSS "
                         f"error {logs.srt.sigma_m:g} m per axis, altitude bias up to {logs.srt.altitude_bias_m:g} m)")
    return lines


def _run_parking(request) -> int:
    from skygraph.parking.simulate import run_parking_simulation
    from skygraph.simulation import frame_height_px

    outcome = run_parking_simulation(request)
    config = request.flight
    mode = "following" if config.follow else "hovering"
    print(f"simulated {outcome.frames} frames ({config.width_px}x{frame_height_px(config.width_px)} at "
          f"{config.fps:g} fps, {mode} at {config.altitude_m:g} m): {outcome.seconds_per_frame:.3f} s per frame")
    print(f"roof marker in view in {100 * outcome.marker_in_view:.0f} % of frames, S_m {outcome.marker_area_ratio:.3g}; "
          f"{outcome.spots} spots, {outcome.corners_visible:.1f} inner corners visible per frame; "
          f"parks in spot {outcome.target_spot_id}")
    print(f"wrote {request.out}/ (video.mp4 via {outcome.video_backend}, camera.yaml, vehicle.yaml, truth/)")
    return 0
