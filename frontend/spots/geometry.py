"""The detector's working types (edges, painted lines, separators) and small plane geometry."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skygraph.frontend.spots.config import LineFitConfig


@dataclass(eq=False)
class Edge:
    """A straight edge of paint: points p + t d, outward normal o (paint on the -o side)."""

    p: np.ndarray
    d: np.ndarray
    o: np.ndarray
    t0: float
    t1: float
    support_px: float
    contrast: float
    family: int
    refined: bool = False

    def at(self, t: float) -> np.ndarray:
        return self.p + t * self.d

    def t_of(self, x: np.ndarray) -> float:
        return float((np.asarray(x) - self.p) @ self.d)

    def offset(self, x: np.ndarray) -> float:
        """Signed distance of x from the edge, positive on the asphalt side."""
        return float((np.asarray(x) - self.p) @ self.o)


@dataclass(eq=False)
class Stripe:
    a: Edge
    b: Edge
    centre_p: np.ndarray
    d: np.ndarray
    t0: float
    t1: float
    width_px: float
    family: int

    def at(self, t: float) -> np.ndarray:
        return self.centre_p + t * self.d

    def t_of(self, x) -> float:
        return float((np.asarray(x) - self.centre_p) @ self.d)

    def ends(self) -> tuple[np.ndarray, np.ndarray]:
        return self.at(self.t0), self.at(self.t1)


@dataclass(eq=False)
class Attachment:
    separator: Stripe
    back: Stripe
    inner: Edge
    """The back line's edge facing the spots."""
    position: float
    """Where the separator's centre line meets the inner edge, along the back line's direction."""
    back_reached: bool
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


MAD_TO_SIGMA = 1.4826
"""A normal distribution's sigma per median absolute deviation."""


def intersect(p1, d1, p2, d2) -> np.ndarray | None:
    A = np.column_stack([d1, -d2])
    if abs(np.linalg.det(A)) < 1e-9:
        return None
    s, _ = np.linalg.solve(A, np.asarray(p2) - np.asarray(p1))
    return np.asarray(p1) + s * np.asarray(d1)


def line_through(points: np.ndarray, direction: np.ndarray):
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
