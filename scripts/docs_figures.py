"""Check, or refresh, every measured figure in docs/*.md against the JSON it came from.

A figure carries its source in an HTML comment right after it (invisible when
the page is rendered):

    smoother RMS 0.80 cm <!-- results/compare_parking.json#/pooled/smoother/table/0-10 m/rms_cm -->
    recall 95.8 % <!-- results/compare_parking.json#/pooled/smoother/recall * 100 -->

The source is a JSON file (relative to the repository) and a JSON Pointer
(RFC 6901: keys separated by `/`, list items by index) into it, optionally
times a factor. The figure is the last number before the comment and after the
previous one; it must equal the pointed-to value times the factor, rounded to
the decimals written (`28,625` may carry thousands separators). A figure quoted
from a published paper says so instead, `<!-- paper: Table 3.1 -->`, and one
that holds by definition says why, `<!-- exact: a Gaussian's 1σ -->`; neither
is checked.

A number needs a source when it is a table cell of its own (perhaps with its
unit; the first column and labels such as `0-2 m` name rows) or, in prose, when a unit of
measurement follows it (cm, mm, px, %, ms, s, Hz, fps, MiB, or a ratio such as
0.56x). Numbers in code (`--frames 250`,
fenced blocks) are settings, not figures, and need none.

    python scripts/docs_figures.py            # list problems, exit 1 if any
    python scripts/docs_figures.py --write    # rewrite stale figures from their sources
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

#: An HTML comment: a source (`FILE.json#/pointer [* factor]`), a paper quote, or any other.
COMMENT = re.compile(r"<!--(.*?)-->")
SOURCE = re.compile(r"^\s*(?P<file>[\w./-]+\.json)#(?P<pointer>/[^*]*?)\s*(?:\*\s*(?P<factor>[-+0-9.eE]+))?\s*$")
#: A figure with no file to check it against: quoted from a paper, or exact by definition.
UNCHECKED = re.compile(r"^\s*(?:paper|exact):\s*\S")
#: A number, not part of a name (p95, DICT_6X6_250) or a range's second half's sign
#: (0.05-0.7); a ratio's x may follow it (0.56x).
NUMBER = re.compile(r"(?:(?<![\w.,/#])-)?(?<![\w.,/#])(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?(?:[eE][-+]?\d+)?"
                    r"(?:(?=x\b)|(?!\w))")
#: What follows a measured figure in prose.
UNIT = re.compile(r"x\b|\s?(?:%|(?:cm|mm|px|ms|s|Hz|fps|MiB)\b)")
#: A table cell that is a figure: one number, perhaps with its unit (a label such as
#: "0-2 m" or "13 m*" is not).
_FIGURE_CELL = re.compile(r"[-+]?[\d,]*\d(?:\.\d+)?(?:[eE][-+]?\d+)?\s?(?:x|%|cm|mm|px|ms|s|Hz|fps|MiB)?")
_SEPARATOR_ROW = re.compile(r"\|[\s:|-]+\|?")  # under a table's header row
INLINE_CODE = re.compile(r"`[^`]*`")
LINK_TARGET = re.compile(r"\]\([^)]*\)")


@dataclass(frozen=True)
class Problem:
    page: str
    line: int
    message: str

    def __str__(self) -> str:
        return f"{self.page}:{self.line}: {self.message}"


@dataclass(frozen=True)
class Figure:
    """One sourced figure: where it is written and what its source says it should be."""
    line: int
    start: int          # span of the written number in the line
    end: int
    written: str
    expected: str | None  # None when the source could not be read (see problem)
    problem: str | None


def resolve(pointer: str, data):
    """The value at an RFC 6901 JSON Pointer; KeyError/IndexError when it is absent."""
    value = data
    for token in pointer.split("/")[1:]:
        token = token.replace("~1", "/").replace("~0", "~")
        value = value[int(token)] if isinstance(value, list) else value[token]
    return value


def formatted(value: float, like: str) -> str:
    """`value` written as `like` is: the same decimals, thousands separators if it has them."""
    decimals = len(like.split(".")[1]) if "." in like else 0
    comma = "," if "," in like else ""
    return f"{value:{comma}.{decimals}f}"


def _masked(line: str) -> str:
    """The line with code spans and link targets blanked out (same length)."""
    for pattern in (INLINE_CODE, LINK_TARGET):
        line = pattern.sub(lambda m: " " * len(m.group(0)), line)
    return line


def _value(file: str, pointer: str, factor: str | None, cache: dict) -> tuple[float | None, str | None]:
    path = REPO / file
    if file not in cache:
        if not path.is_file():
            return None, f"no such file {file}"
        cache[file] = json.loads(path.read_text(encoding="utf-8"))
    try:
        value = resolve(pointer, cache[file])
    except (KeyError, IndexError, ValueError, TypeError):
        return None, f"{file}: no value at {pointer}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None, f"{file}#{pointer} is {value!r}, not a number"
    return float(value) * (float(factor) if factor else 1.0), None


def scan(page: Path) -> tuple[list[Figure], list[Problem]]:
    """Every sourced figure of a page, and every problem: stale, unreadable or unsourced figures."""
    name = str(page.relative_to(REPO)) if page.is_relative_to(REPO) else str(page)
    figures: list[Figure] = []
    problems: list[Problem] = []
    cache: dict = {}
    fenced = False
    lines = page.read_text(encoding="utf-8").splitlines()
    for number, raw in enumerate(lines, 1):
        if raw.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            continue
        line = _masked(raw)
        sourced: set[int] = set()  # start offsets of numbers that have a source
        previous_end = 0
        for comment in COMMENT.finditer(line):
            text = comment.group(1)
            segment = line[previous_end:comment.start()]
            previous_end = comment.end()
            source, unchecked = SOURCE.match(text), UNCHECKED.match(text)
            if not (source or unchecked):
                continue
            numbers = list(NUMBER.finditer(segment))
            if not numbers:
                problems.append(Problem(name, number, f"no number before <!--{text}-->"))
                continue
            last = numbers[-1]
            start = comment.start() - len(segment) + last.start()
            sourced.add(start)
            if unchecked:
                continue
            value, problem = _value(source["file"], source["pointer"], source["factor"], cache)
            expected = None if value is None else formatted(value, last.group(0))
            figures.append(Figure(number, start, start + len(last.group(0)), last.group(0), expected, problem))
            if problem:
                problems.append(Problem(name, number, problem))
            elif expected != last.group(0):
                problems.append(Problem(name, number, f"{last.group(0)} should be {expected} ({text.strip()})"))
        header = number < len(lines) and _SEPARATOR_ROW.fullmatch(lines[number].strip()) is not None
        if not header:
            problems.extend(Problem(name, number, f"{m.group(0)} has no source comment")
                            for m in _needing_source(line) if m.start() not in sourced)
    return figures, problems


def _needing_source(line: str):
    """The numbers of a line that are measured figures (see the module docstring)."""
    text = COMMENT.sub(lambda m: " " * len(m.group(0)), line)
    stripped = text.strip()
    if stripped.startswith("|"):
        if _SEPARATOR_ROW.fullmatch(stripped):
            return
        start = text.index("|") + 1
        for column, cell in enumerate(text[start:].split("|")):
            match = NUMBER.search(text, start, start + len(cell))
            if column > 0 and match and _FIGURE_CELL.fullmatch(cell.strip()):
                yield match
            start += len(cell) + 1
        return
    if stripped.startswith("#"):
        return  # headings name things (Table 3.1), they state no figures
    for match in NUMBER.finditer(text):
        if UNIT.match(text, match.end()):
            yield match


def pages(root: Path = REPO / "docs") -> list[Path]:
    """The Markdown pages under docs/ (the generated schemas included)."""
    return sorted(root.rglob("*.md"))


def check(paths: list[Path] | None = None) -> list[Problem]:
    problems: list[Problem] = []
    for page in paths if paths is not None else pages():
        problems.extend(scan(page)[1])
    return problems


def write(page: Path) -> int:
    """Rewrite the stale figures of a page from their sources; returns how many changed."""
    figures, _ = scan(page)
    lines = page.read_text(encoding="utf-8").splitlines(keepends=True)
    changed = 0
    for figure in sorted(figures, key=lambda f: (f.line, -f.start)):
        if figure.expected is None or figure.expected == figure.written:
            continue
        text = lines[figure.line - 1]
        lines[figure.line - 1] = text[:figure.start] + figure.expected + text[figure.end:]
        changed += 1
    if changed:
        page.write_text("".join(lines), encoding="utf-8")
    return changed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pages", nargs="*", type=Path, help="pages to check (default: docs/**/*.md)")
    parser.add_argument("--write", action="store_true", help="rewrite stale figures from their sources")
    args = parser.parse_args(argv)
    paths = [p.resolve() for p in args.pages] or pages()
    if args.write:
        for page in paths:
            if changed := write(page):
                print(f"{page.relative_to(REPO)}: {changed} figure(s) rewritten")
    problems = check(paths)
    for problem in problems:
        print(problem)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
