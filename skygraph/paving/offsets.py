"""The smoother's solve of a track run with its GNSS logs' clock offsets estimated
(skygraph.estimation.clock_offset: the convention, video time = log time + offset,
and the method, a coarse match then the profile of the smoother's total cost).

`solve_with_offsets` joins every log at its offset (skygraph.paving.aids.join_fixes,
each with its antenna's lever arm), estimates each offset whose prior is not a known
value in turn (the targets' rovers first, then the drone's SRT; each at the others'
current values: they touch different states, the rover a target's and the SRT the
camera's, so one sweep is enough), and solves the whole flight once more at the
estimates: that last solve is the run's solution.

The profile's solves run on the flight, or, for a flight longer than the smoother's
chunk (SmootherOptions.chunk_frames), on the chunk-long window of consecutive frames
that holds the most fixes of that log beside a per-frame estimate (a chunked solve's
total cost counts the overlaps twice, and its solves would cost minutes each).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from skygraph.errors import warn
from skygraph.estimation.clock_offset import (
    MIN_INFORMATION_GAIN, OffsetEstimate, OffsetPrior, ProfileSettings, coarse_offset, known_estimate,
    offset_information, profile_offset,
)
from skygraph.estimation.gps_factors import RTK_INTERVAL_S
from skygraph.estimation.types import GpsFixes, SmootherAids
from skygraph.paving.aids import FixLog, JoinReport, join_fixes
from skygraph.timing import Stopwatch, Timing

COARSE_STEP_S = 0.01
"""The coarse match's grid (a quarter of a frame at 25 fps)."""
ROVER_ROBUST_M = 0.3
"""A rover fix farther than this from the per-frame marker track counts as far in the coarse match."""
DRONE_ROBUST_M = 3.0
"""The same for the drone's fixes about the camera track (metre-level, after their median difference)."""
DRONE_FIRST_STEP_S = 0.25
"""The drone's profile starts this wide: its fixes are metres, its offset known to tenths of a second at best."""


@dataclass(frozen=True, eq=False)
class ClockedLog:
    """One GNSS log with what the run knows of its clock and antenna."""

    log: FixLog
    base_offset_ns: int
    """The log-clock time of frame 0 (skygraph.paving.aids.log_offset_ns)."""
    prior: OffsetPrior = field(default_factory=OffsetPrior)
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The antenna in the body frame: the target marker's (a rover), the camera's (the drone)."""
    drone: bool = False
    """The drone's SRT (its fixes hold the cameras), else a target's rover (log.name)."""
    lever_arm_sigma_m: float = 0.0
    """The antenna's prior 1-sigma per axis about lever_arm_m, metres, for the log's RTK
    fixes (the drone's: estimated about it); 0: known."""


@dataclass(frozen=True)
class OffsetSolve:
    """The run's solution at the estimated offsets, and how it was found."""

    solution: object
    """skygraph.paving.solve.TrackSolution of the last solve."""
    timing: Timing
    """Every solve's time, the profile's included."""
    estimates: dict[str, OffsetEstimate]
    """Log name (a target's, or "drone") -> its offset."""
    joins: dict[str, tuple[GpsFixes, JoinReport]]
    """Log name -> its fixes as the last solve used them, and how they met the frames."""


def join_all(logs: Sequence[ClockedLog], frames, stamps, frame_rate_hz: float, offsets: dict[str, float],
             assign_at: dict[str, float] | None = None) -> dict[str, tuple[GpsFixes, JoinReport]]:
    """Every log's fixes at its offset (`offsets` by log name)."""
    assign_at = assign_at or {}
    return {c.log.name: join_fixes(c.log, frames, stamps, frame_rate_hz, c.base_offset_ns, offsets[c.log.name],
                                   assign_at.get(c.log.name), c.lever_arm_m, c.lever_arm_sigma_m) for c in logs}


def aids_of(logs: Sequence[ClockedLog], joins: dict[str, tuple[GpsFixes, JoinReport]]) -> SmootherAids:
    target_gps = {c.log.name: joins[c.log.name][0] for c in logs if not c.drone}
    drone = [joins[c.log.name][0] for c in logs if c.drone and joins[c.log.name][1].joined]
    return SmootherAids(target_gps=target_gps, camera_gps=drone[0] if drone else None)


def solve_with_offsets(run, camera, site, options, logs: Sequence[ClockedLog]) -> OffsetSolve:
    """The smoother's solution of pass 1's `run` (skygraph.paving.track.TrackRun) with each
    log at its estimated offset (see the module docstring); `options` are track's
    TrackOptions. A method other than the smoother, or a partial run, takes the logs at
    their priors' means without estimating anything."""
    from skygraph.paving import track

    clock = Stopwatch()
    frames = [e.frame for e in run.estimates]
    stamps = [e.stamp_ns for e in run.estimates]
    offsets = {c.log.name: c.prior.mean_s for c in logs}
    estimates = {c.log.name: known_estimate(c.prior) for c in logs}
    estimating = options.method == "smoother" and not run.partial
    for clocked in sorted(logs, key=lambda c: c.drone):  # the rovers first
        if clocked.prior.known or not estimating:
            continue
        estimate = _estimate(run, camera, site, options, logs, clocked, offsets)
        estimates[clocked.log.name] = estimate
        offsets[clocked.log.name] = estimate.offset_s
        if estimate.note:
            warn(f"{clocked.log.source}: clock offset: {estimate.note}")
    joins = join_all(logs, frames, stamps, run.frame_rate_hz, offsets)
    solution, _ = track.solve_run(run, camera, site, options, aids_of(logs, joins))
    return OffsetSolve(solution, clock.read(), estimates, joins)


def _estimate(run, camera, site, options, logs: Sequence[ClockedLog], clocked: ClockedLog,
              offsets: dict[str, float]) -> OffsetEstimate:
    from skygraph.paving import track

    window = _window(run, site, clocked, options.solve.smoother.chunk_frames)
    frames = [e.frame for e in window.estimates]
    stamps = [e.stamp_ns for e in window.estimates]
    name, prior = clocked.log.name, clocked.prior
    track_t, track_xy = _video_track(window, site, clocked)
    log = clocked.log
    located = np.all(np.isfinite(log.site_t[:, :2]), axis=1)
    log_t = (log.stamp_ns[located] - clocked.base_offset_ns) * 1e-9 + prior.mean_s
    spacing = options.solve.smoother.camera_gps_interval_s if clocked.drone else 0.0
    if clocked.drone and np.any(log.absolute):
        spacing = RTK_INTERVAL_S  # the RTK fixes are used at their own rate
    information = offset_information(log_t, log.sigma_m[located, 0], track_t, track_xy, spacing)
    if information < MIN_INFORMATION_GAIN / prior.sigma_s ** 2:
        return known_estimate(prior, f"the video's {'camera' if clocked.drone else 'target'} moves too little "
                                     f"beside the fixes to tell their clock (they could hold it to "
                                     f"{_sigma_text(information)}, the prior holds it to {prior.sigma_s:g} s): "
                                     f"the prior is used")
    coarse = _coarse(clocked, track_t, track_xy)
    if coarse is None:
        return known_estimate(prior, "nothing in the video moves enough to match the log's positions (or too few "
                                     "fixes fall beside a per-frame estimate): the prior is used")
    period_s = 1.0 / run.frame_rate_hz
    first_step = DRONE_FIRST_STEP_S if clocked.drone else 0.5 * period_s
    settings = ProfileSettings(first_step_s=first_step, max_step_s=min(1.0, prior.sigma_s))
    def cost(offset_s: float, centre_s: float) -> float | None:
        # Within a frame of the centre, the fixes keep the frames they take at the centre (a
        # round's three offsets share them), so the cost moves smoothly with the offset;
        # wider steps (the drone's) join at the offset itself, not a second's extrapolation.
        assign = centre_s if abs(offset_s - centre_s) <= period_s else offset_s
        joins = join_all(logs, frames, stamps, run.frame_rate_hz, {**offsets, name: offset_s}, {name: assign})
        solution, _ = track.solve_run(window, camera, site, options, aids_of(logs, joins))
        error = solution.details.get("final_error")
        return error if solution.method == "smoother" and error is not None else None

    return profile_offset(cost, prior, coarse, settings, coarse)


def _video_track(run, site, clocked: ClockedLog) -> tuple[np.ndarray, np.ndarray]:
    """(times s, horizontal positions) of pass 1's per-frame track the log is matched to:
    the target's marker centres for a rover, the camera centres for the drone."""
    t_s, xy = [], []
    index = None if clocked.drone else [t.name for t in site.targets].index(clocked.log.name)
    for e in run.estimates:
        if clocked.drone and e.camera.ok:
            xy.append(e.camera.site_T_cam[:2, 3])
        elif not clocked.drone and e.targets[index].ok:
            xy.append(e.targets[index].site_t_target[:2])
        else:
            continue
        t_s.append(e.stamp_ns * 1e-9)
    return np.array(t_s), np.array(xy).reshape(-1, 2)


def _sigma_text(information: float) -> str:
    return "nothing" if information <= 0 else f"{1 / np.sqrt(information):.2g} s"


def _coarse(clocked: ClockedLog, track_t: np.ndarray, track_xy: np.ndarray) -> float | None:
    """skygraph.estimation.clock_offset.coarse_offset of the log against the video's track."""
    log = clocked.log
    located = np.all(np.isfinite(log.site_t[:, :2]), axis=1)
    log_t = (log.stamp_ns[located] - clocked.base_offset_ns) * 1e-9
    return coarse_offset(log_t, log.site_t[located], track_t, track_xy, clocked.prior, COARSE_STEP_S,
                         DRONE_ROBUST_M if clocked.drone else ROVER_ROBUST_M, remove_bias=True)


def _window(run, site, clocked: ClockedLog, chunk_frames: int | None):
    """`run`, or for a run longer than `chunk_frames` its window of that many consecutive frames
    with the most of the log's fixes (at its prior's mean) beside a per-frame estimate."""
    if chunk_frames is None or run.frames_read <= chunk_frames:
        return run
    stamps = np.array([e.stamp_ns for e in run.estimates], dtype=np.int64)
    log = clocked.log
    fix_ns = log.stamp_ns - clocked.base_offset_ns + round(clocked.prior.mean_s * 1e9)
    index = None if clocked.drone else [t.name for t in site.targets].index(log.name)
    useful = np.array([e.camera.ok if clocked.drone else e.targets[index].ok for e in run.estimates])
    rows = np.clip(np.searchsorted(stamps, fix_ns), 0, len(stamps) - 1)
    counts = np.bincount(rows[useful[rows]], minlength=len(stamps))
    running = np.convolve(counts, np.ones(chunk_frames, dtype=int), mode="valid")
    start = int(np.argmax(running))
    end = start + chunk_frames
    kept = {e.frame for e in run.estimates[start:end]}
    return dataclasses.replace(
        run, detections=run.detections[start:end], estimates=run.estimates[start:end],
        homographies=tuple(h for h in run.homographies if h.frame_a in kept and h.frame_b in kept))
