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
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import cv2

from skygraph.frontend.markers import normalise_overrides
from skygraph.config import load_yaml_mapping, require_file
from skygraph.errors import ConfigError, warn

#: Keys in OpenCV's sample detector_params.yml that DetectorParameters no longer
#: has; readDetectorParameters skips them silently, we say so.
OPENCV_SAMPLE_EXTRAS = frozenset({"adaptiveThreshWinSize", "minMarkerDistance", "cameraMotionSpeed", "useGlobalThreshold"})


def load_detector_config(path: str | Path) -> dict[str, bool | int | float]:
    """DetectorParameters overrides from a file, checked by name and type.

    Raises ConfigError naming the file and the bad field.
    """
    path = Path(path)
    require_file(path)
    raw = _read_filestorage(path) if _is_filestorage(path) else load_yaml_mapping(path)
    extras = sorted(str(k) for k in raw if k in OPENCV_SAMPLE_EXTRAS)
    if extras:
        warn(f"{path}: ignoring {', '.join(extras)} (not DetectorParameters fields; OpenCV ignores them too)")
    wanted = {str(k): v for k, v in raw.items() if k not in OPENCV_SAMPLE_EXTRAS}
    try:
        overrides = normalise_overrides(wanted)
    except ValueError as exc:
        raise ConfigError(path, str(exc)) from None
    for name, value in overrides.items():
        # DetectorParameters holds C ints: OpenCV would refuse a larger one without naming it.
        if isinstance(value, int) and not isinstance(value, bool) and not -2**31 <= value < 2**31:
            raise ConfigError(path, f"{name}: expected an integer that fits a C int (|value| < 2^31), got {value}")
    return overrides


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
        for name in root.keys():
            node = root.getNode(name)
            if node.isInt():
                values[name] = int(node.real())
            elif node.isReal():
                values[name] = float(node.real())
            elif node.isString():
                values[name] = node.string()
            else:
                kind = "a list" if node.isSeq() else "a mapping" if node.isMap() else "an empty value"
                raise ConfigError(path, f"{name}: expected a number, got {kind}")
    finally:
        storage.release()
    if not values:
        raise ConfigError(path, "no detector parameters in the file (expected name: value lines)")
    return values
