"""`run_report`: the HTML report of a track or park output directory (`skygraph report`).

A park output directory (spots.csv and distances.csv) gets the lot map, the
car's path and the distances (skygraph.report.park); any other is read as a
track output directory, with the site its summary.json names unless one is
given (skygraph.report.track). With a truth, accuracy against it too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from skygraph.errors import ConfigError, InputError


@dataclass(frozen=True)
class ReportRequest:
    """One `skygraph report` run."""

    directory: Path
    """A skygraph track or park output directory (DIR)."""
    site: Path | None = None
    """site.yaml of a track directory; None: the one DIR/summary.json names (--site)."""
    truth: Path | None = None
    """Ground truth: a skygraph simulate output directory or its truth/; None: the one
    DIR/metrics.json names, if any (--truth)."""
    compare: Mapping[str, Path] = field(default_factory=dict)
    """Label -> another track output directory shown beside DIR (--compare LABEL=DIR)."""
    out: Path | None = None
    """The HTML file to write; an existing directory: report.html in it; None:
    DIR/report.html (--out)."""

    def __post_init__(self):
        object.__setattr__(self, "directory", Path(self.directory))
        for name in ("site", "truth", "out"):
            if isinstance(getattr(self, name), str):
                object.__setattr__(self, name, Path(getattr(self, name)))
        compare = {}
        for label, directory in dict(self.compare).items():
            if not label.strip():
                raise InputError("--compare", f"expected a label for {directory}")
            compare[label] = Path(directory)
        object.__setattr__(self, "compare", compare)

    @property
    def out_file(self) -> Path | None:
        """The HTML file `out` stands for: `out`, or out/report.html when `out` is a
        directory (as `cp FILE DIR` puts the file in DIR); None: the default, DIR/report.html."""
        if self.out is not None and self.out.is_dir():
            return self.out / "report.html"
        return self.out


@dataclass(frozen=True)
class ReportOutcome:
    path: Path
    """The report written."""
    kind: str
    """track or park: the kind of output directory reported on."""


def is_park_directory(directory: Path) -> bool:
    """A park run's outputs are in `directory` (spots.csv and distances.csv)."""
    return (directory / "spots.csv").is_file() and (directory / "distances.csv").is_file()


def site_path(request: ReportRequest) -> Path:
    """The request's site, else the site.yaml DIR/summary.json names."""
    from skygraph.report.track_data import read_json_object

    if request.site is not None:
        return request.site
    summary = request.directory / "summary.json"
    if not summary.is_file():
        raise InputError(request.directory, "no summary.json to name the site: give --site site.yaml")
    named = (read_json_object(summary).get("sources") or {}).get("site")
    if not named or not Path(named).is_file():
        raise ConfigError(summary, f"names the site {named!r}, which is not a file here: give --site site.yaml")
    return Path(named)


def refuse_overwriting_a_non_report(request: ReportRequest) -> None:
    """InputError when the file --out names exists and is not an HTML page: it may be one
    the report reads (summary.json, a CSV, site.yaml) or any other file of the user's."""
    out = request.out_file
    if out is not None and out.is_file() and out.suffix.lower() not in (".html", ".htm"):
        raise InputError(out, "exists and is not an HTML report (an input of the report, or another file): "
                              "refusing to overwrite it; give an .html file or a directory for --out")


def run_report(request: ReportRequest) -> ReportOutcome:
    """Write the report of a park or a track output directory (see the module docstring);
    never over an existing file that is not an HTML page (refuse_overwriting_a_non_report)."""
    refuse_overwriting_a_non_report(request)
    if is_park_directory(request.directory):
        from skygraph.report.park import write_park_report

        if request.site is not None or request.compare:
            raise InputError("--site" if request.site is not None else "--compare",
                             f"{request.directory} is a park output directory: it takes no site or comparison")
        return ReportOutcome(write_park_report(request.directory, request.truth, path=request.out_file), "park")
    from skygraph.config import load_site
    from skygraph.report.track import write_report

    site = load_site(site_path(request))
    return ReportOutcome(write_report(request.directory, site, request.truth, request.compare, request.out_file), "track")
