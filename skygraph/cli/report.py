"""`skygraph report`: the HTML report of a track output directory, again or with more in it."""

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
    parser.add_argument("--out", metavar="FILE.html", type=Path, help="where to write it (default DIR/report.html)")


def _site_path(args: argparse.Namespace) -> Path:
    from skygraph.errors import ConfigError, InputError
    from skygraph.report.track_data import read_json_object

    if args.site is not None:
        return args.site
    summary = args.directory / "summary.json"
    if not summary.is_file():
        raise InputError(args.directory, "no summary.json to name the site: give --site site.yaml")
    named = (read_json_object(summary).get("sources") or {}).get("site")
    if not named or not Path(named).is_file():
        raise ConfigError(summary, f"names the site {named!r}, which is not a file here: give --site site.yaml")
    return Path(named)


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


def run(args: argparse.Namespace) -> int:
    import sys

    from skygraph.config import load_site
    from skygraph.report.track import write_report

    compare = _compare(args.compare)  # a usage mistake is told before any file is read
    if (args.directory / "spots.csv").is_file() and (args.directory / "distances.csv").is_file():
        from skygraph.errors import InputError
        from skygraph.report.park import write_park_report

        if args.site is not None or compare:
            raise InputError("--site" if args.site is not None else "--compare",
                             f"{args.directory} is a park output directory: it takes no site or comparison")
        path = write_park_report(args.directory, args.truth, path=args.out)
        print(f"report: {path}", file=sys.stderr)
        return 0
    site = load_site(_site_path(args))
    path = write_report(args.directory, site, args.truth, compare, args.out)
    print(f"report: {path}", file=sys.stderr)
    return 0
