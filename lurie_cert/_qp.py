"""Private numerical core of the condensed QP: KKT systems, active sets, certificates.

One implementation of each mechanism that the exact solver, the network
polish, the piecewise-affine laws and the converse share.  The QP is ours
(docs/design-notes.md §1)::

    min_u  u'Hu + 2 f'u   s.t.   G u <= b,        f = F x,  b = S_u x + w

with KKT conditions ``H u + f + G'λ = 0``, ``λ >= 0``, ``G u <= b``,
``λ'(b - G u) = 0``; ``λ`` is half of the textbook multiplier of
``½ u'(2H)u``.

* :func:`kkt_solve`: the equality-constrained QP of one active set, for many
  right-hand sides at once (a batch of states, or the columns of a law);
* :func:`active_law`: the exact affine law of ``u`` and ``λ`` on an active set;
* :func:`kkt_residual`: the worst relative KKT residual of ``(u, λ)``, batched;
* :func:`correct_active_set`: primal-dual active-set correction from a guess;
* :func:`interior_point`: one Clarabel solve, the first guess where no better
  one exists (its status is classified, never trusted).

The duality-gap certificate of a network evaluation, which works in the
network's unit space, is :meth:`lurie_cert.polish.Polisher.certify`.
"""

from __future__ import annotations

import numpy as np

__all__: list[str] = []  # private: used by the package only

KKT_TOL = 1e-9  # relative KKT residual accepted as "exact" (rounding of the data)
EPS = np.finfo(float).eps


def kkt_solve(H: np.ndarray, GA: np.ndarray, rhs_u: np.ndarray, rhs_b: np.ndarray):
    """Solve ``[H GA'; GA 0] [u; λ_A] = [rhs_u; rhs_b]`` for every column.

    ``rhs_u`` is (nu, s) and ``rhs_b`` (k, s).  Dependent active rows make
    the multipliers non-unique; then the least-norm solution is taken (``u``
    is still unique, ``H`` being positive definite).  Returns ``(u, λ_A)``
    with shapes (nu, s) and (k, s).
    """
    nu, k = H.shape[0], GA.shape[0]
    if k == 0:
        return np.linalg.solve(H, rhs_u), np.zeros((0,) + np.shape(rhs_u)[1:])
    KKT = np.zeros((nu + k, nu + k))
    KKT[:nu, :nu] = H
    KKT[:nu, nu:] = GA.T
    KKT[nu:, :nu] = GA
    sol = solve_or_lstsq(KKT, np.concatenate([rhs_u, rhs_b], axis=0))
    return sol[:nu], sol[nu:]


def solve_or_lstsq(A, rhs, *, check_rank=False):
    """``A^-1 rhs``, or the least-norm least-squares solution where ``A`` is singular.

    ``check_rank`` tests the numerical rank first (an SVD), for callers that
    keep the solution without verifying it; the others verify it anyway.
    """
    if check_rank and np.linalg.matrix_rank(A) < A.shape[0]:
        return np.linalg.lstsq(A, rhs, rcond=None)[0]
    try:
        sol = np.linalg.solve(A, rhs)
        if np.all(np.isfinite(sol)):
            return sol
    except np.linalg.LinAlgError:
        pass
    return np.linalg.lstsq(A, rhs, rcond=None)[0]


def active_law(H, F, GA, SA, wA):
    """Exact affine law on one active set: ``u = Ux x + U0``, ``λ_A = Lx x + L0``.

    From ``H u + F x + GA'λ_A = 0`` and ``GA u = SA x + wA``.
    """
    n = F.shape[1]
    rhs_u = np.zeros((H.shape[0], n + 1))
    rhs_u[:, :n] = -F
    rhs_b = np.c_[SA, wA] if GA.shape[0] else np.zeros((0, n + 1))
    u, lam = kkt_solve(H, GA, rhs_u, rhs_b)
    return u[:, :n], u[:, n], lam[:, :n], lam[:, n]


def kkt_residual(H, Fx, G, B, U, LAM, *, hscale=None):
    """Worst relative KKT residual of each state's ``(u, λ)``.

    Rows are states: ``Fx`` (s, nu), ``B`` (s, c), ``U`` (s, nu), ``LAM``
    (s, c).  Stationarity is relative to ``max(|H|, |F x|)``, primal
    feasibility to ``max(1, |b|)``, the dual sign to ``max(1, |λ|)`` and
    complementarity to their product.
    """
    Fx, B, U, LAM = (np.atleast_2d(a) for a in (Fx, B, U, LAM))
    hscale = max(1.0, np.abs(H).max()) if hscale is None else hscale
    slack = B - U @ G.T
    s0 = np.maximum(hscale, np.abs(Fx).max(axis=1, initial=0.0))
    s1 = np.maximum(1.0, np.abs(B).max(axis=1, initial=0.0))
    s2 = np.maximum(1.0, np.abs(LAM).max(axis=1, initial=0.0))
    stat = np.abs(U @ H + Fx + LAM @ G).max(axis=1, initial=0.0) / s0
    primal = np.maximum(-slack, 0).max(axis=1, initial=0.0) / s1
    dual = np.maximum(-LAM, 0).max(axis=1, initial=0.0) / s2
    comp = np.abs(LAM * slack).max(axis=1, initial=0.0) / (s1 * s2)
    return np.maximum.reduce([stat, primal, dual, comp])


def solve_on_active(H, f, G, b, active):
    """``(u, λ)`` of one state with the rows ``active`` held as equalities (λ full length)."""
    active = np.asarray(active, dtype=int)
    u, lamA = kkt_solve(H, G[active], -f[:, None], b[active][:, None])
    lam = np.zeros(G.shape[0])
    lam[active] = lamA[:, 0]
    return u[:, 0], lam


def correct_active_set(H, f, G, b, active, *, tol=KKT_TOL, max_steps=None):
    """Primal-dual active-set correction of one state from a guessed active set.

    Solves the KKT system of the guess; while the point is not a KKT point
    to ``tol``, drops rows with negative multipliers and adds violated rows
    (Hintermüller, Ito & Kunisch 2002), stopping on a repeated set.
    Returns ``(u, λ, residual, active)`` of the best point met; the caller
    accepts it only if ``residual <= tol``.
    """
    hscale = max(1.0, np.abs(H).max())
    active = np.asarray(sorted(set(np.asarray(active, dtype=int).tolist())), dtype=int)
    steps = 4 * G.shape[0] + 5 if max_steps is None else int(max_steps)
    seen, best = set(), None
    bscale = max(1.0, np.abs(b).max(initial=0.0))
    for _ in range(steps):
        key = tuple(active.tolist())
        if key in seen:
            break
        seen.add(key)
        u, lam = solve_on_active(H, f, G, b, active)
        res = float(kkt_residual(H, f, G, b, u, lam, hscale=hscale)[0])
        if best is None or res < best[2]:
            best = (u, lam, res, active)
        if res <= tol:
            break
        slack = b - G @ u
        lscale = max(1.0, np.abs(lam).max(initial=0.0))
        drop = set(active[lam[active] < -1e-12 * lscale].tolist())
        add = set(np.flatnonzero(slack < -1e-12 * bscale).tolist())
        active = np.array(sorted((set(active.tolist()) - drop) | add), dtype=int)
    return best


def interior_point(H, f, G, b):
    """One Clarabel solve of the QP; returns ``(status, u, λ)`` (``u``, ``λ`` None on failure).

    Used only as a first guess of the active set: the caller verifies the
    KKT conditions itself.  Rust panics (a ``BaseException``) count as a
    solver failure.
    """
    import clarabel
    import scipy.sparse as sp

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = 1e-10
    settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    settings.max_iter = 200
    P = sp.triu(sp.csc_matrix(2.0 * H), format="csc")
    A = sp.csc_matrix(G)
    cones = [clarabel.NonnegativeConeT(G.shape[0])] if G.shape[0] else []
    try:
        sol = clarabel.DefaultSolver(P, 2.0 * f, A, b, cones, settings).solve()
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 -- Rust panics derive from BaseException
        return f"SolverPanic ({type(exc).__name__})", None, None
    return str(sol.status), np.array(sol.x), 0.5 * np.array(sol.z)
