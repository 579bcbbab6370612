"""Stable ids for parking spots across frames, and the map they build.

    tracker = SpotTracker(TrackerConfig(method="homography"))
    ids = tracker.update(frame, detections, plane_H_image)   # one id per DetectedSpot

The thesis's two trackers, both matching each detected spot to a known one by
the distance between their centres (the centre of a partly seen spot completed
from its visible corners and the nominal size, skygraph.frontend.spots.DetectedSpot),
nearest first, within a gate, with the spot's direction (entrance to back)
agreeing:

- `centre`: centres compared between consecutive frames in the image itself
  (`plane_H_image` scales working pixels to metres and nothing else). A spot
  unseen for `max_missed_frames` is forgotten; seen again, it is a new spot.
- `homography`: centres compared in the ground plane of the map, where the
  caller puts each frame through its ground homography (skygraph.frontend.homography,
  SIFT with the car masked, chained to the map). A spot keeps its place there
  while it is out of view or driven over, and takes its old id when seen again.

`SpotMap` averages each spot's corners in the map plane over the frames they
were seen in: the map built progressively.

`plane_H_image`: 3x3, homogeneous working pixels to plane metres (x, y).
Planes are right-handed top views (the map frame: x forward, y left), so a
spot's direction is comparable between frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from skygraph.frontend.spots import DetectedSpot

METHODS = ("homography", "centre")


@dataclass(frozen=True)
class TrackerConfig:
    method: str = "homography"
    """homography (in the map's ground plane, spots kept while unseen) or centre (between frames, in the image)."""
    gate_m: float = 0.8
    """A detection farther than this from a spot's centre is not that spot (spots stand 2.5 m apart)."""
    max_turn_deg: float = 45.0
    """A detection whose entrance-to-back direction differs more from the spot's is another spot."""
    max_missed_frames: int = 25
    """centre: frames a spot may go unseen before it is forgotten."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if not self.gate_m > 0:
            raise ValueError(f"gate_m: expected > 0 metres, got {self.gate_m}")
        if not 0 < self.max_turn_deg <= 180:
            raise ValueError(f"max_turn_deg: expected 0..180, got {self.max_turn_deg}")
        if self.max_missed_frames < 0:
            raise ValueError(f"max_missed_frames: expected >= 0, got {self.max_missed_frames}")


def to_plane(plane_H_image: np.ndarray, points_px) -> np.ndarray:
    """Nx2 working pixels -> Nx2 plane metres through a 3x3 homography."""
    points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    H = np.asarray(plane_H_image, dtype=np.float64)
    homogeneous = np.column_stack([points, np.ones(len(points))]) @ H.T
    return homogeneous[:, :2] / homogeneous[:, 2:3]


def _direction(outline: np.ndarray) -> np.ndarray:
    """Unit vector from the entrance's middle to the back's middle of a 4x2 outline."""
    v = (outline[2] + outline[3]) / 2 - (outline[0] + outline[1]) / 2
    n = np.linalg.norm(v)
    return v / n if n > 0 else np.array([1.0, 0.0])


@dataclass
class _Track:
    spot_id: int
    centre: np.ndarray
    direction: np.ndarray
    seen: int
    last_frame: int


class SpotTracker:
    """Assigns ids; construct once per run, call `update` once per frame in order."""

    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.config = config
        self._tracks: dict[int, _Track] = {}
        self._next_id = 1

    @property
    def spot_count(self) -> int:
        """Ids handed out so far."""
        return self._next_id - 1

    def update(self, frame: int, detections: Sequence[DetectedSpot], plane_H_image: np.ndarray) -> list[int]:
        """The id of each detection (in order), new ids for spots not known."""
        config = self.config
        centres = [to_plane(plane_H_image, d.outline_px).mean(axis=0) for d in detections]
        directions = [_direction(to_plane(plane_H_image, d.outline_px)) for d in detections]
        if config.method == "centre":
            stale = [k for k, t in self._tracks.items() if frame - t.last_frame > config.max_missed_frames]
            for k in stale:
                del self._tracks[k]
        cos_turn = math.cos(math.radians(config.max_turn_deg))
        pairs = []
        for i, (c, d) in enumerate(zip(centres, directions)):
            for track in self._tracks.values():
                distance = float(np.linalg.norm(c - track.centre))
                if distance <= config.gate_m and float(d @ track.direction) >= cos_turn:
                    pairs.append((distance, i, track.spot_id))
        ids: list[int | None] = [None] * len(detections)
        taken: set[int] = set()
        for _, i, spot_id in sorted(pairs):
            if ids[i] is None and spot_id not in taken:
                ids[i] = spot_id
                taken.add(spot_id)
        for i, (c, d) in enumerate(zip(centres, directions)):
            if ids[i] is None:
                ids[i] = self._next_id
                self._tracks[self._next_id] = _Track(self._next_id, c, d, 0, frame)
                self._next_id += 1
            track = self._tracks[ids[i]]
            if config.method == "centre":
                # Between frames: where it was last seen is where it is looked for next.
                track.centre, track.direction = c, d
            else:
                # In the map: the running mean of where it was seen.
                w = track.seen / (track.seen + 1)
                track.centre = w * track.centre + (1 - w) * c
                mean = w * track.direction + (1 - w) * d
                track.direction = mean / max(np.linalg.norm(mean), 1e-12)
            track.seen += 1
            track.last_frame = frame
        return [int(i) for i in ids]


@dataclass(frozen=True)
class MappedSpot:
    """One spot of the map: each corner's mean position over the frames it was seen in."""

    spot_id: int
    corners_m: dict[int, np.ndarray]
    """corner index (0..3) -> (x, y) metres in the map plane, only corners seen."""
    observations: dict[int, int]
    """corner index -> frames it was seen in."""
    spread_m: dict[int, float]
    """corner index -> RMS distance of its observations from their mean, metres."""


class SpotMap:
    """Spot corners accumulated in the map plane (x, y metres)."""

    def __init__(self):
        self._sum: dict[int, dict[int, np.ndarray]] = {}
        self._sq: dict[int, dict[int, float]] = {}
        self._count: dict[int, dict[int, int]] = {}

    def add(self, spot_id: int, corner_index: Sequence[int], corners_m) -> None:
        points = np.asarray(corners_m, dtype=np.float64).reshape(-1, 2)
        sums = self._sum.setdefault(spot_id, {})
        squares = self._sq.setdefault(spot_id, {})
        counts = self._count.setdefault(spot_id, {})
        for c, p in zip(corner_index, points):
            sums[c] = sums.get(c, np.zeros(2)) + p
            squares[c] = squares.get(c, 0.0) + float(p @ p)
            counts[c] = counts.get(c, 0) + 1

    def corner(self, spot_id: int, corner: int) -> np.ndarray | None:
        count = self._count.get(spot_id, {}).get(corner)
        return None if not count else self._sum[spot_id][corner] / count

    def spots(self) -> list[MappedSpot]:
        out = []
        for spot_id in sorted(self._sum):
            corners, spread = {}, {}
            for c in sorted(self._sum[spot_id]):
                n = self._count[spot_id][c]
                mean = self._sum[spot_id][c] / n
                corners[c] = mean
                spread[c] = math.sqrt(max(0.0, self._sq[spot_id][c] / n - float(mean @ mean)))
            out.append(MappedSpot(spot_id, corners, dict(self._count[spot_id]), spread))
        return out

    def __len__(self) -> int:
        return len(self._sum)


@dataclass(frozen=True)
class RigidFit:
    """dst ~ R(yaw) src + t in the plane, from matched points."""

    yaw_rad: float
    t: np.ndarray
    rms_m: float
    inliers: int

    @property
    def matrix(self) -> np.ndarray:
        """3x3 homogeneous transform of plane points."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s, self.t[0]], [s, c, self.t[1]], [0.0, 0.0, 1.0]])


def fit_rigid(src, dst, outlier_m: float = 0.15, min_points: int = 3) -> RigidFit | None:
    """The rotation and translation taking Nx2 `src` onto Nx2 `dst` (least squares,
    Kabsch), refitted without points off by more than `outlier_m` (or three times
    the median residual, whichever is larger); None with fewer than `min_points`
    points left, or points all but coincident."""
    a = np.asarray(src, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(dst, dtype=np.float64).reshape(-1, 2)
    keep = np.ones(len(a), dtype=bool)
    fit = None
    for _ in range(4):
        if keep.sum() < min_points:
            return None
        ca, cb = a[keep].mean(axis=0), b[keep].mean(axis=0)
        A, B = a[keep] - ca, b[keep] - cb
        if np.sum(A * A) < 1e-6:
            return None
        yaw = math.atan2(float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])), float(np.sum(A * B)))
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s], [s, c]])
        t = cb - R @ ca
        residual = np.linalg.norm(a @ R.T + t - b, axis=1)
        fit = RigidFit(yaw, t, float(np.sqrt(np.mean(residual[keep] ** 2))), int(keep.sum()))
        new_keep = residual <= max(outlier_m, 3.0 * float(np.median(residual[keep])))
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return fit
