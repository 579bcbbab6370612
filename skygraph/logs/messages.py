"""The JSON messages of run.mcap (the /diagnostics/frame channels), each defined once.

A message is a TypedDict: the log's builders construct it (calling the TypedDict
gives a plain dict, which goes onto the wire as it is), and the JSON Schema the
MCAP file carries beside the channel is generated from the same TypedDict
(`json_schema`), so the schema cannot drift from the messages. Each field's
docstring is its description; a key the definition lacks fails validation
(additionalProperties false). Times are nanoseconds, lengths metres, pixels
OpenCV's (full-size image).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import ConfigDict, Field, TypeAdapter, with_config
from typing_extensions import TypedDict

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
_PART = ConfigDict(use_attribute_docstrings=True, extra="forbid", field_title_generator=lambda name, field: name)

#: A pixel [u, v].
PixelUV = Annotated[list[float], Field(min_length=2, max_length=2)]
#: 1-sigma per site axis x, y, z (or null).
StdXyz = Annotated[list[float], Field(min_length=3, max_length=3)] | None


@with_config(_PART)
class Timestamp(TypedDict):
    """The frame's log time (foxglove's Time): base time + frame time."""

    sec: int
    nsec: int


@with_config(_PART)
class MarkerSeen(TypedDict):
    """One marker detected in the frame."""

    id: int
    role: str
    """feature, target <name> or unknown."""
    corners_px: Annotated[list[PixelUV], Field(min_length=4, max_length=4)]
    """4 [u, v], OpenCV order and pixels, full-size image."""


@with_config(_PART)
class CameraDiagnostics(TypedDict):
    """The camera in this frame: the per-frame PnP's measurement and the method's estimate."""

    status: str
    """Per-frame PnP."""
    reason: str
    marker_ids: list[int]
    """Feature markers the PnP used."""
    reprojection_rms_px: float | None
    estimated: bool
    """Whether the method estimated the camera in this frame."""
    std_m: StdXyz
    """The method's 1-sigma of the camera centre per site axis x, y, z, metres (null: none stated)."""


@with_config(_PART)
class TargetDiagnostics(TypedDict):
    """One target in this frame: the per-frame PnP's measurement and the method's estimate."""

    status: str
    """Per-frame PnP."""
    reason: str
    plane_z_m: float | None
    estimated: bool
    """Whether the method estimated the target in this frame."""
    solve_status: str
    """The method's word on the frame, e.g. the filter's updated, predicted, rejected or lost."""
    std_m: StdXyz
    """The method's 1-sigma of the marker centre per site axis x, y, z, metres (null: none stated)."""


@with_config(ConfigDict(_PART, title="skygraph.FrameDiagnostics"))
class FrameDiagnostics(TypedDict):
    """What one video frame gave: detections, the per-frame PnP's status and reason (the
    measurement), whether the method estimated the camera and each target, its 1-sigma,
    timings."""

    timestamp: Timestamp
    frame: int
    """0-based index in the video."""
    stamp_ns: int
    """Frame time, ns from the first frame (log time - base_time_ns)."""
    method: str
    """The method whose estimates the poses show."""
    image_logged: bool
    detections: list[MarkerSeen]
    rejected_ids: list[int]
    """Ids decoded but not the site's (or seen twice in the frame)."""
    camera: CameraDiagnostics
    targets: dict[str, TargetDiagnostics]
    """By target name."""
    timings_ms: dict[str, float]
    """Stage durations, milliseconds."""


@with_config(_PART)
class RoofMarker(TypedDict):
    """The roof marker and the scale method's view of the frame."""

    corners_px: Annotated[list[PixelUV], Field(min_length=4, max_length=4)]
    """4 [u, v], OpenCV order and pixels, full-size image."""
    perimeter_px: float
    """Undistorted pixels."""
    height_above_marker_m: float
    """The camera above the marker's plane."""
    ground_px_per_m: float
    """Working pixels per metre on the ground."""


@with_config(_PART)
class VehiclePlacement(TypedDict):
    """The vehicle origin and heading in the map frame."""

    x: float
    y: float
    yaw: float
    """Radians, counter-clockwise from the map's x axis."""


@with_config(_PART)
class SpotSeen(TypedDict):
    """One parking spot's corners seen in the frame."""

    id: int
    """The spot's tracking id."""
    corners: list[int]
    """Which corners (0 entrance-left, 1 entrance-right, 2 back-right, 3 back-left)."""
    corners_px: list[PixelUV]
    """Their [u, v], in the order of `corners`, pixels of the video."""


@with_config(ConfigDict(_PART, title="skygraph.ParkFrameDiagnostics"))
class ParkFrameDiagnostics(TypedDict):
    """What one video frame of a parking run gave: the roof marker and the scale method's
    view, where the car was placed and how, the spots seen with their ids, timings."""

    timestamp: Timestamp
    frame: int
    """0-based index in the video."""
    stamp_ns: int
    """Frame time, ns from the first frame (log time - base_time_ns)."""
    method: str
    image_logged: bool
    marker: RoofMarker | None
    vehicle: VehiclePlacement | None
    """Where the method put the car; null when it was not placed."""
    placed: str
    """first, map (rigid fit to mapped corners), homography or none."""
    map_fit_rms_m: float | None
    homography: str
    """ok, failed: why, or empty when none was computed."""
    spots: list[SpotSeen]
    distances_seen: int
    """Corners seen in this frame (pass 1)."""
    distances: list[tuple[int, int, float, float | None, int]]
    """The method's distances.csv rows of the frame: spot id, corner, distance (m),
    1-sigma (m, null when the method states none), seen (1/0)."""
    timings_ms: dict[str, float]
    """Stage durations, milliseconds."""


def timestamp(t_ns: int) -> Timestamp:
    """A log time in foxglove's sec + nsec form."""
    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def schema_name(message: type) -> str:
    """The name a message's schema is registered under in the MCAP file (its title)."""
    return message.__pydantic_config__["title"]


def json_schema(message: type) -> dict:
    """The JSON Schema (2020-12) of a message type, as the MCAP file embeds it."""
    return {"$schema": JSON_SCHEMA_DIALECT, **TypeAdapter(message).json_schema()}
