"""Fisheye lenses (issue 18, part 6): calibration on rendered fisheye boards, and a
fisheye paving flight against its pinhole twin.

    nice .venv/bin/python scripts/compare_fisheye.py             # results/compare_fisheye.json

1. Calibration: `chessboard_views` (skygraph.datasets.boards) renders --views views
   of a 9x6 chessboard (25 mm squares) exactly through the simulator's fisheye
   (`skygraph simulate --lens fisheye`'s camera at --width), and `skygraph calibrate
   --model fisheye` fits them; the recovered fx, fy, cx, cy are compared with the
   camera that drew them (relative errors, %; the target: within 0.5 %).
2. Tracking: for each mode (hover, follow) `skygraph simulate paving` renders the
   same flight twice, same seed and site (survey 1 cm, --pass-length fixed so the
   roller's passes are the same), once through the scenario's pinhole camera and
   once with --lens fisheye; `skygraph track` (smoother) and `skygraph evaluate`
   give the roller's horizontal error p50 / p95; the ratio fisheye / pinhole
   (target: p95 within 1.2x).

Flights are kept under --scratch and reused when their manifest says complete.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skygraph.config import load_camera  # noqa: E402
from skygraph.datasets.boards import chessboard_views  # noqa: E402
from skygraph.datasets.scene import fisheye_4k_camera  # noqa: E402

SKYGRAPH = [sys.executable, "-m", "skygraph"]
SCRATCH = ROOT / "results" / "_scratch" / "compare_fisheye"
MODES = ("hover", "follow")
LENSES = ("pinhole", "fisheye")


def run(argv: list[str]) -> str:
    done = subprocess.run(argv, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"{' '.join(argv)} failed:\n{done.stderr[-2000:]}")
    return done.stdout


def calibration_case(args) -> dict:
    camera = fisheye_4k_camera().scaled(args.width / 3840)
    folder = args.scratch / f"boards_{args.width}"
    folder.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    for i, image in enumerate(chessboard_views(camera, 9, 6, 0.025, args.views, np.random.default_rng(args.seed))):
        cv2.imwrite(str(folder / f"view_{i:02d}.png"), image)
    render_s = time.perf_counter() - started
    out = folder / "camera.yaml"
    run([*SKYGRAPH, "calibrate", "--images", str(folder / "view_*.png"), "--chessboard", "9x6", "--square", "0.025",
         "--model", "fisheye", "--out", str(out)])
    fitted = load_camera(out)
    truth = {"fx": camera.camera_matrix[0, 0], "fy": camera.camera_matrix[1, 1],
             "cx": camera.camera_matrix[0, 2], "cy": camera.camera_matrix[1, 2]}
    got = {"fx": fitted.fx, "fy": fitted.fy, "cx": fitted.cx, "cy": fitted.cy}
    return {
        "image_size": [camera.width_px, camera.height_px], "views": args.views, "render_s": round(render_s, 1),
        "board": "chessboard 9x6 inner corners, 25 mm squares, tilted up to 40 deg, lens blur 0.6 px, noise 1 DN",
        "distortion_model": fitted.distortion_model, "rms_px": fitted.rms_px,
        "truth": {k: float(v) for k, v in truth.items()}, "fitted": got,
        "error_percent": {k: float(100 * (got[k] - truth[k]) / truth[k]) for k in truth},
        "k_truth": camera.dist_coeffs.tolist(), "k_fitted": fitted.dist_coeffs.tolist(),
    }


def flight(mode: str, lens: str, args) -> Path:
    out = args.scratch / f"{mode}_{lens}_{args.width}_{args.frames}"
    manifest = out / "manifest.json"
    if not (manifest.exists() and json.loads(manifest.read_text()).get("state") == "complete"):
        argv = [*SKYGRAPH, "simulate", "paving", "--out", str(out), "--seed", str(args.seed), "--width", str(args.width),
                "--frames", str(args.frames), "--survey-sigma", "0.01", "--lens", lens]
        argv += ["--follow"] if mode == "follow" else ["--pass-length", str(args.pass_length)]
        run(argv)
    return out


def tracking_case(mode: str, args) -> dict:
    result = {}
    for lens in LENSES:
        folder = flight(mode, lens, args)
        run_dir = folder / "run_smoother"
        started = time.perf_counter()
        run([*SKYGRAPH, "track", str(folder / "video.mp4"), "--camera", str(folder / "camera.yaml"),
             "--site", str(folder / "site.yaml"), "--out", str(run_dir)])
        track_s = time.perf_counter() - started
        run([*SKYGRAPH, "evaluate", "--estimate", str(run_dir), "--truth", str(folder / "truth")])
        metrics = json.loads((run_dir / "metrics.json").read_text())
        roller = metrics["targets"]["roller1"]
        result[lens] = {
            "p50_cm": 100 * roller["horizontal"]["p50"], "p95_cm": 100 * roller["horizontal"]["p95"],
            "rms_cm": 100 * roller["horizontal"]["rms"], "coverage": roller["coverage"],
            "frames_estimated": roller["n_estimated"], "camera_p95_cm": 100 * metrics["camera"]["position_3d"]["p95"],
            "track_s": round(track_s, 1),
        }
    result["ratio_p50"] = result["fisheye"]["p50_cm"] / result["pinhole"]["p50_cm"]
    result["ratio_p95"] = result["fisheye"]["p95_cm"] / result["pinhole"]["p95_cm"]
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=1920, help="image width of boards and flights (default 1920)")
    parser.add_argument("--frames", type=int, default=200, help="frames per flight (default 200)")
    parser.add_argument("--views", type=int, default=20, help="calibration views (default 20)")
    parser.add_argument("--pass-length", type=float, default=18.0, help="hover: the roller's pass, metres (default 18)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scratch", type=Path, default=SCRATCH)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "compare_fisheye.json")
    args = parser.parse_args()
    started = time.perf_counter()
    calibration = calibration_case(args)
    print("calibration error %:", {k: round(v, 4) for k, v in calibration["error_percent"].items()}, flush=True)
    tracking = {}
    for mode in MODES:
        tracking[mode] = tracking_case(mode, args)
        case = tracking[mode]
        print(f"{mode}: pinhole p50/p95 {case['pinhole']['p50_cm']:.2f}/{case['pinhole']['p95_cm']:.2f} cm, fisheye "
              f"{case['fisheye']['p50_cm']:.2f}/{case['fisheye']['p95_cm']:.2f} cm, ratio p95 {case['ratio_p95']:.3f}",
              flush=True)
    worst_calibration = max(abs(v) for v in calibration["error_percent"].values())
    worst_ratio = max(tracking[m]["ratio_p95"] for m in MODES)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    report = {
        "git_commit": commit,
        "written": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "scripts/compare_fisheye.py " + " ".join(sys.argv[1:]),
        "lens": {"model": "equidistant (OpenCV fisheye)", "hfov_deg": 100.0,
                 "camera_matrix_4k": fisheye_4k_camera().camera_matrix.tolist(),
                 "dist_coeffs": fisheye_4k_camera().dist_coeffs.tolist()},
        "flights": {"width_px": args.width, "frames": args.frames, "seed": args.seed, "survey_sigma_m": 0.01,
                    "altitude_m": 20, "hover_pass_length_m": args.pass_length, "method": "smoother"},
        "calibration": calibration,
        "tracking": tracking,
        "targets": {
            "calibration_within_0.5_percent": {"worst_abs_error_percent": worst_calibration,
                                               "met": bool(worst_calibration <= 0.5)},
            "fisheye_p95_within_1.2x_of_pinhole": {"worst_ratio_p95": worst_ratio, "met": bool(worst_ratio <= 1.2)},
        },
        "wall_s": round(time.perf_counter() - started, 1),
    }
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out} ({report['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
