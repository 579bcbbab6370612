"""Marker detection on real photos with published reference detections, and on
renders whose corners are known exactly (the pixel convention)."""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from skygraph.frontend.markers import CORNER_REFINE_EDGES, DEFAULT_OVERRIDES, DetectorConfig, MarkerDetector, normalise_overrides

DATA = Path(__file__).parent / "data" / "markers"
GOLD = yaml.safe_load((DATA / "aruco_opencv_tutorial.yaml").read_text())
NASA_IMAGES = sorted(p.stem for p in (DATA / "apriltag_reference").glob("*.txt"))

# OpenCV's own defaults (its test_aruco_tutorial.cpp runs with these).
OPENCV_DEFAULTS = {"cornerRefinementMethod": "none", "relativeCornerRefinmentWinSize": 0.3}


def _tutorial(realdata: Path) -> Path:
    return realdata / "aruco_opencv_tutorial"


def _config(realdata: Path, dictionary: str, overrides=None, backend="auto") -> DetectorConfig:
    return DetectorConfig(dictionary, overrides or {}, backend, base_dir=_tutorial(realdata))


def _apriltag_reference(stem: str) -> list[np.ndarray]:
    """Reference corners converted to OpenCV's order and pixel convention."""
    tags = []
    for line in (DATA / "apriltag_reference" / f"{stem}.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            numbers = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
            tags.append(np.reshape(numbers[1:], (4, 2))[[1, 0, 3, 2]] - 0.5)
    return tags


def _worst_corner_error(found, reference: np.ndarray) -> float:
    """Largest corner distance to the closest detection, in pixels (inf if none)."""
    errors = [np.linalg.norm(m.corners_px - reference, axis=1).max() for m in found]
    return min(errors, default=float("inf"))


def _nasa_errors(realdata: Path, config: DetectorConfig) -> np.ndarray:
    detector = MarkerDetector(config)
    errors = []
    for stem in NASA_IMAGES:
        found = detector.decode(cv2.imread(str(realdata / "apriltag_36h11_nasa" / f"{stem}.jpg")))
        errors += [_worst_corner_error(found, tag) for tag in _apriltag_reference(stem)]
    return np.array(errors)


def _render(marker: np.ndarray, corners_px: np.ndarray, size_wh: tuple[int, int], rng, blur_px=0.8) -> np.ndarray:
    """The marker image mapped so its outer corners land exactly on `corners_px`
    (OpenCV convention), rendered 8x finer and box-filtered down, then blurred, dimmed and noised."""
    k = 8
    n = marker.shape[0]
    outer = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
    # Fine pixel U covers coarse u with U + 0.5 = k (u + 0.5).
    H = cv2.getPerspectiveTransform(outer.astype(np.float32), (k * corners_px + (k - 1) / 2).astype(np.float32))
    fine = cv2.warpPerspective(marker, H, (size_wh[0] * k, size_wh[1] * k), flags=cv2.INTER_LINEAR, borderValue=255)
    image = cv2.resize(fine, size_wh, interpolation=cv2.INTER_AREA).astype(np.float64)
    image = cv2.GaussianBlur(image, (0, 0), blur_px) * 0.7 + 40 + rng.normal(0, 2.0, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def _random_quad(rng, centre, side_px) -> np.ndarray:
    angle = rng.uniform(0, 2 * np.pi)
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side_px / 2
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return square @ rotation.T + centre + rng.uniform(-0.08, 0.08, (4, 2)) * side_px


# ---------------------------------------------------------------------------
# OpenCV's tutorial photos: OpenCV's own expected ids and corners


@pytest.mark.parametrize("image_name", list(GOLD["images"]))
def test_tutorial_photos_give_opencvs_expected_ids_and_corners_with_opencv_defaults(realdata, image_name):
    gold = GOLD["images"][image_name]
    detector = MarkerDetector(_config(realdata, gold["dictionary"], OPENCV_DEFAULTS, backend="opencv"))
    result = detector.detect(cv2.imread(str(_tutorial(realdata) / image_name)))
    found = result.by_id()
    assert sorted(found) == sorted(gold["markers"])
    assert result.rejected_ids == ()
    for marker_id, corners in gold["markers"].items():
        error = np.abs(found[marker_id].corners_px - np.reshape(corners, (4, 2))).max()
        assert error <= GOLD["tolerance_px"], f"{image_name} id {marker_id}: corner off by {error:.2f} px"


@pytest.mark.parametrize("image_name", list(GOLD["images"]))
def test_default_subpix_refinement_keeps_every_tutorial_id(realdata, image_name):
    gold = GOLD["images"][image_name]
    result = MarkerDetector(_config(realdata, gold["dictionary"])).detect(cv2.imread(str(_tutorial(realdata) / image_name)))
    assert sorted(result.by_id()) == sorted(gold["markers"])
    assert result.rejected_ids == ()
    # Refinement moves corners, but only by what separates a pixel grid point from the edge crossing.
    moved = [np.linalg.norm(result.by_id()[i].corners_px - np.reshape(c, (4, 2)), axis=1).max() for i, c in gold["markers"].items()]
    assert 0.1 < np.mean(moved) < 1.5 and max(moved) < 2.5


CHARUCO_PHOTOS = ["aruco_opencv_tutorial/choriginal.jpg", "aruco_opencv_tutorial/chocclusion_original.jpg",
                  "charuco_opencv_calib/img_00.jpg", "charuco_opencv_calib/img_02.jpg", "charuco_opencv_calib/img_03.jpg"]


def _board_fit_rms_px(realdata: Path, image_path: str, overrides) -> float:
    """RMS of marker corners about the best plane-to-image homography (after
    undistortion with the tutorial's camera): corner noise plus a fixed floor
    of print and lens-model error."""
    storage = cv2.FileStorage(str(_tutorial(realdata) / "tutorial_camera_params.yml"), cv2.FILE_STORAGE_READ)
    K, dist = storage.getNode("camera_matrix").mat(), storage.getNode("distortion_coefficients").mat()
    storage.release()
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, dictionary)
    board_xy = {int(i): np.reshape(p, (4, 3))[:, :2] for i, p in zip(board.getIds(), board.getObjPoints())}
    result = MarkerDetector(DetectorConfig("DICT_6X6_250", overrides, "opencv")).detect(cv2.imread(str(realdata / image_path)))
    assert len(result.markers) == 17 if "occlusion" not in image_path else len(result.markers) == 13
    plane = np.concatenate([board_xy[m.marker_id] for m in result.markers])
    image = np.concatenate([m.corners_px for m in result.markers])
    ideal = cv2.undistortPoints(image.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    H, _ = cv2.findHomography(plane, ideal, 0)
    fitted = cv2.perspectiveTransform(plane.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((fitted - ideal) ** 2, axis=1))))


@pytest.mark.parametrize("image_path", CHARUCO_PHOTOS)
def test_default_refinement_fits_real_charuco_boards_better_than_opencv_defaults(realdata, image_path):
    ours = _board_fit_rms_px(realdata, image_path, {})
    unrefined = _board_fit_rms_px(realdata, image_path, OPENCV_DEFAULTS)
    opencv_subpix = _board_fit_rms_px(realdata, image_path, {**OPENCV_DEFAULTS, "cornerRefinementMethod": "subpix"})
    assert ours < 0.85 * unrefined
    assert ours < opencv_subpix


# ---------------------------------------------------------------------------
# The apriltag library's regression photos: its own reference detections


def test_apriltag_backend_finds_95_percent_of_reference_tags_within_half_a_pixel(realdata):
    errors = _nasa_errors(realdata, DetectorConfig("DICT_APRILTAG_36h11"))
    assert len(errors) == 47
    assert np.sum(errors <= 0.5) >= 0.95 * len(errors), np.round(errors, 2)


def test_plain_opencv_finds_fewer_reference_tags_and_misplaces_their_corners(realdata):
    errors = _nasa_errors(realdata, DetectorConfig("DICT_APRILTAG_36h11", OPENCV_DEFAULTS, "opencv"))
    located = errors < 5.0
    assert np.sum(located) <= 40  # 36 measured
    assert np.sum(errors <= 0.5) < 0.5 * np.sum(located)


def test_opencv_apriltag_refinement_is_exact_but_finds_fewer_once_its_half_pixel_is_removed(realdata):
    errors = _nasa_errors(realdata, DetectorConfig("DICT_APRILTAG_36h11", {"cornerRefinementMethod": "apriltag"}, "opencv"))
    located = errors < 5.0
    assert 10 <= np.sum(located) < 0.95 * len(errors)  # 25 measured
    assert np.all(errors[located] <= 0.5)


def test_opencv_and_apriltag_backends_agree_on_the_pixel_convention_in_real_photos(realdata):
    apriltag = MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11"))
    opencv = MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11", backend="opencv"))
    differences = []
    for stem in NASA_IMAGES:
        image = cv2.imread(str(realdata / "apriltag_36h11_nasa" / f"{stem}.jpg"))
        reference = apriltag.decode(image)
        for marker in opencv.decode(image):
            closest = min(reference, key=lambda m: np.abs(m.corners_px - marker.corners_px).max())
            if np.abs(closest.corners_px - marker.corners_px).max() < 2.0:
                differences.append(marker.corners_px - closest.corners_px)
    assert len(differences) >= 25
    # A half-pixel convention slip would show as a mean of 0.5 in both axes.
    assert np.all(np.abs(np.concatenate(differences).mean(axis=0)) < 0.2)


def test_an_id_seen_on_many_tags_is_rejected_in_that_frame(realdata):
    image = cv2.imread(str(realdata / "apriltag_36h11_nasa" / f"{NASA_IMAGES[0]}.jpg"))
    result = MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11")).detect(image, frame=3, stamp_ns=120_000_000)
    assert result.markers == () and result.rejected_ids == (0,)
    assert (result.frame, result.stamp_ns) == (3, 120_000_000)


def test_diamond_ids_repeat_as_opencv_expects_and_repeated_ids_are_rejected(realdata):
    from skygraph.config.detector import load_detector_config

    spec = GOLD["diamond_id_counts"]
    overrides = {**load_detector_config(_tutorial(realdata) / spec["params"]), **spec["overrides"]}
    detector = MarkerDetector(_config(realdata, spec["dictionary"], overrides, backend="opencv"))
    image = cv2.imread(str(_tutorial(realdata) / spec["image"]))
    assert Counter(m.marker_id for m in detector.decode(image)) == Counter(spec["counts"])
    result = detector.detect(image)
    assert [m.marker_id for m in result.markers] == [i for i, n in spec["counts"].items() if n == 1]
    assert result.rejected_ids == tuple(sorted(i for i, n in spec["counts"].items() if n > 1))


def test_ids_outside_the_known_set_are_rejected(realdata):
    image = cv2.imread(str(_tutorial(realdata) / "singlemarkersoriginal.jpg"))
    result = MarkerDetector(DetectorConfig("DICT_6X6_250")).detect(image, known_ids={40, 98, 7})
    assert [m.marker_id for m in result.markers] == [40, 98]
    assert result.rejected_ids == (23, 62, 124, 203)


# ---------------------------------------------------------------------------
# Renders with exactly known corners: order and pixel convention of every backend


@pytest.mark.parametrize("dictionary, overrides, backend", [
    ("DICT_6X6_250", {}, "opencv"),
    ("DICT_APRILTAG_36h11", {}, "apriltag"),
    ("DICT_APRILTAG_36h11", {"cornerRefinementMethod": "apriltag"}, "opencv"),
])
def test_corners_land_on_the_true_corners_in_opencv_pixel_convention(rng, dictionary, overrides, backend):
    detector = MarkerDetector(DetectorConfig(dictionary, overrides, backend))
    errors = []
    for _ in range(8):
        marker_id = int(rng.integers(0, 50))
        truth = _random_quad(rng, np.array([110.0, 95.0]), 90.0)
        image = _render(cv2.aruco.generateImageMarker(detector.dictionary, marker_id, 320), truth, (220, 190), rng)
        result = detector.detect(image)
        assert [m.marker_id for m in result.markers] == [marker_id]
        marker = result.markers[0]
        errors.append(marker.corners_px - truth)
        true_area = 0.5 * abs(_cross(truth[2] - truth[0], truth[3] - truth[1]))
        assert marker.area_ratio == pytest.approx(true_area / (220 * 190), rel=0.03)
        assert np.linalg.norm(marker.centre_px - _diagonals_meet(truth)) < 0.3
    errors = np.concatenate(errors)
    assert np.all(np.abs(errors.mean(axis=0)) < 0.1), errors.mean(axis=0)  # no half-pixel slip
    assert np.sqrt(np.mean(np.sum(errors**2, axis=1))) < 0.3


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _diagonals_meet(q: np.ndarray) -> np.ndarray:
    a, b = q[2] - q[0], q[3] - q[1]
    return q[0] + _cross(q[1] - q[0], b) / _cross(a, b) * a


def test_default_subpix_beats_unrefined_corners_on_small_renders(rng):
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    errors = {"default": [], "unrefined": [], "contour_inward": []}
    detectors = {
        "default": MarkerDetector(DetectorConfig("DICT_6X6_250")),
        "unrefined": MarkerDetector(DetectorConfig("DICT_6X6_250", OPENCV_DEFAULTS)),
        "contour": MarkerDetector(DetectorConfig("DICT_6X6_250", {"cornerRefinementMethod": "contour"})),
    }
    for _ in range(10):
        truth = _random_quad(rng, np.array([45.0, 45.0]), 30.0)  # 30 px: a marker seen from altitude
        image = _render(cv2.aruco.generateImageMarker(dictionary, 7, 320), truth, (90, 90), rng)
        for name, detector in detectors.items():
            found = detector.detect(image).by_id()
            assert 7 in found, name
            if name == "contour":
                towards_centre = truth.mean(axis=0) - truth
                towards_centre /= np.linalg.norm(towards_centre, axis=1, keepdims=True)
                errors["contour_inward"].append(np.sum((found[7].corners_px - truth) * towards_centre, axis=1))
            else:
                errors[name].append(np.linalg.norm(found[7].corners_px - truth, axis=1))
    rms = {name: float(np.sqrt(np.mean(np.square(e)))) for name, e in errors.items() if name != "contour_inward"}
    assert rms["default"] < 0.6 * rms["unrefined"], rms
    assert np.mean(errors["contour_inward"]) > 0.4  # why contour is not the default


@pytest.mark.parametrize("dictionary", ["DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h11"])
def test_apriltag_backend_matches_opencv_ids_and_corner_order_at_every_rotation(dictionary):
    apriltag = MarkerDetector(DetectorConfig(dictionary, backend="apriltag"))
    opencv = MarkerDetector(DetectorConfig(dictionary, backend="opencv"))
    assert apriltag.backend == "apriltag" and opencv.backend == "opencv"
    for marker_id in (0, 5, 29):
        for quarter_turns in range(4):
            image = np.full((260, 260), 255, np.uint8)
            image[50:210, 50:210] = np.rot90(cv2.aruco.generateImageMarker(opencv.dictionary, marker_id, 160), quarter_turns)
            image = cv2.GaussianBlur(image, (0, 0), 1.0)
            a, o = apriltag.detect(image).markers, opencv.detect(image).markers
            assert [m.marker_id for m in a] == [m.marker_id for m in o] == [marker_id]
            assert np.abs(a[0].corners_px - o[0].corners_px).max() < 0.3


@pytest.mark.slow
def test_many_apriltag_detectors_can_come_and_go_without_corrupting_memory():
    # pupil-apriltags' own destructor frees in the wrong order and aborts the
    # process a few detectors later; run in a child so a crash fails this test only.
    code = (
        "import gc, numpy as np\n"
        "from skygraph.frontend.markers import DetectorConfig, MarkerDetector\n"
        "for _ in range(40):\n"
        "    for name in ('DICT_APRILTAG_16h5', 'DICT_APRILTAG_36h11'):\n"
        "        MarkerDetector(DetectorConfig(name)).detect(np.full((40, 40), 255, np.uint8))\n"
        "    gc.collect()\n"
    )
    child = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], capture_output=True, text=True, timeout=120)
    assert child.returncode == 0, child.stderr[-500:]


def test_gray_and_colour_images_give_the_same_detections(realdata):
    colour = cv2.imread(str(_tutorial(realdata) / "choriginal.jpg"))
    detector = MarkerDetector(DetectorConfig("DICT_6X6_250"))
    a, b = detector.detect(colour), detector.detect(cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY))
    assert [m.marker_id for m in a.markers] == [m.marker_id for m in b.markers]
    assert all(np.array_equal(x.corners_px, y.corners_px) for x, y in zip(a.markers, b.markers))
    with pytest.raises(ValueError, match="uint8"):
        detector.detect(colour.astype(np.float32))


# ---------------------------------------------------------------------------
# Configuration


def test_unknown_parameter_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"minMarkerPerimeterRat: .*did you mean minMarkerPerimeterRate\?.*adaptiveThreshWinSizeMin"):
        DetectorConfig("DICT_6X6_250", {"minMarkerPerimeterRat": 0.01})


@pytest.mark.parametrize("name, value", [("adaptiveThreshWinSizeMin", 3.5), ("minMarkerPerimeterRate", "small"),
                                         ("detectInvertedMarker", 2), ("cornerRefinementMethod", "sharp"),
                                         ("cornerRefinementMethod", 7), ("minMarkerPerimeterRate", float("nan"))])
def test_a_badly_typed_parameter_names_the_field(name, value):
    with pytest.raises(ValueError, match=f"^{name}: expected"):
        DetectorConfig("DICT_6X6_250", {name: value})


def test_parameters_are_normalised_and_layered_over_our_defaults():
    overrides = normalise_overrides({"cornerRefinementMethod": "CORNER_REFINE_CONTOUR", "adaptiveThreshWinSizeMin": 5.0,
                                     "useAruco3Detection": 1, "adaptiveThreshConstant": 9})
    assert overrides == {"cornerRefinementMethod": cv2.aruco.CORNER_REFINE_CONTOUR, "adaptiveThreshWinSizeMin": 5,
                         "useAruco3Detection": True, "adaptiveThreshConstant": 9.0}
    config = DetectorConfig("DICT_6X6_250", {"adaptiveThreshWinSizeMin": 5})
    assert config.parameters == {**DEFAULT_OVERRIDES, "adaptiveThreshWinSizeMin": 5}
    # Our default: corners fitted on the sides' edges (unbiased; cornerSubPix pulls them inward).
    assert config.parameters["cornerRefinementMethod"] == CORNER_REFINE_EDGES


def test_values_opencv_would_reject_while_detecting_fail_at_construction():
    with pytest.raises(ValueError, match="adaptiveThreshWinSizeMin >= 3"):
        MarkerDetector(DetectorConfig("DICT_6X6_250", {"adaptiveThreshWinSizeMin": 1}))


def test_backend_choice():
    assert MarkerDetector(DetectorConfig("DICT_6X6_250")).backend == "opencv"
    assert MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11")).backend == "apriltag"
    # pupil-apriltags has no tag36h10: OpenCV reads it.
    assert MarkerDetector(DetectorConfig("DICT_APRILTAG_36h10")).backend == "opencv"
    with pytest.raises(ValueError, match="apriltag"):
        MarkerDetector(DetectorConfig("DICT_6X6_250", backend="apriltag"))
    with pytest.raises(ValueError, match="backend"):
        DetectorConfig("DICT_6X6_250", backend="fast")
    with pytest.raises(ValueError, match="unknown marker dictionary"):
        MarkerDetector(DetectorConfig("DICT_6X6_25"))
    detector = MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11", {"adaptiveThreshConstant": 5, "minMarkerPerimeterRate": 0.1}))
    assert detector.ignored_overrides == ("adaptiveThreshConstant",)


def test_apriltag_backend_honours_the_minimum_marker_size(realdata):
    image = cv2.imread(str(realdata / "apriltag_36h11_nasa" / f"{NASA_IMAGES[0]}.jpg"))
    every = MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11")).decode(image)
    limit = 0.16  # perimeter over the longer image side (799 px): 128 px
    large = MarkerDetector(DetectorConfig("DICT_APRILTAG_36h11", {"minMarkerPerimeterRate": limit})).decode(image)
    assert 0 < len(large) < len(every)
    assert all(m.perimeter_px >= limit * 799 for m in large)
