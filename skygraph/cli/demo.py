"""`skygraph demo`: the main job end to end on a built-in simulated flight.

Simulate a paving flight, track it with every method built so far, evaluate
each against the truth, print the comparison and write one report of them all
(DIR/report.html). Each step calls the pipeline function behind a subcommand
(skygraph.pipelines) and prints what that subcommand prints, after the command
line that would do the same step.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

from skygraph.errors import InputError

#: (directory name, TrackRequest fields, what it is)
METHODS = (
    ("pnp_paper", {"method": "pnp", "plane_z0": True}, "per-frame PnP, target on the z = 0 plane (the paving paper)"),
    ("pnp", {"method": "pnp"}, "per-frame PnP, target at its marker height"),
    ("filter", {"method": "filter"}, "Kalman filter on the per-frame estimates"),
    ("filter_rts", {"method": "filter", "rts": True}, "Kalman filter + RTS smoother"),
    ("smoother", {"method": "smoother"}, "factor-graph batch smoother (all corners, survey priors)"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output directory (default: ./demo_out)")
    parser.add_argument("--frames", type=int, default=100, help="frames to simulate (default 100, 4 s at 25 fps)")
    parser.add_argument("--width", type=int, default=1920, help="image width in pixels (default 1920; 3840 is 4K)")
    parser.add_argument("--altitude", type=float, default=20.0, help="drone altitude in metres (default 20)")
    parser.add_argument("--seed", type=int, default=1, help="random seed of the simulated flight")


def _step(title: str, argv: list[str], work: Callable[..., None], *work_args) -> None:
    """One step: its title and command line, then `work(*work_args)`. A step that fails
    prints the error as the command would, and the demo stops with the command that failed."""
    from skygraph.datasets.errors import DataFileError
    from skygraph.errors import SkygraphError

    command = f"skygraph {' '.join(argv)}"
    print(f"\n== {title}\n   {command}", flush=True)
    started = time.perf_counter()
    try:
        work(*work_args)
    except (SkygraphError, DataFileError) as exc:
        print(f"skygraph: error: {str(exc).strip()}", file=sys.stderr)
        raise InputError(None, f"demo step failed ({title}): {command} exited with 2") from None
    except KeyboardInterrupt:
        print("skygraph: error: interrupted", file=sys.stderr)
        raise InputError(None, f"demo step failed ({title}): {command} exited with 130") from None
    print(f"   ({time.perf_counter() - started:.1f} s)", flush=True)


def run(args: argparse.Namespace) -> int:
    from skygraph.evaluate import EvaluateRequest
    from skygraph.paving.request import TrackRequest

    if args.frames < 2:
        raise InputError(None, f"--frames: expected at least 2, got {args.frames}")
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a directory (expected the demo's output directory)")
    flight = out / "flight"
    _step("simulate a paving flight",
          ["simulate", "paving", "--out", str(flight), "--seed", str(args.seed), "--frames", str(args.frames),
           "--width", str(args.width), "--altitude", str(args.altitude)],
          _simulate, flight, args)
    rows = []
    for name, fields, what in METHODS:
        estimate = out / name
        request = TrackRequest(video=flight / "video.mp4", camera=flight / "camera.yaml", site=flight / "site.yaml",
                               out=estimate, report=False, **fields)
        _step(f"track: {what}", ["track", *request.command_line()], _track, request)
        _step(f"evaluate {name}", ["evaluate", "--estimate", str(estimate), "--truth", str(flight)],
              _evaluate, EvaluateRequest(estimate=estimate, truth=flight))
        rows.append((name, what, json.loads((estimate / "metrics.json").read_text())))
    _print_comparison(rows)
    _write_report(out, flight)
    print(f"\nEverything is in {out}/", file=sys.stderr)
    return 0


def _simulate(flight: Path, args: argparse.Namespace) -> None:
    from skygraph.cli.simulate import paving_lines
    from skygraph.paving.simulate import PavingSimulationRequest, paving_config, run_paving_simulation

    request = PavingSimulationRequest(out=flight, flight=paving_config(seed=args.seed, frames=args.frames,
                                                                       width_px=args.width, altitude_m=args.altitude))
    for line in paving_lines(request, run_paving_simulation(request)):
        print(line)


def _track(request) -> None:
    from skygraph.paving.run import run_track

    outcome = run_track(request)
    for line in outcome.closing_lines():
        print(line, file=sys.stderr)
    if outcome.partial:
        raise KeyboardInterrupt  # the demo goes no further on a cut-short flight


def _evaluate(request) -> None:
    from skygraph.evaluate import format_table, run_evaluate

    print(format_table(run_evaluate(request).evaluation))


def _cm(value) -> str:
    return "    n/a" if value is None else f"{100 * value:7.2f}"


def _print_comparison(rows) -> None:
    print("\n== comparison (horizontal error of each target, cm)")
    print(f"{'method':<10} {'target':<10} {'coverage':>8} {'p50':>7} {'p95':>7} {'rms':>7}  what")
    for name, what, metrics in rows:
        for target, m in metrics.get("targets", {}).items():
            h = m["horizontal"]
            coverage = "n/a" if m["coverage"] is None else f"{100 * m['coverage']:.1f}%"
            print(f"{name:<10} {target:<10} {coverage:>8} {_cm(h['p50'])} {_cm(h['p95'])} {_cm(h['rms'])}  {what}")


def _write_report(out: Path, flight: Path) -> None:
    """One report of every method, against the flight's truth, at DIR/report.html."""
    from skygraph.config import load_site
    from skygraph.report.track import write_comparison

    print("\n== report: every method against the truth", flush=True)
    started = time.perf_counter()
    path = write_comparison(out / "report.html", load_site(flight / "site.yaml"),
                            {name: out / name for name, _, _ in METHODS}, flight,
                            title="skygraph demo: every method on a simulated paving flight")
    print(f"   {path} ({time.perf_counter() - started:.1f} s)", flush=True)
