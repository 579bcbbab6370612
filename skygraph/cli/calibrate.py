"""`skygraph calibrate`: camera intrinsics from chessboard or ChArUco images or a video.

The options become a `CalibrateRequest` (the board parsed from COLSxROWS and
its sizes); `run_calibrate` (skygraph.calibrate) does the work.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from skygraph.calibrate import DEFAULT_VIDEO_CANDIDATES, DEFAULT_VIDEO_VIEWS

HELP = "calibrate a camera from chessboard or ChArUco images or video"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Calibrate a camera (OpenCV pinhole model, k1 k2 p1 p2 k3 distortion) from views of a "
        "chessboard or ChArUco board; writes camera.yaml and prints the RMS reprojection error in pixels."
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--images", metavar="GLOB", help="calibration images, a glob such as 'calib/*.jpg' (quote it)")
    source.add_argument("--video", metavar="FILE", help="a video of the board; well-spread frames are chosen automatically")
    board = parser.add_mutually_exclusive_group(required=True)
    board.add_argument("--chessboard", metavar="COLSxROWS", help="chessboard, counted by INNER corners, e.g. 9x6")
    board.add_argument("--charuco", metavar="COLSxROWS", help="ChArUco board, counted by SQUARES as cv2.aruco.CharucoBoard takes them, e.g. 5x7")
    parser.add_argument("--dictionary", metavar="NAME", help="ChArUco marker dictionary: a cv2.aruco name such as DICT_6X6_250, or a dictionary file")
    parser.add_argument("--marker-length", metavar="M", type=float, help="ChArUco marker side, metres")
    parser.add_argument("--legacy-pattern", action="store_true", help="ChArUco board made before OpenCV 4.6 (matters for an even number of rows)")
    parser.add_argument("--square", metavar="M", type=float, required=True, help="side of one chessboard square, metres")
    parser.add_argument("--out", metavar="camera.yaml", required=True, help="output camera file (OpenCV FileStorage YAML)")
    parser.add_argument("--model", choices=("standard", "rational", "fisheye"), default="standard",
                        help="distortion model: standard (k1 k2 p1 p2 k3, default), rational (8 coefficients, wide "
                             "lenses) or fisheye (OpenCV's equidistant model k1 k2 k3 k4, cv2.fisheye.calibrate; "
                             "camera.yaml gets distortion_model: equidistant)")
    parser.add_argument("--fix-k3", action="store_true", help="hold k3 at zero (advised with few views or a narrow lens)")
    parser.add_argument("--fix-aspect-ratio", action="store_true", help="force fx = fy")
    parser.add_argument("--max-views", metavar="N", type=int,
                        help=f"use at most N well-spread views (default: all images; {DEFAULT_VIDEO_VIEWS} for a video)")
    parser.add_argument("--candidates", metavar="N", type=int, default=DEFAULT_VIDEO_CANDIDATES,
                        help=f"video: frames, evenly spaced, searched for the board (default {DEFAULT_VIDEO_CANDIDATES})")


def calibrate_request(args: argparse.Namespace):
    """The CalibrateRequest of `skygraph calibrate ...`."""
    from skygraph.calibrate import CalibrateRequest

    return CalibrateRequest(board=_geometry(args), out=Path(args.out), images=args.images, video=args.video,
                            model=args.model, fix_k3=args.fix_k3, fix_aspect_ratio=args.fix_aspect_ratio,
                            max_views=args.max_views, candidates=args.candidates)


def run(args: argparse.Namespace) -> int:
    from skygraph.calibrate import run_calibrate

    outcome = run_calibrate(calibrate_request(args))
    result = outcome.result
    if outcome.kept is not None:
        print(f"{outcome.kind}s: {outcome.searched} searched, board in {outcome.usable}, {outcome.kept} well-spread "
              f"view(s) kept ({outcome.usable - outcome.kept} similar or surplus left out)")
    _print_table(result)
    camera = result.camera
    sfx, sfy, scx, scy = result.intrinsics_sigma_px
    print(f"fx = {camera.fx:.2f} +- {sfx:.2f}  fy = {camera.fy:.2f} +- {sfy:.2f}  "
          f"cx = {camera.cx:.2f} +- {scx:.2f}  cy = {camera.cy:.2f} +- {scy:.2f} px")
    names = "k1 k2 k3 k4, equidistant" if camera.is_fisheye else "k1 k2 p1 p2 k3 ..."
    print(f"distortion ({names}): " + " ".join(f"{c:.6g}" for c in camera.dist_coeffs))
    print(f"wrote {outcome.out}")
    print(f"RMS reprojection error: {result.rms_px:.3f} px")
    return 0


def _parse_grid(option: str, text: str, what: str, minimum: int):
    from skygraph.errors import InputError

    match = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", text or "")
    if not match:
        raise InputError(option, f"expected COLSxROWS of {what}, such as 9x6, got {text!r}")
    cols, rows = int(match.group(1)), int(match.group(2))
    if cols < minimum or rows < minimum:
        raise InputError(option, f"expected at least {minimum}x{minimum} {what}, got {cols}x{rows}")
    return cols, rows


def _length(option: str, value: float | None):
    from skygraph.errors import InputError

    if value is None or not math.isfinite(value) or value <= 0:
        raise InputError(option, f"expected a positive length in metres, got {value}")
    return float(value)


def _geometry(args):
    from skygraph.frontend.calibration import CharucoGeometry, ChessboardGeometry
    from skygraph.frontend.dictionaries import load_dictionary
    from skygraph.errors import ConfigError, InputError

    square = _length("--square", args.square)
    if args.chessboard is not None:
        for option in ("dictionary", "marker_length"):
            if getattr(args, option) is not None:
                raise InputError(f"--{option.replace('_', '-')}", "only applies to --charuco boards")
        cols, rows = _parse_grid("--chessboard", args.chessboard, "inner corners", 3)
        return ChessboardGeometry(cols, rows, square)
    cols, rows = _parse_grid("--charuco", args.charuco, "squares", 2)
    missing = [name for name, value in (("--dictionary", args.dictionary), ("--marker-length", args.marker_length)) if value is None]
    if missing:
        raise InputError("--charuco", f"a ChArUco board also needs {' and '.join(missing)}")
    marker = _length("--marker-length", args.marker_length)
    if marker >= square:
        raise InputError("--marker-length", f"expected less than the square size ({square} m), got {marker}")
    try:
        load_dictionary(args.dictionary)
    except ValueError as exc:
        raise ConfigError("--dictionary", str(exc)) from None
    return CharucoGeometry(cols, rows, square, marker, args.dictionary, legacy_pattern=args.legacy_pattern)


def _print_table(result) -> None:
    import numpy as np

    names = [_short(s) for s in result.used_sources]
    width = max([len("view"), *map(len, names), *(len(_short(s)) for s, _ in result.rejected)])
    median = float(np.median(result.per_view_rms_px))
    print(f"{'view':<{width}}  points  rms_px")
    for name, count, error in zip(names, result.point_counts, result.per_view_rms_px):
        # A view far above the median usually has a misdetected or blurred board.
        flag = "  high: check this view" if error > 3 * median and error > 0.5 else ""
        print(f"{name:<{width}}  {count:6d}  {error:6.3f}{flag}")
    if len(result.rejected) <= 20:
        for source, reason in result.rejected:
            print(f"{_short(source):<{width}}       -       -  not used: {reason}")
        return
    reasons: dict[str, int] = {}
    for _, reason in result.rejected:
        reasons[reason] = reasons.get(reason, 0) + 1
    for reason, count in sorted(reasons.items(), key=lambda item: -item[1]):
        print(f"not used: {count} view(s): {reason}")


def _short(source: str) -> str:
    return Path(source).name if ("/" in source or "\\" in source) else source
