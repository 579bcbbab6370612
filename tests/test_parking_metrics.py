"""Parking metrics (skygraph.estimation.parking.metrics) on arrays with known answers, and
`skygraph evaluate` on a parking truth directory from `skygraph simulate parking`."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from skygraph.estimation.parking.metrics import (
    DistanceTable, SpotTable, VehicleTable, VisibilityTable, distance_bin, distance_calibration, distance_table,
    evaluate_parking, match_corners, signed_error_profile, vehicle_metrics,
)
from skygraph.cli import main
from skygraph.outputs import read_csv, write_csv


def test_table_bins_by_true_distance_with_the_thesis_figures():
    errors = np.array([0.01, -0.02, 0.03, -0.04, 0.05, 0.5])
    true = np.array([1.0, 1.5, 2.0, 5.0, 9.99, 12.0])  # 2.0 belongs to 2-10 m; 12 m to no bin
    near, far, both = distance_table(errors, true)
    assert (near.n, far.n, both.n) == (2, 3, 5)
    assert near.mae_m == pytest.approx(0.015)
    # MAE + the sample standard deviation of |e|: |e| = 0.01, 0.02.
    assert near.mae_plus_1sigma_m == pytest.approx(0.015 + math.sqrt(((0.005**2) * 2) / 1))
    assert near.rms_m == pytest.approx(math.sqrt((0.01**2 + 0.02**2) / 2))
    assert near.are_pct == pytest.approx(100 * (0.01 / 1.0 + 0.02 / 1.5) / 2)
    assert far.mae_m == pytest.approx(0.04)
    assert far.mae_plus_1sigma_m == pytest.approx(0.04 + np.std([0.03, 0.04, 0.05], ddof=1))
    assert far.rms_m == pytest.approx(math.sqrt((0.03**2 + 0.04**2 + 0.05**2) / 3))
    assert far.are_pct == pytest.approx(100 * (0.03 / 2.0 + 0.04 / 5.0 + 0.05 / 9.99) / 3)
    assert far.mean_signed_m == pytest.approx(0.04 / 3)
    assert both.mae_m == pytest.approx(0.03) and both.max_abs_m == pytest.approx(0.05)
    assert math.isnan(near.within_1sigma)  # no std given


def test_empty_bin_is_nan_not_zero():
    b = distance_bin([0.01], [5.0], 0.0, 2.0)
    assert b.n == 0 and math.isnan(b.mae_m) and math.isnan(b.rms_m)
    assert b.to_dict()["mae_m"] is None


def test_calibration_counts_errors_inside_the_stated_sigma():
    c = distance_calibration([0.01, -0.03, 0.05, 0.2, 0.1], [0.02, 0.02, 0.02, np.nan, 0.0])
    assert c.n == 3  # no std, or a zero one: left out
    assert c.within_1sigma == pytest.approx(1 / 3)
    assert c.within_2sigma == pytest.approx(2 / 3)


def test_signed_error_profile_in_20_cm_bins():
    true = np.array([0.05, 0.15, 0.25, 1.01, 1.19])
    errors = np.array([0.01, 0.03, -0.02, 0.04, 0.00])
    bins = signed_error_profile(errors, true)
    assert [(b.lo_m, b.hi_m, b.n) for b in bins] == [(0.0, 0.2, 2), (0.2, 0.4, 1), (1.0, 1.2, 2)]
    assert bins[0].mean_m == pytest.approx(0.02)
    assert bins[0].std_m == pytest.approx(np.std([0.01, 0.03], ddof=1))
    assert math.isnan(bins[1].std_m)
    assert bins[2].rms_m == pytest.approx(math.sqrt(0.04**2 / 2))


def _lot_corners() -> np.ndarray:
    """Two rows of 2.5 m spots: inner corners of neighbours 0.11 m apart across a line."""
    corners = []
    for row_y, depth in ((3.5, 5.0), (-3.5, -5.0)):
        for i in range(-3, 4):
            x0, x1 = 2.5 * i + 0.055, 2.5 * (i + 1) - 0.055
            corners += [(x0, row_y), (x1, row_y), (x1, row_y + depth), (x0, row_y + depth)]
    return np.array(corners)


def test_hungarian_matching_survives_the_map_frames_yaw_error(rng):
    truth = _lot_corners()
    # The estimate's map frame is turned by 1.2 deg (the first car pose's yaw error):
    # a corner 10 m out moves 21 cm, past its neighbour 11 cm away.
    a = math.radians(1.2)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    order = rng.permutation(len(truth))[:-5]  # five corners never mapped
    estimate = truth[order] @ R.T + rng.normal(0.0, 0.01, (len(order), 2))
    estimate = np.vstack([estimate, [[30.0, 0.0], [0.0, 0.5]]])  # two false corners
    match = match_corners(estimate, truth, tolerance_m=0.05)
    assert len(match.estimate_index) == len(order)
    assert np.array_equal(match.truth_index[np.argsort(match.estimate_index)], order)
    assert math.degrees(math.atan2(match.map_R[1, 0], match.map_R[0, 0])) == pytest.approx(-1.2, abs=0.1)
    assert np.max(match.distance_m) < 0.05
    # Without the alignment the same tolerance finds only the corners near the origin.
    assert len(match_corners(estimate, truth, tolerance_m=0.05, align=False).estimate_index) < len(order) // 2


def test_recall_and_precision_per_frame_and_for_the_map():
    truth_xy = _lot_corners()[12:20]  # two spots, ids 1 and 2, within 10 m of the car
    truth = SpotTable(np.repeat([1, 2], 4), np.tile(np.arange(4), 2), truth_xy)
    # The tool maps spot 1 as its 40, spot 2 as its 41 but misses 41's corner 3,
    # and maps a false corner far away.
    est = SpotTable([40, 40, 40, 40, 41, 41, 41, 99], [0, 1, 2, 3, 0, 1, 2, 0],
                    np.vstack([truth_xy[:7] + 0.004, [[50.0, 50.0]]]))
    vehicle = VehicleTable([0, 1], [[0.0, 0.0], [1.0, 0.0]], [0.0, 0.0])
    # Truth: frame 0 sees all 8 corners, frame 1 sees spot 1's four.
    vis_rows = [(0, s, c, 1) for s in (1, 2) for c in range(4)] + [(1, s, c, int(s == 1)) for s in (1, 2) for c in range(4)]
    visibility = VisibilityTable(*np.array(vis_rows).T)
    # Rows: frame 0 gives 40's four, 41's three and the false one; frame 1 gives 40's corners 0, 1.
    rows = [(0, 40, c) for c in range(4)] + [(0, 41, c) for c in range(3)] + [(0, 99, 0), (1, 40, 0), (1, 40, 1)]
    frames, ids, corners = np.array(rows).T
    truth_of = {(40, c): c for c in range(4)} | {(41, c): 4 + c for c in range(3)}
    true = np.array([np.linalg.norm(truth_xy[truth_of[(i, c)]] - vehicle.xy[f]) if (i, c) in truth_of else 1.0
                     for f, i, c in rows])
    errors = np.linspace(-0.02, 0.02, len(rows))
    distances = DistanceTable(frames, ids, corners, true + errors, np.full(len(rows), 0.01))

    m = evaluate_parking(est, distances, truth, vehicle, visibility, tolerance_m=0.05)
    assert (m.map.n_estimated, m.map.n_matched, m.map.n_truth, m.map.n_recalled) == (8, 7, 8, 7)
    assert m.map.precision == pytest.approx(7 / 8) and m.map.recall == pytest.approx(7 / 8)
    assert m.map.error.max == pytest.approx(0.004 * math.sqrt(2), abs=1e-9)
    d = m.detection
    assert (d.truth_visible, d.recalled, d.rows, d.rows_matched) == (12, 9, 10, 9)
    assert d.recall == pytest.approx(9 / 12) and d.precision == pytest.approx(9 / 10)
    assert (m.rows_evaluated, m.rows_unmatched) == (9, 1)
    used = np.array([(i, c) in truth_of for _, i, c in rows])
    # Every distance is true + error once the false corner's row is left out.
    assert m.table[2].mae_m == pytest.approx(np.mean(np.abs(errors[used])))
    assert m.table[2].n == 9


def test_vehicle_yaw_error_wraps():
    truth = VehicleTable([0, 1, 2], [[0, 0], [1, 0], [2, 0]], [0.0, math.pi - 0.01, 0.0])
    est = VehicleTable([1, 2, 5], [[1, 0.03], [2, -0.04], [9, 9]], [-math.pi + 0.01, math.radians(1.0), 0.0])
    v = vehicle_metrics(est, truth)
    assert v.n == 2
    assert v.position.max == pytest.approx(0.04)
    # pi - 0.01 against -pi + 0.01 is 0.02 rad apart, not 2 pi - 0.02.
    assert v.yaw_deg.max == pytest.approx(math.degrees(0.02))
    assert v.yaw_deg.mean == pytest.approx((math.degrees(0.02) + 1.0) / 2)


# --------------------------------------------------------------------------------------
# The CLI on a simulated parking truth


@pytest.fixture(scope="module")
def parking_sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "park"
    done = subprocess.run([sys.executable, "-m", "skygraph", "simulate", "parking", "--width", "640",
                           "--frames", "10", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return out


def _write_estimate(sim, est, rng):
    """A park-like output from the truth: the tool's own spot ids, 1 cm map noise,
    distance rows with known errors for the corners visible in each frame."""
    spots = read_csv(sim / "truth" / "spots.csv", ("spot_id", "corner", "x", "y"))
    vehicle = read_csv(sim / "truth" / "vehicle.csv", ("t", "frame", "x", "y", "yaw"))
    visible = read_csv(sim / "truth" / "spot_visibility.csv", ("frame", "spot_id", "corner", "visible"))
    ids = sorted({int(s) for s in spots["spot_id"]})
    tool = {s: 900 - 7 * k for k, s in enumerate(rng.permutation(ids).tolist())}
    xy = {(int(s), int(c)): np.array([x, y]) for s, c, x, y in zip(spots["spot_id"], spots["corner"], spots["x"], spots["y"])}
    write_csv(est / "spots.csv", ("spot_id", "corner", "x", "y"),
              ((tool[s], c, *(p + rng.normal(0.0, 0.01, 2))) for (s, c), p in xy.items()))
    write_csv(est / "vehicle.csv", ("t", "frame", "x", "y", "yaw"),
              zip(vehicle["t"], vehicle["frame"].astype(int), vehicle["x"] + 0.02, vehicle["y"], vehicle["yaw"]))
    rows, errors, true = [], [], []
    for f, s, c, v in zip(visible["frame"].astype(int), visible["spot_id"].astype(int), visible["corner"].astype(int),
                          visible["visible"]):
        if not v:
            continue
        d = float(np.linalg.norm(xy[(s, c)] - [vehicle["x"][f], vehicle["y"][f]]))
        e = float(rng.normal(0.0, 0.03))
        rows.append((vehicle["t"][f], f, tool[s], c, d + e, 0.03))
        errors.append(e)
        true.append(d)
    write_csv(est / "distances.csv", ("t", "frame", "spot_id", "corner", "distance", "std"), rows)
    return np.array(errors), np.array(true)


@pytest.mark.slow
def test_evaluate_prints_table_3_1_beside_the_thesis(parking_sim, tmp_path, rng, capsys):
    est = tmp_path / "est"
    errors, true = _write_estimate(parking_sim, est, rng)
    assert main(["evaluate", "--estimate", str(est), "--truth", str(parking_sim)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    header = next(line for line in lines if line.startswith("distance"))
    assert header.split() == ["distance", "n", "MAE", "MAE+1sd", "RMS", "ARE%", "mean", "max", "1sig%", "2sig%"]
    thesis = next(line for line in lines if line.startswith("thesis 0-10 m"))
    assert thesis.split()[4:8] == ["2.84", "4.86", "3.48", "0.61"]
    row = next(line for line in lines if line.startswith("0-10 m"))
    near = true < 10.0
    assert row.split()[2] == str(int(near.sum()))
    assert float(row.split()[3]) == pytest.approx(100 * np.mean(np.abs(errors[near])), abs=0.006)

    metrics = json.loads((est / "metrics.json").read_text())
    assert metrics["scenario"] == "parking"
    table = {(b["lo_m"], b["hi_m"]): b for b in metrics["table"]}
    both = table[(0.0, 10.0)]
    assert both["n"] == near.sum()
    assert both["mae_m"] == pytest.approx(np.mean(np.abs(errors[near])), abs=2e-6)
    assert both["rms_m"] == pytest.approx(np.sqrt(np.mean(errors[near] ** 2)), abs=2e-6)
    assert both["mae_plus_1sigma_m"] == pytest.approx(
        np.mean(np.abs(errors[near])) + np.std(np.abs(errors[near]), ddof=1), abs=2e-6)
    assert both["are_pct"] == pytest.approx(100 * np.mean(np.abs(errors[near]) / true[near]), abs=1e-3)
    assert metrics["calibration"]["within_1sigma"] == pytest.approx(0.683, abs=0.06)
    assert metrics["thesis_table_3_1"]["mae_m"] == 0.0284
    assert metrics["detection"]["recall"] == 1.0 and metrics["detection"]["precision"] == 1.0
    assert metrics["map"]["precision"] == 1.0 and metrics["map"]["recall"] == 1.0
    assert metrics["map"]["error"]["rms"] == pytest.approx(0.01 * math.sqrt(2), rel=0.3)
    assert metrics["vehicle"]["position"]["max"] == pytest.approx(0.02, abs=1e-5)
    assert metrics["camera"] is None
    assert sum(b["n"] for b in metrics["profile"]) == len(errors)


@pytest.mark.slow
def test_evaluate_parking_needs_the_park_outputs(parking_sim, tmp_path):
    est = tmp_path / "est"
    est.mkdir()
    write_csv(est / "spots.csv", ("spot_id", "corner", "x", "y"), [(1, 0, 0.0, 0.0)])
    done = subprocess.run([sys.executable, "-m", "skygraph", "evaluate", "--estimate", str(est), "--truth",
                           str(parking_sim)], capture_output=True, text=True)
    assert done.returncode == 2
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("skygraph: error: ") and "distances.csv" in last and "parking truth" in last


@pytest.mark.slow
def test_evaluate_parking_refuses_a_bad_corner_index(parking_sim, tmp_path, rng):
    est = tmp_path / "est"
    _write_estimate(parking_sim, est, rng)
    table = read_csv(est / "spots.csv", ("spot_id", "corner", "x", "y"))
    write_csv(est / "spots.csv", ("spot_id", "corner", "x", "y"),
              ((int(s), 7 if i == 2 else int(c), x, y) for i, (s, c, x, y) in
               enumerate(zip(table["spot_id"], table["corner"], table["x"], table["y"]))))
    done = subprocess.run([sys.executable, "-m", "skygraph", "evaluate", "--estimate", str(est), "--truth",
                           str(parking_sim)], capture_output=True, text=True)
    assert done.returncode == 2
    assert "spots.csv: column corner: expected integers 0..3, got 7.0 on line 4" in done.stderr.strip().splitlines()[-1]
