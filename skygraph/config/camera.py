"""camera.yaml: a calibrated camera, as OpenCV's FileStorage writes it.

`CameraFile` is the one definition of the file's fields (`../shared/CONTRACT.md`):
`load_camera` reads the file node by node (never through FileNode.mat(), which
aborts the process on some mangled matrices instead of raising) into plain
values, checks them through the model and gives the estimation's
`CameraModel`; `save_camera` writes one with cv2.FileStorage. Other fields an
OpenCV tool may have written (nr_of_frames, ...) are left alone.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
from pydantic import BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from skygraph.config.files import (
    FileModel, Integer, item_model, refuse_duplicate_keys, require_file, rule_error, validate_file,
)
from skygraph.errors import ConfigError
from skygraph.frontend.types import CameraModel

#: A focal length (fx, fy) a real camera.yaml can hold, pixels: below 1 px a pixel sees
#: more than 90 degrees; beyond 1e6 px a 4000-pixel image spans 0.2 degrees, a telescope.
FOCAL_RANGE_PX = (1.0, 1e6)
#: How far outside the image the principal point (cx, cy) may lie, in image widths
#: (heights): a crop moves it off-centre, never half an image beyond the edge.
PRINCIPAL_POINT_MARGIN = 0.5

NOT_FILESTORAGE = "not an OpenCV FileStorage file (expected %YAML:1.0 with camera_matrix)"


def _positive_integer(value: Any) -> int:
    # FileStorage reads every number as a float (FileNode.real()): 640.0 is a whole number.
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and float(value).is_integer()):
        raise rule_error(f"expected a positive integer, got {value!r}")
    return int(value)


#: A whole number of pixels > 0.
PixelCount = Annotated[int, Field(gt=0), BeforeValidator(_positive_integer)]

#: camera.yaml's names of the lens models (as ROS's camera_info, Kalibr and OpenCV
#: call them) -> CameraModel.distortion_model.
DISTORTION_MODEL_NAMES = {"plumb_bob": "plumb_bob", "radtan": "plumb_bob",
                          "equidistant": "equidistant", "fisheye": "equidistant"}


def _distortion_model(value: Any) -> str:
    name = value.strip().lower() if isinstance(value, str) else value
    if name not in DISTORTION_MODEL_NAMES:
        raise rule_error(f"expected one of {', '.join(DISTORTION_MODEL_NAMES)}, got {value!r}")
    return DISTORTION_MODEL_NAMES[name]


#: A lens model's name, as CameraModel.distortion_model (plumb_bob or equidistant).
DistortionModel = Annotated[str, BeforeValidator(_distortion_model),
                            Field(json_schema_extra={"enum": list(DISTORTION_MODEL_NAMES)})]


class OpenCvMatrix(FileModel):
    """An `!!opencv-matrix`: rows x cols numbers, row by row."""

    rows: Annotated[Integer, Field(ge=1)]
    cols: Annotated[Integer, Field(ge=1)]
    dt: Any = None
    """OpenCV's element type (d: 64-bit float); not read, every element is read as a float."""
    data: list[Annotated[float, Field(strict=True)]]
    """The elements, row by row: rows x cols numbers."""

    @model_validator(mode="wrap")
    @classmethod
    def _one_message(cls, data: Any, handler):
        # Whatever is wrong inside a matrix, the user is told what one looks like.
        try:
            matrix = handler(data)
        except ValidationError:
            matrix = None
        if matrix is None or len(matrix.data) != matrix.rows * matrix.cols:
            raise rule_error("expected an !!opencv-matrix whose rows x cols match its data")
        return matrix

    def array(self) -> np.ndarray:
        return np.array(self.data, dtype=np.float64).reshape(self.rows, self.cols)


class CameraFile(FileModel):
    """camera.yaml: OpenCV FileStorage (%YAML:1.0), as cv2.FileStorage writes it."""

    model_config = ConfigDict(title="camera.yaml")

    image_width: PixelCount
    """Image width, pixels."""
    image_height: PixelCount
    """Image height, pixels."""
    camera_matrix: OpenCvMatrix
    """3x3 intrinsics K, pixels: [fx, s, cx, 0, fy, cy, 0, 0, 1] (fx, fy > 0)."""
    distortion_coefficients: OpenCvMatrix
    """OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6 ...]], at least 4 (1xN or Nx1); for
    distortion_model equidistant, cv2.fisheye's k1 k2 k3 k4, exactly 4."""
    distortion_model: DistortionModel = "plumb_bob"
    """The lens model: plumb_bob (the default; also radtan), OpenCV's radial-tangential
    model of cv2.calibrateCamera; equidistant (also fisheye), OpenCV's fisheye model of
    cv2.fisheye.calibrate (Kalibr's pinhole-equi, ROS's equidistant)."""
    rms: Annotated[float, Field(strict=True, ge=0, allow_inf_nan=False)] | None = None
    """Calibration RMS reprojection error, pixels (>= 0)."""
    readout_time_s: Annotated[float, Field(strict=True, ge=0, lt=1, allow_inf_nan=False)] = 0.0
    """Rolling-shutter readout, seconds (0 to 1; 0, the default, is a global shutter):
    the time from the exposure of the image's first row to its last, row r exposed
    r / image_height x readout_time_s after the frame's time. Kalibr's `line_delay`
    is readout_time_s / image_height."""

    @model_validator(mode="after")
    def _rules(self) -> "CameraFile":
        shape = (self.camera_matrix.rows, self.camera_matrix.cols)
        if shape != (3, 3):
            raise rule_error(f"expected a 3x3 matrix, got {shape}", "camera_matrix")
        if self.distortion_model == "equidistant" and len(self.distortion_coefficients.data) != 4:
            raise rule_error(f"expected 4 numbers (k1 k2 k3 k4) for distortion_model equidistant, got "
                             f"{len(self.distortion_coefficients.data)}", "distortion_coefficients")
        if len(self.distortion_coefficients.data) < 4:
            raise rule_error("expected at least 4 numbers (k1 k2 p1 p2 [k3 ...])", "distortion_coefficients")
        for name in ("camera_matrix", "distortion_coefficients"):
            if not all(math.isfinite(v) for v in getattr(self, name).data):
                raise rule_error("expected finite numbers, got inf or nan", name)
        K = self.camera_matrix.array()
        for name, value in (("fx", K[0, 0]), ("fy", K[1, 1])):
            if not FOCAL_RANGE_PX[0] <= value <= FOCAL_RANGE_PX[1]:
                raise rule_error(f"{name}: expected a focal length of {FOCAL_RANGE_PX[0]:g} to {FOCAL_RANGE_PX[1]:g} "
                                 f"pixels, got {value:g}", "camera_matrix")
        for name, value, extent in (("cx", K[0, 2], self.image_width), ("cy", K[1, 2], self.image_height)):
            lower, upper = -PRINCIPAL_POINT_MARGIN * extent, (1 + PRINCIPAL_POINT_MARGIN) * extent
            if not lower <= value <= upper:
                raise rule_error(f"{name}: expected a principal point within half an image of the "
                                 f"{extent}-pixel image ({lower:g} to {upper:g}), got {value:g}", "camera_matrix")
        return self

    def to_camera(self) -> CameraModel:
        """The estimation's CameraModel (ValueError if K is not a camera matrix or not finite)."""
        return CameraModel(self.image_width, self.image_height, self.camera_matrix.array(),
                           self.distortion_coefficients.array().ravel(), self.rms, self.readout_time_s,
                           distortion_model=self.distortion_model)


def load_camera(path: str | Path) -> CameraModel:
    """camera.yaml as a CameraModel. Raises ConfigError `FILE: field: what is wrong`."""
    path = Path(path)
    require_file(path)
    data = read_filestorage_fields(path, CameraFile)
    missing = [name for name, field in CameraFile.model_fields.items() if field.is_required() and name not in data]
    if missing:
        raise ConfigError(path, f"missing {', '.join(missing)}")
    camera = validate_file(CameraFile, data, path)
    try:
        return camera.to_camera()
    except ValueError as exc:
        raise ConfigError(path, str(exc)) from None


def read_filestorage_fields(path: Path, model: type[FileModel]) -> dict[str, Any]:
    """The top-level fields of a FileStorage file that `model` defines, as plain values
    (a number as FileNode.real() reads it, text, or a matrix's mapping), absent ones
    left out. ConfigError if the file is no FileStorage mapping."""
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV's parser raises SystemError on binary junk
        raise ConfigError(path, NOT_FILESTORAGE) from None
    if not storage.isOpened():
        raise ConfigError(path, NOT_FILESTORAGE)
    try:
        if not storage.root().isMap():
            raise ConfigError(path, "expected a mapping of camera fields (image_width, image_height, camera_matrix, "
                                    "distortion_coefficients), got a list or a single value")
        refuse_duplicate_keys(path, storage.root().keys())
        values = {}
        for name, field in model.model_fields.items():
            node = storage.getNode(name)
            if node.empty():
                continue
            if name == "rms":  # informational: read as OpenCV reads a number (0 for text)
                values[name] = node.real()
            elif item_model(field) is OpenCvMatrix:
                if node.isMap():
                    refuse_duplicate_keys(path, node.keys(), where=name)
                values[name] = _matrix(node)
            else:
                values[name] = _scalar(node)
    finally:
        storage.release()
    return values


def _scalar(node) -> Any:
    """A number as FileNode.real() reads it, else the node's text ('' for a list or a mapping)."""
    return node.real() if node.isInt() or node.isReal() else node.string()


def _matrix(node) -> Any:
    """An !!opencv-matrix's rows, cols and data as plain values (never FileNode.mat());
    a node that is no mapping as a scalar."""
    if not node.isMap():
        return _scalar(node)
    matrix: dict[str, Any] = {}
    for key in ("rows", "cols"):
        item = node.getNode(key)
        if not item.empty():
            matrix[key] = int(item.real()) if item.isInt() else _scalar(item)
    data = node.getNode("data")
    if data.isSeq():
        matrix["data"] = [_scalar(data.at(i)) for i in range(data.size())]
    elif not data.empty():
        matrix["data"] = _scalar(data)
    return matrix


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
    if camera.readout_time_s:
        storage.write("readout_time_s", float(camera.readout_time_s))
    if camera.is_fisheye:  # plumb_bob, the default, is left unsaid (files as OpenCV's samples write them)
        storage.write("distortion_model", "equidistant")
    storage.release()
    tmp.replace(path)
