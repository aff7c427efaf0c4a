"""``lurie-cert example paper``: the seed paper's example end to end."""

from pathlib import Path

from ..errors import InputError
from . import Outcome


def register(sub):
    p = sub.add_parser("example", help="run a worked example end to end and write its report",
                       description="Run the seed paper's numerical example end to end (condense, exact "
                                   "network, unrolled networks, certificates, certified depth) and write "
                                   "the reproduction report with its figures.")
    p.add_argument("name", choices=("paper",), help="which example")
    p.add_argument("--out", default="reports", metavar="DIR", help="output directory (default: reports)")
    p.add_argument("--json", action="store_true", help="machine-readable summary on stdout")
    p.set_defaults(func=run)


#: The report generators live in the repository's ``reports/`` (not in the installed package).
REPORTS_DIR = Path(__file__).resolve().parents[2] / "reports"


def load_report_module():
    """The paper report's generator, ``reports/paper_report.py`` of the checkout this package runs from."""
    import importlib.util
    import sys

    path = REPORTS_DIR / "paper_report.py"
    if not path.exists():
        raise InputError(f"the paper example's report generator is {path}, which an installed package does "
                         "not have: run 'lurie-cert example paper' from a checkout of the repository "
                         "(pip install -e .)")
    name = "lurie_cert_paper_report"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def run(args):
    run_report = load_report_module().run_report
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    summary = run_report(out)
    text = summary.pop("text", "")
    ok = summary.get("certified", True)
    summary.setdefault("status", "ok" if ok else "not_certified")
    summary.setdefault("reason", None if ok else "the merged network of the example is not certified (see the report)")
    return Outcome(0 if ok else 1, summary, text)
