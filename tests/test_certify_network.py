"""Certificates of unrolled MPC networks: the seed example, the obstruction, regional certificates."""

import numpy as np
import pytest

from lurie_cert import MPCProblem
from lurie_cert.certify_network import certify_network
from lurie_cert.io import load_problem
from lurie_cert.exact import fixed_point
from lurie_cert.network import implicit_network, obstruction

SEED = "examples/paper.toml"


@pytest.fixture(scope="module")
def seed():
    return load_problem(SEED)


@pytest.mark.parametrize("k", [-0.9, 0.0, 0.2])
def test_paper_formulation_is_reported_uncertifiable(seed, k):
    res = certify_network(seed, gain=k, formulation="paper", scaling="none")
    assert not res.certified
    assert res.rate is None
    assert "two sides of one bound" in res.reason
    assert "u[0][0] <= 10" in res.reason and "u[0][0] >= -10" in res.reason
    assert res.obstruction.unit_eigenvalues == 10
    assert res.lower_bound >= 1.0


def test_obstruction_is_real_fixed_error(seed):
    """The null vector of G' is a fixed error of the unrolled map for phi = identity."""
    net = implicit_network(seed, formulation="paper", scaling="none")
    obs = obstruction(net)
    assert obs is not None
    ev, U = np.linalg.eigh(net.D)
    v = U[:, np.argmax(ev)]
    K = 0.2 * np.eye(net.n_units)
    e_next = K @ v + (np.eye(net.n_units) - K) @ net.D @ v  # phi~ = identity is in the slope class
    assert np.allclose(e_next, v, atol=1e-10)


def test_merged_jacobi_k0_rate_matches_reference(seed):
    res = certify_network(seed, gain=0.0, scaling="jacobi")
    assert res.certified
    assert abs(res.rate - 0.7968) <= 1e-3
    assert res.lower_bound <= res.rate + 1e-12
    assert res.rate - res.lower_bound < 1e-3  # tight on the whole slope class (DESIGN-NOTES §5)
    # K = 0 and symmetric D: the circle rate is ||D||_2
    net = implicit_network(seed, scaling="jacobi")
    assert abs(res.rate - np.linalg.norm(net.D, 2)) < 1e-3


def test_auto_scaling_never_worse_than_jacobi(seed):
    jac = certify_network(seed, gain=0.0, scaling="jacobi")
    auto = certify_network(seed, gain=0.0, scaling="auto")
    assert auto.certified and auto.rate <= jac.rate + 1e-9


def test_certified_rate_bounds_simulated_error(seed):
    """No simulated error trajectory of the network is slower than its certificate."""
    res = certify_network(seed, gain=0.0, scaling="jacobi")
    P = np.asarray(res.certificate.lyapunov)
    net = implicit_network(seed, scaling="jacobi")
    rng = np.random.default_rng(3)
    X = rng.uniform(-200, 200, size=(50, 2))
    Vstar, _, _ = fixed_point(net, X)
    lo, hi = net.thresholds(X)
    V = rng.normal(scale=50, size=Vstar.shape)
    norm = lambda E: np.sqrt(np.einsum("bi,ij,bj->b", E, P, E))
    e0 = norm(V - Vstar)
    for k in range(1, 40):
        S = V - np.clip(V, lo, hi)
        V = S @ net.D.T + net.zeta(X)
        assert np.all(norm(V - Vstar) <= res.rate ** k * e0 * (1 + 1e-9) + 1e-9)


def _state_constrained():
    return MPCProblem.from_arrays([[1.1, 0.2], [0.0, 0.95]], [[0.0], [0.1]], np.eye(2), [[0.1]], N=5,
                                  u_min=-1, u_max=1, x_min=[-5, -5], x_max=[5, 5])


def test_state_constraints_get_a_regional_certificate_checked_by_simulation():
    prob = _state_constrained()
    net = implicit_network(prob, scaling="jacobi")
    assert obstruction(net) is not None  # more units than decision variables: no global certificate
    res = certify_network(prob, gain=0.0, scaling="jacobi")
    assert res.region is not None and res.region["kind"] == "local"
    # issue 8: a regional certificate is never reported as a certificate of the network, carries no
    # top-level rate, says in its first line that it is local, and names exactly its network
    assert not res.certified and res.rate is None and res.to_json()["status"] == "regional"
    assert res.summary().splitlines()[0].startswith("LOCAL CERTIFICATES ONLY")
    assert res.region["network"]["scaling"] == "jacobi"
    np.testing.assert_array_equal(res.region["network"]["scale"], net.scale)
    assert res.region["states_covered"] > 0
    # simulate from inside each ellipsoid: the error contracts at the group's rate
    rng = np.random.default_rng(0)
    X = rng.uniform(-5, 5, size=(300, 2))
    Vstar, _, sol = fixed_point(net, X, raise_infeasible=False)
    feas = np.asarray(sol.feasible)
    X, Vstar = X[feas][:60], Vstar[feas][:60]
    lo, hi = net.thresholds(X)
    groups = res.region["active_sets"]
    checked = 0
    for g in groups:
        if not g["certified"] or g["radius_min"] <= 0:
            continue
        P = np.asarray(g["lyapunov"])
        act = set(g["active"])
        for k in range(X.shape[0]):
            v, l, h = Vstar[k], lo[k], hi[k]
            on = {net.labels[i] for i in range(net.n_units) if v[i] > h[i] + 1e-9 or v[i] < l[i] - 1e-9}
            if on != act:
                continue
            # radius for this state: margins of the fixed units over sqrt(P^-1_ii)
            d = np.minimum(np.abs(v - h), np.abs(v - l))
            r = np.min(d / np.sqrt(np.diag(np.linalg.inv(P))))
            e = rng.normal(size=net.n_units)
            e *= 0.99 * r / np.sqrt(e @ P @ e)
            w = v + e
            e0 = np.sqrt(e @ P @ e)
            for j in range(1, 30):
                s = w - np.clip(w, l, h)
                w = net.D @ s + net.zeta(X[k:k + 1])[0]
                ej = w - v
                assert np.sqrt(ej @ P @ ej) <= g["rate"] ** j * e0 * (1 + 1e-7) + 1e-12
            checked += 1
    assert checked > 10


def test_regional_certificate_of_the_auto_network_names_it_and_holds_against_adversarial_gains():
    """The default (auto) network of a state-constrained problem is the lambda_max-normalised one; its
    local certificates hold inside their ellipsoids against the real network and against random
    time-varying gains of the slope class on any degenerate units (an adversarial search)."""
    prob = _state_constrained()
    res = certify_network(prob, gain=0.0)
    net = implicit_network(prob, scaling="auto")
    assert res.region["network"]["scaling"].startswith("lambda_max-normalised")
    np.testing.assert_allclose(res.region["network"]["scale"], net.scale, rtol=0, atol=0)
    assert abs(np.linalg.eigvalsh(net.M)[-1] - 1.0) < 1e-9
    rng = np.random.default_rng(1)
    X = rng.uniform(-5, 5, size=(300, 2))
    Vstar, _, sol = fixed_point(net, X, raise_infeasible=False)
    feas = np.asarray(sol.feasible)
    X, Vstar = X[feas][:80], Vstar[feas][:80]
    lo, hi = net.thresholds(X)
    checked = 0
    for g in res.region["active_sets"]:
        if not g["certified"] or g["radius_min"] <= 0:
            continue
        P = np.asarray(g["lyapunov"])
        Pinv = np.sqrt(np.diag(np.linalg.inv(P)))
        act, deg = set(g["active"]), set(g["degenerate"])
        for k in range(X.shape[0]):
            v, l, h = Vstar[k], lo[k], hi[k]
            on = {net.labels[i] for i in range(net.n_units) if v[i] > h[i] + 1e-9 or v[i] < l[i] - 1e-9}
            if on != act:
                continue
            d = np.minimum(np.abs(v - h), np.abs(v - l))
            fixed = [i for i in range(net.n_units) if net.labels[i] not in deg]
            r = np.min(d[fixed] / Pinv[fixed])
            for trial in range(5):
                e = rng.normal(size=net.n_units)
                e *= rng.uniform(0.2, 0.99) * r / np.sqrt(e @ P @ e)
                e0 = np.sqrt(e @ P @ e)
                ej = e.copy()
                S = np.array([1.0 if net.labels[i] in act else 0.0 for i in range(net.n_units)])
                for j in range(1, 40):
                    # the local error dynamics with a time-varying gain in [0, 1] on degenerate units
                    Sj = S.copy()
                    for i in range(net.n_units):
                        if net.labels[i] in deg:
                            Sj[i] = rng.uniform()
                    ej = net.D @ (Sj * ej)
                    assert np.sqrt(ej @ P @ ej) <= g["rate"] ** j * e0 * (1 + 1e-7) + 1e-12
                # and the real network from v* + e
                w = v + e
                for j in range(1, 40):
                    w = net.D @ (w - np.clip(w, l, h)) + net.zeta(X[k:k + 1])[0]
                    ew = w - v
                    assert np.sqrt(ew @ P @ ew) <= g["rate"] ** j * e0 * (1 + 1e-7) + 1e-12
            checked += 1
    assert checked >= 5
