"""Lines across a row's entrance (closed-box spots): which end is the entrance, and the line there.

A closed-box spot has a line across its entrance as well as its back line, so
a separator meets a perpendicular line at both of its ends and either could
be its back line. The entrance is the end that opens onto the aisle: past it,
along the separator's line, the ground is plain asphalt (the frame's asphalt
gray level); past a back line lie a kerb, a verge, the next row's separators
or the end of the view (`aisle_share`).

`find_entrance_lines` marks each separator whose paint ends within a
perpendicular painted line at its entrance (the line's inner edge short of
the end, its outer edge at or past it) with that line (`Attachment.across`):
its entrance corners are where its inner edges meet the line's inner edge,
the edge facing the spot (corners.py), not where its paint ends (the line's
outer edge). A separator of such a row whose own piece of the line is hidden
takes the piece seen at the row's nearest closed separator.
"""

from __future__ import annotations

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Attachment, Edge, Stripe, intersect


def aisle_share(frame: FrameContext, stripe: Stripe, end: np.ndarray, sign: float) -> float:
    """The share of the ground in view past a line's end `end` (running on along
    sign * stripe.d), out to `entrance_lines.aisle_probe_m`, that is plain asphalt
    (within `entrance_lines.asphalt_tolerance_gray` of its level); 0 with nothing in view."""
    c = frame.config.entrance_lines
    asphalt = frame.asphalt_gray
    if not np.isfinite(asphalt):
        return 0.0
    t = frame.beyond_end_px(c.aisle_probe_m)
    past = end[None, :] + sign * t[:, None] * stripe.d[None, :]
    usable = frame.usable_at(past)
    if usable.sum() < c.min_seen_fraction * len(t):
        return 0.0
    return float(np.mean(np.abs(frame.smooth_at(past[usable]) - asphalt) <= c.asphalt_tolerance_gray))


def inner_edge(line: Stripe, toward_back: np.ndarray) -> Edge:
    """The entrance line's edge facing the spot (its asphalt side towards the back line)."""
    return line.a if line.a.o @ toward_back > 0 else line.b


def find_entrance_lines(frame: FrameContext, stripes: list[Stripe], attachments: list[Attachment]) -> None:
    """Mark each separator whose entrance lies within a perpendicular painted line with
    that line (`Attachment.across`, see the module docstring)."""
    c = frame.config.entrance_lines
    slack_px = max(c.slack_min_px, c.slack_line_widths * frame.line_width_px)
    for a in attachments:
        if a.entrance_t is None:
            continue
        sep = a.separator
        end = sep.at(a.entrance_t)
        best = None
        for line in stripes:
            if line.family == sep.family or line is a.back or line.b.support_px <= 0:
                continue
            cross = intersect(sep.centre_p, sep.d, line.centre_p, line.d)
            if cross is None:
                continue
            # The line may end flush with the separator's outer edge (the row's end), and the
            # line detector stops a little short of a square end.
            along, reach_px = line.t_of(cross), sep.width_px + slack_px
            if not (line.t0 - reach_px <= along <= line.t1 + reach_px):
                continue
            inner = inner_edge(line, a.toward_back)
            # How far the paint's end lies past the line's inner edge, out of the spot: within the line.
            past = -inner.offset(end)
            if not (-slack_px <= past <= line.width_px + slack_px):
                continue
            if best is None or abs(past - line.width_px) < best[0]:
                best = (abs(past - line.width_px), line)
        if best is not None:
            a.across = best[1]
    _row_entrance_lines(frame, attachments, slack_px)


def _row_entrance_lines(frame: FrameContext, attachments: list[Attachment], slack_px: float) -> None:
    """A row of closed boxes has one line across all its entrances: a separator of the
    row whose own piece of it is not seen (a parked car over it, too short a piece
    at the view's edge), but whose paint ends within that line where it is seen at
    the row's other separators, ends in it too (it takes the nearest piece, run on
    along the line to reach it). Its corner is then on the line's inner edge, not
    where its paint ends, one line width out."""
    by_back: dict[int, list[Attachment]] = {}
    for a in attachments:
        if a.back is not None and a.entrance_t is not None:
            by_back.setdefault(id(a.back), []).append(a)
    for group in by_back.values():
        closed = [a for a in group if a.across is not None]
        for a in group:
            if a.across is not None or not closed:
                continue
            sep = a.separator
            end = sep.at(a.entrance_t)
            nearest = min(closed, key=lambda b: abs(b.position - a.position)).across
            inner = inner_edge(nearest, a.toward_back)
            past = -inner.offset(end)
            if not (-slack_px <= past <= nearest.width_px + slack_px):
                continue
            cross = intersect(sep.centre_p, sep.d, nearest.centre_p, nearest.d)
            if cross is None:
                continue
            along = nearest.t_of(cross)
            a.across = Stripe(nearest.a, nearest.b, nearest.centre_p, nearest.d, min(nearest.t0, along),
                              max(nearest.t1, along), nearest.width_px, nearest.family)
