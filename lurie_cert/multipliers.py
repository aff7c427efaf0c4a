"""Multipliers as quadratic-constraint blocks, and the one Lyapunov inequality.

Every certificate in lurie-cert is the same dissipation inequality

.. math::

    \\begin{bmatrix}\\hat A & \\hat B\\end{bmatrix}^\\top P
    \\begin{bmatrix}\\hat A & \\hat B\\end{bmatrix}
    - \\begin{bmatrix}\\rho^2 P & 0\\\\ 0 & 0\\end{bmatrix} + W \\preceq 0,
    \\qquad P \\succ 0,                                               \\tag{LMI}

on ``z = (xi, u)``, where ``xi = (x, psi)`` is the plant state augmented
with the multiplier's filter state ``psi`` and ``z' W z = sigma_k`` is a
quadratic constraint ("supply") with ``sum_k rho^{-2k} sigma_k >= 0`` along
every trajectory.  Summing ``V(xi_{k+1}) - rho^2 V(xi_k) <= -sigma_k`` with
weights ``rho^{-2(k+1)}`` gives ``V(xi_N) <= rho^{2N} V(xi_0)`` (Lessard,
Recht & Packard 2016, Theorem 4).  The multiplier only changes ``W`` and
the filter; circle and Zames-Falb are blocks added to ``W``.  Certification
and synthesis both build (LMI) through :func:`lmi_expression` (Schur form,
linear in ``P`` and ``P [A B]``, no ``X' P X`` product for CVXPY to expand;
docs/design-notes.md §6) and verify it through :func:`dissipation_matrix`.

Notation per channel ``i`` (slope in ``[m, L]``, ``phi(0) = 0`` after the
shift to the fixed point):

    p = L y - u,    q = u - m y.

Both are nondecreasing functions of ``y``, so ``(p, q)`` lies on a maximal
monotone curve through the origin: ``q in dPhi(p)`` for a convex
``Phi >= 0`` with ``Phi(0) = 0``, and ``Phi*(q) >= 0``, ``Phi(p) + Phi*(q)
= p q`` on the curve, ``Phi(a) + Phi*(b) >= a b`` everywhere (Fenchel-Young).

Circle / sector block (pointwise, diagonal ``T >= 0``)::

    sigma = sum_i T_i p_i q_i  >= 0  at every step.                   (S)

It holds for differences of two trajectories too (the slope condition is
incremental), so the circle certificate is incremental: a contraction in the
``P``-norm (docs/design-notes.md §5).

Zames-Falb FIR block of order ``l`` (one multiplier per channel, non-odd,
slope-restricted; discrete Zames-Falb, Willems & Brockett 1968; rho-weighted
as in Boczar, Lessard & Recht 2015 and Lessard et al. 2016, Lemma 10 for one
lag with weight ``rho_bar^2 <= rho^2``)::

    sigma_k = sum_i [ h0_i p_i,k q_i,k
                      - sum_j g_ij  q_i,k p_i,k-j        (causal lags)
                      - sum_j g'_ij p_i,k q_i,k-j ]      (anti-causal lags)

with ``p, q`` of negative time equal to zero (filter starts at zero).
Fenchel-Young on each cross term, ``q_k p_{k-j} <= Phi(p_{k-j}) +
Phi*(q_k)`` and ``p_k q_{k-j} <= Phi(p_k) + Phi*(q_{k-j})``, and the shift
``sum_{k<=N} rho^{-2k} Phi(p_{k-j}) <= rho^{-2j} sum_{k<=N} rho^{-2k}
Phi(p_k)`` (``Phi >= 0``) give, for every horizon ``N``,

    sum_k rho^{-2k} sigma_k >= sum_k rho^{-2k} [ a Phi(p_k) + b Phi*(q_k) ],
    a = h0 - sum_j g_j rho^{-2j} - sum_j g'_j,
    b = h0 - sum_j g_j - sum_j g'_j rho^{-2j},

so the hard rho-weighted IQC holds when ``g, g' >= 0`` and ``a, b >= 0``
(ZF). With one causal lag and ``g_1 = rho_bar^2 h0`` this is the weighted
off-by-one IQC of Lessard et al. 2016; with ``rho = 1`` it is the classical
``sum |h_j| <= h0``.  Setting the lags of order ``l`` to zero gives order
``l - 1``, and all lags zero gives (S): the classes are nested.

Zames-Falb certificates are not incremental (Kulkarni & Safonov 2002): they
bound the distance to the fixed point with the filter started at zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ._util import check_choice
from .errors import InputError

if TYPE_CHECKING:  # annotations only: scipy.sparse is imported where it is used
    import scipy.sparse as sp

__all__ = [
    "Multiplier",
    "MultiplierMaps",
    "MultiplierVariables",
    "multiplier_maps",
    "augment",
    "supply_matrix",
    "clean_coefficients",
    "zf_slack",
    "lmi_expression",
    "dissipation_matrix",
    "verify_point",
]

_KINDS = ("circle", "zames-falb")
#: Most Zames-Falb FIR lags accepted (the filter state grows by 2 lags x channels).
MAX_FIR_ORDER = 8


@dataclass(frozen=True)
class Multiplier:
    """Which multiplier a certificate uses.

    Parameters
    ----------
    kind : {"circle", "zames-falb"}
        The sector (circle criterion) or the rho-weighted Zames-Falb FIR
        multiplier.
    order : int
        Number of lags of the Zames-Falb FIR (0 for the circle criterion).
    """

    kind: str
    order: int

    @classmethod
    def from_options(cls, multiplier: str, fir_order: int = 1) -> "Multiplier":
        """Validate the public ``multiplier=`` and ``fir_order=`` options.

        One path for both kinds: ``fir_order`` is checked the same way (an
        integer number of lags in ``1..MAX_FIR_ORDER``) whatever the
        multiplier, and only Zames-Falb uses it; the circle criterion has no
        lags (order 0), so callers pass their ``fir_order`` through unchanged.
        """
        check_choice(multiplier, _KINDS, "multiplier")
        if isinstance(fir_order, bool) or not isinstance(fir_order, (int, np.integer)):
            raise InputError(f"fir_order: expected an integer, found {fir_order!r}")
        fir_order = int(fir_order)
        if not 1 <= fir_order <= MAX_FIR_ORDER:
            raise InputError(f"fir_order: expected 1..{MAX_FIR_ORDER} lags, found {fir_order}")
        return cls(multiplier, fir_order if multiplier == "zames-falb" else 0)

    def options(self) -> dict:
        """The ``multiplier=`` and ``fir_order=`` options that give back this multiplier."""
        return {"multiplier": self.kind, "fir_order": max(self.order, 1)}


@dataclass(frozen=True)
class MultiplierMaps:
    """Linear maps from ``z = (x, psi, u)`` to the signals of the blocks.

    Attributes
    ----------
    n_x, n_ch, order : int
        Plant states, channels, lags.
    Ep, Eq : sparse (n_ch, nz)
        ``p = Ep z`` and ``q = Eq z`` at the current step.
    Sp, Sq : list of sparse (n_ch, nz)
        ``p_{k-j} = Sp[j-1] z`` and ``q_{k-j} = Sq[j-1] z``.
    F : ndarray (n_psi, n_x + n_psi)
        Filter update ``psi+ = F xi + G u``.
    G : ndarray (n_psi, n_ch)
    """

    n_x: int
    n_ch: int
    order: int
    Ep: sp.csr_matrix
    Eq: sp.csr_matrix
    Sp: tuple
    Sq: tuple
    F: np.ndarray
    G: np.ndarray

    @property
    def n_psi(self) -> int:
        """Filter states: lagged ``p`` and ``q`` of every channel."""
        return 2 * self.order * self.n_ch

    @property
    def n_aug(self) -> int:
        """Augmented state ``xi = (x, psi)``."""
        return self.n_x + self.n_psi

    @property
    def nz(self) -> int:
        return self.n_aug + self.n_ch


def multiplier_maps(C, D, slope, order) -> MultiplierMaps:
    """Build :class:`MultiplierMaps` for a system's output side.

    Parameters
    ----------
    C : (p, n) ndarray
    D : (p, p) ndarray
    slope : (m, L)
    order : int
        Zames-Falb lags (0 for circle).

    Returns
    -------
    MultiplierMaps
    """
    m, L = slope
    n_ch, n_x = C.shape
    n_psi = 2 * order * n_ch
    n_aug = n_x + n_psi
    nz = n_aug + n_ch
    I = np.eye(n_ch)
    # p = L y - u, q = u - m y with y = C x + D u.
    Ep = np.zeros((n_ch, nz))
    Ep[:, :n_x] = L * C
    Ep[:, n_aug:] = L * D - I
    Eq = np.zeros((n_ch, nz))
    Eq[:, :n_x] = -m * C
    Eq[:, n_aug:] = I - m * D
    if order == 0:
        # the circle multiplier: small dense maps, and no scipy on the deployment path (network files
        # re-check their circle certificate on load)
        return MultiplierMaps(n_x, n_ch, 0, Ep, Eq, (), (), np.zeros((0, n_aug)), np.zeros((0, n_ch)))
    import scipy.sparse as sp

    # psi = (p_{k-1}, ..., p_{k-l}, q_{k-1}, ..., q_{k-l}), a shift register.
    Sp, Sq = [], []
    F = np.zeros((n_psi, n_aug))
    G = np.zeros((n_psi, n_ch))
    for j in range(order):
        rp = n_x + j * n_ch
        rq = n_x + (order + j) * n_ch
        selp = np.zeros((n_ch, nz))
        selp[:, rp:rp + n_ch] = I
        selq = np.zeros((n_ch, nz))
        selq[:, rq:rq + n_ch] = I
        Sp.append(sp.csr_matrix(selp))
        Sq.append(sp.csr_matrix(selq))
        ip = j * n_ch
        iq = (order + j) * n_ch
        if j == 0:
            F[ip:ip + n_ch, :n_x] = Ep[:, :n_x]
            G[ip:ip + n_ch] = Ep[:, n_aug:]
            F[iq:iq + n_ch, :n_x] = Eq[:, :n_x]
            G[iq:iq + n_ch] = Eq[:, n_aug:]
        else:
            F[ip:ip + n_ch, rp - n_ch:rp] = I
            F[iq:iq + n_ch, rq - n_ch:rq] = I
    return MultiplierMaps(n_x, n_ch, order, sp.csr_matrix(Ep), sp.csr_matrix(Eq),
                          tuple(Sp), tuple(Sq), F, G)


def augment(A, B, maps) -> tuple[np.ndarray, np.ndarray]:
    """Augmented plant ``xi+ = A_hat xi + B_hat u`` with the filter appended.

    Parameters
    ----------
    A : (n, n) ndarray
    B : (n, p) ndarray
    maps : MultiplierMaps

    Returns
    -------
    A_hat : (n_aug, n_aug) ndarray
    B_hat : (n_aug, p) ndarray
    """
    if maps.order == 0:
        return np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n, N = maps.n_x, maps.n_aug
    A_hat = np.zeros((N, N))
    A_hat[:n, :n] = A
    A_hat[n:] = maps.F
    B_hat = np.vstack([B, maps.G])
    return A_hat, B_hat


def _sym_diag(E1, E2, v):
    """CVXPY ``(E1' diag(v) E2 + E2' diag(v) E1) / 2`` for sparse constants."""
    import cvxpy as cp  # only the SDP builders need CVXPY; numpy checks stay light

    X = E1.T @ cp.diag(v) @ E2
    return 0.5 * (X + X.T)


class MultiplierVariables:
    """CVXPY variables of one multiplier and their constraints.

    Parameters
    ----------
    multiplier : Multiplier
    maps : MultiplierMaps
    """

    def __init__(self, multiplier, maps):
        self.multiplier = multiplier
        self.maps = maps
        p, l = maps.n_ch, maps.order
        import cvxpy as cp

        self.T = cp.Variable(p, nonneg=True, name="T")
        if l:
            self.h0 = cp.Variable(p, nonneg=True, name="h0")
            self.g = cp.Variable((p, l), nonneg=True, name="g_causal")
            self.gp = cp.Variable((p, l), nonneg=True, name="g_anticausal")
            # w_j = rho^{-2j}: a parameter so that the problem is DPP and is
            # canonicalised once per bisection.
            self.w = cp.Parameter(l, nonneg=True, name="rho_pow")

    def set_rho(self, rho) -> None:
        """Update the rho-dependent parameters."""
        if self.maps.order:
            self.w.value = rho ** (-2.0 * np.arange(1, self.maps.order + 1))

    def supply(self) -> Any:
        """The supply matrix ``W`` (CVXPY, symmetric, ``nz x nz``)."""
        mp = self.maps
        if not mp.order:
            return _sym_diag(mp.Ep, mp.Eq, self.T)
        W = _sym_diag(mp.Ep, mp.Eq, self.T + self.h0)
        for j in range(mp.order):
            W = W - _sym_diag(mp.Eq, mp.Sp[j], self.g[:, j])
            W = W - _sym_diag(mp.Ep, mp.Sq[j], self.gp[:, j])
        return W

    def constraints(self) -> list:
        """Constraints (ZF) of the Zames-Falb block (sign constraints are in the variables)."""
        if not self.maps.order:
            return []
        one = np.ones(self.maps.order)
        return [
            self.h0 - self.g @ self.w - self.gp @ one >= 0,
            self.h0 - self.g @ one - self.gp @ self.w >= 0,
        ]

    def value(self) -> dict:
        """Numeric coefficients (dict of arrays) at the solver's point."""
        out = {"T": np.asarray(self.T.value, dtype=float)}
        if self.maps.order:
            out["h0"] = np.asarray(self.h0.value, dtype=float)
            out["causal"] = np.asarray(self.g.value, dtype=float).reshape(self.maps.n_ch, -1)
            out["anticausal"] = np.asarray(self.gp.value, dtype=float).reshape(self.maps.n_ch, -1)
        return out


def zf_slack(coeffs, rho) -> tuple[np.ndarray, np.ndarray]:
    """The slacks ``a`` and ``b`` of condition (ZF), per channel.

    Parameters
    ----------
    coeffs : dict
        ``h0``, ``causal``, ``anticausal`` arrays.
    rho : float

    Returns
    -------
    a, b : ndarray
    """
    h0, g, gp = coeffs["h0"], coeffs["causal"], coeffs["anticausal"]
    w = rho ** (-2.0 * np.arange(1, g.shape[1] + 1))
    a = h0 - g @ w - gp.sum(axis=1)
    b = h0 - g.sum(axis=1) - gp @ w
    return a, b


def clean_coefficients(coeffs, rho) -> dict:
    """Project solver coefficients onto the exact multiplier set.

    Negative entries (solver round-off) are set to zero and lag weights that
    violate (ZF) are scaled down.  The verification then runs with the
    returned numbers, so the certificate is about exactly these values.

    Parameters
    ----------
    coeffs : dict
    rho : float

    Returns
    -------
    dict
    """
    out = {k: np.maximum(np.array(v, dtype=float), 0.0) for k, v in coeffs.items()}
    if "h0" in out:
        g, gp, h0 = out["causal"], out["anticausal"], out["h0"]
        w = rho ** (-2.0 * np.arange(1, g.shape[1] + 1))
        need = np.maximum(g @ w + gp.sum(axis=1), g.sum(axis=1) + gp @ w)
        with np.errstate(divide="ignore", invalid="ignore"):
            factor = np.where(need > h0, (1.0 - 1e-12) * h0 / np.where(need > 0, need, 1.0), 1.0)
        factor = np.clip(factor, 0.0, 1.0)
        out["causal"] = g * factor[:, None]
        out["anticausal"] = gp * factor[:, None]
    return out


def supply_matrix(coeffs, maps) -> np.ndarray:
    """Numeric ``W`` for given coefficients (same formula as :meth:`MultiplierVariables.supply`).

    Parameters
    ----------
    coeffs : dict
    maps : MultiplierMaps

    Returns
    -------
    (nz, nz) ndarray
    """
    def sym(E1, E2, v):
        if isinstance(E1, np.ndarray) and isinstance(E2, np.ndarray):
            X = (E1.T * np.asarray(v)) @ E2
        else:
            import scipy.sparse as sp

            X = (E1.T @ sp.diags(v) @ E2)
            X = X.toarray() if hasattr(X, "toarray") else np.asarray(X)
        return 0.5 * (X + X.T)

    if not maps.order:
        return sym(maps.Ep, maps.Eq, coeffs["T"])
    W = sym(maps.Ep, maps.Eq, coeffs["T"] + coeffs["h0"])
    for j in range(maps.order):
        W -= sym(maps.Eq, maps.Sp[j], coeffs["causal"][:, j])
        W -= sym(maps.Ep, maps.Sq[j], coeffs["anticausal"][:, j])
    return W


def lmi_expression(P, PAB, W, rho2, n_ch) -> Any:
    """Schur form of (LMI): ``[[blkdiag(rho^2 P, 0) - W, (P [A B])'], [P [A B], P]]``.

    It is ``>= 0`` exactly when (LMI) holds (given ``P > 0``) and it is linear
    in ``P``, in ``P [A B]`` and in ``W``.  Certification passes
    ``PAB = P @ [A_hat, B_hat]``; synthesis passes its change of variables
    (``Z = P K``, docs/design-notes.md §5).

    Parameters
    ----------
    P : CVXPY expression or ndarray (N, N)
    PAB : CVXPY expression (N, N + n_ch)
    W : CVXPY expression (N + n_ch, N + n_ch)
    rho2 : CVXPY parameter or float
    n_ch : int

    Returns
    -------
    CVXPY expression (2N + n_ch, 2N + n_ch)
    """
    N = P.shape[0]
    import cvxpy as cp

    top = cp.bmat([[rho2 * P, np.zeros((N, n_ch))],
                   [np.zeros((n_ch, N)), np.zeros((n_ch, n_ch))]]) - W
    return cp.bmat([[top, PAB.T], [PAB, P]])


def dissipation_matrix(P, A_hat, B_hat, W, rho) -> tuple[np.ndarray, float]:
    """Numeric left side of (LMI); it must be negative definite.

    Parameters
    ----------
    P : (N, N) ndarray
    A_hat : (N, N) ndarray
    B_hat : (N, p) ndarray
    W : (N + p, N + p) ndarray
    rho : float

    Returns
    -------
    Q : ndarray
        ``[A B]' P [A B] - blkdiag(rho^2 P, 0) + W`` (symmetrised).
    scale : float
        ``||[A B]' P [A B]|| + rho^2 ||P|| + ||W||`` (2-norms), the size
        against which the margin is measured.
    """
    AB = np.hstack([A_hat, B_hat])
    X = AB.T @ P @ AB
    N = P.shape[0]
    R = np.zeros_like(X)
    R[:N, :N] = rho ** 2 * P
    Q = X - R + W
    Q = 0.5 * (Q + Q.T)
    scale = _sym_norm(X) + rho ** 2 * _sym_norm(P) + _sym_norm(W)
    return Q, scale


def _sym_norm(M):
    """Spectral norm of a symmetric matrix, ``max |lambda|`` (several times cheaper than an SVD)."""
    M = np.asarray(M, dtype=float)
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))
    return float(max(abs(ev[0]), abs(ev[-1]))) if ev.size else 0.0


def verify_point(P, coeffs, A_hat, B_hat, maps, rho, margin) -> tuple[bool, dict, np.ndarray, dict]:
    """Independent numpy check of (LMI) at ``rho`` (no CVXPY: also used when loading files).

    Returns ``(ok, margins, P, coeffs)`` with the exact numbers checked.
    """
    P = 0.5 * (np.asarray(P, dtype=float) + np.asarray(P, dtype=float).T)
    coeffs = clean_coefficients(coeffs, rho)
    if not (np.all(np.isfinite(P)) and all(np.all(np.isfinite(v)) for v in coeffs.values())):
        return False, {"lmi": -math.inf, "required": margin}, P, coeffs
    W = supply_matrix(coeffs, maps)
    Q, scale = dissipation_matrix(P, A_hat, B_hat, W, rho)
    lam_q = float(np.linalg.eigvalsh(Q)[-1])
    eig_p = np.linalg.eigvalsh(P)
    norm_p = float(max(abs(eig_p[-1]), abs(eig_p[0])))
    margins = {
        "lmi": -lam_q / scale if scale > 0 else -math.inf,
        "lyapunov": float(eig_p[0]) / norm_p if norm_p > 0 else -math.inf,
        "required": margin,
    }
    mult_ok = bool(np.all(coeffs["T"] >= 0))
    if "h0" in coeffs:
        a, b = zf_slack(coeffs, rho)
        slack = float(min(a.min(), b.min()))
        margins["zf_slack"] = slack
        mult_ok = mult_ok and slack >= 0 and bool(np.all(coeffs["causal"] >= 0)) \
            and bool(np.all(coeffs["anticausal"] >= 0)) and bool(np.all(coeffs["h0"] >= 0))
    margins["multiplier"] = float(min(np.min(v) for v in coeffs.values()))
    ok = mult_ok and margins["lmi"] >= margin and margins["lyapunov"] >= margin
    return ok, margins, P, coeffs
