"""The parking thesis's pre-processing: an undistorted, equalised, thresholded view of the ground.

    view = WorkingView(camera, working_width_px=1920)
    ground = preprocess(view.undistort(frame), gsd_m, PreprocessConfig(), exclude=car_polygon_px)

Steps, in the thesis's order:

1. Undistortion (`WorkingView`): the frame downscaled to a working width by
   area averaging (a 4K frame holds 2 cm lines as 20 px stripes; half of that is
   plenty, at a quarter of the cost), then remapped through the lens model to
   an ideal pinhole image (cv2.initUndistortRectifyMap + cv2.remap, or their
   cv2.fisheye counterparts for a fisheye: skygraph.frontend.lens). The ideal
   camera is OpenCV's getOptimalNewCameraMatrix with alpha = 1 (a fisheye's:
   estimateNewCameraMatrixForUndistortRectify, balance 1): every input
   pixel is kept (barrel distortion would otherwise push the image's corners
   out of view), at the cost of a thin invalid border, which `valid` masks.
   Painted lines are straight only in this image.
2. Grayscale, and brightness equalisation to a desired mean (the drone's auto
   exposure drifts from frame to frame).
3. CLAHE (contrast-limited adaptive histogram equalisation), so faded paint in
   a dark corner of the lot stands out as much as fresh paint in the sun.
4. Gaussian blur, a fraction of the line width, against asphalt grain and
   paint flecks.
5. Threshold: adaptive (paint brighter than its neighbourhood mean by an
   offset), since light varies across a lot; Otsu's global threshold as an option.
6. The ego car masked out (its projected box, from skygraph.frontend.vehicle_pose): its
   roof, windows and bodywork are full of straight edges.

Pixels: working pixels are those of the ideal camera `WorkingView.camera`
(OpenCV's convention, integer coordinates at pixel centres); `to_working` and
`to_input` convert points from and to pixels of the image as given (distorted,
full resolution).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from skygraph.common import gray_image
from skygraph.frontend import lens
from skygraph.frontend.types import CameraModel

THRESHOLDS = ("adaptive", "otsu")


@dataclass(frozen=True)
class PreprocessConfig:
    """The pre-processing of the parking thesis, in metres where the ground sets the scale."""

    target_mean: float = 110.0
    """Desired mean gray level (8-bit) after brightness equalisation."""
    clahe_clip_limit: float = 2.0
    """CLAHE's contrast limit (OpenCV's clipLimit)."""
    clahe_tiles: int = 8
    """CLAHE tiles across the image's width (square tiles)."""
    blur_sigma_m: float = 0.012
    """Gaussian blur sigma on the ground, metres (about a ninth of a 0.11 m line)."""
    threshold: str = "adaptive"
    """adaptive (mean of a neighbourhood; for lighting that varies) or otsu (one global level)."""
    threshold_block_m: float = 0.8
    """Adaptive threshold neighbourhood side on the ground, metres (several line widths)."""
    threshold_offset: float = 10.0
    """Paint must be this many gray levels brighter than its neighbourhood mean."""
    exclude_margin_m: float = 0.03
    """The excluded polygons (the car) are grown by this much on the ground, metres. Small: a
    car parked close to a line leaves the line's far edge in view, and a 0.1 m margin hid
    it (measured on a simulated hover: 21 of 43 visible corners within 0.5 m of the car
    missed at 0.1 m, 9 at 0.03 m, no false corner either way)."""

    def __post_init__(self):
        if self.threshold not in THRESHOLDS:
            raise ValueError(f"threshold: expected one of {', '.join(THRESHOLDS)}, got {self.threshold!r}")
        checks = (
            ("target_mean", 16 <= self.target_mean <= 240, "16..240"),
            ("clahe_clip_limit", self.clahe_clip_limit > 0, "> 0"),
            ("clahe_tiles", self.clahe_tiles >= 1, "at least 1"),
            ("blur_sigma_m", self.blur_sigma_m >= 0, ">= 0 metres"),
            ("threshold_block_m", self.threshold_block_m > 0, "> 0 metres"),
            ("threshold_offset", self.threshold_offset >= 0, ">= 0"),
            ("exclude_margin_m", self.exclude_margin_m >= 0, ">= 0 metres"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class Preprocessed:
    """One frame's ground, ready for line detection (all arrays working size, uint8)."""

    smooth: np.ndarray
    """Equalised and blurred gray, no CLAHE: edge positions as the lens gave them (for sub-pixel fits)."""
    enhanced: np.ndarray
    """Equalised, CLAHE and blurred gray (for the line detector)."""
    binary: np.ndarray
    """255 where the threshold calls a pixel paint, 0 elsewhere and outside `usable`."""
    usable: np.ndarray
    """255 where the image is valid and not excluded (the car), else 0."""
    gsd_m: float
    """Ground sampling distance of the working image, metres per pixel."""


class WorkingView:
    """The undistorted working image of a camera, and point conversions to and from it."""

    def __init__(self, camera: CameraModel, working_width_px: int = 1920):
        if working_width_px < 64:
            raise ValueError(f"working_width_px: expected at least 64, got {working_width_px}")
        self.input_camera = camera
        self.scale = min(1.0, working_width_px / camera.width_px)
        small = camera.scaled(self.scale) if self.scale < 1.0 else camera
        self._small = small
        size = (small.width_px, small.height_px)
        distorted = lens.has_distortion(small)
        K_ideal = lens.ideal_camera_matrix(small, 1.0) if distorted else np.array(small.camera_matrix)
        self.camera = CameraModel(small.width_px, small.height_px, K_ideal, np.zeros(5))
        """The ideal (distortion-free) pinhole camera of the working image."""
        self._maps = None
        if distorted:
            self._maps = lens.undistort_rectify_map(small, K_ideal, cv2.CV_16SC2)
        ones = np.full((small.height_px, small.width_px), 255, np.uint8)
        valid = self._remap(ones, cv2.INTER_NEAREST)
        # A pixel of the border blends in the black outside the image.
        self.valid = cv2.erode(valid, np.ones((5, 5), np.uint8))
        """255 where the working image holds picture, 0 in the border the remap leaves black."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the working image."""
        return self.camera.width_px, self.camera.height_px

    def _remap(self, image: np.ndarray, interpolation: int) -> np.ndarray:
        if self._maps is None:
            return image.copy()
        return cv2.remap(image, self._maps[0], self._maps[1], interpolation, borderMode=cv2.BORDER_CONSTANT)

    def undistort(self, image: np.ndarray) -> np.ndarray:
        """The frame (as given, full resolution) as the working image: downscaled, undistorted."""
        array = np.asarray(image)
        if array.dtype != np.uint8:
            raise ValueError(f"image: expected 8-bit pixels (uint8), got {array.dtype}")
        height, width = array.shape[:2]
        if (width, height) != (self.input_camera.width_px, self.input_camera.height_px):
            raise ValueError(f"image: expected {self.input_camera.width_px}x{self.input_camera.height_px} "
                             f"(the camera's size), got {width}x{height}")
        if self.scale < 1.0:
            array = cv2.resize(array, (self._small.width_px, self._small.height_px), interpolation=cv2.INTER_AREA)
        return self._remap(array, cv2.INTER_LINEAR)

    def to_working(self, points_px) -> np.ndarray:
        """Nx2 pixels of the image as given -> Nx2 working (ideal, downscaled) pixels."""
        points = _points(points_px)
        if not len(points):
            return points
        small = (points + 0.5) * self.scale - 0.5
        return lens.undistort_points(self._small, small, P=self.camera.camera_matrix)

    def to_input(self, points_px) -> np.ndarray:
        """Nx2 working pixels -> Nx2 pixels of the image as given (distorted, full resolution)."""
        points = _points(points_px)
        if not len(points):
            return points
        projected = lens.distort_ideal_px(self._small, points, P=self.camera.camera_matrix)
        return (projected + 0.5) / self.scale - 0.5

    def working_per_input_px(self) -> float:
        """Working pixels per (undistorted) pixel of the image as given, at the centre."""
        return float(self.camera.fx / self.input_camera.fx)


def _points(points_px) -> np.ndarray:
    points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(points)):
        raise ValueError("points: expected finite pixel coordinates")
    return points


def polygon_mask(shape: tuple[int, int], polygons_px, grow_px: float = 0.0) -> np.ndarray:
    """uint8 mask of an image (255 inside any of the polygons, each Nx2 pixels,
    grown by `grow_px`), 0 elsewhere."""
    mask = np.zeros(shape[:2], np.uint8)
    for polygon in polygons_px:
        points = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
        if len(points) < 3 or not np.all(np.isfinite(points)):
            continue
        hull = cv2.convexHull(np.round(points * 16).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 255, lineType=cv2.LINE_8, shift=4)
    if grow_px > 0 and mask.any():
        radius = int(np.ceil(grow_px))
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)))
    return mask


def preprocess(image: np.ndarray, gsd_m: float, config: PreprocessConfig = PreprocessConfig(),
               valid: np.ndarray | None = None, exclude=()) -> Preprocessed:
    """Steps 2-6 of the module docstring on a working image (BGR or gray, undistorted).

    `gsd_m`: metres of ground per working pixel (from the roof marker); `valid`:
    uint8 mask of picture pixels (WorkingView.valid); `exclude`: polygons
    (Nx2 working pixels) to mask out, grown by config.exclude_margin_m."""
    if not (gsd_m > 0 and np.isfinite(gsd_m)):
        raise ValueError(f"gsd_m: expected a positive ground sampling distance, got {gsd_m}")
    gray = gray_image(image)
    height, width = gray.shape
    if valid is None:
        usable = np.full((height, width), 255, np.uint8)
    else:
        usable = (np.asarray(valid) > 0).astype(np.uint8) * 255
    if usable.shape != gray.shape:
        raise ValueError(f"valid: expected the image's size {gray.shape[::-1]}, got {usable.shape[::-1]}")
    excluded = polygon_mask(gray.shape, exclude, config.exclude_margin_m / gsd_m)
    usable = cv2.bitwise_and(usable, cv2.bitwise_not(excluded))

    inside = usable > 0
    mean = float(gray[inside].mean()) if inside.any() else float(gray.mean())
    gain = config.target_mean / max(mean, 1.0)
    equalised = np.clip(gray.astype(np.float32) * gain, 0, 255).astype(np.uint8)
    tile = max(1, config.clahe_tiles)
    clahe = cv2.createCLAHE(clipLimit=config.clahe_clip_limit,
                            tileGridSize=(tile, max(1, round(tile * height / width))))
    contrasted = clahe.apply(equalised)
    sigma = config.blur_sigma_m / gsd_m
    if sigma >= 0.3:
        smooth = cv2.GaussianBlur(equalised, (0, 0), sigma)
        enhanced = cv2.GaussianBlur(contrasted, (0, 0), sigma)
    else:
        smooth, enhanced = equalised, contrasted

    if config.threshold == "adaptive":
        block = int(round(config.threshold_block_m / gsd_m)) | 1
        block = max(3, block)
        binary = cv2.adaptiveThreshold(enhanced, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, block,
                                       -config.threshold_offset)
    else:
        level, _ = cv2.threshold(enhanced[inside] if inside.any() else enhanced, 0, 255,
                                 cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        binary = np.where(enhanced > level, 255, 0).astype(np.uint8)
    binary = cv2.bitwise_and(binary, usable)
    return Preprocessed(smooth, enhanced, binary, usable, float(gsd_m))
