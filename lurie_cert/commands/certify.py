"""``lurie-cert certify``: certify the convergence rate of a network or a Lurie system."""

from ..errors import InputError
from ..io import load_problem, read_table_file
from . import Outcome
from ._common import add_json, parse_gain, progress_printer


def add_certificate_options(p, *, gain=True):
    if gain:
        p.add_argument("--gain", help="unrolling gain K: a number (K = number*I) or a .npy/.csv matrix (default 0)")
    p.add_argument("--multiplier", choices=("circle", "zames-falb"), default="circle")
    p.add_argument("--fir-order", type=int, default=1, metavar="L", help="Zames-Falb FIR lags (default 1)")
    p.add_argument("--formulation", choices=("paper", "merged"), default="merged")
    p.add_argument("--scaling", choices=("none", "jacobi", "auto"), default="auto",
                   help="row scaling of the units (default auto: never worse than jacobi)")
    p.add_argument("--solver", choices=("auto", "clarabel", "scs", "riccati"), default="auto",
                   help="auto: Clarabel up to 16 units, beyond them the KYP/Riccati path (riccati: "
                        "multipliers searched in the frequency domain, P from a Riccati equation, "
                        "verified like an SDP's point); scs/clarabel force the SDP")


def register(sub):
    p = sub.add_parser(
        "certify", help="certify the convergence rate of the unrolled network (or of a Lurie system)",
        description="Certify the rate of the error dynamics e+ = K e + (I-K) D phi(e) of the unrolled "
                    "network of PROBLEM, or of the general Lurie system in LURIE.toml ([lurie] table).")
    p.add_argument("target", metavar="PROBLEM|LURIE.toml")
    add_certificate_options(p)
    add_json(p)
    p.set_defaults(func=run)


def _fir(args):
    if args.fir_order < 1:
        raise InputError(f"--fir-order must be at least 1, found {args.fir_order}")
    return args.fir_order if args.multiplier == "zames-falb" else 1


def run(args):
    from ..certify import certify_rate
    from ..lurie import LurieSystem

    progress = progress_printer()
    data = read_table_file(args.target)
    if "lurie" in data:
        system = LurieSystem.from_toml_table(data["lurie"])
        cert = certify_rate(system, multiplier=args.multiplier, fir_order=_fir(args),
                            solver=args.solver, progress=progress)
        out = cert.to_json()
        sim = _simulated(system)
        out.update({"region": None, "target": "lurie", "simulated_rate": sim})
        return Outcome(0 if cert.certified else 1, out,
                       cert.summary() + f"\nsimulated worst decay (random slope-restricted channels): {sim:.6g}")
    problem = load_problem(args.target)
    from ..certify_network import certify_network

    res = certify_network(problem, gain=args.gain, multiplier=args.multiplier,
                                 fir_order=_fir(args), formulation=args.formulation,
                                 scaling=args.scaling, solver=args.solver, progress=progress,
                                 parse_gain=parse_gain)
    result, text = res.to_json(), res.summary()
    system = getattr(res.certificate, "system", None)
    if system is not None and system.n_channels <= 400:
        result["simulated_rate"] = _simulated(system)
        text += f"\nsimulated worst decay (random slope-restricted channels): {result['simulated_rate']:.6g}"
    return Outcome(0 if res.certified else 1, result, text)


def _simulated(system):
    """Empirical worst decay with random slope-restricted channels (a lower estimate, not a bound)."""
    from ..certify import simulated_worst_rate

    return float(simulated_worst_rate(system, n_trials=20, n_steps=120))
