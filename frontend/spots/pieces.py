"""Entrance pieces: the last piece of a separator a parked car otherwise hides."""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.preprocess import Preprocessed
from skygraph.frontend.spots.config import SpotDetectorConfig
from skygraph.frontend.spots.geometry import Attachment, Edge, Stripe, intersect, line_through
from skygraph.frontend.spots.context import sample, usable_at
from skygraph.frontend.spots.profiles import piece_end, root_at
from skygraph.frontend.spots.rows import entrance_point


def add_entrance_pieces(ground: Preprocessed, group: list[Attachment], added: list[Attachment], empty,
                    config: SpotDetectorConfig, px: float, line_px: float, paint: float, asphalt: float) -> None:
    """Entrance corners of a row's separators whose paint a parked car hides but for
    the last piece: on the row's entrance line (through two or more separators' own
    ends), paint a line wide ending there on asphalt, in line with the separator (a
    separator found, or a lattice place in `empty`: (inner-edge point, direction
    from the back line, search half-width px, nearest separator); a separator of its
    own is added for each of those)."""
    with_end = [a for a in group if a.entrance_t is not None]
    if len(with_end) < 2:
        return
    toward = with_end[0].toward_back
    across = np.array([-toward[1], toward[0]])
    line = line_through(np.array([entrance_point(ground, a) for a in with_end]), across)[:2]
    if abs(float(line[1] @ toward)) > math.sin(math.radians(5.0)):
        return
    width = config.geometry.width_m * px
    for a in group + added:
        if any(abs(b.position - a.position) < 0.5 * width and (b.entrance_t is not None or b.entrance_line is not None)
               for b in group):
            continue  # this place's entrance is seen already (a separator's own piece by it)
        if a.entrance_t is None and a.entrance_line is None:
            w = a.separator.d if a.separator.d @ a.toward_back > 0 else -a.separator.d
            a.entrance_stub = _entrance_piece(ground, a.separator.centre_p, w, line, max(2.0, 0.5 * line_px),
                                             config, px, line_px, paint, asphalt)
    for q, u, search, near in empty:
        corners = _entrance_piece(ground, q, -u, line, search, config, px, line_px, paint, asphalt)
        if corners is None:
            continue
        # The piece's edges end at its corners (only its end is measured: no length).
        edges = [Edge(c, u.copy(), o, 0.0, 0.0, 1.0, 0.0, near.separator.family, True) for o, c in corners]
        stripe = Stripe(edges[0], edges[1], 0.5 * (edges[0].p + edges[1].p), u.copy(), 0.0, 0.0,
                         float(np.linalg.norm(edges[1].p - edges[0].p)), near.separator.family)
        cross = intersect(stripe.centre_p, u, near.inner.p, near.inner.d)
        added.append(Attachment(stripe, near.back, near.inner, float(near.back.t_of(cross)), False, None,
                                 near.toward_back.copy(), entrance_stub=corners))


def _entrance_piece(ground: Preprocessed, p: np.ndarray, w: np.ndarray, line, search_px: float,
                   config: SpotDetectorConfig, px: float, line_px: float, paint: float, asphalt: float):
    """The entrance corners ((outward normal, corner) per edge) of paint a line wide
    along the line through `p` in direction `w` (towards the back line), ending on
    the entrance `line` (point, direction) with asphalt beyond; None if none does."""
    e = intersect(p, w, line[0], line[1])
    if e is None or not usable_at(ground, e[None, :])[0]:
        return None
    v = np.array([-w[1], w[0]])
    stub = root_at(ground, e, w, paint, line_px, search_px, asphalt, one_sided=True)
    if stub is None:
        return None
    lo, hi, length = stub
    centre = e + 0.5 * (lo + hi) * v
    t_end = piece_end(ground, centre, w, v, hi - lo, length, paint, asphalt)
    if t_end is None or abs(t_end) > max(1.5, config.entrance_consistency_m * px) + 1.0:
        return None
    beyond = np.arange(max(3.0, 0.1 * px), 0.5 * px, 1.0)
    past = centre[None, :] + (t_end - beyond)[:, None] * w[None, :]
    if not usable_at(ground, past).all() or abs(float(np.median(sample(ground.smooth, past))) - asphalt) > 20.0:
        return None  # the paint runs on, or a car stands there: not the line's end
    return (-v, e + lo * v + t_end * w), (v, e + hi * v + t_end * w)
