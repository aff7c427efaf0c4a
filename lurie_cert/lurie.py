"""Discrete-time Lurie systems with slope-restricted diagonal nonlinearities.

A Lurie system is the feedback interconnection

.. math::

    x_{k+1} = A x_k + B u_k, \\qquad y_k = C x_k + D u_k, \\qquad
    u_k = \\varphi(y_k),

where :math:`\\varphi(y) = (\\varphi_1(y_1), \\dots, \\varphi_p(y_p))` acts
channel by channel.  Each channel is a *different* scalar function whose
slope lies in ``[m, L]``:

.. math::

    m \\le \\frac{\\varphi_i(a) - \\varphi_i(b)}{a - b} \\le L
    \\qquad (a \\ne b).

The functions need not be odd.  The same ``(m, L)`` holds on every channel.

The unrolled MPC network with acceleration gain ``K`` has the error dynamics
``e+ = K e + (I - K) D phi~(e)`` with ``phi~`` slope-restricted in ``[0, 1]``
(docs/design-notes.md §1); :meth:`LurieSystem.from_network_error` builds it.
The first-order methods of Lessard, Recht & Packard (SIAM J. Optim. 2016,
section 2) on a scalar strongly convex ``f`` with ``m I <= f'' <= L I`` are
Lurie systems with ``phi = f'`` and one channel (``p = 1``):
:meth:`LurieSystem.gradient_descent`, :meth:`LurieSystem.nesterov`,
:meth:`LurieSystem.heavy_ball`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ._util import check_shape as _check_shape
from .errors import DimensionError, InputError

__all__ = ["LurieSystem"]


def _as_matrix(value, name):
    """Convert ``value`` to a finite 2-D float array or raise naming ``name``."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: not a numeric matrix ({exc})") from None
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise DimensionError(f"{name}: expected a 2-D matrix, found an array with {arr.ndim} dimensions")
    if arr.size and not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: has non-finite entries (nan or inf)")
    return arr


def _slope_iv(slope):
    try:
        m, L = (float(s) for s in slope)
    except (TypeError, ValueError):
        raise InputError(f"slope: expected a pair (m, L) of numbers, found {slope!r}") from None
    if not (math.isfinite(m) and math.isfinite(L)):
        raise InputError(f"slope: m and L must be finite, found ({m}, {L})")
    if not m < L:
        raise InputError(
            f"slope: need m < L, found m = {m}, L = {L} (for m == L the system is linear: "
            "use the spectral radius of A + m B (I - m D)^-1 C)"
        )
    return m, L


def _well_posedness(D, m, L):
    """Decide how ``y = C x + D phi(y)`` is solved, or raise :class:`InputError`.

    Returns ``"none"`` (D = 0), ``"explicit"`` (D strictly lower triangular:
    forward substitution) or ``"contraction"``.  The contraction test is a loop
    transformation: write ``phi(y) = c y + r psi(y)`` with ``c = (m+L)/2``,
    ``r = (L-m)/2`` and ``psi`` 1-Lipschitz in every channel.  Then
    ``y = (I - cD)^-1 (C x + r D psi(y))``, a contraction in the 2-norm when
    ``r ||(I - cD)^-1 D||_2 < 1`` (Banach), so the output is unique for every
    ``x`` and every admissible ``phi``.  For one channel the test is exact: it
    says ``1 - d s != 0`` for every slope ``s`` in ``[m, L]``.
    """
    if not np.any(D):
        return "none"
    if not np.any(np.triu(D)):
        return "explicit"
    c, r = 0.5 * (m + L), 0.5 * (L - m)
    M = np.eye(D.shape[0]) - c * D
    sv = np.linalg.svd(M, compute_uv=False)
    if sv[-1] <= 1e-12 * max(1.0, sv[0]):
        raise InputError(
            f"D: I - {c:g} D is singular, so y = C x + D phi(y) is not well posed for slopes in [{m:g}, {L:g}]"
        )
    gain = r * np.linalg.norm(np.linalg.solve(M, D), 2)
    if gain >= 1.0:
        raise InputError(
            "D: cannot show that y = C x + D phi(y) has a unique solution for every slope-restricted phi "
            f"in [{m:g}, {L:g}]: need r ||(I - c D)^-1 D||_2 < 1 with c = {c:g}, r = {r:g}, found {gain:.4g} "
            "(a strictly lower-triangular D is also accepted)"
        )
    return "contraction"


def _lurie_iv(A, B, C, D, slope):
    """Validate and canonicalise the data of a Lurie system.

    Returns read-only float arrays ``A, B, C, D`` (``D`` is a zero matrix when
    not given), the slope pair and the way the output equation is solved.
    """
    A = _as_matrix(A, "A")
    if A.shape[0] != A.shape[1]:
        raise DimensionError(f"A: must be square, found {A.shape[0]}x{A.shape[1]}")
    n = A.shape[0]
    if n == 0:
        raise DimensionError("A: the system needs at least one state")
    B = _as_matrix(B, "B")
    if B.shape[0] != n:
        raise DimensionError(f"B: expected {n} rows (one per state), found {B.shape[0]}")
    p = B.shape[1]
    if p == 0:
        raise DimensionError("B: the system needs at least one nonlinear channel")
    C = _as_matrix(C, "C")
    _check_shape(C, (p, n), "C")
    if D is None:
        D = np.zeros((p, p))
    else:
        D = _as_matrix(D, "D")
        if D.size == 1 and p > 1 and D[0, 0] == 0.0:
            D = np.zeros((p, p))
        _check_shape(D, (p, p), "D")
    m, L = _slope_iv(slope)
    mode = _well_posedness(D, m, L)
    for arr in (A, B, C, D):
        arr.setflags(write=False)
    return A, B, C, D, (m, L), mode


@dataclass(frozen=True)
class LurieSystem:
    """A discrete-time Lurie system ``x+ = A x + B phi(y)``, ``y = C x + D phi(y)``.

    Parameters
    ----------
    A : (n, n) array_like
        State matrix.
    B : (n, p) array_like
        Input matrix of the ``p`` nonlinear channels.
    C : (p, n) array_like
        Output matrix.
    D : (p, p) array_like or None, optional
        Feedthrough.  ``None`` means zero.  A nonzero ``D`` must make the
        output equation well posed for every admissible ``phi`` (see Notes).
    slope : tuple of float, optional
        ``(m, L)`` with ``m < L``: every channel is slope-restricted in
        ``[m, L]``.  Default ``(0, 1)``.
    name : str, optional
        A label used in summaries.

    Raises
    ------
    DimensionError
        If a matrix has the wrong shape; the message names it.
    InputError
        If an entry is not finite, ``m >= L``, or the output equation is not
        shown well posed.

    Notes
    -----
    Well-posedness with ``D != 0`` is accepted when ``D`` is strictly lower
    triangular (the channels can be evaluated in order) or when, with
    ``c = (m+L)/2`` and ``r = (L-m)/2``, ``r ||(I - cD)^-1 D||_2 < 1``: then
    ``y = (I - cD)^-1 (C x + r D psi(y))`` with ``psi = (phi - c y)/r``
    1-Lipschitz is a contraction.  The arrays are stored read-only.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray | None = None
    slope: tuple = (0.0, 1.0)
    name: str = ""
    _mode: str = field(default="none", init=False, repr=False, compare=False)

    def __post_init__(self):
        A, B, C, D, slope, mode = _lurie_iv(self.A, self.B, self.C, self.D, self.slope)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "slope", slope)
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "_mode", mode)

    # ------------------------------------------------------------------ shape
    @property
    def n_states(self) -> int:
        """Number of states ``n``."""
        return self.A.shape[0]

    @property
    def n_channels(self) -> int:
        """Number of nonlinear channels ``p``."""
        return self.B.shape[1]

    @property
    def has_feedthrough(self) -> bool:
        """True when ``D`` is not zero."""
        return self._mode != "none"

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_network_error(cls, K, D, *, name="network error") -> LurieSystem:
        """Error dynamics of an unrolled network, ``e+ = K e + (I - K) D phi~(e)``.

        Parameters
        ----------
        K : (p, p) array_like
            Acceleration (unrolling) gain; scalar ``0`` means ``K = 0``.
        D : (p, p) array_like
            Weight of the implicit network ``y = D relu(y) + zeta``.
        name : str, optional
            Label.

        Returns
        -------
        LurieSystem
            ``A = K``, ``B = (I - K) D``, ``C = I``, no feedthrough, slope
            ``[0, 1]`` (docs/design-notes.md §1).
        """
        D = _as_matrix(D, "D")
        if D.shape[0] != D.shape[1]:
            raise DimensionError(f"D: must be square, found {D.shape[0]}x{D.shape[1]}")
        p = D.shape[0]
        K = _as_matrix(K, "K")
        if K.shape == (1, 1) and p > 1:
            K = K[0, 0] * np.eye(p)
        _check_shape(K, (p, p), "K")
        return cls(K, (np.eye(p) - K) @ D, np.eye(p), None, (0.0, 1.0), name)

    @classmethod
    def gradient_descent(cls, m, L, *, alpha=None) -> LurieSystem:
        """Gradient method ``x+ = x - alpha f'(x)`` on ``f`` with ``m <= f'' <= L``.

        Parameters
        ----------
        m, L : float
            Strong convexity and smoothness, ``0 < m < L``.
        alpha : float, optional
            Step; default ``2 / (L + m)``, whose worst-case rate is
            ``(kappa - 1)/(kappa + 1)`` with ``kappa = L/m`` (Lessard et al.
            2016, section 4.4).

        Returns
        -------
        LurieSystem
        """
        m, L = _method_slope(m, L)
        alpha = 2.0 / (L + m) if alpha is None else _positive(alpha, "alpha")
        return cls([[1.0]], [[-alpha]], [[1.0]], None, (m, L), f"gradient (alpha={alpha:.4g})")  # type: ignore[arg-type]  # array_like

    @classmethod
    def nesterov(cls, m, L, *, alpha=None, beta=None) -> LurieSystem:
        """Nesterov's accelerated method for strongly convex ``f``.

        ``x_{k+1} = y_k - alpha f'(y_k)``, ``y_k = x_k + beta (x_k - x_{k-1})``,
        with state ``(x_k, x_{k-1})`` (Lessard et al. 2016, eq. (2.3) and
        section 4.5).

        Parameters
        ----------
        m, L : float
            ``0 < m < L``.
        alpha : float, optional
            Default ``1/L``.
        beta : float, optional
            Default ``(sqrt(L) - sqrt(m)) / (sqrt(L) + sqrt(m))``.

        Returns
        -------
        LurieSystem
        """
        m, L = _method_slope(m, L)
        alpha = 1.0 / L if alpha is None else _positive(alpha, "alpha")
        if beta is None:
            beta = (math.sqrt(L) - math.sqrt(m)) / (math.sqrt(L) + math.sqrt(m))
        beta = float(beta)
        A = [[1.0 + beta, -beta], [1.0, 0.0]]
        return cls(A, [[-alpha], [0.0]], [[1.0 + beta, -beta]], None, (m, L),  # type: ignore[arg-type]  # array_like
                   f"nesterov (alpha={alpha:.4g}, beta={beta:.4g})")

    @classmethod
    def heavy_ball(cls, m, L, *, alpha=None, beta=None) -> LurieSystem:
        """Polyak's heavy-ball method ``x+ = x - alpha f'(x) + beta (x - x_prev)``.

        State ``(x_k, x_{k-1})``, output ``x_k`` (Lessard et al. 2016,
        eq. (2.2)).

        Parameters
        ----------
        m, L : float
            ``0 < m < L``.
        alpha : float, optional
            Default ``4 / (sqrt(L) + sqrt(m))^2`` (the tuning that is optimal
            on quadratics).
        beta : float, optional
            Default ``((sqrt(L) - sqrt(m)) / (sqrt(L) + sqrt(m)))^2``.

        Returns
        -------
        LurieSystem
        """
        m, L = _method_slope(m, L)
        sL, sm = math.sqrt(L), math.sqrt(m)
        alpha = 4.0 / (sL + sm) ** 2 if alpha is None else _positive(alpha, "alpha")
        beta = ((sL - sm) / (sL + sm)) ** 2 if beta is None else float(beta)
        A = [[1.0 + beta, -beta], [1.0, 0.0]]
        return cls(A, [[-alpha], [0.0]], [[1.0, 0.0]], None, (m, L),  # type: ignore[arg-type]  # array_like
                   f"heavy-ball (alpha={alpha:.4g}, beta={beta:.4g})")

    @classmethod
    def from_toml_table(cls, table) -> LurieSystem:
        """Build a system from the ``[lurie]`` table of a TOML file.

        Parameters
        ----------
        table : dict
            Keys ``A``, ``B``, ``C`` (nested lists), optional ``D`` and
            ``slope = [m, L]`` (default ``[0, 1]``), optional ``name``.

        Returns
        -------
        LurieSystem

        Raises
        ------
        InputError
            On a missing or unknown key (named in the message).
        """
        if not isinstance(table, dict):
            raise InputError(f"[lurie]: expected a table, found {type(table).__name__}")
        allowed = {"A", "B", "C", "D", "slope", "name"}
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise InputError(f"[lurie]: unknown key(s) {', '.join(unknown)}; allowed: A, B, C, D, slope, name")
        missing = [k for k in ("A", "B", "C") if k not in table]
        if missing:
            raise InputError(f"[lurie]: missing key(s) {', '.join(missing)}")
        return cls(table["A"], table["B"], table["C"], table.get("D"),
                   tuple(table.get("slope", (0.0, 1.0))), table.get("name", ""))

    # -------------------------------------------------------------- evaluation
    def gain_system(self, s) -> np.ndarray:
        """State matrix with ``phi`` replaced by the diagonal gain ``diag(s)``.

        Parameters
        ----------
        s : (p,) array_like
            Gains, each in ``[m, L]`` for the result to lie in the class.

        Returns
        -------
        ndarray
            ``A + B S (I - D S)^-1 C``.
        """
        s = np.asarray(s, dtype=float).reshape(-1)
        if s.shape != (self.n_channels,):
            raise DimensionError(f"s: expected {self.n_channels} gains, found {s.size}")
        if self._mode == "none":
            return self.A + (self.B * s) @ self.C
        S = np.diag(s)
        return self.A + self.B @ S @ np.linalg.solve(np.eye(self.n_channels) - self.D @ S, self.C)

    def output(self, x, phi, *, tol=1e-13, max_iter=10_000) -> tuple[np.ndarray, np.ndarray]:
        """Solve ``y = C x + D phi(y)`` and return ``(y, phi(y))``.

        Parameters
        ----------
        x : (n,) array_like
            State.
        phi : callable
            Maps a ``(p,)`` array to a ``(p,)`` array, channel by channel.
        tol, max_iter : float, int, optional
            Stopping rule of the contraction iteration (only with a full
            ``D``).

        Returns
        -------
        y, u : ndarray
        """
        x = np.asarray(x, dtype=float)
        cx = self.C @ x
        if self._mode == "none":
            return cx, np.asarray(phi(cx), dtype=float)
        p = self.n_channels
        if self._mode == "explicit":
            # Strictly lower-triangular D: channel i only needs u_0..u_{i-1}.
            y = cx.copy()
            u = np.zeros(p)
            for i in range(p):
                y[i] = cx[i] + self.D[i, :i] @ u[:i]
                u[i] = np.asarray(phi(y), dtype=float)[i]
            return y, u
        m, L = self.slope
        c, r = 0.5 * (m + L), 0.5 * (L - m)
        M = np.eye(p) - c * self.D
        y = np.linalg.solve(M, cx)
        for _ in range(max_iter):
            psi = (np.asarray(phi(y), dtype=float) - c * y) / r
            y_new = np.linalg.solve(M, cx + r * (self.D @ psi))
            if np.max(np.abs(y_new - y)) <= tol * (1.0 + np.max(np.abs(y_new))):
                y = y_new
                break
            y = y_new
        return y, np.asarray(phi(y), dtype=float)

    def step(self, x, phi) -> np.ndarray:
        """One step ``x+ = A x + B phi(y)``.

        Parameters
        ----------
        x : (n,) array_like
        phi : callable

        Returns
        -------
        ndarray
        """
        _, u = self.output(x, phi)
        return self.A @ np.asarray(x, dtype=float) + self.B @ u

    def simulate(self, x0, phi, n_steps) -> np.ndarray:
        """Trajectory ``x_0, ..., x_N`` from ``x0``.

        Parameters
        ----------
        x0 : (n,) array_like
        phi : callable
        n_steps : int

        Returns
        -------
        (n_steps + 1, n) ndarray
        """
        x = np.asarray(x0, dtype=float).reshape(-1)
        if x.shape != (self.n_states,):
            raise DimensionError(f"x0: expected {self.n_states} entries, found {x.size}")
        out = np.empty((int(n_steps) + 1, self.n_states))
        out[0] = x
        for k in range(int(n_steps)):
            x = self.step(x, phi)
            out[k + 1] = x
        return out

    def to_json(self) -> dict:
        """Plain-dict form (lists, JSON-safe)."""
        return {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(),
                "D": self.D.tolist(), "slope": list(self.slope), "name": self.name}


def _method_slope(m, L):
    m, L = _slope_iv((m, L))
    if m <= 0:
        raise InputError(f"m: the optimisation methods need strong convexity m > 0, found {m}")
    return m, L


def _positive(v, name):
    v = float(v)
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{name}: must be a positive number, found {v}")
    return v
