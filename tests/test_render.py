"""The planar renderer draws what cv2.projectPoints says, to well under 0.1 px."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from skygraph.datasets.paving import dji_4k_camera
from skygraph.datasets.render import Degradations, PlanarRenderer, finish_image, render_exposure, to_uint8, undistorted_rays
from skygraph.datasets.scene import (
    NADIR_R, PinholeCamera, Rig, Scene, Surface, UniformTexture, flat_pose, invert, marker_corners_site,
    marker_surface, pose, rot_x, rot_y, rot_z,
)
from skygraph.frontend.types import CameraModel, diagonal_intersection

DICTIONARY = "DICT_6X6_250"


@pytest.fixture(scope="module")
def camera() -> PinholeCamera:
    """The simulator's DJI-like camera at 960 x 540, distortion and all."""
    return dji_4k_camera().scaled(0.25)


@pytest.fixture(scope="module")
def renderer(camera) -> PlanarRenderer:
    return PlanarRenderer(camera)


def _detector() -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), params)


def _ground(size_m: float = 40.0) -> Surface:
    return Surface("ground", flat_pose(0, 0, 0, 0), size_m, size_m, UniformTexture((80, 80, 80)), layer=0, supersample=1)


def _nadir(x: float, y: float, altitude_m: float, tilt=(0.0, 0.0)) -> np.ndarray:
    """cam_T_site of a camera looking down with the image top to the north."""
    return invert(pose(NADIR_R @ rot_x(tilt[0]) @ rot_y(tilt[1]), (x, y, altitude_m)))


def test_undistorted_rays_are_the_inverse_of_projectpoints(camera):
    u, v = np.meshgrid(np.linspace(-1, camera.width_px, 97), np.linspace(-1, camera.height_px, 55))
    uv = np.column_stack([u.ravel(), v.ravel()])
    rays = undistorted_rays(camera, uv)
    back, _ = cv2.projectPoints(np.column_stack([rays, np.ones(len(rays))]), np.zeros(3), np.zeros(3),
                                camera.camera_matrix, camera.dist_coeffs)
    assert np.abs(back.reshape(-1, 2) - uv).max() < 1e-4
    # The distortion is real: at the image corner the ray is far from the pinhole one.
    pinhole = (uv - camera.camera_matrix[:2, 2]) / np.diag(camera.camera_matrix)[:2]
    assert np.abs(rays - pinhole).max() * camera.focal_px > 20


def test_scaled_camera_matches_frontend_pixel_centre_convention():
    full = dji_4k_camera()
    for factor in (0.25, 1 / 6, 0.5):
        ours = full.scaled(factor)
        theirs = CameraModel(full.width_px, full.height_px, full.camera_matrix, full.dist_coeffs).scaled(factor)
        assert (ours.width_px, ours.height_px) == (theirs.width_px, theirs.height_px)
        np.testing.assert_allclose(ours.camera_matrix, theirs.camera_matrix, atol=1e-12)


def test_marker_corner_convention_upright_from_above(camera, renderer):
    """Corner 0..3 = marker-frame (-s/2,+s/2), (+s/2,+s/2), (+s/2,-s/2), (-s/2,-s/2); a
    marker lying flat with yaw 0 (x east, y north) looks upright from above with the
    image top to the north: corner 0 top-left, then clockwise in the image."""
    size = 0.5
    for yaw_deg, first_corner_at in ((0, "top-left"), (90, "bottom-left"), (180, "bottom-right"), (-90, "top-right")):
        site_T_marker = flat_pose(0.3, -0.2, 0.0, math.radians(yaw_deg))
        cam_T_site = _nadir(0.3, -0.2, 4.0)
        image = to_uint8(renderer.render(cam_T_site, [_ground(), marker_surface("m", DICTIONARY, 7, size, site_T_marker)]))
        corners, ids, _ = _detector().detectMarkers(image)
        assert ids is not None and ids.ravel().tolist() == [7]
        detected = corners[0].reshape(4, 2)
        expected = camera.project(marker_corners_site(site_T_marker, size), cam_T_site)
        assert np.abs(detected - expected).max() < 0.5
        centre = detected.mean(axis=0)
        quadrant = ("top" if detected[0, 1] < centre[1] else "bottom") + "-" + ("left" if detected[0, 0] < centre[0] else "right")
        assert quadrant == first_corner_at, f"yaw {yaw_deg}"
        # Clockwise as displayed (v down): positive shoelace area in image coordinates.
        x, y = detected[:, 0], detected[:, 1]
        assert np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0
    # The marker frame itself: corner 0 at (-s/2, +s/2), i.e. north-west at yaw 0.
    np.testing.assert_allclose(marker_corners_site(np.eye(4), 1.0)[:, :2], [[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]])


def test_edges_land_exactly_where_the_projection_puts_them():
    """Row by row, the summed coverage of a rotated rectangle equals the exact width
    of its projection at that row: both edges right to 0.01 px, at any angle."""
    f = 500.0
    camera = PinholeCamera(200, 200, [[f, 0, 99.5], [0, f, 99.5], [0, 0, 1]], np.zeros(5))
    renderer = PlanarRenderer(camera)
    rng = np.random.default_rng(5)
    errors = []
    for _ in range(8):
        width, height = 0.1, 0.2
        site_T_plane = pose(np.diag([1.0, -1.0, -1.0]) @ rot_z(rng.uniform(-0.6, 0.6)), (*rng.uniform(-0.01, 0.01, 2), 1.0))
        square = Surface("s", site_T_plane, width, height, UniformTexture((255, 255, 255), height / width))
        image = renderer.render(np.eye(4), [square])[..., 0] / 255.0
        tl, tr, br, bl = camera.project(square.corners_site(), np.eye(4))
        x_at = lambda p, q, v: p[0] + (q[0] - p[0]) * (v - p[1]) / (q[1] - p[1])  # noqa: E731
        for row in range(200):
            if row - 0.5 > max(tl[1], tr[1]) + 1 and row + 0.5 < min(bl[1], br[1]) - 1:
                errors.append(image[row].sum() - (x_at(tr, br, row) - x_at(tl, bl, row)))
    errors = np.array(errors)
    assert len(errors) > 300
    assert np.abs(errors).max() < 0.02 and np.sqrt(np.mean(errors ** 2)) < 0.005


@pytest.mark.slow
def test_coverage_with_distortion_matches_a_point_sampled_reference(camera, renderer):
    """Every pixel's coverage of a tilted, rotated square near the image corner (where
    the distortion is largest) agrees with 40 x 40 point samples per pixel, each
    traced through the exact inverse of cv2.projectPoints onto the plane."""
    cam_T_site = _nadir(0.0, 0.0, 3.0, tilt=(0.08, -0.05))
    # Centred on the ground point seen at pixel (60, 55), near the top-left corner.
    ray = invert(cam_T_site)[:3, :3] @ np.append(undistorted_rays(camera, [[60.0, 55.0]])[0], 1.0)
    centre = invert(cam_T_site)[:3, 3] + ray * (-invert(cam_T_site)[2, 3] / ray[2])
    site_T_square = flat_pose(centre[0], centre[1], 0.0, 0.4)
    square = Surface("s", site_T_square, 0.16, 0.16, UniformTexture((255, 255, 255)), layer=1)
    image = renderer.render(cam_T_site, [square])[..., 0] / 255.0
    v, u = np.nonzero(image > 0)
    assert u.min() > 5 and v.min() > 5 and u.max() < 120 and v.max() < 110 and u.max() - u.min() > 20
    n = 40
    offsets = (np.arange(n) + 0.5) / n - 0.5
    box_u = np.arange(u.min() - 1, u.max() + 2)
    box_v = np.arange(v.min() - 1, v.max() + 2)
    su, sv = np.meshgrid((box_u[:, None] + offsets).ravel(), (box_v[:, None] + offsets).ravel())
    rays = np.column_stack([undistorted_rays(camera, np.column_stack([su.ravel(), sv.ravel()])), np.ones(su.size)])
    plane_T_cam = invert(site_T_square) @ invert(cam_T_site)
    origin = plane_T_cam[:3, 3]
    directions = rays @ plane_T_cam[:3, :3].T
    along = -origin[2] / directions[:, 2]
    hit = origin[:2] + along[:, None] * directions[:, :2]
    inside = (np.abs(hit[:, 0]) <= 0.08) & (np.abs(hit[:, 1]) <= 0.08)
    reference = inside.reshape(len(box_v), n, len(box_u), n).mean(axis=(1, 3))
    rendered = image[box_v[0]:box_v[-1] + 1, box_u[0]:box_u[-1] + 1]
    edge = (reference > 0) & (reference < 1)
    difference = rendered - reference
    # The reference itself quantises coverage to 1/40 at edge pixels.
    assert edge.sum() > 80
    assert np.abs(difference).max() < 0.015
    assert np.sqrt(np.mean(difference[edge] ** 2)) < 0.005
    assert abs(difference.sum()) < 0.05


def test_detected_corners_agree_with_projectpoints(camera, renderer, rng):
    """The self-test: a clean frame with distortion, twelve markers across the whole
    image at random yaws, found by ArucoDetector with CORNER_REFINE_SUBPIX.

    The residual is cornerSubPix's own: on an L-shaped corner its window sees the
    blurred vertex and pulls the estimate ~0.1-0.3 px inwards (it does the same on
    an analytically drawn square), so the marker centres, where the inward pulls
    cancel, agree far better than single corners."""
    altitude = 4.0
    surfaces = [_ground()]
    truth = {}
    for k, (x, y) in enumerate((x, y) for x in np.linspace(-0.6, 0.6, 4) * altitude * 0.75
                               for y in np.linspace(-0.3, 0.3, 3) * altitude):
        site_T_marker = flat_pose(x + rng.uniform(-0.1, 0.1), y + rng.uniform(-0.1, 0.1), 0.0, rng.uniform(-math.pi, math.pi))
        truth[k] = site_T_marker
        surfaces.append(marker_surface(f"m{k}", DICTIONARY, k, 0.5, site_T_marker))
    cam_T_site = _nadir(0.0, 0.0, altitude, tilt=tuple(rng.uniform(-0.05, 0.05, 2)))
    image = to_uint8(renderer.render(cam_T_site, surfaces))
    corners, ids, _ = _detector().detectMarkers(image)
    assert ids is not None and len(ids) >= 10
    corner_errors, centre_errors = [], []
    for found, marker_id in zip(corners, ids.ravel()):
        detected = found.reshape(4, 2).astype(np.float64)
        expected = camera.project(marker_corners_site(truth[int(marker_id)], 0.5), cam_T_site)
        corner_errors.append(np.linalg.norm(detected - expected, axis=1))
        centre_errors.append(np.linalg.norm(diagonal_intersection(detected) - diagonal_intersection(expected)))
    corner_errors = np.concatenate(corner_errors)
    assert np.sqrt(np.mean(corner_errors ** 2)) < 0.25
    assert corner_errors.max() < 0.4
    assert np.sqrt(np.mean(np.square(centre_errors))) < 0.08


def test_nearer_planes_cover_farther_ones(camera, renderer):
    """Painter's order: a plate above a ground marker hides it; a marker on the plate shows."""
    cam_T_site = _nadir(0.0, 0.0, 5.0)
    hidden = marker_surface("ground-marker", DICTIONARY, 3, 0.5, flat_pose(0, 0, 0, 0))
    plate = Surface("plate", flat_pose(0, 0, 1.0, 0.3), 1.2, 1.2, UniformTexture((40, 180, 220)), layer=3)
    on_top = marker_surface("top-marker", DICTIONARY, 4, 0.3, flat_pose(0.05, 0, 1.01, 0.3), layer=4)
    for order in ([_ground(), hidden, plate, on_top], [on_top, plate, hidden, _ground()]):
        _, ids, _ = _detector().detectMarkers(to_uint8(renderer.render(cam_T_site, order)))
        assert ids is not None and ids.ravel().tolist() == [4]


def test_motion_blur_smears_along_the_image_motion(camera, renderer):
    """A marker crossing the view during a 1/50 s exposure: the frame is the average
    over the exposure, smeared along the motion (east = image right) only, and
    centred on where the marker is at mid-exposure."""
    speed = 3.0  # m/s east
    body = (Surface("plate", pose(np.eye(3), (0, 0, 0.5)), 0.4, 0.4, UniformTexture((230, 230, 230)), layer=2),)
    scene = Scene((_ground(),), (Rig("cart", body, lambda t: flat_pose(speed * t, 0.0, 0.0, 0.0)),))
    site_T_cam = invert(_nadir(0.0, 0.0, 4.0))
    sharp = render_exposure(renderer, scene, lambda t: site_T_cam, 0.0, 0.0)[..., 0] - 80
    blurred = render_exposure(renderer, scene, lambda t: site_T_cam, 0.0, 1 / 50)[..., 0] - 80
    smear = speed / 50 * camera.focal_px / 3.5
    assert smear > 6

    def extent(image, axis):
        idx = np.nonzero(image.sum(axis=axis) > 1e-3)[0]
        return idx.max() - idx.min()

    assert extent(blurred, 0) - extent(sharp, 0) == pytest.approx(smear, abs=2)
    assert extent(blurred, 1) == extent(sharp, 1)
    u = np.arange(camera.width_px)
    centroid = lambda image: float((image.sum(axis=0) * u).sum() / image.sum())  # noqa: E731
    assert centroid(blurred) == pytest.approx(centroid(sharp), abs=0.05)
    assert blurred.sum() == pytest.approx(sharp.sum(), rel=1e-3)  # light is only moved


def test_degradations_noise_gain_and_jpeg(rng):
    flat = np.full((120, 160, 3), 100.0, dtype=np.float32)
    clean = finish_image(flat, Degradations(), 1.0, rng)
    assert np.all(clean == 100)
    noisy = finish_image(flat, Degradations(sensor_noise_dn=3.0), 1.0, np.random.default_rng(1)).astype(float)
    expected_sigma = 3.0 * math.sqrt(1 + 100 / 128)  # read noise plus shot noise at 100 DN
    assert noisy.std() == pytest.approx(expected_sigma, rel=0.05)
    assert noisy.mean() == pytest.approx(100, abs=0.1)
    brighter = finish_image(flat, Degradations(), 1.2, rng)
    assert np.all(brighter == 120)
    texture = (rng.random((120, 160, 3)) * 255).astype(np.float32)
    jpeg = finish_image(texture, Degradations(jpeg_quality=50), 1.0, rng)
    assert 2 < np.abs(jpeg.astype(float) - to_uint8(texture)).mean() < 60
    again = finish_image(flat, Degradations(sensor_noise_dn=3.0), 1.0, np.random.default_rng(1))
    assert np.array_equal(again, noisy.astype(np.uint8))
