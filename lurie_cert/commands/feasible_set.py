"""``lurie-cert feasible-set PROBLEM``: where the MPC is feasible (outer and inner polytopes, a box)."""

from __future__ import annotations

from ..errors import InputError
from ..io import atomic_write, load_problem
from . import Outcome
from ._common import add_json, parse_box

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser(
        "feasible-set", help="the states where the MPC is feasible: polytopes and the largest box inside",
        description="Compute where the MPC has a feasible input sequence (its feasible states, a convex "
                    "polytope): an outer polytope (support LPs; every feasible state is inside), an inner "
                    "one (the hull of feasible states; every state inside is feasible) and the largest box "
                    "of the --state-box's shape inside it, to use as build's --state-box. With state "
                    "constraints the feasible states are a polytope, not a box.")
    p.add_argument("problem", metavar="PROBLEM", help="MPC problem (.toml, .npz, .mat) or raw [qp]")
    p.add_argument("--state-box", metavar="lo:hi,lo:hi,...",
                   help="box of interest: every set is intersected with it, and the largest box has its "
                        "shape (needed when the feasible states are unbounded)")
    p.add_argument("--directions", type=int, help="random support directions besides the 2n axes (default 4n)")
    p.add_argument("--out", metavar="REGION.toml",
                   help="write the inner polytope as a [polytope] region file (H, h: H x <= h)")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    from ..feasible import feasible_set

    if args.out is not None and not args.out.lower().endswith(".toml"):
        raise InputError(f"--out {args.out}: a region file must end in .toml")
    if args.directions is not None and args.directions < 0:
        raise InputError(f"--directions must be at least 0, found {args.directions}")
    problem = load_problem(args.problem)
    lo = hi = None
    if args.state_box:
        lo, hi = parse_box(args.state_box, problem.n)
    fs = feasible_set(problem, lo=lo, hi=hi, directions=args.directions)
    data = {"status": "ok", "reason": None, **fs.to_json()}
    text = fs.summary()
    if args.out:
        if fs.inner_H is None:
            raise InputError("the inner polytope is degenerate here (fewer feasible points than a full-"
                             "dimensional hull needs); no region file written")
        H, h = fs.inner_H, fs.inner_h

        def writer(tmp):
            with open(tmp, "w") as fh:
                fh.write("# Inner polytope of the MPC's feasible states (lurie-cert feasible-set): the hull of\n"
                         "# feasible states found by support LPs; every state with H x <= h is feasible (to the\n"
                         "# LP tolerance, about 1e-7).\n[polytope]\n")
                fh.write("H = [" + ",\n     ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in H)
                         + "]\n")
                fh.write("h = [" + ", ".join(repr(float(v)) for v in h) + "]\n")
        atomic_write(args.out, writer)
        data["out"] = args.out
        text += f"\n  wrote the inner polytope to {args.out}"
    return Outcome(0, data, text)
