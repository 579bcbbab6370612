"""The smoother's problem: which variables exist, the factor graph over them, and a
first guess for every one.

Steps, as `skygraph.estimation.smoother.smooth` runs them:

1. `index_problem`: sort the frames, match detections to the site, decide the
   variables: a camera per frame with a detection or a ground homography, a
   pose per feature marker seen, a pose and twist per target per frame from
   its first to last sighting or GPS fix; the aids (ground homographies, GPS
   fixes) converted for the graph.
2. `build_graph`: concatenate the factor families of skygraph.estimation.factors,
   skygraph.estimation.homography_factors and skygraph.estimation.gps_factors.
3. `initial_values`: cameras from the caller (the PnP baseline) where given,
   else from a homography of the feature markers (numpy DLT, below), else
   carried along ground homographies from a posed frame; markers and targets
   by intersecting corner rays with their planes (GPS fixes where a target is
   unseen); gaps interpolated.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, FrameDetections, MarkerDetection, Site
from skygraph.estimation import factors, keys, noise
from skygraph.estimation import gps_factors as gps
from skygraph.estimation import homography_factors as ground
from skygraph.estimation.types import GpsFixes, SmootherAids, SmootherOptions


@dataclass(frozen=True)
class Observation:
    """One detected marker of the site in one frame."""

    frame: int
    marker_index: int
    """Index in Site.feature_markers, or in Site.targets when is_target."""
    is_target: bool
    corners_px: np.ndarray
    """4x2 measured pixels, remapped for gtsam.Cal3DS2 (factors.cal3ds2_pixels)."""
    ideal_xy: np.ndarray
    """4x2 undistorted points on the normalised image plane (for initialisation)."""
    sigma_px: float


@dataclass(frozen=True)
class Problem:
    """The variables and observations of one flight."""

    site: Site
    camera: CameraModel
    camera_frames: tuple[int, ...]
    """Frames with at least one site marker detected: each has a camera pose X(frame)."""
    stamps_ns: Mapping[int, int]
    """stamp_ns of every frame given."""
    observations: tuple[Observation, ...]
    features_seen: tuple[int, ...]
    """Indices into Site.feature_markers of markers seen at least once."""
    target_frames: Mapping[int, tuple[int, ...]]
    """Target index -> every frame from its first to its last sighting or GPS fix."""
    ignored_detections: int
    """Detections of ids the site does not know (left out)."""
    ground: tuple[ground.GroundPairs, ...] = ()
    """Ground homographies' point pairs, in the order given."""
    target_fixes: Mapping[int, GpsFixes] = field(default_factory=dict)
    """Target index -> its rover's fixes (on frames given)."""
    camera_fixes: tuple[gps.CameraFix, ...] = ()
    """The drone fixes used (on camera frames, thinned), with their bias indices."""

    def frames_seen(self, marker_index: int, is_target: bool) -> int:
        return sum(1 for o in self.observations if o.marker_index == marker_index and o.is_target == is_target)


def index_problem(
    frames: Sequence[FrameDetections],
    site: Site,
    camera: CameraModel,
    options: SmootherOptions,
    aids: SmootherAids = SmootherAids(),
) -> Problem:
    """The variables and observations of a flight. Aids are optional: ground
    homographies between frames given (each frame of one gets a camera), GPS
    fixes of targets by name (fixes on frames not given are left out) and of
    the drone."""
    homographies, camera_gps = aids.homographies, aids.camera_gps
    ordered = sorted(frames, key=lambda f: f.frame)
    for a, b in zip(ordered, ordered[1:]):
        if a.frame == b.frame:
            raise ValueError(f"frames: expected each frame once, got frame {a.frame} twice")
        if b.stamp_ns <= a.stamp_ns:
            raise ValueError(
                f"stamp_ns: expected to increase with the frame index, got {a.stamp_ns} at frame {a.frame} "
                f"and {b.stamp_ns} at frame {b.frame}"
            )
    feature_index = {m.marker_id: i for i, m in enumerate(site.feature_markers)}
    target_index = {t.marker_id: i for i, t in enumerate(site.targets)}
    matched: list[tuple[int, int, bool, MarkerDetection]] = []
    ignored = 0
    camera_frames: list[int] = []
    for frame in ordered:
        seen = False
        for detection in frame.markers:
            if detection.marker_id in feature_index:
                matched.append((frame.frame, feature_index[detection.marker_id], False, detection))
            elif detection.marker_id in target_index:
                matched.append((frame.frame, target_index[detection.marker_id], True, detection))
            else:
                ignored += 1
                continue
            seen = True
        if seen:
            camera_frames.append(frame.frame)
    observations = _observations(matched, camera, options)
    all_frames = [f.frame for f in ordered]
    given = set(all_frames)
    for h in homographies:
        for frame in (h.frame_a, h.frame_b):
            if frame not in given:
                raise ValueError(f"homographies: expected frames among those given, got frame {frame} "
                                 f"(homography {h.frame_a} -> {h.frame_b})")
    camera_frames = sorted(set(camera_frames) | {f for h in homographies for f in (h.frame_a, h.frame_b)})
    target_fixes = _target_fixes(site, aids.target_gps, given)
    target_frames: dict[int, tuple[int, ...]] = {}
    for t in range(len(site.targets)):
        sightings = [o.frame for o in observations if o.is_target and o.marker_index == t]
        if t in target_fixes:
            sightings += [int(f) for f in target_fixes[t].frames]
        if sightings:
            first, last = min(sightings), max(sightings)
            target_frames[t] = tuple(f for f in all_frames if first <= f <= last)
    stamps_ns = {f.frame: f.stamp_ns for f in ordered}
    camera_fixes = () if camera_gps is None else gps.camera_fixes_used(
        camera_gps, camera_frames, stamps_ns, options.camera_gps_interval_s)
    return Problem(
        site=site,
        camera=camera,
        camera_frames=tuple(camera_frames),
        stamps_ns=stamps_ns,
        observations=tuple(observations),
        features_seen=tuple(sorted({o.marker_index for o in observations if not o.is_target})),
        target_frames=target_frames,
        ignored_detections=ignored,
        ground=tuple(ground.ground_pairs(i, h, camera, options.ground_max_pairs) for i, h in enumerate(homographies)),
        target_fixes=target_fixes,
        camera_fixes=camera_fixes,
    )


def _target_fixes(site: Site, target_gps: Mapping[str, GpsFixes], given: set[int]) -> dict[int, GpsFixes]:
    """Target index -> its fixes on frames given."""
    index = {t.name: i for i, t in enumerate(site.targets)}
    out = {}
    for name, fixes in target_gps.items():
        if name not in index:
            raise ValueError(f"target_gps: expected names of the site's targets ({', '.join(index) or 'none'}), "
                             f"got {name!r}")
        keep = np.isin(fixes.frames, list(given))
        if np.any(keep):
            out[index[name]] = fixes.subset(keep)
    return out


def _observations(matched, camera: CameraModel, options: SmootherOptions) -> list[Observation]:
    if not matched:
        return []
    # One vectorised lens inversion for the whole flight, not one per marker.
    corners = np.concatenate([d.corners_px for _, _, _, d in matched])
    remapped = factors.cal3ds2_pixels(camera, corners).reshape(-1, 4, 2)
    ideal = factors.undistort_normalised(camera, corners).reshape(-1, 4, 2)
    sigmas = corner_sigmas_px(corners.reshape(-1, 4, 2), options)
    return [
        Observation(frame, index, is_target, remapped[i], ideal[i], float(sigmas[i]))
        for i, (frame, index, is_target, _) in enumerate(matched)
    ]


def corner_sigmas_px(corners_px: np.ndarray, options: SmootherOptions) -> np.ndarray:
    """noise.corner_sigma_px of n detections (n x 4 x 2 corners) at once, equal to it
    detection by detection (tests pin them): it runs on every detection of a flight."""
    perimeter = np.sum(np.linalg.norm(corners_px - np.roll(corners_px, -1, axis=1), axis=2), axis=1)
    return noise.corner_sigma_for_perimeter_px(perimeter, options)


def site_corner_keys(observation: Observation) -> list[int]:
    if observation.is_target:
        return [keys.target_corner_key(observation.marker_index, observation.frame, k) for k in range(keys.CORNERS)]
    return list(_feature_corner_keys(observation.marker_index))


@functools.lru_cache(maxsize=None)
def _feature_corner_keys(marker_index: int) -> tuple[int, ...]:
    # The same four keys for every sighting of a marker: asked for once per corner factor.
    return tuple(keys.feature_corner_key(marker_index, k) for k in range(keys.CORNERS))


# --------------------------------------------------------------------------------------
# The graph


def build_graph(problem: Problem, initial: gtsam.Values, options: SmootherOptions,
                known_twists: frozenset[int] = frozenset(),
                ) -> tuple[gtsam.NonlinearFactorGraph, list[tuple[Observation, int]]]:
    """The whole flight's graph, and (observation, index of its first projection
    factor) for reading residuals back. `initial` supplies the yaw about which
    the planar priors are centred. A target whose first twist key is in
    `known_twists` gets no first-twist prior (a chunk carries it in)."""
    site, camera = problem.site, problem.camera
    calibration = None if options.refine_intrinsics else factors.calibration(camera)
    graph = gtsam.NonlinearFactorGraph()

    # Feature markers: survey prior, rigid corners.
    for m in problem.features_seen:
        pose_key = keys.feature_key(m)
        yaw = factors.yaw_of(initial.atPose3(pose_key))
        graph.push_back(factors.feature_prior(m, site.feature_markers[m], yaw, options))
        corner_keys = [keys.feature_corner_key(m, k) for k in range(keys.CORNERS)]
        graph.push_back(factors.rigid_corners(pose_key, corner_keys, site.marker_size_m))

    # Targets: planar priors and rigid corners per frame of the span, motion model along it.
    for t, frames in problem.target_frames.items():
        target = site.targets[t]
        for frame in frames:
            pose_key = keys.target_pose_key(t, frame)
            yaw = factors.yaw_of(initial.atPose3(pose_key))
            graph.push_back(factors.target_planar_priors(pose_key, target, yaw, options))
        observed = sorted({o.frame for o in problem.observations if o.is_target and o.marker_index == t})
        for frame in observed:
            corner_keys = [keys.target_corner_key(t, frame, k) for k in range(keys.CORNERS)]
            graph.push_back(factors.rigid_corners(keys.target_pose_key(t, frame), corner_keys, target.marker_size_m))
        graph.push_back(factors.target_motion(t, target, frames, [problem.stamps_ns[f] for f in frames], options,
                                              keys.target_velocity_key(t, frames[0]) not in known_twists))

    # Cameras: a random walk bridges frames with few markers.
    graph.push_back(factors.camera_walk(problem.camera_frames, [problem.stamps_ns[f] for f in problem.camera_frames], options))
    if options.refine_intrinsics:
        graph.push_back(factors.intrinsics_prior(camera, options))

    # Aids: ground landmarks between camera pairs, GPS on targets and the drone.
    for pairs in problem.ground:
        graph.push_back(ground.homography_factors(pairs, options, calibration))
    for t, fixes in problem.target_fixes.items():
        graph.push_back(gps.target_gps_factors(t, fixes, problem.target_frames[t], options))
    graph.push_back(gps.camera_gps_factors(problem.camera_fixes, options))

    # Corner projections last, so their factor indices are easy to find again.
    first = graph.size()
    projections = [(observation, first + keys.CORNERS * i) for i, observation in enumerate(problem.observations)]
    graph.push_back(factors.observation_projections(
        [keys.camera_key(o.frame) for o in problem.observations],
        [site_corner_keys(o) for o in problem.observations],
        [o.corners_px for o in problem.observations],
        [o.sigma_px for o in problem.observations], options, calibration))
    return graph, projections


# --------------------------------------------------------------------------------------
# Initial guess


def homography_dlt(plane_xy: np.ndarray, image_xy: np.ndarray) -> np.ndarray | None:
    """3x3 H with image ~ H [x, y, 1] from >= 4 correspondences (normalised DLT,
    Hartley's conditioning); None when the points are (nearly) collinear."""
    if len(plane_xy) < 4:
        return None
    H, ok = homography_dlt_batch(np.asarray(plane_xy, dtype=float)[None], np.asarray(image_xy, dtype=float)[None])
    return H[0] if ok[0] else None


def homography_dlt_batch(plane_xy: np.ndarray, image_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`homography_dlt` of n problems of N >= 4 correspondences each (n x N x 2
    arrays) in one batched SVD, a Python call per frame being most of a flight's
    initialisation: (n x 3 x 3 H, n flags, False where the points are collinear)."""

    def conditioner(points):
        centre = points.mean(axis=1)
        spread = np.mean(np.linalg.norm(points - centre[:, None], axis=2), axis=1)
        scale = math.sqrt(2) / np.maximum(spread, 1e-12)
        T = np.zeros((len(points), 3, 3))
        T[:, 0, 0] = T[:, 1, 1] = scale
        T[:, :2, 2] = -scale[:, None] * centre
        T[:, 2, 2] = 1.0
        return T, scale[:, None, None] * (points - centre[:, None])

    n, count = plane_xy.shape[:2]
    Ta, a = conditioner(plane_xy)
    Tb, b = conditioner(image_xy)
    rows = np.zeros((n, count, 2, 9))
    x, y, u, v = a[..., 0], a[..., 1], b[..., 0], b[..., 1]
    rows[:, :, 0, 0], rows[:, :, 0, 1], rows[:, :, 0, 2] = -x, -y, -1.0
    rows[:, :, 1, 3], rows[:, :, 1, 4], rows[:, :, 1, 5] = -x, -y, -1.0
    rows[:, :, 0, 6], rows[:, :, 0, 7], rows[:, :, 0, 8] = u * x, u * y, u
    rows[:, :, 1, 6], rows[:, :, 1, 7], rows[:, :, 1, 8] = v * x, v * y, v
    # Four points give 8 rows: only the full V holds the null vector.
    _, s, vt = np.linalg.svd(rows.reshape(n, 2 * count, 9), full_matrices=2 * count < 9)
    # A rank below 8 (collinear points) leaves a family of solutions.
    ok = s[:, 7] >= 1e-9 * s[:, 0]
    H = np.linalg.inv(Tb) @ vt[:, -1].reshape(n, 3, 3) @ Ta
    H *= math.sqrt(2) / np.linalg.norm(H[:, :, :2], axis=(1, 2))[:, None, None]
    return H, ok


def camera_from_homography(H: np.ndarray, plane_z_m: float) -> gtsam.Pose3 | None:
    """site_T_cam from H mapping site (x, y) on the plane z = plane_z_m to the
    normalised image plane: H ~ [r1 r2 t] of cam_T_plane."""
    site_T_cam, ok = cameras_from_homographies(np.asarray(H, dtype=float)[None], plane_z_m)
    return gtsam.Pose3(site_T_cam[0]) if ok[0] else None


def cameras_from_homographies(H: np.ndarray, plane_z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """`camera_from_homography` of n homographies at once: (n x 4 x 4 site_T_cam,
    n flags, False where the pose is not finite)."""
    scale = 2.0 / (np.linalg.norm(H[:, :, 0], axis=1) + np.linalg.norm(H[:, :, 1], axis=1))
    M = scale[:, None, None] * H
    # The plane must lie in front of the camera.
    M[M[:, 2, 2] < 0] *= -1.0
    r1, r2, t = M[:, :, 0], M[:, :, 1], M[:, :, 2]
    u, _, vt = np.linalg.svd(np.stack([r1, r2, np.cross(r1, r2)], axis=2))
    flip = np.ones((len(H), 3))
    flip[:, 2] = np.linalg.det(u @ vt)
    cam_R_plane = (u * flip[:, None, :]) @ vt
    # cam_T_site = cam_T_plane * plane_T_site, plane_T_site lowering by plane_z_m.
    cam_t_site = t - plane_z_m * cam_R_plane[:, :, 2]
    site_T_cam = np.zeros((len(H), 4, 4))
    site_T_cam[:, :3, :3] = np.transpose(cam_R_plane, (0, 2, 1))
    site_T_cam[:, :3, 3] = -np.einsum("nji,nj->ni", cam_R_plane, cam_t_site)
    site_T_cam[:, 3, 3] = 1.0
    ok = np.all(np.isfinite(site_T_cam.reshape(len(H), -1)), axis=1)
    return site_T_cam, ok


def ray_plane(site_T_cam: gtsam.Pose3, ideal_xy: np.ndarray, plane_z_m: float) -> np.ndarray | None:
    """Nx3 site points where the rays through ideal image points meet z = plane_z_m;
    None if any ray misses (parallel, or the plane behind the camera)."""
    R = site_T_cam.rotation().matrix()
    origin = site_T_cam.translation()
    directions = (R @ np.c_[ideal_xy, np.ones(len(ideal_xy))].T).T
    if np.any(np.abs(directions[:, 2]) < 1e-9):
        return None
    s = (plane_z_m - origin[2]) / directions[:, 2]
    if np.any(s <= 0):
        return None
    return origin + s[:, None] * directions


def yaw_from_corners(site_corners: np.ndarray) -> float:
    """The yaw of a marker from its four corners in the site frame (4x3, OpenCV's
    corner order): its x axis (corner 0 -> 1, and 3 -> 2) from east,
    counter-clockwise, radians."""
    x_axis = (site_corners[1] - site_corners[0]) + (site_corners[2] - site_corners[3])
    return float(np.arctan2(x_axis[1], x_axis[0]))


def _circular_mean(angles: Sequence[float]) -> float:
    return float(np.arctan2(np.mean(np.sin(angles)), np.mean(np.cos(angles))))


_YAW_SAMPLES = 30


def initial_cameras(problem: Problem, given: Mapping[int, np.ndarray] | None,
                    ground_plane_z_m: float = 0.0, known_markers: Mapping[int, gtsam.Pose3] | None = None,
                    ) -> tuple[dict[int, gtsam.Pose3], dict[int, float]]:
    """A site_T_cam guess for every camera frame, and a yaw guess per feature marker seen.
    `known_markers` (feature marker index -> site_T_marker, e.g. the previous
    chunk's solution) place those markers' corners instead of the survey and yaws.

    The caller's poses are kept. Other frames: a homography from the centres of
    >= 4 feature markers (or, when no frame has four, from one marker's corners
    with its yaw bootstrapped, `_bootstrap_yaws`); marker yaws from those
    cameras; then a homography from the corners of every marker of known yaw in
    view, repeated while markers first seen beside others gain a yaw; then
    along ground homographies (the plane z = ground_plane_z_m) to frames still
    without a guess; last, the nearest frame's pose.
    """
    site = problem.site
    by_frame: dict[int, list[Observation]] = {}
    for o in problem.observations:
        if not o.is_target:
            by_frame.setdefault(o.frame, []).append(o)
    plane_z = float(np.mean([site.feature_markers[m].site_t_marker[2] for m in problem.features_seen]))
    fixed: dict[int, gtsam.Pose3] = {}
    for frame in problem.camera_frames:
        if given is not None and frame in given:
            fixed[frame] = factors.pose3_from_matrix(given[frame])
    cameras = dict(fixed)
    # Centres only bootstrap the marker yaws: a spread of frames is enough.
    with_four = [f for f, seen in by_frame.items() if len(seen) >= 4 and f not in cameras]
    jobs = []
    for frame in with_four[:: max(1, len(with_four) // _YAW_SAMPLES)]:
        seen = by_frame[frame]
        plane = np.array([site.feature_markers[o.marker_index].site_t_marker[:2] for o in seen])
        jobs.append((frame, plane, np.array([_centre(o.ideal_xy) for o in seen])))
    cameras.update(_homography_cameras(jobs, plane_z))
    yaws = _feature_yaws(problem, by_frame, cameras)
    if not yaws and problem.features_seen:
        yaws = _bootstrap_yaws(problem, by_frame, plane_z)
    local = factors.marker_corners_local(site.marker_size_m)
    known_poses = {m: pose for m, pose in (known_markers or {}).items() if m in problem.features_seen}
    known_yaws = {m: factors.yaw_of(pose) for m, pose in known_poses.items()}
    yaws.update(known_yaws)
    placed: dict[int, frozenset] = {}
    while True:
        corners_xy = {m: np.array([known_poses.get(m, factors.planar_pose(site.feature_markers[m].site_t_marker, yaw))
                                   .transformFrom(c)[:2] for c in local]) for m, yaw in yaws.items()}
        jobs = []
        for frame, seen in by_frame.items():
            known = [o for o in seen if o.marker_index in yaws]
            used = frozenset(o.marker_index for o in known)
            if frame in fixed or not known or placed.get(frame) == used:
                continue
            placed[frame] = used
            jobs.append((frame, np.concatenate([corners_xy[o.marker_index] for o in known]),
                         np.concatenate([o.ideal_xy for o in known])))
        cameras.update(_homography_cameras(jobs, plane_z))
        before = set(yaws)
        yaws.update(_feature_yaws(problem, by_frame, cameras))
        yaws.update(known_yaws)
        if set(yaws) == before:
            break
    _carry_along_homographies(problem, cameras, ground_plane_z_m)
    _fill_from_nearest(problem.camera_frames, cameras, problem.stamps_ns)
    for m in problem.features_seen:
        yaws.setdefault(m, 0.0)
    return cameras, yaws


def _homography_cameras(jobs, plane_z: float) -> dict[int, gtsam.Pose3]:
    """frame -> site_T_cam for each (frame, plane_xy, image_xy) whose homography
    gives a pose; frames with as many points are solved in one batch."""
    by_count: dict[int, list] = {}
    for job in jobs:
        if len(job[1]) >= 4:
            by_count.setdefault(len(job[1]), []).append(job)
    cameras = {}
    for group in by_count.values():
        H, ok = homography_dlt_batch(np.stack([p for _, p, _ in group]), np.stack([i for _, _, i in group]))
        site_T_cam, finite = cameras_from_homographies(H, plane_z)
        for (frame, _, _), good, T in zip(group, ok & finite, site_T_cam):
            if good:
                cameras[frame] = gtsam.Pose3(T)
    return cameras


def _homography_camera(plane_xy: np.ndarray, image_xy: np.ndarray, plane_z: float) -> gtsam.Pose3 | None:
    H = homography_dlt(plane_xy, image_xy)
    return camera_from_homography(H, plane_z) if H is not None else None


def _centre(quad: np.ndarray) -> np.ndarray:
    """Diagonal intersection of a quadrilateral (the projected centre of a square)."""
    p0, p1, p2, p3 = quad
    d02, d13 = p2 - p0, p3 - p1
    denominator = d02[0] * d13[1] - d02[1] * d13[0]
    if abs(denominator) < 1e-15:
        return quad.mean(axis=0)
    s = ((p1[0] - p0[0]) * d13[1] - (p1[1] - p0[1]) * d13[0]) / denominator
    return p0 + s * d02


def _feature_yaws(problem: Problem, by_frame, cameras) -> dict[int, float]:
    """Circular mean of each marker's yaw over up to _YAW_SAMPLES frames with a camera."""
    samples: dict[int, list[float]] = {}
    for frame, seen in by_frame.items():
        if frame not in cameras:
            continue
        for o in seen:
            if len(samples.get(o.marker_index, ())) >= _YAW_SAMPLES:
                continue
            z = problem.site.feature_markers[o.marker_index].site_t_marker[2]
            corners = ray_plane(cameras[frame], o.ideal_xy, z)
            if corners is not None:
                samples.setdefault(o.marker_index, []).append(yaw_from_corners(corners))
    return {m: _circular_mean(v) for m, v in samples.items()}


def _bootstrap_yaws(problem: Problem, by_frame, plane_z: float) -> dict[int, float]:
    """No frame shows four feature markers: take the frame with the most, assume
    the yaw of its first marker, place the camera from that marker's corners and
    turn the guess so the other markers fall where the survey puts them."""
    site = problem.site
    frame, seen = max(by_frame.items(), key=lambda item: len(item[1]))
    anchor = seen[0]
    anchor_marker = site.feature_markers[anchor.marker_index]
    local = factors.marker_corners_local(site.marker_size_m)
    plane = np.array([factors.planar_pose(anchor_marker.site_t_marker, 0.0).transformFrom(c)[:2] for c in local])
    H = homography_dlt(plane, anchor.ideal_xy)
    pose = camera_from_homography(H, plane_z) if H is not None else None
    if pose is None:
        return {}
    turns = []
    for o in seen[1:]:
        marker = site.feature_markers[o.marker_index]
        hit = ray_plane(pose, _centre(o.ideal_xy)[None, :], marker.site_t_marker[2])
        if hit is None:
            continue
        seen_dir = hit[0, :2] - anchor_marker.site_t_marker[:2]
        survey_dir = marker.site_t_marker[:2] - anchor_marker.site_t_marker[:2]
        turns.append(np.arctan2(survey_dir[1], survey_dir[0]) - np.arctan2(seen_dir[1], seen_dir[0]))
    return {anchor.marker_index: _circular_mean(turns) if turns else 0.0}


def _carry_along_homographies(problem: Problem, cameras: dict[int, gtsam.Pose3], plane_z: float) -> None:
    """Frames without a camera guess but with a ground homography to a frame with
    one: resect them from the posed frame's rays on the ground, outwards from the
    posed frames until nothing changes."""
    pending = [p for p in problem.ground if len(p.ideal_a) >= 4]
    changed = True
    while changed and pending:
        changed = False
        for pairs in list(pending):
            a_known, b_known = pairs.frame_a in cameras, pairs.frame_b in cameras
            if a_known and b_known:
                pending.remove(pairs)
                continue
            if not (a_known or b_known):
                continue
            pose = resect_from_pairs(pairs, cameras[pairs.frame_a if a_known else pairs.frame_b], a_known, plane_z)
            pending.remove(pairs)
            if pose is not None:
                cameras[pairs.frame_b if a_known else pairs.frame_a] = pose
                changed = True


def resect_from_pairs(pairs: ground.GroundPairs, site_T_cam_known: gtsam.Pose3, known_is_a: bool,
                       plane_z: float) -> gtsam.Pose3 | None:
    """site_T_cam of the other frame of a ground homography's pairs (frame b when
    `known_is_a`), from the known frame's camera: its rays meet the ground plane
    z = plane_z, and the plane-to-image homography of those points in the other
    frame gives the pose. None when fewer than four rays meet the plane."""
    known, other = (pairs.ideal_a, pairs.ideal_b) if known_is_a else (pairs.ideal_b, pairs.ideal_a)
    hits = [ray_plane(site_T_cam_known, known[j : j + 1], plane_z) for j in range(len(known))]
    ok = [j for j, hit in enumerate(hits) if hit is not None]
    if len(ok) < 4:
        return None
    return _homography_camera(np.array([hits[j][0, :2] for j in ok]), other[ok], plane_z)


def ground_landmark_guesses(pairs: ground.GroundPairs, cameras: Mapping[int, gtsam.Pose3], plane_z: float) -> np.ndarray:
    """A site point (N x 3) for each of a ground homography's N point pairs: where
    frame a's ray meets the plane z = plane_z (frame b's where a's misses, the
    point below camera a where both do); `cameras` holds both frames' site_T_cam."""
    guesses = np.empty((len(pairs.ideal_a), 3))
    for j in range(len(pairs.ideal_a)):
        hit = ray_plane(cameras[pairs.frame_a], pairs.ideal_a[j : j + 1], plane_z)
        if hit is None:
            hit = ray_plane(cameras[pairs.frame_b], pairs.ideal_b[j : j + 1], plane_z)
        if hit is None:
            hit = np.array([[*cameras[pairs.frame_a].translation()[:2], plane_z]])
        guesses[j] = hit[0]
    return guesses


def _fill_from_nearest(frames: Sequence[int], poses: dict, stamps_ns: Mapping[int, int]) -> None:
    known = sorted(poses)
    if not known:
        return
    known_stamps = np.array([stamps_ns[f] for f in known])
    for frame in frames:
        if frame not in poses:
            poses[frame] = poses[known[int(np.argmin(np.abs(known_stamps - stamps_ns[frame])))]]


def initial_values(problem: Problem, given: Mapping[int, np.ndarray] | None, options: SmootherOptions,
                   known_markers: Mapping[int, gtsam.Pose3] | None = None) -> gtsam.Values:
    """A guess for every variable of `build_graph` (given: site_T_cam per frame, e.g. PnP;
    known_markers: feature marker index -> site_T_marker, as initial_cameras takes it)."""
    site, camera = problem.site, problem.camera
    values = gtsam.Values()
    cameras, yaws = initial_cameras(problem, given, options.ground_plane_z_m, known_markers)
    if not cameras and problem.camera_frames:
        # Nothing to anchor a guess to: a camera high above the first marker, looking down.
        centre = site.feature_markers[problem.features_seen[0]].site_t_marker if problem.features_seen else np.zeros(3)
        down = gtsam.Rot3(np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]))
        for frame in problem.camera_frames:
            cameras[frame] = gtsam.Pose3(down, centre + [0.0, 0.0, 30.0])
    for frame in problem.camera_frames:
        values.insert(keys.camera_key(frame), cameras[frame])

    for m in problem.features_seen:
        marker = site.feature_markers[m]
        pose = factors.planar_pose(marker.site_t_marker, yaws[m])
        values.insert(keys.feature_key(m), pose)
        for k, corner in enumerate(factors.marker_corners_local(site.marker_size_m)):
            values.insert(keys.feature_corner_key(m, k), pose.transformFrom(corner))

    for t, frames in problem.target_frames.items():
        target = site.targets[t]
        local = factors.marker_corners_local(target.marker_size_m)
        poses = _initial_target_poses(problem, t, frames, cameras)
        for frame in frames:
            values.insert(keys.target_pose_key(t, frame), poses[frame])
        for frame, twist in _finite_difference_twists(frames, poses, problem.stamps_ns).items():
            values.insert(keys.target_velocity_key(t, frame), twist)
        for o in problem.observations:
            if o.is_target and o.marker_index == t:
                for k, corner in enumerate(local):
                    values.insert(keys.target_corner_key(t, o.frame, k), poses[o.frame].transformFrom(corner))

    for pairs in problem.ground:
        for key, point in zip(pairs.landmark_keys(), ground_landmark_guesses(pairs, cameras, options.ground_plane_z_m)):
            values.insert(key, point)
    for index, bias in gps.initial_biases(problem.camera_fixes, cameras).items():
        values.insert(keys.camera_gps_bias_key(index), bias)

    if options.refine_intrinsics:
        values.insert(keys.calibration_key(), factors.cal3ds2(camera))
    return values


def _initial_target_poses(problem: Problem, t: int, frames: Sequence[int], cameras) -> dict[int, gtsam.Pose3]:
    """Positions and yaws where corner rays meet the marker's plane, positions of
    GPS fixes in frames without a sighting, interpolated in between."""
    target = problem.site.targets[t]
    sightings: dict[int, tuple[np.ndarray, float]] = {}
    seen_by = [o for o in problem.observations if o.is_target and o.marker_index == t]
    if seen_by:
        site_T_cam = np.array([cameras[o.frame].matrix() for o in seen_by])
        corners, hit = _rays_on_plane(site_T_cam, np.array([o.ideal_xy for o in seen_by]), target.marker_height_m)
        # yaw_from_corners of every sighting at once.
        x_axis = (corners[:, 1] - corners[:, 0]) + (corners[:, 2] - corners[:, 3])
        yaw = np.arctan2(x_axis[:, 1], x_axis[:, 0])
        centre = corners.mean(axis=1)
        for o, ok, c, y in zip(seen_by, hit, centre, yaw):
            if ok:
                sightings[o.frame] = (c, float(y))
    positions = {f: p for f, (p, _) in sightings.items()}
    fixes = problem.target_fixes.get(t)
    if fixes is not None:
        for frame, site_t in zip(fixes.frames, fixes.site_t):
            positions.setdefault(int(frame), np.array([site_t[0], site_t[1], target.marker_height_m]))
    if not positions:
        # Every ray missed the plane (a camera guess looking up): start under the camera.
        for frame in frames:
            if frame in cameras:
                below = cameras[frame].translation().copy()
                below[2] = target.marker_height_m
                positions[frame] = below
                break
    placed = sorted(positions)
    placed_stamps = np.array([problem.stamps_ns[f] for f in placed], dtype=float)
    xyz = np.array([positions[f] for f in placed])
    seen = sorted(sightings)
    seen_stamps = np.array([problem.stamps_ns[f] for f in seen], dtype=float)
    yaws = np.unwrap([sightings[f][1] for f in seen]) if seen else np.zeros(0)
    stamps = np.array([problem.stamps_ns[f] for f in frames], dtype=float)
    position = np.stack([np.interp(stamps, placed_stamps, xyz[:, i]) for i in range(3)], axis=1)
    position[:, 2] = target.marker_height_m
    yaw = np.interp(stamps, seen_stamps, yaws) if seen else np.zeros(len(frames))
    return {frame: factors.planar_pose(p, float(y)) for frame, p, y in zip(frames, position, yaw)}


def _rays_on_plane(site_T_cam: np.ndarray, ideal_xy: np.ndarray, plane_z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """`ray_plane` of n cameras (n x 4 x 4 site_T_cam) and their n x k ideal points
    at once: (n x k x 3 points, n flags, False where a ray of that camera misses)."""
    directions = np.einsum("nij,nkj->nki", site_T_cam[:, :3, :3],
                           np.concatenate([ideal_xy, np.ones(ideal_xy.shape[:2] + (1,))], axis=2))
    origin = site_T_cam[:, None, :3, 3]
    parallel = np.abs(directions[..., 2]) < 1e-9
    s = (plane_z_m - origin[..., 2]) / np.where(parallel, 1.0, directions[..., 2])
    hit = ~np.any(parallel | (s <= 0), axis=1)
    return origin + s[..., None] * directions, hit


def _finite_difference_twists(frames: Sequence[int], poses, stamps_ns) -> dict[int, np.ndarray]:
    """Body twist (rad/s, m/s) carrying each pose to the next; the last repeats."""
    twists = {}
    for f0, f1 in zip(frames, frames[1:]):
        dt = (stamps_ns[f1] - stamps_ns[f0]) * 1e-9
        twists[f0] = gtsam.Pose3.Logmap(poses[f0].between(poses[f1])) / dt
    last = frames[-1]
    twists[last] = twists[frames[-2]] if len(frames) > 1 else np.zeros(6)
    return twists
