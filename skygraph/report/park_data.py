"""What the parking report shows, read from a `skygraph park` output directory
(spots.csv, vehicle.csv, distances.csv, summary.json) and, when there is one,
the parking truth of `skygraph simulate parking` (truth/spots.csv, vehicle.csv).

With a truth, every distance row is joined to its true distance the way
`skygraph evaluate` does (skygraph.estimation.parking.metrics: the map's corners matched
to the truth's one to one after a rigid 2-D alignment, the truth vehicle origin
of the row's frame), so the report's figures and its Table 3.1 agree with
metrics.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skygraph.estimation.parking.metrics import match_corners
from skygraph.frontend.types import Vehicle
from skygraph.errors import ConfigError, InputError
from skygraph.outputs import read_csv

SPOTS_FILE, VEHICLE_FILE, DISTANCES_FILE, SUMMARY_FILE = "spots.csv", "vehicle.csv", "distances.csv", "summary.json"


@dataclass(frozen=True)
class SpotMap:
    """Spot corners in the map frame: one row per (spot_id, corner), metres."""

    spot_id: np.ndarray
    corner: np.ndarray
    xy: np.ndarray
    """Nx2."""

    def corners_of(self, spot_id: int) -> dict[int, np.ndarray]:
        rows = np.flatnonzero(self.spot_id == spot_id)
        return {int(self.corner[i]): self.xy[i] for i in rows}

    @property
    def ids(self) -> list[int]:
        return sorted({int(s) for s in self.spot_id})


@dataclass(frozen=True)
class CarPath:
    """vehicle.csv: the vehicle origin (rear-axle midpoint on the ground) per frame."""

    t_s: np.ndarray
    frame: np.ndarray
    xy: np.ndarray
    yaw_rad: np.ndarray


@dataclass(frozen=True)
class DistanceRows:
    """distances.csv, with the true distance of each row when there is a truth (NaN otherwise)."""

    t_s: np.ndarray
    frame: np.ndarray
    spot_id: np.ndarray
    corner: np.ndarray
    distance_m: np.ndarray
    std_m: np.ndarray
    """NaN when the method states none (scale)."""
    seen: np.ndarray
    true_m: np.ndarray

    @property
    def error_m(self) -> np.ndarray:
        """Estimate minus truth; NaN for rows without a true distance."""
        return self.distance_m - self.true_m


@dataclass(frozen=True)
class ParkingTruth:
    directory: Path
    spots: SpotMap
    vehicle: CarPath
    truth_of: dict[int, int]
    """Row of the estimated map -> its matched row of the truth map."""
    evaluation: object
    """skygraph.evaluate.ParkingEvaluation (Table 3.1, map, vehicle, calibration)."""


@dataclass(frozen=True)
class ParkingRun:
    directory: Path
    summary: dict
    spots: SpotMap
    frames_seen: np.ndarray
    vehicle_path: CarPath
    distances: DistanceRows
    vehicle: Vehicle | None
    """The car's size (vehicle.yaml), when known: its box on the lot map."""
    truth: ParkingTruth | None

    @property
    def method(self) -> str:
        return str(self.summary.get("estimates_from") or self.summary.get("method") or "?")

    @property
    def has_std(self) -> bool:
        return bool(np.any(np.isfinite(self.distances.std_m) & (self.distances.std_m > 0)))


def _spots(path: Path) -> tuple[SpotMap, np.ndarray]:
    table = read_csv(path, ("spot_id", "corner", "x", "y"))
    seen = table.columns.get("frames_seen", np.full(len(table["x"]), np.nan))
    return SpotMap(table["spot_id"].astype(np.int64), table["corner"].astype(np.int64),
                   np.column_stack([table["x"], table["y"]]).reshape(-1, 2)), seen


def _path(path: Path) -> CarPath:
    table = read_csv(path, ("t", "frame", "x", "y", "yaw"))
    return CarPath(table["t"], table["frame"].astype(np.int64), np.column_stack([table["x"], table["y"]]).reshape(-1, 2),
                   table["yaw"])


def load_parking_run(directory: str | Path, truth_dir: str | Path | None = None,
                     vehicle: Vehicle | None = None) -> ParkingRun:
    """The park output directory, joined to `truth_dir` (a parking truth: a `skygraph
    simulate parking` directory or its truth/) or, without one, to the truth the
    directory's metrics.json names (skygraph evaluate's), if any."""
    directory = Path(directory)
    for name in (SPOTS_FILE, VEHICLE_FILE, DISTANCES_FILE):
        if not (directory / name).is_file():
            raise InputError(directory, f"expected the output directory of skygraph park, it has no {name}")
    summary = _json(directory / SUMMARY_FILE) if (directory / SUMMARY_FILE).is_file() else {}
    spots, frames_seen = _spots(directory / SPOTS_FILE)
    table = read_csv(directory / DISTANCES_FILE, ("t", "frame", "spot_id", "corner", "distance", "std"))
    n = len(table["t"])
    rows = DistanceRows(table["t"], table["frame"].astype(np.int64), table["spot_id"].astype(np.int64),
                        table["corner"].astype(np.int64), table["distance"], table["std"],
                        table.columns.get("seen", np.ones(n)), np.full(n, np.nan))
    if vehicle is None:
        vehicle = _vehicle_of(summary)
    if truth_dir is None:
        truth_dir = _truth_from_metrics(directory)
    truth = None
    if truth_dir is not None:
        truth, rows = _join_truth(directory, Path(truth_dir), spots, rows)
    return ParkingRun(directory, summary, spots, frames_seen, _path(directory / VEHICLE_FILE), rows, vehicle, truth)


def _json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(path, f"expected JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(path, f"expected a JSON object, got {type(data).__name__}")
    return data


def _vehicle_of(summary: dict) -> Vehicle | None:
    named = (summary.get("sources") or {}).get("vehicle")
    if not named or not Path(named).is_file():
        return None
    from skygraph.config import load_vehicle

    try:
        return load_vehicle(Path(named))
    except ConfigError:
        return None


def _truth_from_metrics(directory: Path) -> Path | None:
    metrics = directory / "metrics.json"
    if not metrics.is_file():
        return None
    data = _json(metrics)
    named = data.get("truth") if data.get("scenario") == "parking" else None
    return Path(named) if named and Path(named).is_dir() else None


def _join_truth(directory: Path, truth_dir: Path, spots: SpotMap, rows: DistanceRows):
    from skygraph.evaluate import evaluate_parking_dirs, is_parking_truth, resolve_truth_dir

    root = resolve_truth_dir(truth_dir)
    if not is_parking_truth(root):
        raise InputError(truth_dir, "expected a parking truth (truth/spots.csv and truth/vehicle.csv)")
    evaluation = evaluate_parking_dirs(directory, root, _tolerance(directory))
    truth_spots, _ = _spots(root / SPOTS_FILE)
    truth_path = _path(root / VEHICLE_FILE)
    match = match_corners(spots.xy, truth_spots.xy, evaluation.metrics.tolerance_m)
    truth_of = match.truth_of()
    # The join of skygraph.estimation.parking.metrics.evaluate_parking, row by row.
    corner_row = {(int(s), int(c)): i for i, (s, c) in enumerate(zip(spots.spot_id, spots.corner))}
    frame_row = {int(f): i for i, f in enumerate(truth_path.frame)}
    true_m = np.full(len(rows.t_s), np.nan)
    for k, (f, s, c) in enumerate(zip(rows.frame, rows.spot_id, rows.corner)):
        t_row = truth_of.get(corner_row.get((int(s), int(c)), -1), -1)
        v_row = frame_row.get(int(f), -1)
        if t_row >= 0 and v_row >= 0:
            true_m[k] = float(np.linalg.norm(truth_spots.xy[t_row] - truth_path.xy[v_row]))
    joined = DistanceRows(rows.t_s, rows.frame, rows.spot_id, rows.corner, rows.distance_m, rows.std_m, rows.seen,
                          true_m)
    return ParkingTruth(root, truth_spots, truth_path, truth_of, evaluation), joined


def _tolerance(directory: Path) -> float:
    """The corner tolerance metrics.json was made with, else evaluate's default."""
    from skygraph.estimation.parking.metrics import DEFAULT_TOLERANCE_M

    metrics = directory / "metrics.json"
    if metrics.is_file():
        value = _json(metrics).get("tolerance_m")
        if isinstance(value, (int, float)) and value > 0:
            return float(value)
    return DEFAULT_TOLERANCE_M
