"""Standalone verification of lurie-cert claims, in numpy alone (no CVXPY, no SDP solver).

``lurie-cert verify FILE`` (and :func:`verify_file`) re-checks two kinds of
document and says what it checked:

* a **network file** (``.npz`` from ``build``, format ``lurie-cert-network``
  version 2): everything is re-derived from the problem stored in it and
  every claim re-checked by ``lurie_cert.netfile.check_network_arrays``
  (the checks ``evaluate`` makes when loading), plus: no field outside the
  format, the scaling's name against its vector where the name determines
  it, and what no mathematics checks (provenance; the signature when no key
  is given) reported as *unverified*;
* a **certificate document** (JSON written by ``certify --json``,
  ``synthesize --json`` or ``build --json``), schema
  ``lurie-cert-certificate/1`` below.

Exit codes of the command: 0 verified, 1 a claim fails (the failed check
names the field), 2 unreadable (no such file, not JSON, no schema).

Certificate schema ``lurie-cert-certificate/1``
-----------------------------------------------

One JSON object.  Numbers are JSON numbers written with ``repr`` (they
round-trip float64 exactly); infinite bounds are the strings ``"inf"`` and
``"-inf"``.  Matrices are lists of rows.  Keys read by the verifier (other
keys, e.g. ``lower_bound``, ``solver``, ``simulated_rate``, are
informational and reported so):

``schema``
    ``"lurie-cert-certificate/1"``.
``kind``
    ``"network"``: the error dynamics of an unrolled MPC network,
    ``e+ = K e + (I-K) D φ(e)`` with φ diagonal and slope-restricted in
    [0, 1] (docs/design-notes.md §1); or ``"lurie"``: a general Lurie system;
    or ``"closed-loop"`` (``lurie-cert closed-loop --json``): regions of the
    plant's loop (``regions``: value-function sublevel sets and LMI
    ellipsoids, with ``rate`` and ``ultimate_bound``, for a per-move error
    ``eps``), each re-derived from ``problem`` and re-checked in numpy
    (``docs/closed-loop.md``).
``certified``, ``rate``
    The claim: ``true`` and the rate ρ in (0, 1).
``lyapunov``
    P, on the state augmented with the multiplier's filter (size
    ``units * (1 + 2 l)`` for ``l`` Zames–Falb lags; ``units`` for the
    circle criterion), symmetric.
``multiplier``
    ``kind`` (``"circle"`` or ``"zames-falb"``), ``effective_order`` l (the
    lags P is built for) and ``coefficients``: ``T`` (per channel, ≥ 0),
    and for Zames–Falb ``h0`` (per channel), ``causal`` and
    ``anticausal`` (channels × lags, ≥ 0, zero beyond l), with the
    ρ-weighted sum condition of :func:`lurie_cert.multipliers.zf_slack`.
``problem`` (kind ``network``)
    The source: ``{"source": "mpc", A, B, Q, R, P, N, u_min, u_max,
    x_min, x_max}`` (P the terminal cost used, DARE already solved) or
    ``{"source": "qp", H, F, G, S_u, w, m}`` (our convention: ``min u'Hu +
    2(Fx)'u`` s.t. ``G u <= S_u x + w``).
``fingerprint``
    :func:`lurie_cert.gainfile.qp_fingerprint` of the condensed QP.
``formulation``, ``scale``, ``scaling``, ``units``
    ``"merged"`` or ``"paper"``; the row-scaling vector s (> 0) of the units;
    its name (informational); the number of units p.
``D``
    The network weight ``D = I - diag(s) M diag(s)`` (``M`` the unit Gram
    matrix ``g H^-1 g'``); re-derived and compared, and the re-derived D is
    the one checked.
``gain``
    The unrolling gain K (p × p).
``system`` (kind ``lurie``)
    ``A``, ``B``, ``C``, ``D`` (null for none) and ``slope = [m, L]``.
``depth``, ``tol``, ``error_bound``, ``state_box`` (optional; ``build``)
    The a priori depth for tolerance ``tol`` over the box ``[lo, hi]``,
    recomputed by :func:`lurie_cert.bounds.apriori_depth` (circle only).
    With ``state_region`` (``kind`` ``"box"``, ``"polytope"`` with ``H``,
    ``h`` or ``"ellipsoid"`` with ``center``, ``E``; :mod:`lurie_cert.region`)
    the depth is over that region instead, and ``region_multipliers`` (if
    any) is the dual point of its Lagrangian bound, checked in numpy.
``region`` (optional; regional certificates of state-constrained problems)
    ``active_sets``: per active set met on sampled states, the indices of
    its active units (``active_units``) and degenerate units
    (``degenerate_units``), its ``rate``, ``lyapunov`` and ``T``: each
    local LMI is re-checked; the sampled states, the active sets met and
    the ellipsoid radii are measured, and reported as not re-checked.

What is re-checked for ``kind = "network"``: the QP is re-derived from
``problem`` and its fingerprint compared; D from the QP, formulation and
scale, compared with the stored D; then (LMI) of
:mod:`lurie_cert.multipliers` at ρ with the re-derived D and the stored K,
P and multiplier, by :func:`lurie_cert.multipliers.verify_point` with the
relative margin :data:`MARGIN`, P positive definite, the multiplier's signs
(checked as stored, never projected), and the depth arithmetic when present.
A one-entry change to K or to a diagonal entry of P breaks (LMI) at a tight
certificate; a one-entry change to an off-diagonal entry of P breaks its
symmetry; either is refused.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .gainfile import GAIN_FORMAT, qp_fingerprint
from ._util import jsonable
from .netfile import FORMAT, _Refused, _read, check_network_arrays, _recheck_depth, scaling_name_check

__all__ = ["SCHEMA", "MARGIN", "Verification", "verify_file", "verify_certificate", "verify_network_file",
           "network_fields", "problem_document"]

SCHEMA = "lurie-cert-certificate/1"
#: Relative margin of the LMI and of P's definiteness (as network files: lurie_cert.netfile).
MARGIN = 1e-9
_D_TOL = 1e-9       # relative agreement of the stored D with the re-derived one
_SYM_TOL = 1e-12    # relative asymmetry allowed in P (the writers store it exactly symmetric)

@dataclass(frozen=True)
class Verification:
    """Outcome of :func:`verify_file`.

    Attributes
    ----------
    verified : bool
        Every claim re-checked and holding.
    kind : str
        ``"network file"`` or ``"certificate"``.
    path : str
    checks : tuple of (name, ok, detail)
        What was checked, in order; when ``verified`` is False the last one failed.
    unverified : tuple of (name, detail)
        What the document says that no mathematics checks here.
    reason : str or None
        ``"FIELD: why"`` for the failed check.
    claim : dict
        The claim verified (rate, depth, ...).
    """

    verified: bool
    kind: str
    path: str
    checks: tuple
    unverified: tuple = ()
    reason: str | None = None
    claim: dict = field(default_factory=dict)

    @property
    def status(self) -> str:
        return "verified" if self.verified else "refused"

    def summary(self) -> str:
        lines = [f"{self.path}: {self.kind}"]
        for name, ok, detail in self.checks:
            lines.append(f"  {'ok    ' if ok else 'FAILED'} {name}: {detail}")
        for name, detail in self.unverified:
            lines.append(f"  ----   {name}: not verified: {detail}")
        lines.append("VERIFIED" if self.verified else f"REFUSED: {self.reason}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"status": self.status, "verified": bool(self.verified), "reason": self.reason,
                "kind": self.kind, "path": self.path,
                "checks": [{"name": n, "ok": bool(ok), "detail": d} for n, ok, d in self.checks],
                "unverified": [{"name": n, "detail": d} for n, d in self.unverified],
                "claim": self.claim}


# --------------------------------------------------------------------------
# writing: the network part of a certificate document
# --------------------------------------------------------------------------

def _listed(a):
    """Array -> nested lists, infinities as the strings "inf" / "-inf" (strict JSON)."""
    return jsonable(np.asarray(a, dtype=float))


def problem_document(problem) -> dict:
    """The ``problem`` entry of the schema: an MPC problem's data, or a raw QP's."""
    from .mpc import MPCProblem, as_qp

    if isinstance(problem, MPCProblem):
        out = {"source": "mpc", "N": int(problem.N)}
        for k in ("A", "B", "Q", "R", "P", "u_min", "u_max", "x_min", "x_max"):
            out[k] = _listed(getattr(problem, k))
        return out
    qp = as_qp(problem)
    out = {"source": "qp", "m": int(qp.m)}
    for k in ("H", "F", "G", "S_u", "w"):
        out[k] = _listed(getattr(qp, k))
    return out


def network_fields(net, K, *, problem=None) -> dict:
    """The schema fields that name the network: problem, fingerprint, formulation, scaling, D, K.

    ``net`` is the :class:`lurie_cert.network.ImplicitNetwork` the gain
    acts on (its ``scaling`` should be the resolved name); ``problem`` the
    MPC problem it came from (default: its QP).
    """
    return {"schema": SCHEMA, "kind": "network",
            "problem": problem_document(net.qp if problem is None else problem),
            "fingerprint": qp_fingerprint(net.qp), "formulation": net.formulation,
            "scaling": net.scaling, "scale": np.asarray(net.scale, float).tolist(),
            "units": int(net.n_units), "D": np.asarray(net.D, float).tolist(),
            "gain": np.asarray(K, float).tolist()}


# --------------------------------------------------------------------------
# reading helpers
# --------------------------------------------------------------------------

def _array(doc, key, *, shape=None, ndim=None, allow_inf=False, where=None):
    name = where or key
    if not isinstance(doc, dict) or key not in doc or doc[key] is None:
        raise _Refused(name, "missing")
    v = doc[key]

    def conv(x):
        if isinstance(x, list):
            return [conv(y) for y in x]
        if allow_inf and x in ("inf", "-inf"):
            return float(x)
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise _Refused(name, f"not numeric ({x!r})")
        return float(x)

    try:
        a = np.array(conv(v), dtype=float)
    except ValueError:
        raise _Refused(name, "is not a rectangular array") from None
    if ndim is not None and a.ndim != ndim:
        raise _Refused(name, f"has {a.ndim} dimensions, expected {ndim}")
    if shape is not None and a.shape != tuple(shape):
        raise _Refused(name, f"has shape {a.shape}, expected {tuple(shape)}")
    if not allow_inf and not np.all(np.isfinite(a)):
        raise _Refused(name, "is not finite")
    if np.any(np.isnan(a)):
        raise _Refused(name, "contains NaN")
    return a


def _scalar(doc, key, where=None):
    return float(_array(doc, key, shape=(), where=where))


def _string(doc, key, choices=None):
    v = doc.get(key) if isinstance(doc, dict) else None
    if not isinstance(v, str):
        raise _Refused(key, "missing or not a string")
    if choices is not None and v not in choices:
        raise _Refused(key, f"{v!r} is not one of {', '.join(choices)}")
    return v


def _problem(doc):
    """(problem or None, qp) re-derived from the ``problem`` entry."""
    from .mpc import QP, MPCProblem, condense

    pd = doc.get("problem")
    if not isinstance(pd, dict):
        raise _Refused("problem", "missing")
    source = _string(pd, "source", ("mpc", "qp"))
    try:
        if source == "mpc":
            N = _scalar(pd, "N", "problem.N")
            if N != int(N):
                raise _Refused("problem.N", "must be an integer")
            mats = {k: _array(pd, k, ndim=2, where=f"problem.{k}") for k in ("A", "B", "Q", "R", "P")}
            bounds = {k: _array(pd, k, ndim=1, allow_inf=True, where=f"problem.{k}")
                      for k in ("u_min", "u_max", "x_min", "x_max")}
            problem = MPCProblem.from_arrays(mats["A"], mats["B"], mats["Q"], mats["R"], N=int(N),
                                             P=mats["P"], **bounds)
            return problem, condense(problem)
        arrays = {k: _array(pd, k, where=f"problem.{k}") for k in ("H", "F", "G", "S_u", "w")}
        m = _scalar(pd, "m", "problem.m")
        if m != int(m):
            raise _Refused("problem.m", "must be an integer")
        return None, QP.from_arrays(arrays["H"], arrays["F"], arrays["G"], arrays["S_u"], arrays["w"],
                                    m=int(m))
    except InputError as exc:
        raise _Refused("problem", str(exc)) from None


def _coefficients(mult, p, order, where="multiplier"):
    """Multiplier coefficients as stored, with their signs checked (never projected)."""
    co = mult.get("coefficients") if isinstance(mult, dict) else None
    if not isinstance(co, dict):
        raise _Refused(f"{where}.coefficients", "missing")
    out = {"T": _array(co, "T", shape=(p,), where=f"{where}.coefficients.T")}
    details = [f"T >= 0 (smallest {out['T'].min():.3g})"]
    if np.any(out["T"] < 0):
        raise _Refused(f"{where}.coefficients.T", f"has a negative entry ({out['T'].min():.3g})")
    if order:
        out["h0"] = _array(co, "h0", shape=(p,), where=f"{where}.coefficients.h0")
        for key in ("causal", "anticausal"):
            g = _array(co, key, ndim=2, where=f"{where}.coefficients.{key}")
            if g.shape[0] != p or g.shape[1] < order:
                raise _Refused(f"{where}.coefficients.{key}", f"has shape {g.shape}, expected ({p}, >= {order})")
            if np.any(g[:, order:] != 0):
                raise _Refused(f"{where}.coefficients.{key}", f"has nonzero lags beyond the effective order {order}")
            out[key] = g[:, :order]
        for key in ("h0", "causal", "anticausal"):
            if np.any(out[key] < 0):
                raise _Refused(f"{where}.coefficients.{key}", "has a negative entry")
        details.append("Zames-Falb h0, causal and anticausal lag weights >= 0")
    return out, details


def _check_lmi(checks, P, coeffs, A, B, C, Dfeed, slope, order, rate, where=""):
    """(LMI) at ``rate`` by :func:`lurie_cert.multipliers.verify_point`; appends the checks."""
    from .multipliers import augment, multiplier_maps, verify_point, zf_slack

    pre = f"{where} " if where else ""
    if not (0.0 < rate < 1.0):
        raise _Refused(f"{where or ''}rate".strip(), f"{rate} is not in (0, 1)")
    asym = float(np.abs(P - P.T).max())
    if asym > _SYM_TOL * max(1.0, float(np.abs(P).max())):
        raise _Refused(f"{pre}lyapunov".strip(), f"P is not symmetric (max |P - P'| = {asym:.3g})")
    if order:
        a, b = zf_slack(coeffs, rate)
        slack = float(min(a.min(), b.min()))
        if slack < 0:
            raise _Refused(f"{pre}multiplier".strip(), f"the Zames-Falb sum condition fails at rate {rate:.6g} "
                                                       f"(slack {slack:.3g})")
    maps = multiplier_maps(C, Dfeed, slope, order)
    A_hat, B_hat = augment(A, B, maps)
    if P.shape != (maps.n_aug, maps.n_aug):
        raise _Refused(f"{pre}lyapunov".strip(), f"has shape {P.shape}, expected {(maps.n_aug, maps.n_aug)} "
                                                 f"for {order} lags")
    ok, margins, _, _ = verify_point(P, coeffs, A_hat, B_hat, maps, rate, MARGIN)
    if margins.get("lyapunov", -math.inf) < MARGIN:
        raise _Refused(f"{pre}lyapunov".strip(), f"P is not positive definite (relative smallest eigenvalue "
                                                 f"{margins.get('lyapunov', -math.inf):.3g} < {MARGIN:g})")
    if not ok:
        raise _Refused(f"{pre}rate/lyapunov/gain".strip(),
                       f"the LMI does not hold at rate {rate:.6g}: margin {margins.get('lmi', -math.inf):.3g} "
                       f"(needs at least {MARGIN:g})")
    checks.append((f"{pre}LMI".strip(), True, f"dissipation inequality at rate {rate:.10g} holds in numpy: "
                                              f"margin {margins['lmi']:.3g} >= {MARGIN:g}"))
    checks.append((f"{pre}Lyapunov".strip(), True, f"P ({P.shape[0]}x{P.shape[0]}) symmetric positive definite "
                                                   f"(relative smallest eigenvalue {margins['lyapunov']:.3g})"))
    return margins


# --------------------------------------------------------------------------
# certificate documents
# --------------------------------------------------------------------------

_INFORMATIONAL = ("lower_bound", "simulated_rate", "solver", "margins", "history", "notes", "candidates",
                  "chosen", "check", "obstruction", "certificate")


def verify_certificate(doc, *, path="<document>", problem=None) -> Verification:
    """Re-check a certificate document (schema ``lurie-cert-certificate/1``, see the module docstring).

    Raises :class:`InputError` when ``doc`` is not a certificate document at
    all (no ``schema``); a claim that fails gives ``verified = False``.
    """
    if not isinstance(doc, dict):
        raise InputError(f"{path}: not a JSON object")
    if "schema" not in doc:
        raise InputError(f"{path}: not a lurie-cert certificate document (no 'schema' key; written by "
                         "'certify --json', 'synthesize --json' or 'build --json')")
    checks, unverified, claim = [], [], {}
    try:
        _verify_document(doc, checks, unverified, claim)
        if claim.get("fingerprint"):
            _intended(problem, claim["fingerprint"], checks, unverified, "document")
    except _Refused as exc:
        checks.append((exc.field, False, exc.why))
        return Verification(False, "certificate", str(path), tuple(checks), tuple(unverified),
                            f"{exc.field}: {exc.why}", claim)
    return Verification(True, "certificate", str(path), tuple(checks), tuple(unverified), None, claim)


def _verify_document(doc, checks, unverified, claim):
    schema = doc.get("schema")
    if schema != SCHEMA:
        raise _Refused("schema", f"{schema!r} is not supported (this verifier reads {SCHEMA!r})")
    checks.append(("schema", True, SCHEMA))
    kind = _string(doc, "kind", ("network", "lurie", "closed-loop"))
    if kind == "closed-loop":
        _verify_closed_loop(doc, checks, unverified, claim)
        return
    regional = doc.get("status") == "regional" and isinstance(doc.get("region"), dict)
    if doc.get("certified") is not True and not regional:  # a regional document claims local certificates
        if doc.get("claim") == "measured":
            raise _Refused("certified", "a measured network claims no convergence certificate (its depth is a "
                                        "cap met on sampled states, and every evaluation is certified at run "
                                        "time): verify the network file itself")
        raise _Refused("certified", f"the document claims no certificate (reason: {doc.get('reason')})")
    info = [key for key in _INFORMATIONAL if doc.get(key) is not None]
    if info:
        unverified.append(("informational", f"{', '.join(info)}: reported by the writer, not part of the "
                                            "certificate"))
    if kind == "lurie":
        _verify_lurie(doc, checks, claim)
    else:
        _verify_network(doc, checks, unverified, claim)


def _verify_closed_loop(doc, checks, unverified, claim):
    """A closed-loop document (``lurie-cert closed-loop``): its regions re-derived and re-checked in
    numpy by :func:`lurie_cert.closed_loop.deployed.check_loop_document`."""
    from .closed_loop.check import check_loop_document
    from .mpc import MPCProblem

    status = doc.get("status")
    if status not in ("certified", "regional"):
        raise _Refused("status", f"the document claims no certificate (status {status!r}, reason: "
                                 f"{doc.get('reason')})")
    if (doc.get("certified") is True) != (status == "certified"):
        raise _Refused("certified", f"must be true exactly for a global claim (status {status!r})")
    problem, qp = _problem(doc)
    if not isinstance(problem, MPCProblem):
        raise _Refused("problem", "a closed-loop document needs the MPC problem (the plant), not a raw QP")
    fp = qp_fingerprint(qp)
    claim["fingerprint"] = fp
    if doc.get("fingerprint") != fp:
        raise _Refused("fingerprint", f"does not match the problem stored in the document (recomputed {fp[:12]}...)")
    checks.append(("problem", True, f"MPC problem re-condensed (N = {problem.N}); fingerprint {fp[:12]}... matches"))
    for name, ok, detail in check_loop_document(doc, problem):
        if not ok:
            raise _Refused(name, detail)
        checks.append((name, True, detail))
    unverified.append(("moves", f"the claim assumes: {doc.get('moves')}; that the network file delivers such "
                                "moves is what verifying the network file checks"))
    claim.update({"kind": "closed-loop", "status": status, "rate": doc.get("rate"), "eps": doc.get("eps"),
                  "regions": [r.get("method") for r in doc["regions"]]})


def _verify_lurie(doc, checks, claim):
    sysd = doc.get("system")
    if not isinstance(sysd, dict):
        raise _Refused("system", "missing")
    A = _array(sysd, "A", ndim=2, where="system.A")
    n = A.shape[0]
    if A.shape != (n, n):
        raise _Refused("system.A", f"must be square, found {A.shape}")
    B = _array(sysd, "B", ndim=2, where="system.B")
    if B.shape[0] != n:
        raise _Refused("system.B", f"must have {n} rows")
    p = B.shape[1]
    C = _array(sysd, "C", shape=(p, n), where="system.C")
    Dfeed = np.zeros((p, p)) if sysd.get("D") is None else _array(sysd, "D", shape=(p, p), where="system.D")
    slope = _array(sysd, "slope", shape=(2,), where="system.slope")
    if not slope[0] < slope[1]:
        raise _Refused("system.slope", f"needs m < L, found {slope.tolist()}")
    checks.append(("system", True, f"Lurie system with {n} states and {p} channels, slope "
                                   f"[{slope[0]:g}, {slope[1]:g}]"))
    rate, P, order = _claim(doc, p, n_x=n)
    mult = doc["multiplier"]
    coeffs, details = _coefficients(mult, p, order)
    checks.append(("multiplier", True, f"{mult['kind']} ({order} lags): " + "; ".join(details)))
    _check_lmi(checks, P, coeffs, A, B, C, Dfeed, tuple(slope), order, rate)
    claim.update({"kind": "lurie", "rate": rate, "multiplier": mult["kind"], "order": order})


def _claim(doc, p, *, n_x):
    """``(rate, P, effective_order)`` as stored."""
    rate = _scalar(doc, "rate")
    mult = doc.get("multiplier")
    if not isinstance(mult, dict):
        raise _Refused("multiplier", "missing")
    kind = _string(mult, "kind", ("circle", "zames-falb"))
    order = mult.get("effective_order", mult.get("order", 0) if kind == "zames-falb" else 0)
    if isinstance(order, bool) or not isinstance(order, int) or order < 0:
        raise _Refused("multiplier.effective_order", f"must be a non-negative integer, found {order!r}")
    if kind == "circle" and order:
        raise _Refused("multiplier.effective_order", "the circle criterion has no lags")
    P = _array(doc, "lyapunov", ndim=2)
    N = n_x + 2 * order * p
    if P.shape != (N, N):
        raise _Refused("lyapunov", f"has shape {P.shape}, expected {(N, N)} ({order} Zames-Falb lags)")
    return rate, P, order


def _verify_network(doc, checks, unverified, claim):
    from .network import FORMULATIONS, implicit_network

    problem, qp = _problem(doc)
    fp = qp_fingerprint(qp)
    claim["fingerprint"] = fp
    if doc.get("fingerprint") is not None and doc.get("fingerprint") != fp:
        raise _Refused("fingerprint", f"does not match the problem stored in the document (recomputed {fp[:12]}...)")
    checks.append(("problem", True, f"{'MPC problem' if problem is not None else 'raw QP'} re-condensed: "
                                    f"{qp.nu} decision variables, {qp.G.shape[0]} rows; fingerprint "
                                    f"{fp[:12]}... {'matches' if doc.get('fingerprint') else '(none stored)'}"))
    formulation = _string(doc, "formulation", FORMULATIONS)
    try:
        base = implicit_network(qp, formulation=formulation, scaling="none")
    except InputError as exc:
        raise _Refused("formulation", str(exc)) from None
    p = base.n_units
    if doc.get("units") is not None and doc.get("units") != p:
        raise _Refused("units", f"the document says {doc.get('units')}, the {formulation} network of the "
                                f"problem has {p}")
    scale = _array(doc, "scale", shape=(p,))
    if np.any(scale <= 0):
        raise _Refused("scale", "must be positive")
    net = base.with_scale(scale, str(doc.get("scaling", "custom")))
    D = np.asarray(net.D)
    D_doc = _array(doc, "D", shape=(p, p))
    diff = float(np.abs(D_doc - D).max())
    if diff > _D_TOL * max(1.0, float(np.abs(D).max())):
        raise _Refused("D", f"does not match the D re-derived from the problem and the scaling vector "
                            f"(max difference {diff:.3g})")
    checks.append(("weights", True, f"D ({p} units, {formulation}) re-derived from the QP and the scaling vector; "
                                    f"matches the stored D (max difference {diff:.2g}); the re-derived D is "
                                    "the one checked"))
    _scaling_name(doc.get("scaling"), base, scale, checks, unverified)
    K = _array(doc, "gain", shape=(p, p))
    region = doc.get("region")
    if region is not None:
        _verify_regional(doc, region, net, K, checks, unverified, claim)
        return
    rate, P, order = _claim(doc, p, n_x=p)
    mult = doc["multiplier"]
    coeffs, details = _coefficients(mult, p, order)
    checks.append(("multiplier", True, f"{mult['kind']} ({order} lags): " + "; ".join(details)))
    I = np.eye(p)
    _check_lmi(checks, P, coeffs, K, (I - K) @ D, I, np.zeros((p, p)), (0.0, 1.0), order, rate)
    claim.update({"kind": "network", "rate": rate, "units": p, "formulation": formulation,
                  "scaling": doc.get("scaling"), "multiplier": mult["kind"], "order": order})
    if doc.get("depth") is not None:
        _verify_depth(doc, net, K, P, rate, order, checks, claim)


def _scaling_name(name, base, scale, checks, unverified):
    """Where the name determines the vector (none, jacobi), check it; otherwise say the name is informational."""
    ok, detail = scaling_name_check(name, base, scale)
    (checks.append(("scaling", True, detail)) if ok else unverified.append(("scaling", detail)))


def _verify_depth(doc, net, K, P, rate, order, checks, claim):
    if order:
        raise _Refused("depth", "a depth bound needs an incremental (circle) certificate")
    depth = _scalar(doc, "depth")
    tol = _scalar(doc, "tol")
    eb = _scalar(doc, "error_bound")
    from .region import StateRegion, region_from_mapping

    if not tol > 0:
        raise _Refused("tol", "must be positive")
    spec = doc.get("state_region")
    mult = None
    if spec is not None and not (isinstance(spec, dict) and spec.get("kind") == "box"):
        if not isinstance(spec, dict) or spec.get("kind") not in ("polytope", "ellipsoid"):
            raise _Refused("state_region", "must be an object with kind box, polytope or ellipsoid")
        keys = ("H", "h") if spec["kind"] == "polytope" else ("center", "E")
        try:
            reg = region_from_mapping({spec["kind"]: {k: spec.get(k) for k in keys}}, n=net.n,
                                      where="state_region")
        except InputError as exc:
            raise _Refused("state_region", str(exc)) from None
        what = spec["kind"]
    else:
        box = doc.get("state_box")
        if not (isinstance(box, list) and len(box) == 2):
            raise _Refused("state_box", "must be [lo, hi]")
        lo = _array({"lo": box[0]}, "lo", shape=(net.n,), where="state_box")
        hi = _array({"hi": box[1]}, "hi", shape=(net.n,), where="state_box")
        if np.any(lo > hi):
            raise _Refused("state_box", "lo exceeds hi")
        reg, what = StateRegion.box(lo, hi), "box"
    if doc.get("region_multipliers") is not None:
        mult = _array(doc, "region_multipliers")
    b = _recheck_depth(net, K, P, rate, reg, tol, depth, eb, region=what, claimant="document", multipliers=mult)
    checks.append(("depth", True, f"a priori depth {b.depth} recomputed: error bound {b.error_bound:.3g} <= tol "
                                  f"{tol:g} over the {what}"))
    claim.update({"depth": int(b.depth), "tol": tol, "error_bound": eb})


def _verify_regional(doc, region, net, K, checks, unverified, claim):
    """Each active set's local LMI (see :mod:`lurie_cert.certify_network`); the sampling is measured."""
    p = net.n_units
    groups = region.get("active_sets") if isinstance(region, dict) else None
    if not isinstance(groups, list) or not groups:
        raise _Refused("region.active_sets", "missing")
    I = np.eye(p)
    B_full = (I - K) @ np.asarray(net.D)
    worst = 0.0
    for k, g in enumerate(groups):
        where = f"region.active_sets[{k}]"
        if not isinstance(g, dict):
            raise _Refused(where, "not an object")
        if g.get("certified") is not True:
            continue  # an active set the search could not certify: no claim is made for it
        idx = {}
        for key in ("active_units", "degenerate_units"):
            v = g.get(key)
            if not (isinstance(v, list) and all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < p
                                                for i in v)):
                raise _Refused(f"{where}.{key}", f"must list unit indices in [0, {p})")
            idx[key] = v
        S = np.zeros(p)
        S[idx["active_units"]] = 1.0
        A_loc = K + B_full @ np.diag(S)
        deg = idx["degenerate_units"]
        if deg:
            B, C = B_full[:, deg], I[deg, :]
        else:  # linear local dynamics: a zero channel (certify_network.regional_certificate)
            B, C = np.zeros((p, 1)), np.zeros((1, p))
        rate = _scalar(g, "rate", f"{where}.rate")
        P = _array(g, "lyapunov", shape=(p, p), where=f"{where}.lyapunov")
        T = _array(g, "T", shape=(C.shape[0],), where=f"{where}.T")
        if np.any(T < 0):
            raise _Refused(f"{where}.T", "has a negative entry")
        _check_lmi(checks, P, {"T": T}, A_loc, B, C, np.zeros((C.shape[0], C.shape[0])), (0.0, 1.0), 0,
                   rate, where=where)
        worst = max(worst, rate)
    if doc.get("rate") is not None:
        raise _Refused("rate", "a regional certificate carries no rate of the network (its rates are local)")
    rate = region.get("local_rate_max")
    if rate is None or not isinstance(rate, (int, float)) or rate < worst * (1 - 1e-12):
        raise _Refused("region.local_rate_max", f"must be the slowest certified active set's rate, {worst:.6g}")
    checks.append(("rate", True, f"local rates up to {rate:.6g} (the slowest of {len(groups)} active sets), each "
                                 "only inside its ellipsoid"))
    unverified.append(("region", "the sampled states, the active sets met on them and the ellipsoid radii are "
                                 "measured on samples of the constraint box; only each active set's local LMI "
                                 "is re-checked"))
    claim.update({"kind": "network (regional)", "rate": rate, "units": p, "active_sets": len(groups)})


# --------------------------------------------------------------------------
# network files
# --------------------------------------------------------------------------

def verify_network_file(path, *, public_key=None, problem=None, arrays=None) -> Verification:
    """Re-check a network file: the checks of :func:`lurie_cert.netfile.load_network`, and more.

    Raises :class:`InputError` when the file is unreadable or not a network file.
    """
    d = _read(path) if arrays is None else arrays
    if "format" not in d:
        raise InputError(f"{path}: not a lurie-cert file (no 'format' field)")
    if str(d["format"]) == GAIN_FORMAT:
        raise InputError(f"{path}: a gain file carries no certificate: certify it with "
                         f"'lurie-cert certify PROBLEM --gain {path}'")
    if str(d["format"]) != FORMAT:
        raise InputError(f"{path}: not a lurie-cert network file (format {str(d['format'])!r})")
    checks, unverified = [], []
    # check_network_arrays refuses a file whose signature does not verify with the given key
    signed_ok = public_key is not None and "signature" in d
    try:
        built, _ = check_network_arrays(d, public_key=public_key, checks=checks)  # fields, scaling name too
        ok, detail = scaling_name_check(str(d["scaling"]), _base_network(built), np.asarray(built.net.scale))
        if not ok:
            unverified.append(("scaling", detail))
        fp = qp_fingerprint(built.net.qp)
        _intended(problem, fp, checks, unverified, "file", signed=signed_ok)
    except _Refused as exc:
        checks.append((exc.field, False, exc.why))
        return Verification(False, "network file", str(path), tuple(checks), tuple(unverified),
                            f"{exc.field}: {exc.why}")
    if "signature" not in d:
        unverified.append(("signature", "the file is not signed: nothing authenticates who built it"))
    elif public_key is None:
        unverified.append(("signature", "the file is signed, but no --public-key was given to check it"))
    if signed_ok:
        checks.append(("provenance", True, "covered by the verified signature (how it was built is as its "
                                           "signer wrote it)"))
    else:
        unverified.append(("provenance", "how the network was built (provenance_json) is informational: no "
                                         "mathematics checks it, only a verified signature protects it"))
    if built.net.qp is not None and str(d.get("source")) == "qp":
        unverified.append(("labels", "constraint labels of a raw QP are text, used in messages only"))
    claim = {"kind": "network file", "claim": built.claim, "fingerprint": fp, "depth": int(built.depth), "tol": float(built.tol),
             "units": int(built.net.n_units), "formulation": built.net.formulation,
             "scaling": built.net.scaling,
             "region": [np.asarray(built.region_lo).tolist(), np.asarray(built.region_hi).tolist()],
             "state_region": built.state_region.to_json()}
    if built.certified:
        claim.update({"rate": float(built.rate), "error_bound": float(built.error_bound)})
    return Verification(True, "network file", str(path), tuple(checks), tuple(unverified), None, claim)


def _intended(problem, fp, checks, unverified, what, *, signed=False):
    """Compare the problem the claims are about with the one the user means (``--problem``)."""
    if problem is None and signed:
        checks.append(("intended problem", True, f"the {what}'s problem (fingerprint {fp[:12]}...) is covered "
                                                 "by the verified signature"))
        return
    if problem is None:
        unverified.append(("intended problem", f"every claim holds for the problem stored in the {what} "
                                               f"(condensed-QP fingerprint {fp}); that it is the problem you "
                                               "mean is checked with --problem PROBLEM, or by a signature"))
        return
    from .mpc import as_qp

    mine = qp_fingerprint(as_qp(problem))
    if mine != fp:
        raise _Refused("problem", f"the {what} is about another problem than the one given (condensed-QP "
                                  f"fingerprint {fp[:12]}..., the given problem's {mine[:12]}...)")
    checks.append(("intended problem", True, f"the {what}'s problem is the given one (fingerprint {fp[:12]}...)"))


def _base_network(built):
    from .network import implicit_network

    return implicit_network(built.net.qp, formulation=built.net.formulation, scaling="none")


def verify_file(path, *, public_key=None, problem=None) -> Verification:
    """Verify a network file (``.npz``) or a certificate document (JSON); see the module docstring.

    Parameters
    ----------
    path : path
    public_key : path, optional
        (network files) an Ed25519 public key (PEM) that must verify the file's signature.
    problem : MPCProblem or QP, optional
        The problem the document should be about: its condensed QP must have
        the document's fingerprint.  Without it, the claims are verified for
        the problem stored in the document, whatever it is.

    Raises
    ------
    InputError
        The file is unreadable: missing, not a zip or JSON, not a lurie-cert document.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory")
    with open(path, "rb") as fh:
        head = fh.read(4)
    if head.startswith(b"PK"):
        return verify_network_file(path, public_key=public_key, problem=problem)
    if public_key is not None:
        raise InputError("a public key applies to network files (.npz) only; certificate documents are "
                         "not signed")
    try:
        doc = json.loads(path.read_text())
    except UnicodeDecodeError:
        raise InputError(f"{path}: neither a network file (.npz) nor JSON") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None
    return verify_certificate(doc, path=str(path), problem=problem)
