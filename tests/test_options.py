"""Every string-valued option of the library is validated by name: a typo raises.

Each case calls a public entry point with one misspelt option and checks the
error: an :class:`~lurie_cert.errors.InputError` (a ``ValueError``) that
names the option, quotes the typo and lists the allowed values
(``lurie_cert._util.check_choice``, the one helper).  The calls are cheap:
the typo is caught before any solve.
"""

from pathlib import Path

import numpy as np
import pytest

from _net_helpers import circle_network
from lurie_cert._util import check_choice
from lurie_cert.errors import InputError
from lurie_cert.io import load_problem

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def problem():
    return load_problem(ROOT / "examples" / "paper.toml")


@pytest.fixture(scope="module")
def built(problem):
    return circle_network(problem)


def _cases():
    from lurie_cert import bounds, build, certify_network, fasteval, network, polish
    from lurie_cert.certify import _CERTIFY_SOLVERS
    from lurie_cert.mpc import DISCRETISATIONS, MPCProblem

    def continuous(method):
        import control

        sys_ = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]])
        return MPCProblem.from_statespace(sys_, np.eye(2), np.eye(1), N=3, dt=0.1, method=method)

    def depth(b, which):
        net = b.net
        return bounds.apriori_depth(net, b.gain, b.P, b.rate, bounds.box_vertices(b.region_lo, b.region_hi),
                                    1e-6, which=which)

    def aposteriori(b, which):
        V = np.zeros((1, b.net.n_units))
        return bounds.aposteriori_bound(b.net, b.P, b.rate, V, V, which=which)

    def pol(b, method, singular):
        p = polish.Polisher(b.net)
        X = np.zeros((1, b.n))
        V = np.zeros((1, b.net.n_units))
        return p.polish(X, V, singular=singular) if method == "polish" else p.solve(X, V, singular=singular)

    # (label, call(problem, built, typo), option name, allowed values)
    return [
        ("bounds.apriori_depth which", lambda pr, b, t: depth(b, t), "which", bounds.WHICH),
        ("bounds.aposteriori_bound which", lambda pr, b, t: aposteriori(b, t), "which", bounds.WHICH),
        ("MPCProblem.from_statespace method", lambda pr, b, t: continuous(t), "method", DISCRETISATIONS),
        ("implicit_network formulation", lambda pr, b, t: network.implicit_network(pr, formulation=t),
         "formulation", network.FORMULATIONS),
        ("implicit_network scaling", lambda pr, b, t: network.implicit_network(pr, scaling=t),
         "scaling", network.SCALINGS),
        ("implicit_network centring", lambda pr, b, t: network.implicit_network(pr, scaling="none", centring=t),
         "centring", network.CENTRINGS),
        ("scaling_vector method", lambda pr, b, t: network.scaling_vector(np.eye(2), t), "method",
         ("jacobi", "auto")),
        ("scaling_vector centring", lambda pr, b, t: network.scaling_vector(np.eye(2), "jacobi", centring=t),
         "centring", network.CENTRINGS),
        ("build_network formulation", lambda pr, b, t: build.build_network(
            pr, tol=1e-6, box_lo=[-1, -1], box_hi=[1, 1], formulation=t), "formulation", network.FORMULATIONS),
        ("build_network scaling", lambda pr, b, t: build.build_network(
            pr, tol=1e-6, box_lo=[-1, -1], box_hi=[1, 1], scaling=t), "scaling", network.SCALINGS),
        ("build_network structure", lambda pr, b, t: build.build_network(
            pr, tol=1e-6, box_lo=[-1, -1], box_hi=[1, 1], structure=t), "structure", build.STRUCTURES),
        ("synthesize_network formulation", lambda pr, b, t: build.synthesize_network(pr, formulation=t),
         "formulation", network.FORMULATIONS),
        ("synthesize_network scaling", lambda pr, b, t: build.synthesize_network(pr, scaling=t),
         "scaling", network.SCALINGS),
        ("synthesize_network structure", lambda pr, b, t: build.synthesize_network(pr, structure=t),
         "structure", build.STRUCTURES),
        ("synthesize_network multiplier", lambda pr, b, t: build.synthesize_network(pr, multiplier=t),
         "multiplier", ("circle", "zames-falb")),
        ("certify_network multiplier", lambda pr, b, t: certify_network.certify_network(pr, multiplier=t),
         "multiplier", ("circle", "zames-falb")),
        ("certify_network solver", lambda pr, b, t: certify_network.certify_network(pr, solver=t),
         "solver", _CERTIFY_SOLVERS),
        ("certify_network formulation", lambda pr, b, t: certify_network.certify_network(pr, formulation=t),
         "formulation", network.FORMULATIONS),
        ("certify_network scaling", lambda pr, b, t: certify_network.certify_network(pr, scaling=t),
         "scaling", network.SCALINGS),
        ("regional_certificate solver", lambda pr, b, t: certify_network.regional_certificate(
            pr, b.net, b.gain, None, solver=t), "solver", _CERTIFY_SOLVERS),
        ("evaluate_batch backend", lambda pr, b, t: fasteval.evaluate_batch(b, np.zeros((1, 2)), backend=t),
         "backend", fasteval.BACKENDS),
        ("BuiltNetwork.evaluate backend", lambda pr, b, t: b.evaluate(np.zeros((1, 2)), backend=t),
         "backend", fasteval.BACKENDS),
        ("float32_error_effect backend", lambda pr, b, t: fasteval.float32_error_effect(
            b, np.zeros((1, 2)), np.zeros((1, 1)), backend=t), "backend", fasteval.BACKENDS),
        ("Polisher.polish singular", lambda pr, b, t: pol(b, "polish", t), "singular", polish.SINGULAR),
        ("Polisher.solve singular", lambda pr, b, t: pol(b, "solve", t), "singular", polish.SINGULAR),
    ]


CASES = _cases()


@pytest.mark.parametrize("label,call,name,allowed", CASES, ids=[c[0] for c in CASES])
def test_a_typo_in_an_option_raises_naming_the_allowed_values(problem, built, label, call, name, allowed):
    typo = "frist"
    with pytest.raises(ValueError) as info:
        call(problem, built, typo)
    assert isinstance(info.value, InputError)
    msg = str(info.value)
    assert msg.startswith(f"{name}: expected one of "), msg  # check_choice's one style
    assert msg.endswith(f"found {typo!r}"), msg
    for value in allowed:
        assert repr(value) in msg, (value, msg)


def test_the_allowed_values_still_pass(problem, built):
    # The validation does not refuse what it lists (one cheap call per tuple).
    from lurie_cert import bounds, network

    for which in bounds.WHICH:
        V = np.zeros((1, built.net.n_units))
        assert np.all(bounds.aposteriori_bound(built.net, built.P, built.rate, V, V, which=which) == 0)
    for formulation in network.FORMULATIONS:
        assert network.implicit_network(problem, formulation=formulation).formulation == formulation
    for centring in network.CENTRINGS:
        assert network.scaling_vector(np.eye(2), "jacobi", centring=centring).tolist() == [1.0, 1.0]


def test_check_choice():
    assert check_choice("first", ("first", "sequence"), "which") == "first"
    with pytest.raises(InputError, match=r"^which: expected one of 'first', 'sequence', found 'frist'$"):
        check_choice("frist", ("first", "sequence"), "which")
    with pytest.raises(InputError, match="found 1"):
        check_choice(1, ("first", "sequence"), "which")  # not a string
    with pytest.raises(InputError, match=r"found \['first'\]"):
        check_choice(["first"], ("first", "sequence"), "which")  # unhashable: still an InputError
