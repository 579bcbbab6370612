"""Spot maps of several flights over one lot merged into one (`skygraph merge`).

    merged = merge_spot_maps([SpotMap.of("a", ids, corners, xy, frames), ...])

Each flight's map (skygraph park's spots.csv) has its own frame (the vehicle
origin in that flight's first frame) and its own spot ids. The first map given
is the reference: the merged map is in its frame and keeps its ids.

1. Coarse: a lot is a lattice of identical spots, so no feature tells one spot
   from its neighbour; every pairing of a spot of the map with a spot already
   merged (through the corners both have, by corner number, which also fixes
   the facing of the row) is a rigid 2-D hypothesis, scored by the corners it
   brings within `gate_m` of a merged corner of the same number (ties: the
   smaller residual). The map's own extent decides between lattice shifts: the
   shift that overlaps most wins; where another pose pairs nearly as many
   (within a spot's four corners) the alignment says it is ambiguous, and a
   rough pose of the map (a hint: GNSS, where the car started) settles it.
2. Fine: open3d's point-to-point ICP (o3d.pipelines.registration) on the
   corners as points on z = 0, from the coarse hypothesis, correspondences
   within `gate_m`; the result is held planar (its yaw and x, y).
3. Ids: corners paired one to one with merged corners of the same number
   (Hungarian, within `gate_m`); a spot takes the merged id most of its paired
   corners have, a spot with none gets a new id (above every id so far), so
   spots seen by one flight only are kept.
4. Joint refinement: the maps' poses and the merged corners together, by
   alternating least squares (generalised Procrustes): each merged corner the
   mean of its maps' corners weighted by frames seen, then each map's pose (but
   the reference's, the gauge) the weighted rigid fit of its corners to them.

open3d is imported only when a merge runs (about 1.2 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class SpotMap:
    """One flight's spot corners in its own map frame."""

    name: str
    spot_id: np.ndarray
    corner: np.ndarray
    """0..3 (skygraph.frontend.types.SpotObservation's numbering)."""
    xy: np.ndarray
    """Nx2 metres."""
    frames_seen: np.ndarray
    """Weight of each corner: the frames that saw it (>= 1)."""

    def __post_init__(self):
        n = len(np.ravel(self.spot_id))
        for name, dtype in (("spot_id", np.int64), ("corner", np.int64), ("frames_seen", np.float64)):
            value = np.array(getattr(self, name), dtype=dtype).ravel()
            if len(value) != n:
                raise ValueError(f"{self.name}: {name}: expected {n} rows, got {len(value)}")
            object.__setattr__(self, name, value)
        xy = np.array(self.xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) != n or not np.all(np.isfinite(xy)):
            raise ValueError(f"{self.name}: xy: expected {n} finite rows of x, y")
        object.__setattr__(self, "xy", xy)
        if np.any((self.corner < 0) | (self.corner > 3)):
            raise ValueError(f"{self.name}: corner: expected 0..3")
        if len(set(zip(self.spot_id.tolist(), self.corner.tolist()))) != n:
            raise ValueError(f"{self.name}: expected each (spot_id, corner) once")
        object.__setattr__(self, "frames_seen", np.maximum(self.frames_seen, 1.0))

    def __len__(self) -> int:
        return len(self.spot_id)


@dataclass(frozen=True)
class MergeOptions:
    gate_m: float = 0.25
    """Corners this close (after alignment, same corner number) are the same corner:
    well under the 2.5 m lattice, well over a flight's map error."""
    min_common_corners: int = 6
    """A map sharing fewer corners with the merged map is not merged (no overlap)."""
    icp_iterations: int = 50
    refine_iterations: int = 20

    def __post_init__(self):
        if not (self.gate_m > 0 and math.isfinite(self.gate_m)):
            raise ValueError(f"gate_m: expected a distance > 0 metres, got {self.gate_m}")
        if self.min_common_corners < 3:
            raise ValueError(f"min_common_corners: expected at least 3, got {self.min_common_corners}")


@dataclass(frozen=True)
class MapAlignment:
    """Where one input map went."""

    name: str
    merged_T_map: np.ndarray
    """3x3 planar transform, the map's frame to the merged (reference) frame."""
    common_corners: int
    """Its corners paired with corners of other maps."""
    rms_m: float
    """RMS distance of those corners from the merged corners after the joint refinement."""
    id_map: dict[int, int]
    """The map's spot id -> the merged id."""
    merged: bool = True
    reason: str = ""
    coarse_corners: int = 0
    """Corners the chosen coarse hypothesis paired."""
    runner_up_corners: int = 0
    """Corners the best coarse hypothesis of another pose paired. Within one spot's four
    corners of `coarse_corners`, the lot's symmetry (a shift along the lattice, a half
    turn of two facing rows) leaves the registration ambiguous: corners alone cannot
    tell a spot not seen from a spot not there."""
    reference: bool = False
    """The first map: the merged frame is its own, so it is never registered."""

    @property
    def ambiguous(self) -> bool:
        """Registered, and another pose pairs nearly as many corners (never the reference)."""
        return self.merged and not self.reference and self.runner_up_corners > self.coarse_corners - 4

    @property
    def x_m(self) -> float:
        return float(self.merged_T_map[0, 2])

    @property
    def y_m(self) -> float:
        return float(self.merged_T_map[1, 2])

    @property
    def yaw_rad(self) -> float:
        return float(math.atan2(self.merged_T_map[1, 0], self.merged_T_map[0, 0]))


@dataclass(frozen=True)
class MergedMap:
    spot_id: np.ndarray
    corner: np.ndarray
    xy: np.ndarray
    """Nx2 metres, the reference map's frame."""
    frames_seen: np.ndarray
    """Frames over every merged map."""
    maps_seen: np.ndarray
    """How many maps saw the corner."""
    alignments: tuple[MapAlignment, ...] = field(default_factory=tuple)

    def __len__(self) -> int:
        return len(self.spot_id)


def planar(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def apply(T: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return np.asarray(xy) @ T[:2, :2].T + T[:2, 2]


def fit_rigid_2d(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """3x3 rigid transform taking `source` points onto `target` (weighted Kabsch)."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ms, mt = w @ source, w @ target
    H = ((source - ms) * w[:, None]).T @ (target - mt)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(3)
    T[:2, :2], T[:2, 2] = R, mt - R @ ms
    return T


def _pairs(xy_a: np.ndarray, corner_a: np.ndarray, xy_b: np.ndarray, corner_b: np.ndarray,
           gate_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs (indices into a, b) of corners of the same number within gate_m."""
    from scipy.optimize import linear_sum_assignment

    if not len(xy_a) or not len(xy_b):
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    cost = np.linalg.norm(xy_a[:, None, :] - xy_b[None, :, :], axis=2)
    cost[corner_a[:, None] != corner_b[None, :]] = 1e6
    cost[cost > gate_m] = 1e6
    rows, cols = linear_sum_assignment(cost)
    keep = cost[rows, cols] <= gate_m
    return rows[keep], cols[keep]


def _coarse(merged_xy, merged_corner, merged_spot, m: SpotMap, gate_m: float, hint: np.ndarray | None = None,
            hint_m: float = 3.0, hint_rad: float = math.radians(30.0)):
    """The best spot-to-spot hypothesis: (merged_T_map, corners it brings within the gate,
    their rms, the most corners any hypothesis of another pose brings). With a `hint`
    (a rough merged_T_map), only hypotheses within hint_m and hint_rad of it count."""
    by_merged: dict[int, dict[int, np.ndarray]] = {}
    for s, c, p in zip(merged_spot, merged_corner, merged_xy):
        by_merged.setdefault(int(s), {})[int(c)] = p
    by_map: dict[int, dict[int, np.ndarray]] = {}
    for s, c, p in zip(m.spot_id, m.corner, m.xy):
        by_map.setdefault(int(s), {})[int(c)] = p
    hypotheses = []
    for spot_b, corners_b in by_map.items():
        for spot_a, corners_a in by_merged.items():
            common = sorted(set(corners_a) & set(corners_b))
            if len(common) < 2:
                continue
            T = fit_rigid_2d(np.array([corners_b[c] for c in common]), np.array([corners_a[c] for c in common]))
            if hint is not None and not _near(T, hint, hint_m, hint_rad):
                continue
            moved = apply(T, m.xy)
            d = np.linalg.norm(moved[:, None, :] - merged_xy[None, :, :], axis=2)
            d[m.corner[:, None] != merged_corner[None, :]] = np.inf
            nearest = d.min(axis=1)
            inside = nearest <= gate_m
            n = int(inside.sum())
            rms = float(np.sqrt(np.mean(nearest[inside] ** 2))) if n else float("inf")
            hypotheses.append((T, n, rms))
    if not hypotheses:
        return None
    best = max(hypotheses, key=lambda h: (h[1], -h[2]))
    others = [h[1] for h in hypotheses if not _same_pose(h[0], best[0], gate_m)]
    return best[0], best[1], best[2], max(others, default=0)


def _turn(a: np.ndarray, b: np.ndarray) -> float:
    return abs(math.atan2(a[1, 0] * b[0, 0] - a[0, 0] * b[1, 0], a[0, 0] * b[0, 0] + a[1, 0] * b[1, 0]))


def _near(a: np.ndarray, b: np.ndarray, distance_m: float, turn_rad: float) -> bool:
    return float(np.linalg.norm(a[:2, 2] - b[:2, 2])) <= distance_m and _turn(a, b) <= turn_rad


def _same_pose(a: np.ndarray, b: np.ndarray, gate_m: float) -> bool:
    """Whether two hypotheses put the map's corners (within ~10 m) in the same place."""
    return _near(a, b, gate_m, gate_m / 10.0)


def _icp(merged_xy: np.ndarray, moved_xy: np.ndarray, gate_m: float, iterations: int) -> np.ndarray:
    """3x3 planar correction from open3d's point-to-point ICP of the moved corners onto the merged ones."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def cloud(xy):
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(np.column_stack([xy, np.zeros(len(xy))]))
        return pc

    result = reg.registration_icp(cloud(moved_xy), cloud(merged_xy), gate_m, np.eye(4),
                                  reg.TransformationEstimationPointToPoint(),
                                  reg.ICPConvergenceCriteria(max_iteration=iterations))
    T = np.asarray(result.transformation)
    # Coplanar points: the rotation is about z up to round-off; held planar.
    return planar(T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0]))


def merge_spot_maps(maps: Sequence[SpotMap], options: MergeOptions = MergeOptions(),
                    hints: Sequence[np.ndarray | None] | None = None) -> MergedMap:
    """Merge the maps (see the module docstring); the first is the reference. A map
    that overlaps the merged map too little is left out, and its alignment says why.
    `hints`: per map after the first, None or a rough merged_T_map (3x3; within 3 m and
    30 degrees, e.g. from GNSS or where the car started), which settles the lot's
    symmetries."""
    if hints is not None and len(hints) != len(maps) - 1:
        raise ValueError(f"hints: expected one per map after the first ({len(maps) - 1}), got {len(hints)}")
    if not maps:
        raise ValueError("maps: expected at least one map")
    if any(len(m) == 0 for m in maps):
        raise ValueError(f"{next(m.name for m in maps if len(m) == 0)}: no spot corners")
    reference = maps[0]
    # Merged corners: merged id, corner, and per map the index of its corner (or -1).
    merged_spot = reference.spot_id.copy()
    merged_corner = reference.corner.copy()
    members = [np.arange(len(reference))]  # members[m][k]: map m's row of merged corner k, -1 none
    poses = [np.eye(3)]
    id_maps = [{int(s): int(s) for s in np.unique(reference.spot_id)}]
    alignments_extra: dict[int, tuple[bool, str]] = {0: (True, "")}
    runner_up: dict[int, tuple[int, int]] = {}
    next_id = int(merged_spot.max()) + 1

    for index, m in enumerate(maps[1:], start=1):
        merged_xy = _merged_xy(maps, members, poses, len(merged_spot))
        hint = None if hints is None else hints[index - 1]
        coarse = _coarse(merged_xy, merged_corner, merged_spot, m, options.gate_m, hint)
        if coarse is None or coarse[1] < options.min_common_corners:
            found = 0 if coarse is None else coarse[1]
            alignments_extra[index] = (False, f"only {found} corners overlap the maps before it (need "
                                              f"{options.min_common_corners})" + (" near the hint" if hint is not None
                                                                                 else ""))
            members.append(np.full(len(merged_spot), -1))
            poses.append(np.full((3, 3), np.nan))
            id_maps.append({})
            continue
        T = coarse[0]
        runner_up[index] = (coarse[1], coarse[3])
        T = _icp(merged_xy, apply(T, m.xy), options.gate_m, options.icp_iterations) @ T
        rows, cols = _pairs(merged_xy, merged_corner, apply(T, m.xy), m.corner, options.gate_m)
        if len(rows) >= 3:  # the pairs themselves, by the corner numbers ICP does not see
            T = fit_rigid_2d(m.xy[cols], merged_xy[rows], m.frames_seen[cols])
            rows, cols = _pairs(merged_xy, merged_corner, apply(T, m.xy), m.corner, options.gate_m)
        member = np.full(len(merged_spot), -1)
        member[rows] = cols
        # Spot ids by majority of paired corners.
        votes: dict[int, dict[int, int]] = {}
        for r, c in zip(rows, cols):
            votes.setdefault(int(m.spot_id[c]), {}).setdefault(int(merged_spot[r]), 0)
            votes[int(m.spot_id[c])][int(merged_spot[r])] += 1
        id_map = {}
        for s in np.unique(m.spot_id):
            if int(s) in votes:
                id_map[int(s)] = max(votes[int(s)].items(), key=lambda kv: (kv[1], -kv[0]))[0]
            else:
                id_map[int(s)] = next_id
                next_id += 1
        # Corners not paired: new merged corners (of a known or a new spot).
        taken = {(int(merged_spot[k]), int(merged_corner[k])) for k in range(len(merged_spot))}
        paired = set(cols.tolist())
        new_rows = []
        for j in range(len(m)):
            if j in paired:
                continue
            key = (id_map[int(m.spot_id[j])], int(m.corner[j]))
            if key in taken:  # its spot's corner is already another corner: leave it out
                continue
            taken.add(key)
            new_rows.append((j, key))
        if new_rows:
            merged_spot = np.concatenate([merged_spot, [k[0] for _, k in new_rows]])
            merged_corner = np.concatenate([merged_corner, [k[1] for _, k in new_rows]])
            members = [np.concatenate([mm, np.full(len(new_rows), -1)]) for mm in members]
            member = np.concatenate([member, [j for j, _ in new_rows]])
        members.append(member)
        poses.append(T)
        id_maps.append(id_map)
        alignments_extra[index] = (True, "")

    poses = _refine(maps, members, poses, options.refine_iterations)
    xy = _merged_xy(maps, members, poses, len(merged_spot))
    frames = np.zeros(len(merged_spot))
    seen = np.zeros(len(merged_spot), dtype=np.int64)
    alignments = []
    for m, member in zip(maps, members):
        has = member >= 0
        frames[has] += m.frames_seen[member[has]]
        seen[has] += 1
    for i, (m, member, T) in enumerate(zip(maps, members, poses)):
        ok, reason = alignments_extra[i]
        has = (member >= 0) & (seen >= 2)
        residual = np.linalg.norm(apply(T, m.xy[member[has]]) - xy[has], axis=1) if ok and has.any() else np.zeros(0)
        alignments.append(MapAlignment(m.name, T, int(has.sum()),
                                       float(np.sqrt(np.mean(residual ** 2))) if len(residual) else float("nan"),
                                       id_maps[i], ok, reason, *runner_up.get(i, (0, 0)), reference=i == 0))
    order = np.lexsort((merged_corner, merged_spot))
    return MergedMap(merged_spot[order], merged_corner[order], xy[order], frames[order], seen[order], tuple(alignments))


def _merged_xy(maps, members, poses, n: int) -> np.ndarray:
    """Each merged corner: the frames-weighted mean of its maps' corners, in the reference frame."""
    total = np.zeros((n, 2))
    weight = np.zeros(n)
    for m, member, T in zip(maps, members, poses):
        has = member >= 0
        if not has.any() or not np.all(np.isfinite(T)):
            continue
        w = m.frames_seen[member[has]]
        total[has] += w[:, None] * apply(T, m.xy[member[has]])
        weight[has] += w
    return total / np.maximum(weight, 1e-12)[:, None]


def _refine(maps, members, poses, iterations: int) -> list[np.ndarray]:
    """Generalised Procrustes: merged corners and the maps' poses in turn (the reference held)."""
    poses = list(poses)
    for _ in range(iterations):
        xy = _merged_xy(maps, members, poses, len(members[0]))
        moved = 0.0
        for i in range(1, len(maps)):
            member = members[i]
            shared = member >= 0
            # Only corners some other map saw hold the pose.
            others = np.zeros(len(member), dtype=bool)
            for j, other in enumerate(members):
                if j != i and np.all(np.isfinite(poses[j])):
                    others |= other >= 0
            shared &= others
            if shared.sum() < 3 or not np.all(np.isfinite(poses[i])):
                continue
            T = fit_rigid_2d(maps[i].xy[member[shared]], xy[shared], maps[i].frames_seen[member[shared]])
            moved = max(moved, float(np.abs(T - poses[i]).max()))
            poses[i] = T
        if moved < 1e-9:
            break
    return poses
