"""`skygraph batch`: `skygraph track` over many flight directories, locally or on a Dask cluster."""

from __future__ import annotations

import argparse
import os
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
    from skygraph.paving.batch import batch_wide_actions, track_parser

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
    for action in batch_wide_actions(track_parser()):
        group._add_action(action)  # track's own options, so both commands always agree


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from skygraph.paving.batch import connect, dask_results, local_results
    from skygraph.paving.track import Stopwatch

    clock = Stopwatch()
    order, jobs, results = _prepare(args, _check_arguments(args))
    client = connect(args.scheduler, args.connect_timeout) if args.scheduler else None
    args.out.mkdir(parents=True, exist_ok=True)
    workers = _workers(args, len(jobs))
    print(f"batch: {_flights(len(order))} on {args.scheduler or f'a local pool of {workers}'}", file=sys.stderr)
    progress = tqdm(total=len(order), unit="flight", desc="batch", file=sys.stderr, disable=None, dynamic_ncols=True)
    for result in results.values():
        _show(progress, result)
    interrupted = False
    try:
        stream = dask_results(client, jobs) if client else local_results(jobs, workers)
        for result in stream:
            results[result.name] = result
            _show(progress, result)
            _write_record(args, order, results, clock.read())  # a long batch shows its state as it goes
    except KeyboardInterrupt:
        interrupted = True
    finally:
        progress.close()
        if client is not None:
            client.close()
    path = _write_record(args, order, results, clock.read())
    if interrupted:
        raise KeyboardInterrupt  # batch.json says which flights finished: the CLI's one line and 130
    failed = [results[n] for n in order if not results[n].ok]
    if not failed:
        print(f"batch: {_flights(len(order))} tracked in {clock.read().wall_s:.1f} s; {path}", file=sys.stderr)
        return 0
    first = failed[0]
    more = f"; first: {first.name}: {first.error_line()}" if len(failed) > 1 else f": {first.error_line()}"
    print(f"skygraph: error: {path}: {len(failed)} of {len(order)} flights failed "
          f"({', '.join(r.name for r in failed)}){more}", file=sys.stderr)
    return 1


def _prepare(args: argparse.Namespace, flights: list[Path]):
    """(flight names in the order given, the jobs to run, {name: FlightResult} of the flights
    that failed already: no video, a bad flight.yaml). InputError when two flights share a name."""
    from skygraph.paving.batch import FlightResult, batch_wide_actions, batch_wide_tokens, flight_name, prepare_flight
    from skygraph.paving.batch import track_parser
    from skygraph.errors import InputError, SkygraphError

    wide = batch_wide_tokens(args, batch_wide_actions(track_parser()))
    results: dict[str, FlightResult] = {}
    jobs = []
    names: dict[str, Path] = {}
    for flight in flights:
        try:
            name = flight_name(flight)
            failure = None
        except SkygraphError as exc:
            name, failure = flight.resolve().name, exc
        if name in names:
            raise InputError(flight, f"two flights named {name!r} ({names[name]} and {flight}): their outputs "
                                     f"would share {args.out / name}; give one a name in its flight.yaml")
        names[name] = flight
        if failure is None:
            try:
                jobs.append(prepare_flight(flight, args.out, wide, args.camera, args.site))
            except SkygraphError as exc:
                failure = exc
        if failure is not None:
            results[name] = FlightResult(name, str(flight.resolve()), "failed", error_file=failure.source,
                                         error=" ".join(failure.message.split()))
    return list(names), jobs, results


def _flights(n: int) -> str:
    return f"{n} flight{'s' if n != 1 else ''}"


def _check_arguments(args: argparse.Namespace) -> list[Path]:
    from skygraph.errors import InputError

    if args.workers is not None and args.scheduler:
        raise InputError("--workers", "expected either --workers (the local pool) or --scheduler (the Dask "
                                      "cluster's own workers), got both")
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", f"expected a positive number of processes, got {args.workers}")
    if args.connect_timeout <= 0:
        raise InputError("--connect-timeout", f"expected a positive number of seconds, got {args.connect_timeout:g}")
    if args.out.exists() and not args.out.is_dir():
        raise InputError(args.out, "exists and is not a directory")
    for option in ("camera", "site"):
        path = getattr(args, option)
        if path is not None and not path.is_file():
            raise InputError(path, "no such file" if not path.exists() else "not a file")
    for flight in args.flights:
        if not flight.exists():
            raise InputError(flight, "no such flight directory")
        if not flight.is_dir():
            raise InputError(flight, "expected a flight directory (video, camera.yaml, site.yaml), got a file")
    seen: dict[Path, Path] = {}
    for flight in args.flights:
        if flight.resolve() in seen:
            raise InputError(flight, f"given twice (also as {seen[flight.resolve()]})")
        seen[flight.resolve()] = flight
    return list(args.flights)


def _workers(args: argparse.Namespace, flights: int) -> int:
    if args.workers is not None:
        return min(args.workers, max(flights, 1))
    return max(1, min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1,
                      flights))


def _show(progress, result) -> None:
    if result.ok:
        line = f"batch: {result.name}: ok ({result.wall_s:.1f} s wall, {result.cpu_s:.1f} s CPU)"
    else:
        line = f"batch: {result.name}: {result.status}: {result.error_line()}"
    progress.write(line, file=sys.stderr)
    progress.update(1)


def _write_record(args: argparse.Namespace, order: list[str], results: dict, timing) -> Path:
    from skygraph import __version__
    from skygraph.outputs import write_json

    flights = [results[n].record() if n in results else {"name": n, "status": "not run"} for n in order]
    counts: dict[str, int] = {}
    for flight in flights:
        counts[flight["status"]] = counts.get(flight["status"], 0) + 1
    record = {
        "skygraph": __version__,
        "scheduler": args.scheduler or "local",
        "workers": None if args.scheduler else _workers(args, len(order)),
        "counts": counts,
        "wall_s": round(timing.wall_s, 3),
        "cpu_s": round(sum(f.get("cpu_s", 0.0) for f in flights), 3),
        "cpu_s_note": "sum of the flights' worker-process CPU times (each flight's cpu_shared says whether it "
                      "shared its process with another flight, whose CPU it then counts too)",
        "flights": flights,
    }
    path = args.out / "batch.json"
    write_json(path, record)
    return path
