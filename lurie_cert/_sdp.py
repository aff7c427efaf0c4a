"""Private SDP machinery: one solver run, one status policy, the rate bisection, verify-or-repair.

Every CVXPY solve of the package goes through :func:`run`, and every caller
decides with :func:`accepted` whether the returned point may be used at all:

* only the status ``"optimal"`` counts.  ``"optimal_inaccurate"`` is a
  failure everywhere (a point the solver itself does not vouch for is never
  turned into a certificate, a cost or a scaling), and so is any solver
  exception, reported as the status ``"solver_error: ..."``;
* an accepted point is still only a candidate: certificates go through
  :func:`verify_or_repair` (:func:`lurie_cert.multipliers.verify_point`, numpy
  only), and the converse code re-checks its costs in numpy before use.

The solver is named by the caller (``"clarabel"`` or ``"scs"``) and never
switched silently: ``fallback=`` names a second solver tried only when the
first raises, and :class:`SolveRun` says which one ran.

:func:`bisect` is the rate bisection of certification and synthesis
(feasibility is monotone in ``rho``: (LMI) and (ZF) only relax as ``rho``
grows).  CVXPY is imported by the functions that solve, never at import time
(the KYP path and the numpy checks run without it).
"""

from __future__ import annotations

import time
import warnings
from typing import Callable, NamedTuple

import numpy as np

from ._util import check_choice
from .multipliers import verify_point

__all__: list[str] = []

#: Solvers :func:`run` knows, by the name callers use.
SOLVERS = ("clarabel", "scs")
#: The only status whose point is used (see the module docstring).
ACCEPTED_STATUSES = ("optimal",)
#: Above this many channels ``solver="auto"`` uses SCS (Clarabel factorises
#: one dense block of the PSD cone's svec, about O(n^6); docs/design-notes.md §6).
CLARABEL_MAX_CHANNELS = 16
#: The same limit on the size of the PSD cone itself, for LMIs of another shape (the closed
#: loop's): the circle LMI of 16 channels has 3 x 16 rows in its Schur form.
CLARABEL_MAX_CONE_ROWS = 3 * CLARABEL_MAX_CHANNELS
SCS_OPTIONS = {"eps_abs": 1e-5, "eps_rel": 1e-5, "max_iters": 1500}
#: SCS: strictness asked in the feasibility form (Schur >= eps I, P >= I).
SCS_STRICTNESS = 1e-4


class SolveRun(NamedTuple):
    """One solver run: the CVXPY ``status`` (or ``"solver_error: ..."``), wall ``seconds``
    (all attempts) and the ``solver`` that produced the status."""

    status: str
    seconds: float
    solver: str

    @property
    def ok(self) -> bool:
        """Whether the point may be used (:func:`accepted`)."""
        return accepted(self.status)


def accepted(status: str | None) -> bool:
    """The status policy: True for ``"optimal"`` only (``"optimal_inaccurate"`` is a failure)."""
    return status in ACCEPTED_STATUSES


def pick_solver(solver: str, n_channels: int | None = None, *, cone_rows: int | None = None) -> str:
    """The SDP solver of ``solver="auto"``: Clarabel up to 16 channels (or, given ``cone_rows``,
    up to :data:`CLARABEL_MAX_CONE_ROWS` rows of the PSD cone), SCS beyond."""
    if solver == "auto":
        small = cone_rows <= CLARABEL_MAX_CONE_ROWS if cone_rows is not None else n_channels <= CLARABEL_MAX_CHANNELS
        return "clarabel" if small else "scs"
    return solver


def _solve_once(problem, solver, options=None):
    import cvxpy as cp

    try:
        with warnings.catch_warnings():
            # an inaccurate solution is refused by the policy; the warning is noise
            warnings.simplefilter("ignore")
            if solver == "clarabel":
                problem.solve(solver=cp.CLARABEL, **(options or {}))
            else:
                problem.solve(solver=cp.SCS, warm_start=True, **(SCS_OPTIONS if options is None else options))
        return str(problem.status)
    except cp.error.SolverError as exc:
        return f"solver_error: {str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__}"
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:  # numerical trouble inside a solver
        return f"solver_error: {type(exc).__name__}"
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 -- Clarabel's Rust panics derive from BaseException
        return f"solver_error: {type(exc).__name__}"


def run(problem, solver: str, *, fallback: str | None = None, options: dict | None = None) -> SolveRun:
    """Solve the CVXPY ``problem`` with ``solver`` (``"clarabel"`` or ``"scs"``).

    Parameters
    ----------
    problem : cvxpy.Problem
    solver : {"clarabel", "scs"}
    fallback : {"clarabel", "scs"}, optional
        Tried only when ``solver`` raises (a ``solver_error`` status), never
        after a status the solver returned (an infeasible or inaccurate answer
        is an answer).
    options : dict, optional
        Solver settings for ``solver`` (default: Clarabel's own, and
        :data:`SCS_OPTIONS` for SCS); the fallback runs with its defaults.

    Returns
    -------
    SolveRun
        Whether the point may be used is ``run.ok`` (:func:`accepted`).
    """
    check_choice(solver, SOLVERS, "solver")
    if fallback is not None:
        check_choice(fallback, SOLVERS, "fallback")
    t0 = time.perf_counter()
    status = _solve_once(problem, solver) if options is None else _solve_once(problem, solver, options)
    if fallback is not None and fallback != solver and status.startswith("solver_error"):
        solver, status = fallback, _solve_once(problem, fallback)
    return SolveRun(status, time.perf_counter() - t0, solver)


def rate_problem(M, P, constraints, solver: str) -> tuple:
    """The SDP at fixed rho for the Schur matrix ``M`` of (LMI).

    (LMI) is homogeneous, so it is normalised.  Clarabel (interior point):
    maximise the slack ``t`` of ``M >= t I`` under ``trace(P) = N``, which
    returns well-centred points.  SCS (first order): the feasibility form
    ``M >= eps I``, ``P >= I``, which it solves much faster near the
    boundary.  Either way the point is verified in numpy afterwards.
    Returns ``(t, problem)`` (``t`` is None for the feasibility form).
    """
    import cvxpy as cp

    I = np.eye(M.shape[0])
    if solver == "clarabel":
        t = cp.Variable(name="t")
        cons = [M >> t * I, cp.trace(P) == P.shape[0]] + constraints
        return t, cp.Problem(cp.Maximize(t), cons)
    cons = [M >> SCS_STRICTNESS * I, P >> np.eye(P.shape[0])] + constraints
    return None, cp.Problem(cp.Minimize(0), cons)


def slack_positive(t) -> bool:
    """The slack variable of :func:`rate_problem` is positive (or there is none)."""
    return t is None or (t.value is not None and t.value > 0)


def repair(check: Callable, rho: float, *, max_rho: float = 1.0, steps: int = 30):
    """The smallest ``rho' in [rho, max_rho]`` at which ``check(rho')`` passes, for a check that
    is monotone in rho (it only relaxes as rho grows).

    ``check(r)`` returns ``(ok, info)``.  Returns ``(rho', info)`` for the
    smallest passing rate found (``rho`` itself when it passes), or None when
    even ``max_rho`` fails.  The bisection stops at a width of 1e-7.
    """
    ok, info = check(rho)
    if ok:
        return rho, info
    ok_hi, info_hi = check(max_rho)
    if not ok_hi:
        return None
    lo, hi, best = rho, max_rho, (max_rho, info_hi)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        ok, info = check(mid)
        if ok:
            hi, best = mid, (mid, info)
        else:
            lo = mid
        if hi - lo < 1e-7:
            break
    return best


def verify_or_repair(P, coeffs, A_hat, B_hat, maps, rho, margin, *, max_rho=1.0, steps=30) -> dict | None:
    """Verify a point at ``rho``; if it fails, find the smallest ``rho' <= max_rho`` at which
    exactly this point verifies (the check is monotone in rho: (LMI) and (ZF) only relax as rho
    grows).

    First-order solvers return points that are slightly infeasible at the
    requested rho but valid certificates at a slightly larger one.  Returns
    a dict with the verified ``rho`` (possibly larger than asked), ``P``,
    ``coeffs`` and ``margins``, or None.
    """
    def check(r):
        ok, margins, Pc, cc = verify_point(P, coeffs, A_hat, B_hat, maps, r, margin)
        return ok, (margins, Pc, cc)

    found = repair(check, rho, max_rho=max_rho, steps=steps)
    if found is None:
        return None
    r, (margins, Pc, cc) = found
    return {"rho": r, "P": Pc, "coeffs": cc, "margins": margins}


class Stats:
    """Solver statistics of one certification or synthesis (``as_dict`` goes into the result)."""

    def __init__(self, name: str):
        self.name = name
        self.n_solves = 0
        self.time = 0.0
        self.status = None
        self.last_status = None
        self.extra = {}

    def add(self, status: str, seconds: float) -> None:
        self.n_solves += 1
        self.time += seconds
        self.last_status = status

    def as_dict(self) -> dict:
        out = {"name": self.name, "status": self.status or self.last_status,
               "solve_time": round(self.time, 4), "n_solves": self.n_solves}
        out.update(self.extra)
        return out


def bisect(attempt: Callable, lo: float, hi: float, tol: float, progress, label: str, *,
           improve: bool = False, probe_low: bool = True) -> dict | None:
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
