"""The car from its roof marker: where its origin is in the image, its heading,
the ground's scale under it (the parking thesis's method), and its 3D pose.

Vehicle frame (vehicle.yaml): origin at the rear-axle midpoint on the ground,
x forward, y left, z up. The roof marker's centre sits at `marker_offset_m`
and `marker_height_m`, its x axis (corner 0 to corner 1) turned
`marker_yaw_deg` counter-clockwise (seen from above) from the forward axis.

Two ways to the car:

- `scale_frame`, the thesis's: the camera's height above the roof from the
  marker's pixel perimeter (Equation 3.1, `PerimeterLaw`: m_px = a / h^b), the
  pixels per metre on the ground from that height (Algorithm 1), and the image
  taken as a nadir view at that one scale: no tilt, no perspective. The marker
  centre is moved to the ground below it about the principal point (the
  relief displacement of a point mh above the ground seen from h + mh), then
  back along the marker offset to the vehicle origin.
- `marker_pose`, solvePnP IPPE_SQUARE on the four undistorted corners: the
  marker's full pose in the camera (tilt included), and `cam_T_vehicle` the
  car's. The pipeline uses the scale method's view (a nadir camera); this is
  the pose for an oblique one.

Image directions: a nadir camera (z down) sees the ground mirrored in its
(u, v) pixels (v runs down, the ground's y axis up the image), so ground
vectors are taken as (u, -v), a proper rotation of the top view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from skygraph.frontend.types import CameraModel, MarkerDetection, Vehicle, diagonal_intersection
from skygraph.frontend.undistort import undistort_px


# ---------------------------------------------------------------------------
# Equation 3.1


@dataclass(frozen=True)
class PerimeterLaw:
    """The thesis's Equation 3.1: a marker of perimeter m_px pixels is h metres
    from the camera, m_px = a / h^b. The thesis fitted a = 6978.9, b = 1.012 for
    its camera (scripts/fit_perimeter_law.py fits ours); an ideal pinhole has
    a = 4 * marker_size_m * f_px and b = 1 (`pinhole`).

    Perimeters are in undistorted pixels of the image as given (full resolution);
    h is the distance from the camera to the marker's plane, metres."""

    a: float
    b: float = 1.0
    r2: float | None = None
    """Coefficient of determination of the fit on the perimeters, when fitted."""
    source: str = "given"
    """pinhole (from the focal length and marker size) or a file name."""

    def __post_init__(self):
        if not (self.a > 0 and math.isfinite(self.a)):
            raise ValueError(f"a: expected a positive number, got {self.a}")
        if not (0.2 <= self.b <= 5.0):
            raise ValueError(f"b: expected 0.2..5 (1 for an ideal pinhole), got {self.b}")

    @staticmethod
    def pinhole(camera: CameraModel, marker_size_m: float) -> "PerimeterLaw":
        """The law of an ideal pinhole: m_px = 4 s f / h."""
        if not marker_size_m > 0:
            raise ValueError(f"marker_size_m: expected > 0, got {marker_size_m}")
        focal = math.sqrt(camera.fx * camera.fy)
        return PerimeterLaw(4.0 * marker_size_m * focal, 1.0, None, "pinhole")

    def height_m(self, perimeter_px: float) -> float:
        """h = (a / m_px)^(1 / b)."""
        if not perimeter_px > 0:
            raise ValueError(f"perimeter_px: expected > 0, got {perimeter_px}")
        return float((self.a / perimeter_px) ** (1.0 / self.b))

    def perimeter_px(self, height_m: float) -> float:
        """m_px = a / h^b."""
        if not height_m > 0:
            raise ValueError(f"height_m: expected > 0, got {height_m}")
        return float(self.a / height_m ** self.b)


def fit_perimeter_law(height_m, perimeter_px) -> PerimeterLaw:
    """a, b of m = a / h^b by least squares on the perimeters (started from the
    straight line through log m against log h), with R^2 on the perimeters.
    Raises ValueError with fewer than three samples or a single height."""
    h = np.asarray(height_m, dtype=np.float64).ravel()
    m = np.asarray(perimeter_px, dtype=np.float64).ravel()
    if h.size != m.size:
        raise ValueError(f"samples: expected as many perimeters as heights, got {m.size} and {h.size}")
    if h.size < 3:
        raise ValueError(f"samples: expected at least 3 (height, perimeter) pairs, got {h.size}")
    if not (np.all(np.isfinite(h)) and np.all(np.isfinite(m)) and np.all(h > 0) and np.all(m > 0)):
        raise ValueError("samples: expected positive, finite heights and perimeters")
    if np.ptp(np.log(h)) < 1e-6:
        raise ValueError("samples: expected more than one height (b cannot be fitted at one)")
    slope, intercept = np.polyfit(np.log(h), np.log(m), 1)
    log_a, b = float(intercept), float(-slope)
    # Gauss-Newton on the perimeter residuals (the thesis fitted m, not log m).
    for _ in range(50):
        model = np.exp(log_a - b * np.log(h))
        residual = m - model
        J = np.column_stack([model, -model * np.log(h)])
        step, *_ = np.linalg.lstsq(J, residual, rcond=None)
        log_a, b = log_a + float(step[0]), b + float(step[1])
        if np.max(np.abs(step)) < 1e-12:
            break
    model = np.exp(log_a - b * np.log(h))
    total = float(np.sum((m - m.mean()) ** 2))
    r2 = 1.0 - float(np.sum((m - model) ** 2)) / total if total > 0 else 1.0
    return PerimeterLaw(float(np.exp(log_a)), float(b), r2, "fit")


# ---------------------------------------------------------------------------
# the scale method (Algorithm 1)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class ScaleFrame:
    """The scale method's view of one frame: the image as a nadir top view at one
    scale, in the pixels of a working image (an ideal pinhole image; see
    skygraph.frontend.preprocess.WorkingView)."""

    height_m: float
    """Camera above the roof marker's plane (Equation 3.1)."""
    perimeter_px: float
    """The marker's perimeter, undistorted pixels of the image as given."""
    px_per_m: float
    """Working pixels per metre on the ground (Algorithm 1)."""
    nadir_px: np.ndarray
    """The point straight below the camera: the working camera's principal point."""
    marker_centre_px: np.ndarray
    """The marker centre (diagonal intersection), working pixels."""
    origin_px: np.ndarray
    """The vehicle origin on the ground, working pixels."""
    heading_rad: float
    """The vehicle's forward axis in the top view (u, -v), counter-clockwise from +u."""

    @property
    def gsd_m(self) -> float:
        """Metres of ground per working pixel."""
        return 1.0 / self.px_per_m

    @property
    def vehicle_H_image(self) -> np.ndarray:
        """3x3: homogeneous working pixels -> vehicle frame (x forward, y left), metres."""
        # (u, v) -> top view (u - nu, -(v - nv)) / ppm -> minus origin -> rotated by -heading.
        top = np.array([[1.0, 0.0, -self.nadir_px[0]], [0.0, -1.0, self.nadir_px[1]], [0.0, 0.0, self.px_per_m]])
        top /= self.px_per_m
        origin = (top @ np.array([*self.origin_px, 1.0]))[:2]
        R = _rot(-self.heading_rad)
        move = np.eye(3)
        move[:2, :2] = R
        move[:2, 2] = -R @ origin
        return move @ top

    def to_vehicle(self, points_px) -> np.ndarray:
        """Nx2 working pixels of ground points -> Nx2 vehicle-frame metres."""
        points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        homogeneous = np.column_stack([points, np.ones(len(points))]) @ self.vehicle_H_image.T
        return homogeneous[:, :2] / homogeneous[:, 2:3]

    def to_image(self, points_m) -> np.ndarray:
        """Nx2 vehicle-frame metres on the ground -> Nx2 working pixels."""
        points = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
        homogeneous = np.column_stack([points, np.ones(len(points))]) @ np.linalg.inv(self.vehicle_H_image).T
        return homogeneous[:, :2] / homogeneous[:, 2:3]


def scale_frame(marker_working_px, perimeter_px: float, law: PerimeterLaw, vehicle: Vehicle,
                working_camera: CameraModel, working_per_input_px: float) -> ScaleFrame:
    """The scale method on one frame. `marker_working_px`: the roof marker's 4x2
    corners in working pixels (OpenCV order); `perimeter_px`: its perimeter in
    undistorted pixels of the image as given (what the law is fitted on);
    `working_per_input_px`: working pixels per such pixel."""
    corners = np.asarray(marker_working_px, dtype=np.float64).reshape(4, 2)
    h = law.height_m(perimeter_px)
    mh = vehicle.marker_height_m
    # Algorithm 1: the ground's pixels per metre are the marker's, had it lain on the ground.
    px_per_m = law.perimeter_px(h + mh) / (4.0 * vehicle.marker_size_m) * working_per_input_px
    nadir = np.array([working_camera.cx, working_camera.cy])
    centre = diagonal_intersection(corners)
    below = nadir + (centre - nadir) * h / (h + mh)
    x_axis = (corners[1] + corners[2]) / 2 - (corners[0] + corners[3]) / 2
    marker_yaw = math.atan2(-x_axis[1], x_axis[0])
    heading = marker_yaw - math.radians(vehicle.marker_yaw_deg)
    offset_top = _rot(heading) @ np.asarray(vehicle.marker_offset_m, dtype=np.float64)
    origin = below - px_per_m * np.array([offset_top[0], -offset_top[1]])
    return ScaleFrame(float(h), float(perimeter_px), float(px_per_m), nadir, centre, origin,
                      float(math.atan2(math.sin(heading), math.cos(heading))))


# ---------------------------------------------------------------------------
# the marker's 3D pose (IPPE)


def vehicle_T_marker(vehicle: Vehicle) -> np.ndarray:
    """4x4: the roof marker's frame (OpenCV's marker axes: x corner 0 to 1, y
    corner 3 to 0, z out of the face, i.e. up) to the vehicle frame."""
    yaw = math.radians(vehicle.marker_yaw_deg)
    T = np.eye(4)
    T[:2, :2] = _rot(yaw)
    T[:3, 3] = [vehicle.marker_offset_m[0], vehicle.marker_offset_m[1], vehicle.marker_height_m]
    return T


def marker_pose(marker: MarkerDetection, camera: CameraModel, marker_size_m: float) -> np.ndarray | None:
    """cam_T_marker (4x4, marker axes to OpenCV camera axes) by solvePnP IPPE_SQUARE
    on the undistorted corners; None if OpenCV finds no pose. Of IPPE's two
    solutions the better-fitting is taken unless the other fits almost as well
    (a small marker's tilt is ambiguous): then the one facing the camera more
    squarely, as a roof seen from a drone does."""
    s = marker_size_m / 2
    object_points = np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])
    ideal = undistort_px(camera, marker.corners_px)
    K = np.asarray(camera.camera_matrix)
    try:
        count, rvecs, tvecs, errors = cv2.solvePnPGeneric(object_points, ideal.reshape(-1, 1, 2), K, np.zeros(5),
                                                          flags=cv2.SOLVEPNP_IPPE_SQUARE)
    except cv2.error:
        return None
    if not count:
        return None
    errors = np.asarray(errors, dtype=float).ravel() if errors is not None else np.zeros(count)
    poses = []
    for rvec, tvec in zip(rvecs, tvecs):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
        T[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
        poses.append(T)
    order = np.argsort(errors)
    best = order[0]
    if len(order) > 1 and errors[order[1]] <= 1.5 * errors[best] + 0.05:
        # The marker's z axis, in camera axes, against the view ray to it.
        facing = [float(-(p[:3, 2] @ p[:3, 3]) / np.linalg.norm(p[:3, 3])) for p in poses]
        best = int(np.argmax(facing))
    pose = poses[best]
    return pose if pose[2, 3] > 0 else None


def cam_T_vehicle(cam_T_marker: np.ndarray, vehicle: Vehicle) -> np.ndarray:
    """4x4: vehicle frame to OpenCV camera axes."""
    return np.asarray(cam_T_marker, dtype=np.float64) @ np.linalg.inv(vehicle_T_marker(vehicle))


def car_box_corners(vehicle: Vehicle) -> np.ndarray:
    """8x3 corners of the car's bounding box, vehicle frame: bumper to bumper, side
    to side, ground (the first four) to roof (the marker's height)."""
    rear, front = -vehicle.rear_overhang_m, vehicle.length_m - vehicle.rear_overhang_m
    half = vehicle.width_m / 2
    return np.array([[x, y, z] for z in (0.0, vehicle.marker_height_m) for x in (rear, front) for y in (-half, half)])


BELT_HEIGHT_RATIO = 0.62
"""Top of a car's lower body (bonnet, boot, window sills) over its roof height."""
CABIN_WIDTH_RATIO = 0.85
CABIN_LENGTH_RATIOS = (0.10, 0.75)
"""The cabin's rear and front ends, as fractions of the length from the rear bumper."""


def car_solids(vehicle: Vehicle) -> list[np.ndarray]:
    """The car as two boxes (8x3 corners each, vehicle frame): the lower body over
    the whole footprint up to the belt line, and the cabin up to the roof (the
    marker's height), with the proportions of a saloon. Their silhouettes hide
    less of the lot than the whole bounding box, whose roof-high corners a drone
    off to the side sees well outside the car."""
    rear, length = -vehicle.rear_overhang_m, vehicle.length_m
    half = vehicle.width_m / 2
    belt = BELT_HEIGHT_RATIO * vehicle.marker_height_m

    def box(x0, x1, y_half, z0, z1):
        return np.array([[x, y, z] for z in (z0, z1) for x in (x0, x1) for y in (-y_half, y_half)])

    cabin = (rear + CABIN_LENGTH_RATIOS[0] * length, rear + CABIN_LENGTH_RATIOS[1] * length)
    return [box(rear, rear + length, half, 0.0, belt),
            box(*cabin, CABIN_WIDTH_RATIO * half, belt, vehicle.marker_height_m)]


def scale_car_outline_px(frame: ScaleFrame, vehicle: Vehicle) -> list[np.ndarray]:
    """The silhouettes of the car's solids as the scale method sees them (working
    pixels): a point z above the ground lies (h + mh) / (h + mh - z) times as far
    from the nadir as the ground point below it."""
    camera_height = frame.height_m + vehicle.marker_height_m
    outlines = []
    for corners in car_solids(vehicle):
        ground = frame.to_image(corners[:, :2])
        lift = camera_height / (camera_height - corners[:, 2])
        points = frame.nadir_px + (ground - frame.nadir_px) * lift[:, None]
        outlines.append(cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(np.float64))
    return outlines


def marker_perimeter_px(marker: MarkerDetection, camera: CameraModel) -> float:
    """The marker's perimeter in undistorted pixels of the image as given (what
    Equation 3.1 is fitted on)."""
    ideal = undistort_px(camera, marker.corners_px)
    return float(np.sum(np.linalg.norm(ideal - np.roll(ideal, -1, axis=0), axis=1)))

