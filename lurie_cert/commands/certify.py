"""``lurie-cert certify``: certify the convergence rate of a network or a Lurie system."""

from dataclasses import replace

from ..errors import InputError
from ..io import load_problem, read_table_file
from ..verify import SCHEMA
from . import Outcome
from ._common import (add_json, add_region, add_soft, gain_option, gain_value, progress_printer, soft_problem,
                      state_region)

__all__ = ["register", "run", "add_certificate_options"]


def add_certificate_options(p, *, gain=True):
    if gain:
        p.add_argument("--gain", help="unrolling gain K: a number (K = number*I), a gain file K.npz from "
                                      "'synthesize --out' (which carries its formulation and row scaling: "
                                      "--scaling is then ignored) or a bare .npy/.csv matrix (certified "
                                      "under --scaling) (default 0)")
    p.add_argument("--multiplier", choices=("circle", "zames-falb"), default="circle",
                   help="circle criterion, or Zames-Falb FIR multipliers on top of it (default: circle)")
    p.add_argument("--fir-order", type=int, default=1, metavar="L", help="Zames-Falb FIR lags (default 1)")
    # defaults None: a gain file's own formulation and scaling win, and we can say so
    p.add_argument("--formulation", choices=("paper", "merged"), default=None, help="(default merged)")
    p.add_argument("--scaling", choices=("none", "jacobi", "auto"), default=None,
                   help="row scaling of the units (default auto: Jacobi and the minimum-condition "
                        "scaling, the better kept; never worse than jacobi)")
    p.add_argument("--solver", choices=("auto", "clarabel", "scs", "riccati"), default="auto",
                   help="where no closed form applies (default auto: Clarabel up to 16 units, beyond them "
                        "the KYP/Riccati path; riccati: multipliers searched in the frequency domain, P "
                        "from a Riccati equation, verified like an SDP's point; scs/clarabel force the SDP)")


def register(sub):
    p = sub.add_parser(
        "certify", help="certify the convergence rate of the unrolled network (or of a Lurie system)",
        description="Certify the rate of the error dynamics e+ = K e + (I-K) D phi(e) of the unrolled "
                    "network of PROBLEM, or of the general Lurie system in LURIE.toml ([lurie] table).")
    p.add_argument("target", metavar="PROBLEM|LURIE.toml")
    add_soft(p)
    add_certificate_options(p)
    add_region(p, box_help="states sampled for the local certificates of state-constrained problems "
                           "(default: the box of the state bounds)")
    p.add_argument("--time-budget", type=float, default=60.0, metavar="SECONDS",
                   help="stop the local certificates of state-constrained problems after this long and "
                        "report the coverage (default: 60)")
    add_json(p)
    p.set_defaults(func=run)


def _fir(args):
    if args.fir_order < 1:
        raise InputError(f"--fir-order must be at least 1, found {args.fir_order}")
    return args.fir_order  # the circle criterion has no lags and does not use it (Multiplier.from_options)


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
        out.update({"status": "certified" if cert.certified else "not_certified", "schema": SCHEMA,
                    "kind": "lurie", "region": None, "target": "lurie", "simulated_rate": sim,
                    "system": {"A": system.A.tolist(), "B": system.B.tolist(), "C": system.C.tolist(),
                               "D": None if system.D is None else system.D.tolist(),
                               "slope": [float(v) for v in system.slope]}})
        return Outcome(0 if cert.certified else 1, out,
                       cert.summary() + f"\nsimulated worst decay (random slope-restricted channels): {sim:.6g}")
    problem = soft_problem(load_problem(args.target), args.soft)
    from ..certify_network import certify_network
    from ..gainfile import GainFile

    states = None
    region = state_region(args, problem.n)
    if region is not None:
        import numpy as np

        states = region.sample(np.random.default_rng(0), 300)
    gain = gain_option(args.gain)
    if not isinstance(gain, GainFile):
        gain = gain_value(gain)
    formulation = args.formulation or "merged"
    scaling = args.scaling or "auto"
    note = None
    if isinstance(gain, GainFile):
        if args.formulation is not None and args.formulation != gain.formulation:
            raise InputError(f"--gain {args.gain}: the gain was synthesised for the {gain.formulation} "
                             f"formulation, not --formulation {args.formulation}")
        note = (f"gain from the gain file {args.gain}: its own {gain.formulation} formulation and "
                f"{gain.scaling} scaling vector are used"
                + (f" (--scaling {args.scaling} ignored)" if args.scaling else " (not the --scaling option)"))
        if gain.multiplier != args.multiplier:
            note += (f"; it was synthesised with the {gain.multiplier} multiplier and is certified here with "
                     f"the {args.multiplier} one (--multiplier)")
    elif args.gain is not None and not _is_number(args.gain):
        note = (f"gain from the bare matrix {args.gain}: a matrix carries no row scaling, so it is "
                f"certified under --scaling {scaling}; a gain means what it does only with the scaling it "
                "was made for (synthesize --out K.npz writes a gain file that carries it)")
    res = certify_network(problem, gain=gain, states=states, multiplier=args.multiplier,
                          fir_order=_fir(args), formulation=formulation, scaling=scaling,
                          solver=args.solver, progress=progress,
                          time_budget=args.time_budget)
    if note:
        res = replace(res, extra={**res.extra, "gain_note": note})
    result, text = res.to_json(), res.summary()
    if args.soft is not None:
        result["soft"] = {"weight": args.soft}
        text = (f"for the MPC with SOFT state bounds (weight {args.soft:g} s^2; build --soft bounds the "
                f"violation)\n") + text
    result["gain_source"] = ("gain file" if isinstance(gain, GainFile) else "none (K = 0)" if gain is None
                             else "number" if _is_number(gain) else "matrix")
    system = getattr(res.certificate, "system", None)
    if system is not None and system.n_channels <= 400:
        result["simulated_rate"] = _simulated(system)
        text += f"\nsimulated worst decay (random slope-restricted channels): {result['simulated_rate']:.6g}"
    return Outcome(0 if res.certified else 1, result, text)


def _is_number(text):
    try:
        float(text)
    except (TypeError, ValueError):
        return False
    return True


def _simulated(system):
    """Empirical worst decay with random slope-restricted channels (a lower estimate, not a bound)."""
    from ..certify import simulated_worst_rate

    return float(simulated_worst_rate(system, n_trials=20, n_steps=120))
