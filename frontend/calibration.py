"""Camera calibration from chessboard or ChArUco views.

Three pure stages: `detect_pattern` (one image to one `PatternDetection`),
`select_views` (a bounded, diverse subset of many detections, for video) and
`calibrate` (detections to a `CalibrationResult` holding a `CameraModel`).
Board coordinates are metres in the board plane (z = 0); pixels follow OpenCV
(see skygraph.frontend.types).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Union

import cv2
import numpy as np

from skygraph.frontend.dictionaries import load_dictionary
from skygraph.frontend.types import CameraModel

#: OpenCV's own calibration test (modules/python/test/test_calibration.py)
#: refines chessboard corners with these settings; keeping them makes our
#: result reproduce its pinned values.
CHESSBOARD_SUBPIX_WINDOW = (5, 5)
CHESSBOARD_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)

#: A ChArUco view with fewer corners constrains the camera too little to be
#: worth its six pose unknowns (and a homography needs at least four).
MIN_CHARUCO_CORNERS = 6

#: calibrateCamera's planar initialisation needs at least this many views.
MIN_VIEWS = 3


def _readonly(value, dtype, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    array = np.array(value, dtype=dtype).reshape((-1,) + shape_tail)
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected finite numbers")
    array.setflags(write=False)
    return array


# ---------------------------------------------------------------------------
# Board geometry


@dataclass(frozen=True)
class ChessboardGeometry:
    """A plain chessboard, counted by inner corners (OpenCV's patternSize)."""

    cols: int
    """Inner corners along a row (9 for OpenCV's 9x6 sample board)."""
    rows: int
    """Inner corners along a column."""
    square_m: float
    """Side of one square, metres."""

    def __post_init__(self):
        # findChessboardCorners refuses patterns with a side of fewer than 3 corners.
        if self.cols < 3 or self.rows < 3:
            raise ValueError(f"chessboard: expected at least 3x3 inner corners, got {self.cols}x{self.rows}")
        if not (self.square_m > 0 and np.isfinite(self.square_m)):
            raise ValueError(f"square size: expected a positive length in metres, got {self.square_m}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def object_points_m(self) -> np.ndarray:
        """Nx3 inner corners in the order findChessboardCorners returns them (row by row)."""
        points = np.zeros((self.cols * self.rows, 3), np.float64)
        points[:, :2] = np.indices(self.pattern_size).T.reshape(-1, 2) * self.square_m
        return points


@dataclass(frozen=True)
class CharucoGeometry:
    """A ChArUco board, counted by squares, as cv2.aruco.CharucoBoard takes it."""

    cols: int
    """Squares along x (OpenCV's squaresX)."""
    rows: int
    """Squares along y."""
    square_m: float
    """Side of one chessboard square, metres."""
    marker_m: float
    """Side of one ArUco marker (its black border), metres."""
    dictionary: str
    """cv2.aruco predefined dictionary name, or a dictionary file."""
    legacy_pattern: bool = False
    """Boards made before OpenCV 4.6 with an even number of rows start with a marker-free square."""

    def __post_init__(self):
        if self.cols < 2 or self.rows < 2:
            raise ValueError(f"ChArUco board: expected at least 2x2 squares, got {self.cols}x{self.rows}")
        for name, value in (("square size", self.square_m), ("marker length", self.marker_m)):
            if not (value > 0 and np.isfinite(value)):
                raise ValueError(f"{name}: expected a positive length in metres, got {value}")
        if not self.marker_m < self.square_m:
            raise ValueError(f"marker length: expected less than the square size ({self.square_m} m), got {self.marker_m}")

    @property
    def marker_count(self) -> int:
        return (self.cols * self.rows) // 2

    @property
    def corner_count(self) -> int:
        return (self.cols - 1) * (self.rows - 1)

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = load_dictionary(self.dictionary)
        available = len(dictionary.bytesList)
        if self.marker_count > available:
            raise ValueError(
                f"a {self.cols}x{self.rows} ChArUco board needs {self.marker_count} markers, "
                f"but {self.dictionary} has only {available}"
            )
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, dictionary)
        board.setLegacyPattern(self.legacy_pattern)
        return board


BoardGeometry = Union[ChessboardGeometry, CharucoGeometry]


def board_description(geometry: BoardGeometry) -> str:
    if isinstance(geometry, ChessboardGeometry):
        return f"chessboard {geometry.cols}x{geometry.rows} inner corners, square {geometry.square_m:g} m"
    return (
        f"ChArUco {geometry.cols}x{geometry.rows} squares, square {geometry.square_m:g} m, "
        f"marker {geometry.marker_m:g} m, {geometry.dictionary}"
    )


# ---------------------------------------------------------------------------
# Detection


@dataclass(frozen=True)
class PatternDetection:
    """The calibration pattern as found (or not) in one image."""

    source: str
    """Where the image came from (a file name, or "frame N" of a video)."""
    image_size_px: tuple[int, int]
    """(width, height) of the image, pixels."""
    image_points_px: np.ndarray
    """Nx2 pattern corners in pixels of the image as given (distorted); 0x2 when not usable."""
    object_points_m: np.ndarray
    """Nx3 the same corners on the board (z = 0), metres."""
    corner_ids: np.ndarray
    """N board corner indices (chessboard: row-major; ChArUco: OpenCV's charuco ids)."""
    rejection: str | None = None
    """Why the view cannot be used (pattern not found, too few corners); None when usable."""

    def __post_init__(self):
        object.__setattr__(self, "image_points_px", _readonly(self.image_points_px, np.float64, (2,), "image_points_px"))
        object.__setattr__(self, "object_points_m", _readonly(self.object_points_m, np.float64, (3,), "object_points_m"))
        object.__setattr__(self, "corner_ids", _readonly(self.corner_ids, np.int64, (), "corner_ids"))
        object.__setattr__(self, "image_size_px", (int(self.image_size_px[0]), int(self.image_size_px[1])))
        n = len(self.image_points_px)
        if len(self.object_points_m) != n or len(self.corner_ids) != n:
            raise ValueError(f"{self.source}: expected as many object points and ids as image points ({n})")

    @property
    def usable(self) -> bool:
        return self.rejection is None


def _rejected(source: str, size: tuple[int, int], reason: str) -> PatternDetection:
    return PatternDetection(source, size, np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64), reason)


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"expected a grey or BGR image, got an array of shape {image.shape}")


class PatternDetector:
    """Finds one board in images; builds the OpenCV detector once for many images."""

    def __init__(self, geometry: BoardGeometry, fast_check: bool = False):
        """`fast_check` (chessboard only) rejects pattern-free images quickly, for
        video frames; it does not change the corners of a board it finds."""
        self.geometry = geometry
        if isinstance(geometry, CharucoGeometry):
            self._board = geometry.board()
            self._charuco = cv2.aruco.CharucoDetector(self._board)
            self._board_corners_m = np.asarray(self._board.getChessboardCorners(), np.float64).reshape(-1, 3)
        else:
            self._object_points_m = geometry.object_points_m()
            # OpenCV's default flags, as its calibration test calls it.
            self._flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
            if fast_check:
                self._flags += cv2.CALIB_CB_FAST_CHECK

    def detect(self, image: np.ndarray, source: str) -> PatternDetection:
        gray = _gray(np.asarray(image))
        size = (gray.shape[1], gray.shape[0])
        if isinstance(self.geometry, CharucoGeometry):
            return self._detect_charuco(gray, size, source)
        return self._detect_chessboard(gray, size, source)

    def _detect_chessboard(self, gray: np.ndarray, size, source: str) -> PatternDetection:
        found, corners = cv2.findChessboardCorners(gray, self.geometry.pattern_size, flags=self._flags)
        if not found or corners is None:
            return _rejected(source, size, "pattern not found")
        corners = cv2.cornerSubPix(gray, corners, CHESSBOARD_SUBPIX_WINDOW, (-1, -1), CHESSBOARD_SUBPIX_CRITERIA)
        ids = np.arange(len(self._object_points_m))
        return PatternDetection(source, size, corners.reshape(-1, 2), self._object_points_m, ids)

    def _detect_charuco(self, gray: np.ndarray, size, source: str) -> PatternDetection:
        corners, ids, _, marker_ids = self._charuco.detectBoard(gray)
        count = 0 if ids is None else len(ids)
        if count == 0:
            markers = 0 if marker_ids is None else len(marker_ids)
            return _rejected(source, size, "pattern not found" if markers == 0 else f"{markers} marker(s) but no ChArUco corner")
        if count < MIN_CHARUCO_CORNERS:
            return _rejected(source, size, f"only {count} ChArUco corner(s), need {MIN_CHARUCO_CORNERS}")
        ids = np.asarray(ids, np.int64).ravel()
        object_points = self._board_corners_m[ids]
        if _collinear(object_points[:, :2]):
            return _rejected(source, size, f"the {count} ChArUco corners lie on one line")
        return PatternDetection(source, size, np.asarray(corners, np.float64).reshape(-1, 2), object_points, ids)


def detect_pattern(image: np.ndarray, geometry: BoardGeometry, source: str = "image") -> PatternDetection:
    """One-off detection; use a `PatternDetector` for many images."""
    return PatternDetector(geometry).detect(image, source)


def _collinear(points_xy: np.ndarray) -> bool:
    centred = points_xy - points_xy.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return singular.size < 2 or singular[1] < 1e-6 * max(singular[0], 1e-12)


# ---------------------------------------------------------------------------
# Calibration


@dataclass(frozen=True)
class CalibrationOptions:
    """Which camera model calibrateCamera fits."""

    rational: bool = False
    """Fit OpenCV's 8-coefficient rational model (k4..k6) instead of the 5-coefficient one."""
    fix_k3: bool = False
    """Hold k3 at zero (narrow lenses, few views: k3 otherwise soaks up noise)."""
    fix_aspect_ratio: bool = False
    """Force fx = fy (square pixels)."""
    zero_tangent: bool = False
    """Hold p1 = p2 = 0."""
    fisheye: bool = False
    """Fit OpenCV's fisheye (equidistant) model, k1..k4, with cv2.fisheye.calibrate
    (skew fixed at 0); fix_k3 then holds the fisheye's k3 at zero."""

    def __post_init__(self):
        if self.fisheye and (self.rational or self.fix_aspect_ratio or self.zero_tangent):
            raise ValueError("the fisheye model has no rational or tangential terms and cannot force fx = fy")

    @property
    def coefficient_count(self) -> int:
        return 4 if self.fisheye else 8 if self.rational else 5

    def cv_flags(self) -> int:
        if self.fisheye:
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            return flags | (cv2.fisheye.CALIB_FIX_K3 if self.fix_k3 else 0)
        flags = 0
        if self.rational:
            flags |= cv2.CALIB_RATIONAL_MODEL
        if self.fix_k3:
            flags |= cv2.CALIB_FIX_K3
        if self.fix_aspect_ratio:
            flags |= cv2.CALIB_FIX_ASPECT_RATIO
        if self.zero_tangent:
            flags |= cv2.CALIB_ZERO_TANGENT_DIST
        return flags


@dataclass(frozen=True)
class CalibrationResult:
    camera: CameraModel
    """The fitted camera, with `rms_px` set."""
    rms_px: float
    """RMS reprojection error over all corners of all used views, pixels."""
    used_sources: tuple[str, ...]
    """Views that entered the fit, in input order."""
    per_view_rms_px: tuple[float, ...]
    """RMS reprojection error of each used view, pixels, aligned with `used_sources`."""
    point_counts: tuple[int, ...]
    """Corners per used view."""
    rejected: tuple[tuple[str, str], ...]
    """(source, reason) of each view left out."""
    intrinsics_sigma_px: tuple[float, float, float, float]
    """1-sigma of fx, fy, cx, cy from the fit's covariance, pixels (0 for a fixed parameter)."""


def calibrate(detections: Sequence[PatternDetection], options: CalibrationOptions = CalibrationOptions()) -> CalibrationResult:
    """Fit intrinsics and distortion to every usable detection (cv2.calibrateCamera).

    Raises ValueError with fewer than MIN_VIEWS usable views, images of
    different sizes, or a fit OpenCV cannot do.
    """
    used = [d for d in detections if d.usable]
    rejected = tuple((d.source, d.rejection) for d in detections if not d.usable)
    if len(used) < MIN_VIEWS:
        raise ValueError(f"the pattern is usable in {len(used)} view(s); calibration needs at least {MIN_VIEWS}")
    size = used[0].image_size_px
    for d in used[1:]:
        if d.image_size_px != size:
            raise ValueError(
                f"{d.source}: image is {d.image_size_px[0]}x{d.image_size_px[1]} px, "
                f"expected {size[0]}x{size[1]} like {used[0].source}"
            )
    if options.fisheye:
        return _calibrate_fisheye(used, rejected, size, options)
    object_points = [d.object_points_m.astype(np.float32) for d in used]
    image_points = [d.image_points_px.astype(np.float32) for d in used]
    # With CALIB_FIX_ASPECT_RATIO OpenCV reads fx/fy from the initial matrix: 1.
    initial = np.eye(3)
    try:
        rms, K, dist, _, _, sigma, _, per_view = cv2.calibrateCameraExtended(
            object_points, image_points, size, initial, None, flags=options.cv_flags()
        )
    except cv2.error as exc:
        raise ValueError(f"calibration failed in OpenCV: {' '.join(str(exc).split())[-160:]}") from None
    if not (np.isfinite(rms) and np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
        raise ValueError("calibration diverged (non-finite result); the views may be too similar or too few")
    dist = dist.ravel()
    # OpenCV 5 returns 14 coefficients for the rational model; beyond the 8 fitted ones all are zero.
    if np.all(dist[options.coefficient_count:] == 0):
        dist = dist[: options.coefficient_count]
    camera = CameraModel(size[0], size[1], K, dist, float(rms))
    sigma = np.nan_to_num(np.asarray(sigma, np.float64).ravel()[:4], nan=0.0)
    return CalibrationResult(
        camera=camera,
        rms_px=float(rms),
        used_sources=tuple(d.source for d in used),
        per_view_rms_px=tuple(float(e) for e in np.asarray(per_view).ravel()),
        point_counts=tuple(len(d.image_points_px) for d in used),
        rejected=rejected,
        intrinsics_sigma_px=tuple(float(s) for s in sigma),
    )


#: cv2.fisheye.calibrate's stopping rule (its default stops after 100 iterations at 2e-16).
FISHEYE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)


def _calibrate_fisheye(used: Sequence[PatternDetection], rejected, size: tuple[int, int],
                       options: CalibrationOptions) -> CalibrationResult:
    """cv2.fisheye.calibrate on the usable views (flags: CalibrationOptions.cv_flags;
    CALIB_CHECK_COND first, without it when OpenCV finds a view ill-conditioned),
    per-view RMS and fx fy cx cy sigmas from the fit's Jacobian."""
    object_points = [np.ascontiguousarray(d.object_points_m, dtype=np.float64).reshape(-1, 1, 3) for d in used]
    image_points = [np.ascontiguousarray(d.image_points_px, dtype=np.float64).reshape(-1, 1, 2) for d in used]
    fit = None
    for flags in (options.cv_flags() | cv2.fisheye.CALIB_CHECK_COND, options.cv_flags()):
        try:
            fit = cv2.fisheye.calibrate(object_points, image_points, size, np.eye(3), np.zeros((4, 1)),
                                        flags=flags, criteria=FISHEYE_CRITERIA)
            break
        except cv2.error as exc:
            failure = exc
    if fit is None:
        raise ValueError(f"calibration failed in OpenCV: {' '.join(str(failure).split())[-160:]}")
    rms, K, D, rvecs, tvecs = fit
    if not (np.isfinite(rms) and np.all(np.isfinite(K)) and np.all(np.isfinite(D))):
        raise ValueError("calibration diverged (non-finite result); the views may be too similar or too few")
    K = np.array(K, dtype=np.float64)
    K[0, 1] = 0.0
    camera = CameraModel(size[0], size[1], K, np.ravel(D), float(rms), distortion_model="equidistant")
    per_view, normal, cross = [], np.zeros((8, 8)), []
    for obj, img, rvec, tvec in zip(object_points, image_points, rvecs, tvecs):
        projected, jacobian = cv2.fisheye.projectPoints(obj, np.ascontiguousarray(rvec), np.ascontiguousarray(tvec),
                                                        K, np.ascontiguousarray(D))
        per_view.append(float(np.sqrt(np.mean(np.sum((projected - img).reshape(-1, 2) ** 2, axis=1)))))
        # Columns: fx fy, cx cy, k1..k4, rvec (3), tvec (3), skew (held at 0).
        A, B = jacobian[:, :8], jacobian[:, 8:14]
        if options.fix_k3:
            A = A.copy()
            A[:, 6] = 0.0
        BtB = B.T @ B
        normal += A.T @ A - A.T @ B @ np.linalg.solve(BtB, B.T @ A)
    # Reduced normal equations of the intrinsics (each view's pose eliminated), scaled by the
    # residual variance per coordinate: the fit's covariance, as calibrateCameraExtended gives it.
    count = sum(len(o) for o in object_points)
    variance = 2 * count * float(rms) ** 2 / max(1, 2 * count - 8 - 6 * len(used))
    kept = np.flatnonzero(np.diag(normal) > 0)
    covariance = np.zeros((8, 8))
    covariance[np.ix_(kept, kept)] = np.linalg.pinv(normal[np.ix_(kept, kept)]) * variance
    sigma = np.sqrt(np.maximum(np.diag(covariance)[:4], 0.0))
    return CalibrationResult(
        camera=camera,
        rms_px=float(rms),
        used_sources=tuple(d.source for d in used),
        per_view_rms_px=tuple(per_view),
        point_counts=tuple(len(d.image_points_px) for d in used),
        rejected=rejected,
        intrinsics_sigma_px=tuple(float(s) for s in sigma),
    )


# ---------------------------------------------------------------------------
# View selection (video)

#: Coverage grid over the image, cells across x down.
COVERAGE_GRID = (8, 6)


@dataclass(frozen=True)
class ViewDescriptor:
    """Where and how a board sits in an image, in units where 1 is a large difference."""

    centre: tuple[float, float]
    """Centroid of the corners, as fractions of image width and height."""
    size: float
    """sqrt(convex hull area / image area)."""
    tilt: tuple[float, float]
    """Gradient of relative depth across the image (per image width), along u and v:
    about tan(tilt angle) x width / fx; (0, 0) for a board facing the camera."""
    cells: frozenset[int]
    """Coverage-grid cells holding at least one corner."""

    def vector(self) -> np.ndarray:
        return np.array([*self.centre, self.size, *self.tilt])


def describe_view(detection: PatternDetection) -> ViewDescriptor:
    """Position, scale and tilt of a usable detection (a homography fit, distortion ignored)."""
    if not detection.usable:
        raise ValueError(f"{detection.source}: cannot describe an unusable view ({detection.rejection})")
    w, h = detection.image_size_px
    uv = detection.image_points_px
    centre = uv.mean(axis=0)
    hull = cv2.convexHull(uv.astype(np.float32))
    size = float(np.sqrt(max(cv2.contourArea(hull), 0.0) / (w * h)))

    # For a plane, the third row of board->image H is proportional to each
    # corner's depth, so its spread across the image measures the tilt, signed.
    H, _ = cv2.findHomography(detection.object_points_m[:, :2], uv, 0)
    tilt = (0.0, 0.0)
    if H is not None and np.all(np.isfinite(H)):
        depth = np.c_[detection.object_points_m[:, :2], np.ones(len(uv))] @ H[2]
        if np.all(depth != 0) and np.all(np.sign(depth) == np.sign(depth[0])):
            relative = depth / depth.mean() - 1.0
            design = (uv - centre) / w
            slope, *_ = np.linalg.lstsq(design, relative, rcond=None)
            tilt = tuple(float(np.clip(s, -3.0, 3.0)) for s in slope)

    gx, gy = COVERAGE_GRID
    cx = np.clip((uv[:, 0] / w * gx).astype(int), 0, gx - 1)
    cy = np.clip((uv[:, 1] / h * gy).astype(int), 0, gy - 1)
    cells = frozenset((cy * gx + cx).tolist())
    return ViewDescriptor((float(centre[0] / w), float(centre[1] / h)), size, tilt, cells)


def select_views(
    detections: Sequence[PatternDetection],
    max_views: int = 40,
    min_novelty: float = 0.05,
) -> tuple[int, ...]:
    """Indices (into `detections`, ascending) of a diverse subset of the usable views.

    Greedy: start from the view covering most of the image, then repeatedly
    add the view that best combines new image coverage with distance (in
    `ViewDescriptor.vector` space) from every view already chosen. A view
    that covers no new cell and lies within `min_novelty` of a chosen one is a
    near-duplicate (a board held still in a video) and is never chosen.
    """
    if max_views < 1:
        raise ValueError(f"max_views: expected at least 1, got {max_views}")
    candidates = [i for i, d in enumerate(detections) if d.usable]
    if not candidates:
        return ()
    descriptors = {i: describe_view(detections[i]) for i in candidates}
    vectors = {i: descriptors[i].vector() for i in candidates}
    total_cells = COVERAGE_GRID[0] * COVERAGE_GRID[1]

    first = max(candidates, key=lambda i: (len(descriptors[i].cells), descriptors[i].size, -i))
    chosen = [first]
    covered = set(descriptors[first].cells)
    # Distance from each candidate to its nearest chosen view, kept up to date.
    nearest = {i: float(np.linalg.norm(vectors[i] - vectors[first])) for i in candidates}
    remaining = set(candidates) - {first}
    while remaining and len(chosen) < max_views:
        best, best_gain = None, 0.0
        for i in sorted(remaining):
            new_cells = len(descriptors[i].cells - covered)
            if new_cells == 0 and nearest[i] < min_novelty:
                continue
            gain = new_cells / total_cells + nearest[i]
            if gain > best_gain:
                best, best_gain = i, gain
        if best is None:
            break
        chosen.append(best)
        covered |= descriptors[best].cells
        remaining.discard(best)
        for i in remaining:
            nearest[i] = min(nearest[i], float(np.linalg.norm(vectors[i] - vectors[best])))
    return tuple(sorted(chosen))
