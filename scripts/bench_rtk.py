"""RTK drone positions against the survey floor, on hover flights (issue 18, part 5).

    nice .venv/bin/python scripts/bench_rtk.py                 # ~20 min on 2 busy cores
    nice .venv/bin/python scripts/bench_rtk.py --altitudes 18 --seeds 1 --draws 2   # a quick look

For each hover flight (altitude x seed; 300 frames, 1280 px, mild noise and
calibration error, as scripts/compare_methods.py's flights but with the drone's
telemetry) `skygraph simulate paving --srt --srt-rtk` writes an RTK SRT: a fixed
solution per frame, 2 cm white per horizontal axis (3.5 cm in height), from an antenna
whose true lever arm is the nominal 0,0,-0.15 m (15 cm above the nadir camera) plus a
draw of 1 cm per axis, and a clock offset drawn within +-0.1 s. The tracker is told the
nominal lever arm with a 1 cm prior and the offset's prior 0 +- 0.2 s: "lever arm and
offset unknown within priors". Pass 1 (detections, PnP, homographies) runs once per
video; then, for each of --draws surveys drawn anew around truth/site_true.yaml (as
scripts/survey_draws.py does), the smoother solves without the SRT and with it (the
clock offset by its profile, skygraph.paving.offsets), each with camera.yaml's
intrinsics as given and refined (their mild error as the prior).

Per draw, three floors in the same frames' target errors:
- the survey floor (scripts/survey_draws.py's common_offset_bound): the rigid fit of the
  markers in view to their survey, applied at the target; what a perfect camera placed
  by the survey alone gets;
- the RTK floor: the best rigid correction the survey and the RTK fixes together allow
  (a weighted least-squares fit of a translation and a turn about the camera to the
  markers' survey errors and to the camera's RTK error: the realised mean of the fixes
  the smoother uses plus the lever arm's error, at sigma sqrt(sigma_arm^2 +
  sigma_fix^2 / n)), applied at the target: what a perfect camera with the survey and
  these fixes gets. The fixes hold the camera's centre, not its attitude: a turn of the
  whole flight about the camera moves the target as the survey's offset does and the
  fixes do not see it; only the markers' heights and their spread about the camera
  tell it, so this floor lies close to the survey's in a hover;
- the same with the antenna known exactly (the fixes' noise alone): the turn's bound.

Writes --out (results/rtk.json): the pooled p95 of the smoother with and without RTK,
both floors, their ratios to the survey floor, the 1/2-sigma coverage of x and y, the
clock offsets found, and the issue's target judged.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from survey_draws import common_offset_bound, drawn_site, evaluate, flight_pass1  # noqa: E402

from skygraph.cli import main as skygraph_main  # noqa: E402
from skygraph.config import load_camera, load_site  # noqa: E402
from skygraph.estimation.clock_offset import OffsetPrior  # noqa: E402
from skygraph.estimation.gps_factors import RTK_INTERVAL_S  # noqa: E402
from skygraph.frontend.pnp import estimate_frame  # noqa: E402
from skygraph.outputs import read_csv, read_target_csv  # noqa: E402
from skygraph.paving import track  # noqa: E402
from skygraph.paving.aids import load_drone_log  # noqa: E402
from skygraph.paving.offsets import ClockedLog, solve_with_offsets  # noqa: E402
from skygraph.paving.solve import SolveOptions  # noqa: E402
from skygraph.paving.track import TrackOptions  # noqa: E402
from skygraph.estimation.types import SmootherOptions  # noqa: E402

SCRATCH = ROOT / "results" / "_scratch" / "bench_rtk"
NOMINAL_ARM_M = np.array([0.0, 0.0, -0.15])
ARM_SIGMA_M = 0.01
OFFSET_PRIOR = OffsetPrior(0.0, 0.2)
REFINED = TrackOptions(method="smoother", solve=SolveOptions(smoother=SmootherOptions(refine_intrinsics=True)))
"""The smoother with the intrinsics estimated too: with the camera's height held by RTK,
the image's scale tells the focal length (mild calibration error: 0.3 % of it); with the
intrinsics as given, that error's scale fights the RTK height (4 cm at 13 m)."""
METHODS = ("smoother", "smoother_intrinsics", "smoother_rtk", "smoother_rtk_intrinsics")
RTK_SIGMA_M = 0.02
FRAMES, WIDTH_PX = 300, 1280


def flight_dir(altitude_m: float, seed: int) -> Path:
    return SCRATCH / f"hover_{altitude_m:g}m_seed{seed}" / "flight"


def simulate(altitude_m: float, seed: int) -> tuple[Path, dict]:
    """The flight (reused when simulate's manifest says it is complete), and its true
    lever arm and clock offset."""
    flight = flight_dir(altitude_m, seed)
    rng = np.random.default_rng([seed, int(altitude_m * 10), 0x27C])
    arm = NOMINAL_ARM_M + rng.normal(0.0, ARM_SIGMA_M, 3)
    offset = float(rng.uniform(-0.1, 0.1))
    truth = {"lever_arm_m": [round(float(v), 4) for v in arm], "offset_s": round(offset, 3)}
    manifest = flight / "manifest.json"
    if (manifest.exists() and json.loads(manifest.read_text()).get("state") == "complete"
            and (flight / "video.SRT").exists()):
        return flight, truth
    argv = ["simulate", "paving", "--out", str(flight), "--seed", str(seed), "--frames", str(FRAMES), "--width",
            str(WIDTH_PX), "--altitude", f"{altitude_m:g}", "--noise", "mild", "--calibration-error", "mild",
            "--survey-sigma", "0.05", "--srt", "--srt-rtk", "--srt-sigma", f"{RTK_SIGMA_M:g}",
            "--srt-lever-arm=" + ",".join(f"{v:.4f}" for v in arm),
            f"--srt-offset={offset:.3f}"]
    if flight.exists():
        import shutil

        shutil.rmtree(flight)
    flight.parent.mkdir(parents=True, exist_ok=True)
    if skygraph_main(argv) != 0:
        raise SystemExit(f"bench_rtk: simulate failed for {flight}")
    return flight, truth


def pass1(flight: Path):
    """skygraph track's pass 1 of the flight (smoother, full frame, KLT homographies), cached."""
    return flight_pass1(flight, flight.parent / "pass1.pkl")


def _quaternion_matrix(qx, qy, qz, qw) -> np.ndarray:
    x, y, z, w = qx, qy, qz, qw
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def camera_measurement_error(flight: Path, true_site, arm_true: np.ndarray, fps: float) -> tuple[np.ndarray, int]:
    """The error of the camera position the RTK fixes give, as the smoother sees it: the
    mean over the fixes it uses (one per RTK_INTERVAL_S) of fix - R l_nominal - camera
    (the fixes' noise and the lever arm's error R (l_true - l_nominal)), and their count.
    The hover's motion within the clock offset (< 0.1 s) is below a millimetre."""
    log = load_drone_log(flight / "video.SRT", true_site, flight / "site.yaml").fixes
    cam = read_csv(flight / "truth" / "camera.csv", ["frame", "x", "y", "z", "qx", "qy", "qz", "qw"])
    step = max(1, int(round(RTK_INTERVAL_S * fps)))
    errors = []
    for k in range(0, min(len(log), len(cam["frame"])), step):
        R = _quaternion_matrix(cam["qx"][k], cam["qy"][k], cam["qz"][k], cam["qw"][k])
        centre = np.array([cam["x"][k], cam["y"][k], cam["z"][k]])
        errors.append(log.site_t[k] - R @ NOMINAL_ARM_M - centre)
    del arm_true  # in the fixes already (they were written from the true antenna)
    return np.mean(errors, axis=0), len(errors)


def rtk_floor(site, true_site, seen_ids: set[int], truth_xyz: np.ndarray, camera_centre: np.ndarray,
              camera_error: np.ndarray | None, camera_sigma_m: float) -> np.ndarray:
    """Horizontal target error (m, per truth row) of the best rigid correction, a
    translation T and a small turn w about the camera centre c (error at x: T + w x (x - c)),
    fitted by weighted least squares to the survey errors of the markers in view (at their
    sigmas) and, when given, to the camera's error at c (`camera_error`, at `camera_sigma_m`)."""
    surveyed = {m.marker_id: (m.site_t_marker, m.sigma_m) for m in site.feature_markers}
    true = {m.marker_id: m.site_t_marker for m in true_site.feature_markers}
    rows, values, weights = [], [], []
    for marker_id in sorted(seen_ids & set(surveyed)):
        position, sigma = surveyed[marker_id]
        rows.append(_rigid_rows(true[marker_id], camera_centre))
        values.append(position - true[marker_id])
        weights.append(np.full(3, 1.0 / sigma ** 2))
    if camera_error is not None:
        rows.append(np.hstack([np.eye(3), np.zeros((3, 3))]))
        values.append(camera_error)
        weights.append(np.full(3, 1.0 / camera_sigma_m ** 2))
    A, b, w = np.vstack(rows), np.concatenate(values), np.concatenate(weights)
    x = np.linalg.solve(A.T @ (w[:, None] * A), A.T @ (w * b))
    moved = np.array([_rigid_rows(p, camera_centre) @ x for p in truth_xyz])
    return np.hypot(moved[:, 0], moved[:, 1])


def _rigid_rows(point: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """d(error at point) / d(T, w): [I, -[point - centre]x]."""
    r = np.asarray(point, float) - centre
    skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    return np.hstack([np.eye(3), -skew])


def run_flight(altitude_m: float, seed: int, draws: int) -> list[dict]:
    flight, truth_clock = simulate(altitude_m, seed)
    camera = load_camera(flight / "camera.yaml")
    true_site = load_site(flight / "truth" / "site_true.yaml")
    table = read_target_csv(flight / "truth" / f"{true_site.targets[0].name}.csv")
    truth = (table["frame"].astype(int), np.column_stack([table[c] for c in "xyz"]))
    started = time.perf_counter()
    run = pass1(flight)
    pass1_s = time.perf_counter() - started
    seen = {d.marker_id for frame in run.detections for d in frame.markers}
    cam = read_csv(flight / "truth" / "camera.csv", ["x", "y", "z"])
    centre = np.mean(np.column_stack([cam["x"], cam["y"], cam["z"]]), axis=0)
    arm_true = np.array(truth_clock["lever_arm_m"])
    camera_error, used = camera_measurement_error(flight, true_site, arm_true, run.frame_rate_hz)
    # The same without the lever arm's error (the antenna known exactly): the fixes' noise alone.
    cam_q = read_csv(flight / "truth" / "camera.csv", ["qx", "qy", "qz", "qw"])
    R_mean = _quaternion_matrix(*(float(np.mean(cam_q[c])) for c in ("qx", "qy", "qz", "qw")))
    noise_error = camera_error - R_mean @ (arm_true - NOMINAL_ARM_M)
    camera_sigma = float(np.sqrt(ARM_SIGMA_M ** 2 + RTK_SIGMA_M ** 2 / used))
    rng = np.random.default_rng([seed, int(altitude_m * 10), 0x5D])
    options = TrackOptions(method="smoother")
    records = []
    for draw in range(draws):
        site = drawn_site(true_site, rng)
        estimates = tuple(estimate_frame(d, camera, site, options.pnp) for d in run.detections)
        drawn_run = replace(run, estimates=estimates)
        clock = time.process_time()
        plain, _ = track.solve_run(drawn_run, camera, site, options)
        plain_s = time.process_time() - clock
        plain_refined, _ = track.solve_run(drawn_run, camera, site, REFINED)
        drone = load_drone_log(flight / "video.SRT", site, flight / "site.yaml")
        clocked = ClockedLog(drone.fixes, 0, OFFSET_PRIOR, tuple(NOMINAL_ARM_M), drone=True,
                             lever_arm_sigma_m=ARM_SIGMA_M)
        clock = time.process_time()
        solved = solve_with_offsets(drawn_run, camera, site, options, [clocked])
        rtk_s = time.process_time() - clock
        refined = solve_with_offsets(drawn_run, camera, site, REFINED, [clocked]).solution
        record = {"case": f"hover_{altitude_m:g}m_seed{seed}", "altitude_m": altitude_m, "seed": seed, "draw": draw,
                  "truth": truth_clock, "survey_floor_m": common_offset_bound(site, true_site, seen, truth[1]).tolist(),
                  "rtk_floor_m": rtk_floor(site, true_site, seen, truth[1], centre, camera_error, camera_sigma).tolist(),
                  "rtk_floor_known_arm_m": rtk_floor(site, true_site, seen, truth[1], centre, noise_error,
                                                     RTK_SIGMA_M / np.sqrt(used)).tolist(),
                  "survey_floor_gls_m": rtk_floor(site, true_site, seen, truth[1], centre, None, 1.0).tolist(),
                  "clock_offset": solved.estimates["drone"].as_dict(), "rtk_fixes_joined": solved.joins["drone"][1].joined,
                  "cpu_s": {"smoother": plain_s, "smoother_rtk": rtk_s}, "methods": {}}
        for name, solution in (("smoother", plain), ("smoother_intrinsics", plain_refined),
                               ("smoother_rtk", solved.solution), ("smoother_rtk_intrinsics", refined)):
            result = evaluate(solution, truth)
            record["methods"][name] = {"errors": result["errors"].tolist(), "std": result["std"].tolist(),
                                       "camera_error_m": _camera_error(solution, flight)}
        records.append(record)
        print(f"bench_rtk: {record['case']} draw {draw}: p95 smoother {_p95_cm(record, 'smoother'):.2f} cm, "
              f"with RTK {_p95_cm(record, 'smoother_rtk'):.2f} cm, and intrinsics refined "
              f"{_p95_cm(record, 'smoother_rtk_intrinsics'):.2f} cm; floors survey "
              f"{100 * np.percentile(record['survey_floor_m'], 95):.2f}, RTK "
              f"{100 * np.percentile(record['rtk_floor_m'], 95):.2f} cm "
              f"(pass 1 {pass1_s:.0f} s, solves {plain_s:.1f} + {rtk_s:.1f} s cpu)", file=sys.stderr, flush=True)
    return records


def _camera_error(solution, flight: Path) -> list[float]:
    """Mean camera centre error (x, y, z) over the frames, metres."""
    cam = read_csv(flight / "truth" / "camera.csv", ["frame", "x", "y", "z"])
    by_frame = {int(f): np.array([x, y, z]) for f, x, y, z in zip(cam["frame"], cam["x"], cam["y"], cam["z"])}
    errors = [f.camera.site_T_cam[:3, 3] - by_frame[f.frame] for f in solution.frames
              if f.camera is not None and f.frame in by_frame]
    return [round(float(v), 5) for v in np.mean(errors, axis=0)]


def _p95_cm(record: dict, name: str) -> float:
    e = np.array(record["methods"][name]["errors"]).reshape(-1, 3)
    return 100 * float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 95))


def pooled(records: list[dict]) -> dict:
    floor = np.concatenate([r["survey_floor_m"] for r in records])
    floor95 = 100 * float(np.percentile(floor, 95))
    out: dict = {"realisations": len(records), "flights": len({r["case"] for r in records}),
                 "survey_floor_cm": {"p50": 100 * float(np.median(floor)), "p95": floor95}}
    for key in ("rtk_floor_m", "rtk_floor_known_arm_m", "survey_floor_gls_m"):
        values = np.concatenate([r[key] for r in records])
        per_draw = [np.percentile(r[key], 95) / np.percentile(r["survey_floor_m"], 95) for r in records]
        out[key.replace("_m", "_cm")] = {"p50": 100 * float(np.median(values)),
                                          "p95": 100 * float(np.percentile(values, 95)),
                                          "p95_ratio_to_survey_floor": 100 * float(np.percentile(values, 95)) / floor95,
                                          "median_draw_p95_ratio_to_its_survey_floor": float(np.median(per_draw))}
    for name in METHODS:
        e = np.concatenate([np.array(r["methods"][name]["errors"]).reshape(-1, 3) for r in records])
        s = np.concatenate([np.array(r["methods"][name]["std"]).reshape(-1, 3) for r in records])
        h = np.hypot(e[:, 0], e[:, 1])
        z = np.abs(e[:, :2]) / s[:, :2]
        cam = np.array([r["methods"][name]["camera_error_m"] for r in records])
        p95 = 100 * float(np.percentile(h, 95))
        per_draw = [_p95_cm(r, name) / (100 * float(np.percentile(r["survey_floor_m"], 95))) for r in records]
        out[name] = {"frames": int(len(h)), "horizontal_cm": {"p50": 100 * float(np.median(h)), "p95": p95},
                     "p95_ratio_to_survey_floor": p95 / floor95,
                     "median_draw_p95_ratio_to_its_survey_floor": float(np.median(per_draw)),
                     "xy_axis_1sigma": float(np.mean(z <= 1)), "xy_axis_2sigma": float(np.mean(z <= 2)),
                     "z_rms_cm": 100 * float(np.sqrt(np.mean(e[:, 2] ** 2))),
                     "camera_mean_error_rms_cm": [100 * float(v) for v in np.sqrt(np.mean(cam ** 2, axis=0))]}
    offsets = [(r["clock_offset"], r["truth"]["offset_s"]) for r in records]
    estimated = [(c["offset_s"], c["sigma_s"], t) for c, t in offsets if c["estimated"]]
    out["clock_offset"] = {"estimated": len(estimated), "of": len(offsets),
                           "within_1sigma": (float(np.mean([abs(o - t) <= s for o, s, t in estimated]))
                                             if estimated else None),
                           "notes": sorted({c.get("note", "") for c, _ in offsets} - {""})}
    return out


def judged(block: dict) -> dict:
    """The issue's target, on the smoother with RTK and the intrinsics refined (what track
    advises with RTK: see skygraph.paving.run); the other configurations beside it."""
    ratio = block["smoother_rtk_intrinsics"]["p95_ratio_to_survey_floor"]
    best = block["rtk_floor_cm"]["p95_ratio_to_survey_floor"]
    return {"rtk_hover_p95_at_most_0_7_survey_floor": {
        "met": ratio <= 0.7, "ratio": ratio, "judged_on": "smoother_rtk_intrinsics",
        "ratio_rtk_intrinsics_as_given": block["smoother_rtk"]["p95_ratio_to_survey_floor"],
        "ratio_without_rtk": block["smoother"]["p95_ratio_to_survey_floor"],
        "ratio_without_rtk_intrinsics_refined": block["smoother_intrinsics"]["p95_ratio_to_survey_floor"],
        "lowest_possible_ratio": best,
        "lowest_possible_ratio_antenna_known": block["rtk_floor_known_arm_cm"]["p95_ratio_to_survey_floor"],
        "note": "lowest_possible_ratio is the RTK floor: a perfect camera with this survey and these RTK fixes "
                "(lever arm within its 1 cm prior). RTK positions hold the camera's centre, not its attitude: the "
                "survey's common offset still moves the target by a turn of the whole flight about the camera, "
                "which the fixes cannot see and only the markers' heights and spread about the camera tell, so "
                "in a hover no estimator with these inputs reaches 0.7x the survey floor. With camera.yaml's "
                "intrinsics taken as they are, their error's scale fights the RTK height (ratio_rtk_intrinsics_as_"
                "given): refine them (--refine-intrinsics) with RTK"}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--altitudes", nargs="+", type=float, default=[13, 18, 27])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--draws", type=int, default=5)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "rtk.json")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    records = []
    for altitude in args.altitudes:
        for seed in args.seeds:
            records += run_flight(altitude, seed, args.draws)
    block = pooled(records)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {
        "description": "the smoother on hover flights without and with the drone's RTK positions, against the "
                       "survey floor (scripts/bench_rtk.py)",
        "git_commit": commit, "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "wall_s": round(time.perf_counter() - started, 1),
        "settings": {"altitudes_m": args.altitudes, "seeds": args.seeds, "draws": args.draws, "frames": FRAMES,
                     "width_px": WIDTH_PX, "rtk_sigma_m": RTK_SIGMA_M, "nominal_lever_arm_m": NOMINAL_ARM_M.tolist(),
                     "lever_arm_sigma_m": ARM_SIGMA_M, "offset_prior": OFFSET_PRIOR.as_dict(),
                     "true_offset": "uniform within +-0.1 s per flight", "survey_sigma_m": 0.05},
        "pooled": block,
        "targets": judged(block),
        "per_draw_p95_cm": [{"case": r["case"], "draw": r["draw"], "smoother": _p95_cm(r, "smoother"),
                             **{name: _p95_cm(r, name) for name in METHODS[1:]},
                             "survey_floor": 100 * float(np.percentile(r["survey_floor_m"], 95)),
                             "rtk_floor": 100 * float(np.percentile(r["rtk_floor_m"], 95)),
                             "camera_error_cm": {k: [round(100 * v, 2) for v in r["methods"][k]["camera_error_m"]]
                                                 for k in r["methods"]},
                             "clock_offset_s": r["clock_offset"]["offset_s"], "true_offset_s": r["truth"]["offset_s"]}
                            for r in records],
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["targets"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
