"""Shared fixtures: the seed example, random MPC problems and independent solvers.

The reference solvers here never use lurie_cert's condensation or its exact
QP solver: they are built from the MPC definition (DESIGN-NOTES §1) with
cvxpy and Clarabel at tight tolerances, or by direct simulation.
"""

from __future__ import annotations

import os

# One BLAS thread: on 2 cores OpenBLAS oversubscribes (a 50x50 eigh took 51 ms, DESIGN-NOTES §8).
# The environment variables reach the subprocesses the tests start; threadpoolctl limits this one.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("RUST_BACKTRACE", "0")  # Clarabel's caught panics: one line, not a backtrace

from pathlib import Path  # noqa: E402

from threadpoolctl import threadpool_limits  # noqa: E402

threadpool_limits(1)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.optimize  # noqa: E402

from lurie_cert.mpc import MPCProblem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PAPER_TOML = ROOT / "examples" / "paper.toml"

# Clarabel at tight tolerances (its defaults are 1e-8).
CLARABEL_TIGHT = dict(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                      tol_feas=1e-12, tol_ktratio=1e-10, max_iter=500)


# --------------------------------------------------------------------------
# problems
# --------------------------------------------------------------------------

def random_problem(seed, n, m, N, *, state_bounds=True, input_bounds=True, terminal="dare"):
    """A random MPC problem, open-loop unstable so that the bounds get active.

    With ``state_bounds`` one state component is left unbounded (an inf
    entry) when n >= 3, to exercise per-component infinite bounds.
    """
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 1.15 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    L = rng.standard_normal((n, n))
    Q = L @ L.T / n + 0.1 * np.eye(n)
    Lr = rng.standard_normal((m, m))
    R = Lr @ Lr.T / m + 0.5 * np.eye(m)
    kw = {}
    if input_bounds:
        kw["u_min"] = -rng.uniform(0.5, 2.0, m)
        kw["u_max"] = rng.uniform(0.5, 2.0, m)
    if state_bounds:
        xb = rng.uniform(3.0, 6.0, n)
        x_min, x_max = -xb.copy(), xb.copy()
        if n >= 3:
            x_max[0] = np.inf
            x_min[-1] = -np.inf
        kw["x_min"], kw["x_max"] = x_min, x_max
    if terminal == "random":
        Lp = rng.standard_normal((n, n))
        kw["P"] = Lp @ Lp.T + np.eye(n)
    return MPCProblem.from_arrays(A, B, Q, R, N=N, **kw)


@pytest.fixture
def paper_problem():
    from lurie_cert.io import load_problem

    return load_problem(PAPER_TOML)


@pytest.fixture
def make_problem():
    """Factory fixture: ``make_problem(seed, n, m, N, **kw)`` (see random_problem)."""
    return random_problem


# --------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------

def toml_value(v):
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    arr = np.asarray(v, dtype=float)
    if arr.ndim == 0:
        return toml_float(float(arr))
    return "[" + ", ".join(toml_value(x) for x in arr) + "]"


def toml_float(f):
    if np.isposinf(f):
        return "inf"
    if np.isneginf(f):
        return "-inf"
    return repr(f)


def write_toml(path, tables):
    """Write {table: {key: value}} as TOML (floats round-trip exactly)."""
    lines = []
    for table, entries in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in entries.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def problem_tables(p):
    """TOML tables of an MPCProblem (infinite bounds written as inf)."""
    return {"system": dict(A=p.A, B=p.B), "cost": dict(Q=p.Q, R=p.R, P=p.P), "horizon": dict(N=p.N),
            "constraints": dict(u_min=p.u_min, u_max=p.u_max, x_min=p.x_min, x_max=p.x_max)}


# --------------------------------------------------------------------------
# independent references
# --------------------------------------------------------------------------

def simulate_cost(problem, x0, u):
    """MPC cost of the input sequence ``u`` (flat, length N m) by simulation."""
    p = problem
    U = np.asarray(u, dtype=float).reshape(p.N, p.m)
    x = np.asarray(x0, dtype=float)
    J = 0.0
    for i in range(p.N):
        J += x @ p.Q @ x + U[i] @ p.R @ U[i]
        x = p.A @ x + p.B @ U[i]
    return J + x @ p.P @ x


def simulate_states(problem, x0, u):
    """Predicted states x_1..x_N, shape (N, n)."""
    p = problem
    U = np.asarray(u, dtype=float).reshape(p.N, p.m)
    x = np.asarray(x0, dtype=float)
    out = []
    for i in range(p.N):
        x = p.A @ x + p.B @ U[i]
        out.append(x)
    return np.array(out)


class SparseMPC:
    """The sparse MPC (states are variables, dynamics are equalities), cvxpy + Clarabel."""

    def __init__(self, problem):
        import cvxpy as cp

        p = problem
        self.problem = p
        self.x0 = cp.Parameter(p.n)
        self.X = cp.Variable((p.N + 1, p.n))
        self.U = cp.Variable((p.N, p.m))
        cost = cp.quad_form(self.X[p.N], cp.psd_wrap(p.P))
        cons = [self.X[0] == self.x0]
        fu_hi, fu_lo = np.isfinite(p.u_max), np.isfinite(p.u_min)
        fx_hi, fx_lo = np.isfinite(p.x_max), np.isfinite(p.x_min)
        for i in range(p.N):
            cost += cp.quad_form(self.X[i], cp.psd_wrap(p.Q)) + cp.quad_form(self.U[i], cp.psd_wrap(p.R))
            cons.append(self.X[i + 1] == p.A @ self.X[i] + p.B @ self.U[i])
            if fu_hi.any():
                cons.append(self.U[i][fu_hi] <= p.u_max[fu_hi])
            if fu_lo.any():
                cons.append(self.U[i][fu_lo] >= p.u_min[fu_lo])
            if fx_hi.any():
                cons.append(self.X[i + 1][fx_hi] <= p.x_max[fx_hi])
            if fx_lo.any():
                cons.append(self.X[i + 1][fx_lo] >= p.x_min[fx_lo])
        self.prob = cp.Problem(cp.Minimize(cost), cons)

    def solve(self, x0):
        """Return (u flat, optimal cost) or (None, None) when infeasible."""
        self.x0.value = np.asarray(x0, dtype=float)
        self.prob.solve(**CLARABEL_TIGHT)
        if self.prob.status in ("infeasible", "infeasible_inaccurate"):
            return None, None
        assert self.prob.status == "optimal", self.prob.status
        return np.asarray(self.U.value).reshape(-1), float(self.prob.value)


@pytest.fixture
def sparse_mpc():
    return SparseMPC


def qp_reference(qp, x):
    """Solve ``min u'Hu + 2(Fx)'u  s.t. G u <= S_u x + w`` with cvxpy + Clarabel."""
    import cvxpy as cp

    u = cp.Variable(qp.nu)
    x = np.asarray(x, dtype=float)
    obj = cp.quad_form(u, cp.psd_wrap(np.asarray(qp.H))) + 2 * (qp.F @ x) @ u
    cons = [qp.G @ u <= qp.S_u @ x + qp.w] if qp.G.shape[0] else []
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(**CLARABEL_TIGHT)
    assert prob.status == "optimal", prob.status
    return np.asarray(u.value)


@pytest.fixture
def qp_solve():
    return qp_reference


def kkt_violation(qp, x, u):
    """Independent KKT check of ``u`` for the condensed QP at ``x``.

    Returns the worst of: primal infeasibility, and the stationarity
    residual ``H u + F x + G_A' λ`` with λ >= 0 on the (numerically) active
    rows found by non-negative least squares; all relative to the data.
    """
    H, G = np.asarray(qp.H), np.asarray(qp.G)
    b = qp.S_u @ x + qp.w
    grad = H @ u + qp.F @ x
    scale = max(1.0, np.abs(H).max() * max(1.0, np.abs(u).max()), np.abs(qp.F @ x).max(initial=0.0))
    slack = b - G @ u
    primal = max(0.0, -slack.min(initial=0.0)) / max(1.0, np.abs(b).max(initial=0.0))
    active = np.flatnonzero(slack <= 1e-7 * max(1.0, np.abs(b).max(initial=0.0)))
    if active.size:
        lam, _ = scipy.optimize.nnls(G[active].T, -grad)
        stat = np.abs(grad + G[active].T @ lam).max()
    else:
        stat = np.abs(grad).max()
    return max(primal, stat / scale)


@pytest.fixture
def kkt():
    return kkt_violation


def feasible_states(problem, sparse, rng, count, *, scale, tries=200):
    """Random states at which the sparse MPC is feasible, with their solutions."""
    X, sols = [], []
    for _ in range(tries):
        x0 = scale * rng.standard_normal(problem.n)
        u, J = sparse.solve(x0)
        if u is not None:
            X.append(x0)
            sols.append((u, J))
            if len(X) == count:
                break
    return np.array(X), sols


@pytest.fixture
def find_feasible():
    return feasible_states
