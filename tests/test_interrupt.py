"""Interrupted runs lose nothing: `skygraph track` and `park` in a subprocess, stopped by
SIGINT (or SIGTERM) at a random moment of the run (seeded), leave a run.mcap the mcap
reader reads completely (summary and chunk indexes present), CSVs that read back, and a
summary.json that says partial; a rerun stopped at any point leaves DIR holding one
consistent run, never a mix of two."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from skygraph.outputs import StagedOutputs, read_camera_csv, read_csv, read_target_csv

SKYGRAPH = [sys.executable, "-m", "skygraph"]
FRAMES = 30


def _cli(*argv: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([*SKYGRAPH, *argv], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("interrupt") / "flight"
    done = _cli("simulate", "paving", "--out", str(out), "--frames", str(FRAMES), "--width", "640",
                "--altitude", "13", "--seed", "5")
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def complete(flight, tmp_path_factory) -> tuple[Path, float]:
    """A whole pnp run (DIR, its pass-1 seconds)."""
    out = tmp_path_factory.mktemp("complete") / "run"
    done = _cli(*_track_argv(flight, out))
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["partial"] is False and summary["frames_read"] == FRAMES
    return out, summary["timings"]["pass1"]["wall_s"]


def _track_argv(flight: Path, out: Path, *extra: str) -> list[str]:
    # pnp unless `extra` names another method (the last --method wins).
    return ["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site",
            str(flight / "site.yaml"), "--out", str(out), "--no-report", "--method", "pnp", *extra]


def _interrupt(argv: list[str], started: callable, delay_s: float, signum=signal.SIGINT, timeout: float = 120):
    """Run skygraph, wait until `started()` says its work began, then `delay_s`, then signal it."""
    # The child gets SIGINT's default action whatever this process inherited: a shell starts
    # background jobs with SIGINT ignored, which Python would pass on and keep ignoring.
    process = subprocess.Popen([*SKYGRAPH, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not started() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(delay_s)
    if process.poll() is None:
        process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=timeout)
    return process.returncode, stdout, stderr


def _staging_exists(out: Path):
    return lambda: out.is_dir() and any(out.glob(".staging-*"))


def _read_mcap_completely(path: Path) -> dict[str, int]:
    """Messages per topic, read through the summary's chunk indexes (the reader needs them whole)."""
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, f"{path}: no summary or chunk index"
        counts: dict[str, int] = {}
        for _, channel, _ in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts == {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    return counts


def _assert_one_consistent_track_run(out: Path) -> dict:
    """Every output of DIR reads back and belongs to the run its summary.json describes."""
    assert not list(out.glob(".staging-*")) and not list(out.glob(".*.tmp*"))
    summary = json.loads((out / "summary.json").read_text())
    counts = _read_mcap_completely(out / "run.mcap")
    assert counts.get("/diagnostics/frame", 0) == summary["frames_read"]
    t, frames, site_T_cam = read_camera_csv(out / "camera.csv")
    assert len(frames) == summary["frames_with_camera"] and np.all(np.isfinite(site_T_cam))
    assert set(frames) <= set(range(summary["frames_read"]))
    for name, count in summary["frames_with_estimate"].items():
        assert len(read_target_csv(out / f"{name}.csv")) == count
        assert len((out / f"{name}.tum").read_text().splitlines()) == count
    return summary


@pytest.mark.slow
def test_sigint_at_a_random_frame_leaves_a_readable_partial_track_run(flight, complete, tmp_path, rng):
    _, pass1_s = complete
    cut = []
    scale = 1.0  # the machine's load changes how long pass 1 takes: the delay follows what it sees
    for attempt in range(8):
        out = tmp_path / f"run{attempt}"
        code, _, stderr = _interrupt(_track_argv(flight, out), _staging_exists(out),
                                     scale * rng.uniform(0.2, 0.9) * pass1_s)
        assert "Traceback" not in stderr, stderr
        summary = _assert_one_consistent_track_run(out)
        if summary["partial"]:
            assert code == 130 and stderr.strip().splitlines()[-1] == "skygraph: error: interrupted", stderr
            assert summary["frames_read"] < FRAMES
            cut.append(summary["frames_read"])
            scale *= 1.5 if summary["frames_read"] == 0 else 1.0
        else:
            assert summary["frames_read"] == FRAMES
            scale *= 0.5  # the run finished first: signal sooner
        if sum(0 < n < FRAMES for n in cut) >= 2:
            break
    # The signal came within pass 1, after its first frames, in at least two attempts.
    assert sum(0 < n < FRAMES for n in cut) >= 2, cut


@pytest.mark.slow
def test_sigterm_takes_the_same_path_as_ctrl_c(flight, complete, tmp_path):
    _, pass1_s = complete
    out = tmp_path / "run"
    code, _, stderr = _interrupt(_track_argv(flight, out, "--method", "smoother"), _staging_exists(out),
                                 0.4 * pass1_s, signal.SIGTERM)
    assert code == 130 and "Traceback" not in stderr, stderr
    summary = _assert_one_consistent_track_run(out)
    assert summary["partial"] is True and summary["estimates_from"] == "pnp"  # the smoother gave way


@pytest.mark.slow
def test_a_rerun_stopped_at_any_point_leaves_one_consistent_run(flight, complete, tmp_path, rng):
    """Stopped during pass 1, the solve, the log or the moving of the outputs: DIR holds
    either the previous complete run, byte for byte, or the rerun's whole outputs."""
    import shutil

    source, pass1_s = complete
    before = {p.name: p.read_bytes() for p in source.iterdir()}
    kept = replaced = 0
    for attempt in range(2):
        out = tmp_path / f"rerun{attempt}"
        shutil.copytree(source, out)
        code, _, stderr = _interrupt(_track_argv(flight, out, "--method", "filter"), _staging_exists(out),
                                     rng.uniform(0.2, 1.3) * pass1_s)
        assert "Traceback" not in stderr, stderr
        summary = _assert_one_consistent_track_run(out)
        now = {p.name: p.read_bytes() for p in out.iterdir()}
        if now == before:
            kept += 1
        else:
            replaced += 1
            assert summary["method"] == "filter"  # the rerun's, whole
    assert kept + replaced == 2


def test_staged_outputs_hold_signals_off_while_they_move_in(tmp_path, monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text('{"old": true}\n')
    (out / "features.csv").write_text("old\n")
    moved: list[str] = []
    real_replace = os.replace

    def replace_then_signal(src, dst):
        real_replace(src, dst)
        moved.append(Path(dst).name)
        if len(moved) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # held until the whole set is in

    with StagedOutputs(out) as staged:
        for name in ("camera.csv", "roller1.csv", "summary.json"):
            (staged.directory / name).write_text(f"new {name}\n")
        monkeypatch.setattr(os, "replace", replace_then_signal)
        with pytest.raises(KeyboardInterrupt):
            staged.commit(["features.csv", "summary.json", "camera.csv"])
    assert moved == ["camera.csv", "roller1.csv", "summary.json"]  # summary.json last
    assert (out / "summary.json").read_text() == "new summary.json\n"
    assert not (out / "features.csv").exists()  # the previous run's, not rewritten: removed
    assert sorted(p.name for p in out.iterdir()) == ["camera.csv", "roller1.csv", "summary.json"]


def test_staged_outputs_left_without_a_commit_change_nothing(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text("old\n")
    with pytest.raises(KeyboardInterrupt):
        with StagedOutputs(out) as staged:
            (staged.directory / "summary.json").write_text("new\n")
            raise KeyboardInterrupt
    assert [p.name for p in out.iterdir()] == ["summary.json"] and (out / "summary.json").read_text() == "old\n"


# --- park ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def parking(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("interrupt_park") / "flight"
    done = _cli("simulate", "parking", "--out", str(out), "--frames", "8", "--width", "960")
    assert done.returncode == 0, done.stderr
    return out


@pytest.mark.slow
def test_sigint_during_park_leaves_a_readable_partial_run(parking, tmp_path, rng):
    partial = 0
    delay_s = 3.0  # follows what it sees: the machine's load changes how long park takes
    for attempt in range(8):
        out = tmp_path / f"park{attempt}"
        argv = ["park", str(parking / "video.mp4"), "--camera", str(parking / "camera.yaml"), "--vehicle",
                str(parking / "vehicle.yaml"), "--out", str(out)]
        # Park's pass 1 opens its image spool in DIR first: DIR appearing is the start.
        code, _, stderr = _interrupt(argv, out.is_dir, delay_s * rng.uniform(0.7, 1.3))
        assert "Traceback" not in stderr, stderr
        if not (out / "summary.json").exists():
            # Stopped before the roof marker was first seen: nothing estimated, nothing written.
            assert code == 130 and not [p for p in out.iterdir() if not p.name.startswith(".staging-")], stderr
            delay_s *= 1.5
            continue
        summary = json.loads((out / "summary.json").read_text())
        counts = _read_mcap_completely(out / "run.mcap")
        vehicle = read_csv(out / "vehicle.csv", ("t", "frame", "x", "y", "yaw"))
        read_csv(out / "spots.csv", ("spot_id", "corner", "x", "y"))
        read_csv(out / "distances.csv", ("t", "frame", "spot_id", "corner", "distance", "std"))
        assert len(vehicle) == summary["frames_with_vehicle"]
        assert set(vehicle["frame"].astype(int)) <= set(range(summary["frames_read"]))
        assert counts
        if summary["partial"]:
            partial += 1
            assert code == 130 and stderr.strip().splitlines()[-1] == "skygraph: error: interrupted", stderr
            assert summary["frames_read"] < 8
            break
        delay_s *= 0.5  # it finished first: signal sooner
    assert partial >= 1
