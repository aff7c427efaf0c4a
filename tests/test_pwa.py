"""PWA extraction: from an MPC, from samples, from networks (ours, ReLU npz/ONNX)."""

import numpy as np
import pytest

from lurie_cert import MPCProblem, condense, implicit_network, solve_exact
from lurie_cert.errors import InputError
from lurie_cert.pwa import (ReLUNetwork, detect_saturation, enumerate_active_sets, load_relu_network,
                            network_fixed_point, plot_partition, pwa_from_mpc, pwa_from_network,
                            pwa_from_relu, pwa_from_samples)

A = np.array([[4 / 3, -2 / 3], [1.0, 0.0]])
B = np.array([[0.0], [1.0]])
Q = np.array([[1.0, -2 / 3], [-2 / 3, 1.5]])
R = np.array([[1.0]])
P = np.array([[7.1667, -4.2222], [-4.2222, 4.6852]])


@pytest.fixture(scope="module")
def seed():
    pr = MPCProblem.from_arrays(A, B, Q, R, N=10, P=P, u_min=[-10], u_max=[10])
    X = np.random.default_rng(0).uniform(-60, 60, (300, 2))
    U = np.asarray(solve_exact(pr, X).u)[:, :1]
    return pr, X, U


def test_mpc_pieces_are_exact_kkt_laws(seed):
    pr, X, U = seed
    law = pwa_from_mpc(pr, X)
    qp = condense(pr)
    E = -np.linalg.solve(qp.H, qp.F)[:1]
    i = law.interior()
    assert i is not None
    np.testing.assert_allclose(law.pieces[i].E, E, atol=1e-12)
    sat = [p for p in law.pieces if p.kind == "saturated"]
    assert sorted(float(p.e[0]) for p in sat) == pytest.approx([-10.0, 10.0], abs=1e-12)
    # every sample is reproduced by its own piece
    assert np.abs(law.predict() - U).max() < 1e-12
    assert law.unassigned == 0


def test_sample_fit_finds_the_same_pieces(seed):
    pr, X, U = seed
    law = pwa_from_samples(X, U, u_min=[-10], u_max=[10])
    exact = pwa_from_mpc(pr, X)
    E = exact.pieces[exact.interior()].E
    np.testing.assert_allclose(law.pieces[law.interior()].E, E, atol=1e-9)
    assert law.kinds()["saturated"] == 2
    assert law.fitting_residuals().max() < 1e-12
    # every fitted piece is one of the exact ones
    for p in law.pieces:
        assert any(np.abs(p.E - q.E).max() < 1e-8 and np.abs(p.e - q.e).max() < 1e-7 for q in exact.pieces)
    ok = law.labels >= 0
    assert np.abs(law.predict()[ok] - U[ok]).max() < 1e-10


def test_detect_saturation_counts_the_extremes(seed):
    _, _, U = seed
    found = {(j, side): (val, cnt) for j, val, cnt, side in detect_saturation(U)}
    assert found[(0, 1)][0] == pytest.approx(10.0, abs=1e-12)
    assert found[(0, -1)][0] == pytest.approx(-10.0, abs=1e-12)
    assert found[(0, 1)][1] == int(np.sum(np.abs(U - 10.0) < 1e-11))
    assert detect_saturation(np.linspace(-1, 1, 50)[:, None]) == []


def test_enumeration_contains_every_active_set_met():
    pr = MPCProblem.from_arrays(A, B, Q, R, N=2, P=P, u_min=[-10], u_max=[10])
    sets = enumerate_active_sets(pr, [-60, -60], [60, 60])
    found = {s for s, _ in sets}
    law = pwa_from_mpc(pr, np.random.default_rng(1).uniform(-60, 60, (400, 2)))
    met = {a for p in law.pieces for a in p.active_sets}
    assert met <= found
    # each centre really has that active set
    for act, xc in sets:
        lam = np.asarray(solve_exact(pr, xc[None, :]).lam)[0]
        assert tuple(np.flatnonzero(lam > 1e-9).tolist()) == act


def test_network_fixed_point_is_the_mpc_law(seed):
    pr, X, U = seed
    net = implicit_network(pr)
    Uf, _ = network_fixed_point(net, X)
    assert np.abs(Uf[:, :1] - U).max() < 1e-10
    law = pwa_from_network(net, X, u_min=[-10], u_max=[10])
    exact = pwa_from_mpc(pr, X)
    assert len(law.pieces) == len(exact.pieces)
    np.testing.assert_allclose(law.pieces[law.interior()].E, exact.pieces[exact.interior()].E, atol=1e-10)


def test_unrolled_local_law_matches_finite_differences(seed):
    pr, X, _ = seed
    net = implicit_network(pr)
    law = pwa_from_network(net, X[:40], depth=30, gain=0.0)
    # away from pattern changes the unrolled map is affine: check a small step
    from lurie_cert.network import unroll
    from lurie_cert.pwa import _unrolled_local_law

    U, J, _ = _unrolled_local_law(net, X[:40], 30, 0.0)
    h = 1e-6
    for k in range(2):
        Xp = X[:40].copy()
        Xp[:, k] += h
        fd = (unroll(net, Xp, depth=30).u - unroll(net, X[:40], depth=30).u) / h
        good = np.abs(fd - J[:, :, k]).max(axis=1) < 1e-5
        assert good.mean() > 0.9
    assert len(law.pieces) >= 3


def _clip_relu(E, lo, hi):
    """u = clip(E x, lo, hi) = relu(Ex - lo) - relu(Ex - hi) + lo: exact for one-step MPC."""
    W0 = np.vstack([E, E])
    b0 = np.array([-lo, -hi])
    W1 = np.array([[1.0, -1.0]])
    b1 = np.array([lo])
    return W0, b0, W1, b1


def test_relu_network_pieces_are_exact(tmp_path):
    E = np.array([[0.3, -0.5]])
    W0, b0, W1, b1 = _clip_relu(E, -1.0, 1.0)
    path = tmp_path / "clip.npz"
    np.savez(path, W0=W0, b0=b0, W1=W1, b1=b1)
    net = load_relu_network(path)
    X = np.random.default_rng(0).uniform(-5, 5, (200, 2))
    np.testing.assert_allclose(net(X)[:, 0], np.clip(X @ E[0], -1, 1), atol=1e-14)
    law = pwa_from_relu(net, X, m=1, u_min=[-1], u_max=[1])
    assert law.kinds() == {"interior": 1, "affine": 0, "saturated": 2, "partly saturated": 0}
    np.testing.assert_allclose(law.pieces[law.interior()].E, E, atol=1e-14)


def _onnx_clip(path, E, lo, hi):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    W0, b0, W1, b1 = _clip_relu(E, lo, hi)
    inits = [numpy_helper.from_array(W0.T.astype(np.float64), "W0t"),
             numpy_helper.from_array(b0.astype(np.float64), "b0"),
             numpy_helper.from_array(W1.astype(np.float64), "W1"),
             numpy_helper.from_array(b1.astype(np.float64), "b1")]
    nodes = [helper.make_node("MatMul", ["x", "W0t"], ["h0"]),
             helper.make_node("Add", ["h0", "b0"], ["h1"]),
             helper.make_node("Relu", ["h1"], ["h2"]),
             helper.make_node("Gemm", ["h2", "W1", "b1"], ["u"], transB=1)]
    graph = helper.make_graph(nodes, "clip",
                              [helper.make_tensor_value_info("x", TensorProto.DOUBLE, [None, 2])],
                              [helper.make_tensor_value_info("u", TensorProto.DOUBLE, [None, 1])], inits)
    onnx.save(helper.make_model(graph), str(path))


def test_onnx_equals_npz(tmp_path):
    E = np.array([[0.3, -0.5]])
    _onnx_clip(tmp_path / "clip.onnx", E, -1.0, 1.0)
    net = load_relu_network(tmp_path / "clip.onnx")
    X = np.random.default_rng(2).uniform(-5, 5, (100, 2))
    np.testing.assert_allclose(net(X)[:, 0], np.clip(X @ E[0], -1, 1), atol=1e-14)


def test_onnx_unsupported_operator_is_named(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Sigmoid", ["x"], ["u"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.DOUBLE, [None, 2])],
                              [helper.make_tensor_value_info("u", TensorProto.DOUBLE, [None, 2])])
    onnx.save(helper.make_model(graph), str(tmp_path / "s.onnx"))
    with pytest.raises(InputError, match="Sigmoid"):
        load_relu_network(tmp_path / "s.onnx")


def test_relu_shapes_must_chain():
    with pytest.raises(InputError, match="chain"):
        ReLUNetwork.from_arrays([np.ones((3, 2)), np.ones((1, 4))], [np.ones(3), np.ones(1)])


def test_partition_plot_is_written(seed, tmp_path):
    _, X, U = seed
    law = pwa_from_samples(X, U, u_min=[-10], u_max=[10])
    out = plot_partition(law, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10000
    assert out == tmp_path / "p.png"


def test_noisy_sample_fit_follows_the_noise(seed):
    from lurie_cert.pwa import estimate_noise, pwa_with_noise

    pr, X, U = seed
    sigma = 2e-3
    Un = np.clip(U + sigma * 20 * np.random.default_rng(3).normal(size=U.shape), -10, 10)
    # the exact tolerance (1e-7) fits no piece to noisy data; the noise level does
    exact = pwa_from_samples(X, Un, u_min=[-10], u_max=[10])
    assert exact.interior() is None
    law = pwa_from_samples(X, Un, u_min=[-10], u_max=[10], noise=sigma)
    E = pwa_from_mpc(pr, X).pieces[0].E
    np.testing.assert_allclose(law.pieces[law.interior()].E, E, atol=20 * sigma)
    assert 0.7 * sigma < law.pooled_residual() < 1.3 * sigma
    # exact data are recognised as exact, noisy ones estimated
    assert pwa_with_noise(X, U, u_min=[-10], u_max=[10])[1] < 1e-12
    assert 0.7 * sigma < estimate_noise(X, Un, u_min=[-10], u_max=[10]) < 1.4 * sigma
