"""The parking flight: its truth in the map frame, its frames and `skygraph simulate parking`."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from skygraph.datasets.parking import ParkingConfig, simulate_parking
from skygraph.datasets.parking_lot import segments_hit, solids_in
from skygraph.datasets.scene import invert
from skygraph.datasets.video import probe_video
from skygraph.config import load_camera, load_vehicle
from skygraph.outputs import CAMERA_COLUMNS, read_camera_csv, read_csv
from skygraph.cli.specs import parse_noise
from skygraph.parking.simulate import write_parking_truth

pytestmark = pytest.mark.slow


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", "simulate", *args], capture_output=True, text=True,
                          timeout=300)


def _header(path: Path) -> list[str]:
    return path.read_text().splitlines()[0].split(",")


def _detect(image: np.ndarray) -> dict[int, np.ndarray]:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), params)
    corners, ids, _ = detector.detectMarkers(image)
    return {} if ids is None else {int(i): c.reshape(4, 2).astype(np.float64) for i, c in zip(ids.ravel(), corners)}


def _project(camera_yaml_camera, map_T_cam: np.ndarray, points_map: np.ndarray) -> np.ndarray:
    cam_T_map = invert(map_T_cam)
    rvec, _ = cv2.Rodrigues(cam_T_map[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(points_map, dtype=np.float64).reshape(-1, 3), rvec, cam_T_map[:3, 3],
                              camera_yaml_camera.camera_matrix, camera_yaml_camera.dist_coeffs)
    return uv.reshape(-1, 2)


def _grey_at(grey: np.ndarray, uv: np.ndarray) -> float:
    """Bilinear intensity of a 3x3 px patch centred on a sub-pixel position."""
    patch = cv2.getRectSubPix(grey, (3, 3), (float(uv[0]), float(uv[1])))
    return float(patch.mean())


@pytest.fixture(scope="module")
def hover():
    """The default hover flight (22 m, the whole manoeuvre), rendered at 960 px."""
    return simulate_parking(ParkingConfig(seed=3, width_px=960))


@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("parking") / "run"
    result = _run_cli("parking", "--out", str(out), "--frames", "5", "--width", "960", "--seed", "5")
    assert result.returncode == 0, result.stderr
    return out, result


def test_cli_writes_the_contract_files_with_their_columns(cli_dir):
    out, result = cli_dir
    assert "s per frame" in result.stdout
    assert _header(out / "truth" / "vehicle.csv") == ["t", "frame", "x", "y", "yaw"]
    assert _header(out / "truth" / "spots.csv")[:4] == ["spot_id", "corner", "x", "y"]
    assert _header(out / "truth" / "camera.csv") == list(CAMERA_COLUMNS)
    assert _header(out / "truth" / "spot_visibility.csv")[:4] == ["frame", "spot_id", "corner", "visible"]

    vehicle = load_vehicle(out / "vehicle.yaml")
    assert (vehicle.dictionary, vehicle.marker_id, vehicle.marker_size_m, vehicle.marker_height_m) == ("DICT_6X6_250", 7, 0.40, 1.45)
    assert (vehicle.length_m, vehicle.width_m, vehicle.rear_overhang_m) == (4.70, 1.85, 0.95)
    assert tuple(vehicle.marker_offset_m) == (1.30, 0.0) and vehicle.marker_yaw_deg == 0.0
    camera = load_camera(out / "camera.yaml")
    assert (camera.width_px, camera.height_px) == (960, 540)
    fov = math.degrees(2 * math.atan(480 / camera.camera_matrix[0, 0]))
    assert fov == pytest.approx(55.0, abs=0.1)
    assert probe_video(out / "video.mp4").frame_count == 5

    vehicle_rows = read_csv(out / "truth" / "vehicle.csv", ["t", "frame", "x", "y", "yaw"])
    assert list(vehicle_rows["frame"]) == [0, 1, 2, 3, 4]
    spots = read_csv(out / "truth" / "spots.csv", ["spot_id", "corner", "x", "y"])
    ids = np.unique(spots["spot_id"])
    assert len(ids) >= 8 and len(spots) == 4 * len(ids)
    for spot_id in ids:
        assert sorted(spots["corner"][spots["spot_id"] == spot_id]) == [0, 1, 2, 3]
    seen = read_csv(out / "truth" / "spot_visibility.csv", ["frame", "spot_id", "corner", "visible", "in_view"])
    assert len(seen) == 5 * len(spots)
    assert np.all(seen["visible"] <= seen["in_view"])
    assert 10 < seen["visible"][seen["frame"] == 0].sum() < 4 * len(ids)  # some corners out of view or hidden


def test_map_frame_starts_at_the_vehicle_origin_with_x_forward_and_y_left(hover, tmp_path):
    write_parking_truth(hover, tmp_path)
    rows = read_csv(tmp_path / "truth" / "vehicle.csv", ["t", "frame", "x", "y", "yaw"])
    assert (rows["x"][0], rows["y"][0], rows["yaw"][0]) == (0.0, 0.0, 0.0)
    # Driving off along x; then the left turn into the spot ends heading +y, on the left.
    moving = np.nonzero(np.hypot(rows["x"], rows["y"]) > 1.0)[0][0]
    assert rows["x"][moving] > 0.99 and abs(rows["y"][moving]) < 0.01 and rows["yaw"][moving] == 0.0
    assert rows["yaw"][-1] == pytest.approx(math.pi / 2 - hover.manoeuvre.heading_rad, abs=1e-6)
    assert rows["x"][-1] > 3.0 and rows["y"][-1] > 4.0
    # The car stands still at the start, before the turn and at the end.
    step = np.hypot(np.diff(rows["x"]), np.diff(rows["y"]))
    assert step[:40].max() == 0.0 and step[-40:].max() == 0.0
    assert step.max() < 1.6 / 25  # slowly: never above 1.6 m/s
    standstill = (np.r_[0, step] == 0) & (np.arange(len(step) + 1) > 50) & (rows["t"] < hover.manoeuvre.end_s - 1)
    assert standstill.sum() >= 25  # at least a second's pause before turning in

    # The camera hovers ~22 m up; spots lie in the same frame (the target spot ahead-left).
    _, _, map_T_cam = read_camera_csv(tmp_path / "truth" / "camera.csv")
    assert np.all(np.abs(map_T_cam[:, 2, 3] - 22.0) <= 1.0)
    assert np.ptp(map_T_cam[:, 2, 3]) > 0.2  # the altitude wanders, within a metre
    spots = read_csv(tmp_path / "truth" / "spots.csv", ["spot_id", "corner", "x", "y"])
    target = spots["spot_id"] == hover.target_spot_id
    assert np.all(spots["y"][target] > 3.0)


@pytest.fixture(scope="module")
def flight_1920(tmp_path_factory):
    """A hover at the thesis's 22 m, 1920 px wide (the 0.40 m marker ~36 px across), truth written."""
    flight = simulate_parking(ParkingConfig(seed=8, width_px=1920))
    out = tmp_path_factory.mktemp("parking1920")
    write_parking_truth(flight, out)
    return flight, out


@pytest.mark.parametrize("moment", ["start", "turning"])
def test_roof_marker_is_detected_where_the_truth_files_put_it(flight_1920, moment):
    """vehicle.csv pose + marker_offset + marker_height from vehicle.yaml, corner 0 -> 1
    along the car's forward axis, seen through camera.csv: the detected corners."""
    flight, tmp_path = flight_1920
    frame = 0 if moment == "start" else int((flight.manoeuvre.turn_start_s + 4.0) * flight.config.fps)
    vehicle = load_vehicle(tmp_path / "vehicle.yaml")
    camera = load_camera(tmp_path / "camera.yaml")
    _, _, map_T_cam = read_camera_csv(tmp_path / "truth" / "camera.csv")
    rows = read_csv(tmp_path / "truth" / "vehicle.csv", ["t", "frame", "x", "y", "yaw"])
    x, y, yaw = rows["x"][frame], rows["y"][frame], rows["yaw"][frame]
    if moment == "turning":
        assert 0.3 < yaw < 1.3

    s = vehicle.marker_size_m / 2
    marker = np.array([[-s, s], [s, s], [s, -s], [-s, -s]])  # OpenCV order, x from corner 0 to 1
    a = math.radians(vehicle.marker_yaw_deg)
    marker = marker @ np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]).T + vehicle.marker_offset_m
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    corners = np.column_stack([marker @ R.T + (x, y), np.full(4, vehicle.marker_height_m)])
    expected = _project(camera, map_T_cam[frame], corners)

    found = _detect(flight.render_frame(frame))
    assert vehicle.marker_id in found
    assert np.abs(found[vehicle.marker_id] - expected).max() < 1.0
    np.testing.assert_allclose(found[vehicle.marker_id].mean(axis=0), expected.mean(axis=0), atol=0.3)


def test_spot_inner_corners_lie_on_the_inner_edges_of_the_lines(hover):
    """Either side of each well-painted visible corner: asphalt 1.5 px into the spot,
    paint 1.5 px across the separator's inner edge (and the back line's, at the back)."""
    frame = 0
    grey = cv2.cvtColor(hover.render_frame(frame), cv2.COLOR_BGR2GRAY).astype(np.float32)
    in_view, visible = hover.corner_visibility
    camera = hover.reported_camera
    gsd_m = (22.0 - 0.0) / camera.camera_matrix[0, 0]  # metres per pixel on the ground
    step = 1.5 * gsd_m
    corners = np.column_stack([hover.spot_corners_map.reshape(-1, 2), np.zeros(4 * len(hover.spot_ids))]).reshape(-1, 4, 3)
    lot_T_map = invert(hover.map_T_lot)
    solids = [s for car in hover.lot.cars for s in solids_in(car.lot_T_body, car.shape)]
    solids += solids_in(hover.manoeuvre.lot_T_vehicle(0.0), hover.vehicle.shape)
    checked = 0
    for i, spot in enumerate(corners):
        for c in range(4):
            if not visible[frame, i, c] or hover.spot_paint[i, c] < 0.85:
                continue
            along_edge = spot[c ^ 1] - spot[c]  # 0<->1 and 2<->3: along the entrance or back
            along_side = spot[3 - c] - spot[c]  # 0<->3 and 1<->2: along the separator
            u_edge, u_side = along_edge / np.linalg.norm(along_edge), along_side / np.linalg.norm(along_side)
            probes = [spot[c] + step * (u_edge + u_side), spot[c] + step * (-u_edge + 3 * u_side)]
            if c >= 2:
                probes.append(spot[c] + step * (3 * u_edge - u_side))
            probes = np.array(probes)
            patches = np.vstack([probes + step * d for d in (0 * u_edge, u_edge, -u_edge, u_side, -u_side)])
            if segments_hit(hover.site_T_cam[frame][:3, 3], patches @ lot_T_map[:3, :3].T + lot_T_map[:3, 3], solids).any():
                continue  # a car stands between the camera and the probed patches (not the corner)
            values = [_grey_at(grey, uv) for uv in _project(camera, hover.map_T_cam[frame], probes)]
            asphalt, paint = values[0], values[1:]
            assert asphalt < 115, (i, c, values)
            assert min(paint) > asphalt + 60, (i, c, values)
            checked += 1
    assert checked >= 12


def test_lines_are_worn_and_parked_cars_hide_some_of_them(hover):
    pieces = [p for line in hover.lot.lines for p in line.pieces]
    assert any(p.fade < 0.75 for p in pieces) and any(p.fade > 0.9 for p in pieces)
    assert sum(p.ragged_end for p in pieces) >= 5  # broken segments
    assert np.any(hover.spot_paint == 0)  # corners worn through
    assert np.any((hover.spot_paint > 0) & (hover.spot_paint < 0.75))  # and faded ones

    # Rendered: a faded piece is dimmer than a fresh one, both in view and unhidden.
    frame = 0
    grey = cv2.cvtColor(hover.render_frame(frame), cv2.COLOR_BGR2GRAY).astype(np.float32)
    lot_T_cam = hover.site_T_cam[frame]  # the renderer's site frame is the lot frame
    cam_T_lot = invert(lot_T_cam)
    parked = [s for car in hover.lot.cars for s in solids_in(car.lot_T_body, car.shape)]
    solids = parked + solids_in(hover.manoeuvre.lot_T_vehicle(0.0), hover.vehicle.shape)
    fresh, faded = [], []
    for line in hover.lot.lines:
        for p in line.pieces:
            if p.end_m - p.start_m < 0.4:
                continue
            xy = line.start_xy + line.direction * (p.start_m + p.end_m) / 2
            point = np.array([[xy[0], xy[1], 0.0]])
            uv = hover.camera.project(point, cam_T_lot)[0]
            if not (5 < uv[0] < 955 and 5 < uv[1] < 535) or segments_hit(lot_T_cam[:3, 3], point, solids)[0]:
                continue
            if p.fade > 0.9:
                fresh.append(_grey_at(grey, uv))
            elif p.fade < 0.6:
                faded.append(_grey_at(grey, uv))
    assert fresh and faded
    assert np.median(faded) < np.median(fresh) - 25

    # Parked cars hide stretches of line (by standing on them or, seen obliquely, by
    # their height) and some spot corners in view.
    samples = np.vstack([line.start_xy + line.direction * s for line in hover.lot.lines
                         for s in np.arange(0.0, line.length_m, 0.1)])
    samples = np.column_stack([samples, np.zeros(len(samples))])
    uv = hover.camera.project(samples, cam_T_lot)
    in_image = (uv[:, 0] > 0) & (uv[:, 0] < 959) & (uv[:, 1] > 0) & (uv[:, 1] < 539)
    hidden = segments_hit(lot_T_cam[:3, 3], samples, parked)
    assert len(hover.lot.cars) >= 3 and (in_image & hidden).sum() >= 20
    in_view, visible = hover.corner_visibility
    assert np.any(in_view & ~visible)


def _car_in_view(flight) -> np.ndarray:
    """F booleans: the roof marker and the car's outline at roof height all in the image."""
    W, H = flight.camera.width_px, flight.camera.height_px
    v = flight.vehicle
    front, back, side = v.length_m - v.rear_overhang_m, -v.rear_overhang_m, v.width_m / 2
    outline = np.array([[front, side], [front, -side], [back, -side], [back, side]])
    out = np.empty(flight.frames, dtype=bool)
    for frame in range(flight.frames):
        roof = np.column_stack([outline, np.full(4, v.marker_height_m), np.ones(4)]) @ flight.map_T_vehicle(frame).T
        points = np.vstack([flight.marker_corners_map(frame), roof[:, :3]])
        uv = flight.camera.project(points, invert(flight.map_T_cam[frame]))
        out[frame] = np.all((uv >= 0) & (uv <= (W - 1, H - 1)))
    return out


def test_hover_keeps_the_whole_manoeuvre_in_view(hover):
    assert _car_in_view(hover).all()
    assert np.ptp(hover.map_T_cam[:, :2, 3], axis=0).max() < 0.5  # it holds position


def test_follow_keeps_the_car_in_view():
    flight = simulate_parking(ParkingConfig(seed=6, width_px=960, follow=True))
    assert _car_in_view(flight).all()
    travel = np.ptp(flight.map_T_cam[:, :2, 3], axis=0)
    assert travel[0] > 12  # it flies along the aisle with the car
    # ... and turns with it into the spot (the image top stays along the marker's x axis).
    image_up = -flight.map_T_cam[:, :2, 1]
    turned = math.atan2(image_up[-1, 1], image_up[-1, 0]) - math.atan2(image_up[0, 1], image_up[0, 0])
    assert turned == pytest.approx(flight.vehicle_xy_yaw[-1, 2], abs=math.radians(6))


def test_same_seed_same_flight_and_width_changes_only_the_pixels():
    a = simulate_parking(ParkingConfig(seed=11, width_px=640, frames=30))
    b = simulate_parking(ParkingConfig(seed=11, width_px=640, frames=30))
    wide = simulate_parking(ParkingConfig(seed=11, width_px=960, frames=30))
    other = simulate_parking(ParkingConfig(seed=12, width_px=640, frames=30))
    assert np.array_equal(a.map_T_cam, b.map_T_cam) and np.array_equal(a.vehicle_xy_yaw, b.vehicle_xy_yaw)
    assert np.array_equal(a.spot_corners_map, b.spot_corners_map) and np.array_equal(a.spot_paint, b.spot_paint)
    assert [c.lot_T_body.tolist() for c in a.lot.cars] == [c.lot_T_body.tolist() for c in b.lot.cars]
    assert np.array_equal(a.render_frame(29), b.render_frame(29))
    np.testing.assert_allclose(wide.map_T_cam, a.map_T_cam, atol=1e-12)
    assert np.array_equal(wide.spot_paint, a.spot_paint) and len(wide.lot.cars) == len(a.lot.cars)
    assert not np.allclose(other.map_T_cam, a.map_T_cam)
    assert not np.array_equal(other.render_frame(29), a.render_frame(29))


def test_cli_rejects_bad_and_foreign_options_with_one_line(tmp_path):
    for args, option in ((("--target", "trolley"), "--target"), (("--spot-size", "2.5"), "--spot-size"),
                         (("--follow-yaw",), "--follow-yaw"), (("--lot", "angled", "--reverse"), "--reverse"),
                         (("--wear", "2"), "--wear"), (("--altitude", "2"), "--altitude"),
                         (("--follow-mode", "smooth", "--follow"), "--follow-mode")):
        result = _run_cli("parking", "--out", str(tmp_path / "x"), "--frames", "1", "--width", "640", *args)
        assert result.returncode == 2
        assert result.stderr.strip().splitlines()[-1].startswith(f"skygraph: error: {option}:"), result.stderr
    result = _run_cli("paving", "--out", str(tmp_path / "y"), "--frames", "1", "--width", "640", "--occupancy", "0.2")
    assert result.returncode == 2 and "--occupancy: applies to the parking scenario only" in result.stderr


def test_noise_degrades_the_frame_and_distractor_markers_ride_on_parked_cars():
    base = dict(seed=4, width_px=1920, frames=3)
    clean = simulate_parking(ParkingConfig(**base))
    harsh = simulate_parking(ParkingConfig(**base, degradations=parse_noise("harsh,distractors=6")))
    a, b = clean.render_frame(2), harsh.render_frame(2)
    assert np.abs(a.astype(float) - b.astype(float)).mean() > 3
    assert len(harsh.stray_marker_ids) == min(6, len(harsh.lot.cars)) > 0
    assert clean.vehicle.marker_id not in harsh.stray_marker_ids
    found = set(_detect(b))
    assert clean.vehicle.marker_id in found
    assert found - {clean.vehicle.marker_id} <= set(harsh.stray_marker_ids)
    assert found & set(harsh.stray_marker_ids)  # some stray roof markers are in view and readable
    assert sum(s.name.startswith("debris") for s in harsh.scene.static) == 2  # litter on the lines


# ---------------------------------------------------------------------------
# the pipeline API: ParkingSimulationRequest -> run_parking_simulation


def test_the_parking_request_holds_parking_options_only(tmp_path):
    from skygraph.datasets.paving import PavingConfig
    from skygraph.parking.simulate import ParkingSimulationRequest, parking_config

    with pytest.raises(TypeError, match="target"):
        ParkingSimulationRequest(out=tmp_path / "x", target="trolley")
    with pytest.raises(TypeError, match="target"):
        parking_config(target="trolley")  # a paving option is no ParkingConfig field
    with pytest.raises(TypeError, match="expected a ParkingConfig"):
        ParkingSimulationRequest(out=tmp_path / "x", flight=PavingConfig())


@pytest.mark.parametrize("build, line", [
    (lambda out: _parking_request(out, crf=-1), "--crf: expected 0..51, got -1"),
    (lambda out: _parking_request(out, flight=ParkingConfig(width_px=962)),
     "--width: expected a width giving an even 16:9 image (H.264), e.g. 640, 960, 1920, 3840; got 962"),
    (lambda out: _parking_config(wear=math.nan), "--wear: expected a finite number, got nan"),
    (lambda out: _parking_config(spot_size_m=(1.0, 3.0)), "--spot-size: expected 2..4 metres, got 1.0"),
    (lambda out: _parking_config(altitude_m=2.0), "--altitude: expected 4.45..120 metres, got 2.0"),
])
def test_a_bad_parking_request_raises_the_commands_one_line_error(tmp_path, build, line):
    from skygraph.errors import ConfigError

    with pytest.raises(ConfigError) as raised:
        build(tmp_path / "x")
    assert str(raised.value) == line


def _parking_request(out, **fields):
    from skygraph.parking.simulate import ParkingSimulationRequest

    return ParkingSimulationRequest(out=out, **fields)


def _parking_config(**fields):
    from skygraph.parking.simulate import parking_config

    return parking_config(**fields)


def test_run_parking_simulation_writes_what_the_command_writes(cli_dir, tmp_path):
    from skygraph.parking.simulate import ParkingSimulationRequest, parking_config, run_parking_simulation

    cli_out, result = cli_dir
    api_out = tmp_path / "api"
    outcome = run_parking_simulation(ParkingSimulationRequest(out=api_out, flight=parking_config(
        seed=5, frames=5, width_px=960)))
    assert outcome.frames == 5 and f"parks in spot {outcome.target_spot_id}" in result.stdout
    assert f"{outcome.spots} spots" in result.stdout
    files = sorted(p.relative_to(cli_out) for p in cli_out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(api_out) for p in api_out.rglob("*") if p.is_file())
    for name in files:
        # simulation.json holds the seconds per frame; manifest.json and the lock, the process and the time.
        if name not in (Path("truth/simulation.json"), Path("manifest.json"), Path(".skygraph.lock")):
            assert (api_out / name).read_bytes() == (cli_out / name).read_bytes(), name


# ---------------------------------------------------------------------------
# kinds of lot, and flights that turn and reverse

LOT_KINDS = ("open", "closed", "double", "angled")


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    """z of the cross product of two 2-vectors (positive: b to the left of a)."""
    return float(a[0] * b[1] - a[1] * b[0])


def _inner_edge(line, towards_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point, direction) of a painted line's long edge on the side of a point."""
    normal = np.array([-line.direction[1], line.direction[0]])
    side = math.copysign(1.0, float(normal @ (towards_xy - line.start_xy)))
    return line.start_xy + side * line.width_m / 2 * normal, line.direction


def _meet(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    (p, d), (q, e) = a, b
    t = np.linalg.solve(np.column_stack([d, -e]), q - p)[0]
    return p + t * d


def _corners_from_paint(lot, spot) -> np.ndarray:
    """A spot's inner corners from its painted lines alone, in the contract's order:
    the inner edges of the separator lines nearest it on either side, met by the back
    line's inner edge and by the entrance line's or, with none, ending where the line does."""
    centre = spot.corners_lot.mean(axis=0)
    prefix = f"line.r{spot.row:+d}."
    row_lines = [line for line in lot.lines if line.name.startswith(prefix)]
    separators = [line for line in row_lines if ".sep" in line.name]
    back = next(line for line in row_lines if line.name.endswith(".back"))
    entrance = next((line for line in row_lines if line.name.endswith(".entrance")), None)

    def across(line) -> float:
        return _cross(line.direction, centre - line.start_xy)

    nearest = [min((line for line in separators if np.sign(across(line)) == side), key=lambda line: abs(across(line)))
               for side in (1.0, -1.0)]
    points = []
    for line in nearest:
        edge = _inner_edge(line, centre)
        points.append(_meet(edge, _inner_edge(entrance, centre)) if entrance is not None else edge[0])
        points.append(_meet(edge, _inner_edge(back, centre)))
    (left_in, left_back), (right_in, right_back) = points[:2], points[2:]
    # `nearest` is (the line with the centre on its left, on its right); a driver entering
    # along the lines sees the first on the right when entering along their direction.
    into = (left_back + right_back) / 2 - (left_in + right_in) / 2
    if _cross(into, right_in - left_in) > 0:
        (left_in, left_back), (right_in, right_back) = (right_in, right_back), (left_in, left_back)
    return np.array([left_in, right_in, right_back, left_back])


@pytest.mark.parametrize("kind", LOT_KINDS)
def test_truth_corners_are_where_the_inner_edges_of_the_painted_lines_meet(kind):
    from skygraph.datasets.parking_lot import LotLayout, build_lot

    lot = build_lot(LotLayout(kind=kind), (-2, 3), set(), 0.5, 0.0, np.random.default_rng(1))
    assert len(lot.spots) == 10
    for spot in lot.spots:
        np.testing.assert_allclose(spot.corners_lot, _corners_from_paint(lot, spot), atol=1e-3, err_msg=f"{kind} {spot.spot_id}")


def _in_paint(lot, xy: np.ndarray) -> bool:
    for line in lot.lines:
        along = (xy - line.start_xy) @ line.direction
        across = _cross(line.direction, xy - line.start_xy)
        if any(p.start_m <= along <= p.end_m for p in line.pieces) and abs(across) <= line.width_m / 2:
            return True
    return False


@pytest.mark.parametrize("kind", LOT_KINDS)
def test_a_spots_interior_is_asphalt_and_its_edges_are_paint(kind):
    """1 mm into the spot from each corner: asphalt; 1 mm across the side's line and (where a
    line runs across the end) the end's line: paint; at an open entrance, asphalt beyond the end."""
    from skygraph.datasets.parking_lot import LotLayout, build_lot

    layout = LotLayout(kind=kind)
    lot = build_lot(layout, (-2, 3), set(), 0.0, 0.0, np.random.default_rng(2))
    step = 1e-3
    for spot in lot.spots:
        q = spot.corners_lot
        for c in range(4):
            along_end = (q[c ^ 1] - q[c]) / np.linalg.norm(q[c ^ 1] - q[c])  # to the other corner of its end
            along_side = (q[3 - c] - q[c]) / np.linalg.norm(q[3 - c] - q[c])  # to the other end, along the side
            assert not _in_paint(lot, q[c] + step * (along_end + along_side)), (kind, spot.spot_id, c)
            assert _in_paint(lot, q[c] + step * (-along_end + along_side)), (kind, spot.spot_id, c)
            end_painted = c >= 2 or layout.entrance_line
            assert _in_paint(lot, q[c] + step * (along_end - along_side)) == end_painted, (kind, spot.spot_id, c)


def test_a_closed_box_spots_four_inner_corners_lie_a_line_width_inside_its_lines():
    from skygraph.datasets.parking_lot import LotLayout

    closed, open_ = LotLayout(kind="closed"), LotLayout(kind="open")
    w, aisle_edge, back_centre = 0.11, 3.5, 8.5  # defaults: 2.5 x 5 m spots, 7 m aisle
    expected = [(w / 2, aisle_edge + w), (2.5 - w / 2, aisle_edge + w), (2.5 - w / 2, back_centre - w / 2),
                (w / 2, back_centre - w / 2)]
    np.testing.assert_allclose(closed.inner_corners(1, 0), expected, atol=1e-12)
    # The open-ended spot's entrance corners are the separators' ends, one line width nearer the aisle.
    np.testing.assert_allclose(open_.inner_corners(1, 0)[:2], [(w / 2, aisle_edge), (2.5 - w / 2, aisle_edge)], atol=1e-12)
    np.testing.assert_allclose(open_.inner_corners(1, 0)[2:], closed.inner_corners(1, 0)[2:], atol=1e-12)
    # Row -1 mirrors it, numbered from the left of a driver entering along -y.
    np.testing.assert_allclose(closed.inner_corners(-1, 0), [(x, -y) for x, y in expected[1::-1] + expected[:1:-1]],
                               atol=1e-12)


@pytest.mark.parametrize("kind", ["closed", "double", "angled"])
def test_rendered_lines_of_every_kind_have_their_inner_edges_at_the_truth_corners(kind):
    """As for the default lot: either side of each well-painted visible corner in a 960 px
    frame, asphalt 1.5 px into the spot, paint 1.5 px across each line that meets there."""
    from skygraph.datasets.parking_lot import LotLayout

    flight = simulate_parking(ParkingConfig(seed=3, width_px=960, frames=1, layout=LotLayout(kind=kind)))
    grey = cv2.cvtColor(flight.render_frame(0), cv2.COLOR_BGR2GRAY).astype(np.float32)
    _, visible = flight.corner_visibility
    step = 1.5 * 22.0 / flight.camera.camera_matrix[0, 0]
    lot_T_map = invert(flight.map_T_lot)
    solids = [s for car in flight.lot.cars for s in solids_in(car.lot_T_body, car.shape)]
    solids += solids_in(flight.manoeuvre.lot_T_vehicle(0.0), flight.vehicle.shape)
    corners = np.concatenate([flight.spot_corners_map, np.zeros((*flight.spot_corners_map.shape[:2], 1))], axis=2)
    checked = 0
    for i, spot in enumerate(corners):
        for c in range(4):
            if not visible[0, i, c] or flight.spot_paint[i, c] < 0.85:
                continue
            u_end = (spot[c ^ 1] - spot[c]) / np.linalg.norm(spot[c ^ 1] - spot[c])
            u_side = (spot[3 - c] - spot[c]) / np.linalg.norm(spot[3 - c] - spot[c])
            probes = [spot[c] + step * (u_end + u_side), spot[c] + step * (-u_end + 3 * u_side)]
            if c >= 2 or flight.lot.layout.entrance_line:
                probes.append(spot[c] + step * (3 * u_end - u_side))
            probes = np.array(probes)
            patches = np.vstack([probes + step * d for d in (0 * u_end, u_end, -u_end, u_side, -u_side)])
            if segments_hit(flight.site_T_cam[0][:3, 3], patches @ lot_T_map[:3, :3].T + lot_T_map[:3, 3], solids).any():
                continue
            values = [_grey_at(grey, uv) for uv in _project(flight.reported_camera, flight.map_T_cam[0], probes)]
            assert values[0] < 115 and min(values[1:]) > values[0] + 60, (kind, i, c, values)
            checked += 1
    assert checked >= 12


def test_the_default_flight_is_the_open_lot_with_forward_parking(cli_dir, tmp_path):
    """Naming today's choices (--lot open, no --reverse, no --follow-yaw) changes nothing:
    every file the command writes is the same, byte for byte."""
    from skygraph.datasets.parking_lot import LotLayout

    cli_out, _ = cli_dir
    out = tmp_path / "named"
    result = _run_cli("parking", "--out", str(out), "--frames", "5", "--width", "960", "--seed", "5", "--lot", "open")
    assert result.returncode == 0, result.stderr
    for path in sorted(p for p in cli_out.rglob("*") if p.is_file()):
        name = path.relative_to(cli_out)
        if name not in (Path("truth/simulation.json"), Path("manifest.json"), Path(".skygraph.lock")):
            assert (out / name).read_bytes() == path.read_bytes(), name
    default = simulate_parking(ParkingConfig(seed=5, width_px=640, frames=3, follow=True))
    named = simulate_parking(ParkingConfig(seed=5, width_px=640, frames=3, follow=True, follow_yaw=False, reverse=False,
                                           layout=LotLayout(kind="open")))
    assert np.array_equal(default.map_T_cam, named.map_T_cam) and np.array_equal(default.render_frame(2), named.render_frame(2))


def _image_up_yaw(flight) -> np.ndarray:
    up = -flight.map_T_cam[:, :2, 1]  # the image's -v axis on the ground
    return np.unwrap(np.arctan2(up[:, 1], up[:, 0]))


def test_the_yawing_follow_flight_keeps_the_car_upright_as_it_turns():
    pid = simulate_parking(ParkingConfig(seed=6, width_px=640, fps=5, follow=True))
    locked = simulate_parking(ParkingConfig(seed=6, width_px=640, fps=5, follow=True, follow_yaw=True))
    heading = locked.vehicle_xy_yaw[:, 2]
    assert np.ptp(heading) > math.radians(80)  # the car turns into the spot
    np.testing.assert_allclose(_image_up_yaw(locked), heading, atol=math.radians(1.5))  # the hover's wander, 0.3 deg RMS
    lag = np.abs(_image_up_yaw(pid) - pid.vehicle_xy_yaw[:, 2]).max()
    assert lag > math.radians(3)  # the PID follower's yaw trails the car's in the turn
    assert _car_in_view(locked).all()


def _overlaps_parked_car(flight, t_s: np.ndarray) -> bool:
    """Whether the ego car's footprint (points on its outline and inside) ever enters a parked car's."""
    v = flight.vehicle
    xs = np.linspace(-v.rear_overhang_m, v.length_m - v.rear_overhang_m, 25)
    ys = np.linspace(-v.width_m / 2, v.width_m / 2, 9)
    body = np.array([(x, y, 0.0, 1.0) for x in xs for y in ys])
    for t in t_s:
        points = body @ flight.manoeuvre.lot_T_vehicle(float(t)).T
        for car in flight.lot.cars:
            local = points @ invert(car.lot_T_body).T
            if np.any((np.abs(local[:, 0]) <= car.shape.length_m / 2) & (np.abs(local[:, 1]) <= car.shape.width_m / 2)):
                return True
    return False


def test_reversing_the_car_backs_into_its_spot():
    flight = simulate_parking(ParkingConfig(seed=3, width_px=640, fps=5, reverse=True))
    m = flight.manoeuvre
    t = np.linspace(0.0, m.end_s, 400)
    state = m.state(t)
    velocity = np.diff(state[:, :2], axis=0)
    forward = np.column_stack([np.cos(state[:-1, 2]), np.sin(state[:-1, 2])])
    along = np.einsum("ij,ij->i", velocity, forward)
    moving = np.linalg.norm(velocity, axis=1) > 1e-6
    before = t[1:] <= m.turn_start_s  # the step ends before the car backs off
    assert np.all(along[moving & before] > 0) and np.all(along[moving & ~before] < 0)  # forward, then backwards
    # ... along its heading's line (rear-axle kinematics, no slip): the velocity has no sideways part.
    f, d = forward[moving], velocity[moving]
    sideways = np.abs(f[:, 0] * d[:, 1] - f[:, 1] * d[:, 0]) / np.linalg.norm(d, axis=1)
    assert sideways.max() < 0.02
    # Parked rear first: heading out of the spot (-y in the lot), the rear axle inside it.
    assert state[-1, 2] == pytest.approx(-math.pi / 2, abs=math.radians(0.01))
    spot = flight.lot.spot(flight.target_spot_id).corners_lot
    x, y = state[-1, :2]
    assert spot[:, 0].min() + 0.9 < x < spot[:, 0].max() - 0.9 and spot[:, 1].min() < y < spot[:, 1].max()
    assert flight.vehicle_xy_yaw[-1, 2] == pytest.approx(-math.pi / 2 - m.heading_rad, abs=1e-6)  # map frame
    assert not _overlaps_parked_car(flight, t)
    assert _car_in_view(flight).all()


@pytest.mark.parametrize("kind", LOT_KINDS)
def test_the_car_parks_in_its_spot_of_every_kind_without_touching_a_parked_car(kind):
    from skygraph.datasets.parking_lot import LotLayout

    flight = simulate_parking(ParkingConfig(seed=3, width_px=640, fps=5, layout=LotLayout(kind=kind), occupancy=1.0))
    t = np.linspace(0.0, flight.manoeuvre.end_s, 300)
    assert not _overlaps_parked_car(flight, t)
    spot = flight.lot.spot(flight.target_spot_id).corners_lot
    v = flight.vehicle
    # The front bumper's corners, which went in first (the rear may stand over the entrance).
    front = np.array([[v.length_m - v.rear_overhang_m, s * v.width_m / 2, 0.0, 1.0] for s in (1, -1)])
    parked = front @ flight.manoeuvre.lot_T_vehicle(float(t[-1])).T
    inside = cv2.pointPolygonTest  # the spot's outline (a parallelogram if angled) holds them
    outline = spot.astype(np.float32).reshape(-1, 1, 2)
    assert all(inside(outline, (float(x), float(y)), True) > 0.05 for x, y in parked[:, :2]), kind
    assert _car_in_view(flight).all()
