"""The parking thesis's experiments (Eq. 3.1, Figs 3.3 to 3.7, Tables 3.1 and 3.2) rerun beside ours.

    .venv/bin/python scripts/reproduce_parking.py             # the full experiment
    .venv/bin/python scripts/reproduce_parking.py --quick     # one tiny case of each part (tests)
    .venv/bin/python scripts/reproduce_parking.py --resume    # reuse finished steps: rebuild the JSON and plots

Built on scripts/compare_parking.py (its cases, settings, `skygraph park` runs and
the judging of every distance row against the truth) and scripts/fit_perimeter_law.py:

- Eq. 3.1: the perimeter law m_px = a / h^b fitted to single simulated hover
  frames of the roof marker at 10 to 30 m (as the thesis's Appendix A.1), at the
  thesis's 4K (--law-width), with h the camera's height above the marker's plane
  (what `skygraph park` uses) and, as a second reading, above the ground.
- Figs 3.3 to 3.7 and Table 3.1: the signed car-to-corner distance error against
  the true distance in 20 cm bins over 0 to 10 m, for the scale method as it
  comes, for the scale method with the thesis's linear compensation (a straight
  line error = k d + c fitted to the scale method's errors and subtracted; fitted
  on the other flights, leave one flight out, so no flight is corrected with its
  own errors), and for the smoother without any compensation; the Table 3.1 bins
  (MAE, MAE + 1 sigma, RMS, ARE) of all three beside the thesis's.
- Table 3.2: the controller step responses of results/controller_steps.json
  (scripts/controller_steps.py) beside the thesis's (null here; docs/papers.md
  quotes them).

Flights and park runs compare_parking already finished (its scratch, the same
command lines) are read from there, never written; the others are run here.

Writes --out (results/reproduce_parking.json) and PNGs beside it
(results/reproduce_parking_*.png).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _script(name: str):
    """scripts/<name>.py as a module (scripts/ is not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # its dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


cp = _script("compare_parking")
law_script = _script("fit_perimeter_law")

from skygraph.frontend.vehicle_pose import fit_perimeter_law  # noqa: E402
from skygraph.outputs import write_json  # noqa: E402

BIN_M = 0.20
RANGE_M = 10.0
LAW_HEIGHTS_M = tuple(float(h) for h in range(10, 31, 2))
THESIS = {
    "table_3_1_0_10m": {"mae_cm": 2.84, "mae_plus_1sigma_cm": 4.86, "rms_cm": 3.48, "are_pct": 0.61},
    "eq_3_1": {"a": 6978.9, "b": 1.012, "r2": 0.992},
    "source": "the numbers quoted in the issues (Table 3.1 over 0-10 m, Eq. 3.1); the thesis itself is not in "
              "the library, so its figures 3.3-3.7 and Table 3.2 are not available (null)",
    "figures_3_3_to_3_7": None,
    "table_3_2": None,
}
SERIES = ("scale", "scale_compensated", "smoother")


# ---------------------------------------------------------------------------
# Eq. 3.1


def law_part(width_px: int, heights_m: tuple[float, ...], seed: int, cache: Path, resume: bool) -> dict:
    """The perimeter law fitted to simulated hovers, against height above the marker and above the ground."""
    key = {"width_px": width_px, "heights_m": list(heights_m), "seed": seed}
    if resume and cache.is_file():
        stored = json.loads(cache.read_text())
        if stored.get("key") == key:
            samples = stored["samples"]
        else:
            samples = None
    else:
        samples = None
    if samples is None:
        heights, perimeters, info = law_script.simulate_samples(width_px, list(heights_m), seed)
        samples = {"height_above_marker_m": heights.tolist(), "perimeter_px": perimeters.tolist(), "info": info}
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps({"key": key, "samples": samples}, indent=1))
    from skygraph.datasets.parking import ParkingConfig, simulate_parking

    marker_height = simulate_parking(ParkingConfig(seed=seed, width_px=64, frames=1)).vehicle.marker_height_m
    h = np.array(samples["height_above_marker_m"])
    m = np.array(samples["perimeter_px"])
    info = samples["info"]
    out = {"samples": len(h), "width_px": width_px, "marker_size_m": info.get("marker_size_m"),
           "focal_px": info.get("focal_px"), "marker_height_m": marker_height,
           "height_above_marker_m": h.tolist(), "perimeter_px": m.tolist()}
    for name, heights in (("above_marker", h), ("above_ground", h + marker_height)):
        try:
            law = fit_perimeter_law(heights, m)
        except ValueError as exc:
            out[name] = {"error": str(exc)}
            continue
        out[name] = {"a": round(law.a, 2), "b": round(law.b, 5), "r2": None if law.r2 is None else round(law.r2, 6)}
    if info.get("focal_px") and info.get("marker_size_m"):
        out["pinhole_a"] = round(4 * info["marker_size_m"] * info["focal_px"], 2)
    thesis = THESIS["eq_3_1"]
    fit = out.get("above_marker", {})
    if "a" in fit:
        out["vs_thesis"] = {"a_ratio": round(fit["a"] / thesis["a"], 4), "b_minus_thesis": round(fit["b"] - thesis["b"], 4),
                            "r2_minus_thesis": None if fit["r2"] is None else round(fit["r2"] - thesis["r2"], 6)}
    return out


# ---------------------------------------------------------------------------
# parking runs: compare_parking's finished steps, else our own


def finished(directory: Path, argv: list[str]) -> dict | None:
    record = directory / cp.STEP_RECORD
    if not record.is_file():
        return None
    data = json.loads(record.read_text())
    return {**data, "reused": True, "from": "compare_parking"} if data.get("argv") == argv and \
        data.get("returncode") == 0 else None


def rendered_flight(directory: Path, case, settings) -> dict | None:
    """A flight compare_parking rendered for this case with these settings, however it was run
    (by its script or by hand): judged by the simulator's own record of its configuration."""
    record, video = directory / "truth" / "simulation.json", directory / "video.mp4"
    if not (record.is_file() and video.is_file() and (directory / "vehicle.yaml").is_file()):
        return None
    if time.time() - max(record.stat().st_mtime, video.stat().st_mtime) < 60:
        return None  # perhaps still being written
    config = json.loads(record.read_text()).get("config", {})
    wanted = {"seed": case.seed, "altitude_m": float(case.altitude_m), "follow": case.mode == "follow",
              "width_px": settings.width_px, "fps": settings.fps, "frames": settings.frames}
    if any(config.get(k) != v for k, v in wanted.items()):
        return None
    return {"argv": settings.simulate_argv(case, directory), "returncode": 0, "reused": True,
            "from": "compare_parking (matched by truth/simulation.json config)"}


def step(argv_for, theirs: Path | None, mine: Path, log: Path, resume: bool, run: bool) -> tuple[dict | None, Path]:
    """(the step's record, the directory it wrote): compare_parking's when it finished the same
    command, else ours (reused with `resume`, run when `run`); None when not available."""
    if theirs is not None and (done := finished(theirs, argv_for(theirs))) is not None:
        return done, theirs
    if not run:
        done = finished(mine, argv_for(mine))
        return done, mine
    return cp.run_step(argv_for(mine), mine, log, resume), mine


@dataclass(frozen=True)
class FlightRows:
    case: str
    mode: str
    rows: dict
    """method -> compare_parking.Rows."""


def parking_runs(cases, settings, theirs_root: Path | None, scratch: Path, resume: bool, run: bool,
                 progress) -> tuple[list[FlightRows], list[str], dict]:
    flights, failures, records = [], [], {}
    for case in cases:
        theirs = None if theirs_root is None else theirs_root / "flights" / case.name
        if theirs is not None and (sim := rendered_flight(theirs, case, settings)) is not None:
            flight = theirs
        else:
            sim, flight = step(lambda d: settings.simulate_argv(case, d), theirs, scratch / "flights" / case.name,
                               scratch / "logs" / f"{case.name}.simulate.log", resume, run)
        progress(f"{case.name}: simulate {'not run' if sim is None else cp._took(sim)}")
        if sim is None:
            records[case.name] = {"not_run": True}
            continue
        if sim["returncode"] != 0:
            failures.append(f"{case.name} simulate: {sim.get('message')}")
            continue
        rows, record = {}, {"flight": str(flight), "simulate_from": sim.get("from", "here"), "methods": {}}
        for method in cp.METHODS:
            park, out = step(lambda d: cp.park_argv(flight, d, method),
                             None if theirs_root is None else theirs_root / "park" / f"{case.name}_{method}",
                             scratch / "park" / f"{case.name}_{method}", scratch / "logs" / f"{case.name}.{method}.log",
                             resume, run)
            progress(f"{case.name}: park {method} {'not run' if park is None else cp._took(park)}")
            if park is None:
                continue
            if park["returncode"] != 0:
                failures.append(f"{case.name} {method}: {park.get('message')}")
                continue
            rows[method], judged = cp.judge_run(out, flight / "truth")
            record["methods"][method] = {"from": park.get("from", "here"), "out": str(out),
                                         "recall": judged["recall"], "rows": int(rows[method].error_m.size)}
        records[case.name] = record
        if rows:
            flights.append(FlightRows(case.name, case.mode, rows))
    return flights, failures, records


# ---------------------------------------------------------------------------
# the thesis's compensation and profiles


def fit_compensation(true_m: np.ndarray, error_m: np.ndarray) -> tuple[float, float] | None:
    """(k, c) of error = k d + c over 0..RANGE_M by least squares (None with fewer than 3 rows or no spread)."""
    near = true_m <= RANGE_M
    d, e = true_m[near], error_m[near]
    if d.size < 3 or np.ptp(d) == 0:
        return None
    k, c = np.polyfit(d, e, 1)
    return float(k), float(c)


def compensated(flights: list[FlightRows], method: str = "scale") -> tuple[dict, dict]:
    """The method's rows per flight with the thesis's linear compensation, each flight corrected by
    the line fitted to the other flights (in-sample when there is only one); (rows per case, fits)."""
    out, fits = {}, {}
    have = [f for f in flights if method in f.rows]
    for flight in have:
        others = [f.rows[method] for f in have if f is not flight] or [flight.rows[method]]
        pooled_rows = cp.Rows.concat(others)
        fit = fit_compensation(pooled_rows.true_m, pooled_rows.error_m)
        fits[flight.case] = {"k": None if fit is None else fit[0], "c_m": None if fit is None else fit[1],
                             "fitted_on": "other flights" if len(have) > 1 else "this flight (in-sample: one flight)"}
        if fit is None:
            continue
        rows = flight.rows[method]
        k, c = fit
        out[flight.case] = cp.Rows(rows.error_m - (k * rows.true_m + c), rows.true_m, rows.std_m, rows.standstill)
    return out, fits


def profile(rows, bin_m: float = BIN_M, range_m: float = RANGE_M) -> list[dict]:
    """Signed error per true-distance bin: n, mean, std, RMS (cm)."""
    edges = np.arange(0.0, range_m + 1e-9, bin_m)
    index = np.digitize(rows.true_m, edges) - 1
    bins = []
    for i in range(len(edges) - 1):
        e = rows.error_m[index == i]
        bins.append({"lo_m": round(float(edges[i]), 3), "hi_m": round(float(edges[i + 1]), 3), "n": int(e.size),
                     "mean_cm": None if e.size == 0 else round(100 * float(np.mean(e)), 3),
                     "std_cm": None if e.size < 2 else round(100 * float(np.std(e, ddof=1)), 3),
                     "rms_cm": None if e.size == 0 else round(100 * float(np.sqrt(np.mean(e ** 2))), 3)})
    return bins


def trend(rows) -> dict | None:
    """The straight line through the signed errors over 0..RANGE_M (cm per m, cm)."""
    fit = fit_compensation(rows.true_m, rows.error_m)
    return None if fit is None else {"slope_cm_per_m": round(100 * fit[0], 4), "intercept_cm": round(100 * fit[1], 3)}


def series_rows(flights: list[FlightRows]) -> tuple[dict, dict]:
    comp, fits = compensated(flights)
    series = {
        "scale": cp.Rows.concat([f.rows["scale"] for f in flights if "scale" in f.rows]),
        "scale_compensated": cp.Rows.concat(list(comp.values())),
        "smoother": cp.Rows.concat([f.rows["smoother"] for f in flights if "smoother" in f.rows]),
    }
    return series, fits


def table_3_1(series: dict) -> dict:
    out = {}
    for name, rows in series.items():
        record = cp.table_record(rows)
        out[name] = record["table"]
    out["thesis_0_10m"] = THESIS["table_3_1_0_10m"]
    return out


def table_3_2(path: Path) -> dict:
    if not path.is_file():
        return {"available": False, "note": f"{path.name} not found: run scripts/controller_steps.py"}
    data = json.loads(path.read_text())
    rows = {}
    for test, axes in data.get("tests", {}).items():
        for axis, entry in axes.items():
            rows[f"{test}:{axis}"] = {"step": entry.get("step"), "unit": entry.get("unit"), "ours": entry.get("ours"),
                                      "ours_disturbed": entry.get("ours_disturbed"), "thesis": entry.get("thesis")}
    return {"from": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path),
            "thesis_note": data.get("thesis_table_3_2", {}).get("note"), "rows": rows}


# ---------------------------------------------------------------------------
# plots


COLOURS = {"scale": "tab:blue", "scale_compensated": "tab:orange", "smoother": "tab:green"}


def plot_profiles(series: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SERIES), figsize=(5 * len(SERIES), 4), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], SERIES):
        rows = series[name]
        near = rows.true_m <= RANGE_M
        ax.plot(rows.true_m[near], 100 * rows.error_m[near], ".", ms=1.5, color="0.7", alpha=0.5, zorder=1)
        bins = [b for b in profile(rows) if b["n"] >= 3]
        if bins:
            centre = [(b["lo_m"] + b["hi_m"]) / 2 for b in bins]
            mean = np.array([b["mean_cm"] for b in bins])
            std = np.array([b["std_cm"] or 0.0 for b in bins])
            ax.plot(centre, mean, "-o", ms=2.5, color=COLOURS[name], label="mean per 20 cm bin", zorder=3)
            ax.fill_between(centre, mean - std, mean + std, color=COLOURS[name], alpha=0.2, label="± 1σ", zorder=2)
        line = trend(rows)
        if line:
            grid = np.array([0.0, RANGE_M])
            ax.plot(grid, line["intercept_cm"] + line["slope_cm_per_m"] * grid, "k--", lw=0.8,
                    label=f"trend {line['slope_cm_per_m']:+.2f} cm/m")
        table = cp.table_record(rows)["table"].get("0-10 m", {})
        ax.set_title(f"{name}: RMS 0-10 m {table.get('rms_cm') or float('nan'):.2f} cm "
                     f"(thesis 3.48)", fontsize=9)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlim(0, RANGE_M)
        ax.set_xlabel("true distance car to corner (m)")
        ax.grid(alpha=0.25)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="lower left")
    axes[0][0].set_ylabel("signed distance error (cm)")
    fig.suptitle("Parking thesis Figs 3.3-3.7 reproduced: signed error against distance", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_law(law: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    h, m = np.array(law["height_above_marker_m"]), np.array(law["perimeter_px"])
    ax.plot(h, m, "o", ms=4, label=f"simulated hovers ({law['width_px']} px)")
    grid = np.linspace(max(h.min() * 0.95, 1.0), h.max() * 1.05, 100) if h.size else np.zeros(0)
    fit = law.get("above_marker", {})
    if "a" in fit and grid.size:
        ax.plot(grid, fit["a"] / grid ** fit["b"], "-", label=f"ours: {fit['a']:.0f} / h^{fit['b']:.3f}, R² {fit['r2']:.4f}")
    thesis = THESIS["eq_3_1"]
    if grid.size:
        ax.plot(grid, thesis["a"] / grid ** thesis["b"], "--", color="0.4",
                label=f"thesis: {thesis['a']} / h^{thesis['b']} (its camera)")
    ax.set_xlabel("camera height above the roof marker h (m)")
    ax.set_ylabel("marker perimeter m (px)")
    ax.set_title("Parking thesis Eq. 3.1 reproduced", fontsize=10)
    ax.grid(alpha=0.25)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------
# main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="one tiny case of each part: compare_parking's quick case (960 px, 6 frames), the "
                             "law at 10, 14, 18 m on 960 px")
    parser.add_argument("--resume", action="store_true", help="reuse finished steps")
    parser.add_argument("--no-run", action="store_true",
                        help="run no flight or park step: only those finished (here or by compare_parking)")
    parser.add_argument("--law-width", type=int, help="image width of the Eq. 3.1 hovers (default 3840, the thesis's 4K)")
    parser.add_argument("--law-heights", type=float, nargs="+", metavar="M", help="altitudes (default 10 12 ... 30)")
    parser.add_argument("--seed", type=int, default=0, help="the Eq. 3.1 lot's seed (default 0)")
    parser.add_argument("--cases", nargs="+", help="only these compare_parking cases (e.g. hover_20m_s1)")
    parser.add_argument("--reuse-from", type=Path, default=ROOT / "results" / "_scratch" / "compare_parking",
                        help="compare_parking's scratch, read-only (default results/_scratch/compare_parking)")
    parser.add_argument("--scratch", type=Path, default=ROOT / "results" / "_scratch" / "reproduce_parking")
    parser.add_argument("--controller", type=Path, default=ROOT / "results" / "controller_steps.json")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "reproduce_parking.json",
                        help="the JSON file to write, PNGs beside it; an existing directory gets "
                             "reproduce_parking.json in it (default results/reproduce_parking.json)")
    args = parser.parse_args(argv)
    if args.out.is_dir():  # e.g. what `mktemp -d` gives: the files go into it
        args.out = args.out / "reproduce_parking.json"
    if args.quick:
        args.law_width = args.law_width or 960
        args.law_heights = args.law_heights or [10.0, 14.0, 18.0]
        args.reuse_from = None
    args.law_width = args.law_width or 3840
    args.law_heights = tuple(sorted(args.law_heights or LAW_HEIGHTS_M))
    return args


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    args = parse_args(argv)
    started, started_utc = time.perf_counter(), datetime.now(timezone.utc)
    if args.quick:
        # compare_parking's quick 480 px is too coarse for the roof marker at 22 m (found in no frame).
        settings, cases = cp.Settings(960, 5.0, 6), cp.QUICK_CASES
    else:
        settings, cases = cp.Settings(960, 5.0, None), cp.FULL_CASES
    if args.cases:
        cases = tuple(c for c in cases if c.name in set(args.cases))
    scratch: Path = args.scratch
    bar = tqdm(total=1 + len(cases) * (1 + len(cp.METHODS)), desc="reproduce parking", unit="step", disable=None,
               file=sys.stderr)

    def progress(text: str) -> None:
        bar.update(1)
        tqdm.write(text, file=sys.stderr)

    with bar:
        law = law_part(args.law_width, args.law_heights, args.seed, scratch / "law_samples.json", args.resume)
        progress(f"Eq. 3.1: {law.get('above_marker')}")
        flights, failures, records = parking_runs(cases, settings, args.reuse_from, scratch, args.resume,
                                                  not args.no_run, progress)
    series, fits = series_rows(flights)
    figures = {name: {"profile_20cm": profile(rows), "trend": trend(rows), "rows": int(rows.error_m.size)}
               for name, rows in series.items()}
    by_mode = {}
    for mode in sorted({f.mode for f in flights}):
        mine = [f for f in flights if f.mode == mode]
        mode_series, _ = series_rows(mine) if len(mine) > 0 else ({}, {})
        by_mode[mode] = table_3_1(mode_series)
    out: Path = args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    plots = {"profiles": out.with_name(f"{out.stem}_profiles.png"), "law": out.with_name(f"{out.stem}_law.png")}
    plot_profiles(series, plots["profiles"])
    plot_law(law, plots["law"])
    table = table_3_1(series)
    write_json(out, {
        "description": "the parking thesis's experiments beside ours (scripts/reproduce_parking.py)",
        "command": ["scripts/reproduce_parking.py", *(sys.argv[1:] if argv is None else argv)],
        "git_commit": cp._git("rev-parse", "HEAD"),
        "started_utc": started_utc.isoformat(timespec="seconds"),
        "wall_s": round(time.perf_counter() - started, 1),
        "settings": {"width_px": settings.width_px, "fps": settings.fps,
                     "frames": settings.frames or "whole manoeuvre", "cases": [c.name for c in cases],
                     "bin_m": BIN_M, "range_m": RANGE_M,
                     "compensation": "error = k d + c fitted by least squares to the scale method's signed errors "
                                     "over 0-10 m, leave one flight out, and subtracted",
                     "reused_from": None if args.reuse_from is None else str(args.reuse_from)},
        "thesis": THESIS,
        "eq_3_1": law,
        "table_3_1": table,
        "table_3_1_by_mode": by_mode,
        "figures_3_3_to_3_7": figures,
        "compensation_fits": fits,
        "table_3_2": table_3_2(args.controller),
        "flights": records,
        "failures": failures,
        "plots": {k: p.name for k, p in plots.items()},
    })
    print(text_report(law, table, figures))
    print(f"wrote {out} and {', '.join(p.name for p in plots.values())} in "
          f"{(time.perf_counter() - started) / 60:.1f} min", file=sys.stderr)
    for failure in failures:
        print(f"reproduce_parking: failed: {failure}", file=sys.stderr)
    return 1 if failures else 0


def _f(value, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def text_report(law: dict, table: dict, figures: dict) -> str:
    lines = []
    fit, thesis = law.get("above_marker", {}), THESIS["eq_3_1"]
    lines.append(f"Eq. 3.1 ({law['samples']} hovers, {law['width_px']} px): a {_f(fit.get('a'), 1)} "
                 f"b {_f(fit.get('b'), 4)} R² {_f(fit.get('r2'), 5)}   thesis a {thesis['a']} b {thesis['b']} "
                 f"R² {thesis['r2']}   pinhole a {_f(law.get('pinhole_a'), 1)}")
    ground = law.get("above_ground", {})
    lines.append(f"  against height above the ground: a {_f(ground.get('a'), 1)} b {_f(ground.get('b'), 4)} "
                 f"R² {_f(ground.get('r2'), 5)}")
    lines.append("Table 3.1, 0-10 m (cm, ARE %): MAE / MAE+1σ / RMS / ARE")
    t = table["thesis_0_10m"]
    lines.append(f"  thesis             {t['mae_cm']:.2f} / {t['mae_plus_1sigma_cm']:.2f} / {t['rms_cm']:.2f} / "
                 f"{t['are_pct']:.2f}")
    for name in SERIES:
        b = table[name].get("0-10 m", {})
        lines.append(f"  {name:<18} {_f(b.get('mae_cm'))} / {_f(b.get('mae_plus_1sigma_cm'))} / {_f(b.get('rms_cm'))} "
                     f"/ {_f(b.get('are_pct'))}  (n {b.get('n')})")
    for name, fig in figures.items():
        tr = fig["trend"]
        lines.append(f"trend {name}: " + ("-" if tr is None else
                                          f"{tr['slope_cm_per_m']:+.3f} cm/m, {tr['intercept_cm']:+.2f} cm at 0 m"))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
