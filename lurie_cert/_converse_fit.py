"""The least-squares fit of the converse (private; see :mod:`lurie_cert.converse`).

The re-solved MPC's first moves at a batch of states, for many trial costs
(:class:`_Solver`, warm-started active sets on the QP core :mod:`lurie_cert._qp`),
their exact derivative with respect to the costs, the Cholesky
parametrisation, the prior on the terminal cost and the sensitivity analysis.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from . import _qp
from ._converse_inverse import _sym_coords, _vec, gauge_basis
from .errors import InputError, SolverFailure
from .mpc import QP

__all__: list[str] = []  # private: used by lurie_cert.converse

#: prior width of the terminal cost: P - DARE(Q, R) is a priori ~ PRIOR_WIDTH * |DARE(Q, R)|
PRIOR_WIDTH = 1.0


# --------------------------------------------------------------------------
# batched exact MPC solve with warm-started active sets, and its derivative
# --------------------------------------------------------------------------

class _Solver:
    """Exact first moves of the MPC at a batch of states, for many costs.

    Active sets are warm-started from the previous call; each state's KKT
    point is verified (dual sign, primal feasibility) and corrected by
    primal-dual active-set steps, with :func:`solve_exact` as the fallback.
    """

    def __init__(self, model, X):
        self.model = model
        self.X = X
        qp = model.qp0
        self.rows = np.asarray(qp.network_rows)
        self.G = np.asarray(qp.G)[self.rows]
        self.Su = np.asarray(qp.S_u)[self.rows]
        self.w = np.asarray(qp.w)[self.rows]
        self.b = X @ self.Su.T + self.w  # (s, c)
        self.active = [() for _ in range(X.shape[0])]

    def solve(self, H, F):
        X, s = self.X, self.X.shape[0]
        nu = H.shape[0]
        U = np.zeros((s, nu))
        groups = {}
        for i, a in enumerate(self.active):
            groups.setdefault(a, []).append(i)
        fixes = []
        for act, idx in groups.items():
            idx = np.array(idx)
            GA = self.G[list(act)]
            if act and np.linalg.matrix_rank(GA) < len(act):
                fixes.extend(idx.tolist())
                continue
            Ug, Lg = _qp.kkt_solve(H, GA, -(X[idx] @ F.T).T, self.b[idx][:, list(act)].T)
            Ug, Lg = Ug.T, Lg.T  # (g, nu), (g, k)
            bg = self.b[idx]
            tol_p = 1e-9 * np.maximum(1.0, np.abs(bg).max(axis=1, initial=0))
            tol_d = 1e-9 * np.maximum(1.0, np.abs(Lg).max(axis=1, initial=0))
            good = np.all(Lg >= -tol_d[:, None], axis=1) & np.all(Ug @ self.G.T - bg <= tol_p[:, None], axis=1)
            U[idx[good]] = Ug[good]
            fixes.extend(idx[~good].tolist())
        for i in fixes:
            U[i], self.active[i] = self._fix(H, F, i)
        return U

    def _fix(self, H, F, i):
        x, b = self.X[i], self.b[i]
        u, lam, res, act = _qp.correct_active_set(H, F @ x, self.G, b, list(self.active[i]),
                                                  max_steps=3 * len(self.rows) + 5)
        if res <= _qp.KKT_TOL:
            return u, tuple(int(a) for a in act)
        from .exact import solve_exact

        qp = QP(H, F, self.G, self.Su, self.w, self.model.m)
        try:
            sol = solve_exact(qp, x[None, :])
        except SolverFailure:
            # badly conditioned trial costs inside the fit: take the interior-point
            # solution as it is (this trial point is only compared, never returned)
            status, u, lam = _qp.interior_point(H, F @ x, self.G, b)
            if u is None or not np.all(np.isfinite(u)):
                raise SolverFailure(f"the QP at training state {i + 1} could not be solved for a trial "
                                    f"cost (interior point: {status})") from None
            cand = np.flatnonzero(lam > 1e-8 * max(1.0, np.abs(lam).max(initial=0)))
            return np.asarray(u), self._independent(cand[np.argsort(-lam[cand])])
        if not sol.feasible[0]:
            raise InputError(f"the MPC is infeasible at training state {i + 1}: {sol.reason[0]}")
        lam = np.asarray(sol.lam)[0]
        cand = np.flatnonzero(lam > 1e-10 * max(1.0, np.abs(lam).max()))
        return np.asarray(sol.u)[0], self._independent(cand[np.argsort(-lam[cand])])

    def _independent(self, rows):
        """Keep rows (in the order given) while they stay linearly independent; sorted."""
        keep = []
        for r in rows:
            trial = keep + [int(r)]
            if np.linalg.matrix_rank(self.G[trial]) == len(trial):
                keep = trial
        return tuple(sorted(keep))

    def derivative(self, H, F, U, dHs, dFs):
        """d u0 / dθ_k at each state (s, m, p), on the current active sets.

        On a fixed active set the KKT system ``[H G_A'; G_A 0] [u; λ] =
        [-F x; b_A(x)]`` is smooth in the costs; differentiating it gives
        ``K [du; dλ] = -[dH u + dF x; 0]`` (G and b do not depend on the costs).
        """
        X, s, m = self.X, self.X.shape[0], self.model.m
        nu, p = H.shape[0], len(dHs)
        dH = np.asarray(dHs)  # (p, nu, nu)
        dF = np.asarray(dFs)  # (p, nu, n)
        out = np.zeros((s, m, p))
        groups = {}
        for i, a in enumerate(self.active):
            groups.setdefault(a, []).append(i)
        for act, idx in groups.items():
            idx = np.array(idx)
            T = np.einsum("kab,gb->akg", dH, U[idx]) + np.einsum("kab,gb->akg", dF, X[idx])
            GA = self.G[list(act)]
            du, _ = _qp.kkt_solve(H, GA, -T.reshape(nu, p * idx.size), np.zeros((len(act), p * idx.size)))
            out[idx] = du[:m].reshape(m, p, idx.size).transpose(2, 0, 1)
        return out


# --------------------------------------------------------------------------
# parametrisations
# --------------------------------------------------------------------------

def _tril_index(k):
    return [(i, j) for i in range(k) for j in range(i + 1)]


class _Cholesky:
    """θ -> (Q, R, P) with Q = LQ LQ', R = LR LR' (LR[0,0] = 1), P = LP LP'."""

    def __init__(self, n, m):
        self.n, self.m = n, m
        self.iq = _tril_index(n)
        self.ir = _tril_index(m)[1:]
        self.ip = _tril_index(n)
        self.size = len(self.iq) + len(self.ir) + len(self.ip)

    def _split(self, th):
        a, b = len(self.iq), len(self.ir)
        LQ = np.zeros((self.n, self.n))
        LR = np.zeros((self.m, self.m))
        LP = np.zeros((self.n, self.n))
        for v, (i, j) in zip(th[:a], self.iq):
            LQ[i, j] = v
        LR[0, 0] = 1.0
        for v, (i, j) in zip(th[a:a + b], self.ir):
            LR[i, j] = v
        for v, (i, j) in zip(th[a + b:], self.ip):
            LP[i, j] = v
        return LQ, LR, LP

    def matrices(self, th):
        LQ, LR, LP = self._split(th)
        return LQ @ LQ.T, LR @ LR.T, LP @ LP.T

    def derivatives(self, th):
        """List of (dQ, dR, dP) for each parameter."""
        LQ, LR, LP = self._split(th)
        out = []
        Zn, Zm = np.zeros((self.n, self.n)), np.zeros((self.m, self.m))
        for (i, j) in self.iq:
            E = np.zeros((self.n, self.n))
            E[i, j] = 1.0
            out.append((E @ LQ.T + LQ @ E.T, Zm, Zn))
        for (i, j) in self.ir:
            E = np.zeros((self.m, self.m))
            E[i, j] = 1.0
            out.append((Zn, E @ LR.T + LR @ E.T, Zn))
        for (i, j) in self.ip:
            E = np.zeros((self.n, self.n))
            E[i, j] = 1.0
            out.append((Zn, Zm, E @ LP.T + LP @ E.T))
        return out

    def from_matrices(self, Q, R, P):
        R = 0.5 * (R + R.T)
        c = R[0, 0]
        Q, R, P = Q / c, R / c, P / c
        LQ, LR, LP = (_chol_psd(M) for M in (Q, R, P))
        return np.r_[[LQ[i, j] for i, j in self.iq], [LR[i, j] for i, j in self.ir],
                     [LP[i, j] for i, j in self.ip]]


def _chol_psd(M):
    M = 0.5 * (M + M.T)
    k = M.shape[0]
    eps = 1e-10 * max(1.0, np.abs(M).max())
    try:
        return np.linalg.cholesky(M + eps * np.eye(k))
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(M)
        S = V * np.sqrt(np.maximum(w, 0))
        # lower-triangular factor with the same product: QR of S'
        r = np.linalg.qr(S.T, mode="r")
        L = r.T
        return L * np.sign(np.where(np.diag(L) == 0, 1, np.diag(L)))[None, :]


def _identifiability(mdl, solver, Q, R, P, U, scale):
    """Singular values of the sensitivity of the first moves to the costs.

    Column k of the Jacobian is the derivative of ``u0 / scale`` with respect
    to a *relative* change of one cost entry (the entry's direction times the
    size of its block), and singular values are divided by the square root
    of the number of rows: ``sv[k]`` is the RMS change of the first moves,
    as a share of the input range, per 100 % change of the costs along the
    k-th singular direction.  Returns (sv, right singular vectors, directions).
    """
    H, F = mdl.HF(Q, R, P)
    dirs = _sym_coords(mdl.n, mdl.m)
    dH, dF = zip(*[mdl.HF(*d) for d in dirs])
    w = []
    for dq, dr, dp in dirs:
        w.append(max(np.abs(Q).max() if dq.any() else 0, np.abs(R).max() if dr.any() else 0,
                     np.abs(P).max() if dp.any() else 0, 1e-12))
    J = solver.derivative(H, F, U, list(dH), list(dF)) / scale[None, :, None]
    J = J.reshape(-1, len(dirs)) * np.array(w)[None, :]
    if not J.size:
        return np.zeros(len(dirs)), np.eye(len(dirs)), dirs
    _, sv, Vt = np.linalg.svd(J, full_matrices=True)
    sv = np.r_[sv, np.zeros(len(dirs) - sv.size)] / np.sqrt(J.shape[0])
    return sv, Vt, dirs


def _uncertainty(mdl, solver, Q, R, P, U, scale, noise, *, prior_width=PRIOR_WIDTH):
    """Posterior standard deviations of the costs, relative, modulo scale and gauge.

    In coordinates relative to each block's size (as in
    :func:`_identifiability`), the information of the data is ``J'J /
    noise²`` and that of the prior on the terminal cost ``J_Δ'J_Δ``, with
    ``Δ = (P - DARE(Q, R)) / (prior_width |DARE|)``.  Scale and the gauge are
    exact symmetries: they are projected out.  The covariance restricted to
    the ``(Q, R)`` entries, less their scale and gauge components, tells how
    well the data (with ``P`` held to within ``prior_width`` of DARE)
    determine the stage costs; that restricted to ``P`` how well the terminal
    cost is determined.

    Returns a dict: ``qr_std`` (the standard deviations of the ``(Q, R)``
    directions, largest first), ``p_std`` (the same for ``P``) and
    ``prior_directions`` (the number of directions where the prior carries
    more information than the data: there the prior, not the data, sets the
    costs).
    """
    n, m = mdl.n, mdl.m
    H, F = mdl.HF(Q, R, P)
    dirs = _sym_coords(n, m)
    a, b = n * (n + 1) // 2, m * (m + 1) // 2
    w = np.array([np.abs(Q).max()] * a + [np.abs(R).max()] * b + [np.abs(P).max()] * a)
    w = np.maximum(w, 1e-12)
    dH, dF = zip(*[mdl.HF(*d) for d in dirs])
    J = solver.derivative(H, F, U, list(dH), list(dF)) / scale[None, :, None]
    J = J.reshape(-1, len(dirs)) * w[None, :] / noise
    prior = dare_prior(mdl.A, mdl.B, Q, R)
    if prior is not None:
        wpri = 1.0 / (prior_width * max(np.linalg.norm(prior[0]), 1e-300))
        Jp = np.array([wpri * (dp - dare_derivative(prior, dq, dr)).ravel() * wk
                       for (dq, dr, dp), wk in zip(dirs, w)]).T
    else:
        Jp = np.zeros((n * n, len(dirs)))

    def coords(Qd, Rd, Pd):
        iq = [(i, j) for i in range(n) for j in range(i + 1)]
        ir = [(i, j) for i in range(m) for j in range(i + 1)]
        v = [Qd[i, j] for i, j in iq] + [Rd[i, j] for i, j in ir] + [Pd[i, j] for i, j in iq]
        return np.array(v) / w

    Z = np.array([coords(Q, R, P)] + [coords(*g) for g in gauge_basis(mdl.A, mdl.B)]).T
    Uz, sz, _ = np.linalg.svd(Z, full_matrices=True)
    k = int(np.sum(sz > 1e-10 * sz.max()))
    V = Uz[:, k:]  # complement of scale and gauge
    # the information (J V)'(J V) + (J_Δ V)'(J_Δ V), from the SVD of the stacked
    # rows: forming J'J would square a condition number of 1e9 and more
    Md, Mp = J @ V, Jp @ V
    _, S, Wt = np.linalg.svd(np.r_[Md, Mp], full_matrices=False)
    S = np.r_[S, np.zeros(V.shape[1] - S.size)]
    Wt = np.r_[Wt, np.zeros((V.shape[1] - Wt.shape[0], V.shape[1]))] if Wt.shape[0] < V.shape[1] else Wt
    # information is in units of 1 / (relative std)²: below 1e-12 (a std of
    # 1e6, i.e. 100 million %) a direction counts as not seen at all
    info = np.maximum(S ** 2, 1e-12)
    cov = (Wt.T / info) @ Wt
    out = {}
    for name, sel in (("qr_std", slice(0, a + b)), ("p_std", slice(a + b, 2 * a + b))):
        uy, sy, _ = np.linalg.svd(Z[sel], full_matrices=False)
        Y = uy[:, sy > 1e-10 * max(sy.max(initial=0.0), 1e-300)]
        T = V[sel] - Y @ (Y.T @ V[sel])  # the block, less its scale and gauge components
        C = T @ cov @ T.T
        std = np.sqrt(np.maximum(np.linalg.eigvalsh(0.5 * (C + C.T)), 0.0))[::-1]
        out[name] = np.where(std >= 1e5, np.inf, std)
    # directions where the prior carries more of the information than the data
    data_share = np.linalg.norm(Md @ Wt.T, axis=0) ** 2 / info
    out["prior_directions"] = int(np.sum(data_share < 0.5))
    return out


def _blocks_of(v, n, m):
    """Share of a direction in the entries of Q, R and P (by squared norm)."""
    a, b = n * (n + 1) // 2, m * (m + 1) // 2
    parts = np.array([np.sum(v[:a] ** 2), np.sum(v[a:a + b] ** 2), np.sum(v[a + b:] ** 2)])
    return parts / max(parts.sum(), 1e-300)


def dare_prior(A, B, Q, R):
    """``DARE(Q, R)`` with what its derivative needs: ``(P, K, A_K)``, or None.

    ``P = A'PA - A'PB(R + B'PB)^-1 B'PA + Q``, ``K = (R + B'PB)^-1 B'PA``,
    ``A_K = A - BK``.  A singular ``Q`` whose unobservable modes are
    unstable has no stabilising solution; ``Q + 1e-9 tr(Q) I / n`` is tried
    then (the prior only needs to be near, not exact).
    """
    n = A.shape[0]
    for eps in (0.0, 1e-9 * max(np.trace(Q), 1e-12) / n):
        try:
            P = scipy.linalg.solve_discrete_are(A, B, Q + eps * np.eye(n), R)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if not np.all(np.isfinite(P)):
            continue
        P = 0.5 * (P + P.T)
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        return P, K, A - B @ K
    return None


def dare_derivative(prior, dQ, dR):
    """Derivative of ``DARE(Q, R)`` along ``(dQ, dR)``.

    Differentiating the DARE at its stabilising solution (the terms in dK
    cancel, K being optimal) gives the Lyapunov equation
    ``dP - A_K' dP A_K = dQ + K' dR K``.
    """
    _, K, AK = prior
    dP = scipy.linalg.solve_discrete_lyapunov(AK.T, dQ + K.T @ dR @ K)
    return 0.5 * (dP + dP.T)


class _Stalled(Exception):
    """The least-squares fit stopped improving."""


def _refine(mdl, Xt, Ut, scale, starts, *, noise, max_nfev, prior_width=PRIOR_WIDTH):
    """Maximum a posteriori fit of (Q, R, P) to the first moves, over all three.

    The residuals are

    * the re-solved MPC's first moves minus the data, over ``noise`` (the
      noise's standard deviation, relative to ``scale``): a Gaussian
      log-likelihood;
    * the prior on the terminal cost, ``(P - DARE(Q, R)) / (prior_width
      |DARE(Q, R_0)|_F)``.  The first move sees ``P`` only through the
      ``N - 1`` contracting Riccati steps between the terminal stage and
      stage 1, so the data leave some directions of ``P`` all but free; with
      the plain least squares ``P`` drifts along them to 1e7..1e14 (issue 10).
      The stationary cost-to-go is the natural default where the data are
      silent, and it is *gauge covariant*: ``DARE(Q + S - A'SA, R - B'SB) =
      DARE(Q, R) + S`` when ``B'SA = 0`` (the added stage term telescopes), so
      the prior, like the data, is flat along the gauge and never competes
      with the normalisation.  A penalty on the condition number of ``P``
      would not be: it moves along the gauge and biases ``P`` towards a
      multiple of the identity, which no MPC designer would call a default.
      Where the data do see ``P`` (the seed's ``P~`` is not DARE(Q~, R~)), a
      prior of width 1 (100 %) gives way: the data term is ``noise^-2`` larger;
    * a penalty on the gauge coordinates (flat for data and prior alike),
      which pins the gauge without touching the fit.

    The scale is fixed by ``L_R[0, 0] = 1``.  Returns ``(theta,
    parametrisation, evaluations, rms, solver)`` with ``rms`` the RMS data
    residual relative to ``scale`` at ``theta``.
    """
    from scipy.optimize import least_squares

    A, B, m = mdl.A, mdl.B, mdl.m
    par = _Cholesky(mdl.n, m)
    solver = _Solver(mdl, Xt)
    gb = gauge_basis(A, B)
    Gm = np.array([_vec(*g) / np.linalg.norm(_vec(*g)) for g in gb]).reshape(len(gb), -1)
    rows = Ut.size
    best, evaluations = None, 0
    for start in starts:
        th0 = par.from_matrices(*start)
        Q0, R0, P0 = par.matrices(th0)
        v0 = _vec(Q0, R0, P0)
        wpen = 1.0 / max(np.linalg.norm(v0), 1e-300)
        prior0 = dare_prior(A, B, Q0, R0)
        wpri = 1.0 / (prior_width * max(np.linalg.norm(prior0[0] if prior0 else P0), 1e-300))
        cache = {}

        def evaluate(th):
            key = th.tobytes()
            if key not in cache:
                Q, R, P = par.matrices(th)
                H, F = mdl.HF(Q, R, P)
                Uf = solver.solve(H, F)
                cache.clear()
                cache[key] = (H, F, Uf, list(solver.active), dare_prior(A, B, Q, R), P)
            return cache[key]

        track = {"cost": np.inf, "theta": th0, "since": 0}

        def fun(th):
            try:
                _, _, Uf, _, prior, P = evaluate(th)
            except SolverFailure:
                raise _Stalled from None  # a trial point the QP core cannot solve: keep the best so far
            r_data = ((Uf[:, :m] - Ut) / (scale * noise)).ravel()
            r_pri = wpri * (P - prior[0]).ravel() if prior is not None else np.zeros(P.size)
            r = np.r_[r_data, wpen * (Gm @ (_vec(*par.matrices(th)) - v0)), r_pri]
            cost = float(r @ r)
            if cost < (1 - 1e-6) * track["cost"]:
                track.update(cost=cost, theta=th.copy(), since=0)
            else:
                track["since"] += 1
            if track["since"] > 40:
                raise _Stalled
            return r

        def jac(th):
            H, F, Uf, act, prior, _ = evaluate(th)
            solver.active = list(act)
            ds = par.derivatives(th)
            dH, dF = zip(*[mdl.HF(*d) for d in ds])
            J = solver.derivative(H, F, Uf, list(dH), list(dF)) / (scale * noise)[None, :, None]
            Jg = np.array([wpen * (Gm @ _vec(*d)) for d in ds]).T.reshape(len(gb), par.size)
            if prior is not None:
                Jp = np.array([wpri * (dp - dare_derivative(prior, dq, dr)).ravel() for dq, dr, dp in ds]).T
            else:
                Jp = np.zeros((mdl.n ** 2, par.size))
            return np.r_[J.reshape(-1, par.size), Jg, Jp]

        try:
            res = least_squares(fun, th0, jac=jac, method="trf", x_scale="jac",
                                ftol=1e-12, xtol=1e-15, gtol=1e-15, max_nfev=max_nfev)
            evaluations += res.nfev
        except _Stalled:
            evaluations += track["since"]
        x_end = track["theta"]
        Q, R, P = par.matrices(x_end)
        Uf = solver.solve(*mdl.HF(Q, R, P))
        rms = float(np.sqrt(np.sum(((Uf[:, :m] - Ut) / scale) ** 2) / max(rows, 1)))
        if best is None or track["cost"] < best[1]:
            best = (x_end, track["cost"], rms)
        # the fit is as good as the noise allows: no other start can do much better
        if rms <= 1.05 * noise:
            break
    # leave the solver's active sets at the best point (callers re-solve there)
    Q, R, P = par.matrices(best[0])
    solver.solve(*mdl.HF(Q, R, P))
    return best[0], par, evaluations, best[2], solver
