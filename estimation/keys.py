"""Every GTSAM key of the smoother's graph, in one place.

Symbols (gtsam.symbol_shorthand: a character in the top 8 bits, a 56-bit index):

- ``X(frame)``: site_T_cam, the camera pose of a video frame (Pose3).
- ``L(m)``: site_T_marker of feature marker m, m its position in
  ``Site.feature_markers`` (Pose3).
- ``C(4 m + k)``: corner k of feature marker m in the site frame (Point3).
- ``E(t, frame)``: site_T_marker of target t's marker in a frame (Pose3).
- ``V(t, frame)``: that marker's body-frame twist (Vector6, rad/s then m/s).
- ``P(t, frame, k)``: corner k of target t's marker in the site frame (Point3).
- ``K(0)``: the Cal3DS2 calibration, a variable only when intrinsics are refined.
- ``G(h, j)``: ground landmark of point pair j of ground homography h (Point3,
  site frame), h the homography's position in the list given to the smoother.
- ``B(k)``: bias of the drone's GPS (Point3, m, site axes) over its k-th fix used.
- ``S(4 i + k)``: corner k of parking spot i (Point3, map frame; the parking
  smoother, skygraph.estimation.parking.graph, whose car is target 0).

Keys are made and read here only: `kind_of` tells which variable a key names
(one of the kind names below, e.g. CAMERA), and one decoder per symbol gives
back what its maker packed (`camera_frame`, `feature_index`, `feature_corner`,
`unpack_target_key`, `unpack_ground_key`, `camera_gps_bias_index`,
`spot_corner`). The (target, frame[, corner]) packing into one integer is done
only by `_pack` / `unpack_target_key`, the (homography, pair) packing only by
`ground_point_key` / `unpack_ground_key`.
"""

from __future__ import annotations

import gtsam
from gtsam.symbol_shorthand import B, C, E, G, K, L, P, S, V, X

CORNERS = 4
_FRAME_BITS = 32
_CORNER_BITS = 2
_TRACK_BITS = 56 - _FRAME_BITS - _CORNER_BITS  # a Symbol index holds 56 bits
MAX_FRAME = (1 << _FRAME_BITS) - 1
MAX_TARGETS = 1 << _TRACK_BITS
_PAIR_BITS = 16
MAX_PAIRS = 1 << _PAIR_BITS
MAX_HOMOGRAPHIES = 1 << (56 - _PAIR_BITS)

# The kinds of variable, as kind_of names them.
CAMERA = "camera"
"""X(frame)"""
FEATURE = "feature"
"""L(m)"""
FEATURE_CORNER = "feature_corner"
"""C(4 m + k)"""
TARGET_POSE = "target_pose"
"""E(t, frame)"""
TARGET_VELOCITY = "target_velocity"
"""V(t, frame)"""
TARGET_CORNER = "target_corner"
"""P(t, frame, k)"""
CALIBRATION = "calibration"
"""K(0)"""
GROUND_POINT = "ground_point"
"""G(h, j)"""
CAMERA_GPS_BIAS = "camera_gps_bias"
"""B(k)"""
SPOT_CORNER = "spot_corner"
"""S(4 i + k)"""

# gtsam's shorthands print lower case (X(3) is "x3"); compare what they make.
_KINDS = {gtsam.Symbol(maker(0)).chr(): kind for maker, kind in (
    (X, CAMERA), (L, FEATURE), (C, FEATURE_CORNER), (E, TARGET_POSE), (V, TARGET_VELOCITY), (P, TARGET_CORNER),
    (K, CALIBRATION), (G, GROUND_POINT), (B, CAMERA_GPS_BIAS), (S, SPOT_CORNER))}
_TARGET_KINDS = (TARGET_POSE, TARGET_VELOCITY, TARGET_CORNER)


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


def ground_point_key(homography_index: int, pair_index: int) -> int:
    h, j = int(homography_index), int(pair_index)
    if not 0 <= h < MAX_HOMOGRAPHIES:
        raise ValueError(f"homography index: expected 0..{MAX_HOMOGRAPHIES - 1}, got {h}")
    if not 0 <= j < MAX_PAIRS:
        raise ValueError(f"pair index: expected 0..{MAX_PAIRS - 1}, got {j}")
    return G((h << _PAIR_BITS) | j)


def unpack_ground_key(key: int) -> tuple[int, int]:
    """(homography index, pair index) of a G key."""
    index = _index_of(key, GROUND_POINT, "a ground landmark key (G)")
    return index >> _PAIR_BITS, index & (MAX_PAIRS - 1)


def camera_gps_bias_key(fix_index: int) -> int:
    return B(_check_index(fix_index, "GPS fix index"))


def spot_corner_key(spot_index: int, corner: int) -> int:
    return S(CORNERS * _check_index(spot_index, "spot index") + _check_corner(corner))


def kind_of(key: int) -> str | None:
    """Which variable `key` names: CAMERA, FEATURE, FEATURE_CORNER, TARGET_POSE,
    TARGET_VELOCITY, TARGET_CORNER, CALIBRATION, GROUND_POINT, CAMERA_GPS_BIAS or
    SPOT_CORNER; None for a key not made here."""
    return _KINDS.get(gtsam.Symbol(key).chr())


def camera_frame(key: int) -> int:
    """The frame of an X key."""
    return _index_of(key, CAMERA, "a camera key (X)")


def feature_index(key: int) -> int:
    """The feature marker index of an L key."""
    return _index_of(key, FEATURE, "a feature marker key (L)")


def feature_corner(key: int) -> tuple[int, int]:
    """(feature marker index, corner) of a C key."""
    index = _index_of(key, FEATURE_CORNER, "a feature corner key (C)")
    return index // CORNERS, index % CORNERS


def camera_gps_bias_index(key: int) -> int:
    """The fix index of a B key."""
    return _index_of(key, CAMERA_GPS_BIAS, "a drone GPS bias key (B)")


def spot_corner(key: int) -> tuple[int, int]:
    """(spot index, corner) of an S key."""
    index = _index_of(key, SPOT_CORNER, "a spot corner key (S)")
    return index // CORNERS, index % CORNERS


def unpack_target_key(key: int) -> tuple[str, int, int, int]:
    """(kind: TARGET_POSE, TARGET_VELOCITY or TARGET_CORNER; target index, frame,
    corner) of an E, V or P key (corner 0 for E and V)."""
    symbol = gtsam.Symbol(key)
    kind = _KINDS.get(symbol.chr())
    if kind not in _TARGET_KINDS:
        raise ValueError(f"key {gtsam.DefaultKeyFormatter(key)}: expected a target key (E, V or P)")
    index = symbol.index()
    corner = index & ((1 << _CORNER_BITS) - 1)
    frame = (index >> _CORNER_BITS) & MAX_FRAME
    target = index >> (_CORNER_BITS + _FRAME_BITS)
    return kind, target, frame, corner


def _index_of(key: int, kind: str, what: str) -> int:
    symbol = gtsam.Symbol(key)
    if _KINDS.get(symbol.chr()) != kind:
        raise ValueError(f"key {gtsam.DefaultKeyFormatter(key)}: expected {what}")
    return symbol.index()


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
