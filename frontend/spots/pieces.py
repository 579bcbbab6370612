"""Entrance pieces: the last piece of a separator a parked car otherwise hides.

On the row's entrance line (through two or more separators' own ends), paint
a line wide ending there with asphalt beyond, in line with a separator whose
entrance is not seen, or at a lattice place with nothing at the back line (a
separator of its own is added for it), gives that separator's entrance
corners where the piece ends (`Attachment.entrance_stub`).
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Attachment, Edge, Stripe, intersect, line_through
from skygraph.frontend.spots.profiles import piece_end, root_at
from skygraph.frontend.spots.rows import entrance_point


def add_entrance_pieces(frame: FrameContext, group: list[Attachment], added: list[Attachment], empty,
                        paint: float) -> None:
    """Entrance corners of a row's separators whose paint a parked car hides but for
    the last piece: on the row's entrance line (through two or more separators' own
    ends), paint a line wide ending there on asphalt, in line with the separator (a
    separator found, or a lattice place in `empty`: (inner-edge point, direction
    from the back line, search half-width px, nearest separator); a separator of its
    own is added for each of those)."""
    c = frame.config.pieces
    with_end = [a for a in group if a.entrance_t is not None]
    if len(with_end) < 2:
        return
    toward = with_end[0].toward_back
    across = np.array([-toward[1], toward[0]])
    line = line_through(np.array([entrance_point(frame, a) for a in with_end]), across)[:2]
    if abs(float(line[1] @ toward)) > math.sin(math.radians(frame.config.rows.entrance_line_max_angle_deg)):
        return
    width = frame.spot_spacing_px(group[0].separator.family, group[0].back.family)
    for a in group + added:
        if any(abs(b.position - a.position) < c.same_place_spot_widths * width
               and (b.entrance_t is not None or b.entrance_line is not None) for b in group):
            continue  # this place's entrance is seen already (a separator's own piece by it)
        if a.entrance_t is None and a.entrance_line is None:
            w = a.separator.d if a.separator.d @ a.toward_back > 0 else -a.separator.d
            search = max(c.own_search_min_px, c.own_search_line_widths * frame.line_width_px)
            a.entrance_stub = _entrance_piece(frame, a.separator.centre_p, w, line, search, paint)
    for q, u, search, near in empty:
        corners = _entrance_piece(frame, q, -u, line, search, paint)
        if corners is None:
            continue
        # The piece's edges end at its corners (only its end is measured: no length).
        edges = [Edge(corner, u.copy(), o, 0.0, 0.0, 1.0, 0.0, near.separator.family, True) for o, corner in corners]
        stripe = Stripe(edges[0], edges[1], 0.5 * (edges[0].p + edges[1].p), u.copy(), 0.0, 0.0,
                         float(np.linalg.norm(edges[1].p - edges[0].p)), near.separator.family)
        cross = intersect(stripe.centre_p, u, near.inner.p, near.inner.d)
        added.append(Attachment(stripe, near.back, near.inner, float(near.back.t_of(cross)), False, None,
                                 near.toward_back.copy(), entrance_stub=corners))


def _entrance_piece(frame: FrameContext, p: np.ndarray, w: np.ndarray, line, search_px: float, paint: float):
    """The entrance corners ((outward normal, corner) per edge) of paint a line wide
    along the line through `p` in direction `w` (towards the back line), ending on
    the entrance `line` (point, direction) with asphalt beyond; None if none does."""
    e = intersect(p, w, line[0], line[1])
    if e is None or not frame.usable_at(e[None, :])[0]:
        return None
    v = np.array([-w[1], w[0]])
    stub = root_at(frame, e, w, paint, search_px, one_sided=True)
    if stub is None:
        return None
    lo, hi, length = stub
    centre = e + 0.5 * (lo + hi) * v
    t_end = piece_end(frame, centre, w, v, hi - lo, length, paint)
    c = frame.config.pieces
    if t_end is None or abs(t_end) > frame.entrance_consistency_px + c.end_extra_px:
        return None
    beyond = frame.beyond_end_px()
    past = centre[None, :] + (t_end - beyond)[:, None] * w[None, :]
    if not frame.usable_at(past).all() or \
            abs(float(np.median(frame.smooth_at(past))) - frame.asphalt_gray) > c.asphalt_tolerance_gray:
        return None  # the paint runs on, or a car stands there: not the line's end
    return (-v, e + lo * v + t_end * w), (v, e + hi * v + t_end * w)
