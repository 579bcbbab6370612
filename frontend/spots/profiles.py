"""Paint read from profiles of the smooth image, along a painted line and across it.

- `line_end`: how far paint carries a line on, chained over short gaps;
- `refine_end`: a line's end along one of its edges, sub-pixel: where the
  profile last falls through the level halfway between paint and asphalt;
- `piece_end`: the same for an entrance piece;
- `root_at`: paint a line wide leaving a point in a direction (a root at the
  back line, a piece at the entrance line): its edges' offsets, each row across
  it cut at half the paint's height (an edge's blurred step crosses the
  halfway level at the edge; worn paint is cut at half its own height);
- `line_paint`: a painted line's gray level.

Positions are working pixels; offsets along a direction are signed distances.
"""

from __future__ import annotations

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Edge, Stripe


def piece_end(frame: FrameContext, centre: np.ndarray, w: np.ndarray, v: np.ndarray, width_px: float,
              length_px: float, paint: float) -> float | None:
    """Where paint running along -w from `centre + length_px w` ends: the last fall
    through the level halfway between the piece's own paint (at most `paint`: worn
    paint is dimmer) and the asphalt, as an offset along w from `centre` (negative:
    past it); None if it does not end within the profile."""
    c = frame.config.ends
    asphalt = frame.asphalt_gray
    step = c.fine_step_px
    t = np.arange(length_px, -max(c.piece_past_min_px, c.piece_past_line_widths * width_px), -step)
    lateral = np.array(c.centre_lateral_line_widths) * width_px
    points = centre[None, None, :] + t[None, :, None] * w[None, None, :] + lateral[:, None, None] * v[None, None, :]
    profile = frame.smooth_at(points.reshape(-1, 2)).reshape(len(lateral), len(t)).mean(axis=0)
    inside = t >= c.known_paint_from_px
    own = float(np.percentile(profile[inside], c.paint_percentile)) if np.any(inside) else paint
    level = asphalt + 0.5 * (min(own, paint) - asphalt)
    above = profile >= level
    falls = np.flatnonzero(above[:-1] & ~above[1:])
    for i in falls[::-1]:
        if above[i + 1:].any():
            continue
        return float(t[i] - step * (profile[i] - level) / (profile[i] - profile[i + 1]))
    return None


def line_paint(frame: FrameContext, line: Stripe) -> float:
    """A painted line's gray level (smooth image): the median along its centre line where usable."""
    t = np.linspace(line.t0, line.t1, frame.config.ends.line_paint_samples)
    points = line.centre_p[None, :] + t[:, None] * line.d[None, :]
    usable = frame.usable_at(points)
    return float(np.median(frame.smooth_at(points[usable]))) if usable.any() else float("nan")


def root_at(frame: FrameContext, q: np.ndarray, u: np.ndarray, paint: float, search_px: float,
            one_sided: bool = False) -> tuple[float, float, float] | None:
    """Paint a line wide leaving `q` along `u` (a separator's root at its back line, or
    its last piece before its entrance): the offsets (along u's left normal, from q)
    of its two edges and how far along u it is seen; None where no paint a line wide
    (both its edges seen, darker beyond each) starts within `roots.first_row_max_px`
    of q and `search_px` of u's line through it. Each row across it is cut at the level
    halfway from asphalt to its paint's height (the lot's `paint` at most: worn paint
    is dimmer; an edge's blurred step crosses that level at the edge). With
    `one_sided` (q on the row's lattice, which places a separator to half a pixel), a
    row may show one edge only, within `roots.lattice_edge_px` of where the lattice puts it, and a
    parked car's body over the rest: light paint running on into a light car, or a
    strip of paint narrower than the line against a dark one; the other edge is then
    a line width over."""
    c = frame.config.roots
    line_px, asphalt = frame.line_width_px, frame.asphalt_gray
    v = np.array([-u[1], u[0]])
    if not paint - asphalt >= c.min_contrast_gray:
        return None
    step = frame.config.ends.fine_step_px
    reach = search_px + c.reach_line_widths * line_px + c.reach_margin_px
    s = np.arange(-reach, reach + 1e-9, step)
    rows = np.arange(c.first_row_px, max(c.rows_min_px, c.rows_line_widths * line_px) + 1e-9, c.row_step_px)
    points = q[None, None, :] + rows[:, None, None] * u[None, None, :] + s[None, :, None] * v[None, None, :]
    profile = frame.smooth_at(points.reshape(-1, 2)).reshape(len(rows), len(s))
    usable = frame.usable_at(points.reshape(-1, 2)).reshape(len(rows), len(s))
    flank = int(round(c.flank_px / step))
    half = 0.5 * line_px
    found = []  # (row t, lower edge, upper edge)
    near = np.abs(s) <= search_px + line_px
    past = int(c.dark_car_past_px / step)  # samples beyond a run's end where a dark car's body is looked for

    def dark(r: int, k: int) -> bool:
        k = min(max(k, 0), len(s) - 1)
        return bool(usable[r, k] and profile[r, k] < asphalt - c.dark_car_below_asphalt_gray)

    for r in range(len(rows)):
        # Worn paint is dimmer than the lot's: cut at half its own height, if it stands clear of the grain.
        peak = float(np.max(np.where(usable[r] & near, profile[r], -np.inf)))
        if peak - asphalt < c.min_peak_fraction * (paint - asphalt):
            continue
        level = asphalt + 0.5 * (min(peak, paint) - asphalt)
        above = (profile[r] >= level) & usable[r]
        starts = np.flatnonzero(above[1:] & ~above[:-1]) + 1
        ends = np.flatnonzero(above[:-1] & ~above[1:])
        best, partial = None, None
        for i in starts:
            later = ends[ends >= i]
            j = int(later[0]) if len(later) else None
            lo_seen = i - flank >= 0 and usable[r, i - flank:i + 1].all()
            hi_seen = j is not None and j + flank < len(s) and usable[r, j:j + flank + 1].all()
            # Sub-pixel where the profile crosses the level; where the view stops instead, the last sample seen.
            rises = usable[r, i - 1] and profile[r, i] > profile[r, i - 1]
            lo = s[i - 1] + step * (level - profile[r, i - 1]) / (profile[r, i] - profile[r, i - 1]) if rises else s[i]
            falls = j is not None and usable[r, j + 1] and profile[r, j] > profile[r, j + 1]
            hi = s[j] + step * (profile[r, j] - level) / (profile[r, j] - profile[r, j + 1]) if falls \
                else s[j] if j is not None else s[-1]
            if lo_seen and hi_seen:
                centre = 0.5 * (lo + hi)
                if abs((hi - lo) - line_px) <= max(c.width_tolerance_min_px, c.width_tolerance_line_widths * line_px) \
                        and abs(centre) <= search_px:
                    if best is None or abs(centre) < abs(0.5 * (best[0] + best[1])):
                        best = (lo, hi)
                    continue
            if not one_sided:
                continue
            run = hi - lo
            # One edge seen: a light car runs on from the paint, or a dark one cuts it short.
            light = run > line_px + c.light_car_extra_px
            cut = c.dark_car_min_run_px <= run <= line_px - c.dark_car_short_px
            if lo_seen and abs(lo + half) <= c.lattice_edge_px and (
                    light or (j is not None and cut and dark(r, j + past))):
                partial = (lo, lo + line_px)
            elif hi_seen and abs(hi - half) <= c.lattice_edge_px and (light or (cut and dark(r, i - past))):
                partial = (hi - line_px, hi)
        if best is None:
            best = partial
        if best is not None:
            found.append((rows[r], *best))
    if len(found) < c.min_rows or found[0][0] > c.first_row_max_px:
        return None  # no paint a line wide leaving the back line
    found = np.array(found)
    centres = 0.5 * (found[:, 1] + found[:, 2])
    straight = np.abs(centres - np.median(centres)) <= c.straight_px
    if straight.sum() < c.min_rows:
        return None
    found = found[straight]
    return float(np.median(found[:, 1])), float(np.median(found[:, 2])), float(found[:, 0].max())


def line_end(frame: FrameContext, stripe: Stripe, t_from: float, sign: float, t_limit: float,
              max_gap_px: float) -> float:
    """How far paint carries a line on from `t_from` towards `t_limit` (along `sign`):
    runs of paint (samples at least 1 / `ends.run_level_divisor` of the way from the
    asphalt beside it to the line's own paint level) chained over gaps up to `max_gap_px`."""
    c = frame.config.ends
    width = stripe.width_px
    known = max(c.inside_min_px, c.inside_line_widths * width)
    span = abs(t_limit - t_from)
    steps = np.arange(-known, span + 1e-9, c.coarse_step_px)
    t = t_from + sign * steps
    lateral = np.array(c.centre_lateral_line_widths) * width
    normal = np.array([-stripe.d[1], stripe.d[0]])
    base = stripe.centre_p[None, :] + t[:, None] * stripe.d[None, :]
    points = base[None, :, :] + lateral[:, None, None] * normal[None, None, :]
    profile = frame.smooth_at(points.reshape(-1, 2)).reshape(len(lateral), len(t)).mean(axis=0)
    usable = frame.usable_at(base)
    paint = np.percentile(profile[steps <= -c.known_paint_from_px], c.paint_percentile)
    # Asphalt beside the line, a few widths off it.
    aside = frame.smooth_at((base + c.aside_line_widths * max(width, c.aside_min_width_px) * normal[None, :]))
    asphalt = np.median(aside)
    if paint - asphalt < c.min_contrast_gray:
        return t_from
    painted = (profile >= asphalt + (paint - asphalt) / c.run_level_divisor) & usable
    end, gap = 0.0, 0.0
    for step, is_paint in zip(steps[steps > 0], painted[steps > 0]):
        if is_paint:
            end, gap = step, 0.0
        else:
            gap += c.coarse_step_px
            if gap > max_gap_px:
                break
    return float(t_from + sign * end)


def refine_end(frame: FrameContext, edge: Edge, t_end: float, sign: float, width_px: float) -> float:
    """Sub-pixel position of a painted line's end along its edge: where the
    intensity just inside the paint last falls through the level halfway between
    paint and asphalt for good (a fleck or a seam inside the paint dips and recovers)."""
    c = frame.config.ends
    inside_px = max(c.inside_min_px, c.inside_line_widths * width_px)
    outside_px = max(c.outside_min_px, c.outside_line_widths * width_px)
    step = c.fine_step_px
    steps = np.arange(-inside_px, outside_px + 1e-9, step)
    lateral = np.array(c.edge_lateral_line_widths) * width_px
    t = t_end + sign * steps
    base = edge.p[None, :] + t[:, None] * edge.d[None, :]
    points = base[None, :, :] - lateral[:, None, None] * edge.o[None, None, :]
    profile = frame.smooth_at(points.reshape(-1, 2)).reshape(len(lateral), len(t)).mean(axis=0)
    settle = max(c.settle_min_px, c.settle_line_widths * width_px)
    paint = np.percentile(profile[steps <= -settle], c.paint_percentile)
    asphalt = np.median(profile[steps >= c.asphalt_outside_fraction * outside_px])
    if paint - asphalt < c.min_contrast_gray:
        return t_end
    level = 0.5 * (paint + asphalt)
    above = profile >= level
    hold = int(round(settle / step))
    for i in range(len(steps) - 2, -1, -1):
        if above[i] and not above[i + 1] and not above[i + 1:i + 1 + hold].any():
            frac = (profile[i] - level) / max(profile[i] - profile[i + 1], 1e-9)
            return float(t_end + sign * (steps[i] + step * frac))
    return t_end
