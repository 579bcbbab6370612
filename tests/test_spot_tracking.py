"""Spot ids and the map they build, whatever the view's rotation and scale.

The detections are made as the spot detector makes them on a lot of closed
boxes (a line across the entrance as well as the back): the spot's two ends
look alike, and the end the detector takes for the entrance is the one lower
in the image, so it changes as the view turns. Each detection is numbered the
detector's way (0 entrance-left, 1 entrance-right, 2 back-right, 3 back-left
of the end it took for the entrance), its unseen corners completed from the
nominal size on that reading.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from skygraph.frontend.spot_tracking import (
    SpotMap, SpotTracker, TrackerConfig, match_to_map, merge_same_spot, proper_outline, to_plane, turn_round,
    turned_round,
)
from skygraph.frontend.spots import DetectedSpot

WIDTH_M, DEPTH_M = 2.4, 4.9
IMAGE_PX = (1920, 1080)


def _spot_corners(entrance_left_m, into) -> np.ndarray:
    """4x2 map metres of a spot's inner corners, the contract's numbering."""
    into = np.asarray(into, float) / np.linalg.norm(into)
    left = np.array([-into[1], into[0]])
    e0 = np.asarray(entrance_left_m, float)
    return np.array([e0, e0 - WIDTH_M * left, e0 - WIDTH_M * left + DEPTH_M * into, e0 + DEPTH_M * into])


def _lot() -> list[np.ndarray]:
    """A row of six spots entered along +y, and the row facing it across a 7 m aisle."""
    row = [_spot_corners((1.2 + WIDTH_M * k + 0.1 * k, 0.0), (0, -1)) for k in range(6)]
    facing = [_spot_corners((0.1 * k + WIDTH_M * k, 7.0), (0, 1)) for k in range(6)]
    return row + facing


def _image_H_map(yaw_rad: float, px_per_m: float, centre_m) -> np.ndarray:
    """A nadir view: map metres to working pixels, the map point `centre_m` at the image
    centre, the image's up `yaw_rad` from the map's x, ground mirrored (v down)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    # Image right is the map direction (s, -c) and image down (-c, -s): a reflection.
    R = px_per_m * np.array([[s, -c], [-c, -s]])
    t = np.array(IMAGE_PX, float) / 2 - R @ np.asarray(centre_m, float)
    return np.array([[*R[0], t[0]], [*R[1], t[1]], [0.0, 0.0, 1.0]])


def _detect(corners_m: np.ndarray, image_H_map: np.ndarray, seen=(0, 1, 2, 3)) -> DetectedSpot | None:
    """What the detector reports of one closed-box spot: its end lower in the image read as the
    entrance, the corners `seen` (truth numbers) that fall in the image, the rest completed."""
    pixels = to_plane(image_H_map, corners_m)
    turned = (pixels[2, 1] + pixels[3, 1]) > (pixels[0, 1] + pixels[1, 1])
    inside = [c for c in seen if 0 <= pixels[c, 0] < IMAGE_PX[0] and 0 <= pixels[c, 1] < IMAGE_PX[1]]
    if not inside:
        return None
    number = (lambda c: (c + 2) % 4) if turned else (lambda c: c)
    # The detector's outline: its own numbering, completed from the first seen corner and the
    # nominal size along the direction it took for entrance to back.
    into = (corners_m[3] - corners_m[0]) / DEPTH_M * (-1 if turned else 1)
    left = np.array([-into[1], into[0]])
    first = inside[0]
    e0 = corners_m[first] - {0: 0 * left, 1: -WIDTH_M * left, 2: -WIDTH_M * left + DEPTH_M * into,
                             3: DEPTH_M * into}[number(first)]
    outline_m = np.array([e0, e0 - WIDTH_M * left, e0 - WIDTH_M * left + DEPTH_M * into, e0 + DEPTH_M * into])
    by_number = sorted((number(c), c) for c in inside)
    return DetectedSpot(tuple(n for n, _ in by_number), pixels[[c for _, c in by_number]],
                        to_plane(image_H_map, outline_m), 2)


def _fly(tracker: SpotTracker, lot: list[np.ndarray], frames: int, seen=(0, 1, 2, 3), start_m=(1.0, 3.5),
         drift_m=(12.0, 0.0), px_per_m=120.0):
    """The view turns through 180 degrees and zooms 1.5x from `px_per_m` while its centre drifts
    from `start_m` by `drift_m` (along the row: the drone following the car); every
    frame's detections go through the tracker into a map, as `skygraph park` does. Returns the
    map and, per physical corner (spot, truth corner), the (id, corner) it got in each frame."""
    spot_map = SpotMap()
    labels: dict[tuple[int, int], set[tuple[int, int]]] = {}
    for f in range(frames):
        share = f / (frames - 1)
        image_H_map = _image_H_map(math.pi / 2 + math.pi * share, px_per_m * (1 + 0.5 * share),
                                   np.asarray(start_m) + share * np.asarray(drift_m))
        map_H_image = np.linalg.inv(image_H_map)
        found = [(k, _detect(corners, image_H_map, seen)) for k, corners in enumerate(lot)]
        found = [(k, d) for k, d in found if d is not None]
        tracked = tracker.track(f, [d for _, d in found], map_H_image)
        for (k, detection), t in zip(found, tracked):
            spot_map.add(t.spot_id, t.spot.corner_index, to_plane(map_H_image, t.spot.corners_px))
            truth_number = turned_round(detection.corner_index) if _read_turned(detection, lot[k], map_H_image) \
                else detection.corner_index
            for truth_c, c in zip(truth_number, t.spot.corner_index):
                labels.setdefault((k, truth_c), set()).add((t.spot_id, c))
    return spot_map, labels


def _read_turned(detection: DetectedSpot, corners_m: np.ndarray, map_H_image: np.ndarray) -> bool:
    """True when the detection's numbering is the truth's turned round (for the checks)."""
    p = to_plane(map_H_image, detection.corners_px[:1])[0]
    return int(np.argmin(np.linalg.norm(corners_m - p, axis=1))) != detection.corner_index[0]


def test_the_detector_reading_used_here_turns_round_with_the_view():
    corners = _lot()[0]  # entered along -y: its entrance is the end at larger y
    entrance_up, entrance_down = _image_H_map(math.pi / 2, 60.0, (4.0, 3.5)), _image_H_map(-math.pi / 2, 60.0, (4.0, 3.5))
    as_is, turned = _detect(corners, entrance_down), _detect(corners, entrance_up)
    assert as_is.corner_index == turned.corner_index == (0, 1, 2, 3)
    # The same physical corners under other numbers once the view has turned round.
    assert np.allclose(to_plane(np.linalg.inv(entrance_down), as_is.corners_px), corners)
    assert np.allclose(to_plane(np.linalg.inv(entrance_up), turned.corners_px), corners[[2, 3, 0, 1]])


@pytest.mark.parametrize("method", ["homography", "centre"])
def test_a_row_seen_while_the_view_turns_round_and_zooms_maps_each_corner_once(method):
    lot = _lot()
    spot_map, labels = _fly(SpotTracker(TrackerConfig(method=method)), lot, frames=60)
    # Each physical corner kept one spot id and one corner number through the turn.
    assert labels and all(len(got) == 1 for got in labels.values()), \
        {k: v for k, v in labels.items() if len(v) > 1}
    # One map corner per physical corner seen, each where that corner is.
    mapped = [(s.spot_id, c, p) for s in spot_map.spots() for c, p in s.corners_m.items()]
    assert len(mapped) == len(labels)
    for (k, truth_c), got in labels.items():
        (spot_id, c), = got
        assert np.linalg.norm(spot_map.corner(spot_id, c) - lot[k][truth_c]) < 1e-6
    # Every spot of a row numbered one way round, those that came into view after the turn too:
    # the row's spots all face its aisle.
    for row in (range(0, 6), range(6, 12)):
        turned = {next(iter(labels[(k, 0)]))[1] for k in row if (k, 0) in labels}
        assert len(turned) == 1


def test_one_corner_seen_from_a_turning_view_stays_one_map_corner():
    # Only the spot's back-right corner is in sight (a parked car over the rest): the detector
    # numbers it 2 or 0 as the view turns, and completes the spot on the side it believes.
    lot = _lot()[:1]
    spot_map, labels = _fly(SpotTracker(TrackerConfig()), lot, frames=40, seen=(2,), start_m=lot[0][2] + (1.0, 0.0),
                            drift_m=(-2.0, 0.5))
    assert list(labels) == [(0, 2)] and len(labels[(0, 2)]) == 1, labels
    (got,) = labels[(0, 2)]
    assert len(spot_map) == 1
    mapped, = spot_map.spots()
    assert list(mapped.corners_m) == [got[1]]
    assert np.linalg.norm(mapped.corners_m[got[1]] - lot[0][2]) < 1e-6


def test_a_spot_read_from_its_other_end_comes_back_numbered_as_in_the_map():
    corners = _lot()[0]
    plane = np.eye(3)
    tracker = SpotTracker(TrackerConfig())
    first, = tracker.track(0, [DetectedSpot((0, 1, 2, 3), corners, corners, 2)], plane)
    again, = tracker.track(1, [DetectedSpot((2, 3), corners[[0, 1]], corners[[2, 3, 0, 1]], 2)], plane)
    assert (again.spot_id, again.spot.corner_index, again.turned) == (first.spot_id, (0, 1), True)
    assert np.array_equal(again.spot.corners_px, corners[[0, 1]])
    assert np.array_equal(turn_round(turn_round(again.spot)).outline_px, again.spot.outline_px)


def test_a_spot_reported_from_both_ends_in_one_frame_is_one_spot():
    corners = _lot()[0]
    tracker = SpotTracker(TrackerConfig())
    known, = tracker.track(0, [DetectedSpot((0, 1, 2, 3), corners, corners, 2)], np.eye(3))
    # The detector gives the spot twice: its back corners as read, and its entrance-right corner
    # from the other end (numbered 3, its outline completed the other way).
    as_read = DetectedSpot((2, 3), corners[[2, 3]], corners, 2)
    other_end = DetectedSpot((3,), corners[[1]], corners[[2, 3, 0, 1]], 1)
    tracked = tracker.track(1, [as_read, other_end], np.eye(3))
    assert [t.spot_id for t in tracked] == [known.spot_id, known.spot_id]
    merged, = merge_same_spot(tracked)
    assert merged.spot.corner_index == (1, 2, 3)
    assert np.array_equal(merged.spot.corners_px, corners[[1, 2, 3]])
    assert tracker.spot_count == 1


def test_a_new_spot_reported_twice_in_its_first_frame_is_one_spot():
    corners = _lot()[0]
    tracker = SpotTracker(TrackerConfig())
    tracked = tracker.track(0, [DetectedSpot((0, 1, 2, 3), corners, corners, 2),
                                DetectedSpot((2, 3), corners[[0, 1]], corners[[2, 3, 0, 1]], 2)], np.eye(3))
    assert [(t.spot_id, t.turned) for t in tracked] == [(1, False), (1, True)]
    assert tracker.spot_count == 1


def test_a_new_spot_takes_the_numbering_of_its_row():
    lot = _lot()
    tracker = SpotTracker(TrackerConfig())
    tracker.track(0, [DetectedSpot((0, 1, 2, 3), lot[0], lot[0], 2)], np.eye(3))
    # The next spot of the row read from its back, the first spot out of view.
    neighbour = lot[1][[2, 3, 0, 1]]
    new, = tracker.track(1, [DetectedSpot((0, 1, 2, 3), neighbour, neighbour, 2)], np.eye(3))
    assert new.spot_id == 2 and new.turned
    # A spot of the facing row keeps the detector's numbering: another row, another aisle side.
    facing, = tracker.track(2, [DetectedSpot((0, 1, 2, 3), lot[6], lot[6], 2)], np.eye(3))
    assert facing.spot_id == 3 and not facing.turned


def test_match_to_map_finds_corners_of_a_spot_read_from_its_other_end():
    lot = _lot()
    known = np.vstack(lot[:2])
    numbers = np.array([0, 1, 2, 3, 0, 1, 2, 3])
    # Spot 1's entrance corners, numbered as its back corners by a detector reading it turned round.
    rows = match_to_map(lot[1][[0, 1]] + 0.02, (2, 3), known, numbers, 0.2)
    assert rows == [4, 5]
    # As read: spot 0's corner 1 and spot 1's corner 0 lie a line width apart; each finds its own.
    assert match_to_map(lot[1][[0]], (0,), known, numbers, 0.2) == [4]
    assert match_to_map(lot[0][[1]], (1,), known, numbers, 0.2) == [1]
    assert match_to_map(lot[0][[1]] + 5.0, (1,), known, numbers, 0.2) == [None]


def test_a_folded_outline_is_no_spot():
    corners = _lot()[0]
    assert proper_outline(corners) and proper_outline(corners[::-1])
    # Herringbone: a parallelogram with 60 degree corners is a spot.
    assert proper_outline(np.array([[0.0, 0.0], [2.5, 0.0], [2.5 + 2.5, 4.3], [2.5, 4.3]]))
    # Entrance-left on back-right (two corners at one place), or the corners out of order.
    assert not proper_outline(corners[[0, 1, 0, 3]])
    assert not proper_outline(corners[[0, 2, 1, 3]])
