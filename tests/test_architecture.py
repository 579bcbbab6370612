"""Dependencies run one way along the data; heavy libraries stay where they belong."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("frontend", "estimation", "datasets", "skygraph")

# package -> top-level modules it must never import
FORBIDDEN = {
    "frontend": {"estimation", "datasets", "skygraph", "gtsam", "filterpy", "mcap"},
    "datasets": {"frontend", "estimation", "skygraph", "gtsam", "filterpy", "mcap"},
    "estimation": {"datasets", "skygraph", "cv2", "mcap"},
    "skygraph": {"gtsam", "filterpy"},
}


def _imports(path: Path) -> set[str]:
    """Every module imported by a file, dotted, absolute."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_only_downstream(package):
    offences = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in _imports(path):
            if name.split(".")[0] in FORBIDDEN[package]:
                offences.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not offences, "\n".join(offences)


def test_estimation_reads_only_frontend_types():
    for path in sorted((ROOT / "estimation").rglob("*.py")):
        for name in _imports(path):
            if name.split(".")[0] == "frontend":
                assert name == "frontend.types", f"{path.relative_to(ROOT)} imports {name}"


def test_datasets_is_ours_not_the_pypi_package():
    import datasets

    assert Path(datasets.__file__).resolve().is_relative_to(ROOT)
