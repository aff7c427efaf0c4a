"""Certificates for the unrolled network of an MPC problem.

Global: the error dynamics ``e+ = K e + (I-K) D φ~(e)`` with φ~ slope
restricted in [0, 1] (DESIGN-NOTES §1), certified by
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

import numpy as np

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
    certificate: object | None
    reason: str | None
    region: dict | None = None
    obstruction: object | None = None
    extra: dict = field(default_factory=dict)

    def to_json(self):
        base = self.certificate.to_json() if self.certificate is not None else {}
        out = {
            **base,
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
        out.update({k: v for k, v in self.extra.items() if k not in out})
        return out

    def summary(self):
        head = (f"network: {self.formulation} formulation, {self.gain.shape[0]} units, "
                f"{self.scaling} scaling")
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


def _gain(gain, p, parse_gain):
    if gain is None:
        return np.zeros((p, p))
    if isinstance(gain, str):
        if parse_gain is None:
            raise InputError("gain given as text but no parser")
        return parse_gain(gain, p)
    return as_gain(gain, p)


def certify_network(problem, *, gain=None, multiplier="circle", fir_order=1,
                           formulation="merged", scaling="auto", solver="auto", progress=None,
                           parse_gain=None, states=None):
    """Certify the unrolled network of ``problem`` with gain ``gain``.

    ``scaling="auto"`` certifies with Jacobi scaling and with the
    minimum-condition-number scaling and keeps the better verified rate.
    Where no global certificate can exist, the result says why; with state
    constraints it carries a regional certificate instead.

    Returns
    -------
    NetworkCertificate
    """
    from .certify import certify_rate, vertex_lower_bound

    names = ["jacobi", "auto"] if scaling == "auto" else [scaling]
    best = None
    for name in names:
        net = implicit_network(problem, formulation=formulation, scaling=name)
        label = "auto" if scaling == "auto" else name
        K = _gain(gain, net.n_units, parse_gain)
        obs = obstruction(net)
        if obs is not None:
            state_dep = np.abs(net.lox).max(initial=0) > 0 or np.abs(net.hix).max(initial=0) > 0
            if state_dep and formulation == "merged":
                return regional_certificate(problem, net, K, obs, solver=solver, states=states,
                                            scaling_label=label, progress=progress)
            lb = vertex_lower_bound(_system(K, net.D))
            return NetworkCertificate(False, None, float(max(lb, 1.0)), formulation, label, K, None,
                                      obs.reason, None, obs, {"multiplier": multiplier})
        cert = certify_rate(_system(K, net.D), multiplier=multiplier, fir_order=fir_order,
                            solver=solver, progress=progress)
        cand = NetworkCertificate(cert.certified, cert.rate, cert.lower_bound, formulation,
                                  f"{label}" if len(names) == 1 else f"auto ({name})", K, cert,
                                  cert.reason, None, None, {"multiplier": multiplier})
        if best is None or (cand.certified and (not best.certified or cand.rate < best.rate)):
            best = cand
    return best


def regional_certificate(problem, net, K, obs, *, solver="auto", states=None, samples=300, seed=0,
                         scaling_label="", progress=None):
    """Local certificates per active set (see the module docstring)."""
    from .certify import certify_rate
    from .lurie import LurieSystem

    if states is None:
        lo, hi = _constraint_box(problem, net.n)
        states = np.random.default_rng(seed).uniform(lo, hi, size=(samples, net.n))
    else:
        states = np.atleast_2d(states)
        lo, hi = states.min(axis=0), states.max(axis=0)
    V, U, sol = fixed_point(net, states, raise_infeasible=False)
    feas = np.asarray(sol.feasible)
    if not feas.any():
        return NetworkCertificate(False, None, 1.0, net.formulation, scaling_label, K, None,
                                  obs.reason + "; and no sampled state of the constraint box is feasible",
                                  None, obs)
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
    groups = {}
    for k in range(X.shape[0]):
        key = (tuple(np.flatnonzero(active[k] & ~degenerate[k])), tuple(np.flatnonzero(degenerate[k])))
        groups.setdefault(key, []).append(k)
    out_groups, worst_rate, worst_lb, failures = [], 0.0, 0.0, []
    for (act, deg), members in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        S = np.zeros(p)
        S[list(act)] = 1.0
        A_loc = K + (I - K) @ net.D @ np.diag(S)
        deg = list(deg)
        if deg:
            system = LurieSystem(A_loc, ((I - K) @ net.D)[:, deg], I[deg, :], None, (0.0, 1.0),
                                 "local error dynamics")
        else:
            # no degenerate unit: the local dynamics are linear; a zero-gain
            # channel keeps the same code path (its slope class is [0, 0]).
            system = LurieSystem(A_loc, np.zeros((p, 1)), np.zeros((1, p)), None, (0.0, 1.0),
                                 "local error dynamics")
        cert = certify_rate(system, multiplier="circle", solver=solver, progress=progress)
        lb_lin = float(np.max(np.abs(np.linalg.eigvals(A_loc))))
        worst_lb = max(worst_lb, cert.lower_bound, lb_lin)
        labels = [net.labels[i] for i in act]
        if not cert.certified:
            failures.append(f"active set {{{', '.join(labels) or 'none'}}}: {cert.reason}")
            out_groups.append({"active": labels, "degenerate": [net.labels[i] for i in deg],
                               "states": len(members), "rate": None, "radius_min": 0.0,
                               "certified": False})
            continue
        P = np.asarray(cert.lyapunov)[:p, :p]
        pinv_diag = np.sqrt(np.diag(np.linalg.inv(P)))
        fixed = [i for i in range(p) if i not in deg]
        radii = (margin[np.ix_(members, fixed)] / pinv_diag[fixed]).min(axis=1) if fixed else \
            np.full(len(members), np.inf)
        worst_rate = max(worst_rate, cert.rate)
        out_groups.append({"active": labels, "degenerate": [net.labels[i] for i in deg],
                           "states": len(members), "rate": cert.rate, "lower_bound": lb_lin,
                           "radius_min": float(radii.min()), "radius_median": float(np.median(radii)),
                           "lyapunov": P.tolist(), "certified": True})
    region = {
        "kind": "local",
        "description": (f"regional certificate: no global certificate exists ({obs.reason.split(':')[0]}); "
                        f"around the fixed point of each sampled state, inside the ellipsoid "
                        f"||w - v*(x)||_P <= radius, inactive units stay in their dead zone and the "
                        f"error contracts at the active set's rate"),
        "state_box": [np.asarray(lo).tolist(), np.asarray(hi).tolist()],
        "states_sampled": int(states.shape[0]),
        "states_feasible": int(X.shape[0]),
        "active_sets": out_groups,
    }
    if failures:
        return NetworkCertificate(False, None, worst_lb, net.formulation, scaling_label, K, None,
                                  "no global certificate can exist, and the local certificate failed for "
                                  + "; ".join(failures[:3]), region, obs)
    return NetworkCertificate(True, worst_rate, worst_lb, net.formulation, scaling_label, K, None,
                              None, region, obs, {"multiplier": "circle"})


def _constraint_box(problem, n):
    lo = np.asarray(getattr(problem, "x_min", np.full(n, -np.inf)), float)
    hi = np.asarray(getattr(problem, "x_max", np.full(n, np.inf)), float)
    finite = np.concatenate([np.abs(lo[np.isfinite(lo)]), np.abs(hi[np.isfinite(hi)])])
    fill = finite.max() if finite.size else 1.0
    return np.where(np.isfinite(lo), lo, -fill), np.where(np.isfinite(hi), hi, fill)
