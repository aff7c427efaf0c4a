"""``lurie-cert build``: a network file with a certified depth for a tolerance over a region of states."""

import numpy as np

from ..errors import InputError
from ..io import load_problem
from ..netfile import save_network
from . import Outcome
from ._common import add_json, add_region, add_soft, progress_printer, state_region

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser("build", help="build a certified network for a tolerance over a box of states",
                       description="Try the candidate row scalings and gains, certify each, bound its depth "
                                   "for the tolerance over the state box, measure the work it needs with "
                                   "the verified polish on sampled states, keep the cheapest, check it "
                                   "against the exact MPC and write the network file. Writes nothing if it "
                                   "cannot certify.")
    p.add_argument("problem", metavar="PROBLEM", help="MPC problem (.toml, .npz, .mat) or raw [qp]")
    p.add_argument("--tol", type=float, required=True,
                   help="bound on the first-move error |u - u*|_inf (required)")
    add_region(p, box_help="the box of states over which the depth is certified (this or --state-region "
                           "is required)", required=True)
    p.add_argument("--out", required=True, metavar="NET.npz", help="network file to write (required)")
    p.add_argument("--structure", choices=("full", "diagonal", "scalar"), default="full",
                   help="gains allowed (default: full)")
    p.add_argument("--scaling", choices=("none", "jacobi", "auto"), default="auto",
                   help="row scalings tried (default: auto = Jacobi and both minimum-condition scalings)")
    p.add_argument("--samples", type=int, default=2000,
                   help="random states of the box for the measured work and the check (default: 2000)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the samples (default: 0)")
    p.add_argument("--objective", choices=("mean", "worst-case"), default="mean",
                   help="candidate choice: mean = the least measured mean work among the candidates whose "
                        "certified layer count is within twice the smallest (batch evaluation); worst-case = "
                        "the least certified worst-case work, depth x layer cost + every polish attempt "
                        "(real-time deployment; no polish is a candidate) (default: mean)")
    add_soft(p)
    p.add_argument("--feasible-part", action="store_true",
                   help="build over the feasible part of the box: sampled states where the MPC has no "
                        "feasible input sequence are dropped (default: they make the build fail); the "
                        "result reports the feasible fraction, measured on the samples")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="measure the polish schedules of a network without a convergence certificate "
                        "(state constraints) on a Dask cluster: its scheduler's address, or 'local' for "
                        "a local cluster (needs the 'dask' extra; default: in this process)")
    p.add_argument("--sign", metavar="KEY.pem", help="sign the file with this Ed25519 private key "
                                                     "(needs the 'sign' extra; default: unsigned)")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    from ..build import build_network

    if not args.out.lower().endswith(".npz"):
        raise InputError(f"--out {args.out}: a network file must end in .npz")
    if args.samples < 1:
        raise InputError(f"--samples must be at least 1, found {args.samples}")
    problem = load_problem(args.problem)
    region = state_region(args, problem.n)
    res = build_network(problem, tol=args.tol, region=region, structure=args.structure,
                        scaling=args.scaling, check_samples=args.samples, seed=args.seed,
                        soft=args.soft, feasible_part=args.feasible_part, scheduler=args.scheduler,
                        objective=args.objective,
                        progress=progress_printer())
    save_network(args.out, res.built, sign_key=args.sign)
    data = {**res.to_json(), **_certificate_fields(res.built), "out": args.out, "signed": bool(args.sign)}
    return Outcome(0, data, res.summary() + f"\n  written to {args.out}" + (" (signed)" if args.sign else ""))


def _certificate_fields(built):
    """The certificate document's fields (schema lurie-cert-certificate/1, ``lurie-cert verify``)."""
    from ..verify import network_fields

    out = network_fields(built.net, built.gain, problem=built.problem)
    if built.region is not None:
        out["state_region"] = built.state_region.to_json()
    if built.region_multipliers is not None:
        out["region_multipliers"] = np.asarray(built.region_multipliers).tolist()
    if not built.certified:  # "measured": no convergence certificate to carry (verify NET.npz instead)
        return out
    out.update({"lyapunov": np.asarray(built.P).tolist(),
                "multiplier": {"kind": "circle", "order": 0, "effective_order": 0,
                               "coefficients": {"T": np.asarray(built.T).tolist()}}})
    return out
