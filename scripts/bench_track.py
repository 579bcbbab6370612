"""Benchmark of `skygraph track`'s frontend on a simulated 4K H.264 paving flight.

    .venv/bin/python scripts/bench_track.py            # writes results/bench_track.json

Runs over the same video, one after the other (or, with --parallel, all at
once), each in its own process (wall and CPU seconds of that process, all its
threads):

1. decode only: skygraph.datasets.video.iter_frames over every frame (the limit);
2. the paper's way: decode, then cv2.aruco.ArucoDetector with default
   DetectorParameters on every whole frame (its detections kept);
3. `skygraph track` as a user runs it (default: predicted-region detection,
   skygraph.frontend.roi_detection, in the threaded frame pipeline);
4. `skygraph track --params paper_params.yaml`: the same fast frontend with
   OpenCV's default DetectorParameters (no corner refinement), so its corners
   are the paper's, found in predicted regions;
5. `skygraph track --full-frame` (our detector on every whole frame, one thread).

Recall and corner error are against the truth: every site marker (feature
markers and the target) whose four true corners project inside the image is
expected; a detection of its id within 3 px of its true centre counts. Corner
RMS is over the expected markers each run found (and, for the pairs compared,
over the markers both found). The true corners come from rebuilding the same
flight (skygraph.datasets.paving.simulate_paving with the simulate options below; no
rendering) and projecting with the true camera.

The flight is simulated once into results/_scratch/bench_track/flight
(git-ignored; ~0.5 s a frame on an idle machine, far more on a shared one) and
reused while its options match truth/simulation.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SIMULATE = {"width": 3840, "frames": 500, "follow": True, "noise": "mild", "seed": 7}
MATCH_PX = 3.0

_DECODE_ONLY = """
import sys
from skygraph.datasets.video import iter_frames
n = 0
for frame in iter_frames(sys.argv[1]):
    n += 1
print(n)
"""

_PAPER = """
import json, sys
import cv2
from skygraph.datasets.video import iter_frames
detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, sys.argv[2])),
                                   cv2.aruco.DetectorParameters())
rows = []
for frame in iter_frames(sys.argv[1]):
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY))
    found = [] if ids is None else [[int(i), c.reshape(4, 2).tolist()] for i, c in zip(ids.ravel(), corners)]
    rows.append([frame.frame, found])
json.dump(rows, open(sys.argv[3], "w"))
"""


def machine() -> dict:
    import os

    model = ""
    try:
        model = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu_count": os.cpu_count(), "cpu_model": model, "platform": platform.platform(),
            "python": platform.python_version(), "load_average_at_start": None if load is None else list(load)}


def timed(command: list[str], own_session: bool = False) -> dict:
    """Run `command`; its wall and CPU seconds (user + system of that child and its threads,
    from its own rusage, so runs started at once do not count each other). `own_session`:
    in a session of its own (Linux's autogroup scheduler then shares the CPU between the
    runs and the machine's other sessions as between any other sessions)."""
    import os
    import tempfile

    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        started = time.perf_counter()
        child = subprocess.Popen(command, stdout=out, stderr=err, text=True, start_new_session=own_session)
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - started
        child.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if child.returncode != 0:
        raise SystemExit(f"bench_track: {' '.join(command[:4])}... failed ({child.returncode}):\n{stderr[-2000:]}")
    return {"wall_s": round(wall, 2), "cpu_s": round(usage.ru_utime + usage.ru_stime, 2), "stdout": stdout,
            "stderr": stderr}


def simulate(flight: Path, options: dict) -> None:
    command = [str(ROOT / ".venv/bin/skygraph"), "simulate", "paving", "--width", str(options["width"]),
               "--frames", str(options["frames"]), "--noise", options["noise"], "--seed", str(options["seed"]),
               *(["--follow"] if options["follow"] else []), "--out", str(flight)]
    print("simulating (slow):", " ".join(command), file=sys.stderr)
    subprocess.run(command, check=True)


def truth_corners(frames: int, options: dict):
    """{frame: {marker_id: 4x2 true corners}} of the site markers wholly in view."""
    from skygraph.datasets.paving import simulate_paving
    from skygraph.datasets.scene import invert, marker_corners_site
    from skygraph.cli.specs import parse_noise
    from skygraph.paving.simulate import paving_config

    config = paving_config(seed=options["seed"], frames=options["frames"], width_px=options["width"],
                           follow=options["follow"], degradations=parse_noise(options["noise"]))
    flight = simulate_paving(config)
    camera = flight.camera
    out = {}
    for frame in range(min(frames, flight.frames)):
        cam_T_site = invert(flight.site_T_cam[frame])
        corners_by_id = {m.marker_id: m.corners_site() for m in flight.markers}
        corners_by_id.update({t.marker_id: marker_corners_site(t.site_T_marker(frame), t.marker_size_m)
                       for t in flight.targets})
        seen = {}
        for marker_id, corners in corners_by_id.items():
            if np.any(camera.depth(corners, cam_T_site) <= 0):
                continue
            uv = camera.project(corners, cam_T_site)
            if np.all(uv >= 0) and np.all(uv[:, 0] <= camera.width_px - 1) and np.all(uv[:, 1] <= camera.height_px - 1):
                seen[marker_id] = uv
        out[frame] = seen
    return out


def track_detections(mcap: Path) -> dict:
    """{frame: {id: 4x2}} from run.mcap's /diagnostics/frame."""
    from skygraph.logs.replay import iter_decoded

    out = {}
    for message in iter_decoded(mcap, ["/diagnostics/frame"]):
        row = message.message
        out[int(row["frame"])] = {int(d["id"]): np.asarray(d["corners_px"], dtype=float) for d in row["detections"]}
    return out


def paper_detections(path: Path, known: set[int]) -> dict:
    out = {}
    for frame, found in json.loads(path.read_text()):
        ids = [i for i, _ in found]
        # As MarkerDetector does: a twice-decoded id is kept in neither copy; unknown ids are not site markers.
        out[int(frame)] = {i: np.asarray(c, dtype=float) for i, c in found if i in known and ids.count(i) == 1}
    return out


def score(found: dict, truth: dict) -> dict:
    expected = hits = 0
    errors = []
    matched = {}
    for frame, markers in truth.items():
        got = found.get(frame, {})
        for marker_id, true_uv in markers.items():
            expected += 1
            uv = got.get(marker_id)
            if uv is not None and np.linalg.norm(uv.mean(0) - true_uv.mean(0)) <= MATCH_PX:
                hits += 1
                errors.append(np.linalg.norm(uv - true_uv, axis=1))
                matched[(frame, marker_id)] = uv
    errors = np.concatenate(errors) if errors else np.zeros(0)
    return {"expected": expected, "found": hits, "recall": round(hits / expected, 5) if expected else None,
            "corner_rms_px": round(float(np.sqrt(np.mean(errors ** 2))), 4) if errors.size else None,
            "corner_p95_px": round(float(np.percentile(errors, 95)), 4) if errors.size else None,
            "_matched": matched}


def common_rms(a: dict, b: dict, truth: dict) -> dict:
    keys = sorted(set(a) & set(b))
    ea = np.concatenate([np.linalg.norm(a[k] - truth[k[0]][k[1]], axis=1) for k in keys]) if keys else np.zeros(0)
    eb = np.concatenate([np.linalg.norm(b[k] - truth[k[0]][k[1]], axis=1) for k in keys]) if keys else np.zeros(0)
    diff = max((float(np.max(np.abs(a[k] - b[k]))) for k in keys), default=0.0)
    rms = (lambda e: round(float(np.sqrt(np.mean(e ** 2))), 4) if e.size else None)
    return {"markers_both": len(keys), "rms_px": [rms(ea), rms(eb)], "max_corner_difference_px": round(diff, 4)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", type=Path, default=ROOT / "results/_scratch/bench_track/flight")
    parser.add_argument("--out", type=Path, default=ROOT / "results/bench_track.json")
    parser.add_argument("--skip-full-frame", action="store_true", help="leave out run 4 (the slowest)")
    parser.add_argument("--parallel", action="store_true",
                        help="start every run at once (on a loaded machine: the CPU figures hold, the wall "
                             "ratios do not)")
    parser.add_argument("--repeat", type=int, default=1, metavar="N",
                        help="run decode-only and track N times each, alternately, after the others (on a shared "
                             "machine the load changes within minutes: the ratio is the median of the N pairs)")
    parser.add_argument("--width", type=int, default=SIMULATE["width"], help="simulated image width (quick runs: 1920)")
    parser.add_argument("--frames", type=int, default=SIMULATE["frames"], help="simulated frames")
    args = parser.parse_args(argv)
    options = dict(SIMULATE, width=args.width, frames=args.frames)
    flight = args.flight.resolve()
    if not (flight / "video.mp4").is_file() or not (flight / "truth/simulation.json").is_file():
        simulate(flight, options)
    from skygraph.datasets.video import probe_video
    from skygraph.config import load_site

    video = flight / "video.mp4"
    info = probe_video(video)
    site = load_site(flight / "site.yaml")
    known = set(site.known_ids())
    record = {"machine": machine(), "flight": {"simulate": options, "video": str(video.relative_to(ROOT)),
                                               "width_px": info.width_px, "height_px": info.height_px,
                                               "frames": info.frame_count, "fps": info.fps}}
    python = str(ROOT / ".venv/bin/python")
    skygraph = str(ROOT / ".venv/bin/skygraph")
    scratch = flight / "bench"
    scratch.mkdir(exist_ok=True)
    (scratch / "paper_params.yaml").write_text("# OpenCV's own defaults, over skygraph's\n"
                                              "cornerRefinementMethod: none\nrelativeCornerRefinmentWinSize: 0.3\n")
    track_args = [skygraph, "track", str(video), "--camera", str(flight / "camera.yaml"), "--site",
                  str(flight / "site.yaml"), "--no-report"]
    commands = {
        "decode_only": [python, "-c", _DECODE_ONLY, str(video)],
        "track": [*track_args, "--out", str(scratch / "track")],
        "paper": [python, "-c", _PAPER, str(video), site.dictionary, str(scratch / "paper.json")],
        "track_paper_params": [*track_args, "--params", str(scratch / "paper_params.yaml"),
                               "--out", str(scratch / "track_paper_params")],
    }
    if not args.skip_full_frame:
        commands["track_full_frame"] = [*track_args, "--full-frame", "--out", str(scratch / "track_full_frame")]
    if args.parallel:
        from concurrent.futures import ThreadPoolExecutor

        print(f"running {', '.join(commands)} at once", file=sys.stderr)
        with ThreadPoolExecutor(len(commands)) as pool:
            runs = dict(zip(commands, pool.map(lambda c: timed(c, own_session=True), commands.values())))
    else:
        runs = {}
        for k, (name, command) in enumerate(commands.items()):
            print(f"{k + 1}/{len(commands)} {name}", file=sys.stderr)
            runs[name] = timed(command)
    pairs = [(runs["decode_only"], runs["track"])]
    for k in range(1, args.repeat):
        print(f"repeat {k + 1}/{args.repeat}: decode_only, track", file=sys.stderr)
        pairs.append((timed(commands["decode_only"]), timed([*commands["track"][:-1], str(scratch / "track_repeat")])))
    frames = int(runs["decode_only"]["stdout"].strip())
    for run in [*runs.values(), *(r for pair in pairs[1:] for r in pair)]:
        run["frames"] = frames
        run["frames_per_s"] = round(frames / run["wall_s"], 3)
        run["frames_per_cpu_s"] = round(frames / run["cpu_s"], 3)
        run["cpu_ms_per_frame"] = round(run["cpu_s"] / frames * 1e3, 1)
        run.pop("stdout")
        run.pop("stderr")

    truth = truth_corners(frames, options)
    found = {"paper": paper_detections(scratch / "paper.json", known)}
    for name in ("track", "track_paper_params", "track_full_frame"):
        if name in runs:
            found[name] = track_detections(scratch / name / "run.mcap")
    scores = {name: score(detections, truth) for name, detections in found.items()}
    comparisons = {"track_vs_paper": common_rms(scores["track"]["_matched"], scores["paper"]["_matched"], truth),
                   "track_paper_params_vs_paper": common_rms(scores["track_paper_params"]["_matched"],
                                                             scores["paper"]["_matched"], truth)}
    if "track_full_frame" in scores:
        comparisons["track_vs_full_frame"] = common_rms(scores["track"]["_matched"],
                                                        scores["track_full_frame"]["_matched"], truth)
    for s in scores.values():
        s.pop("_matched")
    for name, s in scores.items():
        runs[name]["accuracy"] = s
    track, decode, paper = runs["track"], runs["decode_only"], runs["paper"]
    pair_ratios = [round(t["frames_per_s"] / d["frames_per_s"], 3) for d, t in pairs]
    ratios = {
        "track_over_decode_fps": float(np.median(pair_ratios)),
        "track_over_decode_fps_per_cpu_s": round(track["frames_per_cpu_s"] / decode["frames_per_cpu_s"], 3),
        "track_over_paper_fps": round(track["frames_per_s"] / paper["frames_per_s"], 3),
        "track_over_paper_fps_per_cpu_s": round(track["frames_per_cpu_s"] / paper["frames_per_cpu_s"], 3),
        "recall_track_minus_paper": round(scores["track"]["recall"] - scores["paper"]["recall"], 5),
    }
    fast_paper = runs["track_paper_params"]
    ratios["track_paper_params_over_paper_fps"] = round(fast_paper["frames_per_s"] / paper["frames_per_s"], 3)
    ratios["track_paper_params_over_paper_fps_per_cpu_s"] = round(
        fast_paper["frames_per_cpu_s"] / paper["frames_per_cpu_s"], 3)
    ratios["recall_track_paper_params_minus_paper"] = round(
        scores["track_paper_params"]["recall"] - scores["paper"]["recall"], 5)
    # CPU per frame of detection alone: the run's minus decoding's.
    decode_cpu = decode["cpu_s"] / frames
    detect_cpu = {name: round((runs[name]["cpu_s"] / frames - decode_cpu) * 1e3, 1) for name in runs if name != "decode_only"}
    ratios["paper_over_track_paper_params_cpu_beyond_decode"] = round(
        detect_cpu["paper"] / detect_cpu["track_paper_params"], 3) if detect_cpu["track_paper_params"] > 0 else None
    if "track_full_frame" in runs:
        full = runs["track_full_frame"]
        ratios["track_over_full_frame_fps"] = round(track["frames_per_s"] / full["frames_per_s"], 3)
        ratios["recall_track_minus_full_frame"] = round(scores["track"]["recall"] - scores["track_full_frame"]["recall"], 5)
    targets = {
        "track_at_least_half_decode_fps": ratios["track_over_decode_fps"] >= 0.5,
        "track_at_least_5x_paper_fps": ratios["track_over_paper_fps"] >= 5.0,
        "recall_within_1pct_of_paper": abs(ratios["recall_track_minus_paper"]) <= 0.01
                                        or ratios["recall_track_minus_paper"] > 0,
        "corner_rms_not_above_paper": scores["track"]["corner_rms_px"] <= scores["paper"]["corner_rms_px"],
    }
    if "track_full_frame" in scores:
        targets["recall_within_1pct_of_full_frame"] = abs(ratios["recall_track_minus_full_frame"]) <= 0.01
        targets["corner_rms_equal_to_full_frame"] = (
            comparisons["track_vs_full_frame"]["max_corner_difference_px"] <= 0.01)
    timings = {name: json.loads((scratch / name / "summary.json").read_text()).get("timings")
               for name in runs if name.startswith("track")}
    if len(pairs) > 1:
        record["repeats"] = {"track_over_decode_fps": pair_ratios,
                             "runs": [{"decode_only": d, "track": t} for d, t in pairs[1:]]}
    record.update(runs=runs, comparisons=comparisons, ratios=ratios, targets=targets,
                  cpu_ms_per_frame_beyond_decode=detect_cpu, track_timings=timings, parallel=args.parallel,
                  git_head=_git_head())
    record["machine"]["load_average_at_end"] = list(__import__("os").getloadavg())
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps({"ratios": ratios, "targets": targets}, indent=2))
    return 0


def _git_head() -> str:
    done = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip()


if __name__ == "__main__":
    raise SystemExit(main())
