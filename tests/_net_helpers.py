"""Certified test networks built by hand (K = 0 with P = I, or a small random K), shared by
test_fasteval.py and test_export.py; the fixtures are imported into those modules."""

from pathlib import Path

import numpy as np
import pytest

from lurie_cert.bounds import apriori_depth, box_vertices
from lurie_cert.io import load_problem
from lurie_cert.netfile import BuiltNetwork, PolishSchedule, save_network, verify_network_certificate
from lurie_cert.network import implicit_network

ROOT = Path(__file__).resolve().parent.parent
BOX = 200.0
TOL = 1e-6


def circle_network(problem, *, gain="zero", tol=TOL, box=BOX, polish=PolishSchedule(1, 1, 0)):
    """A circle-certified BuiltNetwork of ``problem`` (P = I), for tests and benchmarks."""
    net = implicit_network(problem, scaling="jacobi")
    p = net.n_units
    D = np.asarray(net.D)
    P = np.eye(p)
    if gain == "zero":
        K = np.zeros((p, p))
        rate = np.linalg.norm(D, 2) * (1 + 1e-6)  # ||D e|| <= ||D|| ||e||, symmetric D
        T = np.full(p, 2 * rate ** 2)  # circle LMI at K = 0, P = I: tight at T = 2 rate^2
    else:
        K = 0.05 * np.random.default_rng(7).standard_normal((p, p))
        rate, T = _circle_T(K, D)
    ok, why, _ = verify_network_certificate(K, D, P, T, rate)
    if not ok:
        raise RuntimeError(why)
    lo, hi = np.full(net.n, -box), np.full(net.n, box)
    b = apriori_depth(net, K, P, rate, box_vertices(lo, hi), tol)
    return BuiltNetwork(net=net, gain=K, depth=b.depth, tol=tol, region_lo=lo, region_hi=hi, rate=rate,
                        error_bound=b.error_bound, P=P, T=T, problem=problem, polish=polish)


def _circle_T(K, D):
    """Diagonal T certifying e+ = K e + (I-K) D phi at some rate with P = I (small LMI)."""
    import cvxpy as cp

    p = D.shape[0]
    A, B = K, (np.eye(p) - K) @ D
    AB = np.hstack([A, B])
    X = AB.T @ AB
    rate = np.linalg.norm(A, 2) + np.linalg.norm(B, 2)  # triangle inequality, then tighten
    best = None
    for r in np.linspace(0.7, 0.999, 60):
        t = cp.Variable(p, nonneg=True)
        W = cp.bmat([[np.zeros((p, p)), cp.diag(t) / 2], [cp.diag(t) / 2, -cp.diag(t)]])
        R = np.zeros((2 * p, 2 * p))
        R[:p, :p] = r ** 2 * np.eye(p)
        Q = X - R + W
        prob = cp.Problem(cp.Minimize(0), [0.5 * (Q + Q.T) << -1e-6 * np.eye(2 * p)])
        try:
            prob.solve(solver="CLARABEL")
        except cp.error.SolverError:
            continue
        if prob.status == "optimal":
            best = (float(r), np.maximum(np.asarray(t.value), 0))
            break
    if best is None:
        raise RuntimeError(f"no circle certificate for the test gain (triangle rate {rate})")
    return best


@pytest.fixture(scope="module")
def problem():
    return load_problem(ROOT / "examples" / "paper.toml")


@pytest.fixture(scope="module")
def net_files(problem, tmp_path_factory):
    d = tmp_path_factory.mktemp("nets")
    out = {}
    for name in ("zero", "full"):
        path = d / f"{name}.npz"
        save_network(path, circle_network(problem, gain=name))
        out[name] = path
    # K = 0 with the verified polish on, from the first layer
    out["polish"] = d / "polish.npz"
    save_network(out["polish"], circle_network(problem, gain="zero", polish=PolishSchedule(1, 1, 4)))
    return out
