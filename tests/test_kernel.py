"""The compiled kernel as shipped: built at install time, checked against its header, never compiled
on the evaluation path, loaded only from trusted places; and the same kernel from an installed wheel.

The numbers the kernel computes are tested in test_fasteval.py (against the numpy reference
and the exact MPC law); here: how it is built, found, checked and refused.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lurie_cert import _kernel_build as kb
from lurie_cert import kernel
from lurie_cert.cli import main
from lurie_cert.errors import EnvironmentFailure, KernelUnavailable, LurieCertError
from lurie_cert.fasteval import evaluate_batch
from lurie_cert.netfile import load_network

from _net_helpers import net_files, problem  # noqa: F401 (fixtures)

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "lurie_cert"
CC = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
needs_cc = pytest.mark.skipif(not CC, reason="no C compiler on this machine")


def _fresh_env(tmp_path, **extra):
    """An environment with no compiler on PATH and HOME/TMPDIR/cache in ``tmp_path``."""
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "LURIE_CERT_NO_KERNEL", "LURIE_CERT_CACHE",
                                                            "XDG_CACHE_HOME", "PYTHONPATH")}
    bindir = tmp_path / "bin"
    bindir.mkdir(exist_ok=True)
    env.update(PATH=str(bindir), HOME=str(tmp_path / "home"), TMPDIR=str(tmp_path / "tmp"), **extra)
    for d in ("home", "tmp"):
        (tmp_path / d).mkdir(exist_ok=True)
    return env


def _tree(path):
    return sorted(str(p.relative_to(path)) for p in Path(path).rglob("*"))


# --------------------------------------------------------------------------
# the interface: one header
# --------------------------------------------------------------------------

def test_abi_is_defined_once():
    """The ABI number is written in the header only; the C entry point and the loader read it."""
    assert "LC_ABI_VERSION" in (PKG / "_kernel.c").read_text()
    hits = [p.name for p in PKG.glob("*") if p.suffix in (".c", ".h", ".py")
            and f"LC_ABI_VERSION {kb.abi_version()}" in p.read_text()]
    assert hits == ["_polish_core.h"]
    assert kernel.load_kernel().lc_abi_version() == kb.abi_version()


@needs_cc
def test_struct_layouts_match_the_compiler(tmp_path):
    """Every field's offset and every struct's size, as the C compiler lays them out, equal the
    ctypes mirror generated from the header (a C program prints them; nothing is typed twice)."""
    lines = ['#include <stdio.h>', '#include <stddef.h>', '#include "_polish_core.h"', "int main(void) {"]
    for name in ("lc_dims", "lc_weights"):
        lines.append(f'printf("{name} size %zu\\n", sizeof({name}));')
        for field, _ in kb.struct_fields(name):
            lines.append(f'printf("{name} {field} %zu\\n", offsetof({name}, {field}));')
    lines += ["return 0; }"]
    src = tmp_path / "layout.c"
    src.write_text("\n".join(lines))
    exe = tmp_path / "layout"
    subprocess.run([*CC.split(), "-std=gnu99", f"-I{PKG}", str(src), "-o", str(exe), "-lm"], check=True,
                   capture_output=True, timeout=120)
    c_side = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split("\n")
    py_side = []
    for name in ("lc_dims", "lc_weights"):
        cls = kernel.struct_type(name)
        py_side.append(f"{name} size {ctypes.sizeof(cls)}")
        py_side += [f"{name} {f} {getattr(cls, f).offset}" for f, _ in cls._fields_]
    assert [x for x in c_side if x] == py_side
    assert len(py_side) > 70  # both structs were read, every field


def test_header_parser_reads_declarators():
    fields = dict(kb.struct_fields("lc_dims"))
    assert fields["N"] == "int64_t" and fields["nu"] == "int" and fields["tol"] == "double"
    w = dict(kb.struct_fields("lc_weights"))
    assert w["A1"] == w["ckeys"] == w["ccert"] == "pointer"
    with pytest.raises(ValueError, match="no 'typedef struct"):
        kb.struct_fields("lc_nothing")


def test_a_missing_field_is_refused_before_the_call():
    from lurie_cert.fasteval import _struct

    values = {f: 0 for f, _ in kernel.struct_type("lc_dims")._fields_}
    values.pop("tol")
    with pytest.raises(KernelUnavailable, match="missing.*tol"):
        _struct("lc_dims", values)


# --------------------------------------------------------------------------
# loading: the shipped kernel, no compiler, checks
# --------------------------------------------------------------------------

def test_the_installed_kernel_is_the_compiled_extension():
    status = kernel.kernel_status()
    assert status["available"], status["reason"]
    path = Path(status["path"])
    assert path.parent == PKG and path.name.startswith(kb.EXT_NAME)
    assert status["simd"]
    assert kernel.load_kernel().lc_source_hash().decode() == kb.source_hash()


def test_evaluate_without_a_compiler_uses_the_kernel_and_writes_nothing(net_files, tmp_path):
    """No compiler on PATH, CC unset: backend c; nothing appears under HOME or TMPDIR."""
    X = np.random.default_rng(0).uniform(-200, 200, (50, 2))
    np.save(tmp_path / "x.npy", X)
    env = _fresh_env(tmp_path)
    out = subprocess.run([sys.executable, "-m", "lurie_cert.cli", "evaluate", str(net_files["polish"]), "--states",
                          str(tmp_path / "x.npy"), "--json"], env=env, capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["backend"] == "c" and data["backend_reason"] is None
    assert _tree(tmp_path / "home") == [] and _tree(tmp_path / "tmp") == []
    assert out.stderr == ""


def test_fallback_reason_on_stderr_and_in_json(net_files, tmp_path):
    np.save(tmp_path / "x.npy", np.zeros((3, 2)))
    env = _fresh_env(tmp_path, LURIE_CERT_NO_KERNEL="1")
    out = subprocess.run([sys.executable, "-m", "lurie_cert.cli", "evaluate", str(net_files["zero"]), "--states",
                          str(tmp_path / "x.npy"), "--json"], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["backend"] == "numpy" and "LURIE_CERT_NO_KERNEL" in data["backend_reason"]
    assert "numpy backend" in out.stderr and "LURIE_CERT_NO_KERNEL" in out.stderr


def test_backend_c_without_kernel_is_an_environment_error(net_files, monkeypatch):
    monkeypatch.setitem(kernel._STATE, "tried", True)
    monkeypatch.setitem(kernel._STATE, "lib", None)
    monkeypatch.setitem(kernel._STATE, "error", "no kernel in this test")
    built = load_network(net_files["zero"])
    with pytest.raises(KernelUnavailable, match="no kernel in this test") as info:
        evaluate_batch(built, np.zeros((2, 2)), backend="c")
    assert isinstance(info.value, EnvironmentFailure) and isinstance(info.value, LurieCertError)
    assert not isinstance(info.value, ValueError)  # not bad input
    res = evaluate_batch(built, np.zeros((2, 2)))
    assert res.backend == "numpy" and res.backend_reason == "no kernel in this test"


def test_kernel_command_exit_code_3_when_unavailable(monkeypatch, capsys):
    monkeypatch.setitem(kernel._STATE, "tried", True)
    monkeypatch.setitem(kernel._STATE, "lib", None)
    monkeypatch.setitem(kernel._STATE, "error", "no kernel in this test")
    assert main(["kernel", "--json"]) == 3
    out, err = capsys.readouterr()
    data = json.loads(out)
    assert data["status"] == "environment_error" and "no kernel in this test" in data["reason"]
    assert err.startswith("lurie-cert: environment error:") and err.count("\n") == 1


def test_kernel_command_reports_the_loaded_kernel(capsys):
    assert main(["kernel", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["status"] == "ok" and data["available"] and data["abi"] == kb.abi_version()


def test_a_stale_kernel_is_refused(tmp_path, monkeypatch):
    """A kernel compiled from other sources (an editable checkout edited after the install) is not called."""
    for name in kb.SOURCES:
        shutil.copy(PKG / name, tmp_path / name)
    with open(tmp_path / "_kernel.c", "a") as fh:
        fh.write("\n/* edited */\n")
    lib = kernel.load_kernel()
    monkeypatch.setattr(kernel, "HERE", tmp_path)
    with pytest.raises(KernelUnavailable, match="stale build"):
        kernel._check(lib, Path("k.so"), kb.source_hash(tmp_path))


def test_nothing_is_loaded_from_an_untrusted_directory(tmp_path, monkeypatch):
    """A library with the predicted name in a directory others can write is ignored (and says so)."""
    d = tmp_path / "cache"
    d.mkdir()
    planted = d / f"lurie_kernel_{kb.source_hash()}.so"
    planted.write_bytes(b"not a library")
    os.chmod(d, 0o777)
    monkeypatch.setenv("LURIE_CERT_CACHE", str(d))
    monkeypatch.setattr(kernel, "_STATE", {"tried": False, "lib": None, "path": None, "error": None, "notes": []})
    status = kernel.kernel_status()
    assert status["available"] and Path(status["path"]).parent == PKG  # the shipped one, not the planted one
    assert any("writable by other users" in n for n in status["notes"])


def test_rebuild_refuses_a_shared_directory(tmp_path, monkeypatch):
    """A directory others can write (as /tmp) is refused, and left as it was."""
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, 0o1777)
    monkeypatch.setenv("LURIE_CERT_CACHE", str(d))
    monkeypatch.setenv("CC", "false")
    with pytest.raises(KernelUnavailable, match="writable by other users"):
        kernel.rebuild_kernel()
    assert d.stat().st_mode & 0o7777 == 0o1777 and list(d.iterdir()) == []


def test_rebuild_refuses_a_directory_of_another_user(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    d.mkdir()
    monkeypatch.setenv("LURIE_CERT_CACHE", str(d))
    monkeypatch.setenv("CC", "false")
    monkeypatch.setattr(os, "getuid", lambda: os.stat(d).st_uid + 1)
    with pytest.raises(KernelUnavailable, match="belongs to uid"):
        kernel.rebuild_kernel()


def test_rebuild_failures_are_remembered(tmp_path, monkeypatch):
    """A failing compiler runs once (one attempt per flag set); the next rebuild reports it without running it."""
    log = tmp_path / "calls"
    cc = tmp_path / "fakecc"
    cc.write_text(f"#!/bin/sh\necho call >> {log}\necho 'fakecc: broken' >&2\nexit 1\n")
    cc.chmod(0o755)
    d = tmp_path / "cache"
    monkeypatch.setenv("LURIE_CERT_CACHE", str(d))
    monkeypatch.setenv("CC", f"{cc} --extra-word")  # split like a shell: "ccache gcc"
    monkeypatch.setattr(kernel, "_STATE", dict(kernel._STATE))
    with pytest.raises(KernelUnavailable, match="fakecc: broken"):
        kernel.rebuild_kernel()
    assert (d.stat().st_mode & 0o777) == 0o700
    calls = log.read_text().count("call")
    assert calls == 2  # with SIMD variants, then plain
    with pytest.raises(KernelUnavailable, match="failed before.*--force"):
        kernel.rebuild_kernel()
    assert log.read_text().count("call") == calls
    assert not [p for p in d.iterdir() if p.name.startswith(".build-")]  # no partial library left


def test_trust_check_without_getuid(tmp_path, monkeypatch):
    """Windows has no os.getuid: the checks skip ownership instead of raising AttributeError."""
    monkeypatch.delattr(os, "getuid")
    assert kernel._untrusted(tmp_path) is None
    kernel._prepare_dir(tmp_path / "k")
    assert (tmp_path / "k").is_dir()


@needs_cc
def test_rebuild_with_a_two_word_cc_loads_the_rebuilt_kernel(tmp_path, monkeypatch, net_files):
    """``CC="env gcc"`` (as "ccache gcc") compiles into the user's directory, mode 0700, and that kernel
    then loads and computes what the shipped one does."""
    d = tmp_path / "cache"
    monkeypatch.setenv("LURIE_CERT_CACHE", str(d))
    monkeypatch.setenv("CC", f"env {CC}")
    monkeypatch.setenv("CFLAGS", "-O1")  # after the package's -O3: a quicker compile, same code paths
    monkeypatch.setattr(kernel, "_STATE", {"tried": False, "lib": None, "path": None, "error": None, "notes": []})
    status = kernel.rebuild_kernel(native=True)
    assert Path(status["path"]).parent == d and (d.stat().st_mode & 0o777) == 0o700
    built = load_network(net_files["polish"])
    X = np.random.default_rng(3).uniform(-200, 200, (200, 2))
    a = evaluate_batch(built, X, backend="c")
    b = evaluate_batch(built, X, backend="numpy")
    np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.layers, b.layers)


# --------------------------------------------------------------------------
# the wheel
# --------------------------------------------------------------------------

_SMOKE = """
import json, sys
import numpy as np
import lurie_cert, lurie_cert.kernel as k
from lurie_cert.fasteval import evaluate_batch
from lurie_cert.netfile import load_network
assert "{src}" not in lurie_cert.__file__, lurie_cert.__file__
built = load_network(sys.argv[1])
X = np.random.default_rng(1).uniform(-200, 200, (500, 2))
c, n = evaluate_batch(built, X, backend="c"), evaluate_batch(built, X, backend="numpy")
print(json.dumps({{"status": k.kernel_status(), "file": lurie_cert.__file__,
                  "du": float(np.abs(c.U - n.U).max()), "same_layers": bool((c.layers == n.layers).all()),
                  "bound_c": float(c.bound.max()), "bound_numpy": float(n.bound.max())}}))
"""


@needs_cc
def test_wheel_is_a_platform_wheel_whose_kernel_runs_without_a_compiler(tmp_path, net_files):
    """pip wheel gives a platform wheel with the kernel inside; installed from it (--no-deps into a
    target directory, with this environment's numpy), evaluate runs the C kernel from outside the
    source tree with no compiler on PATH and writes nothing under HOME or the temporary directory."""
    pytest.importorskip("setuptools", minversion="70.1")  # bdist_wheel without the wheel package
    src = tmp_path / "src"
    skip = shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__", ".*_cache", "_lckernel*",
                                  "docs", "reports", "examples", "tests", "paper-report")
    shutil.copytree(ROOT, src, ignore=skip)
    wheels = tmp_path / "wheels"
    # one SIMD variant (setup.py's LURIE_CERT_NO_SIMD_VARIANTS): a third of the compile time; the
    # multiversioned build is the one the editable install made, tested everywhere else
    env = dict(os.environ, TMPDIR=str(tmp_path), LURIE_CERT_NO_SIMD_VARIANTS="1")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(src)], check=True, capture_output=True, text=True, timeout=600, env=env)
    (whl,) = wheels.glob("*.whl")
    assert not whl.name.endswith("-none-any.whl"), whl.name  # a platform wheel
    import zipfile

    names = zipfile.ZipFile(whl).namelist()
    assert any(n.startswith(f"lurie_cert/{kb.EXT_NAME}") for n in names), names
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(whl)],
                   check=True, capture_output=True, text=True, timeout=300, env=env)
    run = tmp_path / "run"
    run.mkdir()
    env = _fresh_env(run, PYTHONPATH=str(target))
    py = sys.executable
    out = subprocess.run([str(py), "-c", _SMOKE.format(src=src), str(net_files["polish"])], env=env,
                         capture_output=True, text=True, timeout=120, cwd=run)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["status"]["available"], data["status"]
    assert Path(data["status"]["path"]).parent == Path(data["file"]).parent != PKG
    assert data["du"] <= 1e-9 and data["same_layers"]
    np.save(run / "x.npy", np.random.default_rng(2).uniform(-200, 200, (100, 2)))
    out = subprocess.run([py, "-m", "lurie_cert.cli", "evaluate", str(net_files["polish"]), "--states", "x.npy",
                          "--json"], env=env, capture_output=True, text=True, timeout=120, cwd=run)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["backend"] == "c"
    assert _tree(run / "home") == [] and _tree(run / "tmp") == []
