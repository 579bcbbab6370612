"""Per-frame latency of the online smoother (estimation/online.py) on a long
synthetic observation stream.

    .venv/bin/python scripts/bench_online.py [--frames 15000] [--lag 0.1] [--out results/bench_online.json]
    .venv/bin/python scripts/bench_online.py --quick      # a few hundred frames, for tests

The stream: a drone hovering at 20 m over 8 surveyed feature markers (5 cm
survey errors), drifting and tilting slowly, while a roller drives passes
back and forth across the view (hidden for 1 s every 30 s, as a paver
passing over it would hide it); corners projected with OpenCV's
cv2.projectPoints, 0.3 px noise; every 20 s, for 3 s, only two feature
markers are detected and ground homographies carry the camera, chained to a
keyframe as skygraph.paving.aids.GroundPairing chains them (the frame before the
stretch, a new one every 10 frames, the frame after closing it; 30 pairs of
0.5 px on the z = 0 ground each). Its statistics do not change over time, so
the first and last tenth of the run see the same load: a later tenth slower
than the first is the solver growing, not the scene.

Runs:
1. The fixed-lag solver (the default) over the whole stream: latency per frame
   (detections in, estimates with their covariance out) p50/p95/max, mean of
   the first and last tenth and their ratio, wall and CPU seconds, accuracy.
2. The same for a few lags on the first `--lag-frames` frames (cost against lag;
   the estimates are the same at every lag).
3. Full-history iSAM2 (lag None, relinearising) on the first `--isam2-frames`
   frames: the growth the fixed lag avoids.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tqdm import tqdm  # noqa: E402

from skygraph.estimation.online import DEFAULT_LAG_S, OnlineSmoother  # noqa: E402
from skygraph.estimation.types import SmootherOptions  # noqa: E402
from skygraph.frontend.types import FeatureMarker, FrameDetections, HomographyObservation, MarkerDetection, Site, Target  # noqa: E402
from skygraph.frontend.undistort import undistort_px  # noqa: E402
from tests.test_smoother import CAMERA, DOWN, _pose, _rot, project  # noqa: E402

FPS = 30.0
PIXEL_SIGMA_PX = 0.3
SURVEY_SIGMA_M = 0.05
TARGET_ID = 100
PASS_PERIOD_S = 40.0
HIDDEN_EVERY_S, HIDDEN_FOR_S = 30.0, 1.0
BLIND_EVERY_S, BLIND_FOR_S = 20.0, 3.0
BLIND_KEPT_IDS = (10, 11)
"""Feature markers still detected in a blind stretch (fewer than PnP's four)."""
KEYFRAME_INTERVAL_FRAMES = 10
GROUND_PAIRS, GROUND_SIGMA_PX = 30, 0.5
TARGETS_P95_M = 40e-3  # the latency target: p95 per frame
GROWTH_LIMIT = 1.5  # the latency target: last tenth against the first


def _ground_observation(rng, site_T_a, site_T_b, a: int, b: int) -> HomographyObservation:
    """Ground points (z = 0) at random pixels of frame a that frame b sees too, with
    GROUND_SIGMA_PX noise, as skygraph.frontend.homography reports them."""
    K, n = CAMERA.camera_matrix, GROUND_PAIRS
    pixels = np.c_[rng.uniform(0, CAMERA.width_px - 1, 4 * n), rng.uniform(0, CAMERA.height_px - 1, 4 * n)]
    rays = site_T_a[:3, :3] @ np.linalg.solve(K, np.c_[undistort_px(CAMERA, pixels), np.ones(len(pixels))].T)
    ground = site_T_a[:3, 3] + (-site_T_a[2, 3] / rays[2])[:, None] * rays.T
    b_T_site = np.linalg.inv(site_T_b)
    rvec, _ = cv2.Rodrigues(b_T_site[:3, :3])
    in_b, _ = cv2.projectPoints(ground, rvec, b_T_site[:3, 3], K, CAMERA.dist_coeffs)
    in_b = in_b.reshape(-1, 2)
    inside = np.all((in_b >= 0) & (in_b <= [CAMERA.width_px - 1, CAMERA.height_px - 1]), axis=1)
    pa = pixels[inside][:n] + rng.normal(0, GROUND_SIGMA_PX, (n, 2))
    pb = in_b[inside][:n] + rng.normal(0, GROUND_SIGMA_PX, (n, 2))
    H, _ = cv2.findHomography(undistort_px(CAMERA, pa), undistort_px(CAMERA, pb), 0)
    return HomographyObservation(a, b, H / H[2, 2], pa, pb, 1.0, n, n)


def make_stream(n_frames: int, seed: int = 5):
    """(frames, site, truth, homographies): truth holds per-frame site_T_cam and
    site_t_target, and the true marker poses; homographies maps a frame to those
    ending at it."""
    rng = np.random.default_rng(seed)
    grid = [(x, y) for y in (-3.0, 3.0) for x in (-6.0, 0.0, 6.0)] + [(-3.0, 0.0), (3.0, 0.0)]
    true_markers, features = {}, []
    for i, (x, y) in enumerate(grid):
        t = np.array([x, y, rng.normal(0, 0.05)])
        true_markers[10 + i] = _pose(_rot("z", rng.uniform(-np.pi, np.pi)), t)
        features.append(FeatureMarker(10 + i, t + rng.normal(0, SURVEY_SIGMA_M, 3), sigma_m=SURVEY_SIGMA_M))
    target = Target("roller1", TARGET_ID, marker_height_m=1.1, marker_size_m=0.5, kind="roller")
    site = Site("DICT_6X6_250", 0.5, tuple(features), (target,))
    frames, cams, path, blind_flags = [], {}, {}, []
    for i in range(n_frames):
        t = i / FPS
        centre = np.array([0.8 * np.sin(0.05 * t) + 0.1 * np.sin(0.7 * t), 0.4 * np.cos(0.04 * t), 20.0 + 0.3 * np.sin(0.1 * t)])
        R = _rot("z", 0.08 * np.sin(0.03 * t)) @ DOWN @ _rot("x", 0.03 * np.sin(0.5 * t)) @ _rot("y", 0.02 * np.cos(0.4 * t))
        site_T_cam = _pose(R, centre)
        # Passes along x, forward then in reverse as rollers drive, slowing smoothly
        # into each reversal (top speed 0.63 m/s).
        along = 4.0 * np.sin(2 * np.pi * t / PASS_PERIOD_S)
        site_t_target = np.array([along, 1.0 + 0.2 * np.sin(0.3 * t), 1.1])
        target_pose = _pose(_rot("z", 0.03 * np.sin(0.3 * t)), site_t_target)
        hidden = (t % HIDDEN_EVERY_S) > HIDDEN_EVERY_S - HIDDEN_FOR_S
        blind = (t % BLIND_EVERY_S) > BLIND_EVERY_S - BLIND_FOR_S
        blind_flags.append(blind)
        features = {m: T for m, T in true_markers.items() if not blind or m in BLIND_KEPT_IDS}
        markers = []
        for marker_id, pose in [*features.items(), *([] if hidden else [(TARGET_ID, target_pose)])]:
            corners = project(CAMERA, site_T_cam, pose, 0.5)
            if corners is not None:
                markers.append(MarkerDetection(marker_id, corners + rng.normal(0, PIXEL_SIGMA_PX, corners.shape)))
        frames.append(FrameDetections(i, int(round(t * 1e9)), tuple(markers)))
        cams[i], path[i] = site_T_cam, site_t_target
    homographies: dict[int, list[HomographyObservation]] = {}
    key = None
    for i in range(1, n_frames):
        if not (blind_flags[i] or blind_flags[i - 1]):
            key = None
            continue
        key = i - 1 if key is None else key
        homographies[i] = [_ground_observation(rng, cams[key], cams[i], key, i)]
        if not blind_flags[i]:
            key = None  # the stretch closed on a frame PnP fixes
        elif i - key >= KEYFRAME_INTERVAL_FRAMES:
            key = i
    return frames, site, {"site_T_cam": cams, "site_t_target": path, "markers": true_markers}, homographies


def _summary_ms(values_s: np.ndarray) -> dict:
    values = np.asarray(values_s) * 1e3
    tenth = max(1, len(values) // 10)
    first, last = float(np.mean(values[:tenth])), float(np.mean(values[-tenth:]))
    return {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95)), "max": float(np.max(values)),
            "first_tenth_mean": first, "last_tenth_mean": last, "last_over_first": last / first}


def run(frames, site, truth, homographies, lag_s) -> dict:
    """One pass of OnlineSmoother; per frame the wall time (the latency) and the
    process CPU time (less disturbed by other jobs on a shared machine)."""
    smoother = OnlineSmoother(site, CAMERA, SmootherOptions(pixel_sigma_px=PIXEL_SIGMA_PX,
                                                            ground_pixel_sigma_px=GROUND_SIGMA_PX), lag_s)
    cpu_s = []
    load_before = os.getloadavg()[0]
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for frame in tqdm(frames, desc=f"lag {lag_s}", unit="frame", file=sys.stderr, disable=None, leave=False):
        started = time.process_time()
        smoother.add(frame, homographies=homographies.get(frame.frame, ()))
        cpu_s.append(time.process_time() - started)
    result = smoother.result()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    # The latency is the smoother's own record (wall time of the add() calls that updated it).
    updated = {f for f, _ in result.frame_latency_s}
    cpu_updated = np.array([c for frame, c in zip(frames, cpu_s) if frame.frame in updated])
    latency = _summary_ms(np.array([s for _, s in result.frame_latency_s]))
    cam = np.array([np.linalg.norm(c.site_t_cam - truth["site_T_cam"][c.frame][:3, 3]) for c in result.cameras])
    states = [s for track in result.targets for s in track.states]
    target = np.array([np.linalg.norm(s.site_t_target[:2] - truth["site_t_target"][s.frame][:2]) for s in states if s.observed])
    bridged = np.array([np.linalg.norm(s.site_t_target[:2] - truth["site_t_target"][s.frame][:2]) for s in states if not s.observed])
    z = np.concatenate([(s.site_t_target - truth["site_t_target"][s.frame])[:2] / s.std_m[:2] for s in states[::10]])
    features = np.array([np.linalg.norm(f.site_t_marker - truth["markers"][f.marker_id][:3, 3]) for f in result.features])
    survey = np.array([np.linalg.norm(m.site_t_marker - truth["markers"][m.marker_id][:3, 3]) for m in site.feature_markers])
    return {
        "frames": len(frames), "lag_s": lag_s, "status": result.status, "reason": result.reason,
        "latency_ms": latency,
        "cpu_per_frame_ms": _summary_ms(cpu_updated),
        "homographies": result.ground_pairs // GROUND_PAIRS, "homographies_unused": result.homographies_unused,
        "ground_outlier_pairs": result.ground_outlier_pairs,
        "meets_targets": bool(latency["p95"] <= TARGETS_P95_M * 1e3 and latency["last_over_first"] <= GROWTH_LIMIT),
        "wall_s": wall, "cpu_s": cpu, "stage_s": dict(result.timings_s),
        # The machine is shared: a load above its 2 cores stretches wall times, not CPU times.
        "load_average_1min": {"before": load_before, "after": os.getloadavg()[0]},
        "error_m": {"camera_p95": float(np.percentile(cam, 95)), "target_observed_p95": float(np.percentile(target, 95)),
                    "target_bridged_p95": float(np.percentile(bridged, 95)) if bridged.size else None,
                    "feature_rms": float(np.sqrt(np.mean(features**2))), "survey_rms": float(np.sqrt(np.mean(survey**2)))},
        "target_within_1sigma": float(np.mean(np.abs(z) < 1)),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=15000, help="length of the main run (default 15000)")
    parser.add_argument("--lag", type=float, default=DEFAULT_LAG_S, help=f"fixed lag, s (default {DEFAULT_LAG_S})")
    parser.add_argument("--lags", type=float, nargs="*", default=[0.1, 0.5, 1.0, 2.0], help="lags compared in run 2")
    parser.add_argument("--lag-frames", type=int, default=1500, help="length of the lag comparison")
    parser.add_argument("--isam2-frames", type=int, default=2000, help="length of the full-history iSAM2 run")
    parser.add_argument("--quick", action="store_true", help="300 frames; 150 for one more lag and for iSAM2")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench_online.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.lags, args.lag_frames, args.isam2_frames = 300, [1.0], 150, 150
    for name in ("frames", "lag_frames", "isam2_frames"):
        if getattr(args, name) < 30:
            parser.error(f"--{name.replace('_', '-')}: expected at least 30 frames, got {getattr(args, name)}")

    longest = max(args.frames, args.lag_frames, args.isam2_frames)
    started = time.perf_counter()
    frames, site, truth, homographies = make_stream(longest)
    report = {"stream": {"frames": longest, "fps": FPS, "feature_markers": len(site.feature_markers),
                         "pixel_sigma_px": PIXEL_SIGMA_PX, "survey_sigma_m": SURVEY_SIGMA_M,
                         "blind_stretches": {"every_s": BLIND_EVERY_S, "for_s": BLIND_FOR_S,
                                             "feature_markers_kept": len(BLIND_KEPT_IDS)},
                         "homographies": sum(len(v) for v in homographies.values()),
                         "ground_pairs_each": GROUND_PAIRS, "ground_sigma_px": GROUND_SIGMA_PX,
                         "generate_s": time.perf_counter() - started},
              "targets": {"latency_p95_ms": TARGETS_P95_M * 1e3, "last_over_first_tenth": GROWTH_LIMIT}}
    print(f"stream of {longest} frames in {report['stream']['generate_s']:.1f} s", file=sys.stderr)

    report["fixed_lag"] = run(frames[: args.frames], site, truth, homographies, args.lag)
    print(json.dumps(report["fixed_lag"], indent=1), file=sys.stderr)
    report["lags"] = []
    for lag in args.lags:
        report["lags"].append(run(frames[: args.lag_frames], site, truth, homographies, lag))
        print(f"lag {lag}: {report['lags'][-1]['latency_ms']}", file=sys.stderr)
    report["full_history_isam2"] = run(frames[: args.isam2_frames], site, truth, homographies, None)
    print(json.dumps(report["full_history_isam2"], indent=1), file=sys.stderr)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
