"""What the spot detector reports for one frame: spots with their visible inner corners.

Pixels are the undistorted working image's (skygraph.frontend.preprocess);
corners are numbered as skygraph.frontend.types.SpotObservation numbers them
(0 entrance-left, 1 entrance-right, 2 back-right, 3 back-left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class DetectedSpot:
    """One spot's visible inner corners in one frame (no id yet), working pixels."""

    corner_index: tuple[int, ...]
    """Corners 0..3 seen, in the order of corners_px."""
    corners_px: np.ndarray
    """Kx2 working pixels (undistorted)."""
    outline_px: np.ndarray
    """4x2: all four corners, those not seen completed from the nominal size (for tracking)."""
    separators: int
    """2 when both separators were found, 1 for a spot beside a lone separator."""

    @property
    def centre_px(self) -> np.ndarray:
        return self.outline_px.mean(axis=0)


@dataclass(frozen=True, eq=False)
class SpotDetections:
    """What one frame gave, with the counts of each stage (for diagnostics)."""

    spots: tuple[DetectedSpot, ...]
    segments: int
    edge_lines: int
    stripes: int
    separators: int
    lot_angle_deg: float | None
    """The lot's direction in the image (mod 90 degrees; an angled lot's strongest,
    mod 180), None when no line was found."""
    stripe_lines_px: tuple[np.ndarray, ...] = ()
    """Each painted line's centre segment (2x2 working pixels), for annotation."""
