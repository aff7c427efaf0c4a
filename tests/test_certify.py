"""Tests of lurie_cert.certify: closed forms, published limits, soundness."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import lurie_cert.certify as certify_mod
from _lurie_helpers import random_lurie_data, seed_D
from lurie_cert.certify import (
    Certificate,
    certify_rate,
    random_slope_nonlinearity,
    simulated_worst_rate,
    vertex_lower_bound,
)
from lurie_cert.errors import InputError
from lurie_cert.lurie import LurieSystem

TOL = 1e-4


# ---------------------------------------------------------------- closed forms

@pytest.mark.parametrize("a,b", [(0.5, 0.3), (0.5, -0.9), (-0.2, 0.9), (0.8, -1.5), (0.0, 0.6)])
def test_scalar_lurie_rate_is_exact(a, b):
    # x+ = a x + b phi(x), slope [0, 1]: x+ = (a + b s_k) x_k with s_k in [0, 1],
    # so the worst-case rate is max(|a|, |a + b|), reached by a linear phi.
    exact = max(abs(a), abs(a + b))
    s = LurieSystem([[a]], [[b]], [[1.0]])
    assert vertex_lower_bound(s) == pytest.approx(exact, abs=1e-12)
    for mult in ("circle", "zames-falb"):
        c = certify_rate(s, multiplier=mult)
        assert c.certified
        assert exact - 1e-9 <= c.rate <= exact + 2 * TOL


@pytest.mark.parametrize("kappa", [2.0, 10.0, 50.0])
def test_gradient_method_rate(kappa):
    # Step 2/(L+m): rate (kappa-1)/(kappa+1) exactly (Lessard et al. 2016, section 4.4).
    c = certify_rate(LurieSystem.gradient_descent(1.0, kappa))
    exact = (kappa - 1) / (kappa + 1)
    assert c.certified and exact - 1e-9 <= c.rate <= exact + 2 * TOL
    # Step 1/L: rate 1 - 1/kappa.
    c = certify_rate(LurieSystem.gradient_descent(1.0, kappa, alpha=1.0 / kappa))
    assert c.certified and c.rate == pytest.approx(1 - 1 / kappa, abs=2 * TOL)


# ---------------------------------------------------- Lessard et al. 2016 limits

def test_nesterov_sector_limit_near_11_7():
    assert certify_rate(LurieSystem.nesterov(1.0, 11.4)).certified
    assert not certify_rate(LurieSystem.nesterov(1.0, 12.0)).certified
    # Zames-Falb goes further.
    zf = certify_rate(LurieSystem.nesterov(1.0, 12.0), multiplier="zames-falb")
    assert zf.certified and zf.multiplier["effective_order"] >= 1
    assert certify_rate(LurieSystem.nesterov(1.0, 30.0), multiplier="zames-falb").certified


def test_heavy_ball_limits():
    assert certify_rate(LurieSystem.heavy_ball(1.0, 5.6)).certified
    assert not certify_rate(LurieSystem.heavy_ball(1.0, 6.1)).certified
    assert certify_rate(LurieSystem.heavy_ball(1.0, 17.5), multiplier="zames-falb").certified
    assert not certify_rate(LurieSystem.heavy_ball(1.0, 18.5), multiplier="zames-falb").certified


def test_heavy_ball_limit_cycle_never_certified():
    # m = 1, L = 25: the heavy ball has a limit cycle (Lessard et al. 2016, section 4.6).
    s = LurieSystem.heavy_ball(1.0, 25.0)
    assert not certify_rate(s).certified
    for order in (1, 2, 3):
        c = certify_rate(s, multiplier="zames-falb", fir_order=order)
        assert not c.certified and c.rate is None and c.reason
    for solver in ("clarabel", "scs"):
        assert not certify_rate(s, multiplier="zames-falb", solver=solver).certified


# --------------------------------------------------------------- monotonicity

@pytest.mark.parametrize("kappa", [5.0, 9.0])
def test_zames_falb_never_worse_and_orders_nested(kappa):
    for sys_ in (LurieSystem.nesterov(1.0, kappa), LurieSystem.heavy_ball(1.0, kappa)):
        circle = certify_rate(sys_)
        zf1 = certify_rate(sys_, multiplier="zames-falb", fir_order=1)
        zf2 = certify_rate(sys_, multiplier="zames-falb", fir_order=2)
        assert zf1.certified and zf2.certified
        if circle.certified:
            assert zf1.rate <= circle.rate
        assert zf2.rate <= zf1.rate
        assert zf2.lower_bound <= zf2.rate


def test_zames_falb_improves_on_momentum_methods():
    s = LurieSystem.nesterov(1.0, 10.0)
    assert certify_rate(s, multiplier="zames-falb").rate < certify_rate(s).rate - 0.1


# ------------------------------------------------------------------ soundness

def _random_certified(seed, *, with_D=False):
    rng = np.random.default_rng(seed)
    A, B, C = random_lurie_data(rng, n=3, p=2, target=rng.uniform(0.3, 0.8))
    m = float(rng.choice([0.0, -0.3, 0.2]))
    D = 0.2 * rng.normal(size=(2, 2)) if with_D else None
    return LurieSystem(A, B, C, D, slope=(m, m + 1.0)), rng


def _p_norm(P, x):
    return math.sqrt(max(float(x @ P @ x), 0.0))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), with_D=st.booleans())
def test_circle_certificate_bounds_every_trajectory(seed, with_D):
    s, rng = _random_certified(seed, with_D=with_D)
    c = certify_rate(s)
    if not c.certified:
        assert c.lower_bound >= 0.98 or c.reason
        return
    assert c.incremental and c.bound_constant == 1.0
    assert c.lower_bound <= c.rate
    P, rho = np.asarray(c.lyapunov), c.rate
    for _ in range(4):
        phi = random_slope_nonlinearity(s.n_channels, s.slope, rng=rng, scale=rng.uniform(0.1, 3))
        x0, x0b = rng.normal(size=3) * 3, rng.normal(size=3) * 3
        xa, xb = s.simulate(x0, phi, 40), s.simulate(x0b, phi, 40)
        d0 = _p_norm(P, xa[0] - xb[0])
        for k in range(41):
            # Incremental: two trajectories of the same system contract in the P-norm.
            assert _p_norm(P, xa[k] - xb[k]) <= rho ** k * d0 * (1 + 1e-7) + 1e-12


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000))
def test_zames_falb_certificate_bounds_trajectories_to_the_fixed_point(seed):
    s, rng = _random_certified(seed)
    c = certify_rate(s, multiplier="zames-falb")
    if not c.certified:
        return
    n = s.n_states
    Pxx = np.asarray(c.lyapunov)[:n, :n]
    const = c.bound_constant
    assert const >= 1.0 - 1e-12
    for _ in range(4):
        # phi(0) = 0, so x* = 0; the filter starts at zero.
        phi = random_slope_nonlinearity(s.n_channels, s.slope, rng=rng, scale=rng.uniform(0.1, 3))
        x = s.simulate(rng.normal(size=n) * 3, phi, 40)
        base = _p_norm(Pxx, x[0])
        for k in range(41):
            assert _p_norm(Pxx, x[k]) <= const * c.rate ** k * base * (1 + 1e-7) + 1e-12


def test_zames_falb_bound_constant_is_tight_enough_on_momentum():
    # A ZF certificate for Nesterov beyond the sector limit, checked by simulation
    # with the worst linear and random nonlinear gradients.
    s = LurieSystem.nesterov(1.0, 20.0)
    c = certify_rate(s, multiplier="zames-falb")
    assert c.certified and not c.incremental
    rng = np.random.default_rng(3)
    Pxx = np.asarray(c.lyapunov)[:2, :2]
    for _ in range(20):
        phi = random_slope_nonlinearity(1, s.slope, rng=rng, scale=rng.uniform(0.1, 3))
        x = s.simulate(rng.normal(size=2), phi, 60)
        for k in range(61):
            assert _p_norm(Pxx, x[k]) <= c.bound_constant * c.rate ** k * _p_norm(Pxx, x[0]) * (1 + 1e-7) + 1e-12


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lower_bound_and_simulation_below_certified_rate(seed):
    s, _ = _random_certified(seed)
    c = certify_rate(s, multiplier="zames-falb")
    lb = vertex_lower_bound(s)
    assert lb == c.lower_bound
    if c.certified:
        assert lb <= c.rate
        assert simulated_worst_rate(s, n_trials=10, n_steps=80, seed=seed) <= c.rate + 1e-9


def test_vertex_lower_bound_large_includes_all_ones_vertex():
    # K = 0, symmetric D: the all-ones vertex gives rho(D) (DESIGN-NOTES section 5).
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 20))
    D = 0.5 * (X + X.T) / np.linalg.norm(X, 2)
    s = LurieSystem.from_network_error(0, D)
    lb = vertex_lower_bound(s)
    assert lb >= np.max(np.abs(np.linalg.eigvalsh(D))) - 1e-12 or lb >= np.max(np.abs(np.linalg.eigvals(D)))


# ----------------------------------------------------------- seed example

def test_seed_example_numbers():
    D = seed_D()
    s = LurieSystem.from_network_error(0, D)
    c = certify_rate(s)
    assert c.certified
    assert c.rate == pytest.approx(0.7968, abs=1e-3)
    assert c.lower_bound == pytest.approx(0.7968, abs=1e-3)
    assert c.lower_bound <= c.rate <= c.lower_bound + 2 * TOL


# ------------------------------------------------------- never trust the solver

def _solved_but_inaccurate(monkeypatch):
    """Make every solve run for real and then report ``optimal_inaccurate``: the point is there
    (and would verify), only the status says the solver does not vouch for it."""
    from lurie_cert import _sdp

    real = _sdp._solve_once

    def inaccurate(problem, solver):
        real(problem, solver)
        return "optimal_inaccurate"

    monkeypatch.setattr(_sdp, "_solve_once", inaccurate)


def test_inaccurate_status_is_never_certified(monkeypatch):
    s = LurieSystem.gradient_descent(1.0, 4.0)
    assert certify_rate(s, closed_form=False).certified  # the same SDP certifies with its real status
    _solved_but_inaccurate(monkeypatch)
    c = certify_rate(s, closed_form=False)
    assert not c.certified and c.rate is None and "optimal_inaccurate" in c.reason
    assert c.solver["n_solves"] >= 1


def test_status_policy_and_fallback(monkeypatch):
    import cvxpy as cp

    from lurie_cert import _sdp

    assert _sdp.accepted("optimal")
    for status in ("optimal_inaccurate", "infeasible", "infeasible_inaccurate", "solver_error: x", None):
        assert not _sdp.accepted(status)
    x = cp.Variable()
    prob = cp.Problem(cp.Minimize(x), [x >= 1])
    run = _sdp.run(prob, "clarabel")
    assert run.ok and run.solver == "clarabel" and x.value == pytest.approx(1.0, abs=1e-6)
    real = _sdp._solve_once

    def clarabel_breaks(problem, solver):
        return "solver_error: simulated" if solver == "clarabel" else real(problem, solver)

    monkeypatch.setattr(_sdp, "_solve_once", clarabel_breaks)
    assert not _sdp.run(prob, "clarabel").ok  # no fallback unless asked for
    run = _sdp.run(prob, "clarabel", fallback="scs")
    assert run.ok and run.solver == "scs" and x.value == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(InputError, match="'clarabel', 'scs'"):
        _sdp.run(prob, "clarabl")


def test_solver_error_is_not_certified(monkeypatch):
    import cvxpy as cp

    def boom(*args, **kwargs):
        raise cp.error.SolverError("simulated failure")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    c = certify_rate(LurieSystem.gradient_descent(1.0, 4.0))
    assert not c.certified and "solver_error" in c.reason


def test_verification_rejects_a_point_below_the_lower_bound():
    s = LurieSystem.gradient_descent(1.0, 4.0)
    c = certify_rate(s)
    from lurie_cert.multipliers import multiplier_maps

    maps = multiplier_maps(s.C, s.D, s.slope, 0)
    ok, margins, _, _ = certify_mod._verify(np.asarray(c.lyapunov), dict(c.multiplier["coefficients"]),
                                           s.A, s.B, maps, c.lower_bound - 0.05, 1e-8)
    assert not ok and margins["lmi"] < 0
    ok, *_ = certify_mod._verify(np.asarray(c.lyapunov), dict(c.multiplier["coefficients"]),
                                 s.A, s.B, maps, c.rate, 1e-8)
    assert ok


def test_lower_bound_at_least_one_refuses_without_solving():
    s = LurieSystem([[0.5]], [[1.0]], [[1.0]])  # phi = identity gives 1.5
    c = certify_rate(s)
    assert not c.certified and c.lower_bound == pytest.approx(1.5) and c.solver["n_solves"] == 0
    assert "1.5" in c.reason


# --------------------------------------------------------------- result object

def test_certificate_object(capsys):
    msgs = []
    c = certify_rate(LurieSystem.nesterov(1.0, 8.0), multiplier="zames-falb", progress=msgs.append)
    assert msgs and all(isinstance(m, str) for m in msgs)
    assert capsys.readouterr().err == ""
    d = c.to_json()
    json.dumps(d)
    assert d["certified"] and d["rate"] == c.rate and isinstance(d["lyapunov"], list)
    assert d["multiplier"]["kind"] == "zames-falb" and d["solver"]["name"] == "clarabel"
    assert d["solver"]["n_solves"] >= 1 and d["margins"]["lmi"] >= d["margins"]["required"]
    with pytest.raises(ValueError):
        c.lyapunov[0, 0] = 1.0
    with pytest.raises(AttributeError):
        c.rate = 0.1
    text = c.summary()
    assert f"{c.rate:.6g}" in text and "lower bound" in text
    assert c.reason is None


def test_fir_order_is_one_code_path_for_both_multipliers():
    from lurie_cert.multipliers import Multiplier

    # the circle criterion has no lags: any valid fir_order gives it, so callers pass theirs through
    assert Multiplier.from_options("circle", 1) == Multiplier.from_options("circle", 5) == Multiplier("circle", 0)
    assert Multiplier.from_options("zames-falb", 3) == Multiplier("zames-falb", 3)
    for m in (Multiplier("circle", 0), Multiplier("zames-falb", 2)):
        assert Multiplier.from_options(**m.options()) == m
    s = LurieSystem.gradient_descent(1.0, 4.0)
    a, b = certify_rate(s, fir_order=1), certify_rate(s, fir_order=4)
    assert a.certified and b.rate == a.rate and b.multiplier["order"] == 0 and b.multiplier["kind"] == "circle"


def test_option_validation():
    s = LurieSystem.gradient_descent(1.0, 4.0)
    with pytest.raises(InputError, match="multiplier: expected one of 'circle', 'zames-falb', found 'zames_falb'"):
        certify_rate(s, multiplier="zames_falb")
    with pytest.raises(ValueError, match="multiplier.*'zf3x'"):
        certify_rate(s, multiplier="zf3x")
    with pytest.raises(InputError, match="fir_order"):
        certify_rate(s, fir_order=0)  # validated for the circle too: one path for both kinds
    with pytest.raises(InputError, match="fir_order"):
        certify_rate(s, multiplier="zames-falb", fir_order=9)
    with pytest.raises(InputError, match="solver: expected one of 'auto', 'clarabel', 'scs', 'riccati'"):
        certify_rate(s, solver="clarabl")
    with pytest.raises(InputError, match="solver"):
        certify_rate(s, solver="mosek")
    with pytest.raises(InputError, match="rho_tol"):
        certify_rate(s, rho_tol=0.0)
    with pytest.raises(InputError, match="system"):
        certify_rate(np.eye(2))
    with pytest.raises(TypeError):
        certify_rate(s, "circle")


def test_json_convention_is_the_package_one():
    # one convention (lurie_cert._util.jsonable): an infinite bound is a value, "inf", and NaN is None
    c = Certificate(False, None, math.inf, {"kind": "circle", "order": 0, "coefficients": {}}, None,
                    {"lmi": float("nan"), "lyapunov": -math.inf}, {"name": "clarabel"}, "no certificate")
    d = c.to_json()
    assert d["lower_bound"] == "inf" and d["margins"] == {"lmi": None, "lyapunov": "-inf"}
    assert json.loads(json.dumps(d, allow_nan=False)) == d
