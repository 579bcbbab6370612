"""Writing GNSS rover logs (NMEA 0183 with GGA, RMC and GST; CSV) from a `GpsTrack`:
what the simulator gives a field crew's rover, and what `skygraph.datasets.gps` reads back."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np

from skygraph.datasets.gps import FIX_NONE, FIX_SINGLE, GpsTrack, geodetic_to_enu, nmea_checksum


def write_nmea(path: str | Path, track: GpsTrack, geoid_separation_m: float = 0.0, talker: str = "GN", gst: bool = True) -> None:
    """GGA (+GST when the track's sigmas are its own) + RMC per epoch, as a rover logs them.

    `track.stamp_ns` must be UTC ("utc"). Rows with fix quality 0 become the
    sentences of a receiver without a fix; a gap is simply missing epochs.
    GGA altitudes are written above the geoid, `alt_m - geoid_separation_m`.
    """
    if not track.geodetic or track.time_reference != "utc":
        raise ValueError("write_nmea needs a geodetic track with UTC times")
    speed_kn, course_deg = _ground_velocity(track)
    out = []
    for i in range(len(track)):
        centis = round(int(track.stamp_ns[i]) / 1e7)  # NMEA time has hundredths of a second
        moment = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc) + dt.timedelta(milliseconds=10 * centis)
        hhmmss = f"{moment:%H%M%S}.{moment.microsecond // 10_000:02d}"
        quality = int(track.fix_quality[i]) if track.fix_quality[i] >= 0 else FIX_SINGLE
        if quality == FIX_NONE or not np.isfinite(track.lat_deg[i]):
            out.append(_sentence(f"{talker}GGA,{hhmmss},,,,,0,00,99.99,,,,,,"))
            out.append(_sentence(f"{talker}RMC,{hhmmss},V,,,,,,,{moment:%d%m%y},,,N"))
            continue
        lat, ns = _nmea_angle(track.lat_deg[i], 2, "N", "S")
        lon, ew = _nmea_angle(track.lon_deg[i], 3, "E", "W")
        alt = track.alt_m[i]
        alt_field = f"{alt - geoid_separation_m:.4f},M,{geoid_separation_m:.3f},M" if np.isfinite(alt) else ",M,,M"
        sats = int(track.satellites[i]) if track.satellites[i] >= 0 else 12
        hdop = float(track.hdop[i]) if np.isfinite(track.hdop[i]) else 0.8
        age = "1.0,0000" if quality in (2, 4, 5) else ","
        out.append(_sentence(f"{talker}GGA,{hhmmss},{lat},{ns},{lon},{ew},{quality},{sats:02d},{hdop:.2f},{alt_field},{age}"))
        if gst and track.sigma_from_file[i]:
            s_h, s_v = track.sigma_h_m[i], track.sigma_v_m[i]
            out.append(_sentence(f"{talker}GST,{hhmmss},{s_h:.3f},{s_h:.4f},{s_h:.4f},0.0,{s_h:.4f},{s_h:.4f},{s_v:.4f}"))
        mode = {1: "A", 2: "D", 3: "P", 4: "R", 5: "F", 6: "E"}.get(quality, "A")
        out.append(_sentence(
            f"{talker}RMC,{hhmmss},A,{lat},{ns},{lon},{ew},{speed_kn[i]:.3f},{course_deg[i]:.2f},{moment:%d%m%y},,,{mode}"
        ))
    Path(path).write_text("".join(out), encoding="ascii")


def _sentence(body: str) -> str:
    return f"${body}*{nmea_checksum(body)}\r\n"


def _nmea_angle(value: float, degree_digits: int, positive: str, negative: str) -> tuple[str, str]:
    magnitude = abs(float(value))
    degrees = int(magnitude)
    minutes = round((magnitude - degrees) * 60, 7)
    if minutes >= 60:  # rounding carried into the next degree
        degrees, minutes = degrees + 1, 0.0
    return f"{degrees:0{degree_digits}d}{minutes:010.7f}", positive if value >= 0 else negative


def _ground_velocity(track: GpsTrack) -> tuple[np.ndarray, np.ndarray]:
    """Speed (knots) and course (degrees from north) from neighbouring fixes, as RMC carries them."""
    n = len(track)
    speed, course = np.zeros(n), np.zeros(n)
    fixed = np.flatnonzero(np.isfinite(track.lat_deg) & (track.fix_quality != FIX_NONE))
    if len(fixed) < 2:
        return speed, course
    origin = (track.lat_deg[fixed[0]], track.lon_deg[fixed[0]], 0.0)
    enu = geodetic_to_enu(track.lat_deg[fixed], track.lon_deg[fixed], np.zeros(len(fixed)), origin)
    t = track.stamp_ns[fixed] / 1e9
    if np.any(np.diff(t) <= 0):
        return speed, course
    v_e, v_n = np.gradient(enu[:, 0], t), np.gradient(enu[:, 1], t)
    speed[fixed] = np.hypot(v_e, v_n) / 0.514444
    course[fixed] = np.degrees(np.arctan2(v_e, v_n)) % 360
    return speed, course


def write_gps_csv(path: str | Path, track: GpsTrack) -> None:
    """CSV as a logger writes it: `time,lat,lon,alt,std_h,std_v,fix` (or `time,x,y,z,std_h,std_v`).

    Time is ISO-8601 UTC for a "utc" track, else seconds. Rows without a fix
    are left out (a dropout is a gap in the log).
    """
    if track.time_reference == "utc_time_of_day":
        raise ValueError("write_gps_csv needs UTC or relative times, got UTC time of day")
    lines = ["time,lat,lon,alt,std_h,std_v,fix" if track.geodetic else "time,x,y,z,std_h,std_v,fix"]
    for i in range(len(track)):
        if track.fix_quality[i] == FIX_NONE:
            continue
        stamp = int(track.stamp_ns[i])
        if track.time_reference == "utc":
            moment = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc) + dt.timedelta(microseconds=round(stamp / 1000))
            time_text = moment.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        else:
            time_text = f"{stamp / 1e9:.6f}"
        if track.geodetic:
            alt = "" if not np.isfinite(track.alt_m[i]) else f"{track.alt_m[i]:.4f}"
            position = f"{track.lat_deg[i]:.9f},{track.lon_deg[i]:.9f},{alt}"
        else:
            x, y, z = track.local_m[i]
            position = f"{x:.4f},{y:.4f}," + ("" if not np.isfinite(z) else f"{z:.4f}")
        fix = "" if track.fix_quality[i] < 0 else str(int(track.fix_quality[i]))
        lines.append(f"{time_text},{position},{track.sigma_h_m[i]:.4f},{track.sigma_v_m[i]:.4f},{fix}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
