"""Infeasible states from the command line: every state written, the infeasible ones NaN, exit 1.

Also ``build --feasible-part`` and ``feasible-set`` on a small state-constrained
problem (a double integrator whose position is bounded on the horizon: a
fast state heading for the bound cannot be stopped in time, so part of any
large enough box is infeasible).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from lurie_cert.build import build_network
from lurie_cert.cli import main
from lurie_cert.errors import InfeasibleStateError
from lurie_cert.exact import feasible_states, solve_exact
from lurie_cert.feasible import feasible_set, largest_box
from lurie_cert.mpc import MPCProblem
from lurie_cert.netfile import save_network

DT = 0.2
BOX = 1.5  # |position|, |velocity| <= BOX: partly infeasible


def _problem():
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[0.5 * DT ** 2], [DT]])
    return MPCProblem.from_arrays(A, B, np.eye(2), np.array([[0.1]]), N=6, u_min=[-1.0], u_max=[1.0],
                                  x_min=[-1.0, -np.inf], x_max=[1.0, np.inf])


@pytest.fixture(scope="module")
def built_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("feas")
    p = _problem()
    res = build_network(p, tol=1e-6, box_lo=np.full(2, -BOX), box_hi=np.full(2, BOX), check_samples=300,
                        cache_samples=600, feasible_part=True)
    path = d / "net.npz"
    save_network(path, res.built)
    return path, res


def _cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_build_without_feasible_part_names_the_state_and_the_way_out():
    with pytest.raises(InfeasibleStateError, match=r"state \d+ \(0-based\) x = \[.*--feasible-part"):
        build_network(_problem(), tol=1e-6, box_lo=np.full(2, -BOX), box_hi=np.full(2, BOX), check_samples=50)


def test_feasible_part_reports_a_fraction_strictly_inside(built_file):
    _, res = built_file
    frac = res.extra["feasible_fraction"]
    assert 0 < frac < 1
    # measured on the random states: compare with an LP decision on the same distribution
    X = np.random.default_rng(5).uniform(-BOX, BOX, (400, 2))
    assert abs(feasible_states(_problem(), X).mean() - frac) < 0.12
    assert res.to_json()["feasible_fraction"] == frac
    assert "FEASIBLE PART" in res.summary() or "feasible part" in res.summary()


def test_fallback_exact_writes_every_state(built_file, tmp_path, capsys):
    path, _ = built_file
    p = _problem()
    X = np.random.default_rng(11).uniform(-BOX, BOX, (120, 2))
    feas = feasible_states(p, X)
    assert 0 < feas.sum() < X.shape[0]
    np.save(tmp_path / "x.npy", X)
    code, out, err = _cli(capsys, "evaluate", path, "--states", tmp_path / "x.npy", "--fallback", "exact",
                          "--json", "--output", tmp_path / "u.npy", "--report", tmp_path / "r.json")
    assert code == 1, err
    data = json.loads(out)
    assert data["infeasible"] == int((~feas).sum())
    assert data["status"] == "infeasible" and "0-based" in data["reason"]
    U = np.load(tmp_path / "u.npy")
    assert U.shape == (120, 1)
    assert np.all(np.isnan(U[~feas]))
    exact = solve_exact(p, X[feas])
    np.testing.assert_allclose(U[feas], np.asarray(exact.u)[:, :1], atol=1e-8, rtol=0)
    rep = json.loads((tmp_path / "r.json").read_text())
    status = np.array(rep["status"])
    assert set(status[~feas]) == {"infeasible"}
    assert set(status[feas]) <= {"certified", "polished", "fallback_exact"}
    assert all(b == "inf" for b, f in zip(rep["bound"], feas) if not f)
    first = int(np.flatnonzero(~feas)[0])
    assert f"state {first} (0-based)" in data["reason"]


def test_without_fallback_infeasible_states_are_named_not_uncertified(built_file, tmp_path, capsys):
    path, _ = built_file
    X = np.array([[0.0, 0.0], [0.99, 1.5], [-0.99, -1.5], [0.1, 0.2]])
    feas = feasible_states(_problem(), X)
    assert list(feas) == [True, False, False, True]
    np.save(tmp_path / "x.npy", X)
    code, out, err = _cli(capsys, "evaluate", path, "--states", tmp_path / "x.npy", "--json")
    data = json.loads(out)
    assert code == 1 and data["infeasible"] == 2
    assert data["u"][1] == [None] and data["u"][2] == [None]
    assert data["u"][0][0] is not None


def test_feasible_set_sets_are_on_their_sides():
    p = _problem()
    lo, hi = np.full(2, -3.0), np.full(2, 3.0)
    fs = feasible_set(p, lo=lo, hi=hi, directions=16)
    X = np.random.default_rng(2).uniform(-3, 3, (600, 2))
    feas = feasible_states(p, X)
    outer = np.all(X @ fs.outer_H.T <= fs.outer_h + 1e-9, axis=1)
    assert np.all(outer[feas])                      # every feasible state is in the outer polytope
    inner = np.all(X @ fs.inner_H.T <= fs.inner_h - 1e-7, axis=1)
    assert inner.any() and np.all(feas[inner])      # every state in the inner one is feasible
    assert np.all(feasible_states(p, fs.inner_points, tol=1e-7))
    blo, bhi, t = largest_box(p, np.zeros(2), np.ones(2))
    corners = np.array([[a, b] for a in (blo[0], bhi[0]) for b in (blo[1], bhi[1])])
    assert np.all(feasible_states(p, corners, tol=1e-7))
    grown = np.array([[a, b] for a in (blo[0], bhi[0]) for b in (blo[1], bhi[1])]) * 1.01
    assert not np.all(feasible_states(p, grown))   # the largest: a little more is not feasible


def test_feasible_set_cli(tmp_path, capsys):
    from conftest import problem_tables, write_toml

    write_toml(tmp_path / "p.toml", problem_tables(_problem()))
    code, out, err = _cli(capsys, "feasible-set", tmp_path / "p.toml", "--state-box=-3:3,-3:3", "--json",
                          "--out", tmp_path / "region.toml")
    assert code == 0, err
    data = json.loads(out)
    assert data["status"] == "ok" and data["box"]["state_box"].count(":") == 2
    assert "[polytope]" in (tmp_path / "region.toml").read_text()


def test_self_check_refines_a_reference_less_accurate_than_the_answer():
    """The build's self-check compares against a reference refined on its active set: a reference
    off by 1e-10 must not make a certified answer look unsound, and a wrong answer still fails."""
    from lurie_cert.build import _Reference
    from lurie_cert.mpc import as_qp

    p = _problem()
    X = np.array([[0.5, 0.3], [-0.2, 0.9], [0.0, -0.4]])
    sol = solve_exact(p, X)
    U = np.asarray(sol.u)
    noisy = U + 1e-10 * np.random.default_rng(0).standard_normal(U.shape)
    ref = _Reference(as_qp(p), X, noisy)
    err = ref.error(U[:, :1], np.full(3, 1e-13))
    assert np.all(err <= 1e-13) and ref.refined.all()
    wrong = U[:, :1] + 1e-6
    ref2 = _Reference(as_qp(p), X, noisy)
    assert np.all(ref2.error(wrong, np.full(3, 1e-9)) > 1e-9)
    assert "state 0 x = [" in ref2.describe(wrong, np.full(3, 1e-9))
