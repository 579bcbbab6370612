"""GNSS rover logs: NMEA and CSV loaders on sample logs, writers round-trip, ENU, frame join."""

from __future__ import annotations

import datetime as dt
import functools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skygraph.datasets.errors import DataFileError
from skygraph.datasets.gps import (
    DEFAULT_SIGMA_M,
    geodetic_to_enu,
    load_gps,
    load_gps_csv,
    load_nmea,
    make_track,
    nmea_checksum,
    parse_gps_csv,
    parse_nmea,
)
from skygraph.datasets.gps_writers import write_gps_csv, write_nmea
from skygraph.datasets.timejoin import frame_times_ns, join_to_frames

DATA = Path(__file__).parent / "data" / "gps"
S = 1_000_000_000
ORIGIN = (52.23631, 6.86102, 78.45)  # lat, lon, ellipsoidal height of the rover log's first fix


def _utc_ns(*args) -> int:
    delta = dt.datetime(*args, tzinfo=dt.timezone.utc) - dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)
    return (delta.days * 86_400 + delta.seconds) * S + delta.microseconds * 1000


def _xor(body: str) -> str:
    return f"{functools.reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def _nmea(*bodies: str) -> str:
    return "".join(f"${b}*{_xor(b)}\r\n" for b in bodies)


def test_checksum_of_the_textbook_sentences():
    assert nmea_checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == "47"
    assert nmea_checksum("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W") == "6A"


def test_textbook_gga_joined_with_its_rmc_date():
    track = load_gps(DATA / "textbook_gpgga.nmea")
    assert len(track) == 1 and track.time_reference == "utc" and track.warnings == ()
    assert track.stamp_ns[0] == _utc_ns(1994, 3, 23, 12, 35, 19)
    assert track.lat_deg[0] == pytest.approx(48 + 7.038 / 60, abs=1e-12)
    assert track.lon_deg[0] == pytest.approx(11 + 31.000 / 60, abs=1e-12)
    assert track.alt_m[0] == pytest.approx(545.4 + 46.9)  # above the ellipsoid: geoid height + separation
    assert (track.fix_quality[0], track.satellites[0], track.hdop[0]) == (1, 8, 0.9)
    # No GST: the single-point row of the table.
    assert (track.sigma_h_m[0], track.sigma_v_m[0], track.sigma_from_file[0]) == (2.5, 5.0, False)


@pytest.fixture(scope="module")
def rover():
    return load_nmea(DATA / "rover_rtk_f9p.nmea")


def test_rtk_log_keeps_the_good_fixes_sorted_and_unique(rover):
    # 20 epochs: 1 without fix, 2 missing, 1 with a bad checksum, 1 truncated, 1 logged twice, 2 swapped.
    seconds = (rover.stamp_ns - _utc_ns(2024, 5, 14, 9, 30, 0)) / S
    assert seconds.tolist() == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 13, 14, 17, 19]
    assert rover.fix_quality.tolist() == [5, 5, 5] + [4] * 12
    assert rover.satellites[0] == 11 and rover.hdop[3] == 0.62


def test_rtk_log_warnings_name_every_broken_line(rover):
    text = "\n".join(rover.warnings)
    for expected in ("line 21 skipped: bad checksum (computed 5C, written 5D)", "line 36 skipped: not an NMEA sentence",
                     "line 51 skipped: truncated sentence", "1 GGA sentence without a fix skipped (line 40)",
                     "1 fix out of time order (line 30): sorted by time", "1 duplicated fix removed (line 19)"):
        assert expected in text
    assert len(rover.warnings) == 6


def test_rtk_log_sigmas_from_gst_else_from_the_fix_table(rover):
    assert rover.sigma_h_m[0] == pytest.approx(math.sqrt((0.150**2 + 0.120**2) / 2))
    assert rover.sigma_v_m[0] == pytest.approx(0.300)
    assert rover.sigma_h_m[3] == pytest.approx(math.sqrt((0.012**2 + 0.010**2) / 2))
    # The last epoch has no GST sentence: RTK fixed from the table.
    assert not rover.sigma_from_file[-1]
    assert (rover.sigma_h_m[-1], rover.sigma_v_m[-1]) == DEFAULT_SIGMA_M[4] == (0.02, 0.04)


def test_rtk_log_in_site_enu_moves_as_the_roller_did(rover):
    enu = rover.enu_m(ORIGIN)
    assert np.abs(enu[0]).max() < 1e-4  # the first fix is the origin
    step = np.linalg.norm(np.diff(enu[:3, :2], axis=0), axis=1)
    assert step == pytest.approx(math.hypot(1.0, 0.25), rel=5e-3)  # 1 m/s east, 0.25 m/s north
    assert enu[5, 2] - enu[4, 2] == pytest.approx(0.01, abs=1e-3)  # altitude climbs 1 cm per second


def test_geodetic_to_enu_is_geodetic_not_degrees_as_metres():
    # WGS84 meridian and prime-vertical radii at the origin's latitude, written out independently.
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    phi = math.radians(ORIGIN[0])
    meridian = a * (1 - e2) / (1 - e2 * math.sin(phi) ** 2) ** 1.5
    prime = a / math.sqrt(1 - e2 * math.sin(phi) ** 2)
    d = 1e-5  # degrees, about a metre
    enu = geodetic_to_enu([ORIGIN[0] + d, ORIGIN[0]], [ORIGIN[1], ORIGIN[1] + d], [ORIGIN[2]] * 2, ORIGIN)
    h = ORIGIN[2]
    assert enu[0, 1] == pytest.approx((meridian + h) * math.radians(d), rel=1e-6) and abs(enu[0, 0]) < 1e-6
    assert enu[1, 0] == pytest.approx((prime + h) * math.cos(phi) * math.radians(d), rel=1e-6) and abs(enu[1, 1]) < 1e-6


def test_csv_with_iso_times_accuracy_columns_and_broken_rows():
    track = load_gps(DATA / "rover_fix_log.csv")
    assert track.time_reference == "utc"
    seconds = (track.stamp_ns - _utc_ns(2024, 5, 14, 9, 30, 0, 200000)) / S
    assert seconds.tolist() == [0, 1, 2, 3, 4, 5, 7, 9]
    assert track.lat_deg[0] == 52.23631 and track.lon_deg[1] == 6.861027334 and track.alt_m[2] == 78.454
    assert track.fix_quality[6] == 5 and track.sigma_h_m[6] == 0.35 and track.sigma_v_m[6] == 0.62
    assert track.sigma_h_m[0] == 0.014 and track.sigma_from_file.all() and track.satellites[0] == 14
    assert track.warnings == (
        "line 11 skipped: non-numeric value",
        "1 row without a fix (dropouts) skipped (line 9)",
        "1 fix out of time order (line 8): sorted by time",
        "1 duplicated fix removed (line 6)",
    )


def test_csv_with_semicolons_units_in_the_header_and_relative_seconds():
    track = load_gps(DATA / "phone_relative.csv")
    assert track.time_reference == "relative" and track.warnings == ()
    assert track.stamp_ns.tolist() == [k * S // 2 for k in range(6)]
    assert track.lon_deg[5] == 6.86102 and track.lat_deg[5] == 52.23639983
    # One accuracy column: horizontal 1-sigma, vertical twice it.
    assert (track.sigma_h_m[0], track.sigma_v_m[0]) == (0.8, 1.6)
    north = track.enu_m(ORIGIN)[:, 1]
    assert np.diff(north) == pytest.approx(2.0, rel=5e-3)


def test_csv_in_local_coordinates_without_accuracy():
    track = load_gps_csv(DATA / "total_station_local.csv")
    assert not track.geodetic and len(track) == 8
    assert track.stamp_ns[0] == 100 * S and track.time_reference == "relative"
    assert track.enu_m()[7].tolist() == [12.85, -3.2, 1.1]
    assert track.warnings[0] == "line 11 skipped: too few columns"
    assert "assumed single-point GNSS" in track.warnings[1]
    assert (track.sigma_h_m[0], track.sigma_v_m[0]) == (2.5, 5.0)


def test_flexible_column_names_and_unix_seconds():
    text = "Timestamp_s,Lat,Lng,Altitude,std_x,std_y,std_z,quality\n1715679000.5,52.1,6.8,40.0,0.03,0.04,0.05,4\n"
    track = parse_gps_csv(text, "log.csv")
    assert track.time_reference == "utc" and track.stamp_ns[0] == 1715679000 * S + S // 2
    assert track.sigma_h_m[0] == pytest.approx(math.sqrt((0.03**2 + 0.04**2) / 2)) and track.sigma_v_m[0] == 0.05


def test_iso_times_with_offset_become_utc_and_naive_ones_are_flagged():
    aware = parse_gps_csv("time,lat,lon\n2024-05-14T11:30:00+02:00,52,6\n")
    assert aware.stamp_ns[0] == _utc_ns(2024, 5, 14, 9, 30, 0) and aware.warnings[-1].startswith("no accuracy")
    naive = parse_gps_csv("time,lat,lon,fix\n2024-05-14 09:30:00,52,6,1\n")
    assert naive.stamp_ns[0] == _utc_ns(2024, 5, 14, 9, 30, 0)
    assert naive.warnings == ("ISO-8601 times without a time zone: taken as UTC",)


def test_midnight_rollover_takes_the_next_date():
    text = _nmea(
        "GPRMC,235959.50,A,5214.1786,N,00651.6612,E,0.0,0.0,311224,,,A",
        "GPGGA,235959.50,5214.1786,N,00651.6612,E,1,09,1.0,30.0,M,46.3,M,,",
        "GPGGA,000000.50,5214.1786,N,00651.6612,E,1,09,1.0,30.0,M,46.3,M,,",  # its RMC never came
    )
    track = parse_nmea(text)
    assert track.stamp_ns.tolist() == [_utc_ns(2024, 12, 31, 23, 59, 59, 500000), _utc_ns(2025, 1, 1, 0, 0, 0, 500000)]


def test_log_without_rmc_has_time_of_day_only():
    track = parse_nmea(_nmea("GPGGA,093000.00,5214.1786,N,00651.6612,E,2,09,1.0,30.0,M,46.3,M,3.0,0120"))
    assert track.time_reference == "utc_time_of_day" and track.stamp_ns[0] == (9 * 3600 + 30 * 60) * S
    assert "no RMC date" in track.warnings[0] and track.sigma_h_m[0] == 0.5


def test_log_with_rmc_only_uses_its_positions_and_mode():
    track = parse_nmea(_nmea("GNRMC,093000.00,A,5214.1786,S,00651.6612,W,0.0,0.0,140524,,,R"))
    assert track.lat_deg[0] == pytest.approx(-(52 + 14.1786 / 60)) and track.lon_deg[0] == pytest.approx(-(6 + 51.6612 / 60))
    assert track.fix_quality[0] == 4 and np.isnan(track.alt_m[0]) and "no GGA" in track.warnings[0]


def test_malformed_fields_are_named_with_their_line():
    text = _nmea(
        "GPGGA,093000.00,5214.1786,N,00651.6612,E,1,09,1.0,30.0,M,46.3,M,,",
        "GPGGA,093001.00,5275.0000,N,00651.6612,E,1,09,1.0,30.0,M,46.3,M,,",  # 75 minutes
        "GPGGA,093002.00,5214.1786,N",
    )
    track = parse_nmea(text)
    assert len(track) == 1
    assert track.warnings[0].startswith("2 lines skipped: malformed GGA sentence (coordinate minutes 75.0) (lines 2, 3)")


@pytest.mark.parametrize("text, words", [
    ("", "empty file"),
    ("$GPGGA,093000.00,5214.1786,N,00651.6612,E,1,09,1.0,30.0,M,46.3,M,,*00\n", "line 1: bad checksum"),
    (_nmea("GPGGA,093000.00,,,,,0,00,99.99,,,,,,"), "line 1: GGA without a fix"),
])
def test_nmea_without_a_usable_fix_raises(text, words):
    with pytest.raises(DataFileError) as info:
        parse_nmea(text, "rover.nmea")
    assert words in info.value.message and info.value.source == "rover.nmea"


@pytest.mark.parametrize("text, words", [
    ("", "empty file"),
    ("1.0,52.1,6.8\n2.0,52.1,6.8\n", "expected a header"),
    ("time,speed,heading\n0,1,2\n", "expected a header"),
    ("time,lat,lon\nnoon,52,6\n", "line 2: unreadable time (noon)"),
    ("time,lat,lon\n0,,\n1,,\n", "every row is a dropout"),
])
def test_csv_without_a_usable_fix_raises(text, words):
    with pytest.raises(DataFileError) as info:
        parse_gps_csv(text, "rover.csv")
    assert words in info.value.message


def test_missing_file_raises(tmp_path):
    with pytest.raises(DataFileError, match="no such file"):
        load_gps(tmp_path / "rover.nmea")


def _simulated_track(rng, n=60):
    """A roller at 10 Hz with an RTK float start, an outage and a gap, as the simulator would make it."""
    t = _utc_ns(2025, 6, 2, 23, 59, 55) + np.arange(n) * (S // 10)
    keep = np.ones(n, dtype=bool)
    keep[30:34] = False  # a gap: the receiver logged nothing
    enu = np.stack([0.8 * np.arange(n) / 10, 0.1 * np.sin(np.arange(n) / 5), 1.1 + 0.001 * rng.standard_normal(n)], axis=1)
    lat, lon, alt = (np.array(v) for v in __import__("pymap3d").enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], *ORIGIN))
    fix = np.where(np.arange(n) < 10, 5, 4)
    fix[20:23] = 0  # an outage: sentences without a fix
    lat[20:23] = lon[20:23] = alt[20:23] = np.nan
    sigma_h = np.where(fix == 5, 0.18, 0.012) * (1 + 0.1 * rng.random(n))
    return make_track(t[keep], lat_deg=lat[keep], lon_deg=lon[keep], alt_m=alt[keep], fix_quality=fix[keep],
                      sigma_h_m=sigma_h[keep], sigma_v_m=2 * sigma_h[keep], satellites=17, hdop=0.7), enu[keep]


def test_nmea_writer_round_trips_with_valid_checksums_and_dropouts(tmp_path, rng):
    track, _ = _simulated_track(rng)
    path = tmp_path / "roller1.nmea"
    write_nmea(path, track, geoid_separation_m=46.3)
    lines = path.read_text().splitlines()
    assert all(_xor(line[1:line.index("*")]) == line[line.index("*") + 1:] for line in lines)
    assert [line[3:6] for line in lines[:3]] == ["GGA", "GST", "RMC"]
    back = load_nmea(path)
    fixed = track.fix_quality != 0
    assert back.warnings == ("3 GGA sentences without a fix skipped (lines 61, 63, 65)",)
    assert back.stamp_ns.tolist() == track.stamp_ns[fixed].tolist()  # across midnight, from the RMC dates
    assert np.abs(back.lat_deg - track.lat_deg[fixed]).max() < 1e-9
    assert np.abs(back.lon_deg - track.lon_deg[fixed]).max() < 1e-9
    assert np.abs(back.alt_m - track.alt_m[fixed]).max() < 1e-4
    assert back.fix_quality.tolist() == track.fix_quality[fixed].tolist()
    assert np.abs(back.sigma_h_m - track.sigma_h_m[fixed]).max() < 1e-4 and back.sigma_from_file.all()
    assert back.satellites.tolist() == [17] * len(back)


def test_csv_writer_round_trips_geodetic_and_local(tmp_path, rng):
    track, enu = _simulated_track(rng)
    write_gps_csv(tmp_path / "roller1.csv", track)
    back = load_gps(tmp_path / "roller1.csv")
    fixed = track.fix_quality != 0
    assert back.time_reference == "utc" and back.stamp_ns.tolist() == track.stamp_ns[fixed].tolist()
    assert np.abs(back.enu_m(ORIGIN) - enu[fixed]).max() < 1e-3
    assert back.fix_quality.tolist() == track.fix_quality[fixed].tolist()
    local = make_track(np.arange(5) * S, local_m=enu[:5], time_reference="relative", fix_quality=4)
    write_gps_csv(tmp_path / "local.csv", local)
    again = load_gps(tmp_path / "local.csv")
    assert again.time_reference == "relative" and np.abs(again.enu_m() - enu[:5]).max() < 1e-4
    assert again.sigma_h_m.tolist() == [0.02] * 5


def test_gps_joined_to_video_frames_by_absolute_time(rng):
    track, enu = _simulated_track(rng)
    video_start_ns = int(track.stamp_ns[0]) + 37_000_000  # the first frame came 37 ms after the first fix
    frames = frame_times_ns(200, 29.97)
    fixed = track.fix_quality != 0
    joined = join_to_frames(track.stamp_ns[fixed], track.enu_m(ORIGIN)[fixed], frames,
                            tolerance_ns=100_000_000, method="linear", offset_ns=video_start_ns)
    video_t = frames / S
    inside = joined.mask
    # Fixes 1.9 s -> 2.3 s (outage) and 2.9 s -> 3.4 s (gap) are further apart than twice the
    # tolerance: never bridged. Video time is 37 ms behind GPS time.
    outage = (video_t > 1.864) & (video_t < 2.262)
    gap = (video_t > 2.864) & (video_t < 3.362)
    assert not inside[outage | gap].any() and not inside[video_t > 5.864].any()
    assert inside[video_t < 1.862].all() and inside[(video_t > 2.264) & (video_t < 2.862)].all()
    truth_x = 0.8 * (video_t + 0.037)
    assert np.abs(joined.values[inside, 0] - truth_x[inside]).max() < 2e-3
    assert np.isnan(joined.values[~inside]).all()


def test_nearest_join_respects_tolerance_and_ignores_order_and_repeats():
    joined = join_to_frames([200, 0, 100, 100], [2.0, 0.0, 1.0, 9.0], [0, 40, 60, 100, 149, 400], tolerance_ns=50)
    assert joined.mask.tolist() == [True, True, True, True, True, False]
    assert joined.values[:5].tolist() == [0.0, 0.0, 1.0, 1.0, 1.0]
    assert joined.sample_index[:5].tolist() == [1, 1, 2, 2, 2]


def test_linear_join_is_exact_on_a_linear_signal():
    samples = np.arange(0, 10 * S, S // 2)
    joined = join_to_frames(samples, 3.0 * samples / S - 1.0, frame_times_ns(240, 25.0), tolerance_ns=S, method="linear")
    t = frame_times_ns(240, 25.0) / S
    assert joined.mask[t <= 9.5].all() and not joined.mask[t > 9.5].any()
    assert np.abs(joined.values[joined.mask] - (3.0 * t[joined.mask] - 1.0)).max() < 1e-9


NMEA_FRAGMENTS = [
    "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47",
    "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A",
    "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,310294,003.1,W*6C",
    "$GNGST,093000.00,0.90,0.180,0.108,12.5,0.150,0.120,0.300*48", "$GNGGA,093012.00,,,,,0,00,99.99,,,,,,*71",
    "$GPGGA,999999,9999.999,N,99999.999,E,9,08,x,y,M,z,M,,*", "$GPGGA,123519,4807", "garbage", "",
    "time,lat,lon,alt,std", "t;latitude;lng", "0,52.1,6.8,30,0.02", "1e400,91,181,,", "2024-13-01T25:00:00Z,1,2",
    "x,y,z", "1,2,3,4", '"unterminated,1,2',
]


def _mangled(draw_lines):
    text = "\n".join(draw_lines)
    for parse in (parse_nmea, parse_gps_csv):
        try:
            track = parse(text, "fuzz")
        except DataFileError:
            continue
        assert len(track) > 0 and np.all(np.diff(track.stamp_ns) > 0)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.sampled_from(NMEA_FRAGMENTS), st.text(max_size=40)), max_size=30))
def test_parsers_raise_nothing_but_data_file_error_on_mangled_text(lines):
    _mangled(lines)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400))
def test_loader_raises_nothing_but_data_file_error_on_random_bytes(tmp_path, data):
    path = tmp_path / "random.log"
    path.write_bytes(data)
    try:
        load_gps(path)
    except DataFileError:
        pass
