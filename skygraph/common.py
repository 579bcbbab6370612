"""Small helpers every layer shares: read-only arrays for frozen dataclasses, grey images.

A leaf: it imports numpy and OpenCV only, so `frontend`, `datasets` and
`estimation` may all use it without depending on one another
(tests/test_architecture.py keeps it so).
"""

from __future__ import annotations

import cv2
import numpy as np


def frozen_array(value, shape: tuple[int | None, ...] | None = None, name: str = "array",
                 dtype=np.float64, finite: bool = True) -> np.ndarray:
    """A read-only copy of `value` as `dtype`.

    `shape`, when given, must match (None in it matches any length along that
    axis); `finite` requires every element of a float array to be finite. A
    mismatch raises ValueError naming `name`, with what was expected and got.
    """
    array = np.array(value, dtype=dtype)
    if shape is not None and (array.ndim != len(shape)
                              or any(s is not None and s != a for s, a in zip(shape, array.shape))):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {array.shape}")
    if finite and array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected finite numbers")
    array.setflags(write=False)
    return array


def gray_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    """An 8-bit single-channel view or conversion of a grey, BGR or BGRA image.

    A grey image (H x W or H x W x 1) is returned without a copy when it is
    already contiguous; colour is converted with OpenCV's BGR weights. Raises
    ValueError naming `name` for another dtype or shape.
    """
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"{name}: expected 8-bit pixels (uint8), got {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 2:
        return np.ascontiguousarray(array)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        return cv2.cvtColor(array, cv2.COLOR_BGR2GRAY if array.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"{name}: expected height x width (gray) or height x width x 3 (BGR), got shape {array.shape}")
