"""The CLI core: ``condense`` and ``evaluate``, good and bad input.

Bad input must give exit code 2, exactly one line on stderr that names
the offending item, no traceback, and no output file.
"""

import json
import os

import numpy as np
import pytest

from conftest import PAPER_TOML, problem_tables, random_problem, write_toml
from lurie_cert.cli import main
from lurie_cert.exact import solve_exact
from lurie_cert.io import load_problem
from lurie_cert.mpc import condense
from lurie_cert.network import implicit_network, unroll

A = [[4 / 3, -2 / 3], [1.0, 0.0]]
B = [[0.0], [1.0]]
Q = [[1.0, -2 / 3], [-2 / 3, 1.5]]
R = [[1.0]]
STATES = np.array([[-200.0, -200.0], [50.0, -20.0], [1.0, 2.0]])


def _tables(**changes):
    """The seed problem as TOML tables, with entries replaced (None deletes)."""
    t = {"system": dict(A=A, B=B), "cost": dict(Q=Q, R=R), "horizon": dict(N=10),
         "constraints": dict(u_min=[-10.0], u_max=[10.0])}
    for key, value in changes.items():
        for table in t.values():
            if key in table:
                if value is None:
                    del table[key]
                else:
                    table[key] = value
                break
        else:
            t["constraints"][key] = value
    return t


def _run(capsys, argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _assert_bad_input(capsys, argv, needle, output=None):
    code, out, err = _run(capsys, argv)
    assert code == 2, (code, out, err)
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert err.startswith("lurie-cert: error: ")
    assert needle in err, err
    if output is not None:
        assert not os.path.exists(output)
    return err


@pytest.fixture
def states_csv(tmp_path):
    path = tmp_path / "x.csv"
    np.savetxt(path, STATES, delimiter=",")
    return path


# --------------------------------------------------------------------------
# bad problem files (through evaluate --output, and condense)
# --------------------------------------------------------------------------

BAD_TOML = {
    "malformed": ("[system\nA = [[1.0]]\n", "malformed TOML"),
    "non-numeric": ("[system]\nA = [[1.0, \"x\"], [1.0, 0.0]]\nB = [[0.0], [1.0]]\n[cost]\n"
                    "Q = [[1.0, 0.0], [0.0, 1.0]]\nR = [[1.0]]\n[horizon]\nN = 3\n", "A must be numeric"),
    "nan": ("[system]\nA = [[nan, 0.0], [1.0, 0.0]]\nB = [[0.0], [1.0]]\n[cost]\nQ = [[1.0, 0.0], [0.0, 1.0]]\n"
            "R = [[1.0]]\n[horizon]\nN = 3\n", "A contains NaN"),
    "inf": ("[system]\nA = [[1.0, 0.0], [1.0, 0.0]]\nB = [[0.0], [inf]]\n[cost]\nQ = [[1.0, 0.0], [0.0, 1.0]]\n"
            "R = [[1.0]]\n[horizon]\nN = 3\n", "B contains inf"),
    "A not square": (_tables(A=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), "A must be square"),
    "B wrong rows": (_tables(B=[[0.0], [1.0], [1.0]]), "B must have 2 rows"),
    "Q not PSD": (_tables(Q=[[1.0, 0.0], [0.0, -0.5]]), "Q must be positive semidefinite"),
    "Q not symmetric": (_tables(Q=[[1.0, 0.5], [0.0, 1.0]]), "Q must be symmetric"),
    "R not PD": (_tables(R=[[0.0]]), "R must be positive definite"),
    "u_min > u_max": (_tables(u_min=[5.0], u_max=[1.0]), "u_min[0] = 5 > u_max[0] = 1"),
    "N < 1": (_tables(N=0), "N must be at least 1"),
    "N = 2.5": (_tables(N=2.5), "N must be an integer"),
    "missing B": (_tables(B=None), "missing B"),
    "raw H not PD": ({"qp": dict(H=[[1.0, 0.0], [0.0, -1.0]], F=[[1.0, 0.0], [0.0, 1.0]], G=[[1.0, 0.0]],
                                 S_u=[[0.0, 0.0]], w=[1.0])}, "H must be positive definite"),
    "raw H not square": ({"qp": dict(H=[[1.0, 0.0]], F=[[1.0, 0.0], [0.0, 1.0]], G=[[1.0, 0.0]],
                                     S_u=[[0.0, 0.0]], w=[1.0])}, "H must be square"),
}


def _write_bad(tmp_path, spec):
    path = tmp_path / "bad.toml"
    if isinstance(spec, str):
        path.write_text(spec)
    else:
        write_toml(path, spec)
    return path


@pytest.mark.parametrize("case", sorted(BAD_TOML))
def test_bad_problem_file(capsys, tmp_path, states_csv, case):
    spec, needle = BAD_TOML[case]
    path = _write_bad(tmp_path, spec)
    out = tmp_path / "U.npy"
    _assert_bad_input(capsys, ["evaluate", path, "--states", states_csv, "--exact", "--output", out], needle, out)
    _assert_bad_input(capsys, ["condense", path, "--json"], needle)


def test_missing_problem_file(capsys, tmp_path, states_csv):
    out = tmp_path / "U.csv"
    err = _assert_bad_input(capsys, ["evaluate", tmp_path / "nope.toml", "--states", states_csv,
                                     "--output", out], "nope.toml: no such file", out)
    assert "nope.toml" in err


@pytest.mark.parametrize("name,content,needle", [
    ("corrupt.npz", os.urandom(512), "malformed .npz"),
    ("problem.json", b"{}", "unknown file type '.json'"),
    ("corrupt.mat", os.urandom(512), "malformed .mat"),
])
def test_corrupt_or_unknown_problem_file(capsys, tmp_path, states_csv, name, content, needle):
    path = tmp_path / name
    path.write_bytes(content)
    out = tmp_path / "U.npy"
    err = _assert_bad_input(capsys, ["evaluate", path, "--states", states_csv, "--output", out], needle, out)
    assert name in err


def test_npz_with_pickled_object_array_is_refused(capsys, tmp_path, states_csv):
    path = tmp_path / "obj.npz"
    np.savez(path, A=np.array([A, "payload"], dtype=object), B=B, Q=Q, R=R, N=10)
    out = tmp_path / "U.npy"
    err = _assert_bad_input(capsys, ["evaluate", path, "--states", states_csv, "--output", out],
                            "pickled objects are never loaded", out)
    assert "obj.npz" in err


# --------------------------------------------------------------------------
# bad state files
# --------------------------------------------------------------------------

def test_states_with_wrong_number_of_columns(capsys, tmp_path):
    x = tmp_path / "x3.csv"
    x.write_text("1,2,3\n4,5,6\n")
    out = tmp_path / "U.npy"
    err = _assert_bad_input(capsys, ["evaluate", PAPER_TOML, "--states", x, "--output", out],
                            "states must have 2 columns", out)
    assert "x3.csv" in err


@pytest.mark.parametrize("text,needle", [("1,2\nnan,0\n", "state 1 (numbered from 0) is not finite"),
                                         ("1,2\n1,inf\n", "state 1 (numbered from 0) is not finite"),
                                         ("1,two\n", "non-numeric")])
def test_states_not_finite_or_not_numeric(capsys, tmp_path, text, needle):
    x = tmp_path / "xs.csv"
    x.write_text(text)
    out = tmp_path / "U.csv"
    err = _assert_bad_input(capsys, ["evaluate", PAPER_TOML, "--states", x, "--output", out], needle, out)
    assert "xs.csv" in err


def test_states_npy_with_pickle_is_refused(capsys, tmp_path):
    x = tmp_path / "x.npy"
    np.save(x, np.array([[1.0, 2.0], "payload"], dtype=object), allow_pickle=True)
    out = tmp_path / "U.npy"
    err = _assert_bad_input(capsys, ["evaluate", PAPER_TOML, "--states", x, "--output", out],
                            "pickled objects are never loaded", out)
    assert "x.npy" in err


def test_states_with_unknown_extension(capsys, tmp_path):
    x = tmp_path / "x.json"
    x.write_text("[[1, 2]]")
    out = tmp_path / "U.npy"
    _assert_bad_input(capsys, ["evaluate", PAPER_TOML, "--states", x, "--output", out],
                      "x.json: unknown file type '.json'", out)


def test_missing_states_file(capsys, tmp_path):
    out = tmp_path / "U.npy"
    _assert_bad_input(capsys, ["evaluate", PAPER_TOML, "--states", tmp_path / "none.csv", "--output", out],
                      "none.csv: no such file", out)


def test_infeasible_states_name_the_rows(capsys, tmp_path):
    path = write_toml(tmp_path / "box.toml", _tables(x_min=[-1.0, -1.0], x_max=[1.0, 1.0]))
    x = tmp_path / "x.csv"
    x.write_text("0,0\n5,5\n0.2,0.1\n-30,40\n")
    out = tmp_path / "U.npy"
    err = _assert_bad_input(capsys, ["evaluate", path, "--states", x, "--exact", "--output", out],
                            "2 of 4 states are infeasible", out)
    assert "states 1, 3, numbered from 0" in err and "x.csv" in err and "x = [5, 5]" in err


# --------------------------------------------------------------------------
# bad options
# --------------------------------------------------------------------------

@pytest.mark.parametrize("extra,needle", [
    (["--exact", "--depth", "5"], "either --exact or --depth"),
    (["--depth", "-1"], "depth must be non-negative"),
    (["--depth", "three"], "--depth"),
    (["--depth", "5", "--gain", "nan"], "--gain nan"),
    (["--depth", "5", "--scaling", "best"], "--scaling"),
    (["--output", "U.txt"], "U.txt"),
])
def test_bad_options(capsys, tmp_path, states_csv, extra, needle, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _assert_bad_input(capsys, ["evaluate", PAPER_TOML, "--states", states_csv, *extra], needle)
    assert not (tmp_path / "U.txt").exists()


def test_bad_gain_file(capsys, tmp_path, states_csv):
    k = tmp_path / "K.csv"
    k.write_text("1,2\n3,4\n")
    _assert_bad_input(capsys, ["evaluate", PAPER_TOML, "--states", states_csv, "--depth", "5", "--gain", k],
                      "10x10")


def test_no_command_and_unknown_command(capsys):
    _assert_bad_input(capsys, [], "lurie-cert")
    _assert_bad_input(capsys, ["frobnicate"], "frobnicate")
    _assert_bad_input(capsys, ["evaluate", PAPER_TOML], "--states")


# --------------------------------------------------------------------------
# good input: JSON and output files
# --------------------------------------------------------------------------

def test_condense_json_matches_api(capsys):
    code, out, err = _run(capsys, ["condense", PAPER_TOML, "--json"])
    assert code == 0 and err == ""
    data = json.loads(out)
    qp = condense(load_problem(PAPER_TOML))
    for key in ("H", "F", "G", "S_u", "w"):
        np.testing.assert_array_equal(np.array(data[key]), getattr(qp, key), err_msg=key)
    assert np.array(data["F"]).shape == (10, 2)  # our convention, Nm x n
    assert data["m"] == 1 and data["labels"] == list(qp.labels)


def test_condense_text(capsys):
    code, out, err = _run(capsys, ["condense", PAPER_TOML])
    assert code == 0 and err == ""
    assert "10 decision variables, 20 constraint rows" in out
    assert "min u'Hu + 2(Fx)'u" in out


@pytest.fixture
def two_input_problem(tmp_path):
    p = random_problem(51, 3, 2, 4, state_bounds=False)
    return p, write_toml(tmp_path / "p2.toml", problem_tables(p))


def test_evaluate_exact_json_is_first_moves_in_state_order(capsys, tmp_path, two_input_problem):
    p, path = two_input_problem
    X = 3.0 * np.random.default_rng(0).standard_normal((7, 3))
    xs = tmp_path / "x.npy"
    np.save(xs, X)
    code, out, err = _run(capsys, ["evaluate", path, "--states", xs, "--exact", "--json"])
    assert code == 0 and err == ""
    data = json.loads(out)
    assert data["states"] == 7 and data["m"] == 2 and data["method"] == "exact"
    u = data["u"]
    assert isinstance(u, list) and len(u) == 7 and all(isinstance(r, list) and len(r) == 2 for r in u)
    expected = solve_exact(p, X).u[:, :2]
    np.testing.assert_allclose(np.array(u), expected, rtol=1e-12, atol=1e-12)
    # state order: evaluating the reversed file gives the reversed list
    np.save(xs, X[::-1])
    _, out2, _ = _run(capsys, ["evaluate", path, "--states", xs, "--json"])
    np.testing.assert_allclose(np.array(json.loads(out2)["u"]), expected[::-1], rtol=1e-12, atol=1e-12)
    assert (np.abs(expected) > 0).all()


@pytest.mark.parametrize("name", ["U.npy", "U.csv"])
def test_evaluate_output_file(capsys, tmp_path, states_csv, name):
    out = tmp_path / name
    code, stdout, err = _run(capsys, ["evaluate", PAPER_TOML, "--states", states_csv, "--exact",
                                      "--output", out, "--json"])
    assert code == 0 and err == ""
    data = json.loads(stdout)
    assert "u" not in data and data["output"] == str(out)
    U = np.load(out) if name.endswith(".npy") else np.loadtxt(out, delimiter=",", ndmin=2)
    # the solver's first move is 10.000000000000021 at the first state; the command projects it
    # onto the input box [-10, 10], which never moves it away from u*
    expected = np.clip(solve_exact(load_problem(PAPER_TOML), STATES).first_move, -10.0, 10.0)
    assert U.shape == (3, 1)
    np.testing.assert_array_equal(U, expected)
    assert U[0, 0] == 10.0 and np.all(np.abs(U) <= 10.0)
    # the text form says where the controls went
    code, stdout, _ = _run(capsys, ["evaluate", PAPER_TOML, "--states", states_csv, "--output", out])
    assert code == 0 and f"wrote 3 control moves to {out}" in stdout


def test_evaluate_unrolled_matches_api_and_converges(capsys, states_csv):
    code, out, err = _run(capsys, ["evaluate", PAPER_TOML, "--states", states_csv, "--depth", "60", "--json"])
    assert code == 0 and err == ""
    data = json.loads(out)
    p = load_problem(PAPER_TOML)
    net = implicit_network(p, formulation="merged", scaling="jacobi")
    np.testing.assert_array_equal(np.array(data["u"]), unroll(net, STATES, depth=60).u[:, :1])
    np.testing.assert_allclose(np.array(data["u"]), solve_exact(p, STATES).first_move, atol=1e-6)
    assert data["depth"] == 60 and data["formulation"] == "merged" and data["scaling"] == "jacobi"
    # the paper formulation with a gain, through a gain file
    code, out, _ = _run(capsys, ["evaluate", PAPER_TOML, "--states", states_csv, "--depth", "3",
                                 "--formulation", "paper", "--gain", "0.5", "--json"])
    net_p = implicit_network(p, formulation="paper", scaling="jacobi")
    np.testing.assert_array_equal(np.array(json.loads(out)["u"]), unroll(net_p, STATES, depth=3, gain=0.5).u[:, :1])


def test_evaluate_gain_from_file(capsys, tmp_path, states_csv):
    k = tmp_path / "K.npy"
    np.save(k, 0.2 * np.ones(10))  # a diagonal gain as a vector
    code, out, _ = _run(capsys, ["evaluate", PAPER_TOML, "--states", states_csv, "--depth", "7",
                                 "--gain", k, "--json"])
    assert code == 0
    net = implicit_network(load_problem(PAPER_TOML))
    np.testing.assert_array_equal(np.array(json.loads(out)["u"]),
                                  unroll(net, STATES, depth=7, gain=0.2).u[:, :1])


def test_evaluate_raw_qp_file(capsys, tmp_path, states_csv):
    qp = condense(load_problem(PAPER_TOML))
    path = write_toml(tmp_path / "qp.toml", {"qp": dict(H=qp.H, F=qp.F, G=qp.G, S_u=qp.S_u, w=qp.w, m=1)})
    code, out, err = _run(capsys, ["evaluate", path, "--states", states_csv, "--json"])
    assert code == 0 and err == ""
    np.testing.assert_allclose(np.array(json.loads(out)["u"]), solve_exact(qp, STATES).first_move, rtol=1e-12)


# --------------------------------------------------------------------------
# corrupt network files (lurie_cert.netfile)
# --------------------------------------------------------------------------

def _fake_network_files(tmp_path):
    """Files that look like network archives (they hold format.npy) but are not valid ones."""
    from lurie_cert import netfile

    files = {}
    path = tmp_path / "partial.npz"
    np.savez(path, format=np.array("lurie-cert-network"), D=np.eye(2))
    files["partial"] = (path, "version: missing")
    path = tmp_path / "old.npz"
    np.savez(path, format=np.array(netfile.FORMAT), version=np.array(1))
    files["old"] = (path, "format version 1 is not supported")
    path = tmp_path / "digest.npz"
    np.savez(path, format=np.array(netfile.FORMAT), version=np.array(netfile.VERSION),
             sha256=np.array("0" * 64), K=np.eye(2))
    files["digest"] = (path, "checksum mismatch")
    path = tmp_path / "pickled.npz"
    np.savez(path, format=np.array([{"evil": 1}], dtype=object), D=np.eye(2))
    files["pickled"] = (path, "never loaded")
    return files


def test_corrupt_network_files_refused_by_loader(tmp_path):
    from lurie_cert import netfile
    from lurie_cert.errors import InputError

    for name, (path, needle) in _fake_network_files(tmp_path).items():
        with pytest.raises(InputError) as info:
            netfile.load_network(path)
        assert needle in str(info.value), name
        assert path.name in str(info.value)


def test_corrupt_network_file_through_evaluate(capsys, tmp_path, states_csv):
    out = tmp_path / "U.npy"
    for name, (path, needle) in _fake_network_files(tmp_path).items():
        err = _assert_bad_input(capsys, ["evaluate", path, "--states", states_csv, "--output", out], needle, out)
        assert path.name in err, name
