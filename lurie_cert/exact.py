"""Exact solution of the condensed QP, state by state.

"Exact" means: the active set is identified (Clarabel gives the first
guess), the equality-constrained KKT system of that active set is solved
directly, and the result is accepted only if it satisfies every KKT
condition (primal feasibility, dual sign, complementarity, stationarity)
to a tolerance near machine precision, relative to the data.  When the
first guess fails, a primal-dual active-set correction is tried; if that
also fails the state is reported, never silently approximated.

Multipliers follow our convention (cost ``u'Hu + 2(Fx)'u``), so the KKT
conditions read ``H u + F x + G' λ = 0`` with ``λ >= 0``; ``λ`` is half of
the textbook multiplier of ``1/2 u'(2H)u``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _qp
from ._util import format_state, jsonable
from .errors import DimensionError, InfeasibleStateError, InputError, SolverFailure
from .mpc import as_qp

__all__ = ["ExactSolution", "solve_exact", "fixed_point", "min_violation", "feasible_states", "refine_on_active_set"]

_BATCH_MIN = 8  # below this many states the batched guess is not worth it


@dataclass(frozen=True)
class ExactSolution:
    """Exact QP solutions for a batch of states.

    Attributes
    ----------
    u : (batch, Nm) optimal input sequences (NaN where infeasible)
    lam : (batch, c) multipliers of every QP row (NaN where infeasible)
    feasible : (batch,) bool
    reason : tuple of str, one per state ("" when feasible)
    kkt_residual : (batch,) worst relative KKT residual of each accepted point
    """

    u: np.ndarray
    lam: np.ndarray
    feasible: np.ndarray
    reason: tuple
    kkt_residual: np.ndarray

    @property
    def first_move(self) -> np.ndarray:
        return self.u[:, : self._m]

    _m: int = 1

    def summary(self) -> str:
        """One line: how many states were solved, and the worst KKT residual accepted."""
        s, ok = len(self.feasible), int(np.sum(self.feasible))
        worst = float(np.max(self.kkt_residual[self.feasible])) if ok else float("nan")
        line = f"exact MPC at {s} states: {ok} feasible"
        if ok:
            line += f", worst relative KKT residual {worst:.2e}"
        if ok < s:
            first = next(r for r, f in zip(self.reason, self.feasible) if not f)
            line += f"; {s - ok} infeasible (first: {first})"
        return line

    def to_json(self) -> dict:
        """Strict-JSON data (NaN as null): u, first_move, lam, feasible, reason, kkt_residual."""
        return jsonable({"u": self.u, "first_move": self.first_move, "lam": self.lam, "feasible": self.feasible,
                         "reason": list(self.reason), "kkt_residual": self.kkt_residual})


def _network_guess(qp, X, rows, B, U, LAM, res_all, idx, hscale):
    """Exact solutions for many states at once, from the network and its polish.

    The merged, Jacobi-scaled network (K = 0) runs a few layers at a time,
    vectorised over the states; after each block every unfinished state is
    polished (its active set read off the units, solved, and improved by
    active-set steps, :class:`lurie_cert.polish.Polisher`).  This is only a
    guess: a state counts as solved only when its KKT conditions verify to
    ``KKT_TOL`` relative (:func:`lurie_cert._qp.kkt_residual`).  Fills the
    rows ``idx[ok]`` of U, LAM, res_all and returns ``ok``.
    """
    from .network import implicit_network, layer_map
    from .polish import Polisher, unit_pattern

    net = implicit_network(qp, formulation="merged", scaling="jacobi")
    pol = Polisher(net)
    Gn = np.asarray(qp.G)[rows]
    H = np.asarray(qp.H)
    Fx = X @ np.asarray(qp.F).T
    ok = np.zeros(X.shape[0], dtype=bool)
    step = layer_map(net, X)
    V = np.zeros((X.shape[0], net.n_units))
    todo = np.arange(X.shape[0])
    done_layers = 0
    with np.errstate(all="ignore"):
        for layers in (1, 10, 50, 300):
            for _ in range(layers - done_layers):
                V = step(V)
            done_layers = layers
            # a pattern with more active units than variables is never a regular vertex: the
            # states whose guess has one wait for more layers (infeasible states keep them)
            lo_t, hi_t = net.thresholds(X[todo])
            k = np.count_nonzero(unit_pattern(V[todo], lo_t, hi_t), axis=1)
            try_now = k <= qp.nu
            r = pol.polish(X[todo], np.where(try_now[:, None], V[todo], 0.0), steps=8, tol=0.0)
            lam, _ = pol.multipliers(r.sigma)
            Uc = np.where(np.isfinite(r.U), r.U, 0.0)
            res = _qp.kkt_residual(H, Fx[todo], Gn, B[todo], Uc, lam, hscale=hscale)
            good = try_now & np.isfinite(r.U).all(axis=1) & (res <= _qp.KKT_TOL)
            tgt = idx[todo[good]]
            U[tgt] = Uc[good]
            LAM[tgt] = 0.0
            LAM[np.ix_(tgt, rows)] = lam[good]
            res_all[tgt] = res[good]
            ok[todo[good]] = True
            todo = todo[~good]
            if todo.size == 0:
                break
    return ok


def _independent_rows(G, rows):
    """The rows (in the order given) that stay linearly independent of those kept before them."""
    keep = []
    for r in rows:
        if np.linalg.matrix_rank(G[keep + [int(r)]]) == len(keep) + 1:
            keep.append(int(r))
    return np.array(sorted(keep), dtype=int)


def _from_interior_point(H, f, G, b, u0, lam0):
    """Active-set correction from an interior-point point, trying several readings of its active set.

    At a degenerate optimum (more tight rows than their rank, or weakly
    active rows) one reading can fail where another succeeds: the rows whose
    multiplier exceeds their slack; the tight rows; the rows with a clearly
    positive multiplier; the tight rows reduced to an independent subset,
    largest multiplier first.  The first that verifies is kept (best residual
    otherwise).
    """
    slack = b - G @ u0
    scale = max(1.0, np.abs(b).max(initial=0.0))
    lscale = max(1.0, np.abs(lam0).max(initial=0.0))
    tight = np.flatnonzero(slack < 1e-7 * scale)
    guesses = [np.flatnonzero(lam0 > np.maximum(slack, 0)), tight,
               np.flatnonzero(lam0 > 1e-8 * lscale),
               _independent_rows(G, tight[np.argsort(-lam0[tight])]) if tight.size else tight]
    best = None
    for guess in guesses:
        u, lam, res, _ = _qp.correct_active_set(H, f, G, b, guess)
        if best is None or res < best[2]:
            best = (u, lam, res)
        if res <= _qp.KKT_TOL:
            break
    return best


def solve_exact(qp, X, *, raise_infeasible=False) -> ExactSolution:
    """Solve the condensed QP exactly at each state in ``X``.

    Parameters
    ----------
    qp : QP or MPCProblem
    X : (batch, n) array of states
    raise_infeasible : bool
        Raise :class:`InfeasibleStateError` if any state is infeasible,
        naming them, instead of returning NaN rows.

    Returns
    -------
    ExactSolution
    """
    qp = as_qp(qp)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    if X.ndim != 2 or X.shape[1] != qp.n:
        raise DimensionError(f"states must have {qp.n} columns (the state dimension), found shape {X.shape}")
    if not np.isfinite(X).all():
        bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
        raise InputError(f"state {bad[0]} is not finite (NaN or inf)")
    batch = X.shape[0]
    H, G = np.asarray(qp.H), np.asarray(qp.G)
    rows = qp.network_rows
    state_rows = qp.state_only_rows
    Gn = G[rows]
    nu, c = qp.nu, G.shape[0]
    U = np.full((batch, nu), np.nan)
    LAM = np.full((batch, c), np.nan)
    feas = np.zeros(batch, dtype=bool)
    res_all = np.full(batch, np.nan)
    reasons = [""] * batch
    hscale = max(1.0, np.abs(H).max())
    B_all = X @ np.asarray(qp.S_u).T + np.asarray(qp.w)
    todo = np.ones(batch, dtype=bool)
    if state_rows.size:
        b_s = B_all[:, state_rows]
        tol_s = -1e-9 * np.maximum(1.0, np.abs(b_s).max(axis=1, initial=0.0))
        for k in np.flatnonzero((b_s < tol_s[:, None]).any(axis=1)):
            viol = state_rows[b_s[k] < tol_s[k]]
            reasons[k] = ("infeasible: constraint " + qp.labels[viol[0]]
                          + " cannot be met by any input (it does not depend on u)")
            todo[k] = False
    if rows.size and todo.sum() >= _BATCH_MIN:
        idx = np.flatnonzero(todo)
        ok = _network_guess(qp, X[idx], rows, B_all[idx][:, rows], U, LAM, res_all, idx, hscale)
        feas[idx[ok]] = True
        todo[idx[ok]] = False
    for k in np.flatnonzero(todo):
        x = X[k]
        f = qp.F @ x
        b = B_all[k, rows]
        status, u0, lam0 = _qp.interior_point(H, f, Gn, b)
        if status in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
            reasons[k] = "infeasible: no input sequence satisfies all constraints at this state"
            continue
        if u0 is None:
            reasons[k] = f"QP solver failed ({status}); no exact solution found"
            continue
        u, lam, res = _from_interior_point(H, f, Gn, b, u0, lam0)
        if res > _qp.KKT_TOL:
            if status not in ("Solved", "AlmostSolved"):
                reasons[k] = f"QP solver status {status}; no exact solution found"
                continue
            raise SolverFailure(f"state {k}: active-set polish failed (KKT residual {res:.2e})")
        U[k] = u
        LAM[k, :] = 0.0
        LAM[k, rows] = lam
        feas[k] = True
        res_all[k] = res
    if raise_infeasible and not feas.all():
        bad = np.flatnonzero(~feas)
        raise InfeasibleStateError(
            f"{bad.size} of {batch} states are infeasible (the MPC has no input sequence that meets its "
            f"constraints there), first: state {bad[0]} (0-based) x = {format_state(X[bad[0]])} "
            f"({reasons[bad[0]]})", states=bad)
    sol = ExactSolution(U, LAM, feas, tuple(reasons), res_all, qp.m)
    for a in (U, LAM, feas, res_all):
        a.setflags(write=False)
    return sol


def fixed_point(net, X, *, raise_infeasible=True) -> tuple[np.ndarray, np.ndarray, ExactSolution]:
    """Exact fixed point ``v*`` and exact ``u*`` of an implicit network at each state.

    The QP is solved exactly (:func:`solve_exact`), the unit activations
    ``σ* = ν`` are read from its multipliers, and ``v* = D σ* + ζ(x)``
    follows from the fixed-point equation itself.  Returns ``(V, U, sol)``
    (NaN rows of ``V`` where a state is infeasible).
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    sol = solve_exact(net.qp, X, raise_infeasible=raise_infeasible)
    lam = np.nan_to_num(np.asarray(sol.lam))
    up = np.array([u[0] for u in net.units], dtype=int)
    lower = np.array([u[1] for u in net.units], dtype=int)
    c = np.array([u[2] for u in net.units], dtype=float)
    nu_raw = lam[:, up] - np.where(lower >= 0, c, 0.0) * lam[:, np.maximum(lower, 0)]
    S = nu_raw / np.asarray(net.scale)
    V = S @ np.asarray(net.D).T + net.zeta(X)
    V[~np.asarray(sol.feasible)] = np.nan
    return V, np.asarray(sol.u), sol


def min_violation(qp, X) -> np.ndarray:
    """The least constraint violation any input sequence reaches at each state (0: feasible).

    One linear program per state (HiGHS, through scipy): minimise ``t``
    subject to ``G u - t <= S_u x + w`` and ``t >= 0``.  Its optimum is the
    distance, in the max-norm over rows, of the state from meeting every
    constraint; the MPC is feasible at ``x`` exactly when it is 0.  HiGHS
    decides to its own tolerance (about 1e-9 here), so a state within that
    of the feasibility boundary may come out on either side.
    """
    from scipy.optimize import linprog

    qp = as_qp(qp)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    G = np.asarray(qp.G)
    nu = qp.nu
    c = np.r_[np.zeros(nu), 1.0]
    A = np.c_[G, -np.ones(G.shape[0])]
    bounds = [(None, None)] * nu + [(0, None)]
    B = X @ np.asarray(qp.S_u).T + np.asarray(qp.w)
    out = np.zeros(X.shape[0])
    for k in range(X.shape[0]):
        r = linprog(c, A_ub=A, b_ub=B[k], bounds=bounds, method="highs")
        out[k] = float(r.fun) if r.status == 0 else np.inf
    return out


def feasible_states(qp, X, *, tol=1e-9) -> np.ndarray:
    """Whether the MPC has a feasible input sequence at each state (:func:`min_violation` <= ``tol``
    times the scale of the right-hand side)."""
    qp = as_qp(qp)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    B = X @ np.asarray(qp.S_u).T + np.asarray(qp.w)
    scale = np.maximum(1.0, np.abs(B).max(axis=1, initial=0.0))
    return min_violation(qp, X) <= tol * scale


def refine_on_active_set(qp, X, U, *, active_tol=1e-9) -> tuple[np.ndarray, np.ndarray]:
    """A reference solution refined on its own active set: ``(U_refined, refined)``.

    ``U`` are optimal sequences from :func:`solve_exact`.  The active rows
    (slack below ``active_tol`` relative) are taken as equalities, the KKT
    system of that equality-constrained QP is solved, and two steps of
    iterative refinement follow with the residuals in extended precision
    (``numpy.longdouble``, 80-bit on x86).  The refined point is kept only
    where it is still feasible, its multipliers keep their sign and it is
    no farther than 1e-6 from the given one; ``refined`` says where.  Used
    to check a network against a reference more accurate than its own
    certified answers, never as a certificate.
    """
    qp = as_qp(qp)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    U = np.atleast_2d(np.asarray(U, dtype=float)).copy()
    H, F, G = np.asarray(qp.H), np.asarray(qp.F), np.asarray(qp.G)
    S, w = np.asarray(qp.S_u), np.asarray(qp.w)
    ld = np.longdouble
    Hl, Gl, Fl, Sl, wl = (np.asarray(a, dtype=ld) for a in (H, G, F, S, w))
    ok = np.zeros(X.shape[0], dtype=bool)
    nu = H.shape[0]
    for k in range(X.shape[0]):
        x, u = X[k], U[k]
        if not np.all(np.isfinite(u)):
            continue
        b = S @ x + w
        slack = b - G @ u
        A = np.flatnonzero(slack <= active_tol * np.maximum(1.0, np.abs(b)))
        if A.size and (A.size > nu or np.linalg.matrix_rank(G[A]) < A.size):
            continue  # dependent active rows: the equality system is singular
        K = np.block([[2 * H, G[A].T], [G[A], np.zeros((A.size, A.size))]])
        rhs = np.r_[-2 * F @ x, b[A]]
        try:
            z = np.linalg.solve(K, rhs)
            for _ in range(2):
                zl = z.astype(ld)
                xl = x.astype(ld)
                r_top = -2 * (Fl @ xl) - 2 * (Hl @ zl[:nu]) - Gl[A].T @ zl[nu:]
                r_bot = (Sl[A] @ xl + wl[A]) - Gl[A] @ zl[:nu]
                z = z + np.linalg.solve(K, np.asarray(np.r_[r_top, r_bot], dtype=float))
        except np.linalg.LinAlgError:
            continue
        ur, lam = z[:nu], z[nu:]
        feas = np.all(b - G @ ur >= -1e-9 * np.maximum(1.0, np.abs(b)))
        if feas and np.all(lam >= -1e-9) and np.abs(ur - u).max() <= 1e-6:
            U[k] = ur
            ok[k] = True
    return U, ok
