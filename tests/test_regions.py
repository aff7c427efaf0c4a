"""State regions and the region bounds of the a priori depth.

The bounds are checked against what they bound: the exact maximum over a
box's vertices, the trust-region maximum over an ellipsoid (eigen-
decomposition and the secular equation, solved here independently), the
maximum over a simplex's vertices (computed here by linear algebra); and a
polytope network's reported bounds against the exact MPC at the polytope's
vertices and inside it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import brentq

from lurie_cert.bounds import affine_norm_max, apriori_depth, box_vertices
from lurie_cert.errors import InputError
from lurie_cert.exact import solve_exact
from lurie_cert.io import load_problem
from lurie_cert.netfile import load_network, save_network
from lurie_cert.region import StateRegion, load_region

from test_trust import cli

PAPER = "examples/paper.toml"


def _random_affine(rng, p, n):
    return rng.standard_normal((p, n)), 0.5 * rng.standard_normal(p)


@pytest.mark.parametrize("n", [3, 6, 9])
def test_lagrangian_bound_over_a_box_is_above_the_vertex_maximum_and_within_pi_over_2(n):
    rng = np.random.default_rng(n)
    for _ in range(3):
        A, b = _random_affine(rng, 12, n)
        lo, hi = -rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n)
        box = StateRegion.box(lo, hi)
        exact = np.linalg.norm(box_vertices(lo, hi) @ A.T + b, axis=1).max()
        vert = affine_norm_max(A, b, box)
        lag = affine_norm_max(A, b, box, vertex_states=0)
        assert vert.method == "vertices" and vert.value == pytest.approx(exact, rel=1e-14)
        assert lag.method == "lagrangian" and lag.multipliers.size == n + 1
        assert exact <= lag.value <= np.sqrt(np.pi / 2) * exact * (1 + 1e-9)
        # the stored dual point re-checks to the same bound, in numpy alone
        again = affine_norm_max(A, b, box, multipliers=lag.multipliers)
        assert again.value == pytest.approx(lag.value, rel=1e-12)


def test_a_forged_dual_point_still_gives_an_upper_bound():
    """The numpy check shifts any dual point to a valid one: a bad point loosens, never breaks, the bound."""
    rng = np.random.default_rng(3)
    A, b = _random_affine(rng, 8, 5)
    box = StateRegion.box(-np.ones(5), np.ones(5))
    exact = np.linalg.norm(box_vertices(-np.ones(5), np.ones(5)) @ A.T + b, axis=1).max()
    good = affine_norm_max(A, b, box, vertex_states=0).multipliers
    for forged in (np.zeros(6), -good, 0.5 * good, good + rng.standard_normal(6)):
        assert affine_norm_max(A, b, box, multipliers=forged).value >= exact * (1 - 1e-12)


def _trust_region_max(W, g, c0):
    """max y'Wy + 2 g'y + c0 over ||y|| <= 1 (W psd): the secular equation of the boundary maximiser."""
    w, U = np.linalg.eigh(W)
    gt = U.T @ g
    lam_max = w[-1]

    def norm2(lam):
        return np.sum(gt ** 2 / (lam - w) ** 2) - 1.0

    hi = lam_max + np.linalg.norm(g) + 1.0
    lam = brentq(norm2, lam_max + 1e-12 * (1 + lam_max), hi, xtol=1e-15, rtol=1e-15)
    y = U @ (gt / (lam - w))
    return y @ W @ y + 2 * g @ y + c0


def test_ellipsoid_bound_is_the_exact_maximum():
    rng = np.random.default_rng(5)
    n = 5
    for _ in range(3):
        A, b = _random_affine(rng, 9, n)
        Q = rng.standard_normal((n, n))
        E = Q @ Q.T + 0.5 * np.eye(n)
        c = rng.standard_normal(n)
        reg = StateRegion.ellipsoid(c, E)
        # x = c + L'^-1 y, ||y|| <= 1, E = L L'
        L = np.linalg.cholesky(E)
        M = A @ np.linalg.inv(L.T)
        d = A @ c + b
        exact = np.sqrt(_trust_region_max(M.T @ M, M.T @ d, d @ d))
        got = affine_norm_max(A, b, reg)
        assert got.method == "lagrangian"
        assert exact * (1 - 1e-12) <= got.value <= exact * (1 + 1e-5)


def test_simplex_bound_is_above_its_vertex_maximum():
    rng = np.random.default_rng(11)
    n = 4
    V = rng.standard_normal((n + 1, n)) * 2.0
    # facets of the simplex: the hyperplane through all vertices but one, oriented away from it
    H, h = [], []
    for k in range(n + 1):
        others = np.delete(V, k, axis=0)
        normal = np.linalg.svd(np.c_[others, -np.ones(n)])[2][-1]
        a, beta = normal[:n], normal[n]
        if a @ V[k] > beta:
            a, beta = -a, -beta
        H.append(a)
        h.append(beta)
    reg = StateRegion.polytope(np.array(H), np.array(h))
    assert np.all(reg.contains(V * (1 - 1e-9) + 1e-9 * V.mean(axis=0)))
    assert np.all(reg.lo <= V.min(axis=0)) and np.all(reg.hi >= V.max(axis=0))
    for _ in range(3):
        A, b = _random_affine(rng, 7, n)
        exact = np.linalg.norm(V @ A.T + b, axis=1).max()
        got = affine_norm_max(A, b, reg)
        assert exact * (1 - 1e-12) <= got.value
        # and never worse than over the bounding box
        assert got.value <= affine_norm_max(A, b, StateRegion.box(reg.lo, reg.hi)).value * (1 + 1e-9)
    X = reg.sample(rng, 500)
    assert X.shape == (500, n) and np.all(reg.contains(X))


@pytest.mark.parametrize("text, needle", [
    ("[polytope]\nH = [[1.0, 0.0], [-1.0, 0.0]]\nh = [1.0, 1.0]\n", "unbounded along state 2"),
    ("[polytope]\nH = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]\nh = [-1.0, -1.0, 1.0, 1.0]\n", "is empty"),
    ("[polytope]\nH = [[1.0, 0.0, 0.0]]\nh = [1.0]\n", "H needs 2 columns"),
    ("[polytope]\nH = [[1.0, 0.0], [0.0, 1.0]]\nh = [1.0]\n", "h needs 2 entries"),
    ("[ellipsoid]\ncenter = [0.0, 0.0]\nE = [[1.0, 0.5], [0.0, 1.0]]\n", "E must be symmetric"),
    ("[ellipsoid]\ncenter = [0.0, 0.0]\nE = [[1.0, 0.0], [0.0, -1.0]]\n", "positive definite"),
    ("[ellipsoid]\ncenter = [0.0, 0.0, 1.0]\nE = [[1.0, 0.0], [0.0, 1.0]]\n", "center needs 2 entries"),
    ("[ellipsoid]\ncenter = [0.0, \"nan\"]\nE = [[1.0, 0.0], [0.0, 1.0]]\n", "center must be finite"),
    ("[ellipsoid]\ncenter = [0.0, \"x\"]\nE = [[1.0, 0.0], [0.0, 1.0]]\n", "center must be a numeric array"),
    ("[sphere]\nr = 1.0\n", "unknown table [sphere]"),
    ("[polytope]\nH = [[1.0, 0.0]]\n", "needs 'h'"),
])
def test_bad_region_files_are_refused_with_one_line(tmp_path, text, needle):
    path = tmp_path / "region.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        load_region(path, n=2)
    code, data, out, err = cli(["build", PAPER, "--tol", "1e-6", "--state-region", path,
                                "--out", tmp_path / "net.npz", "--json"])
    assert code == 2 and data["status"] == "bad_input" and needle in data["reason"]
    assert out.count("\n") == 1 and not (tmp_path / "net.npz").exists()


POLY = ("[polytope]\n"
        "H = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 1.0], [-1.0, 2.0]]\n"
        "h = [150.0, 150.0, 150.0, 150.0, 180.0, 250.0]\n")


@pytest.fixture(scope="module")
def polytope_network(tmp_path_factory):
    d = tmp_path_factory.mktemp("poly")
    (d / "region.toml").write_text(POLY)
    code, data, _, err = cli(["build", PAPER, "--tol", "1e-6", "--state-region", d / "region.toml",
                              "--samples", "100", "--out", d / "net.npz", "--json"])
    assert code == 0, err
    return d, data


def test_polytope_network_bounds_hold_at_its_vertices_and_inside(polytope_network):
    d, data = polytope_network
    assert data["status"] == "certified" and data["state_region"]["kind"] == "polytope"
    built = load_network(d / "net.npz")
    reg = built.region
    assert reg.kind == "polytope" and built.region_multipliers is not None
    rng = np.random.default_rng(2)
    V = reg.extreme_points(rng, 60)
    X = np.vstack([V, reg.sample(rng, 300)])
    assert V.shape[0] >= 5 and np.all(built.in_region(X))
    U, rep = built.evaluate(X)
    err = np.abs(U - np.asarray(solve_exact(built.net.qp, X).u)[:, : built.m]).max(axis=1)
    assert np.all(err <= rep.bound) and np.all(rep.bound <= built.tol)
    # the a priori bound holds over the polytope: run the full depth without early exit
    U_full, _ = built.evaluate(X, early_exit=False)
    assert np.abs(U_full - np.asarray(solve_exact(built.net.qp, X).u)[:, : built.m]).max() <= built.error_bound
    # a state of the bounding box outside the polytope is outside the region
    out = np.array([[150.0, 150.0]])
    assert reg.lo[0] <= 150.0 + 1e-6 and not built.in_region(out)[0]


def test_polytope_network_verifies_and_counts_states_outside(polytope_network, tmp_path):
    d, data = polytope_network
    code, v, _, _ = cli(["verify", d / "net.npz", "--json"])
    assert code == 0 and v["status"] == "verified"
    # the certificate document of the build carries the region and its dual point
    doc = tmp_path / "cert.json"
    doc.write_text(json.dumps(data))
    code, v, _, err = cli(["verify", doc, "--json"])
    assert code == 0 and v["status"] == "verified", err
    forged = dict(data, state_region={**data["state_region"], "h": [300.0] * 6})
    doc.write_text(json.dumps(forged))
    code, v, _, _ = cli(["verify", doc, "--json"])
    assert code == 1 and ("depth" in v["reason"] or "error_bound" in v["reason"])
    states = tmp_path / "X.npy"
    np.save(states, np.array([[0.0, 0.0], [140.0, 140.0], [-10.0, 5.0]]))
    code, e, _, _ = cli(["evaluate", d / "net.npz", "--states", states, "--json"])
    assert e["outside_region"] == 1
    code, x, _, _ = cli(["export", d / "net.npz", "--format", "c", "--out", tmp_path / "c", "--json"])
    assert code == 1 and "box" in x["reason"]


def test_box_networks_of_format_version_2_still_load(tmp_path):
    from lurie_cert.build import build_network
    from lurie_cert.netfile import REGION_FIELDS, _digest

    res = build_network(load_problem(PAPER), tol=1e-6, box_lo=[-50.0, -50.0], box_hi=[50.0, 50.0],
                        check_samples=50, scaling="jacobi", structure="scalar")
    arrays = res.built.to_arrays()
    for k in REGION_FIELDS:
        del arrays[k]
    arrays["version"] = np.array(2)
    arrays["sha256"] = np.array(_digest(arrays))
    path = tmp_path / "v2.npz"
    np.savez(path, **arrays)
    old = load_network(path)
    assert old.region is None and old.depth == res.built.depth
    save_network(tmp_path / "v3.npz", old)
    assert load_network(tmp_path / "v3.npz").depth == res.built.depth


def test_depth_over_a_polytope_is_at_most_over_its_bounding_box():
    from lurie_cert.certify import certify_rate
    from lurie_cert.lurie import LurieSystem
    from lurie_cert.network import implicit_network

    net = implicit_network(load_problem(PAPER), scaling="jacobi")
    K = np.zeros((net.n_units, net.n_units))
    cert = certify_rate(LurieSystem.from_network_error(K, net.D))
    reg = StateRegion.polytope(np.array([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]]),
                               np.full(4, 200.0))
    poly = apriori_depth(net, K, np.asarray(cert.lyapunov), cert.rate, reg, 1e-6)
    box = apriori_depth(net, K, np.asarray(cert.lyapunov), cert.rate, StateRegion.box(reg.lo, reg.hi), 1e-6)
    diamond = np.array([[200.0, 0.0], [-200.0, 0.0], [0.0, 200.0], [0.0, -200.0]])
    exact = apriori_depth(net, K, np.asarray(cert.lyapunov), cert.rate, diamond, 1e-6)
    assert exact.initial_distance <= poly.initial_distance * (1 + 1e-12)
    assert poly.initial_distance <= box.initial_distance * (1 + 1e-9)
    assert poly.depth <= box.depth


def test_region_options_are_exclusive_and_one_is_required(tmp_path):
    (tmp_path / "r.toml").write_text(POLY)
    out = tmp_path / "net.npz"
    code, data, _, _ = cli(["build", PAPER, "--tol", "1e-6", "--out", out, "--json"])
    assert code == 2 and "state region is required" in data["reason"]
    code, data, _, _ = cli(["build", PAPER, "--tol", "1e-6", "--state-box", "-1:1,-1:1", "--state-region",
                            tmp_path / "r.toml", "--out", out, "--json"])
    assert code == 2 and "not both" in data["reason"] and not out.exists()
    code, data, _, _ = cli(["certify", PAPER, "--state-box", "-1:1,-1:1", "--state-region", tmp_path / "r.toml",
                            "--json"])
    assert code == 2 and "not both" in data["reason"]


def test_ellipsoid_samples_lie_inside_and_fill_it():
    rng = np.random.default_rng(4)
    E = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 0.5]])
    reg = StateRegion.ellipsoid([1.0, -2.0, 0.5], E)
    X = reg.sample(rng, 4000)
    Y = X - reg.center
    q = np.einsum("si,ij,sj->s", Y, E, Y)
    assert np.all(q <= 1 + 1e-12) and q.max() > 0.99
    # uniform in the ellipsoid: the volume fraction inside the half-size ellipsoid is 1/8 in 3-D
    assert abs(np.mean(q <= 0.25) - 0.125) < 0.03
    assert np.all(X >= reg.lo) and np.all(X <= reg.hi)
