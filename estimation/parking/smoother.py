"""Factor-graph smoother of a parking manoeuvre (`skygraph park --method smoother`):
spot corners and the roof marker in, a spot map, the car's trajectory and
car-to-corner distances with their uncertainty out.

    result = smooth_parking(spots, markers, camera, vehicle, ParkingOptions())

The problem, first guess and graph: skygraph.estimation.parking.graph; the
options and results, with the map frame they are in:
skygraph.estimation.parking.types.

Solve: Levenberg-Marquardt (skygraph.estimation.lm), then gtsam.Marginals; the
covariances are read from one joint marginal per `covariance_chunk_frames` car
poses with every corner. The status rules are skygraph.estimation.checks'.

Distances: per frame, from the car origin to every mapped corner, in the
ground plane; the 1-sigma propagates the joint marginal covariance of the car
pose and the corner (cross terms included) through the distance's Jacobian.
The cross terms matter: car and corner are placed through the same cameras, so
the map frame's own error (the first car pose's yaw, the scale) largely
cancels; leaving them out would overstate the std of a distant corner several
times. Each corner's own detection bias (`corner_bias_sigma_px`, the part of
its error that more frames do not shrink) is added to its covariance, and so
to every distance's std.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, FrameSpots, Vehicle
from skygraph.estimation import checks, factors, keys, lm
from skygraph.estimation.parking.graph import (
    ParkingProblem, Sighting, build_graph, index_parking, initial_values, vehicle_pose_key,
)
from skygraph.estimation.parking.types import (
    CornerDistances, ParkingCamera, ParkingOptions, ParkingResult, SpotCorner, VehicleState,
)
from skygraph.estimation.rolling_shutter import frame_time_markers
from skygraph.estimation.types import DEGENERATE, FAILED, NO_DATA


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
    if camera.readout_time_s > 0:  # a rolling shutter: the roof marker's corners at their frames' times
        markers = frame_time_markers(sorted(markers, key=lambda f: f.frame), camera)
    problem = index_parking(spots, markers, camera, vehicle, options)
    counts = dict(corner_observations=sum(not s.is_marker for s in problem.sightings),
                  marker_observations=len(problem.marker_frames), duplicate_spots=problem.duplicate_spots)
    if not problem.marker_frames:
        return ParkingResult(NO_DATA, f"roof marker {vehicle.marker_id} never seen: nothing places the car or gives "
                             "the scale", **counts)
    if not problem.corner_keys:
        return ParkingResult(NO_DATA, "no spot corner seen: nothing on the ground to map", **counts)

    initial = initial_values(problem)
    graph, first, order = build_graph(problem, initial, options)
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


def _covariances(marginals: gtsam.Marginals, problem: ParkingProblem, values: gtsam.Values,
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


def _corner_bias_variance(problem: ParkingProblem, values: gtsam.Values, options: ParkingOptions) -> dict[int, float]:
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


def _vehicle_states(problem: ParkingProblem, values: gtsam.Values,
                    covariances: _Covariances | None) -> tuple[VehicleState, ...]:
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


def _corner_states(problem: ParkingProblem, values: gtsam.Values,
                   covariances: _Covariances | None) -> tuple[SpotCorner, ...]:
    seen: dict[int, int] = {}
    for s in problem.sightings:
        if not s.is_marker:
            seen[s.key] = seen.get(s.key, 0) + 1
    states = []
    for (spot_id, corner), key in problem.corner_keys.items():
        cov = covariances.corner[key][:2, :2] if covariances is not None else None
        states.append(SpotCorner(spot_id, corner, values.atPoint3(key)[:2], cov, seen[key]))
    return tuple(states)


def _distances(problem: ParkingProblem, values: gtsam.Values, covariances: _Covariances | None,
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


def _camera_states(problem: ParkingProblem, values: gtsam.Values, order: list[Sighting],
                   residuals: np.ndarray) -> tuple[ParkingCamera, ...]:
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
