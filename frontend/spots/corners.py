"""A spot's inner corners, sub-pixel, from its separators and back line.

A back corner is where a separator's inner edge meets the back line's inner
edge (both fitted sub-pixel a margin away from the corner, where neither
line's paint blurs the other's); an entrance corner is where the separator's
inner edge ends (the end refined along the edge seen), where it crosses the
row's entrance line (paint worn short of it), or where its last piece ends. A
corner is reported only where its lines are seen up to it: at the image
border, under the car or past a worn end it is left out, and the spot keeps
its other corners. The outline holds all four, those not seen completed from
the nominal inner size (for tracking).

Corner numbering (skygraph.frontend.types.SpotObservation): 0 entrance-left,
1 entrance-right, 2 back-right, 3 back-left, as a driver entering the spot
sees them. The working image is a nadir view whose (u, v) pixels show the
ground mirrored (v runs down), so the driver's left of an image direction
(du, dv) is (dv, -du).
"""

from __future__ import annotations

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.detections import DetectedSpot
from skygraph.frontend.spots.entrance_lines import inner_edge
from skygraph.frontend.spots.geometry import Attachment, Edge, Stripe, intersect
from skygraph.frontend.spots.profiles import refine_end
from skygraph.frontend.spots.subpixel import EdgeFits


def _facing_edge(stripe: Stripe, toward: np.ndarray) -> Edge:
    """The stripe's edge whose asphalt side faces `toward` (a separator's inner edge, facing its spot)."""
    return stripe.a if stripe.a.o @ toward > 0 else stripe.b


def spot_from_separators(frame: FrameContext, members, back_d: np.ndarray, refined: EdgeFits) -> DetectedSpot | None:
    """One spot's corners from its separators (each with the side of it the spot lies on)."""
    g = frame.config.geometry
    first = members[0][0]
    toward_back = first.toward_back
    left = np.array([toward_back[1], -toward_back[0]])  # the driver's left (see the module docstring)
    corners: dict[int, np.ndarray] = {}
    for attachment, side in members:
        spot_side = side * back_d
        coarse = _facing_edge(attachment.separator, spot_side)
        is_right = spot_side @ left > 0  # the spot is left of this separator: it is the spot's right side
        entrance_index, back_index = (1, 2) if is_right else (0, 3)
        if attachment.back_reached:
            corner = _back_corner(frame, coarse, attachment, refined)
            if corner is not None and frame.usable_at((corner + frame.px(0.5 * g.line_width_m) * toward_back)[None])[0]:
                corners[back_index] = corner
        end = None
        if attachment.entrance_t is not None and attachment.across is not None:
            end = _closed_entrance(frame, coarse, attachment, refined)
        elif attachment.entrance_t is not None:
            end = _entrance(frame, coarse, attachment, refined)
        elif attachment.entrance_line is not None:
            end = _bridged_entrance(frame, coarse, attachment, refined)
        elif attachment.entrance_stub is not None:
            end = next(p for o, p in attachment.entrance_stub if o @ spot_side > 0)
        if end is not None:
            corners[entrance_index] = end
    if not corners:
        return None
    index = tuple(sorted(corners))
    observed = np.array([corners[i] for i in index])
    # Along the separators, into the spot, and their lean's sine (an angled row's spot is a parallelogram).
    into = frame.into_spot(first.separator.d, toward_back)
    lean = 1.0 if first.back is None else frame.lean_sin(first.separator.family, first.back.family)
    outline = _complete(frame, corners, left, into, lean)
    return DetectedSpot(index, observed, outline, len(members))


def _back_corner(frame: FrameContext, edge: Edge, attachment: Attachment, fits: EdgeFits) -> np.ndarray | None:
    """Where the separator's inner edge meets the back line's inner edge, both fitted
    to sub-pixel (an edge under a parked car's body from its line's other edge, one
    line width over); None where neither edge of a line is seen."""
    # Along the separator, out of the spot: its inner edge is fitted from the corner on that way.
    return _edges_meet(frame, edge, attachment.separator, attachment.back, attachment.inner,
                       -attachment.toward_back, fits)


def _closed_entrance(frame: FrameContext, edge: Edge, attachment: Attachment, fits: EdgeFits) -> np.ndarray | None:
    """Where the separator's inner edge meets the inner edge of the line across the
    spot's entrance (skygraph.frontend.spots.entrance_lines); None where the view stops
    at that line or either edge is not seen."""
    line = attachment.across
    corner = _edges_meet(frame, edge, attachment.separator, line, inner_edge(line, attachment.toward_back),
                         attachment.toward_back, fits)
    if corner is None:
        return None
    # The line's outer edge and the ground past it in view: else the border or the car may cut the paint.
    outside = corner - (line.width_px + frame.view_clearance_px) * attachment.toward_back
    return corner if frame.usable_at(outside[None, :])[0] else None


def _edges_meet(frame: FrameContext, edge: Edge, separator: Stripe, line: Stripe, line_edge: Edge,
                along_separator: np.ndarray, fits: EdgeFits) -> np.ndarray | None:
    """Where a separator's edge `edge` meets `line_edge` of the perpendicular `line`: the
    separator's edge fitted sub-pixel from a margin off the corner on along
    `along_separator` (away from the line's paint), the line's edge either side of the
    separator (it has no edge where they meet); None where neither edge of a line is seen."""
    corner = intersect(edge.p, edge.d, line_edge.p, line_edge.d)
    if corner is None or not frame.config.refine:
        return corner
    margin = max(frame.config.corners.fit_margin_min_px,
                 frame.config.corners.fit_margin_line_widths * frame.line_width_px)
    fitted = fits.fit_or_parallel(separator, edge, [(corner + margin * along_separator, along_separator)])
    keep_off = 0.5 * separator.width_px + margin
    along = line.d
    fitted_line = fits.fit_or_parallel(line, line_edge, [(corner - keep_off * along, -along),
                                                         (corner + keep_off * along, along)])
    if fitted is None or fitted_line is None:
        return None
    return intersect(fitted.p, fitted.d, fitted_line.p, fitted_line.d)


def _complete(frame: FrameContext, corners: dict[int, np.ndarray], left, into, lean: float) -> np.ndarray:
    """All four corners: the seen ones, the others from the nominal inner size (a
    parallelogram whose sides run along the back line, `left`, and along the
    separators, `into`, leaning at |sin| `lean`)."""
    g = frame.config.geometry
    half = frame.px(0.5 * g.inner_width_m) / lean
    depth = frame.px(g.inner_depth_m) / lean
    offsets = {0: half * left, 1: -half * left, 2: -half * left + depth * into,
               3: half * left + depth * into}
    entrance_centre = np.mean([corners[i] - offsets[i] for i in corners], axis=0)
    return np.array([corners.get(i, entrance_centre + offsets[i]) for i in range(4)])


def _entrance(frame: FrameContext, edge: Edge, attachment: Attachment, fits: EdgeFits) -> np.ndarray | None:
    """The separator's inner edge at its free end, refined along the edge; None when
    the end is where the view stops (border, car) rather than where the paint does."""
    g = frame.config.geometry
    away = -attachment.toward_back  # along the separator, out of the spot
    stripe = attachment.separator
    end = stripe.at(attachment.entrance_t)
    end = edge.at(edge.t_of(end))
    if not frame.usable_at((end + away * frame.view_clearance_px)[None, :])[0]:
        return None
    if frame.config.refine:
        margin = max(frame.config.corners.fit_margin_min_px,
                 frame.config.corners.fit_margin_line_widths * frame.line_width_px)
        rays = [(end - margin * away, -away)]
        fitted = fits.fit_or_parallel(stripe, edge, rays)
        if fitted is None:
            return None
        # The end is found along the edge that was seen: this one, or its line's other edge.
        seen_fit = fitted if fitted.support_px >= 0 else fits.fit_or_parallel(
            stripe, fits.partner(stripe, edge), rays, parallel=False)
        if seen_fit is None:
            return None
        sign = 1.0 if seen_fit.d @ away > 0 else -1.0
        t_end = refine_end(frame, seen_fit, seen_fit.t_of(end), sign, stripe.width_px)
        end = fitted.at(fitted.t_of(seen_fit.at(t_end)))
    if attachment.inner is not None and \
            abs(attachment.inner.offset(end) - frame.px(g.inner_depth_m)) > frame.px(frame.config.entrance_tolerance_m):
        return None
    return end


def _bridged_entrance(frame: FrameContext, edge: Edge, attachment: Attachment, fits: EdgeFits) -> np.ndarray | None:
    """Where the separator's inner edge, fitted where its paint is seen, ends on the
    row's entrance line (square to the separator across its centre line's crossing:
    the paint's end is square to the line)."""
    away = -attachment.toward_back
    start = attachment.separator.at(attachment.separator.t0 if attachment.separator.d @ away > 0
                                    else attachment.separator.t1)
    fitted = fits.fit_or_parallel(attachment.separator, edge, [(start, away)]) if frame.config.refine else edge
    if fitted is None:
        return None
    p, d = attachment.entrance_line
    if frame.lot is None or frame.lot.square:
        return intersect(fitted.p, fitted.d, p, d)
    # The line's square end crosses the entrance line at its centre: a leaning line's
    # edges end either side of that line, level with its centre's end.
    centre = intersect(attachment.separator.centre_p, attachment.separator.d, p, d)
    return None if centre is None else fitted.at(fitted.t_of(centre))
