"""Every result object has ``summary() -> str`` for people and ``to_json() -> dict`` for machines.

Each result is made by a real (small) call on the seed example; its summary
must be a non-empty string and its ``to_json()`` a dict that strict JSON
accepts (no NaN or infinity: ``json.dumps(..., allow_nan=False)``).  A
static check adds that every ``summary``/``to_json`` method of the modules
listed in :data:`MODULES` is annotated ``-> str`` / ``-> dict``.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from _net_helpers import circle_network
from lurie_cert.io import load_problem

ROOT = Path(__file__).resolve().parent.parent
MODULES = ["bounds", "build", "certify_network", "exact", "fasteval", "gainfile", "lurie", "mpc", "netfile",
           "network", "polish", "pwa", "simulate", "verify"]


@pytest.fixture(scope="module")
def problem():
    return load_problem(ROOT / "examples" / "paper.toml")


@pytest.fixture(scope="module")
def built(problem):
    return circle_network(problem)


def _results(problem, built):
    from lurie_cert.bounds import apriori_depth, box_vertices
    from lurie_cert.build import build_network, synthesize_network
    from lurie_cert.certify_network import certify_network
    from lurie_cert.exact import solve_exact
    from lurie_cert.fasteval import evaluate_batch
    from lurie_cert.network import implicit_network, obstruction, unroll
    from lurie_cert.polish import Polisher
    from lurie_cert.pwa import pwa_from_mpc
    from lurie_cert.simulate import simulate_mpc
    from lurie_cert.verify import verify_certificate

    X = np.array([[-200.0, -200.0], [50.0, -20.0], [0.0, 0.0]])
    net = implicit_network(problem)
    cert = certify_network(problem, scaling="jacobi", gain=0.0)
    return {
        "ExactSolution": solve_exact(problem, X),
        "UnrolledResult": unroll(net, X, depth=5, record=True),
        "Obstruction": obstruction(implicit_network(problem, formulation="paper")),
        "DepthBound": apriori_depth(built.net, built.gain, built.P, built.rate,
                                    box_vertices(built.region_lo, built.region_hi), 1e-6, step_bound=1.0),
        "BatchResult": evaluate_batch(built, X),
        "EvaluationReport": built.evaluate(X)[1],
        "PolishResult": Polisher(built.net).polish(X, np.zeros((3, built.net.n_units))),
        "ClosedLoop": simulate_mpc(problem, [-200.0, -200.0], 3),
        "PWALaw": pwa_from_mpc(problem, X),
        "NetworkCertificate": cert,
        "NetworkSynthesis": synthesize_network(problem, scaling="jacobi", structure="scalar"),
        "BuildResult": build_network(problem, tol=1e-6, box_lo=[-50, -50], box_hi=[50, 50], scaling="jacobi",
                                     structure="scalar", check_samples=20, cache_samples=0),
        "Verification": verify_certificate(json.loads(json.dumps(cert.to_json()))),
    }


def test_every_result_has_a_summary_and_strict_json(problem, built):
    results = _results(problem, built)
    for name, r in results.items():
        assert type(r).__name__ == name
        s = r.summary()
        assert isinstance(s, str) and s.strip(), name
        d = r.to_json()
        assert isinstance(d, dict), name
        json.dumps(d, allow_nan=False)  # strict JSON: NaN and infinities are converted


def test_every_result_type_is_in_the_package___all__():
    import lurie_cert

    names = ["ExactSolution", "UnrolledResult", "Obstruction", "DepthBound", "BatchResult", "EvaluationReport",
             "PolishResult", "ClosedLoop", "PWALaw", "NetworkCertificate", "NetworkSynthesis", "BuildResult",
             "Verification"]
    assert [n for n in names if n not in lurie_cert.__all__] == []
    assert all(hasattr(lurie_cert, n) for n in names)


def test_summaries_say_what_they_measure(problem, built):
    from lurie_cert.exact import solve_exact
    from lurie_cert.network import implicit_network, obstruction

    s = solve_exact(problem, np.zeros((4, 2))).summary()
    assert s.startswith("exact MPC at 4 states: 4 feasible")
    obs = obstruction(implicit_network(problem, formulation="paper"))
    assert "no certificate" in obs.summary() and obs.reason in obs.summary()


@pytest.mark.parametrize("module", MODULES)
def test_summary_and_to_json_are_annotated(module):
    tree = ast.parse((ROOT / "lurie_cert" / f"{module}.py").read_text(encoding="utf-8"))
    want = {"summary": "str", "to_json": "dict"}
    for cls in (n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)):
        for fn in (n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name in want):
            got = ast.unparse(fn.returns) if fn.returns is not None else None
            assert got == want[fn.name], f"{module}.{cls.name}.{fn.name} returns {got}, want {want[fn.name]}"
