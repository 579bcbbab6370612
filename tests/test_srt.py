"""DJI SRT telemetry: every real sample pinned, broken files handled, the writer exact."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skygraph.datasets.errors import DataFileError
from skygraph.datasets.srt import DAYLIGHT_CAMERA, TelemetryEntry, load_srt, parse_srt, write_srt

S = 1_000_000_000

# file: entries, first start s, last start s, last end s, first lat, first lon, first rel_alt, first abs_alt
REAL_FILES = {
    "MAVIC3.srt": (12318, 0.0, 246.34, 246.36, 3.41531, -3.37440, -2.4, 0.401),
    "air2s.srt": (17, 0.0, 0.533, 0.567, 41.424724, 2.234156, None, 117.0),
    "m2zoom.SRT": (7113, 0.0, 118.651, 118.668, 31.452012, 74.398751, None, 213.983002),
    "matrice_300.srt": (381, 0.0, 380.0, 381.0, 36.6146, -6.1120, 0.3, None),
    "mavic_2_style.SRT": (468, 0.0, 468.0, 469.0, -20.2533, 149.0251, None, None),
    "mavic_2pro_new.SRT": (8952, 0.0, 369.84, 369.88, -35.080155, -60.286702, None, None),
    "mavic_air.SRT": (2, 0.0, 0.039, 0.079, None, None, None, None),
    "mavic_air2.srt": (25, 0.0, 0.4, 0.416, 41.420684, 2.162162, None, 27.3),
    "mavic_mini.SRT": (117, 0.0, 116.0, 117.0, 48.0771, -121.7458, 200.7, None),
    "mavic_pro.SRT": (468, 1.0, 468.0, 469.0, -20.2533, 149.0251, 1.9, None),
    "mavic_pro_buggy.SRT": (546, 1.0, 546.0, 547.0, 42.4668, -1.2218, 0.0, None),
    "mix_p4rtk_mavic2pro.srt": (12, 904.904, 910.242, 910.276, -34.650200, -59.409424, 17.39, None),
    "old_format.SRT": (468, 1.0, 468.0, 469.0, -20.2533, 149.0251, 1.9, None),
    "p4_rtk.SRT": (55, 0.0, 54.0, 55.0, -34.237922, -58.851745, 85.8, None),
    "p4p_sample.SRT": (5, 0.0, 4.0, 5.0, 47.4692, 8.2090, 45.6, None),
    "broken_incomplete.SRT": (19, 1.0, 19.0, 20.0, -34.7383, -58.4563, 20.1, None),
    "broken_incomplete2.SRT": (4, 0.0, 0.16, 0.2, -34.869950, -57.823395, None, 74.725998),
}

# file: iso, shutter_s, f_number, ev, colour temperature K, focal length mm (first entry)
CAMERA = {
    "MAVIC3.srt": (220, 1 / 8000, 3.2, 0, 5115, 24.0),
    "air2s.srt": (100, 1 / 80, 2.8, 0, 5744, 24.0),
    "m2zoom.SRT": (120, 1 / 2500, 2.8, 0, 5003, 24.0),
    "mavic_2_style.SRT": (100, 1 / 60, 2.2, 0, None, None),
    "mavic_2pro_new.SRT": (110, 1 / 1250, 2.8, 0, 5174, 28.0),
    "mavic_air.SRT": (100, 1 / 240, 2.8, 0, 5627, None),
    "mavic_air2.srt": (100, 1 / 500, 2.8, 0, 5500, 24.0),
    "mavic_mini.SRT": (260, 1 / 30.15, 2.8, -1.7, None, None),
    "mavic_pro.SRT": (100, 1 / 60, 2.2, None, None, None),
    "mavic_pro_buggy.SRT": (100, 1 / 60, 2.2, None, None, None),
    "mix_p4rtk_mavic2pro.srt": (100, 1 / 400, 5.6, 0.7, None, None),
    "old_format.SRT": (100, 1 / 60, 2.8, 0, None, None),
    "p4_rtk.SRT": (100, 1 / 400, 5.6, 0, None, None),
    "p4p_sample.SRT": (100, 1 / 160, 3.2, 0, None, None),
    "broken_incomplete.SRT": (100, 1 / 400, 2.8, -1 / 3, None, None),
    "broken_incomplete2.SRT": (100, 1 / 4000, 2.8, 0, 5574, 28.0),
}

CLEAN = ["MAVIC3.srt", "air2s.srt", "m2zoom.SRT", "mavic_2pro_new.SRT", "mavic_air.SRT", "mavic_air2.srt",
         "mavic_mini.SRT", "mavic_pro.SRT", "mix_p4rtk_mavic2pro.srt", "old_format.SRT", "p4_rtk.SRT", "p4p_sample.SRT"]

_cache: dict = {}


def _load(realdata, name):
    if name not in _cache:
        _cache[name] = load_srt(realdata / "dji_srt" / name)
    return _cache[name]


def _same(actual, expected, tol=1e-9):
    return actual is None if expected is None else actual is not None and math.isclose(actual, expected, rel_tol=tol, abs_tol=tol)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(REAL_FILES))
def test_real_file_entry_count_times_and_first_position(realdata, name):
    count, first_s, last_s, last_end_s, lat, lon, rel_alt, abs_alt = REAL_FILES[name]
    tel = _load(realdata, name)
    first = tel.entries[0]
    assert len(tel) == count
    assert first.start_ns == round(first_s * S)
    assert tel.entries[-1].start_ns == round(last_s * S)
    assert tel.entries[-1].end_ns == round(last_end_s * S)
    assert np.all(np.diff(tel.start_ns) >= 0)
    assert _same(first.lat_deg, lat), (first.lat_deg, lat)
    assert _same(first.lon_deg, lon), (first.lon_deg, lon)
    assert _same(first.rel_alt_m, rel_alt) and _same(first.abs_alt_m, abs_alt)


@pytest.mark.parametrize("name", sorted(CAMERA))
def test_real_file_camera_settings(realdata, name):
    iso, shutter_s, f_number, ev, ct, focal = CAMERA[name]
    camera = _load(realdata, name).entries[0].camera
    assert _same(camera.iso, iso) and _same(camera.shutter_s, shutter_s) and _same(camera.f_number, f_number)
    assert _same(camera.ev, ev) and _same(camera.color_temp_k, ct) and _same(camera.focal_len_mm, focal)


@pytest.mark.parametrize("name", CLEAN)
def test_clean_real_files_give_no_warning(realdata, name):
    assert _load(realdata, name).warnings == ()


def test_longitude_first_variants_and_latitude_first_matrice_300(realdata):
    # Known places: Mavic Pro in Queensland, Mini in Washington State, M300 near Cadiz.
    pro = _load(realdata, "mavic_pro.SRT").entries[0]
    assert (pro.lat_deg, pro.lon_deg) == (-20.2533, 149.0251)
    assert (pro.home_lat_deg, pro.home_lon_deg) == (-20.2532, 149.0251)  # the source project's own test value
    mini = _load(realdata, "mavic_mini.SRT").entries[0]
    assert (mini.lat_deg, mini.lon_deg) == (48.0771, -121.7458)
    m300 = _load(realdata, "matrice_300.srt").entries[0]
    assert (m300.lat_deg, m300.lon_deg) == (36.6146, -6.1120)


def test_values_the_source_project_tests_pin(realdata):
    # JuanIrache/DJI_SRT_Parser index.test.js: duration, satellites max, aperture, focal length.
    pro = _load(realdata, "mavic_pro.SRT")
    assert pro.entries[-1].end_ns - pro.entries[0].start_ns == 468 * S
    assert max(e.satellites for e in pro.entries) == 16
    assert np.nanmax(pro.column("rel_alt_m")) == pytest.approx(118.7)  # raw BAROMETER (the JS value is smoothed)
    assert max(e.satellites for e in _load(realdata, "mavic_pro_buggy.SRT").entries if e.satellites) == 18
    assert max(e.satellites for e in _load(realdata, "p4p_sample.SRT").entries) == 18
    assert max(e.satellites for e in _load(realdata, "p4_rtk.SRT").entries) == 15
    assert np.nanmax(_load(realdata, "old_format.SRT").column("rel_alt_m")) == pytest.approx(118.7)  # Hb
    assert _load(realdata, "mavic_2pro_new.SRT").entries[0].frame_count == 218


def test_date_time_lines_in_every_format(realdata):
    expected = {
        "mavic_pro.SRT": dt.datetime(2017, 8, 5, 14, 11, 51),
        "old_format.SRT": dt.datetime(2017, 8, 5, 14, 11, 51),  # written 2017.8.5
        "mavic_2_style.SRT": dt.datetime(2017, 8, 5, 14, 11, 51, 393525),
        "m2zoom.SRT": dt.datetime(2020, 4, 2, 15, 19, 58, 720764),
        "MAVIC3.srt": dt.datetime(2021, 12, 25, 12, 27, 52, 373000),
        "matrice_300.srt": dt.datetime(2022, 6, 21, 16, 6, 17),
    }
    for name, when in expected.items():
        assert _load(realdata, name).entries[0].datetime == when, name
    assert _load(realdata, "p4_rtk.SRT").entries[0].datetime is None


def test_attitudes_and_home_of_phantom_4_rtk(realdata):
    first = _load(realdata, "p4_rtk.SRT").entries[0]
    assert first.frame_pry_deg == (2.7, -7.0, 110.1)
    assert first.gimbal_pry_deg == (-24.4, 0.0, 110.4)
    assert (first.home_lat_deg, first.home_lon_deg) == (-34.232707, -58.847509)


def test_concatenated_formats_switch_mid_file(realdata):
    tel = _load(realdata, "mix_p4rtk_mavic2pro.srt")
    assert [e.datetime is None for e in tel.entries] == [True] * 6 + [False] * 6
    last = tel.entries[-1]
    assert (last.lat_deg, last.lon_deg, last.abs_alt_m) == (-34.651180, -59.409483, 120.140999)


def test_file_without_timecodes_takes_times_from_its_clock(realdata):
    tel = _load(realdata, "mavic_2_style.SRT")
    assert any("no timecode" in w for w in tel.warnings)
    assert tel.entries[1].start_ns == 1 * S


def test_matrice_300_zero_gps_altitude_is_a_placeholder(realdata):
    tel = _load(realdata, "matrice_300.srt")
    assert all(e.abs_alt_m is None for e in tel.entries)
    assert any("0.0 in all 381 entries" in w for w in tel.warnings)
    assert tel.entries[4].rel_alt_m == 4.1  # BAROMETER:4.1M


def test_buggy_mavic_pro_keeps_entries_without_fix_and_names_their_lines(realdata):
    tel = _load(realdata, "mavic_pro_buggy.SRT")
    no_fix = [e for e in tel.entries if e.lat_deg is None]
    assert len(no_fix) == 16 and no_fix[0].line == 85 and no_fix[0].satellites == 3
    (warning,) = tel.warnings
    assert "16 entries without a GPS position" in warning and "lines 85, 91" in warning


def test_truncated_file_gives_entries_before_the_cut_and_names_the_line(realdata):
    tel = _load(realdata, "broken_incomplete.SRT")
    (warning,) = tel.warnings
    assert "line 115" in warning and "truncated" in warning and "19 entries" in warning


def test_block_cut_mid_field_is_skipped_and_file_cut_mid_field_is_partial(realdata):
    tel = _load(realdata, "broken_incomplete2.SRT")
    assert [e.index for e in tel.entries] == [1, 2, 4, 5]
    assert tel.warnings[0].startswith("line 13:") and "subtitle 3" in tel.warnings[0]
    assert "line 31" in tel.warnings[1] and "truncated" in tel.warnings[1]


@pytest.mark.parametrize("name, words", [("broken_empty.SRT", "empty file"), ("broken_empty2.SRT", "line 1")])
def test_files_without_an_entry_raise_data_file_error(realdata, name, words):
    with pytest.raises(DataFileError) as info:
        load_srt(realdata / "dji_srt" / name)
    assert info.value.source.endswith(name) and words in info.value.message


def test_missing_file_and_directory_raise_data_file_error(tmp_path):
    with pytest.raises(DataFileError, match="no such file"):
        load_srt(tmp_path / "none.SRT")
    with pytest.raises(DataFileError, match="not a file"):
        load_srt(tmp_path)


BLOCK = """{n}
00:00:0{n},000 --> 00:00:0{m},000
F/2.8, SS 100, ISO 100, EV 0, GPS ({lon}, {lat}, 15), D 10.00m, H {h}m, H.S 0.00m/s, V.S 0.00m/s
"""


def test_garbage_block_bad_timecode_and_missing_blank_line_are_located():
    text = (
        BLOCK.format(n=1, m=2, lon=113.9, lat=22.1, h=10.0) + "\n"
        + "this line is not telemetry\nnor is this one\n\n"
        + "2\n00:00:02,000 --> 00:00:0X,000\nF/2.8, SS 100, ISO 100, EV 0, GPS (113.9, 22.1, 15), H 11.0m\n\n"
        + BLOCK.format(n=3, m=4, lon=113.9, lat=22.1, h=12.0)
        + BLOCK.format(n=4, m=5, lon=113.9, lat=22.2, h=13.0)  # no blank line before it
    )
    tel = parse_srt(text, "flight.SRT")
    assert [e.index for e in tel.entries] == [1, 3, 4]
    assert (tel.entries[0].lat_deg, tel.entries[0].lon_deg, tel.entries[0].rel_alt_m) == (22.1, 113.9, 10.0)
    assert tel.warnings[0].startswith("line 5:") and "subtitle number" in tel.warnings[0]
    assert tel.warnings[1].startswith("line 8:") and "malformed timecode" in tel.warnings[1]


def test_bracketed_variants_with_relative_and_absolute_altitude():
    text = (
        '1\n00:00:00,000 --> 00:00:00,033\n<font size="28">FrameCnt: 1, DiffTime: 33ms\n'
        "2023-06-01 10:00:00.500\n"
        "[iso: 100] [shutter: 1/100.0] [fnum: 280] [ev: 0] [ct: 5500] [focal_len: 280] "
        "[latitude : 22.1] [longtitude : 113.9] [rel_alt: 1.3 abs_alt: 125.2] </font>\n"
    )
    (entry,) = parse_srt(text).entries
    assert (entry.lat_deg, entry.lon_deg, entry.rel_alt_m, entry.abs_alt_m) == (22.1, 113.9, 1.3, 125.2)
    assert entry.camera.f_number == 2.8 and entry.camera.focal_len_mm == 28.0 and entry.camera.shutter_s == 0.01
    assert entry.datetime == dt.datetime(2023, 6, 1, 10, 0, 0, 500000) and entry.end_ns == 33_000_000


def test_entries_out_of_order_are_sorted_with_a_warning():
    text = BLOCK.format(n=2, m=3, lon=1.0, lat=2.0, h=5.0) + "\n" + BLOCK.format(n=1, m=2, lon=1.0, lat=2.0, h=4.0)
    tel = parse_srt(text)
    assert [e.index for e in tel.entries] == [1, 2]
    assert "out of time order" in tel.warnings[0] and "line 5" in tel.warnings[0]


def test_zero_position_means_no_fix():
    text = BLOCK.format(n=1, m=2, lon=0.0, lat=0.0, h=5.0) + "\n" + BLOCK.format(n=2, m=3, lon=8.2, lat=47.4, h=5.0)
    tel = parse_srt(text)
    assert tel.entries[0].lat_deg is None and tel.entries[1].lat_deg == 47.4
    assert "1 entry without a GPS position" in tel.warnings[0] and "line 1" in tel.warnings[0]


def test_real_air_2_files_are_rewritten_byte_for_byte(realdata, tmp_path):
    for name in ("mavic_air2.srt", "air2s.srt"):
        source = realdata / "dji_srt" / name
        write_srt(tmp_path / name, _load(realdata, name).entries)
        assert (tmp_path / name).read_bytes() == source.read_bytes(), name


def test_simulated_telemetry_round_trips(tmp_path, rng):
    start = dt.datetime(2025, 3, 14, 9, 26, 53, 589000)
    entries = []
    for k in range(50):
        t_ns = round(k * S / 30)
        position = (None, None) if k in (10, 11) else (52.23631 + 1e-6 * k + rng.normal(0, 1e-7), 6.86102 - 2e-6 * k)
        entries.append(TelemetryEntry(
            index=k + 1, line=0, start_ns=t_ns, end_ns=round((k + 1) * S / 30),
            datetime=start + dt.timedelta(microseconds=round(t_ns / 1000)),
            lat_deg=position[0], lon_deg=position[1], abs_alt_m=120.0 + 0.05 * k, camera=DAYLIGHT_CAMERA,
        ))
    path = tmp_path / "DJI_0001.SRT"
    write_srt(path, entries)
    back = load_srt(path)
    assert len(back) == 50
    assert "2 entries without a GPS position" in back.warnings[0]
    for a, b in zip(entries, back.entries):
        assert abs(a.start_ns - b.start_ns) <= 500_000 and abs(a.end_ns - b.end_ns) <= 500_000
        assert b.datetime == a.datetime.replace(microsecond=a.datetime.microsecond)
        if a.lat_deg is None:
            assert b.lat_deg is None and b.lon_deg is None
        else:
            assert abs(a.lat_deg - b.lat_deg) <= 5e-7 and abs(a.lon_deg - b.lon_deg) <= 5e-7
        assert abs(a.abs_alt_m - b.abs_alt_m) <= 5e-7
        assert b.camera == DAYLIGHT_CAMERA


def test_writer_refuses_entries_it_cannot_write_faithfully(tmp_path):
    entry = TelemetryEntry(index=1, line=0, start_ns=0, end_ns=33_000_000, lat_deg=1.0, lon_deg=2.0, abs_alt_m=3.0)
    with pytest.raises(ValueError, match="datetime"):
        write_srt(tmp_path / "x.SRT", [entry])


# Lines of the real variants, shuffled and mutated: the parser must fail only with DataFileError.
FRAGMENTS = [
    "1", "2", "17", "", "00:00:00,000 --> 00:00:00,040", "00:00:01,000 --> 00:00:00,500", "00:00:0x,000 --> 1",
    '<font size="36">FrameCnt : 1, DiffTime : 40ms', "2020-08-12 08:55:21,745,078", "2017.8.5 14:11:51", "2017.13.45 99:99:99",
    "[iso : 100] [shutter : 1/0] [fnum : 280] [ev : 0] [latitude : -34.869950] [longtitude : -57.823395] [altitude: 74.7] </font>",
    "[latitude: 91.5] [longitude: 500] [rel_alt: -2.400 abs_alt: 0.401]", "[latit", "HOME(149.0251,-20.2532) 2017.08.05 14:11:51",
    "GPS(149.0251,-20.2533,16) BAROMETER:1.9", "GPS(N/A,N/A,3) BAROMETER:0.0", "GPS(36.6146,-6.1120,0.0M) BAROMETER:0.3M",
    "ISO:100 Shutter:0 EV:-1/0 Fnum:F2.8", "F/5.6, SS 400, ISO 100, EV +0.7, GPS (-59.40, -34.65, 16), H 17.39m, F.PRY (1°, x, 3°)",
]


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.sampled_from(FRAGMENTS), st.text(max_size=40)), max_size=40))
def test_parser_raises_nothing_but_data_file_error_on_mangled_text(lines):
    try:
        tel = parse_srt("\n".join(lines), "fuzz.SRT")
    except DataFileError:
        return
    assert len(tel.entries) > 0 and all(isinstance(w, str) for w in tel.warnings)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400))
def test_loader_raises_nothing_but_data_file_error_on_random_bytes(tmp_path, data):
    path = tmp_path / "random.SRT"
    path.write_bytes(data)
    try:
        load_srt(path)
    except DataFileError:
        pass
