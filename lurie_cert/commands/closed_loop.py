"""``lurie-cert closed-loop``: certify the plant under a J-layer network, warm- or cold-started."""

from ..errors import InputError
from ..io import load_problem
from . import Outcome
from ._common import add_json, gain_option, gain_value, progress_printer

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser(
        "closed-loop", help="certify the closed loop of the plant under a J-layer network",
        description="Certify the loop x+ = A x + B sat(u0), u0 the first move of the unrolled network "
                    "run for J layers per sample (warm-started from the previous sample's last iterate, "
                    "or cold-started from zero): global exponential stability with its rate, or an "
                    "invariant ellipsoid in (x, network state) with the rate inside it, or the reason "
                    "why neither holds. Input-bounded problems only.")
    p.add_argument("problem", metavar="PROBLEM")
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


def _options(args):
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

    _options(args)
    problem = load_problem(args.problem)
    if not isinstance(problem, MPCProblem):
        raise InputError(f"{args.problem}: the closed loop needs the plant (A, B): give an MPC problem, "
                         "not a raw [qp]")
    gain, scaling = gain_option(args.gain), args.scaling or "jacobi"
    if isinstance(gain, GainFile):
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
    options = dict(gain=gain, scaling=scaling, multiplier=args.multiplier, saturate=args.saturate,
                   regional_rate=args.regional_rate, solver=args.solver)
    progress = progress_printer()
    if args.min_layers:
        search = min_layers(problem, warm_start=args.warm_start, max_layers=args.layers_per_step or 16,
                            x_radius=args.x_radius, progress=progress, **options)
        return Outcome(0 if search.certified else 1, search.to_json(), search.summary())
    cert = certify_closed_loop(problem, layers_per_step=args.layers_per_step, warm_start=args.warm_start,
                               progress=progress, **options)
    return Outcome(0 if cert.certified else 1, cert.to_json(), cert.summary())
