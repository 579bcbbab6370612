"""The paving paper's field test as a simulated flight, with all of its truth.

An 8 m wide road runs east (site x); ten 0.50 m feature markers lie flat one
every 5 m, alternately beside its north and south edges (so not collinear), and
are surveyed with 5 cm noise. A roller (marker 1.10 m above the ground) or a
trolley works back and forth along the road in lanes, with smooth (raised
cosine) accelerations and stops to reverse. A 4K DJI-like camera looks straight
down, image top to the north, hovering with a slow jitter or following the
target: by default with the parking thesis's PID follower (datasets/drone.py,
`PidFollowPath`), or with an idealised smooth follower (`FollowPath`). Any
other flight plugs in through `simulate_paving(..., camera_path_factory=...)`.

Everything is a plane, rendered exactly by skygraph.datasets.render; the truth is the
same geometry the renderer uses, so they cannot disagree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Callable

import numpy as np

from skygraph.datasets.drone import (
    DisturbanceConfig, FollowCamera, FollowerConfig, FollowResult, MeasurementNoise, SimulationConfig, follow_trajectory,
    site_T_cam_from_drone,
)
from skygraph.datasets.render import Degradations, PlanarRenderer, finish_image, render_exposure, undistorted_rays
from skygraph.datasets.scene import (
    LENSES, NADIR_R, CalibrationError, ImageTexture, PinholeCamera, Rig, Scene, Surface, UniformTexture, aruco_dictionary,
    box_surfaces, flat_pose, flat_poses, fractal_noise, invert, marker_area_ratio, marker_corners_site, marker_surface,
    fisheye_4k_camera, polygon_texture, pose, rot_x, rot_y, rot_z,
)

#: (time s) -> site_T_cam, 4x4 (OpenCV camera axes to site axes).
CameraPath = Callable[[float], np.ndarray]

FOLLOW_MODES = ("pid", "smooth")
"""pid: the parking thesis's decoupled PID follower flying datasets/drone.py's
drone (nadir camera, yaws as the controller says, lags, altitude wander);
smooth: a critically damped follower with velocity feed-forward at an exact
height (keeps up at cruise; the one that can tilt the gimbal)."""

DEFAULT_ORIGIN_LLA = (52.23631, 6.86102, 85.0)
"""WGS84 origin of the simulated site's ENU frame: latitude, longitude (deg),
ellipsoidal height (m); a road near Enschede (NL), ~38 m above sea level."""


def dji_4k_camera() -> PinholeCamera:
    """A DJI-like 4K camera: 3840x2160, 84 deg diagonal field of view, mild barrel
    distortion and a principal point a few pixels off centre, as calibrations show."""
    width, height = 3840, 2160
    focal = (math.hypot(width, height) / 2) / math.tan(math.radians(84.0 / 2))
    K = np.array([[focal, 0.0, (width - 1) / 2 + 6.3], [0.0, focal, (height - 1) / 2 - 4.1], [0.0, 0.0, 1.0]])
    return PinholeCamera(width, height, K, np.array([-0.102, 0.052, 0.00021, -0.00034, -0.011]))


def paving_camera(config: "PavingConfig") -> PinholeCamera:
    """The config's lens (dji_4k_camera or the fisheye) scaled to its width_px (global shutter)."""
    base = fisheye_4k_camera() if config.lens == "fisheye" else dji_4k_camera()
    return base.scaled(config.width_px / 3840)


# ---------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class TargetPreset:
    """The equipment a target marker is fixed to."""

    kind: str
    """Site kind (roller, paver, vehicle, other): sets the tracker's motion limits."""
    marker_height_m: float
    working_width_m: float
    body_length_m: float
    body_width_m: float
    body_offset_m: float
    """Body centre ahead (+) or behind (-) the marker, along the forward axis."""
    drum_diameter_m: float = 0.0
    """Drums ahead of and behind the body (0: none)."""


TARGET_PRESETS: dict[str, TargetPreset] = {
    "roller": TargetPreset("roller", 1.10, 2.0, 3.2, 1.9, -0.3, drum_diameter_m=1.1),
    "trolley": TargetPreset("other", 0.85, 0.6, 1.0, 0.8, -0.1),
}


@dataclass(frozen=True)
class PavingConfig:
    """One simulated paving flight. Defaults follow the paving paper's field test."""

    seed: int = 0
    """Everything random (layout, survey noise, jitter, sensor noise) follows from it."""
    frames: int = 250
    fps: float = 25.0
    width_px: int = 3840
    """Image width; the 4K camera is scaled to it (K scaled, distortion kept)."""
    lens: str = "pinhole"
    """pinhole: dji_4k_camera (84 deg diagonal, radial-tangential distortion); fisheye:
    scene.fisheye_4k_camera (100 deg across, OpenCV's equidistant model)."""
    readout_time_s: float = 0.0
    """Rolling-shutter readout, seconds (0: a global shutter): image row r is exposed
    r / height x readout after the frame's time, rendered exactly row by row; under
    1 / fps. The truth stays at each frame's time (row 0)."""
    altitude_m: float = 20.0
    """Camera height above the road."""
    follow: bool = False
    """Follow the target instead of hovering over the section."""
    follow_mode: str = "pid"
    """How it follows: a FOLLOW_MODES name."""
    target: str = "roller"
    """A TARGET_PRESETS name: roller (marker 1.10 m up) or trolley."""
    speed_mps: float = 1.5
    """Cruising speed of the target, metres per second."""
    degradations: Degradations = field(default_factory=Degradations)
    calibration_error: CalibrationError = field(default_factory=CalibrationError)
    """What camera.yaml gets wrong (nothing by default)."""
    survey_sigma_m: float = 0.05
    """1-sigma of the survey noise on each feature marker, per axis."""
    dictionary: str = "DICT_6X6_250"
    marker_size_m: float = 0.50
    marker_count: int = 10
    marker_spacing_m: float = 5.0
    road_width_m: float = 8.0
    pass_length_m: float | None = None
    """Length of a pass; None: fit the hover view (or 25 m when following)."""
    hover_jitter_m: float = 0.03
    """RMS of the slow position wander, per horizontal axis."""
    hover_jitter_deg: float = 0.5
    """RMS of the slow attitude wander, per axis."""
    gimbal_pitch_deg: float = -90.0
    """-90 looks straight down; -80 tilts the view 10 deg to the north."""
    supersample: int = 4
    """Sub-samples per pixel per axis for markers and equipment (2, 4, 8 sit exactly
    on remap's 1/32 px grid: edges right to ~0.005 px at 4)."""
    origin_lla: tuple[float, float, float] = DEFAULT_ORIGIN_LLA
    """Geodetic origin of the site's ENU frame (lat deg, lon deg, ellipsoidal height m),
    for the GNSS outputs; the truth stays in ENU."""

    def __post_init__(self):
        checks = (
            ("frames", self.frames >= 1, "at least 1"), ("fps", 1 <= self.fps <= 240, "1..240 frames per second"),
            ("width_px", 64 <= self.width_px <= 7680, "64..7680 pixels"),
            ("lens", self.lens in LENSES, " or ".join(LENSES)),
            ("readout_time_s", 0 <= self.readout_time_s and self.readout_time_s * self.fps < 1,
             f"0 <= readout < the frame interval ({1 / max(self.fps, 1):.4g} s at {self.fps:g} fps)"),
            ("altitude_m", 3 <= self.altitude_m <= 150, "3..150 metres"),
            ("speed_mps", 0.1 <= self.speed_mps <= 6, "0.1..6 m/s"),
            ("survey_sigma_m", self.survey_sigma_m > 0, "> 0 metres"),
            ("marker_size_m", 0.05 <= self.marker_size_m <= 3, "0.05..3 metres"),
            ("marker_count", self.marker_count >= 1, "at least 1"),
            ("marker_spacing_m", self.marker_spacing_m > self.marker_size_m, "more than the marker size"),
            ("road_width_m", 1 <= self.road_width_m <= 40, "1..40 metres"),
            ("pass_length_m", self.pass_length_m is None or 1 <= self.pass_length_m <= 500, "1..500 metres"),
            ("hover_jitter_m", 0 <= self.hover_jitter_m <= 2, "0..2 metres"),
            ("hover_jitter_deg", 0 <= self.hover_jitter_deg <= 10, "0..10 degrees"),
            ("gimbal_pitch_deg", -90 <= self.gimbal_pitch_deg <= -45, "-90 (down) .. -45 degrees"),
            ("supersample", 1 <= self.supersample <= 8, "1..8"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)}")
        if self.follow_mode not in FOLLOW_MODES:
            raise ValueError(f"follow_mode: expected one of {', '.join(FOLLOW_MODES)}, got {self.follow_mode!r}")
        if self.follow and self.follow_mode == "pid" and self.gimbal_pitch_deg != -90.0:
            raise ValueError(f"gimbal_pitch_deg: expected -90 with the pid follower (its drone flies a nadir camera; "
                             f"follow mode smooth can tilt), got {self.gimbal_pitch_deg}")
        lat, lon, alt = (float(v) for v in self.origin_lla) if len(self.origin_lla) == 3 else (math.nan,) * 3
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1000 <= alt <= 10000):
            raise ValueError(f"origin_lla: expected latitude -90..90, longitude -180..180 degrees and a height of "
                             f"-1000..10000 m, got {tuple(self.origin_lla)}")
        if self.target not in TARGET_PRESETS:
            raise ValueError(f"target: expected one of {', '.join(TARGET_PRESETS)}, got {self.target!r}")
        if self.altitude_m < TARGET_PRESETS[self.target].marker_height_m + 2:
            raise ValueError(f"altitude_m: expected at least 2 m above the target marker, got {self.altitude_m}")
        try:
            aruco_dictionary(self.dictionary)
        except ValueError as exc:
            raise ValueError(f"dictionary: {exc}") from None

    @property
    def duration_s(self) -> float:
        return self.frames / self.fps

    @property
    def preset(self) -> TargetPreset:
        return TARGET_PRESETS[self.target]


# ---------------------------------------------------------------------------
# motion


@dataclass(frozen=True, eq=False)
class SmoothNoise:
    """A slow random wander: a sum of sinusoids with random frequencies (1/f
    amplitudes) and phases, scaled to `rms`. Smooth at every derivative and
    defined at any time, so sub-frame renders (motion blur) agree with frames."""

    rms: float
    rng: np.random.Generator
    f_min_hz: float = 0.03
    f_max_hz: float = 0.5
    terms: int = 8
    _freq: np.ndarray = field(init=False, repr=False)
    _amp: np.ndarray = field(init=False, repr=False)
    _phase: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        freq = np.exp(self.rng.uniform(math.log(self.f_min_hz), math.log(self.f_max_hz), self.terms))
        amp = 1.0 / freq
        amp *= self.rms / math.sqrt(np.sum(amp ** 2) / 2) if self.rms > 0 else 0.0
        object.__setattr__(self, "_freq", freq)
        object.__setattr__(self, "_amp", amp)
        object.__setattr__(self, "_phase", self.rng.uniform(0, 2 * math.pi, self.terms))

    def __call__(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)[..., None]
        return np.sum(self._amp * np.sin(2 * math.pi * self._freq * t + self._phase), axis=-1)


def _ramp_distance(tau: np.ndarray, v: float, ramp_s: float) -> np.ndarray:
    """Distance covered from rest while speeding up as v (1 - cos(pi tau / T)) / 2."""
    return 0.5 * v * (tau - ramp_s / math.pi * np.sin(math.pi * tau / ramp_s))


@dataclass(frozen=True, eq=False)
class PassPattern:
    """Back-and-forth passes along the road (site x), in lanes across it.

    A pass starts and ends at rest, with raised-cosine speed ramps (peak
    acceleration `accel_mps2`), then waits `dwell_s` before going back. Every
    second pass shifts to the next lane (zig-zag across the road) with a smooth
    (quintic) lateral move in its first 60 %. Rollers reverse without turning: the
    machine keeps facing east, so its yaw only follows the lateral moves.
    """

    x_start_m: float
    x_end_m: float
    lanes_y_m: tuple[float, ...]
    speed_mps: float
    accel_mps2: float = 0.6
    dwell_s: float = 1.2
    time_offset_s: float = 0.0
    """Pattern time at flight time 0 (so the flight can start mid-pass)."""

    @property
    def length_m(self) -> float:
        return self.x_end_m - self.x_start_m

    @cached_property
    def profile(self) -> tuple[float, float, float]:
        """(cruise speed, ramp time, pass time) for one pass."""
        v = self.speed_mps
        ramp = math.pi * v / (2 * self.accel_mps2)
        if v * ramp > self.length_m:  # too short to reach full speed
            v = math.sqrt(2 * self.accel_mps2 * self.length_m / math.pi)
            ramp = math.pi * v / (2 * self.accel_mps2)
        return v, ramp, self.length_m / v + ramp

    def _lane(self, k: np.ndarray) -> np.ndarray:
        n = len(self.lanes_y_m)
        if n == 1:
            return np.full(k.shape, self.lanes_y_m[0])
        cycle = 2 * (n - 1)
        step = (k // 2) % cycle
        index = np.where(step < n, step, cycle - step)
        return np.asarray(self.lanes_y_m)[index]

    def state(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xy Nx2 of the marker's ground point, yaw N rad, velocity Nx2 m/s) at flight times."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64)) + self.time_offset_s
        v, ramp, pass_s = self.profile
        period = pass_s + self.dwell_s
        k = np.floor(np.maximum(t, 0) / period).astype(np.int64)
        tau = np.clip(np.maximum(t, 0) - k * period, 0, pass_s)
        length = self.length_m
        s = np.where(tau < ramp, _ramp_distance(tau, v, ramp),
                     np.where(tau > pass_s - ramp, length - _ramp_distance(pass_s - tau, v, ramp), v * ramp / 2 + v * (tau - ramp)))
        ds = np.where(tau < ramp, 0.5 * v * (1 - np.cos(math.pi * tau / ramp)),
                      np.where(tau > pass_s - ramp, 0.5 * v * (1 - np.cos(math.pi * (pass_s - tau) / ramp)), v))
        forward = (k % 2 == 0)
        direction = np.where(forward, 1.0, -1.0)
        x = np.where(forward, self.x_start_m + s, self.x_end_m - s)
        y_from, y_to = self._lane(k - 1), self._lane(k)
        y_from = np.where(k == 0, y_to, y_from)
        u = np.clip(s / (0.6 * length), 0, 1)
        smooth = u ** 3 * (10 - 15 * u + 6 * u * u)
        dsmooth_ds = np.where((u > 0) & (u < 1), 30 * u * u * (1 - u) ** 2 / (0.6 * length), 0.0)
        y = y_from + (y_to - y_from) * smooth
        dy_ds = (y_to - y_from) * dsmooth_ds
        yaw = np.arctan2(direction * dy_ds, 1.0)  # the forward axis leads going east, trails reversing
        velocity = np.column_stack([direction * ds, dy_ds * ds])
        return np.column_stack([x, y]), yaw, velocity


@dataclass(frozen=True, eq=False)
class TargetPath:
    """A target marker's motion: its centre at a fixed height over a ground path."""

    pattern: PassPattern
    marker_height_m: float

    def site_T_body(self, t_s: float) -> np.ndarray:
        """Body frame: origin on the ground below the marker centre, x forward, z up."""
        xy, yaw, _ = self.pattern.state(t_s)
        return flat_pose(xy[0, 0], xy[0, 1], 0.0, yaw[0])

    def site_T_bodies(self, t_s: np.ndarray) -> np.ndarray:
        """(n, 4, 4) site_T_body at n times at once (a rolling shutter's rows)."""
        xy, yaw, _ = self.pattern.state(t_s)
        return flat_poses(xy[:, 0], xy[:, 1], 0.0, yaw)

    def site_t_marker(self, t_s) -> np.ndarray:
        xy, _, _ = self.pattern.state(t_s)
        return np.column_stack([xy, np.full(len(xy), self.marker_height_m)])


@dataclass(frozen=True, eq=False)
class HoverPath:
    """A drone holding position: the camera over `centre_xy_m` at `altitude_m`,
    with a slow random wander of position and attitude."""

    centre_xy_m: tuple[float, float]
    altitude_m: float
    jitter: tuple[SmoothNoise, ...]
    """x, y, z (m) and rotations about camera x, y, z (rad)."""
    tilt_rad: float = 0.0
    """Gimbal tilt from straight down, towards the image top."""
    yaw_rad: float = 0.0
    """Heading of the image top, counter-clockwise from north."""

    def centre_at(self, t_s: float) -> np.ndarray:
        return np.array([self.centre_xy_m[0], self.centre_xy_m[1], self.altitude_m])

    def __call__(self, t_s: float) -> np.ndarray:
        jx, jy, jz, rx, ry, rz = (float(j(t_s)) for j in self.jitter)
        site_R_cam = rot_z(self.yaw_rad) @ NADIR_R @ rot_x(self.tilt_rad) @ rot_x(rx) @ rot_y(ry) @ rot_z(rz)
        return pose(site_R_cam, self.centre_at(t_s) + (jx, jy, jz))


@dataclass(frozen=True, eq=False)
class FollowPath(HoverPath):
    """A drone following the target's ground position: a critically damped
    second-order follower (natural frequency `omega_rad_s`) on the target's position
    and velocity, so it keeps up at cruise and lags only while the target speeds
    up, slows or reverses; plus the hover wander."""

    target: TargetPath | None = None
    omega_rad_s: float = 0.8
    t_end_s: float = 0.0
    _grid: tuple = field(init=False, repr=False)

    def __post_init__(self):
        dt = 0.01
        t = np.arange(-1.0, self.t_end_s + 1.0 + dt, dt)  # a margin for exposures around the first and last frames
        target_xy, _, target_v = self.target.pattern.state(t)
        xy = np.empty_like(target_xy)
        p, v = target_xy[0].copy(), target_v[0].copy()
        w = self.omega_rad_s
        for i in range(len(t)):
            xy[i] = p
            a = w * w * (target_xy[i] - p) + 2 * w * (target_v[i] - v)
            v = v + a * dt
            p = p + v * dt
        object.__setattr__(self, "_grid", (t, xy))

    def centre_at(self, t_s: float) -> np.ndarray:
        t, xy = self._grid
        # A tilted camera stands back so that its optical axis meets the target's ground point.
        back = self.altitude_m * math.tan(self.tilt_rad)
        return np.array([np.interp(t_s, t, xy[:, 0]) + back * math.sin(self.yaw_rad),
                         np.interp(t_s, t, xy[:, 1]) - back * math.cos(self.yaw_rad), self.altitude_m])


FOLLOW_HEADING_OFFSET_RAD = math.pi / 2
"""The follower's yaw loop turns the drone's heading (the image top) onto the
marker's x axis; it is given the marker's yaw plus this, as for a roof marker
mounted turned (vehicle.yaml's marker_yaw_deg), so that the image top points
north while the roller faces east: the road along the image's long side, as in
the hover."""

PID_PREROLL_S = 10.0
"""The drone has followed for this long when the video starts (from rest, above
the marker), so the first frame already shows the follower's steady lag."""


@dataclass(frozen=True, eq=False)
class PidFollowPath:
    """The parking thesis's follower flying after the target (datasets/drone.py):
    decoupled PID loops on the marker's image offset, image yaw and height (the
    thesis's gains for this focal length, its dead bands and output limits),
    first-order virtual-stick lag, gusts, an altitude wander of up to 1 m (which
    the height loop, 0.25 m dead band, holds to a few decimetres), image
    measurement noise. The drone is simulated on a 10 ms grid; the camera
    pose between grid points is interpolated (position, yaw, height linearly)."""

    result: FollowResult
    """The drone on the grid: poses (x, y, yaw, height), commands, visibility."""

    def pose_at(self, t_s: float) -> np.ndarray:
        """[x_m, y_m, yaw_rad, height_m] of the drone at flight time t_s."""
        t, poses = self.result.t_s, self.result.poses
        return np.array([np.interp(t_s, t, poses[:, k]) for k in range(4)])

    def __call__(self, t_s: float) -> np.ndarray:
        return site_T_cam_from_drone(self.pose_at(t_s))


def pid_follow_path(target: TargetPath, config: PavingConfig, rng: np.random.Generator,
                    camera: PinholeCamera | None = None) -> PidFollowPath:
    """Fly the thesis's follower after `target` over the whole flight (plus the
    pre-roll and a second's margin for exposures). `camera` (default: the
    config's) sets the follower's focal length and image size; the follower holds
    config.altitude_m above the ground."""
    camera = camera or paving_camera(config)
    fx = float(camera.camera_matrix[0, 0])
    sim = SimulationConfig(
        camera=FollowCamera(fx, camera.width_px, camera.height_px),
        follower=FollowerConfig(hold_height_m=config.altitude_m).for_focal_length(fx),
        marker_height_m=target.marker_height_m, disturbance=DisturbanceConfig(), noise=MeasurementNoise(),
    )
    dt = sim.physics_dt_s
    t = np.arange(-PID_PREROLL_S, config.duration_s + 1.0 + dt / 2, dt)
    xy, yaw, _ = target.pattern.state(t)
    return PidFollowPath(follow_trajectory(np.column_stack([xy, yaw + FOLLOW_HEADING_OFFSET_RAD]), t, sim, rng))


# ---------------------------------------------------------------------------
# truth


@dataclass(frozen=True, eq=False)
class MarkerTruth:
    """A feature marker as it lies and as it was surveyed."""

    marker_id: int
    size_m: float
    site_T_marker: np.ndarray
    """True pose, 4x4 (flat on the ground, a random yaw)."""
    surveyed_site_t_marker: np.ndarray
    """The survey's (noisy) centre, metres."""
    sigma_m: float

    @property
    def site_t_marker(self) -> np.ndarray:
        return self.site_T_marker[:3, 3]

    def corners_site(self) -> np.ndarray:
        return marker_corners_site(self.site_T_marker, self.size_m)


@dataclass(frozen=True, eq=False)
class TargetTruth:
    name: str
    marker_id: int
    marker_size_m: float
    marker_height_m: float
    kind: str
    working_width_m: float
    site_t_target: np.ndarray
    """Fx3 marker centre per frame, site frame, metres."""
    yaw_rad: np.ndarray
    """F headings of the marker's x axis, counter-clockwise from east."""
    path: TargetPath

    def site_T_marker(self, frame: int) -> np.ndarray:
        return flat_pose(*self.site_t_target[frame], self.yaw_rad[frame])


@dataclass(frozen=True, eq=False)
class PavingFlight:
    """A simulated flight: its truth per frame and a renderer for its frames."""

    config: PavingConfig
    camera: PinholeCamera
    """The true camera the frames are rendered with."""
    reported_camera: PinholeCamera
    """What camera.yaml says (the truth unless config.calibration_error)."""
    markers: tuple[MarkerTruth, ...]
    targets: tuple[TargetTruth, ...]
    t_s: np.ndarray
    """F frame times, seconds (frame / fps; the middle of each exposure)."""
    site_T_cam: np.ndarray
    """Fx4x4 camera poses (OpenCV camera axes to site axes)."""
    scene: Scene
    camera_path: CameraPath
    distractor_ids: tuple[int, ...]
    """Ids of the stray markers on the ground (not in the site)."""
    gain: SmoothNoise

    @property
    def frames(self) -> int:
        return len(self.t_s)

    @cached_property
    def renderer(self) -> PlanarRenderer:
        return PlanarRenderer(self.camera, self.config.supersample)

    def render_frame(self, frame: int) -> np.ndarray:
        """The 8-bit BGR image of one frame, degraded as configured. Deterministic:
        the same frame always renders the same, in any order."""
        if not 0 <= frame < self.frames:
            raise IndexError(f"frame {frame} outside 0..{self.frames - 1}")
        d = self.config.degradations
        t = float(self.t_s[frame])
        linear = render_exposure(self.renderer, self.scene, self.camera_path, t, d.exposure_s)
        rng = np.random.default_rng([self.config.seed, 0x5E, frame])
        return finish_image(linear, d, 1.0 + float(self.gain(t)), rng)

    def area_ratios(self, frame: int) -> dict[int, float]:
        """S_m of every marker (features and targets) wholly in view in a frame, by id."""
        cam_T_site = invert(self.site_T_cam[frame])
        out = {}
        for m in self.markers:
            out[m.marker_id] = marker_area_ratio(self.camera, cam_T_site, m.corners_site())
        for target in self.targets:
            out[target.marker_id] = marker_area_ratio(
                self.camera, cam_T_site, marker_corners_site(target.site_T_marker(frame), target.marker_size_m))
        return {k: v for k, v in out.items() if np.isfinite(v)}

    def target_visible(self, target: TargetTruth) -> np.ndarray:
        """F booleans: the target marker wholly in the image."""
        return np.array([target.marker_id in self.area_ratios(i) for i in range(self.frames)])

    def feature_area_ratio(self) -> float:
        """Mean S_m of the feature markers in view over the flight (every 10th frame)."""
        values = [v for i in range(0, self.frames, 10) for k, v in self.area_ratios(i).items()
                  if k in {m.marker_id for m in self.markers}]
        return float(np.mean(values)) if values else float("nan")


# ---------------------------------------------------------------------------
# building the flight


def simulate_paving(config: PavingConfig,
                    camera_path_factory: Callable[[TargetPath, PavingConfig, np.random.Generator], CameraPath] | None = None,
                    ) -> PavingFlight:
    """Lay out the site, plan the target's passes and the flight, build the scene.

    `camera_path_factory(target_path, config, rng)` replaces the built-in hover /
    follow flight (for instance with a PID-controlled drone); it gets the true
    target motion and must return a function of time giving site_T_cam.
    """
    rng = np.random.default_rng(config.seed)
    rng_layout, rng_survey, rng_motion, rng_scene = (np.random.default_rng(s) for s in rng.integers(0, 2**63, 4))
    camera = replace(paving_camera(config), readout_time_s=config.readout_time_s)
    reported = config.calibration_error.apply(camera)
    preset = config.preset
    n_ids = len(aruco_dictionary(config.dictionary).bytesList)
    target_id, first_feature_id = 0, 10
    if n_ids < first_feature_id + config.marker_count + 1:
        raise ValueError(f"dictionary: {config.dictionary} has {n_ids} markers, too few for {config.marker_count} feature markers")

    markers = _lay_out_markers(config, rng_layout, rng_survey, first_feature_id)
    x_mid = (config.marker_count - 1) * config.marker_spacing_m / 2
    footprint = _footprint_m(camera, config.altitude_m)
    length = config.pass_length_m
    if length is None:
        length = 25.0 if config.follow else float(np.clip(0.65 * footprint[0] - preset.body_length_m, 3.0, 25.0))
    half_road = config.road_width_m / 2
    lane_half = max(0.0, half_road - preset.working_width_m / 2 - 0.1)
    lanes = tuple(np.linspace(-lane_half, lane_half, max(1, math.ceil(2 * lane_half / (0.9 * preset.working_width_m)) + 1)))
    pattern = PassPattern(x_mid - length / 2, x_mid + length / 2, lanes, config.speed_mps)
    # Start cruising, a random way into the first pass, so short runs see motion.
    v, ramp, pass_s = pattern.profile
    pattern = PassPattern(pattern.x_start_m, pattern.x_end_m, lanes, config.speed_mps,
                          time_offset_s=float(rng_motion.uniform(ramp, max(ramp, pass_s - ramp - 1.0))))
    target_path = TargetPath(pattern, preset.marker_height_m)

    if camera_path_factory is not None:
        camera_path = camera_path_factory(target_path, config, rng_motion)
    else:
        jitter = tuple(SmoothNoise(rms, rng_motion) for rms in (
            config.hover_jitter_m, config.hover_jitter_m, config.hover_jitter_m / 2,
            *(math.radians(config.hover_jitter_deg),) * 3))
        tilt = math.radians(config.gimbal_pitch_deg + 90.0)
        if config.follow and config.follow_mode == "pid":
            camera_path = pid_follow_path(target_path, config, rng_motion, camera)
        elif config.follow:
            camera_path = FollowPath((0.0, 0.0), config.altitude_m, jitter, tilt, target=target_path, t_end_s=config.duration_s)
        else:
            camera_path = HoverPath((x_mid, 0.0), config.altitude_m, jitter, tilt)

    t_s = np.arange(config.frames) / config.fps
    site_T_cam = np.array([camera_path(float(t)) for t in t_s])
    xy, yaw, _ = pattern.state(t_s)
    target = TargetTruth("roller1" if config.target == "roller" else "trolley1", target_id, config.marker_size_m,
                         preset.marker_height_m, preset.kind, preset.working_width_m,
                         np.column_stack([xy, np.full(len(xy), preset.marker_height_m)]), yaw, target_path)

    ground = _ground_surface(config, camera, site_T_cam, rng_scene)
    extras, distractor_ids = _clutter(config, markers, ground, rng_scene, n_ids, first_feature_id + config.marker_count)
    static = (ground, *(marker_surface(f"marker{m.marker_id}", config.dictionary, m.marker_id, m.size_m, m.site_T_marker)
                        for m in markers), *extras)
    rig = Rig(target.name, _equipment_surfaces(config, target_id), target_path.site_T_body, target_path.site_T_bodies)
    scene = Scene(static, (rig,))
    gain = SmoothNoise(config.degradations.gain_variation, rng_scene, 0.05, 0.4)
    return PavingFlight(config, camera, reported, markers, (target,), t_s, site_T_cam, scene, camera_path,
                        distractor_ids, gain)


def _footprint_m(camera: PinholeCamera, altitude_m: float) -> tuple[float, float]:
    """Ground width and height seen straight down from `altitude_m` (pinhole; distortion widens it a little)."""
    return altitude_m * camera.width_px / camera.camera_matrix[0, 0], altitude_m * camera.height_px / camera.camera_matrix[1, 1]


def _seen_ground(camera: PinholeCamera, site_T_cam: np.ndarray, margin_m: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (lo, hi) of the ground (z = 0) that the image border sees over
    the flight, from the exact rays of border pixels; rays above the horizon reach 300 m."""
    W, H = camera.width_px, camera.height_px
    u = np.linspace(-0.5, W - 0.5, 9)
    v = np.linspace(-0.5, H - 0.5, 7)
    border = np.vstack([np.column_stack([u, np.full_like(u, v[0])]), np.column_stack([u, np.full_like(u, v[-1])]),
                        np.column_stack([np.full_like(v, u[0]), v]), np.column_stack([np.full_like(v, u[-1]), v])])
    rays_cam = np.column_stack([undistorted_rays(camera, border), np.ones(len(border))])
    points = []
    for T in site_T_cam[:: max(1, len(site_T_cam) // 50)]:
        rays = rays_cam @ T[:3, :3].T
        down = -rays[:, 2]
        reach = np.where(down > 1e-6, T[2, 3] / np.maximum(down, 1e-6), np.inf)
        horizontal = np.linalg.norm(rays[:, :2], axis=1)
        scale = np.minimum(reach, 300.0 / np.maximum(horizontal, 1e-9))
        points.append(T[:2, 3] + rays[:, :2] * scale[:, None])
    points = np.vstack(points)
    return points.min(axis=0) - margin_m, points.max(axis=0) + margin_m


def _lay_out_markers(config: PavingConfig, rng_layout, rng_survey, first_id: int) -> tuple[MarkerTruth, ...]:
    half_road = config.road_width_m / 2
    markers = []
    for i in range(config.marker_count):
        side = 1.0 if i % 2 == 0 else -1.0
        x = i * config.marker_spacing_m + rng_layout.uniform(-0.25, 0.25)
        y = side * (half_road + 0.4 + config.marker_size_m / 2 + rng_layout.uniform(0.0, 0.3))
        T = flat_pose(x, y, 0.0, rng_layout.uniform(-math.pi, math.pi))
        surveyed = T[:3, 3] + rng_survey.normal(0.0, config.survey_sigma_m, 3)
        markers.append(MarkerTruth(first_id + i, config.marker_size_m, T, surveyed, config.survey_sigma_m))
    return tuple(markers)


def _ground_surface(config: PavingConfig, camera: PinholeCamera, site_T_cam: np.ndarray, rng) -> Surface:
    """Road and shoulders under everything the camera sees, textured at about the
    ground sampling distance (1 to 5 cm per texel)."""
    lo, hi = _seen_ground(camera, site_T_cam)
    texel = float(np.clip(config.altitude_m / camera.focal_px, 0.01, 0.05))
    cols, rows = int(math.ceil((hi[0] - lo[0]) / texel)), int(math.ceil((hi[1] - lo[1]) / texel))
    # Row 0 is the north edge (texture rows go down = south).
    y = hi[1] - (np.arange(rows) + 0.5) * texel
    half_road = config.road_width_m / 2
    road = np.clip((half_road - np.abs(y)) / 0.08 + 0.5, 0, 1)[:, None]
    grain = fractal_noise((rows, cols), rng, scales_px=(1, 3, 12, 60), weights=(0.45, 0.3, 0.15, 0.1))
    patches = fractal_noise((rows, cols), rng, scales_px=(40, 150), weights=(0.6, 0.4))
    fresh = (y < 0)[:, None]  # the southern lane freshly paved, darker
    asphalt = np.where(fresh, 58.0, 78.0) + 9.0 * grain + 4.0 * patches
    shoulder = 112.0 + 16.0 * grain + 14.0 * patches
    grey = road * asphalt + (1 - road) * shoulder
    tint = np.stack([np.full_like(grey, 0.97), np.full_like(grey, 1.0), np.full_like(grey, 1.02)], axis=-1)
    shoulder_tint = np.array([0.86, 1.02, 1.05], dtype=np.float32)  # gravel and dry grass: warmer
    tint = road[..., None] * tint + (1 - road[..., None]) * shoulder_tint
    bgr = np.clip(grey[..., None] * tint, 0, 255).astype(np.uint8)
    image = np.dstack([bgr, np.full((rows, cols), 255, np.uint8)])
    centre = (lo + hi) / 2
    return Surface("ground", flat_pose(centre[0], centre[1], 0.0, 0.0), cols * texel, rows * texel,
                   ImageTexture(image), layer=0, supersample=1)


def _equipment_surfaces(config: PavingConfig, marker_id: int) -> tuple[Surface, ...]:
    """The target's body in its own frame (origin on the ground below the marker
    centre, x forward): the marker board on top, the body box, the drums."""
    p = config.preset
    top = p.marker_height_m - 0.01
    surfaces = [marker_surface("target.marker", config.dictionary, marker_id, config.marker_size_m,
                               pose(np.eye(3), (0.0, 0.0, p.marker_height_m)), layer=6)]
    surfaces += box_surfaces("target.body", p.body_length_m, p.body_width_m, top, (40, 185, 225), (25, 120, 150),
                             centre_xy_m=(p.body_offset_m, 0.0), layer=4)
    if p.drum_diameter_m > 0:
        for sign in (1.0, -1.0):
            x = p.body_offset_m + sign * (p.body_length_m / 2 + p.drum_diameter_m / 2 + 0.05)
            surfaces.append(Surface(f"target.drum{'front' if sign > 0 else 'rear'}",
                                    pose(np.eye(3), (x, 0.0, p.drum_diameter_m / 2)), p.drum_diameter_m,
                                    p.working_width_m, UniformTexture((78, 80, 84), p.working_width_m / p.drum_diameter_m),
                                    layer=3))
    return tuple(surfaces)


def _clutter(config: PavingConfig, markers, ground: Surface, rng, n_ids: int, first_free_id: int):
    """Occluders over feature markers, and distractors on the shoulders: black
    squares and markers whose ids the site does not know."""
    d = config.degradations
    surfaces: list[Surface] = []
    for k, index in enumerate(rng.permutation(len(markers))[: d.occluders]):
        m = markers[index]
        # A blob over one edge of the marker: hides part of the border and some bits.
        edge_angle = rng.integers(0, 4) * math.pi / 2
        radius = rng.uniform(0.18, 0.3) * m.size_m
        centre = 0.5 * m.size_m * np.array([math.cos(edge_angle), math.sin(edge_angle)]) + rng.uniform(-0.15, 0.15, 2) * m.size_m
        angles = np.sort(rng.uniform(0, 2 * math.pi, rng.integers(5, 8)))
        polygon = np.column_stack([np.cos(angles), np.sin(angles)]) * radius * rng.uniform(0.7, 1.0, (len(angles), 1))
        extent = 2.1 * radius
        colour = [(40, 90, 60), (30, 60, 95), (35, 35, 40)][k % 3]  # leaf, dry leaf, a boot
        site_T_blob = m.site_T_marker @ pose(np.eye(3), (centre[0], centre[1], 0.01))
        surfaces.append(Surface(f"occluder{k}", site_T_blob, extent, extent,
                                polygon_texture(polygon, extent, extent, colour), layer=2))

    ids = [i for i in range(first_free_id + 5, n_ids)]
    stray_ids = tuple(int(i) for i in rng.choice(ids, size=min(len(ids), (d.distractors + 1) // 2), replace=False)) if ids else ()
    # On the shoulders, within the ground the camera sees.
    half_road = config.road_width_m / 2
    centre, half = ground.site_T_plane[:2, 3], np.array([ground.width_m, ground.height_m]) / 2 - 1.0
    x_lo, x_hi = centre[0] - half[0], centre[0] + half[0]
    placed = [m.site_t_marker[:2] for m in markers]
    for k in range(d.distractors):
        for _ in range(200):
            side = rng.choice([-1.0, 1.0])
            near, far = half_road + 0.5, max(half_road + 0.6, side * centre[1] + half[1])
            xy = np.array([rng.uniform(x_lo, x_hi), side * rng.uniform(near, min(far, half_road + 5.0))])
            if all(np.linalg.norm(xy - p) > 1.5 for p in placed):
                break
        placed.append(xy)
        size = rng.uniform(0.35, 0.6)
        T = flat_pose(xy[0], xy[1], 0.0, rng.uniform(-math.pi, math.pi))
        if k % 2 == 0 and k // 2 < len(stray_ids):
            surfaces.append(marker_surface(f"distractor{k}", config.dictionary, stray_ids[k // 2], size, T))
        else:
            surfaces.append(Surface(f"distractor{k}", T, size, size, UniformTexture((22, 22, 22)), layer=1))
    return tuple(surfaces), stray_ids
