"""Rolling shutter: each corner seen at its own row's time, brought back to the frame's.

A rolling-shutter sensor exposes row v at t_frame + v / H x readout
(CameraModel.row_delay_s). A marker corner measured at row v therefore shows
the camera and the marker as they were delta = row_delay(v) after the frame's
time, not at it. The smoother reports every state at the frame's time, so each
measured corner is moved to where a global shutter would have seen it then:

    u_frame = u_measured - (pi(site_T_cam(t + delta)^-1 W(t + delta)) - pi(site_T_cam(t)^-1 W(t)))

with the motion over delta taken from the previous solve: a quadratic in time
fitted by least squares to the estimates within MOTION_WINDOW_S of the frame,
in the camera's tangent space and in the targets' position and yaw:

    site_T_cam(t + delta) = site_T_cam(t) Exp(rate delta + acceleration delta^2 / 2)
    W(t + delta)          = the target's marker at (x, y, z, yaw)(t + delta), same quadratic
    W(t + delta)          = W                       feature markers (fixed)

and the flight is solved again (`smooth_rolling_shutter`). The move is a few
pixels and depends on velocities, which the first solve knows to a few cm/s,
so the moved corner is exact to a few hundredths of a pixel after one pass;
a second pass takes out what the first solve's rolling-shutter bias left in
the velocities. The pixel noise is unchanged: the move is a function of the
states, not of the measurement.

Why moved corners and not a row-time projection factor in the graph: GTSAM's
Python has no rolling-shutter projection factor for our corner model, and a
Python CustomFactor per corner costs per variable on every call
(scripts/bench_smoother.py); the moved corners keep every factor in C++ and
every solve as fast as a global-shutter one.

Online (`FrameTimeMover`, `image_rate_corners`) there is no solve of the frames
after, and rates carried forward from past estimates lag the motion and feed
their noise back; so each corner is moved by its own image velocity since the
frame before, u - (du/dt) delta, which is causal and needs no estimate.

The readout itself (`refine_readout`) is the minimum of the solve's cost over
the readout, with a prior: the cost is quadratic in the readout to first order
(the move is linear in it), so solves three at a time walk the parabola onto its
minimum, and its curvature gives the readout's sigma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Mapping, Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, Site
from skygraph.estimation.factors import distort, marker_corners_local, normalised_to_pixels
from skygraph.estimation.row_time import rate_and_acceleration, window
from skygraph.estimation.types import CameraState, SmootherResult, TargetTrack

#: The longest time between two frames whose corners give an image velocity (the online
#: smoother's move; a gap longer than this leaves a frame's corners as measured).
MAX_IMAGE_GAP_S = 0.1
#: refine_readout: rounds of three solves at most, the smallest spacing of the three
#: readouts (below it the cost's differences near its minimum fall to the solver's
#: convergence noise), and the largest readout tried (a frame interval at 30 fps).
REFINE_ROUNDS = 6
MIN_REFINE_STEP_S = 0.001
MAX_READOUT_S = 1 / 30
#: Solves of the flight in `smooth_rolling_shutter`: the first at the measured
#: corners, then one per correction pass.
DEFAULT_PASSES = 2


@dataclass(frozen=True)
class Motion:
    """How a frame's states move over the readout, from the neighbouring frames'
    estimates: rate and acceleration of the camera's pose and of each target's."""

    camera: Mapping[int, np.ndarray]
    """frame -> 2x6 (rate per second, acceleration per second squared) of the camera in
    GTSAM's Pose3 tangent order (rad about the camera's axes, then m along them):
    site_T_cam(t + dt) = site_T_cam(t) Exp(rate dt + acceleration dt^2 / 2)."""
    site_T_cam: Mapping[int, np.ndarray]
    """frame -> 4x4 at the frame's time."""
    targets: Mapping[tuple[int, int], tuple[np.ndarray, np.ndarray]]
    """(marker id, frame) -> (x, y, z, yaw) of the marker centre at the frame's time, and
    its 2x4 rate and acceleration (m/s, rad/s; per second squared)."""
    features: Mapping[int, np.ndarray]
    """feature marker id -> its 4x3 corners in the site frame (they do not move)."""


def camera_motion(cameras: Sequence[CameraState]) -> dict[int, np.ndarray]:
    """frame -> 2x6 rate and acceleration of the camera in its own tangent space, from
    the neighbouring estimates; zero where no neighbour is near in time."""
    times = np.array([c.stamp_ns * 1e-9 for c in cameras])
    poses = [gtsam.Pose3(c.site_T_cam) for c in cameras]
    motion: dict[int, np.ndarray] = {}
    for i, state in enumerate(cameras):
        near = window(i, times)
        motion[state.frame] = rate_and_acceleration(times[near] - times[i],
                                                     [gtsam.Pose3.Logmap(poses[i].between(poses[j])) for j in near])
    return motion


def target_motion(track: TargetTrack, marker_id: int) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """(marker id, frame) -> ((x, y, z, yaw), 2x4 rate and acceleration) of one track's states."""
    states = track.states
    times = np.array([s.stamp_ns * 1e-9 for s in states])
    pose = np.array([[*s.site_t_target, s.yaw_rad] for s in states])
    motion = {}
    for i, state in enumerate(states):
        near = window(i, times)
        deltas = pose[near] - pose[i]
        deltas[:, 3] = np.arctan2(np.sin(deltas[:, 3]), np.cos(deltas[:, 3]))
        motion[(marker_id, state.frame)] = (pose[i], rate_and_acceleration(times[near] - times[i], deltas))
    return motion


def _flat(site_t: np.ndarray, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = site_t
    return T


def motion_of(result: SmootherResult, site: Site) -> Motion:
    """The states' motion over a frame's readout, from a solve."""
    ids = {t.name: t.marker_id for t in site.targets}
    targets: dict = {}
    for track in result.targets:
        targets.update(target_motion(track, ids[track.name]))
    features = {}
    for f in result.features:
        T = _flat(f.site_t_marker, f.yaw_rad)
        features[f.marker_id] = (T[:3, :3] @ marker_corners_local(site.marker_size_for(f.marker_id)).T).T + T[:3, 3]
    return Motion(camera_motion(result.cameras), {c.frame: c.site_T_cam for c in result.cameras}, targets, features)


def image_rate_corners(frame: FrameDetections, neighbour: FrameDetections | None,
                       camera: CameraModel) -> FrameDetections:
    """A frame's corners moved to its time by each corner's own image velocity, from the
    same marker's corner in a neighbouring frame (the online smoother: the frame
    before, causal and free of its estimates). Each corner was seen at its row's
    time, so

        velocity = (u - u_neighbour) / (row time - neighbour's row time),   u_frame = u - velocity x delay

    (first order: over a frame interval the image's acceleration moves a corner by
    hundredths of a pixel). A marker not in the neighbour, or a neighbour more than
    MAX_IMAGE_GAP_S away, leaves the corners as measured. Rates from estimates
    carried forward lag the motion and feed their own noise back (centimetres on a
    follow); the image's own rate does neither."""
    if neighbour is None or camera.readout_time_s == 0.0 or not 0 < abs(frame.t_s - neighbour.t_s) <= MAX_IMAGE_GAP_S:
        return frame
    before = neighbour.by_id()
    markers = []
    for m in frame.markers:
        old = before.get(m.marker_id)
        if old is None:
            markers.append(m)
            continue
        now_s = frame.t_s + camera.row_delay_s(m.corners_px[:, 1])
        then_s = neighbour.t_s + camera.row_delay_s(old.corners_px[:, 1])
        velocity = (m.corners_px - old.corners_px) / (now_s - then_s)[:, None]
        delay = camera.row_delay_s(m.corners_px[:, 1])[:, None]
        markers.append(replace(m, corners_px=m.corners_px - velocity * delay))
    return replace(frame, markers=tuple(markers))


def frame_time_markers(frames: Sequence[FrameDetections], camera: CameraModel) -> list[FrameDetections]:
    """A flight's marker detections, each frame's corners moved to its time by their
    image velocity to the frame before (the frame after, for the first and after a
    gap): `image_rate_corners`, for a solver that models no motion within a frame
    (the parking smoother: the roof marker rides on a moving car)."""
    moved = []
    for i, frame in enumerate(frames):
        before = frames[i - 1] if i > 0 and 0 < frame.t_s - frames[i - 1].t_s <= MAX_IMAGE_GAP_S else None
        after = frames[i + 1] if before is None and i + 1 < len(frames) else None
        moved.append(image_rate_corners(frame, before if before is not None else after, camera))
    return moved


class FrameTimeMover:
    """The online smoother's rolling-shutter step: each frame offered comes back with its
    corners moved to its time by their image velocity since the frame before
    (`image_rate_corners`), with whatever rides along with it (its camera guess, its
    homographies). The first frame has none before it: it is held and comes back with
    the second, moved by its velocity to that one (left at its rows' times, it would
    start a target's track off by the readout's shift, which the misread gate would
    then hold against the next sightings)."""

    def __init__(self, camera: CameraModel):
        self.camera = camera
        self._before: FrameDetections | None = None  # the frame before, as measured
        self._held: tuple | None = None

    def offer(self, frame: FrameDetections, *riders) -> list[tuple]:
        """(moved frame, *riders) of the frames ready: none for the first, two for the second."""
        before, self._before = self._before, frame
        if before is None:
            self._held = (frame, *riders)
            return []
        ready = []
        if self._held is not None:
            (held, *held_riders), self._held = self._held, None
            ready.append((image_rate_corners(held, frame, self.camera), *held_riders))
        ready.append((image_rate_corners(frame, before, self.camera), *riders))
        return ready

    def flush(self) -> list[tuple]:
        """The held first frame, as measured, when no second came."""
        held, self._held = self._held, None
        return [] if held is None else [held]


def _project(camera: CameraModel, cam_points: np.ndarray) -> np.ndarray:
    """Nx2 distorted pixels of Nx3 points in camera coordinates (OpenCV's full model)."""
    xy = cam_points[:, :2] / cam_points[:, 2:3]
    return normalised_to_pixels(camera, distort(camera, xy))


def _site_corners(marker_id: int, frame: int, size_m: float, delays_s: np.ndarray,
                  motion: Motion) -> tuple[np.ndarray, np.ndarray] | None:
    """(4x3 corners at the frame's time, 4x3 at each corner's row time), site frame;
    None when the solve has no state for this marker in this frame."""
    local = marker_corners_local(size_m)
    if marker_id in motion.features:
        corners = motion.features[marker_id]
        return corners, corners
    state = motion.targets.get((marker_id, frame))
    if state is None:
        return None
    pose, (rate, acceleration) = state
    now = (_flat(pose[:3], pose[3])[:3, :3] @ local.T).T + pose[:3]
    later = np.empty_like(now)
    for k, d in enumerate(delays_s):
        moved = pose + rate * d + 0.5 * acceleration * d * d
        later[k] = _flat(moved[:3], moved[3])[:3, :3] @ local[k] + moved[:3]
    return now, later


def frame_time_corners(frames: Sequence[FrameDetections], site: Site, camera: CameraModel,
                       motion: Motion, readout_time_s: float | None = None) -> tuple[FrameDetections, ...]:
    """Each detection's corners moved from their rows' times to the frame's time (see
    the module's docstring). Frames without a camera estimate, and markers the
    solve has no state for, are returned as measured. `readout_time_s` overrides
    the camera's."""
    readout = camera.readout_time_s if readout_time_s is None else float(readout_time_s)
    if readout == 0.0:
        return tuple(frames)
    per_row_s = readout / camera.height_px
    moved_frames = []
    for frame in frames:
        site_T_cam = motion.site_T_cam.get(frame.frame)
        if site_T_cam is None or not frame.markers:
            moved_frames.append(frame)
            continue
        rate, acceleration = motion.camera.get(frame.frame, np.zeros((2, 6)))
        cam_T_site = np.linalg.inv(site_T_cam)
        markers = []
        for m in frame.markers:
            delays = m.corners_px[:, 1] * per_row_s
            corners = _site_corners(m.marker_id, frame.frame, site.marker_size_for(m.marker_id), delays, motion)
            if corners is None:
                markers.append(m)
                continue
            now, later = corners
            in_cam_now = (cam_T_site[:3, :3] @ now.T).T + cam_T_site[:3, 3]
            in_cam_later = np.empty_like(later)
            for k, d in enumerate(delays):
                # Camera at the row's time: site_T_cam Exp(rate d + acceleration d^2 / 2); the
                # point in that camera.
                cam_later_T_cam = gtsam.Pose3.Expmap(rate * d + 0.5 * acceleration * d * d).inverse().matrix()
                in_cam_later[k] = cam_later_T_cam[:3, :3] @ (cam_T_site[:3, :3] @ later[k] + cam_T_site[:3, 3]) \
                    + cam_later_T_cam[:3, 3]
            if np.any(in_cam_now[:, 2] <= 0) or np.any(in_cam_later[:, 2] <= 0):
                markers.append(m)
                continue
            shift = _project(camera, in_cam_later) - _project(camera, in_cam_now)
            markers.append(replace(m, corners_px=m.corners_px - shift))
        moved_frames.append(replace(frame, markers=tuple(markers)))
    return tuple(moved_frames)


Solve = Callable[[Sequence[FrameDetections], Mapping[int, np.ndarray] | None], SmootherResult]


def smooth_rolling_shutter(frames: Sequence[FrameDetections], site: Site, camera: CameraModel, solve: Solve,
                           initial_site_T_cam: Mapping[int, np.ndarray] | None = None,
                           passes: int = DEFAULT_PASSES, readout_time_s: float | None = None) -> SmootherResult:
    """`solve(frames, initial)` on the measured corners, then `passes - 1` times on the
    corners moved to their frames' times by the previous solve's motion, each seeded
    with the previous cameras. With no readout, one plain solve."""
    readout = camera.readout_time_s if readout_time_s is None else float(readout_time_s)
    result = solve(frames, initial_site_T_cam)
    if readout == 0.0:
        return result
    for _ in range(passes - 1):
        if not result.ok:
            break
        moved = frame_time_corners(frames, site, camera, motion_of(result, site), readout)
        result = solve(moved, {c.frame: c.site_T_cam for c in result.cameras})
    return result


@dataclass(frozen=True)
class ReadoutEstimate:
    """The readout found by `refine_readout`, and the flight solved with it."""

    readout_time_s: float
    sigma_s: float
    """1-sigma from the cost's curvature (prior included)."""
    prior_s: float
    prior_sigma_s: float
    costs: tuple[tuple[float, float], ...]
    """(readout s, solve cost) of every solve the estimate was fitted to."""
    result: SmootherResult
    """The flight solved at the estimated readout (`smooth_rolling_shutter`)."""


def _parabola(points: Sequence[tuple[float, float]]) -> tuple[float, float] | None:
    """(argmin, curvature d2/dr2) of the least-squares parabola through (r, cost) points;
    None if it does not open upwards."""
    r = np.array([p[0] for p in points])
    cost = np.array([p[1] for p in points])
    a, b, _ = np.polyfit(r, cost, 2)
    if not a > 0:
        return None
    return float(-b / (2 * a)), float(2 * a)


def refine_readout(frames: Sequence[FrameDetections], site: Site, camera: CameraModel, solve: Solve,
                   prior_s: float | None = None, prior_sigma_s: float = 0.02,
                   initial_site_T_cam: Mapping[int, np.ndarray] | None = None,
                   passes: int = DEFAULT_PASSES) -> ReadoutEstimate:
    """The readout that best explains the flight: the minimum of

        cost(r) = solve(corners moved by readout r).final_error + (r - prior)^2 / (2 prior_sigma^2)

    (final_error is half the whitened squared residuals, so this is the negative log
    posterior of r with the states profiled out), the motion taken from one solve at
    the measured corners. The move is linear in r, so the cost is a parabola to first
    order; far from its minimum the robust kernel flattens it. So three readouts are
    solved, the parabola through them fitted, and the three moved: onto its vertex
    when it lies outside them, closer about it (3 sigma apart) when inside, until the
    vertex lies within readouts spaced by its own few sigma (at most REFINE_ROUNDS
    times). The sigma is 1 / sqrt(curvature). The flight is then solved at the
    estimate (`smooth_rolling_shutter`). `prior_s` defaults to the camera's readout."""
    prior = camera.readout_time_s if prior_s is None else float(prior_s)
    if not prior_sigma_s > 0:
        raise ValueError(f"prior_sigma_s: expected > 0, got {prior_sigma_s}")
    base = solve(frames, initial_site_T_cam)
    if not base.ok:
        return ReadoutEstimate(prior, prior_sigma_s, prior, prior_sigma_s, (), base)
    motion = motion_of(base, site)
    seed = {c.frame: c.site_T_cam for c in base.cameras}
    costs: dict[float, float] = {}

    def cost_of(readout: float) -> float:
        if readout not in costs:
            solved = solve(frame_time_corners(frames, site, camera, motion, readout), seed)
            costs[readout] = float(solved.final_error + 0.5 * ((readout - prior) / prior_sigma_s) ** 2)
        return costs[readout]

    estimate, sigma = prior, prior_sigma_s
    centre, step = max(prior, 0.0), max(0.5 * prior_sigma_s, 0.005)
    for _ in range(REFINE_ROUNDS):
        step = min(step, 0.5 * MAX_READOUT_S)
        low = max(min(centre - step, MAX_READOUT_S - 2 * step), 0.0)  # a readout is never negative
        readouts = (low, low + step, low + 2 * step)
        fitted = _parabola([(r, cost_of(r)) for r in readouts])
        if fitted is None:  # no minimum between them: go where the cost is lowest, wider
            centre, step = min(readouts, key=cost_of), 2 * step
            continue
        vertex, curvature = fitted
        estimate, sigma = min(max(vertex, 0.0), MAX_READOUT_S), 1.0 / math.sqrt(curvature)
        if not readouts[0] <= vertex <= readouts[-1]:
            centre = min(max(vertex, readouts[0] - 2 * step), readouts[-1] + 2 * step)
            continue
        close = max(3.0 * sigma, MIN_REFINE_STEP_S)
        if step <= 1.5 * close:
            break
        centre, step = estimate, close
    result = smooth_rolling_shutter(frames, site, camera, solve, seed, passes, estimate)
    return ReadoutEstimate(estimate, sigma, prior, prior_sigma_s, tuple(sorted(costs.items())), result)
