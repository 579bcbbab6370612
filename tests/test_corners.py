"""Edge refinement of marker corners (skygraph.frontend.corners): on rendered flights,
whose corners are exact to ~0.005 px, the corners are unbiased where
cornerSubPix pulls them inwards; on real ChArUco photos they fit the board
better; occluded and cut-off sides fall back."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from skygraph.datasets.paving import dji_4k_camera
from skygraph.datasets.render import Degradations, PlanarRenderer, finish_image, render_exposure
from skygraph.datasets.scene import (
    NADIR_R, ImageTexture, Scene, Surface, flat_pose, fractal_noise, marker_corners_site, marker_surface, pose, rot_x,
    rot_y, rot_z,
)
from skygraph.frontend.corners import refine_corners_on_edges, refine_markers_on_edges
from skygraph.frontend.markers import CORNER_REFINE_EDGES, DEFAULT_OVERRIDES, DetectorConfig, MarkerDetector
from skygraph.frontend.types import CameraModel, diagonal_intersection

DICTIONARY = "DICT_6X6_250"
CELLS = 8  # 6x6 bits and the black border


@pytest.fixture(scope="module")
def renderer() -> PlanarRenderer:
    """The simulator's DJI-like camera at 960 x 540, distortion and all."""
    return PlanarRenderer(dji_4k_camera().scaled(0.25))


@pytest.fixture(scope="module")
def camera_model(renderer) -> CameraModel:
    c = renderer.camera
    return CameraModel(c.width_px, c.height_px, c.camera_matrix, c.dist_coeffs)


def _detector(method: str, camera: CameraModel | None = None) -> MarkerDetector:
    return MarkerDetector(DetectorConfig(DICTIONARY, {"cornerRefinementMethod": method}, "opencv"), camera)


def _flight_frame(renderer: PlanarRenderer, rng, marker_px: float, degradations=Degradations(), speed_mps=0.0):
    """One frame of a nadir flight 10 m up (tilted up to 7 degrees, drifting at
    `speed_mps` through the exposure) over textured ground with 12 markers of
    about `marker_px` pixels at random yaws on a jittered grid; the 8-bit image
    and the true corners (distorted pixels) by marker id."""
    camera = renderer.camera
    altitude = 10.0
    size = marker_px * altitude / camera.camera_matrix[0, 0]
    site_R_cam = rot_z(rng.uniform(-math.pi, math.pi)) @ NADIR_R @ rot_x(rng.uniform(-0.12, 0.12)) @ rot_y(rng.uniform(-0.12, 0.12))
    heading = rng.uniform(-math.pi, math.pi)
    velocity = speed_mps * np.array([math.cos(heading), math.sin(heading), 0.0])

    def site_T_cam_at(t_s: float) -> np.ndarray:
        return pose(site_R_cam, np.array([0.0, 0.0, altitude]) + velocity * t_s)

    site_T_cam = site_T_cam_at(0.0)
    ids = rng.choice(250, 12, replace=False)
    markers = []
    for k, (gu, gv) in enumerate(np.stack(np.meshgrid(np.linspace(0.12, 0.88, 4), np.linspace(0.2, 0.8, 3)), -1).reshape(-1, 2)):
        uv = np.array([gu * camera.width_px, gv * camera.height_px]) + rng.uniform(-0.04, 0.04, 2) * camera.width_px
        ray = cv2.undistortPoints(uv.reshape(1, 1, 2), camera.camera_matrix, camera.dist_coeffs).ravel()
        direction = site_T_cam[:3, :3] @ np.array([ray[0], ray[1], 1.0])
        ground = site_T_cam[:3, 3] - direction * site_T_cam[2, 3] / direction[2]
        markers.append((int(ids[k]), flat_pose(ground[0], ground[1], 0.0, rng.uniform(-math.pi, math.pi))))
    n = 3000  # 2 cm texels over 60 m
    grey = np.clip(95 + 14 * fractal_noise((n, n), rng, scales_px=(1, 3, 12, 60), weights=(0.45, 0.3, 0.15, 0.1)), 0, 255)
    texture = np.dstack([grey, grey, grey, np.full_like(grey, 255)]).astype(np.uint8)
    surfaces = [Surface("ground", flat_pose(0, 0, 0, 0), 60.0, 60.0, ImageTexture(texture), layer=0, supersample=1)]
    surfaces += [marker_surface(f"m{i}", DICTIONARY, i, size, T) for i, T in markers]
    linear = render_exposure(renderer, Scene(tuple(surfaces)), site_T_cam_at, 0.0, degradations.exposure_s)
    image = finish_image(linear, degradations, 1.0, rng)
    cam_T_site = np.linalg.inv(site_T_cam)
    truth = {i: camera.project(marker_corners_site(T, size), cam_T_site) for i, T in markers}
    return image, truth


def _errors(detector: MarkerDetector, frames) -> dict[str, np.ndarray]:
    """Per corner: inward offset (towards the marker's centre, px) and distance
    to the truth (px); per side: detected over true length."""
    inward, distance, side = [], [], []
    for image, truth in frames:
        for marker in detector.detect(image).markers:
            true = truth[marker.marker_id]
            towards = diagonal_intersection(true) - true
            towards /= np.linalg.norm(towards, axis=1, keepdims=True)
            error = marker.corners_px - true
            inward += list(np.sum(error * towards, axis=1))
            distance += list(np.linalg.norm(error, axis=1))
            lengths = [np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1) for c in (marker.corners_px, true)]
            side += list(lengths[0] / lengths[1])
    return {"inward": np.array(inward), "distance": np.array(distance), "side": np.array(side)}


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


# ---------------------------------------------------------------------------
# Rendered flights: bias, RMS and marker size


@pytest.mark.slow
@pytest.mark.parametrize("marker_px", [12, 17, 25])
def test_edge_corners_are_unbiased_where_subpix_pulls_them_inwards(renderer, rng, marker_px):
    frames = [_flight_frame(renderer, rng, marker_px) for _ in range(2)]
    edges, subpix = _errors(_detector("edges"), frames), _errors(_detector("subpix"), frames)
    assert len(edges["inward"]) >= 40 and len(edges["inward"]) == len(subpix["inward"])
    assert abs(edges["inward"].mean()) < 0.05, edges["inward"].mean()
    assert _rms(edges["distance"]) <= _rms(subpix["distance"])
    assert abs(edges["side"].mean() - 1.0) < 0.003
    # What the smoother saw: small markers 1-5 % too small (measured 0.45 px
    # inwards at 12 px, 0.18 at 17, 0.05 at 25).
    if marker_px <= 17:
        assert subpix["inward"].mean() > 0.1 and subpix["side"].mean() < 0.985


@pytest.mark.parametrize("degradations, speed_mps", [
    (Degradations(sensor_noise_dn=2.0, optics_blur_px=0.7), 0.0),
    (Degradations(sensor_noise_dn=2.0, optics_blur_px=0.5, exposure_s=1 / 100, jpeg_quality=75), 3.0),
])
@pytest.mark.slow
def test_edge_corners_stay_unbiased_through_noise_blur_motion_and_jpeg(renderer, rng, degradations, speed_mps):
    frames = [_flight_frame(renderer, rng, 20, degradations, speed_mps) for _ in range(2)]
    edges, subpix = _errors(_detector("edges"), frames), _errors(_detector("subpix"), frames)
    assert len(edges["inward"]) >= 40
    assert abs(edges["inward"].mean()) < 0.05, edges["inward"].mean()
    assert _rms(edges["distance"]) <= _rms(subpix["distance"])
    assert abs(edges["side"].mean() - 1.0) < 0.003
    assert subpix["inward"].mean() > 0.15  # blur makes cornerSubPix's pull worse


@pytest.mark.slow
def test_the_camera_takes_the_lens_bend_out_of_large_markers(renderer, camera_model, rng):
    # 70 px markers at 960 px: barrel distortion bows their sides by ~0.1 px.
    frames = [_flight_frame(renderer, rng, 70)]
    plain, lens = _errors(_detector("edges"), frames), _errors(_detector("edges", camera_model), frames)
    assert len(lens["distance"]) >= 32
    assert _rms(lens["distance"]) < 0.02 and abs(lens["inward"].mean()) < 0.005
    assert _rms(plain["distance"]) > 2 * _rms(lens["distance"])


@pytest.mark.slow
@pytest.mark.parametrize("with_lens", [False, True])
def test_band_pixels_ruled_out_row_by_row_are_only_those_the_exact_test_rejects(renderer, camera_model, rng,
                                                                                monkeypatch, with_lens):
    # 70 px markers at 960 px, through the lens (its linear stand-in's error bound
    # matters most there) and without: the corners from every pixel of each band's
    # box, as the fit took them before, are the same.
    import skygraph.frontend.corners as corners

    image, _ = _flight_frame(renderer, rng, 70)
    found = _detector("none").detect(image).markers
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    camera = camera_model if with_lens else None
    quick = refine_markers_on_edges(gray, [m.corners_px for m in found], CELLS, camera)

    def whole_boxes(centre, slabs, lo, hi):
        no_slabs = [(np.zeros_like(f), np.ones(len(centre))) for f, _ in slabs]
        return band_pixels(centre, no_slabs, lo, hi)

    band_pixels = corners._band_pixels
    monkeypatch.setattr(corners, "_band_pixels", whole_boxes)
    slow = refine_markers_on_edges(gray, [m.corners_px for m in found], CELLS, camera)
    assert len(found) >= 8
    for a, b in zip(quick, slow):
        assert np.array_equal(a.refined, b.refined) and np.array_equal(a.corners_px, b.corners_px)


@pytest.mark.slow
def test_markers_refined_together_match_markers_refined_one_by_one(renderer, rng):
    image, truth = _flight_frame(renderer, rng, 17)
    found = _detector("none").detect(image).markers
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    together = refine_markers_on_edges(gray, [m.corners_px for m in found], CELLS)
    for marker, batch in zip(found, together):
        alone = refine_corners_on_edges(gray, marker.corners_px, CELLS)
        assert np.array_equal(alone.refined, batch.refined)
        assert np.abs(alone.corners_px - batch.corners_px).max() < 1e-6
        assert batch.refined.all() and np.all(batch.blur_px < 0.6) and np.all(batch.residual < 10)


# ---------------------------------------------------------------------------
# Sides that cannot be fitted


def _one_marker(rng, centre=(60.0, 60.0), angle_rad=None, side_px=40.0, size=(120, 120)) -> tuple[np.ndarray, np.ndarray]:
    """A marker drawn 8x finer and box-filtered down, mildly blurred and noised,
    on a white quiet zone and grey ground; its true corners."""
    k = 8
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), 7, 8 * 40)
    board = np.full((10 * 40, 10 * 40), 255, np.uint8)
    board[40:-40, 40:-40] = marker
    angle = rng.uniform(0, 2 * np.pi) if angle_rad is None else angle_rad
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side_px / 2
    truth = square @ rotation.T + np.asarray(centre)
    outer = (square * 10 / 8) @ rotation.T + np.asarray(centre)
    edge = np.array([[0, 0], [400, 0], [400, 400], [0, 400]], np.float32) - 0.5
    H = cv2.getPerspectiveTransform(edge, (k * outer + (k - 1) / 2).astype(np.float32))
    fine = cv2.warpPerspective(board, H, (size[0] * k, size[1] * k), flags=cv2.INTER_LINEAR, borderValue=100)
    image = cv2.resize(fine, size, interpolation=cv2.INTER_AREA).astype(np.float64)
    image = cv2.GaussianBlur(image, (0, 0), 0.6) * 0.8 + 20 + rng.normal(0, 1.5, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8), truth


def test_a_clean_drawn_marker_gets_all_four_corners_to_a_few_hundredths(rng):
    image, truth = _one_marker(rng)
    start = truth + rng.uniform(-0.8, 0.8, (4, 2))
    result = refine_corners_on_edges(image, start, CELLS)
    assert result.refined.all()
    assert np.linalg.norm(result.corners_px - truth, axis=1).max() < 0.05


def test_an_occluded_side_keeps_its_corners_and_the_others_are_refined(rng):
    image, truth = _one_marker(rng)
    # A dark leaf over the middle of side 1 (corners 1 and 2), quiet zone and border.
    middle, along = (truth[1] + truth[2]) / 2, truth[2] - truth[1]
    outward = middle - truth.mean(axis=0)
    outward /= np.linalg.norm(outward)
    leaf = np.array([middle - 0.4 * along - 3 * outward, middle + 0.4 * along - 3 * outward,
                     middle + 0.4 * along + 6 * outward, middle - 0.4 * along + 6 * outward])
    cv2.fillPoly(image, [np.round(leaf).astype(np.int32)], 70)
    start = truth + rng.uniform(-0.5, 0.5, (4, 2))
    result = refine_corners_on_edges(image, start, CELLS)
    assert result.refined.tolist() == [True, False, False, True]
    assert np.array_equal(result.corners_px[1:3], start[1:3])
    assert np.linalg.norm(result.corners_px[[0, 3]] - truth[[0, 3]], axis=1).max() < 0.1
    assert np.isnan(result.blur_px[1]) and np.all(np.isfinite(result.blur_px[[0, 2, 3]]))


def test_a_leaf_on_a_fraction_of_a_side_is_ignored(rng):
    image, truth = _one_marker(rng)
    middle, along = (truth[1] + truth[2]) / 2, truth[2] - truth[1]
    cv2.circle(image, tuple(int(v) for v in np.round(middle + 0.2 * along)), 3, 70, -1)
    result = refine_corners_on_edges(image, truth + rng.uniform(-0.5, 0.5, (4, 2)), CELLS)
    assert result.refined.all()
    assert np.linalg.norm(result.corners_px - truth, axis=1).max() < 0.1


def test_a_side_cut_by_the_image_border_keeps_its_corners(rng):
    # The top side 1.5 px below the image's first row: its band reaches above it.
    image, truth = _one_marker(rng, centre=(60.0, 21.5), angle_rad=0.02)
    assert truth[:2, 1].min() > 0.5
    result = refine_corners_on_edges(image, truth + rng.uniform(-0.3, 0.3, (4, 2)), CELLS)
    assert result.refined.tolist() == [False, False, True, True]
    assert np.linalg.norm(result.corners_px[2:] - truth[2:], axis=1).max() < 0.1


def test_the_detector_gives_corners_whose_sides_do_not_fit_to_subpix(rng, monkeypatch):
    import skygraph.frontend.markers

    image, truth = _one_marker(rng)
    subpix = _detector("subpix").detect(image).by_id()[7].corners_px

    def two_sides_unfitted(gray, corners, cells_across, camera=None):
        kept = np.array([True, False, False, True])
        return tuple(type(r)(np.where(kept[:, None], r.corners_px, start), kept, r.blur_px, r.residual)
                     for r, start in zip(refine_markers_on_edges(gray, corners, cells_across, camera), corners))

    edges = _detector("edges").detect(image).by_id()[7].corners_px
    monkeypatch.setattr(skygraph.frontend.markers, "refine_markers_on_edges", two_sides_unfitted)
    mixed = _detector("edges").detect(image).by_id()[7].corners_px
    np.testing.assert_allclose(mixed[1:3], subpix[1:3], atol=1e-4)
    np.testing.assert_array_equal(mixed[[0, 3]], edges[[0, 3]])
    assert np.linalg.norm(edges - truth, axis=1).max() < 0.05 < np.linalg.norm(subpix - truth, axis=1).max()


def test_bad_input_is_refused_with_the_name_of_the_argument():
    gray = np.zeros((20, 20), np.uint8)
    with pytest.raises(ValueError, match="gray"):
        refine_corners_on_edges(np.zeros((20, 20, 3), np.uint8), np.zeros((4, 2)), CELLS)
    with pytest.raises(ValueError, match="corners_px"):
        refine_corners_on_edges(gray, np.zeros((3, 2)), CELLS)
    with pytest.raises(ValueError, match="corners_px"):
        refine_corners_on_edges(gray, np.full((4, 2), np.nan), CELLS)
    with pytest.raises(ValueError, match="cells_across"):
        refine_corners_on_edges(gray, np.zeros((4, 2)), 2)
    assert refine_markers_on_edges(gray, [], CELLS) == ()
    # A degenerate quadrilateral is no marker: the input comes back, unrefined.
    result = refine_corners_on_edges(gray, np.array([[5.0, 5], [6, 5], [6, 6], [5, 6]]), CELLS)
    assert not result.refined.any() and result.corners_px.tolist() == [[5, 5], [6, 5], [6, 6], [5, 6]]


# ---------------------------------------------------------------------------
# Real photos and the detector's options


def _board_fit_rms_px(realdata, image_path: str, method: str) -> float:
    """RMS of marker corners about the best board-to-image homography, after
    undistortion with the tutorial's camera."""
    storage = cv2.FileStorage(str(realdata / "aruco_opencv_tutorial" / "tutorial_camera_params.yml"), cv2.FILE_STORAGE_READ)
    K, dist = storage.getNode("camera_matrix").mat(), storage.getNode("distortion_coefficients").mat()
    storage.release()
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    board_xy = {int(i): np.reshape(p, (4, 3))[:, :2] for i, p in zip(board.getIds(), board.getObjPoints())}
    markers = _detector(method).detect(cv2.imread(str(realdata / image_path))).markers
    plane = np.concatenate([board_xy[m.marker_id] for m in markers])
    ideal = cv2.undistortPoints(np.concatenate([m.corners_px for m in markers]).reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    H, _ = cv2.findHomography(plane, ideal, 0)
    return float(np.sqrt(np.mean(np.sum((cv2.perspectiveTransform(plane.reshape(-1, 1, 2), H).reshape(-1, 2) - ideal) ** 2, axis=1))))


def test_edge_corners_fit_real_charuco_boards_better_than_subpix(realdata):
    photos = ["aruco_opencv_tutorial/choriginal.jpg", "aruco_opencv_tutorial/chocclusion_original.jpg",
              "charuco_opencv_calib/img_00.jpg", "charuco_opencv_calib/img_02.jpg", "charuco_opencv_calib/img_03.jpg"]
    edges = np.array([_board_fit_rms_px(realdata, p, "edges") for p in photos])
    subpix = np.array([_board_fit_rms_px(realdata, p, "subpix") for p in photos])
    assert np.all(edges < subpix), (edges, subpix)  # measured 0.40-0.60 px vs 0.64-0.76 px
    assert edges.mean() < 0.8 * subpix.mean()


def test_edges_is_the_opencv_backends_default_and_can_be_named():
    assert DEFAULT_OVERRIDES["cornerRefinementMethod"] == CORNER_REFINE_EDGES
    for name in ("edges", "CORNER_REFINE_EDGES", CORNER_REFINE_EDGES):
        assert DetectorConfig(DICTIONARY, {"cornerRefinementMethod": name}).overrides["cornerRefinementMethod"] == CORNER_REFINE_EDGES


@pytest.mark.slow
def test_detect_command_takes_refine_edges(renderer, rng, tmp_path):
    from skygraph.cli import main

    image, truth = _flight_frame(renderer, rng, 25)
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), image)
    out = tmp_path / "d.jsonl"
    assert main(["detect", str(path), "--dictionary", DICTIONARY, "--refine", "edges", "--out", str(out)]) == 0
    markers = json.loads(out.read_text().splitlines()[0])["markers"]
    assert len(markers) >= 10
    errors = [np.linalg.norm(np.array(m["corners"]) - truth[m["id"]], axis=1) for m in markers]
    assert np.sqrt(np.mean(np.square(errors))) < 0.05
