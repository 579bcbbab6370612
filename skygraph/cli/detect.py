"""`skygraph detect`: fiducial markers in images or one video, as JSON lines.

One JSON object per image or frame:
`{"source": path, "frame": i, ["t": s,] "markers": [{"id", "corners", "centre",
"perimeter_px", "area_ratio"}], "rejected_ids": [...]}`, corners in OpenCV's
order and pixel convention, in pixels of the image as given (not undistorted).
`frame` is the 0-based index in the video, or in the list of images; `t`
(seconds from the first frame) is given for videos only.
"""

from __future__ import annotations

import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

import cv2
import numpy as np

from skygraph.frontend.dictionaries import is_dictionary_name, load_dictionary
from skygraph.frontend.markers import BACKENDS, REFINE_METHODS, DetectorConfig, MarkerDetector
from skygraph.frontend.types import FrameDetections
from skygraph.errors import ConfigError, InputError, warn

HELP = "detect fiducial markers in images or a video"

#: Suffixes read as video; anything else is tried as an image first.
VIDEO_SUFFIXES = frozenset({".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mts", ".m2ts", ".ts", ".webm", ".mpg", ".mpeg", ".wmv", ".flv", ".3gp"})


def add_arguments(parser) -> None:
    parser.add_argument("inputs", nargs="+", type=Path, metavar="INPUT", help="image files, or one video")
    parser.add_argument("--dictionary", metavar="NAME",
                        help="cv2.aruco dictionary (DICT_6X6_250, DICT_APRILTAG_36h11, ...) or a dictionary file "
                             "as OpenCV writes it; defaults to the site's with --site")
    parser.add_argument("--params", type=Path, metavar="detector.yaml",
                        help="cv2.aruco DetectorParameters overrides: OpenCV's own FileStorage file "
                             "(readDetectorParameters) or plain YAML {name: value}")
    parser.add_argument("--out", type=Path, metavar="FILE.jsonl", help="write JSON lines here (default: stdout)")
    parser.add_argument("--site", type=Path, metavar="site.yaml", help="reject ids that are not markers of this site")
    parser.add_argument("--refine", choices=tuple(REFINE_METHODS),
                        help="corner refinement (OpenCV backend; default edges: sides fitted, unbiased; subpix pulls corners 0.05-0.7 px inward, contour ~0.8 px)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="auto: the AprilTag library for DICT_APRILTAG_16h5/25h9/36h11, OpenCV otherwise")


def run(args) -> int:
    site = None
    if args.site is not None:
        from skygraph.config import load_site

        site = load_site(args.site)
    dictionary, base_dir = _dictionary(args.dictionary, site, args.site)
    detector = _detector(dictionary, base_dir, args)
    known_ids = site.known_ids() if site is not None else None
    if args.out is not None and args.out.is_dir():
        raise InputError(args.out, "is a directory (expected a .jsonl file to write)")

    frames = markers = with_markers = 0
    with _output(args.out) as handle:
        for source, frame, stamp_ns, image in _frames(args.inputs):
            detections = detector.detect(image, frame, stamp_ns or 0, known_ids)
            handle.write(json.dumps(_record(source, detections, image.shape, stamp_ns is not None)) + "\n")
            frames += 1
            markers += len(detections.markers)
            with_markers += bool(detections.markers)
    if args.out is not None:
        print(f"skygraph: detect: {frames} frames, {with_markers} with markers, {markers} markers -> {args.out}", file=sys.stderr)
    return 0


def _dictionary(name: str | None, site, site_path: Path | None) -> tuple[str, Path | None]:
    if name is None:
        if site is None:
            raise ConfigError(None, "--dictionary NAME is required (or --site, whose dictionary is then used)")
        return site.dictionary, site_path.parent
    try:
        load_dictionary(name)
    except ValueError as exc:
        raise ConfigError("--dictionary", str(exc)) from None
    if site is not None and _same_dictionary(name, None) != _same_dictionary(site.dictionary, site_path.parent):
        raise ConfigError(site_path, f"dictionary: the site uses {site.dictionary}, --dictionary says {name}")
    return name, None


def _same_dictionary(name: str, base_dir: Path | None) -> str:
    if is_dictionary_name(name):
        return name
    return str(((base_dir or Path.cwd()) / name).resolve())


def _detector(dictionary: str, base_dir: Path | None, args) -> MarkerDetector:
    overrides = {}
    if args.params is not None:
        from skygraph.config.detector import load_detector_config

        overrides = load_detector_config(args.params)
    if args.refine is not None:
        overrides["cornerRefinementMethod"] = REFINE_METHODS[args.refine]
    try:
        detector = MarkerDetector(DetectorConfig(dictionary, overrides, args.backend, base_dir))
    except ValueError as exc:
        raise ConfigError(args.params, str(exc)) from None
    if detector.ignored_overrides:
        warn(f"{args.params or '--refine'}: the apriltag backend ignores {', '.join(detector.ignored_overrides)} "
             "(OpenCV detector settings; use --backend opencv to apply them)")
    return detector


def _frames(inputs: list[Path]) -> Iterator[tuple[str, int, int | None, np.ndarray]]:
    """(source, frame index, stamp_ns or None for images, BGR image) for every readable input."""
    for path in inputs:
        if not path.exists():
            raise InputError(path, "no such file")
        if not path.is_file():
            raise InputError(path, "not a file")
    videos = [p for p in inputs if p.suffix.lower() in VIDEO_SUFFIXES]
    if videos and len(inputs) > 1:
        raise InputError(videos[0], f"expected image files or one video, got a video among {len(inputs)} inputs")
    if videos:
        yield from _video_frames(videos[0])
        return
    if len(inputs) == 1 and not cv2.haveImageReader(str(inputs[0])):
        # A lone input no image codec claims may still be a video under another suffix.
        from skygraph.datasets.errors import DataFileError

        try:
            frames = _video_frames(inputs[0])
            first = next(frames, None)
        except DataFileError:
            raise InputError(inputs[0], "not an image or video OpenCV can read") from None
        if first is not None:
            yield first
            yield from frames
        return
    yield from _image_frames(inputs)


def _image_frames(paths: list[Path]) -> Iterator[tuple[str, int, None, np.ndarray]]:
    from tqdm import tqdm

    unreadable: list[Path] = []
    for index, path in enumerate(tqdm(paths, desc="detect", unit="image", file=sys.stderr, disable=None, leave=False)):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            unreadable.append(path)
            continue
        yield str(path), index, None, image
    if unreadable and len(unreadable) == len(paths):
        if len(paths) == 1:
            raise InputError(paths[0], "not an image (or video) OpenCV can read")
        raise InputError(paths[0], f"none of the {len(paths)} inputs is an image OpenCV can read")
    if unreadable:
        warn(f"{len(unreadable)} of {len(paths)} images could not be read and were skipped (first: {unreadable[0]})")


def _video_frames(path: Path) -> Iterator[tuple[str, int, int, np.ndarray]]:
    from tqdm import tqdm

    from skygraph.datasets.video import VideoDamage, iter_frames, probe_video

    info = probe_video(path)
    damage = VideoDamage(path)
    bar = tqdm(total=info.frame_count or None, desc="detect", unit="frame", file=sys.stderr, disable=None, leave=False)
    try:
        for video_frame in iter_frames(path, damage=damage):
            bar.update(1)
            yield str(path), video_frame.frame, video_frame.stamp_ns, video_frame.image
    finally:
        bar.close()
    for line in damage.messages():
        warn(line)


def _record(source: str, detections: FrameDetections, shape: tuple[int, ...], timed: bool) -> dict:
    record: dict = {"source": source, "frame": detections.frame}
    if timed:
        record["t"] = round(detections.t_s, 6)
    record["markers"] = [
        {
            "id": m.marker_id,
            "corners": np.round(m.corners_px, 3).tolist(),
            "centre": np.round(m.centre_px, 3).tolist(),
            "perimeter_px": round(m.perimeter_px, 3),
            "area_ratio": float(f"{m.area_ratio:.6g}"),
        }
        for m in detections.markers
    ]
    record["rejected_ids"] = list(detections.rejected_ids)
    record["image_size"] = [int(shape[1]), int(shape[0])]
    return record


@contextmanager
def _output(out: Path | None) -> Iterator[IO[str]]:
    """stdout, or a temporary file beside `out` moved into place only when the run succeeds."""
    if out is None:
        yield sys.stdout
        sys.stdout.flush()
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    try:
        with tmp.open("w", encoding="utf-8") as handle:
            yield handle
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
