"""DIR/run.mcap: a tracking run as an MCAP log that Foxglove, Lichtblick and Rerun replay.

One frame tree, rooted at `site` (the site's ENU frame, metres):

| topic                                   | schema                     | frame_id | when                        |
|-----------------------------------------|----------------------------|----------|-----------------------------|
| /tf_static                              | foxglove.FrameTransforms   | site     | at the first frame          |
| /tf                                     | foxglove.FrameTransforms   | site     | frames with an estimate     |
| /camera/image/compressed                | foxglove.CompressedImage   | camera   | LogSettings.image_rate_hz   |
| /camera/calibration                     | foxglove.CameraCalibration | camera   | with every image            |
| /camera/annotations                     | foxglove.ImageAnnotations  |          | with every image            |
| /camera/pose, /equipment/<name>/pose    | foxglove.PoseInFrame       | site     | frames with that estimate   |
| /equipment/<name>/trajectory/<method>   | foxglove.PosesInFrame      | site     | once, at the last frame     |
| /map/markers                            | foxglove.SceneUpdate       | site     | at the first frame          |
| /diagnostics/frame                      | JSON (JSON Schema)         |          | every frame                 |
| /log                                    | foxglove.Log               |          | status changes, start, end  |

The log is written after the solve (skygraph.solve): poses, /tf and the
trajectories are the method's estimates (`skygraph.solve.SolvedFrame`), the
per-frame PnP's status and reason go into /diagnostics/frame beside them, and
the images are JPEGs encoded in pass 1 and kept on disk until then
(`ImageSpool`), so a long 4K flight needs no memory for its pictures.

/tf_static places `marker/<id>` (feature markers) in `site`; /tf places
`camera` and `equipment/<name>`. The `camera` frame has OpenCV's optical axes
(x right, y down, z along the optical axis), which is also Foxglove's camera
convention. Equipment frames carry the marker centre with the identity
rotation (the contract's target files hold positions only; the smoother's
marker yaw is not logged yet).

Time: every message derived from frame k has `base_time_ns + stamp_ns` of
frame k as log time, publish time and in-message timestamp; the wall clock
never enters the file. Messages are written in log-time order.

Pixels: CameraCalibration.K is OpenCV's K scaled to the logged image (ROS
CameraInfo, like OpenCV, puts integer coordinates at pixel centres), while
Foxglove's image annotations put the origin at the top-left corner of the
top-left pixel, so annotation points are OpenCV pixels + 0.5 (then scaled).

`/diagnostics/frame` also holds what the viewer schemas have no field for
(frame index, per-axis 1-sigma, status and reason per estimate), so that
`skygraph replay --export` can write the CSV outputs again exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import time
from pathlib import Path
from typing import IO, Any, Mapping

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from frontend.pnp import FrameEstimate
from frontend.types import CameraModel, FrameDetections, Site
from skygraph.outputs import quaternion_xyzw
from skygraph.solve import SolvedFrame, absence_reason

SITE_FRAME = "site"
CAMERA_FRAME = "camera"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_TF = "/tf"
TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_ANNOTATIONS = "/camera/annotations"
TOPIC_CAMERA_POSE = "/camera/pose"
TOPIC_MAP = "/map/markers"
TOPIC_DIAGNOSTICS = "/diagnostics/frame"
TOPIC_LOG = "/log"
RUN_METADATA = "skygraph.run"
"""Metadata record written at the start: method, options, sources, versions, targets."""
END_METADATA = "skygraph.end"
"""Metadata record written at the end: frames logged, whether the run was cut short."""
DIAGNOSTICS_SCHEMA = "skygraph.FrameDiagnostics"


def marker_frame(marker_id: int) -> str:
    return f"marker/{marker_id}"


def equipment_frame(name: str) -> str:
    return f"equipment/{name}"


def equipment_pose_topic(name: str) -> str:
    return f"/equipment/{name}/pose"


def trajectory_topic(name: str, method: str) -> str:
    return f"/equipment/{name}/trajectory/{method}"


@dataclasses.dataclass(frozen=True)
class LogSettings:
    """What goes into run.mcap besides the estimates."""

    image_rate_hz: float = 5.0
    """Images (each with its calibration and annotations) per second of video; 0 logs none."""
    image_width_px: int = 1280
    """Logged images are downscaled to at most this width, never enlarged."""
    jpeg_quality: int = 80
    """cv2.IMWRITE_JPEG_QUALITY, 1-100."""
    base_time_ns: int = 0
    """Log time of stamp 0 (the first video frame), ns since the Unix epoch; 0 keeps times
    from the first frame, which viewers show as seconds from 1970-01-01."""
    trajectory_max_poses: int = 2000
    """End-of-run trajectories are decimated evenly to at most this many poses."""

    def __post_init__(self):
        if not (self.image_rate_hz >= 0 and math.isfinite(self.image_rate_hz)):
            raise ValueError(f"image rate: expected >= 0 Hz, got {self.image_rate_hz}")
        if self.image_width_px < 16:
            raise ValueError(f"image width: expected at least 16 px, got {self.image_width_px}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"JPEG quality: expected 1-100, got {self.jpeg_quality}")
        if self.base_time_ns < 0:
            raise ValueError(f"base time: expected >= 0 ns, got {self.base_time_ns}")
        if self.trajectory_max_poses < 2:
            raise ValueError(f"trajectory poses: expected at least 2, got {self.trajectory_max_poses}")


# ---------------------------------------------------------------------------
# the logged images, from pass 1 to the log


class ImageSchedule:
    """Which frames get a logged image: `rate_hz` per second of video, on a fixed
    schedule (not from each frame's own time, which would drift late), anew after a gap."""

    def __init__(self, rate_hz: float, frame_rate_hz: float):
        self._period_ns = 1e9 / rate_hz if rate_hz > 0 else math.inf
        self._frame_period_ns = 1e9 / frame_rate_hz if frame_rate_hz > 0 else 0.0
        self._next_ns: float | None = None

    def due(self, stamp_ns: int) -> bool:
        """Whether the frame at stamp_ns gets an image; call once per frame, in order."""
        if not math.isfinite(self._period_ns):
            return False
        # A slack of half a frame keeps a 5 Hz schedule on a 10 fps video at every
        # second frame, even when the container's stamps jitter by a few microseconds.
        if self._next_ns is not None and stamp_ns < self._next_ns - 0.5 * self._frame_period_ns:
            return False
        due = stamp_ns if self._next_ns is None else self._next_ns
        self._next_ns = due + self._period_ns if due + self._period_ns > stamp_ns else stamp_ns + self._period_ns
        return True


def logged_image_size(camera: CameraModel, settings: LogSettings) -> tuple[int, int]:
    """(width, height) of the logged images: at most settings.image_width_px wide, never enlarged."""
    return _logged_size(camera.width_px, camera.height_px, settings.image_width_px)


def encode_log_image(image: np.ndarray, size: tuple[int, int], jpeg_quality: int) -> bytes | None:
    """The BGR frame downscaled to `size` (area averaging) as JPEG bytes; None if encoding fails."""
    width, height = size
    if (image.shape[1], image.shape[0]) != (width, height):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    return jpeg.tobytes() if ok else None


class ImageSpool:
    """The JPEGs run.mcap will hold, encoded while the video is read and kept in an
    anonymous temporary file until the log is written after the solve. Only an
    index (frame -> offset, length) stays in memory: an hour of video at 5 images
    a second is 18,000 JPEGs, gigabytes that must not sit in RAM.
    The file lives in `directory` (the output directory: /tmp may be a RAM disk) and
    has no name, so it disappears with the process, however that ends."""

    def __init__(self, camera: CameraModel, settings: LogSettings, frame_rate_hz: float,
                 directory: str | Path | None = None):
        self.size = logged_image_size(camera, settings)
        self._quality = settings.jpeg_quality
        self._schedule = ImageSchedule(settings.image_rate_hz, frame_rate_hz)
        self._directory = None if directory is None else str(directory)
        self._file: IO[bytes] | None = None
        self._index: dict[int, tuple[int, int]] = {}
        self.failed = 0
        """Frames whose JPEG encoding failed (no image is logged for them)."""
        self.bytes = 0
        """Total size of the JPEGs kept."""

    def offer(self, frame: int, stamp_ns: int, image: np.ndarray) -> bool:
        """Keep the frame's image if the schedule wants one; True when kept. Frames
        must come in video order."""
        if not self._schedule.due(stamp_ns):
            return False
        jpeg = encode_log_image(image, self.size, self._quality)
        if jpeg is None:
            self.failed += 1
            return False
        if self._file is None:
            self._file = tempfile.TemporaryFile(dir=self._directory, prefix=".skygraph-images-")
        offset = self._file.seek(0, 2)
        self._file.write(jpeg)
        self._index[frame] = (offset, len(jpeg))
        self.bytes += len(jpeg)
        return True

    def jpeg(self, frame: int) -> bytes | None:
        """The kept JPEG of `frame`, or None."""
        where = self._index.get(frame)
        if where is None or self._file is None:
            return None
        self._file.seek(where[0])
        return self._file.read(where[1])

    def __len__(self) -> int:
        return len(self._index)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._index.clear()

    def __enter__(self) -> "ImageSpool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------
# the run log


class RunLog:
    """Writes one tracking run to MCAP. The pipeline calls `frame` once per video
    frame (after the solve, in video order) and `end` once; leaving the `with` block (normally, on an exception or on
    Ctrl-C) ends the run if it was not and finishes the file, so the summary and the
    chunk indexes are always written."""

    def __init__(
        self,
        output: str | Path | IO[bytes],
        camera: CameraModel,
        site: Site,
        method: str,
        frame_rate_hz: float,
        settings: LogSettings = LogSettings(),
        run_config: Mapping[str, Any] | None = None,
        attachments: Mapping[str, bytes] | None = None,
    ):
        """`run_config`: JSON-serialisable settings of the run (options, sources), kept in the
        RUN_METADATA record; `attachments`: file name -> contents (camera.yaml, site.yaml)."""
        self._owned: IO[bytes] | None = None
        if isinstance(output, (str, Path)):
            Path(output).parent.mkdir(parents=True, exist_ok=True)
            self._owned = output = open(output, "wb")
        self.camera, self.site, self.method, self.settings = camera, site, method, settings
        self._channels = _Channels(McapWriter(output, compression=CompressionType.ZSTD, index_types=IndexType.ALL,
                                              use_chunking=True, use_statistics=True, use_summary_offsets=True))
        self._channels.writer.start(profile="", library=f"skygraph/{_version('skygraph')} mcap/{_version('mcap')}")
        self._image_size = logged_image_size(camera, settings)
        self._calibration = _calibration_template(camera, *self._image_size)
        self._feature_ids = {m.marker_id for m in site.feature_markers}
        self._target_ids = {t.marker_id: t.name for t in site.targets}
        self._target_names = tuple(t.name for t in site.targets)
        self._trajectories: dict[str, list[np.ndarray]] = {t.name: [] for t in site.targets}
        self._status: dict[str, str | None] = {"camera": None, **{t.name: None for t in site.targets}}
        self._frames = 0
        self._last_ns: int | None = None
        self._ended = self._finished = False

        config = dict(run_config or {})
        self._channels.writer.add_metadata(RUN_METADATA, {
            "method": method,
            "base_time_ns": str(settings.base_time_ns),
            "frame_rate_hz": repr(float(frame_rate_hz)),
            "targets": json.dumps([t.name for t in site.targets]),
            "feature_marker_ids": json.dumps(sorted(self._feature_ids)),
            "log_settings": json.dumps(dataclasses.asdict(settings)),
            **{key: value if isinstance(value, str) else json.dumps(value, default=_json_default, allow_nan=False)
               for key, value in config.items()},
            "versions": json.dumps(_versions()),
        })
        for name, data in (attachments or {}).items():
            media = "application/yaml" if name.endswith((".yaml", ".yml")) else "application/octet-stream"
            # create_time 0 means unknown (the spec's value): the wall clock stays out of the file.
            self._channels.writer.add_attachment(0, settings.base_time_ns, name, media, bytes(data))

    # -- the pipeline's calls -------------------------------------------------

    def frame(self, detections: FrameDetections, measured: FrameEstimate, solved: SolvedFrame,
              jpeg: bytes | None = None, timings_s: Mapping[str, float] | None = None) -> None:
        """Everything about one frame, stamped with its time. `measured`: the per-frame
        PnP estimate (its status and reasons go into the diagnostics); `solved`: the
        method's estimates, which the poses, /tf and trajectories show; `jpeg`: the
        frame as ImageSpool encoded it (None logs no picture); `timings_s`: stage
        durations in seconds. The 1-sigma the method states per axis goes into
        /diagnostics/frame (PoseInFrame has no covariance)."""
        started = time.perf_counter()
        if not detections.frame == measured.frame == solved.frame:
            raise ValueError(f"frame {detections.frame}: expected detections, PnP estimate and solution of one "
                             f"frame, got frames {detections.frame}, {measured.frame} and {solved.frame}")
        t_ns = self.settings.base_time_ns + int(detections.stamp_ns)
        if self._last_ns is not None and t_ns < self._last_ns:
            raise ValueError(f"frame {detections.frame}: stamp {detections.stamp_ns} ns is before the previous frame's")
        if self._frames == 0:
            self._write_static(t_ns)
        self._last_ns = t_ns
        self._frames += 1
        write = self._channels.write_proto

        transforms = []
        if solved.camera is not None:
            world_T_cam = solved.camera.world_T_cam
            pose = _pose(world_T_cam[:3, 3], quaternion_xyzw(world_T_cam[:3, :3]))
            transforms.append(_transform(t_ns, SITE_FRAME, CAMERA_FRAME, pose))
            write(TOPIC_CAMERA_POSE, _pose_in_frame(t_ns, pose), t_ns)
        for target, name in zip(solved.targets, self._target_names):
            if target is not None:
                pose = _pose(target.site_t_target, (0.0, 0.0, 0.0, 1.0))
                transforms.append(_transform(t_ns, SITE_FRAME, equipment_frame(name), pose))
                write(equipment_pose_topic(name), _pose_in_frame(t_ns, pose), t_ns)
                self._trajectories[name].append(np.array(target.site_t_target, dtype=float))
        if transforms:
            write(TOPIC_TF, FrameTransforms(transforms=transforms), t_ns)

        if jpeg is not None:
            self._write_image(t_ns, jpeg, detections)
        self._log_status_changes(t_ns, measured, solved)

        timings_ms = {name: round(seconds * 1e3, 3) for name, seconds in (timings_s or {}).items()}
        timings_ms["log"] = round((time.perf_counter() - started) * 1e3, 3)
        self._channels.write_json(TOPIC_DIAGNOSTICS, DIAGNOSTICS_SCHEMA, DIAGNOSTICS_JSON_SCHEMA,
                                  _diagnostics(t_ns, self.method, detections, measured, solved, self._feature_ids,
                                               self._target_ids, jpeg is not None, timings_ms), t_ns)

    def end(self, partial: bool = False, reason: str = "") -> None:
        """The end of the run: trajectories (stamped with the last frame's time), a closing
        /log line and the END_METADATA record. Later calls do nothing."""
        if self._ended:
            return
        self._ended = True
        t_ns = self._last_ns if self._last_ns is not None else self.settings.base_time_ns
        if self._frames:
            for name, positions in self._trajectories.items():
                kept = _decimate(positions, self.settings.trajectory_max_poses)
                poses = [_pose(p, (0.0, 0.0, 0.0, 1.0)) for p in kept]
                message = PosesInFrame(frame_id=SITE_FRAME, poses=poses)
                _stamp(message.timestamp, t_ns)
                self._channels.write_proto(trajectory_topic(name, self.method), message, t_ns)
        if partial:
            because = f": {reason}" if reason else ""
            self.log(t_ns, Log.WARNING, f"run cut short after {self._frames} frames{because}")
        else:
            self.log(t_ns, Log.INFO, f"run finished: {self._frames} frames")
        self._channels.writer.add_metadata(END_METADATA, {"frames": str(self._frames),
                                                          "partial": json.dumps(bool(partial))})

    def warn(self, text: str) -> None:
        """A /log warning at the time of the last frame logged (the start, before any)."""
        self.log(self._last_ns if self._last_ns is not None else self.settings.base_time_ns, Log.WARNING, text)

    def log(self, t_ns: int, level: int, text: str) -> None:
        """A /log line (foxglove.Log level) at t_ns, which must not precede the last frame."""
        message = Log(level=level, message=text, name="skygraph.track", file="", line=0)
        _stamp(message.timestamp, t_ns)
        self._channels.write_proto(TOPIC_LOG, message, t_ns)

    def finish(self) -> None:
        """Write the summary, indexes and footer and close the file (if this log opened it)."""
        if self._finished:
            return
        self._finished = True
        try:
            self._channels.writer.finish()
        finally:
            if self._owned is not None:
                self._owned.close()

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if not self._ended:
                why = "interrupted" if exc_type is not None and issubclass(exc_type, KeyboardInterrupt) else (
                    f"{exc_type.__name__}: {exc}" if exc_type is not None else "")
                self.end(partial=True, reason=why)
        finally:
            self.finish()

    # -- pieces -----------------------------------------------------------------

    def _write_static(self, t_ns: int) -> None:
        identity = (0.0, 0.0, 0.0, 1.0)
        markers = [_transform(t_ns, SITE_FRAME, marker_frame(m.marker_id), _pose(m.site_t_marker, identity))
                   for m in self.site.feature_markers]
        self._channels.write_proto(TOPIC_TF_STATIC, FrameTransforms(transforms=markers), t_ns)
        self._channels.write_proto(TOPIC_MAP, _map_scene(t_ns, self.site), t_ns)
        self.log(t_ns, Log.INFO, f"tracking with {self.method}: {len(self.site.feature_markers)} feature markers, "
                                 f"targets {', '.join(t.name for t in self.site.targets) or 'none'}")
        dist = np.asarray(self.camera.dist_coeffs)
        if dist.size > 8 and np.any(dist[8:]):
            self.log(t_ns, Log.WARNING, f"/camera/calibration leaves out {dist.size - 8} distortion terms beyond k6 "
                                        "(thin prism, tilt): viewers have no model for them")

    def _write_image(self, t_ns: int, jpeg: bytes, detections: FrameDetections) -> None:
        width, height = self._image_size
        picture = CompressedImage(frame_id=CAMERA_FRAME, data=bytes(jpeg), format="jpeg")
        _stamp(picture.timestamp, t_ns)
        self._channels.write_proto(TOPIC_IMAGE, picture, t_ns)
        calibration = CameraCalibration()
        calibration.CopyFrom(self._calibration)
        _stamp(calibration.timestamp, t_ns)
        self._channels.write_proto(TOPIC_CALIBRATION, calibration, t_ns)
        scale = (width / self.camera.width_px, height / self.camera.height_px)
        self._channels.write_proto(TOPIC_ANNOTATIONS,
                                   _annotations(t_ns, detections, scale, self._feature_ids, self._target_ids), t_ns)

    def _log_status_changes(self, t_ns: int, measured: FrameEstimate, solved: SolvedFrame) -> None:
        """One /log line when the method's estimate is lost or regained, not one per frame;
        the reason is the per-frame PnP's (the method had no measurement there)."""
        states = [("camera", solved.camera is not None, absence_reason(measured.camera.reason, "", self.method))]
        status = solved.target_status or ("",) * len(solved.targets)
        states += [(t.name, s is not None, absence_reason(t.reason, word, self.method))
                   for t, s, word in zip(measured.targets, solved.targets, status)]
        for name, ok, reason in states:
            status = "ok" if ok else reason
            previous = self._status[name]
            if status == previous:
                continue
            self._status[name] = status
            if ok and previous is not None:
                self.log(t_ns, Log.INFO, f"frame {solved.frame}: {name} estimate regained")
            elif not ok:
                self.log(t_ns, Log.WARNING, f"frame {solved.frame}: no {name} estimate: {reason}")


class _Channels:
    """Topic -> channel, one schema per message type; every write states its time."""

    def __init__(self, writer: McapWriter):
        self.writer = writer
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}

    def _channel(self, topic: str, schema_name: str, register, encoding: str) -> int:
        if topic in self._channels:
            channel_id, name = self._channels[topic]
            if name != schema_name:
                raise ValueError(f"topic {topic} has schema {name}, cannot write a {schema_name}")
            return channel_id
        if schema_name not in self._schemas:
            self._schemas[schema_name] = register()
        channel_id = self.writer.register_channel(topic=topic, message_encoding=encoding,
                                                  schema_id=self._schemas[schema_name])
        self._channels[topic] = (channel_id, schema_name)
        return channel_id

    def write_proto(self, topic: str, message, time_ns: int) -> None:
        name = type(message).DESCRIPTOR.full_name
        channel = self._channel(topic, name, lambda: register_schema(self.writer, type(message)),
                                MessageEncoding.Protobuf)
        self.writer.add_message(channel_id=channel, log_time=time_ns, publish_time=time_ns,
                                data=message.SerializeToString())

    def write_json(self, topic: str, schema_name: str, json_schema: dict, data: dict, time_ns: int) -> None:
        channel = self._channel(topic, schema_name, lambda: self.writer.register_schema(
            name=schema_name, encoding=SchemaEncoding.JSONSchema, data=json.dumps(json_schema).encode()),
            MessageEncoding.JSON)
        # allow_nan=False: NaN is not JSON, and the viewers' parsers reject it.
        self.writer.add_message(channel_id=channel, log_time=time_ns, publish_time=time_ns,
                                data=json.dumps(data, allow_nan=False, separators=(",", ":")).encode())


# ---------------------------------------------------------------------------
# message builders (every field the viewers read is set, zero or not)


def _stamp(timestamp, t_ns: int) -> None:
    timestamp.FromNanoseconds(int(t_ns))
    timestamp.SetInParent()


def _pose(position, quaternion_xyzw) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    q = pose.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in quaternion_xyzw)
    return pose


def _transform(t_ns: int, parent: str, child: str, pose: Pose) -> FrameTransform:
    transform = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    _stamp(transform.timestamp, t_ns)
    transform.translation.CopyFrom(_vector_of(pose.position))
    transform.rotation.CopyFrom(pose.orientation)
    transform.translation.SetInParent()
    transform.rotation.SetInParent()
    return transform


def _vector_of(point) -> Vector3:
    return Vector3(x=point.x, y=point.y, z=point.z)


def _pose_in_frame(t_ns: int, pose: Pose) -> PoseInFrame:
    message = PoseInFrame(frame_id=SITE_FRAME)
    _stamp(message.timestamp, t_ns)
    message.pose.CopyFrom(pose)
    return message


def _color(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


FEATURE_COLOR = (0.1, 0.8, 0.2)
TARGET_COLOR = (1.0, 0.55, 0.0)
OTHER_COLOR = (0.6, 0.6, 0.6)


def _map_scene(t_ns: int, site: Site) -> SceneUpdate:
    """Feature markers as flat squares with their ids, and a circle of radius 1 survey sigma."""
    update = SceneUpdate()
    identity = (0.0, 0.0, 0.0, 1.0)
    for marker in site.feature_markers:
        entity = update.entities.add(frame_id=SITE_FRAME, id=marker_frame(marker.marker_id), frame_locked=True)
        _stamp(entity.timestamp, t_ns)
        entity.lifetime.SetInParent()  # zero: shown until replaced
        centre = np.asarray(marker.site_t_marker, dtype=float)
        cube = entity.cubes.add()
        cube.pose.CopyFrom(_pose(centre, identity))
        cube.size.x = cube.size.y = site.marker_size_m
        cube.size.z = 0.01
        cube.color.CopyFrom(_color(*FEATURE_COLOR, 0.8))
        text = entity.texts.add(billboard=True, font_size=14.0, scale_invariant=True, text=str(marker.marker_id))
        text.pose.CopyFrom(_pose(centre + [0.0, 0.0, 0.3], identity))
        text.color.CopyFrom(_color(1.0, 1.0, 1.0))
        circle = entity.lines.add(type=LinePrimitive.LINE_LOOP, thickness=2.0, scale_invariant=True)
        circle.pose.CopyFrom(_pose((0.0, 0.0, 0.0), identity))
        circle.color.CopyFrom(_color(1.0, 1.0, 0.2, 0.9))
        for angle in np.linspace(0.0, 2 * np.pi, 48, endpoint=False):
            point = circle.points.add()
            point.x = float(centre[0] + marker.sigma_m * np.cos(angle))
            point.y = float(centre[1] + marker.sigma_m * np.sin(angle))
            point.z = float(centre[2] + 0.01)
        entity.metadata.add(key="sigma_m", value=repr(float(marker.sigma_m)))
    return update


def _logged_size(width: int, height: int, max_width: int) -> tuple[int, int]:
    if width <= max_width:
        return width, height
    return max_width, max(1, round(height * max_width / width))


def _calibration_template(camera: CameraModel, width: int, height: int) -> CameraCalibration:
    """K, P for the logged image size (pixel centres kept aligned, as cv2.resize keeps them)."""
    sx, sy = width / camera.width_px, height / camera.height_px
    K = np.array(camera.camera_matrix, dtype=float)
    K[0, :2] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    model, D = distortion_model(camera.dist_coeffs)
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(frame_id=CAMERA_FRAME, width=width, height=height, distortion_model=model,
                             D=D.tolist(), K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())


def distortion_model(dist_coeffs) -> tuple[str, np.ndarray]:
    """The viewers' name and coefficients for OpenCV's distortion: plumb_bob (k1 k2 p1 p2 k3)
    or rational_polynomial (+ k4 k5 k6). Distortion acts on normalised coordinates, so it
    does not change with the image size. OpenCV's thin-prism and tilt terms (beyond 8) have
    no viewer model and are left out (RunLog says so in /log)."""
    dist = np.asarray(dist_coeffs, dtype=float).ravel()
    if dist.size > 5 and np.any(dist[5:8]):
        return "rational_polynomial", np.concatenate([dist, np.zeros(8)])[:8]
    return "plumb_bob", np.concatenate([dist, np.zeros(5)])[:5]


def _role(marker_id: int, feature_ids, target_ids) -> str:
    """"feature", "target <name>" or "unknown"."""
    if marker_id in feature_ids:
        return "feature"
    return f"target {target_ids[marker_id]}" if marker_id in target_ids else "unknown"


def _label(marker_id: int, role: str) -> tuple[str, tuple[float, float, float]]:
    if role == "feature":
        return str(marker_id), FEATURE_COLOR
    if role.startswith("target "):
        return f"{marker_id} {role.removeprefix('target ')}", TARGET_COLOR
    return f"{marker_id}?", OTHER_COLOR


def _annotations(t_ns: int, detections: FrameDetections, scale: tuple[float, float], feature_ids,
                 target_ids) -> ImageAnnotations:
    """Marker outlines and ids in logged-image pixels (Foxglove's origin: the top-left pixel's corner)."""
    message = ImageAnnotations()
    _stamp(message.timestamp, t_ns)
    sx, sy = scale
    for marker in detections.markers:
        text, rgb = _label(marker.marker_id, _role(marker.marker_id, feature_ids, target_ids))
        corners = (np.asarray(marker.corners_px) + 0.5) * [sx, sy]
        outline = message.points.add(type=PointsAnnotation.LINE_LOOP, thickness=2.0)
        _stamp(outline.timestamp, t_ns)
        outline.outline_color.CopyFrom(_color(*rgb))
        outline.fill_color.CopyFrom(_color(*rgb, 0.15))
        for u, v in corners:
            point = outline.points.add()
            point.x, point.y = float(u), float(v)
        label = message.texts.add(text=text, font_size=14.0)
        _stamp(label.timestamp, t_ns)
        label.position.x, label.position.y = float(corners[:, 0].min()), float(max(corners[:, 1].min() - 4.0, 0.0))
        label.text_color.CopyFrom(_color(1.0, 1.0, 1.0))
        label.background_color.CopyFrom(_color(*rgb, 0.7))
    return message


def _std_list(std_m) -> list[float] | None:
    return None if std_m is None else [float(v) for v in std_m]


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _diagnostics(t_ns: int, method: str, detections: FrameDetections, measured: FrameEstimate, solved: SolvedFrame,
                 feature_ids, target_ids, image_logged: bool, timings_ms: dict[str, float]) -> dict:
    camera = measured.camera
    status = solved.target_status or ("",) * len(solved.targets)
    return {
        "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
        "frame": int(detections.frame),
        "stamp_ns": int(detections.stamp_ns),
        "method": method,
        "image_logged": image_logged,
        "detections": [
            {"id": m.marker_id, "role": _role(m.marker_id, feature_ids, target_ids),
             "corners_px": np.asarray(m.corners_px, dtype=float).tolist()}
            for m in detections.markers
        ],
        "rejected_ids": [int(i) for i in detections.rejected_ids],
        "camera": {
            "status": camera.status,
            "reason": camera.reason,
            "marker_ids": [int(i) for i in camera.marker_ids],
            "reprojection_rms_px": _finite(camera.reprojection_rms_px),
            "estimated": solved.camera is not None,
            "std_m": None if solved.camera is None else _std_list(solved.camera.std_site_t_cam_m),
        },
        "targets": {
            t.name: {
                "status": t.status,
                "reason": t.reason,
                "plane_z_m": _finite(t.plane_z_m),
                "estimated": s is not None,
                "solve_status": s.status if s is not None else word,
                "std_m": None if s is None else _std_list(s.std_m),
            }
            for t, s, word in zip(measured.targets, solved.targets, status)
        },
        "timings_ms": timings_ms,
    }


_NUMBER_OR_NULL = {"type": ["number", "null"]}
_STD = {"description": "1-sigma per site axis x, y, z, metres; null when the method states none",
        "oneOf": [{"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}, {"type": "null"}]}
DIAGNOSTICS_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": DIAGNOSTICS_SCHEMA,
    "description": "What one video frame gave: detections, the per-frame PnP's status and reason (the "
                   "measurement), whether the method estimated the camera and each target, its 1-sigma, timings.",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame": {"type": "integer", "description": "0-based index in the video"},
        "stamp_ns": {"type": "integer", "description": "frame time, ns from the first frame (log time - base_time_ns)"},
        "method": {"type": "string", "description": "the method whose estimates the poses show"},
        "image_logged": {"type": "boolean"},
        "detections": {"type": "array", "items": {"type": "object", "properties": {
            "id": {"type": "integer"}, "role": {"type": "string"},
            "corners_px": {"type": "array", "description": "4 [u, v], OpenCV order and pixels, full-size image",
                           "items": {"type": "array", "items": {"type": "number"}}}}}},
        "rejected_ids": {"type": "array", "items": {"type": "integer"}},
        "camera": {"type": "object", "properties": {
            "status": {"type": "string", "description": "per-frame PnP"}, "reason": {"type": "string"},
            "marker_ids": {"type": "array", "items": {"type": "integer"}},
            "reprojection_rms_px": _NUMBER_OR_NULL, "estimated": {"type": "boolean"}, "std_m": _STD}},
        "targets": {"type": "object", "additionalProperties": {"type": "object", "properties": {
            "status": {"type": "string", "description": "per-frame PnP"}, "reason": {"type": "string"},
            "plane_z_m": _NUMBER_OR_NULL, "estimated": {"type": "boolean"},
            "solve_status": {"type": "string", "description": "the method's word on the frame, e.g. the filter's "
                                                              "updated, predicted, rejected or lost"},
            "std_m": _STD}}},
        "timings_ms": {"type": "object", "additionalProperties": {"type": "number"}},
    },
    "required": ["timestamp", "frame", "stamp_ns", "camera", "targets"],
}


def _decimate(samples: list, max_count: int) -> list:
    """At most max_count samples, evenly spaced, the first and last kept."""
    if len(samples) <= max_count:
        return samples
    keep = np.unique(np.round(np.linspace(0, len(samples) - 1, max_count)).astype(int))
    return [samples[i] for i in keep]


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _version(distribution: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(distribution)
    except PackageNotFoundError:
        return "unknown"


def _versions() -> dict[str, str]:
    return {"skygraph": _version("skygraph"), "opencv": cv2.__version__, "numpy": np.__version__,
            "mcap": _version("mcap"), "mcap-protobuf-support": _version("mcap-protobuf-support"),
            "foxglove-schemas-protobuf": _version("foxglove-schemas-protobuf")}


# ---------------------------------------------------------------------------
# the command line's side (skygraph track)


def add_log_arguments(parser) -> None:
    """The --log-* options of `skygraph track` (argparse)."""
    defaults = LogSettings()
    group = parser.add_argument_group("run.mcap", "the MCAP log (Foxglove, Lichtblick, Rerun) written to DIR/run.mcap")
    group.add_argument("--log-image-rate", metavar="HZ", type=float, default=defaults.image_rate_hz,
                       help=f"JPEG frames per second of video in the log, with their calibration and marker "
                            f"annotations (default {defaults.image_rate_hz:g}; 0: none)")
    group.add_argument("--log-image-width", metavar="PX", type=int, default=defaults.image_width_px,
                       help=f"logged frames are downscaled to at most this width (default {defaults.image_width_px})")
    group.add_argument("--log-start-time", metavar="TIME",
                       help="absolute time of the first video frame, as ns since the Unix epoch or ISO 8601 with a "
                            "time zone (2024-05-01T10:00:00Z); default: log times count from the first frame")


def log_settings_from_args(args) -> LogSettings:
    from skygraph.errors import InputError

    base_ns = 0 if args.log_start_time is None else parse_start_time_ns(args.log_start_time)
    try:
        return LogSettings(image_rate_hz=args.log_image_rate, image_width_px=args.log_image_width,
                           base_time_ns=base_ns)
    except ValueError as exc:
        option = "--log-image-rate" if "rate" in str(exc) else "--log-image-width"
        raise InputError(option, str(exc)) from None


def parse_start_time_ns(text: str) -> int:
    """ns since the Unix epoch from an integer or an ISO 8601 time with a zone."""
    from datetime import datetime, timedelta, timezone

    from skygraph.errors import InputError

    text = text.strip()
    if text.isdigit():
        return int(text)
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        raise InputError("--log-start-time",
                         f"expected ns since the Unix epoch or an ISO 8601 time, got {text!r}") from None
    if when.tzinfo is None:
        raise InputError("--log-start-time", f"expected a time zone (Z or +hh:mm), got {text!r}")
    since = when - datetime(1970, 1, 1, tzinfo=timezone.utc)
    if since < timedelta(0):
        raise InputError("--log-start-time", f"expected a time after 1970, got {text!r}")
    return since // timedelta(microseconds=1) * 1000


def open_run_log(path: str | Path, camera: CameraModel, site: Site, method: str, frame_rate_hz: float,
                 settings: LogSettings, run_config: Mapping[str, Any], attachment_paths: Mapping[str, Path]) -> RunLog:
    """RunLog writing to `path`, with the named files attached as they are on disk."""
    attachments = {name: Path(p).read_bytes() for name, p in attachment_paths.items()}
    return RunLog(path, camera, site, method, frame_rate_hz, settings, run_config, attachments)
