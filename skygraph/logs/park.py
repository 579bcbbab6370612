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
missing) and its id, and, where the method states a corner's covariance (the
smoother: the 2x2 marginal of each mapped corner, with its detection-bias
term; the scale method states none), that corner's 1-sigma ellipse at true
scale, its sigmas in the entity metadata `ellipses`. The scale method builds the map as it goes, and the log
shows it so; the smoother's map is the whole flight's from the first frame.
Annotations on the image: each spot's corners (as seen in that frame) with the
spot id, the car's silhouettes (the mask of the spot detector), the vehicle
origin, the roof marker.

/diagnostics/frame's messages are skygraph.logs.messages.ParkFrameDiagnostics,
whose JSON Schema the file carries. The writer, its lifecycle, times and pixel
conventions are skygraph.logs.base's (RunLog).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import IO, Any, Mapping

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from skygraph.frontend.types import CameraModel, Vehicle
from skygraph.parking.park import FrameRecord, ParkSolution
from skygraph.logs.base import (
    IDENTITY_XYZW, SITE_FRAME, TOPIC_DIAGNOSTICS, LogSettings, RunLog, add_ellipse_loop, color, finite_or_none,
    horizontal_ellipse, pose, pose_in_frame, stamp, to_log_pixels, transform,
)
from skygraph.logs.messages import (
    ParkFrameDiagnostics, RoofMarker, SpotSeen, VehiclePlacement, json_schema, schema_name, timestamp,
)

VEHICLE_FRAME = "vehicle"
TOPIC_TF = "/tf"
TOPIC_VEHICLE_POSE = "/vehicle/pose"
TOPIC_VEHICLE_BOX = "/vehicle/box"
TOPIC_SPOTS = "/map/parking_spots"
RUN_METADATA = "skygraph.parking.park"
DIAGNOSTICS_SCHEMA = schema_name(ParkFrameDiagnostics)
"""/diagnostics/frame's schema name; its messages and JSON Schema are ParkFrameDiagnostics (skygraph.logs.messages)."""
DIAGNOSTICS_JSON_SCHEMA = json_schema(ParkFrameDiagnostics)

SPOT_COLOR = (0.15, 0.85, 0.95)
CORNER_COLORS = ((1.0, 0.2, 0.2), (0.2, 1.0, 0.2), (0.3, 0.5, 1.0), (1.0, 0.3, 1.0))
"""Corner 0 red, 1 green, 2 blue, 3 magenta (the image annotations)."""
CAR_COLOR = (1.0, 0.55, 0.0)


def _yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class ParkLog(RunLog):
    """Writes one parking run to MCAP: `frame` once per record (in video order), then
    `end` (RunLog's lifecycle)."""

    log_name = "skygraph.parking.park"

    def __init__(self, output: str | Path | IO[bytes], camera: CameraModel, vehicle: Vehicle, method: str,
                 frame_rate_hz: float, settings: LogSettings = LogSettings(),
                 run_config: Mapping[str, Any] | None = None, attachments: Mapping[str, bytes] | None = None):
        self.vehicle = vehicle
        self._placed: bool | None = None
        self._final_map = ()
        self._final_covariances = None
        super().__init__(output, camera, method, frame_rate_hz, settings, RUN_METADATA,
                         {"vehicle": json.dumps(dataclasses.asdict(vehicle))}, run_config, attachments)

    def frame(self, record: FrameRecord, vehicle_xy_yaw: tuple[float, float, float] | None,
              map_rows=None, jpeg: bytes | None = None, distances=(), corner_covariances=None) -> None:
        """One frame: the car where the method put it (None: not placed), the map
        (`map_rows`: (spot id, corner, x, y, ...) rows; None leaves the last one
        shown), with `jpeg` the annotated image, and the method's distances of the
        frame (`distances`: (spot id, corner, distance m, 1-sigma m or NaN, seen) rows,
        kept in /diagnostics/frame for `skygraph replay --export`); `corner_covariances`:
        (spot id, corner) -> 2x2 (m^2) of the map's corners, drawn as 1-sigma ellipses."""
        started = time.perf_counter()
        t_ns = self.begin_frame(record.frame, record.stamp_ns)
        if vehicle_xy_yaw is not None:
            x, y, yaw = vehicle_xy_yaw
            car = pose((x, y, 0.0), _yaw_quaternion(yaw))
            self.write_proto(TOPIC_TF, FrameTransforms(transforms=[transform(t_ns, SITE_FRAME, VEHICLE_FRAME, car)]),
                             t_ns)
            self.write_proto(TOPIC_VEHICLE_POSE, pose_in_frame(t_ns, car), t_ns)
        placed = vehicle_xy_yaw is not None
        if placed != self._placed:
            if placed and self._placed is not None:
                self.log(t_ns, Log.INFO, f"frame {record.frame}: car placed again")
            elif not placed:
                why = "no roof marker" if record.scale is None else "no map match and no ground homography"
                self.log(t_ns, Log.WARNING, f"frame {record.frame}: car not placed ({why})")
            self._placed = placed
        if map_rows is not None:
            self.write_proto(TOPIC_SPOTS, spot_scene(t_ns, map_rows, corner_covariances), t_ns)
        if jpeg is not None:
            self.write_image(t_ns, jpeg, image_annotations(t_ns, record, self.image_scale, self.vehicle))
        self.write_json(TOPIC_DIAGNOSTICS, DIAGNOSTICS_SCHEMA, DIAGNOSTICS_JSON_SCHEMA,
                        _diagnostics(t_ns, self.method, record, vehicle_xy_yaw, distances, jpeg is not None,
                                     (time.perf_counter() - started) * 1e3), t_ns)

    def end(self, map_rows=(), partial: bool = False, reason: str = "", corner_covariances=None) -> None:
        """The final map (stamped with the last frame's time; `corner_covariances` as in
        `frame`), a closing /log line and the END_METADATA record. Later calls do nothing."""
        if not self._ended:
            self._final_map = map_rows
            self._final_covariances = corner_covariances
        super().end(partial=partial, reason=reason)

    # -- RunLog's hooks ------------------------------------------------------------

    def _write_static(self, t_ns: int) -> None:
        self.write_proto(TOPIC_VEHICLE_BOX, vehicle_scene(t_ns, self.vehicle), t_ns)
        self.log(t_ns, Log.INFO, f"parking with {self.method}: roof marker {self.vehicle.marker_id} "
                                 f"({self.vehicle.dictionary}, {self.vehicle.marker_size_m} m)")

    def _write_end(self, t_ns: int) -> None:
        self.write_proto(TOPIC_SPOTS, spot_scene(t_ns, self._final_map, self._final_covariances), t_ns)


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


def spot_scene(t_ns: int, map_rows, corner_covariances=None) -> SceneUpdate:
    """Each spot as a line loop through its mapped inner corners (a strip when one is
    missing) on the ground, with its id; entity ids `spot/<id>`. Where
    `corner_covariances` ((spot id, corner) -> 2x2, m^2) states a corner's covariance,
    its 1-sigma ellipse at true scale is drawn about it, and its sigmas are in the
    entity's metadata `ellipses` (corner -> major, minor m, major axis deg)."""
    corner_covariances = corner_covariances or {}
    by_spot: dict[int, dict[int, tuple[float, float]]] = {}
    rows_of: dict[int, dict[int, list]] = {}
    for row in map_rows:
        spot_id, corner, x, y = int(row[0]), int(row[1]), float(row[2]), float(row[3])
        by_spot.setdefault(spot_id, {})[corner] = (x, y)
        rows_of.setdefault(spot_id, {})[corner] = [x, y, *(int(v) for v in row[4:5])]
    update = SceneUpdate()
    identity = IDENTITY_XYZW
    for spot_id, corners in sorted(by_spot.items()):
        rows = rows_of[spot_id]
        entity = update.entities.add(frame_id=SITE_FRAME, id=f"spot/{spot_id}", frame_locked=True)
        stamp(entity.timestamp, t_ns)
        entity.lifetime.SetInParent()
        order = outline_order(corners)
        kind = LinePrimitive.LINE_LOOP if len(order) == 4 else LinePrimitive.LINE_STRIP
        line = entity.lines.add(type=kind, thickness=3.0, scale_invariant=True)
        line.pose.CopyFrom(pose((0.0, 0.0, 0.0), identity))
        line.color.CopyFrom(color(*SPOT_COLOR, 0.95))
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
        ellipses = {}
        for c in order:
            ellipse = horizontal_ellipse(corner_covariances[spot_id, c]) if (spot_id, c) in corner_covariances \
                else None
            if ellipse is not None:
                add_ellipse_loop(entity, (corners[c][0], corners[c][1], 0.02), ellipse, 1.0,
                                 (*CORNER_COLORS[c], 0.95), points=32)
                ellipses[c] = [ellipse.major_m, ellipse.minor_m, math.degrees(ellipse.angle_rad)]
        label = str(spot_id)
        if ellipses:
            label += f" ±{max(e[0] for e in ellipses.values()) * 100:.1f} cm"
        text = entity.texts.add(billboard=True, font_size=14.0, scale_invariant=True, text=label)
        text.pose.CopyFrom(pose((float(centre[0]), float(centre[1]), 0.3), identity))
        text.color.CopyFrom(color(1.0, 1.0, 1.0))
        entity.metadata.add(key="corners", value=json.dumps(order))
        # The rows themselves (x, y to the last bit, frames seen) for `skygraph replay --export`.
        entity.metadata.add(key="rows", value=json.dumps([[c, *rows[c]] for c in rows]))
        if ellipses:
            entity.metadata.add(key="ellipses", value=json.dumps({str(c): e for c, e in ellipses.items()}))
    return update


def vehicle_scene(t_ns: int, vehicle: Vehicle) -> SceneUpdate:
    """The car's bounding box (bumper to bumper, ground to roof) in the vehicle frame."""
    update = SceneUpdate()
    entity = update.entities.add(frame_id=VEHICLE_FRAME, id="vehicle", frame_locked=True)
    stamp(entity.timestamp, t_ns)
    entity.lifetime.SetInParent()
    cube = entity.cubes.add()
    centre_x = vehicle.length_m / 2 - vehicle.rear_overhang_m
    cube.pose.CopyFrom(pose((centre_x, 0.0, vehicle.marker_height_m / 2), IDENTITY_XYZW))
    cube.size.x, cube.size.y, cube.size.z = vehicle.length_m, vehicle.width_m, vehicle.marker_height_m
    cube.color.CopyFrom(color(*CAR_COLOR, 0.35))
    return update


def image_annotations(t_ns: int, record: FrameRecord, scale: tuple[float, float], vehicle: Vehicle) -> ImageAnnotations:
    """Spot corners with ids, the car's silhouettes, its origin and the roof marker, in
    logged-image pixels (Foxglove's origin: the top-left pixel's corner)."""
    message = ImageAnnotations()
    stamp(message.timestamp, t_ns)

    def to_log(points) -> np.ndarray:
        return to_log_pixels(points, scale)

    def label(text: str, at, rgb) -> None:
        item = message.texts.add(text=text, font_size=12.0)
        stamp(item.timestamp, t_ns)
        item.position.x, item.position.y = float(at[0]), float(at[1])
        item.text_color.CopyFrom(color(1.0, 1.0, 1.0))
        item.background_color.CopyFrom(color(*rgb, 0.7))

    for observation in record.spots.spots:
        corners = to_log(observation.corners_px)
        if len(corners) > 1:
            kind = PointsAnnotation.LINE_LOOP if len(corners) == 4 else PointsAnnotation.LINE_STRIP
            outline = message.points.add(type=kind, thickness=1.5)
            stamp(outline.timestamp, t_ns)
            outline.outline_color.CopyFrom(color(*SPOT_COLOR, 0.8))
            where = {c: p for c, p in zip(observation.corner_index, corners)}
            for u, v in (where[c] for c in outline_order(observation.corner_index)):
                point = outline.points.add()
                point.x, point.y = float(u), float(v)
        dots = message.points.add(type=PointsAnnotation.POINTS, thickness=6.0)
        stamp(dots.timestamp, t_ns)
        for c, (u, v) in zip(observation.corner_index, corners):
            point = dots.points.add()
            point.x, point.y = float(u), float(v)
            dots.outline_colors.add().CopyFrom(color(*CORNER_COLORS[c]))
        label(str(observation.spot_id), corners.mean(axis=0), SPOT_COLOR)
    for silhouette in record.car_outline_px:
        outline = message.points.add(type=PointsAnnotation.LINE_LOOP, thickness=2.0)
        stamp(outline.timestamp, t_ns)
        outline.outline_color.CopyFrom(color(*CAR_COLOR))
        for u, v in to_log(silhouette):
            point = outline.points.add()
            point.x, point.y = float(u), float(v)
    if record.origin_px is not None:
        origin = message.points.add(type=PointsAnnotation.POINTS, thickness=10.0)
        stamp(origin.timestamp, t_ns)
        origin.outline_color.CopyFrom(color(*CAR_COLOR))
        u, v = to_log(record.origin_px)[0]
        point = origin.points.add()
        point.x, point.y = float(u), float(v)
        label("origin", (u + 6, v), CAR_COLOR)
    for marker in record.markers.markers:
        outline = message.points.add(type=PointsAnnotation.LINE_LOOP, thickness=2.0)
        stamp(outline.timestamp, t_ns)
        outline.outline_color.CopyFrom(color(*CAR_COLOR))
        for u, v in to_log(marker.corners_px):
            point = outline.points.add()
            point.x, point.y = float(u), float(v)
    return message


def _diagnostics(t_ns: int, method: str, record: FrameRecord, vehicle_xy_yaw, distances, image_logged: bool,
                 log_ms: float) -> ParkFrameDiagnostics:
    scale = record.scale
    return ParkFrameDiagnostics(
        timestamp=timestamp(t_ns),
        frame=int(record.frame),
        stamp_ns=int(record.stamp_ns),
        method=method,
        image_logged=image_logged,
        marker=None if scale is None else RoofMarker(
            corners_px=np.asarray(record.markers.markers[0].corners_px, dtype=float).tolist(),
            perimeter_px=scale.perimeter_px, height_above_marker_m=scale.height_m,
            ground_px_per_m=scale.px_per_m),
        vehicle=None if vehicle_xy_yaw is None else VehiclePlacement(x=vehicle_xy_yaw[0], y=vehicle_xy_yaw[1],
                                                                     yaw=vehicle_xy_yaw[2]),
        placed=record.placed,
        map_fit_rms_m=finite_or_none(record.fit_rms_m),
        homography=record.homography,
        spots=[SpotSeen(id=o.spot_id, corners=list(o.corner_index),
                        corners_px=np.asarray(o.corners_px, dtype=float).tolist()) for o in record.spots.spots],
        distances_seen=sum(1 for *_, seen in record.distances if seen),
        distances=[(int(spot), int(corner), float(d), finite_or_none(std), int(seen))
                   for spot, corner, d, std, seen in distances],
        timings_ms={**{name: round(s * 1e3, 3) for name, s in record.timings_s}, "log": round(log_ms, 3)},
    )


def log_park(log: ParkLog, records, solution: ParkSolution, images=None, interrupted: bool = False,
             partial: bool = False, reason: str = "interrupted") -> None:
    """Every record into `log` in video order (the car and map of `solution`), then its end
    (partial, with `reason`, when the run was)."""
    from tqdm import tqdm
    import sys

    vehicle = {f: (x, y, yaw) for f, _, x, y, yaw in solution.vehicle}
    distances: dict[int, list] = {}
    for f, _, spot, corner, d, std, seen in solution.distances:
        distances.setdefault(f, []).append((spot, corner, d, std, seen))
    progressive = solution.label == "scale"
    first = True
    for record in tqdm(records, unit="frame", desc="log", file=sys.stderr, disable=None, dynamic_ncols=True):
        jpeg = None if images is None else images.jpeg(record.frame)
        if progressive:
            rows = record.map_so_far if jpeg is not None else None
        else:
            rows = solution.spots if first else None
        log.frame(record, vehicle.get(record.frame), rows, jpeg, distances.get(record.frame, ()),
                  solution.corner_covariances)
        if first and solution.fallback_reason:
            log.warn(f"{solution.requested} gave no estimates: {solution.fallback_reason}")
        first = False
    log.end(solution.spots, partial=partial or interrupted, reason=reason if (partial or interrupted) else "",
            corner_covariances=solution.corner_covariances)
