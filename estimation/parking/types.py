"""The parking smoother's options and results (skygraph.estimation.parking.smoother):
frozen dataclasses over read-only numpy arrays, no gtsam.

Frames (the contract's map frame): the ground plane z = 0, origin at the
vehicle origin (rear-axle midpoint on the ground) in the first frame given, x
along the vehicle's forward axis, y to its left, z up; metres, radians.
Covariances of the car are of (x m, y m, yaw rad); of a spot corner, of its
map (x, y), m^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from skygraph.common import frozen_array
from skygraph.estimation.types import CONVERGED, MAX_ITERATIONS, MotionNoise, SmootherOptions


@dataclass(frozen=True)
class ParkingOptions:
    """Noise, robustness and stopping rules of the parking smoother."""

    marker_sigma_px: float = 0.03
    """Roof-marker corner 1-sigma per axis, pixels, at a perimeter of
    `full_quality_perimeter_px`, scaled as sqrt(full / perimeter) (an edge fit's
    error falls as the root of the edge pixels it fits) and never below
    `marker_sigma_floor_px`. The default is the corner error of the edge-fit
    refinement (skygraph.frontend.corners) on the simulator's video, not the
    paving smoother's 0.5 px * 160 / perimeter, which would overstate it, and
    every distance's std with it, many times."""
    full_quality_perimeter_px: float = 72.0
    marker_sigma_floor_px: float = 0.01
    """No roof-marker corner is stated sharper than this (compression, printing)."""
    corner_bias_sigma_px: float = 0.05
    """1-sigma of each spot corner's own detection bias, pixels of the video: the part of
    its error that is the same in every frame that sees it (worn paint, a parked car's
    edge, one line's blur against another's), so that more frames do not shrink it. Not
    in the graph (the solve is unchanged); added to each corner's covariance, and so to
    every distance's std, at the ground size of a pixel where the corner was seen. A
    corner whose line's far edge was taken for its near one (a parked car over it) is
    off by more than this in every frame: one sigma per spot observation cannot size
    that; a per-corner quality from the detector would."""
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
