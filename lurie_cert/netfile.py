"""Network files: self-contained, re-derived on load, never pickled.

A network file (``.npz``, format version 3; version 2 files, whose region
is a box, still load) stores the *source* of the network, not its weights:

* the MPC problem (A, B, Q, R, P, N and the bounds), or the raw QP
  (H, F, G, S_u, w) when it was built from one;
* the formulation and the row-scaling vector;
* the unrolling gain K and the evaluation cap (``depth``);
* the claim: ``"certified"`` (a circle certificate: rate, Lyapunov matrix P,
  multiplier T, the tolerance, the a priori error bound at ``depth`` over
  the state region) or ``"measured"`` (no convergence certificate exists,
  e.g. state constraints: ``depth`` is a cap met on sampled states and every
  evaluation is certified at run time by the polish, or counted as
  uncertified);
* the state region of the claim: a box, a polytope ``H x <= h`` or an
  ellipsoid (:mod:`lurie_cert.region`), with the dual point of its
  Lagrangian bound where the depth used one
  (:func:`lurie_cert.bounds.affine_norm_max`);
* the polish schedule, and provenance (how it was built; informational).

Loading re-derives everything else, in numpy alone: the condensed QP, the
network's weights and thresholds, and then re-checks every claim: the LMI
at the stored rate (with a margin, :func:`verify_network_certificate`), the
Lyapunov matrix's definiteness and the multiplier's signs, and the a priori
depth and error bound recomputed from K, P, the rate, the region and the
tolerance.  Any mismatch is refused, naming the field.

What the SHA-256 digest protects: accidental corruption.  It cannot stop a
forger, who can recompute it; that is what the re-derivation is for (a
forged weight, threshold, rate, depth, bound or tolerance is refused
because it no longer matches the mathematics) and, for the provenance,
which no mathematics checks, what the optional Ed25519 signature is for
(``save_network(..., sign_key=...)``, ``load_network(..., public_key=...)``).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import atomic_write

__all__ = ["BuiltNetwork", "PolishSchedule", "save_network", "load_network", "EvaluationReport",
           "verify_network_certificate", "check_network_file", "FORMAT", "VERSION"]

FORMAT = "lurie-cert-network"
VERSION = 3
#: Versions this code reads: 2 (the region is the box region_lo, region_hi) and 3.
READ_VERSIONS = (2, 3)
CLAIMS = ("certified", "measured")
_LMI_MARGIN = 1e-9
_MPC_FIELDS = ("A", "B", "Q", "R", "Pcost", "N", "u_min", "u_max", "x_min", "x_max")
_QP_FIELDS = ("H", "F", "G", "S_u", "w", "m")
#: Every field of format version 2 (BuiltNetwork.to_arrays, plus the optional signature).
FIELDS = frozenset({
    "format", "version", "claim", "formulation", "scaling", "scale", "K", "depth", "tol", "rate",
    "error_bound", "P", "T", "region_lo", "region_hi", "polish", "labels_json", "cache_keys",
    "cache_lists", "cache_sets", "provenance_json", "source", "sha256", "signature",
    *_MPC_FIELDS, *_QP_FIELDS})
#: Fields format version 3 adds: the region's kind and data, and the dual point of its bound.
REGION_FIELDS = ("region_kind", "region_H", "region_h", "region_center", "region_E", "region_multipliers")
FIELDS_V3 = FIELDS | frozenset(REGION_FIELDS)


def scaling_name_check(name, base, scale) -> tuple[bool | None, str]:
    """Where a scaling's name determines its vector (``none``, ``jacobi``), whether it is that vector.

    Returns ``(True, detail)``, ``(None, detail)`` for a name that is only
    informational (any positive scaling is sound), or raises ``_Refused``.
    ``base`` is the unscaled network.
    """
    if name == "none":
        expect = np.ones(base.n_units)
    elif name == "jacobi":
        expect = 1.0 / np.sqrt(np.diag(base.M))
    else:
        return None, (f"the name {name!r} is informational: the stored vector is the one used (any positive "
                      "scaling is sound)")
    if np.abs(np.asarray(scale) - expect).max() > 1e-9 * np.abs(expect).max():
        raise _Refused("scaling", f"the vector is not the {name} scaling of this problem")
    return True, f"the vector is the {name} scaling of the problem"


@dataclass(frozen=True)
class PolishSchedule:
    """When the evaluation tries the verified polish (:mod:`lurie_cert.polish`).

    From layer ``first`` on, every ``every`` layers, when the units'
    active set differs from the last one tried, up to ``steps`` active-set
    solves (``steps = 0``: no polish).
    """

    first: int = 1
    every: int = 1
    steps: int = 4

    def to_json(self) -> dict:
        return {"first": self.first, "every": self.every, "steps": self.steps}


@dataclass(frozen=True)
class EvaluationReport:
    """Per-state outcome of an evaluation (see :class:`lurie_cert.fasteval.BatchResult`)."""

    layers: np.ndarray
    bound: np.ndarray
    depth: int
    polished: np.ndarray

    def summary(self) -> str:
        d = self.to_json()
        return (f"layers mean {d['layers_mean']:.2f}, max {d['layers_max']} (cap {d['depth']}); "
                f"polished {100 * d['polished']:.1f}%; bound max {d['bound_max']:.3g}")

    def to_json(self) -> dict:
        return {"layers_mean": float(np.mean(self.layers)), "layers_max": int(np.max(self.layers)),
                "layers_min": int(np.min(self.layers)), "depth": int(self.depth),
                "polished": float(np.mean(self.polished)), "bound_max": float(np.max(self.bound))}


@dataclass(frozen=True)
class BuiltNetwork:
    """An unrolled network with its claim, as built by ``lurie-cert build``.

    Attributes
    ----------
    net : ImplicitNetwork
        Derived from ``problem`` (or its QP), the formulation and the scaling.
    gain : (units, units) the unrolling gain K
    depth : int
        The evaluation cap: the certified a priori depth (claim
        ``"certified"``) or the cap met on sampled states (``"measured"``).
    tol : float
        The tolerance on the first move's error that ``depth`` was chosen for.
    region_lo, region_hi : (n,) the state box of the claim (the bounding box of ``region``)
    claim : {"certified", "measured"}
    rate, error_bound, P, T :
        The circle certificate (claim ``"certified"``), else None.
    problem : MPCProblem or None (a raw QP is in ``net.qp``)
    polish : PolishSchedule
    cache : ActiveSetCache or None
        Active sets met on sampled states (:class:`lurie_cert.polish.ActiveSetCache`):
        guesses for the polish, re-derived on load from the stored patterns.
    provenance : dict
        How the network was built (informational; not re-derivable).
    region : StateRegion or None
        The region of the claim (:mod:`lurie_cert.region`); None means the box
        ``[region_lo, region_hi]``.
    region_multipliers : array or None
        The dual point of the region bound of the depth, where it is a
        Lagrangian bound (re-checked on load).
    """

    net: object
    gain: np.ndarray
    depth: int
    tol: float
    region_lo: np.ndarray
    region_hi: np.ndarray
    claim: str = "certified"
    rate: float | None = None
    error_bound: float | None = None
    P: np.ndarray | None = None
    T: np.ndarray | None = None
    problem: object | None = None
    polish: PolishSchedule = field(default_factory=PolishSchedule)
    cache: object | None = None
    provenance: dict = field(default_factory=dict)
    region: object | None = None
    region_multipliers: np.ndarray | None = None

    @property
    def state_region(self) -> object:
        """The region of the claim as a :class:`~lurie_cert.region.StateRegion`."""
        from .region import StateRegion

        return self.region if self.region is not None else StateRegion.box(self.region_lo, self.region_hi)

    @property
    def n(self) -> int:
        return self.net.n

    @property
    def m(self) -> int:
        return self.net.m

    @property
    def certified(self) -> bool:
        return self.claim == "certified"

    def in_region(self, X) -> np.ndarray:
        """Whether each state lies in the region of the claim (absolute slack 1e-12)."""
        if self.region is not None and self.region.kind != "box":
            return self.region.contains(X)
        X = np.atleast_2d(X)
        return np.all((X >= self.region_lo - 1e-12) & (X <= self.region_hi + 1e-12), axis=1)

    def layer_matrices(self, *, dtype=np.float64) -> tuple:
        """(A1, B1, C1, c0) with ``v+ = v A1 + σ(v) B1 + x C1 + c0`` in row form."""
        p = self.net.n_units
        I = np.eye(p)
        K = self.gain
        return tuple(np.asarray(a, dtype=dtype) for a in (
            K.T, ((I - K) @ self.net.D).T, ((I - K) @ self.net.Zx).T, (I - K) @ self.net.z0))

    def certificate(self) -> dict:
        """The claim in JSON form (every entry re-derived or re-verified on load)."""
        net = self.net
        out = {"claim": self.claim, "formulation": net.formulation, "scaling": net.scaling,
               "scale": np.asarray(net.scale).tolist(), "units": int(net.n_units),
               "depth": int(self.depth), "tol": float(self.tol),
               "region": [np.asarray(self.region_lo).tolist(), np.asarray(self.region_hi).tolist()],
               "state_region": self.state_region.to_json(),
               "gain": np.asarray(self.gain).tolist(), "polish": self.polish.to_json()}
        if self.certified:
            out.update({"multiplier": "circle", "rate": float(self.rate),
                        "error_bound": float(self.error_bound), "P": np.asarray(self.P).tolist(),
                        "T": np.asarray(self.T).tolist()})
        return out

    def evaluate(self, X, *, tol=None, early_exit=True, dtype=np.float64, chunk=65536,
                 **kw) -> tuple[np.ndarray, EvaluationReport]:
        """First control move at every state of ``X`` (batch x n), with its certified bound.

        Returns ``(U, report)``; see :func:`lurie_cert.fasteval.evaluate_batch`.
        """
        from .fasteval import evaluate_batch

        res = evaluate_batch(self, X, tol=tol, early_exit=early_exit, dtype=dtype, chunk=chunk, **kw)
        return res.U, EvaluationReport(res.layers, res.bound, self.depth, res.polished)

    # -- file form ---------------------------------------------------------
    def to_arrays(self) -> dict:
        net = self.net
        nanp = np.full((net.n_units, net.n_units), np.nan)
        d = {
            "format": np.array(FORMAT), "version": np.array(VERSION),
            "claim": np.array(self.claim), "formulation": np.array(net.formulation),
            "scaling": np.array(net.scaling), "scale": np.asarray(net.scale, float),
            "K": np.asarray(self.gain, float), "depth": np.array(int(self.depth)),
            "tol": np.array(float(self.tol)),
            "rate": np.array(float(self.rate) if self.certified else np.nan),
            "error_bound": np.array(float(self.error_bound) if self.certified else np.nan),
            "P": np.asarray(self.P, float) if self.certified else nanp,
            "T": np.asarray(self.T, float) if self.certified else np.full(net.n_units, np.nan),
            "region_lo": np.asarray(self.region_lo, float), "region_hi": np.asarray(self.region_hi, float),
            "polish": np.array([self.polish.first, self.polish.every, self.polish.steps], dtype=np.int64),
            "labels_json": np.array(json.dumps(list(net.qp.labels))),
            "cache_keys": (self.cache.keys if self.cache is not None else np.zeros((0, net.n_units))).astype(np.int8),
            "cache_lists": (self.cache.lists if self.cache is not None else np.zeros((0, 1))).astype(np.int64),
            "cache_sets": (self.cache.sets if self.cache is not None else np.zeros((0, net.n_units))).astype(np.int8),
            "provenance_json": np.array(json.dumps(self.provenance, sort_keys=True, default=str)),
        }
        reg = self.state_region
        n = net.n
        d.update({
            "region_kind": np.array(reg.kind),
            "region_H": np.asarray(reg.H if reg.kind == "polytope" else np.zeros((0, n)), float),
            "region_h": np.asarray(reg.h if reg.kind == "polytope" else np.zeros(0), float),
            "region_center": np.asarray(reg.center if reg.kind == "ellipsoid" else np.zeros(0), float),
            "region_E": np.asarray(reg.E if reg.kind == "ellipsoid" else np.zeros((0, 0)), float),
            "region_multipliers": np.asarray(self.region_multipliers if self.region_multipliers is not None
                                             else np.zeros(0), float).reshape(-1)})
        if self.problem is not None:
            p = self.problem
            d["source"] = np.array("mpc")
            d.update({"A": p.A, "B": p.B, "Q": p.Q, "R": p.R, "Pcost": p.P, "N": np.array(p.N),
                      "u_min": p.u_min, "u_max": p.u_max, "x_min": p.x_min, "x_max": p.x_max})
        else:
            q = net.qp
            d["source"] = np.array("qp")
            d.update({"H": q.H, "F": q.F, "G": q.G, "S_u": q.S_u, "w": q.w, "m": np.array(q.m)})
        d["sha256"] = np.array(_digest(d))
        return d


# --------------------------------------------------------------------------
# checks (shared by load_network and lurie-cert verify)
# --------------------------------------------------------------------------

def verify_network_certificate(K, D, P, T, rate, *, margin=_LMI_MARGIN) -> tuple[bool, str, dict]:
    """Re-check a circle certificate of the error dynamics in numpy.

    The error dynamics ``e+ = K e + (I-K) D φ~(e)``, ``φ~`` slope [0, 1],
    with Lyapunov matrix ``P`` and diagonal multiplier ``T``, must satisfy
    the dissipation inequality at ``rate`` with a relative margin; the check
    is :func:`lurie_cert.multipliers.verify_point`, the one certify uses.
    Returns ``(ok, reason, margins)``.
    """
    from .multipliers import multiplier_maps, verify_point

    p = D.shape[0]
    if not (0 < rate < 1):
        return False, f"rate {rate} is not in (0, 1)", {}
    if np.any(T < 0):  # refused as stored, not projected as a solver's point would be
        return False, "the multiplier T has a negative entry", {}
    maps = multiplier_maps(np.eye(p), np.zeros((p, p)), (0.0, 1.0), 0)
    ok, margins, _, _ = verify_point(P, {"T": T}, K, (np.eye(p) - K) @ D, maps, rate, margin)
    if ok:
        return True, "", margins
    if margins.get("lyapunov", -np.inf) < margin:
        return False, "the Lyapunov matrix P is not positive definite", margins
    return False, (f"the LMI margin at rate {rate:.6g} is {margins['lmi']:.3g} "
                   f"(needs at least {margin:.1e})"), margins


def _digest(d):
    h = hashlib.sha256()
    for key in sorted(d):
        if key in ("sha256", "signature"):
            continue
        a = np.asarray(d[key])
        h.update(key.encode())
        h.update(str(a.dtype.str).encode())
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _recheck_depth(net, K, P, rate, state_region, tol, depth, eb, *, region, claimant, multipliers=None):
    """The a priori depth and error bound recomputed from K, P, the rate, the region and tol, against
    the claimed ``depth`` and ``eb`` (a network file's, or a certificate document's); refused
    (:class:`_Refused`, naming the field) unless they agree.  Returns the recomputed bound.

    A stored dual point of the region bound (``multipliers``) is checked in numpy, not re-solved; a
    box stored without one (format version 2, up to 16 states) is maximised over its vertices, as
    it was built."""
    from .bounds import apriori_depth, box_vertices

    try:
        if (multipliers is None or np.size(multipliers) == 0) and state_region.kind == "box" \
                and state_region.n <= 16:
            where = box_vertices(state_region.lo, state_region.hi)
        else:
            where = state_region
        b = apriori_depth(net, K, P, rate, where, tol, multipliers=multipliers)
    except InputError as exc:
        raise _Refused("depth", f"the a priori bound cannot be recomputed ({exc})") from None
    if b.depth != depth:
        raise _Refused("depth", f"the a priori depth for tol {tol:g} over the {region} is {b.depth}, "
                                f"the {claimant} claims {depth:g}")
    if not (b.error_bound <= eb * (1 + 1e-9) and eb <= tol):
        raise _Refused("error_bound", f"recomputed {b.error_bound:.6g}, the {claimant} claims {eb:.6g} "
                                      f"(tol {tol:g})")
    return b


class _Refused(Exception):
    def __init__(self, field, why):
        super().__init__(f"{field}: {why}")
        self.field, self.why = field, why


def _read(path):
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as exc:
        raise InputError(f"{path}: corrupt network file ({exc}); pickles are never loaded") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise InputError(f"{path}: corrupt network file ({exc})") from None


def _num(d, k, *, shape=None, finite=True, allow_nan=False):
    if k not in d:
        raise _Refused(k, "missing")
    a = d[k]
    if a.dtype.kind not in "fiu":
        raise _Refused(k, f"not numeric (dtype {a.dtype})")
    a = a.astype(float)
    if shape is not None and a.shape != tuple(shape):
        raise _Refused(k, f"has shape {a.shape}, expected {tuple(shape)}")
    if finite and not allow_nan and not np.all(np.isfinite(a)):
        raise _Refused(k, "is not finite")
    if allow_nan and np.any(np.isinf(a)):
        raise _Refused(k, "is infinite")
    return a


def _text(d, k):
    if k not in d or d[k].dtype.kind not in "U" or d[k].ndim != 0:
        raise _Refused(k, "missing or not a string")
    return str(d[k])


def _integer(d, k):
    a = _num(d, k, shape=())
    if a != int(a):
        raise _Refused(k, f"must be an integer, found {float(a)}")
    return int(a)


def _rebuild(d, checks):
    """Re-derive the problem, QP and network from a file's arrays; returns (problem, net)."""
    from .mpc import QP, MPCProblem, condense
    from .network import FORMULATIONS, implicit_network

    source = _text(d, "source")
    if source == "mpc":
        N = _integer(d, "N")
        A = _num(d, "A")
        mats = {k: _num(d, k) for k in ("B", "Q", "R", "Pcost")}
        bounds = {k: _num(d, k, finite=False) for k in ("u_min", "u_max", "x_min", "x_max")}
        for k, v in bounds.items():
            if np.any(np.isnan(v)):
                raise _Refused(k, "contains NaN")
        try:
            problem = MPCProblem.from_arrays(A, mats["B"], mats["Q"], mats["R"], N=N, P=mats["Pcost"],
                                             **bounds)
        except InputError as exc:
            raise _Refused("problem", str(exc)) from None
        qp = condense(problem)
    elif source == "qp":
        problem = None
        try:
            qp = QP.from_arrays(_num(d, "H"), _num(d, "F"), _num(d, "G"), _num(d, "S_u"),
                                _num(d, "w"), m=_integer(d, "m"))
        except InputError as exc:
            raise _Refused("qp", str(exc)) from None
    else:
        raise _Refused("source", f"unknown source {source!r}")
    try:
        labels = json.loads(_text(d, "labels_json"))
    except json.JSONDecodeError:
        raise _Refused("labels_json", "not JSON") from None
    if not (isinstance(labels, list) and len(labels) == qp.G.shape[0] and all(isinstance(x, str) for x in labels)):
        raise _Refused("labels_json", "must list one label per QP row")
    if list(labels) != list(qp.labels) and source == "mpc":
        raise _Refused("labels_json", "does not match the problem's constraints")
    if source == "qp":
        qp = QP(qp.H, qp.F, qp.G, qp.S_u, qp.w, qp.m, tuple(labels))
    checks.append(("problem", True, f"{source} re-derived: {qp.nu} decision variables, "
                                    f"{qp.G.shape[0]} constraint rows"))
    formulation = _text(d, "formulation")
    if formulation not in FORMULATIONS:
        raise _Refused("formulation", f"unknown formulation {formulation!r}")
    try:
        base = implicit_network(qp, formulation=formulation, scaling="none")
    except InputError as exc:
        raise _Refused("formulation", str(exc)) from None
    scale = _num(d, "scale", shape=(base.n_units,))
    if np.any(scale <= 0):
        raise _Refused("scale", "must be positive")
    ok, detail = scaling_name_check(_text(d, "scaling"), base, scale)
    if ok:
        checks.append(("scaling", True, detail))
    net = base.with_scale(scale, _text(d, "scaling"))
    checks.append(("weights", True, f"{net.n_units} units ({formulation}, {net.scaling} scaling) "
                                    "re-derived from the problem and the scaling vector"))
    return problem, net


def check_network_arrays(d, *, public_key=None, checks=None) -> tuple:
    """Re-derive and re-check a network file's arrays.

    Returns ``(built, checks)``; ``checks`` (appended to in place) lists
    ``(name, ok, detail)`` of every check passed; raises :class:`_Refused`
    at the first claim that fails.
    """
    checks = [] if checks is None else checks
    if _text(d, "format") != FORMAT:
        raise _Refused("format", f"not a lurie-cert network file (format {str(d.get('format'))!r})")
    version = _integer(d, "version")
    if version not in READ_VERSIONS:
        raise _Refused("version", f"format version {version} is not supported (this code reads versions "
                                  f"{', '.join(map(str, READ_VERSIONS))}; rebuild the network)")
    if _text(d, "sha256") != _digest(d):
        raise _Refused("sha256", "checksum mismatch (the file is corrupt or was edited)")
    checks.append(("digest", True, "SHA-256 matches (protects against corruption, not a forger)"))
    unknown = sorted(set(d) - (FIELDS if version == 2 else FIELDS_V3))
    if unknown:
        raise _Refused(unknown[0], f"is not a field of format version {version} (unknown field(s): "
                                   f"{', '.join(unknown)}); nothing reads it, so it can only mislead")
    checks.append(("fields", True, f"{len(d)} fields, all of format version {version}"))
    if "signature" in d or public_key is not None:
        checks.append(_check_signature(d, public_key))
    problem, net = _rebuild(d, checks)
    p, n = net.n_units, net.n
    claim = _text(d, "claim")
    if claim not in CLAIMS:
        raise _Refused("claim", f"unknown claim {claim!r}")
    K = _num(d, "K", shape=(p, p))
    depth = _integer(d, "depth")
    if depth < 0:
        raise _Refused("depth", "must be non-negative")
    tol = float(_num(d, "tol", shape=()))
    if not tol > 0:
        raise _Refused("tol", "must be positive")
    lo, hi = _num(d, "region_lo", shape=(n,)), _num(d, "region_hi", shape=(n,))
    if np.any(lo > hi):
        raise _Refused("region_lo", "exceeds region_hi")
    state_region, multipliers = _region(d, version, lo, hi, n)
    if state_region.kind != "box":
        checks.append(("region", True, f"{state_region.describe()}, non-empty and bounded (LPs); its "
                                       "bounding box matches region_lo, region_hi"))
    pol = _num(d, "polish", shape=(3,))
    if np.any(pol != np.round(pol)) or pol[0] < 1 or pol[1] < 1 or pol[2] < 0 or pol[2] > 1000:
        raise _Refused("polish", f"bad schedule {pol.tolist()}")
    schedule = PolishSchedule(int(pol[0]), int(pol[1]), int(pol[2]))
    cache = _cache(d, net)
    if cache is not None:
        checks.append(("cache", True, f"{cache.n_sets} cached active sets, their laws re-derived from the QP "
                                      f"({cache.keys.shape[0]} buckets); they only guess, every point is "
                                      "certified"))
    try:
        provenance = json.loads(_text(d, "provenance_json"))
    except json.JSONDecodeError:
        raise _Refused("provenance_json", "not JSON") from None
    rate_a = _num(d, "rate", shape=(), allow_nan=True)
    eb_a = _num(d, "error_bound", shape=(), allow_nan=True)
    P = _num(d, "P", shape=(p, p), allow_nan=True)
    T = _num(d, "T", shape=(p,), allow_nan=True)
    kw = dict(net=net, gain=K, depth=depth, tol=tol, region_lo=lo, region_hi=hi, claim=claim,
              problem=problem, polish=schedule, cache=cache, provenance=provenance,
              region=None if state_region.kind == "box" else state_region,
              region_multipliers=multipliers if np.size(multipliers) else None)
    if claim == "measured":
        if not (np.isnan(rate_a) and np.isnan(eb_a) and np.all(np.isnan(P)) and np.all(np.isnan(T))):
            raise _Refused("claim", "a measured network carries no rate, P, T or error bound")
        checks.append(("claim", True, f"measured: depth {depth} is a cap met on sampled states, not a "
                                      "certificate; every evaluation is certified at run time or counted"))
        return BuiltNetwork(**kw), checks
    for k, v in (("rate", rate_a), ("error_bound", eb_a), ("P", P), ("T", T)):
        if np.any(np.isnan(v)):
            raise _Refused(k, "missing for a certified network")
    rate, eb = float(rate_a), float(eb_a)
    ok, why, margins = verify_network_certificate(K, np.asarray(net.D), P, T, rate)
    if not ok:
        raise _Refused("rate/P/T/K", f"the certificate does not verify: {why}")
    checks.append(("LMI", True, f"circle LMI at rate {rate:.6g} holds in numpy: margin "
                                f"{margins.get('lmi', float('nan')):.3g} >= {_LMI_MARGIN:g}"))
    checks.append(("Lyapunov", True, f"P positive definite (smallest eigenvalue "
                                     f"{margins.get('lyapunov', float('nan')):.3g})"))
    checks.append(("multiplier", True, f"T >= 0 (smallest entry {float(T.min()):.3g})"))
    b = _recheck_depth(net, K, P, rate, state_region, tol, depth, eb, region="region", claimant="file",
                       multipliers=multipliers)
    how = ("its vertices" if b.region_bound is None or b.region_bound.method == "vertices" else
           f"the stored dual point of its Lagrangian bound, checked in numpy (smallest eigenvalue "
           f"{b.region_bound.min_eigenvalue:.2g} before the margin shift)")
    checks.append(("depth", True, f"a priori depth {depth} recomputed: error bound {b.error_bound:.3g} "
                                  f"<= tol {tol:g} over the region ({how})"))
    return BuiltNetwork(**kw, rate=rate, error_bound=eb, P=P, T=T), checks


def _region(d, version, lo, hi, n):
    """The file's region (a box for format version 2) and the stored dual point of its bound."""
    from .region import REGION_KINDS, StateRegion

    if version == 2:
        return StateRegion.box(lo, hi), np.zeros(0)
    kind = _text(d, "region_kind")
    if kind not in REGION_KINDS:
        raise _Refused("region_kind", f"unknown region kind {kind!r}")
    mult = _num(d, "region_multipliers")
    if mult.ndim != 1:
        raise _Refused("region_multipliers", "must be a vector")
    try:
        if kind == "box":
            reg = StateRegion.box(lo, hi)
        elif kind == "polytope":
            reg = StateRegion.polytope(_num(d, "region_H"), _num(d, "region_h"), where="region")
        else:
            reg = StateRegion.ellipsoid(_num(d, "region_center"), _num(d, "region_E"), where="region")
    except InputError as exc:
        raise _Refused(f"region_{kind}", str(exc)) from None
    if reg.n != n:
        raise _Refused("region_kind", f"the {kind} has {reg.n} states, the problem {n}")
    if kind != "box":
        scale = 1e-6 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
        if np.any(np.abs(reg.lo - lo) > scale) or np.any(np.abs(reg.hi - hi) > scale):
            raise _Refused("region_lo", f"is not the bounding box of the stored {kind}")
    return reg, mult


def _cache(d, net):
    from .polish import ActiveSetCache

    p = net.n_units
    parts = {}
    for k in ("cache_keys", "cache_lists", "cache_sets"):
        if k not in d or d[k].dtype.kind not in "iu":
            raise _Refused(k, "missing or not integer")
        parts[k] = d[k]
    if parts["cache_keys"].ndim != 2 or parts["cache_keys"].shape[1] != p or parts["cache_sets"].ndim != 2 \
            or parts["cache_sets"].shape[1] != p:
        raise _Refused("cache_keys", f"cached patterns must have {p} columns")
    if parts["cache_sets"].shape[0] == 0:
        return None
    if parts["cache_lists"].ndim != 2 or parts["cache_lists"].shape[0] != parts["cache_keys"].shape[0]:
        raise _Refused("cache_lists", "must list candidate sets for every key")
    try:
        return ActiveSetCache(net, parts["cache_sets"], parts["cache_keys"], parts["cache_lists"])
    except ValueError as exc:
        raise _Refused("cache_sets", str(exc)) from None


def _check_signature(d, public_key):
    """Ed25519 signature of the digest (``cryptography``, the ``sign`` extra)."""
    if public_key is None:
        return ("signature", True, "signed; no public key given, so not checked")
    if "signature" not in d:
        raise _Refused("signature", "the file is not signed, but a public key was given")
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.serialization import load_pem_public_key
    except ImportError:
        raise _Refused("signature", "checking signatures needs the 'sign' extra (cryptography)") from None
    try:
        key = load_pem_public_key(Path(public_key).read_bytes())
    except (OSError, ValueError, TypeError) as exc:
        raise _Refused("public key", f"{public_key}: not a PEM public key ({exc})") from None
    try:
        key.verify(bytes.fromhex(_text(d, "signature")), _text(d, "sha256").encode())
    except (InvalidSignature, ValueError):
        raise _Refused("signature", "does not verify with the given public key") from None
    return ("signature", True, "Ed25519 signature verifies with the given public key")


# --------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------

def save_network(path, built, *, sign_key=None) -> None:
    """Write a :class:`BuiltNetwork` to ``path`` (.npz), atomically; sign it with ``sign_key`` (PEM)."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise InputError(f"{path}: a network file must end in .npz")
    arrays = built.to_arrays()
    if sign_key is not None:
        arrays["signature"] = np.array(_sign(sign_key, str(arrays["sha256"])))

    def writer(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    atomic_write(path, writer)


def _sign(key_path, digest):
    try:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        from cryptography.hazmat.primitives.serialization import load_pem_private_key
    except ImportError:
        raise InputError("signing needs the 'sign' extra: pip install 'lurie-cert[sign]'") from None
    try:
        key = load_pem_private_key(Path(key_path).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(f"{key_path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise InputError(f"{key_path}: not an Ed25519 private key")
    return key.sign(digest.encode()).hex()


def check_network_file(path, *, public_key=None) -> tuple:
    """``(built, checks)`` for ``lurie-cert verify``: raises :class:`InputError` for an unreadable
    file and returns ``(None, checks)`` with the failed check last when a claim fails."""
    d = _read(path)
    checks = []
    try:
        return check_network_arrays(d, public_key=public_key, checks=checks)
    except _Refused as exc:
        return None, checks + [(exc.field, False, exc.why)]


def load_network(path, *, public_key=None) -> BuiltNetwork:
    """Load a network file, re-deriving and re-checking everything; refuse anything else."""
    d = _read(path)
    try:
        built, _ = check_network_arrays(d, public_key=public_key)
    except _Refused as exc:
        raise InputError(f"{path}: refused: {exc.field}: {exc.why}") from None
    return built
