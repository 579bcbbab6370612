"""The self-contained HTML report of `skygraph track`, `skygraph demo` and `skygraph report`.

    write_report(out_dir, site, truth_dir=None, extra_runs={label: dir})

reads everything from files in the output directories (skygraph.report.track_data),
so it does not depend on how the estimates were made, and writes
DIR/report.html: one page, figures embedded as PNG, no script, no external
file. Its sections are SECTIONS, each shown only when it has something to show
(accuracy needs a truth; paving QC needs targets).
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Callable, Mapping, Sequence

from skygraph.frontend.types import Site
from skygraph.errors import InputError, SkygraphError
from skygraph.outputs import atomic_write_text
from skygraph.report.track_data import ReportData, RunData, load_run, load_truth, truth_dir_from_metrics
from skygraph.report.html import Section, esc, page_html
from skygraph.report.qc import paving_qc_section
from skygraph.report.sections import accuracy_section, overview_section, site_map_section

REPORT_FILE = "report.html"

#: The sections in page order: each builder shows its product or returns None. Parking adds its own.
SECTIONS: tuple[Callable[[ReportData], Section | None], ...] = (
    overview_section, site_map_section, accuracy_section, paving_qc_section,
)


def write_report(out_dir: str | Path, site: Site, truth_dir: str | Path | None = None,
                 extra_runs: Mapping[str, str | Path] | None = None, path: str | Path | None = None) -> Path:
    """DIR/report.html (or `path`) of the track run in `out_dir`, with `extra_runs`
    (label -> another track output directory) compared beside it. The truth is
    `truth_dir`, else the one DIR/metrics.json names (skygraph evaluate's)."""
    out_dir = Path(out_dir)
    runs = [load_run(out_dir, site)]
    runs += [load_run(directory, site, label) for label, directory in (extra_runs or {}).items()]
    if truth_dir is None:
        truth_dir = truth_dir_from_metrics(out_dir)
    return _write(runs, site, truth_dir, Path(path) if path else out_dir / REPORT_FILE,
                  f"skygraph report: {out_dir.resolve().name}")


def write_comparison(path: str | Path, site: Site, runs: Mapping[str, str | Path],
                     truth_dir: str | Path | None = None, title: str = "skygraph: method comparison") -> Path:
    """One report of several track output directories (label -> directory, in page order)."""
    if not runs:
        raise InputError(path, "no run to report on")
    loaded = [load_run(directory, site, label) for label, directory in runs.items()]
    return _write(loaded, site, truth_dir, Path(path), title)


def _write(runs: list[RunData], site: Site, truth_dir, path: Path, title: str) -> Path:
    labels = [r.label for r in runs]
    if len(set(labels)) != len(labels):
        raise InputError(path, f"expected one label per run, got {', '.join(labels)}")
    truth = load_truth(truth_dir, site, runs[0].qc_settings) if truth_dir is not None else None
    evaluations = _evaluations(runs, truth.directory if truth else None)
    generated = _dt.datetime.now().astimezone().isoformat(timespec="minutes")
    data = ReportData(site, tuple(runs), truth, evaluations, title, generated)
    atomic_write_text(path, render_report(data))
    return path


def _evaluations(runs: Sequence[RunData], truth_dir: Path | None) -> dict[str, object]:
    """skygraph evaluate's comparison of each run with the truth (the numbers of metrics.json)."""
    if truth_dir is None:
        return {}
    from skygraph.evaluate import evaluate_dirs

    out: dict[str, object] = {}
    for run in runs:
        try:
            out[run.label] = evaluate_dirs(run.directory, truth_dir)
        except SkygraphError as exc:
            out[run.label] = exc.message
    return out


def render_report(data: ReportData, sections: Sequence[Callable[[ReportData], Section | None]] | None = None) -> str:
    """The report page as HTML text."""
    import matplotlib

    from skygraph import __version__

    built = []
    with matplotlib.rc_context({"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9,
                                "font.family": "DejaVu Sans"}):
        for builder in sections or SECTIONS:
            section = builder(data)
            if section is not None:
                built.append(section)
    runs = ", ".join(f"{r.label} ({r.directory})" for r in data.runs)
    subtitle = esc(f"{runs}" + (f" · truth: {data.truth.directory}" if data.truth else "") + f" · {data.generated}")
    footer = (f"Written by skygraph {esc(__version__)} on {esc(data.generated)}. Everything on this page, figures "
              f"included, is in this one file: it opens without a network.")
    return page_html(data.title, subtitle, built, footer)
