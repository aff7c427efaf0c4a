"""Depth and error bounds: soundness against simulation."""

import numpy as np
import pytest

from lurie_cert.bounds import (aposteriori_bound, apriori_depth, box_vertices, fixed_point_bound,
                               fixed_point_depth, input_error_gains)
from lurie_cert.certify import certify_rate
from lurie_cert.io import load_problem
from lurie_cert.lurie import LurieSystem
from lurie_cert.exact import fixed_point
from lurie_cert.network import implicit_network, unroll

BOX = (np.array([-200.0, -200.0]), np.array([200.0, 200.0]))


@pytest.fixture(scope="module")
def seed():
    return load_problem("examples/paper.toml")


@pytest.fixture(scope="module")
def states():
    rng = np.random.default_rng(7)
    return np.vstack([box_vertices(*BOX), rng.uniform(*BOX, size=(300, 2))])


def test_input_error_gain_bounds_worst_case():
    """|W diag(s) d| <= c ||d||_P for s in [0,1]^p: check against random draws."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + np.eye(5)
    W = rng.normal(size=(3, 5))
    c = input_error_gains(W, P)
    for _ in range(2000):
        d = rng.normal(size=5)
        s = rng.integers(0, 2, size=5) * rng.uniform(size=5)
        assert np.all(np.abs(W @ (s * d)) <= c * np.sqrt(d @ P @ d) * (1 + 1e-12))


def test_apriori_and_aposteriori_bounds_hold_along_the_iteration(seed, states):
    net = implicit_network(seed, scaling="jacobi")
    K = np.zeros((net.n_units, net.n_units))
    cert = certify_rate(LurieSystem.from_network_error(K, net.D))
    assert cert.certified and cert.incremental
    P, rho = np.asarray(cert.lyapunov), cert.rate
    _, Ustar, _ = fixed_point(net, states)
    bound = apriori_depth(net, K, P, rho, box_vertices(*BOX), 1e-6)
    prev = unroll(net, states, depth=0).V
    for J in range(1, bound.depth + 1):
        out = unroll(net, states, depth=1, gain=K, V0=prev)
        err = np.abs(out.u[:, :1] - Ustar[:, :1])[:, 0]
        post = aposteriori_bound(net, P, rho, out.V, prev)
        assert np.all(err <= post * (1 + 1e-9) + 1e-12)
        prev = out.V
    assert err.max() <= 1e-6  # the a priori depth delivers the tolerance


def test_zames_falb_fixed_point_bound_is_sound(seed, states):
    net = implicit_network(seed, scaling="jacobi")
    p = net.n_units
    K = np.zeros((p, p))
    cert = certify_rate(LurieSystem.from_network_error(K, net.D), multiplier="zames-falb", fir_order=1)
    assert cert.certified
    V, Ustar, _ = fixed_point(net, states)
    v_max = fixed_point_bound(seed, net, *BOX)
    assert np.all(np.abs(V) <= v_max + 1e-9)  # the entrywise bound on v* holds
    Pxx = np.asarray(cert.lyapunov)[:p, :p]
    depth, bnd = fixed_point_depth(cert.rate, cert.bound_constant, Pxx, v_max, net.Wf[:1], 1e-6)
    out = unroll(net, states, depth=depth, gain=K)
    assert np.abs(out.u[:, :1] - Ustar[:, :1]).max() <= bnd
