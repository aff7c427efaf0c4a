"""Error bounds and certified depth for unrolled networks (docs/design-notes.md §5).

A circle (diagonal-multiplier) certificate with Lyapunov matrix ``P`` and
rate ``ρ`` is *incremental*: the dead-zone increments ``σ(a) - σ(b)`` are
slope-restricted in [0, 1] channel by channel, so the layer map
``T(v) = K v + (I-K)(D σ(v) + ζ(x))`` is a contraction in the P-norm,
``||T(a) - T(b)||_P <= ρ ||a - b||_P``.  Banach's theorem then gives

* a priori:     ``||w_J - v*||_P <= ρ^J ||T(w_0) - w_0||_P / (1 - ρ)``
* a posteriori: ``||w_J - v*||_P <= ρ/(1-ρ) ||w_J - w_{J-1}||_P``

and, since ``σ`` is 1-Lipschitz per channel, the error in the inputs
``u = Y_f x + W_f σ(v)`` is ``|Δu_k| <= r sqrt(|w_k|' |P^-1| |w_k|)`` for
``||Δv||_P <= r`` (``w_k`` the k-th row of ``W_f``, absolute values taken
entrywise; this follows from ``Δσ = S Δv`` with ``S`` diagonal in [0, 1]).

Zames–Falb certificates are not incremental (Kulkarni & Safonov 2002);
their bounds hold relative to the fixed point with the filter started at
zero and are handled in :mod:`lurie_cert.certify`; this module uses only
the incremental circle certificate.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = [
    "DepthBound",
    "input_error_gains",
    "initial_distance_bound",
    "apriori_depth",
    "aposteriori_bound",
    "box_vertices",
    "fixed_point_bound",
    "fixed_point_depth",
]


def _sqrtm_psd(P):
    ev, U = np.linalg.eigh(0.5 * (P + P.T))
    return (U * np.sqrt(np.maximum(ev, 0))) @ U.T


def input_error_gains(Wf, P):
    """Per-input gain ``c_k`` with ``|Δu_k| <= c_k ||Δv||_P``."""
    Pinv_abs = np.abs(np.linalg.inv(P))
    W = np.abs(np.asarray(Wf))
    return np.sqrt(np.einsum("ki,ij,kj->k", W, Pinv_abs, W))


def box_vertices(lo, hi, *, max_vertices=1 << 16):
    """All vertices of the box [lo, hi] (refused beyond ``max_vertices``)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = lo.size
    if 2 ** n > max_vertices:
        raise InputError(f"a state box in {n} dimensions has 2^{n} vertices; give a polytope instead")
    return np.array([np.where(bits, hi, lo) for bits in itertools.product((0, 1), repeat=n)])


def initial_distance_bound(net, K, P, vertices):
    """An upper bound on ``||T_x(0) - 0||_P`` over the convex hull of ``vertices``.

    ``T_x(0) = (I - K)(D σ_x(0) + ζ(x))``.  ``(I - K) ζ(x)`` is linear in x,
    so its P-norm is convex and its maximum over a polytope sits at a
    vertex.  When the thresholds do not depend on x (input bounds only) and
    contain 0, ``σ_x(0) = 0`` and that is the exact maximum.  When they
    depend on x (state constraints), ``σ_x(0) = -clip(0, lo(x), hi(x))`` is
    bounded entrywise by interval arithmetic on the affine thresholds over
    the box spanned by the vertices (exact for affine functions), and the
    triangle inequality adds ``||P^1/2 (I - K) D||_2 ||σ_max||_2``.
    """
    p = net.n_units
    I = np.eye(p)
    X = np.atleast_2d(vertices)
    R = _sqrtm_psd(P)
    lin = float(np.max(np.linalg.norm((net.zeta(X) @ (I - K).T) @ R, axis=1)))
    lox, hix = np.asarray(net.lox), np.asarray(net.hix)
    lo0, hi0 = np.asarray(net.lo0), np.asarray(net.hi0)
    if not net.state_dependent:
        sig0 = -np.clip(np.zeros(p), lo0, hi0)  # σ(0), constant in x
        if not np.any(sig0):
            return lin
        return float(np.max(np.linalg.norm((np.broadcast_to(sig0 @ net.D.T, (X.shape[0], p))
                                            + net.zeta(X)) @ (I - K).T @ R, axis=1)))
    c, r = 0.5 * (X.max(axis=0) + X.min(axis=0)), 0.5 * (X.max(axis=0) - X.min(axis=0))
    with np.errstate(invalid="ignore"):
        lo_max = np.where(np.isfinite(lo0), lo0 + lox @ c + np.abs(lox) @ r, -np.inf)
        hi_min = np.where(np.isfinite(hi0), hi0 + hix @ c - np.abs(hix) @ r, np.inf)
    # |σ_i(0)| = max(lo_i, 0) + max(-hi_i, 0) (lo <= hi), maximised over the box
    sig_max = np.maximum(lo_max, 0.0) + np.maximum(-hi_min, 0.0)
    gain = float(np.linalg.norm(R @ (I - K) @ np.asarray(net.D), 2))
    return lin + gain * float(np.linalg.norm(sig_max))


@dataclass(frozen=True)
class DepthBound:
    """A priori certified depth for a tolerance over a polytope of states.

    Attributes
    ----------
    depth : int
        Layers needed from a cold start (w_0 = 0).
    warm_depth : int
        Layers that keep the error below ``tol`` when each step warm-starts
        from the previous step's last iterate (after a cold first step),
        given that consecutive states differ by at most ``step_bound``.
    rate, tol : float
    error_bound : float
        The bound on the control error (first move, or whole sequence when
        ``which="sequence"``) at ``depth``.
    initial_distance : float
        ``max ||T(0)||_P`` over the region.
    gains : array
        ``c_k`` with ``|Δu_k| <= c_k ||Δv||_P`` over the inputs bounded.
    """

    depth: int
    warm_depth: int | None
    rate: float
    tol: float
    error_bound: float
    initial_distance: float
    gains: np.ndarray
    which: str

    def to_json(self):
        return {
            "depth": self.depth,
            "warm_depth": self.warm_depth,
            "rate": self.rate,
            "tol": self.tol,
            "error_bound": self.error_bound,
            "initial_distance": self.initial_distance,
            "which": self.which,
        }


def apriori_depth(net, K, P, rate, vertices, tol, *, which="first", step_bound=None):
    """Smallest J with the a priori bound on the control error ``<= tol``.

    Parameters
    ----------
    net : ImplicitNetwork
    K, P : arrays; the gain and the circle Lyapunov matrix certified at ``rate``
    vertices : (k, n) vertices of the state polytope
    tol : float
    which : {"first", "sequence"}
        Bound the first control move only, or the whole input sequence.
    step_bound : float, optional
        ``max ||ζ(x+) - ζ(x)||`` type bound used for the warm-start depth: the
        P-norm of the change of the layer map between consecutive states,
        ``||(I-K) Zx (x+ - x)||_P``.  When given, ``warm_depth`` is computed.
    """
    if not (0 < rate < 1):
        raise InputError(f"a depth bound needs a certified rate in (0, 1), found {rate}")
    if not (tol > 0 and np.isfinite(tol)):
        raise InputError(f"tol must be positive and finite, found {tol}")
    rows = slice(0, net.m) if which == "first" else slice(None)
    gains = input_error_gains(np.asarray(net.Wf)[rows], P)
    c = float(gains.max())
    r0 = initial_distance_bound(net, K, P, vertices)
    # ||w_J - v*||_P <= rate^J r0 / (1 - rate);  |Δu| <= c * that
    total = c * r0 / (1.0 - rate)
    if total <= tol:
        depth = 0
    else:
        depth = int(np.ceil(np.log(tol / total) / np.log(rate)))
        while c * rate ** depth * r0 / (1 - rate) > tol:  # guard the float rounding
            depth += 1
    bound = c * rate ** depth * r0 / (1 - rate)
    warm = None
    if step_bound is not None:
        # Fixed points move by at most step_bound/(1-rate) between steps; with
        # e_k <= rate^J (e_{k-1} + step_bound/(1-rate)) the error stays below
        # tol/c once rate^J (tol/c + step_bound/(1-rate)) <= tol/c.
        eps = tol / c
        drift = step_bound / (1 - rate)
        warm = 0 if drift == 0 else int(np.ceil(np.log(eps / (eps + drift)) / np.log(rate)))
        warm = min(warm, depth)
    return DepthBound(depth, warm, float(rate), float(tol), float(bound), r0, gains, which)


def aposteriori_bound(net, P, rate, V_last, V_prev, *, which="first"):
    """Per-state bound on the control error from the last two iterates."""
    R = _sqrtm_psd(P)
    step = np.linalg.norm((np.atleast_2d(V_last) - np.atleast_2d(V_prev)) @ R, axis=1)
    rows = slice(0, net.m) if which == "first" else slice(None)
    c = float(input_error_gains(np.asarray(net.Wf)[rows], P).max())
    return c * rate / (1 - rate) * step


def fixed_point_bound(problem, net, box_lo, box_hi):
    """Bound on ``|v*(x)|`` (per unit) over a box of states, input bounds only.

    Used for bounds relative to the fixed point (Zames–Falb certificates,
    which are not incremental).  With every decision variable bounded on
    both sides and the units' rows ``g`` square and invertible, the KKT
    condition ``H u* + F x + g' ν = 0`` gives ``ν = -g'^{-1}(H u* + F x)``,
    affine in ``(u*, x)`` over the box ``U^N x X``, so each ``|ν_i|`` is
    maximised at a vertex; then ``v* = D ν + ζ(x)`` is bounded entrywise.
    Returns ``None`` when these conditions do not hold.
    """
    from .mpc import MPCProblem

    if not isinstance(problem, MPCProblem):
        return None
    qp = net.qp
    g = -(np.asarray(qp.H) @ np.asarray(net.Wf)).T  # the (scaled) unit rows: W_f = -H^-1 g'
    if g.shape[0] != g.shape[1] or np.linalg.cond(g) > 1e12:
        return None
    if net.state_dependent:
        return None
    umin = np.tile(np.asarray(problem.u_min), problem.N)
    umax = np.tile(np.asarray(problem.u_max), problem.N)
    if not (np.all(np.isfinite(umin)) and np.all(np.isfinite(umax))):
        return None
    # ν = -g'^{-1} (H u + F x): bound each entry by interval arithmetic, exact for affine maps
    Ginv_t = np.linalg.inv(g.T)
    Mu = -Ginv_t @ np.asarray(qp.H)
    Mx = -Ginv_t @ np.asarray(qp.F)
    c_u, r_u = 0.5 * (umax + umin), 0.5 * (umax - umin)
    c_x, r_x = 0.5 * (np.asarray(box_hi) + np.asarray(box_lo)), 0.5 * (np.asarray(box_hi) - np.asarray(box_lo))
    nu_c = Mu @ c_u + Mx @ c_x
    nu_r = np.abs(Mu) @ r_u + np.abs(Mx) @ r_x
    nu_max = np.abs(nu_c) + nu_r
    Zx = np.asarray(net.Zx)
    zeta_max = np.abs(Zx @ c_x + net.z0) + np.abs(Zx) @ r_x
    return np.abs(net.D) @ nu_max + zeta_max


def fixed_point_depth(rate, bound_constant, P, v_max, Wf_rows, tol):
    """A priori depth from a non-incremental certificate, relative to the fixed point.

    With ``||e_J||_P <= c ρ^J ||e_0||_P`` (filter started at zero) and a cold
    start ``e_0 = -v*``, ``||e_0||_P <= sqrt(v_max' |P| v_max)``.  Returns
    ``(depth, bound)`` for the error in the inputs of ``Wf_rows``.
    """
    if not (0 < rate < 1):
        raise InputError(f"a depth bound needs a certified rate in (0, 1), found {rate}")
    P = np.asarray(P)
    e0 = float(np.sqrt(v_max @ np.abs(P) @ v_max))
    c = float(input_error_gains(Wf_rows, P).max())
    total = c * bound_constant * e0
    depth = 0 if total <= tol else int(np.ceil(np.log(tol / total) / np.log(rate)))
    while c * bound_constant * rate ** depth * e0 > tol:
        depth += 1
    return depth, c * bound_constant * rate ** depth * e0
