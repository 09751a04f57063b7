"""The package's layering: no import cycle between its packages nor between its files (a
module-level or an in-function import counts alike), no module over :data:`MAX_LINES` lines, and
the pass rule in the bottom layer."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import flowverify

ROOT = Path(flowverify.__file__).parent
MAX_LINES = 500


def _unit(path: Path) -> str:
    """A subpackage's name, or a top-level module's."""
    rel = path.relative_to(ROOT)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def import_graph() -> dict[str, set[str]]:
    """``{unit: the units it imports}`` over every ``flowverify`` import in the package."""
    graph: dict[str, set[str]] = {}
    for path in ROOT.rglob("*.py"):
        me = _unit(path)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                parts = name.split(".")
                if parts[0] == "flowverify" and len(parts) > 1 and parts[1] != me:
                    graph.setdefault(me, set()).add(parts[1])
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    def reach(a: str) -> set[str]:
        seen, todo = set(), [a]
        while todo:
            for b in graph.get(todo.pop(), ()):
                if b not in seen:
                    seen.add(b)
                    todo.append(b)
        return seen

    return sorted({tuple(sorted((a, b))) for a in graph for b in graph[a] if a in reach(b)})


def test_no_import_cycle_between_packages():
    graph = import_graph()
    assert {"verify", "match", "evaluate", "rule"} <= set(graph)  # (the graph is read)
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [
        ("a", "b"),
        ("a", "c"),
        ("b", "c"),
    ]


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def file_graph() -> dict[str, set[str]]:
    """``{module: the package's modules it imports}``, every import counted (``from a import b``
    is module ``a.b`` when that is a module, else ``a``)."""
    files = {_module(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for me, path in files.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found = [f"{node.module}.{a.name}" for a in node.names]
                names = [n if n in files else node.module for n in found]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph.setdefault(me, set()).update(n for n in names if n in files and n != me)
    return graph


def test_no_import_cycle_between_files():
    graph = file_graph()
    assert "flowverify.verify.verifier" in graph  # (the graph is read)
    assert _cycles(graph) == []


def test_no_module_is_over_the_line_limit():
    long = {
        str(p.relative_to(ROOT)): n
        for p in ROOT.rglob("*.py")
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines (split them): {long}"


def test_the_pass_rule_is_the_bottom_layer():
    below = {"errors", "formats", "geometry", "io"}
    assert import_graph()["rule"] <= below


def test_every_shipped_data_file_is_in_the_package_data():
    """A file under a package's ``weights/`` (weights, configs, model cards) reaches a wheel only
    through ``[tool.setuptools.package-data]``; an editable install finds it either way."""
    import fnmatch
    import tomllib

    pyproject = ROOT.parents[1] / "pyproject.toml"
    if not pyproject.exists():
        pytest.skip("not a source checkout")
    data = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-data"]
    shipped = [p for p in ROOT.rglob("weights/*") if p.is_file() and p.suffix != ".pyc"]
    assert shipped
    missing = []
    for path in shipped:
        package = ".".join(("flowverify", *path.parent.parent.relative_to(ROOT).parts))
        rel = path.relative_to(path.parent.parent).as_posix()
        if not any(fnmatch.fnmatch(rel, pat) for pat in data.get(package, [])):
            missing.append(str(path.relative_to(ROOT)))
    assert not missing, f"not in pyproject's package-data: {missing}"
