"""Converse MPC: recover Q, R, P from a PWA law and re-solve the MPC to prove it."""

import json

import numpy as np
import pytest
import scipy.linalg

from lurie_cert import MPCProblem, implicit_network, solve_exact
from lurie_cert.cli import main
from lurie_cert.converse import (equivalent_costs, gauge_basis, inverse_lqr, model_iv, recover,
                                 recover_from_network, region_lmis, validate)
from lurie_cert.errors import InputError
from lurie_cert.pwa import ReLUNetwork

SEED_A = np.array([[4 / 3, -2 / 3], [1.0, 0.0]])
SEED_B = np.array([[0.0], [1.0]])
SEED_Q = np.array([[1.0, -2 / 3], [-2 / 3, 1.5]])
SEED_R = np.array([[1.0]])
SEED_P = np.array([[7.1667, -4.2222], [-4.2222, 4.6852]])


def _model(pr):
    return (pr.A, pr.B, pr.N, {"u_min": pr.u_min, "u_max": pr.u_max, "x_min": pr.x_min, "x_max": pr.x_max})


def _data(pr, box, s, seed):
    X = np.random.default_rng(seed).uniform(-box, box, (s, pr.n))
    return X, np.asarray(solve_exact(pr, X).u)[:, :pr.m]


@pytest.fixture(scope="module")
def seed_problem():
    return MPCProblem.from_arrays(SEED_A, SEED_B, SEED_Q, SEED_R, N=10, P=SEED_P, u_min=[-10], u_max=[10])


@pytest.fixture(scope="module")
def seed_recovery(seed_problem):
    X, U = _data(seed_problem, 60, 400, 0)
    return recover(_model(seed_problem), X, U)


@pytest.fixture(scope="module")
def three_two():
    """3 states, 2 inputs, asymmetric bounds, P neither DARE nor diagonal."""
    A = np.array([[1.1, 0.3, 0.0], [0.0, 0.9, 0.4], [0.2, 0.0, 1.05]])
    B = np.array([[1.0, 0.0], [0.5, 0.3], [0.0, 1.0]])
    Q = np.diag([1.0, 2.0, 0.5])
    Q[0, 1] = Q[1, 0] = 0.3
    R = np.array([[1.0, 0.2], [0.2, 0.5]])
    P = 3 * np.eye(3) + 0.5
    return MPCProblem.from_arrays(A, B, Q, R, N=6, P=P, u_min=[-1, -2], u_max=[1, 1.5])


@pytest.fixture(scope="module")
def double_integrator():
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    return MPCProblem.from_arrays(A, B, np.diag([1.0, 0.2]), [[0.5]], N=5,
                                  P=np.array([[4.0, 1.0], [1.0, 3.0]]), u_min=[-1], u_max=[1])


# --------------------------------------------------------------------------
# closed forms
# --------------------------------------------------------------------------

def test_scalar_inverse_lqr_has_a_zero_dimensional_family():
    # scalar LQR: the gain fixes q / r; the family is the scale alone
    a, b, q, r = 1.2, 0.7, 2.0, 0.5
    p = scipy.linalg.solve_discrete_are([[a]], [[b]], [[q]], [[r]])[0, 0]
    e = -b * p * a / (r + b * b * p)
    inv = inverse_lqr([[a]], [[b]], [[e]])
    assert inv.family_dimension == 0
    assert inv.Q[0, 0] / inv.R[0, 0] == pytest.approx(q / r, rel=1e-7)
    assert inv.P[0, 0] / inv.R[0, 0] == pytest.approx(p / r, rel=1e-7)


@pytest.mark.parametrize("n, m, dim", [(2, 1, 1), (3, 2, 2), (3, 1, 3)])
def test_family_dimension_is_the_count_of_free_entries(n, m, dim):
    # n(n+1)/2 + m(m+1)/2 unknowns in (P, R), nm equations, less the scale
    rng = np.random.default_rng(n * 10 + m)
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    Q = np.eye(n) + 0.1 * np.ones((n, n))
    R = np.eye(m)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    E = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    inv = inverse_lqr(A, B, E)
    assert inv.family_dimension == dim == n * (n + 1) // 2 + m * (m + 1) // 2 - n * m - 1
    # the true costs, with the stationary cost-to-go, are in the family
    assert inv.contains(Q, R, P)
    assert inv.contains(3 * Q, 3 * R, 3 * P)
    assert not inv.contains(Q, 2 * R, P)
    assert np.linalg.eigvalsh(inv.Q).min() >= 1 - 1e-6  # the spec's normalisation I <= blkdiag(Q, R)


def test_gauge_dimension_and_invariance(seed_problem):
    assert len(gauge_basis([[1.2]], [[0.7]])) == 0
    assert len(gauge_basis(SEED_A, SEED_B)) == 1  # (n - m)(n - m + 1)/2
    A3 = np.array([[1.1, 0.3, 0.0], [0.0, 0.9, 0.4], [0.2, 0.0, 1.05]])
    assert len(gauge_basis(A3, np.array([[1.0, 0.0], [0.5, 0.3], [0.0, 1.0]]))) == 1
    assert len(gauge_basis(A3, np.array([[1.0], [0.5], [0.0]]))) == 3
    dQ, dR, dP = gauge_basis(SEED_A, SEED_B)[0]
    t = 0.2 / np.abs(dQ).max()
    Q2, R2, P2 = SEED_Q + t * dQ, SEED_R + t * dR, SEED_P + t * dP
    assert np.linalg.eigvalsh(Q2).min() > 0
    model = _model(seed_problem)
    assert equivalent_costs(model, (SEED_Q, SEED_R, SEED_P), (Q2, R2, P2), rtol=1e-12)
    assert not equivalent_costs(model, (SEED_Q, SEED_R, SEED_P), (SEED_Q, SEED_R, 2 * SEED_P))
    X, U = _data(seed_problem, 60, 100, 5)
    assert validate(model, Q2, R2, P2, X, U) < 1e-12


def test_region_lmis_do_not_pin_the_costs(seed_recovery):
    # with the right signs (P_i > 0, Q >= 0, R > 0) they hold for the recovered
    # costs -- and for arbitrary small costs with a different stabilising gain
    gains = [p.E for p in seed_recovery.pieces if p.kind in ("interior", "affine")]
    assert all(ok for ok, _ in region_lmis(SEED_A, SEED_B, gains, seed_recovery.Q, seed_recovery.R))
    deadbeat = [np.array([[5 / 3, -4 / 3]])]  # A + BE nilpotent: not the MPC's gain at all
    assert np.abs(np.linalg.matrix_power(SEED_A + SEED_B @ deadbeat[0], 2)).max() < 1e-12
    assert all(ok for ok, _ in region_lmis(SEED_A, SEED_B, deadbeat, 1e-6 * np.eye(2), 1e-6 * np.eye(1)))


# --------------------------------------------------------------------------
# recovery: the spec's cases
# --------------------------------------------------------------------------

def test_seed_costs_reproduce_the_law_on_fresh_states(seed_problem, seed_recovery):
    rec = seed_recovery
    Xf, Uf = _data(seed_problem, 60, 400, 99)
    fresh = validate(_model(seed_problem), rec.Q, rec.R, rec.P, Xf, Uf)
    assert fresh <= 1e-4
    assert rec.mismatch <= 1e-4
    assert rec.family_dimension == 1 and rec.gauge_dimension == 1
    # P = DARE(Q, R) alone (the inverse-LQR member) does worse than the refinement
    assert rec.initial_mismatch > 10 * rec.mismatch
    # Q and the terminal cost are recovered (within scale and gauge): the prior
    # P ~ DARE(Q, R) gives way where exact data see P (the seed's P~ is not DARE)
    Qt, Rt, Pt = _canonical_truth(seed_problem)
    assert np.abs(rec.Q - Qt).max() < 1e-5 * np.abs(Qt).max()
    assert np.abs(rec.P - Pt).max() < 1e-2 * np.abs(Pt).max()
    assert rec.status == "reproduced" and rec.unidentified_dimension == 0
    assert rec.noise < 1e-12 and rec.cost_uncertainty < 1e-6


def _canonical_truth(pr):
    from lurie_cert.converse import _canonical

    mdl = model_iv(_model(pr))
    Q, R, P = _canonical(mdl, np.array(pr.Q), np.array(pr.R), np.array(pr.P))
    c = np.trace(R) / pr.m
    return Q / c, R / c, P / c


@pytest.mark.parametrize("name, box", [("three_two", 4.0), ("double_integrator", 8.0)])
def test_other_systems_are_identified(name, box, request):
    pr = request.getfixturevalue(name)
    X, U = _data(pr, box, 400, 1)
    rec = recover(_model(pr), X, U)
    Xf, Uf = _data(pr, box, 300, 7)
    assert validate(_model(pr), rec.Q, rec.R, rec.P, Xf, Uf) <= 1e-4
    assert rec.status == "reproduced" and rec.unidentified_dimension == 0
    # the true costs are in the recovered family (same QP up to scale and gauge)
    assert rec.contains(pr.Q, pr.R, pr.P, rtol=1e-6)
    assert not rec.contains(pr.Q, 2 * pr.R, pr.P, rtol=1e-6)
    assert np.linalg.eigvalsh(rec.Q).min() >= -1e-12 and np.linalg.eigvalsh(rec.R).min() > 0
    assert np.linalg.eigvalsh(rec.P).min() >= -1e-12
    assert np.trace(rec.R) == pytest.approx(pr.m)


def test_interior_piece_only_leaves_p_to_the_prior(seed_problem):
    X, U = _data(seed_problem, 8, 200, 3)  # every first move unsaturated, no constraint active
    assert np.abs(U).max() < 10
    rec = recover(_model(seed_problem), X, U)
    # 7 cost entries - scale - gauge - (m n = 2 equations of the gain) leave 3
    # directions, all but invisible terminal-cost directions (P acts through 9
    # contracting Riccati steps): the prior P ~ DARE(Q, R) sets them, and then
    # the gain pins Q, R up to scale and gauge (the inverse-LQR family, dimension 1)
    assert rec.status == "reproduced" and rec.prior_directions == 3
    assert "prior" in rec.reason and rec.cost_uncertainty < 1e-2
    assert rec.mismatch < 1e-9
    Qt, _, _ = _canonical_truth(seed_problem)
    assert np.abs(rec.Q - Qt).max() < 0.05 * np.abs(Qt).max()


def test_only_saturated_samples_identify_nothing(seed_problem):
    X = np.random.default_rng(4).uniform(-60, 60, (2000, 2))
    U = np.asarray(solve_exact(seed_problem, X).u)[:, :1]
    keep = np.abs(np.abs(U[:, 0]) - 10) < 1e-9
    rec = recover(_model(seed_problem), X[keep][:200], U[keep][:200])
    assert rec.status == "reproduced (equivalence class)" and "every sample is saturated" in rec.reason


def test_saturation_without_a_bound_is_refused(seed_problem):
    X, U = _data(seed_problem, 60, 100, 2)
    with pytest.raises(InputError, match="no upper bound"):
        recover((SEED_A, SEED_B, 10, {}), X, U)
    with pytest.raises(InputError, match="bound is 5"):
        recover((SEED_A, SEED_B, 10, {"u_min": [-5], "u_max": [5]}), X, np.clip(U, -3, 3))
    with pytest.raises(InputError, match="above the model's bound u_max = 5"):
        recover((SEED_A, SEED_B, 10, {"u_min": [-5], "u_max": [5]}), X, U)


# --------------------------------------------------------------------------
# from networks
# --------------------------------------------------------------------------

def test_recover_from_implicit_and_unrolled_network(seed_problem):
    net = implicit_network(seed_problem)
    model = _model(seed_problem)
    box = ([-60, -60], [60, 60])
    rec = recover_from_network(model, net, box=box, samples=300, held_out=100)
    assert rec.mismatch <= 1e-4
    Xf, Uf = _data(seed_problem, 60, 200, 11)
    assert validate(model, rec.Q, rec.R, rec.P, Xf, Uf) <= 1e-4

    class Built:  # the shape of a loaded network file: .net, .gain, .depth
        pass

    built = Built()
    built.net, built.gain, built.depth = net, np.zeros((net.n_units, net.n_units)), 200
    rec2 = recover_from_network(model, built, box=box, samples=300, held_out=100)
    assert rec2.mismatch <= 1e-4
    assert validate(model, rec2.Q, rec2.R, rec2.P, Xf, Uf) <= 1e-4


def test_recover_from_relu_clip_network():
    # one-step MPC: u0 = clip(E x), exactly a two-unit ReLU network; Q enters a
    # one-step law only through a terminal cost held near DARE(Q, R): the
    # stage costs are not identified, only the law
    pr = MPCProblem.from_arrays(SEED_A, SEED_B, SEED_Q, SEED_R, N=1, P=SEED_P, u_min=[-10], u_max=[10])
    Hm = SEED_R + SEED_B.T @ SEED_P @ SEED_B
    E = -np.linalg.solve(Hm, SEED_B.T @ SEED_P @ SEED_A)
    net = ReLUNetwork.from_arrays([np.vstack([E, E]), np.array([[1.0, -1.0]])],
                                  [np.array([10.0, -10.0]), np.array([-10.0])])
    with pytest.raises(InputError, match="declares no state region"):
        recover_from_network(_model(pr), net, samples=200, held_out=100)
    rec = recover_from_network(_model(pr), net, box=([-60, -60], [60, 60]), samples=200, held_out=100)
    assert rec.mismatch <= 1e-6
    assert rec.status == "reproduced (equivalence class)" and rec.unidentified_dimension >= 1
    assert np.all(np.abs(rec.law.X) <= 60)  # the box is never grown


# --------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------

MODEL_TOML = """
[system]
A = [[1.3333333333333333, -0.6666666666666666], [1.0, 0.0]]
B = [[0.0], [1.0]]
[horizon]
N = 10
[constraints]
u_min = [-10.0]
u_max = [10.0]
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory, seed_problem):
    d = tmp_path_factory.mktemp("recover")
    (d / "model.toml").write_text(MODEL_TOML)
    (d / "nobounds.toml").write_text(MODEL_TOML.split("[constraints]")[0])
    X, U = _data(seed_problem, 60, 400, 0)
    np.savetxt(d / "samples.csv", np.c_[X, U], delimiter=",", fmt="%.17g")
    np.savetxt(d / "threecol.csv", np.c_[X, U, U], delimiter=",", fmt="%.17g")
    np.savetxt(d / "few.csv", np.c_[X, U][:5], delimiter=",", fmt="%.17g")
    bad = np.c_[X, U].astype(object)
    bad[7, 1] = "nan"
    (d / "nan.csv").write_text("\n".join(",".join(str(v) for v in row) for row in bad))
    np.savez(d / "relu.npz", W0=np.ones((2, 2)), b0=np.zeros(2), W1=np.ones((1, 2)), b1=np.zeros(1))
    return d


def test_cli_recover_json(files, capsys):
    code = main(["recover", "--model", str(files / "model.toml"), "--samples", str(files / "samples.csv"),
                 "--json"])
    out = json.loads(capsys.readouterr().out)
    for key in ("Q", "R", "P", "mismatch", "family_dimension", "pieces", "reason"):
        assert key in out
    assert out["mismatch"] <= 1e-4 and out["family_dimension"] == 1 and out["pieces"] >= 4
    assert code == 0 and out["status"] == "reproduced"
    # the noise level used and the residual reached
    assert out["noise_source"] == "estimated" and out["noise"] < 1e-12
    assert out["mismatch_rms"] <= out["mismatch"] <= out["tolerance"]


@pytest.mark.parametrize("args, message", [
    (["--samples", "threecol.csv"], "3 columns"),
    (["--samples", "few.csv"], "too few samples"),
    (["--samples", "nan.csv"], "not finite"),
    (["--samples", "missing.csv"], "no such file"),
    (["--network", "missing.onnx"], "no such file"),
])
def test_cli_bad_input_exit_2_one_line(files, capsys, args, message):
    argv = ["recover", "--model", str(files / "model.toml")] + [args[0], str(files / args[1])]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_cli_bad_model_exit_2(files, capsys):
    assert main(["recover", "--model", str(files / "nope.toml"), "--samples", str(files / "samples.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such file" in err[0]
    assert main(["recover", "--model", str(files / "nobounds.toml"), "--samples",
                 str(files / "samples.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "saturate" in err[0] and "u_max" in err[0]


def test_cli_needs_exactly_one_source(files, capsys):
    assert main(["recover", "--model", str(files / "model.toml")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# --------------------------------------------------------------------------
# issue 10: noisy and fitted policies
# --------------------------------------------------------------------------

def _noisy(pr, X, U, sigma, seed):
    """Gaussian noise of sigma of the input range, clipped to the bounds (what the plant applies)."""
    rng = np.random.default_rng(seed)
    span = np.asarray(pr.u_max) - np.asarray(pr.u_min)
    return np.clip(U + sigma * span * rng.normal(size=U.shape), pr.u_min, pr.u_max)


def test_dare_prior_derivative_and_gauge_covariance(seed_problem):
    from lurie_cert._converse_fit import dare_derivative, dare_prior

    A, B = SEED_A, SEED_B
    prior = dare_prior(A, B, SEED_Q, SEED_R)
    dQ = np.array([[0.3, -0.1], [-0.1, 0.2]])
    dR = np.array([[0.4]])
    h = 1e-6
    fd = (dare_prior(A, B, SEED_Q + h * dQ, SEED_R + h * dR)[0]
          - dare_prior(A, B, SEED_Q - h * dQ, SEED_R - h * dR)[0]) / (2 * h)
    np.testing.assert_allclose(dare_derivative(prior, dQ, dR), fd, rtol=1e-6, atol=1e-8)
    # DARE(Q + S - A'SA, R - B'SB) = DARE(Q, R) + S along the gauge (B'SA = 0):
    # the prior is as blind to the gauge as the data
    gQ, gR, gP = gauge_basis(A, B)[0]
    t = 0.2 / np.abs(gQ).max()
    shifted = dare_prior(A, B, SEED_Q + t * gQ, SEED_R + t * gR)[0]
    np.testing.assert_allclose(shifted, prior[0] + t * gP, rtol=1e-9, atol=1e-9)


def test_noise_estimate_from_local_fits(seed_problem):
    from lurie_cert.pwa import estimate_noise, pwa_with_noise

    X, U = _data(seed_problem, 60, 400, 0)
    _, sigma0 = pwa_with_noise(X, U, u_min=[-10], u_max=[10])
    assert sigma0 < 1e-12  # exact data: the rounding
    for sigma in (1e-3, 1e-2):
        Un = _noisy(seed_problem, X, U, sigma, 1)
        est = estimate_noise(X, Un, u_min=[-10], u_max=[10])
        assert 0.7 * sigma < est < 1.4 * sigma
        law, est2 = pwa_with_noise(X, Un, u_min=[-10], u_max=[10])
        assert 0.7 * sigma < est2 < 1.4 * sigma
        assert law.interior() is not None and law.kinds()["saturated"] == 2


@pytest.mark.parametrize("sigma, q_tol", [(1e-3, 0.05), (1e-2, 0.20)])
def test_noisy_samples_are_reproduced_within_the_noise(seed_problem, sigma, q_tol):
    X, U = _data(seed_problem, 60, 400, 0)
    rec = recover(_model(seed_problem), X, _noisy(seed_problem, X, U, sigma, 1))
    assert rec.status == "reproduced" and rec.noise_source == "estimated"
    assert 0.7 * sigma < rec.noise < 1.4 * sigma
    # the re-solved law against the noise-free law on fresh states: within 3 sigma
    Xf, Uf = _data(seed_problem, 60, 300, 21)
    assert validate(_model(seed_problem), rec.Q, rec.R, rec.P, Xf, Uf) <= 3 * sigma
    Qt, Rt, _ = _canonical_truth(seed_problem)
    assert np.abs(rec.Q - Qt).max() <= q_tol * np.abs(Qt).max()
    assert np.abs(rec.R - Rt).max() <= q_tol * np.abs(Rt).max()
    # well posed: PSD costs, P bounded (the issue measured P ~ 1e7 .. 3e14)
    for M in (rec.Q, rec.R, rec.P):
        assert np.linalg.eigvalsh(M).min() >= -1e-12
    assert np.linalg.cond(rec.P) < 1e3 and np.abs(rec.P).max() < 1e2
    js = rec.to_json()
    assert js["noise"] == rec.noise and js["residual_rms"] <= js["noise"] * 1.5
    assert js["mismatch_rms"] <= js["mismatch"] <= js["tolerance"]


def test_unclipped_noise_is_clipped_and_gross_violations_refused(seed_problem):
    X, U = _data(seed_problem, 60, 300, 0)
    Un = U + 2e-4 * np.random.default_rng(2).normal(size=U.shape)  # 1e-5 of the range, not clipped
    assert Un.max() > 10
    rec = recover(_model(seed_problem), X, Un)
    assert rec.clipped > 0 and rec.status == "reproduced"
    Ub = U.copy()
    Ub[4] = 10.5
    with pytest.raises(InputError, match="0.5 above the model's bound u_max = 10") as exc:
        recover(_model(seed_problem), X, Ub, noise=1e-4)
    assert "10.000" not in str(exc.value)  # the message states the value and the violation, not a contradiction


def test_duplicates_are_dropped_before_the_split(seed_problem):
    from lurie_cert.converse import _dedupe, _split

    X, U = _data(seed_problem, 60, 200, 0)
    Xd, Ud = np.r_[X, X[:50]], np.r_[U, U[:50]]
    Xc, Uc, dropped, groups = _dedupe(Xd, Ud)
    assert dropped == 50 and Xc.shape[0] == 200
    # the same state logged twice with different inputs stays on one side of the split
    Xg, Ug = np.r_[Xc, Xc[:30]], np.r_[Uc, Uc[:30] + 1e-3]
    _, _, _, g = _dedupe(Xg, Ug)
    tr, ho = _split(Xg.shape[0], 0.3, 0, g)
    train_states = {tuple(r) for r in Xg[tr]}
    assert not any(tuple(r) in train_states for r in Xg[ho])


def test_wide_data_do_not_stall(seed_problem):
    # [-200, 200]^2: most samples saturated, deep active sets (issue 10: stalled)
    X, U = _data(seed_problem, 200, 300, 0)
    rec = recover(_model(seed_problem), X, U)
    assert rec.status == "reproduced" and rec.mismatch < 1e-9
    Qt, _, Pt = _canonical_truth(seed_problem)
    assert np.abs(rec.Q - Qt).max() < 1e-5 * np.abs(Qt).max()
    assert np.abs(rec.P - Pt).max() < 1e-3 * np.abs(Pt).max()


def test_exact_double_integrator_is_recovered_with_exit_0(tmp_path, capsys):
    # Q = I, R = 0.1, P = DARE(Q, R), N = 10: P acts through 9 contracting
    # Riccati steps, below 1e-10 of the first moves (issue 10: "not identifiable")
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    B = np.array([[0.5], [1.0]])
    Q, R = np.eye(2), np.array([[0.1]])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    pr = MPCProblem.from_arrays(A, B, Q, R, N=10, P=P, u_min=[-1], u_max=[1])
    X, U = _data(pr, 10, 400, 0)
    (tmp_path / "di.toml").write_text("[system]\nA = [[1.0, 1.0], [0.0, 1.0]]\nB = [[0.5], [1.0]]\n"
                                      "[horizon]\nN = 10\n[constraints]\nu_min = [-1.0]\nu_max = [1.0]\n")
    np.savetxt(tmp_path / "di.csv", np.c_[X, U], delimiter=",", fmt="%.17g")
    code = main(["recover", "--model", str(tmp_path / "di.toml"), "--samples", str(tmp_path / "di.csv"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["status"] == "reproduced"
    # the true costs, scaled to trace(R) = 1 (the gauge is 1-dimensional but
    # Q = I is already the best-conditioned member)
    np.testing.assert_allclose(out["Q"], 10 * Q, atol=1e-6)
    np.testing.assert_allclose(out["R"], [[1.0]], atol=1e-12)
    np.testing.assert_allclose(out["P"], 10 * P, rtol=1e-4)
    assert out["prior_directions"] >= 1 and "prior" in out["reason"]


# -------------------------------------------------------------- no false success

def test_clipped_gain_that_is_not_lqr_optimal_is_not_reproduced():
    E = np.array([[-0.43508724, 0.06696073]])  # stabilising; no Q >= 0 makes it LQR-optimal
    assert np.abs(np.linalg.eigvals(SEED_A + SEED_B @ E)).max() < 0.95
    assert inverse_lqr(SEED_A, SEED_B, E).normalisation == "relaxed"
    X = np.random.default_rng(0).uniform(-60, 60, (200, 2))
    rec = recover((SEED_A, SEED_B, 10, {"u_min": [-10], "u_max": [10]}), X, np.clip(X @ E.T, -10, 10))
    assert rec.status == "not reproduced" and rec.mismatch > 0.1


def test_random_relu_network_is_not_reproduced():
    rng = np.random.default_rng(7)
    net = ReLUNetwork.from_arrays([rng.normal(size=(16, 2)) / 30, rng.normal(size=(16, 16)) / 4,
                                   3 * rng.normal(size=(1, 16))],
                                  [rng.normal(size=16), 0.3 * rng.normal(size=16), np.zeros(1)])
    model = (SEED_A, SEED_B, 10, {"u_min": [-10], "u_max": [10]})
    rec = recover_from_network(model, net, box=([-60, -60], [60, 60]), samples=200, held_out=100)
    assert rec.status == "not reproduced"


def test_mpc_with_a_shorter_horizon_is_not_reproduced():
    pr5 = MPCProblem.from_arrays(SEED_A, SEED_B, SEED_Q, SEED_R, N=5, P=SEED_P, u_min=[-10], u_max=[10])
    X, U = _data(pr5, 60, 300, 0)
    rec = recover((SEED_A, SEED_B, 10, {"u_min": [-10], "u_max": [10]}), X, U)
    assert rec.status == "not reproduced" and rec.mismatch > 1e-3


# -------------------------------------------------------------- fitted networks

def _train_mlp(pr, box, s, hidden, seed):
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor

    X, U = _data(pr, box, s, seed)
    mu, sd = X.mean(axis=0), X.std(axis=0)
    mlp = MLPRegressor(hidden_layer_sizes=hidden, activation="relu", alpha=0.0, batch_size=128,
                       learning_rate_init=3e-3, max_iter=300, tol=0.0, n_iter_no_change=1000,
                       random_state=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # a fixed budget of epochs
        mlp.fit((X - mu) / sd, U[:, 0] / 10)
    Ws = [W.T for W in mlp.coefs_]
    bs = list(mlp.intercepts_)
    bs[0] = bs[0] - Ws[0] @ (mu / sd)
    Ws[0] = Ws[0] / sd[None, :]
    Ws[-1], bs[-1] = 10 * Ws[-1], 10 * bs[-1]
    return Ws, bs


def test_fitted_mlp_recovers_costs_closer_to_the_mpc(seed_problem, tmp_path, capsys):
    import sklearn  # noqa: F401  (the 'converse' extra; the 'test' extra installs it, so missing fails)
    Ws, bs = _train_mlp(seed_problem, 60, 3000, (32, 32), 0)
    path = tmp_path / "mlp.npz"
    np.savez(path, **{f"W{k}": W for k, W in enumerate(Ws)}, **{f"b{k}": b for k, b in enumerate(bs)})
    code = main(["recover", "--model", "examples/converse_seed.toml", "--network", str(path),
                 "--state-box", "-60:60,-60:60", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1) and out["status"] in ("reproduced", "not reproduced")
    Q, R, P = (np.array(out[k]) for k in ("Q", "R", "P"))
    net = ReLUNetwork.from_arrays(Ws, bs)
    Xf, Uf = _data(seed_problem, 60, 1000, 5)
    u_net = np.clip(net(Xf), -10, 10)
    mlp_err = np.abs(u_net - Uf).max()
    u_rec = np.asarray(solve_exact(MPCProblem.from_arrays(SEED_A, SEED_B, Q, R, N=10, P=P, u_min=[-10],
                                                          u_max=[10]), Xf).u)[:, :1]
    assert np.abs(u_rec - u_net).max() <= mlp_err  # within the MLP's own error of the MLP
    assert np.abs(u_rec - Uf).max() < mlp_err  # closer to the true MPC than the MLP
    Qt, _, _ = _canonical_truth(seed_problem)
    assert np.all(np.sign(Q) == np.sign(Qt))
    assert np.linalg.cond(P) < 1e3


def test_network_outputs_beyond_the_bounds_are_clipped():
    # the clip network with its upper bound 1e-6 too high: 10.000001 is not refused
    Hm = SEED_R + SEED_B.T @ SEED_P @ SEED_B
    E = -np.linalg.solve(Hm, SEED_B.T @ SEED_P @ SEED_A)
    net = ReLUNetwork.from_arrays([np.vstack([E, E]), np.array([[1.0, -1.0]])],
                                  [np.array([10.0, -10.000001]), np.array([-10.0])])
    X = np.random.default_rng(0).uniform(-60, 60, (50, 2))
    assert net(X).max() > 10
    rec = recover_from_network((SEED_A, SEED_B, 1, {"u_min": [-10], "u_max": [10]}), net,
                               box=([-60, -60], [60, 60]), samples=200, held_out=100)
    assert rec.law.U.max() <= 10 and rec.mismatch < 1e-6


# -------------------------------------------------------------- one JSON object for every outcome

def test_cli_json_on_solver_failure(files, capsys, monkeypatch):
    from lurie_cert import converse
    from lurie_cert.errors import SolverFailure

    def boom(*args, **kwargs):
        raise SolverFailure("active-set polish failed")

    monkeypatch.setattr(converse, "recover", boom)
    code = main(["recover", "--model", str(files / "model.toml"), "--samples", str(files / "samples.csv"),
                 "--json"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert code == 1 and len(lines) == 1
    out = json.loads(lines[0])
    assert out["status"] == "solver_failure" and "polish" in out["reason"]


def test_cli_json_on_bad_input(files, capsys):
    code = main(["recover", "--model", str(files / "model.toml"), "--network", str(files / "relu.npz"),
                 "--json"])
    cap = capsys.readouterr()
    assert code == 2 and len(cap.err.strip().splitlines()) == 1
    out = json.loads(cap.out)
    assert out["status"] == "bad_input" and "--state-box" in out["reason"]


def test_cli_noise_option(files, capsys):
    code = main(["recover", "--model", str(files / "model.toml"), "--samples", str(files / "samples.csv"),
                 "--noise", "1e-3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["noise"] == 1e-3 and out["noise_source"] == "given"
    assert main(["recover", "--model", str(files / "model.toml"), "--samples", str(files / "samples.csv"),
                 "--noise", "-1"]) == 2
    assert "--noise -1" in capsys.readouterr().err


def test_inverse_lqr_refuses_an_inaccurate_solve(monkeypatch):
    # the package's one status policy (lurie_cert._sdp): optimal_inaccurate is a failure here too
    from lurie_cert import _sdp
    from lurie_cert.errors import SolverFailure

    real = _sdp._solve_once

    def inaccurate(problem, solver):
        real(problem, solver)
        return "optimal_inaccurate"

    a, b, q, r = 1.2, 0.7, 2.0, 0.5
    p = scipy.linalg.solve_discrete_are([[a]], [[b]], [[q]], [[r]])[0, 0]
    e = -b * p * a / (r + b * b * p)
    assert inverse_lqr([[a]], [[b]], [[e]]).family_dimension == 0  # solves with the real status
    monkeypatch.setattr(_sdp, "_solve_once", inaccurate)
    with pytest.raises(SolverFailure, match="optimal_inaccurate"):
        inverse_lqr([[a]], [[b]], [[e]])


def test_cli_recover_not_unique_exits_0_with_the_class(files, seed_problem, capsys, tmp_path):
    """Exact MPC data whose costs reproduce the law but are not unique (every sample saturated):
    exit 0, the status names the equivalence class and its dimension is reported."""
    X = np.random.default_rng(4).uniform(-60, 60, (2000, 2))
    U = np.asarray(solve_exact(seed_problem, X).u)[:, :1]
    keep = np.abs(np.abs(U[:, 0]) - 10) < 1e-9
    np.savetxt(tmp_path / "sat.csv", np.c_[X[keep][:200], U[keep][:200]], delimiter=",", fmt="%.17g")
    code = main(["recover", "--model", str(files / "model.toml"), "--samples", str(tmp_path / "sat.csv"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["status"] == "reproduced (equivalence class)"
    assert out["unique"] is False and out["equivalence_class_dimension"] >= 2
    assert out["mismatch"] <= 1e-9


def test_cli_recover_refuses_a_model_with_costs(files, capsys, tmp_path):
    (tmp_path / "with_cost.toml").write_text(MODEL_TOML + "[cost]\nQ = [[1.0, 0.0], [0.0, 1.0]]\nR = [[1.0]]\n")
    code = main(["recover", "--model", str(tmp_path / "with_cost.toml"), "--samples", str(files / "samples.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "gives costs (Q, R)" in err[0] and "[cost]" in err[0]
