"""The consistency gate of the batch smoother: corner residuals of a solution, and
the loop that leaves out what the rest of the flight contradicts.

    outcome = gated_optimise(frames, initial_site_T_cam, build, options, calibration)

`build` makes the graph of a set of frames (skygraph.estimation.graph: problem,
first guess, factors, elimination ordering, as a `Built`); the loop calls it
for the first solve and again for every round, letting each solved graph go
before the next is built.

After a robust solve, the detection of each frame that the solution explains
worst is left out when its corners' RMS residual is beyond the gate:
`gate_sigma` sigmas, and `gate_sigma` times the flight's median (so a camera
model that is off everywhere gates nothing). The flight is then built again
without those detections, from the cameras where the solve put them, and
solved again, up to GATE_ROUNDS times. The robust kernel only bounds a
misread's pull; leaving it out removes it. Only the worst of a frame goes each
round: one misread drags its frame's camera, and with it the frame's other
markers, which come back inside the gate once it is gone.

Corner residuals are projected in numpy from the solution, equal to what the
projection factors' unwhitenedError gives (tests/test_smoother.py pins them).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Callable, Mapping, Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import FrameDetections, Site
from skygraph.estimation import factors, graph as graphs, keys, lm
from skygraph.estimation.graph import Observation, Problem
from skygraph.estimation.types import SmootherOptions

GATE_ROUNDS = 4
"""Solves again at most this many times, leaving out one detection per frame each time."""


@dataclass(frozen=True)
class Built:
    """A flight's (or a chunk's) graph, ready to optimise."""

    problem: Problem
    initial: gtsam.Values
    graph: gtsam.NonlinearFactorGraph
    projections: list[tuple[Observation, int]]
    """(observation, index of its first corner projection factor), as graph.build_graph gives them."""
    elimination: gtsam.Ordering
    """The ordering LM eliminates in (skygraph.estimation.ordering.flight_ordering)."""


Build = Callable[[Sequence[FrameDetections], "Mapping[int, np.ndarray] | None"], "Built | None"]
"""(frames, site_T_cam of the cameras known, per frame) -> their graph, or None when
they leave nothing to solve."""


@dataclass(frozen=True)
class GateOutcome:
    """The last solve of the gate loop."""

    built: Built | None
    """What the last solve ran on; None when a build left nothing to solve (the
    first build when `rejected` is empty, else a rebuild)."""
    lm: lm.LmOutcome | None
    """The last solve's outcome (its values None when it failed); None when the
    first build left nothing to solve."""
    initial_error: float
    """The first graph's error at its initial values (NaN without one)."""
    build_s: float
    """Wall seconds of the first build."""
    iterations: int
    """LM iterations over every round."""
    rejected: tuple[tuple[int, int], ...]
    """(frame, marker id) of every detection left out, round by round, in frame order within a round."""
    residuals_px: np.ndarray | None
    """corner_residuals_px of the last solution on `built`; None without one."""


def gated_optimise(frames: Sequence[FrameDetections], given: Mapping[int, np.ndarray] | None, build: Build,
                   options: SmootherOptions, calibration: factors.Calibration | None) -> GateOutcome:
    """LM on `build(frames, given)`, then the gate (none when options.gate_sigma
    is None): while a round finds detections beyond it, leave them out of
    `frames`, build again from the cameras solved and solve again, at most
    GATE_ROUNDS times. `calibration` as graph.build_graph takes it (None: the
    intrinsics are the variable K(0))."""
    started = time.perf_counter()
    built = build(frames, given)
    build_s = time.perf_counter() - started
    if built is None:
        return GateOutcome(None, None, float("nan"), build_s, 0, (), None)
    initial_error = built.graph.error(built.initial)
    outcome = lm.optimise(built.graph, built.initial, options, built.elimination)
    iterations = outcome.iterations
    rejected: tuple[tuple[int, int], ...] = ()
    residuals_px = None
    for _ in range(GATE_ROUNDS if options.gate_sigma is not None else 0):
        values = outcome.values
        if values is None:
            break
        residuals_px = corner_residuals_px(values, built.projections, calibration)
        worst = inconsistent_detections(built.problem.site, built.projections, residuals_px, options.gate_sigma)
        if not worst:
            break
        rejected += worst
        dropped = set(worst)
        frames = [replace(f, markers=tuple(m for m in f.markers if (f.frame, m.marker_id) not in dropped))
                  for f in frames]
        # Again from where the robust solve put the cameras.
        solved = {f: values.atPose3(keys.camera_key(f)).matrix() for f in built.problem.camera_frames
                  if values.exists(keys.camera_key(f))}
        built = None  # the solved graph goes before the next one is built
        built = build(frames, solved)
        if built is None:
            return GateOutcome(None, outcome, initial_error, build_s, iterations, rejected, None)
        outcome = lm.optimise(built.graph, built.initial, options, built.elimination)
        iterations += outcome.iterations
        residuals_px = None
    if outcome.values is not None and residuals_px is None:
        residuals_px = corner_residuals_px(outcome.values, built.projections, calibration)
    return GateOutcome(built, outcome, initial_error, build_s, iterations, rejected, residuals_px)


def corner_residuals_px(values: gtsam.Values, projections: Sequence[tuple[Observation, int]],
                        calibration: factors.Calibration | None) -> np.ndarray:
    """Per projected observation (rows, in `projections`' order), its four corners'
    reprojection errors in pixels: what each projection factor's unwhitenedError
    gives, computed for all corners at once. Infinite where the corner falls
    behind the camera (GTSAM's factors return a constant there, which would hide
    it). `calibration` as build_graph takes it: None when the intrinsics are the
    variable K(0) of `values`."""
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


def inconsistent_detections(site: Site, projections: Sequence[tuple[Observation, int]], residuals_px: np.ndarray,
                            gate_sigma: float) -> tuple[tuple[int, int], ...]:
    """(frame, marker id) of the detection per frame that the solution explains
    worst, where that is beyond the gate: its corners' RMS residual above
    `gate_sigma` sigmas and above `gate_sigma` times the flight's median. A
    misread id, a marker seen where it is not, or a swapped pair lands tens of
    sigmas off once the rest of the flight has placed the markers. A detection
    behind its camera counts as inconsistent."""
    sigma_px = np.array([observation.sigma_px for observation, _ in projections])
    rms = np.sqrt(np.mean(np.square(residuals_px), axis=1)) / sigma_px if len(projections) else np.zeros(0)
    if len(rms) == 0:
        return ()
    finite = rms[np.isfinite(rms)]
    gate = gate_sigma * max(1.0, float(np.median(finite)) if len(finite) else 1.0)
    worst: dict[int, tuple[float, Observation]] = {}
    for (observation, _), value in zip(projections, rms):
        value = value if np.isfinite(value) else math.inf
        if value > gate and value > worst.get(observation.frame, (-1.0, None))[0]:
            worst[observation.frame] = (value, observation)
    return tuple(
        (frame, site.targets[o.marker_index].marker_id if o.is_target else site.feature_markers[o.marker_index].marker_id)
        for frame, (_, o) in sorted(worst.items()))
