"""`run_merge`: the spot maps of several park runs over one lot as one map (`skygraph merge`).

Reads each run's spots.csv, hands them to skygraph.estimation.parking.merge
(registration to the first map, ids reconciled, poses and corners refined
together) and writes DIR/spots.csv (`spot_id,corner,x,y,frames_seen,maps_seen`,
the first map's frame) and DIR/merge.json (each map's pose in the merged frame,
its id mapping, corners in common and their RMS residual).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from skygraph.errors import InputError, collect_warnings, warn

if TYPE_CHECKING:
    from skygraph.estimation.parking.merge import MergedMap

MERGED_COLUMNS = ("spot_id", "corner", "x", "y", "frames_seen", "maps_seen")


@dataclass(frozen=True)
class MergeRequest:
    """One `skygraph merge` run."""

    maps: tuple[Path, ...]
    """Park output directories or their spots.csv, at least two; the first is the reference frame (MAP...)."""
    out: Path
    """Output directory, created if missing (--out)."""
    gate_m: float = 0.25
    """Corners this close after alignment are one corner, metres (--gate)."""
    hints: tuple[tuple[float, float, float] | None, ...] = ()
    """A rough pose (x m, y m, yaw degrees) of each map after the first in the first's frame,
    in order, None where not given; at most one per map after the first (--hint)."""

    def __post_init__(self):
        object.__setattr__(self, "maps", tuple(Path(p) for p in self.maps))
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "hints", tuple(self.hints))
        if len(self.maps) < 2:
            raise InputError(self.maps[0] if self.maps else None, "expected at least two maps to merge")
        if not (self.gate_m > 0 and math.isfinite(self.gate_m)):
            raise InputError("--gate", f"expected a distance > 0 metres, got {self.gate_m}")
        if len(self.hints) > len(self.maps) - 1:
            raise InputError("--hint", f"expected at most one per map after the first ({len(self.maps) - 1}), "
                                       f"got {len(self.hints)}")
        for hint in self.hints:
            if hint is not None and not (len(hint) == 3 and all(math.isfinite(v) for v in hint)):
                raise InputError("--hint", f"expected finite numbers X,Y,YAW_DEG, got {hint}")


@dataclass(frozen=True)
class MergeOutcome:
    """What a merge wrote and found."""

    written: tuple[Path, ...]
    """DIR/spots.csv and DIR/merge.json."""
    merged: MergedMap
    """The merged corners and each map's alignment (MapAlignment)."""
    warnings: tuple[str, ...]
    """The run's warnings, in order: maps left out, registrations that look ambiguous."""

    @property
    def maps_merged(self) -> int:
        """Maps in the merged map, the first included."""
        return sum(a.merged for a in self.merged.alignments)


def read_spot_map(path: Path, name: str):
    """A park run's spots.csv (or its directory) as a skygraph.estimation.parking.merge.SpotMap."""
    import numpy as np

    from skygraph.estimation.parking.merge import SpotMap
    from skygraph.outputs import read_csv

    csv_path = path / "spots.csv" if path.is_dir() else path
    table = read_csv(csv_path, ("spot_id", "corner", "x", "y"))
    frames = table["frames_seen"] if "frames_seen" in table.columns else np.ones(len(table["x"]))
    if not len(table["x"]):
        raise InputError(csv_path, "no spot corners (expected the spots.csv of a park run that found spots)")
    for column in ("spot_id", "corner", "x", "y"):
        if not np.all(np.isfinite(table[column])):
            raise InputError(csv_path, f"column {column}: expected numbers in every row")
    if np.any(table["spot_id"] != np.round(table["spot_id"])) or np.any(~np.isin(table["corner"], (0, 1, 2, 3))):
        raise InputError(csv_path, "expected whole spot ids and corners 0..3")
    try:
        return SpotMap(name, table["spot_id"], table["corner"], np.column_stack([table["x"], table["y"]]), frames)
    except ValueError as exc:
        raise InputError(csv_path, str(exc)) from None


def run_merge(request: MergeRequest) -> MergeOutcome:
    """Merge the maps and write DIR/spots.csv and DIR/merge.json. A map that cannot be
    registered is left out with a warning; a registration that looks ambiguous is warned of."""
    with collect_warnings() as warnings:
        written, merged = _merge(request)
    return MergeOutcome(written, merged, tuple(warnings))


def _merge(request: MergeRequest):
    from skygraph.estimation.parking.merge import MergeOptions, merge_spot_maps, planar

    if request.out.exists() and not request.out.is_dir():
        raise InputError(request.out, "exists and is not a directory")
    maps = [read_spot_map(path, str(path)) for path in request.maps]
    hints = None
    if request.hints:
        padded = list(request.hints) + [None] * (len(maps) - 1 - len(request.hints))
        hints = [None if h is None else planar(h[0], h[1], math.radians(h[2])) for h in padded]
    merged = merge_spot_maps(maps, MergeOptions(gate_m=request.gate_m), hints)
    for a in merged.alignments:
        if not a.merged:
            warn(f"{a.name}: not merged: {a.reason}")
    for a in merged.alignments:
        if a.ambiguous:
            warn(f"{a.name}: registration ambiguous: {a.coarse_corners} corners pair at the chosen pose, "
                 f"{a.runner_up_corners} at another (the lot's lattice or facing rows look alike); check merge.json")
    from skygraph.rundir import RunFolder

    inputs = {f"map {i + 1}": path / "spots.csv" if path.is_dir() else path for i, path in enumerate(request.maps)}
    with RunFolder(request.out, "merge", inputs, ("spots.csv", "merge.json")) as folder:
        written = _write_merged(request, merged)
        for path in written:
            folder.wrote(path.name)
    return written, merged


def _write_merged(request: MergeRequest, merged) -> tuple[Path, Path]:
    from skygraph.outputs import write_csv, write_json

    spots_csv, merge_json = request.out / "spots.csv", request.out / "merge.json"
    write_csv(spots_csv, MERGED_COLUMNS,
              ((int(s), int(c), float(p[0]), float(p[1]), int(f), int(n))
               for s, c, p, f, n in zip(merged.spot_id, merged.corner, merged.xy, merged.frames_seen,
                                        merged.maps_seen)))
    write_json(merge_json, {
        "reference": str(request.maps[0]),
        "gate_m": request.gate_m,
        "spots": len(set(merged.spot_id.tolist())),
        "corners": len(merged),
        "corners_in_several_maps": int((merged.maps_seen >= 2).sum()),
        "maps": [{"map": a.name, "merged": a.merged, **({"reference": True} if a.reference else {}),
                  **({"reason": a.reason} if a.reason else {}),
                  **({"x_m": round(a.x_m, 4), "y_m": round(a.y_m, 4), "yaw_deg": round(math.degrees(a.yaw_rad), 4),
                      "common_corners": a.common_corners, "runner_up_corners": a.runner_up_corners,
                      "ambiguous": a.ambiguous,
                      "rms_m": None if not math.isfinite(a.rms_m) else round(a.rms_m, 4),
                      "spot_ids": {str(k): v for k, v in sorted(a.id_map.items())}} if a.merged else {})}
                 for a in merged.alignments],
    })
    return spots_csv, merge_json
