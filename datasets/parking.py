"""The parking thesis's experiment as a simulated flight, with all of its truth.

A car with a 0.40 m roof marker (DICT_6X6_250 id 7, 1.45 m up) stands in the
aisle of a car park (skygraph.datasets.parking_lot: two rows of 2.5 m x 5 m spots
of the layout's kind, worn white lines, parked cars), drives slowly along the
aisle, stops, turns left into a free spot and parks, or (`reverse`) drives
past it, stops and backs into it (skygraph.datasets.parking_manoeuvre), with
standstills at the start, before the turn and at the end. A 4K camera with a
55 deg horizontal field of view looks straight down from about 22 m, its
altitude wandering by up to ~1 m as the thesis observed; the drone hovers
(with jitter) over the manoeuvre or follows the roof marker with the thesis's
PID follower (skygraph.datasets.drone), its heading either the follower's or
(`follow_yaw`) held on the car's. As in skygraph.datasets.drone, the image top
points along the drone's heading, which starts along the car's.

Frames: the renderer's site frame is the lot frame (skygraph.datasets.parking_lot). The
truth is given in the map frame of the contract: the ground plane, origin at
the vehicle origin (rear-axle midpoint on the ground) in the first frame, x
along the vehicle's forward axis, y to its left, z up. `map_T_lot` converts.

Everything is a plane, rendered exactly by skygraph.datasets.render; the truth is the
same geometry the renderer uses, so the two cannot disagree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Callable

import numpy as np

from skygraph.datasets.drone import (
    DisturbanceConfig, FollowCamera, FollowerConfig, MeasurementNoise, SimulationConfig, follow_trajectory,
    sample_disturbance, site_T_cam_from_drone,
)
from skygraph.datasets.parking_lot import (
    CarShape, LotLayout, ParkingLot, build_lot, debris_surfaces, ground_surface, segments_hit, solids_in,
)
from skygraph.datasets.parking_manoeuvre import ParkingManoeuvre
from skygraph.datasets.paving import SmoothNoise
from skygraph.datasets.render import Degradations, PlanarRenderer, finish_image, render_exposure, undistorted_rays
from skygraph.datasets.scene import (
    LENSES, CalibrationError, MarkerTexture, PinholeCamera, Rig, Scene, Surface, aruco_dictionary, flat_pose, flat_poses, invert,
    fisheye_4k_camera, marker_corners_site, marker_surface, pose, rot_x, rot_y, rot_z,
)

#: (time s) -> site_T_cam, 4x4 (OpenCV camera axes to lot axes).
CameraPath = Callable[[float], np.ndarray]

EGO_BGR = (150, 92, 38)
"""The ego car's paint: a mid blue, 8-bit BGR."""
_VIEW_MARGIN_M = 0.8
ALTITUDE_PERIOD_S = (8.0, 30.0)
"""Periods of the altitude wander, seconds: short enough that a half-minute
manoeuvre sees a good part of the up-to-1 m excursion (the hover sums three
sinusoids, so it comes near its bound)."""


def parking_4k_camera() -> PinholeCamera:
    """3840x2160 with a 55 deg horizontal field of view (a zoom camera at its wide
    end), mild barrel distortion (monotonic over the whole view), principal point
    a few pixels off centre."""
    width, height = 3840, 2160
    focal = (width / 2) / math.tan(math.radians(55.0 / 2))
    K = np.array([[focal, 0.0, (width - 1) / 2 + 4.2], [0.0, focal, (height - 1) / 2 - 3.1], [0.0, 0.0, 1.0]])
    return PinholeCamera(width, height, K, np.array([-0.045, 0.02, 0.0002, -0.0001, 0.0]))


# ---------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class EgoVehicle:
    """The car with the roof marker: vehicle.yaml of the contract. Vehicle frame:
    origin at the rear-axle midpoint on the ground, x forward, y left, z up."""

    dictionary: str = "DICT_6X6_250"
    marker_id: int = 7
    marker_size_m: float = 0.40
    marker_height_m: float = 1.45
    """Roof height above the ground; the marker lies flat on the roof."""
    length_m: float = 4.70
    width_m: float = 1.85
    rear_overhang_m: float = 0.95
    """Rear bumper to rear axle."""
    marker_offset_m: tuple[float, float] = (1.30, 0.0)
    """Marker centre from the vehicle origin, vehicle frame."""
    marker_yaw_deg: float = 0.0
    """Marker x axis (corner 0 to 1) from the forward axis, counter-clockwise from above."""

    def __post_init__(self):
        try:
            n_ids = len(aruco_dictionary(self.dictionary).bytesList)
        except ValueError as exc:
            raise ValueError(f"dictionary: {exc}") from None
        if not 0 <= self.marker_id < n_ids:
            raise ValueError(f"marker_id: expected 0..{n_ids - 1} in {self.dictionary}, got {self.marker_id}")
        if not 0.05 <= self.marker_size_m <= 1.2:
            raise ValueError(f"marker_size_m: expected 0.05..1.2 metres, got {self.marker_size_m}")
        if not 0 <= self.rear_overhang_m < self.length_m:
            raise ValueError(f"rear_overhang_m: expected 0 .. the length ({self.length_m} m), got {self.rear_overhang_m}")
        shape = self.shape  # checks the body's size
        x_rear, x_front, half_width = shape.roof_extent()
        board = self.marker_board_corners()
        if not (np.all(board[:, 0] >= x_rear) and np.all(board[:, 0] <= x_front) and np.all(np.abs(board[:, 1]) <= half_width)):
            raise ValueError(f"marker_offset_m: the marker board around {list(self.marker_offset_m)} overhangs the roof "
                             f"(x {x_rear:.2f}..{x_front:.2f}, |y| <= {half_width:.2f} m)")

    @property
    def shape(self) -> CarShape:
        return CarShape(self.length_m, self.width_m, self.marker_height_m, -self.rear_overhang_m)

    @property
    def vehicle_T_marker(self) -> np.ndarray:
        x, y = self.marker_offset_m
        return pose(rot_z(math.radians(self.marker_yaw_deg)), (x, y, self.marker_height_m))

    def marker_board_corners(self) -> np.ndarray:
        """4x2 corners of the printed board (marker and quiet zone), vehicle frame."""
        texture = MarkerTexture(self.dictionary, self.marker_id)
        half = self.marker_size_m * texture.cells_across / (texture.cells_across - 2) / 2
        return marker_corners_site(self.vehicle_T_marker, 2 * half)[:, :2]


@dataclass(frozen=True)
class ParkingConfig:
    """One simulated parking flight. Defaults follow the parking thesis."""

    seed: int = 0
    """Everything random (lot, wear, cars, flight, sensor noise) follows from it."""
    frames: int | None = None
    """None: the whole manoeuvre and a final standstill."""
    fps: float = 25.0
    width_px: int = 3840
    """Image width; the 4K camera is scaled to it (K scaled, distortion kept). The
    flight does not depend on it."""
    lens: str = "pinhole"
    """pinhole: parking_4k_camera (55 deg across, radial-tangential distortion); fisheye:
    scene.fisheye_4k_camera (100 deg across, OpenCV's equidistant model)."""
    readout_time_s: float = 0.0
    """Rolling-shutter readout, seconds (0: a global shutter): image row r is exposed
    r / height x readout after the frame's time, rendered exactly row by row; under
    1 / fps. The truth stays at each frame's time (row 0)."""
    altitude_m: float = 22.0
    follow: bool = False
    """Follow the roof marker with the thesis's PID follower instead of hovering (its
    yaw loop turns the drone after the marker's yaw in the image, with a lag)."""
    follow_yaw: bool = False
    """With follow: the drone's heading held on the car's at every instant (plus the
    hover's slow heading wander), so the car stays upright in the image and the lot
    turns under it; the position is the PID follower's."""
    reverse: bool = False
    """The car drives past the spot, stops and backs into it (else it drives in forward)."""
    vehicle: EgoVehicle = field(default_factory=EgoVehicle)
    layout: LotLayout = field(default_factory=LotLayout)
    speed_mps: float = 1.5
    """Top speed along the aisle (5.4 km/h)."""
    turn_speed_mps: float = 0.7
    """Top speed while turning into the spot."""
    accel_mps2: float = 0.5
    """Peak acceleration of the raised-cosine speed ramps."""
    turn_radius_m: float = 4.2
    """Rear-axle turning radius into the spot."""
    approach_m: float | None = None
    """Straight drive along the aisle before the turn; None: what the hover view
    holds (about 3 m at 22 m), 15 m when following."""
    occupancy: float = 0.6
    """Fraction of the other spots with a parked car."""
    wear: float = 0.3
    """Paint wear, 0 (fresh) .. 1: broken segments, fading, flecks."""
    start_dwell_s: float = 2.0
    turn_dwell_s: float = 1.5
    """Standstill before turning in."""
    end_dwell_s: float = 2.0
    """Standstill after parking included in the default frame count."""
    hover_jitter_m: float = 0.05
    """RMS of the hover's slow horizontal wander, per axis."""
    hover_jitter_deg: float = 0.3
    """RMS of the slow heading and gimbal wander, per axis."""
    altitude_wander_m: float = 1.0
    """Largest altitude excursion from the start (the thesis saw up to ~1 m)."""
    degradations: Degradations = field(default_factory=Degradations)
    """occluders: leaves and litter on lines; distractors: parked cars with a marker of another id on the roof."""
    calibration_error: CalibrationError = field(default_factory=CalibrationError)
    supersample: int = 4
    """Sub-samples per pixel per axis on lines and the roof marker (cars use 2)."""

    def __post_init__(self):
        v = self.vehicle
        checks = (
            ("frames", self.frames is None or self.frames >= 1, "at least 1"),
            ("fps", 1 <= self.fps <= 240, "1..240 frames per second"),
            ("width_px", 64 <= self.width_px <= 7680, "64..7680 pixels"),
            ("lens", self.lens in LENSES, " or ".join(LENSES)),
            ("readout_time_s", 0 <= self.readout_time_s and self.readout_time_s * self.fps < 1,
             f"0 <= readout < the frame interval ({1 / max(self.fps, 1):.4g} s at {self.fps:g} fps)"),
            ("altitude_m", v.marker_height_m + 3 <= self.altitude_m <= 120, f"{v.marker_height_m + 3:g}..120 metres"),
            ("speed_mps", 0.2 <= self.speed_mps <= 5, "0.2..5 m/s"),
            ("turn_speed_mps", 0.1 <= self.turn_speed_mps <= 3, "0.1..3 m/s"),
            ("accel_mps2", 0.1 <= self.accel_mps2 <= 3, "0.1..3 m/s^2"),
            ("turn_radius_m", 3.0 <= self.turn_radius_m <= 8.0, "3..8 metres"),
            ("approach_m", self.approach_m is None or 0 <= self.approach_m <= 60, "0..60 metres"),
            ("occupancy", 0 <= self.occupancy <= 1, "0..1"),
            ("wear", 0 <= self.wear <= 1, "0..1"),
            ("start_dwell_s", 0 <= self.start_dwell_s <= 60, "0..60 seconds"),
            ("turn_dwell_s", 0 <= self.turn_dwell_s <= 60, "0..60 seconds"),
            ("end_dwell_s", 0 <= self.end_dwell_s <= 60, "0..60 seconds"),
            ("hover_jitter_m", 0 <= self.hover_jitter_m <= 2, "0..2 metres"),
            ("hover_jitter_deg", 0 <= self.hover_jitter_deg <= 5, "0..5 degrees"),
            ("altitude_wander_m", 0 <= self.altitude_wander_m <= 5, "0..5 metres"),
            ("supersample", 1 <= self.supersample <= 8, "1..8"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)}")
        if self.follow_yaw and not self.follow:
            raise ValueError("follow_yaw: expected with follow (a hovering drone holds its heading)")
        L = self.layout
        inner_width_m = L.spot_width_m - 2 * max(L.separator_offsets_m) - L.line_width_m
        if v.width_m + 0.2 > inner_width_m or v.length_m + 0.3 > L.spot_depth_m:
            raise ValueError(f"layout: a {L.spot_width_m} x {L.spot_depth_m} m {L.kind} spot is too small for the "
                             f"{v.length_m} x {v.width_m} m car")
        # The turn ends 0.3 m short of the row; the lane before it must stay in the aisle.
        lane_edge = _turn_centre_y(self) - self.turn_radius_m - v.width_m / 2
        if lane_edge < -L.entrance_y_m + 0.2:
            name = "reverse" if self.reverse else "turn_radius_m"
            raise ValueError(f"{name}: a {self.turn_radius_m} m {'reversing ' if self.reverse else ''}turn into "
                             f"{L.kind} spots needs a wider aisle than {L.aisle_width_m} m")
        if _final_rear_axle_y(self) < L.entrance_y_m - 0.3:
            raise ValueError(f"turn_radius_m: the spots are too shallow to finish a {self.turn_radius_m} m turn")


def _final_rear_axle_y(config: ParkingConfig) -> float:
    """Lot y of the parked car's rear axle: the bumper that went in first (the front,
    or the rear when reversing) with its farther corner 0.3 m short of the back line."""
    L, v = config.layout, config.vehicle
    entry = L.entry_direction(1)
    bumper_y = L.back_y_m - L.line_width_m / 2 - 0.3 - v.width_m / 2 * abs(entry[0])
    return bumper_y - (v.rear_overhang_m if config.reverse else v.length_m - v.rear_overhang_m) * entry[1]


def _turn_exit_xy(config: ParkingConfig, x_aisle_m: float) -> np.ndarray:
    """Where the turn ends, 0.3 m short of the row, on the line into the spot through
    (x_aisle_m, the aisle edge)."""
    L = config.layout
    entry = L.entry_direction(1)
    return np.array([x_aisle_m, L.entrance_y_m]) - 0.3 / entry[1] * entry


def _turn_centre_xy(config: ParkingConfig, exit_xy: np.ndarray) -> np.ndarray:
    """The turn's centre: on the car's left of the line into the spot, forward; on its right, reversing."""
    entry = config.layout.entry_direction(1)
    side = -1.0 if config.reverse else 1.0
    return exit_xy + side * config.turn_radius_m * np.array([-entry[1], entry[0]])


def _turn_centre_y(config: ParkingConfig) -> float:
    return float(_turn_centre_xy(config, _turn_exit_xy(config, 0.0))[1])


# ---------------------------------------------------------------------------
# the manoeuvre


def plan_manoeuvre(config: ParkingConfig, approach_m: float, rng: np.random.Generator,
                   heading_rad: float | None = None) -> ParkingManoeuvre:
    """Into spot (row +1, index 0) of the lot frame, a few centimetres off centre,
    from a start a little skewed to the aisle (drivers are not aligned to a mm)
    unless `heading_rad` is given."""
    L = config.layout
    heading = math.radians(float(rng.uniform(-2.0, 2.0))) if heading_rad is None else heading_rad
    x_end = 0.5 * L.spacing_m + float(rng.uniform(-0.12, 0.12))
    exit_xy = _turn_exit_xy(config, x_end)
    centre = _turn_centre_xy(config, exit_xy)
    arc_start = centre + config.turn_radius_m * np.array([math.sin(heading), -math.cos(heading)])
    start = arc_start - approach_m * np.array([math.cos(heading), math.sin(heading)])
    entry = L.entry_direction(1)
    in_m = (_final_rear_axle_y(config) - exit_xy[1]) / entry[1]
    return ParkingManoeuvre(start, heading, approach_m, centre, config.turn_radius_m, in_m, config.speed_mps,
                            config.turn_speed_mps, config.accel_mps2, config.start_dwell_s, config.turn_dwell_s,
                            (float(entry[0]), float(entry[1])), config.reverse)


def body_corners(manoeuvre: ParkingManoeuvre, vehicle: EgoVehicle, t_s: np.ndarray) -> np.ndarray:
    """(N*4)x2 bumper corners of the car at times t, lot frame."""
    state = manoeuvre.state(t_s)
    r, f, hw = -vehicle.rear_overhang_m, vehicle.length_m - vehicle.rear_overhang_m, vehicle.width_m / 2
    local = np.array([[f, hw], [f, -hw], [r, -hw], [r, hw]])
    c, s = np.cos(state[:, 2]), np.sin(state[:, 2])
    x = state[:, 0:1] + c[:, None] * local[None, :, 0] - s[:, None] * local[None, :, 1]
    y = state[:, 1:2] + s[:, None] * local[None, :, 0] + c[:, None] * local[None, :, 1]
    return np.column_stack([x.ravel(), y.ravel()])


# ---------------------------------------------------------------------------
# the flight


@dataclass(frozen=True, eq=False)
class GimbalJitter:
    """The gimbal's residual roll and pitch wander, applied in camera axes."""

    about_x: SmoothNoise
    about_y: SmoothNoise

    def apply(self, site_T_cam: np.ndarray, t_s: float) -> np.ndarray:
        T = site_T_cam.copy()
        T[:3, :3] = T[:3, :3] @ rot_x(float(self.about_x(t_s))) @ rot_y(float(self.about_y(t_s)))
        return T


@dataclass(frozen=True, eq=False)
class HoverFlight:
    """A drone holding position over `centre_xy_m`, heading `yaw_rad`, with a slow
    horizontal and heading wander and the altitude wander of skygraph.datasets.drone's
    disturbance model (bounded by its `altitude_wander_m`)."""

    centre_xy_m: np.ndarray
    altitude_m: float
    yaw_rad: float
    wander: tuple[SmoothNoise, SmoothNoise, SmoothNoise]
    """x, y (m) and heading (rad)."""
    altitude: object
    """A skygraph.datasets.drone.Disturbance; its height row is used."""
    gimbal: GimbalJitter

    def drone_pose(self, t_s: float) -> np.ndarray:
        """[x, y, yaw, height] of the camera centre."""
        dx, dy, dyaw = (float(w(t_s)) for w in self.wander)
        dz = float(self.altitude.displacement(0.0, t_s)[3])
        return np.array([self.centre_xy_m[0] + dx, self.centre_xy_m[1] + dy, self.yaw_rad + dyaw, self.altitude_m + dz])

    def __call__(self, t_s: float) -> np.ndarray:
        return self.gimbal.apply(site_T_cam_from_drone(self.drone_pose(t_s)), t_s)


@dataclass(frozen=True, eq=False)
class FollowFlight:
    """The thesis's PID follower on the roof marker (skygraph.datasets.drone.follow_trajectory),
    flown on a fine time grid and interpolated, plus the gimbal's wander."""

    t_grid_s: np.ndarray
    poses: np.ndarray
    """Nx4 [x, y, yaw (unwrapped), height] of the camera centre on the grid."""
    visible: np.ndarray
    """N booleans: the marker centre was in the follower's image."""
    gimbal: GimbalJitter

    def drone_pose(self, t_s: float) -> np.ndarray:
        return np.array([np.interp(t_s, self.t_grid_s, self.poses[:, k]) for k in range(4)])

    def __call__(self, t_s: float) -> np.ndarray:
        return self.gimbal.apply(site_T_cam_from_drone(self.drone_pose(t_s)), t_s)


def follower_camera(base: PinholeCamera) -> FollowCamera:
    """The follower sees the live video (1920 px wide), not the recording: the
    flight is the same at every --width."""
    return FollowCamera(float(base.camera_matrix[0, 0]) * 1920 / base.width_px, 1920, 1080)


def fly_follow(config: ParkingConfig, base: PinholeCamera, manoeuvre: ParkingManoeuvre, t_end_s: float,
               gimbal: GimbalJitter, rng: np.random.Generator) -> FollowFlight:
    dt = 0.02
    t_grid = np.arange(-0.5, t_end_s + 0.5 + dt, dt)  # a margin for exposures around the first and last frames
    vehicle = config.vehicle
    state = manoeuvre.state(t_grid)
    mx, my = vehicle.marker_offset_m
    c, s = np.cos(state[:, 2]), np.sin(state[:, 2])
    target = np.column_stack([state[:, 0] + c * mx - s * my, state[:, 1] + s * mx + c * my,
                              state[:, 2] + math.radians(vehicle.marker_yaw_deg)])
    camera = follower_camera(base)
    sim = SimulationConfig(
        camera=camera,
        follower=FollowerConfig(hold_height_m=config.altitude_m).for_focal_length(camera.fx_px),
        marker_height_m=vehicle.marker_height_m,
        disturbance=DisturbanceConfig(altitude_wander_m=config.altitude_wander_m, altitude_period_s=ALTITUDE_PERIOD_S),
        noise=MeasurementNoise(),
    )
    result = follow_trajectory(target, t_grid, sim, rng)
    poses = result.poses
    if config.follow_yaw:  # the heading held on the car's, the PID follower's position kept
        wander = SmoothNoise(math.radians(config.hover_jitter_deg), rng)
        poses = poses.copy()
        poses[:, 2] = np.unwrap(state[:, 2]) + wander(t_grid)
    return FollowFlight(t_grid, poses, result.visible, gimbal)


def fly_hover(config: ParkingConfig, base: PinholeCamera, manoeuvre: ParkingManoeuvre, t_end_s: float,
              gimbal: GimbalJitter, rng: np.random.Generator) -> HoverFlight:
    """Over the manoeuvre, heading along the car at the start; across the aisle as
    near the aisle's centre as keeps the whole manoeuvre in view."""
    heading = manoeuvre.heading_rad
    forward, left = np.array([math.cos(heading), math.sin(heading)]), np.array([-math.sin(heading), math.cos(heading)])
    corners = body_corners(manoeuvre, config.vehicle, np.linspace(0.0, t_end_s, 200))
    along, across = corners @ forward, corners @ left
    half_across = _view_m(base, config.altitude_m - config.vehicle.marker_height_m)[0] / 2 - _VIEW_MARGIN_M
    lo, hi = across.max() - half_across, across.min() + half_across
    centre_across = float(np.clip(0.0, lo, hi)) if lo <= hi else float(across.mean())
    centre = forward * (along.min() + along.max()) / 2 + left * centre_across
    jitter = math.radians(config.hover_jitter_deg)
    wander = (SmoothNoise(config.hover_jitter_m, rng), SmoothNoise(config.hover_jitter_m, rng), SmoothNoise(jitter, rng))
    altitude = sample_disturbance(DisturbanceConfig(gust_rms_mps=0.0, drift_mps=0.0, yaw_jitter_rms_dps=0.0,
                                                    altitude_wander_m=config.altitude_wander_m,
                                                    altitude_period_s=ALTITUDE_PERIOD_S, components=3), rng)
    return HoverFlight(centre, config.altitude_m, heading, wander, altitude, gimbal)


def _view_m(camera: PinholeCamera, range_m: float) -> tuple[float, float]:
    """Width and height (m) a nadir view covers at `range_m` (pinhole)."""
    return range_m * camera.width_px / camera.camera_matrix[0, 0], range_m * camera.height_px / camera.camera_matrix[1, 1]


def hover_approach_m(config: ParkingConfig, base: PinholeCamera) -> float:
    """The longest straight drive that keeps the whole manoeuvre in the hover view."""
    probe = plan_manoeuvre(config, 0.0, np.random.default_rng(0), heading_rad=0.0)
    corners = body_corners(probe, config.vehicle, np.linspace(0.0, probe.end_s, 200))
    extent = np.ptp(corners[:, 0])
    view = _view_m(base, config.altitude_m - config.vehicle.marker_height_m)[1]
    return float(np.clip(view - 2 * _VIEW_MARGIN_M - extent - 0.1, 1.0, 30.0))


def seen_ground(camera: PinholeCamera, site_T_cam: np.ndarray, margin_m: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lo, hi) of the ground (z = 0) that the image border sees over
    the flight, from the exact rays of border pixels; rays above the horizon reach 300 m."""
    W, H = camera.width_px, camera.height_px
    u, v = np.linspace(-0.5, W - 0.5, 9), np.linspace(-0.5, H - 0.5, 7)
    border = np.vstack([np.column_stack([u, np.full_like(u, v[0])]), np.column_stack([u, np.full_like(u, v[-1])]),
                        np.column_stack([np.full_like(v, u[0]), v]), np.column_stack([np.full_like(v, u[-1]), v])])
    rays_cam = np.column_stack([undistorted_rays(camera, border), np.ones(len(border))])
    points = []
    for T in site_T_cam[:: max(1, len(site_T_cam) // 60)]:
        rays = rays_cam @ T[:3, :3].T
        down = -rays[:, 2]
        reach = np.where(down > 1e-6, T[2, 3] / np.maximum(down, 1e-6), np.inf)
        scale = np.minimum(reach, 300.0 / np.maximum(np.linalg.norm(rays[:, :2], axis=1), 1e-9))
        points.append(T[:2, 3] + rays[:, :2] * scale[:, None])
    points = np.vstack(points)
    return points.min(axis=0) - margin_m, points.max(axis=0) + margin_m


# ---------------------------------------------------------------------------
# what the camera can see


@dataclass(frozen=True, eq=False)
class InViewScene:
    """A Scene whose surfaces_at(t) leaves out surfaces wholly outside the camera's
    view at t (all corners in front and beyond one side of the image's ray box),
    so the renderer spends no time on them; surfaces reaching behind the camera are kept."""

    scene: Scene
    camera_path: CameraPath
    ray_box: tuple[float, float, float, float]
    """x_min, x_max, y_min, y_max of the undistorted rays (x/z, y/z) of the image border."""
    _static_corners: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        corners = np.array([s.corners_site() for s in self.scene.static]).reshape(-1, 4, 3)
        object.__setattr__(self, "_static_corners", corners)

    @staticmethod
    def ray_box_of(camera: PinholeCamera, margin: float = 0.01) -> tuple[float, float, float, float]:
        W, H = camera.width_px, camera.height_px
        u, v = np.linspace(-0.5, W - 0.5, 65), np.linspace(-0.5, H - 0.5, 37)
        border = np.vstack([np.column_stack([u, np.full_like(u, v[0])]), np.column_stack([u, np.full_like(u, v[-1])]),
                            np.column_stack([np.full_like(v, u[0]), v]), np.column_stack([np.full_like(v, u[-1]), v])])
        rays = undistorted_rays(camera, border)
        return (float(rays[:, 0].min() - margin), float(rays[:, 0].max() + margin),
                float(rays[:, 1].min() - margin), float(rays[:, 1].max() + margin))

    @property
    def background_bgr(self):
        return self.scene.background_bgr

    def _keep(self, corners_site: np.ndarray, cam_T_site: np.ndarray) -> np.ndarray:
        cam = corners_site @ cam_T_site[:3, :3].T + cam_T_site[:3, 3]
        z = cam[..., 2]
        in_front = np.all(z > 1e-3, axis=1)
        zs = np.where(z > 1e-3, z, 1.0)
        x, y = cam[..., 0] / zs, cam[..., 1] / zs
        x0, x1, y0, y1 = self.ray_box
        outside = (np.all(x < x0, axis=1) | np.all(x > x1, axis=1) | np.all(y < y0, axis=1) | np.all(y > y1, axis=1))
        return ~(in_front & outside)

    def surfaces_at(self, t_s: float) -> tuple[Surface, ...]:
        cam_T_site = invert(self.camera_path(t_s))
        keep = self._keep(self._static_corners, cam_T_site)
        static = [s for s, k in zip(self.scene.static, keep) if k]
        moving = [s.posed(rig.site_T_body(t_s)) for rig in self.scene.rigs for s in rig.body_surfaces]
        if moving:
            keep = self._keep(np.array([s.corners_site() for s in moving]), cam_T_site)
            moving = [s for s, k in zip(moving, keep) if k]
        return (*static, *moving)

    def surfaces_over(self, t_s: np.ndarray) -> tuple[tuple[Surface, np.ndarray], ...]:
        """The scene's surfaces over many instants (a rolling shutter's rows), none left
        out: the renderer skips, per row, what that row does not see."""
        return self.scene.surfaces_over(t_s)


# ---------------------------------------------------------------------------
# the flight and its truth


@dataclass(frozen=True, eq=False)
class ParkingFlight:
    """A simulated parking flight: its truth per frame and a renderer for its frames."""

    config: ParkingConfig
    camera: PinholeCamera
    """The true camera the frames are rendered with."""
    reported_camera: PinholeCamera
    """What camera.yaml says (the truth unless config.calibration_error)."""
    lot: ParkingLot
    manoeuvre: ParkingManoeuvre
    t_s: np.ndarray
    """F frame times, seconds (frame / fps; the middle of each exposure)."""
    site_T_cam: np.ndarray
    """Fx4x4 camera poses in the lot frame."""
    map_T_lot: np.ndarray
    """4x4: lot frame to the contract's map frame (the vehicle origin at frame 0)."""
    scene: Scene
    camera_path: CameraPath
    target_spot_id: int
    """The spot the car parks in."""
    stray_marker_ids: tuple[int, ...]
    """Ids of markers on parked cars' roofs (distractors)."""
    gain: SmoothNoise

    @property
    def vehicle(self) -> EgoVehicle:
        return self.config.vehicle

    @property
    def frames(self) -> int:
        return len(self.t_s)

    @cached_property
    def renderer(self) -> PlanarRenderer:
        return PlanarRenderer(self.camera, self.config.supersample)

    @cached_property
    def _in_view(self) -> InViewScene:
        return InViewScene(self.scene, self.camera_path, InViewScene.ray_box_of(self.camera))

    def render_frame(self, frame: int) -> np.ndarray:
        """The 8-bit BGR image of one frame, degraded as configured. Deterministic:
        the same frame always renders the same, in any order."""
        if not 0 <= frame < self.frames:
            raise IndexError(f"frame {frame} outside 0..{self.frames - 1}")
        d = self.config.degradations
        t = float(self.t_s[frame])
        linear = render_exposure(self.renderer, self._in_view, self.camera_path, t, d.exposure_s)
        rng = np.random.default_rng([self.config.seed, 0x9A, frame])
        return finish_image(linear, d, 1.0 + float(self.gain(t)), rng)

    # -- truth in the map frame ----------------------------------------------

    @cached_property
    def map_T_cam(self) -> np.ndarray:
        """Fx4x4 camera poses (OpenCV camera axes to map axes)."""
        return np.einsum("ij,fjk->fik", self.map_T_lot, self.site_T_cam)

    @cached_property
    def vehicle_xy_yaw(self) -> np.ndarray:
        """Fx3 vehicle origin x, y (m) and heading (rad, counter-clockwise from map x), map frame."""
        state = self.manoeuvre.state(self.t_s)
        R, t = self.map_T_lot[:2, :2], self.map_T_lot[:2, 3]
        xy = state[:, :2] @ R.T + t
        yaw = state[:, 2] + math.atan2(self.map_T_lot[1, 0], self.map_T_lot[0, 0])
        return np.column_stack([xy, yaw])

    def map_T_vehicle(self, frame: int) -> np.ndarray:
        x, y, yaw = self.vehicle_xy_yaw[frame]
        return flat_pose(x, y, 0.0, yaw)

    def marker_corners_map(self, frame: int) -> np.ndarray:
        """4x3 roof-marker corners (OpenCV order) in the map frame."""
        return marker_corners_site(self.map_T_vehicle(frame) @ self.vehicle.vehicle_T_marker, self.vehicle.marker_size_m)

    @cached_property
    def spot_ids(self) -> np.ndarray:
        return np.array([s.spot_id for s in self.lot.spots])

    @cached_property
    def spot_corners_map(self) -> np.ndarray:
        """Sx4x2 inner corners of every spot (order of `spot_ids`), map frame."""
        corners = np.array([s.corners_lot for s in self.lot.spots])
        return corners @ self.map_T_lot[:2, :2].T + self.map_T_lot[:2, 3]

    @cached_property
    def spot_paint(self) -> np.ndarray:
        """Sx4 paint coverage at each inner corner (0 where worn through)."""
        return np.array([s.paint for s in self.lot.spots])

    @cached_property
    def corner_visibility(self) -> tuple[np.ndarray, np.ndarray]:
        """(in_view, visible), FxSx4 booleans: the corner projects into the image
        (in front of the camera), and also no car (parked or the ego car) stands
        on the line of sight from the camera centre to it."""
        corners = np.array([s.corners_lot for s in self.lot.spots]).reshape(-1, 2)
        points = np.column_stack([corners, np.zeros(len(corners))])
        parked = [solid for car in self.lot.cars for solid in solids_in(car.lot_T_body, car.shape)]
        W, H = self.camera.width_px, self.camera.height_px
        in_view = np.zeros((self.frames, len(points)), dtype=bool)
        visible = np.zeros_like(in_view)
        for f, t in enumerate(self.t_s):
            cam_T_site = invert(self.site_T_cam[f])
            front = self.camera.depth(points, cam_T_site) > 0
            uv = self.camera.project(points, cam_T_site)
            inside = front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
            ego = solids_in(self.manoeuvre.lot_T_vehicle(float(t)), self.vehicle.shape)
            hidden = segments_hit(self.site_T_cam[f][:3, 3], points, parked + ego)
            in_view[f], visible[f] = inside, inside & ~hidden
        shape = (self.frames, len(self.lot.spots), 4)
        return in_view.reshape(shape), visible.reshape(shape)


# ---------------------------------------------------------------------------
# building the flight


def simulate_parking(config: ParkingConfig) -> ParkingFlight:
    """Plan the manoeuvre, fly the drone, lay out the lot under what it sees, build the scene."""
    rng = np.random.default_rng(config.seed)
    rng_motion, rng_flight, rng_lot, rng_ground, rng_scene = (np.random.default_rng(s) for s in rng.integers(0, 2**63, 5))
    base = fisheye_4k_camera() if config.lens == "fisheye" else parking_4k_camera()
    camera = replace(base.scaled(config.width_px / 3840), readout_time_s=config.readout_time_s)
    reported = config.calibration_error.apply(camera)
    vehicle = config.vehicle

    approach = config.approach_m
    if approach is None:
        approach = 15.0 if config.follow else hover_approach_m(config, base)
    manoeuvre = plan_manoeuvre(config, approach, rng_motion)
    frames = config.frames or int(math.ceil((manoeuvre.end_s + config.end_dwell_s) * config.fps))
    t_s = np.arange(frames) / config.fps
    t_end = float(t_s[-1])

    jitter = math.radians(config.hover_jitter_deg)
    gimbal = GimbalJitter(SmoothNoise(jitter, rng_flight), SmoothNoise(jitter, rng_flight))
    fly = fly_follow if config.follow else fly_hover
    t_cover = max(t_end, manoeuvre.end_s)
    camera_path = fly(config, base, manoeuvre, t_cover, gimbal, rng_flight)
    site_T_cam = np.array([camera_path(float(t)) for t in t_s])

    # The lot under everything the camera sees over the whole manoeuvre, through the
    # 4K camera: the same lot for any --frames and --width.
    lo, hi = seen_ground(base, np.array([camera_path(float(t)) for t in np.linspace(0.0, t_cover, 120)]))
    p = config.layout.spot_width_m
    index_range = (min(-1, int(math.floor(lo[0] / p))), max(2, int(math.ceil(hi[0] / p))))
    # The target spot, and its neighbour on the outside of the turn (the bonnet swings over it).
    lot = build_lot(config.layout, index_range, {(1, 0), (1, 1)}, config.occupancy, config.wear, rng_lot)
    target_spot_id = next(s.spot_id for s in lot.spots if (s.row, s.index) == (1, 0))
    texel = float(np.clip(config.altitude_m / camera.focal_px, 0.01, 0.05))
    ground = ground_surface(config.layout, lo, hi, texel, lot.spots, rng_ground)

    d = config.degradations
    static: list[Surface] = [ground]
    for line in lot.lines:
        static += line.surfaces(rng_scene, config.wear)
    static += debris_surfaces(lot, d.occluders, rng_scene)
    n_ids = len(aruco_dictionary(vehicle.dictionary).bytesList)
    stray_ids = [i for i in rng_scene.permutation(n_ids).tolist() if i != vehicle.marker_id][: min(d.distractors, len(lot.cars))]
    carriers = set(rng_scene.permutation(len(lot.cars))[: len(stray_ids)].tolist())
    strays = iter(stray_ids)
    for k, car in enumerate(lot.cars):
        body = list(car.shape.surfaces(car.name, car.bgr))
        if k in carriers:
            x_rear, x_front, _ = car.shape.roof_extent()
            size = float(rng_scene.uniform(0.3, 0.45))
            body.append(marker_surface(f"{car.name}.marker", vehicle.dictionary, next(strays), size,
                                       pose(rot_z(float(rng_scene.uniform(-math.pi, math.pi))),
                                            ((x_rear + x_front) / 2, 0.0, car.shape.roof_height_m)), layer=6))
        for s in body:
            posed = s.posed(car.lot_T_body)
            static.append(posed if posed.supersample is not None or s.name.endswith(".marker")
                          else _with_supersample(posed, 2))
    ego_surfaces = [_with_supersample(s, 2) for s in vehicle.shape.surfaces("ego", EGO_BGR)]
    ego_surfaces.append(marker_surface("ego.marker", vehicle.dictionary, vehicle.marker_id, vehicle.marker_size_m,
                                       vehicle.vehicle_T_marker, layer=6))

    def lot_T_vehicles(t_s: np.ndarray) -> np.ndarray:  # many at once: a rolling shutter's rows
        x, y, yaw = manoeuvre.state(t_s).T
        return flat_poses(x, y, 0.0, yaw)

    scene = Scene(tuple(static), (Rig("ego", tuple(ego_surfaces), manoeuvre.lot_T_vehicle, lot_T_vehicles),),
                  background_bgr=(70.0, 96.0, 62.0))
    map_T_lot = invert(manoeuvre.lot_T_vehicle(float(t_s[0])))
    gain = SmoothNoise(d.gain_variation, rng_scene, 0.05, 0.4)
    return ParkingFlight(config, camera, reported, lot, manoeuvre, t_s, site_T_cam, map_T_lot, scene, camera_path,
                         target_spot_id, tuple(stray_ids), gain)


def _with_supersample(surface: Surface, supersample: int) -> Surface:
    """Car panels are one colour each: 2 x 2 sub-samples put their edges within a
    quarter pixel at a quarter of the cost of 4 x 4."""
    return replace(surface, supersample=supersample)
