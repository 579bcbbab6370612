"""Stopped runs lose nothing: `skygraph track`, `park` and `batch` in a subprocess, stopped by
SIGINT, SIGTERM or SIGKILL at random moments (seeded), leave a folder whose manifest
lists files that all read back (run.mcap through mcap's own stream reader to its last
complete record), marked partial when the run was cut short, and exit 130 when it was
(scripts/kill_test.py runs many more of these and writes results/kill_test.json)."""

from __future__ import annotations

import importlib.util
import json
import signal
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_script():
    spec = importlib.util.spec_from_file_location("kill_test", ROOT / "scripts" / "kill_test.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["kill_test"] = module
    spec.loader.exec_module(module)
    return module


kill_test = _load_script()


@pytest.fixture(scope="module")
def flights(tmp_path_factory) -> dict[str, Path]:
    flights = kill_test.make_flights(tmp_path_factory.mktemp("kill_flights"))
    kill_test.prepare_batch_flights(flights)
    return flights


@pytest.fixture(scope="module")
def durations(flights, tmp_path_factory) -> dict[str, float]:
    """A whole run's wall time per command on this machine now (the signals' moments scale with it)."""
    root = tmp_path_factory.mktemp("whole")
    return {command: kill_test.whole_run_s(command, flights, root / command) for command in ("track", "park")}


def _stopped(command, flights, tmp_path, signum, delay_s) -> dict:
    result = kill_test.trial(command, flights, tmp_path / f"{command}_{signum}_{delay_s:.3f}", signum, delay_s)
    assert not result["problems"], result
    return result


@pytest.mark.slow
def test_track_stopped_at_random_moments_leaves_a_readable_folder_marked_as_far_as_it_got(flights, durations,
                                                                                          tmp_path, rng):
    states = []
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        for _ in range(2):
            states.append(_stopped("track", flights, tmp_path, signum, rng.uniform(0.3, 1.0) * durations["track"])
                          ["state"])
    assert any(state in ("partial", "running") for state in states), states  # some signal came mid-run


def _slowed_track(argv: list[str], patch: str) -> list[str]:
    """`python -c` running skygraph with `patch` applied first: a stage made slow on purpose,
    so a signal is sure to land in it on any machine."""
    code = ("import sys, time, runpy\n" + patch + f"sys.argv = ['skygraph', *{argv!r}]\n"
            "runpy.run_module('skygraph', run_name='__main__')\n")
    return [sys.executable, "-c", code]


#: Each frame's per-frame PnP 0.1 s slower: pass 1 of 30 frames takes 3 s.
SLOW_PASS1 = ("import skygraph.paving.track as track\n"
              "real_estimate = track.estimate_frame\n"
              "def slow_estimate(*a, **k):\n"
              "    time.sleep(0.1)\n"
              "    return real_estimate(*a, **k)\n"
              "track.estimate_frame = slow_estimate\n")

#: The smoother's solve 30 s slower, announced on stderr when it starts.
SLOW_SOLVE = ("import skygraph.paving.track as track\n"
              "real_solve = track.solve\n"
              "def slow_solve(*a, **k):\n"
              "    print('solving', file=sys.stderr, flush=True)\n"
              "    time.sleep(30)\n"
              "    return real_solve(*a, **k)\n"
              "track.solve = slow_solve\n")


@pytest.mark.slow
def test_a_sigkill_during_pass_1_leaves_the_frames_read_in_run_mcap_and_the_csvs(flights, tmp_path):
    import subprocess
    import time

    from skygraph.outputs import PARTIAL_PREFIX, read_camera_csv

    out = tmp_path / "killed"
    process = subprocess.Popen(_slowed_track(kill_test.command_line("track", flights, out), SLOW_PASS1),
                               stderr=subprocess.DEVNULL)
    camera_csv = out / "camera.csv"
    deadline = time.monotonic() + 120
    # Pass 1 hands its files to the OS about once a second: kill once some rows are there.
    while time.monotonic() < deadline and not (camera_csv.is_file() and camera_csv.read_text().count("\n") >= 8):
        time.sleep(0.02)
    process.kill()
    process.wait()
    state, problems, facts = kill_test.check_folder(out)
    assert state == "running" and not problems, problems
    _, frames, _ = read_camera_csv(camera_csv)
    assert camera_csv.read_text().startswith(PARTIAL_PREFIX)
    assert 5 <= len(frames) < 30 and list(frames) == list(range(len(frames)))
    assert facts["mcap_frames"] >= len(frames) - 1  # run.mcap's chunk and the CSVs are handed over together
    assert json.loads((out / "summary.json").read_text())["partial"] is True


@pytest.mark.slow
def test_sigint_during_the_smoother_solve_exits_130_with_pnp_estimates_marked_partial(flights, tmp_path):
    import subprocess
    import time

    out = tmp_path / "solve"
    process = subprocess.Popen(_slowed_track(kill_test.command_line("track", flights, out), SLOW_SOLVE),
                               stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines = []
    for line in process.stderr:
        lines.append(line)
        if line.startswith("solving"):
            time.sleep(0.3)
            process.send_signal(signal.SIGINT)
            break
    lines += process.stderr.readlines()
    process.wait(timeout=120)
    assert process.returncode == 130 and lines[-1].strip() == "skygraph: error: interrupted", "".join(lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["partial"] is True and summary["interrupted"] == "solve" and summary["estimates_from"] == "pnp"
    assert summary["frames_read"] == 30
    assert (out / "roller1.csv").read_text().startswith("# partial: interrupted during the smoother solve")
    state, problems, _ = kill_test.check_folder(out)
    assert state == "partial" and not problems


@pytest.mark.slow
def test_park_stopped_at_random_moments_leaves_a_readable_folder(flights, durations, tmp_path, rng):
    for signum in (signal.SIGINT, signal.SIGKILL):
        _stopped("park", flights, tmp_path, signum, rng.uniform(0.4, 1.0) * durations["park"])


@pytest.mark.slow
def test_batch_stopped_leaves_each_flight_readable_and_its_workers_end_with_it(flights, durations, tmp_path):
    for signum in (signal.SIGINT, signal.SIGKILL):
        result = _stopped("batch", flights, tmp_path, signum, 1.5 * durations["track"])
        assert set(result.get("flights", {})) <= {"paving", "paving_copy"}


def test_check_folder_finds_a_file_the_manifest_lists_whole_that_says_partial(tmp_path):
    from skygraph.outputs import write_csv
    from skygraph.rundir import RunFolder

    with RunFolder(tmp_path, "track") as folder:
        write_csv(tmp_path / "camera.csv", ("t",), [(0.0,)])
        (tmp_path / "camera.csv").write_text("# partial: cut\nt\n0.0\n")
        folder.wrote("camera.csv")
    state, problems, _ = kill_test.check_folder(tmp_path)
    assert state == "complete"
    assert problems == ["camera.csv: partial in a run the manifest calls complete",
                        "camera.csv: says it is partial, but the manifest lists it whole"]


def test_check_folder_reads_an_mcap_cut_short_to_its_last_complete_record(tmp_path):
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "run.mcap"
    chunk_ends = []
    with path.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start()
        channel = writer.register_channel("/diagnostics/frame", "json", writer.register_schema("x", "jsonschema", b"{}"))
        for frame in range(10):
            writer.add_message(channel, frame, b"{}", frame)
            if frame in (3, 7):
                writer.flush()  # chunks of frames 0-3 and 4-7
                chunk_ends.append(stream.tell())
        writer.finish()
    data = path.read_bytes()
    path.write_bytes(data[:(chunk_ends[0] + chunk_ends[1]) // 2])  # killed while the second chunk was written
    assert kill_test.read_mcap(path) == (4, None)
    path.write_bytes(data[:chunk_ends[1] + 3])  # killed after it
    assert kill_test.read_mcap(path) == (8, None)
    path.write_bytes(data)
    assert kill_test.read_mcap(path) == (10, None)  # a whole file without skygraph's end record


@pytest.mark.parametrize("busy, expected", [(False, (1, "")), (True, (0, "the flight stops with what it read\n"))])
def test_a_pool_process_told_its_batch_died_ends_quietly_or_stops_its_flight(busy, expected):
    """What PR_SET_PDEATHSIG sends a pool process when the batch's process dies: an idle one
    ends without a traceback (the CLI's handler, inherited through fork, would raise in
    multiprocessing's loop); one running a flight stops it as Ctrl-C does."""
    import subprocess

    code = ("import os, signal, sys, time\n"
            "import skygraph.paving.batch as batch\n"
            "batch._pool_worker_init()\n"
            f"if {busy}:\n"
            "    batch._active[1] = False\n"
            "try:\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    time.sleep(5)\n"
            "except KeyboardInterrupt:\n"
            "    print('the flight stops with what it read')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout) == expected and done.stderr == ""
