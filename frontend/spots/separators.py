"""Separators at back lines: the rectangle filter, in metres.

A separator is a stripe that ends on a perpendicular stripe's inner edge, its
back line (up to `separators.junction_gap_m` short of it: a worn or faint last
piece), or whose free end lies one spot depth from it (within
`entrance_tolerance_m`; faint paint followed on up to
`separators.end_search_m`). A stripe joined on past its entrance (a stain's or
a shadow's edge in line with the paint) is one where its paint ends at the
entrance with asphalt beyond. Each keeps the back line it meets nearest; a
row of separators between two lines (closed boxes: a line across the entrance
too) keeps the one with less of the aisle's asphalt past it;
pieces of one back line found apart (a parked car over it) become one line.

A spot's rectangle is built from the joined lines and tested by its size in
metres: closed contours of the thresholded image would break at a spot's
open entrance and at every break in worn paint.
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.entrance_lines import aisle_share
from skygraph.frontend.spots.geometry import Attachment, Stripe, intersect
from skygraph.frontend.spots.profiles import line_end


def attach_separators(frame: FrameContext, stripes: list[Stripe]) -> list[Attachment]:
    """Separators: stripes that meet a perpendicular back line's inner edge, or end one
    spot depth from it; at most one per spot width along a back line, and only on
    back lines that carry two of them (or one seen from end to end)."""
    asphalt = frame.asphalt_gray
    g, c = frame.config.geometry, frame.config.separators
    depth = frame.px(g.inner_depth_m)
    entrance_tol = frame.px(frame.config.entrance_tolerance_m)
    junction_gap = frame.px(c.junction_gap_m) + c.junction_gap_extra_px
    reach_tol = frame.px(c.back_reach_spot_widths * g.width_m)
    search = frame.px(c.end_search_m)
    max_gap = frame.px(frame.config.lines.max_gap_m)
    margin = c.end_search_margin_px
    found = []
    min_separator = frame.px(c.min_separator_m)
    for s in stripes:
        if s.t1 - s.t0 < min_separator:
            continue
        candidates: list[tuple[float, Attachment]] = []
        middle = s.at((s.t0 + s.t1) / 2)
        for b in stripes:
            if b.family == s.family:
                continue
            # The back line's edge facing the separator's body.
            inner = b.a if b.a.offset(middle) > 0 else b.b
            if inner.offset(middle) <= 0:
                continue
            cross = intersect(s.centre_p, s.d, inner.p, inner.d)
            if cross is None:
                continue
            position = b.t_of(cross)
            if not (b.t0 - reach_tol <= position <= b.t1 + reach_tol):
                continue
            ends = [s.at(s.t0), s.at(s.t1)]
            offsets = [inner.offset(e) for e in ends]
            near, far = (0, 1) if offsets[0] < offsets[1] else (1, 0)
            d_near, d_far = offsets[near], offsets[far]
            if d_near < -junction_gap - s.width_px:
                continue
            sign = 1.0 if far == 1 else -1.0
            overlong = None
            if d_far > depth + entrance_tol:
                if d_near > junction_gap:
                    continue  # not from the back line to the entrance: another row's line
                # Joined on past the entrance (a stain's or a shadow's edge in line with the
                # paint's): it is a separator if its paint ends where the entrance belongs.
                t_near = s.t0 if near == 0 else s.t1
                overlong_px = frame.px(c.overlong_search_m)
                t_inside = t_near + sign * (depth - overlong_px - d_near)
                t_found = line_end(frame, s, t_inside, sign, t_inside + sign * (overlong_px + entrance_tol + margin),
                                   max_gap)
                if abs(inner.offset(s.at(t_found)) - depth) > entrance_tol:
                    continue
                # Nothing light past that end (a parked car's body along the line is).
                t_past = t_found + sign * frame.beyond_end_px()
                past = s.centre_p[None, :] + t_past[:, None] * s.d[None, :]
                if not np.isfinite(asphalt) or \
                        float(np.median(frame.smooth_at(past))) > asphalt + c.overlong_past_above_asphalt_gray:
                    continue
                overlong = t_found
            back_reached = d_near <= junction_gap and bool(frame.usable_at(cross[None, :])[0])
            entrance_t = None
            if overlong is not None:
                entrance_t = overlong
            elif d_far >= depth - search:
                # Faint or broken paint may carry the line on to where its end belongs.
                t_far = s.t1 if far == 1 else s.t0
                t_found = line_end(frame, s, t_far, sign, t_far + sign * (depth - d_far + entrance_tol + margin),
                                   max_gap)
                end = s.at(t_found)
                beyond = end + frame.view_clearance_px * sign * s.d
                # An end where the view stops (image border, the car) is no entrance.
                if abs(inner.offset(end) - depth) <= entrance_tol and frame.usable_at(beyond[None, :])[0]:
                    entrance_t = t_found
            if not (back_reached or entrance_t is not None):
                continue
            candidates.append((abs(d_near), Attachment(s, b, inner, float(position), bool(back_reached), entrance_t,
                                                       -inner.o)))
        if candidates:
            found.append(_both_ends(candidates))
    return _merge_back_lines(frame, _choose_backs(frame, found))


def _both_ends(candidates: list[tuple[float, Attachment]]) -> tuple[Attachment, Attachment | None]:
    """The separator against the back line it meets nearest, and, where it meets a line
    at its other end too with its entrance there (a closed box), against that one."""
    nearest = min(candidates, key=lambda c: c[0])[1]
    opposite = [a for _, a in candidates if a.toward_back @ nearest.toward_back < 0 and a.entrance_t is not None]
    if nearest.entrance_t is None or not opposite:
        return nearest, None
    return nearest, min(opposite, key=lambda a: abs(a.inner.offset(a.separator.at(a.entrance_t))))


def _choose_backs(frame: FrameContext, found: list[tuple[Attachment, Attachment | None]]) -> list[Attachment]:
    """Each separator's back line: the nearest, but of lines at both ends (a closed
    box: a line across the entrance too) the one away from the aisle, for every
    separator between the same two lines alike: the way with more plain asphalt past
    the row's entrances (entrance_lines.aisle_share summed over the row)."""
    def aisle(a: Attachment) -> float:
        sign = 1.0 if a.separator.d @ a.toward_back < 0 else -1.0
        return aisle_share(frame, a.separator, a.separator.at(a.entrance_t), sign)

    rows: dict[frozenset, list[tuple[Attachment, Attachment]]] = {}
    for nearest, other in found:
        if other is not None:
            rows.setdefault(frozenset((id(nearest.back), id(other.back))), []).append((nearest, other))
    back_of_row: dict[frozenset, int] = {}
    for key, pairs in rows.items():
        score: dict[int, float] = {}
        for pair in pairs:
            for a in pair:
                score[id(a.back)] = score.get(id(a.back), 0.0) + aisle(a)
        back_of_row[key] = max(score, key=lambda k: score[k])
    out = []
    for nearest, other in found:
        if other is None:
            out.append(nearest)
            continue
        back = back_of_row[frozenset((id(nearest.back), id(other.back)))]
        out.append(nearest if id(nearest.back) == back else other)
    return out


def _merge_back_lines(frame: FrameContext, attachments: list[Attachment]) -> list[Attachment]:
    """One back line per row: stripes of it found apart (a parked car over it splits
    its edges for longer than a gap is joined) are one line if their inner edges
    are; each attachment's position is then measured along that line."""
    backs: list[Stripe] = []
    for a in attachments:
        if all(a.back is not b for b in backs):
            backs.append(a.back)
    inner_of = {id(a.back): a.inner for a in attachments}
    group = list(range(len(backs)))
    c = frame.config.separators
    tol = max(c.back_merge_offset_min_px, frame.px(c.back_merge_offset_m))
    for i, bi in enumerate(backs):
        for j in range(i + 1, len(backs)):
            ei, ej = inner_of[id(bi)], inner_of[id(backs[j])]
            if abs(ei.d @ ej.d) < math.cos(math.radians(c.back_merge_angle_deg)) or ei.o @ ej.o < 0:
                continue
            if max(abs(ei.offset(ej.at(ej.t0))), abs(ei.offset(ej.at(ej.t1)))) <= tol:
                root_i, root_j = _group_root(group, i), _group_root(group, j)
                group[max(root_i, root_j)] = min(root_i, root_j)
    merged: dict[int, Stripe] = {}
    for i, b in enumerate(backs):
        root = _group_root(group, i)
        if root == i:
            members = [backs[k] for k in range(len(backs)) if _group_root(group, k) == root]
            if len(members) == 1:
                merged[root] = b
                continue
            ts = [(m.at(t) - b.centre_p) @ b.d for m in members for t in (m.t0, m.t1)]
            merged[root] = Stripe(b.a, b.b, b.centre_p, b.d, float(min(ts)), float(max(ts)), b.width_px, b.family)
    out = []
    for a in attachments:
        back = merged[_group_root(group, backs.index(a.back))]
        if back is a.back:
            out.append(a)
            continue
        junction = a.back.at(a.position)
        out.append(Attachment(a.separator, back, a.inner, float((junction - back.centre_p) @ back.d), a.back_reached,
                               a.entrance_t, a.toward_back))
    return out


def _group_root(group: list[int], i: int) -> int:
    """The representative of member i in a union-find forest."""
    while group[i] != i:
        i = group[i]
    return i
