"""Paving quality control from an equipment trajectory (numpy only): speed, stops, passes.

Input everywhere: sample times t_s (seconds, strictly increasing) and the
equipment's ground position xy (Nx2, site frame ENU, metres), e.g. a target's
marker centre from `skygraph track`. Samples further apart in time than
`max_gap_s` split the trajectory into continuous pieces: nothing is assumed
about what happened inside a gap (no speed, no stop, no swept area).

- Speed: the slope of a least-squares line through the positions within
  +-window_s/2 of each sample, per axis (a local linear regression: a smoothed
  velocity that a missing frame does not upset).
- Stops: runs of samples whose smoothed speed is below a threshold, at least
  `min_stop_s` long. Smoothing smears a stop's edges by up to half the window,
  so each edge is then placed by a move-then-hold (hold-then-move) fit of the
  raw positions: moving (slowing down or speeding up at a constant rate) on one
  side of a sample time, standing still on the other; the edge is the sample
  time with the least squared residual.
- Passes: the trajectory is cut into passes, continuous traversals, where the
  direction of travel reverses (or turns back on itself by more than
  `reverse_angle_deg` from the pass's first direction): back and forth is two
  passes. Jitter (a "pass" shorter than `min_pass_length_m`) is dropped and the
  passes on either side joined when they go the same way. Each pass sweeps the
  working width across its direction of travel, centred on the trajectory; a
  grid cell counts that pass once if its centre lies in the swept area, however
  long the machine stood over it. The drums' reach ahead of and behind the
  tracked point is not added, so pass ends are short by that much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skygraph.common import frozen_array


def check_trajectory(t_s, xy) -> tuple[np.ndarray, np.ndarray]:
    """(t N, xy Nx2) as float arrays; ValueError unless t is finite and strictly increasing
    and xy finite with one row per time."""
    t = np.asarray(t_s, dtype=np.float64).ravel()
    p = np.asarray(xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2 or len(p) != len(t):
        raise ValueError(f"xy: expected {len(t)}x2 positions (one per time), got shape {p.shape}")
    p = p[:, :2]
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise ValueError("trajectory: expected finite times and positions")
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"t: expected strictly increasing times, got {t[k]:.6f} then {t[k + 1]:.6f} s")
    return t, p


def continuous_pieces(t_s: np.ndarray, max_gap_s: float) -> list[tuple[int, int]]:
    """[start, stop) index ranges of the pieces between gaps longer than max_gap_s."""
    if len(t_s) == 0:
        return []
    cuts = np.flatnonzero(np.diff(t_s) > max_gap_s) + 1
    edges = [0, *cuts.tolist(), len(t_s)]
    return list(zip(edges[:-1], edges[1:]))


def local_velocity(t_s, xy, window_s: float, max_gap_s: float) -> np.ndarray:
    """Nx2 velocity (m/s): per sample, the slope of the least-squares line through the
    samples of its continuous piece within +-window_s/2 (one-sided at the piece's ends);
    NaN where fewer than three samples fall in the window."""
    t, p = check_trajectory(t_s, xy)
    half = window_s / 2
    velocity = np.full((len(t), 2), np.nan)
    for a, b in continuous_pieces(t, max_gap_s):
        tt = t[a:b] - t[a]  # relative times keep the sums' cancellation small
        pp = p[a:b]
        zero = np.zeros(1)
        c1 = np.concatenate([zero, np.cumsum(np.ones_like(tt))])
        ct = np.concatenate([zero, np.cumsum(tt)])
        ctt = np.concatenate([zero, np.cumsum(tt * tt)])
        cx = np.vstack([np.zeros((1, 2)), np.cumsum(pp, axis=0)])
        ctx = np.vstack([np.zeros((1, 2)), np.cumsum(tt[:, None] * pp, axis=0)])
        lo = np.searchsorted(tt, tt - half, side="left")
        hi = np.searchsorted(tt, tt + half, side="right")
        n = c1[hi] - c1[lo]
        st, stt = ct[hi] - ct[lo], ctt[hi] - ctt[lo]
        sx, stx = cx[hi] - cx[lo], ctx[hi] - ctx[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            var = stt - st * st / n
            slope = (stx - st[:, None] * sx / n[:, None]) / var[:, None]
        ok = (n >= 3) & (var > 1e-12)
        velocity[a:b][ok] = slope[ok]
    return velocity


# ---------------------------------------------------------------------------
# speed and stops


@dataclass(frozen=True)
class StopOptions:
    """How speed is smoothed and what counts as a stop."""

    speed_window_s: float = 2.0
    """Width of the local regression window (seconds) for the speed profile."""
    stop_speed_mps: float = 1.0 / 60
    """A sample is stopped below this smoothed speed (m/s; 1 m/min: a paver crawls at 2..10)."""
    min_stop_s: float = 3.0
    """Shorter standstills (a roller's dwell at a reversal) are not stops."""
    merge_s: float = 1.0
    """Stopped runs less than this apart (a noisy blip of motion) are one stop."""
    max_gap_s: float = 2.0
    """Samples further apart than this split the trajectory."""

    def __post_init__(self):
        for name in ("speed_window_s", "stop_speed_mps", "min_stop_s", "max_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected > 0, got {value}")
        if not (math.isfinite(self.merge_s) and self.merge_s >= 0):
            raise ValueError(f"merge_s: expected >= 0 s, got {self.merge_s}")


@dataclass(frozen=True)
class SpeedProfile:
    """Smoothed speed at every sample."""

    t_s: np.ndarray
    velocity_mps: np.ndarray
    """Nx2 (east, north), m/s; NaN where the window holds too few samples."""

    def __post_init__(self):
        object.__setattr__(self, "t_s", frozen_array(self.t_s, dtype=None, finite=False))
        object.__setattr__(self, "velocity_mps", frozen_array(self.velocity_mps, dtype=None, finite=False))

    @property
    def speed_mps(self) -> np.ndarray:
        return np.hypot(self.velocity_mps[:, 0], self.velocity_mps[:, 1])

    @property
    def speed_m_per_min(self) -> np.ndarray:
        return 60.0 * self.speed_mps


def speed_profile(t_s, xy, window_s: float = 2.0, max_gap_s: float = 2.0) -> SpeedProfile:
    t, p = check_trajectory(t_s, xy)
    return SpeedProfile(t, local_velocity(t, p, window_s, max_gap_s))


def distance_m(profile: SpeedProfile, max_gap_s: float) -> float:
    """Distance travelled: the smoothed speed integrated over the continuous pieces
    (summing raw steps would add the position noise of every frame)."""
    total = 0.0
    for a, b in continuous_pieces(profile.t_s, max_gap_s):
        speed = profile.speed_mps[a:b]
        t = profile.t_s[a:b]
        ok = np.isfinite(speed[:-1]) & np.isfinite(speed[1:])
        total += float(np.sum(0.5 * (speed[:-1] + speed[1:])[ok] * np.diff(t)[ok]))
    return total


@dataclass(frozen=True)
class Stop:
    """The equipment standing still."""

    start_s: float
    end_s: float
    start_index: int
    """Sample index of start_s (into the trajectory given)."""
    end_index: int
    x_m: float
    """Mean position while stopped, site frame."""
    y_m: float
    open_start: bool = False
    """Already stopped when its piece of trajectory began (the video's start or a gap):
    the true start is earlier."""
    open_end: bool = False
    """Still stopped when its piece ended: the true end is later."""

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


def _hinge_edge(t: np.ndarray, p: np.ndarray, candidates: np.ndarray, moving_before: bool) -> int:
    """Index (into t) of the best edge among `candidates`: a least-squares fit of
    p = c + v d (+ a d^2) with d = min(t - tau, 0) (moving, then holding) or
    max(t - tau, 0) (holding, then moving). The d^2 term lets the motion slow down
    into the stop (speed up out of it), so a gradual halt ends where the machine
    comes to rest, not where the tangent of its cruise would have; it is used only
    when it fits significantly better (an F-test at 0.1 %), since it also makes
    the edge of an abrupt stop noisier."""
    n = len(t)
    best = {1: (int(candidates[0]), math.inf), 2: (int(candidates[0]), math.inf)}
    for k in candidates:
        d = t - t[k]
        ramp = np.minimum(d, 0.0) if moving_before else np.maximum(d, 0.0)
        A = np.column_stack([np.ones_like(t), ramp, ramp * ramp])
        for order in (1, 2):
            design = A[:, :order + 1]
            coef, *_ = np.linalg.lstsq(design, p, rcond=None)
            sse = float(np.sum((design @ coef - p) ** 2))
            if sse < best[order][1] - 1e-15:
                best[order] = (int(k), sse)
    (k1, sse1), (k2, sse2) = best[1], best[2]
    # 2-D positions: the quadratic adds 2 parameters (one per axis) over 2 n residuals.
    dof = max(2 * n - 8, 1)
    noise_var = max(sse2 / dof, 1e-8)  # a 0.1 mm floor, so exact data does not divide by zero
    f = (sse1 - sse2) / 2 / noise_var
    return k2 if f > 7.0 else k1  # F(2, many) at 0.1 %: 6.9


def find_stops(t_s, xy, options: StopOptions = StopOptions(), profile: SpeedProfile | None = None) -> tuple[Stop, ...]:
    """Stops, in time order (see the module docstring)."""
    t, p = check_trajectory(t_s, xy)
    profile = profile or speed_profile(t, p, options.speed_window_s, options.max_gap_s)
    speed = profile.speed_mps
    stopped = np.isfinite(speed) & (speed < options.stop_speed_mps)
    # Edge fits look this far out from the smoothed edge: it lies within half a window of the true one.
    reach = max(1.5 * options.speed_window_s, 2.0)
    stops: list[Stop] = []
    for a, b in continuous_pieces(t, options.max_gap_s):
        runs = _runs(stopped[a:b])
        merged: list[list[int]] = []
        for i0, i1 in runs:
            if merged and t[a + i0] - t[a + merged[-1][1]] <= options.merge_s:
                merged[-1][1] = i1
            else:
                merged.append([i0, i1])
        previous_end = a
        for n, (i0, i1) in enumerate(merged):
            s0, s1 = a + i0, a + i1
            following = a + merged[n + 1][0] if n + 1 < len(merged) else b - 1
            open_start, open_end = s0 == a, s1 == b - 1
            middle = (s0 + s1) // 2
            start = s0 if open_start else _edge(t, p, previous_end, middle, s0, reach, True)
            end = s1 if open_end else _edge(t, p, middle, following, s1, reach, False)
            previous_end = max(end, previous_end)
            if end <= start or t[end] - t[start] < options.min_stop_s:
                continue
            x, y = p[start:end + 1].mean(axis=0)
            stops.append(Stop(float(t[start]), float(t[end]), int(start), int(end), float(x), float(y),
                              open_start, open_end))
    return tuple(stops)


def _edge(t, p, lo: int, hi: int, rough: int, reach_s: float, is_start: bool) -> int:
    """The stop edge near sample `rough`, fitted on samples lo..hi (inclusive) within
    reach_s of it: a start has motion before it, an end after it."""
    lo = max(lo, int(np.searchsorted(t, t[rough] - reach_s)))
    hi = min(hi, int(np.searchsorted(t, t[rough] + reach_s, side="right")) - 1)
    if hi - lo < 5:
        return rough
    window = np.arange(lo, hi + 1)
    # The moving side needs three samples to give a velocity and a slowing, the holding side one.
    candidates = window[3:-1] if is_start else window[1:-3]
    if candidates.size == 0:
        return rough
    k = _hinge_edge(t[window], p[window], candidates - lo, moving_before=is_start)
    return lo + k


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (first, last) index pairs of the True runs of a boolean array."""
    padded = np.concatenate([[False], mask, [False]])
    change = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(int(s), int(e) - 1) for s, e in zip(change[::2], change[1::2])]


# ---------------------------------------------------------------------------
# passes


@dataclass(frozen=True)
class PassOptions:
    """How a trajectory is cut into passes and rasterised."""

    cell_m: float = 0.25
    """Grid cell edge, metres; cell edges lie on multiples of it, so maps of one site align."""
    direction_window_s: float = 1.0
    """Local regression window (seconds) for the direction of travel."""
    min_speed_mps: float = 0.03
    """Below this smoothed speed the direction of travel is not trusted (standing, jitter)."""
    reverse_angle_deg: float = 120.0
    """A turn of the direction of travel by more than this starts a new pass."""
    min_pass_length_m: float = 0.5
    """Passes covering less ground than this (start to end) are jitter and dropped."""
    max_gap_s: float = 2.0
    """Samples further apart than this split the trajectory (nothing is swept across a gap)."""

    def __post_init__(self):
        for name in ("cell_m", "direction_window_s", "min_speed_mps", "max_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected > 0, got {value}")
        if not 90 <= self.reverse_angle_deg <= 180:
            raise ValueError(f"reverse_angle_deg: expected 90..180, got {self.reverse_angle_deg}")
        if not (math.isfinite(self.min_pass_length_m) and self.min_pass_length_m >= 0):
            raise ValueError(f"min_pass_length_m: expected >= 0 m, got {self.min_pass_length_m}")


@dataclass(frozen=True)
class Pass:
    """One continuous traversal: samples first..last (inclusive) of the trajectory."""

    first: int
    last: int
    start_s: float
    end_s: float
    heading_rad: float
    """Direction from the pass's start to its end, counter-clockwise from east."""
    length_m: float
    """Straight-line distance from its start to its end."""


@dataclass(frozen=True)
class PassMap:
    """Pass counts on a grid of the site: counts[row, col] is the cell whose lower-left
    corner is (x0_m + col * cell_m, y0_m + row * cell_m)."""

    x0_m: float
    y0_m: float
    cell_m: float
    counts: np.ndarray
    """rows x cols, int: distinct passes over each cell."""
    passes: tuple[Pass, ...] = ()
    working_width_m: float = float("nan")

    def __post_init__(self):
        object.__setattr__(self, "counts", frozen_array(self.counts, dtype=np.int64, finite=False))
        if self.counts.ndim != 2:
            raise ValueError(f"counts: expected a 2-D grid, got shape {self.counts.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.counts.shape

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of the cell centres, each rows x cols."""
        rows, cols = self.shape
        x = self.x0_m + (np.arange(cols) + 0.5) * self.cell_m
        y = self.y0_m + (np.arange(rows) + 0.5) * self.cell_m
        return np.meshgrid(x, y)

    def count_at(self, x_m: float, y_m: float) -> int:
        """Count of the cell holding the point (0 outside the grid)."""
        col = math.floor((x_m - self.x0_m) / self.cell_m + 1e-9)
        row = math.floor((y_m - self.y0_m) / self.cell_m + 1e-9)
        rows, cols = self.shape
        return int(self.counts[row, col]) if 0 <= row < rows and 0 <= col < cols else 0

    def area_by_count_m2(self) -> dict[int, float]:
        """Area (m^2) covered exactly n times, for every n >= 1 present."""
        values, cells = np.unique(self.counts[self.counts > 0], return_counts=True)
        return {int(v): float(c) * self.cell_m ** 2 for v, c in zip(values, cells)}

    @property
    def covered_area_m2(self) -> float:
        return float(np.count_nonzero(self.counts)) * self.cell_m ** 2


def _directions(t, p, options: PassOptions) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: unit direction of travel (NaN where too slow) and speed (m/s)."""
    v = local_velocity(t, p, options.direction_window_s, options.max_gap_s)
    speed = np.hypot(v[:, 0], v[:, 1])
    moving = np.isfinite(speed) & (speed >= options.min_speed_mps)
    u = np.full_like(v, np.nan)
    u[moving] = v[moving] / speed[moving, None]
    return u, speed


def split_passes(t_s, xy, options: PassOptions = PassOptions()) -> tuple[Pass, ...]:
    """The passes of a trajectory (see the module docstring), in time order."""
    t, p = check_trajectory(t_s, xy)
    return tuple(_make_pass(t, p, a, b) for a, b in _pass_ranges(t, p, options, _directions(t, p, options)[0]))


def _pass_ranges(t, p, options: PassOptions, u: np.ndarray) -> list[tuple[int, int]]:
    cos_reverse = math.cos(math.radians(options.reverse_angle_deg))
    ranges: list[tuple[int, int]] = []
    for a, b in continuous_pieces(t, options.max_gap_s):
        moving = [i for i in range(a, b) if np.isfinite(u[i, 0])]
        if not moving:
            continue
        piece: list[tuple[int, int]] = []
        start, first_u, last_i = a, u[moving[0]], moving[0]
        for i in moving[1:]:
            if float(u[i] @ u[last_i]) < cos_reverse:
                # A reversal: the pass ends where it got furthest along its way.
                span = np.arange(last_i, i + 1)
                turn = int(span[np.argmax(p[span] @ u[last_i])])
                piece.append((start, turn))
                start, first_u = turn, u[i]
            elif float(u[i] @ first_u) < cos_reverse:
                piece.append((start, i - 1))  # it has turned back on itself: a U-turn
                start, first_u = i - 1, u[i]
            last_i = i
        piece.append((start, b - 1))
        ranges += _drop_jitter(p, piece, options.min_pass_length_m)
    return ranges


def _drop_jitter(p, ranges: list[tuple[int, int]], min_length_m: float) -> list[tuple[int, int]]:
    kept = [r for r in ranges if np.linalg.norm(p[r[1]] - p[r[0]]) >= min_length_m]
    joined: list[tuple[int, int]] = []
    for first, last in kept:
        if joined:
            prev_first, prev_last = joined[-1]
            if float((p[prev_last] - p[prev_first]) @ (p[last] - p[first])) > 0:
                joined[-1] = (prev_first, last)  # the same way on both sides of dropped jitter
                continue
        joined.append((first, last))
    return joined


def _make_pass(t, p, first: int, last: int) -> Pass:
    d = p[last] - p[first]
    return Pass(first, last, float(t[first]), float(t[last]), math.atan2(d[1], d[0]), float(np.hypot(*d)))


def pass_count_map(t_s, xy, working_width_m: float, options: PassOptions = PassOptions()) -> PassMap:
    """The pass-count map of a trajectory with a drum (or screed) `working_width_m` wide."""
    if not (math.isfinite(working_width_m) and working_width_m > 0):
        raise ValueError(f"working_width_m: expected > 0 m, got {working_width_m}")
    t, p = check_trajectory(t_s, xy)
    u, _ = _directions(t, p, options)
    ranges = _pass_ranges(t, p, options, u)
    passes = tuple(_make_pass(t, p, a, b) for a, b in ranges)
    half = working_width_m / 2
    cell = options.cell_m
    # The drum's axis per sample: across the direction of travel, held through standstills.
    normals = [_pass_normals(u, p, a, b) for a, b in ranges]
    if not ranges:
        return PassMap(0.0, 0.0, cell, np.zeros((0, 0), dtype=np.int64), passes, working_width_m)
    ends = np.vstack([np.vstack([p[a:b + 1] + half * n, p[a:b + 1] - half * n]) for (a, b), n in zip(ranges, normals)])
    x0 = math.floor(ends[:, 0].min() / cell) * cell
    y0 = math.floor(ends[:, 1].min() / cell) * cell
    cols = max(1, math.ceil((ends[:, 0].max() - x0) / cell))
    rows = max(1, math.ceil((ends[:, 1].max() - y0) / cell))
    counts = np.zeros((rows, cols), dtype=np.int64)
    for (a, b), n in zip(ranges, normals):
        swept = np.zeros((rows, cols), dtype=bool)
        left, right = p[a:b + 1] + half * n, p[a:b + 1] - half * n
        for k in range(b - a):
            _fill_quad(swept, x0, y0, cell, np.array([left[k], left[k + 1], right[k + 1], right[k]]))
        counts += swept
    return PassMap(x0, y0, cell, counts, passes, working_width_m)


def _pass_normals(u: np.ndarray, p: np.ndarray, a: int, b: int) -> np.ndarray:
    """Unit normals (left of travel) for samples a..b, one sign throughout the pass."""
    d = u[a:b + 1].copy()
    ok = np.isfinite(d[:, 0])
    if not ok.any():
        chord = p[b] - p[a]
        d[:] = chord / max(np.linalg.norm(chord), 1e-12)
    else:
        # Standing samples take the direction of the nearest moving one before (or after) them.
        idx = np.where(ok, np.arange(len(d)), -1)
        idx = np.maximum.accumulate(idx)
        first = int(np.argmax(ok))
        idx[idx < 0] = first
        d = d[idx]
    n = np.column_stack([-d[:, 1], d[:, 0]])
    reference = n[0]
    n[(n @ reference) < 0] *= -1  # a roller reversing without turning keeps its drum axis
    return n


def _fill_quad(mask: np.ndarray, x0: float, y0: float, cell: float, quad: np.ndarray) -> None:
    """Set the cells whose centres lie inside the quadrilateral (4x2, in order)."""
    rows, cols = mask.shape
    c0 = max(0, math.floor((quad[:, 0].min() - x0) / cell - 0.5))
    c1 = min(cols - 1, math.ceil((quad[:, 0].max() - x0) / cell - 0.5))
    r0 = max(0, math.floor((quad[:, 1].min() - y0) / cell - 0.5))
    r1 = min(rows - 1, math.ceil((quad[:, 1].max() - y0) / cell - 0.5))
    if c1 < c0 or r1 < r0:
        return
    x = x0 + (np.arange(c0, c1 + 1) + 0.5) * cell
    y = y0 + (np.arange(r0, r1 + 1) + 0.5) * cell
    X, Y = np.meshgrid(x, y)
    inside_pos = np.ones(X.shape, dtype=bool)
    inside_neg = np.ones(X.shape, dtype=bool)
    area = 0.0
    for k in range(4):
        ax, ay = quad[k]
        bx, by = quad[(k + 1) % 4]
        cross = (bx - ax) * (Y - ay) - (by - ay) * (X - ax)
        inside_pos &= cross >= 0
        inside_neg &= cross <= 0
        area += ax * by - bx * ay
    if abs(area) < 1e-12:
        return  # degenerate: the machine did not move between the samples
    mask[r0:r1 + 1, c0:c1 + 1] |= inside_pos if area > 0 else inside_neg


@dataclass(frozen=True)
class MapAgreement:
    """Two pass-count maps of one site compared cell by cell, over the cells either covers."""

    cells: int
    exact: float
    """Share of those cells with the same count."""
    within_one: float
    """Share with counts at most one apart."""


def compare_pass_maps(estimate: PassMap, truth: PassMap) -> MapAgreement:
    """Cell-by-cell agreement; the maps must share a cell size (their grids then align)."""
    if not math.isclose(estimate.cell_m, truth.cell_m):
        raise ValueError(f"cell_m: expected the same cell size, got {estimate.cell_m} and {truth.cell_m}")
    cell = truth.cell_m
    a, b = _on_common_grid(estimate, truth, cell)
    covered = (a > 0) | (b > 0)
    n = int(np.count_nonzero(covered))
    if n == 0:
        return MapAgreement(0, float("nan"), float("nan"))
    diff = np.abs(a - b)[covered]
    return MapAgreement(n, float(np.mean(diff == 0)), float(np.mean(diff <= 1)))


def _on_common_grid(m1: PassMap, m2: PassMap, cell: float) -> tuple[np.ndarray, np.ndarray]:
    maps = [m for m in (m1, m2)]
    col0 = [round(m.x0_m / cell) for m in maps]
    row0 = [round(m.y0_m / cell) for m in maps]
    c_min, r_min = min(col0), min(row0)
    c_max = max(c + m.shape[1] for c, m in zip(col0, maps))
    r_max = max(r + m.shape[0] for r, m in zip(row0, maps))
    out = []
    for c, r, m in zip(col0, row0, maps):
        grid = np.zeros((r_max - r_min, c_max - c_min), dtype=np.int64)
        grid[r - r_min:r - r_min + m.shape[0], c - c_min:c - c_min + m.shape[1]] = m.counts
        out.append(grid)
    return out[0], out[1]
