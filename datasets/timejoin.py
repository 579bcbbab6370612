"""Joining a time series (telemetry, GPS fixes) to video frames by time.

Frame k of a video is at `k / fps` seconds from the first frame (the
contract's `t`), unless the container's own stamps are used. A series on
another clock (GPS in UTC, the drone's wall clock) is brought onto the video
clock by `offset_ns`, the series time of video frame 0:
`t_video = t_series - offset_ns`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

METHODS = ("nearest", "linear")


@dataclass(frozen=True)
class FrameJoin:
    """Per-frame values of a series; arrays are read-only."""

    frame_ns: np.ndarray
    """(F,) int64 frame times, video clock."""
    values: np.ndarray
    """(F,) or (F, D) float, shaped as the series' values; NaN where `mask` is False."""
    mask: np.ndarray
    """(F,) bool: a sample (nearest) or a bracketing pair (linear) lay within the tolerance."""
    sample_index: np.ndarray
    """(F,) int: the sample used (nearest) or the one before the frame (linear); -1 where masked."""


def frame_times_ns(frame_count: int, fps: float, first_ns: int = 0) -> np.ndarray:
    """(frame_count,) int64: frame k at first_ns + k / fps seconds, rounded to the nanosecond."""
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"expected a positive frame rate, got {fps}")
    return first_ns + np.round(np.arange(int(frame_count)) * (1e9 / fps)).astype(np.int64)


def join_to_frames(
    sample_ns,
    values,
    frame_ns,
    *,
    tolerance_ns: int,
    method: str = "nearest",
    offset_ns: int = 0,
) -> FrameJoin:
    """Values of a time series at each frame time.

    nearest: the sample closest in time, if within `tolerance_ns`.
    linear: interpolated between the samples just before and just after the
    frame, if both lie within `tolerance_ns` of it (no extrapolation; a frame
    exactly on a sample takes that sample).
    Samples may come in any order; a repeated time keeps its first sample; a
    sample whose values are all NaN is ignored.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if tolerance_ns < 0:
        raise ValueError(f"expected tolerance_ns >= 0, got {tolerance_ns}")
    t = np.asarray(sample_ns, dtype=np.int64).reshape(-1) - np.int64(offset_ns)
    v = np.asarray(values, dtype=float)
    squeeze = v.ndim == 1
    v = v.reshape(len(t), -1)
    frames = np.array(frame_ns, dtype=np.int64).reshape(-1)
    usable = ~np.all(np.isnan(v), axis=1)
    original = np.flatnonzero(usable)
    order = original[np.argsort(t[usable], kind="stable")]
    t_sorted, first = np.unique(t[order], return_index=True)
    order = order[first]
    v_sorted = v[order]
    out = np.full((len(frames), v.shape[1]), np.nan)
    mask = np.zeros(len(frames), dtype=bool)
    used = np.full(len(frames), -1, dtype=np.int64)
    if len(t_sorted):
        after = np.searchsorted(t_sorted, frames, side="left")  # first sample at or after the frame
        before = after - 1
        has_after = after < len(t_sorted)
        has_before = before >= 0
        never = np.iinfo(np.int64).max
        gap_after = np.where(has_after, t_sorted[np.minimum(after, len(t_sorted) - 1)] - frames, never)
        gap_before = np.where(has_before, frames - t_sorted[np.maximum(before, 0)], never)
        if method == "nearest":
            pick = np.where(gap_before < gap_after, before, after)
            gap = np.minimum(gap_before, gap_after)
            mask = gap <= tolerance_ns
            out[mask] = v_sorted[pick[mask]]
            used[mask] = order[pick[mask]]
        else:
            exact = has_after & (gap_after == 0)
            bracket = has_before & has_after & ~exact & (gap_before <= tolerance_ns) & (gap_after <= tolerance_ns)
            out[exact] = v_sorted[after[exact]]
            used[exact] = order[after[exact]]
            if np.any(bracket):
                b, a = before[bracket], after[bracket]
                w = ((frames[bracket] - t_sorted[b]) / (t_sorted[a] - t_sorted[b]))[:, None]
                out[bracket] = (1 - w) * v_sorted[b] + w * v_sorted[a]
                used[bracket] = order[b]
            mask = exact | bracket
    values_out = out[:, 0] if squeeze else out
    for array in (frames, values_out, mask, used):
        array.setflags(write=False)
    return FrameJoin(frames, values_out, mask, used)
