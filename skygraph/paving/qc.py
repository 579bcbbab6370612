"""Paving QC products of a `track` output directory: pass counts, speed, stops.

Reads each target's trajectory from DIR/<target>.csv (the marker centre; its
x, y is taken as the machine's ground position) and writes, next to it:

- DIR/<target>_passes.csv (`x,y,count`: every cell centre of the grid, site frame,
  metres; count = distinct passes of the drum over the cell) for rollers, and
  for any target whose site.yaml entry gives a `working_width`; a roller
  without one gets DEFAULT_WORKING_WIDTH_M, and qc.json says so;
- DIR/<target>_speed.csv (`t,frame,speed_m_per_min`: smoothed speed, metres per
  minute as paving crews quote it; empty where a gap leaves it unknown);
- DIR/qc.json: the settings, and per target the distance, speed figures, stops
  (start, end, duration, frames, position) and passes.

The computations are skygraph.estimation.qc's; this module only reads and writes files.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from skygraph.estimation.qc import (
    PassMap, PassOptions, SpeedProfile, Stop, StopOptions, distance_m, find_stops, pass_count_map, speed_profile,
)
from skygraph.frontend.types import Site, Target
from skygraph.errors import InputError
from skygraph.outputs import read_csv, read_target_csv, write_csv, write_json

DEFAULT_WORKING_WIDTH_M = 2.0
"""Drum width assumed for a roller whose site.yaml entry gives no working_width (a tandem roller's)."""
QC_FILE = "qc.json"
PASSES_COLUMNS = ("x", "y", "count")
SPEED_COLUMNS = ("t", "frame", "speed_m_per_min")


def passes_file(name: str) -> str:
    return f"{name}_passes.csv"


def speed_file(name: str) -> str:
    return f"{name}_speed.csv"


@dataclass(frozen=True)
class QcOptions:
    passes: PassOptions = field(default_factory=PassOptions)
    stops: StopOptions = field(default_factory=StopOptions)


def working_width(target: Target) -> tuple[float | None, str]:
    """(width m, where it came from: "site.yaml" or "default"), or (None, "") when the
    target gets no pass-count map (not a roller, and no working_width given)."""
    if target.working_width_m is not None:
        return target.working_width_m, "site.yaml"
    if target.kind == "roller":
        return DEFAULT_WORKING_WIDTH_M, "default"
    return None, ""


@dataclass(frozen=True)
class TargetQc:
    """The QC products of one target."""

    target: Target
    t_s: np.ndarray
    frames: np.ndarray
    xy_m: np.ndarray
    """Nx2 ground positions, site frame."""
    speed: SpeedProfile | None
    """None with fewer than two samples."""
    stops: tuple[Stop, ...]
    pass_map: PassMap | None
    working_width_m: float | None
    width_source: str
    note: str = ""
    """Why a product is missing, in words ("" when nothing is)."""


def target_qc(target: Target, t_s, frames, xy_m, options: QcOptions = QcOptions()) -> TargetQc:
    """QC of one target from its trajectory (times s, video frames, Nx2 metres).
    Raises ValueError on times that do not increase."""
    t = np.asarray(t_s, dtype=float)
    frames = np.asarray(frames, dtype=np.int64)
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    width, source = working_width(target)
    if len(t) < 2:
        note = f"{len(t)} estimate{'s' if len(t) != 1 else ''} of {target.name}: too few for speed, stops or passes"
        return TargetQc(target, t, frames, xy, None, (), None, width, source, note)
    profile = speed_profile(t, xy, options.stops.speed_window_s, options.stops.max_gap_s)
    stops = find_stops(t, xy, options.stops, profile)
    pass_map = None if width is None else pass_count_map(t, xy, width, options.passes)
    return TargetQc(target, t, frames, xy, profile, stops, pass_map, width, source)


def run_qc(directory: str | Path, site: Site, options: QcOptions = QcOptions()) -> tuple[TargetQc, ...]:
    """QC of every site target from DIR/<target>.csv, in site order; a target without
    its CSV is left out."""
    directory = Path(directory)
    results = []
    for target in site.targets:
        path = directory / f"{target.name}.csv"
        if not path.is_file():
            continue
        table = read_target_csv(path)
        keep = np.isfinite(table["x"]) & np.isfinite(table["y"]) & np.isfinite(table["t"])
        try:
            results.append(target_qc(target, table["t"][keep], table["frame"][keep],
                                     np.column_stack([table["x"], table["y"]])[keep], options))
        except ValueError as exc:
            raise InputError(path, str(exc)) from None
    return tuple(results)


def write_qc(directory: str | Path, site: Site, options: QcOptions = QcOptions()) -> tuple[TargetQc, ...]:
    """run_qc, then DIR/qc.json and the per-target CSVs (see the module docstring)."""
    directory = Path(directory)
    results = run_qc(directory, site, options)
    for result in results:
        name = result.target.name
        if result.pass_map is not None:
            write_pass_map(directory / passes_file(name), result.pass_map)
        if result.speed is not None:
            write_csv(directory / speed_file(name), SPEED_COLUMNS,
                      zip(result.t_s, result.frames, result.speed.speed_m_per_min))
    write_json(directory / QC_FILE, qc_record(results, options))
    return results


def write_pass_map(path: str | Path, pass_map: PassMap) -> None:
    x, y = pass_map.centres()
    write_csv(path, PASSES_COLUMNS, zip(x.ravel(), y.ravel(), pass_map.counts.ravel()))


def read_pass_map(path: str | Path) -> PassMap:
    """A <target>_passes.csv back as a PassMap (without its list of passes)."""
    table = read_csv(path, PASSES_COLUMNS)
    if len(table) == 0:
        return PassMap(0.0, 0.0, PassOptions().cell_m, np.zeros((0, 0), dtype=np.int64))
    xs, ys = np.unique(table["x"]), np.unique(table["y"])
    cell = float(np.median(np.diff(xs))) if len(xs) > 1 else (float(np.median(np.diff(ys))) if len(ys) > 1 else None)
    if cell is None or not cell > 0:
        raise InputError(path, "expected a grid of cell centres with at least two distinct x or y")
    cols = np.rint((table["x"] - xs[0]) / cell).astype(int)
    rows = np.rint((table["y"] - ys[0]) / cell).astype(int)
    counts = np.zeros((rows.max() + 1, cols.max() + 1), dtype=np.int64)
    counts[rows, cols] = table["count"].astype(np.int64)
    return PassMap(float(xs[0] - cell / 2), float(ys[0] - cell / 2), cell, counts)


def _round(value: float, digits: int = 3):
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def qc_record(results: tuple[TargetQc, ...], options: QcOptions = QcOptions()) -> dict:
    """qc.json: settings, and per target what the report and a site manager read."""
    targets = {}
    for r in results:
        record: dict = {"kind": r.target.kind, "samples": int(len(r.t_s))}
        if r.note:
            record["note"] = r.note
        if r.speed is not None:
            speed = r.speed.speed_m_per_min
            known = speed[np.isfinite(speed)]
            moving = known[known >= options.stops.stop_speed_mps * 60]
            stopped_s = sum(s.duration_s for s in r.stops)
            record.update(
                start_t=_round(r.t_s[0]), end_t=_round(r.t_s[-1]),
                distance_m=_round(distance_m(r.speed, options.stops.max_gap_s), 2),
                speed={
                    "file": speed_file(r.target.name),
                    "median_moving_m_per_min": _round(float(np.median(moving)), 2) if moving.size else None,
                    "max_m_per_min": _round(float(known.max()), 2) if known.size else None,
                    "moving_share": _round(moving.size / known.size, 3) if known.size else None,
                },
                stopped_s=_round(stopped_s, 2),
                stops=[_stop_record(s, r.frames) for s in r.stops],
            )
        if r.pass_map is not None:
            m = r.pass_map
            record["passes"] = {
                "file": passes_file(r.target.name),
                "working_width_m": r.working_width_m,
                "working_width_source": r.width_source,
                "cell_m": m.cell_m,
                "count": len(m.passes),
                "covered_area_m2": _round(m.covered_area_m2, 3),
                "area_by_count_m2": {str(k): _round(v, 3) for k, v in m.area_by_count_m2().items()},
                "max_count": int(m.counts.max()) if m.counts.size else 0,
                "list": [{"start_t": _round(p.start_s), "end_t": _round(p.end_s),
                          "start_frame": int(r.frames[p.first]), "end_frame": int(r.frames[p.last]),
                          "heading_deg": _round(math.degrees(p.heading_rad), 1), "length_m": _round(p.length_m, 2)}
                         for p in m.passes],
            }
        targets[r.target.name] = record
    return {
        "settings": {"passes": asdict(options.passes), "stops": asdict(options.stops),
                     "default_working_width_m": DEFAULT_WORKING_WIDTH_M},
        "targets": targets,
    }


def _stop_record(stop: Stop, frames: np.ndarray) -> dict:
    return {
        "start_t": _round(stop.start_s), "end_t": _round(stop.end_s), "duration_s": _round(stop.duration_s),
        "start_frame": int(frames[stop.start_index]), "end_frame": int(frames[stop.end_index]),
        "x": _round(stop.x_m), "y": _round(stop.y_m),
        **({"open_start": True} if stop.open_start else {}), **({"open_end": True} if stop.open_end else {}),
    }


def read_qc(directory: str | Path) -> dict | None:
    """DIR/qc.json, or None when there is none."""
    path = Path(directory) / QC_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("targets"), dict):
        raise InputError(path, "expected a JSON object with a 'targets' mapping")
    return data
