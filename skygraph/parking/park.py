"""The `park` pipeline: video -> roof marker, spots, ids and the scale method per frame (pass 1)
-> solve -> contract files and run.mcap.

1. `park_frames` streams the video once. Per frame: the roof marker
   (skygraph.frontend.markers; its corners from the sides' edges, which a 17 px marker
   needs: OpenCV's subpix leaves its perimeter 2-6 % short), the scale method's
   view of the frame (skygraph.frontend.vehicle_pose.scale_frame: height from the
   perimeter law, pixels per metre on the ground, the vehicle origin in the
   image), the thesis's pre-processing with the car masked, spot corners
   (skygraph.frontend.spots), ids (skygraph.frontend.spot_tracking) and, for the homography
   tracker, the ground homography to a keyframe (skygraph.frontend.homography, SIFT, the
   car masked). The car is then placed in the map: the first frame with the
   marker defines it; later, a rigid fit of the corners it sees (in its own
   frame, the scale method) to the same corners already mapped, else the ground
   homography chained from the keyframe. The frame's corners go into the map
   (skygraph.frontend.spot_tracking.SpotMap, means over the frames). It keeps a
   `FrameRecord` a frame (a few kB), never an image; Ctrl-C ends it early with
   what it has.
2. `solve_park`: `scale` is what pass 1 measured. `smoother` hands the
   per-frame observations (FrameSpots, FrameDetections) to
   skygraph.estimation.parking.smoother.smooth_parking; a failed solve, an interrupted run or a
   Ctrl-C during the solve falls back to scale, and says so.
3. `write_outputs` (spots.csv, vehicle.csv, distances.csv), `summary` and
   skygraph.logs.park (run.mcap) read only the records and the ParkSolution.

Distances of the scale method, per frame: for each corner seen, the thesis's
measurement in the image (pixels from the vehicle origin to the corner,
divided by the ground's pixels per metre: no perspective, no tilt); for each
corner mapped before but not seen now, the distance in the map from the car's
pose there. `std` is empty: the thesis's MAE-based figures (Table 3.1) are
errors over a flight, not a per-measurement sigma. `seen` (1 or 0) says which.

Undistortion: as in the thesis's pre-processing, the whole frame is undistorted
before spots are looked for (skygraph.frontend.preprocess.WorkingView); the roof marker's
perimeter is taken from its undistorted corners. The scale method's error
sources stay: one scale for the whole (assumed nadir) view, the camera height
from a marker under 20 pixels wide at 960 px, and the spots' nominal geometry
nowhere used for the distances.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Iterable

import numpy as np

from skygraph.frontend.homography import (
    HomographyConfig, HomographyFailure, equipment_mask, ground_features, ground_homography,
)
from skygraph.frontend.preprocess import PreprocessConfig, WorkingView, preprocess
from skygraph.frontend.spot_tracking import (
    SpotMap, SpotTracker, TrackerConfig, fit_rigid, match_to_map, merge_same_spot, proper_outline, to_plane,
)
from skygraph.frontend.spots import SpotDetectorConfig, SpotGeometry, detect_spots
from skygraph.frontend.types import CameraModel, FrameDetections, FrameSpots, SpotObservation, Vehicle
from skygraph.frontend.vehicle_pose import (
    PerimeterLaw, ScaleFrame, car_box_corners, marker_perimeter_px, scale_car_outline_px, scale_frame,
)
from skygraph.frames import Detector, Frame, ImageStore
from skygraph.outputs import write_csv, write_json
from skygraph.timing import Stopwatch, Timing

METHODS = ("scale", "smoother")
SPOT_COLUMNS = ("spot_id", "corner", "x", "y", "frames_seen")
VEHICLE_COLUMNS = ("t", "frame", "x", "y", "yaw")
DISTANCE_COLUMNS = ("t", "frame", "spot_id", "corner", "distance", "std", "seen")

# How the car was placed in the map in a frame.
PLACED_FIRST = "first"
"""The frame that defines the map (the first with the roof marker)."""
PLACED_MAP = "map"
"""Rigid fit of the corners seen to the same corners already mapped."""
PLACED_HOMOGRAPHY = "homography"
"""The ground homography chained from the keyframe."""
NOT_PLACED = "none"


@dataclass(frozen=True)
class ParkOptions:
    method: str = "scale"
    """scale (the thesis's pixel-per-centimetre method) or smoother (skygraph.estimation.parking.smoother)."""
    geometry: SpotGeometry = field(default_factory=SpotGeometry)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    detector: SpotDetectorConfig | None = None
    """None: the defaults with `geometry`."""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    homography: HomographyConfig = field(default_factory=lambda: HomographyConfig(method="sift"))
    working_width_px: int = 1920
    """Spots are found on frames downscaled to this width (never upscaled)."""
    law: PerimeterLaw | None = None
    """Equation 3.1 for this camera; None: the ideal pinhole's (4 * marker size * focal length, b = 1)."""
    corner_sigma_px: float = 0.15
    """1-sigma stated with each spot corner coordinate (SpotObservation.sigma_px), pixels of
    the video. Measured on the simulator's 960 px hover: 0.11 px per axis RMS, 0.27 px
    p95 (distance); a little over the RMS for the heavier tails (corners by parked cars,
    which the smoother's Huber kernel takes care of)."""
    keyframe_min_inliers: int = 120
    """A new homography keyframe when the current one shares fewer SIFT inliers with the frame."""
    min_frames_seen: int = 3
    """Spots seen in fewer frames are left out of the outputs and the smoother (in runs of
    at least twice as many frames)."""
    localise_outlier_m: float = 0.15
    """Corners off by more than this in the car's rigid fit to the map are left out of it."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if self.working_width_px < 64:
            raise ValueError(f"working_width_px: expected at least 64, got {self.working_width_px}")
        if not self.corner_sigma_px > 0:
            raise ValueError(f"corner_sigma_px: expected > 0, got {self.corner_sigma_px}")
        if self.min_frames_seen < 1:
            raise ValueError(f"min_frames_seen: expected at least 1, got {self.min_frames_seen}")
        if self.keyframe_min_inliers < 4:
            raise ValueError(f"keyframe_min_inliers: expected at least 4, got {self.keyframe_min_inliers}")

    @property
    def spot_detector(self) -> SpotDetectorConfig:
        return self.detector if self.detector is not None else SpotDetectorConfig(geometry=self.geometry)


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """What pass 1 keeps of one frame."""

    frame: int
    stamp_ns: int
    markers: FrameDetections
    """The roof marker (pixels of the video) and ids rejected."""
    spots: FrameSpots
    """Spot corners with their ids, pixels of the video (what the smoother reads)."""
    scale: ScaleFrame | None
    """The scale method's view (working pixels), None without the roof marker."""
    placed: str
    """How the car was placed: PLACED_FIRST, PLACED_MAP, PLACED_HOMOGRAPHY or NOT_PLACED."""
    vehicle_xy_yaw: tuple[float, float, float] | None
    """The vehicle origin (m) and heading (rad) in the map frame, scale method."""
    corners_map: dict[tuple[int, int], tuple[float, float]]
    """(spot id, corner) -> map x, y of each corner seen here, metres."""
    distances: tuple[tuple[int, int, float, bool], ...]
    """(spot id, corner, metres, seen here) for every corner seen or mapped, scale method."""
    car_outline_px: tuple[np.ndarray, ...]
    """The car's silhouettes, pixels of the video (for the log)."""
    origin_px: np.ndarray | None
    """The vehicle origin on the ground, pixels of the video (for the log)."""
    fit_rms_m: float = float("nan")
    """RMS residual of the car's rigid fit to the map (PLACED_MAP)."""
    homography: str = ""
    """ok, failed: why, or '' when none was computed."""
    map_so_far: tuple[tuple[int, int, float, float], ...] = ()
    """The map after this frame, (spot id, corner, x, y), on frames whose image is logged."""
    timings_s: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class ParkRun:
    records: tuple[FrameRecord, ...]
    frame_rate_hz: float
    timing: Timing
    map_spots: tuple[tuple[int, int, float, float, int], ...]
    """The scale method's final map: (spot id, corner, x, y, frames seen)."""
    partial: bool = False
    skipped_before_marker: int = 0
    """Frames read before the roof marker was first seen (the map frame starts at it)."""
    homography_failures: int = 0
    keyframes: int = 0

    @property
    def frames_read(self) -> int:
        return len(self.records) + self.skipped_before_marker


# ---------------------------------------------------------------------------
# pass 1


class _Keyframe:
    """The homography tracker's reference frame: its image, features and map transform."""

    def __init__(self, frame: int, image: np.ndarray, mask: np.ndarray, features, map_H_working: np.ndarray):
        self.frame, self.image, self.mask, self.features = frame, image, mask, features
        self.map_H_working = map_H_working


def car_mask_radius_marker_sizes(vehicle: Vehicle) -> float:
    """The disc about the roof marker that covers the whole car (skygraph.frontend.homography.equipment_mask),
    in marker sizes: the farthest bumper corner from the marker centre, and half a metre."""
    corners = car_box_corners(vehicle)[:4, :2]
    reach = float(np.max(np.linalg.norm(corners - np.asarray(vehicle.marker_offset_m), axis=1)))
    return (reach + 0.5) / vehicle.marker_size_m


def park_frames(frames: Iterable[Frame], detector: Detector, camera: CameraModel, vehicle: Vehicle,
                options: ParkOptions, frame_rate_hz: float, total_frames: int | None = None,
                images: ImageStore | None = None) -> ParkRun:
    """Pass 1 (see the module docstring). An `images` with a `record` method (a
    skygraph.parking.journal.ParkJournal) gets every FrameRecord as it is made. Ctrl-C
    stops it: the run so far comes back with partial=True."""
    from tqdm import tqdm

    journal = getattr(images, "record", None)
    state = _PassState(camera, vehicle, options)
    records: list[FrameRecord] = []
    clock = Stopwatch()
    partial = False
    progress = tqdm(total=total_frames or None, unit="frame", desc="park", file=sys.stderr, disable=None,
                    dynamic_ncols=True)
    try:
        for video_frame in frames:
            logged = images is not None and images.offer(video_frame.frame, video_frame.stamp_ns, video_frame.image)
            record = state.frame(video_frame, detector, logged)
            if record is not None:
                if journal is not None:
                    journal(record)
                records.append(record)
            progress.update(1)
            if len(records) % 25 == 0:
                progress.set_postfix(spots=len(state.map), placed=f"{state.placed}/{len(records)}", refresh=False)
    except KeyboardInterrupt:
        partial = True
    finally:
        progress.close()
        close = getattr(frames, "close", None)
        if close is not None:
            close()
    return ParkRun(tuple(records), frame_rate_hz, clock.read(), state.map_rows(), partial, state.skipped,
                   state.homography_failures, state.keyframes)


class _PassState:
    """Pass 1's memory between frames: the tracker, the map, the keyframe, the last car."""

    def __init__(self, camera: CameraModel, vehicle: Vehicle, options: ParkOptions):
        self.camera, self.vehicle, self.options = camera, vehicle, options
        self.view = WorkingView(camera, options.working_width_px)
        self.law = options.law or PerimeterLaw.pinhole(camera, vehicle.marker_size_m)
        self.detector_config = options.spot_detector
        self.tracker = SpotTracker(options.tracker)
        self.map = SpotMap()
        self.key: _Keyframe | None = None
        self.previous_map_H_working: np.ndarray | None = None
        self.previous_outline: list[np.ndarray] = []
        self.gsd_m: float | None = None
        self.skipped = 0
        self.placed = 0
        self.homography_failures = 0
        self.keyframes = 0
        self.started = False
        # Working pixels of the view from undistorted pixels of the video (same K): p_w = W p.
        self._working_H_ideal = self.view.camera.camera_matrix @ np.linalg.inv(camera.camera_matrix)
        self._mask_radius = car_mask_radius_marker_sizes(vehicle)

    def map_rows(self) -> tuple[tuple[int, int, float, float, int], ...]:
        return tuple((s.spot_id, c, float(p[0]), float(p[1]), s.observations[c])
                     for s in self.map.spots() for c, p in s.corners_m.items())

    def frame(self, video_frame: Frame, detector: Detector, logged: bool) -> FrameRecord | None:
        """One frame through the steps of the module docstring; None before the roof marker first shows."""
        stages: list[tuple[str, float]] = []
        tick = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal tick
            now = time.perf_counter()
            stages.append((name, now - tick))
            tick = now

        image, frame, stamp_ns = video_frame.image, int(video_frame.frame), int(video_frame.stamp_ns)
        found = detector.detect(image, frame, stamp_ns, (self.vehicle.marker_id,))
        marker = found.by_id().get(self.vehicle.marker_id)
        lap("marker")
        if marker is None and not self.started:
            self.skipped += 1
            return None
        self.started = True

        scale, outline = self._scale(marker)
        ground = preprocess(self.view.undistort(image), self.gsd_m, self.options.preprocess, self.view.valid, outline)
        # A folded outline (lines of a spot's two ends taken for one) is no spot: kept out of the map.
        detections = [d for d in detect_spots(ground, self.detector_config).spots if proper_outline(d.outline_px)]
        lap("spots")
        predicted, homography_status, inliers = self._predict(image, frame, found)
        lap("homography")
        placed, map_T_vehicle, fit_rms = self._place(detections, scale, predicted)
        map_H_working = predicted if map_T_vehicle is None else map_T_vehicle @ scale.vehicle_H_image
        # From here on each detection is numbered as the map numbers its spot.
        ids, detections = self._ids(frame, detections, map_H_working)
        lap("track")
        observations, corners_map = self._observe(ids, detections, map_H_working)
        vehicle_pose = None
        distances: tuple = ()
        if map_T_vehicle is not None:
            vehicle_pose = (float(map_T_vehicle[0, 2]), float(map_T_vehicle[1, 2]),
                            float(math.atan2(map_T_vehicle[1, 0], map_T_vehicle[0, 0])))
            distances = self._distances(ids, detections, scale, vehicle_pose)
            self.placed += 1
        self._keep_keyframe(image, frame, found, inliers, map_H_working)
        lap("map")

        snapshot = ()
        if logged:
            snapshot = tuple((s.spot_id, c, float(p[0]), float(p[1])) for s in self.map.spots()
                             for c, p in s.corners_m.items())
        return FrameRecord(
            frame=frame, stamp_ns=stamp_ns, markers=found, spots=FrameSpots(frame, stamp_ns, tuple(observations)),
            scale=scale, placed=placed, vehicle_xy_yaw=vehicle_pose, corners_map=corners_map, distances=distances,
            car_outline_px=tuple(self.view.to_input(o) for o in outline),
            origin_px=None if scale is None else self.view.to_input(scale.origin_px[None, :])[0],
            fit_rms_m=fit_rms, homography=homography_status, map_so_far=snapshot, timings_s=tuple(stages),
        )

    def _scale(self, marker) -> tuple[ScaleFrame | None, list[np.ndarray]]:
        """The scale method's view of the frame and the car's silhouettes to mask (the last
        frame's without the marker: the car moves little in a frame, and no mask is worse)."""
        if marker is None:
            return None, self.previous_outline
        scale = scale_frame(self.view.to_working(marker.corners_px), marker_perimeter_px(marker, self.camera),
                            self.law, self.vehicle, self.view.camera, self.view.working_per_input_px())
        self.gsd_m = scale.gsd_m
        self.previous_outline = scale_car_outline_px(scale, self.vehicle)
        return scale, self.previous_outline

    def _predict(self, image: np.ndarray, frame: int, found: FrameDetections):
        """(map_H_working predicted through the ground homography to the keyframe, its
        status, its inlier count); (None, ...) without a keyframe or when it fails."""
        if self.options.tracker.method != "homography" or self.key is None:
            return None, "", None
        mask = equipment_mask(image.shape, found.markers, (self.vehicle.marker_id,), self._mask_radius)
        result = ground_homography(self.key.image, image, self.key.mask, mask, self.options.homography,
                                   frame_a=self.key.frame, frame_b=frame, camera=self.camera,
                                   features_a=self.key.features)
        if isinstance(result, HomographyFailure):
            self.homography_failures += 1
            return None, f"failed: {result.reason}", None
        W = self._working_H_ideal
        key_H_frame = W @ np.linalg.inv(result.b_H_a) @ np.linalg.inv(W)
        return self.key.map_H_working @ key_H_frame, "ok", result.inlier_count

    def _place(self, detections, scale: ScaleFrame | None, predicted: np.ndarray | None):
        """(how, map_T_vehicle 3x3 or None, the fit's rms m) of the car in this frame."""
        if scale is None:
            return NOT_PLACED, None, float("nan")
        if self.previous_map_H_working is None and len(self.map) == 0:
            return PLACED_FIRST, np.eye(3), float("nan")
        guess = predicted if predicted is not None else self.previous_map_H_working
        map_T_vehicle, fit_rms = self._localise(detections, scale, guess)
        if map_T_vehicle is not None:
            return PLACED_MAP, map_T_vehicle, fit_rms
        if predicted is not None:
            return PLACED_HOMOGRAPHY, _vehicle_through(predicted, scale), float("nan")
        return NOT_PLACED, None, float("nan")

    def _ids(self, frame: int, detections, map_H_working: np.ndarray | None) -> tuple[list[int], list]:
        """(ids, the detections numbered as the map numbers their spots, one per spot), by where
        their corners lie: in the map (homography) or in the image between frames (centre);
        ([], []) without a plane."""
        if self.options.tracker.method == "homography":
            plane = map_H_working if map_H_working is not None else self.previous_map_H_working
        else:
            # Working pixels to metres, v flipped: a right-handed top view like the map's.
            plane = np.diag([self.gsd_m, -self.gsd_m, 1.0])
        if plane is None:
            return [], []
        tracked = merge_same_spot(self.tracker.track(frame, detections, plane))
        return [t.spot_id for t in tracked], [t.spot for t in tracked]

    def _observe(self, ids, detections, map_H_working: np.ndarray | None):
        """The frame's SpotObservations (pixels of the video) and, with a map transform,
        its corners added to the map: (observations, {(id, corner): map x, y})."""
        observations, corners_map = [], {}
        for spot_id, detection in zip(ids, detections):
            observations.append(SpotObservation(spot_id, detection.corner_index,
                                                self.view.to_input(detection.corners_px),
                                                self.options.corner_sigma_px))
            if map_H_working is not None:
                mapped = to_plane(map_H_working, detection.corners_px)
                self.map.add(spot_id, detection.corner_index, mapped)
                for c, p in zip(detection.corner_index, mapped):
                    corners_map[(spot_id, c)] = (float(p[0]), float(p[1]))
        return observations, corners_map

    def _distances(self, ids, detections, scale: ScaleFrame, vehicle_pose) -> tuple:
        """(spot id, corner, m, seen) for every corner seen (measured in the image, the
        thesis's way) and every other corner mapped (from the car's pose in the map)."""
        rows, seen = [], set()
        for spot_id, detection in zip(ids, detections):
            for c, p in zip(detection.corner_index, scale.to_vehicle(detection.corners_px)):
                rows.append((spot_id, c, float(np.hypot(*p)), True))
                seen.add((spot_id, c))
        origin = np.array(vehicle_pose[:2])
        for mapped in self.map.spots():
            for c, p in mapped.corners_m.items():
                if (mapped.spot_id, c) not in seen:
                    rows.append((mapped.spot_id, c, float(np.linalg.norm(p - origin)), False))
        return tuple(sorted(rows, key=lambda row: (row[0], row[1])))

    def _keep_keyframe(self, image, frame: int, found: FrameDetections, inliers: int | None,
                       map_H_working: np.ndarray | None) -> None:
        """The frame becomes the homography keyframe when the old one shares too little ground with it."""
        if map_H_working is None:
            return
        self.previous_map_H_working = map_H_working
        if self.options.tracker.method != "homography":
            return
        if self.key is None or inliers is None or inliers < self.options.keyframe_min_inliers:
            mask = equipment_mask(image.shape, found.markers, (self.vehicle.marker_id,), self._mask_radius)
            self.key = _Keyframe(frame, image.copy(), mask, ground_features(image, mask, self.options.homography),
                                 map_H_working)
            self.keyframes += 1

    def _localise(self, detections, scale: ScaleFrame, guess: np.ndarray | None):
        """map_T_vehicle (3x3) from the corners seen that the map already holds, matched
        by position (through `guess`, the frame's predicted map transform) or, without
        one, not at all; (None, nan) with fewer than three such corners."""
        if guess is None:
            return None, float("nan")
        src, dst = [], []
        tol = self.options.tracker.gate_m
        known = [(s.spot_id, c, p) for s in self.map.spots() for c, p in s.corners_m.items()]
        if not known:
            return None, float("nan")
        known_points = np.array([p for _, _, p in known])
        known_corner = np.array([c for _, c, _ in known])
        for detection in detections:
            # Either end first: the detector may read a spot from its other end in this view.
            predicted = to_plane(guess, detection.corners_px)
            in_vehicle = scale.to_vehicle(detection.corners_px)
            rows = match_to_map(predicted, detection.corner_index, known_points, known_corner, 0.5 * tol)
            for k, p_vehicle in zip(rows, in_vehicle):
                if k is not None:
                    src.append(p_vehicle)
                    dst.append(known_points[k])
        fit = fit_rigid(src, dst, self.options.localise_outlier_m)
        if fit is None:
            return None, float("nan")
        return fit.matrix, fit.rms_m


def _vehicle_through(map_H_working: np.ndarray, scale: ScaleFrame) -> np.ndarray:
    """map_T_vehicle (3x3) of the vehicle origin and heading seen in the image, carried
    into the map by a ground transform."""
    origin = to_plane(map_H_working, scale.origin_px[None, :])[0]
    step = np.array([math.cos(scale.heading_rad), -math.sin(scale.heading_rad)]) * scale.px_per_m
    ahead = to_plane(map_H_working, (scale.origin_px + step)[None, :])[0]
    yaw = math.atan2(ahead[1] - origin[1], ahead[0] - origin[0])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, origin[0]], [s, c, origin[1]], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------
# solve


@dataclass(frozen=True, eq=False)
class ParkSolution:
    """What the outputs and the log show: the car, the map and the distances of one method."""

    requested: str
    label: str
    """The method whose numbers these are (scale after a fallback)."""
    vehicle: tuple[tuple[int, int, float, float, float], ...]
    """(frame, stamp_ns, x, y, yaw) for each frame with the car placed."""
    spots: tuple[tuple[int, int, float, float, int], ...]
    """(spot id, corner, x, y, frames seen), by id then corner."""
    distances: tuple[tuple[int, int, int, int, float, float, int], ...]
    """(frame, stamp_ns, spot id, corner, metres, 1-sigma m or NaN, seen 1/0)."""
    fallback_reason: str = ""
    details: dict = field(default_factory=dict)
    corner_covariances: dict = field(default_factory=dict)
    interrupted: bool = False
    """True when Ctrl-C or SIGTERM stopped the smoother's solve (the label is then scale)."""
    """(spot id, corner) -> 2x2 covariance of the mapped corner (map x, y; m^2), where the
    method states one (the smoother; run.mcap draws it as an ellipse)."""


def confirmed_spots(run: ParkRun, min_frames: int) -> set[int]:
    """Spot ids seen in at least `min_frames` frames (all of them in a run of fewer than
    twice that many frames): a spot seen once or twice is a passing false detection."""
    frames: dict[int, int] = {}
    for r in run.records:
        for o in r.spots.spots:
            frames[o.spot_id] = frames.get(o.spot_id, 0) + 1
    if len(run.records) < 2 * min_frames:
        return set(frames)
    return {s for s, n in frames.items() if n >= min_frames}


def scale_solution(run: ParkRun, requested: str = "scale", reason: str = "", min_frames: int = 3,
                   interrupted: bool = False) -> ParkSolution:
    keep = confirmed_spots(run, min_frames)
    vehicle = tuple((r.frame, r.stamp_ns, *r.vehicle_xy_yaw) for r in run.records if r.vehicle_xy_yaw is not None)
    spots = tuple(row for row in sorted(run.map_spots) if row[0] in keep)
    distances = tuple((r.frame, r.stamp_ns, s, c, d, float("nan"), int(seen))
                      for r in run.records for s, c, d, seen in r.distances if s in keep)
    return ParkSolution(requested, "scale", vehicle, spots, distances, reason, interrupted=interrupted)


def solve_park(run: ParkRun, camera: CameraModel, vehicle: Vehicle,
               options: ParkOptions) -> tuple[ParkSolution, Timing]:
    """The method's solution of what pass 1 read (see the module docstring)."""
    clock = Stopwatch()

    def scale(reason: str = "", interrupted: bool = False) -> tuple[ParkSolution, Timing]:
        return scale_solution(run, options.method, reason, options.min_frames_seen, interrupted), clock.read()

    if options.method == "scale":
        return scale()
    if run.partial:
        return scale(f"interrupted after {run.frames_read} frames: the smoother is not run on a partial flight; "
                     "these are the scale method's")
    keep = confirmed_spots(run, options.min_frames_seen)
    spots = [replace(r.spots, spots=tuple(o for o in r.spots.spots if o.spot_id in keep)) for r in run.records]
    try:
        # Imported here, inside the try: a Ctrl-C during gtsam's import is one during the solve.
        from skygraph.estimation.parking.smoother import smooth_parking
        from skygraph.estimation.parking.types import ParkingOptions

        result = smooth_parking(spots, [r.markers for r in run.records], camera, vehicle, ParkingOptions())
    except KeyboardInterrupt:
        return scale("interrupted during the smoother's solve; these are the scale method's", interrupted=True)
    if not result.ok:
        return scale(f"smoother {result.status}: {result.reason}; these are the scale method's")
    seen = {(r.frame, o.spot_id, c) for r in run.records for o in r.spots.spots for c in o.corner_index}
    d = result.distances
    distances = tuple((int(f), int(t), int(s), int(c), float(m), float(sd), int((int(f), int(s), int(c)) in seen))
                      for f, t, s, c, m, sd in zip(d.frame, d.stamp_ns, d.spot_id, d.corner, d.distance_m, d.std_m))
    vehicle_rows = tuple((v.frame, v.stamp_ns, v.x_m, v.y_m, v.yaw_rad) for v in result.vehicle)
    spots = tuple((c.spot_id, c.corner, float(c.map_xy[0]), float(c.map_xy[1]), c.frames_seen) for c in result.corners)
    details = {"status": result.status, "reason": result.reason, "iterations": result.iterations,
               "initial_error": result.initial_error, "final_error": result.final_error,
               "corner_observations": result.corner_observations, "marker_observations": result.marker_observations,
               "outlier_corners": result.outlier_corners, "duplicate_spots": result.duplicate_spots,
               "timings_s": dict(result.timings_s)}
    covariances = {(int(c.spot_id), int(c.corner)): np.array(c.covariance) for c in result.corners
                   if c.covariance is not None}
    return ParkSolution(options.method, "smoother", vehicle_rows, spots, distances, "", details,
                        covariances), clock.read()


# ---------------------------------------------------------------------------
# outputs


def write_outputs(out_dir, solution: ParkSolution) -> None:
    """DIR/spots.csv, vehicle.csv and distances.csv of the contract (map frame, metres, radians)."""
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "spots.csv", SPOT_COLUMNS, solution.spots)
    write_csv(out / "vehicle.csv", VEHICLE_COLUMNS, ((t * 1e-9, f, x, y, yaw) for f, t, x, y, yaw in solution.vehicle))
    write_csv(out / "distances.csv", DISTANCE_COLUMNS,
              ((t * 1e-9, f, s, c, d, sd, seen) for f, t, s, c, d, sd, seen in solution.distances))


def summary(run: ParkRun, solution: ParkSolution, options: ParkOptions, timings: dict[str, Timing],
            sources: dict[str, str] | None = None, law: PerimeterLaw | None = None) -> dict:
    """summary.json: frames, spots, corners per frame, how the car was placed, timings."""
    records = run.records
    corners = np.array([sum(len(o.corner_index) for o in r.spots.spots) for r in records]) if records else np.zeros(0)
    spots = np.array([len(r.spots.spots) for r in records]) if records else np.zeros(0)
    placed: dict[str, int] = {}
    for r in records:
        placed[r.placed] = placed.get(r.placed, 0) + 1
    stages: dict[str, float] = {}
    for r in records:
        for name, seconds in r.timings_s:
            stages[name] = stages.get(name, 0.0) + seconds
    fits = [r.fit_rms_m for r in records if math.isfinite(r.fit_rms_m)]
    heights = [r.scale.height_m for r in records if r.scale is not None]
    wall = sum(t.wall_s for t in timings.values())

    def stats(values: np.ndarray) -> dict:
        if not len(values):
            return {"mean": None, "min": None, "max": None}
        return {"mean": round(float(np.mean(values)), 2), "min": int(np.min(values)), "max": int(np.max(values))}

    return {
        "method": options.method,
        "estimates_from": solution.label,
        **({"fallback": solution.fallback_reason} if solution.fallback_reason else {}),
        "partial": run.partial,
        **({"sources": sources} if sources else {}),
        "frames_read": run.frames_read,
        "frames_before_marker": run.skipped_before_marker,
        "frame_rate_hz": run.frame_rate_hz,
        "frames_with_marker": sum(r.scale is not None for r in records),
        "frames_with_vehicle": len(solution.vehicle),
        "vehicle_placed": placed,
        "spots_found": len({s for s, *_ in solution.spots}),
        "corners_mapped": len(solution.spots),
        "spots_per_frame": stats(spots),
        "corners_per_frame": stats(corners),
        "distance_rows": len(solution.distances),
        "tracker": options.tracker.method,
        "homography": ({"keyframes": run.keyframes, "failures": run.homography_failures}
                       if options.tracker.method == "homography" else None),
        "map_fit_rms_m_median": round(float(np.median(fits)), 4) if fits else None,
        "camera_height_above_marker_m": ({"mean": round(float(np.mean(heights)), 3),
                                          "min": round(float(np.min(heights)), 3),
                                          "max": round(float(np.max(heights)), 3)} if heights else None),
        "perimeter_law": None if law is None else {"a": law.a, "b": law.b, "r2": law.r2, "source": law.source},
        "spot_size_m": [options.geometry.width_m, options.geometry.depth_m],
        **({"solver": solution.details} if solution.details else {}),
        "stage_seconds": {name: round(seconds, 3) for name, seconds in stages.items()},
        "timings": {name: t.as_dict() for name, t in timings.items()},
        "wall_time_s": round(wall, 3),
        "frames_per_second_processed": round(run.frames_read / wall, 2) if wall > 0 else None,
    }


def write_summary(out_dir, data: dict) -> None:
    from pathlib import Path

    write_json(Path(out_dir) / "summary.json", data)
