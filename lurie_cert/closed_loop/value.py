"""Sublevel sets of the MPC value function as regions of the loop, with a per-move error.

The argument (``docs/closed-loop.md`` gives it in full) follows Limon,
Alamo, Salas & Camacho (IEEE TAC 2006, "On the stability of constrained MPC
without terminal constraint").  ``V_N`` is the optimal cost of the MPC with
the terminal cost ``P`` stored in the problem (the DARE solution, computed
by the loader) and no terminal constraint; ``K`` the LQR gain of ``P``.

1. *Decrease.*  If the optimal terminal state ``z = x_N*(x)`` admits the
   move ``K z`` (and, with state constraints, ``(A + B K) z`` meets them),
   the shifted sequence completed by ``K z`` is feasible at ``x+ = A x + B
   u0*``, so ``V_N(x+) <= V_N(x) - ℓ(x, u0*) + z' Δ z`` with ``Δ = Q + K'RK
   + (A+BK)' P (A+BK) - P`` (zero by the DARE; its rounding is bounded by
   ``η z'Pz <= η V_N(x)``).
2. *Terminal set.*  ``Ω = {z : z'Pz <= α}`` with every unconstrained
   ``j``-horizon optimum (``j = 1..N``) feasible on ``Ω`` and its terminal
   state back in ``Ω``; checked row by row in closed form.  Then an optimal
   trajectory that meets ``Ω`` at some stage ends in ``Ω`` (its tail is the
   feasible unconstrained optimum of the shorter problem).
3. *Region.*  If ``x_N* ∉ Ω`` no stage of the optimal trajectory is in ``Ω``:
   each window of ``w`` stages costs at least ``x'Π_w x > α λ_min(Π_w, P)``
   (``Π_w`` the unconstrained ``w``-stage value, a verified Bellman chain)
   and the terminal cost exceeds ``α``.  So ``V_N(x) <= c = ⌊N/w⌋ α
   λ_min(Π_w, P) + α`` implies ``x_N* ∈ Ω``: on ``{V_N <= c}`` the decrease
   holds, with no sampling.
4. *Per-move error* ``|u - u*|_∞ <= ε`` (input bounds only): ``V_N(y + B e)
   <= V_N(y) + 2 (B e)' g(y) + (B e)' Y (B e)``, ``g`` bounded on the set, so
   each step adds at most ``γ``; ``w`` steps contract ``V_N`` by ``ρ_w`` up to
   ``γ_w``.  The certified region is the smaller level ``c'`` from which the
   loop never leaves ``{V_N <= c}``; the ultimate bound is ``γ_w / (1 - ρ_w)``.

Everything is computed here in numpy, with margins for rounding; the same
function re-checks a stored claim (:func:`check_value_region`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..mpc import MPCProblem, condense

__all__ = ["ValueRegion", "value_region", "value_upper_bound", "check_value_region"]

#: Relative margin for the eigenvalue checks and levels (rounding of the numpy arithmetic).
MARGIN = 1e-9
_EIG_ROUND = 1e-11


@dataclass(frozen=True)
class ValueRegion:
    """A certified sublevel set ``{x : V_N(x) <= level}`` of the MPC value function.

    Attributes
    ----------
    level : float
        ``c'``: from every state with ``V_N(x) <= level`` the loop (every move
        within ``eps`` of the MPC move) stays in ``{V_N <= decrease_level}``.
    decrease_level : float
        ``c``: on ``{V_N <= c}`` the optimal terminal state is in the terminal set.
    terminal_level : float
        ``α`` of the terminal set ``{z'Pz <= α}``.
    window, windows : int
        ``w`` and ``⌊N/w⌋`` of the region bound.
    eps : float
        The per-move error the claim allows (``|u - u*|_∞``).
    eta : float
        Bound on the DARE residual relative to ``P`` (rounding).
    rate : float
        Per-sample rate of ``sqrt(V_N)``: ``V_N(x_k) <= C rate^(2k) V_N(x_0) + b``.
    bound_constant : float
        ``C``.
    ultimate_bound : float
        ``b``, the level of ``V_N`` the error ``eps`` leaves (0 when ``eps = 0``).
    gamma : float
        The per-step increase of ``V_N`` the error can cause.
    unconstrained_level : float
        ``β``: on ``{x'Px <= β}`` no constraint is active.
    """

    level: float
    decrease_level: float
    terminal_level: float
    window: int
    windows: int
    eps: float
    eta: float
    rate: float
    bound_constant: float
    ultimate_bound: float
    gamma: float
    unconstrained_level: float

    def to_json(self) -> dict:
        return {"method": "value-function", "level": self.level, "decrease_level": self.decrease_level,
                "terminal_level": self.terminal_level, "window": self.window, "windows": self.windows,
                "eps": self.eps, "eta": self.eta, "rate": self.rate, "bound_constant": self.bound_constant,
                "ultimate_bound": self.ultimate_bound, "gamma": self.gamma,
                "unconstrained_level": self.unconstrained_level}


class NoValueRegion(InputError):
    """The value-function argument does not apply (the reason says why)."""


def _sym(M):
    return 0.5 * (M + M.T)


def _rel_eigs(M, L):
    """Eigenvalues of ``L^-1 M L^-T`` (``M`` relative to ``P = L L'``), ascending."""
    Li = np.linalg.inv(L)
    return np.linalg.eigvalsh(_sym(Li @ M @ Li.T))


def _horizon(problem, j):
    return MPCProblem.from_arrays(problem.A, problem.B, problem.Q, problem.R, N=j, P=problem.P,
                                  u_min=problem.u_min, u_max=problem.u_max, x_min=problem.x_min,
                                  x_max=problem.x_max)


def _stage_weights(problem):
    """``Y`` with ``J(x, u) = u'Hu + 2 x'F'u + x'Yx`` (the cost of the condensed QP, x-part)."""
    Phi, _ = problem.prediction_matrices()
    n, N = problem.n, problem.N
    Qbar = np.kron(np.eye(N), problem.Q)
    Qbar[-n:, -n:] = problem.P
    return _sym(Phi.T @ Qbar @ Phi + problem.Q)


def _terminal_level(problem, L):
    """Largest ``α`` (with margin) such that on ``{z'Pz <= α}`` every unconstrained ``j``-horizon
    optimum, ``j = 1..N``, is feasible and ends back in the set; and ``β``, the level of
    ``{x'Px <= β}`` on which the ``N``-horizon unconstrained optimum is feasible."""
    P = np.asarray(problem.P, float)
    Pinv = _sym(np.linalg.inv(P))
    alpha, beta = math.inf, math.inf
    for j in range(1, problem.N + 1):
        qp = condense(_horizon(problem, j))
        law = -np.linalg.solve(qp.H, qp.F)  # u_unc = law @ z
        if qp.G.shape[0]:
            rows = qp.G @ law - qp.S_u  # rows @ z <= w
            if np.any(qp.w <= 0):
                raise NoValueRegion("the origin is on the boundary of a constraint (a bound is 0): no "
                                    "neighbourhood of it is free of constraints")
            s = np.einsum("ij,jk,ik->i", rows, Pinv, rows)
            with np.errstate(divide="ignore"):
                lev = float(np.min(np.where(s > 0, qp.w ** 2 / s, np.inf)))
        else:
            lev = math.inf
        if j == problem.N:
            beta = lev
        # terminal state of the unconstrained optimum: M z; M'PM <= P keeps the set invariant
        Phi, Gam = _horizon(problem, j).prediction_matrices()
        n = problem.n
        M = Phi[-n:] + Gam[-n:] @ law
        top = float(_rel_eigs(M.T @ P @ M, L)[-1])
        if top > 1.0 - _EIG_ROUND:
            raise NoValueRegion(f"the unconstrained {j}-stage optimum does not keep the ellipsoids of P "
                                f"invariant (relative eigenvalue {top:.12g} >= 1)")
        alpha = min(alpha, lev)
    return alpha * (1 - MARGIN), beta * (1 - MARGIN)


def _bellman_chain(problem, w_max, L):
    """``Π_0 = 0, .., Π_w``: lower bounds of the unconstrained ``w``-stage cost (no terminal cost),
    each verified in numpy by the Bellman inequality ``x'Π_{i+1}x <= ℓ(x,u) + (Ax+Bu)'Π_i(Ax+Bu)``.

    The Riccati step is scaled by ``1 - 1e-9``; its Schur complement is then checked positive
    semidefinite relative to ``P = L L'`` up to 1e-12, and that allowance, summed over the steps,
    is subtracted (as a multiple of ``P``) from the matrices returned, so that each is a lower
    bound as it stands.  The chain stops where a check fails.
    """
    A, B, Q, R = (np.asarray(getattr(problem, k), float) for k in "ABQR")
    P = np.asarray(problem.P, float)
    n = A.shape[0]
    Pi = np.zeros((n, n))
    out, err = [Pi], 0.0
    for _ in range(w_max):
        S = _sym(R + B.T @ Pi @ B)
        G = A.T @ Pi @ B
        ric = _sym(Q + A.T @ Pi @ A - G @ np.linalg.solve(S, G.T))
        nxt = (1 - 1e-9) * ric
        schur = _sym(Q + A.T @ Pi @ A - nxt - G @ np.linalg.solve(S, G.T))
        if float(np.linalg.eigvalsh(S)[0]) <= 0 or float(_rel_eigs(schur, L)[0]) < -1e-12:
            break
        err += 1e-12
        Pi = nxt
        out.append(Pi)
    return [M - (k and 1e-12 * k) * P for k, M in enumerate(out)]


def _perturbation(problem, level, eps, eta):
    """Per-step increase ``γ`` of ``V_N`` from a move error ``|e|_∞ <= eps`` on ``{V_N <= level}``,
    plus the stage-cost difference between the applied and the optimal move."""
    if eps == 0:
        return 0.0
    qp = condense(problem)
    B, R = np.asarray(problem.B, float), np.asarray(problem.R, float)
    Y = _stage_weights(problem)
    ub = np.maximum(np.abs(problem.u_min), np.abs(problem.u_max))
    # g(y) = F'u* + Y y = F'(u* - u_unc) + P_N y with u_unc = -H^-1 F y and P_N = Y - F'H^-1 F, and
    # J(y, u*) = |u* - u_unc|_H^2 + y'P_N y = V_N(y) <= (1 + eta) level bounds both parts
    Lh = np.linalg.cholesky(qp.H)
    FtHi = np.linalg.solve(Lh, qp.F).T  # F' L_H^-T: |F'(u* - u_unc)| <= |F'L_H^-T| |u* - u_unc|_H
    PN = _sym(Y - qp.F.T @ np.linalg.solve(qp.H, qp.F))
    try:
        Ln = np.linalg.cholesky(PN)
    except np.linalg.LinAlgError:
        raise NoValueRegion("the unconstrained value Y - F'H^-1 F is not positive definite") from None
    root = math.sqrt((1 + eta) * level)
    g = (np.linalg.norm(FtHi, 2) + np.linalg.norm(PN @ np.linalg.inv(Ln).T, 2)) * root * (1 + 1e-9)
    be = eps * float(np.sum(np.linalg.norm(B, axis=0)))  # ||B e||_2 <= eps sum_k ||B_k||
    gamma_v = 2 * be * g + be * be * np.linalg.norm(Y, 2)
    absR = np.abs(R)
    gamma_r = 2 * eps * float(ub @ absR @ np.ones(R.shape[0])) + eps * eps * float(absR.sum())
    return float((gamma_v + gamma_r) * (1 + 1e-9))


def value_region(problem: MPCProblem, *, eps: float = 0.0) -> ValueRegion:
    """The certified value-function region of the MPC loop with per-move error ``eps``.

    Parameters
    ----------
    problem : MPCProblem
        Its terminal cost ``P`` must make the LQR argument hold (the DARE
        solution, as the loaders compute it); checked in numpy.
    eps : float
        Bound on ``|u_k - u*(x_k)|_∞`` of every applied move (0: the exact
        MPC loop).  With state constraints only ``eps = 0`` is certified.

    Returns
    -------
    ValueRegion

    Raises
    ------
    NoValueRegion
        With the reason when the argument does not apply.
    """
    if not isinstance(problem, MPCProblem):
        raise InputError("the value-function region needs an MPC problem (the plant and the costs)")
    eps = float(eps)
    if not (eps >= 0 and math.isfinite(eps)):
        raise InputError(f"eps: expected a non-negative finite number, found {eps}")
    state_constrained = bool(np.any(np.isfinite(problem.x_min)) or np.any(np.isfinite(problem.x_max)))
    if state_constrained and eps > 0:
        raise NoValueRegion(
            "state constraints with a per-move error: a move off the MPC move by up to eps can push the "
            "predicted states over their bounds, so the shifted sequence need not be feasible and neither "
            "recursive feasibility nor the decrease of V_N is proven (certified for the exact loop only, "
            "eps = 0)")
    A, B, Q, R, P = (np.asarray(getattr(problem, k), float) for k in "ABQRP")
    try:
        L = np.linalg.cholesky(_sym(P))
    except np.linalg.LinAlgError:
        raise NoValueRegion("the terminal cost P is not positive definite") from None
    # K: the one-stage unconstrained law of the condensed QP, the same matrix whose feasibility on
    # the terminal set _terminal_level checks (the decrease holds for any K, with its own residual)
    q1 = condense(_horizon(problem, 1))
    K = -np.linalg.solve(q1.H, q1.F)
    Acl = A + B @ K
    delta = Q + K.T @ R @ K + Acl.T @ P @ Acl - P
    eta = max(0.0, float(_rel_eigs(delta, L)[-1])) + _EIG_ROUND
    if eta >= 0.5:
        raise NoValueRegion(f"the terminal cost P is far from the DARE solution of (A, B, Q, R) (the LQR "
                            f"completion of the shifted sequence costs up to {eta:.3g} x'Px more than P "
                            f"promises): V_N need not decrease along the loop")
    alpha, beta = _terminal_level(problem, L)
    N = problem.N
    chain = _bellman_chain(problem, N, L)
    best = (alpha, 0, 0)
    for w in range(1, len(chain)):
        lam = max(0.0, float(_rel_eigs(chain[w], L)[0]) - _EIG_ROUND)
        c = (N // w) * alpha * lam + alpha
        if c > best[0]:
            best = (c, w, N // w)
    c, w_reg, q = best
    c *= 1 - MARGIN
    # rate: over w steps the closed-loop stage costs are at least x'Π_w x, and V_N <= κ_w x'Π_w x
    # on {V_N <= c} (V_N = x'W x on {x'Px <= β}, and x'Π_w x > λ β outside it)
    qp = condense(problem)
    law = -np.linalg.solve(qp.H, qp.F)
    Y = _stage_weights(problem)
    W = _sym(law.T @ qp.H @ law + 2 * qp.F.T @ law + Y)  # J(x, law x): an upper bound of V_N where feasible
    rate_v, rate_w, wbest = 1.0, 1.0, 1
    for w in range(1, len(chain)):
        Pi = chain[w]
        lp = float(_rel_eigs(Pi, L)[0]) - _EIG_ROUND
        try:
            Lpi = np.linalg.cholesky(Pi)
        except np.linalg.LinAlgError:
            continue
        if lp <= 0:
            continue
        kappa = max(float(_rel_eigs(W, Lpi)[-1]) * (1 + 1e-9), c / (lp * beta) if beta > 0 else math.inf)
        rho_w = (1 + eta) ** w - 1.0 / kappa
        if 0 < rho_w < 1 and rho_w ** (1.0 / w) < rate_v:
            rate_v, rate_w, wbest = rho_w ** (1.0 / w), rho_w, w
    if rate_v >= 1.0:
        raise NoValueRegion("no decrease rate of V_N could be bounded (the stage cost does not observe the "
                            "state within the horizon)")
    # the per-move error: stay in {V_N <= c} for w steps, come back below c' after w steps
    gamma = _perturbation(problem, c, eps, eta)
    grow = (1 + eta) ** wbest
    level = c / grow - wbest * gamma
    gamma_w = wbest * gamma * grow
    if eps > 0 and not (level > 0 and (1 - rate_w) * level >= gamma_w):
        raise NoValueRegion(f"the per-move error eps = {eps:g} is too large for the value-function region: "
                            f"it can raise V_N by {gamma:.3g} per sample against the level {c:.6g}")
    ult = (grow / (1 + eta)) * (gamma_w / (1 - rate_w) + (wbest - 1) * gamma) if eps > 0 else 0.0
    const = ((1 + eta) / rate_v) ** (wbest - 1)
    return ValueRegion(level=float(level), decrease_level=float(c), terminal_level=float(alpha),
                       window=int(w_reg), windows=int(q), eps=eps, eta=float(eta), rate=math.sqrt(rate_v),
                       bound_constant=float(const), ultimate_bound=float(ult), gamma=float(gamma),
                       unconstrained_level=float(beta))


def value_upper_bound(problem: MPCProblem, X: np.ndarray) -> np.ndarray:
    """An upper bound of ``V_N`` at each state: the cost of an exactly feasible input sequence.

    The exact QP solution (:func:`lurie_cert.exact.solve_exact`) is clipped to
    the input bounds; with state constraints a sequence that violates a row
    by any amount gives ``inf`` (no claim).  Any feasible sequence costs at
    least ``V_N``, so the bound does not rely on the solver's optimality.
    """
    from ..exact import solve_exact

    qp = condense(problem)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    sol = solve_exact(qp, X)
    U = np.asarray(sol.u, dtype=float).copy()
    lo = np.tile(problem.u_min, problem.N)
    hi = np.tile(problem.u_max, problem.N)
    U = np.clip(U, lo, hi)
    Y = _stage_weights(problem)
    with np.errstate(invalid="ignore"):
        J = (np.einsum("bi,ij,bj->b", U, qp.H, U) + 2 * np.einsum("bi,ij,bj->b", U, qp.F, X)
             + np.einsum("bi,ij,bj->b", X, Y, X))
        if qp.G.shape[0]:
            slack = X @ qp.S_u.T + qp.w - U @ qp.G.T
            J = np.where(np.all(slack >= 0, axis=1), J, np.inf)
    J = np.where(np.isfinite(J) & np.asarray(sol.feasible), J, np.inf)
    # rounding of the sums: a relative allowance, on the safe side
    scale = np.abs(np.einsum("bi,ij,bj->b", X, np.abs(Y), np.abs(X))) + 1.0
    return J * (1 + 1e-12) + 1e-12 * scale


def check_value_region(problem: MPCProblem, claim: dict) -> tuple[bool, str, ValueRegion | None]:
    """Re-derive the region for ``claim["eps"]`` and compare: the claimed level may not exceed the
    re-derived one, nor the claimed rate, constant or ultimate bound be below theirs."""
    try:
        eps = float(claim["eps"])
        ref = value_region(problem, eps=eps)
    except NoValueRegion as exc:
        return False, f"the value-function argument does not apply: {exc}", None
    except (KeyError, TypeError, ValueError) as exc:
        return False, f"malformed value-function region ({exc})", None
    tol = 1e-9
    checks = (("level", claim.get("level"), ref.level, "above"), ("rate", claim.get("rate"), ref.rate, "below"),
              ("bound_constant", claim.get("bound_constant"), ref.bound_constant, "below"),
              ("ultimate_bound", claim.get("ultimate_bound"), ref.ultimate_bound, "below"))
    for key, got, want, bad in checks:
        if isinstance(got, bool) or not isinstance(got, (int, float)) or not math.isfinite(got):
            return False, f"{key}: missing or not a finite number", ref
        if bad == "above" and got > want * (1 + tol):
            return False, f"{key} {got!r} exceeds the re-derived {want!r}", ref
        if bad == "below" and got < want * (1 - tol) - 1e-300:
            return False, f"{key} {got!r} is below the re-derived {want!r}", ref
    return True, (f"V_N sublevel set {ref.level:.6g} (terminal level {ref.terminal_level:.6g}, window "
                  f"{ref.window} x {ref.windows}), rate {ref.rate:.6g}, ultimate bound {ref.ultimate_bound:.3g} "
                  f"for eps {eps:g}: re-derived in numpy"), ref
