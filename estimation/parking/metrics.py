"""Parking metrics against the simulator's truth: the parking thesis's Table 3.1
and what it leaves out (numpy and scipy only).

Distances (the thesis's measure): every estimated distance row (frame, spot id,
corner) is joined to the truth corner its map corner matched (below) and the
truth vehicle origin of that frame; the error is estimate minus truth, metres.
Per bin of the TRUE distance (half-open [lo, hi): 0-2 m, 2-10 m, 0-10 m):

- MAE, the mean absolute error;
- MAE + 1 sigma: the MAE plus one standard deviation of the absolute errors
  (sample standard deviation, n - 1, as a spreadsheet's STDEV), the thesis's
  bound that most errors stay under;
- RMS of the errors;
- ARE, the mean absolute relative error |e| / d_true, in per cent.

Corner matching: the tool's spot ids are its own, so its map corners
(spots.csv) are matched to the truth's one to one by position: Hungarian
assignment (scipy.optimize.linear_sum_assignment) of the distances, after a
rigid 2-D alignment of the maps found from a first, loosely gated assignment
(the estimated map frame carries the error of the car's first pose, a yaw of a
degree moves a corner 10 m away by 17 cm, while neighbouring spots' corners
lie a line width, ~0.1 m, apart). A pair is a match when the aligned corners
lie within `tolerance_m`. The map error is reported in the map frame of the
contract (raw) and after the alignment (the map's shape).

Recall and precision: per frame, the truth corners visible in it (in the image,
not hidden by a car: truth/spot_visibility.csv) against the distance rows of
that frame whose corner matched; pooled over the frames with at least one row
(frame_coverage says how many frames those are). And for the map: matched
corners over the estimated corners (precision) and over the truth corners
visible in some frame (recall).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np
from scipy.optimize import linear_sum_assignment

from skygraph.estimation.metrics import ErrorStats, error_stats

#: The thesis's Table 3.1 bins of the true distance, metres, half-open [lo, hi).
DISTANCE_BINS_M = ((0.0, 2.0), (2.0, 10.0), (0.0, 10.0))
#: The thesis's own figures over 0-10 m (pixel-per-centimetre scale method).
THESIS_TABLE_3_1 = {"lo_m": 0.0, "hi_m": 10.0, "mae_m": 0.0284, "mae_plus_1sigma_m": 0.0486, "rms_m": 0.0348,
                    "are_pct": 0.61}
DEFAULT_TOLERANCE_M = 0.10
"""A corner within 10 cm of the truth (after alignment) is a match: under a
line width from the neighbour's corner."""
PROFILE_BIN_M = 0.20
_COARSE_GATE_M = 1.0
_BIG = 1e9


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _to_dict(obj) -> dict:
    out = {}
    for f in fields(obj):
        value = getattr(obj, f.name)
        if hasattr(value, "to_dict"):
            out[f.name] = value.to_dict()
        elif isinstance(value, tuple) and value and hasattr(value[0], "to_dict"):
            out[f.name] = [v.to_dict() for v in value]
        else:
            out[f.name] = _clean(value)
    return out


# --------------------------------------------------------------------------------------
# Inputs: the files as arrays


def _array(value, dtype, name: str, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    array = np.array(value, dtype=dtype).reshape((-1, *shape_tail))
    array.setflags(write=False)
    return array


def _same_length(obj, names) -> None:
    lengths = {name: len(getattr(obj, name)) for name in names}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"columns: expected equal lengths, got {lengths}")


@dataclass(frozen=True)
class SpotTable:
    """spots.csv: spot_id, corner, x, y (map frame, metres)."""

    spot_id: np.ndarray
    corner: np.ndarray
    xy: np.ndarray
    """Nx2."""

    def __post_init__(self):
        object.__setattr__(self, "spot_id", _array(self.spot_id, np.int64, "spot_id"))
        object.__setattr__(self, "corner", _array(self.corner, np.int64, "corner"))
        object.__setattr__(self, "xy", _array(self.xy, np.float64, "xy", (2,)))
        _same_length(self, ("spot_id", "corner", "xy"))
        keys = list(zip(self.spot_id.tolist(), self.corner.tolist()))
        if len(set(keys)) != len(keys):
            raise ValueError("spots: expected each (spot_id, corner) once")

    def __len__(self) -> int:
        return len(self.spot_id)

    def index(self) -> dict[tuple[int, int], int]:
        return {(int(s), int(c)): i for i, (s, c) in enumerate(zip(self.spot_id, self.corner))}


@dataclass(frozen=True)
class VehicleTable:
    """vehicle.csv: frame, x, y, yaw (map frame; metres, radians)."""

    frame: np.ndarray
    xy: np.ndarray
    yaw_rad: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "frame", _array(self.frame, np.int64, "frame"))
        object.__setattr__(self, "xy", _array(self.xy, np.float64, "xy", (2,)))
        object.__setattr__(self, "yaw_rad", _array(self.yaw_rad, np.float64, "yaw"))
        _same_length(self, ("frame", "xy", "yaw_rad"))
        values, counts = np.unique(self.frame, return_counts=True)
        if np.any(counts > 1):
            raise ValueError(f"vehicle: frame {int(values[counts > 1][0])} appears more than once")


@dataclass(frozen=True)
class DistanceTable:
    """distances.csv: frame, spot_id, corner, distance, std (metres; std NaN when unknown)."""

    frame: np.ndarray
    spot_id: np.ndarray
    corner: np.ndarray
    distance_m: np.ndarray
    std_m: np.ndarray

    def __post_init__(self):
        for name, dtype in (("frame", np.int64), ("spot_id", np.int64), ("corner", np.int64),
                            ("distance_m", np.float64), ("std_m", np.float64)):
            object.__setattr__(self, name, _array(getattr(self, name), dtype, name))
        _same_length(self, ("frame", "spot_id", "corner", "distance_m", "std_m"))

    def __len__(self) -> int:
        return len(self.frame)


@dataclass(frozen=True)
class VisibilityTable:
    """spot_visibility.csv: frame, spot_id, corner, visible (0/1), truth ids."""

    frame: np.ndarray
    spot_id: np.ndarray
    corner: np.ndarray
    visible: np.ndarray

    def __post_init__(self):
        for name, dtype in (("frame", np.int64), ("spot_id", np.int64), ("corner", np.int64), ("visible", bool)):
            object.__setattr__(self, name, _array(getattr(self, name), dtype, name))
        _same_length(self, ("frame", "spot_id", "corner", "visible"))


# --------------------------------------------------------------------------------------
# Distance statistics


@dataclass(frozen=True)
class DistanceBin:
    """Table 3.1's figures over one bin of the true distance; NaN when n is 0."""

    lo_m: float
    hi_m: float
    n: int
    mae_m: float
    mae_plus_1sigma_m: float
    """MAE + the sample standard deviation of |e|."""
    rms_m: float
    are_pct: float
    """Mean |e| / d_true, per cent."""
    mean_signed_m: float
    """Mean of e (estimate minus truth): a scale error shows here."""
    max_abs_m: float
    within_1sigma: float
    """Share of |e| <= the stated std (0.683 when calibrated); NaN without std."""
    within_2sigma: float

    def to_dict(self) -> dict:
        return _clean(asdict(self))


def distance_bin(errors_m, true_m, lo_m: float, hi_m: float, std_m=None) -> DistanceBin:
    """The figures of the rows whose true distance lies in [lo_m, hi_m)."""
    e = np.asarray(errors_m, dtype=float).ravel()
    d = np.asarray(true_m, dtype=float).ravel()
    s = np.full_like(e, np.nan) if std_m is None else np.asarray(std_m, dtype=float).ravel()
    if not len(e) == len(d) == len(s):
        raise ValueError(f"errors, true distances and std: expected equal lengths, got {len(e)}, {len(d)}, {len(s)}")
    inside = (d >= lo_m) & (d < hi_m) & np.isfinite(e)
    e, d, s = e[inside], d[inside], s[inside]
    nan = float("nan")
    if e.size == 0:
        return DistanceBin(float(lo_m), float(hi_m), 0, nan, nan, nan, nan, nan, nan, nan, nan)
    absolute = np.abs(e)
    mae = float(np.mean(absolute))
    spread = float(np.std(absolute, ddof=1)) if e.size > 1 else 0.0
    positive = d > 0
    calibration = distance_calibration(e, s)
    return DistanceBin(
        lo_m=float(lo_m), hi_m=float(hi_m), n=int(e.size), mae_m=mae, mae_plus_1sigma_m=mae + spread,
        rms_m=float(np.sqrt(np.mean(e**2))),
        are_pct=float(100 * np.mean(absolute[positive] / d[positive])) if np.any(positive) else nan,
        mean_signed_m=float(np.mean(e)), max_abs_m=float(np.max(absolute)),
        within_1sigma=calibration.within_1sigma, within_2sigma=calibration.within_2sigma,
    )


def distance_table(errors_m, true_m, std_m=None, bins=DISTANCE_BINS_M) -> tuple[DistanceBin, ...]:
    return tuple(distance_bin(errors_m, true_m, lo, hi, std_m) for lo, hi in bins)


@dataclass(frozen=True)
class DistanceCalibration:
    """How often the stated 1-sigma of a distance contains its error."""

    n: int
    """Rows with a finite std > 0."""
    within_1sigma: float
    """Share of |e| <= std: 0.683 (skygraph.estimation.metrics.P_1SIGMA) when honest."""
    within_2sigma: float
    """Share of |e| <= 2 std: 0.954 when honest."""

    def to_dict(self) -> dict:
        return _clean(asdict(self))


def distance_calibration(errors_m, std_m) -> DistanceCalibration:
    e = np.asarray(errors_m, dtype=float).ravel()
    s = np.asarray(std_m, dtype=float).ravel()
    usable = np.isfinite(e) & np.isfinite(s) & (s > 0)
    if not np.any(usable):
        return DistanceCalibration(0, float("nan"), float("nan"))
    z = np.abs(e[usable]) / s[usable]
    return DistanceCalibration(int(np.sum(usable)), float(np.mean(z <= 1)), float(np.mean(z <= 2)))


@dataclass(frozen=True)
class ProfileBin:
    """Signed error in one bin of the true distance (the thesis's Figures 3.3-3.7)."""

    lo_m: float
    hi_m: float
    n: int
    mean_m: float
    std_m: float
    """Sample standard deviation of e (NaN below two rows)."""
    rms_m: float

    def to_dict(self) -> dict:
        return _clean(asdict(self))


def signed_error_profile(errors_m, true_m, bin_m: float = PROFILE_BIN_M, max_m: float | None = None) -> tuple[ProfileBin, ...]:
    """Bins of `bin_m` from 0 to max_m (default: past the largest true distance); bins
    without rows are left out."""
    if not bin_m > 0:
        raise ValueError(f"bin_m: expected > 0 metres, got {bin_m}")
    e = np.asarray(errors_m, dtype=float).ravel()
    d = np.asarray(true_m, dtype=float).ravel()
    ok = np.isfinite(e) & np.isfinite(d) & (d >= 0)
    e, d = e[ok], d[ok]
    if max_m is None:
        max_m = float(np.max(d)) + bin_m if d.size else 0.0
    count = int(math.ceil(max_m / bin_m - 1e-9))
    index = np.floor(d / bin_m).astype(np.int64)
    out = []
    for b in range(count):
        chosen = e[index == b]
        if chosen.size == 0:
            continue
        out.append(ProfileBin(
            round(b * bin_m, 9), round((b + 1) * bin_m, 9), int(chosen.size), float(np.mean(chosen)),
            float(np.std(chosen, ddof=1)) if chosen.size > 1 else float("nan"), float(np.sqrt(np.mean(chosen**2))),
        ))
    return tuple(out)


# --------------------------------------------------------------------------------------
# Matching the tool's corners to the truth's


@dataclass(frozen=True)
class CornerMatch:
    """One-to-one pairs of estimated and truth corners (row indices of the tables)."""

    estimate_index: np.ndarray
    truth_index: np.ndarray
    distance_m: np.ndarray
    """Between the pair after the alignment."""
    map_R: np.ndarray
    """2x2 rotation and translation `map_t` of the alignment: truth ~ R est + t."""
    map_t: np.ndarray

    def truth_of(self) -> dict[int, int]:
        return dict(zip(self.estimate_index.tolist(), self.truth_index.tolist()))


def _assign(a: np.ndarray, b: np.ndarray, gate_m: float) -> tuple[np.ndarray, np.ndarray]:
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    gated = np.where(cost <= gate_m, cost, _BIG)
    rows, cols = linear_sum_assignment(gated)
    keep = cost[rows, cols] <= gate_m
    return rows[keep], cols[keep]


def rigid_2d(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R source + t - target|^2 (Kabsch, no reflection)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((source - mu_s).T @ (target - mu_t))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    R = vt.T @ np.diag([1.0, d]) @ u.T
    return R, mu_t - R @ mu_s


def match_corners(estimate_xy, truth_xy, tolerance_m: float = DEFAULT_TOLERANCE_M, align: bool = True) -> CornerMatch:
    """Hungarian matching of estimated to truth corners (Nx2, Mx2, same frame up to the
    estimate's gauge error): a first assignment gated at 1 m fits a rigid 2-D
    alignment (align=False: none), then the aligned corners are assigned again, and
    pairs within tolerance_m kept; twice, so the alignment rests on good pairs."""
    est = np.asarray(estimate_xy, dtype=float).reshape(-1, 2)
    truth = np.asarray(truth_xy, dtype=float).reshape(-1, 2)
    if not tolerance_m > 0:
        raise ValueError(f"tolerance_m: expected > 0 metres, got {tolerance_m}")
    R, t = np.eye(2), np.zeros(2)
    gate = max(_COARSE_GATE_M, tolerance_m)
    for _ in range(3 if align else 0):
        rows, cols = _assign(est @ R.T + t, truth, gate)
        if len(rows) < 3:
            break
        R, t = rigid_2d(est[rows], truth[cols])
        gate = max(tolerance_m, 0.5 * gate)
    aligned = est @ R.T + t
    rows, cols = _assign(aligned, truth, tolerance_m)
    return CornerMatch(rows, cols, np.linalg.norm(aligned[rows] - truth[cols], axis=1), R, t)


# --------------------------------------------------------------------------------------
# The whole evaluation


@dataclass(frozen=True)
class MapMetrics:
    n_estimated: int
    """Corners in the estimate's spots.csv."""
    n_truth: int
    """Truth corners visible in some frame (all truth corners without visibility)."""
    n_matched: int
    """Estimated corners matched to a truth corner (visible or not)."""
    n_recalled: int
    """Truth corners of n_truth with a match."""
    precision: float
    """n_matched / n_estimated."""
    recall: float
    """n_recalled / n_truth."""
    error: ErrorStats
    """|estimate - truth| of matched corners in the contract's map frame, metres."""
    aligned_error: ErrorStats
    """The same after the rigid 2-D alignment: the map's shape, without the gauge's error."""
    alignment_yaw_deg: float
    """Rotation of that alignment: the error of the map frame's heading."""
    alignment_shift_m: float

    def to_dict(self) -> dict:
        return _to_dict(self)


@dataclass(frozen=True)
class DetectionMetrics:
    """Per-frame corner recall and precision of the distance rows."""

    frames_with_rows: int
    frames_truth: int
    frame_coverage: float
    """frames_with_rows / frames_truth."""
    truth_visible: int
    """Visible truth corners, summed over the frames with rows."""
    recalled: int
    """Of those, corners with a matched distance row in the frame."""
    rows: int
    rows_matched: int
    """Rows whose corner matched a truth corner."""
    recall: float
    precision: float

    def to_dict(self) -> dict:
        return _to_dict(self)


@dataclass(frozen=True)
class VehicleMetrics:
    n: int
    position: ErrorStats
    """Vehicle origin error, metres."""
    yaw_deg: ErrorStats
    """|yaw error|, degrees."""

    def to_dict(self) -> dict:
        return _to_dict(self)


@dataclass(frozen=True)
class ParkingMetrics:
    table: tuple[DistanceBin, ...]
    """Table 3.1: 0-2 m, 2-10 m, 0-10 m."""
    calibration: DistanceCalibration
    """Over every evaluated row."""
    profile: tuple[ProfileBin, ...]
    """Signed error per 20 cm of true distance."""
    map: MapMetrics
    detection: DetectionMetrics
    vehicle: VehicleMetrics | None
    rows_evaluated: int
    rows_unmatched: int
    """Distance rows whose corner matched no truth corner, or whose frame has no truth."""
    tolerance_m: float

    def to_dict(self) -> dict:
        out = _to_dict(self)
        out["thesis_table_3_1"] = dict(THESIS_TABLE_3_1)
        return out


def evaluate_parking(
    estimate_spots: SpotTable,
    estimate_distances: DistanceTable,
    truth_spots: SpotTable,
    truth_vehicle: VehicleTable,
    truth_visibility: VisibilityTable | None = None,
    estimate_vehicle: VehicleTable | None = None,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
) -> ParkingMetrics:
    """Every parking metric of one run (see the module docstring)."""
    truth_index = truth_spots.index()
    if truth_visibility is not None:
        seen = {(int(s), int(c)) for s, c, v in zip(truth_visibility.spot_id, truth_visibility.corner,
                                                      truth_visibility.visible) if v}
        candidates = np.array(sorted(truth_index[k] for k in seen if k in truth_index), dtype=np.int64)
    else:
        candidates = np.arange(len(truth_spots))
    # Match against every truth corner (a corner never visible can still be mapped
    # right, from its rays before a car hid it); recall counts the visible ones.
    match = match_corners(estimate_spots.xy, truth_spots.xy, tolerance_m)
    truth_of = match.truth_of()
    map_metrics = _map_metrics(estimate_spots, truth_spots, match, candidates)

    # Distance rows -> truth distances.
    estimate_index = estimate_spots.index()
    truth_frames = {int(f): i for i, f in enumerate(truth_vehicle.frame)}
    corner_rows = np.array([estimate_index.get((int(s), int(c)), -1)
                            for s, c in zip(estimate_distances.spot_id, estimate_distances.corner)], dtype=np.int64)
    truth_rows = np.array([truth_of.get(int(i), -1) for i in corner_rows], dtype=np.int64)
    frame_rows = np.array([truth_frames.get(int(f), -1) for f in estimate_distances.frame], dtype=np.int64)
    usable = (truth_rows >= 0) & (frame_rows >= 0)
    true_distance = np.linalg.norm(truth_spots.xy[truth_rows[usable]] - truth_vehicle.xy[frame_rows[usable]], axis=1)
    errors = estimate_distances.distance_m[usable] - true_distance
    std = estimate_distances.std_m[usable]

    return ParkingMetrics(
        table=distance_table(errors, true_distance, std),
        calibration=distance_calibration(errors, std),
        profile=signed_error_profile(errors, true_distance),
        map=map_metrics,
        detection=_detection(estimate_distances, truth_rows, truth_spots, truth_vehicle, truth_visibility),
        vehicle=None if estimate_vehicle is None else vehicle_metrics(estimate_vehicle, truth_vehicle),
        rows_evaluated=int(np.sum(usable)),
        rows_unmatched=int(np.sum(~usable)),
        tolerance_m=float(tolerance_m),
    )


def _map_metrics(estimate: SpotTable, truth: SpotTable, match: CornerMatch, candidates: np.ndarray) -> MapMetrics:
    raw = np.linalg.norm(estimate.xy[match.estimate_index] - truth.xy[match.truth_index], axis=1)
    recalled = np.isin(candidates, match.truth_index)
    n_matched = len(match.estimate_index)
    return MapMetrics(
        n_estimated=len(estimate), n_truth=len(candidates), n_matched=n_matched, n_recalled=int(np.sum(recalled)),
        precision=n_matched / len(estimate) if len(estimate) else float("nan"),
        recall=float(np.mean(recalled)) if len(candidates) else float("nan"),
        error=error_stats(raw), aligned_error=error_stats(match.distance_m),
        alignment_yaw_deg=float(np.degrees(np.arctan2(match.map_R[1, 0], match.map_R[0, 0]))),
        alignment_shift_m=float(np.linalg.norm(match.map_t)),
    )


def _detection(distances: DistanceTable, truth_rows: np.ndarray, truth_spots: SpotTable, truth_vehicle: VehicleTable,
               visibility: VisibilityTable | None) -> DetectionMetrics:
    frames = np.unique(distances.frame)
    matched = truth_rows >= 0
    truth_index = truth_spots.index()
    visible: dict[int, set[int]] = {}
    if visibility is not None:
        for f, s, c, v in zip(visibility.frame, visibility.spot_id, visibility.corner, visibility.visible):
            if v and (int(s), int(c)) in truth_index:
                visible.setdefault(int(f), set()).add(truth_index[(int(s), int(c))])
    else:  # every truth corner counts as visible in every frame
        every = set(range(len(truth_spots)))
        visible = {int(f): every for f in truth_vehicle.frame}
    found: dict[int, set[int]] = {}
    for f, t in zip(distances.frame[matched], truth_rows[matched]):
        found.setdefault(int(f), set()).add(int(t))
    truth_visible = sum(len(visible.get(int(f), ())) for f in frames)
    recalled = sum(len(visible.get(int(f), set()) & found.get(int(f), set())) for f in frames)
    frames_truth = len(truth_vehicle.frame)
    return DetectionMetrics(
        frames_with_rows=len(frames), frames_truth=frames_truth,
        frame_coverage=len(frames) / frames_truth if frames_truth else float("nan"),
        truth_visible=truth_visible, recalled=recalled, rows=len(distances), rows_matched=int(np.sum(matched)),
        recall=recalled / truth_visible if truth_visible else float("nan"),
        precision=float(np.mean(matched)) if len(distances) else float("nan"),
    )


def vehicle_metrics(estimate: VehicleTable, truth: VehicleTable) -> VehicleMetrics:
    _, est_idx, truth_idx = np.intersect1d(estimate.frame, truth.frame, assume_unique=True, return_indices=True)
    position = np.linalg.norm(estimate.xy[est_idx] - truth.xy[truth_idx], axis=1)
    yaw = np.angle(np.exp(1j * (estimate.yaw_rad[est_idx] - truth.yaw_rad[truth_idx])))
    return VehicleMetrics(int(len(est_idx)), error_stats(position), error_stats(np.degrees(np.abs(yaw))))

