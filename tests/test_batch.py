"""`skygraph batch`: many flights through track, on a local process pool and on a Dask cluster."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from skygraph.paving.batch import BatchRequest, FlightJob, prepare_flight, run_batch, run_flight
from skygraph.paving.request import TrackRequest
from skygraph.cli import main
from skygraph.errors import ConfigError

OUTPUTS = ("roller1.csv", "roller1.tum", "camera.csv")


@pytest.fixture(scope="module")
def flights(tmp_path_factory) -> dict[str, Path]:
    """Two tiny simulated paving flights; the second has a flight.yaml that names it and
    overrides the batch's method. Plus a flight whose site.yaml is malformed and a
    directory without a video."""
    root = tmp_path_factory.mktemp("flights")
    made = {}
    for seed, name in ((2, "north"), (3, "south")):
        assert main(["simulate", "paving", "--frames", "6", "--width", "640", "--altitude", "12",
                     "--seed", str(seed), "--out", str(root / name)]) == 0
        made[name] = root / name
    (made["south"] / "flight.yaml").write_text("name: south-lane\ntrack: {method: pnp}\n")
    broken = root / "broken"
    shutil.copytree(made["north"], broken)
    (broken / "site.yaml").write_text("dictionary: [DICT_6X6_250\n")
    made["broken"] = broken
    empty = root / "empty"
    empty.mkdir()
    shutil.copy(made["north"] / "camera.yaml", empty)
    shutil.copy(made["north"] / "site.yaml", empty)
    made["empty"] = empty
    return made


@pytest.fixture(scope="module")
def sequential(flights, tmp_path_factory) -> dict[str, Path]:
    """The two good flights through plain `skygraph track`, one after the other, as the batch runs them."""
    out = tmp_path_factory.mktemp("sequential")
    for name, method in (("north", "filter"), ("south", "pnp")):
        flight = flights[name]
        assert main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site",
                     str(flight / "site.yaml"), "--method", method, "--no-report", "--out", str(out / name)]) == 0
    return {"north": out / "north", "south-lane": out / "south"}


def _same_outputs(batch_out: Path, sequential: dict[str, Path]) -> None:
    for name, expected in sequential.items():
        assert len((expected / "roller1.csv").read_text().splitlines()) == 7  # header and 6 tracked frames
        for file in OUTPUTS:
            assert (batch_out / name / file).read_text() == (expected / file).read_text(), f"{name}/{file}"


def _record(out: Path) -> dict:
    return json.loads((out / "batch.json").read_text())


@pytest.mark.slow
def test_local_pool_outputs_equal_sequential_track_runs(flights, sequential, tmp_path):
    out = tmp_path / "runs"
    code = main(["batch", str(flights["north"]), str(flights["south"]), "--workers", "2", "--method", "filter",
                 "--no-report", "--out", str(out)])
    assert code == 0
    _same_outputs(out, sequential)
    record = _record(out)
    assert record["scheduler"] == "local" and record["workers"] == 2
    assert record["counts"] == {"ok": 2}
    by_name = {f["name"]: f for f in record["flights"]}
    assert list(by_name) == ["north", "south-lane"]  # the order given, whatever order they finished in
    for flight in by_name.values():
        assert flight["wall_s"] > 0 and flight["cpu_s"] > 0 and flight["error"] is None
        assert (Path(flight["log"])).read_text().startswith("skygraph track ")
    # The per-flight method overrides the batch's, and the record says how to redo each flight alone.
    for name, method in (("north", "filter"), ("south-lane", "pnp")):
        argv = by_name[name]["track_argv"]
        assert argv[argv.index("--method") + 1] == method
    summary = json.loads((out / "north" / "summary.json").read_text())
    assert summary["frames_read"] == 6


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_outputs(flights, sequential, tmp_path):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "runs"
    # Threads of this process: quick to start, and two flights share one process, so each
    # flight's log must still hold only its own lines. TCP, as a user's scheduler address is.
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp://",
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        code = main(["batch", str(flights["north"]), str(flights["south"]), "--scheduler",
                     address, "--method", "filter", "--no-report", "--out", str(out)])
    assert code == 0
    _same_outputs(out, sequential)
    record = _record(out)
    assert address.startswith("tcp://") and record["scheduler"] == address and record["counts"] == {"ok": 2}
    north_log = (out / "north" / "track.log").read_text()
    south_log = (out / "south-lane" / "track.log").read_text()
    assert str(flights["north"]) in north_log and str(flights["south"]) not in north_log
    assert str(flights["south"]) in south_log and str(flights["north"]) not in south_log


@pytest.mark.slow
def test_a_broken_flight_is_reported_and_the_others_finish(flights, sequential, tmp_path, capfd):
    out = tmp_path / "runs"
    code = main(["batch", str(flights["north"]), str(flights["broken"]), str(flights["empty"]),
                 str(flights["south"]), "--workers", "2", "--method", "filter", "--no-report", "--out", str(out)])
    assert code == 1
    _same_outputs(out, sequential)
    by_name = {f["name"]: f for f in _record(out)["flights"]}
    assert [f["status"] for f in by_name.values()] == ["ok", "failed", "failed", "ok"]
    broken = by_name["broken"]
    assert broken["error_file"] == str(flights["broken"] / "site.yaml")
    assert "malformed YAML" in broken["error"]
    assert "skygraph: error: " in (out / "broken" / "track.log").read_text()
    empty = by_name["empty"]
    assert empty["error_file"] == str(flights["empty"]) and "found none" in empty["error"]
    last = capfd.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"skygraph: error: {out / 'batch.json'}: 2 of 4 flights failed (broken, empty)")


@pytest.mark.parametrize("extra, problem", [
    (["--workers", "0"], "--workers: expected a positive number of processes, got 0"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "--workers: expected either --workers"),
    (["--method", "kalman"], "invalid choice: 'kalman'"),
    (["--gps", "roller1=x.csv"], "unrecognized arguments: --gps"),
    (["--scheduler", "tcp://127.0.0.1:9", "--connect-timeout", "1"], "--scheduler: cannot reach a Dask scheduler"),
    (["--scheduler", "headnode"], "--scheduler: expected a Dask scheduler address such as tcp://HOST:8786"),
])
@pytest.mark.slow
def test_bad_arguments_give_one_line_errors(flights, tmp_path, capsys, extra, problem):
    try:
        code = main(["batch", str(flights["north"]), "--out", str(tmp_path / "runs"), *extra])
    except SystemExit as exc:  # argparse's own errors leave through the parser, as in the console script
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith("skygraph: error: ") and problem in last, err
    assert "Traceback" not in err


@pytest.mark.slow
def test_the_console_script_exits_2_with_one_line_on_bad_arguments(flights, tmp_path):
    import subprocess

    run = subprocess.run([sys.executable, "-m", "skygraph", "batch", str(flights["north"]), "--out",
                          str(tmp_path / "runs"), "--workers", "-1"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines()[-1] == ("skygraph: error: --workers: expected a positive number of "
                                                   "processes, got -1")


@pytest.mark.parametrize("flight_args, problem", [
    (["{missing}"], "{missing}: no such flight directory"),
    (["{video}"], "expected a flight directory (video, camera.yaml, site.yaml), got a file"),
    (["{north}", "{north}"], "given twice"),
    (["{north}", "{twin}"], "two flights named 'north'"),
])
@pytest.mark.slow
def test_bad_flight_arguments_stop_the_batch_before_it_starts(flights, tmp_path, capsys, flight_args, problem):
    twin = tmp_path / "elsewhere" / "north"
    shutil.copytree(flights["north"], twin)
    paths = {"missing": tmp_path / "nope", "video": flights["north"] / "video.mp4", "north": flights["north"],
             "twin": twin}
    argv = [a.format(**{k: str(v) for k, v in paths.items()}) for a in flight_args]
    assert main(["batch", *argv, "--out", str(tmp_path / "runs")]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("skygraph: error: ") and problem.format(**paths) in last
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_flight_yaml_track_options_are_per_flight_with_paths_relative_to_it(flights, tmp_path):
    flight = tmp_path / "f"
    shutil.copytree(flights["north"], flight)
    (flight / "video.mp4").rename(flight / "DJI_0001.MP4")
    (flight / "DJI_0001.SRT").write_text("")
    (flight / "flight.yaml").write_text(
        "camera: ../shared/camera.yaml\n"
        "track:\n  method: smoother\n  telemetry: DJI_0001.SRT\n  gps: {roller1: gps/roller1.csv}\n"
        "  video_start: 2024-06-12T09:30:00.387Z\n  no-report: false\n")
    wide = {"report": False, "max_frames": 4}
    job = prepare_flight(flight, tmp_path / "runs", wide, site=None)
    request = job.request
    assert request.video == flight / "DJI_0001.MP4" and request.telemetry == flight / "DJI_0001.SRT"
    assert request.gps == (("roller1", flight / "gps/roller1.csv"),) and request.video_start_utc_ns is not None
    assert request.method == "smoother" and request.max_frames == 4 and request.report
    # batch.json shows the same as a command line that redoes the flight alone.
    argv = list(job.track_argv)
    assert argv[0] == str(flight / "DJI_0001.MP4")  # the one video, whatever its name
    assert argv[argv.index("--camera") + 1] == str(flight / "../shared/camera.yaml")
    assert argv[argv.index("--telemetry") + 1] == str(flight / "DJI_0001.SRT")
    assert argv[argv.index("--gps") + 1] == f"roller1={flight / 'gps/roller1.csv'}"
    assert argv[argv.index("--video-start") + 1].startswith("2024-06-12T09:30:00.387")
    assert argv[argv.index("--method") + 1] == "smoother" and argv[argv.index("--max-frames") + 1] == "4"
    assert "--no-report" not in argv  # the flight's false overrides the batch's flag
    assert job.out_dir == str((tmp_path / "runs" / "f").resolve())


@pytest.mark.slow
def test_the_batch_camera_and_site_serve_flights_without_their_own(flights, tmp_path):
    flight = tmp_path / "bare"
    flight.mkdir()
    shutil.copy(flights["north"] / "video.mp4", flight / "clip.MOV")
    own_site = tmp_path / "mine.yaml"
    shutil.copy(flights["north"] / "site.yaml", own_site)
    (flight / "flight.yaml").write_text("site: ../mine.yaml\ntrack: {max-frames: null}\n")
    job = prepare_flight(flight, tmp_path / "runs", {"max_frames": 3},
                         camera=flights["north"] / "camera.yaml", site=flights["south"] / "site.yaml")
    argv = list(job.track_argv)
    assert argv[0] == str(flight / "clip.MOV")
    assert argv[argv.index("--camera") + 1] == str(flights["north"] / "camera.yaml")
    assert argv[argv.index("--site") + 1] == str(flight / "../mine.yaml")  # flight.yaml before the batch's
    assert "--max-frames" not in argv  # null: track's default, not the batch's


@pytest.mark.parametrize("text, problem", [
    ("track: {metod: pnp}\n", "track: unknown option 'metod'"),
    ("track: {rts: yes please}\n", "track: rts: expected true or false"),
    ("track: {method: kalman}\n", "track options: argument --method: invalid choice"),
    ("colour: red\n", "unknown key 'colour'"),
    ("name: a/b\n", "name: expected a directory name"),
])
@pytest.mark.slow
def test_a_bad_flight_yaml_names_itself(flights, tmp_path, text, problem):
    flight = tmp_path / "f"
    shutil.copytree(flights["north"], flight)
    (flight / "flight.yaml").write_text(text)
    with pytest.raises(ConfigError) as caught:
        prepare_flight(flight, tmp_path / "runs", {})
    assert caught.value.source == str(flight / "flight.yaml") and problem in caught.value.message


def _job(flight: Path, out: Path, **options) -> FlightJob:
    request = TrackRequest(video=flight / "video.mp4", camera=flight / "camera.yaml", site=flight / "site.yaml",
                           out=out, **options)
    return FlightJob(flight.name, str(flight), str(out), request)


@pytest.mark.slow
def test_run_flight_returns_the_flights_error_instead_of_raising(flights, tmp_path):
    flight = tmp_path / "no_camera"
    shutil.copytree(flights["north"], flight)
    (flight / "camera.yaml").unlink()
    result = run_flight(_job(flight, tmp_path / "out"))
    assert result.status == "failed" and result.error_file == str(flight / "camera.yaml")
    assert result.error == "no such file"
    assert result.worker and result.wall_s >= 0
    assert (tmp_path / "out" / "track.log").read_text().strip().splitlines()[-1] == (
        f"skygraph: error: {flight / 'camera.yaml'}: no such file")


@pytest.mark.slow
def test_a_bad_option_in_flight_yaml_fails_that_flight_with_the_tracks_error(flights, tmp_path):
    flight = tmp_path / "f"
    shutil.copytree(flights["north"], flight)
    (flight / "flight.yaml").write_text("track: {max-frames: 0}\n")
    code = main(["batch", str(flight), str(flights["south"]), "--workers", "1", "--method", "pnp", "--no-report",
                 "--out", str(tmp_path / "runs")])
    assert code == 1
    by_name = {f["name"]: f for f in _record(tmp_path / "runs")["flights"]}
    assert by_name["f"]["status"] == "failed" and by_name["f"]["error_file"] == "--max-frames"
    assert by_name["f"]["error"] == "expected a positive number of frames, got 0"
    assert by_name["south-lane"]["status"] == "ok"


@pytest.mark.slow
def test_a_bug_in_one_flight_is_a_failed_result_with_its_traceback_logged(flights, tmp_path, monkeypatch):
    import skygraph.paving.run

    def broken(request, progress=None):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(skygraph.paving.run, "run_track", broken)
    result = run_flight(_job(flights["north"], tmp_path / "north"))
    assert result.status == "failed" and result.error == "internal error RuntimeError: solver exploded"
    log = (tmp_path / "north" / "track.log").read_text()
    assert "Traceback" in log and log.strip().splitlines()[-1].startswith("skygraph: error: ")


@pytest.mark.slow
def test_flights_running_side_by_side_keep_their_warnings_in_their_own_logs(flights, tmp_path, capfd):
    """Dask runs flights in threads of one process: each flight's warnings go to its
    track.log and its result, not to another's, and not to the terminal."""
    import threading

    from skygraph.errors import show_warnings

    show_warnings()  # as the CLI has it: a warning that escaped its flight would show on stderr
    warned = _job(flights["north"], tmp_path / "warned", method="pnp", homography="sift", report=False)
    quiet = _job(flights["south"], tmp_path / "quiet", method="pnp", report=False)
    results = {}
    threads = [threading.Thread(target=lambda job=job: results.update({job.out_dir: run_flight(job)}))
               for job in (warned, quiet)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    expected = "--method pnp computes no ground homographies: --homography sift ignored"
    assert results[warned.out_dir].status == "ok" and results[warned.out_dir].warnings == (expected,)
    assert results[quiet.out_dir].status == "ok" and results[quiet.out_dir].warnings == ()
    assert f"skygraph: warning: {expected}\n" in (tmp_path / "warned" / "track.log").read_text()
    assert "warning" not in (tmp_path / "quiet" / "track.log").read_text()
    assert "warning" not in capfd.readouterr().err


@pytest.mark.slow
def test_batch_builds_track_requests_without_argparse(flights, sequential, tmp_path, monkeypatch):
    """run_batch from a BatchRequest: no command line is built or parsed, and the outputs
    are those of skygraph track."""
    import argparse

    def no_parsing(*args, **kwargs):
        raise AssertionError("batch parsed a command line")

    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", no_parsing)
    job = prepare_flight(flights["south"], tmp_path / "runs", {"method": "filter", "report": False})
    assert job.request.method == "pnp" and not job.request.report  # flight.yaml's method, the batch's report
    assert run_flight(prepare_flight(flights["north"], tmp_path / "runs", {"method": "filter", "report": False})).ok
    _same_outputs(tmp_path / "runs", {"north": sequential["north"]})


def test_argparse_is_only_in_the_cli_layer():
    import ast

    root = Path(__file__).resolve().parents[1] / "skygraph"
    offenders = []
    for path in root.rglob("*.py"):
        if path.parent.name == "cli":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) else [])
            if "argparse" in names:
                offenders.append(str(path.relative_to(root)))
    assert not offenders, offenders


@pytest.mark.slow
def test_run_batch_reports_every_flight_through_its_callbacks(flights, sequential, tmp_path):
    seen, started = [], []
    outcome = run_batch(BatchRequest(flights=(flights["north"], flights["broken"]), out=tmp_path / "runs",
                                     track={"method": "filter", "report": False}, workers=1),
                        on_start=lambda n, where: started.append((n, where)), on_result=seen.append)
    assert started == [(2, "a local pool of 1")]
    assert sorted(r.name for r in seen) == ["broken", "north"] and not outcome.interrupted
    assert [r.name for r in outcome.failed] == ["broken"] and outcome.record == tmp_path / "runs" / "batch.json"
    _same_outputs(tmp_path / "runs", {"north": sequential["north"]})


@pytest.mark.parametrize("fields, problem", [
    (dict(workers=0), "--workers: expected a positive number of processes, got 0"),
    (dict(workers=2, scheduler="tcp://127.0.0.1:8786"), "--workers: expected either --workers"),
    (dict(connect_timeout_s=0.0), "--connect-timeout: expected a positive number of seconds, got 0"),
    (dict(track={"gps": ()}), "batch track options: expected TrackRequest fields for every flight"),
])
def test_a_bad_batch_request_raises_the_one_line_error(tmp_path, fields, problem):
    from skygraph.errors import InputError

    with pytest.raises(InputError) as caught:
        BatchRequest(flights=(tmp_path,), out=tmp_path / "runs", **fields)
    assert str(caught.value).startswith(problem)
