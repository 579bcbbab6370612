"""`skygraph demo`: the main job end to end on a built-in simulated flight.

Simulate a paving flight, track it with every method built so far, evaluate
each against the truth, print the comparison and write one report of them all
(DIR/report.html). Each step is the same subcommand a user would run, so the
demo exercises the real CLI paths.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from skygraph.errors import InputError

#: (directory name, extra track arguments, what it is)
METHODS = (
    ("pnp_paper", ["--method", "pnp", "--plane-z0"], "per-frame PnP, target on the z = 0 plane (the paving paper)"),
    ("pnp", ["--method", "pnp"], "per-frame PnP, target at its marker height"),
    ("filter", ["--method", "filter"], "Kalman filter on the per-frame estimates"),
    ("filter_rts", ["--method", "filter", "--rts"], "Kalman filter + RTS smoother"),
    ("smoother", ["--method", "smoother"], "factor-graph batch smoother (all corners, survey priors)"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output directory (default: ./demo_out)")
    parser.add_argument("--frames", type=int, default=100, help="frames to simulate (default 100, 4 s at 25 fps)")
    parser.add_argument("--width", type=int, default=1920, help="image width in pixels (default 1920; 3840 is 4K)")
    parser.add_argument("--altitude", type=float, default=20.0, help="drone altitude in metres (default 20)")
    parser.add_argument("--seed", type=int, default=1, help="random seed of the simulated flight")


def _step(title: str, argv: list[str]) -> None:
    from skygraph.cli import main

    print(f"\n== {title}\n   skygraph {' '.join(argv)}", flush=True)
    started = time.perf_counter()
    code = main(argv)
    if code != 0:
        raise InputError(None, f"demo step failed ({title}): skygraph {' '.join(argv)} exited with {code}")
    print(f"   ({time.perf_counter() - started:.1f} s)", flush=True)


def run(args: argparse.Namespace) -> int:
    if args.frames < 2:
        raise InputError(None, f"--frames: expected at least 2, got {args.frames}")
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a directory (expected the demo's output directory)")
    flight = out / "flight"
    _step(
        "simulate a paving flight",
        ["simulate", "paving", "--out", str(flight), "--seed", str(args.seed), "--frames", str(args.frames),
         "--width", str(args.width), "--altitude", str(args.altitude)],
    )
    rows = []
    for name, extra, what in METHODS:
        estimate = out / name
        _step(f"track: {what}", ["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                                 "--site", str(flight / "site.yaml"), *extra, "--no-report", "--out", str(estimate)])
        _step(f"evaluate {name}", ["evaluate", "--estimate", str(estimate), "--truth", str(flight)])
        rows.append((name, what, json.loads((estimate / "metrics.json").read_text())))
    _print_comparison(rows)
    _write_report(out, flight)
    print(f"\nEverything is in {out}/", file=sys.stderr)
    return 0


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
