"""Reading a marker detector parameters file (`skygraph detect --params`).

Two forms, both `{OpenCV DetectorParameters name: value}`:

- OpenCV's own FileStorage (`%YAML:1.0` or XML), as `writeDetectorParameters`
  writes it and `readDetectorParameters` reads it, e.g. opencv_contrib's
  samples/detector_params.yml;
- plain YAML, e.g. `minMarkerPerimeterRate: 0.01` or `cornerRefinementMethod: subpix`.

The names reach everything the paving paper's Appendix A tunes: minimum marker
size (minMarkerPerimeterRate), thresholding (adaptiveThreshWinSizeMin/Max/Step,
adaptiveThreshConstant) and corner refinement (cornerRefinementMethod,
cornerRefinementWinSize, relativeCornerRefinmentWinSize).

The fields are OpenCV's: `DetectorFile` is built from the installed
DetectorParameters (skygraph.frontend.markers.PARAMETER_TYPES), one field each with its
type and OpenCV's default; names and types are checked as the detector checks
them (skygraph.frontend.markers.normalise_overrides), and integers must fit a C int.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal

import cv2
from pydantic import AfterValidator, ConfigDict, Field, WithJsonSchema, create_model

from skygraph.config.files import (
    FileModel, key_line, load_yaml_mapping, quoted_key, refuse_duplicate_keys, require_file, rule_error, validate_file,
)
from skygraph.errors import ConfigError, warn
from skygraph.frontend.markers import DEFAULT_OVERRIDES, PARAMETER_TYPES, REFINE_METHODS, normalise_overrides

#: Keys in OpenCV's sample detector_params.yml that DetectorParameters no longer
#: has; readDetectorParameters skips them silently, we say so.
OPENCV_SAMPLE_EXTRAS = frozenset({"adaptiveThreshWinSize", "minMarkerDistance", "cameraMotionSpeed", "useGlobalThreshold"})


def _fits_c_int(value: int) -> int:
    # DetectorParameters holds C ints: OpenCV would refuse a larger one without naming it.
    if not -2**31 <= value < 2**31:
        raise rule_error(f"expected an integer that fits a C int (|value| < 2^31), got {value}")
    return value


#: An integer DetectorParameters field.
CInt = Annotated[int, AfterValidator(_fits_c_int),
                 WithJsonSchema({"type": "integer", "minimum": -2**31, "maximum": 2**31 - 1})]
#: cornerRefinementMethod: by name (subpix, CORNER_REFINE_SUBPIX) or by number.
RefineMethod = Literal[(*REFINE_METHODS, *(f"CORNER_REFINE_{name.upper()}" for name in REFINE_METHODS),
                        *sorted(set(REFINE_METHODS.values())))]


def _field(name: str, kind: type) -> tuple[Any, Any]:
    default = getattr(cv2.aruco.DetectorParameters(), name)
    ours = f"; skygraph's default {DEFAULT_OVERRIDES[name]!r}" if name in DEFAULT_OVERRIDES else ""
    description = f"cv2.aruco.DetectorParameters.{name} (OpenCV's default {default!r}{ours})."
    if name == "cornerRefinementMethod":
        annotation = RefineMethod
    else:
        # A true/false field also takes 1/0, as the detector reads it.
        annotation = {bool: bool | Literal[0, 1], int: CInt}.get(kind, Annotated[float, Field(allow_inf_nan=False)])
    # Absent unless given; null is no value of a DetectorParameters field.
    return annotation, Field(None, description=description, json_schema_extra=_without_default)


def _without_default(schema: dict) -> None:
    schema.pop("default", None)


class _DetectorFileBase(FileModel):
    model_config = ConfigDict(title="detector.yaml", extra="forbid")


#: detector.yaml: every DetectorParameters field, optional.
DetectorFile: type[FileModel] = create_model(
    "DetectorFile", __base__=_DetectorFileBase, __module__=__name__,
    __doc__="detector.yaml: cv2.aruco.DetectorParameters overrides, by OpenCV's names.",
    **{name: _field(name, kind) for name, kind in PARAMETER_TYPES.items()},
)


def load_detector_config(path: str | Path) -> dict[str, bool | int | float]:
    """DetectorParameters overrides from a file, checked by name and type, in the file's order.

    Raises ConfigError naming the file and the bad field.
    """
    path = Path(path)
    require_file(path)
    raw = _read_filestorage(path) if _is_filestorage(path) else load_yaml_mapping(path)
    extras = sorted(str(k) for k in raw if k in OPENCV_SAMPLE_EXTRAS)
    if extras:
        warn(f"{path}: ignoring {', '.join(extras)} (not DetectorParameters fields; OpenCV ignores them too)")
    for key in raw:
        if quoted_key(key) != key:
            # Not a name, so not one of OpenCV's: most likely not a detector file at all.
            line = key_line(path, key) if isinstance(key, str) else None
            at = f"line {line}: " if line else ""
            raise ConfigError(path, f"{at}expected OpenCV DetectorParameters names as keys (e.g. "
                                    f"minMarkerPerimeterRate), got {quoted_key(key)}: not a detector parameters file?")
    wanted = {str(k): v for k, v in raw.items() if k not in OPENCV_SAMPLE_EXTRAS}
    try:
        overrides = normalise_overrides(wanted)
    except ValueError as exc:
        raise ConfigError(path, str(exc)) from None
    checked = validate_file(DetectorFile, overrides, path)
    return {name: getattr(checked, name) for name in overrides}


def _is_filestorage(path: Path) -> bool:
    with path.open("rb") as handle:
        head = handle.read(64).lstrip(b"\xef\xbb\xbf \t\r\n")
    # "%YAML:1.0" is OpenCV's own header (PyYAML rejects it); XML is FileStorage's other text form.
    return head.startswith(b"%YAML:") or head.startswith(b"<?xml")


def _parse_error(exc: BaseException) -> str:
    text = str(exc.__cause__ or exc.__context__ or exc).strip()
    # "... in function '/path/file.yml(2): Missing , between the elements'"
    where = re.search(r"\((\d+)\): (.+?)'?$", text)
    if where:
        return f"line {where.group(1)}: {where.group(2)}"
    return text.splitlines()[-1] if text else "unreadable"


def _read_filestorage(path: Path) -> dict[str, Any]:
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the parser's cv2.error arrives wrapped in a SystemError
        raise ConfigError(path, f"malformed OpenCV FileStorage file: {_parse_error(exc)}") from None
    if not storage.isOpened():
        raise ConfigError(path, "not an OpenCV FileStorage file")
    try:
        root = storage.root()
        values: dict[str, Any] = {}
        if root.isMap():
            refuse_duplicate_keys(path, root.keys())
        # A header alone leaves no mapping at the root (FileNode.keys() would assert).
        for name in root.keys() if root.isMap() else ():
            node = root.getNode(name)
            if node.isInt():
                values[name] = int(node.real())
            elif node.isReal():
                values[name] = float(node.real())
            elif node.isString():
                values[name] = node.string()
            else:
                kind = "a list" if node.isSeq() else "a mapping" if node.isMap() else "an empty value"
                raise ConfigError(path, f"{quoted_key(name)}: expected a number, got {kind}")
    finally:
        storage.release()
    if not values:
        raise ConfigError(path, "no detector parameters in the file (expected name: value lines)")
    return values
