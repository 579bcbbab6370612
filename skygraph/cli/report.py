"""`skygraph report`: the HTML report of a track output directory, again or with more in it.

The options become a `ReportRequest`; `run_report` (skygraph.report.run) does the work.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "write the HTML report of track output directories (with --truth: accuracy too)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write DIR/report.html from the files of a skygraph track output directory: run summary, site map, "
        "paving QC (pass counts, speed, stops) and, with a ground truth (--truth, or the one DIR/metrics.json "
        "names), accuracy against it; or of a skygraph park output directory (spots.csv and distances.csv): "
        "the lot map, the car's path, distances over time and, with a truth, the thesis's Table 3.1. One "
        "self-contained page: figures embedded, no network needed."
    )
    parser.add_argument("directory", metavar="DIR", type=Path, help="a skygraph track or park output directory")
    parser.add_argument("--site", metavar="site.yaml", type=Path,
                        help="the site (default: the site.yaml DIR/summary.json names)")
    parser.add_argument("--truth", metavar="DIR", type=Path,
                        help="ground truth: a skygraph simulate output directory or its truth/")
    parser.add_argument("--compare", metavar="LABEL=DIR", action="append", default=[],
                        help="another track output directory to show beside DIR, under LABEL (repeatable)")
    parser.add_argument("--out", metavar="FILE.html", type=Path, help="where to write it; an existing directory gets report.html in it; an existing file "
                             "that is not .html is refused, not overwritten (default DIR/report.html)")


def _compare(values: list[str]) -> dict[str, Path]:
    from skygraph.errors import InputError

    runs: dict[str, Path] = {}
    for value in values:
        label, sep, directory = value.partition("=")
        if not sep or not label.strip() or not directory:
            raise InputError("--compare", f"expected LABEL=DIR, got {value!r}")
        if label in runs:
            raise InputError("--compare", f"label {label!r} given twice")
        runs[label.strip()] = Path(directory)
    return runs


def report_request(args: argparse.Namespace):
    """The ReportRequest of `skygraph report ...`."""
    from skygraph.report.run import ReportRequest

    compare = _compare(args.compare)  # a usage mistake is told before any file is read
    return ReportRequest(directory=args.directory, site=args.site, truth=args.truth, compare=compare, out=args.out)


def run(args: argparse.Namespace) -> int:
    import sys

    from skygraph.report.run import run_report

    outcome = run_report(report_request(args))
    print(f"report: {outcome.path}", file=sys.stderr)
    return 0
