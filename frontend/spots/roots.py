"""Roots: separators a parked car hides but for their paint leaving the back line.

Per back line: a separator that stops short of it (up to the junction gap
plus `roots.junction_gap_extra_spot_widths`, the car over the gap) meets it
when its own root is seen there; and at each place of the row's lattice of
spot widths (fitted to the separators seen at the back line, up to
`roots.places_past_ends` places past its seen ends) where none was found, a
root within `roots.lattice_search_m` of the place is a separator of its own
(its back corners). The places with nothing at the back line go on to the
entrance pieces (skygraph.frontend.spots.pieces). A root is paint a line wide
leaving the back line's inner edge in the separators' direction
(profiles.root_at); beside a car one edge seen where the lattice puts it is
enough, the other a line width over. Only with `refine`.
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Attachment, Edge, Stripe, intersect
from skygraph.frontend.spots.pieces import add_entrance_pieces
from skygraph.frontend.spots.profiles import line_paint, root_at


def add_roots(frame: FrameContext, attachments: list[Attachment]) -> list[Attachment]:
    """`attachments` (those found short of their back line marked `back_reached`
    where their root is seen) and a separator for each root or entrance piece found
    at an empty place of a row's lattice (see the module docstring)."""
    c = frame.config.roots
    line_px = frame.line_width_px
    if not frame.config.refine or not attachments or not np.isfinite(frame.asphalt_gray):
        return attachments
    by_back: dict[int, list[Attachment]] = {}
    for a in attachments:
        by_back.setdefault(id(a.back), []).append(a)
    out = list(attachments)
    for group in by_back.values():
        back = group[0].back
        width = frame.spot_spacing_px(group[0].separator.family, back.family)
        paint = line_paint(frame, back)
        for a in group:
            if a.back_reached:
                continue
            q = intersect(a.separator.centre_p, a.separator.d, a.inner.p, a.inner.d)
            if q is None or not frame.usable_at(q[None, :])[0]:
                continue
            u = a.separator.d if a.separator.d @ a.toward_back < 0 else -a.separator.d
            gap = min(a.inner.offset(e) for e in a.separator.ends())
            reach = frame.px(frame.config.separators.junction_gap_m) + c.junction_gap_extra_spot_widths * width
            if gap <= reach and root_at(frame, q, u, paint, max(c.own_search_min_px, c.own_search_line_widths * line_px)
                                        ) is not None:
                a.back_reached = True
        reached = [a for a in group if a.back_reached]
        added: list[Attachment] = []
        empty: list = []  # lattice places with nothing found at the back line
        if not reached:
            continue
        # The lattice from the separators seen at the back line (a piece seen only near
        # its entrance, extended to the back line, may miss its place by pixels).
        reached_at = np.array(sorted(a.position for a in reached))
        positions = reached_at if len(set(np.round((reached_at - reached_at[0]) / width).tolist())) >= 2 \
            else np.array(sorted(a.position for a in group))
        steps = np.round((positions - positions[0]) / width)
        spacing = float(np.polyfit(steps, positions, 1)[0]) if len(set(steps.tolist())) >= 2 else width
        phase = float(np.median(positions - steps * spacing))
        search = max(c.lattice_search_min_px, frame.px(c.lattice_search_m))
        # Places up to four spot widths past the back line's seen ends too: a car may
        # hide the back line there and leave a separator's entrance piece in view.
        first = math.floor((back.t0 - phase) / spacing) - c.places_past_ends
        last = math.ceil((back.t1 - phase) / spacing) + c.places_past_ends
        places = range(int(first), int(last) + 1)
        for k in places if c.min_spacing_spot_widths * width <= spacing <= c.max_spacing_spot_widths * width else ():
            place = phase + k * spacing
            if np.min(np.abs(reached_at - place)) < c.same_place_spacings * spacing:
                continue
            # A separator seen only away from the back line may stand here; its root is still looked for.
            unreached_here = any(abs(a.position - place) < c.same_place_spacings * spacing for a in group)
            near = min(reached, key=lambda a: abs(a.position - place))
            inner = near.inner
            q = inner.at(inner.t_of(back.at(place)))
            u = near.separator.d if near.separator.d @ near.toward_back < 0 else -near.separator.d
            if not (back.t0 + line_px <= place <= back.t1 - line_px and frame.usable_at(q[None, :])[0]):
                if not unreached_here:
                    empty.append((q, u, search, near))
                continue
            root = root_at(frame, q, u, paint, search, one_sided=True)
            if root is None:
                if not unreached_here:
                    empty.append((q, u, search, near))
                continue
            lo, hi, length = root
            v = np.array([-u[1], u[0]])
            edges = [Edge(q + off * v, u.copy(), side * v, 0.0, length, length, 0.0, near.separator.family, True)
                     for off, side in ((lo, -1.0), (hi, 1.0))]
            centre = q + 0.5 * (lo + hi) * v
            stripe = Stripe(edges[0], edges[1], centre, u.copy(), 0.0, length, hi - lo, near.separator.family)
            cross = intersect(centre, u, inner.p, inner.d)
            added.append(Attachment(stripe, back, inner, float(back.t_of(cross)), True, None, near.toward_back.copy()))
        add_entrance_pieces(frame, group, added, empty, paint)
        out += added
    return out
