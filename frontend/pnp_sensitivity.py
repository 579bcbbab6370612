"""How the per-frame PnP camera, its misfit and its target positions move with the survey.

The paving paper's per-frame method (skygraph.frontend.pnp) takes the feature markers'
surveyed positions as exact. They are not: each is off by a few centimetres,
and every frame that solves its camera from a set of markers inherits their
errors, so the target position it gives is, to first order,

    site_t_target(surveyed) = site_t_target(true) + J @ (surveyed - true)

with J the 3 x 3M sensitivity of the target position to the M used markers'
surveyed x, y, z. A filter that knows J can carry the survey errors as states
(skygraph.estimation.kalman). The pose's sensitivity is found by central differences
of the same solve: each surveyed coordinate is moved by +-`step_m` and the
camera re-solved from the frame's own pose on the same undistorted marker
centres; a target's J follows through its ray and plane (a closed form of the
pose). The re-solve is OpenCV's virtual-visual-servoing refinement with a full
Gauss-Newton step (VVSlambda 1), which lands within 1e-10 rad of the optimum in
one call; OpenCV's LM refinement stops a few micro-radians short, a per-cent of
a centimetre step. A Gauss-Newton closed form, -(A'A)^-1 A'B, is no substitute
either: it leaves out the curvature of the residuals, a few pixels on a pose
seen from 20 m, enough to misstate J.

The same re-solves give the misfit's sensitivity: PnP on M markers leaves 2M - 6
residual directions no pose can absorb, and the survey's errors show in them
(except for a rigid motion of the whole survey, which the pose follows). The
filter reads them as a second measurement of the survey errors.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from skygraph.frontend.pnp import (
    CameraEstimate,
    TargetEstimate,
    ideal_centre_px,
    ray_plane_distance,
    rvec_tvec_from_site_T_cam,
    site_T_cam_from_rvec_tvec,
)
from skygraph.frontend.types import CameraModel, FrameDetections, Site, Target

_CONVERGED = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 20, 1e-12)

INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2")
"""The calibration's parameters whose error the sensitivities cover, in column order."""


def intrinsics_steps(camera: CameraModel) -> np.ndarray:
    """Central-difference steps for INTRINSICS: 0.1 % of f, 1 px, 1e-3 of k1 and k2."""
    return np.array([1e-3 * camera.fx, 1e-3 * camera.fy, 1.0, 1.0, 1e-3, 1e-3])


def _moved_camera(camera: CameraModel, index: int, step: float) -> CameraModel:
    K = np.array(camera.camera_matrix)
    dist = np.array(camera.dist_coeffs)
    if index < 4:
        K[(0, 1, 0, 1)[index], (0, 1, 2, 2)[index]] += step
    else:
        dist[index - 4] += step
    return replace(camera, camera_matrix=K, dist_coeffs=dist)
# Radians and metres: a target is a smooth closed form of the pose, so a central
# difference at this step is exact to ~1e-9 of its derivative.
_POSE_STEP = 1e-6


def _frozen(value, shape, name) -> np.ndarray:
    array = np.array(value, dtype=np.float64)
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected finite {shape}, got {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class PoseSurveySensitivity:
    """How one frame's PnP camera, and the misfit it leaves, move with the survey.

    The misfit is the part of the marker centres' reprojection residuals that no
    camera pose can absorb: `residual_basis`' 2M - 6 orthonormal directions. A
    survey error shows in it (a layout the image contradicts), pixel noise does too,
    but a rigid motion of the whole survey does not (the pose follows it)."""

    frame: int
    marker_ids: tuple[int, ...]
    """The feature markers PnP used, in the order of the columns below (3 each: x, y, z)."""
    site_T_cam: np.ndarray
    """4x4, the pose re-solved to convergence on the surveyed positions."""
    d_pose_d_survey: np.ndarray
    """(6, 3M): OpenCV's rvec (rad), then tvec (m), per metre of each surveyed coordinate."""
    residual_px: np.ndarray
    """(2M,) detected minus reprojected marker centres, undistorted pixels, u then v per marker."""
    residual_basis: np.ndarray
    """(2M, 2M - 6) orthonormal columns spanning the residuals the pose leaves (A' Q = 0)."""
    d_residual_d_survey: np.ndarray
    """(2M, 3M) residual pixels per metre of each surveyed coordinate (with the pose re-solved)."""
    d_residual_d_intrinsics: np.ndarray
    """(2M, 6) residual pixels per unit of each of INTRINSICS (px for f, cx, cy);
    (2M, 0) when the calibration was taken as exact."""
    intrinsics_solves: tuple[tuple[CameraModel, np.ndarray, CameraModel, np.ndarray], ...]
    """Per entry of INTRINSICS: the camera moved by +step and its re-solved pose
    (rvec, tvec), then by -step and its pose: what a target's ray is carried through
    (empty when the calibration was taken as exact)."""
    step_m: float
    """The central-difference step, metres."""

    def __post_init__(self):
        m = len(self.marker_ids)
        object.__setattr__(self, "marker_ids", tuple(int(i) for i in self.marker_ids))
        for name, shape in (("site_T_cam", (4, 4)), ("d_pose_d_survey", (6, 3 * m)), ("residual_px", (2 * m,)),
                            ("residual_basis", (2 * m, 2 * m - 6)), ("d_residual_d_survey", (2 * m, 3 * m)),
                            ("d_residual_d_intrinsics", (2 * m, len(self.intrinsics_solves)))):
            object.__setattr__(self, name, _frozen(getattr(self, name), shape, name))
        if len(self.intrinsics_solves) not in (0, len(INTRINSICS)):
            raise ValueError(f"intrinsics_solves: expected 0 or {len(INTRINSICS)}, got {len(self.intrinsics_solves)}")

    @property
    def misfit_px(self) -> np.ndarray:
        """(2M - 6,) the residuals in `residual_basis`: pixel noise, and the survey's
        error through `d_misfit_d_survey`."""
        return self.residual_basis.T @ self.residual_px

    @property
    def d_misfit_d_survey(self) -> np.ndarray:
        """(2M - 6, 3M) px/m."""
        return self.residual_basis.T @ self.d_residual_d_survey

    @property
    def d_misfit_d_intrinsics(self) -> np.ndarray:
        """(2M - 6, 6) px per unit of each of INTRINSICS."""
        return self.residual_basis.T @ self.d_residual_d_intrinsics

    @property
    def misfit_scale(self) -> np.ndarray:
        """(2M,) sqrt(1 - leverage) of each residual coordinate: the share of a
        pixel's white noise that stays in its residual (the pose absorbs the rest)."""
        return np.sqrt(np.sum(self.residual_basis**2, axis=1))


@dataclass(frozen=True)
class TargetSurveySensitivity:
    """d site_t_target / d surveyed marker positions, for one target in one frame."""

    frame: int
    marker_ids: tuple[int, ...]
    """The feature markers PnP used, in the column order of `jacobian`."""
    jacobian: np.ndarray
    """(3, 3 x len(marker_ids)): the target's site x, y, z (rows) per metre of each
    used marker's surveyed x, y, z (columns marker-major: m0.x, m0.y, m0.z, m1.x, ...);
    dimensionless. Row z is zero: the target stays on its plane."""
    d_target_d_intrinsics: np.ndarray
    """(3, 6) the target's site x, y, z per unit of each of INTRINSICS (m/px for f,
    cx, cy; m for k1, k2), with the pose re-solved under the moved calibration;
    (3, 0) when the calibration was taken as exact."""

    def __post_init__(self):
        object.__setattr__(self, "marker_ids", tuple(int(i) for i in self.marker_ids))
        object.__setattr__(self, "jacobian", _frozen(self.jacobian, (3, 3 * len(self.marker_ids)), "jacobian"))
        cal = np.reshape(self.d_target_d_intrinsics, (3, -1))
        if cal.shape[1] not in (0, len(INTRINSICS)):
            raise ValueError(f"d_target_d_intrinsics: expected (3, 0) or (3, {len(INTRINSICS)}), got {cal.shape}")
        object.__setattr__(self, "d_target_d_intrinsics", _frozen(cal, cal.shape, "d_target_d_intrinsics"))


def _target_on_plane(site_T_cam: np.ndarray, cam_ray: np.ndarray, plane_z_m: float) -> np.ndarray:
    site_d_ray = site_T_cam[:3, :3] @ cam_ray
    distance = ray_plane_distance(site_T_cam[:3, 3], site_d_ray, plane_z_m)
    return site_T_cam[:3, 3] + distance * site_d_ray


def pose_survey_sensitivity(
    detections: FrameDetections,
    camera_estimate: CameraEstimate,
    camera: CameraModel,
    site: Site,
    step_m: float = 0.01,
    intrinsics: bool = False,
) -> PoseSurveySensitivity:
    """How `camera_estimate` (skygraph.frontend.pnp.estimate_camera of this frame) and its
    reprojection misfit move with the surveyed positions of the markers it used,
    and, with `intrinsics`, with the calibration's INTRINSICS (12 more re-solves,
    each on re-undistorted points: several times the cost). Raises ValueError when the
    estimate is not ok, is another frame's, or a re-solve fails."""
    if not camera_estimate.ok:
        raise ValueError(f"frame {detections.frame}: expected a camera estimate, got {camera_estimate.status}")
    if camera_estimate.frame != detections.frame:
        raise ValueError(f"camera estimate: expected frame {detections.frame}, got {camera_estimate.frame}")
    if not step_m > 0:
        raise ValueError(f"step_m: expected > 0 metres, got {step_m}")
    features = site.feature_by_id()
    seen = detections.by_id()
    ids = camera_estimate.marker_ids
    object_points = np.array([features[i].site_t_marker for i in ids])
    rvec0, tvec0 = (v.reshape(3, 1) for v in rvec_tvec_from_site_T_cam(camera_estimate.site_T_cam))

    def centres(cam: CameraModel) -> np.ndarray:
        return np.array([ideal_centre_px(cam, seen[i].corners_px) for i in ids])

    centres_px = centres(camera)

    def solved(points: np.ndarray, cam: CameraModel | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(rvec + tvec, residuals) of the pose re-solved from the frame's own, under
        the frame's camera or a moved one."""
        K = np.asarray((cam or camera).camera_matrix)
        image_points = centres_px if cam is None else centres(cam)
        try:
            rvec, tvec = cv2.solvePnPRefineVVS(points.reshape(-1, 1, 3), image_points.reshape(-1, 1, 2), K,
                                               np.zeros(5), rvec0.copy(), tvec0.copy(), criteria=_CONVERGED,
                                               VVSlambda=1.0)
        except cv2.error as exc:
            raise ValueError(f"frame {detections.frame}: PnP failed with the survey or calibration moved "
                             f"(OpenCV error {exc.err})") from None
        projected, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, tvec, K, np.zeros(5))
        return np.concatenate([rvec.ravel(), tvec.ravel()]), (image_points - projected.reshape(-1, 2)).ravel()

    pose, residual = solved(object_points)
    # Central differences: a one-sided step of 1 cm is off by 0.1 % of J on a
    # tilted view (the curvature), as much as everything else together.
    d_pose, d_residual = [], []
    for k in range(len(ids)):
        for axis in range(3):
            ahead, behind = object_points.copy(), object_points.copy()
            ahead[k, axis] += step_m
            behind[k, axis] -= step_m
            (pose_a, res_a), (pose_b, res_b) = solved(ahead), solved(behind)
            d_pose.append((pose_a - pose_b) / (2 * step_m))
            d_residual.append((res_a - res_b) / (2 * step_m))
    d_residual_cal, solves = [], []
    for index, step in enumerate(intrinsics_steps(camera) if intrinsics else ()):
        ahead, behind = _moved_camera(camera, index, step), _moved_camera(camera, index, -step)
        (pose_a, res_a), (pose_b, res_b) = solved(object_points, ahead), solved(object_points, behind)
        d_residual_cal.append((res_a - res_b) / (2 * step))
        solves.append((ahead, pose_a, behind, pose_b))
    _, d_px = cv2.projectPoints(object_points.reshape(-1, 1, 3), pose[:3], pose[3:], camera.camera_matrix,
                                np.zeros(5))
    u, _, _ = np.linalg.svd(d_px[:, :6], full_matrices=True)
    return PoseSurveySensitivity(detections.frame, ids, site_T_cam_from_rvec_tvec(pose[:3], pose[3:]),
                                 np.column_stack(d_pose), residual, u[:, 6:], np.column_stack(d_residual),
                                 np.reshape(np.column_stack(d_residual_cal) if solves else (), (len(residual), -1)),
                                 tuple(solves), step_m)


def target_survey_sensitivity(
    detections: FrameDetections,
    pose: PoseSurveySensitivity,
    target_estimate: TargetEstimate,
    camera: CameraModel,
    target: Target,
) -> TargetSurveySensitivity:
    """The sensitivity J of `target_estimate` (skygraph.frontend.pnp.estimate_target of this
    frame) to the surveyed positions of the markers its camera was solved from: the
    pose's sensitivity (`pose_survey_sensitivity`) carried through the target's ray
    and plane. Raises ValueError when the estimate is not ok or is another frame's,
    or its ray misses its plane near the pose."""
    if not target_estimate.ok:
        raise ValueError(f"frame {detections.frame}: expected a target estimate, got {target_estimate.status}")
    if not (target_estimate.frame == pose.frame == detections.frame):
        raise ValueError(f"estimates: expected frame {detections.frame}, got {pose.frame} and {target_estimate.frame}")
    detection = detections.by_id()[target.marker_id]

    def target_for(p: np.ndarray, cam: CameraModel = camera) -> np.ndarray:
        cam_ray = np.linalg.solve(cam.camera_matrix, [*ideal_centre_px(cam, detection.corners_px), 1.0])
        return _target_on_plane(site_T_cam_from_rvec_tvec(p[:3], p[3:]), cam_ray, target_estimate.plane_z_m)

    pose0 = np.concatenate(rvec_tvec_from_site_T_cam(pose.site_T_cam))
    d_target_d_pose = np.column_stack([(target_for(pose0 + step) - target_for(pose0 - step)) / (2 * _POSE_STEP)
                                       for step in _POSE_STEP * np.eye(6)])
    jacobian = d_target_d_pose @ pose.d_pose_d_survey
    d_target_d_cal = np.reshape([(target_for(pose_a, ahead) - target_for(pose_b, behind)) / (2 * step)
                                 for (ahead, pose_a, behind, pose_b), step
                                 in zip(pose.intrinsics_solves, intrinsics_steps(camera))], (-1, 3)).T
    if not (np.all(np.isfinite(jacobian)) and np.all(np.isfinite(d_target_d_cal))):
        raise ValueError(f"frame {detections.frame}: the target's ray does not meet its plane near this pose")
    return TargetSurveySensitivity(detections.frame, pose.marker_ids, jacobian, d_target_d_cal)
