"""A flight too long for one graph, smoothed as overlapping chunks in time order.

    result = smooth_chunked(frames, site, camera, options)   # skygraph.estimation.smoother.smooth dispatches here

Memory of the whole-flight solve grows with the frames (the graph, its Values,
the Bayes tree; scripts/bench_memory.py measured 138 MiB per 1000 frames), so a
flight longer than `SmootherOptions.chunk_frames` is cut into chunks of at most
that many frames, consecutive chunks sharing `chunk_overlap_frames`. Each chunk
is the whole-flight graph of its frames (skygraph.estimation.graph, the same factors and
noise), plus one prior carried in from the chunks before it. A chunk reports
the states of its frames up to the hand-over frame h, where the next chunk
starts; the overlap after h is its look-ahead.

The carried prior is the marginal, on the variables the next chunk shares, of
the factors of the frames before h: the flight-wide variables (the four site
corner points C of every feature marker seen, the calibration K(0) when
refined) jointly with the states at h (the camera X(h), each target's pose
E(t, h) and twist V(t, h)), their cross-correlations kept. Corners, not the
markers' poses: a site point's tangent space does not turn with the
solution. On poses, the marginal knows the markers' positions relative to
each other and to the cameras to a tenth of a millimetre and their height
only to centimetres, in each marker's own axes; a few milliradians of tilt
between one chunk's solution and the next's leaked the first into the second
(heights' std up to 12 % below the whole flight's on 6,000 frames in chunks of
2,200, even with the pose chart's Jacobian of marginal_prior; on corners
within 0.2 %, the estimates within 0.07 sigma).

The marginal is computed by linearising those factors at the chunk's solution
and eliminating every other variable (gtsam eliminatePartialMultifrontal), and
enters the next chunk as one factor (`marginal_prior`: a Gaussian on the
tangent spaces about that solution, with the Jacobian of the pose charts). For a linear-Gaussian flight this
is exact: chunk k's solution is the posterior of its states given every
measurement up to its end, as a filter over chunks would give it. A target's
motion model runs on across the hand-over from its pose and twist at h, even
where its marker is out of view there (its variables are the whole flight's:
from its first to its last sighting).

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

What a chunk cannot know is the future: a chunk's states see the feature
markers as the flight up to the chunk's end places them, not as the whole
flight does. Where later chunks refine the markers further, earlier states are
less certain than the whole-flight solve's, and their std says so: larger, not
smaller (tests/test_chunking.py pins the estimates and the stds against the
whole-flight solve). The feature markers and the intrinsics reported are the
last chunk's, which carry every measurement of the flight.

A chunk that cannot be solved (no feature marker seen in it, or an optimiser
failure) reports no states and makes the flight DEGENERATE; the next chunk
starts from the marginal the chunk before it left, without a motion-model or
camera-walk link across the gap.

Time: the chunks are solved one after another (each needs the marginal of the
one before), but a chunk's hand-over marginal and its report (covariances of
the reported keys only, residuals, states) need nothing from the next chunk:
with a second core they run in a forked child (`_Reports`) while the parent
builds the next chunk (for the keys the marginal will hold, `_expected_carry`,
checked when it arrives) and optimises it. GTSAM's Python calls hold the GIL,
so threads would not overlap. On 15,000 frames (6 chunks, 36 LM iterations;
scripts/bench_smoother.py, a 2-core machine shared at load 4-7) the parent's
critical path is 24-29 CPU s, about 15 of them in LM iterations, and it waits
0.2-1.5 s for the child (9-13 CPU s, copy-on-write faults included); inline on
one core the same solve costs 30-34 CPU s (41 before this pipeline and the
build's vectorisation). The results are the same to the bit either way
(tests/test_chunking.py).

Memory: one chunk's graph, Values and Bayes tree at a time, plus the states
reported so far (numpy arrays in frozen dataclasses, about 1.8 kB a frame) and
the detections the caller holds (scripts/bench_memory.py: on 20,000 frames the
solve adds 262 MiB in chunks of up to 2,763 frames, where the whole-flight
solve adds 79 MiB per 1000 frames). With the forked child, two chunks' graphs
at a time: the child's copy-on-write view of the chunk it reports and the
parent's next one (the parent keeps the first too, to report it itself should
the child die); inline, one at a time as before.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import signal
import time
import traceback
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, Site
from skygraph.estimation import checks, covariance, factors, graph as graphs, keys, ordering, states
from skygraph.estimation import homography_factors as ground
from skygraph.estimation.gate import Built, gated_optimise
from skygraph.estimation.types import (
    CONVERGED,
    DEGENERATE,
    FAILED,
    NO_DATA,
    CameraState,
    FeatureState,
    GpsFixes,
    SmootherAids,
    SmootherOptions,
    SmootherResult,
    TargetState,
    TargetTrack,
)


@dataclass(frozen=True)
class Chunk:
    """Positions in the time-ordered frames: solved [first, end), reported [first, handover)."""

    first: int
    handover: int
    end: int


def plan_chunks(n_frames: int, chunk_frames: int, overlap_frames: int) -> tuple[Chunk, ...]:
    """Chunks of at most `chunk_frames` covering `n_frames`, consecutive ones sharing
    `overlap_frames`, of about equal length (no short last chunk)."""
    if n_frames <= chunk_frames:
        return (Chunk(0, n_frames, n_frames),)
    count = math.ceil((n_frames - overlap_frames) / (chunk_frames - overlap_frames))
    step = math.ceil((n_frames - overlap_frames) / count)
    chunks = []
    for k in range(count):
        first = k * step
        end = min(first + step + overlap_frames, n_frames)
        last = end >= n_frames
        chunks.append(Chunk(first, n_frames if last else first + step, n_frames if last else end))
        if last:
            break
    return tuple(chunks)


@dataclass(frozen=True)
class _Carry:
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
class _ChunkResult:
    status: str
    reason: str
    iterations: int
    initial_error: float
    final_error: float
    cameras: tuple[CameraState, ...]
    targets: dict[int, tuple[TargetState, ...]]
    features: tuple[FeatureState, ...]
    feature_sightings: dict[int, int]
    outlier_corners: int
    corners: int
    rejected: tuple[tuple[int, int], ...]
    intrinsics: np.ndarray | None
    timings_s: dict[str, float]
    ground_pairs: int
    ground_outlier_pairs: int
    gps_fixes: int
    camera_gps_bias_m: np.ndarray | None


def smooth_chunked(
    frames: Sequence[FrameDetections],
    site: Site,
    camera: CameraModel,
    options: SmootherOptions,
    initial_site_T_cam: Mapping[int, np.ndarray] | None = None,
    *,
    aids: SmootherAids = SmootherAids(),
    parallel: bool | None = None,
) -> SmootherResult:
    """skygraph.estimation.smoother.smooth's answer, chunk by chunk (see the module docstring);
    `options.chunk_frames` must be set. Errors are summed over the chunks (overlaps
    counted in both), iterations too; the status is the worst chunk's.

    `parallel`: each chunk's hand-over marginal and report (covariances, states) in
    a forked child process while the next chunk is built and solved (see
    `_Reports`); None: when the machine has a second core and fork. The answer is
    the same either way, to the bit."""
    if options.chunk_frames is None:
        raise ValueError("chunk_frames: expected a chunk length for a chunked solve, got None")
    ordered = sorted(frames, key=lambda f: f.frame)
    feature_ids = {m.marker_id for m in site.feature_markers}
    target_ids = {t.marker_id for t in site.targets}
    if not any(m.marker_id in feature_ids or m.marker_id in target_ids for f in ordered for m in f.markers):
        return SmootherResult(NO_DATA, checks.NO_SITE_MARKER, 0, 0.0, 0.0)
    if not any(m.marker_id in feature_ids for f in ordered for m in f.markers):
        return SmootherResult(NO_DATA, checks.NO_FEATURE_MARKER, 0, 0.0, 0.0)
    known = feature_ids | target_ids
    unknown = sum(1 for f in ordered for m in f.markers if m.marker_id not in known)
    spans = _target_spans(ordered, site, aids.target_gps)
    plan = plan_chunks(len(ordered), options.chunk_frames, options.chunk_overlap_frames)

    def inputs(chunk: Chunk, carry: _Carry | None):
        part = ordered[chunk.first:chunk.end]
        inside = {f.frame for f in part}
        given = {f: T for f, T in (initial_site_T_cam or {}).items() if f in inside}
        if carry is not None:
            given.update(carry.cameras)
        inside_aids = replace(aids, homographies=[h for h in aids.homographies
                                                  if h.frame_a in inside and h.frame_b in inside])
        return part, given, inside_aids

    carry: _Carry | None = None
    results: list[tuple[Chunk, _ChunkResult]] = []
    worker = _Reports(_parallel_reports(parallel) and len(plan) > 1)
    hand_over_s: dict[Chunk, float] = {}
    prebuilt = None
    for index, chunk in enumerate(plan):
        part, given, chunk_aids = inputs(chunk, carry)
        handover = ordered[chunk.handover].frame if chunk.handover < len(ordered) else None
        solved = _solve_chunk(part, site, camera, options, given, carry, spans, chunk_aids, prebuilt=prebuilt)
        prebuilt = None
        results.extend(worker.collect())
        if isinstance(solved, _ChunkResult):
            # A chunk that could not be solved hands on what the chunks before it knew.
            results.append((chunk, solved))
            continue
        # The hand-over's marginal and the report (covariances, states) need only this
        # chunk's optimum: they run beside the next chunk's build and solve.
        worker.submit(chunk, solved, options, handover, carry)
        if handover is None:
            continue
        started = time.perf_counter()
        expected = _expected_carry(solved, handover, carry)
        values = solved.values
        del solved  # inline, this chunk's graph goes before the next one's is built
        built_at = time.perf_counter()
        next_part, next_given, next_aids = inputs(plan[index + 1], expected)
        built = _build(next_part, site, camera, options, next_given, expected, spans, next_aids)
        build_s = time.perf_counter() - built_at
        carry = _with_marginal(expected, worker.marginal(), values)
        if built[2] is not None and carry.prior is not None and carry.prior_keys == expected.prior_keys:
            built[2].push_back(carry.prior)
            prebuilt = (built, build_s)
        # else: the past was singular or otherwise shaped; the next chunk is built again from the carry.
        hand_over_s[chunk] = time.perf_counter() - started - build_s
    results.extend(worker.collect())
    results = [(c, replace(r, timings_s={**r.timings_s, "hand_over": hand_over_s[c]}) if c in hand_over_s else r)
               for c, r in results]
    combined = _combine(ordered, site, plan, results, unknown)
    if worker.forked:
        # Stages in children overlap the parent's: their sum is no longer the wall time.
        combined = replace(combined, timings_s=combined.timings_s + (("waiting_for_worker", worker.waited_s),))
    return combined


def _target_spans(ordered, site: Site, target_gps: Mapping[str, GpsFixes]) -> dict[int, tuple[int, int]]:
    """Target index -> (first, last) frame of its sightings and GPS fixes over the whole
    flight: each chunk's target variables are the whole flight's on its frames, so the
    motion model runs on across a hand-over even when the marker is out of view there."""
    given = {f.frame for f in ordered}
    by_id = {t.marker_id: i for i, t in enumerate(site.targets)}
    seen: dict[int, list[int]] = {}
    for f in ordered:
        for m in f.markers:
            if m.marker_id in by_id:
                seen.setdefault(by_id[m.marker_id], []).append(f.frame)
    names = {t.name: i for i, t in enumerate(site.targets)}
    for name, fixes in target_gps.items():
        if name in names:
            seen.setdefault(names[name], []).extend(int(f) for f in fixes.frames if int(f) in given)
    return {t: (min(v), max(v)) for t, v in seen.items() if v}


# --------------------------------------------------------------------------------------
# One chunk


def _build(part, site, camera, options, given, carry: _Carry | None, spans, aids: SmootherAids):
    """The chunk's problem, initial values, graph (its repeated priors dropped, the
    carried prior appended) and projections (as graph.build_graph returns them)."""
    problem = graphs.index_problem(part, site, camera, options, aids)
    frames = [f.frame for f in sorted(part, key=lambda f: f.frame)]
    carried = carry.prior_keys if carry is not None else frozenset()
    target_frames = {}
    for t, (first, last) in spans.items():
        inside = tuple(f for f in frames if first <= f <= last)
        # Seen (or fixed) here, or carried in: else nothing would place its states.
        if inside and (t in problem.target_frames or keys.target_pose_key(t, inside[0]) in carried):
            target_frames[t] = inside
    problem = replace(problem, target_frames=target_frames)
    if not problem.camera_frames or not problem.features_seen:
        return problem, None, None, None
    # The markers where the chunk before put them (not the 5 cm survey): the new
    # frames' cameras start within pixel noise of their optimum.
    known = None if carry is None else {keys.feature_index(int(k)): carry.seeds.atPose3(int(k))
                                        for k in carry.seeds.keys() if keys.kind_of(int(k)) == keys.FEATURE}
    initial = graphs.initial_values(problem, given, options, known)
    if carry is not None:
        _seed(initial, carry, problem)
    carried_twists = carry.prior_keys if carry is not None else frozenset()
    graph, projections = graphs.build_graph(problem, initial, options, carried_twists)
    if carry is not None:
        # A marker carried but not seen here keeps its pose, corner ties and survey prior.
        for m in _carried_markers(carry) - set(problem.features_seen):
            pose_key = keys.feature_key(m)
            corner_keys = [keys.feature_corner_key(m, k) for k in range(keys.CORNERS)]
            graph.push_back(factors.feature_prior(m, site.feature_markers[m], factors.yaw_of(initial.atPose3(pose_key)),
                                                  options))
            graph.push_back(factors.rigid_corners(pose_key, corner_keys, site.marker_size_m))
        if carry.prior is not None:  # last: the hand-over finds it there (an expected carry adds it when known)
            graph.push_back(carry.prior)
    return problem, initial, graph, projections


def _carried_markers(carry: _Carry) -> set[int]:
    """Feature marker indices whose corners the carried marginal holds."""
    return {keys.feature_corner(k)[0] for k in carry.prior_keys if keys.kind_of(k) == keys.FEATURE_CORNER}


def _seed(initial: gtsam.Values, carry: _Carry, problem) -> None:
    """Start from where the previous chunk put the markers and the overlap's targets;
    carried variables this chunk does not make (a marker not seen again) are added."""
    markers = _carried_markers(carry)
    for key in carry.seeds.keys():
        key = int(key)
        kind = keys.kind_of(key)
        value = carry.seeds.atVector(key) if kind == keys.TARGET_VELOCITY else carry.seeds.atPose3(key)
        if initial.exists(key):
            initial.update(key, value)
        elif key in carry.prior_keys or (kind == keys.FEATURE and keys.feature_index(key) in markers):
            initial.insert(key, value)
        else:
            continue  # nothing of this chunk would hold it
        if kind == keys.FEATURE:
            m = keys.feature_index(key)
            for k, corner in enumerate(factors.marker_corners_local(problem.site.marker_size_m)):
                corner_key = keys.feature_corner_key(m, k)
                if initial.exists(corner_key):
                    initial.update(corner_key, value.transformFrom(corner))
                else:
                    initial.insert(corner_key, value.transformFrom(corner))
        elif kind == keys.TARGET_POSE:
            _, t, frame, _ = keys.unpack_target_key(key)
            size = problem.site.targets[t].marker_size_m
            for k, corner in enumerate(factors.marker_corners_local(size)):
                if initial.exists(keys.target_corner_key(t, frame, k)):
                    initial.update(keys.target_corner_key(t, frame, k), value.transformFrom(corner))
    missing = [k for k in carry.prior_keys if not initial.exists(k)]
    if missing:
        initial.insert(carry.linearization.extract(missing))


@dataclass(frozen=True)
class _Solved:
    """One chunk's problem, graph and optimum: what its report needs."""

    problem: object
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    projections: list
    elimination: gtsam.Ordering
    residuals_px: np.ndarray
    status: str
    reason: str
    iterations: int
    initial_error: float
    rejected: tuple[tuple[int, int], ...]
    span: str
    timings_s: dict[str, float]


def _solve_chunk(part, site, camera, options: SmootherOptions, given, carry: _Carry | None,
                 spans, aids: SmootherAids, prebuilt=None) -> _Solved | _ChunkResult:
    """smoother.smooth's steps on one chunk up to its optimum (build, optimise,
    gate); a _ChunkResult without states when it cannot be solved. `prebuilt`:
    (what _build returns for these inputs, the seconds it took), built already."""
    started = time.perf_counter()
    build = (site, camera, options)
    if prebuilt is not None:
        (problem, initial, graph, projections), build_s = prebuilt
        started -= build_s
    else:
        problem, initial, graph, projections = _build(part, *build, given, carry, spans, aids)
    span = f"frames {part[0].frame}-{part[-1].frame}"
    if graph is None:
        return _empty(f"{span}: no feature marker seen")
    built = time.perf_counter()
    initial_error = graph.error(initial)
    calibration = None if options.refine_intrinsics else factors.cal3ds2(camera)

    def rebuild(kept, solved) -> Built | None:
        problem, initial, graph, projections = _build(kept, *build, solved, carry, spans, aids)
        if graph is None:
            return None
        return Built(problem, initial, graph, projections, ordering.flight_ordering(problem, initial))

    first = Built(problem, initial, graph, projections, ordering.flight_ordering(problem, initial))
    gated = gated_optimise(part, first, rebuild, options, calibration)
    if gated.built is None:
        return _empty(f"{span}: no feature marker left after gating")
    if gated.lm.values is None:
        return _empty(f"{span}: {gated.lm.reason}", gated.lm.status, gated.iterations)
    optimised = time.perf_counter()
    solved = gated.built
    return _Solved(solved.problem, solved.graph, gated.lm.values, solved.projections, solved.elimination,
                   gated.residuals_px, gated.lm.status, gated.lm.reason, gated.iterations, initial_error,
                   gated.rejected, span, {"build": built - started, "optimise": optimised - built})


def _report_chunk(solved: _Solved, options: SmootherOptions, handover: int | None) -> _ChunkResult:
    """A solved chunk's states up to `handover` (None: to the end), with their
    covariances (skygraph.estimation.covariance on the chunk's graph), residuals and checks."""
    started = time.perf_counter()
    problem, graph, values, projections = solved.problem, solved.graph, solved.values, solved.projections
    status, reason, residuals_px = solved.status, solved.reason, solved.residuals_px
    report_end = math.inf if handover is None else handover
    carried_features = [int(k) for k in values.keys() if keys.kind_of(int(k)) == keys.FEATURE]
    marginals = None
    if options.compute_covariance:
        wanted = [keys.camera_key(f) for f in problem.camera_frames if f < report_end]
        wanted += [keys.target_pose_key(t, f) for t, fs in problem.target_frames.items() for f in fs if f < report_end]
        wanted += carried_features
        try:
            marginals = covariance.marginal_covariances(graph, values, wanted, solved.elimination)
        except RuntimeError as error:
            status = DEGENERATE
            reason = checks.covariance_failure(checks.first_line(error), len(problem.features_seen))
    reported_rows = np.array([o.frame < report_end for o, _ in projections], dtype=bool)
    cameras = states.camera_states(problem, values, marginals, projections, residuals_px, before=report_end)
    if marginals is not None and status != DEGENERATE:
        weak = checks.attitude_failure(cameras, options.max_camera_rotation_std_rad, len(problem.features_seen))
        if weak is not None:
            status, reason = DEGENERATE, weak
    sigma_px = np.array([o.sigma_px for o, _ in projections])
    all_sigmas = (residuals_px / sigma_px[:, None]).ravel() if len(projections) else np.zeros(0)
    sigmas = (residuals_px[reported_rows] / sigma_px[reported_rows, None]).ravel() if len(projections) else all_sigmas
    failure = checks.median_residual_failure(all_sigmas, options.max_median_residual_sigma,
                                             f"after {solved.iterations} iterations")
    if failure is not None:
        status, reason = FAILED, failure
    calibration = None if options.refine_intrinsics else factors.cal3ds2(problem.camera)
    pairs = [p for p in problem.ground if p.frame_a < report_end]
    ground_outliers = sum(
        int(np.sum(np.any(ground.pair_residuals_px(p, values, options, calibration)
                          > options.outlier_sigma * options.ground_pixel_sigma_px, axis=1))) for p in pairs)
    targets = {}
    for t, track in zip(problem.target_frames, states.target_tracks(problem, values, marginals, before=report_end)):
        if track.states:
            targets[t] = track.states
    sightings: dict[int, int] = {}
    for (o, _), reported in zip(projections, reported_rows):
        if reported and not o.is_target:
            sightings[o.marker_index] = sightings.get(o.marker_index, 0) + 1
    features = _features(problem, values, marginals, carried_features)
    gps_fixes = sum(int(np.sum(f.frames < report_end)) for f in problem.target_fixes.values())
    gps_fixes += sum(1 for fix in problem.camera_fixes if fix.frame < report_end)
    finished = time.perf_counter()
    return _ChunkResult(
        status=status, reason=f"{solved.span}: {reason}", iterations=solved.iterations,
        initial_error=solved.initial_error, final_error=graph.error(values), cameras=cameras, targets=targets,
        features=features, feature_sightings=sightings, outlier_corners=int(np.sum(sigmas > options.outlier_sigma)),
        corners=4 * int(np.sum(reported_rows)), rejected=tuple(r for r in solved.rejected if r[0] < report_end),
        intrinsics=values.atCal3DS2(keys.calibration_key()).vector() if options.refine_intrinsics else None,
        timings_s={**solved.timings_s, "covariance": finished - started},
        ground_pairs=sum(len(p.pixels_a) for p in pairs), ground_outlier_pairs=ground_outliers, gps_fixes=gps_fixes,
        camera_gps_bias_m=(values.atPoint3(keys.camera_gps_bias_key(problem.camera_fixes[-1].bias_index))
                           if problem.camera_fixes else None),
    )


def _parallel_reports(parallel: bool | None) -> bool:
    if parallel is not None:
        return parallel
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    # A daemonic process may not have children: a Dask worker's, by Dask's default.
    return (cores > 1 and "fork" in multiprocessing.get_all_start_methods()
            and not multiprocessing.current_process().daemon)


class _Reports:
    """Each solved chunk's hand-over marginal and report, in a forked child while the
    parent builds and solves the next chunk, or inline. GTSAM's Python calls hold the
    GIL (measured: a Python thread stalls while eliminate runs), so a thread would
    not run beside the solve; a forked child shares the chunk's graph and optimum
    copy-on-write, with nothing to serialise but what comes back (numpy arrays in
    frozen dataclasses): the marginal first, which the next chunk's solve waits
    for, then the report. At most one child at a time (two cores: the solve and
    one child), so memory holds at most two chunks' graphs. The last chunk runs
    inline: nothing is left to overlap it with. Either way the same functions run
    on the same graph and values: the same numbers, to the bit."""

    def __init__(self, forked: bool):
        self.forked = forked
        self._pending: list = []
        self.waited_s = 0.0
        """Wall seconds the parent spent blocked on a child."""

    def submit(self, chunk: Chunk, solved: _Solved, options: SmootherOptions, handover: int | None,
               carried_in: _Carry | None) -> None:
        if not self.forked or handover is None:
            # At once: the chunk's graph can go before the next chunk's is built.
            marginal = _past_marginal(solved, handover, carried_in) if handover is not None else None
            self._pending.append((chunk, None, None, marginal, _report_chunk(solved, options, handover)))
            return
        context = multiprocessing.get_context("fork")
        receiver, sender = context.Pipe(duplex=False)

        def work() -> None:
            # Ctrl-C is the parent's to handle: it stops the solve, and the daemon child with it.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                sender.send(("marginal", _past_marginal(solved, handover, carried_in)))
                sender.send(("report", _report_chunk(solved, options, handover)))
            except Exception:  # noqa: BLE001 - the parent re-raises it with the traceback
                sender.send(("error", traceback.format_exc()))

        child = context.Process(target=work, daemon=True)
        child.start()
        sender.close()
        # The parent keeps the chunk (a second graph in memory) to do the work itself
        # should the child die.
        self._pending.append((chunk, (solved, options, handover, carried_in), (child, receiver), None, None))

    def marginal(self) -> _Marginal | None:
        """The hand-over marginal of the chunk submitted last."""
        chunk, job, forked, marginal, _ = self._pending[-1]
        if forked is None:
            return marginal
        received, marginal = self._receive(chunk, forked[1])
        if received:
            return marginal
        solved, _, handover, carried_in = job
        return _past_marginal(solved, handover, carried_in)

    def collect(self) -> list[tuple[Chunk, _ChunkResult]]:
        """Every report submitted so far, waiting for a child still at work."""
        done = []
        for chunk, job, forked, _, report in self._pending:
            if forked is not None:
                child, receiver = forked
                received, report = self._receive(chunk, receiver)
                receiver.close()
                child.join()
                if not received:
                    solved, options, handover, _ = job
                    report = _report_chunk(solved, options, handover)
            done.append((chunk, report))
        self._pending = []
        return done

    def _receive(self, chunk: Chunk, receiver) -> tuple[bool, object]:
        """(True, the child's next message), or (False, None) when it died without a
        word (killed): the parent then does that work itself."""
        started = time.perf_counter()
        try:
            kind, value = receiver.recv()
        except (EOFError, OSError):
            return False, None
        finally:
            self.waited_s += time.perf_counter() - started
        if kind == "error":
            raise RuntimeError(f"the worker process of chunk {chunk} failed:\n{value}")
        return True, value


def _empty(reason: str, status: str = NO_DATA, iterations: int = 0) -> _ChunkResult:
    return _ChunkResult(status, reason, iterations, 0.0, 0.0, (), {}, (), {}, 0, 0, (), None, {}, 0, 0, 0, None)


def _features(problem, values, marginals, feature_keys) -> tuple[FeatureState, ...]:
    """Every feature marker the flight has seen, as the last chunk places it
    (frames_seen is filled in over all chunks by _combine)."""
    features = []
    for key in sorted(feature_keys):
        m = keys.feature_index(key)
        pose = values.atPose3(key)
        marker = problem.site.feature_markers[m]
        cov = covariance.translation_cov_site(pose, marginals[key]) if marginals is not None else None
        features.append(FeatureState(marker.marker_id, pose.translation(), factors.yaw_of(pose), cov,
                                   marker.site_t_marker, 0))
    return tuple(features)


# --------------------------------------------------------------------------------------
# The hand-over

_FLIGHT_WIDE_CARRIED = (keys.FEATURE_CORNER, keys.CALIBRATION)
"""The flight-wide variables a hand-over's marginal holds: the markers' corners
(not their poses, see the module docstring) and the refined intrinsics."""
_POSES = (keys.CAMERA, keys.FEATURE, keys.TARGET_POSE)
"""Kinds of variable that are a Pose3 (a prior's residual is then their Log)."""


@dataclass(frozen=True)
class _Marginal:
    """A Gaussian on the tangent spaces of `order`'s variables about a solution, as a
    square root: information R^T R, linear term R^T d (numpy: it crosses processes)."""

    order: tuple[int, ...]
    R: np.ndarray
    d: np.ndarray


def _shared_keys(problem, handover: int) -> set[int]:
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


def _past_marginal(solved: _Solved, handover: int, carried_in: _Carry | None) -> _Marginal | None:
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


def _expected_carry(solved: _Solved, handover: int, carried_in: _Carry | None) -> _Carry:
    """Everything the next chunk takes from this one except the marginal itself: the
    seeds of its overlap, its cameras there, and the keys the marginal will hold
    when it can be computed (the shared states a factor of the past reaches, the
    corners of every feature marker seen before the hand-over or carried in, the
    calibration when refined), so that the next chunk can be built while the
    marginal is computed; `_with_marginal` checks the keys."""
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
    return _Carry(None, expected_keys, values.extract(sorted(expected_keys)), seeds, cameras)


def _with_marginal(expected: _Carry, marginal: _Marginal | None, values: gtsam.Values) -> _Carry:
    """The carry with its marginal as a prior (None: a singular past, nothing carried);
    its keys are the marginal's, which the caller compares with the expected ones."""
    if marginal is None:
        return replace(expected, prior=None, prior_keys=frozenset(), linearization=gtsam.Values())
    prior_keys = frozenset(marginal.order)
    linearization = expected.linearization if prior_keys == expected.prior_keys else values.extract(list(marginal.order))
    return replace(expected, prior=_prior_from_root(marginal, linearization), prior_keys=prior_keys,
                   linearization=linearization)


def _square_root(marginal: gtsam.HessianFactor) -> _Marginal | None:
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
    return _Marginal(order, root[:, None] * vectors[:, keep].T, (vectors[:, keep].T @ linear) / root)


def marginal_prior(marginal: gtsam.HessianFactor, linearization: gtsam.Values) -> gtsam.CustomFactor | None:
    """A Gaussian marginal (information G, linear term g, in the tangent spaces at
    `linearization`) as a factor that stays right away from that point: residual
    R Log(lin^-1 x) - d with R^T R = G, R^T d = g, and the Jacobian of Log in it.

    gtsam.LinearContainerFactor keeps its Jacobian fixed, as if a pose's tangent
    space did not turn with the pose; with markers' poses carried that put their
    height std 7-13 % below the whole-flight solve's (60-90 frames in chunks of
    35-40), 0-5 % with the Jacobian. The markers now travel as site points (see
    the module docstring); the camera's and targets' poses at the hand-over keep
    the Jacobian. None when the marginal is empty."""
    root = _square_root(marginal)
    return None if root is None else _prior_from_root(root, linearization)


def _prior_from_root(root: _Marginal, linearization: gtsam.Values) -> gtsam.CustomFactor:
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


# --------------------------------------------------------------------------------------
# The flight


def _combine(ordered, site: Site, plan, results, unknown: int) -> SmootherResult:
    solved = [r for _, r in results if r.cameras or r.features]
    # A chunk left unsolved leaves frames without an estimate: not a flight to trust whole.
    statuses = [DEGENERATE if r.status == NO_DATA else r.status for _, r in results]
    status = checks.worst_status(statuses) if solved else NO_DATA
    troubled = [r.reason for _, r in results if r.status != CONVERGED]
    reason = (f"{len(plan)} chunks of up to {max(c.end - c.first for c in plan)} frames "
              f"({sum(1 for r in solved if r.status == CONVERGED)} converged)")
    if troubled:
        reason += "; " + "; ".join(troubled[:5]) + (f"; and {len(troubled) - 5} more" if len(troubled) > 5 else "")
    tracks = []
    for t, target in enumerate(site.targets):
        track_states = tuple(s for _, r in results for s in r.targets.get(t, ()))
        if track_states:
            tracks.append(TargetTrack(target.name, target.marker_id, track_states))
    sightings: dict[int, int] = {}
    for _, r in results:
        for m, n in r.feature_sightings.items():
            sightings[m] = sightings.get(m, 0) + n
    index = {m.marker_id: i for i, m in enumerate(site.feature_markers)}
    last = solved[-1] if solved else results[-1][1]
    features = tuple(replace(f, frames_seen=sightings.get(index[f.marker_id], 0)) for f in last.features)
    timings: dict[str, float] = {}
    for _, r in results:
        for name, seconds in r.timings_s.items():
            timings[name] = timings.get(name, 0.0) + seconds
    return SmootherResult(
        status=status,
        reason=reason,
        iterations=sum(r.iterations for _, r in results),
        initial_error=sum(r.initial_error for _, r in results),
        final_error=sum(r.final_error for _, r in results) if solved else float("nan"),
        cameras=tuple(c for _, r in results for c in r.cameras),
        targets=tuple(tracks),
        features=features,
        outlier_corners=sum(r.outlier_corners for _, r in results),
        corners=sum(r.corners for _, r in results),
        unknown_detections=unknown,
        rejected_detections=tuple(sorted({x for _, r in results for x in r.rejected})),
        intrinsics=last.intrinsics,
        timings_s=tuple(timings.items()),
        ground_pairs=sum(r.ground_pairs for _, r in results),
        ground_outlier_pairs=sum(r.ground_outlier_pairs for _, r in results),
        gps_fixes=sum(r.gps_fixes for _, r in results),
        camera_gps_bias_m=last.camera_gps_bias_m,
    )
