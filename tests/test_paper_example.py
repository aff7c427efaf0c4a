"""The seed paper's example: the report and the facts it rests on.

One quick run of :func:`run_report` is shared by the report tests; the other
tests recompute their fact directly from the core API, so a wrong report
and a wrong core cannot hide each other.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from lurie_cert import paper_example as paper
from lurie_cert.exact import fixed_point, solve_exact
from lurie_cert.mpc import condense
from lurie_cert.network import implicit_network, unroll
from lurie_cert.simulate import simulate_mpc

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper_report")
    summary = paper.run_report(out, quick=True)
    return out, summary


# --------------------------------------------------------------------- report

def test_report_writes_markdown_and_every_figure(report):
    out, summary = report
    md = (out / "paper_example.md").read_text()
    for name in paper.FIGURES.values():
        png = out / "figures" / name
        data = png.read_bytes()
        assert data[:8] == PNG_MAGIC, name
        assert len(data) > 10_000, f"{name} is suspiciously small ({len(data)} bytes)"
        assert f"](figures/{name})" in md, f"the report does not show {name}"
    assert summary["figures"] == [str(out / "figures" / n) for n in paper.FIGURES.values()]
    assert "nan" not in md.lower().replace("nano", "")


def test_summary_is_json_and_has_the_key_measurements(report):
    _, summary = report
    data = dict(summary)
    text = data.pop("text")
    assert "paper example" in text
    json.dumps(data)  # the CLI prints it with --json
    for key in ("depth_to_1e-6", "paper_cold_J1000_error", "script_qp_max_difference",
                "paper_D_unit_eigenvalues", "closed_loop", "certified", "certificates_available"):
        assert key in data, key


def test_report_measures_the_paper_claims(report):
    _, s = report
    # J = 1000 from a cold start is not converged at x0 (DESIGN-NOTES §4: 8.7, then 2.4e-4)
    assert 8.0 < s["paper_cold_J1000_error"] < 9.5
    assert 1e-4 < s["paper_cold_J10000_error"] < 1e-3
    # K = -0.9 I is the fastest of the paper's three gains on the paper's own network
    layers = s["residual_layers_to_1e-9_paper"]
    assert layers["-0.9"] < layers["0"] < layers["0.2"]
    assert s["fastest_gain_of_three_paper"] == -0.9
    # merging + Jacobi scaling is hundreds of times shorter than the paper's form
    d = s["depth_to_1e-6"]
    assert d["paper_0.1"]["x=[-200,-200]"] > 100 * d["merged_jacobi"]["x=[-200,-200]"]
    assert d["merged_jacobi"]["worst_sample"] < 200 < 10_000 < d["paper_0.1"]["worst_sample"]
    # with the DARE terminal cost the counts are the ones DESIGN-NOTES §4 quotes
    dare = s["depth_to_1e-6_dare"]
    assert dare["paper_0.1"]["x=[-200,-200]"] == 15278
    assert dare["merged_jacobi"]["x=[-200,-200]"] == 43
    assert dare["merged_jacobi"]["x=[50,-20]"] == 45
    # closed loop: the exact implicit network is the MPC, the unrolled one is not
    cl = s["closed_loop"]
    assert cl["exact_network_u_error"] < 1e-8
    assert cl["max_u_difference"] > 1.0
    assert cl["max_abs_u_network"] > paper.U_MAX  # the unclipped output breaks the bound
    assert cl["zero_residual_from_step"] is not None and cl["zero_residual_from_step"] <= 8


def test_certificates_when_available(report):
    _, s = report
    assert s["certificates_available"]  # lurie_cert.certify ships with the package
    rates = s["rates"]
    assert all(r is None for r in rates["paper"].values())
    jac = rates["merged_jacobi_K0"]
    assert jac["rate"] == pytest.approx(0.7968, abs=5e-4)
    assert jac["lower_bound"] <= jac["rate"] + 1e-9
    assert s["certified"] is True
    assert rates["merged_jacobi_synthesised"]["rate"] <= 0.6622 + 5e-4


# --------------------------------------------------------------------- facts

def test_paper_problem_matches_the_shipped_toml():
    toml = REPO / "examples" / "paper.toml"
    from lurie_cert.io import load_problem

    a, b = paper.paper_problem(), load_problem(toml)
    for name in ("A", "B", "Q", "R", "P", "u_min", "u_max"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12, err_msg=name)
    assert a.N == b.N == 10


def test_paper_form_D_has_ten_unit_eigenvalues_and_merged_has_none():
    problem = paper.paper_problem()
    net = paper.paper_network(problem)
    assert net.n_units == 20
    assert paper.unit_eigenvalue_count(net.D) == 10
    ev = np.linalg.eigvalsh(net.D)
    assert np.sum(np.abs(ev - 1) < 1e-6) == 10  # not a tolerance artefact
    merged = implicit_network(problem, formulation="merged", scaling="jacobi")
    assert paper.unit_eigenvalue_count(merged.D) == 0
    assert np.linalg.norm(merged.D, 2) == pytest.approx(0.7968, abs=5e-4)


def test_exact_network_equals_the_qp_along_the_closed_loop():
    problem = paper.paper_problem()
    net = paper.paper_network(problem)
    cl = simulate_mpc(problem, paper.X0, paper.STEPS)
    X = cl.x[:-1]
    V, u_qp, _ = fixed_point(net, X)
    lo, hi = net.thresholds(X)
    u_net = net.output(X, net.activation(V, lo, hi))
    assert np.abs(u_net - u_qp).max() < 1e-8
    assert np.abs(net.residual(X, V)).max() < 1e-8
    # and the loop really saturates, so the ReLUs are doing something
    assert np.sum(np.abs(cl.u[:, 0]) >= paper.U_MAX - 1e-9) >= 3


def test_script_qp_differs_from_the_true_qp_by_a_measured_amount():
    true_qp = condense(paper.paper_problem())
    rebuilt = paper.script_qp(linear_term="full", state_weight="paper")
    np.testing.assert_allclose(rebuilt.H, true_qp.H, atol=1e-12)
    np.testing.assert_allclose(rebuilt.F, true_qp.F, atol=1e-12)
    sqp = paper.script_qp()
    assert np.all(np.asarray(sqp.F)[1:] == 0) and np.abs(np.asarray(sqp.F)[0]).max() > 0
    g = np.linspace(-200, 200, 7)
    X = np.array([[a, b] for a in g for b in g])
    u_true = np.asarray(solve_exact(true_qp, X).u)[:, 0]
    u_script = np.asarray(solve_exact(sqp, X).u)[:, 0]
    diff = np.abs(u_script - u_true)
    assert diff.max() > 5.0  # a different control law, not rounding
    assert np.mean(diff > 1e-6) > 0.1
    # Q~ with 3/22 is not even positive semidefinite
    assert np.linalg.eigvalsh(paper.Q_SCRIPT)[0] < 0


def test_layers_to_tolerance_agrees_with_unroll():
    problem = paper.paper_problem()
    net = implicit_network(problem, formulation="merged", scaling="jacobi")
    X = np.array([paper.X0, paper.X_OTHER])
    u_star = np.asarray(solve_exact(problem, X).u)
    layers, reached = paper.layers_to_tolerance(net, X, u_star)
    assert reached.all()
    for i in range(2):
        at = np.abs(unroll(net, X[i:i + 1], depth=int(layers[i])).u - u_star[i]).max()
        before = np.abs(unroll(net, X[i:i + 1], depth=int(layers[i]) - 1).u - u_star[i]).max()
        assert at < paper.TOL <= before


def test_layers_to_tolerance_reports_not_reached():
    problem = paper.paper_problem()
    net = paper.paper_network(problem)
    X = paper.X0[None, :]
    u_star = np.asarray(solve_exact(problem, X).u)
    layers, reached = paper.layers_to_tolerance(net, X, u_star, max_depth=paper.DEPTH)
    assert not reached[0] and layers[0] == paper.DEPTH + 1


def test_bad_options_are_refused():
    from lurie_cert.errors import InputError

    with pytest.raises(InputError, match="terminal"):
        paper.paper_problem(terminal="lqr")
    with pytest.raises(InputError, match="linear_term"):
        paper.script_qp(linear_term="half")


def test_vectorised_gain_sweep_matches_the_general_trace():
    problem = paper.paper_problem()
    net = paper.paper_network(problem)
    u_star = np.asarray(solve_exact(problem, paper.X0[None, :]).u)
    batch = paper._scalar_gain_traces(net, paper.X0, u_star, paper.GAINS, depth=300, V0=np.ones(20))
    for k in paper.GAINS:
        res, err = paper.layer_traces(net, paper.X0[None, :], u_star, depth=300, gain=k, V0=np.ones((1, 20)))
        np.testing.assert_allclose(batch[k][0], res[:, 0], rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(batch[k][1], err[:, 0], rtol=1e-9, atol=1e-11)
