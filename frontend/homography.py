"""The ground plane between two frames: a homography from image features, with the
moving equipment masked out.

    mask = equipment_mask(image.shape, detections, target_ids, config.equipment_radius_marker_sizes)
    found = ground_homography(image_a, image_b, mask_a, mask_b, config, frame_a=3, frame_b=8, camera=camera)
    if isinstance(found, HomographyFailure): ...   # an expected outcome, with its reason

A keyframe paired with many frames need not be searched again each time:
`ground_features(image, mask, config)` once, then `features_a=` (and, for
SIFT, `features_b=`) in each call. SIFT copes with larger motion between the
two frames; KLT is several times cheaper and suits neighbouring frames.

A pure function of two images: which frames to pair (keyframes) is the
pipeline's choice. Steps:

1. Features at a working resolution (`working_width_px`, ~960 px: SIFT's cost
   grows with the pixel count, and a 4K frame has the same ground texture at
   a quarter of the scale): SIFT with Lowe's ratio test, or KLT tracks
   (Shi-Tomasi corners, pyramidal Lucas-Kanade, forward-backward check) for
   small inter-frame motion at a fraction of the cost.
2. Their positions scaled back to full-resolution pixels and, given the
   camera model, undistorted (a plane is a homography only between ideal
   pinhole images; with k1 = -0.1 the lens bends the ground by tens of pixels
   at the corners of the image).
3. RANSAC (OpenCV's USAC MAGSAC++ where available, else RANSAC) for H.
4. Each inlier of frame b re-located at full resolution by Lucas-Kanade on the
   patch around its frame-a point (starting at the match): SIFT places a
   blob at its octave's scale, a few tenths of a working pixel, i.e. whole
   pixels of a 4K frame; the patch alignment is good to a few hundredths.
   Then H by least squares on the refined inliers.
5. A capped subset of pairs spread over a grid of the image (the smoother
   needs a few dozen landmarks, not a thousand, and spread ones fix the
   relative pose best).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Collection, Iterable

import cv2
import numpy as np

from skygraph.common import gray_image
from skygraph.frontend.types import CameraModel, HomographyObservation, MarkerDetection
from skygraph.frontend.undistort import undistort_px

METHODS = ("sift", "klt")
_RANSAC = getattr(cv2, "USAC_MAGSAC", cv2.RANSAC)


@dataclass(frozen=True)
class HomographyConfig:
    """How to find the ground homography between two frames."""

    method: str = "sift"
    """sift (any motion the views share) or klt (small motion, cheaper)."""
    working_width_px: int = 960
    """Features are found on frames downscaled to this width (never upscaled)."""
    max_features: int = 1000
    """SIFT keypoints, or KLT corners, per frame."""
    ratio: float = 0.75
    """Lowe's ratio test: best / second-best descriptor distance."""
    ransac_threshold_px: float = 2.0
    """RANSAC inlier threshold, pixels at the working resolution."""
    min_inliers: int = 30
    min_inlier_ratio: float = 0.25
    """Fewer inliers, or a smaller share of the matches, is a failure (the two
    views do not share enough of the ground, or the texture is repetitive)."""
    max_pairs: int = 40
    """Inlier pairs kept in the observation, spread over a grid of the image."""
    grid: tuple[int, int] = (8, 5)
    """Cells across and down the image for spreading the kept pairs."""
    refine: bool = True
    """Re-locate each inlier of frame b at full resolution (Lucas-Kanade)."""
    refine_window_px: int = 21
    """Patch side of that refinement, full-resolution pixels."""
    klt_forward_backward_px: float = 1.0
    """KLT: a track whose backward track misses its start by more (working pixels) is dropped."""
    equipment_radius_marker_sizes: float = 7.0
    """Masked radius about each target marker's centre, in marker edge lengths
    (a roller is ~6 m long under a 0.5 m marker: 3.1 m from the marker to its
    farthest drum edge, 6.2 marker sizes)."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        checks = (
            ("working_width_px", self.working_width_px >= 64, "at least 64"),
            ("max_features", self.max_features >= 8, "at least 8"),
            ("ratio", 0 < self.ratio < 1, "between 0 and 1"),
            ("ransac_threshold_px", self.ransac_threshold_px > 0, "> 0"),
            ("min_inliers", self.min_inliers >= 4, "at least 4"),
            ("min_inlier_ratio", 0 <= self.min_inlier_ratio <= 1, "0..1"),
            ("max_pairs", self.max_pairs >= 4, "at least 4"),
            ("grid", len(self.grid) == 2 and min(self.grid) >= 1, "two cell counts >= 1"),
            ("refine_window_px", self.refine_window_px >= 5, "at least 5"),
            ("klt_forward_backward_px", self.klt_forward_backward_px > 0, "> 0"),
            ("equipment_radius_marker_sizes", self.equipment_radius_marker_sizes >= 0, ">= 0"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class GroundFeatures:
    """One frame's features at the working resolution, for reuse across pairs."""

    method: str
    image_shape: tuple[int, int]
    """Full-resolution (height, width) of the frame they were found in."""
    scale: float
    """Working / full resolution."""
    points_px: np.ndarray
    """Nx2 keypoints (SIFT) or corners (KLT), working-resolution pixels."""
    descriptors: np.ndarray | None
    """NxD SIFT descriptors (None for KLT)."""


@dataclass(frozen=True)
class HomographyFailure:
    """No trustworthy ground homography between two frames, and why."""

    frame_a: int
    frame_b: int
    reason: str
    match_count: int = 0
    inlier_count: int = 0


def equipment_mask(image_shape, detections: Iterable[MarkerDetection], target_ids: Collection[int],
                   radius_marker_sizes: float = HomographyConfig.equipment_radius_marker_sizes) -> np.ndarray:
    """uint8 mask of an image, OpenCV's convention (nonzero: features may be taken
    there), with a disc over each detected target marker: radius
    `radius_marker_sizes` times the marker's mean edge in pixels, about its
    centre. The marker sits on top of its machine, so its image scale is a
    little larger than the ground's below it: the disc errs on the large side."""
    height, width = int(image_shape[0]), int(image_shape[1])
    mask = np.full((height, width), 255, np.uint8)
    wanted = frozenset(int(i) for i in target_ids)
    for detection in detections:
        if detection.marker_id not in wanted:
            continue
        edge = detection.perimeter_px / 4
        centre = detection.centre_px
        radius = int(np.ceil(radius_marker_sizes * edge + 0.5 * edge))
        cv2.circle(mask, (int(round(centre[0])), int(round(centre[1]))), radius, 0, thickness=-1)
        cv2.fillConvexPoly(mask, np.round(detection.corners_px).astype(np.int32), 0)
    return mask


def ground_features(image: np.ndarray, mask: np.ndarray | None = None,
                    config: HomographyConfig = HomographyConfig()) -> GroundFeatures:
    """A frame's SIFT keypoints and descriptors (or KLT corners) at the working
    resolution, masked as `ground_homography` would."""
    gray = gray_image(image, "image")
    return _features(gray, _mask(mask, gray.shape, "mask"), config)


def _features(gray: np.ndarray, mask: np.ndarray | None, config: HomographyConfig) -> GroundFeatures:
    scale = _scale(gray.shape, config)
    small = _resize(gray, scale, cv2.INTER_AREA)
    small_mask = None if mask is None else _resize(mask, scale, cv2.INTER_NEAREST)
    if config.method == "sift":
        keypoints, descriptors = cv2.SIFT_create(nfeatures=config.max_features).detectAndCompute(small, small_mask)
        points = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(-1, 2)
    else:
        # A low quality level: the markers' corners are far stronger than any ground
        # texture and would otherwise set a bar the road never reaches.
        corners = cv2.goodFeaturesToTrack(small, config.max_features, 0.0005, max(5.0, small.shape[1] / 100),
                                          mask=small_mask, blockSize=7)
        points = np.zeros((0, 2)) if corners is None else corners.reshape(-1, 2).astype(np.float64)
        descriptors = None
    return GroundFeatures(config.method, gray.shape, scale, points, descriptors)


def _scale(shape, config: HomographyConfig) -> float:
    return min(1.0, config.working_width_px / shape[1])


def ground_homography(
    image_a: np.ndarray,
    image_b: np.ndarray,
    mask_a: np.ndarray | None = None,
    mask_b: np.ndarray | None = None,
    config: HomographyConfig = HomographyConfig(),
    *,
    frame_a: int = 0,
    frame_b: int = 1,
    camera: CameraModel | None = None,
    features_a: GroundFeatures | None = None,
    features_b: GroundFeatures | None = None,
) -> HomographyObservation | HomographyFailure:
    """The ground homography from frame a to frame b (see the module docstring).

    Masks: uint8, the images' size, nonzero where features may be taken
    (`equipment_mask`). `camera`: the model of these images; with it H maps
    undistorted pixels, without it raw ones (then only approximately a
    homography under lens distortion). `features_a`, `features_b`: from
    `ground_features` with the same config and mask, to skip the search (KLT
    uses only frame a's). Bad arguments raise ValueError; too little shared
    ground is a HomographyFailure."""
    gray_a, gray_b = gray_image(image_a, "image_a"), gray_image(image_b, "image_b")
    if gray_a.shape != gray_b.shape:
        raise ValueError(f"image_b: expected the size of image_a {gray_a.shape[::-1]}, got {gray_b.shape[::-1]}")
    height, width = gray_a.shape
    mask_a, mask_b = _mask(mask_a, gray_a.shape, "mask_a"), _mask(mask_b, gray_a.shape, "mask_b")
    if camera is not None and (camera.width_px, camera.height_px) != (width, height):
        raise ValueError(f"camera: expected a model of {width}x{height} images, got {camera.width_px}x{camera.height_px}")
    for name, given in (("features_a", features_a), ("features_b", features_b)):
        if given is not None and (given.method != config.method or given.image_shape != gray_a.shape):
            raise ValueError(f"{name}: expected {config.method} features of a {width}x{height} frame, got "
                             f"{given.method} features of {given.image_shape[1]}x{given.image_shape[0]}")
    fail = lambda reason, matches=0, inliers=0: HomographyFailure(frame_a, frame_b, reason, matches, inliers)  # noqa: E731

    scale = _scale(gray_a.shape, config)
    if features_a is None:
        features_a = _features(gray_a, mask_a, config)
    if config.method == "sift":
        if features_b is None:
            features_b = _features(gray_b, mask_b, config)
        found = _sift_matches(features_a, features_b, config)
    else:
        small_b = _resize(gray_b, scale, cv2.INTER_AREA)
        small_mask_b = None if mask_b is None else _resize(mask_b, scale, cv2.INTER_NEAREST)
        found = _klt_tracks(_resize(gray_a, scale, cv2.INTER_AREA), small_b, small_mask_b, features_a.points_px, config)
    if isinstance(found, str):
        return fail(found)
    points_a, points_b = (_to_full(p, scale) for p in found)
    matches = len(points_a)
    if matches < config.min_inliers:
        return fail(f"{matches} {config.method} matches, fewer than min_inliers={config.min_inliers}", matches)

    ideal = (lambda p: undistort_px(camera, p)) if camera is not None else (lambda p: p)
    threshold = config.ransac_threshold_px / scale
    H, inlier_flags = cv2.findHomography(ideal(points_a), ideal(points_b), _RANSAC, threshold, maxIters=5000,
                                         confidence=0.999)
    if H is None:
        return fail(f"RANSAC found no homography among {matches} matches", matches)
    inliers = np.flatnonzero(inlier_flags.ravel())
    ratio = len(inliers) / matches
    if len(inliers) < config.min_inliers or ratio < config.min_inlier_ratio:
        return fail(f"{len(inliers)} RANSAC inliers of {matches} matches ({ratio:.0%}): expected at least "
                    f"{config.min_inliers} and {config.min_inlier_ratio:.0%}", matches, len(inliers))
    pa, pb = points_a[inliers], points_b[inliers]

    if config.refine:
        pa, pb = _refine(gray_a, gray_b, pa, pb, config.refine_window_px, max_shift_px=threshold)
        if len(pa) < config.min_inliers:
            return fail(f"{len(pa)} inliers survived the full-resolution refinement, fewer than "
                        f"min_inliers={config.min_inliers}", matches, len(inliers))
        # Least squares on the refined points, once more without the few the patch
        # alignment moved off the plane.
        H, _ = cv2.findHomography(ideal(pa), ideal(pb), 0)
        keep = _transfer_error(H, ideal(pa), ideal(pb)) < threshold
        pa, pb = pa[keep], pb[keep]
        if len(pa) < config.min_inliers:
            return fail(f"{len(pa)} refined inliers agree with their homography, fewer than "
                        f"min_inliers={config.min_inliers}", matches, len(inliers))
        H, _ = cv2.findHomography(ideal(pa), ideal(pb), 0)
    if H is None or not _plausible(H, width, height):
        return fail("the homography folds or collapses the image (degenerate matches)", matches, len(inliers))
    H = H / H[2, 2]

    errors = _transfer_error(H, ideal(pa), ideal(pb))
    chosen = _spread(pa, errors, width, height, config.grid, config.max_pairs)
    return HomographyObservation(
        frame_a=frame_a,
        frame_b=frame_b,
        b_H_a=H,
        inliers_a_px=pa[chosen],
        inliers_b_px=pb[chosen],
        inlier_ratio=float(ratio),
        inlier_count=int(len(pa)),
        match_count=int(matches),
        transfer_rms_px=float(np.sqrt(np.mean(errors[chosen] ** 2))),
        undistorted=camera is not None,
        method=config.method,
    )


# --------------------------------------------------------------------------------------
# Features


def _sift_matches(features_a: GroundFeatures, features_b: GroundFeatures, config: HomographyConfig):
    desc_a, desc_b = features_a.descriptors, features_b.descriptors
    if desc_a is None or desc_b is None or len(desc_a) < 2 or len(desc_b) < 2:
        return (f"too little texture: {len(features_a.points_px)} and {len(features_b.points_px)} SIFT keypoints")
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc_a, desc_b, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < config.ratio * p[1].distance]
    # A keypoint of b claimed by several of a is ambiguous: keep none of them.
    claims = np.bincount([m.trainIdx for m in good], minlength=len(desc_b))
    good = [m for m in good if claims[m.trainIdx] == 1]
    query = np.array([m.queryIdx for m in good], dtype=int)
    train = np.array([m.trainIdx for m in good], dtype=int)
    return features_a.points_px[query].reshape(-1, 2), features_b.points_px[train].reshape(-1, 2)


_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


def _klt_tracks(image_a, image_b, mask_b, corners: np.ndarray, config: HomographyConfig):
    height, width = image_a.shape
    if len(corners) < 4:
        return f"too little texture: {len(corners)} corners to track"
    start = corners.reshape(-1, 1, 2).astype(np.float32)
    window = (21, 21)
    ahead, ok_ahead, _ = cv2.calcOpticalFlowPyrLK(image_a, image_b, start, None, winSize=window, maxLevel=3,
                                                  criteria=_LK_CRITERIA)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(image_b, image_a, ahead, None, winSize=window, maxLevel=3,
                                                criteria=_LK_CRITERIA)
    start, ahead, back = (p.reshape(-1, 2).astype(np.float64) for p in (start, ahead, back))
    keep = (ok_ahead.ravel() == 1) & (ok_back.ravel() == 1)
    keep &= np.linalg.norm(back - start, axis=1) < config.klt_forward_backward_px
    keep &= (ahead[:, 0] >= 0) & (ahead[:, 0] <= width - 1) & (ahead[:, 1] >= 0) & (ahead[:, 1] <= height - 1)
    if mask_b is not None:
        inside = np.flatnonzero(keep)
        cols, rows = np.round(ahead[inside]).astype(int).T
        keep[inside[mask_b[rows, cols] == 0]] = False
    return start[keep], ahead[keep]


def _refine(gray_a, gray_b, points_a, points_b, window_px: int, max_shift_px: float):
    """Frame b's points re-located at full resolution on the patches around frame a's."""
    start = points_a.reshape(-1, 1, 2).astype(np.float32)
    guess = points_b.reshape(-1, 1, 2).astype(np.float32)
    refined, ok, _ = cv2.calcOpticalFlowPyrLK(gray_a, gray_b, start, guess.copy(), winSize=(window_px, window_px),
                                              maxLevel=2, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.003),
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    refined = refined.reshape(-1, 2).astype(np.float64)
    height, width = gray_b.shape
    keep = ok.ravel() == 1
    keep &= np.linalg.norm(refined - points_b, axis=1) < max_shift_px
    keep &= (refined[:, 0] >= 0) & (refined[:, 0] <= width - 1) & (refined[:, 1] >= 0) & (refined[:, 1] <= height - 1)
    return points_a[keep], refined[keep]


# --------------------------------------------------------------------------------------
# Helpers


def _transfer_error(H: np.ndarray, points_a: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    mapped = cv2.perspectiveTransform(points_a.reshape(-1, 1, 2), H).reshape(-1, 2)
    return np.linalg.norm(mapped - points_b, axis=1)


def _plausible(H: np.ndarray, width: int, height: int) -> bool:
    """The image outline maps to a convex quadrilateral of the same orientation,
    in front of the camera, neither collapsed nor blown up."""
    if not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return False
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64)
    w = (np.c_[corners, np.ones(4)] @ H.T)[:, 2]
    if np.any(w * np.sign(H[2, 2]) <= 0):
        return False
    mapped = cv2.perspectiveTransform(corners.reshape(-1, 1, 2), H).reshape(-1, 2)
    edges = np.roll(mapped, -1, axis=0) - mapped
    turns = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    if not np.all(turns > 0):
        return False
    x, y = mapped[:, 0], mapped[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return 0.1 < area / (width * height) < 10.0


def _spread(points: np.ndarray, errors: np.ndarray, width: int, height: int, grid, cap: int) -> np.ndarray:
    """Indices of at most `cap` points, taken round-robin over grid cells, the
    best-fitting first in each cell."""
    cols, rows = grid
    cell = (np.clip((points[:, 0] / width * cols).astype(int), 0, cols - 1)
            + cols * np.clip((points[:, 1] / height * rows).astype(int), 0, rows - 1))
    queues = [list(np.flatnonzero(cell == c)[np.argsort(errors[cell == c])]) for c in range(cols * rows)]
    chosen: list[int] = []
    while len(chosen) < cap and any(queues):
        for queue in queues:
            if queue and len(chosen) < cap:
                chosen.append(queue.pop(0))
    return np.array(sorted(chosen), dtype=int)


def _to_full(points_small: np.ndarray, scale: float) -> np.ndarray:
    """Working pixels to full-resolution pixels, pixel centres aligned: u + 0.5 = (u' + 0.5) / scale."""
    return (np.asarray(points_small, dtype=np.float64).reshape(-1, 2) + 0.5) / scale - 0.5


def _resize(image: np.ndarray, scale: float, interpolation: int) -> np.ndarray:
    if scale == 1.0:
        return image
    height, width = image.shape[:2]
    return cv2.resize(image, (max(1, round(width * scale)), max(1, round(height * scale))), interpolation=interpolation)


def _mask(mask, shape, name: str) -> np.ndarray | None:
    if mask is None:
        return None
    array = np.asarray(mask)
    if array.shape != shape:
        raise ValueError(f"{name}: expected the image's size {shape[::-1]}, got shape {array.shape}")
    return (array != 0).astype(np.uint8) * 255
