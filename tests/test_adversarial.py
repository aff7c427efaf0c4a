"""An adversarial search of the run-time certificates, against an independent solver.

Random input- and state-constrained MPC problems (and raw QPs with
degenerate or nearly parallel rows) are built into networks, and the
networks are evaluated at states chosen to break them:

- on both sides of the feasibility boundary (bisection between a feasible
  and an infeasible state, decided by a linear program);
- near active-set changes (bisection between states whose optimal active
  sets differ);
- far outside the build region (x 10 and x 1000), and random ones.

The reference is DAQP (its own active-set solve), refined here on its
active set with extended-precision residuals, so that it is more accurate
than the answers it checks; feasibility is decided by HiGHS.  Nothing of
the toolbox's own exact path is used as the reference.

The claims checked: no state that the LP finds infeasible has a finite
bound, and no feasible state has a bound below its error (less the
reference's own rounding, a few ulps).  float32 evaluation is held to the
same.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from lurie_cert.build import build_network
from lurie_cert.errors import LurieCertError
from lurie_cert.fasteval import evaluate_batch
from lurie_cert.mpc import QP, MPCProblem, as_qp

daqp = pytest.importorskip("daqp")

TOL = 1e-6


# --------------------------------------------------------------------------
# the independent reference
# --------------------------------------------------------------------------
def lp_violation(qp, x):
    """Least max-violation of G u <= S x + w over u (0: feasible), by HiGHS."""
    G = np.asarray(qp.G)
    nu = G.shape[1]
    r = linprog(np.r_[np.zeros(nu), 1.0], A_ub=np.c_[G, -np.ones(G.shape[0])],
                b_ub=np.asarray(qp.S_u) @ x + np.asarray(qp.w), bounds=[(None, None)] * nu + [(0, None)],
                method="highs")
    return float(r.fun) if r.status == 0 else np.inf


def reference(qp, x):
    """u*, from DAQP's active set completed and refined here (None where no verified optimum is found).

    DAQP solves to its own tolerance (a row may be violated by 1e-9), so its
    active set is the start of a small primal-dual active-set iteration: the
    equality-constrained QP of the set is solved, with two refinement steps
    whose residuals are in extended precision, violated rows join the set and
    rows with a negative multiplier leave it, until the point is feasible to
    1e-12 and its multipliers are non-negative: the KKT conditions, checked.
    """
    from ctypes import c_int

    H, F, G = (np.array(a, dtype=float) for a in (qp.H, qp.F, qp.G))
    b = np.asarray(qp.S_u) @ x + np.asarray(qp.w)
    nu, c = H.shape[0], G.shape[0]
    big = 1e30
    bu = np.r_[np.full(nu, big), b]
    bl = np.full(nu + c, -big)
    u, _, flag, info = daqp.solve(np.array(2 * H), np.array(2 * F @ x), np.array(G), bu, bl,
                                  np.zeros(nu + c, dtype=c_int))
    if flag != 1:
        return None
    scale = max(1.0, np.abs(b).max())
    A = set(np.flatnonzero(np.asarray(info["lam"])[nu:] > 0).tolist())
    ld = np.longdouble
    for _ in range(20):
        Ai = np.array(sorted(A), dtype=int)
        if Ai.size and np.linalg.matrix_rank(G[Ai]) < Ai.size:
            return None  # dependent active rows: no unique multipliers to check
        K = np.block([[2 * H, G[Ai].T], [G[Ai], np.zeros((Ai.size, Ai.size))]])
        z = np.linalg.solve(K, np.r_[-2 * F @ x, b[Ai]])
        for _ in range(2):
            zl = z.astype(ld)
            top = -2 * (F.astype(ld) @ x.astype(ld)) - 2 * (H.astype(ld) @ zl[:nu]) - G[Ai].T.astype(ld) @ zl[nu:]
            bot = b[Ai].astype(ld) - G[Ai].astype(ld) @ zl[:nu]
            z = z + np.linalg.solve(K, np.asarray(np.r_[top, bot], dtype=float))
        ur, lr = z[:nu], z[nu:]
        slack = b - G @ ur
        viol = [int(i) for i in np.flatnonzero(slack < -1e-12 * scale) if i not in A]
        neg = [int(Ai[k]) for k in np.flatnonzero(lr < -1e-12 * max(1.0, np.abs(lr).max(initial=0)))]
        if not viol and not neg:
            return ur
        if viol:
            A.add(viol[int(np.argmin(slack[viol]))])
        else:
            A.discard(neg[0])
    return None


# --------------------------------------------------------------------------
# random problems
# --------------------------------------------------------------------------
def random_qp(rng):
    """A raw QP with general state-dependent rows, some exactly zero, doubled or nearly parallel."""
    n, nu = int(rng.integers(2, 5)), int(rng.integers(2, 7))
    c = max(3, int(rng.integers(nu, 3 * nu + 2)))
    M = rng.standard_normal((nu, nu))
    H = M @ M.T + 0.1 * np.eye(nu)
    F = rng.standard_normal((nu, n))
    G = rng.standard_normal((c, nu))
    G[-1] = -2.0 * G[0]                  # an exact opposite pair (merges)
    G[-2] = G[1] * (1 + 1e-13)           # nearly parallel to row 1 (must not merge)
    if rng.random() < 0.5:
        G[-3] = 0.0                      # a row no input moves
    S = rng.standard_normal((c, n)) * (rng.random((c, 1)) < 0.6)
    w = rng.uniform(0.2, 2, c)
    return QP.from_arrays(H, F, G, S, w, m=1)


def random_problem(rng, kind):
    if kind == "general":
        return random_qp(rng)
    n = int(rng.integers(2, 5))
    m = int(rng.integers(1, 3)) if kind != "parallel" else 1
    N = int(rng.integers(3, 9))
    A = rng.standard_normal((n, n))
    A *= rng.uniform(0.7, 1.25) / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    if rng.random() < 0.4:
        B[rng.integers(n)] = 0.0  # an unreachable state component: rows of G that are zero
    Q, R = np.eye(n), np.eye(m) * rng.uniform(0.1, 2)
    umax = rng.uniform(0.3, 2.0, m)
    kw = dict(N=N, u_min=-umax, u_max=umax)
    if kind in ("state", "parallel"):
        x_min, x_max = np.full(n, -np.inf), np.full(n, np.inf)
        for k in rng.choice(n, int(rng.integers(1, n + 1)), replace=False):
            side = rng.integers(3)
            if side != 0:
                x_max[k] = rng.uniform(0.3, 2.0)
            if side != 1:
                x_min[k] = -rng.uniform(0.3, 2.0)
        kw.update(x_min=x_min, x_max=x_max)
    p = MPCProblem.from_arrays(A, B, Q, R, **kw)
    if kind != "degenerate":
        return p
    # a raw QP whose rows include an exact duplicate and a nearly parallel copy of a bound
    qp = as_qp(p)
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    i = int(rng.integers(G.shape[0]))
    j = int(rng.integers(G.shape[0]))
    G2 = np.vstack([G, G[i], -G[j] * (1 + 1e-11)])
    S2 = np.vstack([S, S[i], -S[j]])
    w2 = np.r_[w, w[i], w[j] * rng.uniform(-1.5, 1.5)]
    return QP.from_arrays(qp.H, qp.F, G2, S2, w2, m=qp.m)


def bisect(qp, fa, fb, pred, steps=40):
    """A state on the boundary of ``pred`` between fa (pred true) and fb (false): both sides."""
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if pred(fa + mid * (fb - fa)):
            lo = mid
        else:
            hi = mid
    return [fa + lo * (fb - fa), fa + hi * (fb - fa)]


def adversarial_states(qp, rng, box, k=40):
    n = qp.n
    X = [rng.uniform(-box, box, (k, n)), rng.uniform(-box, box, (k // 4, n)) * 10,
         rng.uniform(-box, box, (4, n)) * 1000]
    cand = np.vstack(X)
    feas = np.array([lp_violation(qp, x) <= 1e-9 for x in cand])
    out = [cand]
    f_in, f_out = cand[feas], cand[~feas]
    for a, b in zip(f_in[:6], f_out[:6]):   # both sides of the feasibility boundary
        out.append(np.array(bisect(qp, a, b, lambda x: lp_violation(qp, x) <= 1e-12)))
    # near active-set changes: the sign pattern of DAQP's multipliers
    def pattern(x):
        u = reference(qp, x)
        if u is None:
            return None
        s = np.asarray(qp.S_u) @ x + np.asarray(qp.w) - np.asarray(qp.G) @ u
        return tuple(s <= 1e-9)

    inner = f_in[np.all(np.abs(f_in) <= box, axis=1)]
    for a, b in zip(inner[0:8:2], inner[1:8:2]):
        pa = pattern(a)
        if pa is not None and pattern(b) != pa:
            out.append(np.array(bisect(qp, a, b, lambda x: pattern(x) == pa, steps=30)))
    return np.vstack(out)


def check(qp, res, X, tol_ref=1e-13):
    """Count infeasible states with a finite bound and feasible states with bound < error."""
    false_feasible, unsound, checked = [], [], 0
    for i, x in enumerate(X):
        finite = np.isfinite(res.bound[i])
        viol = lp_violation(qp, x)
        if viol > 1e-9:
            if finite:
                false_feasible.append((i, viol, res.bound[i]))
            continue
        if not finite or viol > 0:
            continue
        u = reference(qp, x)
        if u is None:
            continue
        checked += 1
        err = np.abs(res.U[i] - u[: qp.m]).max()
        if err > res.bound[i] + tol_ref * max(1.0, np.abs(u).max()):
            unsound.append((i, err, res.bound[i]))
    return false_feasible, unsound, checked


KINDS = ["input", "state", "state", "parallel", "degenerate", "general"]


@pytest.mark.parametrize("seed", range(12))
def test_no_false_bound_on_random_problems(seed):
    rng = np.random.default_rng(1000 + seed)
    kind = KINDS[seed % len(KINDS)]
    problem = random_problem(rng, kind)
    qp = as_qp(problem)
    n = qp.n
    box = 0.2
    try:
        built = build_network(problem, tol=TOL, box_lo=np.full(n, -box), box_hi=np.full(n, box),
                              check_samples=150, cache_samples=300, seed=seed, feasible_part=True).built
    except LurieCertError as exc:  # a refusal is not a false certificate; say why in the log
        pytest.skip(f"build refused ({kind}): {exc}")
    X = adversarial_states(qp, rng, box)
    for dtype in (np.float64, np.float32):
        res = evaluate_batch(built, X, dtype=dtype)
        false_feasible, unsound, checked = check(qp, res, X)
        assert not false_feasible, (kind, dtype.__name__, "infeasible states with a finite bound",
                                    false_feasible[:3])
        assert not unsound, (kind, dtype.__name__, "bound below the error", unsound[:3])
        assert checked > 0
        # the states proven infeasible from x alone really are
        for i in np.flatnonzero(res.infeasible):
            assert lp_violation(qp, X[i]) > 1e-7 or refuted_by_rows(qp, X[i]), (kind, i)


def refuted_by_rows(qp, x):
    """Whether x violates a row that no input moves, or two opposite parallel rows leave a gap
    (``g u <= a`` and ``-c g u <= b`` with ``a + b / c < 0``): a check in exact terms that HiGHS,
    whose tolerance is about 1e-7, cannot make near the boundary."""
    G = np.asarray(qp.G)
    b = np.asarray(qp.S_u) @ x + np.asarray(qp.w)
    zero = ~np.any(G != 0, axis=1)
    if np.any(b[zero] < 0):
        return True
    nz = np.flatnonzero(~zero)
    for i in nz:
        for j in nz:
            if j == i:
                continue
            k = np.flatnonzero(G[i])[0]
            c = -G[j, k] / G[i, k]
            if c > 0 and np.allclose(G[j], -c * G[i], rtol=1e-12, atol=0) and b[i] + b[j] / c < 0:
                return True
    return False
