"""What the report shows, read back from output directories (never from the pipeline's objects).

A run is one `skygraph track` output directory: its target CSVs, camera.csv,
summary.json, qc.json with the QC CSVs (computed here, in memory, when the
directory has no qc.json), and, when a method wrote one, features.csv
(`marker_id,x,y,z[,std_x,std_y,std_z]`: feature-marker centres as the method
estimated them, site frame, metres). The truth is a `simulate` output directory
(or its truth/); its comparison with each run is `skygraph evaluate`'s.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from skygraph.estimation.qc import PassMap
from skygraph.frontend.types import Site
from skygraph.errors import InputError, SkygraphError
from skygraph.outputs import Table, read_camera_csv, read_csv, read_target_csv

FEATURES_FILE = "features.csv"


@dataclass(frozen=True)
class CameraTrack:
    t_s: np.ndarray
    frames: np.ndarray
    site_T_cam: np.ndarray
    """Nx4x4, OpenCV camera axes to site axes."""


@dataclass(frozen=True)
class QcView:
    """One target's QC products as the report shows them."""

    record: dict
    """The target's entry of qc.json."""
    pass_map: PassMap | None
    speed_t_s: np.ndarray
    speed_m_per_min: np.ndarray


@dataclass(frozen=True)
class RunData:
    label: str
    directory: Path
    summary: dict
    """summary.json ({} when missing)."""
    targets: dict[str, Table]
    """Site target name -> its CSV (targets without a CSV are absent)."""
    camera: CameraTrack | None
    qc: dict[str, QcView]
    qc_settings: dict
    features: Table | None = None

    def positions(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, frames, Nx3 xyz) of a target; empty arrays when the run has none."""
        table = self.targets.get(name)
        if table is None or len(table) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        return table["t"], table["frame"].astype(np.int64), np.column_stack([table["x"], table["y"], table["z"]])

    def std(self, name: str) -> np.ndarray | None:
        table = self.targets.get(name)
        if table is None or not all(c in table.columns for c in ("std_x", "std_y", "std_z")):
            return None
        std = np.column_stack([table["std_x"], table["std_y"], table["std_z"]])
        return std if np.any(np.isfinite(std)) else None


@dataclass(frozen=True)
class TruthData:
    directory: Path
    """The directory holding the truth CSVs."""
    targets: dict[str, Table]
    camera: CameraTrack | None
    site: Site | None
    """site_true.yaml: the markers where they really lie, when present."""
    qc: dict[str, QcView] = field(default_factory=dict)
    """QC of the true trajectories, computed with the runs' settings."""


@dataclass(frozen=True)
class ReportData:
    site: Site
    runs: tuple[RunData, ...]
    truth: TruthData | None
    evaluations: Mapping[str, object]
    """Run label -> skygraph.evaluate.Evaluation, or a str saying why there is none."""
    title: str
    generated: str
    """When the report was written, local time, ISO 8601 to the minute."""


def run_label(directory: Path, summary: dict) -> str:
    """The method that made the estimates, as summary.json says (pnp with --plane-z0: pnp z=0)."""
    label = summary.get("estimates_from") or summary.get("method")
    if not label:
        return directory.name
    return f"{label} z=0" if summary.get("plane_z0") else str(label)


def read_json_object(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise InputError(path, f"expected a JSON object, got {type(data).__name__}")
    return data


def load_run(directory: str | Path, site: Site, label: str | None = None) -> RunData:
    """A track output directory; InputError when it holds no output of a run."""
    from skygraph.paving.qc import read_qc

    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(directory, "no such directory" if not directory.exists() else "not a directory")
    summary_path = directory / "summary.json"
    summary = read_json_object(summary_path) if summary_path.is_file() else {}
    targets = {t.name: read_target_csv(directory / f"{t.name}.csv") for t in site.targets
               if (directory / f"{t.name}.csv").is_file()}
    camera = None
    if (directory / "camera.csv").is_file():
        camera = CameraTrack(*read_camera_csv(directory / "camera.csv"))
    if not summary and not targets and camera is None:
        raise InputError(directory, "no summary.json, camera.csv or target CSV: not a skygraph track output directory")
    features = None
    if (directory / FEATURES_FILE).is_file():
        features = read_csv(directory / FEATURES_FILE, ("marker_id", "x", "y", "z"))
    record = read_qc(directory)
    if record is None:
        qc, settings = computed_qc(directory, site)
    else:
        qc, settings = _qc_from_files(directory, record), record.get("settings", {})
    return RunData(label or run_label(directory, summary), directory, summary, targets, camera, qc, settings, features)


def computed_qc(directory: Path, site: Site, options=None) -> tuple[dict[str, QcView], dict]:
    """QC of a directory's target CSVs, in memory (nothing written)."""
    from skygraph.paving.qc import QcOptions, qc_record, run_qc

    options = options or QcOptions()
    results = run_qc(directory, site, options)
    record = qc_record(results, options)
    views = {}
    for r in results:
        speed = r.speed.speed_m_per_min if r.speed is not None else np.zeros(0)
        views[r.target.name] = QcView(record["targets"][r.target.name], r.pass_map,
                                      r.t_s if r.speed is not None else np.zeros(0), speed)
    return views, record["settings"]


def _qc_from_files(directory: Path, record: dict) -> dict[str, QcView]:
    from skygraph.paving.qc import read_pass_map

    views = {}
    for name, entry in record["targets"].items():
        if not isinstance(entry, dict):
            raise InputError(directory / "qc.json", f"targets.{name}: expected an object")
        pass_map = None
        passes = entry.get("passes")
        if isinstance(passes, dict) and (directory / str(passes.get("file", ""))).is_file():
            pass_map = read_pass_map(directory / passes["file"])
        t, speed = np.zeros(0), np.zeros(0)
        speed_entry = entry.get("speed")
        if isinstance(speed_entry, dict) and (directory / str(speed_entry.get("file", ""))).is_file():
            table = read_csv(directory / speed_entry["file"], ("t", "speed_m_per_min"))
            t, speed = table["t"], table["speed_m_per_min"]
        views[name] = QcView(entry, pass_map, t, speed)
    return views


def load_truth(truth_dir: str | Path, site: Site, qc_settings: dict | None = None) -> TruthData:
    """The truth of a simulate output directory (or its truth/), with the QC of its
    target trajectories computed with `qc_settings` (qc.json's, default ones if None)."""
    from skygraph.config import load_site
    from skygraph.evaluate import resolve_truth_dir

    root = resolve_truth_dir(truth_dir)
    targets = {t.name: read_target_csv(root / f"{t.name}.csv") for t in site.targets
               if (root / f"{t.name}.csv").is_file()}
    camera = CameraTrack(*read_camera_csv(root / "camera.csv")) if (root / "camera.csv").is_file() else None
    site_true = None
    if (root / "site_true.yaml").is_file():
        try:
            site_true = load_site(root / "site_true.yaml")
        except SkygraphError:
            site_true = None  # a truth without readable true positions still has its trajectories
    qc, _ = computed_qc(root, site, qc_options(qc_settings))
    return TruthData(root, targets, camera, site_true, qc)


def qc_options(settings: dict | None):
    """QcOptions from qc.json's settings (unknown keys ignored), so truth and estimate
    are measured alike."""
    from dataclasses import fields

    from skygraph.estimation.qc import PassOptions, StopOptions
    from skygraph.paving.qc import QcOptions

    if not settings:
        return QcOptions()

    def build(cls, values):
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in (values or {}).items() if k in names})

    try:
        return QcOptions(build(PassOptions, settings.get("passes")), build(StopOptions, settings.get("stops")))
    except (TypeError, ValueError):
        return QcOptions()


def truth_dir_from_metrics(directory: Path) -> Path | None:
    """The truth directory named in DIR/metrics.json (written by skygraph evaluate), if it still exists."""
    path = directory / "metrics.json"
    if not path.is_file():
        return None
    truth = read_json_object(path).get("truth")
    return Path(truth) if truth and Path(truth).is_dir() else None
