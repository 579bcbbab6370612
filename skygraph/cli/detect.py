"""`skygraph detect`: fiducial markers in images or one video, as JSON lines.

The options become a `DetectRequest`; `run_detect` (skygraph.detect) does the
work and documents the JSON lines.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "detect fiducial markers in images or a video"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from skygraph.frontend.markers import BACKENDS, REFINE_METHODS

    parser.add_argument("inputs", nargs="+", type=Path, metavar="INPUT", help="image files, or one video")
    parser.add_argument("--dictionary", metavar="NAME",
                        help="cv2.aruco dictionary (DICT_6X6_250, DICT_APRILTAG_36h11, ...) or a dictionary file "
                             "as OpenCV writes it; defaults to the site's with --site")
    parser.add_argument("--params", type=Path, metavar="detector.yaml",
                        help="cv2.aruco DetectorParameters overrides: OpenCV's own FileStorage file "
                             "(readDetectorParameters) or plain YAML {name: value}")
    parser.add_argument("--out", type=Path, metavar="FILE.jsonl", help="write JSON lines here (default: stdout)")
    parser.add_argument("--site", type=Path, metavar="site.yaml", help="reject ids that are not markers of this site, and ids decoded more than once in a "
                             "frame (tracking needs unique ids; a warning lists them); without it every "
                             "decoded marker is reported, repeated ids included")
    parser.add_argument("--refine", choices=tuple(REFINE_METHODS),
                        help="corner refinement (OpenCV backend; default edges: sides fitted, unbiased; subpix pulls corners 0.05-0.7 px inward, contour ~0.8 px)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="auto: the AprilTag library for DICT_APRILTAG_16h5/25h9/36h11, OpenCV otherwise")


def detect_request(args: argparse.Namespace):
    """The DetectRequest of `skygraph detect ...`."""
    from skygraph.detect import DetectRequest

    return DetectRequest(inputs=tuple(args.inputs), dictionary=args.dictionary, detector_params=args.params,
                         out=args.out, site=args.site, refine=args.refine, detector_backend=args.backend)


def run(args: argparse.Namespace) -> int:
    from skygraph.detect import run_detect

    outcome = run_detect(detect_request(args))
    if outcome.out is not None:
        print(f"skygraph: detect: {outcome.frames} frames, {outcome.frames_with_markers} with markers, "
              f"{outcome.markers} markers -> {outcome.out}", file=sys.stderr)
    return 0
