"""Stable ids for parking spots across frames, and the map they build.

    tracker = SpotTracker(TrackerConfig(method="homography"))
    tracked = tracker.track(frame, detections, plane_H_image)   # one TrackedSpot per DetectedSpot
    tracked[0].spot_id, tracked[0].spot.corner_index            # corners numbered as the map numbers them

A detection is matched to a known spot by where its seen corners lie in the
plane, each against the spot's corner of the same number, nearest first,
within a gate. The spot may be read from either end: a spot whose ends look
alike (a line across the entrance as well as the back) can have its entrance
and back swapped by the detector from one view to the next, which turns its
numbering round (0 entrance-left <-> 2 back-right, 1 <-> 3). Each detection is
therefore compared both as read and turned round, and comes back numbered as
the spot is in the map, whatever the view's rotation or scale. A new spot takes
the numbering of the row it stands in (the spots beside it, parallel, at the
same depth: a row's entrances all face one aisle), else the detector's.

- `centre`: compared between consecutive frames in the image itself
  (`plane_H_image` scales working pixels to metres and nothing else). A spot
  unseen for `max_missed_frames` is forgotten; seen again, it is a new spot.
- `homography`: compared in the ground plane of the map, where the caller
  puts each frame through its ground homography (skygraph.frontend.homography,
  SIFT with the car masked, chained to the map). A spot keeps its place there
  while it is out of view or driven over, and takes its old id when seen again.

`SpotMap` averages each spot's corners in the map plane over the frames they
were seen in: the map built progressively. `match_to_map` finds a detection's
corners among mapped ones the same way (either end first); `merge_same_spot`
joins the detections of one spot in a frame into one; `proper_outline` tells
a spot's outline from a folded one.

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
    """centre: a detection whose seen corners lie farther than this (RMS) from where the spot's were
    in the last frame is not that spot (spots stand 2.5 m apart; the view moves between frames)."""
    map_gate_m: float = 0.4
    """homography: the same in the map plane, where a spot stays put (a spot facing the other way
    across the aisle or behind the back line has its corners a spot depth or more away)."""
    max_turn_deg: float = 45.0
    """A detection whose axis (entrance to back, either way round) differs more from the spot's is another spot."""
    max_missed_frames: int = 25
    """centre: frames a spot may go unseen before it is forgotten."""
    row_reach_m: float = 10.0
    """A new spot takes the numbering of a parallel spot at its depth up to this far along the row."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        if not self.gate_m > 0:
            raise ValueError(f"gate_m: expected > 0 metres, got {self.gate_m}")
        if not self.map_gate_m > 0:
            raise ValueError(f"map_gate_m: expected > 0 metres, got {self.map_gate_m}")
        if not 0 < self.max_turn_deg <= 90:
            raise ValueError(f"max_turn_deg: expected 0..90, got {self.max_turn_deg}")
        if self.max_missed_frames < 0:
            raise ValueError(f"max_missed_frames: expected >= 0, got {self.max_missed_frames}")
        if not self.row_reach_m >= 0:
            raise ValueError(f"row_reach_m: expected >= 0 metres, got {self.row_reach_m}")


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


def turned_round(corner_index: Sequence[int]) -> tuple[int, ...]:
    """The numbers of the same corners with the spot read from its other end: entrance
    and back swapped, and with them left and right (0 <-> 2, 1 <-> 3)."""
    return tuple((int(c) + 2) % 4 for c in corner_index)


def turn_round(spot: DetectedSpot) -> DetectedSpot:
    """`spot` read from its other end (`turned_round`), its pixels unchanged."""
    return DetectedSpot(turned_round(spot.corner_index), spot.corners_px, spot.outline_px[[2, 3, 0, 1]],
                        spot.separators)


@dataclass(frozen=True, eq=False)
class TrackedSpot:
    """A detection with its id, numbered as the map numbers the spot's corners."""

    spot_id: int
    spot: DetectedSpot
    """The detection, turned round (`turn_round`) where the detector read it from the other end."""
    turned: bool
    """True when the detector's numbering was turned round to the map's."""


class _Track:
    """A known spot's corners in the plane: each seen corner's mean, the completed outline's
    mean for corners never seen (numbered as the map numbers them)."""

    def __init__(self, spot_id: int, frame: int):
        self.spot_id = spot_id
        self.last_frame = frame
        self._outline_sum = np.zeros((4, 2))
        self._outlines = 0
        self._corner_sum = np.zeros((4, 2))
        self._corner_count = np.zeros(4, dtype=np.int64)

    def add(self, outline_m: np.ndarray, corner_index: Sequence[int], corners_m: np.ndarray, replace: bool) -> None:
        if replace:
            self._outline_sum[:], self._outlines = 0.0, 0
            self._corner_sum[:], self._corner_count[:] = 0.0, 0
        self._outline_sum += outline_m
        self._outlines += 1
        for c, p in zip(corner_index, corners_m):
            self._corner_sum[c] += p
            self._corner_count[c] += 1

    def points(self) -> np.ndarray:
        """4x2: where each corner is."""
        outline = self._outline_sum / max(self._outlines, 1)
        seen = self._corner_count > 0
        out = outline.copy()
        out[seen] = self._corner_sum[seen] / self._corner_count[seen][:, None]
        return out


def _match(corner_index: Sequence[int], outline_m: np.ndarray, seen_m: np.ndarray, points_m: np.ndarray,
           cos_turn: float, gate_m: float) -> tuple[float, bool] | None:
    """(RMS metres of the seen corners from the spot's corners of their numbers, turned round)
    of a detection against a known spot (`points_m`, 4x2), read the way its axis agrees with
    the spot's; None when the axes differ more than `cos_turn` allows or the RMS exceeds `gate_m`."""
    along = float(_direction(outline_m) @ _direction(points_m))
    if abs(along) < cos_turn:
        return None
    turned = along < 0
    index = list(turned_round(corner_index) if turned else corner_index)
    rms = float(np.sqrt(np.mean(np.sum((seen_m - points_m[index]) ** 2, axis=1))))
    return (rms, turned) if rms <= gate_m else None


class SpotTracker:
    """Assigns ids; construct once per run, call `track` (or `update`) once per frame in order."""

    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.config = config
        self._tracks: dict[int, _Track] = {}
        self._next_id = 1

    @property
    def spot_count(self) -> int:
        """Ids handed out so far."""
        return self._next_id - 1

    def update(self, frame: int, detections: Sequence[DetectedSpot], plane_H_image: np.ndarray) -> list[int]:
        """The id of each detection (in order), new ids for spots not known (`track`'s ids)."""
        return [t.spot_id for t in self.track(frame, detections, plane_H_image)]

    def track(self, frame: int, detections: Sequence[DetectedSpot], plane_H_image: np.ndarray) -> list[TrackedSpot]:
        """Each detection (in order) with its id (new for a spot not known) and numbered as
        the spot is numbered in the map; two detections of one spot share its id."""
        config = self.config
        centre = config.method == "centre"
        if centre:
            stale = [k for k, t in self._tracks.items() if frame - t.last_frame > config.max_missed_frames]
            for k in stale:
                del self._tracks[k]
        gate = config.gate_m if centre else config.map_gate_m
        cos_turn = math.cos(math.radians(config.max_turn_deg))
        outlines = [to_plane(plane_H_image, d.outline_px) for d in detections]
        corners = [to_plane(plane_H_image, d.corners_px) for d in detections]
        known = {k: t.points() for k, t in self._tracks.items()}
        pairs = []
        for i, (d, outline, seen) in enumerate(zip(detections, outlines, corners)):
            for spot_id, points in known.items():
                match = _match(d.corner_index, outline, seen, points, cos_turn, gate)
                if match is not None:
                    pairs.append((match[0], i, spot_id, match[1]))
        chosen: list[tuple[int, bool] | None] = [None] * len(detections)
        taken: set[int] = set()
        for _, i, spot_id, turned in sorted(pairs):
            if chosen[i] is None and spot_id not in taken:
                chosen[i] = (spot_id, turned)
                taken.add(spot_id)
        # A detection left over that lies on a spot another one took is that spot seen twice
        # (the detector can report a spot once from each end): the same id (see `merge_same_spot`).
        for _, i, spot_id, turned in sorted(pairs):
            if chosen[i] is None:
                chosen[i] = (spot_id, turned)
        out = []
        new: list[int] = []
        for i, d in enumerate(detections):
            if chosen[i] is None:
                # A spot new in this frame may be reported twice in it too.
                matches = [(m, k) for k in new
                           if (m := _match(d.corner_index, outlines[i], corners[i], self._tracks[k].points(),
                                           cos_turn, gate)) is not None]
                if matches:
                    (_, turned), spot_id = min(matches)
                    chosen[i] = (spot_id, turned)
                else:
                    chosen[i] = (self._next_id, self._faces_against_row(outlines[i], cos_turn))
                    self._tracks[self._next_id] = _Track(self._next_id, frame)
                    new.append(self._next_id)
                    self._next_id += 1
            spot_id, turned = chosen[i]
            spot = turn_round(d) if turned else d
            outline = outlines[i][[2, 3, 0, 1]] if turned else outlines[i]
            track = self._tracks[spot_id]
            # Between frames (centre) where it was last seen is where it is looked for next;
            # in the map, the running mean of where it was seen.
            track.add(outline, spot.corner_index, corners[i], replace=centre)
            track.last_frame = frame
            out.append(TrackedSpot(int(spot_id), spot, turned))
        return out

    def _faces_against_row(self, outline: np.ndarray, cos_turn: float) -> bool:
        """True when the nearest known spot of the new spot's row (parallel, its centre within
        half a spot depth across the row, `row_reach_m` along it) faces the other way."""
        centre, direction = outline.mean(axis=0), _direction(outline)
        best = None
        for track in self._tracks.values():
            points = track.points()
            other = _direction(points)
            along = float(direction @ other)
            if abs(along) < cos_turn:
                continue
            offset = centre - points.mean(axis=0)
            depth = float(np.linalg.norm((points[2] + points[3]) / 2 - (points[0] + points[1]) / 2))
            across_row = abs(float(offset @ other))
            along_row = abs(float(offset @ np.array([-other[1], other[0]])))
            if across_row <= depth / 2 and along_row <= self.config.row_reach_m:
                if best is None or along_row < best[0]:
                    best = (along_row, along < 0)
        return best is not None and best[1]


def proper_outline(outline, min_angle_deg: float = 30.0) -> bool:
    """True when a 4x2 outline (pixels or metres) is a convex quadrilateral with every corner's
    angle within `min_angle_deg` of straight and flat, as a spot's (herringbone ones
    included); False for one folded or collapsed onto a line (two of its corners at one place),
    which is no spot and would map its corners a second time."""
    points = np.asarray(outline, dtype=np.float64).reshape(4, 2)
    edges = np.roll(points, -1, axis=0) - points
    lengths = np.linalg.norm(edges, axis=1)
    if not np.all(lengths > 1e-9):
        return False
    incoming, outgoing = np.roll(edges, 1, axis=0), edges
    cross = incoming[:, 0] * outgoing[:, 1] - incoming[:, 1] * outgoing[:, 0]
    sines = cross / (np.roll(lengths, 1) * lengths)
    floor = math.sin(math.radians(min_angle_deg))
    return bool(np.all(sines >= floor) or np.all(sines <= -floor))


def merge_same_spot(tracked: Sequence[TrackedSpot]) -> list[TrackedSpot]:
    """One TrackedSpot per id, in the order ids first appear: the detections of one spot
    joined, each corner seen in several at the mean of its pixels, the first's outline."""
    groups: dict[int, list[TrackedSpot]] = {}
    for t in tracked:
        groups.setdefault(t.spot_id, []).append(t)
    out = []
    for spot_id, group in groups.items():
        if len(group) == 1:
            out.append(group[0])
            continue
        pixels: dict[int, list[np.ndarray]] = {}
        for t in group:
            for c, p in zip(t.spot.corner_index, t.spot.corners_px):
                pixels.setdefault(int(c), []).append(np.asarray(p, dtype=np.float64))
        index = tuple(sorted(pixels))
        first = group[0]
        spot = DetectedSpot(index, np.array([np.mean(pixels[c], axis=0) for c in index]), first.spot.outline_px,
                            max(t.spot.separators for t in group))
        out.append(TrackedSpot(spot_id, spot, first.turned))
    return out


def match_to_map(corners_m: np.ndarray, corner_index: Sequence[int], known_m: np.ndarray,
                 known_corner: np.ndarray, tolerance_m: float) -> list[int | None]:
    """For each of one detection's corners (Kx2 plane metres, numbered as detected), the
    row of `known_m` (Nx2, numbered `known_corner`) it is: the nearest known corner of its
    number within `tolerance_m`, None without one. The spot is tried as read and turned
    round (`turned_round`); the reading that matches more corners (then the nearer) wins."""
    points = np.asarray(corners_m, dtype=np.float64).reshape(-1, 2)
    known = np.asarray(known_m, dtype=np.float64).reshape(-1, 2)
    numbers = np.asarray(known_corner)
    best: tuple[tuple[int, float], list[int | None]] | None = None
    for index in (tuple(corner_index), turned_round(corner_index)):
        rows: list[int | None] = []
        total = 0.0
        for c, p in zip(index, points):
            distance = np.linalg.norm(known - p, axis=1) if len(known) else np.zeros(0)
            distance[numbers != c] = np.inf
            k = int(np.argmin(distance)) if len(distance) else -1
            if k >= 0 and distance[k] <= tolerance_m:
                rows.append(k)
                total += float(distance[k])
            else:
                rows.append(None)
        score = (sum(r is not None for r in rows), -total)
        if best is None or score > best[0]:
            best = (score, rows)
    return best[1]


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
