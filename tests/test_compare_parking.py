"""scripts/compare_parking.py --quick: both parking methods on one tiny simulated
flight through the real CLI, the Table 3.1 layout, the targets block, the plots,
and --resume reusing every step."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "compare_parking.py"


def _run(tmp_path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--quick", "--scratch", str(tmp_path / "scratch"),
                           "--out", str(tmp_path / "compare_parking.json"), *extra],
                          capture_output=True, text=True, timeout=300)


def test_quick_comparison_writes_table_targets_and_plots_then_resumes(tmp_path):
    first = _run(tmp_path)
    assert first.returncode == 0, first.stderr
    data = json.loads((tmp_path / "compare_parking.json").read_text())
    assert data["settings"]["quick"] is True and data["settings"]["width_px"] == 960
    assert data["git_commit"] and data["failures"] == []
    assert data["thesis_table_3_1_0_10m"] == {"mae_cm": 2.84, "mae_plus_1sigma_cm": 4.86, "rms_cm": 3.48,
                                              "are_pct": 0.61}
    for method in ("scale", "smoother"):
        pooled = data["pooled"][method]
        assert set(pooled["table"]) == {"0-2 m", "2-10 m", "0-10 m"}
        far = pooled["table"]["2-10 m"]
        assert far["n"] > 100 and 0 < far["rms_cm"] < 10 and far["mae_cm"] <= far["rms_cm"]
        assert far["mae_plus_1sigma_cm"] >= far["mae_cm"]
        assert 0.5 < pooled["recall"] <= 1.0 and pooled["precision_min"] > 0.9
        assert data["cases"]["hover_22m_s0"]["methods"][method]["estimates_from"] == method
    assert data["pooled"]["scale"]["calibration"] is None  # the scale method states no std
    calibration = data["pooled"]["smoother"]["calibration"]
    assert 0 < calibration["within_1sigma"] <= calibration["within_2sigma"] <= 1
    assert set(data["targets"]) == {"smoother_rms_0_10_le_2cm", "smoother_rms_le_half_scale",
                                    "smoother_are_0_10_le_0.3pct", "corner_recall_ge_95pct",
                                    "smoother_1sigma_in_60_76pct"}
    assert all(isinstance(t["met"], bool) for t in data["targets"].values())
    assert data["targets"]["smoother_rms_0_10_le_2cm"]["rms_cm"] == data["pooled"]["smoother"]["table"]["0-10 m"]["rms_cm"]
    for name in data["plots"]:
        assert (tmp_path / name).stat().st_size > 5000
    assert len(data["plots"]) == 3

    again = _run(tmp_path, "--resume")
    assert again.returncode == 0, again.stderr
    assert again.stderr.count("reused") == 3  # simulate and both park runs
    assert json.loads((tmp_path / "compare_parking.json").read_text())["pooled"] == data["pooled"]


def test_every_case_of_the_issue_17_lots_is_a_command_line_simulate_takes(tmp_path):
    import importlib.util

    from skygraph.cli import build_parser

    spec = importlib.util.spec_from_file_location("compare_parking_cases", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["compare_parking_cases"] = module
    spec.loader.exec_module(module)
    settings = module.Settings(960, 5.0, None)
    cases = module.FULL_CASES + module.KIND_CASES
    assert len({c.name for c in cases}) == len(cases)
    assert {c.lot for c in module.KIND_CASES} == {"open", "closed", "double", "angled"}
    assert any(c.reverse and c.mode == "follow_yaw" for c in module.KIND_CASES)
    for case in cases:
        args = build_parser("simulate").parse_args(settings.simulate_argv(case, tmp_path / case.name))
        # Unset options are None (the scenario's default applies): open, no reverse, no yaw.
        assert (args.lot or "open") == case.lot and bool(args.reverse) == case.reverse
        assert bool(args.follow) == (case.mode != "hover") and bool(args.follow_yaw) == (case.mode == "follow_yaw")
