"""The package layout of docs/DESIGN (README, Layout): one ``toothscan`` namespace, and no
package imports "up" the table (the domain packages never import the application shell)."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOMAIN = ("geometry", "drivers", "simulator", "acquisition", "reconstruct")
# package -> the toothscan packages it may import (examples is shipped data)
ALLOWED = {
    "examples": set(),
    "geometry": set(),
    "drivers": {"geometry"},
    "simulator": {"geometry", "drivers", "examples"},
    "acquisition": {"geometry", "drivers"},
    "reconstruct": {"geometry"},
    "shell": {"geometry", "drivers", "simulator", "acquisition", "reconstruct", "examples"},
}
FOLDERS = {"app": "shell", "examples": "examples", **{name: name for name in DOMAIN}}


def _package_of_module(module: str) -> str | None:
    """The package of an absolute ``toothscan...`` module name (None for others)."""
    parts = module.split(".")
    if parts[0] != "toothscan":
        return None
    if len(parts) > 1 and parts[1] in DOMAIN + ("examples",):
        return parts[1]
    return "shell"


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: relative import"
            out.append((node.lineno, node.module or ""))
    return out


def import_graph() -> dict[tuple[str, str], int]:
    """(importing package, imported package) -> number of import statements."""
    edges: dict[tuple[str, str], int] = {}
    for folder, package in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            for _, module in _imports(path):
                target = _package_of_module(module)
                if target is not None and target != package:
                    edges[package, target] = edges.get((package, target), 0) + 1
    return edges


@pytest.mark.parametrize("folder", sorted(FOLDERS))
def test_no_package_imports_up_the_table(folder):
    package = FOLDERS[folder]
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for lineno, module in _imports(path):
            target = _package_of_module(module)
            if target not in (None, package) and target not in ALLOWED[package]:
                bad.append(f"{path.relative_to(ROOT)}:{lineno}: {package} imports {module}")
    assert not bad, "\n".join(bad)


def test_every_import_uses_the_toothscan_namespace():
    """No file (package, tests or benchmarks) imports the folders by their generic names."""
    bad = []
    for folder in (*FOLDERS, "tests", "benchmarks"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for lineno, module in _imports(path):
                if module.split(".")[0] in (*DOMAIN, "app", "examples"):
                    bad.append(f"{path.relative_to(ROOT)}:{lineno}: import {module}")
    assert not bad, "\n".join(bad)


def test_pyproject_maps_every_package_folder():
    """Every folder with Python modules is a listed package mapped into the namespace."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapped = {Path(folder): name for name, folder in config["package-dir"].items()}
    for folder in FOLDERS:
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT)
            base = next(p for p in [rel, *rel.parents] if p in mapped)
            name = ".".join([mapped[base], *rel.relative_to(base).parts])
            assert name in config["packages"], f"{rel} ({name}) is not listed in pyproject"
