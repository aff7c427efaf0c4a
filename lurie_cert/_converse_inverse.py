"""Inverse LQR, the gauge of the condensed QP and the region LMIs (private; see :mod:`lurie_cert.converse`).

Everything here depends on the model ``(A, B)`` and the costs only, never on
the data: the inverse-LQR family of an interior gain (docs/design-notes.md §7, step
2), the gauge ``(S - A'SA, -B'SB, S)`` that no law can see, the
best-conditioned member of a cost's scale-and-gauge class, and the paper's
region LMIs with the right signs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from . import _sdp
from .errors import DimensionError, InputError, SolverFailure

__all__: list[str] = []  # private: re-exported by lurie_cert.converse


def _sym_basis(k):
    out = []
    for i in range(k):
        for j in range(i + 1):
            E = np.zeros((k, k))
            E[i, j] = E[j, i] = 1.0
            out.append(E)
    return out


# --------------------------------------------------------------------------
# inverse LQR on the interior piece
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class InverseLQR:
    """Inverse LQR of an interior gain ``E`` (discrete time, stationary cost-to-go).

    Attributes
    ----------
    Q, R, P : the member chosen (``P`` is then DARE(Q, R))
    family_dimension : dimension of the family of (Q, R, P) solving the
        inverse-LQR equations, modulo scale
    basis : tuple of (P_k, R_k) spanning the linear family (Q follows)
    alpha : the minimised upper bound in ``I ⪯ blkdiag(Q, R) ⪯ αI``
    normalisation : "Q, R >= I" (the spec's), "R >= I" (when no member has
        Q ≻ 0), or "relaxed" (no member with Q ⪰ 0: Q fitted, not exact)
    residual : largest residual of the two equations, relative
    """

    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    family_dimension: int
    basis: tuple
    alpha: float
    normalisation: str
    residual: float

    def contains(self, Q, R, P, *, rtol=1e-6):
        """Whether (Q, R, P), up to scale, lies in the family."""
        return _family_distance(self.basis, R, P, Q, self._A, self._B, self._E) <= rtol

    _A: np.ndarray = field(default=None, repr=False)
    _B: np.ndarray = field(default=None, repr=False)
    _E: np.ndarray = field(default=None, repr=False)


def _gain_residual(A, B, E, P, R):
    return (R + B.T @ P @ B) @ E + B.T @ P @ A


def _q_of(A, B, E, P, R):
    AE = A + B @ E
    Q = P - AE.T @ P @ AE - E.T @ R @ E
    return 0.5 * (Q + Q.T)


def _family_distance(basis, R, P, Q, A, B, E):
    """Relative distance of (P, R) from the span of the basis, and of Q from its formula."""
    v = np.r_[P.ravel(), R.ravel()]
    Bm = np.array([np.r_[Pk.ravel(), Rk.ravel()] for Pk, Rk in basis]).T
    if Bm.size == 0:
        return np.inf
    c = np.linalg.lstsq(Bm, v, rcond=None)[0]
    d1 = np.linalg.norm(Bm @ c - v) / max(np.linalg.norm(v), 1e-300)
    Qf = _q_of(A, B, E, P, R)
    d2 = np.linalg.norm(Qf - Q) / max(np.linalg.norm(Q) + np.linalg.norm(P), 1e-300)
    return max(d1, d2)


def inverse_lqr(A, B, E, *, rank_rtol=1e-8):
    """Inverse LQR for the interior gain ``u = E x`` (discrete time).

    Solves ``(R + B'PB) E = -B'PA``, ``Q = P - A_E'PA_E - E'RE``
    (``A_E = A + BE``) with ``Q ⪰ 0``, ``R ≻ 0``, normalised by
    ``I ⪯ blkdiag(Q, R) ⪯ αI``, α minimised (a small SDP, Clarabel; the
    solution is re-checked in numpy).  The family dimension is the
    dimension of the solution space of the linear equations less one (the
    scale): for ``n`` states and ``m`` inputs it is generically
    ``n(n+1)/2 + m(m+1)/2 - nm - 1`` (0 for a scalar system: the ratio Q/R
    is fixed by the gain).

    Returns
    -------
    InverseLQR
    """
    import cvxpy as cp

    A = np.atleast_2d(np.asarray(A, float))
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    E = np.atleast_2d(np.asarray(E, float))
    n, m = B.shape
    if E.shape != (m, n):
        raise DimensionError(f"E must have shape {(m, n)}, found {E.shape}")
    bp, br = _sym_basis(n), _sym_basis(m)
    cols = [_gain_residual(A, B, E, Pk, np.zeros((m, m))).ravel() for Pk in bp]
    cols += [_gain_residual(A, B, E, np.zeros((n, n)), Rk).ravel() for Rk in br]
    M = np.array(cols).T  # (mn, d)
    _, sv, Vt = np.linalg.svd(M)
    rank = int(np.sum(sv > rank_rtol * max(sv.max(initial=0), 1e-300)))
    kernel = Vt[rank:].T  # (d, k)
    k = kernel.shape[1]
    basis = []
    for c in kernel.T:
        Pk = sum(ci * Bk for ci, Bk in zip(c[:len(bp)], bp))
        Rk = sum(ci * Bk for ci, Bk in zip(c[len(bp):], br))
        basis.append((Pk, Rk))
    if k == 0:
        raise InputError("the interior gain is not the optimal gain of any cost: the inverse-LQR "
                         "equations have only the zero solution")
    AE = A + B @ E
    c = cp.Variable(k)
    alpha = cp.Variable()
    P = sum(c[i] * basis[i][0] for i in range(k))
    R = sum(c[i] * basis[i][1] for i in range(k))
    Q = P - AE.T @ P @ AE - E.T @ R @ E
    Qs, Rs, Ps = (0.5 * (Q + Q.T), 0.5 * (R + R.T), 0.5 * (P + P.T))
    blk = cp.bmat([[Qs, np.zeros((n, m))], [np.zeros((m, n)), Rs]])
    attempts = [
        ("Q, R >= I", [blk >> np.eye(n + m), blk << alpha * np.eye(n + m), Ps >> 0]),
        ("R >= I", [Qs >> 0, Rs >> np.eye(m), blk << alpha * np.eye(n + m), Ps >> 0]),
    ]
    for name, cons in attempts:
        prob = cp.Problem(cp.Minimize(alpha), cons)
        # the package's status policy (optimal_inaccurate is a failure): else the next normalisation
        if _sdp.run(prob, "clarabel", fallback="scs").ok and c.value is not None:
            cv = c.value
            Pv = sum(cv[i] * basis[i][0] for i in range(k))
            Rv = sum(cv[i] * basis[i][1] for i in range(k))
            Pv, Rv = 0.5 * (Pv + Pv.T), 0.5 * (Rv + Rv.T)
            Qv = _q_of(A, B, E, Pv, Rv)
            # re-check in numpy; the normalisation bound may be slightly violated
            ok = (np.linalg.eigvalsh(Qv).min() >= -1e-7 * np.abs(Qv).max()
                  and np.linalg.eigvalsh(Rv).min() > 0 and np.linalg.eigvalsh(Pv).min() >= -1e-7 * np.abs(Pv).max())
            if ok:
                res = np.abs(_gain_residual(A, B, E, Pv, Rv)).max() / max(1.0, np.abs(Pv).max())
                return InverseLQR(Qv, Rv, Pv, k - 1, tuple(basis), float(alpha.value), name, float(res),
                                  A, B, E)
    # no member with Q >= 0: keep the gain equation, fit Q (the cost-to-go is then not stationary)
    Qv_ = cp.Variable((n, n), symmetric=True)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Qv_ - Q) + 1e-6 * alpha),
                      [Qv_ >> 0, Rs >> np.eye(m), Ps >> 0, blk << alpha * np.eye(n + m)])
    run = _sdp.run(prob, "clarabel", fallback="scs")
    if not run.ok or c.value is None or Qv_.value is None:
        raise SolverFailure(f"inverse LQR: the relaxed SDP returned status {run.status} ({run.solver})")
    cv = c.value
    Pv = sum(cv[i] * basis[i][0] for i in range(k))
    Rv = sum(cv[i] * basis[i][1] for i in range(k))
    Pv, Rv = 0.5 * (Pv + Pv.T), 0.5 * (Rv + Rv.T)
    Qv = 0.5 * (Qv_.value + Qv_.value.T)
    res = np.abs(Qv - _q_of(A, B, E, Pv, Rv)).max() / max(1.0, np.abs(Pv).max())
    return InverseLQR(Qv, Rv, Pv, k - 1, tuple(basis), float(alpha.value), "relaxed", float(res), A, B, E)


# --------------------------------------------------------------------------
# the paper's region LMIs, with the right signs
# --------------------------------------------------------------------------

def region_lmis(A, B, gains, Q, R, *, margin=1e-9):
    """Check the region LMIs of the paper's section 5 for given (Q, R).

    For each unsaturated piece gain ``E_i`` (``Φ_i = A + B E_i``) find
    ``P_i ≻ 0`` with ``Φ_i' P_i Φ_i - P_i ⪯ -(Q + E_i' R E_i)``.  The paper
    prints ``P_i, Q, R ≺ 0`` and ``≻`` in the LMI (eq:LMI_partition); with
    those signs the condition is not a decrease condition.  With the right
    signs it holds for any stabilising gain once ``Q, R`` are small enough,
    so it is a check, not a recovery.  Each LMI is a Lyapunov equation:
    it is feasible iff ``Φ_i`` is Schur, and ``P_i`` solves it.

    Returns a list of ``(feasible, P_i)``.
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    out = []
    for E in gains:
        Phi = A + B @ np.asarray(E, float)
        if np.max(np.abs(np.linalg.eigvals(Phi))) >= 1 - margin:
            out.append((False, None))
            continue
        W = Q + E.T @ R @ E
        Pi = scipy.linalg.solve_discrete_lyapunov(Phi.T, W + margin * np.eye(A.shape[0]))
        Pi = 0.5 * (Pi + Pi.T)
        lhs = Phi.T @ Pi @ Phi - Pi + W
        ok = np.linalg.eigvalsh(lhs).max() <= 1e-9 * max(1.0, np.abs(Pi).max()) and np.linalg.eigvalsh(Pi).min() > 0
        out.append((bool(ok), Pi))
    return out


def _sym_coords(n, m):
    """Basis of (dQ, dR, dP) directions: every symmetric entry."""
    out = []
    Zn, Zm = np.zeros((n, n)), np.zeros((m, m))
    for E in _sym_basis(n):
        out.append((E, Zm, Zn))
    for E in _sym_basis(m):
        out.append((Zn, E, Zn))
    for E in _sym_basis(n):
        out.append((Zn, Zm, E))
    return out


def gauge_basis(A, B):
    """Cost changes that no MPC law can see: ``(S - A'SA, -B'SB, S)`` with ``B'SA = 0``.

    Adding ``x'Sx - x+'Sx+`` to every stage cost telescopes to
    ``x_0'Sx_0 - x_N'Sx_N``: a constant plus a terminal term.  With
    ``B'SA = 0`` the added stage term has no ``x'u`` cross term, so it is
    ``x'(S - A'SA)x - u'B'SBu``: a change of ``Q`` and ``R``, and ``S`` moves
    to ``P``.  The condensed QP (H, F) is unchanged, so the law is unchanged
    everywhere, for every horizon and every constraint.  With ``A``
    invertible, ``B'SA = 0`` means ``SB = 0``: the dimension is
    ``(n - m)(n - m + 1) / 2`` (1 for the seed example).
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    basis = _sym_basis(A.shape[0])
    M = np.array([(B.T @ S @ A).ravel() for S in basis]).T
    _, sv, Vt = np.linalg.svd(M)
    rank = int(np.sum(sv > 1e-10 * max(sv.max(initial=0), 1e-300)))
    out = []
    for c in Vt[rank:]:
        S = sum(ci * Si for ci, Si in zip(c, basis))
        out.append((S - A.T @ S @ A, -B.T @ S @ B, S))
    return out


def _vec(Q, R, P):
    return np.r_[np.ravel(Q), np.ravel(R), np.ravel(P)]


def equivalent_costs(model, costs1, costs2, *, rtol=1e-8):
    """Whether two cost triples give the same MPC law at every state.

    They do when their condensed QPs are proportional: ``(H2, F2) = c (H1,
    F1)`` with ``c > 0`` (scale and the gauge of :func:`gauge_basis`).
    """
    from .converse import _Model, model_iv

    mdl = model if isinstance(model, _Model) else model_iv(model)
    H1, F1 = mdl.HF(*costs1)
    H2, F2 = mdl.HF(*costs2)
    v1, v2 = np.r_[H1.ravel(), F1.ravel()], np.r_[H2.ravel(), F2.ravel()]
    c = float(v1 @ v2 / (v1 @ v1))
    return bool(c > 0 and np.linalg.norm(v2 - c * v1) <= rtol * np.linalg.norm(v2))


def _canonical(mdl, Q, R, P):
    """Within scale and gauge, the member with the best-conditioned blkdiag(Q, R).

    Minimise α over ``I ⪯ blkdiag(Q', R') ⪯ αI`` (else ``R' ⪰ I``,
    ``Q' ⪰ 0``), ``P' ⪰ 0``, where ``(Q', R', P') = t (Q, R, P) + gauge``.
    The result is checked to condense to the same QP up to scale.
    """
    import cvxpy as cp

    gb = gauge_basis(mdl.A, mdl.B)
    if not gb:
        return Q, R, P
    n, m = mdl.n, mdl.m
    t = cp.Variable(nonneg=True)
    c = cp.Variable(len(gb))
    alpha = cp.Variable()
    Qc = t * Q + sum(c[k] * gb[k][0] for k in range(len(gb)))
    Rc = t * R + sum(c[k] * gb[k][1] for k in range(len(gb)))
    Pc = t * P + sum(c[k] * gb[k][2] for k in range(len(gb)))
    Qc, Rc, Pc = (0.5 * (M + M.T) for M in (Qc, Rc, Pc))
    blk = cp.bmat([[Qc, np.zeros((n, m))], [np.zeros((m, n)), Rc]])
    I = np.eye(n + m)
    for cons in ([blk >> I, blk << alpha * I, Pc >> 0],
                 [Qc >> 0, Rc >> np.eye(m), blk << alpha * I, Pc >> 0]):
        prob = cp.Problem(cp.Minimize(alpha), cons)
        # the package's status policy (optimal_inaccurate is a failure): else the next
        # normalisation, else the costs unchanged
        if not _sdp.run(prob, "clarabel", fallback="scs").ok or c.value is None:
            continue
        tv, cvv = float(t.value), c.value
        Qn = tv * Q + sum(cvv[k] * gb[k][0] for k in range(len(gb)))
        Rn = tv * R + sum(cvv[k] * gb[k][1] for k in range(len(gb)))
        Pn = tv * P + sum(cvv[k] * gb[k][2] for k in range(len(gb)))
        Qn, Rn, Pn = (0.5 * (M + M.T) for M in (Qn, Rn, Pn))
        # never trust the solver: clip tiny negative eigenvalues, re-check the QP
        Qn, Pn = _clip_psd(Qn), _clip_psd(Pn)
        if (tv > 0 and np.linalg.eigvalsh(Rn).min() > 0
                and equivalent_costs(mdl, (Q, R, P), (Qn, Rn, Pn), rtol=1e-9)):
            return Qn, Rn, Pn
    return Q, R, P


def _clip_psd(M, rtol=1e-10):
    w, V = np.linalg.eigh(M)
    if w.min() >= 0:
        return M
    if w.min() < -rtol * max(1.0, np.abs(w).max()):
        return M
    M = (V * np.maximum(w, 0)) @ V.T
    return 0.5 * (M + M.T)
