"""vehicle.yaml: the car of a parking scenario and its roof marker.

`VehicleFile` is the one definition of the file's fields (`../shared/CONTRACT.md`):
`load_vehicle` reads a file through it into the estimation's `Vehicle`, and
`vehicle_to_yaml` writes a `Vehicle` through it. The vehicle frame: origin at the
rear-axle midpoint on the ground, x forward, y left, z up; metres.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import ConfigDict, Field, ValidationInfo, field_validator, model_validator

from skygraph.config.files import (
    FileModel, Integer, Number, Text, check_dictionary, check_marker_id, load_yaml_mapping, rule_error, validate_file,
    vector, warn_unknown_fields,
)
from skygraph.frontend.types import Vehicle

# Bounds of any road vehicle, metres: beyond them a value is a unit mistake.
MAX_ROOF_MARKER_SIZE_M = 5.0
MAX_ROOF_HEIGHT_M = 10.0
MAX_LENGTH_M = 30.0
MAX_WIDTH_M = 10.0

Vector2 = vector(2)


class VehicleFile(FileModel):
    """vehicle.yaml: the car of a parking scenario."""

    model_config = ConfigDict(title="vehicle.yaml")

    dictionary: Text
    """The roof marker's dictionary: a cv2.aruco predefined name, or a dictionary file as
    OpenCV writes it, relative to the vehicle file."""
    marker_id: Integer
    """The roof marker's id in the dictionary."""
    marker_size: Annotated[Number, Field(gt=0, le=MAX_ROOF_MARKER_SIZE_M)]
    """Outer edge of the roof marker's black border, metres."""
    marker_height: Annotated[Number, Field(ge=0, le=MAX_ROOF_HEIGHT_M)]
    """Roof (marker plane) height above the ground, metres."""
    length: Annotated[Number, Field(gt=0, le=MAX_LENGTH_M)]
    """Bumper to bumper, metres."""
    width: Annotated[Number, Field(gt=0, le=MAX_WIDTH_M)]
    """Side to side, metres."""
    rear_overhang: Annotated[Number, Field(ge=0)]
    """Rear bumper to rear axle, metres; less than the length."""
    marker_offset: Vector2
    """The marker centre from the vehicle origin, vehicle frame (x forward, y left), metres;
    within the car's footprint."""
    marker_yaw_deg: Number = 0.0
    """The marker's x axis (its corner 0 to corner 1) from the vehicle's forward axis,
    degrees counter-clockwise seen from above."""
    name: Any = None
    """Free text for the reader of the file; not read."""

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, name: str, info: ValidationInfo) -> str:
        check_dictionary(name, info)
        return name

    @field_validator("marker_id")
    @classmethod
    def _in_dictionary(cls, marker_id: int, info: ValidationInfo) -> int:
        if "dictionary" in info.data:  # else the dictionary's own error is the first
            dictionary = info.data["dictionary"]
            check_marker_id(marker_id, dictionary, check_dictionary(dictionary, info))
        return marker_id

    @model_validator(mode="after")
    def _rules(self) -> "VehicleFile":
        if self.rear_overhang >= self.length:
            raise rule_error(f"expected less than the length ({self.length} m), got {self.rear_overhang}",
                             "rear_overhang")
        x, y = self.marker_offset
        front = self.length - self.rear_overhang
        if not (-self.rear_overhang <= x <= front and abs(y) <= self.width / 2):
            raise rule_error(f"the marker centre {[x, y]} lies outside the car's footprint "
                             f"(x in [{-self.rear_overhang}, {front}], |y| <= {self.width / 2})", "marker_offset")
        return self

    def to_vehicle(self) -> Vehicle:
        """The estimation's Vehicle."""
        return Vehicle(self.dictionary, self.marker_id, self.marker_size, self.marker_height, self.length, self.width,
                       self.rear_overhang, self.marker_offset, self.marker_yaw_deg)

    @classmethod
    def from_vehicle(cls, vehicle: Vehicle) -> "VehicleFile":
        """The file of a Vehicle, its values kept as they are (not validated again)."""
        return cls.model_construct(
            dictionary=vehicle.dictionary, marker_id=vehicle.marker_id, marker_size=vehicle.marker_size_m,
            marker_height=vehicle.marker_height_m, length=vehicle.length_m, width=vehicle.width_m,
            rear_overhang=vehicle.rear_overhang_m, marker_offset=tuple(vehicle.marker_offset_m),
            marker_yaw_deg=vehicle.marker_yaw_deg,
        )


def load_vehicle(path: str | Path) -> Vehicle:
    """vehicle.yaml as a Vehicle. Raises ConfigError `FILE: field: what is wrong`; warns
    of unknown fields."""
    path = Path(path)
    data = load_yaml_mapping(path)
    warn_unknown_fields(VehicleFile, data, path)
    return validate_file(VehicleFile, data, path, context={"folder": path.parent}).to_vehicle()


def vehicle_to_yaml(vehicle: Vehicle) -> str:
    """vehicle.yaml text of a Vehicle (fields in VehicleFile's order)."""
    data = VehicleFile.from_vehicle(vehicle).model_dump(exclude_none=True)
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
