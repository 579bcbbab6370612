"""Painted lines: antiparallel edge lines a line's width apart with paint between them."""

from __future__ import annotations

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Edge, Stripe


def pair_stripes(frame: FrameContext, lines: list[Edge]) -> list[Stripe]:
    lo_w, hi_w = (frame.px(w) for w in frame.config.line_width_range_m)
    lo_w = max(lo_w, 1.0)
    nominal = frame.px(frame.config.geometry.line_width_m)
    candidates = []
    for i, a in enumerate(lines):
        for j in range(i + 1, len(lines)):
            b = lines[j]
            if a.family != b.family or a.o @ b.o > -0.95:
                continue
            # Paint between: each lies on the other's paint side.
            width = -a.offset(b.at((b.t0 + b.t1) / 2))
            width_b = -b.offset(a.at((a.t0 + a.t1) / 2))
            if not (lo_w <= width <= hi_w and lo_w <= width_b <= hi_w):
                continue
            b0, b1 = sorted((a.t_of(b.at(b.t0)), a.t_of(b.at(b.t1))))
            overlap = min(a.t1, b1) - max(a.t0, b0)
            shorter = min(a.t1 - a.t0, b1 - b0)
            if overlap < 0.5 * shorter:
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
        if _paint_fraction(frame, stripe) < frame.config.min_paint_fraction:
            continue
        taken.update((i, j))
        stripes.append(stripe)
    # A line with one edge against the masked car: its other edge assumed a nominal width away.
    for i, a in enumerate(lines):
        if i in taken or not _partner_hidden(frame, a, nominal):
            continue
        b = Edge(a.p - nominal * a.o, a.d.copy(), -a.o, a.t0, a.t1, 0.0, a.contrast, a.family)
        stripe = Stripe(a, b, a.p - 0.5 * nominal * a.o, a.d.copy(), a.t0, a.t1, float(nominal), a.family)
        probe = Stripe(a, b, a.p - min(0.3 * nominal, 1.5) * a.o, a.d, a.t0, a.t1, float(nominal), a.family)
        if _paint_fraction(frame, probe) >= frame.config.min_paint_fraction:
            stripes.append(stripe)
    return stripes


def consistent_width(stripes: list[Stripe]) -> list[Stripe]:
    """The lot's lines share one width: a stripe much wider than the frame's median
    (a car's trim, a window frame, the kerb) is not one of them. Narrower ones stay:
    a parked car's body may cover part of a line's width."""
    measured = [s.width_px for s in stripes if s.b.support_px > 0]
    if len(measured) < 3:
        return stripes
    typical = float(np.median(measured))
    return [s for s in stripes if s.width_px <= typical + max(1.0, 0.3 * typical)]


def _partner_hidden(frame: FrameContext, edge: Edge, nominal_px: float) -> bool:
    """Whether most of the line's far side (a nominal width into the paint) is masked,
    or so close to the border of the view that no edge can be found there (the
    line detector's gradients need a few pixels of picture beyond an edge)."""
    t = np.linspace(edge.t0, edge.t1, max(2, int(edge.t1 - edge.t0)))
    far = edge.p[None, :] + t[:, None] * edge.d[None, :] - (nominal_px + 3.0) * edge.o[None, :]
    return float(np.mean(~frame.usable_at(far))) >= 0.5


def _paint_fraction(frame: FrameContext, stripe: Stripe) -> float:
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
