"""What every skygraph run.mcap shares: the writer's lifecycle and the pieces the
track log (skygraph.logs.track) and the park log (skygraph.logs.park) build from.

`RunLog` owns the MCAP writer (zstd chunks, every index, statistics and
summary offsets: Rerun reads no file without them), one channel per topic and
one schema per message type, the frame clock, the run's metadata record and
attachments, `/log`, the closing END_METADATA record and the summary. A
subclass adds its topics through two hooks, `_write_static` (at the first
frame) and `_write_end` (the last frame's time, before the closing /log line),
and calls `begin_frame` once per frame.

Time: every message derived from frame k has `base_time_ns + stamp_ns` of
frame k as log time, publish time and in-message timestamp; the wall clock
never enters the file (attachments have create_time 0, the spec's "unknown").
Messages are written in log-time order: `begin_frame` refuses a frame earlier
than the one before.

Pixels: CameraCalibration.K is OpenCV's K scaled to the logged image (ROS
CameraInfo, like OpenCV, puts integer coordinates at pixel centres), while
Foxglove's image annotations put the origin at the top-left corner of the
top-left pixel, so annotation points are OpenCV pixels + 0.5 (then scaled):
`to_log_pixels`.

The images reach the log as JPEGs that `ImageSpool` encoded while the video was
read, so a long 4K flight needs no memory for its pictures.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from pathlib import Path
from typing import IO, Any, Mapping

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from skygraph.frontend.types import CameraModel

SITE_FRAME = "site"
CAMERA_FRAME = "camera"
TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_ANNOTATIONS = "/camera/annotations"
TOPIC_DIAGNOSTICS = "/diagnostics/frame"
TOPIC_LOG = "/log"
END_METADATA = "skygraph.end"
"""Metadata record written at the end: frames logged, whether the run was cut short and why
(`reason`: the note its partial CSVs start with)."""
IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)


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
        # MCAP log times are uint64 ns: below 2**63 (2262-04-11) base time plus any run's
        # length fits, in int64 ns tools (numpy, pandas) too.
        if self.base_time_ns >= 2**63:
            raise ValueError(f"base time: expected a time before 2262-04-11T23:47:16Z ({2**63 - 1} ns since the "
                             f"Unix epoch; MCAP log times are 64-bit ns), got {self.base_time_ns}")
        if self.trajectory_max_poses < 2:
            raise ValueError(f"trajectory poses: expected at least 2, got {self.trajectory_max_poses}")


# ---------------------------------------------------------------------------
# the run log


class RunLog:
    """One run written to MCAP. A subclass calls `begin_frame` at each frame and writes
    its messages with `write_proto`, `write_json` and `write_image`; `end` closes the
    run once and leaving the `with` block (normally, on an exception or on Ctrl-C) ends
    the run if it was not and finishes the file, so the summary and the chunk indexes
    are always written."""

    log_name = "skygraph"
    """The `name` of this log's foxglove.Log lines."""

    def __init__(self, output: str | Path | IO[bytes], camera: CameraModel, method: str, frame_rate_hz: float,
                 settings: LogSettings, metadata_name: str, metadata: Mapping[str, str],
                 run_config: Mapping[str, Any] | None = None, attachments: Mapping[str, bytes] | None = None):
        """`metadata`: this kind of log's own entries of the `metadata_name` record (strings);
        `run_config`: JSON-serialisable settings of the run (options, sources), added to it;
        `attachments`: file name -> contents (camera.yaml, site.yaml, vehicle.yaml)."""
        self._owned: IO[bytes] | None = None
        if isinstance(output, (str, Path)):
            Path(output).parent.mkdir(parents=True, exist_ok=True)
            self._owned = output = open(output, "wb")
        self.camera, self.method, self.settings = camera, method, settings
        self.image_size = logged_image_size(camera, settings)
        """(width, height) of the logged images, px."""
        self._calibration = calibration_template(camera, *self.image_size)
        self._channels = Channels(McapWriter(output, compression=CompressionType.ZSTD, index_types=IndexType.ALL,
                                             use_chunking=True, use_statistics=True, use_summary_offsets=True))
        self._channels.writer.start(profile="", library=f"skygraph/{version('skygraph')} mcap/{version('mcap')}")
        self.frames = 0
        """Frames begun so far."""
        self.last_ns: int | None = None
        """Log time of the last frame begun, ns."""
        self._ended = self._finished = False

        config = dict(run_config or {})
        self._channels.writer.add_metadata(metadata_name, {
            "method": method,
            "base_time_ns": str(settings.base_time_ns),
            "frame_rate_hz": repr(float(frame_rate_hz)),
            **metadata,
            "log_settings": json.dumps(dataclasses.asdict(settings)),
            **{key: value if isinstance(value, str) else json.dumps(value, default=json_default, allow_nan=False)
               for key, value in config.items()},
            "versions": json.dumps(versions()),
        })
        for name, data in (attachments or {}).items():
            media = "application/yaml" if name.endswith((".yaml", ".yml")) else "application/octet-stream"
            self._channels.writer.add_attachment(0, settings.base_time_ns, name, media, bytes(data))

    # -- for the subclasses ----------------------------------------------------

    def begin_frame(self, frame: int, stamp_ns: int) -> int:
        """The log time of a frame (stamp_ns from the first video frame), which must not
        precede the last one; the first frame writes the static topics first."""
        t_ns = self.settings.base_time_ns + int(stamp_ns)
        if self.last_ns is not None and t_ns < self.last_ns:
            raise ValueError(f"frame {frame}: stamp {stamp_ns} ns is before the previous frame's")
        if self.frames == 0:
            self._write_static(t_ns)
        self.last_ns = t_ns
        self.frames += 1
        return t_ns

    def write_proto(self, topic: str, message, t_ns: int) -> None:
        self._channels.write_proto(topic, message, t_ns)

    def write_json(self, topic: str, schema_name: str, json_schema: dict, data: dict, t_ns: int) -> None:
        self._channels.write_json(topic, schema_name, json_schema, data, t_ns)

    @property
    def image_scale(self) -> tuple[float, float]:
        """Logged-image pixels per video pixel, (x, y)."""
        return self.image_size[0] / self.camera.width_px, self.image_size[1] / self.camera.height_px

    def write_image(self, t_ns: int, jpeg: bytes, annotations: ImageAnnotations) -> None:
        """The JPEG, the calibration scaled to it and its annotations, all at t_ns."""
        picture = CompressedImage(frame_id=CAMERA_FRAME, data=bytes(jpeg), format="jpeg")
        stamp(picture.timestamp, t_ns)
        self.write_proto(TOPIC_IMAGE, picture, t_ns)
        calibration = CameraCalibration()
        calibration.CopyFrom(self._calibration)
        stamp(calibration.timestamp, t_ns)
        self.write_proto(TOPIC_CALIBRATION, calibration, t_ns)
        self.write_proto(TOPIC_ANNOTATIONS, annotations, t_ns)

    def _write_static(self, t_ns: int) -> None:
        """What is shown from the first frame on (frame trees, maps, the opening /log line)."""

    def _write_end(self, t_ns: int) -> None:
        """What closes a run with frames (trajectories, the final map), at the last frame's time."""

    # -- the pipeline's calls ----------------------------------------------------

    def end(self, partial: bool = False, reason: str = "") -> None:
        """The end of the run: `_write_end` (stamped with the last frame's time), a closing
        /log line and the END_METADATA record. Later calls do nothing."""
        if self._ended:
            return
        self._ended = True
        t_ns = self.last_ns if self.last_ns is not None else self.settings.base_time_ns
        if self.frames:
            self._write_end(t_ns)
        if partial:
            because = f": {reason}" if reason else ""
            self.log(t_ns, Log.WARNING, f"run cut short after {self.frames} frames{because}")
        else:
            self.log(t_ns, Log.INFO, f"run finished: {self.frames} frames")
        self._channels.writer.add_metadata(END_METADATA, {"frames": str(self.frames),
                                                          "partial": json.dumps(bool(partial)),
                                                          **({"reason": reason} if partial else {})})

    def warn(self, text: str) -> None:
        """A /log warning at the time of the last frame logged (the start, before any)."""
        self.log(self.last_ns if self.last_ns is not None else self.settings.base_time_ns, Log.WARNING, text)

    def log(self, t_ns: int, level: int, text: str) -> None:
        """A /log line (foxglove.Log level) at t_ns, which must not precede the last frame."""
        message = Log(level=level, message=text, name=self.log_name, file="", line=0)
        stamp(message.timestamp, t_ns)
        self.write_proto(TOPIC_LOG, message, t_ns)

    def flush(self) -> None:
        """Close the chunk in progress and hand everything written so far to the OS, so a
        reader of the file (or what a killed process leaves) has it. Each call ends a
        chunk: call it seconds apart, not per message, or compression suffers."""
        self._channels.writer.flush()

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

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        from skygraph.rundir import held_interrupts

        # A Ctrl-C while the end and the summary are written would leave a file without them.
        with held_interrupts():
            try:
                if not self._ended:
                    why = "interrupted" if exc_type is not None and issubclass(exc_type, KeyboardInterrupt) else (
                        f"{exc_type.__name__}: {exc}" if exc_type is not None else "")
                    self.end(partial=True, reason=why)
            finally:
                self.finish()


class Channels:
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
        # Both times explicitly: the protobuf writer would otherwise take the wall clock.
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


def stamp(timestamp, t_ns: int) -> None:
    """Set a google.protobuf.Timestamp field to t_ns, present even when zero."""
    timestamp.FromNanoseconds(int(t_ns))
    timestamp.SetInParent()


def pose(position, quaternion_xyzw) -> Pose:
    message = Pose()
    message.position.x, message.position.y, message.position.z = (float(v) for v in position)
    q = message.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in quaternion_xyzw)
    return message


def transform(t_ns: int, parent: str, child: str, child_pose: Pose) -> FrameTransform:
    """parent_T_child as a FrameTransform, translation and rotation set even when zero."""
    message = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    stamp(message.timestamp, t_ns)
    message.translation.CopyFrom(Vector3(x=child_pose.position.x, y=child_pose.position.y, z=child_pose.position.z))
    message.rotation.CopyFrom(child_pose.orientation)
    message.translation.SetInParent()
    message.rotation.SetInParent()
    return message


def pose_in_frame(t_ns: int, site_pose: Pose) -> PoseInFrame:
    message = PoseInFrame(frame_id=SITE_FRAME)
    stamp(message.timestamp, t_ns)
    message.pose.CopyFrom(site_pose)
    return message


def color(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


@dataclasses.dataclass(frozen=True)
class HorizontalEllipse:
    """The 1-sigma ellipse of a horizontal (x, y) covariance: semi-axes and the major axis's direction."""

    major_m: float
    """1-sigma along the major axis (sqrt of the larger eigenvalue), metres."""
    minor_m: float
    """1-sigma along the minor axis (sqrt of the smaller eigenvalue), metres."""
    angle_rad: float
    """Direction of the major axis from the site's x axis, counter-clockwise, in (-pi/2, pi/2]."""

    def metadata(self, prefix: str = "") -> dict[str, str]:
        """The figures as SceneEntity metadata (repr: the exact floats)."""
        return {f"{prefix}sigma_major_m": repr(self.major_m), f"{prefix}sigma_minor_m": repr(self.minor_m),
                f"{prefix}major_axis_deg": repr(math.degrees(self.angle_rad))}


def horizontal_ellipse(cov_xy) -> HorizontalEllipse | None:
    """The ellipse of a 2x2 covariance (m^2, the xy block of a 3x3 taken by the caller);
    None when it is not a finite symmetric positive semi-definite matrix."""
    cov = np.asarray(cov_xy, dtype=float)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
        return None
    cov = 0.5 * (cov + cov.T)
    values, vectors = np.linalg.eigh(cov)  # ascending
    if values[0] < -1e-12 * max(abs(values[1]), 1e-300):
        return None
    major = vectors[:, 1]
    angle = math.atan2(major[1], major[0])
    if angle <= -math.pi / 2:  # an axis has no sign: keep the half-turn in (-pi/2, pi/2]
        angle += math.pi
    elif angle > math.pi / 2:
        angle -= math.pi
    return HorizontalEllipse(math.sqrt(max(values[1], 0.0)), math.sqrt(max(values[0], 0.0)), angle)


def add_ellipse_loop(entity, centre, ellipse: HorizontalEllipse, n_sigma: float, rgba, points: int = 48) -> None:
    """A horizontal n-sigma ellipse at true scale as a LINE_LOOP of `entity`: the primitive's
    pose puts its origin at `centre` (site frame, m) with the major axis along its x, so the
    points are (n a cos t, n b sin t, 0) and the axes read straight off them. A line of
    fixed pixel width shows even a millimetre ellipse when zoomed in (a flattened sphere
    that small would vanish)."""
    line = entity.lines.add(type=LinePrimitive.LINE_LOOP, thickness=2.0, scale_invariant=True)
    half = ellipse.angle_rad / 2
    line.pose.CopyFrom(pose(centre, (0.0, 0.0, math.sin(half), math.cos(half))))
    line.color.CopyFrom(color(*rgba))
    for angle in np.linspace(0.0, 2 * np.pi, points, endpoint=False):
        point = line.points.add()
        point.x = float(n_sigma * ellipse.major_m * math.cos(angle))
        point.y = float(n_sigma * ellipse.minor_m * math.sin(angle))
        point.z = 0.0


def to_log_pixels(points_px, scale: tuple[float, float]) -> np.ndarray:
    """OpenCV pixel coordinates of the video frame (N x 2) in Foxglove's pixels of the logged image."""
    return (np.asarray(points_px, dtype=float).reshape(-1, 2) + 0.5) * [scale[0], scale[1]]


def logged_image_size(camera: CameraModel, settings: LogSettings) -> tuple[int, int]:
    """(width, height) of the logged images: at most settings.image_width_px wide, never enlarged."""
    if camera.width_px <= settings.image_width_px:
        return camera.width_px, camera.height_px
    return settings.image_width_px, max(1, round(camera.height_px * settings.image_width_px / camera.width_px))


def calibration_template(camera: CameraModel, width: int, height: int) -> CameraCalibration:
    """K, P for the logged image size (pixel centres kept aligned, as cv2.resize keeps them)."""
    sx, sy = width / camera.width_px, height / camera.height_px
    K = np.array(camera.camera_matrix, dtype=float)
    K[0, :2] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    # Foxglove's name for OpenCV's fisheye (equidistant) model, D = k1 k2 k3 k4.
    model, D = (("kannala_brandt", np.asarray(camera.dist_coeffs, dtype=float)) if camera.is_fisheye
                else distortion_model(camera.dist_coeffs))
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(frame_id=CAMERA_FRAME, width=width, height=height, distortion_model=model,
                             D=D.tolist(), K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())


def distortion_model(dist_coeffs) -> tuple[str, np.ndarray]:
    """The viewers' name and coefficients for OpenCV's distortion: plumb_bob (k1 k2 p1 p2 k3)
    or rational_polynomial (+ k4 k5 k6). Distortion acts on normalised coordinates, so it
    does not change with the image size. OpenCV's thin-prism and tilt terms (beyond 8) have
    no viewer model and are left out (the track log says so in /log)."""
    dist = np.asarray(dist_coeffs, dtype=float).ravel()
    if dist.size > 5 and np.any(dist[5:8]):
        return "rational_polynomial", np.concatenate([dist, np.zeros(8)])[:8]
    return "plumb_bob", np.concatenate([dist, np.zeros(5)])[:5]


def finite_or_none(value) -> float | None:
    """A float for JSON, None for NaN, infinity or None (NaN is not JSON)."""
    return float(value) if value is not None and math.isfinite(value) else None


def json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def version(distribution: str) -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed(distribution)
    except PackageNotFoundError:
        return "unknown"


def versions() -> dict[str, str]:
    return {"skygraph": version("skygraph"), "opencv": cv2.__version__, "numpy": np.__version__,
            "mcap": version("mcap"), "mcap-protobuf-support": version("mcap-protobuf-support"),
            "foxglove-schemas-protobuf": version("foxglove-schemas-protobuf")}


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


def encode_log_image(image: np.ndarray, size: tuple[int, int], jpeg_quality: int) -> bytes | None:
    """The BGR frame downscaled to `size` (area averaging) as JPEG bytes; None if encoding fails."""
    width, height = size
    if (image.shape[1], image.shape[0]) != (width, height):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    return jpeg.tobytes() if ok else None


class ImageEncoder:
    """The log's pictures as the video is read: which frames get one (ImageSchedule) and
    their JPEGs, downscaled to the logged size."""

    def __init__(self, camera: CameraModel, settings: LogSettings, frame_rate_hz: float):
        self.size = logged_image_size(camera, settings)
        self._quality = settings.jpeg_quality
        self._schedule = ImageSchedule(settings.image_rate_hz, frame_rate_hz)
        self.failed = 0
        """Frames whose JPEG encoding failed (no image is logged for them)."""

    def encode_due(self, stamp_ns: int, image: np.ndarray) -> bytes | None:
        """The frame's JPEG if the schedule wants one (None otherwise, or when encoding
        fails). Call once per frame, in video order."""
        if not self._schedule.due(stamp_ns):
            return None
        jpeg = encode_log_image(image, self.size, self._quality)
        self.failed += jpeg is None
        return jpeg


class PendingImages(ImageEncoder):
    """The pictures of a log written as the video is read (pass 1's journal): `offer`
    encodes a due frame's JPEG and keeps it until `take` hands it to the log with that
    frame, noting the log time it went in at, so that `logged_images` can read them back
    from the finished file. Only that index (frame -> log time) stays in memory."""

    def __init__(self, camera: CameraModel, settings: LogSettings, frame_rate_hz: float):
        super().__init__(camera, settings, frame_rate_hz)
        self._base_ns = settings.base_time_ns
        self._pending: tuple[int, bytes] | None = None
        self._times_ns: dict[int, int] = {}

    def offer(self, frame: int, stamp_ns: int, image: np.ndarray) -> bool:
        """Encode the frame's picture if the log's schedule wants one; True when it did."""
        jpeg = self.encode_due(stamp_ns, image)
        self._pending = None if jpeg is None else (frame, jpeg)
        return jpeg is not None

    def take(self, frame: int, stamp_ns: int) -> bytes | None:
        """The JPEG `offer` kept for this frame (None if none), now being logged."""
        pending, self._pending = self._pending, None
        if pending is None or pending[0] != frame:
            return None
        self._times_ns[frame] = self._base_ns + int(stamp_ns)
        return pending[1]

    def logged_images(self, path: str | Path) -> "LoggedImages":
        """The pictures taken so far, read back from the finished log at `path`."""
        return LoggedImages(path, self._times_ns)

    def __len__(self) -> int:
        return len(self._times_ns)


class ImageSpool:
    """The JPEGs run.mcap will hold, encoded while the video is read and kept in an
    anonymous temporary file until the log is written after the solve. Only an
    index (frame -> offset, length) stays in memory: an hour of video at 5 images
    a second is 18,000 JPEGs, gigabytes that must not sit in RAM.
    The file lives in `directory` (the output directory: /tmp may be a RAM disk) and
    has no name, so it disappears with the process, however that ends."""

    def __init__(self, camera: CameraModel, settings: LogSettings, frame_rate_hz: float,
                 directory: str | Path | None = None):
        self._encoder = ImageEncoder(camera, settings, frame_rate_hz)
        self.size = self._encoder.size
        self._directory = None if directory is None else str(directory)
        self._file: IO[bytes] | None = None
        self._index: dict[int, tuple[int, int]] = {}
        self.bytes = 0
        """Total size of the JPEGs kept."""

    @property
    def failed(self) -> int:
        """Frames whose JPEG encoding failed (no image is logged for them)."""
        return self._encoder.failed

    def offer(self, frame: int, stamp_ns: int, image: np.ndarray) -> bool:
        """Keep the frame's image if the schedule wants one; True when kept. Frames
        must come in video order."""
        jpeg = self._encoder.encode_due(stamp_ns, image)
        if jpeg is None:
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


class LoggedImages:
    """The JPEGs of a finished run.mcap's image topic, read back in video order: the
    ImageStore's `jpeg` side for a log written from another (pass 1's log, whose
    pictures the final log shows again). `frame_times_ns`: frame -> the log time its
    image was written at. `jpeg` must be asked in increasing frame order."""

    def __init__(self, path: str | Path, frame_times_ns: Mapping[int, int]):
        from mcap.reader import make_reader

        self._times = dict(frame_times_ns)
        self._stream = open(path, "rb")
        self._messages = make_reader(self._stream).iter_messages(topics=[TOPIC_IMAGE])
        self._ahead = None

    def offer(self, frame: int, stamp_ns: int, image: np.ndarray) -> bool:
        return False  # its pictures are the ones already logged

    def jpeg(self, frame: int) -> bytes | None:
        t_ns = self._times.get(frame)
        if t_ns is None:
            return None
        while True:
            message = self._ahead if self._ahead is not None else next(self._messages, (None, None, None))[2]
            self._ahead = None
            if message is None or message.log_time > t_ns:
                self._ahead = message
                return None
            if message.log_time == t_ns:
                return CompressedImage.FromString(message.data).data

    def __len__(self) -> int:
        return len(self._times)

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> "LoggedImages":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------
# the --log-* options' values (skygraph track, skygraph park, batch's flight.yaml)


def log_settings_from_options(image_rate_hz: float, image_width_px: int, base_time_ns: int = 0) -> LogSettings:
    """LogSettings from the values of --log-image-rate, --log-image-width and
    --log-start-time (as ns); InputError naming the option that is out of range."""
    from skygraph.errors import InputError

    try:
        return LogSettings(image_rate_hz=image_rate_hz, image_width_px=image_width_px, base_time_ns=base_time_ns)
    except ValueError as exc:
        option = ("--log-image-rate" if "rate" in str(exc) else
                  "--log-start-time" if "base time" in str(exc) else "--log-image-width")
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
