"""The solve step of `skygraph track`: every method's answer in one shape, a TrackSolution.

Pass 1 (skygraph.paving.track) leaves, per frame read, the marker detections and the
per-frame PnP estimate. `solve` turns them into the method's estimates:

- pnp: the per-frame estimates as they are; no uncertainty is stated;
- filter: per target, skygraph.estimation.kalman's constant-velocity Kalman filter on the
  PnP marker centres, with the feature markers' survey errors as states (each
  frame's sensitivity to them from skygraph.frontend.pnp_sensitivity; `SolveOptions.rts`
  adds its RTS smoother); the camera stays PnP's;
- smoother: skygraph.estimation.smoother's batch factor graph on every marker corner,
  its cameras seeded with the PnP poses, with its optional aids
  (skygraph.estimation.types.SmootherAids: ground homographies, target and drone
  GPS fixes; the online smoother takes the homographies only); a solve that does not end
  CONVERGED or MAX_ITERATIONS falls back to pnp, and the solution says why.
  The other methods take no aids.

Everything downstream (CSV/TUM files, summary.json, run.mcap) reads only the
TrackSolution, so no output depends on which method made it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Mapping, Sequence

import numpy as np

from skygraph.common import frozen_array
from skygraph.estimation.kalman import (FilterOptions, SurveyMisfit, SurveyTerms, filter_track, intrinsics_prior_std, pnp_white_std,
                               rts_smooth, white_noise_from_track)
from skygraph.estimation.row_time import frame_time_positions, track_velocities
from skygraph.estimation.types import FeatureState, SmootherAids, SmootherOptions
from skygraph.frontend.pnp import FrameEstimate, ideal_centre_px
from skygraph.frontend.pnp_sensitivity import (PoseSurveySensitivity, TargetSurveySensitivity, pose_survey_sensitivity,
                                      target_survey_sensitivity)
from skygraph.frontend.types import CameraModel, FrameDetections, Site, Target
from skygraph.errors import warn

METHODS = ("pnp", "filter", "smoother")


@dataclass(frozen=True)
class SolveOptions:
    """How the filter and the smoother are run."""

    rts: bool = False
    """filter: add the Rauch-Tung-Striebel backward pass (uses later frames too)."""
    online: bool = False
    """smoother: the same graph through a fixed-lag incremental solver, one update per
    frame; each frame reports its causal estimate (what an online user had then)."""
    marker_height_sigma_m: float = 0.01
    """filter: 1-sigma of a target's z. PnP puts the marker centre on the plane at
    its marker_height from site.yaml, so z has no per-frame noise; what is
    uncertain is that height itself (tape-measured on the machine to about a
    centimetre, and held to that by a rigid frame on a road whose slope the
    site's ENU plane already follows)."""
    filter: FilterOptions = field(default_factory=FilterOptions)
    smoother: SmootherOptions = field(default_factory=SmootherOptions)
    refine_readout: bool = False
    """smoother, batch: estimate the rolling shutter's readout from the flight
    (skygraph.estimation.rolling_shutter.refine_readout), the camera's readout its prior."""
    readout_prior_sigma_s: float = 0.02
    """1-sigma of that prior, seconds: a sensor's readout is 5 to 40 ms, so 20 ms about a
    given one leaves the flight to decide and keeps a flight that cannot (a hover)
    near it."""

    def __post_init__(self):
        if not (math.isfinite(self.marker_height_sigma_m) and self.marker_height_sigma_m > 0):
            raise ValueError(f"marker_height_sigma_m: expected > 0 m, got {self.marker_height_sigma_m}")


@dataclass(frozen=True)
class SolvedCamera:
    """The camera of one frame as the method estimates it."""

    site_T_cam: np.ndarray
    """4x4, OpenCV camera axes to site ENU, metres."""
    covariance: np.ndarray | None = None
    """6x6 in GTSAM's Pose3 tangent order (rotation rad, then translation m, body
    axes); None when the method states none."""

    def __post_init__(self):
        object.__setattr__(self, "site_T_cam", frozen_array(self.site_T_cam, (4, 4), "site_T_cam", finite=False))
        if self.covariance is not None:
            object.__setattr__(self, "covariance", frozen_array(self.covariance, (6, 6), "covariance", finite=False))

    @property
    def site_t_cam(self) -> np.ndarray:
        return self.site_T_cam[:3, 3]

    @property
    def std_site_t_cam_m(self) -> np.ndarray | None:
        """1-sigma of the camera centre per site axis, metres (the body-axis
        translation covariance rotated into the site frame); None when unknown."""
        if self.covariance is None:
            return None
        R = self.site_T_cam[:3, :3]
        std = np.sqrt(np.diag(R @ self.covariance[3:, 3:] @ R.T))
        return std if np.all(np.isfinite(std)) else None


@dataclass(frozen=True)
class SolvedTarget:
    """One target's marker centre in one frame as the method estimates it."""

    site_t_target: np.ndarray
    """Marker centre, site frame (ENU), metres."""
    std_m: np.ndarray | None = None
    """1-sigma per site axis x, y, z, metres; None when the method states none
    (a partly unknown sigma counts as unknown, so every output leaves it out alike)."""
    status: str = ""
    """The method's word on this frame: filter updated/predicted/rejected,
    smoother observed/bridged; "" for pnp."""

    def __post_init__(self):
        object.__setattr__(self, "site_t_target", frozen_array(self.site_t_target, (3,), "site_t_target", finite=False))
        if self.std_m is not None:
            std = frozen_array(self.std_m, (3,), "std_m", finite=False)
            object.__setattr__(self, "std_m", std if np.all(np.isfinite(std)) and np.all(std >= 0) else None)


@dataclass(frozen=True)
class SolvedFrame:
    """What the method says about one frame read; None where it has no estimate."""

    frame: int
    stamp_ns: int
    camera: SolvedCamera | None
    targets: tuple[SolvedTarget | None, ...]
    """In Site.targets order."""
    target_status: tuple[str, ...] = ()
    """Per target, the method's word on a frame *without* an estimate (filter: lost),
    "" otherwise; empty when the method says nothing (pnp)."""


@dataclass(frozen=True)
class TrackSolution:
    """The answer of one method over every frame read."""

    requested: str
    """The method asked for, one of METHODS."""
    method: str
    """The method that produced the estimates: `requested`, or pnp after a fallback."""
    label: str
    """pnp, filter, filter_rts or smoother: names the trajectory in run.mcap."""
    frames: tuple[SolvedFrame, ...]
    """One per frame read, in video order."""
    target_names: tuple[str, ...]
    fallback_reason: str = ""
    """Why `method` is not `requested` ("" when it is)."""
    interrupted: bool = False
    """True when Ctrl-C or SIGTERM stopped the requested method's solve (`method` is then pnp)."""
    details: Mapping[str, Any] = field(default_factory=dict)
    """Method-specific facts for summary.json (JSON-serialisable): filter counts per
    target, the smoother's status, reason, iterations and errors."""
    features: tuple[FeatureState, ...] = ()
    """The feature markers as the smoother estimates them from the whole flight
    (position, yaw, covariance, and the survey it started from); empty for the
    other methods, which take the survey as given."""

    def __post_init__(self):
        object.__setattr__(self, "details", MappingProxyType(dict(self.details)))
        object.__setattr__(self, "features", tuple(self.features))

    @property
    def frames_with_camera(self) -> int:
        return sum(f.camera is not None for f in self.frames)

    def frames_with_target(self, index: int) -> int:
        return sum(f.targets[index] is not None for f in self.frames)

    def states_std(self) -> bool:
        """Whether any target estimate carries a 1-sigma."""
        return any(t is not None and t.std_m is not None for f in self.frames for t in f.targets)


def absence_reason(measured_reason: str, solve_status: str, label: str) -> str:
    """Why a frame has no estimate: the per-frame PnP's reason (the method had no
    measurement), prefixed by the method's own word when it has one (filter: lost)."""
    reason = measured_reason or f"no {label} estimate"
    return f"{solve_status}: {reason}" if solve_status else reason


def _check(detections: Sequence[FrameDetections], estimates: Sequence[FrameEstimate]) -> None:
    if len(detections) != len(estimates):
        raise ValueError(f"expected one PnP estimate per frame, got {len(estimates)} for {len(detections)} frames")
    for d, e in zip(detections, estimates):
        if d.frame != e.frame:
            raise ValueError(f"PnP estimates: expected frame {d.frame}, got frame {e.frame}")


def solve(
    method: str,
    detections: Sequence[FrameDetections],
    pnp_estimates: Sequence[FrameEstimate],
    camera: CameraModel,
    site: Site,
    options: SolveOptions = SolveOptions(),
    aids: SmootherAids = SmootherAids(),
) -> TrackSolution:
    """The estimates of `method` for every frame read. `detections` and
    `pnp_estimates` are pass 1's, one each per frame, in video order; `aids` are
    the smoother's (pnp and filter leave them unused). Raises ValueError on an
    unknown method or inconsistent input (e.g. frame times that do not increase,
    aids on frames not read or for targets the site lacks)."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    _check(detections, pnp_estimates)
    if method == "pnp":
        return pnp_solution(targets_at_frame_times(detections, pnp_estimates, camera, site), site)
    if method == "filter":
        return _filter_solution(detections, targets_at_frame_times(detections, pnp_estimates, camera, site),
                                camera, site, options)
    return _smoother_solution(detections, pnp_estimates, camera, site, options, aids)


# ---------------------------------------------------------------------------
# pnp


def targets_at_frame_times(detections: Sequence[FrameDetections], estimates: Sequence[FrameEstimate],
                           camera: CameraModel, site: Site) -> tuple[FrameEstimate, ...]:
    """The per-frame targets brought to their frames' times under a rolling shutter
    (skygraph.estimation.row_time); the estimates as they are for a global shutter.

    A PnP camera is fitted to feature markers on many rows, so it stands about where
    the camera was at their mean row time d_f; the target's ray leaves it through
    the target's pixel, seen at its own row time d_t. The intersection is then the
    target at d_t moved by the camera's travel between d_t and d_f, so

        target(frame) = measured - v_target d_t - v_camera (d_f - d_t)

    with each velocity from its own track. The camera's turning over that time is
    left out (an attitude rate of 0.1 rad/s over 10 ms tilts the ray by 1 mrad,
    2 cm at 20 m): the smoother models it, corner by corner."""
    if camera.readout_time_s == 0.0 or not site.targets:
        return tuple(estimates)
    t_s = np.array([e.stamp_ns for e in estimates], dtype=np.float64) * 1e-9
    cameras = np.full((len(estimates), 3), np.nan)
    camera_delays = np.zeros(len(estimates))
    seen_by_frame = [d.by_id() for d in detections]
    for i, (seen, e) in enumerate(zip(seen_by_frame, estimates)):
        if e.camera.ok:
            cameras[i] = e.camera.site_T_cam[:3, 3]
            rows = [seen[m].centre_px[1] for m in e.camera.marker_ids if m in seen]
            camera_delays[i] = float(np.mean(camera.row_delay_s(rows))) if rows else 0.0
    camera_velocity = track_velocities(t_s + camera_delays, cameras)
    moved_targets = [list(e.targets) for e in estimates]
    for k, target in enumerate(site.targets):
        site_t = np.full((len(estimates), 3), np.nan)
        delays = np.zeros(len(estimates))
        for i, (by_id, e) in enumerate(zip(seen_by_frame, estimates)):
            seen = by_id.get(target.marker_id)
            if e.targets[k].ok and seen is not None and np.all(np.isfinite(camera_velocity[i])):
                delays[i] = float(camera.row_delay_s(seen.centre_px[1]))
                site_t[i] = e.targets[k].site_t_target - camera_velocity[i] * (camera_delays[i] - delays[i])
        moved = frame_time_positions(t_s, site_t, delays)
        for i in np.flatnonzero(np.all(np.isfinite(site_t), axis=1)):
            moved_targets[i][k] = replace(estimates[i].targets[k], site_t_target=moved[i])
    return tuple(replace(e, targets=tuple(ts)) for e, ts in zip(estimates, moved_targets))


def pnp_frame(estimate: FrameEstimate) -> SolvedFrame:
    """One frame's per-frame PnP estimate as the pnp method's answer."""
    return SolvedFrame(
        estimate.frame, estimate.stamp_ns,
        SolvedCamera(estimate.camera.site_T_cam) if estimate.camera.ok else None,
        tuple(SolvedTarget(t.site_t_target) if t.ok else None for t in estimate.targets),
    )


def pnp_solution(estimates: Sequence[FrameEstimate], site: Site, requested: str = "pnp",
                 fallback_reason: str = "", interrupted: bool = False) -> TrackSolution:
    """The per-frame estimates as a solution; `requested` and `fallback_reason` say
    so when they stand in for another method (`interrupted`: because Ctrl-C stopped it)."""
    frames = tuple(pnp_frame(e) for e in estimates)
    details = {"fallback": {"from": requested, "reason": fallback_reason}} if fallback_reason else {}
    return TrackSolution(requested, "pnp", "pnp", frames, tuple(t.name for t in site.targets), fallback_reason,
                         interrupted, details)


# ---------------------------------------------------------------------------
# filter


def _filter_target(index: int, target: Target, detections: Sequence[FrameDetections],
                   estimates: Sequence[FrameEstimate], poses: Mapping[int, PoseSurveySensitivity],
                   camera: CameraModel, site: Site, options: SolveOptions) -> tuple[list, list[str], dict]:
    """Per frame read: the target's SolvedTarget or None, and the filter's status where
    there is none; and the filter's counts."""
    n = len(estimates)
    t_s = np.array([e.stamp_ns for e in estimates], dtype=np.float64) * 1e-9
    frames = np.array([e.frame for e in estimates], dtype=np.int64)
    measured = np.full((n, 3), np.nan)
    measurement_std = np.full((n, 3), np.nan)

    # A frame without its sensitivity is left out: its survey error would enter as white noise.
    sensitivity: dict[int, TargetSurveySensitivity] = {}
    failed = 0
    for i, e in enumerate(estimates):
        if e.targets[index].ok and i in poses:
            try:
                sensitivity[i] = target_survey_sensitivity(detections[i], poses[i], e.targets[index], camera, target)
            except ValueError:
                failed += 1
    if failed:
        warn(f"--method filter: {target.name}: no survey sensitivity of the target, {failed} times; "
             f"those frames are left out")
    poses = {i: poses[i] for i in sensitivity}
    ok = sorted(sensitivity)
    marker_ids = tuple(sorted({m for s in sensitivity.values() for m in s.marker_ids}))
    column = {m: 3 * k for k, m in enumerate(marker_ids)}
    # The calibration's error moves every frame's target and misfit too (about a
    # centimetre and half a pixel for a 0.3 % focal error): states after the survey's.
    intrinsics = intrinsics_prior_std(camera) if options.filter.model_intrinsics else ()
    jacobian = np.zeros((n, 2, 3 * len(marker_ids) + len(intrinsics)))
    for i, s in sensitivity.items():
        jacobian[i] = _state_columns(s.jacobian[:2], s.d_target_d_intrinsics[:2], s.marker_ids, column, intrinsics)
    if ok:
        cams = [estimates[i].camera for i in ok]
        measured[ok] = [estimates[i].targets[index].site_t_target for i in ok]
        # The frame-to-frame scatter of the track is the white noise; the PnP RMS
        # also carries the survey misfit, which the survey states now model.
        empirical = white_noise_from_track(frames[ok], measured[ok][:, :2])
        if empirical is not None:
            white = np.full(len(ok), max(options.filter.measurement_floor_m, empirical))
        else:
            # Ground sampling distance at the target: its distance below the camera
            # over the focal length (a nadir view; the filter's floor covers the rest).
            height = np.array([c.site_T_cam[2, 3] - estimates[i].targets[index].plane_z_m for c, i in zip(cams, ok)])
            gsd = np.where(height > 0, height / camera.fx, np.nan)
            white = pnp_white_std([c.reprojection_rms_px for c in cams], gsd, options.filter)
        measurement_std[ok] = np.column_stack([white, white, np.full(len(ok), options.marker_height_sigma_m)])

    sigma_by_id = {m.marker_id: m.sigma_m for m in site.feature_markers}
    misfits = _spaced_misfits(n, poses, detections, camera, column, intrinsics, options.filter)
    survey = SurveyTerms(marker_ids, [sigma_by_id[m] for m in marker_ids], jacobian, misfits, intrinsics)
    result = filter_track(t_s, frames, measured, measurement_std, options.filter, target.kind, survey=survey)
    if options.rts:
        result = rts_smooth(result)
    solved: list[SolvedTarget | None] = [None] * n
    status = [""] * n
    estimated = result.estimated
    for row, i in enumerate(np.searchsorted(frames, result.frame)):
        if estimated[row]:
            solved[i] = SolvedTarget(result.site_t_target[row], result.std_m[row], result.status[row])
        else:
            status[i] = result.status[row]
    return solved, status, {**result.counts, "measurements": len(ok), "survey_markers": len(marker_ids)}


def _pose_sensitivities(detections: Sequence[FrameDetections], estimates: Sequence[FrameEstimate],
                        camera: CameraModel, site: Site, options: SolveOptions) -> dict[int, PoseSurveySensitivity]:
    """Per frame read where some target has a PnP estimate: how its camera pose moves
    with the survey, computed once for every target of the frame."""
    poses, failed = {}, 0
    for i, e in enumerate(estimates):
        if any(t.ok for t in e.targets):
            try:
                poses[i] = pose_survey_sensitivity(detections[i], e.camera, camera, site,
                                                   intrinsics=options.filter.model_intrinsics)
            except ValueError:
                failed += 1
    if failed:
        warn(f"--method filter: PnP did not re-solve with the survey moved, {failed} times; those frames are left out")
    return poses


def _state_columns(d_survey: np.ndarray, d_intrinsics: np.ndarray, marker_ids: Sequence[int],
                   column: Mapping[int, int], intrinsics: Sequence[float]) -> np.ndarray:
    """A frame's sensitivities (to its own markers' x, y, z, and to the intrinsics)
    spread over the filter's error states: every marker's 3, then the intrinsics."""
    out = np.zeros((len(d_survey), 3 * len(column) + len(intrinsics)))
    for k, m in enumerate(marker_ids):
        out[:, column[m]:column[m] + 3] = d_survey[:, 3 * k:3 * k + 3]
    if len(intrinsics):
        out[:, 3 * len(column):] = d_intrinsics
    return out


def _spaced_misfits(n: int, poses: Mapping[int, PoseSurveySensitivity], detections: Sequence[FrameDetections],
                    camera: CameraModel, column: Mapping[int, int], intrinsics: Sequence[float],
                    options: FilterOptions) -> tuple:
    """Per frame read, the PnP misfit the filter is to take in, or None: the first
    frame of each marker set, and again once its markers have moved
    `misfit_spacing_px` in the image. The misfit's non-survey part (the calibration's
    error) stays while the view stays: taken on every frame of a hover, it would be
    counted as 25 independent measurements a second of one error."""
    if options.misfit_sigma_px is None:
        return ()
    misfits: list[SurveyMisfit | None] = [None] * n
    last_ids, last_px = None, None
    for i in sorted(poses):
        pose = poses[i]
        by_id = detections[i].by_id()
        px = np.array([ideal_centre_px(camera, by_id[m].corners_px) for m in pose.marker_ids])
        if pose.marker_ids == last_ids and np.max(np.hypot(*(px - last_px).T)) < options.misfit_spacing_px:
            continue
        last_ids, last_px = pose.marker_ids, px
        jacobian = _state_columns(pose.d_misfit_d_survey, pose.d_misfit_d_intrinsics, pose.marker_ids, column,
                                  intrinsics)
        misfits[i] = SurveyMisfit(pose.misfit_px, jacobian, options.misfit_sigma_px)
    return tuple(misfits)


def _filter_solution(detections: Sequence[FrameDetections], estimates: Sequence[FrameEstimate],
                     camera: CameraModel, site: Site, options: SolveOptions) -> TrackSolution:
    solved, status, counts = [], [], {}
    poses = _pose_sensitivities(detections, estimates, camera, site, options)
    for index, target in enumerate(site.targets):
        target_solved, target_status, counts[target.name] = _filter_target(index, target, detections, estimates,
                                                                           poses, camera, site, options)
        solved.append(target_solved)
        status.append(target_status)
    frames = tuple(
        SolvedFrame(
            e.frame, e.stamp_ns,
            SolvedCamera(e.camera.site_T_cam) if e.camera.ok else None,
            tuple(track[i] for track in solved),
            tuple(track[i] for track in status),
        )
        for i, e in enumerate(estimates)
    )
    label = "filter_rts" if options.rts else "filter"
    return TrackSolution("filter", "filter", label, frames, tuple(t.name for t in site.targets),
                         details={"rts": options.rts, "targets": counts})


# ---------------------------------------------------------------------------
# smoother


def _smoother_solution(detections: Sequence[FrameDetections], estimates: Sequence[FrameEstimate],
                       camera: CameraModel, site: Site, options: SolveOptions,
                       aids: SmootherAids = SmootherAids()) -> TrackSolution:
    # gtsam is imported only when the smoother runs: pnp and filter runs do without it.
    from skygraph.estimation.online import smooth_online
    from skygraph.estimation.rolling_shutter import refine_readout, smooth_rolling_shutter
    from skygraph.estimation.smoother import smooth

    def solve_flight(frames, seed):
        return smooth(frames, site, camera, options.smoother, seed, aids=aids)

    initial = {e.frame: e.camera.site_T_cam for e in estimates if e.camera.ok}
    rolling: dict = {}
    if options.online:
        # The incremental smoother takes no GPS yet (the CLI says so): the homographies only.
        result = smooth_online(detections, site, camera, options.smoother, initial,
                               aids=SmootherAids(homographies=aids.homographies))
        if camera.readout_time_s > 0:
            rolling = {"readout_time_s": camera.readout_time_s, "refined": False}
    elif options.refine_readout:
        found = refine_readout(detections, site, camera, solve_flight, camera.readout_time_s,
                               options.readout_prior_sigma_s, initial)
        result = found.result
        rolling = {"readout_time_s": round(found.readout_time_s, 6), "readout_sigma_s": round(found.sigma_s, 6),
                   "refined": True, "prior_s": found.prior_s, "prior_sigma_s": found.prior_sigma_s}
    elif camera.readout_time_s > 0:
        result = smooth_rolling_shutter(detections, site, camera, solve_flight, initial)
        rolling = {"readout_time_s": camera.readout_time_s, "refined": False}
    else:
        result = solve_flight(detections, initial)
    label = "smoother_online" if options.online else "smoother"
    details = {
        "status": result.status, "reason": result.reason, "iterations": result.iterations,
        "initial_error": _finite_or_none(result.initial_error), "final_error": _finite_or_none(result.final_error),
        "corners": result.corners, "outlier_corners": result.outlier_corners,
        "unknown_detections": result.unknown_detections,
        "rejected_detections": len(result.rejected_detections),
        **({"intrinsics": dict(zip(("fx", "fy", "skew", "cx", "cy", "k1", "k2", "p1", "p2"),
                                   (round(float(v), 6) for v in result.intrinsics)))}
           if result.intrinsics is not None else {}),
        **({"rejected": [{"frame": f, "marker_id": m} for f, m in result.rejected_detections[:100]]}
           if result.rejected_detections else {}),
        "timings_s": {name: round(seconds, 3) for name, seconds in result.timings_s},
        **({"rolling_shutter": rolling} if rolling else {}),
    }
    latency_s = [seconds for _, seconds in getattr(result, "frame_latency_s", ())]
    if latency_s:
        details["online_latency_ms"] = {"p50": round(1e3 * float(np.percentile(latency_s, 50)), 2),
                                        "p95": round(1e3 * float(np.percentile(latency_s, 95)), 2),
                                        "max": round(1e3 * float(np.max(latency_s)), 2)}
    if options.online and aids.homographies:
        details["homographies_unused"] = result.homographies_unused
    if aids.given:
        details.update(
            homographies=len(aids.homographies), ground_pairs=result.ground_pairs,
            ground_outlier_pairs=result.ground_outlier_pairs, gps_fixes=result.gps_fixes,
            camera_gps_bias_m=(None if result.camera_gps_bias_m is None
                               else [round(float(v), 3) for v in result.camera_gps_bias_m]),
        )
    if not result.ok:
        # DEGENERATE estimates come back "not to be trusted", FAILED and NO_DATA with none:
        # the per-frame method, with its own acceptance checks, is the honest answer then.
        fallback = pnp_solution(estimates, site, "smoother", f"smoother {result.status}: {result.reason}")
        return TrackSolution("smoother", "pnp", "pnp", fallback.frames, fallback.target_names,
                             fallback.fallback_reason, details={**fallback.details, "smoother": details})

    row_of = {e.frame: i for i, e in enumerate(estimates)}
    cameras: list[SolvedCamera | None] = [None] * len(estimates)
    for state in result.cameras:
        cameras[row_of[state.frame]] = SolvedCamera(state.site_T_cam, state.covariance)
    targets: list[list[SolvedTarget | None]] = [[None] * len(site.targets) for _ in estimates]
    index_of = {t.name: k for k, t in enumerate(site.targets)}
    for track in result.targets:
        k = index_of[track.name]
        for state in track.states:
            targets[row_of[state.frame]][k] = SolvedTarget(state.site_t_target, state.std_m,
                                                           "observed" if state.observed else "bridged")
    frames = tuple(SolvedFrame(e.frame, e.stamp_ns, cameras[i], tuple(targets[i])) for i, e in enumerate(estimates))
    return TrackSolution("smoother", "smoother", label, frames, tuple(t.name for t in site.targets),
                         details=details, features=tuple(result.features))


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None
