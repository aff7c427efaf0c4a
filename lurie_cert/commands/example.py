"""``lurie-cert example paper``: the seed paper's example end to end (:mod:`lurie_cert.paper_example`)."""

import os
from pathlib import Path

from ..errors import InputError
from . import Outcome

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser("example", help="run a worked example end to end and write its report",
                       description="Run the seed paper's numerical example end to end (condense, exact "
                                   "network, unrolled networks, certificates, certified depth) and write "
                                   "the reproduction report with its figures. With the environment variable "
                                   "LURIE_CERT_QUICK set (the test suite sets it), grids and samples are "
                                   "reduced and the report says so.")
    p.add_argument("name", choices=("paper",), help="which example")
    p.add_argument("--out", default="paper-report", metavar="DIR",
                   help="output directory, created if missing (default: paper-report)")
    p.add_argument("--json", action="store_true", help="machine-readable summary on stdout")
    p.set_defaults(func=run)


def run(args):
    from ..paper_example import run_report

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    # LURIE_CERT_QUICK: the suite runs the README's commands; the report marks quick mode itself.
    summary = run_report(out, quick=bool(os.environ.get("LURIE_CERT_QUICK")))
    text = summary.pop("text", "")
    ok = summary.get("certified", True)
    summary.setdefault("status", "ok" if ok else "not_certified")
    summary.setdefault("reason", None if ok else "the merged network of the example is not certified (see the report)")
    return Outcome(0 if ok else 1, summary, text)
