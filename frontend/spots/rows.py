"""A back line's row: the separators it keeps, and the row's entrance line.

`choose_row_separators` keeps the back lines of the lot's one direction (the
way most of them run); per back line, the best at each place of the row's
lattice of spot widths (a car's edge beside a line is off it, or farther from
its place), and of a double separator (two lines side by side with asphalt
between) the other line as its twin. A row's entrances lie on one straight line in the image (the
aisle's edge; perspective changes the spot depth in pixels along a row, not
the line's straightness): an end short of it is worn paint and loses its
entrance, and a separator whose paint stops up to `rows.entrance_bridge_m`
short of it has its entrance where the line crosses it. A back line that no
separator meets (a kerb, a car's edge), or whose single separator is not seen
from its entrance to the back line, is dropped.
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Attachment, intersect, line_through, robust_line
from skygraph.frontend.spots.profiles import refine_end


def _on_lattice(frame: FrameContext, group: list[Attachment], width_px: float, tolerance_px: float
                ) -> list[Attachment]:
    """A row's separators stand whole spot widths apart: of the candidates on one back
    line, the best per place on the lattice most of them share (a car's edge beside a
    line, where the line itself is seen too, loses to the line: it is off the lattice,
    or farther from its place), those off it dropped; with fewer than
    `rows.lattice_min_separators`, the best of any that stand at one place."""
    c = frame.config.rows
    ranked = sorted(group, key=_quality, reverse=True)
    if len(group) < c.lattice_min_separators:
        chosen: list[Attachment] = []
        for a in ranked:
            if all(abs(a.position - b.position) >= c.same_place_spot_widths * width_px for b in chosen):
                chosen.append(a)
        return chosen
    positions = np.array([a.position for a in group])
    best = None
    for reference in positions:
        steps = np.round((positions - reference) / width_px)
        residual = np.abs(positions - reference - steps * width_px)
        inliers = residual <= tolerance_px
        score = (len(set(steps[inliers].tolist())), int(inliers.sum()), -float(residual[inliers].sum()))
        if best is None or score > best[0]:
            best = (score, reference, inliers)
    _, reference, inliers = best
    steps = np.round((positions - reference) / width_px)
    phase = reference + float(np.median(positions[inliers] - reference - steps[inliers] * width_px))
    residual = np.abs(positions - phase - steps * width_px)
    slots: dict[int, int] = {}
    for i in np.flatnonzero(inliers):
        k = int(steps[i])
        j = slots.get(k)
        if j is None or (_quality(group[i]) // 1, -residual[i]) > (_quality(group[j]) // 1, -residual[j]):
            slots[k] = i
    return [group[i] for i in sorted(slots.values())]


def entrance_point(frame: FrameContext, a: Attachment) -> np.ndarray:
    """The separator's free end on its centre line, refined along one of its edges."""
    stripe = a.separator
    sign = 1.0 if stripe.d @ (-a.toward_back) > 0 else -1.0
    edge = stripe.a
    t_end = refine_end(frame, edge, edge.t_of(stripe.at(a.entrance_t)), edge.d @ stripe.d * sign, stripe.width_px)
    return stripe.at(stripe.t_of(edge.at(t_end)))


def _entrance_line(frame: FrameContext, chosen: list[Attachment], consistency_px: float):
    """A row's entrances lie on one straight line in the image (the aisle's edge; not
    at one depth from the back line: the view's perspective changes the spot depth in
    pixels along a row). With three or more, the line most ends lie on, and ends
    farther than `consistency_px` off it lose their entrance (worn paint, not a corner);
    the line (point, unit direction) through two or more ends, else None."""
    c = frame.config.rows
    across_sin = math.sin(math.radians(c.entrance_line_max_angle_deg))
    with_entrance = [a for a in chosen if a.entrance_t is not None]
    if len(with_entrance) < 2:
        return None
    ends = np.array([entrance_point(frame, a) for a in with_entrance])
    toward = with_entrance[0].toward_back
    across = np.array([-toward[1], toward[0]])
    inliers = np.ones(len(ends), dtype=bool)
    if len(ends) >= 3:
        best = None
        for i in range(len(ends)):
            for j in range(i + 1, len(ends)):
                d = ends[j] - ends[i]
                d = d / np.linalg.norm(d)
                o = np.array([-d[1], d[0]])
                if abs(float(d @ toward)) > across_sin:
                    continue
                o = o if o @ toward > 0 else -o
                signed = (ends - ends[i]) @ o  # > 0: short of the line, towards the back
                residual = np.abs(signed)
                inlier = residual <= consistency_px
                # Wear only shortens a line: a line with ends beyond it is the wrong one.
                score = (int(np.sum(inlier)), -int(np.sum(~inlier & (signed < 0))),
                         -float(np.sum(np.minimum(residual, consistency_px))))
                if best is None or score > best[0]:
                    best = (score, inlier)
        if best is None:
            return None
        inliers = best[1]
    else:
        # Two ends a row apart differ in depth by a pixel or so of perspective; more, and
        # the shorter is worn (wear only ever shortens a line).
        depths = np.array([a.inner.offset(e) for a, e in zip(with_entrance, ends)])
        if abs(depths[0] - depths[1]) > consistency_px:
            inliers = depths > depths.min()
    for a, keep in zip(with_entrance, inliers):
        if not keep:
            a.entrance_t = None
    if inliers.sum() < 2:
        return None
    p, d, _ = robust_line(ends, inliers, across, frame.config.line_fit) if inliers.sum() >= c.robust_fit_min_ends \
        else line_through(ends[inliers], across)
    # The aisle's edge runs across the separators.
    if abs(float(d @ with_entrance[0].toward_back)) > across_sin:
        return None
    return p, d


def _bridge_entrances(frame: FrameContext, chosen: list[Attachment], line, reach_px: float) -> None:
    """Separators whose paint stops short of the row's entrance line (worn through at
    the end, up to `reach_px`): their entrance is where the line crosses them, when
    that point is in view."""
    c = frame.config.rows
    p, d = line
    for a in chosen:
        if a.entrance_t is not None:
            continue
        stripe = a.separator
        cross = intersect(stripe.centre_p, stripe.d, p, d)
        if cross is None:
            continue
        ends = [stripe.at(stripe.t0), stripe.at(stripe.t1)]
        far = min(ends, key=lambda e: float((e - cross) @ a.toward_back))  # the end nearer the entrance
        short = float((far - cross) @ a.toward_back)
        if not (-c.bridge_overshoot_px <= short <= reach_px):
            continue
        beyond = cross - max(c.bridge_view_min_px, c.bridge_view_line_widths * stripe.width_px) * a.toward_back
        if frame.usable_at(np.array([cross, beyond])).all():
            a.entrance_line = line


def _find_twins(frame: FrameContext, chosen: list[Attachment], group: list[Attachment]) -> None:
    """Double separators: each chosen separator's twin, a line seen at its back line or
    its entrance beside it at its place (see RowConfig.twin_max_spacing_m), with plain
    asphalt between them; a car's edge along a line is not paint on asphalt on both
    sides (assemble.py lets go of twins no other pair of the row agrees with)."""
    c = frame.config.rows
    asphalt = frame.asphalt_gray
    if not np.isfinite(asphalt):
        return
    taken = {id(a) for a in chosen}
    for a in chosen:
        best = None
        for b in group:
            if id(b) in taken or _quality(b) // 1 < 2:
                continue
            spacing = abs(b.position - a.position)
            if not (1.5 * max(a.separator.width_px, b.separator.width_px) < spacing <= frame.px(c.twin_max_spacing_m)):
                continue
            if abs(a.separator.width_px - b.separator.width_px) > c.twin_width_tolerance_px:
                continue
            lo, hi = max(a.separator.t0, a.separator.t_of(b.separator.at(b.separator.t0))), \
                min(a.separator.t1, a.separator.t_of(b.separator.at(b.separator.t1)))
            lo, hi = min(lo, hi), max(lo, hi)
            t = np.linspace(lo, hi, max(2, int(hi - lo)))
            normal = np.array([-a.separator.d[1], a.separator.d[0]])
            between = 0.5 * (b.separator.centre_p - a.separator.centre_p) @ normal
            points = a.separator.centre_p[None, :] + t[:, None] * a.separator.d[None, :] + between * normal[None, :]
            usable = frame.usable_at(points)
            if usable.mean() < 0.5 or \
                    abs(float(np.median(frame.smooth_at(points[usable]))) - asphalt) > c.twin_asphalt_tolerance_gray:
                continue
            if best is None or spacing < best[0]:
                best = (spacing, b)
        if best is not None:
            a.twin = best[1]
            taken.add(id(best[1]))


def _quality(a: Attachment) -> float:
    """A separator's rank: 2 for being seen at its back line, 2 for its entrance, and its
    length in 10,000ths of a pixel to break ties (under 1 in any image: `// 1` drops it)."""
    return 2.0 * a.back_reached + 2.0 * (a.entrance_t is not None) + (a.separator.t1 - a.separator.t0) * 1e-4


def choose_row_separators(frame: FrameContext, attachments: list[Attachment]) -> list[Attachment]:
    """Separators on back lines of the lot's one direction; per back line, the best of
    any that stand closer than `rows.same_place_spot_widths` (a car's edge beside a
    line), those on the row's lattice of spot spacings; back lines with a single
    separator only when it is seen from its entrance to the back line."""
    consistency_px = frame.entrance_consistency_px
    lattice_px = frame.px(frame.config.size_tolerance_m)
    bridge_px = frame.px(frame.config.rows.entrance_bridge_m)
    kept = []
    # Every back line runs one way, its separators across it (one way per lean in an
    # angled lot): the way most back lines run wins (a back line's piece cut off by
    # the border or a car can pass for a separator ending on one). Ties go to the
    # later family.
    if not attachments:
        return []
    votes = np.bincount([a.back.family for a in attachments])
    family = len(votes) - 1 - int(np.argmax(votes[::-1]))
    by_back: dict[int, list[Attachment]] = {}
    for a in attachments:
        if a.back.family == family:
            by_back.setdefault(id(a.back), []).append(a)
    for group in by_back.values():
        width_px = frame.spot_spacing_px(group[0].separator.family, family)
        chosen = _on_lattice(frame, group, width_px, lattice_px)
        _find_twins(frame, chosen, group)
        # A row's entrances lie on one line (the aisle's edge); an end short of it is
        # worn paint, not a corner, and the corner is where the line crosses the separator.
        line = _entrance_line(frame, chosen, consistency_px)
        if line is not None:
            _bridge_entrances(frame, chosen, line, bridge_px)
        if len(chosen) == 1 and not (chosen[0].back_reached and chosen[0].entrance_t is not None):
            continue
        if not any(a.back_reached for a in chosen):
            continue  # no separator meets it: a kerb, or a car's edge, not a back line
        kept += chosen
    return kept
