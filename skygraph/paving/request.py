"""`TrackRequest`: every option of `skygraph track`, typed and checked.

A request is checked when it is made: a bad field raises `InputError` with the
line the command prints for the same mistake (`--max-frames: expected a
positive number of frames, got 0`). Files are not opened here; `run_track`
(skygraph.paving.run) reads them and names the one that is wrong.

This module stays light (no numpy, OpenCV or GTSAM at import): the CLI and
batch build requests before anything heavy is needed.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterable, Mapping

from skygraph.errors import InputError

METHODS = ("pnp", "filter", "smoother")
"""Estimation methods (the same as skygraph.paving.solve.METHODS)."""
DETECTOR_BACKENDS = ("auto", "opencv", "apriltag")
HOMOGRAPHY_METHODS = ("klt", "sift", "off")

@dataclass(frozen=True)
class TrackRequest:
    """One `skygraph track` run: the flight's files, the method and its options."""

    video: Path
    """The flight video (VIDEO)."""
    camera: Path
    """camera.yaml: the intrinsics, OpenCV FileStorage (--camera)."""
    site: Path
    """site.yaml: marker dictionary, surveyed feature markers and targets (--site)."""
    out: Path
    """Output directory, created if missing (--out)."""
    method: str = "smoother"
    """pnp, filter or smoother (--method)."""
    rts: bool = False
    """filter only: add the Rauch-Tung-Striebel backward pass (--rts)."""
    online: bool = False
    """smoother only: the incremental fixed-lag smoother, causal estimates (--online)."""
    refine_intrinsics: bool = False
    """smoother only: estimate the intrinsics with camera.yaml as their prior (--refine-intrinsics)."""
    refine_readout: bool = False
    """smoother only, batch: estimate the rolling shutter's readout from the flight, camera.yaml's
    readout_time_s (0 when absent) its prior (--refine-readout)."""
    plane_z0: bool = False
    """pnp only: intersect target rays with z = 0, as the paving paper did (--plane-z0)."""
    detector_params: Path | None = None
    """detector.yaml: cv2.aruco.DetectorParameters fields; None for the defaults (--params)."""
    detector_backend: str = "auto"
    """auto, opencv or apriltag (--backend)."""
    full_frame: bool = False
    """Search every frame whole, in one thread, instead of round predicted positions (--full-frame)."""
    max_frames: int | None = None
    """Stop after the first N frames; None reads the whole video (--max-frames)."""
    gps: tuple[tuple[str, Path], ...] = ()
    """(target name, rover log: NMEA or CSV) pairs, at most one per target; smoother only (--gps)."""
    telemetry: Path | None = None
    """The drone's DJI SRT file; smoother only (--telemetry)."""
    gps_offsets: tuple[tuple[str, float, float], ...] = ()
    """(target name, offset s, its 1-sigma s) of a rover log's clock (video time = log time +
    offset; sigma 0: known, not estimated); a log not named has the default prior, 0 +- 1 s
    (--gps-offset TARGET=S[+-SIGMA])."""
    telemetry_offset: tuple[float, float] | None = None
    """(offset s, 1-sigma s) of the SRT's clock; None: the default prior (--telemetry-offset)."""
    telemetry_antenna_m: tuple[float, float, float] | None = None
    """The drone's GNSS antenna in the camera's axes (x right, y down, z along the optical
    axis), metres; None: at the camera centre (--telemetry-antenna)."""
    telemetry_antenna_sigma_m: float | None = None
    """1-sigma per axis of that antenna position for the SRT's RTK records, metres (the
    antenna is then estimated about it); None: 0 (known) when telemetry_antenna_m is given,
    DEFAULT_RTK_ANTENNA_SIGMA_M when not (--telemetry-antenna-sigma)."""
    video_start_utc_ns: int | None = None
    """UTC of the first video frame, ns since the Unix epoch; None: from the SRT's clock (--video-start)."""
    srt_utc_offset_h: float = 0.0
    """The SRT clock's offset from UTC in hours, within [-14, 14] (--srt-utc-offset)."""
    homography: str = "klt"
    """Ground homographies for frames with few feature markers: klt, sift or off; smoother only (--homography)."""
    log_image_rate_hz: float = 5.0
    """JPEG frames per second of video in run.mcap; 0 logs none (--log-image-rate)."""
    log_image_width_px: int = 1280
    """Logged frames are downscaled to at most this width, at least 16 (--log-image-width)."""
    log_start_time_ns: int | None = None
    """Absolute time of the first frame in run.mcap, ns since the Unix epoch; None: from 0 (--log-start-time)."""
    report: bool = True
    """Write DIR/report.html (False: --no-report)."""

    def __post_init__(self):
        for name, (option, kind) in OPTIONS.items():
            value = getattr(self, name)
            if kind == "path" and isinstance(value, str):
                object.__setattr__(self, name, Path(value))  # a str is taken for a path
            if kind == "choice" and value not in CHOICES[name]:
                raise InputError(option, f"expected one of {', '.join(CHOICES[name])}, got {value!r}")
        object.__setattr__(self, "gps", _gps_pairs(self.gps))
        object.__setattr__(self, "gps_offsets", _gps_offsets(self.gps_offsets, self.gps))
        if self.telemetry_offset is not None:
            object.__setattr__(self, "telemetry_offset", _offset("--telemetry-offset", *self.telemetry_offset))
        if self.telemetry_antenna_m is not None:
            object.__setattr__(self, "telemetry_antenna_m", _antenna("--telemetry-antenna", self.telemetry_antenna_m))
        if self.telemetry_antenna_sigma_m is not None:
            sigma = float(self.telemetry_antenna_sigma_m)
            if not (0 <= sigma <= MAX_ANTENNA_M):
                raise InputError("--telemetry-antenna-sigma", f"expected 0 (known) to {MAX_ANTENNA_M:g} metres, "
                                                              f"got {sigma:g}")
            object.__setattr__(self, "telemetry_antenna_sigma_m", sigma)
        for option, value in (("--telemetry-offset", self.telemetry_offset),
                              ("--telemetry-antenna", self.telemetry_antenna_m),
                              ("--telemetry-antenna-sigma", self.telemetry_antenna_sigma_m)):
            if value is not None and self.telemetry is None:
                raise InputError(option, "needs --telemetry (the drone's SRT it describes)")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError("--max-frames", f"expected a positive number of frames, got {self.max_frames}")
        if self.rts and self.method != "filter":
            raise InputError("--rts", f"expected --method filter (the RTS pass smooths the filter), "
                                      f"got --method {self.method}")
        if self.online and self.method != "smoother":
            raise InputError("--online", f"expected --method smoother (the filter is online already), "
                                         f"got --method {self.method}")
        if self.plane_z0 and self.method != "pnp":
            raise InputError("--plane-z0", f"expected --method pnp (the paper's z = 0 plane would bias the "
                                           f"{self.method}'s measurements), got --method {self.method}")
        if self.refine_readout and (self.method != "smoother" or self.online):
            raise InputError("--refine-readout", "expected --method smoother without --online (the batch "
                                                 f"smoother estimates the readout), got --method {self.method}"
                                                 + (" --online" if self.online else ""))
        if self.refine_intrinsics and self.method != "smoother":
            raise InputError("--refine-intrinsics", f"expected --method smoother (only the factor graph refines "
                                                    f"the intrinsics), got --method {self.method}")
        # The other methods ignore the SRT (with a warning), so its clock is checked only where it is used.
        if self.method == "smoother" and not (-14 <= self.srt_utc_offset_h <= 14):
            raise InputError("--srt-utc-offset", f"expected hours between -14 and 14, got {self.srt_utc_offset_h:g}")
        if self.log_start_time_ns is not None and self.log_start_time_ns < 0:
            raise InputError("--log-start-time", f"expected a time after 1970, got {self.log_start_time_ns} ns")
        self.log_settings()  # the --log-* values' own ranges

    def log_settings(self, video_start_utc_ns: int | None = None):
        """skygraph.logs.base.LogSettings of the --log-* fields; the log's first frame at
        --log-start-time, else at the video's UTC start when known, else at 0."""
        # Imported here: the log writer pulls in MCAP and OpenCV, which making a request does not need.
        from skygraph.logs.base import log_settings_from_options

        start = self.log_start_time_ns if self.log_start_time_ns is not None else video_start_utc_ns
        return log_settings_from_options(self.log_image_rate_hz, self.log_image_width_px, start or 0)

    def command_line(self) -> list[str]:
        """The `skygraph track` arguments of this request: the files, the method, and the
        other options not at their default (for display: batch.json shows the command that
        reproduces a flight)."""
        argv = [str(self.video), "--camera", str(self.camera), "--site", str(self.site)]
        defaults = {f.name: f.default for f in fields(self)}
        for name, (option, kind) in OPTIONS.items():
            value = getattr(self, name)
            if name in LAYOUT_FIELDS or (value == defaults[name] and name != "method"):
                continue
            if kind in ("flag", "no-flag"):
                argv.append(option)
            elif kind == "gps":
                argv += [token for target, path in value for token in (option, f"{target}={path}")]
            elif kind == "gps_offset":
                argv += [token for target, mean, sigma in value
                         for token in (option, f"{target}={offset_text(mean, sigma)}")]
            elif kind == "offset":
                argv += [option, offset_text(*value)]
            elif kind == "vector":
                argv += [option, ",".join(f"{v:g}" for v in value)]
            elif kind == "utc":
                argv += [option, _iso_utc(value)]
            else:
                argv += [option, str(value)]
        return argv + ["--out", str(self.out)]


LAYOUT_FIELDS = ("video", "camera", "site", "out")
"""The fields that say which flight and where its outputs go (batch sets them from the flight's layout)."""

#: Each field's `skygraph track` option and how the option gives its value, in the order
#: of `skygraph track --help`. Kinds: path; flag; no-flag (the option sets the field
#: False); choice (one of CHOICES); int; float; utc (--video-start: ISO 8601, UTC when
#: it has no zone); time (--log-start-time: ns since the Unix epoch or ISO 8601 with a
#: zone); gps (TARGET=FILE, once per target); gps_offset (TARGET=S[+-SIGMA], once per
#: target); offset (S[+-SIGMA]); vector (X,Y,Z).
OPTIONS: dict[str, tuple[str, str]] = {
    "video": ("VIDEO", "path"),
    "camera": ("--camera", "path"),
    "site": ("--site", "path"),
    "method": ("--method", "choice"),
    "rts": ("--rts", "flag"),
    "online": ("--online", "flag"),
    "refine_intrinsics": ("--refine-intrinsics", "flag"),
    "refine_readout": ("--refine-readout", "flag"),
    "plane_z0": ("--plane-z0", "flag"),
    "detector_params": ("--params", "path"),
    "detector_backend": ("--backend", "choice"),
    "full_frame": ("--full-frame", "flag"),
    "max_frames": ("--max-frames", "int"),
    "gps": ("--gps", "gps"),
    "telemetry": ("--telemetry", "path"),
    "gps_offsets": ("--gps-offset", "gps_offset"),
    "telemetry_offset": ("--telemetry-offset", "offset"),
    "telemetry_antenna_m": ("--telemetry-antenna", "vector"),
    "telemetry_antenna_sigma_m": ("--telemetry-antenna-sigma", "float"),
    "video_start_utc_ns": ("--video-start", "utc"),
    "srt_utc_offset_h": ("--srt-utc-offset", "float"),
    "homography": ("--homography", "choice"),
    "out": ("--out", "path"),
    "log_image_rate_hz": ("--log-image-rate", "float"),
    "log_image_width_px": ("--log-image-width", "int"),
    "log_start_time_ns": ("--log-start-time", "time"),
    "report": ("--no-report", "no-flag"),
}

#: The values a choice field takes.
CHOICES: dict[str, tuple[str, ...]] = {"method": METHODS, "detector_backend": DETECTOR_BACKENDS,
                                       "homography": HOMOGRAPHY_METHODS}


def gps_pair(text: str) -> tuple[str, Path]:
    """(target name, path) of one `--gps TARGET=FILE`."""
    name, sep, path = text.partition("=")
    name = name.strip()
    if not sep or not name or not path:
        raise InputError("--gps", f"expected TARGET=FILE (a target of the site and its rover log), got {text!r}")
    return name, Path(path)


def _gps_pairs(value: Iterable[tuple[str, str | Path]] | Mapping[str, str | Path]) -> tuple[tuple[str, Path], ...]:
    """(target, path) pairs, each target once; a mapping of target to path is taken too."""
    pairs = value.items() if isinstance(value, Mapping) else value
    out: list[tuple[str, Path]] = []
    for pair in pairs:
        if isinstance(pair, (str, bytes)) or len(pair) != 2 or not str(pair[0]).strip() or not str(pair[1]):
            raise InputError("--gps", f"expected TARGET=FILE (a target of the site and its rover log), got {pair!r}")
        name, path = str(pair[0]).strip(), Path(pair[1])
        if any(name == seen for seen, _ in out):
            raise InputError("--gps", f"expected one log per target, got two for {name!r}")
        out.append((name, path))
    return tuple(out)


MAX_OFFSET_S = 3600.0
"""A clock offset beyond an hour is a time zone or a wrong day, not an offset (see --video-start)."""
MAX_OFFSET_SIGMA_S = 60.0
MAX_ANTENNA_M = 10.0
"""An antenna farther than this from its marker or camera is a unit mistake (millimetres for metres)."""
DEFAULT_RTK_ANTENNA_SIGMA_M = 0.15
"""The drone antenna's prior 1-sigma per axis for RTK records when --telemetry-antenna is
not given: a drone's antenna sits within a few decimetres of its camera."""


def telemetry_antenna_sigma(request: "TrackRequest") -> float:
    """The drone antenna's prior 1-sigma per axis (TrackRequest.telemetry_antenna_sigma_m's rule)."""
    if request.telemetry_antenna_sigma_m is not None:
        return request.telemetry_antenna_sigma_m
    return 0.0 if request.telemetry_antenna_m is not None else DEFAULT_RTK_ANTENNA_SIGMA_M


def offset_text(mean_s: float, sigma_s: float) -> str:
    """S+-SIGMA as --gps-offset and --telemetry-offset read it."""
    return f"{mean_s:g}+-{sigma_s:g}"


def parse_offset(option: str, text: str) -> tuple[float, float]:
    """(offset s, 1-sigma s) of S (a known offset: sigma 0) or S+-SIGMA (a prior to estimate from)."""
    mean, sep, sigma = text.strip().partition("+-")
    try:
        values = (float(mean), float(sigma) if sep else 0.0)
    except ValueError:
        raise InputError(option, f"expected S or S+-SIGMA in seconds (video time = log time + S), e.g. 0.3 or "
                                 f"0+-0.5, got {text!r}") from None
    return _offset(option, *values)


def _offset(option: str, mean_s: float, sigma_s: float) -> tuple[float, float]:
    import math

    mean_s, sigma_s = float(mean_s), float(sigma_s)
    if not (math.isfinite(mean_s) and abs(mean_s) <= MAX_OFFSET_S):
        raise InputError(option, f"expected an offset within {MAX_OFFSET_S:g} s, got {mean_s:g}")
    if not (math.isfinite(sigma_s) and 0 <= sigma_s <= MAX_OFFSET_SIGMA_S):
        raise InputError(option, f"expected a sigma of 0 (known) to {MAX_OFFSET_SIGMA_S:g} s, got {sigma_s:g}")
    return mean_s, sigma_s


def gps_offset(text: str) -> tuple[str, float, float]:
    """(target name, offset s, sigma s) of one `--gps-offset TARGET=S[+-SIGMA]`."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise InputError("--gps-offset", f"expected TARGET=S or TARGET=S+-SIGMA (seconds), got {text!r}")
    return (name.strip(), *parse_offset("--gps-offset", value))


def _gps_offsets(value, gps: tuple[tuple[str, Path], ...]) -> tuple[tuple[str, float, float], ...]:
    out: list[tuple[str, float, float]] = []
    for item in value:
        if isinstance(item, str):
            item = gps_offset(item)
        name, mean, sigma = item
        if any(name == seen for seen, _, _ in out):
            raise InputError("--gps-offset", f"expected one offset per target, got two for {name!r}")
        if name not in {target for target, _ in gps}:
            raise InputError("--gps-offset", f"expected a target given a log with --gps "
                                             f"({', '.join(t for t, _ in gps) or 'none is'}), got {name!r}")
        out.append((name, *_offset("--gps-offset", mean, sigma)))
    return tuple(out)


def parse_antenna(option: str, text: str) -> tuple[float, float, float]:
    """X,Y,Z metres."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise InputError(option, f"expected X,Y,Z in metres, e.g. 0,0,-0.15, got {text!r}")
    return _antenna(option, values)


def _antenna(option: str, values) -> tuple[float, float, float]:
    import math

    values = tuple(float(v) for v in values)
    if len(values) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_ANTENNA_M for v in values):
        raise InputError(option, f"expected X,Y,Z in metres, each within {MAX_ANTENNA_M:g} m, got {values}")
    return values


def _iso_utc(stamp_ns: int) -> str:
    """ns since the Unix epoch as ISO 8601 UTC, to the microsecond (as --video-start reads it)."""
    import datetime as dt

    moment = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc) + dt.timedelta(microseconds=stamp_ns // 1000)
    return moment.isoformat().replace("+00:00", "Z")
