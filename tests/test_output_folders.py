"""`skygraph track` never writes over what it reads or what another run made: an --out
holding a rover log or a flight's truth is refused, a second run into a folder in use
is refused, target names whose files would collide are refused, and a rerun leaves no
file of the run before it for `evaluate` to score."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import yaml

from skygraph.cli import main
from skygraph.rundir import RunFolder, listed_files


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("folders") / "flight"
    assert main(["simulate", "paving", "--out", str(out), "--frames", "6", "--width", "640", "--altitude", "13",
                 "--seed", "5", "--gps", "csv", "--gps-rate", "25"]) == 0
    return out


def _track(flight: Path, out: Path, *extra: str, site: Path | None = None) -> list[str]:
    return ["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site",
            str(site or flight / "site.yaml"), "--out", str(out), "--no-report", "--method", "pnp", *extra]


def _digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _last_line(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_an_out_holding_the_rover_log_is_refused_and_the_log_kept(flight, tmp_path, capsys):
    folder = tmp_path / "D"
    folder.mkdir()
    rover = folder / "roller1.csv"
    shutil.copy(flight / "gps" / "roller1.csv", rover)
    before = _digests(folder)
    assert main(_track(flight, folder, "--method", "smoother", "--gps", f"roller1={rover}",
                       "--video-start", "2024-06-12T09:30:00.387Z")) == 2
    assert _last_line(capsys).startswith(f"skygraph: error: {folder}: holds the GPS log of roller1 (--gps)")
    assert _digests(folder) == before


@pytest.mark.parametrize("inside", ["truth", "."])
def test_an_out_in_the_simulated_flight_is_refused_and_the_truth_kept(flight, inside, capsys):
    before = _digests(flight)
    assert main(_track(flight, flight / inside)) == 2
    assert _last_line(capsys).startswith(f"skygraph: error: {flight / inside}: holds ")
    assert _digests(flight) == before


def test_a_second_run_into_a_folder_in_use_is_refused_naming_the_first(flight, tmp_path, capsys):
    out = tmp_path / "run"
    with RunFolder(out, "track"):
        assert main(_track(flight, out)) == 2
    assert "another skygraph run is writing here (pid" in _last_line(capsys)


@pytest.mark.parametrize("names, clash", [(["roller1_passes"], "reserved"), (["features"], "reserved"),
                                           (["Summary"], "reserved"), (["paver", "paver_speed"], "would be")])
def test_target_names_whose_files_would_collide_are_refused(flight, tmp_path, names, clash, capsys):
    site = yaml.safe_load((flight / "site.yaml").read_text())
    template = site["targets"][0]
    site["targets"] = [{**template, "name": name, "marker_id": template["marker_id"] + i} for i, name in
                       enumerate(names)]
    if names == ["roller1_passes"]:  # beside roller1 itself: its pass grid would be this target's CSV
        site["targets"].insert(0, {**template, "marker_id": template["marker_id"] + 5})
        clash = "would be"
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(site))
    assert main(_track(flight, tmp_path / "run", site=path)) == 2
    line = _last_line(capsys)
    assert line.startswith(f"skygraph: error: {path}: targets[") and clash in line
    assert not (tmp_path / "run").exists()


def test_a_rerun_after_a_target_was_renamed_leaves_no_file_of_the_old_name_to_evaluate(flight, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(_track(flight, out)) == 0
    assert main(["evaluate", "--estimate", str(out), "--truth", str(flight)]) == 0
    assert (out / "roller1.csv").is_file() and (out / "metrics.json").is_file()
    site = yaml.safe_load((flight / "site.yaml").read_text())
    site["targets"][0]["name"] = "paver1"
    renamed = tmp_path / "site.yaml"
    renamed.write_text(yaml.safe_dump(site))
    assert main(_track(flight, out, site=renamed)) == 0
    assert not any(out.glob("roller1*")) and not (out / "metrics.json").exists()
    assert "paver1.csv" in listed_files(out) and "roller1.csv" not in listed_files(out)
    capsys.readouterr()
    (out / "roller1.csv").write_text((flight / "truth" / "roller1.csv").read_text())  # a stray copy, not the run's
    assert main(["evaluate", "--estimate", str(out), "--truth", str(flight)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert "roller1" not in metrics.get("targets", {})
