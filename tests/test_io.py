"""Every input form gives the same QP (lurie_cert.io, MPCProblem.from_*)."""

import os

import numpy as np
import pytest
import scipy.io
import scipy.linalg

from conftest import PAPER_TOML, toml_value, write_toml
from lurie_cert.errors import DimensionError, InputError
from lurie_cert.io import load_matrix, load_problem, load_states, save_array
from lurie_cert.mpc import QP, MPCProblem, condense

A = np.array([[4 / 3, -2 / 3], [1.0, 0.0]])
B = np.array([[0.0], [1.0]])
Q = np.array([[1.0, -2 / 3], [-2 / 3, 1.5]])
R = np.array([[1.0]])
P = np.array([[7.1667, -4.2222], [-4.2222, 4.6852]])
N = 10
BOUNDS = dict(u_min=[-10.0], u_max=[10.0])


def _assert_same_qp(a, b, rtol=0.0):
    for name in ("H", "F", "G", "S_u", "w"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=rtol, atol=0, err_msg=name)
    assert a.m == b.m


@pytest.fixture
def reference_qp():
    return condense(MPCProblem.from_arrays(A, B, Q, R, N=N, P=P, **BOUNDS))


def test_seed_toml_is_the_paper_problem(reference_qp):
    _assert_same_qp(condense(load_problem(PAPER_TOML)), reference_qp, rtol=1e-15)


def test_toml_problem_file(tmp_path, reference_qp):
    path = write_toml(tmp_path / "p.toml", {"system": dict(A=A, B=B), "cost": dict(Q=Q, R=R, P=P),
                                            "horizon": dict(N=N), "constraints": BOUNDS})
    _assert_same_qp(condense(load_problem(path)), reference_qp)


def test_raw_qp_toml(tmp_path, reference_qp):
    qp = reference_qp
    path = write_toml(tmp_path / "qp.toml", {"qp": dict(H=qp.H, F=qp.F, G=qp.G, S_u=qp.S_u, w=qp.w, m=1)})
    loaded = load_problem(path)
    assert isinstance(loaded, QP)
    _assert_same_qp(loaded, qp)
    # without m, the whole sequence is one "stage"
    path2 = write_toml(tmp_path / "qp2.toml", {"qp": dict(H=qp.H, F=qp.F, G=qp.G, S_u=qp.S_u, w=qp.w)})
    assert load_problem(path2).m == qp.nu


def test_npz_problem_and_raw_qp(tmp_path, reference_qp):
    path = tmp_path / "p.npz"
    np.savez(path, A=A, B=B, Q=Q, R=R, P=P, N=N, u_min=np.array([-10.0]), u_max=np.array([10.0]))
    _assert_same_qp(condense(load_problem(path)), reference_qp)
    qp = reference_qp
    path2 = tmp_path / "qp.npz"
    np.savez(path2, H=qp.H, F=qp.F, G=qp.G, S_u=qp.S_u, w=qp.w, m=1)
    _assert_same_qp(load_problem(path2), qp)


def test_mat_problem_and_raw_qp(tmp_path, reference_qp):
    path = tmp_path / "p.mat"
    scipy.io.savemat(path, dict(A=A, B=B, Q=Q, R=R, P=P, N=float(N), u_min=-10.0, u_max=10.0))
    _assert_same_qp(condense(load_problem(path)), reference_qp)
    qp = reference_qp
    path2 = tmp_path / "qp.mat"
    scipy.io.savemat(path2, dict(H=qp.H, F=qp.F, G=qp.G, S_u=qp.S_u, w=qp.w, m=1))
    _assert_same_qp(load_problem(path2), qp)


def test_statespace_discrete(reference_qp):
    import control

    sys = control.ss(A, B, np.eye(2), np.zeros((2, 1)), dt=0.1)
    p = MPCProblem.from_statespace(sys, Q, R, N=N, P=P, **BOUNDS)
    _assert_same_qp(condense(p), reference_qp)
    sys_true = control.ss(A, B, np.eye(2), np.zeros((2, 1)), dt=True)
    _assert_same_qp(condense(MPCProblem.from_statespace(sys_true, Q, R, N=N, P=P, **BOUNDS)), reference_qp)


def test_statespace_continuous_is_refused_or_discretised_on_request():
    import control
    import scipy.linalg

    sys = control.ss(A, B, np.eye(2), np.zeros((2, 1)))
    with pytest.raises(InputError, match="continuous"):
        MPCProblem.from_statespace(sys, Q, R, N=N)
    # zero-order hold by request: the exponential of [[A, B], [0, 0]] dt
    p = MPCProblem.from_statespace(sys, Q, R, N=N, P=P, dt=0.1, **BOUNDS)
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * 0.1)
    np.testing.assert_allclose(p.A, E[:2, :2], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(p.B, E[:2, 2:], rtol=1e-12, atol=1e-14)
    tustin = MPCProblem.from_statespace(sys, Q, R, N=N, P=P, dt=0.1, method="tustin", **BOUNDS)
    assert not np.allclose(tustin.A, p.A, rtol=0, atol=1e-12)  # the method named is the one used
    with pytest.raises(InputError, match="method"):
        MPCProblem.from_statespace(sys, Q, R, N=N, P=P, dt=0.1, method="nonsense")
    with pytest.raises(InputError, match="dt"):
        MPCProblem.from_statespace(sys, Q, R, N=N, P=P, dt=-1.0)


def test_transfer_function_is_converted():
    import control

    G = control.tf([1.0], [1.0, -0.5], dt=0.1)  # x+ = 0.5 x + u
    p = MPCProblem.from_statespace(G, [[1.0]], [[1.0]], N=3, u_min=-1, u_max=1)
    ss = control.tf2ss(G)
    np.testing.assert_allclose(p.A, ss.A)
    np.testing.assert_allclose(np.linalg.eigvals(p.A), [0.5])
    with pytest.raises(InputError, match="StateSpace or TransferFunction"):
        MPCProblem.from_statespace(np.eye(2), Q, R, N=N)


def test_infinite_bounds_per_component(tmp_path):
    A3 = 0.9 * np.eye(3)
    B3 = np.eye(3)[:, :2]
    ref = condense(MPCProblem.from_arrays(A3, B3, np.eye(3), np.eye(2), N=3,
                                          u_min=[-1.0, -np.inf], u_max=[np.inf, 2.0],
                                          x_min=[-np.inf, -3.0, -np.inf], x_max=[4.0, np.inf, 5.0]))
    # native TOML inf and quoted "inf" strings are both accepted
    text = f"""
[system]
A = {toml_value(A3)}
B = {toml_value(B3)}
[cost]
Q = {toml_value(np.eye(3))}
R = {toml_value(np.eye(2))}
[horizon]
N = 3
[constraints]
u_min = [-1.0, -inf]
u_max = ["inf", 2.0]
x_min = ["-inf", -3.0, -inf]
x_max = [4.0, inf, 5.0]
"""
    path = tmp_path / "inf.toml"
    path.write_text(text)
    got = condense(load_problem(path))
    _assert_same_qp(got, ref)
    assert got.G.shape[0] == 3 * (2 + 3)
    assert np.all(np.isfinite(got.w))


def test_P_omitted_means_dare(tmp_path):
    path = write_toml(tmp_path / "p.toml", {"system": dict(A=A, B=B), "cost": dict(Q=Q, R=R),
                                            "horizon": dict(N=N), "constraints": BOUNDS})
    p = load_problem(path)
    np.testing.assert_allclose(p.P, scipy.linalg.solve_discrete_are(A, B, Q, R), rtol=1e-12)
    res = A.T @ p.P @ A - p.P - A.T @ p.P @ B @ np.linalg.solve(R + B.T @ p.P @ B, B.T @ p.P @ A) + Q
    assert np.abs(res).max() < 1e-9


def test_scalar_and_vector_forms(tmp_path):
    """B as a flat list is one input column; R and bounds may be scalars; N may be 10.0 in .npz."""
    path = tmp_path / "p.toml"
    path.write_text("[system]\nA = [[1.0, 0.1], [0.0, 1.0]]\nB = [0.0, 1.0]\n[cost]\nQ = [[1.0, 0.0], [0.0, 1.0]]\n"
                    "R = 2.0\n[horizon]\nN = 4\n[constraints]\nu_min = -1.0\nu_max = 1.0\n")
    p = load_problem(path)
    assert p.B.shape == (2, 1) and p.R.shape == (1, 1) and p.N == 4
    np.testing.assert_array_equal(p.u_max, [1.0])
    npz = tmp_path / "p.npz"
    np.savez(npz, A=p.A, B=p.B, Q=p.Q, R=p.R, N=4.0, u_min=-1.0, u_max=1.0)
    _assert_same_qp(condense(load_problem(npz)), condense(p))


# --------------------------------------------------------------------------
# refusals at the io layer (the CLI tests check the messages end to end)
# --------------------------------------------------------------------------

def _good_tables():
    return {"system": dict(A=A, B=B), "cost": dict(Q=Q, R=R), "horizon": dict(N=N)}


@pytest.mark.parametrize("text,needle", [
    ("[system]\nA = [[1.0]]\nB = [[1.0]]\n[cost]\nQ = [[1.0]]\nR = [[1.0]]\n[horizon]\nN = 3\n[extra]\nz = 1\n",
     "unknown table [extra]"),
    ("[system]\nA = [[1.0]]\nB = [[1.0]]\n[cost]\nQ = [[1.0]]\nR = [[1.0]]\nA = [[2.0]]\n[horizon]\nN = 3\n",
     "A is given twice"),
    ("[system]\nA = [[1.0]]\nB = [[1.0]]\n[cost]\nQ = [[1.0]]\n[horizon]\nN = 3\n", "missing R"),
    ("[system]\nA = [[1.0]]\nB = [[1.0]]\n[cost]\nQ = [[1.0]]\nR = [[1.0]]\nS = [[1.0]]\n[horizon]\nN = 3\n",
     "unknown entries S"),
    ("[system]\nA = [[1.0]]\nB = [[1.0]]\n[qp]\nH = [[1.0]]\nF = [[1.0]]\nG = [[1.0]]\nS_u = [[0.0]]\nw = [1.0]\n",
     "not both"),
    ("[qp]\nH = [[1.0]]\nF = [[1.0]]\nG = [[1.0]]\n", "raw QP is missing S_u, w"),
    ("[system]\nA = [[1.0]]\nB = [[1.0]]\n[cost]\nQ = [[1.0]]\nR = [[1.0]]\n[horizon]\nN = \"ten\"\n",
     "N must be an integer"),
    ("[system]\nA = [[1.0]]\nB = [[1.0]]\n[cost]\nQ = [[1.0]]\nR = [[1.0]]\n[horizon]\nN = [3, 4]\n",
     "N must be a single integer"),
    ("[lurie]\nA = [[0.5]]\n", "Lurie-system file"),
])
def test_bad_tables_are_refused(tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_problem(path)
    assert needle in str(info.value)


def test_pickles_are_never_loaded(tmp_path):
    npz = tmp_path / "obj.npz"
    np.savez(npz, A=np.array([A, "x"], dtype=object), B=B, Q=Q, R=R, N=N)
    with pytest.raises(InputError, match="pickled objects are never loaded"):
        load_problem(npz)
    npy = tmp_path / "obj.npy"
    np.save(npy, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickled objects are never loaded"):
        load_matrix(npy)


@pytest.mark.parametrize("name,content,needle", [
    ("r.npz", os.urandom(256), "not a zip archive"),
    ("r.mat", os.urandom(256), "malformed .mat"),
    ("r.toml", b"\xff\xfe\x00garbage", "not a text TOML"),
    ("r.npy", os.urandom(256), "r.npy"),
    ("p.json", b"{}", "unknown file type"),
])
def test_corrupt_files_are_refused(tmp_path, name, content, needle):
    path = tmp_path / name
    path.write_bytes(content)
    loader = load_matrix if name.endswith(".npy") else load_problem
    with pytest.raises(InputError) as info:
        loader(path)
    assert needle in str(info.value)


def test_npy_renamed_npz_is_refused(tmp_path):
    path = tmp_path / "a.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.eye(2))
    with pytest.raises(InputError, match="not a zip archive"):
        load_problem(path)


def test_missing_and_directory(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_problem(tmp_path / "nope.toml")
    with pytest.raises(InputError, match="is a directory"):
        load_problem(tmp_path)
    with pytest.raises(InputError, match="no such file"):
        load_states(tmp_path / "nope.csv", 2)


# --------------------------------------------------------------------------
# states and arrays
# --------------------------------------------------------------------------

def test_load_states_forms(tmp_path):
    X = np.array([[-200.0, -200.0], [50.0, -20.0], [0.1, 1e-300]])
    csv = tmp_path / "x.csv"
    csv.write_text("\n".join(",".join(repr(float(v)) for v in row) for row in X) + "\n\n")
    np.testing.assert_array_equal(load_states(csv, 2), X)
    npy = tmp_path / "x.npy"
    np.save(npy, X)
    np.testing.assert_array_equal(load_states(npy, 2), X)
    one = tmp_path / "one.npy"
    np.save(one, X[0])
    np.testing.assert_array_equal(load_states(one, 2), X[:1])
    col = tmp_path / "col.npy"
    np.save(col, np.array([1.0, 2.0, 3.0]))
    assert load_states(col, 1).shape == (3, 1)
    ints = tmp_path / "int.npy"
    np.save(ints, np.array([[1, 2]]))
    assert load_states(ints, 2).dtype == float


@pytest.mark.parametrize("text,exc,needle", [
    ("1,2,3\n", DimensionError, "must have 2 columns"),
    ("1,2\n3\n", InputError, "different numbers of columns"),
    ("1,nan\n", InputError, "state 0 (numbered from 0) is not finite"),
    ("1,2\n1,inf\n", InputError, "state 1 (numbered from 0) is not finite"),
    ("1,abc\n", InputError, "non-numeric"),
    ("\n\n", InputError, "empty"),
])
def test_bad_states_are_refused(tmp_path, text, exc, needle):
    path = tmp_path / "x.csv"
    path.write_text(text)
    with pytest.raises(exc) as info:
        load_states(path, 2)
    assert needle in str(info.value)


def test_save_array_round_trip_and_atomic(tmp_path):
    U = np.array([[1.0 / 3.0], [-1e-17], [10.0]])
    for name in ("u.npy", "u.csv"):
        path = tmp_path / name
        save_array(path, U)
        np.testing.assert_array_equal(load_matrix(path), U)
    with pytest.raises(InputError, match="must end in .npy or .csv"):
        save_array(tmp_path / "u.txt", U)
    assert not (tmp_path / "u.txt").exists()
    with pytest.raises(InputError, match="does not exist"):
        save_array(tmp_path / "missing" / "u.npy", U)
    # nothing but the two outputs was left behind (no temporary files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["u.csv", "u.npy"]
