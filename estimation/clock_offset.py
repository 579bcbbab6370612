"""A clock offset between the video and an external log (a target's GNSS rover, the
drone's DJI SRT), estimated with its 1-sigma. Pure numpy: the solves it needs are the
caller's (skygraph.paving.offsets wires them to the smoother).

Convention, the one used everywhere (track, simulate, summary.json):

    video time = log time + offset

with the log time on the video's scale already (a UTC log through --video-start, a
relative log from frame 0, an SRT's own timecodes): a fix the log stamps t was taken
at video time t + offset. A rover whose clock runs 0.3 s behind the video's has an
offset of +0.3 s.

The offset is a state with a prior (`OffsetPrior`: Gaussian, default mean 0 and sigma
1 s, "unknown within a second"; sigma 0 for a known offset, which is then not
estimated). It is estimated by its profile likelihood, in two stages:

1. `coarse_offset`: a grid over the prior's +-3 sigma (at most +-5 s), matching the
   log to a track the video gives without it (the per-frame PnP marker centres for a
   rover, the camera centres for the drone), a robust mean squared distance per
   offset, optionally after taking out the median difference (the drone's GNSS has a
   metre-level bias; a lever arm shifts a rover's antenna by a nearly constant
   amount). It only finds the basin: a few frames, at no solve's cost.
2. `profile_offset`: the total cost of the whole smoother, J(offset) = the graph's
   final error (0.5 chi^2, every factor, at the optimum of every other state for
   that offset) + the prior's 0.5 ((offset - mean) / sigma)^2, at three offsets
   about a centre; the parabola through them gives the MAP (its vertex) and the
   sigma (1 / sqrt(J''), the Laplace approximation of the offset's marginal, the
   same as the marginal covariance an in-graph offset variable would have at the
   optimum). The centre moves to the vertex and the step to about 2 sigma until the
   vertex lies within the step: J is then quadratic over the points (each fix moves
   by a fraction of its sigma), and the parabola's J differences, a few units, stand
   well above the solver's convergence noise (its relative tolerance of 1e-5 on a
   cost of ~1e4 is ~0.1; measured well below that).

Why a profile rather than an offset variable inside the graph: the offset's factor
needs the target's velocity at each fix (p(t_fix + offset) ~ p(frame) + v dt), which
no built-in GTSAM factor has, so it would be a gtsam.CustomFactor per fix (1-10 a
second). Measured here (scripts/bench_clock_offsets.py), such a call costs a few
microseconds whatever the size of the Values (GTSAM 4.3 does not copy them), so speed
alone would not decide; what does is that an extra flight-wide variable has to be
ordered, carried across chunk hand-overs and read back with its marginal, in every
path of the smoother, while the profile keeps the graph as it is (built-in
GPSFactor / GPSFactorArm on the fixes joined at each offset) at the price of 4 to 8
solves per estimated log (seconds for a 300-frame flight). Its sigma's honesty is
measured, not assumed: 1-sigma coverage over seeds, offsets and rover rates in
results/clock_offsets.json.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

DEFAULT_PRIOR_SIGMA_S = 1.0
"""An offset unknown within a second (the prior's 1-sigma, Gaussian about 0)."""
COARSE_RANGE_SIGMAS = 3.0
MAX_COARSE_RANGE_S = 5.0
MAX_TRACK_GAP_S = 0.25
"""The coarse match interpolates the video's track only between samples this close."""


@dataclass(frozen=True)
class OffsetPrior:
    """What is known of a log's clock offset before the flight is solved (seconds)."""

    mean_s: float = 0.0
    sigma_s: float = DEFAULT_PRIOR_SIGMA_S
    """1-sigma of the Gaussian prior; 0: the offset is known to be mean_s (not estimated)."""

    def __post_init__(self):
        if not math.isfinite(self.mean_s) or abs(self.mean_s) > 3600:
            raise ValueError(f"expected an offset within an hour, in seconds, got {self.mean_s}")
        if not (math.isfinite(self.sigma_s) and 0 <= self.sigma_s <= 60):
            raise ValueError(f"expected a sigma of 0 to 60 seconds, got {self.sigma_s}")

    @property
    def known(self) -> bool:
        return self.sigma_s == 0

    def cost(self, offset_s: float) -> float:
        """0.5 ((offset - mean) / sigma)^2, the prior's share of the total cost."""
        return 0.0 if self.known else 0.5 * ((offset_s - self.mean_s) / self.sigma_s) ** 2

    def as_dict(self) -> dict:
        return {"mean_s": self.mean_s, "sigma_s": self.sigma_s}


@dataclass(frozen=True)
class OffsetEstimate:
    """A log's clock offset as the flight gives it."""

    offset_s: float
    sigma_s: float
    """1-sigma, seconds; the prior's when the flight says nothing of it (the prior's own
    value when the offset is known)."""
    prior: OffsetPrior
    estimated: bool
    """False: the prior's mean taken as it is (known, or the estimate failed: see note)."""
    solves: int = 0
    """Smoother solves spent on the profile."""
    coarse_s: float | None = None
    """Where the coarse match put it (None: no match, started at the prior's mean)."""
    note: str = ""

    def as_dict(self) -> dict:
        return {"offset_s": round(self.offset_s, 6), "sigma_s": round(self.sigma_s, 6),
                "estimated": self.estimated, "prior": self.prior.as_dict(), "solves": self.solves,
                "coarse_s": None if self.coarse_s is None else round(self.coarse_s, 4),
                **({"note": self.note} if self.note else {})}


def known_estimate(prior: OffsetPrior, note: str = "") -> OffsetEstimate:
    return OffsetEstimate(prior.mean_s, prior.sigma_s, prior, False, note=note)


def coarse_offset(log_t_s: np.ndarray, log_xy: np.ndarray, track_t_s: np.ndarray, track_xy: np.ndarray,
                  prior: OffsetPrior, step_s: float, robust_m: float, remove_bias: bool,
                  min_matches: int = 5) -> float | None:
    """The grid offset (within the prior's COARSE_RANGE_SIGMAS sigma, at most
    MAX_COARSE_RANGE_S) whose log positions, moved to video time, lie nearest the
    video's track: the mean of min(d^2 / robust_m^2, 1) over the fixes that fall between
    two track samples at most MAX_TRACK_GAP_S apart (d horizontal, after the median
    difference when `remove_bias`). None when no offset matches `min_matches` fixes,
    or the best is not clearly better than a typical one (a target that never moves
    says nothing of its clock)."""
    log_t_s, track_t_s = np.asarray(log_t_s, float), np.asarray(track_t_s, float)
    log_xy, track_xy = np.asarray(log_xy, float)[:, :2], np.asarray(track_xy, float)[:, :2]
    if len(track_t_s) < 2 or len(log_t_s) < min_matches:
        return None
    half = min(COARSE_RANGE_SIGMAS * prior.sigma_s, MAX_COARSE_RANGE_S)
    grid = prior.mean_s + np.arange(-half, half + step_s / 2, step_s)
    costs = np.full(len(grid), np.inf)
    for i, offset in enumerate(grid):
        t = log_t_s + offset
        j = np.searchsorted(track_t_s, t)
        inside = (j > 0) & (j < len(track_t_s))
        j = np.clip(j, 1, len(track_t_s) - 1)
        t0, t1 = track_t_s[j - 1], track_t_s[j]
        inside &= (t1 - t0) <= MAX_TRACK_GAP_S
        if inside.sum() < min_matches:
            continue
        s = ((t - t0) / (t1 - t0))[inside, None]
        at = track_xy[j - 1][inside] * (1 - s) + track_xy[j][inside] * s
        difference = log_xy[inside] - at
        if remove_bias:
            difference = difference - np.median(difference, axis=0)
        costs[i] = float(np.mean(np.minimum(np.sum(difference ** 2, axis=1) / robust_m ** 2, 1.0)))
    finite = np.isfinite(costs)
    if not finite.any():
        return None
    best = int(np.argmin(costs))
    if not costs[best] < 0.8 * float(np.median(costs[finite])):
        return None
    if 0 < best < len(grid) - 1 and np.all(np.isfinite(costs[best - 1:best + 2])):
        before, at, after = costs[best - 1:best + 2]
        curvature = before + after - 2 * at
        if curvature > 0:
            return float(grid[best] + 0.5 * step_s * (before - after) / curvature)
    return float(grid[best])


MIN_INFORMATION_GAIN = 10.0
"""An offset is estimated only when the log's fixes could hold it this many times more
tightly than its prior does (its sigma shrunk at least ~3 times): below that, what the
profile finds is mostly where the noise model is wrong (a hovering drone's slowly
wandering GNSS error looks like motion of a camera that does not move)."""


def offset_information(fix_t_s: np.ndarray, sigma_h_m: np.ndarray, track_t_s: np.ndarray, track_xy: np.ndarray,
                       min_spacing_s: float = 0.0, smoothing_s: float = 0.2) -> float:
    """The information (1 / s^2) the fixes would give an offset: the sum over fixes of
    |v|^2 / sigma_h^2, v the video track's horizontal velocity at the fix (differences
    over `smoothing_s`), for fixes at least `min_spacing_s` apart (the drone's used
    fixes are thinned so) that fall within the track."""
    fix_t_s, sigma_h_m = np.asarray(fix_t_s, float), np.asarray(sigma_h_m, float)
    track_t_s, track_xy = np.asarray(track_t_s, float), np.asarray(track_xy, float)[:, :2]
    if len(track_t_s) < 2:
        return 0.0
    total, last = 0.0, -math.inf
    for t, sigma in zip(fix_t_s, sigma_h_m):
        if t - last < min_spacing_s or not (track_t_s[0] <= t <= track_t_s[-1]):
            continue
        lo, hi = np.searchsorted(track_t_s, [t - smoothing_s / 2, t + smoothing_s / 2])
        lo, hi = max(0, min(lo, len(track_t_s) - 2)), min(len(track_t_s) - 1, max(hi, lo + 1))
        span = track_t_s[hi] - track_t_s[lo]
        if not 0 < span <= 2 * MAX_TRACK_GAP_S:
            continue
        velocity = (track_xy[hi] - track_xy[lo]) / span
        total += float(velocity @ velocity) / sigma ** 2
        last = t
    return total


@dataclass(frozen=True)
class ProfileSettings:
    """How `profile_offset` steps."""

    first_step_s: float
    """The first half-spacing of the three offsets (e.g. half a frame period after a coarse match)."""
    min_step_s: float = 0.001
    max_step_s: float = 1.0
    max_solves: int = 12
    steps_per_sigma: float = 2.0
    """The step the fit settles on, in sigmas."""


def profile_offset(cost: Callable[[float, float], float | None], prior: OffsetPrior, start_s: float,
                   settings: ProfileSettings, coarse_s: float | None = None) -> OffsetEstimate:
    """The offset's MAP and sigma from the profile of `cost(offset, centre)` (the
    smoother's final error at an offset, None when that solve failed; `centre` the
    middle of the three offsets it is evaluated at, for the caller to keep what it
    chooses there, such as each fix's frame, alike for all three) plus the prior (see
    the module docstring). Not `estimated` (the prior's mean and sigma kept, with a
    note) when a solve fails or the profile is not convex at any step up to max_step_s."""
    cache: dict[tuple[float, float], float] = {}
    centre = float(start_s)

    def total(offset_s: float) -> float | None:
        key = (round(offset_s, 9), round(centre, 9))
        if key not in cache:
            value = cost(offset_s, centre)
            cache[key] = math.nan if value is None else value + prior.cost(offset_s)
        return None if math.isnan(cache[key]) else cache[key]

    def given_up(note: str) -> OffsetEstimate:
        return replace(known_estimate(prior, note), solves=len(cache), coarse_s=coarse_s)

    step = float(np.clip(settings.first_step_s, settings.min_step_s, settings.max_step_s))
    fit: tuple[float, float] | None = None
    while len(cache) < settings.max_solves:
        values = [total(centre - step), total(centre), total(centre + step)]
        if any(v is None for v in values):
            return given_up("a smoother solve of the profile failed: the prior's mean is used")
        before, at, after = values
        curvature = (before + after - 2 * at) / step ** 2
        if not (curvature > 0 and math.isfinite(curvature)):
            if step >= settings.max_step_s:
                break
            step = min(2 * step, settings.max_step_s)  # flat or noisy at this scale: look wider
            continue
        vertex = centre - 0.5 * (after - before) / (step * curvature)
        sigma = 1.0 / math.sqrt(curvature)
        fit = (vertex, sigma)
        wanted = float(np.clip(settings.steps_per_sigma * sigma, settings.min_step_s, settings.max_step_s))
        if sigma >= 0.9 * prior.sigma_s:
            # Information only adds: a sigma near the prior's is the prior's, seen through the solver's noise.
            return given_up("the flight does not fix this offset (its profile is the prior's): the prior is used")
        if abs(vertex - centre) <= 0.5 * step and 0.5 * wanted <= step <= 2 * wanted:
            return OffsetEstimate(vertex, sigma, prior, True, len(cache), coarse_s)
        # Towards the vertex (at most three steps: far out the cost need not be quadratic).
        centre += float(np.clip(vertex - centre, -3 * step, 3 * step))
        step = wanted
    if fit is not None:
        return OffsetEstimate(fit[0], fit[1], prior, True, len(cache), coarse_s,
                              f"the profile did not settle within {settings.max_solves} solves: its last fit")
    return given_up("the profile is not convex: the flight does not fix this offset; the prior is used")
