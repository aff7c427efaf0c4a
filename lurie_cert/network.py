"""Implicit and unrolled networks of a condensed MPC QP.

Every network here has the same shape.  Its units ``v`` have thresholds
``lo(x) <= hi(x)`` (affine in x, possibly infinite) and the dead-zone
activation ``σ(v) = relu(v - hi) - relu(lo - v) = v - clip(v, lo, hi)``.
The implicit network is::

    v = D σ(v) + ζ(x),      u* = Y_f x + W_f σ(v)

* formulation ``"paper"`` (lem:imp_NN): one unit per one-sided QP row,
  ``lo = -inf``, ``hi = 0``, ``D = I - G H^-1 G'``, ``ζ = -(S x + w)``,
  ``S = S_u + G H^-1 F``, ``W_f = -H^-1 G'``, ``Y_f = -H^-1 F``.
* formulation ``"merged"`` (docs/design-notes.md §3): one unit per bound
  ``lo <= g u <= hi``, two-sided where the QP has both sides; ``z = g u + ν``
  with ``ν = dz(z)``, ``D = I - g H^-1 g'``, ``ζ = -g H^-1 F x``.

Row scaling (docs/design-notes.md §4) multiplies unit i by ``s_i > 0``: ``D`` becomes
``I - diag(s) M diag(s)``; ``ζ``, the thresholds and ``W_f`` scale with it,
and ``u*`` is unchanged.

The unrolled network with gain ``K`` (the *unrolling* gain, not a state
feedback) iterates ``v[j+1] = K v[j] + (I - K)(D σ(v[j]) + ζ)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ._util import check_choice, jsonable
from .errors import DimensionError, InputError
from .mpc import as_qp

__all__ = [
    "ImplicitNetwork",
    "implicit_network",
    "scaling_vector",
    "as_gain",
    "unroll",
    "LayerMap",
    "layer_map",
    "UnrolledResult",
    "FORMULATIONS",
    "SCALINGS",
    "CENTRINGS",
    "Obstruction",
    "obstruction",
]

FORMULATIONS = ("paper", "merged")
SCALINGS = ("none", "jacobi", "auto")
CENTRINGS = ("arithmetic", "geometric")


@dataclass(frozen=True)
class ImplicitNetwork:
    """The implicit network ``v = D σ(v) + ζ(x)``, ``u = Y_f x + W_f σ(v)``.

    Build it with :func:`implicit_network`.
    """

    formulation: str
    D: np.ndarray
    Zx: np.ndarray
    z0: np.ndarray
    lo0: np.ndarray
    lox: np.ndarray
    hi0: np.ndarray
    hix: np.ndarray
    Wf: np.ndarray
    Yf: np.ndarray
    m: int
    scale: np.ndarray
    scaling: str
    units: tuple  # per unit: (upper row, lower row or -1, c) in QP row indices
    labels: tuple
    qp: object = field(repr=False)

    def __post_init__(self):
        for a in (self.D, self.Zx, self.z0, self.lo0, self.lox, self.hi0, self.hix,
                  self.Wf, self.Yf, self.scale):
            a.setflags(write=False)

    @property
    def n_units(self) -> int:
        return self.D.shape[0]

    @property
    def n(self) -> int:
        return self.Zx.shape[1]

    @property
    def state_dependent(self) -> bool:
        """Whether the thresholds move with the state (state constraints, or bounds with S_u != 0)."""
        return bool(np.any(self.lox) or np.any(self.hix))

    @property
    def M(self) -> np.ndarray:
        """``I - D``: the (scaled) unit Gram matrix ``g H^-1 g'``."""
        return np.eye(self.n_units) - self.D

    def zeta(self, X) -> np.ndarray:
        return X @ self.Zx.T + self.z0

    def thresholds(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Return (lo, hi), each (batch, units)."""
        with np.errstate(invalid="ignore"):
            lo = self.lo0 + X @ self.lox.T
            hi = self.hi0 + X @ self.hix.T
        lo = np.where(np.isneginf(self.lo0), -np.inf, lo)
        hi = np.where(np.isposinf(self.hi0), np.inf, hi)
        return lo, hi

    def activation(self, V, lo, hi) -> np.ndarray:
        """Dead-zone ``σ(v) = v - clip(v, lo, hi)`` (a ReLU for one-sided units)."""
        return V - np.clip(V, lo, hi)

    def output(self, X, S) -> np.ndarray:
        """Input sequence ``u = Y_f x + W_f σ`` for activations ``S``."""
        return X @ self.Yf.T + S @ self.Wf.T

    def residual(self, X, V) -> np.ndarray:
        """Fixed-point residual ``v - D σ(v) - ζ`` (the paper's Figure 3a)."""
        lo, hi = self.thresholds(X)
        return V - self.activation(V, lo, hi) @ self.D.T - self.zeta(X)

    def with_scale(self, s, name) -> ImplicitNetwork:
        """Return the network with unit i multiplied by ``s[i] > 0``."""
        s = np.asarray(s, dtype=float)
        if s.shape != (self.n_units,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise InputError(f"scaling must be {self.n_units} positive finite numbers")
        r = s / self.scale  # relative to the current scaling
        M = self.M
        D = np.eye(self.n_units) - (r[:, None] * M * r[None, :])
        with np.errstate(invalid="ignore"):
            return replace(
                self, D=D, Zx=r[:, None] * self.Zx, z0=r * self.z0,
                lo0=r * self.lo0, lox=r[:, None] * self.lox,
                hi0=r * self.hi0, hix=r[:, None] * self.hix,
                Wf=self.Wf * r[None, :], scale=s.copy(), scaling=name)


def _pair_rows(G, rows, tol=1e-10):
    """Pair rows g_a, g_b with g_b = -c g_a, c > 0 (two sides of one bound).

    Only exact pairs merge: ``g_b == -c g_a`` in floating point.  A merged
    unit stands for both rows in every certificate (its lower threshold is
    row b's, divided by c), so a pair that is parallel only to rounding
    (two predicted states driven by the same single input, say) would
    certify a slightly different QP; such rows stay separate units.
    """
    norms = np.linalg.norm(G[rows], axis=1)
    dirs = G[rows] / norms[:, None]
    units = []
    used = set()
    for i in range(len(rows)):
        if i in used:
            continue
        used.add(i)
        partner = -1
        for j in range(i + 1, len(rows)):
            if j in used:
                continue
            if np.abs(dirs[i] + dirs[j]).max() <= tol and np.array_equal(
                    G[rows[j]], -(norms[j] / norms[i]) * G[rows[i]]):
                partner = j
                break
        if partner >= 0:
            used.add(partner)
            units.append((rows[i], rows[partner], norms[partner] / norms[i]))
        else:
            units.append((rows[i], -1, 0.0))
    return units


def implicit_network(problem, *, formulation="merged", scaling="jacobi", centring="arithmetic") -> ImplicitNetwork:
    """Build the implicit network of an MPC problem or QP.

    Parameters
    ----------
    problem : MPCProblem or QP
    formulation : {"merged", "paper"}
        ``"paper"`` is the paper's one-ReLU-per-row network (lem:imp_NN);
        ``"merged"`` (default) has one dead-zone unit per two-sided bound.
    scaling : {"jacobi", "none", "auto"} or array of positive floats
        ``"jacobi"`` makes diag(g H^-1 g') = 1; ``"auto"`` minimises the
        condition number of the scaled unit Gram matrix (a small SDP), which
        is never worse than Jacobi for the K = 0 circle rate; an array gives
        the scale of each unit explicitly (the paper's G uses 0.1).
    centring : {"arithmetic", "geometric"}
        How ``"auto"`` centres the spectrum (see :func:`scaling_vector`):
        arithmetic is best for K = 0, geometric for the optimal gain.
    """
    check_choice(formulation, FORMULATIONS, "formulation")
    check_choice(centring, CENTRINGS, "centring")
    if isinstance(scaling, str):
        check_choice(scaling, SCALINGS, "scaling")
    qp = as_qp(problem)
    H = np.asarray(qp.H)
    G = np.asarray(qp.G)
    rows = qp.network_rows
    if rows.size == 0:
        raise InputError("the problem has no constraint that depends on u: the MPC law is linear, "
                         "no network is needed")
    Hinv = np.linalg.inv(H)
    Yf = -Hinv @ qp.F
    n = qp.n
    if formulation == "paper":
        units = [(int(r), -1, 0.0) for r in rows]
        g = G[rows]
        S = qp.S_u[rows] + g @ Hinv @ qp.F
        Zx, z0 = -S, -np.asarray(qp.w)[rows]
        lo0 = np.full(len(rows), -np.inf)
        hi0 = np.zeros(len(rows))
        lox = np.zeros((len(rows), n))
        hix = np.zeros((len(rows), n))
        labels = tuple(qp.labels[r] for r in rows)
    else:
        units = _pair_rows(G, rows)
        p = len(units)
        g = np.array([G[a] for a, _, _ in units])
        Zx = -g @ Hinv @ qp.F
        z0 = np.zeros(p)
        hi0 = np.array([qp.w[a] for a, _, _ in units], dtype=float)
        hix = np.array([qp.S_u[a] for a, _, _ in units], dtype=float).reshape(p, n)
        lo0 = np.full(p, -np.inf)
        lox = np.zeros((p, n))
        names = []
        for i, (a, b, c) in enumerate(units):
            if b >= 0:
                # -c g u <= S_b x + w_b  <=>  g u >= -(S_b x + w_b)/c
                lo0[i] = -qp.w[b] / c
                lox[i] = -qp.S_u[b] / c
                names.append(f"{qp.labels[a]} and {qp.labels[b]}")
            else:
                names.append(qp.labels[a])
        labels = tuple(names)
    M = g @ Hinv @ g.T
    p = g.shape[0]
    net = ImplicitNetwork(
        formulation=formulation, D=np.eye(p) - 0.5 * (M + M.T), Zx=Zx, z0=z0,
        lo0=lo0, lox=lox, hi0=hi0, hix=hix, Wf=-Hinv @ g.T, Yf=Yf, m=qp.m,
        scale=np.ones(p), scaling="none", units=tuple(units), labels=labels, qp=qp)
    if isinstance(scaling, str):
        if scaling == "none":
            return net
        return net.with_scale(scaling_vector(net.M, scaling, centring=centring), scaling)
    return net.with_scale(scaling, "custom")


def scaling_vector(M, method, *, centring="arithmetic") -> np.ndarray:
    """Diagonal row scaling of the unit Gram matrix ``M = g H^-1 g'``.

    ``"jacobi"``: ``s_i = 1 / sqrt(M_ii)``.  ``"auto"``: the diagonal ``E``
    minimising the condition number of ``E M E`` (an SDP: ``F ⪯ M ⪯ κ F``
    with ``F`` diagonal, ``E = F^-1/2``; Jacobi is kept where its condition
    number is no worse), then rescaled as a whole:

    * ``centring="arithmetic"``: the spectrum μ of ``E M E`` centred at 1
      (μ_min + μ_max = 2), which minimises ``||I - E M E||``, the circle
      rate at K = 0;
    * ``centring="geometric"``: μ_min μ_max = 1, which minimises the rate
      ``max |1 - μ|/(1 + μ)`` of the optimal gain (:mod:`lurie_cert.spectral`),
      giving ``(√c - 1)/(√c + 1)`` for condition number c.
    """
    check_choice(method, ("jacobi", "auto"), "method")
    check_choice(centring, CENTRINGS, "centring")
    M = np.asarray(M, dtype=float)
    d = np.diag(M)
    if np.any(d <= 1e-14 * max(1.0, np.abs(M).max())):
        raise InputError("a unit has a zero row (g H^-1 g' has a zero diagonal entry)")
    jac = 1.0 / np.sqrt(d)
    if method == "jacobi":
        return jac

    def spectrum(s):
        return np.linalg.eigvalsh(s[:, None] * M * s[None, :])

    best = jac
    ev = spectrum(jac)
    cand = _min_condition_scaling(M)
    if cand is not None:
        ev_c = spectrum(cand)
        if ev_c[0] > 0 and ev[0] > 0 and ev_c[-1] / ev_c[0] < ev[-1] / ev[0] * (1 - 1e-12):
            best, ev = cand, ev_c
    if ev[0] <= 1e-12 * ev[-1]:
        # singular M (more units than variables: no scaling removes the obstruction): scale to
        # lambda_max(M) = 1, so that D = I - M has its spectrum in [0, 1]; then D and the dead
        # zone are firmly nonexpansive, the K = 0 layer map is averaged and its iterates converge
        # (Krasnoselskii-Mann; Bauschke & Combettes 2017, Prop. 4.44), slowly but not diverging
        return best / np.sqrt(ev[-1])
    if centring == "arithmetic":
        return best * np.sqrt(2.0 / (ev[0] + ev[-1]))
    return best * (ev[0] * ev[-1]) ** -0.25


_SDP_SCALING_MAX = 30  # units; beyond this the SDP is too slow and only the descent runs
_MEMO: dict = {}  # the last few minimum-condition scalings, by the bytes of M (both centrings reuse one)


def _min_condition_scaling(M, *, iters=30):
    key = (M.shape, hash(np.ascontiguousarray(M).tobytes()))
    if key not in _MEMO:
        if len(_MEMO) >= 4:
            _MEMO.pop(next(iter(_MEMO)))
        _MEMO[key] = _min_condition_scaling_uncached(M, iters=iters)
    out = _MEMO[key]
    return None if out is None else out.copy()


def _min_condition_scaling_uncached(M, *, iters=30):
    """Diagonal scaling ``s`` making the condition number of ``diag(s) M diag(s)`` small.

    Up to ``_SDP_SCALING_MAX`` units, the optimum by bisection on κ of the
    LMI ``diag(f) ⪯ M ⪯ κ diag(f)`` (``s = f^-1/2``); then, for any size, a
    descent on ``log κ`` over ``log s`` from the best point found, with the
    exact gradient ``2 (v_max² - v_min²)`` of the extreme eigenvectors.  Any
    positive scaling is sound (certificates are verified whatever it is), so
    this only has to be good; every candidate's κ is recomputed in numpy.
    Returns ``None`` when M is singular (no scaling helps there).
    """
    p = M.shape[0]
    Mn = M / np.mean(np.diag(M))
    if np.linalg.eigvalsh(Mn)[0] <= 1e-12:
        return None
    best = 1.0 / np.sqrt(np.diag(Mn))
    if p <= _SDP_SCALING_MAX and _condition(Mn, best) <= 1e3:
        # the SDP is exact but its interior-point solve breaks down on badly conditioned M
        # (Clarabel panics there); the descent alone handles those
        best = _sdp_scaling(Mn, best, iters)
    return _descend_scaling(Mn, best)


def _condition(Mn, s):
    ev = np.linalg.eigvalsh(s[:, None] * Mn * s[None, :])
    return ev[-1] / ev[0] if ev[0] > 0 else np.inf


def _sdp_scaling(Mn, start, iters):
    import cvxpy as cp

    p = Mn.shape[0]
    best, lo, hi = start, 1.0, _condition(Mn, start)
    f = cp.Variable(p)
    kappa = cp.Parameter(nonneg=True)
    prob = cp.Problem(cp.Minimize(0), [Mn - cp.diag(f) >> 0, kappa * cp.diag(f) - Mn >> 0])
    for _ in range(iters):
        if hi - lo < 1e-4 * hi:
            break
        mid = 0.5 * (lo + hi)
        kappa.value = mid
        try:
            prob.solve(solver="CLARABEL")
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException:  # SolverError, and Clarabel's Rust panics (a BaseException)
            lo = mid
            continue
        fv = f.value
        if prob.status == "optimal" and fv is not None and np.all(fv > 0):
            cand = 1.0 / np.sqrt(fv)
            k = _condition(Mn, cand)
            if k < hi:
                best, hi = cand, k
                continue
        lo = mid
    return best


def _descend_scaling(Mn, start, *, maxiter=300):
    from scipy.optimize import minimize

    def objective(t):
        s = np.exp(t)
        ev, V = np.linalg.eigh(s[:, None] * Mn * s[None, :])
        if ev[0] <= 0:
            return np.inf, np.zeros_like(t)
        return np.log(ev[-1] / ev[0]), 2.0 * (V[:, -1] ** 2 - V[:, 0] ** 2)

    res = minimize(objective, np.log(start), jac=True, method="L-BFGS-B", options={"maxiter": maxiter})
    cand = np.exp(res.x)
    return cand if np.all(np.isfinite(cand)) and _condition(Mn, cand) < _condition(Mn, start) else start


def as_gain(K, n_units) -> np.ndarray:
    """Gain as a (units x units) matrix: a number (K·I), a diagonal vector or a matrix."""
    K = np.asarray(K, dtype=float)
    if not np.all(np.isfinite(K)):
        raise InputError("the gain K must be finite")
    if K.ndim == 0:
        return float(K) * np.eye(n_units)
    if K.ndim == 1:
        if K.size != n_units:
            raise DimensionError(f"a diagonal gain needs {n_units} entries, found {K.size}")
        return np.diag(K)
    if K.shape != (n_units, n_units):
        raise DimensionError(f"the gain K must be {n_units}x{n_units}, found {K.shape}")
    return K


@dataclass(frozen=True)
class UnrolledResult:
    """Output of :func:`unroll`.

    Attributes
    ----------
    u : (batch, Nm) input sequences after the last layer
    V : (batch, units) the last iterate (warm start for the next step)
    residuals : (depth+1, batch) ∞-norm of the fixed-point residual per layer,
        when requested
    """

    u: np.ndarray
    V: np.ndarray
    residuals: np.ndarray | None = None
    m: int = 1

    @property
    def first_move(self) -> np.ndarray:
        """The first control move ``u[:, :m]`` of each state."""
        return self.u[:, : self.m]

    def summary(self) -> str:
        """One line: the batch and, when recorded, the last layer's fixed-point residual."""
        line = f"unrolled network at {self.u.shape[0]} states ({self.V.shape[1]} units)"
        if self.residuals is not None:
            line += (f", {self.residuals.shape[0] - 1} layers; last fixed-point residual "
                     f"{float(np.max(self.residuals[-1])):.3g} (max over states)")
        return line

    def to_json(self) -> dict:
        """Strict-JSON data: u, first_move, V and the residuals (null when not recorded)."""
        return jsonable({"u": self.u, "first_move": self.first_move, "V": self.V, "residuals": self.residuals,
                         "m": self.m})


class LayerMap:
    """One layer of the unrolled network at a batch of states, in row form.

    ``V -> V K' + σ(V) ((I-K) D)' + ζ(x) (I-K)'`` with the dead zone
    ``σ(v) = v - clip(v, lo(x), hi(x))``.  This is the one numpy
    implementation of the layer; :func:`unroll`, the exact solver's guess
    and the numpy evaluation of network files all use it.
    """

    def __init__(self, net, X, *, gain=0.0, dtype=np.float64):
        p = net.n_units
        K = as_gain(gain, p)
        I = np.eye(p)
        self.kzero = not np.any(K)
        self.A1 = K.T.astype(dtype)
        self.B1 = ((I - K) @ net.D).T.astype(dtype)
        self.zeta = (net.zeta(X) @ (I - K).T).astype(dtype)
        lo, hi = net.thresholds(X)
        self.lo, self.hi = lo.astype(dtype), hi.astype(dtype)

    def sigma(self, V) -> np.ndarray:
        return V - np.clip(V, self.lo, self.hi)

    def __call__(self, V) -> np.ndarray:
        S = V - np.clip(V, self.lo, self.hi)
        if self.kzero:
            return S @ self.B1 + self.zeta
        return V @ self.A1 + S @ self.B1 + self.zeta

    def select(self, keep) -> LayerMap:
        """The same layer restricted to the states ``keep`` (a mask or indices)."""
        out = object.__new__(LayerMap)
        out.kzero, out.A1, out.B1 = self.kzero, self.A1, self.B1
        out.zeta, out.lo, out.hi = self.zeta[keep], self.lo[keep], self.hi[keep]
        return out


def layer_map(net, X, *, gain=0.0, dtype=np.float64) -> LayerMap:
    """The :class:`LayerMap` of ``net`` at the states ``X``."""
    return LayerMap(net, np.atleast_2d(np.asarray(X, dtype=float)), gain=gain, dtype=dtype)


def unroll(net, X, *, depth, gain=0.0, V0=None, record=False, dtype=np.float64) -> UnrolledResult:
    """Run the unrolled network for ``depth`` layers at every state of ``X``.

    Parameters
    ----------
    net : ImplicitNetwork
    X : (batch, n)
    depth : int
        Number of layers J.
    gain : float, (units,) or (units, units)
        The unrolling gain K.
    V0 : (batch, units), optional
        Warm start; zero (cold start) when omitted.
    record : bool
        Keep the residual norm of every layer.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    if X.shape[1] != net.n:
        raise DimensionError(f"states must have {net.n} columns, found {X.shape[1]}")
    depth = int(depth)
    if depth < 0:
        raise InputError("depth must be non-negative")
    p = net.n_units
    step = LayerMap(net, X, gain=gain, dtype=dtype)
    V = np.zeros((X.shape[0], p), dtype=dtype) if V0 is None else np.array(V0, dtype=dtype)
    if V.shape != (X.shape[0], p):
        raise DimensionError(f"warm start must be {(X.shape[0], p)}, found {V.shape}")
    res = []
    Dt = net.D.T.astype(dtype)
    zr = net.zeta(X).astype(dtype)
    for _ in range(depth):
        if record:
            res.append(np.abs(V - step.sigma(V) @ Dt - zr).max(axis=1))
        V = step(V)
    S = step.sigma(V)
    if record:
        res.append(np.abs(V - S @ Dt - zr).max(axis=1))
    u = net.output(X, S.astype(np.float64))
    return UnrolledResult(u, V, np.array(res) if record else None, net.m)


@dataclass(frozen=True)
class Obstruction:
    """Why no certificate over the whole slope class can exist (docs/design-notes.md §2).

    If ``g' v = 0`` for some ``v != 0`` then ``D v = v``; with ``φ~`` the
    identity (which is in the slope class) ``e = v`` is a fixed error of the
    unrolled network for *every* gain K, so no circle or Zames–Falb
    certificate can exist.
    """

    reason: str
    unit_eigenvalues: int
    groups: tuple  # tuples of unit labels involved

    def summary(self) -> str:
        return self.reason  # already says that no certificate can exist, and why

    def to_json(self) -> dict:
        return {"reason": self.reason, "unit_eigenvalues": self.unit_eigenvalues,
                "groups": [list(g) for g in self.groups]}


def obstruction(net, *, tol=1e-9) -> Obstruction | None:
    """Return an :class:`Obstruction` if ``D`` has an eigenvalue 1, else ``None``."""
    M = np.asarray(net.M)
    p = M.shape[0]
    scale = max(1.0, np.abs(M).max())
    ev, U = np.linalg.eigh(0.5 * (M + M.T))
    null = U[:, ev <= tol * scale]
    k = null.shape[1]
    if k == 0:
        return None
    labels = net.labels or tuple(f"unit {i}" for i in range(p))
    Gu = net.Wf  # -H^-1 g' (scaled); g rows are dependent iff these columns are
    nu = Gu.shape[0]
    reasons, groups = [], []
    # two sides of one bound written as two ReLUs, and repeated rows
    dirs = Gu / np.linalg.norm(Gu, axis=0, keepdims=True)
    pairs, dups = [], []
    for i in range(p):
        for j in range(i + 1, p):
            if np.abs(dirs[:, i] + dirs[:, j]).max() < 1e-9:
                pairs.append((labels[i], labels[j]))
            elif np.abs(dirs[:, i] - dirs[:, j]).max() < 1e-9:
                dups.append((labels[i], labels[j]))
    if pairs:
        a, b = pairs[0]
        more = f" (and {len(pairs) - 1} more such pairs)" if len(pairs) > 1 else ""
        hint = "; use the merged formulation" if net.formulation == "paper" else ""
        reasons.append(f"constraints {a!r} and {b!r} bound the same combination of the inputs from "
                       f"opposite sides: together they are the two sides of one bound, written as two "
                       f"units{more}{hint}")
        groups.extend(pairs)
    if dups:
        a, b = dups[0]
        more = f" (and {len(dups) - 1} more such pairs)" if len(dups) > 1 else ""
        reasons.append(f"constraints {a!r} and {b!r} bound the same combination of the inputs from "
                       f"the same side{more}")
        groups.extend(dups)
    if p - len(pairs) - len(dups) > nu:
        reasons.append(f"there are {p} constraint units on only {nu} decision variables (state "
                       f"constraints usually cause this), so some units are always linearly dependent")
    if not reasons:
        v = null[:, 0]
        idx = np.argsort(-np.abs(v))[: min(6, p)]
        idx = [i for i in idx if abs(v[i]) > 1e-6]
        names = ", ".join(repr(labels[i]) for i in idx)
        reasons.append(f"constraints {names} are linearly dependent")
        groups.append(tuple(labels[i] for i in idx))
    text = (f"no certificate over the whole slope class can exist: D = I - G H^-1 G' has {k} "
            f"eigenvalue{'s' if k > 1 else ''} equal to 1 (G'v = 0 for some v != 0, so e = v is a "
            f"fixed error for every gain K): " + "; ".join(reasons))
    return Obstruction(text, k, tuple(groups))
