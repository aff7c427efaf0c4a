"""The law certificate of cached active sets (lurie_cert.polish.law_certificate).

A state certified by a cached set's law is answered with no solve: its
bound must hold against the exact MPC, whatever the state (inside the box,
outside it, on region boundaries), in both backends, and the two backends
must agree on which states it certifies.
"""

import numpy as np
import pytest

from lurie_cert.build import build_network
from lurie_cert.exact import solve_exact
from lurie_cert.fasteval import _constants, evaluate_batch, kernel_status
from lurie_cert.polish import law_certificate
from lurie_cert.suite import load_suite_problem, suite_paths

needs_kernel = pytest.mark.skipif(not kernel_status()["available"], reason="no C compiler here")


def _suite(name):
    path = next(p for p in suite_paths() if p.stem == name)
    return load_suite_problem(path)


@pytest.fixture(scope="module", params=["seed", "double_integrator", "afti16"])
def case(request):
    problem, meta = _suite(request.param)
    lo, hi = np.array(meta["state_box_lo"]), np.array(meta["state_box_hi"])
    built = build_network(problem, tol=1e-6, box_lo=lo, box_hi=hi, check_samples=300,
                          cache_samples=1500).built
    rng = np.random.default_rng(11)
    X = rng.uniform(lo, hi, size=(1500, lo.size))
    # states near region boundaries too: pairs of states and points along their segments
    t = rng.uniform(size=(300, 1))
    X = np.r_[X, t * X[:300] + (1 - t) * X[300:600], 1.5 * X[:200]]
    return request.param, problem, built, X


def test_law_bounds_hold_against_the_exact_mpc(case):
    name, problem, built, X = case
    assert built.cache is not None and built.cache.laws is not None
    pol = _constants(built)["polisher"]
    exact = solve_exact(problem, X)
    ok = exact.feasible
    # every cached set: evaluate its law certificate at every state directly (any bucket)
    certified = 0
    for j, pat in enumerate(built.cache.sets):
        keys = np.repeat(built.cache.keys[:1], X.shape[0], axis=0)
        # certify_laws tries only the bucket's sets: call it through a one-set view of the cache
        view = _one_set_view(built.cache, j, X.shape[0])
        U, bound, _, found = view.certify_laws(pol, X, keys, built.tol)
        f = found & ok
        certified += int(f.sum())
        err = np.abs(U[f, :built.m] - exact.u[f, :built.m]).max(axis=1, initial=0.0)
        assert np.all(err <= bound[f]), (name, j, float((err - bound[f]).max()))
        assert np.all(bound[found] <= built.tol)
    assert certified > 0.5 * X.shape[0]  # the law path is really exercised


def _one_set_view(cache, j, s):
    """A copy of ``cache`` whose only bucket (the first key) lists set ``j`` alone."""
    import copy

    v = copy.copy(cache)
    v.lists = np.full((1, 1), j, dtype=np.int64)
    v._bucket = {cache.keys[0].tobytes(): 0}
    return v


def test_whole_evaluation_is_sound_with_laws(case):
    name, problem, built, X = case
    exact = solve_exact(problem, X)
    res = evaluate_batch(built, X, backend="numpy")
    f = exact.feasible
    err = np.abs(res.U[f] - exact.u[f, :built.m]).max(axis=1)
    assert np.all(err <= res.bound[f])
    assert res.polished.mean() > 0.9


@needs_kernel
def test_backends_agree_on_the_law_path(case):
    name, problem, built, X = case
    a = evaluate_batch(built, X, backend="numpy")
    b = evaluate_batch(built, X, backend="c")
    c = evaluate_batch(built, X, backend="c-scalar")
    for r in (b, c):
        np.testing.assert_array_equal(a.polished, r.polished)
        np.testing.assert_array_equal(a.layers, r.layers)
        np.testing.assert_array_equal(a.solves, r.solves)
        assert np.abs(a.U - r.U).max() <= 1e-12 * max(1.0, np.abs(a.U).max())
        d = ~np.isclose(a.bound, r.bound, rtol=1e-6)
        assert not d.any(), (r.backend, np.flatnonzero(d)[:5], a.bound[d][:5], r.bound[d][:5], a.solves[d][:5], a.layers[d][:5])


def test_a_state_outside_the_region_is_not_certified_by_its_set():
    problem, meta = _suite("seed")
    lo, hi = np.array(meta["state_box_lo"]), np.array(meta["state_box_hi"])
    built = build_network(problem, tol=1e-6, box_lo=lo, box_hi=hi, check_samples=200, cache_samples=800).built
    pol = _constants(built)["polisher"]
    j = int(np.argmax(np.count_nonzero(built.cache.sets, axis=1)))
    assert np.count_nonzero(built.cache.sets[j]) > 0
    assert np.isfinite(law_certificate(pol, built.cache.sets[j])["consts"][0])
    # the origin: no constraint is active at its optimum, so a set with active units is wrong there
    view = _one_set_view(built.cache, j, 1)
    _, bound, _, found = view.certify_laws(pol, np.zeros((1, 2)), built.cache.keys[:1], built.tol)
    assert not found[0] and np.isinf(bound[0])


@needs_kernel
@pytest.mark.parametrize("count", [1, 2, 3, 5])
def test_batches_smaller_than_a_vector(case, count):
    """Fewer states than SIMD lanes: parked lanes (a GCC 12 -O3 miscompilation crashed here)."""
    name, problem, built, X = case
    a = evaluate_batch(built, X[:count], backend="c", threads=1)
    b = evaluate_batch(built, X[:count], backend="numpy")
    np.testing.assert_array_equal(a.layers, b.layers)
    assert np.abs(a.U - b.U).max() <= 1e-12 * max(1.0, np.abs(b.U).max())
