"""Square fiducial markers (ArUco, AprilTag) found in one image.

`MarkerDetector(DetectorConfig(...)).detect(image)` gives a `FrameDetections`
whose corners are in OpenCV's order (the marker's own top-left, top-right,
bottom-right, bottom-left) and OpenCV's pixel convention (integer coordinates
at pixel centres), in pixels of the image as given, whichever backend found
them:

- `opencv`: cv2.aruco.ArucoDetector, tuned by DetectorParameters names, its
  corners by default from the sides' edges (skygraph.frontend.corners: unbiased where
  cornerSubPix pulls them inwards).
- `apriltag`: the AprilTag 3 C library through pupil-apriltags, the default for
  the AprilTag families it has (16h5, 25h9, 36h11): on the apriltag library's
  own regression photos it finds every reference tag (tests/test_markers.py),
  more than OpenCV's decoder of the same families. It runs at full resolution;
  aprilTagQuadDecimate: 2 trades tags for speed.
"""

from __future__ import annotations

import difflib
import math
import weakref
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Collection, Mapping

import cv2
import numpy as np

from skygraph.common import gray_image
from skygraph.frontend.corners import refine_markers_on_edges
from skygraph.frontend.dictionaries import apriltag_family, load_dictionary
from skygraph.frontend.types import CameraModel, FrameDetections, MarkerDetection

#: Our own cornerRefinementMethod, beside OpenCV's four (0-3): OpenCV finds the
#: markers unrefined, skygraph.frontend.corners fits the sides' edges.
CORNER_REFINE_EDGES = 100

REFINE_METHODS: dict[str, int] = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    # SUBPIX pulls corners towards the marker centre (see skygraph.frontend.corners).
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    # CONTOUR fits lines to the contour pixels, which lie inside the black
    # border: corners come out ~0.8 px towards the marker centre.
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "edges": CORNER_REFINE_EDGES,
}

BACKENDS = ("auto", "opencv", "apriltag")

_DEFAULTS = cv2.aruco.DetectorParameters()

#: Every cv2.aruco.DetectorParameters field, by OpenCV's own name, and its type.
PARAMETER_TYPES: dict[str, type] = {
    name: type(getattr(_DEFAULTS, name))
    for name in sorted(dir(_DEFAULTS))
    if not name.startswith("_") and isinstance(getattr(_DEFAULTS, name), (bool, int, float))
}

#: Where we depart from OpenCV's defaults. Corners from the sides' edges
#: (skygraph.frontend.corners), not pulled towards the marker's centre as
#: SUBPIX's and CONTOUR's are (docs/methods.md). For SUBPIX, when asked for: OpenCV
#: caps its window at 0.3 module widths, which on markers under ~40 px leaves a
#: window too small to move; 0.75 module widths fits real ChArUco photos best,
#: at a cost on small tags packed close together, where windows reach the next
#: edge.
DEFAULT_OVERRIDES: Mapping[str, Any] = MappingProxyType({
    "cornerRefinementMethod": CORNER_REFINE_EDGES,
    "relativeCornerRefinmentWinSize": 0.75,
})

#: Overrides the apriltag backend honours: the quad-detection settings map onto
#: the library's own, and the perimeter limits filter its detections as OpenCV
#: would (perimeter over the larger image side).
_APRILTAG_HONOURS = frozenset({"aprilTagQuadDecimate", "aprilTagQuadSigma", "minMarkerPerimeterRate", "maxMarkerPerimeterRate"})

#: OpenCV's corner k is pupil-apriltags' corner _APRILTAG_TO_OPENCV[k]: the
#: library winds the other way round the tag and starts one corner later.
_APRILTAG_TO_OPENCV = [1, 0, 3, 2]


def normalise_overrides(overrides: Mapping[str, Any]) -> dict[str, bool | int | float]:
    """DetectorParameters overrides checked by name and type; refinement methods
    may be given by name (subpix, CORNER_REFINE_SUBPIX). Raises ValueError
    naming the field."""
    result: dict[str, bool | int | float] = {}
    for name, value in overrides.items():
        if name not in PARAMETER_TYPES:
            close = difflib.get_close_matches(str(name), PARAMETER_TYPES, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ValueError(f"{name}: not an OpenCV DetectorParameters field{hint}; valid: {', '.join(PARAMETER_TYPES)}")
        if name == "cornerRefinementMethod":
            result[name] = _refine_method(value)
            continue
        kind = PARAMETER_TYPES[name]
        if isinstance(value, str) or not isinstance(value, (bool, int, float, np.number)):
            raise ValueError(f"{name}: expected {_kind_name(kind)}, got {value!r}")
        if kind is bool:
            if value not in (0, 1):
                raise ValueError(f"{name}: expected true/false (or 1/0), got {value!r}")
            result[name] = bool(value)
        elif not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
        elif kind is int:
            if isinstance(value, bool) or float(value) != int(value):
                raise ValueError(f"{name}: expected an integer, got {value!r}")
            result[name] = int(value)
        else:
            if isinstance(value, bool):
                raise ValueError(f"{name}: expected a number, got {value!r}")
            result[name] = float(value)
    return result


def _refine_method(value: Any) -> int:
    by_name = {**REFINE_METHODS, **{f"CORNER_REFINE_{k.upper()}": v for k, v in REFINE_METHODS.items()}}
    if isinstance(value, str) and value in by_name:
        return by_name[value]
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and int(value) in REFINE_METHODS.values():
        return int(value)
    numbers = ", ".join(str(v) for v in REFINE_METHODS.values())
    raise ValueError(f"cornerRefinementMethod: expected one of {', '.join(REFINE_METHODS)} (or {numbers}), got {value!r}")


def _kind_name(kind: type) -> str:
    return {bool: "true/false", int: "an integer"}.get(kind, "a number")


@dataclass(frozen=True)
class DetectorConfig:
    """What to look for and how."""

    dictionary: str
    """cv2.aruco predefined name (DICT_6X6_250, DICT_APRILTAG_36h11) or a dictionary file."""
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """cv2.aruco.DetectorParameters fields by OpenCV's names, over DEFAULT_OVERRIDES."""
    backend: str = "auto"
    """auto (apriltag for the AprilTag families pupil-apriltags has, else opencv), opencv or apriltag."""
    base_dir: Path | None = None
    """Directory a relative dictionary file is read from (the site file's), else the working directory."""

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {self.backend!r}")
        object.__setattr__(self, "overrides", MappingProxyType(normalise_overrides(self.overrides)))

    @property
    def parameters(self) -> dict[str, bool | int | float]:
        """The effective overrides of OpenCV's defaults: ours, then the user's."""
        return {**DEFAULT_OVERRIDES, **self.overrides}


class MarkerDetector:
    """Finds markers of one dictionary; construct once, call per frame.

    `camera`: the calibration of the images, if known. Edge refinement then
    fits the sides as straight lines in the undistorted image (exact for large
    markers near the image corners, where distortion bends the sides);
    the corners reported stay in pixels of the image as given."""

    def __init__(self, config: DetectorConfig, camera: CameraModel | None = None):
        self.config = config
        self.dictionary = load_dictionary(config.dictionary, config.base_dir)
        family = apriltag_family(config.dictionary)
        supported = family in _PupilBackend.FAMILIES
        if config.backend == "apriltag" and not supported:
            have = "no such family" if family else "not an AprilTag dictionary"
            raise ValueError(f"backend apriltag: pupil-apriltags cannot read {config.dictionary} ({have}; "
                             f"it has {', '.join(_PupilBackend.FAMILIES)}); use backend opencv")
        if config.backend == "apriltag" or (config.backend == "auto" and supported):
            self.backend = "apriltag"
            self._impl = _PupilBackend(family, config.overrides)
            self.ignored_overrides = tuple(sorted(set(config.overrides) - _APRILTAG_HONOURS))
        else:
            self.backend = "opencv"
            self._impl = _OpenCVBackend(self.dictionary, config.parameters, camera)
            self.ignored_overrides = ()

    def decode(self, image: np.ndarray) -> tuple[MarkerDetection, ...]:
        """Every marker decoded in the image, repeated and unknown ids included."""
        gray = gray_image(image)
        area = float(gray.shape[0] * gray.shape[1])
        found = [MarkerDetection(marker_id, corners) for marker_id, corners in self._impl.find(gray)]
        return tuple(MarkerDetection(m.marker_id, m.corners_px, m.area_px / area) for m in found)

    def detect(self, image: np.ndarray, frame: int = 0, stamp_ns: int = 0,
               known_ids: Collection[int] | None = None) -> FrameDetections:
        """Markers of one frame, at most one per id. An id decoded twice is kept
        in neither copy (one of them is a misread, and we cannot tell which);
        ids outside `known_ids` (when given) are rejected too."""
        return unique_detections(self.decode(image), frame, stamp_ns, known_ids)


def repeated_ids(decoded: Collection[MarkerDetection]) -> tuple[int, ...]:
    """The ids decoded more than once among `decoded`, sorted."""
    counts = Counter(m.marker_id for m in decoded)
    return tuple(sorted(i for i, n in counts.items() if n > 1))


def unique_detections(decoded: Collection[MarkerDetection], frame: int = 0, stamp_ns: int = 0,
                      known_ids: Collection[int] | None = None) -> FrameDetections:
    """The frame's detections for tracking: at most one per id, sorted by id. An id
    decoded twice is kept in neither copy (one of them is a misread, and we cannot
    tell which); ids outside `known_ids` (when given) are rejected too."""
    repeated = set(repeated_ids(decoded))
    known = None if known_ids is None else frozenset(int(i) for i in known_ids)
    accepted = [m for m in decoded if m.marker_id not in repeated and (known is None or m.marker_id in known)]
    rejected = sorted({m.marker_id for m in decoded} - {m.marker_id for m in accepted})
    accepted.sort(key=lambda m: m.marker_id)
    return FrameDetections(int(frame), int(stamp_ns), tuple(accepted), tuple(rejected))


class _OpenCVBackend:
    def __init__(self, dictionary: cv2.aruco.Dictionary, parameters: Mapping[str, Any], camera: CameraModel | None = None):
        params = cv2.aruco.DetectorParameters()
        for name, value in parameters.items():
            setattr(params, name, value)
        # Edge refinement starts from OpenCV's unrefined corners (good to a
        # cell, all it needs); corners whose sides do not fit (occluded, cut by
        # the image border) get cornerSubPix as OpenCV would run it.
        self._edges = params.cornerRefinementMethod == CORNER_REFINE_EDGES
        if self._edges:
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._cells_across = dictionary.markerSize + 2 * params.markerBorderBits
        self._camera = camera
        self._subpix = (params.relativeCornerRefinmentWinSize, params.cornerRefinementWinSize,
                        (cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS, params.cornerRefinementMaxIterations,
                         params.cornerRefinementMinAccuracy))
        # CORNER_REFINE_APRILTAG reports corners in AprilTag's convention (pixel
        # centres at +0.5), the other methods in OpenCV's.
        self._shift_px = 0.5 if params.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_APRILTAG else 0.0
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        try:
            # OpenCV checks its parameters only when detecting: fail here, once.
            self._detector.detectMarkers(np.full((32, 32), 255, np.uint8))
        except cv2.error as exc:
            reason = str(exc).strip().splitlines()[-1].split("Assertion failed)")[-1].split(" in function")[0].strip()
            raise ValueError(f"detector parameters rejected by OpenCV: {reason}") from None

    def find(self, gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        corners, ids, _rejected = self._detector.detectMarkers(gray)
        if ids is None:
            return []
        found = [c.reshape(4, 2).astype(np.float64) - self._shift_px for c in corners]
        if self._edges:
            refined = refine_markers_on_edges(gray, found, self._cells_across, self._camera)
            found = [r.corners_px if r.refined.all() else self._corner_subpix(gray, c, r) for c, r in zip(found, refined)]
        return [(int(i), c) for i, c in zip(ids.ravel(), found)]

    def _corner_subpix(self, gray: np.ndarray, start: np.ndarray, refined) -> np.ndarray:
        """The corners edge refinement left alone, through cornerSubPix as OpenCV
        runs it: a window of relativeCornerRefinmentWinSize module widths of
        the unrefined marker, at most cornerRefinementWinSize."""
        relative, largest, criteria = self._subpix
        corners = refined.corners_px.copy()
        module = float(np.mean(np.linalg.norm(start - np.roll(start, -1, axis=0), axis=1))) / self._cells_across
        window = int(min(max(1, round(relative * module)), largest))
        alone = np.ascontiguousarray(corners[~refined.refined], dtype=np.float32).reshape(-1, 1, 2)
        corners[~refined.refined] = cv2.cornerSubPix(gray, alone, (window, window), (-1, -1), criteria).reshape(-1, 2)
        return corners


class _PupilBackend:
    FAMILIES = ("tag16h5", "tag25h9", "tag36h11")
    """The families of skygraph.frontend.dictionaries.APRILTAG_FAMILIES that pupil-apriltags builds in."""

    def __init__(self, family: str, overrides: Mapping[str, Any]):
        from pupil_apriltags import Detector

        # Full resolution: decimating by 2 (the library default) loses 13 of the
        # 47 reference tags; edge refinement only helps decimated quads (with
        # quad_decimate 1 it moves corners 0.5 px off the reference).
        decimate = max(1.0, float(overrides.get("aprilTagQuadDecimate", 1.0)))
        self._detector = Detector(families=family, nthreads=1, quad_decimate=decimate,
                                  quad_sigma=float(overrides.get("aprilTagQuadSigma", 0.0)),
                                  refine_edges=int(decimate > 1.0))
        # pupil-apriltags 1.0.4 stores decode_sharpening through int(), so the
        # library's 0.25 becomes 0; the 47th reference tag needs it.
        native = getattr(self._detector, "tag_detector_ptr", None)
        if native:
            native.contents.decode_sharpening = 0.25
            weakref.finalize(self, _destroy_pupil_detector, self._detector)
        self._min_perimeter_rate = overrides.get("minMarkerPerimeterRate")
        self._max_perimeter_rate = overrides.get("maxMarkerPerimeterRate")

    def find(self, gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        longest_side = max(gray.shape)
        found = []
        for tag in self._detector.detect(gray):
            # AprilTag puts pixel centres at +0.5 (pixel i spans [i, i+1]).
            corners = np.asarray(tag.corners, dtype=np.float64)[_APRILTAG_TO_OPENCV] - 0.5
            perimeter = float(np.sum(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))
            if self._min_perimeter_rate is not None and perimeter < self._min_perimeter_rate * longest_side:
                continue
            if self._max_perimeter_rate is not None and perimeter > self._max_perimeter_rate * longest_side:
                continue
            found.append((int(tag.tag_id), corners))
        return found


def _destroy_pupil_detector(detector) -> None:
    """Free a pupil-apriltags detector in the order the C library needs.

    pupil-apriltags 1.0.4's own __del__ frees the tag families first and then
    the detector, whose destructor still writes into the families' decode
    tables: a use-after-free that aborts the process a few detectors later.
    """
    libc, native = detector.libc, detector.tag_detector_ptr
    if native is None:
        return
    detector.tag_detector_ptr = None  # disarms pupil's __del__
    libc.apriltag_detector_destroy.restype = None
    libc.apriltag_detector_destroy(native)
    for name, family in detector.tag_families.items():
        destroy = getattr(libc, f"{name}_destroy")
        destroy.restype = None
        destroy(family)
    detector.tag_families = {}
