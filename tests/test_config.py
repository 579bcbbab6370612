"""camera.yaml, site.yaml and vehicle.yaml: what loads, and what each mistake says."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from skygraph.frontend.types import CameraModel
from skygraph.config import load_camera, load_site, load_vehicle, save_camera, site_to_yaml
from skygraph.errors import ConfigError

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


def write(tmp_path, text, name="site.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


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
        (("marker_size: 0.50", "marker_size: -0.5"), "marker_size: expected a positive number, got -0.5"),
        (("marker_size: 0.50", "marker_size: big"), "marker_size: expected a number, got 'big'"),
        (("marker_size: 0.50", "marker_size: .nan"), "marker_size: expected a finite number"),
        (("id: 102", "id: 101"), "feature_markers[1].id: marker id 101 is used twice"),
        (("marker_id: 100", "marker_id: 103"), "targets[0].marker_id: marker id 103 is used twice"),
        (("position: [5.0, 8.0, 0.0]", "position: [5.0, 8.0]"), "feature_markers[1].position: expected a list of 3 numbers"),
        (("sigma: 0.02", "sigma: 0"), "feature_markers[2].sigma: expected a positive number"),
        (("marker_height: 1.10", "marker_height: -1"), "targets[0].marker_height: expected a number >= 0"),
        (("kind: roller", "kind: tank"), "targets[0].kind: expected one of roller, paver, vehicle, other, got 'tank'"),
        (("frame: enu", "frame: wgs84"), "origin: required when frame is wgs84"),
        (("frame: enu", "frame: utm"), "frame: expected one of enu, wgs84, got 'utm'"),
        (("name: roller1, ", ""), "targets[0].name: missing (required)"),
    ],
)
def test_site_mistakes_name_file_and_field(tmp_path, change, message):
    path = write(tmp_path, GOOD_SITE.replace(*change))
    with pytest.raises(ConfigError) as caught:
        load_site(path)
    assert str(caught.value).startswith(f"{path}: ")
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)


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


def test_too_few_or_collinear_feature_markers_warn(tmp_path, capsys):
    few = GOOD_SITE.replace("  - {id: 104, position: [15.0, 8.0, 0.1]}\n", "")
    load_site(write(tmp_path, few))
    assert "3 feature marker(s); the per-frame PnP method needs at least 4" in capsys.readouterr().err
    collinear = GOOD_SITE.replace("[5.0, 8.0, 0.0]", "[5.0, 0.0, 0.0]").replace("[15.0, 8.0, 0.1]", "[15.0, 0.05, 0.1]")
    load_site(write(tmp_path, collinear))
    assert "nearly) collinear" in capsys.readouterr().err
    load_site(write(tmp_path, GOOD_SITE))
    assert capsys.readouterr().err == ""


def test_camera_yaml_round_trip(tmp_path):
    K = np.array([[1000.0, 0, 640.5], [0, 1001.0, 360.25], [0, 0, 1]])
    camera = CameraModel(1280, 720, K, [-0.1, 0.02, 0.001, -0.002, 0.003], rms_px=0.21)
    save_camera(tmp_path / "camera.yaml", camera)
    again = load_camera(tmp_path / "camera.yaml")
    assert (again.width_px, again.height_px, again.rms_px) == (1280, 720, 0.21)
    np.testing.assert_array_equal(again.camera_matrix, K)
    np.testing.assert_array_equal(again.dist_coeffs, camera.dist_coeffs)


def test_camera_yaml_mistakes(tmp_path):
    bad = write(tmp_path, "%YAML:1.0\n---\nimage_width: 640\n", "camera.yaml")
    with pytest.raises(ConfigError, match="missing image_height, camera_matrix, distortion_coefficients"):
        load_camera(bad)
    garbage = tmp_path / "garbage.yaml"
    garbage.write_bytes(b"\x00\x01binary")
    with pytest.raises(ConfigError, match="not an OpenCV FileStorage file"):
        load_camera(garbage)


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



def test_vehicle_loads_and_checks_geometry(tmp_path):
    vehicle = load_vehicle(write(tmp_path, GOOD_VEHICLE, "vehicle.yaml"))
    assert vehicle.marker_offset_m == (1.30, 0.0) and vehicle.marker_yaw_deg == 0.0
    with pytest.raises(ConfigError, match="marker_offset: the marker centre .* lies outside the car's footprint"):
        load_vehicle(write(tmp_path, GOOD_VEHICLE.replace("[1.30, 0.0]", "[9.0, 0.0]"), "vehicle.yaml"))
    with pytest.raises(ConfigError, match="rear_overhang: expected less than the length"):
        load_vehicle(write(tmp_path, GOOD_VEHICLE.replace("rear_overhang: 0.95", "rear_overhang: 5.0"), "vehicle.yaml"))
    with pytest.raises(ConfigError, match="length: missing"):
        load_vehicle(write(tmp_path, GOOD_VEHICLE.replace("length: 4.70\n", ""), "vehicle.yaml"))
