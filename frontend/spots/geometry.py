"""The detector's working types (edges of paint, painted lines, separators) and small plane geometry.

All coordinates are working-image pixels (u right, v down, OpenCV pixel
centres). A line is a point and a unit direction; a position along it is the
signed distance `t` from that point. These types live within one frame's
detection only: `Attachment` is marked in place by the row stages (an entrance
found worn, bridged, or seen as a last piece).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skygraph.frontend.spots.config import LineFitConfig


@dataclass(frozen=True)
class LotDirections:
    """The directions the lot's lines run in one frame (rad, image angles modulo pi):
    an Edge's or Stripe's `family` indexes them."""

    directions_rad: tuple[float, ...]
    square: bool
    """Two directions at right angles (separators square to their back lines); else an
    angled lot: back lines, and the separators of each lean."""

    def sin_between(self, family_a: int, family_b: int) -> float:
        """|sin| of the angle between two families' directions (exactly 1 in a square lot)."""
        if self.square:
            return 1.0
        return abs(math.sin(self.directions_rad[family_a] - self.directions_rad[family_b]))


@dataclass(eq=False)
class Edge:
    """A straight edge of paint: points p + t d for t in [t0, t1], outward normal o (paint on the -o side)."""

    p: np.ndarray
    d: np.ndarray
    """Unit direction."""
    o: np.ndarray
    """Unit normal towards the asphalt."""
    t0: float
    t1: float
    support_px: float
    """Length of the line segments seen along it; 0 for an edge assumed a nominal
    width from its seen partner (under the car), -1 for one moved a line width over
    from its partner's fit."""
    contrast: float
    """Gray levels between the paint and the asphalt across it (smooth image)."""
    family: int
    """Which of the lot's directions it runs along (skygraph.frontend.spots.geometry.LotDirections)."""
    refined: bool = False
    """Fitted to sub-pixel already."""

    def at(self, t: float) -> np.ndarray:
        return self.p + t * self.d

    def t_of(self, x: np.ndarray) -> float:
        return float((np.asarray(x) - self.p) @ self.d)

    def offset(self, x: np.ndarray) -> float:
        """Signed distance of x from the edge, positive on the asphalt side."""
        return float((np.asarray(x) - self.p) @ self.o)


@dataclass(eq=False)
class Stripe:
    """A painted line: its two edges and its centre line centre_p + t d for t in [t0, t1]."""

    a: Edge
    b: Edge
    """The other edge (support_px 0: assumed a nominal width from `a`)."""
    centre_p: np.ndarray
    d: np.ndarray
    """Unit direction."""
    t0: float
    t1: float
    width_px: float
    """Between its edges."""
    family: int
    """Which of the lot's directions it runs along (skygraph.frontend.spots.geometry.LotDirections)."""

    def at(self, t: float) -> np.ndarray:
        return self.centre_p + t * self.d

    def t_of(self, x) -> float:
        return float((np.asarray(x) - self.centre_p) @ self.d)

    def ends(self) -> tuple[np.ndarray, np.ndarray]:
        return self.at(self.t0), self.at(self.t1)


@dataclass(eq=False)
class Attachment:
    """A separator and what it was found against: its back line (None for a free
    end seen without one) and the ends seen."""

    separator: Stripe
    back: Stripe
    inner: Edge
    """The back line's edge facing the spots."""
    position: float
    """Where the separator's centre line meets the inner edge, along the back line's direction."""
    back_reached: bool
    """Its paint meets the back line (its back corners can be measured)."""
    entrance_t: float | None
    """The free end along the separator's direction, when it lies one spot depth out."""
    toward_back: np.ndarray
    """Unit image direction from the entrance to the back line."""
    entrance_line: tuple[np.ndarray, np.ndarray] | None = None
    """(point, unit direction): the row's entrance line, where this separator's own end
    is worn short of it (the corner is where its inner edge crosses that line)."""
    entrance_stub: tuple[tuple[np.ndarray, np.ndarray], ...] | None = None
    """((outward normal, entrance corner) per edge): the last piece of a separator a
    parked car otherwise hides, measured where it ends on the row's entrance line."""
    twin: Attachment | None = None
    """The other line of a double separator (two lines side by side at one place of the
    row's lattice): the spot on its side is bounded by it."""
    across: Stripe | None = None
    """The painted line across the spot's entrance (a closed box) that the separator's
    paint ends in: its entrance corners lie on that line's inner edge."""


MAD_TO_SIGMA = 1.4826
"""A normal distribution's sigma per median absolute deviation."""


def intersect(p1, d1, p2, d2) -> np.ndarray | None:
    """Where the lines p1 + s d1 and p2 + t d2 cross; None when they are parallel."""
    A = np.column_stack([d1, -d2])
    if abs(np.linalg.det(A)) < 1e-9:
        return None
    s, _ = np.linalg.solve(A, np.asarray(p2) - np.asarray(p1))
    return np.asarray(p1) + s * np.asarray(d1)


def line_through(points: np.ndarray, direction: np.ndarray):
    """(point, unit direction along `direction`, 0) of the total-least-squares line through the points."""
    p = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - p, full_matrices=False)
    d = vt[0] if vt[0] @ direction > 0 else -vt[0]
    return p, d, 0.0


def robust_line(samples: np.ndarray, start: np.ndarray, direction: np.ndarray, fit: LineFitConfig):
    """(point, unit direction, residual sigma) of a total-least-squares line through
    the samples flagged in `start`, refitted without those `fit.inlier_sigmas` off
    (sigma from the median absolute residual); the direction points along `direction`."""
    keep = start.copy()
    p, d, spread = samples[keep].mean(axis=0), direction, 0.0
    for _ in range(fit.rounds):
        p = samples[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(samples[keep] - p, full_matrices=False)
        d = vt[0] if vt[0] @ direction > 0 else -vt[0]
        o = np.array([-d[1], d[0]])
        residual = (samples - p) @ o
        spread = MAD_TO_SIGMA * float(np.median(np.abs(residual[keep])))
        new_keep = start & (np.abs(residual) <= max(fit.inlier_floor_px, fit.inlier_sigmas * spread))
        if new_keep.sum() < fit.min_inliers or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return p, d, spread
