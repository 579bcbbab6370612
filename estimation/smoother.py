"""Batch factor-graph smoother over a whole flight: detections in, smoothed states out.

    result = smooth(frames, site, camera, SmootherOptions(), initial_site_T_cam=pnp_poses)

Every corner of every detected marker, feature or target, is projected through
the real lens model (gtsam.Cal3DS2) in C++ factors: a marker pose, four site
corner points tied to it by BearingRangeFactor3D, each seen by a
GenericProjectionFactorCal3DS2 (GeneralSFMFactor2Cal3DS2 when the intrinsics
are refined); see skygraph.estimation.factors. Bearing-range ties rather than
the alternatives (ReferenceFrameFactorPoint3Pose3 to shared local corners,
numerically fragile beside the survey priors; a Python CustomFactor, slow;
PlanarProjectionFactor3, whose constant landmark would put the survey prior
and the motion model on the marker pose's inverse) keep each prior on the
state it describes.

Optional aids (skygraph.estimation.homography_factors, skygraph.estimation.gps_factors):
ground homographies add a landmark per point pair, three factors each, so they
are worth pairing only for the frames that need them (few feature markers);
GPS fixes add one factor each.

Steps: skygraph.estimation.graph builds the problem, its first guess and its
graph; skygraph.estimation.gate runs Levenberg-Marquardt (skygraph.estimation.lm,
eliminated in skygraph.estimation.ordering's nested dissection over time) and
the consistency gate; skygraph.estimation.states reads back every reported
state with its exact marginal covariance (skygraph.estimation.covariance);
skygraph.estimation.checks turns the numbers into the status. A flight longer
than SmootherOptions.chunk_frames is solved in chunks (skygraph.estimation.chunking).
"""

from __future__ import annotations

import time
from typing import Mapping, Sequence

import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, Site
from skygraph.estimation import checks, factors, graph as graphs, keys, ordering, states
from skygraph.estimation import homography_factors as ground
from skygraph.estimation.chunking import smooth_chunked
from skygraph.estimation.gate import Built, gated_optimise
from skygraph.estimation.types import DEGENERATE, FAILED, NO_DATA, SmootherAids, SmootherOptions, SmootherResult


def smooth(
    frames: Sequence[FrameDetections],
    site: Site,
    camera: CameraModel,
    options: SmootherOptions = SmootherOptions(),
    initial_site_T_cam: Mapping[int, np.ndarray] | None = None,
    *,
    aids: SmootherAids = SmootherAids(),
    parallel: bool | None = None,
) -> SmootherResult:
    """Smooth a flight. `initial_site_T_cam` (frame -> 4x4, e.g. the PnP result)
    seeds the cameras it covers; the rest start from a homography of the feature
    markers. Expected failures are a status and a reason, not an exception.

    Optional `aids`: ground homographies between frames given
    (skygraph.frontend.homography) keep cameras constrained where few markers
    are seen; a rover's fixes per target name carry a target where its marker
    is not seen; the drone's fixes (metre-level, with a learnt bias:
    skygraph.estimation.gps_factors) hold the cameras.

    A flight of more than `options.chunk_frames` frames is solved in overlapping
    chunks (skygraph.estimation.chunking: memory bounded by the chunk, not the flight), with
    each chunk's covariances and states recovered in a forked child beside the next
    chunk's solve when `parallel` (None: when there is a second core); the answer
    is the same either way."""
    if options.chunk_frames is not None and len(frames) > options.chunk_frames:
        return smooth_chunked(frames, site, camera, options, initial_site_T_cam, aids=aids, parallel=parallel)
    started = time.perf_counter()

    def index(frames: Sequence[FrameDetections]):
        return graphs.index_problem(frames, site, camera, options, aids)

    problem = index(frames)
    if not problem.camera_frames:
        return SmootherResult(NO_DATA, checks.NO_SITE_MARKER, 0, 0.0, 0.0)
    if not problem.features_seen:
        return SmootherResult(NO_DATA, checks.NO_FEATURE_MARKER, 0, 0.0, 0.0)

    def build(kept: Sequence[FrameDetections], given: Mapping[int, np.ndarray] | None) -> Built:
        # The first build's frames are those indexed above.
        problem_kept = problem if kept is frames else index(kept)
        initial = graphs.initial_values(problem_kept, given, options)
        graph, projections = graphs.build_graph(problem_kept, initial, options)
        return Built(problem_kept, initial, graph, projections, ordering.flight_ordering(problem_kept, initial))

    calibration = None if options.refine_intrinsics else factors.calibration(camera)
    indexed = time.perf_counter()
    gated = gated_optimise(frames, initial_site_T_cam, build, options, calibration)
    built = indexed + gated.build_s
    optimised = time.perf_counter()
    status, reason, values, iterations = gated.lm.status, gated.lm.reason, gated.lm.values, gated.iterations
    problem, graph, projections = gated.built.problem, gated.built.graph, gated.built.projections
    initial_error = gated.initial_error
    if values is None:
        return SmootherResult(status, reason, iterations, initial_error, float("nan"),
                              corners=4 * len(problem.observations),
                              timings_s=(("build", built - started), ("optimise", optimised - built)))

    marginals = None
    if options.compute_covariance:
        try:
            marginals = states.reported_covariances(graph, values, problem)
        except RuntimeError as error:
            status = DEGENERATE
            reason = checks.covariance_failure(checks.first_line(error), len(problem.features_seen))
    residuals_px = gated.residuals_px
    cameras = states.camera_states(problem, values, marginals, projections, residuals_px)
    if marginals is not None and status != DEGENERATE:
        weak = checks.attitude_failure(cameras, options.max_camera_rotation_std_rad, len(problem.features_seen))
        if weak is not None:
            status, reason = DEGENERATE, weak
    ground_residuals = [ground.pair_residuals_px(p, values, options, calibration) for p in problem.ground]
    ground_outliers = sum(int(np.sum(np.any(r > options.outlier_sigma * options.ground_pixel_sigma_px, axis=1)))
                          for r in ground_residuals)
    sigmas = (residuals_px / np.array([o.sigma_px for o, _ in projections])[:, None]).ravel()
    outliers = int(np.sum(sigmas > options.outlier_sigma))
    failure = checks.median_residual_failure(sigmas, options.max_median_residual_sigma, f"after {iterations} iterations")
    if failure is not None:
        status, reason = FAILED, failure
    finished = time.perf_counter()
    return SmootherResult(
        status=status,
        reason=reason,
        iterations=iterations,
        initial_error=initial_error,
        final_error=graph.error(values),
        cameras=cameras,
        targets=states.target_tracks(problem, values, marginals),
        features=states.feature_states(problem, values, marginals),
        outlier_corners=outliers,
        corners=4 * len(problem.observations),
        unknown_detections=problem.ignored_detections,
        rejected_detections=gated.rejected,
        intrinsics=values.atCal3DS2(keys.calibration_key()).vector() if options.refine_intrinsics else None,
        timings_s=(("build", built - started), ("optimise", optimised - built), ("covariance", finished - optimised)),
        ground_pairs=sum(len(p.pixels_a) for p in problem.ground),
        ground_outlier_pairs=ground_outliers,
        gps_fixes=sum(len(f) for f in problem.target_fixes.values()) + len(problem.camera_fixes),
        camera_gps_bias_m=(values.atPoint3(keys.camera_gps_bias_key(problem.camera_fixes[-1].bias_index))
                           if problem.camera_fixes and not problem.camera_fixes[-1].absolute else None),
    )
