"""Bad input and faults over every command and file type of the contract (the cases of
scripts/bad_input_report.py): a one-line error naming the file, exit 2, or, for a
recoverable input, a warning with a count and the right result from the rest; no
traceback anywhere; nothing outside the run's output changed (checksums of every
fixture file before and after). Plus property-based fuzzing of the config parsers
(the log parsers are fuzzed in tests/test_gps.py and tests/test_srt.py)."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skygraph.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "bad_input_report.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("bad_input_report", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bad_input_report"] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


report = _load_script()
CASES = {case.name: case for case in report.CASES}


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    return report.build_fixtures(tmp_path_factory.mktemp("bad_input_fixtures"))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_answered_in_one_line_or_recovered_from(name, fixtures, tmp_path):
    case = CASES[name]
    if case.needs_non_root and report.IS_ROOT:
        pytest.skip("running as root: file modes (chmod 000, 555) do not stop root")
    answer, named = report.run_case(case, fixtures, tmp_path / name)
    assert "Traceback" not in answer.stderr, answer.stderr
    problems = report.judge(case, answer, named, fixtures, tmp_path / name)
    assert not problems, f"{problems}\n{answer.stderr}"


def test_every_command_and_file_type_of_the_contract_is_tried():
    commands = {case.command for case in CASES.values()}
    assert commands >= {"calibrate", "detect", "simulate", "track", "evaluate", "replay", "report", "park", "demo",
                        "batch", "merge"}
    types = {case.file_type for case in CASES.values()}
    assert types >= {"camera.yaml", "site.yaml", "vehicle.yaml", "detector.yaml", "video", "NMEA", "GNSS CSV", "SRT",
                     "run.mcap", "image"}
    recoverable = {case.name for case in CASES.values() if case.expect == "warning"}
    # Each recoverable damage is checked for the result from the rest, not only for its warning.
    assert {"video_corrupt_frame", "video_truncated", "nmea_broken_lines", "csv_broken_rows",
            "srt_broken_block"} <= recoverable
    assert all(CASES[n].check is not None for n in ("video_corrupt_frame", "video_truncated", "nmea_broken_lines"))


#: One case (at least) for each item of issue 16 that a command line can show.
ISSUE_16_CASES = {
    # outputs that never touch inputs
    "out_holds_gps_log", "out_is_flight_with_its_inputs", "out_is_a_flight_with_truth", "out_is_truth",
    "park_out_holds_vehicle", "out_locked_by_another_run", "park_out_locked_by_another_run",
    "site_target_names_collide", *(f"site_target_named_{n}" for n in ("features", "camera", "summary", "run",
                                                                        "manifest", "qc", "report")),
    "rerun_with_a_target_renamed",
    # every OS error one line
    "track_out_under_a_file", "replay_export_under_a_file", "simulate_out_under_a_file", "track_out_read_only",
    "track_out_name_too_long", "simulate_out_name_too_long", "report_out_is_a_directory",
    "track_dictionary_file_malformed", "detect_dictionary_file_malformed", "replay_export_flipped_bits",
    "track_log_start_time_overflow", "reproduce_parking_out_empty_dir", "track_disk_full", "simulate_disk_full",
    "replay_export_disk_full", "detect_out_is_its_image", "report_out_is_its_summary",
    # wrong or silent answers
    "srt_far_from_the_site", "nmea_another_continent", "nmea_partly_far", "nmea_another_day", "params_foreign_file", "batch_params_foreign_file",
    "camera_focal_tiny", "camera_rms_negative", "site_duplicate_key", "srt_not_utf8",
    "video_truncated_own_lines_only", "batch_video_truncated_own_lines_only", "video_variable_frame_rate",
    "merge_reference_not_ambiguous", "detect_repeated_ids_apriltag", "detect_repeated_ids_diamonds",
    "detect_repeated_ids_with_a_site",
    "site_nothing_to_place", "path_with_a_newline", "replay_export_writes_qc_csvs", "ctrl_c_at_the_first_frame",
}


def test_every_item_of_issue_16_has_its_case():
    assert ISSUE_16_CASES <= set(CASES), sorted(ISSUE_16_CASES - set(CASES))


# --- the checksums: nothing outside a run's output changes ---------------------


@pytest.fixture
def tiny_fixtures(tmp_path):
    """Fixtures of one black frame: enough for `detect`, which writes only its --out."""
    import cv2
    import numpy as np

    root = tmp_path / "fixtures"
    root.mkdir()
    frame = root / "frame0.png"
    cv2.imwrite(str(frame), np.zeros((48, 64, 3), np.uint8))
    return report.Fixtures(root, root / "flight", root / "tracked", root / "roller1.csv", root / "flight.avi", frame,
                           root / "tracked_avi")


def _detect_case(name, during, expect="ok", build=None):
    def detect(fx, d):
        return [str(fx.frame_png), "--dictionary", "DICT_6X6_250", "--out", str(d / "out" / "found.jsonl")], ""

    return report.Case(name, "detect", "image", "a run and a fault beside it", build or detect, expect,
                       during=during)


@contextlib.contextmanager
def _writes(path, text="x"):
    """While the command runs, something else writes `path` (the run's doing, to the checksums)."""
    yield
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)


def _judged(case, fixtures, tmp_path):
    answer, named = report.run_case(case, fixtures, tmp_path / case.name)
    return answer, report.judge(case, answer, named, fixtures, tmp_path / case.name)


def test_a_run_that_writes_only_its_out_touches_nothing(tiny_fixtures, tmp_path):
    answer, problems = _judged(_detect_case("clean", None), tiny_fixtures, tmp_path)
    assert answer.exit_code == 0 and answer.touched == () and problems == []


@contextlib.contextmanager
def _removes(path):
    yield
    Path(path).unlink()


#: Faults beside a clean run, as if the run did them: each must be caught by the checksums.
_BESIDE = {
    "added": lambda fx, d: _writes(d / "beside.txt"),
    "changed": lambda fx, d: _writes(fx.frame_png, "overwritten"),
    "removed": lambda fx, d: _removes(fx.frame_png),
}


@pytest.mark.parametrize("how", list(_BESIDE))
def test_a_file_changed_added_or_removed_outside_out_fails_the_case(tiny_fixtures, tmp_path, how):
    answer, problems = _judged(_detect_case(how, _BESIDE[how]), tiny_fixtures, tmp_path)
    assert len(answer.touched) == 1 and answer.touched[0].endswith(how), answer.touched
    assert any(p.startswith("outside its output: ") for p in problems), problems


def test_an_input_inside_out_is_protected_and_a_refused_run_leaves_out_as_it_was(tiny_fixtures, tmp_path):
    def inside_out(fx, d):
        out = d / "out"
        out.mkdir()
        (out / "earlier.csv").write_text("an earlier run's file\n")
        image = out / "frame.png"
        image.write_bytes(fx.frame_png.read_bytes())
        return [str(image), "--dictionary", "DICT_6X6_250", "--out", str(out)], ""

    # A run that writes its outputs may replace an earlier run's file in --out, never an input there.
    replaced = _detect_case("replaced", lambda fx, d: _writes(d / "out" / "earlier.csv", "new"), build=inside_out)
    assert _judged(replaced, tiny_fixtures, tmp_path)[0].touched == ()
    overwritten = _detect_case("overwritten", lambda fx, d: _writes(d / "out" / "frame.png"), build=inside_out)
    assert [t.rsplit("/", 1)[-1] for t in _judged(overwritten, tiny_fixtures, tmp_path)[0].touched] == \
        ["frame.png changed"]
    # A refused run (an error expected) leaves what --out held as it was.
    refused = _detect_case("refused", lambda fx, d: _writes(d / "out" / "earlier.csv", "new"), "error",
                           build=inside_out)
    assert [t.rsplit("/", 1)[-1] for t in _judged(refused, tiny_fixtures, tmp_path)[0].touched] == \
        ["earlier.csv changed"]


@pytest.mark.slow
def test_the_shared_fixtures_are_read_only(fixtures):
    files = [p for p in fixtures.root.rglob("*") if p.is_file()]
    assert files and all(p.stat().st_mode & 0o222 == 0 for p in files)


def test_the_committed_record_holds_every_case():
    record = json.loads((ROOT / "results" / "bad_inputs.json").read_text())
    assert [r["name"] for r in record["results"]] == list(CASES)
    assert record["tracebacks"] == 0
    assert all(r["as_expected"] for r in record["results"] if r["answered"] != "skipped")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["video_corrupt_frame", "site_position_absurd"])
def test_the_console_script_gives_the_same_answer(name, fixtures, tmp_path):
    """The real process, not skygraph.cli.main in this one: nothing else reaches stderr's last line."""
    case = CASES[name]
    argv, named = case.build(fixtures, tmp_path)
    done = subprocess.run([sys.executable, "-m", "skygraph", case.command, *argv], capture_output=True,
                          text=True, timeout=120)
    assert "Traceback" not in done.stderr
    if case.expect == "error":
        last = done.stderr.strip().splitlines()[-1]
        assert done.returncode == 2 and last.startswith(f"skygraph: error: {named}: "), done.stderr
    else:
        assert done.returncode == 0
        assert any(line.startswith("skygraph: warning: ") and case.fragments[0] in line
                   for line in done.stderr.splitlines()), done.stderr


# --- fuzzing the config parsers ------------------------------------------------

_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from(["DICT_6X6_250", "DICT_APRILTAG_36h11", "enu", "wgs84", "roller", ".nan", "-.inf"]),
)
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                       max_leaves=12)
_GOOD_SITE = {
    "dictionary": "DICT_6X6_250", "marker_size": 0.5, "frame": "enu", "origin": [52.2, 6.8, 40.0],
    "feature_markers": [{"id": i, "position": [5.0 * i, 3.0 * (i % 2), 0.0], "sigma": 0.05} for i in range(1, 6)],
    "targets": [{"name": "roller1", "marker_id": 0, "marker_height": 1.1, "kind": "roller", "working_width": 2.0}],
}
_GOOD_VEHICLE = {"dictionary": "DICT_6X6_250", "marker_id": 7, "marker_size": 0.4, "marker_height": 1.45,
                 "length": 4.7, "width": 1.85, "rear_overhang": 0.95, "marker_offset": [1.3, 0.0]}


def _mutated(good: dict, data) -> dict:
    """`good` with a few fields (top level or in a list entry) replaced, dropped or added."""
    doc = json.loads(json.dumps(good))
    for _ in range(data.draw(st.integers(1, 3))):
        where = doc
        entries = [e for v in doc.values() if isinstance(v, list) for e in v if isinstance(e, dict)]
        if entries and data.draw(st.booleans()):
            where = data.draw(st.sampled_from(entries))
        known = sorted(str(k) for k in where)
        key = data.draw(st.one_of(st.sampled_from(known), st.text(max_size=8)) if known else st.text(max_size=8))
        if data.draw(st.integers(0, 4)) == 0:
            where.pop(key, None)
        else:
            where[key] = data.draw(_values)
    return doc


def _dump(doc) -> str:
    try:
        return yaml.safe_dump(doc, allow_unicode=True)
    except yaml.YAMLError:
        return "{}"


#: pydantic's own wording, which a user must never see (the loaders translate its errors).
PYDANTIC_WORDS = ("Input should", "Field required", "validation error", "Value error", "pydantic", "errors.pydantic.dev")


def _only_config_errors(load, path: Path) -> None:
    try:
        loaded = load(path)
    except ConfigError as exc:
        text = str(exc)
        assert text.startswith(f"{path}: ") and "\n" not in text, text
        assert not any(word in text for word in PYDANTIC_WORDS), text
        return
    return loaded


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_site_parser_raises_nothing_but_config_error_and_keeps_numbers_finite(tmp_path, data):
    from skygraph.config import load_site

    path = tmp_path / "site.yaml"
    path.write_text(_dump(_mutated(_GOOD_SITE, data)), encoding="utf-8")
    site = _only_config_errors(load_site, path)
    if site is not None:
        assert math.isfinite(site.marker_size_m) and site.marker_size_m > 0
        for marker in site.feature_markers:
            assert all(math.isfinite(v) for v in marker.site_t_marker) and marker.sigma_m > 0
        for target in site.targets:
            assert math.isfinite(target.marker_height_m) and target.marker_height_m >= 0


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_vehicle_parser_raises_nothing_but_config_error(tmp_path, data):
    from skygraph.config import load_vehicle

    path = tmp_path / "vehicle.yaml"
    path.write_text(_dump(_mutated(_GOOD_VEHICLE, data)), encoding="utf-8")
    vehicle = _only_config_errors(load_vehicle, path)
    if vehicle is not None:
        assert 0 < vehicle.width_m and vehicle.rear_overhang_m < vehicle.length_m


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(params=st.dictionaries(st.sampled_from(["minMarkerPerimeterRate", "adaptiveThreshWinSizeMin",
                                               "adaptiveThreshWinSizeMax", "cornerRefinementMethod",
                                               "detectInvertedMarker", "polygonalApproxAccuracyRate", "typo"]),
                              _scalars, max_size=4),
       filestorage=st.booleans())
def test_detector_config_parser_raises_nothing_but_config_error(tmp_path, params, filestorage):
    from skygraph.config.detector import load_detector_config

    path = tmp_path / "detector.yaml"
    if filestorage:  # OpenCV's own form, as writeDetectorParameters writes it (a header alone included)
        path.write_text("%YAML:1.0\n---\n" + "".join(f"{k}: {v!r}\n" for k, v in params.items()), encoding="utf-8")
    else:
        path.write_text(_dump(params), encoding="utf-8")
    _only_config_errors(load_detector_config, path)


_CAMERA = """%YAML:1.0
---
image_width: 640
image_height: 360
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 407.7, 0., 320.5, 0., 407.7, 178.8, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.102, 0.052, 0.0002, -0.0003, -0.011 ]
"""


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(st.integers(0, len(_CAMERA) - 1), st.integers(0, 6),
                                st.sampled_from(["", "x", "-", "9", "[", "]", ":", "\n", ".nan", "1e308", ",", " "])),
                      min_size=1, max_size=4))
def test_camera_parser_raises_nothing_but_config_error_on_mangled_filestorage(tmp_path, edits):
    from skygraph.config import load_camera

    text = _CAMERA
    for at, cut, insert in edits:
        at = min(at, len(text))
        text = text[:at] + insert + text[at + cut:]
    path = tmp_path / "camera.yaml"
    path.write_text(text, encoding="utf-8")
    camera = _only_config_errors(load_camera, path)
    if camera is not None:
        assert camera.width_px > 0 and camera.fx > 0 and math.isfinite(camera.fx)
