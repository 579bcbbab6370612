"""Row times of a rolling shutter without GTSAM: rates fitted on a track of estimates,
and a track's positions brought from their rows' times to their frames'.

Row v of a rolling-shutter frame is exposed CameraModel.row_delay_s(v) after the
frame's time. A position measured from a marker seen on row v is where the
marker was then; `frame_time_positions` moves it back by the track's own
velocity (a quadratic fitted on the track within MOTION_WINDOW_S), and
`track_velocities` gives such velocities for other corrections (the per-frame
methods, pnp and the filter, also undo the camera's own row time with it); the
smoother models the rolling shutter corner by corner
(skygraph.estimation.rolling_shutter).
"""

from __future__ import annotations

import numpy as np

#: Half-width of the window of estimates a state's rate and acceleration are fitted
#: on: the estimates' own noise (a centimetre, a few tenths of a milliradian per
#: frame) would give rates off by decimetres per second from neighbours alone, a
#: pixel over a 30 ms readout; a quarter second either side takes it to a few
#: hundredths while a drone's acceleration stays near constant over it.
MOTION_WINDOW_S = 0.25
#: Estimates further apart in time than this are not fitted together (a gap the
#: motion model bridged).
MAX_GAP_S = 0.5


def window(i: int, times_s: np.ndarray) -> list[int]:
    """The frames within MOTION_WINDOW_S of frame i, i included, up to a gap of more than
    MAX_GAP_S (the motion model bridged it: the states either side move apart)."""
    near = [i]
    for step in (-1, 1):
        j = i + step
        while 0 <= j < len(times_s) and abs(times_s[j] - times_s[i]) <= MOTION_WINDOW_S \
                and abs(times_s[j] - times_s[j - step]) <= MAX_GAP_S:
            near.append(j)
            j += step
    return near


def rate_and_acceleration(offsets_s: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """2xD (rate, acceleration) of the least-squares x(s) = x0 + rate s + acceleration s^2 / 2
    through the deltas at the offsets: a quadratic from three points on, a line from
    two, nothing moving from one."""
    s = np.asarray(offsets_s, dtype=np.float64)
    deltas = np.asarray(deltas, dtype=np.float64)
    rates = np.zeros((2, deltas.shape[1]))
    if len(s) >= 3:
        coefficients = np.linalg.lstsq(np.c_[np.ones_like(s), s, 0.5 * s ** 2], deltas, rcond=None)[0]
        rates[:] = coefficients[1:]
    elif len(s) == 2:
        rates[0] = (deltas[1] - deltas[0]) / (s[1] - s[0])
    return rates


def track_velocities(t_s: np.ndarray, site_t: np.ndarray) -> np.ndarray:
    """Nx3 velocity of a track of Nx3 positions at times t_s (rows of NaN are not measured
    and get NaN), from the quadratic fitted on the measured ones within MOTION_WINDOW_S."""
    t_s = np.asarray(t_s, dtype=np.float64)
    site_t = np.asarray(site_t, dtype=np.float64)
    ok = np.flatnonzero(np.all(np.isfinite(site_t), axis=1))
    velocity = np.full(site_t.shape, np.nan)
    for k, i in enumerate(ok):
        near = window(k, t_s[ok])
        velocity[i] = rate_and_acceleration(t_s[ok][near] - t_s[i], site_t[ok[near]] - site_t[i])[0]
    return velocity


def frame_time_positions(t_s: np.ndarray, site_t: np.ndarray, delays_s: np.ndarray) -> np.ndarray:
    """Nx3 positions measured delays_s after their frames' times t_s, moved to the frames'
    times by the velocity of the track they belong to (rows of NaN are not measured
    and stay NaN; a position with no measured neighbour within MOTION_WINDOW_S stays
    where it is)."""
    t_s = np.asarray(t_s, dtype=np.float64)
    site_t = np.asarray(site_t, dtype=np.float64)
    delays_s = np.asarray(delays_s, dtype=np.float64)
    ok = np.flatnonzero(np.all(np.isfinite(site_t), axis=1))
    moved = site_t.copy()
    # Each position's measured time is its frame's plus its delay: the fit uses those.
    times = t_s[ok] + delays_s[ok]
    for k, i in enumerate(ok):
        near = window(k, times)
        rate, acceleration = rate_and_acceleration(times[near] - times[k], site_t[ok[near]] - site_t[i])
        d = -delays_s[i]
        moved[i] = site_t[i] + rate * d + 0.5 * acceleration * d * d
    return moved
