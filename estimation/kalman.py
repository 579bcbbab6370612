"""The `filter` method: a Kalman filter on per-frame PnP target positions that
carries the feature markers' survey errors as states, and its RTS smoother.

Why the survey errors are states. Every frame's PnP solves its camera from the
surveyed positions of the feature markers in view, each a few centimetres off,
so the target position it gives is, to first order,

    z_k = p_k + J_k d + w_k

with p_k the true marker centre (x, y), d the survey errors of all markers
(surveyed minus true, x, y, z each), J_k (2 x 3M) that frame's sensitivity of
the target position to them (nonzero only for the markers PnP used;
skygraph.frontend.pnp_sensitivity finds it) and w_k white pixel noise. Filtering z_k as
p_k + white noise takes an offset that stays while the marker set stays, and
jumps when it changes, for noise: the reported sigma is then far too small and
the jumps drag the track. Here d is part of the state:

- state [x, y, vx, vy, d_1x, d_1y, d_1z, ..., d_Mx, d_My, d_Mz] (m, m/s, m);
  d has the prior N(0, sigma_i^2) per axis from site.yaml and no process noise
  (a survey does not drift); x, y, vx, vy a constant-velocity model with white
  noise on acceleration (continuous PSD q, m^2/s^3,
  `filterpy.common.Q_continuous_white_noise`) from the kind's motion limits in
  `KIND_MOTION`;
- H_k = [I 0 J_k], set per frame in filterpy's KalmanFilter: the covariance of
  x, y carries the survey's part (J P_dd J'), which no number of frames through
  the same markers averages away; where the marker set changes, the jump in z
  tells the filter about the difference of the survey errors of the two sets,
  d becomes correlated and partly learnt, and the frames through different sets
  combine consistently. Where the set never changes (a hovering drone), the
  positions alone cannot tell d from p;
- optionally (FilterOptions.model_intrinsics, misfit_sigma_px; off by default)
  the calibration's error as states too, and PnP's misfit (SurveyMisfit: the
  2M - 6 marker-centre residuals no camera pose absorbs) as a measurement of d
  and of it, taken only as often as the view changes (skygraph.paving.solve). Both
  are what the first-order model says; what it leaves out is the model's own
  error, J evaluated at the survey and not at the truth (a few per cent of J d),
  which varies along a track and would be read as information, making the
  sigma optimistic: so they stay off until that error is modelled;
- it predicts on every frame from the first to the last measurement, so a frame
  whose marker was briefly lost still gets an estimate, with a covariance that
  grows through the gap; after `max_coast_s` without an accepted update the
  track reports no estimate (LOST) and the next measurement starts a new
  segment of the motion state (d, and what was learnt of it, carries on);
- a measurement whose innovation NIS exceeds the chi-square gate (2 dof) is
  rejected and counted; the estimate at that frame is the prediction; after
  `max_rejections_in_row` rejections in a row the filter, not the data, is
  taken to be wrong, and the next measurement restarts the motion state;
- z is the marker height plane, known: it is carried from the last accepted
  measurement, with that measurement's z std, not filtered.

Without survey terms (`SurveyTerms`) the filter is the plain constant-velocity
filter on x, y. Covariances are in the site frame, metres^2, ordered x, y, z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from skygraph.common import frozen_array
from skygraph.frontend.types import TARGET_KINDS, CameraModel

MOTION_DIM = 4
"""x, y, vx, vy: the state's first entries; the survey errors follow, 3 per marker."""

UPDATED = "updated"
"""A measurement was accepted (or started the segment)."""
PREDICTED = "predicted"
"""No measurement in this frame: the estimate is the prediction."""
REJECTED = "rejected"
"""The measurement failed the gate: the estimate is the prediction."""
LOST = "lost"
"""Longer than max_coast_s since the last accepted measurement: no estimate."""


@dataclass(frozen=True)
class KindMotion:
    """Motion limits of one kind of equipment."""

    max_speed_mps: float
    """Top working speed, m/s: the 1-sigma of the unknown velocity at track start."""
    accel_sigma_mps2: float
    """White-noise acceleration sigma, m/s^2: PSD q = sigma^2 x 1 s, so over t
    seconds the velocity std grows as sigma sqrt(t / 1 s)."""

    def __post_init__(self):
        if not (self.max_speed_mps > 0 and self.accel_sigma_mps2 > 0):
            raise ValueError(f"motion: expected positive speed and acceleration, got {self}")

    @property
    def accel_psd_m2_s3(self) -> float:
        return self.accel_sigma_mps2**2 * 1.0


#: One table for every kind. Pavers lay at up to 1 m/s and barely change speed;
#: rollers run at up to 2.5 m/s and reverse from 2 m/s in a few seconds; cars
#: park at walking pace, ~3 m/s. Same PSDs as skygraph.estimation.noise's smoother
#: table (0.04, 0.5, 1, 2 m^2/s^3) to within rounding.
KIND_MOTION = {
    "paver": KindMotion(max_speed_mps=1.0, accel_sigma_mps2=0.2),
    "roller": KindMotion(max_speed_mps=2.5, accel_sigma_mps2=0.7),
    "vehicle": KindMotion(max_speed_mps=3.0, accel_sigma_mps2=1.0),
    "other": KindMotion(max_speed_mps=3.0, accel_sigma_mps2=1.4),
}


@dataclass(frozen=True)
class FilterOptions:
    """Noise, gating and coasting of the Kalman filter."""

    motion: tuple[tuple[str, KindMotion], ...] = ()
    """Overrides of KIND_MOTION, as (kind, KindMotion) pairs."""
    measurement_floor_m: float = 0.003
    """Least white horizontal 1-sigma of a per-frame position, metres (sub-pixel
    detection is not better than this, whatever the reprojection RMS says)."""
    rms_sigma_scale: float = 1.0
    """White sigma per axis = this x reprojection RMS (px) x GSD (m/px): the RMS
    is 2-D, so about sqrt(2) x the per-axis pixel noise, which the camera-pose
    error (a few markers) then adds back to the target's own ray."""
    fallback_sigma_m: float = 0.03
    """White horizontal 1-sigma when a frame's RMS or GSD is unknown, metres."""
    gate_probability: float = 0.99
    """Chi-square gate on the innovation NIS (2 dof): measurements outside this
    probability mass of their predicted distribution are rejected; 1 disables."""
    max_coast_s: float = 1.0
    """Longest time without an accepted measurement before the track reports no
    estimate, seconds (a roller at 2.5 m/s with q = 0.5 m^2/s^3 has a predicted
    position std of ~0.4 m after 1 s)."""
    max_rejections_in_row: int | None = 5
    """After this many consecutive gated-out measurements the next measurement
    restarts the track (a new segment). A consistent filter rejects 5 in a row with
    probability 1e-10 at a 99 % gate; a lagging one (a manoeuvre harder than the
    kind's acceleration sigma) otherwise rejects the very measurements that would
    pull it back, until max_coast_s. None disables."""
    model_intrinsics: bool = False
    """Carry the calibration's error (fx, fy, cx, cy, k1, k2) as states, with
    `intrinsics_prior_std`: it biases every frame's target alike, and shows in
    PnP's misfit. Off by default (scripts/survey_draws.py measures why): with misfits
    too the stated sigma is optimistic; alone, the sigma is conservative but the
    track is no better than PnP's; the linear model's own error along a track is
    read as information (see the module docstring)."""
    misfit_sigma_px: float | None = None
    """1-sigma per residual direction of what PnP's misfit shows besides the survey
    errors, pixels: mostly the calibration's error, a fraction of a pixel to a pixel,
    fixed while the markers stay where they are in the image (which is why misfits
    are taken only every `misfit_spacing_px`); None (the default, for the reason
    under `model_intrinsics`) leaves misfits out."""
    misfit_spacing_px: float = 100.0
    """A frame's misfit is used when its marker set differs from the last one used or
    the markers have moved this far in the image since (pixels): about the scale over
    which a calibration's error changes across the image."""

    def __post_init__(self):
        for kind, motion in self.motion:
            if kind not in TARGET_KINDS or not isinstance(motion, KindMotion):
                raise ValueError(f"motion: expected (kind in {TARGET_KINDS}, KindMotion) pairs, got {(kind, motion)}")
        for name in ("measurement_floor_m", "rms_sigma_scale", "fallback_sigma_m", "max_coast_s", "misfit_spacing_px",
                     *(("misfit_sigma_px",) if self.misfit_sigma_px is not None else ())):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value}")
        if self.max_rejections_in_row is not None and self.max_rejections_in_row < 1:
            raise ValueError(f"max_rejections_in_row: expected >= 1 or None, got {self.max_rejections_in_row}")
        if not 0 < self.gate_probability <= 1:
            raise ValueError(f"gate_probability: expected in (0, 1], got {self.gate_probability}")

    def motion_for(self, kind: str) -> KindMotion:
        if kind not in TARGET_KINDS:
            raise ValueError(f"kind: expected one of {', '.join(TARGET_KINDS)}, got {kind!r}")
        return dict(self.motion).get(kind, KIND_MOTION[kind])

    @property
    def gate_nis(self) -> float:
        """NIS threshold: the chi-square quantile with 2 dof, -2 ln(1 - p) (9.21 at 99 %)."""
        if self.gate_probability >= 1:
            return math.inf
        return -2.0 * math.log1p(-self.gate_probability)


def pnp_white_std(reprojection_rms_px, gsd_m_per_px, options: FilterOptions = FilterOptions()) -> np.ndarray:
    """White horizontal 1-sigma (m, per axis) of per-frame PnP target positions,
    from the frame's PnP RMS (undistorted px) and the ground sampling distance at
    the target, (camera height above the marker plane) / fx (m/px); arrays
    broadcast: max(floor, scale x rms x gsd), the fallback where either is NaN.
    An upper estimate: the RMS also carries the survey misfit, which is no white
    noise (`white_noise_from_track` reads the real scatter where it can)."""
    rms = np.asarray(reprojection_rms_px, dtype=np.float64)
    gsd = np.asarray(gsd_m_per_px, dtype=np.float64)
    if np.any(rms < 0) or np.any(gsd <= 0):
        raise ValueError("reprojection RMS and GSD: expected >= 0 px and > 0 m/px")
    scaled = options.rms_sigma_scale * rms * gsd
    return np.where(np.isfinite(scaled), np.maximum(options.measurement_floor_m, scaled), options.fallback_sigma_m)


def white_noise_from_track(frames, positions_xy, min_triples: int = 8) -> float | None:
    """Robust 1-sigma (m) of the white part of a measured track, per axis, or None
    when there are fewer than `min_triples` runs of three consecutive frames.

    From second differences p[k+1] - 2 p[k] + p[k-1] of consecutive frames: white
    noise of sigma gives them a sigma of sqrt(6) sigma, while a constant bias (the
    survey's) cancels and smooth motion adds only acceleration x dt^2 (about a
    millimetre for a roller at 25 fps). The per-frame PnP's reprojection RMS cannot
    tell these apart: it is dominated by the survey misfit, which is no white noise.
    """
    f = np.asarray(frames, dtype=np.int64)
    p = np.asarray(positions_xy, dtype=np.float64).reshape(-1, 2)
    if len(f) < 3:
        return None
    consecutive = (f[1:-1] - f[:-2] == 1) & (f[2:] - f[1:-1] == 1)
    d2 = (p[2:] - 2 * p[1:-1] + p[:-2])[consecutive]
    d2 = d2[np.all(np.isfinite(d2), axis=1)]
    if len(d2) < min_triples:
        return None
    return float(1.4826 * np.median(np.abs(d2)) / np.sqrt(6.0))


@dataclass(frozen=True)
class SurveyMisfit:
    """One frame's PnP misfit: the marker-centre residuals no camera pose absorbs, a
    measurement of the survey errors (surveyed minus true) through `jacobian`."""

    misfit_px: np.ndarray
    """(k,) residuals in an orthonormal basis of the directions the pose leaves, pixels."""
    jacobian: np.ndarray
    """(k, 3M + K) pixels per unit of each error state (SurveyTerms order)."""
    sigma_px: float
    """1-sigma of each entry's non-survey part, pixels."""

    def __post_init__(self):
        misfit = np.array(self.misfit_px, dtype=np.float64).reshape(-1)
        jacobian = np.array(self.jacobian, dtype=np.float64)
        if jacobian.ndim != 2 or jacobian.shape[0] != len(misfit) or not np.all(np.isfinite(jacobian)):
            raise ValueError(f"jacobian: expected finite ({len(misfit)}, 3M), got {jacobian.shape}")
        if not np.all(np.isfinite(misfit)) or not (math.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ValueError(f"misfit: expected finite pixels and sigma_px > 0, got sigma_px {self.sigma_px}")
        for name, value in (("misfit_px", misfit), ("jacobian", jacobian)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class SurveyTerms:
    """The static errors one target's per-frame PnP positions carry: the feature
    markers' survey errors (3 states per marker: x, y, z, metres) and, optionally,
    the calibration's (one state per entry of `intrinsics_sigma`, in the units of
    skygraph.frontend.pnp_sensitivity.INTRINSICS); their priors, and each frame's
    sensitivity to them."""

    marker_ids: tuple[int, ...]
    """The markers whose survey errors are states, in state order."""
    sigma_m: np.ndarray
    """(M,) survey 1-sigma per axis of each marker, metres (site.yaml's sigma)."""
    jacobian: np.ndarray
    """(n, 2, 3M + K): per frame read, d(measured x, y) / d(each error state):
    surveyed x, y, z of each marker (marker-major), then the K intrinsics; zero for
    markers that frame's PnP did not use; ignored on frames without a measurement."""
    misfits: tuple[SurveyMisfit | None, ...] = ()
    """Per frame read, that frame's PnP misfit or None; empty: none at all. Used on
    frames whose position measurement is accepted."""
    intrinsics_sigma: tuple[float, ...] = ()
    """(K,) prior 1-sigma of each calibration error state; empty: calibration taken as exact."""

    def __post_init__(self):
        ids = tuple(int(i) for i in self.marker_ids)
        if len(set(ids)) != len(ids):
            raise ValueError(f"marker_ids: expected distinct ids, got {ids}")
        sigma = np.array(self.sigma_m, dtype=np.float64).reshape(-1)
        if sigma.shape != (len(ids),) or not np.all(np.isfinite(sigma)) or not np.all(sigma > 0):
            raise ValueError(f"sigma_m: expected {len(ids)} positive metres, got {sigma.tolist()}")
        intrinsics = tuple(float(v) for v in self.intrinsics_sigma)
        if not all(math.isfinite(v) and v > 0 for v in intrinsics):
            raise ValueError(f"intrinsics_sigma: expected positive sigmas, got {intrinsics}")
        columns = 3 * len(ids) + len(intrinsics)
        jacobian = np.array(self.jacobian, dtype=np.float64)
        if jacobian.ndim != 3 or jacobian.shape[1:] != (2, columns):
            raise ValueError(f"jacobian: expected (frames, 2, {columns}), got {jacobian.shape}")
        if not np.all(np.isfinite(jacobian)):
            raise ValueError("jacobian: expected finite numbers")
        misfits = tuple(self.misfits)
        if misfits and len(misfits) != len(jacobian):
            raise ValueError(f"misfits: expected one per frame read ({len(jacobian)}), got {len(misfits)}")
        if any(m is not None and m.jacobian.shape[1] != columns for m in misfits):
            raise ValueError(f"misfits: expected jacobians with {columns} columns")
        jacobian.setflags(write=False)
        for name, value in (("marker_ids", ids), ("sigma_m", sigma), ("jacobian", jacobian), ("misfits", misfits),
                            ("intrinsics_sigma", intrinsics)):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def prior_cov(self) -> np.ndarray:
        """Diagonal prior covariance of the error states (m^2, then the intrinsics' units squared)."""
        return np.diag(np.concatenate([np.repeat(self.sigma_m**2, 3), np.square(self.intrinsics_sigma)]))

    def misfit(self, row: int) -> SurveyMisfit | None:
        return self.misfits[row] if self.misfits else None


def intrinsics_prior_std(camera: CameraModel) -> tuple[float, ...]:
    """Prior 1-sigma of the calibration's error in skygraph.frontend.pnp_sensitivity.INTRINSICS
    order (fx, fy, cx, cy px; k1, k2): 1 % of f, 1 % of the width for the principal
    point, 0.02 for k1 and k2, as the smoother's intrinsics prior (skygraph.estimation.noise)."""
    return (0.01 * camera.fx, 0.01 * camera.fy, 0.01 * camera.width_px, 0.01 * camera.width_px, 0.02, 0.02)


@dataclass(frozen=True)
class FilterResult:
    """One target's track, one row per frame from its first to its last
    measurement. Rows with status LOST carry NaN positions and covariances."""

    kind: str
    frame: np.ndarray
    """(n,) video frame indices."""
    t_s: np.ndarray
    """(n,) frame times, seconds."""
    status: tuple[str, ...]
    """UPDATED, PREDICTED, REJECTED or LOST per row."""
    segment: np.ndarray
    """(n,) 0-based track segment (a new one starts after a LOST stretch); -1 on LOST rows."""
    site_t_target: np.ndarray
    """(n, 3) marker centre, site frame, metres (z NaN when only x, y were given)."""
    cov_site_t_target: np.ndarray
    """(n, 3, 3) its covariance, m^2, survey errors included."""
    velocity_mps: np.ndarray
    """(n, 2) horizontal velocity, site frame."""
    nis: np.ndarray
    """(n,) innovation NIS y' S^-1 y of the frame's measurement (NaN where there was none)."""
    state: np.ndarray
    """(n, 4 + 3M + K) [x, y, vx, vy, survey errors, calibration errors] of the filter (or smoother)."""
    state_cov: np.ndarray
    """(n, 4 + 3M + K, 4 + 3M + K) its covariance."""
    transition: np.ndarray
    """(n, 4, 4) the motion block of F that predicted row k from row k-1 (identity
    at a segment start; the survey block is always the identity)."""
    process_cov: np.ndarray
    """(n, 4, 4) the motion block of Q added by that prediction (the survey block is zero)."""
    z_var_m2: np.ndarray
    """(n,) variance of z, from the last accepted measurement."""
    gate_nis: float
    survey_marker_ids: tuple[int, ...] = ()
    """The markers whose survey errors are in the state, in state order."""
    misfits_used: int = 0
    """PnP misfits taken in (SurveyTerms.misfits)."""
    smoothed: bool = False
    """True for the output of rts_smooth."""

    @property
    def estimated(self) -> np.ndarray:
        """(n,) bool: rows with an estimate (not LOST)."""
        return np.array([s != LOST for s in self.status], dtype=bool)

    @property
    def std_m(self) -> np.ndarray:
        """(n, 3) 1-sigma per axis, metres."""
        return np.sqrt(np.diagonal(self.cov_site_t_target, axis1=1, axis2=2))

    @property
    def survey_error_m(self) -> np.ndarray:
        """(n, M, 3) estimated survey error (surveyed minus true) of each marker, metres."""
        end = MOTION_DIM + 3 * len(self.survey_marker_ids)
        return self.state[:, MOTION_DIM:end].reshape(len(self.status), -1, 3)

    @property
    def survey_std_m(self) -> np.ndarray:
        """(n, M, 3) its 1-sigma per axis, metres."""
        end = MOTION_DIM + 3 * len(self.survey_marker_ids)
        diagonal = np.diagonal(self.state_cov, axis1=1, axis2=2)[:, MOTION_DIM:end]
        return np.sqrt(diagonal).reshape(len(self.status), -1, 3)

    @property
    def intrinsics_error(self) -> np.ndarray:
        """(n, K) estimated calibration error (camera.yaml minus true) per intrinsics state."""
        return self.state[:, MOTION_DIM + 3 * len(self.survey_marker_ids):]

    def count(self, status: str) -> int:
        return sum(s == status for s in self.status)

    @property
    def counts(self) -> dict[str, int]:
        return {
            UPDATED: self.count(UPDATED), PREDICTED: self.count(PREDICTED),
            REJECTED: self.count(REJECTED), LOST: self.count(LOST),
            "segments": int(self.segment.max()) + 1 if len(self.segment) else 0, "misfits": self.misfits_used,
        }


def _transition(dt_s: float) -> np.ndarray:
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt_s
    return F


def _process_cov(dt_s: float, psd: float) -> np.ndarray:
    # [x, y, vx, vy] order: by derivative, not by dimension.
    return Q_continuous_white_noise(dim=2, dt=dt_s, spectral_density=psd, block_size=2, order_by_dim=False)


def _augmented(motion_block: np.ndarray, dim: int, survey_block: float) -> np.ndarray:
    """A dim x dim matrix: the 4 x 4 motion block, and survey_block x I on the survey errors."""
    full = survey_block * np.eye(dim)
    full[:MOTION_DIM, :MOTION_DIM] = motion_block
    return full


def _check_inputs(t_s, frames, measurements, measurement_std):
    t = np.asarray(t_s, dtype=np.float64)
    frame = np.asarray(frames)
    z = np.asarray(measurements, dtype=np.float64)
    n = len(t)
    if t.ndim != 1 or frame.shape != (n,):
        raise ValueError(f"t_s and frames: expected two 1-D arrays of one length, got {t.shape} and {frame.shape}")
    if not np.issubdtype(frame.dtype, np.integer):
        raise ValueError(f"frames: expected integer frame indices, got {frame.dtype}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s: expected finite times")
    if n > 1 and (np.any(np.diff(t) <= 0) or np.any(np.diff(frame) <= 0)):
        raise ValueError("t_s and frames: expected strictly increasing (sorted, no repeats)")
    if z.ndim != 2 or z.shape[0] != n or z.shape[1] not in (2, 3):
        raise ValueError(f"measurements: expected ({n}, 2) or ({n}, 3), got {z.shape}")
    missing = np.isnan(z)
    if np.any(missing.any(axis=1) != missing.all(axis=1)) or np.any(np.isinf(z)):
        raise ValueError("measurements: expected finite rows, or all-NaN rows for frames without one")
    has = ~missing.any(axis=1)

    std = np.asarray(measurement_std, dtype=np.float64)
    if std.ndim == 1 and std.shape == (n,):
        std = np.stack([std, std], axis=1)
    if std.ndim != 2 or std.shape[0] != n or std.shape[1] not in (2, 3):
        raise ValueError(f"measurement_std: expected ({n},), ({n}, 2) or ({n}, 3), got {std.shape}")
    if z.shape[1] == 3 and std.shape[1] != 3:
        raise ValueError("measurement_std: expected a z column (std_x, std_y, std_z) for x, y, z measurements")
    if not np.all(std[has] > 0) or not np.all(np.isfinite(std[has])):
        raise ValueError("measurement_std: expected finite, positive std wherever there is a measurement")
    return t, frame.astype(np.int64), z, std, has


def _start_motion(kf: KalmanFilter, z_xy: np.ndarray, R: np.ndarray, J: np.ndarray,
                  velocity: np.ndarray, velocity_var: np.ndarray) -> None:
    """Put a new motion state at a measurement, keeping what is known of the survey:
    a flat prior on x, y updated with z = p + J d + w gives p = z - J d_hat, with
    covariance R + J P_dd J' and cross-covariance -J P_dd; the survey block itself
    learns nothing from it."""
    P_dd = kf.P[MOTION_DIM:, MOTION_DIM:]
    kf.x[:2] = z_xy - J @ kf.x[MOTION_DIM:]
    kf.x[2:MOTION_DIM] = velocity
    kf.P[:MOTION_DIM, :] = 0.0
    kf.P[:, :MOTION_DIM] = 0.0
    kf.P[:2, :2] = R + J @ P_dd @ J.T
    kf.P[2:MOTION_DIM, 2:MOTION_DIM] = np.diag(velocity_var)
    kf.P[:2, MOTION_DIM:] = -J @ P_dd
    kf.P[MOTION_DIM:, :2] = kf.P[:2, MOTION_DIM:].T


def filter_track(
    t_s,
    frames,
    measurements_xy_or_xyz,
    measurement_std,
    options: FilterOptions = FilterOptions(),
    kind: str = "other",
    *,
    survey: SurveyTerms | None = None,
) -> FilterResult:
    """Kalman-filter one target's per-frame positions.

    t_s, frames: (n,) time (s) and index of every frame read, strictly increasing.
    measurements_xy_or_xyz: (n, 2) or (n, 3) site-frame positions, metres; an
    all-NaN row where the frame has none. measurement_std: (n,) horizontal
    1-sigma, or (n, 2) per x, y, or (n, 3) per x, y, z (needed with z): the white
    part (pixel noise; see white_noise_from_track). survey: the survey errors the
    measurements carry, their prior and each frame's sensitivity to them; None
    models none.
    Raises ValueError on malformed input; a target never measured gives 0 rows.
    """
    t, frame, z, std, has = _check_inputs(t_s, frames, measurements_xy_or_xyz, measurement_std)
    if survey is not None and survey.jacobian.shape[0] != len(t):
        raise ValueError(f"survey: expected a jacobian per frame read ({len(t)}), got {survey.jacobian.shape[0]}")
    n_survey = 0 if survey is None else survey.jacobian.shape[2]
    dim = MOTION_DIM + n_survey
    jacobian = np.zeros((len(t), 2, 0)) if survey is None else survey.jacobian
    motion = options.motion_for(kind)
    with_z = z.shape[1] == 3
    rows = np.flatnonzero(has)
    span = range(rows[0], rows[-1] + 1) if len(rows) else range(0)
    m = len(span)

    status: list[str] = []
    segment = np.full(m, -1, dtype=np.int64)
    state = np.full((m, dim), np.nan)
    state_cov = np.full((m, dim, dim), np.nan)
    transition = np.tile(np.eye(4), (m, 1, 1))
    process_cov = np.zeros((m, 4, 4))
    nis = np.full(m, np.nan)
    z_out = np.full(m, np.nan)
    z_var = np.full(m, np.nan)

    kf = KalmanFilter(dim_x=dim, dim_z=2)
    kf.x = np.zeros(dim)
    kf.P = np.zeros((dim, dim))
    if survey is not None:
        kf.P[MOTION_DIM:, MOTION_DIM:] = survey.prior_cov
    tracking = False
    last_update_t = -math.inf
    rejections_in_row = 0
    seg = -1
    held_z = held_z_var = math.nan
    misfits_used = 0

    for row, i in enumerate(span):
        R = np.diag(std[i, :2] ** 2)
        H = np.hstack([np.eye(2), np.zeros((2, 2)), jacobian[i]])
        if tracking and t[i] - last_update_t > options.max_coast_s:
            tracking = False
        # A new segment starts at the measurement with the velocity unknown up to the
        # kind's top speed ...
        velocity, velocity_var = np.zeros(2), np.full(2, motion.max_speed_mps**2)
        if tracking and has[i] and rejections_in_row == options.max_rejections_in_row:
            # ... or, when the filter rather than the data is off, with the velocity it
            # had, trusted no more than the top speed allows.
            velocity = kf.x[2:MOTION_DIM].copy()
            velocity_var = np.maximum(np.diag(kf.P)[2:MOTION_DIM] + motion.accel_psd_m2_s3 * (t[i] - t[i - 1]),
                                      velocity_var)
            tracking = False
        if not tracking:
            if not has[i]:
                status.append(LOST)
                continue
            _start_motion(kf, z[i, :2], R, jacobian[i], velocity, velocity_var)
            tracking = True
            seg += 1
            last_update_t = t[i]
            rejections_in_row = 0
            code = UPDATED
        else:
            dt = t[i] - t[i - 1]
            transition[row] = _transition(dt)
            process_cov[row] = _process_cov(dt, motion.accel_psd_m2_s3)
            kf.predict(F=_augmented(transition[row], dim, 1.0), Q=_augmented(process_cov[row], dim, 0.0))
            code = PREDICTED
            if has[i]:
                innovation = z[i, :2] - H @ kf.x
                S = H @ kf.P @ H.T + R
                nis[row] = float(innovation @ np.linalg.solve(S, innovation))
                if nis[row] <= options.gate_nis:
                    kf.update(z[i, :2], R=R, H=H)
                    last_update_t = t[i]
                    rejections_in_row = 0
                    code = UPDATED
                else:
                    rejections_in_row += 1
                    code = REJECTED
        misfit = None if survey is None or code != UPDATED else survey.misfit(i)
        if misfit is not None:
            # Independent of the position's noise: a second, sequential update.
            kf.update(misfit.misfit_px, R=misfit.sigma_px**2 * np.eye(len(misfit.misfit_px)),
                      H=np.hstack([np.zeros((len(misfit.misfit_px), MOTION_DIM)), misfit.jacobian]))
            misfits_used += 1
        if code == UPDATED:
            held_z = z[i, 2] if with_z else math.nan
            held_z_var = std[i, 2] ** 2 if with_z else math.nan
        status.append(code)
        segment[row] = seg
        state[row] = kf.x
        state_cov[row] = kf.P
        z_out[row], z_var[row] = held_z, held_z_var

    ids = () if survey is None else survey.marker_ids
    return _result(kind, frame[list(span)], t[list(span)], tuple(status), segment, state, state_cov,
                   transition, process_cov, nis, z_out, z_var, options.gate_nis, ids, misfits_used, smoothed=False)


def _result(kind, frame, t, status, segment, state, state_cov, transition, process_cov, nis, z, z_var,
            gate_nis, survey_ids, misfits_used, smoothed) -> FilterResult:
    m = len(status)
    position = np.column_stack([state[:, :2], z]) if m else np.zeros((0, 3))
    cov = np.zeros((m, 3, 3))
    cov[:, :2, :2] = state_cov[:, :2, :2]
    cov[:, 2, 2] = z_var
    cov[segment < 0] = np.nan

    # NaN marks what a row does not have (a lost frame's state): read-only, not checked finite.
    def frozen(value, dtype=np.float64):
        return frozen_array(value, dtype=dtype, finite=False)

    return FilterResult(
        kind=kind, frame=frozen(frame, np.int64), t_s=frozen(t), status=status, segment=frozen(segment, np.int64),
        site_t_target=frozen(position), cov_site_t_target=frozen(cov),
        velocity_mps=frozen(state[:, 2:MOTION_DIM] if m else np.zeros((0, 2))), nis=frozen(nis),
        state=frozen(state), state_cov=frozen(state_cov), transition=frozen(transition),
        process_cov=frozen(process_cov), z_var_m2=frozen(z_var), gate_nis=gate_nis,
        survey_marker_ids=tuple(survey_ids), misfits_used=misfits_used, smoothed=smoothed,
    )


def rts_smooth(result: FilterResult) -> FilterResult:
    """The filter+RTS variant: a Rauch-Tung-Striebel pass over each segment's stored
    means and covariances, on the whole state (survey errors too, so a frame early
    in the segment gains what later marker sets taught about them). Statuses, NIS
    (the filter's innovations) and z are kept; the rest becomes the smoothed one.

    The same recursion as filterpy's `KalmanFilter.rts_smoother`, written out so the
    full F and Q are built one step at a time from their 4 x 4 motion blocks and
    the smoothed covariances overwrite the filtered ones (filterpy keeps four
    (n, dim, dim) arrays: hundreds of MB on a long flight over many markers).
    Each segment is smoothed on its own: the survey errors link segments, and
    the later segments' word on them is left out of the earlier ones (a wider,
    not a narrower, sigma)."""
    if result.smoothed:
        raise ValueError("rts_smooth: expected a filter result, got an already smoothed one")
    state = np.array(result.state)
    cov = np.array(result.state_cov)
    dim = state.shape[1]
    for seg in np.unique(result.segment[result.segment >= 0]):
        rows = np.flatnonzero(result.segment == seg)
        for k in rows[-2::-1]:
            F = _augmented(result.transition[k + 1], dim, 1.0)
            P_pred = F @ cov[k] @ F.T + _augmented(result.process_cov[k + 1], dim, 0.0)
            gain = np.linalg.solve(P_pred, F @ cov[k]).T  # P_k F' P_pred^-1, P_pred symmetric
            state[k] += gain @ (state[k + 1] - F @ state[k])
            cov[k] += gain @ (cov[k + 1] - P_pred) @ gain.T
            cov[k] = 0.5 * (cov[k] + cov[k].T)
    return _result(result.kind, result.frame, result.t_s, result.status, result.segment, state, cov,
                   result.transition, result.process_cov, result.nis, result.site_t_target[:, 2],
                   result.z_var_m2, result.gate_nis, result.survey_marker_ids, result.misfits_used, smoothed=True)
