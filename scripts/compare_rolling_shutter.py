"""Rolling shutter: the same flights rendered with and without a readout, tracked with
the smoother that models it, the smoother that does not, and pnp, over many survey draws.

    .venv/bin/python scripts/compare_rolling_shutter.py                       # 4K, as issue 18 asks
    .venv/bin/python scripts/compare_rolling_shutter.py --width 1920 --frames 150 --draws 4   # quicker

Each case (hover or follow at a height) is rendered twice by `skygraph simulate
paving` with the same seed: once with a global shutter, once with `--readout`
(every row at its own time). Pass 1 (`skygraph track`'s detector and ground
homographies) runs once per video; then for each of --draws surveys drawn anew
around the true markers (the survey error enters site.yaml only) every method
solves the same detections through skygraph.paving.solve.solve, as `skygraph
track` does:

    smoother_global    the global-shutter twin (the reference)
    smoother           the rolling-shutter video, camera.yaml's readout modelled
    smoother_unaware   the rolling-shutter video, readout taken as 0
    pnp / pnp_unaware  the per-frame method with and without the target's row time

and, once per case without a survey draw, `--refine-readout` with the readout
unknown (prior 0 +- 20 ms). Writes --out (results/compare_rolling_shutter.json):
per mode and method the pooled horizontal error percentiles and the 1/2-sigma
containment per axis; the p95 ratios to the global-shutter twin; the readouts
recovered; and `targets`, issue 18's rolling-shutter targets with the numbers
they were judged on. Flights are kept under --scratch (reused when present).
"""

from __future__ import annotations

import argparse
import json
import pickle
import subprocess
import sys
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skygraph.config import load_camera, load_site  # noqa: E402
from skygraph.estimation.metrics import calibration  # noqa: E402
from skygraph.frontend.pnp import estimate_frame  # noqa: E402
from skygraph.estimation.types import SmootherAids  # noqa: E402
from skygraph.outputs import read_target_csv  # noqa: E402
from skygraph.paving.solve import SolveOptions, solve  # noqa: E402
from skygraph.paving.track import TrackOptions, track_frames  # noqa: E402
from scripts.survey_draws import drawn_site, evaluate  # noqa: E402  (the same survey draws and errors)

SCRATCH = ROOT / "results" / "_scratch" / "compare_rolling_shutter"
CASES = ("hover_13m", "follow_13m", "hover_20m", "follow_20m", "hover_27m", "follow_27m")
READOUT_S = 0.03


def render(case: str, shutter: str, args) -> Path:
    """The case's flight with a global or a rolling shutter (rendered once, then reused)."""
    mode, height = case.split("_")
    out = args.scratch / f"{case}_w{args.width}_f{args.frames}_s{args.seed}" / shutter
    manifest = out / "manifest.json"
    if manifest.exists() and json.loads(manifest.read_text()).get("state") == "complete":
        return out
    if out.exists():  # a render stopped part way: rendered again, in a folder of its own
        out.rename(out.with_name(f"{out.name}.stopped-{time.strftime('%Y%m%dT%H%M%S')}"))
    command = [sys.executable, "-m", "skygraph", "simulate", "paving", "--out", str(out), "--seed", str(args.seed),
               "--frames", str(args.frames), "--width", str(args.width), "--altitude", height.rstrip("m")]
    if mode == "follow":
        command.append("--follow")
    if shutter == "rolling":
        command += ["--readout", str(args.readout)]
    print(f"compare_rolling_shutter: rendering {case} {shutter}", file=sys.stderr, flush=True)
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return out


def pass1(flight: Path):
    """The flight's detections and homographies as `skygraph track` reads them, kept
    beside the video (keyed on the video file) for the next run."""
    video_path = flight / "video.mp4"
    stat = video_path.stat()
    key = f"{stat.st_size}:{stat.st_mtime_ns}"
    cached = flight / "pass1.pkl"
    if cached.exists():
        stored = pickle.loads(cached.read_bytes())
        if stored[0] == key:
            return stored[1]
    run = _read(flight)
    cached.write_bytes(pickle.dumps((key, run)))
    return run


def _read(flight: Path):
    from skygraph.datasets.video import iter_frames, probe_video
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.paving.aids import GroundPairing, PairingConfig, homography_config

    camera, site = load_camera(flight / "camera.yaml"), load_site(flight / "site.yaml")
    detector = MarkerDetector(DetectorConfig(site.dictionary, {}, "auto", flight), camera)
    video = probe_video(flight / "video.mp4")
    pairing = GroundPairing(site, camera, PairingConfig(homography_config("klt")))
    return track_frames(iter_frames(flight / "video.mp4"), detector, camera, site, TrackOptions(method="smoother"),
                        video.fps, video.frame_count, None, pairing)


def run_case(case: str, args, seed: int) -> dict:
    flights = {shutter: render(case, shutter, args) for shutter in ("global", "rolling")}
    runs = {shutter: pass1(path) for shutter, path in flights.items()}
    camera = {"global": load_camera(flights["global"] / "camera.yaml"),
              "rolling": load_camera(flights["rolling"] / "camera.yaml")}
    unaware = replace(camera["rolling"], readout_time_s=0.0)
    true_site = load_site(flights["global"] / "truth" / "site_true.yaml")
    truth = {}
    for shutter, path in flights.items():
        table = read_target_csv(path / "truth" / f"{true_site.targets[0].name}.csv")
        truth[shutter] = (table["frame"].astype(int), np.column_stack([table[c] for c in "xyz"]))
    methods = {  # name -> (shutter of the video, camera given, method)
        "smoother_global": ("global", camera["global"], "smoother"),
        "smoother": ("rolling", camera["rolling"], "smoother"),
        "smoother_unaware": ("rolling", unaware, "smoother"),
        "pnp_global": ("global", camera["global"], "pnp"),
        "pnp": ("rolling", camera["rolling"], "pnp"),
        "pnp_unaware": ("rolling", unaware, "pnp"),
    }
    rng = np.random.default_rng(seed)
    draws = []
    for draw in range(args.draws):
        site = drawn_site(true_site, rng)
        record = {}
        for name, (shutter, cam, method) in methods.items():
            run = runs[shutter]
            estimates = tuple(estimate_frame(d, cam, site, TrackOptions().pnp) for d in run.detections)
            started = time.process_time()
            solution = solve(method, run.detections, estimates, cam, site, SolveOptions(),
                             SmootherAids(homographies=run.homographies))
            found = evaluate(solution, truth[shutter])
            record[name] = {"errors": found["errors"].tolist(), "std": found["std"].tolist(),
                            "cpu_s": time.process_time() - started}
        draws.append(record)
        print(f"compare_rolling_shutter: {case} draw {draw}: " + ", ".join(
            f"{n} p95 {_p95_cm(r['errors']):.2f}" for n, r in record.items()), file=sys.stderr, flush=True)
    return {"case": case, "frames": args.frames, "draws": draws,
            "refined_readout": refined_readout(flights["rolling"], runs["rolling"], unaware, args.readout)}


def refined_readout(flight: Path, run, unaware, true_s: float) -> dict:
    """`--refine-readout` from a readout unknown (prior 0 +- 20 ms), the survey as the
    flight's site.yaml gives it."""
    site = load_site(flight / "site.yaml")
    estimates = tuple(estimate_frame(d, unaware, site, TrackOptions().pnp) for d in run.detections)
    started = time.process_time()
    refined = solve("smoother", run.detections, estimates, unaware, site, SolveOptions(refine_readout=True),
                    SmootherAids(homographies=run.homographies))
    return {**refined.details.get("rolling_shutter", {}), "true_s": true_s, "cpu_s": time.process_time() - started}


def _p95_cm(errors_m) -> float:
    e = np.array(errors_m).reshape(-1, 3)
    return 100 * float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 95)) if len(e) else float("nan")


def pooled(records: list[dict]) -> dict:
    out = {}
    for mode in ("hover", "follow", "all"):
        mine = [r for r in records if mode == "all" or r["case"].startswith(mode)]
        if not mine:
            continue
        block = {"cases": [r["case"] for r in mine], "realisations": sum(len(r["draws"]) for r in mine)}
        for name in mine[0]["draws"][0]:
            e = np.concatenate([np.array(d[name]["errors"]).reshape(-1, 3) for r in mine for d in r["draws"]])
            s = np.concatenate([np.array(d[name]["std"]).reshape(-1, 3) for r in mine for d in r["draws"]])
            h = np.hypot(e[:, 0], e[:, 1])
            entry = {"frames": int(len(h)),
                     "horizontal_cm": {p: 100 * float(np.percentile(h, q)) for p, q in (("p50", 50), ("p95", 95))}}
            if len(s) and np.isfinite(s).all():
                c = calibration(e, s)
                entry["calibration"] = {"axis_1sigma": c.axis_within_1sigma, "axis_2sigma": c.axis_within_2sigma}
            block[name] = entry
        glob = block["smoother_global"]["horizontal_cm"]["p95"]
        block["p95_ratio_to_global_shutter"] = {n: block[n]["horizontal_cm"]["p95"] / glob
                                                for n in ("smoother", "smoother_unaware")}
        block["pnp_p95_ratio_to_global_shutter"] = {n: block[n]["horizontal_cm"]["p95"]
                                                    / block["pnp_global"]["horizontal_cm"]["p95"]
                                                    for n in ("pnp", "pnp_unaware")}
        out[mode] = block
    return out


def targets(pooled_: dict, records: list[dict]) -> dict:
    def judged(met: bool, **numbers) -> dict:
        return {"met": bool(met), **numbers}

    out = {}
    for mode in ("hover", "follow"):
        if mode not in pooled_:
            continue
        ratio = pooled_[mode]["p95_ratio_to_global_shutter"]["smoother"]
        out[f"{mode}_p95_within_1.1x_of_global_shutter"] = judged(ratio <= 1.1, ratio=ratio)
    calib = pooled_["all"]["smoother"].get("calibration", {})
    one, two = calib.get("axis_1sigma"), calib.get("axis_2sigma")
    out["sigma_1_in_60_76pct"] = judged(one is not None and 0.60 <= one <= 0.76, axis_1sigma=one)
    out["sigma_2_ge_90pct"] = judged(two is not None and two >= 0.90, axis_2sigma=two)
    follows = [r for r in records if r["case"].startswith("follow") and r["frames"] >= 300]
    recovered = [abs(r["refined_readout"]["readout_time_s"] - r["refined_readout"]["true_s"])
                 / r["refined_readout"]["true_s"] for r in follows if "readout_time_s" in r["refined_readout"]]
    out["refine_readout_within_10pct_on_300_frame_follow"] = judged(
        bool(recovered) and max(recovered) <= 0.10, relative_errors=recovered,
        note=None if follows else "no follow flight of 300 frames or more in this run")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES))
    parser.add_argument("--width", type=int, default=3840)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--readout", type=float, default=READOUT_S)
    parser.add_argument("--draws", type=int, default=6)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--scratch", type=Path, default=SCRATCH)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "compare_rolling_shutter.json")
    parser.add_argument("--refine-again", action="store_true",
                        help="solve --refine-readout again on the kept cases (the survey draws are kept)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    records = []
    for k, case in enumerate(args.cases):
        kept = args.scratch / f"{case}_w{args.width}_f{args.frames}_s{args.seed}" / f"records_d{args.draws}.json"
        if kept.exists():
            record = json.loads(kept.read_text())
            if args.refine_again:
                flight = render(case, "rolling", args)
                unaware = replace(load_camera(flight / "camera.yaml"), readout_time_s=0.0)
                record["refined_readout"] = refined_readout(flight, pass1(flight), unaware, args.readout)
                kept.write_text(json.dumps(record))
            records.append(record)
            continue
        record = run_case(case, args, args.seed + 1000 * k)
        kept.write_text(json.dumps(record))
        records.append(record)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {
        "description": "rolling shutter: twins with and without a readout, every method, many survey draws "
                       "(scripts/compare_rolling_shutter.py)",
        "git_commit": commit, "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "wall_s": round(time.perf_counter() - started, 1),
        "settings": {"cases": args.cases, "width_px": args.width, "frames": args.frames, "readout_s": args.readout,
                     "draws": args.draws, "seed": args.seed},
        "pooled": (pooled_ := pooled(records)),
        "refined_readout": [{"case": r["case"], **r["refined_readout"]} for r in records],
        "targets": targets(pooled_, records),
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["targets"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
