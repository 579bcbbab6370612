"""Spots from a row's separators, and duplicates merged: the last stage.

Along a back line, a spot lies between two separators one spot width apart
(to within `size_tolerance_m`), or beside a lone separator where the row
does not visibly end (the back line runs on, or its end is not seen: the
spot's other side is out of view, worn or hidden); a free end's spots lie on
the sides it came with. Of a double separator (two lines at one place), the
line nearer the spot bounds it. Halves of one spot found apart (each beside its own
separator, or one separator on two pieces of back line) are one spot when
their completed outlines coincide. A lot of double separators is one where
two twins of a row agree on their pairs' spacing (a lone twin is a car's edge);
a line seen there without its twin bounds only the spot it faces, when the
row's pairs tell which line of its pair it is (it is never taken for the other).
"""

from __future__ import annotations

import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.corners import spot_from_separators
from skygraph.frontend.spots.detections import DetectedSpot
from skygraph.frontend.spots.geometry import Attachment, Stripe
from skygraph.frontend.spots.subpixel import EdgeFits


def assemble_spots(frame: FrameContext, attachments: list[Attachment], free: list[tuple[Attachment, tuple[int, ...]]]
                   ) -> list[DetectedSpot]:
    """Every spot of the frame: along each back line between its separators (or beside
    a lone one), then beside each free end on its sides; halves of one spot merged."""
    width = frame.px(frame.config.geometry.width_m)
    tol = frame.px(frame.config.size_tolerance_m)
    refined = EdgeFits(frame)
    spots = []
    by_back: dict[int, list[Attachment]] = {}
    for a in attachments:
        by_back.setdefault(id(a.back), []).append(a)
    double_lot = _confirm_twins(frame, attachments)
    for group in by_back.values():
        group.sort(key=lambda a: a.position)

        back = group[0].back
        spacing = frame.spot_spacing_px(group[0].separator.family, back.family)
        positions = np.array([a.position for a in group])
        pair_side = _pair_sides(frame, group, spacing) if double_lot else {}
        made: set[tuple[int, int]] = set()
        for k, a in enumerate(group):
            for side in (-1, 1):
                target = a.position + side * spacing
                neighbours = np.flatnonzero(np.abs(positions - target) <= tol)
                if neighbours.size:
                    j = int(neighbours[np.argmin(np.abs(positions[neighbours] - target))])
                    key = (min(k, j), max(k, j))
                    if key in made:
                        continue
                    made.add(key)
                    members = [(m, s) for m, s in ((_bounding(a, side, pair_side), side),
                                                   (_bounding(group[j], -side, pair_side), -side)) if m is not None]
                    if not members:
                        continue
                else:
                    # A lone separator: a spot beside it only where the back line runs on along it.
                    m = _bounding(a, side, pair_side)
                    if m is None or _lot_ends(frame, back, m, side) or \
                            _row_ends_at_piece(frame, m, back.d, side, spacing):
                        continue
                    members = [(m, side)]
                spot = spot_from_separators(frame, members, back.d, refined)
                if spot is not None:
                    spots.append(spot)
    for a, sides in free:
        across = np.array([-a.toward_back[1], a.toward_back[0]])
        for side in sides:
            spot = spot_from_separators(frame, [(a, side)], across, refined)
            if spot is not None:
                spots.append(spot)
    c = frame.config.assembly
    return _merge_halves(spots, c.merge_centre_spot_widths * width, c.merge_same_corner_px)


def _bounding(a: Attachment, side: int, pair_side: dict[int, int]) -> Attachment | None:
    """The line of a separator that bounds the spot on its `side`: of a double separator,
    the line nearer the spot; of a lone line in a lot of double separators (its pair's
    other line hidden or worn away), itself on the side it faces (`pair_side`, see
    `_pair_sides`) and None on the other side or when that is unknown."""
    if a.twin is not None:
        return a if side * (a.twin.position - a.position) <= 0 else a.twin
    if id(a) not in pair_side:
        return a
    return a if pair_side[id(a)] == side else None


def _confirm_twins(frame: FrameContext, attachments: list[Attachment]) -> bool:
    """Whether the frame shows a lot of double separators: in one row (one back line), at
    least `assembly.min_confirmed_twins` twins (rows.py) whose pairs' spacings agree
    with the frame's median to within `assembly.twin_spacing_tolerance_m` (cars' edges
    beside lines in different rows may agree by chance; a row's pairs are painted
    alike). Twins that do not agree, and every twin when no row confirms, are let go."""
    c = frame.config.assembly
    twinned = [a for a in attachments if a.twin is not None]
    if not twinned:
        return False
    spacing = np.array([abs(a.twin.position - a.position) for a in twinned]) / frame.px_per_m
    agree = np.abs(spacing - np.median(spacing)) <= c.twin_spacing_tolerance_m
    per_row: dict[int, int] = {}
    for a, ok in zip(twinned, agree):
        per_row[id(a.back)] = per_row.get(id(a.back), 0) + int(ok)
    confirmed = max(per_row.values()) >= c.min_confirmed_twins
    for a, ok in zip(twinned, agree):
        if not (confirmed and ok):
            a.twin = None
    return confirmed


def _pair_sides(frame: FrameContext, group: list[Attachment], spacing_px: float) -> dict[int, int]:
    """In a lot of double separators, which line of its pair each lone line of a row is
    (id -> +1: the one on the +position side, facing that way's spot; 0: unknown):
    the row's pairs (a line with its twin) put the lattice of pair centres, and a lone
    line lies half a pair's spacing to one side of its place. A row without a pair
    in view tells nothing (every lone line 0)."""
    pairs = [a for a in group if a.twin is not None]
    lone = [a for a in group if a.twin is None]
    if not lone:
        return {}
    if not pairs:
        return {id(a): 0 for a in lone}
    centres = np.array([0.5 * (a.position + a.twin.position) for a in pairs])
    half = 0.5 * float(np.median([abs(a.twin.position - a.position) for a in pairs]))
    steps = np.round((centres - centres[0]) / spacing_px)
    phase = centres[0] + float(np.median(centres - centres[0] - steps * spacing_px))
    tolerance = frame.config.assembly.pair_side_tolerance_fraction * half
    out = {}
    for a in lone:
        offset = a.position - phase - round((a.position - phase) / spacing_px) * spacing_px
        out[id(a)] = int(np.sign(offset)) if abs(abs(offset) - half) <= tolerance else 0
    return out


def _merge_halves(spots: list[DetectedSpot], tolerance_px: float, same_px: float) -> list[DetectedSpot]:
    """Halves of one spot found apart (each beside its own separator, or twice: a
    separator of two back line pieces) as one spot: their completed outlines
    coincide and the corners they share lie within `same_px` of each other."""
    merged: list[DetectedSpot] = []
    for spot in spots:
        for k, other in enumerate(merged):
            if np.linalg.norm(spot.centre_px - other.centre_px) > tolerance_px:
                continue
            corners = dict(zip(other.corner_index, other.corners_px))
            if any(np.linalg.norm(corners[i] - p) > same_px for i, p in zip(spot.corner_index, spot.corners_px)
                   if i in corners):
                continue
            corners.update((i, p) for i, p in zip(spot.corner_index, spot.corners_px) if i not in corners)
            index = tuple(sorted(corners))
            outline = np.array([corners.get(i, (spot.outline_px[i] + other.outline_px[i]) / 2) for i in range(4)])
            merged[k] = DetectedSpot(index, np.array([corners[i] for i in index]), outline, 2)
            break
        else:
            merged.append(spot)
    return merged


def _row_ends_at_piece(frame: FrameContext, a: Attachment, along: np.ndarray, side: int, width_px: float) -> bool:
    """Whether a separator seen only as its entrance piece ends the row on `side`: where
    the next separator's last piece would be (a spot width along the row), plain
    asphalt is in view (a car there may hide it; asphalt would show it)."""
    asphalt = frame.asphalt_gray
    if a.entrance_stub is None or a.back_reached or a.entrance_t is not None or not np.isfinite(asphalt):
        return False
    end = 0.5 * (a.entrance_stub[0][1] + a.entrance_stub[1][1])
    t = np.arange(0.0, frame.px(frame.config.assembly.row_end_probe_m), 1.0)
    points = end[None, :] + side * width_px * along[None, :] + t[:, None] * a.toward_back[None, :]
    if not frame.usable_at(points).all():
        return False
    return abs(float(np.median(frame.smooth_at(points))) - asphalt) <= frame.config.assembly.asphalt_tolerance_gray


def _lot_ends(frame: FrameContext, back: Stripe, a: Attachment, side: int) -> bool:
    """Whether the back line visibly stops at this separator on `side` (the end of a
    row: no spot beyond): it ends flush with the separator and plain asphalt (the
    frame's asphalt gray level) lies where it would run on. A back line that runs on past it,
    or whose end is not seen (out of view, masked, under a parked car), leaves room
    for a spot."""
    c = frame.config.assembly
    asphalt = frame.asphalt_gray
    outer = a.position + side * 0.5 * a.separator.width_px
    b_end = back.t1 if side > 0 else back.t0
    beyond = side * (b_end - outer)
    # The line detector often stops a few pixels short of a line's square end.
    short_px = max(c.lot_end_short_min_px, back.width_px + frame.px(c.lot_end_short_m))
    if beyond >= frame.px(c.lot_end_overrun_m) or beyond < -short_px:
        return False
    start = b_end if beyond >= 0 else outer
    t = start + side * frame.beyond_end_px(c.lot_end_probe_to_m)
    after = back.centre_p[None, :] + t[:, None] * back.d[None, :]
    if not frame.usable_at(after).all() or not np.isfinite(asphalt):
        return False
    values = frame.smooth_at(after)
    # Asphalt's grain, not paint (even faded paint stands well clear of it).
    return abs(float(np.median(values)) - asphalt) <= c.asphalt_tolerance_gray and \
        float(np.percentile(values, c.grain_percentile)) <= asphalt + c.grain_above_asphalt_gray
