"""The CLI's edge: whatever goes wrong on the user's side ends in one last stderr line,
`skygraph: error: ...`, and a non-zero exit, never a traceback.

OS errors (an output path under a file, a read-only or immutable folder, a name too
long, a full disk), Ctrl-C and SIGTERM at any moment (while the modules import too),
malformed dictionary files, damaged MCAP logs, an out-of-range --log-start-time;
and the answers that were wrong or missing: report --out DIR, replay --export's QC
files, detect's repeated ids, reproduce_parking's --out DIR.
"""

from __future__ import annotations

import errno
import importlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from skygraph.cli import main
from skygraph.errors import InputError, SkygraphError, os_error_line
from skygraph.frontend.types import diagonal_intersection

ROOT = Path(__file__).resolve().parents[1]
MARKER_DATA = Path(__file__).parent / "data" / "markers"
LOG_TIME_TOO_LATE = "18446744073709551000"  # 2554: past MCAP's (and int64 tools') 64-bit ns


def last_error_line(capsys) -> str:
    """The last stderr line of a main() run, checked to be the contract's error line."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("skygraph: error: "), err
    return last


def run_cli(*argv: str, timeout_s: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", *argv], capture_output=True, text=True,
                          timeout=timeout_s, cwd=ROOT)


def track_argv(flight: Path, out: Path, *extra: str) -> list[str]:
    return ["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
            "--site", str(flight / "site.yaml"), "--out", str(out), *extra]


@pytest.fixture(scope="module")
def tracked(hover_flight, tmp_path_factory) -> Path:
    """`skygraph track --method pnp` on the hover flight: its output directory."""
    out = tmp_path_factory.mktemp("edge") / "tracked"
    assert main(track_argv(hover_flight, out, "--method", "pnp")) == 0
    return out


@pytest.fixture
def blocker(tmp_path) -> Path:
    """A regular file where a directory is expected."""
    path = tmp_path / "a_file"
    path.write_text("not a directory\n")
    return path


# ---------------------------------------------------------------------------
# OS errors: one line naming the path, exit 2


def test_simulate_out_under_a_file_is_one_line(blocker, capsys):
    assert main(["simulate", "paving", "--frames", "2", "--width", "320", "--out", str(blocker / "sub")]) == 2
    line = last_error_line(capsys)
    assert line.startswith(f"skygraph: error: {blocker}") and line.endswith("not a directory"), line


@pytest.mark.slow
def test_track_out_under_a_file_is_one_line(hover_flight, blocker, capsys):
    assert main(track_argv(hover_flight, blocker / "sub", "--method", "pnp")) == 2
    line = last_error_line(capsys)
    assert str(blocker) in line and "directory" in line, line


@pytest.mark.slow
def test_replay_export_under_a_file_is_one_line(tracked, blocker, tmp_path, capsys):
    assert main(["replay", str(tracked / "run.mcap"), "--export", str(blocker / "sub")]) == 2
    assert last_error_line(capsys) == f"skygraph: error: {blocker / 'sub'}: {blocker} is a file, not a directory"


def test_a_folder_name_too_long_is_one_line(tmp_path, capsys):
    out = tmp_path / ("x" * 300)
    assert main(["simulate", "paving", "--frames", "2", "--width", "320", "--out", str(out)]) == 2
    line = last_error_line(capsys)
    assert line.startswith(f"skygraph: error: {out}: ") and line.endswith("file name too long"), line


def test_an_immutable_folder_is_one_line(tmp_path, capsys):
    folder = tmp_path / "immutable"
    folder.mkdir()
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not permitted here")
    try:
        assert main(["simulate", "paving", "--frames", "2", "--width", "320", "--out", str(folder / "sub")]) == 2
    finally:
        subprocess.run(["chattr", "-i", str(folder)], check=True)
    line = last_error_line(capsys)
    assert line.startswith(f"skygraph: error: {folder / 'sub'}: ") and line.endswith("operation not permitted"), line


@pytest.mark.parametrize("code, words", [
    (errno.EACCES, "permission denied"),
    (errno.EROFS, "read-only file system"),
    (errno.ENOSPC, "no space left on device"),
    (errno.EDQUOT, "disk quota exceeded"),
])
@pytest.mark.slow
def test_a_write_failing_before_any_file_is_one_line_and_exit_2(tracked, tmp_path, capsys, monkeypatch, code, words):
    import skygraph.logs.replay as replay

    def refuse(path, *args, **kwargs):
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(replay, "write_csv", refuse)
    out = tmp_path / "again"
    assert main(["replay", str(tracked / "run.mcap"), "--export", str(out)]) == 2
    assert last_error_line(capsys) == f"skygraph: error: {out / 'camera.csv'}: {words}; nothing written"


@pytest.mark.slow
def test_a_full_disk_after_some_files_says_what_was_written_and_exits_1(tracked, tmp_path, capsys, monkeypatch):
    import skygraph.logs.replay as replay

    def full_disk(path, *args, **kwargs):  # the third file, after camera.csv and roller1.csv
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(replay, "write_tum", full_disk)
    out = tmp_path / "again"
    assert main(["replay", str(tracked / "run.mcap"), "--export", str(out)]) == 1
    line = last_error_line(capsys)
    assert line == (f"skygraph: error: {out / 'roller1.tum'}: no space left on device; wrote camera.csv, "
                    f"roller1.csv before it"), line
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "camera.csv", "manifest.json", "roller1.csv"]  # kept, as the line says
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["state"] == "partial" and "No space left on device" in manifest["reason"]


def test_an_os_error_names_the_destination_of_a_rename():
    exc = OSError(errno.EISDIR, os.strerror(errno.EISDIR), "/d/.report.html.tmp1", None, "/d/out")
    assert os_error_line(exc) == "/d/out: is a directory (moving /d/.report.html.tmp1 there)"


def test_an_unknown_exception_keeps_its_traceback(monkeypatch):
    module = importlib.import_module("skygraph.cli.replay")

    def broken(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(module, "run", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["replay", "x.mcap"])


# ---------------------------------------------------------------------------
# Paths and messages with newlines or control characters: still one line


@pytest.mark.slow
def test_a_path_with_a_newline_and_an_escape_is_quoted_on_one_line(hover_flight, tmp_path, capsys):
    site = tmp_path / "a\nb\x1bc.yaml"
    argv = track_argv(hover_flight, tmp_path / "o")
    argv[argv.index("--site") + 1] = str(site)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.endswith("\n") and "\x1b" not in err
    assert err.strip().splitlines()[-1] == f"skygraph: error: {str(site)!r}: no such file"


def test_one_line_escapes_control_characters_in_the_message():
    assert SkygraphError("plain.yaml", "got 'a\x00b'\nthen more").one_line() == "plain.yaml: got 'a\\x00b' then more"
    assert SkygraphError("x\ty", "bad").one_line() == "'x\\ty': bad"


# ---------------------------------------------------------------------------
# Ctrl-C and SIGTERM from the first moment, while the heavy modules import


def _signalled(argv: list[str], after_s: float, signum: int) -> subprocess.CompletedProcess:
    process = subprocess.Popen([sys.executable, "-m", "skygraph", *argv], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=ROOT)
    time.sleep(after_s)
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=60)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_while_park_imports_gtsam_is_the_interrupt_line(parking_flight, tmp_path, signum):
    argv = ["park", str(parking_flight / "video.mp4"), "--camera", str(parking_flight / "camera.yaml"),
            "--vehicle", str(parking_flight / "vehicle.yaml"), "--out", str(tmp_path / "out")]
    # From when Python has started (~0.05 s) to well into the run: the imports of numpy,
    # OpenCV and gtsam fall in between.
    for after_s in (0.06, 0.1, 0.15, 0.2, 0.3, 0.45, 0.6):
        result = _signalled(argv, after_s, signum)
        if result.returncode == -signum and not result.stderr.strip():
            # On a loaded machine the signal can come before Python reaches skygraph's
            # first line: the system's default action ends it, and nothing was written.
            assert not (tmp_path / "out").exists(), after_s
            continue
        assert "Traceback" not in result.stderr, (after_s, result.stderr)
        assert result.stderr.strip().splitlines()[-1] == "skygraph: error: interrupted", (after_s, result.stderr)
        assert result.returncode == 130, (after_s, result.returncode, result.stderr)


def test_an_import_error_an_interrupt_caused_is_the_interrupt_line(monkeypatch, capsys):
    real = importlib.import_module

    def interrupted_import(name, *args, **kwargs):
        if name == "skygraph.cli.park":
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as cause:  # what pybind11 makes of it: "initialization failed"
                raise ImportError("initialization failed") from cause
        return real(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", interrupted_import)
    assert main(["park", "video.mp4"]) == 130
    assert last_error_line(capsys) == "skygraph: error: interrupted"


def test_a_ctrl_c_python_swallows_while_the_modules_import_still_stops_the_run(monkeypatch, capsys):
    real = importlib.import_module
    park = real("skygraph.cli.park")

    class Swallowing:
        def __del__(self):
            # The handler's KeyboardInterrupt is raised here, in __del__, where Python
            # only reports it ("Exception ignored"), as in an import lock's callback.
            signal.raise_signal(signal.SIGINT)

    def import_module(name, *args, **kwargs):
        if name == "skygraph.cli.park":
            Swallowing()  # dropped at once
        return real(name, *args, **kwargs)

    ran = []
    monkeypatch.setattr(importlib, "import_module", import_module)
    monkeypatch.setattr(park, "run", lambda args: ran.append(args) or 0)
    argv = ["park", "v.mp4", "--camera", "c.yaml", "--vehicle", "v.yaml", "--out", "o"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "Exception ignored" not in err and err.strip().splitlines()[-1] == "skygraph: error: interrupted", err
    assert not ran


SCHEMA_ERROR_ON_CTRL_C = """
import signal
if {signalled}:
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass  # a library's native code takes it, then fails on its own, with no chain
raise RuntimeError("Error building 'literal' validator: KeyboardInterrupt")  # as pydantic-core's SchemaError
"""


@pytest.mark.parametrize("signalled, status", [(True, 130), (False, None)], ids=["after_a_ctrl_c", "a_bug"])
def test_a_module_failing_to_import_after_a_ctrl_c_is_the_interrupt(tmp_path, monkeypatch, capsys, signalled,
                                                                     status):
    name = f"edge_schema_{'signalled' if signalled else 'bug'}"
    (tmp_path / f"{name}.py").write_text(SCHEMA_ERROR_ON_CTRL_C.format(signalled=signalled))
    monkeypatch.syspath_prepend(str(tmp_path))
    real = importlib.import_module

    def import_module(module, *args, **kwargs):
        if module == "skygraph.cli.park":
            real(name)
        return real(module, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", import_module)
    if status is None:  # without a signal it is a bug: its traceback stays
        with pytest.raises(RuntimeError, match="validator"):
            main(["park", "video.mp4"])
        return
    assert main(["park", "video.mp4"]) == status
    assert last_error_line(capsys) == "skygraph: error: interrupted"


def test_an_import_error_of_its_own_keeps_its_traceback(monkeypatch):
    real = importlib.import_module

    def missing(name, *args, **kwargs):
        if name == "skygraph.cli.park":
            raise ImportError("no module named gtsam")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", missing)
    with pytest.raises(ImportError, match="gtsam"):
        main(["park", "video.mp4"])


# ---------------------------------------------------------------------------
# report --out DIR


@pytest.mark.slow
def test_report_out_an_existing_directory_writes_report_html_in_it(tracked, tmp_path, capsys):
    folder = tmp_path / "reports"
    folder.mkdir()
    assert main(["report", str(tracked), "--out", str(folder)]) == 0
    assert (folder / "report.html").read_text(encoding="utf-8").lstrip().lower().startswith("<!doctype html")
    assert f"report: {folder / 'report.html'}" in capsys.readouterr().err


def test_report_refuses_to_overwrite_a_file_that_is_not_html(tmp_path, capsys):
    summary = tmp_path / "summary.json"
    summary.write_text('{"sources": {}}\n')
    assert main(["report", str(tmp_path), "--out", str(summary)]) == 2
    assert last_error_line(capsys).startswith(f"skygraph: error: {summary}: exists and is not an HTML report")
    assert summary.read_text() == '{"sources": {}}\n'


def test_detect_refuses_an_out_that_is_its_own_image(realdata, tmp_path, capsys):
    image = tmp_path / "frame.jpg"
    shutil.copy(realdata / "aruco_opencv_tutorial" / "singlemarkersoriginal.jpg", image)
    before = image.read_bytes()
    assert main(["detect", str(image), "--dictionary", "DICT_6X6_250", "--out", str(image)]) == 2
    assert last_error_line(capsys).startswith(f"skygraph: error: {image}: is an input of this run ({image})")
    assert image.read_bytes() == before


# ---------------------------------------------------------------------------
# Malformed dictionary files: a ConfigError naming the file


DICTIONARY_HEAD = "%YAML:1.0\nnmarkers: 2\nmarkersize: 4\nmaxCorrectionBits: 1\n"


@pytest.mark.parametrize("text, words", [
    ("%YAML 1.2\n---\nnmarkers: 5\nmarkersize: [4\nmarker_0: \"10110\"\n", "malformed OpenCV FileStorage file (line"),
    ("nmarkers: 5\n  markersize: 4\n: :\n", "malformed OpenCV FileStorage file (line"),
    ("%YAML:1.0\nnmarkers: 2\nmarkersize: !!opencv-matrix\n  rows: 1000000\n  cols: 1\n  dt: d\n  data: [1]\n",
     "markersize: expected a whole number, got a mapping"),
    (DICTIONARY_HEAD + 'marker_0: "1011010100110010"\nmarker_1: "10110101001100101111"\n',
     "marker_1: expected 16 bits (0/1, markersize 4 squared), got '10110101001100101111'"),
    (DICTIONARY_HEAD + 'marker_0: "1011010100110010"\n', "marker_1: missing"),
    ("%YAML:1.0\nmarkerSize: 6\n", "not a marker dictionary: no nmarkers"),
    ("%YAML:1.0\nnmarkers: 1e12\nmarkersize: 4\n", "nmarkers: expected a whole number from 1 to 100000"),
])
def test_detect_names_a_malformed_dictionary_file(tmp_path, capsys, text, words):
    image = tmp_path / "blank.png"
    import cv2

    cv2.imwrite(str(image), np.full((64, 64), 255, np.uint8))
    dictionary = tmp_path / "dict.yml"
    dictionary.write_text(text)
    assert main(["detect", str(image), "--dictionary", str(dictionary)]) == 2
    line = last_error_line(capsys)
    assert line.startswith(f"skygraph: error: {dictionary}: {words}"), line


@pytest.mark.slow
def test_track_names_the_site_and_its_malformed_dictionary_file(hover_flight, tmp_path, capsys):
    site = tmp_path / "site.yaml"
    (tmp_path / "dict.yml").write_text("%YAML 1.2\n---\nnmarkers: 5\nmarkersize: [4\n")
    site.write_text(re.sub(r"(?m)^dictionary: .*$", "dictionary: dict.yml", (hover_flight / "site.yaml").read_text()))
    argv = track_argv(hover_flight, tmp_path / "o")
    argv[argv.index("--site") + 1] = str(site)
    assert main(argv) == 2
    line = last_error_line(capsys)
    assert line.startswith(f"skygraph: error: {site}: dictionary: {tmp_path / 'dict.yml'}: malformed OpenCV "
                           "FileStorage file"), line


def test_a_dictionary_file_as_opencv_writes_it_reads_as_opencv_reads_it(tmp_path):
    import cv2

    from skygraph.frontend.dictionaries import load_dictionary

    written = cv2.aruco.extendDictionary(7, 5, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_50))
    storage = cv2.FileStorage(str(tmp_path / "d.yml"), cv2.FILE_STORAGE_WRITE)
    written.writeDictionary(storage)
    storage.release()
    read = load_dictionary("d.yml", tmp_path)
    assert (read.markerSize, read.maxCorrectionBits) == (written.markerSize, written.maxCorrectionBits)
    assert np.array_equal(read.bytesList, written.bytesList)


# ---------------------------------------------------------------------------
# A damaged MCAP: replay names it, exports nothing, says so


def _flip_bit(source: Path, target: Path, offset: int) -> Path:
    data = bytearray(source.read_bytes())
    data[offset] ^= 0x10
    target.write_bytes(bytes(data))
    return target


@pytest.mark.slow
def test_replay_export_of_a_damaged_chunk_names_the_file_and_exports_nothing(tracked, tmp_path, capsys):
    summary = make_reader(io.BytesIO((tracked / "run.mcap").read_bytes())).get_summary()
    chunk = summary.chunk_indexes[len(summary.chunk_indexes) // 2]
    damaged = _flip_bit(tracked / "run.mcap", tmp_path / "damaged.mcap", chunk.chunk_start_offset + chunk.chunk_length // 2)
    out = tmp_path / "again"
    assert main(["replay", str(damaged), "--export", str(out)]) == 2
    line = last_error_line(capsys)
    assert line.startswith(f"skygraph: error: {damaged}: damaged MCAP after ") and line.endswith("; nothing exported")
    assert not out.exists() or not list(out.iterdir())


@pytest.mark.slow
def test_replay_of_a_damaged_summary_names_the_file(tracked, tmp_path, capsys):
    data = (tracked / "run.mcap").read_bytes()
    damaged = _flip_bit(tracked / "run.mcap", tmp_path / "damaged.mcap", len(data) - 200)  # inside the summary
    assert main(["replay", str(damaged), "--export", str(tmp_path / "again")]) == 2
    assert last_error_line(capsys) == (f"skygraph: error: {damaged}: damaged MCAP: the summary's CRC does not match "
                                       "its bytes (changed after it was written)")
    assert not (tmp_path / "again").exists()


# ---------------------------------------------------------------------------
# --log-start-time beyond MCAP's 64-bit ns: refused before the video is read


@pytest.mark.slow
def test_track_refuses_a_log_start_time_past_64_bit_ns_up_front(hover_flight, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(track_argv(hover_flight, out, "--method", "pnp", "--log-start-time", LOG_TIME_TOO_LATE)) == 2
    line = last_error_line(capsys)
    assert line.startswith("skygraph: error: --log-start-time: base time: expected a time before 2262-04-11"), line
    assert line.endswith(f"got {LOG_TIME_TOO_LATE}")
    assert not (out / "run.mcap").exists()


@pytest.mark.parametrize("make", ["track", "park"])
def test_the_requests_take_the_same_bound(make):
    from skygraph.parking.request import ParkRequest
    from skygraph.paving.request import TrackRequest

    def request(start_ns: int):
        if make == "track":
            return TrackRequest(video="v.mp4", camera="c.yaml", site="s.yaml", out="o", log_start_time_ns=start_ns)
        return ParkRequest(video="v.mp4", camera="c.yaml", vehicle="v.yaml", out="o", log_start_time_ns=start_ns)

    with pytest.raises(InputError) as refused:
        request(int(LOG_TIME_TOO_LATE))
    assert refused.value.source == "--log-start-time"
    assert request(2**63 - 10**12).log_settings().base_time_ns == 2**63 - 10**12  # 2262: still fits


@pytest.mark.slow
def test_batch_refuses_a_flights_log_start_time_past_64_bit_ns(hover_flight, tmp_path):
    from skygraph.paving.batch import prepare_flight

    flight = tmp_path / "f1"
    shutil.copytree(hover_flight, flight)
    (flight / "flight.yaml").write_text(f"track:\n  log-start-time: {LOG_TIME_TOO_LATE}\n")
    with pytest.raises(InputError) as refused:
        prepare_flight(flight, tmp_path / "out")
    assert refused.value.source == "--log-start-time"


# ---------------------------------------------------------------------------
# replay --export writes the run's QC files again


@pytest.mark.slow
def test_replay_export_writes_the_runs_qc_files_byte_for_byte(tracked, tmp_path, capsys):
    out = tmp_path / "again"
    assert main(["replay", str(tracked / "run.mcap"), "--export", str(out)]) == 0
    for name in ("roller1_speed.csv", "roller1_passes.csv", "qc.json"):
        assert (tracked / name).is_file(), name  # the run wrote it
        assert (out / name).read_bytes() == (tracked / name).read_bytes(), name
    assert "roller1_passes.csv, roller1_speed.csv, qc.json" in capsys.readouterr().out


# ---------------------------------------------------------------------------
# detect reports every detection; with a site, the repeated ids are set aside and named


def _reference_centres(stem: str) -> np.ndarray:
    """The apriltag library's reference tags' centres (where the diagonals meet, as detect's
    `centre`), OpenCV's pixel convention."""
    centres = []
    for line in (MARKER_DATA / "apriltag_reference" / f"{stem}.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            numbers = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
            centres.append(diagonal_intersection(np.reshape(numbers[1:], (4, 2)) - 0.5))
    return np.array(centres)


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_detect_reports_all_47_reference_tags_of_one_id_within_half_a_pixel(realdata, tmp_path, capsys):
    images = sorted((realdata / "apriltag_36h11_nasa").glob("*.jpg"))
    out = tmp_path / "d.jsonl"
    assert main(["detect", *map(str, images), "--dictionary", "DICT_APRILTAG_36h11", "--out", str(out)]) == 0
    found = errors = 0
    for image, record in zip(images, _records(out)):
        centres = np.array([m["centre"] for m in record["markers"]]).reshape(-1, 2)
        assert {m["id"] for m in record["markers"]} <= {0} and record["rejected_ids"] == []
        for reference in _reference_centres(image.stem):
            distance = np.linalg.norm(centres - reference, axis=1).min() if len(centres) else np.inf
            found += 1
            errors += distance > 0.5
    assert (found, errors) == (47, 0)
    assert "47 markers" in capsys.readouterr().err


def _diamond_argv(realdata: Path, out: Path) -> list[str]:
    tutorial = realdata / "aruco_opencv_tutorial"
    return ["detect", str(tutorial / "diamondmarkers.png"), "--dictionary", str(tutorial / "tutorial_dict.yml"),
            "--params", str(tutorial / "detector_params.yml"), "--out", str(out)]


def test_detect_reports_the_12_markers_of_the_three_diamonds(realdata, tmp_path):
    out = tmp_path / "d.jsonl"
    assert main(_diamond_argv(realdata, out)) == 0
    (record,) = _records(out)
    assert [m["id"] for m in record["markers"]] == [2, 3, 4, 10, 10, 10, 11, 11, 11, 12, 12, 12]


def test_detect_with_a_site_sets_repeated_ids_aside_and_says_which(realdata, tmp_path, capsys):
    site = tmp_path / "site.yaml"
    site.write_text(f"dictionary: {realdata / 'aruco_opencv_tutorial' / 'tutorial_dict.yml'}\nmarker_size: 0.1\n"
                    "feature_markers:\n" + "".join(f"  - {{id: {i}, position: [{i}, {i % 3}, 0]}}\n"
                                                   for i in (2, 3, 4, 10, 11, 12)))
    out = tmp_path / "d.jsonl"
    argv = _diamond_argv(realdata, out)
    argv[argv.index("--dictionary"):argv.index("--dictionary") + 2] = ["--site", str(site)]
    assert main(argv) == 0
    (record,) = _records(out)
    assert [m["id"] for m in record["markers"]] == [2, 3, 4]
    assert record["rejected_ids"] == [10, 11, 12]
    err = capsys.readouterr().err
    assert (f"skygraph: warning: {site}: ids decoded more than once in a frame were set aside (tracking a site "
            "needs unique ids; they are in rejected_ids): id 10 in 1 frame, id 11 in 1 frame, id 12 in 1 frame") in err


# ---------------------------------------------------------------------------
# scripts/reproduce_parking.py --out DIR (an empty directory, as mktemp -d gives)


def _reproduce_parking():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        return importlib.import_module("reproduce_parking")
    finally:
        sys.path.remove(str(ROOT / "scripts"))


def test_reproduce_parking_out_an_existing_directory_writes_into_it(tmp_path):
    args = _reproduce_parking().parse_args(["--quick", "--out", str(tmp_path)])
    assert args.out == tmp_path / "reproduce_parking.json"


@pytest.mark.slow
def test_reproduce_parking_quick_into_an_empty_directory(tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce_parking.py"), "--quick", "--out",
                             str(out), "--scratch", str(tmp_path / "scratch")], capture_output=True, text=True,
                            timeout=900, cwd=ROOT)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["reproduce_parking.json", "reproduce_parking_law.png",
                                                     "reproduce_parking_profiles.png"]
