"""run.mcap of `skygraph park` on a small simulated parking flight: every message
decodes with the schema embedded in the file, and `skygraph replay --export`
writes spots.csv, vehicle.csv and distances.csv again from the log alone, byte
for byte equal to what park wrote (scale and smoother)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from skygraph.outputs import read_csv
from skygraph.logs.messages import ParkFrameDiagnostics, json_schema
from skygraph.logs.park import DIAGNOSTICS_SCHEMA, RUN_METADATA, TOPIC_SPOTS, spot_scene
from skygraph.logs.replay import decoder_factories, read_info

pytestmark = pytest.mark.slow

CSVS = ("spots.csv", "vehicle.csv", "distances.csv")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skygraph", *args], capture_output=True, text=True, timeout=240)


@pytest.fixture(scope="module")
def runs(parked) -> dict[str, Path]:
    """tests/conftest.py's park runs (scale, smoother) on its 6-frame parking flight."""
    return parked


@pytest.mark.parametrize("method", ["scale", "smoother"])
def test_replay_export_rewrites_the_park_csvs_byte_for_byte(runs, tmp_path, method):
    run = runs[method]
    result = _cli("replay", str(run / "run.mcap"), "--export", str(tmp_path / "again"))
    assert result.returncode == 0, result.stderr
    assert "wrote 3 files" in result.stdout and "/map/parking_spots" in result.stdout
    for name in CSVS:
        assert (tmp_path / "again" / name).read_bytes() == (run / name).read_bytes(), name
    # Not trivially equal: the map, the car in every frame, distances per mapped corner.
    spots, vehicle, distances = (read_csv(run / name, ()) for name in CSVS)
    assert len(spots["spot_id"]) >= 8 and len(vehicle["frame"]) == 6
    assert len(distances["frame"]) == 6 * len(spots["spot_id"])
    if method == "smoother":
        assert (distances["std"] > 0).all()


def test_every_park_message_decodes_with_the_embedded_schema_and_its_frame_time(runs):
    run = runs["smoother"]
    counts: dict[str, int] = {}
    with open(run / "run.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=decoder_factories())
        summary = reader.get_summary()
        assert summary.statistics.message_count > 0 and summary.chunk_indexes
        diagnostics = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert message.publish_time == message.log_time
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                assert schema.name == DIAGNOSTICS_SCHEMA
                assert json.loads(schema.data) == json_schema(ParkFrameDiagnostics)
                diagnostics[message.log_time] = decoded
            elif hasattr(decoded, "timestamp"):
                assert decoded.timestamp.ToNanoseconds() == message.log_time, channel.topic
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name for a in reader.iter_attachments()}
    assert attachments == {"camera.yaml", "vehicle.yaml"}
    assert metadata[RUN_METADATA]["method"] == "smoother"
    assert counts["/diagnostics/frame"] == 6 and counts["/vehicle/pose"] == 6 and counts["/tf"] == 6
    assert counts["/camera/image/compressed"] == counts["/camera/calibration"] == counts["/camera/annotations"] >= 1
    # The distances the log keeps per frame are the method's, with a stated 1-sigma.
    distances = read_csv(run / "distances.csv", ("frame",))
    first = min(diagnostics)
    kept = diagnostics[first]["distances"]
    assert len(kept) == int((distances["frame"] == diagnostics[first]["frame"]).sum())
    assert all(std is not None and std > 0 for *_, std, _ in kept)


@pytest.mark.parametrize("method", ["scale", "smoother"])
def test_every_json_message_follows_the_schema_its_channel_carries(runs, method):
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    checked = 0
    with open(runs[method] / "run.mcap", "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            if channel.message_encoding != "json":
                continue
            assert schema.encoding == "jsonschema", channel.topic
            if schema.id not in validators:
                embedded = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(embedded)
                validators[schema.id] = jsonschema.Draft202012Validator(embedded)
            validators[schema.id].validate(json.loads(message.data))
            checked += 1
    assert checked == 6  # every frame's diagnostics


def test_replay_lists_the_park_topics_from_the_summary(runs):
    info = read_info(runs["scale"] / "run.mcap")
    topics = {t.topic: t for t in info.topics}
    assert info.indexed and not info.truncated
    assert {"/tf", "/vehicle/pose", "/vehicle/box", TOPIC_SPOTS, "/diagnostics/frame", "/log"} <= set(topics)
    assert topics["/vehicle/pose"].schema == "foxglove.PoseInFrame"
    assert topics[TOPIC_SPOTS].schema == "foxglove.SceneUpdate"
    assert topics["/diagnostics/frame"].message_count == 6


def _messages(log: Path):
    from skygraph.logs.replay import iter_decoded

    return list(iter_decoded(log))


def test_a_park_log_cut_before_its_end_exports_the_last_map_shown_and_says_so(runs, tmp_path, capsys):
    from skygraph.logs.replay import export_park_csvs

    log = runs["scale"] / "run.mcap"
    messages = _messages(log)
    last_map = max(i for i, m in enumerate(messages) if m.topic == TOPIC_SPOTS)
    # The scale method's map grows with the images; the end writes the whole run's, with frames_seen.
    assert len([m for m in messages if m.topic == TOPIC_SPOTS]) >= 2
    written = export_park_csvs(log, messages[:last_map], tmp_path)
    assert "ends before the run's final spot map" in capsys.readouterr().err
    assert [p.name for p in written] == list(CSVS)
    spots = read_csv(tmp_path / "spots.csv", ("spot_id", "corner", "x", "y", "frames_seen"))
    final = read_csv(runs["scale"] / "spots.csv", ("spot_id", "corner", "x", "y"))
    assert len(spots) > 0 and np.isnan(spots["frames_seen"]).all()
    assert set(zip(spots["spot_id"], spots["corner"])) <= set(zip(final["spot_id"], final["corner"]))
    # The car and the distances are whole: they come with every frame.
    assert (tmp_path / "vehicle.csv").read_bytes() == (runs["scale"] / "vehicle.csv").read_bytes()


def test_a_park_log_without_distances_exports_the_rest_and_says_so(runs, tmp_path, capsys):
    from dataclasses import replace

    from skygraph.logs.replay import export_park_csvs

    log = runs["smoother"] / "run.mcap"
    older = [replace(m, message={k: v for k, v in m.message.items() if k != "distances"})
             if m.topic == "/diagnostics/frame" else m for m in _messages(log)]
    written = export_park_csvs(log, older, tmp_path)
    assert "no distances.csv" in capsys.readouterr().err
    assert [p.name for p in written] == ["spots.csv", "vehicle.csv"] and not (tmp_path / "distances.csv").exists()
    assert (tmp_path / "spots.csv").read_bytes() == (runs["smoother"] / "spots.csv").read_bytes()


def _ellipse_points(line) -> np.ndarray:
    """A LinePrimitive's points on the ground, map frame (its pose: a yaw and a translation)."""
    q, t = line.pose.orientation, line.pose.position
    yaw = 2 * np.arctan2(q.z, q.w)
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return np.array([[p.x, p.y] for p in line.points]) @ rotation.T + [t.x, t.y]


def test_each_mapped_corner_with_a_covariance_gets_its_one_sigma_ellipse(rng):
    corners = {0: (1.0, 2.0), 1: (3.5, 2.0), 2: (3.5, -3.0), 3: (1.0, -3.0)}
    rows = [(7, c, x, y, 5) for c, (x, y) in corners.items()]
    covariances = {}
    for c in (0, 1, 2):  # corner 3's covariance is not known: no ellipse
        a = rng.normal(0, 0.01, (2, 2))
        covariances[7, c] = a @ a.T + np.diag([1e-5, 4e-5])
    update = spot_scene(1_000, rows, covariances)
    entity, = update.entities
    loops = [line for line in entity.lines if line.type == line.LINE_LOOP]
    outline, ellipses = loops[0], loops[1:]
    assert [(p.x, p.y) for p in outline.points] == list(corners.values())
    assert len(ellipses) == 3
    stated = json.loads({m.key: m.value for m in entity.metadata}["ellipses"])
    for c, line in zip((0, 1, 2), ellipses):
        cov = covariances[7, c]
        offset = _ellipse_points(line) - corners[c]
        minor, major = np.sqrt(np.linalg.eigvalsh(cov))
        radius = np.linalg.norm(offset, axis=1)
        assert radius.max() == pytest.approx(major, rel=1e-9) and radius.min() == pytest.approx(minor, rel=1e-9)
        assert stated[str(c)][:2] == pytest.approx([major, minor], rel=1e-12)
        assert np.allclose(np.einsum("ni,ij,nj->n", offset, np.linalg.inv(cov), offset), 1.0, rtol=1e-9)
    assert entity.texts[0].text == f"7 ±{max(e[0] for e in stated.values()) * 100:.1f} cm"
    # Without covariances (the scale method): the outline and id alone.
    plain, = spot_scene(1_000, rows).entities
    assert len(plain.lines) == 1 and plain.texts[0].text == "7" and "ellipses" not in {m.key for m in plain.metadata}


def _spot_scenes(log: Path) -> list:
    return [m.message for m in _messages(log) if m.topic == TOPIC_SPOTS]


def test_the_smoothers_spot_map_carries_an_ellipse_per_corner_and_the_scale_map_none(runs):
    spots = read_csv(runs["smoother"] / "spots.csv", ("spot_id", "corner", "x", "y"))
    where = {(int(s), int(c)): (x, y) for s, c, x, y in zip(spots["spot_id"], spots["corner"], spots["x"], spots["y"])}
    for scene in _spot_scenes(runs["smoother"] / "run.mcap"):
        drawn = 0
        for entity in scene.entities:
            spot_id = int(entity.id.split("/")[1])
            stated = json.loads({m.key: m.value for m in entity.metadata}["ellipses"])
            loops = [line for line in entity.lines if line.type == line.LINE_LOOP][-len(stated):]
            for (corner, (major, minor, _)), line in zip(stated.items(), loops):
                centre = (line.pose.position.x, line.pose.position.y)
                assert centre == pytest.approx(where[spot_id, int(corner)], abs=1e-6)  # spots.csv: 6 decimals
                radius = np.linalg.norm(_ellipse_points(line) - centre, axis=1)
                assert radius.max() == pytest.approx(major) and radius.min() == pytest.approx(minor)
                assert 1e-4 < minor <= major < 0.5  # a mapped corner: millimetres to decimetres
                drawn += 1
        assert drawn == len(where)
    for scene in _spot_scenes(runs["scale"] / "run.mcap"):
        assert all("ellipses" not in {m.key for m in e.metadata} for e in scene.entities)
