"""A rendered paving flight through the whole CLI: simulate, track, evaluate, demo.

The per-frame PnP method must recover the roller's marker within a few
centimetres; the paving paper's ground-plane intersection (`--plane-z0`) must
show its height error, which grows with the marker's height and its offset
from the nadir point (h * d / (H - h) for a camera at H).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from skygraph.cli import main
from skygraph.outputs import read_camera_csv, read_csv, read_target_csv

pytestmark = pytest.mark.slow

FRAMES = 12


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("flight")
    code = main(["simulate", "paving", "--out", str(out), "--seed", "3", "--frames", str(FRAMES),
                 "--width", "960", "--altitude", "18"])
    assert code == 0
    return out


def track(flight, out, *extra):
    return main(["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"),
                 "--site", str(flight / "site.yaml"), "--out", str(out), *extra])


def horizontal_errors(flight, estimate_dir, target="roller1"):
    estimate = read_csv(estimate_dir / f"{target}.csv", ["frame", "x", "y"])
    truth = read_target_csv(flight / "truth" / f"{target}.csv")
    by_frame = {int(f): (x, y) for f, x, y in zip(truth["frame"], truth["x"], truth["y"])}
    return np.array([np.hypot(x - by_frame[int(f)][0], y - by_frame[int(f)][1])
                     for f, x, y in zip(estimate["frame"], estimate["x"], estimate["y"])])


def test_simulated_flight_follows_the_contract(flight):
    for name in ("video.mp4", "camera.yaml", "site.yaml", "truth/roller1.csv", "truth/camera.csv", "truth/site_true.yaml"):
        assert (flight / name).is_file(), name
    t, frames, site_T_cam = read_camera_csv(flight / "truth" / "camera.csv")
    assert frames.tolist() == list(range(FRAMES))
    np.testing.assert_allclose(t, frames / 25.0)
    # A nadir camera 18 m up: its optical axis (third column) points down.
    assert np.all(site_T_cam[:, 2, 2] < -0.99)
    assert np.allclose(site_T_cam[:, 2, 3], 18.0, atol=0.5)


def test_pnp_recovers_the_raised_target_within_centimetres(flight, tmp_path):
    assert track(flight, tmp_path / "pnp", "--method", "pnp") == 0
    errors = horizontal_errors(flight, tmp_path / "pnp")
    assert len(errors) >= FRAMES - 2
    assert np.percentile(errors, 95) < 0.06
    summary = json.loads((tmp_path / "pnp" / "summary.json").read_text())
    assert summary["frames_read"] == FRAMES and summary["method"] == "pnp"


def test_plane_z0_shows_the_papers_height_error(flight, tmp_path):
    assert track(flight, tmp_path / "z0", "--method", "pnp", "--plane-z0") == 0
    assert track(flight, tmp_path / "h", "--method", "pnp") == 0
    z0 = horizontal_errors(flight, tmp_path / "z0")
    height_correct = horizontal_errors(flight, tmp_path / "h")
    # The roller's marker is 1.10 m up; a few metres off nadir at 18 m that is a
    # decimetre-scale error, far above the height-correct method's.
    assert np.median(z0) > 0.08
    assert np.median(z0) > 3 * np.median(height_correct)
    estimate = read_csv(tmp_path / "z0" / "roller1.csv", ["z"])
    assert np.allclose(estimate["z"], 0.0)


def test_evaluate_writes_metrics_for_the_run(flight, tmp_path):
    assert track(flight, tmp_path / "pnp", "--method", "pnp") == 0
    assert main(["evaluate", "--estimate", str(tmp_path / "pnp"), "--truth", str(flight)]) == 0
    metrics = json.loads((tmp_path / "pnp" / "metrics.json").read_text())
    roller = metrics["targets"]["roller1"]
    assert roller["coverage"] > 0.8
    assert roller["horizontal"]["p95"] < 0.06


def test_demo_runs_end_to_end(tmp_path):
    result = subprocess.run([sys.executable, "-m", "skygraph", "demo", "--out", str(tmp_path / "demo"),
                             "--frames", "8", "--width", "640"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "comparison" in result.stdout
    for method in ("pnp", "pnp_paper", "filter", "filter_rts", "smoother"):
        assert (tmp_path / "demo" / method / "metrics.json").is_file()
