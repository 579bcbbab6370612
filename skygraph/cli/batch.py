"""`skygraph batch`: `skygraph track` over many flight directories, locally or on a Dask cluster.

The options become a `skygraph.paving.batch.BatchRequest`; `run_batch` does the work.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "track many flights on a local process pool or a Dask cluster"

_LAYOUT = (
    "Each FLIGHT_DIR holds one flight as skygraph simulate writes it: the video (the one .mp4/.mov/... file), "
    "camera.yaml and site.yaml. An optional flight.yaml there gives name (its output directory), video, camera, "
    "site (file names relative to the flight) and track (skygraph track options for this flight by long name, "
    "e.g. {method: smoother, telemetry: DJI_0001.SRT, gps: {roller1: gps/roller1.csv}}; they override the "
    "batch-wide ones option by option). Writes DIR/<flight>/ (what skygraph track writes, plus track.log) and "
    "DIR/batch.json (per-flight status, wall and CPU time, errors, and the skygraph track command of each "
    "flight). Exit status 0 when every flight succeeded, 1 when any failed, 2 on bad arguments, 130 on "
    "Ctrl-C."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from skygraph.cli.track import add_batch_wide_arguments

    parser.description = f"{HELP}. {_LAYOUT}"
    parser.add_argument("flights", metavar="FLIGHT_DIR", type=Path, nargs="+", help="flight directories")
    parser.add_argument("--out", metavar="DIR", type=Path, required=True,
                        help="output directory: DIR/<flight>/ per flight and DIR/batch.json (created if missing)")
    where = parser.add_argument_group("where the flights run")
    where.add_argument("--workers", metavar="N", type=int,
                       help="local worker processes, one flight each at a time (default: the CPUs available, "
                            "at most one per flight)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the flights on this Dask distributed cluster instead (its scheduler's address, "
                            "e.g. tcp://10.0.0.5:8786): its workers need skygraph installed and the flight and "
                            "output paths visible at the same absolute paths")
    where.add_argument("--connect-timeout", metavar="S", type=float, default=20.0,
                       help="with --scheduler: seconds to wait for the scheduler (default 20)")
    parser.add_argument("--camera", metavar="camera.yaml", type=Path,
                        help="camera for the flights without their own camera.yaml")
    parser.add_argument("--site", metavar="site.yaml", type=Path,
                        help="site for the flights without their own site.yaml")
    group = parser.add_argument_group(
        "track options", "as for skygraph track, for every flight (per-flight files and clocks, --gps, "
                         "--telemetry, --video-start, --log-start-time, go in flight.yaml)")
    add_batch_wide_arguments(group)  # track's own options, so both commands always agree


def run(args: argparse.Namespace) -> int:
    from skygraph.cli.track import batch_wide_fields
    from skygraph.paving.batch import BatchRequest, run_batch

    request = BatchRequest(flights=tuple(args.flights), out=args.out, track=batch_wide_fields(args),
                           camera=args.camera, site=args.site, workers=args.workers, scheduler=args.scheduler,
                           connect_timeout_s=args.connect_timeout)
    progress = _Progress()
    try:
        outcome = run_batch(request, progress.start, progress.show)
    finally:
        progress.close()
    if outcome.interrupted:
        raise KeyboardInterrupt  # batch.json says which flights finished: the CLI's one line and 130
    failed = outcome.failed
    flights = len(outcome.names)
    if not failed:
        print(f"batch: {_flights(flights)} tracked in {outcome.wall_s:.1f} s; {outcome.record}", file=sys.stderr)
        return 0
    first = failed[0]
    more = f"; first: {first.name}: {first.error_line()}" if len(failed) > 1 else f": {first.error_line()}"
    print(f"skygraph: error: {outcome.record}: {len(failed)} of {flights} flights failed "
          f"({', '.join(r.name for r in failed)}){more}", file=sys.stderr)
    return 1


class _Progress:
    """The batch's lines on stderr: where it runs, then a bar and a line per flight as each finishes."""

    def __init__(self):
        self.bar = None

    def start(self, flights: int, where: str) -> None:
        from tqdm import tqdm

        print(f"batch: {_flights(flights)} on {where}", file=sys.stderr)
        self.bar = tqdm(total=flights, unit="flight", desc="batch", file=sys.stderr, disable=None, dynamic_ncols=True)

    def show(self, result) -> None:
        if result.ok:
            line = f"batch: {result.name}: ok ({result.wall_s:.1f} s wall, {result.cpu_s:.1f} s CPU)"
        else:
            line = f"batch: {result.name}: {result.status}: {result.error_line()}"
        self.bar.write(line, file=sys.stderr)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _flights(n: int) -> str:
    return f"{n} flight{'s' if n != 1 else ''}"
