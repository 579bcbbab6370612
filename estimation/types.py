"""The smoother's options and results: frozen dataclasses over numpy arrays (no gtsam).

Frames: site = local ENU (x east, y north, z up), metres. Camera axes
are OpenCV's (x right, y down, z along the optical axis); ``site_T_cam`` maps
camera coordinates to site coordinates. A marker's own frame has x to its
right, y to its top (as printed), z up out of its plane, origin at its centre.

Covariances of poses are in GTSAM's Pose3 tangent order, stated once here:
rotation (rad, about the body x, y, z axes) then translation (m, body axes),
for the perturbation ``T * Exp(xi)``. Translation covariances named
``cov_site_t_*`` are rotated into the site frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from skygraph.common import frozen_array
from skygraph.frontend.types import TARGET_KINDS, HomographyObservation

ROBUST_KERNELS = ("huber", "cauchy", "none")
HUBER_GPS_K = 2.0
"""Huber threshold of GPS factors, sigmas: looser than the corners' 1.345, as a
fix's sigma is the receiver's own guess and multipath errors have long tails."""

# SmootherResult.status values.
CONVERGED = "converged"
"""The relative or absolute error decrease fell below tolerance."""
MAX_ITERATIONS = "max_iterations"
"""Stopped at SmootherOptions.max_iterations; the estimate may still move."""
DEGENERATE = "degenerate"
"""The geometry does not fix the solution (see reason): the estimates are returned
but not to be trusted, with huge std or (singular system) no covariance."""
NO_DATA = "no_data"
"""Nothing to solve: no frames, or no feature marker ever seen."""
FAILED = "failed"
"""The optimiser stopped on an error (see reason)."""


@dataclass(frozen=True)
class MotionNoise:
    """White-noise-on-acceleration power spectral densities of one kind of equipment,
    in the marker's body frame (see skygraph.estimation.noise for where they come from)."""

    accel_psd_m2_s3: float
    """Horizontal acceleration PSD, m^2/s^3: velocity std grows as sqrt(q t)."""
    yaw_accel_psd_rad2_s3: float
    """Yaw acceleration PSD, rad^2/s^3."""
    max_speed_mps: float
    """1-sigma of the prior on the first velocity of a track, m/s."""

    def __post_init__(self):
        for name in ("accel_psd_m2_s3", "yaw_accel_psd_rad2_s3", "max_speed_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class SmootherOptions:
    """Noise, robustness and stopping rules of the batch smoother."""

    pixel_sigma_px: float = 0.5
    """Corner 1-sigma, pixels, for a marker whose perimeter is at least
    `full_quality_perimeter_px`."""
    full_quality_perimeter_px: float = 160.0
    """Below this perimeter (pixels) the corner sigma grows as full / perimeter:
    small markers have fewer edge pixels for the sub-pixel corner fit."""
    robust_kernel: str = "huber"
    """M-estimator on corner projections: huber, cauchy or none."""
    robust_k: float | None = None
    """Kernel threshold in sigmas; None: 1.345 (Huber) or 2.3849 (Cauchy), 95 %
    efficiency on Gaussian data."""
    feature_tilt_sigma_rad: float = 0.01
    """Roll/pitch 1-sigma of a feature marker about lying flat."""
    feature_yaw_sigma_rad: float = 10.0
    """Yaw 1-sigma of a feature marker: effectively free, the corners decide it."""
    target_height_sigma_m: float = 0.02
    """1-sigma of a target marker's height about Target.marker_height_m."""
    target_tilt_sigma_rad: float = 0.02
    """Roll/pitch 1-sigma of a target marker about flat (machines tilt a little on slopes)."""
    camera_rotation_walk_rad_sqrt_s: float = 0.5
    """Random walk of the camera attitude between frames, rad per sqrt(second)."""
    camera_translation_walk_m_sqrt_s: float = 2.0
    """Random walk of the camera position between frames, m per sqrt(second)
    (loose: a following drone moves several m/s; it only bridges frames without markers)."""
    motion_noise: tuple[tuple[str, MotionNoise], ...] | None = None
    """Per-kind overrides of skygraph.estimation.noise.DEFAULT_MOTION_NOISE."""
    motion_noise_scale: float = 1.0
    """Multiplies every acceleration PSD (and so the gap std by its square root)."""
    refine_intrinsics: bool = False
    """Estimate fx fy s cx cy k1 k2 p1 p2 (Cal3DS2) with a prior from the camera model."""
    intrinsics_sigma: tuple[float, ...] | None = None
    """1-sigma of that prior in Cal3DS2 order (fx fy s cx cy px, k1 k2 p1 p2);
    None: 1 % of f, 1e-3 px skew, 1 % of the width for cx cy, 0.02 k1 k2, 0.002 p1 p2."""
    max_iterations: int = 50
    relative_error_tol: float = 1e-5
    """LM stops when an iteration lowers the error by less than this fraction (a
    tighter tolerance moves the states by a negligible fraction of their sigma, at
    the cost of more iterations: scripts/bench_smoother.py)."""
    absolute_error_tol: float = 1e-9
    compute_covariance: bool = True
    """Recover marginal covariances (skygraph.estimation.covariance, exact as gtsam.Marginals); off for speed tests."""
    outlier_sigma: float = 5.0
    """A corner whose final residual exceeds this many sigmas is counted as an outlier."""
    gate_sigma: float | None = 10.0
    """A detection whose corners' RMS residual after the robust solve exceeds this many
    sigmas (and as many times the flight's median) is left out and the flight solved
    again (a misread id, a marker seen where it is not; skygraph.estimation.gate);
    None: no gating."""
    max_camera_rotation_std_rad: float = 0.1
    """A camera whose rotation std exceeds this marks the solve DEGENERATE."""
    max_median_residual_sigma: float = 3.0
    """A solve whose median corner residual exceeds this many sigmas is FAILED (for
    Gaussian noise the median of the 2-D residual is 1.18 sigma)."""
    ground_pixel_sigma_px: float = 1.0
    """1-sigma of each point of a ground-homography pair (distorted pixels, Huber)."""
    ground_max_pairs: int = 30
    """Point pairs used per ground homography (its spread subset, thinned evenly)."""
    ground_plane_z_m: float = 0.0
    """Height of the ground the homographies see (the road plane), site frame."""
    ground_relief_sigma_m: float = 0.02
    """1-sigma of a ground landmark about that plane (texture relief, crown, ruts)."""
    gps_robust_k: float = HUBER_GPS_K
    """Huber threshold of every GPS factor, in sigmas."""
    camera_gps_interval_s: float = 1.0
    """At most one drone fix per this interval is used: a consumer receiver's
    output at video rate is smooth, its errors correlated over seconds."""
    camera_gps_bias_sigma_m: tuple[float, float, float] = (3.0, 3.0, 30.0)
    """Prior 1-sigma (east, north, up) of the drone GPS's offset from the site
    frame: metres horizontally; tens of metres in height, where the fix's z is
    a barometric altitude with an unknown zero."""
    camera_gps_bias_walk_m_sqrt_s: tuple[float, float, float] = (0.1, 0.1, 0.05)
    """Random walk of that offset, m per sqrt(second) (GNSS errors wander over
    minutes, barometers drift with the weather)."""
    chunk_frames: int | None = 3000
    """A flight of more frames than this is solved as overlapping chunks of at most
    this many frames in time order (skygraph.estimation.chunking), so memory is bounded by the
    chunk, not the flight; None: always one solve over the whole flight."""
    chunk_overlap_frames: int = 300
    """Frames shared by consecutive chunks: the look-ahead of the states reported
    just before a hand-over (a chunk reports up to where the next one starts)."""

    def __post_init__(self):
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ValueError(f"robust_kernel: expected one of {', '.join(ROBUST_KERNELS)}, got {self.robust_kernel!r}")
        positive = (
            "pixel_sigma_px", "full_quality_perimeter_px", "feature_tilt_sigma_rad", "feature_yaw_sigma_rad",
            "target_height_sigma_m", "target_tilt_sigma_rad", "camera_rotation_walk_rad_sqrt_s",
            "camera_translation_walk_m_sqrt_s", "motion_noise_scale", "outlier_sigma", "max_camera_rotation_std_rad",
            "max_median_residual_sigma", "ground_pixel_sigma_px", "ground_relief_sigma_m", "gps_robust_k",
            "camera_gps_interval_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name}: expected a finite number > 0, got {value}")
        if self.robust_k is not None and not self.robust_k > 0:
            raise ValueError(f"robust_k: expected > 0 sigmas, got {self.robust_k}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if self.gate_sigma is not None and not (self.gate_sigma > 1 and math.isfinite(self.gate_sigma)):
            raise ValueError(f"gate_sigma: expected a finite number of sigmas > 1 or None, got {self.gate_sigma}")
        if self.intrinsics_sigma is not None and (
            len(self.intrinsics_sigma) != 9 or not all(s > 0 for s in self.intrinsics_sigma)
        ):
            raise ValueError(f"intrinsics_sigma: expected 9 positive sigmas, got {self.intrinsics_sigma}")
        if self.ground_max_pairs < 1:
            raise ValueError(f"ground_max_pairs: expected >= 1, got {self.ground_max_pairs}")
        if not math.isfinite(self.ground_plane_z_m):
            raise ValueError(f"ground_plane_z_m: expected a finite height, got {self.ground_plane_z_m}")
        for name in ("camera_gps_bias_sigma_m", "camera_gps_bias_walk_m_sqrt_s"):
            value = getattr(self, name)
            if len(value) != 3 or not all(v > 0 and math.isfinite(v) for v in value):
                raise ValueError(f"{name}: expected 3 finite sigmas > 0 (east, north, up), got {value}")
        if self.chunk_overlap_frames < 1:
            raise ValueError(f"chunk_overlap_frames: expected >= 1, got {self.chunk_overlap_frames}")
        if self.chunk_frames is not None and self.chunk_frames <= 2 * self.chunk_overlap_frames:
            raise ValueError(f"chunk_frames: expected more than twice chunk_overlap_frames "
                             f"({self.chunk_overlap_frames}) or None, got {self.chunk_frames}")
        for kind, _ in self.motion_noise or ():
            if kind not in TARGET_KINDS:
                raise ValueError(f"motion_noise: expected kinds among {', '.join(TARGET_KINDS)}, got {kind!r}")


@dataclass(frozen=True)
class GpsFixes:
    """Position fixes of one antenna, joined to video frames (skygraph.datasets.timejoin),
    in the site frame (ENU, metres). Arrays are read-only.

    A target's fixes: its rover's antenna, at `lever_arm_m` in the marker's own
    frame (x right, y to the marker's top, z up out of it; zero: the marker
    centre). The drone's: its receiver at `lever_arm_m` in the camera's axes
    (x right, y down, z along the optical axis; zero: the camera centre), with
    z the altitude the drone reports (barometric; its unknown zero is the z of
    the GPS bias)."""

    frames: np.ndarray
    """(N,) int, video frame of each fix, increasing."""
    site_t: np.ndarray
    """(N, 3) positions; a NaN z means no height (that axis is left free)."""
    sigma_m: np.ndarray
    """(N, 3) per-axis 1-sigma (east, north, up), metres."""
    lever_arm_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """(3,) the antenna in the body frame (the marker's, or the camera's), metres."""
    absolute: np.ndarray | None = None
    """(N,) bool, the drone's only: True for a fix that is absolute to centimetres (an RTK
    fixed or float solution, its height ellipsoidal): white noise at its sigma, no
    wandering bias (skygraph.estimation.gps_factors). None: all False (a consumer
    receiver and barometer)."""
    lever_arm_sigma_m: float = 0.0
    """1-sigma per axis of `lever_arm_m` as a prior, metres, for the absolute fixes (the
    antenna's offset is then estimated); 0: the lever arm is known."""

    def __post_init__(self):
        lever = np.array(self.lever_arm_m, dtype=np.float64).reshape(-1)
        if lever.shape != (3,) or not np.all(np.isfinite(lever)):
            raise ValueError(f"GPS fixes: expected a finite lever arm of 3 metres, got {self.lever_arm_m}")
        lever.setflags(write=False)
        object.__setattr__(self, "lever_arm_m", lever)
        if not (np.isfinite(self.lever_arm_sigma_m) and 0 <= self.lever_arm_sigma_m <= 10):
            raise ValueError(f"GPS fixes: expected a lever arm sigma of 0 to 10 metres, got {self.lever_arm_sigma_m}")
        frames = np.array(self.frames, dtype=np.int64).reshape(-1)
        site_t = np.array(self.site_t, dtype=np.float64).reshape(-1, 3)
        sigma = np.array(self.sigma_m, dtype=np.float64).reshape(-1, 3)
        absolute = (np.zeros(len(frames), dtype=bool) if self.absolute is None
                    else np.array(self.absolute, dtype=bool).reshape(-1))
        if not len(frames) == len(site_t) == len(sigma) == len(absolute):
            raise ValueError(f"GPS fixes: expected as many frames, positions, sigmas and absolute flags, got "
                             f"{len(frames)}, {len(site_t)}, {len(sigma)} and {len(absolute)}")
        absolute.setflags(write=False)
        object.__setattr__(self, "absolute", absolute)
        if np.any(np.diff(frames) <= 0):
            raise ValueError("GPS fixes: expected frames in increasing order, each once")
        if not np.all(np.isfinite(site_t[:, :2])):
            raise ValueError("GPS fixes: expected finite east and north (drop the frames without a fix)")
        if not np.all(np.isfinite(sigma) & (sigma > 0)):
            raise ValueError("GPS fixes: expected finite sigmas > 0")
        for name, value in (("frames", frames), ("site_t", site_t), ("sigma_m", sigma)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def from_frames(cls, frames, site_t, sigma_h_m, sigma_v_m) -> "GpsFixes":
        """From per-frame arrays as a join gives them (rows without east and north,
        the frames the join masked out, are dropped); sigma_h_m is the 1-sigma of
        each horizontal axis, sigma_v_m of the vertical (scalars or per row)."""
        site_t = np.array(site_t, dtype=np.float64).reshape(-1, 3)
        frames = np.array(frames, dtype=np.int64).reshape(-1)
        h = np.broadcast_to(np.asarray(sigma_h_m, dtype=np.float64), (len(site_t),))
        v = np.broadcast_to(np.asarray(sigma_v_m, dtype=np.float64), (len(site_t),))
        keep = np.all(np.isfinite(site_t[:, :2]), axis=1) & np.isfinite(h)
        return cls(frames[keep], site_t[keep], np.column_stack([h, h, v])[keep])

    def subset(self, keep: np.ndarray) -> "GpsFixes":
        """The fixes where `keep` (a boolean mask or indices), the lever arm kept."""
        return GpsFixes(self.frames[keep], self.site_t[keep], self.sigma_m[keep], self.lever_arm_m,
                        self.absolute[keep], self.lever_arm_sigma_m)

    @property
    def has_lever_arm(self) -> bool:
        return bool(np.any(self.lever_arm_m != 0))

    def __len__(self) -> int:
        return len(self.frames)


@dataclass(frozen=True)
class SmootherAids:
    """What the smoother may use besides the markers: each aid optional, all of
    them on the frames of the flight given (skygraph.estimation.smoother.smooth)."""

    homographies: tuple[HomographyObservation, ...] = ()
    """Ground homographies between frames given (skygraph.frontend.homography)."""
    target_gps: Mapping[str, GpsFixes] = field(default_factory=dict)
    """Target name -> its rover's fixes, joined to frames (site frame); read-only."""
    camera_gps: GpsFixes | None = None
    """The drone's fixes, joined to frames (site frame; z barometric)."""

    def __post_init__(self):
        object.__setattr__(self, "homographies", tuple(self.homographies))
        object.__setattr__(self, "target_gps", MappingProxyType(dict(self.target_gps)))

    @property
    def given(self) -> bool:
        """Any aid at all."""
        return bool(self.homographies or self.target_gps or self.camera_gps is not None)

    @property
    def gps(self) -> bool:
        """Any GPS fixes, a target's or the drone's."""
        return bool(self.target_gps or self.camera_gps is not None)


@dataclass(frozen=True)
class CameraState:
    """The smoothed camera of one frame."""

    frame: int
    stamp_ns: int
    site_T_cam: np.ndarray
    """4x4, OpenCV camera axes to site ENU, metres."""
    covariance: np.ndarray | None
    """6x6 in the Pose3 tangent order (rotation rad, translation m, body axes); None
    when covariances were not computed."""
    markers_seen: int
    """Feature markers detected in this frame."""
    reprojection_rms_px: float
    """RMS corner residual (distorted pixels) of every marker seen in this frame."""

    def __post_init__(self):
        object.__setattr__(self, "site_T_cam", frozen_array(self.site_T_cam, (4, 4), "site_T_cam", finite=False))
        if self.covariance is not None:
            object.__setattr__(self, "covariance", frozen_array(self.covariance, (6, 6), "covariance", finite=False))

    @property
    def site_t_cam(self) -> np.ndarray:
        return self.site_T_cam[:3, 3]

    @property
    def cov_site_t_cam(self) -> np.ndarray | None:
        """3x3 covariance of the camera centre in the site frame, m^2."""
        if self.covariance is None:
            return None
        R = self.site_T_cam[:3, :3]
        return R @ self.covariance[3:, 3:] @ R.T

    @property
    def rotation_std_rad(self) -> np.ndarray | None:
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance[:3, :3]))


@dataclass(frozen=True)
class TargetState:
    """One target's marker in one frame, observed or bridged by the motion model."""

    frame: int
    stamp_ns: int
    site_t_target: np.ndarray
    """Marker centre in the site frame, metres."""
    yaw_rad: float
    """Marker x axis from east, counter-clockwise seen from above."""
    cov_site_t_target: np.ndarray | None
    """3x3 covariance of site_t_target, site axes, m^2; None when not computed."""
    observed: bool
    """The marker was detected in this frame (False: bridged by the motion model)."""

    def __post_init__(self):
        object.__setattr__(self, "site_t_target", frozen_array(self.site_t_target, (3,), "site_t_target", finite=False))
        if self.cov_site_t_target is not None:
            object.__setattr__(self, "cov_site_t_target",
                               frozen_array(self.cov_site_t_target, (3, 3), "cov", finite=False))

    @property
    def std_m(self) -> np.ndarray:
        """Per-axis 1-sigma (x, y, z), metres; NaN when not computed."""
        if self.cov_site_t_target is None:
            return np.full(3, np.nan)
        return np.sqrt(np.diag(self.cov_site_t_target))


@dataclass(frozen=True)
class TargetTrack:
    """A target from its first to its last sighting, one state per frame in between."""

    name: str
    marker_id: int
    states: tuple[TargetState, ...]

    @property
    def frames(self) -> tuple[int, ...]:
        return tuple(s.frame for s in self.states)


@dataclass(frozen=True)
class FeatureState:
    """A feature marker as the whole flight sees it."""

    marker_id: int
    site_t_marker: np.ndarray
    """Estimated centre, site frame, metres."""
    yaw_rad: float
    cov_site_t_marker: np.ndarray | None
    """3x3, site axes, m^2; None when not computed."""
    survey_site_t_marker: np.ndarray
    """The surveyed centre the prior came from."""
    frames_seen: int

    def __post_init__(self):
        object.__setattr__(self, "site_t_marker", frozen_array(self.site_t_marker, (3,), "site_t_marker", finite=False))
        object.__setattr__(self, "survey_site_t_marker",
                           frozen_array(self.survey_site_t_marker, (3,), "survey", finite=False))
        if self.cov_site_t_marker is not None:
            object.__setattr__(self, "cov_site_t_marker",
                               frozen_array(self.cov_site_t_marker, (3, 3), "cov", finite=False))

    @property
    def std_m(self) -> np.ndarray:
        if self.cov_site_t_marker is None:
            return np.full(3, np.nan)
        return np.sqrt(np.diag(self.cov_site_t_marker))


@dataclass(frozen=True)
class SmootherResult:
    """A batch solve of a whole flight: how it ended, and the states it found."""

    status: str
    """CONVERGED, MAX_ITERATIONS, DEGENERATE, NO_DATA or FAILED."""
    reason: str
    """Why it stopped, in words."""
    iterations: int
    initial_error: float
    """0.5 * sum of squared whitened residuals (robust-weighted) at the initial guess."""
    final_error: float
    cameras: tuple[CameraState, ...] = ()
    """One per frame with at least one detection, in frame order."""
    targets: tuple[TargetTrack, ...] = ()
    """One per target seen at least once, in Site.targets order."""
    features: tuple[FeatureState, ...] = ()
    """One per feature marker seen at least once, in Site.feature_markers order."""
    outlier_corners: int = 0
    """Corners left more than SmootherOptions.outlier_sigma sigmas from their projection."""
    corners: int = 0
    """Corner observations in the graph."""
    unknown_detections: int = 0
    """Detections of ids that are neither a feature marker nor a target (left out)."""
    rejected_detections: tuple[tuple[int, int], ...] = ()
    """(frame, marker id) of the detections the consistency gate left out."""
    intrinsics: np.ndarray | None = None
    """Refined Cal3DS2 vector (fx fy s cx cy k1 k2 p1 p2) when intrinsics were refined."""
    timings_s: tuple[tuple[str, float], ...] = ()
    """Wall time of each stage: build, optimise, covariance (seconds)."""
    ground_pairs: int = 0
    """Ground-homography point pairs in the graph (each a landmark seen twice)."""
    ground_outlier_pairs: int = 0
    """Pairs with a point left more than outlier_sigma sigmas from its projection."""
    gps_fixes: int = 0
    """GPS fixes in the graph, targets' and the drone's."""
    camera_gps_bias_m: np.ndarray | None = None
    """The drone GPS's offset from the site frame at its last fix used (east,
    north, up, metres), when consumer drone fixes were given (RTK fixes have none)."""

    @property
    def ok(self) -> bool:
        """An estimate worth using: converged, or stopped at the iteration limit."""
        return self.status in (CONVERGED, MAX_ITERATIONS)

    def camera_by_frame(self) -> dict[int, CameraState]:
        return {c.frame: c for c in self.cameras}

    def target(self, name: str) -> TargetTrack:
        for track in self.targets:
            if track.name == name:
                return track
        raise KeyError(f"no track for target {name!r}")
