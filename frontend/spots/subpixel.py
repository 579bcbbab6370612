"""Sub-pixel edges: a line through the gradient peaks across an edge.

Profiles across an edge (along its outward normal) are sampled in the spans
asked for; in each, the steepest fall of the smooth image is placed to
sub-pixel by a parabola through the gradient there and at its neighbours.
Only profiles where the paint meets asphalt or is a whole line wide count (a
parked car's body over part of a line shows the car's edge there); the line
is a robust fit through their peaks. `EdgeFits` fits each edge and span once
per frame, and stands a line's other edge, one line width over, in for an
edge that is hidden.
"""

from __future__ import annotations

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Edge, Stripe, robust_line


class EdgeFits:
    """Sub-pixel fits of edges, each computed once per frame."""

    def __init__(self, frame: FrameContext):
        self.frame = frame
        self._cache: dict = {}

    def fit(self, edge: Edge, spans) -> Edge | None:
        """`edge` fitted sub-pixel from its profiles in `spans` ((t_from, t_to) pairs); None where it is hidden."""
        if edge.refined:
            return edge  # measured sub-pixel already (a separator's root)
        key = (id(edge), tuple((round(a, 1), round(b, 1)) for a, b in spans))
        if key not in self._cache:
            self._cache[key] = _refine_edge(self.frame, edge, spans)
        return self._cache[key]

    @staticmethod
    def partner(stripe: Stripe, edge: Edge) -> Edge:
        """The stripe's other edge."""
        return stripe.b if edge is stripe.a else stripe.a

    def fit_or_parallel(self, stripe: Stripe, edge: Edge, rays, parallel: bool = True) -> Edge | None:
        """`edge` of `stripe` fitted along `rays` ((start point, unit image direction)
        pairs: from the point on, that way); where that fails and `parallel`, its
        partner edge fitted along the same rays and moved one line width over
        (support_px < 0 marks it)."""
        fitted = self.fit(edge, _spans_of(edge, rays))
        if fitted is not None or not parallel:
            return fitted
        other = self.partner(stripe, edge)
        if other.support_px <= 0:
            return None
        fitted = self.fit(other, _spans_of(other, rays))
        if fitted is None:
            return None
        o = -fitted.o
        return Edge(fitted.p + self.frame.line_width_px * o, fitted.d, o, fitted.t0, fitted.t1, -1.0, fitted.contrast,
                     fitted.family, True)


def _spans_of(edge: Edge, rays) -> list[tuple[float, float]]:
    """(t_from, t_to) along `edge` of each (start point, direction) ray."""
    spans = []
    for start, toward in rays:
        t0 = edge.t_of(start)
        # To the edge's end that way (fit clips every span to the edge).
        spans.append(tuple(sorted((t0, t0 + (1e6 if edge.d @ toward > 0 else -1e6)))))
    return spans


def _refine_edge(frame: FrameContext, edge: Edge, spans) -> Edge | None:
    """The edge as a line through the sub-pixel gradient peaks across it, sampled
    along the edge in the `spans` ((t_from, t_to) pairs) only. A sample counts
    where the paint meets asphalt (the frame's asphalt level) or is a whole line wide
    (the frame's line width, to the opposite edge; a car may stand beside it): where a parked
    car's body lies over part of the line, the edge seen is the car's, with the
    car beyond it and less than a line's width of paint. None with fewer than
    `edges.min_samples` samples counting (the edge is hidden)."""
    c = frame.config.edges
    line_px, asphalt = frame.line_width_px, frame.asphalt_gray
    clipped = [(max(a, edge.t0), min(b, edge.t1)) for a, b in spans]
    t = np.concatenate([np.arange(a, b, c.along_step_px) for a, b in clipped if b - a >= c.along_step_px]
                       or [np.zeros(0)])
    if len(t) < c.min_samples:
        return None
    reach = max(c.reach_min_px, min(c.reach_line_widths * line_px, c.reach_max_px))
    step = c.across_step_px
    k = np.arange(-(line_px + reach), reach + 1e-9, step)
    base = edge.p[None, :] + t[:, None] * edge.d[None, :]
    points = base[:, None, :] + k[None, :, None] * edge.o[None, None, :]
    profile = frame.smooth_at(points.reshape(-1, 2)).reshape(len(t), len(k))
    usable = frame.usable_at(base)
    gradient = np.gradient(profile, step, axis=1)  # along o: falling at this edge, rising at the far one
    near = k >= -reach
    steepest = np.argmin(np.where(near[None, :], gradient, np.inf), axis=1)
    interior = (steepest > np.argmax(near)) & (steepest < len(k) - 1) & usable
    drop = -gradient[np.arange(len(t)), steepest]
    interior &= drop >= \
        c.min_drop_contrast_fraction * max(edge.contrast, 1.0) / max(line_px, 1.0) + c.min_drop_gray_per_px
    far = k <= -(line_px - reach)
    far_edge = np.argmax(np.where(far[None, :], gradient, -np.inf), axis=1)
    width = k[steepest] - k[far_edge]
    far_seen = frame.usable_at(base - line_px * edge.o[None, :])
    width_tolerance = max(c.width_tolerance_min_px, c.width_tolerance_line_widths * line_px)
    whole = (np.abs(width - line_px) <= width_tolerance) | ~far_seen
    if np.isfinite(asphalt):
        outer = profile[:, -1]
        paint = np.median(profile[:, np.argmin(np.abs(k + 0.5 * line_px))])
        tolerance = max(c.asphalt_contrast_fraction * (paint - asphalt), c.asphalt_tolerance_gray)
        whole |= np.abs(outer - asphalt) <= tolerance
    interior &= whole
    if interior.sum() < c.min_samples:
        return None
    rows = np.flatnonzero(interior)
    i = steepest[rows]
    g0, g1, g2 = gradient[rows, i - 1], gradient[rows, i], gradient[rows, i + 1]
    denom = g0 - 2 * g1 + g2
    shift = np.where(np.abs(denom) > 1e-9, 0.5 * (g0 - g2) / np.where(np.abs(denom) > 1e-9, denom, 1.0), 0.0)
    offset = k[i] + step * np.clip(shift, -1.0, 1.0)  # the parabola's vertex, within a step
    samples = base[rows] + offset[:, None] * edge.o[None, :]
    p, d, _ = robust_line(samples, np.ones(len(samples), dtype=bool), edge.d, frame.config.line_fit)
    o = np.array([-d[1], d[0]])
    if o @ edge.o < 0:
        o = -o
    ts = [(edge.at(x) - p) @ d for x in (edge.t0, edge.t1)]
    return Edge(p, d, o, float(min(ts)), float(max(ts)), edge.support_px, edge.contrast, edge.family, True)
