"""The SDP of the lifted loop: the one Lyapunov inequality with the repeated-nonlinearity supply.

Every solve goes through :mod:`lurie_cert._sdp` (one solver run, one status
policy: only ``"optimal"`` is used); every point is projected onto the exact
multiplier set and verified in numpy (:func:`verify_loop_point`) before use.
"""

from __future__ import annotations

import math

import numpy as np

from .. import _sdp
from .lift import ClosedLoop

__all__ = ["supply_matrix", "verify_loop_point"]

#: Clarabel for the region problem: stop short of the degenerate optimum (the
#: point is verified anyway; pushing the gap to 1e-8 ends in NumericalError).
_CLARABEL_REGION = {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-4, "tol_feas": 1e-7, "max_iter": 100}
_SCS_OPTIONS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iters": 20000}


# --------------------------------------------------------------------------
# the SDP: the one Lyapunov inequality with the repeated-nonlinearity supply


class _LoopSDP:
    """(LMI) of :mod:`lurie_cert.multipliers` for a closed loop, ``ρ`` a parameter.

    Supply: per group ``q_g' Λ N_g Λ p_g`` (``p = y - φ``, ``q = φ``,
    ``N_g`` symmetric, off-diagonal ``<= 0``, row sums ``>= 0``: the
    pairwise slope constraints and the circle terms, module docstring),
    plus, for a regional certificate at ``θ > 0``, ``Σ τ_c φ_c (y_c - φ_c -
    θ C_c ξ)``.  With ``repeated=False`` only the diagonal of ``N`` is free
    (the circle criterion).  ``objective="slack"`` maximises the slack of
    the Schur form under ``trace(P) = n`` (bisection on ρ);
    ``objective="region"`` minimises ``t`` with ``L' P L <= t I`` (the
    largest ellipsoid over the states of interest ``ξ = L x``).
    """

    def __init__(self, loop, *, repeated, theta, objective, L=None, solver):
        import cvxpy as cp

        self.loop, self.theta, self.repeated, self.solver = loop, float(theta), repeated, solver
        # Conditioning (an exact change of coordinates; the point is mapped back and
        # verified on the original data): every channel divided by its threshold
        # margin d_c, so that the slabs become |θ C'_c ξ| <= 1.  (A state
        # transform to the origin's Lyapunov coordinates made Clarabel fail.)
        T = Tinv = np.eye(loop.n_state)
        d = np.array([_margin_of(a, b) for a, b in zip(loop.lo, loop.hi)])
        dsc = np.where(np.isfinite(d) & (d > 0), d, 1.0)
        self.T, self.Tinv, self.dsc = T, Tinv, dsc
        A = Tinv @ loop.A @ T
        B = (Tinv @ loop.B) * dsc[None, :]
        C = (loop.C @ T) / dsc[:, None]
        Dm = loop.D * (dsc[None, :] / dsc[:, None])
        alpha = loop.alpha * dsc
        dn = d / dsc
        nx, nch = B.shape
        self.nx, self.nch = nx, nch
        self.Ep = np.hstack([C, Dm - np.eye(nch)])  # p = y - φ (slope L = 1)
        self.Eq = np.hstack([np.zeros((nch, nx)), np.eye(nch)])  # q = φ (slope m = 0)
        self.groups = [np.flatnonzero(loop.group == g) for g in np.unique(loop.group)]
        self.P = cp.Variable((nx, nx), symmetric=True, name="P")
        W = 0
        cons = []
        self.N = []
        for idx in self.groups:
            al = alpha[idx]
            Epg, Eqg = al[:, None] * self.Ep[idx], al[:, None] * self.Eq[idx]
            if repeated and idx.size > 1:
                N = cp.Variable((idx.size, idx.size), symmetric=True)
                off = 1.0 - np.eye(idx.size)
                cons += [cp.multiply(off, N) <= 0, cp.sum(N, axis=1) >= 0]
                W = W + Eqg.T @ N @ Epg
            else:
                N = cp.Variable(idx.size, nonneg=True)
                W = W + Eqg.T @ cp.diag(N) @ Epg
            self.N.append(N)
        self.tau = None
        th = _theta_vector(loop, self.theta)
        if th.any():
            self.tau = cp.Variable(nch, nonneg=True, name="tau")
            self.Ec = self.Ep.copy()
            self.Ec[:, :nx] -= th[:, None] * C  # y - φ - θ_c C_c ξ
            W = W + self.Eq.T @ cp.diag(self.tau) @ self.Ec
        # z' W z = σ >= 0 along trajectories (in the region when θ > 0): the
        # supply of (LMI) in the convention of lurie_cert.multipliers.
        W = 0.5 * (W + W.T)
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        AB = np.hstack([A, B])
        # -(LMI) in the direct form [A B]'P[A B] - blkdiag(ρ²P, 0) + W <= 0 of
        # multipliers.dissipation_matrix: nx + nch rows instead of the Schur
        # form's 2 nx + nch (lmi_expression), which matters for Clarabel, whose
        # cost grows with the sixth power of a cone's size (docs/design-notes.md §6).
        Z = np.zeros((nx, nch))
        R = cp.bmat([[self.rho2 * self.P, Z], [Z.T, np.zeros((nch, nch))]])
        M = R - AB.T @ self.P @ AB - W
        M = 0.5 * (M + M.T)
        dim = M.shape[0]
        if objective == "slack":
            self.t = cp.Variable(name="t")
            cons += [M >> self.t * np.eye(dim), cp.trace(self.P) == nx]
            obj = cp.Maximize(self.t)
        else:
            L = Tinv @ (np.eye(nx) if L is None else L)
            self.t = cp.Variable(name="t")
            # strictness in the channel-normalised units, so that the numpy check's
            # relative margin (1e-8) is met at the point returned
            self.eps = 1e-6
            cons += [M >> self.eps * np.eye(dim), self.P >> self.eps * np.eye(nx),
                     L.T @ self.P @ L << self.t * np.eye(L.shape[1])]
            for c in range(nch):  # ellipsoid {ξ'Pξ <= 1} inside |θ C_c ξ| <= d_c (checked exactly later)
                if th[c] > 0:
                    row = (th[c] * C[c])[None, :]
                    cons.append(cp.bmat([[self.P, row.T], [row, np.array([[dn[c] ** 2]])]]) >> 0)
            obj = cp.Minimize(self.t)
        self.problem = cp.Problem(obj, cons)
        self.options = _CLARABEL_REGION if objective == "region" else {}

    def solve(self, rho):
        """Solve at ``rho`` through :func:`lurie_cert._sdp.run`; returns the run (``run.ok``: usable)."""
        self.rho2.value = float(rho) ** 2
        options = self.options if self.solver == "clarabel" else _SCS_OPTIONS
        return _sdp.run(self.problem, self.solver, options=options)

    def point(self):
        """The solver's point projected onto the exact multiplier set (numpy)."""
        if self.P.value is None:
            return None
        P = self.Tinv.T @ self.P.value @ self.Tinv  # back to ξ = T ξ'
        P = 0.5 * (P + P.T)
        Ns = []
        for idx, N in zip(self.groups, self.N):
            v = np.asarray(N.value, dtype=float)
            if v.ndim == 2:
                v = 0.5 * (v + v.T)
                off = ~np.eye(v.shape[0], dtype=bool)
                v[off] = np.minimum(v[off], 0.0)
                v[np.diag_indices_from(v)] += np.maximum(-v.sum(axis=1), 0.0)  # row sums >= 0
            else:
                v = np.maximum(v, 0.0)
            Ns.append(v)
        tau = None if self.tau is None else np.maximum(np.asarray(self.tau.value, dtype=float), 0.0) / self.dsc ** 2
        return {"P": P, "N": Ns, "tau": tau, "theta": self.theta}


def _margin_of(lo, hi):
    """Distance from 0 to the nearer threshold of a dead zone."""
    return float(min(hi, -lo))


def supply_matrix(loop: ClosedLoop, point: dict) -> np.ndarray:
    """Numeric supply ``W`` (``z' W z >= 0`` along trajectories in the region) at a projected point."""
    nx, nch = loop.n_state, loop.n_channels
    Ep = np.hstack([loop.C, loop.D - np.eye(nch)])
    Eq = np.hstack([np.zeros((nch, nx)), np.eye(nch)])
    W = np.zeros((nx + nch, nx + nch))
    groups = [np.flatnonzero(loop.group == g) for g in np.unique(loop.group)]
    for idx, N in zip(groups, point["N"]):
        al = loop.alpha[idx]
        Nm = N if N.ndim == 2 else np.diag(N)
        W += (al[:, None] * Eq[idx]).T @ Nm @ (al[:, None] * Ep[idx])
    if point.get("tau") is not None and point["theta"] > 0:
        Ec = Ep.copy()
        Ec[:, :nx] -= _theta_vector(loop, point["theta"])[:, None] * loop.C
        W += Eq.T @ np.diag(point["tau"]) @ Ec
    return 0.5 * (W + W.T)


def verify_loop_point(loop: ClosedLoop, point: dict, rho: float, margin: float) -> tuple[bool, dict]:
    """Independent numpy check of (LMI) at ``rho`` for a projected point.

    Returns ``(ok, margins)``: ``lmi = -λ_max(Q)/scale`` and
    ``lyapunov = λ_min(P)/||P||`` must both be at least ``margin``
    (:func:`lurie_cert.multipliers.dissipation_matrix`).
    """
    from ..multipliers import dissipation_matrix

    P = point["P"]
    if not np.all(np.isfinite(P)):
        return False, {"lmi": -math.inf, "lyapunov": -math.inf, "required": margin}
    W = supply_matrix(loop, point)
    Q, scale = dissipation_matrix(P, loop.A, loop.B, W, rho)
    lam = float(np.linalg.eigvalsh(Q)[-1])
    ev = np.linalg.eigvalsh(P)
    norm_p = float(max(abs(ev[0]), abs(ev[-1])))
    margins = {"lmi": -lam / scale if scale > 0 else -math.inf,
               "lyapunov": float(ev[0]) / norm_p if norm_p > 0 else -math.inf, "required": margin}
    return margins["lmi"] >= margin and margins["lyapunov"] >= margin, margins


def _verify_or_repair(loop, point, rho, margin, steps=30):
    """Verify at ``rho``; else the smallest ``rho' < 1`` at which exactly this point verifies.

    (LMI) only relaxes as ρ grows, so the check is monotone in ρ
    (:func:`lurie_cert._sdp.repair`).  Returns ``(rate, margins)``, with
    ``rate`` None when the point verifies at no rate below 1.
    """
    found = _sdp.repair(lambda r: verify_loop_point(loop, point, r, margin), rho, max_rho=1.0 - 1e-9,
                        steps=steps)
    if found is None:
        return None, verify_loop_point(loop, point, rho, margin)[1]
    return found



def _theta_vector(loop, theta):
    """θ per channel: θ where the margin ``0 < d_c < inf``, else 0 (the global sector)."""
    d = np.array([_margin_of(a, b) for a, b in zip(loop.lo, loop.hi)])
    return np.where(np.isfinite(d) & (d > 0), float(theta), 0.0)


def _region_level(loop, P, theta):
    """Largest β with ``{ξ'Pξ <= β}`` inside every slab ``|θ_c C_c ξ| <= d_c`` (exact, numpy)."""
    th = _theta_vector(loop, theta)
    if not th.any():
        return math.inf
    Pinv = np.linalg.inv(P)
    Pinv = 0.5 * (Pinv + Pinv.T)
    beta = math.inf
    for c in np.flatnonzero(th):
        g = th[c] * loop.C[c]
        s = float(g @ Pinv @ g)
        if s <= 0:
            continue
        d = _margin_of(loop.lo[c], loop.hi[c])
        beta = min(beta, d * d / s)
    return beta
