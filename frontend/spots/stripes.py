"""Painted lines: pairs of antiparallel edge lines a line's width apart with paint between them.

`pair_stripes` pairs each edge line with an antiparallel one on its paint side,
`stripes.line_width_range_m` away and overlapping along it, with the
threshold calling the centre line between them paint; each edge line joins one
stripe at most, the pairs that overlap most and come nearest to the nominal
width first (a parked car's edge beyond the paint may run longer than the
paint's other edge). A line whose other edge lies under the masked car or at
the border of the view gets one a nominal width over (`b.support_px` 0).
`consistent_width` drops stripes much wider than the frame's median (a car's
trim, the kerb); narrower ones stay (a car's body may cover part of a line).
"""

from __future__ import annotations

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Edge, Stripe


def pair_stripes(frame: FrameContext, lines: list[Edge]) -> list[Stripe]:
    """Painted lines: each edge line paired with the nearest antiparallel one a line's
    width away on its paint side (paint between them on the thresholded image); a
    line whose other edge lies under the masked car gets one a nominal width over."""
    c = frame.config.stripes
    lo_w, hi_w = (frame.px(w) for w in c.line_width_range_m)
    lo_w = max(lo_w, c.min_width_px)
    nominal = frame.px(frame.config.geometry.line_width_m)
    candidates = []
    for i, a in enumerate(lines):
        for j in range(i + 1, len(lines)):
            b = lines[j]
            if a.family != b.family or a.o @ b.o > -c.antiparallel_cos:
                continue
            # Paint between: each lies on the other's paint side.
            width = -a.offset(b.at((b.t0 + b.t1) / 2))
            width_b = -b.offset(a.at((a.t0 + a.t1) / 2))
            if not (lo_w <= width <= hi_w and lo_w <= width_b <= hi_w):
                continue
            b0, b1 = sorted((a.t_of(b.at(b.t0)), a.t_of(b.at(b.t1))))
            overlap = min(a.t1, b1) - max(a.t0, b0)
            shorter = min(a.t1 - a.t0, b1 - b0)
            if overlap < c.min_overlap_fraction * shorter:
                continue
            # The nearer antiparallel edge is the paint's other edge: a parked car's edge
            # beyond it may run longer, so a pair wider than the nominal line ranks lower.
            mean_width = 0.5 * (width + width_b)
            candidates.append((overlap * min(1.0, nominal / mean_width) ** 2, i, j, mean_width))
    taken: set[int] = set()
    stripes = []
    for _, i, j, width in sorted(candidates, reverse=True):
        if i in taken or j in taken:
            continue
        a, b = lines[i], lines[j]
        d = a.d if a.d @ b.d > 0 else -a.d
        centre = (a.at((a.t0 + a.t1) / 2) + b.at((b.t0 + b.t1) / 2)) / 2
        ts = [((e.at(t) - centre) @ d) for e in (a, b) for t in (e.t0, e.t1)]
        stripe = Stripe(a, b, centre, d, float(min(ts)), float(max(ts)), float(width), a.family)
        if _paint_fraction(frame, stripe) < c.min_paint_fraction:
            continue
        taken.update((i, j))
        stripes.append(stripe)
    # A line with one edge against the masked car: its other edge assumed a nominal width away.
    for i, a in enumerate(lines):
        if i in taken or not _partner_hidden(frame, a, nominal):
            continue
        b = Edge(a.p - nominal * a.o, a.d.copy(), -a.o, a.t0, a.t1, 0.0, a.contrast, a.family)
        stripe = Stripe(a, b, a.p - 0.5 * nominal * a.o, a.d.copy(), a.t0, a.t1, float(nominal), a.family)
        inside = min(c.probe_line_widths * nominal, c.probe_max_px)
        probe = Stripe(a, b, a.p - inside * a.o, a.d, a.t0, a.t1, float(nominal), a.family)
        if _paint_fraction(frame, probe) >= c.min_paint_fraction:
            stripes.append(stripe)
    return stripes


def consistent_width(frame: FrameContext, stripes: list[Stripe]) -> list[Stripe]:
    """The lot's lines share one width: a stripe much wider than the frame's median
    (a car's trim, a window frame, the kerb) is not one of them. Narrower ones stay:
    a parked car's body may cover part of a line's width."""
    c = frame.config.stripes
    measured = [s.width_px for s in stripes if s.b.support_px > 0]
    if len(measured) < c.width_consensus_lines:
        return stripes
    typical = float(np.median(measured))
    return [s for s in stripes if s.width_px <= typical + max(c.max_wider_px, c.max_wider_fraction * typical)]


def _partner_hidden(frame: FrameContext, edge: Edge, nominal_px: float) -> bool:
    """Whether most of the line's far side (a nominal width into the paint) is masked,
    or so close to the border of the view that no edge can be found there (the
    line detector's gradients need a few pixels of picture beyond an edge)."""
    t = np.linspace(edge.t0, edge.t1, max(2, int(edge.t1 - edge.t0)))
    c = frame.config.stripes
    far = edge.p[None, :] + t[:, None] * edge.d[None, :] - (nominal_px + c.partner_margin_px) * edge.o[None, :]
    return float(np.mean(~frame.usable_at(far))) >= c.partner_hidden_fraction


def _paint_fraction(frame: FrameContext, stripe: Stripe) -> float:
    """The share of the stripe's centre line (where usable) the threshold calls paint."""
    steps = max(2, int(stripe.t1 - stripe.t0))
    t = np.linspace(stripe.t0, stripe.t1, steps)
    points = np.round(stripe.centre_p[None, :] + t[:, None] * stripe.d[None, :]).astype(int)
    h, w = frame.ground.binary.shape
    inside = (points[:, 0] >= 0) & (points[:, 0] < w) & (points[:, 1] >= 0) & (points[:, 1] < h)
    if not inside.any():
        return 0.0
    values = frame.ground.binary[points[inside, 1], points[inside, 0]] > 0
    usable = frame.ground.usable[points[inside, 1], points[inside, 0]] > 0
    return float(values[usable].mean()) if usable.any() else 0.0
