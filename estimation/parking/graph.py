"""The parking smoother's problem and factor graph: which variables a parking
flight has, a first guess for every one, and the factors over them
(skygraph.estimation.parking.smoother solves it).

    problem = index_parking(spots, markers, camera, vehicle, options)
    initial = initial_values(problem)
    graph, first_projection, sightings = build_graph(problem, initial, options)

The graph (factor families of skygraph.estimation.factors where they fit; map
frame as skygraph.estimation.parking.types states it):

- a camera pose X(frame) (Pose3, map_T_cam, OpenCV axes) for every frame with
  a spot corner or the roof marker seen, joined by a random walk
  (factors.camera_walk);
- the car as a Pose3 E(0, frame) held planar on the ground (z = 0, roll and
  pitch 0, tight priors; x, y, yaw free) for every frame given, with a twist
  V(0, frame) (Vector6, body frame: rad/s then m/s) and white noise on
  acceleration between frames (factors.target_motion); a car rolls without
  slipping sideways, so every twist's lateral (and vertical) speed has a
  zero-mean prior of `lateral_speed_sigma_mps`: the rear axle's velocity points
  along the car. Pose3 rather than a lifted Pose2: the built-in C++ factors
  (WNOA motion, bearing-range, projection) then apply unchanged, and the planar
  priors cost three rows per frame;
- the roof marker's four corners P(0, frame, k) (Point3), tied to the car pose
  by BearingRangeFactor3D at their place in the vehicle frame (marker offset,
  marker_height, marker_yaw: vehicle_T_marker) to `marker_rigid_sigma_m`, each
  seen through GenericProjectionFactorCal3DS2;
- every spot corner S(4 i + k) (Point3, i the spot's rank among the spot ids
  seen; skygraph.estimation.keys.spot_corner_key) on the ground (prior z = 0 to
  `ground_sigma_m`), seen through the same projection factor with the real lens
  model (k3 and beyond folded into the measured pixels: factors.cal3ds2_pixels);
- the gauge: the first car pose at the identity, to `gauge_sigma`; the scale
  comes from the roof marker's size alone.

The camera's tilt about the ground's normal is weakly observed (a small marker
at 20 m shows almost no perspective), and a tilt warps the whole ground map
projectively, so each camera has an optional attitude prior
(`camera_tilt_sigma_rad`, None to leave it out): the gimbal holds the camera
pointing straight down, up to its wander and the lot's slope.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, FrameSpots, Target, Vehicle, diagonal_intersection
from skygraph.estimation import factors, keys, noise
from skygraph.estimation.graph import camera_from_homography, homography_dlt, ray_plane
from skygraph.estimation.parking.types import ParkingOptions, marker_corner_sigma_px

#: The car's index among "targets" in skygraph.estimation.keys (E, V, P keys).
_CAR = 0
_CORNERS = keys.CORNERS


# --------------------------------------------------------------------------------------
# Keys


def vehicle_pose_key(frame: int) -> int:
    """E(0, frame): the car's pose (map_T_vehicle) in a frame."""
    return keys.target_pose_key(_CAR, frame)


def vehicle_twist_key(frame: int) -> int:
    """V(0, frame): the car's body-frame twist in a frame."""
    return keys.target_velocity_key(_CAR, frame)


# --------------------------------------------------------------------------------------
# The problem


@dataclass(frozen=True)
class Sighting:
    """One corner (spot or roof marker) in one frame."""

    frame: int
    key: int
    """The corner's Point3 key."""
    pixel: np.ndarray
    """Measured pixel remapped for gtsam.Cal3DS2."""
    ideal: np.ndarray
    """Undistorted point on the normalised image plane z = 1."""
    sigma_px: float
    is_marker: bool


@dataclass(frozen=True)
class ParkingProblem:
    """The variables and observations of one parking flight."""

    camera: CameraModel
    vehicle: Vehicle
    frames: tuple[int, ...]
    """Every frame given, sorted: each has a car state."""
    stamps_ns: dict[int, int]
    camera_frames: tuple[int, ...]
    marker_frames: tuple[int, ...]
    spot_corners: tuple[tuple[int, int], ...]
    """(spot_id, corner) of every spot corner seen, sorted; S keys by rank of spot id."""
    corner_keys: dict[tuple[int, int], int]
    sightings: tuple[Sighting, ...]
    duplicate_spots: int

    def vehicle_T_marker(self) -> gtsam.Pose3:
        v = self.vehicle
        return gtsam.Pose3(gtsam.Rot3.Yaw(math.radians(v.marker_yaw_deg)),
                           np.array([v.marker_offset_m[0], v.marker_offset_m[1], v.marker_height_m]))

    def marker_corners_vehicle(self) -> np.ndarray:
        """4x3 roof-marker corners in the vehicle frame, OpenCV order."""
        T = self.vehicle_T_marker()
        return np.array([T.transformFrom(c) for c in factors.marker_corners_local(self.vehicle.marker_size_m)])


def index_parking(spots: Sequence[FrameSpots], markers: Sequence[FrameDetections], camera: CameraModel,
                  vehicle: Vehicle, options: ParkingOptions) -> ParkingProblem:
    """The problem of a parking flight: every frame given (a car state each), the
    frames with a sighting (a camera each), the spot corners seen (S keys by the
    rank of their spot id) and every corner sighting; ValueError when a frame has
    two stamps or the stamps do not increase with the frame. A spot id seen twice
    in one frame is counted and its later sightings left out."""
    stamps: dict[int, int] = {}
    for item in (*spots, *markers):
        previous = stamps.setdefault(int(item.frame), int(item.stamp_ns))
        if previous != int(item.stamp_ns):
            raise ValueError(f"frame {item.frame}: expected one stamp_ns, got {previous} and {item.stamp_ns}")
    frames = tuple(sorted(stamps))
    ordered = [stamps[f] for f in frames]
    if any(b <= a for a, b in zip(ordered, ordered[1:])):
        raise ValueError("stamp_ns: expected times increasing with the frame index")

    raw_spots: list[tuple[int, int, int, np.ndarray, float]] = []  # frame, spot_id, corner, pixel, sigma
    duplicates = 0
    for frame_spots in spots:
        seen_ids: set[int] = set()
        for observation in frame_spots.spots:
            if observation.spot_id in seen_ids:
                duplicates += 1
                continue
            seen_ids.add(observation.spot_id)
            for corner, pixel in zip(observation.corner_index, observation.corners_px):
                raw_spots.append((int(frame_spots.frame), int(observation.spot_id), corner, pixel, observation.sigma_px))
    spot_ids = sorted({s for _, s, _, _, _ in raw_spots})
    rank = {s: i for i, s in enumerate(spot_ids)}
    corners = sorted({(s, c) for _, s, c, _, _ in raw_spots})
    corner_keys = {(s, c): keys.spot_corner_key(rank[s], c) for s, c in corners}

    sightings: list[Sighting] = []
    if raw_spots:
        pixels = np.array([p for _, _, _, p, _ in raw_spots])
        remapped, ideal = factors.cal3ds2_pixels(camera, pixels), factors.undistort_normalised(camera, pixels)
        for (frame, spot_id, corner, _, sigma), uv, xy in zip(raw_spots, remapped, ideal):
            sightings.append(Sighting(frame, corner_keys[(spot_id, corner)], uv, xy, float(sigma), False))
    marker_frames = []
    for frame_markers in markers:
        detection = frame_markers.by_id().get(vehicle.marker_id)
        if detection is None:
            continue
        marker_frames.append(int(frame_markers.frame))
        sigma = marker_corner_sigma_px(detection.perimeter_px, options)
        remapped = factors.cal3ds2_pixels(camera, detection.corners_px)
        ideal = factors.undistort_normalised(camera, detection.corners_px)
        for k in range(_CORNERS):
            key = keys.target_corner_key(_CAR, frame_markers.frame, k)
            sightings.append(Sighting(int(frame_markers.frame), key, remapped[k], ideal[k], sigma, True))
    camera_frames = tuple(sorted({s.frame for s in sightings}))
    return ParkingProblem(camera, vehicle, frames, stamps, camera_frames, tuple(sorted(marker_frames)), tuple(corners),
                    corner_keys, tuple(sightings), duplicates)


# --------------------------------------------------------------------------------------
# Initial guess


def _planar(x: float, y: float, yaw: float) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Yaw(float(yaw)), np.array([float(x), float(y), 0.0]))


def _nadir_camera(map_xy: np.ndarray, height_m: float, yaw_rad: float) -> gtsam.Pose3:
    """A camera at height_m over map_xy looking straight down, image top along yaw."""
    down = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # image x right of the heading
    return gtsam.Pose3(gtsam.Rot3.Yaw(float(yaw_rad)).compose(gtsam.Rot3(down)),
                       np.array([map_xy[0], map_xy[1], height_m]))


def _car_from_marker(map_T_cam: gtsam.Pose3, marker_ideal: np.ndarray,
                     problem: ParkingProblem) -> tuple[float, float, float] | None:
    """(x, y, yaw) of the car: the marker's corner rays meet the roof plane."""
    hits = ray_plane(map_T_cam, marker_ideal, problem.vehicle.marker_height_m)
    if hits is None:
        return None
    x_axis = (hits[1] - hits[0]) + (hits[2] - hits[3])
    yaw = float(np.arctan2(x_axis[1], x_axis[0])) - math.radians(problem.vehicle.marker_yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = problem.vehicle.marker_offset_m
    centre = hits.mean(axis=0)
    return float(centre[0] - (c * ox - s * oy)), float(centre[1] - (s * ox + c * oy)), yaw


def _anchor_camera(marker_ideal: np.ndarray, problem: ParkingProblem) -> gtsam.Pose3:
    """The camera of the first frame with the roof marker, the car at the origin,
    taken as looking straight down: the marker's tilt, and so a homography's, is
    lost in the corner noise at drone range (tens of degrees off at 20 px a side),
    while its size gives the range and its x axis the heading. The solve finds the
    actual tilt."""
    c = np.asarray(marker_ideal)
    side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    height = problem.vehicle.marker_size_m / max(side, 1e-9) + problem.vehicle.marker_height_m
    # A nadir camera of heading h shows a map direction at angle psi as the image
    # direction (sin(h - psi), -cos(h - psi)).
    a = (c[1] - c[0]) + (c[2] - c[3])
    map_T_marker = problem.vehicle_T_marker()
    heading = factors.yaw_of(map_T_marker) + math.atan2(a[0], -a[1])
    camera = _nadir_camera(np.zeros(2), height, heading)
    # Then shift it so that the marker centre's ray meets the marker.
    ray = camera.rotation().rotate(np.append(diagonal_intersection(c), 1.0))
    offset = ray[:2] / -ray[2] * (height - problem.vehicle.marker_height_m)
    return _nadir_camera(map_T_marker.translation()[:2] - offset, height, heading)


def initial_values(problem: ParkingProblem) -> gtsam.Values:
    """Cameras and corners frame by frame outwards from the first frame with the roof
    marker (the anchor, its car at the origin): a camera from the homography of
    >= 4 corners already placed (else the previous frame's camera), new corners
    where their rays meet the ground; the whole guess rescaled to the markers'
    sizes; the car where the marker's rays meet the roof plane, interpolated
    between sightings; then moved into the map frame."""
    by_frame: dict[int, list[Sighting]] = {}
    for s in problem.sightings:
        by_frame.setdefault(s.frame, []).append(s)
    markers = {f: np.array([s.ideal for s in seen if s.is_marker]) for f, seen in by_frame.items()}
    markers = {f: m for f, m in markers.items() if len(m) == _CORNERS}
    anchor = problem.marker_frames[0]
    ordered = [f for f in problem.camera_frames if f >= anchor] + [f for f in reversed(problem.camera_frames) if f < anchor]

    cameras: dict[int, gtsam.Pose3] = {}
    corners: dict[int, np.ndarray] = {}
    previous = anchor
    for frame in ordered:
        if frame == anchor:
            cameras[frame] = _anchor_camera(markers[anchor], problem)
        else:
            if frame < anchor < previous:
                previous = anchor  # the backward sweep starts at the anchor again
            placed = [s for s in by_frame[frame] if not s.is_marker and s.key in corners]
            pose = None
            if len(placed) >= 4:
                H = homography_dlt(np.array([corners[s.key][:2] for s in placed]), np.array([s.ideal for s in placed]))
                pose = camera_from_homography(H, 0.0) if H is not None else None
            cameras[frame] = pose if pose is not None else cameras[previous]
        for s in by_frame[frame]:
            if not s.is_marker and s.key not in corners:
                hit = ray_plane(cameras[frame], s.ideal[None, :], 0.0)
                if hit is not None:
                    corners[s.key] = hit[0]
        previous = frame
    for key in problem.corner_keys.values():
        # A corner whose every ray misses the ground: under the first camera.
        corners.setdefault(key, np.array([*cameras[problem.camera_frames[0]].translation()[:2], 0.0]))
    # The sweep inherits the anchor frame's scale, one marker's size; every frame's
    # marker gives it again. Left to LM, a scale error of a few per cent crawls
    # out at a damped step per iteration (all variables move together).
    scale = _scale_correction(problem, cameras, markers)
    cameras = {f: gtsam.Pose3(c.rotation(), scale * c.translation()) for f, c in cameras.items()}
    corners = {key: scale * c for key, c in corners.items()}
    cars = {anchor: (0.0, 0.0, 0.0)}
    for frame in markers:
        car = _car_from_marker(cameras[frame], markers[frame], problem) if frame != anchor else None
        if car is not None:
            cars[frame] = car

    # The sweep's frame has the car at the origin in the anchor frame; the map's is the first frame's.
    poses = _interpolated_cars(problem, cars)
    map_T_anchor = poses[problem.frames[0]].inverse()
    values = gtsam.Values()
    for frame in problem.camera_frames:
        values.insert(keys.camera_key(frame), map_T_anchor.compose(cameras[frame]))
    for key, point in corners.items():
        values.insert(key, map_T_anchor.transformFrom(np.array([point[0], point[1], 0.0])))
    poses = {f: map_T_anchor.compose(p) for f, p in poses.items()}
    local = problem.marker_corners_vehicle()
    for frame in problem.frames:
        values.insert(vehicle_pose_key(frame), poses[frame])
    for frame, twist in _twists(problem, poses).items():
        values.insert(vehicle_twist_key(frame), twist)
    for frame in problem.marker_frames:
        for corner_index, corner in enumerate(local):
            values.insert(keys.target_corner_key(_CAR, frame, corner_index), poses[frame].transformFrom(corner))
    return values


def _scale_correction(problem: ParkingProblem, cameras: dict[int, gtsam.Pose3],
                      markers: dict[int, np.ndarray]) -> float:
    """Factor on the guess's lengths about the anchor car: the median over frames of
    (range from the marker's size + roof height) / the camera's height."""
    ratios = []
    for frame, corners in markers.items():
        side = float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))
        height = cameras[frame].translation()[2]
        if side > 0 and height > problem.vehicle.marker_height_m:
            ratios.append((problem.vehicle.marker_size_m / side + problem.vehicle.marker_height_m) / height)
    return float(np.median(ratios)) if ratios else 1.0


def _interpolated_cars(problem: ParkingProblem,
                       cars: dict[int, tuple[float, float, float]]) -> dict[int, gtsam.Pose3]:
    placed = sorted(cars)
    t = np.array([problem.stamps_ns[f] for f in placed], dtype=float)
    states = np.array([cars[f] for f in placed])
    states[:, 2] = np.unwrap(states[:, 2])
    poses = {}
    for frame in problem.frames:
        stamp = float(problem.stamps_ns[frame])
        x, y, yaw = (float(np.interp(stamp, t, states[:, i])) for i in range(3))
        poses[frame] = _planar(x, y, yaw)
    return poses


def _twists(problem: ParkingProblem, poses: dict[int, gtsam.Pose3]) -> dict[int, np.ndarray]:
    frames = problem.frames
    twists = {}
    for f0, f1 in zip(frames, frames[1:]):
        dt = (problem.stamps_ns[f1] - problem.stamps_ns[f0]) * 1e-9
        twist = gtsam.Pose3.Logmap(poses[f0].between(poses[f1])) / dt
        twist[[0, 1, 4, 5]] = 0.0  # planar, no slip
        twists[f0] = twist
    twists[frames[-1]] = twists[frames[-2]] if len(frames) > 1 else np.zeros(6)
    return twists


# --------------------------------------------------------------------------------------
# The graph, one family at a time


def _gauge(problem: ParkingProblem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    model = gtsam.noiseModel.Isotropic.Sigma(6, options.gauge_sigma)
    graph.add(gtsam.PriorFactorPose3(vehicle_pose_key(problem.frames[0]), gtsam.Pose3(), model))
    return graph


def _vehicle_planar(problem: ParkingProblem, initial: gtsam.Values,
                    options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """The car stays on the ground, level: z = 0 and roll, pitch 0 in the map frame."""
    graph = gtsam.NonlinearFactorGraph()
    height = gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.FREE_SIGMA, noise.FREE_SIGMA, options.vehicle_height_sigma_m]))
    tilt = gtsam.noiseModel.Diagonal.Sigmas(np.array([options.vehicle_tilt_sigma_rad, options.vehicle_tilt_sigma_rad,
                                                      noise.FREE_SIGMA]))
    for frame in problem.frames:
        key = vehicle_pose_key(frame)
        yaw = factors.yaw_of(initial.atPose3(key))
        graph.add(gtsam.PoseTranslationPrior3D(key, np.zeros(3), height))
        graph.add(gtsam.PoseRotationPrior3D(key, gtsam.Rot3.Yaw(yaw), tilt))
    return graph


def _vehicle_motion(problem: ParkingProblem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """White noise on acceleration between the car's states, and no sideslip."""
    target = Target("vehicle", problem.vehicle.marker_id, problem.vehicle.marker_height_m,
                    problem.vehicle.marker_size_m, kind="vehicle")
    stamps = [problem.stamps_ns[f] for f in problem.frames]
    graph = factors.target_motion(_CAR, target, problem.frames, stamps, options.smoother_options())
    s = options.lateral_speed_sigma_mps
    rate = s / max(problem.vehicle.length_m, 1.0)  # roll and pitch rates: the same speed at the car's ends
    no_slip = gtsam.noiseModel.Diagonal.Sigmas(np.array([rate, rate, noise.FREE_SIGMA, noise.FREE_SIGMA, s, s]))
    for frame in problem.frames:
        graph.add(gtsam.PriorFactorVector(vehicle_twist_key(frame), np.zeros(6), no_slip))
    return graph


def _roof_marker(problem: ParkingProblem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """Each frame's marker corners at their place on the roof: bearing and range
    from the car origin, to marker_rigid_sigma_m in every direction."""
    graph = gtsam.NonlinearFactorGraph()
    local = problem.marker_corners_vehicle()
    sigma = options.marker_rigid_sigma_m
    for frame in problem.marker_frames:
        for k, corner in enumerate(local):
            distance = float(np.linalg.norm(corner))
            model = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma / distance, sigma / distance, sigma]))
            graph.add(gtsam.BearingRangeFactor3D(vehicle_pose_key(frame), keys.target_corner_key(_CAR, frame, k),
                                                 gtsam.Unit3(corner), distance, model))
    return graph


def _ground(problem: ParkingProblem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    model = gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.FREE_SIGMA, noise.FREE_SIGMA, options.ground_sigma_m]))
    for key in problem.corner_keys.values():
        graph.add(gtsam.PriorFactorPoint3(key, np.zeros(3), model))
    return graph


def _projections(problem: ParkingProblem,
                 options: ParkingOptions) -> tuple[gtsam.NonlinearFactorGraph, list[Sighting]]:
    """Every corner sighting through the lens; the sightings in factor order."""
    graph = gtsam.NonlinearFactorGraph()
    calibration = factors.calibration(problem.camera)
    smoother_options = options.smoother_options()
    models: dict[float, gtsam.noiseModel.Base] = {}
    for s in problem.sightings:
        model = models.get(s.sigma_px)
        if model is None:
            model = models[s.sigma_px] = noise.corner_noise(s.sigma_px, smoother_options)
        graph.add(factors.projection_factor(s.pixel, model, keys.camera_key(s.frame), s.key, calibration))
    return graph, list(problem.sightings)


def _camera_priors(problem: ParkingProblem, options: ParkingOptions) -> gtsam.NonlinearFactorGraph:
    """Random walk between cameras; optionally each looking straight down."""
    stamps = [problem.stamps_ns[f] for f in problem.camera_frames]
    graph = factors.camera_walk(problem.camera_frames, stamps, options.smoother_options())
    if options.camera_tilt_sigma_rad is not None:
        for frame in problem.camera_frames:
            graph.add(_nadir_factor(keys.camera_key(frame), options.camera_tilt_sigma_rad))
    return graph


def _nadir_factor(camera_key: int, sigma_rad: float) -> gtsam.NonlinearFactor:
    """The optical axis (camera +z) along the map's -z to sigma_rad per axis, the
    heading left free: map -z, seen from the camera, is its +z."""
    model = gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad)
    return gtsam.AttitudeFactorPose3(camera_key, gtsam.Unit3(np.array([0.0, 0.0, -1.0])), model,
                                     gtsam.Unit3(np.array([0.0, 0.0, 1.0])))


def build_graph(problem: ParkingProblem, initial: gtsam.Values,
                options: ParkingOptions) -> tuple[gtsam.NonlinearFactorGraph, int, list[Sighting]]:
    """The whole graph; the index of its first projection factor and the sightings in order."""
    graph = gtsam.NonlinearFactorGraph()
    for part in (_gauge(problem, options), _vehicle_planar(problem, initial, options), _vehicle_motion(problem, options),
                 _roof_marker(problem, options), _ground(problem, options), _camera_priors(problem, options)):
        graph.push_back(part)
    first = graph.size()
    projections, order = _projections(problem, options)
    graph.push_back(projections)
    return graph, first, order
