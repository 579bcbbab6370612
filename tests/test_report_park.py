"""report.html of `skygraph park` on a small simulated parking flight: written by
park, self-contained, its sections with and without a truth, its Table 3.1 the
numbers of `skygraph evaluate`, and shown by headless Chromium."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from skygraph.cli import main
from skygraph.errors import InputError
from skygraph.outputs import read_csv, write_csv
from skygraph.report.park import write_park_report
from skygraph.report.park_data import load_parking_run

FRAMES = 6


@pytest.fixture(scope="module")
def park(parking_flight, parked) -> dict[str, Path]:
    """tests/conftest.py's parking flight (FRAMES frames) and its smoother run, report.html included."""
    return {"flight": parking_flight, "out": parked["smoother"]}


def _sections(html: str) -> list[str]:
    return re.findall(r'<section id="([a-z0-9-]+)"', html)


def _self_contained(html: str) -> None:
    assert "http://" not in html and "https://" not in html
    sources = re.findall(r'\bsrc\s*=\s*["\']?([^"\' >]+)', html)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in html.lower() and "<link" not in html.lower()


@pytest.mark.slow
def test_park_writes_its_report_with_the_lot_map_and_distances(park):
    html = (park["out"] / "report.html").read_text(encoding="utf-8")
    _self_contained(html)
    # No truth yet: no Table 3.1; the smoother states a sigma, shown against the distance.
    assert _sections(html) == ["overview", "lot-map", "distances", "uncertainty"]
    assert html.count("<img ") == 3
    run = load_parking_run(park["out"])
    summary = json.loads((park["out"] / "summary.json").read_text())
    assert run.vehicle is not None and len(run.vehicle_path.frame) == FRAMES
    assert f"{summary['frames_read']}" in html and f"{len(run.spots.ids)}" in html
    spot = re.search(r"inner corner of spot (\d+)", html)
    assert spot and int(spot.group(1)) in run.spots.ids
    assert "Bands: the method&#x27;s 1-sigma" in html or "Bands: the method's 1-sigma" in html


@pytest.mark.slow
def test_with_the_truth_the_report_holds_table_3_1_as_evaluate_computes_it(park, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(park["out"], out)
    assert main(["evaluate", "--estimate", str(out), "--truth", str(park["flight"])]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    page = write_park_report(out)  # the truth found through metrics.json
    html = page.read_text(encoding="utf-8")
    _self_contained(html)
    assert _sections(html) == ["overview", "lot-map", "distances", "table-3-1", "uncertainty"]
    whole = next(b for b in metrics["table"] if b["lo_m"] == 0 and b["hi_m"] == 10)
    row = re.search(r"<td>0–10 m</td>(.*?)</tr>", html).group(1)
    cells = re.findall(r'<td class="num">([^<]*)</td>', row)
    assert cells[:4] == [str(whole["n"]), f"{100 * whole['mae_m']:.2f}", f"{100 * whole['mae_plus_1sigma_m']:.2f}",
                         f"{100 * whole['rms_m']:.2f}"]
    assert "thesis 0–10 m" in html and "2.84" in html  # the thesis's MAE beside ours
    # The figures' rows join the truth as evaluate does: the same MAE from them.
    run = load_parking_run(out)
    e = run.distances.error_m
    usable = np.isfinite(e) & (run.distances.true_m < 10)
    assert usable.sum() == whole["n"] > 0
    assert math.isclose(float(np.mean(np.abs(e[usable]))), whole["mae_m"], rel_tol=1e-9)
    assert "within 1σ" in html and "Uncertainty calibration" in html
    assert f"{100 * metrics['calibration']['within_1sigma']:.1f} %" in html


@pytest.mark.slow
def test_a_method_without_sigma_says_so_instead_of_a_calibration(park, tmp_path):
    out = tmp_path / "nosigma"
    shutil.copytree(park["out"], out)
    table = read_csv(out / "distances.csv", ("t", "frame", "spot_id", "corner", "distance", "std", "seen"))
    write_csv(out / "distances.csv", ("t", "frame", "spot_id", "corner", "distance", "std", "seen"),
              zip(table["t"], table["frame"].astype(int), table["spot_id"].astype(int), table["corner"].astype(int),
                  table["distance"], [float("nan")] * len(table), table["seen"].astype(int)))
    html = write_park_report(out, truth_dir=park["flight"]).read_text(encoding="utf-8")
    assert "states no 1-sigma" in html and "No band" in html
    assert "nothing to calibrate" in html
    assert "table-3-1" in _sections(html)


def test_a_directory_that_is_not_a_park_output_is_one_error(tmp_path):
    with pytest.raises(InputError, match="expected the output directory of skygraph park, it has no spots.csv"):
        write_park_report(tmp_path)


# ---------------------------------------------------------------------------
# in a browser


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("chromium is not installed (setup.sh installs Debian's: apt-get install -y chromium)")


def _render(page: Path, screenshot: Path, profile: Path, height: int) -> list[str]:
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
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        pytest.fail("chromium did not finish rendering within 120 s")
    assert process.returncode == 0, err[-2000:]
    return [line for line in err.splitlines() if "CONSOLE" in line or "Uncaught" in line]


@pytest.mark.slow
def test_park_report_renders_in_headless_chromium_with_its_plots(park, tmp_path):
    from matplotlib.image import imread

    page = write_park_report(park["out"], truth_dir=park["flight"], path=tmp_path / "report.html")
    shot = tmp_path / "report.png"
    assert _render(page, shot, tmp_path / "profile", 3000) == []
    pixels = imread(shot)[..., :3]
    assert pixels.shape[:2] == (3000, 1280)
    grey = pixels.mean(axis=2)
    assert grey.std() > 0.05 and np.mean(grey < 0.9) > 0.05  # not blank: text, tiles, figures
    # The plots' colours are on the page: the spots' blue and the car's orange.
    rgb = (pixels * 255).round().astype(int)
    blue = np.all(np.abs(rgb - [0x1f, 0x77, 0xb4]) < 12, axis=2)
    orange = np.all(np.abs(rgb - [0xff, 0x7f, 0x0e]) < 12, axis=2)
    assert blue.sum() > 500 and orange.sum() > 50


@pytest.mark.slow
def test_skygraph_report_rewrites_a_park_directory_with_its_truth(park, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(park["out"], out)
    (out / "report.html").unlink()
    assert main(["report", str(out), "--truth", str(park["flight"])]) == 0
    html = (out / "report.html").read_text(encoding="utf-8")
    assert _sections(html) == ["overview", "lot-map", "distances", "table-3-1", "uncertainty"]
    assert main(["report", str(out), "--site", str(out / "spots.csv")]) == 2  # a park run takes no site


@pytest.mark.slow
def test_run_report_writes_a_park_directorys_report_and_refuses_a_site_for_it(park, tmp_path):
    from skygraph.report.run import ReportRequest, run_report

    outcome = run_report(ReportRequest(directory=park["out"], truth=park["flight"], out=tmp_path / "park.html"))
    assert (outcome.kind, outcome.path) == ("park", tmp_path / "park.html")
    assert _sections(outcome.path.read_text(encoding="utf-8")) == ["overview", "lot-map", "distances", "table-3-1",
                                                                    "uncertainty"]
    with pytest.raises(InputError) as raised:
        run_report(ReportRequest(directory=park["out"], site=tmp_path / "site.yaml"))
    assert str(raised.value) == f"--site: {park['out']} is a park output directory: it takes no site or comparison"
