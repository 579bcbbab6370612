"""The public pipeline API (skygraph.pipelines): typed requests checked when made, with
the command's one-line errors, and an index whose names all resolve."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from skygraph.errors import InputError
from skygraph.paving.request import CHOICES, OPTIONS, TrackRequest

FILES = dict(video=Path("v.mp4"), camera=Path("camera.yaml"), site=Path("site.yaml"), out=Path("out"))


@pytest.mark.parametrize("fields, line", [
    (dict(max_frames=0), "--max-frames: expected a positive number of frames, got 0"),
    (dict(method="kalman"), "--method: expected one of pnp, filter, smoother, got 'kalman'"),
    (dict(rts=True), "--rts: expected --method filter (the RTS pass smooths the filter), got --method smoother"),
    (dict(method="filter", online=True), "--online: expected --method smoother (the filter is online already), "
                                         "got --method filter"),
    (dict(plane_z0=True), "--plane-z0: expected --method pnp (the paper's z = 0 plane would bias the smoother's "
                          "measurements), got --method smoother"),
    (dict(method="pnp", refine_intrinsics=True), "--refine-intrinsics: expected --method smoother (only the factor "
                                                 "graph refines the intrinsics), got --method pnp"),
    (dict(srt_utc_offset_h=15.0), "--srt-utc-offset: expected hours between -14 and 14, got 15"),
    (dict(gps=(("roller1", "a.csv"), ("roller1", "b.csv"))), "--gps: expected one log per target, got two for "
                                                              "'roller1'"),
    (dict(log_image_rate_hz=-1.0), "--log-image-rate: image rate: expected >= 0 Hz, got -1.0"),
    (dict(log_image_width_px=8), "--log-image-width: image width: expected at least 16 px, got 8"),
    (dict(homography="orb"), "--homography: expected one of klt, sift, off, got 'orb'"),
])
def test_a_track_request_with_a_bad_field_raises_the_commands_line(fields, line):
    with pytest.raises(InputError) as caught:
        TrackRequest(**FILES, **fields)
    assert str(caught.value) == line


@pytest.mark.slow
def test_the_command_gives_the_same_line_for_the_same_mistake(tmp_path):
    done = subprocess.run([sys.executable, "-m", "skygraph", "track", "v.mp4", "--camera", "c.yaml", "--site",
                           "s.yaml", "--out", "o", "--max-frames", "0"], capture_output=True, text=True, cwd=tmp_path,
                          timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == "skygraph: error: --max-frames: expected a positive number of " \
                                                   "frames, got 0"


def test_a_track_request_takes_strings_for_paths_and_a_mapping_for_gps():
    request = TrackRequest(video="v.mp4", camera="camera.yaml", site="site.yaml", out="out",
                           gps={"roller1": "gps/r1.csv"})
    assert request.video == Path("v.mp4") and request.out == Path("out")
    assert request.gps == (("roller1", Path("gps/r1.csv")),)
    with pytest.raises(dataclasses.FrozenInstanceError):
        request.method = "pnp"


def test_every_option_of_track_is_a_request_field_with_the_same_default():
    from skygraph.cli.track import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    actions = [a for a in parser._actions if a.dest != "help"]
    given = [a.option_strings[0] if a.option_strings else a.metavar for a in actions]
    assert given == [option for option, _ in OPTIONS.values()]  # every option, in --help's order
    assert set(OPTIONS) == {f.name for f in dataclasses.fields(TrackRequest)}
    for action, (name, (option, kind)) in zip(actions, OPTIONS.items()):
        if kind == "choice":
            assert tuple(action.choices) == CHOICES[name] and action.default == getattr(TrackRequest, name)
        elif kind in ("int", "float") and action.default is not None:
            assert action.default == getattr(TrackRequest, name), option


def test_the_requests_choices_and_log_defaults_are_the_pipelines():
    from skygraph.logs.base import LogSettings
    from skygraph.paving.solve import METHODS

    assert CHOICES["method"] == METHODS
    assert (TrackRequest.log_image_rate_hz, TrackRequest.log_image_width_px) == (LogSettings.image_rate_hz,
                                                                                 LogSettings.image_width_px)


def test_the_command_line_of_a_request_is_read_back_as_the_same_request():
    from skygraph.cli import build_parser
    from skygraph.cli.track import request_from_args

    request = TrackRequest(**FILES, method="filter", rts=True, detector_params=Path("d.yaml"), max_frames=5,
                           srt_utc_offset_h=2.5, homography="sift", log_image_rate_hz=1.5, log_start_time_ns=7,
                           report=False)
    args = build_parser("track").parse_args(["track", *request.command_line()])
    assert request_from_args(args) == request
    smoother = TrackRequest(**FILES, gps=(("roller1", Path("r.csv")),), telemetry=Path("f.SRT"),
                            video_start_utc_ns=1_718_184_600_387_000_000)
    assert request_from_args(build_parser("track").parse_args(["track", *smoother.command_line()])) == smoother


def test_every_name_of_the_index_resolves():
    import skygraph.pipelines as pipelines

    missing = []
    for name in pipelines.__all__:
        try:
            getattr(pipelines, name)
        except (ImportError, AttributeError) as exc:
            missing.append(f"{name}: {exc}")
    assert not missing, missing


def test_importing_the_index_loads_no_pipeline():
    done = subprocess.run([sys.executable, "-c", "import sys, skygraph.pipelines; "
                           "print(sorted(m for m in sys.modules if m.startswith(('skygraph.paving', 'cv2', 'gtsam'))))"],
                          capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "[]", done.stderr


def test_warnings_print_in_the_commands_form_and_are_listed_per_thread(capsys):
    import io
    import threading

    from skygraph.errors import collect_warnings, route_warnings, show_warnings, warn

    show_warnings()
    show_warnings()  # twice: still one line per warning
    with collect_warnings() as mine:
        warn("two   spaces\nand a newline")
        other = threading.Thread(target=warn, args=("from another thread",))
        other.start()
        other.join()
    assert mine == ["two spaces and a newline"]
    assert capsys.readouterr().err == ("skygraph: warning: two spaces and a newline\n"
                                       "skygraph: warning: from another thread\n")
    log = io.StringIO()
    with route_warnings(log):
        warn("for the log only")
    assert log.getvalue() == "skygraph: warning: for the log only\n" and capsys.readouterr().err == ""
