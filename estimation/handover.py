"""The hand-over between consecutive chunks of a long flight
(skygraph.estimation.chunking): what the frames before the hand-over frame h
tell the chunk that starts at h, as one prior.

    expected = expected_carry(solved, handover, carried_in)    # before the marginal is known
    carry = with_marginal(expected, past_marginal(solved, handover, carried_in), solved.values)

The carried prior is the marginal, on the variables the next chunk shares, of
the factors of the frames before h: the flight-wide variables (the four site
corner points C of every feature marker seen, the calibration K(0) when
refined) jointly with the states at h (the camera X(h), each target's pose
E(t, h) and twist V(t, h)), their cross-correlations kept. Corners, not the
markers' poses: a site point's tangent space does not turn with the solution,
while a marker pose's does, and a few milliradians of tilt between one
chunk's solution and the next's would carry the markers' weakly known height
into the next chunk as if it were known better than it is.

The marginal is computed by linearising those factors at the chunk's solution
and eliminating every other variable (gtsam eliminatePartialMultifrontal); it
enters the next chunk as one factor (`marginal_prior`: a Gaussian on the
tangent spaces about that solution, with the Jacobian of the pose charts). For
a linear-Gaussian flight this is exact: chunk k's solution is the posterior of
its states given every measurement up to its end, as a filter over chunks
would give it. A target's motion model runs on across the hand-over from its
pose and twist at h, even where its marker is out of view there.

Information is counted once:

- The factors of the flight-wide variables alone (each marker's survey prior,
  its lying-flat prior and the rigid ties of its corners to its pose, the
  intrinsics prior) are in every chunk's graph and left out of the marginal it
  hands on: so they enter the final answer once, always linearised where the
  current chunk puts the markers. A marker carried but not seen in a chunk
  keeps its pose, ties and survey prior there too.
- The factors of the overlap frames (h and after) are not in the marginal:
  the next chunk has them again.
- A target's first-twist prior (zero, its top speed) is dropped where the
  marginal carries its twist: it starts a track, not a chunk.
- A factor that spans the hand-over without ending on a carried state (a
  ground homography between a frame before h and one after it, the drone-GPS
  bias chain) is left out of the marginal: a little information lost, never
  counted twice (a homography into h itself is kept: X(h) is carried). The
  drone-GPS bias is learnt afresh in each chunk for that reason.

The marginal crosses processes as numpy (`Marginal`, a square root), so that a
forked child can compute it beside the next chunk's solve.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from skygraph.estimation import keys, ordering
from skygraph.estimation.graph import Observation, Problem

_FLIGHT_WIDE_CARRIED = (keys.FEATURE_CORNER, keys.CALIBRATION)
"""The flight-wide variables a hand-over's marginal holds: the markers' corners
(not their poses, see the module docstring) and the refined intrinsics."""
_POSES = (keys.CAMERA, keys.FEATURE, keys.TARGET_POSE)
"""Kinds of variable that are a Pose3 (a prior's residual is then their Log)."""


@dataclass(frozen=True)
class Carry:
    """What the chunks before the hand-over frame tell the next one."""

    prior: gtsam.NonlinearFactor | None
    """The marginal of the factors before the hand-over (None: nothing to carry)."""
    prior_keys: frozenset[int]
    linearization: gtsam.Values
    """The prior's linearisation point (the previous chunk's solution of its keys)."""
    seeds: gtsam.Values
    """The previous chunk's solution for the feature markers and the overlap's target states."""
    cameras: dict[int, np.ndarray]
    """site_T_cam of the overlap's frames in the previous chunk's solution."""


@dataclass(frozen=True)
class SolvedChunk:
    """One chunk's problem, graph and optimum: what its hand-over and its report need."""

    problem: Problem
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    projections: list[tuple[Observation, int]]
    elimination: gtsam.Ordering
    residuals_px: np.ndarray
    """skygraph.estimation.gate.corner_residuals_px of `values`."""
    status: str
    reason: str
    iterations: int
    initial_error: float
    rejected: tuple[tuple[int, int], ...]
    span: str
    timings_s: dict[str, float]


def carried_markers(carry: Carry) -> set[int]:
    """Feature marker indices whose corners the carried marginal holds."""
    return {keys.feature_corner(k)[0] for k in carry.prior_keys if keys.kind_of(k) == keys.FEATURE_CORNER}


@dataclass(frozen=True)
class Marginal:
    """A Gaussian on the tangent spaces of `order`'s variables about a solution, as a
    square root: information R^T R, linear term R^T d (numpy: it crosses processes)."""

    order: tuple[int, ...]
    R: np.ndarray
    d: np.ndarray


def _shared_keys(problem: Problem, handover: int) -> set[int]:
    """The states at the hand-over the next chunk shares: its first camera and each
    target's pose and twist at `handover`."""
    later_cameras = [f for f in problem.camera_frames if f >= handover]
    shared = set()
    if later_cameras:
        shared.add(keys.camera_key(later_cameras[0]))
    for t, frames in problem.target_frames.items():
        if handover in frames:
            shared.update((keys.target_pose_key(t, handover), keys.target_velocity_key(t, handover)))
    return shared


def past_marginal(solved: SolvedChunk, handover: int, carried_in: Carry | None) -> Marginal | None:
    """The marginal of the factors before `handover` on the flight-wide variables and
    the states at the hand-over (see the module docstring); None when the past is
    singular or tells nothing. `carried_in`: the carry this chunk started from (its
    prior, the graph's last factor, is part of the past)."""
    graph, values, problem = solved.graph, solved.values, solved.problem
    shared = _shared_keys(problem, handover)
    frame_of = ordering.frame_lookup(problem)
    carried_prior = graph.size() - 1 if carried_in is not None and carried_in.prior is not None else None
    before = gtsam.NonlinearFactorGraph()
    # Corner projections (most of the graph) are told apart by their frame alone: on
    # X(frame) and corners of that frame or flight-wide ones, so in the past exactly
    # when the frame is before the hand-over (what _before_handover finds for them).
    projections = solved.projections
    first_projection = projections[0][1] if projections else graph.size()
    after_projections = projections[-1][1] + keys.CORNERS if projections else graph.size()

    def past(indices) -> None:
        for i in indices:
            factor = graph.at(i)
            if factor is not None and (i == carried_prior or _before_handover(factor.keys(), frame_of, handover, shared)):
                before.push_back(factor)

    past(range(first_projection))
    for observation, first in projections:
        if observation.frame < handover:
            for i in range(first, first + keys.CORNERS):
                before.push_back(graph.at(i))
    past(range(after_projections, graph.size()))

    involved = {int(k) for k in before.keyVector()}
    kept = {k for k in involved if k in shared or (frame_of(k) is None and keys.kind_of(k) in _FLIGHT_WIDE_CARRIED)}
    try:
        linear = before.linearize(values)
        full = solved.elimination
        eliminated = [k for k in (full.at(i) for i in range(full.size())) if k in involved and k not in kept]
        _, remaining = linear.eliminatePartialMultifrontal(gtsam.Ordering(eliminated))
        return _square_root(gtsam.HessianFactor(remaining))
    except RuntimeError:
        # A singular past (nothing fixes some state): start the next chunk afresh,
        # its own priors in place; the past's information is lost, not invented.
        return None


def expected_carry(solved: SolvedChunk, handover: int, carried_in: Carry | None) -> Carry:
    """Everything the next chunk takes from this one except the marginal itself: the
    seeds of its overlap, its cameras there, and the keys the marginal will hold
    when it can be computed (the shared states a factor of the past reaches, the
    corners of every feature marker seen before the hand-over or carried in, the
    calibration when refined), so that the next chunk can be built while the
    marginal is computed; `with_marginal` checks the keys."""
    values, problem = solved.values, solved.problem
    frame_of = ordering.frame_lookup(problem)
    seeds = gtsam.Values()
    cameras = {}
    for key in values.keys():
        key = int(key)
        frame = frame_of(key)
        kind = keys.kind_of(key)
        if frame is None and kind == keys.FEATURE:
            seeds.insert(key, values.atPose3(key))
        elif frame is not None and frame >= handover:
            if kind == keys.CAMERA:
                cameras[frame] = values.atPose3(key).matrix()
            elif kind == keys.TARGET_POSE:
                seeds.insert(key, values.atPose3(key))
            elif kind == keys.TARGET_VELOCITY:
                seeds.insert(key, values.atVector(key))
    expected = set()
    if any(f < handover for f in problem.camera_frames):  # the camera walk reaches the first camera after
        expected.update(k for k in _shared_keys(problem, handover) if keys.kind_of(k) == keys.CAMERA)
    for t, frames in problem.target_frames.items():
        if handover in frames and frames[0] < handover:  # the motion model runs into h
            expected.update((keys.target_pose_key(t, handover), keys.target_velocity_key(t, handover)))
    past_projections = [o for o, _ in solved.projections if o.frame < handover]
    for m in {o.marker_index for o in past_projections if not o.is_target}:
        expected.update(keys.feature_corner_key(m, k) for k in range(keys.CORNERS))
    if carried_in is not None:
        expected.update(k for k in carried_in.prior_keys if keys.kind_of(k) in _FLIGHT_WIDE_CARRIED)
    if values.exists(keys.calibration_key()) and (past_projections or keys.calibration_key() in expected):
        expected.add(keys.calibration_key())
    expected_keys = frozenset(expected)
    return Carry(None, expected_keys, values.extract(sorted(expected_keys)), seeds, cameras)


def with_marginal(expected: Carry, marginal: Marginal | None, values: gtsam.Values) -> Carry:
    """The carry with its marginal as a prior (None: a singular past, nothing carried);
    its keys are the marginal's, which the caller compares with the expected ones."""
    if marginal is None:
        return replace(expected, prior=None, prior_keys=frozenset(), linearization=gtsam.Values())
    prior_keys = frozenset(marginal.order)
    linearization = expected.linearization if prior_keys == expected.prior_keys else values.extract(list(marginal.order))
    return replace(expected, prior=_prior_from_root(marginal, linearization), prior_keys=prior_keys,
                   linearization=linearization)


def _square_root(marginal: gtsam.HessianFactor) -> Marginal | None:
    """The marginal's information and linear term as a square root (None when empty)."""
    order = tuple(int(k) for k in marginal.keys())
    if not order:
        return None
    augmented = marginal.augmentedInformation()
    n = augmented.shape[0] - 1
    information, linear = augmented[:n, :n], augmented[:n, n]
    # Eigen, not Cholesky: without the survey priors (every chunk has its own) the
    # past's marginal leaves the site's datum free, a singular information matrix.
    eigenvalues, vectors = np.linalg.eigh(0.5 * (information + information.T))
    keep = eigenvalues > 1e-12 * max(float(eigenvalues[-1]), 1e-300)
    if not np.any(keep):
        return None
    root = np.sqrt(eigenvalues[keep])
    return Marginal(order, root[:, None] * vectors[:, keep].T, (vectors[:, keep].T @ linear) / root)


def marginal_prior(marginal: gtsam.HessianFactor, linearization: gtsam.Values) -> gtsam.CustomFactor | None:
    """A Gaussian marginal (information G, linear term g, in the tangent spaces at
    `linearization`) as a factor that stays right away from that point: residual
    R Log(lin^-1 x) - d with R^T R = G, R^T d = g, and the Jacobian of Log in it
    (gtsam.LinearContainerFactor keeps its Jacobian fixed, as if a pose's tangent
    space did not turn with the pose). None when the marginal is empty."""
    root = _square_root(marginal)
    return None if root is None else _prior_from_root(root, linearization)


def _prior_from_root(root: Marginal, linearization: gtsam.Values) -> gtsam.CustomFactor:
    """marginal_prior's factor from the marginal's square root."""
    order, R, d = list(root.order), root.R, root.d
    n = R.shape[1]
    dims = linearization.dims()
    columns, start = [], 0
    for key in order:
        columns.append(slice(start, start + dims[key]))
        start += dims[key]
    kinds = [keys.kind_of(key) for key in order]

    def value_of(values: gtsam.Values, key: int, kind: str):
        if kind in _POSES:
            return values.atPose3(key)
        if kind == keys.CALIBRATION:
            return values.atCal3DS2(key).vector()
        return values.atPoint3(key) if kind == keys.FEATURE_CORNER else values.atVector(key)

    points = {key: value_of(linearization, key, kind) for key, kind in zip(order, kinds)}

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
        delta = np.empty(n)
        local = []
        for key, kind, cols in zip(order, kinds, columns):
            if kind in _POSES:
                H = np.zeros((6, 6), order="F")
                delta[cols] = gtsam.Pose3.Logmap(points[key].between(values.atPose3(key)), H)
                local.append(H)
            else:
                delta[cols] = value_of(values, key, kind) - points[key]
                local.append(None)
        if jacobians is not None:
            for i, (cols, H) in enumerate(zip(columns, local)):
                jacobians[i] = R[:, cols] if H is None else R[:, cols] @ H
        return R @ delta - d

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(R.shape[0]), order, error)


def _before_handover(factor_keys, frame_of, handover: int, shared: set[int]) -> bool:
    """A factor the marginal holds: on frames before the hand-over and, at most, the
    shared states at it (the motion model and camera walk into h) and flight-wide
    variables. A factor of h alone belongs to the next chunk; one reaching past h
    elsewhere is left out; so are the factors on flight-wide variables alone (survey,
    lying-flat and intrinsics priors, corner ties), which every chunk has. (The
    carried prior of the chunk before is held by the caller.)"""
    earlier = False
    for key in factor_keys:
        key = int(key)
        frame = frame_of(key)
        if frame is None:
            continue
        if frame < handover:
            earlier = True
        elif key not in shared:
            return False
    return earlier
