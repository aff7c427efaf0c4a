"""The public API reads as STYLE.md asks: return annotations, and options keyword-only.

Read with :mod:`ast` from the modules in :data:`MODULES` (the certificate
and converse modules are checked on their own branch): every public
function and method (no leading underscore, ``__call__`` included) has a
return annotation, and every parameter with a default is keyword-only,
except the data arguments listed in :data:`POSITIONAL_DEFAULTS`.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MODULES = ["_qp", "_util", "bounds", "build", "region", "certify_network", "exact", "export", "fasteval", "gainfile",
           "io", "kernel", "lurie", "mpc", "netfile", "network", "polish", "pwa", "simulate", "suite", "verify"]
#: Optional *data* arguments, positional by design: (module, function, parameter).
POSITIONAL_DEFAULTS = {("pwa", "PWALaw.predict", "X"), ("suite", "suite_paths", "directory")}


def _public_functions(module):
    tree = ast.parse((ROOT / "lurie_cert" / f"{module}.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and not node.name.startswith("_"):
            yield node.name, node
        if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            for fn in node.body:
                if isinstance(fn, ast.FunctionDef) and (not fn.name.startswith("_") or fn.name == "__call__"):
                    yield f"{node.name}.{fn.name}", fn


@pytest.mark.parametrize("module", MODULES)
def test_public_functions_have_return_annotations(module):
    missing = [name for name, fn in _public_functions(module) if fn.returns is None]
    assert missing == [], f"lurie_cert.{module}: no return annotation on {missing}"


@pytest.mark.parametrize("module", MODULES)
def test_options_are_keyword_only(module):
    bad = []
    for name, fn in _public_functions(module):
        pos = fn.args.posonlyargs + fn.args.args
        for a in pos[len(pos) - len(fn.args.defaults):] if fn.args.defaults else []:
            if (module, name, a.arg) not in POSITIONAL_DEFAULTS:
                bad.append(f"{name}({a.arg}=...)")
    assert bad == [], f"lurie_cert.{module}: options that should be keyword-only: {bad}"
