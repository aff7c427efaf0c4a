"""reports/benchmarks.py: a smoke run on the seed, and its solver forms against the exact MPC.

No timing is asserted (timed tests are not allowed): the run must write the
report with the seed's row, a DAQP column, and zero unsound states; the
two-sided form handed to DAQP and OSQP must give the exact MPC's solution.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from lurie_cert.exact import solve_exact
from lurie_cert.mpc import as_qp
from lurie_cert.suite import load_suite_problem

SCRIPT = ROOT / "reports" / "benchmarks.py"
SUITE = ROOT / "examples" / "suite"


def _script():
    spec = importlib.util.spec_from_file_location("benchmarks_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_quick_run_writes_the_report(tmp_path):
    pytest.importorskip("daqp")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--problems", "seed", "--no-ppopt",
                           "--no-c-export", "--out", str(tmp_path)], capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = (tmp_path / "benchmarks.md").read_text()
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("| problem | kind | whole command"))
    assert "DAQP C solve" in header and "DAQP Python call" in header
    at = lines.index(header)
    speed = [line for line in lines[at:] if line.startswith("| seed | input-bounded |")][:1]
    assert len(speed) == 1
    cells = [c.strip() for c in speed[0].strip("|").split("|")]
    assert len(cells) == len(header.strip("|").split("|"))
    daqp_c = cells[header.strip("|").split("|").index(" DAQP C solve ")]
    assert daqp_c.split()[1] == "µs" and float(daqp_c.split()[0]) > 0
    # the headline: whole command / DAQP and kernel / DAQP as numbers, with a verdict against the target
    top = next(line for line in lines if line.startswith("| problem | kind | states |"))
    names = [c.strip() for c in top.strip("|").split("|")]
    row = next(line for line in lines if line.startswith("| seed | input-bounded | 2e4 |"))
    vals = dict(zip(names, (c.strip() for c in row.strip("|").split("|"))))
    assert float(vals["**whole / DAQP**"].strip("*")) > 0 and float(vals["**kernel / DAQP**"].strip("*")) > 0
    assert vals["target whole / DAQP"] == "<= 0.2"
    assert vals["verdict"].startswith(("met", "**missed by"))
    assert "load average" in text  # the machine's load (uptime) is recorded
    soundness = next(line for line in lines if line.startswith("| seed | 10 | certified |"))
    assert "**0** of" in soundness  # no state with a reported bound below its actual error
    width = None  # every row of every table has its header's number of cells
    for line in lines:
        if not line.startswith("|"):
            width = None
            continue
        cells = len(line.strip().strip("|").split("|"))
        if width is None:
            width = cells
        assert cells == width, line
    for fig in ("bench_speed", "bench_ratio", "bench_work"):
        assert (tmp_path / "figures" / f"{fig}.png").stat().st_size > 0


@pytest.mark.parametrize("stem", ["seed", "double_integrator_state"])
def test_solver_form_matches_the_exact_mpc(stem):
    """The simple-bound / two-sided form given to DAQP is the same QP: same solution at random states."""
    pytest.importorskip("daqp")
    bench = _script()
    problem, meta = load_suite_problem(SUITE / f"{stem}.toml")
    qp = as_qp(problem)
    form = bench.solver_form(qp)
    X = np.random.default_rng(5).uniform(meta["state_box_lo"], meta["state_box_hi"], (40, problem.n))
    exact = np.asarray(solve_exact(qp, X).u)
    res = bench.daqp_times(qp, form, X, exact[:, : qp.m], pin=bench.Pinning(None))
    assert res["not_optimal"] == 0
    assert res["err"] < 1e-8
    if stem == "seed":
        # input bounds only: every row is a simple bound |u_i| <= 10, no general row (A empty)
        assert form["simple_only"]
        np.testing.assert_array_equal(form["ub"], np.full(qp.nu, 10.0))
        np.testing.assert_array_equal(form["lb"], np.full(qp.nu, -10.0))
    else:
        # the 19 state rows that depend on u come in +/- pairs: 19 two-sided rows, all finite
        assert not form["simple_only"]
        assert form["A"].shape == (19, qp.nu)
        assert np.isfinite(form["l0"]).all()
    # the form holds exactly the rows of G u <= S_u x + w that depend on u: rebuild them
    G, S, w = (np.asarray(a) for a in (qp.G, qp.S_u, qp.w))
    rebuilt = []
    for j in range(qp.nu):
        e = np.eye(qp.nu)[j]
        if np.isfinite(form["ub"][j]):
            rebuilt.append(np.concatenate([e, np.zeros(qp.n), [form["ub"][j]]]))
        if np.isfinite(form["lb"][j]):
            rebuilt.append(np.concatenate([-e, np.zeros(qp.n), [-form["lb"][j]]]))
    for a, ux, u0, lx, l0 in zip(form["A"], form["Ux"], form["u0"], form["Lx"], form["l0"]):
        rebuilt.append(np.concatenate([a, -ux, [u0]]))
        if np.isfinite(l0):
            rebuilt.append(np.concatenate([-a, lx, [-l0]]))
    rows = qp.network_rows
    original = np.hstack([G[rows], -S[rows], w[rows, None]])
    key = lambda M: M[np.lexsort(np.round(M, 12).T[::-1])]  # noqa: E731
    rebuilt = np.array(rebuilt)
    assert rebuilt.shape == original.shape
    np.testing.assert_allclose(key(rebuilt), key(original), rtol=0, atol=1e-12)
