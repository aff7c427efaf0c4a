"""``lurie-cert synthesize``: the fastest certified unrolling gain K, written with its network."""

import numpy as np

from ..errors import InputError
from ..io import load_problem
from . import Outcome
from ._common import add_json, add_soft, soft_problem, progress_printer

def register(sub):
    p = sub.add_parser("synthesize", help="synthesise the fastest certified unrolling gain K",
                       description="Synthesise the unrolling gain K with the fastest certified rate "
                                   "for the network of PROBLEM (Schur complement with Z = P K). The JSON is a "
                                   "certificate document (schema lurie-cert-certificate/1) that "
                                   "'lurie-cert verify' re-checks.")
    p.add_argument("problem", metavar="PROBLEM")
    p.add_argument("--structure", choices=("full", "diagonal", "scalar"), default="full",
                   help="the gains allowed (default: full)")
    p.add_argument("--multiplier", choices=("circle", "zames-falb"), default="circle",
                   help="circle criterion, or Zames-Falb FIR multipliers (default: circle)")
    p.add_argument("--fir-order", type=int, default=1, metavar="L", help="Zames-Falb FIR lags (default: 1)")
    p.add_argument("--formulation", choices=("paper", "merged"), default="merged",
                   help="one unit per bound (merged) or per QP row (paper) (default: merged)")
    p.add_argument("--scaling", choices=("none", "jacobi", "auto"), default="auto",
                   help="row scaling (default auto: Jacobi and the minimum-condition scaling, geometric "
                        "centring; the faster kept)")
    add_soft(p)
    p.add_argument("--out", metavar="K.npz",
                   help="write a gain file (.npz): K with its formulation, row-scaling vector, rate and the "
                        "fingerprint of the problem, for 'certify --gain K.npz'")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    from ..build import synthesize_network
    from ..gainfile import GainFile, qp_fingerprint, save_gain
    from ..verify import network_fields

    if args.fir_order < 1:
        raise InputError(f"--fir-order must be at least 1, found {args.fir_order}")
    if args.out and not args.out.lower().endswith(".npz"):
        raise InputError(f"--out {args.out}: must end in .npz (a gain file: a bare matrix loses the row "
                         "scaling the gain was synthesised for; np.load(FILE)['K'] gives the matrix)")
    problem = soft_problem(load_problem(args.problem), args.soft)
    progress = progress_printer()
    res = synthesize_network(
        problem, formulation=args.formulation, scaling=args.scaling, structure=args.structure,
        multiplier=args.multiplier, fir_order=args.fir_order,
        progress=progress)
    net, syn = res.net, res.synthesis
    label = net.scaling
    K = np.asarray(syn.gain)
    data = syn.to_json()
    cert = data["certificate"]
    data.update(network_fields(net, K, problem=problem))
    data.update({"status": "certified" if syn.certified else "not_certified",
                 "structure": args.structure, "lyapunov": cert.get("lyapunov"),
                 "multiplier": cert.get("multiplier"), "margins": cert.get("margins")})
    text = f"{args.structure} gain, {args.formulation} formulation, {label} scaling\n" + syn.summary()
    if args.soft is not None:
        data["soft"] = {"weight": args.soft}
        text = f"for the MPC with SOFT state bounds (weight {args.soft:g} s^2)\n" + text
    if syn.certified and args.out:
        save_gain(args.out, GainFile(K=K, scale=np.asarray(net.scale), scaling=label,
                                     formulation=net.formulation, fingerprint=qp_fingerprint(net.qp),
                                     rate=syn.rate, structure=args.structure, multiplier=args.multiplier))
        data["out"] = args.out
        text += (f"\nwrote the gain file {args.out} (K, the {label} scaling vector, the formulation, the rate "
                 f"and the problem's fingerprint): certify it with --gain {args.out}")
    elif args.out:
        text += f"\nnot certified: {args.out} not written"
    return Outcome(0 if syn.certified else 1, data, text)
