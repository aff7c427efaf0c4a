"""Every ``examples/*.py`` runs as a script, and what it prints agrees with theory.

Each script (not ``examples/suite/``, which holds problem files) runs in a
fresh interpreter in a temporary directory (so files it writes land there),
with one BLAS thread and ``LURIE_CERT_QUICK=1``: a slow example (more than
a minute) must honour it with a reduced run (``converse_mlp.py`` does; it
also takes ``--quick``).  Every script must exit 0 without a traceback.
Where an example prints a computed value beside its theoretical one,
:data:`CHECKS` holds a check of that line: a check whose line is missing
fails, so a changed example updates its check here.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted(p for p in (ROOT / "examples").glob("*.py"))
TIMEOUT = 240  # seconds, per example (each takes under 10 s of CPU in quick mode)
NUM = r"([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)"


def _algorithms(out: str) -> None:
    # Gradient with step 2/(L+m): rate (kappa-1)/(kappa+1) exactly (Lessard et al. 2016, section 4.4).
    grads = re.findall(rf"gradient, step 2/\(L\+m\).*?circle\s+{NUM}\s+lower bound {NUM}\s+theory {NUM}", out)
    assert len(grads) >= 1, out
    for rate, lower, theory in (tuple(map(float, g)) for g in grads):
        assert lower <= rate + 1e-9 and abs(rate - theory) <= 5e-4
    # Every certified rate is at least its lower bound; the limit cycle is never certified.
    for rate, lower in re.findall(rf"\s{NUM}\s+lower bound {NUM}", out):
        assert float(lower) <= float(rate) + 1e-9
    cycle = [line for line in out.splitlines() if "limit cycle" in line and "lower bound" in line]
    assert cycle and all("not certified" in line for line in cycle), out


def _quickstart(out: str) -> None:
    m = re.search(rf"circle rate at K = 0: {NUM}\s+theory \|\|D\|\|_2 = {NUM}\s+vertex lower bound {NUM}", out)
    assert m, out
    rate, theory, lower = map(float, m.groups())
    # K = 0, symmetric D: the circle rate is ||D||_2, reached at the all-ones vertex.
    assert abs(rate - theory) <= 1e-4 and lower <= rate + 1e-9
    assert "no certificate over the whole slope class can exist" in out
    m = re.search(r"exact first moves: \[([^\]]*)\]\s+unrolled, \d+ layers: \[([^\]]*)\]", out)
    assert m and m.group(1).split() == m.group(2).split(), out
    # The built network: the measured error on fresh states is within its certified bound and the tolerance.
    m = re.search(rf"error bound {NUM}; measured max error on \d+ states {NUM} \(must be <= {NUM}\)", out)
    assert m, out
    bound, err, tol = map(float, m.groups())
    assert err <= bound <= tol


def _converse_mlp(out: str) -> None:
    # Quick mode trains a poor MLP on purpose: check that each stage ran and reported, not the numbers.
    for stage in ("MLP 64x64 ReLU", "recover_from_network", "recovered MPC vs the true MPC", "R recovered"):
        assert stage in out, (stage, out)


CHECKS = {"algorithms.py": _algorithms, "quickstart.py": _quickstart, "converse_mlp.py": _converse_mlp}


def test_every_example_has_a_check():
    assert EXAMPLES, "no examples/*.py"
    assert {p.name for p in EXAMPLES} == set(CHECKS), "add the new example's check to CHECKS"


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(script, tmp_path):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               LURIE_CERT_QUICK="1", MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=TIMEOUT)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 0, r.stderr
    CHECKS[script.name](r.stdout)
