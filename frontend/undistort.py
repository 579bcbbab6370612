"""Removing lens distortion from pixel points (either lens model: skygraph.frontend.lens).

Two outputs: pixels of the ideal pinhole camera with the same K (so pixel
errors keep their meaning, and solvePnP can be given zero distortion), and
rays on the normalised image plane z = 1 of the OpenCV camera frame
(x right, y down, z along the optical axis).
"""

from __future__ import annotations

import numpy as np

from skygraph.frontend import lens
from skygraph.frontend.types import CameraModel


def _as_points(points_px) -> np.ndarray:
    points = np.asarray(points_px, dtype=np.float64)
    if points.ndim == 1 and points.shape == (2,):
        points = points[None, :]
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points: expected an Nx2 array of pixels, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points: expected finite pixel coordinates")
    return points


def undistort_px(camera: CameraModel, points_px) -> np.ndarray:
    """Nx2 pixels of the image as given -> Nx2 pixels of the ideal (distortion-free)
    pinhole camera with the same camera matrix K."""
    points = _as_points(points_px)
    if len(points) == 0:
        return np.zeros((0, 2))
    if not lens.has_distortion(camera):
        return points.copy()
    return lens.undistort_points(camera, points, P=camera.camera_matrix)


def normalised_rays(camera: CameraModel, points_px) -> np.ndarray:
    """Nx2 pixels of the image as given -> Nx3 ray directions (x, y, 1) in the OpenCV
    camera frame: the undistorted point on the plane z = 1 (not unit length)."""
    ideal = undistort_px(camera, points_px)
    K = np.asarray(camera.camera_matrix)
    homogeneous = np.column_stack([ideal, np.ones(len(ideal))])
    rays = np.linalg.solve(K, homogeneous.T).T
    return rays / rays[:, 2:3]
