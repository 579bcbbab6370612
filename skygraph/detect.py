"""`run_detect`: fiducial markers in images or one video, as JSON lines (`skygraph detect`).

One JSON object per image or frame:
`{"source": path, "frame": i, ["t": s,] "markers": [{"id", "corners", "centre",
"perimeter_px", "area_ratio"}], "rejected_ids": [...], "image_size": [w, h]}`,
markers sorted by id. Without a site every marker decoded is reported, an id
seen several times (the same tag printed twice, a ChArUco diamond) once per
copy; with a site, as tracking it keeps them: ids outside the site and ids
decoded more than once in the frame go to `rejected_ids` (a warning lists the
repeated ones).
corners in OpenCV's order and pixel convention, in pixels of the image as given
(not undistorted). `frame` is the 0-based index in the video, or in the list of
images; `t` (seconds from the first frame) is given for videos only.

The lines go to a temporary file beside the output that replaces it only when
the run succeeds (or to stdout). Unreadable images among readable ones and
damaged video frames are skipped with a warning.
"""

from __future__ import annotations

import json
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterator

from skygraph.errors import ConfigError, InputError, collect_warnings, warn

#: Suffixes read as video; anything else is tried as an image first.
VIDEO_SUFFIXES = frozenset({".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mts", ".m2ts", ".ts", ".webm", ".mpg", ".mpeg",
                            ".wmv", ".flv", ".3gp"})
DETECTOR_BACKENDS = ("auto", "opencv", "apriltag")
"""The same as skygraph.frontend.markers.BACKENDS."""


@dataclass(frozen=True)
class DetectRequest:
    """One `skygraph detect` run."""

    inputs: tuple[Path, ...]
    """Image files, or one video (INPUT...)."""
    dictionary: str | None = None
    """A cv2.aruco dictionary name or a dictionary file as OpenCV writes it; None: the site's (--dictionary)."""
    detector_params: Path | None = None
    """detector.yaml: cv2.aruco.DetectorParameters overrides; None for the defaults (--params)."""
    out: Path | None = None
    """The JSON lines file to write; None writes them to stdout (--out)."""
    site: Path | None = None
    """site.yaml: ids that are not markers of this site are rejected (--site)."""
    refine: str | None = None
    """Corner refinement of the OpenCV backend: a skygraph.frontend.markers.REFINE_METHODS name;
    None keeps the detector's (--refine)."""
    detector_backend: str = "auto"
    """auto, opencv or apriltag (--backend)."""

    def __post_init__(self):
        object.__setattr__(self, "inputs", tuple(Path(p) for p in self.inputs))
        for name in ("detector_params", "out", "site"):
            if isinstance(getattr(self, name), str):
                object.__setattr__(self, name, Path(getattr(self, name)))
        if not self.inputs:
            raise InputError(None, "expected at least one image or video")
        if self.detector_backend not in DETECTOR_BACKENDS:
            raise InputError("--backend", f"expected one of {', '.join(DETECTOR_BACKENDS)}, "
                                          f"got {self.detector_backend!r}")
        if self.refine is not None:
            from skygraph.frontend.markers import REFINE_METHODS

            if self.refine not in REFINE_METHODS:
                raise InputError("--refine", f"expected one of {', '.join(REFINE_METHODS)}, got {self.refine!r}")
        if self.dictionary is None and self.site is None:
            raise ConfigError(None, "--dictionary NAME is required (or --site, whose dictionary is then used)")


@dataclass(frozen=True)
class DetectOutcome:
    """What a detect run read and found."""

    out: Path | None
    """The JSON lines file written, None for stdout."""
    frames: int
    """Images or video frames read."""
    frames_with_markers: int
    markers: int
    """Markers reported, over all frames."""
    warnings: tuple[str, ...]
    """The run's warnings, in order: images skipped, damaged frames, detector settings ignored."""


def run_detect(request: DetectRequest) -> DetectOutcome:
    """Detect the markers of every image or frame and write one JSON line each."""
    with collect_warnings() as warnings:
        frames, with_markers, markers = _detect(request)
    return DetectOutcome(request.out, frames, with_markers, markers, tuple(warnings))


def _detect(request: DetectRequest) -> tuple[int, int, int]:
    site = None
    if request.site is not None:
        from skygraph.config import load_site

        site = load_site(request.site)
    dictionary, base_dir = _dictionary(request.dictionary, site, request.site)
    detector = _detector(dictionary, base_dir, request)
    known_ids = site.known_ids() if site is not None else None
    if request.out is not None and request.out.is_dir():
        raise InputError(request.out, "is a directory (expected a .jsonl file to write)")
    _refuse_an_input_as_out(request)

    from skygraph.frontend.markers import repeated_ids, unique_detections

    frames = markers = with_markers = 0
    set_aside: dict[int, int] = {}  # with --site: repeated id -> frames it was set aside in
    with _output(request.out) as handle:
        for source, frame, stamp_ns, image in _frames(list(request.inputs)):
            decoded = detector.decode(image)
            if known_ids is None:  # every detection, repeated ids included, by id
                found, rejected = sorted(decoded, key=lambda m: m.marker_id), ()
            else:  # a site is tracked by unique ids: as the tracking path keeps them
                unique = unique_detections(decoded, frame, stamp_ns or 0, known_ids)
                found, rejected = unique.markers, unique.rejected_ids
                for marker_id in repeated_ids(decoded):
                    set_aside[marker_id] = set_aside.get(marker_id, 0) + 1
            t_s = None if stamp_ns is None else stamp_ns * 1e-9
            handle.write(json.dumps(_record(source, frame, t_s, found, rejected, image.shape)) + "\n")
            frames += 1
            markers += len(found)
            with_markers += bool(found)
    if set_aside:
        listed = ", ".join(f"id {i} in {n} frame{'s' if n > 1 else ''}" for i, n in sorted(set_aside.items()))
        warn(f"{request.site}: ids decoded more than once in a frame were set aside (tracking a site needs unique "
             f"ids; they are in rejected_ids): {listed}")
    return frames, with_markers, markers


def _refuse_an_input_as_out(request: DetectRequest) -> None:
    """InputError when --out is one of the run's own inputs (an image, the video, the
    site, the detector settings, a dictionary file): writing would destroy it."""
    if request.out is None or not request.out.is_file():
        return
    inputs = [*request.inputs, request.site, request.detector_params,
              Path(request.dictionary) if request.dictionary else None]
    for given in inputs:
        if given is not None and given.is_file() and os.path.samefile(given, request.out):
            raise InputError(request.out, f"is an input of this run ({given}): writing the JSON lines there "
                                          "would destroy it; give another --out")


def _dictionary(name: str | None, site, site_path: Path | None) -> tuple[str, Path | None]:
    from skygraph.frontend.dictionaries import load_dictionary

    from skygraph.frontend.dictionaries import DictionaryFileError

    if name is None:
        return site.dictionary, site_path.parent
    try:
        load_dictionary(name)
    except DictionaryFileError as exc:
        raise ConfigError(exc.path, exc.reason) from None
    except ValueError as exc:
        raise ConfigError("--dictionary", str(exc)) from None
    if site is not None and _same_dictionary(name, None) != _same_dictionary(site.dictionary, site_path.parent):
        raise ConfigError(site_path, f"dictionary: the site uses {site.dictionary}, --dictionary says {name}")
    return name, None


def _same_dictionary(name: str, base_dir: Path | None) -> str:
    from skygraph.frontend.dictionaries import is_dictionary_name

    if is_dictionary_name(name):
        return name
    return str(((base_dir or Path.cwd()) / name).resolve())


def _detector(dictionary: str, base_dir: Path | None, request: DetectRequest):
    from skygraph.frontend.markers import REFINE_METHODS, DetectorConfig, MarkerDetector

    overrides = {}
    if request.detector_params is not None:
        from skygraph.config.detector import load_detector_config

        overrides = load_detector_config(request.detector_params)
    if request.refine is not None:
        overrides["cornerRefinementMethod"] = REFINE_METHODS[request.refine]
    try:
        detector = MarkerDetector(DetectorConfig(dictionary, overrides, request.detector_backend, base_dir))
    except ValueError as exc:
        raise ConfigError(request.detector_params, str(exc)) from None
    if detector.ignored_overrides:
        warn(f"{request.detector_params or '--refine'}: the apriltag backend ignores "
             f"{', '.join(detector.ignored_overrides)} (OpenCV detector settings; use --backend opencv to apply them)")
    return detector


def _frames(inputs: list[Path]):
    """(source, frame index, stamp_ns or None for images, BGR image) for every readable input."""
    import cv2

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


def _image_frames(paths: list[Path]):
    import cv2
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


def _video_frames(path: Path):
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


def _record(source: str, frame: int, t_s: float | None, markers, rejected_ids, shape: tuple[int, ...]) -> dict:
    """One JSON line: `t_s` None for an image (no time)."""
    import numpy as np

    record: dict = {"source": source, "frame": int(frame)}
    if t_s is not None:
        record["t"] = round(t_s, 6)
    record["markers"] = [
        {
            "id": m.marker_id,
            "corners": np.round(m.corners_px, 3).tolist(),
            "centre": np.round(m.centre_px, 3).tolist(),
            "perimeter_px": round(m.perimeter_px, 3),
            "area_ratio": float(f"{m.area_ratio:.6g}"),
        }
        for m in markers
    ]
    record["rejected_ids"] = [int(i) for i in rejected_ids]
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
