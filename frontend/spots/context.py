"""What every stage of the spot detector reads of one frame: `FrameContext`.

The context holds the pre-processed images, the detector's configuration, the
frame's scale (working pixels per metre, from the roof marker), two levels
measured once per frame (the asphalt's gray level and the lot's painted line
width) and the directions its lines run. Thresholds the configuration gives in
metres become pixels through `FrameContext.px` and nowhere else.

Pixels are working-image (u, v) coordinates with OpenCV's convention: integer
coordinates at pixel centres, u to the right, v down.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from skygraph.frontend.preprocess import Preprocessed
from skygraph.frontend.spots.config import SpotDetectorConfig
from skygraph.frontend.spots.geometry import LotDirections


@dataclass(frozen=True, eq=False)
class FrameContext:
    """One frame as the stages see it (build it with `FrameContext.of`)."""

    ground: Preprocessed
    """The frame's pre-processed images (smooth, enhanced, binary, usable)."""
    config: SpotDetectorConfig
    px_per_m: float
    """Working pixels per metre on the ground (1 / ground.gsd_m)."""
    asphalt_gray: float
    """The asphalt's gray level in the smooth image (NaN when nothing usable is asphalt)."""
    line_width_px: float
    """The lot's painted line width in working pixels: the nominal width until
    `with_line_width` gives the median of the frame's measured lines."""
    lot: LotDirections | None = None
    """The directions the lot's lines run (`with_lot`, once its edges are found)."""

    @staticmethod
    def of(ground: Preprocessed, config: SpotDetectorConfig) -> FrameContext:
        """The context of a frame before its lines are measured (the nominal line width)."""
        px_per_m = 1.0 / ground.gsd_m
        return FrameContext(ground, config, px_per_m, asphalt_level(ground), config.geometry.line_width_m * px_per_m)

    def with_line_width(self, line_width_px: float) -> FrameContext:
        """The same frame with the lot's line width as measured on it."""
        return dataclasses.replace(self, line_width_px=line_width_px)

    def with_lot(self, lot: LotDirections | None) -> FrameContext:
        """The same frame with the directions its lines run."""
        return dataclasses.replace(self, lot=lot)

    def lean_sin(self, separator_family: int, back_family: int) -> float:
        """|sin| of the angle separators of one family make with back lines of another:
        exactly 1 in a square lot."""
        return 1.0 if self.lot is None else max(self.lot.sin_between(separator_family, back_family), 0.1)

    def spot_spacing_px(self, separator_family: int, back_family: int) -> float:
        """From one separator to the next along their back line, working pixels: a
        spot width, over the sine of the separators' lean in an angled lot."""
        return self.px(self.config.geometry.width_m) / self.lean_sin(separator_family, back_family)

    def into_spot(self, separator_d: np.ndarray, toward_back: np.ndarray) -> np.ndarray:
        """The unit image direction from a spot's entrance to its back line along its
        separators: `toward_back` (square to the back line) in a square lot."""
        if self.lot is None or self.lot.square:
            return toward_back
        return separator_d if separator_d @ toward_back > 0 else -separator_d

    def px(self, metres: float) -> float:
        """A length on the ground in working pixels."""
        return metres * self.px_per_m

    @property
    def view_clearance_px(self) -> float:
        """How far past a line's end the view must go on for the end to be the paint's, working pixels."""
        return max(self.config.view_clearance_min_px, self.px(self.config.view_clearance_m))

    def beyond_end_px(self, to_m: float | None = None) -> np.ndarray:
        """Distances (working pixels, a pixel apart) past a line's end where the asphalt
        is looked for: from config.beyond_end_from_m (at least its floor in pixels) to
        `to_m` (default config.beyond_end_to_m)."""
        c = self.config
        start = max(c.beyond_end_from_min_px, self.px(c.beyond_end_from_m))
        return np.arange(start, self.px(c.beyond_end_to_m if to_m is None else to_m), 1.0)

    @property
    def entrance_consistency_px(self) -> float:
        """How far a row's entrances may lie off their common line, working pixels."""
        return max(self.config.entrance_consistency_min_px, self.px(self.config.entrance_consistency_m))

    def smooth_at(self, points: np.ndarray) -> np.ndarray:
        """Bilinear samples of the smooth image at Nx2 (u, v) points."""
        return sample(self.ground.smooth, points)

    def usable_at(self, points: np.ndarray) -> np.ndarray:
        """Whether the usable mask's pixel nearest each of Nx2 (u, v) points is set (False outside the image)."""
        usable = self.ground.usable
        h, w = usable.shape
        pts = np.round(np.asarray(points, dtype=np.float64).reshape(-1, 2)).astype(int)
        inside = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
        result = np.zeros(len(pts), dtype=bool)
        result[inside] = usable[pts[inside, 1], pts[inside, 0]] > 0
        return result


def sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a gray image at Nx2 (u, v) points (OpenCV pixel centres; the border replicated)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 2)
    n = len(pts)
    if not n:
        return np.zeros(0)
    # remap wants maps under 32767 rows and columns: lay the points out in rows of 1024.
    cols = min(n, 1024)
    rows = -(-n // cols)
    grid = np.zeros((rows * cols, 2), np.float32)
    grid[:n] = pts
    grid = grid.reshape(rows, cols, 2)
    out = cv2.remap(image, grid[:, :, 0].copy(), grid[:, :, 1].copy(), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n].astype(np.float64)


def asphalt_level(ground: Preprocessed) -> float:
    """The frame's asphalt gray level (smooth image): the median of the usable pixels not called paint."""
    ground_only = (ground.usable > 0) & (ground.binary == 0)
    return float(np.median(ground.smooth[ground_only])) if ground_only.any() else float("nan")
