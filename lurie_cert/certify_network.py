"""Certificates for the unrolled network of an MPC problem.

Global: the error dynamics ``e+ = K e + (I-K) D φ~(e)`` with φ~ slope
restricted in [0, 1] (docs/design-notes.md §1), certified by
:func:`lurie_cert.certify.certify_rate` over the whole slope class.  Where
``D`` has an eigenvalue 1 no global certificate can exist (§2) and we say
why instead.

Regional (state constraints, where the global class is always obstructed):
at a fixed point ``v*(x)`` a unit strictly inside its dead zone, at
distance ``d_i`` from its thresholds, has ``φ~_i(e_i) = 0`` for
``|e_i| < d_i``; a unit strictly outside has ``φ~_i(e_i) = e_i`` there.
So inside the ellipsoid ``||e||_P <= r`` with ``r sqrt((P^-1)_ii) <= d_i``
the error obeys the *reduced* Lurie system

    e+ = (K + (I-K) D S_A) e + (I-K) D_U φ~_U(C_U e)

where ``S_A`` selects the active units and ``U`` the degenerate ones
(``d_i = 0``, which keep the full slope class).  A circle certificate of
the reduced system with matrix ``P`` makes the ellipsoid invariant and
gives the rate there.  We certify this per active set met on sampled
states of the constraint box, and report it as regional: ``region`` gives
the box, each active set, its rate and the radius of the ellipsoid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._util import check_choice
from .errors import InputError
from .exact import fixed_point
from .network import as_gain, implicit_network, obstruction

__all__ = ["NetworkCertificate", "certify_network", "regional_certificate"]


@dataclass(frozen=True)
class NetworkCertificate:
    """Certificate (or refusal) for an unrolled network."""

    certified: bool
    rate: float | None
    lower_bound: float
    formulation: str
    scaling: str
    gain: np.ndarray
    certificate: Any
    reason: str | None
    region: dict | None = None
    obstruction: Any = None
    extra: dict = field(default_factory=dict)
    net: object | None = field(default=None, repr=False, compare=False)
    problem: object | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict:
        """The certificate document (schema ``lurie-cert-certificate/1``, :mod:`lurie_cert.verify`).

        Besides the claim (rate, Lyapunov matrix, multiplier coefficients),
        it names the network exactly: the problem, its fingerprint, the
        formulation, the scaling vector, D and the gain, so that
        ``lurie-cert verify`` can re-check it in numpy.
        """
        base = self.certificate.to_json() if self.certificate is not None else {}
        out = {
            **base,
            "status": self.extra.get("status", "certified" if self.certified else "not_certified"),
            "certified": bool(self.certified),
            "rate": self.rate,
            "lower_bound": self.lower_bound,
            "multiplier": base.get("multiplier", {"kind": self.extra.get("multiplier", "circle")}),
            "lyapunov": base.get("lyapunov"),
            "reason": self.reason,
            "region": self.region,
            "formulation": self.formulation,
            "scaling": self.scaling,
            "units": int(self.gain.shape[0]),
            "gain": self.gain.tolist(),
            "obstruction": None if self.obstruction is None else self.obstruction.to_json(),
        }
        if self.net is not None:
            from .verify import network_fields

            out.update(network_fields(self.net, self.gain, problem=self.problem))
        out.update({k: v for k, v in self.extra.items() if k not in out})
        return out

    def summary(self) -> str:
        head = (f"network: {self.formulation} formulation, {self.gain.shape[0]} units, "
                f"{self.scaling} scaling")
        if self.extra.get("gain_note"):
            head += "\n" + self.extra["gain_note"]
        if self.region is not None and self.region.get("kind") == "local" and not self.certified:
            r = self.region
            lines = [f"LOCAL CERTIFICATES ONLY (no global certificate can exist): {r['states_covered']} of "
                     f"{r['states_feasible']} sampled states of the box "
                     + " x ".join(f"[{a:g}, {b:g}]" for a, b in zip(*r["state_box"])) + " covered",
                     head, f"why: {self.reason}", r["description"]]
            if r["local_rate_max"] is not None:
                lines.append(f"local rates up to {r['local_rate_max']:.6g} (each only inside its ellipsoid; "
                             f"details per active set in the JSON 'region')")
            return "\n".join(lines)
        if self.certified:
            kind = "regional" if self.region is not None else "global"
            lines = [head, f"CERTIFIED ({kind}): rate {self.rate:.6g}, lower bound {self.lower_bound:.6g}"]
            if self.certificate is not None:
                lines.append(self.certificate.summary())
            if self.region is not None:
                lines.append(self.region["description"])
                for g in self.region["active_sets"]:
                    lines.append(f"  active set ({len(g['active'])} active units, {g['states']} sampled states): "
                                 f"rate {g['rate']:.4g}, ellipsoid radius >= {g['radius_min']:.3g}")
        else:
            lines = [head, f"NOT CERTIFIED: {self.reason}", f"lower bound {self.lower_bound:.6g}"]
        return "\n".join(lines)


def _system(K, D):
    from .lurie import LurieSystem

    return LurieSystem.from_network_error(K, D)


def _gain(gain, p):
    if gain is None:
        return np.zeros((p, p))
    try:
        return as_gain(gain, p)
    except InputError as exc:
        raise InputError(f"{exc} (the network has {p} units)") from None


#: ``scaling="auto"`` of certify_network: the candidates, by resolved name.
#: K = 0 and K = k I certify best with the arithmetic centring (docs/design-notes.md §4).
_AUTO = (("jacobi", "jacobi", "arithmetic"), ("min-condition (arithmetic)", "auto", "arithmetic"))


def _candidates(problem, formulation, scaling, gain):
    """``(net, K)`` per candidate network, each net named by the scaling actually used."""
    from .gainfile import GainFile
    from .mpc import as_qp

    if isinstance(gain, GainFile):
        # the gain's own network: its formulation and scaling vector, checked against the problem
        base = implicit_network(problem, formulation=gain.formulation, scaling="none")
        gain.check_problem(as_qp(problem), base.n_units)
        net = base.with_scale(gain.scale, gain.scaling)
        return [(net, np.array(gain.K, dtype=float))]
    if isinstance(scaling, str) and scaling == "auto":
        specs = _AUTO
    elif isinstance(scaling, str):
        specs = ((scaling, scaling, "arithmetic"),)
    else:
        specs = (("custom", scaling, "arithmetic"),)
    return [(net.with_scale(net.scale, label), None)
            for label, name, centring in specs
            for net in [implicit_network(problem, formulation=formulation, scaling=name, centring=centring)]]


def certify_network(problem, *, gain=None, multiplier="circle", fir_order=1,
                           formulation="merged", scaling="auto", solver="auto", progress=None,
                           states=None, time_budget=60.0) -> NetworkCertificate:
    """Certify the unrolled network of ``problem`` with gain ``gain``.

    Parameters
    ----------
    problem : MPCProblem or QP
    gain : None, number, array, str or GainFile
        None: K = 0; a number k: K = k I; a vector: diag(K); a matrix: K
        itself.  A :class:`lurie_cert.gainfile.GainFile`
        carries its network: its formulation and scaling vector are used
        (``formulation`` and ``scaling`` are ignored), and a gain made for
        another problem or unit count is refused (:class:`InputError`).
    scaling : {"auto", "jacobi", "none"} or array
        ``"auto"`` certifies with the Jacobi scaling and with the
        minimum-condition-number scaling (arithmetic centring) and keeps the
        better verified rate.

    Where no global certificate can exist, the result says why; with state
    constraints it carries a regional certificate instead.  The result's
    ``scaling`` names the scaling actually used (``none``, ``jacobi``,
    ``min-condition (arithmetic)``, ``min-condition (geometric)`` or that of
    the gain file), and its JSON carries the vector.

    Returns
    -------
    NetworkCertificate
    """
    from .certify import _CERTIFY_SOLVERS, certify_rate, vertex_lower_bound
    from .multipliers import Multiplier
    from .network import FORMULATIONS, SCALINGS

    Multiplier.from_options(multiplier, fir_order)  # the one validation of multiplier= and fir_order=
    check_choice(solver, _CERTIFY_SOLVERS, "solver")
    check_choice(formulation, FORMULATIONS, "formulation")
    if isinstance(scaling, str):
        check_choice(scaling, SCALINGS, "scaling")
    best = None
    for net, K in _candidates(problem, formulation, scaling, gain):
        label = net.scaling
        K = _gain(gain, net.n_units) if K is None else K
        obs = obstruction(net)
        if obs is not None:
            if net.state_dependent and net.formulation == "merged":
                from .gainfile import GainFile

                if scaling == "auto" and not isinstance(gain, GainFile):
                    # the network build uses here: lambda_max(I - D) = 1
                    net = implicit_network(problem, formulation=formulation, scaling="auto")
                    net = net.with_scale(net.scale, "lambda_max-normalised (no certificate exists)")
                    K = _gain(gain, net.n_units)
                return regional_certificate(problem, net, K, obs, solver=solver, states=states,
                                            scaling_label=net.scaling, progress=progress,
                                            time_budget=time_budget)
            lb = vertex_lower_bound(_system(K, net.D))
            return NetworkCertificate(False, None, float(max(lb, 1.0)), net.formulation, label, K, None,
                                      obs.reason, None, obs, {"multiplier": multiplier}, net=net,
                                      problem=problem)
        cert = certify_rate(_system(K, net.D), multiplier=multiplier, fir_order=fir_order,
                            solver=solver, progress=progress)
        cand = NetworkCertificate(cert.certified, cert.rate, cert.lower_bound, net.formulation, label, K, cert,
                                  cert.reason, None, None, {"multiplier": multiplier}, net=net, problem=problem)
        if best is None or (cand.certified and (not best.certified or cand.rate < best.rate)):
            best = cand
    return best


def _local_linear_certificate(A):
    """Certificate of ``e+ = A e`` (a local error dynamics with no degenerate unit): ``(rate, P)`` or None.

    The rate is ``r = ρ + (1 - ρ)/20`` above the spectral radius ``ρ``, and
    ``P`` solves ``(A/r)' P (A/r) - P = -I`` (a discrete Lyapunov equation);
    both are re-verified in numpy (``P ≻ 0`` and ``A'PA - r² P ≺ 0`` with a
    relative margin) before they count.
    """
    import scipy.linalg

    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    if not rho < 1:
        return None, rho
    r = rho + (1.0 - rho) / 20.0
    try:
        P = scipy.linalg.solve_discrete_lyapunov((A / r).T, np.eye(A.shape[0]))
    except (np.linalg.LinAlgError, ValueError):
        return None, rho
    P = 0.5 * (P + P.T)
    ev = np.linalg.eigvalsh(P)
    Q = A.T @ P @ A - r * r * P
    if not (ev[0] > 1e-12 * ev[-1] and np.linalg.eigvalsh(0.5 * (Q + Q.T))[-1] < -1e-9 * ev[-1]):
        return None, rho
    return (r, P), rho


def regional_certificate(problem, net, K, obs, *, solver="auto", states=None, samples=300, seed=0,
                         scaling_label="", progress=None, time_budget=60.0) -> NetworkCertificate:
    """Local certificates per active set met on sampled states (see the module docstring).

    This is *not* a certificate of the network over the box: each holds
    inside an ellipsoid around the fixed point ``v*(x)`` of a sampled
    state, in which the active units stay active and the inactive ones stay
    in their dead zone, so the error dynamics there are the active set's
    linear map (and the degenerate units' slope class).  A cold start is in
    general outside every ellipsoid.  The result is therefore reported with
    ``certified = False``, ``rate = None`` and ``status = "regional"``; the
    local rates and radii are in ``region``, which names the network
    (formulation, scaling and its vector) they hold for.  ``time_budget``
    (seconds) stops the search over active sets and reports the coverage.
    """
    import time

    from .certify import _CERTIFY_SOLVERS, certify_rate
    from .lurie import LurieSystem

    check_choice(solver, _CERTIFY_SOLVERS, "solver")

    t0 = time.perf_counter()
    say = progress or (lambda line: None)
    if states is None:
        lo, hi, box_source = _constraint_box(problem, net.n)
        states = np.random.default_rng(seed).uniform(lo, hi, size=(samples, net.n))
    else:
        states = np.atleast_2d(states)
        lo, hi = states.min(axis=0), states.max(axis=0)
        box_source = "the bounding box of the given states"
    V, U, sol = fixed_point(net, states, raise_infeasible=False)
    feas = np.asarray(sol.feasible)
    network = {"formulation": net.formulation, "scaling": net.scaling,
               "scale": np.asarray(net.scale).tolist(), "units": int(net.n_units),
               "gain": "0" if not np.any(K) else "given"}
    if not feas.any():
        return NetworkCertificate(False, None, 1.0, net.formulation, net.scaling, K, None,
                                  obs.reason + "; and no sampled state of the constraint box is feasible",
                                  None, obs, {"status": "not_certified"}, net=net, problem=problem)
    X, V = states[feas], V[feas]
    lo_t, hi_t = net.thresholds(X)
    tol = 1e-9 * max(1.0, np.abs(V).max())
    above, below = V - hi_t, lo_t - V
    active = (above > tol) | (below > tol)
    degenerate = (np.abs(above) <= tol) | (np.abs(below) <= tol)
    margin = np.where(active, np.maximum(above, below), np.minimum(-above, -below))
    margin = np.where(degenerate, 0.0, margin)
    p = net.n_units
    I = np.eye(p)
    groups: dict = {}
    for k in range(X.shape[0]):
        key = (tuple(np.flatnonzero(active[k] & ~degenerate[k])), tuple(np.flatnonzero(degenerate[k])))
        groups.setdefault(key, []).append(k)
    out_groups, worst_lb, failures, covered, stopped = [], 0.0, [], 0, False
    ordered = sorted(groups.items(), key=lambda kv: -len(kv[1]))
    for gi, ((act, deg), members) in enumerate(ordered):
        if time.perf_counter() - t0 > time_budget:
            stopped = True
            break
        say(f"certify: local certificate {gi + 1} of {len(ordered)} active sets "
            f"({covered} of {X.shape[0]} sampled states covered)")
        S = np.zeros(p)
        S[list(act)] = 1.0
        A_loc = K + (I - K) @ net.D @ np.diag(S)
        deg = list(deg)
        labels = [net.labels[i] for i in act]
        if deg:
            system = LurieSystem(A_loc, ((I - K) @ net.D)[:, deg], I[deg, :], None, (0.0, 1.0),
                                 "local error dynamics")
            cert = certify_rate(system, multiplier="circle", solver=solver)
            lb_lin = float(np.max(np.abs(np.linalg.eigvals(A_loc))))
            ok = cert.certified
            rate, P = (cert.rate, np.asarray(cert.lyapunov)[:p, :p]) if ok else (None, None)
            T = np.asarray(cert.multiplier["coefficients"]["T"], float) if ok else None
            why = cert.reason
        else:
            res, lb_lin = _local_linear_certificate(A_loc)
            ok = res is not None
            rate, P = res if ok else (None, None)
            T = np.ones(1)  # linear local dynamics: one zero channel (weight 1), as lurie_cert.verify checks it
            why = (f"the local error dynamics have spectral radius {lb_lin:.6g} >= 1" if lb_lin >= 1
                   else "the Lyapunov certificate did not verify")
        worst_lb = max(worst_lb, lb_lin)
        if not ok:
            failures.append(f"active set {{{', '.join(labels[:4]) or 'none'}{', ...' if len(labels) > 4 else ''}}}: "
                            f"{why}")
            out_groups.append({"active": labels, "degenerate": [net.labels[i] for i in deg],
                               "active_units": [int(i) for i in act], "degenerate_units": [int(i) for i in deg],
                               "states": len(members), "rate": None, "lower_bound": lb_lin, "radius_min": 0.0,
                               "certified": False})
            continue
        pinv_diag = np.sqrt(np.diag(np.linalg.inv(P)))
        fixed = [i for i in range(p) if i not in deg]
        radii = (margin[np.ix_(members, fixed)] / pinv_diag[fixed]).min(axis=1) if fixed else \
            np.full(len(members), np.inf)
        covered += len(members)
        out_groups.append({"active": labels, "degenerate": [net.labels[i] for i in deg],
                           "active_units": [int(i) for i in act], "degenerate_units": [int(i) for i in deg],
                           "states": len(members), "rate": float(rate), "lower_bound": lb_lin,
                           "radius_min": float(radii.min()), "radius_median": float(np.median(radii)),
                           "lyapunov": P.tolist(), "T": T.tolist(), "certified": True})
    local_rates = [g["rate"] for g in out_groups if g["certified"]]
    region = {
        "kind": "local",
        "network": network,
        "description": (f"LOCAL certificates only, not one over the box: around the fixed point v*(x) of each "
                        f"of {covered} sampled states, inside the ellipsoid ||w - v*(x)||_P <= radius of its "
                        f"active set, the active units stay active, the others stay in their dead zone, and "
                        f"the error contracts at that active set's rate; a cold start (w = 0) is in general "
                        f"outside every ellipsoid"),
        "state_box": [np.asarray(lo).tolist(), np.asarray(hi).tolist()],
        "state_box_source": box_source,
        "states_sampled": int(states.shape[0]), "states_feasible": int(X.shape[0]),
        "states_covered": int(covered), "active_sets_total": len(ordered),
        "active_sets_tried": len(out_groups), "time_budget_s": float(time_budget),
        "stopped_by_time_budget": stopped,
        "local_rate_max": max(local_rates) if local_rates else None,
        "active_sets": out_groups,
    }
    reason = (f"no global certificate can exist ({obs.reason}). Sampled region: {box_source}. "
              f"Local certificates: {len(local_rates)} of {len(out_groups)} active sets tried "
              f"({covered} of {X.shape[0]} sampled states covered)"
              + ("; stopped by the time budget" if stopped else "")
              + (f"; not certified: {failures[0]}" if failures else ""))
    return NetworkCertificate(False, None, worst_lb, net.formulation, net.scaling, K, None, reason, region, obs,
                              {"status": "regional", "multiplier": "circle"}, net=net, problem=problem)


def _constraint_box(problem, n):
    """``(lo, hi, source)``: the default region to sample, and a sentence saying what it is.

    Bounded components keep their state bounds.  An unbounded component
    takes the extent of the MPC's feasible states along it (its support
    function, one LP per side, with the bounded components boxed), which is
    finite when the constraints stop the state somewhere (a pendulum that
    moves too fast cannot be kept within its angle bound); where even that
    is unbounded, the largest finite bound of the problem (or 1).
    """
    lo = np.asarray(getattr(problem, "x_min", np.full(n, -np.inf)), float).copy()
    hi = np.asarray(getattr(problem, "x_max", np.full(n, np.inf)), float).copy()
    finite = np.concatenate([np.abs(lo[np.isfinite(lo)]), np.abs(hi[np.isfinite(hi)])])
    fill = finite.max() if finite.size else 1.0
    free = ~(np.isfinite(lo) & np.isfinite(hi))
    if not free.any():
        return lo, hi, "the problem's state bounds"
    if not free.all():
        from .feasible import axis_extent

        ext_lo, ext_hi = axis_extent(problem, lo, hi, np.flatnonzero(free))
        lo = np.where(np.isfinite(lo), lo, ext_lo)
        hi = np.where(np.isfinite(hi), hi, ext_hi)
    filled = ~np.isfinite(lo) | ~np.isfinite(hi)
    lo, hi = np.where(np.isfinite(lo), lo, -fill), np.where(np.isfinite(hi), hi, fill)
    src = "the problem's state bounds on the bounded components"
    extent = free & ~filled
    if extent.any():
        src += (", and on components " + ", ".join(str(int(i)) for i in np.flatnonzero(extent))
                + " the extent of the MPC's feasible states (support LPs)")
    if filled.any():
        src += (", and on components " + ", ".join(str(int(i)) for i in np.flatnonzero(filled))
                + f" (unbounded) the largest finite bound {fill:g}")
    if not finite.size:
        src = f"the box [-1, 1]^{n} (the problem has no state bound)"
    return lo, hi, src
