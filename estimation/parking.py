"""Factor-graph smoother of a parking manoeuvre (`skygraph park --method smoother`):
spot corners and the roof marker in, a spot map, the car's trajectory and
car-to-corner distances with their uncertainty out.

    result = smooth_parking(spots, markers, camera, vehicle, ParkingOptions())

Frames (the contract's map frame): the ground plane z = 0, origin at the
vehicle origin (rear-axle midpoint on the ground) in the first frame given, x
along the vehicle's forward axis, y to its left, z up; metres, radians.

The graph (factor families of skygraph.estimation.factors where they fit):

- a camera pose X(frame) (Pose3, map_T_cam, OpenCV axes) for every frame with
  a spot corner or the roof marker seen, joined by a random walk
  (factors.camera_walk);
- the car as a Pose3 E(0, frame) held planar on the ground (z = 0, roll and
  pitch 0, tight priors; x, y, yaw free) for every frame given, with a twist
  V(0, frame) (Vector6, body frame: rad/s then m/s) and white noise on
  acceleration between frames (factors.target_motion); a car rolls without
  slipping sideways, so every twist's lateral (and vertical) speed has a
  zero-mean prior of `lateral_speed_sigma_mps`: the rear axle's velocity points
  along the car. Pose3 rather than a lifted Pose2: the built-in C++ factors
  (WNOA motion, bearing-range, projection) then apply unchanged, and the planar
  priors cost three rows per frame;
- the roof marker's four corners P(0, frame, k) (Point3), tied to the car pose
  by BearingRangeFactor3D at their place in the vehicle frame (marker offset,
  marker_height, marker_yaw: vehicle_T_marker) to `marker_rigid_sigma_m`, each
  seen through GenericProjectionFactorCal3DS2;
- every spot corner S(4 i + k) (Point3, i the spot's rank among the spot ids
  seen) on the ground (prior z = 0 to `ground_sigma_m`), seen through the same
  projection factor with the real lens model (k3 and beyond folded into the
  measured pixels: factors.cal3ds2_pixels);
- the gauge: the first car pose at the identity, to `gauge_sigma`; the scale
  comes from the roof marker's size alone.

The camera's tilt about the ground's normal is weakly observed (a small marker
at 20 m shows almost no perspective), and a tilt warps the whole ground map
projectively, so each camera has an optional attitude prior
(`camera_tilt_sigma_rad`, None to leave it out): the gimbal holds the camera
pointing straight down, up to its wander and the lot's slope.

Distances: per frame, from the car origin to every mapped corner, in the
ground plane; the 1-sigma propagates the joint marginal covariance of the car
pose and the corner (gtsam.Marginals.jointMarginalCovariance, cross terms
included) through the distance's Jacobian. The cross terms matter: car and
corner are placed through the same cameras, so the map frame's own error (the
first car pose's yaw, the scale) largely cancels; leaving them out overstates
the std of a corner 8 m away several times.

Solve: the paving smoother's Levenberg-Marquardt loop (skygraph.estimation.smoother),
then gtsam.Marginals; the covariances are read from one joint marginal per
`covariance_chunk_frames` car poses with every corner.

Measured on the simulator (tests/test_parking_smoother.py: 960 px, 40 frames
over the whole 24 s manoeuvre, 0.3 px spot corners, ~0.23 px roof-marker
corners; two cores shared): distances over 0-10 m 1.1-1.5 cm RMS, the map's
shape 0.7-1.5 cm RMS, the map frame itself turned by the first pose's yaw error
(0.2-1 deg); without the tilt prior 4-6 cm RMS at 0.5 px. 300 frames at 25 fps
solve in 1.7 s (0.8 s of it covariances), 600 in 3.8 s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import S

from skygraph.common import frozen_array
from skygraph.frontend.types import (
    CameraModel, FrameDetections, FrameSpots, Target, Vehicle, diagonal_intersection,
)
from skygraph.estimation import checks, factors, keys, lm, noise
from skygraph.estimation.graph import camera_from_homography, homography_dlt, ray_plane
from skygraph.estimation.types import CONVERGED, DEGENERATE, FAILED, MAX_ITERATIONS, NO_DATA, MotionNoise, SmootherOptions

#: The car's index among "targets" in skygraph.estimation.keys (E, V, P keys).
_CAR = 0
#: Camera-walk and marker-corner keys follow skygraph.estimation.keys; spot corners are S(4 i + k).
_CORNERS = keys.CORNERS


# --------------------------------------------------------------------------------------
# Options and results


@dataclass(frozen=True)
class ParkingOptions:
    """Noise, robustness and stopping rules of the parking smoother."""

    marker_sigma_px: float = 0.03
    """Roof-marker corner 1-sigma per axis, pixels, at a perimeter of
    `full_quality_perimeter_px`, scaled as sqrt(full / perimeter) (an edge fit's
    error falls as the root of the edge pixels it fits) and never below
    `marker_sigma_floor_px`. Measured with the edge-fit refinement on the
    simulator's H.264 video (960 px, 72 px perimeter, 22 m): 0.016 px per axis
    RMS, 0.04 px p95; the thesis's 0.5 px * 160 / perimeter put it at 1.1 px,
    70 times over, and every distance's std with it."""
    full_quality_perimeter_px: float = 72.0
    marker_sigma_floor_px: float = 0.01
    """No roof-marker corner is stated sharper than this (compression, printing)."""
    corner_bias_sigma_px: float = 0.05
    """1-sigma of each spot corner's own detection bias, pixels of the video: the part of
    its error that is the same in every frame that sees it (worn paint, a parked car's
    edge, one line's blur against another's), so that more frames do not shrink it. Not
    in the graph (the solve is unchanged); added to each corner's covariance, and so to
    every distance's std, at the ground size of a pixel where the corner was seen. The
    simulator's video (960 px) shows a 0.05 px mean corner offset beside 0.11 px of
    noise per axis. Pooled over four simulated 5 fps flights (hover and follow, 20-24 m)
    the distance std then contains 75 % of the errors within 1 sigma, 93 % within 2
    (73 and 92 % without the term). The tails are a few corners a line's far edge
    placed (a parked car over the near one) 1-2 cm off in every frame: a per-corner
    quality from the detector would size them; one sigma per spot observation cannot."""
    robust_kernel: str = "huber"
    """M-estimator on every corner projection: huber, cauchy or none."""
    robust_k: float | None = None
    """Kernel threshold in sigmas; None: 1.345 (Huber) or 2.3849 (Cauchy)."""
    ground_sigma_m: float = 0.01
    """1-sigma of a spot corner's height about the ground plane (paint, crown)."""
    vehicle_height_sigma_m: float = 0.005
    """1-sigma of the car origin's height about the ground plane."""
    vehicle_tilt_sigma_rad: float = 0.005
    """Roll/pitch 1-sigma of the car about flat (suspension; the marker is 1.45 m up,
    so 5 mrad moves it 7 mm over the origin)."""
    lateral_speed_sigma_mps: float = 0.02
    """1-sigma of the rear axle's sideways (and vertical) speed: a car does not slip."""
    accel_psd_m2_s3: float = 1.0
    """Forward acceleration PSD of the car (white noise on acceleration), m^2/s^3."""
    yaw_accel_psd_rad2_s3: float = 0.05
    """Yaw acceleration PSD, rad^2/s^3."""
    max_speed_mps: float = 3.0
    """1-sigma of the prior on the car's first speed (parking is walking pace)."""
    camera_rotation_walk_rad_sqrt_s: float = 0.5
    """Random walk of the camera attitude between frames, rad per sqrt(second)."""
    camera_translation_walk_m_sqrt_s: float = 2.0
    """Random walk of the camera position between frames, m per sqrt(second)."""
    camera_tilt_sigma_rad: float | None = 0.01
    """1-sigma of each camera's roll/pitch about looking straight down the map's
    -z (a nadir gimbal: its wander plus the lot's slope); None: no such prior
    (an oblique camera)."""
    marker_rigid_sigma_m: float = 1e-3
    """1-sigma of each roof-marker corner about its place in the vehicle frame: a
    board on a cambered roof. Not the paving markers' 0.1 mm (noise.RIGID_SIGMA_M):
    ties that stiff against corners known to millimetres make every yaw step
    nonlinear (the tie's error grows as the square of the turn), and LM then
    crawls along the map's weakly held yaw at a damped step per iteration."""
    gauge_sigma: float = 1e-4
    """1-sigma (rad and m) of the first car pose about the map origin: tight, it
    defines the frame, yet far from GTSAM's Cholesky limits (noise.RIGID_SIGMA_M)."""
    max_distance_m: float | None = None
    """Report distances only to corners this close to the car (None: every mapped corner)."""
    max_iterations: int = 50
    relative_error_tol: float = 1e-7
    absolute_error_tol: float = 1e-9
    compute_covariance: bool = True
    """Recover covariances and distance sigmas (gtsam.Marginals); off for speed."""
    outlier_sigma: float = 5.0
    """A corner whose final residual exceeds this many sigmas counts as an outlier."""
    max_median_residual_sigma: float = 3.0
    """A solve whose median corner residual exceeds this many sigmas is FAILED."""
    covariance_chunk_frames: int = 8
    """Car frames per joint-marginal call (with every corner): fewer calls against
    larger dense blocks."""

    def __post_init__(self):
        positive = (
            "marker_sigma_px", "full_quality_perimeter_px", "marker_sigma_floor_px", "ground_sigma_m", "vehicle_height_sigma_m",
            "vehicle_tilt_sigma_rad", "lateral_speed_sigma_mps", "accel_psd_m2_s3", "yaw_accel_psd_rad2_s3",
            "max_speed_mps", "camera_rotation_walk_rad_sqrt_s", "camera_translation_walk_m_sqrt_s", "marker_rigid_sigma_m", "gauge_sigma",
            "outlier_sigma", "max_median_residual_sigma",
        )
        for name in positive:
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name}: expected a finite number > 0, got {value}")
        if not (self.corner_bias_sigma_px >= 0 and math.isfinite(self.corner_bias_sigma_px)):
            raise ValueError(f"corner_bias_sigma_px: expected a finite number >= 0, got {self.corner_bias_sigma_px}")
        for name in ("camera_tilt_sigma_rad", "max_distance_m", "robust_k"):
            value = getattr(self, name)
            if value is not None and not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name}: expected None or a finite number > 0, got {value}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if self.covariance_chunk_frames < 1:
            raise ValueError(f"covariance_chunk_frames: expected >= 1, got {self.covariance_chunk_frames}")
        self.smoother_options()  # checks robust_kernel

    def smoother_options(self) -> SmootherOptions:
        """The shared settings in the paving smoother's options, for skygraph.estimation.noise
        and skygraph.estimation.factors."""
        motion = MotionNoise(self.accel_psd_m2_s3, self.yaw_accel_psd_rad2_s3, self.max_speed_mps)
        return SmootherOptions(
            pixel_sigma_px=self.marker_sigma_px, full_quality_perimeter_px=self.full_quality_perimeter_px,
            robust_kernel=self.robust_kernel, robust_k=self.robust_k,
            camera_rotation_walk_rad_sqrt_s=self.camera_rotation_walk_rad_sqrt_s,
            camera_translation_walk_m_sqrt_s=self.camera_translation_walk_m_sqrt_s,
            motion_noise=(("vehicle", motion),), max_iterations=self.max_iterations,
            relative_error_tol=self.relative_error_tol, absolute_error_tol=self.absolute_error_tol,
        )


def marker_corner_sigma_px(perimeter_px: float, options: ParkingOptions) -> float:
    """The 1-sigma per axis stated with each roof-marker corner of a detection of
    this perimeter (pixels of the video)."""
    scaled = options.marker_sigma_px * math.sqrt(options.full_quality_perimeter_px / max(perimeter_px, 1.0))
    return max(options.marker_sigma_floor_px, scaled)


@dataclass(frozen=True)
class VehicleState:
    """The car in one frame, map frame."""

    frame: int
    stamp_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    """Forward axis from map x, counter-clockwise seen from above."""
    covariance: np.ndarray | None
    """3x3 of (x m, y m, yaw rad); None when covariances were not computed."""
    observed: bool
    """The roof marker was seen in this frame (False: bridged by the motion model)."""

    def __post_init__(self):
        if self.covariance is not None:
            object.__setattr__(self, "covariance", frozen_array(self.covariance, (3, 3), "covariance", finite=False))

    @property
    def std(self) -> np.ndarray:
        """1-sigma of (x m, y m, yaw rad); NaN when not computed."""
        return np.full(3, np.nan) if self.covariance is None else np.sqrt(np.diag(self.covariance))


@dataclass(frozen=True)
class SpotCorner:
    """One inner corner of one spot as the whole flight maps it."""

    spot_id: int
    """The frontend's own spot id."""
    corner: int
    """0 entrance-left, 1 entrance-right, 2 back-right, 3 back-left."""
    map_xy: np.ndarray
    """Position on the ground, map frame, metres."""
    covariance: np.ndarray | None
    """2x2 of map_xy, m^2; None when not computed."""
    frames_seen: int

    def __post_init__(self):
        object.__setattr__(self, "map_xy", frozen_array(self.map_xy, (2,), "map_xy", finite=False))
        if self.covariance is not None:
            object.__setattr__(self, "covariance", frozen_array(self.covariance, (2, 2), "covariance", finite=False))

    @property
    def std_m(self) -> np.ndarray:
        return np.full(2, np.nan) if self.covariance is None else np.sqrt(np.diag(self.covariance))


@dataclass(frozen=True)
class CornerDistances:
    """Distances from the car origin to spot corners, one row per (frame, corner),
    in frame order then map order: distances.csv of the contract. Read-only arrays."""

    frame: np.ndarray
    stamp_ns: np.ndarray
    spot_id: np.ndarray
    corner: np.ndarray
    distance_m: np.ndarray
    """In the ground plane, metres."""
    std_m: np.ndarray
    """1-sigma, metres; NaN when covariances were not computed."""

    def __post_init__(self):
        n = len(np.ravel(self.frame))
        for name, dtype in (("frame", np.int64), ("stamp_ns", np.int64), ("spot_id", np.int64), ("corner", np.int64),
                            ("distance_m", np.float64), ("std_m", np.float64)):
            array = np.array(getattr(self, name), dtype=dtype).ravel()
            if len(array) != n:
                raise ValueError(f"{name}: expected {n} rows, got {len(array)}")
            array.setflags(write=False)
            object.__setattr__(self, name, array)

    def __len__(self) -> int:
        return len(self.frame)


@dataclass(frozen=True)
class ParkingCamera:
    """The smoothed camera of one frame."""

    frame: int
    stamp_ns: int
    map_T_cam: np.ndarray
    """4x4, OpenCV camera axes to the map frame."""
    corners_seen: int
    """Spot corners seen in this frame."""
    marker_seen: bool
    reprojection_rms_px: float
    """RMS residual of every corner (spots and marker) seen in this frame, pixels."""

    def __post_init__(self):
        object.__setattr__(self, "map_T_cam", frozen_array(self.map_T_cam, (4, 4), "map_T_cam", finite=False))


_EMPTY_DISTANCES = dict(frame=(), stamp_ns=(), spot_id=(), corner=(), distance_m=(), std_m=())


@dataclass(frozen=True)
class ParkingResult:
    """A batch solve of one parking flight: how it ended, and what it found."""

    status: str
    """CONVERGED, MAX_ITERATIONS, DEGENERATE, NO_DATA or FAILED (skygraph.estimation.types)."""
    reason: str
    iterations: int = 0
    initial_error: float = float("nan")
    final_error: float = float("nan")
    vehicle: tuple[VehicleState, ...] = ()
    """One per frame given, from the first to the last, in frame order."""
    corners: tuple[SpotCorner, ...] = ()
    """Every spot corner seen, ordered by spot id then corner."""
    distances: CornerDistances = field(default_factory=lambda: CornerDistances(**_EMPTY_DISTANCES))
    cameras: tuple[ParkingCamera, ...] = ()
    """One per frame with a spot corner or the roof marker seen."""
    corner_observations: int = 0
    marker_observations: int = 0
    outlier_corners: int = 0
    """Corners (spot or marker) left more than outlier_sigma sigmas from their projection."""
    duplicate_spots: int = 0
    """Spot ids seen twice in one frame (the later ones left out)."""
    timings_s: tuple[tuple[str, float], ...] = ()

    @property
    def ok(self) -> bool:
        return self.status in (CONVERGED, MAX_ITERATIONS)


# --------------------------------------------------------------------------------------
# Keys


def spot_corner_key(spot_index: int, corner: int) -> int:
    """S(4 i + k): corner k of the spot of rank i among the spot ids seen (Point3, map frame)."""
    if not 0 <= corner < _CORNERS:
        raise ValueError(f"corner: expected 0..3, got {corner}")
    return S(_CORNERS * int(spot_index) + int(corner))


def vehicle_pose_key(frame: int) -> int:
    return keys.target_pose_key(_CAR, frame)


def vehicle_twist_key(frame: int) -> int:
    return keys.target_velocity_key(_CAR, frame)


# --------------------------------------------------------------------------------------
# The problem


@dataclass(frozen=True)
class _Sighting:
    """One corner (spot or roof marker) in one frame."""

    frame: int
    key: int
    """The corner's Point3 key."""
    pixel: np.ndarray
    """Measured pixel remapped for gtsam.Cal3DS2."""
    ideal: np.ndarray
    """Undistorted point on the normalised image plane z = 1."""
    sigma_px: float
    is_marker: bool


@dataclass(frozen=True)
class _Problem:
    camera: CameraModel
    vehicle: Vehicle
    frames: tuple[int, ...]
    """Every frame given, sorted: each has a car state."""
    stamps_ns: dict[int, int]
    camera_frames: tuple[int, ...]
    marker_frames: tuple[int, ...]
    spot_corners: tuple[tuple[int, int], ...]
    """(spot_id, corner) of every spot corner seen, sorted; S keys by rank of spot id."""
    corner_keys: dict[tuple[int, int], int]
    sightings: tuple[_Sighting, ...]
    duplicate_spots: int

    def vehicle_T_marker(self) -> gtsam.Pose3:
        v = self.vehicle
        return gtsam.Pose3(gtsam.Rot3.Yaw(math.radians(v.marker_yaw_deg)),
                           np.array([v.marker_offset_m[0], v.marker_offset_m[1], v.marker_height_m]))

    def marker_corners_vehicle(self) -> np.ndarray:
        """4x3 roof-marker corners in the vehicle frame, OpenCV order."""
        T = self.vehicle_T_marker()
        return np.array([T.transformFrom(c) for c in factors.marker_corners_local(self.vehicle.marker_size_m)])


def _index(spots: Sequence[FrameSpots], markers: Sequence[FrameDetections], camera: CameraModel, vehicle: Vehicle,
           options: ParkingOptions) -> _Problem:
    stamps: dict[int, int] = {}
    for item in (*spots, *markers):
        previous = stamps.setdefault(int(item.frame), int(item.stamp_ns))
        if previous != int(item.stamp_ns):
            raise ValueError(f"frame {item.frame}: expected one stamp_ns, got {previous} and {item.stamp_ns}")
    frames = tuple(sorted(stamps))
    ordered = [stamps[f] for f in frames]
    if any(b <= a for a, b in zip(ordered, ordered[1:])):
        raise ValueError("stamp_ns: expected times increasing with the frame index")

    raw_spots: list[tuple[int, int, int, np.ndarray, float]] = []  # frame, spot_id, corner, pixel, sigma
    duplicates = 0
    for frame_spots in spots:
        seen_ids: set[int] = set()
        for observation in frame_spots.spots:
            if observation.spot_id in seen_ids:
                duplicates += 1
                continue
            seen_ids.add(observation.spot_id)
            for corner, pixel in zip(observation.corner_index, observation.corners_px):
                raw_spots.append((int(frame_spots.frame), int(observation.spot_id), corner, pixel, observation.sigma_px))
    spot_ids = sorted({s for _, s, _, _, _ in raw_spots})
    rank = {s: i for i, s in enumerate(spot_ids)}
    corners = sorted({(s, c) for _, s, c, _, _ in raw_spots})
    corner_keys = {(s, c): spot_corner_key(rank[s], c) for s, c in corners}

    sightings: list[_Sighting] = []
    if raw_spots:
        pixels = np.array([p for _, _, _, p, _ in raw_spots])
        remapped, ideal = factors.cal3ds2_pixels(camera, pixels), factors.undistort_normalised(camera, pixels)
        for (frame, spot_id, corner, _, sigma), uv, xy in zip(raw_spots, remapped, ideal):
            sightings.append(_Sighting(frame, corner_keys[(spot_id, corner)], uv, xy, float(sigma), False))
    marker_frames = []
    for frame_markers in markers:
        detection = frame_markers.by_id().get(vehicle.marker_id)
        if detection is None:
            continue
        marker_frames.append(int(frame_markers.frame))
        sigma = marker_corner_sigma_px(detection.perimeter_px, options)
        remapped = factors.cal3ds2_pixels(camera, detection.corners_px)
        ideal = factors.undistort_normalised(camera, detection.corners_px)
        for k in range(_CORNERS):
            key = keys.target_corner_key(_CAR, frame_markers.frame, k)
            sightings.append(_Sighting(int(frame_markers.frame), key, remapped[k], ideal[k], sigma, True))
    camera_frames = tuple(sorted({s.frame for s in sightings}))
    return _Problem(camera, vehicle, frames, stamps, camera_frames, tuple(sorted(marker_frames)), tuple(corners),
                    corner_keys, tuple(sightings), duplicates)


# --------------------------------------------------------------------------------------
# Initial guess


def _planar(x: float, y: float, yaw: float) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Yaw(float(yaw)), np.array([float(x), float(y), 0.0]))


def _nadir_camera(map_xy: np.ndarray, height_m: float, yaw_rad: float) -> gtsam.Pose3:
    """A camera at height_m over map_xy looking straight down, image top along yaw."""
    down = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # image x right of the heading
    return gtsam.Pose3(gtsam.Rot3.Yaw(float(yaw_rad)).compose(gtsam.Rot3(down)),
                       np.array([map_xy[0], map_xy[1], height_m]))


def _car_from_marker(map_T_cam: gtsam.Pose3, marker_ideal: np.ndarray, problem: _Problem) -> tuple[float, float, float] | None:
    """(x, y, yaw) of the car: the marker's corner rays meet the roof plane."""
    hits = ray_plane(map_T_cam, marker_ideal, problem.vehicle.marker_height_m)
    if hits is None:
        return None
    x_axis = (hits[1] - hits[0]) + (hits[2] - hits[3])
    yaw = float(np.arctan2(x_axis[1], x_axis[0])) - math.radians(problem.vehicle.marker_yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = problem.vehicle.marker_offset_m
    centre = hits.mean(axis=0)
    return float(centre[0] - (c * ox - s * oy)), float(centre[1] - (s * ox + c * oy)), yaw


def _anchor_camera(marker_ideal: np.ndarray, problem: _Problem) -> gtsam.Pose3:
    """The camera of the first frame with the roof marker, the car at the origin,
    taken as looking straight down: the marker's tilt, and so a homography's, is
    lost in the corner noise at drone range (tens of degrees off at 20 px a side),
    while its size gives the range and its x axis the heading. The solve finds the
    actual tilt."""
    c = np.asarray(marker_ideal)
    side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    height = problem.vehicle.marker_size_m / max(side, 1e-9) + problem.vehicle.marker_height_m
    # A nadir camera of heading h shows a map direction at angle psi as the image
    # direction (sin(h - psi), -cos(h - psi)).
    a = (c[1] - c[0]) + (c[2] - c[3])
    map_T_marker = problem.vehicle_T_marker()
    heading = factors.yaw_of(map_T_marker) + math.atan2(a[0], -a[1])
    camera = _nadir_camera(np.zeros(2), height, heading)
    # Then shift it so that the marker centre's ray meets the marker.
    ray = camera.rotation().rotate(np.append(diagonal_intersection(c), 1.0))
    offset = ray[:2] / -ray[2] * (height - problem.vehicle.marker_height_m)
    return _nadir_camera(map_T_marker.translation()[:2] - offset, height, heading)


def _initial_values(problem: _Problem) -> gtsam.Values:
    """Cameras and corners frame by frame outwards from the first frame with the roof
    marker (the anchor, its car at the origin): a camera from the homography of
    >= 4 corners already placed (else the previous frame's camera), new corners
    where their rays meet the ground; the whole guess rescaled to the markers'
    sizes; the car where the marker's rays meet the roof plane, interpolated
    between sightings; then moved into the map frame."""
    by_frame: dict[int, list[_Sighting]] = {}
    for s in problem.sightings:
        by_frame.setdefault(s.frame, []).append(s)
    markers = {f: np.array([s.ideal for s in seen if s.is_marker]) for f, seen in by_frame.items()}
    markers = {f: m for f, m in markers.items() if len(m) == _CORNERS}
    anchor = problem.marker_frames[0]
    ordered = [f for f in problem.camera_frames if f >= anchor] + [f for f in reversed(problem.camera_frames) if f < anchor]

    cameras: dict[int, gtsam.Pose3] = {}
    corners: dict[int, np.ndarray] = {}
    previous = anchor
    for frame in ordered:
        if frame == anchor:
            cameras[frame] = _anchor_camera(markers[anchor], problem)
        else:
            if frame < anchor < previous:
                previous = anchor  # the backward sweep starts at the anchor again
            placed = [s for s in by_frame[frame] if not s.is_marker and s.key in corners]
            pose = None
            if len(placed) >= 4:
                H = homography_dlt(np.array([corners[s.key][:2] for s in placed]), np.array([s.ideal for s in placed]))
                pose = camera_from_homography(H, 0.0) if H is not None else None
            cameras[frame] = pose if pose is not None else cameras[previous]
        for s in by_frame[frame]:
            if not s.is_marker and s.key not in corners:
                hit = ray_plane(cameras[frame], s.ideal[None, :], 0.0)
                if hit is not None:
                    corners[s.key] = hit[0]
        previous = frame
    for key in problem.corner_keys.values():
        # A corner whose every ray misses the ground: under the first camera.
        corners.setdefault(key, np.array([*cameras[problem.camera_frames[0]].translation()[:2], 0.0]))
    # The sweep inherits the anchor frame's scale, one marker's size; every frame's
    # marker gives it again. Left to LM, a scale error of a few per cent crawls
    # out at a damped step per iteration (all variables move together).
    scale = _scale_correction(problem, cameras, markers)
    cameras = {f: gtsam.Pose3(c.rotation(), scale * c.translation()) for f, c in cameras.items()}
    corners = {key: scale * c for key, c in corners.items()}
    cars = {anchor: (0.0, 0.0, 0.0)}
    for frame in markers:
        car = _car_from_marker(cameras[frame], markers[frame], problem) if frame != anchor else None
        if car is not None:
            cars[frame] = car

    # The sweep's frame has the car at the origin in the anchor frame; the map's is the first frame's.
    poses = _interpolated_cars(problem, cars)
    map_T_anchor = poses[problem.frames[0]].inverse()
    values = gtsam.Values()
    for frame in problem.camera_frames:
        values.insert(keys.camera_key(frame), map_T_anchor.compose(cameras[frame]))
    for key, point in corners.items():
        values.insert(key, map_T_anchor.transformFrom(np.array([point[0], point[1], 0.0])))
    poses = {f: map_T_anchor.compose(p) for f, p in poses.items()}
    local = problem.marker_corners_vehicle()
    for frame in problem.frames:
        values.insert(vehicle_pose_key(frame), poses[frame])
    for frame, twist in _twists(problem, poses).items():
        values.insert(vehicle_twist_key(frame), twist)
    for frame in problem.marker_frames:
        for corner_index, corner in enumerate(local):
            values.insert(keys.target_corner_key(_CAR, frame, corner_index), poses[frame].transformFrom(corner))
    return values


def _scale_correction(problem: _Problem, cameras: dict[int, gtsam.Pose3], markers: dict[int, np.ndarray]) -> float:
    """Factor on the guess's lengths about the anchor car: the median over frames of
    (range from the marker's size + roof height) / the camera's height."""
    ratios = []
    for frame, corners in markers.items():
        side = float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))
        height = cameras[frame].translation()[2]
        if side > 0 and height > problem.vehicle.marker_height_m:
            ratios.append((problem.vehicle.marker_size_m / side + problem.vehicle.marker_height_m) / height)
    return float(np.median(ratios)) if ratios else 1.0


def _interpolated_cars(problem: _Problem, cars: dict[int, tuple[float, float, float]]) -> dict[int, gtsam.Pose3]:
    placed = sorted(cars)
    t = np.array([problem.stamps_ns[f] for f in placed], dtype=float)
    states = np.array([cars[f] for f in placed])
    states[:, 2] = np.unwrap(states[:, 2])
    poses = {}
    for frame in problem.frames:
        stamp = float(problem.stamps_ns[frame])
        x, y, yaw = (float(np.interp(stamp, t, states[:, i])) for i in range(3))
        poses[frame] = _planar(x, y, yaw)
    return poses


def _twists(problem: _Problem, poses: dict[int, gtsam.Pose3]) -> dict[int, np.ndarray]:
    frames = problem.frames
    twists = {}
    for f0, f1 in zip(frames, frames[1:]):
        dt = (problem.stamps_ns[f1] - problem.stamps_ns[f0]) * 1e-9
        twist = gtsam.Pose3.Logmap(poses[f0].between(poses[f1])) / dt
        twist[[0, 1, 4, 5]] = 0.0  # planar, no slip
        twists[f0] = twist
    twists[frames[-1]] = twists[frames[-2]] if len(frames) > 1 else np.zeros(6)
    return twists


# --------------------------------------------------------------------------------------
# The graph, one family at a time


def _gauge(problem: _Problem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    model = gtsam.noiseModel.Isotropic.Sigma(6, options.gauge_sigma)
    graph.add(gtsam.PriorFactorPose3(vehicle_pose_key(problem.frames[0]), gtsam.Pose3(), model))
    return graph


def _vehicle_planar(problem: _Problem, initial: gtsam.Values, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """The car stays on the ground, level: z = 0 and roll, pitch 0 in the map frame."""
    graph = gtsam.NonlinearFactorGraph()
    height = gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.FREE_SIGMA, noise.FREE_SIGMA, options.vehicle_height_sigma_m]))
    tilt = gtsam.noiseModel.Diagonal.Sigmas(np.array([options.vehicle_tilt_sigma_rad, options.vehicle_tilt_sigma_rad,
                                                      noise.FREE_SIGMA]))
    for frame in problem.frames:
        key = vehicle_pose_key(frame)
        yaw = factors.yaw_of(initial.atPose3(key))
        graph.add(gtsam.PoseTranslationPrior3D(key, np.zeros(3), height))
        graph.add(gtsam.PoseRotationPrior3D(key, gtsam.Rot3.Yaw(yaw), tilt))
    return graph


def _vehicle_motion(problem: _Problem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """White noise on acceleration between the car's states, and no sideslip."""
    target = Target("vehicle", problem.vehicle.marker_id, problem.vehicle.marker_height_m,
                    problem.vehicle.marker_size_m, kind="vehicle")
    stamps = [problem.stamps_ns[f] for f in problem.frames]
    graph = factors.target_motion(_CAR, target, problem.frames, stamps, options.smoother_options())
    s = options.lateral_speed_sigma_mps
    rate = s / max(problem.vehicle.length_m, 1.0)  # roll and pitch rates: the same speed at the car's ends
    no_slip = gtsam.noiseModel.Diagonal.Sigmas(np.array([rate, rate, noise.FREE_SIGMA, noise.FREE_SIGMA, s, s]))
    for frame in problem.frames:
        graph.add(gtsam.PriorFactorVector(vehicle_twist_key(frame), np.zeros(6), no_slip))
    return graph


def _roof_marker(problem: _Problem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """Each frame's marker corners at their place on the roof: bearing and range
    from the car origin, to marker_rigid_sigma_m in every direction."""
    graph = gtsam.NonlinearFactorGraph()
    local = problem.marker_corners_vehicle()
    sigma = options.marker_rigid_sigma_m
    for frame in problem.marker_frames:
        for k, corner in enumerate(local):
            distance = float(np.linalg.norm(corner))
            model = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma / distance, sigma / distance, sigma]))
            graph.add(gtsam.BearingRangeFactor3D(vehicle_pose_key(frame), keys.target_corner_key(_CAR, frame, k),
                                                 gtsam.Unit3(corner), distance, model))
    return graph


def _ground(problem: _Problem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    model = gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.FREE_SIGMA, noise.FREE_SIGMA, options.ground_sigma_m]))
    for key in problem.corner_keys.values():
        graph.add(gtsam.PriorFactorPoint3(key, np.zeros(3), model))
    return graph


def _projections(problem: _Problem, options: ParkingOptions) -> tuple[gtsam.NonlinearFactorGraph, list[_Sighting]]:
    """Every corner sighting through the lens; the sightings in factor order."""
    graph = gtsam.NonlinearFactorGraph()
    calibration = factors.cal3ds2(problem.camera)
    smoother_options = options.smoother_options()
    models: dict[float, gtsam.noiseModel.Base] = {}
    for s in problem.sightings:
        model = models.get(s.sigma_px)
        if model is None:
            model = models[s.sigma_px] = noise.corner_noise(s.sigma_px, smoother_options)
        graph.add(gtsam.GenericProjectionFactorCal3DS2(s.pixel, model, keys.camera_key(s.frame), s.key, calibration))
    return graph, list(problem.sightings)


def _camera_priors(problem: _Problem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """Random walk between cameras; optionally each looking straight down."""
    stamps = [problem.stamps_ns[f] for f in problem.camera_frames]
    graph = factors.camera_walk(problem.camera_frames, stamps, options.smoother_options())
    if options.camera_tilt_sigma_rad is not None:
        for frame in problem.camera_frames:
            graph.add(_nadir_factor(keys.camera_key(frame), options.camera_tilt_sigma_rad))
    return graph


def _nadir_factor(camera_key: int, sigma_rad: float) -> gtsam.NonlinearFactor:
    """The optical axis (camera +z) along the map's -z to sigma_rad per axis, the
    heading left free: map -z, seen from the camera, is its +z."""
    model = gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad)
    return gtsam.AttitudeFactorPose3(camera_key, gtsam.Unit3(np.array([0.0, 0.0, -1.0])), model,
                                     gtsam.Unit3(np.array([0.0, 0.0, 1.0])))


def _build(problem: _Problem, initial: gtsam.Values, options: ParkingOptions) -> tuple[gtsam.NonlinearFactorGraph, int, list[_Sighting]]:
    """The whole graph; the index of its first projection factor and the sightings in order."""
    graph = gtsam.NonlinearFactorGraph()
    for part in (_gauge(problem, options), _vehicle_planar(problem, initial, options), _vehicle_motion(problem, options),
                 _roof_marker(problem, options), _ground(problem, options), _camera_priors(problem, options)):
        graph.push_back(part)
    first = graph.size()
    projections, order = _projections(problem, options)
    graph.push_back(projections)
    return graph, first, order


# --------------------------------------------------------------------------------------
# Solve


def smooth_parking(
    spots: Sequence[FrameSpots],
    markers: Sequence[FrameDetections],
    camera: CameraModel,
    vehicle: Vehicle,
    options: ParkingOptions = ParkingOptions(),
) -> ParkingResult:
    """Smooth one parking flight. `spots` and `markers` are the frontend's per-frame
    observations (the same frames or not; a frame in either gets a car state).
    Expected failures are a status and a reason, not an exception."""
    started = time.perf_counter()
    problem = _index(spots, markers, camera, vehicle, options)
    counts = dict(corner_observations=sum(not s.is_marker for s in problem.sightings),
                  marker_observations=len(problem.marker_frames), duplicate_spots=problem.duplicate_spots)
    if not problem.marker_frames:
        return ParkingResult(NO_DATA, f"roof marker {vehicle.marker_id} never seen: nothing places the car or gives "
                             "the scale", **counts)
    if not problem.corner_keys:
        return ParkingResult(NO_DATA, "no spot corner seen: nothing on the ground to map", **counts)

    initial = _initial_values(problem)
    graph, first, order = _build(problem, initial, options)
    built = time.perf_counter()
    initial_error = graph.error(initial)
    outcome = lm.optimise(graph, initial, options.smoother_options())
    status, reason, values, iterations = outcome.status, outcome.reason, outcome.values, outcome.iterations
    optimised = time.perf_counter()
    timings = [("build", built - started), ("optimise", optimised - built)]
    if values is None:
        return ParkingResult(status, reason, iterations, initial_error, timings_s=tuple(timings), **counts)

    covariances = None
    if options.compute_covariance:
        try:
            covariances = _covariances(gtsam.Marginals(graph, values), problem, values, options)
        except RuntimeError as error:
            status = DEGENERATE
            reason = checks.covariance_failure(checks.first_line(error))
    residuals = np.array([_residual_px(graph.at(first + i), values) for i in range(len(order))])
    sigmas = residuals / np.array([s.sigma_px for s in order])
    failure = checks.median_residual_failure(
        sigmas, options.max_median_residual_sigma, f"after {iterations} iterations",
        "a wrong local minimum or inconsistent data (camera model, vehicle.yaml or spot tracking)")
    if failure is not None:
        status, reason = FAILED, failure
    timings.append(("covariance", time.perf_counter() - optimised))
    return ParkingResult(
        status=status, reason=reason, iterations=iterations, initial_error=initial_error,
        final_error=graph.error(values), vehicle=_vehicle_states(problem, values, covariances),
        corners=_corner_states(problem, values, covariances), distances=_distances(problem, values, covariances, options),
        cameras=_camera_states(problem, values, order, residuals),
        outlier_corners=int(np.sum(sigmas > options.outlier_sigma)), timings_s=tuple(timings), **counts,
    )


def _residual_px(factor, values) -> float:
    try:
        return float(np.linalg.norm(factor.unwhitenedError(values)))
    except RuntimeError:  # behind the camera
        return float("inf")


@dataclass(frozen=True)
class _Covariances:
    car: dict[int, np.ndarray]
    """frame -> 6x6 of the car pose (Pose3 tangent)."""
    corner: dict[int, np.ndarray]
    """S key -> 3x3 of the corner (map axes)."""
    distance_std: np.ndarray
    """(car frames x corners in problem.corner_keys order) 1-sigma of the distance, m."""


def _covariances(marginals: gtsam.Marginals, problem: _Problem, values: gtsam.Values,
                 options: ParkingOptions) -> _Covariances:
    """Joint marginals of a chunk of car poses with every corner at a time (one
    Bayes-tree query per chunk instead of one per key); RuntimeError when the
    system is singular or a block is not finite."""
    corner_keys = list(problem.corner_keys.values())
    points = np.array([values.atPoint3(k)[:2] for k in corner_keys])
    bias = _corner_bias_variance(problem, values, options)
    car_cov: dict[int, np.ndarray] = {}
    corner_cov: dict[int, np.ndarray] = {}
    std = np.empty((len(problem.frames), len(corner_keys)))
    chunk = options.covariance_chunk_frames
    for start in range(0, len(problem.frames), chunk):
        frames = problem.frames[start : start + chunk]
        car_keys = [vehicle_pose_key(f) for f in frames]
        dims = {k: 6 for k in car_keys} | {k: 3 for k in corner_keys}
        offsets, at = {}, 0
        for key in sorted(dims):  # a JointMarginal's full matrix is in key order
            offsets[key] = at
            at += dims[key]
        full = marginals.jointMarginalCovariance(car_keys + corner_keys).fullMatrix()
        if not np.all(np.isfinite(full)):
            raise RuntimeError(f"non-finite joint covariance of frames {frames[0]}..{frames[-1]}")
        xy = np.concatenate([np.arange(offsets[k], offsets[k] + 2) for k in corner_keys])
        for k in corner_keys:  # each corner's own detection bias, independent of every other state
            a = offsets[k]
            full[a : a + 2, a : a + 2] += bias[k] * np.eye(2)
        if not corner_cov:
            corner_cov = {k: full[offsets[k] : offsets[k] + 3, offsets[k] : offsets[k] + 3] for k in corner_keys}
        for j, (frame, key) in enumerate(zip(frames, car_keys)):
            a = offsets[key]
            car_cov[frame] = full[a : a + 6, a : a + 6]
            std[start + j] = _distance_std(values.atPose3(key), points, full[a + 3 : a + 6, a + 3 : a + 6],
                                           full[a + 3 : a + 6, xy], full[np.ix_(xy, xy)])
    return _Covariances(car_cov, corner_cov, std)


def _corner_bias_variance(problem: _Problem, values: gtsam.Values, options: ParkingOptions) -> dict[int, float]:
    """S key -> variance (m^2, per ground axis) of the corner's detection bias: the bias
    in pixels at the mean ground size of a pixel over the frames that saw it (camera
    height over the ground / focal length)."""
    focal = float(np.sqrt(problem.camera.camera_matrix[0, 0] * problem.camera.camera_matrix[1, 1]))
    heights = {f: max(values.atPose3(keys.camera_key(f)).translation()[2], 0.0) for f in problem.camera_frames}
    size: dict[int, list[float]] = {}
    for s in problem.sightings:
        if not s.is_marker:
            size.setdefault(s.key, []).append(heights[s.frame] / focal)
    return {k: (options.corner_bias_sigma_px * float(np.mean(size.get(k, [0.0])))) ** 2
            for k in problem.corner_keys.values()}


def _distance_std(pose: gtsam.Pose3, points: np.ndarray, cov_tt: np.ndarray, cov_tp: np.ndarray,
                  cov_pp: np.ndarray) -> np.ndarray:
    """1-sigma of d_n = |p_n - c| for every corner n. With u_n the unit vector from
    the car origin c to p_n and dt the car's translation perturbation in its body
    axes (Pose3 tangent 3..5), dd_n = u_n . dp_n + a_n . dt, a_n = -R_xy^T u_n; so
    var = a' S_tt a + 2 a' S_tp u + u' S_pp u, cross terms included.
    cov_tp is 3 x 2N and cov_pp 2N x 2N, the corners' x, y in order."""
    delta = points - pose.translation()[:2]
    length = np.linalg.norm(delta, axis=1)
    u = delta / np.maximum(length, 1e-12)[:, None]
    a = -u @ pose.rotation().matrix()[:2, :]  # N x 3
    n = len(points)
    cross = cov_tp.reshape(3, n, 2)
    blocks = cov_pp.reshape(n, 2, n, 2)[np.arange(n), :, np.arange(n), :]  # N x 2 x 2
    var = (np.einsum("ni,ij,nj->n", a, cov_tt, a) + 2 * np.einsum("ni,inj,nj->n", a, cross, u)
           + np.einsum("ni,nij,nj->n", u, blocks, u))
    return np.where(length > 1e-9, np.sqrt(np.maximum(var, 0.0)), np.nan)


def _xy_yaw_jacobian(pose: gtsam.Pose3) -> np.ndarray:
    """3x6: (x, y, yaw) in the map from the Pose3 tangent (rotation, translation; body axes)."""
    R = pose.rotation().matrix()
    J = np.zeros((3, 6))
    J[:2, 3:] = R[:2, :]
    J[2, :3] = R[2, :]
    return J


def _vehicle_states(problem: _Problem, values: gtsam.Values, covariances: _Covariances | None) -> tuple[VehicleState, ...]:
    observed = set(problem.marker_frames)
    states = []
    for frame in problem.frames:
        pose = values.atPose3(vehicle_pose_key(frame))
        cov = None
        if covariances is not None:
            J = _xy_yaw_jacobian(pose)
            cov = J @ covariances.car[frame] @ J.T
        x, y, _ = pose.translation()
        states.append(VehicleState(frame, problem.stamps_ns[frame], float(x), float(y), factors.yaw_of(pose), cov,
                                   frame in observed))
    return tuple(states)


def _corner_states(problem: _Problem, values: gtsam.Values, covariances: _Covariances | None) -> tuple[SpotCorner, ...]:
    seen: dict[int, int] = {}
    for s in problem.sightings:
        if not s.is_marker:
            seen[s.key] = seen.get(s.key, 0) + 1
    states = []
    for (spot_id, corner), key in problem.corner_keys.items():
        cov = covariances.corner[key][:2, :2] if covariances is not None else None
        states.append(SpotCorner(spot_id, corner, values.atPoint3(key)[:2], cov, seen[key]))
    return tuple(states)


def _distances(problem: _Problem, values: gtsam.Values, covariances: _Covariances | None,
               options: ParkingOptions) -> CornerDistances:
    """Every (frame, corner) distance in the ground plane, frame order then map order."""
    ids = list(problem.corner_keys)
    points = np.array([values.atPoint3(k)[:2] for k in problem.corner_keys.values()])
    cars = np.array([values.atPose3(vehicle_pose_key(f)).translation()[:2] for f in problem.frames])
    distance = np.linalg.norm(points[None, :, :] - cars[:, None, :], axis=2)
    std = covariances.distance_std if covariances is not None else np.full_like(distance, np.nan)
    keep = np.ones_like(distance, dtype=bool) if options.max_distance_m is None else distance <= options.max_distance_m
    rows, columns = np.nonzero(keep)
    frames = np.array(problem.frames)[rows]
    return CornerDistances(
        frame=frames, stamp_ns=[problem.stamps_ns[f] for f in frames],
        spot_id=[ids[i][0] for i in columns], corner=[ids[i][1] for i in columns],
        distance_m=distance[rows, columns], std_m=std[rows, columns],
    )


def _camera_states(problem: _Problem, values: gtsam.Values, order: list[_Sighting], residuals: np.ndarray) -> tuple[ParkingCamera, ...]:
    squared: dict[int, list[float]] = {}
    corners_seen: dict[int, int] = {}
    for s, r in zip(order, residuals):
        squared.setdefault(s.frame, []).append(r * r)
        if not s.is_marker:
            corners_seen[s.frame] = corners_seen.get(s.frame, 0) + 1
    markers = set(problem.marker_frames)
    return tuple(
        ParkingCamera(frame, problem.stamps_ns[frame], values.atPose3(keys.camera_key(frame)).matrix(),
                      corners_seen.get(frame, 0), frame in markers, float(np.sqrt(np.mean(squared[frame]))))
        for frame in problem.camera_frames
    )
