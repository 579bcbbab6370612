"""What the planar renderer draws: a camera, textured planes, and rigs that move them.

Every surface is a rectangle in its own plane frame (x along the texture's
columns, y up its rows, z the normal, origin at the rectangle's centre), posed
in the site by `site_T_plane`. Textures are premultiplied BGRA (colour times
coverage, alpha = coverage), so edges and cut-outs composite exactly.

Marker convention (pinned by tests/test_render.py): the marker frame has x to
the marker image's right and y to its top, z out of the printed face; corner
0..3 in OpenCV's order (top-left, top-right, bottom-right, bottom-left of
`cv2.aruco.generateImageMarker`'s image) lies at (-s/2, +s/2), (+s/2, +s/2),
(+s/2, -s/2), (-s/2, -s/2). A marker lying flat with yaw 0 has x east and y
north, so seen from above it looks upright in an image whose top points north.

No frontend or pipeline types here (datasets imports neither, only the leaf
skygraph.common); the pixel-centre convention is OpenCV's, the same as
skygraph.frontend.types.CameraModel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Callable, Protocol

import cv2
import numpy as np

from skygraph.common import frozen_array


# ---------------------------------------------------------------------------
# poses


def pose(site_R_body: np.ndarray, site_t_body) -> np.ndarray:
    """4x4 site_T_body from a rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = site_R_body
    T[:3, 3] = site_t_body
    return T


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def flat_pose(x_m: float, y_m: float, z_m: float, yaw_rad: float) -> np.ndarray:
    """site_T_plane of a plane lying face up, its x axis `yaw_rad` counter-clockwise from east."""
    return pose(rot_z(yaw_rad), (x_m, y_m, z_m))


def flat_poses(x_m, y_m, z_m, yaw_rad) -> np.ndarray:
    """(n, 4, 4) flat_pose of each of n positions and headings (arrays, or scalars broadcast)."""
    x, y, z, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64).ravel() for v in (x_m, y_m, z_m, yaw_rad)))
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.zeros((len(yaw), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = x, y, z
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 (or a stack of them)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


#: site_R_cam of a camera looking straight down with the image top to the north:
#: camera x (right) east, camera y (down the image) south, optical axis down.
NADIR_R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])


# ---------------------------------------------------------------------------
# camera


#: Lens models (as CameraModel names them): OpenCV's radial-tangential (plumb_bob) and fisheye (equidistant).
LENS_MODELS = ("plumb_bob", "equidistant")


@dataclass(frozen=True)
class PinholeCamera:
    """A central camera with one of OpenCV's distortion models (the true one, in the
    simulator): radial-tangential (cv2.projectPoints) or fisheye (cv2.fisheye)."""

    width_px: int
    height_px: int
    camera_matrix: np.ndarray
    """3x3 K in pixels; integer coordinates at pixel centres (OpenCV)."""
    dist_coeffs: np.ndarray
    """OpenCV order k1 k2 p1 p2 k3 [k4 k5 k6 ...]; equidistant: k1 k2 k3 k4."""
    readout_time_s: float = 0.0
    """Rolling-shutter readout, seconds: row r (pixel centres at v = r) is exposed
    r / height_px x readout_time_s after row 0, whose exposure is the frame's time.
    0 for a global shutter (CameraModel's readout_time_s)."""
    distortion_model: str = "plumb_bob"
    """plumb_bob (OpenCV's radial-tangential) or equidistant (OpenCV's fisheye: the
    ray at angle theta from the axis lands at radius theta (1 + k1 theta^2 + ... +
    k4 theta^8) on the plane z = 1)."""

    def __post_init__(self):
        object.__setattr__(self, "camera_matrix", frozen_array(self.camera_matrix, (3, 3), "camera_matrix"))
        object.__setattr__(self, "dist_coeffs", frozen_array(np.ravel(self.dist_coeffs), (None,), "dist_coeffs"))
        if self.distortion_model not in LENS_MODELS:
            raise ValueError(f"distortion_model: expected one of {', '.join(LENS_MODELS)}, got {self.distortion_model!r}")
        if self.is_fisheye and self.dist_coeffs.size != 4:
            raise ValueError(f"dist_coeffs: expected 4 (k1 k2 k3 k4) for the equidistant model, got {self.dist_coeffs.size}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size: expected positive, got {self.width_px}x{self.height_px}")
        if not (math.isfinite(self.readout_time_s) and 0.0 <= self.readout_time_s < 1.0):
            raise ValueError(f"readout_time_s: expected 0 to 1 second, got {self.readout_time_s}")

    @property
    def is_fisheye(self) -> bool:
        return self.distortion_model == "equidistant"

    @property
    def focal_px(self) -> float:
        return float(max(self.camera_matrix[0, 0], self.camera_matrix[1, 1]))

    def row_delay_s(self, v_px) -> np.ndarray:
        """Seconds after the frame's time at which image row v_px (distorted pixels,
        0 the top row's centres) is exposed: v / height x readout."""
        return np.asarray(v_px, dtype=np.float64) * (self.readout_time_s / self.height_px)

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same optics on a sensor resampled by `factor`: u' + 0.5 = factor (u + 0.5).
        Distortion acts on normalised coordinates, so it is unchanged."""
        K = self.camera_matrix.copy()
        K[0, 0] *= factor
        K[1, 1] *= factor
        K[0, 1] *= factor
        K[0, 2] = factor * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = factor * (K[1, 2] + 0.5) - 0.5
        return PinholeCamera(round(self.width_px * factor), round(self.height_px * factor), K, self.dist_coeffs,
                             self.readout_time_s, self.distortion_model)

    def project(self, site_points: np.ndarray, cam_T_site: np.ndarray) -> np.ndarray:
        """Nx2 distorted pixels of Nx3 site points (cv2.projectPoints, the reference)."""
        points = np.asarray(site_points, dtype=np.float64).reshape(-1, 3)
        rvec, _ = cv2.Rodrigues(np.asarray(cam_T_site[:3, :3], dtype=np.float64))
        tvec = np.asarray(cam_T_site[:3, 3], dtype=np.float64)
        if self.is_fisheye:
            uv, _ = cv2.fisheye.projectPoints(np.ascontiguousarray(points.reshape(-1, 1, 3)), rvec,
                                              np.ascontiguousarray(tvec.reshape(3, 1)), self.camera_matrix,
                                              self.dist_coeffs.reshape(4, 1))
        else:
            uv, _ = cv2.projectPoints(points, rvec, tvec, self.camera_matrix, self.dist_coeffs)
        return uv.reshape(-1, 2)

    def depth(self, site_points: np.ndarray, cam_T_site: np.ndarray) -> np.ndarray:
        """Camera-frame z (metres along the optical axis) of Nx3 site points."""
        points = np.asarray(site_points, dtype=np.float64).reshape(-1, 3)
        return points @ cam_T_site[2, :3] + cam_T_site[2, 3]


#: The simulated fisheye's k1 k2 k3 k4 (cv2.fisheye's D), of the order of OpenCV's
#: and Kalibr's sample calibrations of wide lenses; theta_d rises monotonically
#: well beyond the image's corners.
FISHEYE_DIST = (-0.0132, 0.0211, -0.0118, 0.0021)
#: The simulated fisheye's horizontal field of view, degrees (~115 across the diagonal).
FISHEYE_HFOV_DEG = 100.0

#: Lenses the simulator has: its scenario's own (a pinhole with OpenCV's radial-tangential
#: distortion) or a fisheye (`fisheye_4k_camera`).
LENSES = ("pinhole", "fisheye")


def fisheye_4k_camera() -> PinholeCamera:
    """A wide DJI-like fisheye, 3840x2160: 100 deg across the width (about 115 across
    the diagonal), OpenCV's equidistant model with FISHEYE_DIST, principal point a
    few pixels off centre."""
    width, height = 3840, 2160
    k1, k2, k3, k4 = FISHEYE_DIST
    theta = math.radians(FISHEYE_HFOV_DEG / 2)
    t2 = theta * theta
    focal = (width / 2) / (theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))))
    K = np.array([[focal, 0.0, (width - 1) / 2 + 5.2], [0.0, focal, (height - 1) / 2 - 3.7], [0.0, 0.0, 1.0]])
    return PinholeCamera(width, height, K, np.array(FISHEYE_DIST), distortion_model="equidistant")


@dataclass(frozen=True)
class CalibrationError:
    """How a reported calibration differs from the true camera (the simulator's
    'slightly wrong camera.yaml'). All zero: the truth is reported."""

    focal_rel: float = 0.0
    """Relative error of fx and fy (0.005 reports a focal length 0.5 % too long)."""
    cx_px: float = 0.0
    """Principal point error, pixels of the written image."""
    cy_px: float = 0.0
    dist_delta: tuple[float, ...] = ()
    """Added to the distortion coefficients in OpenCV order (k1, k2, p1, p2, k3)."""

    def __post_init__(self):
        if not -0.2 < self.focal_rel < 0.2:
            raise ValueError(f"focal error: expected a relative error within +-20 %, got {self.focal_rel}")
        if len(self.dist_delta) > 5:
            raise ValueError(f"distortion error: expected at most 5 coefficients (k1 k2 p1 p2 k3), got {len(self.dist_delta)}")

    @property
    def is_zero(self) -> bool:
        return self.focal_rel == 0 and self.cx_px == 0 and self.cy_px == 0 and not any(self.dist_delta)

    def apply(self, camera: PinholeCamera) -> PinholeCamera:
        K = camera.camera_matrix.copy()
        K[0, 0] *= 1 + self.focal_rel
        K[1, 1] *= 1 + self.focal_rel
        K[0, 2] += self.cx_px
        K[1, 2] += self.cy_px
        dist = np.array(camera.dist_coeffs, dtype=np.float64)
        size = 4 if camera.is_fisheye else 5  # a fisheye's k1 k2 k3 k4
        if len(self.dist_delta) > size:
            raise ValueError(f"distortion error: expected at most {size} coefficients, got {len(self.dist_delta)}")
        if dist.size < size:
            dist = np.concatenate([dist, np.zeros(size - dist.size)])
        dist[: len(self.dist_delta)] += self.dist_delta
        return PinholeCamera(camera.width_px, camera.height_px, K, dist, camera.readout_time_s, camera.distortion_model)


def marker_area_ratio(camera: PinholeCamera, cam_T_site: np.ndarray, corners_site: np.ndarray) -> float:
    """S_m of the paving paper (Eq. 6): the marker's image area over the image area,
    from its projected corners; NaN unless all four corners are in the image, in front."""
    corners_site = np.asarray(corners_site, dtype=np.float64).reshape(4, 3)
    if np.any(camera.depth(corners_site, cam_T_site) <= 0):
        return float("nan")
    uv = camera.project(corners_site, cam_T_site)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width_px - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= camera.height_px - 0.5)
    if not inside.all():
        return float("nan")
    x, y = uv[:, 0], uv[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return float(area / (camera.width_px * camera.height_px))


# ---------------------------------------------------------------------------
# textures


class Texture(Protocol):
    """A premultiplied BGRA image of a surface at a requested resolution."""

    def image_for(self, texels_across: float) -> np.ndarray:
        """An HxWx4 (uint8 or float32, 0..255) image with about `texels_across`
        columns or more where the texture has them; fewer means pre-filtered."""
        ...


def premultiplied(bgr: np.ndarray, alpha: np.ndarray | None = None) -> np.ndarray:
    """BGRA float32 with colour already multiplied by coverage (alpha 0..1 or 0..255 as uint8)."""
    bgr = np.asarray(bgr, dtype=np.float32)
    if alpha is None:
        a = np.ones(bgr.shape[:2], dtype=np.float32)
    else:
        a = np.asarray(alpha, dtype=np.float32)
        if np.asarray(alpha).dtype == np.uint8:
            a = a / 255.0
    return np.dstack([bgr * a[..., None], a * 255.0]).astype(np.float32)


@dataclass(frozen=True, eq=False)
class ImageTexture:
    """A texture from one image, pre-filtered by halving (box filter) for distant views."""

    image: np.ndarray
    """HxWx4 premultiplied BGRA, uint8 or float32."""
    _levels: list = field(default_factory=list, init=False, repr=False)

    def __post_init__(self):
        if self.image.ndim != 3 or self.image.shape[2] != 4:
            raise ValueError(f"texture: expected HxWx4 premultiplied BGRA, got shape {self.image.shape}")
        self._levels.append(self.image)

    def image_for(self, texels_across: float) -> np.ndarray:
        # The coarsest level that still has the texels asked for: finer would alias.
        level = self._levels[0]
        index = 0
        while level.shape[1] >= 2 * max(texels_across, 1.0) and min(level.shape[:2]) >= 4:
            index += 1
            if index >= len(self._levels):
                h, w = level.shape[:2]
                self._levels.append(cv2.resize(level, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA))
            level = self._levels[index]
        return level


@dataclass(frozen=True, eq=False)
class UniformTexture:
    """One colour, made at whatever resolution keeps its edges sharp."""

    bgr: tuple[float, float, float]
    aspect: float = 1.0
    """Height over width of the surface, so texels stay square."""

    def image_for(self, texels_across: float) -> np.ndarray:
        # As many texels as asked (one per sub-sample keeps edges exact); capped:
        # past a few thousand only the edges of a huge plane would gain, by little.
        return _uniform(tuple(float(c) for c in self.bgr), int(min(2048, max(2, math.ceil(texels_across)))), self.aspect)


@lru_cache(maxsize=64)
def _uniform(bgr: tuple[float, float, float], width: int, aspect: float) -> np.ndarray:
    height = max(1, round(width * aspect))
    image = np.empty((height, width, 4), dtype=np.float32)
    image[..., :3] = bgr
    image[..., 3] = 255.0
    image.setflags(write=False)
    return image


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """A cv2.aruco predefined dictionary by name (DICT_6X6_250, DICT_APRILTAG_36h11, ...)."""
    value = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(value, int):
        raise ValueError(f"unknown marker dictionary {name!r} (expected a cv2.aruco DICT_* name)")
    return cv2.aruco.getPredefinedDictionary(value)


@dataclass(frozen=True, eq=False)
class MarkerTexture:
    """A printed fiducial marker with a white quiet zone, made by cv2.aruco at a
    whole number of texels per cell (so every cell edge falls on a texel edge)."""

    dictionary: str
    marker_id: int
    quiet_zone_cells: int = 1
    """White margin around the black border, in marker cells."""
    ink: float = 22.0
    """Black print, 8-bit DN under the scene's light."""
    paper: float = 232.0
    """White print."""

    def __post_init__(self):
        dictionary = aruco_dictionary(self.dictionary)
        if not 0 <= self.marker_id < len(dictionary.bytesList):
            raise ValueError(f"marker id: expected 0..{len(dictionary.bytesList) - 1} in {self.dictionary}, got {self.marker_id}")
        if self.quiet_zone_cells < 0:
            raise ValueError(f"quiet zone: expected >= 0 cells, got {self.quiet_zone_cells}")

    @property
    def cells_across(self) -> int:
        """Cells across the whole printed board: bits, black border, quiet zone."""
        return aruco_dictionary(self.dictionary).markerSize + 2 + 2 * self.quiet_zone_cells

    def image_for(self, texels_across: float) -> np.ndarray:
        per_cell = int(min(256, max(1, math.ceil(texels_across / self.cells_across))))
        return _marker_image(self.dictionary, self.marker_id, self.quiet_zone_cells, per_cell, self.ink, self.paper)


@lru_cache(maxsize=512)
def _marker_image(dictionary: str, marker_id: int, quiet: int, per_cell: int, ink: float, paper: float) -> np.ndarray:
    d = aruco_dictionary(dictionary)
    side = (d.markerSize + 2) * per_cell
    marker = cv2.aruco.generateImageMarker(d, marker_id, side, borderBits=1)
    pad = quiet * per_cell
    board = np.full((side + 2 * pad, side + 2 * pad), 255, dtype=np.uint8)
    board[pad:pad + side, pad:pad + side] = marker
    grey = ink + (paper - ink) * (board.astype(np.float32) / 255.0)
    image = premultiplied(np.dstack([grey] * 3))
    image.setflags(write=False)
    return image


def polygon_texture(polygon_m: np.ndarray, width_m: float, height_m: float, bgr, texel_m: float = 0.002) -> ImageTexture:
    """A cut-out: `bgr` inside the polygon (Nx2, plane coordinates), clear outside,
    with anti-aliased edges drawn at `texel_m`."""
    cols, rows = max(2, round(width_m / texel_m)), max(2, round(height_m / texel_m))
    polygon = np.asarray(polygon_m, dtype=np.float64).reshape(-1, 2)
    shift = 4  # fillPoly's sub-texel bits
    col = (polygon[:, 0] / width_m + 0.5) * cols - 0.5
    row = (0.5 - polygon[:, 1] / height_m) * rows - 0.5
    pts = np.round(np.column_stack([col, row]) * (1 << shift)).astype(np.int32)
    alpha = np.zeros((rows, cols), dtype=np.uint8)
    cv2.fillPoly(alpha, [pts], 255, lineType=cv2.LINE_AA, shift=shift)
    colour = np.empty((rows, cols, 3), dtype=np.float32)
    colour[:] = bgr
    return ImageTexture(premultiplied(colour, alpha))


def fractal_noise(shape: tuple[int, int], rng: np.random.Generator, scales_px=(4, 16, 64, 256), weights=(0.5, 0.3, 0.15, 0.05)) -> np.ndarray:
    """Zero-mean, unit-ish variance float32 noise with structure at several scales
    (asphalt grain, patches): random grids blown up by cubic interpolation."""
    h, w = shape
    total = np.zeros((h, w), dtype=np.float32)
    for scale, weight in zip(scales_px, weights):
        small = rng.standard_normal((max(2, h // scale + 2), max(2, w // scale + 2))).astype(np.float32)
        big = cv2.resize(small, ((small.shape[1]) * scale, (small.shape[0]) * scale), interpolation=cv2.INTER_CUBIC)
        total += weight * big[:h, :w]
    return total / np.sqrt(np.sum(np.square(weights)))


# ---------------------------------------------------------------------------
# surfaces


@dataclass(frozen=True, eq=False)
class Surface:
    """A textured rectangle. Plane frame: x along the texture's columns, y up its
    rows, z the normal (the side it faces), origin at the centre."""

    name: str
    site_T_plane: np.ndarray
    """4x4; for a surface of a rig, body_T_plane (posed by the rig)."""
    width_m: float
    height_m: float
    texture: Texture
    layer: int = 0
    """Painter's order first: 0 ground, 1 things on the ground, higher above them."""
    supersample: int | None = None
    """Samples per pixel per axis; None: the renderer's default."""
    two_sided: bool = True
    """False: not drawn when seen from behind (box sides)."""

    def __post_init__(self):
        object.__setattr__(self, "site_T_plane", frozen_array(self.site_T_plane, (4, 4), f"{self.name}.site_T_plane"))
        if not (self.width_m > 0 and self.height_m > 0):
            raise ValueError(f"{self.name}: expected a positive size, got {self.width_m} x {self.height_m} m")

    def corners_plane(self) -> np.ndarray:
        """4x2 rectangle corners in the plane frame: texture top-left, top-right, bottom-right, bottom-left."""
        w, h = self.width_m / 2, self.height_m / 2
        return np.array([[-w, h], [w, h], [w, -h], [-w, -h]])

    def corners_site(self) -> np.ndarray:
        c = self.corners_plane()
        return (self.site_T_plane @ np.column_stack([c, np.zeros(4), np.ones(4)]).T).T[:, :3]

    def posed(self, site_T_body: np.ndarray) -> "Surface":
        return replace(self, site_T_plane=np.asarray(site_T_body) @ self.site_T_plane)


def marker_corners(size_m: float) -> np.ndarray:
    """4x3 corners of a marker in its own frame, OpenCV's order (see the module docstring)."""
    s = size_m / 2
    return np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])


def marker_corners_site(site_T_marker: np.ndarray, size_m: float) -> np.ndarray:
    c = marker_corners(size_m)
    return c @ np.asarray(site_T_marker)[:3, :3].T + np.asarray(site_T_marker)[:3, 3]


def marker_surface(name: str, dictionary: str, marker_id: int, size_m: float, site_T_marker: np.ndarray,
                   layer: int = 1, quiet_zone_cells: int = 1, ink: float = 22.0, paper: float = 232.0) -> Surface:
    """A printed marker board: `size_m` is the outer edge of the black border; the
    white quiet zone around it makes the board larger."""
    texture = MarkerTexture(dictionary, marker_id, quiet_zone_cells, ink, paper)
    board_m = size_m * texture.cells_across / (texture.cells_across - 2 * quiet_zone_cells)
    return Surface(name, site_T_marker, board_m, board_m, texture, layer=layer)


def box_surfaces(name: str, length_m: float, width_m: float, height_m: float, top_bgr, side_bgr,
                 centre_xy_m=(0.0, 0.0), layer: int = 2) -> tuple[Surface, ...]:
    """A box standing on the ground, in its body frame (x along `length_m`): the top
    and four outward-facing sides, culled when seen from behind. Draw the top one
    layer above the sides so it covers them from above."""
    cx, cy = centre_xy_m
    top = Surface(f"{name}.top", pose(np.eye(3), (cx, cy, height_m)), length_m, width_m,
                  UniformTexture(tuple(top_bgr), width_m / length_m), layer=layer + 1)
    sides = []
    # (outward normal direction in the body frame, half extent along it, side length)
    for k, (yaw, half, side_len) in enumerate(((0.0, length_m / 2, width_m), (math.pi / 2, width_m / 2, length_m),
                                               (math.pi, length_m / 2, width_m), (-math.pi / 2, width_m / 2, length_m))):
        normal = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        along = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        R = np.column_stack([along, [0.0, 0.0, 1.0], normal])
        centre = np.array([cx, cy, height_m / 2]) + half * normal
        sides.append(Surface(f"{name}.side{k}", pose(R, centre), side_len, height_m,
                             UniformTexture(tuple(side_bgr), height_m / side_len), layer=layer, two_sided=False))
    return (top, *sides)


@dataclass(frozen=True, eq=False)
class Rig:
    """Surfaces fixed to one moving body (a roller, a car)."""

    name: str
    body_surfaces: tuple[Surface, ...]
    """Posed in the body frame (their site_T_plane is body_T_plane)."""
    site_T_body: Callable[[float], np.ndarray]
    """Time in seconds -> 4x4 pose of the body in the site."""
    site_T_bodies: Callable[[np.ndarray], np.ndarray] | None = None
    """The same at n instants at once, (n,) seconds -> (n, 4, 4); optional, a speed-up
    for a rolling shutter (one pose per image row). None: site_T_body at each."""


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything the camera can see: fixed surfaces and moving rigs."""

    static: tuple[Surface, ...]
    rigs: tuple[Rig, ...] = ()
    background_bgr: tuple[float, float, float] = (96.0, 104.0, 100.0)
    """Seen where no surface is (beyond the modelled ground)."""

    def surfaces_at(self, t_s: float) -> tuple[Surface, ...]:
        moving = [s.posed(rig.site_T_body(t_s)) for rig in self.rigs for s in rig.body_surfaces]
        return (*self.static, *moving)

    def surfaces_over(self, t_s: np.ndarray) -> tuple[tuple[Surface, np.ndarray], ...]:
        """What surfaces_at gives at each of n instants, without making n scenes (a
        rolling shutter's rows), in surfaces_at's order: each surface with its
        site_T_plane, 4x4 for a fixed one (its own), (n, 4, 4) for one on a rig (the
        surface as the rig holds it, posed at each instant)."""
        t_s = np.asarray(t_s, dtype=np.float64).ravel()
        out = [(s, s.site_T_plane) for s in self.static]
        for rig in self.rigs:
            if rig.site_T_bodies is not None:
                site_T_body = np.asarray(rig.site_T_bodies(t_s), dtype=np.float64).reshape(-1, 4, 4)
            else:
                site_T_body = np.array([rig.site_T_body(float(t)) for t in t_s]).reshape(-1, 4, 4)
            out += [(s, site_T_body @ s.site_T_plane) for s in rig.body_surfaces]
        return tuple(out)
