"""Online smoother: the batch smoother's factor graph, solved incrementally, one
update per frame, each frame reported as it was known right then (causal,
filtered), not as the whole flight later revises it.

    smoother = OnlineSmoother(site, camera, SmootherOptions())
    for frame in frames:
        ending = [h for h in homographies if h.frame_b == frame.frame]
        for estimate in smoother.add(frame, site_T_cam=pnp.get(frame.frame), homographies=ending):
            ...  # estimate.camera, estimate.targets: this frame, filtered
    result = smoother.result()  # a SmootherResult, as skygraph.estimation.smoother.smooth gives

or, for a list of frames, `smooth_online(frames, site, camera, options, pnp, aids=SmootherAids(homographies=...))`.

Graph: the batch smoother's (skygraph.estimation.factors: corner projections,
bearing-range rigid corners, survey and planar priors, WNOA target motion,
camera random walk), assembled frame by frame. Solvers:

- `lag_s` a number (default): gtsam.IncrementalFixedLagSmoother
  (skygraph.estimation.incremental). Cameras and target states older than the
  lag are marginalised, so a frame's cost stays flat. The feature markers (and
  the calibration, when refined) are re-stamped with the current time at
  every update and so never marginalised: every frame keeps teaching them the
  survey's errors, the marginalised frames' information staying on them as
  linear factors. The newest camera and each track's newest state are
  re-stamped too, so a gap in the detections longer than the lag still finds
  the state the next factor links to. Relinearisation is off in this mode: a
  variable is linearised where it enters, so each one enters at its own
  optimum: the camera resected on the markers already known
  (incremental.resect_camera), markers and targets from its corner rays met
  with their planes. Marginalising linear factors is exact, so the filtered
  estimates do not depend on the lag; a longer lag only costs time.
- `lag_s=None`: plain gtsam.ISAM2 over the whole history, relinearising; its
  cost per frame grows with the flight.

Ground homographies (skygraph.estimation.homography_factors; skygraph.paving.aids.GroundPairing
pairs each frame with fewer than four feature markers to a keyframe before
it) are given with their frame b, causally: `add(frame, homographies=[...])`.
Frame a must still have a camera in the solver. The keyframe's camera (frame
a of the last homography used) is re-stamped at every update, as the chain
heads are, until a homography from a later frame replaces it: a keyframe 10
frames back is outside a 0.1 s lag. The pairs' landmarks are linearised where
camera a's current rays meet the ground plane and eliminated at once (one
linear factor on cameras a and b per homography, incremental.ground_marginal: exact
with relinearisation off, and no landmark for the solver to marginalise).
Camera b, when it shows fewer than
four known feature markers, starts from the homography of those points (graph's
`resect_from_pairs`) as well as from the prediction, each refined by
Gauss-Newton on its markers and the pairs, the better kept. A homography whose
frame a has no camera (nothing detected there, or marginalised) is left out
and counted (`OnlineResult.homographies_unused`).

Start: frames wait until one shows a feature marker (nothing ties a camera to
the site before); that frame and the waiting ones are solved as a small batch
(skygraph.estimation.graph's initial guess and Levenberg-Marquardt) and enter the
incremental solver together, their estimates reported at that moment.
Homographies among the waiting frames go into that batch. Afterwards new
variables start from the PnP pose given for the frame, else from the last
camera extrapolated at constant velocity, refined as above;
targets out of view from the motion model's constant-twist prediction.

Misreads: before a frame's factors enter the solver, the detection that the
past explains worst is left out if it lies beyond `gate_sigma` sigmas
(`_misread`: a mapped marker against the camera resected on the frame's
markers, a new one against its survey, a target against its track's
prediction), and the frame is stepped again without it, up to GATE_ROUNDS
times; `rejected_detections` counts them, as the batch smoother's gate does.

Target tracks run on through frames without a sighting (the motion model
bridges them, their std growing); `result()` ends each track at its last
sighting, as the batch smoother does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, HomographyObservation, Site
from skygraph.estimation import checks, covariance, factors, graph as graphs, keys, lm, noise
from skygraph.estimation import homography_factors as ground
from skygraph.estimation import rolling_shutter
from skygraph.estimation.types import (
    CONVERGED,
    DEGENERATE,
    FAILED,
    NO_DATA,
    CameraState,
    FeatureState,
    SmootherAids,
    SmootherOptions,
    SmootherResult,
    TargetState,
    TargetTrack,
)
from skygraph.estimation.gate import GATE_ROUNDS
from skygraph.estimation.incremental import (
    IncrementalSolver, error_at, factors_on, ground_marginal, residual_px, resect_camera, target_from_rays,
)

DEFAULT_LAG_S = 0.1
"""Seconds of history the fixed-lag solver keeps (3 frames at 30 fps): the
estimates do not depend on it (see the module docstring), the cost does."""

_GATE_HISTORY = 2000
"""Corner residuals (the latest) whose median scales the gate (skygraph.estimation.smoother's
uses the whole flight's)."""


@dataclass(frozen=True)
class OnlineResult(SmootherResult):
    """A SmootherResult whose states are the per-frame (filtered) estimates."""

    frame_latency_s: tuple[tuple[int, float], ...] = ()
    """(frame, seconds) of every add() call that updated the solver: wall time from
    the detections in to that frame's estimates out."""
    lag_s: float | None = None
    """Fixed lag of the solver, seconds; None: iSAM2 over the whole history."""
    homographies_unused: int = 0
    """Ground homographies left out: their frame a had no camera in the solver (no
    marker seen there, or marginalised without being the keyframe)."""


@dataclass(frozen=True)
class OnlineEstimate:
    """What one update knew about one frame."""

    frame: int
    stamp_ns: int
    camera: CameraState | None
    """None when the frame shows no marker of the site."""
    targets: tuple[tuple[str, TargetState], ...]
    """(target name, state) of every track alive at this frame."""


@dataclass
class _Track:
    """One target's chain of states in the solver (mutable bookkeeping, not output)."""

    index: int
    head_frame: int
    head_stamp_ns: int
    head_pose: gtsam.Pose3
    head_twist: np.ndarray
    states: list[TargetState] = field(default_factory=list)


class OnlineSmoother:
    """Feed frames in time order with `add`; read each frame's estimate as it comes
    out, and the whole run with `result`."""

    def __init__(self, site: Site, camera: CameraModel, options: SmootherOptions = SmootherOptions(),
                 lag_s: float | None = DEFAULT_LAG_S):
        if lag_s is not None and not (lag_s > 0 and math.isfinite(lag_s)):
            raise ValueError(f"lag_s: expected a finite number of seconds > 0 (or None), got {lag_s}")
        self.site, self.camera, self.options = site, camera, options
        self._solver = IncrementalSolver(lag_s, relinearize=lag_s is None)
        self._calibration = None if options.refine_intrinsics else factors.calibration(camera)
        self._pending: list[tuple[FrameDetections, np.ndarray | None, tuple[HomographyObservation, ...]]] = []
        self._started = False
        self._last: tuple[int, int] | None = None  # (frame, stamp_ns) of the last frame added
        self._persistent: set[int] = set()
        self._features: set[int] = set()
        self._feature_frames: dict[int, int] = {}
        self._cameras: list[tuple[int, int, gtsam.Pose3]] = []  # the last two (frame, stamp_ns, pose)
        self._tracks: dict[int, _Track] = {}
        self._camera_states: list[CameraState] = []
        self._residual_sigmas: list[float] = []
        self._rejected: list[tuple[int, int]] = []  # (frame, marker id) the gate left out
        self._initial_error = 0.0
        self._final_error = 0.0
        self._unknown = 0
        self._updates = 0
        self._latencies: list[tuple[int, float]] = []
        self._timings = {"bootstrap": 0.0, "update": 0.0, "covariance": 0.0}
        self._failure: tuple[str, str] | None = None
        self._degenerate: str | None = None
        self._seen_any = False
        self._camera_stamps_s: dict[int, float] = {}  # frame -> its camera's stamp in the solver
        self._keyframe: int | None = None  # frame a of the last homography used (kept, see `_step`)
        self._homographies = 0  # G(h, .) keys handed out
        self._ground_pairs = 0
        self._ground_outliers = 0
        self._homographies_dropped = 0
        self._row_times = rolling_shutter.FrameTimeMover(camera)  # a rolling shutter's corners to frame times

    # ----------------------------------------------------------------------------------
    # Feeding frames

    def add(self, frame: FrameDetections, site_T_cam: np.ndarray | None = None,
            homographies: Sequence[HomographyObservation] = ()) -> tuple[OnlineEstimate, ...]:
        """Take one frame (after every earlier one), with the ground homographies
        that end at it (frame_b this frame, frame_a an earlier one); return the
        estimates it releases: usually this frame's; none while no feature marker
        has been seen yet (or after a failed update); the waiting frames too when
        the first one is (with a rolling shutter, the first frame's with the second's)."""
        started = time.perf_counter()
        if self._last is not None:
            if frame.frame <= self._last[0]:
                raise ValueError(f"frames: expected increasing frame indices, got {frame.frame} after {self._last[0]}")
            if frame.stamp_ns <= self._last[1]:
                raise ValueError(
                    f"stamp_ns: expected to increase with the frame index, got {frame.stamp_ns} at frame "
                    f"{frame.frame} after {self._last[1]} at frame {self._last[0]}"
                )
        for h in homographies:
            if h.frame_b != frame.frame or h.frame_a >= frame.frame:
                raise ValueError(f"homographies: expected frame_b {frame.frame} and an earlier frame_a, "
                                 f"got {h.frame_a} -> {h.frame_b}")
        homographies = tuple(homographies)
        self._last = (frame.frame, frame.stamp_ns)
        if self._failure is not None:
            return ()
        if self.camera.readout_time_s == 0.0:
            return self._take(frame, site_T_cam, homographies, started)
        ready = self._row_times.offer(frame, site_T_cam, homographies)  # the first frame waits for the second
        return sum((self._take(*item, started) if self._failure is None else () for item in ready), ())

    def _take(self, frame: FrameDetections, site_T_cam: np.ndarray | None,
              homographies: tuple[HomographyObservation, ...], started: float) -> tuple[OnlineEstimate, ...]:
        """One frame's update (its corners at the frame's time); the estimates it releases."""
        problem = graphs.index_problem([frame], self.site, self.camera, self.options)
        self._unknown += problem.ignored_detections
        self._seen_any |= bool(problem.observations)
        try:
            if not self._started:
                if problem.observations or self._pending:
                    self._pending.append((frame, site_T_cam, homographies))
                if not problem.features_seen:
                    return ()
                estimates = self._bootstrap()
            else:
                estimates = self._step(frame, problem, site_T_cam, homographies)
        except (RuntimeError, IndexError, ValueError) as error:  # gtsam's exceptions, as pybind11 maps them
            text = checks.first_sentence(error)
            status = DEGENERATE if "ndetermin" in text else FAILED
            self._failure = (status, f"incremental update failed at frame {frame.frame} ({text}); "
                                     f"estimates up to the frame before are kept")
            return ()
        if estimates:
            self._latencies.append((frame.frame, time.perf_counter() - started))
        return estimates

    def _bootstrap(self) -> tuple[OnlineEstimate, ...]:
        """The waiting frames as one small batch problem: skygraph.estimation.graph's guess,
        LM, then into the incremental solver."""
        started = time.perf_counter()
        frames = [f for f, _, _ in self._pending]
        given = {f.frame: T for f, T, _ in self._pending if T is not None}
        waiting = {f.frame for f in frames}
        homographies = [h for _, _, hs in self._pending for h in hs if h.frame_a in waiting]
        self._homographies_dropped += sum(len(hs) for _, _, hs in self._pending) - len(homographies)
        self._pending = []
        problem = graphs.index_problem(frames, self.site, self.camera, self.options,
                                       SmootherAids(homographies=homographies))
        self._homographies = len(problem.ground)
        self._ground_pairs += sum(len(p.pixels_a) for p in problem.ground)
        if problem.ground:
            self._keyframe = problem.ground[-1].frame_a
        anchor = frames[-1]
        # Tracks run on to the newest frame, as they will from here on.
        all_frames = [f.frame for f in frames]
        spans = {t: tuple(f for f in all_frames if f >= span[0]) for t, span in problem.target_frames.items()}
        problem = replace(problem, target_frames=spans)
        initial = graphs.initial_values(problem, given or None, self.options)
        graph, projections = graphs.build_graph(problem, initial, self.options)
        values = lm.optimise_to_tolerance(graph, initial, self.options)

        # Every variable enters now: older stamps would have the solver marginalise
        # the first frames in the very update that adds them.
        stamps_s = {key: anchor.stamp_ns * 1e-9 for key in values.keys()}
        self._features.update(problem.features_seen)
        self._persistent.update(keys.feature_key(m) for m in problem.features_seen)
        self._persistent.update(keys.feature_corner_key(m, k) for m in problem.features_seen for k in range(keys.CORNERS))
        if self.options.refine_intrinsics:
            self._persistent.add(keys.calibration_key())
        self._solver.update(graph, values, stamps_s)
        self._updates += 1
        self._started = True
        self._timings["bootstrap"] += time.perf_counter() - started

        by_frame: dict[int, list[tuple[graphs.Observation, int]]] = {}
        for observation, first in projections:
            by_frame.setdefault(observation.frame, []).append((observation, first))
            if not observation.is_target:
                self._feature_frames[observation.marker_index] = self._feature_frames.get(observation.marker_index, 0) + 1
        for frame in problem.camera_frames:
            pose = self._solver.pose(keys.camera_key(frame))
            self._cameras = (self._cameras + [(frame, problem.stamps_ns[frame], pose)])[-2:]
            self._camera_stamps_s[frame] = anchor.stamp_ns * 1e-9
        for pairs in problem.ground:
            self._ground_outliers += self._outlier_pairs(pairs, values)
        for t, span in spans.items():
            last = span[-1]
            pose = self._solver.pose(keys.target_pose_key(t, last))
            self._tracks[t] = _Track(t, last, problem.stamps_ns[last], pose,
                                     self._solver.vector(keys.target_velocity_key(t, last)))

        estimates = []
        for frame in all_frames:
            observed = by_frame.get(frame, [])
            camera = None
            if frame in problem.camera_frames:
                camera = self._camera_state(frame, problem.stamps_ns[frame], graph, initial, observed)
            targets = tuple(
                (self.site.targets[t].name, self._target_state(t, frame, problem.stamps_ns[frame], problem.observations))
                for t, span in spans.items() if frame in span
            )
            estimates.append(OnlineEstimate(frame, problem.stamps_ns[frame], camera, targets))
        return tuple(estimates)

    def _step(self, frame: FrameDetections, problem: graphs.Problem, site_T_cam,
              homographies: Sequence[HomographyObservation] = (),
              gate_rounds: int = GATE_ROUNDS) -> tuple[OnlineEstimate, ...]:
        """One frame's variables and factors, one incremental update, its estimates read back.
        A detection the gate finds inconsistent (`_misread`) is left out and the frame
        stepped again without it, up to `gate_rounds` times."""
        started = time.perf_counter()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps_s: dict[int, float] = {}
        now_s = frame.stamp_ns * 1e-9
        observations = problem.observations
        site, options = self.site, self.options

        # 1. The camera: a random walk from the last one, starting from its resection
        # on the markers already known and the ground pairs (see incremental.resect_camera).
        pairs = self._usable_pairs(homographies)
        guess = None
        camera_key = keys.camera_key(frame.frame)
        corner_graphs = [
            factors.corner_projections(camera_key, graphs.site_corner_keys(o), o.corners_px,
                                       noise.corner_noise(o.sigma_px, options), self._calibration)
            for o in observations
        ]
        ground_graphs = []
        if observations or pairs:
            known = [(o, g) for o, g in zip(observations, corner_graphs) if not o.is_target and o.marker_index in self._features]
            starts = [factors.pose3_from_matrix(site_T_cam) if site_T_cam is not None else self._predict_camera(frame.stamp_ns)]
            fixed = gtsam.Values()
            for o, _ in known:
                for key in graphs.site_corner_keys(o):
                    fixed.insert(key, self._solver.point(key))
            plane_z = options.ground_plane_z_m
            ground_linear = []
            for p in pairs:
                pose_a = self._solver.pose(keys.camera_key(p.frame_a))
                # The landmarks are linearised on camera a's rays (relinearisation is off: where a variable enters
                # is where it stays linearised); camera b's guess only serves the rays of a that miss the plane.
                at = gtsam.Values()
                at.insert(keys.camera_key(p.frame_a), pose_a)
                for key, point in zip(p.landmark_keys(), graphs.ground_landmark_guesses(
                        p, {p.frame_a: pose_a, p.frame_b: starts[0]}, plane_z)):
                    fixed.insert(key, point)
                    at.insert(key, point)
                landmarks = ground.homography_factors(p, options, self._calibration)
                ground_linear.append((p, landmarks, at))
                ground_graphs.append(factors_on(landmarks, camera_key))
                if len(known) < 4:
                    # Few markers: the prediction may be far off after a turn; the ground's own resection is not.
                    resected = graphs.resect_from_pairs(p, pose_a, True, plane_z)
                    if resected is not None:
                        starts.append(resected)
                stamps_s[keys.camera_key(p.frame_a)] = now_s
                self._keyframe = p.frame_a
            if self.options.refine_intrinsics:
                fixed.insert(keys.calibration_key(), self._solver.calibration(keys.calibration_key()))
            constraints = [g for _, g in known] + ground_graphs
            guess = min((resect_camera(camera_key, start, constraints, fixed) for start in starts),
                        key=lambda pose: error_at(constraints, fixed, camera_key, pose))
            if gate_rounds > 0 and options.gate_sigma is not None:
                # Nothing has entered the solver yet: a misread is left out before it can.
                misread = self._misread(frame.stamp_ns, observations, corner_graphs, fixed, camera_key, guess)
                if misread is not None:
                    marker_id = (site.targets[misread.marker_index].marker_id if misread.is_target
                                 else site.feature_markers[misread.marker_index].marker_id)
                    self._rejected.append((frame.frame, marker_id))
                    kept = replace(frame, markers=tuple(m for m in frame.markers if m.marker_id != marker_id))
                    return self._step(kept, graphs.index_problem([kept], site, self.camera, options), site_T_cam,
                                      homographies, gate_rounds - 1)
            values.insert(camera_key, guess)
            stamps_s[camera_key] = now_s
            for p, landmarks, at in ground_linear:
                graph.add(ground_marginal(p, landmarks, at, camera_key, guess, self._refined_calibration()))
            head_frame, head_stamp, _ = self._cameras[-1]
            graph.push_back(factors.camera_walk([head_frame, frame.frame], [head_stamp, frame.stamp_ns], options))

        # 2. Feature markers seen for the first time: survey prior, rigid corners.
        for o in observations:
            if o.is_target:
                continue
            self._feature_frames[o.marker_index] = self._feature_frames.get(o.marker_index, 0) + 1
            if o.marker_index in self._features:
                continue
            marker = site.feature_markers[o.marker_index]
            corners = graphs.ray_plane(guess, o.ideal_xy, float(marker.site_t_marker[2]))
            yaw = graphs.yaw_from_corners(corners) if corners is not None else 0.0
            pose = factors.planar_pose(marker.site_t_marker, yaw)
            pose_key = keys.feature_key(o.marker_index)
            corner_keys = [keys.feature_corner_key(o.marker_index, k) for k in range(keys.CORNERS)]
            values.insert(pose_key, pose)
            for key, local in zip(corner_keys, factors.marker_corners_local(site.marker_size_m)):
                values.insert(key, pose.transformFrom(local))
            graph.push_back(factors.feature_prior(o.marker_index, marker, yaw, options))
            graph.push_back(factors.rigid_corners(pose_key, corner_keys, site.marker_size_m))
            self._features.add(o.marker_index)
            self._persistent.update([pose_key, *corner_keys])

        # 3. Targets: a state per live track (new ones from their first sighting), linked by the motion model.
        sighted = {o.marker_index: o for o in observations if o.is_target}
        for t in sorted(set(self._tracks) | set(sighted)):
            target = site.targets[t]
            track = self._tracks.get(t)
            pose_key, twist_key = keys.target_pose_key(t, frame.frame), keys.target_velocity_key(t, frame.frame)
            o = sighted.get(t)
            seen = target_from_rays(guess, o, target.marker_height_m) if o is not None else None
            if track is None:
                if seen is None:  # every ray missed the plane: start under the camera
                    below = guess.translation().copy()
                    below[2] = target.marker_height_m
                    seen = factors.planar_pose(below, 0.0)
                pose, twist = seen, np.zeros(6)
                graph.push_back(factors.target_motion(t, target, [frame.frame], [frame.stamp_ns], options))
            else:
                dt_s = (frame.stamp_ns - track.head_stamp_ns) * 1e-9
                predicted = track.head_pose.compose(gtsam.Pose3.Expmap(track.head_twist * dt_s))
                pose, twist = (seen if seen is not None else predicted), track.head_twist
                graph.add(gtsam.WnoaMotionFactorPose3(
                    gtsam.StateData(keys.target_pose_key(t, track.head_frame), keys.target_velocity_key(t, track.head_frame),
                                    track.head_stamp_ns * 1e-9),
                    gtsam.StateData(pose_key, twist_key, now_s),
                    noise.wnoa_psd(target, options)))
            values.insert(pose_key, pose)
            values.insert(twist_key, twist)
            stamps_s[pose_key] = stamps_s[twist_key] = now_s
            graph.push_back(factors.target_planar_priors(pose_key, target, factors.yaw_of(pose), options))
            if o is not None:
                corner_keys = [keys.target_corner_key(t, frame.frame, k) for k in range(keys.CORNERS)]
                for key, local in zip(corner_keys, factors.marker_corners_local(target.marker_size_m)):
                    values.insert(key, pose.transformFrom(local))
                    stamps_s[key] = now_s
                graph.push_back(factors.rigid_corners(pose_key, corner_keys, target.marker_size_m))
            if track is None:
                track = self._tracks[t] = _Track(t, frame.frame, frame.stamp_ns, pose, twist)

        # 4. Corner projections.
        projections = []
        for o, corner_graph in zip(observations, corner_graphs):
            projections.append((o, graph.size()))
            graph.push_back(corner_graph)
        if graph.size() == 0:
            return ()

        # The persistent keys and the chains' heads are never older than now (see the module docstring).
        for key in self._persistent:
            stamps_s[key] = now_s
        if self._cameras:
            stamps_s[keys.camera_key(self._cameras[-1][0])] = now_s
        # The keyframe's camera too, until a homography from a later one replaces it: the next
        # frames' homographies start from it, however long ago it fell out of the lag.
        if self._keyframe is not None:
            stamps_s[keys.camera_key(self._keyframe)] = now_s
        for track in self._tracks.values():
            if track.head_frame != frame.frame:
                stamps_s[keys.target_pose_key(track.index, track.head_frame)] = now_s
                stamps_s[keys.target_velocity_key(track.index, track.head_frame)] = now_s

        initial_values = self._projection_values(projections, values) if projections else None
        self._solver.update(graph, values, stamps_s)
        self._updates += 1
        self._note_stamps(stamps_s, now_s, [frame.frame, *(f for f, _, _ in self._cameras),
                                            *([self._keyframe] if self._keyframe is not None else [])])
        self._timings["update"] += time.perf_counter() - started

        camera = None
        if guess is not None:
            pose = self._solver.pose(keys.camera_key(frame.frame))
            self._cameras = (self._cameras + [(frame.frame, frame.stamp_ns, pose)])[-2:]
            camera = self._camera_state(frame.frame, frame.stamp_ns, graph, initial_values, projections)
        for p in pairs:
            # The landmarks are not variables of the solver (see ground_marginal): placed again midway
            # between the updated rays' hits on the ground, they show the pairs' misfit at the per-frame estimates.
            estimate, cameras = gtsam.Values(), {}
            for frame_key in (p.frame_a, p.frame_b):
                cameras[frame_key] = self._solver.pose(keys.camera_key(frame_key))
                estimate.insert(keys.camera_key(frame_key), cameras[frame_key])
            on_a = graphs.ground_landmark_guesses(p, cameras, options.ground_plane_z_m)
            on_b = graphs.ray_plane(cameras[p.frame_b], p.ideal_b, options.ground_plane_z_m)
            for key, point in zip(p.landmark_keys(), on_a if on_b is None else 0.5 * (on_a + on_b)):
                estimate.insert(key, point)
            if self.options.refine_intrinsics:
                estimate.insert(keys.calibration_key(), self._solver.calibration(keys.calibration_key()))
            self._ground_outliers += self._outlier_pairs(p, estimate)
        targets = []
        for t, track in sorted(self._tracks.items()):
            track.head_frame, track.head_stamp_ns = frame.frame, frame.stamp_ns
            track.head_pose = self._solver.pose(keys.target_pose_key(t, frame.frame))
            track.head_twist = self._solver.vector(keys.target_velocity_key(t, frame.frame))
            targets.append((site.targets[t].name, self._target_state(t, frame.frame, frame.stamp_ns, observations)))
        return (OnlineEstimate(frame.frame, frame.stamp_ns, camera, tuple(targets)),)

    # ----------------------------------------------------------------------------------
    # The consistency gate

    def _misread(self, stamp_ns: int, observations, corner_graphs, fixed: gtsam.Values, camera_key: int,
                 guess: gtsam.Pose3) -> graphs.Observation | None:
        """The detection of this frame that what is known so far explains worst, if it lies
        beyond `gate_sigma` sigmas; None when every one is inside. The batch smoother's gate
        (skygraph.estimation.smoother) judges a detection by the whole flight; this one can only use
        the past, so each kind is judged by what it already has:
        - a feature marker already mapped: its corners' RMS reprojection at the camera resected
          on the frame's markers, in sigmas, against the gate times the run's median (a camera
          model off everywhere gates nothing); only with three or more such markers, as with
          two a misread and a true marker explain each other equally well;
        - a feature marker seen for the first time: its rays' hit on its plane against its
          survey position, in survey sigmas;
        - a target with a track: its rays' hit against the motion model's prediction, in
          sigmas of the prediction (the last state's, the twist's times dt, the process
          noise's) and of the detection's own pixel noise on the ground."""
        gate = self.options.gate_sigma
        worst, worst_ratio = None, 1.0
        known = [(o, g) for o, g in zip(observations, corner_graphs)
                 if not o.is_target and o.marker_index in self._features]
        if len(known) >= 3:
            values = gtsam.Values(fixed)
            values.insert(camera_key, guess)
            history = self._residual_sigmas[-_GATE_HISTORY:]
            scale = max(1.0, float(np.median(history))) if history else 1.0
            for o, g in known:
                residuals = np.array([residual_px(g.at(i), values) for i in range(g.size())])
                ratio = math.sqrt(float(np.mean(residuals ** 2))) / o.sigma_px / (gate * scale)
                if ratio > worst_ratio:
                    worst, worst_ratio = o, ratio
        ground_px_m = max(guess.translation()[2], 1e-3) / self.camera.fx  # metres per pixel, roughly
        for o in observations:
            if o.is_target:
                ratio = self._target_miss_sigmas(o, stamp_ns, guess, ground_px_m) / gate
            elif o.marker_index not in self._features:
                marker = self.site.feature_markers[o.marker_index]
                corners = graphs.ray_plane(guess, o.ideal_xy, float(marker.site_t_marker[2]))
                if corners is None:
                    continue
                miss_m = float(np.linalg.norm(corners.mean(axis=0)[:2] - marker.site_t_marker[:2]))
                ratio = miss_m / math.hypot(marker.sigma_m, o.sigma_px * ground_px_m) / gate
            else:
                continue
            if ratio > worst_ratio:
                worst, worst_ratio = o, ratio
        return worst

    def _target_miss_sigmas(self, o, stamp_ns: int, guess: gtsam.Pose3, ground_px_m: float) -> float:
        """How far, in sigmas, the target's sighting lands from its track's prediction (0: no track)."""
        track = self._tracks.get(o.marker_index)
        if track is None or not track.states or track.states[-1].cov_site_t_target is None:
            return 0.0
        target = self.site.targets[o.marker_index]
        seen = target_from_rays(guess, o, target.marker_height_m)
        if seen is None:
            return 0.0
        dt_s = (stamp_ns - track.head_stamp_ns) * 1e-9
        predicted = track.head_pose.compose(gtsam.Pose3.Expmap(track.head_twist * dt_s))
        miss_m = float(np.linalg.norm(seen.translation()[:2] - predicted.translation()[:2]))
        head_var = float(np.max(np.linalg.eigvalsh(track.states[-1].cov_site_t_target[:2, :2])))
        twist_cov = self._covariance(keys.target_velocity_key(o.marker_index, track.head_frame), track.head_frame)
        twist_var = 0.0 if twist_cov is None else float(np.max(np.diag(twist_cov)[3:5]))
        accel_psd = float(noise.wnoa_psd(target, self.options)[3])
        variance = head_var + twist_var * dt_s ** 2 + accel_psd * dt_s ** 3 / 3 + (o.sigma_px * ground_px_m) ** 2
        return miss_m / math.sqrt(variance)

    # ----------------------------------------------------------------------------------
    # Guesses

    def _predict_camera(self, stamp_ns: int) -> gtsam.Pose3:
        """The last camera moved on at the velocity of the last two."""
        _, stamp1, pose1 = self._cameras[-1]
        if len(self._cameras) < 2:
            return pose1
        _, stamp0, pose0 = self._cameras[0]
        # Not further than two of the last steps: after a gap, the velocity is stale.
        ratio = min((stamp_ns - stamp1) / (stamp1 - stamp0), 2.0)
        return pose1.compose(gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(pose0.between(pose1)) * ratio))

    def _usable_pairs(self, homographies: Sequence[HomographyObservation]) -> list[ground.GroundPairs]:
        """The homographies whose frame a still has a camera in the solver, as graph
        pairs with fresh landmark keys; the others are counted and left out."""
        usable = []
        for h in homographies:
            if h.frame_a not in self._camera_stamps_s or h.pairs < 1:
                self._homographies_dropped += 1
                continue
            usable.append(ground.ground_pairs(self._homographies, h, self.camera, self.options.ground_max_pairs))
            self._homographies += 1
        self._ground_pairs += sum(len(p.pixels_a) for p in usable)
        return usable

    def _refined_calibration(self) -> gtsam.Cal3DS2 | None:
        """The intrinsics as the solver has them now, when they are refined (else None)."""
        if not self.options.refine_intrinsics:
            return None
        return self._solver.calibration(keys.calibration_key())

    def _note_stamps(self, stamps_s: Mapping[int, float], now_s: float, frames) -> None:
        """Which cameras the solver still holds after an update (`frames`: those this
        update may have stamped): the fixed-lag solver marginalises every key
        stamped before (newest stamp - lag)."""
        for frame in frames:
            key = keys.camera_key(frame)
            if key in stamps_s:
                self._camera_stamps_s[frame] = stamps_s[key]
        if self._solver.lag_s is None:
            return
        # A microsecond of margin: a key exactly at the boundary may go either way in floating point.
        horizon = now_s - self._solver.lag_s + 1e-6
        for frame in [f for f, stamp in self._camera_stamps_s.items() if stamp < horizon]:
            del self._camera_stamps_s[frame]

    def _outlier_pairs(self, pairs: ground.GroundPairs, values: gtsam.Values) -> int:
        residuals = ground.pair_residuals_px(pairs, values, self.options, self._calibration)
        return int(np.sum(np.any(residuals > self.options.outlier_sigma * self.options.ground_pixel_sigma_px, axis=1)))

    # ----------------------------------------------------------------------------------
    # Reading estimates back

    def _projection_values(self, projections, new_values: gtsam.Values) -> gtsam.Values:
        """Every variable the projections touch, at the guess (new) or the current estimate."""
        values = gtsam.Values()
        for o, _ in projections:
            for key in [keys.camera_key(o.frame), *graphs.site_corner_keys(o)]:
                if values.exists(key):
                    continue
                is_camera = key == keys.camera_key(o.frame)
                if new_values.exists(key):
                    values.insert(key, new_values.atPose3(key) if is_camera else new_values.atPoint3(key))
                else:
                    values.insert(key, self._solver.pose(key) if is_camera else self._solver.point(key))
        if self.options.refine_intrinsics:
            values.insert(keys.calibration_key(), self._solver.calibration(keys.calibration_key()))
        return values

    def _camera_state(self, frame: int, stamp_ns: int, graph, initial: gtsam.Values, projections) -> CameraState:
        camera_key = keys.camera_key(frame)
        estimate = self._projection_values(projections, gtsam.Values())
        if not estimate.exists(camera_key):  # a camera held by ground homographies alone
            estimate.insert(camera_key, self._solver.pose(camera_key))
        squared, features = [], 0
        for o, first in projections:
            features += not o.is_target
            for i in range(first, first + keys.CORNERS):
                factor = graph.at(i)
                residual = residual_px(factor, estimate)
                squared.append(residual * residual)
                self._residual_sigmas.append(residual / o.sigma_px)
                self._final_error += factor.error(estimate)
                if initial is not None:
                    self._initial_error += factor.error(initial)
        state = CameraState(frame, stamp_ns, estimate.atPose3(camera_key).matrix(), self._covariance(camera_key, frame),
                            features, float(np.sqrt(np.mean(squared))) if squared else float("nan"))
        self._camera_states.append(state)
        return state

    def _target_state(self, t: int, frame: int, stamp_ns: int, observations) -> TargetState:
        key = keys.target_pose_key(t, frame)
        pose = self._solver.pose(key)
        cov6 = self._covariance(key, frame)
        cov = None if cov6 is None else covariance.translation_cov_site(pose, cov6)
        observed = any(o.is_target and o.marker_index == t and o.frame == frame for o in observations)
        state = TargetState(frame, stamp_ns, pose.translation(), factors.yaw_of(pose), cov, observed)
        self._tracks[t].states.append(state)
        return state

    def _covariance(self, key: int, frame: int) -> np.ndarray | None:
        if not self.options.compute_covariance:
            return None
        started = time.perf_counter()
        try:
            cov = self._solver.covariance(key)
            if not np.all(np.isfinite(cov)):
                raise RuntimeError("non-finite covariance")
        except (RuntimeError, IndexError) as error:
            if self._degenerate is None:
                self._degenerate = checks.covariance_failure(checks.first_sentence(error), len(self._features), frame)
            cov = None
        self._timings["covariance"] += time.perf_counter() - started
        return cov

    # ----------------------------------------------------------------------------------
    # The whole run

    def result(self) -> OnlineResult:
        """Everything reported so far, in the batch smoother's structure: a camera per
        frame with a detection, each track from its first to its last sighting, the
        feature markers as the last update knows them."""
        for held, given, ending in self._row_times.flush():  # a flight of one frame: as measured
            if self._failure is None:
                self._take(held, given, ending, time.perf_counter())
        latency = tuple(self._latencies)
        lag = self._solver.lag_s
        if not self._started:
            reason = checks.NO_FEATURE_MARKER if self._seen_any else checks.NO_SITE_MARKER
            return OnlineResult(NO_DATA, reason, 0, 0.0, 0.0, unknown_detections=self._unknown, lag_s=lag)
        tracks = []
        for t, track in sorted(self._tracks.items()):
            states = list(track.states)
            while states and not states[-1].observed:
                states.pop()
            tracks.append(TargetTrack(self.site.targets[t].name, self.site.targets[t].marker_id, tuple(states)))
        features = []
        # After a failed update the solver cannot be read any more: no feature states then.
        for m in sorted(self._features) if self._failure is None else ():
            key = keys.feature_key(m)
            pose = self._solver.pose(key)
            cov6 = self._covariance(key, self._last[0])
            marker = self.site.feature_markers[m]
            features.append(FeatureState(marker.marker_id, pose.translation(), factors.yaw_of(pose),
                                         None if cov6 is None else covariance.translation_cov_site(pose, cov6),
                                         marker.site_t_marker, self._feature_frames.get(m, 0)))
        status, reason = CONVERGED, (f"{len(self._camera_states)} cameras, {self._updates} incremental updates "
                                     f"({'fixed lag %g s' % lag if lag is not None else 'full history'})")
        if self._failure is not None:
            status, reason = self._failure
        elif self._degenerate is not None:
            status, reason = DEGENERATE, self._degenerate
        elif self.options.compute_covariance:
            weak = checks.attitude_failure(self._camera_states, self.options.max_camera_rotation_std_rad,
                                           len(self._features))
            if weak is not None:
                status, reason = DEGENERATE, weak
        sigmas = np.array(self._residual_sigmas)
        if status != FAILED and sigmas.size:
            failure = checks.median_residual_failure(sigmas, self.options.max_median_residual_sigma,
                                                     "at the per-frame estimates",
                                                     f"a wrong start or {checks.PAVING_SUSPECTS}")
            if failure is not None:
                status, reason = FAILED, failure
        intrinsics = None
        if self.options.refine_intrinsics:
            intrinsics = self._solver.calibration(keys.calibration_key()).vector()
        return OnlineResult(
            status=status,
            reason=reason,
            iterations=self._updates,
            initial_error=self._initial_error,
            final_error=self._final_error,
            cameras=tuple(self._camera_states),
            targets=tuple(tracks),
            features=tuple(features),
            outlier_corners=int(np.sum(sigmas > self.options.outlier_sigma)),
            corners=int(sigmas.size),
            unknown_detections=self._unknown,
            rejected_detections=tuple(self._rejected),
            intrinsics=intrinsics,
            timings_s=tuple(self._timings.items()),
            ground_pairs=self._ground_pairs,
            ground_outlier_pairs=self._ground_outliers,
            frame_latency_s=latency,
            lag_s=lag,
            homographies_unused=self._homographies_dropped,
        )


def smooth_online(
    frames: Sequence[FrameDetections],
    site: Site,
    camera: CameraModel,
    options: SmootherOptions = SmootherOptions(),
    initial_site_T_cam: Mapping[int, np.ndarray] | None = None,
    lag_s: float | None = DEFAULT_LAG_S,
    aids: SmootherAids = SmootherAids(),
) -> OnlineResult:
    """Run OnlineSmoother over frames in frame order; `initial_site_T_cam` (frame ->
    4x4, e.g. PnP) seeds each frame's camera; each ground homography of `aids`
    is given with its frame b (frame a must come earlier). GPS fixes are not
    used online: ValueError when `aids` has some. The result's states are the
    per-frame estimates; `initial_error`/`final_error` sum the corner
    projections' errors at each frame's guess and at its estimate."""
    if aids.gps:
        raise ValueError("aids: expected no GPS fixes (the online smoother uses ground homographies only)")
    homographies = aids.homographies
    smoother = OnlineSmoother(site, camera, options, lag_s)
    given = initial_site_T_cam or {}
    ordered = sorted(frames, key=lambda f: f.frame)
    for a, b in zip(ordered, ordered[1:]):
        if a.frame == b.frame:
            raise ValueError(f"frames: expected each frame once, got frame {a.frame} twice")
    known = {f.frame for f in ordered}
    ending: dict[int, list[HomographyObservation]] = {}
    for h in homographies:
        for f in (h.frame_a, h.frame_b):
            if f not in known:
                raise ValueError(f"homographies: expected frames among those given, got frame {f} "
                                 f"(homography {h.frame_a} -> {h.frame_b})")
        ending.setdefault(h.frame_b, []).append(h)
    for frame in ordered:
        smoother.add(frame, given.get(frame.frame), ending.get(frame.frame, ()))
    return smoother.result()
