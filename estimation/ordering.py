"""Elimination ordering of a flight's graph: nested dissection over time, the
variables shared by the whole flight last.

    ordering = flight_ordering(problem, values)

A frame's states (camera, target pose and twist) cut the flight's chains
(camera random walk, target motion model) in two, so the frames are ordered
recursively: the first half, the second half, then the frame between them;
runs of at most LEAF_FRAMES frames in time order. Every clique then holds a
few frames' states and the flight-wide variables (feature markers and their
corners), at most about 130 dimensions whatever the flight's length, and the
elimination tree is shallow.

Against the alternatives (scripts/bench_smoother.py measures all three):

- plain time order: cliques as small, but the elimination tree is one path
  as long as the flight, and gtsam's EliminationTree constructor walks from
  each camera to the root for every feature-corner factor (no path
  compression): quadratic in the flight;
- COLAMD (gtsam's default): larger cliques, and a cost per frame that grows
  with the flight's length;
- nested dissection (chosen): a cost per frame flat in the flight's length.

Within a frame: the target corner points (leaves), ground landmarks of pairs
starting there, the camera, each target's pose and twist, then GPS biases.
"""

from __future__ import annotations

from typing import Callable, Mapping

import gtsam

from skygraph.estimation import keys
from skygraph.estimation.graph import Problem

LEAF_FRAMES = 32
"""Frames ordered in plain time order at the bottom of the recursion."""

_RANKS = {keys.TARGET_CORNER: 0, keys.GROUND_POINT: 1, keys.CAMERA: 2, keys.TARGET_POSE: 3, keys.TARGET_VELOCITY: 4,
          keys.CAMERA_GPS_BIAS: 5}
_FRAME_KINDS = (keys.TARGET_POSE, keys.TARGET_VELOCITY, keys.TARGET_CORNER)


def flight_ordering(problem: Problem, values: gtsam.Values, leaf_frames: int = LEAF_FRAMES) -> gtsam.Ordering:
    """Every variable of `values`: frames by nested dissection over time (plain time
    order within runs of `leaf_frames`), then the variables not tied to one frame
    (feature markers, their corners, the calibration, anything unknown)."""
    ground_frame, bias_frame = _aid_frames(problem)
    by_frame: dict[int, list[tuple[int, int]]] = {}
    flight_wide = []
    for key in values.keys():
        key = int(key)
        frame, rank = _frame_and_rank(key, ground_frame, bias_frame)
        if frame is None:
            flight_wide.append(key)
        else:
            by_frame.setdefault(frame, []).append((rank, key))
    frames = sorted(by_frame)
    ordered: list[int] = []
    # Explicit stack instead of recursion: (frames to order, or a separator frame alone).
    stack: list[tuple[list[int], int | None]] = [(frames, None)]
    while stack:
        span, separator = stack.pop()
        if separator is not None:
            ordered.extend(key for _, key in sorted(by_frame[separator]))
            continue
        if len(span) <= leaf_frames:
            for frame in span:
                ordered.extend(key for _, key in sorted(by_frame[frame]))
            continue
        middle = len(span) // 2
        # Popped in reverse: first half, second half, then the middle frame.
        stack.append(([], span[middle]))
        stack.append((span[middle + 1:], None))
        stack.append((span[:middle], None))
    return gtsam.Ordering(ordered + sorted(flight_wide))


def frame_lookup(problem: Problem) -> Callable[[int], int | None]:
    """key -> the frame its variable belongs to, as flight_ordering places it (None:
    flight-wide). A ground landmark belongs to the earlier frame of its pair, a
    drone-GPS bias to its fix's frame."""
    ground_frame, bias_frame = _aid_frames(problem)
    cache: dict[int, int | None] = {}

    def frame_of(key: int) -> int | None:
        if key not in cache:
            cache[key] = _frame_and_rank(key, ground_frame, bias_frame)[0]
        return cache[key]

    return frame_of


def _aid_frames(problem: Problem) -> tuple[dict[int, int], dict[int, int]]:
    """(homography index -> the earlier frame of its pair, bias index -> its fix's frame)."""
    ground_frame = {pairs.index: min(pairs.frame_a, pairs.frame_b) for pairs in problem.ground}
    bias_frame = {fix.bias_index: fix.frame for fix in problem.camera_fixes}
    return ground_frame, bias_frame


def _frame_and_rank(key: int, ground_frame: Mapping[int, int],
                    bias_frame: Mapping[int, int]) -> tuple[int | None, int]:
    """(frame, rank within the frame) of a variable; frame None when flight-wide."""
    kind = keys.kind_of(key)
    rank = _RANKS.get(kind, len(_RANKS))
    if kind == keys.CAMERA:
        return keys.camera_frame(key), rank
    if kind in _FRAME_KINDS:
        return keys.unpack_target_key(key)[2], rank
    if kind == keys.GROUND_POINT:
        return ground_frame.get(keys.unpack_ground_key(key)[0]), rank
    if kind == keys.CAMERA_GPS_BIAS:
        return bias_frame.get(keys.camera_gps_bias_index(key)), rank
    return None, rank
