"""Loading and validating camera.yaml, site.yaml and vehicle.yaml.

One source of truth for the file formats of `../shared/CONTRACT.md`: every
field is read by `_Fields`, which names the file and the field in its error.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from skygraph.frontend.dictionaries import load_dictionary
from skygraph.frontend.types import CameraModel, FeatureMarker, Site, Target, Vehicle
from skygraph.errors import ConfigError, warn

DEFAULT_SURVEY_SIGMA_M = 0.05


# ---------------------------------------------------------------------------
# camera.yaml (OpenCV FileStorage)


def load_camera(path: str | Path) -> CameraModel:
    path = Path(path)
    require_file(path)
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV's parser raises SystemError on binary junk
        raise ConfigError(path, "not an OpenCV FileStorage file (expected %YAML:1.0 with camera_matrix)") from None
    if not storage.isOpened():
        raise ConfigError(path, "not an OpenCV FileStorage file (expected %YAML:1.0 with camera_matrix)")
    try:
        if not storage.root().isMap():
            raise ConfigError(path, "expected a mapping of camera fields (image_width, image_height, camera_matrix, "
                                    "distortion_coefficients), got a list or a single value")

        def node(name: str):
            n = storage.getNode(name)
            return None if n.empty() else n

        def matrix(name: str) -> np.ndarray | None:
            # Read field by field rather than by FileNode.mat(), which on some mangled
            # matrices aborts the whole process instead of raising cv2.error.
            wrong = ConfigError(path, f"{name}: expected an !!opencv-matrix whose rows x cols match its data")
            n = node(name)
            if n is None or not n.isMap():
                raise wrong
            rows, cols, data = n.getNode("rows"), n.getNode("cols"), n.getNode("data")
            if not (rows.isInt() and cols.isInt() and data.isSeq()):
                raise wrong
            shape = (int(rows.real()), int(cols.real()))
            if shape[0] < 1 or shape[1] < 1 or data.size() != shape[0] * shape[1]:
                raise wrong
            items = [data.at(i) for i in range(data.size())]
            if not all(item.isInt() or item.isReal() for item in items):
                raise wrong
            return np.array([item.real() for item in items], dtype=np.float64).reshape(shape)

        missing = [n for n in ("image_width", "image_height", "camera_matrix", "distortion_coefficients") if node(n) is None]
        if missing:
            raise ConfigError(path, f"missing {', '.join(missing)}")
        for name in ("image_width", "image_height"):
            if not node(name).isInt() and not node(name).isReal():
                raise ConfigError(path, f"{name}: expected a positive integer, got {node(name).string()!r}")
        width, height = node("image_width").real(), node("image_height").real()
        K = matrix("camera_matrix")
        dist = matrix("distortion_coefficients")
        rms = node("rms").real() if node("rms") is not None else None
    finally:
        storage.release()
    if K is None or K.shape != (3, 3):
        raise ConfigError(path, f"camera_matrix: expected a 3x3 matrix, got {None if K is None else K.shape}")
    if dist is None or dist.size < 4:
        raise ConfigError(path, "distortion_coefficients: expected at least 4 numbers (k1 k2 p1 p2 [k3 ...])")
    for name, value in (("image_width", width), ("image_height", height)):
        if not (value > 0 and float(value).is_integer()):
            raise ConfigError(path, f"{name}: expected a positive integer, got {value}")
    try:
        return CameraModel(int(width), int(height), K, dist.ravel(), rms)
    except ValueError as exc:
        raise ConfigError(path, str(exc)) from None


def save_camera(path: str | Path, camera: CameraModel, comment: str | None = None) -> None:
    """Write camera.yaml as cv2.FileStorage does, atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.yaml")
    storage = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    if comment:
        storage.writeComment(comment)
    storage.write("image_width", int(camera.width_px))
    storage.write("image_height", int(camera.height_px))
    storage.write("camera_matrix", np.asarray(camera.camera_matrix, dtype=np.float64))
    storage.write("distortion_coefficients", np.asarray(camera.dist_coeffs, dtype=np.float64).reshape(1, -1))
    if camera.rms_px is not None:
        storage.write("rms", float(camera.rms_px))
    storage.release()
    tmp.replace(path)


# ---------------------------------------------------------------------------
# YAML helpers


def require_file(path: Path) -> None:
    if not path.exists():
        raise ConfigError(path, "no such file")
    if not path.is_file():
        raise ConfigError(path, "not a file")


def load_yaml_mapping(path: Path) -> dict:
    require_file(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(path, "not a text file (expected YAML)") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "invalid syntax"
        raise ConfigError(path, f"malformed YAML{where}: {problem}") from None
    if data is None:
        raise ConfigError(path, "empty file (expected a YAML mapping)")
    if not isinstance(data, dict):
        raise ConfigError(path, f"expected a YAML mapping of fields, got {type(data).__name__}")
    return data


class _Fields:
    """Typed access to one YAML mapping, with errors that name file and field."""

    def __init__(self, path: Path, data: Any, where: str = ""):
        self.path, self.where = path, where
        if not isinstance(data, dict):
            raise ConfigError(path, f"{where or 'file'}: expected a mapping, got {_show(data)}")
        self.data = data

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, message: str):
        raise ConfigError(self.path, f"{self._name(key)}: {message}")

    def has(self, key: str) -> bool:
        return self.data.get(key) is not None

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data or self.data[key] is None:
            if default is ...:
                self.fail(key, "missing (required)")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = ..., *, positive=False, non_negative=False,
               maximum: float | None = None) -> float:
        """A finite number; `maximum` (inclusive) refuses absurd values, such as a
        marker size in millimetres where metres are meant."""
        value = self.raw(key, default)
        if value is default and default is not ...:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"expected a number, got {_show(value)}")
        if not math.isfinite(value):
            self.fail(key, f"expected a finite number, got {value}")
        if positive and not value > 0:
            self.fail(key, f"expected a positive number, got {value}")
        if non_negative and value < 0:
            self.fail(key, f"expected a number >= 0, got {value}")
        if maximum is not None and value > maximum:
            self.fail(key, f"expected at most {maximum:g} (metres), got {value:g}")
        return float(value)

    def integer(self, key: str, default: Any = ..., *, non_negative=True) -> int:
        value = self.raw(key, default)
        if value is default and default is not ...:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"expected an integer, got {_show(value)}")
        if non_negative and value < 0:
            self.fail(key, f"expected an integer >= 0, got {value}")
        return int(value)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if value is default and default is not ...:
            return value
        if not isinstance(value, str) or not value.strip():
            self.fail(key, f"expected a text value, got {_show(value)}")
        if choices and value not in choices:
            self.fail(key, f"expected one of {', '.join(choices)}, got {value!r}")
        return value

    def vector(self, key: str, length: int, default: Any = ...) -> tuple[float, ...]:
        value = self.raw(key, default)
        if value is default and default is not ...:
            return value
        if not isinstance(value, (list, tuple)) or len(value) != length:
            self.fail(key, f"expected a list of {length} numbers, got {_show(value)}")
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                self.fail(key, f"expected {length} finite numbers, got {_show(value)}")
        return tuple(float(v) for v in value)

    def items(self, key: str) -> list["_Fields"]:
        value = self.raw(key, [])
        if not isinstance(value, list):
            self.fail(key, f"expected a list, got {_show(value)}")
        return [_Fields(self.path, item, f"{self._name(key)}[{i}]") for i, item in enumerate(value)]

    def unknown(self, allowed: set[str]) -> None:
        extra = sorted(str(k) for k in self.data if k not in allowed)
        if extra:
            warn(f"{self.path}: {self.where or 'file'}: ignoring unknown field(s) {', '.join(extra)}")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_dictionary(fields: _Fields, key: str = "dictionary") -> tuple[str, int]:
    """(the dictionary's name, how many markers it has)."""
    name = fields.string(key)
    try:
        dictionary = load_dictionary(name, fields.path.parent)
    except ValueError as exc:
        fields.fail(key, str(exc))
    return name, int(dictionary.bytesList.shape[0])


def _marker_id(fields: _Fields, key: str, dictionary: str, size: int) -> int:
    marker_id = fields.integer(key)
    if marker_id >= size:
        fields.fail(key, f"expected a marker id of {dictionary}, 0 to {size - 1}, got {marker_id}")
    return marker_id


#: Largest marker side, target height, working width and survey sigma a site may state,
#: metres: beyond these a value is a unit mistake (millimetres for metres), not a site.
MAX_MARKER_SIZE_M = 10.0
MAX_MARKER_HEIGHT_M = 100.0
MAX_WORKING_WIDTH_M = 50.0
MAX_SURVEY_SIGMA_M = 100.0
#: Farthest a marker may lie from the ENU origin (m): a site is local, and a WGS84
#: position typed in metres (or swapped latitude and longitude) lands thousands of km away.
MAX_SITE_EXTENT_M = 100_000.0


# ---------------------------------------------------------------------------
# site.yaml


_SITE_FIELDS = {"dictionary", "marker_size", "frame", "origin", "feature_markers", "targets", "name", "description"}
_FEATURE_FIELDS = {"id", "position", "sigma", "name"}
_TARGET_FIELDS = {"name", "marker_id", "marker_height", "kind", "working_width", "marker_size"}


def load_site(path: str | Path) -> Site:
    path = Path(path)
    top = _Fields(path, load_yaml_mapping(path))
    top.unknown(_SITE_FIELDS)
    dictionary, dictionary_size = _check_dictionary(top)
    marker_size = top.number("marker_size", positive=True, maximum=MAX_MARKER_SIZE_M)
    frame = top.string("frame", "enu", choices=("enu", "wgs84"))
    origin = top.vector("origin", 3, None)
    if frame == "wgs84":
        if origin is None:
            top.fail("origin", "required when frame is wgs84 (lat, lon, alt of the ENU origin)")
        _check_lla(top, "origin", origin)

    to_enu = _enu_converter(origin) if frame == "wgs84" else (lambda p: np.asarray(p, dtype=float))

    features: list[FeatureMarker] = []
    for item in top.items("feature_markers"):
        item.unknown(_FEATURE_FIELDS)
        marker_id = _marker_id(item, "id", dictionary, dictionary_size)
        position = item.vector("position", 3)
        if frame == "wgs84":
            _check_lla(item, "position", position)
        sigma = item.number("sigma", DEFAULT_SURVEY_SIGMA_M, positive=True, maximum=MAX_SURVEY_SIGMA_M)
        site_t_marker = to_enu(position)
        distance = float(np.linalg.norm(site_t_marker))
        if distance > MAX_SITE_EXTENT_M:
            unit = "degrees (lat, lon, alt)" if frame == "wgs84" else "ENU metres"
            item.fail("position", f"expected a marker within {MAX_SITE_EXTENT_M / 1000:g} km of the origin, got "
                                  f"{list(position)} ({unit}), {distance / 1000:.0f} km away")
        features.append(FeatureMarker(marker_id, site_t_marker, sigma))

    targets: list[Target] = []
    for item in top.items("targets"):
        item.unknown(_TARGET_FIELDS)
        try:
            targets.append(
                Target(
                    name=_target_name(item),
                    marker_id=_marker_id(item, "marker_id", dictionary, dictionary_size),
                    marker_height_m=item.number("marker_height", non_negative=True, maximum=MAX_MARKER_HEIGHT_M),
                    marker_size_m=item.number("marker_size", marker_size, positive=True, maximum=MAX_MARKER_SIZE_M),
                    kind=item.string("kind", "other", choices=("roller", "paver", "vehicle", "other")),
                    working_width_m=item.number("working_width", None, positive=True, maximum=MAX_WORKING_WIDTH_M),
                )
            )
        except ValueError as exc:
            raise ConfigError(path, f"{item.where}: {exc}") from None

    _check_unique_ids(path, features, targets)
    if frame == "enu" and origin is not None:
        _check_lla(top, "origin", origin)
    site = Site(dictionary, marker_size, tuple(features), tuple(targets), origin)
    _warn_geometry(path, site)
    return site


def _target_name(item: _Fields) -> str:
    name = item.string("name")
    if any(c in name for c in '/\\:*?"<>| ') or name.startswith("."):
        item.fail("name", f"expected a plain name usable as a file name (letters, digits, - and _), got {name!r}")
    if name == "camera":
        item.fail("name", "'camera' is reserved for the camera's own output file")
    return name


def _check_lla(fields: _Fields, key: str, lla: tuple[float, ...]) -> None:
    lat, lon, alt = lla
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        fields.fail(key, f"expected latitude in [-90, 90] and longitude in [-180, 180] degrees, got {list(lla)}")
    if not -1000 <= alt <= 10000:
        fields.fail(key, f"expected an altitude in metres between -1000 and 10000, got {alt}")


def _enu_converter(origin: tuple[float, float, float]):
    import pymap3d

    lat0, lon0, alt0 = origin

    def to_enu(lla):
        return np.array(pymap3d.geodetic2enu(lla[0], lla[1], lla[2], lat0, lon0, alt0), dtype=float)

    return to_enu


def _check_unique_ids(path: Path, features: list[FeatureMarker], targets: list[Target]) -> None:
    seen: dict[int, str] = {}
    for i, marker in enumerate(features):
        where = f"feature_markers[{i}]"
        if marker.marker_id in seen:
            raise ConfigError(path, f"{where}.id: marker id {marker.marker_id} is used twice (also by {seen[marker.marker_id]})")
        seen[marker.marker_id] = where
    names: set[str] = set()
    for i, target in enumerate(targets):
        where = f"targets[{i}]"
        if target.marker_id in seen:
            raise ConfigError(path, f"{where}.marker_id: marker id {target.marker_id} is used twice (also by {seen[target.marker_id]})")
        seen[target.marker_id] = where
        if target.name in names:
            raise ConfigError(path, f"{where}.name: target name {target.name!r} is used twice")
        names.add(target.name)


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


# ---------------------------------------------------------------------------
# vehicle.yaml

_VEHICLE_FIELDS = {"dictionary", "marker_id", "marker_size", "marker_height", "length", "width",
                   "rear_overhang", "marker_offset", "marker_yaw_deg", "name"}


def load_vehicle(path: str | Path) -> Vehicle:
    path = Path(path)
    f = _Fields(path, load_yaml_mapping(path))
    f.unknown(_VEHICLE_FIELDS)
    dictionary, dictionary_size = _check_dictionary(f)
    # Bounds of any road vehicle, metres: beyond them a value is a unit mistake.
    vehicle = Vehicle(
        dictionary=dictionary,
        marker_id=_marker_id(f, "marker_id", dictionary, dictionary_size),
        marker_size_m=f.number("marker_size", positive=True, maximum=5.0),
        marker_height_m=f.number("marker_height", non_negative=True, maximum=10.0),
        length_m=f.number("length", positive=True, maximum=30.0),
        width_m=f.number("width", positive=True, maximum=10.0),
        rear_overhang_m=f.number("rear_overhang", non_negative=True),
        marker_offset_m=f.vector("marker_offset", 2),
        marker_yaw_deg=f.number("marker_yaw_deg", 0.0),
    )
    if vehicle.rear_overhang_m >= vehicle.length_m:
        f.fail("rear_overhang", f"expected less than the length ({vehicle.length_m} m), got {vehicle.rear_overhang_m}")
    x, y = vehicle.marker_offset_m
    front = vehicle.length_m - vehicle.rear_overhang_m
    if not (-vehicle.rear_overhang_m <= x <= front and abs(y) <= vehicle.width_m / 2):
        f.fail("marker_offset", f"the marker centre {[x, y]} lies outside the car's footprint "
               f"(x in [{-vehicle.rear_overhang_m}, {front}], |y| <= {vehicle.width_m / 2})")
    return vehicle


# ---------------------------------------------------------------------------
# writing (the simulator and tests write the same formats)


def site_to_yaml(site: Site) -> str:
    data = {
        "dictionary": site.dictionary,
        "marker_size": site.marker_size_m,
        "frame": "enu",
        "feature_markers": [
            {"id": m.marker_id, "position": [round(float(v), 6) for v in m.site_t_marker], "sigma": m.sigma_m}
            for m in site.feature_markers
        ],
        "targets": [
            {k: v for k, v in {
                "name": t.name, "marker_id": t.marker_id, "marker_height": t.marker_height_m,
                "marker_size": t.marker_size_m, "kind": t.kind, "working_width": t.working_width_m,
            }.items() if v is not None}
            for t in site.targets
        ],
    }
    if site.origin_lla is not None:
        data["origin"] = list(site.origin_lla)
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def vehicle_to_yaml(vehicle: Vehicle) -> str:
    data = {
        "dictionary": vehicle.dictionary, "marker_id": vehicle.marker_id, "marker_size": vehicle.marker_size_m,
        "marker_height": vehicle.marker_height_m, "length": vehicle.length_m, "width": vehicle.width_m,
        "rear_overhang": vehicle.rear_overhang_m, "marker_offset": list(vehicle.marker_offset_m),
        "marker_yaw_deg": vehicle.marker_yaw_deg,
    }
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
