"""The documentation builds with no warning, and every design-notes reference resolves.

``python -m sphinx -W --keep-going -b html docs OUT`` is the build CI runs:
``nitpicky`` is on (docs/conf.py), so an unresolved cross-reference, a
public name of ``lurie_cert.__all__`` that the API reference does not
document (the table of docs/api.md links every one), a malformed docstring
or a broken link between pages is a warning, and a warning fails.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def test_docs_build_without_warnings(tmp_path):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html",
         "-d", str(tmp_path / "doctrees"), str(DOCS), str(tmp_path / "html")],
        capture_output=True, text=True, env=env, timeout=600)
    problems = [line for line in proc.stderr.splitlines() if "WARNING" in line or "ERROR" in line]
    assert proc.returncode == 0 and not problems, proc.stderr[-4000:]
    for page in ("index", "api", "cli", "design-notes", "network-files", "benchmark-suite",
                 "tutorials/certify", "tutorials/synthesize", "tutorials/deploy", "tutorials/recover"):
        assert (tmp_path / "html" / f"{page}.html").is_file(), page


def test_every_design_notes_reference_has_its_section():
    """``docs/design-notes.md §n`` anywhere in the package names a section that exists.

    The build checks the docstrings it renders; this also covers comments and
    private modules, which it does not render.
    """
    labels = set(re.findall(r"^\(s(\d+)\)=$", (DOCS / "design-notes.md").read_text(), flags=re.M))
    assert labels == {str(i) for i in range(1, len(labels) + 1)} and len(labels) >= 9
    cited = {}
    for path in (ROOT / "lurie_cert").rglob("*"):
        if path.suffix in (".py", ".c", ".h"):
            for n in re.findall(r"docs/design-notes\.md §(\d+)", path.read_text(encoding="utf-8")):
                cited.setdefault(n, path.name)
    assert cited, "the package cites the design notes"
    missing = {n: where for n, where in cited.items() if n not in labels}
    assert not missing, missing
