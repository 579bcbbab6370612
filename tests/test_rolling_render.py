"""A rolling shutter rendered exactly: every image row at its own time.

Row r of a frame of time t0 is seen at t0 + r / H x readout, the camera and every
surface posed at that instant (PlanarRenderer.render_rolling). Pinned here: a row
is bit for bit that row of a global-shutter render at the row's time; a readout
of 0 is the global shutter bit for bit; detected corners sit where
rolling_projection (each corner at its own row's time) puts them, as closely as
a global-shutter render's corners sit on the frame-time projection, and far
from the frame-time projection; motion blur averages rolling sub-exposures.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skygraph.config import load_camera
from skygraph.datasets.paving import PavingConfig, dji_4k_camera
from skygraph.datasets.render import PlanarRenderer, blur_samples, render_exposure, to_uint8
from skygraph.datasets.rolling_shutter import rolling_projection
from skygraph.datasets.scene import (
    NADIR_R, ImageTexture, PinholeCamera, Rig, Scene, Surface, flat_pose, marker_corners_site, marker_surface, pose,
    premultiplied, rot_z,
)
from skygraph.errors import ConfigError
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.types import CameraModel
from skygraph.paving.simulate import paving_config
from skygraph.parking.simulate import parking_config

ROOT = Path(__file__).resolve().parents[1]

DICTIONARY = "DICT_6X6_250"
READOUT_S = 0.03


def _camera(readout_s: float, scale: float = 1 / 6) -> PinholeCamera:
    """The simulator's DJI-like camera (640 x 360 by default), distortion and all."""
    return dataclasses.replace(dji_4k_camera().scaled(scale), readout_time_s=readout_s)


@pytest.fixture(scope="module")
def rolling() -> PlanarRenderer:
    return PlanarRenderer(_camera(READOUT_S))


@pytest.fixture(scope="module")
def global_() -> PlanarRenderer:
    return PlanarRenderer(_camera(0.0))


def _textured(name: str, site_T_plane, width_m: float, height_m: float, rng, layer: int, texels: int = 48) -> Surface:
    """A plane of random colours, coarse enough that every render samples the same
    texture level (so rows of two renders can agree bit for bit)."""
    rows = max(2, round(texels * height_m / width_m))
    image = premultiplied((rng.random((rows, texels, 3)) * 255).astype(np.float32))
    return Surface(name, site_T_plane, width_m, height_m, ImageTexture(image), layer=layer, supersample=1 if layer == 0 else None)


def _moving_scene(rng) -> tuple[Scene, object]:
    """Textured ground and plates, a cart crossing at 3 m/s while turning; and a camera
    5 m up flying at 8 m/s north-east (~15 px of image motion over the readout)."""
    ground = _textured("ground", flat_pose(0, 0, 0, 0), 40.0, 40.0, rng, layer=0, texels=64)
    plates = [_textured(f"plate{k}", flat_pose(x, y, 0.0, 0.4 * k), 0.7, 0.5, rng, layer=1)
              for k, (x, y) in enumerate([(-2.0, 0.6), (0.4, -0.9), (1.8, 1.1), (3.0, -0.2)])]
    body = (_textured("cart.top", pose(np.eye(3), (0.0, 0.0, 0.6)), 0.9, 0.6, rng, layer=2),)
    cart = Rig("cart", body, lambda t: flat_pose(-1.0 + 3.0 * t, -0.5, 0.0, 0.5 * t))
    scene = Scene((ground, *plates), (cart,))
    return scene, lambda t: pose(NADIR_R, (-1.0 + 6.0 * t, -0.5 + 5.0 * t, 5.0))


def test_a_row_is_the_global_render_of_its_own_time(rng, rolling, global_):
    """Known answer: row r of the rolling frame equals, bit for bit, row r of a
    global-shutter render at t0 + r / H x readout (camera translating, cart moving)."""
    scene, site_T_cam_at = _moving_scene(rng)
    t0 = 0.2
    image = rolling.render_rolling(scene, site_T_cam_at, t0)
    H = rolling.camera.height_px
    row_times = t0 + rolling.camera.row_delay_s(np.arange(H))
    for r in (0, 97, 181, 250, H - 1):
        t = float(row_times[r])
        reference = global_.render_scene(scene, site_T_cam_at(t), t)
        assert np.array_equal(image[r], reference[r]), f"row {r}"
    # The readout shows: the last row differs from the frame-time render's.
    at_t0 = global_.render_scene(scene, site_T_cam_at(t0), t0)
    assert np.abs(image[-1] - at_t0[-1]).mean() > 5


def test_zero_readout_and_a_still_scene_are_the_global_shutter_bit_for_bit(rng, rolling, global_):
    scene, site_T_cam_at = _moving_scene(rng)
    expected = global_.render_scene(scene, site_T_cam_at(0.1), 0.1)
    assert np.array_equal(global_.render_rolling(scene, site_T_cam_at, 0.1), expected)
    assert np.array_equal(render_exposure(global_, scene, site_T_cam_at, 0.1), expected)
    # With a readout, but nothing moving: every row's homography is the frame's.
    still = Scene(scene.static)
    hover = site_T_cam_at(0.1)
    rolled = rolling.render_rolling(still, lambda t: hover, 0.1)
    assert np.array_equal(rolled, global_.render_scene(still, hover, 0.1))


def test_motion_blur_averages_rolling_sub_exposures(rng, rolling, global_):
    """Each sub-exposure rolls: row r of the blurred frame is the mean of global
    renders at the sub-exposure times plus row r's delay."""
    scene, site_T_cam_at = _moving_scene(rng)
    camera = rolling.camera
    t0, exposure = 0.2, 1 / 500
    blurred = render_exposure(rolling, scene, site_T_cam_at, t0, exposure)
    samples = blur_samples(camera, scene, site_T_cam_at, t0, exposure)
    assert samples >= 3
    r = 300
    total = None
    for k in range(samples):
        t = float((t0 + exposure * ((k + 0.5) / samples - 0.5)) + camera.row_delay_s(np.arange(camera.height_px))[r])
        row = global_.render_scene(scene, site_T_cam_at(t), t)[r]
        total = row if total is None else total + row
    assert np.array_equal(blurred[r], total / samples)


def test_rolling_projection_known_answers():
    """An undistorted nadir camera h = 4 m up: flying east at V, a point keeps its
    row and moves by f V v R / (h H) along it; flying north (up the image), the
    fixed point solves v (1 - f V R / (h H)) = cy + f (V t0 - Y) / h."""
    f, h, V, R, t0 = 500.0, 4.0, 6.0, 0.02, 0.1
    camera = PinholeCamera(640, 360, [[f, 0, 319.5], [0, f, 179.5], [0, 0, 1]], np.zeros(5), readout_time_s=R)
    points = np.array([[0.5, 0.3, 0.0], [-1.0, -0.8, 0.0], [0.2, 1.0, 0.0]])
    H = camera.height_px
    east = rolling_projection(camera, points, lambda t: pose(NADIR_R, (V * t, 0.0, h)), t0)
    v = 179.5 - f * points[:, 1] / h
    np.testing.assert_allclose(east[:, 1], v, atol=1e-9)
    np.testing.assert_allclose(east[:, 0], 319.5 + f * (points[:, 0] - V * (t0 + v * R / H)) / h, atol=1e-7)
    north = rolling_projection(camera, points, lambda t: pose(NADIR_R, (0.0, V * t, h)), t0)
    expected_v = (179.5 + f * (V * t0 - points[:, 1]) / h) / (1 - f * V * R / (h * H))
    np.testing.assert_allclose(north[:, 1], expected_v, atol=1e-6)
    # A global shutter is cv2.projectPoints at the frame's time; moving points are followed.
    still = dataclasses.replace(camera, readout_time_s=0.0)
    at_t0 = rolling_projection(still, points, lambda t: pose(NADIR_R, (V * t, 0.0, h)), t0)
    np.testing.assert_allclose(at_t0[:, 0], 319.5 + f * (points[:, 0] - V * t0) / h, atol=1e-9)
    riding = rolling_projection(camera, lambda t: points + [V * t, 0.0, 0.0], lambda t: pose(NADIR_R, (V * t, 0.0, h)), t0)
    np.testing.assert_allclose(riding, np.column_stack([319.5 + f * points[:, 0] / h, v]), atol=1e-9)


def _corner_errors(camera: PinholeCamera, site_T_cam_at, scene: Scene, truth: dict, t0: float):
    """(markers found, |detected - rolling_projection| per corner px, |detected -
    frame-time projection|, |rolling_projection - frame-time projection|) in the frame
    of time t0, found by the frontend's detector (its edge refinement)."""
    image = to_uint8(PlanarRenderer(camera).render_rolling(scene, site_T_cam_at, t0))
    model = CameraModel(camera.width_px, camera.height_px, camera.camera_matrix, camera.dist_coeffs)
    found = MarkerDetector(DetectorConfig(DICTIONARY), model).decode(image)
    at_t0 = dataclasses.replace(camera, readout_time_s=0.0)
    own_rows, frame_time, shift = [], [], []
    for marker in found:
        rolled = rolling_projection(camera, truth[marker.marker_id], site_T_cam_at, t0)
        still = rolling_projection(at_t0, truth[marker.marker_id], site_T_cam_at, t0)
        own_rows.append(marker.corners_px - rolled)
        frame_time.append(marker.corners_px - still)
        shift.append(rolled - still)
    norm = lambda e: np.linalg.norm(np.concatenate(e), axis=1)  # noqa: E731
    return len(found), norm(own_rows), norm(frame_time), norm(shift)


def _marker_scene(rng, cart_speed_mps: float) -> tuple[Scene, dict]:
    """Nine 0.45 m ground markers (ids 10-18) and, with a cart speed, one 0.8 m up on a
    cart (id 1) crossing and turning; truth: id -> corners (or corners of time)."""
    ground = Surface("ground", flat_pose(0, 0, 0, 0), 60.0, 60.0, ImageTexture(premultiplied(np.full((8, 8, 3), 90.0))),
                     layer=0, supersample=1)
    static, truth = [ground], {}
    for k, (x, y) in enumerate((x, y) for x in (-2.2, 0.0, 2.2) for y in (-1.0, 0.0, 1.0)):
        site_T_marker = flat_pose(x + rng.uniform(-0.2, 0.2), y + rng.uniform(-0.15, 0.15), 0.0, rng.uniform(-math.pi, math.pi))
        static.append(marker_surface(f"m{k}", DICTIONARY, 10 + k, 0.45, site_T_marker))
        truth[10 + k] = marker_corners_site(site_T_marker, 0.45)
    if not cart_speed_mps:
        return Scene(tuple(static)), truth
    v = cart_speed_mps
    cart_at = lambda t: flat_pose(-1.5 + v * t, 0.5 - v / 3 * t, 0.0, 0.3 + 0.4 * t)  # noqa: E731
    on_cart = pose(np.eye(3), (0.0, 0.0, 0.8))
    cart = Rig("cart", (marker_surface("cart.marker", DICTIONARY, 1, 0.45, on_cart, layer=6),), cart_at)
    truth[1] = lambda t: marker_corners_site(cart_at(t) @ on_cart, 0.45)
    return Scene(tuple(static), (cart,)), truth


@pytest.mark.slow
def test_detected_corners_sit_at_their_own_row_times():
    """960 x 540, a camera 4.5 m up flying at 7 m/s (~800 px/s), a 30 ms readout.

    Translating over still markers (each marker's rolling image then an affine
    shear of its global one): the corners agree with the projection at each
    corner's row time as closely as a global shutter's with the frame-time
    projection (within 1.5x; both ~0.003 px). Yawing at 20 deg/s, with a marker on a
    cart crossing at 3 m/s: the sides bend slightly (the angle changes down the
    marker), which the detector's straight-side fit does not model; measured 0.016
    px RMS, bound 0.05. Either way the corners lie pixels from the frame-time
    projection."""
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    t0 = 0.12
    for yaw_deg_s, cart_mps in ((0.0, 0.0), (20.0, 3.0)):
        scene, truth = _marker_scene(np.random.default_rng(7), cart_mps)
        fly = lambda t: pose(rot_z(math.radians(yaw_deg_s) * t) @ NADIR_R, (-0.7 + 5.0 * t, -0.7 + 5.0 * t, 4.5))  # noqa: E731
        n_global, global_error, _, _ = _corner_errors(_camera(0.0, 0.25), fly, scene, truth, t0)
        n_rolling, rolling_error, frame_time_error, shift = _corner_errors(_camera(READOUT_S, 0.25), fly, scene, truth, t0)
        assert n_global == n_rolling == len(truth)
        print(f"yaw {yaw_deg_s:g} deg/s, cart {cart_mps:g} m/s: corners vs their own row times RMS {rms(rolling_error):.4f} "
              f"px (max {rolling_error.max():.4f}); global vs frame time RMS {rms(global_error):.4f} px (max "
              f"{global_error.max():.4f}); rolling vs frame time median {np.median(frame_time_error):.2f} px")
        if yaw_deg_s == 0:
            assert rms(rolling_error) <= 1.5 * rms(global_error)
            assert rolling_error.max() <= 1.5 * global_error.max()
        else:
            assert rms(rolling_error) < 0.05 and rolling_error.max() < 0.1
        # A renderer ignoring the readout would put the corners on the frame-time
        # projection, pixels away (14 ms between the top and middle rows).
        assert np.median(shift) > 5.0 and np.median(frame_time_error) > 5.0


def test_readout_is_checked_and_carried_by_the_camera():
    with pytest.raises(ConfigError, match=r"^--readout: expected 0 <= readout < the frame interval \(0.04 s at 25 fps\), got 0.05$"):
        paving_config(readout_time_s=0.05)
    with pytest.raises(ConfigError, match=r"^--readout: expected 0 <= readout < the frame interval \(0.02 s at 50 fps\), got 0.02$"):
        parking_config(readout_time_s=0.02, fps=50.0)
    with pytest.raises(ConfigError, match="^--readout: expected a finite number, got nan$"):
        paving_config(readout_time_s=math.nan)
    assert PavingConfig(readout_time_s=0.039).readout_time_s == 0.039
    camera = _camera(0.02)
    assert camera.scaled(0.5).readout_time_s == 0.02
    assert camera.row_delay_s(180) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="readout_time_s"):
        _camera(-0.01)


@pytest.mark.slow
def test_cli_writes_the_readout_into_camera_yaml_and_keeps_the_truth_at_frame_times(tmp_path):
    def simulate(out, *extra):
        return subprocess.run([sys.executable, "-m", "skygraph", "simulate", "paving", "--out", str(out), "--frames", "2",
                               "--width", "320", "--follow", *extra], capture_output=True, text=True, cwd=ROOT, timeout=300)

    result = simulate(tmp_path / "rolling", "--readout", "0.025")
    assert result.returncode == 0, result.stderr
    assert load_camera(tmp_path / "rolling" / "camera.yaml").readout_time_s == 0.025
    assert load_camera(tmp_path / "rolling" / "truth" / "camera_true.yaml").readout_time_s == 0.025
    config = json.loads((tmp_path / "rolling" / "truth" / "simulation.json").read_text())["config"]
    assert config["readout_time_s"] == 0.025
    assert simulate(tmp_path / "global").returncode == 0
    for name in ("truth/camera.csv", "truth/roller1.csv", "site.yaml"):
        assert (tmp_path / "rolling" / name).read_bytes() == (tmp_path / "global" / name).read_bytes(), name
    assert load_camera(tmp_path / "global" / "camera.yaml").readout_time_s == 0.0
    bad = simulate(tmp_path / "bad", "--readout", "0.04")
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines()[-1] == (
        "skygraph: error: --readout: expected 0 <= readout < the frame interval (0.04 s at 25 fps), got 0.04")
