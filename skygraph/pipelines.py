"""The public pipeline API: one frozen request in, one frozen outcome out, per command.

Every `skygraph` command that runs a pipeline is a thin layer over these
functions; `batch`, `demo` and the scripts call them too. A request checks its
fields when it is made and raises `skygraph.errors.SkygraphError` (a one-line
`FILE: what is wrong`); a run writes the same files the command writes.

Example::

    from pathlib import Path

    from skygraph.pipelines import TrackRequest, run_track

    request = TrackRequest(video=Path("flight/video.mp4"), camera=Path("flight/camera.yaml"),
                           site=Path("flight/site.yaml"), out=Path("out"), method="smoother")
    outcome = run_track(request)
    print(outcome.summary["frames_read"], outcome.partial, outcome.warnings)
    for path in outcome.written:
        print(path)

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
    "track_request_for_flight": "skygraph.paving.batch",
    # demo: simulate, track with every method, evaluate, report (skygraph demo)
    "DemoRequest": "skygraph.paving.demo",
    "DemoOutcome": "skygraph.paving.demo",
    "run_demo": "skygraph.paving.demo",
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
