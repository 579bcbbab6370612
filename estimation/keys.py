"""Every GTSAM key of the smoother's graph, in one place.

Symbols (gtsam.symbol_shorthand: a character in the top 8 bits, a 56-bit index):

- ``X(frame)``: world_T_cam, the camera pose of a video frame (Pose3).
- ``L(m)``: world_T_marker of feature marker m, m its position in
  ``Site.feature_markers`` (Pose3).
- ``C(4 m + k)``: corner k of feature marker m in the world frame (Point3).
- ``E(t, frame)``: world_T_marker of target t's marker in a frame (Pose3).
- ``V(t, frame)``: that marker's body-frame twist (Vector6, rad/s then m/s).
- ``P(t, frame, k)``: corner k of target t's marker in the world frame (Point3).
- ``K(0)``: the Cal3DS2 calibration, a variable only when intrinsics are refined.

The (target, frame[, corner]) packing into one integer is done only by
`_pack` / `unpack_target_key`.
"""

from __future__ import annotations

import gtsam
from gtsam.symbol_shorthand import C, E, K, L, P, V, X

CORNERS = 4
_FRAME_BITS = 32
_CORNER_BITS = 2
_TRACK_BITS = 56 - _FRAME_BITS - _CORNER_BITS  # a Symbol index holds 56 bits
MAX_FRAME = (1 << _FRAME_BITS) - 1
MAX_TARGETS = 1 << _TRACK_BITS

# gtsam's shorthands print lower case (X(3) is "x3"); compare what they make.
_TARGET_CHARS = {gtsam.Symbol(E(0)).chr(), gtsam.Symbol(V(0)).chr(), gtsam.Symbol(P(0)).chr()}


def camera_key(frame: int) -> int:
    return X(_check_frame(frame))


def feature_key(marker_index: int) -> int:
    return L(_check_index(marker_index, "feature marker index"))


def feature_corner_key(marker_index: int, corner: int) -> int:
    return C(CORNERS * _check_index(marker_index, "feature marker index") + _check_corner(corner))


def target_pose_key(target_index: int, frame: int) -> int:
    return E(_pack(target_index, frame, 0))


def target_velocity_key(target_index: int, frame: int) -> int:
    return V(_pack(target_index, frame, 0))


def target_corner_key(target_index: int, frame: int, corner: int) -> int:
    return P(_pack(target_index, frame, corner))


def calibration_key() -> int:
    return K(0)


def unpack_target_key(key: int) -> tuple[str, int, int, int]:
    """(symbol character as gtsam prints it, target index, frame, corner) of an E, V or P key."""
    symbol = gtsam.Symbol(key)
    if symbol.chr() not in _TARGET_CHARS:
        raise ValueError(f"key {gtsam.DefaultKeyFormatter(key)}: expected a target key (E, V or P)")
    index = symbol.index()
    corner = index & ((1 << _CORNER_BITS) - 1)
    frame = (index >> _CORNER_BITS) & MAX_FRAME
    target = index >> (_CORNER_BITS + _FRAME_BITS)
    return chr(symbol.chr()), target, frame, corner


def _pack(target_index: int, frame: int, corner: int) -> int:
    if not 0 <= target_index < MAX_TARGETS:
        raise ValueError(f"target index: expected 0..{MAX_TARGETS - 1}, got {target_index}")
    return (target_index << (_CORNER_BITS + _FRAME_BITS)) | (_check_frame(frame) << _CORNER_BITS) | _check_corner(corner)


def _check_frame(frame: int) -> int:
    frame = int(frame)
    if not 0 <= frame <= MAX_FRAME:
        raise ValueError(f"frame: expected 0..{MAX_FRAME}, got {frame}")
    return frame


def _check_corner(corner: int) -> int:
    corner = int(corner)
    if not 0 <= corner < CORNERS:
        raise ValueError(f"corner: expected 0..3, got {corner}")
    return corner


def _check_index(index: int, what: str) -> int:
    index = int(index)
    if not 0 <= index < (1 << 50):
        raise ValueError(f"{what}: expected a non-negative index, got {index}")
    return index
