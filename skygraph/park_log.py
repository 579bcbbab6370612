"""DIR/run.mcap of `skygraph park`: the car, the spot map and the annotated video, for Foxglove.

One frame tree, rooted at `site` (here the map frame of the contract: the
ground plane, origin at the vehicle origin in the first frame, x forward,
y left; metres):

| topic                      | schema                     | frame_id | when                              |
|----------------------------|----------------------------|----------|-----------------------------------|
| /tf                        | foxglove.FrameTransforms   | site     | frames with the car placed        |
| /vehicle/pose              | foxglove.PoseInFrame       | site     | frames with the car placed        |
| /vehicle/box               | foxglove.SceneUpdate       | vehicle  | at the first frame                |
| /map/parking_spots         | foxglove.SceneUpdate       | site     | with every image, and at the end  |
| /camera/image/compressed   | foxglove.CompressedImage   | camera   | LogSettings.image_rate_hz         |
| /camera/calibration        | foxglove.CameraCalibration | camera   | with every image                  |
| /camera/annotations        | foxglove.ImageAnnotations  |          | with every image                  |
| /diagnostics/frame         | JSON (JSON Schema)         |          | every frame                       |
| /log                       | foxglove.Log               |          | start, changes, end               |

/tf places `vehicle` (its origin on the ground, its heading) in `site`; the
car's box hangs off it. /map/parking_spots holds one entity per spot: a line
loop through its inner corners (0 entrance-left, 1 entrance-right, 2
back-right, 3 back-left; a strip through those mapped when a corner is
missing) and its id. The scale method builds the map as it goes, and the log
shows it so; the smoother's map is the whole flight's from the first frame.
Annotations on the image: each spot's corners (as seen in that frame) with the
spot id, the car's silhouettes (the mask of the spot detector), the vehicle
origin, the roof marker.

Built from skygraph.mcap_log's pieces (channels, message builders, image
spool, settings); times and pixel conventions are those of its docstring.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import IO, Any, Mapping

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from frontend.types import CameraModel, Vehicle
from skygraph.mcap_log import (
    CAMERA_FRAME, SITE_FRAME, LogSettings, _calibration_template, _Channels, _color, _json_default, _pose,
    _pose_in_frame, _stamp, _transform, _version, _versions, logged_image_size,
)
from skygraph.park import FrameRecord, ParkSolution

VEHICLE_FRAME = "vehicle"
TOPIC_TF = "/tf"
TOPIC_VEHICLE_POSE = "/vehicle/pose"
TOPIC_VEHICLE_BOX = "/vehicle/box"
TOPIC_SPOTS = "/map/parking_spots"
TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_ANNOTATIONS = "/camera/annotations"
TOPIC_DIAGNOSTICS = "/diagnostics/frame"
TOPIC_LOG = "/log"
RUN_METADATA = "skygraph.park"
END_METADATA = "skygraph.end"
DIAGNOSTICS_SCHEMA = "skygraph.ParkFrameDiagnostics"

SPOT_COLOR = (0.15, 0.85, 0.95)
CORNER_COLORS = ((1.0, 0.2, 0.2), (0.2, 1.0, 0.2), (0.3, 0.5, 1.0), (1.0, 0.3, 1.0))
"""Corner 0 red, 1 green, 2 blue, 3 magenta (the image annotations)."""
CAR_COLOR = (1.0, 0.55, 0.0)


def _yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class ParkLog:
    """Writes one parking run to MCAP: `frame` once per record (in video order), then
    `end`; leaving the `with` block finishes the file however the writing ends."""

    def __init__(self, output: str | Path | IO[bytes], camera: CameraModel, vehicle: Vehicle, method: str,
                 frame_rate_hz: float, settings: LogSettings = LogSettings(),
                 run_config: Mapping[str, Any] | None = None, attachments: Mapping[str, bytes] | None = None):
        self._owned: IO[bytes] | None = None
        if isinstance(output, (str, Path)):
            Path(output).parent.mkdir(parents=True, exist_ok=True)
            self._owned = output = open(output, "wb")
        self.camera, self.vehicle, self.method, self.settings = camera, vehicle, method, settings
        self._channels = _Channels(McapWriter(output, compression=CompressionType.ZSTD, index_types=IndexType.ALL,
                                              use_chunking=True, use_statistics=True, use_summary_offsets=True))
        self._channels.writer.start(profile="", library=f"skygraph/{_version('skygraph')} mcap/{_version('mcap')}")
        self._image_size = logged_image_size(camera, settings)
        self._calibration = _calibration_template(camera, *self._image_size)
        self._frames = 0
        self._last_ns: int | None = None
        self._placed: bool | None = None
        self._ended = self._finished = False
        config = dict(run_config or {})
        self._channels.writer.add_metadata(RUN_METADATA, {
            "method": method,
            "base_time_ns": str(settings.base_time_ns),
            "frame_rate_hz": repr(float(frame_rate_hz)),
            "vehicle": json.dumps(dataclasses.asdict(vehicle)),
            "log_settings": json.dumps(dataclasses.asdict(settings)),
            **{key: value if isinstance(value, str) else json.dumps(value, default=_json_default, allow_nan=False)
               for key, value in config.items()},
            "versions": json.dumps(_versions()),
        })
        for name, data in (attachments or {}).items():
            media = "application/yaml" if name.endswith((".yaml", ".yml")) else "application/octet-stream"
            self._channels.writer.add_attachment(0, settings.base_time_ns, name, media, bytes(data))

    # -- the pipeline's calls -------------------------------------------------

    def frame(self, record: FrameRecord, vehicle_xy_yaw: tuple[float, float, float] | None,
              map_rows=None, jpeg: bytes | None = None) -> None:
        """One frame: the car where the method put it (None: not placed), the map
        (`map_rows`: (spot id, corner, x, y, ...) rows; None leaves the last one
        shown) and, with `jpeg`, the annotated image."""
        started = time.perf_counter()
        t_ns = self.settings.base_time_ns + int(record.stamp_ns)
        if self._last_ns is not None and t_ns < self._last_ns:
            raise ValueError(f"frame {record.frame}: stamp {record.stamp_ns} ns is before the previous frame's")
        if self._frames == 0:
            self._write_static(t_ns)
        self._last_ns = t_ns
        self._frames += 1
        write = self._channels.write_proto
        if vehicle_xy_yaw is not None:
            x, y, yaw = vehicle_xy_yaw
            pose = _pose((x, y, 0.0), _yaw_quaternion(yaw))
            write(TOPIC_TF, FrameTransforms(transforms=[_transform(t_ns, SITE_FRAME, VEHICLE_FRAME, pose)]), t_ns)
            write(TOPIC_VEHICLE_POSE, _pose_in_frame(t_ns, pose), t_ns)
        placed = vehicle_xy_yaw is not None
        if placed != self._placed:
            if placed and self._placed is not None:
                self.log(t_ns, Log.INFO, f"frame {record.frame}: car placed again")
            elif not placed:
                why = "no roof marker" if record.scale is None else "no map match and no ground homography"
                self.log(t_ns, Log.WARNING, f"frame {record.frame}: car not placed ({why})")
            self._placed = placed
        if map_rows is not None:
            write(TOPIC_SPOTS, spot_scene(t_ns, map_rows), t_ns)
        if jpeg is not None:
            self._write_image(t_ns, jpeg, record)
        self._channels.write_json(TOPIC_DIAGNOSTICS, DIAGNOSTICS_SCHEMA, DIAGNOSTICS_JSON_SCHEMA,
                                  _diagnostics(t_ns, self.method, record, vehicle_xy_yaw, jpeg is not None,
                                               (time.perf_counter() - started) * 1e3), t_ns)

    def end(self, map_rows=(), partial: bool = False, reason: str = "") -> None:
        """The final map (stamped with the last frame's time), a closing /log line and the
        END_METADATA record. Later calls do nothing."""
        if self._ended:
            return
        self._ended = True
        t_ns = self._last_ns if self._last_ns is not None else self.settings.base_time_ns
        if self._frames:
            self._channels.write_proto(TOPIC_SPOTS, spot_scene(t_ns, map_rows), t_ns)
        if partial:
            because = f": {reason}" if reason else ""
            self.log(t_ns, Log.WARNING, f"run cut short after {self._frames} frames{because}")
        else:
            self.log(t_ns, Log.INFO, f"run finished: {self._frames} frames")
        self._channels.writer.add_metadata(END_METADATA, {"frames": str(self._frames),
                                                          "partial": json.dumps(bool(partial))})

    def warn(self, text: str) -> None:
        self.log(self._last_ns if self._last_ns is not None else self.settings.base_time_ns, Log.WARNING, text)

    def log(self, t_ns: int, level: int, text: str) -> None:
        message = Log(level=level, message=text, name="skygraph.park", file="", line=0)
        _stamp(message.timestamp, t_ns)
        self._channels.write_proto(TOPIC_LOG, message, t_ns)

    def finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        try:
            self._channels.writer.finish()
        finally:
            if self._owned is not None:
                self._owned.close()

    def __enter__(self) -> "ParkLog":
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
        self._channels.write_proto(TOPIC_VEHICLE_BOX, vehicle_scene(t_ns, self.vehicle), t_ns)
        self.log(t_ns, Log.INFO, f"parking with {self.method}: roof marker {self.vehicle.marker_id} "
                                 f"({self.vehicle.dictionary}, {self.vehicle.marker_size_m} m)")

    def _write_image(self, t_ns: int, jpeg: bytes, record: FrameRecord) -> None:
        width, height = self._image_size
        picture = CompressedImage(frame_id=CAMERA_FRAME, data=bytes(jpeg), format="jpeg")
        _stamp(picture.timestamp, t_ns)
        self._channels.write_proto(TOPIC_IMAGE, picture, t_ns)
        calibration = type(self._calibration)()
        calibration.CopyFrom(self._calibration)
        _stamp(calibration.timestamp, t_ns)
        self._channels.write_proto(TOPIC_CALIBRATION, calibration, t_ns)
        scale = (width / self.camera.width_px, height / self.camera.height_px)
        self._channels.write_proto(TOPIC_ANNOTATIONS, image_annotations(t_ns, record, scale, self.vehicle), t_ns)


# ---------------------------------------------------------------------------
# message builders


def outline_order(corners) -> list[int]:
    """The corners seen, in their cyclic order (0 1 2 3) starting after a missing
    one, so a strip through them runs along the spot's lines, never across it."""
    present = sorted(set(int(c) for c in corners))
    if len(present) in (0, 4):
        return present
    start = next(c for c in range(4) if c in present and (c - 1) % 4 not in present)
    return [c % 4 for c in range(start, start + 4) if c % 4 in present]


def spot_scene(t_ns: int, map_rows) -> SceneUpdate:
    """Each spot as a line loop through its mapped inner corners (a strip when one is
    missing) on the ground, with its id; entity ids `spot/<id>`."""
    by_spot: dict[int, dict[int, tuple[float, float]]] = {}
    for row in map_rows:
        spot_id, corner, x, y = int(row[0]), int(row[1]), float(row[2]), float(row[3])
        by_spot.setdefault(spot_id, {})[corner] = (x, y)
    update = SceneUpdate()
    identity = (0.0, 0.0, 0.0, 1.0)
    for spot_id, corners in sorted(by_spot.items()):
        entity = update.entities.add(frame_id=SITE_FRAME, id=f"spot/{spot_id}", frame_locked=True)
        _stamp(entity.timestamp, t_ns)
        entity.lifetime.SetInParent()
        order = outline_order(corners)
        kind = LinePrimitive.LINE_LOOP if len(order) == 4 else LinePrimitive.LINE_STRIP
        line = entity.lines.add(type=kind, thickness=3.0, scale_invariant=True)
        line.pose.CopyFrom(_pose((0.0, 0.0, 0.0), identity))
        line.color.CopyFrom(_color(*SPOT_COLOR, 0.95))
        for c in order:
            point = line.points.add()
            point.x, point.y, point.z = corners[c][0], corners[c][1], 0.02
        if len(order) == 1:  # a lone corner: a short cross so it shows
            x, y = corners[order[0]]
            line.type = LinePrimitive.LINE_LIST
            del line.points[:]
            for dx, dy in ((-0.1, 0), (0.1, 0), (0, -0.1), (0, 0.1)):
                point = line.points.add()
                point.x, point.y, point.z = x + dx, y + dy, 0.02
        centre = np.mean([corners[c] for c in order], axis=0)
        text = entity.texts.add(billboard=True, font_size=14.0, scale_invariant=True, text=str(spot_id))
        text.pose.CopyFrom(_pose((float(centre[0]), float(centre[1]), 0.3), identity))
        text.color.CopyFrom(_color(1.0, 1.0, 1.0))
        entity.metadata.add(key="corners", value=json.dumps(order))
    return update


def vehicle_scene(t_ns: int, vehicle: Vehicle) -> SceneUpdate:
    """The car's bounding box (bumper to bumper, ground to roof) in the vehicle frame."""
    update = SceneUpdate()
    entity = update.entities.add(frame_id=VEHICLE_FRAME, id="vehicle", frame_locked=True)
    _stamp(entity.timestamp, t_ns)
    entity.lifetime.SetInParent()
    cube = entity.cubes.add()
    centre_x = vehicle.length_m / 2 - vehicle.rear_overhang_m
    cube.pose.CopyFrom(_pose((centre_x, 0.0, vehicle.marker_height_m / 2), (0.0, 0.0, 0.0, 1.0)))
    cube.size.x, cube.size.y, cube.size.z = vehicle.length_m, vehicle.width_m, vehicle.marker_height_m
    cube.color.CopyFrom(_color(*CAR_COLOR, 0.35))
    return update


def image_annotations(t_ns: int, record: FrameRecord, scale: tuple[float, float], vehicle: Vehicle) -> ImageAnnotations:
    """Spot corners with ids, the car's silhouettes, its origin and the roof marker, in
    logged-image pixels (Foxglove's origin: the top-left pixel's corner)."""
    message = ImageAnnotations()
    _stamp(message.timestamp, t_ns)
    sx, sy = scale

    def to_log(points) -> np.ndarray:
        return (np.asarray(points, dtype=float).reshape(-1, 2) + 0.5) * [sx, sy]

    def label(text: str, at, rgb) -> None:
        item = message.texts.add(text=text, font_size=12.0)
        _stamp(item.timestamp, t_ns)
        item.position.x, item.position.y = float(at[0]), float(at[1])
        item.text_color.CopyFrom(_color(1.0, 1.0, 1.0))
        item.background_color.CopyFrom(_color(*rgb, 0.7))

    for observation in record.spots.spots:
        corners = to_log(observation.corners_px)
        if len(corners) > 1:
            kind = PointsAnnotation.LINE_LOOP if len(corners) == 4 else PointsAnnotation.LINE_STRIP
            outline = message.points.add(type=kind, thickness=1.5)
            _stamp(outline.timestamp, t_ns)
            outline.outline_color.CopyFrom(_color(*SPOT_COLOR, 0.8))
            where = {c: p for c, p in zip(observation.corner_index, corners)}
            for u, v in (where[c] for c in outline_order(observation.corner_index)):
                point = outline.points.add()
                point.x, point.y = float(u), float(v)
        dots = message.points.add(type=PointsAnnotation.POINTS, thickness=6.0)
        _stamp(dots.timestamp, t_ns)
        for c, (u, v) in zip(observation.corner_index, corners):
            point = dots.points.add()
            point.x, point.y = float(u), float(v)
            dots.outline_colors.add().CopyFrom(_color(*CORNER_COLORS[c]))
        label(str(observation.spot_id), corners.mean(axis=0), SPOT_COLOR)
    for silhouette in record.car_outline_px:
        outline = message.points.add(type=PointsAnnotation.LINE_LOOP, thickness=2.0)
        _stamp(outline.timestamp, t_ns)
        outline.outline_color.CopyFrom(_color(*CAR_COLOR))
        for u, v in to_log(silhouette):
            point = outline.points.add()
            point.x, point.y = float(u), float(v)
    if record.origin_px is not None:
        origin = message.points.add(type=PointsAnnotation.POINTS, thickness=10.0)
        _stamp(origin.timestamp, t_ns)
        origin.outline_color.CopyFrom(_color(*CAR_COLOR))
        u, v = to_log(record.origin_px)[0]
        point = origin.points.add()
        point.x, point.y = float(u), float(v)
        label("origin", (u + 6, v), CAR_COLOR)
    for marker in record.markers.markers:
        outline = message.points.add(type=PointsAnnotation.LINE_LOOP, thickness=2.0)
        _stamp(outline.timestamp, t_ns)
        outline.outline_color.CopyFrom(_color(*CAR_COLOR))
        for u, v in to_log(marker.corners_px):
            point = outline.points.add()
            point.x, point.y = float(u), float(v)
    return message


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _diagnostics(t_ns: int, method: str, record: FrameRecord, vehicle_xy_yaw, image_logged: bool,
                 log_ms: float) -> dict:
    scale = record.scale
    return {
        "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
        "frame": int(record.frame),
        "stamp_ns": int(record.stamp_ns),
        "method": method,
        "image_logged": image_logged,
        "marker": None if scale is None else {
            "corners_px": np.asarray(record.markers.markers[0].corners_px, dtype=float).tolist(),
            "perimeter_px": scale.perimeter_px, "height_above_marker_m": scale.height_m,
            "ground_px_per_m": scale.px_per_m},
        "vehicle": None if vehicle_xy_yaw is None else {"x": vehicle_xy_yaw[0], "y": vehicle_xy_yaw[1],
                                                        "yaw": vehicle_xy_yaw[2]},
        "placed": record.placed,
        "map_fit_rms_m": _finite(record.fit_rms_m),
        "homography": record.homography,
        "spots": [{"id": o.spot_id, "corners": list(o.corner_index),
                   "corners_px": np.asarray(o.corners_px, dtype=float).tolist()} for o in record.spots.spots],
        "distances_seen": sum(1 for *_, seen in record.distances if seen),
        "timings_ms": {**{name: round(s * 1e3, 3) for name, s in record.timings_s}, "log": round(log_ms, 3)},
    }


_NULLABLE_OBJECT = {"type": ["object", "null"]}
DIAGNOSTICS_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": DIAGNOSTICS_SCHEMA,
    "description": "What one video frame of a parking run gave: the roof marker and the scale method's "
                   "view, where the car was placed and how, the spots seen with their ids, timings.",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "method": {"type": "string"},
        "image_logged": {"type": "boolean"},
        "marker": _NULLABLE_OBJECT,
        "vehicle": _NULLABLE_OBJECT,
        "placed": {"type": "string", "description": "first, map (rigid fit to mapped corners), homography or none"},
        "map_fit_rms_m": {"type": ["number", "null"]},
        "homography": {"type": "string"},
        "spots": {"type": "array", "items": {"type": "object"}},
        "distances_seen": {"type": "integer"},
        "timings_ms": {"type": "object", "additionalProperties": {"type": "number"}},
    },
    "required": ["timestamp", "frame", "stamp_ns", "placed", "spots"],
}


def log_park(log: ParkLog, records, solution: ParkSolution, images=None, interrupted: bool = False,
             partial: bool = False) -> None:
    """Every record into `log` in video order (the car and map of `solution`), then its end."""
    from tqdm import tqdm
    import sys

    vehicle = {f: (x, y, yaw) for f, _, x, y, yaw in solution.vehicle}
    progressive = solution.label == "scale"
    first = True
    for record in tqdm(records, unit="frame", desc="log", file=sys.stderr, disable=None, dynamic_ncols=True):
        jpeg = None if images is None else images.jpeg(record.frame)
        if progressive:
            rows = record.map_so_far if jpeg is not None else None
        else:
            rows = solution.spots if first else None
        log.frame(record, vehicle.get(record.frame), rows, jpeg)
        if first and solution.fallback_reason:
            log.warn(f"{solution.requested} gave no estimates: {solution.fallback_reason}")
        first = False
    log.end(solution.spots, partial=partial or interrupted, reason="interrupted" if (partial or interrupted) else "")
