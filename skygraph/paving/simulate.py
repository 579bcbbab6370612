"""Writing a simulated flight in the contract's layout (`skygraph simulate`).

DIR/video.mp4, DIR/camera.yaml (what the operator believes: the true camera
unless a calibration error is asked for), DIR/site.yaml (the survey: noisy
positions, each marker's sigma), and under DIR/truth/: <target>.csv (marker
centre per frame, plus a `visible` column), camera.csv, site_true.yaml (true
positions), camera_true.yaml (the camera the frames were rendered with) and
simulation.json (the configuration and the figures printed at the end).
Optionally the sensor logs a field crew would bring home: each target's GNSS
rover log, DIR/gps/<target>.nmea or .csv, and the drone's DJI telemetry,
DIR/video.SRT (`SensorLogs`).

`PavingSimulationRequest` and `run_paving_simulation` are the pipeline behind
`skygraph simulate paving`; `paving_config` and `sensor_logs` build their parts
with errors that name the command's options.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skygraph.datasets.gps import (
    FIX_DGPS, FIX_NONE, FIX_RTK_FIXED, FIX_RTK_FLOAT, FIX_SINGLE, GpsTrack, enu_to_geodetic, make_track,
)
from skygraph.datasets.gps_writers import write_gps_csv, write_nmea
from skygraph.datasets.paving import PavingConfig, PavingFlight, TargetTruth, simulate_paving
from skygraph.datasets.render import Degradations
from skygraph.datasets.scene import PinholeCamera
from skygraph.datasets.srt import RTK_FLAG_FIXED, DAYLIGHT_CAMERA, CameraSettings, TelemetryEntry, write_srt
from skygraph.datasets.video_writer import VideoWriter
from skygraph.frontend.types import FeatureMarker, Site, Target
from skygraph.config import save_camera, site_to_yaml
from skygraph.outputs import TRUTH_TARGET_COLUMNS, atomic_write_text, write_camera_csv, write_csv, write_json
from skygraph.simulation import (
    camera_model, check_crf, check_finite, check_frame_width, check_out_dir, flight_folder, option_error,
)

# ---------------------------------------------------------------------------
# conversion to the contract's types


def site_of(flight: PavingFlight, surveyed: bool = True,
            gps_antenna_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Site:
    """The site as the survey has it (noisy positions), or as it truly is; each target's
    rover antenna at `gps_antenna_m` (its marker's frame), as the crew measured it."""
    features = tuple(
        FeatureMarker(m.marker_id, m.surveyed_site_t_marker if surveyed else m.site_t_marker, m.sigma_m)
        for m in flight.markers
    )
    targets = tuple(
        Target(t.name, t.marker_id, t.marker_height_m, t.marker_size_m, t.kind, t.working_width_m, gps_antenna_m)
        for t in flight.targets
    )
    return Site(flight.config.dictionary, flight.config.marker_size_m, features, targets,
                tuple(float(v) for v in flight.config.origin_lla))


# ---------------------------------------------------------------------------
# sensor logs: GNSS rover per target, DJI telemetry of the drone

VIDEO_START_UTC = dt.datetime(2024, 6, 12, 9, 30, 0, 387_000, tzinfo=dt.timezone.utc)
"""UTC of video frame 0; off the whole second, so that fixes (on whole UTC
seconds, as receivers give them) fall between frames."""
GEOID_SEPARATION_M = 47.0
"""Geoid above the WGS84 ellipsoid, as GGA reports it (about right near the
default origin). NMEA altitudes are written above the geoid with this
separation, so a reader adding it back gets the ellipsoidal heights the site
origin uses; the SRT's altitude is above the geoid too (sea level)."""


def _fix_quality_for(sigma_m: float) -> int:
    """The GGA fix quality a receiver of this horizontal accuracy reports."""
    if sigma_m <= 0.05:
        return FIX_RTK_FIXED
    if sigma_m <= 0.5:
        return FIX_RTK_FLOAT
    if sigma_m <= 1.5:
        return FIX_DGPS
    return FIX_SINGLE


def _check_clock_and_antenna(offset_s: float, lever_arm_m) -> None:
    if not (math.isfinite(offset_s) and abs(offset_s) <= 10):
        raise ValueError(f"offset_s: expected a clock offset within 10 seconds, got {offset_s}")
    if len(lever_arm_m) != 3 or not all(math.isfinite(v) and abs(v) <= 10 for v in lever_arm_m):
        raise ValueError(f"lever_arm_m: expected X,Y,Z within 10 metres, got {tuple(lever_arm_m)}")


@dataclass(frozen=True)
class GpsLogConfig:
    """A target's GNSS rover log. The antenna sits at the marker centre (on top
    of the marker board) unless `lever_arm_m` says otherwise, so a fix is that
    point plus noise, stamped `offset_s` early."""

    format: str = "nmea"
    """nmea (GGA + GST + RMC) or csv (time,lat,lon,alt,std_h,std_v,fix)."""
    rate_hz: float = 1.0
    """Fixes per second, on whole multiples of the period in UTC."""
    sigma_m: float = 0.02
    """1-sigma of the position error on EACH horizontal axis, metres (the vertical
    is twice it); white, independent per fix. The default is an RTK fixed rover.
    The fix quality written follows from it (<= 5 cm RTK fixed, <= 0.5 m float,
    <= 1.5 m DGPS, else single point)."""
    dropout: float = 0.0
    """Fraction of epochs without a fix (0..0.9): outages of random length."""
    outage_s: float = 3.0
    """Mean length of an outage, seconds (geometric: many one-epoch drops, some long gaps)."""
    offset_s: float = 0.0
    """The rover's clock offset (skygraph.estimation.clock_offset's convention: video time
    = log time + offset): the fix the log stamps t was taken at video time t + offset_s."""
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The antenna in the marker's frame (x right, y to its top, z up out of it), metres;
    site.yaml's targets[].gps_antenna is written with it."""

    def __post_init__(self):
        object.__setattr__(self, "lever_arm_m", tuple(float(v) for v in self.lever_arm_m))
        _check_clock_and_antenna(self.offset_s, self.lever_arm_m)
        if self.format not in ("nmea", "csv"):
            raise ValueError(f"format: expected nmea or csv, got {self.format!r}")
        hundredths = 100.0 / self.rate_hz if self.rate_hz > 0 else math.nan
        if not (0.01 <= self.rate_hz <= 100 and abs(hundredths - round(hundredths)) < 1e-6):
            raise ValueError(f"rate_hz: expected 0.01..100 Hz with a period of whole hundredths of a second "
                             f"(NMEA time), e.g. 1, 2, 5, 10, 20; got {self.rate_hz}")
        if not 0 < self.sigma_m <= 50:
            raise ValueError(f"sigma_m: expected 0 < sigma <= 50 metres, got {self.sigma_m}")
        if not 0 <= self.dropout <= 0.9:
            raise ValueError(f"dropout: expected a probability 0..0.9, got {self.dropout}")
        if not 0 < self.outage_s <= 3600:
            raise ValueError(f"outage_s: expected 0 < length <= 3600 seconds, got {self.outage_s}")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    @property
    def fix_quality(self) -> int:
        return _fix_quality_for(self.sigma_m)


RTK_SIGMA_M = 0.02
"""An RTK drone's fixed solution, 1-sigma per horizontal axis (DJI: 1 cm + 1 ppm)."""
RTK_VERTICAL_RATIO = 1.75
"""Its vertical sigma over the horizontal (DJI: 1.5 cm + 1 ppm against 1 cm + 1 ppm)."""


@dataclass(frozen=True)
class SrtConfig:
    """The drone's own telemetry, one SRT entry per frame, as DJI writes it. The
    drone's GNSS antenna is at the camera centre (centimetres apart on a small
    drone, far below its error) unless `lever_arm_m` says otherwise."""

    sigma_m: float | None = None
    """1-sigma of the drone's GNSS error on each horizontal axis, metres: a
    first-order Gauss-Markov process (a random walk pulled back to zero), so the
    error wanders slowly instead of jumping from frame to frame; with `rtk`, white
    per entry (1.75 times it in height). None: 1.5, or RTK_SIGMA_M with `rtk`."""
    correlation_s: float = 60.0
    """Correlation time of that error, seconds."""
    altitude_bias_m: float = 2.0
    """Largest error of the (barometric) altitude, metres: a random offset of up
    to 3/4 of it plus a slow drift (periods of 2 to 20 minutes) of up to 1/4."""
    offset_s: float = 0.0
    """The positions' clock offset: entry k (on screen from k / fps) holds the drone's
    position at video time k / fps + offset_s (video time = SRT time + offset)."""
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The receiver in the camera's axes (x right, y down, z along the optical axis), metres."""
    rtk: bool = False
    """An RTK drone: every entry a fixed solution (`[RtkFlag: 50]` with its RtkStd
    sigmas), its position the antenna's plus white noise, its height above the
    ellipsoid (no geoid, no barometer): skygraph.datasets.srt's RTK fields."""

    def __post_init__(self):
        object.__setattr__(self, "lever_arm_m", tuple(float(v) for v in self.lever_arm_m))
        if self.sigma_m is None:
            object.__setattr__(self, "sigma_m", RTK_SIGMA_M if self.rtk else 1.5)
        _check_clock_and_antenna(self.offset_s, self.lever_arm_m)
        if not 0 <= self.sigma_m <= 100:
            raise ValueError(f"sigma_m: expected 0..100 metres, got {self.sigma_m}")
        if not self.correlation_s > 0:
            raise ValueError(f"correlation_s: expected > 0 seconds, got {self.correlation_s}")
        if not 0 <= self.altitude_bias_m <= 100:
            raise ValueError(f"altitude_bias_m: expected 0..100 metres, got {self.altitude_bias_m}")


@dataclass(frozen=True)
class SensorLogs:
    """Which sensor logs `write_paving` writes besides the video and the truth."""

    gps: GpsLogConfig | None = None
    """Each target's rover log under DIR/gps/, or none."""
    srt: SrtConfig | None = None
    """DIR/video.SRT, or none."""
    video_start_utc: dt.datetime = VIDEO_START_UTC
    """UTC of frame 0: puts the rover's UTC fixes and the SRT clock on the video's time."""

    def __post_init__(self):
        if self.video_start_utc.utcoffset() is None:
            raise ValueError("video_start_utc: expected a time zone aware datetime")

    @property
    def start_ns(self) -> int:
        return _epoch_ns(self.video_start_utc)


def _epoch_ns(moment: dt.datetime) -> int:
    delta = moment - dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def outage_mask(n: int, dropout: float, mean_outage_epochs: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool, True where the receiver has no fix: a two-state Markov chain
    (Gilbert) whose stationary share of outages is `dropout`, outage lengths
    geometric with the given mean (lengthened where needed to reach the share)."""
    if dropout <= 0 or n == 0:
        return np.zeros(n, dtype=bool)
    mean = max(1.0, mean_outage_epochs, dropout / (1 - dropout))
    p_end = 1.0 / mean
    p_start = dropout * p_end / (1 - dropout)
    u = rng.random(n)
    out = np.empty(n, dtype=bool)
    state = bool(u[0] < dropout)
    for i in range(n):
        if i:
            state = bool(u[i] >= p_end) if state else bool(u[i] < p_start)
        out[i] = state
    return out


@dataclass(frozen=True, eq=False)
class RoverLog:
    """A simulated rover log and the truth it was made from."""

    track: GpsTrack
    """UTC, geodetic; epochs without a fix have fix quality 0 and NaN positions."""
    t_s: np.ndarray
    """(N,) video time of each epoch, seconds from frame 0."""
    site_t_antenna: np.ndarray
    """(N, 3) true antenna position (the marker centre, or its lever arm), site ENU metres,
    when the fix was taken (video time t_s + the config's offset_s)."""
    site_t_measured: np.ndarray
    """(N, 3) what the receiver reported, site ENU metres (NaN without a fix)."""


def rover_log(target: TargetTruth, t_end_s: float, origin_lla, config: GpsLogConfig, rng: np.random.Generator,
              start_ns: int = _epoch_ns(VIDEO_START_UTC)) -> RoverLog:
    """The target's receiver from video time 0 to t_end_s: one epoch per period
    on UTC's grid, the antenna (the marker centre, or its lever arm turned with the
    marker's yaw) plus white noise, outages per `outage_mask`; each epoch's position is
    the antenna's `config.offset_s` after its stamp (a clock behind the video's)."""
    period = config.period_ns
    first = -(-start_ns // period) * period
    stamps = np.arange(first, start_ns + round(t_end_s * 1e9) + 1, period, dtype=np.int64)
    t_s = (stamps - start_ns) / 1e9
    truth = antenna_positions(target, t_s + config.offset_s, config.lever_arm_m)
    sigma = np.array([config.sigma_m, config.sigma_m, 2 * config.sigma_m])
    measured = truth + rng.normal(0.0, 1.0, truth.shape) * sigma
    lost = outage_mask(len(stamps), config.dropout, config.outage_s * config.rate_hz, rng)
    measured[lost] = np.nan
    lat, lon, alt = enu_to_geodetic(np.where(lost[:, None], 0.0, measured), origin_lla) if len(t_s) else (np.zeros(0),) * 3
    nan = np.where(lost, np.nan, 1.0)
    track = make_track(
        stamps, lat_deg=lat * nan, lon_deg=lon * nan, alt_m=alt * nan,
        fix_quality=np.where(lost, FIX_NONE, config.fix_quality), sigma_h_m=config.sigma_m, sigma_v_m=2 * config.sigma_m,
        hdop=np.where(lost, np.nan, 0.7), satellites=np.where(lost, 0, 18), time_reference="utc",
        source=f"simulated rover of {target.name}",
    )
    return RoverLog(track, t_s, truth, measured)


def antenna_positions(target: TargetTruth, t_s: np.ndarray, lever_arm_m) -> np.ndarray:
    """(N, 3) site ENU of a point fixed in the target marker's frame at video times t_s:
    the marker centre plus its lever arm turned by the marker's yaw (it lies flat)."""
    if not len(t_s):
        return np.zeros((0, 3))
    centre = target.path.site_t_marker(t_s)
    _, yaw, _ = target.path.pattern.state(t_s)
    x, y, z = (float(v) for v in lever_arm_m)
    c, s = np.cos(yaw), np.sin(yaw)
    return centre + np.column_stack([c * x - s * y, s * x + c * y, np.full(len(yaw), z)])


def camera_antenna_positions(flight: PavingFlight, t_s: np.ndarray, lever_arm_m) -> np.ndarray:
    """(N, 3) site ENU of a point fixed in the camera's axes at video times t_s."""
    point = np.array([*(float(v) for v in lever_arm_m), 1.0])
    return np.array([(flight.camera_path(float(t)) @ point)[:3] for t in t_s]).reshape(-1, 3)


@dataclass(frozen=True, eq=False)
class DroneTelemetry:
    """The drone's SRT entries and the errors put into them."""

    entries: tuple[TelemetryEntry, ...]
    horizontal_error_m: np.ndarray
    """(F, 2) east, north error of the reported position, metres."""
    altitude_error_m: np.ndarray
    """(F,) reported altitude minus the true one (above the geoid), metres."""


def _gauss_markov(t_s: np.ndarray, sigma: float, tau_s: float, rng: np.random.Generator, axes: int) -> np.ndarray:
    """(len(t), axes) stationary first-order Gauss-Markov samples, exact for any spacing."""
    out = np.zeros((len(t_s), axes))
    if len(t_s) == 0 or sigma == 0:
        return out
    out[0] = rng.normal(0.0, sigma, axes)
    for i in range(1, len(t_s)):
        a = math.exp(-(t_s[i] - t_s[i - 1]) / tau_s)
        out[i] = a * out[i - 1] + math.sqrt(1 - a * a) * rng.normal(0.0, sigma, axes)
    return out


def _baro_bias(t_s: np.ndarray, bound_m: float, rng: np.random.Generator) -> np.ndarray:
    """A random offset (|.| <= 3/4 bound) plus a drift of sinusoids whose
    amplitudes sum to bound/4: never beyond `bound_m`."""
    offset = rng.uniform(-0.75, 0.75) * bound_m
    periods = np.exp(rng.uniform(math.log(120.0), math.log(1200.0), 4))
    weights = rng.uniform(0.5, 1.0, 4)
    amplitudes = 0.25 * bound_m * weights / weights.sum()
    phases = rng.uniform(0, 2 * math.pi, 4)
    return offset + np.sum(amplitudes * np.sin(2 * math.pi * np.asarray(t_s)[:, None] / periods + phases), axis=1)


def camera_settings_of(camera: PinholeCamera, degradations: Degradations) -> CameraSettings:
    """What the drone reports of its camera: daylight settings, the simulated
    shutter time when there is one, the 35 mm equivalent focal length (the
    35 mm frame's 43.27 mm diagonal over the image diagonal in focal lengths)."""
    K = camera.camera_matrix
    f35 = 43.27 * K[0, 0] / math.hypot(camera.width_px, camera.height_px)
    shutter = degradations.exposure_s if degradations.exposure_s > 0 else DAYLIGHT_CAMERA.shutter_s
    return dataclasses.replace(DAYLIGHT_CAMERA, shutter_s=shutter, focal_len_mm=round(f35, 1))


def drone_telemetry(t_s: np.ndarray, site_t_drone: np.ndarray, origin_lla, config: SrtConfig, rng: np.random.Generator,
                    fps: float, camera: CameraSettings = DAYLIGHT_CAMERA,
                    video_start_utc: dt.datetime = VIDEO_START_UTC) -> DroneTelemetry:
    """One entry per frame k (on screen from k / fps to (k + 1) / fps, the
    drone's clock set to UTC): the drone's position (site_t_drone, (F, 3) ENU
    metres) with a slowly wandering GNSS error, converted through the site
    origin, and its altitude above the geoid with a barometric bias."""
    t_s = np.asarray(t_s, dtype=np.float64)
    site_t_drone = np.asarray(site_t_drone, dtype=np.float64).reshape(-1, 3)
    if config.rtk:
        horizontal = rng.normal(0.0, config.sigma_m, (len(t_s), 2))
        bias = rng.normal(0.0, RTK_VERTICAL_RATIO * config.sigma_m, len(t_s))
        geoid = 0.0  # an RTK height is above the ellipsoid, as site.yaml's origin is
        rtk_flag = RTK_FLAG_FIXED
        rtk_std = (config.sigma_m, config.sigma_m, RTK_VERTICAL_RATIO * config.sigma_m)
    else:
        horizontal = _gauss_markov(t_s, config.sigma_m, config.correlation_s, rng, 2)
        bias = _baro_bias(t_s, config.altitude_bias_m, rng)
        geoid, rtk_flag, rtk_std = GEOID_SEPARATION_M, None, None
    reported = site_t_drone.copy()
    reported[:, :2] += horizontal
    lat, lon, _ = enu_to_geodetic(reported, origin_lla)
    altitude = float(origin_lla[2]) - geoid + site_t_drone[:, 2] + bias
    naive_start = video_start_utc.astimezone(dt.timezone.utc).replace(tzinfo=None)
    entries = []
    for k in range(len(t_s)):
        start_ns, end_ns = round(k * 1e9 / fps), round((k + 1) * 1e9 / fps)
        entries.append(TelemetryEntry(
            index=k + 1, line=6 * k + 1, start_ns=start_ns, end_ns=end_ns,
            datetime=naive_start + dt.timedelta(microseconds=round(start_ns / 1000)),
            lat_deg=float(lat[k]), lon_deg=float(lon[k]), abs_alt_m=float(altitude[k]), camera=camera, frame_count=k + 1,
            rtk_flag=rtk_flag, rtk_std_m=rtk_std,
        ))
    return DroneTelemetry(tuple(entries), horizontal, bias)


@dataclass(frozen=True)
class WrittenLogs:
    gps_files: dict[str, Path]
    """Target name -> its rover log."""
    gps_fixes: dict[str, tuple[int, int]]
    """Target name -> (fixes, epochs)."""
    srt_file: Path | None


def write_sensor_logs(flight: PavingFlight, out_dir: Path, logs: SensorLogs) -> WrittenLogs:
    """The rover logs and the SRT. Their noise draws from the seed alone (not
    from the rendering), so the same seed always gives the same logs."""
    origin = flight.config.origin_lla
    files, fixes = {}, {}
    if logs.gps is not None:
        (out_dir / "gps").mkdir(parents=True, exist_ok=True)
        for index, target in enumerate(flight.targets):
            rng = np.random.default_rng([flight.config.seed, 0x6E55, index])
            log = rover_log(target, float(flight.t_s[-1]), origin, logs.gps, rng, logs.start_ns)
            path = out_dir / "gps" / f"{target.name}.{logs.gps.format}"
            if logs.gps.format == "nmea":
                write_nmea(path, log.track, geoid_separation_m=GEOID_SEPARATION_M)
            else:
                write_gps_csv(path, log.track)
            files[target.name] = path
            fixes[target.name] = (int(np.sum(log.track.fix_quality != FIX_NONE)), len(log.track))
    srt_file = None
    if logs.srt is not None:
        rng = np.random.default_rng([flight.config.seed, 0x5127])
        camera = camera_settings_of(flight.camera, flight.config.degradations)
        moved = logs.srt.offset_s != 0 or any(logs.srt.lever_arm_m)
        site_t_drone = (camera_antenna_positions(flight, flight.t_s + logs.srt.offset_s, logs.srt.lever_arm_m)
                        if moved else flight.site_T_cam[:, :3, 3])
        telemetry = drone_telemetry(flight.t_s, site_t_drone, origin, logs.srt, rng, flight.config.fps,
                                    camera, logs.video_start_utc)
        srt_file = out_dir / "video.SRT"
        write_srt(srt_file, telemetry.entries)
    return WrittenLogs(files, fixes, srt_file)


# ---------------------------------------------------------------------------
# writing


@dataclass(frozen=True)
class PavingSimulationOutcome:
    """What a simulated paving flight wrote, and its figures."""

    out_dir: Path
    frames: int
    seconds_per_frame: float
    """Wall time per frame, rendering and encoding."""
    feature_area_ratio: float
    """Mean S_m of the feature markers in view."""
    target_area_ratio: dict[str, float]
    """Mean S_m of each target while wholly in view (NaN if never)."""
    video_backend: str
    logs: WrittenLogs = dataclasses.field(default_factory=lambda: WrittenLogs({}, {}, None))
    """The sensor logs written, if any."""


def write_truth(flight: PavingFlight, out_dir: Path, logs: SensorLogs = SensorLogs()) -> None:
    """Everything but the video: known before a single frame is rendered, so an
    interrupted run still leaves consistent configuration and truth. The rover's
    antenna (`logs`), when off the marker centre, is in site.yaml as the crew measured it."""
    truth = out_dir / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    reported = camera_model(flight.reported_camera)
    note = "simulated DJI-like camera (skygraph simulate paving)"
    if not flight.config.calibration_error.is_zero:
        note += "; deliberately wrong calibration, see truth/camera_true.yaml"
    save_camera(out_dir / "camera.yaml", reported, note)
    save_camera(truth / "camera_true.yaml", camera_model(flight.camera), "the camera the frames were rendered with")
    antenna = logs.gps.lever_arm_m if logs.gps is not None else (0.0, 0.0, 0.0)
    atomic_write_text(out_dir / "site.yaml", site_to_yaml(site_of(flight, True, antenna)))
    atomic_write_text(truth / "site_true.yaml", site_to_yaml(site_of(flight, False, antenna)))
    frames = np.arange(flight.frames)
    write_camera_csv(truth / "camera.csv", flight.t_s, frames, flight.site_T_cam)
    for target in flight.targets:
        visible = flight.target_visible(target).astype(int)
        rows = ((float(t), int(f), *p, int(v)) for t, f, p, v in zip(flight.t_s, frames, target.site_t_target, visible))
        write_csv(truth / f"{target.name}.csv", (*TRUTH_TARGET_COLUMNS, "visible"), rows)


def write_paving(flight: PavingFlight, out_dir: str | Path, crf: int = 18, logs: SensorLogs = SensorLogs()) -> PavingSimulationOutcome:
    from tqdm import tqdm

    out_dir = Path(out_dir)
    write_truth(flight, out_dir, logs)
    written = write_sensor_logs(flight, out_dir, logs)
    camera = flight.camera
    started = time.perf_counter()
    with VideoWriter(out_dir / "video.mp4", camera.width_px, camera.height_px, flight.config.fps, crf=crf) as video:
        for frame in tqdm(range(flight.frames), desc="simulate", unit="frame", file=sys.stderr, disable=None):
            video.write(flight.render_frame(frame))
    elapsed = time.perf_counter() - started

    target_ratios = {}
    for target in flight.targets:
        values = [flight.area_ratios(i).get(target.marker_id) for i in range(0, flight.frames, 10)]
        values = [v for v in values if v is not None]
        target_ratios[target.name] = float(np.mean(values)) if values else float("nan")
    report = PavingSimulationOutcome(out_dir, flight.frames, elapsed / flight.frames, flight.feature_area_ratio(),
                              target_ratios, video.backend, written)
    config = dataclasses.asdict(flight.config)
    sensors = {"video_start_utc": logs.video_start_utc.isoformat(), "geoid_separation_m": GEOID_SEPARATION_M}
    if logs.gps is not None:
        antenna = "marker centre" if not any(logs.gps.lever_arm_m) else "lever_arm_m in the marker's frame"
        sensors["gps"] = {**dataclasses.asdict(logs.gps), "antenna": antenna, "fix_quality": logs.gps.fix_quality,
                          "clock": "video time = log time + offset_s",
                          "files": {name: str(path.relative_to(out_dir)) for name, path in written.gps_files.items()},
                          "fixes": {name: {"fixes": n, "epochs": m} for name, (n, m) in written.gps_fixes.items()}}
    if logs.srt is not None:
        antenna = "camera centre" if not any(logs.srt.lever_arm_m) else "lever_arm_m in the camera's axes"
        sensors["srt"] = {**dataclasses.asdict(logs.srt), "antenna": antenna, "file": "video.SRT",
                          "clock": "video time = SRT time + offset_s"}
    write_json(out_dir / "truth" / "simulation.json", {
        "scenario": "paving",
        "config": config,
        "image_size": [camera.width_px, camera.height_px],
        "seconds_per_frame": report.seconds_per_frame,
        "feature_area_ratio": report.feature_area_ratio,
        "target_area_ratio": report.target_area_ratio,
        "distractor_ids": list(flight.distractor_ids),
        "video_backend": report.video_backend,
        "sensors": sensors,
    })
    return report


#: PavingConfig field -> the `skygraph simulate` option that sets it.
OPTION_OF_FIELD = {
    "seed": "--seed", "frames": "--frames", "fps": "--fps", "width_px": "--width", "altitude_m": "--altitude",
    "target": "--target", "speed_mps": "--speed", "survey_sigma_m": "--survey-sigma", "dictionary": "--dictionary",
    "pass_length_m": "--pass-length", "gimbal_pitch_deg": "--gimbal-pitch", "supersample": "--supersample",
    "follow_mode": "--follow-mode", "origin_lla": "--origin", "readout_time_s": "--readout", "lens": "--lens",
}
#: Fields refused as NaN or infinite before PavingConfig's range checks, which would give another reason.
FINITE_FIELDS = ("altitude_m", "fps", "speed_mps", "readout_time_s")


def paving_config(**fields) -> PavingConfig:
    """PavingConfig from its fields, a bad one raising ConfigError that names the option setting
    it: NaN or infinite numbers first, then a width H.264 cannot encode, then PavingConfig's checks."""
    check_finite({OPTION_OF_FIELD[name]: fields[name] for name in FINITE_FIELDS if name in fields})
    check_frame_width(fields.get("width_px", PavingConfig.width_px))
    try:
        return PavingConfig(**fields)
    except ValueError as exc:
        raise option_error(exc, OPTION_OF_FIELD) from None


#: GpsLogConfig / SrtConfig field -> the option that sets it.
GPS_OPTION_OF_FIELD = {"format": "--gps", "rate_hz": "--gps-rate", "sigma_m": "--gps-sigma", "dropout": "--gps-dropout",
                       "outage_s": "--gps-outage", "offset_s": "--gps-offset", "lever_arm_m": "--gps-lever-arm"}
SRT_OPTION_OF_FIELD = {"sigma_m": "--srt-sigma", "altitude_bias_m": "--srt-altitude-bias", "offset_s": "--srt-offset",
                       "lever_arm_m": "--srt-lever-arm", "rtk": "--srt-rtk"}


def sensor_logs(gps: dict | None, srt: dict | None) -> SensorLogs:
    """SensorLogs from the fields of GpsLogConfig and SrtConfig (None: that log is off), a bad
    field raising ConfigError that names its option."""
    def build(kind, fields, option_of_field):
        try:
            return kind(**fields)
        except ValueError as exc:
            raise option_error(exc, option_of_field) from None

    return SensorLogs(None if gps is None else build(GpsLogConfig, gps, GPS_OPTION_OF_FIELD),
                      None if srt is None else build(SrtConfig, srt, SRT_OPTION_OF_FIELD))


# ---------------------------------------------------------------------------
# the pipeline: request -> files


@dataclass(frozen=True)
class PavingSimulationRequest:
    """A paving flight to render and write in the contract's layout (`skygraph simulate paving`)."""

    out: Path
    """Output directory, created if missing (a file there is refused): video.mp4, camera.yaml,
    site.yaml, truth/, and the sensor logs asked for."""
    flight: PavingConfig = field(default_factory=PavingConfig)
    """The site, target, flight, camera and noise. `paving_config` builds one whose errors name
    the command's options."""
    logs: SensorLogs = field(default_factory=SensorLogs)
    """The GNSS rover logs (DIR/gps/) and DJI telemetry (DIR/video.SRT) to write; none by default."""
    crf: int = 18
    """H.264 constant rate factor of video.mp4, 0..51, lower is better."""

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        if not isinstance(self.flight, PavingConfig):
            raise TypeError(f"flight: expected a PavingConfig (the paving scenario's), "
                            f"got {type(self.flight).__name__}")
        check_frame_width(self.flight.width_px)
        check_crf(self.crf)


def run_paving_simulation(request: PavingSimulationRequest) -> PavingSimulationOutcome:
    """Simulate the flight and write it. The configuration and truth are written before the
    first frame is rendered, so a run stopped by Ctrl-C leaves them and a playable video of the
    frames rendered; the KeyboardInterrupt goes on to the caller."""
    check_out_dir(request.out)
    try:
        flight = simulate_paving(request.flight)
    except ValueError as exc:
        raise option_error(exc, OPTION_OF_FIELD) from None
    with flight_folder(request.out):
        return write_paving(flight, request.out, request.crf, request.logs)
