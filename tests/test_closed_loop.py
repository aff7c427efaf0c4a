"""Closed-loop certificates: the plant under a J-layer network (lurie_cert.closed_loop).

The tests know the answer by simulation: the lifted Lurie system reproduces
the actual network code sample by sample, and no simulated trajectory of the
actual loop (network via ``unroll``, actuator clip, plant) decays slower than
its certified rate, globally on the seed and inside the region on AFTI-16.
"""

import json

import numpy as np
import pytest
import scipy.linalg as sla

from lurie_cert import MPCProblem
from lurie_cert.cli import main
from lurie_cert.closed_loop import (
    certify_closed_loop,
    closed_loop,
    min_layers,
    verify_loop_point,
)
from lurie_cert.io import load_problem
from lurie_cert.simulate import simulate_mpc

from conftest import PAPER_TOML, problem_tables, write_toml

MARGIN = 1e-8


def afti16(N=10):
    """AFTI-16 (Kapasouris, Athans & Stein 1988; Bemporad's MPC examples): ZOH at Ts = 0.05, |u| <= 25."""
    Ac = np.array([[-0.0151, -60.5651, 0, -32.174], [-0.0001, -1.3411, 0.9929, 0],
                   [0.00018, 43.2541, -0.86939, 0], [0, 0, 1, 0]])
    Bc = np.array([[-2.516, -13.136], [-0.1689, -0.2514], [-17.251, -1.5766], [0, 0]])
    E = sla.expm(np.block([[Ac, Bc], [np.zeros((2, 6))]]) * 0.05)
    C = np.array([[0, 1, 0, 0], [0, 0, 0, 1.0]])
    return MPCProblem.from_arrays(E[:4, :4], E[:4, 4:], C.T @ C + 1e-3 * np.eye(4), 0.1 * np.eye(2), N=N,
                                  u_min=[-25, -25], u_max=[25, 25])


@pytest.fixture(scope="module")
def seed():
    return load_problem(PAPER_TOML)


@pytest.fixture(scope="module")
def seed_cert(seed):
    """The seed, one layer per sample, warm-started (K = 0, Jacobi scaling): global."""
    return certify_closed_loop(seed, layers_per_step=1, warm_start=True)


@pytest.fixture(scope="module")
def afti_cert():
    return certify_closed_loop(afti16(), layers_per_step=1, warm_start=False)


def _decay_ok(cert, traj):
    """``||ξ_k||_P <= c ρ^k ||ξ_0||_P`` along a simulated trajectory (relative round-off 1e-9)."""
    v = cert.norm(traj.xi)
    k = np.arange(v.size)
    return bool(np.all(v <= cert.bound_constant * cert.rate ** k * v[0] * (1 + 1e-9) + 1e-12))


# --------------------------------------------------------------------------
# the lifted system is the loop that runs


@pytest.mark.parametrize("warm", [True, False])
@pytest.mark.parametrize("J,gain", [(1, 0.0), (3, 0.0), (2, 0.3)])
def test_lifted_system_reproduces_the_network_loop(seed, warm, J, gain):
    loop = closed_loop(seed, layers_per_step=J, warm_start=warm, gain=gain)
    assert np.abs(np.triu(loop.D)).max() == 0.0  # explicit: layer j uses layers < j only
    assert loop.n_channels == J * loop.net.n_units + seed.m
    rng = np.random.default_rng(J)
    for x0 in rng.uniform(-200, 200, size=(3, 2)):
        traj = loop.simulate(x0, 15)
        assert np.abs(traj.u).max() <= 10.0 + 1e-12  # the actuator clip is applied
        xi = traj.xi[0]
        for k in range(15):
            xi = loop.step(xi)
            assert np.allclose(xi, traj.xi[k + 1], rtol=1e-10, atol=1e-9)
    assert np.allclose(loop.step(np.zeros(loop.n_state)), 0.0)  # the origin is an equilibrium


def test_warm_and_cold_start_differ_as_the_network_does(seed):
    """Warm start carries v^J; cold start restarts from 0 (checked against unroll directly)."""
    from lurie_cert.network import unroll

    x0 = np.array([-200.0, -200.0])
    warm = closed_loop(seed, layers_per_step=2, warm_start=True).simulate(x0, 3)
    cold = closed_loop(seed, layers_per_step=2, warm_start=False).simulate(x0, 3)
    net = closed_loop(seed, layers_per_step=2).net
    out0 = unroll(net, x0[None], depth=2)
    out1 = unroll(net, warm.x[1][None], depth=2, V0=out0.V)
    assert np.allclose(warm.u_net[1], out1.u[0, :1])
    out1c = unroll(net, cold.x[1][None], depth=2)
    assert np.allclose(cold.u_net[1], out1c.u[0, :1])
    assert not np.allclose(warm.u_net[1], cold.u_net[1])


# --------------------------------------------------------------------------
# the seed: global certificate, verified, never beaten by a simulation


def test_seed_one_layer_warm_is_certified_globally(seed, seed_cert):
    c = seed_cert
    assert c.certified and c.status == "certified"
    assert c.region is None and c.reason is None
    assert 0 < c.rate < 1
    rho_a = max(abs(np.linalg.eigvals(seed.A)))
    # every loop with saturated inputs decays no faster than rho(A) far from the origin
    assert c.lower_bound >= rho_a - 1e-12
    assert c.lower_bound <= c.rate
    ok, margins = verify_loop_point(c.loop, c.point, c.rate, MARGIN)
    assert ok and margins["lmi"] >= MARGIN
    # the same point does not certify a rate below the lower bound: the check can fail
    assert not verify_loop_point(c.loop, c.point, 0.99 * c.lower_bound, MARGIN)[0]


def test_seed_global_bound_holds_on_simulated_trajectories(seed, seed_cert):
    """Random (x0, v0) from small to deep saturation, the actual network loop, 60 samples."""
    rng = np.random.default_rng(3)
    loop = seed_cert.loop
    worst = 0.0
    for scale in (1.0, 50.0, 200.0, 5000.0):
        for _ in range(6):
            x0 = scale * rng.standard_normal(2)
            v0 = scale * rng.standard_normal(loop.net.n_units)
            traj = loop.simulate(x0, 60, v0=v0)
            assert _decay_ok(seed_cert, traj)
            v = seed_cert.norm(traj.xi)
            worst = max(worst, float(np.max((v[1:] / v[0]) ** (1 / np.arange(1, v.size)))))
    assert worst <= seed_cert.rate
    assert seed_cert.simulated_rate <= seed_cert.rate


def test_seed_network_loop_against_the_exact_mpc_loop(seed, seed_cert):
    """Both converge from the paper's x0; the exact loop is certified too, deep layers reproduce it."""
    x0 = np.array([-200.0, -200.0])
    mpc = simulate_mpc(seed, x0, 40)
    net1 = seed_cert.loop.simulate(x0, 40)
    assert np.linalg.norm(mpc.x[-1]) < 1e-6 and np.linalg.norm(net1.x[-1]) < 1e-6
    assert np.abs(net1.u - mpc.u).max() > 0.1  # one layer is not the MPC ...
    deep = closed_loop(seed, layers_per_step=60, warm_start=True).simulate(x0, 40)
    assert np.abs(deep.u - mpc.u).max() < 1e-6  # ... sixty layers are
    exact = certify_closed_loop(seed, layers_per_step=None)
    assert exact.certified and exact.region is None
    assert exact.lower_bound - 1e-12 <= exact.rate < 1
    assert _decay_ok(exact, exact.loop.simulate(x0, 40))


def test_repeated_multiplier_is_never_worse_than_circle(seed, seed_cert):
    circle = certify_closed_loop(seed, layers_per_step=1, multiplier="circle", simulate=False)
    assert circle.certified  # through lurie_cert.certify.certify_rate
    assert seed_cert.rate <= circle.rate + 2e-3


def test_min_layers_on_the_seed(seed):
    cert, tried = min_layers(seed, warm_start=False, max_layers=4, simulate=False)
    assert cert is not None and cert.layers_per_step == 1 and tried == [(1, True)]


# --------------------------------------------------------------------------
# AFTI-16: open-loop unstable with bounded inputs -- never a global certificate


def test_afti16_gets_no_global_certificate(afti_cert):
    c = afti_cert
    rho_a = max(abs(np.linalg.eigvals(afti16().A)))
    assert rho_a > 1.3
    # linear gains in the class give the lifted loop a spectral radius above rho(A) > 1
    assert c.vertex_lower_bound >= rho_a - 1e-12
    assert not (c.certified and c.region is None)
    text = c.reason if not c.certified else " ".join(c.notes)
    assert "open-loop exponentially unstable" in text and "only regional" in text


def test_afti16_regional_certificate_holds_inside_its_region(afti_cert):
    c = afti_cert
    assert c.certified and c.region is not None  # regional
    assert 0 < c.rate < 1
    # no rate near the origin can beat the loop's spectral radius there (no constraint active)
    rho0 = max(abs(np.linalg.eigvals(c.loop.A)))
    assert c.lower_bound == pytest.approx(rho0) and rho0 < c.rate
    assert verify_loop_point(c.loop, c.point, c.rate, MARGIN)[0]
    P = np.asarray(c.region["lyapunov"])
    # the ellipsoid lies inside every slab |theta C_c xi| <= d_c (exactly)
    Pinv = np.linalg.inv(P)
    th = c.region["theta"]
    for row, lo, hi in zip(c.loop.C, c.loop.lo, c.loop.hi):
        assert th * np.sqrt(row @ Pinv @ row) <= min(hi, -lo) * (1 + 1e-9)
    r = c.region["x_radius"]
    assert r > 5.0  # at least the ball where the unconstrained first move stays within |u| <= 25
    rng = np.random.default_rng(5)
    for _ in range(12):
        x0 = rng.standard_normal(4)
        x0 *= r * rng.uniform(0.7, 1.0) / np.linalg.norm(x0)
        assert c.contains(x0)
        traj = c.loop.simulate(x0, 150)
        assert _decay_ok(c, traj)
        assert c.norm(traj.xi).max() <= 1.0 + 1e-9  # the region is invariant
    assert c.simulated_rate <= c.rate


def test_afti16_region_is_not_everything(afti_cert):
    """Far outside the region the saturated loop diverges: a global claim would be false."""
    x0 = np.array([0.0, 0.0, 0.0, 50.0])  # pitch angle 50 degrees
    traj = afti_cert.loop.simulate(x0, 200)
    assert not afti_cert.contains(x0)
    assert np.linalg.norm(traj.x[-1]) > 1e3 * np.linalg.norm(x0)


# --------------------------------------------------------------------------
# refusals and the command line


def test_state_constraints_are_refused_with_the_reason(make_problem):
    p = make_problem(3, 2, 1, 4, state_bounds=True)
    c = certify_closed_loop(p, layers_per_step=1)
    assert not c.certified and c.rate is None
    assert "state constraints" in c.reason and "move with" in c.reason


def test_bounds_that_exclude_zero_are_refused(seed):
    p = MPCProblem.from_arrays(seed.A, seed.B, seed.Q, seed.R, N=4, u_min=[1.0], u_max=[10.0])
    c = certify_closed_loop(p, layers_per_step=1)
    assert not c.certified and "origin is not an equilibrium" in c.reason


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_seed_json(capsys):
    code, out, err = _cli(capsys, "closed-loop", str(PAPER_TOML), "--layers-per-step", "1", "--cold-start",
                          "--json")
    assert code == 0, err
    data = json.loads(out)
    for key in ("certified", "rate", "layers_per_step", "warm_start", "region", "lower_bound", "reason",
                "status"):
        assert key in data
    assert data["certified"] and data["status"] == "certified" and data["region"] is None
    assert data["layers_per_step"] == 1 and data["warm_start"] is False
    assert data["lower_bound"] <= data["rate"] < 1


def test_cli_afti16_is_regional_or_refused(tmp_path, capsys):
    path = write_toml(tmp_path / "afti16.toml", problem_tables(afti16()))
    code, out, err = _cli(capsys, "closed-loop", str(path), "--layers-per-step", "1", "--cold-start",
                          "--multiplier", "circle", "--json")
    data = json.loads(out)
    assert code in (0, 1)
    assert not (data["certified"] and data["region"] is None)
    if data["certified"]:
        assert data["region"]["x_radius"] > 0
    else:
        assert "regional" in data["reason"]


@pytest.mark.parametrize("argv,needle", [
    (["--layers-per-step", "0"], "at least 1"),
    ([], "--layers-per-step J is required"),
    (["--layers-per-step", "1", "--gain", "nonsense"], "neither a number"),
    (["--layers-per-step", "1", "--x-radius", "3"], "only applies with --min-layers"),
])
def test_cli_bad_input_is_one_line_and_exit_2(capsys, argv, needle):
    code, out, err = _cli(capsys, "closed-loop", str(PAPER_TOML), *argv)
    assert code == 2
    assert out == ""
    assert needle in err and err.count("\n") == 1
    code, out, err = _cli(capsys, "closed-loop", str(PAPER_TOML), *argv, "--json")
    data = json.loads(out)  # exactly one JSON object
    assert code == 2 and data["status"] == "bad_input" and needle in data["reason"]
