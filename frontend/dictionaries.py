"""ArUco and AprilTag dictionaries by name, or from a file as OpenCV writes it."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np

#: Every cv2.aruco predefined dictionary, by its OpenCV name (DICT_6X6_250, DICT_APRILTAG_36h11, ...).
PREDEFINED: dict[str, int] = {
    name: getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name), int)
}

#: AprilTag families and the name pupil-apriltags knows them by.
APRILTAG_FAMILIES: dict[str, str] = {
    "DICT_APRILTAG_16h5": "tag16h5",
    "DICT_APRILTAG_25h9": "tag25h9",
    "DICT_APRILTAG_36h10": "tag36h10",
    "DICT_APRILTAG_36h11": "tag36h11",
}


def is_dictionary_name(name: str) -> bool:
    return name in PREDEFINED


class DictionaryFileError(ValueError):
    """A dictionary file that cannot be read as one: `path` the file, `reason` what is wrong."""

    def __init__(self, path: Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


#: The most markers and bits per side a dictionary file may declare (OpenCV's own
#: dictionaries have at most 2320 markers of 7x7 bits).
MAX_FILE_MARKERS = 100_000
MAX_FILE_MARKER_BITS = 16


def load_dictionary(name_or_path: str, base_dir: Path | None = None) -> cv2.aruco.Dictionary:
    """A predefined dictionary by name, or a dictionary file as OpenCV's
    `Dictionary.writeDictionary` writes it (nmarkers, markersize, optional
    maxCorrectionBits, marker_0 ... as strings of markersize x markersize 0/1
    bits, row by row), relative to `base_dir`.

    Raises ValueError naming what was expected: DictionaryFileError (with the file
    and the reason) for a file that is not such a dictionary.
    """
    if name_or_path in PREDEFINED:
        return cv2.aruco.getPredefinedDictionary(PREDEFINED[name_or_path])
    path = Path(name_or_path)
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    if not path.is_file():
        close = [n for n in PREDEFINED if n.lower() == name_or_path.lower()]
        hint = f" (did you mean {close[0]}?)" if close else " (a cv2.aruco DICT_* name, or a dictionary file)"
        raise ValueError(f"unknown marker dictionary {name_or_path!r}{hint}")
    return _read_dictionary_file(path)


def _read_dictionary_file(path: Path) -> cv2.aruco.Dictionary:
    """The file's fields read one by one, each checked for its type before it is read:
    OpenCV's own readDictionary aborts or writes out of bounds on a malformed one
    (a matrix where a number belongs, a bit string longer than the marker)."""
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # a parse error comes as SystemError with the cv2.error as its cause
        raise DictionaryFileError(path, f"malformed OpenCV FileStorage file ({_parse_error(exc)})") from None
    try:
        if not storage.isOpened() or not storage.root().isMap():
            raise DictionaryFileError(path, "not readable as an OpenCV FileStorage dictionary (expected "
                                            "%YAML:1.0 with nmarkers, markersize, marker_0 ...)")
        root = storage.root()
        count = _whole_number(path, root, "nmarkers", 1, MAX_FILE_MARKERS)
        size = _whole_number(path, root, "markersize", 1, MAX_FILE_MARKER_BITS)
        correction = 0 if root.getNode("maxCorrectionBits").empty() else _whole_number(
            path, root, "maxCorrectionBits", 0, size * size)
        rows = [cv2.aruco.Dictionary.getByteListFromBits(_marker_bits(path, root, i, size)) for i in range(count)]
        return cv2.aruco.Dictionary(np.concatenate(rows), size, correction)
    finally:
        storage.release()


def _whole_number(path: Path, root, name: str, lowest: int, highest: int) -> int:
    node = root.getNode(name)
    if node.empty():
        raise DictionaryFileError(path, f"not a marker dictionary: no {name} (expected nmarkers, markersize, "
                                        "marker_0 ... as OpenCV's writeDictionary writes them)")
    if not (node.isInt() or node.isReal()):
        raise DictionaryFileError(path, f"{name}: expected a whole number, got a {_kind(node)}")
    value = node.real()
    if not (math.isfinite(value) and value == int(value) and lowest <= value <= highest):
        raise DictionaryFileError(path, f"{name}: expected a whole number from {lowest} to {highest}, got {value:g}")
    return int(value)


def _marker_bits(path: Path, root, index: int, size: int) -> np.ndarray:
    name = f"marker_{index}"
    node = root.getNode(name)
    if node.empty():
        raise DictionaryFileError(path, f"{name}: missing (nmarkers says there are more markers)")
    if not node.isString():
        raise DictionaryFileError(path, f"{name}: expected a string of {size * size} bits (0/1), got a {_kind(node)}")
    text = node.string()
    if len(text) != size * size or set(text) - {"0", "1"}:
        raise DictionaryFileError(path, f"{name}: expected {size * size} bits (0/1, markersize {size} squared), "
                                        f"got {text[:40]!r}{'...' if len(text) > 40 else ''}")
    return np.array([c == "1" for c in text], dtype=np.uint8).reshape(size, size)


def _kind(node) -> str:
    for test, word in ((node.isMap, "mapping"), (node.isSeq, "sequence"), (node.isString, "string"),
                       (node.isInt, "number"), (node.isReal, "number")):
        if test():
            return word
    return "value of another kind"


def _parse_error(exc: BaseException) -> str:
    """OpenCV's parse error in a few words: `line N: what` when it names the line."""
    text = str(exc.__cause__ or exc.__context__ or exc).strip()
    where = re.search(r"\((\d+)\): (.+?)'?$", text)
    if where:
        return f"line {where.group(1)}: {where.group(2)}"
    last = text.splitlines()[-1] if text else ""
    return last.split(") ")[-1].split(" in function")[0].strip() or "unreadable"


def apriltag_family(name_or_path: str) -> str | None:
    """pupil-apriltags family name for an AprilTag dictionary, else None."""
    return APRILTAG_FAMILIES.get(name_or_path)
