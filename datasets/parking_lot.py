"""The parking lot of the parking thesis: two rows of painted spots facing an
aisle, worn white lines on asphalt, grass verges behind the rows, parked cars.

Lot frame: the ground plane z = 0, metres; x along the aisle, y across it, z
up; the aisle's centre line is y = 0. Row +1 lies at y > 0 (left of a car
driving along +x), row -1 at y < 0. Separators stand every
`LotLayout.spacing_m` along the aisle, separator j's centre line starting at
x = j * spacing_m on the aisle edge (|y| = aisle_width_m / 2) and running to
the outer edge of the back line, whose centre line is `spot_depth_m` further
from the aisle. Spot (row, k) lies between separators k and k + 1. The kind
of spot (`LotLayout.kind`):

- open: separators square to the aisle, nothing across the entrance;
- closed: also a line along the aisle side of every spot, its aisle-side
  edge on the aisle edge (a closed box);
- double: each separator a pair of parallel lines `double_gap_m` apart,
  centre to centre, about the separator's centre line;
- angled (herringbone): separators at `angle_deg` to the aisle, both rows
  leaning towards +x, `spot_width_m` apart across them; spots are
  parallelograms. A separator line is a rectangle, square at its ends.

A spot's four inner corners are where the inner edges of its lines meet (the
lines nearest the spot: of a double separator, the one on the spot's side):
at the back, the separators' inner edges meet the back line's inner edge; at
a closed entrance, the entrance line's inner edge; at an open entrance, each
separator's inner edge ends at the separator's end (for angled separators
the two ends of a square end lie w cos(angle) apart across the aisle). They
are numbered counter-clockwise seen from above, starting at the entrance
corner on the left of a driver entering the spot: 0 entrance-left,
1 entrance-right, 2 back-right, 3 back-left.

Lines are made of pieces (broken where worn, each with its own fading and
grain) whose long edges are the edges of their rectangles, so the renderer
puts the inner edges exactly where the geometry says. Pieces that abut (no
gap) leave a faint seam, like a crack in the paint; seams are kept at least
0.2 m from every corner.

Cars are boxes with a cabin: bonnet and boot on a lower box, a roof, tilted
windscreen and rear window, and side windows. Their solids (convex polytopes)
decide which corners a camera sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from skygraph.datasets.scene import (
    ImageTexture, Surface, UniformTexture, box_surfaces, flat_pose, fractal_noise, polygon_texture, pose,
)

PAINT_BGR = np.array([214.0, 222.0, 226.0], dtype=np.float32)
"""Fresh white road paint under the scene's light, 8-bit DN."""
PAINT_TEXEL_M = 0.003
"""Texel of the line textures: finer than a 4K pixel from 20 m (6 mm)."""
_SEAM_CLEARANCE_M = 0.2
_CORNER_WINDOW_M = 0.15

#: (BGR of the paint job, relative frequency): white, grey and black dominate car parks.
CAR_COLOURS = (
    ((226, 228, 226), 0.22), ((168, 172, 174), 0.16), ((34, 34, 36), 0.18), ((82, 84, 88), 0.14),
    ((118, 62, 28), 0.09), ((36, 36, 160), 0.07), ((52, 86, 58), 0.04), ((150, 178, 196), 0.05),
    ((40, 30, 95), 0.05),
)


LOT_KINDS = ("open", "closed", "double", "angled")
"""Kinds of painted spot: open (no line across the entrance), closed (a line
along the aisle side too), double (each separator a pair of parallel lines),
angled (herringbone: separators at `angle_deg` to the aisle)."""


@dataclass(frozen=True)
class LotLayout:
    """Sizes of the painted layout, metres, and the kind of spot."""

    spot_width_m: float = 2.5
    """Separator centre to separator centre, across the separators (for angled spots,
    along the aisle it is spot_width_m / sin(angle))."""
    spot_depth_m: float = 5.0
    """From the separators' aisle ends to the back line's centre line, across the aisle."""
    line_width_m: float = 0.11
    aisle_width_m: float = 7.0
    """Between the two rows' separator ends."""
    kind: str = "open"
    """One of LOT_KINDS."""
    double_gap_m: float = 0.3
    """double: centre to centre of a separator's two lines."""
    angle_deg: float = 60.0
    """angled: separators to the aisle, degrees; both rows lean towards +x (a one-way aisle)."""

    def __post_init__(self):
        checks = (
            ("spot_width_m", 2.0 <= self.spot_width_m <= 4.0, "2..4 metres"),
            ("spot_depth_m", 4.0 <= self.spot_depth_m <= 7.0, "4..7 metres"),
            ("line_width_m", 0.05 <= self.line_width_m <= 0.2, "0.05..0.2 metres"),
            ("aisle_width_m", 5.0 <= self.aisle_width_m <= 12.0, "5..12 metres"),
            ("kind", self.kind in LOT_KINDS, " | ".join(LOT_KINDS)),
            ("double_gap_m", self.line_width_m + 0.05 <= self.double_gap_m <= 0.6,
             f"{self.line_width_m + 0.05:g}..0.6 metres (line width + 5 cm at least)"),
            ("angle_deg", 30.0 <= self.angle_deg <= 90.0, "30..90 degrees"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)}")

    @property
    def entrance_y_m(self) -> float:
        """|y| of the separators' aisle ends (the aisle side of a closed spot's entrance line)."""
        return self.aisle_width_m / 2

    @property
    def back_y_m(self) -> float:
        """|y| of the back lines' centre lines."""
        return self.aisle_width_m / 2 + self.spot_depth_m

    @property
    def angled(self) -> bool:
        return self.kind == "angled"

    @property
    def entrance_line(self) -> bool:
        """A line runs along the aisle side of every spot (closed spots)."""
        return self.kind == "closed"

    @property
    def spacing_m(self) -> float:
        """Along the aisle, from one separator's centre line to the next."""
        return self.spot_width_m / math.sin(math.radians(self.angle_deg)) if self.angled else self.spot_width_m

    @property
    def separator_offsets_m(self) -> tuple[float, ...]:
        """Offsets of a separator's lines from its centre line, across it (towards +x)."""
        return (-self.double_gap_m / 2, self.double_gap_m / 2) if self.kind == "double" else (0.0,)

    def entry_direction(self, row: int) -> np.ndarray:
        """Unit 2-vector along the separators of `row`, from the aisle into the spots."""
        if self.angled:
            a = math.radians(self.angle_deg)
            return np.array([math.cos(a), row * math.sin(a)])
        return np.array([0.0, float(row)])

    def across_direction(self, row: int) -> np.ndarray:
        """Unit 2-vector across the separators of `row`, towards +x."""
        u = self.entry_direction(row)
        return np.array([u[1], -u[0]]) * float(row)

    def separator_start(self, row: int, j: int) -> np.ndarray:
        """Where separator j's centre line meets the aisle edge, lot frame."""
        return np.array([j * self.spacing_m, row * self.entrance_y_m])

    def separator_length_m(self) -> float:
        """Length of a separator line: from the aisle edge to the back line's outer edge
        (an angled line's square end reaches it with its farther corner)."""
        w = self.line_width_m
        if not self.angled:
            return self.spot_depth_m + w / 2
        a = math.radians(self.angle_deg)
        return (self.spot_depth_m + w / 2 - w / 2 * math.cos(a)) / math.sin(a)

    def inner_corners(self, row: int, index: int) -> np.ndarray:
        """4x2 inner corners of spot (row, index) in the lot frame, in the module's order:
        where the inner edges of its lines meet (the inner edges of the separator lines
        nearest the spot with the back line's inner edge, and with the entrance line's
        inner edge or, open-ended, at the separators' ends)."""
        if row not in (1, -1):
            raise ValueError(f"row: expected +1 or -1, got {row}")
        if self.angled:
            return self._angled_inner_corners(row, index)
        w2 = self.line_width_m / 2
        inset = max(self.separator_offsets_m) + w2
        x_lo, x_hi = index * self.spot_width_m + inset, (index + 1) * self.spot_width_m - inset
        y_in = self.entrance_y_m + self.line_width_m if self.entrance_line else self.entrance_y_m
        y_back = self.back_y_m - w2
        if row == 1:  # entering along +y: the driver's left is -x
            corners = [(x_lo, y_in), (x_hi, y_in), (x_hi, y_back), (x_lo, y_back)]
        else:  # entering along -y: the driver's left is +x
            corners = [(x_hi, -y_in), (x_lo, -y_in), (x_lo, -y_back), (x_hi, -y_back)]
        return np.array(corners, dtype=np.float64)

    def _angled_inner_corners(self, row: int, index: int) -> np.ndarray:
        u, n = self.entry_direction(row), self.across_direction(row)
        inset = self.line_width_m / 2
        back_inner_y = row * (self.back_y_m - self.line_width_m / 2)

        def edge_ends(j: int, side: float) -> tuple[np.ndarray, np.ndarray]:
            """(start, crossing of the back line's inner edge) of separator j's long edge on `side`."""
            start = self.separator_start(row, j) + side * inset * n
            return start, start + (back_inner_y - start[1]) / u[1] * u

        lo_entrance, lo_back = edge_ends(index, +1.0)  # the edge facing the spot, on the -x side
        hi_entrance, hi_back = edge_ends(index + 1, -1.0)
        if row == 1:
            corners = [lo_entrance, hi_entrance, hi_back, lo_back]
        else:
            corners = [hi_entrance, lo_entrance, lo_back, hi_back]
        return np.array(corners, dtype=np.float64)


# ---------------------------------------------------------------------------
# painted lines


@dataclass(frozen=True)
class LinePiece:
    """A stretch of paint along a line, from `start_m` to `end_m` along it."""

    start_m: float
    end_m: float
    fade: float
    """Paint coverage left, 0..1 (before the fine grain)."""
    ragged_start: bool
    """The start is a worn, broken edge (else a painted, straight one)."""
    ragged_end: bool


@dataclass(frozen=True, eq=False)
class PaintedLine:
    """A straight line of paint: centre line from `start_xy` along `direction`."""

    name: str
    start_xy: np.ndarray
    direction: np.ndarray
    """Unit 2-vector along the line."""
    length_m: float
    width_m: float
    pieces: tuple[LinePiece, ...]

    def coverage_near(self, s_m: float, window_m: float = _CORNER_WINDOW_M) -> float:
        """Smallest fade over [s - window, s + window] along the line (0 where a gap is)."""
        lo, hi = max(0.0, s_m - window_m), min(self.length_m, s_m + window_m)
        covered, fade, position = 0.0, 1.0, lo
        for piece in self.pieces:
            a, b = max(lo, piece.start_m), min(hi, piece.end_m)
            if b > a:
                if a > position + 1e-9:
                    return 0.0
                covered += b - a
                fade = min(fade, piece.fade)
                position = b
        return fade if position >= hi - 1e-9 and covered > 0 else 0.0

    def surfaces(self, rng: np.random.Generator, wear: float) -> list[Surface]:
        yaw = math.atan2(self.direction[1], self.direction[0])
        out = []
        for k, piece in enumerate(self.pieces):
            length = piece.end_m - piece.start_m
            centre = self.start_xy + self.direction * (piece.start_m + length / 2)
            texture = _paint_texture(length, self.width_m, piece, rng, wear)
            out.append(Surface(f"{self.name}.{k}", flat_pose(centre[0], centre[1], 0.0, yaw), length, self.width_m,
                               texture, layer=1))
        return out


def wear_pieces(length_m: float, junctions_m: tuple[float, ...], half_width_m: float, wear: float,
                rng: np.random.Generator, worn_start: bool = True) -> tuple[LinePiece, ...]:
    """Cut a line into pieces of 0.5-1.5 m: after each, with probability ~0.8 x
    wear a gap (broken paint, 3-40 cm), else a seam. Pieces fade with
    probability ~0.6 x wear. Seams keep clear of the junctions (corners)."""
    if not 0 <= wear <= 1:
        raise ValueError(f"wear: expected 0..1, got {wear}")
    zones = [(j - half_width_m - _SEAM_CLEARANCE_M, j + half_width_m + _SEAM_CLEARANCE_M) for j in junctions_m]
    pieces: list[LinePiece] = []
    position = 0.0
    ragged_start = False
    if worn_start and rng.random() < 0.25 * wear:
        position, ragged_start = float(rng.uniform(0.03, 0.3)), True
    while position < length_m - 1e-9:
        end = position + float(rng.uniform(0.5, 1.5))
        for lo, hi in zones:
            if lo < end < hi:
                end = hi
        if end > length_m - 0.3:  # no sliver at the end
            end = length_m
        gap = float(rng.uniform(0.03, 0.4)) if end < length_m and rng.random() < 0.8 * wear else 0.0
        fade = float(rng.uniform(0.3, 0.7)) if rng.random() < 0.6 * wear else float(rng.uniform(0.88, 1.0))
        pieces.append(LinePiece(position, end, fade, ragged_start, gap > 0))
        position, ragged_start = end + gap, gap > 0
    return tuple(pieces)


def _ragged_edge(rng: np.random.Generator, half_width_m: float, depth_m: float = 0.03) -> np.ndarray:
    """Nx2 points (inset, across) of a broken paint edge from one long edge to the other."""
    n = int(rng.integers(5, 9))
    across = np.linspace(-half_width_m, half_width_m, n)
    inset = rng.uniform(0.0, depth_m, n)
    return np.column_stack([inset, across])


def _paint_texture(length_m: float, width_m: float, piece: LinePiece, rng: np.random.Generator, wear: float) -> ImageTexture:
    """Premultiplied BGRA of one piece: x along the line (columns), y across (rows).
    The outline overshoots the long edges, so the rectangle's edges are the paint's."""
    cols = max(4, math.ceil(length_m / PAINT_TEXEL_M))
    rows = max(8, round(width_m / PAINT_TEXEL_M))
    hl, hw = length_m / 2, width_m / 2
    over = 3 * max(length_m / cols, width_m / rows)
    if piece.ragged_start:
        start = _ragged_edge(rng, hw)
        start = np.column_stack([-hl + start[:, 0], start[:, 1]])
        start = np.vstack([[start[0, 0], -hw - over], start, [start[-1, 0], hw + over]])
    else:
        start = np.array([[-hl - over, -hw - over], [-hl - over, hw + over]])
    if piece.ragged_end:
        end = _ragged_edge(rng, hw)[::-1]
        end = np.column_stack([hl - end[:, 0], end[:, 1]])
        end = np.vstack([[end[0, 0], hw + over], end, [end[-1, 0], -hw - over]])
    else:
        end = np.array([[hl + over, hw + over], [hl + over, -hw - over]])
    polygon = np.vstack([start, end])
    shift = 4
    col = (polygon[:, 0] / length_m + 0.5) * cols - 0.5
    row = (0.5 - polygon[:, 1] / width_m) * rows - 0.5
    pts = np.round(np.column_stack([col, row]) * (1 << shift)).astype(np.int32)
    outline = np.zeros((rows, cols), dtype=np.uint8)
    cv2.fillPoly(outline, [pts], 255, lineType=cv2.LINE_AA, shift=shift)

    # Grain: asphalt showing through where the paint has worn off in flecks.
    flecks = fractal_noise((rows, cols), rng, scales_px=(1, 3, 9, 27), weights=(0.35, 0.3, 0.2, 0.15))
    threshold = 3.0 - 2.7 * math.sqrt(wear) - 0.5 * (1.0 - piece.fade)
    holes = np.clip((flecks - threshold) * 1.5, 0.0, 1.0)
    alpha = outline.astype(np.float32) / 255.0 * piece.fade * (1.0 - 0.85 * holes)
    tint = 1.0 + 0.025 * fractal_noise((rows, cols), rng, scales_px=(4, 30), weights=(0.5, 0.5))
    colour = PAINT_BGR[None, None, :] * tint[..., None]
    image = np.dstack([colour * alpha[..., None], alpha * 255.0])
    return ImageTexture(np.clip(np.round(image), 0, 255).astype(np.uint8))


# ---------------------------------------------------------------------------
# cars


@dataclass(frozen=True)
class CarShape:
    """A car's body in its own frame (x forward, y left, z up, origin where the
    caller wants it: the rear-axle midpoint for the ego car, the centre for
    parked ones). The cabin proportions are those of a hatchback or saloon."""

    length_m: float
    width_m: float
    roof_height_m: float
    rear_x_m: float
    """x of the rear bumper."""

    def __post_init__(self):
        if not (2.5 <= self.length_m <= 7.0 and 1.3 <= self.width_m <= 2.6 and 1.0 <= self.roof_height_m <= 2.5):
            raise ValueError(f"car: expected a car-sized body, got {self.length_m} x {self.width_m} x {self.roof_height_m} m")

    @property
    def front_x_m(self) -> float:
        return self.rear_x_m + self.length_m

    @property
    def belt_height_m(self) -> float:
        """Top of the lower body (bonnet, boot, window sills)."""
        return 0.62 * self.roof_height_m

    @property
    def cabin_width_m(self) -> float:
        return 0.82 * self.width_m

    @property
    def cabin_x_m(self) -> tuple[float, float, float, float]:
        """x of the rear window's foot, roof rear, roof front, windscreen's foot."""
        r, L = self.rear_x_m, self.length_m
        return r + 0.12 * L, r + 0.22 * L, r + 0.57 * L, r + 0.70 * L

    def roof_extent(self) -> tuple[float, float, float]:
        """(x rear, x front, half width) of the flat roof."""
        _, roof_rear, roof_front, _ = self.cabin_x_m
        return roof_rear, roof_front, self.cabin_width_m / 2

    def solids(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """Convex pieces as half-spaces (normals Kx3, offsets K: n . p <= d), body frame."""
        r, f, hw, h0, h1 = self.rear_x_m, self.front_x_m, self.width_m / 2, self.belt_height_m, self.roof_height_m
        lower = (np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]),
                 np.array([f, -r, hw, hw, h0, 0.0]))
        rw, rr, rf, ws = self.cabin_x_m
        cw = self.cabin_width_m / 2
        screen = _unit([h1 - h0, 0.0, ws - rf])  # outward normal of the windscreen, forward-up
        back = _unit([-(h1 - h0), 0.0, rr - rw])
        cabin = (np.array([[0, 1.0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], screen, back]),
                 np.array([cw, cw, h1, -h0, screen @ [ws, 0.0, h0], back @ [rw, 0.0, h0]]))
        return lower, cabin

    def surfaces(self, name: str, bgr, glass_bgr=(62, 54, 48), layer: int = 2) -> tuple[Surface, ...]:
        """Lower body box (layers `layer`, +1), cabin glass (+2), roof (+3), body frame."""
        bgr = tuple(float(c) for c in bgr)
        shade = tuple(0.62 * c for c in bgr)
        r, f, h0, h1 = self.rear_x_m, self.front_x_m, self.belt_height_m, self.roof_height_m
        out = list(box_surfaces(f"{name}.body", self.length_m, self.width_m, h0, bgr, shade,
                                centre_xy_m=((r + f) / 2, 0.0), layer=layer))
        rw, rr, rf, ws = self.cabin_x_m
        cw = self.cabin_width_m
        roof_len = rf - rr
        out.append(Surface(f"{name}.roof", pose(np.eye(3), ((rr + rf) / 2, 0.0, h1)), roof_len, cw,
                           UniformTexture(bgr, cw / roof_len), layer=layer + 3))
        sky = tuple(min(255.0, 1.35 * c + 20) for c in glass_bgr)  # the tilted glass mirrors the sky
        for label, x_foot, x_top, across in (("windscreen", ws, rf, (0.0, 1.0, 0.0)), ("rear_window", rw, rr, (0.0, -1.0, 0.0))):
            up = _unit([x_top - x_foot, 0.0, h1 - h0])
            across = np.array(across)
            R = np.column_stack([across, up, np.cross(across, up)])
            glass_len = math.hypot(x_top - x_foot, h1 - h0)
            centre = ((x_foot + x_top) / 2, 0.0, (h0 + h1) / 2)
            out.append(Surface(f"{name}.{label}", pose(R, centre), cw, glass_len, UniformTexture(sky, glass_len / cw),
                               layer=layer + 2, two_sided=False))
        # Side windows: trapezoids (foot from rear window to windscreen, top along the roof).
        width, height = ws - rw, h1 - h0
        x_mid = (rw + ws) / 2
        for side in (1.0, -1.0):
            along = np.array([-side, 0.0, 0.0])  # plane x, so that x cross up is the outward normal
            R = np.column_stack([along, [0.0, 0.0, 1.0], [0.0, side, 0.0]])
            trapezoid = np.array([[rw, -height / 2], [ws, -height / 2], [rf, height / 2], [rr, height / 2]])
            trapezoid[:, 0] = -side * (trapezoid[:, 0] - x_mid)
            texture = polygon_texture(trapezoid, width, height, glass_bgr, texel_m=0.01)
            out.append(Surface(f"{name}.window{'left' if side > 0 else 'right'}",
                               pose(R, (x_mid, side * cw / 2, (h0 + h1) / 2)), width, height, texture,
                               layer=layer + 2, two_sided=False))
        return tuple(out)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


@dataclass(frozen=True, eq=False)
class ParkedCar:
    name: str
    spot_id: int
    shape: CarShape
    """Body frame origin at the car's centre."""
    lot_T_body: np.ndarray
    bgr: tuple[float, float, float]


def random_car_shape(rng: np.random.Generator) -> CarShape:
    """Hatchbacks to SUVs: 3.9-4.9 m long, 1.70-1.90 m wide, 1.40-1.70 m high."""
    length = float(rng.uniform(3.9, 4.9))
    height = float(rng.uniform(1.40, 1.52) if rng.random() < 0.75 else rng.uniform(1.55, 1.70))
    return CarShape(length, float(rng.uniform(1.70, 1.90)), height, -length / 2)


def random_car_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    colours, weights = zip(*CAR_COLOURS)
    weights = np.asarray(weights) / np.sum(weights)
    base = np.asarray(colours[int(rng.choice(len(colours), p=weights))], dtype=np.float64)
    return tuple(float(c) for c in np.clip(base * rng.uniform(0.92, 1.06), 0, 255))


# ---------------------------------------------------------------------------
# the lot


@dataclass(frozen=True, eq=False)
class Spot:
    spot_id: int
    row: int
    """+1: y > 0 (left of the aisle's +x direction), -1: y < 0."""
    index: int
    """Between separators `index` and `index + 1` along the aisle."""
    corners_lot: np.ndarray
    """4x2 inner corners, lot frame, in the module's order."""
    paint: np.ndarray
    """4 paint coverages (0..1) at the corners: the least of the lines meeting there
    within 15 cm of the corner, 0 where the paint is broken."""


@dataclass(frozen=True, eq=False)
class ParkingLot:
    layout: LotLayout
    spots: tuple[Spot, ...]
    lines: tuple[PaintedLine, ...]
    cars: tuple[ParkedCar, ...]

    def spot(self, spot_id: int) -> Spot:
        for s in self.spots:
            if s.spot_id == spot_id:
                return s
        raise KeyError(spot_id)


def build_lot(layout: LotLayout, index_range: tuple[int, int], keep_free: set[tuple[int, int]],
              occupancy: float, wear: float, rng: np.random.Generator) -> ParkingLot:
    """Spots index_range[0] .. index_range[1] - 1 in both rows, their lines worn,
    cars in a fraction `occupancy` of the spots not in `keep_free` ((row, index)).
    Spot ids count from 1: row +1 along +x, then row -1 along +x."""
    if not 0 <= occupancy <= 1:
        raise ValueError(f"occupancy: expected 0..1, got {occupancy}")
    k_lo, k_hi = index_range
    if k_hi <= k_lo:
        raise ValueError(f"index_range: expected at least one spot, got {index_range}")
    lines = _painted_lines(layout, k_lo, k_hi, wear, rng)
    spots = []
    spot_id = 1
    for row in (1, -1):
        for k in range(k_lo, k_hi):
            corners = layout.inner_corners(row, k)
            spots.append(Spot(spot_id, row, k, corners, _corner_paint(layout, lines, row, k, corners)))
            spot_id += 1
    place = _angled_car_pose if layout.angled else _car_pose
    cars = []
    previous_right = {1: -math.inf, -1: -math.inf}  # across the row: the last car's +x side in each row
    for spot in spots:
        if (spot.row, spot.index) in keep_free or rng.random() >= occupancy:
            continue
        shape = random_car_shape(rng)
        nose_in = rng.random() < 0.7
        skew = math.radians(float(np.clip(rng.normal(0.0, 1.5), -3.0, 3.0)))
        lot_T_body, previous_right[spot.row] = place(layout, spot, shape, nose_in, skew, previous_right[spot.row], rng)
        cars.append(ParkedCar(f"car{spot.spot_id}", spot.spot_id, shape, lot_T_body, random_car_colour(rng)))
    return ParkingLot(layout, tuple(spots), tuple(lines.values()), tuple(cars))


def _painted_lines(layout: LotLayout, k_lo: int, k_hi: int, wear: float,
                   rng: np.random.Generator) -> dict[tuple, PaintedLine]:
    """The lot's lines, worn: per row its separators ("sep", row, j, line of the pair),
    its back line ("back", row) and, closed, its entrance line ("entrance", row)."""
    p, w, d = layout.spot_width_m, layout.line_width_m, layout.spot_depth_m
    y_in, y_back = layout.entrance_y_m, layout.back_y_m
    separator_len = layout.separator_length_m()  # over the back line, to its outer edge
    # Along a separator, where seams keep off: its entrance end, the entrance line's inner
    # edge (closed), the back line's inner edge and centre line.
    if layout.angled:
        sin_a = math.sin(math.radians(layout.angle_deg))
        junctions = (0.0, (d - w / 2) / sin_a, d / sin_a)
    elif layout.entrance_line:
        junctions = (0.0, w, d - w / 2, d)
    else:
        junctions = (0.0, d - w / 2, d)
    offsets = layout.separator_offsets_m
    lines: dict[tuple, PaintedLine] = {}
    for row in (1, -1):
        u, n = layout.entry_direction(row), layout.across_direction(row)
        for j in range(k_lo, k_hi + 1):
            for m, offset in enumerate(offsets):
                pieces = wear_pieces(separator_len, junctions, w / 2, wear, rng)
                name = f"line.r{row:+d}.sep{j}" + ("ab"[m] if len(offsets) > 1 else "")
                start = layout.separator_start(row, j) + offset * n if offset else layout.separator_start(row, j)
                lines[("sep", row, j, m)] = PaintedLine(name, start, u, separator_len, w, pieces)
        # The back line: from the first separator's crossing to the last one's, over their paint.
        reach = max(offsets) + w / 2
        if layout.angled:
            cross = (y_back - y_in) / math.tan(math.radians(layout.angle_deg))
            x0, x1 = k_lo * layout.spacing_m + cross - 2 * w, k_hi * layout.spacing_m + cross + 2 * w
            back_junctions = tuple(j * layout.spacing_m + cross - x0 for j in range(k_lo, k_hi + 1))
        else:
            x0, x1 = k_lo * p - reach, k_hi * p + reach
            back_junctions = tuple((j * p - x0) for j in range(k_lo, k_hi + 1))
        pieces = wear_pieces(x1 - x0, back_junctions, reach, wear, rng, worn_start=False)
        lines[("back", row)] = PaintedLine(f"line.r{row:+d}.back", np.array([x0, row * y_back]),
                                           np.array([1.0, 0.0]), x1 - x0, w, pieces)
        if layout.entrance_line:  # its aisle-side edge on the aisle edge, the separators' ends
            x0, x1 = k_lo * p - w / 2, k_hi * p + w / 2
            pieces = wear_pieces(x1 - x0, tuple(j * p - x0 for j in range(k_lo, k_hi + 1)), w / 2, wear, rng,
                                 worn_start=False)
            lines[("entrance", row)] = PaintedLine(f"line.r{row:+d}.entrance", np.array([x0, row * (y_in + w / 2)]),
                                                   np.array([1.0, 0.0]), x1 - x0, w, pieces)
    return lines


def _along(line: PaintedLine, xy: np.ndarray) -> float:
    """Position of a point's projection on a line's centre line, metres from its start."""
    return (xy[0] - line.start_xy[0]) * line.direction[0] + (xy[1] - line.start_xy[1]) * line.direction[1]


def _corner_paint(layout: LotLayout, lines: dict[tuple, PaintedLine], row: int, k: int,
                  corners: np.ndarray) -> np.ndarray:
    """4 paint coverages at a spot's corners: the least of the lines meeting there."""
    last = len(layout.separator_offsets_m) - 1
    # The separator line nearest the spot on its -x side (the pair's +x line) and on its +x side.
    lo, hi = lines[("sep", row, k, last)], lines[("sep", row, k + 1, 0)]
    on_lo = (0, 3) if row == 1 else (1, 2)
    paint = np.empty(4)
    for c, xy in enumerate(corners):
        sep = lo if c in on_lo else hi
        value = sep.coverage_near(_along(sep, xy))
        cross = lines[("back", row)] if c >= 2 else lines.get(("entrance", row))
        if cross is not None:
            value = min(value, cross.coverage_near(_along(cross, xy)))
        paint[c] = value
    return paint


def _lateral_place(layout: LotLayout, shape: CarShape, skew: float, centre_m: float, previous_right_m: float,
                   rng: np.random.Generator) -> tuple[float, float, float]:
    """(the car's offset across its spot from the spot's centre line, its +x side's
    reach across the row, the half-length its skew swings out), metres: at most up to
    the separators' centre lines (over the paint, never into the next spot), and a
    door's gap from the car before it."""
    swing = shape.length_m / 2 * abs(math.sin(skew))
    reach = (layout.spot_width_m - shape.width_m) / 2 + layout.line_width_m / 2 - swing
    lateral = float(rng.normal(0.0, 0.2))
    lateral = max(lateral, previous_right_m + 0.4 + shape.width_m / 2 + swing - centre_m)
    lateral = float(np.clip(lateral, -reach, reach))
    return lateral, centre_m + lateral + shape.width_m / 2 + swing, swing


def _car_pose(layout: LotLayout, spot: Spot, shape: CarShape, nose_in: bool, skew: float, previous_right: float,
              rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """(lot_T_body, the car's +x side) of a car parked in a spot square to the aisle."""
    w = layout.line_width_m
    heading = math.pi / 2 * spot.row * (1 if nose_in else -1)
    centre_x = (spot.index + 0.5) * layout.spot_width_m
    lateral, right, _ = _lateral_place(layout, shape, skew, centre_x, previous_right, rng)
    clearance = float(rng.uniform(0.15, 0.6))  # bumper to the back line's inner edge
    cx = centre_x + lateral
    cy = spot.row * (layout.back_y_m - w / 2 - clearance - shape.length_m / 2)
    return flat_pose(cx, cy, 0.0, heading + skew), right


def _angled_car_pose(layout: LotLayout, spot: Spot, shape: CarShape, nose_in: bool, skew: float,
                     previous_right: float, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """(lot_T_body, the car's +x side across the row) of a car parked in an angled spot:
    along the spot's axis, its bumper's farther corner short of the back line."""
    w = layout.line_width_m
    a = math.radians(layout.angle_deg)
    u, n = layout.entry_direction(spot.row), layout.across_direction(spot.row)
    heading = math.atan2(u[1], u[0]) + (0.0 if nose_in else math.pi)
    centre_across = (spot.index + 0.5) * layout.spot_width_m
    lateral, right, swing = _lateral_place(layout, shape, skew, centre_across, previous_right, rng)
    clearance = float(rng.uniform(0.15, 0.6))
    far_y = layout.back_y_m - w / 2 - clearance - shape.length_m / 2 * math.sin(a) - shape.width_m / 2 * math.cos(a) - swing
    axis = (layout.separator_start(spot.row, spot.index) + layout.separator_start(spot.row, spot.index + 1)) / 2
    centre = axis + lateral * n + (far_y - layout.entrance_y_m) / math.sin(a) * u
    return flat_pose(centre[0], centre[1], 0.0, heading + skew), right


# ---------------------------------------------------------------------------
# ground


def ground_surface(layout: LotLayout, lo_xy: np.ndarray, hi_xy: np.ndarray, texel_m: float,
                   spots: tuple[Spot, ...], rng: np.random.Generator) -> Surface:
    """Asphalt (grain, repaired patches, oil stains in the spots) with a kerb and
    a grass verge behind each back line, covering [lo, hi] of the lot frame."""
    cols, rows = int(math.ceil((hi_xy[0] - lo_xy[0]) / texel_m)), int(math.ceil((hi_xy[1] - lo_xy[1]) / texel_m))
    x = lo_xy[0] + (np.arange(cols) + 0.5) * texel_m
    y = hi_xy[1] - (np.arange(rows) + 0.5) * texel_m  # row 0 is the +y edge
    grain = fractal_noise((rows, cols), rng, scales_px=(1, 3, 12, 60), weights=(0.5, 0.3, 0.12, 0.08))
    patches = fractal_noise((rows, cols), rng, scales_px=(40, 160), weights=(0.6, 0.4))
    asphalt = 76.0 + 8.0 * grain + 5.0 * patches

    # Repairs: a few rectangles of newer (darker) asphalt.
    n_repairs = int(rng.poisson(max(1.0, cols * rows * texel_m ** 2 / 120.0)))
    for _ in range(n_repairs):
        centre = np.array([rng.uniform(lo_xy[0], hi_xy[0]), rng.uniform(lo_xy[1], hi_xy[1])])
        half = rng.uniform(0.3, 1.25, 2)
        c0, c1 = np.searchsorted(x, centre[0] - half[0]), np.searchsorted(x, centre[0] + half[0])
        r0, r1 = np.searchsorted(-y, -(centre[1] + half[1])), np.searchsorted(-y, -(centre[1] - half[1]))
        asphalt[r0:r1, c0:c1] -= float(rng.uniform(8.0, 16.0))

    # Oil stains where engines stand, well inside the spots (never near the corners).
    for spot in spots:
        if rng.random() < 0.5:
            continue
        centre = spot.corners_lot.mean(axis=0)
        into = _unit(spot.corners_lot[3] - spot.corners_lot[0])
        for _ in range(int(rng.integers(1, 4))):
            c = centre + into * rng.uniform(-1.2, 1.2) + np.array([into[1], -into[0]]) * rng.uniform(-0.4, 0.4)
            radius_px = float(rng.uniform(0.08, 0.3)) / texel_m
            pad = int(math.ceil(3 * radius_px)) + 2
            c_col, c_row = int((c[0] - lo_xy[0]) / texel_m), int((hi_xy[1] - c[1]) / texel_m)
            r0, r1, c0, c1 = max(0, c_row - pad), min(rows, c_row + pad), max(0, c_col - pad), min(cols, c_col + pad)
            if r1 <= r0 or c1 <= c0:
                continue
            stain = np.zeros((r1 - r0, c1 - c0), dtype=np.float32)
            axes = (max(1, int(radius_px)), max(1, int(radius_px * rng.uniform(0.5, 1.0))))
            cv2.ellipse(stain, (c_col - c0, c_row - r0), axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1, cv2.LINE_AA)
            stain = cv2.GaussianBlur(stain, (0, 0), max(1.0, 0.3 * axes[0]))
            asphalt[r0:r1, c0:c1] *= 1.0 - float(rng.uniform(0.2, 0.4)) * stain

    # Kerb (0.15 m concrete) and grass, from 0.4 m behind the back lines' outer edges.
    verge_y = layout.back_y_m + layout.line_width_m / 2 + 0.4
    distance = np.abs(y) - verge_y
    kerb = ((distance >= 0) & (distance < 0.15))[:, None]
    grass = (distance >= 0.15)[:, None]
    grey = np.where(kerb, 150.0 + 6.0 * grain, asphalt)
    bgr = np.repeat(grey[..., None], 3, axis=2) * np.array([1.02, 1.0, 0.98], dtype=np.float32)
    leaf = np.stack([48.0 + 10 * grain, 104.0 + 22 * grain + 10 * patches, 72.0 + 12 * grain], axis=-1)
    bgr = np.where(grass[..., None], leaf, bgr)
    image = np.dstack([np.clip(bgr, 0, 255).astype(np.uint8), np.full((rows, cols), 255, np.uint8)])
    centre = (lo_xy + hi_xy) / 2
    return Surface("ground", flat_pose(centre[0], centre[1], 0.0, 0.0), cols * texel_m, rows * texel_m,
                   ImageTexture(image), layer=0, supersample=1)


def debris_surfaces(lot: ParkingLot, count: int, rng: np.random.Generator) -> list[Surface]:
    """Leaves and litter lying on lines, at least 0.5 m from every corner."""
    out = []
    candidates = [line for line in lot.lines if line.length_m > 1.5]
    corners = np.vstack([s.corners_lot for s in lot.spots])
    for k in range(count):
        for _ in range(100):
            line = candidates[int(rng.integers(len(candidates)))]
            xy = line.start_xy + line.direction * rng.uniform(0.5, line.length_m - 0.5)
            if np.min(np.linalg.norm(corners - xy, axis=1)) > 0.5:
                break
        radius = rng.uniform(0.06, 0.14)
        angles = np.sort(rng.uniform(0, 2 * math.pi, int(rng.integers(5, 8))))
        polygon = np.column_stack([np.cos(angles), np.sin(angles)]) * radius * rng.uniform(0.6, 1.0, (len(angles), 1))
        extent = 2.1 * radius
        colour = [(40, 90, 60), (30, 70, 110), (35, 35, 40)][k % 3]  # leaf, dry leaf, litter
        out.append(Surface(f"debris{k}", flat_pose(xy[0], xy[1], 0.0, rng.uniform(0, 2 * math.pi)), extent, extent,
                           polygon_texture(polygon, extent, extent, colour), layer=2))
    return out


def segments_hit(origins: np.ndarray, targets: np.ndarray, solids) -> np.ndarray:
    """For segments origins[i] -> targets[i] (Nx3; one 3-vector origin for all),
    whether each meets any of the closed convex solids (half-spaces: normals Kx3,
    offsets K, inside where n . p <= d). Cyrus-Beck clipping."""
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), targets.shape)
    direction = targets - origins
    hit = np.zeros(len(targets), dtype=bool)
    for normals, offsets in solids:
        n_o = origins @ normals.T  # N x K
        n_d = direction @ normals.T
        room = offsets[None, :] - n_o  # the segment is inside plane k while t * n_d <= room
        with np.errstate(divide="ignore", invalid="ignore"):
            t = room / n_d
        entering = n_d < -1e-12
        leaving = n_d > 1e-12
        parallel_out = (~entering & ~leaving) & (room < 0)
        t_in = np.max(np.where(entering, t, 0.0), axis=1)
        t_out = np.min(np.where(leaving, t, 1.0), axis=1)
        hit |= (t_in <= t_out + 1e-12) & ~parallel_out.any(axis=1)
    return hit


def solids_in(lot_T_body: np.ndarray, shape: CarShape):
    """A car's solids moved into the lot frame."""
    R, t = lot_T_body[:3, :3], lot_T_body[:3, 3]
    out = []
    for normals, offsets in shape.solids():
        n = normals @ R.T
        out.append((n, offsets + n @ t))
    return out
