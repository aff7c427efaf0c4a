"""The single-pivot active-set search of networks without a convergence certificate (state constraints).

Checked against the exact MPC (``solve_exact``, KKT verified) and DAQP (an
independent solver): every certified point's bound holds; the kernel and the
numpy reference take the same decisions; the build of such a network does
not solve the box's vertices and tries each schedule with and without the
active-set cache.
"""

import shutil
import numpy as np
import pytest

from lurie_cert.build import MEASURED_SCHEDULES, _run_jobs, build_network
from lurie_cert.errors import InputError
from lurie_cert.exact import solve_exact
from lurie_cert.fasteval import evaluate_batch
from lurie_cert.mpc import as_qp
from lurie_cert.network import implicit_network
from lurie_cert.polish import Polisher
from lurie_cert.suite import SUITE_DIR, load_suite_problem

HAVE_CC = any(shutil.which(c) for c in ("cc", "gcc"))
needs_kernel = pytest.mark.skipif(not HAVE_CC, reason="no C compiler on this machine")
TOL = 1e-6


@pytest.fixture(scope="module")
def case():
    problem, meta = load_suite_problem(SUITE_DIR / "double_integrator_velocity.toml")
    lo, hi = np.asarray(meta["state_box_lo"]), np.asarray(meta["state_box_hi"])
    return problem, lo, hi


@pytest.fixture(scope="module")
def measured(case):
    problem, lo, hi = case
    return build_network(problem, tol=TOL, box_lo=lo, box_hi=hi, check_samples=150, seed=2)


def _feasible(problem, lo, hi, k, seed):
    X = np.random.default_rng(seed).uniform(lo, hi, size=(k, lo.size))
    sol = solve_exact(problem, X)
    ok = np.asarray(sol.feasible)
    return X[ok], np.asarray(sol.u)[ok]


def test_pivot_search_from_the_unconstrained_pattern_certifies_the_optimum(case):
    """From v = ζ (layer 1 of the network) the pivots reach the optimal set of most states, and
    every certified point is within its bound of the exact MPC (none is certified wrongly)."""
    problem, lo, hi = case
    qp = as_qp(problem)
    net = implicit_network(qp, formulation="merged", scaling="auto")
    assert net.n_units > qp.nu  # more units than variables: no slope-class certificate
    X, U = _feasible(problem, lo, hi, 120, 4)
    pol = Polisher(net)
    r = pol.polish(X, net.zeta(X), steps=32, tol=TOL, singular="fail", search="pivot")
    ok = r.bound <= TOL
    assert ok.mean() >= 0.7
    err = np.abs(r.U[ok, : qp.m] - U[ok, : qp.m]).max(axis=1)
    assert np.all(err <= r.bound[ok])
    # the Newton (primal-dual active-set) steps from the same iterate jump among dependent sets:
    # measured, they certify about a tenth of these states (the pivots eight tenths)
    pdas = pol.polish(X, net.zeta(X), steps=32, tol=TOL, singular="fail")
    assert ok.sum() >= 2 * (pdas.bound <= TOL).sum()


def test_pivot_search_leaves_out_dependent_units(case):
    """A pattern that activates both sides' units of dependent rows (every unit active) is solved on
    an independent subset instead of failing."""
    problem, lo, hi = case
    net = implicit_network(as_qp(problem), formulation="merged", scaling="auto")
    pol = Polisher(net)
    x = 0.5 * (lo + hi)
    lo_t, hi_t = net.thresholds(x[None])
    pat = np.ones(net.n_units, dtype=np.int8)
    Ub, b, sig, k = pol._pivot_search(x, net.zeta(x[None])[0], lo_t[0], hi_t[0], pat, 64, TOL)
    assert k >= 1
    assert np.count_nonzero(pat) <= as_qp(problem).nu  # at most as many active units as variables
    if b <= TOL:
        u = np.asarray(solve_exact(problem, x[None]).u)[0, : problem.m]
        assert np.abs(Ub[: problem.m] - u).max() <= b


def test_measured_build_samples_only_and_tries_the_schedules_without_a_cache(case, measured):
    problem, lo, hi = case
    assert measured.status == "measured"
    assert measured.check["states"] == 150  # random samples only: no box vertex is solved
    labels = [r["schedule"] for r in measured.candidates]
    assert len(labels) == 2 * len(MEASURED_SCHEDULES)
    assert sum(s.endswith("no cache") for s in labels) == len(MEASURED_SCHEDULES)
    assert all(r["cpu_us_per_state"] > 0 for r in measured.candidates)
    assert measured.check["unsound"] == 0


@needs_kernel
def test_measured_network_sound_against_daqp_and_backends_agree(case, measured):
    """Every reported bound holds against DAQP's solution; the kernel and the numpy reference take
    the same steps (layers, solves, polished) and agree on the moves."""
    daqp = pytest.importorskip("daqp")
    from ctypes import c_int

    problem, lo, hi = case
    X, _ = _feasible(problem, lo, hi, 300, 9)
    built = measured.built
    c = evaluate_batch(built, X, backend="c")
    ref = evaluate_batch(built, X, backend="numpy")
    np.testing.assert_array_equal(c.layers, ref.layers)
    np.testing.assert_array_equal(c.solves, ref.solves)
    np.testing.assert_array_equal(c.polished, ref.polished)
    assert np.abs(c.U - ref.U).max() <= 1e-12
    qp = as_qp(problem)
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    H2 = np.array(2 * np.asarray(qp.H))
    G = np.array(G)
    model = daqp.Model()
    b0 = S @ X[0] + w
    sense = np.zeros(b0.size, dtype=c_int)
    model.setup(H2, 2 * np.asarray(qp.F) @ X[0], G, b0, np.full(b0.size, -1e30), sense.copy())
    for x, u_net, bound in zip(X, c.U, c.bound):
        b = S @ x + w
        model.update(f=2 * np.asarray(qp.F) @ x, bupper=b, blower=np.full(b.size, -1e30), sense=sense.copy())
        u, _, flag, _ = model.solve()
        assert flag == 1
        assert np.abs(u_net - np.asarray(u)[: problem.m]).max() <= bound + 1e-10  # DAQP's own accuracy


def test_a_scheduler_without_dask_is_refused_with_a_reason():
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match="dask"):
            _run_jobs(max, [(1, 2)], "tcp://127.0.0.1:1")
    else:
        pytest.skip("dask is installed")
    assert _run_jobs(max, [(1, 2), (4, 3)], None) == [2, 4]


def test_a_local_dask_cluster_runs_the_jobs_in_order():
    pytest.importorskip("dask.distributed")
    assert _run_jobs(max, [(1, 2), (4, 3), (5, 6)], "local") == [2, 4, 6]
