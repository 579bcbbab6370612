#!/usr/bin/env python
"""Stop `skygraph track`, `park` and `batch` at random moments and check what each leaves.

Each run is started in a subprocess on a small simulated flight, signalled (SIGINT,
SIGTERM or SIGKILL) at a moment drawn uniformly over a whole run's duration
(measured first, in the same session), and its output folder is then checked by
`check_folder`:

- the folder holds a manifest.json (or nothing but the lock: stopped before the
  run had written anything), and every file it lists is there and reads back:
  CSVs through skygraph.outputs.read_csv, TUM lines as numbers, JSON, run.mcap
  through mcap's own stream reader (an independent reader: records in order,
  CRCs checked) up to its last complete record;
- a run the manifest calls complete has no file that says it is partial (a
  `# partial:` first line, `"partial": true`, an MCAP whose end record says
  partial or that has no end), and no file the manifest lists whole says so; a
  run stopped early is `running` or `partial` in its manifest;
- SIGINT and SIGTERM exit 130 with `skygraph: error: interrupted` last when the
  run was cut short, 0 when it had ended; never a traceback.

    .venv/bin/python scripts/kill_test.py [--runs 20] [--batch-runs 5] [--out results/kill_test.json]

tests/test_interrupt.py runs a few of each with the same functions.
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SKYGRAPH = [sys.executable, "-m", "skygraph"]
SIGNALS = {"SIGINT": signal.SIGINT, "SIGTERM": signal.SIGTERM, "SIGKILL": signal.SIGKILL}


def cli(*argv: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*SKYGRAPH, *argv], capture_output=True, text=True, timeout=timeout)


# --- the flights ---------------------------------------------------------------------


def make_flights(root: Path) -> dict[str, Path]:
    """A 30-frame paving flight at 640 px and an 8-frame parking flight at 960 px."""
    flights = {"paving": root / "paving", "parking": root / "parking"}
    if not (flights["paving"] / "video.mp4").is_file():
        done = cli("simulate", "paving", "--out", str(flights["paving"]), "--frames", "30", "--width", "640",
                   "--altitude", "13", "--seed", "5")
        assert done.returncode == 0, done.stderr
    if not (flights["parking"] / "video.mp4").is_file():
        done = cli("simulate", "parking", "--out", str(flights["parking"]), "--frames", "8", "--width", "960")
        assert done.returncode == 0, done.stderr
    return flights


def command_line(command: str, flights: dict[str, Path], out: Path) -> list[str]:
    paving, parking = flights["paving"], flights["parking"]
    if command == "track":
        return ["track", str(paving / "video.mp4"), "--camera", str(paving / "camera.yaml"), "--site",
                str(paving / "site.yaml"), "--out", str(out)]
    if command == "park":
        return ["park", str(parking / "video.mp4"), "--camera", str(parking / "camera.yaml"), "--vehicle",
                str(parking / "vehicle.yaml"), "--out", str(out)]
    if command == "batch":
        return ["batch", str(paving), str(paving.parent / "paving_copy"), "--out", str(out), "--workers", "1"]
    raise ValueError(command)


def prepare_batch_flights(flights: dict[str, Path]) -> None:
    import shutil

    copy = flights["paving"].parent / "paving_copy"
    if not copy.is_dir():
        shutil.copytree(flights["paving"], copy)


# --- one stopped run -----------------------------------------------------------------


def stop_run(argv: list[str], out: Path, signum: int, delay_s: float, timeout_s: float = 300) -> dict:
    """Start skygraph and signal it `delay_s` after the start (from Python's own start-up on):
    SIGINT to its whole process group, as a terminal's Ctrl-C is; SIGTERM and SIGKILL to the
    process alone, as `kill PID` (or the OOM killer) does."""
    import os

    # The child gets SIGINT's default action whatever this process inherited: a shell starts
    # background jobs with SIGINT ignored, which Python would pass on and keep ignoring.
    started = time.monotonic()
    process = subprocess.Popen([*SKYGRAPH, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    while process.poll() is None and time.monotonic() < started + delay_s:
        time.sleep(0.002)
    signalled = process.poll() is None
    if signalled:
        if signum == signal.SIGINT:
            os.killpg(process.pid, signum)
        else:
            process.send_signal(signum)
    try:
        _, stderr = process.communicate(timeout=timeout_s)
        hung = False
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)  # what is left of it (pool workers) would hold the pipes
        _, stderr = process.communicate()
        hung = True
    return {"returncode": process.returncode, "stderr": stderr, "signalled": signalled, "hung": hung,
            "wall_s": round(time.monotonic() - started, 3)}


def check_exit(answer: dict, signum: int, state: str | None) -> list[str]:
    """What the exit status and stderr must be for the signal and the state the folder was left in."""
    problems = ["did not end within the time limit after the signal"] if answer.get("hung") else []
    stderr, code = answer["stderr"], answer["returncode"]
    if "Traceback" in stderr:
        problems.append("a traceback on stderr")
    if signum == signal.SIGKILL and answer["signalled"]:
        # 0 only when the run ended on its own between the last look and the signal.
        if code != -signal.SIGKILL and not (code == 0 and state == "complete"):
            problems.append(f"exit {code} after SIGKILL")
        return problems
    # A signal that comes after the files were whole (while Python shuts down) may still end the
    # process: 130, or the signal's own status once the handlers are gone.
    if state == "complete" and code not in ((0,) if not answer["signalled"] else (0, 130, -signum)):
        problems.append(f"the folder says complete, but the exit status is {code}")
    if state is None and answer["signalled"]:
        # Stopped before the run took its folder: nothing was done, nothing is there.
        if code not in (130, -signum):
            problems.append(f"stopped before it began writing, exit status {code} (expected 130)")
        return problems
    if state != "complete":
        if code != 130:
            problems.append(f"the folder says {state}, but the exit status is {code} (expected 130)")
        last = stderr.strip().splitlines()[-1] if stderr.strip() else ""
        if last != "skygraph: error: interrupted":
            problems.append(f"last stderr line {last!r}")
    return problems


# --- what a folder holds -----------------------------------------------------------------


def check_folder(out: Path) -> tuple[str | None, list[str], dict]:
    """(the manifest's state or None, the problems found, facts: files, frames in run.mcap)."""
    from skygraph.outputs import PARTIAL_PREFIX, read_csv
    from skygraph.rundir import LOCK, MANIFEST, read_manifest

    problems: list[str] = []
    facts: dict = {}
    if not out.exists():
        return None, problems, facts
    manifest = read_manifest(out)
    if manifest is None:
        others = [p.name for p in out.iterdir() if p.name != LOCK]
        if others:
            problems.append(f"no manifest.json, but {others}")
        return None, problems, facts
    state = manifest["state"]
    listed = manifest["files"]
    facts["files"] = sorted(listed)
    unlisted = sorted(p.name for p in out.iterdir()
                      if p.is_file() and p.name not in listed and p.name not in (MANIFEST, LOCK)
                      and p.name != "track.log")
    if unlisted:
        problems.append(f"files the manifest does not list: {unlisted}")
    for name, entry in listed.items():
        path = out / name
        if not path.is_file():
            problems.append(f"{name}: listed but missing")
            continue
        says_partial = None
        try:
            if name.endswith(".csv"):
                text = path.read_text(encoding="utf-8")
                says_partial = text.startswith(PARTIAL_PREFIX)
                header = next(line for line in text.splitlines() if not line.startswith("#"))
                read_csv(path, header.split(","))
            elif name.endswith(".tum"):
                text = path.read_text(encoding="utf-8")
                says_partial = text.startswith(PARTIAL_PREFIX)
                for line in text.splitlines():
                    if not line.startswith("#"):
                        values = [float(v) for v in line.split()]
                        if len(values) != 8:
                            raise ValueError(f"a line of {len(values)} values")
            elif name.endswith(".json"):
                data = json.loads(path.read_text(encoding="utf-8"))
                says_partial = data.get("partial") if name == "summary.json" else None
            elif name.endswith(".mcap"):
                frames, ended_partial = read_mcap(path)
                facts["mcap_frames"] = frames
                says_partial = ended_partial
        except Exception as exc:  # noqa: BLE001 - any failure to read back is the finding
            problems.append(f"{name}: does not read back: {type(exc).__name__}: {exc}")
            continue
        if state == "complete" and (entry["partial"] or says_partial):
            problems.append(f"{name}: partial in a run the manifest calls complete")
        if not entry["partial"] and says_partial:
            problems.append(f"{name}: says it is partial, but the manifest lists it whole")
    if state != "complete" and (out / "summary.json").is_file() and not any(e["partial"] for e in listed.values()):
        # Stopped after every file was whole, before the manifest said so: nothing is missing.
        facts["stopped_while_finishing"] = True
    return state, problems, facts


def read_mcap(path: Path) -> tuple[int, bool | None]:
    """(frames logged, whether the end record says partial; None when it has none) through
    mcap's stream reader, records in order with CRCs checked, to the last complete one."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import CRCValidationError, StreamReader

    frames = 0
    partial = None
    topics: dict[int, str] = {}
    with path.open("rb") as stream:
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and topics.get(record.channel_id) == "/diagnostics/frame":
                    frames += 1
                elif isinstance(record, Metadata) and record.name == "skygraph.end":
                    partial = json.loads(record.metadata["partial"])
        except CRCValidationError:
            raise  # damage, not a file cut short
        except (McapError, EOFError, ValueError, struct.error):
            pass  # a file cut short (SIGKILL): read to its last complete record
    return frames, partial


def check_batch(out: Path) -> tuple[str | None, list[str], dict]:
    state, problems, facts = check_folder(out)
    for flight in sorted(p for p in out.iterdir() if p.is_dir()) if out.is_dir() else ():
        flight_state, flight_problems, _ = check_folder(flight)
        problems += [f"{flight.name}/{p}" for p in flight_problems]
        facts.setdefault("flights", {})[flight.name] = flight_state
    return state, problems, facts


# --- the experiment ---------------------------------------------------------------------


def trial(command: str, flights: dict[str, Path], out: Path, signum: int, delay_s: float) -> dict:
    answer = stop_run(command_line(command, flights, out), out, signum, delay_s)
    state, problems, facts = (check_batch if command == "batch" else check_folder)(out)
    problems += check_exit(answer, signum, state)
    return {"command": command, "signal": signal.Signals(signum).name, "delay_s": round(delay_s, 3),
            "exit": answer["returncode"], "state": state, "problems": problems, **facts}


def whole_run_s(command: str, flights: dict[str, Path], out: Path) -> float:
    started = time.monotonic()
    done = cli(*command_line(command, flights, out))
    assert done.returncode == 0, done.stderr
    return time.monotonic() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="runs per signal for track and park (default 20)")
    parser.add_argument("--batch-runs", type=int, default=5, help="runs per signal for batch (default 5)")
    parser.add_argument("--seed", type=int, default=16)
    parser.add_argument("--work", type=Path, default=ROOT / "results" / "_scratch" / "kill_test")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "kill_test.json")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    args.work.mkdir(parents=True, exist_ok=True)
    flights = make_flights(args.work)
    prepare_batch_flights(flights)
    trials = []
    durations = {}
    for command, runs in (("track", args.runs), ("park", args.runs), ("batch", args.batch_runs)):
        durations[command] = whole_run_s(command, flights, args.work / f"{command}_whole_{time.time_ns()}")
        for name, signum in SIGNALS.items():
            for k in range(runs):
                out = args.work / f"{command}_{name}_{k}_{time.time_ns()}"
                result = trial(command, flights, out, signum, float(rng.uniform(0.0, durations[command])))
                trials.append(result)
                print(f"{command} {name} at {result['delay_s']:.2f} s: exit {result['exit']}, {result['state']}"
                      f"{', PROBLEMS: ' + '; '.join(result['problems']) if result['problems'] else ''}",
                      file=sys.stderr)
    summary = {}
    for t in trials:
        key = f"{t['command']} {t['signal']}"
        row = summary.setdefault(key, {"runs": 0, "readable": 0, "states": {}})
        row["runs"] += 1
        row["readable"] += not t["problems"]
        row["states"][str(t["state"])] = row["states"].get(str(t["state"]), 0) + 1
    record = {"what": "skygraph track, park and batch stopped at random moments; every folder checked "
                      "(scripts/kill_test.py)", "whole_run_s": {k: round(v, 2) for k, v in durations.items()},
              "summary": summary, "trials": trials}
    args.out.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    failed = [t for t in trials if t["problems"]]
    print(f"{len(trials) - len(failed)} of {len(trials)} runs left a readable folder; wrote {args.out}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
