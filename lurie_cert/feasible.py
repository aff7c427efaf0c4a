"""The MPC's feasible states: an outer polytope, an inner polytope and the largest box inside.

The MPC at ``x`` is feasible when some input sequence meets every
constraint, ``G u <= S_u x + w``: the feasible states are the projection
onto ``x`` of a polyhedron in ``(x, u)``, a convex polyhedron ``X_F``.  Its
exact projection is expensive (Fourier-Motzkin, or MPT3's projection); the
three sets here each cost linear programs only and say which side of
``X_F`` they are on:

- **outer**: ``{x : d_k' x <= h(d_k)}`` with the support function
  ``h(d) = max {d' x : (x, u) feasible}`` in the ``2n`` axis directions and
  more random ones (one LP each).  ``X_F`` lies inside it;
- **inner**: the convex hull of the points attaining those maxima.  They are
  feasible, and so is every convex combination of them (``X_F`` is convex):
  the hull lies inside ``X_F``;
- **box**: the largest box ``c + t [-r, r]`` inside ``X_F``, for a given
  centre and shape.  A box lies inside a convex set exactly when its
  vertices do, so one LP over ``t`` and one input sequence per vertex
  decides it (``2^n`` vertices: up to ``MAX_BOX_DIM`` states).

Every set is intersected with the optional box of interest ``[lo, hi]``.
The LPs are HiGHS's, feasible to its tolerance (about 1e-7 on each row):
"inside" and "feasible" hold to that tolerance, which is why ``build
--feasible-part`` still decides each sampled state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError, NotCertifiable
from .mpc import as_qp

__all__ = ["FeasibleSet", "feasible_set", "largest_box", "axis_extent", "MAX_BOX_DIM"]

#: The largest state dimension for which :func:`largest_box` enumerates the box's vertices.
MAX_BOX_DIM = 12


@dataclass(frozen=True, kw_only=True)
class FeasibleSet:
    """Outer and inner polytopes of the MPC's feasible states, and a box inside.

    Attributes
    ----------
    outer_H, outer_h : the outer polytope ``{x : H x <= h}`` (contains every feasible state)
    inner_points : (k, n) feasible states whose convex hull lies inside the feasible set
    inner_H, inner_h : that hull as ``{x : H x <= h}`` (None when qhull cannot form it)
    box_lo, box_hi : the largest box of the requested shape inside the feasible set (None if not asked)
    box_scale : the box's factor ``t`` on the requested half-widths
    directions : LPs solved for the support function
    """

    n_states: int
    outer_H: np.ndarray
    outer_h: np.ndarray
    inner_points: np.ndarray
    inner_H: np.ndarray | None
    inner_h: np.ndarray | None
    box_lo: np.ndarray | None
    box_hi: np.ndarray | None
    box_scale: float | None
    directions: int

    def summary(self) -> str:
        lines = [f"feasible states of the MPC ({self.n_states} states; {self.directions} support LPs)",
                 f"  outer polytope: {self.outer_H.shape[0]} half-spaces (every feasible state is inside)",
                 f"  inner polytope: the hull of {self.inner_points.shape[0]} feasible states"
                 + (f", {self.inner_H.shape[0]} half-spaces" if self.inner_H is not None else "")
                 + " (every state inside is feasible, to the LP tolerance)"]
        if self.box_lo is not None:
            box = ",".join(f"{a:.6g}:{b:.6g}" for a, b in zip(self.box_lo, self.box_hi))
            lines.append(f"  largest box of the requested shape inside (every state in it is feasible): "
                         f"--state-box={box}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        box = None
        if self.box_lo is not None:
            box = {"lo": self.box_lo.tolist(), "hi": self.box_hi.tolist(), "scale": self.box_scale,
                   "state_box": ",".join(f"{a:.17g}:{b:.17g}" for a, b in zip(self.box_lo, self.box_hi))}
        return {"n_states": self.n_states,
                "outer": {"H": self.outer_H.tolist(), "h": self.outer_h.tolist(),
                          "claim": "contains every feasible state"},
                "inner": {"points": self.inner_points.tolist(),
                          "H": None if self.inner_H is None else self.inner_H.tolist(),
                          "h": None if self.inner_h is None else self.inner_h.tolist(),
                          "claim": "every state inside is feasible (to the LP tolerance, about 1e-7)"},
                "box": box, "directions": self.directions}


def _lifted(qp, lo, hi):
    """``A [x; u] <= b`` of the feasible pairs, with the box of interest on x."""
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    n, nu = qp.n, qp.nu
    A = np.c_[-S, G]
    b = w.copy()
    if lo is not None:
        A = np.vstack([A, np.c_[np.eye(n), np.zeros((n, nu))], np.c_[-np.eye(n), np.zeros((n, nu))]])
        b = np.r_[b, hi, -lo]
    return A, b


def axis_extent(problem, lo, hi, axes) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``: the feasible states' extent along each of ``axes``, the other components in ``[lo, hi]``.

    One support LP per side and axis, with the state's finite bounds as the
    LP's variable bounds (infinite ones free).  A side whose LP is unbounded
    or infeasible keeps the given (possibly infinite) end.
    """
    from scipy.optimize import linprog

    qp = as_qp(problem)
    n, nu = qp.n, qp.nu
    lo, hi = np.array(lo, dtype=float), np.array(hi, dtype=float)
    A, b = _lifted(qp, None, None)
    bounds = [(a if np.isfinite(a) else None, c if np.isfinite(c) else None) for a, c in zip(lo, hi)]
    bounds += [(None, None)] * nu
    out_lo, out_hi = lo.copy(), hi.copy()
    for i in axes:
        for side in (1.0, -1.0):
            c = np.zeros(n + nu)
            c[i] = -side
            r = linprog(c, A_ub=A, b_ub=b, bounds=bounds, method="highs")
            if r.status == 0:
                if side > 0:
                    out_hi[i] = -r.fun
                else:
                    out_lo[i] = r.fun
    return out_lo, out_hi


def feasible_set(problem, *, lo=None, hi=None, directions=None, box_shape=None, box_center=None,
                 seed=0) -> FeasibleSet:
    """Outer and inner polytopes of the MPC's feasible states, and the largest box inside.

    Parameters
    ----------
    problem : MPCProblem or QP
    lo, hi : (n,) arrays, optional
        A box of interest: every set is intersected with it (needed when the
        feasible set is unbounded; its support LPs would be unbounded).
    directions : int, optional
        Random directions for the support function besides the ``2n`` axes
        (default ``4 n``).
    box_shape : (n,) array, optional
        Half-widths of the box to inflate (default: ``(hi - lo) / 2``, or ones).
    box_center : (n,) array, optional
        Its centre (default: the mean of the inner points).
    """
    from scipy.optimize import linprog

    qp = as_qp(problem)
    n, nu = qp.n, qp.nu
    if (lo is None) != (hi is None):
        raise InputError("give both ends of the box of interest, or neither")
    if lo is not None:
        lo, hi = np.asarray(lo, float).reshape(-1), np.asarray(hi, float).reshape(-1)
        if lo.shape != (n,) or hi.shape != (n,) or np.any(lo > hi) or not np.all(np.isfinite(np.r_[lo, hi])):
            raise InputError(f"the box of interest needs {n} finite intervals with lo <= hi")
    A, b = _lifted(qp, lo, hi)
    rng = np.random.default_rng(seed)
    k = 4 * n if directions is None else int(directions)
    D = np.vstack([np.eye(n), -np.eye(n), rng.standard_normal((max(k, 0), n))])
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    bounds = [(None, None)] * (n + nu)
    Hs, hs, pts = [], [], []
    for d in D:
        r = linprog(-np.r_[d, np.zeros(nu)], A_ub=A, b_ub=b, bounds=bounds, method="highs")
        if r.status == 2:
            raise NotCertifiable("the MPC is infeasible at every state (no state and input sequence meet "
                                 "the constraints" + (" in the box of interest)" if lo is not None else ")"))
        if r.status == 3:
            raise InputError("the feasible states are unbounded in some direction; give a box of interest "
                             "(--state-box) to intersect them with")
        if r.status != 0:
            raise NotCertifiable(f"a support LP failed ({r.message})")
        Hs.append(d)
        hs.append(-r.fun * (1 + 1e-9) + 1e-12)  # rounded outwards: still an outer bound
        pts.append(r.x[:n])
    outer_H, outer_h = np.array(Hs), np.array(hs)
    P = np.unique(np.round(np.array(pts), 12), axis=0)
    inner_H = inner_h = None
    if n >= 2 and P.shape[0] > n:
        try:
            from scipy.spatial import ConvexHull

            hull = ConvexHull(P)
            inner_H, inner_h = hull.equations[:, :n], -hull.equations[:, n]
        except Exception:  # noqa: BLE001 -- a flat or degenerate hull: keep the points only
            inner_H = inner_h = None
    box_lo = box_hi = scale = None
    if n <= MAX_BOX_DIM:
        shape = (np.asarray(box_shape, float) if box_shape is not None
                 else (hi - lo) / 2 if lo is not None else np.ones(n))
        center = np.asarray(box_center, float) if box_center is not None else P.mean(axis=0)
        box_lo, box_hi, scale = largest_box(qp, center, shape, lo=lo, hi=hi)
    return FeasibleSet(n_states=n, outer_H=outer_H, outer_h=outer_h, inner_points=P, inner_H=inner_H,
                       inner_h=inner_h, box_lo=box_lo, box_hi=box_hi, box_scale=scale,
                       directions=int(D.shape[0]))


def largest_box(problem, center, shape, *, lo=None, hi=None) -> tuple[np.ndarray, np.ndarray, float]:
    """The largest box ``center + t [-shape, shape]`` whose every state is feasible: ``(lo, hi, t)``.

    One LP in ``t`` and one input sequence ``u_v`` per vertex ``v`` of the
    box: maximise ``t`` subject to ``G u_v <= S_u (c + t D_v r) + w``.  The
    box lies inside the (convex) feasible set exactly when its vertices do.
    The optimum is shrunk by a relative 1e-9 for the LP's tolerance.
    """
    from scipy.optimize import linprog
    from scipy.sparse import block_diag, csr_matrix, hstack, vstack

    qp = as_qp(problem)
    n, nu = qp.n, qp.nu
    if n > MAX_BOX_DIM:
        raise InputError(f"the largest box enumerates 2^n vertices; at {n} states (more than {MAX_BOX_DIM}) "
                         f"use the inner polytope instead")
    c = np.asarray(center, float).reshape(-1)
    r = np.asarray(shape, float).reshape(-1)
    if c.shape != (n,) or r.shape != (n,) or np.any(r <= 0) or not np.all(np.isfinite(np.r_[c, r])):
        raise InputError(f"the box needs a finite centre and {n} positive half-widths")
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T
    nv = signs.shape[0]
    # variables [t, u_1, ..., u_nv]; row block v: -S (D_v r) t + G u_v <= S c + w
    col_t = np.concatenate([-(S @ (s * r)) for s in signs])[:, None]
    A = hstack([csr_matrix(col_t), block_diag([csr_matrix(G)] * nv)]).tocsr()
    b = np.tile(S @ c + w, nv)
    if lo is not None:  # the box must stay in the box of interest: c - t r >= lo, c + t r <= hi
        box_rows = csr_matrix(np.c_[np.r_[r, r], np.zeros((2 * n, nu * nv))])
        A = vstack([A, box_rows]).tocsr()
        b = np.r_[b, hi - c, c - lo]
    res = linprog(np.r_[-1.0, np.zeros(nu * nv)], A_ub=A, b_ub=b,
                  bounds=[(0, None)] + [(None, None)] * (nu * nv), method="highs")
    if res.status != 0 and res.status != 3:
        raise NotCertifiable("no box of this shape around this centre is feasible (the centre itself is "
                             "infeasible); give another --center")
    t = float(res.x[0]) * (1 - 1e-9) if res.status == 0 else np.inf
    if not np.isfinite(t):
        raise InputError("every box around this centre is feasible (the feasible set is unbounded); give a "
                         "box of interest")
    return c - t * r, c + t * r, t
