"""`skygraph merge`: the spot maps of several `skygraph park` runs over one lot as one map.

The options become a `MergeRequest`; `run_merge` (skygraph.parking.merge) does the work.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

HELP = "merge the spot maps of several park runs over the same lot"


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


def parse_hints(texts: list[str]) -> tuple[tuple[float, float, float] | None, ...]:
    """The --hint options as (x m, y m, yaw degrees), None for 'none'."""
    from skygraph.errors import InputError

    hints = []
    for text in texts:
        if text.strip().lower() == "none":
            hints.append(None)
            continue
        try:
            x, y, yaw = (float(v) for v in text.split(","))
        except ValueError:
            raise InputError("--hint", f"expected X,Y,YAW_DEG (three numbers) or none, got {text!r}") from None
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            raise InputError("--hint", f"expected finite numbers, got {text!r}")
        hints.append((x, y, yaw))
    return tuple(hints)


def merge_request(args: argparse.Namespace):
    """The MergeRequest of `skygraph merge ...`."""
    from skygraph.parking.merge import MergeRequest

    return MergeRequest(maps=tuple(args.maps), out=args.out, gate_m=args.gate, hints=parse_hints(args.hint))


def run(args: argparse.Namespace) -> int:
    import sys

    from skygraph.errors import InputError
    from skygraph.parking.merge import run_merge

    outcome = run_merge(merge_request(args))
    merged = outcome.merged
    rms = [a.rms_m for a in merged.alignments[1:] if a.merged and math.isfinite(a.rms_m)]
    print(f"merged {outcome.maps_merged} of {len(merged.alignments)} maps: {len(set(merged.spot_id.tolist()))} spots, "
          f"{len(merged)} corners ({int((merged.maps_seen >= 2).sum())} in several maps)"
          + (f", residual rms {1000 * max(rms):.1f} mm" if rms else ""), file=sys.stderr)
    if outcome.maps_merged < 2:
        raise InputError(args.maps[1], "no map could be registered to the first (too little overlap)")
    return 0
