"""`skygraph park` end to end on simulated parking flights: the contract's files,
their accuracy against the truth, ids through a drive-over, run.mcap, bad input,
interrupted runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skygraph.datasets.parking import ParkingConfig, simulate_parking
from skygraph.frontend.markers import DetectorConfig, MarkerDetector
from skygraph.frontend.spot_tracking import TrackerConfig
from skygraph.frontend.types import Vehicle
from skygraph.config import vehicle_to_yaml
from skygraph.evaluate import evaluate_parking_dirs
from skygraph.outputs import read_csv
from skygraph.parking.park import ParkOptions, park_frames, solve_park
from skygraph.logs.replay import read_info
from skygraph.simulation import camera_model
from skygraph.parking.simulate import vehicle_of

pytestmark = pytest.mark.slow


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def flight_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("parking") / "flight"
    result = _cli("simulate", "parking", "--out", str(out), "--width", "960", "--frames", "30")
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def scale_run(flight_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("park") / "scale"
    result = _cli("park", str(flight_dir / "video.mp4"), "--camera", str(flight_dir / "camera.yaml"),
                  "--vehicle", str(flight_dir / "vehicle.yaml"), "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out, result


def _header(path: Path) -> list[str]:
    return path.read_text().splitlines()[0].split(",")


def test_park_writes_the_contract_files(scale_run):
    out, result = scale_run
    assert "parked 30 frames with scale" in result.stderr
    assert _header(out / "spots.csv")[:4] == ["spot_id", "corner", "x", "y"]
    assert _header(out / "vehicle.csv") == ["t", "frame", "x", "y", "yaw"]
    assert _header(out / "distances.csv")[:6] == ["t", "frame", "spot_id", "corner", "distance", "std"]
    vehicle = read_csv(out / "vehicle.csv", ("t", "frame", "x", "y", "yaw"))
    assert len(vehicle) == 30 and vehicle["frame"][0] == 0
    # The map frame is the vehicle origin in the first frame.
    assert (vehicle["x"][0], vehicle["y"][0], vehicle["yaw"][0]) == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(vehicle["t"], np.arange(30) / 25.0, atol=1e-6)
    distances = read_csv(out / "distances.csv", ("t", "frame", "spot_id", "corner", "distance", "std", "seen"))
    assert np.all(np.isnan(distances["std"]))  # the scale method states no 1-sigma
    assert set(np.unique(distances["seen"])) <= {0.0, 1.0} and np.any(distances["seen"] == 1)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_read"] == 30 and summary["estimates_from"] == "scale"
    assert summary["spots_found"] >= 12 and summary["corners_per_frame"]["mean"] > 35
    assert summary["perimeter_law"]["source"] == "pinhole"


def test_scale_method_distances_and_map_against_the_truth(scale_run, flight_dir):
    out, _ = scale_run
    metrics = evaluate_parking_dirs(out, flight_dir / "truth").metrics
    near_far = {(b.lo_m, b.hi_m): b for b in metrics.table}
    far = near_far[(2.0, 10.0)]
    assert far.n > 500
    assert far.mae_m < 0.04 and far.rms_m < 0.05, (far.mae_m, far.rms_m)
    assert metrics.map.precision >= 0.95 and metrics.map.recall >= 0.95
    assert metrics.map.aligned_error.rms < 0.02
    assert metrics.detection.recall >= 0.95
    assert metrics.vehicle.position.rms < 0.03


def test_run_log_holds_the_car_the_map_and_the_annotated_video(scale_run):
    out, _ = scale_run
    info = read_info(out / "run.mcap")
    topics = {t.topic: t for t in info.topics}
    assert topics["/tf"].schema == "foxglove.FrameTransforms" and topics["/tf"].message_count == 30
    assert topics["/map/parking_spots"].schema == "foxglove.SceneUpdate"
    assert topics["/camera/image/compressed"].message_count >= 5  # 5 Hz of a 1.2 s flight
    assert topics["/camera/annotations"].message_count == topics["/camera/image/compressed"].message_count
    assert topics["/diagnostics/frame"].message_count == 30
    from skygraph.logs.replay import iter_decoded

    scene = [m for m in iter_decoded(out / "run.mcap", ["/map/parking_spots"])][-1].message
    ids = {e.id for e in scene.entities}
    spots = read_csv(out / "spots.csv", ("spot_id", "corner", "x", "y"))
    assert ids == {f"spot/{int(i)}" for i in np.unique(spots["spot_id"])}


def test_smoother_method_states_a_sigma_per_distance(flight_dir, tmp_path):
    out = tmp_path / "smoother"
    result = _cli("park", str(flight_dir / "video.mp4"), "--camera", str(flight_dir / "camera.yaml"),
                  "--vehicle", str(flight_dir / "vehicle.yaml"), "--out", str(out), "--method", "smoother",
                  "--max-frames", "10")
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["estimates_from"] == "smoother", summary.get("fallback")
    distances = read_csv(out / "distances.csv", ("distance", "std"))
    assert np.all(np.isfinite(distances["std"])) and np.all(distances["std"] > 0)
    metrics = evaluate_parking_dirs(out, flight_dir / "truth").metrics
    assert metrics.table[2].mae_m < 0.04


def _vehicle_yaml(tmp_path: Path, **changes) -> Path:
    fields = dict(dictionary="DICT_6X6_250", marker_id=7, marker_size_m=0.40, marker_height_m=1.45, length_m=4.70,
                  width_m=1.85, rear_overhang_m=0.95, marker_offset_m=(1.30, 0.0))
    fields.update(changes)
    path = tmp_path / "vehicle.yaml"
    path.write_text(vehicle_to_yaml(Vehicle(**fields)))
    return path


@pytest.mark.parametrize("case", ["missing", "bad_name", "wrong_dictionary"])
def test_bad_vehicle_yaml_is_a_one_line_error(flight_dir, tmp_path, case):
    if case == "missing":
        vehicle, expected = tmp_path / "nope.yaml", "nope.yaml: no such file"
    elif case == "bad_name":
        vehicle = _vehicle_yaml(tmp_path)
        vehicle.write_text(vehicle.read_text().replace("DICT_6X6_250", "DICT_6X6_2500"))
        expected = "vehicle.yaml: dictionary"
    else:
        vehicle, expected = _vehicle_yaml(tmp_path, dictionary="DICT_4X4_50"), "roof marker 7 (DICT_4X4_50) not found"
    result = _cli("park", str(flight_dir / "video.mp4"), "--camera", str(flight_dir / "camera.yaml"),
                  "--vehicle", str(vehicle), "--out", str(tmp_path / "out"), "--max-frames", "3")
    assert result.returncode == 2
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("skygraph: error: ") and expected in last, result.stderr
    assert "Traceback" not in result.stderr


def test_perimeter_law_option_takes_numbers_or_the_fit_scripts_json(flight_dir, tmp_path):
    law = tmp_path / "law.json"
    law.write_text(json.dumps({"a": 1475.0, "b": 1.0, "r2": 0.9999}))
    for given, source in (("1475,1.0", "given"), (str(law), str(law))):
        out = tmp_path / f"out_{source == 'given'}"
        result = _cli("park", str(flight_dir / "video.mp4"), "--camera", str(flight_dir / "camera.yaml"),
                      "--vehicle", str(flight_dir / "vehicle.yaml"), "--out", str(out), "--max-frames", "2",
                      "--tracker", "centre", "--perimeter-law", given, "--log-image-rate", "0")
        assert result.returncode == 0, result.stderr
        assert json.loads((out / "summary.json").read_text())["perimeter_law"]["source"] == source
    result = _cli("park", str(flight_dir / "video.mp4"), "--camera", str(flight_dir / "camera.yaml"),
                  "--vehicle", str(flight_dir / "vehicle.yaml"), "--out", str(tmp_path / "x"), "--perimeter-law", "7,x")
    assert result.returncode == 2 and "--perimeter-law: expected A,B" in result.stderr.splitlines()[-1]


# ---------------------------------------------------------------------------
# the pipeline API: ParkRequest -> run_park -> ParkOutcome


@pytest.mark.parametrize("field, value, line", [
    ("working_width_px", 10, "--working-width: expected at least 64 pixels, got 10"),
    ("max_frames", 0, "--max-frames: expected a positive number of frames, got 0"),
    ("spot_size_m", (1.0, 2.0), "--spot-size: spot size: expected 1.5..6 x 3..10 metres, got 1.0 x 2.0"),
    ("perimeter_law", (0.0, 1.0), "--perimeter-law: a: expected a positive number, got 0.0"),
    ("method", "pnp", "--method: expected one of scale, smoother, got 'pnp'"),
    ("log_image_width_px", 3, "--log-image-width: image width: expected at least 16 px, got 3"),
])
def test_a_park_request_with_a_bad_field_raises_the_commands_one_line_error(tmp_path, field, value, line):
    from skygraph.errors import SkygraphError
    from skygraph.parking.request import ParkRequest

    with pytest.raises(SkygraphError) as raised:
        ParkRequest(video=tmp_path / "v.mp4", camera=tmp_path / "c.yaml", vehicle=tmp_path / "v.yaml",
                    out=tmp_path / "out", **{field: value})
    assert str(raised.value) == line


def test_run_park_writes_what_the_command_writes(flight_dir, scale_run, tmp_path):
    from skygraph.parking.request import ParkRequest
    from skygraph.parking.run import run_park

    cli_out, result = scale_run
    outcome = run_park(ParkRequest(video=str(flight_dir / "video.mp4"), camera=flight_dir / "camera.yaml",
                                   vehicle=flight_dir / "vehicle.yaml", out=tmp_path / "api"))
    assert not outcome.partial and outcome.method == "scale"
    assert [p.name for p in outcome.written][-1] == "report.html" and outcome.report == tmp_path / "api" / "report.html"
    assert {p.name for p in outcome.written} == {p.name for p in cli_out.iterdir() if not p.name.startswith(".")}
    for name in ("spots.csv", "vehicle.csv", "distances.csv"):
        assert (tmp_path / "api" / name).read_bytes() == (cli_out / name).read_bytes(), name
    timing = ("stage_seconds", "timings", "wall_time_s", "frames_per_second_processed")
    summaries = [json.loads((out / "summary.json").read_text()) for out in (tmp_path / "api", cli_out)]
    assert [{k: v for k, v in s.items() if k not in timing} for s in summaries] == \
        [{k: v for k, v in summaries[1].items() if k not in timing}] * 2
    assert outcome.summary["spots_found"] == summaries[0]["spots_found"]
    assert outcome.status_line.split(" (")[0] == "parked 30 frames with scale"
    assert outcome.status_line.split("): ")[1] in result.stderr


# ---------------------------------------------------------------------------
# in-process: rendered frames straight from the flight object


class _Frames:
    def __init__(self, flight, frames, interrupt_after: int | None = None):
        self.flight, self.frames, self.interrupt_after = flight, list(frames), interrupt_after

    def __iter__(self):
        from skygraph.datasets.video import VideoFrame

        for k, f in enumerate(self.frames):
            if self.interrupt_after is not None and k == self.interrupt_after:
                raise KeyboardInterrupt
            yield VideoFrame(f, round(self.flight.t_s[f] * 1e9), self.flight.render_frame(f))


@pytest.fixture(scope="module")
def hover():
    return simulate_parking(ParkingConfig(width_px=960))


def _truth_spot(flight, frame, observation, camera) -> int | None:
    """The truth spot whose corners the observation's corners are (through the true camera)."""
    from skygraph.frontend.undistort import normalised_rays

    rays = normalised_rays(camera, observation.corners_px)
    T = flight.map_T_cam[frame]
    d = rays @ T[:3, :3].T
    ground = T[:2, 3] + (-T[2, 3] / d[:, 2])[:, None] * d[:, :2]
    truth = flight.spot_corners_map[:, list(observation.corner_index)]
    error = np.linalg.norm(truth - ground[None], axis=2).max(axis=1)
    best = int(np.argmin(error))
    return int(flight.spot_ids[best]) if error[best] < 0.15 else None


def test_spot_ids_hold_while_the_car_drives_over_the_entrance(hover):
    camera, vehicle = camera_model(hover.reported_camera), vehicle_of(hover)
    # From the aisle through the turn into the spot, the bonnet sweeping over the
    # target's and its neighbour's entrance corners.
    frames = list(range(330, 600, 27))
    detector = MarkerDetector(DetectorConfig(vehicle.dictionary), camera)
    run = park_frames(_Frames(hover, frames), detector, camera, vehicle, ParkOptions(), 25.0)
    assert len(run.records) == len(frames) and not run.partial
    ids_of: dict[int, set[int]] = {}
    for record in run.records:
        for observation in record.spots.spots:
            truth = _truth_spot(hover, record.frame, observation, camera)
            assert truth is not None, (record.frame, observation)
            ids_of.setdefault(truth, set()).add(observation.spot_id)
    assert all(len(ids) == 1 for ids in ids_of.values()), ids_of
    assert len({next(iter(ids)) for ids in ids_of.values()}) == len(ids_of)  # one id per spot
    target = hover.target_spot_id
    assert target in ids_of
    # The car placed in every frame, all but the first by its fit to the map.
    assert [r.placed for r in run.records][1:] == ["map"] * (len(frames) - 1)
    truth_xy = hover.vehicle_xy_yaw[frames]
    estimate = np.array([r.vehicle_xy_yaw for r in run.records])
    moved = estimate[:, :2] - estimate[0, :2]
    truth_moved = truth_xy[:, :2] - truth_xy[0, :2]
    c, s = np.cos(truth_xy[0, 2]), np.sin(truth_xy[0, 2])
    truth_moved = truth_moved @ np.array([[c, s], [-s, c]]).T  # into the first frame's vehicle axes
    assert np.max(np.linalg.norm(moved - truth_moved, axis=1)) < 0.08


def test_an_interrupted_run_keeps_its_frames_and_the_smoother_gives_way(hover):
    camera, vehicle = camera_model(hover.reported_camera), vehicle_of(hover)
    detector = MarkerDetector(DetectorConfig(vehicle.dictionary), camera)
    run = park_frames(_Frames(hover, range(0, 10, 2), interrupt_after=3), detector, camera, vehicle,
                      ParkOptions(method="smoother", tracker=TrackerConfig(method="centre")), 25.0)
    assert run.partial and len(run.records) == 3
    solution, _ = solve_park(run, camera, vehicle, ParkOptions(method="smoother"))
    assert solution.label == "scale" and "interrupted after 3 frames" in solution.fallback_reason
    assert len(solution.vehicle) == 3 and len(solution.spots) > 20


def test_spot_outlines_in_the_log_run_along_the_lines_of_partly_seen_spots():
    from skygraph.logs.park import outline_order, spot_scene

    assert outline_order((0, 1, 2, 3)) == [0, 1, 2, 3]
    assert outline_order((0, 2, 3)) == [2, 3, 0]  # corner 1 missing: 2-3-0, not across the spot
    assert outline_order((0, 3)) == [3, 0]
    scene = spot_scene(0, [(5, 0, 0.0, 0.0), (5, 2, 2.4, 4.9), (5, 3, 0.0, 4.9), (9, 1, 7.0, 0.0)])
    loop = {e.id: e for e in scene.entities}
    assert [(p.x, p.y) for p in loop["spot/5"].lines[0].points] == [(2.4, 4.9), (0.0, 4.9), (0.0, 0.0)]
    assert len(loop["spot/9"].lines[0].points) == 4  # a lone corner shows as a small cross
