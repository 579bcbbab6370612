"""Parking spots in one pre-processed frame: their inner corners, sub-pixel.

    found = detect_spots(ground, SpotDetectorConfig())   # ground: skygraph.frontend.preprocess.Preprocessed
    for spot in found.spots: spot.corner_index, spot.corners_px   # working pixels

The thesis's chain, with its contour stage replaced where worn paint breaks it:

1. Line segments: OpenCV's FastLineDetector on the enhanced image. Each
   segment is an edge of paint; the side the paint is on is read from the
   smooth image (and too faint an edge is dropped).
2. The lot's orientation: the dominant segment direction modulo 90 degrees;
   segments along it or across it are kept, the rest (car bodies, grain) go.
3. Collinear segments are joined into edge lines across gaps: broken or faded
   paint up to `max_gap_m`, any gap mostly hidden by the masked car.
4. Painted lines: pairs of antiparallel edge lines a line's width apart with
   paint between them (stripes), checked against the thresholded image.
5. The rectangle filter in metres (the scale from the roof marker): a
   separator is a stripe that ends on a perpendicular back line's inner edge
   (within `junction_gap_m`: a faint last piece), or whose free end lies one
   spot depth from it; one per half spot width along a back line, and a back
   line must have a separator that reaches it (a kerb has none); a spot lies between
   separators one spot width apart along a back line, or beside a lone
   separator where the back line runs on (its other side out of view, worn or
   hidden). The thesis found closed quadrilaterals by contours and polygon
   approximation of the thresholded image; a spot's open entrance and every
   break in worn paint split those contours, so here the rectangle is built
   from the joined lines and tested by its size in metres the same way.
   A row whose back line is out of view (or under parked cars) still shows its
   separators' free ends: a stripe of the separators' direction whose end lies
   on asphalt, on the line through two other separators' ends (or beside one a
   spot width over), gives its entrance corners without a back line.
   A separator a parked car stands over shows at most its root at the back
   line or its last piece at the entrance line: where the row's lattice of
   spot widths (fitted to the separators seen at the back line) puts one, paint
   a line wide leaving the back line, or ending on the row's entrance line with
   asphalt past it, gives those corners (one edge seen is enough beside a car,
   the other a line width over).
6. Inner corners: a back corner where a separator's inner edge meets the back
   line's inner edge, an entrance corner where the separator's inner edge
   ends. Edges are refined to sub-pixel by fitting a line to the gradient
   peaks across the edge (parabola on the steepest sample), counting only
   samples where paint meets asphalt or the paint is a whole line wide (a
   parked car's body over part of a line shows the car's edge there); an edge
   hidden that way is taken as its line's other edge one line width over (the
   lot's line width: the median of the frame's lines). The separator's end is
   where the intensity inside the paint falls through the halfway level for
   good; a row's entrances lie on one line (straight in the image, not at one
   pixel depth from the back line: perspective), so an end short of it is worn
   paint, and that separator's entrance corners are where its inner edges cross
   the line (worn-through paint bridged). A corner is reported only where its lines are
   seen up to it: a corner at the image border, under the car or past a worn
   end is left out, and the spot keeps its other corners.

Corner numbering (skygraph.frontend.types.SpotObservation): 0 entrance-left,
1 entrance-right, 2 back-right, 3 back-left, as a driver entering the spot
sees them. The working image is a nadir view whose (u, v) pixels show the
ground mirrored (v runs down), so the driver's left of an image direction
(du, dv) is (dv, -du).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from skygraph.frontend.preprocess import Preprocessed


@dataclass(frozen=True)
class SpotGeometry:
    """The lot's painted layout, metres."""

    width_m: float = 2.5
    """Separator centre line to separator centre line."""
    depth_m: float = 5.0
    """The separators' free (entrance) ends to the back line's centre line."""
    line_width_m: float = 0.11
    """Nominal paint width (each line's own width is measured)."""

    def __post_init__(self):
        if not (1.5 <= self.width_m <= 6.0 and 3.0 <= self.depth_m <= 10.0):
            raise ValueError(f"spot size: expected 1.5..6 x 3..10 metres, got {self.width_m} x {self.depth_m}")
        if not 0.03 <= self.line_width_m <= 0.4:
            raise ValueError(f"line_width_m: expected 0.03..0.4 metres, got {self.line_width_m}")

    @property
    def inner_width_m(self) -> float:
        """Between the inner edges of a spot's two separators."""
        return self.width_m - self.line_width_m

    @property
    def inner_depth_m(self) -> float:
        """From the entrance to the back line's inner edge."""
        return self.depth_m - self.line_width_m / 2


@dataclass(frozen=True)
class SpotDetectorConfig:
    geometry: SpotGeometry = field(default_factory=SpotGeometry)
    min_segment_m: float = 0.25
    """FastLineDetector segments shorter than this on the ground are dropped."""
    canny_thresholds: tuple[float, float] = (40.0, 80.0)
    """FastLineDetector's Canny hysteresis thresholds (on the enhanced image)."""
    min_contrast: float = 12.0
    """Paint at least this many gray levels (smooth image) above the asphalt beside it."""
    angle_tolerance_deg: float = 3.0
    """Segments this far off the lot's two directions are not lines of the lot."""
    join_offset_m: float = 0.04
    """Collinear segments: endpoints within this of the joined line (at least 1.5 px)."""
    max_gap_m: float = 1.0
    """Longest break in a line's paint that is joined over (larger when the car hides it)."""
    line_width_range_m: tuple[float, float] = (0.05, 0.25)
    """A painted line's width, from its two edges."""
    min_paint_fraction: float = 0.3
    """Share of a line's centre line the threshold must call paint."""
    size_tolerance_m: float = 0.35
    """The rectangle filter: spot width and depth within this of the nominal size."""
    entrance_tolerance_m: float = 0.2
    """A separator's free end is an entrance corner when it lies within this of
    one spot depth from the back line (a worn end falls short of it)."""
    entrance_consistency_m: float = 0.05
    """With three or more entrances on a back line, one farther than this from their
    median depth is a worn end, not a corner."""
    min_separator_m: float = 0.4
    """A separator is seen over at least this length (a car's trim is shorter)."""
    end_search_m: float = 1.5
    """A separator that ends up to this short of its entrance is followed along
    its line for faint paint (an undetected last piece)."""
    entrance_bridge_m: float = 1.0
    """A separator whose paint stops up to this short of its row's entrance line (the
    line through the other separators' ends) still has its entrance corners, where its
    inner edges cross that line (paint worn through at the end)."""
    junction_gap_m: float = 0.5
    """A separator seen up to this short of the back line still meets it (a worn
    or faint last piece of paint): its back corners are where the edges meet. At
    1.0 m a separator that truly ends short of the back line got back corners 0.3 m
    off (tests/test_parking_merge.py's flight b)."""
    refine: bool = True
    """Sub-pixel edge fits (else the joined FastLineDetector lines)."""

    def __post_init__(self):
        lo, hi = self.line_width_range_m
        checks = (
            ("min_segment_m", self.min_segment_m > 0, "> 0"),
            ("min_contrast", self.min_contrast >= 0, ">= 0"),
            ("angle_tolerance_deg", 0 < self.angle_tolerance_deg < 20, "0..20 degrees"),
            ("join_offset_m", self.join_offset_m > 0, "> 0"),
            ("max_gap_m", self.max_gap_m >= 0, ">= 0"),
            ("line_width_range_m", 0 < lo < hi, "0 < min < max"),
            ("min_paint_fraction", 0 <= self.min_paint_fraction <= 1, "0..1"),
            ("size_tolerance_m", self.size_tolerance_m > 0, "> 0"),
            ("entrance_tolerance_m", self.entrance_tolerance_m > 0, "> 0"),
            ("junction_gap_m", self.junction_gap_m >= 0, ">= 0"),
            ("end_search_m", self.end_search_m >= 0, ">= 0"),
            ("entrance_bridge_m", self.entrance_bridge_m >= 0, ">= 0"),
            ("min_separator_m", self.min_separator_m >= 0, ">= 0"),
            ("entrance_consistency_m", self.entrance_consistency_m > 0, "> 0"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class DetectedSpot:
    """One spot's visible inner corners in one frame (no id yet), working pixels."""

    corner_index: tuple[int, ...]
    """Corners 0..3 seen, in the order of corners_px."""
    corners_px: np.ndarray
    """Kx2 working pixels (undistorted)."""
    outline_px: np.ndarray
    """4x2: all four corners, those not seen completed from the nominal size (for tracking)."""
    separators: int
    """2 when both separators were found, 1 for a spot beside a lone separator."""

    @property
    def centre_px(self) -> np.ndarray:
        return self.outline_px.mean(axis=0)


@dataclass(frozen=True, eq=False)
class SpotDetections:
    """What one frame gave, with the counts of each stage (for diagnostics)."""

    spots: tuple[DetectedSpot, ...]
    segments: int
    edge_lines: int
    stripes: int
    separators: int
    lot_angle_deg: float | None
    """The lot's direction in the image (mod 90 degrees), None when no line was found."""
    stripe_lines_px: tuple[np.ndarray, ...] = ()
    """Each painted line's centre segment (2x2 working pixels), for annotation."""


# ---------------------------------------------------------------------------
# small geometry


@dataclass(eq=False)
class _Edge:
    """A straight edge of paint: points p + t d, outward normal o (paint on the -o side)."""

    p: np.ndarray
    d: np.ndarray
    o: np.ndarray
    t0: float
    t1: float
    support_px: float
    contrast: float
    family: int
    refined: bool = False

    def at(self, t: float) -> np.ndarray:
        return self.p + t * self.d

    def t_of(self, x: np.ndarray) -> float:
        return float((np.asarray(x) - self.p) @ self.d)

    def offset(self, x: np.ndarray) -> float:
        """Signed distance of x from the edge, positive on the asphalt side."""
        return float((np.asarray(x) - self.p) @ self.o)


@dataclass(eq=False)
class _Stripe:
    a: _Edge
    b: _Edge
    centre_p: np.ndarray
    d: np.ndarray
    t0: float
    t1: float
    width_px: float
    family: int

    def at(self, t: float) -> np.ndarray:
        return self.centre_p + t * self.d

    def t_of(self, x) -> float:
        return float((np.asarray(x) - self.centre_p) @ self.d)

    def ends(self) -> tuple[np.ndarray, np.ndarray]:
        return self.at(self.t0), self.at(self.t1)


@dataclass(eq=False)
class _Attachment:
    separator: _Stripe
    back: _Stripe
    inner: _Edge
    """The back line's edge facing the spots."""
    position: float
    """Where the separator's centre line meets the inner edge, along the back line's direction."""
    back_reached: bool
    entrance_t: float | None
    """The free end along the separator's direction, when it lies one spot depth out."""
    toward_back: np.ndarray
    """Unit image direction from the entrance to the back line."""
    entrance_line: tuple[np.ndarray, np.ndarray] | None = None
    """(point, unit direction): the row's entrance line, where this separator's own end
    is worn short of it (the corner is where its inner edge crosses that line)."""
    entrance_stub: tuple[tuple[np.ndarray, np.ndarray], ...] | None = None
    """((outward normal, entrance corner) per edge): the last piece of a separator a
    parked car otherwise hides, measured where it ends on the row's entrance line."""


def _intersect(p1, d1, p2, d2) -> np.ndarray | None:
    A = np.column_stack([d1, -d2])
    if abs(np.linalg.det(A)) < 1e-9:
        return None
    s, _ = np.linalg.solve(A, np.asarray(p2) - np.asarray(p1))
    return np.asarray(p1) + s * np.asarray(d1)


def _sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a gray image at Nx2 (u, v) points (OpenCV pixel centres)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 2)
    n = len(pts)
    if not n:
        return np.zeros(0)
    # remap wants maps under 32767 rows and columns: lay the points out in rows of 1024.
    cols = min(n, 1024)
    rows = -(-n // cols)
    grid = np.zeros((rows * cols, 2), np.float32)
    grid[:n] = pts
    grid = grid.reshape(rows, cols, 2)
    out = cv2.remap(image, grid[:, :, 0].copy(), grid[:, :, 1].copy(), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n].astype(np.float64)


def _usable_at(ground: Preprocessed, points: np.ndarray) -> np.ndarray:
    h, w = ground.usable.shape
    pts = np.round(np.asarray(points, dtype=np.float64).reshape(-1, 2)).astype(int)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    result = np.zeros(len(pts), dtype=bool)
    result[inside] = ground.usable[pts[inside, 1], pts[inside, 0]] > 0
    return result


# ---------------------------------------------------------------------------
# the stages


def detect_spots(ground: Preprocessed, config: SpotDetectorConfig = SpotDetectorConfig()) -> SpotDetections:
    """Every spot whose corners can be seen in a pre-processed working image (see the module docstring)."""
    px = 1.0 / ground.gsd_m  # working pixels per metre
    segments = _segments(ground, config, px)
    edges, angle = _oriented_edges(ground, segments, config, px)
    lines = _join(ground, edges, config, px)
    stripes = _consistent_width(_stripes(ground, lines, config, px))
    widths = [st.width_px for st in stripes if st.b.support_px > 0]
    line_px = float(np.median(widths)) if widths else config.geometry.line_width_m * px
    asphalt = _asphalt(ground)  # a median over the frame: once, for every stage
    attachments = _roots(ground, _attach(ground, stripes, config, px, asphalt), config, px, line_px, asphalt)
    free = _free_separators(ground, stripes, attachments, config, px, asphalt)
    spots = _spots(ground, attachments, free, config, px, line_px, asphalt)
    return SpotDetections(tuple(spots), len(segments), len(lines), len(stripes), len(attachments) + len(free),
                          None if angle is None else math.degrees(angle),
                          tuple(np.array(s.ends()) for s in stripes))


def _segments(ground: Preprocessed, config: SpotDetectorConfig, px: float) -> np.ndarray:
    length = max(8, int(round(config.min_segment_m * px)))
    low, high = config.canny_thresholds
    detector = cv2.ximgproc.createFastLineDetector(length, 1.414, float(low), float(high), 3, False)
    found = detector.detect(ground.enhanced)
    if found is None:
        return np.zeros((0, 4))
    segments = found.reshape(-1, 4).astype(np.float64)
    middle = (segments[:, :2] + segments[:, 2:]) / 2
    return segments[_usable_at(ground, middle)]


def _oriented_edges(ground: Preprocessed, segments: np.ndarray, config: SpotDetectorConfig, px: float):
    """Edges with paint on one side, in the lot's two directions; and that direction (rad, mod pi/2)."""
    if not len(segments):
        return [], None
    p1, p2 = segments[:, :2], segments[:, 2:]
    vec = p2 - p1
    length = np.linalg.norm(vec, axis=1)
    d = vec / length[:, None]
    n = np.column_stack([-d[:, 1], d[:, 0]])
    off = float(np.clip(0.35 * config.geometry.line_width_m * px, 1.2, 4.0))
    fractions = np.array([0.25, 0.5, 0.75])
    along = p1[:, None, :] + fractions[None, :, None] * vec[:, None, :]
    plus = _sample(ground.smooth, (along + off * n[:, None, :]).reshape(-1, 2)).reshape(-1, 3).mean(axis=1)
    minus = _sample(ground.smooth, (along - off * n[:, None, :]).reshape(-1, 2)).reshape(-1, 3).mean(axis=1)
    contrast = np.abs(plus - minus)
    keep = contrast >= config.min_contrast
    if not keep.any():
        return [], None
    # Paint on the brighter side: the outward normal points to the darker one.
    o = np.where((plus > minus)[:, None], -n, n)

    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), math.pi / 2)
    weights = np.where(keep, length * contrast, 0.0)
    bins = 90
    histogram = np.bincount(np.floor(phi / (math.pi / 2) * bins).astype(int) % bins, weights=weights, minlength=bins)
    smoothed = histogram + np.roll(histogram, 1) + np.roll(histogram, -1)
    peak = (np.argmax(smoothed) + 0.5) * (math.pi / 2) / bins
    # Circular mean about the peak of the nearby directions (period pi/2).
    delta = np.mod(phi - peak + math.pi / 4, math.pi / 2) - math.pi / 4
    near = keep & (np.abs(delta) < math.radians(3.0))
    angle = float(peak + np.average(delta[near], weights=weights[near])) if near.any() else float(peak)

    tol = math.radians(config.angle_tolerance_deg)
    direction = np.mod(np.arctan2(d[:, 1], d[:, 0]) - angle, math.pi)  # 0 or pi: family 0; pi/2: family 1
    off0 = np.minimum(direction, math.pi - direction)
    off1 = np.abs(direction - math.pi / 2)
    edges = []
    for k in np.flatnonzero(keep):
        family = 0 if off0[k] < tol else 1 if off1[k] < tol else -1
        if family < 0:
            continue
        edges.append(_Edge(p1[k].copy(), d[k].copy(), o[k].copy(), 0.0, float(length[k]), float(length[k]),
                           float(contrast[k]), family))
    return edges, angle


def _join(ground: Preprocessed, edges: list[_Edge], config: SpotDetectorConfig, px: float) -> list[_Edge]:
    """Collinear edges of one side of paint joined into lines, split where the paint breaks for too long."""
    tol = max(1.5, config.join_offset_m * px)
    max_gap = config.max_gap_m * px
    lines: list[_Edge] = []
    for family in (0, 1):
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
            for _ in range(3):
                dist = np.abs((ends - p[None, None, :]) @ o)  # N x 2
                same_side = normals @ o > 0.9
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
                if lo[k] - run_hi > max_gap and not _gap_hidden(ground, p, d, run_hi, lo[k]):
                    lines.append(_Edge(p.copy(), d.copy(), o.copy(), float(run_lo), float(run_hi), run_support,
                                       float(np.mean(run_contrast)), family))
                    run_lo, run_support, run_contrast = lo[k], 0.0, []
                run_hi = max(run_hi, hi[k])
                run_support += float(lengths[group[k]])
                run_contrast.append(members[group[k]].contrast)
            lines.append(_Edge(p.copy(), d.copy(), o.copy(), float(run_lo), float(run_hi), run_support,
                               float(np.mean(run_contrast)), family))
    return [line for line in lines if line.t1 - line.t0 >= config.min_segment_m * px]


def _gap_hidden(ground: Preprocessed, p, d, t_from: float, t_to: float) -> bool:
    """Whether most of a gap along a line lies where the image shows nothing (the car, the border)."""
    steps = max(2, int(t_to - t_from))
    t = np.linspace(t_from, t_to, steps)
    points = p[None, :] + t[:, None] * d[None, :]
    return float(np.mean(~_usable_at(ground, points))) >= 0.5


def _stripes(ground: Preprocessed, lines: list[_Edge], config: SpotDetectorConfig, px: float) -> list[_Stripe]:
    lo_w, hi_w = (w * px for w in config.line_width_range_m)
    lo_w = max(lo_w, 1.0)
    nominal = config.geometry.line_width_m * px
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
        stripe = _Stripe(a, b, centre, d, float(min(ts)), float(max(ts)), float(width), a.family)
        if _paint_fraction(ground, stripe) < config.min_paint_fraction:
            continue
        taken.update((i, j))
        stripes.append(stripe)
    # A line with one edge against the masked car: its other edge assumed a nominal width away.
    for i, a in enumerate(lines):
        if i in taken or not _partner_hidden(ground, a, nominal):
            continue
        b = _Edge(a.p - nominal * a.o, a.d.copy(), -a.o, a.t0, a.t1, 0.0, a.contrast, a.family)
        stripe = _Stripe(a, b, a.p - 0.5 * nominal * a.o, a.d.copy(), a.t0, a.t1, float(nominal), a.family)
        probe = _Stripe(a, b, a.p - min(0.3 * nominal, 1.5) * a.o, a.d, a.t0, a.t1, float(nominal), a.family)
        if _paint_fraction(ground, probe) >= config.min_paint_fraction:
            stripes.append(stripe)
    return stripes


def _consistent_width(stripes: list[_Stripe]) -> list[_Stripe]:
    """The lot's lines share one width: a stripe much wider than the frame's median
    (a car's trim, a window frame, the kerb) is not one of them. Narrower ones stay:
    a parked car's body may cover part of a line's width."""
    measured = [s.width_px for s in stripes if s.b.support_px > 0]
    if len(measured) < 3:
        return stripes
    typical = float(np.median(measured))
    return [s for s in stripes if s.width_px <= typical + max(1.0, 0.3 * typical)]


def _partner_hidden(ground: Preprocessed, edge: _Edge, nominal_px: float) -> bool:
    """Whether most of the line's far side (a nominal width into the paint) is masked,
    or so close to the border of the view that no edge can be found there (the
    line detector's gradients need a few pixels of picture beyond an edge)."""
    t = np.linspace(edge.t0, edge.t1, max(2, int(edge.t1 - edge.t0)))
    far = edge.p[None, :] + t[:, None] * edge.d[None, :] - (nominal_px + 3.0) * edge.o[None, :]
    return float(np.mean(~_usable_at(ground, far))) >= 0.5


def _paint_fraction(ground: Preprocessed, stripe: _Stripe) -> float:
    steps = max(2, int(stripe.t1 - stripe.t0))
    t = np.linspace(stripe.t0, stripe.t1, steps)
    points = np.round(stripe.centre_p[None, :] + t[:, None] * stripe.d[None, :]).astype(int)
    h, w = ground.binary.shape
    inside = (points[:, 0] >= 0) & (points[:, 0] < w) & (points[:, 1] >= 0) & (points[:, 1] < h)
    if not inside.any():
        return 0.0
    values = ground.binary[points[inside, 1], points[inside, 0]] > 0
    usable = ground.usable[points[inside, 1], points[inside, 0]] > 0
    return float(values[usable].mean()) if usable.any() else 0.0


def _attach(ground: Preprocessed, stripes: list[_Stripe], config: SpotDetectorConfig, px: float,
            asphalt: float) -> list[_Attachment]:
    """Separators: stripes that meet a perpendicular back line's inner edge, or end one
    spot depth from it; at most one per spot width along a back line, and only on
    back lines that carry two of them (or one seen from end to end)."""
    g = config.geometry
    depth = g.inner_depth_m * px
    entrance_tol = config.entrance_tolerance_m * px
    junction_gap = config.junction_gap_m * px + 1.0
    reach_tol = 0.5 * g.width_m * px  # a back line may end (worn, out of view) this far short of a separator
    search = config.end_search_m * px
    found = []
    min_separator = config.min_separator_m * px
    for s in stripes:
        if s.t1 - s.t0 < min_separator:
            continue
        best = None
        middle = s.at((s.t0 + s.t1) / 2)
        for b in stripes:
            if b.family == s.family:
                continue
            # The back line's edge facing the separator's body.
            inner = b.a if b.a.offset(middle) > 0 else b.b
            if inner.offset(middle) <= 0:
                continue
            cross = _intersect(s.centre_p, s.d, inner.p, inner.d)
            if cross is None:
                continue
            position = b.t_of(cross)
            if not (b.t0 - reach_tol <= position <= b.t1 + reach_tol):
                continue
            ends = [s.at(s.t0), s.at(s.t1)]
            offsets = [inner.offset(e) for e in ends]
            near, far = (0, 1) if offsets[0] < offsets[1] else (1, 0)
            d_near, d_far = offsets[near], offsets[far]
            if d_near < -junction_gap - s.width_px:
                continue
            sign = 1.0 if far == 1 else -1.0
            overlong = None
            if d_far > depth + entrance_tol:
                if d_near > junction_gap:
                    continue  # not from the back line to the entrance: another row's line
                # Joined on past the entrance (a stain's or a shadow's edge in line with the
                # paint's): it is a separator if its paint ends where the entrance belongs.
                t_near = s.t0 if near == 0 else s.t1
                t_inside = t_near + sign * (depth - 0.5 * px - d_near)
                t_found = _line_end(ground, s, t_inside, sign, t_inside + sign * (0.5 * px + entrance_tol + 2.0),
                                    config.max_gap_m * px)
                if abs(inner.offset(s.at(t_found)) - depth) > entrance_tol:
                    continue
                # Nothing light past that end (a parked car's body along the line is).
                t_past = t_found + sign * np.arange(max(3.0, 0.1 * px), 0.5 * px, 1.0)
                past = s.centre_p[None, :] + t_past[:, None] * s.d[None, :]
                if not np.isfinite(asphalt) or float(np.median(_sample(ground.smooth, past))) > asphalt + 15.0:
                    continue
                overlong = t_found
            back_reached = d_near <= junction_gap and bool(_usable_at(ground, cross[None, :])[0])
            entrance_t = None
            if overlong is not None:
                entrance_t = overlong
            elif d_far >= depth - search:
                # Faint or broken paint may carry the line on to where its end belongs.
                t_far = s.t1 if far == 1 else s.t0
                t_found = _line_end(ground, s, t_far, sign, t_far + sign * (depth - d_far + entrance_tol + 2.0),
                                    config.max_gap_m * px)
                end = s.at(t_found)
                beyond = end + max(3.0, 0.15 * px) * sign * s.d
                # An end where the view stops (image border, the car) is no entrance.
                if abs(inner.offset(end) - depth) <= entrance_tol and _usable_at(ground, beyond[None, :])[0]:
                    entrance_t = t_found
            if not (back_reached or entrance_t is not None):
                continue
            if best is None or abs(d_near) < best[0]:
                best = (abs(d_near), _Attachment(s, b, inner, float(position), bool(back_reached), entrance_t,
                                                 -inner.o))
        if best is not None:
            found.append(best[1])
    return _suppress(ground, _merge_back_lines(found, px), g.width_m * px,
                     max(1.5, config.entrance_consistency_m * px), config.size_tolerance_m * px,
                     config.entrance_bridge_m * px)


def _free_separators(ground: Preprocessed, stripes: list[_Stripe], attachments: list[_Attachment],
                     config: SpotDetectorConfig, px: float,
                     asphalt: float) -> list[tuple[_Attachment, tuple[int, ...]]]:
    """Separators whose back line is not seen (out of view, under a parked car): a
    stripe of the separators' direction with a free end (paint stopping on asphalt in
    view) on the line of another separator's entrance, a whole number of spot widths
    along it. Each comes with the sides (+1, -1 along the row) that have a spot: a
    neighbour one width over, or that place out of view (room for a spot)."""
    if not attachments:
        return []  # which way the separators run is known only from a back line
    g = config.geometry
    family = attachments[0].separator.family
    used = {id(a.separator) for a in attachments}
    width = g.width_m * px
    lattice = config.size_tolerance_m * px
    min_separator = max(config.min_separator_m, 2.0 * config.min_segment_m) * px
    out_px = max(3.0, 0.15 * px)
    candidates: list[_Attachment] = []
    for s in stripes:
        if s.family != family or id(s) in used or s.t1 - s.t0 < min_separator:
            continue
        if any(_beside(s, a.separator, 0.5 * width) for a in attachments):
            continue  # a car's edge along a separator found with its back line
        free_ends = []
        for t_end, sign in ((s.t1, 1.0), (s.t0, -1.0)):
            # Faint paint carries the line on a little (no further: an end that wanders
            # over asphalt could land on any row's line).
            t_found = _line_end(ground, s, t_end, sign, t_end + sign * 0.3 * px, 0.1 * px)
            end = s.at(t_found)
            if not _usable_at(ground, (end + out_px * sign * s.d)[None, :])[0]:
                continue  # the view stops there, not the paint
            if not _on_asphalt(ground, s, end, sign, asphalt, px):
                continue  # a light line on a car's body (its windscreen's edge, a trim)
            toward_back = -sign * s.d
            free_ends.append(_Attachment(s, None, None, 0.0, False, float(t_found), toward_back))
        candidates += free_ends
    if not candidates:
        return []
    known = [a for a in attachments if a.entrance_t is not None]
    ends = {id(a): _entrance_point(ground, a) for a in candidates + known}
    consistency = max(1.5, config.entrance_consistency_m * px)
    accepted = []
    for a in candidates:
        toward = a.toward_back
        across = np.array([-toward[1], toward[0]])
        here = ends[id(a)]
        partners = []  # (spot widths along the row, end point)
        for b in candidates + known:
            if b is a or b.separator is a.separator or b.toward_back @ toward < math.cos(math.radians(5.0)):
                continue
            along = float((ends[id(b)] - here) @ across)
            k = round(along / width)
            if k != 0 and abs(along - k * width) <= lattice:
                partners.append((k, ends[id(b)]))
        if not _on_entrance_line(here, toward, partners, consistency):
            continue
        steps = [k for k, _ in partners]
        sides = []
        for side in (-1, 1):
            # Where the neighbour's entrance would be: seen, and no separator found there, is
            # the end of the row.
            neighbour = here + side * width * across + np.array([[0.0], [0.3 * px]]) * toward[None, :]
            if side in steps or not _usable_at(ground, neighbour).all():
                sides.append(side)
        if sides:
            accepted.append((a, tuple(sides)))
    return accepted


def _beside(a: _Stripe, b: _Stripe, distance_px: float) -> bool:
    """Whether two stripes of one direction run side by side closer than `distance_px`."""
    mid = a.at(0.5 * (a.t0 + a.t1))
    normal = np.array([-b.d[1], b.d[0]])
    if abs(float((mid - b.centre_p) @ normal)) >= distance_px:
        return False
    lo, hi = sorted((b.t_of(a.at(a.t0)), b.t_of(a.at(a.t1))))
    return min(hi, b.t1) - max(lo, b.t0) > 0


def _on_entrance_line(end: np.ndarray, toward: np.ndarray, partners, consistency_px: float) -> bool:
    """Whether a separator's free end lies on the row's entrance line: within
    `consistency_px` of the line through two other separators' ends (perspective
    keeps it straight in the image), or, beside a single neighbour one spot width over,
    at its depth (a pixel of perspective allowed)."""
    for i, (k_i, p_i) in enumerate(partners):
        for k_j, p_j in partners[i + 1:]:
            if k_i == k_j:
                continue
            d = (p_j - p_i) / np.linalg.norm(p_j - p_i)
            if abs(float(d @ toward)) > math.sin(math.radians(5.0)):
                continue
            if abs(float((end - p_i) @ np.array([-d[1], d[0]]))) <= consistency_px:
                return True
    return any(abs(k) == 1 and abs(float((p - end) @ toward)) <= consistency_px + 1.0 for k, p in partners)


def _on_asphalt(ground: Preprocessed, stripe: _Stripe, end: np.ndarray, sign: float, asphalt: float,
                px: float, tolerance: float = 20.0) -> bool:
    """Whether a line ending at `end` (running on along sign * stripe.d) is paint on
    asphalt: the ground (gray level `asphalt`) lies beyond its end, into the aisle, and
    along at least one of its sides; a light line on a parked car's body has the car
    round it."""
    if not np.isfinite(asphalt):
        return False
    t = np.arange(max(3.0, 0.1 * px), 0.5 * px, 1.0)
    beyond = end[None, :] + sign * t[:, None] * stripe.d[None, :]
    usable = _usable_at(ground, beyond)
    if usable.sum() < 0.5 * len(t) or abs(float(np.median(_sample(ground.smooth, beyond[usable]))) - asphalt) > tolerance:
        return False
    normal = np.array([-stripe.d[1], stripe.d[0]])
    along = np.linspace(stripe.t0, stripe.t1, max(5, int((stripe.t1 - stripe.t0) / 2.0)))
    base = stripe.centre_p[None, :] + along[:, None] * stripe.d[None, :]
    off = 0.5 * stripe.width_px + max(3.0, 0.15 * px)
    sides = [base + side * off * normal[None, :] for side in (-1.0, 1.0)]
    usable = [_usable_at(ground, points) for points in sides]
    if min(u.mean() for u in usable) < 0.5:
        return False  # along the border of the view: no telling what it is
    return any(np.mean(np.abs(_sample(ground.smooth, points[u]) - asphalt) <= tolerance) >= 0.5
               for points, u in zip(sides, usable))


def _merge_back_lines(attachments: list[_Attachment], px: float) -> list[_Attachment]:
    """One back line per row: stripes of it found apart (a parked car over it splits
    its edges for longer than a gap is joined) are one line if their inner edges
    are; each attachment's position is then measured along that line."""
    backs: list[_Stripe] = []
    for a in attachments:
        if all(a.back is not b for b in backs):
            backs.append(a.back)
    inner_of = {id(a.back): a.inner for a in attachments}
    group = list(range(len(backs)))
    tol = max(2.0, 0.05 * px)
    for i, bi in enumerate(backs):
        for j in range(i + 1, len(backs)):
            ei, ej = inner_of[id(bi)], inner_of[id(backs[j])]
            if abs(ei.d @ ej.d) < math.cos(math.radians(2.0)) or ei.o @ ej.o < 0:
                continue
            if max(abs(ei.offset(ej.at(ej.t0))), abs(ei.offset(ej.at(ej.t1)))) <= tol:
                root_i, root_j = _root(group, i), _root(group, j)
                group[max(root_i, root_j)] = min(root_i, root_j)
    merged: dict[int, _Stripe] = {}
    for i, b in enumerate(backs):
        root = _root(group, i)
        if root == i:
            members = [backs[k] for k in range(len(backs)) if _root(group, k) == root]
            if len(members) == 1:
                merged[root] = b
                continue
            ts = [(m.at(t) - b.centre_p) @ b.d for m in members for t in (m.t0, m.t1)]
            merged[root] = _Stripe(b.a, b.b, b.centre_p, b.d, float(min(ts)), float(max(ts)), b.width_px, b.family)
    out = []
    for a in attachments:
        back = merged[_root(group, backs.index(a.back))]
        if back is a.back:
            out.append(a)
            continue
        junction = a.back.at(a.position)
        out.append(_Attachment(a.separator, back, a.inner, float((junction - back.centre_p) @ back.d), a.back_reached,
                               a.entrance_t, a.toward_back))
    return out


def _root(group: list[int], i: int) -> int:
    while group[i] != i:
        i = group[i]
    return i


def _on_lattice(group: list[_Attachment], width_px: float, tolerance_px: float) -> list[_Attachment]:
    """A row's separators stand whole spot widths apart: of the candidates on one back
    line, the best per place on the lattice most of them share (a car's edge beside a
    line, where the line itself is seen too, loses to the line: it is off the lattice,
    or farther from its place), those off it dropped; any that stand closer than half a
    spot width otherwise the best of them."""
    ranked = sorted(group, key=_quality, reverse=True)
    if len(group) < 3:
        chosen: list[_Attachment] = []
        for a in ranked:
            if all(abs(a.position - c.position) >= 0.5 * width_px for c in chosen):
                chosen.append(a)
        return chosen
    positions = np.array([a.position for a in group])
    best = None
    for reference in positions:
        steps = np.round((positions - reference) / width_px)
        residual = np.abs(positions - reference - steps * width_px)
        inliers = residual <= tolerance_px
        score = (len(set(steps[inliers].tolist())), int(inliers.sum()), -float(residual[inliers].sum()))
        if best is None or score > best[0]:
            best = (score, reference, inliers)
    _, reference, inliers = best
    steps = np.round((positions - reference) / width_px)
    phase = reference + float(np.median(positions[inliers] - reference - steps[inliers] * width_px))
    residual = np.abs(positions - phase - steps * width_px)
    slots: dict[int, int] = {}
    for i in np.flatnonzero(inliers):
        k = int(steps[i])
        j = slots.get(k)
        if j is None or (_quality(group[i]) // 1, -residual[i]) > (_quality(group[j]) // 1, -residual[j]):
            slots[k] = i
    return [group[i] for i in sorted(slots.values())]


def _entrance_point(ground: Preprocessed, a: _Attachment) -> np.ndarray:
    """The separator's free end on its centre line, refined along one of its edges."""
    stripe = a.separator
    sign = 1.0 if stripe.d @ (-a.toward_back) > 0 else -1.0
    edge = stripe.a
    t_end = _refine_end(ground, edge, edge.t_of(stripe.at(a.entrance_t)), edge.d @ stripe.d * sign, stripe.width_px)
    return stripe.at(stripe.t_of(edge.at(t_end)))


def _entrance_line(ground: Preprocessed, chosen: list[_Attachment], consistency_px: float):
    """A row's entrances lie on one straight line in the image (the aisle's edge; not
    at one depth from the back line: the view's perspective changes the spot depth in
    pixels along a row). With three or more, the line most ends lie on, and ends
    farther than `consistency_px` off it lose their entrance (worn paint, not a corner);
    the line (point, unit direction) through two or more ends, else None."""
    with_entrance = [a for a in chosen if a.entrance_t is not None]
    if len(with_entrance) < 2:
        return None
    ends = np.array([_entrance_point(ground, a) for a in with_entrance])
    toward = with_entrance[0].toward_back
    across = np.array([-toward[1], toward[0]])
    inliers = np.ones(len(ends), dtype=bool)
    if len(ends) >= 3:
        best = None
        for i in range(len(ends)):
            for j in range(i + 1, len(ends)):
                d = ends[j] - ends[i]
                d = d / np.linalg.norm(d)
                o = np.array([-d[1], d[0]])
                if abs(float(d @ toward)) > math.sin(math.radians(5.0)):
                    continue
                o = o if o @ toward > 0 else -o
                signed = (ends - ends[i]) @ o  # > 0: short of the line, towards the back
                residual = np.abs(signed)
                inlier = residual <= consistency_px
                # Wear only shortens a line: a line with ends beyond it is the wrong one.
                score = (int(np.sum(inlier)), -int(np.sum(~inlier & (signed < 0))),
                         -float(np.sum(np.minimum(residual, consistency_px))))
                if best is None or score > best[0]:
                    best = (score, inlier)
        if best is None:
            return None
        inliers = best[1]
    else:
        # Two ends a row apart differ in depth by a pixel or so of perspective; more, and
        # the shorter is worn (wear only ever shortens a line).
        depths = np.array([a.inner.offset(e) for a, e in zip(with_entrance, ends)])
        if abs(depths[0] - depths[1]) > consistency_px:
            inliers = depths > depths.min()
    for a, keep in zip(with_entrance, inliers):
        if not keep:
            a.entrance_t = None
    if inliers.sum() < 2:
        return None
    p, d, _ = _robust_line(ends, inliers, across) if inliers.sum() >= 5 else _line_through(ends[inliers], across)
    # The aisle's edge runs across the separators.
    if abs(float(d @ with_entrance[0].toward_back)) > math.sin(math.radians(5.0)):
        return None
    return p, d


def _line_through(points: np.ndarray, direction: np.ndarray):
    p = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - p, full_matrices=False)
    d = vt[0] if vt[0] @ direction > 0 else -vt[0]
    return p, d, 0.0


def _bridge_entrances(ground: Preprocessed, chosen: list[_Attachment], line, reach_px: float) -> None:
    """Separators whose paint stops short of the row's entrance line (worn through at
    the end, up to `reach_px`): their entrance is where the line crosses them, when
    that point is in view."""
    p, d = line
    for a in chosen:
        if a.entrance_t is not None:
            continue
        stripe = a.separator
        cross = _intersect(stripe.centre_p, stripe.d, p, d)
        if cross is None:
            continue
        ends = [stripe.at(stripe.t0), stripe.at(stripe.t1)]
        far = min(ends, key=lambda e: float((e - cross) @ a.toward_back))  # the end nearer the entrance
        short = float((far - cross) @ a.toward_back)
        if not (-2.0 <= short <= reach_px):
            continue
        beyond = cross - max(3.0, 0.5 * stripe.width_px) * a.toward_back
        if _usable_at(ground, np.array([cross, beyond])).all():
            a.entrance_line = line


def _quality(a: _Attachment) -> float:
    return 2.0 * a.back_reached + 2.0 * (a.entrance_t is not None) + (a.separator.t1 - a.separator.t0) * 1e-4


def _suppress(ground: Preprocessed, attachments: list[_Attachment], width_px: float,
              consistency_px: float, lattice_px: float, bridge_px: float) -> list[_Attachment]:
    """Separators of the lot's one direction; per back line, the best of any that stand
    closer than half a spot width (a car's edge beside a line), those on the row's
    lattice of spot widths; back lines with a single separator only when it is seen
    from its entrance to the back line."""
    kept = []
    # Every separator runs one way, every back line across it: the way most
    # separators run wins (a back line's piece cut off by the border or a car can
    # pass for a separator ending on one).
    votes = np.bincount([a.separator.family for a in attachments], minlength=2)
    family = int(np.argmax(votes))
    by_back: dict[int, list[_Attachment]] = {}
    for a in attachments:
        if a.separator.family == family:
            by_back.setdefault(id(a.back), []).append(a)
    for group in by_back.values():
        chosen = _on_lattice(group, width_px, lattice_px)
        # A row's entrances lie on one line (the aisle's edge); an end short of it is
        # worn paint, not a corner, and the corner is where the line crosses the separator.
        line = _entrance_line(ground, chosen, consistency_px)
        if line is not None:
            _bridge_entrances(ground, chosen, line, bridge_px)
        if len(chosen) == 1 and not (chosen[0].back_reached and chosen[0].entrance_t is not None):
            continue
        if not any(a.back_reached for a in chosen):
            continue  # no separator meets it: a kerb, or a car's edge, not a back line
        kept += chosen
    return kept


def _asphalt(ground: Preprocessed) -> float:
    """The frame's asphalt gray level (smooth image): the median of the usable pixels not called paint."""
    ground_only = (ground.usable > 0) & (ground.binary == 0)
    return float(np.median(ground.smooth[ground_only])) if ground_only.any() else float("nan")


def _roots(ground: Preprocessed, attachments: list[_Attachment], config: SpotDetectorConfig, px: float,
           line_px: float, asphalt: float) -> list[_Attachment]:
    """Separators a parked car hides but for their root at the back line or their last
    piece at the entrance line; their corners are there all the same. Per back line:
    a separator that stops short of it (up to `junction_gap_m` plus a spot's quarter
    width, the car over the gap) meets it if its own root is seen there; and at each
    place on the row's lattice of spot widths (fitted to the separators seen at the
    back line, up to four places past its seen ends) where none was seen there, a
    root within 0.1 m of the place is a separator of its own (its back corners), and
    so is a last piece (its entrance corners, see _entrance_stubs). A root is paint a
    line wide leaving the back line's inner edge in the separators' direction (see
    _root_at)."""
    if not config.refine or not attachments or not np.isfinite(asphalt):
        return attachments
    width = config.geometry.width_m * px
    by_back: dict[int, list[_Attachment]] = {}
    for a in attachments:
        by_back.setdefault(id(a.back), []).append(a)
    out = list(attachments)
    for group in by_back.values():
        back = group[0].back
        paint = _line_paint(ground, back)
        for a in group:
            if a.back_reached:
                continue
            q = _intersect(a.separator.centre_p, a.separator.d, a.inner.p, a.inner.d)
            if q is None or not _usable_at(ground, q[None, :])[0]:
                continue
            u = a.separator.d if a.separator.d @ a.toward_back < 0 else -a.separator.d
            gap = min(a.inner.offset(e) for e in a.separator.ends())
            if gap <= config.junction_gap_m * px + 0.25 * width and \
                    _root_at(ground, q, u, paint, line_px, max(1.5, 0.5 * line_px), asphalt) is not None:
                a.back_reached = True
        reached = [a for a in group if a.back_reached]
        added: list[_Attachment] = []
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
        search = max(3.0, 0.1 * px)  # the lattice places a separator to half a pixel
        # Places up to four spot widths past the back line's seen ends too: a car may
        # hide the back line there and leave a separator's entrance piece in view.
        first, last = math.floor((back.t0 - phase) / spacing) - 4, math.ceil((back.t1 - phase) / spacing) + 4
        places = range(int(first), int(last) + 1)
        for k in places if 0.8 * width <= spacing <= 1.2 * width else ():
            place = phase + k * spacing
            if np.min(np.abs(reached_at - place)) < 0.5 * spacing:
                continue
            # A separator seen only away from the back line may stand here; its root is still looked for.
            unreached_here = any(abs(a.position - place) < 0.5 * spacing for a in group)
            near = min(reached, key=lambda a: abs(a.position - place))
            inner = near.inner
            q = inner.at(inner.t_of(back.at(place)))
            u = near.separator.d if near.separator.d @ near.toward_back < 0 else -near.separator.d
            if not (back.t0 + line_px <= place <= back.t1 - line_px and _usable_at(ground, q[None, :])[0]):
                if not unreached_here:
                    empty.append((q, u, search, near))
                continue
            root = _root_at(ground, q, u, paint, line_px, search, asphalt, one_sided=True)
            if root is None:
                if not unreached_here:
                    empty.append((q, u, search, near))
                continue
            lo, hi, length = root
            v = np.array([-u[1], u[0]])
            edges = [_Edge(q + off * v, u.copy(), side * v, 0.0, length, length, 0.0, near.separator.family, True)
                     for off, side in ((lo, -1.0), (hi, 1.0))]
            centre = q + 0.5 * (lo + hi) * v
            stripe = _Stripe(edges[0], edges[1], centre, u.copy(), 0.0, length, hi - lo, near.separator.family)
            cross = _intersect(centre, u, inner.p, inner.d)
            added.append(_Attachment(stripe, back, inner, float(back.t_of(cross)), True, None, near.toward_back.copy()))
        _entrance_stubs(ground, group, added, empty, config, px, line_px, paint, asphalt)
        out += added
    return out


def _entrance_stubs(ground: Preprocessed, group: list[_Attachment], added: list[_Attachment], empty,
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
    line = _line_through(np.array([_entrance_point(ground, a) for a in with_end]), across)[:2]
    if abs(float(line[1] @ toward)) > math.sin(math.radians(5.0)):
        return
    width = config.geometry.width_m * px
    for a in group + added:
        if any(abs(b.position - a.position) < 0.5 * width and (b.entrance_t is not None or b.entrance_line is not None)
               for b in group):
            continue  # this place's entrance is seen already (a separator's own piece by it)
        if a.entrance_t is None and a.entrance_line is None:
            w = a.separator.d if a.separator.d @ a.toward_back > 0 else -a.separator.d
            a.entrance_stub = _entrance_stub(ground, a.separator.centre_p, w, line, max(2.0, 0.5 * line_px),
                                             config, px, line_px, paint, asphalt)
    for q, u, search, near in empty:
        corners = _entrance_stub(ground, q, -u, line, search, config, px, line_px, paint, asphalt)
        if corners is None:
            continue
        # The piece's edges end at its corners (only its end is measured: no length).
        edges = [_Edge(c, u.copy(), o, 0.0, 0.0, 1.0, 0.0, near.separator.family, True) for o, c in corners]
        stripe = _Stripe(edges[0], edges[1], 0.5 * (edges[0].p + edges[1].p), u.copy(), 0.0, 0.0,
                         float(np.linalg.norm(edges[1].p - edges[0].p)), near.separator.family)
        cross = _intersect(stripe.centre_p, u, near.inner.p, near.inner.d)
        added.append(_Attachment(stripe, near.back, near.inner, float(near.back.t_of(cross)), False, None,
                                 near.toward_back.copy(), entrance_stub=corners))


def _entrance_stub(ground: Preprocessed, p: np.ndarray, w: np.ndarray, line, search_px: float,
                   config: SpotDetectorConfig, px: float, line_px: float, paint: float, asphalt: float):
    """The entrance corners ((outward normal, corner) per edge) of paint a line wide
    along the line through `p` in direction `w` (towards the back line), ending on
    the entrance `line` (point, direction) with asphalt beyond; None if none does."""
    e = _intersect(p, w, line[0], line[1])
    if e is None or not _usable_at(ground, e[None, :])[0]:
        return None
    v = np.array([-w[1], w[0]])
    stub = _root_at(ground, e, w, paint, line_px, search_px, asphalt, one_sided=True)
    if stub is None:
        return None
    lo, hi, length = stub
    centre = e + 0.5 * (lo + hi) * v
    t_end = _stub_end(ground, centre, w, v, hi - lo, length, paint, asphalt)
    if t_end is None or abs(t_end) > max(1.5, config.entrance_consistency_m * px) + 1.0:
        return None
    beyond = np.arange(max(3.0, 0.1 * px), 0.5 * px, 1.0)
    past = centre[None, :] + (t_end - beyond)[:, None] * w[None, :]
    if not _usable_at(ground, past).all() or abs(float(np.median(_sample(ground.smooth, past))) - asphalt) > 20.0:
        return None  # the paint runs on, or a car stands there: not the line's end
    return (-v, e + lo * v + t_end * w), (v, e + hi * v + t_end * w)


def _stub_end(ground: Preprocessed, centre: np.ndarray, w: np.ndarray, v: np.ndarray, width_px: float,
              length_px: float, paint: float, asphalt: float) -> float | None:
    """Where paint running along -w from `centre + length_px w` ends: the last fall
    through the level halfway between the piece's own paint (at most `paint`: worn
    paint is dimmer) and `asphalt`, as an offset along w from `centre` (negative:
    past it); None if it does not end within the profile."""
    step = 0.25
    t = np.arange(length_px, -max(6.0, 3.0 * width_px), -step)
    lateral = np.array([-0.2, 0.0, 0.2]) * width_px
    points = centre[None, None, :] + t[None, :, None] * w[None, None, :] + lateral[:, None, None] * v[None, None, :]
    profile = _sample(ground.smooth, points.reshape(-1, 2)).reshape(len(lateral), len(t)).mean(axis=0)
    own = float(np.percentile(profile[t >= 1.0], 80)) if np.any(t >= 1.0) else paint
    level = asphalt + 0.5 * (min(own, paint) - asphalt)
    above = profile >= level
    falls = np.flatnonzero(above[:-1] & ~above[1:])
    for i in falls[::-1]:
        if above[i + 1:].any():
            continue
        return float(t[i] - step * (profile[i] - level) / (profile[i] - profile[i + 1]))
    return None


def _line_paint(ground: Preprocessed, line: _Stripe) -> float:
    """A painted line's gray level (smooth image): the median along its centre line where usable."""
    points = line.centre_p[None, :] + np.linspace(line.t0, line.t1, 64)[:, None] * line.d[None, :]
    usable = _usable_at(ground, points)
    return float(np.median(_sample(ground.smooth, points[usable]))) if usable.any() else float("nan")


def _root_at(ground: Preprocessed, q: np.ndarray, u: np.ndarray, paint: float, line_px: float,
             search_px: float, asphalt: float, one_sided: bool = False) -> tuple[float, float, float] | None:
    """Paint a line wide leaving `q` along `u` (a separator's root at its back line, or
    its last piece before its entrance): the offsets (along u's left normal, from q)
    of its two edges and how far along u it is seen; None where no paint a line wide
    (both its edges seen, darker beyond each) starts within 3 pixels of q and
    `search_px` of u's line through it. Each row across it is cut at the level
    halfway from asphalt to its paint's height (the lot's `paint` at most: worn paint
    is dimmer; an edge's blurred step crosses that level at the edge). With
    `one_sided` (q on the row's lattice, which places a separator to half a pixel), a
    row may show one edge only, within 1.5 pixels of where the lattice puts it, and a
    parked car's body over the rest: light paint running on into a light car, or a
    strip of paint narrower than the line against a dark one; the other edge is then
    a line width over."""
    v = np.array([-u[1], u[0]])
    if not paint - asphalt >= 20.0:
        return None
    step = 0.25
    reach = search_px + 2.0 * line_px + 3.0
    s = np.arange(-reach, reach + 1e-9, step)
    rows = np.arange(1.0, max(6.0, 2.5 * line_px) + 1e-9, 1.0)
    points = q[None, None, :] + rows[:, None, None] * u[None, None, :] + s[None, :, None] * v[None, None, :]
    profile = _sample(ground.smooth, points.reshape(-1, 2)).reshape(len(rows), len(s))
    usable = _usable_at(ground, points.reshape(-1, 2)).reshape(len(rows), len(s))
    flank = int(round(3.0 / step))
    half = 0.5 * line_px
    found = []  # (row t, lower edge, upper edge)
    near = np.abs(s) <= search_px + line_px
    past = int(2.0 / step)  # samples beyond a run's end where a dark car's body is looked for

    def dark(r: int, k: int) -> bool:
        k = min(max(k, 0), len(s) - 1)
        return bool(usable[r, k] and profile[r, k] < asphalt - 20.0)

    for r in range(len(rows)):
        # Worn paint is dimmer than the lot's: cut at half its own height, if it stands clear of the grain.
        peak = float(np.max(np.where(usable[r] & near, profile[r], -np.inf)))
        if peak - asphalt < 0.3 * (paint - asphalt):
            continue
        level = asphalt + 0.5 * (min(peak, paint) - asphalt)
        above = (profile[r] >= level) & usable[r]
        starts = np.flatnonzero(above[1:] & ~above[:-1]) + 1
        ends = np.flatnonzero(above[:-1] & ~above[1:])
        best, partial = None, None
        for i in starts:
            later = ends[ends >= i]
            j = int(later[0]) if len(later) else None
            lo_seen = i - flank >= 0 and usable[r, i - flank:i + 1].all()
            hi_seen = j is not None and j + flank < len(s) and usable[r, j:j + flank + 1].all()
            # Sub-pixel where the profile crosses the level; where the view stops instead, the last sample seen.
            rises = usable[r, i - 1] and profile[r, i] > profile[r, i - 1]
            lo = s[i - 1] + step * (level - profile[r, i - 1]) / (profile[r, i] - profile[r, i - 1]) if rises else s[i]
            falls = j is not None and usable[r, j + 1] and profile[r, j] > profile[r, j + 1]
            hi = s[j] + step * (profile[r, j] - level) / (profile[r, j] - profile[r, j + 1]) if falls \
                else s[j] if j is not None else s[-1]
            if lo_seen and hi_seen:
                centre = 0.5 * (lo + hi)
                if abs((hi - lo) - line_px) <= max(1.0, 0.3 * line_px) and abs(centre) <= search_px:
                    if best is None or abs(centre) < abs(0.5 * (best[0] + best[1])):
                        best = (lo, hi)
                    continue
            if not one_sided:
                continue
            run = hi - lo
            # One edge seen: a light car runs on from the paint, or a dark one cuts it short.
            if lo_seen and abs(lo + half) <= 1.5 and (
                    run > line_px + 1.5 or (j is not None and 1.0 <= run <= line_px - 1.0 and dark(r, j + past))):
                partial = (lo, lo + line_px)
            elif hi_seen and abs(hi - half) <= 1.5 and (
                    run > line_px + 1.5 or (1.0 <= run <= line_px - 1.0 and dark(r, i - past))):
                partial = (hi - line_px, hi)
        if best is None:
            best = partial
        if best is not None:
            found.append((rows[r], *best))
    if len(found) < 3 or found[0][0] > 3.0:
        return None  # no paint a line wide leaving the back line
    found = np.array(found)
    centres = 0.5 * (found[:, 1] + found[:, 2])
    straight = np.abs(centres - np.median(centres)) <= 1.0
    if straight.sum() < 3:
        return None
    found = found[straight]
    return float(np.median(found[:, 1])), float(np.median(found[:, 2])), float(found[:, 0].max())


def _spots(ground: Preprocessed, attachments: list[_Attachment], free: list[_Attachment],
           config: SpotDetectorConfig, px: float, line_px: float, asphalt: float) -> list[DetectedSpot]:
    g = config.geometry
    width = g.width_m * px
    tol = config.size_tolerance_m * px
    refined = _EdgeFits(ground, line_px, asphalt)
    spots = []
    by_back: dict[int, list[_Attachment]] = {}
    for a in attachments:
        by_back.setdefault(id(a.back), []).append(a)
    for group in by_back.values():
        group.sort(key=lambda a: a.position)
        back = group[0].back
        positions = np.array([a.position for a in group])
        made: set[tuple[int, int]] = set()
        for k, a in enumerate(group):
            for side in (-1, 1):
                target = a.position + side * width
                neighbours = np.flatnonzero(np.abs(positions - target) <= tol)
                if neighbours.size:
                    j = int(neighbours[np.argmin(np.abs(positions[neighbours] - target))])
                    key = (min(k, j), max(k, j))
                    if key in made:
                        continue
                    made.add(key)
                    members = [(a, side), (group[j], -side)]
                else:
                    # A lone separator: a spot beside it only where the back line runs on along it.
                    if _lot_ends(ground, back, a, side, px, asphalt) or _row_ends_at_piece(ground, a, back.d, side,
                                                                                          width, px, asphalt):
                        continue
                    members = [(a, side)]
                spot = _assemble(ground, members, back.d, config, px, refined)
                if spot is not None:
                    spots.append(spot)
    for a, sides in free:
        across = np.array([-a.toward_back[1], a.toward_back[0]])
        for side in sides:
            spot = _assemble(ground, [(a, side)], across, config, px, refined)
            if spot is not None:
                spots.append(spot)
    return _merge_halves(spots, 0.3 * width)


def _merge_halves(spots: list[DetectedSpot], tolerance_px: float, same_px: float = 2.0) -> list[DetectedSpot]:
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


def _row_ends_at_piece(ground: Preprocessed, a: _Attachment, along: np.ndarray, side: int, width_px: float,
                       px: float, asphalt: float) -> bool:
    """Whether a separator seen only as its entrance piece ends the row on `side`: where
    the next separator's last piece would be (a spot width along the row), plain
    asphalt is in view (a car there may hide it; asphalt would show it)."""
    if a.entrance_stub is None or a.back_reached or a.entrance_t is not None or not np.isfinite(asphalt):
        return False
    end = 0.5 * (a.entrance_stub[0][1] + a.entrance_stub[1][1])
    t = np.arange(0.0, 0.3 * px, 1.0)
    points = end[None, :] + side * width_px * along[None, :] + t[:, None] * a.toward_back[None, :]
    if not _usable_at(ground, points).all():
        return False
    return abs(float(np.median(_sample(ground.smooth, points))) - asphalt) <= 15.0


def _lot_ends(ground: Preprocessed, back: _Stripe, a: _Attachment, side: int, px: float, asphalt: float) -> bool:
    """Whether the back line visibly stops at this separator on `side` (the end of a
    row: no spot beyond): it ends flush with the separator and plain asphalt (gray
    level `asphalt`) lies where it would run on. A back line that runs on past it,
    or whose end is not seen (out of view, masked, under a parked car), leaves room
    for a spot."""
    outer = a.position + side * 0.5 * a.separator.width_px
    b_end = back.t1 if side > 0 else back.t0
    beyond = side * (b_end - outer)
    # The line detector often stops a few pixels short of a line's square end.
    if beyond >= 0.3 * px or beyond < -max(2.0, back.width_px + 0.15 * px):
        return False
    start = b_end if beyond >= 0 else outer
    t = start + side * np.arange(max(3.0, 0.1 * px), 0.6 * px, 1.0)
    after = back.centre_p[None, :] + t[:, None] * back.d[None, :]
    if not _usable_at(ground, after).all() or not np.isfinite(asphalt):
        return False
    values = _sample(ground.smooth, after)
    # Asphalt's grain, not paint (even faded paint stands well clear of it).
    return abs(float(np.median(values)) - asphalt) <= 15.0 and float(np.percentile(values, 90)) <= asphalt + 30.0


def _facing_edge(stripe: _Stripe, toward: np.ndarray) -> _Edge:
    return stripe.a if stripe.a.o @ toward > 0 else stripe.b


def _assemble(ground: Preprocessed, members, back_d: np.ndarray, config: SpotDetectorConfig, px: float,
              refined: "_EdgeFits") -> DetectedSpot | None:
    """One spot's corners from its separators (each with the side of it the spot lies on)."""
    g = config.geometry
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
            corner = _back_corner(ground, coarse, attachment, config, px, refined)
            if corner is not None and _usable_at(ground, (corner + 0.5 * g.line_width_m * px * toward_back)[None])[0]:
                corners[back_index] = corner
        end = None
        if attachment.entrance_t is not None:
            end = _entrance(ground, coarse, attachment, config, px, refined)
        elif attachment.entrance_line is not None:
            end = _bridged_entrance(coarse, attachment, config, refined)
        elif attachment.entrance_stub is not None:
            end = next(p for o, p in attachment.entrance_stub if o @ spot_side > 0)
        if end is not None:
            corners[entrance_index] = end
    if not corners:
        return None
    index = tuple(sorted(corners))
    observed = np.array([corners[i] for i in index])
    outline = _complete(corners, toward_back, left, g, px)
    return DetectedSpot(index, observed, outline, len(members))


def _back_corner(ground: Preprocessed, edge: _Edge, attachment: _Attachment, config: SpotDetectorConfig,
                 px: float, fits: "_EdgeFits") -> np.ndarray | None:
    """Where the separator's inner edge meets the back line's inner edge, both fitted
    to sub-pixel (an edge under a parked car's body from its line's other edge, one
    line width over); None where neither edge of a line is seen."""
    inner = attachment.inner
    corner = _intersect(edge.p, edge.d, inner.p, inner.d)
    if corner is None or not config.refine:
        return corner
    margin = max(2.0, 1.5 * fits.line_px)
    away = -attachment.toward_back  # along the separator, out of the spot
    fitted = fits.fit_or_parallel(attachment.separator, edge, [(corner + margin * away, away)])
    # The back line's inner edge either side of this separator (no edge where it meets).
    keep_off = 0.5 * attachment.separator.width_px + margin
    along = attachment.back.d
    fitted_inner = fits.fit_or_parallel(attachment.back, inner, [(corner - keep_off * along, -along),
                                                                 (corner + keep_off * along, along)])
    if fitted is None or fitted_inner is None:
        return None
    return _intersect(fitted.p, fitted.d, fitted_inner.p, fitted_inner.d)


def _complete(corners: dict[int, np.ndarray], toward_back, left, g: SpotGeometry, px: float) -> np.ndarray:
    """All four corners: the seen ones, the others from the nominal inner size."""
    half = 0.5 * g.inner_width_m * px
    depth = g.inner_depth_m * px
    offsets = {0: half * left, 1: -half * left, 2: -half * left + depth * toward_back,
               3: half * left + depth * toward_back}
    entrance_centre = np.mean([corners[i] - offsets[i] for i in corners], axis=0)
    return np.array([corners.get(i, entrance_centre + offsets[i]) for i in range(4)])


class _EdgeFits:
    """Sub-pixel fits of edges, each computed once per frame; `line_px` is the lot's
    line width in working pixels (the median of the frame's painted lines), `asphalt`
    the frame's asphalt gray level."""

    def __init__(self, ground: Preprocessed, line_px: float, asphalt: float):
        self.ground, self.line_px, self.asphalt = ground, line_px, asphalt
        self._cache: dict = {}

    def fit(self, edge: _Edge, spans) -> _Edge | None:
        if edge.refined:
            return edge  # measured sub-pixel already (a separator's root)
        key = (id(edge), tuple((round(a, 1), round(b, 1)) for a, b in spans))
        if key not in self._cache:
            self._cache[key] = _refine_edge(self.ground, edge, self.line_px, spans, self.asphalt)
        return self._cache[key]

    @staticmethod
    def partner(stripe: _Stripe, edge: _Edge) -> _Edge:
        return stripe.b if edge is stripe.a else stripe.a

    def fit_or_parallel(self, stripe: _Stripe, edge: _Edge, rays, parallel: bool = True) -> _Edge | None:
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
        return _Edge(fitted.p + self.line_px * o, fitted.d, o, fitted.t0, fitted.t1, -1.0, fitted.contrast,
                     fitted.family, True)


def _spans_of(edge: _Edge, rays) -> list[tuple[float, float]]:
    spans = []
    for start, toward in rays:
        t0 = edge.t_of(start)
        spans.append(tuple(sorted((t0, t0 + (1e6 if edge.d @ toward > 0 else -1e6)))))
    return spans


def _entrance(ground: Preprocessed, edge: _Edge, attachment: _Attachment, config: SpotDetectorConfig,
              px: float, fits: _EdgeFits) -> np.ndarray | None:
    """The separator's inner edge at its free end, refined along the edge; None when
    the end is where the view stops (border, car) rather than where the paint does."""
    g = config.geometry
    away = -attachment.toward_back  # along the separator, out of the spot
    stripe = attachment.separator
    end = stripe.at(attachment.entrance_t)
    end = edge.at(edge.t_of(end))
    if not _usable_at(ground, (end + away * max(3.0, 0.15 * px))[None, :])[0]:
        return None
    if config.refine:
        margin = max(2.0, 1.5 * fits.line_px)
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
        t_end = _refine_end(ground, seen_fit, seen_fit.t_of(end), sign, stripe.width_px)
        end = fitted.at(fitted.t_of(seen_fit.at(t_end)))
    if attachment.inner is not None and \
            abs(attachment.inner.offset(end) - g.inner_depth_m * px) > config.entrance_tolerance_m * px:
        return None
    return end


def _bridged_entrance(edge: _Edge, attachment: _Attachment, config: SpotDetectorConfig,
                      fits: "_EdgeFits") -> np.ndarray | None:
    """Where the separator's inner edge, fitted where its paint is seen, crosses the
    row's entrance line."""
    away = -attachment.toward_back
    start = attachment.separator.at(attachment.separator.t0 if attachment.separator.d @ away > 0
                                    else attachment.separator.t1)
    fitted = fits.fit_or_parallel(attachment.separator, edge, [(start, away)]) if config.refine else edge
    if fitted is None:
        return None
    p, d = attachment.entrance_line
    return _intersect(fitted.p, fitted.d, p, d)


def _line_end(ground: Preprocessed, stripe: _Stripe, t_from: float, sign: float, t_limit: float,
              max_gap_px: float) -> float:
    """How far paint carries a line on from `t_from` towards `t_limit` (along `sign`):
    runs of paint (at least a third of the way from the asphalt to the line's own
    paint level) chained over gaps up to `max_gap_px`."""
    width = stripe.width_px
    known = max(4.0, 3.0 * width)
    span = abs(t_limit - t_from)
    steps = np.arange(-known, span + 1e-9, 0.5)
    t = t_from + sign * steps
    lateral = np.array([-0.2, 0.0, 0.2]) * width
    normal = np.array([-stripe.d[1], stripe.d[0]])
    base = stripe.centre_p[None, :] + t[:, None] * stripe.d[None, :]
    points = base[None, :, :] + lateral[:, None, None] * normal[None, None, :]
    profile = _sample(ground.smooth, points.reshape(-1, 2)).reshape(len(lateral), len(t)).mean(axis=0)
    usable = _usable_at(ground, base)
    paint = np.percentile(profile[steps <= -1.0], 80)
    # Asphalt beside the line, a few widths off it.
    aside = _sample(ground.smooth, (base + 3.0 * max(width, 2.0) * normal[None, :]))
    asphalt = np.median(aside)
    if paint - asphalt < 6.0:
        return t_from
    painted = (profile >= asphalt + (paint - asphalt) / 3.0) & usable
    end, gap = 0.0, 0.0
    for step, is_paint in zip(steps[steps > 0], painted[steps > 0]):
        if is_paint:
            end, gap = step, 0.0
        else:
            gap += 0.5
            if gap > max_gap_px:
                break
    return float(t_from + sign * end)


def _refine_edge(ground: Preprocessed, edge: _Edge, line_px: float, spans, asphalt: float) -> _Edge | None:
    """The edge as a line through the sub-pixel gradient peaks across it, sampled
    along the edge in the `spans` ((t_from, t_to) pairs) only. A sample counts
    where the paint meets asphalt (gray level `asphalt`) or is a whole line wide
    (`line_px`, to the opposite edge; a car may stand beside it): where a parked
    car's body lies over part of the line, the edge seen is the car's, with the
    car beyond it and less than a line's width of paint. None with fewer than
    five samples (the edge is hidden)."""
    clipped = [(max(a, edge.t0), min(b, edge.t1)) for a, b in spans]
    t = np.concatenate([np.arange(a, b, 1.0) for a, b in clipped if b - a >= 1.0] or [np.zeros(0)])
    if len(t) < 5:
        return None
    reach = max(2.0, min(0.45 * line_px, 6.0))
    k = np.arange(-(line_px + reach), reach + 1e-9, 0.5)
    base = edge.p[None, :] + t[:, None] * edge.d[None, :]
    points = base[:, None, :] + k[None, :, None] * edge.o[None, None, :]
    profile = _sample(ground.smooth, points.reshape(-1, 2)).reshape(len(t), len(k))
    usable = _usable_at(ground, base)
    gradient = np.gradient(profile, 0.5, axis=1)  # along o: falling at this edge, rising at the far one
    near = k >= -reach
    steepest = np.argmin(np.where(near[None, :], gradient, np.inf), axis=1)
    interior = (steepest > np.argmax(near)) & (steepest < len(k) - 1) & usable
    drop = -gradient[np.arange(len(t)), steepest]
    interior &= drop >= 0.25 * max(edge.contrast, 1.0) / max(line_px, 1.0) + 0.5
    far = k <= -(line_px - reach)
    far_edge = np.argmax(np.where(far[None, :], gradient, -np.inf), axis=1)
    width = k[steepest] - k[far_edge]
    far_seen = _usable_at(ground, base - line_px * edge.o[None, :])
    whole = (np.abs(width - line_px) <= max(1.0, 0.25 * line_px)) | ~far_seen
    if np.isfinite(asphalt):
        outer = profile[:, -1]
        paint = np.median(profile[:, np.argmin(np.abs(k + 0.5 * line_px))])
        whole |= np.abs(outer - asphalt) <= max(0.25 * (paint - asphalt), 15.0)
    interior &= whole
    if interior.sum() < 5:
        return None
    rows = np.flatnonzero(interior)
    i = steepest[rows]
    g0, g1, g2 = gradient[rows, i - 1], gradient[rows, i], gradient[rows, i + 1]
    denom = g0 - 2 * g1 + g2
    shift = np.where(np.abs(denom) > 1e-9, 0.5 * (g0 - g2) / np.where(np.abs(denom) > 1e-9, denom, 1.0), 0.0)
    offset = k[i] + 0.5 * np.clip(shift, -1.0, 1.0)
    samples = base[rows] + offset[:, None] * edge.o[None, :]
    p, d, _ = _robust_line(samples, np.ones(len(samples), dtype=bool), edge.d)
    o = np.array([-d[1], d[0]])
    if o @ edge.o < 0:
        o = -o
    ts = [(edge.at(x) - p) @ d for x in (edge.t0, edge.t1)]
    return _Edge(p, d, o, float(min(ts)), float(max(ts)), edge.support_px, edge.contrast, edge.family, True)


def _robust_line(samples: np.ndarray, start: np.ndarray, direction: np.ndarray):
    """(point, unit direction, residual sigma) of a total-least-squares line through
    the samples flagged in `start`, refitted without those 3 sigma off (MAD)."""
    keep = start.copy()
    p, d, spread = samples[keep].mean(axis=0), direction, 0.0
    for _ in range(3):
        p = samples[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(samples[keep] - p, full_matrices=False)
        d = vt[0] if vt[0] @ direction > 0 else -vt[0]
        o = np.array([-d[1], d[0]])
        residual = (samples - p) @ o
        spread = 1.4826 * float(np.median(np.abs(residual[keep])))
        new_keep = start & (np.abs(residual) <= max(0.35, 3.0 * spread))
        if new_keep.sum() < 5 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return p, d, spread


def _refine_end(ground: Preprocessed, edge: _Edge, t_end: float, sign: float, width_px: float) -> float:
    """Sub-pixel position of a painted line's end along its edge: where the
    intensity just inside the paint last falls through the level halfway between
    paint and asphalt for good (a fleck or a seam inside the paint dips and recovers)."""
    inside_px = max(4.0, 3.0 * width_px)
    outside_px = max(6.0, 4.0 * width_px)
    step = 0.25
    steps = np.arange(-inside_px, outside_px + 1e-9, step)
    lateral = np.array([0.2, 0.3, 0.4]) * width_px
    t = t_end + sign * steps
    base = edge.p[None, :] + t[:, None] * edge.d[None, :]
    points = base[None, :, :] - lateral[:, None, None] * edge.o[None, None, :]
    profile = _sample(ground.smooth, points.reshape(-1, 2)).reshape(len(lateral), len(t)).mean(axis=0)
    settle = max(1.5, 0.3 * width_px)
    paint = np.percentile(profile[steps <= -settle], 80)
    asphalt = np.median(profile[steps >= 0.6 * outside_px])
    if paint - asphalt < 6.0:
        return t_end
    level = 0.5 * (paint + asphalt)
    above = profile >= level
    hold = int(round(settle / step))
    for i in range(len(steps) - 2, -1, -1):
        if above[i] and not above[i + 1] and not above[i + 1:i + 1 + hold].any():
            frac = (profile[i] - level) / max(profile[i] - profile[i + 1], 1e-9)
            return float(t_end + sign * (steps[i] + step * frac))
    return t_end
