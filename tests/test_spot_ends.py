"""Spot corners at every kind of spot end: a line across the entrance (a closed box),
no entrance line, a worn entrance line, double separator lines, angled (herringbone)
rows leaning either way, and rows seen rotated and tilted. Each frame is drawn from a lot laid out in metres through a homography
(4 x 4 sub-samples a pixel, asphalt grain, paint with exact edges), so every inner
corner, where the inner edges of a spot's lines meet, is known exactly."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from skygraph.frontend.preprocess import preprocess
from skygraph.frontend.spots import SpotDetectorConfig, detect_spots

PX_PER_M = 50.0
"""Working pixels per metre of ground (1 px = 2 cm)."""
LINE_M = 0.11
HALF_M = LINE_M / 2
WIDTH_M, DEPTH_M = 2.5, 5.0
"""Separator centre to centre; the separators' aisle ends to the back line's centre line."""
SUPER = 4
SIZE_PX = (640, 600)
CORNER_TOLERANCE_PX = 1.0


class Lot:
    """Paint rectangles in lot metres (x along the row, y from the aisle towards the back
    line), seen through `image_T_lot` (3x3, lot metres to image pixels, OpenCV pixel
    centres), and the spots' true inner corners."""

    def __init__(self, image_T_lot: np.ndarray, px_per_m: float = PX_PER_M):
        self.image_T_lot = image_T_lot
        self.px_per_m = px_per_m
        self.paint: list[tuple[float, float, float, float, float]] = []
        self.quads: list[tuple[np.ndarray, float]] = []  # convex 4x2 lot metres, counter-clockwise
        self.covers: list[tuple[float, float, float, float, float]] = []
        self.verges: list[tuple[float, float, float, float, float]] = []
        self.spots: list[np.ndarray] = []  # 4x2 lot metres: entrance-a, entrance-b, back-b, back-a

    def px(self, xy_m) -> np.ndarray:
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        h = np.column_stack([xy, np.ones(len(xy))]) @ self.image_T_lot.T
        return h[:, :2] / h[:, 2:]

    def rect(self, x0, x1, y0, y1, level: float = 1.0) -> None:
        self.paint.append((min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1), level))

    def strip(self, start_m, direction, length_m: float, level: float = 1.0) -> None:
        """Paint LINE_M wide along a centre line from `start_m` (a square end there) `length_m` along `direction`."""
        u = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
        n = np.array([-u[1], u[0]]) * HALF_M
        a = np.asarray(start_m, dtype=float)
        quad = np.array([a - n, a - n + length_m * u, a + n + length_m * u, a + n])
        e1, e2 = quad[1] - quad[0], quad[2] - quad[1]
        if e1[0] * e2[1] - e1[1] * e2[0] < 0:
            quad = quad[::-1]
        self.quads.append((quad, level))

    def cover(self, x0, x1, y0, y1, gray: float = 45.0) -> None:
        """Something standing over the paint (a parked car's body), flat `gray`."""
        self.covers.append((min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1), gray))

    def verge(self, x0, x1, y0, y1, gray: float = 55.0, texture_gray: float = 60.0) -> None:
        """Ground other than asphalt behind a row (grass, a kerb): `gray` with a coarse
        texture of `texture_gray`."""
        self.verges.append((min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1), gray, texture_gray))

    def render(self, rng: np.random.Generator) -> np.ndarray:
        w, h = SIZE_PX
        # Sub-samples at (i + 0.5) / SUPER - 0.5 of each pixel, taken back to the lot.
        u = (np.arange(w * SUPER) + 0.5) / SUPER - 0.5
        v = (np.arange(h * SUPER) + 0.5) / SUPER - 0.5
        uu, vv = np.meshgrid(u, v)
        lot_T_image = np.linalg.inv(self.image_T_lot)
        hx = lot_T_image[0, 0] * uu + lot_T_image[0, 1] * vv + lot_T_image[0, 2]
        hy = lot_T_image[1, 0] * uu + lot_T_image[1, 1] * vv + lot_T_image[1, 2]
        hz = lot_T_image[2, 0] * uu + lot_T_image[2, 1] * vv + lot_T_image[2, 2]
        x, y = hx / hz, hy / hz

        def coverage(rects, quads=()) -> np.ndarray:
            big = np.zeros(uu.shape, np.float32)
            for x0, x1, y0, y1, level in rects:
                inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
                big[inside] = np.maximum(big[inside], level)
            for quad, level in quads:
                inside = np.ones(uu.shape, dtype=bool)
                for a, b in zip(quad, np.roll(quad, -1, axis=0)):
                    inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0
                big[inside] = np.maximum(big[inside], level)
            return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)

        grain = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 1.5)
        stains = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 25.0)
        asphalt = 96.0 + 40.0 * grain + 300.0 * stains
        ground = asphalt
        for x0, x1, y0, y1, gray, texture_gray in self.verges:
            texture = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 3.0)
            share = coverage([(x0, x1, y0, y1, 1.0)])
            ground = ground + share * (gray + texture_gray * texture - ground)
        paint = coverage(self.paint, self.quads)
        image = ground + paint * (212.0 - ground)
        for x0, x1, y0, y1, gray in self.covers:
            share = coverage([(x0, x1, y0, y1, 1.0)])
            image = image + share * (gray - image)
        image = image + rng.normal(0.0, 2.0, (h, w))
        return np.clip(image, 0, 255).astype(np.uint8)

    def detect(self, rng: np.random.Generator):
        return detect_spots(preprocess(self.render(rng), 1.0 / self.px_per_m), SpotDetectorConfig())

    def truth_px(self) -> list[dict[int, np.ndarray]]:
        """Each spot's four inner corners in pixels, numbered as the detector numbers them:
        0 entrance-left, 1 entrance-right, 2 back-right, 3 back-left, the driver's left of
        an image direction (du, dv) being (dv, -du) (the working image shows the ground mirrored)."""
        out = []
        for corners_m in self.spots:
            p = self.px(corners_m)
            into = 0.5 * (p[2] + p[3]) - 0.5 * (p[0] + p[1])
            left = np.array([into[1], -into[0]])
            a_is_left = (p[0] - p[1]) @ left > 0
            entrance_left, entrance_right = (p[0], p[1]) if a_is_left else (p[1], p[0])
            back_left, back_right = (p[3], p[2]) if a_is_left else (p[2], p[3])
            out.append({0: entrance_left, 1: entrance_right, 2: back_right, 3: back_left})
        return out


def view(angle_deg: float = 0.0, tilt: float = 0.0, centre_m=(3.75, 2.5), px_per_m: float = PX_PER_M
         ) -> np.ndarray:
    """image_T_lot: the lot rotated by `angle_deg` in the image, `centre_m` at the image's
    centre, `px_per_m` there; `tilt` > 0 a perspective that makes the far side of the
    lot (larger lot y) a share `tilt` a metre smaller."""
    a = math.radians(angle_deg)
    shift = np.array([[1, 0, -centre_m[0]], [0, 1, -centre_m[1]], [0, 0, 1.0]])
    perspective = np.array([[1, 0, 0], [0, 1, 0], [0, tilt, 1.0]])
    rotate = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    to_px = np.array([[px_per_m, 0, SIZE_PX[0] / 2], [0, px_per_m, SIZE_PX[1] / 2], [0, 0, 1.0]])
    return to_px @ rotate @ perspective @ shift


def row(lot: Lot, n_spots: int = 3, entrance: str = "open", separator_gap_m: float | None = None,
        entrance_gaps_m=(), behind: str = "grass", missing_lines=()) -> None:
    """A row of spots between separators at x = 0, 2.5, ... (each from the aisle, y = 0,
    to the back line, whose centre line is at y = DEPTH_M, with `behind` it "grass" (dark)
    or "kerb" (a light kerb, then grass as bright as the asphalt)); `entrance` "open" (no line),
    "line" (a line across the entrance, its outer edge on the aisle, y = 0..LINE_M) or
    "worn" (that line with the paint missing over each (x0, x1) of `entrance_gaps_m`, and
    faded); `separator_gap_m`: double separator lines this far apart (inner edges), centred
    on x = k * 2.5; `missing_lines`: (k, i) pairs of separator k's line i (0: at lower x) left
    unpainted (worn away, or under a car)."""
    x_end = n_spots * WIDTH_M
    # Each separator place: its lines' centres (one line, or a pair) along x.
    offsets = [0.0] if separator_gap_m is None else [-(separator_gap_m / 2 + HALF_M), separator_gap_m / 2 + HALF_M]
    x0, x1 = -max(offsets) - HALF_M, x_end + max(offsets) + HALF_M  # flush with the row's outer separators
    lot.rect(x0, x1, DEPTH_M - HALF_M, DEPTH_M + HALF_M)
    for k in range(n_spots + 1):
        for i, off in enumerate(offsets):
            if (k, i) not in missing_lines:
                lot.rect(k * WIDTH_M + off - HALF_M, k * WIDTH_M + off + HALF_M, 0.0, DEPTH_M)
    y_outer = DEPTH_M + HALF_M
    if behind == "grass":  # dark grass past a strip of asphalt
        lot.verge(x0 - 1.0, x1 + 1.0, y_outer + 0.3, DEPTH_M + 4.0)
    else:  # a light concrete kerb 0.4 m behind, then grass about as bright as the asphalt
        lot.verge(x0 - 1.0, x1 + 1.0, y_outer + 0.4, y_outer + 0.55, gray=150.0, texture_gray=10.0)
        lot.verge(x0 - 1.0, x1 + 1.0, y_outer + 0.55, DEPTH_M + 4.0, gray=105.0, texture_gray=40.0)
    if entrance == "line":
        lot.rect(x0, x1, 0.0, LINE_M)
    elif entrance == "worn":
        cuts = sorted(entrance_gaps_m)
        starts = [x0] + [b for _, b in cuts]
        ends = [a for a, _ in cuts] + [x1]
        for a, b in zip(starts, ends):
            lot.rect(a, b, 0.0, LINE_M, level=0.7)
    y_entrance = LINE_M if entrance in ("line", "worn") else 0.0
    y_back = DEPTH_M - HALF_M
    reach = max(offsets) + HALF_M  # the line nearest the spot: its inner edge
    for k in range(n_spots):
        xa, xb = k * WIDTH_M + reach, (k + 1) * WIDTH_M - reach
        lot.spots.append(np.array([(xa, y_entrance), (xb, y_entrance), (xb, y_back), (xa, y_back)]))


def angled_row(lot: Lot, lean_deg: float, n_spots: int = 2, side: int = 1, y0_m: float = 0.0,
               short_m: dict[int, float] | None = None) -> None:
    """A row of open-ended spots whose separators lean at `lean_deg` to the aisle edge
    (y = y0_m), WIDTH_M apart across them, each square-ended on the aisle edge and running
    under the back line (its centre line DEPTH_M from the aisle edge, on the `side` (+1,
    -1) of lot y), which ends flush with the outer separators; corners where the inner
    edges meet, the entrance ones at the separators' inner edges' ends (where they
    would end: `short_m` {k: metres} wears separator k's paint that much short of it)."""
    a = math.radians(lean_deg)
    u = np.array([math.cos(a), side * math.sin(a)])  # along a separator, from the aisle
    n = np.array([math.sin(a), -side * math.cos(a)])  # across it, towards +x
    spacing = WIDTH_M / math.sin(a)
    y_back_centre = y0_m + side * DEPTH_M
    under = (DEPTH_M + HALF_M) / math.sin(a)  # to the back line's outer edge along the separator
    outer = [np.array([k * spacing, y0_m]) + under * u + sign * HALF_M * n for k, sign in ((0, -1), (n_spots, 1))]
    lot.rect(outer[0][0], outer[1][0], y_back_centre - HALF_M, y_back_centre + HALF_M)
    for k in range(n_spots + 1):
        worn = (short_m or {}).get(k, 0.0)
        lot.strip(np.array([k * spacing, y0_m]) + worn * u, u, under - worn)
    y_back_inner = y_back_centre - side * HALF_M
    for k in range(n_spots):
        lo = np.array([k * spacing, y0_m]) + HALF_M * n
        hi = np.array([(k + 1) * spacing, y0_m]) - HALF_M * n
        lot.spots.append(np.array([lo, hi, hi + (y_back_inner - hi[1]) / u[1] * u,
                                   lo + (y_back_inner - lo[1]) / u[1] * u]))


def angled_row_centre_m(lean_deg: float, n_spots: int = 2) -> tuple[float, float]:
    """The middle of `angled_row`'s paint (side +1, y0_m 0), to centre a view on."""
    a = math.radians(lean_deg)
    xs = [0.0, n_spots * WIDTH_M / math.sin(a), DEPTH_M / math.tan(a), n_spots * WIDTH_M / math.sin(a) +
          DEPTH_M / math.tan(a)]
    return (0.5 * (min(xs) + max(xs)), 0.5 * DEPTH_M)


def corner_errors(lot: Lot, result) -> tuple[list[float], list[float]]:
    """(for each true corner, the distance to the nearest detected corner of the same
    number, inf if none; for each detected corner, the distance to the nearest true
    corner of its number), pixels."""
    truth = lot.truth_px()
    found = [(i, p) for s in result.spots for i, p in zip(s.corner_index, s.corners_px)]
    missed = [min((float(np.linalg.norm(p - t[i])) for j, p in found if j == i), default=math.inf)
              for t in truth for i in range(4)]
    stray = [min(float(np.linalg.norm(p - t[i])) for t in truth) for i, p in found]
    return missed, stray


def assert_every_inner_corner_found(lot: Lot, result, tolerance_px: float = CORNER_TOLERANCE_PX) -> None:
    missed, stray = corner_errors(lot, result)
    assert max(missed) < tolerance_px, f"true corners' nearest detections (px): {np.round(missed, 2)}"
    assert max(stray) < tolerance_px, f"detections' nearest true corners (px): {np.round(stray, 2)}"


@pytest.mark.parametrize("behind", ["grass", "kerb"])
def test_a_closed_box_spot_has_its_four_inner_corners_where_the_inner_edges_meet(rng, behind):
    # Lines at both ends of every separator: the entrance is the end on the aisle's asphalt.
    lot = Lot(view())
    row(lot, entrance="line", behind=behind)
    assert_every_inner_corner_found(lot, lot.detect(rng))


def test_an_open_ended_spot_has_its_entrance_corners_at_the_separators_ends(rng):
    lot = Lot(view())
    row(lot, entrance="open")
    assert_every_inner_corner_found(lot, lot.detect(rng))


def test_a_worn_entrance_line_still_puts_the_entrance_corners_on_its_inner_edge(rng):
    lot = Lot(view())
    # Paint gone across separator 2's end (and 25 cm of it beside), and in the middle of spot 0.
    row(lot, entrance="worn", entrance_gaps_m=[(0.8, 1.1), (2 * WIDTH_M - 0.25, 2 * WIDTH_M + 0.25)])
    assert_every_inner_corner_found(lot, lot.detect(rng))


@pytest.mark.parametrize("entrance", ["open", "line"])
def test_double_separator_lines_give_the_inner_edge_of_the_line_nearest_the_spot(rng, entrance):
    lot = Lot(view())
    row(lot, entrance=entrance, separator_gap_m=0.15)
    assert_every_inner_corner_found(lot, lot.detect(rng))


def test_a_closed_box_whose_piece_of_the_entrance_line_is_hidden_keeps_its_corners_on_the_inner_edge(rng):
    # Parked cars stand over the entrance line either side of separator 2's end: too
    # little of it shows there to be found, but the row's other separators end in it.
    lot = Lot(view())
    row(lot, entrance="line")
    lot.cover(2 * WIDTH_M - 1.0, 2 * WIDTH_M - 0.12, -0.3, 1.5)
    lot.cover(2 * WIDTH_M + 0.12, 2 * WIDTH_M + 1.0, -0.3, 1.5)
    result = lot.detect(rng)
    _, stray = corner_errors(lot, result)
    assert max(stray) < CORNER_TOLERANCE_PX, f"detections' nearest true corners (px): {np.round(stray, 2)}"
    # Either side of separator 2, on the entrance line's inner edge.
    found = np.array([p for spot in result.spots for p in spot.corners_px])
    for corner in lot.px([(2 * WIDTH_M - HALF_M, LINE_M), (2 * WIDTH_M + HALF_M, LINE_M)]):
        assert np.min(np.linalg.norm(found - corner, axis=1)) < CORNER_TOLERANCE_PX


def test_one_line_beside_a_separator_does_not_make_the_lot_one_of_double_separators(rng):
    # A car's light edge 38 cm beside separator 1, a line wide, as long as it: one twin,
    # with no other agreeing on its spacing, so the row's lone lines bound both spots.
    lot = Lot(view())
    row(lot, entrance="open")
    lot.rect(WIDTH_M + 0.38 - HALF_M, WIDTH_M + 0.38 + HALF_M, 0.0, DEPTH_M - HALF_M)
    missed, _ = corner_errors(lot, lot.detect(rng))
    away_from_it = missed[8:12]  # spot 2, between separators 2 and 3
    assert max(away_from_it) < CORNER_TOLERANCE_PX, f"(px): {np.round(missed, 2)}"


@pytest.mark.parametrize("missing", [(1, 0), (1, 1), (2, 0)])
def test_a_double_separator_seen_as_one_line_bounds_only_the_spot_it_faces(rng, missing):
    # One line of a pair gone: the other is never taken for it (it stands 26 cm off the
    # missing line's inner edge); the row's other pairs tell which line of its pair it is.
    lot = Lot(view(centre_m=(3.75, 2.5)))
    row(lot, entrance="open", separator_gap_m=0.15, missing_lines=[missing])
    missed, stray = corner_errors(lot, lot.detect(rng))
    assert max(stray) < CORNER_TOLERANCE_PX, f"detections' nearest true corners (px): {np.round(stray, 2)}"
    k, i = missing
    faced = k - 1 if i == 0 else k  # the spot whose nearer line is the missing one
    kept = [m for n, m in enumerate(missed) if n // 4 != faced]
    assert max(kept) < CORNER_TOLERANCE_PX, f"true corners' nearest detections (px): {np.round(missed, 2)}"


@pytest.mark.parametrize("angle_deg, tilt", [(30.0, 0.0), (90.0, 0.0), (-30.0, 0.01)])
def test_a_closed_box_row_seen_rotated_or_tilted_keeps_its_inner_corners(rng, angle_deg, tilt):
    lot = Lot(view(angle_deg, tilt))
    row(lot, entrance="line")
    missed, _ = corner_errors(lot, lot.detect(rng))
    assert max(missed) < CORNER_TOLERANCE_PX, f"true corners' nearest detections (px): {np.round(missed, 2)}"


@pytest.mark.xfail(strict=True, reason="seen this way, assemble._lot_ends does not see the back line end at the "
                                        "row's last separator: a spot beside it, past the row's end")
@pytest.mark.parametrize("angle_deg, tilt", [(90.0, 0.0), (-30.0, 0.01)])
def test_a_row_seen_rotated_gives_no_spot_past_its_end(rng, angle_deg, tilt):
    lot = Lot(view(angle_deg, tilt))
    row(lot, entrance="open")
    _, stray = corner_errors(lot, lot.detect(rng))
    assert max(stray) < CORNER_TOLERANCE_PX, f"detections' nearest true corners (px): {np.round(stray, 2)}"


@pytest.mark.parametrize("lean_deg", [60.0, 120.0, 45.0])
def test_an_angled_row_has_each_spots_inner_corners_where_its_leaning_edges_meet(rng, lean_deg):
    # A parallelogram: its entrance corners are where the separators' inner edges end
    # (a square end: the two edges of a leaning line end at different depths).
    lot = Lot(view(centre_m=angled_row_centre_m(lean_deg), px_per_m=40.0), px_per_m=40.0)
    angled_row(lot, lean_deg)
    assert_every_inner_corner_found(lot, lot.detect(rng))


def test_herringbone_rows_either_side_of_an_aisle_lean_opposite_ways_in_one_view(rng):
    # Three directions in one image: the back lines', and each row's separators'.
    lot = Lot(view(90.0, centre_m=(4.3, 0.0), px_per_m=30.0), px_per_m=30.0)
    angled_row(lot, 60.0, side=1, y0_m=3.5)
    angled_row(lot, 60.0, side=-1, y0_m=-3.5)
    assert_every_inner_corner_found(lot, lot.detect(rng))


def test_an_angled_separator_worn_short_of_the_aisle_ends_where_the_rows_entrance_line_says(rng):
    # Separator 1's paint stops 20 cm short: its corners are where its inner edges would
    # end on the line through the other separators' ends, square to the line's end.
    lot = Lot(view(centre_m=angled_row_centre_m(60.0, 3), px_per_m=40.0), px_per_m=40.0)
    angled_row(lot, 60.0, n_spots=3, short_m={1: 0.2})
    missed, stray = corner_errors(lot, lot.detect(rng))
    assert max(stray) < CORNER_TOLERANCE_PX, f"detections' nearest true corners (px): {np.round(stray, 2)}"
    assert max(missed) < CORNER_TOLERANCE_PX, f"true corners' nearest detections (px): {np.round(missed, 2)}"


def test_a_row_seen_without_its_back_line_gives_its_entrance_corners_from_the_free_ends(rng):
    # The view stops short of the back line (a drone turned across the rows): the
    # separators' free ends on their entrance line alone give the entrance corners.
    lot = Lot(view(centre_m=(3.75, -2.5)))
    row(lot, n_spots=3, entrance="open")
    result = lot.detect(rng)
    found = [(i, p) for s in result.spots for i, p in zip(s.corner_index, s.corners_px)]
    assert found and all(i in (0, 1) for i, _ in found)
    _, stray = corner_errors(lot, result)
    assert max(stray) < CORNER_TOLERANCE_PX, f"detections' nearest true corners (px): {np.round(stray, 2)}"
    entrances = [t[i] for t in lot.truth_px() for i in (0, 1)]
    assert all(min(np.linalg.norm(p - e) for _, p in found) < CORNER_TOLERANCE_PX for e in entrances)
