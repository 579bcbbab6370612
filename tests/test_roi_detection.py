"""Predicted-region detection (skygraph.frontend.roi_detection) gives full-frame detection's
markers and corners: on a simulated follow flight with truth, and on synthetic
frames where a marker jumps, appears or is printed twice."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from skygraph.datasets.paving import simulate_paving
from skygraph.datasets.scene import invert, marker_corners_site
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.roi_detection import Region, RoiConfig, RoiDetector, merge_regions
from skygraph.cli.specs import parse_noise
from skygraph.paving.simulate import paving_config
from skygraph.simulation import camera_model

DICT = "DICT_6X6_250"
ARUCO = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)


@pytest.fixture(scope="module")
def follow_flight():
    """16 frames (5 fps) of a PID-followed roller at 14 m, 960 px, mild noise."""
    config = paving_config(seed=5, frames=16, fps=5.0, width_px=960, altitude_m=14.0, follow=True,
                           degradations=parse_noise("mild"))
    flight = simulate_paving(config)
    return flight, [flight.render_frame(i) for i in range(config.frames)]


def _truth(flight, frame: int) -> dict[int, np.ndarray]:
    camera, cam_T_site = flight.camera, invert(flight.site_T_cam[frame])
    corners_by_id = {m.marker_id: m.corners_site() for m in flight.markers}
    corners_by_id.update({t.marker_id: marker_corners_site(t.site_T_marker(frame), t.marker_size_m) for t in flight.targets})
    out = {}
    for marker_id, corners in corners_by_id.items():
        uv = camera.project(corners, cam_T_site)
        if np.all(uv >= 0) and np.all(uv[:, 0] <= camera.width_px - 1) and np.all(uv[:, 1] <= camera.height_px - 1):
            out[marker_id] = uv
    return out


@pytest.mark.slow
def test_regions_find_the_full_frame_markers_with_identical_corners_on_a_follow_flight(follow_flight):
    flight, images = follow_flight
    camera = camera_model(flight.reported_camera)
    known = {m.marker_id for m in flight.markers} | {t.marker_id for t in flight.targets}
    full = MarkerDetector(DetectorConfig(DICT), camera)
    # Whole-frame searches at 640 px (2/3 scale) every 4 frames, so both the downscale and the prediction are used.
    roi = RoiDetector(DetectorConfig(DICT), camera, RoiConfig(coarse_width_px=640, search_interval_frames=4))
    expected = found_full = found_roi = 0
    differences, errors = [], []
    for frame, image in enumerate(images):
        truth = _truth(flight, frame)
        a = full.detect(image, frame, 0, known).by_id()
        b = roi.detect(image, frame, 0, known).by_id()
        expected += len(truth)
        found_full += sum(i in a for i in truth)
        found_roi += sum(i in b for i in truth)
        for marker_id in set(a) & set(b):
            differences.append(np.max(np.abs(a[marker_id].corners_px - b[marker_id].corners_px)))
            if marker_id in truth:
                errors.append(np.linalg.norm(b[marker_id].corners_px - truth[marker_id], axis=1))
    counts = roi.counts()
    assert expected >= 40 and found_full >= 0.7 * expected
    assert found_roi >= found_full - 0.01 * expected
    assert max(differences) < 1e-6  # the same pixels, refined together on the full image
    assert np.sqrt(np.mean(np.concatenate(errors) ** 2)) < 0.3
    assert counts.searched_fraction < 0.35 and counts.coarse_searches < len(images)


@pytest.mark.slow
def test_small_markers_of_a_low_resolution_hover_are_found_in_every_frame():
    """16 px markers (640 px, 12 m): the whole-frame search of the first frame must not
    lose one that the full-frame detector finds, or every frame until the next search
    lacks it (a marker entering the view later waits for that search, by design)."""
    config = paving_config(seed=2, frames=4, fps=25.0, width_px=640, altitude_m=12.0, follow=False,
                           degradations=parse_noise("mild"))
    flight = simulate_paving(config)
    camera = camera_model(flight.reported_camera)
    full = MarkerDetector(DetectorConfig(DICT), camera)
    roi = RoiDetector(DetectorConfig(DICT), camera)
    first = None
    for frame in range(config.frames):
        image = flight.render_frame(frame)
        expected = set(full.detect(image, frame, 0).by_id())
        first = expected if first is None else first
        assert set(roi.detect(image, frame, 0).by_id()) >= expected & first, frame
    assert len(first) >= 4


def _tile(marker_id: int, side_px: int = 48) -> np.ndarray:
    return cv2.copyMakeBorder(cv2.aruco.generateImageMarker(ARUCO, marker_id, side_px), 12, 12, 12, 12,
                              cv2.BORDER_CONSTANT, value=255)


def _frame(markers: dict[int, tuple[int, int]] | list[tuple[int, tuple[int, int]]], size=(720, 1280)) -> np.ndarray:
    """Grey ground with upright marker tiles pasted at (x, y) top-left corners."""
    image = np.full(size, 120, np.uint8)
    for marker_id, (x, y) in (markers.items() if isinstance(markers, dict) else markers):
        tile = _tile(marker_id)
        image[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
    return cv2.GaussianBlur(image, (0, 0), 0.7)


def test_a_marker_that_jumps_is_found_in_the_same_frame_by_a_whole_frame_search():
    roi = RoiDetector(DetectorConfig(DICT), roi=RoiConfig(search_interval_frames=100))
    still = {3: (100, 100), 4: (600, 300)}
    first = roi.detect(_frame(still), 0)
    assert sorted(first.by_id()) == [3, 4]
    jumped = roi.detect(_frame({3: (100, 100), 4: (1000, 600)}), 1)
    assert sorted(jumped.by_id()) == [3, 4]
    assert jumped.by_id()[4].corners_px[0] == pytest.approx([1011.5, 611.5], abs=1.0)
    assert roi.counts().searches_on_missing == 1


def test_a_new_marker_is_found_at_the_next_scheduled_search_not_before():
    roi = RoiDetector(DetectorConfig(DICT), roi=RoiConfig(search_interval_frames=3))
    seen = []
    for frame in range(5):
        markers = {3: (100 + 4 * frame, 100)}
        if frame >= 1:
            markers[7] = (800, 400)  # appears in frame 1; frames 0 and 3 are searched whole
        seen.append(sorted(roi.detect(_frame(markers), frame).by_id()))
    assert seen == [[3], [3], [3], [3, 7], [3, 7]]
    assert roi.counts().coarse_searches == 2 and roi.counts().searches_on_missing == 0


def test_an_id_printed_twice_is_rejected_as_full_frame_detection_rejects_it():
    image = _frame([(5, (100, 100)), (5, (700, 400)), (6, (400, 100))])
    full = MarkerDetector(DetectorConfig(DICT)).detect(image, 0)
    roi = RoiDetector(DetectorConfig(DICT)).detect(image, 0)
    assert [m.marker_id for m in roi.markers] == [m.marker_id for m in full.markers] == [6]
    assert roi.rejected_ids == full.rejected_ids == (5,)


def test_unknown_ids_are_rejected_and_tracked_markers_need_no_whole_frame_search():
    roi = RoiDetector(DetectorConfig(DICT), roi=RoiConfig(search_interval_frames=50))
    for frame in range(6):
        found = roi.detect(_frame({3: (100 + 6 * frame, 100 + 3 * frame), 9: (500, 500)}), frame, known_ids={3})
        assert [m.marker_id for m in found.markers] == [3] and found.rejected_ids == (9,)
    counts = roi.counts()
    assert counts.coarse_searches == 1 and counts.searched_fraction < 0.25


def test_frames_finished_after_later_frames_were_searched_get_detects_answers():
    # skygraph.paving.frames refines a frame while the next ones are searched.
    frames = [_frame({3: (100 + 7 * k, 100 + 2 * k), 4: (600, 300 - 5 * k), 8: (900, 500)}) for k in range(6)]
    whole = RoiDetector(DetectorConfig(DICT), roi=RoiConfig(search_interval_frames=4))
    expected = [whole.detect(image, k, 40 * k, known_ids={3, 4}) for k, image in enumerate(frames)]
    split = RoiDetector(DetectorConfig(DICT), roi=RoiConfig(search_interval_frames=4))
    searched = [split.search(image, k, 40 * k, known_ids={3, 4}) for k, image in enumerate(frames)]
    for want, got in zip(expected, map(split.finish, searched)):
        assert (got.frame, got.stamp_ns, got.rejected_ids) == (want.frame, want.stamp_ns, want.rejected_ids) == \
            (got.frame, got.stamp_ns, (8,))
        assert [m.marker_id for m in got.markers] == [m.marker_id for m in want.markers] == [3, 4]
        for a, b in zip(got.markers, want.markers):
            assert np.array_equal(a.corners_px, b.corners_px)


def test_a_bgr_frame_gets_the_corners_of_its_grey_version():
    # Grey levels converted only in the boxes searched are the whole frame's.
    from_bgr, from_grey = (RoiDetector(DetectorConfig(DICT), roi=RoiConfig(search_interval_frames=10))
                           for _ in range(2))
    for k in range(4):
        bgr = cv2.cvtColor(_frame({3: (100 + 5 * k, 100), 4: (600, 300 + 4 * k)}), cv2.COLOR_GRAY2BGR)
        bgr[:, :, 0] = np.clip(bgr[:, :, 0].astype(int) + 9, 0, 255)  # not a grey picture: its conversion matters
        a = from_bgr.detect(bgr, k).by_id()
        b = from_grey.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), k).by_id()
        assert sorted(a) == sorted(b) == [3, 4]
        assert all(np.array_equal(a[i].corners_px, b[i].corners_px) for i in a)
    assert from_bgr.counts().coarse_searches == 1  # frames 1-3: only their regions converted


def test_overlapping_regions_merge_until_none_overlap():
    merged = merge_regions([Region(0, 0, 10, 10), Region(20, 0, 30, 10), Region(5, 5, 25, 8), Region(50, 50, 60, 60)])
    assert sorted((r.x0, r.y0, r.x1, r.y1) for r in merged) == [(0, 0, 30, 10), (50, 50, 60, 60)]


@pytest.mark.parametrize("field, value", [("coarse_width_px", 10), ("search_interval_frames", 0),
                                          ("margin_sides", 0.0), ("max_track_gap_frames", 0)])
def test_config_rejects_values_that_cannot_work(field, value):
    with pytest.raises(ValueError, match=field):
        RoiConfig(**{field: value})


def test_the_apriltag_backend_searches_the_whole_frame_as_marker_detector_does():
    family = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    image = np.full((480, 640), 120, np.uint8)
    for marker_id, (x, y) in {2: (60, 80), 8: (380, 240)}.items():
        tile = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(family, marker_id, 80), 16, 16, 16, 16,
                                  cv2.BORDER_CONSTANT, value=255)
        image[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
    roi = RoiDetector(DetectorConfig("DICT_APRILTAG_36h11"))
    full = MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11"))
    assert roi.backend == "apriltag"
    for frame in range(3):
        a, b = roi.detect(image, frame).markers, full.detect(image, frame).markers
        assert [m.marker_id for m in a] == [m.marker_id for m in b] == [2, 8]
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x.corners_px, y.corners_px)
