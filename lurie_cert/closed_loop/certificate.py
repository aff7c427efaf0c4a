"""Certificates of the lifted loop: global rates and invariant ellipsoids (the LMI path).

Certificates
------------
*Global* exponential stability with rate ρ: ``V(ξ) = ξ' P ξ`` with
``V(ξ_{k+1}) <= ρ² V(ξ_k)`` for every trajectory, verified in numpy with a
margin (:func:`lurie_cert.multipliers.dissipation_matrix`, or
:func:`lurie_cert.certify.certify_rate` for ``multiplier="circle"`` /
``"zames-falb"``).  With bounded inputs a global certificate needs a
Schur-stable plant: far from the origin the input is saturated and
``x_k ≈ A^k x_0``, so every global rate is at least ``ρ(A)``, and for
``ρ(A) >= 1`` there is none (an exponentially unstable plant cannot be
globally stabilised with bounded inputs; a marginally stable one decays at
best linearly).  ``ρ(A)`` is reported as a lower bound beside the vertex
bound.

*Regional*: where no global certificate exists or none is found, the
generalized sector condition (Tarbouriech, Garcia, Gomes da Silva &
Queinnec, *Stability and Stabilization of Linear Systems with Saturating
Actuators*, Springer 2011) ``φ_c (y_c - φ_c - θ C_c ξ) >= 0`` holds
wherever ``|θ C_c ξ| <= d_c = min(hi_c, -lo_c)``: if ``|y_c| <= d_c`` then
``φ_c = 0``; if ``y_c > hi_c`` then ``0 < φ_c = y_c - hi_c <= y_c - θ C_c ξ``.
A dissipation certificate with this supply makes every level set
``{ξ' P ξ <= β}`` inside the slab ``|θ C_c ξ| <= d_c`` invariant, with the
rate inside it (the largest such β is computed exactly from ``P``).
``θ = 0`` is the global sector; ``θ = 1`` keeps the first channel blocks in
their dead zones (near the origin no constraint is active, the network's
output is the unconstrained MPC law ``Y_f x`` and the loop is linear).
The ellipsoid is in the lifted state ``(x, w)``; ``region["x_radius"]``
is the radius of the ball of plant states from which the loop, started
cold at its first sample (``v^0 = 0``), is inside it.

Anchors: time-distributed optimisation (Liao-McPherson, Nicotra &
Kolmanovsky, Automatica 2020, arXiv 1903.02605) analyses the coupled
plant–optimiser system with input-to-state stability and establishes a
joint region of attraction for the state and the solution estimate; for
input-constrained linear MPC, Liao-McPherson, Skibik, Leung, Kolmanovsky &
Nicotra (arXiv 2009.12294) derive a bound on the optimiser iterations per
sample that guarantees closed-loop stability.  Those are small-gain bounds
on the iterations; here the plant and the ``J`` layers are one Lurie
system and the certificate is one LMI with its rate, in the spirit of the
IQC analysis of algorithms (Lessard, Recht & Packard 2016) closed around
a plant.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import _sdp
from .._util import check_choice, jsonable
from ..errors import InputError
from ..mpc import MPCProblem
from .lift import (ClosedLoop, NotStraddling, StateDependentThresholds, _flag, _progress_iv, _readonly,
                   closed_loop)
from .sdp import _LoopSDP, _margin_of, _region_level, _verify_or_repair, verify_loop_point

__all__ = ["ClosedLoopCertificate", "certify_closed_loop", "MULTIPLIERS", "MAX_CHANNELS"]

#: Multipliers of :func:`certify_closed_loop`.
MULTIPLIERS = ("repeated", "circle", "zames-falb")
#: Refuse SDPs larger than this many channels (the LMI has 2 n_state + channels rows).
MAX_CHANNELS = 400
_THETAS = (1.0, 0.75, 0.5)


# --------------------------------------------------------------------------
# the certificate


@dataclass(frozen=True)
class ClosedLoopCertificate:
    """Result of :func:`certify_closed_loop`.

    Attributes
    ----------
    certified : bool
        True when a verified certificate (global, or regional with
        ``region``) with ``rate < 1`` was found.
    rate : float or None
        ``V(ξ_{k+1}) <= rate² V(ξ_k)`` with ``V(ξ) = ξ' P ξ`` (inside the
        region when regional).
    lower_bound : float
        A lower bound on the rate reported.  Global (or not certified): the
        largest of the vertex lower bound (linear gains in the class) and,
        with all inputs bounded, ``ρ(A)`` (far from the origin the input is
        saturated, so every global rate is at least that).  Regional: the
        loop's spectral radius at the origin (no constraint active there,
        and the region contains a neighbourhood of it).
    vertex_lower_bound : float
        The vertex lower bound of the lifted slope class.
    layers_per_step : int or None
    warm_start : bool
    region : dict or None
        None for a global certificate; else the invariant ellipsoid
        ``{ξ : ξ' P ξ <= 1}`` (``lyapunov`` is that ``P``), its ``theta``,
        ``x_radius`` and a ``description``.
    reason : str or None
    multiplier : str
    lyapunov : ndarray or None
    margins : dict
    simulated_rate : float or None
        Slowest per-sample decay of simulated trajectories of the actual
        network loop in the certificate's norm, ``max (||ξ_k||_P /
        ||ξ_0||_P)^(1/k)``: it can never exceed a certified rate.
    plant_spectral_radius : float
    notes : tuple of str
    loop : ClosedLoop or None
    """

    certified: bool
    rate: float | None
    lower_bound: float
    layers_per_step: int | None
    warm_start: bool
    region: dict | None
    reason: str | None
    multiplier: str
    lyapunov: np.ndarray | None
    margins: dict
    solver: dict
    simulated_rate: float | None
    plant_spectral_radius: float
    notes: tuple = ()
    loop: ClosedLoop | None = field(default=None, repr=False, compare=False)
    bound_constant: float = 1.0
    point: dict | None = field(default=None, repr=False, compare=False)
    vertex_lower_bound: float | None = None

    def __post_init__(self):
        if self.lyapunov is not None:
            object.__setattr__(self, "lyapunov", _readonly(self.lyapunov))

    @property
    def status(self) -> str:
        """``"certified"`` (global), ``"regional"`` (only inside ``region``) or ``"not_certified"``:
        the CLI's status words, as ``certify`` uses them."""
        if not self.certified:
            return "not_certified"
        return "regional" if self.region is not None else "certified"

    @property
    def regional(self) -> bool:
        """True for a regional certificate (an invariant ellipsoid), False for a global one or none."""
        return self.region is not None

    def norm(self, xi: np.ndarray) -> np.ndarray:
        """``||ξ||_P`` (rows of a 2-D array each)."""
        P = self.lyapunov
        xi = np.asarray(xi, dtype=float)
        return np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", xi, P, xi), 0.0))

    def contains(self, x0: np.ndarray, v0: np.ndarray | None = None) -> bool:
        """True if the loop started at ``x0`` (network from ``v0``) is inside the certified set."""
        if not self.certified:
            return False
        if self.region is None:
            return True
        xi = self.loop.initial_state(x0, v0)
        return bool(self.norm(xi) <= 1.0)

    def summary(self) -> str:
        """The certificate for people: kind, rate, region or reason, bounds and margins."""
        what = self.loop.label if self.loop is not None else "closed loop"
        lines = []
        if self.certified:
            kind = "regional" if self.region is not None else "global"
            lines.append(f"CERTIFIED ({kind}): {what}: rate {self.rate:.6g} per sample "
                         f"({self.multiplier} multiplier)")
            if self.region is None:
                c = "" if self.bound_constant == 1.0 else f"{self.bound_constant:.4g} "
                lines.append(f"  ||xi_k||_P <= {c}{self.rate:.6g}^k ||xi_0||_P for every initial state; "
                             f"lower bound {self.lower_bound:.6g}")
            else:
                lines.append("  " + self.region["description"])
                lines.append(f"  lower bound {self.lower_bound:.6g} (the loop's rate at the origin)")
            lines.append(f"  margins: LMI {self.margins.get('lmi', float('nan')):.2e}, "
                         f"P {self.margins.get('lyapunov', float('nan')):.2e}")
        else:
            lines.append(f"NOT CERTIFIED: {what}: {self.reason}")
            lines.append(f"  lower bound {self.lower_bound:.6g}")
        lines.append(f"  plant spectral radius rho(A) = {self.plant_spectral_radius:.6g}")
        if self.simulated_rate is not None:
            lines.append(f"  simulated worst decay of the actual network loop: {self.simulated_rate:.6g}")
        lines.extend(f"  {n}" for n in self.notes)
        return "\n".join(lines)

    def to_json(self) -> dict:
        """Strict-JSON data: ``status``, ``certified``, ``rate``, ``layers_per_step``, ``warm_start``,
        ``region`` (None when global), ``lower_bound``, ``reason``, then the details."""
        out = {
            "status": self.status,
            # true for a global certificate only: a regional one holds inside `region` alone
            "certified": self.status == "certified",
            "rate": self.rate,
            "layers_per_step": self.layers_per_step,
            "warm_start": bool(self.warm_start),
            "region": self.region,
            "lower_bound": self.lower_bound,
            "vertex_lower_bound": self.vertex_lower_bound,
            "reason": self.reason,
            "multiplier": self.multiplier,
            "lyapunov": self.lyapunov,
            "margins": self.margins,
            "solver": self.solver,
            "simulated_rate": self.simulated_rate,
            "plant_spectral_radius": self.plant_spectral_radius,
            "bound_constant": self.bound_constant,
            "notes": list(self.notes),
        }
        if self.loop is not None:
            loop = self.loop
            out.update({"saturate": bool(loop.saturate), "channels": int(loop.n_channels),
                        "lifted_states": int(loop.n_state), "scaling": loop.net.scaling,
                        "scale": np.asarray(loop.net.scale, float), "units": int(loop.net.n_units),
                        "gain": np.asarray(loop.gain, float)})
            out.update(self._document())
        return jsonable(out)

    def _document(self) -> dict:
        """The certificate-document keys (schema, kind ``closed-loop``, the problem, the loop, one LMI
        region) that ``lurie-cert verify`` re-checks; only for a verified ``repeated``-multiplier point
        (the circle and Zames-Falb paths certify the lifted Lurie system with ``certify``)."""
        if not self.certified or self.point is None or "N" not in self.point:
            return {}
        from ..gainfile import qp_fingerprint
        from ..mpc import condense
        from ..verify import SCHEMA, problem_document

        loop, pt = self.loop, self.point
        member = {"method": "lmi-ellipsoid", "multiplier": self.multiplier, "rate": float(self.rate),
                  "lyapunov": np.asarray(self.lyapunov, float), "region": None if self.region is None else "ellipsoid",
                  "x_radius": None if self.region is None else self.region["x_radius"],
                  "theta": float(pt.get("theta", 0.0)), "N": [np.asarray(n, float) for n in pt["N"]],
                  "tau": None if pt.get("tau") is None else np.asarray(pt["tau"], float),
                  "error_reach": 0.0, "ultimate_bound": 0.0}
        return {"schema": SCHEMA, "kind": "closed-loop", "eps": 0.0, "ultimate_bound": 0.0,
                "method": "lmi-ellipsoid", "regions": [member], "problem": problem_document(loop.problem),
                "fingerprint": qp_fingerprint(condense(loop.problem)),
                "loop": {"layers_per_step": loop.layers_per_step, "warm_start": bool(loop.warm_start),
                         "saturate": bool(loop.saturate), "gain": np.asarray(loop.gain, float),
                         "scale": np.asarray(loop.net.scale, float)},
                "moves": "the network's own moves (the lifted loop is exact: no per-move error)"}


def _spectral_radius(M):
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


def _pick_solver(solver, loop):
    """The package's solver choice (:func:`lurie_cert._sdp.pick_solver`) for the loop's LMI, whose
    direct form has ``lifted states + channels`` rows; the name is checked first."""
    check_choice(solver, ("auto", *_sdp.SOLVERS), "solver")
    return _sdp.pick_solver(solver, cone_rows=loop.n_state + loop.n_channels)


def _initial_map(loop):
    """``L`` with ``ξ_0 = L x_0`` when the first (cold) evaluation stays in its dead zones, and the
    rows ``M`` (with their margins ``d``) that must stay within ``d`` for that.

    Warm start: ``w_0 = v^J(x_0)`` from ``v^0 = 0``; in the dead zones ``σ = 0``
    so ``v^{j+1} = K v^j + (I - K) Zx x``, linear in ``x_0``.
    """
    n = loop.n_plant
    if not loop.warm_start or loop.exact:
        return np.eye(n), np.zeros((0, n)), np.zeros(0)
    net, K = loop.net, np.asarray(loop.gain)
    p = net.n_units
    Z = np.asarray(net.Zx)
    v = np.zeros((p, n))
    rows = []
    for _ in range(loop.layers_per_step):
        v = K @ v + (np.eye(p) - K) @ Z
        rows.append(v)
    d = np.tile(np.minimum(np.asarray(net.hi0), -np.asarray(net.lo0)), len(rows))
    return np.vstack([np.eye(n), v]), np.vstack(rows), d


def _x_radius(P, L, M, d):
    """Radius of the ball of plant states whose lifted start ``L x`` lies in ``{ξ'Pξ <= 1}``,
    within the dead-zone region of the first evaluation (rows ``M``, margins ``d``)."""
    lam = float(np.linalg.eigvalsh(L.T @ P @ L)[-1])
    r = 1.0 / math.sqrt(lam) if lam > 0 else math.inf
    if M.shape[0]:
        nrm = np.linalg.norm(M, axis=1)
        with np.errstate(divide="ignore"):
            r = min(r, float(np.min(np.where(nrm > 0, d / nrm, np.inf))))
    return r


def _simulated_rate(loop, P, starts, steps, const=1.0):
    """Slowest ``(||ξ_k||_P / (c ||ξ_0||_P))^(1/k)`` over simulated trajectories of the actual loop.

    A certificate ``||ξ_k||_P <= c ρ^k ||ξ_0||_P`` means this never exceeds ρ.
    """
    worst = 0.0
    for xi0 in starts:
        traj = loop.simulate(None, steps, xi0=xi0)
        v = np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", traj.xi, P, traj.xi), 0.0))
        if v[0] <= 0:
            continue
        k = np.arange(1, v.size)
        ratio = v[1:] / (const * v[0])
        pos = ratio > 0
        if pos.any():
            worst = max(worst, float(np.max(ratio[pos] ** (1.0 / k[pos]))))
    return worst


def certify_closed_loop(problem: MPCProblem, *, layers_per_step: int | None, warm_start: bool = True,
                        gain: float | np.ndarray = 0.0, scaling: str | np.ndarray = "jacobi",
                        multiplier: str = "repeated", saturate: bool = True, regional: bool = True,
                        regional_rate: float | None = None, rate_tol: float = 1e-3, margin: float = 1e-8,
                        solver: str = "auto", simulate: bool = True, seed: int = 0,
                        progress: Callable[[str], Any] | None = None,
                        deadline: float | None = None) -> ClosedLoopCertificate:
    """Certify the closed loop of ``problem``'s plant under a ``J``-layer network.

    Parameters
    ----------
    problem : MPCProblem
        Input bounds only.
    layers_per_step : int or None
        Layers per sample (None: the exact MPC loop).
    warm_start : bool, optional
        Carry the last iterate across samples (default) or restart from 0.
    gain : float or array_like, optional
        Unrolling gain ``K`` (default 0).
    scaling : str or array, optional
        Row scaling of the units (default ``"jacobi"``).
    multiplier : {"repeated", "circle", "zames-falb"}, optional
        ``"repeated"`` (default): pairwise slope constraints between channels
        that apply the same function, plus the circle terms; never worse
        than ``"circle"``.  ``"circle"`` and ``"zames-falb"`` run
        :func:`lurie_cert.certify.certify_rate` on :meth:`ClosedLoop.lurie`
        (global certificates only).
    saturate : bool, optional
        Clip the first move to the input bounds (default).
    regional : bool, optional
        Look for a regional certificate when no global one exists or is
        found (default True).
    regional_rate : float, optional
        The rate at which the regional ellipsoid is maximised; default
        halfway between the loop's rate at the origin and 1.
    rate_tol, margin : float, optional
        Bisection tolerance on the global rate; relative margin of the
        numpy verification.
    solver : {"auto", "clarabel", "scs"}, optional
    simulate : bool, optional
        Measure the simulated worst decay of the actual network loop in the
        certificate's norm (default True).
    seed : int, optional
    progress : callable, optional
        Called with one-line strings.
    deadline : float, optional
        A ``time.monotonic()`` value after which no further SDP is solved
        (what was verified by then is kept; the reason says the budget ended).

    Returns
    -------
    ClosedLoopCertificate
    """
    rate_tol, margin, regional_rate = _certify_iv(multiplier, regional, regional_rate, rate_tol, margin,
                                                  simulate, seed, progress)
    A = np.asarray(problem.A, float) if hasattr(problem, "A") else None
    rho_a = _spectral_radius(A) if A is not None else math.nan
    try:
        loop = closed_loop(problem, layers_per_step=layers_per_step, warm_start=warm_start, gain=gain,
                           scaling=scaling, saturate=saturate)
    except (StateDependentThresholds, NotStraddling) as exc:
        return ClosedLoopCertificate(False, None, 1.0, layers_per_step, bool(warm_start), None, str(exc),
                                     multiplier, None, {}, {}, None, rho_a)
    solver_name = _pick_solver(solver, loop)
    if loop.n_channels > MAX_CHANNELS:
        return ClosedLoopCertificate(
            False, None, 1.0, loop.layers_per_step, loop.warm_start, None,
            f"the lifted loop has {loop.n_channels} channels ({loop.layers_per_step} layers x "
            f"{loop.net.n_units} units + {loop.bounded_inputs.size}); the SDP here is limited to "
            f"{MAX_CHANNELS}: use fewer layers per sample", multiplier, None, {}, {}, None, rho_a, (), loop)
    stats = {"name": solver_name, "n_solves": 0, "solve_time": 0.0}
    notes = []

    def say(msg):
        if progress is not None:
            progress(msg)

    def out_of_time():
        return deadline is not None and time.monotonic() > deadline

    # ---- lower bounds: linear gains in the class certified; with all inputs bounded, ρ(A)
    rho_origin = _spectral_radius(loop.A)  # every channel in its dead zone: the loop at the origin
    lb_vertex = _class_lower_bound(loop, multiplier)
    bounded_all = loop.saturate and loop.bounded_inputs.size == loop.problem.m
    lower = max(lb_vertex, rho_a if bounded_all else 0.0)
    if not loop.exact:
        # With every unit active the layer map is v -> (K + (I - K) D) v + ...: if that is not a
        # contraction the iteration diverges there, and J layers are no approximation of the MPC
        # (the certificate is still about this network's loop).
        p = loop.net.n_units
        K = np.asarray(loop.gain)
        rho_layer = _spectral_radius(K + (np.eye(p) - K) @ np.asarray(loop.net.D))
        if rho_layer >= 1.0:
            notes.append(f"the network's layer map with every unit active has spectral radius "
                         f"{rho_layer:.6g} >= 1 at this gain: its iteration diverges there, so J layers do "
                         f"not approximate the MPC (try --gain with lurie_cert.spectral.optimal_scalar_gain)")

    global_reason = None
    if bounded_all and rho_a >= 1.0:
        what = "exponentially unstable" if rho_a > 1.0 + 1e-12 else "not asymptotically stable"
        global_reason = (f"no global certificate can exist: the plant is open-loop {what} "
                         f"(rho(A) = {rho_a:.6g} >= 1) and its inputs are bounded, so far from the "
                         f"origin the saturated input cannot stabilise it; only regional stability "
                         f"can hold")
    elif lb_vertex >= 1.0:
        global_reason = (f"no global certificate with the {multiplier} multiplier can exist: a linear "
                         f"gain in its class gives the lifted loop spectral radius {lb_vertex:.6g} >= 1")

    def refuse(reason):
        return ClosedLoopCertificate(False, None, lower, loop.layers_per_step, loop.warm_start, None,
                                     reason, multiplier, None, {}, stats, None, rho_a, tuple(notes), loop,
                                     vertex_lower_bound=lb_vertex)

    best = None  # (rate, P, margins, region, multiplier label, bound constant)
    if global_reason is None:
        say(f"{loop.label}: global certificate ({multiplier})")
        best = _global(loop, multiplier, lower, rate_tol, margin, solver_name, stats, say, out_of_time)
        if best is None:
            global_reason = (f"no verified global certificate with the {multiplier} multiplier "
                             f"(bisection on the rate in ({lower:.4g}, 1) to {rate_tol:g})")
    if best is None and not regional:
        return refuse(global_reason)
    if best is None:
        if rho_origin >= 1.0:
            return refuse(f"{global_reason}; and no regional certificate exists either: the loop at the "
                          f"origin (no constraint active) has spectral radius {rho_origin:.6g} >= 1")
        rate_r = 0.5 * (1.0 + rho_origin) if regional_rate is None else float(regional_rate)
        if rate_r <= rho_origin:
            raise InputError(f"regional_rate {rate_r:g} is not above the loop's rate at the origin "
                             f"{rho_origin:.6g} (no constraint active): no certificate can give it")
        say(f"{loop.label}: regional certificate at rate {rate_r:.6g}")
        best = _regional(loop, multiplier, rate_r, margin, solver_name, stats, say, out_of_time)
        if best is None:
            spent = " (the time budget ended the search)" if out_of_time() else ""
            return refuse(f"{global_reason}; and no verified regional certificate at rate {rate_r:.6g}{spent}")
        notes.append(global_reason)
    rate, P, margins, region, mult_label, const, point = best
    sim = None
    if simulate:
        # the exact loop solves one QP per sample: fewer, shorter trajectories
        starts = _simulation_starts(loop, P, region, seed=seed, count=6 if loop.exact else 24)
        sim = _simulated_rate(loop, P, starts, 40 if loop.exact else 120 if region is not None else 60, const)
        if sim > rate * (1 + 1e-9) + 1e-12:
            # A simulated trajectory slower than a verified rate would be a bug in the
            # lifting or the check: never report such a certificate.
            return refuse(f"internal check failed: a simulated trajectory of the actual network loop "
                          f"decays at {sim:.9g} per sample, slower than the verified rate {rate:.9g}; "
                          f"refusing to certify")
    if const != 1.0:
        notes.append(f"Zames-Falb: ||xi_k||_P <= {const:.4g} rate^k ||xi_0||_P (filter started at zero)")
    return ClosedLoopCertificate(True, float(rate), lower if region is None else rho_origin,
                                 loop.layers_per_step, loop.warm_start, region, None, mult_label, P, margins,
                                 stats, sim, rho_a, tuple(notes), loop, const, point, lb_vertex)


def _number(value, name):
    if isinstance(value, bool):
        raise InputError(f"{name}: expected a number, found {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, found {value!r}") from None


def _certify_iv(multiplier, regional, regional_rate, rate_tol, margin, simulate, seed, progress):
    """The options of :func:`certify_closed_loop` (the loop's own are checked by :func:`closed_loop`)."""
    if multiplier not in MULTIPLIERS:
        raise InputError(f"multiplier: expected one of {', '.join(MULTIPLIERS)}, found {multiplier!r}")
    _flag(regional, "regional")
    _flag(simulate, "simulate")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"seed: expected an integer, found {seed!r}")
    _progress_iv(progress)
    rate_tol, margin = _number(rate_tol, "rate_tol"), _number(margin, "margin")
    if not (0 < rate_tol < 0.5):
        raise InputError(f"rate_tol: expected a number in (0, 0.5), found {rate_tol}")
    if not (0 < margin < 1e-2):
        raise InputError(f"margin: expected a relative margin in (0, 1e-2), found {margin}")
    if regional_rate is not None:
        regional_rate = _number(regional_rate, "regional_rate")
        if not (0 < regional_rate < 1):
            raise InputError(f"regional_rate: expected a number in (0, 1), found {regional_rate}")
    return rate_tol, margin, regional_rate


def _class_lower_bound(loop, multiplier):
    """Largest spectral radius of the lifted loop over linear gains in the class certified.

    ``"circle"`` / ``"zames-falb"`` treat every channel as its own function:
    diagonal gains ``S`` in ``{0, 1}^channels``
    (:func:`lurie_cert.certify.vertex_lower_bound`).  ``"repeated"`` knows that
    the channels of a group apply one function ``g``; ``g(z) = s z`` with
    ``s`` in [0, 1] is in its class, one ``s`` per group, so its vertices are
    ``{0, 1}^groups`` (a diagonal ``S`` that mixes slopes within a group is
    not one function and is no lower bound for it).
    """
    from ..certify import vertex_lower_bound

    if loop.exact:
        # the implicit channel: g linear with slope s gives y* = (I - s D)^-1 ζ(x) (s < 1 here)
        return _spectral_radius(loop.A)
    if multiplier != "repeated":
        return vertex_lower_bound(loop.lurie())
    system = loop.lurie()
    groups = np.unique(loop.group)
    best = 0.0
    for bits in range(2 ** min(groups.size, 12)):
        s = np.zeros(loop.n_channels)
        for i, g in enumerate(groups):
            if (bits >> i) & 1:
                s[loop.group == g] = 1.0
        best = max(best, _spectral_radius(system.gain_system(s)))
    return best


def _simulation_starts(loop, P, region, *, seed, count=24):
    """Initial lifted states for the simulated worst decay.

    Regional: random points of the ellipsoid (half of them near its
    boundary).  Global: random directions at sizes from 0.1 to 100 times
    the size at which a channel leaves its dead zone, so that the
    saturated regime is exercised.
    """
    rng = np.random.default_rng(seed)
    Z = rng.standard_normal((count, loop.n_state))
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    if region is not None:
        ev, U = np.linalg.eigh(P)
        R = U / np.sqrt(ev)  # ξ = R z maps the unit ball onto {ξ'Pξ <= 1}
        return (Z * rng.uniform(0.5, 1.0, size=(count, 1))) @ R.T
    d = np.array([_margin_of(a, b) for a, b in zip(loop.lo, loop.hi)])
    c = np.linalg.norm(loop.C, axis=1)
    ok = np.isfinite(d) & (d > 0) & (c > 0)
    base = float(np.max(d[ok] / c[ok])) if ok.any() else 1.0
    return Z * base * 10.0 ** rng.uniform(-1.0, 2.0, size=(count, 1))


def _global(loop, multiplier, lower, rate_tol, margin, solver_name, stats, say, out_of_time):
    if multiplier in ("circle", "zames-falb"):
        from ..certify import certify_rate

        try:
            system = loop.lurie()
        except InputError as exc:
            raise InputError(f"the {multiplier} path needs a well-posed Lurie system: {exc}; use "
                             f"multiplier='repeated'") from None
        cert = certify_rate(system, multiplier=multiplier, fir_order=1, rho_tol=rate_tol,
                            margin=margin, progress=say)
        stats["n_solves"] += cert.solver.get("n_solves", 0)
        stats["solve_time"] += cert.solver.get("solve_time", 0.0)
        stats["name"] = cert.solver.get("name")
        if not cert.certified:
            return None
        if cert.multiplier.get("effective_order", 0):
            # Zames-Falb: V is on (ξ, filter); with the filter started at zero
            # ||ξ_k||_Pxx <= c ρ^k ||ξ_0||_Pxx (lurie_cert.certify, bound_constant).
            n = loop.n_state
            Pxx = np.asarray(cert.lyapunov)[:n, :n]
            return (cert.rate, 0.5 * (Pxx + Pxx.T), cert.margins, None, "zames-falb",
                    float(cert.bound_constant), {"certificate": cert})
        return cert.rate, np.asarray(cert.lyapunov), cert.margins, None, multiplier, 1.0, {"certificate": cert}
    sdp = _LoopSDP(loop, repeated=True, theta=0.0, objective="slack", solver=solver_name)

    def attempt(rho):
        if out_of_time():
            return None
        run = sdp.solve(rho)
        stats["n_solves"] += 1
        stats["solve_time"] += run.seconds
        if not run.ok or not _sdp.slack_positive(sdp.t):
            say(f"  rate {rho:.6f}: not certified ({run.status})")
            return None
        pt = sdp.point()
        r, margins = _verify_or_repair(loop, pt, rho, margin)
        return None if r is None else {"rho": r, "P": pt["P"], "margins": margins, "point": pt}

    top = attempt(1.0 - 1e-6)
    if top is None:
        return None
    # the rate bisection of the package (feasibility is monotone in the rate)
    found = _sdp.bisect(attempt, lower, top["rho"], rate_tol, say, "  closed loop")
    best = top if found is None or found["rho"] >= top["rho"] else found
    return best["rho"], best["P"], best["margins"], None, "repeated", 1.0, best["point"]


def _regional(loop, multiplier, rate, margin, solver_name, stats, say, out_of_time):
    """Largest verified invariant ellipsoid at ``rate`` over θ in a grid (module docstring)."""
    L, M, d = _initial_map(loop)
    rho_origin = _spectral_radius(loop.A)
    best = None
    for theta in _THETAS:
        if out_of_time():
            say("  the time budget is spent: no further regional solve")
            break
        sdp = _LoopSDP(loop, repeated=multiplier == "repeated", theta=theta, objective="region", L=L,
                       solver=solver_name)
        # Solve a little below the rate asked and verify at the rate asked: the
        # point then has margin in the state directions too.
        run = sdp.solve(rate - 0.1 * (rate - rho_origin))
        stats["n_solves"] += 1
        stats["solve_time"] += run.seconds
        if not run.ok:  # the package's status policy: "optimal" only
            say(f"  theta {theta:g}: {run.status}")
            continue
        pt = sdp.point()
        if pt is None:
            continue
        r, margins = _verify_or_repair(loop, pt, rate, margin)
        if r is None:
            say(f"  theta {theta:g}: verification failed (LMI margin {margins['lmi']:.2e})")
            continue
        beta = _region_level(loop, pt["P"], theta)
        if not (np.isfinite(beta) and beta > 0):
            continue
        # Region {ξ' P_reg ξ <= 1}: (LMI) is homogeneous in (P, N, τ), so the whole
        # point is divided by β and still verifies (checked again below); β is shrunk
        # by 1e-7 so that the ellipsoid stays inside the slabs when re-checked in rounding.
        s = (1.0 + 1e-7) / beta
        point = {"P": pt["P"] * s, "N": [N * s for N in pt["N"]],
                 "tau": None if pt["tau"] is None else pt["tau"] * s, "theta": theta, "rate": r}
        ok, margins = verify_loop_point(loop, point, r, margin)
        if not ok or not _region_level(loop, point["P"], theta) >= 1.0:
            continue
        rx = _x_radius(point["P"], L, M, d)
        say(f"  theta {theta:g}: verified at rate {r:.6g}, x-radius {rx:.4g}")
        if best is None or rx > best[0]:
            best = (rx, theta, point["P"], margins, point)
    if best is None:
        return None
    rx, theta, P_reg, margins, point = best
    state = "(x, w), w the network's last iterate" if loop.warm_start and not loop.exact else "x"
    region = {
        "kind": "ellipsoid",
        "state": state,
        "lyapunov": P_reg.tolist(),
        "theta": theta,
        "x_radius": rx,
        "rate_at_origin": _spectral_radius(loop.A),
        "description": (
            f"regional: inside the ellipsoid xi' P xi <= 1 in the lifted state {state} the loop stays "
            f"and contracts at rate {point['rate']:.6g} per sample (generalized sector condition with theta = "
            f"{theta:g}: |theta C_c xi| <= d_c keeps each unit within its local sector); it contains "
            f"every plant state with ||x0||_2 <= {rx:.4g} started cold (v0 = 0) at the first sample"),
    }
    return point["rate"], P_reg, margins, region, multiplier if multiplier == "repeated" else "circle", 1.0, point
