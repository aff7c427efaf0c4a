"""Closed-loop certificates: the plant under a network file as deployed, and under a J-layer network.

The tests know the answer by simulation: the lifted Lurie system reproduces
the actual network code sample by sample, and no simulated trajectory of the
actual loop (network via ``unroll``, actuator clip, plant) decays slower than
its certified rate, globally on the seed and inside the region on AFTI-16
(``examples/suite/afti16.toml``: open-loop unstable, input bounds only).
The loop under a network file is simulated with the file's own evaluation
(``evaluate_batch``: polish, law certificates), and its value-function
region is checked against the exact solver state by state.
"""

import json

import numpy as np
import pytest

from lurie_cert import InputError, MPCProblem
from lurie_cert.cli import main
from lurie_cert.closed_loop import (
    certify_closed_loop,
    closed_loop,
    min_layers,
    verify_loop_point,
)
from lurie_cert.io import load_problem
from lurie_cert.simulate import simulate_mpc

from conftest import PAPER_TOML, ROOT

MARGIN = 1e-8
SUITE = ROOT / "examples" / "suite"
AFTI16_TOML = SUITE / "afti16.toml"
#: The keys of the command's JSON, for every outcome.
KEYS = {"status", "certified", "rate", "layers_per_step", "warm_start", "region", "lower_bound", "reason"}


@pytest.fixture(scope="module")
def afti16():
    return load_problem(AFTI16_TOML)


@pytest.fixture(scope="module")
def seed():
    return load_problem(PAPER_TOML)


@pytest.fixture(scope="module")
def seed_cert(seed):
    """The seed, one layer per sample, warm-started (K = 0, Jacobi scaling): global."""
    return certify_closed_loop(seed, layers_per_step=1, warm_start=True)


@pytest.fixture(scope="module")
def afti_cert(afti16):
    """AFTI-16 of the suite, one layer per sample, cold-started: regional (about 8 s)."""
    return certify_closed_loop(afti16, layers_per_step=1, warm_start=False)


def _in_ellipsoid(P, count, rng, *, inner=0.0):
    """Random points of ``{xi' P xi <= 1}``, radii uniform in [inner, 1] along random directions."""
    ev, U = np.linalg.eigh(P)
    Z = rng.standard_normal((count, P.shape[0]))
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    return (Z * rng.uniform(inner, 1.0, size=(count, 1))) @ (U / np.sqrt(ev)).T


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


@pytest.mark.parametrize("warm", [True, False])
def test_min_layers_on_the_seed(seed, warm):
    search = min_layers(seed, warm_start=warm, max_layers=4, simulate=False)
    assert search.certified and search.layers_per_step == 1 and search.tried == ((1, True),)
    assert search.certificate.warm_start is warm and search.certificate.region is None
    assert verify_loop_point(search.certificate.loop, search.certificate.point, search.certificate.rate,
                             MARGIN)[0]
    data = search.to_json()
    assert KEYS <= set(data) and data["search"]["tried"] == [{"layers_per_step": 1, "certified": True}]
    assert isinstance(search.summary(), str) and "fewest layers per sample" in search.summary()


def test_min_layers_reports_the_failure(make_problem):
    """State constraints: every J is refused, the search says so and certifies nothing."""
    search = min_layers(make_problem(3, 2, 1, 4, state_bounds=True), max_layers=3)
    assert not search.certified and search.certificate is None and search.layers_per_step is None
    assert [j for j, _ in search.tried] == [1, 2, 3] and not any(ok for _, ok in search.tried)
    assert "up to 3" in search.reason and search.to_json()["status"] == "not_certified"


# --------------------------------------------------------------------------
# AFTI-16: open-loop unstable with bounded inputs -- never a global certificate


def test_afti16_gets_no_global_certificate(afti16, afti_cert):
    c = afti_cert
    rho_a = max(abs(np.linalg.eigvals(afti16.A)))
    assert rho_a > 1.3  # open-loop unstable (the continuous pole +5.45)
    # linear gains in the class give the lifted loop a spectral radius above rho(A) > 1
    assert c.vertex_lower_bound >= rho_a - 1e-12
    assert not (c.certified and c.region is None)
    text = c.reason if not c.certified else " ".join(c.notes)
    assert "open-loop exponentially unstable" in text and "only regional" in text
    # the lower bound for the global rate (and the plant's spectral radius) is what blocks it
    glob = certify_closed_loop(afti16, layers_per_step=1, warm_start=False, regional=False, simulate=False)
    assert not glob.certified and glob.lower_bound >= rho_a and "only regional" in glob.reason


def test_afti16_regional_certificate_holds_inside_its_region(afti_cert):
    """Random states of the ellipsoid (half near its boundary): the actual 1-layer loop stays inside
    and decays no slower than the certified rate in the certificate's norm."""
    c = afti_cert
    assert c.certified and c.region is not None  # regional
    assert 0 < c.rate < 1
    # no rate near the origin can beat the loop's spectral radius there (no constraint active)
    rho0 = max(abs(np.linalg.eigvals(c.loop.A)))
    assert c.lower_bound == pytest.approx(rho0) and rho0 < c.rate
    assert verify_loop_point(c.loop, c.point, c.rate, MARGIN)[0]
    assert not verify_loop_point(c.loop, c.point, rho0, MARGIN)[0]  # the check can fail
    P = np.asarray(c.region["lyapunov"])
    assert np.allclose(P, c.lyapunov)
    # the ellipsoid lies inside every slab |theta C_c xi| <= d_c (exactly)
    Pinv = np.linalg.inv(P)
    th = c.region["theta"]
    for row, lo, hi in zip(c.loop.C, c.loop.lo, c.loop.hi):
        assert th * np.sqrt(row @ Pinv @ row) <= min(hi, -lo) * (1 + 1e-9)
    r = c.region["x_radius"]
    assert r > 0.2  # the smallest semi-axis of the ellipsoid (cold start: the lifted state is x)
    assert r == pytest.approx(1 / np.sqrt(np.linalg.eigvalsh(P)[-1]))
    rng = np.random.default_rng(5)
    saturated = 0
    for x0 in np.vstack([_in_ellipsoid(P, 6, rng, inner=0.95), _in_ellipsoid(P, 6, rng)]):
        assert c.contains(x0)
        traj = c.loop.simulate(x0, 300)
        assert _decay_ok(c, traj)
        assert c.norm(traj.xi).max() <= 1.0 + 1e-9  # the region is invariant
        saturated += bool(np.any(np.abs(traj.u_net) >= 25.0 - 1e-9))
    assert saturated > 0  # the region reaches states where the input bound is active
    assert c.simulated_rate <= c.rate


def test_afti16_network_loop_against_the_exact_mpc_loop(afti16, afti_cert):
    """Inside the region both loops run side by side: the exact MPC loop's P-norm decays too, and
    the 1-layer network loop stays within 1e-6 of it (one constraint active at a time there)."""
    c = afti_cert
    rng = np.random.default_rng(11)
    for x0 in _in_ellipsoid(c.lyapunov, 2, rng, inner=0.95):
        mpc = simulate_mpc(afti16, x0, 100)
        net = c.loop.simulate(x0, 100)
        assert np.abs(net.x - mpc.x).max() <= 1e-6 * np.abs(x0).max()
        v = c.norm(mpc.x)
        assert np.all(v <= c.rate ** np.arange(v.size) * v[0] * (1 + 1e-6))


def test_afti16_region_is_not_everything(afti_cert):
    """Outside the region the saturated loop can diverge: a global claim would be false."""
    x0 = np.array([0.0, 0.0, 0.0, 10.0])  # pitch angle 10 degrees: a vertex direction of the suite's box
    traj = afti_cert.loop.simulate(x0, 400)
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
    assert KEYS <= set(data)
    assert data["certified"] is True and data["status"] == "certified" and data["region"] is None
    assert data["layers_per_step"] == 1 and data["warm_start"] is False and data["reason"] is None
    assert data["lower_bound"] <= data["rate"] < 1
    assert np.array(data["gain"]).shape == (data["units"], data["units"]) and data["scaling"] == "jacobi"
    code, out, err = _cli(capsys, "closed-loop", str(PAPER_TOML), "--layers-per-step", "1")
    assert code == 0 and out.startswith("CERTIFIED (global): 1 layer per sample, warm-started")


def test_cli_min_layers(capsys):
    code, out, err = _cli(capsys, "closed-loop", str(PAPER_TOML), "--min-layers", "--layers-per-step", "4",
                          "--json")
    assert code == 0, err
    data = json.loads(out)
    assert KEYS <= set(data) and data["certified"] and data["layers_per_step"] == 1
    assert data["warm_start"] is True and data["region"] is None
    assert data["search"]["max_layers"] == 4 and data["search"]["tried"][0]["layers_per_step"] == 1


@pytest.mark.parametrize("extra", [["--layers-per-step", "1"], ["--min-layers", "--layers-per-step", "2"]])
def test_cli_refusal_is_exit_1_with_the_reason(capsys, extra):
    """A state-constrained suite problem: ran, refused with the reason (exit 1), every key present."""
    path = SUITE / "double_integrator_state.toml"
    code, out, err = _cli(capsys, "closed-loop", str(path), *extra, "--json")
    assert code == 1, err
    data = json.loads(out)
    assert KEYS <= set(data)
    assert data["status"] == "not_certified" and data["certified"] is False and data["rate"] is None
    assert data["region"] is None and data["reason"]
    if "--min-layers" in extra:
        assert data["layers_per_step"] is None and "up to 2" in data["reason"]
        assert [t["layers_per_step"] for t in data["search"]["tried"]] == [1, 2]
    else:
        assert "state constraints" in data["reason"]
    code, out, err = _cli(capsys, "closed-loop", str(path), *extra)
    assert code == 1 and out.startswith("NOT CERTIFIED")


def test_cli_afti16_is_regional_never_global(capsys):
    code, out, err = _cli(capsys, "closed-loop", str(AFTI16_TOML), "--layers-per-step", "1", "--cold-start",
                          "--multiplier", "circle", "--json")
    data = json.loads(out)
    assert KEYS <= set(data)
    # a regional result is status "regional", certified false and exit 1, as `certify` says it
    assert code == 1 and data["certified"] is False
    if data["status"] == "regional":
        assert data["region"]["x_radius"] > 0 and 0 < data["rate"] < 1
        assert any("only regional" in n for n in data["notes"])
    else:
        assert data["status"] == "not_certified" and "only regional" in data["reason"]


@pytest.mark.parametrize("argv,needle", [
    ([str(PAPER_TOML), "--layers-per-step", "0"], "at least 1"),
    ([str(PAPER_TOML)], "--layers-per-step J is required"),
    ([str(PAPER_TOML), "--layers-per-step", "1", "--gain", "nonsense"], "neither a number"),
    ([str(PAPER_TOML), "--layers-per-step", "1", "--x-radius", "3"], "only applies with --min-layers"),
    ([str(PAPER_TOML), "--layers-per-step", "1", "--regional-rate", "1.5"], "--regional-rate"),
    ([str(PAPER_TOML), "--min-layers", "--x-radius", "-1"], "--x-radius"),
    (["no/such/problem.toml", "--layers-per-step", "1"], "no/such/problem.toml"),
    (["QP", "--layers-per-step", "1"], "not a raw [qp]"),
])
def test_cli_bad_input_is_one_line_and_exit_2(capsys, tmp_path, seed, argv, needle):
    if argv[0] == "QP":
        from lurie_cert import as_qp

        from conftest import write_toml

        qp = as_qp(seed)
        argv = [str(write_toml(tmp_path / "qp.toml", {"qp": dict(H=qp.H, F=qp.F, G=qp.G, S_u=qp.S_u, w=qp.w,
                                                                   m=1)})), *argv[1:]]
    code, out, err = _cli(capsys, "closed-loop", *argv)
    assert code == 2
    assert out == ""
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err
    code, out, err = _cli(capsys, "closed-loop", *argv, "--json")
    data = json.loads(out)  # exactly one JSON object
    assert code == 2 and data["status"] == "bad_input" and needle in data["reason"]


# --------------------------------------------------------------------------
# the library's options are checked by name


@pytest.mark.parametrize("options,needle", [
    (dict(layers_per_step=0), "layers_per_step"),
    (dict(layers_per_step=1.5), "layers_per_step"),
    (dict(layers_per_step=1, warm_start="no"), "warm_start"),
    (dict(layers_per_step=1, saturate=1), "saturate"),
    (dict(layers_per_step=1, multiplier="popov"), "multiplier"),
    (dict(layers_per_step=1, rate_tol="x"), "rate_tol"),
    (dict(layers_per_step=1, margin=0.5), "margin"),
    (dict(layers_per_step=1, regional_rate=1.0), "regional_rate"),
    (dict(layers_per_step=1, simulate="yes"), "simulate"),
    (dict(layers_per_step=1, solver="mosek"), "solver"),
    (dict(layers_per_step=1, scaling="rows"), "scaling"),
    (dict(layers_per_step=1, gain=[0.1, 0.2]), "gain"),
    (dict(layers_per_step=1, progress="print"), "progress"),
])
def test_options_are_validated_by_name(seed, options, needle):
    with pytest.raises(InputError, match=needle):
        certify_closed_loop(seed, **options)


@pytest.mark.parametrize("options,needle", [
    (dict(max_layers=0), "max_layers"), (dict(warm_start=None), "warm_start"),
    (dict(x_radius=-1.0), "x_radius"), (dict(layers_per_step=2), "layers_per_step"),
])
def test_min_layers_options_are_validated_by_name(seed, options, needle):
    with pytest.raises(InputError, match=needle):
        min_layers(seed, **options)


def test_results_are_frozen_and_serialise(seed_cert):
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        seed_cert.rate = 0.5
    with pytest.raises(ValueError):
        seed_cert.lyapunov[0, 0] = 1.0
    data = json.loads(json.dumps(seed_cert.to_json(), allow_nan=False))
    assert KEYS <= set(data) and data["rate"] == seed_cert.rate
    assert isinstance(seed_cert.summary(), str)


def test_a_divergent_layer_map_is_noted(afti_cert):
    """AFTI-16 at K = 0: D (merged, Jacobi) has an eigenvalue below -1, said beside the certificate."""
    D = np.asarray(afti_cert.loop.net.D)
    assert max(abs(np.linalg.eigvals(D))) > 1.5
    assert any("iteration diverges" in n for n in afti_cert.notes)
    assert "iteration diverges" in afti_cert.summary()


def test_zames_falb_bound_carries_its_constant(seed):
    """Zames-Falb: ||xi_k||_P <= c rate^k ||xi_0||_P with the filter's c >= 1, in the summary and in
    the simulations (through lurie_cert.certify.certify_rate on the lifted system)."""
    c = certify_closed_loop(seed, layers_per_step=1, warm_start=False, multiplier="zames-falb")
    assert c.certified and c.region is None and c.bound_constant >= 1.0
    assert c.simulated_rate <= c.rate
    if c.bound_constant != 1.0:
        assert f"{c.bound_constant:.4g} {c.rate:.6g}^k" in c.summary()
    rng = np.random.default_rng(2)
    for x0 in 200 * rng.standard_normal((4, 2)):
        assert _decay_ok(c, c.loop.simulate(x0, 60))


# --------------------------------------------------------------------------
# the loop under a network file, as deployed

DI_TEXT = """
[system]
A = [[1.0, 1.0], [0.0, 1.0]]
B = [[0.0], [1.0]]
[cost]
Q = [[1.0, 0.0], [0.0, 0.0]]
R = [[0.1]]
[horizon]
N = 15
[constraints]
u_min = [-1.0]
u_max = [1.0]
"""


@pytest.fixture(scope="module")
def di_net(tmp_path_factory):
    """A double integrator with the longer horizon N = 15, built into a network file (tol 1e-6)."""
    d = tmp_path_factory.mktemp("di15")
    (d / "di15.toml").write_text(DI_TEXT)
    code = main(["build", str(d / "di15.toml"), "--tol", "1e-6", "--state-box", "-5:5,-5:5",
                 "--out", str(d / "di15.npz"), "--samples", "200"])
    assert code == 0
    return d


@pytest.fixture(scope="module")
def di_cert(di_net):
    from lurie_cert.closed_loop import certify_network_loop
    from lurie_cert.netfile import load_network

    built = load_network(di_net / "di15.npz")
    return built, certify_network_loop(built)


def _deployed_loop(built, X, steps):
    """The loop as deployed: the file's evaluation (polish, law certificates) at every sample, then the plant."""
    from lurie_cert.fasteval import evaluate_batch

    A, B = np.asarray(built.problem.A), np.asarray(built.problem.B)
    traj = [X]
    for _ in range(steps):
        res = evaluate_batch(built, X)
        assert np.all(res.bound <= built.tol)  # every move certified within eps: the claim's premise
        X = X @ A.T + res.U @ B.T
        traj.append(X)
    return np.array(traj)


def test_value_region_terminal_condition_holds_on_its_sublevel_set(di_cert):
    """The region theorem, checked state by state with the exact solver: wherever V_N <= c the optimal
    terminal state admits the LQR move (the premise of the decrease), so the proof's conclusion is met
    on random states of the set; and states far outside it are not in the region."""
    from lurie_cert.closed_loop import value_upper_bound
    from lurie_cert.exact import solve_exact
    from lurie_cert.mpc import condense

    built, cert = di_cert
    reg = next(r for r in cert.regions if r["method"] == "value-function")
    problem = built.problem
    rng = np.random.default_rng(3)
    X = rng.uniform(-3, 3, size=(3000, 2))
    V = value_upper_bound(problem, X)
    X = X[V <= reg["decrease_level"]][:300]
    assert X.shape[0] > 20
    U = np.asarray(solve_exact(condense(problem), X).u)
    Phi, Gam = problem.prediction_matrices()
    zN = X @ Phi[-2:].T + U @ Gam[-2:].T
    P, A, B, R = problem.P, problem.A, problem.B, problem.R
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    assert np.all(np.abs(zN @ K.T) <= 1.0 + 1e-9)
    assert not cert.in_region(np.array([[12.0, 9.0]]))[0]


def test_deployed_loop_from_every_state_in_region_converges_no_slower_than_certified(di_cert):
    """Soundness by simulation: the deployed network loop from every state reported in_region stays in the
    region, and V_N(x_k) <= C rate^(2k) V_N(x_0) + b at every sample."""
    from lurie_cert.closed_loop import value_upper_bound

    built, cert = di_cert
    assert cert.status == "regional" and not cert.certified
    reg = next(r for r in cert.regions if r["method"] == "value-function")
    X = np.random.default_rng(4).uniform(-2.5, 2.5, size=(400, 2))
    inside = cert.in_region(X)
    X0 = X[inside]
    assert X0.shape[0] >= 5
    traj = _deployed_loop(built, X0, 40)
    V = np.array([value_upper_bound(built.problem, Xk) for Xk in traj])
    k = np.arange(traj.shape[0])[:, None]
    bound = reg["bound_constant"] * reg["rate"] ** (2 * k) * V[0][None, :] + reg["ultimate_bound"]
    assert np.all(V <= bound * (1 + 1e-9) + 1e-12)
    assert np.all(V <= reg["decrease_level"])
    assert np.all(np.linalg.norm(traj[-1], axis=1) <= 1e-2 * np.maximum(np.linalg.norm(X0, axis=1), 1))


def test_network_loop_cli_document_verify_and_per_state_report(di_net, capsys, tmp_path):
    net = str(di_net / "di15.npz")
    states = tmp_path / "X.npy"
    X = np.array([[0.1, 0.0], [12.0, 9.0], [-0.5, 0.2]])
    np.save(states, X)
    report = tmp_path / "R.json"
    code, out, err = _cli(capsys, "closed-loop", net, "--states", str(states), "--report", str(report), "--json")
    assert code == 1, err  # regional: exit 1, as certify
    doc = json.loads(out)
    assert doc["status"] == "regional" and doc["certified"] is False and doc["schema"]
    assert doc["eps"] == 1e-6 and doc["ultimate_bound"] > 0 and 0 < doc["rate"] < 1
    assert {r["method"] for r in doc["regions"]} >= {"value-function"}
    assert doc["network"]["gain"] is not None and doc["network"]["scaling"]
    rep = json.loads(report.read_text())
    assert rep["in_region"] == [True, False, True] and doc["states"]["in_region"] == 2
    path = tmp_path / "cert.json"
    path.write_text(json.dumps(doc))
    code, out, err = _cli(capsys, "verify", str(path))
    assert code == 0, out
    for edit in ("level", "rate", "lyapunov"):
        forged = json.loads(json.dumps(doc))
        for reg in forged["regions"]:
            if edit == "level" and reg["method"] == "value-function":
                reg["level"] *= 1.01
            if edit == "rate":
                reg["rate"] *= 0.99
            if edit == "lyapunov" and reg["method"] == "lmi-ellipsoid":
                reg["lyapunov"][0][0] *= 0.9
        if edit == "rate":
            forged["rate"] *= 0.99
        if forged == doc:
            continue
        path.write_text(json.dumps(forged))
        code, out, err = _cli(capsys, "verify", str(path))
        assert code == 1 and "REFUSED" in out, edit


def test_seed_network_loop_is_global_with_exit_0(tmp_path, capsys):
    code = main(["build", str(PAPER_TOML), "--tol", "1e-6", "--state-box", "-200:200,-200:200",
                 "--out", str(tmp_path / "seed.npz"), "--samples", "200"])
    assert code == 0
    capsys.readouterr()
    code, out, err = _cli(capsys, "closed-loop", str(tmp_path / "seed.npz"), "--fallback", "exact", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["status"] == "certified" and doc["certified"] is True, doc["reason"]
    assert doc["fallback"] == "exact" and "--fallback exact" in doc["moves"]


def test_state_constraints_exact_loop_is_recursively_feasible_in_the_region():
    """With state constraints the value-function region is certified for the exact loop (eps = 0): every
    simulated exact trajectory from inside stays feasible and V_N never increases; eps > 0 is refused
    with the reason."""
    from lurie_cert.closed_loop import NoValueRegion, value_region, value_upper_bound

    problem = load_problem(SUITE / "double_integrator_velocity.toml")
    with pytest.raises(NoValueRegion, match="state constraints with a per-move error"):
        value_region(problem, eps=1e-6)
    reg = value_region(problem, eps=0.0)
    X = np.random.default_rng(5).uniform(-2, 2, size=(300, 2))
    V0 = value_upper_bound(problem, X)
    starts = X[V0 <= reg.level][:8]
    assert starts.shape[0] >= 3
    for x0 in starts:
        cl = simulate_mpc(problem, x0, 25)
        V = value_upper_bound(problem, cl.x)
        assert np.all(np.isfinite(V))  # feasible at every sample
        assert np.all(np.diff(V) <= 1e-9 * max(1.0, V[0]))


def test_a_terminal_cost_that_is_not_the_dare_solution_is_refused_with_the_reason():
    from lurie_cert.closed_loop import NoValueRegion, value_region

    problem = load_problem(SUITE / "masses.toml")  # P = I, given explicitly
    with pytest.raises(NoValueRegion, match="DARE"):
        value_region(problem, eps=1e-6)


def test_j_layer_regional_document_is_verified_and_refused_when_edited(afti_cert, tmp_path, capsys):
    doc = afti_cert.to_json()
    assert doc["status"] == "regional" and doc["certified"] is False and doc["kind"] == "closed-loop"
    path = tmp_path / "a.json"
    path.write_text(json.dumps(doc))
    code, out, err = _cli(capsys, "verify", str(path))
    assert code == 0, out
    doc["regions"][0]["rate"] = doc["rate"] = doc["rate"] - 2e-4
    path.write_text(json.dumps(doc))
    code, out, err = _cli(capsys, "verify", str(path))
    assert code == 1 and "REFUSED" in out


def test_min_layers_stops_when_the_radius_levels_off(make_problem):
    p = load_problem(SUITE / "double_integrator.toml")
    search = min_layers(p, warm_start=False, max_layers=16, x_radius=50.0, time_budget=120)
    assert not search.certified and search.stopped and "levels off" in search.stopped
    assert max(j for j, _ in search.tried) < 16
