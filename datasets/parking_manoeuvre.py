"""The ego car's manoeuvre in the parking flight: its rear axle's path and timing.

Lot frame as in skygraph.datasets.parking_lot. The car drives forward along the
aisle, stops, then (forward parking) drives on through a left arc into the
spot, or (reverse parking) backs through a right arc into it, rear first,
and stops for good. The path is that of the rear axle, whose heading is the
path's tangent (rear-axle kinematics): along the direction of travel when
driving forward, against it when reversing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from skygraph.datasets.scene import flat_pose


def _leg_profile(length_m: float, v_mps: float, accel_mps2: float) -> tuple[float, float, float]:
    """(cruise speed, ramp time, duration) of a rest-to-rest drive with raised-cosine
    speed ramps of peak acceleration `accel_mps2`."""
    if length_m <= 0:
        return 0.0, 0.0, 0.0
    ramp = math.pi * v_mps / (2 * accel_mps2)
    if v_mps * ramp > length_m:  # too short to reach the speed
        v_mps = math.sqrt(2 * accel_mps2 * length_m / math.pi)
        ramp = math.pi * v_mps / (2 * accel_mps2)
    return v_mps, ramp, length_m / v_mps + ramp


def _leg_distance(tau: np.ndarray, length_m: float, profile: tuple[float, float, float]) -> np.ndarray:
    v, ramp, duration = profile
    if duration == 0:
        return np.zeros_like(tau)
    tau = np.clip(tau, 0.0, duration)
    back = duration - tau
    up = 0.5 * v * (tau - ramp / math.pi * np.sin(math.pi * tau / ramp))
    down = length_m - 0.5 * v * (back - ramp / math.pi * np.sin(math.pi * back / ramp))
    return np.where(tau < ramp, up, np.where(tau > duration - ramp, down, v * ramp / 2 + v * (tau - ramp)))


@dataclass(frozen=True, eq=False)
class ParkingManoeuvre:
    """The rear axle's path in the lot frame: straight along the aisle at heading
    `heading_rad` for `approach_m`, an arc of `radius_m` about `centre_xy` until the
    car travels along `entry_xy` (a left arc driving forward; a right arc backing,
    `reverse`), then `in_m` straight along `entry_xy` into the spot. Timing:
    standstill, drive to the arc, standstill, into the spot, standstill for good."""

    start_xy: np.ndarray
    heading_rad: float
    approach_m: float
    centre_xy: np.ndarray
    radius_m: float
    in_m: float
    speed_mps: float
    turn_speed_mps: float
    accel_mps2: float
    start_dwell_s: float
    turn_dwell_s: float
    entry_xy: tuple[float, float] = (0.0, 1.0)
    """Unit 2-vector the car travels along into the spot (lot frame)."""
    reverse: bool = False
    """The car backs into the spot (its heading then points out of it)."""

    @property
    def final_heading_rad(self) -> float:
        """The car's heading in the spot."""
        entry = math.atan2(self.entry_xy[1], self.entry_xy[0])
        return entry - math.pi if self.reverse else entry

    @property
    def sweep_rad(self) -> float:
        """How far the heading turns on the arc (counter-clockwise forward, clockwise reversing), rad."""
        turn = self.final_heading_rad - self.heading_rad
        return -turn if self.reverse else turn

    @cached_property
    def _legs(self):
        s_turn = self.approach_m
        s_end = s_turn + self.radius_m * self.sweep_rad + self.in_m
        first = _leg_profile(s_turn, self.speed_mps, self.accel_mps2)
        second = _leg_profile(s_end - s_turn, self.turn_speed_mps, self.accel_mps2)
        t1 = self.start_dwell_s
        t2 = t1 + first[2] + self.turn_dwell_s
        return s_turn, s_end, first, second, t1, t2

    @property
    def end_s(self) -> float:
        """Time the car comes to rest in the spot, seconds."""
        _, _, _, second, _, t2 = self._legs
        return t2 + second[2]

    @property
    def turn_start_s(self) -> float:
        """Time the car starts into the turn, seconds."""
        return self._legs[5]

    def distance(self, t_s) -> np.ndarray:
        """Path length covered at times t (s), metres."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        s_turn, s_end, first, second, t1, t2 = self._legs
        s = _leg_distance(t - t1, s_turn, first)
        return np.where(t >= t2, s_turn + _leg_distance(t - t2, s_end - s_turn, second), s)

    def pose_at_distance(self, s_m) -> np.ndarray:
        """Nx3 x, y, yaw (lot frame) of the rear axle after `s_m` metres."""
        s = np.atleast_1d(np.asarray(s_m, dtype=np.float64))
        h = self.heading_rad
        line = self.start_xy[None, :] + s[:, None] * np.array([math.cos(h), math.sin(h)])
        turned = np.clip(s - self.approach_m, 0.0, self.radius_m * self.sweep_rad) / self.radius_m
        phi = h - turned if self.reverse else h + turned
        # Either way the axle sits at R (sin, -cos) of its heading from the centre: the
        # centre lies on the car's left, ahead of a forward left turn or behind a reversing right one.
        arc = self.centre_xy[None, :] + self.radius_m * np.column_stack([np.sin(phi), -np.cos(phi)])
        beyond = np.maximum(0.0, s - self.approach_m - self.radius_m * self.sweep_rad)
        arc += beyond[:, None] * np.asarray(self.entry_xy)[None, :]
        on_line = s <= self.approach_m
        xy = np.where(on_line[:, None], line, arc)
        yaw = np.where(on_line, h, phi)
        return np.column_stack([xy, yaw])

    def state(self, t_s) -> np.ndarray:
        """Nx3 x, y, yaw (lot frame) of the vehicle origin at times t (s)."""
        return self.pose_at_distance(self.distance(t_s))

    def lot_T_vehicle(self, t_s: float) -> np.ndarray:
        x, y, yaw = self.state(t_s)[0]
        return flat_pose(x, y, 0.0, yaw)
