"""Edges of paint, the detector's first stages.

1. `find_segments`: OpenCV's FastLineDetector on the enhanced image; segments
   whose middle lies where the image is usable.
2. `oriented_edges`: the side a segment's paint is on, read from the smooth
   image (too faint an edge is dropped); the lot's orientation, the dominant
   segment direction modulo 90 degrees; segments along it (family 0) or across
   it (family 1) are kept, the rest (car bodies, grain) dropped. When much of
   the paint runs neither way (an angled lot: separators leaning on their back
   lines), the lot's directions are the peaks of the directions over 180
   degrees instead (the back lines', and one per lean of the rows), a family
   each.
3. `join_edges`: collinear edges with their paint on the same side joined into
   edge lines across breaks in the paint up to `lines.max_gap_m`, and across
   any gap mostly hidden (the car, the border).

Every Edge's outward normal `o` points from the paint to the asphalt.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.geometry import Edge, LotDirections


def find_segments(frame: FrameContext) -> np.ndarray:
    """FastLineDetector's segments (Nx4: u0, v0, u1, v1 working pixels) on the enhanced
    image, those whose middle lies where the image is usable."""
    c = frame.config.lines
    length = max(c.min_segment_px, int(round(frame.px(c.min_segment_m))))
    low, high = c.canny_thresholds_gray
    detector = cv2.ximgproc.createFastLineDetector(length, c.fld_distance_px, float(low), float(high),
                                                   c.canny_aperture_px, False)
    found = detector.detect(frame.ground.enhanced)
    if found is None:
        return np.zeros((0, 4))
    segments = found.reshape(-1, 4).astype(np.float64)
    middle = (segments[:, :2] + segments[:, 2:]) / 2
    return segments[frame.usable_at(middle)]


def oriented_edges(frame: FrameContext, segments: np.ndarray) -> tuple[list[Edge], LotDirections | None]:
    """Edges with paint on one side in the lot's directions (each edge's `family`
    indexes them), and those directions (None without a segment of paint)."""
    if not len(segments):
        return [], None
    c = frame.config.lines
    p1, p2 = segments[:, :2], segments[:, 2:]
    vec = p2 - p1
    length = np.linalg.norm(vec, axis=1)
    d = vec / length[:, None]
    n = np.column_stack([-d[:, 1], d[:, 0]])
    off = float(np.clip(frame.px(c.side_offset_line_widths * frame.config.geometry.line_width_m),
                        c.side_offset_min_px, c.side_offset_max_px))
    fractions = np.array(c.side_sample_fractions)
    along = p1[:, None, :] + fractions[None, :, None] * vec[:, None, :]
    plus = frame.smooth_at((along + off * n[:, None, :]).reshape(-1, 2)).reshape(-1, len(fractions)).mean(axis=1)
    minus = frame.smooth_at((along - off * n[:, None, :]).reshape(-1, 2)).reshape(-1, len(fractions)).mean(axis=1)
    contrast = np.abs(plus - minus)
    keep = contrast >= c.min_contrast_gray
    if not keep.any():
        return [], None
    # Paint on the brighter side: the outward normal points to the darker one.
    o = np.where((plus > minus)[:, None], -n, n)

    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), math.pi / 2)
    weights = np.where(keep, length * contrast, 0.0)
    bins = c.direction_bins
    histogram = np.bincount(np.floor(phi / (math.pi / 2) * bins).astype(int) % bins, weights=weights, minlength=bins)
    smoothed = histogram + np.roll(histogram, 1) + np.roll(histogram, -1)
    peak = (np.argmax(smoothed) + 0.5) * (math.pi / 2) / bins
    # Circular mean about the peak of the nearby directions (period pi/2).
    delta = np.mod(phi - peak + math.pi / 4, math.pi / 2) - math.pi / 4
    near = keep & (np.abs(delta) < math.radians(c.direction_window_deg))
    angle = float(peak + np.average(delta[near], weights=weights[near])) if near.any() else float(peak)

    tol = math.radians(c.angle_tolerance_deg)
    direction = np.mod(np.arctan2(d[:, 1], d[:, 0]) - angle, math.pi)  # 0 or pi: family 0; pi/2: family 1
    off0 = np.minimum(direction, math.pi - direction)
    off1 = np.abs(direction - math.pi / 2)
    family = np.where(off0 < tol, 0, np.where(off1 < tol, 1, -1))
    directions = (angle, angle + math.pi / 2)
    square = True
    if weights[keep & (family < 0)].sum() >= c.angled_min_fraction * weights.sum():
        heading = np.mod(np.arctan2(d[:, 1], d[:, 0]), math.pi)
        angled = _angled_directions(frame, heading, weights)
        if angled is not None:
            directions, square = angled, False
            off = np.abs(_half_turn(heading[:, None] - np.array(angled)[None, :]))
            family = np.where(off.min(axis=1) < tol, np.argmin(off, axis=1), -1)
    edges = []
    for k in np.flatnonzero(keep & (family >= 0)):
        edges.append(Edge(p1[k].copy(), d[k].copy(), o[k].copy(), 0.0, float(length[k]), float(length[k]),
                           float(contrast[k]), int(family[k])))
    return edges, LotDirections(tuple(float(a) for a in directions), square)


def _angled_directions(frame: FrameContext, heading: np.ndarray, weights: np.ndarray) -> tuple[float, ...] | None:
    """An angled lot's directions (rad, modulo pi, strongest first): the peaks of the
    segments' direction histogram over 180 degrees, each carrying
    `angled_min_peak_fraction` of the weight, `angled_min_separation_deg` apart; None
    unless two or more are found that are not a square pair."""
    c = frame.config.lines
    total = float(weights.sum())
    bins = 2 * c.direction_bins
    histogram = np.bincount(np.floor(heading / math.pi * bins).astype(int) % bins, weights=weights, minlength=bins)
    smoothed = histogram + np.roll(histogram, 1) + np.roll(histogram, -1)
    window, tol = math.radians(c.direction_window_deg), math.radians(c.angle_tolerance_deg)
    separation = math.radians(c.angled_min_separation_deg)
    centres = (np.arange(bins) + 0.5) * math.pi / bins
    found: list[float] = []
    while len(found) < c.angled_max_directions and smoothed.max() > 0:
        peak = (np.argmax(smoothed) + 0.5) * math.pi / bins
        delta = _half_turn(heading - peak)
        near = np.abs(delta) < window
        direction = float(np.mod(peak + np.average(delta[near], weights=weights[near]), math.pi)) \
            if weights[near].sum() > 0 else peak
        off = np.abs(_half_turn(heading - direction))
        if weights[off < tol].sum() < c.angled_min_peak_fraction * total:
            break
        found.append(direction)
        gone = np.abs(_half_turn(centres - direction)) < separation
        smoothed = np.where(gone, 0.0, smoothed)
    if len(found) < 2:
        return None
    square_pair = abs(abs(np.mod(found[1] - found[0], math.pi)) - math.pi / 2) < tol
    return None if len(found) == 2 and square_pair else tuple(found)


def _half_turn(angle_rad):
    """A difference of line directions (which have no sign) in [-pi/2, pi/2)."""
    return np.mod(angle_rad + math.pi / 2, math.pi) - math.pi / 2


def join_edges(frame: FrameContext, edges: list[Edge]) -> list[Edge]:
    """Collinear edges of one side of paint joined into lines, split where the paint breaks for too long."""
    c = frame.config.lines
    tol = max(c.join_offset_min_px, frame.px(c.join_offset_m))
    max_gap = frame.px(c.max_gap_m)
    lines: list[Edge] = []
    for family in range(max((e.family for e in edges), default=-1) + 1):
        members = [e for e in edges if e.family == family]
        if not members:
            continue
        ends = np.array([[e.at(e.t0), e.at(e.t1)] for e in members])  # N x 2 x 2
        normals = np.array([e.o for e in members])
        lengths = np.array([e.support_px for e in members])
        free = np.ones(len(members), dtype=bool)
        for seed in np.argsort(-lengths):
            if not free[seed]:
                continue
            p, d, o = ends[seed, 0].copy(), members[seed].d.copy(), members[seed].o.copy()
            group = np.array([seed])
            for _ in range(c.join_refits):
                dist = np.abs((ends - p[None, None, :]) @ o)  # N x 2
                same_side = normals @ o > c.same_side_cos
                chosen = np.flatnonzero(free & same_side & (dist.max(axis=1) < tol))
                if seed not in chosen:
                    chosen = np.append(chosen, seed)
                group = chosen
                points = ends[group].reshape(-1, 2)
                weight = np.repeat(lengths[group], 2)
                centre = np.average(points, axis=0, weights=weight)
                cov = np.cov((points - centre).T, aweights=weight)
                direction = np.linalg.eigh(cov)[1][:, -1]
                if direction @ d < 0:
                    direction = -direction
                p, d = centre, direction
                o = np.array([-d[1], d[0]])
                if o @ members[seed].o < 0:
                    o = -o
            free[group] = False
            t = (ends[group] - p[None, None, :]) @ d  # G x 2
            lo, hi = t.min(axis=1), t.max(axis=1)
            order = np.argsort(lo)
            run_lo, run_hi, run_support, run_contrast = lo[order[0]], hi[order[0]], 0.0, []
            for k in order:
                if lo[k] - run_hi > max_gap and not _gap_hidden(frame, p, d, run_hi, lo[k]):
                    lines.append(Edge(p.copy(), d.copy(), o.copy(), float(run_lo), float(run_hi), run_support,
                                       float(np.mean(run_contrast)), family))
                    run_lo, run_support, run_contrast = lo[k], 0.0, []
                run_hi = max(run_hi, hi[k])
                run_support += float(lengths[group[k]])
                run_contrast.append(members[group[k]].contrast)
            lines.append(Edge(p.copy(), d.copy(), o.copy(), float(run_lo), float(run_hi), run_support,
                               float(np.mean(run_contrast)), family))
    return [line for line in lines if line.t1 - line.t0 >= frame.px(c.min_segment_m)]


def _gap_hidden(frame: FrameContext, p, d, t_from: float, t_to: float) -> bool:
    """Whether most of a gap along a line lies where the image shows nothing (the car, the border)."""
    steps = max(2, int(t_to - t_from))
    t = np.linspace(t_from, t_to, steps)
    points = p[None, :] + t[:, None] * d[None, :]
    return float(np.mean(~frame.usable_at(points))) >= frame.config.lines.hidden_gap_fraction
