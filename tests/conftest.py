"""Shared fixtures: real data paths, seeded randomness, and the canonical test flights.

The canonical flights are made once per test session by `skygraph simulate`, as a user
makes them, each into its own session temporary directory (video.mp4, camera.yaml,
site.yaml or vehicle.yaml, truth/, and the logs its options name). Test files share
them read-only: at the end of the session each directory is checked unchanged, so a
test that writes into one fails instead of changing what the tests after it see.

Tests that render, encode or track a flight, run other processes, or compute for about
a second or more on their own (several whole flights solved, a fuzzer's examples) are
marked `slow`; `pytest -m "not slow"` is the fast subset. A collection is refused if a
test uses a canonical flight without the mark or, holding every test file, if the fast
subset is not most of the suite.
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from skygraph.cli import main

ROOT = Path(__file__).resolve().parents[1]
REALDATA = ROOT.parent / "shared" / "realdata"

HOVER_ARGV = ("paving", "--seed", "3", "--frames", "20", "--width", "640", "--altitude", "12",
              "--gps", "nmea", "--gps-rate", "5", "--srt")
"""0.8 s of a drone hovering 12 m over the marked section (640 x 360 px, 25 fps) while the
roller drives through; 5 cm survey noise on the feature markers; the roller's RTK rover
log (gps/roller1.nmea, 5 Hz) and the drone's video.SRT beside the video."""

FOLLOW_ARGV = ("paving", "--follow", "--seed", "3", "--frames", "40", "--width", "640", "--altitude", "12",
               "--gps", "nmea", "--gps-rate", "5", "--srt")
"""1.6 s of the PID follower 12 m over the roller (640 x 360 px): fewer than four feature
markers in every frame, so pass 1 pairs each with ground homographies; the same logs."""

PARKING_ARGV = ("parking", "--width", "960", "--frames", "6")
"""The first 0.24 s of the parking manoeuvre (960 x 540 px): the car with its roof marker
standing in the aisle, the lot's painted spots round it."""

FLIGHT_FIXTURES = frozenset({"hover_flight", "follow_flight", "parking_flight", "parked"})
"""The session fixtures that render or track video: a test that uses one is slow."""


@pytest.fixture(scope="session", autouse=True)
def warnings_as_the_cli_prints_them():
    """Library calls in tests print warnings as `skygraph: warning: ...` on stderr, as the
    CLI does, whichever test runs first (without it, only after some test ran main())."""
    from skygraph.errors import show_warnings

    show_warnings()


@pytest.fixture
def realdata() -> Path:
    if not REALDATA.is_dir():
        pytest.fail(f"real test data missing: {REALDATA} (see shared/realdata/PROVENANCE.md)")
    return REALDATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


def _contents(directory: Path) -> dict[str, str]:
    """SHA-256 of every file under `directory`, by relative path."""
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


@contextmanager
def _kept_unchanged(directory: Path):
    """Fail, on leaving, if anything under `directory` was written, removed or added."""
    before = _contents(directory)
    yield
    after = _contents(directory)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"a test wrote into the shared {directory} (copy it first): {changed}"


def _simulate(tmp_path_factory, name: str, argv: tuple[str, ...]) -> Path:
    out = tmp_path_factory.mktemp(name) / "flight"
    assert main(["simulate", *argv, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def hover_flight(tmp_path_factory):
    """HOVER_ARGV's flight directory."""
    flight = _simulate(tmp_path_factory, "hover", HOVER_ARGV)
    with _kept_unchanged(flight):
        yield flight


@pytest.fixture(scope="session")
def follow_flight(tmp_path_factory):
    """FOLLOW_ARGV's flight directory."""
    flight = _simulate(tmp_path_factory, "follow", FOLLOW_ARGV)
    with _kept_unchanged(flight):
        yield flight


@pytest.fixture(scope="session")
def parking_flight(tmp_path_factory):
    """PARKING_ARGV's flight directory (vehicle.yaml beside camera.yaml)."""
    flight = _simulate(tmp_path_factory, "parking", PARKING_ARGV)
    with _kept_unchanged(flight):
        yield flight


@pytest.fixture(scope="session")
def parked(parking_flight, tmp_path_factory):
    """`skygraph park` on parking_flight with each method: {"scale": DIR, "smoother": DIR},
    each with the method's CSVs, summary.json, run.mcap and report.html."""
    root = tmp_path_factory.mktemp("parked")
    for method in ("scale", "smoother"):
        assert main(["park", str(parking_flight / "video.mp4"), "--camera", str(parking_flight / "camera.yaml"),
                     "--vehicle", str(parking_flight / "vehicle.yaml"), "--method", method,
                     "--out", str(root / method)]) == 0
    with _kept_unchanged(root):
        yield {"scale": root / "scale", "smoother": root / "smoother"}


def _is_slow(item) -> bool:
    return item.get_closest_marker("slow") is not None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Refuse a collection in which a test uses a canonical flight without the slow mark
    or, when it holds every test file, in which the fast subset is not most of the suite."""
    # tryfirst: before -m deselects anything, so every collected test is judged.
    unmarked = [item.nodeid for item in items if FLIGHT_FIXTURES & set(getattr(item, "fixturenames", ()))
                and not _is_slow(item)]
    if unmarked:
        raise pytest.UsageError("these tests use a canonical flight (tests/conftest.py) and need "
                                "@pytest.mark.slow: " + ", ".join(unmarked))
    files = {Path(item.path) for item in items}
    if files >= set(Path(__file__).parent.glob("test_*.py")):
        fast = sum(not _is_slow(item) for item in items)
        if not len(items) / 2 < fast < len(items):
            raise pytest.UsageError(f"the fast subset (-m 'not slow') holds {fast} of the {len(items)} tests: "
                                    "expected most of them, and not all")
