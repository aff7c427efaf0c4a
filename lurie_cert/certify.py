"""Convergence-rate certificates for Lurie systems, verified in numpy.

:func:`certify_rate` bisects on the rate ``rho`` of the dissipation
inequality of :mod:`lurie_cert.multipliers` and returns the best rate whose
certificate passed an independent numpy check:

* the solver status is ``optimal`` (``optimal_inaccurate`` is a failure,
  and so is a CVXPY ``SolverError``: the one status policy of the package,
  ``lurie_cert._sdp.accepted``);
* the coefficients are projected onto the exact multiplier set (``T >= 0``,
  ``h >= 0``, the Zames-Falb sum condition) and the check runs on exactly
  these numbers;
* ``P`` is positive definite and the left side ``Q`` of (LMI) is negative
  definite, both with a stated relative margin:
  ``lambda_max(Q) <= -margin * scale`` and
  ``lambda_min(P) >= margin * ||P||``.

A point that fails the check is "not certified at this rho".  The solver is
never switched silently: ``solver="auto"`` picks Clarabel for small problems
and, for large ones, the KYP/Riccati path of :mod:`lurie_cert.kyp` (or SCS
for systems with feedthrough), and the result says which ran.  The KYP path
produces the same ``(P, coefficients)`` and goes through the same check and
the same bisection (``lurie_cert._sdp.bisect``).

:func:`vertex_lower_bound` gives the matching lower bound: linear gains
``phi(y) = S y`` with ``S`` diagonal in ``[m, L]`` are in the class, so the
worst-case rate is at least ``max_S rho(A + B S (I - D S)^-1 C)``
(docs/design-notes.md §5).  It is reported beside every rate.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from . import _sdp
from ._util import check_choice, jsonable, readonly
from .errors import InputError
from .lurie import LurieSystem
from .multipliers import (
    Multiplier,
    MultiplierVariables,
    augment,
    lmi_expression,
    multiplier_maps,
)
from .multipliers import verify_point as _verify

__all__ = [
    "Certificate",
    "certify_rate",
    "vertex_lower_bound",
    "simulated_worst_rate",
    "random_slope_nonlinearity",
]

#: ``solver=`` of :func:`certify_rate`: two SDP solvers and the KYP/Riccati path.
_CERTIFY_SOLVERS = ("auto", "clarabel", "scs", "riccati")


def _readonly(a):
    # a read-only float copy: results never freeze (or alias) the caller's arrays
    return readonly(np.array(a, dtype=float))


@dataclass(frozen=True)
class Certificate:
    """Result of :func:`certify_rate`.

    Attributes
    ----------
    certified : bool
        True when a verified certificate with ``rate < 1`` was found.
    rate : float or None
        Best verified rate ``rho`` (None if none).
    lower_bound : float
        Vertex lower bound on the worst-case rate of the slope class.
    multiplier : dict
        ``kind``, ``order``, ``effective_order`` (the number of lags of the
        certificate returned; smaller when more lags did not improve the
        rate) and ``coefficients`` (``T``; for Zames-Falb also ``h0``,
        ``causal`` and ``anticausal`` lag weights per channel, padded with
        zeros to ``order``).
    lyapunov : ndarray or None
        ``P`` on the augmented state ``(x, psi)`` of ``effective_order``
        (read-only); ``psi`` stacks ``p_{k-1..k-l}`` then ``q_{k-1..k-l}``
        with ``p = L y - u`` and ``q = u - m y``.
    margins : dict
        Verified margins: ``lmi = -lambda_max(Q)/scale``,
        ``lyapunov = lambda_min(P)/||P||``, ``multiplier`` (smallest
        coefficient / Zames-Falb slack), and the ``required`` margin.
    solver : dict
        ``name``, ``status`` (of the accepted solve), ``solve_time`` (s,
        summed), ``n_solves``.
    reason : str or None
        Why not certified (None if certified).
    incremental : bool
        True for circle certificates: ``||x_k - x'_k||_P <= rho^k ||x_0 - x'_0||_P``
        for any two trajectories.
    bound_constant : float or None
        ``c`` in ``||x_k - x*||_Pxx <= c rho^k ||x_0 - x*||_Pxx`` (filter
        state started at zero); 1 for circle.
    system : LurieSystem or None
        The certified system.
    notes : tuple of str
        Remarks (e.g. that Zames-Falb did not improve on the circle).
    """

    certified: bool
    rate: float | None
    lower_bound: float
    multiplier: dict
    lyapunov: np.ndarray | None
    margins: dict
    solver: dict
    reason: str | None
    incremental: bool = False
    bound_constant: float | None = None
    system: LurieSystem | None = field(default=None, repr=False, compare=False)
    notes: tuple = ()

    def __post_init__(self) -> None:
        if self.lyapunov is not None:
            object.__setattr__(self, "lyapunov", _readonly(self.lyapunov))
        coeffs = self.multiplier.get("coefficients", {})
        for k, v in list(coeffs.items()):
            if isinstance(v, np.ndarray):
                coeffs[k] = _readonly(v)

    @property
    def status(self) -> str:
        """``"certified"`` or ``"not certified"``."""
        return "certified" if self.certified else "not certified"

    def summary(self) -> str:
        """Human-readable summary (a few lines)."""
        kind = self.multiplier.get("kind", "?")
        order = self.multiplier.get("order", 0)
        mult = kind if kind == "circle" else f"{kind} (order {order})"
        lines = []
        if self.certified:
            lines.append(f"certified rate {self.rate:.6g} with the {mult} multiplier "
                         f"(vertex lower bound {self.lower_bound:.6g}, gap {self.rate - self.lower_bound:.2g})")
            if self.incremental:
                lines.append("incremental: ||x_k - x'_k||_P <= rate^k ||x_0 - x'_0||_P for any two trajectories")
            else:
                lines.append(f"||x_k - x*||_P <= {self.bound_constant:.4g} rate^k ||x_0 - x*||_P "
                             "(filter started at zero; not incremental)")
            lines.append(f"margins: LMI {self.margins.get('lmi', float('nan')):.2e}, "
                         f"P {self.margins.get('lyapunov', float('nan')):.2e} "
                         f"(required {self.margins.get('required', float('nan')):.1e})")
        else:
            lines.append(f"not certified with the {mult} multiplier: {self.reason}")
            lines.append(f"vertex lower bound {self.lower_bound:.6g}")
        s = self.solver
        lines.append(f"solver {s.get('name')}: {s.get('n_solves', 0)} solves, "
                     f"{s.get('solve_time', 0.0):.2f} s, last status {s.get('status')}")
        lines.extend(self.notes)
        return "\n".join(lines)

    def to_json(self) -> dict:
        """Plain dict (lists, not arrays; JSON-safe)."""
        out = {
            "status": self.status,
            "certified": bool(self.certified),
            "rate": self.rate,
            "lower_bound": self.lower_bound,
            "multiplier": self.multiplier,
            "lyapunov": self.lyapunov,
            "margins": self.margins,
            "solver": self.solver,
            "reason": self.reason,
            "incremental": bool(self.incremental),
            "bound_constant": self.bound_constant,
            "notes": list(self.notes),
        }
        out = jsonable(out)
        json.dumps(out)  # fail loudly here, not in the caller
        return out


# --------------------------------------------------------------------------
# Lower bound and simulation


def _vertex_search(system, *, max_exhaustive=16, max_evaluations=600, seed=0):
    """Largest spectral radius over gain vertices ``S in {m, L}^p``.

    Exhaustive for ``p <= max_exhaustive``; beyond, the all-``m`` and all-``L``
    vertices, random vertices and single-flip ascent from the best ones.
    Without feedthrough the ascent is guided: the first-order change of the
    outermost eigenvalues under each flip (left and right eigenvectors) orders
    the flips, so that a few exact evaluations per accepted flip suffice at
    hundreds of channels; with feedthrough flips are tried in random order.
    Returns ``(value, s)``.
    """
    m, L = system.slope
    p = system.n_channels

    def radius(s):
        try:
            return float(np.max(np.abs(np.linalg.eigvals(system.gain_system(s)))))
        except np.linalg.LinAlgError:
            return math.inf

    if p <= max_exhaustive:
        best, best_s = -1.0, None
        for bits in itertools.product((m, L), repeat=p):
            s = np.array(bits)
            r = radius(s)
            if r > best:
                best, best_s = r, s
        return best, best_s
    rng = np.random.default_rng(seed)
    evals = 0
    starts = [np.full(p, m), np.full(p, L)]
    starts += [np.where(rng.random(p) < 0.5, m, L) for _ in range(16 if p <= 100 else 6)]
    scored = []
    for s in starts:
        scored.append((radius(s), s))
        evals += 1
    scored.sort(key=lambda t: -t[0])
    best, best_s = scored[0]

    def flip(s, i):
        t = s.copy()
        t[i] = L if t[i] == m else m
        return t

    def guided_order(s):
        # d lambda = delta_i (w' B e_i)(e_i' C v) / (w' v) for the eigenvalues near the
        # spectral radius (Kato's first-order perturbation of a simple eigenvalue).
        try:
            lam, wl, vr = sla.eig(system.gain_system(s), left=True, right=True)
        except (np.linalg.LinAlgError, ValueError):
            return rng.permutation(p)
        top = np.abs(lam) >= (1.0 - 1e-3) * np.abs(lam).max()
        delta = np.where(s == m, L - m, m - L)
        gain = np.full(p, -np.inf)
        for k in np.flatnonzero(top):
            v, w = vr[:, k], wl[:, k]
            den = w.conj() @ v
            if abs(den) < 1e-300:
                continue
            dl = delta * (w.conj() @ system.B) * (system.C @ v) / den
            unit = np.conj(lam[k]) / max(abs(lam[k]), 1e-300)
            gain = np.maximum(gain, np.real(unit * dl))
        return np.argsort(-gain)

    guided = not system.has_feedthrough
    # One evaluation costs O(p^3): beyond 60 channels the budget shrinks with
    # the cost, and the guided order makes the few evaluations count.
    max_evaluations = max(40, int(max_evaluations * min(1.0, (60.0 / p) ** 3)))
    for r0, s0 in scored[:2]:
        s, r = s0.copy(), r0
        improved = True
        while improved and evals < max_evaluations:
            improved = False
            order = guided_order(s) if guided else rng.permutation(p)
            tries = 0
            for i in order:
                t = flip(s, i)
                rt = radius(t)
                evals += 1
                tries += 1
                if rt > r + 1e-14:
                    s, r, improved = t, rt, True
                    if guided:
                        break  # re-linearise at the new vertex
                if evals >= max_evaluations or (guided and tries >= 8 and p > 100):
                    break
        if r > best:
            best, best_s = r, s
    return best, best_s


def vertex_lower_bound(system, *, max_exhaustive=16, max_evaluations=600, seed=0) -> float:
    """Lower bound on the worst-case rate from linear gains at the slope vertices.

    Parameters
    ----------
    system : LurieSystem
    max_exhaustive : int, optional
        Enumerate all ``2^p`` vertices up to this many channels.
    max_evaluations : int, optional
        Spectral-radius evaluations allowed beyond (random vertices, the
        all-``m`` and all-``L`` vertices, greedy single-flip ascent).
    seed : int, optional
        Seed of the sampling.

    Returns
    -------
    float
        ``max rho(A + B S (I - D S)^-1 C)`` over the vertices searched.  Any
        certified rate is at least this (``phi(y) = S y`` is in the class).
    """
    _system_iv(system)
    return _vertex_search(system, max_exhaustive=max_exhaustive,
                          max_evaluations=max_evaluations, seed=seed)[0]


def random_slope_nonlinearity(n_channels, slope, *, rng, n_pieces=4, scale=1.0,
                               homogeneous=False) -> Callable[[np.ndarray], np.ndarray]:
    """A random diagonal piecewise-linear nonlinearity with slopes in ``[m, L]``.

    Each channel is a different continuous piecewise-linear function with
    ``phi_i(0) = 0``, random breakpoints and random slopes (a third of the
    pieces at ``m`` or ``L`` exactly); it is not odd.

    Parameters
    ----------
    n_channels : int
    slope : (m, L)
    rng : numpy.random.Generator
    n_pieces : int, optional
        Linear pieces per channel.
    scale : float, optional
        Spread of the breakpoints.
    homogeneous : bool, optional
        If True, one breakpoint at 0 (``phi_i(y) = a_i y`` for ``y >= 0`` and
        ``b_i y`` below): scale invariant, so rates can be measured on
        arbitrarily long horizons.

    Returns
    -------
    callable
        ``phi(y) -> (p,) ndarray``.
    """
    m, L = slope

    def pick(k):
        s = rng.uniform(m, L, size=k)
        mask = rng.random(k)
        s[mask < 1 / 6] = m
        s[(mask >= 1 / 6) & (mask < 1 / 3)] = L
        return s

    if homogeneous:
        a = pick(n_channels)
        b = pick(n_channels)
        return lambda y: np.where(np.asarray(y) >= 0, a * y, b * y)
    # Breakpoints t_1 < ... < t_{K-1}; slope s_0 below t_1, s_k on [t_k, t_{k+1}].
    bps, vals, slopes = [], [], []
    for _ in range(n_channels):
        t = np.sort(rng.normal(0.0, scale, size=n_pieces - 1))
        s = pick(n_pieces)
        # Value at breakpoints, pinned so that phi(0) = 0.
        v = np.concatenate([[0.0], np.cumsum(s[1:-1] * np.diff(t))]) if n_pieces > 1 else np.zeros(0)
        if n_pieces > 1:
            k0 = np.searchsorted(t, 0.0)
            # phi(0) from the piece containing 0, then shift.
            if k0 == 0:
                phi0 = v[0] + s[0] * (0.0 - t[0])
            else:
                phi0 = v[k0 - 1] + s[k0] * (0.0 - t[k0 - 1])
            v = v - phi0
        bps.append(t)
        vals.append(v)
        slopes.append(s)

    def phi(y):
        y = np.asarray(y, dtype=float)
        out = np.empty_like(y)
        for i in range(n_channels):
            t, v, s = bps[i], vals[i], slopes[i]
            if t.size == 0:
                out[i] = s[0] * y[i]
                continue
            k = np.searchsorted(t, y[i])
            if k == 0:
                out[i] = v[0] + s[0] * (y[i] - t[0])
            else:
                out[i] = v[k - 1] + s[k] * (y[i] - t[k - 1])
        return out

    return phi


def simulated_worst_rate(system, *, n_trials=50, n_steps=200, seed=0) -> float:
    """Slowest decay seen in simulation with random slope-restricted nonlinearities.

    Uses positively homogeneous piecewise-linear channels (two slopes, kink at
    the fixed point 0), so the decay per step does not depend on the size of
    the state and the state can be renormalised.  Each trial draws a new
    nonlinearity and initial state and reports ``(||x_N|| / ||x_{N/2}||)^(2/N)``.

    Parameters
    ----------
    system : LurieSystem
    n_trials, n_steps : int, optional
    seed : int, optional

    Returns
    -------
    float
        An empirical estimate from below of the worst-case rate (not a bound).
    """
    _system_iv(system)
    rng = np.random.default_rng(seed)
    worst = 0.0
    half = n_steps // 2
    for _ in range(int(n_trials)):
        phi = random_slope_nonlinearity(system.n_channels, system.slope, rng=rng, homogeneous=True)
        x = rng.normal(size=system.n_states)
        x /= np.linalg.norm(x)
        log_growth = 0.0
        for k in range(n_steps):
            x = system.step(x, phi)
            nx = np.linalg.norm(x)
            if nx == 0.0:
                log_growth = -math.inf
                break
            if k >= half:
                log_growth += math.log(nx)
            x /= nx
        if math.isfinite(log_growth):
            worst = max(worst, math.exp(log_growth / (n_steps - half)))
    return worst


# --------------------------------------------------------------------------
# The SDP at fixed rho and its verification


def _pick_certify_solver(solver, system):
    """The method of ``solver="auto"`` for certifying ``system``.

    Clarabel up to 16 channels; beyond, the KYP/Riccati path of
    :mod:`lurie_cert.kyp` when it applies (no feedthrough), else SCS.
    """
    from .kyp import kyp_applicable

    if solver == "auto":
        if system.n_channels <= _sdp.CLARABEL_MAX_CHANNELS:
            return "clarabel"
        return "riccati" if kyp_applicable(system) else "scs"
    if solver == "riccati" and not kyp_applicable(system):
        raise InputError("solver='riccati' needs a system without feedthrough (y = C x); "
                         "use 'auto', 'clarabel' or 'scs'")
    return solver


class _FixedSystemSDP:
    """(LMI) for a given system and multiplier, with ``rho`` as a parameter."""

    def __init__(self, system, multiplier, solver, stats):
        import cvxpy as cp

        self.system = system
        self.multiplier = multiplier
        self.solver = solver
        self.stats = stats
        maps = multiplier_maps(system.C, system.D, system.slope, multiplier.order)
        self.maps = maps
        self.A_hat, self.B_hat = augment(system.A, system.B, maps)
        N, p = maps.n_aug, maps.n_ch
        AB = np.hstack([self.A_hat, self.B_hat])
        if np.count_nonzero(AB) < 0.3 * AB.size:
            AB = sp.csr_matrix(AB)
        self.P = cp.Variable((N, N), symmetric=True, name="P")
        self.mv = MultiplierVariables(multiplier, maps)
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        M = lmi_expression(self.P, self.P @ AB, self.mv.supply(), self.rho2, p)
        self.t, self.problem = _sdp.rate_problem(M, self.P, self.mv.constraints(), solver)

    def attempt(self, rho, margin) -> dict | None:
        """Solve at ``rho`` and verify; return a dict or None."""
        self.rho2.value = rho ** 2
        self.mv.set_rho(rho)
        run = _sdp.run(self.problem, self.solver)
        self.stats.add(run.status, run.seconds)
        # the status policy first (optimal_inaccurate is a failure), then the numpy check
        if not run.ok or self.P.value is None or not _sdp.slack_positive(self.t):
            return None
        res = _sdp.verify_or_repair(self.P.value, self.mv.value(), self.A_hat, self.B_hat, self.maps, rho,
                                    margin)
        if res is not None:
            self.stats.status = run.status
        return res


def _system_iv(system):
    if not isinstance(system, LurieSystem):
        raise InputError(f"system: expected a LurieSystem, found {type(system).__name__}")
    return system


def _certify_iv(system, multiplier, fir_order, solver, rho_tol, margin, progress, bracket):
    _system_iv(system)
    mult = Multiplier.from_options(multiplier, fir_order)
    check_choice(solver, _CERTIFY_SOLVERS, "solver")
    try:
        rho_tol = float(rho_tol)
        margin = float(margin)
    except (TypeError, ValueError):
        raise InputError("rho_tol and margin must be numbers") from None
    if not (0 < rho_tol < 0.5):
        raise InputError(f"rho_tol: expected a number in (0, 0.5), found {rho_tol}")
    if not (0 < margin < 1e-2):
        raise InputError(f"margin: expected a relative margin in (0, 1e-2), found {margin}")
    if progress is not None and not callable(progress):
        raise InputError("progress: expected a callable taking one string, or None")
    if bracket is not None:
        try:
            lo, hi = (float(b) for b in bracket)
        except (TypeError, ValueError):
            raise InputError(f"bracket: expected (lo, hi), found {bracket!r}") from None
        if not (0 <= lo < hi <= 1):
            raise InputError(f"bracket: need 0 <= lo < hi <= 1, found ({lo}, {hi})")
        bracket = (lo, hi)
    return mult, _pick_certify_solver(solver, system), rho_tol, margin, bracket


def _bound_constant(P, n_x):
    """``c`` with ``x' P_xx x <= c^2 min_psi V(x, psi)``, i.e. ``sqrt(lambda_max(P_xx, S))``."""
    if P.shape[0] == n_x:
        return 1.0
    Pxx, Pxf, Pff = P[:n_x, :n_x], P[:n_x, n_x:], P[n_x:, n_x:]
    S = Pxx - Pxf @ np.linalg.solve(Pff, Pxf.T)
    S = 0.5 * (S + S.T)
    lam = sla.eigh(Pxx, S, eigvals_only=True)
    return float(math.sqrt(lam[-1]))


def _coefficients_for(mult, coeffs, n_ch):
    """Coefficients padded with zero lags up to the requested order."""
    out = {"T": coeffs["T"]}
    if mult.order:
        out["h0"] = coeffs.get("h0", np.zeros(n_ch))
        for key in ("causal", "anticausal"):
            g = np.zeros((n_ch, mult.order))
            have = coeffs.get(key)
            if have is not None:
                g[:, :have.shape[1]] = have
            out[key] = g
    return out


def _spectral_path(system, mult, margin):
    """Closed-form certificate for network error dynamics with K diagonal in D's eigenbasis.

    See :mod:`lurie_cert.spectral`.  The certificate is verified by the same
    numpy check as an SDP's (:func:`lurie_cert.multipliers.verify_point`); returns None when the
    structure does not apply or the check fails, so that the SDP runs.
    """
    from .spectral import network_structure, spectral_certificate, spectral_rates

    t0 = time.perf_counter()
    st = network_structure(system)
    if st is None:
        return None
    K, D, U, lam, kappa = st
    p = D.shape[0]
    rates = spectral_rates(kappa, lam)
    lb = float(rates.max())  # attained at the vertices phi = 0 and phi = identity
    base = {"kind": mult.kind, "order": mult.order}
    solver = {"name": "spectral (closed form)", "status": "verified", "solve_time": 0.0, "n_solves": 0}
    if lb >= 1.0:
        which = "phi = 0" if np.abs(kappa).max() >= lb else "phi = identity"
        return Certificate(
            False, None, lb, {**base, "coefficients": {}}, None, {}, solver,
            f"the linear gain {which} is in the slope class and gives spectral radius {lb:.6g} >= 1, "
            "so no rate < 1 can be certified", system=system)
    maps = multiplier_maps(system.C, system.D, system.slope, 0)
    for delta in (1e-7, 1e-6, 1e-5, 1e-4):
        rho = lb * (1.0 + delta) + delta * 1e-3
        if rho >= 1.0:
            break
        P, T = spectral_certificate(U, lam, kappa, rho)
        ok, margins, Pc, cc = _verify(P, {"T": T}, system.A, system.B, maps, rho, margin)
        if ok:
            solver["solve_time"] = round(time.perf_counter() - t0, 4)
            notes = ["closed-form certificate (K is diagonal in the eigenbasis of the symmetric D; "
                     "lurie_cert.spectral), verified in numpy; it equals the vertex lower bound, so no "
                     "multiplier can certify a faster rate"]
            return Certificate(
                True, float(rho), lb, {**base, "effective_order": 0,
                                       "coefficients": _coefficients_for(mult, cc, p)},
                Pc, margins, solver, None, incremental=True,
                bound_constant=_bound_constant(Pc, system.n_states), system=system, notes=tuple(notes))
    return None


def certify_rate(system, *, multiplier="circle", fir_order=1, solver="auto", rho_tol=1e-4,
                 margin=1e-8, bracket=None, progress=None, closed_form=True) -> Certificate:
    """Best verified exponential rate of a Lurie system over its slope class.

    Parameters
    ----------
    system : LurieSystem
    multiplier : {"circle", "zames-falb"}, optional
        The circle criterion (diagonal ``T >= 0``) or, in addition, the
        rho-weighted Zames-Falb FIR multiplier of ``fir_order`` lags (causal
        and anti-causal) per channel.  Zames-Falb starts from the circle
        result and is never worse.
    fir_order : int, optional
        Lags of the Zames-Falb FIR, 1 to 8 (default 1).  Validated the same
        way for either multiplier; the circle criterion has no lags and does
        not use it (:meth:`lurie_cert.multipliers.Multiplier.from_options`).
    solver : {"auto", "clarabel", "scs", "riccati"}, optional
        ``"auto"`` uses Clarabel up to 16 channels and, beyond, the KYP path
        (``"riccati"``, :mod:`lurie_cert.kyp`: multipliers searched in the
        frequency domain, ``P`` from one Riccati equation per rate) for
        systems without feedthrough, SCS otherwise.
    rho_tol : float, optional
        Bisection tolerance on the rate.
    margin : float, optional
        Relative margin of the numpy verification (see module docstring).
    bracket : (float, float), optional
        Search interval hint ``(lo, hi)``: ``lo`` is believed not
        certifiable, ``hi`` the largest rate of interest.  It only narrows
        the search; every reported rate is verified.
    progress : callable, optional
        Called with one-line strings as the bisection proceeds.
    closed_form : bool, optional
        Use the closed-form certificate of :mod:`lurie_cert.spectral` when the
        system is network error dynamics with K diagonal in D's eigenbasis
        (default True; it is verified like any other).  False forces the SDP.

    Returns
    -------
    Certificate

    Raises
    ------
    InputError
        On bad options (the message names the option).
    """
    mult, solver_name, rho_tol, margin, bracket = _certify_iv(
        system, multiplier, fir_order, solver, rho_tol, margin, progress, bracket)
    fast = _spectral_path(system, mult, margin) if closed_form else None
    if fast is not None:
        return fast
    lb, s_worst = _vertex_search(system)
    stats = _sdp.Stats(solver_name)
    base_mult = {"kind": mult.kind, "order": mult.order}
    if lb >= 1.0:
        return Certificate(
            False, None, lb, {**base_mult, "coefficients": {}}, None, {}, stats.as_dict(),
            f"the linear gain diag({', '.join(f'{v:g}' for v in s_worst[:8])}{', ...' if len(s_worst) > 8 else ''}) "
            f"is in the slope class and has spectral radius {lb:.6g} >= 1, so no rate < 1 can be certified",
            system=system)
    lo, hi = (lb, 1.0) if bracket is None else (max(lb, bracket[0]), min(1.0, bracket[1]))
    if hi <= lo:
        lo, hi = lb, 1.0

    def certifier(m, start=None):
        # One attempt object per multiplier class: the SDP at fixed rho, or the
        # KYP search with a Riccati Lyapunov matrix; both verify like verify_point.
        if solver_name == "riccati":
            from .kyp import KYPCertifier

            return KYPCertifier(system, m, stats, verify_or_repair=_sdp.verify_or_repair, start=start)
        return _FixedSystemSDP(system, m, solver_name, stats)

    circle = certifier(Multiplier("circle", 0))
    best = _sdp.bisect(lambda r: circle.attempt(r, margin), lo, hi, rho_tol, progress, "circle")
    best_order = 0
    notes = []
    # Zames-Falb of order 1, 2, ..., fir_order, each started from the best
    # rate of the smaller (nested) class, so a higher order is never worse.
    for order in range(1, mult.order + 1):
        zf_hi = best["rho"] if best is not None else hi
        if zf_hi - lo <= rho_tol:
            break
        zf = certifier(Multiplier("zames-falb", order), start=circle)
        res = _sdp.bisect(lambda r: zf.attempt(r, margin), lo, zf_hi, rho_tol, progress,
                      f"zames-falb order {order}", improve=best is not None)
        if res is not None:
            best, best_order = res, order
    if mult.order:
        if best is not None and best_order == 0:
            notes.append("Zames-Falb did not improve on the circle certificate: lag weights are zero "
                         "(the circle certificate is a Zames-Falb certificate with h = 0)")
    if best is None:
        reason = (f"no verified certificate for any rate in ({lo:.4g}, {hi:.4g}) "
                  f"(bisection to {rho_tol:g}; last solver status {stats.last_status})")
        return Certificate(False, None, lb, {**base_mult, "coefficients": {}}, None, {},
                           stats.as_dict(), reason, system=system, notes=tuple(notes))
    coeffs = _coefficients_for(mult, best["coeffs"], system.n_channels)
    incremental = best_order == 0
    return Certificate(
        True, float(best["rho"]), lb, {**base_mult, "effective_order": best_order, "coefficients": coeffs}, best["P"],
        best["margins"], stats.as_dict(), None, incremental=incremental,
        bound_constant=_bound_constant(best["P"], system.n_states), system=system, notes=tuple(notes))
