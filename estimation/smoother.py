"""Batch factor-graph smoother over a whole flight: detections in, smoothed states out.

    result = smooth(frames, site, camera, SmootherOptions(), initial_site_T_cam=pnp_poses)

Every corner of every detected marker, feature or target, is projected through
the real lens model (gtsam.Cal3DS2) in C++ factors: a marker pose, four site
corner points tied to it by BearingRangeFactor3D, each seen by a
GenericProjectionFactorCal3DS2 (GeneralSFMFactor2Cal3DS2 when the intrinsics
are refined); see skygraph.estimation.factors. Measured against the alternatives
(scripts/bench_smoother.py, 8,000 corners, one Gauss-Newton step: linearise,
order, eliminate, solve):

- bearing-range ties (chosen): 8.8 us per corner (linearise alone 2.0 us);
- ReferenceFrameFactorPoint3Pose3 to shared local-corner variables: 16 us,
  and numerically fragile: with 1e-6 m ties next to 5 cm survey priors
  GTSAM's Cholesky declared the flight indeterminate (LM stalled at its first
  step, Marginals threw);
- CustomFactor projecting site_T_marker * corner in Python: 15 us per step,
  13 us of it the Python linearisation alone, paid again at every error
  evaluation of LM's trial steps;
- PlanarProjectionFactor3: 5.3 us, the fastest, but it projects a constant
  landmark through Pose3::FromPose2(wTb) * bTc, so the marker pose must be
  its inverse, marker_T_site, as a Pose2 with its height dropped: the survey
  prior on a marker's centre, a target's fixed height and any motion model
  would act on that inverse, where yaw couples into translation (1 mrad of
  yaw moves the inverse translation by 0.1 m at 100 m from the origin).

Whole flights (hovering drone at 20 m, 6 feature markers, a roller, 28 corners
a frame, 2 cores shared): 300 frames 0.04 s per LM iteration, 10 iterations,
Marginals 0.7 s; 3,000 frames 0.47 s per iteration (elimination 80 %,
linearisation 20 %), 9 iterations, Marginals 12 s.

Aids (optional, skygraph.estimation.homography_factors and skygraph.estimation.gps_factors):
ground homographies add a landmark per point pair, three factors each; 300
frames with 30 pairs between every consecutive pair cost 0.22 s per LM
iteration instead of 0.06 s and build in 1.3 s instead of 0.4 s, so pair only
the frames that need it (few feature markers). GPS factors cost next to nothing.

Solve: Levenberg-Marquardt on the whole graph, eliminated in
skygraph.estimation.ordering's nested dissection over time (cost per frame flat in the
flight's length, where COLAMD's grows), one iteration at a time so the reason
it stops can be told; then every reported covariance, exactly, from one
recursion down the Bayes tree (skygraph.estimation.covariance), about 10x cheaper than
gtsam.Marginals queried per key (scripts/bench_smoother.py). Corner residuals
(gate, outlier counts, per-frame RMS) are projected in numpy from the solution,
equal to the factors' own errors (tests/test_smoother.py).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Mapping, Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, HomographyObservation, Site
from skygraph.estimation import covariance, factors, graph as graphs, keys, ordering
from skygraph.estimation.graph import Observation
from skygraph.estimation import homography_factors as ground
from skygraph.estimation.types import (
    CONVERGED,
    DEGENERATE,
    FAILED,
    MAX_ITERATIONS,
    NO_DATA,
    CameraState,
    FeatureState,
    GpsFixes,
    SmootherOptions,
    SmootherResult,
    TargetState,
    TargetTrack,
)


GATE_ROUNDS = 4
"""Solves again at most this many times, leaving out one detection per frame each time."""


def smooth(
    frames: Sequence[FrameDetections],
    site: Site,
    camera: CameraModel,
    options: SmootherOptions = SmootherOptions(),
    initial_site_T_cam: Mapping[int, np.ndarray] | None = None,
    *,
    homographies: Sequence[HomographyObservation] = (),
    target_gps: Mapping[str, GpsFixes] | None = None,
    camera_gps: GpsFixes | None = None,
    parallel: bool | None = None,
) -> SmootherResult:
    """Smooth a flight. `initial_site_T_cam` (frame -> 4x4, e.g. the PnP result)
    seeds the cameras it covers; the rest start from a homography of the feature
    markers. Expected failures are a status and a reason, not an exception.

    Optional aids: `homographies`, ground homographies between frames given
    (skygraph.frontend.homography), keep cameras constrained where few markers are seen;
    `target_gps`, a rover's fixes per target name, carry a target where its
    marker is not seen; `camera_gps`, the drone's fixes (metre-level, with a
    learnt bias: skygraph.estimation.gps_factors).

    A flight of more than `options.chunk_frames` frames is solved in overlapping
    chunks (skygraph.estimation.chunking: memory bounded by the chunk, not the flight), with
    each chunk's covariances and states recovered in a forked child beside the next
    chunk's solve when `parallel` (None: when there is a second core); the answer
    is the same either way."""
    if options.chunk_frames is not None and len(frames) > options.chunk_frames:
        from skygraph.estimation.chunking import smooth_chunked  # it builds on this module's steps

        return smooth_chunked(frames, site, camera, options, initial_site_T_cam, homographies=homographies,
                              target_gps=target_gps, camera_gps=camera_gps, parallel=parallel)
    started = time.perf_counter()
    problem = graphs.index_problem(frames, site, camera, options, homographies=homographies,
                                   target_gps=target_gps, camera_gps=camera_gps)
    if not problem.camera_frames:
        return SmootherResult(NO_DATA, "no frame shows a marker of the site", 0, 0.0, 0.0)
    if not problem.features_seen:
        return SmootherResult(
            NO_DATA, "no feature marker seen in any frame: nothing ties the cameras to the site frame", 0, 0.0, 0.0
        )

    initial = graphs.initial_values(problem, initial_site_T_cam, options)
    graph, projections = graphs.build_graph(problem, initial, options)
    built = time.perf_counter()

    initial_error = graph.error(initial)
    calibration = None if options.refine_intrinsics else factors.cal3ds2(camera)
    status, reason, values, iterations = _optimise(graph, initial, options, ordering.flight_ordering(problem, initial))
    rejected: tuple[tuple[int, int], ...] = ()
    residuals_px = None
    for _ in range(GATE_ROUNDS if options.gate_sigma is not None else 0):
        if values is None:
            break
        residuals_px = _corner_residuals_px(values, projections, calibration)
        worst = _inconsistent_detections(problem, projections, residuals_px, options)
        if not worst:
            break
        # Solve again without them, from where the robust solve put the cameras:
        # the kernel only bounds a misread's pull, leaving it out removes it.
        rejected += worst
        dropped = set(worst)
        frames = [replace(f, markers=tuple(m for m in f.markers if (f.frame, m.marker_id) not in dropped))
                  for f in frames]
        problem = graphs.index_problem(frames, site, camera, options, homographies=homographies,
                                       target_gps=target_gps, camera_gps=camera_gps)
        solved = {frame: values.atPose3(keys.camera_key(frame)).matrix() for frame in problem.camera_frames
                  if values.exists(keys.camera_key(frame))}
        initial = graphs.initial_values(problem, solved, options)
        graph, projections = graphs.build_graph(problem, initial, options)
        status, reason, values, more = _optimise(graph, initial, options, ordering.flight_ordering(problem, initial))
        iterations += more
        residuals_px = None
    optimised = time.perf_counter()
    if values is None:
        return SmootherResult(status, reason, iterations, initial_error, float("nan"),
                              corners=4 * len(problem.observations),
                              timings_s=(("build", built - started), ("optimise", optimised - built)))

    marginals = None
    if options.compute_covariance:
        try:
            marginals = _marginal_covariances(graph, values, problem)
        except RuntimeError as error:
            status = DEGENERATE
            reason = (f"covariance recovery failed ({_first_line(error)}): the geometry leaves a state free "
                      f"({len(problem.features_seen)} feature markers seen)")
    if residuals_px is None:  # the gate's, when it found nothing to leave out (the same graph and values)
        residuals_px = _corner_residuals_px(values, projections, calibration)
    cameras = _camera_states(problem, values, marginals, projections, residuals_px)
    if marginals is not None and status != DEGENERATE:
        weakest = max(cameras, key=lambda c: float(np.max(c.rotation_std_rad)))
        worst = float(np.max(weakest.rotation_std_rad))
        if worst > options.max_camera_rotation_std_rad:
            status = DEGENERATE
            reason = (
                f"camera rotation std {worst:.3g} rad at frame {weakest.frame} exceeds "
                f"{options.max_camera_rotation_std_rad:g} rad: too few or too close feature markers "
                f"({len(problem.features_seen)} feature markers seen) to fix the camera's attitude"
            )
    ground_residuals = [ground.pair_residuals_px(p, values, options, calibration) for p in problem.ground]
    ground_outliers = sum(int(np.sum(np.any(r > options.outlier_sigma * options.ground_pixel_sigma_px, axis=1)))
                          for r in ground_residuals)
    sigmas = (residuals_px / np.array([o.sigma_px for o, _ in projections])[:, None]).ravel()
    outliers = int(np.sum(sigmas > options.outlier_sigma))
    median_sigmas = float(np.median(sigmas))
    if median_sigmas > options.max_median_residual_sigma:
        status = FAILED
        reason = (
            f"median corner residual {median_sigmas:.3g} sigmas after {iterations} iterations: a wrong local "
            f"minimum or inconsistent data (the survey, the camera model or marker ids)"
        )
    finished = time.perf_counter()
    return SmootherResult(
        status=status,
        reason=reason,
        iterations=iterations,
        initial_error=initial_error,
        final_error=graph.error(values),
        cameras=cameras,
        targets=_target_tracks(problem, values, marginals),
        features=_feature_states(problem, values, marginals),
        outlier_corners=outliers,
        corners=4 * len(problem.observations),
        unknown_detections=problem.ignored_detections,
        rejected_detections=rejected,
        intrinsics=values.atCal3DS2(keys.calibration_key()).vector() if options.refine_intrinsics else None,
        timings_s=(("build", built - started), ("optimise", optimised - built), ("covariance", finished - optimised)),
        ground_pairs=sum(len(p.pixels_a) for p in problem.ground),
        ground_outlier_pairs=ground_outliers,
        gps_fixes=sum(len(f) for f in problem.target_fixes.values()) + len(problem.camera_fixes),
        camera_gps_bias_m=(values.atPoint3(keys.camera_gps_bias_key(problem.camera_fixes[-1].bias_index))
                           if problem.camera_fixes else None),
    )


def _corner_residuals_px(values: gtsam.Values, projections, calibration: gtsam.Cal3DS2 | None) -> np.ndarray:
    """Per projected observation (rows, in `projections`' order), its four corners'
    reprojection errors in pixels: what each projection factor's unwhitenedError
    gives (tests/test_smoother.py pins it to 1e-9 px), computed for all corners at
    once in numpy (a Python call per factor cost 2.5 s on 15,000 frames). Infinite
    where the corner falls behind the camera (GTSAM's factors return a constant
    there, which would hide it). `calibration` as build_graph takes it: None when
    the intrinsics are the variable K(0) of `values`."""
    if not projections:
        return np.zeros((0, keys.CORNERS))
    observations = [o for o, _ in projections]
    frames = sorted({o.frame for o in observations})
    row = {f: i for i, f in enumerate(frames)}
    site_T_cam = np.array([values.atPose3(keys.camera_key(f)).matrix() for f in frames])
    points: dict[int, np.ndarray] = {}
    site_keys = [k for o in observations for k in graphs.site_corner_keys(o)]
    for key in site_keys:
        if key not in points:
            points[key] = values.atPoint3(key)
    site_points = np.array([points[k] for k in site_keys])
    camera = np.repeat(np.array([row[o.frame] for o in observations]), keys.CORNERS)
    rotation, centre = site_T_cam[camera, :3, :3], site_T_cam[camera, :3, 3]
    in_camera = np.einsum("nji,nj->ni", rotation, site_points - centre)
    K = calibration if calibration is not None else values.atCal3DS2(keys.calibration_key())
    predicted, ahead = factors.project_cal3ds2(K, in_camera)
    measured = np.concatenate([o.corners_px for o in observations])
    errors = np.linalg.norm(predicted - measured, axis=1)
    errors[~ahead] = np.inf
    return errors.reshape(-1, keys.CORNERS)


def _inconsistent_detections(problem, projections, residuals_px, options: SmootherOptions
                             ) -> tuple[tuple[int, int], ...]:
    """(frame, marker id) of the detection per frame that the robust solution explains
    worst, where that is beyond the gate: its corners' RMS residual above
    `gate_sigma` sigmas and above `gate_sigma` times the flight's median (so a camera
    model that is off everywhere gates nothing). A misread id, a marker seen where it
    is not, or a swapped pair lands tens of sigmas off once the rest of the flight
    has placed the markers."""
    sigma_px = np.array([observation.sigma_px for observation, _ in projections])
    rms = np.sqrt(np.mean(np.square(residuals_px), axis=1)) / sigma_px if len(projections) else np.zeros(0)
    if len(rms) == 0:
        return ()
    finite = rms[np.isfinite(rms)]
    gate = options.gate_sigma * max(1.0, float(np.median(finite)) if len(finite) else 1.0)
    # Only the worst of each frame: one misread drags its frame's camera, and with it
    # the frame's other markers, which come back inside the gate once it is gone.
    worst: dict[int, tuple[float, Observation]] = {}
    for (observation, _), value in zip(projections, rms):
        value = value if np.isfinite(value) else math.inf  # behind the camera counts as inconsistent
        if value > gate and value > worst.get(observation.frame, (-1.0, None))[0]:
            worst[observation.frame] = (value, observation)
    site = problem.site
    return tuple(
        (frame, site.targets[o.marker_index].marker_id if o.is_target else site.feature_markers[o.marker_index].marker_id)
        for frame, (_, o) in sorted(worst.items()))


def _optimise(graph, initial, options: SmootherOptions, elimination: gtsam.Ordering | None = None):
    """LM one iteration at a time, so the reason it stopped can be told. `elimination`:
    the ordering (skygraph.estimation.ordering.flight_ordering: cost per frame flat in the
    flight's length, where COLAMD's grows); None: COLAMD."""
    params = gtsam.LevenbergMarquardtParams()
    if elimination is not None:
        params.setOrdering(elimination)
    params.setMaxIterations(options.max_iterations)
    params.setRelativeErrorTol(options.relative_error_tol)
    params.setAbsoluteErrorTol(options.absolute_error_tol)
    try:
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        error = optimizer.error()
        while True:
            optimizer.iterate()
            new_error = optimizer.error()
            if not np.isfinite(new_error):
                return FAILED, f"error became {new_error} at iteration {optimizer.iterations()}", None, optimizer.iterations()
            if gtsam.checkConvergence(options.relative_error_tol, options.absolute_error_tol, 0.0, error, new_error):
                return (CONVERGED, f"error decrease {error - new_error:.3g} below tolerance after "
                        f"{optimizer.iterations()} iterations", optimizer.values(), optimizer.iterations())
            if optimizer.iterations() >= options.max_iterations:
                return (MAX_ITERATIONS, f"stopped at max_iterations={options.max_iterations}, error still "
                        f"decreasing by {error - new_error:.3g}", optimizer.values(), optimizer.iterations())
            if optimizer.lambda_() > params.getlambdaUpperBound():
                return (CONVERGED, f"no further decrease found (LM damping at its bound) after "
                        f"{optimizer.iterations()} iterations", optimizer.values(), optimizer.iterations())
            error = new_error
    except RuntimeError as error:
        text = _first_line(error)
        if "Indeterminant" in text or "indeterminant" in text:
            return DEGENERATE, f"the linear system is singular ({text}): some state is unobservable", None, 0
        return FAILED, f"optimiser error: {text}", None, 0


def _marginal_covariances(graph, values, problem) -> dict[int, np.ndarray]:
    """Marginal covariance of every reported pose (cameras, targets, feature markers),
    exact, from one elimination in flight order (skygraph.estimation.covariance: gtsam.Marginals'
    answer at a fraction of its per-key cost); RuntimeError when the system is singular."""
    wanted = [keys.camera_key(f) for f in problem.camera_frames]
    wanted += [keys.target_pose_key(t, f) for t, frames in problem.target_frames.items() for f in frames]
    wanted += [keys.feature_key(m) for m in problem.features_seen]
    return covariance.marginal_covariances(graph, values, wanted, ordering.flight_ordering(problem, values))


def _first_line(error: Exception) -> str:
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def _translation_cov_site(pose: gtsam.Pose3, cov6: np.ndarray) -> np.ndarray:
    R = pose.rotation().matrix()
    return R @ cov6[3:, 3:] @ R.T


def _camera_states(problem, values, marginals, projections, residuals_px,
                   before: float = math.inf) -> tuple[CameraState, ...]:
    """The cameras of frames before `before` (a chunk's hand-over; all by default)."""
    squared: dict[int, list[float]] = {}
    features_in_frame: dict[int, int] = {}
    for (observation, _), residuals in zip(projections, residuals_px):
        squared.setdefault(observation.frame, []).extend(residuals * residuals)
        if not observation.is_target:
            features_in_frame[observation.frame] = features_in_frame.get(observation.frame, 0) + 1
    states = []
    for frame in (f for f in problem.camera_frames if f < before):
        key = keys.camera_key(frame)
        pose = values.atPose3(key)
        states.append(
            CameraState(
                frame=frame,
                stamp_ns=problem.stamps_ns[frame],
                site_T_cam=pose.matrix(),
                covariance=marginals[key] if marginals is not None else None,
                markers_seen=features_in_frame.get(frame, 0),
                reprojection_rms_px=float(np.sqrt(np.mean(squared[frame]))) if frame in squared else float("nan"),
            )
        )
    return tuple(states)


def _target_tracks(problem, values, marginals, before: float = math.inf) -> tuple[TargetTrack, ...]:
    """Every target's track over its frames before `before` (all by default; a track
    may then be empty)."""
    tracks = []
    for t, frames in problem.target_frames.items():
        target = problem.site.targets[t]
        observed = {o.frame for o in problem.observations if o.is_target and o.marker_index == t}
        states = []
        for frame in (f for f in frames if f < before):
            key = keys.target_pose_key(t, frame)
            pose = values.atPose3(key)
            cov = _translation_cov_site(pose, marginals[key]) if marginals is not None else None
            states.append(TargetState(frame, problem.stamps_ns[frame], pose.translation(), factors.yaw_of(pose), cov,
                                      frame in observed))
        tracks.append(TargetTrack(target.name, target.marker_id, tuple(states)))
    return tuple(tracks)


def _feature_states(problem, values, marginals) -> tuple[FeatureState, ...]:
    states = []
    for m in problem.features_seen:
        key = keys.feature_key(m)
        pose = values.atPose3(key)
        marker = problem.site.feature_markers[m]
        cov = _translation_cov_site(pose, marginals[key]) if marginals is not None else None
        states.append(FeatureState(marker.marker_id, pose.translation(), factors.yaw_of(pose), cov,
                                   marker.site_t_marker, problem.frames_seen(m, False)))
    return tuple(states)
