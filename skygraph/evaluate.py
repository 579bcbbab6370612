"""Comparing a `track` or `park` output directory with the ground truth of `simulate`.

Only the files of the estimate's last run count: those its manifest.json lists
(a rerun's leftovers never score as current); a partial run is warned of.
Paving: reads every target CSV present in both directories, and camera.csv,
through `skygraph.outputs`; computes `skygraph.estimation.metrics`. Parking (a truth
directory with vehicle.csv and spots.csv): reads spots.csv, distances.csv,
vehicle.csv (and camera.csv) of the estimate, the truth's spots.csv,
vehicle.csv and spot_visibility.csv; computes `skygraph.estimation.parking.metrics`,
the parking thesis's Table 3.1 and more. Either way, formats the table that
`skygraph evaluate` prints and the dictionary it writes as metrics.json.

Truth target files may carry an optional 0/1 column `visible` (the target is
in the camera's view in that frame); coverage then counts only those frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skygraph.estimation.metrics import CameraMetrics, TargetMetrics, evaluate_camera, evaluate_target
from skygraph.estimation.parking.metrics import (
    DEFAULT_TOLERANCE_M, THESIS_TABLE_3_1, DistanceTable, ParkingMetrics, SpotTable, VehicleTable, VisibilityTable,
    evaluate_parking,
)
from skygraph.errors import InputError, warn
from skygraph.outputs import Table, read_camera_csv, read_csv, read_target_csv
from skygraph.rundir import MANIFEST, listed_files, read_manifest

CAMERA_FILE = "camera.csv"
FEATURES_FILE = "features.csv"
#: The simulator's true feature-marker positions, beside the truth CSVs.
TRUE_SITE_FILE = "site_true.yaml"
#: A truth directory holding both is a parking scenario's.
PARKING_TRUTH_FILES = ("vehicle.csv", "spots.csv")
PARKING_ESTIMATE_FILES = ("spots.csv", "distances.csv")
VISIBILITY_FILE = "spot_visibility.csv"
#: Truth columns that say whether the target is in view, in order of preference.
VISIBILITY_COLUMNS = ("visible", "in_view")


@dataclass(frozen=True)
class Evaluation:
    estimate_dir: Path
    truth_dir: Path
    targets: dict[str, TargetMetrics]
    camera: CameraMetrics | None
    """None when either side has no camera.csv."""
    features: "FeatureMetrics | None" = None
    """None unless the estimate has features.csv and the truth site_true.yaml."""

    def to_dict(self) -> dict:
        return {
            "estimate": str(self.estimate_dir),
            "truth": str(self.truth_dir),
            "targets": {name: m.to_dict() for name, m in self.targets.items()},
            "camera": None if self.camera is None else self.camera.to_dict(),
            "features": None if self.features is None else self.features.to_dict(),
        }


@dataclass(frozen=True)
class FeatureMetrics:
    """The smoother's feature-marker estimates against the truth, beside the survey it
    was given: per marker id, the horizontal error of each (m) and the estimate's
    stated horizontal 1-sigma (m, the root mean of its x and y variances)."""

    estimate_error_m: dict[int, float]
    survey_error_m: dict[int, float]
    std_m: dict[int, float]

    @property
    def improved(self) -> int:
        """Markers whose estimate is closer to the truth than their survey."""
        return sum(self.estimate_error_m[i] < self.survey_error_m[i] for i in self.estimate_error_m)

    def to_dict(self) -> dict:
        est = np.array(list(self.estimate_error_m.values()))
        survey = np.array(list(self.survey_error_m.values()))
        return {
            "markers": len(est),
            "improved": self.improved,
            "estimate_rms_m": float(np.sqrt(np.mean(est ** 2))) if len(est) else None,
            "survey_rms_m": float(np.sqrt(np.mean(survey ** 2))) if len(survey) else None,
            "per_marker": {str(i): {"estimate_error_m": self.estimate_error_m[i],
                                    "survey_error_m": self.survey_error_m[i], "std_m": self.std_m[i]}
                           for i in self.estimate_error_m},
        }


def resolve_truth_dir(path: str | Path) -> Path:
    """The directory holding the truth CSVs: DIR/truth of a simulate output, or DIR itself."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such directory")
    if not path.is_dir():
        raise InputError(path, "not a directory (expected the simulate output directory or its truth/)")
    if (path / "truth").is_dir():
        return path / "truth"
    if not any(path.glob("*.csv")):
        raise InputError(path, "no truth/ directory and no truth CSV files in it (expected the simulate output directory or its truth/)")
    return path


def _target_files(directory: Path) -> dict[str, Path]:
    current = _current_files(directory)
    return {p.stem: p for p in sorted(directory.glob("*.csv"))
            if p.name not in (CAMERA_FILE, FEATURES_FILE) and current(p.name)}


def _current_files(directory: Path):
    """A test, `current(name)`, of whether DIR/name is the output of DIR's last run: a file
    its manifest.json lists (read once, here); in a folder without a manifest (an older
    skygraph's, a truth folder) every file counts."""
    listed = listed_files(directory)
    return lambda name: (directory / name).is_file() and (listed is None or name in listed)


def _warn_if_partial(directory: Path) -> None:
    manifest = read_manifest(directory)
    if manifest is not None and manifest.get("state") != "complete":
        why = manifest.get("reason") or "the run had not ended (still running, or killed)"
        warn(f"{directory}: a partial run ({MANIFEST} says {manifest.get('state')}: {why}); the scores are of the "
             f"frames it holds")


def evaluate_features(features_csv: Path, true_site_yaml: Path) -> FeatureMetrics:
    """features.csv (skygraph track --method smoother) against the true marker centres."""
    from skygraph.config import load_site
    from skygraph.outputs import read_features_csv

    table = read_features_csv(features_csv)
    truth = {m.marker_id: m.site_t_marker for m in load_site(true_site_yaml).feature_markers}
    ids = _integers(table, "marker_id")
    unknown = sorted(set(ids.tolist()) - set(truth))
    if unknown:
        raise InputError(features_csv, f"marker ids {unknown} are not in {true_site_yaml}")
    est, survey, std = {}, {}, {}
    for row, marker_id in enumerate(ids.tolist()):
        true_xy = truth[marker_id][:2]
        est[marker_id] = float(np.hypot(*(np.array([table["x"][row], table["y"][row]]) - true_xy)))
        survey[marker_id] = float(np.hypot(*(np.array([table["survey_x"][row], table["survey_y"][row]]) - true_xy)))
        std[marker_id] = float(np.sqrt(0.5 * (table["std_x"][row] ** 2 + table["std_y"][row] ** 2)))
    return FeatureMetrics(est, survey, std)


def _visibility(table) -> np.ndarray | None:
    for column in VISIBILITY_COLUMNS:
        if column in table.columns:
            values = table[column]
            if np.any(~np.isin(values, (0.0, 1.0))):
                raise InputError(table.path, f"column {column}: expected 0 or 1 in every row")
            return values.astype(bool)
    return None


def _frames(table) -> np.ndarray:
    frames = table["frame"]
    if np.any(frames != np.round(frames)) or np.any(frames < 0):
        raise InputError(table.path, "column frame: expected non-negative integers")
    return frames.astype(np.int64)


def is_parking_truth(truth_root: Path) -> bool:
    return all((truth_root / name).is_file() for name in PARKING_TRUTH_FILES)


def evaluate_dirs(estimate_dir: str | Path, truth_dir: str | Path,
                  corner_tolerance_m: float = DEFAULT_TOLERANCE_M) -> "Evaluation | ParkingEvaluation":
    """Paving or parking, as the truth directory says (`is_parking_truth`);
    corner_tolerance_m matters to parking only."""
    estimate_dir = Path(estimate_dir)
    if not estimate_dir.is_dir():
        raise InputError(estimate_dir, "no such directory" if not estimate_dir.exists() else "not a directory")
    truth_root = resolve_truth_dir(truth_dir)
    _warn_if_partial(estimate_dir)
    current = _current_files(estimate_dir)
    if is_parking_truth(truth_root):
        return evaluate_parking_dirs(estimate_dir, truth_root, corner_tolerance_m)

    estimates, truths = _target_files(estimate_dir), _target_files(truth_root)
    common = [name for name in estimates if name in truths]
    for name in sorted(set(truths) - set(estimates)):
        warn(f"{truth_root / (name + '.csv')}: no estimate {name}.csv in {estimate_dir}; target not evaluated")
    has_camera = current(CAMERA_FILE) and (truth_root / CAMERA_FILE).is_file()
    if not common and not has_camera:
        raise InputError(
            estimate_dir,
            f"nothing to compare with {truth_root}: no target CSV or {CAMERA_FILE} in both "
            f"(estimate has {', '.join(sorted(estimates)) or 'none'}; truth has {', '.join(sorted(truths)) or 'none'})",
        )

    targets: dict[str, TargetMetrics] = {}
    for name in common:
        est, truth = read_target_csv(estimates[name]), read_target_csv(truths[name])
        std = None
        if all(c in est.columns for c in ("std_x", "std_y", "std_z")):
            std = np.column_stack([est["std_x"], est["std_y"], est["std_z"]])
        try:
            targets[name] = evaluate_target(
                name,
                _frames(est),
                np.column_stack([est["x"], est["y"], est["z"]]),
                _frames(truth),
                np.column_stack([truth["x"], truth["y"], truth["z"]]),
                truth["t"],
                estimate_std=std,
                truth_visible=_visibility(truth),
            )
        except ValueError as exc:  # duplicate frames in one of the files
            raise InputError(f"{estimates[name]} vs {truths[name]}", str(exc)) from None

    camera = None
    if has_camera:
        est_t, est_frames, est_pose = read_camera_csv(estimate_dir / CAMERA_FILE)
        truth_t, truth_frames, truth_pose = read_camera_csv(truth_root / CAMERA_FILE)
        try:
            camera = evaluate_camera(est_frames, est_pose, truth_frames, truth_pose, truth_t)
        except ValueError as exc:
            raise InputError(f"{estimate_dir / CAMERA_FILE} vs {truth_root / CAMERA_FILE}", str(exc)) from None
    features = None
    if current(FEATURES_FILE) and (truth_root / TRUE_SITE_FILE).is_file():
        features = evaluate_features(estimate_dir / FEATURES_FILE, truth_root / TRUE_SITE_FILE)
    return Evaluation(estimate_dir, truth_root, targets, camera, features)


# ---------------------------------------------------------------------------
# the printed table


def _cm(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{100 * value:.2f}"


def _pct(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{100 * value:.1f}"


def format_table(evaluation: "Evaluation | ParkingEvaluation") -> str:
    """The aligned text table `skygraph evaluate` prints."""
    if isinstance(evaluation, ParkingEvaluation):
        return format_parking_table(evaluation)
    lines = [f"estimate {evaluation.estimate_dir}  vs  truth {evaluation.truth_dir}", ""]
    if evaluation.targets:
        header = ("target", "n", "cover%", "p50", "p75", "p95", "rms", "max", "3D-rms", "1sig%", "2sig%")
        rows = [header]
        for name, m in evaluation.targets.items():
            h, c = m.horizontal, m.calibration
            rows.append((
                name, str(m.n_estimated), _pct(m.coverage), _cm(h.p50), _cm(h.p75), _cm(h.p95), _cm(h.rms),
                _cm(h.max), _cm(m.error_3d.rms), _pct(c.axis_within_1sigma), _pct(c.axis_within_2sigma),
            ))
        lines += _aligned(rows)
        lines.append("errors in cm: p50..max horizontal (xy), 3D-rms in 3-D; "
                     "1sig%/2sig%: per-axis errors within the stated 1/2 sigma (68.3/95.4 when honest)")
    if evaluation.camera is not None:
        cam = evaluation.camera
        p, r = cam.position_3d, cam.rotation_deg
        if evaluation.targets:
            lines.append("")
        lines += _aligned([
            ("", "n", "cover%", "pos p50", "pos p95", "pos rms", "pos max", "rot p50", "rot p95", "rot max"),
            ("camera", str(cam.n_estimated), _pct(cam.coverage), _cm(p.p50), _cm(p.p95), _cm(p.rms), _cm(p.max),
             *(("-" if not math.isfinite(v) else f"{v:.3f}") for v in (r.p50, r.p95, r.max))),
        ])
        lines.append("camera centre error in cm (3-D), rotation error in degrees")
    if evaluation.features is not None:
        f = evaluation.features.to_dict()
        lines += ["", f"feature markers: estimate rms {_cm(f['estimate_rms_m'] or math.nan)} cm vs survey rms "
                      f"{_cm(f['survey_rms_m'] or math.nan)} cm (horizontal); {f['improved']} of {f['markers']} "
                      f"closer to the truth than their survey"]
    return "\n".join(lines)


def _aligned(rows: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return [
        "  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
        for row in rows
    ]


# ---------------------------------------------------------------------------
# parking


@dataclass(frozen=True)
class ParkingEvaluation:
    estimate_dir: Path
    truth_dir: Path
    metrics: ParkingMetrics
    camera: CameraMetrics | None
    """None when either side has no camera.csv."""

    def to_dict(self) -> dict:
        return {
            "scenario": "parking",
            "estimate": str(self.estimate_dir),
            "truth": str(self.truth_dir),
            **self.metrics.to_dict(),
            "camera": None if self.camera is None else self.camera.to_dict(),
        }


def _integers(table: Table, column: str, lo: int = 0, hi: int | None = None) -> np.ndarray:
    values = table[column]
    bad = ~np.isfinite(values) | (values != np.round(values)) | (values < lo)
    if hi is not None:
        bad |= values > hi
    if np.any(bad):
        expected = f"integers {lo}..{hi}" if hi is not None else f"integers >= {lo}"
        row = int(np.flatnonzero(bad)[0])
        raise InputError(table.path, f"column {column}: expected {expected}, got {values[row]} on line {row + 2}")
    return values.astype(np.int64)


def _finite(table: Table, *columns: str) -> None:
    for column in columns:
        bad = ~np.isfinite(table[column])
        if np.any(bad):
            raise InputError(table.path, f"column {column}: expected a number on every line, "
                             f"got an empty cell on line {int(np.flatnonzero(bad)[0]) + 2}")


def _read_spots(path: Path) -> SpotTable:
    table = read_csv(path, ("spot_id", "corner", "x", "y"))
    _finite(table, "x", "y")
    try:
        return SpotTable(_integers(table, "spot_id"), _integers(table, "corner", 0, 3),
                         np.column_stack([table["x"], table["y"]]))
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


def _read_vehicle(path: Path) -> VehicleTable:
    table = read_csv(path, ("t", "frame", "x", "y", "yaw"))
    _finite(table, "x", "y", "yaw")
    try:
        return VehicleTable(_integers(table, "frame"), np.column_stack([table["x"], table["y"]]), table["yaw"])
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


def _read_distances(path: Path) -> DistanceTable:
    table = read_csv(path, ("t", "frame", "spot_id", "corner", "distance", "std"))
    _finite(table, "distance")
    return DistanceTable(_integers(table, "frame"), _integers(table, "spot_id"), _integers(table, "corner", 0, 3),
                         table["distance"], table["std"])


def _read_visibility(path: Path) -> VisibilityTable:
    table = read_csv(path, ("frame", "spot_id", "corner", "visible"))
    if np.any(~np.isin(table["visible"], (0.0, 1.0))):
        raise InputError(path, "column visible: expected 0 or 1 in every row")
    return VisibilityTable(_integers(table, "frame"), _integers(table, "spot_id"), _integers(table, "corner", 0, 3),
                           table["visible"].astype(bool))


def evaluate_parking_dirs(estimate_dir: Path, truth_root: Path,
                          corner_tolerance_m: float = DEFAULT_TOLERANCE_M) -> ParkingEvaluation:
    """A `park` output directory against a parking truth directory."""
    current = _current_files(estimate_dir)
    missing = [name for name in PARKING_ESTIMATE_FILES if not current(name)]
    if missing:
        raise InputError(estimate_dir, f"{truth_root} is a parking truth, but the estimate has no "
                         f"{' or '.join(missing)} (expected the output directory of skygraph park)")
    if not (corner_tolerance_m > 0 and math.isfinite(corner_tolerance_m)):
        raise InputError("--corner-tolerance", f"expected a distance > 0 metres, got {corner_tolerance_m}")
    visibility = None
    if (truth_root / VISIBILITY_FILE).is_file():
        visibility = _read_visibility(truth_root / VISIBILITY_FILE)
    else:
        warn(f"{truth_root / VISIBILITY_FILE}: missing; recall counts every truth corner as visible in every frame")
    estimate_vehicle = _read_vehicle(estimate_dir / "vehicle.csv") if current("vehicle.csv") else None
    metrics = evaluate_parking(
        _read_spots(estimate_dir / "spots.csv"), _read_distances(estimate_dir / "distances.csv"),
        _read_spots(truth_root / "spots.csv"), _read_vehicle(truth_root / "vehicle.csv"),
        truth_visibility=visibility, estimate_vehicle=estimate_vehicle, tolerance_m=corner_tolerance_m,
    )
    if metrics.rows_evaluated == 0:
        warn(f"{estimate_dir / 'distances.csv'}: no distance row matched a truth corner and frame "
             f"({metrics.rows_unmatched} rows); no distance figures")
    camera = None
    if current(CAMERA_FILE) and (truth_root / CAMERA_FILE).is_file():
        est_t, est_frames, est_pose = read_camera_csv(estimate_dir / CAMERA_FILE)
        truth_t, truth_frames, truth_pose = read_camera_csv(truth_root / CAMERA_FILE)
        try:
            camera = evaluate_camera(est_frames, est_pose, truth_frames, truth_pose, truth_t)
        except ValueError as exc:
            raise InputError(f"{estimate_dir / CAMERA_FILE} vs {truth_root / CAMERA_FILE}", str(exc)) from None
    return ParkingEvaluation(estimate_dir, truth_root, metrics, camera)


def format_parking_table(evaluation: ParkingEvaluation) -> str:
    m = evaluation.metrics
    lines = [f"estimate {evaluation.estimate_dir}  vs  truth {evaluation.truth_dir}", ""]
    rows = [("distance", "n", "MAE", "MAE+1sd", "RMS", "ARE%", "mean", "max", "1sig%", "2sig%")]
    for b in m.table:
        rows.append((f"{b.lo_m:g}-{b.hi_m:g} m", str(b.n), _cm(b.mae_m), _cm(b.mae_plus_1sigma_m), _cm(b.rms_m),
                     "-" if not math.isfinite(b.are_pct) else f"{b.are_pct:.2f}", _cm(b.mean_signed_m),
                     _cm(b.max_abs_m), _pct(b.within_1sigma), _pct(b.within_2sigma)))
    t = THESIS_TABLE_3_1
    rows.append((f"thesis {t['lo_m']:g}-{t['hi_m']:g} m", "-", _cm(t["mae_m"]), _cm(t["mae_plus_1sigma_m"]),
                 _cm(t["rms_m"]), f"{t['are_pct']:.2f}", "-", "-", "-", "-"))
    lines += _aligned(rows)
    lines.append("distances from the vehicle origin to spot corners, binned by the true distance; errors in cm "
                 "(MAE+1sd: MAE plus the standard deviation of |e|; ARE: mean |e| / true distance); "
                 "1sig%/2sig%: errors within the stated 1/2 sigma (68.3/95.4 when honest); "
                 "thesis: the parking thesis's Table 3.1")
    lines.append("")
    mp, d = m.map, m.detection
    lines.append(f"corners: {mp.n_matched} of {mp.n_estimated} mapped within {100 * m.tolerance_m:g} cm of a truth corner "
                 f"(precision {_pct(mp.precision)} %), {mp.n_recalled} of {mp.n_truth} truth corners seen mapped "
                 f"(recall {_pct(mp.recall)} %); per frame: recall {_pct(d.recall)} %, precision {_pct(d.precision)} % "
                 f"over {d.frames_with_rows} of {d.frames_truth} frames")
    lines.append(f"map error in the map frame: rms {_cm(mp.error.rms)}, p95 {_cm(mp.error.p95)}, max {_cm(mp.error.max)} cm; "
                 f"after a rigid 2-D alignment (yaw {mp.alignment_yaw_deg:.2f} deg, shift {_cm(mp.alignment_shift_m)} cm): "
                 f"rms {_cm(mp.aligned_error.rms)}, max {_cm(mp.aligned_error.max)} cm")
    if m.vehicle is not None and m.vehicle.n:
        v = m.vehicle
        lines.append(f"vehicle origin: {v.n} frames, error rms {_cm(v.position.rms)}, p95 {_cm(v.position.p95)}, "
                     f"max {_cm(v.position.max)} cm; yaw rms {v.yaw_deg.rms:.2f} deg")
    if m.rows_unmatched:
        lines.append(f"{m.rows_unmatched} of {m.rows_unmatched + m.rows_evaluated} distance rows left out "
                     "(corner matched no truth corner, or frame without truth)")
    if evaluation.camera is not None:
        cam = evaluation.camera
        lines.append(f"camera: {cam.n_estimated} frames, centre error rms {_cm(cam.position_3d.rms)} cm, "
                     f"rotation p95 {cam.rotation_deg.p95:.3f} deg")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# the pipeline: request -> metrics.json

METRICS_FILE = "metrics.json"


@dataclass(frozen=True)
class EvaluateRequest:
    """One `skygraph evaluate` run: an output directory against a simulated flight's truth."""

    estimate: Path
    """The output directory of skygraph track or skygraph park (--estimate); metrics.json goes there."""
    truth: Path
    """The output directory of skygraph simulate, or its truth/ (--truth)."""
    corner_tolerance_m: float = DEFAULT_TOLERANCE_M
    """Parking: an estimated spot corner within this distance of a truth corner, after aligning the
    maps, is a match, metres; checked (> 0) when the truth is a parking one (--corner-tolerance)."""

    def __post_init__(self):
        object.__setattr__(self, "estimate", Path(self.estimate))
        object.__setattr__(self, "truth", Path(self.truth))


@dataclass(frozen=True)
class EvaluateOutcome:
    """The evaluation and where it was written."""

    evaluation: "Evaluation | ParkingEvaluation"
    """Paving or parking metrics, as the truth directory says; `format_table` prints them."""
    metrics: Path
    """ESTIMATE/metrics.json."""
    warnings: tuple[str, ...]
    """The run's warnings, in order: targets without an estimate, ..."""


def run_evaluate(request: EvaluateRequest) -> EvaluateOutcome:
    """Evaluate the estimate against the truth and write ESTIMATE/metrics.json."""
    from skygraph.errors import collect_warnings
    from skygraph.outputs import write_json

    with collect_warnings() as warnings:
        evaluation = evaluate_dirs(request.estimate, request.truth, corner_tolerance_m=request.corner_tolerance_m)
    path = request.estimate / METRICS_FILE
    write_json(path, evaluation.to_dict())
    return EvaluateOutcome(evaluation, path, tuple(warnings))
