"""The KYP/Riccati fast path (lurie_cert.kyp) against the SDP, numpy re-verification and simulation.

The fast path is what ``certify_rate`` uses beyond 16 channels; here it is
forced (``solver="riccati"``) on small systems, where Clarabel's interior
point SDP is the reference.
"""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from _lurie_helpers import random_lurie_data, random_mpc_D
from lurie_cert import kyp
from lurie_cert.certify import (
    _vertex_search,
    certify_rate,
    random_slope_nonlinearity,
    simulated_worst_rate,
)
from lurie_cert.errors import InputError
from lurie_cert.lurie import LurieSystem
from lurie_cert.multipliers import augment, multiplier_maps, supply_matrix, verify_point
from lurie_cert.spectral import optimal_gain, optimal_scalar_gain
from lurie_cert.synthesize import synthesize_gain

TOL = 1e-4  # the bisection tolerance of certify_rate


def _random_system(seed, *, feedthrough=False):
    """A random Lurie system without feedthrough, often certifiable (small B)."""
    rng = np.random.default_rng(seed)
    A, B, C = random_lurie_data(rng, n=int(rng.integers(2, 6)), p=int(rng.integers(1, 4)),
                                target=rng.uniform(0.3, 0.9))
    B = B * rng.uniform(0.1, 0.6)
    m = float(rng.choice([0.0, -0.3, 0.2]))
    D = 0.1 * rng.normal(size=(C.shape[0], C.shape[0])) if feedthrough else None
    return LurieSystem(A, B, C, D, slope=(m, m + 1.0)), rng


def _perturbed_optimal_gain(D, seed, norm=0.02):
    """``K* + Delta`` with ``||Delta||_2 = norm``: a gain that does not commute with D."""
    G = np.random.default_rng(seed).normal(size=D.shape)
    return optimal_gain(D)[0] + norm * G / np.linalg.norm(G, 2)


def _reverify(cert):
    """Re-verify a certificate in numpy from its own P and coefficients."""
    s = cert.system
    order = cert.multiplier["effective_order"]
    maps = multiplier_maps(s.C, s.D, s.slope, order)
    A_hat, B_hat = augment(s.A, s.B, maps)
    coeffs = dict(cert.multiplier["coefficients"])
    if order:
        coeffs = {k: (v[:, :order] if k in ("causal", "anticausal") else v) for k, v in coeffs.items()}
    else:
        coeffs = {"T": coeffs["T"]}
    ok, margins, _, _ = verify_point(cert.lyapunov, coeffs, A_hat, B_hat, maps, cert.rate, 1e-8)
    return ok, margins


# ------------------------------------------------------- agreement with the SDP

@pytest.mark.parametrize("seed", range(12))
def test_riccati_circle_rate_agrees_with_the_sdp(seed):
    s, _ = _random_system(seed)
    sdp = certify_rate(s, solver="clarabel")
    fast = certify_rate(s, solver="riccati")
    assert fast.certified == sdp.certified
    if fast.certified:
        assert fast.solver["name"] == "riccati"
        assert abs(fast.rate - sdp.rate) <= 2 * TOL
        assert fast.rate >= fast.lower_bound
        ok, margins = _reverify(fast)
        assert ok and margins["lmi"] >= 1e-8


@pytest.mark.parametrize("units,gain", [(10, "perturbed"), (12, "perturbed"), (10, "diagonal")])
def test_riccati_agrees_with_the_sdp_on_network_error_dynamics(units, gain):
    D = random_mpc_D(units)
    K = _perturbed_optimal_gain(D, 1) if gain == "perturbed" else np.diag(np.linspace(-0.1, 0.2, units))
    s = LurieSystem.from_network_error(K, D)
    sdp = certify_rate(s, solver="clarabel")
    fast = certify_rate(s, solver="riccati")
    assert sdp.certified and fast.certified
    assert abs(fast.rate - sdp.rate) <= 2 * TOL
    assert fast.lower_bound <= fast.rate
    assert _reverify(fast)[0]


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_riccati_zames_falb_is_sound_and_never_worse_than_its_circle(seed):
    s, _ = _random_system(seed)
    circle = certify_rate(s, solver="riccati")
    zf = certify_rate(s, solver="riccati", multiplier="zames-falb")
    sdp = certify_rate(s, solver="clarabel", multiplier="zames-falb")
    assert circle.certified  # these draws are certifiable
    assert zf.certified and zf.rate <= circle.rate
    # the Riccati path may be weaker than the SDP for Zames-Falb, never stronger than
    # a lower bound, and its certificate verifies
    assert zf.rate >= zf.lower_bound and zf.rate >= sdp.rate - 2 * TOL
    assert _reverify(zf)[0]


# ------------------------------------------------------------------ soundness

@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000))
@example(seed=465)
def test_riccati_certificate_bounds_every_simulated_trajectory(seed):
    s, rng = _random_system(seed)
    c = certify_rate(s, solver="riccati")
    if not c.certified:
        assert c.reason and c.rate is None
        return
    assert c.incremental and c.lower_bound <= c.rate
    P, rho = np.asarray(c.lyapunov), c.rate
    # the simulated figure is Euclidean, (|x_60| / |x_30|)^(1/30): the certificate bounds it by
    # rho * cond(P)^(1/60) (|x|_2 and |x|_P differ by sqrt(cond P)); seed 465 has cond(P) = 57,
    # simulated 0.42744 against rho = 0.42518, every one-step P-norm ratio below rho
    ev = np.linalg.eigvalsh(P)
    assert simulated_worst_rate(s, n_trials=8, n_steps=60, seed=seed) <= rho * (ev[-1] / ev[0]) ** (1 / 60) + 1e-9
    for _ in range(3):
        phi = random_slope_nonlinearity(s.n_channels, s.slope, rng=rng, scale=rng.uniform(0.1, 3))
        xa = s.simulate(rng.normal(size=s.n_states) * 3, phi, 30)
        xb = s.simulate(rng.normal(size=s.n_states) * 3, phi, 30)
        d0 = math.sqrt((xa[0] - xb[0]) @ P @ (xa[0] - xb[0]))
        for k in range(31):
            dk = math.sqrt(max((xa[k] - xb[k]) @ P @ (xa[k] - xb[k]), 0.0))
            assert dk <= rho ** k * d0 * (1 + 1e-7) + 1e-12


def test_no_certificate_is_refused():
    # Heavy ball at m = 1, L = 25 has a limit cycle (Lessard et al. 2016, section 4.6).
    s = LurieSystem.heavy_ball(1.0, 25.0)
    for mult in ("circle", "zames-falb"):
        c = certify_rate(s, solver="riccati", multiplier=mult)
        assert not c.certified and c.rate is None and c.reason
    # Beyond the circle's reach (kappa > 6, Lessard et al.) but with a lower bound < 1.
    s = LurieSystem.heavy_ball(1.0, 6.1)
    c = certify_rate(s, solver="riccati")
    assert not c.certified and c.lower_bound < 1.0 and c.reason


def test_riccati_needs_a_system_without_feedthrough():
    s, _ = _random_system(1, feedthrough=True)
    with pytest.raises(InputError, match="feedthrough"):
        certify_rate(s, solver="riccati")
    # "auto" never picks it for such a system
    assert certify_rate(s).solver["name"] in ("clarabel", "scs")


# ----------------------------------------------------------- the pieces

def test_riccati_lyapunov_solves_its_riccati_equation():
    # P = A_s' P (I - G P)^-1 A_s + Q_s + eps I (module kyp), and (LMI) holds strictly.
    D = random_mpc_D(12)
    s = LurieSystem.from_network_error(_perturbed_optimal_gain(D, 2), D)
    maps = multiplier_maps(s.C, s.D, s.slope, 0)
    T = np.linspace(0.8, 1.2, 12)
    rho = 0.9
    W = supply_matrix({"T": T}, maps)
    P = kyp.riccati_lyapunov(s.A, s.B, W, rho, eps_rel=1e-6)
    assert P is not None
    N = 12
    Wt = W / rho ** 2
    Q, S, R = Wt[:N, :N], Wt[:N, N:], -Wt[N:, N:]
    A_s = s.A / rho + (s.B / rho) @ np.linalg.solve(R, S.T)
    Q_s = Q + S @ np.linalg.solve(R, S.T)
    G = (s.B / rho) @ np.linalg.solve(R, (s.B / rho).T)
    eps = 1e-6 * np.linalg.norm(Q_s, 2)
    residual = A_s.T @ P @ np.linalg.solve(np.eye(N) - G @ P, A_s) + Q_s + eps * np.eye(N) - P
    assert np.abs(residual).max() <= 1e-9 * np.abs(P).max()
    ok, margins, _, _ = verify_point(P, {"T": T}, s.A, s.B, maps, rho, 1e-9)
    assert ok
    # below the vertex lower bound no Lyapunov matrix can exist: none is returned, or it fails
    low = 0.98 * _vertex_search(s)[0]
    P_low = kyp.riccati_lyapunov(s.A, s.B, supply_matrix({"T": T}, maps), low)
    assert P_low is None or not verify_point(P_low, {"T": T}, s.A, s.B, maps, low, 1e-9)[0]


@pytest.mark.parametrize("order", [0, 1])
def test_barrier_derivatives_match_finite_differences(order):
    # The Hessian of sum_k log det(w_k F_k(theta) - t I) is assembled from closed
    # forms (circle) and from U G V' products (Zames-Falb); check both.
    s, rng = _random_system(4)
    search = kyp.MultiplierSearch(s, order)
    rho = 0.97
    freqs = [kyp._Frequency(rho * np.exp(1j * w), search.freq.matrix(rho * np.exp(1j * w)), search.freq.r, order)
             for w in np.linspace(0.0, np.pi, 5)]
    ip = kyp._InteriorPoint(search.layout, freqs, rho)
    p = s.n_channels
    theta = search.layout.initial()
    theta[p:] = 0.05 + 0.05 * rng.random(theta.size - p)  # well inside (ZF): a = b = 1 - 0.1..0.2
    t = ip.grid_margin(theta) - 0.05
    mu = 1e-3
    z = np.concatenate([theta, [t]])

    def value(z):
        return ip._value(z[:-1], z[-1], mu, ip._chol(z[:-1], z[-1]))

    grad, hess = ip.derivatives(theta, t, mu, ip._chol(theta, t))
    for _ in range(3):
        v = rng.normal(size=z.size)
        v *= 1e-5 / np.linalg.norm(v)
        d1 = (value(z + v) - value(z - v)) / 2
        d2 = value(z + v) - 2 * value(z) + value(z - v)
        assert d1 == pytest.approx(grad @ v, rel=1e-5, abs=1e-9)
        assert d2 == pytest.approx(v @ hess @ v, rel=1e-3, abs=1e-9)


def test_guided_vertex_search_at_scale_beats_the_trivial_vertices():
    D = random_mpc_D(120)
    s = LurieSystem.from_network_error(_perturbed_optimal_gain(D, 3), D)
    value, vertex = _vertex_search(s)
    radius = lambda v: np.max(np.abs(np.linalg.eigvals(s.gain_system(v))))  # noqa: E731
    assert value == pytest.approx(radius(vertex), rel=1e-12)  # it is the vertex it names
    assert value >= max(radius(np.zeros(120)), radius(np.ones(120))) - 1e-15
    assert set(np.unique(vertex)) <= {0.0, 1.0}


# ---------------------------------------------------------------- synthesis

def test_diagonal_synthesis_at_scale_is_diagonal_certified_and_no_worse_than_scalar():
    D = random_mpc_D(40)
    syn = synthesize_gain(D, structure="diagonal")
    K = np.asarray(syn.gain)
    assert syn.certified and np.allclose(K, np.diag(np.diag(K)))
    k, scalar_rate = optimal_scalar_gain(D)
    assert syn.rate <= scalar_rate + TOL
    assert syn.lower_bound <= syn.rate
    assert _reverify(syn.certificate)[0]
    # the reported certificate is of this gain
    assert np.allclose(syn.certificate.system.A, K)


# ---------------------------------------------------------------------- CLI

def test_cli_certify_with_riccati(tmp_path, capsys):
    from conftest import PAPER_TOML
    from lurie_cert.cli import main

    n = 10  # units of the merged seed network
    G = np.random.default_rng(4).normal(size=(n, n))
    path = tmp_path / "K.npy"
    np.save(path, 0.1 * np.eye(n) + 0.02 * G / np.linalg.norm(G, 2))  # does not commute with D
    code = main(["certify", str(PAPER_TOML), "--scaling", "jacobi", "--gain", str(path), "--solver", "riccati",
                 "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["status"] == "certified" and out["reason"] is None
    assert out["solver"]["name"] == "riccati" and out["lower_bound"] <= out["rate"] < 1
    # A Lurie system with feedthrough cannot use it: bad input, one line, exit 2.
    toml = tmp_path / "ft.toml"
    toml.write_text("[lurie]\nA = [[0.5]]\nB = [[0.3]]\nC = [[1.0]]\nD = [[0.1]]\n")
    code = main(["certify", str(toml), "--solver", "riccati"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "feedthrough" in err
