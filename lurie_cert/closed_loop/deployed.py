"""The loop of the plant under a network file, as deployed, and its certificate document.

A network file's evaluation (:func:`lurie_cert.fasteval.evaluate_batch`:
certified early exit, verified polish, law certificates; the exact QP under
``evaluate --fallback exact`` where no bound is within the tolerance) gives
every move with ``|u_k - u*(x_k)|_∞ <= ε``, ε the file's tolerance.  So the
deployed loop is the exact MPC loop up to a per-move error ε, and a region
certified for every such loop covers it.  The regions (``docs/closed-loop.md``):

* ``value-function``: a sublevel set of ``V_N``
  (:func:`lurie_cert.closed_loop.value.value_region`);
* ``lmi-ellipsoid``: the invariant ellipsoid (or global certificate) of the
  exact MPC loop (:func:`lurie_cert.closed_loop.certify_closed_loop` with
  ``layers_per_step=None``), made robust to ε: ``|x+|_P <= ρ |x|_P + |B e|_P``
  keeps ``{|x|_P <= 1}`` invariant when ``ρ + ε Σ_k |B_k|_P <= 1``.

The certified set is their union (each member is invariant, so the union is).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._util import jsonable
from ..errors import InputError
from .value import NoValueRegion, value_region, value_upper_bound

__all__ = ["NetworkLoopCertificate", "certify_network_loop", "FALLBACKS"]

FALLBACKS = ("none", "exact")


def _moves_text(eps, fallback):
    base = f"every applied move u_k satisfies |u_k - u*(x_k)|_inf <= {eps:g}, u* the exact MPC move"
    if fallback == "exact":
        return base + ("; deployed with 'evaluate --fallback exact', every move is certified within the "
                       "tolerance or solved exactly, so this holds at every sample")
    return base + ("; it holds at every sample whose evaluation is certified within the tolerance (evaluate "
                   "reports the others as uncertified; deploy with --fallback exact to solve those exactly)")


@dataclass(frozen=True)
class NetworkLoopCertificate:
    """Result of :func:`certify_network_loop` (and the certificate document it writes).

    Attributes
    ----------
    status : {"certified", "regional", "not_certified"}
        ``certified``: a global certificate (every initial state); ``regional``:
        certified inside ``regions`` only.
    regions : tuple of dict
        The members of the certified union, each with its ``method``,
        ``rate`` and ``ultimate_bound``.
    eps : float
        The per-move error the claim allows (the file's tolerance).
    rate : float or None
        The slowest member rate (per sample, of ``sqrt(V)``).
    ultimate_bound : float or None
        The largest member ultimate bound (in each member's own function).
    reason : str or None
    notes : tuple of str
    problem : MPCProblem
    """

    status: str
    regions: tuple
    eps: float
    fallback: str
    rate: float | None
    ultimate_bound: float | None
    reason: str | None
    notes: tuple
    seconds: float
    network: dict = field(default_factory=dict)
    problem: object = field(default=None, repr=False, compare=False)

    @property
    def certified(self) -> bool:
        """True for a global certificate only (a regional one says ``regional``)."""
        return self.status == "certified"

    @property
    def regional(self) -> bool:
        return self.status == "regional"

    def in_region(self, X: np.ndarray) -> np.ndarray:
        """Per state (rows of ``X``): inside the certified union (decided with a margin, in numpy)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        out = np.zeros(X.shape[0], dtype=bool)
        if self.status == "not_certified":
            return out
        for reg in self.regions:
            if reg["method"] == "lmi-ellipsoid":
                if reg["region"] is None:
                    return np.ones(X.shape[0], dtype=bool)
                P = np.asarray(reg["lyapunov"], float)
                out |= np.einsum("bi,ij,bj->b", X, P, X) <= 1.0 - 1e-9
            elif reg["method"] == "value-function":
                todo = ~out
                if todo.any():
                    V = value_upper_bound(self.problem, X[todo])
                    out[np.flatnonzero(todo)[V <= reg["level"] * (1 - 1e-9)]] = True
        return out

    def summary(self) -> str:
        lines = []
        if self.status == "not_certified":
            lines.append(f"NOT CERTIFIED: the loop under the network: {self.reason}")
        else:
            kind = "global" if self.certified else "regional"
            lines.append(f"CERTIFIED ({kind}): the loop of the plant under the network as deployed, every move "
                         f"within eps = {self.eps:g} of the MPC move")
            for reg in self.regions:
                if reg["method"] == "value-function":
                    lines.append(f"  value function: from every x0 with V_N(x0) <= {reg['level']:.6g} the loop stays "
                                 f"in V_N <= {reg['decrease_level']:.6g} and V_N(x_k) <= {reg['bound_constant']:.4g} "
                                 f"{reg['rate']:.6g}^(2k) V_N(x0) + {reg['ultimate_bound']:.3g} (ultimate bound from "
                                 f"eps)")
                else:
                    where = ("every initial state" if reg["region"] is None
                             else f"the ellipsoid x' P x <= 1 (contains ||x0||_2 <= {reg['x_radius']:.4g})")
                    lines.append(f"  LMI ({reg['multiplier']}): from {where}: ||x_k||_P <= {reg['rate']:.6g}^k "
                                 f"||x0||_P + {reg['ultimate_bound']:.3g}")
            if self.regional:
                lines.append("  regional: nothing is claimed outside these sets")
        lines.append(f"  moves: {_moves_text(self.eps, self.fallback)}")
        lines.extend(f"  {n}" for n in self.notes)
        lines.append(f"  time {self.seconds:.1f} s")
        return "\n".join(lines)

    def to_json(self) -> dict:
        """The certificate document (schema ``lurie-cert-certificate/1``, kind ``closed-loop``)."""
        from ..gainfile import qp_fingerprint
        from ..mpc import condense
        from ..verify import SCHEMA, problem_document

        return jsonable({
            "schema": SCHEMA, "kind": "closed-loop", "status": self.status, "certified": self.certified,
            "reason": self.reason, "rate": self.rate, "ultimate_bound": self.ultimate_bound,
            "eps": self.eps, "fallback": self.fallback, "moves": _moves_text(self.eps, self.fallback),
            "method": "+".join(r["method"] for r in self.regions) or None,
            "regions": list(self.regions), "problem": problem_document(self.problem),
            "fingerprint": qp_fingerprint(condense(self.problem)), "network": self.network,
            "notes": list(self.notes), "seconds": self.seconds,
        })


def _lmi_member(problem, eps, deadline, say):
    """The exact loop's LMI certificate made robust to eps, or (None, why)."""
    from .. import _sdp
    from .certificate import certify_closed_loop
    from .lift import closed_loop

    loop = closed_loop(problem, layers_per_step=None)
    rows = loop.n_state + loop.n_channels
    if _sdp.pick_solver("auto", cone_rows=rows) != "clarabel":
        return None, (f"LMI ellipsoid not tried: the exact loop's LMI has {rows} rows (Clarabel is used up to "
                      f"{_sdp.CLARABEL_MAX_CONE_ROWS}; SCS at this size takes minutes)")
    if time.monotonic() > deadline:
        return None, "LMI ellipsoid not tried: the time budget is spent"
    say(f"closed loop: LMI certificate of the exact MPC loop ({loop.n_channels} channels)")
    cert = certify_closed_loop(problem, layers_per_step=None, simulate=False, progress=say)
    if not cert.certified or cert.point is None:
        return None, f"LMI ellipsoid: {cert.reason}"
    s = 1.0  # the point as verified (its ellipsoid has room inside the slabs already)
    pt = cert.point
    P = s * np.asarray(cert.lyapunov, float)
    Lp = np.linalg.cholesky(0.5 * (P + P.T))
    e_p = eps * float(np.sum(np.linalg.norm(Lp.T @ np.asarray(problem.B, float), axis=0))) * (1 + 1e-9)
    rate = float(cert.rate)
    if cert.region is not None and rate + e_p > 1.0:
        return None, (f"LMI ellipsoid: rate {rate:.6g} plus the error's reach {e_p:.3g} exceeds 1, so the "
                      f"ellipsoid is not invariant under eps")
    member = {"method": "lmi-ellipsoid", "multiplier": cert.multiplier, "rate": rate, "lyapunov": P,
              "region": None if cert.region is None else "ellipsoid",
              "x_radius": None if cert.region is None else cert.region["x_radius"] / math.sqrt(s),
              "theta": float(pt.get("theta", 0.0)), "N": [s * np.asarray(n, float) for n in pt["N"]],
              "tau": None if pt.get("tau") is None else s * np.asarray(pt["tau"], float),
              "error_reach": e_p, "ultimate_bound": e_p / (1.0 - rate) if e_p else 0.0}
    return member, None


def certify_network_loop(built, *, fallback: str = "none", time_budget: float = 300.0,
                         methods: tuple = ("value-function", "lmi-ellipsoid"),
                         progress: Callable[[str], Any] | None = None, source: str | None = None
                         ) -> NetworkLoopCertificate:
    """Certify the loop of the plant under the network file ``built`` as deployed.

    Parameters
    ----------
    built : BuiltNetwork
        From :func:`lurie_cert.netfile.load_network` (its claims re-checked on
        load); it must carry its MPC problem (a raw QP has no plant).
    fallback : {"none", "exact"}
        How the deployment treats a state whose bound is above the
        tolerance (``evaluate --fallback``); it scopes the claim (see ``moves``).
    time_budget : float
        Seconds; the LMI member is skipped once they are spent.
    methods : tuple of str
        Region methods to try.
    progress : callable, optional
        Called with one-line strings.
    source : str, optional
        The file's path, recorded.
    """
    from ..mpc import MPCProblem

    if fallback not in FALLBACKS:
        raise InputError(f"fallback: expected one of {', '.join(FALLBACKS)}, found {fallback!r}")
    if not (isinstance(time_budget, (int, float)) and time_budget > 0):
        raise InputError(f"time_budget: expected a positive number of seconds, found {time_budget!r}")
    problem = built.problem
    if not isinstance(problem, MPCProblem):
        raise InputError("the network file was built from a raw QP: it has no plant (A, B), so there is no "
                         "closed loop to certify")
    t0 = time.monotonic()
    deadline = t0 + float(time_budget)
    say = progress if progress is not None else (lambda msg: None)
    eps = float(built.tol)
    network = {"file": source, "tol": eps, "claim": built.claim, "depth": int(built.depth),
               "gain": np.asarray(built.gain, float), "scaling": built.net.scaling,
               "scale": np.asarray(built.net.scale, float), "formulation": built.net.formulation}
    members, notes = [], []
    if "value-function" in methods:
        say(f"closed loop: value-function region (N = {problem.N}, eps = {eps:g})")
        try:
            reg = value_region(problem, eps=eps)
            members.append(reg.to_json())
            say(f"  V_N sublevel set {reg.level:.6g}, rate {reg.rate:.6g}")
        except NoValueRegion as exc:
            notes.append(f"value-function region: {exc}")
            say(f"  {exc}")
    if "lmi-ellipsoid" in methods:
        from .lift import NotStraddling, StateDependentThresholds

        try:
            member, why = _lmi_member(problem, eps, deadline, say)
        except (StateDependentThresholds, NotStraddling) as exc:
            member, why = None, f"LMI ellipsoid: {exc}"
        if member is not None:
            members.append(member)
        else:
            notes.append(why)
    seconds = time.monotonic() - t0
    if not members:
        reason = "no region could be certified: " + "; ".join(notes)
        return NetworkLoopCertificate("not_certified", (), eps, fallback, None, None, reason, tuple(notes),
                                      seconds, network, problem)
    glob = any(m["method"] == "lmi-ellipsoid" and m["region"] is None for m in members)
    if glob:
        members = [m for m in members if m["method"] == "lmi-ellipsoid" and m["region"] is None]
    rate = max(m["rate"] for m in members)
    ult = max(m["ultimate_bound"] for m in members)
    return NetworkLoopCertificate("certified" if glob else "regional", tuple(members), eps, fallback, rate, ult,
                                  None, tuple(notes), seconds, network, problem)
