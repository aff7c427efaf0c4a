"""``lurie-cert verify FILE``: re-check a network file or a certificate document in numpy alone."""

from . import Outcome
from ._common import add_json, require_network_file

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser(
        "verify", help="re-check a network file or a certificate JSON in numpy alone (no SDP solver)",
        description="Re-check a network file (.npz from 'build') or a certificate document (the JSON of "
                    "'certify --json', 'synthesize --json' or 'build --json', schema "
                    "lurie-cert-certificate/1) and print what was checked: the problem and the weights "
                    "re-derived from it, the LMI margin, the Lyapunov matrix's definiteness, the multiplier's "
                    "signs, the depth and error-bound arithmetic, the signature; and what no mathematics "
                    "checks. Exit 0: verified; 1: a claim fails (the field is named); 2: unreadable.")
    p.add_argument("file", metavar="FILE", help="NET.npz or CERTIFICATE.json")
    p.add_argument("--public-key", metavar="KEY.pem",
                   help="(network file) require a valid Ed25519 signature by this key")
    p.add_argument("--problem", metavar="PROBLEM",
                   help="the problem the document should be about (.toml, .npz, .mat): its condensed QP must "
                        "match the document's fingerprint (without it, the claims are verified for the problem "
                        "stored in the document)")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    from ..io import load_problem
    from ..verify import verify_file

    if not str(args.file).lower().endswith(".json"):
        require_network_file(args.file)
    problem = load_problem(args.problem) if args.problem else None
    res = verify_file(args.file, public_key=args.public_key, problem=problem)
    return Outcome(0 if res.verified else 1, res.to_json(), res.summary())
