"""Spot corners that only part of a spot's paint marks: a row whose back line is out of
view, a separator worn through at its entrance, lines cut by the image border, a
separator a parked car stands over; and nothing on bare asphalt. Frames are rendered
top-down from a lot laid out in metres (4 x 4 sub-samples a pixel, asphalt grain,
paint fading), so every inner corner is known exactly."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from skygraph.frontend.preprocess import preprocess
from skygraph.frontend.spots import SpotDetectorConfig, StripeConfig, detect_spots

GSD_M = 0.025
"""Metres of ground per pixel (a 960 px frame from about 22 m)."""
LINE_M = 0.11
WIDTH_M, DEPTH_M = 2.5, 5.0
SUPER = 4


class Lot:
    """A painted layout drawn into an image: rectangles of paint (metres, lot frame
    rotated by `angle_deg` and shifted by `origin_px` into the image), and the inner
    corners they make."""

    def __init__(self, size_px: tuple[int, int], angle_deg: float, origin_px: tuple[float, float]):
        self.size_px = size_px
        a = math.radians(angle_deg)
        self.R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        self.origin = np.asarray(origin_px, dtype=float)
        self.paint: list[tuple[np.ndarray, float]] = []
        self.cars: list[tuple[np.ndarray, float]] = []
        self.corners: list[np.ndarray] = []

    def px(self, xy_m) -> np.ndarray:
        """Lot metres (x along the row, y towards the back line) -> image pixels (pixel centres)."""
        return np.asarray(xy_m, dtype=float) @ self.R.T / GSD_M + self.origin

    def rect(self, x0, x1, y0, y1, level: float = 1.0) -> None:
        self.paint.append((self.px([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]), level))

    def car(self, x0, x1, y0, y1, gray: float) -> None:
        """A parked car's body seen from above (flat, `gray` level) over whatever is painted there."""
        self.cars.append((self.px([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]), gray))

    def row(self, n_spots: int, y_entrance: float, facing: int, short_m: dict[int, float] | None = None) -> None:
        """Separators at x = 0, 2.5, ... from the entrance at y_entrance to a back line
        DEPTH_M on (facing +1: towards +y, -1: towards -y); short_m: separator k's paint
        stops this far short of the entrance (worn through there)."""
        short_m = short_m or {}
        half = LINE_M / 2
        y_back = y_entrance + facing * DEPTH_M
        x_end = n_spots * WIDTH_M
        self.rect(-half, x_end + half, y_back - half, y_back + half)
        inner_back = y_back - facing * half
        for k in range(n_spots + 1):
            x = k * WIDTH_M
            start = y_entrance + facing * short_m.get(k, 0.0)
            self.rect(x - half, x + half, min(start, inner_back), max(start, inner_back))
        for k in range(n_spots):
            for x in (k * WIDTH_M + half, (k + 1) * WIDTH_M - half):
                self.corners.append(self.px([(x, y_entrance)])[0])
                self.corners.append(self.px([(x, inner_back)])[0])

    def _coverage(self, polygons) -> np.ndarray:
        w, h = self.size_px
        big = np.zeros((h * SUPER, w * SUPER), np.float32)
        for polygon, level in polygons:
            # Pixel centres at integer coordinates: sub-sample (i + 0.5) / SUPER - 0.5.
            points = np.round(((polygon + 0.5) * SUPER - 0.5) * 16).astype(np.int32)
            cv2.fillPoly(big, [points], float(level), lineType=cv2.LINE_8, shift=4)
        return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)

    def render(self, rng: np.random.Generator) -> np.ndarray:
        w, h = self.size_px
        coverage = self._coverage(self.paint)
        grain = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 1.5)
        stains = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 25.0)
        asphalt = 96.0 + 40.0 * grain + 300.0 * stains
        image = asphalt + coverage * (212.0 - asphalt)
        for polygon, gray in self.cars:
            body = self._coverage([(polygon, 1.0)])
            image = image * (1.0 - body) + body * gray
        image = image + rng.normal(0.0, 2.0, (h, w))
        return np.clip(image, 0, 255).astype(np.uint8)

    def detect(self, rng: np.random.Generator):
        return detect_spots(preprocess(self.render(rng), GSD_M), SpotDetectorConfig())

    def nearest(self, points_px) -> tuple[np.ndarray, np.ndarray]:
        """(distance to the nearest truth corner, its index) of each point."""
        truth = np.array(self.corners)
        d = np.linalg.norm(np.asarray(points_px)[:, None, :] - truth[None, :, :], axis=2)
        return d.min(axis=1), d.argmin(axis=1)

    def in_view(self, margin_px: float = 0.0) -> np.ndarray:
        w, h = self.size_px
        c = np.array(self.corners)
        return (c[:, 0] >= margin_px) & (c[:, 0] <= w - 1 - margin_px) & (c[:, 1] >= margin_px) & \
            (c[:, 1] <= h - 1 - margin_px)


def reported(result) -> np.ndarray:
    return np.array([p for s in result.spots for p in s.corners_px]).reshape(-1, 2)


def facing_rows(origin_y_px: float = 60.0) -> Lot:
    """Two rows across a 5 m aisle, 640 x 480 px: the upper row's separators run up out
    of the image (its back line out of view, 1.5 m of each in it), the lower row whole."""
    lot = Lot((640, 480), 1.5, (150.0, origin_y_px))
    lot.row(3, 0.0, -1)           # entrances at y = 0, back line at y = -5 m (out of view)
    lot.row(3, 5.0, +1)           # entrances at y = 5 m, back line at 10 m
    return lot


def test_a_row_whose_back_line_is_out_of_view_gives_its_entrance_corners(rng):
    lot = facing_rows()
    result = lot.detect(rng)
    points = reported(result)
    distance, index = lot.nearest(points)
    assert np.all(distance < 0.5), distance.max()
    upper = [i for i, c in enumerate(lot.corners[:12]) if lot.in_view(3.0)[i]]
    assert len(upper) == 6, "the upper row's six entrance corners are in view, its back corners not"
    found = set(index[distance < 0.5].tolist())
    assert set(upper) <= found, sorted(set(upper) - found)


def test_a_separator_worn_through_at_its_entrance_still_gives_its_corners_on_the_row_line(rng):
    lot = Lot((640, 480), -2.0, (120.0, 40.0))
    lot.row(4, 5.0, +1, short_m={2: 0.3})  # separator 2 stops 30 cm short of the entrance
    lot.row(4, 0.0, -1)
    result = lot.detect(rng)
    points = reported(result)
    distance, index = lot.nearest(points)
    assert np.all(distance < 0.5), distance.max()
    # Separator 2's entrance corners (spot 1's right, spot 2's left) of the lower row.
    worn = lot.px([(2 * WIDTH_M - LINE_M / 2, 5.0), (2 * WIDTH_M + LINE_M / 2, 5.0)])
    for corner in worn:
        gap = np.linalg.norm(points - corner, axis=1)
        assert gap.min() < 0.5, gap.min()


def test_corners_near_the_image_border_are_found(rng):
    # The first separator's outer edge 2 px inside the left border (too close for the
    # line detector to find that edge), the back line's outer edge 5 px above the bottom.
    # The row runs on out of view to the left.
    lot = Lot((480, 400), 0.0, (2.0 + LINE_M / 2 / GSD_M - WIDTH_M / GSD_M, 400 - 5.0 - 1 - (5.0 + LINE_M / 2) / GSD_M))
    lot.row(3, 0.0, +1)
    result = lot.detect(rng)
    points = reported(result)
    distance, index = lot.nearest(points)
    assert np.all(distance < 0.5), distance.max()
    near_border = [i for i, c in enumerate(lot.corners)
                   if lot.in_view()[i] and min(c[0], c[1], 479 - c[0], 399 - c[1]) < 12]
    assert len(near_border) >= 3
    found = set(index.tolist())
    assert set(near_border) <= found, sorted(set(near_border) - found)


@pytest.mark.parametrize("angle_deg", [0.0, 17.0])
def test_bare_asphalt_gives_no_corner(rng, angle_deg):
    lot = Lot((640, 480), angle_deg, (0.0, 0.0))
    # A kerb-like light band and a lone line (no spot is made of them).
    lot.rect(-5.0, 30.0, 2.0, 2.3, 0.5)
    lot.rect(6.0, 6.11, 4.0, 9.0)
    result = lot.detect(rng)
    assert reported(result).size == 0


def _two_rows_and_a_car(x0, x1, y0, y1, gray) -> Lot:
    """Two facing rows of four spots (the lower one's separators at x = 0, 2.5, ... 10 m,
    its entrances at 5 m, its back line's inner edge at 9.945 m) and a parked car's body."""
    lot = Lot((640, 480), -2.0, (120.0, 40.0))
    lot.row(4, 5.0, +1)
    lot.row(4, 0.0, -1)
    lot.car(x0, x1, y0, y1, gray)
    return lot


def _found_within(lot: Lot, result, corners_m, tolerance_px: float) -> list[float]:
    """How far the nearest reported corner is from each of `corners_m`; every reported
    corner lies within `tolerance_px` of a corner of the lot."""
    points = reported(result)
    distance, _ = lot.nearest(points)
    assert np.all(distance < tolerance_px), distance.max()  # nothing the paint does not mark
    return [float(np.linalg.norm(points - c, axis=1).min()) for c in lot.px(corners_m)]


INNER_BACK_M = 10.0 - LINE_M / 2
SEPARATOR_EDGES_M = (2 * WIDTH_M - LINE_M / 2, 2 * WIDTH_M + LINE_M / 2)


@pytest.mark.parametrize("gray", [40.0, 150.0])
def test_a_separator_a_car_hides_but_for_its_root_gives_its_back_corners(rng, gray):
    # The car stands over the whole separator but its last 15 cm before the back line.
    lot = _two_rows_and_a_car(4.2, 6.0, 4.6, INNER_BACK_M - 0.15, gray)
    gaps = _found_within(lot, lot.detect(rng), [(x, INNER_BACK_M) for x in SEPARATOR_EDGES_M], 1.0)
    assert max(gaps) < 1.0, gaps


def test_a_separator_a_car_hides_but_for_its_last_piece_gives_its_entrance_corners(rng):
    # The car stands on the back line's edge, over all of the separator but 15 cm at its entrance.
    lot = _two_rows_and_a_car(4.2, 6.0, 5.15, INNER_BACK_M + 0.02, 40.0)
    gaps = _found_within(lot, lot.detect(rng), [(x, 5.0) for x in SEPARATOR_EDGES_M], 1.0)
    assert max(gaps) < 1.0, gaps


def test_a_light_car_over_half_a_separators_width_leaves_the_back_corner_beside_it(rng):
    # A white car covers the separator's right half up to the back line: its paint and
    # the car's body merge, one edge of the root is seen (where the row's lattice puts it).
    lot = _two_rows_and_a_car(2 * WIDTH_M, 6.8, 4.0, INNER_BACK_M + 0.02, 235.0)
    gaps = _found_within(lot, lot.detect(rng), [(SEPARATOR_EDGES_M[0], INNER_BACK_M)], 1.0)
    assert max(gaps) < 1.0, gaps


def test_a_worn_separators_root_beside_a_car_gives_its_back_corners(rng):
    # Separator 2's paint worn to a third of its contrast, a car over all of it but its root.
    lot = _two_rows_and_a_car(4.2, 6.0, 4.6, INNER_BACK_M - 0.15, 40.0)
    polygon, _ = lot.paint[3]  # the lower row's back line, then its separators 0, 1, 2, ...
    lot.paint[3] = (polygon, 0.35)
    gaps = _found_within(lot, lot.detect(rng), [(x, INNER_BACK_M) for x in SEPARATOR_EDGES_M], 1.0)
    assert max(gaps) < 1.0, gaps


def test_entrance_pieces_past_where_a_car_hides_the_back_line_give_their_corners(rng):
    # The car covers the row's last two separators and the back line's end, all but the
    # separators' last 15 cm at the entrance: the row's lattice still places them.
    # Past the last one, asphalt where the next one's piece would be: the row ends there.
    lot = _two_rows_and_a_car(6.9, 10.4, 5.15, 10.3, 40.0)
    gaps = _found_within(lot, lot.detect(rng), [(3 * WIDTH_M - LINE_M / 2, 5.0), (3 * WIDTH_M + LINE_M / 2, 5.0),
                                                (4 * WIDTH_M - LINE_M / 2, 5.0)], 1.0)
    assert max(gaps) < 1.0, gaps


def test_a_stage_reads_its_thresholds_from_its_group_in_the_config():
    # Lines wider than any painted here: no stripe, so no spot; the same frame gives spots by default.
    lot = facing_rows()
    image = lot.render(np.random.default_rng(3))
    ground = preprocess(image, GSD_M)
    assert len(detect_spots(ground, SpotDetectorConfig()).spots) >= 3
    wide = detect_spots(ground, SpotDetectorConfig(stripes=StripeConfig(line_width_range_m=(0.3, 0.5))))
    assert wide.stripes == 0 and not wide.spots
