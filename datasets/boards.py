"""Calibration views: a chessboard rendered exactly through the simulator's camera.

`chessboard_views` poses a flat chessboard (counted by inner corners, as
cv2.findChessboardCorners takes it) in front of a camera at random positions
across the whole field of view and tilts up to `max_tilt_deg`, each view fully
inside the image, and renders it with PlanarRenderer (the camera's own lens,
pinhole or fisheye). What `skygraph calibrate` recovers from them is then
measured against the camera that drew them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from skygraph.datasets.render import PlanarRenderer, undistorted_rays
from skygraph.datasets.scene import ImageTexture, PinholeCamera, Surface, pose, rot_x, rot_y, rot_z

#: Texels per chessboard square (the board is sampled through cv2.remap: fine enough
#: that a square's edge lands within a small fraction of a pixel).
_TEXELS_PER_SQUARE = 64


def chessboard_texture(cols: int, rows: int, margin_squares: float = 1.0) -> tuple[ImageTexture, float, float]:
    """A board of (cols + 1) x (rows + 1) squares (cols x rows inner corners) with a
    white margin, as premultiplied BGRA; and its width and height in squares."""
    n = _TEXELS_PER_SQUARE
    margin = int(round(margin_squares * n))
    squares = np.indices((rows + 1, cols + 1)).sum(axis=0) % 2  # 0 black at the top-left
    board = np.kron(squares, np.ones((n, n))).astype(np.float32) * 255.0
    board = np.pad(board, margin, constant_values=255.0)
    image = np.empty((*board.shape, 4), np.float32)
    image[..., :3] = board[..., None]
    image[..., 3] = 255.0
    return ImageTexture(image), board.shape[1] / n, board.shape[0] / n


def chessboard_views(camera: PinholeCamera, cols: int, rows: int, square_m: float, count: int,
                     rng: np.random.Generator, max_tilt_deg: float = 40.0, blur_px: float = 0.6,
                     noise_dn: float = 1.0, spread: float = 0.85) -> list[np.ndarray]:
    """`count` 8-bit gray images of the board, each posed at random: its centre on
    the ray of a random pixel (within `spread` of the half-image from the centre),
    at a distance where it fills a fifth to a half of the image's width, turned
    about its normal and tilted by up to max_tilt_deg; redrawn until its outer
    corners (and its margin) lie inside the image. Lens blur `blur_px` (Gaussian
    sigma) and Gaussian noise `noise_dn` (8-bit levels)."""
    texture, width_sq, height_sq = chessboard_texture(cols, rows)
    width_m, height_m = width_sq * square_m, height_sq * square_m
    renderer = PlanarRenderer(camera)
    W, H = camera.width_px, camera.height_px
    f = float(camera.camera_matrix[0, 0])
    half_w, half_h = width_m / 2, height_m / 2
    outline = np.array([[-half_w, -half_h, 0.0], [half_w, -half_h, 0.0], [half_w, half_h, 0.0], [-half_w, half_h, 0.0],
                        [0.0, -half_h, 0.0], [half_w, 0.0, 0.0], [0.0, half_h, 0.0], [-half_w, 0.0, 0.0]])
    images = []
    while len(images) < count:
        uv = np.array([W / 2 * (1 + spread * rng.uniform(-1, 1)), H / 2 * (1 + spread * rng.uniform(-1, 1))])
        ray = np.append(undistorted_rays(camera, uv[None])[0], 1.0)
        ray /= np.linalg.norm(ray)
        distance = width_m * f / (W * rng.uniform(0.2, 0.5))
        # Facing the camera (plane z towards it), then turned and tilted.
        tilt = math.radians(max_tilt_deg)
        R = rot_x(math.pi) @ rot_z(rng.uniform(-math.pi, math.pi)) @ rot_x(rng.uniform(-tilt, tilt)) \
            @ rot_y(rng.uniform(-tilt, tilt))
        cam_T_board = pose(R, ray * distance)
        corners = outline @ cam_T_board[:3, :3].T + cam_T_board[:3, 3]
        if np.any(corners[:, 2] < 0.05):
            continue
        projected = camera.project(corners, np.eye(4))
        if not (np.all(projected >= 2) and np.all(projected[:, 0] <= W - 3) and np.all(projected[:, 1] <= H - 3)):
            continue
        surface = Surface("board", cam_T_board, width_m, height_m, texture)
        linear = renderer.render(np.eye(4), [surface], background_bgr=(90.0, 90.0, 90.0))
        gray = linear[..., 1]
        if blur_px > 0:
            gray = cv2.GaussianBlur(gray, (0, 0), blur_px)
        if noise_dn > 0:
            gray = gray + rng.normal(0.0, noise_dn, gray.shape).astype(np.float32)
        images.append(np.clip(np.round(gray), 0, 255).astype(np.uint8))
    return images
