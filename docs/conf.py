"""Sphinx configuration of the lurie-cert documentation.

Build it as ``tests/test_docs.py`` does (warnings are errors)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html

The list of documented modules lives in one place: ``docs/api.md``.
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
# The docs document the checkout they sit in, installed or not; _ext holds
# this project's own Sphinx helpers.
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "_ext"))

import lurie_cert  # noqa: E402  (after the path is set)

project = "lurie-cert"
author = "the lurie-cert authors"
copyright = "the lurie-cert authors"
release = version = lurie_cert.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "numpydoc",
    "sphinx.ext.mathjax",
    "lurie_docs",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# Every cross-reference must resolve (docs/_ext/lurie_docs.py resolves the
# unqualified ones); only objects of other projects are exempt, because the
# build is offline (no intersphinx inventories).  ``np``, ``sp``, ``sla``
# and ``cp`` are the modules' import aliases, as they appear in string
# annotations.
nitpicky = True
nitpick_ignore_regex = [
    (r"py:.*", r"(numpy|np|scipy|sp|sla|cvxpy|cp|pathlib|onnx|control|collections\.abc|typing|ctypes|argparse)(\..*)?"),
    (r"py:.*", r"(optional|array_like|array-like|callable|path-like|file-like)"),
]

# MyST: ``(s1)=`` targets in design-notes.md, tables, definition lists, and
# heading anchors so that ``page.md#heading`` links resolve.
myst_enable_extensions = ["colon_fence", "deflist", "dollarmath"]
myst_heading_anchors = 3

# autodoc: members of each module's ``__all__``, in source order.
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "signature"

# numpydoc renders the docstrings' own Parameters/Returns/Attributes
# sections; autodoc lists the members, so numpydoc must not list them again.
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

html_theme = "alabaster"
html_title = f"lurie-cert {release}"
html_theme_options = {"description": "Certified unrolled-MPC networks", "page_width": "1100px"}
html_static_path = ["_static"]  # custom.css: wrap long command output
