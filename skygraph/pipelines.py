"""The public pipeline API: one frozen request in, one frozen outcome out, per command.

Every `skygraph` command that runs a pipeline is a thin layer over these
functions; `batch`, `demo` and the scripts call them too. A request checks its
fields when it is made and raises `skygraph.errors.SkygraphError` (a one-line
`FILE: what is wrong`, as the command prints it); a run writes the same files
the command writes. Warnings go to the `skygraph` logger (standard `logging`).

Example::

    from skygraph.errors import show_warnings
    from skygraph.pipelines import TrackRequest, run_track

    show_warnings()  # print them as the CLI does: `skygraph: warning: ...` on stderr
    request = TrackRequest(video="flight/video.mp4", camera="flight/camera.yaml",
                           site="flight/site.yaml", out="out", method="smoother", report=False)
    outcome = run_track(request)  # out/<target>.csv, camera.csv, run.mcap, summary.json, ...
    print(outcome.status_line, len(outcome.warnings), "warnings")
    if outcome.partial:
        print("cut short by Ctrl-C after", outcome.summary["frames_read"], "frames")

Names are imported on first use, so `import skygraph.pipelines` stays light.
"""

from __future__ import annotations

import importlib

#: public name -> the module that defines it. One line per name, grouped by pipeline.
_EXPORTS: dict[str, str] = {
    # track: camera poses and target trajectories from a flight (skygraph track)
    "TrackRequest": "skygraph.paving.request",
    "TrackOutcome": "skygraph.paving.run",
    "run_track": "skygraph.paving.run",
    # batch: many flights through run_track (skygraph batch)
    "BatchRequest": "skygraph.paving.batch",
    "BatchOutcome": "skygraph.paving.batch",
    "run_batch": "skygraph.paving.batch",
    "prepare_flight": "skygraph.paving.batch",
    # simulate: a flight rendered with exact ground truth, one request per scenario (skygraph simulate)
    "PavingSimulationRequest": "skygraph.paving.simulate",
    "PavingSimulationOutcome": "skygraph.paving.simulate",
    "run_paving_simulation": "skygraph.paving.simulate",
    "paving_config": "skygraph.paving.simulate",
    "sensor_logs": "skygraph.paving.simulate",
    "ParkingSimulationRequest": "skygraph.parking.simulate",
    "ParkingSimulationOutcome": "skygraph.parking.simulate",
    "run_parking_simulation": "skygraph.parking.simulate",
    "parking_config": "skygraph.parking.simulate",
    # park: parking spots mapped, car-to-spot distances measured (skygraph park)
    "ParkRequest": "skygraph.parking.request",
    "ParkOutcome": "skygraph.parking.run",
    "run_park": "skygraph.parking.run",
    # merge: the spot maps of several park runs as one (skygraph merge)
    "MergeRequest": "skygraph.parking.merge",
    "MergeOutcome": "skygraph.parking.merge",
    "run_merge": "skygraph.parking.merge",
    # detect: markers in images or a video, as JSON lines (skygraph detect)
    "DetectRequest": "skygraph.detect",
    "DetectOutcome": "skygraph.detect",
    "run_detect": "skygraph.detect",
    # calibrate: camera intrinsics from board views (skygraph calibrate)
    "CalibrateRequest": "skygraph.calibrate",
    "CalibrateOutcome": "skygraph.calibrate",
    "run_calibrate": "skygraph.calibrate",
    # evaluate: an output directory against a simulated flight's truth (skygraph evaluate)
    "EvaluateRequest": "skygraph.evaluate",
    "EvaluateOutcome": "skygraph.evaluate",
    "run_evaluate": "skygraph.evaluate",
    # report: the HTML report of a track or park output directory (skygraph report)
    "ReportRequest": "skygraph.report.run",
    "ReportOutcome": "skygraph.report.run",
    "run_report": "skygraph.report.run",
    # replay: what a run.mcap holds, and its CSVs written again from it (skygraph replay)
    "read_info": "skygraph.logs.replay",
    "export_csvs": "skygraph.logs.replay",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next look-up is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
