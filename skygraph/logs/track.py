"""DIR/run.mcap of `skygraph track`: a tracking run as an MCAP log that Foxglove, Lichtblick and Rerun replay.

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
| /map/markers                            | foxglove.SceneUpdate       | site     | first frame; last (smoother)|
| /diagnostics/frame                      | JSON (JSON Schema)         |          | every frame                 |
| /log                                    | foxglove.Log               |          | status changes, start, end  |

The log is written after the solve (skygraph.paving.solve): poses, /tf and the
trajectories are the method's estimates (`skygraph.paving.solve.SolvedFrame`), the
per-frame PnP's status and reason go into /diagnostics/frame beside them, and
the images are JPEGs encoded in pass 1 and kept on disk until then
(skygraph.logs.base.ImageSpool).

/map/markers shows each feature marker where the method places it: at the
first frame the survey (square, id, survey 1-sigma circle); at the last frame,
when the smoother estimated them, the same entity ids replaced by the estimate
(square at its centre and yaw, 1- and 2-sigma horizontal ellipses from the xy
block of its covariance at true scale, the sigmas in label and metadata, a
small grey square at the survey). The estimate is the whole flight's, so it is
stamped like the trajectories, at the end.

/tf_static places `marker/<id>` (feature markers, surveyed) in `site`; /tf places
`camera` and `equipment/<name>`. The `camera` frame has OpenCV's optical axes
(x right, y down, z along the optical axis), which is also Foxglove's camera
convention. Equipment frames carry the marker centre with the identity
rotation (the contract's target files hold positions only; the smoother's
marker yaw is not logged yet).

Times, pixels, the writer and its lifecycle are skygraph.logs.base's (RunLog).

`/diagnostics/frame` also holds what the viewer schemas have no field for
(frame index, per-axis 1-sigma, status and reason per estimate), so that
`skygraph replay --export` can write the CSV outputs again exactly. Its
messages are skygraph.logs.messages.FrameDiagnostics, whose JSON Schema the
file carries.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import IO, Any, Mapping

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from skygraph.frontend.pnp import FrameEstimate
from skygraph.frontend.types import CameraModel, FrameDetections, Site
from skygraph.outputs import quaternion_xyzw
from skygraph.logs.base import (
    CAMERA_FRAME, IDENTITY_XYZW, SITE_FRAME, TOPIC_DIAGNOSTICS, HorizontalEllipse, LogSettings, RunLog,
    add_ellipse_loop, color, finite_or_none, horizontal_ellipse, pose, pose_in_frame, stamp, to_log_pixels, transform,
)
# Re-exported: skygraph track and park take their image spool from here.
from skygraph.logs.base import ImageSpool  # noqa: F401
from skygraph.logs.messages import (
    CameraDiagnostics, FrameDiagnostics, MarkerSeen, TargetDiagnostics, json_schema, schema_name, timestamp,
)
from skygraph.paving.solve import SolvedFrame, absence_reason

TOPIC_TF_STATIC = "/tf_static"
TOPIC_TF = "/tf"
TOPIC_CAMERA_POSE = "/camera/pose"
TOPIC_MAP = "/map/markers"
RUN_METADATA = "skygraph.run"
"""Metadata record written at the start: method, options, sources, versions, targets."""
DIAGNOSTICS_SCHEMA = schema_name(FrameDiagnostics)
"""/diagnostics/frame's schema name; its messages and JSON Schema are FrameDiagnostics (skygraph.logs.messages)."""
DIAGNOSTICS_JSON_SCHEMA = json_schema(FrameDiagnostics)


def marker_frame(marker_id: int) -> str:
    return f"marker/{marker_id}"


def equipment_frame(name: str) -> str:
    return f"equipment/{name}"


def equipment_pose_topic(name: str) -> str:
    return f"/equipment/{name}/pose"


def trajectory_topic(name: str, method: str) -> str:
    return f"/equipment/{name}/trajectory/{method}"




class TrackLog(RunLog):
    """Writes one tracking run to MCAP. The pipeline calls `frame` once per video
    frame (after the solve, in video order) and `end` once (RunLog's lifecycle)."""

    log_name = "skygraph.paving.track"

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
        self.site = site
        self._feature_ids = {m.marker_id for m in site.feature_markers}
        self._target_ids = {t.marker_id: t.name for t in site.targets}
        self._target_names = tuple(t.name for t in site.targets)
        self._trajectories: dict[str, list[np.ndarray]] = {t.name: [] for t in site.targets}
        self._status: dict[str, str | None] = {"camera": None, **{t.name: None for t in site.targets}}
        self._features: tuple = ()
        super().__init__(output, camera, method, frame_rate_hz, settings, RUN_METADATA, {
            "targets": json.dumps([t.name for t in site.targets]),
            "feature_marker_ids": json.dumps(sorted(self._feature_ids)),
        }, run_config, attachments)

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
        t_ns = self.begin_frame(detections.frame, detections.stamp_ns)

        transforms = []
        if solved.camera is not None:
            site_T_cam = solved.camera.site_T_cam
            camera_pose = pose(site_T_cam[:3, 3], quaternion_xyzw(site_T_cam[:3, :3]))
            transforms.append(transform(t_ns, SITE_FRAME, CAMERA_FRAME, camera_pose))
            self.write_proto(TOPIC_CAMERA_POSE, pose_in_frame(t_ns, camera_pose), t_ns)
        for target, name in zip(solved.targets, self._target_names):
            if target is not None:
                target_pose = pose(target.site_t_target, IDENTITY_XYZW)
                transforms.append(transform(t_ns, SITE_FRAME, equipment_frame(name), target_pose))
                self.write_proto(equipment_pose_topic(name), pose_in_frame(t_ns, target_pose), t_ns)
                self._trajectories[name].append(np.array(target.site_t_target, dtype=float))
        if transforms:
            self.write_proto(TOPIC_TF, FrameTransforms(transforms=transforms), t_ns)

        if jpeg is not None:
            self.write_image(t_ns, jpeg, _annotations(t_ns, detections, self.image_scale, self._feature_ids,
                                                      self._target_ids))
        self._log_status_changes(t_ns, measured, solved)

        timings_ms = {name: round(seconds * 1e3, 3) for name, seconds in (timings_s or {}).items()}
        timings_ms["log"] = round((time.perf_counter() - started) * 1e3, 3)
        self.write_json(TOPIC_DIAGNOSTICS, DIAGNOSTICS_SCHEMA, DIAGNOSTICS_JSON_SCHEMA,
                        _diagnostics(t_ns, self.method, detections, measured, solved, self._feature_ids,
                                     self._target_ids, jpeg is not None, timings_ms), t_ns)

    # -- RunLog's hooks ------------------------------------------------------------

    def _write_static(self, t_ns: int) -> None:
        markers = [transform(t_ns, SITE_FRAME, marker_frame(m.marker_id), pose(m.site_t_marker, IDENTITY_XYZW))
                   for m in self.site.feature_markers]
        self.write_proto(TOPIC_TF_STATIC, FrameTransforms(transforms=markers), t_ns)
        self.write_proto(TOPIC_MAP, _map_scene(t_ns, self.site), t_ns)
        self.log(t_ns, Log.INFO, f"tracking with {self.method}: {len(self.site.feature_markers)} feature markers, "
                                 f"targets {', '.join(t.name for t in self.site.targets) or 'none'}")
        dist = np.asarray(self.camera.dist_coeffs)
        if dist.size > 8 and np.any(dist[8:]):
            self.log(t_ns, Log.WARNING, f"/camera/calibration leaves out {dist.size - 8} distortion terms beyond k6 "
                                        "(thin prism, tilt): viewers have no model for them")

    def end(self, partial: bool = False, reason: str = "", features=()) -> None:
        """The end of the run (RunLog.end); `features` (skygraph.estimation.types.FeatureState, the
        smoother's whole-flight estimates of the feature markers) replace their survey
        entities on /map/markers at the last frame's time. Later calls do nothing."""
        if not self._ended:
            self._features = tuple(features)
        super().end(partial=partial, reason=reason)

    def _write_end(self, t_ns: int) -> None:
        """The trajectories, decimated, once; the feature markers as estimated, if they were."""
        if self._features:
            self.write_proto(TOPIC_MAP, _map_scene(t_ns, self.site, self._features), t_ns)
        for name, positions in self._trajectories.items():
            kept = _decimate(positions, self.settings.trajectory_max_poses)
            message = PosesInFrame(frame_id=SITE_FRAME, poses=[pose(p, IDENTITY_XYZW) for p in kept])
            stamp(message.timestamp, t_ns)
            self.write_proto(trajectory_topic(name, self.method), message, t_ns)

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


# ---------------------------------------------------------------------------
# message builders


FEATURE_COLOR = (0.1, 0.8, 0.2)
TARGET_COLOR = (1.0, 0.55, 0.0)
OTHER_COLOR = (0.6, 0.6, 0.6)
SURVEY_SIGMA_COLOR = (1.0, 1.0, 0.2)
ESTIMATE_SIGMA_COLOR = (1.0, 0.2, 0.9)


def _map_scene(t_ns: int, site: Site, features=()) -> SceneUpdate:
    """One entity `marker/<id>` per feature marker, where the method places it: the survey
    (a flat square, its id and a circle of the survey's 1 sigma) unless `features`
    (skygraph.estimation.types.FeatureState, the smoother's) holds an estimate of it, which is then
    drawn instead: the square at the estimated centre and yaw, its 1- and 2-sigma
    horizontal ellipses from the xy block of its covariance at true scale, the sigmas in
    the label and the metadata, and a small grey square at the survey when it differs."""
    update = SceneUpdate()
    estimates = {f.marker_id: f for f in features}
    for marker in site.feature_markers:
        entity = update.entities.add(frame_id=SITE_FRAME, id=marker_frame(marker.marker_id), frame_locked=True)
        stamp(entity.timestamp, t_ns)
        entity.lifetime.SetInParent()  # zero: shown until replaced
        survey = np.asarray(marker.site_t_marker, dtype=float)
        estimate = estimates.get(marker.marker_id)
        if estimate is None:
            _marker_square(entity, survey, 0.0, site.marker_size_m, FEATURE_COLOR, 0.8)
            add_ellipse_loop(entity, survey + [0.0, 0.0, 0.01], HorizontalEllipse(marker.sigma_m, marker.sigma_m, 0.0),
                             1.0, (*SURVEY_SIGMA_COLOR, 0.9))
            _marker_text(entity, survey, f"{marker.marker_id} ±{marker.sigma_m * 100:.1f} cm")
            entity.metadata.add(key="source", value="survey")
            entity.metadata.add(key="sigma_m", value=repr(float(marker.sigma_m)))
            continue
        centre = np.asarray(estimate.site_t_marker, dtype=float)
        _marker_square(entity, centre, float(estimate.yaw_rad), site.marker_size_m, FEATURE_COLOR, 0.8)
        ellipse = None if estimate.cov_site_t_marker is None else horizontal_ellipse(
            np.asarray(estimate.cov_site_t_marker)[:2, :2])
        label = str(marker.marker_id)
        if ellipse is not None:
            for n_sigma, alpha in ((1.0, 0.95), (2.0, 0.5)):
                add_ellipse_loop(entity, centre + [0.0, 0.0, 0.01], ellipse, n_sigma, (*ESTIMATE_SIGMA_COLOR, alpha))
            label += f" ±{ellipse.major_m * 100:.2f}/{ellipse.minor_m * 100:.2f} cm"
            for key, value in ellipse.metadata().items():
                entity.metadata.add(key=key, value=value)
        _marker_text(entity, centre, label)
        if np.linalg.norm(centre - survey) > 1e-4:  # a tenth of a millimetre: drawn apart
            _marker_square(entity, survey, 0.0, 0.2 * site.marker_size_m, OTHER_COLOR, 0.9)
        entity.metadata.add(key="source", value="estimate")
        entity.metadata.add(key="site_t_marker", value=json.dumps([float(v) for v in centre]))
        entity.metadata.add(key="std_m", value=json.dumps([finite_or_none(v) for v in estimate.std_m]))
        entity.metadata.add(key="survey_site_t_marker", value=json.dumps([float(v) for v in survey]))
        entity.metadata.add(key="survey_sigma_m", value=repr(float(marker.sigma_m)))
        entity.metadata.add(key="frames_seen", value=str(int(estimate.frames_seen)))
    return update


def _marker_square(entity, centre, yaw_rad: float, size_m: float, rgb, alpha: float) -> None:
    cube = entity.cubes.add()
    cube.pose.CopyFrom(pose(centre, (0.0, 0.0, math.sin(yaw_rad / 2), math.cos(yaw_rad / 2))))
    cube.size.x = cube.size.y = size_m
    cube.size.z = 0.01
    cube.color.CopyFrom(color(*rgb, alpha))


def _marker_text(entity, centre, text: str) -> None:
    item = entity.texts.add(billboard=True, font_size=14.0, scale_invariant=True, text=text)
    item.pose.CopyFrom(pose(np.asarray(centre) + [0.0, 0.0, 0.3], IDENTITY_XYZW))
    item.color.CopyFrom(color(1.0, 1.0, 1.0))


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
    stamp(message.timestamp, t_ns)
    for marker in detections.markers:
        text, rgb = _label(marker.marker_id, _role(marker.marker_id, feature_ids, target_ids))
        corners = to_log_pixels(marker.corners_px, scale)
        outline = message.points.add(type=PointsAnnotation.LINE_LOOP, thickness=2.0)
        stamp(outline.timestamp, t_ns)
        outline.outline_color.CopyFrom(color(*rgb))
        outline.fill_color.CopyFrom(color(*rgb, 0.15))
        for u, v in corners:
            point = outline.points.add()
            point.x, point.y = float(u), float(v)
        label = message.texts.add(text=text, font_size=14.0)
        stamp(label.timestamp, t_ns)
        label.position.x, label.position.y = float(corners[:, 0].min()), float(max(corners[:, 1].min() - 4.0, 0.0))
        label.text_color.CopyFrom(color(1.0, 1.0, 1.0))
        label.background_color.CopyFrom(color(*rgb, 0.7))
    return message


def _std_list(std_m) -> list[float] | None:
    return None if std_m is None else [float(v) for v in std_m]


def _diagnostics(t_ns: int, method: str, detections: FrameDetections, measured: FrameEstimate, solved: SolvedFrame,
                 feature_ids, target_ids, image_logged: bool, timings_ms: dict[str, float]) -> FrameDiagnostics:
    camera = measured.camera
    status = solved.target_status or ("",) * len(solved.targets)
    return FrameDiagnostics(
        timestamp=timestamp(t_ns),
        frame=int(detections.frame),
        stamp_ns=int(detections.stamp_ns),
        method=method,
        image_logged=image_logged,
        detections=[
            MarkerSeen(id=m.marker_id, role=_role(m.marker_id, feature_ids, target_ids),
                       corners_px=np.asarray(m.corners_px, dtype=float).tolist())
            for m in detections.markers
        ],
        rejected_ids=[int(i) for i in detections.rejected_ids],
        camera=CameraDiagnostics(
            status=camera.status,
            reason=camera.reason,
            marker_ids=[int(i) for i in camera.marker_ids],
            reprojection_rms_px=finite_or_none(camera.reprojection_rms_px),
            estimated=solved.camera is not None,
            std_m=None if solved.camera is None else _std_list(solved.camera.std_site_t_cam_m),
        ),
        targets={
            t.name: TargetDiagnostics(
                status=t.status,
                reason=t.reason,
                plane_z_m=finite_or_none(t.plane_z_m),
                estimated=s is not None,
                solve_status=s.status if s is not None else word,
                std_m=None if s is None else _std_list(s.std_m),
            )
            for t, s, word in zip(measured.targets, solved.targets, status)
        },
        timings_ms=timings_ms,
    )


def _decimate(samples: list, max_count: int) -> list:
    """At most max_count samples, evenly spaced, the first and last kept."""
    if len(samples) <= max_count:
        return samples
    keep = np.unique(np.round(np.linspace(0, len(samples) - 1, max_count)).astype(int))
    return [samples[i] for i in keep]


def open_run_log(path: str | Path, camera: CameraModel, site: Site, method: str, frame_rate_hz: float,
                 settings: LogSettings, run_config: Mapping[str, Any], attachment_paths: Mapping[str, Path]) -> TrackLog:
    """TrackLog writing to `path`, with the named files attached as they are on disk."""
    attachments = {name: Path(p).read_bytes() for name, p in attachment_paths.items()}
    return TrackLog(path, camera, site, method, frame_rate_hz, settings, run_config, attachments)