"""The parking report of `skygraph park`: DIR/report.html, self-contained.

    write_park_report(out_dir, truth_dir=None, vehicle=None, path=None)

Sections (each shown when it has something to show):

- overview: what the run found, how the car was placed;
- lot map: the spots with their ids, the car's path and its box, the truth's
  spots and path beside them when there is a truth;
- distances over time: from the vehicle origin to the corners of the spot the
  car ends in, with the method's 1-sigma band (the smoother states one, the
  scale method none) and the true distance; with a truth, every row's error;
- Table 3.1 (with a truth): the parking thesis's table (MAE, MAE + 1 sigma,
  RMS, ARE over 0-2, 2-10 and 0-10 m of true distance) beside the thesis's
  figures, the signed error per 20 cm of distance, map and car errors;
- uncertainty: with a truth and a stated sigma, how often the errors lie within
  1 and 2 sigma and the distribution of |error| / sigma against the normal's;
  without a truth, the stated sigma against the distance.

Figures are matplotlib PNGs embedded in the page (skygraph.report.html): no
script, no external file.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

import numpy as np

from skygraph.frontend.types import Vehicle
from skygraph.outputs import atomic_write_text
from skygraph.report.html import (
    TRUTH_COLOUR, Section, esc, figure_html, fmt, new_figure, note_html, page_html, pct, table_html, tiles_html,
)
from skygraph.report.park_data import ParkingRun, load_parking_run

REPORT_FILE = "report.html"
ESTIMATE_COLOUR = "#1f77b4"
CAR_COLOUR = "#ff7f0e"
CORNER_COLOURS = ("#e03030", "#2ca02c", "#3060ff", "#d030d0")
"""Corner 0 red, 1 green, 2 blue, 3 magenta, as the log's image annotations."""
CORNER_NAMES = ("entrance left", "entrance right", "back right", "back left")
P_1SIGMA, P_2SIGMA = 0.6827, 0.9545


def write_park_report(out_dir: str | Path, truth_dir: str | Path | None = None, vehicle: Vehicle | None = None,
                      path: str | Path | None = None) -> Path:
    """DIR/report.html (or `path`) of the park run in `out_dir`; the truth is `truth_dir`,
    else the one DIR/metrics.json names (skygraph evaluate's), else none."""
    run = load_parking_run(out_dir, truth_dir, vehicle)
    target = Path(path) if path else Path(out_dir) / REPORT_FILE
    atomic_write_text(target, render_park_report(run, f"skygraph park: {Path(out_dir).resolve().name}"))
    return target


def render_park_report(run: ParkingRun, title: str) -> str:
    import matplotlib

    from skygraph import __version__

    generated = _dt.datetime.now().astimezone().isoformat(timespec="minutes")
    with matplotlib.rc_context({"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9,
                                "font.family": "DejaVu Sans"}):
        sections = [s for s in (overview_section(run), lot_map_section(run), distances_section(run),
                                table_3_1_section(run), uncertainty_section(run)) if s is not None]
    truth = f" · truth: {run.truth.directory}" if run.truth else ""
    subtitle = esc(f"{run.directory} · {run.method}{truth} · {generated}")
    footer = (f"Written by skygraph {esc(__version__)} on {esc(generated)}. Everything on this page, figures "
              f"included, is in this one file: it opens without a network.")
    return page_html(title, subtitle, sections, footer)


# ---------------------------------------------------------------------------
# overview


def overview_section(run: ParkingRun) -> Section:
    s = run.summary
    frames = int(s.get("frames_read", len(np.unique(run.distances.frame))))
    placed = int(s.get("frames_with_vehicle", len(run.vehicle_path.frame)))
    tiles = [
        ("method", run.method, "requested " + str(s.get("method", run.method))),
        ("frames", str(frames), f"{fmt(s.get('frame_rate_hz'), 0)} fps" if s.get("frame_rate_hz") else ""),
        ("spots mapped", str(len(run.spots.ids)), f"{len(run.spots.spot_id)} inner corners"),
        ("car placed", f"{placed} / {frames}", "frames with the car on the map"),
        ("distance rows", str(len(run.distances.t_s)), "vehicle origin to spot corner, per frame"),
    ]
    if run.truth is not None:
        whole = run.truth.evaluation.metrics.table[-1]
        tiles.append(("MAE 0-10 m", f"{fmt(100 * whole.mae_m, 2)} cm", f"{whole.n} rows against the truth"))
    parts = [tiles_html(tiles)]
    how = s.get("vehicle_placed") or {}
    if how:
        parts.append(table_html(("car placed by", "frames"), sorted(how.items())))
        parts.append(note_html("first: the map frame's origin; map: a rigid fit to the mapped corners; "
                               "homography: through the ground homography of a keyframe; none: not placed."))
    if s.get("partial"):
        parts.append(note_html("The run was cut short: these are the frames read until then.", "warn"))
    if not run.has_std:
        parts.append(note_html(f"The {run.method} method states no 1-sigma for its distances."))
    return Section("overview", "Overview", "".join(parts))


# ---------------------------------------------------------------------------
# lot map


def _outline(corners: dict[int, np.ndarray]) -> tuple[np.ndarray, bool]:
    """The corners in cyclic order (a closed loop when all four are there)."""
    from skygraph.logs.park import outline_order

    order = outline_order(corners)
    return np.array([corners[c] for c in order]).reshape(-1, 2), len(order) == 4


def _car_box(vehicle: Vehicle, x: float, y: float, yaw: float) -> np.ndarray:
    """The car's outline on the ground, map frame (closed)."""
    front, back = vehicle.length_m - vehicle.rear_overhang_m, -vehicle.rear_overhang_m
    half = vehicle.width_m / 2
    local = np.array([[back, -half], [front, -half], [front, half], [back, half], [back, -half]])
    c, s = math.cos(yaw), math.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def parked_spot(run: ParkingRun) -> int | None:
    """The spot whose centre is nearest the car's centre at the last frame (the spot it
    parks in, when it does)."""
    if not len(run.vehicle_path.frame) or not run.spots.ids:
        return None
    x, y = run.vehicle_path.xy[-1]
    yaw = float(run.vehicle_path.yaw_rad[-1])
    ahead = 0.0 if run.vehicle is None else run.vehicle.length_m / 2 - run.vehicle.rear_overhang_m
    centre = np.array([x + ahead * math.cos(yaw), y + ahead * math.sin(yaw)])
    best = min(run.spots.ids, key=lambda i: np.linalg.norm(np.mean(list(run.spots.corners_of(i).values()), axis=0)
                                                           - centre))
    return int(best)


def lot_map_section(run: ParkingRun) -> Section | None:
    if not run.spots.ids and not len(run.vehicle_path.frame):
        return None
    fig, axes = new_figure(9.0, 6.2)
    ax = axes[0, 0]
    if run.truth is not None:
        truth = run.truth.spots
        for spot_id in truth.ids:
            points, closed = _outline(truth.corners_of(spot_id))
            if closed:
                points = np.vstack([points, points[:1]])
            ax.plot(points[:, 0], points[:, 1], "--", color=TRUTH_COLOUR, linewidth=0.8, alpha=0.6)
        ax.plot(run.truth.vehicle.xy[:, 0], run.truth.vehicle.xy[:, 1], "--", color=TRUTH_COLOUR, linewidth=1.0,
                label="truth: spots and car path")
    target = parked_spot(run)
    for spot_id in run.spots.ids:
        corners = run.spots.corners_of(spot_id)
        points, closed = _outline(corners)
        if closed:
            points = np.vstack([points, points[:1]])
        ax.plot(points[:, 0], points[:, 1], "-", color=ESTIMATE_COLOUR, linewidth=2.2 if spot_id == target else 1.4)
        for c, xy in corners.items():
            ax.plot(*xy, "o", color=CORNER_COLOURS[c], markersize=3.5)
        centre = np.mean(list(corners.values()), axis=0)
        ax.annotate(str(spot_id), centre, ha="center", va="center", fontsize=9, fontweight="bold",
                    color="#17324d", bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
    path = run.vehicle_path
    if len(path.frame):
        ax.plot(path.xy[:, 0], path.xy[:, 1], "-", color=CAR_COLOUR, linewidth=2.0, label="car path (vehicle origin)")
        ax.plot(*path.xy[0], "s", color=CAR_COLOUR, markersize=6, label="first frame")
        ax.plot(*path.xy[-1], "^", color=CAR_COLOUR, markersize=7, label="last frame")
        if run.vehicle is not None:
            box = _car_box(run.vehicle, *path.xy[-1], float(path.yaw_rad[-1]))
            ax.fill(box[:, 0], box[:, 1], color=CAR_COLOUR, alpha=0.25, label="car at the last frame")
    ax.plot([], [], "-", color=ESTIMATE_COLOUR, label="spots (inner corners), with ids")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x, forward at the first frame (m)")
    ax.set_ylabel("y, left (m)")
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    caption = ("The lot in the map frame (origin: the vehicle origin in the first frame with the roof marker). "
               "Corner dots: 0 entrance-left red, 1 entrance-right green, 2 back-right blue, 3 back-left magenta; "
               "a spot drawn open misses a corner.")
    if target is not None:
        caption += f" Thicker outline: spot {target}, the nearest to the car at the last frame."
    if run.truth is not None:
        m = run.truth.evaluation.metrics.map
        caption += (f" Dashed: the truth, in its own ids; {m.n_matched} of {m.n_estimated} corners within "
                    f"{100 * run.truth.evaluation.metrics.tolerance_m:g} cm of a truth corner after alignment.")
    return Section("lot-map", "Lot map", figure_html(fig, "lot map with spot ids and the car's path", caption))


# ---------------------------------------------------------------------------
# distances over time


def distances_section(run: ParkingRun) -> Section | None:
    rows = run.distances
    target = parked_spot(run)
    if target is None or not len(rows.t_s):
        return None
    panels = 2 if run.truth is not None else 1
    fig, axes = new_figure(9.0, 3.4 * panels, panels, 1)
    ax = axes[0, 0]
    for corner in range(4):
        chosen = (rows.spot_id == target) & (rows.corner == corner)
        if not np.any(chosen):
            continue
        t, d, s = rows.t_s[chosen], rows.distance_m[chosen], rows.std_m[chosen]
        colour = CORNER_COLOURS[corner]
        ax.plot(t, d, "-", color=colour, linewidth=1.6, label=f"corner {corner} ({CORNER_NAMES[corner]})")
        banded = np.isfinite(s)
        if np.any(banded):
            ax.fill_between(t, d - np.where(banded, s, 0), d + np.where(banded, s, 0), where=banded, color=colour,
                            alpha=0.22, linewidth=0)
        if run.truth is not None and np.any(np.isfinite(rows.true_m[chosen])):
            ax.plot(t, rows.true_m[chosen], ":", color=TRUTH_COLOUR, linewidth=1.2)
    if run.truth is not None:
        ax.plot([], [], ":", color=TRUTH_COLOUR, label="truth")
    ax.set_xlabel("time from the first frame (s)")
    ax.set_ylabel("distance (m)")
    ax.set_title(f"vehicle origin to the corners of spot {target}")
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    caption = (f"Distance from the vehicle origin (rear-axle midpoint on the ground) to each inner corner of spot "
               f"{target}, the spot nearest the car at the last frame, per frame. ")
    caption += ("Bands: the method's 1-sigma." if run.has_std else
                f"No band: the {run.method} method states no 1-sigma.")
    if run.truth is not None:
        ax2 = axes[1, 0]
        ok = np.isfinite(rows.true_m)
        e = 100 * rows.error_m[ok]
        ax2.plot(rows.t_s[ok], e, ".", color=ESTIMATE_COLOUR, markersize=2.5, alpha=0.5,
                 label="every row: estimate - truth")
        ax2.axhline(0.0, color=TRUTH_COLOUR, linewidth=0.8)
        ax2.set_xlabel("time from the first frame (s)")
        ax2.set_ylabel("distance error (cm)")
        ax2.set_title("every distance row against the truth")
        ax2.legend(loc="best", fontsize=8, framealpha=0.85)
        caption += f" Below: the error of every distance row with a true distance ({int(ok.sum())} rows)"
        caption += "; how they compare with the stated sigma is under Uncertainty." if run.has_std else "."
    return Section("distances", "Distances over time", figure_html(fig, "distances over time with 1-sigma bands",
                                                                   caption))


# ---------------------------------------------------------------------------
# Table 3.1


def table_3_1_section(run: ParkingRun) -> Section | None:
    if run.truth is None:
        return None
    from skygraph.estimation.parking.metrics import THESIS_TABLE_3_1

    m = run.truth.evaluation.metrics
    header = ("true distance", "rows", "MAE (cm)", "MAE + 1σ (cm)", "RMS (cm)", "ARE (%)", "mean e (cm)",
              "max |e| (cm)", "within 1σ (%)", "within 2σ (%)")
    rows = [(f"{b.lo_m:g}–{b.hi_m:g} m", b.n, fmt(100 * b.mae_m, 2), fmt(100 * b.mae_plus_1sigma_m, 2),
             fmt(100 * b.rms_m, 2), fmt(b.are_pct, 2), fmt(100 * b.mean_signed_m, 2), fmt(100 * b.max_abs_m, 2),
             pct(b.within_1sigma), pct(b.within_2sigma)) for b in m.table]
    t = THESIS_TABLE_3_1
    rows.append((f"thesis {t['lo_m']:g}–{t['hi_m']:g} m", "–", fmt(100 * t["mae_m"], 2),
                 fmt(100 * t["mae_plus_1sigma_m"], 2), fmt(100 * t["rms_m"], 2), fmt(t["are_pct"], 2), "–", "–",
                 "–", "–"))
    parts = [table_html(header, rows, caption=(
        "Table 3.1 of the parking thesis: distances from the vehicle origin to the spot corners, binned by the "
        "true distance; MAE + 1σ is the MAE plus the standard deviation of |e|, ARE the mean |e| / true "
        "distance; within 1σ/2σ: errors inside the stated sigma (68.3 / 95.4 % when honest). The last row is "
        "the thesis's own result."))]
    parts.append(_profile_figure(m.profile))
    mp, v = m.map, m.vehicle
    facts = [("corners matched", f"{mp.n_matched} of {mp.n_estimated}", f"precision {pct(mp.precision)} %"),
             ("truth corners found", f"{mp.n_recalled} of {mp.n_truth}", f"recall {pct(mp.recall)} %"),
             ("map error", f"{fmt(100 * mp.aligned_error.rms, 1)} cm", "RMS after a rigid alignment (the map's "
              f"shape); {fmt(100 * mp.error.rms, 1)} cm in the map frame")]
    if v is not None and v.n:
        facts.append(("car origin error", f"{fmt(100 * v.position.rms, 1)} cm",
                      f"RMS over {v.n} frames; yaw {fmt(v.yaw_deg.rms, 2)}° RMS"))
    parts.append(tiles_html(facts))
    return Section("table-3-1", "Table 3.1: distance accuracy", "".join(parts))


def _profile_figure(profile) -> str:
    if not profile:
        return ""
    fig, axes = new_figure(9.0, 3.0)
    ax = axes[0, 0]
    centre = np.array([(b.lo_m + b.hi_m) / 2 for b in profile])
    mean = np.array([100 * b.mean_m for b in profile])
    std = np.array([100 * b.std_m if math.isfinite(b.std_m) else 0.0 for b in profile])
    ax.errorbar(centre, mean, yerr=std, fmt="o", color=ESTIMATE_COLOUR, markersize=3.5, capsize=2, linewidth=1.0)
    ax.axhline(0.0, color=TRUTH_COLOUR, linewidth=0.8)
    ax.set_xlabel("true distance (m)")
    ax.set_ylabel("signed error (cm)")
    return figure_html(fig, "signed distance error per 20 cm of true distance",
                       "Signed error (estimate - truth) per 20 cm of true distance: mean ± one standard deviation "
                       "(the thesis's Figures 3.3-3.7). A slope shows a scale error.")


# ---------------------------------------------------------------------------
# uncertainty


def uncertainty_section(run: ParkingRun) -> Section | None:
    rows = run.distances
    if not run.has_std:
        if run.truth is None:
            return None
        return Section("uncertainty", "Uncertainty calibration", note_html(
            f"The {run.method} method states no 1-sigma: nothing to calibrate (the smoother method, --method "
            "smoother, does)."))
    if run.truth is None:
        fig, axes = new_figure(9.0, 3.0)
        ax = axes[0, 0]
        ok = np.isfinite(rows.std_m)
        ax.plot(rows.distance_m[ok], 100 * rows.std_m[ok], ".", color=ESTIMATE_COLOUR, markersize=2.5, alpha=0.5)
        ax.set_xlabel("distance (m)")
        ax.set_ylabel("stated 1-sigma (cm)")
        body = figure_html(fig, "stated 1-sigma against distance", "The 1-sigma the method states for each distance "
                           "row. Without a truth its calibration cannot be checked: run skygraph evaluate on a "
                           "simulated flight.")
        return Section("uncertainty", "Uncertainty", body)
    ok = np.isfinite(rows.true_m) & np.isfinite(rows.std_m) & (rows.std_m > 0)
    z = np.abs(rows.error_m[ok]) / rows.std_m[ok]
    cal = run.truth.evaluation.metrics.calibration
    tiles = [("within 1σ", f"{pct(cal.within_1sigma)} %", "68.3 % when the sigma is honest"),
             ("within 2σ", f"{pct(cal.within_2sigma)} %", "95.4 % when honest"),
             ("rows", str(cal.n), "with a stated sigma and a truth")]
    fig, axes = new_figure(9.0, 3.2)
    ax = axes[0, 0]
    if z.size:
        from scipy.stats import norm

        ordered = np.sort(z)
        ax.step(ordered, np.arange(1, z.size + 1) / z.size, where="post", color=ESTIMATE_COLOUR, linewidth=1.6,
                label="|error| / stated sigma")
        grid = np.linspace(0.0, max(3.5, float(ordered[-1])), 200)
        ax.plot(grid, 2 * norm.cdf(grid) - 1, "--", color=TRUTH_COLOUR, linewidth=1.0, label="if calibrated (normal)")
        for k, p in ((1, P_1SIGMA), (2, P_2SIGMA)):
            ax.axvline(k, color="#bbbbbb", linewidth=0.8)
            ax.plot(k, p, "o", color=TRUTH_COLOUR, markersize=3)
        ax.set_xlim(0.0, min(float(grid[-1]), 8.0))
        ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("|error| / stated 1-sigma")
    ax.set_ylabel("share of rows")
    ax.legend(loc="lower right", fontsize=8)
    caption = ("Cumulative share of distance rows whose error lies within k stated sigmas, against the normal "
               "distribution's (68.3 % at 1, 95.4 % at 2). Left of the dashed line: the sigma is too large "
               "(pessimistic); right of it: too small.")
    verdict = _verdict(cal.within_1sigma, cal.within_2sigma)
    return Section("uncertainty", "Uncertainty calibration",
                   tiles_html(tiles) + figure_html(fig, "uncertainty calibration", caption) + note_html(verdict))


def _verdict(within_1: float, within_2: float) -> str:
    if not (math.isfinite(within_1) and math.isfinite(within_2)):
        return "No row to judge the stated sigma by."
    if within_2 < 0.90:
        return (f"Over-confident: only {100 * within_2:.1f} % of the errors lie within 2 sigma (95.4 % expected); "
                "the distances are less certain than stated.")
    if within_1 > 0.90:
        return (f"Pessimistic: {100 * within_1:.1f} % of the errors lie within 1 sigma (68.3 % expected); the "
                "distances are better than stated.")
    return (f"Plausibly calibrated: {100 * within_1:.1f} % within 1 sigma and {100 * within_2:.1f} % within 2 "
            "(68.3 and 95.4 % expected).")
