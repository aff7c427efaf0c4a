"""``lurie-cert evaluate``: the MPC law (exact) or a network at given states."""

import numpy as np

from .._util import format_state
from ..errors import InfeasibleStateError, InputError
from ..io import load_problem, load_states, npz_has_format, save_array
from ..network import implicit_network, unroll
from . import Outcome
from ._common import add_json, parse_gain

__all__ = ["register", "run", "first_move_box"]


def register(sub):
    p = sub.add_parser(
        "evaluate", help="evaluate the MPC law or a built network at states",
        description="Evaluate the first control move at each state. For a problem file the exact MPC "
                    "law is the default (--exact); --depth J evaluates the unrolled network instead. "
                    "For a built network file (.npz from 'build') the certified network runs.")
    p.add_argument("target", metavar="PROBLEM|NET.npz")
    p.add_argument("--states", required=True, metavar="FILE",
                   help="states, one per row (.csv without header, or 2-D .npy) (required)")
    p.add_argument("--exact", action="store_true", help="exact MPC law (QP solved, active set verified)")
    p.add_argument("--depth", type=int, help="evaluate the unrolled network with this many layers")
    p.add_argument("--gain", help="unrolling gain K: a number (K = number*I) or a .npy/.csv matrix (default 0)")
    p.add_argument("--formulation", choices=("paper", "merged"), default="merged",
                   help="(with --depth) the network's formulation (default: merged)")
    p.add_argument("--scaling", choices=("none", "jacobi", "auto"), default="jacobi",
                   help="(with --depth) the row scaling of the units (default: jacobi)")
    p.add_argument("--tol", type=float, help="(built network) early-exit tolerance on the control error")
    p.add_argument("--report", metavar="FILE",
                   help="(built network) per-state layers used and error bound (.json or .csv)")
    p.add_argument("--float32", action="store_true", help="(built network) evaluate in float32")
    p.add_argument("--fallback", choices=("none", "exact"), default="none",
                   help="(built network) solve states without a certified bound within tol exactly "
                        "(default: none, they are counted as uncertified and the exit code is 1)")
    p.add_argument("--threads", type=int, help="(built network) worker threads (default: all usable cores)")
    p.add_argument("--public-key", metavar="KEY.pem",
                   help="(built network) require a valid Ed25519 signature by this key")
    p.add_argument("--output", metavar="U.npy|U.csv", help="write the controls to a file; the JSON then omits them")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    if npz_has_format(args.target):
        from .evaluate_network import run_network

        return run_network(args)
    if args.exact and args.depth is not None:
        raise InputError("give either --exact or --depth, not both")
    problem = load_problem(args.target)
    X = load_states(args.states, problem.n if hasattr(problem, "A") else problem.n)
    if args.depth is None:
        from ..exact import solve_exact

        sol = solve_exact(problem, X)
        if not sol.feasible.all():
            bad = np.flatnonzero(~sol.feasible)
            rows = ", ".join(str(i) for i in bad[:10]) + (" ..." if bad.size > 10 else "")
            raise InfeasibleStateError(
                f"{args.states}: {bad.size} of {X.shape[0]} states are infeasible (no input sequence meets "
                f"the constraints; states {rows}, numbered from 0; first x = {format_state(X[bad[0]])}): "
                f"{sol.reason[bad[0]]}; "
                f"'lurie-cert feasible-set' computes the feasible states", states=bad)
        m = problem.m
        # u*_0 satisfies the input bounds; the solver's rounding may not (10.000000000000021 for
        # u_max = 10).  Projection onto a convex set containing u*_0 never increases the distance
        # to it, so the clipped move is as accurate and inside its bounds.
        lo, hi = first_move_box(problem)
        U = np.clip(np.asarray(sol.u)[:, :m], lo, hi)
        method = "exact"
        extra = {"kkt_residual_max": float(np.max(sol.kkt_residual)),
                 "input_box": [_finite_or_text(lo), _finite_or_text(hi)]}
    else:
        net = implicit_network(problem, formulation=args.formulation, scaling=args.scaling)
        K = parse_gain(args.gain, net.n_units)
        out = unroll(net, X, depth=args.depth, gain=K)
        U = out.u[:, : net.m]
        method = f"unrolled ({args.formulation}, {args.scaling} scaling, depth {args.depth})"
        extra = {"depth": args.depth, "formulation": args.formulation, "scaling": args.scaling}
    data = {"status": "ok", "reason": None, "method": method, "states": int(X.shape[0]), "m": int(U.shape[1]),
            **extra}
    if args.output:
        save_array(args.output, U)
        data["output"] = args.output
        text = f"{method}: wrote {U.shape[0]} control moves to {args.output}"
    else:
        data["u"] = U.tolist()
        lines = [f"{method}: first control move at {U.shape[0]} states"]
        for x, u in zip(X[:20], U[:20]):
            lines.append("  x = [" + ", ".join(f"{v:.6g}" for v in x) + "]  ->  u = ["
                         + ", ".join(f"{v:.10g}" for v in u) + "]")
        if U.shape[0] > 20:
            lines.append(f"  ... ({U.shape[0] - 20} more; use --output or --json)")
        text = "\n".join(lines)
    return Outcome(0, data, text)


def first_move_box(problem):
    """``(lo, hi)``: the box of the first move implied by the QP's input-only rows.

    A row of ``G`` with one nonzero entry, on a first-move variable, and no
    state term bounds that variable by ``w_r / G_rk``; for an MPC problem
    these are ``u_min`` and ``u_max`` exactly (coefficients ±1).
    """
    from ..mpc import as_qp

    qp = as_qp(problem)
    G, S, w, m = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w), qp.m
    lo, hi = np.full(m, -np.inf), np.full(m, np.inf)
    for r in range(G.shape[0]):
        nz = np.flatnonzero(G[r])
        if nz.size != 1 or nz[0] >= m or np.any(S[r] != 0):
            continue
        k, g = nz[0], G[r, nz[0]]
        if g > 0:
            hi[k] = min(hi[k], w[r] / g)
        else:
            lo[k] = max(lo[k], w[r] / g)
    return lo, hi


def _finite_or_text(a):
    return [float(v) if np.isfinite(v) else ("inf" if v > 0 else "-inf") for v in a]
