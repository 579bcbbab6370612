#!/usr/bin/env python
"""Peak memory of `skygraph track` on a long flight against a short one, and what grows.

    .venv/bin/python scripts/bench_memory.py [--short 200] [--long 2000] [--width 640]
        [--methods pnp smoother] [--streams FRAMES:CHUNK ...] [--stream-only]
        [--out results/bench_memory.json]

1. Renders a short hovering paving flight (`skygraph simulate paving`) and makes the
   long one by looping it with ffmpeg (-stream_loop, no re-encode): the same frames
   again, so memory differs only by the number of frames.
2. Runs `skygraph track` on each in a subprocess and reads its peak resident set
   (getrusage RUSAGE_CHILDREN ru_maxrss of a wrapper that runs nothing else), beside
   the resident set of the imports alone; the subprocess also reads its own
   high-water mark at the end of pass 1, after the solve and after the log.
3. Runs track in-process under tracemalloc on two lengths and takes a snapshot at the
   end of pass 1 (when solve_run is called): the allocation sites whose size grows
   with the frames, in bytes per frame, say what is kept per frame.

4. Runs the smoother alone (skygraph.estimation.smoother.smooth, in a fresh subprocess each)
   on long synthetic observation streams (tests/test_smoother.py's generator, as
   scripts/bench_smoother.py uses it: a drone hovering at 20 m over 6 feature markers
   and a roller, 7 markers a frame), whole-flight and chunked (skygraph.estimation.chunking),
   and reads the resident high-water mark before and after the solve: what the solve
   adds, against the frames.

The figures go to results/bench_memory.json: per method the peak RSS of each length,
their ratio and the growth in MiB per 1000 frames, extrapolated to a one-hour flight
at 25 fps (90,000 frames), the growing allocation sites, and the smoother's memory
whole-flight and chunked. `--stream-only` runs step 4 alone and keeps the rest of
the file as it was.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

HOUR_FRAMES = 90_000
"""One hour at 25 fps."""

_WRAPPER = """
import json, resource, subprocess, sys, time
started = time.perf_counter()
done = subprocess.run(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
wall = time.perf_counter() - started
peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
last = (done.stdout.strip().splitlines() or [""])[-1]
print(json.dumps({"code": done.returncode, "peak_kib": peak_kib, "wall_s": wall, "last_line": last}))
sys.stderr.write(done.stderr[-2000:])
"""

#: `skygraph track`'s pipeline (run_track) in-process, with the resident set's high-water
#: mark (VmHWM, MiB) read at the end of pass 1, after the solve and after the log: where it grows.
_STAGES = """
import json, re, sys
from pathlib import Path
import skygraph.paving.track as track
from skygraph.pipelines import TrackRequest, run_track

def high_water_mib():
    return int(re.search(r"VmHWM:\\s+(\\d+)", Path("/proc/self/status").read_text()).group(1)) // 1024

marks = {}
real_solve, real_log = track.solve_run, track.log_run

def solve_run(*args, **kwargs):
    marks["end_of_pass1"] = high_water_mib()
    solved = real_solve(*args, **kwargs)
    marks["after_solve"] = high_water_mib()
    return solved

def log_run(*args, **kwargs):
    real_log(*args, **kwargs)
    marks["after_log"] = high_water_mib()

track.solve_run, track.log_run = solve_run, log_run
video, flight, out, method = sys.argv[1], Path(sys.argv[2]), sys.argv[3], sys.argv[4]
run_track(TrackRequest(video=video, camera=flight / "camera.yaml", site=flight / "site.yaml", out=out,
                       method=method, report=False))
marks["end"] = high_water_mib()
print(json.dumps(marks))
"""


def peak_rss(argv: list[str]) -> dict:
    """Peak resident set (MiB) and wall time of one command, alone in a fresh wrapper,
    and the JSON the command printed last (if any)."""
    done = subprocess.run([sys.executable, "-c", _WRAPPER, *argv], capture_output=True, text=True)
    report = json.loads(done.stdout.strip().splitlines()[-1])
    if report["code"] != 0:
        raise RuntimeError(f"{' '.join(argv)} exited with {report['code']}: {done.stderr}")
    measured = {"peak_rss_mib": round(report["peak_kib"] / 1024, 1), "wall_s": round(report["wall_s"], 1)}
    if report["last_line"].startswith("{"):
        measured["high_water_mib_by_stage"] = json.loads(report["last_line"])
    return measured


def skygraph(*argv: str) -> list[str]:
    return [sys.executable, "-m", "skygraph", *argv]


def make_flights(scratch: Path, short: int, long: int, width: int) -> tuple[Path, Path]:
    """(short flight dir, long video): the long one is the short one looped."""
    flight = scratch / f"flight{short}"
    if not (flight / "video.mp4").exists():
        subprocess.run(skygraph("simulate", "paving", "--out", str(flight), "--frames", str(short), "--width",
                                str(width), "--altitude", "13", "--seed", "2"), check=True, capture_output=True)
    long_video = scratch / f"video{long}.mp4"
    if not long_video.exists():
        loops = -(-long // short) - 1
        subprocess.run(["ffmpeg", "-v", "error", "-y", "-stream_loop", str(loops), "-i", str(flight / "video.mp4"),
                        "-c", "copy", "-frames:v", str(long), str(long_video)], check=True)
    return flight, long_video


def track_argv(video: Path, flight: Path, out: Path, method: str) -> list[str]:
    return [sys.executable, "-c", _STAGES, str(video), str(flight), str(out), method]


def frames_read(out: Path) -> int:
    return json.loads((out / "summary.json").read_text())["frames_read"]


def rss_of_methods(flight: Path, long_video: Path, scratch: Path, methods: list[str]) -> dict:
    imports = peak_rss([sys.executable, "-c", "import cv2, gtsam, numpy, scipy, mcap, skygraph.paving.track, skygraph.paving.solve, "
                                              "skygraph.frontend.markers, skygraph.estimation.smoother"])
    results = {"imports_only": imports}
    for method in methods:
        record = {}
        for name, video in (("short", flight / "video.mp4"), ("long", long_video)):
            out = scratch / f"out_{method}_{name}"
            shutil.rmtree(out, ignore_errors=True)
            measured = peak_rss(track_argv(video, flight, out, method))
            measured["frames"] = frames_read(out)
            record[name] = measured
            print(f"{method} {name}: {measured}", flush=True)
        short, long = record["short"], record["long"]
        per_frame_mib = (long["peak_rss_mib"] - short["peak_rss_mib"]) / (long["frames"] - short["frames"])
        record["ratio_long_to_short"] = round(long["peak_rss_mib"] / short["peak_rss_mib"], 3)
        record["frames_ratio"] = round(long["frames"] / short["frames"], 3)
        record["growth_mib_per_1000_frames"] = round(1000 * per_frame_mib, 2)
        record["one_hour_estimate_mib"] = round(short["peak_rss_mib"] + per_frame_mib * (HOUR_FRAMES - short["frames"]))
        record["growth_by_stage_mib_per_1000_frames"] = growth_by_stage(record)
        results[method] = record
    return results


def growth_by_stage(record: dict) -> dict:
    """How much of the growth with the frames each stage adds (MiB per 1000 frames): the
    high-water mark at the end of pass 1, and what the solve and the log add to it."""
    short, long = record["short"], record["long"]
    extra = (long["frames"] - short["frames"]) / 1000

    def added(stage: str, before: str | None) -> float:
        def rise(run):
            marks = run["high_water_mib_by_stage"]
            return marks[stage] - (marks[before] if before else 0)
        return round((rise(long) - rise(short)) / extra, 2)

    return {"pass1": added("end_of_pass1", None), "solve": added("after_solve", "end_of_pass1"),
            "log": added("after_log", "after_solve")}


_TRACE = """
import json, sys, tracemalloc
from pathlib import Path
import skygraph.paving.track as track
from skygraph.pipelines import TrackRequest, run_track

video, flight, out = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
taken = {}
real = track.solve_run

def at_end_of_pass_1(*args, **kwargs):
    taken["snapshot"] = tracemalloc.take_snapshot()
    return real(*args, **kwargs)

track.solve_run = at_end_of_pass_1
tracemalloc.start(1)
run_track(TrackRequest(video=video, camera=flight / "camera.yaml", site=flight / "site.yaml", out=out, method="pnp",
                       report=False))
snapshot = taken["snapshot"].filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
snapshot.dump(out + ".trace")
"""


def growth_sites(flight: Path, scratch: Path, lengths: tuple[int, int]) -> dict:
    """The allocation sites alive at the end of pass 1 whose size grows with the frames."""
    import tracemalloc

    snapshots = {}
    for n in lengths:
        video = scratch / f"trace{n}.mp4"
        subprocess.run(["ffmpeg", "-v", "error", "-y", "-stream_loop", "-1", "-i", str(flight / "video.mp4"), "-c",
                        "copy", "-frames:v", str(n), str(video)], check=True)
        out = scratch / f"trace_out{n}"
        shutil.rmtree(out, ignore_errors=True)
        subprocess.run([sys.executable, "-c", _TRACE, str(video), str(flight), str(out)], check=True,
                       capture_output=True)
        snapshots[n] = tracemalloc.Snapshot.load(str(out) + ".trace")
    short, long = lengths
    extra = long - short
    stats = snapshots[long].compare_to(snapshots[short], "lineno")
    growing = [s for s in stats if s.size_diff > 0][:10]
    total_short = sum(s.size for s in snapshots[short].statistics("filename"))
    total_long = sum(s.size for s in snapshots[long].statistics("filename"))
    return {
        "frames": list(lengths),
        "python_heap_at_end_of_pass1_mib": [round(total_short / 2**20, 2), round(total_long / 2**20, 2)],
        "python_heap_bytes_per_frame": round((total_long - total_short) / extra),
        "top_growing_sites": [
            {"site": f"{Path(s.traceback[0].filename).relative_to(ROOT) if s.traceback[0].filename.startswith(str(ROOT)) else s.traceback[0].filename}:{s.traceback[0].lineno}",
             "bytes_per_frame": round(s.size_diff / extra), "blocks_per_frame": round(s.count_diff / extra, 2)}
            for s in growing
        ],
    }


_STREAM = """
import json, re, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import numpy as np
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import SmootherOptions
from tests.test_smoother import CAMERA, make_flight

def high_water_mib():
    return int(re.search(r"VmHWM:\\s+(\\d+)", Path("/proc/self/status").read_text()).group(1)) / 1024

frames, chunk = int(sys.argv[2]), (None if sys.argv[3] == "none" else int(sys.argv[3]))
flight = make_flight(np.random.default_rng(11), frames, pixel_sigma=0.3, survey_sigma=0.05, target_speed=0.0)
before = high_water_mib()
started, cpu = time.perf_counter(), time.process_time()
options = SmootherOptions(pixel_sigma_px=0.3, chunk_frames=chunk, chunk_overlap_frames=max(1, (chunk or 3000) // 10))
result = smooth(flight.frames, flight.site, CAMERA, options)
wall, cpu = time.perf_counter() - started, time.process_time() - cpu
after = high_water_mib()
errors = np.array([s.site_t_target - flight.target_path[s.frame] for s in result.targets[0].states])
print(json.dumps({"frames": frames, "chunk_frames": chunk, "status": result.status, "reason": result.reason[:200],
                  "high_water_before_solve_mib": round(before, 1), "high_water_after_solve_mib": round(after, 1),
                  "solve_adds_mib": round(after - before, 1), "solve_wall_s": round(wall, 1),
                  "solve_cpu_ms_per_frame": round(1e3 * cpu / frames, 2),
                  "target_rms_error_m": round(float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1)))), 4),
                  "target_median_std_x_m": round(float(np.median([s.std_m[0] for s in result.targets[0].states])), 4)}))
"""


def smoother_streams(runs: list[tuple[int, int | None]]) -> dict:
    """The smoother alone on synthetic streams: (frames, chunk_frames or None) per run."""
    records = []
    for frames, chunk in runs:
        done = subprocess.run([sys.executable, "-c", _STREAM, str(ROOT), str(frames), str(chunk).lower()],
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"smoother stream {frames} frames, chunk {chunk}: {done.stderr[-2000:]}")
        record = json.loads(done.stdout.strip().splitlines()[-1])
        print(f"smoother alone: {record}", flush=True)
        records.append(record)
    return {
        "what": "the smoother alone (skygraph.estimation.smoother.smooth) on synthetic observation streams: the resident "
                "high-water mark before the solve (imports and the stream of detections, which pass 1 keeps, see "
                "pass1_python_heap) and what the solve adds to it; whole-flight against chunked "
                "(SmootherOptions.chunk_frames, skygraph.estimation.chunking; overlap a tenth of a chunk)",
        "stream": "tests/test_smoother.py make_flight(default_rng(11), N, pixel_sigma=0.3, survey_sigma=0.05, "
                  "target_speed=0.0): 6 feature markers and a roller, 28 corners a frame, 30 fps",
        "track_runs": TRACK_RUNS_NOTE,
        "runs": records,
        "growth": stream_growth(records),
    }


def stream_growth(records: list[dict]) -> dict:
    """Per chunk setting, what the solve adds on the shortest and the longest stream, and
    its growth per 1000 frames: a whole-flight solve grows with the frames; a chunked one
    with the states it reports (its outputs) and with the length of its chunks, which
    plan_chunks evens out over the flight (so the growth between two lengths is an upper
    bound on the outputs' share)."""
    from skygraph.estimation.chunking import plan_chunks

    summary = {}
    for chunk in sorted({r["chunk_frames"] for r in records}, key=lambda c: -1 if c is None else c):
        mine = sorted((r for r in records if r["chunk_frames"] == chunk), key=lambda r: r["frames"])
        if len(mine) < 2:
            continue
        short, long = mine[0], mine[-1]
        per_1000 = 1000 * (long["solve_adds_mib"] - short["solve_adds_mib"]) / (long["frames"] - short["frames"])
        record = {
            "frames": [short["frames"], long["frames"]],
            "solve_adds_mib": [short["solve_adds_mib"], long["solve_adds_mib"]],
            "solve_cpu_ms_per_frame": [short["solve_cpu_ms_per_frame"], long["solve_cpu_ms_per_frame"]],
            "growth_mib_per_1000_frames": round(per_1000, 2),
            "one_hour_solve_estimate_mib": round(short["solve_adds_mib"]
                                                 + per_1000 * (HOUR_FRAMES - short["frames"]) / 1000),
        }
        if chunk is not None:
            plans = [plan_chunks(r["frames"], chunk, max(1, chunk // 10)) for r in (short, long)]
            record["largest_chunk_frames"] = [max(c.end - c.first for c in plan) for plan in plans]
        summary["whole_flight" if chunk is None else f"chunks_of_{chunk}"] = record
    return summary


TRACK_RUNS_NOTE = ("peak_rss's track runs (200 and 2000 frames) are shorter than SmootherOptions.chunk_frames "
                   "(3000), so their smoother solves the whole flight, chunking or not; a flight longer than a "
                   "chunk is solved chunk by chunk, whose memory these runs measure")

PASS1_KEEP = ("what pass 1 of track keeps for every frame until the solve, Python heap at its end (tracemalloc): "
              "the detections (frontend/types.py: MarkerDetection corners; frontend/roi_detection.py: the region "
              "records of each frame's markers) and the per-frame PnP estimates (frontend/pnp.py) that seed the "
              "smoother and are the pnp method's output; ~3.1 kB a frame, ~0.3 GB for an hour at 25 fps. The smoother "
              "needs every frame's detections (chunk by chunk), so they stay in memory; the solve itself is bounded "
              "by the chunk (smoother_alone)")


def reanalyse(path: Path) -> None:
    """Recompute the derived figures of a results file (after a change to them here)."""
    result = json.loads(path.read_text())
    for method, record in result.get("peak_rss", {}).items():
        if method != "imports_only":
            record["growth_by_stage_mib_per_1000_frames"] = growth_by_stage(record)
    if "smoother_alone" in result:
        result["smoother_alone"]["growth"] = stream_growth(result["smoother_alone"]["runs"])
    if "pass1_python_heap" in result:
        result["pass1_python_heap"] = {"what": PASS1_KEEP, **result["pass1_python_heap"]}
    path.write_text(json.dumps(result, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--short", type=int, default=200, help="frames of the short flight (default 200)")
    parser.add_argument("--long", type=int, default=2000, help="frames of the long flight (default 2000)")
    parser.add_argument("--width", type=int, default=640, help="image width, px (default 640)")
    parser.add_argument("--methods", nargs="+", default=["pnp", "smoother"], choices=["pnp", "filter", "smoother"])
    parser.add_argument("--trace", type=int, nargs=2, default=(100, 400), metavar=("SHORT", "LONG"),
                        help="frames of the two tracemalloc runs (default 100 400)")
    parser.add_argument("--scratch", type=Path, help="keep flights and outputs here (default: a temporary dir)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench_memory.json")
    parser.add_argument("--reanalyse", action="store_true", help="only recompute the derived figures of --out")
    parser.add_argument("--streams", nargs="+", default=["2000:none", "6000:none", "6000:3000", "20000:3000",
                                                         "6000:1000", "20000:1000"],
                        metavar="FRAMES:CHUNK",
                        help="smoother-alone runs, CHUNK a chunk length or none (default 2000:none 6000:none "
                             "6000:3000 20000:3000 6000:1000 20000:1000)")
    parser.add_argument("--stream-only", action="store_true",
                        help="only the smoother-alone runs, merged into --out")
    args = parser.parse_args(argv)
    if args.reanalyse:
        reanalyse(args.out)
        return 0
    runs = [(int(f), None if c == "none" else int(c)) for f, c in (run.split(":") for run in args.streams)]
    if args.stream_only:
        result = json.loads(args.out.read_text()) if args.out.exists() else {}
        result["smoother_alone"] = smoother_streams(runs)
        if "pass1_python_heap" in result:
            result["pass1_python_heap"] = {"what": PASS1_KEEP, **result["pass1_python_heap"]}
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        for name, growth in result["smoother_alone"]["growth"].items():
            print(f"smoother alone, {name}: {growth}")
        return 0
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_memory_") as tmp:
        scratch = args.scratch or Path(tmp)
        scratch.mkdir(parents=True, exist_ok=True)
        flight, long_video = make_flights(scratch, args.short, args.long, args.width)
        rss = rss_of_methods(flight, long_video, scratch, args.methods)
        sites = growth_sites(flight, scratch, tuple(args.trace))
    result = {
        "what": "peak resident memory of skygraph track, a long flight against a short one (scripts/bench_memory.py)",
        "flight": f"skygraph simulate paving --frames {args.short} --width {args.width} --altitude 13 --seed 2, "
                  f"looped with ffmpeg to {args.long} frames",
        "peak_rss": rss,
        "pass1_python_heap": {"what": PASS1_KEEP, **sites},
        "smoother_alone": smoother_streams(runs),
        "wall_s": round(time.perf_counter() - started, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for method in args.methods:
        r = rss[method]
        print(f"{method}: {r['short']['peak_rss_mib']} MiB ({r['short']['frames']} frames) -> "
              f"{r['long']['peak_rss_mib']} MiB ({r['long']['frames']} frames): ratio {r['ratio_long_to_short']}, "
              f"{r['growth_mib_per_1000_frames']} MiB per 1000 frames, one hour ~{r['one_hour_estimate_mib']} MiB")
    print(f"pass 1 keeps {sites['python_heap_bytes_per_frame']} bytes of Python heap per frame -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
