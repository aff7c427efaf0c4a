"""Tests of lurie_cert.lurie: validation, constructors, evaluation."""

import math

import numpy as np
import pytest

from lurie_cert.errors import DimensionError, InputError
from lurie_cert.lurie import LurieSystem


def test_shapes_are_validated_and_named():
    with pytest.raises(DimensionError, match="B"):
        LurieSystem(np.eye(2), np.ones((3, 1)), np.ones((1, 2)))
    with pytest.raises(DimensionError, match="C"):
        LurieSystem(np.eye(2), np.ones((2, 1)), np.ones((2, 2)))
    with pytest.raises(DimensionError, match="A"):
        LurieSystem(np.ones((2, 3)), np.ones((2, 1)), np.ones((1, 2)))
    with pytest.raises(DimensionError, match="D"):
        LurieSystem(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), np.eye(2))


def test_non_finite_and_slope_are_refused():
    with pytest.raises(InputError, match="A"):
        LurieSystem([[np.nan]], [[1.0]], [[1.0]])
    with pytest.raises(InputError, match="slope"):
        LurieSystem([[0.5]], [[1.0]], [[1.0]], slope=(1.0, 1.0))
    with pytest.raises(InputError, match="slope"):
        LurieSystem([[0.5]], [[1.0]], [[1.0]], slope=(0.0, math.inf))


def test_ill_posed_feedthrough_is_refused():
    # y = x + 2 phi(y) with slope 1/2 available: 1 - d s = 0, no unique solution.
    with pytest.raises(InputError, match="D"):
        LurieSystem([[0.5]], [[1.0]], [[1.0]], [[2.0]], slope=(0.0, 1.0))
    # Accepted: contraction after the loop transformation, and lower triangular.
    LurieSystem([[0.5]], [[1.0]], [[1.0]], [[0.4]], slope=(0.0, 1.0))
    LurieSystem(np.eye(2) * 0.5, np.eye(2), np.eye(2), [[0.0, 0.0], [5.0, 0.0]])


def test_output_solves_the_implicit_equation():
    rng = np.random.default_rng(1)
    D = 0.3 * rng.normal(size=(3, 3))
    sys_ = LurieSystem(0.5 * np.eye(3), np.eye(3), rng.normal(size=(3, 3)), D, slope=(-0.5, 1.0))

    def phi(y):
        return np.where(y > 0, 1.0 * y, -0.5 * y)

    x = rng.normal(size=3)
    y, u = sys_.output(x, phi)
    assert np.allclose(y, sys_.C @ x + sys_.D @ u, atol=1e-10)
    assert np.allclose(u, phi(y))
    # Lower-triangular D is evaluated channel by channel.
    tri = LurieSystem(0.5 * np.eye(2), np.eye(2), np.eye(2), [[0.0, 0.0], [5.0, 0.0]])
    y, u = tri.output(np.array([1.0, -1.0]), np.tanh)
    assert np.allclose(y, np.array([1.0, -1.0]) + tri.D @ u)


def test_arrays_read_only_and_frozen():
    s = LurieSystem.gradient_descent(1.0, 4.0)
    with pytest.raises(ValueError):
        s.A[0, 0] = 2.0
    with pytest.raises(AttributeError):
        s.slope = (0, 2)


def test_network_error_structure():
    rng = np.random.default_rng(0)
    D = rng.normal(size=(3, 3))
    K = 0.1 * rng.normal(size=(3, 3))
    s = LurieSystem.from_network_error(K, D)
    assert np.allclose(s.A, K)
    assert np.allclose(s.B, (np.eye(3) - K) @ D)
    assert np.allclose(s.C, np.eye(3))
    assert not s.has_feedthrough and s.slope == (0.0, 1.0)
    # Scalar K means K I.
    s0 = LurieSystem.from_network_error(0.0, D)
    assert np.allclose(s0.A, 0) and np.allclose(s0.B, D)


def test_method_tunings_match_lessard_et_al():
    m, L = 1.0, 16.0
    kappa = L / m
    hb = LurieSystem.heavy_ball(m, L)
    alpha = 4 / (math.sqrt(L) + math.sqrt(m)) ** 2
    beta = ((math.sqrt(kappa) - 1) / (math.sqrt(kappa) + 1)) ** 2
    assert np.allclose(hb.A, [[1 + beta, -beta], [1, 0]])
    assert np.allclose(hb.B, [[-alpha], [0]])
    assert np.allclose(hb.C, [[1, 0]])
    nes = LurieSystem.nesterov(m, L)
    b = (math.sqrt(kappa) - 1) / (math.sqrt(kappa) + 1)
    assert np.allclose(nes.B, [[-1 / L], [0]])
    assert np.allclose(nes.C, [[1 + b, -b]])
    # On quadratics (phi(y) = s y, s in [m, L]) the tuned heavy ball converges
    # at (sqrt(kappa) - 1)/(sqrt(kappa) + 1) for every curvature s.
    target = (math.sqrt(kappa) - 1) / (math.sqrt(kappa) + 1)
    for s in np.linspace(m, L, 7):
        r = np.max(np.abs(np.linalg.eigvals(hb.gain_system([s]))))
        assert r == pytest.approx(target, abs=1e-6)
    gd = LurieSystem.gradient_descent(m, L)
    assert gd.B[0, 0] == pytest.approx(-2 / (L + m))
    with pytest.raises(InputError, match="m"):
        LurieSystem.nesterov(0.0, 1.0)


def test_from_toml_table():
    s = LurieSystem.from_toml_table({"A": [[0.5]], "B": [[1.0]], "C": [[1.0]], "slope": [0, 2]})
    assert s.slope == (0.0, 2.0) and s.n_channels == 1
    with pytest.raises(InputError, match="unknown"):
        LurieSystem.from_toml_table({"A": [[0.5]], "B": [[1.0]], "C": [[1.0]], "Slope": [0, 1]})
    with pytest.raises(InputError, match="C"):
        LurieSystem.from_toml_table({"A": [[0.5]], "B": [[1.0]]})
    back = LurieSystem.from_toml_table(s.to_json())
    assert np.allclose(back.A, s.A) and back.slope == s.slope


def test_simulate_matches_step():
    s = LurieSystem.heavy_ball(1.0, 4.0)
    traj = s.simulate([1.0, 0.5], np.tanh, 5)
    x = np.array([1.0, 0.5])
    for k in range(5):
        x = s.step(x, np.tanh)
    assert np.allclose(traj[-1], x)
    assert traj.shape == (6, 2)


def test_shape_errors_use_the_one_message_style():
    # lurie_cert._util.check_shape is the one shape check (mpc.py uses it too).
    from lurie_cert.errors import DimensionError

    with pytest.raises(DimensionError, match=r"C must have shape \(1, 2\), found \(2, 2\)"):
        LurieSystem(np.eye(2), [[1.0], [0.0]], np.eye(2))
    with pytest.raises(DimensionError, match=r"D must have shape \(1, 1\), found \(1, 2\)"):
        LurieSystem(np.eye(2), [[1.0], [0.0]], [[1.0, 0.0]], [[0.5, 0.1]])
