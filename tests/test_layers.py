"""The three layers import only downward: core (pure) <- formats <- runtime."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from conftest import ROOT

PACKAGE = ROOT / "agentd"
PURE_STDLIB = {"__future__", "math", "cmath", "dataclasses", "typing", "itertools",
               "functools", "collections", "array", "ast", "random", "operator", "bisect", "types",
               "heapq", "enum", "numbers", "fractions", "decimal", "copy", "re", "string",
               "warnings", "hashlib", "json"}
ALLOWED = {
    "core": PURE_STDLIB | {"numpy", "agentd.core"},
    "formats": None,     # anything but the runtime
    "runtime": None,
}


def imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
    return found


def modules(layer: str) -> list[Path]:
    return sorted((PACKAGE / layer).rglob("*.py"))      # with core/laws, core/plants


@pytest.mark.parametrize("path", modules("core"), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_the_core_imports_only_the_core_numpy_and_pure_stdlib(path):
    for name in imports(path):
        top = name.split(".")[0]
        assert (top in ALLOWED["core"] or name == "agentd.core"
                or name.startswith("agentd.core.")), f"{path.name} imports {name}"


@pytest.mark.parametrize("path", modules("formats"), ids=lambda p: p.name)
def test_formats_never_import_the_runtime(path):
    for name in imports(path):
        assert not name.startswith("agentd.runtime"), f"{path.name} imports {name}"


def test_core_has_no_io_calls():
    for path in modules("core"):
        tree = ast.parse(path.read_text())
        calls = {node.func.id for node in ast.walk(tree)
                 if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)}
        assert not calls & {"open", "print", "input", "exec", "eval"}, path.name


def test_every_module_is_in_a_layer():
    loose = {p.name for p in PACKAGE.glob("*.py")} - {"__init__.py", "__main__.py"}
    assert not loose
