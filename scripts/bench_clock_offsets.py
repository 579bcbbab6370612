"""Clock offsets and lever arms of GNSS logs, estimated (issue 18, part 4): results/clock_offsets.json.

    .venv/bin/python scripts/bench_clock_offsets.py [--seeds 1,2,3] [--out results/clock_offsets.json]

Small hovering flights (300 frames at 25 fps, 640x360, 12 m up, a roller making its
passes) rendered once per seed and read once (pass 1); then, per rover rate (1, 5, 10 Hz)
and clock offset (-0.5, -0.1, 0.2, 0.5 s), the seed's rover log written again with that
offset (skygraph.paving.simulate.rover_log, an RTK fix of 2 cm) and the run solved by
skygraph.paving.offsets.solve_with_offsets from the default prior (0 +- 1 s): the
recovered offset's error, its sigma and whether the truth lies within 1 and 2 sigma.
Then the lever arm: the rover's antenna 0.3 m off the marker (across the road, in the
marker's frame), at a known clock, solved with the antenna in site.yaml and without it:
the mean horizontal error of the roller's marker centre against the truth (its bias).
Targets (the issue's): every offset within 5 ms, 1-sigma coverage near 68 %; the lever
arm's bias gone with the model and ~0.3 m without it.

Also measured: what a gtsam.CustomFactor call costs in Values the size of a 300-frame
flight's and of a 3000-frame chunk's (the alternative to the profile, a Python factor per
fix: skygraph.estimation.clock_offset says why it was not chosen). Takes ~15 minutes on
two busy cores. The four offsets of one seed and rate share that seed's RTK noise, so
their errors are alike: the coverage counts 36 runs but about 9 independent draws.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OFFSETS_S = (-0.5, -0.1, 0.2, 0.5)
RATES_HZ = (1.0, 5.0, 10.0)
LEVER_ARM_M = (0.0, 0.3, 0.0)
FLIGHT = dict(frames=300, width_px=640, altitude_m=12.0)


def simulate(out: Path, seed: int) -> None:
    subprocess.run([str(ROOT / ".venv/bin/skygraph"), "simulate", "paving", "--out", str(out), "--seed", str(seed),
                    "--frames", str(FLIGHT["frames"]), "--width", str(FLIGHT["width_px"]), "--altitude",
                    str(FLIGHT["altitude_m"])], check=True, stdout=subprocess.DEVNULL)


def pass1(flight: Path):
    from skygraph.config import load_camera, load_site
    from skygraph.datasets.video import iter_frames, probe_video
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.paving.track import TrackOptions, track_frames

    camera, site = load_camera(flight / "camera.yaml"), load_site(flight / "site.yaml")
    detector = MarkerDetector(DetectorConfig(site.dictionary, {}, "auto", flight))
    run = track_frames(iter_frames(flight / "video.mp4"), detector, camera, site, TrackOptions(),
                       probe_video(flight / "video.mp4").fps, progress=False)
    return run, camera, site


def rover_file(folder: Path, seed: int, rate_hz: float, offset_s: float, lever_arm_m) -> Path:
    from skygraph.datasets.gps_writers import write_gps_csv
    from skygraph.datasets.paving import simulate_paving
    from skygraph.paving.simulate import GpsLogConfig, paving_config, rover_log

    flight = simulate_paving(paving_config(seed=seed, **FLIGHT))
    config = GpsLogConfig(format="csv", rate_hz=rate_hz, offset_s=offset_s, lever_arm_m=lever_arm_m)
    rng = np.random.default_rng([seed, 0x6E55, 0])  # as skygraph simulate draws target 0's
    log = rover_log(flight.targets[0], float(flight.t_s[-1]), flight.config.origin_lla, config, rng)
    path = folder / f"rover_{seed}_{rate_hz:g}_{offset_s:g}_{lever_arm_m[1]:g}.csv"
    write_gps_csv(path, log.track)
    return path


def solve(run, camera, site, site_path: Path, path: Path, prior, antenna):
    from skygraph.paving.aids import load_target_log, log_offset_ns
    from skygraph.paving.offsets import ClockedLog, solve_with_offsets
    from skygraph.paving.simulate import VIDEO_START_UTC
    from skygraph.paving.aids import epoch_ns
    from skygraph.paving.track import TrackOptions

    log = load_target_log("roller1", path, site, site_path)
    clocked = ClockedLog(log, log_offset_ns(log, epoch_ns(VIDEO_START_UTC)), prior, antenna)
    started = time.perf_counter()
    solved = solve_with_offsets(run, camera, site, TrackOptions(method="smoother"), [clocked])
    return solved, time.perf_counter() - started


def truth_xy(flight: Path) -> dict[int, np.ndarray]:
    from skygraph.outputs import read_target_csv

    table = read_target_csv(flight / "truth" / "roller1.csv")
    return {int(f): np.array([x, y]) for f, x, y in zip(table["frame"], table["x"], table["y"])}


def target_bias(solution, truth) -> dict:
    errors = np.array([f.targets[0].site_t_target[:2] - truth[f.frame] for f in solution.frames
                       if f.targets[0] is not None])
    mean = errors.mean(axis=0)
    return {"mean_error_m": [round(float(v), 4) for v in mean], "bias_m": round(float(np.hypot(*mean)), 4),
            "rms_m": round(float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1)))), 4), "frames": len(errors)}


def custom_factor_cost_us(variables: int) -> float:
    """Microseconds per gtsam.CustomFactor error call in a Values of `variables` Pose3s
    that GTSAM made (retract), as inside an optimiser."""
    import gtsam

    values = gtsam.Values()
    delta = gtsam.VectorValues()
    for i in range(variables):
        values.insert(i, gtsam.Pose3())
        delta.insert(i, np.zeros(6))
    values = values.retract(delta)

    def error(this, v, jacobians):
        return v.atPose3(this.keys()[0]).translation()

    graph = gtsam.NonlinearFactorGraph()
    for i in range(200):
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [i], error))
    started = time.perf_counter()
    graph.error(values)
    return (time.perf_counter() - started) / 200 * 1e6


def main(argv=None) -> int:
    from skygraph.config import load_site
    from skygraph.estimation.clock_offset import OffsetPrior

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="1,2,3")
    parser.add_argument("--rates", default=",".join(f"{r:g}" for r in RATES_HZ),
                        help="rover fixes per second, comma-separated (default 1,5,10)")
    parser.add_argument("--frames", type=int, default=FLIGHT["frames"],
                        help="frames per flight at 25 fps (default 300: 12 s; a 1 Hz rover needs longer)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "clock_offsets.json")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    rates = [float(r) for r in args.rates.split(",")]
    FLIGHT["frames"] = args.frames
    started = time.perf_counter()
    offsets, levers = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for seed in seeds:
            flight = tmp / f"flight_{seed}"
            simulate(flight, seed)
            run, camera, site = pass1(flight)
            truth = truth_xy(flight)
            for rate in rates:
                for offset in OFFSETS_S:
                    path = rover_file(tmp, seed, rate, offset, (0.0, 0.0, 0.0))
                    solved, seconds = solve(run, camera, site, flight / "site.yaml", path, OffsetPrior(), (0, 0, 0))
                    e = solved.estimates["roller1"]
                    error = e.offset_s - offset
                    row = {"seed": seed, "rate_hz": rate, "offset_s": offset, "estimate_s": round(e.offset_s, 6),
                           "error_ms": round(1e3 * error, 3), "sigma_ms": round(1e3 * e.sigma_s, 3),
                           "within_1_sigma": bool(abs(error) <= e.sigma_s),
                           "within_2_sigma": bool(abs(error) <= 2 * e.sigma_s), "estimated": e.estimated,
                           "solves": e.solves, "seconds": round(seconds, 1), "note": e.note}
                    offsets.append(row)
                    print(json.dumps(row), flush=True)
            antenna_site = load_site(flight / "site.yaml")
            for modelled in (True, False):
                path = rover_file(tmp, seed, 5.0, 0.0, LEVER_ARM_M)
                antenna = LEVER_ARM_M if modelled else (0.0, 0.0, 0.0)
                target = dataclasses.replace(antenna_site.targets[0], gps_antenna_m=antenna)
                lever_site = dataclasses.replace(antenna_site, targets=(target,))
                solved, seconds = solve(run, camera, lever_site, flight / "site.yaml", path, OffsetPrior(0.0, 0.0),
                                        antenna)
                row = {"seed": seed, "lever_arm_m": list(LEVER_ARM_M), "modelled": modelled,
                       **target_bias(solved.solution, truth), "seconds": round(seconds, 1)}
                levers.append(row)
                print(json.dumps(row), flush=True)
            plain, _ = solve(run, camera, site, flight / "site.yaml", rover_file(tmp, seed, 5.0, 0.0, (0, 0, 0)),
                             OffsetPrior(0.0, 0.0), (0, 0, 0))
            levers.append({"seed": seed, "lever_arm_m": [0, 0, 0], "modelled": True,
                           **target_bias(plain.solution, truth), "note": "no lever arm: the flight's own bias"})

    def summary(rows):
        errors = np.array([r["error_ms"] for r in rows])
        return {"runs": len(rows), "max_abs_error_ms": round(float(np.max(np.abs(errors))), 3),
                "rms_error_ms": round(float(np.sqrt(np.mean(errors ** 2))), 3),
                "median_sigma_ms": round(float(np.median([r["sigma_ms"] for r in rows])), 3),
                "coverage_1_sigma": round(float(np.mean([r["within_1_sigma"] for r in rows])), 3),
                "coverage_2_sigma": round(float(np.mean([r["within_2_sigma"] for r in rows])), 3)}

    by_rate = {f"{rate:g}_hz": summary([r for r in offsets if r["rate_hz"] == rate]) for rate in rates}
    lever_summary = {
        "with_model_bias_m_max": max(r["bias_m"] for r in levers if r["modelled"] and r["lever_arm_m"][1]),
        "without_model_bias_m_min": min(r["bias_m"] for r in levers if not r["modelled"]),
        "without_model_bias_m_max": max(r["bias_m"] for r in levers if not r["modelled"]),
        "no_lever_arm_bias_m_max": max(r["bias_m"] for r in levers if not r["lever_arm_m"][1]),
    }
    overall = summary(offsets)
    record = {
        "what": "clock offsets of a rover log recovered by skygraph.paving.offsets (profile of the smoother's cost, "
                "prior 0 +- 1 s) and a 0.3 m lever arm with and without the model",
        "flight": {**FLIGHT, "fps": 25, "mode": "hover", "target": "roller", "rtk_sigma_m": 0.02, "seeds": seeds},
        "targets": {"offset_error_ms": 5.0, "coverage_1_sigma": 0.683,
                    "met": {"offset_within_5_ms": overall["max_abs_error_ms"] <= 5.0,
                            "coverage_1_sigma_0.55_to_0.8": 0.55 <= overall["coverage_1_sigma"] <= 0.8,
                            "lever_arm_bias_below_2_cm": lever_summary["with_model_bias_m_max"] < 0.02}},
        "offsets": {"overall": overall, "by_rate": by_rate, "runs": offsets},
        "lever_arm": {"summary": lever_summary, "runs": levers},
        "custom_factor_call_us": {"300_frames_5000_variables": round(custom_factor_cost_us(5000), 1),
                                  "3000_frames_50000_variables": round(custom_factor_cost_us(50000), 1)},
        "commit": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                 text=True).stdout.strip(),
        "machine": platform.platform(), "wall_s": round(time.perf_counter() - started, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps({k: record[k] for k in ("targets", "custom_factor_call_us")}, indent=1))
    print(json.dumps({"overall": overall, "by_rate": by_rate, "lever_arm": lever_summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
