"""camera.yaml, site.yaml, vehicle.yaml and detector.yaml: what loads, what each mistake
says, what the writers write, and the JSON Schemas the models give."""

from __future__ import annotations

import textwrap
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import yaml

from skygraph.config import (
    CameraFile, SiteFile, VehicleFile, load_camera, load_site, load_vehicle, save_camera, site_to_yaml, vehicle_to_yaml,
)
from skygraph.config.detector import load_detector_config
from skygraph.config.schemas import DEFAULT_FOLDER, FILE_MODELS, json_schemas, schema_text
from skygraph.errors import ConfigError, collect_warnings
from skygraph.frontend.types import CameraModel, FeatureMarker, Site, Target, Vehicle

ROOT = Path(__file__).resolve().parents[1]

GOOD_SITE = """
dictionary: DICT_6X6_250
marker_size: 0.50
frame: enu
feature_markers:
  - {id: 101, position: [0.0, 0.0, 0.0], sigma: 0.05}
  - {id: 102, position: [5.0, 8.0, 0.0]}
  - {id: 103, position: [10.0, 0.0, 0.0], sigma: 0.02}
  - {id: 104, position: [15.0, 8.0, 0.1]}
targets:
  - {name: roller1, marker_id: 100, marker_height: 1.10, kind: roller, working_width: 2.0}
"""

GOOD_VEHICLE = """
dictionary: DICT_6X6_250
marker_id: 7
marker_size: 0.40
marker_height: 1.45
length: 4.70
width: 1.85
rear_overhang: 0.95
marker_offset: [1.30, 0.0]
"""


def write(tmp_path, text, name="site.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def error_of(load, path) -> str:
    with pytest.raises(ConfigError) as caught:
        load(path)
    text = str(caught.value)
    assert text.startswith(f"{path}: ") and "\n" not in text, text
    return text.removeprefix(f"{path}: ")


# --- site.yaml ------------------------------------------------------------------


def test_site_loads_with_defaults(tmp_path):
    site = load_site(write(tmp_path, GOOD_SITE))
    assert [m.marker_id for m in site.feature_markers] == [101, 102, 103, 104]
    assert site.feature_by_id()[102].sigma_m == 0.05  # the contract's default survey sigma
    roller = site.targets[0]
    assert (roller.marker_height_m, roller.marker_size_m, roller.kind, roller.working_width_m) == (1.10, 0.50, "roller", 2.0)
    assert site.known_ids() == {100, 101, 102, 103, 104}


def test_site_round_trips_through_yaml(tmp_path):
    site = load_site(write(tmp_path, GOOD_SITE))
    again = load_site(write(tmp_path, site_to_yaml(site), "again.yaml"))
    assert [(m.marker_id, m.sigma_m) for m in again.feature_markers] == [(m.marker_id, m.sigma_m) for m in site.feature_markers]
    for a, b in zip(site.feature_markers, again.feature_markers):
        np.testing.assert_allclose(a.site_t_marker, b.site_t_marker)
    assert again.targets == site.targets


def test_site_to_yaml_writes_the_simulators_layout():
    site = Site("DICT_6X6_250", 0.5, (FeatureMarker(10, [-0.2249671, 4.7122, -0.006858], 0.05),),
                (Target("roller1", 0, 1.1, 0.5, "roller", 2.0), Target("paver", 1, 2, 0.5)), (52.23631, 6.86102, 85.0))
    assert site_to_yaml(site) == textwrap.dedent("""\
        dictionary: DICT_6X6_250
        marker_size: 0.5
        frame: enu
        feature_markers:
        - id: 10
          position: [-0.224967, 4.7122, -0.006858]
          sigma: 0.05
        targets:
        - {name: roller1, marker_id: 0, marker_height: 1.1, marker_size: 0.5, kind: roller,
          working_width: 2.0}
        - {name: paver, marker_id: 1, marker_height: 2, marker_size: 0.5, kind: other}
        origin: [52.23631, 6.86102, 85.0]
        """)


def test_null_is_an_absent_field(tmp_path):
    site = load_site(write(tmp_path, GOOD_SITE.replace("sigma: 0.02", "sigma: null")))
    assert site.feature_by_id()[103].sigma_m == 0.05


def test_a_repeated_key_is_refused_with_its_lines_not_silently_last_wins(tmp_path):
    text = GOOD_SITE.replace("marker_size: 0.50", "marker_size: 9\nmarker_size: 0.25")
    path = write(tmp_path, text)
    first = text.splitlines().index("marker_size: 9") + 1
    with pytest.raises(ConfigError, match=rf"{path}: line {first + 1}: marker_size given twice "
                                          rf"\(lines {first} and {first + 1}\)"):
        load_site(path)


def test_wgs84_site_is_converted_geodetically_to_enu(tmp_path):
    # 1e-4 degrees of latitude is ~11.1 m north; of longitude at 52 deg N, ~6.9 m east.
    text = """
    dictionary: DICT_4X4_50
    marker_size: 0.5
    frame: wgs84
    origin: [52.23631, 6.86102, 40.0]
    feature_markers:
      - {id: 1, position: [52.23631, 6.86102, 40.0]}
      - {id: 2, position: [52.23641, 6.86102, 40.0]}
      - {id: 3, position: [52.23631, 6.86112, 40.0]}
      - {id: 4, position: [52.23641, 6.86112, 40.5]}
    """
    site = load_site(write(tmp_path, text))
    east_north_up = {m.marker_id: m.site_t_marker for m in site.feature_markers}
    np.testing.assert_allclose(east_north_up[1], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(east_north_up[2], [0, 11.13, 0], atol=0.02)
    np.testing.assert_allclose(east_north_up[3], [6.83, 0, 0], atol=0.03)
    assert east_north_up[4][2] == pytest.approx(0.5, abs=0.01)
    assert site.origin_lla == (52.23631, 6.86102, 40.0)


@pytest.mark.parametrize(
    "change, message",
    [
        (("DICT_6X6_250", "DICT_7X7_9"), "dictionary: unknown marker dictionary 'DICT_7X7_9'"),
        (("DICT_6X6_250", "250"), "dictionary: expected a text value, got 250"),
        (("marker_size: 0.50", "marker_size: -0.5"), "marker_size: expected a positive number, got -0.5"),
        (("marker_size: 0.50", "marker_size: big"), "marker_size: expected a number, got 'big'"),
        (("marker_size: 0.50", "marker_size: true"), "marker_size: expected a number, got True"),
        (("marker_size: 0.50", "marker_size: .nan"), "marker_size: expected a finite number, got nan"),
        (("marker_size: 0.50", "marker_size: 500"), "marker_size: expected at most 10 (metres), got 500"),
        (("id: 102", "id: 101"), "feature_markers[1].id: marker id 101 is used twice (also by feature_markers[0])"),
        (("id: 102", "id: 102.0"), "feature_markers[1].id: expected an integer, got 102.0"),
        (("id: 102", "id: -2"), "feature_markers[1].id: expected an integer >= 0, got -2"),
        (("id: 102", "id: 250"), "feature_markers[1].id: expected a marker id of DICT_6X6_250, 0 to 249, got 250"),
        (("marker_id: 100", "marker_id: 103"), "targets[0].marker_id: marker id 103 is used twice"),
        (("position: [5.0, 8.0, 0.0]", "position: [5.0, 8.0]"),
         "feature_markers[1].position: expected a list of 3 numbers, got [5.0, 8.0]"),
        (("position: [5.0, 8.0, 0.0]", "position: [5.0, .inf, 0.0]"),
         "feature_markers[1].position: expected 3 finite numbers, got [5.0, inf, 0.0]"),
        (("position: [5.0, 8.0, 0.0]", "position: [5.0e+6, 8.0, 0.0]"),
         "feature_markers[1].position: expected a marker within 100 km of the origin"),
        (("sigma: 0.02", "sigma: 0"), "feature_markers[2].sigma: expected a positive number, got 0"),
        (("marker_height: 1.10", "marker_height: -1"), "targets[0].marker_height: expected a number >= 0, got -1"),
        (("kind: roller", "kind: tank"), "targets[0].kind: expected one of roller, paver, vehicle, other, got 'tank'"),
        (("kind: roller", "kind: 3"), "targets[0].kind: expected a text value, got 3"),
        (("name: roller1", "name: camera"), "targets[0].name: 'camera' is reserved"),
        (("name: roller1", "name: a/b"), "targets[0].name: expected a plain name usable as a file name"),
        (("frame: enu", "frame: wgs84"), "origin: required when frame is wgs84"),
        (("frame: enu", "frame: utm"), "frame: expected one of enu, wgs84, got 'utm'"),
        (("frame: enu", "frame: enu\norigin: [152.0, 6.0, 0.0]"),
         "origin: expected latitude in [-90, 90] and longitude in [-180, 180] degrees, got [152.0, 6.0, 0.0]"),
        (("name: roller1, ", ""), "targets[0].name: missing (required)"),
        (("targets:\n", "targets:\n  - null\n"), "targets[0]: expected a mapping, got None"),
        (("targets:\n", "targets: roller\nother:\n"), "targets: expected a list, got 'roller'"),
    ],
)
def test_site_mistakes_name_file_and_field(tmp_path, change, message):
    text = GOOD_SITE.replace(*change)
    assert text != GOOD_SITE
    assert error_of(load_site, write(tmp_path, text)).startswith(message)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty file"),
        ("- just\n- a list\n", "expected a YAML mapping"),
        ("dictionary: [unclosed\n", "malformed YAML at line"),
    ],
)
def test_unusable_yaml_files(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        load_site(write(tmp_path, text))


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_site(tmp_path / "nope.yaml")


def test_unknown_fields_are_ignored_with_a_warning_naming_where(tmp_path):
    text = GOOD_SITE.replace("marker_size: 0.50", "marker_size: 0.50\nmarker_sise: 0.6").replace(
        "sigma: 0.02", "sigma: 0.02, sgima: 0.1, colour: red")
    path = write(tmp_path, text)
    with collect_warnings() as warned:
        site = load_site(path)
    assert warned == [f"{path}: file: ignoring unknown field(s) marker_sise",
                      f"{path}: feature_markers[2]: ignoring unknown field(s) colour, sgima"]
    assert site.feature_by_id()[103].sigma_m == 0.02


def test_too_few_or_collinear_feature_markers_warn(tmp_path):
    few = GOOD_SITE.replace("  - {id: 104, position: [15.0, 8.0, 0.1]}\n", "")
    collinear = GOOD_SITE.replace("[5.0, 8.0, 0.0]", "[5.0, 0.0, 0.0]").replace("[15.0, 8.0, 0.1]", "[15.0, 0.05, 0.1]")
    for text, expected in ((few, "3 feature marker(s); the per-frame PnP method needs at least 4"),
                           (collinear, "nearly) collinear")):
        with collect_warnings() as warned:
            load_site(write(tmp_path, text))
        assert len(warned) == 1 and expected in warned[0]
    with collect_warnings() as warned:
        load_site(write(tmp_path, GOOD_SITE))
    assert warned == []


# --- vehicle.yaml -----------------------------------------------------------------


def test_vehicle_loads_and_round_trips_through_yaml(tmp_path):
    vehicle = load_vehicle(write(tmp_path, GOOD_VEHICLE, "vehicle.yaml"))
    assert vehicle == Vehicle("DICT_6X6_250", 7, 0.40, 1.45, 4.70, 1.85, 0.95, (1.30, 0.0), 0.0)
    assert vehicle_to_yaml(vehicle) == textwrap.dedent("""\
        dictionary: DICT_6X6_250
        marker_id: 7
        marker_size: 0.4
        marker_height: 1.45
        length: 4.7
        width: 1.85
        rear_overhang: 0.95
        marker_offset: [1.3, 0.0]
        marker_yaw_deg: 0.0
        """)
    assert load_vehicle(write(tmp_path, vehicle_to_yaml(vehicle), "again.yaml")) == vehicle


@pytest.mark.parametrize(
    "change, message",
    [
        (("[1.30, 0.0]", "[9.0, 0.0]"), "marker_offset: the marker centre [9.0, 0.0] lies outside the car's footprint"),
        (("[1.30, 0.0]", "[1.3, 0.0, 0.0]"), "marker_offset: expected a list of 2 numbers, got [1.3, 0.0, 0.0]"),
        (("rear_overhang: 0.95", "rear_overhang: 5.0"),
         "rear_overhang: expected less than the length (4.7 m), got 5.0"),
        (("length: 4.70\n", ""), "length: missing (required)"),
        (("length: 4.70", "length: long"), "length: expected a number, got 'long'"),
        (("width: 1.85", "width: -1.85"), "width: expected a positive number, got -1.85"),
        (("marker_height: 1.45", "marker_height: 1.0e+6"), "marker_height: expected at most 10 (metres), got 1e+06"),
        (("marker_id: 7", "marker_id: seven"), "marker_id: expected an integer, got 'seven'"),
        (("marker_id: 7", "marker_id: 900"), "marker_id: expected a marker id of DICT_6X6_250, 0 to 249, got 900"),
        (("dictionary: DICT_6X6_250", "dictionary: DICT_6X6_2500"), "dictionary: unknown marker dictionary"),
        (("marker_offset", "marker_yaw_deg: .nan\nmarker_offset"), "marker_yaw_deg: expected a finite number, got nan"),
    ],
)
def test_vehicle_mistakes_name_file_and_field(tmp_path, change, message):
    text = GOOD_VEHICLE.replace(*change)
    assert text != GOOD_VEHICLE
    assert error_of(load_vehicle, write(tmp_path, text, "vehicle.yaml")).startswith(message)


# --- camera.yaml ------------------------------------------------------------------

K = np.array([[1000.0, 0, 640.5], [0, 1001.0, 360.25], [0, 0, 1]])


@pytest.fixture
def camera_yaml(tmp_path) -> Path:
    save_camera(tmp_path / "camera.yaml", CameraModel(1280, 720, K, [-0.1, 0.02, 0.001, -0.002, 0.003], rms_px=0.21))
    return tmp_path / "camera.yaml"


def test_camera_yaml_round_trip(camera_yaml):
    again = load_camera(camera_yaml)
    assert (again.width_px, again.height_px, again.rms_px) == (1280, 720, 0.21)
    np.testing.assert_array_equal(again.camera_matrix, K)
    np.testing.assert_array_equal(again.dist_coeffs, [-0.1, 0.02, 0.001, -0.002, 0.003])


@pytest.mark.parametrize(
    "change, message",
    [
        (("image_width: 1280", "image_width: wide"), "image_width: expected a positive integer, got 'wide'"),
        (("image_width: 1280", "image_width: 0"), "image_width: expected a positive integer, got 0.0"),
        (("image_height: 720", "image_height: 720.5"), "image_height: expected a positive integer, got 720.5"),
        (("rows: 3\n   cols: 3", "rows: 2\n   cols: 3"),
         "camera_matrix: expected an !!opencv-matrix whose rows x cols match its data"),
        (("data: [ 1000.", "data: [ x, 1000."),
         "camera_matrix: expected an !!opencv-matrix whose rows x cols match its data"),
        (("rows: 3\n   cols: 3\n   dt: d\n   data: [ 1000., 0., 640.5, 0., 1001., 360.25, 0., 0., 1. ]",
          "rows: 2\n   cols: 2\n   dt: d\n   data: [ 1000., 0., 640.5, 0. ]"),
         "camera_matrix: expected a 3x3 matrix, got (2, 2)"),
        (("cols: 5\n   dt: d\n   data: [ -0.1", "cols: 3\n   dt: d\n   data: [ -0.1"),
         "distortion_coefficients: expected an !!opencv-matrix whose rows x cols match its data"),
        (("data: [ 1000.", "data: [ -1000."), "camera_matrix: fx: expected a focal length of 1 to 1e+06 pixels, got -1000"),
        (("image_width: 1280\nimage_height: 720\n", ""), "missing image_width, image_height"),
    ],
)
def test_camera_yaml_mistakes_name_file_and_field(camera_yaml, change, message):
    text = camera_yaml.read_text()
    assert change[0] in text
    camera_yaml.write_text(text.replace(*change))
    assert error_of(load_camera, camera_yaml).startswith(message)


def test_camera_yaml_that_is_no_filestorage(tmp_path):
    bad = write(tmp_path, "%YAML:1.0\n---\nimage_width: 640\n", "camera.yaml")
    assert error_of(load_camera, bad) == "missing image_height, camera_matrix, distortion_coefficients"
    garbage = tmp_path / "garbage.yaml"
    garbage.write_bytes(b"\x00\x01binary")
    assert error_of(load_camera, garbage).startswith("not an OpenCV FileStorage file")


# --- detector.yaml ----------------------------------------------------------------


@pytest.mark.parametrize(
    "text, message",
    [
        ("adaptiveThreshWinSizeMax: 100000000000\n",
         "adaptiveThreshWinSizeMax: expected an integer that fits a C int (|value| < 2^31), got 100000000000"),
        ("minMarkerPerimeterRat: 0.1\n", "minMarkerPerimeterRat: not an OpenCV DetectorParameters field (did you mean"),
        ("minMarkerPerimeterRate: .nan\n", "minMarkerPerimeterRate: expected a finite number"),
        ("%YAML:1.0\n---\n", "no detector parameters in the file"),
    ],
)
def test_detector_mistakes_name_file_and_field(tmp_path, text, message):
    assert error_of(load_detector_config, write(tmp_path, text, "detector.yaml")).startswith(message)


def test_detector_overrides_keep_the_files_order_and_names(tmp_path):
    path = write(tmp_path, "minMarkerPerimeterRate: 0.01\ncornerRefinementMethod: subpix\ndetectInvertedMarker: 1\n",
                 "detector.yaml")
    overrides = load_detector_config(path)
    assert list(overrides.items()) == [("minMarkerPerimeterRate", 0.01), ("cornerRefinementMethod", 1),
                                       ("detectInvertedMarker", True)]


# --- JSON Schemas -----------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(FILE_MODELS))
def test_the_committed_json_schemas_are_the_ones_the_models_give(name):
    committed = DEFAULT_FOLDER / f"{name}.schema.json"
    assert committed.parent == ROOT / "docs" / "schemas"
    assert committed.read_text(encoding="utf-8") == schema_text(json_schemas()[name]), (
        f"{committed} is stale: write it again with `.venv/bin/python -m skygraph.config.schemas`")


def test_files_the_writers_write_follow_their_schemas_and_mistakes_do_not(tmp_path, camera_yaml):
    schemas = json_schemas()
    for schema in schemas.values():
        jsonschema.Draft202012Validator.check_schema(schema)
    site = yaml.safe_load(site_to_yaml(load_site(write(tmp_path, GOOD_SITE))))
    vehicle = yaml.safe_load(GOOD_VEHICLE)
    jsonschema.validate(site, schemas["site"])
    jsonschema.validate(vehicle, schemas["vehicle"])
    jsonschema.validate({"minMarkerPerimeterRate": 0.01, "cornerRefinementMethod": "subpix"}, schemas["detector"])
    camera = CameraFile.model_json_schema()  # what the loader reads of camera.yaml, a matrix as rows, cols, data
    assert set(camera["required"]) == {"image_width", "image_height", "camera_matrix", "distortion_coefficients"}
    # The bounds the loaders enforce are the schema's.
    for document, schema in ((dict(site, marker_size=-0.5), schemas["site"]),
                             (dict(vehicle, marker_height=1e6), schemas["vehicle"]),
                             (dict(site, frame="utm"), schemas["site"]),
                             ({"adaptiveThreshWinSizeMax": 2**40}, schemas["detector"]),
                             ({"minMarkerPerimeterRat": 0.1}, schemas["detector"])):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(document, schema)


def test_each_model_converts_to_the_estimations_type_and_back():
    site = Site("DICT_4X4_50", 0.5, (FeatureMarker(1, [1.0, 2.0, 0.0], 0.02),),
                (Target("roller1", 2, 1.1, 0.4, "roller", None),), (52.0, 6.0, 10.0))
    again = SiteFile.from_site(site).to_site(Path("site.yaml"))
    assert again.targets == site.targets and again.origin_lla == site.origin_lla
    assert again.feature_markers[0].marker_id == 1 and again.feature_markers[0].site_t_marker.tolist() == [1, 2, 0]
    vehicle = Vehicle("DICT_4X4_50", 3, 0.4, 1.5, 4.5, 1.8, 0.9, (1.2, 0.0), 90.0)
    assert VehicleFile.from_vehicle(vehicle).to_vehicle() == vehicle
