"""Decoding speed of skygraph's video reader, PyAV against OpenCV, on H.264 and HEVC.

    .venv/bin/python scripts/bench_decode.py           # writes results/bench_decode.json

skygraph.datasets.video decodes with PyAV (threaded, `thread_type = "AUTO"`; BGR
by OpenCV's I420 conversion for 8-bit 4:2:0, else by frame.to_ndarray) since
issue 18; before, it read with cv2.VideoCapture (grab, CAP_PROP_POS_MSEC,
retrieve). Both readers run over the same files, each
in a process of its own, alternately `--repeat` times; a run's wall and CPU
seconds (CPU: every thread of the process) are those of opening the file and
decoding every frame, after the imports; the figures kept are the medians.

The files: a simulated 4K paving flight (`skygraph simulate`, as
scripts/bench_track.py makes it, fewer frames; H.264 CRF 18 as the simulator
writes it), the same scaled to 1080p (libx264 CRF 18), and both re-encoded to
HEVC (libx265 CRF 18, tagged hvc1 as DJI drones write it). Then the 4K HEVC twin
is tracked (`skygraph track`, default method) and evaluated against the truth
beside its H.264 original: the same accuracy is the target (issue 18).

Everything is made under results/_scratch/bench_decode (git-ignored) and reused
while its options match.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from bench_track import machine, timed  # noqa: E402  (the same machine record and timer)

SIMULATE = {"width": 3840, "frames": 100, "follow": True, "noise": "mild", "seed": 7}

#: name -> (height px, None: the flight's own; encoder, None: the simulator's own file).
VIDEOS = {
    "h264_1080p": (1080, "libx264"),
    "h264_2160p": (None, None),
    "hevc_1080p": (1080, "libx265"),
    "hevc_2160p": (None, "libx265"),
}

_LOOP = """
import sys, time
{setup}
started, cpu = time.perf_counter(), time.process_time()
frames = 0
{loop}
print(frames, time.perf_counter() - started, time.process_time() - cpu)
"""

READERS = {
    # What skygraph.datasets.video did before PyAV, frame by frame.
    # Opening the file is timed too, as iter_frames opens it in its loop.
    "opencv": _LOOP.format(setup="import cv2", loop="""
capture = cv2.VideoCapture(sys.argv[1])
while capture.grab():
    capture.get(cv2.CAP_PROP_POS_MSEC)
    ok, image = capture.retrieve()
    frames += ok
capture.release()"""),
    "pyav": _LOOP.format(setup="from skygraph.datasets.video import iter_frames", loop="""
for frame in iter_frames(sys.argv[1]):
    frames += 1"""),
}


def make_videos(folder: Path, options: dict) -> dict[str, Path]:
    flight = folder / "flight"
    stamp = folder / "options.json"
    if not (flight / "video.mp4").is_file() or not stamp.is_file() or json.loads(stamp.read_text()) != options:
        command = [str(ROOT / ".venv/bin/skygraph"), "simulate", "paving", "--width", str(options["width"]),
                   "--frames", str(options["frames"]), "--noise", options["noise"], "--seed", str(options["seed"]),
                   *(["--follow"] if options["follow"] else []), "--out", str(flight)]
        print("simulating (slow):", " ".join(command), file=sys.stderr)
        subprocess.run(command, check=True)
        for old in folder.glob("*.mp4"):
            old.unlink()
        stamp.write_text(json.dumps(options))
    videos = {}
    for name, (height, encoder) in VIDEOS.items():
        if encoder is None:
            videos[name] = flight / "video.mp4"
            continue
        path = videos[name] = folder / f"{name}.mp4"
        if path.is_file():
            continue
        print(f"encoding {name}", file=sys.stderr)
        codec = (["-c:v", "libx265", "-preset", "veryfast", "-crf", "18", "-x265-params", "log-level=error",
                  "-tag:v", "hvc1"] if encoder == "libx265"
                 else ["-c:v", "libx264", "-preset", "veryfast", "-crf", "18"])
        subprocess.run(["ffmpeg", "-v", "error", "-nostdin", "-y", "-i", str(flight / "video.mp4"),
                        *(["-vf", f"scale=-2:{height}"] if height else []), *codec, "-pix_fmt", "yuv420p",
                        "-movflags", "+faststart", str(path)], check=True)
    return videos


def decode_runs(video: Path, repeat: int) -> dict:
    python = str(ROOT / ".venv/bin/python")
    runs = {name: [] for name in READERS}
    for _ in range(repeat):
        for name, code in READERS.items():
            frames, wall, cpu = timed([python, "-c", code, str(video)])["stdout"].split()
            runs[name].append((int(frames), float(wall), float(cpu)))
    out = {}
    for name, rows in runs.items():
        frames = rows[0][0]
        wall = statistics.median(r[1] for r in rows)
        cpu = statistics.median(r[2] for r in rows)
        out[name] = {"frames": frames, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
                     "frames_per_s": round(frames / wall, 2), "cpu_ms_per_frame": round(cpu / frames * 1e3, 2),
                     "wall_s_each": [round(r[1], 3) for r in rows], "cpu_s_each": [round(r[2], 3) for r in rows]}
    a, b = out["pyav"], out["opencv"]
    out["pyav_over_opencv"] = {"frames_per_s": round(a["frames_per_s"] / b["frames_per_s"], 3),
                               "cpu_s": round(a["cpu_s"] / b["cpu_s"], 3)}
    out["same_frame_count"] = a["frames"] == b["frames"]
    return out


def track_twin(folder: Path, videos: dict[str, Path]) -> dict:
    """`skygraph track` and `skygraph evaluate` on the 4K H.264 flight and its HEVC twin."""
    flight = folder / "flight"
    skygraph = str(ROOT / ".venv/bin/skygraph")
    out = {}
    for name in ("h264_2160p", "hevc_2160p"):
        tracked = folder / f"track_{name}"
        timed([skygraph, "track", str(videos[name]), "--camera", str(flight / "camera.yaml"), "--site",
               str(flight / "site.yaml"), "--no-report", "--out", str(tracked)])
        timed([skygraph, "evaluate", "--estimate", str(tracked), "--truth", str(flight)])
        out[name] = _headline(json.loads((tracked / "metrics.json").read_text()))
    a, b = out["h264_2160p"], out["hevc_2160p"]
    out["hevc_minus_h264"] = {key: round(b[key] - a[key], 6) for key in a}
    return out


def _headline(metrics: dict) -> dict:
    """The figures of `skygraph evaluate`'s metrics.json the twins are compared on (metres, degrees)."""
    out = {}
    for name, target in sorted(metrics.get("targets", {}).items()):
        out[f"{name}.frames_estimated"] = target["n_estimated"]
        out[f"{name}.horizontal_rms_m"] = round(target["horizontal"]["rms"], 6)
        out[f"{name}.horizontal_p95_m"] = round(target["horizontal"]["p95"], 6)
    camera = metrics["camera"]
    out["camera.frames_estimated"] = camera["n_estimated"]
    out["camera.position_rms_m"] = round(camera["position_3d"]["rms"], 6)
    out["camera.rotation_rms_deg"] = round(camera["rotation_deg"]["rms"], 6)
    if metrics.get("features"):
        out["features.estimate_rms_m"] = round(metrics["features"]["estimate_rms_m"], 6)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scratch", type=Path, default=ROOT / "results/_scratch/bench_decode")
    parser.add_argument("--out", type=Path, default=ROOT / "results/bench_decode.json")
    parser.add_argument("--repeat", type=int, default=3, metavar="N", help="runs of each reader on each file")
    parser.add_argument("--frames", type=int, default=SIMULATE["frames"], help="simulated frames")
    parser.add_argument("--width", type=int, default=SIMULATE["width"], help="simulated width (quick runs: 1920)")
    parser.add_argument("--skip-track", action="store_true", help="leave out the HEVC twin's tracking")
    args = parser.parse_args(argv)
    options = dict(SIMULATE, width=args.width, frames=args.frames)
    args.scratch.mkdir(parents=True, exist_ok=True)
    videos = make_videos(args.scratch.resolve(), options)
    from skygraph.datasets.video import probe_video

    command = " ".join(["scripts/bench_decode.py", *(sys.argv[1:] if argv is None else argv)])
    record = {"command": command, "machine": machine(), "simulate": options, "repeat": args.repeat, "videos": {}}
    for name, video in videos.items():
        info = probe_video(video)
        print(f"decoding {name} ({info.width_px}x{info.height_px}, {info.frame_count} frames)", file=sys.stderr)
        record["videos"][name] = {"width_px": info.width_px, "height_px": info.height_px,
                                  "frames": info.frame_count, "fps": info.fps, "bytes": video.stat().st_size,
                                  **decode_runs(video, args.repeat)}
    ratios = {name: v["pyav_over_opencv"] for name, v in record["videos"].items()}
    record["pyav_over_opencv"] = ratios
    record["targets"] = {"pyav_at_least_opencv_fps": all(r["frames_per_s"] >= 1.0 for r in ratios.values())}
    if not args.skip_track:
        print("tracking the 4K H.264 flight and its HEVC twin", file=sys.stderr)
        record["hevc_twin"] = track_twin(args.scratch.resolve(), videos)
    record["machine"]["load_average_at_end"] = list(__import__("os").getloadavg())
    record["git_head"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                                        text=True).stdout.strip()
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    summary = {name: {"opencv_fps": v["opencv"]["frames_per_s"], "pyav_fps": v["pyav"]["frames_per_s"],
                      "opencv_cpu_s": v["opencv"]["cpu_s"], "pyav_cpu_s": v["pyav"]["cpu_s"], **v["pyav_over_opencv"]}
               for name, v in record["videos"].items()}
    print(json.dumps({"decode": summary, "targets": record["targets"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
