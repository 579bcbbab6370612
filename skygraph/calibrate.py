"""`run_calibrate`: camera intrinsics from chessboard or ChArUco images or a video (`skygraph calibrate`).

Finds the board in every image (or in evenly spaced frames of the video), keeps
well-spread views when asked (skygraph.frontend.calibration.select_views), fits
the OpenCV pinhole model (or, with --model fisheye, OpenCV's fisheye model) and writes camera.yaml (OpenCV FileStorage, the RMS in
its comment). Unreadable images and damaged frames are skipped with a warning.
"""

from __future__ import annotations

import glob
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from skygraph.errors import InputError, collect_warnings, warn

if TYPE_CHECKING:
    from skygraph.frontend.calibration import CalibrationResult, CharucoGeometry, ChessboardGeometry

MODELS = ("standard", "rational", "fisheye")
DEFAULT_VIDEO_VIEWS = 40
"""Views kept from a video when max_views is None."""
DEFAULT_VIDEO_CANDIDATES = 200


@dataclass(frozen=True)
class CalibrateRequest:
    """One `skygraph calibrate` run: the board, where its views are, the model to fit."""

    board: ChessboardGeometry | CharucoGeometry
    """The board (--chessboard, or --charuco with --dictionary, --marker-length, --legacy-pattern; --square)."""
    out: Path
    """camera.yaml to write; its directory must exist (--out)."""
    images: str | None = None
    """A glob of calibration images, such as 'calib/*.jpg' (--images); exactly one of images and video."""
    video: str | Path | None = None
    """A video of the board, named as given (errors quote it so); well-spread frames are chosen (--video)."""
    model: str = "standard"
    """standard (k1 k2 p1 p2 k3), rational (8 coefficients, wide lenses) or fisheye (OpenCV's
    equidistant model, k1..k4: cv2.fisheye.calibrate; camera.yaml says distortion_model:
    equidistant) (--model)."""
    fix_k3: bool = False
    """Hold k3 at zero (--fix-k3)."""
    fix_aspect_ratio: bool = False
    """Force fx = fy (--fix-aspect-ratio)."""
    max_views: int | None = None
    """Use at most this many well-spread views, at least 3; None: every image, or
    DEFAULT_VIDEO_VIEWS of a video (--max-views)."""
    candidates: int = DEFAULT_VIDEO_CANDIDATES
    """Video: frames, evenly spaced, searched for the board, at least 3 (--candidates)."""

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        if (self.images is None) == (self.video is None):
            raise InputError(None, "expected one of --images GLOB and --video FILE")
        if self.model not in MODELS:
            raise InputError("--model", f"expected one of {', '.join(MODELS)}, got {self.model!r}")
        if self.model == "fisheye" and self.fix_aspect_ratio:
            raise InputError("--fix-aspect-ratio", "not available with --model fisheye (cv2.fisheye fits fx and fy)")
        for name, value in (("--max-views", self.max_views), ("--candidates", self.candidates)):
            if value is not None and value < 3:
                raise InputError(name, f"expected at least 3, got {value}")


@dataclass(frozen=True)
class CalibrateOutcome:
    """The calibration and the views it came from."""

    result: CalibrationResult
    """The camera, its RMS reprojection error, per-view errors, views not used and why."""
    out: Path
    """camera.yaml written."""
    kind: str
    """image or frame: what a view is."""
    searched: int
    """Images or frames searched for the board."""
    usable: int
    """Of them, views where the board was found."""
    kept: int | None
    """Well-spread views kept by the selection, None when every view was used."""
    warnings: tuple[str, ...]
    """The run's warnings, in order: unreadable images, damaged frames."""


def run_calibrate(request: CalibrateRequest) -> CalibrateOutcome:
    """Find the board, select views, calibrate and write camera.yaml."""
    with collect_warnings() as warnings:
        result, kind, searched, usable, kept = _calibrate(request)
    return CalibrateOutcome(result, request.out, kind, searched, usable, kept, tuple(warnings))


def _calibrate(request: CalibrateRequest):
    from tqdm import tqdm

    from skygraph.config import save_camera
    from skygraph.frontend.calibration import (
        CalibrationOptions, PatternDetector, board_description, calibrate, select_views,
    )

    options = CalibrationOptions(rational=request.model == "rational", fix_k3=request.fix_k3,
                                 fix_aspect_ratio=request.fix_aspect_ratio, fisheye=request.model == "fisheye")
    out = request.out
    if not out.parent.is_dir():
        raise InputError(out, f"directory {out.parent} does not exist")
    if out.is_dir():
        raise InputError(out, "is a directory; expected a file name such as camera.yaml")
    try:
        detector = PatternDetector(request.board, fast_check=request.video is not None)
    except ValueError as exc:
        raise InputError("--dictionary", str(exc)) from None

    if request.images is not None:
        input_name = request.images
        detections = _detect_images(request.images, detector, tqdm)
        kind = "image"
    else:
        input_name = str(request.video)
        detections = _detect_video(request.video, detector, request.candidates, tqdm)
        kind = "frame"

    usable = [d for d in detections if d.usable]
    if len(usable) < 3:
        raise InputError(
            input_name,
            f"the {board_description(request.board)} was found in {len(usable)} of {len(detections)} {kind}(s); "
            "calibration needs at least 3 (check COLSxROWS: inner corners for --chessboard, squares for --charuco)",
        )

    max_views = request.max_views if request.max_views is not None else (
        DEFAULT_VIDEO_VIEWS if request.video is not None else None)
    selected, kept = detections, None
    if max_views is not None:
        keep = set(select_views(detections, max_views=max_views or len(detections)))
        if len(keep) < 3:
            raise InputError(
                input_name,
                f"only {len(keep)} distinct view(s) of the board among {len(usable)}; move the board "
                "(or camera) to new positions and tilts",
            )
        kept = len(keep)
        selected = [d for i, d in enumerate(detections) if i in keep or not d.usable]

    try:
        result = calibrate(selected, options)
    except ValueError as exc:
        raise InputError(input_name, str(exc)) from None
    comment = (f"skygraph calibrate: {board_description(request.board)}; {len(result.used_sources)} views; "
               f"model {request.model}; RMS {result.rms_px:.4f} px")
    save_camera(out, result.camera, comment)
    return result, kind, len(detections), len(usable), kept


def _detect_images(pattern: str, detector, tqdm):
    import cv2

    paths = sorted(Path(p) for p in glob.glob(str(Path(pattern).expanduser())))
    paths = [p for p in paths if p.is_file()]
    if not paths:
        raise InputError(pattern, "matches no files")
    detections, unreadable = [], []
    first = None
    for path in tqdm(paths, desc="detecting", unit="image", disable=None, file=sys.stderr):
        # Grey straight from the decoder, as OpenCV's calibration test reads them.
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            unreadable.append(path.name)
            continue
        size = (image.shape[1], image.shape[0])
        if first is None:
            first = (path, size)
        elif size != first[1]:
            raise InputError(path, f"image is {size[0]}x{size[1]} px, expected {first[1][0]}x{first[1][1]} like "
                                   f"{first[0].name}; all views must come from the same camera mode")
        detections.append(detector.detect(image, str(path)))
    if unreadable:
        shown = ", ".join(unreadable[:5]) + (" ..." if len(unreadable) > 5 else "")
        warn(f"{pattern}: skipped {len(unreadable)} unreadable image(s) of {len(paths)}: {shown}")
    if not detections:
        raise InputError(pattern, f"none of the {len(paths)} file(s) is an image OpenCV can read")
    return detections


def _detect_video(path: str | Path, detector, candidates: int, tqdm):
    from skygraph.datasets.video import VideoDamage, iter_frames, probe_video

    info = probe_video(path)
    step = max(1, math.ceil(info.frame_count / candidates)) if info.frame_count else 1
    total = math.ceil(info.frame_count / step) if info.frame_count else None
    damage = VideoDamage(Path(path))
    frames = iter_frames(path, step=step, damage=damage)
    detections = []
    for frame in tqdm(frames, desc="detecting", unit="frame", total=total, disable=None, file=sys.stderr):
        detections.append(detector.detect(frame.image, f"frame {frame.frame}"))
        if len(detections) >= candidates:
            break
    for line in damage.messages():
        warn(line)
    if not detections:
        raise InputError(path, "the video has no decodable frames")
    return detections
