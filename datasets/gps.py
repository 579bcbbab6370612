"""GNSS rover logs of a target (NMEA 0183 or CSV), read into a `GpsTrack` (the writers are in gps_writers).

NMEA: `GGA` gives the fix (time of day, position, fix quality, satellites,
HDOP, altitude above the geoid and the geoid separation), `RMC` the date (and
the position when a log has no GGA), `GST` the receiver's own 1-sigma errors.
Every sentence's checksum is verified; a bad, missing or malformed sentence is
skipped and named by its line number in `GpsTrack.warnings`.

CSV: a header naming the columns, in any order and any of these spellings
(case-insensitive, units in brackets or as a suffix allowed):

- time: `time`, `t`, `timestamp`, `stamp`, `datetime`, `utc`: seconds, or
  ISO-8601 (`2024-05-01T10:00:00.25Z`); `_ms` / `_ns` suffixes rescale. Numeric
  seconds above 1e8 are Unix time (UTC), smaller ones relative to the log's zero.
- position: `lat`/`latitude`, `lon`/`longitude`/`lng`/`long`, optional
  `alt`/`altitude`/`height`/`h`/`ele`; or local `x`, `y`, `z` (`east`, `north`,
  `up`) in metres.
- optional 1-sigma accuracy: `std_h`/`sigma_h`/`hacc`/..., `std_v`/`sigma_v`/
  `vacc`/..., per axis `std_x`/`std_y`/`std_z` (`sdn`, `sde`, `sdu`, ...), or a
  single `std`/`sigma`/`accuracy` (horizontal; vertical then twice it);
  optional `fix`/`quality` (GGA codes), `hdop`, `sats`/`satellites`.

Heights: `alt_m` is the height above the WGS84 ellipsoid (GGA: altitude above
the geoid plus the geoid separation), the height `pymap3d.geodetic2enu` and a
site's `origin` use. A CSV's height is taken as it stands.

Uncertainty: `sigma_h_m` is the 1-sigma of EACH horizontal axis (east, north),
`sigma_v_m` of the vertical, from the file when it gives them, else from the
fix quality (`DEFAULT_SIGMA_M`):

    GGA quality              sigma_h    sigma_v
    1 single point (SPS)     2.5 m      5.0 m
    2 differential (DGPS)    0.5 m      1.0 m
    3 PPS                    2.5 m      5.0 m
    4 RTK fixed              0.02 m     0.04 m
    5 RTK float              0.20 m     0.40 m
    6 dead reckoning         10.0 m     20.0 m
    unknown (CSV, no column) 2.5 m      5.0 m   (assumed single point, with a warning)

Quality 0 (no fix), 7 (manual input) and 8 (simulator) are not measurements and
are skipped.
"""

from __future__ import annotations

import csv
import datetime as dt
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pymap3d

from skygraph.datasets.errors import DataFileError

DEFAULT_SIGMA_M: dict[int, tuple[float, float]] = {
    1: (2.5, 5.0),
    2: (0.5, 1.0),
    3: (2.5, 5.0),
    4: (0.02, 0.04),
    5: (0.20, 0.40),
    6: (10.0, 20.0),
}
"""GGA fix quality -> (horizontal per-axis, vertical) 1-sigma in metres."""
UNKNOWN_FIX_SIGMA_M = (2.5, 5.0)
FIX_NONE, FIX_SINGLE, FIX_DGPS, FIX_RTK_FIXED, FIX_RTK_FLOAT, FIX_UNKNOWN = 0, 1, 2, 4, 5, -1
TIME_REFERENCES = ("utc", "utc_time_of_day", "relative")

_NS_PER_S = 1_000_000_000
_NS_PER_DAY = 86_400 * _NS_PER_S
_MAX_LISTED = 5


@dataclass(frozen=True)
class GpsTrack:
    """A rover's fixes in time order, one row per fix (arrays are read-only).

    Build one with `make_track`, which fills and checks the fields.
    """

    source: str
    stamp_ns: np.ndarray
    """int64 (N,). `time_reference` says what zero is: "utc" (ns since
    1970-01-01 UTC), "utc_time_of_day" (NMEA without a date: ns since 00:00 UTC
    of the first fix's unknown day) or "relative" (the log's own zero)."""
    time_reference: str
    lat_deg: np.ndarray | None
    """(N,) WGS84, or None for a track in local coordinates."""
    lon_deg: np.ndarray | None
    alt_m: np.ndarray | None
    """(N,) ellipsoidal height, NaN where the log has none."""
    local_m: np.ndarray | None
    """(N, 3) site ENU (x east, y north, z up) in metres, when the log gives x, y, z."""
    sigma_h_m: np.ndarray
    """(N,) 1-sigma of each horizontal axis."""
    sigma_v_m: np.ndarray
    sigma_from_file: np.ndarray
    """(N,) bool: the sigmas came from the log (GST, CSV column), not the fix table."""
    fix_quality: np.ndarray
    """(N,) int, GGA codes (0 no fix: only in tracks made for writing), -1 unknown."""
    hdop: np.ndarray
    satellites: np.ndarray
    """(N,) int, -1 unknown."""
    warnings: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.stamp_ns)

    @property
    def geodetic(self) -> bool:
        return self.lat_deg is not None

    def enu_m(self, origin: Sequence[float] | None = None) -> np.ndarray:
        """(N, 3) positions in the site's ENU frame about `origin` (lat, lon, alt).

        A local track is returned as it is (origin ignored); a geodetic one
        needs the origin, and missing heights give NaN up.
        """
        if self.local_m is not None:
            return self.local_m.copy()
        if origin is None:
            raise ValueError("a geodetic GPS track needs the site origin (lat, lon, alt) to give ENU")
        alt = np.where(np.isfinite(self.alt_m), self.alt_m, origin[2])
        enu = geodetic_to_enu(self.lat_deg, self.lon_deg, alt, origin)
        enu[~np.isfinite(self.alt_m), 2] = np.nan
        return enu


def geodetic_to_enu(lat_deg, lon_deg, alt_m, origin: Sequence[float]) -> np.ndarray:
    """(N, 3) local ENU metres of WGS84 points about origin (lat_deg, lon_deg, ellipsoidal alt_m)."""
    lat0, lon0, alt0 = (float(v) for v in origin)
    e, n, u = pymap3d.geodetic2enu(
        np.asarray(lat_deg, dtype=float), np.asarray(lon_deg, dtype=float), np.asarray(alt_m, dtype=float),
        lat0, lon0, alt0,
    )
    return np.stack([np.atleast_1d(e), np.atleast_1d(n), np.atleast_1d(u)], axis=-1).astype(float)


def enu_to_geodetic(enu_m, origin: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `geodetic_to_enu`: (lat_deg, lon_deg, alt_m) arrays."""
    enu = np.atleast_2d(np.asarray(enu_m, dtype=float))
    lat0, lon0, alt0 = (float(v) for v in origin)
    lat, lon, alt = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], lat0, lon0, alt0)
    return np.atleast_1d(lat).astype(float), np.atleast_1d(lon).astype(float), np.atleast_1d(alt).astype(float)


def make_track(
    stamp_ns,
    *,
    lat_deg=None,
    lon_deg=None,
    alt_m=None,
    local_m=None,
    fix_quality=None,
    sigma_h_m=None,
    sigma_v_m=None,
    hdop=None,
    satellites=None,
    time_reference: str = "utc",
    source: str = "<memory>",
    warnings: Sequence[str] = (),
) -> GpsTrack:
    """A GpsTrack from arrays (scalars broadcast); sigmas default from the fix quality.

    Give either lat_deg and lon_deg (alt_m optional) or local_m (N, 3). Rows
    with fix quality 0 stand for epochs without a fix (the writers emit them as
    the receiver would); their positions may be NaN.
    """
    stamp = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
    n = len(stamp)
    if time_reference not in TIME_REFERENCES:
        raise ValueError(f"time_reference: expected one of {TIME_REFERENCES}, got {time_reference!r}")
    if (lat_deg is None) != (lon_deg is None) or (lat_deg is None) == (local_m is None):
        raise ValueError("give either lat_deg and lon_deg, or local_m")

    def column(value, default, dtype=float):
        out = np.full(n, default, dtype=dtype) if value is None else np.broadcast_to(np.asarray(value, dtype=dtype), (n,)).copy()
        return out

    fix = column(fix_quality, FIX_UNKNOWN, np.int64)
    table_h = np.array([DEFAULT_SIGMA_M.get(int(q), UNKNOWN_FIX_SIGMA_M)[0] for q in fix], dtype=float)
    table_v = np.array([DEFAULT_SIGMA_M.get(int(q), UNKNOWN_FIX_SIGMA_M)[1] for q in fix], dtype=float)
    sig_h, sig_v = column(sigma_h_m, np.nan), column(sigma_v_m, np.nan)
    from_file = np.isfinite(sig_h) & (sig_h > 0)
    sig_h = np.where(from_file, sig_h, table_h)
    sig_v = np.where(np.isfinite(sig_v) & (sig_v > 0), sig_v, table_v)
    if lat_deg is not None:
        lat, lon, alt = column(lat_deg, np.nan), column(lon_deg, np.nan), column(alt_m, np.nan)
        fixed = fix != FIX_NONE
        if not (np.all(np.isfinite(lat[fixed])) and np.all(np.abs(lat[fixed]) <= 90) and np.all(np.abs(lon[fixed]) <= 180)):
            raise ValueError("expected latitudes in [-90, 90] and longitudes in [-180, 180] degrees for every fix")
        local = None
    else:
        local = np.asarray(local_m, dtype=float).reshape(n, 3).copy()
        lat = lon = alt = None
    track = GpsTrack(
        source=str(source), stamp_ns=stamp, time_reference=time_reference, lat_deg=lat, lon_deg=lon, alt_m=alt,
        local_m=local, sigma_h_m=sig_h, sigma_v_m=sig_v, sigma_from_file=from_file, fix_quality=fix,
        hdop=column(hdop, np.nan), satellites=column(satellites, -1, np.int64), warnings=tuple(warnings),
    )
    for value in vars(track).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return track


# ---------------------------------------------------------------- loading


def load_gps(path: str | Path) -> GpsTrack:
    """Read a rover log, NMEA or CSV (told apart by content, not by extension)."""
    path = Path(path)
    text = _read_text(path)
    return parse_nmea(text, path) if _looks_like_nmea(text) else parse_gps_csv(text, path)


def load_nmea(path: str | Path) -> GpsTrack:
    path = Path(path)
    return parse_nmea(_read_text(path), path)


def load_gps_csv(path: str | Path) -> GpsTrack:
    path = Path(path)
    return parse_gps_csv(_read_text(path), path)


def _read_text(path: Path) -> str:
    if not path.exists():
        raise DataFileError(path, "no such file")
    if not path.is_file():
        raise DataFileError(path, "not a file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataFileError(path, f"cannot read: {exc.strerror or exc}") from None
    return data.decode("utf-8-sig", errors="replace")


def _looks_like_nmea(text: str) -> bool:
    return re.search(r"\$[A-Z]{2}(GGA|RMC),", text[:200_000]) is not None


def _count(n: int, noun: str, plural: str | None = None) -> str:
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def _lines(numbers: Sequence[int]) -> str:
    """`line 7` or `lines 7, 9, ...`: where to look in the file."""
    shown = ", ".join(str(n) for n in numbers[:_MAX_LISTED])
    return ("line " if len(numbers) == 1 else "lines ") + shown + (", ..." if len(numbers) > _MAX_LISTED else "")


class _Problems:
    """Skipped lines by reason, reported as one warning per reason with line numbers."""

    def __init__(self):
        self.by_reason: dict[str, list[int]] = {}
        self.detail: dict[str, str] = {}

    def add(self, line: int, reason: str, detail: str | None = None) -> None:
        self.by_reason.setdefault(reason, []).append(line)
        if detail:
            self.detail.setdefault(reason, detail)

    def _what(self, reason: str) -> str:
        return f"{reason} ({self.detail[reason]})" if reason in self.detail else reason

    def first(self) -> str | None:
        if not self.by_reason:
            return None
        reason, lines = min(self.by_reason.items(), key=lambda item: item[1][0])
        return f"line {lines[0]}: {self._what(reason)}"

    def warnings(self) -> list[str]:
        return [
            f"line {lines[0]} skipped: {self._what(reason)}" if len(lines) == 1
            else f"{len(lines)} lines skipped: {self._what(reason)} ({_lines(lines)})"
            for reason, lines in self.by_reason.items()
        ]


# -------------------------------------------------------------- NMEA 0183


def nmea_checksum(body: str) -> str:
    """The two hex digits of a sentence: XOR of every character between `$` and `*`."""
    value = 0
    for char in body.encode("ascii", errors="replace"):
        value ^= char
    return f"{value:02X}"


@dataclass(frozen=True)
class _Fix:
    line: int
    tod_ms: int
    lat: float
    lon: float
    alt: float
    quality: int
    sats: int
    hdop: float


_TIME = re.compile(r"^(\d{2})(\d{2})(\d{2}(?:\.\d+)?)$")


def parse_nmea(text: str, source: str | Path = "<nmea>") -> GpsTrack:
    if not text.strip():
        raise DataFileError(source, "empty file: expected NMEA 0183 sentences ($GPGGA, $GPRMC) or a CSV with a header")
    problems = _Problems()
    no_fix: list[int] = []
    not_measured: list[int] = []
    ggas: list[_Fix] = []
    rmcs: list[tuple[int, int, dt.date | None, _Fix | None]] = []  # line, tod_ms, date, fix
    gsts: dict[int, tuple[float, float, float]] = {}
    for lineno, raw in enumerate(re.split(r"\r\n|\r|\n", text), start=1):
        line = raw.strip()
        if not line:
            continue
        start = line.find("$")
        if start < 0:
            problems.add(lineno, "not an NMEA sentence")
            continue
        body, star, checksum = line[start + 1:].partition("*")
        if not star:
            problems.add(lineno, "truncated sentence (no checksum)")
            continue
        if not re.fullmatch(r"[0-9A-Fa-f]{2}", checksum.strip()[:2]) or len(checksum.strip()) > 2:
            problems.add(lineno, "malformed checksum")
            continue
        if checksum.strip().upper() != nmea_checksum(body):
            problems.add(lineno, "bad checksum", f"computed {nmea_checksum(body)}, written {checksum.strip()}")
            continue
        fields = body.split(",")
        kind = fields[0][2:] if len(fields[0]) == 5 and not fields[0].startswith("P") else ""
        try:
            if kind == "GGA":
                fix = _parse_gga(lineno, fields)
                if fix is None:
                    no_fix.append(lineno)
                elif fix.quality in (7, 8):
                    not_measured.append(lineno)
                else:
                    ggas.append(fix)
            elif kind == "RMC":
                rmcs.append(_parse_rmc(lineno, fields))
            elif kind == "GST":
                tod, sigmas = _parse_gst(fields)
                if sigmas is not None:
                    gsts.setdefault(tod, sigmas)
        except _SentenceError as exc:
            problems.add(lineno, f"malformed {kind} sentence", str(exc))
    warnings = problems.warnings()
    if no_fix:
        warnings.append(f"{_count(len(no_fix), 'GGA sentence')} without a fix skipped ({_lines(no_fix)})")
    if not_measured:
        warnings.append(f"{_count(len(not_measured), 'GGA sentence')} in manual or simulator mode (quality 7, 8) skipped ({_lines(not_measured)})")
    fixes = ggas
    if not ggas:
        fixes = [fix for _, _, _, fix in rmcs if fix is not None]
        if fixes:
            warnings.append("no GGA sentence: positions from RMC (no altitude, fix quality from the RMC mode)")
    if not fixes:
        reason = problems.first() or (f"line {no_fix[0]}: GGA without a fix" if no_fix else "no GGA or RMC sentence")
        raise DataFileError(source, f"no usable GNSS fix (expected NMEA GGA or RMC sentences): {reason}")
    stamps, reference = _stamps(fixes, rmcs, warnings)
    sig = np.array([gsts.get(f.tod_ms, (np.nan, np.nan, np.nan)) for f in fixes], dtype=float)
    sigma_h = np.sqrt((sig[:, 0] ** 2 + sig[:, 1] ** 2) / 2)
    columns = dict(
        lat_deg=[f.lat for f in fixes], lon_deg=[f.lon for f in fixes], alt_m=[f.alt for f in fixes],
        fix_quality=[f.quality for f in fixes], satellites=[f.sats for f in fixes], hdop=[f.hdop for f in fixes],
        sigma_h_m=sigma_h, sigma_v_m=sig[:, 2],
    )
    return _finish(source, stamps, reference, [f.line for f in fixes], columns, warnings)


class _SentenceError(ValueError):
    pass


def _tod_ms(text: str) -> int:
    match = _TIME.match(text)
    if not match:
        raise _SentenceError(f"time {text!r}")
    hours, minutes, seconds = int(match.group(1)), int(match.group(2)), float(match.group(3))
    if hours > 23 or minutes > 59 or seconds >= 61:
        raise _SentenceError(f"time {text!r}")
    return round(((hours * 60 + minutes) * 60 + seconds) * 1000)


def _angle(value: str, hemisphere: str, degree_digits: int, limit: float) -> float:
    match = re.fullmatch(r"(\d{%d})(\d{2}(?:\.\d+)?)" % degree_digits, value)
    if not match or hemisphere not in ("N", "S", "E", "W"):
        raise _SentenceError(f"coordinate {value},{hemisphere}")
    degrees, minutes = int(match.group(1)), float(match.group(2))
    if minutes >= 60:
        raise _SentenceError(f"coordinate minutes {minutes}")
    angle = degrees + minutes / 60
    if angle > limit:
        raise _SentenceError(f"coordinate {angle} degrees")
    return -angle if hemisphere in ("S", "W") else angle


def _number(text: str, what: str, default: float = np.nan) -> float:
    if text == "":
        return default
    try:
        value = float(text)
    except ValueError:
        raise _SentenceError(f"{what} {text!r}") from None
    if not np.isfinite(value):
        raise _SentenceError(f"{what} {text!r}")
    return value


def _parse_gga(lineno: int, f: list[str]) -> _Fix | None:
    if len(f) < 12:
        raise _SentenceError(f"{len(f)} fields, expected at least 12")
    quality = int(_number(f[6], "fix quality", 0)) if f[6] != "" else 0
    if not 0 <= quality <= 9:
        raise _SentenceError(f"fix quality {f[6]!r}")
    if quality == 0 or f[2] == "" or f[4] == "":
        return None
    alt = _number(f[9], "altitude")
    separation = _number(f[11], "geoid separation", 0.0)
    return _Fix(
        line=lineno, tod_ms=_tod_ms(f[1]), lat=_angle(f[2], f[3], 2, 90), lon=_angle(f[4], f[5], 3, 180),
        alt=alt + separation, quality=quality, sats=int(_number(f[7], "satellites", -1)), hdop=_number(f[8], "hdop"),
    )


_RMC_MODE_QUALITY = {"A": FIX_SINGLE, "D": FIX_DGPS, "R": FIX_RTK_FIXED, "F": FIX_RTK_FLOAT, "E": 6, "P": 3}


def _parse_rmc(lineno: int, f: list[str]) -> tuple[int, int, dt.date | None, _Fix | None]:
    if len(f) < 10:
        raise _SentenceError(f"{len(f)} fields, expected at least 10")
    tod = _tod_ms(f[1])
    date = None
    if f[9]:
        match = re.fullmatch(r"(\d{2})(\d{2})(\d{2})", f[9])
        if not match:
            raise _SentenceError(f"date {f[9]!r}")
        day, month, year = (int(x) for x in match.groups())
        try:
            date = dt.date(2000 + year if year < 80 else 1900 + year, month, day)
        except ValueError:
            raise _SentenceError(f"date {f[9]!r}") from None
    fix = None
    mode = f[12][:1] if len(f) > 12 else ""
    if f[2] == "A" and f[3] and f[5] and mode != "N":
        fix = _Fix(lineno, tod, _angle(f[3], f[4], 2, 90), _angle(f[5], f[6], 3, 180), np.nan,
                   _RMC_MODE_QUALITY.get(mode, FIX_SINGLE), -1, np.nan)
    return lineno, tod, date, fix


def _parse_gst(f: list[str]) -> tuple[int, tuple[float, float, float] | None]:
    if len(f) < 9:
        raise _SentenceError(f"{len(f)} fields, expected 9")
    sigmas = tuple(_number(v, "sigma") for v in f[6:9])
    return _tod_ms(f[1]), (sigmas if all(np.isfinite(s) and s > 0 for s in sigmas) else None)


def _stamps(fixes: list[_Fix], rmcs, warnings: list[str]) -> tuple[np.ndarray, str]:
    """Absolute UTC from each fix's time of day and the date of its RMC."""
    dated = [(line, tod, date) for line, tod, date, _ in rmcs if date is not None]
    if not dated:
        warnings.append("no RMC date in the log: times are UTC time of day (the date is unknown)")
        stamps, day = [], 0
        for i, f in enumerate(fixes):
            if i and f.tod_ms < fixes[i - 1].tod_ms - 12 * 3_600_000:
                day += 1  # midnight passed, in file order
            stamps.append(day * _NS_PER_DAY + f.tod_ms * 1_000_000)
        return np.array(stamps, dtype=np.int64), "utc_time_of_day"
    by_time = {}
    for _, tod, date in dated:
        by_time.setdefault(tod, date)
    lines = np.array([line for line, _, _ in dated])
    stamps = []
    for f in fixes:
        date = by_time.get(f.tod_ms)
        if date is None:
            # Nearest RMC in the file, then correct the day if midnight lies between the two.
            k = int(np.clip(np.searchsorted(lines, f.line), 0, len(lines) - 1))
            if k > 0 and abs(lines[k - 1] - f.line) <= abs(lines[k] - f.line):
                k -= 1
            _, rmc_tod, date = dated[k]
            delta = f.tod_ms - rmc_tod
            date = date + dt.timedelta(days=-1 if delta > 12 * 3_600_000 else 1 if delta < -12 * 3_600_000 else 0)
        midnight = dt.datetime(date.year, date.month, date.day, tzinfo=dt.timezone.utc)
        stamps.append(_epoch_ns(midnight) + f.tod_ms * 1_000_000)
    return np.array(stamps, dtype=np.int64), "utc"


def _epoch_ns(moment: dt.datetime) -> int:
    delta = moment - dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)
    return (delta.days * 86_400 + delta.seconds) * _NS_PER_S + delta.microseconds * 1000


def _finish(source, stamps: np.ndarray, reference: str, lines: list[int], columns: dict, warnings: list[str]) -> GpsTrack:
    """Sort by time, drop repeated epochs, and build the track."""
    order = np.argsort(stamps, kind="stable")
    if np.any(np.diff(stamps) < 0):
        running_max = np.maximum.accumulate(stamps)
        late = [lines[i] for i in range(1, len(stamps)) if stamps[i] < running_max[i - 1]]
        warnings.append(f"{_count(len(late), 'fix', 'fixes')} out of time order ({_lines(late)}): sorted by time")
    stamps = stamps[order]
    cols = {k: np.asarray(v)[order] for k, v in columns.items()}
    lines = [lines[i] for i in order]
    keep = np.ones(len(stamps), dtype=bool)
    duplicates, conflicts = [], []
    positions = cols.get("local_m", None)
    if positions is None:
        positions = np.stack([cols["lat_deg"], cols["lon_deg"], cols.get("alt_m", np.full(len(stamps), np.nan))], axis=1)
    for i in range(1, len(stamps)):
        if stamps[i] == stamps[i - 1]:
            j = i - 1
            while not keep[j]:
                j -= 1
            keep[i] = False
            same = np.allclose(positions[i], positions[j], rtol=0, atol=1e-9, equal_nan=True)
            (duplicates if same else conflicts).append(lines[i])
    if duplicates:
        warnings.append(f"{_count(len(duplicates), 'duplicated fix', 'duplicated fixes')} removed ({_lines(duplicates)})")
    if conflicts:
        warnings.append(f"{_count(len(conflicts), 'fix', 'fixes')} repeating an earlier time with another position: kept the first ({_lines(conflicts)})")
    cols = {k: v[keep] for k, v in cols.items()}
    try:
        return make_track(stamps[keep], time_reference=reference, source=str(source), warnings=warnings, **cols)
    except ValueError as exc:
        raise DataFileError(source, str(exc)) from None


# -------------------------------------------------------------------- CSV

_ALIASES = {
    "time": {"time", "t", "timestamp", "stamp", "datetime", "date_time", "utc", "time_utc", "utc_time", "gps_time", "gpst"},
    "lat": {"lat", "latitude"},
    "lon": {"lon", "lng", "long", "longitude"},
    "alt": {"alt", "altitude", "height", "h", "ele", "elevation", "ellipsoidal_height", "hae"},
    "x": {"x", "east", "e", "easting"},
    "y": {"y", "north", "n", "northing"},
    "z": {"z", "up", "u"},
    "std_h": {"std_h", "sigma_h", "hacc", "h_acc", "acc_h", "horizontal_accuracy", "std_horizontal", "sigma_horizontal", "eph", "hrms"},
    "std_v": {"std_v", "sigma_v", "vacc", "v_acc", "acc_v", "vertical_accuracy", "std_vertical", "sigma_vertical", "epv", "vrms",
              "std_z", "sigma_z", "std_u", "std_up", "sdu", "std_alt", "sigma_alt", "std_height"},
    "std_e": {"std_x", "sigma_x", "std_e", "std_east", "sde", "std_lon", "sigma_lon"},
    "std_n": {"std_y", "sigma_y", "std_n", "std_north", "sdn", "std_lat", "sigma_lat"},
    "std": {"std", "sigma", "accuracy", "acc", "stdev", "std_dev"},
    "fix": {"fix", "fix_quality", "quality", "fix_type", "q", "gga_quality"},
    "hdop": {"hdop"},
    "sats": {"sats", "satellites", "num_sats", "nsat", "numsv", "num_sv", "sv"},
}
_TIME_UNITS = {"": 1.0, "s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def _normalise(name: str) -> tuple[str, str]:
    """(column name without units, time unit suffix if any)."""
    text = name.strip().strip('"').strip("'").lower()
    unit = ""
    match = re.search(r"[\(\[]\s*([a-z]+)\s*[\)\]]$", text)
    if match:
        unit, text = match.group(1), text[: match.start()]
    text = re.sub(r"[\s\-./]+", "_", text.strip()).strip("_")
    for suffix in ("_deg", "_m", "_s", "_ms", "_us", "_ns", "_sec"):
        if text.endswith(suffix) and len(text) > len(suffix):
            unit, text = suffix[1:], text[: -len(suffix)]
            break
    return text, unit


def parse_gps_csv(text: str, source: str | Path = "<csv>") -> GpsTrack:
    lines = [(i, line) for i, line in enumerate(re.split(r"\r\n|\r|\n", text), start=1) if line.strip() and not line.lstrip().startswith(("#", "%"))]
    if not lines:
        raise DataFileError(source, "empty file: expected a CSV with a header (time, lat, lon, alt) or NMEA sentences")
    header_line, header = lines[0]
    delimiter = ";" if header.count(";") > header.count(",") else "\t" if header.count("\t") > header.count(",") else ","
    names = _cells(header, delimiter)
    roles: dict[str, int] = {}
    time_scale = 1.0
    for column, name in enumerate(names):
        base, unit = _normalise(name)
        for role, aliases in _ALIASES.items():
            if base in aliases and role not in roles:
                roles[role] = column
                if role == "time":
                    time_scale = _TIME_UNITS.get(unit, 1.0)
    geodetic = "lat" in roles and "lon" in roles
    local = "x" in roles and "y" in roles
    if "time" not in roles or not (geodetic or local):
        raise DataFileError(
            source,
            f"line {header_line}: expected a header with a time column and lat, lon (or x, y, z) columns, got {_snippet(header)}",
        )
    problems = _Problems()
    wanted = ["lat", "lon", "alt"] if geodetic else ["x", "y", "z"]
    rows: list[dict] = []
    stamp_kind: str | None = None
    naive_iso = False
    dropouts: list[int] = []
    for lineno, line in lines[1:]:
        cells = _cells(line, delimiter)
        if len(cells) <= max(roles[r] for r in ("time", *[w for w in wanted if w in roles])):
            problems.add(lineno, "too few columns")
            continue
        cell = lambda role: cells[roles[role]].strip() if role in roles and roles[role] < len(cells) else ""  # noqa: E731
        try:
            kind, stamp, naive = _csv_time(cell("time"), time_scale)
        except (ValueError, OverflowError):
            problems.add(lineno, "unreadable time", cell("time")[:40])
            continue
        if stamp_kind is None:
            stamp_kind = kind
        elif kind != stamp_kind:
            problems.add(lineno, "time in another format than the first row")
            continue
        naive_iso |= naive
        position_cells = [cell(w) for w in wanted]
        if position_cells[0] == "" or position_cells[1] == "":
            dropouts.append(lineno)
            continue
        try:
            values = {w: _csv_float(c) for w, c in zip(wanted, position_cells)}
            extras = {r: _csv_float(cell(r)) for r in ("std_h", "std_v", "std_e", "std_n", "std", "fix", "hdop", "sats")}
        except ValueError:
            problems.add(lineno, "non-numeric value")
            continue
        if not (np.isfinite(values[wanted[0]]) and np.isfinite(values[wanted[1]])):
            problems.add(lineno, "non-finite position")
            continue
        if geodetic and not (abs(values["lat"]) <= 90 and abs(values["lon"]) <= 180):
            problems.add(lineno, "latitude or longitude out of range")
            continue
        if np.isfinite(extras["fix"]) and int(extras["fix"]) in (0, 7, 8):
            dropouts.append(lineno)
            continue
        rows.append({"line": lineno, "stamp": stamp, **values, **extras})
    warnings = problems.warnings()
    if dropouts:
        warnings.append(f"{_count(len(dropouts), 'row')} without a fix (dropouts) skipped ({_lines(dropouts)})")
    if not rows:
        reason = problems.first() or ("every row is a dropout" if dropouts else "no data row after the header")
        raise DataFileError(source, f"no usable GNSS fix: {reason}")
    if naive_iso:
        warnings.append("ISO-8601 times without a time zone: taken as UTC")
    stamps = np.array([r["stamp"] for r in rows], dtype=np.int64)
    reference = "utc" if stamp_kind == "iso" or np.median(stamps) > 1e8 * _NS_PER_S else "relative"
    col = lambda key: np.array([r[key] for r in rows], dtype=float)  # noqa: E731
    sigma_h, sigma_v = _csv_sigmas(col, roles)
    fix = col("fix")
    if not np.any(np.isfinite(sigma_h)) and "fix" not in roles:
        h, v = UNKNOWN_FIX_SIGMA_M
        warnings.append(f"no accuracy or fix-quality column: assumed single-point GNSS ({h} m horizontal, {v} m vertical, 1-sigma)")
    columns = dict(
        fix_quality=np.where(np.isfinite(fix), fix, FIX_UNKNOWN).astype(np.int64), hdop=col("hdop"),
        satellites=np.where(np.isfinite(col("sats")), col("sats"), -1).astype(np.int64), sigma_h_m=sigma_h, sigma_v_m=sigma_v,
    )
    if geodetic:
        columns.update(lat_deg=col("lat"), lon_deg=col("lon"), alt_m=col("alt"))
    else:
        z = col("z")
        columns["local_m"] = np.stack([col("x"), col("y"), np.where(np.isfinite(z), z, np.nan)], axis=1)
    return _finish(source, stamps, reference, [r["line"] for r in rows], columns, warnings)


def _snippet(text: str) -> str:
    return repr(text if len(text) <= 80 else text[:77] + "...")


def _cells(line: str, delimiter: str) -> list[str]:
    try:
        return next(csv.reader([line], delimiter=delimiter), [])
    except csv.Error:  # a field over the csv module's size limit, or similar damage
        return []


def _csv_float(text: str) -> float:
    return float(text) if text != "" else np.nan


def _csv_time(text: str, scale: float) -> tuple[str, int, bool]:
    """("seconds" | "iso", stamp_ns, naive ISO?)."""
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is not None:
        if not np.isfinite(value) or abs(value * scale) > 1e11:
            raise ValueError(text)
        return "seconds", round(value * scale * _NS_PER_S), False
    moment = dt.datetime.fromisoformat(text.replace(" ", "T", 1) if "T" not in text else text)
    naive = moment.tzinfo is None
    if naive:
        moment = moment.replace(tzinfo=dt.timezone.utc)
    return "iso", _epoch_ns(moment.astimezone(dt.timezone.utc)), naive


def _csv_sigmas(col, roles) -> tuple[np.ndarray, np.ndarray]:
    sigma_h = col("std_h")
    sigma_e, sigma_n = col("std_e"), col("std_n")
    per_axis = np.sqrt((sigma_e**2 + sigma_n**2) / 2)
    sigma_h = np.where(np.isfinite(sigma_h), sigma_h, per_axis)
    single = col("std")
    sigma_h = np.where(np.isfinite(sigma_h), sigma_h, single)
    sigma_v = col("std_v")
    sigma_v = np.where(np.isfinite(sigma_v), sigma_v, 2 * single)
    return sigma_h, sigma_v
