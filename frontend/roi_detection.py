"""Marker detection at full resolution only where the markers are expected.

A 4K frame is 8 million pixels, and OpenCV's ArUco detector spends most of its
time thresholding and tracing contours over all of them, while the markers of
a paving flight cover well under 1 % of the picture. `RoiDetector` keeps each
marker's recent track in the image and, per frame:

1. predicts every tracked marker's corners (constant image velocity from its
   last two sightings, as decoded: a pixel's accuracy is all a prediction
   needs) and searches a box round the prediction, padded by a fraction of the
   marker's side and by its frame-to-frame motion;
2. searches the whole frame at a reduced scale (`coarse_width_px`) on a
   schedule (every `search_interval_frames`) and whenever a marker predicted
   wholly inside the picture is not found where expected (a new marker
   entering the view is found at the next scheduled search; one lost to a
   jump is found the same frame);
3. decodes each box at full resolution (the coarse search only says where to
   look: ids and corners always come from full-resolution pixels), rejects
   what full-frame detection would reject (perimeters under
   minMarkerPerimeterRate of the whole image), and refines all corners of the
   frame together on the edges of the full image (skygraph.frontend.corners, with the
   camera as MarkerDetector does), so the corners are the full-frame ones.
   Grey levels are converted from BGR only in the boxes searched (and the whole
   frame for a whole-frame search).

`detect()` is `finish(search())`: steps 1-3 up to the refinement, then the
refinement, which may run on a frame while later frames are searched
(skygraph.paving.frames does). Boxes are searched through an injected
`map_fn` (the builtin `map` by default; a thread pool's `map` in
skygraph.paving.frames uses both cores: OpenCV releases the GIL). The
detector is stateful (the tracks) and must search the frames of one video in
order; it holds no image between calls.

The apriltag backend (pupil-apriltags) is searched full-frame on every frame:
its corners need no refinement, but its region support is not written yet.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Callable, Collection, Iterable

import cv2
import numpy as np

from skygraph.common import gray_image
from skygraph.frontend.corners import refine_markers_on_edges
from skygraph.frontend.markers import CORNER_REFINE_EDGES, DetectorConfig, MarkerDetector
from skygraph.frontend.types import CameraModel, FrameDetections, MarkerDetection

@dataclass(frozen=True)
class RoiConfig:
    """Where and how often to look."""

    coarse_width_px: int = 1920
    """The whole-frame search runs on the frame downscaled to this width (never upscaled).
    At 1920 a 4K frame's markers keep half their size: 0.5 m markers seen from 20-27 m
    (55-75 px at 4K) stay 27-37 px, 3.5-4.5 px a cell of 6x6 ArUco."""
    search_interval_frames: int = 5
    """A whole-frame search at least every this many frames, for markers entering the view."""
    margin_sides: float = 0.75
    """A region reaches this many marker sides beyond the predicted corners (quiet zone,
    prediction error, the threshold windows' reach: at 0.4 a 48 px marker with a 12 px
    quiet zone is no longer decoded). On 4K paving frames a 190 px box costs ~2.5 ms of
    CPU, most of it on candidates in the ground texture."""
    margin_motion: float = 1.5
    """... plus this many times the marker's motion since its last sighting."""
    margin_min_px: int = 16
    """... and never less than this, pixels."""
    max_track_gap_frames: int = 3
    """A track not seen for more frames is dropped (a whole-frame search re-finds it);
    until then its region is searched each frame at its last velocity."""

    def __post_init__(self):
        checks = (("coarse_width_px", self.coarse_width_px >= 64, "at least 64"),
                  ("search_interval_frames", self.search_interval_frames >= 1, "at least 1"),
                  ("margin_sides", self.margin_sides >= 0.25, "at least 0.25"),
                  ("margin_motion", self.margin_motion >= 0, "non-negative"),
                  ("margin_min_px", self.margin_min_px >= 4, "at least 4"),
                  ("max_track_gap_frames", self.max_track_gap_frames >= 1, "at least 1"))
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Region:
    """A box of the full-resolution image: columns [x0, x1), rows [y0, y1)."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def area_px(self) -> int:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    def overlaps(self, other: "Region") -> bool:
        return self.x0 < other.x1 and other.x0 < self.x1 and self.y0 < other.y1 and other.y0 < self.y1

    def union(self, other: "Region") -> "Region":
        return Region(min(self.x0, other.x0), min(self.y0, other.y0), max(self.x1, other.x1), max(self.y1, other.y1))


@dataclass(frozen=True, eq=False)
class RoiSearch:
    """One frame's markers as RoiDetector.search found them, before RoiDetector.finish."""

    frame: int
    stamp_ns: int
    found: tuple[tuple[int, np.ndarray], ...]
    """(id, 4x2 unrefined corners, pixels) per marker decoded, repeats included."""
    known_ids: frozenset[int] | None
    pixels: "_GrayPixels | None"
    """The frame's grey levels (None when `detections` is set)."""
    detections: FrameDetections | None = None
    """The answer already (the apriltag backend's full-frame detection)."""


@dataclass(frozen=True)
class RoiCounts:
    """What the detector did over the frames it saw (for summaries and benchmarks)."""

    frames: int
    coarse_searches: int
    """Whole-frame searches at the coarse scale, scheduled and on a missing marker."""
    searches_on_missing: int
    """Of them, those run because a marker was not where predicted."""
    regions: int
    """Full-resolution boxes searched."""
    searched_fraction: float
    """Full-resolution pixels searched over pixels of all frames."""

    def as_dict(self) -> dict:
        return {"frames": self.frames, "coarse_searches": self.coarse_searches,
                "searches_on_missing": self.searches_on_missing, "regions": self.regions,
                "searched_fraction": round(self.searched_fraction, 4)}


def merge_regions(regions: Iterable[Region]) -> list[Region]:
    """Overlapping boxes joined into their bounding boxes until none overlap: a marker
    wholly inside one of the given boxes is wholly inside exactly one of the result."""
    merged: list[Region] = []
    for region in regions:
        while True:
            hit = next((k for k, other in enumerate(merged) if other.overlaps(region)), None)
            if hit is None:
                break
            region = region.union(merged.pop(hit))
        merged.append(region)
    return merged


def region_around(corners_px: np.ndarray, pad_px: float, width_px: int, height_px: int) -> Region | None:
    """The box round 4x2 corners padded by `pad_px`, clipped to the image; None when outside it."""
    low = np.floor(corners_px.min(axis=0) - pad_px)
    high = np.ceil(corners_px.max(axis=0) + pad_px) + 1
    x0, y0 = int(max(0, low[0])), int(max(0, low[1]))
    x1, y1 = int(min(width_px, high[0])), int(min(height_px, high[1]))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return Region(x0, y0, x1, y1)


def _side_px(corners_px: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(corners_px - np.roll(corners_px, -1, axis=0), axis=1)))


@dataclass(frozen=True)
class _Sighting:
    frame: int
    corners_px: np.ndarray
    velocity_px: np.ndarray
    """4x2 pixels per frame from the sighting before (zeros for a first sighting)."""

    def predict(self, frame: int) -> np.ndarray:
        return self.corners_px + self.velocity_px * (frame - self.frame)


class RoiDetector:
    """MarkerDetector's answers from full-resolution searches of predicted regions.

    `detect(image, frame, stamp_ns, known_ids, map_fn)` has MarkerDetector.detect's
    contract (at most one marker per id, twice-decoded and unknown ids rejected,
    corners in pixels of the image as given), frames of one video in order."""

    def __init__(self, config: DetectorConfig, camera: CameraModel | None = None, roi: RoiConfig = RoiConfig()):
        self.full_frame = MarkerDetector(config, camera)  # checks the configuration; the apriltag path
        self.roi = roi
        self._camera = camera
        parameters = config.parameters
        self._edges = parameters.get("cornerRefinementMethod") == CORNER_REFINE_EDGES
        params = _aruco_parameters(parameters)
        if self._edges:
            # Regions are decoded unrefined; the frame's corners are refined together on the full image.
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._shift_px = 0.5 if params.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_APRILTAG else 0.0
        self._min_perimeter_rate = float(params.minMarkerPerimeterRate)
        self._cells_across = self.full_frame.dictionary.markerSize + 2 * params.markerBorderBits
        self._subpix = (params.relativeCornerRefinmentWinSize, params.cornerRefinementWinSize,
                        (cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS, params.cornerRefinementMaxIterations,
                         params.cornerRefinementMinAccuracy))
        self._dictionary = self.full_frame.dictionary
        self._params = params
        self._values = {**parameters, "cornerRefinementMethod": params.cornerRefinementMethod}
        self._coarse_params = _aruco_parameters(parameters)
        # Only where to look, unrefined, perimeters down to half the full-frame limit, so
        # that a marker on the limit is not lost to the downscale (the full-resolution pass applies it).
        self._coarse_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._coarse_params.minMarkerPerimeterRate = params.minMarkerPerimeterRate / 2
        # The coarse search keeps all of OpenCV's adaptive-threshold windows: a single
        # window is cheaper, but misses small markers until the next whole-frame search.
        self._tracks: dict[int, list[_Sighting]] = {}
        self._last_search: int | None = None
        self._frames = self._searches = self._on_missing = self._regions = 0
        self._pixels_searched = 0.0
        self._pixels_total = 0.0

    @property
    def backend(self) -> str:
        return self.full_frame.backend

    @property
    def ignored_overrides(self) -> tuple[str, ...]:
        return self.full_frame.ignored_overrides

    def counts(self) -> RoiCounts:
        fraction = self._pixels_searched / self._pixels_total if self._pixels_total else 0.0
        return RoiCounts(self._frames, self._searches, self._on_missing, self._regions, fraction)

    def detect(self, image: np.ndarray, frame: int = 0, stamp_ns: int = 0,
               known_ids: Collection[int] | None = None,
               map_fn: Callable = map) -> FrameDetections:
        return self.finish(self.search(image, frame, stamp_ns, known_ids, map_fn))

    def search(self, image: np.ndarray, frame: int = 0, stamp_ns: int = 0,
               known_ids: Collection[int] | None = None, map_fn: Callable = map) -> "RoiSearch":
        """Steps 1-3 of detect() but the corner refinement: the frame's markers as
        decoded, tracked from these corners (good to a pixel, all a prediction needs).
        Frames of one video in order; finish() may run on a frame while search() runs
        on the next ones, in another thread."""
        known = None if known_ids is None else frozenset(int(i) for i in known_ids)
        if self.full_frame.backend != "opencv":
            return RoiSearch(int(frame), int(stamp_ns), (), known, None,
                             self.full_frame.detect(gray_image(image), frame, stamp_ns, known_ids))
        gray = _GrayPixels(image)
        height, width = gray.shape
        self._frames += 1
        self._pixels_total += float(width * height)
        expected = self._expected(frame, width, height)
        regions = [r for r, _, _ in expected]
        searched = False
        if self._last_search is None or frame - self._last_search >= self.roi.search_interval_frames:
            regions += self._coarse_regions(gray.whole())
            searched = True
        found = self._search(gray, merge_regions(regions), map_fn)
        seen_ids = {marker_id for marker_id, _ in found}
        missing = [marker_id for _, inside, marker_id in expected if inside and marker_id not in seen_ids]
        if missing and not searched:
            self._on_missing += 1
            done = merge_regions(regions)
            fresh = [r for r in merge_regions(self._coarse_regions(gray.whole())) if not any(r == d for d in done)]
            # A fresh box overlapping a searched one could decode a marker twice: keep the first copy.
            extra = self._search(gray, merge_regions(fresh), map_fn)
            found += [(i, c) for i, c in extra if not _same_marker(i, c, found)]
            searched = True
        if searched:
            self._last_search = frame
        self._update(frame, found)
        return RoiSearch(int(frame), int(stamp_ns), tuple(found), known, gray)

    def finish(self, search: "RoiSearch") -> FrameDetections:
        """The frame's FrameDetections: corners refined, repeated and unknown ids
        rejected. Reads only the configuration: safe beside search() of later frames."""
        if search.detections is not None:
            return search.detections
        height, width = search.pixels.shape
        corners = self._refine(search.pixels, [c for _, c in search.found])
        decoded = [MarkerDetection(i, c, _area_px(c) / float(width * height))
                   for (i, _), c in zip(search.found, corners)]
        counts = Counter(m.marker_id for m in decoded)
        known = search.known_ids
        accepted = [m for m in decoded if counts[m.marker_id] == 1 and (known is None or m.marker_id in known)]
        rejected = sorted({m.marker_id for m in decoded} - {m.marker_id for m in accepted})
        accepted.sort(key=lambda m: m.marker_id)
        return FrameDetections(search.frame, search.stamp_ns, tuple(accepted), tuple(rejected))

    # -- steps -------------------------------------------------------------

    def _expected(self, frame: int, width: int, height: int) -> list[tuple[Region, bool, int]]:
        """Per tracked sighting, its search box, whether it should be wholly in view, and its id."""
        out: list[tuple[Region, bool, int]] = []
        for marker_id in list(self._tracks):
            sightings = [s for s in self._tracks[marker_id] if frame - s.frame <= self.roi.max_track_gap_frames]
            if not sightings:
                del self._tracks[marker_id]
                continue
            self._tracks[marker_id] = sightings
            for sighting in sightings:
                predicted = sighting.predict(frame)
                motion = float(np.max(np.linalg.norm(sighting.velocity_px, axis=1))) * (frame - sighting.frame)
                pad = max(self.roi.margin_min_px, self.roi.margin_sides * _side_px(predicted)
                          + self.roi.margin_motion * motion)
                region = region_around(predicted, pad, width, height)
                if region is None:
                    continue
                border = 4.0
                # Only a marker seen in the frame before calls for a whole-frame search when it
                # is not found: one missed already was searched for then.
                inside = frame - sighting.frame == 1 and bool(np.all(predicted >= border) and np.all(predicted[:, 0] <= width - 1 - border)
                              and np.all(predicted[:, 1] <= height - 1 - border))
                out.append((region, inside, marker_id))
        return out

    def _coarse_regions(self, gray: np.ndarray) -> list[Region]:
        self._searches += 1
        height, width = gray.shape
        scale = min(1.0, self.roi.coarse_width_px / width)
        small = gray if scale == 1.0 else cv2.resize(
            gray, (max(1, round(width * scale)), max(1, round(height * scale))), interpolation=cv2.INTER_AREA)
        corners, ids, _ = cv2.aruco.ArucoDetector(self._dictionary, self._coarse_params).detectMarkers(small)
        if ids is None:
            return []
        regions = []
        for quad in corners:
            # Pixel centres: u_full + 0.5 = (u_small + 0.5) / scale.
            full = (quad.reshape(4, 2).astype(np.float64) + 0.5) / scale - 0.5
            pad = max(self.roi.margin_min_px, self.roi.margin_sides * _side_px(full) + 2.0 / scale)
            region = region_around(full, pad, width, height)
            if region is not None:
                regions.append(region)
        return regions

    def _search(self, gray: "_GrayPixels", regions: list[Region], map_fn: Callable) -> list[tuple[int, np.ndarray]]:
        self._regions += len(regions)
        self._pixels_searched += float(sum(r.area_px for r in regions))
        min_perimeter_px = self._min_perimeter_rate * max(gray.shape)
        found: list[tuple[int, np.ndarray]] = []
        for part in map_fn(lambda r: self._decode(gray, r, min_perimeter_px), regions):
            found += [(i, c) for i, c in part if _perimeter_px(c) >= min_perimeter_px]
        return found

    def _decode(self, gray: "_GrayPixels", region: Region, min_perimeter_px: float) -> list[tuple[int, np.ndarray]]:
        crop = gray.crop(region)
        # The whole image's perimeter limit in pixels, as a rate of the crop: without it a
        # crop decodes every small square of the ground texture (a crop's rate limit is
        # 20x smaller in pixels), and most of the region's time goes on them.
        rate = min_perimeter_px / max(crop.shape)
        if rate > self._params.maxMarkerPerimeterRate:
            return []
        params = _aruco_parameters(self._values)
        params.minMarkerPerimeterRate = rate
        # One detector per call: ArucoDetector objects are cheap, and sharing one between threads is not documented safe.
        corners, ids, _ = cv2.aruco.ArucoDetector(self._dictionary, params).detectMarkers(crop)
        if ids is None:
            return []
        offset = np.array([region.x0, region.y0], dtype=np.float64)
        return [(int(i), c.reshape(4, 2).astype(np.float64) - self._shift_px + offset)
                for i, c in zip(ids.ravel(), corners)]

    def _refine(self, pixels: "_GrayPixels", corners: list[np.ndarray]) -> list[np.ndarray]:
        if not self._edges or not corners:
            return corners
        gray = pixels.around(corners)
        refined = refine_markers_on_edges(gray, corners, self._cells_across, self._camera)
        return [r.corners_px if r.refined.all() else self._corner_subpix(gray, c, r) for c, r in zip(corners, refined)]

    def _corner_subpix(self, gray: np.ndarray, start: np.ndarray, refined) -> np.ndarray:
        """As skygraph.frontend.markers' OpenCV backend: corners whose sides did not fit go through
        cornerSubPix with a window of relativeCornerRefinmentWinSize module widths."""
        relative, largest, criteria = self._subpix
        corners = refined.corners_px.copy()
        module = _side_px(start) / self._cells_across
        window = int(min(max(1, round(relative * module)), largest))
        alone = np.ascontiguousarray(corners[~refined.refined], dtype=np.float32).reshape(-1, 1, 2)
        corners[~refined.refined] = cv2.cornerSubPix(gray, alone, (window, window), (-1, -1), criteria).reshape(-1, 2)
        return corners

    def _update(self, frame: int, found: list[tuple[int, np.ndarray]]) -> None:
        by_id: dict[int, list[np.ndarray]] = {}
        for marker_id, corners in found:
            by_id.setdefault(marker_id, []).append(np.array(corners))
        # A track not re-found stays a few frames (max_track_gap_frames): a marker that
        # flickers (blur, a compression artefact) is searched where it was, not lost
        # until the next whole-frame search.
        for marker_id, quads in by_id.items():
            previous = self._tracks.get(marker_id, [])
            sightings = []
            for quad in quads:
                before = min(previous, key=lambda s: float(np.linalg.norm(s.predict(frame).mean(0) - quad.mean(0))),
                             default=None)
                velocity = np.zeros((4, 2)) if before is None else (quad - before.corners_px) / (frame - before.frame)
                sightings.append(_Sighting(frame, quad, velocity))
            self._tracks[marker_id] = sightings


def _aruco_parameters(values) -> cv2.aruco.DetectorParameters:
    params = cv2.aruco.DetectorParameters()
    for name, value in values.items():
        if name == "cornerRefinementMethod" and value == CORNER_REFINE_EDGES:
            value = cv2.aruco.CORNER_REFINE_NONE
        setattr(params, name, value)
    return params


def _same_marker(marker_id: int, corners: np.ndarray, found: list[tuple[int, np.ndarray]]) -> bool:
    return any(i == marker_id and float(np.max(np.abs(c - corners))) < 2.0 for i, c in found)


def _perimeter_px(corners: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))


def _area_px(corners: np.ndarray) -> float:
    x, y = corners[:, 0], corners[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


class _GrayPixels:
    """The grey levels of one frame, converted from BGR only where they are read.

    Between whole-frame searches a frame's regions cover a few per cent of it:
    converting only them (and the neighbourhoods of the markers found, for the edge
    refinement) saves most of the frame's colour conversion. A pixel's grey level is
    the same whichever box it is converted in."""

    def __init__(self, image: np.ndarray):
        self._source = np.asarray(image)
        if self._source.dtype != np.uint8:
            raise ValueError(f"image: expected 8-bit pixels (uint8), got {self._source.dtype}")
        if self._source.ndim == 3 and self._source.shape[2] == 1:
            self._source = self._source[:, :, 0]
        if not (self._source.ndim == 2 or (self._source.ndim == 3 and self._source.shape[2] in (3, 4))):
            raise ValueError(f"image: expected height x width (gray) or height x width x 3 (BGR), got shape "
                             f"{self._source.shape}")
        self.shape = self._source.shape[:2]
        self._whole = self._source if self._source.ndim == 2 else None
        self._canvas: np.ndarray | None = None
        self._converted: list[Region] = []

    def whole(self) -> np.ndarray:
        """The whole frame's grey levels."""
        if self._whole is None:
            self._whole = gray_image(self._source)
        return self._whole

    def crop(self, region: Region) -> np.ndarray:
        """The grey levels of `region`, also kept for around(); regions given to concurrent
        calls must not overlap."""
        if self._whole is not None:
            return self._whole[region.y0:region.y1, region.x0:region.x1]
        grey = gray_image(self._source[region.y0:region.y1, region.x0:region.x1])
        if self._canvas is None:
            self._canvas = np.empty(self.shape, np.uint8)
        self._canvas[region.y0:region.y1, region.x0:region.x1] = grey
        self._converted.append(region)
        return grey

    def around(self, corners: list[np.ndarray]) -> np.ndarray:
        """A frame-sized image whose grey levels are right near each of the markers
        (4x2 corners): within a quarter side and 8 px of its corners, beyond the reach
        of any edge band or corner window (elsewhere undefined)."""
        if self._whole is not None:
            return self._whole
        height, width = self.shape
        for quad in corners:
            region = region_around(quad, _side_px(quad) / 4 + 8, width, height)
            # Nearly always inside the region it was found in, converted already.
            if region is not None and not any(_inside(region, done) for done in self._converted):
                self.crop(region)
        return self._canvas if self._canvas is not None else self.whole()


def _inside(region: Region, other: Region) -> bool:
    return other.x0 <= region.x0 and other.y0 <= region.y0 and region.x1 <= other.x1 and region.y1 <= other.y1
