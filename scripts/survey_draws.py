"""Every method on many survey errors: the per-flight offset, measured as a distribution.

    .venv/bin/python scripts/survey_draws.py                  # after scripts/compare_methods.py
    .venv/bin/python scripts/survey_draws.py --draws 8 --cases hover_13m follow_27m

On a realistic flight the error of every method is mostly one offset, common to
all frames: the survey error of the feature markers in view. scripts/compare_methods.py
simulates one survey per flight, so its pooled percentiles rest on eight offsets:
too few to judge a p95 ratio or the calibration of a stated sigma. The survey error
enters only site.yaml (the video shows the true markers), so this script takes each
flight compare_methods rendered, detects its markers once (the same pass 1 as
`skygraph track`, with its ground homographies), and then, for each of --draws
surveys drawn anew around the true positions (site_true.yaml) with the flight's
sigma, solves every method on the same detections through the same code
`skygraph track` runs (skygraph.frontend.pnp.estimate_frame, skygraph.paving.solve.solve).

Writes --out (results/survey_draws.json): per mode (hover, follow) and method the
pooled horizontal error percentiles, the 1/2-sigma containment, the p95 ratios to
the height-correct pnp, the smoother's feature markers against the truth beside
the survey's, and the bound no camera can beat: the target error that the survey's
common offset alone would cause (a rigid fit of the surveyed to the true markers
in view, applied at the target); and a PNG of the pooled error CDFs beside it.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skygraph.estimation.metrics import calibration  # noqa: E402
from skygraph.frontend.pnp import estimate_frame  # noqa: E402
from skygraph.frontend.types import FeatureMarker, Site  # noqa: E402
from skygraph.config import load_camera, load_site  # noqa: E402
from skygraph.outputs import read_target_csv  # noqa: E402
from skygraph.estimation.types import SmootherAids  # noqa: E402
from skygraph.paving.solve import SolveOptions, solve  # noqa: E402
from skygraph.paving.track import TrackOptions, track_frames  # noqa: E402

SCRATCH = ROOT / "results" / "_scratch" / "compare_methods"
CACHE = ROOT / "results" / "_scratch" / "survey_draws"
CASES = tuple(f"{mode}_{h}m" for mode in ("hover", "follow") for h in (13, 18, 22, 27))


def methods(refine_intrinsics: bool) -> dict[str, tuple[str, SolveOptions]]:
    from skygraph.estimation.types import SmootherOptions

    smoother = SmootherOptions()
    out = {
        "pnp": ("pnp", SolveOptions()),
        "filter": ("filter", SolveOptions()),
        "filter_rts": ("filter", SolveOptions(rts=True)),
        "smoother": ("smoother", SolveOptions(smoother=smoother)),
        "smoother_online": ("smoother", SolveOptions(online=True, smoother=smoother)),
    }
    if refine_intrinsics:
        out["smoother_intrinsics"] = ("smoother", SolveOptions(smoother=replace(smoother, refine_intrinsics=True)))
    return out


def pass1(case: str):
    """The flight's detections, PnP estimates and homographies, as `skygraph track
    --method smoother --full-frame` reads them (cached per case, keyed on the video file;
    a pass 1 cut short by Ctrl-C is never cached)."""
    return flight_pass1(SCRATCH / case / "flight", CACHE / f"{case}.pkl")


def flight_pass1(flight: Path, cached: Path):
    """`pass1` of the flight in `flight`, cached in the pickle `cached`."""
    from skygraph.datasets.video import iter_frames, probe_video
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.paving.aids import GroundPairing, PairingConfig, homography_config

    video_path = flight / "video.mp4"
    stat = video_path.stat()
    key = f"{video_path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}"
    if cached.exists():
        stored = pickle.loads(cached.read_bytes())
        if isinstance(stored, tuple) and stored[0] == key:
            return stored[1]
    camera, site = load_camera(flight / "camera.yaml"), load_site(flight / "site.yaml")
    detector = MarkerDetector(DetectorConfig(site.dictionary, {}, "auto", flight), camera)
    video = probe_video(video_path)
    pairing = GroundPairing(site, camera, PairingConfig(homography_config("klt")))
    run = track_frames(iter_frames(video_path), detector, camera, site, TrackOptions(method="smoother"),
                       video.fps, video.frame_count, None, pairing)
    if run.partial:
        raise KeyboardInterrupt
    cached.parent.mkdir(parents=True, exist_ok=True)
    cached.write_bytes(pickle.dumps((key, run)))
    return run


def drawn_site(true_site: Site, rng: np.random.Generator) -> Site:
    markers = tuple(FeatureMarker(m.marker_id, m.site_t_marker + rng.normal(0.0, m.sigma_m, 3), m.sigma_m)
                    for m in true_site.feature_markers)
    return replace(true_site, feature_markers=markers)


def common_offset_bound(site: Site, true_site: Site, seen_ids: set[int], truth_xyz: np.ndarray) -> np.ndarray:
    """Horizontal target error (m, per truth row) that the survey alone causes: the
    rigid transform that best maps the true markers in view onto their surveyed
    positions, applied at the target (a perfect camera sees the true layout and is
    placed by the survey)."""
    surveyed = {m.marker_id: m.site_t_marker for m in site.feature_markers}
    true = {m.marker_id: m.site_t_marker for m in true_site.feature_markers}
    ids = sorted(seen_ids & set(surveyed))
    A, B = np.array([true[i] for i in ids]), np.array([surveyed[i] for i in ids])
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    moved = (truth_xyz - ca) @ R.T + cb
    return np.hypot(*(moved - truth_xyz)[:, :2].T)


def evaluate(solution, truth) -> dict:
    frames, xyz = truth
    row = {int(f): k for k, f in enumerate(frames)}
    errors, stds, used = [], [], []
    for frame in solution.frames:
        target = frame.targets[0]
        if target is None or frame.frame not in row:
            continue
        errors.append(target.site_t_target - xyz[row[frame.frame]])
        stds.append(np.full(3, np.nan) if target.std_m is None else target.std_m)
        used.append(frame.frame)
    return {"errors": np.array(errors).reshape(-1, 3), "std": np.array(stds).reshape(-1, 3), "frames": used}


def run_case(case: str, draws: int, seed: int, refine_intrinsics: bool, progress) -> list[dict]:
    flight = SCRATCH / case / "flight"
    camera = load_camera(flight / "camera.yaml")
    true_site = load_site(flight / "truth" / "site_true.yaml")
    truth_table = read_target_csv(flight / "truth" / f"{true_site.targets[0].name}.csv")
    truth = (truth_table["frame"].astype(int), np.column_stack([truth_table[c] for c in "xyz"]))
    run = pass1(case)
    seen = {d.marker_id for frame in run.detections for d in frame.markers}
    aids = SmootherAids(homographies=run.homographies)
    rng = np.random.default_rng(seed)
    records = []
    for draw in range(draws):
        site = drawn_site(true_site, rng)
        estimates = tuple(estimate_frame(d, camera, site, TrackOptions().pnp) for d in run.detections)
        record = {"case": case, "draw": draw,
                  "bound_m": common_offset_bound(site, true_site, seen, truth[1]).tolist(), "methods": {}}
        for name, (method, options) in methods(refine_intrinsics).items():
            started = time.process_time()
            solution = solve(method, run.detections, estimates, camera, site, options, aids)
            result = evaluate(solution, truth)
            record["methods"][name] = {"errors": result["errors"].tolist(), "std": result["std"].tolist(),
                                       "frames": result["frames"], "from": solution.label,
                                       "cpu_s": time.process_time() - started}
            if solution.features:
                true = {m.marker_id: m.site_t_marker for m in true_site.feature_markers}
                record["methods"][name]["features"] = [
                    {"id": f.marker_id, "estimate_error_m": float(np.hypot(*(f.site_t_marker - true[f.marker_id])[:2])),
                     "survey_error_m": float(np.hypot(*(f.survey_site_t_marker - true[f.marker_id])[:2]))}
                    for f in solution.features]
            progress(f"{case} draw {draw} {name}")
        print(f"survey_draws: {case} draw {draw}: " + ", ".join(
            f"{name} p95 {_p95_cm(m['errors'])}" for name, m in record["methods"].items()), file=sys.stderr, flush=True)
        records.append(record)
    return records


def _p95_cm(errors) -> float | None:
    e = np.array(errors).reshape(-1, 3)
    return 100 * float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 95)) if len(e) else None


def _on_pnp_frames(records: list[dict]) -> dict:
    """p95 horizontal error of each method on the frames where pnp has an estimate
    (the filter and the smoother also bridge frames pnp has none of)."""
    out = {}
    for name in records[0]["methods"]:
        h = []
        for r in records:
            pnp_frames = set(r["methods"]["pnp"].get("frames", []))
            m = r["methods"][name]
            e = np.array(m["errors"]).reshape(-1, 3)
            keep = [k for k, f in enumerate(m.get("frames", [])) if f in pnp_frames]
            h.append(np.hypot(e[keep, 0], e[keep, 1]))
        h = np.concatenate(h) if h else np.array([])
        out[name] = 100 * float(np.percentile(h, 95)) if len(h) else None
    return out


def issue_targets(pooled_: dict) -> dict:
    """Issue 4's targets, judged on every survey draw pooled per mode."""
    targets: dict = {}
    for mode, b in pooled_.items():
        sm, pnp = b["smoother"], b["pnp"]
        cal = sm.get("calibration", {})
        on = b["p95_cm_on_pnp_frames"]
        bound = b.get("survey_offset_bound_cm")
        t = {
            "smoother_p95_at_most_half_pnp": {
                # On the same frames: pnp's p95 is over the frames it can estimate at all.
                "met": on["smoother"] <= 0.5 * on["pnp"],
                "ratio_on_pnp_frames": on["smoother"] / on["pnp"],
                "ratio": b["p95_ratio_to_pnp"]["smoother"],
                **({"lowest_possible_ratio": b["p95_ratio_to_pnp"]["survey_offset_bound"],
                    "note": "the survey's common offset alone (a perfect camera placed by the survey) already gives "
                            "this ratio: no estimator with only this survey can go below it"} if bound else {})},
            # Judged on x and y: the simulator puts each marker exactly at its stated
            # height, so z errors sit far inside the 2 cm height prior (z_axis_1sigma).
            "smoother_1sigma_60_76": {"met": 0.60 <= cal.get("xy_axis_1sigma", -1) <= 0.76,
                                      "xy_axis_1sigma": cal.get("xy_axis_1sigma"),
                                      "axis_1sigma_with_z": cal.get("axis_1sigma"),
                                      "z_axis_1sigma": cal.get("z_axis_1sigma"),
                                      "horizontal_ellipse_1sigma": cal.get("horizontal_1sigma")},
            "smoother_2sigma_90": {"met": cal.get("xy_axis_2sigma", -1) >= 0.90,
                                   "xy_axis_2sigma": cal.get("xy_axis_2sigma"),
                                   "axis_2sigma_with_z": cal.get("axis_2sigma")},
            "filter_between_pnp_and_smoother": {
                "met": (on["smoother"] or 0) <= (on["filter"] or 0) <= (on["pnp"] or 0),
                "p95_cm_on_pnp_frames": {k: on[k] for k in ("smoother", "filter", "filter_rts", "pnp")}},
            "online_within_1_5x_smoother": {
                "met": b["smoother_online"]["horizontal_cm"]["p95"] <= 1.5 * sm["horizontal_cm"]["p95"],
                "ratio": b["smoother_online"]["horizontal_cm"]["p95"] / sm["horizontal_cm"]["p95"]},
        }
        if "features" in sm:
            f = sm["features"]
            t["features_closer_than_survey"] = {"met": f["estimate_rms_cm"] < f["survey_rms_cm"], **f}
        targets[mode] = t
    return targets


def pooled(records: list[dict]) -> dict:
    out: dict = {}
    for mode in ("hover", "follow"):
        mine = [r for r in records if r["case"].startswith(mode)]
        if not mine:
            continue
        block: dict = {"realisations": len(mine)}
        if mode == "hover":
            bound = np.concatenate([r["bound_m"] for r in mine])
            block["survey_offset_bound_cm"] = {"p50": 100 * float(np.median(bound)),
                                               "p95": 100 * float(np.percentile(bound, 95))}
        else:
            block["survey_offset_bound_cm"] = None
            block["survey_offset_bound_note"] = (
                "not a floor in follow: each frame sees a different subset, and the smoother pools them all")
        for name in mine[0]["methods"]:
            e = np.concatenate([np.array(r["methods"][name]["errors"]).reshape(-1, 3) for r in mine])
            s = np.concatenate([np.array(r["methods"][name]["std"]).reshape(-1, 3) for r in mine])
            h = np.hypot(e[:, 0], e[:, 1])
            if len(h) == 0:
                block[name] = {"frames": 0}
                continue
            entry = {"frames": int(len(h)),
                     "horizontal_cm": {p: 100 * float(np.percentile(h, q)) for p, q in
                                       (("p50", 50), ("p75", 75), ("p95", 95))},
                     "cpu_s_mean": float(np.mean([r["methods"][name]["cpu_s"] for r in mine]))}
            if np.isfinite(s).all() and len(s):
                c = calibration(e, s)
                z = np.abs(e) / s
                entry["calibration"] = {"axis_1sigma": c.axis_within_1sigma, "axis_2sigma": c.axis_within_2sigma,
                                        "xy_axis_1sigma": float(np.mean(z[:, :2] <= 1)),
                                        "xy_axis_2sigma": float(np.mean(z[:, :2] <= 2)),
                                        "z_axis_1sigma": float(np.mean(z[:, 2] <= 1)),
                                        "horizontal_1sigma": c.horizontal_within_1sigma,
                                        "horizontal_2sigma": c.horizontal_within_2sigma}
            feats = [f for r in mine for f in r["methods"][name].get("features", [])]
            if feats:
                est = np.array([f["estimate_error_m"] for f in feats])
                sur = np.array([f["survey_error_m"] for f in feats])
                entry["features"] = {"markers": len(feats), "improved": int(np.sum(est < sur)),
                                     "estimate_rms_cm": 100 * float(np.sqrt(np.mean(est ** 2))),
                                     "survey_rms_cm": 100 * float(np.sqrt(np.mean(sur ** 2)))}
            block[name] = entry
        pnp95 = block["pnp"]["horizontal_cm"]["p95"]
        block["p95_ratio_to_pnp"] = {name: block[name]["horizontal_cm"]["p95"] / pnp95
                                     for name in mine[0]["methods"] if block[name]["frames"]}
        if block["survey_offset_bound_cm"]:
            block["p95_ratio_to_pnp"]["survey_offset_bound"] = block["survey_offset_bound_cm"]["p95"] / pnp95
        block["p95_cm_on_pnp_frames"] = _on_pnp_frames(mine)
        out[mode] = block
    return out


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, mode in zip(axes, ("hover", "follow")):
        mine = [r for r in records if r["case"].startswith(mode)]
        if not mine:
            continue
        for name in mine[0]["methods"]:
            e = np.concatenate([np.array(r["methods"][name]["errors"]).reshape(-1, 3) for r in mine])
            h = np.sort(100 * np.hypot(e[:, 0], e[:, 1]))
            ax.plot(h, np.arange(1, len(h) + 1) / len(h), label=name)
        if mode == "hover":  # in follow the frames see different subsets: no floor of this kind
            bound = np.sort(100 * np.concatenate([r["bound_m"] for r in mine]))
            ax.plot(bound, np.arange(1, len(bound) + 1) / len(bound), "k--", label="survey offset alone (floor)")
        for level in (0.5, 0.75, 0.95):
            ax.axhline(level, color="0.8", lw=0.8)
        ax.set_title(f"{mode}: {len(mine)} flights x surveys")
        ax.set_xlabel("horizontal target error (cm)")
        ax.set_xlim(0, None)
    axes[0].set_ylabel("share of frames")
    for ax in axes:
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES))
    parser.add_argument("--draws", type=int, default=6)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--refine-intrinsics", action="store_true", help="also the smoother with intrinsics refined")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "survey_draws.json")
    parser.add_argument("--resume", action="store_true", help="reuse the cases already solved with these settings")
    args = parser.parse_args(argv)
    missing = [c for c in args.cases if not (SCRATCH / c / "flight" / "video.mp4").exists()]
    if missing:
        print(f"survey_draws: error: {SCRATCH}: no rendered flight for {', '.join(missing)} "
              f"(run scripts/compare_methods.py first)", file=sys.stderr)
        return 2
    from tqdm import tqdm

    bar = tqdm(total=len(args.cases) * args.draws * len(methods(args.refine_intrinsics)), file=sys.stderr,
               disable=None)

    def progress(what: str) -> None:
        bar.set_postfix_str(what, refresh=False)
        bar.update(1)

    started = time.perf_counter()
    records = []
    for k, case in enumerate(args.cases):
        # Each case's records are kept as soon as they exist: a run stopped later
        # resumes from them (--resume) instead of solving them again.
        kept = CACHE / f"{case}_draws{args.draws}_seed{args.seed + 1000 * k}{'_K' if args.refine_intrinsics else ''}.json"
        if args.resume and kept.exists():
            records += json.loads(kept.read_text())
            continue
        case_records = run_case(case, args.draws, args.seed + 1000 * k, args.refine_intrinsics, progress)
        kept.write_text(json.dumps(case_records))
        records += case_records
    bar.close()
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {
        "description": "every method on the same detections under many survey draws (scripts/survey_draws.py)",
        "git_commit": commit, "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "wall_s": round(time.perf_counter() - started, 1),
        "settings": {"cases": args.cases, "draws": args.draws, "seed": args.seed,
                     "flights_from": str(SCRATCH.relative_to(ROOT))},
        "pooled": (pooled_ := pooled(records)),
        "targets": issue_targets(pooled_),
        "per_draw_p95_cm": [{"case": r["case"], "draw": r["draw"],
                             **{name: _p95_cm(m["errors"]) for name, m in r["methods"].items()},
                             "survey_offset_bound": 100 * float(np.percentile(r["bound_m"], 95))} for r in records],
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    plot(records, args.out.with_suffix(".png"))
    print(json.dumps(result["targets"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
