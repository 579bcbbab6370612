"""Factor families of the smoother, each a small function returning a small graph,
and the conversions from skygraph.frontend types to GTSAM's at this boundary.

How a marker corner enters the graph (chosen by measurement against the
alternatives: scripts/bench_smoother.py):

    T        site_T_marker                        (Pose3: L(m) or E(t, frame))
    W        the corner in the site frame         (Point3: C(m, k) or P(t, frame, k))
    c_k      corner k in the marker's own frame    (constant: the marker size is known)

    BearingRangeFactor3D(T, W, bearing c_k, range |c_k|):  T^-1 W = c_k to RIGID_SIGMA_M
    GenericProjectionFactorCal3DS2(uv, X(frame), W)   (or GeneralSFMFactor2Cal3DS2
                                                       with K(0) to refine intrinsics)

The bearing-range form needs no variable for c_k. The alternative the
literature suggests, ReferenceFrameFactorPoint3Pose3(Q, T, W) (it computes
``W = T * Q``, its keys named global, trans, local, so Q passes as "global"),
needs c_k as a shared variable Q pinned by a tight prior; Q then ties every
observation of a marker group together and its stiffness ends up beside the
weak survey gauge in the root clique, where GTSAM's Cholesky declared the
system indeterminate on 5 cm surveys (see noise.RIGID_SIGMA_M).

Distortion: gtsam.Cal3DS2 models k1 k2 p1 p2 only. When the camera has k3 (or
OpenCV's rational / thin-prism terms), each measured pixel is remapped, once,
to the pixel Cal3DS2 predicts for the same ray (`cal3ds2_pixels`): exact
geometry; the pixel noise is stretched by the local Jacobian of the remap,
which is 1 + O(k3 r^6), well below a percent in the image.

A fisheye (CameraModel.distortion_model equidistant, OpenCV's cv2.fisheye) is
gtsam.Cal3Fisheye (fx fy s u0 v0 k1 k2 k3 k4: the same model, theta_d =
theta (1 + k1 theta^2 + ... + k4 theta^8)) with GenericProjectionFactorCal3Fisheye;
its pixels are used as measured. `calibration(camera)` picks the one the camera
needs; refining a fisheye's intrinsics is not supported (GTSAM has the factor,
the noise and bookkeeping of K(0) are Cal3DS2's).
"""

from __future__ import annotations

import functools
from typing import Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FeatureMarker, Target
from skygraph.estimation import keys, noise
from skygraph.estimation.types import SmootherOptions

#: OpenCV coefficients gtsam.Cal3DS2 has (k1 k2 p1 p2); beyond them, k3, k4..k6
#: (rational) and s1..s4 (thin prism) are folded into the measurements.
_CAL3DS2_COEFFS = 4
_MAX_COEFFS = 12


def marker_corners_local(size_m: float) -> np.ndarray:
    """4x3 corners in the marker's own frame (x right, y top, z up out of the
    plane, origin at the centre), OpenCV's order: top-left, top-right,
    bottom-right, bottom-left."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def pose3_from_matrix(site_T_x: np.ndarray) -> gtsam.Pose3:
    """A 4x4 rigid transform as a Pose3, re-orthonormalised (a matrix that went
    through text or float32 is a few ulps off SO(3))."""
    T = np.asarray(site_T_x, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose: expected a 4x4 matrix, got shape {T.shape}")
    u, _, vt = np.linalg.svd(T[:3, :3])
    R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return gtsam.Pose3(gtsam.Rot3(R), T[:3, 3].copy())


def planar_pose(site_t: np.ndarray, yaw_rad: float) -> gtsam.Pose3:
    """A marker lying flat, turned by yaw (counter-clockwise from above) about z."""
    return gtsam.Pose3(gtsam.Rot3.Yaw(float(yaw_rad)), np.asarray(site_t, dtype=np.float64))


def yaw_of(pose: gtsam.Pose3) -> float:
    R = pose.rotation().matrix()
    return float(np.arctan2(R[1, 0], R[0, 0]))


# --------------------------------------------------------------------------------------
# Calibration at the boundary


def _check_distortion(camera: CameraModel) -> np.ndarray:
    dist = np.asarray(camera.dist_coeffs, dtype=np.float64)
    if dist.size > _MAX_COEFFS and np.any(dist[_MAX_COEFFS:]):
        raise ValueError(
            f"distortion_coefficients: the tilted-sensor terms (tau x, tau y) are not supported, got {dist.tolist()}"
        )
    return np.concatenate([dist, np.zeros(max(0, _MAX_COEFFS - dist.size))])[:_MAX_COEFFS]


#: Either GTSAM calibration the graph uses.
Calibration = gtsam.Cal3DS2 | gtsam.Cal3Fisheye

FISHEYE_REFINE_INTRINSICS = "refining intrinsics is not supported for a fisheye (equidistant) camera"


def calibration(camera: CameraModel) -> Calibration:
    """The camera's fixed calibration in the graph: gtsam.Cal3Fisheye for an
    equidistant lens, else `cal3ds2` (measured pixels through `cal3ds2_pixels`)."""
    if camera.is_fisheye:
        return cal3fisheye(camera)
    return cal3ds2(camera)


def cal3fisheye(camera: CameraModel) -> gtsam.Cal3Fisheye:
    """An equidistant camera's K and k1..k4 as gtsam.Cal3Fisheye (the model of cv2.fisheye)."""
    if not camera.is_fisheye:
        raise ValueError(f"distortion_model: expected equidistant for Cal3Fisheye, got {camera.distortion_model}")
    k1, k2, k3, k4 = np.asarray(camera.dist_coeffs, dtype=np.float64)
    K = camera.camera_matrix
    return gtsam.Cal3Fisheye(camera.fx, camera.fy, float(K[0, 1]), camera.cx, camera.cy, k1, k2, k3, k4)


def cal3ds2(camera: CameraModel) -> gtsam.Cal3DS2:
    """The camera's K and k1 k2 p1 p2 as a gtsam.Cal3DS2 (the rest: `cal3ds2_pixels`)."""
    if camera.is_fisheye:
        raise ValueError("distortion_model: a fisheye (equidistant) camera has no Cal3DS2; use calibration()")
    k1, k2, p1, p2 = _check_distortion(camera)[:_CAL3DS2_COEFFS]
    K = camera.camera_matrix
    return gtsam.Cal3DS2(camera.fx, camera.fy, float(K[0, 1]), camera.cx, camera.cy, k1, k2, p1, p2)


def project_cal3ds2(calibration: Calibration, cam_t_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nx2 pixels of Nx3 points in the OpenCV camera frame through gtsam.Cal3DS2's
    model (Cal3DS2_Base::uncalibrate: k1 k2 radial, p1 p2 tangential, skew), or
    gtsam.Cal3Fisheye's, and which points lie in front of the camera (z > 0, where
    PinholeCamera projects; the pixels of the others are not meaningful)."""
    z = cam_t_points[:, 2]
    ahead = z > 0
    safe_z = np.where(ahead, z, 1.0)
    x, y = cam_t_points[:, 0] / safe_z, cam_t_points[:, 1] / safe_z
    if isinstance(calibration, gtsam.Cal3Fisheye):
        xd, yd = distort_equidistant(np.stack([x, y], axis=1), [calibration.k1(), calibration.k2(),
                                                                  calibration.k3(), calibration.k4()]).T
        return np.stack([calibration.fx() * xd + calibration.skew() * yd + calibration.px(),
                         calibration.fy() * yd + calibration.py()], axis=1), ahead
    fx, fy, skew, u0, v0, k1, k2, p1, p2 = calibration.vector()
    rr = x * x + y * y
    g = 1.0 + k1 * rr + k2 * rr * rr
    xd = g * x + 2.0 * p1 * x * y + p2 * (rr + 2.0 * x * x)
    yd = g * y + 2.0 * p2 * x * y + p1 * (rr + 2.0 * y * y)
    return np.stack([fx * xd + skew * yd + u0, fy * yd + v0], axis=1), ahead


def distort_normalised(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """OpenCV's distortion (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4) of Nx2 points on
    the normalised image plane z = 1."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = np.concatenate([dist, np.zeros(12)])[:12]
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 * r2
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2 * r2
    return np.stack([xd, yd], axis=1)


def distort_equidistant(xy: np.ndarray, dist) -> np.ndarray:
    """OpenCV's fisheye distortion (k1 k2 k3 k4) of Nx2 points on the normalised
    image plane z = 1: at angle theta = atan(r) from the axis, the distorted point
    lies at radius theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
    k1, k2, k3, k4 = np.asarray(dist, dtype=np.float64).ravel()[:4]
    r = np.hypot(xy[:, 0], xy[:, 1])
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    # theta_d / r -> 1 at the centre (theta / r = 1 + O(r^2)).
    scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
    return xy * scale[:, None]


def undistort_equidistant(xy_distorted: np.ndarray, dist) -> np.ndarray:
    """The inverse of `distort_equidistant`: theta from theta_d by Newton's method
    (to 1e-15 rad), then the point at tan(theta) along the same direction."""
    k1, k2, k3, k4 = np.asarray(dist, dtype=np.float64).ravel()[:4]
    theta_d = np.hypot(xy_distorted[:, 0], xy_distorted[:, 1])
    theta = theta_d.copy()
    for _ in range(30):
        t2 = theta * theta
        f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        step = f / df
        theta -= step
        if np.max(np.abs(step), initial=0.0) < 1e-15:
            break
    scale = np.where(theta_d > 1e-12, np.tan(theta) / np.where(theta_d > 1e-12, theta_d, 1.0), 1.0)
    return xy_distorted * scale[:, None]


def distort(camera: CameraModel, xy: np.ndarray) -> np.ndarray:
    """The camera's own distortion (either model) of Nx2 points on the plane z = 1."""
    if camera.is_fisheye:
        return distort_equidistant(xy, camera.dist_coeffs)
    return distort_normalised(xy, _check_distortion(camera))


def _pixels_to_distorted_normalised(camera: CameraModel, points_px: np.ndarray) -> np.ndarray:
    K = camera.camera_matrix
    y = (points_px[:, 1] - K[1, 2]) / K[1, 1]
    x = (points_px[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], axis=1)


def normalised_to_pixels(camera: CameraModel, xy: np.ndarray) -> np.ndarray:
    K = camera.camera_matrix
    return np.stack([K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], axis=1)


def undistort_normalised(camera: CameraModel, points_px) -> np.ndarray:
    """Nx2 pixels of the image as given -> Nx2 ideal points on the plane z = 1 of
    the OpenCV camera frame (the inverse of `distort_normalised`, by Newton's
    method with a numerical Jacobian, to 1e-12)."""
    points = np.atleast_2d(np.asarray(points_px, dtype=np.float64))
    if camera.is_fisheye:
        return undistort_equidistant(_pixels_to_distorted_normalised(camera, points), camera.dist_coeffs)
    dist = _check_distortion(camera)
    target = _pixels_to_distorted_normalised(camera, points)
    if not np.any(dist):
        return target
    xy = target.copy()
    eps = 1e-7
    for _ in range(30):
        residual = distort_normalised(xy, dist) - target
        if np.max(np.abs(residual)) < 1e-12:
            break
        dx = (distort_normalised(xy + [eps, 0.0], dist) - distort_normalised(xy - [eps, 0.0], dist)) / (2 * eps)
        dy = (distort_normalised(xy + [0.0, eps], dist) - distort_normalised(xy - [0.0, eps], dist)) / (2 * eps)
        det = dx[:, 0] * dy[:, 1] - dy[:, 0] * dx[:, 1]
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        xy[:, 0] -= (dy[:, 1] * residual[:, 0] - dy[:, 0] * residual[:, 1]) / det
        xy[:, 1] -= (-dx[:, 1] * residual[:, 0] + dx[:, 0] * residual[:, 1]) / det
    return xy


def cal3ds2_pixels(camera: CameraModel, points_px) -> np.ndarray:
    """Measured pixels as gtsam.Cal3DS2 of `cal3ds2(camera)` would see the same rays:
    unchanged unless the camera has coefficients beyond k1 k2 p1 p2 (a fisheye's,
    which gtsam.Cal3Fisheye models whole, are unchanged)."""
    points = np.atleast_2d(np.asarray(points_px, dtype=np.float64))
    if camera.is_fisheye:
        return points.copy()
    dist = _check_distortion(camera)
    if not np.any(dist[_CAL3DS2_COEFFS:]):
        return points.copy()
    ideal = undistort_normalised(camera, points)
    truncated = np.concatenate([dist[:_CAL3DS2_COEFFS], np.zeros(_MAX_COEFFS - _CAL3DS2_COEFFS)])
    return normalised_to_pixels(camera, distort_normalised(ideal, truncated))


# --------------------------------------------------------------------------------------
# Factor families


def rigid_corners(marker_pose_key: int, site_corner_keys: Sequence[int], size_m: float) -> gtsam.NonlinearFactorGraph:
    """Tie a marker's four site corners to its pose: site_T_marker^-1 W_k = c_k."""
    graph = gtsam.NonlinearFactorGraph()
    for site_key, (bearing, distance, model) in zip(site_corner_keys, _rigid_ties(float(size_m))):
        graph.add(gtsam.BearingRangeFactor3D(marker_pose_key, site_key, bearing, distance, model))
    return graph


@functools.lru_cache(maxsize=16)
def _rigid_ties(size_m: float) -> tuple:
    """(bearing, range m, noise) of each corner of a marker of that size: the same
    for every marker and frame, made once (GTSAM's measurements and models are
    immutable, so factors may share them)."""
    ties = []
    for corner in marker_corners_local(size_m):
        distance = float(np.linalg.norm(corner))
        ties.append((gtsam.Unit3(corner), distance, noise.rigid_corner_noise(distance)))
    return tuple(ties)


def corner_projections(
    camera_key: int,
    site_corner_keys: Sequence[int],
    corners_px: np.ndarray,
    model: gtsam.noiseModel.Base,
    calibration: Calibration | None,
) -> gtsam.NonlinearFactorGraph:
    """Four corner pixels (already `cal3ds2_pixels`) of one detection. With a
    calibration the intrinsics are fixed; with None they are the variable K(0)."""
    graph = gtsam.NonlinearFactorGraph()
    for site_key, uv in zip(site_corner_keys, np.asarray(corners_px, dtype=np.float64)):
        graph.add(projection_factor(uv, model, camera_key, site_key, calibration))
    return graph


def projection_factor(uv: np.ndarray, model: gtsam.noiseModel.Base, camera_key: int, site_key: int,
                      calibration: Calibration | None) -> gtsam.NonlinearFactor:
    """A pixel of site point `site_key` seen from camera pose `camera_key`: through a
    fixed Cal3DS2 or Cal3Fisheye, or (calibration None) the Cal3DS2 variable K(0)."""
    if calibration is None:
        return gtsam.GeneralSFMFactor2Cal3DS2(uv, model, camera_key, site_key, keys.calibration_key())
    if isinstance(calibration, gtsam.Cal3Fisheye):
        return gtsam.GenericProjectionFactorCal3Fisheye(uv, model, camera_key, site_key, calibration)
    return gtsam.GenericProjectionFactorCal3DS2(uv, model, camera_key, site_key, calibration)


def observation_projections(
    camera_keys: Sequence[int],
    site_corner_keys: Sequence[Sequence[int]],
    corners_px: Sequence[np.ndarray],
    sigmas_px: Sequence[float],
    options: SmootherOptions,
    calibration: Calibration | None,
) -> gtsam.NonlinearFactorGraph:
    """`corner_projections` of many detections, in order (4 factors each): one
    noise model per distinct sigma shared by its detections (models are
    immutable), one graph for the family."""
    graph = gtsam.NonlinearFactorGraph()
    models: dict[float, gtsam.noiseModel.Base] = {}
    calibration_key = keys.calibration_key()
    fisheye = isinstance(calibration, gtsam.Cal3Fisheye)
    for camera_key, site_keys, uvs, sigma in zip(camera_keys, site_corner_keys, corners_px, sigmas_px):
        model = models.get(sigma)
        if model is None:
            model = models[sigma] = noise.corner_noise(sigma, options)
        for site_key, uv in zip(site_keys, uvs):
            if calibration is None:
                graph.add(gtsam.GeneralSFMFactor2Cal3DS2(uv, model, camera_key, site_key, calibration_key))
            elif fisheye:
                graph.add(gtsam.GenericProjectionFactorCal3Fisheye(uv, model, camera_key, site_key, calibration))
            else:
                graph.add(gtsam.GenericProjectionFactorCal3DS2(uv, model, camera_key, site_key, calibration))
    return graph


def feature_prior(marker_index: int, marker: FeatureMarker, yaw_rad: float, options: SmootherOptions) -> gtsam.NonlinearFactorGraph:
    """Survey prior on a feature marker: its centre to sigma_m (site axes), lying
    flat; yaw_rad only centres the (free) yaw axis so that the rotation error stays
    far from the Logmap's +-pi seam."""
    key = keys.feature_key(marker_index)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PoseTranslationPrior3D(key, np.asarray(marker.site_t_marker), noise.feature_translation_noise(marker.sigma_m)))
    graph.add(gtsam.PoseRotationPrior3D(key, gtsam.Rot3.Yaw(yaw_rad), noise.feature_rotation_noise(options)))
    return graph


def target_planar_priors(pose_key: int, target: Target, yaw_rad: float, options: SmootherOptions) -> gtsam.NonlinearFactorGraph:
    """A target marker stays flat at z = marker_height_m of the site frame (the ground
    taken as z = 0, as the PnP baseline does); x, y and yaw are free."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PoseTranslationPrior3D(pose_key, np.array([0.0, 0.0, target.marker_height_m]), noise.target_height_noise(options)))
    graph.add(gtsam.PoseRotationPrior3D(pose_key, gtsam.Rot3.Yaw(yaw_rad), noise.target_tilt_noise(options)))
    return graph


def target_motion(
    target_index: int, target: Target, frames: Sequence[int], stamps_ns: Sequence[int], options: SmootherOptions,
    first_twist_prior: bool = True,
) -> gtsam.NonlinearFactorGraph:
    """White noise on acceleration (constant body twist) between consecutive
    states of one target, plus a weak prior on its first twist (left out when
    something else already knows it: a chunk's carried marginal)."""
    graph = gtsam.NonlinearFactorGraph()
    if first_twist_prior:
        graph.add(gtsam.PriorFactorVector(
            keys.target_velocity_key(target_index, frames[0]), np.zeros(6), noise.initial_velocity_noise(target, options)))
    psd = noise.wnoa_psd(target, options)
    for (f0, s0), (f1, s1) in zip(zip(frames, stamps_ns), zip(frames[1:], stamps_ns[1:])):
        state0 = gtsam.StateData(keys.target_pose_key(target_index, f0), keys.target_velocity_key(target_index, f0), s0 * 1e-9)
        state1 = gtsam.StateData(keys.target_pose_key(target_index, f1), keys.target_velocity_key(target_index, f1), s1 * 1e-9)
        graph.add(gtsam.WnoaMotionFactorPose3(state0, state1, psd))
    return graph


def camera_walk(frames: Sequence[int], stamps_ns: Sequence[int], options: SmootherOptions) -> gtsam.NonlinearFactorGraph:
    """Random walk between consecutive camera poses, sized by the time between them."""
    graph = gtsam.NonlinearFactorGraph()
    identity = gtsam.Pose3()
    # A steady frame rate repeats the same interval: one model per interval.
    models: dict[int, gtsam.noiseModel.Base] = {}
    for (f0, s0), (f1, s1) in zip(zip(frames, stamps_ns), zip(frames[1:], stamps_ns[1:])):
        model = models.get(s1 - s0)
        if model is None:
            model = models[s1 - s0] = noise.camera_walk_noise((s1 - s0) * 1e-9, options)
        graph.add(gtsam.BetweenFactorPose3(keys.camera_key(f0), keys.camera_key(f1), identity, model))
    return graph


def intrinsics_prior(camera: CameraModel, options: SmootherOptions) -> gtsam.NonlinearFactorGraph:
    if camera.is_fisheye:
        raise ValueError(FISHEYE_REFINE_INTRINSICS)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorCal3DS2(keys.calibration_key(), cal3ds2(camera), noise.intrinsics_noise(camera, options)))
    return graph
