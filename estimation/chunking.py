"""A flight too long for one graph, smoothed as overlapping chunks in time order.

    result = smooth_chunked(frames, site, camera, options)   # skygraph.estimation.smoother.smooth dispatches here

The memory of a whole-flight solve grows with the frames (the graph, its
Values, the Bayes tree), so a flight longer than `SmootherOptions.chunk_frames`
is cut into chunks of at most that many frames, consecutive chunks sharing
`chunk_overlap_frames` (`plan_chunks`). Each chunk is the whole-flight graph of
its frames (skygraph.estimation.graph, the same factors and noise), solved and
gated as the whole flight is (skygraph.estimation.gate), plus one prior carried
in from the chunks before it: the marginal of the past on what the next chunk
shares (skygraph.estimation.handover). A chunk reports the states of its frames
up to the hand-over frame h, where the next chunk starts; the overlap after h
is its look-ahead. A target's variables are the whole flight's (from its first
to its last sighting), so its motion model runs on across a hand-over.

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
builds the next chunk (for the keys the marginal will hold,
handover.expected_carry, checked when it arrives) and optimises it. GTSAM's
Python calls hold the GIL, so threads would not overlap. The results are the
same to the bit either way (tests/test_chunking.py).

Memory: one chunk's graph, Values and Bayes tree at a time, plus the states
reported so far (numpy arrays in frozen dataclasses) and the detections the
caller holds. With the forked child, two chunks' graphs at a time: the child's
copy-on-write view of the chunk it reports and the parent's next one (the
parent keeps the first too, to report it itself should the child die).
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
from skygraph.estimation.handover import (Carry, Marginal, SolvedChunk, carried_markers, expected_carry, past_marginal,
                                          with_marginal)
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

    def inputs(chunk: Chunk, carry: Carry | None):
        part = ordered[chunk.first:chunk.end]
        inside = {f.frame for f in part}
        given = {f: T for f, T in (initial_site_T_cam or {}).items() if f in inside}
        if carry is not None:
            given.update(carry.cameras)
        inside_aids = replace(aids, homographies=[h for h in aids.homographies
                                                  if h.frame_a in inside and h.frame_b in inside])
        return part, given, inside_aids

    carry: Carry | None = None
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
        expected = expected_carry(solved, handover, carry)
        values = solved.values
        del solved  # inline, this chunk's graph goes before the next one's is built
        built_at = time.perf_counter()
        next_part, next_given, next_aids = inputs(plan[index + 1], expected)
        built = _build(next_part, site, camera, options, next_given, expected, spans, next_aids)
        build_s = time.perf_counter() - built_at
        carry = with_marginal(expected, worker.marginal(), values)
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


def _build(part, site, camera, options, given, carry: Carry | None, spans, aids: SmootherAids):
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
        for m in carried_markers(carry) - set(problem.features_seen):
            pose_key = keys.feature_key(m)
            corner_keys = [keys.feature_corner_key(m, k) for k in range(keys.CORNERS)]
            graph.push_back(factors.feature_prior(m, site.feature_markers[m], factors.yaw_of(initial.atPose3(pose_key)),
                                                  options))
            graph.push_back(factors.rigid_corners(pose_key, corner_keys, site.marker_size_m))
        if carry.prior is not None:  # last: the hand-over finds it there (an expected carry adds it when known)
            graph.push_back(carry.prior)
    return problem, initial, graph, projections


def _seed(initial: gtsam.Values, carry: Carry, problem) -> None:
    """Start from where the previous chunk put the markers and the overlap's targets;
    carried variables this chunk does not make (a marker not seen again) are added."""
    markers = carried_markers(carry)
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


def _solve_chunk(part, site, camera, options: SmootherOptions, given, carry: Carry | None,
                 spans, aids: SmootherAids, prebuilt=None) -> SolvedChunk | _ChunkResult:
    """smoother.smooth's steps on one chunk up to its optimum (build, optimise,
    gate); a _ChunkResult without states when it cannot be solved. `prebuilt`:
    (what _build returns for these inputs, the seconds it took), built already."""
    started = time.perf_counter()
    pending, prebuilt_s = prebuilt if prebuilt is not None else (None, 0.0)

    def build(kept, cameras) -> Built | None:
        nonlocal pending
        if pending is not None:  # the first build, done beside the chunk before's hand-over
            parts, pending = pending, None
        else:
            parts = _build(kept, site, camera, options, cameras, carry, spans, aids)
        problem, initial, graph, projections = parts
        if graph is None:
            return None
        return Built(problem, initial, graph, projections, ordering.flight_ordering(problem, initial))

    calibration = None if options.refine_intrinsics else factors.calibration(camera)
    gated = gated_optimise(part, given, build, options, calibration)
    span = f"frames {part[0].frame}-{part[-1].frame}"
    if gated.built is None:
        return _empty(f"{span}: no feature marker left after gating" if gated.rejected else
                      f"{span}: no feature marker seen")
    if gated.lm.values is None:
        return _empty(f"{span}: {gated.lm.reason}", gated.lm.status, gated.iterations)
    optimised = time.perf_counter()
    build_s = prebuilt_s + gated.build_s
    solved = gated.built
    return SolvedChunk(solved.problem, solved.graph, gated.lm.values, solved.projections, solved.elimination,
                       gated.residuals_px, gated.lm.status, gated.lm.reason, gated.iterations, gated.initial_error,
                       gated.rejected, span, {"build": build_s, "optimise": optimised - started - gated.build_s})


def _report_chunk(solved: SolvedChunk, options: SmootherOptions, handover: int | None) -> _ChunkResult:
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
    calibration = None if options.refine_intrinsics else factors.calibration(problem.camera)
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
                           if problem.camera_fixes and not problem.camera_fixes[-1].absolute else None),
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

    def submit(self, chunk: Chunk, solved: SolvedChunk, options: SmootherOptions, handover: int | None,
               carried_in: Carry | None) -> None:
        if not self.forked or handover is None:
            # At once: the chunk's graph can go before the next chunk's is built.
            marginal = past_marginal(solved, handover, carried_in) if handover is not None else None
            self._pending.append((chunk, None, None, marginal, _report_chunk(solved, options, handover)))
            return
        context = multiprocessing.get_context("fork")
        receiver, sender = context.Pipe(duplex=False)

        def work() -> None:
            # Ctrl-C is the parent's to handle: it stops the solve, and the daemon child with it.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                sender.send(("marginal", past_marginal(solved, handover, carried_in)))
                sender.send(("report", _report_chunk(solved, options, handover)))
            except Exception:  # noqa: BLE001 - the parent re-raises it with the traceback
                sender.send(("error", traceback.format_exc()))

        child = context.Process(target=work, daemon=True)
        child.start()
        sender.close()
        # The parent keeps the chunk (a second graph in memory) to do the work itself
        # should the child die.
        self._pending.append((chunk, (solved, options, handover, carried_in), (child, receiver), None, None))

    def marginal(self) -> Marginal | None:
        """The hand-over marginal of the chunk submitted last."""
        chunk, job, forked, marginal, _ = self._pending[-1]
        if forked is None:
            return marginal
        received, marginal = self._receive(chunk, forked[1])
        if received:
            return marginal
        solved, _, handover, carried_in = job
        return past_marginal(solved, handover, carried_in)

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
