"""Paving QC: pass counts of a simulated roller against its true passes, speed, stops, the QC files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from skygraph.datasets.paving import PavingConfig, simulate_paving
from skygraph.estimation.qc import (
    PassMap, PassOptions, StopOptions, compare_pass_maps, distance_m, find_stops, pass_count_map, speed_profile,
    split_passes,
)
from skygraph.frontend.types import FeatureMarker, Site, Target
from skygraph.errors import InputError
from skygraph.outputs import read_csv, write_target_csv
from skygraph.paving.qc import DEFAULT_WORKING_WIDTH_M, read_pass_map, write_qc

FPS = 25.0
FRAME_S = 1 / FPS
WIDTH_M = 2.0


@pytest.fixture(scope="module")
def roller():
    """A minute of the simulated roller working back and forth over 10 m passes in lanes."""
    flight = simulate_paving(PavingConfig(frames=1500, width_px=320, pass_length_m=10.0))
    truth = flight.targets[0]
    assert truth.working_width_m == WIDTH_M
    return flight.t_s, truth.site_t_target[:, :2].copy(), truth.path.pattern


def _crossings(t, xy, x_cell):
    """Times and y of every crossing of the line x = x_cell by the trajectory (linear between samples)."""
    d = xy[:, 0] - x_cell
    idx = np.flatnonzero(np.sign(d[:-1]) * np.sign(d[1:]) < 0)
    w = d[idx] / (d[idx] - d[idx + 1])
    return t[idx] + w * (t[idx + 1] - t[idx]), xy[idx, 1] + w * (xy[idx + 1, 1] - xy[idx, 1])


def _arrivals(pattern, t):
    """Flight times at which the roller comes to rest at the end of a pass."""
    _, _, pass_s = pattern.profile
    period = pass_s + pattern.dwell_s
    k = np.arange(-1, int((t[-1] + pattern.time_offset_s) / period) + 2)
    arrivals = k * period + pass_s - pattern.time_offset_s
    return arrivals[(arrivals > t[0]) & (arrivals < t[-1])]


def test_every_cell_counts_the_true_traversals_over_it(roller):
    t, xy, pattern = roller
    pass_map = pass_count_map(t, xy, WIDTH_M)
    # Where every pass holds its lane (past the 60 % of a forward pass that moves across),
    # a cell's count is the number of times the roller's path crosses its column within
    # half a drum width of its centre. Cells within 5 cm of a swath edge are ambiguous.
    x_steady = (pattern.x_start_m + 0.6 * pattern.length_m + 0.3, pattern.x_end_m - 0.3)
    X, Y = pass_map.centres()
    checked, seen_counts = 0, set()
    for col in range(pass_map.shape[1]):
        x_cell = X[0, col]
        if not x_steady[0] <= x_cell <= x_steady[1]:
            continue
        _, y_cross = _crossings(t, xy, x_cell)
        for row in range(pass_map.shape[0]):
            offset = np.abs(y_cross - Y[row, col])
            if np.any(np.abs(offset - WIDTH_M / 2) < 0.05):
                continue
            expected = int(np.sum(offset < WIDTH_M / 2))
            assert pass_map.counts[row, col] == expected, (x_cell, Y[row, col])
            checked += 1
            seen_counts.add(expected)
    assert checked > 200
    assert {2, 4} <= seen_counts  # a lane both ways; where two lanes overlap, both ways in each
    assert pass_map.count_at(x_steady[0], 3.5) == 0  # the lanes not reached in this minute


def test_passes_end_where_the_roller_comes_to_rest_to_reverse(roller):
    t, xy, pattern = roller
    passes = split_passes(t, xy)
    arrivals = _arrivals(pattern, t)
    assert len(passes) == len(arrivals) + 1
    for before, after in zip(passes[:-1], passes[1:]):
        assert before.last == after.first  # the turning point belongs to both
    ends = np.array([p.end_s for p in passes[:-1]])
    np.testing.assert_allclose(ends, arrivals, atol=FRAME_S + 1e-9)
    headings = np.degrees([p.heading_rad for p in passes])
    assert np.all(np.abs(np.diff(np.cos(np.radians(headings)))) > 1.8)  # east, west, east, ...


def test_pass_map_is_robust_to_centimetre_noise_and_the_dwell_at_each_end(roller, rng):
    t, xy, _ = roller
    clean = pass_count_map(t, xy, WIDTH_M)
    noisy = pass_count_map(t, xy + rng.normal(0.0, 0.02, xy.shape), WIDTH_M)
    assert len(noisy.passes) == len(clean.passes)
    agreement = compare_pass_maps(noisy, clean)
    assert agreement.exact > 0.9  # the rest are cells whose centres lie within noise of a swath edge
    assert agreement.within_one > 0.99


def _straight(t_s, speed_mps, x0=0.0, y=0.0):
    return np.column_stack([x0 + speed_mps * (t_s - t_s[0]), np.full(len(t_s), y)])


def test_back_and_forth_counts_each_traversal_and_standing_still_adds_none(rng):
    dt = FRAME_S
    east = _straight(np.arange(0, 10, dt), 1.0)                     # 0 -> 10 m
    stand = np.repeat(east[-1:], int(8 / dt), axis=0)               # 8 s at rest over x = 10
    west = _straight(np.arange(0, 6, dt), -1.0, x0=10.0)            # 10 -> 4 m
    east2 = _straight(np.arange(0, 6, dt), 1.0, x0=4.0)             # 4 -> 10 m
    xy = np.vstack([east, stand, west, east2])
    xy = xy + rng.normal(0.0, 0.005, xy.shape)
    t = np.arange(len(xy)) * dt
    pass_map = pass_count_map(t, xy, WIDTH_M)
    assert len(pass_map.passes) == 3
    assert pass_map.count_at(2.0, 0.0) == 1                         # rolled once, going east
    assert pass_map.count_at(7.0, 0.3) == 3                         # east, west, east again
    assert pass_map.count_at(7.0, 1.2) == 0                         # beyond half the drum width
    assert pass_map.count_at(9.9, -0.5) == 3                        # the 8 s standstill counted no extra pass
    assert pass_map.area_by_count_m2()[3] == pytest.approx(6.0 * WIDTH_M, rel=0.08)


def test_a_gap_in_the_trajectory_sweeps_nothing():
    t = np.concatenate([np.arange(0, 4, FRAME_S), np.arange(9, 13, FRAME_S)])  # 5 s without an estimate
    xy = _straight(t, 1.0)
    pass_map = pass_count_map(t, xy, WIDTH_M, PassOptions(max_gap_s=2.0))
    assert pass_map.count_at(2.0, 0.0) == 1 and pass_map.count_at(11.0, 0.0) == 1
    assert pass_map.count_at(6.5, 0.0) == 0
    assert len(pass_map.passes) == 2  # nothing is known of the 5 s between
    np.testing.assert_allclose(speed_profile(t, xy).speed_mps, 1.0, atol=1e-9)


def _paver(stops_s, duration_s, speed_mps=4 / 60, noise_m=0.0, rng=None, slowing_s=0.0):
    """A paver crawling along a 40 m radius curve, standing still over the given [start, end) spans."""
    t = np.arange(int(round(duration_s * FPS))) / FPS
    speed = np.full(len(t), speed_mps)
    for start, end in stops_s:
        speed[(t >= start - 1e-9) & (t < end - 1e-9)] = 0.0
    if slowing_s:
        k = int(round(slowing_s * FPS))
        speed = np.convolve(np.pad(speed, k, mode="edge"), np.ones(k) / k, mode="same")[k:-k]
    s = np.concatenate([[0.0], np.cumsum(speed[:-1]) / FPS])
    xy = np.column_stack([40 * np.sin(s / 40), 40 * (1 - np.cos(s / 40))])
    if noise_m:
        xy = xy + rng.normal(0.0, noise_m, xy.shape)
    return t, xy


def test_paver_stops_start_and_end_within_one_frame(rng):
    truth = [(20.0, 32.0), (60.52, 85.0)]
    t, xy = _paver([*truth, (100.0, 101.5)], 130.0, noise_m=0.005, rng=rng)
    stops = find_stops(t, xy)
    assert len(stops) == 2  # the 1.5 s pause is shorter than a stop
    for stop, (start, end) in zip(stops, truth):
        assert abs(stop.start_s - start) <= FRAME_S + 1e-9
        assert abs(stop.end_s - end) <= FRAME_S + 1e-9
        assert abs(stop.duration_s - (end - start)) <= 2 * FRAME_S + 1e-9
        assert not stop.open_start and not stop.open_end
        at_rest = xy[(t >= start + 0.5) & (t <= end - 0.5)].mean(axis=0)
        assert math.hypot(stop.x_m - at_rest[0], stop.y_m - at_rest[1]) < 0.01


def test_a_stop_under_way_when_the_video_starts_is_flagged_open():
    t, xy = _paver([(0.0, 10.0)], 30.0)
    (stop,) = find_stops(t, xy)
    assert stop.open_start and stop.start_s == 0.0
    assert abs(stop.end_s - 10.0) <= FRAME_S + 1e-9


def test_a_gradual_halt_ends_inside_the_slowing_down():
    # Speed falls linearly from cruise to zero over 2 s centred on 20 s (and rises again around 40 s).
    t, xy = _paver([(20.0, 40.0)], 60.0, slowing_s=2.0)
    (stop,) = find_stops(t, xy)
    assert 19.0 <= stop.start_s <= 21.0 + FRAME_S
    assert 39.0 - FRAME_S <= stop.end_s <= 41.0


def test_speed_profile_is_in_metres_per_minute_and_distance_adds_up(rng):
    t, xy = _paver([], 60.0, speed_mps=5 / 60, noise_m=0.005, rng=rng)
    profile = speed_profile(t, xy, window_s=2.0)
    speed = profile.speed_m_per_min
    assert np.all(np.isfinite(speed))
    assert np.median(speed) == pytest.approx(5.0, abs=0.05)
    assert distance_m(profile, 2.0) == pytest.approx(5 / 60 * t[-1], rel=0.02)
    assert find_stops(t, xy) == ()


def test_options_refuse_nonsense():
    with pytest.raises(ValueError, match="cell_m"):
        PassOptions(cell_m=0)
    with pytest.raises(ValueError, match="min_stop_s"):
        StopOptions(min_stop_s=-1)
    with pytest.raises(ValueError, match="strictly increasing"):
        speed_profile([0.0, 0.0, 1.0], np.zeros((3, 2)))


# ---------------------------------------------------------------------------
# the files


def _site(targets) -> Site:
    features = (FeatureMarker(10, (0.0, 5.0, 0.0)), FeatureMarker(11, (10.0, -5.0, 0.0)))
    return Site("DICT_6X6_250", 0.5, features, tuple(targets))


def test_write_qc_writes_the_pass_grid_speed_series_and_qc_json(tmp_path):
    t = np.arange(0, 30, FRAME_S)
    xy = np.vstack([_straight(t[:250], 1.0), _straight(t[250:], -1.0, x0=10.0)])[:len(t)]
    xy[500:] = xy[499]  # parks for the last 10 s
    write_target_csv(tmp_path / "roller1.csv", t, np.arange(len(t)), np.column_stack([xy, np.full(len(t), 1.1)]),
                     np.full((len(t), 3), np.nan))
    write_target_csv(tmp_path / "truck.csv", t, np.arange(len(t)), np.column_stack([xy, np.zeros(len(t))]),
                     np.full((len(t), 3), np.nan))
    site = _site([Target("roller1", 0, 1.1, 0.5, "roller"), Target("truck", 1, 2.0, 0.5, "vehicle")])
    results = write_qc(tmp_path, site)

    record = json.loads((tmp_path / "qc.json").read_text())
    roller = record["targets"]["roller1"]
    assert roller["passes"]["working_width_m"] == DEFAULT_WORKING_WIDTH_M
    assert roller["passes"]["working_width_source"] == "default"
    assert roller["passes"]["count"] == 2
    assert [s["start_frame"] for s in roller["stops"]] == [pytest.approx(499, abs=1)]
    assert roller["stops"][0]["open_end"] is True
    assert roller["distance_m"] == pytest.approx(20.0, rel=0.05)  # the abrupt reversal is smoothed over 2 s
    assert "passes" not in record["targets"]["truck"]  # a vehicle with no working_width gets no map
    assert not (tmp_path / "truck_passes.csv").exists()

    grid = read_pass_map(tmp_path / "roller1_passes.csv")
    written = results[0].pass_map
    assert isinstance(grid, PassMap)
    np.testing.assert_array_equal(grid.counts, written.counts)
    assert grid.x0_m == pytest.approx(written.x0_m) and grid.cell_m == pytest.approx(written.cell_m)
    speed = read_csv(tmp_path / "roller1_speed.csv", ("t", "frame", "speed_m_per_min"))
    assert len(speed) == len(t) and np.nanmedian(speed["speed_m_per_min"][:200]) == pytest.approx(60.0, rel=0.02)


def test_working_width_from_site_yaml_is_used_and_said(tmp_path):
    t = np.arange(0, 8, FRAME_S)
    xyz = np.column_stack([_straight(t, 0.1), np.ones(len(t))])
    write_target_csv(tmp_path / "paver1.csv", t, np.arange(len(t)), xyz, np.full((len(t), 3), np.nan))
    write_qc(tmp_path, _site([Target("paver1", 0, 1.0, 0.5, "paver", working_width_m=4.5)]))
    passes = json.loads((tmp_path / "qc.json").read_text())["targets"]["paver1"]["passes"]
    assert passes["working_width_m"] == 4.5 and passes["working_width_source"] == "site.yaml"
    grid = read_pass_map(tmp_path / "paver1_passes.csv")
    assert grid.count_at(0.4, 2.1) == 1 and grid.count_at(0.4, 2.4) == 0


def test_a_trajectory_going_back_in_time_names_its_file(tmp_path):
    t = np.array([0.0, 0.04, 0.04, 0.12])
    write_target_csv(tmp_path / "roller1.csv", t, [0, 1, 2, 3], np.zeros((4, 3)), np.full((4, 3), np.nan))
    with pytest.raises(InputError, match="roller1.csv.*strictly increasing"):
        write_qc(tmp_path, _site([Target("roller1", 0, 1.1, 0.5, "roller")]))
