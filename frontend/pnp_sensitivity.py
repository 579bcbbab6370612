"""How far the per-frame PnP target position moves when the survey moves.

The paving paper's per-frame method (frontend.pnp) takes the feature markers'
surveyed positions as exact. They are not: each is off by a few centimetres,
and every frame that solves its camera from a set of markers inherits their
errors, so the target position it gives is, to first order,

    site_t_target(surveyed) = site_t_target(true) + J @ (surveyed - true)

with J the 3 x 3M sensitivity of the target position to the M used markers'
surveyed x, y, z. A filter that knows J can carry the survey errors as states
(estimation.kalman). J is found by central differences of the same solve:
each surveyed coordinate is moved by +-`step_m`, the camera re-solved from the
frame's own pose on the same undistorted marker centres, and the target's ray
re-intersected with its plane. The re-solve is OpenCV's virtual-visual-servoing
refinement with a full Gauss-Newton step (VVSlambda 1), which lands within
1e-10 rad of the optimum in one call; OpenCV's LM refinement stops a few
micro-radians short, a per-cent of a centimetre step. A Gauss-Newton closed
form, -(A'A)^-1 A'B, is no substitute either: it leaves out the curvature of
the residuals (3 px on a pose seen from 20 m: 7 % of J on a synthetic frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from frontend.pnp import (
    CameraEstimate,
    TargetEstimate,
    ideal_centre_px,
    ray_plane_distance,
    rvec_tvec_from_world_T_cam,
    world_T_cam_from_rvec_tvec,
)
from frontend.types import CameraModel, FrameDetections, Site, Target

_CONVERGED = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 20, 1e-12)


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
    step_m: float
    """The central-difference step, metres."""

    def __post_init__(self):
        jacobian = np.array(self.jacobian, dtype=np.float64)
        if jacobian.shape != (3, 3 * len(self.marker_ids)) or not np.all(np.isfinite(jacobian)):
            raise ValueError(f"jacobian: expected finite (3, {3 * len(self.marker_ids)}), got {jacobian.shape}")
        jacobian.setflags(write=False)
        object.__setattr__(self, "jacobian", jacobian)
        object.__setattr__(self, "marker_ids", tuple(int(i) for i in self.marker_ids))


def _target_on_plane(world_T_cam: np.ndarray, cam_ray: np.ndarray, plane_z_m: float) -> np.ndarray:
    site_d_ray = world_T_cam[:3, :3] @ cam_ray
    distance = ray_plane_distance(world_T_cam[:3, 3], site_d_ray, plane_z_m)
    return world_T_cam[:3, 3] + distance * site_d_ray


def target_survey_sensitivity(
    detections: FrameDetections,
    camera_estimate: CameraEstimate,
    target_estimate: TargetEstimate,
    camera: CameraModel,
    site: Site,
    target: Target,
    step_m: float = 0.01,
) -> TargetSurveySensitivity:
    """The sensitivity J of `target_estimate` (frontend.pnp.estimate_target on
    `camera_estimate`, both of this frame) to the surveyed positions of the feature
    markers the camera was solved from. Raises ValueError when the estimates are not
    ok or belong to another frame."""
    if not (camera_estimate.ok and target_estimate.ok):
        raise ValueError(f"frame {detections.frame}: expected a camera and a target estimate, got "
                         f"{camera_estimate.status} and {target_estimate.status}")
    if camera_estimate.frame != detections.frame or target_estimate.frame != detections.frame:
        raise ValueError(f"estimates: expected frame {detections.frame}, got {camera_estimate.frame} and "
                         f"{target_estimate.frame}")
    if not step_m > 0:
        raise ValueError(f"step_m: expected > 0 metres, got {step_m}")
    features = site.feature_by_id()
    seen = detections.by_id()
    ids = camera_estimate.marker_ids
    object_points = np.array([features[i].site_t_marker for i in ids])
    K = np.asarray(camera.camera_matrix)
    cam_ray = np.linalg.solve(K, [*ideal_centre_px(camera, seen[target.marker_id].corners_px), 1.0])
    image_points = np.array([ideal_centre_px(camera, seen[i].corners_px) for i in ids]).reshape(-1, 1, 2)
    rvec0, tvec0 = (v.reshape(3, 1) for v in rvec_tvec_from_world_T_cam(camera_estimate.world_T_cam))

    def target_for(points: np.ndarray) -> np.ndarray:
        try:
            rvec, tvec = cv2.solvePnPRefineVVS(points.reshape(-1, 1, 3), image_points, K, np.zeros(5), rvec0.copy(),
                                               tvec0.copy(), criteria=_CONVERGED, VVSlambda=1.0)
        except cv2.error as exc:
            raise ValueError(f"frame {detections.frame}: PnP failed with the survey moved by {step_m} m "
                             f"(OpenCV error {exc.err})") from None
        return _target_on_plane(world_T_cam_from_rvec_tvec(rvec, tvec), cam_ray, target_estimate.plane_z_m)

    # Central differences: a one-sided step of 1 cm is off by 0.1 % of J on a
    # tilted view (the curvature), as much as everything else together.
    columns = []
    for k in range(len(ids)):
        for axis in range(3):
            ahead, behind = object_points.copy(), object_points.copy()
            ahead[k, axis] += step_m
            behind[k, axis] -= step_m
            columns.append((target_for(ahead) - target_for(behind)) / (2 * step_m))
    jacobian = np.column_stack(columns)
    if not np.all(np.isfinite(jacobian)):
        raise ValueError(f"frame {detections.frame}: the target's ray misses its plane once the survey moves")
    return TargetSurveySensitivity(detections.frame, ids, jacobian, step_m)
