"""The benchmark suite (examples/suite): files, [meta], and what each problem is.

The expensive checks (thousands of exact solves, 2^12 vertex LPs) are in
examples/suite/check_suite.py; here every file is loaded and checked at a
few states, and the data is compared with its sources where a closed form
exists (zero-order hold, the published matrices).
"""

from __future__ import annotations

import importlib.util
import re

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import linprog

from conftest import ROOT
from lurie_cert.errors import DimensionError, InputError, SolverFailure
from lurie_cert.exact import solve_exact
from lurie_cert.io import load_model, load_problem
from lurie_cert.mpc import condense
from lurie_cert.network import implicit_network, obstruction
from lurie_cert.suite import KINDS, META_KEYS, SUITE_DIR, load_suite_problem, suite_paths

SUITE = ROOT / "examples" / "suite"
PATHS = suite_paths(SUITE)
REQUIRED = {"seed", "afti16", "afti16_pitch", "masses", "masses_state", "quadcopter",
            "double_integrator", "double_integrator_state", "masses_long"}


def _load(stem):
    return load_suite_problem(SUITE / f"{stem}.toml")


def _box_states(meta, k, seed):
    lo, hi = meta["state_box_lo"], meta["state_box_hi"]
    return lo + np.random.default_rng(seed).random((k, lo.size)) * (hi - lo)


def _lp_feasible(qp, x):
    r = linprog(np.zeros(qp.nu), A_ub=qp.G, b_ub=qp.S_u @ x + qp.w,
                bounds=[(None, None)] * qp.nu, method="highs")
    return r.status == 0


def test_default_directory_is_the_checkout():
    assert SUITE_DIR == SUITE
    assert {p.stem for p in suite_paths()} >= REQUIRED


@pytest.mark.parametrize("path", PATHS, ids=[p.stem for p in PATHS])
def test_suite_file(path):
    problem, meta = load_suite_problem(path)
    # the plain loader gives the same problem: [meta] defines nothing
    plain = load_problem(path)
    for name in ("A", "B", "Q", "R", "P", "u_min", "u_max", "x_min", "x_max"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(problem, name))
    assert set(meta) == set(META_KEYS)
    assert meta["name"] == path.stem and meta["source"].strip() and meta["kind"] in KINDS
    lo, hi = meta["state_box_lo"], meta["state_box_hi"]
    assert lo.shape == hi.shape == (problem.n,) and np.all(lo < hi)
    assert path.read_text().startswith("#"), "each file starts with its comment block"

    state_bounded = np.isfinite(problem.x_min).any() or np.isfinite(problem.x_max).any()
    assert state_bounded == (meta["kind"] == "state-constrained")
    assert np.isfinite(problem.u_min).all() and np.isfinite(problem.u_max).all()

    qp = condense(problem)
    net = implicit_network(problem, scaling="jacobi")
    if meta["kind"] == "input-bounded":
        # one unit per input component and stage; the unit Gram matrix is H^-1: no obstruction
        assert net.n_units == qp.nu == problem.N * problem.m
        assert obstruction(net) is None
        assert np.linalg.eigvalsh(net.M).min() > 0
    else:
        # more units than decision variables: D has eigenvalue 1 (DESIGN-NOTES §2)
        assert net.n_units > qp.nu
        assert np.linalg.matrix_rank(net.M) <= qp.nu

    # inside the box of states (feasible: the box lies in the feasible set)
    X = _box_states(meta, 3, seed=len(path.stem))
    try:
        sol = solve_exact(qp, X)
        assert sol.feasible.all(), sol.reason
        lam = np.asarray(sol.lam)
        # KKT at the returned points: H u + F x + G' lam = 0, lam >= 0, G u <= S_u x + w
        res = sol.u @ qp.H + X @ qp.F.T + lam @ qp.G
        assert np.abs(res).max() <= 1e-8 * max(1.0, np.abs(X @ qp.F.T).max())
        assert lam.min() >= 0
        assert (sol.u @ qp.G.T - X @ qp.S_u.T - qp.w).max() <= 1e-8
    except SolverFailure:  # a degenerate optimum (state bounds): settle feasibility by LP
        assert meta["kind"] == "state-constrained"
        assert all(_lp_feasible(qp, x) for x in X)


@pytest.mark.parametrize("stem", ["afti16_pitch", "double_integrator_state", "double_integrator_velocity"])
def test_small_state_boxes_lie_in_the_feasible_set(stem):
    """The feasible set is convex and contains 0: the box is inside iff its vertices are feasible."""
    problem, meta = _load(stem)
    qp = condense(problem)
    lo, hi = meta["state_box_lo"], meta["state_box_hi"]
    n = problem.n
    bits = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1
    assert all(_lp_feasible(qp, v) for v in lo + bits * (hi - lo))
    # and the boxes are not trivially small: a little beyond a vertex is infeasible somewhere
    outside = [2.5 * (lo + b * (hi - lo)) for b in bits]
    assert not all(_lp_feasible(qp, v) for v in outside)


def test_seed_is_the_paper_problem():
    problem, meta = _load("seed")
    paper = load_problem(ROOT / "examples" / "paper.toml")
    for name in ("A", "B", "Q", "R", "P", "u_min", "u_max"):
        np.testing.assert_array_equal(getattr(problem, name), getattr(paper, name))
    assert problem.N == paper.N == 10
    np.testing.assert_array_equal(meta["state_box_hi"], [200.0, 200.0])


AFTI_AC = np.array([[-0.0151, -60.5651, 0, -32.174], [-0.0001, -1.3411, 0.9929, 0],
                    [0.00018, 43.2541, -0.86939, 0], [0, 0, 1, 0]])
AFTI_BC = np.array([[-2.516, -13.136], [-0.1689, -0.2514], [-17.251, -1.5766], [0, 0]])


def test_afti16_is_the_zoh_of_the_demo_model():
    problem, _ = _load("afti16")
    C = np.array([[0, 1, 0, 0], [0, 0, 0, 1.0]])
    # zero-order hold in closed form (Ac is invertible): A = e^{Ac Ts}, B = Ac^-1 (A - I) Bc,
    # independent of the augmented-matrix exponential that make_suite.py uses
    Ad = scipy.linalg.expm(0.05 * AFTI_AC)
    Bd = np.linalg.solve(AFTI_AC, Ad - np.eye(4)) @ AFTI_BC
    np.testing.assert_allclose(problem.A, Ad, rtol=0, atol=1e-14)
    # the solve with Ac (condition number 1.2e6) costs about six digits
    np.testing.assert_allclose(problem.B, Bd, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(problem.Q, C.T @ np.diag([100.0, 100.0]) @ C)
    assert max(abs(np.linalg.eigvals(problem.A))) > 1.3  # open-loop unstable (pole +5.45 rad/s)
    np.testing.assert_array_equal(problem.u_max, [25.0, 25.0])
    pitch, _ = _load("afti16_pitch")
    # the demo's bounded output is y1 = x2, the attack angle: the only finite state bound
    np.testing.assert_array_equal(np.isfinite(pitch.x_max), [False, True, False, False])
    assert pitch.x_max[1] == 0.5 and pitch.x_min[1] == -0.5


def test_masses_are_wang_boyd():
    problem, _ = _load("masses")
    K = -2 * np.eye(6) + np.eye(6, k=1) + np.eye(6, k=-1)
    Ac = np.block([[np.zeros((6, 6)), np.eye(6)], [K, np.zeros((6, 6))]])
    Bc = np.vstack([np.zeros((6, 3)), [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, 0, 1], [0, -1, 0], [0, 0, -1]]])
    # the source's own formula: A = expm(Ts Ac), B = Ac^-1 (A - I) Bc
    A = scipy.linalg.expm(0.5 * Ac)
    np.testing.assert_allclose(problem.A, A, rtol=0, atol=1e-14)
    np.testing.assert_allclose(problem.B, np.linalg.solve(Ac, A - np.eye(12)) @ Bc, rtol=0, atol=1e-13)
    np.testing.assert_allclose(abs(np.linalg.eigvals(problem.A)), 1.0, atol=1e-12)  # undamped
    assert problem.N == 30 and _load("masses_long")[0].N * 3 >= 200
    np.testing.assert_array_equal(problem.P, np.eye(12))  # the source's Qf = Q
    state, _ = _load("masses_state")
    np.testing.assert_array_equal(state.x_max, np.full(12, 4.0))
    pos, _ = _load("masses_position")
    np.testing.assert_array_equal(pos.x_max, np.r_[np.full(6, 4.0), np.full(6, np.inf)])


def test_quadcopter_is_the_osqp_example():
    problem, _ = _load("quadcopter")
    assert problem.A[3, 0] == 0.0488 and problem.B[11, 0] == 0.2107 and problem.A.shape == (12, 12)
    Q = np.diag([0, 0, 10, 10, 10, 10, 0, 0, 0, 5, 5, 5.0])
    np.testing.assert_array_equal(problem.Q, Q)
    np.testing.assert_array_equal(problem.P, Q)  # QN = Q, given explicitly
    np.testing.assert_array_equal(problem.R, 0.1 * np.eye(4))
    np.testing.assert_allclose(problem.u_min, 9.6 - 10.5916, rtol=0, atol=1e-15)
    np.testing.assert_allclose(problem.u_max, 13.0 - 10.5916, rtol=0, atol=1e-15)
    assert problem.x_min[5] == -1.0 and problem.x_max[0] == np.pi / 6 and problem.N == 10


def test_double_integrator_state_bounds_do_not_change_the_law():
    """|x| <= 10 only shrinks the feasible set (measured in check_suite.py); x2 >= -1 changes the law."""
    free, meta = _load("double_integrator")
    boxed, bmeta = _load("double_integrator_state")
    vel, vmeta = _load("double_integrator_velocity")
    X = _box_states(bmeta, 40, seed=1)
    a, b = solve_exact(condense(free), X), solve_exact(condense(boxed), X)
    assert b.feasible.all()
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
    X = _box_states(vmeta, 40, seed=2)
    a, c = solve_exact(condense(free), X), solve_exact(condense(vel), X)
    assert c.feasible.all()
    assert np.abs(a.u - c.u).max(axis=1).max() > 0.1


# --------------------------------------------------------------------------
# the [meta] table in the loaders, and refusals
# --------------------------------------------------------------------------

_GOOD = ("[system]\nA = [[1.0, 1.0], [0.0, 1.0]]\nB = [[0.0], [1.0]]\n[cost]\nQ = [[1.0, 0.0], [0.0, 1.0]]\n"
         "R = [[1.0]]\n[horizon]\nN = 3\n[constraints]\nu_min = [-1.0]\nu_max = [1.0]\n")
_META = ('[meta]\nname = "p"\nsource = "test"\nkind = "input-bounded"\n'
         "state_box_lo = [-1.0, -1.0]\nstate_box_hi = [1.0, 1.0]\n")


def test_loaders_ignore_meta(tmp_path):
    plain, meta = tmp_path / "plain.toml", tmp_path / "p.toml"
    plain.write_text(_GOOD)
    meta.write_text(_GOOD + _META)
    a, b = condense(load_problem(plain)), condense(load_problem(meta))
    np.testing.assert_array_equal(a.H, b.H)
    A, B, N, bounds = load_model(meta)
    assert N == 3 and np.asarray(A).shape == (2, 2) and "Q" not in bounds
    problem, m = load_suite_problem(meta)
    assert m["kind"] == "input-bounded"
    other = tmp_path / "other.toml"
    other.write_text(_GOOD + _META.replace("[meta]", "[metadata]"))
    with pytest.raises(InputError, match=r"unknown table \[metadata\]"):
        load_problem(other)


@pytest.mark.parametrize("edit,error,needle", [
    (lambda m: "", InputError, "no [meta] table"),
    (lambda m: m.replace('source = "test"\n', ""), InputError, "missing source"),
    (lambda m: m + "notes = 1\n", InputError, "unknown entries notes"),
    (lambda m: m.replace("input-bounded", "bounded"), InputError, "kind must be one of"),
    (lambda m: m.replace("input-bounded", "state-constrained"), InputError, "has no finite state bound"),
    (lambda m: m.replace("[-1.0, -1.0]", "[-1.0]"), DimensionError, "must have 2 entries"),
    (lambda m: m.replace("[-1.0, -1.0]", "[2.0, -1.0]"), InputError, "state_box_lo[0] > state_box_hi[0]"),
    (lambda m: m.replace("[-1.0, -1.0]", '["a", -1.0]'), InputError, "list of numbers"),
])
def test_bad_meta_is_refused(tmp_path, edit, error, needle):
    path = tmp_path / "p.toml"
    path.write_text(_GOOD + edit(_META))
    with pytest.raises(error) as info:
        load_suite_problem(path)
    assert needle in str(info.value)


def test_state_constrained_kind_is_checked(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(_GOOD + "x_max = [5.0, 5.0]\n" + _META)
    with pytest.raises(InputError, match="has finite state bounds"):
        load_suite_problem(path)


def test_missing_suite_directory(tmp_path):
    with pytest.raises(InputError, match="no benchmark suite here"):
        suite_paths(tmp_path / "nowhere")
    with pytest.raises(InputError, match="no .toml problem files"):
        suite_paths(tmp_path)


def test_files_are_what_make_suite_writes(tmp_path):
    """The .toml files are generated: editing them by hand would be undone by make_suite.py."""
    spec = importlib.util.spec_from_file_location("make_suite", SUITE / "make_suite.py")
    make_suite = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_suite)
    written = make_suite.main(tmp_path)
    assert {p.name for p in written} == {p.name for p in PATHS}
    for p in written:
        _assert_same_up_to_rounding(p.read_text(), (SUITE / p.name).read_text(), p.name)


_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def _assert_same_up_to_rounding(new, old, name):
    """Same text, with every number equal to a few ulps.

    The matrices come from ``scipy.linalg.expm``, whose last digit changes
    between releases; a byte-for-byte comparison would test scipy, not the file.
    """
    assert _NUMBER.sub("#", new) == _NUMBER.sub("#", old), f"{name}: text differs"
    a = np.array([float(t) for t in _NUMBER.findall(new)])
    b = np.array([float(t) for t in _NUMBER.findall(old)])
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15, err_msg=name)
