"""MPC problems and their condensed quadratic programs.

Conventions (docs/design-notes.md §1).  MPC at state ``x``::

    min  x_N' P x_N + sum_{i=0}^{N-1} (x_i' Q x_i + u_i' R u_i)
    s.t. x_{i+1} = A x_i + B u_i,  x_0 = x,
         u_min <= u_i <= u_max   (i = 0..N-1),
         x_min <= x_i <= x_max   (i = 1..N)

Condensed QP, in *our* convention (the paper's F is the transpose of ours)::

    min_u  u' H u + 2 (F x)' u   s.t.   G u <= S_u x + w

with ``H = Γ' Q̄ Γ + R̄`` and ``F = Γ' Q̄ Φ``.  Rows of ``G`` that are
identically zero constrain ``x`` alone; they are kept in the QP for
feasibility checks and dropped from the network.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._util import check_choice
from ._util import check_shape as _check_shape
from ._util import readonly as _readonly
from .errors import DimensionError, InputError

__all__ = ["MPCProblem", "QP", "condense", "as_qp", "DISCRETISATIONS"]

# ``from_statespace(method=)``: the methods of ``control.sample_system`` that need no
# further parameter ('gbt' needs alpha).
DISCRETISATIONS = ("zoh", "foh", "impulse", "tustin", "bilinear", "euler", "backward_diff")


# --------------------------------------------------------------------------
# validation helpers (shared by every entry point)
# --------------------------------------------------------------------------

def _matrix(value, name, *, ndim=2, allow_inf=False, column=False):
    """Convert ``value`` to a float array, naming ``name`` in every error.

    A scalar is read as a 1x1 matrix; a 1-D list as a row (or, with
    ``column=True``, a column: ``B = [0, 1]`` is a single-input B).
    """
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be numeric (found a non-numeric entry)") from None
    if ndim == 2 and arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if ndim == 2 and arr.ndim == 1:
        arr = arr.reshape(-1, 1) if column else arr.reshape(1, -1)
    if ndim == 1 and arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != ndim:
        raise DimensionError(f"{name} must be {ndim}-D, found shape {arr.shape}")
    if np.isnan(arr).any():
        raise InputError(f"{name} contains NaN")
    if not allow_inf and not np.isfinite(arr).all():
        raise InputError(f"{name} contains inf; it must be finite")
    return arr


def _symmetric(M, name, *, definite):
    """Check symmetry (scaled tolerance) and definiteness; return symmetric part."""
    scale = max(1.0, np.abs(M).max())
    if np.abs(M - M.T).max() > 1e-9 * scale:
        raise InputError(f"{name} must be symmetric")
    M = 0.5 * (M + M.T)
    eig = np.linalg.eigvalsh(M)
    if definite == "pd" and eig.min() <= 1e-12 * scale:
        raise InputError(f"{name} must be positive definite (smallest eigenvalue {eig.min():.3g})")
    if definite == "psd" and eig.min() < -1e-10 * scale:
        raise InputError(f"{name} must be positive semidefinite (smallest eigenvalue {eig.min():.3g})")
    return M


def _bound(value, size, name, default):
    """Bounds may be omitted, scalar, or per component with +-inf allowed."""
    if value is None:
        return np.full(size, default)
    arr = _matrix(value, name, ndim=1, allow_inf=True)
    if arr.size == 1:
        arr = np.full(size, arr[0])
    if arr.shape != (size,):
        raise DimensionError(f"{name} must have {size} entries, found {arr.size}")
    return arr


# --------------------------------------------------------------------------
# the condensed QP
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class QP:
    """Condensed MPC quadratic program ``min u'Hu + 2(Fx)'u  s.t.  G u <= S_u x + w``.

    Parameters
    ----------
    H : (Nm, Nm) positive definite
    F : (Nm, n)
    G : (c, Nm)
    S_u : (c, n)
    w : (c,)
    m : int
        Inputs per stage; the first control move is ``u[:m]``.
    labels : tuple of str
        A human name for each row ("u[0][0] <= 10", "x[3][1] >= -5").
    """

    H: np.ndarray
    F: np.ndarray
    G: np.ndarray
    S_u: np.ndarray
    w: np.ndarray
    m: int
    labels: tuple = field(default=())

    def __post_init__(self):
        if not self.labels:
            object.__setattr__(self, "labels", tuple(f"row {i}" for i in range(self.G.shape[0])))
        _readonly(self.H, self.F, self.G, self.S_u, self.w)

    @property
    def n(self) -> int:
        """State dimension."""
        return self.F.shape[1]

    @property
    def nu(self) -> int:
        """Number of decision variables (N m)."""
        return self.H.shape[0]

    @property
    def network_rows(self) -> np.ndarray:
        """Indices of rows that depend on u (the others decide feasibility only).

        A row is dropped only when it is identically zero: a row with tiny
        entries (rounding in ``A^k B``) still constrains ``u``, and the
        run-time certificates check exactly the rows they were built from.
        """
        return np.flatnonzero(np.any(self.G != 0, axis=1))

    @property
    def state_only_rows(self) -> np.ndarray:
        """Indices of rows of G that are identically zero."""
        keep = set(self.network_rows.tolist())
        return np.array([i for i in range(self.G.shape[0]) if i not in keep], dtype=int)

    def to_dict(self) -> dict:
        """Plain-list form with the keys of ``lurie-cert condense --json``."""
        return {
            "H": self.H.tolist(),
            "F": self.F.tolist(),
            "G": self.G.tolist(),
            "S_u": self.S_u.tolist(),
            "w": self.w.tolist(),
        }

    @classmethod
    def from_arrays(cls, H, F, G, S_u, w, *, m=None, labels=()) -> QP:
        """Validate raw QP data, as given by a user, in our convention."""
        H = _matrix(H, "H")
        nu = H.shape[0]
        if H.shape != (nu, nu):
            raise DimensionError(f"H must be square, found {H.shape}")
        H = _symmetric(H, "H", definite="pd")
        F = _matrix(F, "F")
        if F.shape[0] != nu:
            raise DimensionError(f"F must have {nu} rows (the size of H), found {F.shape[0]}")
        n = F.shape[1]
        G = _matrix(G, "G")
        if G.shape[1] != nu:
            raise DimensionError(f"G must have {nu} columns (the size of H), found {G.shape[1]}")
        c = G.shape[0]
        S_u = _matrix(S_u, "S_u")
        _check_shape(S_u, (c, n), "S_u")
        w = _matrix(w, "w", ndim=1)
        if w.shape != (c,):
            raise DimensionError(f"w must have {c} entries (the rows of G), found {w.size}")
        m = nu if m is None else int(m)
        if m < 1 or nu % m:
            raise InputError(f"m = {m} must divide the number of decision variables {nu}")
        return cls(H, F, G, S_u, w, m, tuple(labels))


# --------------------------------------------------------------------------
# the MPC problem
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class MPCProblem:
    """Linear-quadratic MPC problem (docs/design-notes.md §1).

    Use :meth:`from_arrays` (or :func:`lurie_cert.io.load_problem`) to build
    one; the constructor itself does not validate.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    N: int
    u_min: np.ndarray
    u_max: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray

    def __post_init__(self):
        _readonly(self.A, self.B, self.Q, self.R, self.P,
                  self.u_min, self.u_max, self.x_min, self.x_max)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @classmethod
    def from_arrays(cls, A, B, Q, R, *, N, P=None, u_min=None, u_max=None,
                    x_min=None, x_max=None) -> MPCProblem:
        """Validate and build an MPC problem; ``P`` defaults to the DARE solution."""
        A = _matrix(A, "A")
        if A.shape[0] != A.shape[1]:
            raise DimensionError(f"A must be square, found shape {A.shape}")
        n = A.shape[0]
        B = _matrix(B, "B", column=True)
        if B.shape[0] != n:
            raise DimensionError(f"B must have {n} rows (the size of A), found shape {B.shape}")
        m = B.shape[1]
        Q = _matrix(Q, "Q")
        _check_shape(Q, (n, n), "Q")
        Q = _symmetric(Q, "Q", definite="psd")
        R = _matrix(R, "R")
        _check_shape(R, (m, m), "R")
        R = _symmetric(R, "R", definite="pd")
        if (isinstance(N, bool) or not isinstance(N, (int, np.integer, float))
                or not np.isfinite(N) or float(N) != int(N)):
            raise InputError(f"N must be an integer, found {N!r}")
        N = int(N)
        if N < 1:
            raise InputError(f"N must be at least 1, found {N}")
        if P is None:
            import scipy.linalg  # imported here: the CLI's network path never needs it

            try:
                P = scipy.linalg.solve_discrete_are(A, B, Q, R)
            except (np.linalg.LinAlgError, ValueError) as exc:
                raise InputError(f"P was not given and the DARE has no stabilising solution ({exc})") from None
            P = 0.5 * (P + P.T)
        else:
            P = _matrix(P, "P")
            _check_shape(P, (n, n), "P")
            P = _symmetric(P, "P", definite="psd")
        u_min = _bound(u_min, m, "u_min", -np.inf)
        u_max = _bound(u_max, m, "u_max", np.inf)
        x_min = _bound(x_min, n, "x_min", -np.inf)
        x_max = _bound(x_max, n, "x_max", np.inf)
        for lo, hi, nm in ((u_min, u_max, "u"), (x_min, x_max, "x")):
            bad = np.flatnonzero(lo > hi)
            if bad.size:
                i = bad[0]
                raise InputError(f"{nm}_min[{i}] = {lo[i]:g} > {nm}_max[{i}] = {hi[i]:g}: contradictory bounds")
            if np.isposinf(lo).any() or np.isneginf(hi).any():
                raise InputError(f"{nm}_min cannot be +inf and {nm}_max cannot be -inf")
        return cls(A, B, Q, R, P, N, u_min, u_max, x_min, x_max)

    @classmethod
    def from_statespace(cls, sys, Q, R, *, N, dt=None, method="zoh", **kwargs) -> MPCProblem:
        """Build from a python-control system: ``StateSpace`` or ``TransferFunction``.

        A ``TransferFunction`` is converted to a state-space realisation
        (``control.tf2ss``; its states are that realisation's, so give ``Q``
        and the state bounds in them).  A continuous-time system is refused
        unless ``dt`` is given; it is then discretised with
        ``control.sample_system(sys, dt, method=method)`` (``"zoh"``, the
        default, or ``"foh"``, ``"tustin"``, ``"euler"``, ``"backward_diff"``,
        ...).  The feedthrough ``D`` does not enter ``x+ = A x + B u``.
        Other keywords are those of :meth:`from_arrays`.
        """
        try:
            import control
        except ImportError:  # pragma: no cover - control is a dependency
            raise InputError("python-control is needed: pip install control") from None
        if isinstance(sys, control.TransferFunction):
            sys = control.tf2ss(sys)
        if not isinstance(sys, control.StateSpace):
            raise InputError(f"expected a python-control StateSpace or TransferFunction, found {type(sys).__name__}")
        if not control.isdtime(sys, strict=True):
            check_choice(method, DISCRETISATIONS, "method")
            if dt is None:
                raise InputError("the system is continuous-time; give dt (the sampling time) to discretise it, "
                                 "e.g. from_statespace(sys, Q, R, N=10, dt=0.05, method='zoh')")
            if not (isinstance(dt, (int, float, np.floating)) and np.isfinite(dt) and dt > 0):
                raise InputError(f"dt must be a positive sampling time, found {dt!r}")
            try:
                sys = control.sample_system(sys, float(dt), method=method)
            except (ValueError, TypeError, NotImplementedError) as exc:
                raise InputError(f"cannot discretise with method {method!r}: {exc}") from None
        elif dt is not None and not np.isclose(float(dt), float(sys.dt)):
            raise InputError(f"the system is already discrete with dt = {sys.dt}; dt = {dt} contradicts it")
        return cls.from_arrays(np.asarray(sys.A), np.asarray(sys.B), Q, R, N=N, **kwargs)

    def prediction_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (Φ, Γ): stacked predictions x_1..x_N = Φ x + Γ u."""
        A, B, N, n, m = self.A, self.B, self.N, self.n, self.m
        Phi = np.zeros((N * n, n))
        Gam = np.zeros((N * n, N * m))
        powers = [np.eye(n)]
        for _ in range(N):
            powers.append(A @ powers[-1])
        for i in range(1, N + 1):
            Phi[(i - 1) * n:i * n] = powers[i]
            for j in range(i):
                Gam[(i - 1) * n:i * n, j * m:(j + 1) * m] = powers[i - 1 - j] @ B
        return Phi, Gam


def condense(problem) -> QP:
    """Condense an :class:`MPCProblem` into a :class:`QP` (docs/design-notes.md §1).

    Rows are ordered stage by stage: for each stage the input rows
    (upper then lower, per component), then the predicted-state rows of the
    same stage.  Infinite bounds produce no row.
    """
    p = problem
    n, m, N = p.n, p.m, p.N
    Phi, Gam = p.prediction_matrices()
    Qbar = np.zeros((N * n, N * n))  # blkdiag(Q, ..., Q, P), in numpy: the deployment path needs no scipy
    for i in range(N):
        Qbar[i * n:(i + 1) * n, i * n:(i + 1) * n] = p.Q if i < N - 1 else p.P
    Rbar = np.kron(np.eye(N), p.R)
    H = Gam.T @ Qbar @ Gam + Rbar
    H = 0.5 * (H + H.T)
    F = Gam.T @ Qbar @ Phi

    G_rows, S_rows, w_rows, labels = [], [], [], []

    def add(g, s, wv, label):
        G_rows.append(g)
        S_rows.append(s)
        w_rows.append(wv)
        labels.append(label)

    for i in range(N):
        for k in range(m):
            e = np.zeros(N * m)
            e[i * m + k] = 1.0
            if np.isfinite(p.u_max[k]):
                add(e, np.zeros(n), p.u_max[k], f"u[{i}][{k}] <= {p.u_max[k]:g}")
            if np.isfinite(p.u_min[k]):
                add(-e, np.zeros(n), -p.u_min[k], f"u[{i}][{k}] >= {p.u_min[k]:g}")
        # predicted state x_{i+1} = Phi_i x + Gam_i u
        for k in range(n):
            r = i * n + k
            if np.isfinite(p.x_max[k]):
                add(Gam[r], -Phi[r], p.x_max[k], f"x[{i + 1}][{k}] <= {p.x_max[k]:g}")
            if np.isfinite(p.x_min[k]):
                add(-Gam[r], Phi[r], -p.x_min[k], f"x[{i + 1}][{k}] >= {p.x_min[k]:g}")

    c = len(G_rows)
    G = np.array(G_rows).reshape(c, N * m)
    S_u = np.array(S_rows).reshape(c, n)
    w = np.array(w_rows, dtype=float).reshape(c)
    return QP(H, F, G, S_u, w, m, tuple(labels))


def as_qp(obj) -> QP:
    """Return the :class:`QP` of an :class:`MPCProblem` or a :class:`QP`."""
    if isinstance(obj, QP):
        return obj
    if isinstance(obj, MPCProblem):
        return condense(obj)
    raise InputError(f"expected an MPCProblem or a QP, found {type(obj).__name__}")


def _simple_bound_rows(qp):
    """Rows ``±u_k <= w`` (one entry ±1, no state term): the input bounds."""
    G, S = np.asarray(qp.G), np.asarray(qp.S_u)
    single = (np.count_nonzero(G, axis=1) == 1) & np.all((G == 0) | (np.abs(G) == 1), axis=1)
    return single & ~np.any(S != 0, axis=1)


def soften(problem, weight) -> tuple[QP, int]:
    """The QP with its state (and other general) bounds made soft, with quadratic penalties.

    Every bound ``lo <= g u <= hi`` that is not a simple input bound becomes
    ``lo <= g u + s <= hi`` with its own free slack ``s``, penalised by
    ``weight * s²`` in the cost (docs/design-notes.md §8).  The decision variables
    are ``(u, s)``: each softened bound brings one unit and one variable, so
    the network has no more units than variables and a global certificate
    can exist.  A slack that is not bounded (rather than ``s >= 0``) keeps
    the two sides of a bound in one unit.  The first move is still
    ``u[:m]``.  Returns ``(qp, n_soft)``.
    """
    weight = float(weight)
    if not (np.isfinite(weight) and weight > 0):
        raise InputError(f"the soft-constraint weight must be positive and finite, found {weight}")
    qp = as_qp(problem)
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    nu = qp.nu
    soft = ~_simple_bound_rows(qp) & np.any(G != 0, axis=1)
    rows = np.flatnonzero(soft)
    # pair the two sides of each bound (g and -c g): one slack per bound
    dirs = G[rows] / np.linalg.norm(G[rows], axis=1, keepdims=True) if rows.size else G[rows]
    slack_of: dict[int, tuple[int, float]] = {}
    k = 0
    for i, r in enumerate(rows):
        if int(r) in slack_of:
            continue
        slack_of[int(r)] = (k, 1.0)
        for j in range(i + 1, rows.size):
            if int(rows[j]) not in slack_of and np.abs(dirs[i] + dirs[j]).max() <= 1e-10:
                c = np.linalg.norm(G[rows[j]]) / np.linalg.norm(G[r])
                slack_of[int(rows[j])] = (k, -float(c))
                break
        k += 1
    Gs = np.zeros((G.shape[0], k))
    for r, (j, c) in slack_of.items():
        Gs[r, j] = c
    H = np.zeros((nu + k, nu + k))
    H[:nu, :nu] = qp.H
    H[nu:, nu:] = weight * np.eye(k)
    F = np.vstack([np.asarray(qp.F), np.zeros((k, qp.n))])
    labels = tuple(lab + (f" (soft, weight {weight:g})" if soft[i] else "") for i, lab in enumerate(qp.labels))
    return QP(H, F, np.hstack([G, Gs]), S.copy(), w.copy(), qp.m, labels), k
