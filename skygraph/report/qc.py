"""The paving QC section of the report: pass-count maps, area by pass count, speed profile, stops.

It reads the QC products each run directory holds (qc.json and its CSVs, see
skygraph.paving.qc), and the QC of the true trajectories when there is a truth.
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.report.track_data import QcView, ReportData
from skygraph.report.html import (
    TRUTH_COLOUR, Raw, Section, esc, figure_html, fmt, new_figure, note_html, pct, run_cell, run_colour, table_html,
    tiles_html,
)


def qc_run_index(data: ReportData) -> int:
    """The run whose QC is shown in detail: the most accurate against the truth (lowest
    mean p95 over the targets) when there is one, else the first run."""
    best, best_p95 = 0, math.inf
    for i, run in enumerate(data.runs):
        evaluation = data.evaluations.get(run.label)
        if evaluation is None or isinstance(evaluation, str) or not evaluation.targets:
            continue
        p95 = [m.horizontal.p95 for m in evaluation.targets.values()]
        value = float(np.mean(p95)) if all(math.isfinite(v) for v in p95) else math.inf
        if value < best_p95:
            best, best_p95 = i, value
    return best


def paving_qc_section(data: ReportData) -> Section | None:
    index = qc_run_index(data)
    run = data.runs[index]
    if not run.qc:
        return None
    truth_qc = data.truth.qc if data.truth is not None else {}
    parts = []
    if len(data.runs) > 1:
        why = " (the most accurate run against the truth)" if index != 0 or data.truth is not None else ""
        parts.append(f"<p>Quality-control products from the <b>{esc(run.label)}</b> estimates{esc(why)}; "
                     f"the other runs are compared at the end of each target.</p>")
    settings = run.qc_settings or {}
    stops = settings.get("stops") or {}
    passes = settings.get("passes") or {}
    for target in data.site.targets:
        view = run.qc.get(target.name)
        if view is None:
            continue
        parts.append(f"<h3>{esc(target.name)} ({esc(target.kind)})</h3>")
        if view.record.get("note"):
            parts.append(note_html(view.record["note"]))
            continue
        parts.append(tiles_html(_qc_tiles(view)))
        if view.pass_map is not None:
            parts.append(_pass_map_block(data, target.name, view, truth_qc.get(target.name), passes))
        if len(view.speed_t_s):
            parts.append(_speed_figure(target.name, view, truth_qc.get(target.name), stops, run_colour(index)))
            parts.append(_stops_table(view))
        if len(data.runs) > 1 or truth_qc.get(target.name) is not None:
            parts.append(_qc_comparison(data, target.name))
    return Section("paving-qc", "Paving QC", "".join(parts))


def _qc_tiles(view: QcView) -> list[tuple[str, str, str]]:
    r = view.record
    speed = r.get("speed") or {}
    stops = r.get("stops") or []
    tiles = [
        ("distance travelled", fmt(r.get("distance_m"), 1, " m"),
         f"{fmt(r.get('start_t'), 1)}–{fmt(r.get('end_t'), 1)} s"),
        ("working speed", fmt(speed.get("median_moving_m_per_min"), 1, " m/min"),
         f"median while moving; max {fmt(speed.get('max_m_per_min'), 1)}"),
        ("stops", str(len(stops)), f"{fmt(r.get('stopped_s'), 1)} s standing in all"),
    ]
    p = r.get("passes")
    if p:
        by_count = p.get("area_by_count_m2") or {}
        two_plus = sum(v for k, v in by_count.items() if int(k) >= 2)
        tiles += [
            ("passes", str(p.get("count", "–")),
             f"{p.get('working_width_m')} m working width"
             + (" (assumed)" if p.get("working_width_source") == "default" else "")),
            ("area covered", fmt(p.get("covered_area_m2"), 1, " m²"),
             f"{fmt(two_plus, 1)} m² twice or more; most {p.get('max_count', '–')}×"),
        ]
    return tiles


def _pass_colours(max_count: int):
    from matplotlib.colors import BoundaryNorm, ListedColormap
    import matplotlib as mpl

    top = max(max_count, 1)
    # Light for one pass, dark for many; a cell never rolled stays the page's white.
    colours = [mpl.colormaps["viridis_r"](0.08 + 0.84 * k / max(top - 1, 1)) for k in range(top)]
    return ListedColormap(colours), BoundaryNorm(np.arange(0.5, top + 1.5), top)


def _pass_map_block(data: ReportData, name: str, view: QcView, truth: QcView | None, settings: dict) -> str:
    p = view.record.get("passes") or {}
    maps = [(view.pass_map, "estimate")]
    if truth is not None and truth.pass_map is not None and truth.pass_map.counts.size:
        maps.append((truth.pass_map, "truth"))
    top = max(int(m.counts.max()) if m.counts.size else 0 for m, _ in maps)
    cmap, norm = _pass_colours(top)
    extents = [(m.x0_m, m.x0_m + m.shape[1] * m.cell_m, m.y0_m, m.y0_m + m.shape[0] * m.cell_m)
               for m, _ in maps if m.counts.size]
    if not extents:
        return note_html(f"{name}: no pass: the machine did not move")
    x0, x1 = min(e[0] for e in extents) - 1, max(e[1] for e in extents) + 1
    y0, y1 = min(e[2] for e in extents) - 1, max(e[3] for e in extents) + 1
    panel_w = 10.0 / len(maps) if (x1 - x0) < 2.2 * (y1 - y0) else 10.0
    side_by_side = panel_w < 10.0
    rows, cols = (1, len(maps)) if side_by_side else (len(maps), 1)
    height = float(np.clip(panel_w * (y1 - y0) / (x1 - x0), 2.2, 4.5)) * rows + 0.8
    fig, axes = new_figure(10.0, height, rows, cols)
    image = None
    for ax, (m, title) in zip(axes.ravel(), maps):
        if m.counts.size:
            image = ax.imshow(np.ma.masked_equal(m.counts, 0), origin="lower", cmap=cmap, norm=norm,
                              extent=(m.x0_m, m.x0_m + m.shape[1] * m.cell_m, m.y0_m, m.y0_m + m.shape[0] * m.cell_m),
                              interpolation="nearest", zorder=2)
        for marker in data.site.feature_markers:
            x, y = marker.site_t_marker[:2]
            if x0 <= x <= x1 and y0 <= y <= y1:
                ax.plot(x, y, marker="s", color="#333333", markersize=4)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    if image is not None:
        bar = fig.colorbar(image, ax=axes.ravel().tolist(), ticks=np.arange(1, top + 1), shrink=0.9)
        bar.set_label("passes")
    source = p.get("working_width_source")
    width_note = (f"working width {p.get('working_width_m')} m from site.yaml" if source == "site.yaml" else
                  f"working width {p.get('working_width_m')} m assumed (site.yaml gives none for {name})")
    cell = p.get("cell_m", settings.get("cell_m"))
    caption = (f"{esc(name)}: distinct passes of the drum over each {cell} m cell ({esc(width_note)}). A pass is one "
               f"traversal; going back over the same strip is a second pass; standing still adds none. Cells are "
               f"counted when the drum's axis sweeps over their centre; the drums' reach ahead of and behind the "
               f"marker is not added, so pass ends are a little short. Grid in <code>{esc(p.get('file', ''))}</code>.")
    parts = [figure_html(fig, f"{name} pass-count map", caption), _area_by_count(view, truth, name)]
    return "".join(parts)


def _area_by_count(view: QcView, truth: QcView | None, name: str) -> str:
    estimate = {int(k): v for k, v in ((view.record.get("passes") or {}).get("area_by_count_m2") or {}).items()}
    truth_counts = {}
    if truth is not None and truth.record.get("passes"):
        truth_counts = {int(k): v for k, v in truth.record["passes"]["area_by_count_m2"].items()}
    counts = sorted(set(estimate) | set(truth_counts))
    if not counts:
        return ""
    total = sum(estimate.values()) or 1.0
    header = ["passes", "area m²", "share %"] + (["truth m²"] if truth_counts else [])
    rows = [(f"{k}×", fmt(estimate.get(k, 0.0), 2), pct(estimate.get(k, 0.0) / total),
             *([fmt(truth_counts.get(k, 0.0), 2)] if truth_counts else [])) for k in counts]
    return table_html(header, rows, caption=f"{esc(name)}: area rolled, by number of passes.")


def _speed_figure(name: str, view: QcView, truth: QcView | None, stop_settings: dict, colour: str) -> str:
    fig, axes = new_figure(10.0, 3.2)
    ax = axes[0, 0]
    for k, stop in enumerate(view.record.get("stops") or [], start=1):
        ax.axvspan(stop["start_t"], stop["end_t"], color="#f2c14e", alpha=0.35, linewidth=0)
        ax.text((stop["start_t"] + stop["end_t"]) / 2, 0, f"stop {k}", ha="center", va="bottom", fontsize=7)
    if truth is not None and len(truth.speed_t_s):
        ax.plot(truth.speed_t_s, truth.speed_m_per_min, color=TRUTH_COLOUR, linestyle="--", linewidth=0.9,
                label="truth")
    ax.plot(view.speed_t_s, view.speed_m_per_min, color=colour, linewidth=1.4, label="estimate")
    threshold = 60 * stop_settings.get("stop_speed_mps", float("nan"))
    if math.isfinite(threshold):
        ax.axhline(threshold, color="#b35900", linestyle=":", linewidth=0.9, label=f"stop below {threshold:g} m/min")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/min)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncols=3, frameon=False)
    window = stop_settings.get("speed_window_s")
    minimum = stop_settings.get("min_stop_s")
    return figure_html(fig, f"{name} speed profile",
                       f"{esc(name)}: speed smoothed over {window} s windows, in metres per minute; shaded: stops "
                       f"(below the threshold for at least {minimum} s). Series in "
                       f"<code>{esc((view.record.get('speed') or {}).get('file', ''))}</code>.")


def _stops_table(view: QcView) -> str:
    stops = view.record.get("stops") or []
    if not stops:
        return note_html("No stops.")
    rows = []
    for k, s in enumerate(stops, start=1):
        notes = ", ".join(n for n, flag in (("already stopped at the start", s.get("open_start")),
                                           ("still stopped at the end", s.get("open_end"))) if flag)
        rows.append((k, f"{s['start_t']:.2f} (frame {s['start_frame']})", f"{s['end_t']:.2f} (frame {s['end_frame']})",
                     fmt(s["duration_s"], 1), fmt(s["x"], 2), fmt(s["y"], 2), notes or ""))
    return table_html(("stop", "start s", "end s", "duration s", "east m", "north m", "note"), rows,
                      caption="Stops, with the mean position while standing.")


def _qc_comparison(data: ReportData, name: str) -> str:
    from skygraph.estimation.qc import compare_pass_maps

    truth = data.truth.qc.get(name) if data.truth is not None else None
    rows = []
    entries = [(i, run, run.qc.get(name)) for i, run in enumerate(data.runs)]
    if truth is not None:
        entries.append((None, None, truth))
    for i, run, view in entries:
        if view is None or view.record.get("note"):
            continue
        r = view.record
        p = r.get("passes") or {}
        agreement = "–"
        if truth is not None and view is not truth and view.pass_map is not None and truth.pass_map is not None:
            try:
                agreement = pct(compare_pass_maps(view.pass_map, truth.pass_map).exact)
            except ValueError:
                pass
        label = Raw("<b>truth</b>") if run is None else run_cell(i, run)
        by_count = p.get("area_by_count_m2") or {}
        two_plus = sum(v for k, v in by_count.items() if int(k) >= 2) if p else None
        rows.append((label, p.get("count", "–"), fmt(p.get("covered_area_m2"), 1), fmt(two_plus, 1),
                     len(r.get("stops") or []), fmt(r.get("stopped_s"), 1),
                     fmt((r.get("speed") or {}).get("median_moving_m_per_min"), 1),
                     *((agreement,) if truth is not None else ())))
    header = ["run", "passes", "area m²", "2× or more m²", "stops", "standing s", "working speed m/min"]
    if truth is not None:
        header.append("cells as true %")
    caption = f"{esc(name)}: QC products of every run"
    if truth is not None:
        caption += ("; cells as true: the share of cells (rolled in either map) with the true pass count. A cell "
                    "whose centre lies within a few centimetres of a swath edge flips with an error that small, so "
                    "compare the areas too")
    return table_html(header, rows, caption=caption + ".")
