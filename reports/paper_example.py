"""Regenerate reports/paper_example.md and reports/figures/paper_*.png.

    python reports/paper_example.py [--quick]

The same function (:func:`lurie_cert.paper_example.run_report`) runs behind
``lurie-cert example paper --out DIR``.
"""

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

from lurie_cert.paper_example import run_report  # noqa: E402 (after the backend is chosen)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    quick = "--quick" in argv
    summary = run_report(Path(__file__).resolve().parent, quick=quick)
    print(summary.pop("text"))
    print(json.dumps({k: summary[k] for k in ("certified", "depth_to_1e-6", "paper_cold_J1000_error",
                                              "script_qp_max_difference", "runtime_s")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
