"""The incremental solver behind the online smoother (skygraph.estimation.online),
and the steps that give each new variable the linearisation point it keeps.

    solver = IncrementalSolver(lag_s=0.1, relinearize=False)
    guess = resect_camera(camera_key, start, constraints, fixed)
    solver.update(graph, values, stamps_s)

`IncrementalSolver` is gtsam.IncrementalFixedLagSmoother (a lag in seconds:
variables stamped before the newest stamp minus the lag are marginalised) or
plain gtsam.ISAM2 over the whole history (no lag), behind one interface.

With a fixed lag the online smoother runs with relinearisation off (gtsam's
fixed-lag smoother relinearising can meet an indeterminate system near a
twist, a camera or a marker and fail): every variable stays linearised where
it entered, and so must enter at its own optimum. Hence `resect_camera`
(Gauss-Newton on a new camera alone, on the markers already known), and
`ground_marginal` (a ground homography's landmarks eliminated as they enter:
one linear factor on its two cameras, exactly what the landmarks as variables
would give without relinearisation, and no landmarks for the solver to
marginalise). Marginalising linear factors is exact, so the estimates do not
depend on the lag; a longer lag only costs time.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import gtsam
import numpy as np

from skygraph.estimation import factors, graph as graphs, keys
from skygraph.estimation import homography_factors as ground

RESECTION_STEPS = 4
"""Gauss-Newton steps of a new camera on the known markers (from a PnP or
extrapolated start, the second step already moves it by micrometres)."""


class IncrementalSolver:
    """iSAM2 with or without a fixed lag, behind one interface: `update` with new
    factors, new values and (fixed lag) every key's stamp in seconds, then read
    the current estimate and marginal covariance of any key it holds."""

    def __init__(self, lag_s: float | None, relinearize: bool):
        params = gtsam.ISAM2Params()  # relinearisation, when on, at gtsam's defaults (0.1, every 10th update)
        params.enableRelinearization = relinearize
        # Marginalised factors leave holes; refill them so the factor array stays bounded.
        params.findUnusedFactorSlots = True
        self.lag_s = lag_s
        """Seconds of history kept; None: the whole history."""
        if lag_s is None:
            self._isam = gtsam.ISAM2(params)
            self._fixed_lag = None
        else:
            self._fixed_lag = gtsam.IncrementalFixedLagSmoother(lag_s, params)
            self._isam = None

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps_s: Mapping[int, float]) -> None:
        if self._fixed_lag is not None:
            self._fixed_lag.update(graph, values, dict(stamps_s))
        else:
            self._isam.update(graph, values)

    @property
    def _backend(self):
        return self._fixed_lag if self._fixed_lag is not None else self._isam

    def pose(self, key: int) -> gtsam.Pose3:
        return self._backend.calculateEstimatePose3(key)

    def point(self, key: int) -> np.ndarray:
        return self._backend.calculateEstimatePoint3(key)

    def vector(self, key: int) -> np.ndarray:
        return self._backend.calculateEstimateVector(key)

    def calibration(self, key: int) -> gtsam.Cal3DS2:
        return self._backend.calculateEstimateCal3DS2(key)

    def covariance(self, key: int) -> np.ndarray:
        return self._backend.marginalCovariance(key)


def resect_camera(camera_key: int, guess: gtsam.Pose3, constraints: Sequence[gtsam.NonlinearFactorGraph],
                  fixed: gtsam.Values) -> gtsam.Pose3:
    """Gauss-Newton on the camera alone from `guess`, everything else the
    constraints touch held at `fixed` (the known markers' corners at their
    current estimates, new ground landmarks on the keyframe's rays), at most
    RESECTION_STEPS steps; `guess` itself when that is better (a start far off
    may wander) or the system is singular. A camera that enters at its own
    optimum keeps its projections' robust weights those of its noise."""
    if not constraints:
        return guess
    values = gtsam.Values(fixed)
    values.insert(camera_key, guess)
    start_error = error_at(constraints, values, camera_key, guess)
    pose = guess
    for _ in range(RESECTION_STEPS):
        H, g = np.zeros((6, 6)), np.zeros(6)
        for constraint in constraints:
            for i in range(constraint.size()):
                A, b = constraint.at(i).linearize(values).jacobian()
                H += A[:, :6].T @ A[:, :6]
                g += A[:, :6].T @ b
        try:
            step = np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            return guess
        pose = pose.retract(step)
        values.update(camera_key, pose)
        if np.max(np.abs(step)) < 1e-7:
            break
    return pose if error_at(constraints, values, camera_key, pose) <= start_error else guess


def ground_marginal(pairs: ground.GroundPairs, landmarks: gtsam.NonlinearFactorGraph, at: gtsam.Values,
                    camera_key: int, guess: gtsam.Pose3,
                    calibration: gtsam.Cal3DS2 | None = None) -> gtsam.LinearContainerFactor:
    """One homography's landmarks eliminated at once: their factors (`landmarks`)
    linearised at `at` (camera a and the landmarks) with camera b (`camera_key`)
    at `guess` and the refined intrinsics at `calibration` (None: not refined),
    the landmarks marginalised out (Schur complement); a linear factor on
    cameras a and b (and the intrinsics) is left."""
    at = gtsam.Values(at)
    at.insert(camera_key, guess)
    if calibration is not None:
        at.insert(keys.calibration_key(), calibration)
    linear = landmarks.linearize(at)
    _, rest = linear.eliminatePartialSequential(pairs.landmark_keys())
    marginal = gtsam.HessianFactor(rest)
    point = gtsam.Values()
    for key in marginal.keys():
        if key == keys.calibration_key():
            point.insert(key, at.atCal3DS2(key))
        else:
            point.insert(key, at.atPose3(key))
    return gtsam.LinearContainerFactor(marginal, point)


def target_from_rays(site_T_cam: gtsam.Pose3, observation: graphs.Observation,
                     height_m: float) -> gtsam.Pose3 | None:
    """A target marker's planar pose where its corner rays meet the plane
    z = height_m (its yaw from the corners); None when a ray misses it."""
    corners = graphs.ray_plane(site_T_cam, observation.ideal_xy, height_m)
    if corners is None:
        return None
    centre = corners.mean(axis=0)
    centre[2] = height_m
    return factors.planar_pose(centre, graphs.yaw_from_corners(corners))


def error_at(constraints: Sequence[gtsam.NonlinearFactorGraph], values: gtsam.Values, camera_key: int,
             pose: gtsam.Pose3) -> float:
    """The constraints' error with the camera at `pose` (`values` holds the rest)."""
    trial = gtsam.Values(values)
    if trial.exists(camera_key):
        trial.update(camera_key, pose)
    else:
        trial.insert(camera_key, pose)
    return sum(c.error(trial) for c in constraints)


def factors_on(graph: gtsam.NonlinearFactorGraph, key: int) -> gtsam.NonlinearFactorGraph:
    """The factors of `graph` whose first key is `key` (a camera's projections)."""
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        factor = graph.at(i)
        if factor.keys()[0] == key:
            out.add(factor)
    return out


def residual_px(factor: gtsam.NonlinearFactor, values: gtsam.Values) -> float:
    """The norm of a projection factor's unwhitened error, pixels; infinite when
    the point is behind the camera (gtsam raises there)."""
    try:
        return float(np.linalg.norm(factor.unwhitenedError(values)))
    except RuntimeError:
        return float("inf")
