"""The README and docs/ stay true: figures match results/, links resolve, commands parse, examples load."""

from __future__ import annotations

import importlib.util
import re
import shlex
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = REPO / "docs"


def _docs_figures():
    spec = importlib.util.spec_from_file_location("docs_figures", REPO / "scripts" / "docs_figures.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


docs_figures = _docs_figures()


def _pages() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def _code_blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, re.S)


# ---------------------------------------------------------------------------
# figures


def test_every_figure_in_docs_matches_its_source_in_results():
    problems = docs_figures.check()
    assert not problems, "\n".join(map(str, problems)) + "\n(refresh: python scripts/docs_figures.py --write)"


def test_docs_pages_carry_checked_figures():
    sourced = sum(len(docs_figures.scan(page)[0]) for page in docs_figures.pages())
    assert sourced > 300


@pytest.fixture
def results(tmp_path, monkeypatch):
    """A repository of one results file, for the checker's own tests."""
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.json").write_text(
        '{"pooled": {"0-10 m": {"rms_cm": 0.795, "n": 28625}}, "recall": 0.95753, "list": [1.5, 2.25]}')
    monkeypatch.setattr(docs_figures, "REPO", tmp_path)
    return tmp_path


def _problems(repo: Path, text: str) -> list[str]:
    page = repo / "page.md"
    page.write_text(text, encoding="utf-8")
    return [p.message for p in docs_figures.scan(page)[1]]


def test_a_figure_equal_to_its_source_at_the_decimals_written_passes(results):
    text = ("RMS 0.80 cm <!-- results/r.json#/pooled/0-10 m/rms_cm --> of 28,625 <!-- results/r.json#/pooled/0-10 m/n --> "
            "rows, recall 95.8 % <!-- results/r.json#/recall * 100 -->, ratio 2.2x <!-- results/r.json#/list/1 -->\n")
    assert _problems(results, text) == []


def test_a_stale_figure_is_named_with_its_value_and_rewritten_by_write(results):
    page = results / "page.md"
    page.write_text("| method | RMS cm |\n|---|---:|\n| smoother | 0.81 <!-- results/r.json#/pooled/0-10 m/rms_cm --> |\n")
    assert [p.message for p in docs_figures.scan(page)[1]] == [
        "0.81 should be 0.80 (results/r.json#/pooled/0-10 m/rms_cm)"]
    assert docs_figures.write(page) == 1
    assert "| smoother | 0.80 <!--" in page.read_text()
    assert docs_figures.scan(page)[1] == []


def test_a_figure_without_a_source_is_a_problem_in_prose_and_in_tables(results):
    problems = _problems(results, "The smoother is 0.8 cm off, 2.6x better.\n\n| a | b |\n|---|---|\n| x | 3.5 |\n")
    assert problems == ["0.8 has no source comment", "2.6 has no source comment", "3.5 has no source comment"]


def test_labels_code_settings_and_paper_figures_need_no_source(results):
    text = ("Flights at 13, 18 and 27 m, `--width 1920 px`, DICT_6X6_250, p95.\n\n"
            "```\nskygraph simulate paving --frames 250 --width 960 px\n```\n\n"
            "| distance | thesis RMS cm |\n|---|---:|\n| 0-10 m | 3.48 <!-- paper: Table 3.1 --> |\n"
            "A Gaussian holds 68.3 % <!-- exact: 1σ --> within 1σ.\n")
    assert _problems(results, text) == []


def test_a_source_that_cannot_be_read_is_a_problem(results):
    problems = _problems(results, "A 1.0 cm <!-- results/r.json#/pooled/nothing --> and "
                                  "2.0 cm <!-- results/missing.json#/a --> and <!-- results/r.json#/recall --> alone.\n")
    assert problems == ["results/r.json: no value at /pooled/nothing", "no such file results/missing.json",
                        "no number before <!-- results/r.json#/recall -->"]


# ---------------------------------------------------------------------------
# the README


def test_readme_is_a_guide_under_12_kb():
    assert len(README.read_bytes()) < 12 * 1024


def test_readme_starts_with_the_set_up_commands_ci_runs():
    lines = [line.strip() for line in README.read_text(encoding="utf-8").splitlines()[:12]]
    assert "./setup.sh && .venv/bin/skygraph demo" in lines
    test_command = "./setup.sh && .venv/bin/python -m pytest -q"
    assert test_command in lines
    assert test_command in (REPO / ".ci" / "run").read_text()


def test_links_in_readme_and_docs_point_at_files_that_exist():
    missing = []
    for page in _pages():
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text(encoding="utf-8")):
            if not re.match(r"[a-z]+://", target) and not (page.parent / target).exists():
                missing.append(f"{page.relative_to(REPO)}: {target}")
    assert not missing


def _readme_commands() -> list[str]:
    text = README.read_text(encoding="utf-8")
    lines = [line for block in _code_blocks(text, "sh") for line in block.splitlines()]
    lines += re.findall(r"`(\.venv/bin/skygraph [^`]+)`", text)
    return [line.strip() for line in lines if line.strip().startswith(".venv/bin/skygraph ")]


def test_every_skygraph_command_in_the_readme_parses_with_the_cli():
    from skygraph.cli import build_parser

    commands = _readme_commands()
    assert {shlex.split(c)[1] for c in commands} >= {"calibrate", "track", "report", "replay", "simulate", "evaluate",
                                                     "park", "detect"}
    for command in commands:
        argv = shlex.split(command)[1:]
        try:
            build_parser(argv[0]).parse_args(argv)
        except SystemExit:
            pytest.fail(f"README command does not parse: {command}")


def test_readme_and_formats_yaml_examples_load(tmp_path):
    from skygraph.config import load_camera, load_site, load_vehicle

    blocks = _code_blocks(README.read_text(encoding="utf-8"), "yaml")
    # Whole files name their dictionary; a camera.yaml line (the readout) is a fragment
    # of the camera example in formats.md and is loaded as part of it.
    readme = [b for b in blocks if "dictionary:" in b]
    camera_lines = [b for b in blocks if b.lstrip().startswith("readout_time_s:")]
    formats = _code_blocks((DOCS / "formats.md").read_text(encoding="utf-8"), "yaml")
    assert camera_lines and len(readme) + len(camera_lines) == len(blocks)
    examples = [(load_site, readme[0]), (load_vehicle, readme[1]),
                (load_camera, formats[0]), (load_site, formats[1]), (load_vehicle, formats[2]),
                *((load_camera, formats[0].rstrip("\n") + "\n" + line) for line in camera_lines)]
    for i, (load, text) in enumerate(examples):
        path = tmp_path / f"example{i}.yaml"
        path.write_text(text, encoding="utf-8")
        load(path)
    site = load_site(tmp_path / "example0.yaml")
    assert len(site.feature_markers) == 10 and site.targets[0].name == "roller1"
