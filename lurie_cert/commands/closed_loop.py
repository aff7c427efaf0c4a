"""``lurie-cert closed-loop``: certify the plant under a network file as deployed, or under a J-layer network.

``closed-loop NET.npz`` certifies the loop under the network file (every
move within the file's tolerance of the MPC move: value-function sublevel
sets and the exact loop's LMI ellipsoid, :func:`lurie_cert.closed_loop.certify_network_loop`);
``closed-loop PROBLEM --layers-per-step J`` the loop under an unpolished
J-layer network (:func:`lurie_cert.closed_loop.certify_closed_loop`).
A regional result has status ``regional``, ``certified: false`` and exit 1,
as ``certify`` does; only a global one is ``certified`` with exit 0.
"""

import json
import time

import numpy as np

from ..errors import InputError
from ..io import atomic_write, load_problem, load_states, npz_has_format
from . import Outcome
from ._common import add_json, check_destination, gain_option, gain_value, progress_printer

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser(
        "closed-loop",
        help="certify the closed loop of the plant under a network file (as deployed) or a J-layer network",
        description="NET.npz: certify the loop x+ = A x + B u of the plant under the network file as deployed "
                    "(every move within the file's tolerance eps of the MPC move: polish, law certificates, "
                    "exact fallback): sublevel sets of the MPC value function and the exact loop's LMI "
                    "ellipsoid, each re-verified in numpy, with the rate inside and the ultimate bound eps "
                    "leaves; the JSON is a certificate document that 'lurie-cert verify' re-checks. "
                    "PROBLEM --layers-per-step J: the loop under the unpolished J-layer network "
                    "(warm-started from the previous sample's last iterate, or cold-started from zero): "
                    "global exponential stability with its rate, or an invariant ellipsoid in (x, network "
                    "state), or the reason why neither holds (input-bounded problems only). A regional "
                    "result has status 'regional' and exit 1; only a global one exits 0.")
    p.add_argument("problem", metavar="NET.npz|PROBLEM")
    p.add_argument("--fallback", choices=("none", "exact"), default="none",
                   help="NET.npz: how the deployment treats a state whose bound is above the tolerance "
                        "(evaluate --fallback); 'exact' makes the per-move error hold at every sample "
                        "(default none: it holds wherever the evaluation is certified)")
    p.add_argument("--states", metavar="FILE",
                   help="states (one per row, .npy/.csv/...) to test for membership of the certified region")
    p.add_argument("--report", metavar="R.json",
                   help="with --states: write in_region per state (0-based) to this JSON file")
    p.add_argument("--time-budget", type=float, default=300.0, metavar="SECONDS",
                   help="stop the search (LMI solves, --min-layers) after this long and report what was "
                        "certified (default: 300)")
    p.add_argument("--layers-per-step", type=int, metavar="J",
                   help="layers J per sample (with --min-layers: the largest J tried, default 16)")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--warm-start", dest="warm_start", action="store_true", default=True,
                       help="carry the last iterate into the next sample (default)")
    start.add_argument("--cold-start", dest="warm_start", action="store_false",
                       help="start the network from zero at every sample (default: warm start)")
    p.add_argument("--gain", help="unrolling gain K: a number (K = number*I), a gain file K.npz from "
                                  "'synthesize --out' (its own scaling is used) or a bare .npy/.csv matrix "
                                  "(default 0)")
    p.add_argument("--min-layers", action="store_true",
                   help="search the fewest layers per sample that certify (doubling, then bisection)")
    p.add_argument("--x-radius", type=float, metavar="R",
                   help="with --min-layers: a regional certificate counts only if it holds from every "
                        "plant state with ||x0|| <= R")
    p.add_argument("--scaling", choices=("none", "jacobi", "auto"), default=None,
                   help="row scaling of the units (default jacobi; a gain file's own scaling wins)")
    p.add_argument("--multiplier", choices=("repeated", "circle", "zames-falb"), default="repeated",
                   help="repeated (default): pairwise slope constraints between channels that apply the "
                        "same function, never worse than circle; circle / zames-falb: certify_rate on the "
                        "lifted Lurie system (global only)")
    p.add_argument("--no-saturation", dest="saturate", action="store_false", default=True,
                   help="certify the unclipped network command (default: the first move is clipped to the "
                        "input bounds, as the actuator does)")
    p.add_argument("--regional-rate", type=float, metavar="RHO",
                   help="rate at which a regional ellipsoid is maximised (default: halfway between the "
                        "loop's rate at the origin and 1)")
    p.add_argument("--solver", choices=("auto", "clarabel", "scs"), default="auto",
                   help="SDP solver (default auto: Clarabel while the LMI has at most 48 rows, lifted states + channels; SCS above)")
    add_json(p)
    p.set_defaults(func=run)


def _report_options(args):
    if args.report is not None and args.states is None:
        raise InputError("--report needs --states FILE (the states whose membership it reports)")
    check_destination(args.report, (".json",), "--report")
    if not (args.time_budget > 0 and args.time_budget < float("inf")):
        raise InputError(f"--time-budget must be a positive number of seconds, found {args.time_budget}")


def _membership(args, inside, data, lines):
    """Per-state membership: counts in the result, the per-state list in --report (atomic)."""
    data["states"] = {"count": int(inside.size), "in_region": int(inside.sum())}
    lines.append(f"  {int(inside.sum())} of {inside.size} given states are in the certified region")
    if args.report is not None:
        doc = {"in_region": [bool(v) for v in inside], "numbering": "0-based rows of " + str(args.states),
               "status": data.get("status")}

        def writer(tmp):
            with open(tmp, "w") as fh:
                json.dump(doc, fh)
        atomic_write(args.report, writer)
        data["report"] = args.report
        lines.append(f"  per-state report: {args.report}")


def _run_network(args):
    from ..closed_loop import certify_network_loop
    from ..netfile import load_network

    for flag, given in (("--layers-per-step", args.layers_per_step is not None), ("--min-layers", args.min_layers),
                        ("--gain", args.gain is not None), ("--scaling", args.scaling is not None),
                        ("--x-radius", args.x_radius is not None), ("--regional-rate", args.regional_rate is not None),
                        ("--no-saturation", not args.saturate), ("--cold-start", not args.warm_start)):
        if given:
            raise InputError(f"{flag} does not apply to a network file (its gain, scaling and evaluation are in "
                             "the file); give the problem for a J-layer network")
    built = load_network(args.problem)
    X = load_states(args.states, built.n) if args.states is not None else None
    cert = certify_network_loop(built, fallback=args.fallback, time_budget=args.time_budget,
                                progress=progress_printer(), source=str(args.problem))
    data, lines = cert.to_json(), [cert.summary()]
    if X is not None:
        _membership(args, cert.in_region(X), data, lines)
    return Outcome(0 if cert.certified else 1, data, "\n".join(lines))


def _options(args):
    if args.fallback != "none":
        raise InputError("--fallback applies to a network file (NET.npz), not to a problem")
    if args.layers_per_step is not None and args.layers_per_step < 1:
        raise InputError(f"--layers-per-step must be at least 1, found {args.layers_per_step}")
    if args.layers_per_step is None and not args.min_layers:
        raise InputError("--layers-per-step J is required (or use --min-layers)")
    if args.x_radius is not None and not (args.x_radius > 0 and args.x_radius < float("inf")):
        raise InputError(f"--x-radius must be a positive finite number, found {args.x_radius}")
    if args.x_radius is not None and not args.min_layers:
        raise InputError("--x-radius only applies with --min-layers")
    if args.regional_rate is not None and not 0 < args.regional_rate < 1:
        raise InputError(f"--regional-rate must be in (0, 1), found {args.regional_rate}")


def run(args):
    from ..closed_loop import certify_closed_loop, min_layers
    from ..gainfile import GainFile
    from ..mpc import MPCProblem, as_qp
    from ..network import implicit_network

    _report_options(args)
    if npz_has_format(args.problem):
        return _run_network(args)
    _options(args)
    problem = load_problem(args.problem)
    if not isinstance(problem, MPCProblem):
        raise InputError(f"{args.problem}: the closed loop needs the plant (A, B): give an MPC problem, "
                         "not a raw [qp]")
    gain, scaling = gain_option(args.gain), args.scaling or "jacobi"
    gain_record = {"source": "none (K = 0)" if args.gain is None else "number"}
    if isinstance(gain, GainFile):
        gain_record = {"source": f"gain file {args.gain}", "scaling": gain.scaling}
        if gain.formulation != "merged":
            raise InputError(f"--gain {args.gain}: the gain was made for the {gain.formulation} formulation; "
                             "the closed loop uses the merged network")
        gain.check_problem(as_qp(problem), implicit_network(problem, scaling="none").n_units)
        if args.scaling is not None:
            raise InputError(f"--gain {args.gain} is a gain file and carries its own scaling; drop --scaling")
        gain, scaling = gain.K, gain.scale
    else:
        gain = gain_value(gain)
        gain = 0.0 if gain is None else gain
        if args.gain is not None and not isinstance(gain, float):
            gain_record = {"source": f"matrix {args.gain}"}
    options = dict(gain=gain, scaling=scaling, multiplier=args.multiplier, saturate=args.saturate,
                   regional_rate=args.regional_rate, solver=args.solver)
    progress = progress_printer()
    X = load_states(args.states, problem.n) if args.states is not None else None
    deadline = time.monotonic() + args.time_budget
    if args.min_layers:
        search = min_layers(problem, warm_start=args.warm_start, max_layers=args.layers_per_step or 16,
                            x_radius=args.x_radius, progress=progress, time_budget=args.time_budget, **options)
        data, lines, cert = search.to_json(), [search.summary()], search.certificate
    else:
        cert = certify_closed_loop(problem, layers_per_step=args.layers_per_step, warm_start=args.warm_start,
                                   progress=progress, deadline=deadline, **options)
        data, lines = cert.to_json(), [cert.summary()]
    if data.get("gain") is not None or cert is None:
        data["gain_source"] = gain_record
    if X is not None:
        inside = (np.array([cert.contains(x) for x in X], dtype=bool) if cert is not None
                  else np.zeros(X.shape[0], dtype=bool))
        _membership(args, inside, data, lines)
    return Outcome(0 if data.get("status") == "certified" else 1, data, "\n".join(lines))
