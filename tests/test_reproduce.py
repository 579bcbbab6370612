"""scripts/reproduce_paving.py and scripts/reproduce_parking.py: each --quick run end to end on
tiny rendered flights, and the pieces that decide what the experiments compare (which markers a
reduced site keeps, the one-line and two-axes layouts, the fits) on known numbers."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skygraph.frontend.types import FeatureMarker, Site
from skygraph.config import feature_spread

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


paving = _load("reproduce_paving")
parking = _load("reproduce_parking")


def paper_site(rng: np.random.Generator, count: int = 10) -> Site:
    """The paper's layout: one 0.5 m marker every 5 m, alternately beside the north and south edges
    of an 8 m road, surveyed with 5 cm noise."""
    markers = tuple(FeatureMarker(10 + k, np.array([5.0 * k, 4.9 if k % 2 == 0 else -4.9, 0.0])
                                  + rng.normal(0, 0.05, 3), 0.05) for k in range(count))
    return Site(dictionary="DICT_6X6_250", marker_size_m=0.5, feature_markers=markers, targets=())


# ---------------------------------------------------------------------------
# paving: the layouts and fits


def test_reduced_sites_keep_both_road_ends_and_spread_evenly(rng):
    site = paper_site(rng)
    x = {m.marker_id: m.site_t_marker[0] for m in site.feature_markers}
    for count in range(10, 3, -1):
        ids = paving.spread_subset(site, count)
        assert len(ids) == count
        assert {10, 19} <= set(ids)  # the whole section stays covered: markers go from along it, not an end
        gaps = np.diff(sorted(x[i] for i in ids))
        assert gaps.max() <= 2 * (45.0 / (count - 1)) + 0.2
    assert paving.spread_subset(site, 4) == (10, 13, 16, 19)


def test_one_axis_layout_is_collinear_and_two_axes_layout_is_not(rng):
    site = paper_site(rng)
    one, two = paving.axes_layouts(site)
    by_id = {m.marker_id: m for m in site.feature_markers}

    def sub(ids):
        return Site(site.dictionary, site.marker_size_m, tuple(by_id[i] for i in ids), ())

    major_one, minor_one = feature_spread(sub(one.marker_ids))
    major_two, minor_two = feature_spread(sub(two.marker_ids))
    assert len(one.marker_ids) == len(two.marker_ids) == 5
    assert minor_one < 0.1 and minor_two > 3.0  # one side of the road against both sides
    assert major_two == pytest.approx(major_one, rel=0.25)  # the same length of road


def test_update_rate_line_fit_recovers_a_known_line(rng):
    s_m = np.linspace(2e-4, 1e-3, 8)
    rate = 25.0 - 9000.0 * s_m
    fit = paving.fit_line(s_m, rate)
    assert fit["slope"] == pytest.approx(-9000.0) and fit["intercept"] == pytest.approx(25.0)
    assert fit["r2"] == pytest.approx(1.0)
    noisy = paving.fit_line(s_m, rate + rng.normal(0, 1.0, s_m.size))
    assert noisy["r2"] < 1.0
    assert paving.fit_line([1e-4, 1e-4, 1e-4], [25.0, 24.0, 20.0]) is None  # one S_m: no line


def test_altitudes_run_in_an_order_that_spans_the_range_early():
    order = paving.spread_order([13.0, 15.0, 17.0, 19.0, 21.0, 23.0, 25.0, 27.0], first=[27.0, 13.0])
    assert order[:3] == [27.0, 13.0, 19.0] or order[:3] == [27.0, 13.0, 21.0]
    assert sorted(order) == [13.0, 15.0, 17.0, 19.0, 21.0, 23.0, 25.0, 27.0]


# ---------------------------------------------------------------------------
# parking: the thesis's compensation and profiles


def _rows(true_m, error_m):
    n = len(true_m)
    return parking.cp.Rows(np.asarray(error_m, float), np.asarray(true_m, float), np.full(n, np.nan),
                           np.zeros(n, dtype=bool))


def test_linear_compensation_is_fitted_on_the_other_flights(rng):
    """A scale error of 1 % of the distance plus 2 cm, the same on every flight: the line fitted on
    the other flights removes it; a flight is never corrected with its own errors."""
    flights = []
    for k in range(3):
        d = rng.uniform(0.5, 10.0, 400)
        e = 0.01 * d + 0.02 + rng.normal(0, 0.005, d.size)
        flights.append(parking.FlightRows(f"case{k}", "hover", {"scale": _rows(d, e)}))
    corrected, fits = parking.compensated(flights)
    assert set(corrected) == {"case0", "case1", "case2"}
    for case, fit in fits.items():
        assert fit["fitted_on"] == "other flights"
        assert fit["k"] == pytest.approx(0.01, abs=1e-3) and fit["c_m"] == pytest.approx(0.02, abs=3e-3)
    residual = np.concatenate([r.error_m for r in corrected.values()])
    assert abs(residual.mean()) < 1e-3 and residual.std() == pytest.approx(0.005, rel=0.15)
    # A flight whose error differs from the others is left with the difference, not fitted away.
    odd = parking.FlightRows("odd", "hover", {"scale": _rows(np.linspace(1, 9, 50), np.full(50, 0.10))})
    corrected, _ = parking.compensated(flights + [odd])
    assert np.mean(corrected["odd"].error_m) > 0.02


def test_profile_bins_are_20_cm_over_0_to_10_m():
    rows = _rows([0.05, 0.15, 0.25, 9.95, 12.0], [0.01, 0.03, -0.02, 0.05, 1.0])
    bins = parking.profile(rows)
    assert len(bins) == 50 and bins[0]["lo_m"] == 0.0 and bins[-1]["hi_m"] == pytest.approx(10.0)
    assert bins[0]["n"] == 2 and bins[0]["mean_cm"] == pytest.approx(2.0)
    assert bins[1]["n"] == 1 and bins[1]["mean_cm"] == pytest.approx(-2.0)
    assert sum(b["n"] for b in bins) == 4  # 12 m is beyond the thesis's range


# ---------------------------------------------------------------------------
# the --quick runs


@pytest.mark.slow
def test_paving_quick_run_writes_each_part_with_the_paper_numbers_null(tmp_path):
    out = tmp_path / "paving.json"
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce_paving.py"), "--quick",
                           "--scratch", str(tmp_path / "scratch"), "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["paper"]["table_1"] is None and "not found" in data["paper"]["note"]
    row = data["table_1"]["hover"][0]
    assert row["altitude_m"] == 13.0 and 1e-4 < row["S_m"] < 1e-2
    pnp = row["methods"]["pnp"]
    assert pnp["p50"] <= pnp["p75"] <= pnp["p95"]
    # Most frames: which of the 15 frames decode four feature markers and the roller's at
    # 640 px is the encoder's rounding (all 15 with Debian's x264 veryfast, 12 with its slow
    # preset, 13 with OpenCV's mp4v).
    assert 0.75 * 25.0 <= pnp["update_rate_hz"] <= 25.0
    # The paper's z = 0 plane puts the 1.1 m high target marker off by its parallax: worse than height-correct.
    assert row["methods"]["pnp_paper"]["p50"] > 2 * pnp["p50"]
    density = data["density"]["hover"]["rows"]
    assert [r["markers"] for r in density] == [10, 6]
    full, control = density[0]["methods"]["pnp"], density[0]["methods"]["pnp_true_survey"]
    # Without survey error the same detections place the target several times better.
    assert control["p50"] < 0.5 * full["p50"]
    assert set(data["advice"]["two_axes_vs_one"]["hover"]["pnp"]) >= {"one_axis", "two_axis"}
    for name in data["plots"].values():
        assert (tmp_path / name).stat().st_size > 10_000


@pytest.mark.slow
def test_parking_quick_run_fits_the_law_and_tables_both_methods(tmp_path):
    out = tmp_path / "parking.json"
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce_parking.py"), "--quick",
                           "--scratch", str(tmp_path / "scratch"), "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=400)
    assert done.returncode == 0, done.stderr[-2000:]
    data = json.loads(out.read_text())
    law = data["eq_3_1"]
    assert law["samples"] == 3
    # Our simulated camera is a pinhole with distortion undone: b = 1 and a = 4 s f within a few per cent.
    assert law["above_marker"]["b"] == pytest.approx(1.0, abs=0.03)
    assert law["above_marker"]["a"] == pytest.approx(law["pinhole_a"], rel=0.05)
    assert data["thesis"]["eq_3_1"] == {"a": 6978.9, "b": 1.012, "r2": 0.992}
    table = data["table_3_1"]
    assert table["thesis_0_10m"]["rms_cm"] == 3.48
    for name in ("scale", "scale_compensated", "smoother"):
        near = table[name]["0-10 m"]
        assert near["n"] > 20 and 0 < near["rms_cm"] < 20
    fit = next(iter(data["compensation_fits"].values()))
    assert fit["fitted_on"].startswith("this flight")  # one flight: said to be in-sample
    assert data["figures_3_3_to_3_7"]["scale_compensated"]["trend"]["slope_cm_per_m"] == pytest.approx(0, abs=1e-6)
    assert data["table_3_2"]["rows"] and data["table_3_2"]["thesis_note"]
    for name in data["plots"].values():
        assert (tmp_path / name).stat().st_size > 10_000
