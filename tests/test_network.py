"""Implicit and unrolled networks (lurie_cert.network).

References: an independent cvxpy + Clarabel solve of the condensed QP, an
independent KKT check, multipliers recovered by non-negative least squares
and a hand-written unrolled iteration.
"""

import numpy as np
import pytest
import scipy.optimize

from lurie_cert.errors import DimensionError, InfeasibleStateError, InputError
from lurie_cert.mpc import MPCProblem, condense
from lurie_cert.exact import fixed_point
from lurie_cert.network import as_gain, implicit_network, scaling_vector, unroll

FORMS = ("paper", "merged")
# (seed, n, m, N, state_bounds)
NET_CASES = [(30, 2, 1, 4, False), (31, 3, 2, 5, False), (32, 2, 2, 6, True), (33, 4, 1, 4, True),
             (34, 3, 2, 3, True)]
SEED_STATES = np.array([[-200.0, -200.0], [50.0, -20.0]])


def _case(make_problem, sparse_mpc, find_feasible, seed, n, m, N, state_bounds, count=5):
    p = make_problem(seed, n, m, N, state_bounds=state_bounds)
    X, _ = find_feasible(p, sparse_mpc(p), np.random.default_rng(seed), count, scale=4.0)
    assert len(X) == count
    return p, condense(p), X


def _nnls_multipliers(qp, x, u):
    """Multipliers of the QP at (x, u) by NNLS on the active rows (independent of lurie_cert)."""
    G = np.asarray(qp.G)
    b = qp.S_u @ x + qp.w
    active = np.flatnonzero(b - G @ u <= 1e-7 * max(1.0, np.abs(b).max()))
    lam = np.zeros(G.shape[0])
    if active.size:
        lam[active] = scipy.optimize.nnls(G[active].T, -(qp.H @ u + qp.F @ x))[0]
    return lam


def _reference_unroll(net, x, V0, K, depth):
    """w[j+1] = K w[j] + (I - K)(D σ(w[j]) + ζ), written out for one state."""
    lo, hi = (t[0] for t in net.thresholds(x[None, :]))
    zeta = net.zeta(x[None, :])[0]
    I = np.eye(net.n_units)
    w = V0.copy()
    for _ in range(depth):
        s = w - np.clip(w, lo, hi)
        w = K @ w + (I - K) @ (net.D @ s + zeta)
    s = w - np.clip(w, lo, hi)
    return w, net.Yf @ x + net.Wf @ s


# --------------------------------------------------------------------------
# the exact implicit network
# --------------------------------------------------------------------------

@pytest.mark.parametrize("seed,n,m,N,state_bounds", NET_CASES)
def test_fixed_point_is_exact_for_both_formulations(seed, n, m, N, state_bounds, make_problem,
                                                    sparse_mpc, find_feasible, qp_solve, kkt):
    p, qp, X = _case(make_problem, sparse_mpc, find_feasible, seed, n, m, N, state_bounds)
    u_range = np.max(p.u_max - p.u_min)
    U_ref = np.array([qp_solve(qp, x) for x in X])
    outputs = {}
    for form in FORMS:
        net = implicit_network(qp, formulation=form, scaling="jacobi")
        V, U, sol = fixed_point(net, X)
        zscale = max(1.0, np.abs(net.zeta(X)).max())
        assert np.abs(net.residual(X, V)).max() <= 1e-10 * zscale
        lo, hi = net.thresholds(X)
        u_net = net.output(X, net.activation(V, lo, hi))  # u = Y_f x + W_f σ(v*)
        assert np.abs(u_net - U_ref).max() <= 1e-8 * u_range
        assert np.abs(u_net - U).max() <= 1e-10 * u_range
        for k, x in enumerate(X):
            assert kkt(qp, x, u_net[k]) <= 1e-10
        outputs[form] = u_net
    np.testing.assert_allclose(outputs["paper"], outputs["merged"], rtol=0, atol=1e-10 * u_range)


@pytest.mark.parametrize("seed,n,m,N,state_bounds", NET_CASES[1:4])
@pytest.mark.parametrize("form", FORMS)
def test_network_equation_holds_at_independent_solution(seed, n, m, N, state_bounds, form, make_problem,
                                                        sparse_mpc, find_feasible, qp_solve):
    """v = D σ(v) + ζ(x) with σ built from the reference QP's own multipliers (lem:imp_NN, §3)."""
    p, qp, X = _case(make_problem, sparse_mpc, find_feasible, seed, n, m, N, state_bounds, count=3)
    net = implicit_network(qp, formulation=form, scaling="jacobi")
    for x in X:
        u = qp_solve(qp, x)
        # polish the multipliers on the reference u (NNLS on active rows)
        lam = _nnls_multipliers(qp, x, u)
        sigma = np.array([(lam[a] - (c * lam[b] if b >= 0 else 0.0)) for a, b, c in net.units]) / net.scale
        v = net.D @ sigma + net.zeta(x[None, :])[0]
        lo, hi = (t[0] for t in net.thresholds(x[None, :]))
        np.testing.assert_allclose(net.activation(v, lo, hi), sigma, rtol=0, atol=1e-6)
        np.testing.assert_allclose(net.Yf @ x + net.Wf @ sigma, u, rtol=0, atol=1e-6)


def test_paper_activation_is_relu(paper_problem):
    net = implicit_network(paper_problem, formulation="paper", scaling="none")
    V = np.random.default_rng(0).standard_normal((3, net.n_units))
    lo, hi = net.thresholds(np.zeros((3, 2)))
    np.testing.assert_array_equal(net.activation(V, lo, hi), np.maximum(V, 0))
    # and the paper's matrices (lem:imp_NN), our F
    qp = condense(paper_problem)
    Hinv = np.linalg.inv(qp.H)
    np.testing.assert_allclose(net.D, np.eye(20) - qp.G @ Hinv @ qp.G.T, atol=1e-12)
    np.testing.assert_allclose(net.Zx, -(qp.S_u + qp.G @ Hinv @ qp.F), atol=1e-12)
    np.testing.assert_allclose(net.z0, -qp.w)
    np.testing.assert_allclose(net.Wf, -Hinv @ qp.G.T)
    np.testing.assert_allclose(net.Yf, -Hinv @ qp.F)


def test_state_bound_thresholds_move_with_x():
    p = MPCProblem.from_arrays([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]], np.eye(2), [[1.0]], N=3,
                               u_min=-1, u_max=1, x_min=[-2, -2], x_max=[2, 2])
    net = implicit_network(p, formulation="merged", scaling="none")
    X = np.array([[0.0, 0.0], [1.0, -1.0]])
    lo, hi = net.thresholds(X)
    assert np.all(lo < hi)
    moving = np.any(net.hix != 0, axis=1)
    assert moving.any() and (~moving).any()  # state rows move, input rows do not
    assert np.all(hi[0, moving] != hi[1, moving])
    np.testing.assert_array_equal(hi[0, ~moving], hi[1, ~moving])
    assert net.n_units == 3 * 3  # one unit per two-sided bound: u, x[0], x[1] per stage


def test_parallel_rows_of_different_bounds(qp_solve, kkt):
    """B = [0; 1]: the bound on x_1[1] is parallel to the bound on u_0, one-sided each.

    The merged network pairs them into one two-sided unit -6 - x[0] <= u_0 <= 1.
    """
    A = [[4 / 3, -2 / 3], [1.0, 0.0]]
    p = MPCProblem.from_arrays(A, [[0.0], [1.0]], np.eye(2), [[1.0]], N=4,
                               u_max=[1.0], x_min=[-np.inf, -6.0])
    qp = condense(p)
    merged = implicit_network(qp, formulation="merged", scaling="none")
    assert merged.labels[0] == "u[0][0] <= 1 and x[1][1] >= -6"
    X = np.array([[4.0, -7.0], [-6.0, -2.0], [-7.0, -8.0], [-6.0, -3.0], [0.0, 0.0]])
    for form in FORMS:
        net = implicit_network(qp, formulation=form, scaling="jacobi")
        V, U, sol = fixed_point(net, X)
        assert np.abs(net.residual(X, V)).max() <= 1e-10 * max(1.0, np.abs(net.zeta(X)).max())
        for k, x in enumerate(X):
            assert np.abs(U[k] - qp_solve(qp, x)).max() <= 1e-8 * max(1.0, np.abs(U[k]).max())
            assert kkt(qp, x, U[k]) <= 1e-10
    lam = np.asarray(sol.lam)
    assert lam[0, 0] > 0 and lam[1, 1] > 0  # each side of the paired unit is active somewhere


def test_fixed_point_refuses_infeasible_states():
    p = MPCProblem.from_arrays([[1.0, 0.1], [0.0, 1.0]], [[0.0], [1.0]], np.eye(2), [[1.0]], N=3,
                               u_min=-1, u_max=1, x_min=[-1, -1], x_max=[1, 1])
    net = implicit_network(p)
    with pytest.raises(InfeasibleStateError):
        fixed_point(net, [[0.0, 0.0], [5.0, 5.0]])
    V, U, sol = fixed_point(net, [[0.0, 0.0], [5.0, 5.0]], raise_infeasible=False)
    assert np.isfinite(V[0]).all() and np.isnan(V[1]).all() and np.isnan(U[1]).all()


# --------------------------------------------------------------------------
# scaling (DESIGN-NOTES §4)
# --------------------------------------------------------------------------

def _random_scaling(net, rng):
    """A random positive vector near Jacobi, normalised so that the spectrum of the scaled M
    is centred at 1: on input-only problems (M positive definite) K = 0 is then a contraction."""
    s = rng.uniform(0.7, 1.4, net.n_units) / np.sqrt(np.diag(net.M))
    ev = np.linalg.eigvalsh(s[:, None] * net.M * s[None, :])
    return s * np.sqrt(2.0 / (ev[0] + ev[-1]))


@pytest.mark.parametrize("seed,n,m,N,state_bounds", [NET_CASES[1], NET_CASES[2]])
@pytest.mark.parametrize("form", FORMS)
def test_exact_u_invariant_under_scaling(seed, n, m, N, state_bounds, form, make_problem, sparse_mpc,
                                         find_feasible):
    p, qp, X = _case(make_problem, sparse_mpc, find_feasible, seed, n, m, N, state_bounds, count=3)
    base = implicit_network(qp, formulation=form, scaling="none")
    s = np.exp(np.random.default_rng(seed).uniform(-4.0, 4.0, base.n_units))  # any positive vector
    results = {}
    for name, scaling in (("none", "none"), ("jacobi", "jacobi"), ("auto", "auto"), ("random", s)):
        net = implicit_network(qp, formulation=form, scaling=scaling)
        V, U, _ = fixed_point(net, X)
        assert np.abs(net.residual(X, V)).max() <= 1e-10 * max(1.0, np.abs(net.zeta(X)).max())
        lo, hi = net.thresholds(X)
        results[name] = net.output(X, net.activation(V, lo, hi))
        # scaled M = diag(s) M diag(s) (DESIGN-NOTES §4)
        np.testing.assert_allclose(net.M, net.scale[:, None] * base.M * net.scale[None, :], atol=1e-10)
    jac = implicit_network(qp, formulation=form, scaling="jacobi")
    np.testing.assert_allclose(np.diag(jac.M), 1.0, rtol=1e-12)
    for name, u in results.items():
        np.testing.assert_allclose(u, results["none"], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("seed,n,m,N", [(40, 2, 1, 5), (41, 3, 2, 4), (42, 4, 1, 3)])
def test_deep_unrolled_network_reaches_u_star_whatever_the_scaling(seed, n, m, N, make_problem):
    p = make_problem(seed, n, m, N, state_bounds=False)
    qp = condense(p)
    X = 4.0 * np.random.default_rng(seed).standard_normal((6, n))
    base = implicit_network(qp, formulation="merged", scaling="none")
    _, U_star, sol = fixed_point(base, X)
    assert (np.asarray(sol.lam) > 0).any()
    s = _random_scaling(base, np.random.default_rng(seed))
    converged = []
    for name, scaling in (("none", "none"), ("jacobi", "jacobi"), ("auto", "auto"), ("random", s)):
        net = implicit_network(qp, formulation="merged", scaling=scaling)
        with np.errstate(all="ignore"):
            out = unroll(net, X, depth=3000, record=True)
        final = out.residuals[-1]
        if np.all(np.isfinite(final)) and final.max() <= 1e-10 * max(1.0, np.abs(net.zeta(X)).max()):
            np.testing.assert_allclose(out.u, U_star, rtol=0, atol=1e-8, err_msg=name)
            converged.append(name)
        else:
            # a centred spectrum of M inside (0, 2) makes K = 0 a contraction: these must converge
            assert name not in ("auto", "random"), name
    assert {"auto", "random"} <= set(converged)


def test_scaling_vector_jacobi_and_auto(paper_problem):
    net = implicit_network(paper_problem, formulation="merged", scaling="none")
    M = net.M
    jac = scaling_vector(M, "jacobi")
    np.testing.assert_allclose(jac, 1 / np.sqrt(np.diag(M)))
    auto = scaling_vector(M, "auto")
    assert np.all(auto > 0)

    def rho(s):
        return np.abs(np.linalg.eigvalsh(np.eye(len(s)) - s[:, None] * M * s[None, :])).max()

    assert rho(auto) <= rho(jac) + 1e-12  # "never worse than Jacobi for the K = 0 circle rate"
    with pytest.raises(InputError):
        scaling_vector(M, "optimal")


# --------------------------------------------------------------------------
# the seed example
# --------------------------------------------------------------------------

def test_seed_matrix_facts(paper_problem):
    """DESIGN-NOTES §2-§3, measured with the paper's P~ and input bounds only."""
    paper = implicit_network(paper_problem, formulation="paper", scaling="none")
    ev = np.linalg.eigvalsh(paper.D)
    assert paper.n_units == 20
    assert np.sum(np.abs(ev - 1.0) <= 1e-9) == 10  # the ReLU pairs: D v = v for G'v = 0

    def norm_D(scaling):
        net = implicit_network(paper_problem, formulation="merged", scaling=scaling)
        assert net.n_units == 10
        return np.abs(np.linalg.eigvalsh(net.D)).max()  # K = 0 circle rate for symmetric D

    assert norm_D("none") == pytest.approx(0.9337, abs=5e-5)
    assert norm_D(0.1 * np.ones(10)) == pytest.approx(0.99934, abs=5e-6)
    assert norm_D("jacobi") == pytest.approx(0.7968, abs=1e-4)  # measured 0.79675


@pytest.mark.parametrize("x", SEED_STATES.tolist())
def test_seed_merged_jacobi_converges_within_60_layers(paper_problem, x):
    net = implicit_network(paper_problem, formulation="merged", scaling="jacobi")
    X = np.array([x])
    _, U_star, _ = fixed_point(net, X)
    errors = [np.abs(unroll(net, X, depth=J, gain=0.0).u - U_star).max() for J in range(0, 61, 10)]
    assert errors[-1] < 1e-6
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    # the first moves saturate at these states, so the network must get the clipping right
    assert abs(U_star[0, 0]) == pytest.approx(10.0) or abs(U_star[0, 1]) == pytest.approx(10.0)


@pytest.mark.parametrize("scaling,x,layers", [
    ("jacobi", [-200.0, -200.0], 43), ("jacobi", [50.0, -20.0], 45),
    ("paper", [-200.0, -200.0], 15278), ("paper", [50.0, -20.0], 12782),
])
def test_layers_needed_match_design_notes(scaling, x, layers):
    """DESIGN-NOTES §4 (DARE terminal cost, merged, K = 0): first depth with |u - u*|_inf < 1e-6."""
    p = MPCProblem.from_arrays([[4 / 3, -2 / 3], [1.0, 0.0]], [[0.0], [1.0]], [[1.0, -2 / 3], [-2 / 3, 1.5]],
                               [[1.0]], N=10, u_min=-10, u_max=10)
    net = implicit_network(p, formulation="merged", scaling="jacobi" if scaling == "jacobi" else 0.1 * np.ones(10))
    X = np.array([x])
    _, U_star, _ = fixed_point(net, X)
    before = unroll(net, X, depth=layers - 1)
    after = unroll(net, X, depth=1, V0=before.V)
    assert np.abs(before.u - U_star).max() >= 1e-6
    assert np.abs(after.u - U_star).max() < 1e-6


@pytest.mark.parametrize("form", FORMS)
def test_residual_record_goes_to_zero(paper_problem, form):
    net = implicit_network(paper_problem, formulation=form, scaling="jacobi")
    out = unroll(net, SEED_STATES, depth=200, record=True)
    assert out.residuals.shape == (201, 2)
    assert out.residuals[-1].max() <= 1e-9
    assert np.all(out.residuals[0] > 1)  # cold start is far from the fixed point


# --------------------------------------------------------------------------
# the unrolling gain K
# --------------------------------------------------------------------------

def _gains(p, rng):
    M = 0.3 * rng.standard_normal((p, p)) / np.sqrt(p)
    return {"zero": 0.0, "scalar": 0.4, "negative": -0.5, "diagonal": rng.uniform(-0.5, 0.5, p),
            "full": M}


@pytest.mark.parametrize("form", FORMS)
def test_fixed_point_is_fixed_for_every_gain(paper_problem, form, make_problem):
    """One layer of the unrolled map leaves v* in place, for any K (scalar, diagonal, full)."""
    rng = np.random.default_rng(7)
    for problem, X in ((paper_problem, SEED_STATES),
                       (make_problem(34, 3, 2, 3, state_bounds=True), np.zeros((1, 3)))):
        net = implicit_network(problem, formulation=form, scaling="jacobi")
        V_star, U_star, _ = fixed_point(net, X)
        scale = max(1.0, np.abs(V_star).max())
        for name, K in _gains(net.n_units, rng).items():
            for depth in (1, 3):
                out = unroll(net, X, depth=depth, gain=K, V0=V_star)
                assert np.abs(out.V - V_star).max() <= 1e-12 * scale, name
                assert np.abs(out.u - U_star).max() <= 1e-12 * max(1.0, np.abs(U_star).max()), name


@pytest.mark.parametrize("form", FORMS)
def test_warm_start_at_fixed_point_stays_there(paper_problem, form):
    """For gains under which the seed network converges, v* stays put over many layers
    (round-off is not amplified)."""
    net = implicit_network(paper_problem, formulation=form, scaling="jacobi")
    V_star, U_star, _ = fixed_point(net, SEED_STATES)
    p = net.n_units
    for K in (0.0, 0.4, np.random.default_rng(1).uniform(0.0, 0.5, p), 0.3 * np.eye(p) + 0.01):
        out = unroll(net, SEED_STATES, depth=100, gain=K, V0=V_star)
        assert np.abs(out.V - V_star).max() <= 1e-10 * np.abs(V_star).max()
        assert np.abs(out.u - U_star).max() <= 1e-10 * 10


def test_gain_forms_agree_and_match_reference_iteration(paper_problem):
    net = implicit_network(paper_problem, formulation="merged", scaling="jacobi")
    p = net.n_units
    X = SEED_STATES
    a = unroll(net, X, depth=30, gain=0.3)
    b = unroll(net, X, depth=30, gain=0.3 * np.ones(p))
    c = unroll(net, X, depth=30, gain=0.3 * np.eye(p))
    np.testing.assert_allclose(a.V, b.V, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(a.V, c.V, rtol=1e-13, atol=1e-12)
    # a non-symmetric full K against the written-out recursion
    rng = np.random.default_rng(3)
    K = 0.2 * rng.standard_normal((p, p)) / np.sqrt(p)
    V0 = rng.standard_normal((2, p))
    out = unroll(net, X, depth=25, gain=K, V0=V0)
    for k in range(2):
        w, u = _reference_unroll(net, X[k], V0[k], K, 25)
        np.testing.assert_allclose(out.V[k], w, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(out.u[k], u, rtol=1e-11, atol=1e-9)


def test_unrolled_with_gain_converges_to_u_star(paper_problem):
    net = implicit_network(paper_problem, formulation="merged", scaling="jacobi")
    _, U_star, _ = fixed_point(net, SEED_STATES)
    for K in (0.2, np.full(net.n_units, 0.2), 0.2 * np.eye(net.n_units) + 0.005):
        out = unroll(net, SEED_STATES, depth=300, gain=K)
        assert np.abs(out.u - U_star).max() < 1e-9
    # the paper's row scaling 0.1 with K = -0.9 I (DESIGN-NOTES §3): slow but convergent
    net01 = implicit_network(paper_problem, formulation="merged", scaling=0.1 * np.ones(net.n_units))
    out = unroll(net01, SEED_STATES, depth=30000, gain=-0.9)
    assert np.abs(out.u - U_star).max() < 1e-6


def test_depth_zero_cold_start_is_unconstrained_law(paper_problem):
    net = implicit_network(paper_problem)
    out = unroll(net, SEED_STATES, depth=0)
    np.testing.assert_allclose(out.u, SEED_STATES @ net.Yf.T)
    np.testing.assert_array_equal(out.V, 0.0)


# --------------------------------------------------------------------------
# refusals
# --------------------------------------------------------------------------

def test_bad_arguments_are_refused(paper_problem):
    net = implicit_network(paper_problem)
    p = net.n_units
    with pytest.raises(DimensionError, match="2 columns"):
        unroll(net, np.zeros((1, 3)), depth=3)
    with pytest.raises(DimensionError, match="warm start"):
        unroll(net, np.zeros((1, 2)), depth=3, V0=np.zeros((2, p)))
    with pytest.raises(InputError, match="depth"):
        unroll(net, np.zeros((1, 2)), depth=-1)
    with pytest.raises(DimensionError, match="diagonal gain"):
        as_gain(np.ones(p + 1), p)
    with pytest.raises(DimensionError, match=f"{p}x{p}"):
        as_gain(np.eye(p + 1), p)
    with pytest.raises(InputError, match="finite"):
        as_gain(np.nan, p)
    with pytest.raises(InputError, match="positive"):
        implicit_network(paper_problem, scaling=-np.ones(p))
    with pytest.raises(InputError, match="positive"):
        implicit_network(paper_problem, scaling=np.ones(p - 1))
    with pytest.raises(InputError, match="formulation"):
        implicit_network(paper_problem, formulation="dense")
    with pytest.raises(InputError, match="scaling"):
        implicit_network(paper_problem, scaling="optimal")
    free = MPCProblem.from_arrays([[1.0, 0.1], [0.0, 1.0]], [[0.0], [1.0]], np.eye(2), [[1.0]], N=3)
    with pytest.raises(InputError, match="no constraint"):
        implicit_network(free)
    np.testing.assert_array_equal(as_gain(0.5, 3), 0.5 * np.eye(3))
    np.testing.assert_array_equal(as_gain([1.0, 2.0, 3.0], 3), np.diag([1.0, 2.0, 3.0]))


def test_merged_pairs_opposite_rows_of_different_lengths(qp_solve, kkt):
    """Rows g and -2g (one bound written twice as long) form one unit with the right thresholds."""
    from lurie_cert.mpc import QP

    H = np.array([[2.0, 0.3], [0.3, 1.0]])
    F = np.array([[1.0, 0.0], [0.5, 1.0]])
    G = np.array([[1.0, 0.0], [-2.0, 0.0], [0.0, 3.0]])
    qp = QP.from_arrays(H, F, G, np.zeros((3, 2)), np.array([1.0, 2.0, 1.5]))  # -1 <= u0 <= 1, u1 <= 0.5
    net = implicit_network(qp, formulation="merged", scaling="jacobi")
    assert net.n_units == 2
    lo, hi = net.thresholds(np.zeros((1, 2)))
    np.testing.assert_allclose(lo[0] / net.scale, [-1.0, -np.inf])
    np.testing.assert_allclose(hi[0] / net.scale, [1.0, 1.5])
    X = np.array([[5.0, 0.0], [-5.0, 0.0], [0.0, -4.0], [0.2, 0.1]])
    V, U, sol = fixed_point(net, X)
    assert np.abs(net.residual(X, V)).max() <= 1e-12
    for k, x in enumerate(X):
        assert np.abs(U[k] - qp_solve(qp, x)).max() <= 1e-9
        assert kkt(qp, x, U[k]) <= 1e-12
    np.testing.assert_allclose(U[:2, 0], [-1.0, 1.0])
    out = unroll(net, X, depth=400, gain=0.0)
    np.testing.assert_allclose(out.u, U, atol=1e-9)
