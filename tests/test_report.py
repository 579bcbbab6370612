"""report.html: written by track, self-contained, with its sections, read from files only, shown by Chromium."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from skygraph.frontend.types import FeatureMarker, Site, Target
from skygraph.cli import main
from skygraph.outputs import write_camera_csv, write_csv, write_json, write_target_csv
from skygraph.report.track import write_comparison, write_report

SECTION_IDS = ("overview", "site-map", "accuracy", "paving-qc")


@pytest.fixture(scope="module")
def flight(hover_flight, tmp_path_factory) -> dict[str, Path]:
    """tests/conftest.py's hover flight, tracked by pnp (with its report) and filter + RTS (without)."""
    root = tmp_path_factory.mktemp("report")
    common = [str(hover_flight / "video.mp4"), "--camera", str(hover_flight / "camera.yaml"),
              "--site", str(hover_flight / "site.yaml")]
    assert main(["track", *common, "--method", "pnp", "--out", str(root / "pnp")]) == 0
    assert main(["track", *common, "--method", "filter", "--rts", "--no-report", "--out", str(root / "rts")]) == 0
    return {"root": root, "flight": hover_flight, "pnp": root / "pnp", "rts": root / "rts"}


def _sections(html: str) -> list[str]:
    return re.findall(r'<section id="([a-z-]+)"', html)


def assert_self_contained(html: str) -> None:
    """Nothing the page would fetch: every src is a data: URI, no link, no script, no URL."""
    assert "http://" not in html and "https://" not in html
    sources = re.findall(r'\bsrc\s*=\s*["\']?([^"\' >]+)', html)
    assert sources, "expected embedded figures"
    assert all(s.startswith("data:image/png;base64,") for s in sources), [s[:40] for s in sources]
    assert "<script" not in html.lower() and "<link" not in html.lower() and "url(" not in html.lower()


@pytest.mark.slow
def test_track_writes_a_self_contained_report_with_its_sections(flight):
    html = (flight["pnp"] / "report.html").read_text(encoding="utf-8")
    assert_self_contained(html)
    assert _sections(html) == ["overview", "site-map", "paving-qc"]  # no truth: no accuracy section
    assert "roller1" in html and "pass-count map" in html and "speed profile" in html
    assert html.count("<img ") >= 4
    summary = json.loads((flight["pnp"] / "summary.json").read_text())
    assert f"{summary['frames_read']} video frames" in html


@pytest.mark.slow
def test_no_report_skips_the_page_but_not_the_qc_files(flight):
    assert not (flight["rts"] / "report.html").exists()
    qc = json.loads((flight["rts"] / "qc.json").read_text())
    assert qc["targets"]["roller1"]["passes"]["file"] == "roller1_passes.csv"
    assert (flight["rts"] / "roller1_passes.csv").is_file() and (flight["rts"] / "roller1_speed.csv").is_file()


@pytest.mark.slow
def test_report_command_adds_the_truth_and_the_compared_runs(flight, tmp_path):
    out = tmp_path / "both.html"
    assert main(["report", str(flight["pnp"]), "--truth", str(flight["flight"]),
                 "--compare", f"smoothed={flight['rts']}", "--out", str(out)]) == 0
    html = out.read_text(encoding="utf-8")
    assert_self_contained(html)
    assert _sections(html) == list(SECTION_IDS)
    assert "roller1 error CDF" in html and "roller1 error over time" in html
    assert "50 / 75 / 95 %" in html or "50, 75 and 95 %" in html
    assert "roller1 uncertainty calibration" in html  # the filter states a 1-sigma, pnp does not
    assert "smoothed" in html and "cells as true %" in html
    assert re.search(r"Quality-control products from the <b>(pnp|smoothed)</b> estimates \(the most accurate", html)
    assert not (flight["pnp"] / "metrics.json").exists()  # the report evaluates in memory, writes nothing else


@pytest.mark.slow
def test_report_finds_the_truth_through_metrics_json_and_the_site_through_summary(flight, tmp_path):
    run = tmp_path / "pnp"
    shutil.copytree(flight["pnp"], run)
    assert main(["evaluate", "--estimate", str(run), "--truth", str(flight["flight"])]) == 0
    (run / "report.html").unlink()
    assert main(["report", str(run)]) == 0
    html = (run / "report.html").read_text(encoding="utf-8")
    assert "accuracy" in _sections(html)
    metrics = json.loads((run / "metrics.json").read_text())
    p95_cm = 100 * metrics["targets"]["roller1"]["horizontal"]["p95"]
    assert f"{p95_cm:.1f} cm" in html  # the same number as skygraph evaluate's


@pytest.mark.slow
def test_estimated_feature_positions_are_tabled_beside_the_survey(flight, tmp_path):
    run = tmp_path / "pnp"
    shutil.copytree(flight["pnp"], run)
    from skygraph.config import load_site

    site = load_site(flight["flight"] / "site.yaml")
    first = site.feature_markers[0]
    moved = first.site_t_marker + np.array([0.03, 0.04, 0.0])  # 5 cm from its survey
    write_csv(run / "features.csv", ("marker_id", "x", "y", "z"), [(first.marker_id, *moved)])
    html = (write_report(run, site)).read_text(encoding="utf-8")
    assert "pnp − surveyed cm" in html
    row = re.search(rf"<tr><td>{first.marker_id}</td>(.*?)</tr>", html).group(1)
    assert row.rstrip().endswith('<td class="num">5.0</td>')


def _empty_run(directory: Path, site: Site) -> None:
    write_camera_csv(directory / "camera.csv", np.zeros(0), np.zeros(0, dtype=int), np.zeros((0, 4, 4)))
    for target in site.targets:
        write_target_csv(directory / f"{target.name}.csv", [], [], np.zeros((0, 3)), np.zeros((0, 3)))
    write_json(directory / "summary.json", {
        "method": "pnp", "estimates_from": "pnp", "plane_z0": False, "frames_read": 8, "frame_rate_hz": 25.0,
        "frames_with_camera": 0, "frames_with_estimate": {t.name: 0 for t in site.targets},
        "update_rate_hz": {"camera": 0.0, **{t.name: 0.0 for t in site.targets}},
        "missing": {"camera": {"2 feature markers in view, need 4": 8}}, "wall_time_s": 0.1})


def test_a_run_without_a_single_estimate_still_reports_why(tmp_path):
    site = Site("DICT_6X6_250", 0.5, (FeatureMarker(10, (0.0, 5.0, 0.0)), FeatureMarker(11, (10.0, -5.0, 0.0))),
                (Target("roller1", 0, 1.1, 0.5, "roller"),))
    _empty_run(tmp_path, site)
    html = write_report(tmp_path, site).read_text(encoding="utf-8")
    assert_self_contained(html)
    assert _sections(html) == ["overview", "site-map", "paving-qc"]
    assert "2 feature markers in view, need 4" in html
    assert "0 estimates of roller1: too few for speed, stops or passes" in html


@pytest.mark.slow
def test_comparison_needs_distinct_labels(flight, tmp_path):
    from skygraph.config import load_site
    from skygraph.errors import InputError

    site = load_site(flight["flight"] / "site.yaml")
    with pytest.raises(InputError, match="one label per run"):
        write_report(flight["pnp"], site, extra_runs={"pnp": flight["rts"]}, path=tmp_path / "r.html")
    path = write_comparison(tmp_path / "c.html", site, {"a": flight["pnp"], "b": flight["rts"]})
    assert "a (" in path.read_text(encoding="utf-8")


def test_report_errors_are_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("skygraph: error: ")
    (tmp_path / "run").mkdir()
    assert main(["report", str(tmp_path / "run"), "--site", str(tmp_path / "site.yaml")]) == 2
    assert "site.yaml: no such file" in capsys.readouterr().err.splitlines()[-1]
    assert main(["report", str(tmp_path / "run"), "--compare", "nolabel"]) == 2
    assert "expected LABEL=DIR" in capsys.readouterr().err.splitlines()[-1]


# ---------------------------------------------------------------------------
# in a browser


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("chromium is not installed (setup.sh installs Debian's: apt-get install -y chromium)")


def _render(page: Path, screenshot: Path, profile: Path, height: int = 2000) -> list[str]:
    """Chromium's console lines while it renders `page` to `screenshot`."""
    command = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
               "--enable-logging=stderr", "--v=0", "--hide-scrollbars", f"--screenshot={screenshot}",
               f"--window-size=1280,{height}", page.resolve().as_uri()]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    try:
        _, err = process.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)  # chromium's own helpers, started in its new session
        process.communicate()
        pytest.fail("chromium did not finish rendering within 120 s")
    assert process.returncode == 0, err[-2000:]
    return [line for line in err.splitlines() if "CONSOLE" in line or "Uncaught" in line]


@pytest.mark.slow
def test_chromium_console_check_catches_a_script_error(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text("<html><body><p>x</p><script>no_such_function();</script></body></html>")
    console = _render(page, tmp_path / "broken.png", tmp_path / "profile", 300)
    assert any("Uncaught ReferenceError" in line for line in console)


@pytest.mark.slow
def test_report_renders_in_headless_chromium_without_console_errors(flight, tmp_path):
    from matplotlib.image import imread

    page = tmp_path / "report.html"
    assert main(["report", str(flight["pnp"]), "--truth", str(flight["flight"]), "--out", str(page)]) == 0
    shot = tmp_path / "report.png"
    assert _render(page, shot, tmp_path / "profile") == []
    pixels = imread(shot)[..., :3]
    assert pixels.shape[:2] == (2000, 1280)
    grey = pixels.mean(axis=2)
    assert grey.std() > 0.05  # not a blank page
    assert np.mean(grey < 0.9) > 0.05  # ink: text, tiles, figures
