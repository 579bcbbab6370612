"""Reading a frame's images: bilinear samples, the usable mask, the asphalt's gray level."""

from __future__ import annotations

import cv2
import numpy as np

from skygraph.frontend.preprocess import Preprocessed


def sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a gray image at Nx2 (u, v) points (OpenCV pixel centres)."""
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


def usable_at(ground: Preprocessed, points: np.ndarray) -> np.ndarray:
    h, w = ground.usable.shape
    pts = np.round(np.asarray(points, dtype=np.float64).reshape(-1, 2)).astype(int)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    result = np.zeros(len(pts), dtype=bool)
    result[inside] = ground.usable[pts[inside, 1], pts[inside, 0]] > 0
    return result


def asphalt_level(ground: Preprocessed) -> float:
    """The frame's asphalt gray level (smooth image): the median of the usable pixels not called paint."""
    ground_only = (ground.usable > 0) & (ground.binary == 0)
    return float(np.median(ground.smooth[ground_only])) if ground_only.any() else float("nan")
