"""A batch solution read back as the smoother's states: cameras, target tracks,
feature markers, each with its marginal covariance when one was recovered.

    marginals = reported_covariances(graph, values, problem)
    cameras = camera_states(problem, values, marginals, projections, residuals_px)

The states are frozen dataclasses over numpy arrays (skygraph.estimation.types);
nothing of gtsam leaves this module. `before` bounds what a chunk of a longer
flight reports (skygraph.estimation.chunking: its states up to the hand-over).
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import gtsam
import numpy as np

from skygraph.estimation import covariance, factors, keys, ordering
from skygraph.estimation.graph import Observation, Problem
from skygraph.estimation.types import CameraState, FeatureState, TargetState, TargetTrack


def reported_covariances(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                         problem: Problem) -> dict[int, np.ndarray]:
    """Marginal covariance of every reported pose (cameras, targets, feature markers),
    exact, from one elimination in flight order (skygraph.estimation.covariance:
    gtsam.Marginals' answer at a fraction of its per-key cost); RuntimeError when
    the system is singular."""
    wanted = [keys.camera_key(f) for f in problem.camera_frames]
    wanted += [keys.target_pose_key(t, f) for t, frames in problem.target_frames.items() for f in frames]
    wanted += [keys.feature_key(m) for m in problem.features_seen]
    return covariance.marginal_covariances(graph, values, wanted, ordering.flight_ordering(problem, values))


def camera_states(problem: Problem, values: gtsam.Values, marginals: Mapping[int, np.ndarray] | None,
                  projections: Sequence[tuple[Observation, int]], residuals_px: np.ndarray,
                  before: float = math.inf) -> tuple[CameraState, ...]:
    """The cameras of the frames before `before` (all by default), in frame order,
    each with its frame's RMS corner residual (`residuals_px`: rows in
    `projections`' order) and the feature markers it saw."""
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


def target_tracks(problem: Problem, values: gtsam.Values, marginals: Mapping[int, np.ndarray] | None,
                  before: float = math.inf) -> tuple[TargetTrack, ...]:
    """Every target's track over its frames before `before` (all by default; a track
    may then be empty), in problem.target_frames' order."""
    tracks = []
    for t, frames in problem.target_frames.items():
        target = problem.site.targets[t]
        observed = {o.frame for o in problem.observations if o.is_target and o.marker_index == t}
        states = []
        for frame in (f for f in frames if f < before):
            key = keys.target_pose_key(t, frame)
            pose = values.atPose3(key)
            cov = covariance.translation_cov_site(pose, marginals[key]) if marginals is not None else None
            states.append(TargetState(frame, problem.stamps_ns[frame], pose.translation(), factors.yaw_of(pose), cov,
                                      frame in observed))
        tracks.append(TargetTrack(target.name, target.marker_id, tuple(states)))
    return tuple(tracks)


def feature_states(problem: Problem, values: gtsam.Values,
                   marginals: Mapping[int, np.ndarray] | None) -> tuple[FeatureState, ...]:
    """Every feature marker seen, in Site.feature_markers order, with its survey and sightings."""
    states = []
    for m in problem.features_seen:
        key = keys.feature_key(m)
        pose = values.atPose3(key)
        marker = problem.site.feature_markers[m]
        cov = covariance.translation_cov_site(pose, marginals[key]) if marginals is not None else None
        states.append(FeatureState(marker.marker_id, pose.translation(), factors.yaw_of(pose), cov,
                                   marker.site_t_marker, problem.frames_seen(m, False)))
    return tuple(states)
