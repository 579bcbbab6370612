"""Accuracy, coverage and honesty of estimates against ground truth (numpy only).

Estimates and truth are joined by video frame index. Errors are estimate minus
truth, metres (degrees for rotations). Percentiles 50/75/95 are the paving
paper's confidence levels; np.percentile's linear interpolation between order
statistics is used throughout.

Uncertainty calibration (when the estimate carries a 1-sigma per axis):

- per axis: the share of normalised errors |e_i| / std_i within 1 and 2, pooled
  over x, y and z; a calibrated Gaussian estimator gives 0.683 and 0.954;
- horizontal: the share of frames whose xy error lies inside the 2-D ellipse
  (axes std_x, std_y, no cross term since only per-axis std is given) that
  holds the *same* probability, 68.27 % and 95.45 %, of a 2-D Gaussian, i.e.
  Mahalanobis radius 1.515 and 2.486 (not radius 1 and 2, which hold only
  39.3 % and 86.5 % in 2-D); so both numbers read against 0.683 and 0.954.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

PERCENTILES = (50, 75, 95)

#: Gaussian probability within 1 and 2 sigma on one axis.
P_1SIGMA = math.erf(1 / math.sqrt(2))
P_2SIGMA = math.erf(2 / math.sqrt(2))
#: Mahalanobis radii of the 2-D ellipses holding P_1SIGMA and P_2SIGMA
#: (chi-square with 2 degrees of freedom: P(r <= k) = 1 - exp(-k^2 / 2)).
ELLIPSE_RADIUS_1SIGMA = math.sqrt(-2 * math.log(1 - P_1SIGMA))
ELLIPSE_RADIUS_2SIGMA = math.sqrt(-2 * math.log(1 - P_2SIGMA))


def _clean(value):
    """NaN -> None, so metrics.json is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of non-negative error magnitudes (metres or degrees); NaN when n is 0."""

    n: int
    p50: float
    p75: float
    p95: float
    rms: float
    mean: float
    max: float

    def to_dict(self) -> dict:
        return _clean(asdict(self))


def error_stats(errors) -> ErrorStats:
    """ErrorStats of error magnitudes (NaN entries are dropped)."""
    e = np.asarray(errors, dtype=float).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        nan = float("nan")
        return ErrorStats(0, nan, nan, nan, nan, nan, nan)
    p50, p75, p95 = (float(v) for v in np.percentile(e, PERCENTILES))
    return ErrorStats(
        int(e.size), p50, p75, p95, float(np.sqrt(np.mean(e**2))), float(np.mean(e)), float(np.max(e))
    )


@dataclass(frozen=True)
class Calibration:
    """How often the stated 1-sigma contains the error (see the module docstring)."""

    n: int
    """Frames with a finite, positive std on every axis."""
    axis_within_1sigma: float
    """Share of |e_i| / std_i <= 1, pooled over x, y, z (0.683 when calibrated)."""
    axis_within_2sigma: float
    """Share of |e_i| / std_i <= 2, pooled over x, y, z (0.954 when calibrated)."""
    horizontal_within_1sigma: float
    """Share of xy errors inside the 68.27 % ellipse (Mahalanobis radius 1.515)."""
    horizontal_within_2sigma: float
    """Share of xy errors inside the 95.45 % ellipse (Mahalanobis radius 2.486)."""

    def to_dict(self) -> dict:
        return _clean(asdict(self))


def calibration(errors_xyz, std_xyz) -> Calibration:
    """Containment of Nx3 errors by Nx3 stated 1-sigma (m); rows without a usable std are left out."""
    e = np.asarray(errors_xyz, dtype=float).reshape(-1, 3)
    s = np.asarray(std_xyz, dtype=float).reshape(-1, 3)
    if e.shape != s.shape:
        raise ValueError(f"std: expected the errors' shape {e.shape}, got {s.shape}")
    usable = np.all(np.isfinite(s) & (s > 0), axis=1) & np.all(np.isfinite(e), axis=1)
    e, s = e[usable], s[usable]
    if len(e) == 0:
        nan = float("nan")
        return Calibration(0, nan, nan, nan, nan)
    z = np.abs(e) / s
    mahalanobis_xy = np.hypot(z[:, 0], z[:, 1])
    return Calibration(
        int(len(e)),
        float(np.mean(z <= 1)),
        float(np.mean(z <= 2)),
        float(np.mean(mahalanobis_xy <= ELLIPSE_RADIUS_1SIGMA)),
        float(np.mean(mahalanobis_xy <= ELLIPSE_RADIUS_2SIGMA)),
    )


def join_by_frame(estimate_frames, truth_frames) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (into estimate, into truth) of the frames present in both, by frame."""
    est = np.asarray(estimate_frames).astype(np.int64).ravel()
    truth = np.asarray(truth_frames).astype(np.int64).ravel()
    for name, frames in (("estimate", est), ("truth", truth)):
        values, counts = np.unique(frames, return_counts=True)
        if np.any(counts > 1):
            raise ValueError(f"{name}: frame {int(values[counts > 1][0])} appears more than once")
    _, est_idx, truth_idx = np.intersect1d(est, truth, assume_unique=True, return_indices=True)
    return est_idx, truth_idx


def frame_rate_hz(t_s) -> float:
    """Frame rate from frame times (1 / median spacing); NaN with fewer than two frames."""
    t = np.sort(np.asarray(t_s, dtype=float).ravel())
    if t.size < 2:
        return float("nan")
    dt = float(np.median(np.diff(t)))
    return 1.0 / dt if dt > 0 else float("nan")


def update_rate_hz(frames_with_estimate: int, frames_total: int, rate_hz: float) -> float:
    """The paving paper's Equation 5: U = C / T_f x R (C frames with an estimate,
    T_f frames in all, R the frame rate in Hz)."""
    if frames_total <= 0:
        return float("nan")
    return frames_with_estimate / frames_total * rate_hz


@dataclass(frozen=True)
class TargetMetrics:
    """One target's estimate against its truth."""

    name: str
    n_truth: int
    """Truth frames (the truth file lists every frame)."""
    n_in_view: int
    """Truth frames with the target in view: the coverage denominator (all truth
    frames when no visibility is given)."""
    n_estimated: int
    """Estimate frames that have a truth row (the errors are over these)."""
    n_unmatched: int
    """Estimate frames without a truth row (left out of everything)."""
    coverage: float
    """Share of in-view truth frames with an estimate."""
    update_rate_hz: float
    """Equation 5 over all truth frames."""
    horizontal: ErrorStats
    """xy error magnitude, metres."""
    vertical: ErrorStats
    """|z error|, metres."""
    error_3d: ErrorStats
    """3-D error magnitude, metres."""
    calibration: Calibration

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.to_dict() if hasattr(value, "to_dict") else _clean(value)
        return out


def evaluate_target(
    name: str,
    estimate_frames,
    estimate_xyz,
    truth_frames,
    truth_xyz,
    truth_t_s,
    estimate_std=None,
    truth_visible=None,
    rate_hz: float | None = None,
) -> TargetMetrics:
    """Metrics of one target. Positions Nx3 in metres, site frame; `estimate_std`
    Nx3 1-sigma or None (NaN cells mean unknown); `truth_visible` a boolean per
    truth frame or None; `rate_hz` the video's frame rate, else from truth_t_s."""
    est_xyz = np.asarray(estimate_xyz, dtype=float).reshape(-1, 3)
    truth_xyz = np.asarray(truth_xyz, dtype=float).reshape(-1, 3)
    truth_frames = np.asarray(truth_frames)
    est_idx, truth_idx = join_by_frame(estimate_frames, truth_frames)
    n_truth = len(truth_frames)

    if truth_visible is None:
        in_view = np.ones(n_truth, dtype=bool)
    else:
        in_view = np.asarray(truth_visible, dtype=bool).ravel()
        if in_view.shape != (n_truth,):
            raise ValueError(f"visibility: expected one value per truth frame ({n_truth}), got {in_view.size}")
    n_in_view = int(np.sum(in_view))
    covered = int(np.sum(in_view[truth_idx]))

    error = est_xyz[est_idx] - truth_xyz[truth_idx]
    if estimate_std is None:
        calib = calibration(np.zeros((0, 3)), np.zeros((0, 3)))
    else:
        std = np.asarray(estimate_std, dtype=float).reshape(-1, 3)
        calib = calibration(error, std[est_idx])
    rate = frame_rate_hz(truth_t_s) if rate_hz is None else float(rate_hz)
    return TargetMetrics(
        name=name,
        n_truth=n_truth,
        n_in_view=n_in_view,
        n_estimated=int(len(est_idx)),
        n_unmatched=int(len(est_xyz) - len(est_idx)),
        coverage=covered / n_in_view if n_in_view else float("nan"),
        update_rate_hz=update_rate_hz(len(est_idx), n_truth, rate),
        horizontal=error_stats(np.hypot(error[:, 0], error[:, 1])),
        vertical=error_stats(np.abs(error[:, 2])),
        error_3d=error_stats(np.linalg.norm(error, axis=1)),
        calibration=calib,
    )


def rotation_angle_deg(a_R, b_R) -> np.ndarray:
    """Angle (degrees) of the rotation between two stacks of rotation matrices,
    from the chord ||A - B||_F = 2 sqrt(2) sin(angle / 2), accurate near zero."""
    a = np.asarray(a_R, dtype=float).reshape(-1, 3, 3)
    b = np.asarray(b_R, dtype=float).reshape(-1, 3, 3)
    chord = np.linalg.norm(a - b, axis=(1, 2)) / (2 * math.sqrt(2))
    return np.degrees(2 * np.arcsin(np.clip(chord, 0.0, 1.0)))


@dataclass(frozen=True)
class CameraMetrics:
    """Camera poses against truth."""

    n_truth: int
    n_estimated: int
    n_unmatched: int
    coverage: float
    """Share of truth frames with a camera estimate."""
    update_rate_hz: float
    position_3d: ErrorStats
    """Camera centre error magnitude, metres."""
    horizontal: ErrorStats
    """Camera centre xy error magnitude, metres."""
    rotation_deg: ErrorStats
    """Angle between estimated and true camera orientation, degrees."""

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.to_dict() if hasattr(value, "to_dict") else _clean(value)
        return out


def evaluate_camera(
    estimate_frames, estimate_site_T_cam, truth_frames, truth_site_T_cam, truth_t_s, rate_hz: float | None = None
) -> CameraMetrics:
    """Metrics of camera poses (Nx4x4 site_T_cam, OpenCV camera axes to site)."""
    est = np.asarray(estimate_site_T_cam, dtype=float).reshape(-1, 4, 4)
    truth = np.asarray(truth_site_T_cam, dtype=float).reshape(-1, 4, 4)
    est_idx, truth_idx = join_by_frame(estimate_frames, truth_frames)
    n_truth = len(truth)
    delta = est[est_idx, :3, 3] - truth[truth_idx, :3, 3]
    rate = frame_rate_hz(truth_t_s) if rate_hz is None else float(rate_hz)
    return CameraMetrics(
        n_truth=n_truth,
        n_estimated=int(len(est_idx)),
        n_unmatched=int(len(est) - len(est_idx)),
        coverage=len(est_idx) / n_truth if n_truth else float("nan"),
        update_rate_hz=update_rate_hz(len(est_idx), n_truth, rate),
        position_3d=error_stats(np.linalg.norm(delta, axis=1)),
        horizontal=error_stats(np.hypot(delta[:, 0], delta[:, 1])),
        rotation_deg=error_stats(rotation_angle_deg(est[est_idx, :3, :3], truth[truth_idx, :3, :3])),
    )
