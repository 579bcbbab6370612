"""An output folder as one run writes it (skygraph.rundir): refused when it holds an input
or another command's files, locked against a second run, the previous run's files
removed, every file listed in manifest.json, partial files marked, Ctrl-C held off
during a short write."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from skygraph.errors import InputError
from skygraph.outputs import PARTIAL_PREFIX, read_csv, write_csv
from skygraph.rundir import LOCK, MANIFEST, RunFolder, held_interrupts, listed_files, read_manifest


def test_a_folder_that_holds_an_input_of_the_run_is_refused_and_left_as_it_was(tmp_path):
    rover_log = tmp_path / "roller1.csv"
    rover_log.write_text("t,x,y\n0,1,2\n")
    with pytest.raises(InputError, match="holds the GPS log .* that this run reads") as caught:
        RunFolder(tmp_path, "track", {"GPS log": rover_log}).__enter__()
    assert caught.value.source == str(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["roller1.csv"]
    assert rover_log.read_text() == "t,x,y\n0,1,2\n"


def test_a_folder_of_another_command_and_a_folder_inside_its_listing_are_refused(tmp_path):
    flight = tmp_path / "flight"
    with RunFolder(flight, "simulate") as folder:
        (flight / "truth").mkdir()
        write_csv(flight / "truth" / "camera.csv", ("t",), [(0.0,)])
        folder.wrote("truth/camera.csv")
    for out in (flight, flight / "truth"):
        with pytest.raises(InputError, match="holds files written by skygraph simulate"):
            RunFolder(out, "track").__enter__()
    with RunFolder(flight / "estimates", "track"):  # a folder of its own beside the flight's is fine
        pass
    assert (flight / "truth" / "camera.csv").read_text() == "t\n0.000000\n"


def test_a_second_run_into_a_locked_folder_is_an_error_naming_the_holder(tmp_path):
    with RunFolder(tmp_path, "track"):
        with pytest.raises(InputError, match=rf"another skygraph run is writing here \(pid {os.getpid()} .*track"):
            RunFolder(tmp_path, "track").__enter__()
    with RunFolder(tmp_path, "track"):  # released at the end of the first
        pass


def test_the_lock_of_a_killed_run_is_free_at_once(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom skygraph.rundir import RunFolder\n"
        f"folder = RunFolder({str(tmp_path)!r}, 'track').__enter__()\nprint('locked', flush=True)\ntime.sleep(60)\n")],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(InputError, match="another skygraph run"):
        RunFolder(tmp_path, "track").__enter__()
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with RunFolder(tmp_path, "track"):
        pass
    assert read_manifest(tmp_path)["state"] == "complete"


def test_a_rerun_removes_the_files_its_predecessor_listed_and_keeps_the_users_own(tmp_path):
    with RunFolder(tmp_path, "track") as first:
        for name in ("roller1.csv", "roller1.tum", "summary.json"):
            (tmp_path / name).write_text("old\n")
            first.wrote(name)
    (tmp_path / "notes.txt").write_text("the crew's\n")
    with RunFolder(tmp_path, "track", names=("summary.json",)) as second:  # the target was renamed paver1
        (tmp_path / "paver1.csv").write_text("new\n")
        second.wrote("paver1.csv")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != LOCK) == [MANIFEST, "notes.txt", "paver1.csv"]
    assert list(listed_files(tmp_path)) == ["paver1.csv"]


def test_leaving_on_ctrl_c_keeps_every_file_and_says_partial(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with RunFolder(tmp_path, "park") as folder:
            (tmp_path / "vehicle.csv").write_text("t,frame\n")
            folder.wrote("vehicle.csv", partial=True)
            raise KeyboardInterrupt
    manifest = read_manifest(tmp_path)
    assert manifest["state"] == "partial" and manifest["reason"] == "interrupted"
    assert manifest["files"] == {"vehicle.csv": {"partial": True}} and (tmp_path / "vehicle.csv").is_file()


def test_a_partial_csv_says_so_in_its_first_line_and_still_reads_back(tmp_path):
    with RunFolder(tmp_path, "track") as folder:
        write_csv(tmp_path / "camera.csv", ("t", "frame"), [(0.0, 0), (0.04, 1)])
        folder.wrote("camera.csv", partial=True, note="interrupted after 2 frames")
    text = (tmp_path / "camera.csv").read_text()
    assert text.splitlines()[0] == PARTIAL_PREFIX + "interrupted after 2 frames"
    assert list(read_csv(tmp_path / "camera.csv", ("t", "frame"))["frame"]) == [0, 1]
    assert json.loads((tmp_path / MANIFEST).read_text())["files"]["camera.csv"] == {"partial": True}


def test_ctrl_c_during_a_held_write_comes_after_it(tmp_path):
    written = []
    with pytest.raises(KeyboardInterrupt):
        with held_interrupts():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler runs here and only notes it
            for name in ("camera.csv", "roller1.csv"):
                (tmp_path / name).write_text("whole\n")
                written.append(name)
    assert written == ["camera.csv", "roller1.csv"]


def test_an_output_folder_under_a_file_is_an_error_naming_it(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="is a file, not a directory"):
        RunFolder(tmp_path / "file" / "out", "track").__enter__()
