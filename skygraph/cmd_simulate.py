"""`skygraph simulate`: render a simulated flight with exact ground truth."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

HELP = "render a simulated flight with exact ground truth"

#: Scenarios that exist; parking joins when its scene does.
SCENARIOS = ("paving",)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from skygraph.simulate import CALIBRATION_HELP, NOISE_HELP

    parser.description = (
        "Render a drone flight over a marker-surveyed site exactly (every surface a plane, real lens "
        "distortion) and write DIR/video.mp4, DIR/camera.yaml, DIR/site.yaml (surveyed, noisy positions) and "
        "the ground truth under DIR/truth/. Prints seconds per frame and S_m (marker area / image area)."
    )
    parser.add_argument("scenario", choices=SCENARIOS, help="paving: the paving paper's field test (a roller on an 8 m road)")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="random seed (layout, survey noise, flight, sensor noise); default 0")
    parser.add_argument("--frames", type=int, default=250, help="frames to render (default 250: 10 s at 25 fps)")
    parser.add_argument("--altitude", type=float, default=20.0, metavar="M", help="camera height above the road, metres (default 20; the paper flew 13-27)")
    parser.add_argument("--follow", action="store_true", help="follow the target instead of hovering over the marked section")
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


def run(args: argparse.Namespace) -> int:
    from skygraph.errors import ConfigError
    from skygraph.simulate import parse_calibration_error, parse_noise, paving_config, simulate_and_write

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
    config = paving_config(
        seed=args.seed, frames=args.frames, fps=args.fps, width_px=args.width, altitude_m=args.altitude,
        follow=args.follow, target=args.target, speed_mps=args.speed, survey_sigma_m=args.survey_sigma,
        dictionary=args.dictionary, pass_length_m=args.pass_length, gimbal_pitch_deg=args.gimbal_pitch,
        supersample=args.supersample, degradations=parse_noise(args.noise),
        calibration_error=parse_calibration_error(args.calibration_error, args.width),
    )
    report = simulate_and_write(config, args.out, crf=args.crf)
    mode = "following" if config.follow else "hovering"
    print(f"simulated {report.frames} frames ({args.width}x{height} at {config.fps:g} fps, {mode} at {config.altitude_m:g} m): "
          f"{report.seconds_per_frame:.3f} s per frame")
    targets = ", ".join(f"{name} {value:.3g}" for name, value in report.target_area_ratio.items())
    print(f"S_m (marker area / image area) at {config.altitude_m:g} m: feature markers {report.feature_area_ratio:.3g}, {targets}")
    print(f"wrote {args.out}/ (video.mp4 via {report.video_backend}, camera.yaml, site.yaml, truth/)")
    return 0
