"""Comparing a `track` output directory with the ground truth of `simulate`.

Reads every target CSV present in both directories, and camera.csv, through
`skygraph.outputs`; computes `estimation.metrics`; formats the table that
`skygraph evaluate` prints and the dictionary it writes as metrics.json.

Truth target files may carry an optional 0/1 column `visible` (the target is
in the camera's view in that frame); coverage then counts only those frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimation.metrics import CameraMetrics, TargetMetrics, evaluate_camera, evaluate_target
from skygraph.errors import InputError, warn
from skygraph.outputs import read_camera_csv, read_target_csv

CAMERA_FILE = "camera.csv"
#: Truth columns that say whether the target is in view, in order of preference.
VISIBILITY_COLUMNS = ("visible", "in_view")


@dataclass(frozen=True)
class Evaluation:
    estimate_dir: Path
    truth_dir: Path
    targets: dict[str, TargetMetrics]
    camera: CameraMetrics | None
    """None when either side has no camera.csv."""

    def to_dict(self) -> dict:
        return {
            "estimate": str(self.estimate_dir),
            "truth": str(self.truth_dir),
            "targets": {name: m.to_dict() for name, m in self.targets.items()},
            "camera": None if self.camera is None else self.camera.to_dict(),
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
    return {p.stem: p for p in sorted(directory.glob("*.csv")) if p.name != CAMERA_FILE}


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


def evaluate_dirs(estimate_dir: str | Path, truth_dir: str | Path) -> Evaluation:
    estimate_dir = Path(estimate_dir)
    if not estimate_dir.is_dir():
        raise InputError(estimate_dir, "no such directory" if not estimate_dir.exists() else "not a directory")
    truth_root = resolve_truth_dir(truth_dir)

    estimates, truths = _target_files(estimate_dir), _target_files(truth_root)
    common = [name for name in estimates if name in truths]
    for name in sorted(set(truths) - set(estimates)):
        warn(f"{truth_root / (name + '.csv')}: no estimate {name}.csv in {estimate_dir}; target not evaluated")
    has_camera = (estimate_dir / CAMERA_FILE).is_file() and (truth_root / CAMERA_FILE).is_file()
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
    return Evaluation(estimate_dir, truth_root, targets, camera)


# ---------------------------------------------------------------------------
# the printed table


def _cm(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{100 * value:.2f}"


def _pct(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{100 * value:.1f}"


def format_table(evaluation: Evaluation) -> str:
    """The aligned text table `skygraph evaluate` prints."""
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
    return "\n".join(lines)


def _aligned(rows: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return [
        "  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
        for row in rows
    ]
