"""``lurie-cert condense PROBLEM``: the condensed QP."""

from ..io import load_problem
from ..mpc import as_qp
from . import Outcome
from ._common import add_json, fmt_matrix


def register(sub):
    p = sub.add_parser("condense", help="condense an MPC problem into its QP (H, F, G, S_u, w)",
                       description="Print the condensed QP  min u'Hu + 2(Fx)'u  s.t.  G u <= S_u x + w.")
    p.add_argument("problem", metavar="PROBLEM", help="problem file (.toml, .npz, .mat)")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    qp = as_qp(load_problem(args.problem))
    data = {"status": "ok", "reason": None, **qp.to_dict()}
    data["m"] = qp.m
    data["labels"] = list(qp.labels)
    text = [f"condensed QP: {qp.nu} decision variables, {qp.G.shape[0]} constraint rows, state dimension {qp.n}",
            "convention: min u'Hu + 2(Fx)'u  s.t.  G u <= S_u x + w"]
    for name in ("H", "F", "G", "S_u"):
        text.append(f"{name} =\n{fmt_matrix(getattr(qp, name))}")
    text.append(f"w =\n{fmt_matrix(qp.w)}")
    return Outcome(0, data, "\n".join(text))
