"""Closed-form circle certificates and gains for unrolled-network error dynamics.

The error of an unrolled network obeys ``e+ = K e + (I - K) D φ(e)`` with φ
diagonal and slope-restricted in [0, 1] (docs/design-notes.md §1), and its ``D =
I - S M S`` is symmetric.  Write ``D = U Λ U'``.  When the gain commutes
with D in the sense ``K = U diag(κ) U'`` (K = 0, K = kI, any polynomial in
D), take ``P = U diag(π) U'`` and the multiplier ``T = τ I``.  Since
``φ'T(e - φ)`` is invariant under the rotation by U, the circle inequality

    [A B]' P [A B] - blkdiag(ρ² P, 0) + W ⪯ 0,   W = [[0, T/2], [T/2, -T]]

(the convention of :mod:`lurie_cert.multipliers`) splits into one 2x2 block
per eigenvalue λ_i, with ``b = (1 - κ) λ``::

    [[π (κ² - ρ²),  π κ b + τ/2],
     [π κ b + τ/2,  π b² - τ   ]]  ⪯ 0.

With τ = 1 its determinant is ``f(π) = -b²ρ²π² + (ρ² - κ² - κb) π - 1/4``,
whose maximum over π is non-negative exactly when ``ρ² - |b|ρ - κ(κ + b)
>= 0``, that is ``ρ >= max(|κ|, |κ + b|)``.  Those two numbers are the
spectral radii at the vertices φ = 0 and φ = identity of the slope class,
so the certificate equals the vertex lower bound: it is tight.

Minimising ``max(|κ|, |κ + (1 - κ)λ|)`` over κ gives ``κ = -λ/(2 - λ)`` and
the rate ``|λ|/(2 - λ)``, i.e. the gain ``K* = I - 2 (2I - D)^-1`` with
rate ``max_i |λ_i| / (2 - λ_i)``.  In terms of the eigenvalues μ of the
scaled unit Gram matrix (μ = 1 - λ) the rate is ``max |1 - μ|/(1 + μ)``,
smallest when the scaling minimises the condition number c of ``S M S`` and
the spectrum is centred geometrically (μ_min μ_max = 1): then the rate is
``(√c - 1)/(√c + 1)``.

Every certificate produced here is re-verified in numpy by the caller
(:func:`lurie_cert.certify.certify_rate`) exactly like one from an SDP.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "network_structure",
    "spectral_rates",
    "spectral_certificate",
    "optimal_gain",
    "optimal_scalar_gain",
]


def network_structure(system, *, tol=1e-9) -> tuple | None:
    """``(K, D, U, λ, κ)`` if ``system`` is ``e+ = K e + (I-K) D φ`` with K diagonal in D's eigenbasis.

    Recognised structurally: ``C = I``, no feedthrough, slope [0, 1], and
    ``D = (I - A)^-1 B`` symmetric with ``U' A U`` diagonal.  Returns None
    otherwise.
    """
    A, B, C = np.asarray(system.A), np.asarray(system.B), np.asarray(system.C)
    p = B.shape[1]
    if A.shape != (p, p) or C.shape != (p, p) or system.has_feedthrough:
        return None
    if tuple(system.slope) != (0.0, 1.0) or not np.allclose(C, np.eye(p), atol=0, rtol=0):
        return None
    IA = np.eye(p) - A
    if np.linalg.cond(IA) > 1e10:
        return None
    D = np.linalg.solve(IA, B)
    scale = max(1.0, np.abs(D).max())
    if np.abs(D - D.T).max() > tol * scale:
        return None
    D = 0.5 * (D + D.T)
    lam, U = np.linalg.eigh(D)
    Kt = U.T @ A @ U
    off = Kt - np.diag(np.diag(Kt))
    if np.abs(off).max(initial=0.0) > tol * max(1.0, np.abs(A).max()):
        return None
    return A, D, U, lam, np.diag(Kt).copy()


def spectral_rates(kappa, lam) -> np.ndarray:
    """Exact worst-case rate of each 2x2 block: ``max(|κ|, |κ + (1-κ)λ|)``."""
    kappa, lam = np.asarray(kappa, float), np.asarray(lam, float)
    return np.maximum(np.abs(kappa), np.abs(kappa + (1.0 - kappa) * lam))


def spectral_certificate(U, lam, kappa, rho) -> tuple[np.ndarray, np.ndarray]:
    """Lyapunov matrix ``P = U diag(π) U'`` and multiplier ``T = I`` at rate ``rho``.

    ``rho`` must exceed every block's rate.  Each π_i is taken inside the
    interval where its block is negative definite, as close as that allows
    to the median of the blocks' central values, so that P stays well
    conditioned.  Returns ``(P, T)``; the caller verifies them.
    """
    lam, kappa = np.asarray(lam, float), np.asarray(kappa, float)
    b = (1.0 - kappa) * lam
    c = rho ** 2 - kappa ** 2 - kappa * b  # f(π) = -b²ρ²π² + c π - 1/4
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = np.sqrt(np.maximum(c ** 2 - b ** 2 * rho ** 2, 0.0))
        lo = np.where(np.abs(b) > 0, (c - disc) / (2 * b ** 2 * rho ** 2), 1.0 / (4 * c))
        hi = np.where(np.abs(b) > 0, (c + disc) / (2 * b ** 2 * rho ** 2), np.inf)
        # also π b² < 1 (second diagonal entry negative)
        hi = np.minimum(hi, np.where(np.abs(b) > 0, 1.0 / b ** 2, np.inf))
    # stay well inside [lo, hi]: a quarter of the way in, in log scale
    log_lo = np.log(lo)
    log_hi = np.where(np.isfinite(hi), np.log(hi), log_lo + 8.0)
    inner_lo = log_lo + 0.25 * (log_hi - log_lo)
    inner_hi = log_hi - 0.25 * (log_hi - log_lo)
    target = np.median(0.5 * (inner_lo + inner_hi))
    pi = np.exp(np.clip(target, inner_lo, inner_hi))
    P = (U * pi) @ U.T
    return 0.5 * (P + P.T), np.ones(lam.size)


def optimal_gain(D) -> tuple[np.ndarray, float]:
    """Fastest circle-certifiable gain among those diagonal in D's eigenbasis.

    Returns ``(K, rate)`` with ``K = I - 2 (2I - D)^-1``, ``rate = max |λ|/(2 - λ)``.
    """
    D = 0.5 * (np.asarray(D, float) + np.asarray(D, float).T)
    lam, U = np.linalg.eigh(D)
    kappa = -lam / (2.0 - lam)
    K = (U * kappa) @ U.T
    return K, float(spectral_rates(kappa, lam).max())


def optimal_scalar_gain(D) -> tuple[float, float]:
    """Best ``K = k I``: minimise ``max_i max(|k|, |k + (1-k) λ_i|)`` over k.

    The objective is a maximum of functions linear in k on each side of
    their kinks; it is convex (a maximum of absolute values of affine
    functions), so the minimum sits at a pairwise crossing, all of which
    are enumerated.  Returns ``(k, rate)``.
    """
    lam = np.linalg.eigvalsh(0.5 * (np.asarray(D, float) + np.asarray(D, float).T))
    # affine pieces a + c k: |k| (a=0,c=1) and |λ + (1-λ) k| for the extreme λ
    # (the maximum over λ of |λ + (1-λ)k| is attained at λ_min or λ_max, it is
    # affine in λ for fixed k)
    lines = [(0.0, 1.0), (lam[0], 1 - lam[0]), (lam[-1], 1 - lam[-1])]
    cands = [0.0]
    for i in range(3):
        for j in range(i + 1, 3):
            for s in (1.0, -1.0):
                a1, c1 = lines[i]
                a2, c2 = lines[j]
                den = c1 - s * c2
                if abs(den) > 1e-15:
                    cands.append((s * a2 - a1) / den)
    cands = np.array(cands)
    vals = np.array([spectral_rates(np.full(lam.size, k), lam).max() for k in cands])
    i = int(np.argmin(vals))
    return float(cands[i]), float(vals[i])
