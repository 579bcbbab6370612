"""ArUco and AprilTag dictionaries by name, or from a file as OpenCV writes it."""

from __future__ import annotations

from pathlib import Path

import cv2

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


def load_dictionary(name_or_path: str, base_dir: Path | None = None) -> cv2.aruco.Dictionary:
    """A predefined dictionary by name, or a dictionary file as OpenCV's
    `Dictionary.writeDictionary` writes it, relative to `base_dir`.

    Raises ValueError naming what was expected.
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
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not storage.isOpened():
            raise ValueError(f"{path}: not readable as an OpenCV FileStorage dictionary")
        dictionary = cv2.aruco.Dictionary()
        # readDictionary takes what writeDictionary writes (nmarkers, markersize,
        # maxCorrectionBits, marker_N bit strings).
        if not dictionary.readDictionary(storage.root()) or dictionary.bytesList is None or len(dictionary.bytesList) == 0:
            raise ValueError(f"{path}: not a marker dictionary (expected nmarkers, markersize, marker_0 ...)")
        return dictionary
    finally:
        storage.release()


def apriltag_family(name_or_path: str) -> str | None:
    """pupil-apriltags family name for an AprilTag dictionary, else None."""
    return APRILTAG_FAMILIES.get(name_or_path)
