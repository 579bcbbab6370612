"""The report's sections common to every product: overview, site map, accuracy against a truth.

A section builder takes the ReportData (what the output directories hold) and
returns a Section, or None when it has nothing to show; skygraph.report.track.SECTIONS
puts them in page order, with each product's own (skygraph.report.qc).
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.estimation.metrics import P_1SIGMA, P_2SIGMA, PERCENTILES, join_by_frame
from skygraph.report.track_data import ReportData, RunData
from skygraph.report.html import (
    TRUTH_COLOUR, Raw, Section, cm, esc, figure_html, fmt, new_figure, note_html, pct, run_cell, run_colour,
    table_html, tiles_html,
)


# ---------------------------------------------------------------------------
# overview


def overview_section(data: ReportData) -> Section | None:
    primary = data.runs[0]
    s = primary.summary
    parts = []
    video = (s.get("sources") or {}).get("video")
    frames, rate = s.get("frames_read"), s.get("frame_rate_hz")
    if frames is not None and rate:
        intro = f"{frames} video frames at {rate:g} fps ({frames / rate:.1f} s of flight)"
        parts.append(f"<p>{esc(intro)}{' from ' + '<code>' + esc(video) + '</code>' if video else ''}; "
                     f"{len(data.site.feature_markers)} surveyed feature markers, "
                     f"{len(data.site.targets)} target{'s' if len(data.site.targets) != 1 else ''} "
                     f"({esc(', '.join(f'{t.name} ({t.kind})' for t in data.site.targets) or 'none')}).</p>")
    for run in data.runs:
        if run.summary.get("fallback"):
            parts.append(note_html(f"{run.label}: {run.summary['fallback']}", "warn"))
        if run.summary.get("partial"):
            parts.append(note_html(f"{run.label}: the run was interrupted; it covers the first "
                                   f"{run.summary.get('frames_read', '?')} frames only", "warn"))
    parts.append(tiles_html(_overview_tiles(data, primary)))
    parts.append("<h3>Runs</h3>")
    parts.append(_runs_table(data))
    if any(r.summary.get("update_rate_hz") for r in data.runs):
        parts.append(_update_rate_figure(data))
    missing = _missing_rows(data)
    if missing:
        parts.append("<h3>Frames without an estimate, and why</h3>")
        parts.append(table_html(("run", "of", "reason", "frames"), missing, numeric_from=3))
    return Section("overview", "Overview", "".join(parts))


def _overview_tiles(data: ReportData, run: RunData) -> list[tuple[str, str, str]]:
    s = run.summary
    tiles = []
    frames, rate = s.get("frames_read"), s.get("frame_rate_hz")
    if frames is not None:
        tiles.append(("frames", f"{frames}", f"{frames / rate:.1f} s at {rate:g} fps" if rate else ""))
    rates = s.get("update_rate_hz") or {}
    for name, hz in rates.items():
        n = s.get("frames_with_camera") if name == "camera" else (s.get("frames_with_estimate") or {}).get(name)
        share = f"{n}/{frames} frames" if n is not None and frames else ""
        tiles.append((f"{name} update rate", fmt(hz, 1, " Hz"), f"{run.label}: {share}"))
    evaluation = data.evaluations.get(run.label)
    if evaluation is not None and not isinstance(evaluation, str):
        for name, m in evaluation.targets.items():
            if m.horizontal.n:
                tiles.append((f"{name} error, 95 %", f"{cm(m.horizontal.p95)} cm",
                              f"horizontal, {run.label}; median {cm(m.horizontal.p50)} cm"))
            else:
                tiles.append((f"{name} error, 95 %", "–", f"{run.label}: no estimate to compare"))
    if s.get("wall_time_s") is not None:
        fps = s.get("frames_per_second_processed")
        tiles.append(("processing time", fmt(s["wall_time_s"], 1, " s"),
                      f"{run.label}: {fps:g} frames/s" if fps else run.label))
    return tiles


def _runs_table(data: ReportData) -> str:
    names = [t.name for t in data.site.targets]
    header = ["run", "method", "frames", "camera", *names, "reproj. px", "markers/frame", "solver", "time s"]
    rows = []
    for i, run in enumerate(data.runs):
        s = run.summary
        rates = s.get("update_rate_hz") or {}

        def counted(n, hz):
            return "–" if n is None else f"{n} ({fmt(hz, 1)} Hz)"

        method = s.get("method", "–") + (" + RTS" if s.get("rts") else "") + (" z=0" if s.get("plane_z0") else "")
        solver = s.get("solver") or {}
        status = solver.get("status") or ((solver.get("fallback") or {}).get("reason") and "fell back to pnp") or ""
        timings = s.get("timings") or {}
        stages = ", ".join(f"{k} {v.get('wall_s', 0):.1f}" for k, v in timings.items() if isinstance(v, dict))
        rows.append((
            run_cell(i, run), method, s.get("frames_read", "–"),
            counted(s.get("frames_with_camera"), rates.get("camera")),
            *(counted((s.get("frames_with_estimate") or {}).get(n), rates.get(n)) for n in names),
            fmt(s.get("reprojection_rms_px_median"), 2), fmt(s.get("feature_markers_used_mean"), 1),
            status or "–",
            Raw(f"{fmt(s.get('wall_time_s'), 1)}<br><small>{esc(stages)}</small>") if stages else "–",
        ))
    return table_html(header, rows, numeric_from=2,
                      caption="Frames with an estimate and the update rate (the paving paper's Equation 5: "
                              "frames with an estimate / frames x frame rate); reprojection error of the "
                              "per-frame camera poses; wall time per stage.")


def _update_rate_figure(data: ReportData) -> str:
    items = ["camera", *[t.name for t in data.site.targets]]
    fig, axes = new_figure(float(np.clip(2.0 + 0.55 * len(items) * len(data.runs), 4.5, 10.0)), 2.6)
    ax = axes[0, 0]
    width = 0.8 / len(data.runs)
    for i, run in enumerate(data.runs):
        rates = run.summary.get("update_rate_hz") or {}
        values = [np.nan if rates.get(item) is None else rates[item] for item in items]
        x = np.arange(len(items)) + (i - (len(data.runs) - 1) / 2) * width
        bars = ax.bar(x, values, width * 0.92, color=run_colour(i), label=run.label)
        ax.bar_label(bars, fmt="%.1f", fontsize=7, padding=1)
    frame_rate = data.runs[0].summary.get("frame_rate_hz")
    if frame_rate:
        ax.axhline(frame_rate, color="#555555", linestyle="--", linewidth=1, label=f"video {frame_rate:g} fps")
        ax.set_ylim(0, frame_rate * 1.15)
    ax.set_xticks(np.arange(len(items)), items)
    ax.set_ylabel("update rate (Hz)")
    ax.legend(fontsize=8, ncols=min(len(data.runs) + 1, 6), loc="lower center", bbox_to_anchor=(0.5, 1.0),
              frameon=False)
    return figure_html(fig, "update rate per method", "Update rate of the camera pose and of each target, per run.")


def _missing_rows(data: ReportData) -> list:
    """(runs, of what, reason, frames), the runs that share a line on one row; the three
    commonest reasons of each run and item."""
    shared: dict[tuple, list[int]] = {}
    for i, run in enumerate(data.runs):
        for item, reasons in (run.summary.get("missing") or {}).items():
            for reason, count in list(reasons.items())[:3]:
                shared.setdefault((item, reason, count), []).append(i)
    return [(Raw("<br>".join(run_cell(i, data.runs[i]).text for i in runs)), item, reason, count)
            for (item, reason, count), runs in shared.items()]


# ---------------------------------------------------------------------------
# site map


def _nice_factor(value: float) -> float:
    """The 1-2-5 number nearest below `value` (at least 1)."""
    if not value > 1:
        return 1.0
    exponent = math.floor(math.log10(value))
    for step in (5, 2, 1):
        if step * 10 ** exponent <= value:
            return float(step * 10 ** exponent)
    return float(10 ** exponent)


def _bounds(points: list) -> tuple[np.ndarray, np.ndarray] | None:
    pts = [np.asarray(p, dtype=float).reshape(-1, 2) for p in points]
    pts = [p[np.all(np.isfinite(p), axis=1)] for p in pts]
    pts = [p for p in pts if len(p)]
    if not pts:
        return None
    stacked = np.vstack(pts)
    return stacked.min(axis=0), stacked.max(axis=0)


def site_map_section(data: ReportData) -> Section | None:
    site = data.site
    trajectories = [run.positions(name)[2][:, :2] for run in data.runs for name in run.targets]
    cameras = [run.camera.site_T_cam[:, :2, 3] for run in data.runs if run.camera is not None]
    whole = _bounds([m.site_t_marker[:2] for m in site.feature_markers] + trajectories + cameras)
    if whole is None:
        return None
    lo, hi = whole
    span = np.maximum(hi - lo, 1.0)
    sigmas = [m.sigma_m for m in site.feature_markers]
    # Survey errors are centimetres on a site of tens of metres: draw them magnified.
    scale = _nice_factor(0.015 * span.max() / max(sigmas)) if sigmas else 1.0
    true_by_id = data.truth.site.feature_by_id() if data.truth and data.truth.site else {}
    caption = (f"Site frame (ENU, metres). Squares: surveyed feature markers with their survey 1σ circle, "
               f"magnified ×{scale:g}" + (" (so are the offsets to their true positions, black crosses)" if true_by_id
                                          else "")
               + ("; coloured crosses: positions estimated by a run, offsets magnified alike" if
                  any(r.features is not None for r in data.runs) else "")
               + ". Solid lines: target trajectories per run (dot at the start); dotted: the camera's ground track"
               + ("; dashed black: the true trajectories" if data.truth else "") + ".")
    parts = [_site_figure(data, lo, hi, scale, "site map", caption, legend=True)]
    work = _bounds(trajectories)
    if work is not None:
        work_span = np.maximum(work[1] - work[0], 1.0)
        if work_span[0] * work_span[1] < 0.25 * span[0] * span[1]:
            parts.append(_site_figure(data, work[0], work[1], scale, "working area",
                                      "The targets' working area, enlarged: the runs' trajectories side by side "
                                      "(same lines as above).", legend=False, zoom=True))
    parts.append(_feature_table(data))
    return Section("site-map", "Site map", "".join(parts))


def _site_figure(data: ReportData, lo, hi, scale: float, alt: str, caption: str, legend: bool,
                 zoom: bool = False) -> str:
    from matplotlib.patches import Circle

    site = data.site
    span = np.maximum(hi - lo, 1.0)
    margin = (0.08 * span.max() + 0.5) if zoom else (0.06 * span.max() + 1.0)
    width_in = 11.0
    height_in = float(np.clip(width_in * (span[1] + 2 * margin) / (span[0] + 2 * margin) + 0.9, 3.0, 8.0))
    fig, axes = new_figure(width_in, height_in)
    ax = axes[0, 0]
    ax.set_aspect("equal", adjustable="box")
    true_by_id = data.truth.site.feature_by_id() if data.truth and data.truth.site else {}
    for m in site.feature_markers:
        x, y = m.site_t_marker[:2]
        ax.add_patch(Circle((x, y), m.sigma_m * scale, fill=False, edgecolor="#888888", linewidth=0.8))
        ax.plot(x, y, marker="s", color="#333333", markersize=5, linestyle="none")
        ax.annotate(str(m.marker_id), (x, y), textcoords="offset points", xytext=(5, 5), fontsize=8, color="#333333",
                    annotation_clip=True)
        if m.marker_id in true_by_id:
            tx, ty = m.site_t_marker[:2] + scale * (true_by_id[m.marker_id].site_t_marker[:2] - m.site_t_marker[:2])
            ax.plot([x, tx], [y, ty], color=TRUTH_COLOUR, linewidth=0.8)
            ax.plot(tx, ty, marker="x", color=TRUTH_COLOUR, markersize=5)
    by_id = site.feature_by_id()
    for i, run in enumerate(data.runs):
        if run.features is None:
            continue
        for mid, ex, ey in zip(run.features["marker_id"], run.features["x"], run.features["y"]):
            marker = by_id.get(int(mid))
            if marker is None:
                continue
            x, y = marker.site_t_marker[:2]
            dx, dy = scale * (np.array([ex, ey]) - marker.site_t_marker[:2])
            ax.plot([x, x + dx], [y, y + dy], color=run_colour(i), linewidth=0.8)
            ax.plot(x + dx, y + dy, marker="+", color=run_colour(i), markersize=6)
    if data.truth is not None:
        for table in data.truth.targets.values():
            ax.plot(table["x"], table["y"], color=TRUTH_COLOUR, linestyle="--", linewidth=1.0, zorder=3)
        if data.truth.camera is not None and not zoom:
            xy = data.truth.camera.site_T_cam[:, :2, 3]
            ax.plot(xy[:, 0], xy[:, 1], color="#777777", linestyle=":", linewidth=1.0)
    for i, run in enumerate(data.runs):
        for name in run.targets:
            _, _, xyz = run.positions(name)
            if len(xyz):
                ax.plot(xyz[:, 0], xyz[:, 1], color=run_colour(i), linewidth=1.1, alpha=0.85)
                ax.plot(xyz[0, 0], xyz[0, 1], marker="o", color=run_colour(i), markersize=4)
        if run.camera is not None and len(run.camera.t_s) and not zoom:
            xy = run.camera.site_T_cam[:, :2, 3]
            ax.plot(xy[:, 0], xy[:, 1], color=run_colour(i), linestyle=":", linewidth=1.0, alpha=0.7)
    for name in {n for run in data.runs for n in run.targets}:
        for run in data.runs:
            _, _, xyz = run.positions(name)
            if len(xyz):
                ax.annotate(name, xyz[0, :2], textcoords="offset points", xytext=(4, -12), fontsize=8)
                break
    ax.set_xlim(lo[0] - margin, hi[0] + margin)
    ax.set_ylim(lo[1] - margin, hi[1] + margin)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    if legend:
        _site_legend(ax, data, scale)
    return figure_html(fig, alt, caption)


def _site_legend(ax, data: ReportData, scale: float) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="s", color="#333333", linestyle="none", markersize=5,
                      label=f"feature marker (1σ ×{scale:g})")]
    handles += [Line2D([], [], color=run_colour(i), linewidth=1.5, label=run.label) for i, run in enumerate(data.runs)]
    handles.append(Line2D([], [], color="#555555", linestyle=":", label="camera ground track"))
    if data.truth is not None:
        handles.append(Line2D([], [], color=TRUTH_COLOUR, linestyle="--", label="truth"))
    ax.legend(handles=handles, fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0),
              ncols=len(handles) if len(handles) <= 6 else math.ceil(len(handles) / 2), frameon=False)


def _feature_table(data: ReportData) -> str:
    site = data.site
    true_by_id = data.truth.site.feature_by_id() if data.truth and data.truth.site else {}
    estimated = [(run, {int(m): (x, y) for m, x, y in zip(run.features["marker_id"], run.features["x"],
                                                          run.features["y"])})
                 for run in data.runs if run.features is not None]
    header = ["marker", "east m", "north m", "up m", "survey σ cm"]
    if true_by_id:
        header.append("true − surveyed cm")
    header += [f"{run.label} − surveyed cm" for run, _ in estimated]
    rows = []
    for m in site.feature_markers:
        row = [m.marker_id, *(f"{v:.3f}" for v in m.site_t_marker), cm(m.sigma_m)]
        if true_by_id:
            true = true_by_id.get(m.marker_id)
            row.append(cm(float(np.hypot(*(true.site_t_marker[:2] - m.site_t_marker[:2])))) if true else "–")
        for _, positions in estimated:
            xy = positions.get(m.marker_id)
            row.append(cm(float(np.hypot(*(np.array(xy) - m.site_t_marker[:2])))) if xy else "–")
        rows.append(row)
    return table_html(header, rows, caption="Feature markers (horizontal offsets in centimetres).")


# ---------------------------------------------------------------------------
# accuracy against the truth


def _errors(run: RunData, truth_table, name: str):
    """(t, horizontal error m, Nx3 error, Nx3 std or None) over the frames in both."""
    t, frames, xyz = run.positions(name)
    if len(frames) == 0:
        return None
    truth_frames = truth_table["frame"].astype(np.int64)
    est_idx, truth_idx = join_by_frame(frames, truth_frames)
    truth_xyz = np.column_stack([truth_table["x"], truth_table["y"], truth_table["z"]])
    error = xyz[est_idx] - truth_xyz[truth_idx]
    std = run.std(name)
    return t[est_idx], np.hypot(error[:, 0], error[:, 1]), error, None if std is None else std[est_idx]


def accuracy_section(data: ReportData) -> Section | None:
    if data.truth is None:
        return None
    parts = [f"<p>Estimates against the ground truth in <code>{esc(data.truth.directory)}</code>, joined by video "
             f"frame; errors are estimate minus truth of the marker centre, horizontal (east-north) unless said "
             f"otherwise.</p>"]
    for run in data.runs:
        reason = data.evaluations.get(run.label)
        if isinstance(reason, str):
            parts.append(note_html(f"{run.label}: not evaluated ({reason})", "warn"))
    parts.append(_metrics_table(data))
    parts.append(_camera_table(data))
    for target in data.site.targets:
        truth_table = data.truth.targets.get(target.name)
        if truth_table is None:
            continue
        errors = [(i, run, _errors(run, truth_table, target.name)) for i, run in enumerate(data.runs)]
        errors = [(i, run, e) for i, run, e in errors if e is not None and len(e[1])]
        if not errors:
            parts.append(note_html(f"{target.name}: no run has an estimate in a truth frame"))
            continue
        parts.append(f"<h3>{esc(target.name)}</h3>")
        parts.append(_cdf_figure(target.name, errors))
        parts.append(_error_time_figure(target.name, errors))
        calibrated = [(i, run, e) for i, run, e in errors if e[3] is not None and np.any(np.isfinite(e[3]))]
        if calibrated:
            parts.append(_calibration_figure(target.name, calibrated))
        else:
            parts.append(note_html("No run states a 1σ for this target (pnp states none), so there is no "
                                   "uncertainty calibration to show."))
    return Section("accuracy", "Accuracy against ground truth", "".join(parts))


def _metrics_table(data: ReportData) -> str:
    rows = []
    for i, run in enumerate(data.runs):
        evaluation = data.evaluations.get(run.label)
        if evaluation is None or isinstance(evaluation, str):
            continue
        for name, m in evaluation.targets.items():
            h, c = m.horizontal, m.calibration
            rows.append((run_cell(i, run), name, m.n_estimated, pct(m.coverage), cm(h.p50), cm(h.p75),
                         cm(h.p95), cm(h.rms), cm(h.max), cm(m.vertical.rms), pct(c.axis_within_1sigma),
                         pct(c.axis_within_2sigma)))
    if not rows:
        return ""
    return table_html(
        ("run", "target", "frames", "coverage %", "p50", "p75", "p95", "rms", "max", "vertical rms", "within 1σ %",
         "within 2σ %"), rows, numeric_from=2,
        caption="Horizontal error of each target in centimetres (p50/p75/p95: the share of frames with a smaller "
                "error, the paving paper's levels). Within 1σ/2σ: per-axis errors inside the stated 1σ/2σ, "
                f"{100 * P_1SIGMA:.1f} % and {100 * P_2SIGMA:.1f} % when the stated uncertainty is honest; "
                "coverage: the share of frames with the target in view that have an estimate.")


def _camera_table(data: ReportData) -> str:
    rows = []
    for i, run in enumerate(data.runs):
        evaluation = data.evaluations.get(run.label)
        if evaluation is None or isinstance(evaluation, str) or evaluation.camera is None:
            continue
        cam = evaluation.camera
        rows.append((run_cell(i, run), cam.n_estimated, pct(cam.coverage), cm(cam.position_3d.p50),
                     cm(cam.position_3d.p95), fmt(cam.rotation_deg.p50, 3), fmt(cam.rotation_deg.p95, 3)))
    if not rows:
        return ""
    return table_html(("run", "frames", "coverage %", "position p50 cm", "position p95 cm", "rotation p50 °",
                       "rotation p95 °"), rows, numeric_from=1, caption="Camera poses (3-D centre error, rotation "
                                                                      "angle error).")


def _axis_limit(values: list[np.ndarray]) -> float:
    """An axis end that shows the bulk of every run: the largest 99th percentile, padded."""
    highs = [np.percentile(v, 99) for v in values if len(v)]
    return 1.15 * max(highs) if highs and max(highs) > 0 else 1.0


def _cdf_figure(name: str, errors) -> str:
    fig, axes = new_figure(10.0, 3.6)
    ax = axes[0, 0]
    limit = 100 * _axis_limit([e[1] for _, _, e in errors])
    for level in PERCENTILES:
        ax.axhline(level / 100, color="#999999", linestyle=":", linewidth=0.9)
        ax.text(limit, level / 100, f"{level} %", fontsize=8, va="bottom", ha="right", color="#666666")
    for i, run, (t, horizontal, _, _) in errors:
        e = np.sort(100 * horizontal)
        levels = np.percentile(e, PERCENTILES)
        e = np.concatenate([[e[0]], e])
        share = np.arange(len(e)) / (len(e) - 1)
        label = f"{run.label}: " + " / ".join(f"{v:.1f}" for v in levels) + " cm"
        ax.step(e, share, where="post", color=run_colour(i), linewidth=1.5, label=label)
        ax.plot(levels, np.array(PERCENTILES) / 100, linestyle="none", marker="o", markersize=5,
                color=run_colour(i), markeredgecolor="white")
    ax.set_xlim(0, limit)
    ax.set_ylim(0, 1.01)
    ax.set_xlabel("horizontal error (cm)")
    ax.set_ylabel("share of frames")
    ax.legend(fontsize=8, loc="lower right", title="50 / 75 / 95 %", title_fontsize=8)
    clipped = any(np.max(100 * e[1]) > limit for _, _, e in errors)
    return figure_html(fig, f"{name} error CDF",
                       f"{esc(name)}: cumulative distribution of the horizontal error per run; dots mark the 50, 75 "
                       f"and 95 % levels (their values in the legend)."
                       + (" The axis ends at 1.15 × the largest 99th percentile; a few larger errors lie beyond."
                          if clipped else ""))


def _error_time_figure(name: str, errors) -> str:
    fig, axes = new_figure(10.0, 3.2)
    ax = axes[0, 0]
    limit = 100 * _axis_limit([e[1] for _, _, e in errors])
    for i, run, (t, horizontal, _, _) in errors:
        ax.plot(t, 100 * horizontal, color=run_colour(i), linewidth=1.0, marker=".", markersize=2.5, label=run.label)
    ax.set_ylim(0, limit)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("horizontal error (cm)")
    ax.legend(fontsize=8, ncols=min(len(errors), 5), loc="upper left")
    return figure_html(fig, f"{name} error over time", f"{esc(name)}: horizontal error per frame.")


def _calibration_figure(name: str, calibrated) -> str:
    fig, axes = new_figure(10.0, 3.4, 1, 2)
    bars, hist = axes[0]
    width = 0.8 / len(calibrated)
    for k, (i, run, (_, _, error, std)) in enumerate(calibrated):
        ok = np.all(np.isfinite(std) & (std > 0), axis=1)
        z = np.abs(error[ok] / std[ok])
        shares = [np.mean(z <= 1), np.mean(z <= 2)] if len(z) else [np.nan, np.nan]
        x = np.arange(2) + (k - (len(calibrated) - 1) / 2) * width
        rects = bars.bar(x, 100 * np.array(shares), width * 0.92, color=run_colour(i), label=run.label)
        bars.bar_label(rects, fmt="%.0f", fontsize=7, padding=1)
        signed = (error[ok] / std[ok])[:, :2].ravel()
        hist.hist(np.clip(signed, -6, 6), bins=np.linspace(-6, 6, 49), density=True, histtype="step",
                  color=run_colour(i), linewidth=1.4, label=run.label)
    for x, ideal in zip(range(2), (P_1SIGMA, P_2SIGMA)):
        bars.hlines(100 * ideal, x - 0.45, x + 0.45, color="#222222", linestyle="--", linewidth=1)
        bars.text(x + 0.45, 100 * ideal, f"{100 * ideal:.1f}", fontsize=7, va="bottom", ha="right")
    bars.set_xticks([0, 1], ["within 1σ", "within 2σ"])
    bars.set_ylim(0, 105)
    bars.set_ylabel("share of errors (%)")
    bars.legend(fontsize=7, loc="upper left")
    z = np.linspace(-6, 6, 241)
    hist.plot(z, np.exp(-z * z / 2) / math.sqrt(2 * math.pi), color="#222222", linestyle="--", linewidth=1,
              label="N(0, 1)")
    hist.set_xlabel("normalised error (error / stated σ), east and north")
    hist.set_ylabel("density")
    hist.legend(fontsize=7, loc="upper right")
    return figure_html(fig, f"{name} uncertainty calibration",
                       f"{esc(name)}: is the stated 1σ honest? Left: per-axis errors within 1σ and 2σ against the "
                       f"ideal {100 * P_1SIGMA:.1f} % and {100 * P_2SIGMA:.1f} % (dashed); right: errors divided by "
                       f"their σ against a standard normal (wider than it: σ too small; narrower: too cautious). "
                       f"Values beyond ±6 are drawn at ±6.")
