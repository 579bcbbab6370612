"""site.yaml: a monitored site's marker dictionary, surveyed feature markers and targets.

`SiteFile` is the one definition of the file's fields (`../shared/CONTRACT.md`):
`load_site` reads a file through it into the estimation's `Site` (positions in
local ENU metres, a WGS84 site converted geodetically about its origin), and
`site_to_yaml` writes a `Site` through it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import ConfigDict, Field, ValidationInfo, field_validator, model_validator

from skygraph.config.files import (
    FileModel, Integer, Number, Text, check_dictionary, check_marker_id, load_yaml_mapping, rule_error, validate_file,
    vector, warn_unknown_fields,
)
from skygraph.errors import ConfigError, warn
from skygraph.frontend.types import TARGET_KINDS, FeatureMarker, Site, Target

DEFAULT_SURVEY_SIGMA_M = 0.05
#: Largest marker side, target height, working width and survey sigma a site may state,
#: metres: beyond these a value is a unit mistake (millimetres for metres), not a site.
MAX_MARKER_SIZE_M = 10.0
MAX_MARKER_HEIGHT_M = 100.0
MAX_WORKING_WIDTH_M = 50.0
MAX_SURVEY_SIGMA_M = 100.0
MAX_ANTENNA_OFFSET_M = 10.0
#: Farthest a marker may lie from the ENU origin (m): a site is local, and a WGS84
#: position typed in metres (or swapped latitude and longitude) lands thousands of km away.
MAX_SITE_EXTENT_M = 100_000.0

Vector3 = vector(3)
MarkerSize = Annotated[Number, Field(gt=0, le=MAX_MARKER_SIZE_M)]


#: Names a target cannot take: the run's own files are <name>.csv, .json, .html, .mcap.
RESERVED_TARGET_NAMES = ("camera", "features", "qc", "report", "run", "summary", "manifest")
#: What a target's file names add to its name (<name>.csv, <name>_passes.csv, <name>_speed.csv).
TARGET_FILE_SUFFIXES = ("", "_passes", "_speed")

class FeatureMarkerFile(FileModel):
    """A fixed marker lying flat on the ground, surveyed."""

    id: Integer
    """Marker id in the site's dictionary."""
    position: Vector3
    """Surveyed centre: ENU metres (x east, y north, z up), or [lat deg, lon deg, alt m]
    when the site's frame is wgs84."""
    sigma: Annotated[Number, Field(gt=0, le=MAX_SURVEY_SIGMA_M)] = DEFAULT_SURVEY_SIGMA_M
    """Survey 1-sigma per axis, metres."""
    name: Any = None
    """Free text for the reader of the file; not read."""


class TargetFile(FileModel):
    """A marker lying flat on top of moving equipment."""

    name: Text
    """The target's name, also its output files' (DIR/<name>.csv, <name>_passes.csv, ...): letters,
    digits, - and _; not camera, features, qc, report, run, summary or manifest, and never another
    target's name plus _passes or _speed (names compared without case, as some file systems do)."""
    marker_id: Integer
    """Marker id in the site's dictionary."""
    marker_height: Annotated[Number, Field(ge=0, le=MAX_MARKER_HEIGHT_M)]
    """Height of the marker plane above the ground, metres."""
    marker_size: MarkerSize | None = None
    """Outer edge of the marker's black border, metres; the site's marker_size when absent."""
    kind: Literal[TARGET_KINDS] = "other"
    """What the equipment is: sets its motion limits."""
    working_width: Annotated[Number, Field(gt=0, le=MAX_WORKING_WIDTH_M)] | None = None
    """Drum or screed width, metres, for pass-count maps."""
    gps_antenna: Vector3 | None = None
    """Where the target's GNSS rover antenna sits, in the marker's own frame, metres: x to
    the marker's right, y to its top (as printed), z up out of its face; e.g. [0, -0.3,
    0.1] is 30 cm below the marker's bottom edge as printed and 10 cm above its face.
    Absent: at the marker centre. A `--gps` log's fixes are this point."""

    @field_validator("gps_antenna")
    @classmethod
    def _near_marker(cls, antenna: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if antenna is not None and not all(abs(v) <= MAX_ANTENNA_OFFSET_M for v in antenna):
            raise rule_error(f"expected each of x, y, z within {MAX_ANTENNA_OFFSET_M:g} m of the marker centre "
                             f"(metres, not millimetres), got {list(antenna)}")
        return antenna

    @field_validator("name")
    @classmethod
    def _plain_name(cls, name: str) -> str:
        if any(c in name for c in '/\\:*?"<>| ') or name.startswith("."):
            raise rule_error(f"expected a plain name usable as a file name (letters, digits, - and _), got {name!r}")
        if name.casefold() in RESERVED_TARGET_NAMES:
            raise rule_error(f"{name!r} is reserved: a run writes its own {name.casefold()}.* file")
        return name


class SiteFile(FileModel):
    """site.yaml: a monitored site (paving, any marker-surveyed area)."""

    model_config = ConfigDict(title="site.yaml")

    dictionary: Text
    """Any cv2.aruco predefined dictionary name (DICT_6X6_250, DICT_APRILTAG_36h11), or a
    dictionary file as OpenCV writes it, relative to the site file."""
    marker_size: MarkerSize
    """Outer edge of the feature markers' black border, metres."""
    frame: Literal["enu", "wgs84"] = "enu"
    """How positions are given: enu (local metres) or wgs84 (lat, lon, alt about `origin`)."""
    origin: Vector3 | None = Field(None, validate_default=True)
    """Geodetic origin of the ENU frame: [lat deg, lon deg, alt m]; required when frame is wgs84."""
    feature_markers: list[FeatureMarkerFile] = []
    """Fixed markers lying flat on the ground, surveyed."""
    targets: list[TargetFile] = []
    """Markers lying flat on top of moving equipment."""
    name: Any = None
    """Free text for the reader of the file; not read."""
    description: Any = None
    """Free text for the reader of the file; not read."""

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, name: str, info: ValidationInfo) -> str:
        check_dictionary(name, info)
        return name

    @field_validator("origin")
    @classmethod
    def _origin_of_wgs84(cls, origin: tuple[float, ...] | None, info: ValidationInfo) -> tuple[float, ...] | None:
        if info.data.get("frame") == "wgs84":
            if origin is None:
                raise rule_error("required when frame is wgs84 (lat, lon, alt of the ENU origin)")
            _check_lla(origin)
        return origin

    @model_validator(mode="after")
    def _rules(self, info: ValidationInfo) -> "SiteFile":
        size = check_dictionary(self.dictionary, info)
        wgs84 = self.frame == "wgs84"
        for i, marker in enumerate(self.feature_markers):
            check_marker_id(marker.id, self.dictionary, size, f"feature_markers[{i}].id")
            if wgs84:
                _check_lla(marker.position, f"feature_markers[{i}].position")
        for i, target in enumerate(self.targets):
            check_marker_id(target.marker_id, self.dictionary, size, f"targets[{i}].marker_id")
        self._check_unique()
        if not wgs84 and self.origin is not None:
            _check_lla(self.origin, "origin")
        return self

    def _check_unique(self) -> None:
        seen: dict[int, str] = {}
        for i, marker in enumerate(self.feature_markers):
            where = f"feature_markers[{i}]"
            if marker.id in seen:
                raise rule_error(f"marker id {marker.id} is used twice (also by {seen[marker.id]})", f"{where}.id")
            seen[marker.id] = where
        names: set[str] = set()
        for i, target in enumerate(self.targets):
            where = f"targets[{i}]"
            if target.marker_id in seen:
                raise rule_error(f"marker id {target.marker_id} is used twice (also by {seen[target.marker_id]})",
                                 f"{where}.marker_id")
            seen[target.marker_id] = where
            if target.name.casefold() in names:
                raise rule_error(f"target name {target.name!r} is used twice", f"{where}.name")
            names.add(target.name.casefold())
        for i, target in enumerate(self.targets):
            for suffix in TARGET_FILE_SUFFIXES:
                stem = target.name.casefold().removesuffix(suffix)
                if suffix and stem != target.name.casefold() and stem in names:
                    raise rule_error(f"target name {target.name!r}: its {target.name}.csv would be target "
                                     f"{stem!r}'s {stem}{suffix}.csv; rename one of them", f"targets[{i}].name")

    def to_site(self, path: Path) -> Site:
        """The estimation's Site: positions in ENU metres (converted geodetically about the
        origin for a wgs84 site), each target's marker size resolved. ConfigError (naming
        `path`) for a marker farther than MAX_SITE_EXTENT_M from the origin."""
        to_enu = _enu_converter(self.origin) if self.frame == "wgs84" else (lambda p: np.asarray(p, dtype=float))
        features = []
        for i, marker in enumerate(self.feature_markers):
            site_t_marker = to_enu(marker.position)
            distance = float(np.linalg.norm(site_t_marker))
            if distance > MAX_SITE_EXTENT_M:
                unit = "degrees (lat, lon, alt)" if self.frame == "wgs84" else "ENU metres"
                raise ConfigError(path, f"feature_markers[{i}].position: expected a marker within "
                                        f"{MAX_SITE_EXTENT_M / 1000:g} km of the origin, got {list(marker.position)} "
                                        f"({unit}), {distance / 1000:.0f} km away")
            features.append(FeatureMarker(marker.id, site_t_marker, marker.sigma))
        targets = tuple(
            Target(t.name, t.marker_id, t.marker_height, self.marker_size if t.marker_size is None else t.marker_size,
                   t.kind, t.working_width, tuple(t.gps_antenna) if t.gps_antenna is not None else (0.0, 0.0, 0.0))
            for t in self.targets
        )
        return Site(self.dictionary, self.marker_size, tuple(features), targets, self.origin)

    @classmethod
    def from_site(cls, site: Site) -> "SiteFile":
        """The file of a Site, in ENU (positions rounded to the micrometre), its values
        kept as they are (not validated again: what the Site holds is what is written)."""
        return cls.model_construct(
            dictionary=site.dictionary,
            marker_size=site.marker_size_m,
            frame="enu",
            feature_markers=[
                FeatureMarkerFile.model_construct(
                    id=m.marker_id, position=tuple(round(float(v), 6) for v in m.site_t_marker), sigma=m.sigma_m)
                for m in site.feature_markers
            ],
            targets=[
                TargetFile.model_construct(name=t.name, marker_id=t.marker_id, marker_height=t.marker_height_m,
                                           marker_size=t.marker_size_m, kind=t.kind, working_width=t.working_width_m,
                                           gps_antenna=(tuple(t.gps_antenna_m) if any(t.gps_antenna_m) else None))
                for t in site.targets
            ],
            origin=None if site.origin_lla is None else tuple(site.origin_lla),
        )


def _check_lla(lla: tuple[float, ...], field: str | None = None) -> None:
    lat, lon, alt = lla
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise rule_error(f"expected latitude in [-90, 90] and longitude in [-180, 180] degrees, got {list(lla)}", field)
    if not -1000 <= alt <= 10000:
        raise rule_error(f"expected an altitude in metres between -1000 and 10000, got {alt}", field)


def _enu_converter(origin: tuple[float, float, float]):
    import pymap3d

    lat0, lon0, alt0 = origin

    def to_enu(lla):
        return np.array(pymap3d.geodetic2enu(lla[0], lla[1], lla[2], lat0, lon0, alt0), dtype=float)

    return to_enu


def load_site(path: str | Path) -> Site:
    """site.yaml as a Site. Raises ConfigError `FILE: field: what is wrong`; warns of
    unknown fields, too few feature markers and (nearly) collinear ones."""
    path = Path(path)
    data = load_yaml_mapping(path)
    warn_unknown_fields(SiteFile, data, path)
    site = validate_file(SiteFile, data, path, context={"folder": path.parent}).to_site(path)
    _warn_geometry(path, site)
    return site


def site_to_yaml(site: Site) -> str:
    """site.yaml text of a Site (frame enu; fields in SiteFile's order, absent ones left out,
    the origin last)."""
    data = SiteFile.from_site(site).model_dump(exclude_none=True)
    if "origin" in data:  # after the markers, where every site file simulate wrote has it
        data["origin"] = data.pop("origin")
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def feature_spread(site: Site) -> tuple[float, float]:
    """Standard deviations (m) of the feature markers' ground positions along their
    two principal axes: the second is ~0 when they are collinear."""
    if len(site.feature_markers) < 2:
        return 0.0, 0.0
    xy = np.array([m.site_t_marker[:2] for m in site.feature_markers])
    singular = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False) / math.sqrt(len(xy))
    return float(singular[0]), float(singular[1]) if len(singular) > 1 else 0.0


def _warn_geometry(path: Path, site: Site) -> None:
    count = len(site.feature_markers)
    if count < 4:
        warn(f"{path}: {count} feature marker(s); the per-frame PnP method needs at least 4 in view")
        return
    major, minor = feature_spread(site)
    if minor < max(0.5 * site.marker_size_m, 0.05 * major):
        warn(
            f"{path}: the feature markers are (nearly) collinear (spread {major:.2f} m by {minor:.2f} m);"
            " the paving paper requires a good spread on two axes"
        )
