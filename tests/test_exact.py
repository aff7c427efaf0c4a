"""The exact QP solve (lurie_cert.exact) against an independent cvxpy solve and KKT check."""

import numpy as np
import pytest

from lurie_cert.errors import DimensionError, InfeasibleStateError, InputError
from lurie_cert.exact import solve_exact
from lurie_cert.mpc import QP, MPCProblem, condense


@pytest.mark.parametrize("seed,n,m,N,state_bounds", [
    (20, 2, 1, 4, False), (21, 3, 2, 5, False), (22, 2, 2, 6, True), (23, 4, 1, 4, True), (24, 3, 2, 3, True),
])
def test_exact_matches_qp_solver_and_kkt(seed, n, m, N, state_bounds, make_problem, qp_solve, kkt,
                                         sparse_mpc, find_feasible):
    p = make_problem(seed, n, m, N, state_bounds=state_bounds)
    qp = condense(p)
    X, _ = find_feasible(p, sparse_mpc(p), np.random.default_rng(seed), 5, scale=4.0)
    sol = solve_exact(qp, X)
    assert sol.feasible.all() and sol.reason == ("",) * len(X)
    assert np.all(sol.kkt_residual <= 1e-9)
    u_range = np.max(p.u_max - p.u_min)
    n_active = 0
    for k, x in enumerate(X):
        u_ref = qp_solve(qp, x)
        assert np.abs(sol.u[k] - u_ref).max() <= 1e-8 * u_range
        assert kkt(qp, x, sol.u[k]) <= 1e-10
        # the reported multipliers satisfy the KKT conditions themselves
        lam = sol.lam[k]
        slack = qp.S_u @ x + qp.w - qp.G @ sol.u[k]
        assert lam.min() >= 0
        assert np.abs(qp.H @ sol.u[k] + qp.F @ x + qp.G.T @ lam).max() <= 1e-9 * max(1.0, np.abs(qp.F @ x).max())
        assert np.abs(lam * slack).max() <= 1e-9 * max(1.0, np.abs(lam).max())
        n_active += int((lam > 0).sum())
    assert n_active > 0
    np.testing.assert_array_equal(sol.first_move, sol.u[:, :m])


def test_exact_on_seed_example(paper_problem, qp_solve, kkt):
    qp = condense(paper_problem)
    X = np.array([[-200.0, -200.0], [50.0, -20.0], [0.0, 0.0], [1.0, 2.0]])
    sol = solve_exact(qp, X)
    for k, x in enumerate(X):
        assert np.abs(sol.u[k] - qp_solve(qp, x)).max() <= 1e-8 * 20
        assert kkt(qp, x, sol.u[k]) <= 1e-12
    np.testing.assert_array_equal(sol.u[2], 0.0)
    assert sol.u[0, 0] == pytest.approx(10.0, abs=1e-12)  # saturated at the upper bound
    # interior point: the unconstrained law
    np.testing.assert_allclose(sol.u[3], -np.linalg.solve(qp.H, qp.F @ X[3]), rtol=1e-12)


def test_dependent_active_rows_still_give_exact_u(qp_solve, kkt):
    """Duplicated constraint rows make the multipliers non-unique; u is still exact."""
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    F = np.array([[1.0], [0.3]])
    G = np.array([[1.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    S_u = np.zeros((5, 1))
    w = np.array([0.5, 0.5, 1.0, 2.0, 1.5])
    qp = QP.from_arrays(H, F, G, S_u, w)
    X = np.array([[-4.0], [-10.0], [3.0]])
    sol = solve_exact(qp, X)
    assert sol.feasible.all()
    for k, x in enumerate(X):
        assert np.abs(sol.u[k] - qp_solve(qp, x)).max() <= 1e-8
        assert kkt(qp, x, sol.u[k]) <= 1e-12
    assert sol.u[0, 0] == pytest.approx(0.5, abs=1e-12)


def _boxed_problem():
    return MPCProblem.from_arrays([[1.0, 0.1], [0.0, 1.0]], [[0.0], [1.0]], np.eye(2), [[1.0]], N=3,
                                  u_min=-1, u_max=1, x_min=[-1, -1], x_max=[1, 1])


def test_infeasible_states_are_reported_not_approximated():
    p = _boxed_problem()
    X = np.array([[0.5, 0.5], [5.0, 5.0], [0.95, 0.9], [0.0, 0.0]])
    sol = solve_exact(p, X)
    np.testing.assert_array_equal(sol.feasible, [True, False, False, True])
    assert np.isnan(sol.u[1]).all() and np.isnan(sol.lam[2]).all()
    # x_1[0] = x[0] + 0.1 x[1] > 1 whatever the input
    assert "x[1][0] <= 1" in sol.reason[1]
    assert sol.reason[0] == "" and sol.reason[3] == ""
    with pytest.raises(InfeasibleStateError) as info:
        solve_exact(p, X, raise_infeasible=True)
    np.testing.assert_array_equal(info.value.states, [1, 2])
    assert "state 1" in str(info.value)


def test_infeasible_through_the_input_coupled_rows():
    """Infeasible although every state-only row holds: the solver must say so."""
    p = MPCProblem.from_arrays([[0.9, 0.0], [0.0, 0.8]], [[1.0], [1.0]], np.eye(2), [[1.0]], N=1,
                               x_min=[-1, -1], x_max=[1, 1])
    # x_1 = A x + u [1, 1]: at x = [-1.5, 1.5] it needs u >= 0.35 and u <= -0.2
    sol = solve_exact(p, [[0.0, 0.5], [-1.5, 1.5]])
    np.testing.assert_array_equal(sol.feasible, [True, False])
    assert "infeasible" in sol.reason[1]


def test_result_is_readonly():
    sol = solve_exact(_boxed_problem(), [[0.1, 0.2]])
    for a in (sol.u, sol.lam, sol.feasible, sol.kkt_residual):
        with pytest.raises(ValueError):
            a[0] = 0


@pytest.mark.parametrize("X,exc,text", [
    ([[0.1, 0.2, 0.3]], DimensionError, "2 columns"),
    ([[np.nan, 0.0]], InputError, "not finite"),
    ([[0.0, 0.0], [np.inf, 0.0]], InputError, "state 1"),
])
def test_bad_states_are_refused(X, exc, text):
    with pytest.raises(exc, match=text):
        solve_exact(_boxed_problem(), X)


def test_degenerate_suite_states_are_solved_exactly():
    """Two states where the first reading of the interior-point active set fails (a regular vertex with
    20 tight rows on 20 variables, and a degenerate optimum with 16 tight rows of rank 15)."""
    import sys
    from pathlib import Path

    from lurie_cert import _qp
    from lurie_cert.mpc import condense
    from lurie_cert.suite import load_suite_problem

    suite = Path(__file__).resolve().parent.parent / "examples" / "suite"
    sys.path.insert(0, str(suite))
    try:
        from check_suite import HARD_STATES
    finally:
        sys.path.remove(str(suite))
    for stem, x in HARD_STATES:
        problem, _ = load_suite_problem(suite / f"{stem}.toml")
        sol = solve_exact(problem, np.array(x)[None])
        assert sol.feasible[0] and sol.kkt_residual[0] <= _qp.KKT_TOL
        qp = condense(problem)
        lam = np.asarray(sol.lam)[0]
        assert lam.min() >= -1e-12 and np.abs(qp.H @ sol.u[0] + qp.F @ x + qp.G.T @ lam).max() <= 1e-8
