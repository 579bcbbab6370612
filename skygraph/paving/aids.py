"""The smoother's aids for `skygraph track`: GNSS logs joined to the video's frames,
and the ground homographies pass 1 computes where few feature markers are seen.

GPS (a target's rover log, `--gps TARGET=FILE`; the drone's DJI SRT,
`--telemetry`) goes through two steps:

1. `load_target_log` / `load_drone_log`, before the video is read (so a bad
   file fails at once): the log is read (skygraph.datasets.gps, skygraph.datasets.srt), its
   warnings printed, and its positions converted to the site's ENU frame
   about site.yaml's `origin`.
2. `join_fixes`, after pass 1, on the stamps of the frames read: each fix is
   given to the frame nearest in time, when one lies within half a frame
   period (skygraph.datasets.timejoin, nearest), and moved along the log's own
   velocity from the fix time to that frame's time (at most half a frame:
   20 ms at 25 fps, 3 cm of a roller at 1.5 m/s, as much as an RTK fix's
   sigma). Each fix lands on at most one frame: interpolating a 1 Hz log to
   25 fps would make 25 correlated pseudo-fixes of one measurement, and the
   smoother would believe them 5 times too much.

Place and time: a log must be of this site and this flight. `load_target_log` and
`load_drone_log` refuse a log none of whose fixes lies within SITE_MARGIN_M of the
site (the bounding box of its surveyed feature markers and its origin), and leave
out, with a warning and their count, the fixes beyond it (a log recorded thousands
of kilometres away, or a few stray fixes before the receiver settled).
`check_log_times`, once the log's offset to video time is known (before the video
is read), refuses a log none of whose fixes falls within the video's span, and
warns when it covers only part of the video (or, for the drone's SRT, when entries
lie outside it).

Time: a log on relative time has its zero at video frame 0; a UTC log needs
the UTC of frame 0 (`video_start_ns`: --video-start, or the SRT's clock). An
SRT's entry times are video time already (its timecodes); its clock (the
`datetime` lines) is the drone's LOCAL time in real DJI files, hence the UTC
offset the caller gives.

Heights: GPS heights are ellipsoidal, as site.yaml's origin is; the SRT's
`abs_alt` is above sea level (geoid) and barometric, so the drone's z is off
by the geoid height and a drift: the smoother learns that offset (its drone
GPS bias, tens of metres of prior in z), which is why the drone's white sigma
stays small (`DRONE_WHITE_SIGMA_M`). An RTK record (fixed or float) is another
matter: its height is the RTK solution's, above the ellipsoid as the origin is,
and its position absolute to centimetres (`RTK_FIXED_SIGMA_M`): no bias is
learnt for it (skygraph.estimation.gps_factors).

Homographies: `GroundPairing` is offered every frame of pass 1 and pairs only
the frames that need it (fewer than `min_feature_markers` feature markers
detected) and their neighbours (the frame before such a stretch is its first
keyframe; the frame after it is paired to close the chain on a well-fixed
camera), each with the current keyframe. It keeps one keyframe (image, mask
and working-resolution features) and the previous frame: memory does not grow
with the flight.
"""

from __future__ import annotations

import datetime as dt
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from skygraph.estimation.types import GpsFixes
from skygraph.frontend.homography import (
    GroundFeatures, HomographyConfig, HomographyFailure, equipment_mask, ground_features, ground_homography,
)
from skygraph.frontend.types import CameraModel, FrameDetections, HomographyObservation, Site
from skygraph.errors import ConfigError, InputError, warn

RTK_FIXED_SIGMA_M = (0.02, 0.02, 0.035)
"""1-sigma (east, north, up) of a DJI RTK fixed solution whose record gives no
RtkStd fields (DJI states 1 cm + 1 ppm horizontally, 1.5 cm + 1 ppm vertically
for its RTK drones; twice that here, for the base's own survey and multipath)."""
RTK_FLOAT_SIGMA_M = (0.3, 0.3, 0.5)
"""The same for a float solution (DJI: decimetres to a metre)."""
RTK_MIN_SIGMA_M = 0.01
"""A record's RtkStd values below this are taken as this (a receiver's formal
sigma is optimistic; a centimetre is what a fixed solution holds)."""
DRONE_WHITE_SIGMA_M = (0.5, 0.5, 0.3)
"""White 1-sigma (east, north, up) of a drone fix about its slowly wandering
bias (skygraph.estimation.gps_factors learns the bias; this is the frame-to-frame noise
of a consumer receiver and barometer)."""
VELOCITY_SPAN_S = 2.0
"""A fix's velocity is taken from its neighbours within this time (central
difference); without one, the fix is not moved to its frame's time."""
VELOCITY_BASE_S = 0.4
"""...and those neighbours at least this far apart: the SRT's fixes come at video
rate, and an RTK drone's 2 cm of white noise over adjacent entries (40 ms) would be
0.7 m/s of velocity noise; over 0.4 s it is 7 cm/s. A log at 5 Hz or slower has
its adjacent fixes that far apart already."""
SITE_MARGIN_M = 1000.0
"""A fix farther than this (horizontally) from the bounding box of the site's surveyed
feature markers and its origin is not of this site. Generous: a rover drives to the
site, a drone climbs and turns beyond its markers, and a bad origin is off by far more
(a kilometre is 0.009 degrees of latitude; a slip of one digit is 11 km to 1,100 km)."""
LOG_TIME_SLACK_S = 2.0
"""How far beyond the video's span (seconds of video time) a fix still counts as of
the flight in `check_log_times`: a 1 Hz rover log's first fix can be a second after
frame 0, and an SRT's last entry may outlast the video by a frame or two."""
_NS_PER_S = 1_000_000_000
_NS_PER_DAY = 86_400 * _NS_PER_S
_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)


@dataclass(frozen=True, eq=False)
class FixLog:
    """A GNSS log in the site frame, before it is joined to frames. Arrays read-only."""

    name: str
    """The target's name, or "drone"."""
    source: str
    """The file it came from."""
    stamp_ns: np.ndarray
    """(N,) int64 on the log's clock (see `time_reference`)."""
    time_reference: str
    """utc, utc_time_of_day (skygraph.datasets.gps) or video (already video time: the SRT's
    timecodes, or a log on relative time)."""
    site_t: np.ndarray
    """(N, 3) ENU metres; NaN z where the log has no height."""
    sigma_m: np.ndarray
    """(N, 3) per-axis 1-sigma (east, north, up), metres."""
    absolute: np.ndarray | None = None
    """(N,) bool: the fix is an RTK solution (fixed or float; its height ellipsoidal, no
    barometer), absolute to its sigma; None: all False (a rover log's fixes, or a
    consumer drone's)."""

    def __post_init__(self):
        if self.absolute is None:
            object.__setattr__(self, "absolute", np.zeros(len(self.stamp_ns), dtype=bool))
        for name in ("stamp_ns", "site_t", "sigma_m", "absolute"):
            getattr(self, name).setflags(write=False)

    def subset(self, keep: np.ndarray) -> "FixLog":
        """The fixes where `keep` (a boolean mask or indices)."""
        return FixLog(self.name, self.source, self.stamp_ns[keep].copy(), self.time_reference,
                      self.site_t[keep].copy(), self.sigma_m[keep].copy(), self.absolute[keep].copy())

    def __len__(self) -> int:
        return len(self.stamp_ns)


def _origin(site: Site, site_path: str | Path) -> tuple[float, float, float]:
    if site.origin_lla is None:
        raise ConfigError(site_path, "origin is required to use GPS (add origin: [lat, lon, alt], the WGS84 point "
                                     "of the site's ENU origin, ellipsoidal height)")
    return site.origin_lla


def _warn_all(source: str, warnings: Sequence[str]) -> None:
    for text in warnings:
        warn(f"{source}: {text}")


def _site_box_m(site: Site) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) east-north corners, metres, of the site's surveyed feature markers
    and its ENU origin."""
    points = [np.zeros(2)] + [np.asarray(m.site_t_marker[:2], dtype=float) for m in site.feature_markers
                              if np.all(np.isfinite(m.site_t_marker[:2]))]
    stacked = np.array(points)
    return stacked.min(axis=0), stacked.max(axis=0)


def distance_from_site_m(site: Site, site_t: np.ndarray) -> np.ndarray:
    """(N,) horizontal metres from each ENU point to the site's box (`_site_box_m`; 0
    inside it); NaN for a point without a horizontal position."""
    lower, upper = _site_box_m(site)
    east_north = np.asarray(site_t, dtype=float)[:, :2]
    outside = np.maximum(lower - east_north, 0.0) + np.maximum(east_north - upper, 0.0)
    # Per axis only one of the two terms is non-zero; their hypotenuse is the distance.
    return np.hypot(outside[:, 0], outside[:, 1])


def _distance_text(metres: float) -> str:
    return f"{metres / 1000:,.0f} km" if metres >= 10_000 else f"{metres / 1000:.1f} km"


def _near_site(log: FixLog, site: Site, what: str) -> FixLog:
    """`log` without its fixes beyond SITE_MARGIN_M of the site (warned, with their count);
    InputError naming the file when none is within it."""
    distance = distance_from_site_m(site, log.site_t)
    located = np.isfinite(distance)
    far = located & (distance > SITE_MARGIN_M)
    if not far.any():
        return log
    margin = _distance_text(SITE_MARGIN_M)
    if far.sum() == located.sum():
        raise InputError(log.source, f"none of its {located.sum()} {what} lies within {margin} of the site's "
                                     f"surveyed markers (the nearest is {_distance_text(float(distance[far].min()))} "
                                     f"away): a log of another place, or site.yaml's origin is wrong")
    warn(f"{log.source}: {far.sum()} of {located.sum()} {what} lie more than {margin} from the site's surveyed "
         f"markers (up to {_distance_text(float(distance[far].max()))}): left out")
    return log.subset(~far)


def check_log_times(log: FixLog, offset_ns: int, video_duration_s: float | None) -> None:
    """Is the log of this flight's time? `offset_ns`: log_offset_ns's, the log-clock time
    of video frame 0; `video_duration_s`: the video's span (frames / fps; None when the
    container does not say, and nothing is checked).

    InputError naming the file when none of its fixes lies within the video's span
    (LOG_TIME_SLACK_S either side); a warning when the log covers only part of the
    video, and, for the drone's SRT (one entry per frame), when entries lie outside it."""
    if video_duration_s is None or not len(log) or not np.isfinite(video_duration_s) or video_duration_s <= 0:
        return
    video_s = (log.stamp_ns - np.int64(offset_ns)) * 1e-9
    slack = LOG_TIME_SLACK_S
    inside = (video_s >= -slack) & (video_s <= video_duration_s + slack)
    what = "entries" if log.name == "drone" else "fixes"
    span = f"the log runs from {video_s.min():.1f} s to {video_s.max():.1f} s of video time"
    if log.name == "drone":
        hint = ""  # an SRT's timecodes are video time
    elif log.time_reference == "video":
        hint = " (its times are relative: counted from video frame 0)"
    else:
        hint = ": check --video-start or --srt-utc-offset"
    if not inside.any():
        raise InputError(log.source, f"none of its {len(log)} {what} falls within the video's 0.0 to "
                                     f"{video_duration_s:.1f} s ({span}): a log of another flight{hint}")
    first_s, last_s = max(video_s.min(), 0.0), min(video_s.max(), video_duration_s)
    if first_s > slack or last_s < video_duration_s - slack:
        uncovered_s = first_s + video_duration_s - last_s
        warn(f"{log.source}: its {what} cover only {first_s:.1f} s to {last_s:.1f} s of the video's 0.0 to "
             f"{video_duration_s:.1f} s ({uncovered_s:.1f} s of video without one)")
    if log.name == "drone" and not inside.all():
        warn(f"{log.source}: {(~inside).sum()} of {len(log)} entries lie outside the video's 0.0 to "
             f"{video_duration_s:.1f} s ({span}): an SRT of a longer recording?")


def load_target_log(name: str, path: str | Path, site: Site, site_path: str | Path) -> FixLog:
    """A target's rover log (NMEA or CSV) in the site frame. Raises DataFileError
    for an unusable file, ConfigError when a geodetic log meets a site without
    origin; the log's recoverable trouble is printed as warnings."""
    from skygraph.datasets.gps import load_gps

    track = load_gps(path)
    _warn_all(str(path), track.warnings)
    origin = _origin(site, site_path) if track.geodetic else None
    site_t = track.enu_m(origin)
    sigma = np.column_stack([track.sigma_h_m, track.sigma_h_m, track.sigma_v_m])
    reference = "video" if track.time_reference == "relative" else track.time_reference
    log = FixLog(name, str(path), np.array(track.stamp_ns, dtype=np.int64), reference, site_t, sigma)
    return _near_site(log, site, "fixes")


@dataclass(frozen=True)
class DroneLog:
    """The drone's telemetry: its fixes on video time and, when its clock is known,
    the UTC of video frame 0 it implies."""

    fixes: FixLog
    video_start_ns: int | None
    """UTC of frame 0, ns since 1970, from the first entry with a clock (None without one)."""


def load_drone_log(path: str | Path, site: Site, site_path: str | Path, utc_offset_h: float = 0.0,
                   white_sigma_m: Sequence[float] = DRONE_WHITE_SIGMA_M) -> DroneLog:
    """A DJI SRT as drone fixes (lat, lon, abs_alt through the site origin; an entry
    without a position is left out, one without abs_alt has no z). `utc_offset_h`:
    the drone clock's offset from UTC (local = UTC + offset).

    Each record by its RTK state (skygraph.datasets.srt's `fix_quality`): fixed and
    float records are absolute fixes at their RtkStd sigmas (at least RTK_MIN_SIGMA_M;
    RTK_FIXED_SIGMA_M, RTK_FLOAT_SIGMA_M when not given), their height ellipsoidal as
    site.yaml's origin is; single records, and every record of a file without RTK
    fields, are consumer fixes (`white_sigma_m` about a wandering bias, the height
    above sea level and barometric); a record whose RTK state is none is left out."""
    from skygraph.datasets.gps import geodetic_to_enu
    from skygraph.datasets.srt import load_srt

    telemetry = load_srt(path)
    quality = [e.fix_quality for e in telemetry.entries]
    rtk = any(q in ("fixed", "float") for q in quality)
    if site.origin_lla is None and rtk:
        raise ConfigError(site_path, f"origin is required to use {path}'s RTK positions: they are WGS84 and mean "
                                     f"nothing in a local frame (add origin: [lat, lon, alt], the WGS84 point of "
                                     f"the site's ENU origin, ellipsoidal height)")
    origin = _origin(site, site_path)
    _warn_all(str(path), telemetry.warnings)
    lat, lon, alt = (telemetry.column(c) for c in ("lat_deg", "lon_deg", "abs_alt_m"))
    has = np.isfinite(lat) & np.isfinite(lon)
    none = np.array([q == "none" for q in quality], dtype=bool)
    if np.any(none & has):
        warn(f"{path}: {int(np.sum(none & has))} of {len(telemetry)} entries say RtkFlag 0 (no position): left out")
    has &= ~none
    if not np.any(has):
        raise InputError(path, "no entry with a GPS position: nothing to use as drone fixes")
    site_t = np.full((len(telemetry), 3), np.nan)
    site_t[has] = geodetic_to_enu(lat[has], lon[has], np.where(np.isfinite(alt[has]), alt[has], origin[2]), origin)
    site_t[~np.isfinite(alt), 2] = np.nan
    starts = telemetry.start_ns
    keep = np.flatnonzero(has)
    sigma = np.empty((len(keep), 3))
    absolute = np.zeros(len(keep), dtype=bool)
    for row, k in enumerate(keep):
        entry = telemetry.entries[k]
        if entry.fix_quality in ("fixed", "float"):
            default = RTK_FIXED_SIGMA_M if entry.fix_quality == "fixed" else RTK_FLOAT_SIGMA_M
            stated = np.maximum(np.asarray(default if entry.rtk_std_m is None else entry.rtk_std_m, float),
                                RTK_MIN_SIGMA_M)
            # The digits written round the position: a uniform error of one step, step^2 / 12.
            step_m = _degree_step_m(entry.position_decimals, float(lat[k]))
            stated[:2] = np.hypot(stated[:2], step_m / np.sqrt(12.0))
            sigma[row] = stated
            absolute[row] = True
        else:
            sigma[row] = white_sigma_m
    fixes = _near_site(FixLog("drone", str(path), starts[keep].copy(), "video", site_t[keep], sigma, absolute), site,
                       "positions")
    video_start = None
    for entry in telemetry.entries:
        if entry.datetime is not None:
            local = entry.datetime.replace(tzinfo=dt.timezone(dt.timedelta(hours=utc_offset_h)))
            video_start = epoch_ns(local) - entry.start_ns
            break
    return DroneLog(fixes, video_start)


def _degree_step_m(decimals: int | None, lat_deg: float) -> np.ndarray:
    """(east, north) metres of one unit in the last decimal place of a position written
    with `decimals` places (zero when not known: the value is taken as exact)."""
    if decimals is None:
        return np.zeros(2)
    north = 111_320.0 * 10.0 ** -decimals
    return np.array([north * np.cos(np.radians(lat_deg)), north])


RTK_TIE_WARN_M = 1.0
"""RTK camera positions whose median distance from the cameras the markers give
exceeds this say that site.yaml's origin does not tie the survey's frame to WGS84."""


def check_rtk_tie(log: FixLog, stamps_ns: Sequence[int], site_t_cameras: np.ndarray, source: str) -> float | None:
    """The median horizontal distance, metres, from the log's absolute fixes to the
    per-frame camera centres (pass 1's PnP, `site_t_cameras` (F, 3) NaN where none)
    at their nearest frames within 0.1 s; a warning when beyond RTK_TIE_WARN_M (the
    site's ENU frame is not where its origin says, or the survey is not in WGS84).
    None without an absolute fix beside a camera."""
    if not np.any(log.absolute) or not len(stamps_ns):
        return None
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    fix_ns = log.stamp_ns[log.absolute]
    nearest = np.clip(np.searchsorted(stamps, fix_ns), 0, len(stamps) - 1)
    before = np.clip(nearest - 1, 0, len(stamps) - 1)
    nearest = np.where(np.abs(stamps[before] - fix_ns) < np.abs(stamps[nearest] - fix_ns), before, nearest)
    close = np.abs(stamps[nearest] - fix_ns) <= 100_000_000
    cameras = np.asarray(site_t_cameras, dtype=float)[nearest]
    usable = close & np.all(np.isfinite(cameras[:, :2]), axis=1)
    if not usable.any():
        return None
    distance = float(np.median(np.hypot(*(log.site_t[log.absolute][usable, :2] - cameras[usable, :2]).T)))
    if distance > RTK_TIE_WARN_M:
        warn(f"{source}: its RTK positions lie {distance:.3g} m (median) from the cameras the markers give: "
             f"site.yaml's origin does not tie the survey's frame to WGS84, or "
             f"the survey is in another datum; the RTK fixes will pull the flight towards their frame")
    return distance


def epoch_ns(moment: dt.datetime) -> int:
    """ns since 1970-01-01 UTC of a zone-aware datetime, exactly."""
    delta = moment - _EPOCH
    return (delta.days * 86_400 + delta.seconds) * _NS_PER_S + delta.microseconds * 1000


def parse_video_start(text: str) -> int:
    """`--video-start`: ISO 8601 (`2024-06-12T09:30:00.387Z`, or with an offset);
    a time without a zone is UTC. ns since 1970 UTC."""
    try:
        moment = dt.datetime.fromisoformat(text.strip())
    except ValueError:
        raise InputError("--video-start", f"expected an ISO 8601 UTC time such as 2024-06-12T09:30:00.387Z, "
                                          f"got {text!r}") from None
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=dt.timezone.utc)
    return epoch_ns(moment)


def log_offset_ns(log: FixLog, video_start_ns: int | None) -> int:
    """The log-clock time of video frame 0 (skygraph.datasets.timejoin's offset_ns).
    InputError when the log is on UTC and no video start is known."""
    if log.time_reference == "video":
        return 0
    if video_start_ns is None:
        raise InputError(log.source, "times are UTC: give --video-start (the UTC of the first video frame) or "
                                     "--telemetry (the drone's SRT, whose clock gives it)")
    if log.time_reference == "utc":
        return int(video_start_ns)
    # NMEA without a date: days counted from the first fix's. Take the video's time
    # of day on whichever day puts the log's middle nearest the video.
    time_of_day = int(video_start_ns) % _NS_PER_DAY
    middle = int(np.median(log.stamp_ns)) if len(log) else 0
    return min((time_of_day + k * _NS_PER_DAY for k in (-1, 0, 1, 2)), key=lambda o: abs(middle - o))


@dataclass(frozen=True)
class JoinReport:
    """How a log met the frames read."""

    fixes: int
    """Fixes in the log."""
    joined: int
    """Fixes given to a frame."""
    log_span_s: tuple[float, float] | None
    """First and last fix, seconds of video time."""

    def as_dict(self) -> dict:
        span = None if self.log_span_s is None else [round(v, 3) for v in self.log_span_s]
        return {"fixes": self.fixes, "joined": self.joined, "log_span_s": span}


def join_fixes(log: FixLog, frames: Sequence[int], frame_ns: Sequence[int], frame_rate_hz: float,
               offset_ns: int = 0, clock_offset_s: float = 0.0, assign_at_s: float | None = None,
               lever_arm_m: Sequence[float] = (0.0, 0.0, 0.0),
               lever_arm_sigma_m: float = 0.0) -> tuple[GpsFixes, JoinReport]:
    """The log's fixes on the frames read (see the module docstring): nearest frame
    within half a frame period, each fix once, moved to the frame's time along
    the log's velocity. `offset_ns`: the log-clock time of frame 0 (log_offset_ns);
    `clock_offset_s`: the log's clock offset (video time = log time + offset,
    skygraph.estimation.clock_offset); `assign_at_s`: the offset at which each fix
    picks its frame (None: `clock_offset_s`), so that the fixes of a profile's nearby
    offsets stay on the same frames and only move along their velocity;
    `lever_arm_m`: the antenna in the body frame, carried by the fixes with its prior
    1-sigma `lever_arm_sigma_m` (0: known) and each fix's `absolute` flag."""
    from skygraph.datasets.timejoin import join_to_frames

    frames = np.asarray(frames, dtype=np.int64)
    frame_ns = np.asarray(frame_ns, dtype=np.int64)
    video_ns = log.stamp_ns - np.int64(offset_ns) + np.int64(round(clock_offset_s * 1e9))
    assign_ns = video_ns if assign_at_s is None else (
        log.stamp_ns - np.int64(offset_ns) + np.int64(round(assign_at_s * 1e9)))
    span = (float(video_ns[0]) / 1e9, float(video_ns[-1]) / 1e9) if len(log) else None
    empty = GpsFixes(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), lever_arm_m, None, lever_arm_sigma_m)
    if not len(log) or not len(frames):
        return empty, JoinReport(len(log), 0, span)
    half_frame_ns = int(0.5e9 / frame_rate_hz)
    joined = join_to_frames(assign_ns, np.arange(len(log), dtype=float), frame_ns, tolerance_ns=half_frame_ns)
    rows = np.flatnonzero(joined.mask)
    samples = joined.sample_index[rows]
    usable = np.all(np.isfinite(log.site_t[samples, :2]), axis=1)
    rows, samples = rows[usable], samples[usable]
    # A fix midway between two frames is the nearest of both: give it to the first.
    samples, first = np.unique(samples, return_index=True)
    rows = rows[first]
    if not len(rows):
        return empty, JoinReport(len(log), 0, span)
    velocity = _velocity(video_ns, log.site_t)[samples]
    dt_s = (frame_ns[rows] - video_ns[samples]) * 1e-9
    site_t = log.site_t[samples] + np.where(np.isfinite(velocity), velocity, 0.0) * dt_s[:, None]
    order = np.argsort(frames[rows], kind="stable")
    fixes = GpsFixes(frames[rows][order], site_t[order], log.sigma_m[samples][order], lever_arm_m,
                     log.absolute[samples][order], lever_arm_sigma_m)
    return fixes, JoinReport(len(log), len(fixes), span)


def _velocity(stamp_ns: np.ndarray, site_t: np.ndarray) -> np.ndarray:
    """(N, 3) m/s by the difference of the nearest fixes at least VELOCITY_BASE_S / 2
    before and after (one-sided at an end or a gap), each within VELOCITY_SPAN_S; NaN
    where the fix has no neighbour that near."""
    n = len(stamp_ns)
    t = stamp_ns * 1e-9
    out = np.full((n, 3), np.nan)
    if n < 2:
        return out
    half = 0.5 * VELOCITY_BASE_S * 0.98  # a 5 Hz log's neighbours, 0.2 s apart, are far enough
    index = np.arange(n)
    lo = np.searchsorted(t, t - half, side="right") - 1
    hi = np.searchsorted(t, t + half, side="left")
    # Only strictly before and after, within the span; else the fix itself (one-sided).
    lo = np.where((lo >= 0) & (lo < index) & (t - t[np.clip(lo, 0, n - 1)] <= VELOCITY_SPAN_S), lo, index)
    hi = np.where((hi < n) & (hi > index) & (t[np.clip(hi, 0, n - 1)] - t <= VELOCITY_SPAN_S), hi, index)
    moved = hi > lo
    out[moved] = (site_t[hi[moved]] - site_t[lo[moved]]) / (t[hi[moved]] - t[lo[moved]])[:, None]
    return out


# ---------------------------------------------------------------------------
# ground homographies during pass 1

HOMOGRAPHY_METHODS = ("klt", "sift", "off")


KLT_MAX_CORNERS = 300
"""Corners KLT tracks per pair. The smoother takes 30 spread pairs of a homography;
300 corners leave RANSAC ten times that, and cost 13 ms a pair at 640x360 where
skygraph.frontend.homography's 1,000 cost 67 ms (LK's time grows faster than the count)."""


def homography_config(method: str) -> HomographyConfig:
    """The pipeline's settings for `method` (klt or sift): KLT tracks KLT_MAX_CORNERS
    corners; SIFT keeps skygraph.frontend.homography's 1,000 keypoints (its ratio test
    discards most, and its cost is the detection, not the matching)."""
    if method == "klt":
        return HomographyConfig(method="klt", max_features=KLT_MAX_CORNERS)
    return HomographyConfig(method=method)


@dataclass(frozen=True)
class PairingConfig:
    """Which frames pass 1 pairs by a ground homography, and how."""

    homography: HomographyConfig = field(default_factory=lambda: homography_config("klt"))
    """skygraph.frontend.homography settings (`homography_config`)."""
    min_feature_markers: int = 4
    """A frame with fewer feature markers detected needs a homography (PnP needs four)."""
    keyframe_interval_frames: int = 10
    """A new keyframe at least this often within a stretch: the shared ground
    shrinks as the drone moves, and KLT wants small motion."""
    min_keyframe_inliers: int = 80
    """A pair with fewer inliers makes its frame the next keyframe (the overlap is going)."""

    def __post_init__(self):
        if self.min_feature_markers < 1:
            raise ValueError(f"min_feature_markers: expected at least 1, got {self.min_feature_markers}")
        if self.keyframe_interval_frames < 1:
            raise ValueError(f"keyframe_interval_frames: expected at least 1, got {self.keyframe_interval_frames}")
        if self.min_keyframe_inliers < 0:
            raise ValueError(f"min_keyframe_inliers: expected >= 0, got {self.min_keyframe_inliers}")


@dataclass(eq=False)
class _View:
    """A frame pass 1 keeps for pairing: its image (as given), detections and,
    once it is a keyframe, its mask and features."""

    frame: int
    image: np.ndarray
    detections: FrameDetections
    mask: np.ndarray | None = None
    features: GroundFeatures | None = None


class GroundPairing:
    """Offered every frame of pass 1 in video order (`offer`); computes the ground
    homographies the smoother needs (see the module docstring). `observations`
    and `counts()` are read after the pass. It keeps the images offered (the
    previous frame and the keyframe) by reference: a frame source must not reuse
    its buffers (skygraph.datasets.video.iter_frames does not)."""

    def __init__(self, site: Site, camera: CameraModel, config: PairingConfig = PairingConfig()):
        self._camera = camera
        self._config = config
        self._feature_ids = frozenset(m.marker_id for m in site.feature_markers)
        self._target_ids = frozenset(t.marker_id for t in site.targets)
        self._previous: _View | None = None
        self._previous_needy = False
        self._key: _View | None = None
        self.observations: list[HomographyObservation] = []
        self._needy = 0
        self._attempts = 0
        self._failures: Counter = Counter()
        self._keyframes = 0
        self._seconds = 0.0

    def needs_pair(self, detections: FrameDetections) -> bool:
        """Fewer than min_feature_markers feature markers in the frame."""
        seen = sum(m.marker_id in self._feature_ids for m in detections.markers)
        return seen < self._config.min_feature_markers

    def offer(self, detections: FrameDetections, image: np.ndarray) -> float:
        """Pair this frame if it or the one before needs it; seconds spent."""
        started = time.perf_counter()
        needy = self.needs_pair(detections)
        self._needy += needy
        current = _View(detections.frame, image, detections)
        if needy or self._previous_needy:
            self._pair(current, needy)
        else:
            self._key = None
        self._previous, self._previous_needy = current, needy
        spent = time.perf_counter() - started
        self._seconds += spent
        return spent

    def _pair(self, current: _View, needy: bool) -> None:
        if self._key is None:
            if self._previous is None:
                self._key = self._keyframe(current)  # the flight starts in a stretch
                return
            self._key = self._keyframe(self._previous)
        found = self._homography(self._key, current)
        if isinstance(found, HomographyFailure) and self._previous is not None and self._key is not self._previous:
            # The keyframe's ground may have gone out of view: the frame before shares the most.
            self._key = self._keyframe(self._previous)
            found = self._homography(self._key, current)
        if isinstance(found, HomographyFailure):
            self._key = self._keyframe(current) if needy else None  # the chain restarts here
            return
        self.observations.append(found)
        if not needy:
            self._key = None  # the stretch is closed on a frame PnP fixes
        elif (current.frame - self._key.frame >= self._config.keyframe_interval_frames
              or found.inlier_count < self._config.min_keyframe_inliers):
            self._key = self._keyframe(current)

    def _mask(self, view: _View) -> np.ndarray:
        if view.mask is None:
            view.mask = equipment_mask(view.image.shape, view.detections.markers, self._target_ids,
                                       self._config.homography.equipment_radius_marker_sizes)
        return view.mask

    def _keyframe(self, view: _View) -> _View:
        if view.features is None:
            view.features = ground_features(view.image, self._mask(view), self._config.homography)
        self._keyframes += 1
        return view

    def _homography(self, key: _View, current: _View) -> HomographyObservation | HomographyFailure:
        self._attempts += 1
        config = self._config.homography
        if config.method == "sift":
            # Found once here, kept if this frame becomes the next keyframe.
            current.features = ground_features(current.image, self._mask(current), config)
        found = ground_homography(key.image, current.image, self._mask(key), self._mask(current), config,
                                  frame_a=key.frame, frame_b=current.frame, camera=self._camera,
                                  features_a=key.features, features_b=current.features)
        if isinstance(found, HomographyFailure):
            self._failures[_reason_kind(found.reason)] += 1
        return found

    def counts(self) -> dict:
        """For summary.json: frames that needed a pair, pairs tried, made, failed
        (by reason), keyframes, wall time."""
        failed = sum(self._failures.values())
        return {
            "method": self._config.homography.method,
            "min_feature_markers": self._config.min_feature_markers,
            "frames_needing": self._needy,
            "attempts": self._attempts,
            "made": len(self.observations),
            "failed": failed,
            "failures": dict(self._failures.most_common()),
            "keyframes": self._keyframes,
            "wall_s": round(self._seconds, 3),
        }


def _reason_kind(reason: str) -> str:
    """A failure's reason without its numbers, so that counts group."""
    words = [w for w in reason.replace("(", " ").replace(")", " ").split() if not any(c.isdigit() for c in w)]
    return " ".join(words[:8])
