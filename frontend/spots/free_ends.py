"""Separators of a row whose back line is not seen (out of view, under parked cars).

A stripe of the separators' direction (known from the rows found at their
back lines; with no back line in view, the direction that gives the most)
whose end is paint stopping on asphalt in view, on the line through two other
separators' ends or at the depth of one a spot width over, gives its entrance
corners without a back line. Each comes with the sides of
it (+1, -1 along the row) that hold a spot: a neighbour one width over, or
that place out of view.
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Attachment, Stripe
from skygraph.frontend.spots.profiles import line_end
from skygraph.frontend.spots.rows import entrance_point


def free_separators(frame: FrameContext, stripes: list[Stripe], attachments: list[Attachment]
                    ) -> list[tuple[Attachment, tuple[int, ...]]]:
    """Separators whose back line is not seen (out of view, under a parked car): a
    stripe of the separators' direction with a free end (paint stopping on asphalt in
    view) on the line of another separator's entrance, a whole number of spot widths
    along it. Each comes with the sides (+1, -1 along the row) that have a spot: a
    neighbour one width over, or that place out of view (room for a spot)."""
    if not attachments:
        # No back line in view (a drone turned across the rows): which way the separators
        # run is then the way that gives the most free ends on entrance lines.
        tried = [_free_separators(frame, stripes, [], {family})
                 for family in sorted({s.family for s in stripes})]
        best = max(tried, key=len, default=[])
        return best if len(best) >= frame.config.free_ends.min_without_back_line else []
    # One family per lean of an angled lot's rows.
    return _free_separators(frame, stripes, attachments, {a.separator.family for a in attachments})


def _free_separators(frame: FrameContext, stripes: list[Stripe], attachments: list[Attachment], families: set[int]
                     ) -> list[tuple[Attachment, tuple[int, ...]]]:
    """free_separators among the stripes of `families`."""
    g, c = frame.config.geometry, frame.config.free_ends
    used = {id(a.separator) for a in attachments}
    width = frame.px(g.width_m)
    lattice = frame.px(frame.config.size_tolerance_m)
    min_separator = frame.px(max(frame.config.separators.min_separator_m,
                                 c.min_length_segments * frame.config.lines.min_segment_m))
    out_px = frame.view_clearance_px
    candidates: list[Attachment] = []
    for s in stripes:
        if s.family not in families or id(s) in used or s.t1 - s.t0 < min_separator:
            continue
        if any(_beside(s, a.separator, c.beside_spot_widths * width) for a in attachments):
            continue  # a car's edge along a separator found with its back line
        free_ends = []
        for t_end, sign in ((s.t1, 1.0), (s.t0, -1.0)):
            # Faint paint carries the line on a little (no further: an end that wanders
            # over asphalt could land on any row's line).
            t_found = line_end(frame, s, t_end, sign, t_end + sign * frame.px(c.end_reach_m), frame.px(c.end_max_gap_m))
            end = s.at(t_found)
            if not frame.usable_at((end + out_px * sign * s.d)[None, :])[0]:
                continue  # the view stops there, not the paint
            if not _on_asphalt(frame, s, end, sign):
                continue  # a light line on a car's body (its windscreen's edge, a trim)
            toward_back = -sign * s.d
            free_ends.append(Attachment(s, None, None, 0.0, False, float(t_found), toward_back))
        candidates += free_ends
    if not candidates:
        return []
    known = [a for a in attachments if a.entrance_t is not None]
    ends = {id(a): entrance_point(frame, a) for a in candidates + known}
    consistency = frame.entrance_consistency_px
    parallel_cos = math.cos(math.radians(c.parallel_max_angle_deg))
    accepted = []
    for a in candidates:
        toward = a.toward_back
        across = np.array([-toward[1], toward[0]])
        here = ends[id(a)]
        partners = []  # (spot widths along the row, end point)
        for b in candidates + known:
            if b is a or b.separator is a.separator or b.toward_back @ toward < parallel_cos:
                continue
            along = float((ends[id(b)] - here) @ across)
            k = round(along / width)
            if k != 0 and abs(along - k * width) <= lattice:
                partners.append((k, ends[id(b)]))
        if not _on_entrance_line(frame, here, toward, partners, consistency):
            continue
        steps = [k for k, _ in partners]
        sides = []
        for side in (-1, 1):
            # Where the neighbour's entrance would be: seen, and no separator found there, is
            # the end of the row.
            probe = np.array([[0.0], [frame.px(c.neighbour_probe_m)]]) * toward[None, :]
            neighbour = here + side * width * across + probe
            if side in steps or not frame.usable_at(neighbour).all():
                sides.append(side)
        if sides:
            accepted.append((a, tuple(sides)))
    return accepted


def _beside(a: Stripe, b: Stripe, distance_px: float) -> bool:
    """Whether two stripes of one direction run side by side closer than `distance_px`."""
    mid = a.at(0.5 * (a.t0 + a.t1))
    normal = np.array([-b.d[1], b.d[0]])
    if abs(float((mid - b.centre_p) @ normal)) >= distance_px:
        return False
    lo, hi = sorted((b.t_of(a.at(a.t0)), b.t_of(a.at(a.t1))))
    return min(hi, b.t1) - max(lo, b.t0) > 0


def _on_entrance_line(frame: FrameContext, end: np.ndarray, toward: np.ndarray, partners, consistency_px: float
                      ) -> bool:
    """Whether a separator's free end lies on the row's entrance line: within
    `consistency_px` of the line through two other separators' ends (perspective
    keeps it straight in the image), or, beside a single neighbour one spot width over,
    at its depth (a pixel of perspective allowed)."""
    across_sin = math.sin(math.radians(frame.config.rows.entrance_line_max_angle_deg))
    for i, (k_i, p_i) in enumerate(partners):
        for k_j, p_j in partners[i + 1:]:
            if k_i == k_j:
                continue
            d = (p_j - p_i) / np.linalg.norm(p_j - p_i)
            if abs(float(d @ toward)) > across_sin:
                continue
            if abs(float((end - p_i) @ np.array([-d[1], d[0]]))) <= consistency_px:
                return True
    extra_px = frame.config.free_ends.single_neighbour_extra_px
    return any(abs(k) == 1 and abs(float((p - end) @ toward)) <= consistency_px + extra_px for k, p in partners)


def _on_asphalt(frame: FrameContext, stripe: Stripe, end: np.ndarray, sign: float) -> bool:
    """Whether a line ending at `end` (running on along sign * stripe.d) is paint on
    asphalt: the ground (the frame's asphalt gray level) lies beyond its end, into the aisle, and
    along at least one of its sides; a light line on a parked car's body has the car
    round it."""
    c = frame.config.free_ends
    asphalt, tolerance = frame.asphalt_gray, c.asphalt_tolerance_gray
    if not np.isfinite(asphalt):
        return False
    t = frame.beyond_end_px()
    beyond = end[None, :] + sign * t[:, None] * stripe.d[None, :]
    usable = frame.usable_at(beyond)
    if usable.sum() < c.min_seen_fraction * len(t) or \
            abs(float(np.median(frame.smooth_at(beyond[usable]))) - asphalt) > tolerance:
        return False
    normal = np.array([-stripe.d[1], stripe.d[0]])
    along = np.linspace(stripe.t0, stripe.t1, max(c.min_side_samples, int((stripe.t1 - stripe.t0) / c.side_spacing_px)))
    base = stripe.centre_p[None, :] + along[:, None] * stripe.d[None, :]
    off = 0.5 * stripe.width_px + max(c.aside_min_px, frame.px(c.aside_m))
    sides = [base + side * off * normal[None, :] for side in (-1.0, 1.0)]
    usable = [frame.usable_at(points) for points in sides]
    if min(u.mean() for u in usable) < c.min_seen_fraction:
        return False  # along the border of the view: no telling what it is
    return any(np.mean(np.abs(frame.smooth_at(points[u]) - asphalt) <= tolerance) >= c.asphalt_side_fraction
               for points, u in zip(sides, usable))
