"""run.mcap as TrackLog writes it, read back with mcap's own reader and every message
decoded with the schema embedded in the file (no generated classes of ours); the
JPEG spool that carries the images from pass 1 to the log."""

from __future__ import annotations

import io
import json

import cv2
import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from skygraph.frontend.pnp import estimate_frame, rvec_tvec_from_site_T_cam
from skygraph.frontend.types import CameraModel, FeatureMarker, FrameDetections, MarkerDetection, Site, Target
from skygraph.errors import InputError
from skygraph.logs.messages import FrameDiagnostics, json_schema
from skygraph.logs.track import DIAGNOSTICS_SCHEMA, RUN_METADATA, TrackLog
from skygraph.estimation.types import FeatureState
from skygraph.logs.base import END_METADATA, ImageSpool, LogSettings, distortion_model, parse_start_time_ns
from skygraph.logs.replay import JsonDecoderFactory
from skygraph.paving.solve import SolvedCamera, SolvedFrame, SolvedTarget

WIDTH, HEIGHT, FPS = 1920, 1080, 10.0
K = np.array([[1400.0, 0.0, 959.5], [0.0, 1400.0, 539.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.05, 0.01, 0.0005, -0.0003, 0.0])
MARKER_SIZE_M = 0.5
FEATURES = {0: [-3.0, -2.0, 0.0], 1: [3.0, -2.2, 0.0], 2: [3.2, 2.0, 0.0], 3: [-2.8, 2.1, 0.0], 4: [0.0, 0.0, 0.0]}
ROLLER_ID, ROLLER_HEIGHT_M = 10, 1.0
BASE_NS = 1_715_000_000_123_456_789  # an absolute start: 64-bit times must survive every reader
N_FRAMES = 12
LOST_FRAME = 5  # only three feature markers are seen
ATTACHMENTS = {"camera.yaml": b"%YAML:1.0\nimage_width: 1920\n", "site.yaml": b"dictionary: DICT_4X4_50\n"}


def _camera() -> CameraModel:
    return CameraModel(WIDTH, HEIGHT, K, DIST)


def _site() -> Site:
    return Site("DICT_4X4_50", MARKER_SIZE_M, tuple(FeatureMarker(i, p, 0.02) for i, p in FEATURES.items()),
                (Target("roller1", ROLLER_ID, ROLLER_HEIGHT_M, MARKER_SIZE_M, kind="roller"),))


def _site_T_cam(frame: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [0.1 * frame, -0.05 * frame, 9.0]
    return pose


def _detections(frame: int, stamp_ns: int, rng) -> FrameDetections:
    """Corners projected through the distorted camera, with 0.1 px noise."""
    rvec, tvec = rvec_tvec_from_site_T_cam(_site_T_cam(frame))
    half = MARKER_SIZE_M / 2
    square = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    centres = {i: np.array(p) for i, p in FEATURES.items() if frame != LOST_FRAME or i < 3}
    centres[ROLLER_ID] = np.array([-1.5 + 0.3 * frame, 0.3, ROLLER_HEIGHT_M])
    markers = []
    for marker_id, centre in centres.items():
        corners, _ = cv2.projectPoints(centre + square, rvec, tvec, K, DIST)
        markers.append(MarkerDetection(marker_id, corners.reshape(4, 2) + rng.normal(0, 0.1, (4, 2))))
    return FrameDetections(frame, stamp_ns, tuple(markers), rejected_ids=(33,))


def _solved(estimate, std=None) -> SolvedFrame:
    """The per-frame estimate as the solve step hands it on, with `std` for every target."""
    return SolvedFrame(estimate.frame, estimate.stamp_ns,
                       SolvedCamera(estimate.camera.site_T_cam) if estimate.camera.ok else None,
                       tuple(SolvedTarget(t.site_t_target, std) if t.ok else None for t in estimate.targets))


def _stamps_ns(rng) -> list[int]:
    """10 fps with a few microseconds of container jitter."""
    return [round(k * 1e9 / FPS) + (0 if k == 0 else int(rng.integers(-5000, 5000))) for k in range(N_FRAMES)]


def _write(rng, settings=LogSettings(base_time_ns=BASE_NS), interrupt_at: int | None = None, std=None,
           image: np.ndarray | None = None) -> tuple[bytes, list]:
    camera, site = _camera(), _site()
    buffer = io.BytesIO()
    frames = []
    if image is None:
        image = cv2.cvtColor(np.tile(np.linspace(0, 255, WIDTH, dtype=np.uint8), (HEIGHT, 1)), cv2.COLOR_GRAY2BGR)
    try:
        with ImageSpool(camera, settings, FPS) as spool, TrackLog(
                buffer, camera, site, "pnp", FPS, settings, {"options": {"plane_z0": False}}, ATTACHMENTS) as log:
            for k, stamp in enumerate(_stamps_ns(rng)):
                if k == interrupt_at:
                    raise KeyboardInterrupt
                detections = _detections(k, stamp, rng)
                estimate = estimate_frame(detections, camera, site)
                spool.offer(k, stamp, image)
                log.frame(detections, estimate, _solved(estimate, std), spool.jpeg(k),
                          {"detect": 0.01, "estimate": 0.002})
                frames.append((detections, estimate))
            log.end()
    except KeyboardInterrupt:
        pass
    return buffer.getvalue(), frames


def _decoded(data: bytes) -> list:
    reader = make_reader(io.BytesIO(data), decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
    return list(reader.iter_decoded_messages(log_time_order=False))


def _timestamps_ns(message) -> list[int]:
    """Every google.protobuf.Timestamp in a decoded protobuf message, however deep."""
    found = []
    for descriptor, value in message.ListFields():
        if descriptor.message_type is None:
            continue
        values = value if descriptor.is_repeated else [value]
        for item in values:
            if descriptor.message_type.full_name == "google.protobuf.Timestamp":
                found.append(item.ToNanoseconds())
            else:
                found.extend(_timestamps_ns(item))
    return found


def test_every_message_decodes_with_the_embedded_schema_and_carries_its_frame_time(rng):
    data, frames = _write(rng)
    frame_times = {BASE_NS + d.stamp_ns for d, _ in frames}
    messages = _decoded(data)
    assert len(messages) > 5 * N_FRAMES
    previous = 0
    for schema, channel, message, decoded in messages:
        assert message.log_time == message.publish_time, channel.topic
        assert message.log_time in frame_times, channel.topic
        assert message.log_time >= previous, f"{channel.topic} written out of log-time order"
        previous = message.log_time
        if channel.message_encoding == "json":
            assert schema.encoding == "jsonschema"
            stamp = decoded["timestamp"]["sec"] * 10**9 + decoded["timestamp"]["nsec"]
            assert stamp == message.log_time
        else:
            assert schema.encoding == "protobuf" and schema.name.startswith("foxglove.")
            stamps = _timestamps_ns(decoded)
            if channel.topic != "/map/markers" or decoded.entities:
                assert stamps, f"{channel.topic}: no in-message timestamp"
            assert set(stamps) == {message.log_time}, channel.topic


def test_summary_statistics_chunk_indexes_attachments_and_metadata_are_written(rng):
    noise = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)  # JPEGs of noise stay large
    data, _ = _write(rng, LogSettings(base_time_ns=BASE_NS, image_rate_hz=10.0), image=noise)
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(_decoded(data))
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert all(c.message_index_offsets for c in summary.chunk_indexes)
    assert len(summary.chunk_indexes) > 1  # 12 large JPEGs do not fit one 1 MiB chunk
    assert {a.name: a.data for a in reader.iter_attachments()} == ATTACHMENTS
    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    run = metadata[RUN_METADATA]
    assert run["method"] == "pnp" and int(run["base_time_ns"]) == BASE_NS
    assert json.loads(run["targets"]) == ["roller1"] and json.loads(run["options"]) == {"plane_z0": False}
    assert "opencv" in json.loads(run["versions"])
    assert metadata[END_METADATA] == {"frames": str(N_FRAMES), "partial": "false"}


def test_topics_counts_and_rates(rng):
    data, frames = _write(rng)
    by_topic: dict[str, list] = {}
    for _, channel, message, decoded in _decoded(data):
        by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
    times = [BASE_NS + d.stamp_ns for d, _ in frames]
    camera_ok = [t for t, (_, e) in zip(times, frames) if e.camera.ok]
    assert len(camera_ok) == N_FRAMES - 1
    assert [t for t, _ in by_topic["/camera/pose"]] == camera_ok
    assert [t for t, _ in by_topic["/tf"]] == camera_ok  # the roller is estimated only with the camera
    assert [t for t, _ in by_topic["/equipment/roller1/pose"]] == camera_ok
    assert [t for t, _ in by_topic["/diagnostics/frame"]] == times
    # 5 Hz on a 10 fps video with jittered stamps: every second frame, not a drifting schedule.
    image_times = [times[k] for k in range(0, N_FRAMES, 2)]
    for topic in ("/camera/image/compressed", "/camera/calibration", "/camera/annotations"):
        assert [t for t, _ in by_topic[topic]] == image_times, topic
    assert [t for t, _ in by_topic["/tf_static"]] == [times[0]]
    assert [t for t, _ in by_topic["/map/markers"]] == [times[0]]
    (t_end, trajectory), = by_topic["/equipment/roller1/trajectory/pnp"]
    assert t_end == times[-1] and trajectory.frame_id == "site" and len(trajectory.poses) == N_FRAMES - 1
    logs = [m.message for _, m in by_topic["/log"]]
    assert any(f"frame {LOST_FRAME}: no camera estimate: 3 feature markers in view" in text for text in logs)
    assert any(f"frame {LOST_FRAME + 1}: camera estimate regained" in text for text in logs)
    assert logs[-1] == f"run finished: {N_FRAMES} frames"

    static, = [m for _, m in by_topic["/tf_static"]]
    assert {t.child_frame_id for t in static.transforms} == {f"marker/{i}" for i in FEATURES}
    scene, = [m for _, m in by_topic["/map/markers"]]
    assert sorted(e.id for e in scene.entities) == sorted(f"marker/{i}" for i in FEATURES)
    assert all(e.texts[0].text == f"{e.id.split('/')[1]} ±2.0 cm" and e.cubes and e.lines for e in scene.entities)


def test_transforms_and_poses_state_zero_translation_and_identity_rotation(rng):
    data, frames = _write(rng)
    for _, channel, _, decoded in _decoded(data):
        if channel.topic in ("/tf", "/tf_static"):
            for transform in decoded.transforms:
                assert transform.HasField("translation") and transform.HasField("rotation")
                assert transform.parent_frame_id == "site"
                q = transform.rotation
                assert q.x**2 + q.y**2 + q.z**2 + q.w**2 == pytest.approx(1.0)
            origin = [t for t in decoded.transforms if t.child_frame_id == "marker/4"]
            if origin:  # the marker at the site origin: a zero translation is still written
                assert origin[0].translation.x == origin[0].translation.y == origin[0].translation.z == 0.0
                assert origin[0].rotation.w == 1.0
        if channel.topic == "/camera/pose":
            _, estimate = next(f for f in frames if f[1].camera.ok and f[1].stamp_ns + BASE_NS == _stamp(decoded))
            p = decoded.pose.position
            assert [p.x, p.y, p.z] == estimate.camera.site_T_cam[:3, 3].tolist()
            assert decoded.frame_id == "site"


def _stamp(message) -> int:
    return message.timestamp.ToNanoseconds()


def test_calibration_and_annotations_match_the_downscaled_image(rng):
    data, frames = _write(rng)
    images, calibrations, annotations = {}, {}, {}
    for _, channel, message, decoded in _decoded(data):
        store = {"/camera/image/compressed": images, "/camera/calibration": calibrations,
                 "/camera/annotations": annotations}.get(channel.topic)
        if store is not None:
            store[message.log_time] = decoded
    assert images.keys() == calibrations.keys() == annotations.keys()
    t0 = BASE_NS + frames[0][0].stamp_ns
    picture = cv2.imdecode(np.frombuffer(images[t0].data, np.uint8), cv2.IMREAD_COLOR)
    assert images[t0].format == "jpeg" and images[t0].frame_id == "camera"
    assert picture.shape[:2] == (720, 1280)
    calibration = calibrations[t0]
    assert (calibration.width, calibration.height, calibration.frame_id) == (1280, 720, "camera")
    assert calibration.distortion_model == "plumb_bob" and list(calibration.D) == DIST.tolist()
    K_logged = np.array(calibration.K).reshape(3, 3)
    assert np.array(calibration.P).reshape(3, 4)[:, :3].tolist() == K_logged.tolist()
    assert list(calibration.R) == np.eye(3).ravel().tolist()

    # A marker corner projected with the logged calibration lands where the annotation is,
    # once Foxglove's pixel origin (the top-left pixel's corner) is accounted for.
    detections = frames[0][0]
    roller = next(m for m in detections.markers if m.marker_id == ROLLER_ID)
    outline = next(p for p, t in zip(annotations[t0].points, annotations[t0].texts) if t.text == "10 roller1")
    rvec, tvec = rvec_tvec_from_site_T_cam(_site_T_cam(0))
    centre = np.array([-1.5, 0.3, ROLLER_HEIGHT_M])
    half = MARKER_SIZE_M / 2
    corner, _ = cv2.projectPoints(centre + [[-half, half, 0]], rvec, tvec, K_logged, np.array(calibration.D))
    logged = np.array([outline.points[0].x, outline.points[0].y])
    assert np.linalg.norm(corner.ravel() + 0.5 - logged) < 0.2  # the 0.1 px corner noise, scaled by 2/3
    assert np.allclose(logged, (roller.corners_px[0] + 0.5) * (1280 / 1920, 720 / 1080))
    assert len(annotations[t0].points) == len(detections.markers)


def json_messages_against_embedded_schemas(data: bytes) -> dict[str, int]:
    """Every JSON message of an MCAP file validated against the JSON Schema its channel
    carries (2020-12); messages per schema name. Raises jsonschema.ValidationError."""
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    counts: dict[str, int] = {}
    for schema, channel, message in make_reader(io.BytesIO(data)).iter_messages():
        if channel.message_encoding != "json":
            continue
        assert schema.encoding == "jsonschema", channel.topic
        if schema.id not in validators:
            embedded = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(embedded)
            validators[schema.id] = jsonschema.Draft202012Validator(embedded)
        validators[schema.id].validate(json.loads(message.data))
        counts[schema.name] = counts.get(schema.name, 0) + 1
    return counts


@pytest.mark.parametrize("std", [None, [0.01, 0.02, 0.05]])
def test_every_json_message_follows_the_schema_its_channel_carries(rng, std):
    data, _ = _write(rng, std=std)
    assert json_messages_against_embedded_schemas(data) == {DIAGNOSTICS_SCHEMA: N_FRAMES}


def test_the_embedded_diagnostics_schema_is_the_one_generated_from_the_message_definition(rng):
    data, _ = _write(rng)
    schemas = {s.name: json.loads(s.data) for s, c, _ in make_reader(io.BytesIO(data)).iter_messages()
               if c.topic == "/diagnostics/frame"}
    assert schemas == {DIAGNOSTICS_SCHEMA: json_schema(FrameDiagnostics)}
    schema = schemas[DIAGNOSTICS_SCHEMA]
    message = next(json.loads(m.data) for _, c, m in make_reader(io.BytesIO(data)).iter_messages()
                   if c.topic == "/diagnostics/frame")
    jsonschema.validate(message, schema)
    # A key the definition lacks, or one it requires missing, is refused: the schema pins the messages.
    with pytest.raises(jsonschema.ValidationError, match="Additional properties"):
        jsonschema.validate({**message, "extra": 1}, schema)
    with pytest.raises(jsonschema.ValidationError, match="'camera' is a required property"):
        jsonschema.validate({k: v for k, v in message.items() if k != "camera"}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**message, "camera": {**message["camera"], "std_m": [0.1, 0.2]}}, schema)


def test_diagnostics_hold_statuses(rng):
    data, frames = _write(rng, std=[0.01, 0.02, 0.05])
    diagnostics = [d for _, c, _, d in _decoded(data) if c.topic == "/diagnostics/frame"]
    assert len(diagnostics) == N_FRAMES
    for record, (detections, estimate) in zip(diagnostics, frames):
        assert record["frame"] == detections.frame and record["stamp_ns"] == detections.stamp_ns
        assert record["camera"]["status"] == estimate.camera.status
        assert record["rejected_ids"] == [33]
        assert {d["id"] for d in record["detections"]} == {m.marker_id for m in detections.markers}
        roller = record["targets"]["roller1"]
        assert roller["status"] == estimate.targets[0].status
        assert roller["std_m"] == ([0.01, 0.02, 0.05] if estimate.targets[0].ok else None)
        assert set(record["timings_ms"]) == {"detect", "estimate", "log"}
    lost = diagnostics[LOST_FRAME]
    assert lost["camera"]["reprojection_rms_px"] is None  # NaN is no JSON: null
    assert lost["camera"]["reason"] == "3 feature markers in view, need 4"


def test_an_interrupted_run_still_has_a_summary_and_says_it_was_cut_short(rng):
    data, frames = _write(rng, interrupt_at=7)
    assert len(frames) == 7
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None and summary.chunk_indexes
    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert metadata[END_METADATA] == {"frames": "7", "partial": "true", "reason": "interrupted"}
    decoded = _decoded(data)
    logs = [d.message for _, c, _, d in decoded if c.topic == "/log"]
    assert logs[-1] == "run cut short after 7 frames: interrupted"
    trajectory = [d for _, c, _, d in decoded if c.topic == "/equipment/roller1/trajectory/pnp"]
    assert len(trajectory) == 1 and len(trajectory[0].poses) == sum(e.targets[0].ok for _, e in frames)


def test_long_trajectories_are_decimated_keeping_both_ends(rng):
    data, frames = _write(rng, LogSettings(image_rate_hz=0.0, trajectory_max_poses=4))
    decoded = _decoded(data)
    assert not [c for _, c, _, _ in decoded if c.topic.startswith("/camera/image")]
    trajectory, = [d for _, c, _, d in decoded if c.topic.endswith("/trajectory/pnp")]
    found = [e.targets[0].site_t_target for _, e in frames if e.targets[0].ok]
    assert len(trajectory.poses) == 4
    first, last = trajectory.poses[0].position, trajectory.poses[-1].position
    assert [first.x, first.y, first.z] == found[0].tolist() and [last.x, last.y, last.z] == found[-1].tolist()


def test_rational_distortion_keeps_k4_to_k6_and_plain_stays_plumb_bob():
    assert distortion_model([0.1, 0.01, 0, 0, 0.001])[0] == "plumb_bob"
    assert distortion_model([0.1, 0.01, 0, 0, 0.001, 0, 0, 0])[0] == "plumb_bob"
    model, D = distortion_model([0.1, 0.01, 0, 0, 0.001, 0.2, 0.0, 0.01])
    assert model == "rational_polynomial" and D.tolist() == [0.1, 0.01, 0, 0, 0.001, 0.2, 0.0, 0.01]


def test_start_time_is_read_as_ns_or_iso_8601_with_a_zone():
    assert parse_start_time_ns("1715000000123456789") == 1715000000123456789
    assert parse_start_time_ns("2024-05-06T12:53:20.5Z") == 1715000000_500_000_000
    assert parse_start_time_ns("2024-05-06T14:53:20+02:00") == 1715000000_000_000_000
    with pytest.raises(InputError, match="time zone"):
        parse_start_time_ns("2024-05-06T12:53:20")
    with pytest.raises(InputError, match="ISO 8601"):
        parse_start_time_ns("yesterday")


def test_frames_going_back_in_time_are_refused(rng):
    camera, site = _camera(), _site()
    with TrackLog(io.BytesIO(), camera, site, "pnp", FPS) as log:
        first = _detections(1, 100_000_000, rng)
        estimate = estimate_frame(first, camera, site)
        log.frame(first, estimate, _solved(estimate))
        earlier = _detections(0, 0, rng)
        estimate = estimate_frame(earlier, camera, site)
        with pytest.raises(ValueError, match="before the previous frame"):
            log.frame(earlier, estimate, _solved(estimate))


def test_a_solution_of_another_frame_is_refused(rng):
    camera, site = _camera(), _site()
    with TrackLog(io.BytesIO(), camera, site, "pnp", FPS) as log:
        detections = _detections(0, 0, rng)
        other = _detections(1, 100_000_000, rng)
        with pytest.raises(ValueError, match="of one frame, got frames 0, 0 and 1"):
            log.frame(detections, estimate_frame(detections, camera, site),
                      _solved(estimate_frame(other, camera, site)))


def test_the_spool_keeps_scheduled_jpegs_on_disk_in_a_file_without_a_name(rng, tmp_path):
    settings = LogSettings(image_rate_hz=5.0)
    picture = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    with ImageSpool(_camera(), settings, FPS, directory=tmp_path) as spool:
        kept = [k for k, stamp in enumerate(_stamps_ns(rng)) if spool.offer(k, stamp, picture)]
        assert kept == list(range(0, N_FRAMES, 2))
        assert list(tmp_path.iterdir()) == []  # anonymous: gone with the process, however it ends
        assert len(spool) == len(kept) and spool.bytes > 100_000 * len(kept)  # noise JPEGs are large
        decoded = cv2.imdecode(np.frombuffer(spool.jpeg(kept[-1]), np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == (720, 1280, 3)
        assert spool.jpeg(1) is None
    assert spool.jpeg(kept[0]) is None  # closed: nothing is left


def test_the_log_shows_the_solved_estimates_and_the_measurement_beside_them(rng):
    """A target the method bridges (PnP did not see it) still gets its pose, and no
    /log line says it was lost; the camera's body-axis covariance is reported per site axis."""
    camera, site = _camera(), _site()
    yawed = np.eye(4)
    yawed[:3, :3] = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]  # camera x is north, y east
    yawed[:3, 3] = [0.5, 0.2, 9.0]
    covariance = np.diag([1e-6, 1e-6, 1e-6, 0.01**2, 0.02**2, 0.03**2])
    buffer = io.BytesIO()
    with TrackLog(buffer, camera, site, "filter", FPS, LogSettings(image_rate_hz=0)) as log:
        for k in range(3):
            detections = _detections(k, k * 100_000_000, rng)
            if k == 1:  # the roller's marker is not detected in this frame
                detections = FrameDetections(k, detections.stamp_ns,
                                             tuple(m for m in detections.markers if m.marker_id != ROLLER_ID))
            estimate = estimate_frame(detections, camera, site)
            bridged = SolvedTarget([1.0, 2.0, ROLLER_HEIGHT_M], [0.03, 0.04, 0.01], "predicted")
            log.frame(detections, estimate, SolvedFrame(k, detections.stamp_ns, SolvedCamera(yawed, covariance),
                                                        (bridged,)))
    decoded = _decoded(buffer.getvalue())
    poses = [d for _, c, _, d in decoded if c.topic == "/equipment/roller1/pose"]
    assert len(poses) == 3 and [poses[1].pose.position.x, poses[1].pose.position.y] == [1.0, 2.0]
    diagnostics = [d for _, c, _, d in decoded if c.topic == "/diagnostics/frame"]
    roller = diagnostics[1]["targets"]["roller1"]
    assert roller["status"] == "not_seen" and roller["estimated"] is True
    assert roller["solve_status"] == "predicted" and roller["std_m"] == [0.03, 0.04, 0.01]
    assert diagnostics[1]["method"] == "filter"
    assert np.allclose(diagnostics[0]["camera"]["std_m"], [0.02, 0.01, 0.03])  # body x, y swapped on site axes
    logs = [d.message for _, c, _, d in decoded if c.topic == "/log"]
    assert not any("roller1 estimate" in text for text in logs)


def _site_points(line) -> np.ndarray:
    """A LinePrimitive's points in the site frame (its pose: a yaw and a translation)."""
    q, t = line.pose.orientation, line.pose.position
    assert q.x == q.y == 0.0
    yaw = 2 * np.arctan2(q.z, q.w)
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = np.array([[p.x, p.y] for p in line.points])
    assert all(p.z == 0.0 for p in line.points)
    return local @ rotation.T + [t.x, t.y]


def _features(rng) -> tuple[FeatureState, ...]:
    """The smoother's estimates of markers 0-2 with correlated, centimetre-sized xy covariances
    (marker 2 circular, so any orientation is right); 3 and 4 were not estimated."""
    states = []
    for marker_id, rho in ((0, 0.6), (1, -0.8), (2, 0.0)):
        sx, sy, sz = (0.012, 0.004, 0.02) if marker_id != 2 else (0.006, 0.006, 0.02)
        cov = np.array([[sx * sx, rho * sx * sy, 0.3 * sx * sz], [rho * sx * sy, sy * sy, 0.0],
                        [0.3 * sx * sz, 0.0, sz * sz]])
        survey = np.array(FEATURES[marker_id])
        states.append(FeatureState(marker_id, survey + rng.normal(0, 0.02, 3), 0.05 * marker_id, cov, survey, 7))
    return tuple(states)


def test_map_markers_are_replaced_at_the_end_by_the_smoothers_estimates_with_their_covariance_ellipses(rng):
    camera, site = _camera(), _site()
    features = _features(rng)
    buffer = io.BytesIO()
    stamps = []
    with TrackLog(buffer, camera, site, "smoother", FPS, LogSettings(image_rate_hz=0, base_time_ns=BASE_NS)) as log:
        for k in range(3):
            detections = _detections(k, k * 100_000_000, rng)
            estimate = estimate_frame(detections, camera, site)
            log.frame(detections, estimate, _solved(estimate))
            stamps.append(BASE_NS + detections.stamp_ns)
        log.end(features=features)
    scenes = [(m.log_time, d) for _, c, m, d in _decoded(buffer.getvalue()) if c.topic == "/map/markers"]
    assert [t for t, _ in scenes] == [stamps[0], stamps[-1]]  # the survey at the start, the estimate at the end
    survey, final = (d for _, d in scenes)
    assert [e.id for e in final.entities] == [e.id for e in survey.entities]  # replaced by id, none left behind
    assert all(e.timestamp.ToNanoseconds() == stamps[-1] for e in final.entities)
    by_id = {e.id: e for e in final.entities}
    for state in features:
        entity = by_id[f"marker/{state.marker_id}"]
        metadata = {m.key: m.value for m in entity.metadata}
        assert metadata["source"] == "estimate"
        cube = entity.cubes[0]
        assert [cube.pose.position.x, cube.pose.position.y, cube.pose.position.z] == state.site_t_marker.tolist()
        assert 2 * np.arctan2(cube.pose.orientation.z, cube.pose.orientation.w) == pytest.approx(state.yaw_rad)
        # The axes are the square roots of the eigenvalues of the xy block, at true scale (1 and 2 sigma) ...
        eigenvalues, eigenvectors = np.linalg.eigh(state.cov_site_t_marker[:2, :2])
        minor, major = np.sqrt(eigenvalues)
        assert float(metadata["sigma_major_m"]) == pytest.approx(major, rel=1e-12)
        assert float(metadata["sigma_minor_m"]) == pytest.approx(minor, rel=1e-12)
        assert entity.texts[0].text == f"{state.marker_id} ±{major * 100:.2f}/{minor * 100:.2f} cm"
        loops = [line for line in entity.lines if line.type == line.LINE_LOOP]
        assert len(loops) == 2
        for n_sigma, line in zip((1.0, 2.0), loops):
            points = _site_points(line)
            offset = points - state.site_t_marker[:2]
            radius = np.linalg.norm(offset, axis=1)
            assert radius.max() == pytest.approx(n_sigma * major, rel=1e-9)
            assert radius.min() == pytest.approx(n_sigma * minor, rel=1e-9)
            # ... and every point lies on the n-sigma contour of the covariance itself.
            mahalanobis = np.einsum("ni,ij,nj->n", offset, np.linalg.inv(state.cov_site_t_marker[:2, :2]), offset)
            assert np.allclose(mahalanobis, n_sigma**2, rtol=1e-9)
            assert line.pose.position.z == pytest.approx(state.site_t_marker[2] + 0.01)
        if major > minor * 1.01:  # the major axis points along the largest eigenvector
            direction = np.radians(float(metadata["major_axis_deg"]))
            assert abs(np.dot([np.cos(direction), np.sin(direction)], eigenvectors[:, 1])) == pytest.approx(1.0)
        # The survey it started from, as a small square where it differs.
        assert [c.pose.position.x for c in entity.cubes[1:]] == [FEATURES[state.marker_id][0]]
        assert json.loads(metadata["survey_site_t_marker"]) == FEATURES[state.marker_id]
        assert json.loads(metadata["std_m"]) == pytest.approx(state.std_m.tolist())
    for marker_id in (3, 4):  # not estimated: still where the survey puts it, with its 1-sigma circle
        entity = by_id[f"marker/{marker_id}"]
        assert {m.key: m.value for m in entity.metadata}["source"] == "survey"
        assert [entity.cubes[0].pose.position.x, entity.cubes[0].pose.position.y] == FEATURES[marker_id][:2]
        radius = np.linalg.norm(_site_points(entity.lines[0]) - FEATURES[marker_id][:2], axis=1)
        assert np.allclose(radius, 0.02)


def test_without_feature_estimates_the_map_is_published_once():
    camera, site = _camera(), _site()
    buffer = io.BytesIO()
    rng = np.random.default_rng(3)
    with TrackLog(buffer, camera, site, "pnp", FPS, LogSettings(image_rate_hz=0)) as log:
        detections = _detections(0, 0, rng)
        estimate = estimate_frame(detections, camera, site)
        log.frame(detections, estimate, _solved(estimate))
        log.end(features=())
    assert len([d for _, c, _, d in _decoded(buffer.getvalue()) if c.topic == "/map/markers"]) == 1


def test_the_ellipse_of_a_covariance_is_its_eigen_decomposition():
    from skygraph.logs.base import horizontal_ellipse

    rotation = np.array([[np.cos(2.5), -np.sin(2.5)], [np.sin(2.5), np.cos(2.5)]])
    cov = rotation @ np.diag([0.03**2, 0.01**2]) @ rotation.T
    ellipse = horizontal_ellipse(cov)
    assert (ellipse.major_m, ellipse.minor_m) == pytest.approx((0.03, 0.01), rel=1e-12)
    assert ellipse.angle_rad == pytest.approx(2.5 - np.pi)  # an axis, not a direction: in (-90, 90] degrees
    assert horizontal_ellipse(np.diag([1e-4, 4e-4])).angle_rad == pytest.approx(np.pi / 2)
    assert horizontal_ellipse([[1.0, 2.0], [2.0, 1.0]]) is None  # not a covariance (eigenvalue -1)
    assert horizontal_ellipse(np.full((2, 2), np.nan)) is None
