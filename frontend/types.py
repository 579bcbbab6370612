"""Observation types that cross package boundaries.

Plain frozen dataclasses over numpy arrays (no cv2, no gtsam), so that
`estimation` can read them. Arrays are made read-only on construction.

Pixel convention (OpenCV): origin at the top-left corner of the image, u right,
v down, integer coordinates at pixel centres (pixel (0, 0) covers
[-0.5, 0.5] x [-0.5, 0.5]).
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np


def _frozen_array(value, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    array = np.array(value, dtype=np.float64)
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        raise ValueError(f"{name}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected finite numbers, got {array.tolist()}")
    array.setflags(write=False)
    return array


#: Lens models, by the names ROS's camera_info and Kalibr give them: plumb_bob is
#: OpenCV's radial-tangential model (cv2.projectPoints: k1 k2 p1 p2 [k3 ...]);
#: equidistant is OpenCV's fisheye model (cv2.fisheye: theta_d = theta (1 + k1
#: theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), r = theta_d on the plane z = 1).
DISTORTION_MODELS = ("plumb_bob", "equidistant")


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: K and OpenCV's radial-tangential distortion (plumb_bob)
    or OpenCV's fisheye model (equidistant)."""

    width_px: int
    """Image width in pixels."""
    height_px: int
    """Image height in pixels."""
    camera_matrix: np.ndarray
    """3x3 intrinsics K, pixels: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
    dist_coeffs: np.ndarray = field(default_factory=lambda: np.zeros(5))
    """Distortion in OpenCV order: plumb_bob k1 k2 p1 p2 k3 [k4 k5 k6 ...], at least 5;
    equidistant k1 k2 k3 k4, exactly 4 (cv2.fisheye's D)."""
    rms_px: float | None = None
    """Calibration RMS reprojection error in pixels, when known."""
    readout_time_s: float = 0.0
    """Rolling-shutter readout, seconds: row r (0 at the top) is exposed
    r / height_px x readout_time_s after row 0, whose exposure is the frame's
    time. 0 for a global shutter. (Kalibr's line delay is readout / height.)"""
    distortion_model: str = "plumb_bob"
    """The lens model, one of DISTORTION_MODELS: plumb_bob (OpenCV's default) or
    equidistant (OpenCV's fisheye)."""

    def __post_init__(self):
        object.__setattr__(self, "camera_matrix", _frozen_array(self.camera_matrix, (3, 3), "camera_matrix"))
        if self.distortion_model not in DISTORTION_MODELS:
            raise ValueError(f"distortion_model: expected one of {', '.join(DISTORTION_MODELS)}, "
                             f"got {self.distortion_model!r}")
        dist = np.array(self.dist_coeffs, dtype=np.float64).ravel()
        size = 4 if self.is_fisheye else 5
        if self.is_fisheye and dist.size > 4:
            if np.any(dist[4:]):  # trailing zeros (the default's fifth) say nothing
                raise ValueError(f"distortion_coefficients: expected 4 numbers (k1 k2 k3 k4) for the equidistant "
                                 f"model, got {dist.size}")
            dist = dist[:4]
        if dist.size < size:
            dist = np.concatenate([dist, np.zeros(size - dist.size)])
        object.__setattr__(self, "dist_coeffs", _frozen_array(dist, (None,), "distortion_coefficients"))
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size: expected positive, got {self.width_px}x{self.height_px}")
        if not (math.isfinite(self.readout_time_s) and 0.0 <= self.readout_time_s < 1.0):
            raise ValueError(f"readout_time_s: expected 0 to 1 second, got {self.readout_time_s}")
        K = self.camera_matrix
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0 or K[1, 0] or K[2, 0] or K[2, 1]:
            raise ValueError(f"camera_matrix: expected [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")

    def row_delay_s(self, v_px) -> np.ndarray:
        """Seconds after the frame's time at which image row v_px (pixel centres at
        whole numbers, 0 the top row) was exposed: v / height x readout."""
        return np.asarray(v_px, dtype=np.float64) * (self.readout_time_s / self.height_px)

    @property
    def is_fisheye(self) -> bool:
        """True for the equidistant (OpenCV fisheye) model."""
        return self.distortion_model == "equidistant"

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    def scaled(self, factor: float) -> "CameraModel":
        """The same camera for an image resized by `factor` (pixel centres kept aligned)."""
        K = self.camera_matrix.copy()
        K[0, 0] *= factor
        K[1, 1] *= factor
        K[0, 1] *= factor
        # Pixel centres: u' + 0.5 = factor * (u + 0.5).
        K[0, 2] = factor * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = factor * (K[1, 2] + 0.5) - 0.5
        return CameraModel(round(self.width_px * factor), round(self.height_px * factor), K, self.dist_coeffs, self.rms_px,
                           distortion_model=self.distortion_model)


@dataclass(frozen=True)
class MarkerDetection:
    """One square fiducial marker found in one image."""

    marker_id: int
    """The id decoded from the marker's bits."""
    corners_px: np.ndarray
    """4x2 corners in pixels of the image as given (distorted), OpenCV order: the
    marker's own top-left, top-right, bottom-right, bottom-left."""
    area_ratio: float = float("nan")
    """S_m of the paving paper's Equation 6: marker area / image area."""

    def __post_init__(self):
        object.__setattr__(self, "corners_px", _frozen_array(self.corners_px, (4, 2), "corners_px"))
        object.__setattr__(self, "marker_id", int(self.marker_id))

    @property
    def centre_px(self) -> np.ndarray:
        """The intersection of the diagonals: the projection of the square's centre
        under any homography (the mean of the corners is not, under perspective)."""
        return diagonal_intersection(self.corners_px)

    @property
    def perimeter_px(self) -> float:
        return float(np.sum(np.linalg.norm(self.corners_px - np.roll(self.corners_px, -1, axis=0), axis=1)))

    @property
    def area_px(self) -> float:
        """Shoelace area of the corner quadrilateral, square pixels."""
        x, y = self.corners_px[:, 0], self.corners_px[:, 1]
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def diagonal_intersection(corners: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals 0-2 and 1-3 of a quadrilateral (4x2)."""
    c = np.asarray(corners, dtype=np.float64)
    h = lambda p: np.array([p[0], p[1], 1.0])  # noqa: E731
    point = np.cross(np.cross(h(c[0]), h(c[2])), np.cross(h(c[1]), h(c[3])))
    if abs(point[2]) < 1e-12:
        return c.mean(axis=0)
    return point[:2] / point[2]


@dataclass(frozen=True)
class FrameDetections:
    """All markers found in one video frame or image."""

    frame: int
    """0-based index in the video (or in the list of images)."""
    stamp_ns: int
    """Frame time, nanoseconds from the first frame (or absolute, if the input has it)."""
    markers: tuple[MarkerDetection, ...] = ()
    """Accepted detections, at most one per id."""
    rejected_ids: tuple[int, ...] = ()
    """Ids decoded but not in the site (or seen twice in the frame): misreads, distractors."""

    def by_id(self) -> dict[int, MarkerDetection]:
        return {m.marker_id: m for m in self.markers}

    @property
    def t_s(self) -> float:
        return self.stamp_ns * 1e-9


@dataclass(frozen=True)
class FeatureMarker:
    """A fixed marker lying flat on the ground at a surveyed position."""

    marker_id: int
    site_t_marker: np.ndarray
    """Surveyed centre in the site frame (ENU), metres."""
    sigma_m: float = 0.05
    """Survey 1-sigma per axis, metres."""

    def __post_init__(self):
        object.__setattr__(self, "site_t_marker", _frozen_array(self.site_t_marker, (3,), "position"))
        if not self.sigma_m > 0:
            raise ValueError(f"sigma: expected > 0 metres, got {self.sigma_m}")


TARGET_KINDS = ("roller", "paver", "vehicle", "other")


@dataclass(frozen=True)
class Target:
    """A marker lying flat on top of moving equipment."""

    name: str
    marker_id: int
    marker_height_m: float
    """Height of the marker plane above the ground, metres."""
    marker_size_m: float
    """Outer edge of the black border, metres."""
    kind: str = "other"
    """roller, paver, vehicle or other: sets the motion limits."""
    working_width_m: float | None = None
    """Drum or screed width, metres, for pass-count maps."""
    gps_antenna_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The GNSS rover's antenna in the marker's frame (x right, y to the marker's top, z up
    out of it), metres: where a `--gps` log's fixes are; zero at the marker centre."""

    def __post_init__(self):
        object.__setattr__(self, "gps_antenna_m", tuple(float(v) for v in self.gps_antenna_m))
        if len(self.gps_antenna_m) != 3 or not all(math.isfinite(v) for v in self.gps_antenna_m):
            raise ValueError(f"gps_antenna: expected 3 finite metres (x, y, z), got {self.gps_antenna_m}")
        if self.kind not in TARGET_KINDS:
            raise ValueError(f"kind: expected one of {', '.join(TARGET_KINDS)}, got {self.kind!r}")
        if self.marker_height_m < 0:
            raise ValueError(f"marker_height: expected >= 0 metres, got {self.marker_height_m}")
        if not self.marker_size_m > 0:
            raise ValueError(f"marker_size: expected > 0 metres, got {self.marker_size_m}")


@dataclass(frozen=True)
class Site:
    """A monitored site: its marker dictionary, fixed markers and targets, in local ENU."""

    dictionary: str
    """cv2.aruco predefined dictionary name, or a path to a dictionary file."""
    marker_size_m: float
    """Outer edge of the feature markers' black border, metres."""
    feature_markers: tuple[FeatureMarker, ...]
    targets: tuple[Target, ...]
    origin_lla: tuple[float, float, float] | None = None
    """Geodetic origin (lat deg, lon deg, alt m) of the ENU frame, when the site was given in WGS84."""

    def feature_by_id(self) -> dict[int, FeatureMarker]:
        return {m.marker_id: m for m in self.feature_markers}

    def known_ids(self) -> frozenset[int]:
        return frozenset(m.marker_id for m in self.feature_markers) | frozenset(t.marker_id for t in self.targets)

    def marker_size_for(self, marker_id: int) -> float:
        for target in self.targets:
            if target.marker_id == marker_id:
                return target.marker_size_m
        return self.marker_size_m


@dataclass(frozen=True)
class Vehicle:
    """The car of a parking scenario. Vehicle frame: origin at the rear-axle
    midpoint on the ground, x forward, y left, z up; metres."""

    dictionary: str
    marker_id: int
    marker_size_m: float
    marker_height_m: float
    """Roof marker height above the ground."""
    length_m: float
    width_m: float
    rear_overhang_m: float
    """Rear bumper to rear axle."""
    marker_offset_m: tuple[float, float]
    """Marker centre from the vehicle origin, vehicle frame (x forward, y left)."""
    marker_yaw_deg: float = 0.0
    """Marker x axis (corner 0 to 1) from the vehicle's forward axis, counter-clockwise from above."""


@dataclass(frozen=True)
class HomographyObservation:
    """The ground plane seen in two frames: the homography that carries frame a's
    pixels of the ground to frame b's, and a well-spread subset of its inlier
    point pairs (skygraph.frontend.homography.ground_homography makes these).

    Pixel conventions, both full resolution: `b_H_a` maps UNDISTORTED pixels
    (the ideal pinhole camera with the same K; raw pixels when `undistorted` is
    False, no camera model having been given); the point pairs are DISTORTED
    pixels of the images as given, where the features were found (what a
    projection through the lens model predicts)."""

    frame_a: int
    frame_b: int
    b_H_a: np.ndarray
    """3x3, normalised to H[2, 2] = 1: x_b ~ H x_a in homogeneous pixels."""
    inliers_a_px: np.ndarray
    """Nx2 distorted pixels in frame a of the subset of inlier pairs."""
    inliers_b_px: np.ndarray
    """Nx2 distorted pixels in frame b of the same pairs, row for row."""
    inlier_ratio: float
    """RANSAC inliers / tentative matches (after the ratio test), 0..1."""
    inlier_count: int = 0
    """Every RANSAC inlier (the point pairs are a capped subset of them)."""
    match_count: int = 0
    """Tentative matches (SIFT after the ratio test, or KLT tracks after the
    forward-backward check)."""
    transfer_rms_px: float = float("nan")
    """RMS distance in frame b between the subset's points and their H transfers,
    in the pixels H lives in."""
    undistorted: bool = True
    """H maps undistorted pixels (True) or raw pixels of the images (False)."""
    method: str = "sift"
    """sift or klt."""

    def __post_init__(self):
        object.__setattr__(self, "b_H_a", _frozen_array(self.b_H_a, (3, 3), "b_H_a"))
        a = _frozen_array(np.reshape(self.inliers_a_px, (-1, 2)), (None, 2), "inliers_a_px")
        b = _frozen_array(np.reshape(self.inliers_b_px, (-1, 2)), (None, 2), "inliers_b_px")
        if len(a) != len(b):
            raise ValueError(f"inliers: expected as many points in b as in a, got {len(b)} and {len(a)}")
        object.__setattr__(self, "inliers_a_px", a)
        object.__setattr__(self, "inliers_b_px", b)
        object.__setattr__(self, "frame_a", int(self.frame_a))
        object.__setattr__(self, "frame_b", int(self.frame_b))
        if self.frame_a == self.frame_b:
            raise ValueError(f"frames: expected two different frames, got {self.frame_a} twice")
        if not 0.0 <= self.inlier_ratio <= 1.0:
            raise ValueError(f"inlier_ratio: expected 0..1, got {self.inlier_ratio}")

    @property
    def pairs(self) -> int:
        return len(self.inliers_a_px)


@dataclass(frozen=True)
class SpotObservation:
    """The visible inner corners of one parking spot in one image.

    A spot's inner corners are where the inner edges of its painted lines meet
    (at the open entrance, where each separator's inner edge ends), numbered as
    a driver entering the spot sees them: 0 entrance-left, 1 entrance-right,
    2 back-right, 3 back-left (the simulator's truth uses the same order).
    `spot_id` is the tool's own tracking id, stable across frames."""

    spot_id: int
    corner_index: tuple[int, ...]
    """Which of the spot's corners 0..3 were seen (occluded or worn corners are absent)."""
    corners_px: np.ndarray
    """Kx2 pixels of the image as given (distorted), in the order of corner_index."""
    sigma_px: float = 0.5
    """1-sigma of each corner coordinate, pixels."""

    def __post_init__(self):
        k = len(self.corner_index)
        if not 1 <= k <= 4 or len(set(self.corner_index)) != k or not set(self.corner_index) <= {0, 1, 2, 3}:
            raise ValueError(f"corner_index: expected distinct corners 0..3, got {self.corner_index}")
        object.__setattr__(self, "corner_index", tuple(int(i) for i in self.corner_index))
        object.__setattr__(self, "corners_px", _frozen_array(self.corners_px, (k, 2), "corners_px"))


@dataclass(frozen=True)
class FrameSpots:
    """Parking spots found in one video frame."""

    frame: int
    stamp_ns: int
    spots: tuple[SpotObservation, ...] = ()
