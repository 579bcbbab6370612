#!/usr/bin/env python
"""Every bad input of the hardening suite, run through the CLI, and how each was answered.

The cases live here, once: tests/test_bad_input.py runs them and pins the expected
answer of each, and this script writes results/bad_inputs.json from the same run:

    .venv/bin/python scripts/bad_input_report.py [--out results/bad_inputs.json]

A case is a command line built on a tiny simulated flight (8 frames at 640 px,
with its GNSS rover log and DJI SRT telemetry) and one damaged file, option or
fault (an output folder that holds the inputs, a held lock, a full disk, ...).
It is answered by an error (exit 2, last stderr line `skygraph: error: FILE: ...`
naming the file) or, where the input is recoverable, a warning with a count and
an exit 0. Each command runs in this process through skygraph.cli.main, so any
exception that escapes it is a traceback, recorded as a crash (the few cases
about what reaches the process's own stderr run `python -m skygraph` instead).

Every case also checksums every file under the fixtures and its own folder
before and after the run: nothing outside the case's output (--out, --export)
may change, appear or disappear, an input named on the command line never
changes even inside --out, and a refused run (an error) leaves the files already
in its --out as they were.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, ContextManager

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: Flight of the fixtures: small and quick, but every frame has a camera and the roller.
FLIGHT_FRAMES = 8
FLIGHT_ARGS = ["--frames", str(FLIGHT_FRAMES), "--width", "640", "--altitude", "13", "--gps", "nmea", "--gps-rate", "25",
               "--srt", "--seed", "3"]
#: UTC of the simulated flight's first frame (skygraph simulate's fixed start).
VIDEO_START = "2024-06-12T09:30:00.387Z"
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


@dataclass(frozen=True)
class Fixtures:
    """The good files every case starts from (never modified by a case)."""

    root: Path
    flight: Path
    """simulate paving output: video.mp4, camera.yaml, site.yaml, gps/roller1.nmea, video.SRT, truth/."""
    tracked: Path
    """A pnp track of the flight (for evaluate, replay, report)."""
    gps_csv: Path
    """The rover log of roller1 as CSV."""
    avi: Path
    """The flight as MJPEG AVI (every frame its own JPEG, so one can be corrupted alone)."""
    frame_png: Path
    """Frame 0 as a PNG."""
    tracked_avi: Path
    """A pnp track of the AVI (the reference of the corrupt-frame cases)."""

    @property
    def video(self) -> Path:
        return self.flight / "video.mp4"

    @property
    def camera(self) -> Path:
        return self.flight / "camera.yaml"

    @property
    def site(self) -> Path:
        return self.flight / "site.yaml"

    @property
    def nmea(self) -> Path:
        return self.flight / "gps" / "roller1.nmea"

    @property
    def srt(self) -> Path:
        return self.flight / "video.SRT"


@dataclass(frozen=True)
class Case:
    name: str
    command: str
    file_type: str
    """What is damaged: camera.yaml, site.yaml, video, NMEA, option, ..."""
    problem: str
    build: Callable[[Fixtures, Path], tuple[list[str], str]]
    """(argv after the command, the text the answer must name: the file or option)."""
    expect: str = "error"
    """error: exit 2 and a one-line error naming the file; warning: exit 0 and a warning;
    ok: exit 0 (warnings or not); either: an error or a warning, whichever, holding the fragments."""
    fragments: tuple[str, ...] = ()
    """Text the error line (or, for a warning, one warning line) must hold."""
    needs_non_root: bool = False
    """chmod 000 blocks nothing for root: such a case is skipped there."""
    check: Callable[[Fixtures, Path], list[str]] | None = None
    """What is wrong with the result (given the case's directory; empty when it is right):
    for a recoverable input the result from the rest of it, for an error what it must
    not have done first (e.g. read the video)."""
    one_of: tuple[str, ...] = ()
    """The error line must hold at least one of these (e.g. any of the inputs an --out holds)."""
    absent: tuple[str, ...] = ()
    """Text that must be in neither stderr nor any file the run wrote (a foreign file's content)."""
    exit_codes: tuple[int, ...] = (2,)
    """Exit statuses an error may have (1 is a failure after partial output)."""
    during: Callable[[Fixtures, Path], ContextManager] | None = None
    """A fault held while the command runs (a lock another run holds, a full disk, ...)."""
    runner: str = "cli"
    """cli: skygraph.cli.main in this process; process: `python -m skygraph` (for what reaches
    the real stderr, libav's lines included); scripts/NAME.py: that script in a process."""
    only_own_lines: bool = False
    """stderr must hold only skygraph's own lines: none of libav's (`[h264 @ 0x...] ...`) or
    OpenCV's log (`[ WARN:0@...`)."""
    out_options: tuple[str, ...] = ("--out", "--export")
    """Options whose value is where the run may write (a file or a folder)."""


@dataclass(frozen=True)
class Answer:
    exit_code: int
    stderr: str
    stdout: str
    crashed: bool
    seconds: float
    touched: tuple[str, ...] = ()
    """Files outside the run's output that it changed, added or removed (and inputs it changed)."""

    @property
    def last_line(self) -> str:
        lines = self.stderr.strip().splitlines()
        return lines[-1] if lines else ""

    @property
    def warnings(self) -> list[str]:
        return [line for line in self.stderr.splitlines() if line.startswith("skygraph: warning: ")]

    @property
    def kind(self) -> str:
        if self.crashed or "Traceback" in self.stderr:
            return "crash"
        if self.exit_code == 2 and self.last_line.startswith("skygraph: error: "):
            return "error"
        if self.exit_code == 0:
            return "warning" if self.warnings else "ok"
        return f"exit {self.exit_code}"


# --- fixtures ---------------------------------------------------------------


def build_fixtures(root: Path) -> Fixtures:
    import cv2

    from skygraph.datasets.gps import load_nmea
    from skygraph.datasets.gps_writers import write_gps_csv
    from skygraph.pipelines import TrackRequest, run_track

    root.mkdir(parents=True, exist_ok=True)
    flight = root / "flight"
    answer = run_cli(["simulate", "paving", "--out", str(flight), *FLIGHT_ARGS])
    if answer.exit_code != 0:
        raise RuntimeError(f"simulate failed: {answer.stderr}")
    tracked = root / "tracked"
    run_track(TrackRequest(video=flight / "video.mp4", camera=flight / "camera.yaml", site=flight / "site.yaml",
                           out=tracked, method="pnp", report=False))
    gps_csv = root / "roller1.csv"
    write_gps_csv(gps_csv, load_nmea(flight / "gps" / "roller1.nmea"))
    avi = root / "flight.avi"
    capture = cv2.VideoCapture(str(flight / "video.mp4"))
    writer = None
    ok, image = capture.read()
    frame_png = root / "frame0.png"
    cv2.imwrite(str(frame_png), image)
    while ok:
        if writer is None:
            writer = cv2.VideoWriter(str(avi), cv2.VideoWriter_fourcc(*"MJPG"), 25.0,
                                     (image.shape[1], image.shape[0]))
        writer.write(image)
        ok, image = capture.read()
    writer.release()
    capture.release()
    tracked_avi = root / "tracked_avi"
    run_track(TrackRequest(video=avi, camera=flight / "camera.yaml", site=flight / "site.yaml", out=tracked_avi,
                           method="pnp", report=False))
    # Shared by every case: read-only, so a case that writes into them fails loudly (for
    # a non-root run; the checksums of run_case catch it for root too). A case that
    # damages a fixture damages its own copy (copy_tree).
    for top, _, names in os.walk(root):
        for name in names:
            (Path(top) / name).chmod(0o444)
    return Fixtures(root, flight, tracked, gps_csv, avi, frame_png, tracked_avi)


def copy_tree(source: Path, target: Path) -> Path:
    """A writable copy of a fixture folder (the fixtures' files are read-only)."""
    shutil.copytree(source, target, copy_function=shutil.copyfile)
    return target


# --- running ----------------------------------------------------------------


def run_cli(argv: list[str]) -> Answer:
    """skygraph.cli.main in this process, its stdout and stderr captured."""
    from skygraph.cli import main

    out, err = io.StringIO(), io.StringIO()
    started = time.perf_counter()
    crashed = False
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code if isinstance(exc.code, int) else 2
        except BaseException:  # noqa: BLE001 - a traceback is what the suite looks for
            traceback.print_exc(file=err)
            crashed, code = True, 1
    return Answer(int(code or 0), err.getvalue(), out.getvalue(), crashed, time.perf_counter() - started)


def run_process(argv: list[str], cwd: Path, script: str | None = None) -> Answer:
    """`python -m skygraph ARGV` (or `python SCRIPT ARGV`) in a process of its own."""
    command = [sys.executable, str(ROOT / script)] if script else [sys.executable, "-m", "skygraph"]
    started = time.perf_counter()
    done = subprocess.run([*command, *argv], capture_output=True, text=True, errors="replace", cwd=cwd,
                          timeout=600)
    return Answer(done.returncode, done.stderr, done.stdout, False, time.perf_counter() - started)


def file_checksums(roots: list[Path]) -> dict[str, str]:
    """sha256 of every file under `roots` (a root may be a file itself), by path."""
    sums = {}
    for root in roots:
        paths = [root] if root.is_file() else [Path(top) / name for top, _, names in os.walk(root)
                                                for name in names]
        for path in paths:
            try:
                sums[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as exc:  # unreadable on purpose (chmod 000 for a non-root run), a dangling link
                sums[str(path)] = f"unreadable: {exc.strerror}"
    return sums


def _option_paths(argv: list[str], options: tuple[str, ...]) -> list[Path]:
    return [Path(argv[i + 1]) for i, a in enumerate(argv[:-1]) if a in options]


def output_paths(case: Case, argv: list[str]) -> list[Path]:
    """Where the run may write: its --out / --export (evaluate: ESTIMATE_DIR/metrics.json)."""
    outs = _option_paths(argv, case.out_options)
    if case.command == "evaluate":
        outs += [p / "metrics.json" for p in _option_paths(argv, ("--estimate",))]
    return outs


def input_files(argv: list[str]) -> list[Path]:
    """The files named on the command line (`TARGET=FILE` values included) that exist."""
    found = []
    for arg in argv:
        for text in (arg, arg.partition("=")[2]):
            with contextlib.suppress(OSError):  # a name too long for the OS is no file
                if text and Path(text).is_file():
                    found.append(Path(text))
    return found


def _within(path: str, folder: Path) -> bool:
    return path == str(folder) or path.startswith(str(folder) + os.sep)


def touched_files(case: Case, before: dict[str, str], after: dict[str, str], outs: list[Path],
                  inputs: list[Path]) -> list[str]:
    """What the run changed that it must not: anything outside `outs`, an input anywhere,
    and for a refused run (an error) any file already in `outs` before it."""
    protected = {str(p) for p in inputs}
    touched = []
    for path in sorted(set(before) | set(after)):
        if before.get(path) == after.get(path):
            continue
        how = "added" if path not in before else "removed" if path not in after else "changed"
        in_out = any(_within(path, out) for out in outs)
        if path in protected or not in_out or (case.expect == "error" and how != "added"):
            touched.append(f"{path} {how}")
    return touched


def run_case(case: Case, fixtures: Fixtures, work: Path) -> tuple[Answer, str]:
    """The case built in `work` and run, with the files it touched outside its output."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    argv, named = case.build(fixtures, work)
    outs, inputs = output_paths(case, argv), input_files(argv)
    roots = [fixtures.root, work, *(p for p in inputs if not any(_within(str(p), r) for r in (fixtures.root, work)))]
    before = file_checksums(roots)
    with case.during(fixtures, work) if case.during else contextlib.nullcontext():
        if case.runner == "cli":
            answer = run_cli([case.command, *argv])
        elif case.runner == "process":
            answer = run_process([case.command, *argv], work)
        else:
            answer = run_process(argv, work, script=case.runner)
    touched = touched_files(case, before, file_checksums(roots), outs, inputs)
    return replace(answer, touched=tuple(touched)), named


def judge(case: Case, answer: Answer, named: str, fixtures: Fixtures, work: Path) -> list[str]:
    """What is wrong with the answer (empty when it is the expected one)."""
    problems = []
    if answer.kind == "crash":
        problems.append("traceback")
    expect = case.expect
    if expect == "either":
        expect = "error" if answer.exit_code != 0 else "warning"
    if expect == "error":
        is_error = (answer.exit_code in case.exit_codes and answer.last_line.startswith("skygraph: error: ")
                    and "Traceback" not in answer.stderr)
        if not is_error:
            codes = " or ".join(str(c) for c in case.exit_codes)
            problems.append(f"expected exit {codes} and a one-line error, got {answer.kind}")
        elif named not in answer.last_line:
            problems.append(f"the error does not name {named!r}")
        problems += [f"the error lacks {f!r}" for f in case.fragments if f not in answer.last_line]
        if case.one_of and not any(f in answer.last_line for f in case.one_of):
            problems.append(f"the error names none of {list(case.one_of)}")
        if case.check is not None and is_error:
            problems += case.check(fixtures, work)
    elif expect == "ok":
        if answer.kind not in ("ok", "warning"):
            problems.append(f"expected exit 0, got {answer.kind}")
        elif case.check is not None:
            problems += case.check(fixtures, work)
    else:
        if answer.kind != "warning":
            problems.append(f"expected exit 0 with a warning, got {answer.kind}")
        for fragment in case.fragments:
            if not any(fragment in line for line in answer.warnings):
                problems.append(f"no warning holds {fragment!r}")
        if case.check is not None and answer.kind == "warning":
            problems += case.check(fixtures, work)
    if case.only_own_lines:
        foreign = [line for line in answer.stderr.splitlines() if LIBRARY_LINE.match(line)]
        if foreign:
            problems.append(f"{len(foreign)} stderr line(s) not skygraph's own, the first {foreign[0][:120]!r}")
    for text in case.absent:
        if text in answer.stderr:
            problems.append(f"stderr holds {text!r}")
        problems += [f"{path} holds {text!r}" for path in _files_holding(work, text)]
    problems += [f"outside its output: {t}" for t in answer.touched]
    return problems


#: A line that a library printed to the process's stderr: libav's `[mov,mp4,m4a @ 0x5581...]`
#: and OpenCV's `[ WARN:0@0.012] ...` / `[ERROR:0@...]`.
LIBRARY_LINE = re.compile(r"^\s*\[(\S+ @ 0x[0-9a-f]+|\s*(WARN|ERROR|INFO)\b)")


def _files_holding(folder: Path, text: str) -> list[str]:
    """The files under `folder` that hold `text`, besides the case's own inputs (named *.input)."""
    data = text.encode()
    return [str(p) for p in sorted(folder.rglob("*")) if p.is_file() and ".input" not in p.name
            and data in p.read_bytes()]


# --- helpers to build cases --------------------------------------------------


def _write(path: Path, text: str | bytes) -> Path:
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def _unreadable(path: Path, text: str = "x: 1\n") -> Path:
    _write(path, text)
    path.chmod(0)
    return path


def _track(fx: Fixtures, d: Path, *, video=None, camera=None, site=None, out=None, extra=()) -> list[str]:
    # pnp unless a case asks for more: per-frame, so a damaged video's rows can be
    # compared exactly with the undamaged run's (a later --method in `extra` wins).
    return [str(video or fx.video), "--camera", str(camera or fx.camera), "--site", str(site or fx.site),
            "--out", str(out or d / "out"), "--no-report", "--method", "pnp", *extra]


def _site_with(fx: Fixtures, d: Path, old: str, new: str, count: int = 1) -> Path:
    """site.yaml with `old` replaced; `old` starting with `re:` is a regular expression."""
    import re

    text = fx.site.read_text()
    if old.startswith("re:"):
        changed = re.sub(old[3:], new, text, count=count)
    else:
        changed = text.replace(old, new, count)
    if changed == text:
        raise ValueError(f"{old!r} is not in the fixture's site.yaml")
    return _write(d / "site.yaml", changed)


def _camera_with(fx: Fixtures, d: Path, old: str, new: str) -> Path:
    text = fx.camera.read_text()
    if old not in text:
        raise ValueError(f"{old!r} is not in the fixture's camera.yaml")
    return _write(d / "camera.yaml", text.replace(old, new, 1))


def _site_case(name: str, problem: str, edit: Callable[[Fixtures, Path], Path], *fragments: str,
               expect: str = "error") -> Case:
    def build(fx, d):
        site = edit(fx, d)
        return _track(fx, d, site=site), str(site)

    return Case(name, "track", "site.yaml", problem, build, expect, fragments)


def _camera_case(name: str, problem: str, edit: Callable[[Fixtures, Path], Path], *fragments: str) -> Case:
    def build(fx, d):
        camera = edit(fx, d)
        return _track(fx, d, camera=camera), str(camera)

    return Case(name, "track", "camera.yaml", problem, build, "error", fragments)


def _video_case(name: str, problem: str, edit: Callable[[Fixtures, Path], Path], *fragments: str,
                expect: str = "error", command: str = "track", needs_non_root: bool = False) -> Case:
    def build(fx, d):
        video = edit(fx, d)
        if command == "track":
            return _track(fx, d, video=video), str(video)
        if command == "park":
            return _park(fx, d, video=video), str(video)
        if command == "detect":
            return [str(video), "--dictionary", "DICT_6X6_250", "--out", str(d / "out.jsonl")], str(video)
        return ["--video", str(video), "--chessboard", "9x6", "--square", "0.02", "--out",
                str(d / "camera.yaml")], str(video)

    return Case(name, command, "video", problem, build, expect, fragments, needs_non_root)


def _cut(fraction: float) -> Callable[[Fixtures, Path], Path]:
    def edit(fx, d):
        data = fx.video.read_bytes()
        return _write(d / "video.mp4", data[: int(len(data) * fraction)])

    return edit


def _zero_frames(fx: Fixtures, d: Path) -> Path:
    """An MP4 whose video track holds no frame (ffmpeg -frames:v 0)."""
    import subprocess

    path = d / "zero.mp4"
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(fx.video), "-frames:v", "0", str(path)], check=True)
    return path


def _corrupt_avi_frame(fx: Fixtures, d: Path, frame: int = 3) -> Path:
    """The AVI with one frame's JPEG payload zeroed: the decoder fails on that frame alone."""
    data = bytearray(fx.avi.read_bytes())
    start, size = avi_frame_chunks(bytes(data))[frame]
    data[start + 8: start + 8 + size] = bytes(size)
    return _write(d / "corrupt.avi", bytes(data))


def avi_frame_chunks(data: bytes) -> list[tuple[int, int]]:
    """(offset of the chunk header, payload size) of every `00dc` video chunk, in order."""
    chunks, at = [], data.find(b"movi")
    while True:
        at = data.find(b"00dc", at + 4)
        if at < 0:
            return chunks
        size = int.from_bytes(data[at + 4: at + 8], "little")
        if size > 1000:  # the idx1 index repeats the tag with small records
            chunks.append((at, size))
            at += 8 + size - 4


def _park(fx: Fixtures, d: Path, *, video=None, camera=None, vehicle=None, extra=()) -> list[str]:
    return [str(video or fx.video), "--camera", str(camera or fx.camera), "--vehicle",
            str(vehicle or _good_vehicle(d)), "--out", str(d / "out"), *extra]


GOOD_VEHICLE = """dictionary: DICT_6X6_250
marker_id: 7
marker_size: 0.40
marker_height: 1.45
length: 4.70
width: 1.85
rear_overhang: 0.95
marker_offset: [1.30, 0.0]
"""


def _good_vehicle(d: Path) -> Path:
    return _write(d / "good_vehicle.yaml", GOOD_VEHICLE)


def _vehicle_case(name: str, problem: str, text: str | Callable[[Path], Path], *fragments: str) -> Case:
    def build(fx, d):
        vehicle = text(d) if callable(text) else _write(d / "vehicle.yaml", text)
        return _park(fx, d, vehicle=vehicle), str(vehicle)

    return Case(name, "park", "vehicle.yaml", problem, build, "error", fragments)


def _log_case(name: str, file_type: str, problem: str, edit: Callable[[Fixtures, Path], Path], *fragments: str,
              expect: str = "error", option: str = "--gps", needs_non_root: bool = False) -> Case:
    def build(fx, d):
        path = edit(fx, d)
        value = f"roller1={path}" if option == "--gps" else str(path)
        # The simulated logs are in UTC: --video-start puts them on video time.
        return _track(fx, d, extra=["--method", "smoother", "--homography", "off", "--video-start", VIDEO_START,
                                    option, value]), str(path)

    return Case(name, "track", file_type, problem, build, expect, fragments, needs_non_root)


def _nmea_lines(fx: Fixtures, change: Callable[[list[str]], list[str]], d: Path, name="roller1.nmea") -> Path:
    lines = fx.nmea.read_text().splitlines()
    return _write(d / name, "\n".join(change(lines)) + "\n")


def _srt_blocks(fx: Fixtures, change: Callable[[list[str]], list[str]], d: Path) -> Path:
    blocks = fx.srt.read_text().strip().split("\n\n")
    return _write(d / "video.SRT", "\n\n".join(change(blocks)) + "\n")


def _garble(line: str) -> str:
    return line[: len(line) // 2] + "#~garbage~#" + line[len(line) // 2 + 5:]


def _swap(items: list[str], i: int, j: int) -> list[str]:
    items = list(items)
    items[i], items[j] = items[j], items[i]
    return items


def _option_case(name: str, command: str, argv: Callable[[Fixtures, Path], list[str]], option: str, problem: str,
                 *fragments: str) -> Case:
    return Case(name, command, "option", problem, lambda fx, d: (argv(fx, d), option), "error", fragments)


def _estimate_dir(fx: Fixtures, d: Path, name: str, text: str | None) -> Path:
    """A copy of the tracked run with one file replaced (None: removed)."""
    out = copy_tree(fx.tracked, d / "estimate")
    if text is None:
        (out / name).unlink()
    else:
        _write(out / name, text)
    return out


def _truth_dir(fx: Fixtures, d: Path, name: str, text: str) -> Path:
    out = copy_tree(fx.flight / "truth", d / "truth")
    _write(out / name, text)
    return out


def _first_feature(fx: Fixtures) -> str:
    """The text of site.yaml's first feature marker entry (`- id: N\\n  position: [...]\\n  sigma: ...`)."""
    text = fx.site.read_text()
    start = text.index("- id:")
    return text[start: text.index("- id:", start + 1)]


# --- checks of the results from the rest of a recoverable input ---------------


def _camera_rows(path: Path) -> dict[int, str]:
    lines = path.read_text().splitlines()[1:]
    return {int(line.split(",")[1]): line for line in lines}


def _same_cameras(reference: Callable[[Fixtures], Path], frames: list[int]) -> Callable[[Fixtures, Path], list[str]]:
    """camera.csv holds exactly `frames`, each row as the undamaged video's track has it."""
    def check(fx, d):
        got = _camera_rows(d / "out" / "camera.csv")
        want = {f: row for f, row in _camera_rows(reference(fx) / "camera.csv").items() if f in frames}
        if sorted(got) != sorted(want):
            return [f"camera.csv has frames {sorted(got)}, expected {sorted(want)}"]
        differ = [f for f in got if got[f] != want[f]]
        return [f"camera.csv rows of frames {differ} differ from the undamaged video's"] if differ else []

    return check


def _aid_fixes(kind: str, expected: int) -> Callable[[Fixtures, Path], list[str]]:
    """summary.json: the log kept `expected` fixes and every one was joined to a frame."""
    def check(fx, d):
        aids = json.loads((d / "out" / "summary.json").read_text()).get("aids", {})
        record = aids.get("gps", {}).get("roller1") if kind == "gps" else aids.get("telemetry")
        if record is None:
            return [f"summary.json has no {kind} aid"]
        if (record["fixes"], record["joined"]) != (expected, expected):
            return [f"{kind}: {record['fixes']} fixes, {record['joined']} joined, expected {expected} and {expected}"]
        return []

    return check


def _truncated_prefix(fx: Fixtures, d: Path) -> list[str]:
    """camera.csv holds a proper prefix of the frames, each row as the whole video's track has it."""
    got = _camera_rows(d / "out" / "camera.csv")
    n = json.loads((d / "out" / "summary.json").read_text())["frames_read"]
    if not 0 < n < FLIGHT_FRAMES:
        return [f"frames_read {n}: expected a part of the {FLIGHT_FRAMES} frames"]
    return _same_cameras(lambda fx: fx.tracked, list(range(n)))(fx, d)


def _detected_frames(frames: list[int]) -> Callable[[Fixtures, Path], list[str]]:
    def check(fx, d):
        got = [json.loads(line)["frame"] for line in (d / "out.jsonl").read_text().splitlines()]
        return [] if got == frames else [f"out.jsonl has frames {got}, expected {frames}"]

    return check


# --- the cases ----------------------------------------------------------------


def _cases() -> list[Case]:
    cases: list[Case] = []
    add = cases.append

    # camera.yaml
    for name, problem, edit, fragments in [
        ("camera_empty", "empty file", lambda fx, d: _write(d / "camera.yaml", ""), ()),
        ("camera_directory", "a directory", lambda fx, d: (d / "camera.yaml").mkdir() or d / "camera.yaml", ()),
        ("camera_png", "an image, not YAML", lambda fx, d: _write(d / "camera.yaml", fx.frame_png.read_bytes()), ()),
        ("camera_plain_yaml_list", "a YAML list", lambda fx, d: _write(d / "camera.yaml", "- 1\n- 2\n"), ()),
        ("camera_matrix_2x3", "camera_matrix of 2x3",
         lambda fx, d: _camera_with(fx, d, "rows: 3\n   cols: 3", "rows: 2\n   cols: 3").parent / "camera.yaml", ()),
        ("camera_focal_nan", "fx NaN", lambda fx, d: _camera_with(fx, d, "data: [ 407.76271201672699,", "data: [ .Nan,"), ()),
        ("camera_focal_negative", "fx negative", lambda fx, d: _camera_with(fx, d, "data: [ 407.", "data: [ -407."), ()),
        ("camera_width_text", "image_width not a number",
         lambda fx, d: _camera_with(fx, d, "image_width: 640", "image_width: wide"), ()),
        ("camera_width_zero", "image_width 0", lambda fx, d: _camera_with(fx, d, "image_width: 640", "image_width: 0"), ()),
        ("camera_distortion_3", "3 distortion coefficients",
         lambda fx, d: _camera_with(fx, d, "cols: 5\n   dt: d\n   data: [ -0.10199999999999999, 0.051999999999999998,",
                                    "cols: 3\n   dt: d\n   data: [ -0.10199999999999999,"), ()),
        ("camera_size_mismatch", "image size differs from the video's",
         lambda fx, d: _camera_with(fx, d, "image_width: 640", "image_width: 1280"), ("does not match the video",)),
    ]:
        add(_camera_case(name, problem, edit, *fragments))
    add(Case("camera_unreadable", "track", "camera.yaml", "unreadable (chmod 000)",
             lambda fx, d: (_track(fx, d, camera=_unreadable(d / "camera.yaml", fx.camera.read_text())),
                            str(d / "camera.yaml")), needs_non_root=True))

    # site.yaml
    first = "- id: 10\n"
    for name, problem, edit, fragments, expect in [
        ("site_empty", "empty file", lambda fx, d: _write(d / "site.yaml", ""), ("empty",), "error"),
        ("site_directory", "a directory", lambda fx, d: (d / "site.yaml").mkdir() or d / "site.yaml", (), "error"),
        ("site_binary", "binary, not YAML", lambda fx, d: _write(d / "site.yaml", b"\x89PNG\r\n\x1a\n\x00\x00\xff"), (),
         "error"),
        ("site_scalar", "a YAML scalar", lambda fx, d: _write(d / "site.yaml", "just text\n"), ("mapping",), "error"),
        ("site_no_dictionary", "dictionary missing",
         lambda fx, d: _site_with(fx, d, "dictionary: DICT_6X6_250\n", ""), ("dictionary",), "error"),
        ("site_dictionary_number", "dictionary a number",
         lambda fx, d: _site_with(fx, d, "dictionary: DICT_6X6_250", "dictionary: 250"), ("dictionary",), "error"),
        ("site_marker_size_absurd", "marker_size 1e9 m",
         lambda fx, d: _site_with(fx, d, "marker_size: 0.5", "marker_size: 1.0e+9"), ("marker_size",), "error"),
        ("site_marker_size_inf", "marker_size .inf",
         lambda fx, d: _site_with(fx, d, "marker_size: 0.5", "marker_size: .inf"), ("marker_size",), "error"),
        ("site_position_nan", "feature position NaN",
         lambda fx, d: _site_with(fx, d, r"re:position: \[[-0-9.]+", "position: [.nan"), ("position",), "error"),
        ("site_position_absurd", "feature position 1e12 m",
         lambda fx, d: _site_with(fx, d, r"re:position: \[[-0-9.]+", "position: [1.0e+12"), ("position",), "error"),
        ("site_position_text", "feature position a string",
         lambda fx, d: _site_with(fx, d, r"re:position: \[[^]]*\]", "position: here"),
         ("position",), "error"),
        ("site_feature_id_text", "feature id a string", lambda fx, d: _site_with(fx, d, "id: 10", "id: ten"),
         ("id",), "error"),
        ("site_feature_id_out_of_dictionary", "feature id beyond the dictionary (DICT_6X6_250 has 250)",
         lambda fx, d: _site_with(fx, d, "id: 10", "id: 900"), ("id",), "error"),
        ("site_feature_id_negative", "feature id negative", lambda fx, d: _site_with(fx, d, "id: 10", "id: -1"),
         ("id",), "error"),
        ("site_sigma_nan", "survey sigma NaN", lambda fx, d: _site_with(fx, d, "sigma: 0.05", "sigma: .nan"),
         ("sigma",), "error"),
        ("site_features_not_list", "feature_markers a mapping",
         lambda fx, d: _write(d / "site.yaml", fx.site.read_text().split("feature_markers:")[0]
                              + "feature_markers: {id: 10}\n"), ("feature_markers",), "error"),
        ("site_feature_no_position", "a feature marker without position",
         lambda fx, d: _site_with(fx, d, r"re:  position: \[[^]]*\]\n", ""), ("position",),
         "error"),
        ("site_target_same_id_as_feature", "a target's marker id is a feature marker's",
         lambda fx, d: _site_with(fx, d, "marker_id: 0", "marker_id: 10"), ("marker_id",), "error"),
        ("site_target_duplicate_name", "two targets with one name",
         lambda fx, d: _write(d / "site.yaml", fx.site.read_text().replace(
             "targets:\n", "targets:\n- {name: roller1, marker_id: 5, marker_height: 1.0}\n")), ("name",), "error"),
        ("site_target_height_absurd", "marker_height 1e6 m",
         lambda fx, d: _site_with(fx, d, "marker_height: 1.1", "marker_height: 1.0e+6"), ("marker_height",), "error"),
        ("site_target_height_nan", "marker_height NaN",
         lambda fx, d: _site_with(fx, d, "marker_height: 1.1", "marker_height: .nan"), ("marker_height",), "error"),
        ("site_working_width_negative", "working_width negative",
         lambda fx, d: _site_with(fx, d, "working_width: 2.0", "working_width: -2.0"), ("working_width",), "error"),
        ("site_targets_not_list", "targets a string",
         lambda fx, d: _write(d / "site.yaml", fx.site.read_text().split("targets:")[0] + "targets: roller\n"
                              + "origin: [52.23631, 6.86102, 85.0]\n"), ("targets",), "error"),
        ("site_origin_two_numbers", "origin of 2 numbers",
         lambda fx, d: _site_with(fx, d, "origin: [52.23631, 6.86102, 85.0]", "origin: [52.23631, 6.86102]"),
         ("origin",), "error"),
        ("site_origin_latitude_absurd", "origin latitude 152",
         lambda fx, d: _site_with(fx, d, "origin: [52.23631", "origin: [152.23631"), ("origin",), "error"),
        ("site_wgs84_feature_not_degrees", "wgs84 site with positions in metres (not lat/lon)",
         lambda fx, d: _site_with(fx, d, "frame: enu", "frame: wgs84"), ("position",), "error"),
        ("site_too_few_features", "two feature markers (PnP needs 4)",
         lambda fx, d: _write(d / "site.yaml", _keep_features(fx, 2)), ("feature marker(s)",), "warning"),
        ("site_collinear_features", "feature markers along one line",
         lambda fx, d: _write(d / "site.yaml", _collinear_features(fx)), ("collinear",), "warning"),
        ("site_unknown_field", "a misspelt top-level field",
         lambda fx, d: _site_with(fx, d, "marker_size: 0.5", "marker_size: 0.5\nmarker_sise: 0.6"),
         ("marker_sise",), "warning"),
    ]:
        add(_site_case(name, problem, edit, *fragments, expect=expect))
    add(Case("site_unreadable", "track", "site.yaml", "unreadable (chmod 000)",
             lambda fx, d: (_track(fx, d, site=_unreadable(d / "site.yaml", fx.site.read_text())),
                            str(d / "site.yaml")), needs_non_root=True))

    # video
    for name, problem, edit, fragments, expect, command in [
        ("video_empty", "empty file", lambda fx, d: _write(d / "video.mp4", b""), (), "error", "track"),
        ("video_directory", "a directory", lambda fx, d: (d / "video.mp4").mkdir() or d / "video.mp4", (), "error",
         "track"),
        ("video_yaml", "a YAML file named .mp4", lambda fx, d: _write(d / "video.mp4", fx.site.read_text()), (),
         "error", "track"),
        ("video_header_only", "cut after its first kilobyte", _cut(0.012), (), "error", "track"),
        ("video_zero_frames", "a video track without frames", _zero_frames, (), "error", "track"),
        ("video_truncated", "truncated mid-stream (a dead battery)", _cut(0.93), ("truncated",), "warning", "track"),
        ("video_corrupt_frame", "one corrupt frame in the middle", _corrupt_avi_frame,
         ("1 corrupt frame(s)", "frame 3"), "warning", "track"),
        ("detect_video_corrupt_frame", "one corrupt frame in the middle", _corrupt_avi_frame, ("1 corrupt frame(s)",),
         "warning", "detect"),
        ("detect_video_zero_frames", "a video track without frames", _zero_frames, (), "error", "detect"),
        ("detect_video_truncated", "truncated mid-stream", _cut(0.93), ("truncated",), "warning", "detect"),
        ("park_video_zero_frames", "a video track without frames", _zero_frames, (), "error", "park"),
        ("park_video_empty", "empty file", lambda fx, d: _write(d / "video.mp4", b""), (), "error", "park"),
        ("calibrate_video_zero_frames", "a video track without frames", _zero_frames, (), "error", "calibrate"),
        ("calibrate_video_text", "a text file named .mp4", lambda fx, d: _write(d / "video.mp4", "not a video\n"), (),
         "error", "calibrate"),
    ]:
        add(_video_case(name, problem, edit, *fragments, expect=expect, command=command))
    add(_video_case("video_unreadable", "unreadable (chmod 000)",
                    lambda fx, d: _unreadable(d / "video.mp4", "x"), needs_non_root=True))

    # GNSS rover logs (--gps) and DJI telemetry (--telemetry)
    for name, file_type, problem, edit, fragments, expect, option in [
        ("gps_missing", "NMEA", "missing file", lambda fx, d: d / "nope.nmea", ("no such file",), "error", "--gps"),
        ("gps_empty", "NMEA", "empty file", lambda fx, d: _write(d / "roller1.nmea", ""), ("empty",), "error", "--gps"),
        ("gps_directory", "NMEA", "a directory", lambda fx, d: (d / "roller1.nmea").mkdir() or d / "roller1.nmea", (),
         "error", "--gps"),
        ("gps_binary", "NMEA", "binary garbage", lambda fx, d: _write(d / "roller1.nmea", bytes(range(256)) * 4), (),
         "error", "--gps"),
        ("gps_video", "NMEA", "a video given as the log", lambda fx, d: fx.video, (), "error", "--gps"),
        ("nmea_broken_lines", "NMEA", "two sentences garbled",
         lambda fx, d: _nmea_lines(fx, lambda ls: [_garble(l) if i in (3, 9) else l for i, l in enumerate(ls)], d),
         ("checksum",), "warning", "--gps"),
        ("nmea_reordered_lines", "NMEA", "two epochs swapped",
         lambda fx, d: _nmea_lines(fx, lambda ls: ls[3:6] + ls[0:3] + ls[6:], d), ("out of time order",), "warning",
         "--gps"),
        ("nmea_duplicated_lines", "NMEA", "an epoch written twice",
         lambda fx, d: _nmea_lines(fx, lambda ls: ls[:6] + ls[3:6] + ls[6:], d), ("duplicated",), "warning", "--gps"),
        ("csv_broken_rows", "GNSS CSV", "a row cut short and one with text for a number",
         lambda fx, d: _write(d / "roller1.csv", _csv_damaged(fx)), ("line",), "warning", "--gps"),
        ("csv_reordered_rows", "GNSS CSV", "two rows swapped",
         lambda fx, d: _write(d / "roller1.csv", _csv_rows(fx, lambda rows: _swap(rows, 1, 3))),
         ("out of time order",), "warning", "--gps"),
        ("csv_duplicated_rows", "GNSS CSV", "a row written twice",
         lambda fx, d: _write(d / "roller1.csv", _csv_rows(fx, lambda rows: rows[:3] + rows[2:])), ("duplicated",),
         "warning", "--gps"),
        ("csv_header_only", "GNSS CSV", "a header without rows",
         lambda fx, d: _write(d / "roller1.csv", fx.gps_csv.read_text().splitlines()[0] + "\n"), ("fix",), "error",
         "--gps"),
        ("srt_missing", "SRT", "missing file", lambda fx, d: d / "nope.SRT", ("no such file",), "error", "--telemetry"),
        ("srt_empty", "SRT", "empty file", lambda fx, d: _write(d / "video.SRT", ""), (), "error", "--telemetry"),
        ("srt_binary", "SRT", "binary garbage", lambda fx, d: _write(d / "video.SRT", bytes(range(256)) * 4), (),
         "error", "--telemetry"),
        ("srt_broken_block", "SRT", "a block garbled",
         lambda fx, d: _srt_blocks(fx, lambda bs: [b if i != 3 else "3\n###garbage###\n" for i, b in enumerate(bs)], d),
         ("line",), "warning", "--telemetry"),
        ("srt_reordered_blocks", "SRT", "two blocks swapped",
         lambda fx, d: _srt_blocks(fx, lambda bs: _swap(bs, 2, 5), d), ("order",), "warning", "--telemetry"),
        ("srt_duplicated_block", "SRT", "a block written twice",
         lambda fx, d: _srt_blocks(fx, lambda bs: bs[:4] + bs[3:], d), ("repeating an earlier block",), "warning", "--telemetry"),
    ]:
        add(_log_case(name, file_type, problem, edit, *fragments, expect=expect, option=option))
    add(_log_case("gps_unreadable", "NMEA", "unreadable (chmod 000)",
                  lambda fx, d: _unreadable(d / "roller1.nmea", fx.nmea.read_text()), needs_non_root=True))
    add(Case("gps_without_origin", "track", "site.yaml", "a GPS log for a site without origin",
             lambda fx, d: (_track(fx, d, site=_site_with(fx, d, "origin: [52.23631, 6.86102, 85.0]\n", ""),
                                   extra=["--method", "smoother", "--gps", f"roller1={fx.nmea}"]),
                            str(d / "site.yaml")), "error", ("origin",)))
    add(_option_case("gps_unknown_target", "track",
                     lambda fx, d: _track(fx, d, extra=["--method", "smoother", "--gps", f"dozer={fx.nmea}"]),
                     "--gps", "a GPS log for a target the site does not have", "dozer"))

    # detector parameters (--params), beyond tests/test_cmd_detect.py's
    for name, text, fragments in [
        ("params_empty", "", ()),
        ("params_list", "- 1\n- 2\n", ()),
        ("params_nan", "minMarkerPerimeterRate: .nan\n", ("minMarkerPerimeterRate",)),
        ("params_absurd", "adaptiveThreshWinSizeMax: 100000000000\n", ("adaptiveThreshWinSizeMax",)),
    ]:
        add(Case(name, "track", "detector.yaml", text.strip() or "empty file",
                 lambda fx, d, text=text: (_track(fx, d, extra=["--params", str(_write(d / "detector.yaml", text))]),
                                           str(d / "detector.yaml")), "error", fragments))

    # vehicle.yaml (park), beyond tests/test_park.py's and tests/test_config.py's
    for name, problem, text, fragments in [
        ("vehicle_empty", "empty file", "", ()),
        ("vehicle_list", "a YAML list", "- 7\n", ()),
        ("vehicle_length_text", "length a string", GOOD_VEHICLE.replace("length: 4.70", "length: long"), ("length",)),
        ("vehicle_width_negative", "width negative", GOOD_VEHICLE.replace("width: 1.85", "width: -1.85"), ("width",)),
        ("vehicle_marker_size_nan", "marker_size NaN", GOOD_VEHICLE.replace("marker_size: 0.40", "marker_size: .nan"),
         ("marker_size",)),
        ("vehicle_height_absurd", "marker_height 1e6 m",
         GOOD_VEHICLE.replace("marker_height: 1.45", "marker_height: 1.0e+6"), ("marker_height",)),
        ("vehicle_offset_three", "marker_offset of 3 numbers",
         GOOD_VEHICLE.replace("[1.30, 0.0]", "[1.30, 0.0, 0.0]"), ("marker_offset",)),
        ("vehicle_marker_id_text", "marker_id a string", GOOD_VEHICLE.replace("marker_id: 7", "marker_id: seven"),
         ("marker_id",)),
        ("vehicle_yaw_nan", "marker_yaw_deg NaN", GOOD_VEHICLE + "marker_yaw_deg: .nan\n", ("marker_yaw_deg",)),
    ]:
        add(_vehicle_case(name, problem, text, *fragments))
    add(_vehicle_case("vehicle_directory", "a directory",
                      lambda d: (d / "vehicle.yaml").mkdir() or d / "vehicle.yaml"))
    add(Case("park_camera_size_mismatch", "park", "camera.yaml", "image size differs from the video's",
             lambda fx, d: (_park(fx, d, camera=_camera_with(fx, d, "image_height: 360", "image_height: 480")),
                            str(d / "camera.yaml")), "error", ("does not match the video",)))

    # detect inputs
    add(Case("detect_image_empty", "detect", "image", "an empty .png",
             lambda fx, d: ([str(_write(d / "a.png", b"")), "--dictionary", "DICT_6X6_250"], str(d / "a.png"))))
    add(Case("detect_image_text", "detect", "image", "a text file named .png",
             lambda fx, d: ([str(_write(d / "a.png", "hello\n")), "--dictionary", "DICT_6X6_250"], str(d / "a.png"))))
    add(Case("detect_one_bad_image_of_two", "detect", "image", "one of two images unreadable",
             lambda fx, d: ([str(fx.frame_png), str(_write(d / "b.png", b"\x89PNG broken")), "--dictionary",
                             "DICT_6X6_250"], str(d / "b.png")), "warning", ("1 of 2 images",)))
    add(Case("detect_dictionary_file_broken", "detect", "dictionary file", "a YAML dictionary file without bytesList",
             lambda fx, d: ([str(fx.frame_png), "--dictionary",
                             str(_write(d / "dict.yml", "%YAML:1.0\n---\nmarkerSize: 6\n"))], str(d / "dict.yml"))))
    add(Case("detect_site_broken", "detect", "site.yaml", "the --site file is malformed",
             lambda fx, d: ([str(fx.frame_png), "--site", str(_write(d / "site.yaml", "dictionary: [\n"))],
                            str(d / "site.yaml")), "error", ("malformed YAML",)))

    # calibrate inputs
    add(Case("calibrate_images_text", "calibrate", "image", "every image a text file",
             lambda fx, d: (["--images", str(_write(d / "a.png", "x").parent / "*.png"), "--chessboard", "9x6",
                             "--square", "0.02", "--out", str(d / "camera.yaml")], str(d / "*.png"))))
    add(Case("calibrate_images_empty", "calibrate", "image", "every image an empty file",
             lambda fx, d: (["--images", str(_write(d / "a.jpg", b"").parent / "*.jpg"), "--chessboard", "9x6",
                             "--square", "0.02", "--out", str(d / "camera.yaml")], str(d / "*.jpg"))))
    add(_option_case("calibrate_square_nan", "calibrate",
                     lambda fx, d: ["--images", str(fx.frame_png), "--chessboard", "9x6", "--square", "nan",
                                    "--out", str(d / "camera.yaml")], "--square", "square size NaN"))

    # simulate and demo options
    sim = ["simulate", "paving"]
    for name, option, value, problem in [
        ("simulate_frames_zero", "--frames", "0", "no frames"),
        ("simulate_frames_negative", "--frames", "-5", "negative frames"),
        ("simulate_width_tiny", "--width", "8", "8 px wide"),
        ("simulate_altitude_negative", "--altitude", "-20", "below the ground"),
        ("simulate_altitude_nan", "--altitude", "nan", "NaN altitude"),
        ("simulate_fps_zero", "--fps", "0", "0 frames per second"),
        ("simulate_speed_inf", "--speed", "inf", "infinite speed"),
        ("simulate_noise_spec", "--noise", "loud", "an unknown noise spec"),
        ("simulate_origin_text", "--origin", "here", "an origin that is no LAT,LON,ALT"),
        ("simulate_gps_sigma_negative", "--gps-sigma", "-1", "negative GPS sigma"),
    ]:
        add(_option_case(name, "simulate",
                         lambda fx, d, option=option, value=value: ["paving", "--out", str(d / "sim"), option, value],
                         option, problem))
    add(Case("simulate_out_is_file", "simulate", "option", "--out names a file",
             lambda fx, d: (["paving", "--out", str(_write(d / "file", "x")), "--frames", "2"], str(d / "file"))))
    for name, option, value, problem in [
        ("demo_frames_one", "--frames", "1", "one frame"),
        ("demo_width_tiny", "--width", "8", "8 px wide"),
        ("demo_altitude_negative", "--altitude", "-3", "below the ground"),
    ]:
        add(_option_case(name, "demo", lambda fx, d, option=option, value=value: ["--out", str(d / "demo"), option,
                                                                                 value], option, problem))
    add(Case("demo_out_is_file", "demo", "option", "--out names a file",
             lambda fx, d: (["--out", str(_write(d / "file", "x")), "--frames", "2", "--width", "320"],
                            str(d / "file"))))

    # evaluate: the estimate and truth directories
    for name, problem, edit, named in [
        ("evaluate_estimate_is_file", "--estimate names a file",
         lambda fx, d: (_write(d / "estimate", "x"), fx.flight / "truth"), "estimate"),
        ("evaluate_estimate_csv_empty", "the target CSV is empty",
         lambda fx, d: (_estimate_dir(fx, d, "roller1.csv", ""), fx.flight / "truth"), "roller1.csv"),
        ("evaluate_estimate_csv_wrong_header", "the target CSV has another header",
         lambda fx, d: (_estimate_dir(fx, d, "roller1.csv", "a,b,c\n1,2,3\n"), fx.flight / "truth"), "roller1.csv"),
        ("evaluate_estimate_camera_text", "camera.csv holds a malformed number",
         lambda fx, d: (_estimate_dir(fx, d, "camera.csv", _text_in_row(fx.tracked / "camera.csv")),
                        fx.flight / "truth"), "camera.csv"),
        ("evaluate_truth_csv_binary", "the truth CSV is binary",
         lambda fx, d: (fx.tracked, _truth_dir(fx, d, "roller1.csv", "\x00\x01\x02\xff")), "roller1.csv"),
        ("evaluate_truth_csv_nan", "the truth CSV holds nan for numbers",
         lambda fx, d: (fx.tracked, _truth_dir(fx, d, "roller1.csv", _nan_cells(fx.flight / "truth" / "roller1.csv"))),
         "roller1.csv"),
    ]:
        add(Case(name, "evaluate", "track or truth CSV", problem,
                 lambda fx, d, edit=edit, named=named: (
                     (lambda e, t: ["--estimate", str(e), "--truth", str(t)])(*edit(fx, d)), named)))

    # replay: run.mcap
    add(Case("replay_empty", "replay", "run.mcap", "empty file",
             lambda fx, d: ([str(_write(d / "run.mcap", b""))], str(d / "run.mcap"))))
    add(Case("replay_directory", "replay", "run.mcap", "a directory",
             lambda fx, d: ([str((d / "run.mcap").mkdir() or d / "run.mcap")], str(d / "run.mcap"))))
    add(Case("replay_header_only", "replay", "run.mcap", "cut after its magic and header",
             lambda fx, d: ([str(_write(d / "run.mcap", (fx.tracked / "run.mcap").read_bytes()[:40]))],
                            str(d / "run.mcap")), "warning", ("truncated",)))
    add(Case("replay_export_to_file", "replay", "option", "--export names a file",
             lambda fx, d: ([str(fx.tracked / "run.mcap"), "--export", str(_write(d / "x", "x"))], str(d / "x"))))

    # report: a track output directory
    for name, problem, edit, named in [
        ("report_summary_malformed", "summary.json is not JSON",
         lambda fx, d: _estimate_dir(fx, d, "summary.json", "{not json"), "summary.json"),
        ("report_summary_list", "summary.json is a list",
         lambda fx, d: _estimate_dir(fx, d, "summary.json", "[1, 2]\n"), "summary.json"),
        ("report_target_csv_broken", "the target CSV has a short row",
         lambda fx, d: _estimate_dir(fx, d, "roller1.csv", "t,frame,x,y,z,std_x,std_y,std_z\n0,0,1,2\n"),
         "roller1.csv"),
    ]:
        add(Case(name, "report", "track output", problem,
                 lambda fx, d, edit=edit, named=named: (
                     [str(edit(fx, d)), "--site", str(fx.site), "--out", str(d / "r.html")], named)))
    add(Case("report_dir_is_file", "report", "track output", "DIR names a file",
             lambda fx, d: ([str(_write(d / "x", "x")), "--site", str(fx.site)], str(d / "x"))))

    cases += _output_folder_cases() + _os_error_cases() + _silent_answer_cases()

    all_frames = list(range(FLIGHT_FRAMES))
    but_3 = [f for f in all_frames if f != 3]
    fixes = FLIGHT_FRAMES - 1  # the 25 Hz log starts 13 ms after the first frame: one fix per frame after it
    checks = {
        "video_corrupt_frame": _same_cameras(lambda fx: fx.tracked_avi, but_3),
        "detect_video_corrupt_frame": _detected_frames(but_3),
        "video_truncated": _truncated_prefix,
        "nmea_broken_lines": _aid_fixes("gps", fixes - 2),
        "nmea_reordered_lines": _aid_fixes("gps", fixes),
        "nmea_duplicated_lines": _aid_fixes("gps", fixes),
        "csv_broken_rows": _aid_fixes("gps", fixes - 2),
        "csv_reordered_rows": _aid_fixes("gps", fixes),
        "csv_duplicated_rows": _aid_fixes("gps", fixes),
        "srt_broken_block": _aid_fixes("telemetry", FLIGHT_FRAMES - 1),
        "srt_reordered_blocks": _aid_fixes("telemetry", FLIGHT_FRAMES),
        "srt_duplicated_block": _aid_fixes("telemetry", FLIGHT_FRAMES),
        "nmea_partly_far": _aid_fixes("gps", fixes - 2),
    }
    unknown = set(checks) - {c.name for c in cases}
    if unknown:
        raise ValueError(f"checks of no case: {sorted(unknown)}")
    return [replace(c, check=checks.get(c.name)) for c in cases]


def _text_in_row(path: Path) -> str:
    lines = path.read_text().splitlines()
    cells = lines[2].split(",")
    cells[3] = "12.3.4"
    lines[2] = ",".join(cells)
    return "\n".join(lines) + "\n"


def _nan_cells(path: Path) -> str:
    lines = path.read_text().splitlines()
    return "\n".join([lines[0], *(",".join(c if i < 2 else "nan" for i, c in enumerate(line.split(",")))
                                   for line in lines[1:])]) + "\n"


def _keep_features(fx: Fixtures, n: int) -> str:
    text = fx.site.read_text()
    head, rest = text.split("feature_markers:\n")
    entries, tail = rest.split("targets:")
    kept = "- id:".join(entries.split("- id:")[: n + 1])
    return f"{head}feature_markers:\n{kept}targets:{tail}"


def _collinear_features(fx: Fixtures) -> str:
    """Every feature marker moved onto the line y = 0 (x kept, 2 cm of scatter)."""
    import re

    counter = iter(range(100))
    return re.sub(r"position: \[([-0-9.]+), [-0-9.]+, ",
                  lambda m: f"position: [{m.group(1)}, {0.02 * (next(counter) % 2):.2f}, ", fx.site.read_text())


def _csv_rows(fx: Fixtures, change: Callable[[list[str]], list[str]]) -> str:
    lines = fx.gps_csv.read_text().splitlines()
    return "\n".join([lines[0], *change(lines[1:])]) + "\n"


def _csv_damaged(fx: Fixtures) -> str:
    def damage(rows: list[str]) -> list[str]:
        rows = list(rows)
        rows[1] = rows[1][: len(rows[1]) // 3]
        cells = rows[4].split(",")
        cells[1] = "north"
        rows[4] = ",".join(cells)
        return rows

    return _csv_rows(fx, damage)


# --- the cases of issue 16: outputs that never touch inputs, OS errors, silent answers ---


def _aided_track(fx: Fixtures, d: Path, option: str, value: str, **kwargs) -> list[str]:
    """track with one log (the simulated logs are in UTC: --video-start puts them on video time)."""
    return _track(fx, d, extra=["--method", "smoother", "--homography", "off", "--video-start", VIDEO_START,
                                option, value], **kwargs)


def _flight_copy(fx: Fixtures, d: Path) -> Path:
    return copy_tree(fx.flight, d / "flight")


def _flight_inputs(flight: Path) -> dict:
    return {"video": flight / "video.mp4", "camera": flight / "camera.yaml", "site": flight / "site.yaml"}


@contextlib.contextmanager
def _lock_held(folder: Path):
    """DIR/.skygraph.lock held by this process, as a run into DIR holds it (flock conflicts
    between open files, in one process too)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".skygraph.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@contextlib.contextmanager
def _disk_full(folder: Path):
    """Every open for writing under `folder` fails with ENOSPC (builtins.open, io.open, os.open)."""
    from unittest import mock

    def full(path) -> bool:
        with contextlib.suppress(TypeError, ValueError):
            return _within(os.path.abspath(os.fsdecode(path)), folder)
        return False

    def raise_full(path):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fsdecode(path))

    real_open, real_os_open = io.open, os.open

    def fake_open(file, mode="r", *args, **kwargs):
        if not isinstance(file, int) and any(c in mode for c in "wax+") and full(file):
            raise_full(file)
        return real_open(file, mode, *args, **kwargs)

    def fake_os_open(path, flags, *args, **kwargs):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and full(path):
            raise_full(path)
        return real_os_open(path, flags, *args, **kwargs)

    with mock.patch("builtins.open", fake_open), mock.patch("io.open", fake_open), \
            mock.patch("os.open", fake_os_open):
        yield


#: Frames grabbed from a video during a case (by its work folder), for the cases that
#: must be answered before the video is read.
FRAMES_GRABBED: dict[str, int] = {}


@contextlib.contextmanager
def _count_frames_grabbed(d: Path, interrupt_at: int | None = None):
    """skygraph.datasets.video.iter_frames's frames counted as they are read (and
    KeyboardInterrupt raised, as Ctrl-C does, as frame number `interrupt_at` is read).
    Every command looks iter_frames up in the module when it runs, so the patch reaches all."""
    from unittest import mock

    import skygraph.datasets.video as video_module

    FRAMES_GRABBED[str(d)] = 0
    iter_frames = video_module.iter_frames

    def counted(*args, **kwargs):
        for frame in iter_frames(*args, **kwargs):
            FRAMES_GRABBED[str(d)] += 1
            if FRAMES_GRABBED[str(d)] == interrupt_at:
                raise KeyboardInterrupt
            yield frame

    with mock.patch.object(video_module, "iter_frames", counted):
        yield


def _no_frame_grabbed(fx: Fixtures, d: Path) -> list[str]:
    grabbed = FRAMES_GRABBED.get(str(d), 0)
    return [f"{grabbed} frame(s) were read before the answer"] if grabbed else []


def _renamed_target_rerun(fx: Fixtures, d: Path) -> tuple[list[str], str]:
    """A first run into d/out, then the site's roller1 renamed compactor1 for the case's run."""
    first = run_cli(["track", *_track(fx, d)])
    if first.exit_code != 0:
        raise RuntimeError(f"the first run failed: {first.stderr}")
    site = _site_with(fx, d, "name: roller1", "name: compactor1")
    return _track(fx, d, site=site), str(d / "out")


def _stale_target_not_scored(fx: Fixtures, d: Path) -> list[str]:
    """The earlier run's roller1.* gone or listed stale in manifest.json, and evaluate scores no roller1."""
    out, problems = d / "out", []
    left = sorted(p.name for p in out.glob("roller1*"))
    manifest = out / "manifest.json"
    stale_text = ""
    if manifest.is_file():
        listed = json.loads(manifest.read_text())
        stale_text = json.dumps({k: v for k, v in listed.items() if "stale" in k} if isinstance(listed, dict) else {})
    unlisted = [name for name in left if name not in stale_text]
    if unlisted:
        problems.append(f"the earlier run's {unlisted} are still in --out and not listed stale in manifest.json")
    scored = run_cli(["evaluate", "--estimate", str(out), "--truth", str(fx.flight / "truth")])
    if any(line.split()[:1] == ["roller1"] for line in scored.stdout.splitlines()):
        problems.append("evaluate scores the earlier run's roller1")
    return problems


def _output_folder_cases() -> list[Case]:
    cases: list[Case] = []
    add = cases.append

    def out_holds_gps(fx, d):
        out = d / "D"
        out.mkdir()
        log = _write(out / "roller1.csv", fx.gps_csv.read_bytes())
        return _aided_track(fx, d, "--gps", f"roller1={log}", out=out), str(out)

    add(Case("out_holds_gps_log", "track", "option", "--out is the folder of the --gps rover log", out_holds_gps,
             fragments=("roller1.csv",)))

    def out_is_flight(fx, d):
        flight = _flight_copy(fx, d)
        return _track(fx, d, **_flight_inputs(flight), out=flight), str(flight)

    add(Case("out_is_flight_with_its_inputs", "track", "option", "--out is the flight folder of video, camera, site",
             out_is_flight, one_of=("video.mp4", "camera.yaml", "site.yaml")))

    def out_is_other_flight(fx, d):
        flight = _flight_copy(fx, d)
        return _track(fx, d, out=flight), str(flight)

    add(Case("out_is_a_flight_with_truth", "track", "option", "--out is a simulated flight's folder (its truth/)",
             out_is_other_flight))

    def out_is_truth(fx, d):
        flight = _flight_copy(fx, d)
        return _track(fx, d, **_flight_inputs(flight), out=flight / "truth"), str(flight / "truth")

    add(Case("out_is_truth", "track", "option", "--out is the flight's truth folder", out_is_truth))

    def park_out_holds_vehicle(fx, d):
        out = d / "D"
        out.mkdir()
        vehicle = _write(out / "vehicle.yaml", GOOD_VEHICLE)
        return [*_park(fx, d, vehicle=vehicle)[:-2], "--out", str(out)], str(out)

    add(Case("park_out_holds_vehicle", "park", "option", "--out is the folder of vehicle.yaml",
             park_out_holds_vehicle, fragments=("vehicle.yaml",)))

    add(Case("out_locked_by_another_run", "track", "option", "another run holds --out's lock",
             lambda fx, d: (_track(fx, d), str(d / "out")), fragments=("another skygraph run",),
             during=lambda fx, d: _lock_held(d / "out")))
    add(Case("park_out_locked_by_another_run", "park", "option", "another run holds --out's lock",
             lambda fx, d: (_park(fx, d), str(d / "out")), fragments=("another skygraph run",),
             during=lambda fx, d: _lock_held(d / "out")))

    add(_site_case("site_target_names_collide", "targets roller1 and roller1_passes (the pass grid's CSV name)",
                   lambda fx, d: _write(d / "site.yaml", fx.site.read_text().replace(
                       "targets:\n", "targets:\n- {name: roller1_passes, marker_id: 5, marker_height: 1.0}\n")),
                   "roller1_passes"))
    for reserved in ("features", "camera", "summary", "run", "manifest", "qc", "report"):
        add(_site_case(f"site_target_named_{reserved}", f"a target named {reserved} (an output's name)",
                       lambda fx, d, reserved=reserved: _site_with(fx, d, "name: roller1", f"name: {reserved}"),
                       reserved))

    def detect_over_its_image(fx, d):
        image = _write(d / "frame.png", fx.frame_png.read_bytes())
        return [str(image), "--dictionary", "DICT_6X6_250", "--out", str(image)], str(image)

    add(Case("detect_out_is_its_image", "detect", "option", "--out FILE.jsonl is the input image itself",
             detect_over_its_image))

    def report_over_its_summary(fx, d):
        run = copy_tree(fx.tracked, d / "run")
        return [str(run), "--site", str(fx.site), "--out", str(run / "summary.json")], str(run / "summary.json")

    add(Case("report_out_is_its_summary", "report", "option", "--out is the run's own summary.json",
             report_over_its_summary))
    add(Case("rerun_with_a_target_renamed", "track", "site.yaml",
             "a rerun into the same --out after the target was renamed", _renamed_target_rerun, "ok",
             check=_stale_target_not_scored))
    return cases


def _flipped_mcap(fx: Fixtures, d: Path) -> Path:
    """run.mcap with 64 bytes inverted at the start of its first chunk's zstd data (a bad
    sector; inside a JPEG's raw block the flip would decompress without a word)."""
    from mcap.reader import make_reader

    source = fx.tracked / "run.mcap"
    with source.open("rb") as stream:
        chunk = make_reader(stream).get_summary().chunk_indexes[0]
    data = bytearray(source.read_bytes())
    at = chunk.chunk_start_offset + 60  # past the chunk record's 53-byte header
    data[at: at + 64] = bytes(b ^ 0xFF for b in data[at: at + 64])
    return _write(d / "run.mcap", bytes(data))


#: A dictionary file cv2.FileStorage fails on inside its constructor (SystemError).
MALFORMED_DICTIONARY = "%YAML:1.0\n---\nnMarkers: 2\nmarkerSize: 6\nbytesList: [ [\n"


def _os_error_cases() -> list[Case]:
    cases: list[Case] = []
    add = cases.append
    add(Case("track_out_under_a_file", "track", "option", "--out under a regular file",
             lambda fx, d: (_track(fx, d, out=_write(d / "file", "x") / "out"), str(d / "file"))))
    add(Case("replay_export_under_a_file", "replay", "option", "--export under a regular file",
             lambda fx, d: ([str(fx.tracked / "run.mcap"), "--export", str(_write(d / "file", "x") / "x")],
                            str(d / "file"))))
    add(Case("simulate_out_under_a_file", "simulate", "option", "--out under a regular file",
             lambda fx, d: (["paving", "--out", str(_write(d / "file", "x") / "sim"), "--frames", "2", "--width",
                             "320"], str(d / "file"))))

    def read_only(fx, d):
        folder = d / "read_only"
        folder.mkdir()
        folder.chmod(0o555)
        return _track(fx, d, out=folder), str(folder)

    add(Case("track_out_read_only", "track", "option", "--out a read-only folder (chmod 555)", read_only,
             needs_non_root=True))
    add(Case("track_out_name_too_long", "track", "option", "--out a 300-character folder name",
             lambda fx, d: (_track(fx, d, out=d / ("x" * 300)), "x" * 300)))
    add(Case("simulate_out_name_too_long", "simulate", "option", "--out a 300-character folder name",
             lambda fx, d: (["paving", "--out", str(d / ("x" * 300)), "--frames", "2", "--width", "320"], "x" * 300)))

    def report_out_dir(fx, d):
        (d / "report_dir").mkdir()
        return [str(fx.tracked), "--site", str(fx.site), "--out", str(d / "report_dir")], str(d / "report_dir")

    # An existing folder as --out is where the user wants the file: the report goes in it.
    add(Case("report_out_is_a_directory", "report", "option", "--out names a directory", report_out_dir, "ok",
             check=lambda fx, d: [] if (d / "report_dir" / "report.html").is_file() else
             ["no report.html in the --out folder"]))

    def track_dictionary(fx, d):
        dictionary = _write(d / "dict.yml", MALFORMED_DICTIONARY)
        return _track(fx, d, site=_site_with(fx, d, "dictionary: DICT_6X6_250", f"dictionary: {dictionary}")), \
            str(dictionary)

    add(Case("track_dictionary_file_malformed", "track", "dictionary file", "a malformed custom dictionary file",
             track_dictionary))
    add(Case("detect_dictionary_file_malformed", "detect", "dictionary file", "a malformed custom dictionary file",
             lambda fx, d: ([str(fx.frame_png), "--dictionary", str(_write(d / "dict.yml", MALFORMED_DICTIONARY))],
                            str(d / "dict.yml"))))
    add(Case("replay_export_flipped_bits", "replay", "run.mcap", "64 bytes of its zstd data inverted, exported",
             lambda fx, d: ([str(_flipped_mcap(fx, d)), "--export", str(d / "export")], str(d / "run.mcap"))))
    add(_option_case("track_log_start_time_overflow", "track",
                     lambda fx, d: _track(fx, d, extra=["--log-start-time", "18446744073709551000"]),
                     "--log-start-time", "a start time beyond 64-bit nanoseconds"))

    def reproduce_into_empty_dir(fx, d):
        (d / "empty").mkdir()
        return ["--quick", "--out", str(d / "empty"), "--scratch", str(d / "scratch"), "--reuse-from",
                str(d / "no_reuse")], str(d / "empty")

    # What `mktemp -d` gives is where the user wants the results: the JSON and its PNGs go in it.
    add(Case("reproduce_parking_out_empty_dir", "reproduce_parking.py", "option",
             "--out an existing empty folder (what mktemp -d gives)", reproduce_into_empty_dir, "ok",
             check=lambda fx, d: [] if (d / "empty" / "reproduce_parking.json").is_file() else
             ["no reproduce_parking.json in the --out folder"],
             runner="scripts/reproduce_parking.py", out_options=("--out", "--scratch")))
    add(Case("track_disk_full", "track", "option", "the disk is full (every write under --out: ENOSPC)",
             lambda fx, d: (_track(fx, d), str(d / "out")), exit_codes=(1, 2),
             during=lambda fx, d: _disk_full(d / "out")))
    add(Case("simulate_disk_full", "simulate", "option", "the disk is full (every write under --out: ENOSPC)",
             lambda fx, d: (["paving", "--out", str(d / "sim"), "--frames", "2", "--width", "320"], str(d / "sim")),
             exit_codes=(1, 2), during=lambda fx, d: _disk_full(d / "sim")))
    add(Case("replay_export_disk_full", "replay", "option", "the disk is full (every write under --export: ENOSPC)",
             lambda fx, d: ([str(fx.tracked / "run.mcap"), "--export", str(d / "export")], str(d / "export")),
             exit_codes=(1, 2), during=lambda fx, d: _disk_full(d / "export")))
    return cases


def _srt_far(fx: Fixtures, d: Path) -> Path:
    """The SRT moved 30 degrees of latitude north (3,300 km from the site)."""
    text = re.sub(r"\[latitude: ([-0-9.]+)\]", lambda m: f"[latitude: {float(m.group(1)) + 30.0:.6f}]",
                  fx.srt.read_text())
    return _write(d / "video.SRT", text)


def _nmea_checksummed(sentence: str) -> str:
    body = sentence[1:].split("*")[0]
    checksum = 0
    for char in body:
        checksum ^= ord(char)
    return f"${body}*{checksum:02X}"


def _nmea_far(fx: Fixtures, d: Path, sentences: int | None = None) -> Path:
    """The rover log (its first `sentences` lines; all by default) moved from 6.86 E to
    74.86 W (Labrador: another continent)."""
    lines = fx.nmea.read_text().splitlines()
    moved = len(lines) if sentences is None else sentences
    lines = [_nmea_checksummed(line.replace(",00651.", ",07451.").replace(",E,", ",W,")) if i < moved else line
             for i, line in enumerate(lines)]
    return _write(d / "roller1.nmea", "\n".join(lines) + "\n")


#: The first line of a shadow file (a made-up hash): --params must never echo it.
SECRET_LINE = "root:$6$q8Tz1Lw0$Xk3v9Q2mN7bR4sY6tH1jK8pL5cV0wE2rT9yU3iO6aS1dF4gH7jK0lZ2xC5vB8nM1qW4eR:19700:0:99999:7:::"


def _secret_file(d: Path) -> Path:
    return _write(d / "shadow.input", SECRET_LINE + "\nbin:*:19700:0:99999:7:::\n")


def _srt_not_utf8(fx: Fixtures, d: Path) -> Path:
    data = fx.srt.read_bytes()
    at = data.index(b"[iso", len(data) // 2)
    return _write(d / "video.SRT", data[:at] + b"\xff\xfe\xb0 " + data[at:])


def _variable_frame_rate(fx: Fixtures, d: Path) -> Path:
    """The flight re-encoded with a 1.24 s gap after frame 3 (frame times kept: -fps_mode passthrough)."""
    path = d / "vfr.mp4"
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(fx.video), "-vf", "setpts=PTS+gte(N\\,4)*1.24/TB",
                    "-fps_mode", "passthrough", "-c:v", "libx264", "-preset", "ultrafast", "-crf", "12", str(path)],
                   check=True)
    return path


def _two_maps(fx: Fixtures, d: Path) -> tuple[list[str], str]:
    """Two park maps of one simulated lot: a (the reference) the first row, b overlapping it shifted."""
    import numpy as np

    from skygraph.datasets.parking import ParkingConfig, simulate_parking
    from skygraph.estimation.parking.merge import apply, planar

    flight = simulate_parking(ParkingConfig(width_px=960, frames=2))
    corners, n = flight.spot_corners_map, len(flight.spot_ids)
    rng = np.random.default_rng(5)
    maps = {"a": (range(n // 2), np.eye(3)), "b": (range(n // 2 + 2), planar(1.5, -0.5, 0.2))}
    for name, (spots, lot_T_map) in maps.items():
        inverse = np.linalg.inv(lot_T_map)
        rows = [f"{i},{c},{float(x)!r},{float(y)!r},10" for i in spots for c in range(4)
                for x, y in [apply(inverse, corners[i, c] + rng.normal(0, 0.004, 2))]]
        (d / name).mkdir()
        _write(d / name / "spots.csv", "spot_id,corner,x,y,frames_seen\n" + "\n".join(rows) + "\n")
    return [str(d / "a"), str(d / "b"), "--hint=1.5,-0.5,11", "--out", str(d / "merged")], str(d / "a")


#: The AprilTag library's reference run: tags (all id 0) in each of its three test images.
APRILTAG_REFERENCE = {"33369213973_9d9bb4cc96_c.jpg": 12, "34085369442_304b6bafd9_c.jpg": 25,
                      "34139872896_defdb2f8d9_c.jpg": 10}
REALDATA = Path(os.environ.get("SKYGRAPH_REALDATA", "/work/shared/realdata"))


def _every_detection(expected: dict[str, int]) -> Callable[[Fixtures, Path], list[str]]:
    def check(fx, d):
        found = {}
        for line in (d / "out.jsonl").read_text().splitlines():
            record = json.loads(line)
            found[Path(record["source"]).name] = found.get(Path(record["source"]).name, 0) + len(record["markers"])
        short = {name: f"{found.get(name, 0)} of {n}" for name, n in expected.items() if found.get(name, 0) < n}
        return [f"markers reported: {short}"] if short else []

    return check


def _silent_answer_cases() -> list[Case]:
    cases: list[Case] = []
    add = cases.append
    add(_log_case("srt_far_from_the_site", "SRT", "recorded 3,300 km from the site", _srt_far,
                  option="--telemetry"))
    add(_log_case("nmea_another_continent", "NMEA", "a rover log from another continent", _nmea_far))
    # Its first two epochs (GGA, GST, RMC each) from another continent: left out, with their count.
    add(_log_case("nmea_partly_far", "NMEA", "two epochs of the log from another continent",
                  lambda fx, d: _nmea_far(fx, d, sentences=6), "2 of 7", expect="warning"))
    add(Case("nmea_another_day", "track", "NMEA", "a rover log of the day before the flight",
             lambda fx, d: (_track(fx, d, extra=["--method", "smoother", "--homography", "off", "--video-start",
                                                 VIDEO_START.replace("06-12", "06-13"), "--gps",
                                                 f"roller1={fx.nmea}"]), str(fx.nmea))))
    add(Case("params_foreign_file", "track", "detector.yaml", "--params a shadow-like file",
             lambda fx, d: (_track(fx, d, extra=["--params", str(_secret_file(d))]), str(d / "shadow.input")),
             absent=(SECRET_LINE[:40],)))
    add(Case("batch_params_foreign_file", "batch", "detector.yaml", "--params a shadow-like file",
             lambda fx, d: (["--out", str(d / "out"), "--workers", "1", "--no-report", "--method", "pnp",
                             "--params", str(_secret_file(d)), str(fx.flight)], str(d / "shadow.input")),
             absent=(SECRET_LINE[:40],), exit_codes=(1, 2)))
    add(_camera_case("camera_focal_tiny", "fx 1e-9",
                     lambda fx, d: _camera_with(fx, d, "data: [ 407.76271201672699,", "data: [ 1.0e-9,")))
    add(_camera_case("camera_rms_negative", "rms: -1", lambda fx, d: _write(d / "camera.yaml",
                                                                          fx.camera.read_text() + "rms: -1\n"), "rms"))
    add(_site_case("site_duplicate_key", "marker_size given twice",
                   lambda fx, d: _site_with(fx, d, "marker_size: 0.5", "marker_size: 0.5\nmarker_size: 0.6"),
                   "marker_size"))
    add(replace(_log_case("srt_not_utf8", "SRT", "bytes that are not UTF-8 in one block", _srt_not_utf8, "UTF-8",
                          option="--telemetry"), expect="either", absent=("cut off mid-field",)))
    add(replace(_video_case("video_truncated_own_lines_only", "truncated mid-stream, in a process of its own",
                            _cut(0.93), "truncated", expect="warning"), runner="process", only_own_lines=True))

    def batch_truncated(fx, d):
        flight = _flight_copy(fx, d)
        _write(flight / "video.mp4", _cut(0.93)(fx, d).read_bytes())
        return ["--out", str(d / "out"), "--workers", "1", "--no-report", "--method", "pnp", str(flight)], ""

    add(Case("batch_video_truncated_own_lines_only", "batch", "video", "a flight's video truncated, in a process",
             batch_truncated, "ok", runner="process", only_own_lines=True))
    add(_video_case("video_variable_frame_rate", "a 1.24 s gap after frame 3 (variable frame rate)",
                    _variable_frame_rate, "gap", expect="warning"))
    add(Case("merge_reference_not_ambiguous", "merge", "spots.csv", "two maps: the reference is never 'ambiguous'",
             _two_maps, "ok", absent=("a: registration ambiguous",),
             check=lambda fx, d: [] if (d / "merged" / "spots.csv").is_file() else ["merge wrote no spots.csv"]))
    add(Case("detect_repeated_ids_apriltag", "detect", "image", "the AprilTag reference images (every tag id 0)",
             lambda fx, d: ([*(str(REALDATA / "apriltag_36h11_nasa" / name) for name in APRILTAG_REFERENCE),
                             "--dictionary", "DICT_APRILTAG_36h11", "--out", str(d / "out.jsonl")], ""), "ok",
             check=_every_detection(APRILTAG_REFERENCE)))
    add(Case("detect_repeated_ids_diamonds", "detect", "image", "three ChArUco diamonds (ids repeated)",
             lambda fx, d: ([str(REALDATA / "aruco_opencv_tutorial" / "diamondmarkers.png"), "--dictionary",
                             str(REALDATA / "aruco_opencv_tutorial" / "tutorial_dict.yml"), "--out",
                             str(d / "out.jsonl")], ""), "ok", check=_every_detection({"diamondmarkers.png": 12})))

    def tag_site(fx, d):
        features = "".join(f"- {{id: {i}, position: [{i % 2}.0, {i // 2}.0, 0.0]}}\n" for i in range(4))
        site = _write(d / "site.yaml", "dictionary: DICT_APRILTAG_36h11\nmarker_size: 0.1\nframe: enu\n"
                                       f"feature_markers:\n{features}targets: []\n")
        image = REALDATA / "apriltag_36h11_nasa" / "34139872896_defdb2f8d9_c.jpg"
        return [str(image), "--site", str(site), "--out", str(d / "out.jsonl")], str(site)

    add(Case("detect_repeated_ids_with_a_site", "detect", "image", "a site's marker id 0 seen 10 times in one image",
             tag_site, "warning", ("set aside", "id 0")))

    def nothing_to_place(fx, d):
        text = fx.site.read_text()
        head, rest = text.split("feature_markers:\n")
        site = _write(d / "site.yaml", head + "feature_markers: []\ntargets:" + rest.split("targets:", 1)[1])
        return _track(fx, d, site=site), str(site)

    add(Case("site_nothing_to_place", "track", "site.yaml", "no feature markers and no --gps or --telemetry",
             nothing_to_place, check=_no_frame_grabbed, during=lambda fx, d: _count_frames_grabbed(d)))
    add(Case("ctrl_c_at_the_first_frame", "track", "signal", "Ctrl-C as the first frame is read",
             lambda fx, d: (_track(fx, d), "interrupted"), exit_codes=(130,),
             during=lambda fx, d: _count_frames_grabbed(d, interrupt_at=1)))
    add(Case("path_with_a_newline", "track", "camera.yaml", "a --camera path with a newline in it",
             lambda fx, d: (_track(fx, d, camera=d / "new\nline" / "camera.yaml"), "camera.yaml")))
    add(Case("replay_export_writes_qc_csvs", "replay", "run.mcap", "--export of a run's log (its QC CSVs too)",
             lambda fx, d: ([str(fx.tracked / "run.mcap"), "--export", str(d / "export")], ""), "ok",
             check=lambda fx, d: [f"--export wrote no {name}" for name in ("roller1_speed.csv", "roller1_passes.csv")
                                  if not (d / "export" / name).is_file()]))
    return cases


CASES: list[Case] = _cases()


def report(fixtures: Fixtures, work: Path) -> dict:
    records = []
    for case in CASES:
        if case.needs_non_root and IS_ROOT:
            records.append({"name": case.name, "command": case.command, "file_type": case.file_type,
                            "problem": case.problem, "expected": case.expect, "answered": "skipped",
                            "message": "running as root: chmod 000 does not stop root from reading"})
            continue
        answer, named = run_case(case, fixtures, work / case.name)
        problems = judge(case, answer, named, fixtures, work / case.name)
        message = answer.last_line if answer.kind in ("error", "crash") else " | ".join(answer.warnings)
        message = message.replace(str(work.parent), "<tmp>")  # the same record on any machine
        problems = [p.replace(str(work.parent), "<tmp>") for p in problems]
        records.append({"name": case.name, "command": case.command, "file_type": case.file_type,
                        "problem": case.problem, "expected": case.expect, "answered": answer.kind,
                        "exit_code": answer.exit_code, "message": message, "as_expected": not problems,
                        **({"problems": problems} if problems else {}), "seconds": round(answer.seconds, 2)})
    answered = [r for r in records if r["answered"] != "skipped"]
    by_kind: dict[str, int] = {}
    for r in answered:
        by_kind[r["answered"]] = by_kind.get(r["answered"], 0) + 1
    return {
        "what": "bad inputs tried through skygraph.cli.main and how each was answered (scripts/bad_input_report.py)",
        "flight": "skygraph simulate paving " + " ".join(FLIGHT_ARGS),
        "cases": len(records),
        "tried": len(answered),
        "skipped": len(records) - len(answered),
        "answered": by_kind,
        "as_expected": sum(r["as_expected"] for r in answered),
        "tracebacks": sum(r["answered"] == "crash" for r in answered),
        "commands": sorted({r["command"] for r in records}),
        "results": records,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bad_inputs.json")
    parser.add_argument("--keep", type=Path, help="build the fixtures and cases here and keep them")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bad_inputs_") as tmp:
        root = args.keep or Path(tmp)
        fixtures = build_fixtures(root / "fixtures")
        result = report(fixtures, root / "cases")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    bad = [r for r in result["results"] if r.get("as_expected") is False]
    print(f"{result['tried']} bad inputs tried ({result['skipped']} skipped): {result['answered']}; "
          f"{result['as_expected']} answered as expected, {result['tracebacks']} tracebacks -> {args.out}")
    for r in bad:
        print(f"  {r['name']}: {'; '.join(r['problems'])}: {r['message'][:200]}")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
