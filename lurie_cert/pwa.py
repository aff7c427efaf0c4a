"""Piecewise-affine (PWA) control laws: extraction and plotting.

A PWA law of the first control move is a finite set of affine pieces
``u0 = E x + e``, each valid on a region of the state space.  This module
extracts such laws from three sources (paper, section 5, "Converse
results"):

* an **MPC problem**: each active set met gives an exact affine law from
  its KKT system (:func:`pwa_from_mpc`); sampled states, or, on small
  problems, enumeration of every active set whose critical region is not
  empty (:func:`enumerate_active_sets`);
* a **ReLU network**: activation patterns give exact affine pieces.  For our
  implicit networks (:class:`~lurie_cert.network.ImplicitNetwork`) the piece
  of the limit law is the activation pattern of the fixed point, which is
  the active set of the QP; for an unrolled network of finite depth the
  pattern across *all* layers gives the exact local affine law
  (:func:`pwa_from_network`).  Feed-forward ReLU networks (ONNX with
  Gemm/MatMul/Add/Relu, or ``.npz`` weights ``W0, b0, W1, b1, ...``) are
  handled by :class:`ReLUNetwork` and :func:`pwa_from_relu`;
* **samples** ``(x, u0)``: saturated samples (``u = bound``) are detected
  first, the others are clustered by local affine fits and every piece is
  refitted by least squares, with its fitting residual reported
  (:func:`pwa_from_samples`).

Pieces whose affine law of the *first move* coincides are merged: many
active sets (for example "u0 at its upper bound, whatever comes later")
give the same law of ``u0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import _qp
from ._util import jsonable
from ._util import readonly as _readonly
from .errors import DimensionError, InputError

__all__ = [
    "Piece",
    "PWALaw",
    "pwa_from_mpc",
    "enumerate_active_sets",
    "pwa_from_samples",
    "pwa_from_network",
    "network_fixed_point",
    "ReLUNetwork",
    "pwa_from_relu",
    "load_relu_network",
    "detect_saturation",
    "estimate_noise",
    "pwa_with_noise",
    "plot_partition",
]

KINDS = ("interior", "affine", "saturated", "partly saturated")


@dataclass(frozen=True)
class Piece:
    """One affine piece ``u0 = E x + e`` of a PWA law of the first move.

    Attributes
    ----------
    E : (m, n) gain
    e : (m,) offset
    kind : {"interior", "affine", "saturated", "partly saturated"}
        ``interior``: no input saturated and ``e = 0`` (the unconstrained
        law); ``affine``: no input saturated, ``e != 0`` (a later move or a
        state constraint is active); ``saturated``: every input at a bound;
        ``partly saturated``: some inputs at a bound.
    saturation : tuple of int, one per input: +1 upper bound, -1 lower, 0 free
    count : number of samples in the piece
    residual : largest absolute fitting residual over its samples (0 for
        exact pieces up to rounding)
    active_sets : QP active sets (row indices) that give this law, when known
    """

    E: np.ndarray
    e: np.ndarray
    kind: str
    saturation: tuple
    count: int
    residual: float
    active_sets: tuple = ()

    def __post_init__(self):
        _readonly(self.E, self.e)

    def __call__(self, X) -> np.ndarray:
        return np.atleast_2d(X) @ self.E.T + self.e

    def to_json(self) -> dict:
        return {"E": self.E.tolist(), "e": self.e.tolist(), "kind": self.kind,
                "saturation": list(self.saturation), "count": int(self.count),
                "residual": float(self.residual)}


@dataclass(frozen=True)
class PWALaw:
    """A PWA law of the first move, with the samples it was read from.

    Attributes
    ----------
    pieces : tuple of :class:`Piece`
    X : (s, n) sample states
    U : (s, m) first moves at the samples
    labels : (s,) piece index of each sample (-1: not assigned to any piece)
    source : "mpc", "samples", "network" or "relu"
    u_min, u_max : (m,) input bounds used for saturation (may be infinite)
    """

    pieces: tuple
    X: np.ndarray
    U: np.ndarray
    labels: np.ndarray
    source: str
    u_min: np.ndarray
    u_max: np.ndarray
    notes: tuple = field(default=())

    def __post_init__(self):
        _readonly(self.X, self.U, self.labels, self.u_min, self.u_max)

    @property
    def n(self) -> int:
        return self.X.shape[1]

    @property
    def m(self) -> int:
        return self.U.shape[1]

    def interior(self) -> int | None:
        """Index of the interior (unconstrained, linear) piece, or ``None``."""
        for i, p in enumerate(self.pieces):
            if p.kind == "interior":
                return i
        return None

    def kinds(self) -> dict:
        """Number of pieces of each kind."""
        return {k: sum(p.kind == k for p in self.pieces) for k in KINDS}

    @property
    def unassigned(self) -> int:
        return int(np.sum(self.labels < 0))

    def fitting_residuals(self) -> np.ndarray:
        """Largest fitting residual of each piece, relative to the input scale."""
        scale = input_scale(self.U, self.u_min, self.u_max)
        return np.array([p.residual / scale.max() for p in self.pieces])

    def pooled_residual(self) -> float | None:
        """RMS residual of the samples about their own affine piece, relative, or None.

        Over the free inputs of the pieces that are not saturated, with the
        ``n + 1`` coefficients of each piece's fit removed from the degrees of
        freedom: ``sqrt(RSS / (samples - (n + 1) pieces))``.  For noise of
        standard deviation σ it estimates σ (the membership test, at 4σ, cuts
        off a negligible tail); for exact data it is the rounding.
        """
        scale = input_scale(self.U, self.u_min, self.u_max)
        rss, dof = 0.0, 0
        for i, p in enumerate(self.pieces):
            free = np.array([sj == 0 for sj in p.saturation])
            sel = self.labels == i
            if not free.any() or sel.sum() <= self.n + 1:
                continue
            r = (p(self.X[sel]) - self.U[sel])[:, free] / scale[free]
            rss += float(np.sum(r ** 2))
            dof += (int(sel.sum()) - self.n - 1) * int(free.sum())
        return float(np.sqrt(rss / dof)) if dof > 0 else None

    def predict(self, X=None) -> np.ndarray:
        """The law at the samples (each by its own piece); NaN where unassigned."""
        X = self.X if X is None else X
        out = np.full((X.shape[0], self.m), np.nan)
        for i, p in enumerate(self.pieces):
            sel = self.labels == i
            out[sel] = p(X[sel])
        return out

    def to_json(self) -> dict:
        """The pieces, their kinds and the bounds (the samples are left out: they are the input)."""
        return jsonable({"source": self.source, "pieces": [p.to_json() for p in self.pieces], "kinds": self.kinds(),
                         "samples": int(self.X.shape[0]), "unassigned": self.unassigned, "u_min": self.u_min,
                         "u_max": self.u_max, "notes": list(self.notes)})

    def summary(self) -> str:
        k = self.kinds()
        parts = [f"{len(self.pieces)} pieces from {self.X.shape[0]} {self.source} samples: "
                 + ", ".join(f"{v} {name}" for name, v in k.items() if v)]
        if self.unassigned:
            parts.append(f"{self.unassigned} samples fit no piece")
        if self.pieces:
            parts.append(f"largest fitting residual {self.fitting_residuals().max():.2e} (relative)")
        return "; ".join(parts)


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------

def input_scale(U, u_min, u_max) -> np.ndarray:
    """Per-input scale: ``u_max - u_min`` when bounded, else the sample range (at least 1e-12)."""
    U = np.atleast_2d(U)
    rng = np.where(np.isfinite(u_max) & np.isfinite(u_min), u_max - u_min, np.nan)
    if U.size:
        data = U.max(axis=0) - U.min(axis=0)
    else:
        data = np.ones(rng.shape)
    out = np.where(np.isnan(rng), data, rng)
    return np.maximum(out, 1e-12)


def _kind(saturation, e, tol):
    sat = np.asarray(saturation)
    if np.all(sat != 0):
        return "saturated"
    if np.any(sat != 0):
        return "partly saturated"
    return "interior" if np.all(np.abs(e) <= tol) else "affine"


def _merge_laws(laws, tol_E, tol_e):
    """Group indices of (E, e) laws that coincide within tolerances."""
    groups = []
    for i, (E, e) in enumerate(laws):
        for g in groups:
            E0, e0 = laws[g[0]]
            if np.abs(E - E0).max(initial=0) <= tol_E and np.abs(e - e0).max(initial=0) <= tol_e:
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def _saturation_of(E, e, u_min, u_max, tol):
    """+1/-1/0 per input for a law u = E x + e (constant at a bound)."""
    sat = []
    for j in range(e.size):
        const = np.abs(E[j]).max(initial=0) <= tol
        if const and np.isfinite(u_max[j]) and abs(e[j] - u_max[j]) <= tol:
            sat.append(1)
        elif const and np.isfinite(u_min[j]) and abs(e[j] - u_min[j]) <= tol:
            sat.append(-1)
        else:
            sat.append(0)
    return tuple(sat)


def _laws_to_law(X, U, laws, keys, source, u_min, u_max, *, notes=(), active_of_key=None):
    """Build a PWALaw from per-sample exact laws (E_s, e_s), merging equal ones.

    ``keys`` is a per-sample hashable (active set or pattern); samples with
    the same key share one exact law, computed once.
    """
    scale = input_scale(U, u_min, u_max).max()
    xs = max(1.0, np.abs(X).max(initial=0))
    uniq = list(dict.fromkeys(keys))
    key_law = [laws[k] for k in uniq]
    groups = _merge_laws(key_law, 1e-8 * scale / xs, 1e-8 * scale)
    key_piece = {}
    for gi, g in enumerate(groups):
        for i in g:
            key_piece[uniq[i]] = gi
    labels = np.array([key_piece[k] for k in keys], dtype=int)
    pieces = []
    for gi, g in enumerate(groups):
        sel = labels == gi
        E, e = key_law[g[0]]
        res = float(np.abs(X[sel] @ E.T + e - U[sel]).max(initial=0))
        sat = _saturation_of(E, e, u_min, u_max, 1e-9 * scale)
        acts = tuple(uniq[i] for i in g) if active_of_key else ()
        pieces.append(Piece(E.copy(), e.copy(), _kind(sat, e, 1e-9 * scale), sat, int(sel.sum()), res, acts))
    order = _piece_order(pieces)
    pieces = [pieces[i] for i in order]
    remap = np.empty(len(order), dtype=int)
    remap[order] = np.arange(len(order))
    labels = remap[labels]
    return PWALaw(tuple(pieces), X.copy(), U.copy(), labels, source, u_min.copy(), u_max.copy(), tuple(notes))


def _piece_order(pieces):
    """Interior first, then affine, partly saturated, saturated; larger first."""
    rank = {k: i for i, k in enumerate(KINDS[:2] + ("partly saturated", "saturated"))}
    return sorted(range(len(pieces)), key=lambda i: (rank[pieces[i].kind], -pieces[i].count))


# --------------------------------------------------------------------------
# from an MPC problem
# --------------------------------------------------------------------------

def _active_law(qp, active):
    """Exact affine law u(x) = Ux x + U0 (and λ_A) of the full sequence on an active set."""
    act = list(active)
    return _qp.active_law(np.asarray(qp.H), np.asarray(qp.F), np.asarray(qp.G)[act],
                          np.asarray(qp.S_u)[act], np.asarray(qp.w)[act])


def pwa_from_mpc(problem, X, *, tol=1e-9) -> PWALaw:
    """PWA law of an MPC problem met at the states ``X``.

    The QP is solved exactly at each state (:func:`lurie_cert.exact.solve_exact`);
    each active set met gives the exact affine law of its KKT system, and
    active sets with the same first-move law are merged into one piece.

    Parameters
    ----------
    problem : MPCProblem or QP
    X : (s, n) states (infeasible ones are dropped and noted)
    tol : multiplier threshold (relative) for a row to count as active
    """
    from .exact import solve_exact
    from .mpc import as_qp

    qp = as_qp(problem)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    if X.shape[1] != qp.n:
        raise DimensionError(f"states must have {qp.n} columns, found {X.shape[1]}")
    sol = solve_exact(qp, X)
    notes = []
    feas = np.asarray(sol.feasible)
    if not feas.all():
        notes.append(f"{int((~feas).sum())} infeasible states dropped")
    X = X[feas]
    lam = np.asarray(sol.lam)[feas]
    U = np.asarray(sol.u)[feas, : qp.m]
    lscale = max(1.0, np.abs(lam).max(initial=0))
    keys = [tuple(np.flatnonzero(l > tol * lscale).tolist()) for l in lam]
    laws = {}
    for k in dict.fromkeys(keys):
        Ux, U0, _, _ = _active_law(qp, k)
        laws[k] = (Ux[: qp.m], U0[: qp.m])
    u_min, u_max = _input_bounds_of(qp)
    return _laws_to_law(X, U, laws, keys, "mpc", u_min, u_max, notes=notes, active_of_key=True)


def _input_bounds_of(qp):
    """Bounds of the first move read off the QP rows (+-inf when absent)."""
    m = qp.m
    u_min, u_max = np.full(m, -np.inf), np.full(m, np.inf)
    G, w, Su = np.asarray(qp.G), np.asarray(qp.w), np.asarray(qp.S_u)
    for r in range(G.shape[0]):
        nz = np.flatnonzero(np.abs(G[r]) > 0)
        if nz.size == 1 and nz[0] < m and not np.any(Su[r]):
            j, g = nz[0], G[r, nz[0]]
            if g > 0:
                u_max[j] = min(u_max[j], w[r] / g)
            else:
                u_min[j] = max(u_min[j], w[r] / g)
    return u_min, u_max


def enumerate_active_sets(problem, lo, hi, *, max_candidates=20000) -> list:
    """Every active set whose critical region meets the box ``[lo, hi]`` with an interior.

    For small problems only: every subset of at most ``N m`` linearly
    independent rows (never both sides of one bound) is a candidate, and its
    critical region (``λ_A(x) >= 0``, inactive rows satisfied) is tested
    by a Chebyshev-ball LP.  Returns a list of ``(active_set, x_centre)``.
    """
    import itertools

    from scipy.optimize import linprog

    from .mpc import as_qp

    qp = as_qp(problem)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    rows = [int(r) for r in qp.network_rows]
    G = np.asarray(qp.G)
    # rows that are the two sides of one bound cannot both be active
    opposite = set()
    for a, b in itertools.combinations(rows, 2):
        if np.allclose(G[a] / np.linalg.norm(G[a]), -G[b] / np.linalg.norm(G[b])):
            opposite.add((a, b))
    count = sum(_ncomb(len(rows), k) for k in range(min(qp.nu, len(rows)) + 1))
    if count > max_candidates:
        raise InputError(f"{count} candidate active sets (over {max_candidates}): enumeration is for "
                         "small problems; sample states instead")
    n = qp.n
    out = []
    Su, w = np.asarray(qp.S_u), np.asarray(qp.w)
    for k in range(min(qp.nu, len(rows)) + 1):
        for act in itertools.combinations(rows, k):
            if any((a, b) in opposite for a, b in itertools.combinations(act, 2)):
                continue
            if k and np.linalg.matrix_rank(G[list(act)]) < k:
                continue
            Ux, U0, Lx, L0 = _active_law(qp, act)
            # inequalities C x <= d describing the critical region
            inact = [r for r in rows if r not in act]
            C = [-Lx] if k else []
            d = [L0] if k else []
            if inact:
                C.append(G[inact] @ Ux - Su[inact])
                d.append(w[inact] - G[inact] @ U0)
            C.append(np.eye(n))
            d.append(hi)
            C.append(-np.eye(n))
            d.append(-lo)
            C, d = np.vstack(C), np.concatenate(d)
            norms = np.linalg.norm(C, axis=1)
            # max r  s.t.  C x + r |c_i| <= d
            res = linprog(np.r_[np.zeros(n), -1.0], A_ub=np.c_[C, norms], b_ub=d,
                          bounds=[(None, None)] * n + [(0, None)], method="highs")
            if res.status == 0 and -res.fun > 1e-9 * max(1.0, np.abs(hi - lo).max()):
                out.append((tuple(act), res.x[:n]))
    return out


def _ncomb(n, k):
    from math import comb

    return comb(n, k)


# --------------------------------------------------------------------------
# from samples
# --------------------------------------------------------------------------

def detect_saturation(U, *, min_share=0.05, min_count=5, rtol=1e-9) -> list:
    """Inputs whose extreme sample value is shared by many samples.

    Returns a list of ``(input, value, count, side)`` with side +1 (max) or
    -1 (min): a constant value met by at least ``max(min_count, min_share *
    samples)`` samples at the extreme of the data is a saturation, whatever
    the model says.
    """
    U = np.atleast_2d(U)
    s = U.shape[0]
    need = max(min_count, int(np.ceil(min_share * s)))
    out = []
    for j in range(U.shape[1]):
        col = U[:, j]
        scale = max(1e-300, col.max() - col.min(), np.abs(col).max())
        for side, val in ((1, col.max()), (-1, col.min())):
            cnt = int(np.sum(np.abs(col - val) <= rtol * scale))
            if cnt >= need and col.max() > col.min():
                out.append((j, float(val), cnt, side))
    return out


def _affine_fit(X, U):
    """Least-squares affine fit; returns (E, e, max residual, well_posed)."""
    Z = np.c_[X, np.ones(X.shape[0])]
    coef, *_ = np.linalg.lstsq(Z, U, rcond=None)
    res = np.abs(Z @ coef - U).max(initial=0)
    Xc = X - X.mean(axis=0)
    sv = np.linalg.svd(Xc, compute_uv=False) if X.shape[0] > 1 else np.zeros(1)
    well = X.shape[0] >= X.shape[1] + 1 and sv.size >= X.shape[1] and sv[-1] > 1e-9 * max(1.0, sv[0])
    return coef[:-1].T, coef[-1], res, well


def estimate_noise(X: np.ndarray, U: np.ndarray, *, u_min=None, u_max=None, neighbours: int | None = None,
                   quantile: float = 0.25) -> float:
    """Standard deviation of the noise on ``U``, relative to the input scale, from local affine fits.

    An MPC law is piecewise affine, so on a neighbourhood inside one piece
    an affine fit leaves only the noise: with ``k`` neighbours and ``n + 1``
    coefficients, ``RSS / (k - n - 1)`` estimates ``σ²``.  Neighbourhoods that
    straddle a kink inflate their estimate; the lower ``quantile`` (default
    the first quartile) over all samples ignores them as long as fewer than
    three quarters do (the free samples of a mostly saturated law lie in thin
    strips, where many neighbourhoods straddle a kink).  The same quantile of
    ``sqrt(χ²_ν / ν)`` (``ν = k - n - 1``) is divided out, so that the
    estimate is unbiased for Gaussian noise.

    Samples exactly at a bound are left out (clipping removes their noise),
    and so, in a second pass, are samples within ``3σ`` of a bound: below a
    saturated input, clipped noise is one-sided and would bias the estimate
    low.

    Parameters
    ----------
    X : (s, n) states
    U : (s, m) inputs
    u_min, u_max : (m,) input bounds (may be infinite)
    neighbours : neighbourhood size ``k`` (default ``2n + 2``)
    quantile : the quantile of the local estimates used (default 0.25)

    Returns
    -------
    float
        ``σ / (u_max - u_min)`` (the sample range for an unbounded input),
        pooled over the inputs; 0 when no input has enough free samples.
    """
    from scipy.spatial import cKDTree
    from scipy.stats import chi2

    X = np.atleast_2d(np.asarray(X, dtype=float))
    U = np.asarray(U, dtype=float).reshape(X.shape[0], -1)
    s, n = X.shape
    m = U.shape[1]
    u_min = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(m)
    u_max = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(m)
    scale = input_scale(U, u_min, u_max)
    k = int(neighbours or 2 * n + 2)
    nu = k - n - 1
    if nu < 1:
        raise InputError(f"neighbours = {k}: need more than n + 1 = {n + 1}")
    correction = np.sqrt(chi2.ppf(quantile, nu) / nu)
    span = np.maximum(X.max(axis=0) - X.min(axis=0), 1e-300) if s else np.ones(n)
    gap = np.minimum(np.where(np.isfinite(u_max), u_max - U, np.inf),
                     np.where(np.isfinite(u_min), U - u_min, np.inf)) / scale  # (s, m)

    def local_rss(Xs, us):
        _, nb = cKDTree(Xs).query(Xs, k=k)
        # batched affine fits: centred normal equations of each neighbourhood
        Zc = Xs[nb] - Xs[nb].mean(axis=1, keepdims=True)  # (s, k, n)
        yc = us[nb] - us[nb].mean(axis=1, keepdims=True)
        G = np.einsum("ski,skj->sij", Zc, Zc) + 1e-14 * np.eye(n)[None]
        beta = np.linalg.solve(G, np.einsum("ski,sk->si", Zc, yc)[..., None])[..., 0]
        return np.sum((yc - np.einsum("ski,si->sk", Zc, beta)) ** 2, axis=1)

    sigma = 0.0
    for margin in (1e-12, None):
        cut = margin if margin is not None else max(3.0 * sigma, 1e-12)
        near = gap <= cut  # at (or, second pass, near) a bound
        local = []
        for j in range(m):
            # neighbourhoods within one saturation pattern of the other inputs:
            # a saturating input changes the law of the free ones (a kink)
            for pat in {tuple(r) for r in near.tolist()}:
                if pat[j]:
                    continue
                keep = np.all(near == np.array(pat), axis=1)
                if keep.sum() >= k:
                    local.append(np.sqrt(np.maximum(local_rss(X[keep] / span, U[keep, j] / scale[j]), 0.0) / nu))
        if not local:
            break
        sigma = float(np.quantile(np.concatenate(local), quantile) / correction)
    return sigma


def pwa_with_noise(X: np.ndarray, U: np.ndarray, *, u_min=None, u_max=None,
                   rtol: float = 1e-7) -> tuple[PWALaw, float]:
    """Estimate the noise and fit the PWA law with it: ``(law, σ)``.

    Exact data are recognised first: a fit with the exact tolerance ``rtol``
    that puts at least half the free samples in pieces (no local fit of data
    with noise above ``rtol`` is exact) gives ``σ`` = its pooled residual, the
    rounding.  Otherwise :func:`estimate_noise`; its local fits overestimate where many
    neighbourhoods straddle a kink (the free samples of a mostly saturated
    law lie in thin strips).  The estimate is then lowered in steps of 3 while
    the pieces still hold the samples: a law fitted with a third of the noise
    level that leaves at most ``max(2, 5 %)`` more free samples without a
    piece, and has at most one piece more, shows that the data are more precise, and its pooled residual
    (:meth:`PWALaw.pooled_residual`) becomes the estimate.  For noisy data
    the pieces fall apart at a third of the true level, which stops the
    descent.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    U = np.atleast_2d(np.asarray(U, dtype=float))
    m = U.shape[1]
    u_min = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(m)
    u_max = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(m)
    # exact data first: noise above rtol leaves no local fit exact to rtol, so
    # an exact fit that holds most free samples shows the data are exact
    law = pwa_from_samples(X, U, u_min=u_min, u_max=u_max, rtol=rtol, noise=0.0)
    free = int(sum(p.count for p in law.pieces if p.kind != "saturated") + law.unassigned)
    if free and law.unassigned <= 0.5 * free:
        pooled = law.pooled_residual()
        return law, float(pooled if pooled is not None else 0.0)
    sigma = estimate_noise(X, U, u_min=u_min, u_max=u_max)
    law = pwa_from_samples(X, U, u_min=u_min, u_max=u_max, rtol=rtol, noise=sigma)
    allowance = max(2, int(0.05 * free))
    for _ in range(40):
        trial_sigma = sigma / 3.0
        if trial_sigma < 1e-14:
            break
        trial = pwa_from_samples(X, U, u_min=u_min, u_max=u_max, rtol=rtol, noise=trial_sigma)
        # noisy data fall apart at a third of their level: samples without a
        # piece, or pieces split into fragments
        if trial.unassigned > law.unassigned + allowance or len(trial.pieces) > len(law.pieces) + 1:
            break
        pooled = trial.pooled_residual()
        sigma = min(trial_sigma, pooled) if pooled is not None else trial_sigma
        law = trial if pooled is None or pooled >= trial_sigma else pwa_from_samples(
            X, U, u_min=u_min, u_max=u_max, rtol=rtol, noise=sigma)
    return law, float(sigma)


def pwa_from_samples(X, U, *, u_min=None, u_max=None, rtol=1e-7, noise=0.0, neighbours=None) -> PWALaw:
    """Fit a PWA law to samples ``(x, u0)``.

    1. **Saturation**: a sample whose input ``j`` is within ``tol`` of a
       finite bound is saturated there; its law is ``u_j = bound``.
    2. **Affine pieces**, per saturation pattern: each sample's
       ``neighbours`` nearest samples (default ``2n + 2``) are fitted by an
       affine law; a sample whose local fit is exact (to ``tol``) seeds a
       piece; all samples of the group that the law fits (to ``member_tol``)
       join it, the law is refitted on its members, and this repeats until
       the membership is stable.  Samples that no law fits are left
       unassigned (label -1).

    The tolerances follow the noise: for exact data (``noise = 0``) ``tol =
    rtol`` and ``member_tol = 10 rtol``; for noise of standard deviation
    ``σ = noise`` (relative to the input scale) ``tol = max(rtol, 3σ)`` and
    ``member_tol = max(10 rtol, 4σ)`` (a Gaussian residual exceeds 4σ with
    probability 6e-5).  The law is continuous for MPC, so samples near a
    boundary may fit two pieces; they join the first, with a residual below
    the tolerance.
    """
    from scipy.spatial import cKDTree

    X = np.atleast_2d(np.asarray(X, dtype=float))
    U = np.atleast_2d(np.asarray(U, dtype=float))
    s, n = X.shape
    m = U.shape[1]
    u_min = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(m)
    u_max = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(m)
    scale = input_scale(U, u_min, u_max)
    noise = float(noise)
    tol = max(rtol, 3.0 * noise) * scale
    member_tol = max(10.0 * rtol, 4.0 * noise) * scale
    sat_tol = max(rtol, 4.0 * noise) * scale
    sat = np.zeros((s, m), dtype=int)
    sat[np.isfinite(u_max) & (np.abs(U - u_max) <= sat_tol)] = 1
    sat[np.isfinite(u_min) & (np.abs(U - u_min) <= sat_tol)] = -1
    labels = np.full(s, -1, dtype=int)
    pieces: list = []
    k_nb = neighbours or (2 * n + 2)
    # an offset is "zero" (the interior piece) to the rounding of an exact fit,
    # or to 5 standard errors of an intercept fitted to noisy samples
    zero_e = max(1e3 * rtol, 5.0 * noise) * scale.max()
    for pattern in sorted({tuple(r) for r in sat.tolist()}):
        idx = np.flatnonzero(np.all(sat == np.array(pattern), axis=1))
        free = [j for j in range(m) if pattern[j] == 0]
        bound_vals = np.array([u_max[j] if pattern[j] > 0 else u_min[j] if pattern[j] < 0 else 0.0
                               for j in range(m)])
        if not free:
            E = np.zeros((m, n))
            res = float(np.abs(U[idx] - bound_vals).max(initial=0))
            labels[idx] = len(pieces)
            pieces.append(Piece(E, bound_vals.copy(), "saturated", pattern, idx.size, res))
            continue
        if idx.size < n + 1:
            continue
        Xg, Ug = X[idx], U[idx][:, free]
        tg = tol[free]
        mg = member_tol[free]
        tree = cKDTree(Xg)
        seeds = []
        # small pieces hold few samples: try the wider neighbourhood first, then n + 2
        for k in dict.fromkeys((min(k_nb, idx.size), min(n + 2, idx.size))):
            _, nb = tree.query(Xg, k=k)
            nb = np.atleast_2d(nb)
            for i in range(idx.size):
                E, e, r, well = _affine_fit(Xg[nb[i]], Ug[nb[i]])
                if well and np.all(r <= tg.min()):
                    seeds.append((r, i, E, e))
        # best local fits first: with noise, a seed straddling a kink fits worse
        seeds.sort(key=lambda t: t[0])
        free_mask = np.ones(idx.size, dtype=bool)
        for _, i, E, e in seeds:
            if not free_mask[i]:
                continue
            members = None
            for _ in range(8):
                fits = np.all(np.abs(Xg @ E.T + e - Ug) <= mg, axis=1) & free_mask
                if members is not None and np.array_equal(fits, members):
                    break
                members = fits
                if members.sum() < n + 1:
                    break
                E, e, _, _ = _affine_fit(Xg[members], Ug[members])
            if members is None or members.sum() < n + 1 or not members[i]:
                continue
            Efull = np.zeros((m, n))
            efull = bound_vals.copy()
            Efull[free] = E
            efull[free] = e
            res = float(np.abs(X[idx[members]] @ Efull.T + efull - U[idx[members]]).max(initial=0))
            labels[idx[members]] = len(pieces)
            free_mask &= ~members
            pieces.append(Piece(Efull, efull, _kind(pattern, efull, zero_e), pattern,
                                int(members.sum()), res))
    order = _piece_order(pieces)
    pieces = [pieces[i] for i in order]
    remap = np.full(len(order) + 1, -1)
    remap[np.array(order, dtype=int)] = np.arange(len(order))
    labels = np.where(labels >= 0, remap[labels], -1)
    notes = (f"piece tolerances for noise {noise:.1e} of the input range",) if noise > 0 else ()
    return PWALaw(tuple(pieces), X.copy(), U.copy(), labels, "samples", u_min, u_max, notes)


# --------------------------------------------------------------------------
# from our implicit / unrolled networks
# --------------------------------------------------------------------------

def _pattern(net, X, V):
    lo, hi = net.thresholds(X)
    return (V > hi).astype(np.int8) - (V < lo).astype(np.int8)


def _fixed_point_law(net, pattern):
    """Exact affine law (sigma, v, u as functions of x) for a fixed-point pattern.

    With active units A (threshold t(x) = t0 + T x on each), σ_A = v_A - t_A
    and v = D σ + ζ give (I - D)_AA σ_A = ζ_A(x) - t_A(x).
    """
    p, n = net.n_units, net.n
    act = np.flatnonzero(pattern != 0)
    t0 = np.where(pattern > 0, net.hi0, np.where(pattern < 0, net.lo0, 0.0))
    T = np.where((pattern > 0)[:, None], net.hix, np.where((pattern < 0)[:, None], net.lox, 0.0))
    Sx = np.zeros((p, n))
    S0 = np.zeros(p)
    if act.size:
        M = np.eye(act.size) - np.asarray(net.D)[np.ix_(act, act)]
        rhs = np.c_[np.asarray(net.Zx)[act] - T[act], np.asarray(net.z0)[act] - t0[act]]
        sol = _qp.solve_or_lstsq(M, rhs, check_rank=True)
        Sx[act] = sol[:, :n]
        S0[act] = sol[:, n]
    Ux = np.asarray(net.Yf) + np.asarray(net.Wf) @ Sx
    U0 = np.asarray(net.Wf) @ S0
    Vx = np.asarray(net.D) @ Sx + np.asarray(net.Zx)
    V0 = np.asarray(net.D) @ S0 + np.asarray(net.z0)
    return Ux, U0, Vx, V0


def network_fixed_point(net, X, *, gain=0.0, max_depth=20000, tol=1e-13) -> tuple[np.ndarray, np.ndarray]:
    """Exact fixed point of an implicit network, by its activation pattern.

    The network is unrolled (gain ``gain``) until the pattern of every
    state is self-consistent: the pattern's linear fixed-point equations
    have a solution with that same pattern.  Returns ``(U, patterns)``
    where ``U`` is the exact limit law (full output) at each state.
    """
    from .network import unroll

    X = np.atleast_2d(np.asarray(X, dtype=float))
    s = X.shape[0]
    U = np.full((s, np.asarray(net.Yf).shape[0]), np.nan)
    pats = np.zeros((s, net.n_units), dtype=np.int8)
    todo = np.arange(s)
    V = None
    depth, done_depth = 50, 0
    cache = {}
    while todo.size and done_depth < max_depth:
        out = unroll(net, X[todo], depth=depth, gain=gain, V0=V)
        V = out.V
        done_depth += depth
        P = _pattern(net, X[todo], V)
        ok = np.zeros(todo.size, dtype=bool)
        for i, (x, pat) in enumerate(zip(X[todo], P)):
            key = pat.tobytes()
            if key not in cache:
                cache[key] = _fixed_point_law(net, pat)
            Ux, U0, Vx, V0 = cache[key]
            v = Vx @ x + V0
            lo, hi = net.thresholds(x[None, :])
            pv = ((v > hi[0] + tol * (1 + abs(v))).astype(np.int8)
                  - (v < lo[0] - tol * (1 + abs(v))).astype(np.int8))
            inside = (pat == 0)
            # consistent: active units strictly beyond their threshold, the others inside
            consistent = np.all(pv[~inside] == pat[~inside]) and np.all(
                (v[inside] <= hi[0][inside] + 1e-9 * (1 + abs(v[inside])))
                & (v[inside] >= lo[0][inside] - 1e-9 * (1 + abs(v[inside]))))
            if consistent:
                ok[i] = True
                U[todo[i]] = Ux @ x + U0
                pats[todo[i]] = pat
        todo, V = todo[~ok], V[~ok]
        depth = min(2 * depth, 5000)
    if todo.size:
        raise InputError(f"the network did not reach a consistent fixed point at {todo.size} states "
                         f"within {max_depth} layers (is it well posed?)")
    return U, pats


def _unrolled_local_law(net, X, depth, gain):
    """Exact local affine law of the unrolled network at each state.

    Forward-mode through the layers: the activation pattern of every layer
    fixes the layer map, so u is affine in x on the set of states sharing
    the whole pattern sequence; its Jacobian is propagated exactly.
    Returns (U, J, final patterns) with J (s, Nm, n).
    """
    from .network import as_gain

    X = np.atleast_2d(np.asarray(X, dtype=float))
    s, n = X.shape
    p = net.n_units
    K = as_gain(gain, p)
    I = np.eye(p)
    D = np.asarray(net.D)
    lo, hi = net.thresholds(X)
    zeta = net.zeta(X)
    V = np.zeros((s, p))
    dV = np.zeros((s, p, n))
    Zx = np.asarray(net.Zx)
    Tlo = np.broadcast_to(np.asarray(net.lox), (s, p, n))
    Thi = np.broadcast_to(np.asarray(net.hix), (s, p, n))
    IK = I - K
    for _ in range(int(depth)):
        up, dn = V > hi, V < lo
        S = V - np.clip(V, lo, hi)
        dS = np.where(up[:, :, None], dV - Thi, np.where(dn[:, :, None], dV - Tlo, 0.0))
        V = V @ K.T + (S @ D.T + zeta) @ IK.T
        dV = np.einsum("ij,sjk->sik", K, dV) + np.einsum("ij,sjk->sik", IK @ D, dS) + (IK @ Zx)[None]
    up, dn = V > hi, V < lo
    S = V - np.clip(V, lo, hi)
    dS = np.where(up[:, :, None], dV - Thi, np.where(dn[:, :, None], dV - Tlo, 0.0))
    U = X @ np.asarray(net.Yf).T + S @ np.asarray(net.Wf).T
    J = np.asarray(net.Yf)[None] + np.einsum("ij,sjk->sik", np.asarray(net.Wf), dS)
    pat = up.astype(np.int8) - dn.astype(np.int8)
    return U, J, pat


def pwa_from_network(net, X, *, depth=None, gain=0.0, u_min=None, u_max=None) -> PWALaw:
    """PWA law of the first move of one of our networks, from activation patterns.

    Parameters
    ----------
    net : ImplicitNetwork (or an object with ``.net``, ``.gain``, ``.depth``,
        such as a loaded network file)
    X : (s, n) states
    depth : None for the limit law (the exact fixed point; its activation
        pattern is the QP active set), or the number of layers of the
        unrolled network, whose exact local affine law comes from the
        pattern across all layers.  Pieces are then grouped by the pattern of
        the last layer (the active set the network is converging to) and
        each piece's residual is the spread of the local laws in it.
    """
    if hasattr(net, "net") and not hasattr(net, "D"):
        gain = getattr(net, "gain", gain)
        depth = getattr(net, "depth", depth) if depth is None else depth
        net = net.net
    X = np.atleast_2d(np.asarray(X, dtype=float))
    if X.shape[1] != net.n:
        raise DimensionError(f"states must have {net.n} columns, found {X.shape[1]}")
    m = net.m
    u_min = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(m)
    u_max = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(m)
    if depth is None:
        U, pats = network_fixed_point(net, X, gain=gain)
        keys = [p.tobytes() for p in pats]
        laws = {}
        for k, p in zip(keys, pats):
            if k not in laws:
                Ux, U0, _, _ = _fixed_point_law(net, p)
                laws[k] = (Ux[:m], U0[:m])
        return _laws_to_law(X, U[:, :m], laws, keys, "network", u_min, u_max)
    U, J, pats = _unrolled_local_law(net, X, depth, gain)
    U, J = U[:, :m], J[:, :m]
    keys = [p.tobytes() for p in pats]
    laws = {}
    for k in dict.fromkeys(keys):
        sel = np.array([kk == k for kk in keys])
        Ej = J[sel]
        ej = U[sel] - np.einsum("sij,sj->si", Ej, X[sel])
        laws[k] = (Ej.mean(axis=0), ej.mean(axis=0))
    law = _laws_to_law(X, U, laws, keys, "network", u_min, u_max,
                       notes=(f"unrolled network, depth {int(depth)}",))
    return law


# --------------------------------------------------------------------------
# feed-forward ReLU networks (ONNX, npz weights)
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class ReLUNetwork:
    """Feed-forward ReLU network ``h_{k+1} = relu(W_k h_k + b_k)``, last layer affine.

    ``weights[k]`` has shape (out, in) (the PyTorch / ONNX-Gemm-transB
    convention).  The output is the first move (``m`` outputs) or a whole
    input sequence, of which the first ``m`` entries are used.
    """

    weights: tuple
    biases: tuple

    def __post_init__(self):
        _readonly(*self.weights, *self.biases)

    @property
    def n(self) -> int:
        return self.weights[0].shape[1]

    @property
    def outputs(self) -> int:
        return self.weights[-1].shape[0]

    def __call__(self, X) -> np.ndarray:
        H = np.atleast_2d(np.asarray(X, dtype=float))
        for k, (W, b) in enumerate(zip(self.weights, self.biases)):
            H = H @ W.T + b
            if k < len(self.weights) - 1:
                H = np.maximum(H, 0.0)
        return H

    def local_law(self, X) -> tuple[np.ndarray, np.ndarray, list]:
        """Exact local affine law at each state: (U, J, pattern keys)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        s = X.shape[0]
        H = X
        J = np.broadcast_to(np.eye(self.n), (s, self.n, self.n))
        pats = []
        for k, (W, b) in enumerate(zip(self.weights, self.biases)):
            H = H @ W.T + b
            J = np.einsum("ij,sjk->sik", W, J)
            if k < len(self.weights) - 1:
                on = H > 0
                pats.append(on)
                H = np.where(on, H, 0.0)
                J = J * on[:, :, None]
        keys = [b"".join(p[i].tobytes() for p in pats) for i in range(s)]
        return H, J, keys

    @classmethod
    def from_arrays(cls, weights, biases) -> ReLUNetwork:
        ws, bs = [], []
        if len(weights) != len(biases) or not weights:
            raise InputError("a ReLU network needs as many biases as weight matrices, at least one")
        for k, (W, b) in enumerate(zip(weights, biases)):
            W = np.asarray(W, dtype=float)
            b = np.asarray(b, dtype=float).reshape(-1)
            if W.ndim != 2:
                raise InputError(f"W{k} must be a matrix, found shape {W.shape}")
            if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
                raise InputError(f"layer {k} has NaN or inf weights")
            ws.append(W)
            bs.append(b)
        # orientation: (out, in) unless only the transposed chain fits
        def chain_ok(mats):
            return all(mats[k + 1].shape[1] == mats[k].shape[0] for k in range(len(mats) - 1)) and all(
                W.shape[0] == b.size for W, b in zip(mats, bs))
        if not chain_ok(ws):
            wt = [W.T for W in ws]
            if chain_ok(wt):
                ws = wt
            else:
                shapes = ", ".join(f"W{k} {W.shape}" for k, W in enumerate(ws))
                raise InputError(f"layer shapes do not chain ({shapes}; biases "
                                 f"{', '.join(str(b.size) for b in bs)})")
        return cls(tuple(ws), tuple(bs))


def _load_npz_weights(path, data):
    keys = set(data)
    ws, bs = [], []
    k = 0
    while f"W{k}" in keys:
        if f"b{k}" not in keys:
            raise InputError(f"{path}: W{k} has no bias b{k}")
        ws.append(data[f"W{k}"])
        bs.append(data[f"b{k}"])
        k += 1
    if not ws:
        raise InputError(f"{path}: not a network file (expected a lurie-cert network or weights W0, b0, W1, b1, ...)")
    extra = keys - {f"W{i}" for i in range(k)} - {f"b{i}" for i in range(k)}
    if extra:
        raise InputError(f"{path}: unexpected entries {', '.join(sorted(extra))} in a weights file")
    try:
        return ReLUNetwork.from_arrays(ws, bs)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def _load_onnx(path):
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        raise InputError(f"{path}: reading ONNX needs the 'onnx' package (pip install onnx)") from None
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # onnx raises DecodeError and others
        raise InputError(f"{path}: malformed ONNX file ({type(exc).__name__})") from None
    g = model.graph
    init = {t.name: numpy_helper.to_array(t).astype(float) for t in g.initializer}
    inputs = [i.name for i in g.input if i.name not in init]
    if len(inputs) != 1:
        raise InputError(f"{path}: expected one network input, found {len(inputs)}")
    cur = inputs[0]
    W = None  # current affine map (out, in) since the last ReLU
    b = None
    ws, bs = [], []
    in_dim = None

    def attr(node, name, default):
        for a in node.attribute:
            if a.name == name:
                return onnx.helper.get_attribute_value(a)
        return default

    def start(dim):
        return np.eye(dim), np.zeros(dim)

    for node in g.node:
        ins = list(node.input)
        if cur not in ins:
            raise InputError(f"{path}: node {node.name or node.op_type} is not on the input chain "
                             "(only sequential Gemm/MatMul/Add/Relu networks are read)")
        others = [i for i in ins if i != cur]
        if node.op_type in ("Gemm", "MatMul"):
            if node.op_type == "Gemm":
                if attr(node, "transA", 0):
                    raise InputError(f"{path}: Gemm with transA=1 is not supported")
                Bm = init.get(others[0]) if others else None
                if Bm is None or ins[0] != cur:
                    raise InputError(f"{path}: Gemm needs the input first and a constant weight")
                Bm = Bm.T if attr(node, "transB", 0) else Bm  # y = x Bm
                Lin = attr(node, "alpha", 1.0) * Bm.T
                c = init.get(others[1]) if len(others) > 1 else None
                off = attr(node, "beta", 1.0) * np.broadcast_to(c, (Lin.shape[0],)) if c is not None \
                    else np.zeros(Lin.shape[0])
            else:
                if ins[0] != cur or not others or others[0] not in init:
                    raise InputError(f"{path}: MatMul needs the input first and a constant weight")
                Lin = init[others[0]].T
                off = np.zeros(Lin.shape[0])
            if W is None:
                W, b = start(Lin.shape[1])
                if in_dim is None:
                    in_dim = Lin.shape[1]
            if Lin.shape[1] != W.shape[0]:
                raise InputError(f"{path}: shape mismatch at node {node.name or node.op_type}")
            W, b = Lin @ W, Lin @ b + off
        elif node.op_type == "Add":
            if not others or others[0] not in init:
                raise InputError(f"{path}: Add needs a constant operand")
            c = init[others[0]].reshape(-1)
            if W is None:
                raise InputError(f"{path}: Add before any Gemm/MatMul is not supported")
            b = b + c
        elif node.op_type == "Relu":
            if W is None:
                raise InputError(f"{path}: Relu before any Gemm/MatMul is not supported")
            ws.append(W)
            bs.append(b)
            W, b = None, None
        elif node.op_type in ("Identity", "Flatten"):
            pass
        else:
            raise InputError(f"{path}: unsupported ONNX operator {node.op_type} "
                             "(only Gemm, MatMul, Add, Relu)")
        cur = node.output[0]
    if W is None:
        raise InputError(f"{path}: the network must end with an affine layer, not Relu")
    ws.append(W)
    bs.append(b)
    return ReLUNetwork.from_arrays(ws, bs)


def load_relu_network(path) -> ReLUNetwork:
    """Load a feed-forward ReLU network from ``.onnx`` or ``.npz`` weights (``W0, b0, ...``)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".onnx":
        return _load_onnx(path)
    if suffix == ".npz":
        from .io import read_table_file

        return _load_npz_weights(path, read_table_file(path))
    raise InputError(f"{path}: unknown network file type {suffix!r} (expected .npz or .onnx)")


def pwa_from_relu(net, X, *, m, u_min=None, u_max=None) -> PWALaw:
    """PWA law of the first ``m`` outputs of a feed-forward ReLU network.

    Each activation pattern met gives an exact affine law; patterns with
    the same law of the first move are merged.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    if X.shape[1] != net.n:
        raise DimensionError(f"states must have {net.n} columns, found {X.shape[1]}")
    U, J, keys = net.local_law(X)
    U, J = U[:, :m], J[:, :m]
    laws = {}
    for i, k in enumerate(keys):
        if k not in laws:
            laws[k] = (J[i].copy(), U[i] - J[i] @ X[i])
    u_min = np.full(m, -np.inf) if u_min is None else np.asarray(u_min, float).reshape(m)
    u_max = np.full(m, np.inf) if u_max is None else np.asarray(u_max, float).reshape(m)
    return _laws_to_law(X, U, laws, keys, "relu", u_min, u_max)


# --------------------------------------------------------------------------
# plotting
# --------------------------------------------------------------------------

def plot_partition(law, path, *, title=None, grid_law=None, box=None, resolution=300) -> str | Path:
    """Plot a 2-D PWA partition coloured by piece (matplotlib, Agg backend).

    ``law`` gives the samples (dots, coloured by their piece).  If
    ``grid_law`` is given (a callable ``X -> piece index``, for example the
    re-solved MPC), it is drawn as the background partition over ``box``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    if law.n != 2:
        raise InputError(f"the partition plot needs a 2-D state, found {law.n}")
    X = law.X
    if box is None:
        box = (X.min(axis=0), X.max(axis=0))
    lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
    fig, ax = plt.subplots(figsize=(7.4, 5.6))
    npieces = max(len(law.pieces), 1)
    palette = list(plt.get_cmap("tab10").colors) + list(plt.get_cmap("Set3").colors)  # type: ignore[attr-defined]
    colors = [palette[i % len(palette)] for i in range(max(npieces, 1))]
    cmap = ListedColormap(colors)
    if grid_law is not None:
        g1 = np.linspace(lo[0], hi[0], resolution)
        g2 = np.linspace(lo[1], hi[1], resolution)
        G1, G2 = np.meshgrid(g1, g2)
        idx = np.asarray(grid_law(np.c_[G1.ravel(), G2.ravel()])).reshape(G1.shape).astype(float)
        idx[idx < 0] = np.nan
        ax.pcolormesh(G1, G2, idx, cmap=cmap, vmin=-0.5, vmax=npieces - 0.5, shading="auto", alpha=0.45)
    for i, p in enumerate(law.pieces):
        sel = law.labels == i
        ax.scatter(X[sel, 0], X[sel, 1], s=10, color=colors[i], edgecolor="k", linewidth=0.3,
                   label=f"{i}: {p.kind} ({p.count})" if i < 12 else None)
    sel = law.labels < 0
    if sel.any():
        ax.scatter(X[sel, 0], X[sel, 1], s=14, marker="x", color="k", label=f"no piece ({int(sel.sum())})")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("$x_1$")
    ax.set_ylabel("$x_2$")
    ax.set_title(title or f"PWA partition: {len(law.pieces)} pieces", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
