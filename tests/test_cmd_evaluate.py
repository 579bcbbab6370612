"""`skygraph evaluate` on CSVs written in tmp_path with the contract's writers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skygraph.cli import main
from skygraph.outputs import write_camera_csv, write_csv, write_target_csv

FPS = 25.0
N = 200


def _nadir_poses(n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    poses[:, :3, 3] = np.column_stack([np.linspace(0, 10, n), np.zeros(n), np.full(n, 20.0)])
    return poses


@pytest.fixture
def flight(tmp_path, rng):
    """A simulate-like truth dir and a track-like estimate dir with known errors."""
    frames = np.arange(N)
    t = frames / FPS
    truth_xyz = np.column_stack([0.05 * frames, np.ones(N), np.full(N, 1.1)])
    sim, est = tmp_path / "sim", tmp_path / "est"
    write_target_csv(sim / "truth" / "roller1.csv", t, frames, truth_xyz)
    write_camera_csv(sim / "truth" / "camera.csv", t, frames, _nadir_poses(N))

    seen = frames[frames % 2 == 0]  # every other frame: coverage 50 %, 12.5 Hz
    std = np.full((len(seen), 3), 0.02)
    error = rng.normal(0.0, 0.02, (len(seen), 3))
    write_target_csv(est / "roller1.csv", t[seen], seen, truth_xyz[seen] + error, std)
    poses = _nadir_poses(N)[seen]
    poses[:, :3, 3] += [0.03, 0.0, 0.04]  # 5 cm
    poses[:, :3, :3] = poses[:, :3, :3] @ Rotation.from_euler("y", 0.2, degrees=True).as_matrix()
    write_camera_csv(est / "camera.csv", t[seen], seen, poses)
    return sim, est, error


@pytest.mark.parametrize("truth_arg", ["sim", "sim/truth"])
def test_evaluate_prints_table_and_writes_metrics(flight, tmp_path, capsys, truth_arg):
    sim, est, error = flight
    assert main(["evaluate", "--estimate", str(est), "--truth", str(tmp_path / truth_arg)]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("target"))
    row = next(line for line in out.splitlines() if line.startswith("roller1"))
    assert header.split() == ["target", "n", "cover%", "p50", "p75", "p95", "rms", "max", "3D-rms", "1sig%", "2sig%"]
    assert row.split()[1:3] == ["100", "50.0"]
    assert len(header) == len(row)  # aligned columns

    metrics = json.loads((est / "metrics.json").read_text())
    roller = metrics["targets"]["roller1"]
    assert roller["n_estimated"] == 100 and roller["coverage"] == pytest.approx(0.5)
    assert roller["update_rate_hz"] == pytest.approx(12.5)
    assert roller["horizontal"]["rms"] == pytest.approx(float(np.sqrt(np.mean(np.sum(error[:, :2] ** 2, axis=1)))), abs=1e-5)
    assert roller["calibration"]["axis_within_1sigma"] == pytest.approx(0.683, abs=0.08)
    camera = metrics["camera"]
    assert camera["position_3d"]["max"] == pytest.approx(0.05, abs=1e-5)
    assert camera["rotation_deg"]["p50"] == pytest.approx(0.2, abs=1e-4)
    assert camera["coverage"] == pytest.approx(0.5)


def test_evaluate_uses_truth_visibility_for_coverage(tmp_path):
    frames = np.arange(10)
    visible = (frames < 4).astype(int)
    write_csv(tmp_path / "truth" / "r.csv", ("t", "frame", "x", "y", "z", "visible"),
              [(f / FPS, f, 0.0, 0.0, 1.0, v) for f, v in zip(frames, visible)])
    write_target_csv(tmp_path / "est" / "r.csv", frames[:2] / FPS, frames[:2], np.zeros((2, 3)) + [0, 0, 1.0],
                     np.full((2, 3), np.nan))
    assert main(["evaluate", "--estimate", str(tmp_path / "est"), "--truth", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "est" / "metrics.json").read_text())
    assert metrics["targets"]["r"]["coverage"] == pytest.approx(0.5)  # 2 of the 4 frames in view
    assert metrics["targets"]["r"]["calibration"]["n"] == 0  # empty std cells: no calibration
    assert metrics["camera"] is None


def test_evaluate_missing_directory_is_a_one_line_error(flight, tmp_path, capsys):
    sim, est, _ = flight
    assert main(["evaluate", "--estimate", str(tmp_path / "nope"), "--truth", str(sim)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"skygraph: error: {tmp_path / 'nope'}: no such directory"
    assert main(["evaluate", "--estimate", str(est), "--truth", str(tmp_path / "nosim")]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith("nosim: no such directory")


def test_evaluate_with_nothing_in_common_says_what_each_side_has(tmp_path, capsys):
    write_target_csv(tmp_path / "truth" / "roller1.csv", [0.0], [0], [[0, 0, 1.0]])
    write_target_csv(tmp_path / "est" / "paver.csv", [0.0], [0], [[0, 0, 1.0]], [[0.1, 0.1, 0.1]])
    assert main(["evaluate", "--estimate", str(tmp_path / "est"), "--truth", str(tmp_path)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("skygraph: error: ") and "estimate has paver; truth has roller1" in last


def test_evaluate_malformed_truth_csv_names_the_file(flight, capsys):
    sim, est, _ = flight
    (sim / "truth" / "roller1.csv").write_text("t,frame,x,y\n0,0,1,2\n")
    assert main(["evaluate", "--estimate", str(est), "--truth", str(sim)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "roller1.csv: missing column(s) z" in last


def test_run_evaluate_writes_the_metrics_the_command_writes(flight, tmp_path, capsys):
    from skygraph.evaluate import EvaluateRequest, format_table, run_evaluate

    sim, est, _ = flight
    assert main(["evaluate", "--estimate", str(est), "--truth", str(sim)]) == 0
    printed, written = capsys.readouterr().out, (est / "metrics.json").read_bytes()
    (est / "metrics.json").unlink()
    outcome = run_evaluate(EvaluateRequest(estimate=str(est), truth=str(sim)))
    assert outcome.metrics == est / "metrics.json" and outcome.metrics.read_bytes() == written
    assert format_table(outcome.evaluation) + "\n" == printed
