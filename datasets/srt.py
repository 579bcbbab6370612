"""DJI `.SRT` telemetry: the subtitle file a DJI drone writes beside each video.

Every block is a subtitle: its number, a `HH:MM:SS,mmm --> HH:MM:SS,mmm`
timecode (video time), then a body whose wording depends on the drone and its
firmware. The variants read here, all from real files:

- Mavic Pro / old firmware: `HOME(lon,lat) 2017.08.05 14:11:51`,
  `GPS(lon,lat,satellites) BAROMETER:1.9` (or `Hb:1.9 Hs:1.9`),
  `ISO:100 Shutter:60 EV: Fnum:2.2` (or `TV:60 ... IR:F2.8`).
- Phantom 4 Pro / P4 RTK / Mavic Mini: `F/3.2, SS 160, ISO 100, EV 0,
  GPS (lon, lat, satellites), D 49.21m, H 45.60m, H.S ..., V.S ...`, the RTK
  adding `HOME (lon, lat, alt)`, `F.PRY (p, r, y)` and `G.PRY (p, r, y)`.
- Matrice 300: `2022.06.21 16:06:17` then `GPS(lat,lon,altM) BAROMETER:0.3M`,
  LATITUDE FIRST (the third value carries an `M`, where the other `GPS(...)`
  variants put the satellite count).
- Mavic 2 / Air / Air 2 / Air 2S / Mavic 3: HTML font tags around
  `FrameCnt : 1, DiffTime : 40ms` (or `SrtCnt`), a date-time line
  `2020-08-12 08:55:21,745,078` (ms, us) or `2021-12-25 12:27:52.373`, and
  bracketed fields `[iso : 100] [shutter : 1/4000.0] [fnum : 280] [ev : 0]
  [ct : 5574] [focal_len : 280] [latitude : -34.86] [longtitude : -57.82]`
  (DJI's own misspelling, or `[longitude: ]`), `[altitude: 74.7]`, or
  `[rel_alt: -2.400 abs_alt: 0.401]`.
- An early Mavic 2 firmware without timecode lines: entry times then come from
  the date-time lines, relative to the first entry (a warning says so).
- RTK drones (Phantom 4 RTK, Matrice 30/300/350 RTK, Mavic 3E/3M with their RTK
  module): the per-record RTK state under the names DJI documents for its
  photos' XMP (the Mavic 3E/3M and Matrice 4 manuals' `RtkFlag`: 0 no position,
  16 single point, 32-49 float, 50 fixed; `RtkStdLon`, `RtkStdLat`, `RtkStdHgt`,
  the solution's 1-sigma in metres), read where they appear among the bracketed
  fields (`[RtkFlag: 50] [RtkStdLon: 0.021] [RtkStdLat: 0.019] [RtkStdHgt: 0.034]`,
  any case, `rtk_flag` and `rtk_std_lon` too). None of the real samples here
  carries them: the real p4_rtk.SRT has the Phantom 4 layout above and no fix
  flag, so it reads as a consumer drone's. In a record with an RTK flag the
  altitude (`abs_alt`, `altitude`) is the RTK solution's height above the
  ellipsoid, not a barometric one (`TelemetryEntry.height_is_rtk`).

Units after parsing: seconds, metres, degrees. Integer-coded values of the
bracketed style are rescaled: `[fnum : 280]` is f/2.8, `[focal_len : 280]` is
28.0 mm (35 mm equivalent, as DJI reports it); written with a decimal point
(`[fnum: 3.2]`, `[focal_len: 24.00]`) they are taken as they stand.

Trouble is data, not output: `Telemetry.warnings` names the line of every
skipped block; a file cut off mid-entry gives the entries before the cut and a
warning; a file with no usable entry raises `DataFileError`.
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from skygraph.datasets.errors import DataFileError

_MAX_LISTED = 5  # line numbers quoted per aggregated warning
_MAX_BLOCK_WARNINGS = 20  # individual skipped-block warnings before a summary


@dataclass(frozen=True)
class CameraSettings:
    """Exposure settings the drone recorded for the frame(s) of one entry."""

    iso: float | None = None
    shutter_s: float | None = None
    """Exposure time in seconds (`1/500.0` -> 0.002; the legacy `Shutter:60`,
    `TV:60` and `SS 160` give the denominator)."""
    f_number: float | None = None
    ev: float | None = None
    """Exposure compensation in stops."""
    color_temp_k: float | None = None
    """White balance (`ct`), kelvin."""
    focal_len_mm: float | None = None
    """Focal length, 35 mm equivalent, as the drone reports it."""

    def complete(self) -> bool:
        return None not in (self.iso, self.shutter_s, self.f_number, self.ev, self.color_temp_k, self.focal_len_mm)


# Typical daylight settings of a small DJI camera, for simulated flights.
DAYLIGHT_CAMERA = CameraSettings(iso=100, shutter_s=1 / 500, f_number=2.8, ev=0.0, color_temp_k=5500, focal_len_mm=24.0)


@dataclass(frozen=True)
class TelemetryEntry:
    """One subtitle block: what the drone knew while it was on screen."""

    index: int
    """The subtitle number as written in the file."""
    line: int
    """1-based line of the block's first line in the file."""
    start_ns: int
    """When the subtitle appears, nanoseconds of video time (from the timecode)."""
    end_ns: int
    datetime: dt.datetime | None = None
    """The drone's clock (naive: DJI writes local time without a zone)."""
    lat_deg: float | None = None
    lon_deg: float | None = None
    rel_alt_m: float | None = None
    """Height above the take-off point (`H`, `BAROMETER`, `Hb`, `rel_alt`)."""
    abs_alt_m: float | None = None
    """Altitude above sea level as the drone estimates it (`abs_alt`,
    `altitude`, the Matrice 300's `GPS(..,..,altM)`); barometric, metre-level."""
    camera: CameraSettings = field(default_factory=CameraSettings)
    satellites: int | None = None
    home_lat_deg: float | None = None
    home_lon_deg: float | None = None
    frame_pry_deg: tuple[float, float, float] | None = None
    """Aircraft pitch, roll, yaw in degrees (`F.PRY`)."""
    gimbal_pry_deg: tuple[float, float, float] | None = None
    """Gimbal pitch, roll, yaw in degrees (`G.PRY`)."""
    frame_count: int | None = None
    """The camera's own frame counter (`FrameCnt`, `SrtCnt`)."""
    rtk_flag: int | None = None
    """DJI's RTK state code (`RtkFlag`): 0 no position, 16 single point, 32-49 float,
    50 fixed; None when the record carries none (a drone without RTK)."""
    rtk_std_m: tuple[float, float, float] | None = None
    """The RTK solution's 1-sigma (east, north, up), metres (`RtkStdLon`, `RtkStdLat`,
    `RtkStdHgt`); None when not given."""
    position_decimals: int | None = None
    """Decimal places written in the bracketed latitude and longitude (the fewer of the
    two; None for the other styles): 6 decimals of a degree are 0.11 m of latitude,
    coarser than an RTK fix."""

    @property
    def fix_quality(self) -> str | None:
        """fixed, float, single or none from `rtk_flag` (see FIX_QUALITIES); None without one."""
        return None if self.rtk_flag is None else fix_quality_of(self.rtk_flag)

    @property
    def height_is_rtk(self) -> bool:
        """The altitude is the RTK solution's (ellipsoidal, centimetres when fixed), not the barometer's."""
        return self.fix_quality in ("fixed", "float")


FIX_QUALITIES = ("fixed", "float", "single", "none")
RTK_FLAG_FIXED = 50
RTK_FLAG_FLOAT = 34
RTK_FLAG_SINGLE = 16
RTK_FLAG_NONE = 0


def fix_quality_of(rtk_flag: int) -> str:
    """DJI's RtkFlag as a fix quality: 50 fixed, 32-49 float, 0 none; 16 (single point)
    and any code DJI does not document, single (a consumer fix, metres)."""
    if rtk_flag == RTK_FLAG_FIXED:
        return "fixed"
    if 32 <= rtk_flag <= 49:
        return "float"
    if rtk_flag == RTK_FLAG_NONE:
        return "none"
    return "single"


@dataclass(frozen=True)
class Telemetry:
    source: str
    """The file it was read from."""
    entries: tuple[TelemetryEntry, ...]
    """In time order; never empty."""
    warnings: tuple[str, ...] = ()
    """Recoverable trouble, one readable line each, for the caller to print."""

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def start_ns(self) -> np.ndarray:
        return np.array([e.start_ns for e in self.entries], dtype=np.int64)

    @property
    def end_ns(self) -> np.ndarray:
        return np.array([e.end_ns for e in self.entries], dtype=np.int64)

    def column(self, name: str) -> np.ndarray:
        """A float field of every entry (`lat_deg`, `rel_alt_m`, ...), NaN where absent."""
        return np.array([_nan_if_none(getattr(e, name)) for e in self.entries], dtype=float)


def _nan_if_none(value) -> float:
    return np.nan if value is None else float(value)


# ---------------------------------------------------------------- reading


def load_srt(path: str | Path) -> Telemetry:
    """Read a DJI SRT file; raise DataFileError when it holds no usable entry."""
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, "no such file")
    if not path.is_file():
        raise DataFileError(path, "not a file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataFileError(path, f"cannot read: {exc.strerror or exc}") from None
    return parse_srt(data, source=path)


def _decode_lines(data: bytes) -> tuple[list[str], dict[int, int]]:
    """The lines of an SRT file's bytes, and {1-based line: file offset of its first byte
    that is not UTF-8}. UTF-8 (a BOM allowed), or UTF-16 when the file starts with its
    BOM (a subtitle editor's save). Not Latin-1 or another 8-bit code page: DJI writes
    ASCII (numbers and field names), so a byte that is not UTF-8 is damage (a bad card
    sector, a binary file), and decoding it as Latin-1 would hide that behind
    plausible text. Such a line is decoded with U+FFFD in place of the damage."""
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return re.split(r"\r\n|\r|\n", data.decode("utf-16", errors="replace")), {}
    if data.startswith(b"\xef\xbb\xbf"):
        data, base = data[3:], 3
    else:
        base = 0
    lines, damaged = [], {}
    offset = 0
    for number, match in enumerate(re.finditer(rb"([^\r\n]*)(\r\n|\r|\n|$)", data), start=1):
        raw = match.group(1)
        try:
            lines.append(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            damaged[number] = base + offset + exc.start
            lines.append(raw.decode("utf-8", errors="replace"))
        offset = match.end()
        if not match.group(2):
            break  # the end of the data
    return lines, damaged


def parse_srt(data: bytes | str, source: str | Path = "<srt>") -> Telemetry:
    """A DJI SRT's entries from its bytes (see `_decode_lines`) or text. A block holding
    bytes that are not UTF-8 is skipped with a warning naming the byte; DataFileError
    when no block is usable."""
    if isinstance(data, bytes):
        lines, damaged = _decode_lines(data)
    else:
        lines, damaged = re.split(r"\r\n|\r|\n", data.lstrip("\ufeff")), {}
    text = "\n".join(lines)
    if not text.strip():
        raise DataFileError(source, "empty file: expected DJI SRT subtitle blocks (number, timecode, telemetry)")
    blocks = _split_blocks(lines)
    entries: list[_Parsed] = []
    problems: list[str] = []
    truncation: str | None = None
    for number, (first_line, block) in enumerate(blocks):
        is_last = number == len(blocks) - 1
        bad = [damaged[n] for n in range(first_line, first_line + len(block)) if n in damaged]
        if bad:
            problems.append(f"line {first_line}: not UTF-8 text at byte {bad[0]}")
            continue
        try:
            parsed = _parse_block(first_line, block)
        except _BlockError as exc:
            problems.append(f"line {first_line}: {exc}")
            if is_last and exc.cut_off:
                truncation = f"file ends inside the block at line {first_line} ({exc})"
            continue
        previous = len(blocks[number - 1][1]) if number else 0
        if is_last and entries and len(block) < previous and not text.endswith(("\n\n", "\r\n\r\n")):
            problems.append(f"line {first_line}: block has {len(block)} lines where the one before has {previous}")
            truncation = f"file ends inside the block at line {first_line} ({len(block)} lines where the one before has {previous})"
            continue
        entries.append(parsed)
    if not entries and damaged:
        raise DataFileError(source, f"not UTF-8 text at byte {min(damaged.values())}: expected a DJI SRT "
                                    f"(subtitle blocks of ASCII text)")
    if not entries:
        reason = problems[0] if problems else "no subtitle block found"
        raise DataFileError(source, f"no usable DJI telemetry entry (expected number, timecode, telemetry): {reason}")
    skipped = problems[:-1] if truncation else problems
    warnings = [f"{p}: block skipped" for p in skipped[:_MAX_BLOCK_WARNINGS]]
    if len(skipped) > _MAX_BLOCK_WARNINGS:
        warnings.append(f"... and {len(skipped) - _MAX_BLOCK_WARNINGS} more malformed blocks skipped")
    if truncation:
        warnings.append(f"{truncation}: truncated file, kept the {len(entries)} entries before it")
    unreadable = {p.line for p in entries if p.fields.get("position_unreadable")}
    final = _assign_times(entries, warnings)
    final = _check_positions(final, warnings, unreadable)
    final = _check_altitudes(final, warnings)
    order = sorted(range(len(final)), key=lambda i: final[i].start_ns)
    if order != list(range(len(final))):
        latest = np.maximum.accumulate([e.start_ns for e in final])
        back = [e.line for i, e in enumerate(final) if i and e.start_ns < latest[i - 1]]
        warnings.append(f"{_count(len(back), 'entry', 'entries')} out of time order ({_lines(back)}): sorted by timecode")
        final = [final[i] for i in order]
    final = _drop_repeated_times(final, warnings)
    return Telemetry(str(source), tuple(final), tuple(warnings))


def _drop_repeated_times(entries: list, warnings: list[str]) -> list:
    """Entries (sorted by time) without blocks repeated whole (same number, timecode and
    position): a block pasted twice would count as two fixes of one instant. Real files
    with a one-second clock repeat a time with another position and number: kept."""
    kept, repeated = [], []
    for entry in entries:
        if kept and _same_block(entry, kept[-1]):
            repeated.append(entry.line)
        else:
            kept.append(entry)
    if repeated:
        warnings.append(f"{_count(len(repeated), 'entry', 'entries')} repeating an earlier block "
                        f"({_lines(repeated)}): duplicates removed, kept the first")
    return kept


def _same_block(a, b) -> bool:
    return (a.index, a.start_ns, repr(a.lat_deg), repr(a.lon_deg)) == (b.index, b.start_ns, repr(b.lat_deg),
                                                                        repr(b.lon_deg))


def _count(n: int, noun: str, plural: str | None = None) -> str:
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def _lines(numbers: Sequence[int]) -> str:
    """`line 7` or `lines 7, 9, ...`: where to look in the file."""
    shown = ", ".join(str(n) for n in numbers[:_MAX_LISTED])
    return ("line " if len(numbers) == 1 else "lines ") + shown + (", ..." if len(numbers) > _MAX_LISTED else "")


def _split_blocks(lines: list[str]) -> list[tuple[int, list[str]]]:
    """Groups of non-blank lines, each with its 1-based first line number.

    A group is also split where a subtitle number is followed by a timecode,
    so that a file missing a blank line between blocks still reads.
    """
    blocks: list[tuple[int, list[str]]] = []
    current: list[str] = []
    start = 0
    stripped = [line.strip().strip("\ufeff") for line in lines]
    for i, line in enumerate(stripped):
        if not line:
            if current:
                blocks.append((start + 1, current))
                current = []
            continue
        boundary = current and _INDEX.match(line) and i + 1 < len(stripped) and "-->" in stripped[i + 1]
        if boundary:
            blocks.append((start + 1, current))
            current = []
        if not current:
            start = i
        current.append(line)
    if current:
        blocks.append((start + 1, current))
    return blocks


class _BlockError(Exception):
    def __init__(self, message: str, cut_off: bool = False):
        super().__init__(message)
        self.cut_off = cut_off


@dataclass(frozen=True)
class _Parsed:
    """A block's fields before its times are settled (some files have no timecodes)."""

    index: int
    line: int
    start_ns: int | None
    end_ns: int | None
    fields: dict


_INDEX = re.compile(r"^\d{1,9}$")
_TIMECODE = re.compile(
    r"^(\d{1,3}):(\d{2}):(\d{2})[,.](\d{1,3})\s*-->\s*(\d{1,3}):(\d{2}):(\d{2})[,.](\d{1,3})"
)
_DATETIME = re.compile(
    r"(\d{4})[-./](\d{1,2})[-./](\d{1,2})[ T]+(\d{1,2}):(\d{2}):(\d{2})(?:[,.](\d{1,3})(?:,(\d{1,3}))?)?"
)
_TAG = re.compile(r"<[^<>]*>")
_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)"


def _parse_block(first_line: int, block: list[str]) -> _Parsed:
    if not _INDEX.match(block[0]):
        raise _BlockError(f"expected a subtitle number, got {_snippet(block[0])}")
    index = int(block[0])
    if len(block) == 1:
        raise _BlockError(f"subtitle {index} has no timecode or telemetry", cut_off=True)
    start_ns = end_ns = None
    body_lines = block[1:]
    if "-->" in block[1]:
        match = _TIMECODE.match(block[1])
        if not match:
            raise _BlockError(f"subtitle {index}: malformed timecode {_snippet(block[1])}")
        g = [int(x) for x in match.groups()]
        start_ns = _timecode_ns(g[0:4], match.group(4))
        end_ns = _timecode_ns(g[4:8], match.group(8))
        if end_ns < start_ns:
            raise _BlockError(f"subtitle {index}: timecode ends before it starts ({block[1]})")
        body_lines = block[2:]
    if not body_lines:
        raise _BlockError(f"subtitle {index} has a timecode but no telemetry", cut_off=True)
    body = " ".join(body_lines)
    if body.count("[") != body.count("]") or body.count("(") != body.count(")") or (
        "<font" in body and "</font>" not in body
    ):
        raise _BlockError(f"subtitle {index} is cut off mid-field ({_snippet(body[-40:])})", cut_off=True)
    fields = _parse_body(_TAG.sub(" ", body))
    if start_ns is None and fields.get("datetime") is None:
        raise _BlockError(f"subtitle {index} has neither a timecode nor a date-time line")
    if not fields:
        raise _BlockError(f"subtitle {index}: no telemetry field recognised in {_snippet(body)}")
    return _Parsed(index, first_line, start_ns, end_ns, fields)


def _timecode_ns(hms_ms: Sequence[int], ms_text: str) -> int:
    hours, minutes, seconds, _ = hms_ms
    fraction_ns = int(ms_text.ljust(3, "0")) * 1_000_000
    return ((hours * 60 + minutes) * 60 + seconds) * 1_000_000_000 + fraction_ns


def _snippet(text: str) -> str:
    return repr(text if len(text) <= 60 else text[:57] + "...")


def _parse_body(body: str) -> dict:
    """Every field the known variants use, in SI units, keyed by TelemetryEntry names."""
    out: dict = {}
    match = _DATETIME.search(body)
    if match and (stamp := _datetime(match)) is not None:
        out["datetime"] = stamp
    brackets = {}
    for content in re.findall(r"\[([^\[\]]*)\]", body):
        for key, value in re.findall(r"([A-Za-z_]+)\s*:\s*([^\s\[\],]+)", content):
            brackets[key.lower()] = value
    _bracket_fields(brackets, out)
    _legacy_fields(body, out)
    return out


def _datetime(match: re.Match) -> dt.datetime | None:
    year, month, day, hour, minute, second = (int(x) for x in match.groups()[:6])
    ms, us = match.group(7), match.group(8)
    micro = (int(ms.ljust(3, "0")) * 1000 if ms else 0) + (int(us.ljust(3, "0")) if us else 0)
    try:
        return dt.datetime(year, month, day, hour, minute, second, micro)
    except ValueError:
        return None


def _float(text: str | None) -> float | None:
    if text is None:
        return None
    match = re.fullmatch(rf"({_NUMBER})(?:/({_NUMBER}))?[A-Za-z°]*", text.strip())
    if not match:
        return None
    value = float(match.group(1))
    if match.group(2) is not None:
        denominator = float(match.group(2))
        if denominator == 0:
            return None
        value /= denominator
    return value if np.isfinite(value) else None


def _bracket_fields(b: dict, out: dict) -> None:
    for key, name in (("latitude", "lat_deg"), ("longitude", "lon_deg"), ("longtitude", "lon_deg"),
                      ("rel_alt", "rel_alt_m"), ("abs_alt", "abs_alt_m"), ("altitude", "abs_alt_m")):
        if key in b and _float(b[key]) is not None:
            out[name] = _float(b[key])
    if "latitude" in b and "lat_deg" not in out:
        out["position_unreadable"] = True
    if "lat_deg" in out and "lon_deg" in out:
        texts = [b["latitude"], b.get("longitude", b.get("longtitude", ""))]
        out["position_decimals"] = min(len(t.partition(".")[2]) if "." in t else 0 for t in texts)
    flag = b.get("rtkflag", b.get("rtk_flag"))
    if flag is not None and re.fullmatch(r"\d{1,3}", flag):
        out["rtk_flag"] = int(flag)
    stds = [_float(b.get(f"rtkstd{axis}", b.get(f"rtk_std_{axis}"))) for axis in ("lon", "lat", "hgt")]
    if None not in stds and all(v > 0 for v in stds):
        out["rtk_std_m"] = tuple(stds)
    camera = {}
    if (iso := _float(b.get("iso"))) is not None:
        camera["iso"] = iso
    if "shutter" in b and (shutter := _float(b["shutter"])) is not None and shutter > 0:
        camera["shutter_s"] = shutter  # `1/500.0`; a bare number here is already seconds
    if (fnum := _float(b.get("fnum"))) is not None:
        camera["f_number"] = fnum / 100 if "." not in b["fnum"] and fnum >= 50 else fnum
    if (ev := _float(b.get("ev"))) is not None:
        camera["ev"] = ev
    if (ct := _float(b.get("ct"))) is not None:
        camera["color_temp_k"] = ct
    if (focal := _float(b.get("focal_len"))) is not None:
        camera["focal_len_mm"] = focal / 10 if "." not in b["focal_len"] else focal
    if camera:
        out["camera"] = camera


_GPS = re.compile(r"\bGPS\s*\(([^()]*)\)")
_HOME = re.compile(r"\bHOME\s*\(([^()]*)\)")


def _legacy_fields(body: str, out: dict) -> None:
    """The un-bracketed variants (Mavic Pro, Phantom 4, Mini, Matrice 300)."""
    if match := _GPS.search(body):
        parts = [p.strip() for p in match.group(1).split(",")]
        if len(parts) >= 2:
            if len(parts) >= 3 and parts[2].upper().endswith("M"):
                lat, lon = _float(parts[0]), _float(parts[1])  # Matrice 300: lat, lon, altitude
                if (alt := _float(parts[2])) is not None:
                    out["abs_alt_m"] = alt
            else:
                lon, lat = _float(parts[0]), _float(parts[1])  # lon, lat, satellite count
                if len(parts) >= 3 and re.fullmatch(r"\d{1,3}", parts[2]):
                    out["satellites"] = int(parts[2])
            if lat is None or lon is None:
                out["position_unreadable"] = True
            else:
                out["lat_deg"], out["lon_deg"] = lat, lon
    if match := _HOME.search(body):
        parts = [_float(p) for p in match.group(1).split(",")]
        if len(parts) >= 2 and parts[0] is not None and parts[1] is not None:
            out["home_lon_deg"], out["home_lat_deg"] = parts[0], parts[1]
    for pattern in (rf"\bBAROMETER\s*:\s*({_NUMBER})", rf"\bHb\s*:\s*({_NUMBER})", rf"\bH\s+({_NUMBER})\s*m\b"):
        if (match := re.search(pattern, body)) and (height := _float(match.group(1))) is not None:
            out["rel_alt_m"] = height
            break
    for key, pattern in (("frame_pry_deg", r"\bF\.PRY\s*\(([^()]*)\)"), ("gimbal_pry_deg", r"\bG\.PRY\s*\(([^()]*)\)")):
        if match := re.search(pattern, body):
            angles = [_float(p.replace("°", "")) for p in match.group(1).split(",")]
            if len(angles) == 3 and None not in angles:
                out[key] = tuple(angles)
    if match := re.search(r"\b(?:FrameCnt|SrtCnt)\s*:\s*(\d+)", body):
        out["frame_count"] = int(match.group(1))
    camera = out.setdefault("camera", {})
    if "iso" not in camera and (match := re.search(r"\bISO\s*:?\s*(\d+(?:\.\d+)?)", body)):
        if (iso := _float(match.group(1))) is not None:
            camera["iso"] = iso
    if "shutter_s" not in camera and (match := re.search(rf"\b(?:Shutter|TV)\s*:\s*({_NUMBER}(?:/{_NUMBER})?)|\bSS\s+({_NUMBER}(?:/{_NUMBER})?)", body)):
        text = match.group(1) or match.group(2)
        value = _float(text)
        if value is not None and value > 0:
            camera["shutter_s"] = value if "/" in text else 1.0 / value  # legacy styles write the denominator
    if "f_number" not in camera and (match := re.search(rf"\b(?:Fnum|IR)\s*:\s*F?({_NUMBER})|\bF/({_NUMBER})", body)):
        if (f_number := _float(match.group(1) or match.group(2))) is not None:
            camera["f_number"] = f_number
    if "ev" not in camera and (match := re.search(rf"\bEV\s*:?[ \t]*({_NUMBER}(?:/\d+)?)", body)):
        if (ev := _float(match.group(1))) is not None:
            camera["ev"] = ev
    if not camera:
        del out["camera"]


def _assign_times(parsed: list[_Parsed], warnings: list[str]) -> list[TelemetryEntry]:
    with_timecode = [p for p in parsed if p.start_ns is not None]
    if with_timecode and len(with_timecode) < len(parsed):
        lost = [p.line for p in parsed if p.start_ns is None]
        warnings.append(f"{_count(len(lost), 'block')} without a timecode among timecoded ones skipped ({_lines(lost)})")
        parsed = with_timecode
    if with_timecode:
        return [_entry(p, p.start_ns, p.end_ns) for p in parsed]
    # No timecode anywhere: video time from the drone clock, zero at the first entry.
    t0 = parsed[0].fields["datetime"]
    starts = [round((p.fields["datetime"] - t0).total_seconds() * 1e9) for p in parsed]
    steps = np.diff(starts)
    step = int(np.median(steps)) if len(steps) and np.median(steps) > 0 else 1_000_000_000
    ends = [*(max(s, n) for s, n in zip(starts, starts[1:])), starts[-1] + step]
    warnings.append("no timecode lines: entry times taken from the date-time lines, relative to the first entry")
    return [_entry(p, s, e) for p, s, e in zip(parsed, starts, ends)]


def _entry(p: _Parsed, start_ns: int, end_ns: int) -> TelemetryEntry:
    f = dict(p.fields)
    f.pop("position_unreadable", None)
    camera = CameraSettings(**f.pop("camera", {}))
    return TelemetryEntry(index=p.index, line=p.line, start_ns=start_ns, end_ns=end_ns, camera=camera, **f)


def _check_positions(entries: list[TelemetryEntry], warnings: list[str], unreadable: set[int]) -> list[TelemetryEntry]:
    """No fix (N/A, 0,0) or an impossible value: the entry stays, its position goes."""
    missing, impossible = [], []
    out = []
    has_position_field = any(e.lat_deg is not None for e in entries)
    for e in entries:
        lat, lon = e.lat_deg, e.lon_deg
        if lat is not None and lon is not None and not (abs(lat) <= 90 and abs(lon) <= 180):
            impossible.append(e.line)
            e = _replace(e, lat_deg=None, lon_deg=None)
        elif lat == 0.0 and lon == 0.0:
            missing.append(e.line)
            e = _replace(e, lat_deg=None, lon_deg=None)
        elif (lat is None) != (lon is None):
            impossible.append(e.line)
            e = _replace(e, lat_deg=None, lon_deg=None)
        elif lat is None and (has_position_field or e.line in unreadable):
            missing.append(e.line)
        out.append(e)
    if missing:
        warnings.append(f"{_count(len(missing), 'entry', 'entries')} without a GPS position (no fix: N/A or 0,0), {_lines(missing)}")
    if impossible:
        warnings.append(f"{_count(len(impossible), 'entry', 'entries')} with an impossible GPS position dropped, {_lines(impossible)}")
    return out


def _check_altitudes(entries: list[TelemetryEntry], warnings: list[str]) -> list[TelemetryEntry]:
    values = [e.abs_alt_m for e in entries if e.abs_alt_m is not None]
    if len(values) > 1 and all(v == 0.0 for v in values):
        # The Matrice 300 writes GPS altitude 0.0M throughout: a placeholder, not a measurement.
        warnings.append(f"absolute altitude is 0.0 in all {len(values)} entries: treated as missing")
        return [_replace(e, abs_alt_m=None) for e in entries]
    return entries


def _replace(entry: TelemetryEntry, **changes) -> TelemetryEntry:
    return replace(entry, **changes)


# ---------------------------------------------------------------- writing


def write_srt(path: str | Path, entries: Sequence[TelemetryEntry], font_size: int = 36) -> None:
    """Write entries exactly as a DJI Air 2 does (`mavic_air2.srt` in the real samples).

    Each entry needs `datetime`, `abs_alt_m` and complete camera settings (see
    `DAYLIGHT_CAMERA`). An entry with an RTK state gets DJI's RTK fields after the
    altitude (`[RtkFlag: 50] [RtkStdLon: ..] [RtkStdLat: ..] [RtkStdHgt: ..]`). An entry without a position is written as the drone
    writes one without a fix, latitude and longitude 0.000000, which
    `load_srt` reads back as no position.
    """
    blocks = []
    for number, e in enumerate(entries, start=1):
        if e.datetime is None or e.abs_alt_m is None or not e.camera.complete():
            raise ValueError(f"entry {number}: write_srt needs datetime, abs_alt_m and complete camera settings")
        if e.end_ns < e.start_ns or e.start_ns < 0:
            raise ValueError(f"entry {number}: expected 0 <= start_ns <= end_ns, got {e.start_ns}, {e.end_ns}")
        c = e.camera
        lat = 0.0 if e.lat_deg is None else e.lat_deg
        lon = 0.0 if e.lon_deg is None else e.lon_deg
        places = 6 if e.rtk_flag is None else 9  # an RTK position's millimetres need 8 or more
        stamp = e.datetime
        diff_ms = round((e.end_ns - e.start_ns) / 1e6)
        blocks.append(
            f"{number}\n"
            f"{_format_timecode(e.start_ns)} --> {_format_timecode(e.end_ns)}\n"
            f'<font size="{font_size}">SrtCnt : {e.frame_count or number}, DiffTime : {diff_ms}ms\n'
            f"{stamp:%Y-%m-%d %H:%M:%S},{stamp.microsecond // 1000:03d},{stamp.microsecond % 1000:03d}\n"
            f"[iso : {round(c.iso)}] [shutter : 1/{1.0 / c.shutter_s:.1f}] [fnum : {round(c.f_number * 100)}] "
            f"[ev : {_format_ev(c.ev)}] [ct : {round(c.color_temp_k)}] [color_md : default] "
            f"[focal_len : {round(c.focal_len_mm * 10)}] [latitude: {lat:.{places}f}] [longitude: {lon:.{places}f}] "
            f"[altitude: {e.abs_alt_m:.6f}]{_rtk_fields(e)} </font>\n"
        )
    Path(path).write_text("\n".join(blocks), encoding="utf-8")


def _rtk_fields(e: TelemetryEntry) -> str:
    """` [RtkFlag: 50] [RtkStdLon: 0.020] ...` of an entry with an RTK state, else empty."""
    if e.rtk_flag is None:
        return ""
    text = f" [RtkFlag: {e.rtk_flag}]"
    if e.rtk_std_m is not None:
        lon, lat, hgt = e.rtk_std_m
        text += f" [RtkStdLon: {lon:.3f}] [RtkStdLat: {lat:.3f}] [RtkStdHgt: {hgt:.3f}]"
    return text


def _format_timecode(stamp_ns: int) -> str:
    ms = round(stamp_ns / 1e6)
    seconds, ms = divmod(ms, 1000)
    minutes, seconds = divmod(seconds, 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours:02d}:{minutes:02d}:{seconds:02d},{ms:03d}"


def _format_ev(ev: float) -> str:
    return str(round(ev)) if float(ev).is_integer() else f"{ev:.1f}"
