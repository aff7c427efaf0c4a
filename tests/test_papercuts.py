"""What a new user trips over first: each message names the problem, in one line.

Negative numbers in scientific notation reach the option's own check; the wrong kind of file is
named as such; problem files are read with strict types; outputs are created with the user's
umask; the README's main job writes no tracked file; a subcommand that fails to import fails
loudly.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lurie_cert import cli
from lurie_cert.errors import InputError
from lurie_cert.io import load_problem, save_array

from _net_helpers import net_files, problem  # noqa: F401 (fixtures)

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"


def _one_line_error(capsys, argv, code=2):
    assert cli.main([str(a) for a in argv]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


# --------------------------------------------------------------------------
# negative numbers
# --------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["-1e-6", "-1E-6", "-2.5e+3", "-1"])
def test_negative_tolerance_reaches_the_option_check(capsys, net_files, tmp_path, value):
    np.save(tmp_path / "x.npy", np.zeros((2, 2)))
    err = _one_line_error(capsys, ["evaluate", net_files["zero"], "--states", tmp_path / "x.npy", "--tol", value])
    assert "--tol must be positive" in err and "expected one argument" not in err


def test_negative_tolerance_for_build(capsys, tmp_path):
    err = _one_line_error(capsys, ["build", PAPER, "--tol", "-1e-6", "--state-box", "-200:200,-200:200",
                                   "--out", tmp_path / "n.npz"])
    assert "expected one argument" not in err and "positive" in err
    assert not (tmp_path / "n.npz").exists()


def test_a_flag_followed_by_a_number_is_still_refused(capsys, net_files, tmp_path):
    np.save(tmp_path / "x.npy", np.zeros((2, 2)))
    err = _one_line_error(capsys, ["evaluate", net_files["zero"], "--states", tmp_path / "x.npy", "--json", "-5"])
    assert "--json" in err


# --------------------------------------------------------------------------
# the wrong kind of file
# --------------------------------------------------------------------------

def test_problem_file_where_a_network_file_belongs(capsys, tmp_path):
    err = _one_line_error(capsys, ["export", PAPER, "--format", "c", "--out", tmp_path / "c"])
    assert "this is a problem file, not a network file" in err and "pickle" not in err
    assert not (tmp_path / "c").exists()
    err = _one_line_error(capsys, ["verify", PAPER])
    assert "this is a problem file, not a network file" in err


def test_network_file_where_a_problem_file_belongs(capsys, net_files, tmp_path):
    err = _one_line_error(capsys, ["certify", net_files["zero"]])
    assert "this is a network file" in err and "not a problem file" in err and "unknown entries" not in err
    with pytest.raises(InputError, match="this is a network file"):
        load_problem(net_files["zero"])
    np.savetxt(tmp_path / "s.csv", np.zeros((3, 3)), delimiter=",")
    err = _one_line_error(capsys, ["recover", "--model", net_files["zero"], "--samples", tmp_path / "s.csv"])
    assert "this is a network file, not a model file" in err


# --------------------------------------------------------------------------
# strict types in problem files
# --------------------------------------------------------------------------

_SYSTEM = """[system]
A = [[1.0, 0.1], [0.0, 1.0]]
B = [[0.0], [0.1]]
[cost]
Q = [[1.0, 0.0], [0.0, 1.0]]
R = {R}
[horizon]
N = {N}
[constraints]
u_min = {umin}
u_max = [1.0]
"""


@pytest.mark.parametrize("R, N, umin, needle", [
    ('"10"', "10", "[-1.0]", "R must be numeric, found the text '10'"),
    ('[["10"]]', "10", "[-1.0]", "R must be numeric, found the text '10'"),
    ("[[true]]", "10", "[-1.0]", "R must be numeric, found the boolean True"),
    ("[[1.0]]", "10.5", "[-1.0]", "N must be an integer, found 10.5"),
    ("[[1.0]]", '"10"', "[-1.0]", "N must be an integer, found '10'"),
    ("[[1.0]]", "10", '["-1"]', "u_min must be numeric, found the text '-1'"),
])
def test_problem_files_are_read_with_strict_types(capsys, tmp_path, R, N, umin, needle):
    path = tmp_path / "p.toml"
    path.write_text(_SYSTEM.format(R=R, N=N, umin=umin))
    err = _one_line_error(capsys, ["condense", path])
    assert needle in err and "np.float64" not in err


def test_inf_text_stays_a_number(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(_SYSTEM.format(R="[[1.0]]", N="5", umin='["-inf"]'))
    assert np.isneginf(load_problem(path).u_min).all()


def test_npz_problem_with_text_entries_is_refused(tmp_path):
    np.savez(tmp_path / "p.npz", A=np.eye(2), B=np.ones((2, 1)), Q=np.eye(2), R=np.array([["10"]]), N=np.array(5))
    with pytest.raises(InputError, match="R must be numeric"):
        load_problem(tmp_path / "p.npz")


# --------------------------------------------------------------------------
# outputs: the user's umask, atomic
# --------------------------------------------------------------------------

@pytest.mark.skipif(os.name == "nt", reason="POSIX modes")
@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_outputs_are_created_with_the_users_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        save_array(tmp_path / "u.npy", np.ones(3))
    finally:
        os.umask(old)
    assert (tmp_path / "u.npy").stat().st_mode & 0o777 == mode
    assert [p.name for p in tmp_path.iterdir()] == ["u.npy"]  # no temporary file left


def test_a_failed_write_leaves_no_file(tmp_path):
    from lurie_cert.io import atomic_write

    def writer(tmp):
        Path(tmp).write_text("half")
        raise OSError(28, "No space left on device")

    with pytest.raises(InputError, match="No space left"):
        atomic_write(tmp_path / "out.json", writer)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.name == "nt", reason="POSIX modes")
def test_network_files_get_the_umask_too(net_files, tmp_path):
    from lurie_cert.netfile import load_network, save_network

    old = os.umask(0o022)
    try:
        save_network(tmp_path / "n.npz", load_network(net_files["zero"]))
    finally:
        os.umask(old)
    assert (tmp_path / "n.npz").stat().st_mode & 0o777 == 0o644


@pytest.mark.skipif(os.name == "nt", reason="POSIX modes")
def test_the_c_export_gets_the_umask_too(net_files, tmp_path):
    from lurie_cert.export import export_c
    from lurie_cert.netfile import load_network

    old = os.umask(0o022)
    try:
        export_c(load_network(net_files["zero"]), tmp_path / "c")
    finally:
        os.umask(old)
    files = sorted((tmp_path / "c").iterdir())
    assert files and all(f.stat().st_mode & 0o777 == 0o644 for f in files)
    assert not [f for f in files if f.name.startswith(".")]  # no temporary file left


# --------------------------------------------------------------------------
# the README's main job and the package
# --------------------------------------------------------------------------

def _main_job_argv():
    text = (ROOT / "README.md").read_text()
    line = next(ln for ln in text.splitlines() if "lurie-cert example paper" in ln)
    words = shlex.split(line[line.index("lurie-cert example paper"):])
    return words


def test_the_main_job_writes_no_tracked_file():
    words = _main_job_argv()
    out = words[words.index("--out") + 1] if "--out" in words else "paper-report"
    tracked = subprocess.run(["git", "ls-files", "--", out], cwd=ROOT, capture_output=True, text=True)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout")
    assert tracked.stdout.strip() == "", f"'{' '.join(words)}' would rewrite tracked files"
    ignored = subprocess.run(["git", "check-ignore", "-q", f"{out}/paper_example.md"], cwd=ROOT)
    assert ignored.returncode == 0, f"{out}/ is not in .gitignore"


def test_the_paper_example_is_part_of_the_package():
    import lurie_cert.paper_example as paper

    assert Path(paper.__file__).parent == ROOT / "lurie_cert"
    assert callable(paper.run_report)
    assert "sys.path" not in (ROOT / "reports" / "paper_example.py").read_text()


def test_a_subcommand_that_fails_to_import_fails_loudly(monkeypatch):
    import importlib

    real = importlib.import_module

    def broken(name, package=None):
        if name == ".commands.export":
            raise ModuleNotFoundError("No module named 'lurie_cert.commands.export'",
                                      name="lurie_cert.commands.export")
        return real(name, package)

    monkeypatch.setattr(importlib, "import_module", broken)
    with pytest.raises(ModuleNotFoundError):
        cli.build_parser()


def test_kernel_command_json_is_one_object(capsys):
    code = cli.main(["kernel", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert data["status"] in ("ok", "environment_error") and code in (0, 3)
