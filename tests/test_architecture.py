"""The code's shape: one import name, dependencies one way along the data, no private
reach across modules, no import cycle, and an install that lives beside other packages.

`python -m pytest tests/test_architecture.py` is the check anyone can run.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: folder at the repository root -> the import name it installs under.
LAYERS = {
    "frontend": "skygraph.frontend",
    "estimation": "skygraph.estimation",
    "datasets": "skygraph.datasets",
    "skygraph": "skygraph",
}
BARE = ("frontend", "estimation", "datasets")
#: every folder whose Python files are checked (tests and scripts import our code too).
CHECKED = (*LAYERS, "tests", "scripts")

#: layer -> what it must never import (our layers by import name, and libraries by top-level name).
FORBIDDEN = {
    "frontend": {"skygraph.estimation", "skygraph.datasets", "skygraph.app", "gtsam", "filterpy", "mcap"},
    "datasets": {"skygraph.frontend", "skygraph.estimation", "skygraph.app", "gtsam", "filterpy", "mcap"},
    "estimation": {"skygraph.datasets", "skygraph.app", "cv2", "mcap"},
    "skygraph": {"gtsam", "filterpy"},
}
#: what the layers may import of the application package: nothing but the leaf modules below.
LEAVES = {"skygraph.common"}


def _python_files(folder: str) -> list[Path]:
    return sorted(p for p in (ROOT / folder).rglob("*.py") if ".venv" not in p.parts)


def _module_name(path: Path) -> str | None:
    """The dotted import name of one of our source files (None for tests and scripts)."""
    rel = path.relative_to(ROOT)
    folder = rel.parts[0]
    if folder not in LAYERS:
        return None
    parts = [LAYERS[folder], *rel.parts[1:]]
    parts[-1] = parts[-1].removesuffix(".py")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(".".join(parts).split("."))


def _imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(module, imported names, line) of every import in a file, function-level ones too."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, [], node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                raise AssertionError(f"{path.relative_to(ROOT)}:{node.lineno}: relative import; use the absolute name")
            found.append((node.module or "", [a.name for a in node.names], node.lineno))
    return found


def _ours() -> dict[str, Path]:
    """import name -> file, for every module of the four layers."""
    return {_module_name(p): p for folder in LAYERS for p in _python_files(folder)}


def _layer_of(module: str) -> str:
    """The layer an import name belongs to; the application package's own modules are 'skygraph.app'."""
    for folder in BARE:
        if module == LAYERS[folder] or module.startswith(LAYERS[folder] + "."):
            return LAYERS[folder]
    return "skygraph.app" if module.split(".")[0] == "skygraph" else module.split(".")[0]


@pytest.mark.parametrize("folder", CHECKED)
def test_nothing_imports_the_bare_layer_names(folder):
    offences = [f"{p.relative_to(ROOT)}:{line}: imports {module}"
                for p in _python_files(folder) for module, _, line in _imports(p)
                if module.split(".")[0] in BARE]
    assert not offences, "\n".join(offences)


@pytest.mark.parametrize("folder", list(LAYERS))
def test_layer_imports_only_downstream(folder):
    offences = []
    for path in _python_files(folder):
        for module, _, line in _imports(path):
            if module in LEAVES:
                continue
            if _layer_of(module) in FORBIDDEN[folder] or module.split(".")[0] in FORBIDDEN[folder]:
                offences.append(f"{path.relative_to(ROOT)}:{line}: imports {module}")
    assert not offences, "\n".join(offences)


def test_estimation_reads_only_frontend_types():
    offences = [f"{p.relative_to(ROOT)}:{line}: imports {module}"
                for p in _python_files("estimation") for module, _, line in _imports(p)
                if _layer_of(module) == "skygraph.frontend" and module != "skygraph.frontend.types"]
    assert not offences, "\n".join(offences)


def test_leaf_modules_import_none_of_ours():
    ours = _ours()
    for leaf in LEAVES:
        if leaf in ours:
            imported = [m for m, _, _ in _imports(ours[leaf]) if m.split(".")[0] == "skygraph"]
            assert not imported, f"{leaf} imports {imported}"


def _private_reach(path: Path, ours: dict[str, Path]) -> list[str]:
    """`from skygraph.x import _name` and `module._name` on one of our modules, outside that module."""
    here = _module_name(path)
    offences, aliases = [], {}
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "skygraph":
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__") and node.module != here:
                    offences.append(f"{path.relative_to(ROOT)}:{node.lineno}: from {node.module} import {alias.name}")
                if f"{node.module}.{alias.name}" in ours:
                    aliases[alias.asname or alias.name] = f"{node.module}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in ours and alias.asname:
                    aliases[alias.asname] = alias.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__") and aliases[node.value.id] != here):
            offences.append(f"{path.relative_to(ROOT)}:{node.lineno}: {aliases[node.value.id]}.{node.attr}")
    return offences


@pytest.mark.parametrize("folder", [*LAYERS, "scripts"])
def test_no_private_name_is_reached_across_modules(folder):
    ours = _ours()
    offences = [o for p in _python_files(folder) for o in _private_reach(p, ours)]
    assert not offences, "\n".join(offences)


def _import_graph() -> dict[str, set[str]]:
    """module -> the modules of ours it imports (function-level imports count: they only hide a cycle)."""
    ours = _ours()
    graph: dict[str, set[str]] = {}
    for name, path in ours.items():
        edges = set()
        for module, names, _ in _imports(path):
            for imported in [f"{module}.{n}" for n in names] + [module]:
                if imported in ours and imported != name:
                    edges.add(imported)
                    break
        graph[name] = edges
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_there_is_no_import_cycle():
    cycles = _cycles(_import_graph())
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_check_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_installed_packages_are_the_folders():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    on_disk = {_module_name(init) for folder in LAYERS for init in (ROOT / folder).rglob("__init__.py")}
    assert listed == on_disk
    assert config["package-dir"] == {name: folder for folder, name in LAYERS.items()}


def test_datasets_is_ours_not_the_pypi_package():
    import skygraph.datasets

    assert Path(skygraph.datasets.__file__).resolve().is_relative_to(ROOT / "datasets")


#: HuggingFace's package, the one a user is most likely to have beside skygraph.
HUGGINGFACE_DATASETS = "datasets==5.2.0"

STAND_IN = '''[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"
[project]
name = "datasets"
version = "99.0"
[tool.setuptools]
packages = ["datasets"]
'''


def _run(*argv, cwd: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    done = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{argv}:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    return done.stdout


@pytest.mark.slow
def test_wheel_installs_beside_another_datasets_package(tmp_path):
    """The wheel beside a package named `datasets`: HuggingFace's when the registry serves it,
    else a stand-in of that name. Installing skygraph neither shadows nor overwrites it,
    uninstalling skygraph leaves it, and both import from outside the repository."""
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    stand_in = tmp_path / "stand_in"
    (stand_in / "datasets").mkdir(parents=True)
    (stand_in / "pyproject.toml").write_text(STAND_IN)
    (stand_in / "datasets" / "__init__.py").write_text('WHO = "the other datasets"\n')
    # Built from a copy: setuptools leaves build/ beside the sources it builds.
    source = tmp_path / "source"
    source.mkdir()
    for name in (*LAYERS, "pyproject.toml", "README.md"):
        copy = shutil.copytree if (ROOT / name).is_dir() else shutil.copy2
        copy(ROOT / name, source / name, **({"ignore": shutil.ignore_patterns("__pycache__")} if copy is shutil.copytree else {}))
    wheels = tmp_path / "wheels"
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels),
         str(source), str(stand_in), cwd=outside)

    venv = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", str(venv), cwd=outside)
    python = venv / "bin" / "python"
    # skygraph's own dependencies come from this environment (read-only: a path entry, not its .pth files).
    site = _run(str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=outside).strip()
    ours = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    Path(site, "deps_from_test_env.pth").write_text("\n".join(ours) + "\n")
    pip = (str(python), "-m", "pip", "install", "--no-deps", "--no-index", "-q")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    huggingface = subprocess.run([str(python), "-m", "pip", "install", "-q", HUGGINGFACE_DATASETS], cwd=outside,
                                 env=env, capture_output=True, text=True, timeout=600).returncode == 0
    if not huggingface:
        _run(*pip, *map(str, wheels.glob("datasets-*.whl")), cwd=outside)
    _run(*pip, *map(str, wheels.glob("skygraph-*.whl")), cwd=outside)

    # Which `datasets` imports: HuggingFace's has load_dataset, the stand-in says WHO it is.
    which = ("import datasets, pathlib; "
             "print(getattr(datasets, 'WHO', 'huggingface' if hasattr(datasets, 'load_dataset') else '?')); "
             f"print(pathlib.Path(datasets.__file__).is_relative_to({site!r}))")
    expected = ["huggingface" if huggingface else "the other datasets", "True"]
    probe = "import skygraph.datasets.paving, pathlib; print(pathlib.Path(skygraph.datasets.paving.__file__).parent.parent.name)"
    assert _run(str(python), "-c", which, cwd=outside).splitlines() == expected
    assert _run(str(python), "-c", probe, cwd=outside).strip() == "skygraph"
    assert _run(str(venv / "bin" / "skygraph"), "--version", cwd=outside).strip() == "skygraph 0.1.0"

    _run(str(python), "-m", "pip", "uninstall", "-y", "-q", "skygraph", cwd=outside)
    assert _run(str(python), "-c", which, cwd=outside).splitlines() == expected


MAX_MODULE_LINES = 800


@pytest.mark.parametrize("folder", list(LAYERS))
def test_no_module_is_over_800_lines(folder):
    long = [f"{p.relative_to(ROOT)}: {n} lines" for p in _python_files(folder)
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not long, "split these by what they do:\n" + "\n".join(long)


def _shared_prefixes(names: list[str]) -> dict[str, list[str]]:
    """prefix -> the names that start with it (the prefix alone, or followed by `_`), for prefixes of three or more."""
    prefixes = {n.split("_")[0] for n in names if "_" in n}
    groups = {p: sorted(n for n in names if n == p or n.startswith(p + "_")) for p in prefixes}
    return {p: group for p, group in groups.items() if len(group) >= 3}


def test_the_prefix_rule_finds_a_family():
    assert _shared_prefixes(["report", "report_data", "report_html", "track"]) == {
        "report": ["report", "report_data", "report_html"]}
    assert _shared_prefixes(["park", "park_data", "track"]) == {}


def test_no_three_siblings_in_the_application_share_a_prefix():
    """A family of `report_*.py` modules is a sub-package waiting to be born."""
    offences = []
    for folder in [ROOT / "skygraph", *(p for p in (ROOT / "skygraph").rglob("*") if p.is_dir())]:
        if folder.name == "__pycache__":
            continue
        names = [p.stem for p in folder.iterdir()
                 if (p.suffix == ".py" or (p / "__init__.py").exists()) and not p.name.startswith("__")]
        offences += [f"{folder.relative_to(ROOT)}: {', '.join(group)}" for group in _shared_prefixes(names).values()]
    assert not offences, "\n".join(offences)
