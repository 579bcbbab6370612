"""Merging the spot maps of several flights over one lot (skygraph.estimation.parking.merge,
`skygraph merge`): registration across the lot's lattice, id reconciliation,
the joint refinement, and the CLI on two rendered flights with different starts."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from skygraph.datasets.parking import ParkingConfig, simulate_parking
from skygraph.estimation.parking.merge import MergeOptions, SpotMap, apply, fit_rigid_2d, merge_spot_maps, planar


@pytest.fixture(scope="module")
def lot():
    """The truth corners of a simulated lot (spots x 4 x 2, metres) and its spot ids."""
    flight = simulate_parking(ParkingConfig(width_px=960, frames=2))
    return flight.spot_corners_map, flight.spot_ids


def _map(name, corners, spots, ids, T, rng, sigma_m=0.004, drop=0.1):
    """The lot's corners of `spots` as a flight would map them: in its own frame
    (map = T^-1 lot), its own ids, noise, some corners missing."""
    inverse = np.linalg.inv(T)
    rows = []
    for i in spots:
        for c in range(4):
            if rng.random() >= drop:
                rows.append((ids[i], c, *apply(inverse, corners[i, c] + rng.normal(0, sigma_m, 2)),
                             rng.integers(3, 40)))
    rows = np.array(rows)
    return SpotMap(name, rows[:, 0], rows[:, 1], rows[:, 2:4], rows[:, 4])


@pytest.mark.slow
def test_two_maps_with_another_start_merge_into_the_first_frame(lot, rng):
    corners, truth_ids = lot
    n = len(truth_ids)
    ids_a = {i: 100 + 3 * k for k, i in enumerate(rng.permutation(n))}
    ids_b = {i: 7 + k for k, i in enumerate(rng.permutation(n))}
    # Flight b started 4.3 m along, 1.2 m across and turned 160 degrees: the car
    # came the other way down the aisle.
    T_b = planar(4.3, -1.2, math.radians(160.0))
    # a: the first row; b: all of it and three spots of the facing row. (A lattice
    # looks alike shifted by a spot, and two facing rows after a half turn: where
    # that overlaps nearly as much as the truth, the merge says so,
    # test_a_half_turn_of_a_symmetric_lot_is_reported_ambiguous.)
    rows = n // 2
    a = _map("a", corners, range(rows), ids_a, np.eye(3), rng, drop=0.0)
    b = _map("b", corners, [*range(rows), *range(rows, rows + 3)], ids_b, T_b, rng)
    merged = merge_spot_maps([a, b])
    assert [x.merged for x in merged.alignments] == [True, True]
    align = merged.alignments[1]
    np.testing.assert_allclose([align.x_m, align.y_m], [4.3, -1.2], atol=0.01)
    assert abs(math.degrees(align.yaw_rad) - 160.0) < 0.2
    assert align.rms_m < 0.01
    # Every spot one merged id; a's ids kept; b's spots in both maps took a's id.
    truth_of = {}
    for s, c, p in zip(merged.spot_id, merged.corner, merged.xy):
        d = np.linalg.norm(corners[:, int(c)] - p, axis=1)
        assert d.min() < 0.02, (s, c, d.min())  # the merged corner against the truth (4 mm noise), a's frame
        truth_of.setdefault(int(s), set()).add(int(np.argmin(d)))
    assert all(len(v) == 1 for v in truth_of.values())
    assert len(truth_of) == rows + 3
    assert not align.ambiguous, (align.coarse_corners, align.runner_up_corners)
    for i in range(n):
        if ids_b[i] in align.id_map and np.any(a.spot_id == ids_a[i]):
            assert align.id_map[ids_b[i]] == ids_a[i]
    # Spots only b saw: new ids above a's.
    only_b = {align.id_map[ids_b[i]] for i in range(rows, rows + 3) if ids_b[i] in align.id_map}
    assert len(only_b) == 3 and min(only_b) > a.spot_id.max()
    both = merged.maps_seen >= 2
    assert both.sum() > 0.5 * len(merged)
    # Averaging two flights: the corners both saw sit closer to the truth than either flight's.
    error = np.array([np.min(np.linalg.norm(corners[:, int(c)] - p, axis=1))
                      for c, p in zip(merged.corner[both], merged.xy[both])])
    assert np.sqrt(np.mean(error ** 2)) < 0.0055  # one map's: 5.7 mm (4 mm per axis)


def test_a_lattice_shift_does_not_win_over_the_true_overlap(lot, rng):
    """Spots are alike: one spot width off still pairs most corners; the true pose pairs more."""
    corners, truth_ids = lot
    n = len(truth_ids)
    ids = {i: i for i in range(n)}
    T_b = planar(-2.5, 0.0, 0.0)  # exactly one spot width (the default 2.5 m lattice) along the row
    a = _map("a", corners, range(n), ids, np.eye(3), rng, drop=0.0)
    b = _map("b", corners, range(n), {i: 50 + i for i in range(n)}, T_b, rng, drop=0.0)
    merged = merge_spot_maps([a, b])
    align = merged.alignments[1]
    np.testing.assert_allclose([align.x_m, align.y_m], [-2.5, 0.0], atol=0.01)
    assert len(set(merged.spot_id.tolist())) == n


def test_a_map_that_fits_several_places_along_the_row_is_reported_ambiguous(lot, rng):
    """Corners alone cannot tell a spot not seen from a spot not there: six spots of a
    row of eight pair as well one spot either way."""
    corners, truth_ids = lot
    rows = len(truth_ids) // 2
    ids = {i: i for i in range(len(truth_ids))}
    a = _map("a", corners, range(rows), ids, np.eye(3), rng, drop=0.0)
    b = _map("b", corners, range(1, rows - 1), ids, planar(1.0, 2.0, 0.3), rng, drop=0.0)
    align = merge_spot_maps([a, b]).alignments[1]
    assert align.ambiguous, (align.coarse_corners, align.runner_up_corners)
    assert align.runner_up_corners == align.coarse_corners == 4 * (rows - 2)


def test_a_map_of_another_lot_is_left_out_with_a_reason(lot, rng):
    corners, truth_ids = lot
    a = _map("a", corners, range(4), {i: i for i in range(len(truth_ids))}, np.eye(3), rng)
    far = SpotMap("far", [1, 1], [0, 1], [[500.0, 0.0], [502.3, 0.0]], [5, 5])
    merged = merge_spot_maps([a, far], MergeOptions())
    assert [x.merged for x in merged.alignments] == [True, False]
    assert "overlap" in merged.alignments[1].reason
    assert len(merged) == len(a)


def _cli(*args, timeout=400):
    return subprocess.run([sys.executable, "-m", "skygraph", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_merge_cli_on_two_rendered_flights_with_different_starts(tmp_path):
    from skygraph.outputs import read_csv
    from skygraph.parking.simulate import write_parking

    flights = []
    for name, approach in (("a", None), ("b", 7.0)):
        flight = simulate_parking(ParkingConfig(width_px=960, fps=5.0, frames=8, approach_m=approach))
        write_parking(flight, tmp_path / name)
        result = _cli("park", str(tmp_path / name / "video.mp4"), "--camera", str(tmp_path / name / "camera.yaml"),
                      "--vehicle", str(tmp_path / name / "vehicle.yaml"), "--log-image-rate", "0",
                      "--out", str(tmp_path / f"park_{name}"))
        assert result.returncode == 0, result.stderr
        flights.append(flight)
    a, b = flights
    # The same painted lot (a spot's place is its row and index), each flight's map frame
    # at its own start: the true pose of b's frame in a's from the spots both flights hold.
    place = [{(s.row, s.index): s.spot_id for s in f.lot.spots} for f in flights]
    common = sorted(set(place[0]) & set(place[1]))
    assert len(common) >= 8

    def corners_of(flight, ids):
        index = {int(s): i for i, s in enumerate(flight.spot_ids)}
        return np.concatenate([flight.spot_corners_map[index[ids[k]]] for k in common])

    truth_T = fit_rigid_2d(corners_of(b, place[1]), corners_of(a, place[0]))
    assert np.hypot(*truth_T[:2, 2]) > 2.0  # the starts differ by metres

    # Corners alone: two facing rows look alike after a half turn, and this overlap
    # pairs about as many corners either way (measured: 38 at the half turn, 36 at
    # the truth), so the merge says it is ambiguous.
    result = _cli("merge", str(tmp_path / "park_a"), str(tmp_path / "park_b" / "spots.csv"),
                  "--out", str(tmp_path / "blind"))
    assert result.returncode == 0, result.stderr
    blind = json.loads((tmp_path / "blind" / "merge.json").read_text())["maps"][1]
    truth_yaw_deg = math.degrees(math.atan2(truth_T[1, 0], truth_T[0, 0]))
    right = abs(blind["yaw_deg"] - truth_yaw_deg) < 1 and np.hypot(blind["x_m"] - truth_T[0, 2],
                                                                    blind["y_m"] - truth_T[1, 2]) < 0.1
    assert right or (blind["ambiguous"] and "registration ambiguous" in result.stderr)
    # A rough hint (1 m and 10 degrees off, as from GNSS) settles it.
    hint = f"{truth_T[0, 2] + 0.8:.2f},{truth_T[1, 2] - 0.6:.2f},{truth_yaw_deg + 10:.1f}"
    result = _cli("merge", str(tmp_path / "park_a"), str(tmp_path / "park_b" / "spots.csv"), f"--hint={hint}",
                  "--out", str(tmp_path / "merged"))
    assert result.returncode == 0, result.stderr
    assert "merged 2 of 2 maps" in result.stderr
    record = json.loads((tmp_path / "merged" / "merge.json").read_text())
    b_record = record["maps"][1]
    assert b_record["merged"] and b_record["common_corners"] >= 20
    # Registration: b's frame where the truth has it (a lattice step would be 2.5 m off).
    np.testing.assert_allclose([b_record["x_m"], b_record["y_m"]], truth_T[:2, 2], atol=0.05)
    assert abs(b_record["yaw_deg"] - math.degrees(math.atan2(truth_T[1, 0], truth_T[0, 0]))) < 0.3
    # The merged corners against the truth in a's frame (a's spots, and b's carried over).
    table = read_csv(tmp_path / "merged" / "spots.csv", ("spot_id", "corner", "x", "y", "frames_seen", "maps_seen"))
    truth_xy = np.concatenate([a.spot_corners_map.reshape(-1, 2), apply(truth_T, b.spot_corners_map.reshape(-1, 2))])
    truth_corner = np.concatenate([np.tile(np.arange(4), len(a.spot_ids)), np.tile(np.arange(4), len(b.spot_ids))])
    errors = np.array([np.min(np.linalg.norm(truth_xy[truth_corner == c] - (x, y), axis=1))
                       for c, x, y in zip(table["corner"], table["x"], table["y"])])
    assert np.mean(errors < 0.1) > 0.95
    assert np.sqrt(np.mean(errors[errors < 0.1] ** 2)) < 0.04  # the scale method's maps: ~2.5 cm each
    assert np.sum(table["maps_seen"] == 2) >= 20
    # One id per place on the lot.
    ids_at: dict[tuple, set] = {}
    for s, c, x, y in zip(table["spot_id"], table["corner"], table["x"], table["y"]):
        k = int(np.argmin(np.where(truth_corner == c, np.linalg.norm(truth_xy - (x, y), axis=1), np.inf)))
        ids_at.setdefault(tuple(np.round(truth_xy[k], 1)), set()).add(int(s))
    assert all(len(v) == 1 for v in ids_at.values())


@pytest.mark.slow
def test_merge_refuses_a_single_map(tmp_path):
    (tmp_path / "spots.csv").write_text("spot_id,corner,x,y\n1,0,0.0,0.0\n")
    result = _cli("merge", str(tmp_path / "spots.csv"), "--out", str(tmp_path / "m"))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].startswith("skygraph: error:")
    assert "at least two maps" in result.stderr


# ---------------------------------------------------------------------------
# the pipeline API: MergeRequest -> run_merge -> MergeOutcome


@pytest.mark.parametrize("fields, line", [
    ({"maps": ("a",)}, "a: expected at least two maps to merge"),
    ({"gate_m": 0.0}, "--gate: expected a distance > 0 metres, got 0.0"),
    ({"hints": ((0.0, 0.0, 0.0), None)}, "--hint: expected at most one per map after the first (1), got 2"),
])
def test_a_bad_merge_request_raises_the_commands_one_line_error(tmp_path, fields, line):
    from skygraph.errors import InputError
    from skygraph.parking.merge import MergeRequest

    with pytest.raises(InputError) as raised:
        MergeRequest(**{"maps": ("a", "b"), "out": tmp_path / "m", **fields})
    assert str(raised.value) == line


def _write_spots(path, spot_map: SpotMap) -> None:
    path.mkdir(parents=True)
    rows = [f"{int(s)},{int(c)},{float(x)!r},{float(y)!r},{int(f)}"
            for s, c, (x, y), f in zip(spot_map.spot_id, spot_map.corner, spot_map.xy, spot_map.frames_seen)]
    (path / "spots.csv").write_text("spot_id,corner,x,y,frames_seen\n" + "\n".join(rows) + "\n")


@pytest.mark.slow
def test_run_merge_writes_what_the_command_writes(lot, rng, tmp_path):
    from skygraph.parking.merge import MergeRequest, run_merge

    corners, truth_ids = lot
    rows = len(truth_ids) // 2
    ids = {i: i for i in range(len(truth_ids))}
    _write_spots(tmp_path / "a", _map("a", corners, range(rows), ids, np.eye(3), rng, drop=0.0))
    _write_spots(tmp_path / "b", _map("b", corners, range(rows + 2), ids, planar(1.5, -0.5, 0.2), rng))
    result = _cli("merge", str(tmp_path / "a"), str(tmp_path / "b"), "--hint=1.5,-0.5,11", "--out",
                  str(tmp_path / "cli"))
    assert result.returncode == 0, result.stderr
    outcome = run_merge(MergeRequest(maps=(tmp_path / "a", tmp_path / "b"), out=tmp_path / "api",
                                     hints=((1.5, -0.5, 11.0),)))
    assert outcome.maps_merged == 2 and f"merged 2 of 2 maps: {len(set(outcome.merged.spot_id.tolist()))} spots" \
        in result.stderr
    assert [p.name for p in outcome.written] == ["spots.csv", "merge.json"]
    for name in ("spots.csv", "merge.json"):
        assert (tmp_path / "api" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes(), name
