"""The lens: OpenCV's projection and undistortion for either of CameraModel's models.

The one place in frontend/ that calls OpenCV's lens functions, so every caller
dispatches on `CameraModel.distortion_model` the same way:

- plumb_bob (radial-tangential): cv2.projectPoints, cv2.undistortPoints,
  cv2.getOptimalNewCameraMatrix, cv2.initUndistortRectifyMap;
- equidistant (fisheye): their cv2.fisheye counterparts.

Undistortion is iterated to convergence (OpenCV's defaults stop after a few
fixed iterations, visibly short towards the corners of a strong lens), so
`project_rays(undistort_points(...))` gives the pixels back to ~1e-9 px.
"""

from __future__ import annotations

import cv2
import numpy as np

from skygraph.frontend.types import CameraModel

#: Iterations and step at which OpenCV's iterative undistortion stops.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-9)


def has_distortion(camera: CameraModel) -> bool:
    """False for a distortion-free pinhole (whose pixels need no undistortion); a
    fisheye always bends rays, whatever its k1..k4."""
    return camera.is_fisheye or bool(np.any(camera.dist_coeffs))


def undistort_points(camera: CameraModel, points_px, P: np.ndarray | None = None) -> np.ndarray:
    """Nx2 pixels of the image as given -> Nx2 undistorted points: on the normalised
    plane z = 1 (P None) or pixels of the ideal pinhole camera with matrix P (3x3)."""
    points = np.ascontiguousarray(np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2))
    if not len(points):
        return np.zeros((0, 2))
    K, D = np.asarray(camera.camera_matrix, dtype=np.float64), np.asarray(camera.dist_coeffs, dtype=np.float64)
    P = None if P is None else np.asarray(P, dtype=np.float64)
    if camera.is_fisheye:
        # P=None would be taken as no new matrix (normalised output); an explicit identity says the same.
        out = cv2.fisheye.undistortPoints(points, K, D.reshape(4, 1), R=np.eye(3), P=np.eye(3) if P is None else P,
                                          criteria=UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(points, K, D, P=P, criteria=UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def project_points(camera: CameraModel, object_points, rvec, tvec) -> np.ndarray:
    """Nx2 distorted pixels of Nx3 points (x_cam = R(rvec) x + tvec), as
    cv2.projectPoints or cv2.fisheye.projectPoints gives them."""
    points = np.ascontiguousarray(np.asarray(object_points, dtype=np.float64).reshape(-1, 1, 3))
    if not len(points):
        return np.zeros((0, 2))
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3, 1)
    tvec = np.asarray(tvec, dtype=np.float64).reshape(3, 1)
    K, D = np.asarray(camera.camera_matrix, dtype=np.float64), np.asarray(camera.dist_coeffs, dtype=np.float64)
    if camera.is_fisheye:
        uv, _ = cv2.fisheye.projectPoints(points, rvec, tvec, K, D.reshape(4, 1))
    else:
        uv, _ = cv2.projectPoints(points, rvec, tvec, K, D)
    return uv.reshape(-1, 2)


def project_rays(camera: CameraModel, rays) -> np.ndarray:
    """Nx2 distorted pixels of Nx3 directions in the OpenCV camera frame (the
    inverse of `undistort_points` with P None, given rays (x, y, 1))."""
    return project_points(camera, rays, np.zeros(3), np.zeros(3))


def distort_ideal_px(camera: CameraModel, ideal_px, P: np.ndarray | None = None) -> np.ndarray:
    """Nx2 pixels of the ideal pinhole camera P (default: the camera's own K) -> the
    pixels of the image as given (the inverse of `undistort_points` with that P)."""
    ideal = np.asarray(ideal_px, dtype=np.float64).reshape(-1, 2)
    P = np.asarray(camera.camera_matrix if P is None else P, dtype=np.float64)
    rays = np.linalg.solve(P, np.column_stack([ideal, np.ones(len(ideal))]).T).T
    return project_rays(camera, rays)


def ideal_camera_matrix(camera: CameraModel, alpha: float = 1.0) -> np.ndarray:
    """The 3x3 K of an ideal pinhole image of the same size that keeps the whole
    picture (alpha 1: no input pixel lost; OpenCV's getOptimalNewCameraMatrix, or
    for a fisheye estimateNewCameraMatrixForUndistortRectify with balance alpha)."""
    size = (camera.width_px, camera.height_px)
    K, D = np.asarray(camera.camera_matrix, dtype=np.float64), np.asarray(camera.dist_coeffs, dtype=np.float64)
    if camera.is_fisheye:
        K_ideal = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D.reshape(4, 1), size, np.eye(3),
                                                                         balance=alpha, new_size=size)
    else:
        K_ideal, _ = cv2.getOptimalNewCameraMatrix(K, D, size, alpha, size)
    K_ideal = np.array(K_ideal, dtype=np.float64)
    K_ideal[0, 1] = K_ideal[1, 0] = K_ideal[2, 0] = K_ideal[2, 1] = 0.0
    K_ideal[2, 2] = 1.0
    return K_ideal


def undistort_rectify_map(camera: CameraModel, K_ideal: np.ndarray, m1type: int = cv2.CV_16SC2):
    """cv2.remap's maps from the ideal pinhole image (K_ideal, the camera's size) to
    the image as given."""
    size = (camera.width_px, camera.height_px)
    K, D = np.asarray(camera.camera_matrix, dtype=np.float64), np.asarray(camera.dist_coeffs, dtype=np.float64)
    if camera.is_fisheye:
        return cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), K_ideal, size, m1type)
    return cv2.initUndistortRectifyMap(K, D, None, K_ideal, size, m1type)
