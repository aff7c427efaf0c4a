"""The package has no import cycle, every module imports on its own, and every module has ``__all__``.

Two checks of the import graph restricted to ``lurie_cert``, read with
:mod:`ast` (no module is executed):

* **import time** (statements at module level, in class bodies and in
  module-level ``if``/``try`` blocks, ``TYPE_CHECKING`` blocks included):
  must be acyclic.  These are the imports whose order matters; a cycle
  among them is what breaks ``import lurie_cert.x`` in a fresh interpreter.
* **with the lazy imports** (inside functions) as well: a cycle there is a
  layering fault (two modules that need each other are one concept, or a
  shared piece belongs below both).  It must be acyclic too, except among
  the modules of :data:`LAZY_CYCLE_ALLOWED`, which another branch owns.

The implicit edge from a submodule to its parent package (Python imports
``lurie_cert/__init__.py`` first) is not counted: the package re-exports its
submodules by design.  Besides, each module is imported alone in a fresh
interpreter.
"""

from __future__ import annotations

import ast
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "lurie_cert"

#: Lazy-import cycles tolerated for now, as the set of modules a cycle may stay within:
#: lurie_cert.converse and its private halves import each other inside functions
#: (converse.py, _converse_fit.py, _converse_inverse.py belong to the converse rework, branch issue11).
LAZY_CYCLE_ALLOWED = {"lurie_cert.converse", "lurie_cert._converse_fit", "lurie_cert._converse_inverse"}


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _targets(module: str, is_pkg: bool, node) -> list[str]:
    """The lurie_cert modules an import statement of ``module`` loads."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "lurie_cert"]
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    if node.level:
        base = base[: len(base) - (node.level - 1)]
        prefix = ".".join(base + ([node.module] if node.module else []))
    else:
        prefix = node.module or ""
    if prefix.split(".")[0] != "lurie_cert":
        return []
    # "from .pkg import name": name is a submodule (loaded) or an attribute of pkg
    return [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in MODULES else prefix for a in node.names]


def import_graph(*, lazy: bool) -> dict[str, set[str]]:
    """``module -> modules it imports``, at import time only or with the imports inside functions."""
    graph = {}
    for module, path in MODULES.items():
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()

        def visit(node, in_function):
            for child in ast.iter_child_nodes(node):
                inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                if isinstance(child, (ast.Import, ast.ImportFrom)) and (lazy or not inside):
                    deps.update(t for t in _targets(module, is_pkg, child) if t in MODULES and t != module)
                visit(child, inside)

        visit(ast.parse(path.read_text(encoding="utf-8")), False)
        graph[module] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The cycles a depth-first search meets (each as a closed path), empty when acyclic."""
    state, stack, found = {}, [], []

    def dfs(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                found.append(stack[stack.index(v):] + [v])
            elif v not in state:
                dfs(v)
        stack.pop()
        state[u] = 2

    for u in sorted(graph):
        if u not in state:
            dfs(u)
    return found


def test_the_graph_reader_sees_the_imports():
    g = import_graph(lazy=False)
    assert "lurie_cert.errors" in g["lurie_cert"] and "lurie_cert.mpc" in g["lurie_cert.network"]
    assert "lurie_cert.synthesize" not in g["lurie_cert.build"]  # imported inside a function
    assert "lurie_cert.synthesize" in import_graph(lazy=True)["lurie_cert.build"]
    assert cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b", "a"]] and cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_at_import_time():
    assert cycles(import_graph(lazy=False)) == []


def test_no_import_cycle_with_lazy_imports_outside_the_allowed_modules():
    bad = [c for c in cycles(import_graph(lazy=True)) if not set(c) <= LAZY_CYCLE_ALLOWED]
    assert bad == [], [" -> ".join(c) for c in bad]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_module_imports_alone_in_a_fresh_interpreter(module):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", f"import {module}"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_module_has___all___naming_what_it_defines(module):
    mod = importlib.import_module(module)
    assert isinstance(getattr(mod, "__all__", None), list), f"{module} has no __all__ list"
    missing = [name for name in mod.__all__ if not hasattr(mod, name)]
    assert missing == [], f"{module}.__all__ names what it does not define: {missing}"


def test_the_package___all___resolves():
    import lurie_cert

    assert len(set(lurie_cert.__all__)) == len(lurie_cert.__all__)
    missing = [name for name in lurie_cert.__all__ if not hasattr(lurie_cert, name)]
    assert missing == []
