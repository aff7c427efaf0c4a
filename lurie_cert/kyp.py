"""Fast circle and Zames-Falb certificates of a given system: KYP search, Riccati Lyapunov matrix.

For a fixed rate ``rho`` and fixed multiplier coefficients, (LMI) of
:mod:`lurie_cert.multipliers` is a Riccati inequality in ``P`` alone, and by
the Kalman-Yakubovich-Popov lemma it is feasible exactly when a
frequency-domain inequality (FDI) holds on the circle ``|z| = rho``.  The
FDI is *linear* in the multiplier coefficients and involves only
``p x p`` matrices, not the ``(2N + p)``-square Schur matrix whose
refactorisation made the SDP slow (DESIGN-NOTES section 6 and section 8,
"Certificates for gains that do not commute with D").  So a certificate at
``rho`` is found in two steps:

1. **Multiplier search** (:class:`MultiplierSearch`): find coefficients at
   which the FDI holds on a frequency grid, by a primal log-barrier
   (interior-point) method in the ``O(p)`` coefficients: maximise ``t`` with
   ``F_theta(omega_k) >= t I`` at each grid frequency.  One Newton step costs
   a Cholesky factorisation and two products of ``p x p`` matrices per
   frequency.  A validation sweep on a finer grid (refined by Brent's
   method) adds the frequencies where the FDI still fails, and the search
   runs again.
2. **Lyapunov matrix** (:func:`riccati_lyapunov`): with the coefficients
   fixed, the minimal ``P`` solves a discrete Riccati equation, computed by
   the structure-preserving doubling algorithm (a few ``N x N`` products and
   solves per step, quadratic convergence), with the constant term raised by
   ``eps I`` so that (LMI) holds strictly.

The point ``(P, coefficients)`` is then verified by
:func:`lurie_cert.multipliers.verify_point`, exactly like an SDP's; the
frequency search only decides where to look, never what is certified.

Loop transformation.  With slope ``[m, L]``, ``c = (L + m)/2`` and
``r = (L - m)/2``, write ``u = v + c y`` (no feedthrough, so ``y = C x``):
``x+ = A_c x + B v`` with ``A_c = A + c B C``, and the signals of the
multiplier blocks are ``p = L y - u = r y - v`` and ``q = u - m y = r y + v``.
On the trajectory ``(x, v) = (X z^k, V z^k)``, ``|z| = rho``, of the
transfer function ``H(z) = C (z I - A_c)^-1 B``, (LMI) gives (KYP)::

    sigma(z) = Herm(P_z' diag(d) Q_z)
               - sum_j Herm(z^-j Q_z' diag(g_j) P_z)
               - sum_j Herm(z^-j P_z' diag(g'_j) Q_z)  <  0,
    P_z = r H(z) - I,   Q_z = r H(z) + I,

with ``d = T + h0`` (circle: ``d = T`` and no lags, and then
``-sigma = T - r^2 H' T H``: the scaled small-gain condition
``||r T^1/2 H T^-1/2|| < 1``).  ``F_theta(omega) = -sigma(rho e^{i omega})``
is the margin matrix; real systems need ``omega in [0, pi]`` only.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import scipy.linalg as sla

from .multipliers import augment, multiplier_maps, supply_matrix

__all__ = ["riccati_lyapunov", "FrequencyResponse", "MultiplierSearch", "KYPCertifier", "kyp_applicable"]


def kyp_applicable(system) -> bool:
    """True when the fast path applies: no feedthrough (``y = C x``)."""
    return not system.has_feedthrough


# --------------------------------------------------------------------------
# The Lyapunov matrix for fixed multipliers: one Riccati equation


def riccati_lyapunov(A, B, W, rho, *, eps_rel=1e-6, tol=1e-12, max_iter=40) -> np.ndarray | None:
    """Minimal ``P`` of (LMI) at ``rho`` for a fixed supply ``W``, or None.

    (LMI) reads ``[A B]' P [A B] - blkdiag(rho^2 P, 0) + W < 0``.  Divide by
    ``rho^2`` and write ``W = [[Q, S], [S', -R]]``; with ``R > 0``, the
    substitution ``u = v + R^-1 S' x`` turns it into

        [[A_s' P A_s - P + Q_s, A_s' P B], [B' P A_s, B' P B - R]] < 0,
        A_s = A + B R^-1 S',   Q_s = Q + S R^-1 S',

    whose boundary is the Riccati equation of the bounded-real lemma,
    ``P = A_s' P (I - G P)^-1 A_s + Q_s`` with ``G = B R^-1 B'``.  Its minimal
    (stabilising) solution is computed by the structure-preserving doubling
    algorithm for the discrete-time Riccati equation (Chu, Fan, Lin & Wang,
    Int. J. Control 2004; here with ``G -> -G``): ``H_k`` is the value of the
    ``2^k``-step problem, so ``k`` doublings cover ``2^k`` steps.  ``eps I`` is
    added to ``Q_s`` so that the Schur complement is ``-eps I`` and (LMI) is
    strict.  The iteration breaks down (and None is returned) when no solution
    exists, i.e. when the frequency-domain inequality fails somewhere on
    ``|z| = rho``.

    Parameters
    ----------
    A : (N, N) ndarray
    B : (N, p) ndarray
    W : (N + p, N + p) ndarray
        Numeric supply (:func:`lurie_cert.multipliers.supply_matrix`).
    rho : float
    eps_rel : float, optional
        ``eps = eps_rel ||Q_s||``: a larger ``eps`` gives a larger margin of
        (LMI) and a more positive ``P``, at the price of a slightly larger
        smallest feasible ``rho``.
    tol : float, optional
        Relative change of the iterate at which the doubling stops.
    max_iter : int, optional
        Doubling steps (each doubles the horizon: 40 steps is ``2^40``).

    Returns
    -------
    ndarray or None
        ``P`` (symmetric), not yet verified.
    """
    N = A.shape[0]
    Wt = np.asarray(W, dtype=float) / rho ** 2
    At, Bt = np.asarray(A, dtype=float) / rho, np.asarray(B, dtype=float) / rho
    Q, S, R = Wt[:N, :N], Wt[:N, N:], -Wt[N:, N:]
    try:
        cho = sla.cho_factor(0.5 * (R + R.T))
    except np.linalg.LinAlgError:
        return None
    RiS = sla.cho_solve(cho, S.T)
    Ak = At + Bt @ RiS
    H = Q + S @ RiS
    Gk = Bt @ sla.cho_solve(cho, Bt.T)
    H = 0.5 * (H + H.T)
    Gk = 0.5 * (Gk + Gk.T)
    eps = eps_rel * max(float(np.abs(np.linalg.eigvalsh(H)).max()), 1e-12)  # ||Q_s||_2, Q_s symmetric
    H = H + eps * np.eye(N)
    I = np.eye(N)
    h0 = np.linalg.norm(H, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sla.LinAlgWarning)
        for _ in range(max_iter):
            try:
                lu = sla.lu_factor(I - Gk @ H, check_finite=False)
            except (ValueError, np.linalg.LinAlgError):
                return None
            Y = sla.lu_solve(lu, np.hstack([Ak, Gk]), check_finite=False)
            YA, YG = Y[:, :N], Y[:, N:]
            H_new = H + Ak.T @ H @ YA
            Gk = Gk + Ak @ YG @ Ak.T
            Ak = Ak @ YA
            H_new = 0.5 * (H_new + H_new.T)
            Gk = 0.5 * (Gk + Gk.T)
            if not np.all(np.isfinite(H_new)):
                return None
            hn = np.linalg.norm(H_new, 1)
            change = np.linalg.norm(H_new - H, 1) / hn
            H = H_new
            if hn > 1e14 * h0:
                return None
            if change <= tol and np.linalg.norm(Ak, 1) <= 1e-8:
                return H
    return None


# --------------------------------------------------------------------------
# Frequency response of the loop-transformed system


class FrequencyResponse:
    """``H(z) = C (z I - A_c)^-1 B`` of the loop-transformed system (see the module docstring).

    Uses the eigendecomposition of ``A_c`` when its eigenvector matrix is well
    conditioned (one ``p x n`` product per frequency), and the complex Schur
    form (a triangular solve) otherwise.  ``radius`` is the spectral radius of
    ``A_c``: the linear gain ``phi = c y`` is in the slope class, so no rate
    below it can be certified.
    """

    def __init__(self, system):
        m, L = system.slope
        self.c, self.r = 0.5 * (L + m), 0.5 * (L - m)
        A, B, C = (np.asarray(system.A, float), np.asarray(system.B, float), np.asarray(system.C, float))
        self.A_c = A + self.c * (B @ C)
        self.p = B.shape[1]
        lam, V = np.linalg.eig(self.A_c)
        self.radius = float(np.max(np.abs(lam), initial=0.0))
        cond = np.linalg.cond(V) if V.size else 1.0
        if np.isfinite(cond) and cond < 1e6:
            self.mode = "eig"
            self.lam = lam
            self.left = C @ V
            self.right = np.linalg.solve(V, B)
        else:
            self.mode = "schur"
            S, Z = sla.schur(self.A_c, output="complex")
            self.S = S
            self.left = C @ Z
            self.right = Z.conj().T @ B

    def matrix(self, z):
        """``H(z)`` (``p x p`` complex)."""
        if self.mode == "eig":
            return (self.left / (z - self.lam)) @ self.right
        n = self.S.shape[0]
        Y = sla.solve_triangular(z * np.eye(n) - self.S, self.right, check_finite=False)
        return self.left @ Y


# --------------------------------------------------------------------------
# Multiplier coefficients: the vector theta and the margin matrices


class _Layout:
    """``theta = (d, g_1..g_l, g'_1..g'_l)`` with ``d = T + h0`` (``d = T`` for the circle)."""

    def __init__(self, p, order):
        self.p, self.order = p, order
        self.size = p * (1 + 2 * order)

    def split(self, theta):
        p, l = self.p, self.order
        d = theta[:p]
        g = theta[p:p + p * l].reshape(l, p).T if l else np.zeros((p, 0))
        gp = theta[p + p * l:].reshape(l, p).T if l else np.zeros((p, 0))
        return d, g, gp

    def initial(self):
        theta = np.zeros(self.size)
        theta[:self.p] = 1.0
        return theta

    def coefficients(self, theta, rho):
        """Multiplier coefficients (``T``, ``h0``, lags) of ``theta`` at ``rho``, for :func:`verify_point`."""
        d, g, gp = self.split(np.maximum(theta, 0.0))
        if not self.order:
            return {"T": d.copy()}
        w = rho ** (-2.0 * np.arange(1, self.order + 1))
        need = np.maximum(g @ w + gp.sum(axis=1), g.sum(axis=1) + gp @ w)
        # (ZF) with a little room, so that rounding cannot make a slack negative
        h0 = np.minimum(need * (1.0 + 1e-9) + 1e-15, d)
        return {"T": d - h0, "h0": h0, "causal": g.copy(), "anticausal": gp.copy()}


def _margin_matrix(Pz, Qz, z, theta, layout):
    """``F_theta(z)`` (``p x p`` Hermitian) for ``Pz = r H - I``, ``Qz = r H + I``."""
    d, g, gp = layout.split(theta)
    X = -(Pz.conj().T * d) @ Qz
    for j in range(layout.order):
        zj = z ** (-(j + 1))
        X = X + zj * ((Qz.conj().T * g[:, j]) @ Pz + (Pz.conj().T * gp[:, j]) @ Qz)
    return 0.5 * (X + X.conj().T)


class _Frequency:
    """Data of one grid frequency: ``z``, ``H(z)`` and the phases of the blocks of ``theta``.

    ``F_theta = sum_a theta_a E_a`` with ``E_a = (alpha_a x_a y_a' + conj(alpha_a) y_a x_a')/2``,
    ``x_a`` and ``y_a`` the conjugated rows ``a`` of ``R1`` and ``R2`` of the block: the
    ``d`` block has ``alpha = -1``, ``(R1, R2) = (P, Q)``; causal lag ``j``:
    ``alpha = z^-j``, ``(Q, P)``; anticausal lag ``j``: ``alpha = z^-j``, ``(P, Q)``.
    ``P = r H - I`` and ``Q = r H + I`` (sign ``s_P = -1``, ``s_Q = +1``).
    """

    SIGN = {"P": -1.0, "Q": 1.0}

    def __init__(self, z, H, r, order):
        self.z, self.H, self.r = z, H, r
        # The constraint is weight * F_theta >= t I: the same feasible set, but
        # frequencies near a pole of H (where F is large) no longer dominate the
        # barrier's scaling; F's size is about ||P_z|| ||Q_z|| <= (1 + r ||H||)^2, with
        # ||H||_2 <= sqrt(||H||_1 ||H||_inf).
        norm = math.sqrt(float(np.abs(H).sum(axis=0).max() * np.abs(H).sum(axis=1).max()))  # >= ||H||_2
        self.weight = 1.0 / (1.0 + r * norm) ** 2
        I = np.eye(H.shape[0])
        self.Pz, self.Qz = r * H - I, r * H + I
        self.blocks = [(-1.0 + 0j, "P", "Q")]
        self.blocks += [(z ** (-j), "Q", "P") for j in range(1, order + 1)]
        self.blocks += [(z ** (-j), "P", "Q") for j in range(1, order + 1)]


def _inverse_from_cholesky(L):
    """``(L L')^-1`` (Hermitian) from the lower Cholesky factor, by LAPACK ``potri``."""
    potri = sla.get_lapack_funcs("potri", (L,))
    G, info = potri(L, lower=True)
    if info != 0:
        raise np.linalg.LinAlgError("potri failed")
    G = np.tril(G)
    G = G + np.tril(G, -1).conj().T
    return G


class _InteriorPoint:
    """Maximise ``t`` subject to ``F_theta(omega_k) >= t I`` on a frequency grid and ``theta`` in
    the multiplier set, by a primal log-barrier method in the ``O(p)`` coefficients.

    The barrier ``t / mu + sum_k log det(w_k F_k - t I) + sum log s`` (``s``:
    the linear slacks of the multiplier set, ``w_k``: per-frequency weights
    that leave the feasible set unchanged) is self-concordant; it is
    maximised by Newton steps (backtracking on the barrier) with the
    normalisation ``sum(d) = p`` as an equality, and ``mu`` decreases tenfold
    once the Newton decrement is below 1 (near the central path).  There
    ``t* <= t + mu (nu + sqrt(nu) + 1)`` (``nu``: the barrier parameter),
    which shows that no multiplier works on the grid once it is negative.
    The Hessian of ``log det`` is assembled from ``U G V'`` (``U, V in {P, Q}``,
    ``G = (F - t I)^-1``), i.e. from ``G``, ``H G`` and ``H G H'``: ``O(p^3)``
    per frequency and no eigendecomposition.
    """

    def __init__(self, layout, freqs, rho):
        self.lay, self.freqs, self.rho = layout, freqs, rho
        p, l = layout.p, layout.order
        if not l:
            self.A_in = np.eye(p)
        else:
            w = rho ** (-2.0 * np.arange(1, l + 1))
            I = np.eye(p)
            a = [I] + [-w[j] * I for j in range(l)] + [-I for _ in range(l)]
            b = [I] + [-I for _ in range(l)] + [-w[j] * I for j in range(l)]
            self.A_in = np.vstack([np.hstack([np.zeros((2 * l * p, p)), np.eye(2 * l * p)]),  # g, g' >= 0
                                   np.hstack(a), np.hstack(b)])                               # (ZF)
        self.nu = len(freqs) * p + self.A_in.shape[0]

    def grid_margin(self, theta):
        """``min_k lambda_min(F_theta(omega_k))`` for ``theta`` normalised to ``sum(d) = p``."""
        p = self.lay.p
        theta = np.asarray(theta, float) * (p / max(float(np.sum(theta[:p])), 1e-300))
        return min(f.weight * float(np.linalg.eigvalsh(_margin_matrix(f.Pz, f.Qz, f.z, theta, self.lay))[0])
                   for f in self.freqs)

    def _value(self, theta, t, mu, chols):
        """The barrier ``t / mu + sum_k log det(w_k F_k - t I) + sum log s`` at a factorised point."""
        ld = sum(2.0 * float(np.sum(np.log(np.real(np.diag(L))))) for L in chols)
        return t / mu + ld + float(np.sum(np.log(self.A_in @ theta)))

    def _forms(self, theta):
        """``w_k F_k(theta)`` at every grid frequency (linear in ``theta``)."""
        return [f.weight * _margin_matrix(f.Pz, f.Qz, f.z, theta, self.lay) for f in self.freqs]

    def _chol(self, theta, t, forms=None):
        """Cholesky factors of ``w_k F_k(theta) - t I``, or None outside the domain."""
        if np.any(self.A_in @ theta <= 0):
            return None
        out = []
        for F in (forms if forms is not None else self._forms(theta)):
            F = F.copy()
            F[np.diag_indices_from(F)] -= t
            try:
                out.append(sla.cholesky(F, lower=True, check_finite=False))
            except np.linalg.LinAlgError:
                return None
        return out

    def derivatives(self, theta, t, mu, chols):
        """Gradient and Hessian of the barrier in ``(theta, t)``."""
        p, n = self.lay.p, self.lay.size
        grad = np.zeros(n + 1)
        hess = np.zeros((n + 1, n + 1))
        sg = _Frequency.SIGN
        for f, L in zip(self.freqs, chols):
            G = _inverse_from_cholesky(L)
            r, w = f.r, f.weight  # E_a enters as w E_a
            HG = f.H @ G
            HGH = HG @ f.H.conj().T
            if not self.lay.order:
                # circle: F = T - r^2 H' T H, E_i = e_i e_i' - r^2 H' e_i e_i' H, so
                # tr(G E_i G E_j) = |G_ij|^2 - r^2 (|HG_ij|^2 + |HG_ji|^2) + r^4 |HGH'_ij|^2
                aG, aHG = np.abs(G) ** 2, np.abs(HG) ** 2
                grad[:p] += w * (np.real(np.diag(G)) - r * r * np.real(np.diag(HGH)))
                hess[:p, :p] -= (w * w) * (aG - (r * r) * (aHG + aHG.T) + r ** 4 * np.abs(HGH) ** 2)
                hess[:p, n] += w * (aG.sum(axis=1) - (r * r) * aHG.sum(axis=1))
                grad[n] -= np.real(np.trace(G))
                hess[n, n] -= aG.sum()
                continue
            GH = HG.conj().T

            def M(u, v):  # U G V' for U, V in {P, Q}
                return (r * r) * HGH + (r * sg[v]) * HG + (r * sg[u]) * GH + (sg[u] * sg[v]) * G

            Ms = {(u, v): M(u, v) for u in "PQ" for v in "PQ"}
            UG = {u: r * HG + sg[u] * G for u in "PQ"}
            nb = len(f.blocks)
            for A, (alA, r1A, r2A) in enumerate(f.blocks):
                sA = slice(A * p, (A + 1) * p)
                grad[sA] += w * np.real(alA * np.diag(Ms[(r2A, r1A)]))
                # with t: tr(G^2 E_a) = Re(alpha (R2 G)(R1 G)')_aa
                hess[sA, n] += w * np.real(alA * np.sum(UG[r2A] * UG[r1A].conj(), axis=1))
                for B in range(A, nb):
                    alB, r1B, r2B = f.blocks[B]
                    sB = slice(B * p, (B + 1) * p)
                    # -tr(G E_a G E_b)
                    blk = (-0.5 * w * w) * np.real((alA * alB) * Ms[(r2A, r1B)] * Ms[(r2B, r1A)].T
                                                   + (alA * np.conj(alB)) * Ms[(r2A, r2B)] * Ms[(r1B, r1A)].T)
                    hess[sA, sB] += blk
                    if B != A:
                        hess[sB, sA] += blk.T
            grad[n] -= np.real(np.trace(G))
            hess[n, n] -= np.real(np.sum(G * G.conj()))
        hess[n, :n] = hess[:n, n]
        s = self.A_in @ theta
        grad[:n] += self.A_in.T @ (1.0 / s)
        hess[:n, :n] -= (self.A_in.T * (1.0 / s ** 2)) @ self.A_in
        grad[n] += 1.0 / mu
        return grad, hess

    def run(self, theta, *, target, max_newton=50, margin=None):
        """``(theta, t, status, newton)``; status ``"feasible"``, ``"infeasible"`` or ``"stalled"``.

        ``margin``: ``grid_margin(theta)`` if the caller has it (circle only: the
        Zames-Falb start is moved inside the multiplier set first).
        """
        lay = self.lay
        p, n = lay.p, lay.size
        theta = np.array(theta, dtype=float)
        theta[:p] = np.maximum(theta[:p], 1e-6)
        theta[:p] *= p / theta[:p].sum()
        if lay.order:
            # strictly inside the multiplier set: small positive lags
            w = self.rho ** (-2.0 * np.arange(1, lay.order + 1))
            lag = np.tile(0.05 * theta[:p] / (lay.order * (1.0 + w.max())), 2 * lay.order)
            theta[p:] = np.maximum(theta[p:], lag)
            if np.any(self.A_in @ theta <= 0):
                theta[p:] = lag
        lam = margin if (margin is not None and not lay.order) else self.grid_margin(theta)
        if lam > target:
            return theta, lam, "feasible", 0
        # start 1% of the margin's scale below the smallest eigenvalue, with mu such that
        # the gap mu nu of the central point matches that distance
        t = lam - 0.01 * (1.0 + abs(lam))
        mu = (lam - t) / self.nu
        c = np.zeros(n + 1)
        c[:p] = 1.0
        KKT = np.zeros((n + 2, n + 2))
        KKT[:n + 1, n + 1] = c
        KKT[n + 1, :n + 1] = c
        forms = self._forms(theta)
        chols = self._chol(theta, t, forms)
        best = (theta, lam)
        centred_at = 0
        for newton in range(1, max_newton + 1):
            if chols is None:
                break
            grad, hess = self.derivatives(theta, t, mu, chols)
            # Newton step with the normalisation as an equality; the KKT system is
            # scaled symmetrically by its diagonal (the t entry is ~ 1/gap^2 larger)
            KKT[:n + 1, :n + 1] = -hess
            sc = np.ones(n + 2)
            sc[:n + 1] = 1.0 / np.sqrt(np.maximum(np.diag(KKT)[:n + 1], 1e-300))
            try:
                step = sc[:n + 1] * np.linalg.solve(sc[:, None] * KKT * sc[None, :],
                                                    sc * np.concatenate([grad, [0.0]]))[:n + 1]
            except np.linalg.LinAlgError:
                break
            dec = math.sqrt(max(float(step @ (-hess) @ step), 0.0))
            # backtracking (Armijo) on the barrier from the full Newton step; a step
            # that leaves the domain fails its Cholesky factorisation
            value = self._value(theta, t, mu, chols)
            slope = float(grad @ step)
            d_forms = self._forms(step[:n])  # the forms are linear in theta: no product per trial
            a = 1.0
            while a > 1e-10:
                th_n, t_n = theta + a * step[:n], t + a * step[n]
                forms_n = [F + a * dF for F, dF in zip(forms, d_forms)]
                chols_n = self._chol(th_n, t_n, forms_n)
                if chols_n is not None and self._value(th_n, t_n, mu, chols_n) >= value + 0.01 * a * slope:
                    break
                a *= 0.5
            else:
                break
            theta, t, chols, forms = th_n, t_n, chols_n, forms_n
            if t > best[1]:
                best = (theta, t)
            if t > target:
                return theta, t, "feasible", newton
            # Near the central path (small decrement) t* <= t + mu (nu + sqrt(nu) + 1);
            # a centring that drags on (Newton's damped phase) with that bound already
            # below the target is taken as infeasible too: this only steers the search,
            # it certifies nothing.
            gap_ok = t + mu * (self.nu + math.sqrt(self.nu) + 1.0) < target
            if gap_ok and (dec < 2.0 or newton - centred_at > 10):
                return best[0], best[1], "infeasible", newton
            if dec < 1.0:
                mu *= 0.1
                centred_at = newton
        return best[0], best[1], "stalled", max_newton


class MultiplierSearch:
    """Search the multiplier coefficients at which the FDI holds (see the module docstring).

    Parameters
    ----------
    system : LurieSystem
        Without feedthrough.
    order : int
        Zames-Falb lags (0: circle).
    n_grid : int, optional
        Frequencies of the uniform grid on ``[0, pi]`` of the interior-point search.
    n_sweep : int, optional
        Frequencies of the uniform grid of a validation sweep.
    """

    def __init__(self, system, order, *, n_grid=9, n_sweep=21):
        self.freq = FrequencyResponse(system)
        self.layout = _Layout(system.n_channels, order)
        self.order = order
        self.n_grid, self.n_sweep = n_grid, n_sweep
        self.theta = self.layout.initial()
        self.hint = self.theta
        self.last_status = None
        self.critical = []
        self.n_eval = 0
        self.n_newton = 0
        self.eval_time = 0.0
        self.search_time = 0.0

    def _signals(self, z):
        r = self.freq.r
        H = self.freq.matrix(z)
        I = np.eye(H.shape[0])
        return r * H - I, r * H + I

    def _lambda_min(self, omega, rho, theta):
        z = rho * np.exp(1j * omega)
        Pz, Qz = self._signals(z)
        self.n_eval += 1
        return float(np.linalg.eigvalsh(_margin_matrix(Pz, Qz, z, theta, self.layout))[0])

    def sweep(self, rho, theta):
        """``(g, worst)``: the margin ``min_omega lambda_min(F_theta)`` on a fine grid, refined by
        Brent's method around the lowest local minima, and the frequencies where it is lowest."""
        from scipy.optimize import minimize_scalar

        t0 = time.perf_counter()
        grid = np.unique(np.concatenate([np.linspace(0.0, math.pi, self.n_sweep), self.critical]))
        vals = np.array([self._lambda_min(w, rho, theta) for w in grid])
        idx = [i for i in range(grid.size)
               if (i == 0 or vals[i] <= vals[i - 1]) and (i == grid.size - 1 or vals[i] <= vals[i + 1])]
        idx.sort(key=lambda i: vals[i])
        best = [(float(grid[i]), float(vals[i])) for i in idx[:3]]
        for i in idx[:3]:
            lo_w, hi_w = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
            res = minimize_scalar(lambda w: self._lambda_min(w, rho, theta), bounds=(lo_w, hi_w),
                                  method="bounded", options={"xatol": 1e-3 * (hi_w - lo_w) + 1e-9,
                                                             "maxiter": 8})
            best.append((float(res.x), float(res.fun)))
        best.sort(key=lambda t: t[1])
        self.eval_time += time.perf_counter() - t0
        return best[0][1], [w for w, v in best if v <= 0][:3] or [best[0][0]]

    def search(self, rho, *, target=1e-9, rounds=2):
        """Coefficients ``theta`` with a positive FDI margin at ``rho`` on the grid (warm-started), or None.

        The interior-point search runs on the uniform grid plus the critical
        frequencies found so far; when the result fails a validation sweep,
        the violating frequencies join the grid and the search runs again.
        """
        t0 = time.perf_counter()
        try:
            for _ in range(rounds):
                omegas = np.unique(np.round(np.concatenate(
                    [np.linspace(0.0, math.pi, self.n_grid), self.critical]), 12))
                freqs = []
                for w in omegas:
                    z = rho * np.exp(1j * w)
                    freqs.append(_Frequency(z, self.freq.matrix(z), self.freq.r, self.order))
                ip = _InteriorPoint(self.layout, freqs, rho)
                # start from the best of the last success, the last search's end
                # point and their midpoint (an infeasible search at a much smaller
                # rate can end near the boundary of the multiplier set)
                starts = [self.theta]
                if not np.array_equal(self.hint, self.theta):
                    starts += [self.hint, 0.5 * (self.theta + self.hint)]
                margins = [ip.grid_margin(th) for th in starts]
                i = int(np.argmax(margins))
                # Zames-Falb: aim for a margin well inside the FDI (a barely feasible
                # multiplier tends to leave the minimal Riccati solution indefinite)
                goal = target if not self.order else max(target, 0.02)
                theta, t, status, steps = ip.run(starts[i], target=goal, margin=margins[i])
                if status != "feasible" and t > target:
                    status = "feasible"
                self.n_newton += steps
                # An infeasible run still moved towards the best multiplier at a
                # nearby rate: start the next search there.  The coefficients used
                # for certificates change only on success.
                self.hint = theta
                self.last_status = status
                if status != "feasible":
                    return None
                g, worst = self.sweep(rho, theta)
                if g > target:
                    self.theta = theta
                    return theta
                self.critical = sorted(set(self.critical) | set(worst))[-12:]
            return None
        finally:
            self.search_time += time.perf_counter() - t0


# --------------------------------------------------------------------------
# The certifier at fixed rho (the interface of certify._FixedSystemSDP)


class KYPCertifier:
    """Certificate attempts at given ``rho`` for one system and multiplier class.

    The interface of the SDP at fixed rho in :mod:`lurie_cert.certify`:
    ``attempt(rho, margin)`` returns the dict of ``_verify_or_repair`` (the
    verified ``rho``, ``P``, coefficients, margins) or None.  An attempt first
    solves the Riccati equation with the current coefficients (they carry over
    from the last success, so most steps of a bisection cost one Riccati
    solve); only when that fails does it search new coefficients at ``rho``.

    Parameters
    ----------
    system : LurieSystem
        Without feedthrough.
    multiplier : Multiplier
    stats : lurie_cert._sdp.Stats
        Solver statistics, updated in place.
    verify_or_repair : callable
        ``lurie_cert._sdp.verify_or_repair``.
    start : KYPCertifier, optional
        A certifier of a smaller class (the circle) whose coefficients start
        this one (zero lags).
    """

    def __init__(self, system, multiplier, stats, *, verify_or_repair, start=None):
        self.system = system
        self.multiplier = multiplier
        self.stats = stats
        self.verify_or_repair = verify_or_repair
        self.maps = multiplier_maps(system.C, system.D, system.slope, multiplier.order)
        self.A_hat, self.B_hat = augment(system.A, system.B, self.maps)
        self.search = MultiplierSearch(system, multiplier.order)
        if start is not None:
            p = system.n_channels
            self.search.theta = self.search.theta.copy()
            self.search.theta[:p] = start.search.theta[:p]
            self.search.hint = self.search.theta
            self.search.critical = list(start.search.critical)
        self.start_theta = self.search.theta.copy()
        self.n_riccati = 0
        self.riccati_time = 0.0

    def _lyapunov(self, coeffs, rho, eps_rel):
        t0 = time.perf_counter()
        W = supply_matrix(coeffs, self.maps)
        P = riccati_lyapunov(self.A_hat, self.B_hat, W, rho, eps_rel=eps_rel)
        self.n_riccati += 1
        self.riccati_time += time.perf_counter() - t0
        return P

    def _certify_at(self, coeffs, rho, margin):
        """Riccati solution for these coefficients, verified at ``rho`` (a larger ``eps`` when the
        margin is positive but short of the required one).  Returns ``(result or None, breakdown)``."""
        from .multipliers import verify_point

        eps_rel, last = 1e-5, None
        for _ in range(6):
            P = self._lyapunov(coeffs, rho, eps_rel)
            if P is None:
                break
            last = P
            ok, margins, Pc, cc = verify_point(P, coeffs, self.A_hat, self.B_hat, self.maps, rho, margin)
            if ok:  # the dict of _verify_or_repair, without checking the same point twice
                return {"rho": rho, "P": Pc, "coeffs": cc, "margins": margins}, False
            if not margins["lmi"] > 0:
                break
            if margins["lyapunov"] < margin:
                # Zames-Falb: the minimal solution need not be positive definite
                # (its constant term is indefinite on the filter states); a larger
                # eps I raises it
                eps_rel *= 5.0
            elif margins["lmi"] < margin:
                eps_rel *= min(1e3, 4.0 * margin / margins["lmi"])
            else:
                break
        if last is None:
            return None, True
        return self.verify_or_repair(last, coeffs, self.A_hat, self.B_hat, self.maps, rho, margin), False

    def _record(self, status, t0):
        self.stats.add(status, time.perf_counter() - t0)
        s = self.search
        ex = self.stats.extra
        ex["riccati_solves"] = ex.get("riccati_solves", 0) + self.n_riccati
        ex["riccati_time"] = round(ex.get("riccati_time", 0.0) + self.riccati_time, 4)
        ex["newton_steps"] = ex.get("newton_steps", 0) + s.n_newton
        ex["frequency_evaluations"] = ex.get("frequency_evaluations", 0) + s.n_eval
        ex["search_time"] = round(ex.get("search_time", 0.0) + s.search_time, 4)
        self.n_riccati, self.riccati_time = 0, 0.0
        s.n_newton, s.n_eval, s.search_time = 0, 0, 0.0

    def attempt(self, rho, margin) -> dict | None:
        """Certificate at ``rho`` (possibly repaired to a larger rate), or None."""
        t0 = time.perf_counter()
        if self.search.freq.radius >= rho:
            # A_c = A + c B C (phi = c y, the sector's midpoint) is in the class
            # and decays no faster than its spectral radius.
            self._record("midpoint gain decays slower", t0)
            return None
        lay = self.search.layout
        res, breakdown = self._certify_at(lay.coefficients(self.search.theta, rho), rho, margin)
        # If the coefficients carried over do not certify rho, search new ones, warm-started;
        # if that fails too, once more from the starting coefficients (the warm start
        # can sit in a corner of the multiplier set that suited a different rate).
        warm_is_cold = (np.array_equal(self.search.theta, self.start_theta)
                        and np.array_equal(self.search.hint, self.start_theta))
        for start in ("warm", "cold"):
            if not (breakdown or res is None or res["rho"] > rho):
                break
            if start == "cold":
                # an infeasible grid problem is infeasible from any start (it is convex),
                # and a warm start that was the starting point needs no second run
                if self.search.last_status == "infeasible" or warm_is_cold:
                    break
                self.search.theta = self.search.hint = self.start_theta.copy()
            theta = self.search.search(rho)
            if theta is None:
                continue
            res2, breakdown = self._certify_at(lay.coefficients(theta, rho), rho, margin)
            if res2 is not None and (res is None or res2["rho"] < res["rho"]):
                res = res2
        status = "riccati" if res is not None else "not verified"
        if res is not None:
            self.stats.status = status
        self._record(status, t0)
        return res
