"""`skygraph merge`: the spot maps of several `skygraph park` runs over one lot as one map."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

HELP = "merge the spot maps of several park runs over the same lot"
MERGED_COLUMNS = ("spot_id", "corner", "x", "y", "frames_seen", "maps_seen")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Merge the spot maps (spots.csv) of several `skygraph park` runs over the same lot into one map in the "
        "frame of the first: each map registered to the maps before it (a spot-to-spot search over the lot's "
        "lattice, then open3d's point-to-point ICP on the corners), spot ids reconciled (the first map's ids are "
        "kept; spots no earlier map saw get new ids), then the maps' poses and the merged corners refined "
        "together (least squares, weighted by frames seen). Writes DIR/spots.csv (spot_id,corner,x,y,"
        "frames_seen,maps_seen) and DIR/merge.json (each map's pose in the merged frame, its id mapping, "
        "corners in common and their RMS residual)."
    )
    parser.add_argument("maps", metavar="MAP", nargs="+", type=Path,
                        help="a park output directory or its spots.csv; the first is the reference frame")
    parser.add_argument("--gate", metavar="M", type=float, default=0.25,
                        help="corners this close after alignment are one corner, metres (default 0.25)")
    parser.add_argument("--hint", metavar="X,Y,YAW_DEG", action="append", default=[],
                        help="a rough pose (within 3 m and 30 degrees) of the next map's frame in the first's, "
                             "metres and degrees, once per map after the first in order (or 'none'): a lot's rows "
                             "look alike shifted by a spot or turned by half a turn, and a map that overlaps "
                             "the others in such a way needs one (merge.json says `ambiguous`); write "
                             "--hint=-3,1,180 when X is negative")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory (created if missing)")


def read_spot_map(path: Path, name: str):
    """A park run's spots.csv (or its directory) as an skygraph.estimation.parking_merge.SpotMap."""
    import numpy as np

    from skygraph.estimation.parking_merge import SpotMap
    from skygraph.errors import InputError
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


def parse_hints(texts: list[str], n_maps: int):
    """The --hint options as rough merged_T_map matrices (None where not given)."""
    from skygraph.estimation.parking_merge import planar
    from skygraph.errors import InputError

    if not texts:
        return None
    if len(texts) > n_maps - 1:
        raise InputError("--hint", f"expected at most one per map after the first ({n_maps - 1}), got {len(texts)}")
    hints = []
    for text in texts + ["none"] * (n_maps - 1 - len(texts)):
        if text.strip().lower() == "none":
            hints.append(None)
            continue
        try:
            x, y, yaw = (float(v) for v in text.split(","))
        except ValueError:
            raise InputError("--hint", f"expected X,Y,YAW_DEG (three numbers) or none, got {text!r}") from None
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            raise InputError("--hint", f"expected finite numbers, got {text!r}")
        hints.append(planar(x, y, math.radians(yaw)))
    return hints


def run(args: argparse.Namespace) -> int:
    import sys

    from skygraph.estimation.parking_merge import MergeOptions, merge_spot_maps
    from skygraph.errors import InputError, warn
    from skygraph.outputs import write_csv, write_json

    if len(args.maps) < 2:
        raise InputError(args.maps[0], "expected at least two maps to merge")
    if not (args.gate > 0 and math.isfinite(args.gate)):
        raise InputError("--gate", f"expected a distance > 0 metres, got {args.gate}")
    if args.out.exists() and not args.out.is_dir():
        raise InputError(args.out, "exists and is not a directory")
    maps = [read_spot_map(path, str(path)) for path in args.maps]
    merged = merge_spot_maps(maps, MergeOptions(gate_m=args.gate), parse_hints(args.hint, len(maps)))
    left_out = [a for a in merged.alignments if not a.merged]
    for a in left_out:
        warn(f"{a.name}: not merged: {a.reason}")
    for a in merged.alignments:
        if a.ambiguous:
            warn(f"{a.name}: registration ambiguous: {a.coarse_corners} corners pair at the chosen pose, "
                 f"{a.runner_up_corners} at another (the lot's lattice or facing rows look alike); check merge.json")
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "spots.csv", MERGED_COLUMNS,
              ((int(s), int(c), float(p[0]), float(p[1]), int(f), int(n))
               for s, c, p, f, n in zip(merged.spot_id, merged.corner, merged.xy, merged.frames_seen,
                                        merged.maps_seen)))
    write_json(args.out / "merge.json", {
        "reference": str(args.maps[0]),
        "gate_m": args.gate,
        "spots": len(set(merged.spot_id.tolist())),
        "corners": len(merged),
        "corners_in_several_maps": int((merged.maps_seen >= 2).sum()),
        "maps": [{"map": a.name, "merged": a.merged, **({"reason": a.reason} if a.reason else {}),
                  **({"x_m": round(a.x_m, 4), "y_m": round(a.y_m, 4), "yaw_deg": round(math.degrees(a.yaw_rad), 4),
                      "common_corners": a.common_corners, "runner_up_corners": a.runner_up_corners,
                      "ambiguous": a.ambiguous,
                      "rms_m": None if not math.isfinite(a.rms_m) else round(a.rms_m, 4),
                      "spot_ids": {str(k): v for k, v in sorted(a.id_map.items())}} if a.merged else {})}
                 for a in merged.alignments],
    })
    merged_count = len(merged.alignments) - len(left_out)
    rms = [a.rms_m for a in merged.alignments[1:] if a.merged and math.isfinite(a.rms_m)]
    print(f"merged {merged_count} of {len(maps)} maps: {len(set(merged.spot_id.tolist()))} spots, {len(merged)} "
          f"corners ({int((merged.maps_seen >= 2).sum())} in several maps)"
          + (f", residual rms {1000 * max(rms):.1f} mm" if rms else ""), file=sys.stderr)
    if merged_count < 2:
        raise InputError(args.maps[1], "no map could be registered to the first (too little overlap)")
    return 0
