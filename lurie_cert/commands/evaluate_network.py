"""``lurie-cert evaluate NET.npz --states FILE``: batched certified evaluation.

Dispatched from :mod:`lurie_cert.commands.evaluate` for network files.  The
states run through :func:`lurie_cert.fasteval.evaluate_batch` (compiled
kernel, chunked, certified early exit and verified polish); every state gets
a bound on its first-move error and one status (``STATUSES``):

- ``certified``: the network's own bound (early exit, a priori depth);
- ``polished``: the verified active-set polish or a cached law;
- ``fallback_exact``: no bound within the tolerance, solved exactly (``--fallback exact``);
- ``uncertified``: no bound within the tolerance (the network's output is kept);
- ``infeasible``: the MPC has no feasible input sequence there (bound inf, output NaN).

Every state is written, whatever the others' statuses.  States outside the
network's certified region are flagged separately (``inside_region``): the a
priori depth was certified over the region only, so theirs are the run-time
bounds alone, and any status can go with it.

Without an uncertified state this path imports numpy only (no scipy, no
CVXPY), so that it starts fast; feasibility is decided (a linear program
per state) only for the states that have no certified bound.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._util import format_state, jsonable
from ..errors import InputError
from ..io import atomic_write, load_states, save_array
from . import Outcome
from ._common import check_destination

__all__ = ["run_network", "write_report"]

_F32_SAMPLE = 20000


_METHODS = ("network", "polished", "exact", "none")
STATUSES = ("certified", "polished", "fallback_exact", "uncertified", "infeasible")


def write_report(path, result, method, status):
    """Per-state layers used, bound, method, status and region flag, as .csv or .json (atomic).

    States are numbered from 0.  ``method`` per state: 0 network (early exit
    or cap), 1 polished, 2 exact fallback, 3 none (infeasible); ``status``
    per state: an index into ``STATUSES``.  An infinite bound is written ``inf`` in the .csv and ``null``
    in the .json (the package's JSON convention, :func:`lurie_cert._util.jsonable`).
    """
    path = Path(path)
    idx = np.arange(result.layers.size)
    if path.suffix.lower() == ".csv":
        table = np.column_stack([idx, result.layers, result.bound, method, result.inside.astype(int), status])

        def writer(tmp):
            with open(tmp, "w") as fh:
                fh.write("state,layers,bound,method,inside_region,status\n")
                for row in table:
                    fh.write(f"{int(row[0])},{int(row[1])},{row[2]:.17g},{_METHODS[int(row[3])]},"
                             f"{int(row[4])},{STATUSES[int(row[5])]}\n")
    else:
        doc = {"layers": result.layers.tolist(),
               "bound": jsonable(np.asarray(result.bound)),
               "method": [_METHODS[int(k)] for k in method],
               "status": [STATUSES[int(k)] for k in status],
               "inside_region": result.inside.tolist()}

        def writer(tmp):
            with open(tmp, "w") as fh:
                json.dump(doc, fh)
    atomic_write(path, writer)


def run_network(args):
    from ..fasteval import evaluate_batch, float32_error_effect
    from ..netfile import load_network

    for flag, given in (("--exact", getattr(args, "exact", False)),
                        ("--depth", getattr(args, "depth", None) is not None),
                        ("--gain", getattr(args, "gain", None) is not None)):
        if given:
            raise InputError(f"{flag} does not apply to a built network file (its depth, gain and "
                             f"certificate are in the file; use --fallback exact for exact solves)")
    tol = args.tol
    if tol is not None and not (np.isfinite(tol) and tol > 0):
        raise InputError(f"--tol must be positive and finite, found {tol}")
    if args.threads is not None and args.threads < 1:
        raise InputError(f"--threads must be at least 1, found {args.threads}")
    check_destination(args.output, (".npy", ".csv"), "--output")
    check_destination(args.report, (".csv", ".json"), "--report")
    built = load_network(args.target, public_key=args.public_key)
    X = load_states(args.states, built.n)
    dtype = np.float32 if args.float32 else np.float64
    res = evaluate_batch(built, X, tol=tol, dtype=dtype, threads=args.threads)
    tol_used = built.tol if tol is None else float(tol)
    U, bound = res.U.copy(), res.bound.copy()
    method = np.where(res.polished, 1, 0).astype(np.int8)
    infeasible = np.asarray(res.infeasible, dtype=bool).copy()
    uncert = ~(bound <= tol_used) & ~infeasible
    if uncert.any():
        # only here does the command need scipy: who has no feasible input sequence at all?
        from ..exact import feasible_states

        idx = np.flatnonzero(uncert)
        infeasible[idx[~feasible_states(built.net.qp, X[idx])]] = True
        uncert &= ~infeasible
    if args.fallback == "exact" and uncert.any():
        from ..exact import solve_exact

        idx = np.flatnonzero(uncert)
        sol = solve_exact(built.net.qp, X[idx])
        ok = np.asarray(sol.feasible)
        U[idx[ok]] = np.clip(np.asarray(sol.u)[ok, : built.m], *_first_box(built))
        bound[idx[ok]] = 0.0
        method[idx[ok]] = 2
        infeasible[idx[~ok]] = True  # the exact solver found no feasible sequence either
        uncert[idx] = False
    U[infeasible] = np.nan
    bound[infeasible] = np.inf
    method[infeasible] = 3
    status = np.where(infeasible, 4, np.where(uncert, 3, np.where(method == 2, 2, np.where(method == 1, 1, 0))))
    n_uncert, n_infeas = int(np.count_nonzero(uncert)), int(np.count_nonzero(infeasible))
    outside = int(np.count_nonzero(~res.inside))
    answered = ~infeasible
    finite = bound[answered][np.isfinite(bound[answered])]
    data = {
        "status": "ok", "reason": None,
        "method": "certified network" if built.certified else "network with run-time certificates",
        "claim": built.claim, "states": int(X.shape[0]), "m": int(built.m),
        "dtype": res.dtype, "backend": res.backend, "backend_reason": res.backend_reason, "tol": tol_used,
        "layers_mean": float(res.layers.mean()), "layers_max": int(res.layers.max()),
        "layers_min": int(res.layers.min()), "depth": int(built.depth),
        "apriori_depth": int(built.depth) if built.certified else None,
        "polished": float(np.mean(res.polished)),
        "uncertified": n_uncert,
        "infeasible": n_infeas,
        "fallback_exact": int(np.count_nonzero(method == 2)),
        "bound_max": float(finite.max()) if finite.size and finite.size == answered.sum() else None,
        "bound_max_scope": "over the feasible states",
        "rate": float(built.rate) if built.certified else None,
        "outside_region": outside,
        "statuses": {name: int(np.count_nonzero(status == k)) for k, name in enumerate(STATUSES)},
    }
    code = 0
    reasons = []
    if n_uncert:
        first = int(np.flatnonzero(uncert)[0])
        reasons.append(f"{n_uncert} of {X.shape[0]} states have no certified bound within tol {tol_used:g}, "
                       f"first: state {first} (0-based) x = {format_state(X[first])} (use --fallback exact to "
                       f"solve them exactly)")
    if n_infeas:
        first = int(np.flatnonzero(infeasible)[0])
        reasons.append(f"{n_infeas} of {X.shape[0]} states are infeasible: the MPC has no input sequence "
                       f"that meets its constraints there (their output is NaN, their bound inf), first: "
                       f"state {first} (0-based) x = {format_state(X[first])}; 'lurie-cert feasible-set' "
                       f"computes the feasible states' region")
    if reasons:
        data["status"] = "uncertified" if n_uncert else "infeasible"
        data["reason"] = "; ".join(reasons)
        code = 1
    if args.float32:
        effect, k = float32_error_effect(built, X, res.U, sample=_F32_SAMPLE, tol=tol)
        data["float32_error_effect"] = effect
        data["float32_effect_sample"] = k
        data["float32_bound_note"] = ("bound includes float32 rounding: c/(1-rate) ||T(w)-w||_P "
                                      "recomputed in float64 at the float32 iterate w")
    if args.output:
        save_array(args.output, U)
        data["output"] = args.output
    else:
        data["u"] = jsonable(U)  # NaN (infeasible states) as null
    if args.report:
        write_report(args.report, _Report(res.layers, bound, res.inside), method, status)
        data["report"] = args.report
    notes = [f"ran the numpy backend: {res.backend_reason}"] if res.backend_reason else []
    return Outcome(code, data, _text(data, X, U, args), notes=notes)


class _Report:
    def __init__(self, layers, bound, inside):
        self.layers, self.bound, self.inside = layers, bound, inside


def _first_box(built):
    from ..polish import Polisher

    pol = Polisher(built.net)
    return pol.first_lo, pol.first_hi


def _text(data, X, U, args):
    head = ("certified network" if data["claim"] == "certified"
            else "network (no convergence certificate: each state certified at run time)")
    cap = (f"a priori depth {data['depth']}" if data["claim"] == "certified"
           else f"cap {data['depth']}, measured on sampled states")
    bmax = "inf" if data["bound_max"] is None else f"{data['bound_max']:.3g}"
    lines = [f"{head} ({data['dtype']}, {data['backend']} kernel): first control move at "
             f"{data['states']} states",
             f"  layers used: mean {data['layers_mean']:.2f}, max {data['layers_max']} ({cap}); "
             f"{100 * data['polished']:.1f}% certified exact by the verified polish; bound on |u - u*|: "
             f"max {bmax} (tolerance {data['tol']:.3g})"]
    if data["uncertified"] or data["infeasible"]:
        lines.append(f"  NOT CERTIFIED: {data['reason']}")
    if data["fallback_exact"]:
        lines.append(f"  {data['fallback_exact']} state(s) had no certified bound within the tolerance and "
                     f"were solved exactly (--fallback exact)")
    if data["outside_region"]:
        lines.append(f"  {data['outside_region']} state(s) outside the certified region: their bound "
                     f"is the run-time one only")
    if "float32_error_effect" in data:
        lines.append(f"  float32 effect: max |u32 - u64| = {data['float32_error_effect']:.3g} on "
                     f"{data['float32_effect_sample']} states (the bound includes the rounding)")
    if args.output:
        lines.append(f"  wrote {data['states']} control moves to {args.output}")
    else:
        for x, u in zip(X[:20], U[:20]):
            lines.append("  x = [" + ", ".join(f"{v:.6g}" for v in x) + "]  ->  u = ["
                         + ", ".join(f"{v:.10g}" for v in u) + "]")
        if U.shape[0] > 20:
            lines.append(f"  ... ({U.shape[0] - 20} more; use --output or --json)")
    if args.report:
        lines.append(f"  per-state report: {args.report}")
    return "\n".join(lines)
