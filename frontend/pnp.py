"""The paving paper's per-frame method: camera from feature markers, target through a plane.

Per frame, on its own (no motion model, no memory):

1. the camera pose from `solvePnP` on the *centres* of at least four detected
   feature markers (diagonal intersections of the undistorted corners, see
   `ideal_centre_px`) and their surveyed site positions: EPnP for a start,
   then OpenCV's iterative (Levenberg-Marquardt) refinement;
2. each target's marker centre where its viewing ray meets the horizontal
   plane z = marker_height_m of the site frame (or z = 0, as the paper did,
   which moves a raised marker away from the nadir by height x offset /
   (camera height - height)).

Pixels are undistorted first (`skygraph.frontend.undistort`) and solvePnP is given zero
distortion, so one pixel convention (ideal pinhole, same K) holds throughout,
including the reprojection RMS reported.

Poses: OpenCV's rvec/tvec is cam_T_site; everything here is site_T_cam (4x4,
maps OpenCV camera coordinates, x right, y down, z forward, to site ENU).
`site_T_cam_from_rvec_tvec` is the one place that converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, Site, Target, diagonal_intersection
from skygraph.frontend.undistort import undistort_px

# Camera estimate status values.
CAMERA_OK = "ok"
TOO_FEW_MARKERS = "too_few_markers"
DEGENERATE = "degenerate"
PNP_FAILED = "pnp_failed"

# Target estimate status values.
TARGET_OK = "ok"
NOT_SEEN = "not_seen"
NO_CAMERA = "no_camera"
NO_INTERSECTION = "no_intersection"


@dataclass(frozen=True)
class PnPConfig:
    """Acceptance rules for a per-frame camera pose."""

    min_markers: int = 4
    """Feature markers needed in view (the paper's minimum; EPnP needs 4)."""
    min_spread_ratio: float = 0.05
    """Markers whose minor principal spread is below this share of the major one
    count as collinear: the pose would turn freely about their line."""
    max_reprojection_rms_px: float = 10.0
    """A solution that misses the marker centres by more than this RMS (pixels) is
    rejected as a failed PnP (a wrong local minimum, or a misidentified marker)."""

    def __post_init__(self):
        if self.min_markers < 4:
            raise ValueError(f"min_markers: expected >= 4 (EPnP needs four points), got {self.min_markers}")
        if not 0 <= self.min_spread_ratio < 1:
            raise ValueError(f"min_spread_ratio: expected in [0, 1), got {self.min_spread_ratio}")
        if not self.max_reprojection_rms_px > 0:
            raise ValueError(f"max_reprojection_rms_px: expected > 0 px, got {self.max_reprojection_rms_px}")


@dataclass(frozen=True)
class CameraEstimate:
    """The camera pose of one frame, or why there is none."""

    frame: int
    stamp_ns: int
    status: str
    """CAMERA_OK, TOO_FEW_MARKERS, DEGENERATE or PNP_FAILED."""
    reason: str
    """Why there is no estimate, in words ("" when status is ok)."""
    marker_ids: tuple[int, ...]
    """Feature markers in view (used by the solve when status is ok)."""
    site_T_cam: np.ndarray | None = None
    """4x4, OpenCV camera axes to site ENU, metres; None unless status is ok."""
    reprojection_rms_px: float = float("nan")
    """RMS distance (undistorted pixels) between detected and reprojected marker centres."""

    def __post_init__(self):
        if (self.site_T_cam is None) != (self.status != CAMERA_OK):
            raise ValueError(f"site_T_cam: expected a pose exactly when status is ok, got status {self.status}")
        if self.site_T_cam is not None:
            pose = np.array(self.site_T_cam, dtype=np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"site_T_cam: expected 4x4, got {pose.shape}")
            pose.setflags(write=False)
            object.__setattr__(self, "site_T_cam", pose)

    @property
    def ok(self) -> bool:
        return self.status == CAMERA_OK

    @property
    def markers_used(self) -> int:
        return len(self.marker_ids) if self.ok else 0

    @property
    def site_t_cam(self) -> np.ndarray:
        """Camera centre in the site frame, metres (status must be ok)."""
        if self.site_T_cam is None:
            raise ValueError(f"frame {self.frame}: no camera estimate ({self.reason})")
        return self.site_T_cam[:3, 3]


@dataclass(frozen=True)
class TargetEstimate:
    """One target's marker centre in one frame, or why there is none."""

    name: str
    frame: int
    stamp_ns: int
    status: str
    """TARGET_OK, NOT_SEEN, NO_CAMERA or NO_INTERSECTION."""
    reason: str
    site_t_target: np.ndarray | None = None
    """Marker centre in the site frame (ENU), metres; None unless status is ok."""
    plane_z_m: float = float("nan")
    """Height of the plane the viewing ray was intersected with."""

    def __post_init__(self):
        if (self.site_t_target is None) != (self.status != TARGET_OK):
            raise ValueError(f"site_t_target: expected a position exactly when status is ok, got status {self.status}")
        if self.site_t_target is not None:
            point = np.array(self.site_t_target, dtype=np.float64).reshape(3)
            point.setflags(write=False)
            object.__setattr__(self, "site_t_target", point)

    @property
    def ok(self) -> bool:
        return self.status == TARGET_OK


@dataclass(frozen=True)
class FrameEstimate:
    """Everything the per-frame method says about one frame."""

    camera: CameraEstimate
    targets: tuple[TargetEstimate, ...]

    @property
    def frame(self) -> int:
        return self.camera.frame

    @property
    def stamp_ns(self) -> int:
        return self.camera.stamp_ns


# ---------------------------------------------------------------------------
# pose conventions (the one conversion from OpenCV's rvec/tvec)


def site_T_cam_from_rvec_tvec(rvec, tvec) -> np.ndarray:
    """OpenCV's solvePnP output (rvec, tvec: cam_T_site, x_cam = R x_site + t)
    -> site_T_cam (4x4): R^T and the camera centre -R^T t."""
    cam_R_site, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    cam_t_site = np.asarray(tvec, dtype=np.float64).reshape(3)
    site_T_cam = np.eye(4)
    site_T_cam[:3, :3] = cam_R_site.T
    site_T_cam[:3, 3] = -cam_R_site.T @ cam_t_site
    return site_T_cam


def rvec_tvec_from_site_T_cam(site_T_cam) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of `site_T_cam_from_rvec_tvec`: what cv2.projectPoints wants."""
    pose = np.asarray(site_T_cam, dtype=np.float64)
    cam_R_site = pose[:3, :3].T
    rvec, _ = cv2.Rodrigues(cam_R_site)
    return rvec.reshape(3), -cam_R_site @ pose[:3, 3]


# ---------------------------------------------------------------------------
# step 1: the camera


def ideal_centre_px(camera: CameraModel, corners_px: np.ndarray) -> np.ndarray:
    """The marker centre in undistorted pixels: the diagonal intersection of the
    undistorted corners (distortion bends the diagonals, so the intersection of
    the distorted corners is off the distorted centre by a fraction of a pixel)."""
    return diagonal_intersection(undistort_px(camera, corners_px))


def estimate_camera(
    detections: FrameDetections, camera: CameraModel, site: Site, config: PnPConfig = PnPConfig()
) -> CameraEstimate:
    """Camera pose from the feature markers detected in one frame."""
    features = site.feature_by_id()
    seen = [m for m in detections.markers if m.marker_id in features]
    ids = tuple(m.marker_id for m in seen)

    def failed(status: str, reason: str) -> CameraEstimate:
        return CameraEstimate(detections.frame, detections.stamp_ns, status, reason, ids)

    if len(seen) < config.min_markers:
        return failed(TOO_FEW_MARKERS, f"{len(seen)} feature markers in view, need {config.min_markers}")

    object_points = np.array([features[i].site_t_marker for i in ids])
    minor, major = _spread_ratio(object_points)
    if major <= 0 or minor / major < config.min_spread_ratio:
        return failed(
            DEGENERATE,
            f"degenerate geometry: the {len(ids)} feature markers in view are (nearly) collinear",
        )

    image_points = np.array([ideal_centre_px(camera, m.corners_px) for m in seen])
    solved = _solve_pnp(object_points, image_points, np.asarray(camera.camera_matrix))
    if isinstance(solved, str):
        return failed(PNP_FAILED, f"PnP failed: {solved}")
    site_T_cam, rms_px = solved
    if rms_px > config.max_reprojection_rms_px:
        return failed(
            PNP_FAILED,
            f"PnP failed: reprojection RMS above {config.max_reprojection_rms_px:g} px",
        )
    return CameraEstimate(detections.frame, detections.stamp_ns, CAMERA_OK, "", ids, site_T_cam, rms_px)


def _spread_ratio(points: np.ndarray) -> tuple[float, float]:
    """(second, first) principal standard deviations of a point set, metres."""
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False) / np.sqrt(len(points))
    return float(singular[1]), float(singular[0])


def _solve_pnp(object_points: np.ndarray, ideal_px: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, float] | str:
    """(site_T_cam, reprojection RMS px), or the reason the solve failed."""
    obj = object_points.reshape(-1, 1, 3)
    img = ideal_px.reshape(-1, 1, 2)
    no_distortion = np.zeros(5)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, no_distortion, flags=cv2.SOLVEPNP_EPNP)
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            return "EPnP found no solution"
        ok, rvec, tvec = cv2.solvePnP(
            obj, img, K, no_distortion, rvec=rvec.copy(), tvec=tvec.copy(), useExtrinsicGuess=True,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
    except cv2.error as exc:
        return f"OpenCV error ({exc.err})"
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return "the iterative refinement did not converge"
    site_T_cam = site_T_cam_from_rvec_tvec(rvec, tvec)
    cam_points = (object_points - site_T_cam[:3, 3]) @ site_T_cam[:3, :3]
    if np.any(cam_points[:, 2] <= 0):
        return "the solution puts feature markers behind the camera"
    projected, _ = cv2.projectPoints(obj, rvec, tvec, K, no_distortion)
    residual = projected.reshape(-1, 2) - ideal_px
    rms_px = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    return site_T_cam, rms_px


# ---------------------------------------------------------------------------
# step 2: the targets


def ray_plane_distance(site_t_cam: np.ndarray, site_d_ray: np.ndarray, plane_z_m: float) -> float:
    """Distance along the ray (in units of site_d_ray) to the plane z = plane_z_m;
    NaN when the ray is parallel to the plane."""
    dz = float(site_d_ray[2])
    if abs(dz) < 1e-12 * max(1.0, float(np.linalg.norm(site_d_ray))):
        return float("nan")
    return (plane_z_m - float(site_t_cam[2])) / dz


def estimate_target(
    detections: FrameDetections,
    camera_estimate: CameraEstimate,
    camera: CameraModel,
    target: Target,
    plane_z0: bool = False,
) -> TargetEstimate:
    """A target's marker centre: its viewing ray through the horizontal plane at
    the marker's height (site frame), or z = 0 when `plane_z0` (the paper's way)."""
    plane_z_m = 0.0 if plane_z0 else float(target.marker_height_m)
    frame, stamp = detections.frame, detections.stamp_ns

    def missing(status: str, reason: str) -> TargetEstimate:
        return TargetEstimate(target.name, frame, stamp, status, reason, None, plane_z_m)

    detection = detections.by_id().get(target.marker_id)
    if detection is None:
        return missing(NOT_SEEN, "target not seen")
    if not camera_estimate.ok:
        return missing(NO_CAMERA, "no camera estimate")
    site_T_cam = camera_estimate.site_T_cam
    cam_ray = np.linalg.solve(camera.camera_matrix, [*ideal_centre_px(camera, detection.corners_px), 1.0])
    site_d_ray = site_T_cam[:3, :3] @ cam_ray
    site_t_cam = site_T_cam[:3, 3]
    distance = ray_plane_distance(site_t_cam, site_d_ray, plane_z_m)
    if not np.isfinite(distance) or distance <= 0:
        return missing(NO_INTERSECTION, f"the viewing ray does not meet the plane z = {plane_z_m:g} m in front of the camera")
    return TargetEstimate(target.name, frame, stamp, TARGET_OK, "", site_t_cam + distance * site_d_ray, plane_z_m)


def estimate_frame(
    detections: FrameDetections,
    camera: CameraModel,
    site: Site,
    config: PnPConfig = PnPConfig(),
    plane_z0: bool = False,
) -> FrameEstimate:
    """The per-frame method on one frame: the camera, then every target of the site."""
    camera_estimate = estimate_camera(detections, camera, site, config)
    targets = tuple(estimate_target(detections, camera_estimate, camera, t, plane_z0) for t in site.targets)
    return FrameEstimate(camera_estimate, targets)
