"""The package's import graph has no loops, counting imports inside functions and type-only ones.

A loop hidden by a function-level import works at run time but makes both modules one unit:
neither can be read, tested or moved alone. The graph is read from the source (``ast``), so the
test imports nothing and sees every ``from dlotk... import`` wherever it stands.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = (("dlotk", "dlotk"), ("cli", "dlotk.cli"))  # folder, installed name (pyproject's package-dir)


def modules() -> dict[str, Path]:
    """Every module of the package by its dotted name."""
    out: dict[str, Path] = {}
    for folder, name in PACKAGES:
        for path in (ROOT / folder).rglob("*.py"):
            parts = [p for p in path.relative_to(ROOT / folder).with_suffix("").parts if p != "__init__"]
            out[".".join([name, *parts])] = path
    return out


def _owner(name: str, known: Iterable[str]) -> str | None:
    """The module that ``name`` (a module, or a name inside one) belongs to."""
    names = set(known)
    while name and name not in names:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(sources: Mapping[str, str]) -> dict[str, set[str]]:
    """Module -> the package modules it imports anywhere in its source (itself and its parents excluded)."""
    graph: dict[str, set[str]] = {m: set() for m in sources}
    for module, text in sources.items():
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                target = _owner(name, sources)
                if target and target != module and not module.startswith(target + "."):
                    graph[module].add(target)
    return graph


def loops(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_package_has_no_import_loop() -> None:
    sources = {m: p.read_text() for m, p in modules().items()}
    assert len(sources) > 50  # the walk found the package
    graph = import_graph(sources)
    assert "dlotk.sim.rules" in graph["dlotk.sim.env"]  # imports are being read
    assert loops(graph) == []


def test_a_loop_through_a_function_level_import_is_found() -> None:
    sources = {
        "dlotk.a": "from dlotk.b import f\n",
        "dlotk.b": "def f():\n    from dlotk.c import g\n",
        "dlotk.c": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import dlotk.a\n",
        "dlotk.d": "import dlotk.a\n",
    }
    assert loops(import_graph(sources)) == [["dlotk.a", "dlotk.b", "dlotk.c"]]
    sources["dlotk.c"] = ""
    assert loops(import_graph(sources)) == []


def test_the_command_line_starts_without_torch() -> None:
    """``dlotk --help`` builds every command from the configs without importing torch (seconds saved)."""
    import subprocess
    import sys

    code = "import sys, dlotk.cli.main; assert 'torch' not in sys.modules, 'torch was imported'"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
