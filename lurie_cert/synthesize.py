"""Synthesis of the acceleration gain ``K`` of an unrolled network.

The network ``w[j+1] = K w[j] + (I - K)(D relu(w[j]) + zeta)`` has the error
dynamics ``e+ = K e + (I - K) D phi~(e)`` with ``phi~`` slope-restricted in
``[0, 1]`` (docs/design-notes.md §1).  :func:`synthesize_gain` looks for the
``K`` with the fastest certified rate:

* ``structure="full"``, circle: the change of variables ``Z = P K`` makes
  (LMI) linear in ``(P, Z, T)`` (docs/design-notes.md §5):
  ``P [A B] = [Z, (P - Z) D]``.  Bisect on ``rho``; ``K = P^-1 Z``.
* ``structure="diagonal"``: two closed-form candidates, the best ``k I``
  and the diagonal gain of the minimum-condition-number scaling
  (``_scaled_diagonal_gain``, which minimises the two-vertex lower bound
  over diagonal gains), certified like any gain; up to 16 units also the
  SDP with ``P`` and ``Z`` diagonal (then ``K = P^-1 Z`` is diagonal) -- a
  restriction, so sound -- followed by alternation: a P-step (certify the
  current ``K`` with a full ``P``) and a K-step (``P`` fixed, (LMI) linear
  in ``(K, T)``).
* ``structure="scalar"`` (``K = k I``): alternation from ``K = 0``.
* ``multiplier="zames-falb"``: start from the circle result; with a
  block-diagonal ``P = blkdiag(P_x, P_psi)`` the Zames-Falb (LMI) is still
  linear in ``(P_x, P_psi, Z, multipliers)`` because the filter input
  ``(e, phi~(e))`` does not involve ``K``; then alternate as above.  The
  circle gain is kept if Zames-Falb does not do better, so it is never worse.

Every step is verified like a certificate, and the returned ``K`` is
re-certified by :func:`lurie_cert.certify.certify_rate` (beyond 16 units by
its KYP/Riccati path, :mod:`lurie_cert.kyp`); that rate is the one reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _sdp
from ._util import check_choice, jsonable, readonly
from .certify import Certificate, certify_rate
from .errors import DimensionError, InputError
from .lurie import LurieSystem, _as_matrix
from .multipliers import Multiplier, MultiplierVariables, augment, lmi_expression, multiplier_maps

__all__ = ["Synthesis", "synthesize_gain"]

_STRUCTURES = ("full", "diagonal", "scalar")
#: ``solver=`` of :func:`synthesize_gain` (the synthesis SDPs; candidate gains are certified by
#: :func:`certify_rate` with the same choice, whose "auto" uses the KYP path beyond 16 units).
_SOLVERS = ("auto", "clarabel", "scs")
#: Beyond this many units a diagonal K comes from the closed forms (best k I, the diagonal gain of
#: the minimum-condition scaling) certified by the KYP path, without the SDP alternation (Clarabel
#: up to here; an SCS alternation took over a minute at 20 units).
_SDP_DIAGONAL_MAX = 16


@dataclass(frozen=True)
class Synthesis:
    """Result of :func:`synthesize_gain`.

    Attributes
    ----------
    certified : bool
        True when the returned gain has a verified rate < 1.
    rate : float or None
        The rate certified by :func:`certify_rate` for ``gain``.
    lower_bound : float
        Vertex lower bound of the error dynamics with ``gain``.
    gain : ndarray
        The acceleration gain ``K`` (read-only).
    certificate : Certificate
        The re-certification of ``gain``.
    structure : str
        ``"full"``, ``"diagonal"`` or ``"scalar"``.
    history : tuple of dict
        The rates of the steps (``step``, ``rate``), for inspection.
    reason : str or None
        Why not certified.
    solver : dict
        Statistics of the synthesis SDPs (``name``, ``n_solves``,
        ``solve_time``); the re-certification has its own in
        ``certificate.solver``.
    """

    certified: bool
    rate: float | None
    lower_bound: float
    gain: np.ndarray
    certificate: Certificate
    structure: str
    history: tuple = ()
    reason: str | None = None
    solver: dict | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "gain", readonly(np.array(self.gain, dtype=float)))

    @property
    def status(self) -> str:
        """``"certified"`` or ``"not certified"``."""
        return "certified" if self.certified else "not certified"

    def summary(self) -> str:
        """Human-readable summary."""
        head = (f"synthesised {self.structure} gain K ({self.gain.shape[0]} units): "
                + (f"certified rate {self.rate:.6g} (vertex lower bound {self.lower_bound:.6g})"
                   if self.certified else f"not certified: {self.reason}"))
        steps = ", ".join(f"{h['step']} {h['rate']:.4g}" for h in self.history if h.get("rate") is not None)
        lines = [head]
        if steps:
            lines.append(f"steps: {steps}")
        lines.append("re-certification: " + self.certificate.summary().replace("\n", "\n  "))
        return "\n".join(lines)

    def to_json(self) -> dict:
        """Plain dict (lists, JSON-safe)."""
        return jsonable({
            "status": self.status,
            "certified": bool(self.certified),
            "rate": self.rate,
            "lower_bound": self.lower_bound,
            "gain": self.gain,
            "structure": self.structure,
            "history": list(self.history),
            "reason": self.reason,
            "solver": self.solver,
            "certificate": self.certificate.to_json(),
        })


class _GainSDP:
    """(LMI) of the error dynamics with the gain as a decision variable.

    ``mode="joint"``: variables ``P`` (restricted) and ``Z = P_x K``.
    ``mode="kstep"``: ``P`` fixed, variable ``K`` of the given structure.
    """

    def __init__(self, D, multiplier, structure, solver, stats, *, mode, P_fixed=None):
        import cvxpy as cp  # the synthesis SDPs only

        n = D.shape[0]
        self.D, self.n, self.structure, self.solver, self.stats, self.mode = D, n, structure, solver, stats, mode
        maps = multiplier_maps(np.eye(n), np.zeros((n, n)), (0.0, 1.0), multiplier.order)
        self.maps = maps
        n_psi = maps.n_psi
        FG = np.hstack([maps.F, maps.G]) if n_psi else None
        self.mv = MultiplierVariables(multiplier, maps)
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        if mode == "joint":
            if structure == "full":
                P11 = cp.Variable((n, n), symmetric=True, name="P")
                Z = cp.Variable((n, n), name="Z")
            else:  # diagonal: P and Z diagonal, so K = P^-1 Z is diagonal
                self.pv = cp.Variable(n, name="p_diag")
                self.zv = cp.Variable(n, name="z_diag")
                P11, Z = cp.diag(self.pv), cp.diag(self.zv)
            self.P11, self.Z = P11, Z
            top = cp.hstack([Z, np.zeros((n, n_psi)), (P11 - Z) @ D]) if n_psi else \
                cp.hstack([Z, (P11 - Z) @ D])
            if n_psi:
                self.P22 = cp.Variable((n_psi, n_psi), symmetric=True, name="P_psi")
                P = cp.bmat([[P11, np.zeros((n, n_psi))], [np.zeros((n_psi, n)), self.P22]])
                PAB = cp.vstack([top, self.P22 @ FG])
            else:
                P, PAB = P11, top
            self.P = P
        else:
            P = np.asarray(P_fixed, dtype=float)
            self.P = P
            if structure == "full":
                self.K = cp.Variable((n, n), name="K")
            elif structure == "diagonal":
                self.kv = cp.Variable(n, name="k_diag")
                self.K = cp.diag(self.kv)
            else:
                self.kv = cp.Variable(name="k")
                self.K = self.kv * np.eye(n)
            K = self.K
            blocks = [K, np.zeros((n, n_psi)), D - K @ D] if n_psi else [K, D - K @ D]
            PAB = P[:, :n] @ cp.hstack(blocks)
            if n_psi:
                PAB = PAB + P[:, n:] @ FG
        M = lmi_expression(P, PAB, self.mv.supply(), self.rho2, n)
        if mode == "joint":
            # Same normalisation as certification.
            self.t, self.problem = _sdp.rate_problem(M, P, self.mv.constraints(), solver)
        else:
            # P is fixed, so the problem is not homogeneous: maximise the slack.
            self.t = cp.Variable(name="t")
            self.problem = cp.Problem(cp.Maximize(self.t),
                                      [M >> self.t * np.eye(M.shape[0])] + self.mv.constraints())

    def _gain_value(self):
        if self.mode == "joint":
            if self.structure == "full":
                P11 = 0.5 * (self.P11.value + self.P11.value.T)
                return np.linalg.solve(P11, self.Z.value)
            return np.diag(self.zv.value / self.pv.value)
        if self.structure == "full":
            return np.array(self.K.value, dtype=float)
        if self.structure == "diagonal":
            return np.diag(np.asarray(self.kv.value, dtype=float))
        return float(self.kv.value) * np.eye(self.n)

    def attempt(self, rho, margin) -> dict | None:
        self.rho2.value = rho ** 2
        self.mv.set_rho(rho)
        run = _sdp.run(self.problem, self.solver)
        self.stats.add(run.status, run.seconds)
        if not run.ok or not _sdp.slack_positive(self.t):  # the status policy, then the numpy check
            return None
        try:
            K = self._gain_value()
            P = self.P.value if self.mode == "joint" else self.P
        except (np.linalg.LinAlgError, TypeError, AttributeError):
            return None
        if P is None or not np.all(np.isfinite(K)):
            return None
        A_hat, B_hat = augment(K, (np.eye(self.n) - K) @ self.D, self.maps)
        res = _sdp.verify_or_repair(P, self.mv.value(), A_hat, B_hat, self.maps, rho, margin)
        if res is not None:
            res["K"] = K
        return res


def _scaled_diagonal_gain(D):
    """A diagonal gain from the minimum-condition-number scaling of ``M = I - D``, and its bound.

    With ``K = I - Omega`` diagonal, the vertices ``phi = 0`` and ``phi = identity``
    of the slope class give ``K`` and ``I - Omega M``, so every certified rate is
    at least ``max(max_i |1 - omega_i|, rho(I - Omega M))``, and ``Omega M`` is
    similar to ``Omega^1/2 M Omega^1/2``.  Minimising the second term over
    ``Omega`` is the minimum-condition-number scaling ``S`` (DESIGN-NOTES
    section 4: ``F <= M <= kappa F`` with ``F`` diagonal); ``Omega = c S^2`` with
    the scalar ``c`` minimising the larger of the two terms (a convex piecewise
    linear function of ``c``, minimised at a crossing).  Returns ``(K, bound)``,
    or ``(None, inf)`` when ``M`` is not positive definite.
    """
    from .network import scaling_vector

    M = np.eye(D.shape[0]) - 0.5 * (D + D.T)
    try:
        s = scaling_vector(M, "auto")
    except InputError:
        return None, np.inf
    mu = np.linalg.eigvalsh(s[:, None] * M * s[None, :])
    if mu[0] <= 0:
        return None, np.inf
    d = s * s
    pts = np.array([mu[0], mu[-1], d.min(), d.max()])
    # |1 - c a| = |1 - c b| at c = 2 / (a + b); each |1 - c a| vanishes at 1 / a
    cands = np.concatenate([2.0 / (pts[:, None] + pts[None, :]).ravel(), 1.0 / pts])

    def bound(c):
        return max(abs(1 - c * mu[0]), abs(1 - c * mu[-1]), float(np.abs(1 - c * d).max()))

    c = min(cands, key=bound)
    return np.diag(1.0 - c * d), bound(c)


def _synthesize_iv(D, structure, multiplier, fir_order, solver, rho_tol, margin, max_iter, progress):
    D = _as_matrix(D, "D")
    if D.shape[0] != D.shape[1]:
        raise DimensionError(f"D: must be square, found {D.shape[0]}x{D.shape[1]}")
    check_choice(structure, _STRUCTURES, "structure")
    mult = Multiplier.from_options(multiplier, fir_order)
    check_choice(solver, _SOLVERS, "solver")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 0:
        raise InputError(f"max_iter: expected a non-negative integer, found {max_iter!r}")
    if progress is not None and not callable(progress):
        raise InputError("progress: expected a callable taking one string, or None")
    rho_tol, margin = float(rho_tol), float(margin)
    if not (0 < rho_tol < 0.5):
        raise InputError(f"rho_tol: expected a number in (0, 0.5), found {rho_tol}")
    return D, mult, _sdp.pick_solver(solver, D.shape[0]), rho_tol, margin, int(max_iter)


def synthesize_gain(D, *, structure="full", multiplier="circle", fir_order=1, solver="auto",
                    rho_tol=1e-4, margin=1e-8, max_iter=6, progress=None, closed_form=True) -> Synthesis:
    """Fastest certified acceleration gain ``K`` for ``e+ = K e + (I - K) D phi~(e)``.

    Parameters
    ----------
    D : (n, n) array_like
        Weight of the implicit network.
    structure : {"full", "diagonal", "scalar"}, optional
        Structure imposed on ``K``.
    multiplier : {"circle", "zames-falb"}, optional
        Multiplier used in synthesis and in the final certificate.
    fir_order : int, optional
        Lags of the Zames-Falb FIR, 1 to 8 (default 1).  Validated the same
        way for either multiplier; the circle criterion has no lags and does
        not use it (:meth:`lurie_cert.multipliers.Multiplier.from_options`).
    solver : {"auto", "clarabel", "scs"}, optional
    rho_tol : float, optional
        Bisection tolerance.
    margin : float, optional
        Relative verification margin (as in :func:`certify_rate`).
    max_iter : int, optional
        Alternation rounds (K-step then P-step) at most.
    progress : callable, optional
        Called with one-line strings.
    closed_form : bool, optional
        For symmetric D, start from the closed forms of
        :mod:`lurie_cert.spectral` (full: ``K = I - 2(2I - D)^-1``; scalar:
        the best ``k I``; diagonal: the better certified of the best ``k I``
        and the diagonal gain of the minimum-condition scaling), which are
        certified and returned without synthesis SDPs except for a diagonal
        structure up to 16 units.  False forces the SDP synthesis.

    Returns
    -------
    Synthesis
        ``rate`` is the rate of :func:`certify_rate` for the returned gain.
    """
    D, mult, solver_name, rho_tol, margin, max_iter = _synthesize_iv(
        D, structure, multiplier, fir_order, solver, rho_tol, margin, max_iter, progress)
    n = D.shape[0]
    stats = _sdp.Stats(solver_name)
    history = []
    # Certificates of candidate gains: "auto" picks Clarabel for small problems and
    # the KYP/Riccati path beyond (lurie_cert.kyp); an explicit SDP solver is kept.
    opts = {"solver": solver, "rho_tol": rho_tol, "margin": margin}

    circle = Multiplier("circle", 0)

    def say(msg):
        if progress is not None:
            progress(msg)

    def certify(K, m, *, near=None):
        sys_ = LurieSystem.from_network_error(K, D)
        kw = m.options()
        if near is not None:
            c = certify_rate(sys_, bracket=(max(0.0, near - 2 * rho_tol), min(1.0, near + 2 * rho_tol)),
                             **kw, **opts)
            if c.certified:
                return c
        return certify_rate(sys_, **kw, **opts)

    def joint(m, hi, improve):
        sdp = _GainSDP(D, m, structure, solver_name, stats, mode="joint")
        return _sdp.bisect(lambda r: sdp.attempt(r, margin), 0.0, hi, rho_tol, progress,
                       f"joint {m.kind} {structure}", improve=improve, probe_low=False)

    def alternate(K, cert, m):
        """P-step / K-step alternation from a certified gain; returns (K, cert)."""
        for it in range(max_iter):
            if not cert.certified:
                break
            # The K-step uses the multiplier class of the certificate's P.
            order = cert.multiplier.get("effective_order", 0) if m.kind == "zames-falb" else 0
            step_mult = Multiplier("zames-falb", order) if order else circle
            sdp = _GainSDP(D, step_mult, structure, solver_name, stats, mode="kstep", P_fixed=cert.lyapunov)
            res = _sdp.bisect(lambda r: sdp.attempt(r, margin), 0.0, cert.rate, rho_tol, progress,
                          f"K-step {it + 1}", improve=True, probe_low=False)
            if res is None:
                break
            new = certify(res["K"], m, near=res["rho"])
            history.append({"step": f"K-step {it + 1} ({m.kind})", "rate": new.rate})
            if not new.certified or new.rate > cert.rate - rho_tol:
                if new.certified and new.rate < cert.rate:
                    K, cert = res["K"], new
                break
            K, cert = res["K"], new
        return K, cert

    # --- closed forms (lurie_cert.spectral), for symmetric D (every network's D is)
    closed = None
    if closed_form and np.abs(D - D.T).max() <= 1e-12 * max(1.0, np.abs(D).max()):
        from .spectral import optimal_gain, optimal_scalar_gain

        if structure == "full":
            Kc = optimal_gain(D)[0]
            label = "closed form K = I - 2 (2I - D)^-1"
        else:
            Kc = optimal_scalar_gain(D)[0] * np.eye(n)
            label = "closed form best K = k I"
        cc = certify(Kc, mult if mult.order else circle)
        history.append({"step": label, "rate": cc.rate})
        if cc.certified:
            closed = (Kc, cc)
        if structure == "diagonal":
            Kd, bound = _scaled_diagonal_gain(D)
            # Worth a certificate only if its two-vertex lower bound beats the scalar gain.
            if Kd is not None and (closed is None or bound < closed[1].rate - rho_tol):
                cd = certify(Kd, mult if mult.order else circle)
                history.append({"step": "diagonal gain of the minimum-condition scaling", "rate": cd.rate})
                if cd.certified and (closed is None or cd.rate < closed[1].rate):
                    closed = (Kd, cd)
        # Full K: the closed form is the optimum of the circle synthesis (it
        # matches the Z = P K SDP; its rate equals its own vertex lower bound).
        # Scalar K: exact optimum over k.  Diagonal K: the SDP may improve on
        # the scalar closed form, for small problems only.
        if closed is not None and (structure != "diagonal" or n > _SDP_DIAGONAL_MAX):
            Kc, cc = closed
            return Synthesis(True, cc.rate, cc.lower_bound, Kc, cc, structure, tuple(history), None,
                             stats.as_dict())

    # --- circle synthesis
    K0 = np.zeros((n, n))
    cert0 = certify(K0, circle)
    history.append({"step": "K = 0 (circle)", "rate": cert0.rate})
    K, cert = K0, cert0
    if structure in ("full", "diagonal"):
        res = joint(circle, cert0.rate if cert0.certified else 1.0, improve=cert0.certified)
        if res is not None:
            c = certify(res["K"], circle, near=res["rho"])
            history.append({"step": f"joint circle {structure}", "rate": c.rate})
            if c.certified and (not cert.certified or c.rate < cert.rate):
                K, cert = res["K"], c
    if structure != "full":
        K, cert = alternate(K, cert, circle)
    say(f"circle synthesis: rate {cert.rate}")

    # --- Zames-Falb, started from the circle result
    if mult.order:
        zcert = certify(K, mult)
        history.append({"step": "circle gain (zames-falb)", "rate": zcert.rate})
        Kz = K
        if zcert.certified and structure == "full":
            res = joint(mult, zcert.rate, improve=True)
            if res is not None:
                c = certify(res["K"], mult, near=res["rho"])
                history.append({"step": "joint zames-falb full (block-diagonal P)", "rate": c.rate})
                if c.certified and c.rate < zcert.rate:
                    Kz, zcert = res["K"], c
        if zcert.certified and (structure != "full" or zcert.multiplier.get("effective_order", 0) > 0):
            Kz, zcert = alternate(Kz, zcert, mult)
        K, cert = Kz, zcert

    # --- the final gain, certified from scratch
    final = certify(K, mult if mult.order else circle, near=cert.rate if cert.certified else None)
    history.append({"step": "final certificate", "rate": final.rate})
    if cert.certified and (not final.certified or final.rate > cert.rate):
        final = cert  # same K, same checks: keep the better of two verified certificates
    if closed is not None and (not final.certified or closed[1].rate <= final.rate):
        K, final = closed
    reason = None if final.certified else final.reason
    return Synthesis(bool(final.certified), final.rate, final.lower_bound, K, final, structure,
                     tuple(history), reason, stats.as_dict())
