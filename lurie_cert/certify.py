"""Convergence-rate certificates for Lurie systems, verified in numpy.

:func:`certify_rate` bisects on the rate ``rho`` of the dissipation
inequality of :mod:`lurie_cert.multipliers` and returns the best rate whose
certificate passed an independent numpy check:

* the solver status is ``optimal`` (``optimal_inaccurate`` is a failure,
  and so is a CVXPY ``SolverError``);
* the coefficients are projected onto the exact multiplier set (``T >= 0``,
  ``h >= 0``, the Zames-Falb sum condition) and the check runs on exactly
  these numbers;
* ``P`` is positive definite and the left side ``Q`` of (LMI) is negative
  definite, both with a stated relative margin:
  ``lambda_max(Q) <= -margin * scale`` and
  ``lambda_min(P) >= margin * ||P||``.

A point that fails the check is "not certified at this rho".  The solver is
never switched silently: ``solver="auto"`` picks Clarabel for small problems
and SCS for large ones and the result says which ran.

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
import warnings
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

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

#: Above this many channels ``solver="auto"`` uses SCS (Clarabel factorises
#: one dense block of the PSD cone's svec, about O(n^6); docs/design-notes.md §6).
CLARABEL_MAX_CHANNELS = 16
_SCS_OPTIONS = {"eps_abs": 1e-5, "eps_rel": 1e-5, "max_iters": 1500}
#: SCS: strictness asked in the feasibility form (Schur >= eps I, P >= I).
_SCS_STRICTNESS = 1e-4


def _rate_problem(M, P, constraints, solver):
    """The SDP at fixed rho for the Schur matrix ``M`` of (LMI).

    (LMI) is homogeneous, so it is normalised.  Clarabel (interior point):
    maximise the slack ``t`` of ``M >= t I`` under ``trace(P) = N``, which
    returns well-centred points.  SCS (first order): the feasibility form
    ``M >= eps I``, ``P >= I``, which it solves much faster near the
    boundary.  Either way the point is verified in numpy afterwards.
    Returns ``(t, problem)`` (``t`` is None for the feasibility form).
    """
    I = np.eye(M.shape[0])
    if solver == "clarabel":
        t = cp.Variable(name="t")
        cons = [M >> t * I, cp.trace(P) == P.shape[0]] + constraints
        return t, cp.Problem(cp.Maximize(t), cons)
    cons = [M >> _SCS_STRICTNESS * I, P >> np.eye(P.shape[0])] + constraints
    return None, cp.Problem(cp.Minimize(0), cons)


def _slack_positive(t):
    return t is None or (t.value is not None and t.value > 0)


def _readonly(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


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

    def __post_init__(self):
        if self.lyapunov is not None:
            object.__setattr__(self, "lyapunov", _readonly(self.lyapunov))
        coeffs = self.multiplier.get("coefficients", {})
        for k, v in list(coeffs.items()):
            if isinstance(v, np.ndarray):
                coeffs[k] = _readonly(v)

    @property
    def status(self):
        """``"certified"`` or ``"not certified"``."""
        return "certified" if self.certified else "not certified"

    def summary(self):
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

    def to_json(self):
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
        out = _jsonable(out)
        json.dumps(out)  # fail loudly here, not in the caller
        return out


# --------------------------------------------------------------------------
# Lower bound and simulation


def _vertex_search(system, *, max_exhaustive=16, max_evaluations=600, seed=0):
    """Largest spectral radius over gain vertices ``S in {m, L}^p``.

    Exhaustive for ``p <= max_exhaustive``; beyond, the all-``m`` and all-``L``
    vertices, random vertices and greedy single-flip ascent from the best ones.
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
    starts += [np.where(rng.random(p) < 0.5, m, L) for _ in range(16)]
    scored = []
    for s in starts:
        scored.append((radius(s), s))
        evals += 1
    scored.sort(key=lambda t: -t[0])
    best, best_s = scored[0]
    # Greedy ascent by single flips from the two best starts.
    for r0, s0 in scored[:2]:
        s, r = s0.copy(), r0
        improved = True
        while improved and evals < max_evaluations:
            improved = False
            for i in rng.permutation(p):
                t = s.copy()
                t[i] = L if t[i] == m else m
                rt = radius(t)
                evals += 1
                if rt > r + 1e-14:
                    s, r, improved = t, rt, True
                if evals >= max_evaluations:
                    break
        if r > best:
            best, best_s = r, s
    return best, best_s


def vertex_lower_bound(system, *, max_exhaustive=16, max_evaluations=600, seed=0):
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


def random_slope_nonlinearity(n_channels, slope, *, rng, n_pieces=4, scale=1.0, homogeneous=False):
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


def simulated_worst_rate(system, *, n_trials=50, n_steps=200, seed=0):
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


def _pick_solver(solver, n_channels):
    if solver == "auto":
        return "clarabel" if n_channels <= CLARABEL_MAX_CHANNELS else "scs"
    return solver


def _run_solver(problem, solver):
    """Solve; return ``(status, seconds)``; SolverError is a failed status."""
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # An inaccurate solution is rejected below; the warning is noise.
            warnings.simplefilter("ignore")
            if solver == "clarabel":
                problem.solve(solver=cp.CLARABEL)
            else:
                problem.solve(solver=cp.SCS, warm_start=True, **_SCS_OPTIONS)
        status = problem.status
    except cp.error.SolverError as exc:
        status = f"solver_error: {str(exc).splitlines()[0][:80]}"
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:  # numerical trouble inside a solver
        status = f"solver_error: {type(exc).__name__}"
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 -- Clarabel's Rust panics derive from BaseException
        status = f"solver_error: {type(exc).__name__}"
    return status, time.perf_counter() - t0


def _verify_or_repair(P, coeffs, A_hat, B_hat, maps, rho, margin, *, max_rho=1.0, steps=30):
    """Verify the solver's point at ``rho``; if it fails, find the smallest
    ``rho' <= max_rho`` at which exactly this point verifies (the check is
    monotone in rho: (LMI) and (ZF) only relax as rho grows).

    First-order solvers return points that are slightly infeasible at the
    requested rho but valid certificates at a slightly larger one.  Returns
    a dict with the verified ``rho`` (possibly larger than asked) or None.
    """
    ok, margins, Pc, cc = _verify(P, coeffs, A_hat, B_hat, maps, rho, margin)
    if ok:
        return {"rho": rho, "P": Pc, "coeffs": cc, "margins": margins}
    ok_hi, m_hi, P_hi, c_hi = _verify(P, coeffs, A_hat, B_hat, maps, max_rho, margin)
    if not ok_hi:
        return None
    lo, hi, best = rho, max_rho, (max_rho, m_hi, P_hi, c_hi)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        ok, margins, Pc, cc = _verify(P, coeffs, A_hat, B_hat, maps, mid, margin)
        if ok:
            hi, best = mid, (mid, margins, Pc, cc)
        else:
            lo = mid
        if hi - lo < 1e-7:
            break
    r, margins, Pc, cc = best
    return {"rho": r, "P": Pc, "coeffs": cc, "margins": margins}


class _Stats:
    def __init__(self, name):
        self.name = name
        self.n_solves = 0
        self.time = 0.0
        self.status = None
        self.last_status = None

    def add(self, status, seconds):
        self.n_solves += 1
        self.time += seconds
        self.last_status = status

    def as_dict(self):
        return {"name": self.name, "status": self.status or self.last_status,
                "solve_time": round(self.time, 4), "n_solves": self.n_solves}


class _FixedSystemSDP:
    """(LMI) for a given system and multiplier, with ``rho`` as a parameter."""

    def __init__(self, system, multiplier, solver, stats):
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
        self.t, self.problem = _rate_problem(M, self.P, self.mv.constraints(), solver)

    def attempt(self, rho, margin):
        """Solve at ``rho`` and verify; return a dict or None."""
        self.rho2.value = rho ** 2
        self.mv.set_rho(rho)
        status, secs = _run_solver(self.problem, self.solver)
        self.stats.add(status, secs)
        if status != cp.OPTIMAL or self.P.value is None or not _slack_positive(self.t):
            return None
        res = _verify_or_repair(self.P.value, self.mv.value(), self.A_hat, self.B_hat, self.maps, rho, margin)
        if res is not None:
            self.stats.status = status
        return res


def _bisect(attempt, lo, hi, tol, progress, label, *, improve=False, probe_low=True):
    """Smallest verified rho in ``(lo, hi)``; ``lo`` is known not certifiable.

    Tries ``lo + tol`` first (the lower bound is often tight; skipped when
    ``probe_low`` is False), then bisects.
    With ``improve=True``, ``hi`` is already certified (by a smaller
    multiplier class or a previous gain): probe ``hi - tol``, ``hi - 2 tol``,
    ``hi - 4 tol``, ... and give up at once if the first probe fails.
    Feasibility is monotone in rho (larger rho relaxes (LMI) and (ZF)).
    """
    best = None
    if improve:
        # Exponential search downwards: improvements over a nested class are
        # usually small, so this needs few solves.
        step = tol
        while True:
            probe = hi - step
            if probe <= lo:
                break
            res = attempt(probe)
            _report(progress, label, probe, res)
            if res is None or res["rho"] >= hi:
                lo = probe
                break
            best, hi = res, res["rho"]
            if res["rho"] > probe:
                lo = probe
                break
            step *= 2.0
        if best is None:
            return None
    probe = lo + tol
    if probe_low and probe < hi:
        res = attempt(probe)
        _report(progress, label, probe, res)
        if res is not None and res["rho"] <= probe:
            return res
        if res is not None and (best is None or res["rho"] < best["rho"]):
            best, hi = res, res["rho"]
        lo = probe
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        res = attempt(mid)
        _report(progress, label, mid, res)
        # A repaired point certifies a rate above mid: keep it if it is the
        # best so far, but mid itself counts as not certified.
        if res is not None and (best is None or res["rho"] < best["rho"]):
            best = res
        if res is not None and res["rho"] <= mid:
            hi = mid
        else:
            lo = mid
            if best is not None:
                hi = min(hi, best["rho"])
    return best


def _report(progress, label, rho, res):
    if progress is not None:
        if res is None:
            msg = "not certified"
        elif res["rho"] > rho:
            msg = f"not certified (the point certifies {res['rho']:.6f})"
        else:
            msg = "certified"
        progress(f"{label}: rho = {rho:.6f} {msg}")


def _system_iv(system):
    if not isinstance(system, LurieSystem):
        raise InputError(f"system: expected a LurieSystem, found {type(system).__name__}")
    return system


def _certify_iv(system, multiplier, fir_order, solver, rho_tol, margin, progress, bracket):
    _system_iv(system)
    mult = Multiplier.from_options(multiplier, fir_order)
    if solver not in ("auto", "clarabel", "scs"):
        raise InputError(f"solver: expected 'auto', 'clarabel' or 'scs', found {solver!r}")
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
    return mult, _pick_solver(solver, system.n_channels), rho_tol, margin, bracket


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
                 margin=1e-8, bracket=None, progress=None, closed_form=True):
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
        Lags of the Zames-Falb FIR (only with ``"zames-falb"``).
    solver : {"auto", "clarabel", "scs"}, optional
        ``"auto"`` uses Clarabel up to 16 channels and SCS beyond.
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
    stats = _Stats(solver_name)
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

    circle = _FixedSystemSDP(system, Multiplier("circle", 0), solver_name, stats)
    best = _bisect(lambda r: circle.attempt(r, margin), lo, hi, rho_tol, progress, "circle")
    best_order = 0
    notes = []
    # Zames-Falb of order 1, 2, ..., fir_order, each started from the best
    # rate of the smaller (nested) class, so a higher order is never worse.
    for order in range(1, mult.order + 1):
        zf_hi = best["rho"] if best is not None else hi
        if zf_hi - lo <= rho_tol:
            break
        zf = _FixedSystemSDP(system, Multiplier("zames-falb", order), solver_name, stats)
        res = _bisect(lambda r: zf.attempt(r, margin), lo, zf_hi, rho_tol, progress,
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
