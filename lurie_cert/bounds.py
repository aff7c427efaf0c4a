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

from dataclasses import dataclass, replace

import numpy as np

from ._util import check_choice
from .errors import InputError
from .region import box_vertices as _box_vertices

__all__ = [
    "DepthBound",
    "input_error_gains",
    "initial_distance_bound",
    "apriori_depth",
    "aposteriori_bound",
    "box_vertices",
    "RegionMax",
    "affine_norm_max",
    "initial_distance",
    "fixed_point_bound",
    "fixed_point_depth",
    "WHICH",
]

WHICH = ("first", "sequence")  # the ``which=`` of the bounds: the first move, or the whole input sequence


def _sqrtm_psd(P):
    ev, U = np.linalg.eigh(0.5 * (P + P.T))
    return (U * np.sqrt(np.maximum(ev, 0))) @ U.T


def input_error_gains(Wf, P) -> np.ndarray:
    """Per-input gain ``c_k`` with ``|Δu_k| <= c_k ||Δv||_P``."""
    Pinv_abs = np.abs(np.linalg.inv(P))
    W = np.abs(np.asarray(Wf))
    return np.sqrt(np.einsum("ki,ij,kj->k", W, Pinv_abs, W))


def box_vertices(lo, hi, *, max_vertices=1 << 16) -> np.ndarray:
    """All vertices of the box [lo, hi] (refused beyond ``max_vertices``)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = lo.size
    if 2 ** n > max_vertices:
        raise InputError(f"a state box in {n} dimensions has 2^{n} vertices, more than {max_vertices} to enumerate")
    return _box_vertices(lo, hi)


#: Boxes of at most this many states are maximised over their vertices (exact);
#: larger ones, and every polytope and ellipsoid, by the Lagrangian relaxation.
VERTEX_STATES = 12


@dataclass(frozen=True)
class RegionMax:
    """A verified upper bound on ``max ||A x + b||_2`` over a state region.

    Attributes
    ----------
    value : float
        The bound (the exact maximum when ``method == "vertices"``).
    method : {"vertices", "lagrangian"}
        ``"vertices"``: the maximum over the box's vertices (a convex function
        peaks at a vertex).  ``"lagrangian"``: the dual of the Shor relaxation
        of the quadratic maximisation (see :func:`affine_norm_max`), checked in
        numpy.
    multipliers : (k,) array
        For ``"lagrangian"``: the dual point ``(λ_box, μ, t)`` whose numpy
        check gives ``value`` (stored in network files and re-checked on load);
        empty for ``"vertices"``.
    min_eigenvalue : float
        The smallest eigenvalue of the dual matrix as computed (before the shift
        that makes it positive semidefinite with margin); nan for vertices.
    """

    value: float
    method: str
    multipliers: np.ndarray
    min_eigenvalue: float = float("nan")

    def to_json(self) -> dict:
        e = self.min_eigenvalue
        return {"value": self.value, "method": self.method, "min_eigenvalue": e if np.isfinite(e) else None,
                "multipliers": int(np.asarray(self.multipliers).size)}


def _as_region(region):
    """A :class:`~lurie_cert.region.StateRegion`, or an array of polytope vertices (kept as it is)."""
    from .region import StateRegion

    if isinstance(region, StateRegion):
        return region
    return np.atleast_2d(np.asarray(region, float))


def _dual_matrix(F, Cs, lam, mu, t):
    """``blkdiag(diag(λ), t) - F - Σ μ_k C_k`` and a bound on the rounding of its entries."""
    n1 = F.shape[0]
    M = -F.copy()
    size = np.abs(F).copy()
    M[np.arange(n1 - 1), np.arange(n1 - 1)] += lam
    M[-1, -1] += t
    size[np.arange(n1 - 1), np.arange(n1 - 1)] += np.abs(lam)
    size[-1, -1] += abs(t)
    for k, C in enumerate(Cs):
        M -= mu[k] * C
        size += mu[k] * np.abs(C)
    return 0.5 * (M + M.T), size


def _check_dual(F, Cs, point, F_err=0.0):
    """The verified bound of a dual point ``(λ, μ, t)``: ``t + Σλ + (n+1) δ``, where ``δ`` shifts the
    matrix's smallest eigenvalue above a margin that covers the rounding of its entries, the error
    ``F_err`` (a bound on ``||ΔF||_F``) of the computed ``F`` and the backward error of ``eigvalsh``
    (Higham 2002, §3.5, and Weyl's bound for symmetric perturbations)."""
    n = F.shape[0] - 1
    q = len(Cs)
    point = np.asarray(point, float).reshape(-1)
    if point.size != n + q + 1 or not np.all(np.isfinite(point)):
        return np.inf, -np.inf
    lam, mu, t = np.maximum(point[:n], 0.0), np.maximum(point[n:n + q], 0.0), float(point[-1])
    M, size = _dual_matrix(F, Cs, lam, mu, t)
    e = float(np.linalg.eigvalsh(M)[0])
    eps = np.finfo(float).eps
    margin = 8.0 * (n + q + 2) * eps * float(np.linalg.norm(size)) + float(F_err) + 1e-300
    delta = max(0.0, margin - e)
    # M + δ I is M with δ added to every λ_i and to t: the bound grows by (n + 1) δ
    value = (t + float(lam.sum()) + (n + 1) * delta) * (1 + 4 * (n + 2) * eps)
    return value, e


def _solve_dual(F, Cs):
    """The Shor dual ``min t + Σλ`` s.t. ``blkdiag(diag(λ), t) - F - Σ μ_k C_k ⪰ 0``, ``λ, μ >= 0``
    (CVXPY and Clarabel through :mod:`lurie_cert._sdp`); the point, or None when refused."""
    import cvxpy as cp

    from . import _sdp

    n = F.shape[0] - 1
    q = len(Cs)
    lam = cp.Variable(n, nonneg=True)
    t = cp.Variable()
    mu = cp.Variable(q, nonneg=True) if q else None
    expr = cp.diag(cp.hstack([lam, cp.reshape(t, (1,), order="C")])) - F
    for k, C in enumerate(Cs):
        expr = expr - mu[k] * C
    prob = cp.Problem(cp.Minimize(t + cp.sum(lam)), [0.5 * (expr + expr.T) >> 0])
    run = _sdp.run(prob, "clarabel", fallback="scs")
    if not run.ok or lam.value is None or t.value is None:
        return None
    parts = [np.asarray(lam.value).reshape(-1)]
    if q:
        parts.append(np.asarray(mu.value).reshape(-1))
    return np.concatenate(parts + [np.array([float(t.value)])])


def affine_norm_max(A, b, region, *, multipliers=None, vertex_states=VERTEX_STATES) -> RegionMax:
    """A verified upper bound on ``max ||A x + b||_2`` over ``region``, polynomial in the dimension.

    Parameters
    ----------
    A : (p, n) array
    b : (p,) array
    region : StateRegion or (k, n) array of polytope vertices
    multipliers : array, optional
        A dual point stored earlier (a network file's): checked instead of solved.
    vertex_states : int
        Boxes with at most this many states are maximised over their vertices.

    Notes
    -----
    A convex function peaks at a vertex, so over a box of few states the
    vertex maximum is exact.  Otherwise, with ``x = c + r * y`` normalising the
    region's bounding box to ``[-1, 1]^n``, ``f(y) = ||Ã y + d||^2`` is the
    quadratic form of ``F = [[Ã'Ã, Ã'd], [d'Ã, d'd]]`` in ``[y; 1]``, and the
    region gives constraints ``1 - y_i^2 >= 0`` and ``[y;1]' C_k [y;1] >= 0``
    (:meth:`~lurie_cert.region.StateRegion.quadratic_constraints`).  For
    ``λ, μ >= 0`` and ``t`` with ``W = blkdiag(diag(λ), t) - F - Σ μ_k C_k ⪰ 0``,
    ``f(y) <= f(y) + [y;1]' W [y;1] + Σ μ_k q_k(y) = Σ λ_i y_i^2 + t <= Σλ + t``
    on the region: the Lagrangian (Shor) bound, the dual of the semidefinite
    relaxation.  Over a box it is at most π/2 times the maximum (Nesterov 1998,
    the bound for quadratic maximisation over the unit cube with a PSD form);
    over an ellipsoid it is exact (the S-lemma, Yakubovich 1971).  The solver's
    point is checked in numpy: the bound used is ``t + Σλ + (n+1) δ``, with
    ``δ`` the shift that lifts ``W``'s computed smallest eigenvalue above a
    rounding margin (adding ``δ`` to every ``λ_i`` and to ``t`` adds ``δ I``).
    When the SDP fails, the interval bound ``||d|| + Σ_i ||Ã_i||`` is used.
    """
    A = np.atleast_2d(np.asarray(A, float))
    b = np.asarray(b, float).reshape(-1)
    reg = _as_region(region)
    if isinstance(reg, np.ndarray):  # explicit vertices of a polytope
        val = float(np.max(np.linalg.norm(reg @ A.T + b, axis=1)))
        return RegionMax(val, "vertices", np.zeros(0))
    V = reg.vertices(max_vertices=1 << vertex_states) if multipliers is None or np.size(multipliers) == 0 else None
    if V is not None:
        val = float(np.max(np.linalg.norm(V @ A.T + b, axis=1)))
        return RegionMax(val, "vertices", np.zeros(0))
    c, r, Cs = reg.quadratic_constraints()
    At = A * r
    d = A @ c + b
    interval = float(np.linalg.norm(d) + np.linalg.norm(At, axis=0).sum())
    n = reg.n
    F = np.zeros((n + 1, n + 1))
    F[:n, :n] = At.T @ At
    F[:n, n] = F[n, :n] = At.T @ d
    F[n, n] = d @ d
    s = max(float(np.abs(F).max()), 1e-300)
    Fs = F / s
    # the products in F round with error at most (p + 2) eps times those of the absolute values
    Fa = np.zeros_like(F)
    aAt, ad = np.abs(At), np.abs(d)
    Fa[:n, :n] = aAt.T @ aAt
    Fa[:n, n] = Fa[n, :n] = aAt.T @ ad
    Fa[n, n] = ad @ ad
    F_err = (A.shape[0] + 2) * np.finfo(float).eps * float(np.linalg.norm(Fa)) / s
    point = None if multipliers is None or np.size(multipliers) == 0 else np.asarray(multipliers, float)
    if point is None:
        point = _solve_dual(Fs, Cs)
    if point is None:
        return RegionMax(interval, "interval", np.zeros(0))
    val, e = _check_dual(Fs, Cs, point, F_err)
    # a relative hair for the rounding of A itself (P^1/2 by eigh, the products), as small as the
    # vertex maximum neglects
    val = float(np.sqrt(max(val, 0.0) * s)) * (1 + 1e-12)
    if not np.isfinite(val):
        return RegionMax(interval, "interval", np.zeros(0))
    return RegionMax(val, "lagrangian", np.asarray(point, float), float(e))


def initial_distance(net, K, P, region, *, multipliers=None) -> RegionMax:
    """A verified upper bound on ``||T_x(0) - 0||_P`` over ``region`` (see :func:`initial_distance_bound`)."""
    p = net.n_units
    I = np.eye(p)
    reg = _as_region(region)
    R = _sqrtm_psd(P)
    RIK = R @ (I - K)
    Zx, z0 = np.asarray(net.Zx), np.asarray(net.z0)
    lox, hix = np.asarray(net.lox), np.asarray(net.hix)
    lo0, hi0 = np.asarray(net.lo0), np.asarray(net.hi0)
    if not net.state_dependent:
        sig0 = -np.clip(np.zeros(p), lo0, hi0)  # σ(0), constant in x
        return affine_norm_max(RIK @ Zx, RIK @ (np.asarray(net.D) @ sig0 + z0), reg, multipliers=multipliers)
    lin = affine_norm_max(RIK @ Zx, RIK @ z0, reg, multipliers=multipliers)
    if isinstance(reg, np.ndarray):
        blo, bhi = reg.min(axis=0), reg.max(axis=0)
    else:
        blo, bhi = reg.lo, reg.hi
    c, r = 0.5 * (bhi + blo), 0.5 * (bhi - blo)
    with np.errstate(invalid="ignore"):
        lo_max = np.where(np.isfinite(lo0), lo0 + lox @ c + np.abs(lox) @ r, -np.inf)
        hi_min = np.where(np.isfinite(hi0), hi0 + hix @ c - np.abs(hix) @ r, np.inf)
    # |σ_i(0)| = max(lo_i, 0) + max(-hi_i, 0) (lo <= hi), maximised over the bounding box
    sig_max = np.maximum(lo_max, 0.0) + np.maximum(-hi_min, 0.0)
    gain = float(np.linalg.norm(RIK @ np.asarray(net.D), 2))
    return replace(lin, value=lin.value + gain * float(np.linalg.norm(sig_max)))


def initial_distance_bound(net, K, P, vertices) -> float:
    """An upper bound on ``||T_x(0) - 0||_P`` over a region (or the convex hull of ``vertices``).

    ``T_x(0) = (I - K)(D σ_x(0) + ζ(x))``.  ``(I - K) ζ(x)`` is affine in x,
    so its P-norm is convex: its maximum over a box of few states sits at a
    vertex, and elsewhere it is bounded by :func:`affine_norm_max`.  When the
    thresholds do not depend on x (input bounds only), ``σ_x(0)`` is constant
    and the whole of ``T_x(0)`` is affine.  When they depend on x (state
    constraints), ``σ_x(0) = -clip(0, lo(x), hi(x))`` is bounded entrywise by
    interval arithmetic on the affine thresholds over the region's bounding
    box (exact for affine functions), and the triangle inequality adds
    ``||P^1/2 (I - K) D||_2 ||σ_max||_2``.
    """
    return initial_distance(net, K, P, vertices).value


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
    region_bound : RegionMax or None
        How ``initial_distance`` was bounded over the region (vertices, or the
        verified Lagrangian bound and its dual point).
    """

    depth: int
    warm_depth: int | None
    rate: float
    tol: float
    error_bound: float
    initial_distance: float
    gains: np.ndarray
    which: str
    region_bound: RegionMax | None = None

    def summary(self) -> str:
        what = "first move" if self.which == "first" else "input sequence"
        line = (f"a priori depth {self.depth} layers from a cold start: error in the {what} <= "
                f"{self.error_bound:.3g} <= tol {self.tol:g} (rate {self.rate:.6g})")
        if self.warm_depth is not None:
            line += f"; {self.warm_depth} layers when warm-started"
        return line

    def to_json(self) -> dict:
        return {
            "depth": self.depth,
            "warm_depth": self.warm_depth,
            "rate": self.rate,
            "tol": self.tol,
            "error_bound": self.error_bound,
            "initial_distance": self.initial_distance,
            "which": self.which,
            "region_bound": None if self.region_bound is None else self.region_bound.to_json(),
        }


def apriori_depth(net, K, P, rate, region, tol, *, which="first", step_bound=None,
                  multipliers=None) -> DepthBound:
    """Smallest J with the a priori bound on the control error ``<= tol``.

    Parameters
    ----------
    net : ImplicitNetwork
    K, P : arrays; the gain and the circle Lyapunov matrix certified at ``rate``
    region : StateRegion, or (k, n) vertices of a state polytope
        Where the bound must hold (:mod:`lurie_cert.region`).
    tol : float
    which : {"first", "sequence"}
        Bound the first control move only, or the whole input sequence.
    step_bound : float, optional
        ``max ||ζ(x+) - ζ(x)||`` type bound used for the warm-start depth: the
        P-norm of the change of the layer map between consecutive states,
        ``||(I-K) Zx (x+ - x)||_P``.  When given, ``warm_depth`` is computed.
    multipliers : array, optional
        A stored dual point of the region bound (:func:`affine_norm_max`),
        checked in numpy instead of solving the relaxation again.
    """
    check_choice(which, WHICH, "which")
    if not (0 < rate < 1):
        raise InputError(f"a depth bound needs a certified rate in (0, 1), found {rate}")
    if not (tol > 0 and np.isfinite(tol)):
        raise InputError(f"tol must be positive and finite, found {tol}")
    rows = slice(0, net.m) if which == "first" else slice(None)
    gains = input_error_gains(np.asarray(net.Wf)[rows], P)
    c = float(gains.max())
    rb = initial_distance(net, K, P, region, multipliers=multipliers)
    r0 = rb.value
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
    return DepthBound(depth, warm, float(rate), float(tol), float(bound), r0, gains, which, rb)


def aposteriori_bound(net, P, rate, V_last, V_prev, *, which="first") -> np.ndarray:
    """Per-state bound on the control error from the last two iterates."""
    check_choice(which, WHICH, "which")
    R = _sqrtm_psd(P)
    step = np.linalg.norm((np.atleast_2d(V_last) - np.atleast_2d(V_prev)) @ R, axis=1)
    rows = slice(0, net.m) if which == "first" else slice(None)
    c = float(input_error_gains(np.asarray(net.Wf)[rows], P).max())
    return c * rate / (1 - rate) * step


def fixed_point_bound(problem, net, box_lo, box_hi) -> np.ndarray | None:
    """Bound on ``|v*(x)|`` (per unit) over a box of states, input bounds only.

    Used for bounds relative to the fixed point (Zames–Falb certificates,
    which are not incremental).  With every decision variable bounded on
    both sides and the units' rows ``g`` square and invertible, the KKT
    condition ``H u* + F x + g' ν = 0`` gives ``ν = -g'^{-1}(H u* + F x)``,
    affine in ``(u*, x)`` over the box ``U^N x X``, so each ``|ν_i|`` is
    maximised at a vertex; then ``v* = D ν + ζ(x)`` is bounded entrywise.
    Returns ``None`` when these conditions do not hold.  For a polytope or
    an ellipsoid of states, pass its bounding box (a superset: still a bound).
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


def fixed_point_depth(rate, bound_constant, P, v_max, Wf_rows, tol) -> tuple[int, float]:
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
