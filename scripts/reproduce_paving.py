"""The paving paper's experiments (Table 1, Figures 17 to 21, its advice) rerun with every method side by side.

    .venv/bin/python scripts/reproduce_paving.py              # the full experiment (about an hour on 2 loaded cores)
    .venv/bin/python scripts/reproduce_paving.py --quick      # one tiny case of each part (tests)
    .venv/bin/python scripts/reproduce_paving.py --resume     # reuse finished steps: rebuild the JSON and plots

Built on scripts/compare_methods.py (its Case, Settings, methods, step records and
readers): every flight is simulated and tracked through the real CLI, each run in
its own process, with the same realistic conditions (1920 px, survey 1-sigma 5 cm,
mild noise and calibration error). Flights compare_methods already rendered with
the same case and settings (its 250-frame 13 m and 27 m flights) are read from
its scratch directory, never written; the others are rendered here with fewer
frames (--frames, default 150) to keep rendering affordable.

Parts:
- altitudes (Table 1, Figs 17/19): 13 to 27 m in 2 m steps, hover and follow;
  S_m (the paper's Eq. 6, feature-marker image area / image area, from the
  simulator) and the horizontal target error at 50/75/95 % and the Eq. 5 update
  rate of the paper's method (pnp --plane-z0), height-correct pnp, the filter and
  the smoother.
- density (Figs 18/20): at the top altitude, the feature markers in site.yaml cut
  from 10 to 4, kept spread along the road as the paper did (evenly by position
  along it); the same percentiles and rates; and pnp once more with the true
  marker positions (no survey error) as the control that says whether survey
  error is what keeps more markers from helping.
- update rate (Fig 21): a least-squares line of update rate against S_m per
  method over the altitude cases.
- advice: hover against follow (pooled over altitudes), and markers on two axes
  against five on one line (one side of the road) at the top altitude.

The paper's own numbers (its Table 1, figures and regression) are not stored
here: PAPER holds null for each, with a note; docs/papers.md quotes the
published Table 1 beside ours.

Writes --out (results/reproduce_paving.json) and PNGs beside it
(results/reproduce_paving_*.png).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import signal
import sys
import time
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _compare_methods():
    """scripts/compare_methods.py as a module (scripts/ is not a package)."""
    if "compare_methods" in sys.modules:
        return sys.modules["compare_methods"]
    spec = importlib.util.spec_from_file_location("compare_methods", ROOT / "scripts" / "compare_methods.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["compare_methods"] = module  # its dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


cm = _compare_methods()

from skygraph.frontend.types import FeatureMarker, Site  # noqa: E402
from skygraph.config import load_site, site_to_yaml  # noqa: E402
from skygraph.outputs import write_json  # noqa: E402

PAPER_METHODS = ("pnp_paper", "pnp", "filter", "smoother")
DEFAULT_ALTITUDES_M = tuple(float(a) for a in range(13, 28, 2))
DENSITY_COUNTS = (10, 9, 8, 7, 6, 5, 4)
CONTROL_METHOD = "pnp"
"""The method rerun with the true marker positions in the density control."""
AXES_METHODS = ("pnp", "smoother")
LEVELS = (50, 75, 95)
IMPROVEMENT = 0.8
"""More markers "help" a method when its p50 with all markers is below this share of the median of its
p50s with fewer (over the counts where it has estimates at all)."""

PAPER_NOTE = ("not found: the library holds only the opening of the paving paper (S. Sun, 'A new method for "
              "monitoring machinery movement using an Unmanned Aerial Vehicle (UAV) system', University of "
              "Twente, 2021; 5dok.net), not its Table 1, figures or regression; null rather than guessed")
PAPER = {
    "source": "S. Sun, A new method for monitoring machinery movement using an Unmanned Aerial Vehicle (UAV) "
              "system, University of Twente, 2021",
    "table_1": None, "figures_17_19": None, "figures_18_20": None, "figure_21_regression": None,
    "note": PAPER_NOTE,
    "claims": {
        "more_markers_did_not_help": "more feature markers did not improve accuracy, because of survey errors "
                                     "(the issue's summary of the paper)",
        "hover_rather_than_follow": "hover over the section rather than follow the equipment",
        "markers_on_two_axes": "feature markers need a good spread on two axes",
    },
}


# ---------------------------------------------------------------------------
# site variants: which feature markers a run's site.yaml keeps, and where


@dataclass(frozen=True)
class Layout:
    """A site.yaml derived from a flight's: a subset of its feature markers, surveyed or true."""

    name: str
    marker_ids: tuple[int, ...] | None = None
    """Feature markers kept (None: all)."""
    true_positions: bool = False
    """Positions from truth/site_true.yaml (no survey error) instead of site.yaml."""

    def site(self, flight: Path) -> Site:
        site = load_site(flight / ("truth/site_true.yaml" if self.true_positions else "site.yaml"))
        if self.true_positions:
            # site_true.yaml has no survey sigma to state; the flight's own is kept so that
            # only the positions differ from the surveyed run.
            sigma = {m.marker_id: m.sigma_m for m in load_site(flight / "site.yaml").feature_markers}
            site = replace(site, feature_markers=tuple(replace(m, sigma_m=sigma.get(m.marker_id, m.sigma_m))
                                                       for m in site.feature_markers))
        if self.marker_ids is None:
            return site
        kept = tuple(m for m in site.feature_markers if m.marker_id in self.marker_ids)
        return replace(site, feature_markers=kept)


def markers_along_road(site: Site) -> list[FeatureMarker]:
    """Feature markers ordered along the road (its long axis: the principal axis of their positions)."""
    xy = np.array([m.site_t_marker[:2] for m in site.feature_markers])
    _, _, vt = np.linalg.svd(xy - xy.mean(axis=0))
    along = (xy - xy.mean(axis=0)) @ vt[0]
    return [site.feature_markers[i] for i in np.argsort(along)]


def spread_subset(site: Site, count: int) -> tuple[int, ...]:
    """`count` feature marker ids spread evenly along the road, both ends kept (the paper's choice:
    markers dropped from along the section, not from one end)."""
    ordered = markers_along_road(site)
    if count >= len(ordered):
        return tuple(sorted(m.marker_id for m in ordered))
    picks = np.unique(np.floor(np.linspace(0, len(ordered) - 1, count) + 0.5).astype(int))
    return tuple(sorted(ordered[i].marker_id for i in picks))


def axes_layouts(site: Site, count: int = 5) -> tuple[Layout, Layout] | None:
    """(one_axis, two_axis): `count` markers on one side of the road (collinear), and `count`
    spread over both sides covering the same length; None when the layout has too few per side."""
    ordered = markers_along_road(site)
    xy = np.array([m.site_t_marker[:2] for m in ordered])
    _, _, vt = np.linalg.svd(xy - xy.mean(axis=0))
    side = (xy - xy.mean(axis=0)) @ vt[1] > 0
    one_side = [m for m, s in zip(ordered, side) if s == side[0]]
    if len(one_side) < count:
        return None
    line = one_side[:count]
    positions = [ordered.index(m) for m in line]
    # The same stations along the road, every other one moved to its neighbour across the road.
    mixed = []
    for k, i in enumerate(positions):
        j = i if k % 2 == 0 else min(i + 1, len(ordered) - 1)
        mixed.append(ordered[j].marker_id)
    if len(set(mixed)) < count:
        return None
    return (Layout("one_axis", tuple(sorted(m.marker_id for m in line))),
            Layout("two_axis", tuple(sorted(mixed))))


# ---------------------------------------------------------------------------
# flights: reused from compare_methods where it rendered the same case, else rendered here


@dataclass(frozen=True)
class Flight:
    case: object
    """compare_methods.Case."""
    directory: Path
    step: object
    """compare_methods.Step of its simulate run."""
    reused: bool
    source: str
    """'compare_methods' (read-only) or 'here'."""


def get_flight(case, settings, scratch: Path, reuse_from: Path | None, resume: bool, logs: Path,
               render: bool = True) -> Flight | None:
    """The case's flight: compare_methods' when it rendered the same case, else ours (rendered
    unless `resume` finds it done); None when it would need rendering and `render` is off."""
    if reuse_from is not None:
        theirs = reuse_from / case.name / "flight"
        their_settings = replace(settings, frames=cm.Settings().frames)
        for candidate in (settings, their_settings):
            step = cm._reusable(theirs, case.simulate_argv(theirs, candidate))
            if step is not None:
                return Flight(case, theirs, step, True, "compare_methods")
    mine = scratch / case.name / "flight"
    if not render:
        step = cm._reusable(mine, case.simulate_argv(mine, settings))
        return None if step is None else Flight(case, mine, step, True, "here")
    step, reused = cm.run_step(case.simulate_argv(mine, settings), mine, logs / f"{case.name}_simulate.log", resume)
    return Flight(case, mine, step, reused, "here")


def flight_exists(case, settings, scratch: Path, reuse_from: Path | None) -> bool:
    return get_flight(case, settings, scratch, reuse_from, True, scratch / "logs", render=False) is not None


def simulation_info(flight: Path) -> dict:
    path = flight / "truth" / "simulation.json"
    data = json.loads(path.read_text()) if path.is_file() else {}
    config = data.get("config", {})
    return {"frames": config.get("frames"), "fps": config.get("fps"),
            "feature_area_ratio": data.get("feature_area_ratio"),
            "target_area_ratio": data.get("target_area_ratio", {})}


# ---------------------------------------------------------------------------
# one flight's pass 1, then every method and site variant on it


def pass1(flight: Flight, cache_dir: Path, resume: bool):
    """Detections, per-frame PnP and ground homographies of the whole video, as `skygraph track
    --method smoother --full-frame` reads it with the flight's own site.yaml (cached per flight)."""
    import pickle

    from skygraph.datasets.video import iter_frames, probe_video
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.paving.aids import GroundPairing, PairingConfig, homography_config
    from skygraph.config import load_camera
    from skygraph.paving.track import TrackOptions, track_frames

    video_path = flight.directory / "video.mp4"
    stat = video_path.stat()
    key = f"{video_path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}"
    cached = cache_dir / flight.case.name / "pass1.pkl"
    if resume and cached.is_file():
        stored_key, run = pickle.loads(cached.read_bytes())
        if stored_key == key:
            return run
    camera, site = load_camera(flight.directory / "camera.yaml"), load_site(flight.directory / "site.yaml")
    detector = MarkerDetector(DetectorConfig(site.dictionary, {}, "auto", flight.directory), camera)
    video = probe_video(video_path)
    pairing = GroundPairing(site, camera, PairingConfig(homography_config("klt")))
    run = track_frames(iter_frames(video_path), detector, camera, site, TrackOptions(method="smoother"), video.fps,
                       video.frame_count, None, pairing)
    if run.partial:
        raise KeyboardInterrupt  # track_frames keeps what a Ctrl-C left: a cut pass 1 is no flight's result
    cached.parent.mkdir(parents=True, exist_ok=True)
    cached.write_bytes(pickle.dumps((key, run)))
    return run


def only_known(detections, site: Site):
    """A frame's detections as the detector gives them for `site`: ids outside it rejected."""
    known = set(site.known_ids())
    kept = tuple(m for m in detections.markers if m.marker_id in known)
    dropped = tuple(m.marker_id for m in detections.markers if m.marker_id not in known)
    return replace(detections, markers=kept, rejected_ids=tuple(detections.rejected_ids) + dropped)


SOLVE_AS = {"pnp_paper": ("pnp", True, False), "pnp": ("pnp", False, False), "filter": ("filter", False, False),
            "filter_rts": ("filter", False, True), "smoother": ("smoother", False, False)}
"""Method name -> (skygraph.paving.solve method, the paper's z = 0 plane, RTS pass)."""


def cached_solve_record(flight: Flight, run, layout: Layout | None, method, scratch: Path, resume: bool) -> dict:
    """solve_record, kept per flight, site variant and method; with `resume` reused while the
    flight's pass 1 and the variant are the same (blind to code changes, like every --resume)."""
    import pickle

    key = (run.timing, run.frames_read, layout, method.name)
    path = scratch / flight.case.name / (layout.name if layout else "all") / f"{method.name}.pkl"
    if resume and path.is_file():
        stored_key, record = pickle.loads(path.read_bytes())
        if stored_key == key:
            return record
    record = solve_record(flight, run, layout, method)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps((key, record)))
    return record


def solve_record(flight: Flight, run, layout: Layout | None, method) -> dict:
    """One method on one flight's pass 1 with a site variant, scored against the truth:
    the same skygraph.paving.solve.solve that `skygraph track` calls after its pass 1."""
    from skygraph.frontend.pnp import estimate_frame
    from skygraph.config import load_camera
    from skygraph.outputs import read_target_csv
    from skygraph.estimation.types import SmootherAids
    from skygraph.paving.solve import SolveOptions, solve
    from skygraph.paving.track import TrackOptions

    from skygraph.estimation.metrics import update_rate_hz

    camera = load_camera(flight.directory / "camera.yaml")
    site = load_site(flight.directory / "site.yaml") if layout is None else layout.site(flight.directory)
    name, plane_z0, rts = SOLVE_AS[method.name]
    started = time.process_time()
    detections = tuple(only_known(d, site) for d in run.detections)
    pnp_config = TrackOptions().pnp
    estimates = tuple(estimate_frame(d, camera, site, pnp_config, plane_z0) for d in detections)
    try:
        solution = solve(name, detections, estimates, camera, site, SolveOptions(rts=rts),
                         SmootherAids(homographies=run.homographies))
    except ValueError as exc:
        return {"error": str(exc)}
    cpu_s = time.process_time() - started
    record: dict = {"estimates_from": solution.label, "solve_cpu_s": round(cpu_s, 2),
                    "feature_markers": len(site.feature_markers)}
    if solution.fallback_reason:
        record["fallback"] = solution.fallback_reason
    used = [sum(1 for m in d.markers if m.marker_id in {f.marker_id for f in site.feature_markers})
            for d in detections]
    record["feature_markers_seen_mean"] = round(float(np.mean(used)), 3) if used else None
    runs, rates = {}, {}
    for k, target in enumerate(site.targets):
        truth = read_target_csv(flight.directory / "truth" / f"{target.name}.csv")
        row_of = {int(f): i for i, f in enumerate(truth["frame"])}
        truth_xyz = np.column_stack([truth["x"], truth["y"], truth["z"]])
        visible = cm._visible(truth)
        errors, stds, frames = [], [], []
        estimated = 0
        for frame in solution.frames:
            solved = frame.targets[k]
            if solved is None:
                continue
            estimated += 1
            if frame.frame not in row_of:
                continue
            errors.append(solved.site_t_target - truth_xyz[row_of[frame.frame]])
            stds.append(np.full(3, np.nan) if solved.std_m is None else solved.std_m)
            frames.append(frame.frame)
        covered = int(sum(visible[row_of[f]] for f in frames))
        runs[target.name] = cm.TargetRun(np.array(errors).reshape(-1, 3), np.array(stds).reshape(-1, 3),
                                         int(visible.sum()), covered, np.array(frames, dtype=np.int64))
        rates[target.name] = round(update_rate_hz(estimated, run.frames_read, run.frame_rate_hz), 3)
    record.update(cm.accuracy_record(list(runs.values())))
    record["update_rate_hz"] = rates
    record["_runs"] = runs
    return record


def _pct(runs: list, level: float) -> float | None:
    errors = np.concatenate([r.horizontal_m for r in runs]) if runs else np.zeros(0)
    return None if errors.size == 0 else round(100 * float(np.percentile(errors, level)), 3)


def pooled(records: list[dict]) -> dict:
    """Horizontal percentiles (cm) over several runs' frames, and their mean update rate."""
    runs = [r for rec in records if "_runs" in rec for r in rec["_runs"].values()]
    rates = [v for rec in records for v in rec.get("update_rate_hz", {}).values() if v is not None]
    return {f"p{level}": _pct(runs, level) for level in LEVELS} | {
        "frames": int(sum(r.horizontal_m.size for r in runs)),
        "update_rate_hz": round(float(np.mean(rates)), 3) if rates else None}


def public(record: dict) -> dict:
    return {k: v for k, v in record.items() if not k.startswith("_")}


# ---------------------------------------------------------------------------
# the parts


def fit_line(x: list[float], y: list[float]) -> dict | None:
    """Least squares y = intercept + slope x, with R^2 (None for fewer than 3 points or no spread)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 3 or np.ptp(x) == 0:
        return None
    slope, intercept = np.polyfit(x, y, 1)
    residual = y - (intercept + slope * x)
    total = float(np.sum((y - y.mean()) ** 2))
    r2 = None if total == 0 else 1 - float(np.sum(residual ** 2)) / total
    return {"slope": float(slope), "intercept": float(intercept), "r2": None if r2 is None else round(r2, 4),
            "n": int(x.size)}


def altitude_part(flights: dict, runs: dict, methods) -> dict:
    """Table 1: per mode and altitude, S_m and each method's percentiles and update rate."""
    table = {}
    for mode in cm.MODES:
        rows = []
        for (m, altitude), flight in sorted(flights.items(), key=lambda kv: kv[0][1]):
            if m != mode:
                continue
            info = simulation_info(flight.directory)
            row = {"altitude_m": altitude, "case": flight.case.name, "flight_from": flight.source,
                   "frames": info["frames"], "S_m": info["feature_area_ratio"],
                   "S_m_target": info["target_area_ratio"], "methods": {}}
            for method in methods:
                rec = runs.get((mode, altitude, None, method.name))
                if rec is None:
                    continue
                row["methods"][method.name] = public(rec) if "error" in rec else {
                    **pooled([rec]), "coverage": rec["coverage"],
                    "feature_markers_seen_mean": rec["feature_markers_seen_mean"],
                    **({"fallback": rec["fallback"]} if rec.get("fallback") else {})}
            rows.append(row)
        if rows:
            table[mode] = rows
    return table


def update_rate_part(table: dict, methods) -> dict:
    """Fig 21: update rate against S_m, per method over every altitude case (both modes), and per mode."""
    out = {}
    for method in methods:
        entry = {}
        for scope in ("all", *cm.MODES):
            xs, ys = [], []
            for mode, rows in table.items():
                if scope not in ("all", mode):
                    continue
                for row in rows:
                    rate = row["methods"].get(method.name, {}).get("update_rate_hz")
                    if rate is not None and row["S_m"] is not None:
                        xs.append(row["S_m"])
                        ys.append(rate)
            entry[scope] = {"fit": fit_line(xs, ys), "S_m": xs, "update_rate_hz": ys}
        out[method.name] = entry
    return out


def density_part(runs: dict, altitude: float, counts: tuple[int, ...], methods, control: bool) -> dict:
    """Figs 18/20: per mode, count and method the percentiles and rate; the true-survey control;
    and per method whether more markers helped (p50 with the most under IMPROVEMENT x p50 with the fewest)."""
    out = {}
    for mode in cm.MODES:
        rows = []
        for count in counts:
            layout = None if count == max(counts) else f"n{count}"
            row = {"markers": count, "methods": {}}
            for method in methods:
                rec = runs.get((mode, altitude, layout, method.name))
                if rec is not None:
                    row["methods"][method.name] = public(rec) if "error" in rec else {
                        **pooled([rec]), "feature_markers_seen_mean": rec["feature_markers_seen_mean"]}
            rec = runs.get((mode, altitude, f"true_n{count}", CONTROL_METHOD))
            if control and rec is not None:
                row["methods"][f"{CONTROL_METHOD}_true_survey"] = public(rec) if "error" in rec else {
                    **pooled([rec]), "feature_markers_seen_mean": rec["feature_markers_seen_mean"]}
            if row["methods"]:
                rows.append(row)
        if not rows:
            continue
        verdicts = {}
        names = sorted({name for row in rows for name in row["methods"]})
        for name in names:
            p50 = [(row["markers"], row["methods"].get(name, {}).get("p50")) for row in rows]
            most = p50[0][1]
            others = [v for _, v in p50[1:] if v is not None]
            typical = float(np.median(others)) if others else None
            verdicts[name] = {
                "p50_most_cm": most, "p50_fewer_median_cm": None if typical is None else round(typical, 3),
                "counts_with_estimates": [n for n, v in p50 if v is not None],
                "more_markers_helped": None if most is None or typical is None else bool(most < IMPROVEMENT * typical)}
        out[mode] = {"rows": rows, "verdicts": verdicts}
    return out


def advice_part(table: dict, runs: dict, altitude: float, methods) -> dict:
    """Hover against follow pooled over the altitudes; two axes against one line at `altitude`."""
    hover_follow = {}
    for method in methods:
        entry = {}
        for mode in cm.MODES:
            recs = [rec for (m, _, layout, name), rec in runs.items()
                    if m == mode and layout is None and name == method.name and "error" not in rec]
            entry[mode] = pooled(recs) if recs else None
        h, f = entry.get("hover"), entry.get("follow")
        entry["hover_better_p95"] = None if not h or not f or h["p95"] is None or f["p95"] is None \
            else bool(h["p95"] < f["p95"])
        entry["hover_minus_follow_rate_hz"] = None if not h or not f or h["update_rate_hz"] is None \
            or f["update_rate_hz"] is None else round(h["update_rate_hz"] - f["update_rate_hz"], 3)
        hover_follow[method.name] = entry
    axes = {}
    for mode in cm.MODES:
        block = {}
        for name in PAPER_METHODS:
            one, two = runs.get((mode, altitude, "one_axis", name)), runs.get((mode, altitude, "two_axis", name))
            if one is None or two is None:
                continue
            one_p = pooled([one]) if "error" not in one else None
            two_p = pooled([two]) if "error" not in two else None
            block[name] = {"one_axis": one_p or public(one), "two_axis": two_p or public(two),
                           "one_axis_coverage": one.get("coverage"), "two_axis_coverage": two.get("coverage")}
        if block:
            axes[mode] = block
    return {"hover_vs_follow": hover_follow, "two_axes_vs_one": axes}


# ---------------------------------------------------------------------------
# plots


COLOURS = cm.COLOURS | {f"{CONTROL_METHOD}_true_survey": "black"}


def plot_altitudes(table: dict, methods, path: Path) -> None:
    plt = cm._pyplot()
    modes = list(table)
    fig, axes = plt.subplots(1, len(modes), figsize=(6 * len(modes), 4.5), squeeze=False, sharey=True)
    for ax, mode in zip(axes[0], modes):
        for method in methods:
            pts = [(row["altitude_m"], row["methods"].get(method.name, {})) for row in table[mode]]
            pts = [(a, r) for a, r in pts if r.get("p50") is not None]
            if not pts:
                continue
            alt = [a for a, _ in pts]
            colour = COLOURS.get(method.name)
            ax.plot(alt, [r["p50"] for _, r in pts], "-o", color=colour, ms=3, label=f"{method.name} p50")
            ax.plot(alt, [r["p95"] for _, r in pts], "--", color=colour, lw=1, label=f"{method.name} p95")
            ax.fill_between(alt, [r["p50"] for _, r in pts], [r["p75"] for _, r in pts], color=colour, alpha=0.12)
        ax.set_yscale("log")
        ax.set_xlabel("altitude (m)")
        ax.set_title(f"{mode}: horizontal target error (band p50-p75)", fontsize=10)
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=6, ncol=2)
    axes[0][0].set_ylabel("error (cm, log scale)")
    fig.suptitle("Paving paper Table 1 / Figs 17, 19 reproduced: error against altitude", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_density(density: dict, path: Path, altitude: float) -> None:
    plt = cm._pyplot()
    modes = list(density)
    fig, axes = plt.subplots(2, len(modes), figsize=(6 * len(modes), 7), squeeze=False, sharex=True)
    for col, mode in enumerate(modes):
        rows = density[mode]["rows"]
        names = sorted({n for row in rows for n in row["methods"]})
        for name in names:
            pts = [(row["markers"], row["methods"].get(name, {})) for row in rows]
            err = [(n, r) for n, r in pts if r.get("p50") is not None]
            colour = COLOURS.get(name)
            style = ":" if name.endswith("true_survey") else "-"
            if err:
                axes[0][col].plot([n for n, _ in err], [r["p50"] for _, r in err], style + "o", color=colour, ms=3,
                                  label=f"{name} p50")
                axes[0][col].plot([n for n, _ in err], [r["p95"] for _, r in err], style, color=colour, lw=0.8,
                                  alpha=0.6)
            rate = [(n, r["update_rate_hz"]) for n, r in pts if r.get("update_rate_hz") is not None]
            if rate:
                axes[1][col].plot([n for n, _ in rate], [v for _, v in rate], style + "o", color=colour, ms=3,
                                  label=name)
        axes[0][col].set_yscale("log")
        axes[0][col].set_title(f"{mode}, {altitude:g} m: error (p50 markers, p95 thin)", fontsize=10)
        axes[0][col].set_ylabel("horizontal error (cm)")
        axes[1][col].set_ylabel("update rate (Hz, Eq. 5)")
        axes[1][col].set_xlabel("feature markers in site.yaml")
        for ax in axes[:, col]:
            ax.grid(True, which="both", alpha=0.25)
            ax.legend(fontsize=6)
    axes[1][0].invert_xaxis()  # shared: fewer markers to the right, as markers are taken away
    fig.suptitle("Paving paper Figs 18 / 20 reproduced: marker density", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_update_rate(rates: dict, path: Path) -> None:
    plt = cm._pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for name, entry in rates.items():
        xs, ys = entry["all"]["S_m"], entry["all"]["update_rate_hz"]
        if not xs:
            continue
        colour = COLOURS.get(name)
        ax.plot(np.array(xs) * 1e4, ys, "o", color=colour, ms=4, alpha=0.8)
        fit = entry["all"]["fit"]
        if fit:
            grid = np.linspace(min(xs), max(xs), 20)
            ax.plot(grid * 1e4, fit["intercept"] + fit["slope"] * grid, "-", color=colour, lw=1,
                    label=f"{name}: U = {fit['intercept']:.1f} + {fit['slope'] * 1e-4:.3g} S_m[1e-4]"
                          + ("" if fit["r2"] is None else f", R² {fit['r2']:.2f}"))
        else:
            ax.plot([], [], "o", color=colour, label=name)
    ax.set_xlabel("S_m (feature marker area / image area, x 1e-4)")
    ax.set_ylabel("update rate (Hz, Eq. 5)")
    ax.set_title("Paving paper Fig 21 reproduced: update rate against S_m (hover and follow)", fontsize=10)
    ax.grid(True, alpha=0.25)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------
# main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--altitudes", type=float, nargs="+", metavar="M",
                        help="drone altitudes (default 13 15 ... 27); the density and axes parts use the highest")
    parser.add_argument("--modes", nargs="+", choices=cm.MODES, help="hover and/or follow (default both)")
    parser.add_argument("--methods", nargs="+", choices=PAPER_METHODS, help=f"default {' '.join(PAPER_METHODS)}")
    parser.add_argument("--counts", type=int, nargs="+", help="feature-marker counts (default 10 down to 4)")
    parser.add_argument("--frames", type=int, help="frames of flights rendered here (default 150)")
    parser.add_argument("--width", type=int, help="image width, px (default 1920)")
    parser.add_argument("--seed", type=int, default=1000, help="base seed, as compare_methods (default 1000)")
    parser.add_argument("--reuse-from", type=Path, default=ROOT / "results" / "_scratch" / "compare_methods",
                        help="compare_methods' scratch: flights of the same case and settings are read from it")
    parser.add_argument("--scratch", type=Path, default=ROOT / "results" / "_scratch" / "reproduce_paving")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "reproduce_paving.json")
    parser.add_argument("--no-control", action="store_true", help="skip the true-survey control runs")
    parser.add_argument("--no-axes", action="store_true", help="skip the one-line against two-axes runs")
    parser.add_argument("--axes-methods", nargs="+", choices=PAPER_METHODS,
                        help=f"methods of the axes test (default {' '.join(AXES_METHODS)})")
    parser.add_argument("--no-render", action="store_true",
                        help="leave out cases whose flight is not rendered yet (with --resume: results so far)")
    parser.add_argument("--resume", action="store_true", help="reuse every step whose recorded command line matches")
    parser.add_argument("--quick", action="store_true",
                        help="one tiny case of each part: hover 13 m, 640 px, 15 frames, pnp_paper and pnp, "
                             "10 and 6 markers")
    args = parser.parse_args(argv)
    if args.quick:
        args.altitudes = args.altitudes or [13.0]
        args.modes = args.modes or ["hover"]
        args.methods = args.methods or ["pnp_paper", "pnp"]
        args.counts = args.counts or [10, 6]
        args.axes_methods = args.axes_methods or ["pnp"]
        args.frames = args.frames or 15
        args.width = args.width or 640
        args.reuse_from = None
    args.altitudes = sorted(args.altitudes or DEFAULT_ALTITUDES_M)
    args.modes = args.modes or list(cm.MODES)
    args.methods = args.methods or list(PAPER_METHODS)
    args.counts = sorted(set(args.counts or DENSITY_COUNTS), reverse=True)
    args.axes_methods = args.axes_methods or list(AXES_METHODS)
    args.frames = args.frames or 150
    args.width = args.width or 1920
    if args.frames < 2:
        parser.error(f"--frames: expected at least 2, got {args.frames}")
    if any(c < 1 for c in args.counts):
        parser.error(f"--counts: expected positive counts, got {args.counts}")
    return args


def spread_order(values: list[float], first: list[float]) -> list[float]:
    """`values` with `first` leading, then each next the farthest from those before it: a run
    cut short still spans the range."""
    order = [v for v in dict.fromkeys(first) if v in values]
    rest = [v for v in values if v not in order]
    while rest:
        pick = max(rest, key=lambda v: min((abs(v - o) for o in order), default=0.0))
        order.append(pick)
        rest.remove(pick)
    return order


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    args = parse_args(argv)
    if argv is None:
        signal.signal(signal.SIGTERM, cm._interrupt)  # a killed run takes its running skygraph process with it
    started, started_utc = time.perf_counter(), datetime.now(timezone.utc)
    methods = tuple(m for m in cm.METHODS if m.name in args.methods)
    settings = cm.Settings(frames=args.frames, width_px=args.width)
    scratch: Path = args.scratch
    logs = scratch / "logs"
    scratch.mkdir(parents=True, exist_ok=True)
    top = max(args.altitudes)
    cases = [cm.Case(mode, a, cm.case_seed(args.seed, mode, a)) for a in args.altitudes for mode in args.modes]
    # Runs: (mode, altitude, layout name or None, method name) -> record. The top altitude's
    # variants come first: they need no rendering when compare_methods rendered that flight.
    # Flights already rendered (compare_methods' or ours) first: a run cut short has them all.
    rendered = sorted({c.altitude_m for c in cases if flight_exists(c, settings, scratch, args.reuse_from)})
    order = spread_order(args.altitudes, first=[top, min(args.altitudes), *rendered])
    cases.sort(key=lambda c: (order.index(c.altitude_m), c.mode))
    n_variants = (len(args.counts) - 1) * len(methods) + (0 if args.no_control else len(args.counts)) \
        + (0 if args.no_axes else 2 * len(args.axes_methods))
    bar = tqdm(total=len(cases) * (1 + len(methods)) + len(args.modes) * n_variants, desc="reproduce paving",
               unit="step", disable=None, file=sys.stderr)
    flights: dict = {}
    runs: dict = {}
    failures: list[str] = []
    not_run: list[str] = []

    def note(what: str, record: dict) -> None:
        bar.update(1)
        if "error" in record:
            failures.append(f"{what}: {record['error']}")
        tqdm.write(f"{what}: {'failed: ' + record['error'] if 'error' in record else 'done'}", file=sys.stderr)

    code = cm.code_state()
    with bar:
        for case in cases:
            flight = get_flight(case, settings, scratch, args.reuse_from, args.resume, logs, not args.no_render)
            bar.update(1)
            if flight is None:
                not_run.append(case.name)
                bar.update(len(methods))
                continue
            tqdm.write(f"{case.name}: flight {'from ' + flight.source if flight.reused else 'rendered'}",
                       file=sys.stderr)
            if flight.step.returncode != 0:
                failures.append(f"{case.name} simulate: {flight.step.message}")
                continue
            flights[(case.mode, case.altitude_m)] = flight
            run = pass1(flight, scratch, args.resume)
            variants: list[tuple[Layout | None, tuple]] = [(None, methods)]
            if case.altitude_m == top:
                site = load_site(flight.directory / "site.yaml")
                for count in args.counts[1:]:
                    variants.append((Layout(f"n{count}", spread_subset(site, count)), methods))
                if not args.no_control:
                    control = tuple(m for m in cm.METHODS if m.name == CONTROL_METHOD)
                    for count in args.counts:
                        variants.append((Layout(f"true_n{count}", spread_subset(site, count), True), control))
                if not args.no_axes and (pair := axes_layouts(site)) is not None:
                    axes = tuple(m for m in cm.METHODS if m.name in args.axes_methods)
                    variants += [(pair[0], axes), (pair[1], axes)]
            for layout, chosen in variants:
                for method in chosen:
                    record = cached_solve_record(flight, run, layout, method, scratch, args.resume)
                    runs[(case.mode, case.altitude_m, layout.name if layout else None, method.name)] = record
                    if layout is not None:
                        record["marker_ids"] = list(layout.marker_ids or ())
                    note(f"{case.name} {layout.name if layout else 'all'} {method.name}", record)

    table = altitude_part(flights, runs, methods)
    rates = update_rate_part(table, methods)
    density = density_part(runs, top, tuple(args.counts), methods, not args.no_control)
    advice = advice_part(table, runs, top, methods)
    out: Path = args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    plots = {"altitudes": out.with_name(f"{out.stem}_altitudes.png"),
             "density": out.with_name(f"{out.stem}_density.png"),
             "update_rate": out.with_name(f"{out.stem}_update_rate.png")}
    plot_altitudes(table, methods, plots["altitudes"])
    plot_density(density, plots["density"], top)
    plot_update_rate(rates, plots["update_rate"])
    layouts = {}
    for (mode, altitude, layout, _), rec in runs.items():
        if layout is not None and "marker_ids" in rec:
            layouts[layout] = rec["marker_ids"]
    write_json(out, {
        "description": "the paving paper's experiments with every method (scripts/reproduce_paving.py)",
        "command": ["scripts/reproduce_paving.py", *(sys.argv[1:] if argv is None else argv)],
        "git_commit": cm._git("rev-parse", "HEAD"),
        "code_state": code,
        "flights": {case: {"from": f.source, "directory": str(f.directory), "simulate": f.step.to_dict()}
                    for case, f in ((f.case.name, f) for f in flights.values())},
        "started_utc": started_utc.isoformat(timespec="seconds"),
        "wall_s": round(time.perf_counter() - started, 1),
        "settings": {"altitudes_m": args.altitudes, "modes": args.modes, "methods": list(args.methods),
                     "frames_rendered_here": settings.frames, "width_px": settings.width_px,
                     "noise": settings.noise, "calibration_error": settings.calibration_error,
                     "survey_sigma_m": settings.survey_sigma_m, "base_seed": args.seed,
                     "density_altitude_m": top, "density_counts": args.counts,
                     "reused_flights_from": None if args.reuse_from is None else str(args.reuse_from),
                     "target": "roller (marker 1.10 m up); the paper's field test used a trolley",
                     "error": "horizontal distance of the target marker centre from the truth, cm",
                     "S_m": "mean feature-marker image area / image area over the flight (simulator truth)",
                     "layouts": layouts, "more_markers_helped_rule":
                         f"p50 with all markers < {IMPROVEMENT} x the median p50 with fewer (counts with estimates)"},
        "paper": PAPER,
        "table_1": table,
        "figure_21": rates,
        "density": density,
        "advice": advice,
        "failures": failures,
        "not_run": {"cases": not_run, "why": "--no-render: their flights were not rendered yet"} if not_run else None,
        "plots": {k: p.name for k, p in plots.items()},
    })
    print(text_report(table, density, rates, advice))
    print(f"\nwrote {out} and {', '.join(p.name for p in plots.values())} in "
          f"{(time.perf_counter() - started) / 60:.1f} min", file=sys.stderr)
    for failure in failures:
        print(f"reproduce_paving: failed: {failure}", file=sys.stderr)
    return 1 if failures else 0


def _f(value, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def text_report(table: dict, density: dict, rates: dict, advice: dict) -> str:
    lines = []
    for mode, rows in table.items():
        names = sorted({n for row in rows for n in row["methods"]}, key=PAPER_METHODS.index)
        lines.append(f"Table 1, {mode}: S_m (1e-4) and p50/p75/p95 cm, update Hz per method: {', '.join(names)}")
        for row in rows:
            cells = []
            for name in names:
                r = row["methods"].get(name, {})
                cells.append("failed" if "error" in r else
                             f"{_f(r.get('p50'))}/{_f(r.get('p75'))}/{_f(r.get('p95'))} {_f(r.get('update_rate_hz'))}Hz")
            sm = row["S_m"]
            lines.append(f"  {row['altitude_m']:4.0f} m  S_m {_f(None if sm is None else sm * 1e4, 2):>5}  "
                         + "  ".join(cells))
    for mode, block in density.items():
        lines.append(f"density, {mode}: p50/p95 cm, update Hz")
        for row in block["rows"]:
            lines.append(f"  {row['markers']:2d} markers  " + "  ".join(
                f"{n} {_f(r.get('p50'))}/{_f(r.get('p95'))} {_f(r.get('update_rate_hz'))}Hz"
                for n, r in row["methods"].items()))
        lines.append("  more markers helped: " + ", ".join(f"{n}={v['more_markers_helped']}"
                                                         for n, v in block["verdicts"].items()))
    for name, entry in rates.items():
        fit = entry["all"]["fit"]
        lines.append(f"Fig 21 {name}: " + ("no fit" if fit is None else
                                           f"U = {fit['intercept']:.2f} + {fit['slope']:.4g} S_m, R² {fit['r2']}"))
    for name, entry in advice["hover_vs_follow"].items():
        lines.append(f"hover vs follow {name}: hover p95 lower {entry['hover_better_p95']}, "
                     f"hover minus follow rate {entry['hover_minus_follow_rate_hz']} Hz")
    for mode, block in advice["two_axes_vs_one"].items():
        for name, entry in block.items():
            lines.append(f"axes {mode} {name}: one line p50/p95 {_f(entry['one_axis'].get('p50'))}/"
                         f"{_f(entry['one_axis'].get('p95'))} cov {entry['one_axis_coverage']}; two axes "
                         f"{_f(entry['two_axis'].get('p50'))}/{_f(entry['two_axis'].get('p95'))} "
                         f"cov {entry['two_axis_coverage']}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
