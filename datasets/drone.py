"""The drone of the parking thesis, in simulation: a kinematic model driven by
DJI-style virtual-stick velocity commands, and the decoupled PID follower that
keeps a car's roof marker under the nadir camera.

Frames and units
----------------
- site: right-handed, z up, metres (the parking map frame, or site ENU).
- body: x forward, y left, z up (FLU), origin at the camera centre. `yaw_rad`
  is the counter-clockwise angle, seen from above, from site x to body x.
- camera: OpenCV axes, x right, y down, z along the optical axis. The nadir
  camera looks straight down and, at yaw 0, the image top points along body x
  (the drone's forward direction). Seen as displayed, the image is a map view
  turned so that forward is up: u (right) is body right (-y), v (down) is body
  backward (-x), the optical axis is site down. Pinned by
  tests/test_drone.py::test_nadir_camera_convention.

DJI's virtual sticks in body velocity mode use FRD axes and a clockwise yaw
rate; `VelocityCommand` is FLU with a counter-clockwise yaw rate, so DJI's
right velocity is -left_mps and DJI's yaw rate is -yaw_rate_dps.

The follower works as the thesis describes: four independent PID loops on the
marker's pixel offset from the image centre (x, y), on the marker's yaw in the
image, and on the estimated height, each with a dead band and an output limit;
the drone answers velocity commands after a first-order lag.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

# ---------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class PidConfig:
    """One PID loop. Units are the loop's own: error unit in, output unit out."""

    kp: float
    """Proportional gain, output per error unit."""
    ki: float = 0.0
    """Integral gain, output per (error unit x second)."""
    kd: float = 0.0
    """Derivative gain, output per (error unit per second); acts on the measurement."""
    dead_band: float = 0.0
    """|error| below this counts as zero for P and I (error unit)."""
    output_limit: float = math.inf
    """Symmetric saturation of the output (output unit)."""
    derivative_tau_s: float = 0.0
    """Time constant of the first-order low-pass on the derivative, seconds (0: none)."""

    def __post_init__(self):
        for name in ("kp", "ki", "kd", "dead_band", "derivative_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {value}")
        if not self.output_limit > 0:
            raise ValueError(f"output_limit: expected > 0, got {self.output_limit}")


REFERENCE_FX_PX = 1066.0
"""Focal length the default pixel gains are tuned for: 1920 px wide, 84 deg
horizontal field of view (a DJI Mavic-class camera)."""


@dataclass(frozen=True)
class FollowerConfig:
    """The four decoupled loops of the thesis's follower and the height it holds."""

    x: PidConfig = PidConfig(kp=0.008, ki=0.0002, kd=0.001, dead_band=5.0, output_limit=2.0, derivative_tau_s=0.2)
    """Image-x offset of the marker (px) to right velocity (m/s); dead band px."""
    y: PidConfig = PidConfig(kp=0.008, ki=0.0002, kd=0.001, dead_band=5.0, output_limit=2.0, derivative_tau_s=0.2)
    """Image-y offset of the marker (px) to backward velocity (m/s); dead band px."""
    yaw: PidConfig = PidConfig(kp=1.5, ki=0.05, kd=0.05, dead_band=2.0, output_limit=30.0, derivative_tau_s=0.2)
    """Marker yaw in the image (deg) to yaw rate (deg/s); dead band deg."""
    height: PidConfig = PidConfig(kp=0.5, ki=0.02, kd=0.0, dead_band=0.25, output_limit=1.0)
    """Height error (m) to vertical velocity (m/s); dead band m."""
    hold_height_m: float = 10.0
    """Height of the camera above the ground that the follower holds, metres."""

    def __post_init__(self):
        if not self.hold_height_m > 0:
            raise ValueError(f"hold_height_m: expected > 0 metres, got {self.hold_height_m}")

    def for_focal_length(self, fx_px: float) -> "FollowerConfig":
        """The same loop gains for another camera: the x and y loops act on
        pixels, so their gains scale with 1/fx to keep the same metric gain.
        Dead bands stay in pixels, as the thesis gave them."""
        if not fx_px > 0:
            raise ValueError(f"fx_px: expected > 0, got {fx_px}")
        s = REFERENCE_FX_PX / fx_px

        def scaled(c: PidConfig) -> PidConfig:
            return replace(c, kp=c.kp * s, ki=c.ki * s, kd=c.kd * s)

        return replace(self, x=scaled(self.x), y=scaled(self.y))


@dataclass(frozen=True)
class DroneDynamicsConfig:
    """How the drone answers a velocity command: a first-order lag per axis,
    after the command is clamped to the virtual sticks' range."""

    velocity_tau_s: float = 0.4
    """Lag of the horizontal body velocities, seconds (DJI virtual sticks: ~0.3-0.5 s)."""
    vertical_tau_s: float = 0.5
    """Lag of the vertical velocity, seconds."""
    yaw_rate_tau_s: float = 0.2
    """Lag of the yaw rate, seconds."""
    max_horizontal_mps: float = 15.0
    """Per-axis clamp of forward and left velocity, m/s (DJI SDK virtual-stick range)."""
    max_vertical_mps: float = 4.0
    """Clamp of the vertical velocity, m/s."""
    max_yaw_rate_dps: float = 100.0
    """Clamp of the yaw rate, deg/s."""

    def __post_init__(self):
        for name in ("velocity_tau_s", "vertical_tau_s", "yaw_rate_tau_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected >= 0 seconds, got {getattr(self, name)}")
        for name in ("max_horizontal_mps", "max_vertical_mps", "max_yaw_rate_dps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class FollowCamera:
    """The follower's view of the camera: an ideal pinhole, principal point at
    the image centre, square pixels."""

    fx_px: float = REFERENCE_FX_PX
    width_px: int = 1920
    height_px: int = 1080

    def __post_init__(self):
        if not self.fx_px > 0 or self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"camera: expected fx > 0 and a positive size, got fx {self.fx_px}, {self.width_px}x{self.height_px}")

    @property
    def cx(self) -> float:
        """Image centre, pixel-centre convention: (width - 1) / 2."""
        return (self.width_px - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height_px - 1) / 2.0


@dataclass(frozen=True)
class DisturbanceConfig:
    """Hover jitter, gusts and altitude wander that the drone's own position
    hold does not remove. Each realisation is a sum of sinusoids drawn from a
    seeded rng (`sample_disturbance`), so it integrates exactly over any step."""

    gust_rms_mps: float = 0.15
    """RMS of the horizontal velocity disturbance per site axis, m/s."""
    gust_period_s: tuple[float, float] = (0.7, 20.0)
    """Range of the gust periods, seconds (log-uniform): hover jitter to slow gusts."""
    drift_mps: float = 0.05
    """Steady horizontal drift, m/s, in a random direction (the integral terms remove it)."""
    yaw_jitter_rms_dps: float = 0.5
    """RMS of the yaw-rate disturbance, deg/s."""
    altitude_wander_m: float = 1.0
    """Largest height excursion from the start the wander alone can cause, metres
    (the thesis saw the altitude wander by up to about 1 m)."""
    altitude_period_s: tuple[float, float] = (15.0, 60.0)
    """Range of the altitude-wander periods, seconds."""
    components: int = 8
    """Sinusoids per axis."""

    def __post_init__(self):
        for name in ("gust_rms_mps", "drift_mps", "yaw_jitter_rms_dps", "altitude_wander_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("gust_period_s", "altitude_period_s"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}: expected 0 < low <= high seconds, got {(lo, hi)}")
        if self.components < 1:
            raise ValueError(f"components: expected >= 1, got {self.components}")


@dataclass(frozen=True)
class MeasurementNoise:
    """1-sigma noise of what the image gives the follower."""

    centre_px: float = 1.0
    """Marker centre, per image axis, pixels."""
    yaw_deg: float = 0.5
    """Marker yaw in the image, degrees."""
    height_m: float = 0.05
    """Height estimated from the marker's apparent size, metres."""


@dataclass(frozen=True)
class SimulationConfig:
    """Everything `follow_trajectory` needs besides the target and the rng."""

    camera: FollowCamera = FollowCamera()
    follower: FollowerConfig = FollowerConfig()
    dynamics: DroneDynamicsConfig = DroneDynamicsConfig()
    control_rate_hz: float = 10.0
    """Rate of the follower's commands, Hz (virtual sticks want 5-25 Hz)."""
    latency_s: float = 0.1
    """Age of the image a command is computed from (video link and detection), seconds."""
    physics_dt_s: float = 0.01
    """Longest integration step, seconds."""
    marker_height_m: float = 1.45
    """Height of the roof marker above the ground, metres."""
    disturbance: DisturbanceConfig | None = None
    """None: still air and a perfect hover."""
    noise: MeasurementNoise | None = None
    """None: exact image measurements."""

    def __post_init__(self):
        if not self.control_rate_hz > 0:
            raise ValueError(f"control_rate_hz: expected > 0, got {self.control_rate_hz}")
        if not self.latency_s >= 0:
            raise ValueError(f"latency_s: expected >= 0 seconds, got {self.latency_s}")
        if not self.physics_dt_s > 0:
            raise ValueError(f"physics_dt_s: expected > 0 seconds, got {self.physics_dt_s}")
        if not 0 <= self.marker_height_m < self.follower.hold_height_m:
            raise ValueError(
                f"marker_height_m: expected 0 <= height < hold_height_m ({self.follower.hold_height_m}), got {self.marker_height_m}"
            )


# ---------------------------------------------------------------------------
# State, commands, dynamics


@dataclass(frozen=True)
class DroneState:
    """Pose and achieved velocities of the drone (frames in the module docstring)."""

    t_s: float
    px_m: float
    """Site x of the camera centre, metres."""
    py_m: float
    """Site y of the camera centre, metres."""
    yaw_rad: float
    """Heading, counter-clockwise from site x, radians (not wrapped)."""
    height_m: float
    """Camera height above the ground (site z), metres."""
    forward_mps: float = 0.0
    """Achieved body-x velocity, m/s."""
    left_mps: float = 0.0
    """Achieved body-y velocity, m/s."""
    up_mps: float = 0.0
    """Achieved vertical velocity, m/s."""
    yaw_rate_dps: float = 0.0
    """Achieved yaw rate, counter-clockwise, deg/s."""

    @property
    def pose(self) -> np.ndarray:
        """[px_m, py_m, yaw_rad, height_m]."""
        return np.array([self.px_m, self.py_m, self.yaw_rad, self.height_m])


@dataclass(frozen=True)
class VelocityCommand:
    """A virtual-stick command in the body frame (FLU, yaw counter-clockwise)."""

    forward_mps: float = 0.0
    left_mps: float = 0.0
    up_mps: float = 0.0
    yaw_rate_dps: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.forward_mps, self.left_mps, self.up_mps, self.yaw_rate_dps])


HOVER = VelocityCommand()


@dataclass(frozen=True)
class Disturbance:
    """One realisation of `DisturbanceConfig`. Rows of the (4, K) arrays: site
    x and y velocity (m/s), yaw rate (deg/s) as sums of a*cos(w t + phi), and a
    height offset (m) as a sum of a*sin(w t + phi)."""

    amplitude: np.ndarray
    omega_rad_s: np.ndarray
    phase_rad: np.ndarray
    drift_mps: np.ndarray
    """Steady site-frame velocity (x, y), m/s."""

    def displacement(self, t0_s: float, t1_s: float) -> np.ndarray:
        """Exact change over [t0, t1] of (site x m, site y m, yaw deg, height m)."""
        a, w, p = self.amplitude, self.omega_rad_s, self.phase_rad
        s1, s0 = np.sin(w * t1_s + p), np.sin(w * t0_s + p)
        out = np.empty(4)
        out[:3] = np.sum(a[:3] / w[:3] * (s1[:3] - s0[:3]), axis=1)
        out[3] = np.sum(a[3] * (s1[3] - s0[3]))
        out[:2] += self.drift_mps * (t1_s - t0_s)
        return out


def sample_disturbance(config: DisturbanceConfig, rng: np.random.Generator) -> Disturbance:
    k = config.components

    def periods(bounds):
        lo, hi = bounds
        return np.exp(rng.uniform(np.log(lo), np.log(hi), k))

    def weights():
        return rng.uniform(0.5, 1.0, k)

    amplitude = np.empty((4, k))
    omega = np.empty((4, k))
    for row, rms in enumerate((config.gust_rms_mps, config.gust_rms_mps, config.yaw_jitter_rms_dps)):
        wgt = weights()
        # rms of sum a_k cos(...) with distinct frequencies is sqrt(sum a_k^2 / 2)
        amplitude[row] = rms * wgt / np.sqrt(np.sum(wgt**2) / 2.0)
        omega[row] = 2 * np.pi / periods(config.gust_period_s)
    wgt = weights()
    # |sum a_k sin| <= sum a_k = wander / 2, so the height strays at most `wander` from its start
    amplitude[3] = 0.5 * config.altitude_wander_m * wgt / np.sum(wgt)
    omega[3] = 2 * np.pi / periods(config.altitude_period_s)
    phase = rng.uniform(0, 2 * np.pi, (4, k))
    heading = rng.uniform(0, 2 * np.pi)
    drift = config.drift_mps * np.array([np.cos(heading), np.sin(heading)])
    return Disturbance(amplitude, omega, phase, drift)


def saturate(command: VelocityCommand, dynamics: DroneDynamicsConfig) -> VelocityCommand:
    """The command as the virtual sticks pass it on: each axis clamped."""
    h, v, r = dynamics.max_horizontal_mps, dynamics.max_vertical_mps, dynamics.max_yaw_rate_dps
    return VelocityCommand(
        float(np.clip(command.forward_mps, -h, h)),
        float(np.clip(command.left_mps, -h, h)),
        float(np.clip(command.up_mps, -v, v)),
        float(np.clip(command.yaw_rate_dps, -r, r)),
    )


def _lag(v0: float, target: float, tau_s: float, dt_s: float) -> tuple[float, float]:
    """First-order lag held on `target` for dt: (end value, mean value over dt), exact."""
    if tau_s == 0:
        return target, target
    decay = math.exp(-dt_s / tau_s)
    end = target + (v0 - target) * decay
    mean = target + (v0 - target) * tau_s / dt_s * (1.0 - decay)
    return end, mean


def step(
    state: DroneState,
    command: VelocityCommand,
    dt_s: float,
    dynamics: DroneDynamicsConfig = DroneDynamicsConfig(),
    disturbance: Disturbance | None = None,
) -> DroneState:
    """Advance the drone by dt under a command held constant over the step.

    The velocities follow the clamped command through a first-order lag
    (integrated exactly); the position moves by the body velocity turned into
    the site, with the chord of the yaw arc (exact for a constant body velocity
    and yaw rate); the disturbance adds its exact displacement on top.
    """
    if not dt_s >= 0:
        raise ValueError(f"dt_s: expected >= 0 seconds, got {dt_s}")
    if dt_s == 0:
        return state
    c = saturate(command, dynamics)
    fwd, fwd_mean = _lag(state.forward_mps, c.forward_mps, dynamics.velocity_tau_s, dt_s)
    left, left_mean = _lag(state.left_mps, c.left_mps, dynamics.velocity_tau_s, dt_s)
    up, up_mean = _lag(state.up_mps, c.up_mps, dynamics.vertical_tau_s, dt_s)
    rate, rate_mean = _lag(state.yaw_rate_dps, c.yaw_rate_dps, dynamics.yaw_rate_tau_s, dt_s)

    turn = math.radians(rate_mean) * dt_s
    half = 0.5 * turn
    chord = math.sin(half) / half if abs(half) > 1e-9 else 1.0
    heading = state.yaw_rad + half
    cos_h, sin_h = math.cos(heading), math.sin(heading)
    dx = chord * dt_s * (cos_h * fwd_mean - sin_h * left_mean)
    dy = chord * dt_s * (sin_h * fwd_mean + cos_h * left_mean)
    dz = up_mean * dt_s
    dyaw = turn
    if disturbance is not None:
        d = disturbance.displacement(state.t_s, state.t_s + dt_s)
        dx, dy, dyaw, dz = dx + d[0], dy + d[1], dyaw + math.radians(d[2]), dz + d[3]
    return DroneState(
        state.t_s + dt_s,
        state.px_m + dx,
        state.py_m + dy,
        state.yaw_rad + dyaw,
        state.height_m + dz,
        fwd,
        left,
        up,
        rate,
    )


# ---------------------------------------------------------------------------
# Camera


_BODY_R_NADIR_CAM = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Columns: camera x (image right) = body right, camera y (image down) = body
backward, camera z = down."""
_BODY_R_FORWARD_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Columns: camera x = body right, camera y = down, camera z = body forward."""


def site_T_cam_from_drone(state: DroneState | np.ndarray, camera_pitch_down: bool = True) -> np.ndarray:
    """4x4 pose mapping camera coordinates (OpenCV axes) to site coordinates.

    `state` is a DroneState or a pose [px_m, py_m, yaw_rad, height_m]. The
    gimbal keeps the camera level, so only the yaw turns it. With
    camera_pitch_down (gimbal at -90 deg) the camera is nadir: optical axis
    site down, image top along the drone's forward direction. Without it the
    camera looks straight ahead along the heading, image top up.
    """
    if isinstance(state, DroneState):
        px, py, yaw, height = state.px_m, state.py_m, state.yaw_rad, state.height_m
    else:
        px, py, yaw, height = (float(v) for v in np.asarray(state, dtype=np.float64).reshape(4))
    c, s = math.cos(yaw), math.sin(yaw)
    site_R_body = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = site_R_body @ (_BODY_R_NADIR_CAM if camera_pitch_down else _BODY_R_FORWARD_CAM)
    T[:3, 3] = (px, py, height)
    return T


@dataclass(frozen=True)
class MarkerObservation:
    """What the follower reads from one image."""

    offset_u_px: float
    """Marker centre minus image centre, image x (right), pixels."""
    offset_v_px: float
    """Marker centre minus image centre, image y (down), pixels."""
    yaw_in_image_deg: float
    """Angle of the marker's own x axis from image up, counter-clockwise as
    displayed, in (-180, 180] degrees: 0 when the drone heads along the marker."""
    height_m: float
    """Estimated camera height above the ground, metres."""


def observe_marker(
    state: DroneState,
    site_t_marker: np.ndarray,
    marker_yaw_rad: float,
    camera: FollowCamera,
    noise: MeasurementNoise | None = None,
    rng: np.random.Generator | None = None,
) -> MarkerObservation | None:
    """Project a flat marker (centre site_t_marker, its x axis at marker_yaw_rad
    counter-clockwise from site x) into the nadir camera. None when its centre
    is behind the camera or outside the image."""
    cam_T_site = np.linalg.inv(site_T_cam_from_drone(state))
    axis = np.array([math.cos(marker_yaw_rad), math.sin(marker_yaw_rad), 0.0])
    centre = np.asarray(site_t_marker, dtype=np.float64)
    points = np.stack([centre, centre + 0.1 * axis])
    cam = points @ cam_T_site[:3, :3].T + cam_T_site[:3, 3]
    if np.any(cam[:, 2] <= 1e-6):
        return None
    uv = camera.fx_px * cam[:, :2] / cam[:, 2:3] + np.array([camera.cx, camera.cy])
    u, v = uv[0]
    if not (-0.5 <= u <= camera.width_px - 0.5 and -0.5 <= v <= camera.height_px - 0.5):
        return None
    du_axis, dv_axis = uv[1] - uv[0]
    yaw_deg = math.degrees(math.atan2(-du_axis, -dv_axis))
    offset_u, offset_v, height = u - camera.cx, v - camera.cy, state.height_m
    if noise is not None:
        if rng is None:
            raise ValueError("observe_marker: measurement noise needs an rng")
        offset_u += rng.normal(0.0, noise.centre_px)
        offset_v += rng.normal(0.0, noise.centre_px)
        yaw_deg = _wrap_deg(yaw_deg + rng.normal(0.0, noise.yaw_deg))
        height += rng.normal(0.0, noise.height_m)
    return MarkerObservation(float(offset_u), float(offset_v), float(yaw_deg), float(height))


# ---------------------------------------------------------------------------
# Control


def _wrap_deg(angle: float) -> float:
    """Into (-180, 180]."""
    return 180.0 - (180.0 - angle) % 360.0


class PidController:
    """One loop: P and I on the dead-banded error, D on the (filtered)
    measurement so that a jump of the setpoint gives no kick, conditional
    integration plus an integral clamp as anti-windup, saturated output.

    With `wrap_deg`, errors and measurement differences are angles in degrees
    taken the short way round.
    """

    def __init__(self, config: PidConfig, wrap_deg: bool = False):
        self.config = config
        self.wrap_deg = wrap_deg
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self._last_measurement: float | None = None
        self._derivative = 0.0

    def forget_measurement(self) -> None:
        """After a gap in the measurements: keep the integral, restart the derivative."""
        self._last_measurement = None
        self._derivative = 0.0

    def update(self, setpoint: float, measurement: float, dt_s: float) -> float:
        if not dt_s > 0:
            raise ValueError(f"dt_s: expected > 0 seconds, got {dt_s}")
        c = self.config
        error = setpoint - measurement
        if self.wrap_deg:
            error = _wrap_deg(error)
        if abs(error) < c.dead_band:
            error = 0.0

        if self._last_measurement is None:
            raw_rate = 0.0
        else:
            change = measurement - self._last_measurement
            raw_rate = -(_wrap_deg(change) if self.wrap_deg else change) / dt_s
        self._last_measurement = measurement
        alpha = dt_s / (c.derivative_tau_s + dt_s)
        self._derivative += alpha * (raw_rate - self._derivative)

        p, d = c.kp * error, c.kd * self._derivative
        if c.ki > 0:
            candidate = self.integral + error * dt_s
            unclamped = p + c.ki * candidate + d
            # integrate only while that does not drive a saturated output further out
            if abs(unclamped) <= c.output_limit or np.sign(error) != np.sign(unclamped):
                self.integral = candidate
            bound = c.output_limit / c.ki
            self.integral = float(np.clip(self.integral, -bound, bound))
        return float(np.clip(p + c.ki * self.integral + d, -c.output_limit, c.output_limit))


class MarkerFollower:
    """The thesis's decoupled follower: marker image offset, marker yaw and
    height to a virtual-stick command. No marker in view: hover, keeping the
    integrals."""

    def __init__(self, config: FollowerConfig = FollowerConfig()):
        self.config = config
        self.x = PidController(config.x)
        self.y = PidController(config.y)
        self.yaw = PidController(config.yaw, wrap_deg=True)
        self.height = PidController(config.height)

    def reset(self) -> None:
        for loop in (self.x, self.y, self.yaw, self.height):
            loop.reset()

    def update(self, observation: MarkerObservation | None, dt_s: float) -> VelocityCommand:
        if observation is None:
            for loop in (self.x, self.y, self.yaw, self.height):
                loop.forget_measurement()
            return HOVER
        o = observation
        # Each loop's measurement is the drone's offset from where it wants to
        # be, signed along the loop's output: a marker right of centre means the
        # drone sits left of it and must fly right.
        right = self.x.update(0.0, -o.offset_u_px, dt_s)
        backward = self.y.update(0.0, -o.offset_v_px, dt_s)
        yaw_rate = self.yaw.update(0.0, -o.yaw_in_image_deg, dt_s)
        up = self.height.update(self.config.hold_height_m, o.height_m, dt_s)
        return VelocityCommand(forward_mps=-backward, left_mps=-right, up_mps=up, yaw_rate_dps=yaw_rate)


# ---------------------------------------------------------------------------
# Closed loop


@dataclass(frozen=True)
class FollowResult:
    """The drone's flight while following the target, sampled at the target's times."""

    t_s: np.ndarray
    """(N,) seconds, as given."""
    poses: np.ndarray
    """(N, 4): px_m, py_m, yaw_rad (continuous, not wrapped), height_m, site frame."""
    visible: np.ndarray
    """(N,) bool: the marker centre was inside the image (noise-free geometry)."""
    commands: np.ndarray
    """(N, 4): the command in force, forward_mps, left_mps, up_mps, yaw_rate_dps."""

    def states(self) -> list[DroneState]:
        """The poses as DroneStates (velocities are not kept: zero)."""
        return [DroneState(float(t), *map(float, p)) for t, p in zip(self.t_s, self.poses)]

    def site_T_cam(self) -> np.ndarray:
        """(N, 4, 4) nadir camera poses."""
        return np.stack([site_T_cam_from_drone(p) for p in self.poses])


def _target_at(t: float, t_s: np.ndarray, xy_yaw_unwrapped: np.ndarray) -> np.ndarray:
    return np.array([np.interp(t, t_s, xy_yaw_unwrapped[:, k]) for k in range(3)])


def follow_trajectory(
    target_xy_yaw: np.ndarray,
    t_s: np.ndarray,
    config: SimulationConfig = SimulationConfig(),
    rng: np.random.Generator | None = None,
    initial: DroneState | None = None,
) -> FollowResult:
    """Fly the follower after a roof marker and return the drone at every t_s.

    target_xy_yaw: (N, 3) marker centre site x, y (m) and the marker's x-axis
    yaw (rad, counter-clockwise from site x), linearly interpolated between
    samples; the marker lies config.marker_height_m above the ground.
    t_s: (N,) strictly increasing seconds. initial: the drone at t_s[0]
    (default: above the marker, heading along it, at the hold height, at rest).
    rng drives the disturbance and the measurement noise; needed when either is
    configured.
    """
    target = np.asarray(target_xy_yaw, dtype=np.float64)
    times = np.asarray(t_s, dtype=np.float64)
    if target.ndim != 2 or target.shape[1] != 3 or target.shape[0] < 1:
        raise ValueError(f"target_xy_yaw: expected shape (N, 3), got {target.shape}")
    if times.shape != (target.shape[0],):
        raise ValueError(f"t_s: expected shape ({target.shape[0]},), got {times.shape}")
    if not (np.all(np.isfinite(target)) and np.all(np.isfinite(times))):
        raise ValueError("target_xy_yaw, t_s: expected finite numbers")
    if np.any(np.diff(times) <= 0):
        raise ValueError("t_s: expected strictly increasing times")
    if (config.disturbance is not None or config.noise is not None) and rng is None:
        raise ValueError("follow_trajectory: a disturbance or measurement noise needs an rng")

    target = target.copy()
    target[:, 2] = np.unwrap(target[:, 2])
    disturbance = None if config.disturbance is None else sample_disturbance(config.disturbance, rng)
    if initial is None:
        x0, y0, yaw0 = target[0]
        initial = DroneState(float(times[0]), float(x0), float(y0), float(yaw0), config.follower.hold_height_m)
    elif not math.isclose(initial.t_s, times[0], abs_tol=1e-9):
        raise ValueError(f"initial.t_s: expected t_s[0] = {times[0]}, got {initial.t_s}")

    follower = MarkerFollower(config.follower)
    period = 1.0 / config.control_rate_hz
    pending: deque[tuple[float, MarkerObservation | None]] = deque()
    command = HOVER
    state = initial

    def advance(s: DroneState, until: float) -> DroneState:
        span = until - s.t_s
        if span <= 0:
            return s
        n = max(1, math.ceil(span / config.physics_dt_s - 1e-9))
        for _ in range(n):
            s = step(s, command, span / n, config.dynamics, disturbance)
        return s

    def marker_site(t: float) -> tuple[np.ndarray, float]:
        x, y, yaw = _target_at(t, times, target)
        return np.array([x, y, config.marker_height_m]), float(yaw)

    poses = np.empty((times.size, 4))
    visible = np.zeros(times.size, dtype=bool)
    commands = np.empty((times.size, 4))
    tick = 0
    next_control = times[0]
    latest: MarkerObservation | None = None
    for i, t_frame in enumerate(times):
        while next_control <= t_frame + 1e-9:
            state = advance(state, next_control)
            centre, yaw = marker_site(next_control)
            pending.append((next_control, observe_marker(state, centre, yaw, config.camera, config.noise, rng)))
            # the follower acts on the newest image at least latency_s old
            # (so the latency rounds up to whole control periods); none yet: hover
            fresh = False
            while pending and pending[0][0] <= next_control - config.latency_s + 1e-9:
                latest, fresh = pending.popleft()[1], True
            if fresh:
                command = follower.update(latest, period)
            tick += 1
            next_control = times[0] + tick * period
        state = advance(state, float(t_frame))
        poses[i] = state.pose
        centre, yaw = marker_site(float(t_frame))
        visible[i] = observe_marker(state, centre, yaw, config.camera) is not None
        commands[i] = command.as_array()
    return FollowResult(times.copy(), poses, visible, commands)


# ---------------------------------------------------------------------------
# Step-response figures


@dataclass(frozen=True)
class StepMetrics:
    """Classical step-response figures, times from the step."""

    rise_time_s: float | None
    """From 10 % to 90 % of the way to the final value; None if 90 % is never reached."""
    settling_time_s: float | None
    """Last time outside the band around the final value; None if still outside at the end."""
    peak: float
    """Extreme value in the direction of the step (response units)."""
    peak_time_s: float
    overshoot_pct: float
    """(peak - final) / (final - initial) x 100, 0 when the response never passes the final value."""
    final: float
    """The final value the figures refer to."""


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """First time the normalised response y reaches level, linearly interpolated."""
    above = np.nonzero(y >= level)[0]
    if above.size == 0:
        return None
    k = int(above[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1]))


def step_response_metrics(
    t_s: np.ndarray,
    y: np.ndarray,
    initial: float | None = None,
    final: float | None = None,
    band: float = 0.02,
) -> StepMetrics:
    """Rise time (10-90 %), settling time (|y - final| <= band x |step|),
    peak and percent overshoot of a step response sampled at t_s, the step at
    t_s[0]. initial defaults to y[0], final to y[-1] (the settled value, as
    MATLAB's stepinfo takes it); pass final explicitly to measure against the
    commanded value instead."""
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if t.ndim != 1 or t.shape != y.shape or t.size < 2:
        raise ValueError(f"t_s, y: expected two 1-D arrays of the same length >= 2, got {t.shape} and {y.shape}")
    y0 = float(y[0]) if initial is None else float(initial)
    yf = float(y[-1]) if final is None else float(final)
    size = yf - y0
    if size == 0:
        raise ValueError("step_response_metrics: the step has zero size (final == initial)")
    t = t - t[0]
    n = (y - y0) / size  # 0 before, 1 at the final value, whatever the sign of the step
    t10, t90 = _crossing(t, n, 0.1), _crossing(t, n, 0.9)
    rise = None if t10 is None or t90 is None else t90 - t10
    outside = np.nonzero(np.abs(n - 1.0) > band)[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == n.size - 1:
        settling = None
    else:
        k = int(outside[-1])
        # interpolate where the response enters the band for good
        edge = 1.0 + band * np.sign(n[k] - 1.0)
        settling = float(t[k] + (edge - n[k]) / (n[k + 1] - n[k]) * (t[k + 1] - t[k]))
    k_peak = int(np.argmax(n))
    overshoot = max(0.0, float(n[k_peak]) - 1.0) * 100.0
    return StepMetrics(rise, settling, float(y[k_peak]), float(t[k_peak]), overshoot, yf)
