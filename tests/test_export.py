"""C and ONNX export of a certified network, checked against ``evaluate``.

The C export is compiled with the system compiler (strict flags) and run
through a small driver; the ONNX export is run with onnxruntime.  Both must
agree with ``BuiltNetwork.evaluate`` to 1e-9 on random states.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lurie_cert.cli import main
from lurie_cert.export import c_source, export_c, onnx_model
from lurie_cert.netfile import load_network

from _net_helpers import net_files, problem  # noqa: E402,F401 (fixtures)

ROOT = Path(__file__).resolve().parent.parent
CC = shutil.which("gcc") or shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler")
STRICT = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror"]

DRIVER = r"""
#include <stdio.h>
#include "lurie_net.h"
int main(void) {
    double xd[LURIE_NET_N];
    LURIE_NET_REAL x[LURIE_NET_N], u[LURIE_NET_M], b;
    for (;;) {
        int i;
        for (i = 0; i < LURIE_NET_N; i++) {
            if (scanf("%lf", &xd[i]) != 1) return 0;
            x[i] = (LURIE_NET_REAL)xd[i];
        }
        int status = lurie_net_evaluate(x, u, &b);
        printf("%d %d %d %.17g", lurie_net_layers(), lurie_net_solves(), status, (double)b);
        for (i = 0; i < LURIE_NET_M; i++) printf(" %.17g", (double)u[i]);
        printf("\n");
    }
}
"""


def _states(seed, count, scale=200.0):
    X = np.random.default_rng(seed).uniform(-scale, scale, (count, 2))
    return np.vstack([X, [[260.0, -300.0]]])  # and one state outside the region


def _compile_and_run(out_dir, X, extra=(), *, solves=False):
    """Compile the export with a driver and run it on the states X: (layers, status, bound, U[, solves])."""
    (out_dir / "driver.c").write_text(DRIVER)
    exe = out_dir / "driver"
    proc = subprocess.run([CC, *STRICT, "-Wvla", "-O2", *extra, "-I", str(out_dir), str(out_dir / "lurie_net.c"),
                           str(out_dir / "driver.c"), "-o", str(exe), "-lm"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stdin = "\n".join(" ".join("%.17g" % v for v in x) for x in X) + "\n"
    run = subprocess.run([str(exe)], input=stdin, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    rows = np.array([[float(t) for t in line.split()] for line in run.stdout.splitlines()])
    out = rows[:, 0].astype(int), rows[:, 2].astype(int), rows[:, 3], rows[:, 4:]
    return (*out, rows[:, 1].astype(int)) if solves else out


def _close_bounds(a, b, tol):
    """Bounds from two compilations agree to rounding: relatively, or at rounding level of tol."""
    return np.all(np.abs(a - b) <= 1e-5 * np.abs(b) + 1e-6 * tol) and np.array_equal(np.isinf(a), np.isinf(b))


@needs_cc
@pytest.mark.parametrize("gain", ["zero", "full", "polish"])
def test_c_export_matches_evaluate(problem, net_files, tmp_path, gain):
    from lurie_cert.exact import solve_exact

    built = load_network(net_files[gain])
    h, c = export_c(built, tmp_path / "c")
    assert h.name == "lurie_net.h" and c.name == "lurie_net.c"
    assert (tmp_path / "c" / "lurie_polish_core.h").exists()
    X = _states(11, 300)
    layers, status, bound, U = _compile_and_run(tmp_path / "c", X)
    Ue, rep = built.evaluate(X)
    assert np.abs(U - Ue).max() <= 1e-9
    np.testing.assert_array_equal(layers, rep.layers)
    assert _close_bounds(bound, rep.bound, built.tol)
    np.testing.assert_array_equal(status == 1, rep.polished)
    assert np.all((status == 2) == ~(bound <= built.tol))
    if gain == "polish":
        assert rep.polished.mean() > 0.9  # the polish really runs in the export
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    assert np.all(np.abs(U - exact).max(axis=1) <= bound + 1e-12)  # sound against the exact MPC
    assert np.all((U >= -10.0) & (U <= 10.0))  # inside the input bounds
    # fixed depth (constant time) against evaluate without early exit
    layers, status, bound, U = _compile_and_run(tmp_path / "c", X, ["-DLURIE_NET_EARLY_EXIT=0"])
    Uf, repf = built.evaluate(X, early_exit=False)
    assert np.abs(U - Uf).max() <= 1e-9
    assert np.all(layers == built.depth)
    assert bound[0] == built.error_bound and np.isfinite(bound[-1]) and bound[-1] != built.error_bound


def test_c_export_header_carries_certificate(net_files):
    built = load_network(net_files["full"])
    header, source, _ = c_source(built)
    for text in (header, source):
        comment = text.split("*/")[0]
        assert f"{built.rate:.17g}" in comment
        assert f"a priori depth: {built.depth} layers" in comment
        assert f"{built.error_bound:.17g}" in comment
        assert "[-200, 200], [-200, 200]" in comment
        assert "formulation: merged" in comment and "row scaling: jacobi" in comment
    assert "malloc" not in source and "#include <stdlib.h>" not in source
    assert "void lurie_net_control(const LURIE_NET_REAL *x, LURIE_NET_REAL *u);" in header
    assert "int lurie_net_evaluate(const LURIE_NET_REAL *x, LURIE_NET_REAL *u, LURIE_NET_REAL *bound);" in header
    assert "#define LURIE_NET_REAL double" in header


def test_c_export_weights_round_trip_exactly(net_files):
    """Weights are printed with %.17g: parsing them back gives the same doubles."""
    built = load_network(net_files["full"])
    _, source, _ = c_source(built)
    A1, B1, C1, _ = built.layer_matrices()
    for name, ref in (("ln_A1d", A1), ("ln_B1d", B1), ("ln_C1d", C1)):
        block = re.search(rf"{name}\[\d+\] = \{{(.*?)\}};", source, re.S).group(1)
        vals = np.array([float(t) for t in re.findall(r"[-+0-9.eE]+", block.replace("{", " ").replace("}", " "))])
        np.testing.assert_array_equal(vals, ref.ravel())


def test_onnx_export_matches_evaluate(net_files, tmp_path, capsys):
    import onnx  # noqa: F401  (the 'export' extra, installed by 'test')
    import onnxruntime as ort
    for gain in ("zero", "full"):
        built = load_network(net_files[gain])
        out = tmp_path / f"{gain}.onnx"
        code = main(["export", str(net_files[gain]), "--format", "onnx", "--out", str(out), "--json"])
        data = json.loads(capsys.readouterr().out)
        assert code == 0 and data["files"] == [str(out)]
        sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        (inp,), (outp,) = sess.get_inputs(), sess.get_outputs()
        assert (inp.name, inp.type, inp.shape[1]) == ("x", "tensor(double)", 2)
        assert (outp.name, outp.type, outp.shape[1]) == ("u", "tensor(double)", 1)
        X = _states(12, 500)
        U = sess.run(None, {"x": X})[0]
        Uf, _ = built.evaluate(X, early_exit=False)
        assert np.abs(U - Uf).max() <= 1e-9
        meta = sess.get_modelmeta().custom_metadata_map
        assert json.loads(meta["depth"]) == built.depth
        assert json.loads(meta["rate"]) == built.rate


def test_onnx_export_into_directory(net_files, tmp_path):
    import onnx  # noqa: F401  (the 'export' extra, installed by 'test')
    from lurie_cert.export import export_onnx

    built = load_network(net_files["zero"])
    path = export_onnx(built, tmp_path / "model")
    assert path == tmp_path / "model" / "lurie_net.onnx" and path.stat().st_size > 0
    ops = {n.op_type for n in onnx_model(built).graph.node}
    assert ops <= {"Gemm", "MatMul", "Add", "Sub", "Max", "Min"}


def test_export_without_onnx_is_one_line(net_files, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx -> ImportError
    code = main(["export", str(net_files["zero"]), "--format", "onnx", "--out", str(tmp_path / "m.onnx")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "lurie-cert[export]" in err
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize("case", ["random", "truncated", "tampered", "format", "parent"])
def test_export_bad_input_exit_2_no_output(net_files, tmp_path, capsys, case):
    target = net_files["zero"]
    out = tmp_path / "outdir"
    argv_format = "c"
    if case == "random":
        target = tmp_path / "r.npz"
        target.write_bytes(np.random.default_rng(1).bytes(2048))
    elif case == "truncated":
        target = tmp_path / "t.npz"
        raw = Path(net_files["zero"]).read_bytes()
        target.write_bytes(raw[: len(raw) - 100])
    elif case == "tampered":
        target = tmp_path / "w.npz"
        with np.load(net_files["zero"], allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        d["scale"] = d["scale"] * 1.001  # digest no longer matches
        np.savez(target, **d)
    elif case == "format":
        argv_format = "matlab"
    elif case == "parent":
        out = tmp_path / "missing" / "outdir"
    code = main(["export", str(target), "--format", argv_format, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


@needs_cc
def test_c_export_of_a_state_constrained_network_matches_evaluate(tmp_path):
    """Issue 8: the C export of a network without a convergence certificate (state constraints)
    runs the same polish and run-time certificates as evaluate, and returns the uncertified status."""
    from lurie_cert.build import build_network
    from lurie_cert.exact import solve_exact
    from lurie_cert.mpc import MPCProblem

    problem = MPCProblem.from_arrays([[1.0, 1.0], [0.0, 1.0]], [[0.0], [1.0]], np.diag([1.0, 0.0]), [[0.1]],
                                     N=6, u_min=-1, u_max=1, x_min=[-np.inf, -1.0], x_max=[np.inf, np.inf])
    lo, hi = np.array([-5.0, -0.8]), np.array([5.0, 0.8])
    built = build_network(problem, tol=1e-6, box_lo=lo, box_hi=hi, check_samples=200, cache_samples=600).built
    assert built.claim == "measured"
    export_c(built, tmp_path / "c")
    X = np.random.default_rng(4).uniform(lo, hi, size=(200, 2))
    layers, status, bound, U = _compile_and_run(tmp_path / "c", X)
    Ue, rep = built.evaluate(X)
    assert np.abs(U - Ue).max() <= 1e-9
    np.testing.assert_array_equal(layers, rep.layers)
    np.testing.assert_array_equal(status == 1, rep.polished)
    assert np.all((status == 2) == ~(bound <= built.tol))
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    assert np.all(np.abs(U - exact).max(axis=1) <= bound)  # every reported bound holds
    assert np.mean(status != 2) >= 0.99 and np.all((U >= -1) & (U <= 1))


# --------------------------------------------------------------------------
# footprint budget, worst case, stack, float32
# --------------------------------------------------------------------------

BOX = (np.full(2, -200.0), np.full(2, 200.0))
FLOAT_FLAGS = ["-Wdouble-promotion", "-fsingle-precision-constant"]


@pytest.fixture(scope="module")
def seed_cached(problem):
    """The seed network as build makes it (K = 0, the polish and an active-set cache)."""
    from lurie_cert.build import build_network

    built = build_network(problem, tol=1e-6, box_lo=BOX[0], box_hi=BOX[1], check_samples=200).built
    assert built.cache is not None and built.cache.n_sets > 10
    return built


def _seed_states(seed, count):
    from lurie_cert.bounds import box_vertices

    return np.vstack([box_vertices(*BOX), np.random.default_rng(seed).uniform(*BOX, (count, 2))])


def _object_size(out_dir, opt="-Os", extra=()):
    """(text + data, bss, stack-usage lines) of the compiled export (gcc, size)."""
    obj = out_dir / f"ln{opt}.o"
    proc = subprocess.run([CC, *STRICT, "-Wvla", opt, "-fstack-usage", *extra, "-c", str(out_dir / "lurie_net.c"),
                           "-o", str(obj)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    size = shutil.which("size")
    fields = subprocess.run([size, str(obj)], capture_output=True, text=True).stdout.splitlines()[1].split()
    su = obj.with_suffix(".su").read_text().splitlines()
    return int(fields[0]) + int(fields[1]), int(fields[2]), su


needs_size = pytest.mark.skipif(CC is None or shutil.which("size") is None, reason="no C compiler or size")


@needs_size
@pytest.mark.parametrize("budget", ["all", "some", "layers"])
def test_c_export_fits_its_budget_and_stays_sound(problem, seed_cached, tmp_path, budget):
    """A budget keeps the most frequent cached sets that fit, or drops the polish; the compiled
    code plus data fits (gcc -Os, size); every answer lies within its bound of the exact MPC."""
    from lurie_cert.exact import solve_exact
    from lurie_cert.export import c_export, write_c

    full = c_export(seed_cached, max_bytes=None)
    assert full.cached_sets == seed_cached.cache.n_sets
    max_bytes = {"all": full.footprint_bytes, "some": full.footprint_bytes - 30_000,
                 "layers": c_export(seed_cached, max_bytes=None, dtype="float64").data_bytes // 4}[budget]
    ex = c_export(seed_cached, max_bytes=max_bytes)
    assert ex.footprint_bytes <= max_bytes
    if budget == "all":
        assert ex.form == "polish" and ex.cached_sets == full.cached_sets
    elif budget == "some":
        assert ex.form == "polish" and 0 < ex.cached_sets < full.cached_sets
    else:
        assert ex.form == "layers" and ex.cached_sets == 0 and ex.wcet["solves"] == 0
    write_c(ex, tmp_path / "c")
    total, bss, _ = _object_size(tmp_path / "c")
    assert total <= ex.footprint_bytes <= max_bytes, (total, ex.footprint_bytes)
    assert total >= ex.data_bytes  # the data figure is the constant arrays themselves
    assert bss <= ex.workspace_bytes
    X = _seed_states(5, 400)
    layers, status, bound, U, solves = _compile_and_run(tmp_path / "c", X, solves=True)
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    err = np.abs(U - exact).max(axis=1)
    # (+1e-12: the exact solver's and the output's own rounding, as the tests above)
    assert np.all(err <= bound + 1e-12) and np.all(status != 2) and err.max() <= seed_cached.tol
    assert layers.max() <= ex.wcet["layers"] and solves.max() <= ex.wcet["solves"]
    if budget == "layers":
        assert np.all(status == 0) and layers.mean() > 5  # no polish: the layers do the work
    else:
        assert np.mean(status == 1) > 0.9


def test_c_export_budget_too_small_is_refused_exit_1(seed_cached, tmp_path, capsys):
    from lurie_cert.netfile import save_network

    path = tmp_path / "seed.npz"
    save_network(path, seed_cached)
    code = main(["export", str(path), "--format", "c", "--out", str(tmp_path / "c"), "--max-bytes", "2000",
                 "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 1 and data["status"] != "ok" and "--max-bytes" in data["reason"]
    assert not (tmp_path / "c").exists()


@needs_size
@pytest.mark.parametrize("opt", ["-O0", "-O2", "-Os"])
def test_c_export_stack_is_static_and_covered(seed_cached, tmp_path, opt):
    """No VLA and no recursion: gcc -fstack-usage gives a figure per function, and the sum over
    every function (at least any call chain) is within the export's stack_bytes."""
    from lurie_cert.export import c_export, write_c

    for form_budget, dtype in ((None, "float64"), (40_000, "float64"), (None, "float32")):
        ex = c_export(seed_cached, max_bytes=form_budget, dtype=dtype)
        out = tmp_path / f"c{form_budget}{dtype}"
        write_c(ex, out)
        total, bss, su = _object_size(out, opt, FLOAT_FLAGS if dtype == "float32" else ())
        if opt == "-Os":
            assert total <= ex.footprint_bytes and bss <= ex.workspace_bytes
        frames = [int(line.split("\t")[1]) for line in su]
        kinds = {line.split("\t")[2] for line in su}
        assert frames and sum(frames) <= ex.stack_bytes, (sum(frames), ex.stack_bytes)
        # -O0 passes the 7th and 8th arguments by push ("dynamic,bounded": still a bounded frame)
        assert kinds <= ({"static"} if opt != "-O0" else {"static", "dynamic,bounded"})
        assert re.search(r"^#define LURIE_NET_STACK_BYTES (\d+)$", ex.header, re.M).group(1) == str(ex.stack_bytes)
        source = ex.source + (ex.core or "")
        assert "malloc" not in source and "alloca" not in source


def test_c_export_reports_worst_case_in_json_and_header(seed_cached, tmp_path, capsys):
    from lurie_cert.netfile import save_network

    path = tmp_path / "seed.npz"
    save_network(path, seed_cached)
    code = main(["export", str(path), "--format", "c", "--out", str(tmp_path / "c"), "--json", "--samples", "200"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["status"] == "ok"
    w = data["wcet"]
    assert w["layers"] == seed_cached.depth
    sched = seed_cached.polish
    calls = len(range(sched.first, seed_cached.depth, sched.every))
    assert w["solves"] == calls * (sched.steps + 1)  # every polish attempt: cached set, then its steps
    assert w["flops"] > w["layers"] * 2 * seed_cached.net.n_units ** 2  # at least the layers' products
    assert data["stack_bytes"] > 0 and data["code_bytes"] > 0 and data["data_bytes"] > 0
    assert data["mean_work"]["export"]["layers_mean"] >= 1
    header = (tmp_path / "c" / "lurie_net.h").read_text()
    for key, macro in (("layers", "LAYERS"), ("solves", "SOLVES")):
        assert f"#define LURIE_NET_WCET_{macro} {w[key]}\n" in header
    assert f"#define LURIE_NET_WCET_FLOPS {w['flops']}L\n" in header


@needs_cc
@pytest.mark.parametrize("gain", ["zero", "full"])
def test_c_export_float32(problem, tmp_path, gain):
    """float throughout (no double promotion); every certified answer within its bound of the
    float64 MPC; every answer within the tolerance 1e-4."""
    from _net_helpers import circle_network

    from lurie_cert.exact import solve_exact

    built = circle_network(problem, gain=gain, tol=1e-4)
    export_c(built, tmp_path / "c", dtype="float32")
    assert not (tmp_path / "c" / "lurie_polish_core.h").exists()
    header = (tmp_path / "c" / "lurie_net.h").read_text()
    assert "#define LURIE_NET_REAL float" in header
    source = (tmp_path / "c" / "lurie_net.c").read_text()
    assert "double" not in source.split("*/", 1)[1]
    X = np.vstack([_seed_states(9, 600), 0.01 * _seed_states(10, 100)])
    X = X.astype(np.float32).astype(np.float64)  # the states the float32 code sees
    layers, status, bound, U = _compile_and_run(tmp_path / "c", X, FLOAT_FLAGS)
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    err = np.abs(U - exact).max(axis=1)
    cert = status == 0
    assert np.all(status != 1)  # no polish in float32
    assert np.all(err[cert] <= bound[cert]) and np.all(bound[cert] <= built.tol)
    assert err.max() <= 1e-4
    assert cert.any()  # small states certify (the rounding grows with the state)
    assert np.all(layers <= built.depth)
    # the compensated sums are exact only without reassociation: -ffast-math is refused at compile time
    proc = subprocess.run([CC, *STRICT, "-O2", "-ffast-math", "-c", str(tmp_path / "c" / "lurie_net.c"), "-o",
                           str(tmp_path / "fast.o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "-ffast-math" in proc.stderr


def test_c_export_float32_needs_a_certificate(tmp_path):
    from lurie_cert.errors import NotCertifiable
    from lurie_cert.export import c_export

    class Measured:  # only what c_export reads before refusing
        certified = False
        depth = 3
        cache = None
        net = type("N", (), {"n": 2, "m": 1, "n_units": 4})()

    with pytest.raises(NotCertifiable, match="convergence certificate"):
        c_export(Measured(), dtype="float32")


def test_build_objective_worst_case_on_the_seed(problem):
    from lurie_cert.build import build_network

    res = build_network(problem, tol=1e-6, box_lo=BOX[0], box_hi=BOX[1], check_samples=200,
                        objective="worst-case")
    assert res.built.depth <= 30 and res.to_json()["objective"] == "worst-case"
    assert res.chosen["worst_work"] <= min(r["worst_work"] for r in res.candidates if "worst_work" in r)


@needs_cc
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_c_export_infeasible_states_get_no_bound(tmp_path, dtype):
    """A QP row no input can move (here x_1 <= 100) is checked from the state alone: beyond it the
    export says LURIE_NET_INFEASIBLE with an infinite bound, as evaluate; at it, no bound either."""
    from _net_helpers import circle_network

    from lurie_cert.fasteval import evaluate_batch
    from lurie_cert.io import load_problem
    from lurie_cert.mpc import QP, as_qp

    qp0 = as_qp(load_problem(ROOT / "examples" / "paper.toml"))
    qp = QP(H=qp0.H, F=qp0.F, G=np.vstack([qp0.G, np.zeros((1, qp0.nu))]),
            S_u=np.vstack([qp0.S_u, [[-0.01, 0.0]]]), w=np.r_[qp0.w, 1.0], m=qp0.m)
    assert list(qp.state_only_rows) == [qp0.G.shape[0]]
    built = circle_network(qp, gain="zero", tol=1e-6 if dtype == "float64" else 1e-4)
    export_c(built, tmp_path / "c", dtype=dtype)
    X = np.vstack([np.random.default_rng(3).uniform(-200, 200, (300, 2)), [[100.0, 0.0], [100.5, 1.0]]])
    layers, status, bound, U = _compile_and_run(tmp_path / "c", X, FLOAT_FLAGS if dtype == "float32" else ())
    ref = evaluate_batch(built, X)
    assert ref.infeasible.any() and (~ref.infeasible).any()
    np.testing.assert_array_equal(status == 3, ref.infeasible)
    assert np.all(np.isinf(bound[ref.infeasible])) and np.isinf(bound[-2])  # x_1 = 100: not proven either way
    assert status[-2] == 2 and status[-1] == 3
    feasible = ~ref.infeasible & (X[:, 0] < 99)
    assert np.all(status[feasible] != 3)
    if dtype == "float64":
        assert np.all(status[feasible] == 0)


@needs_cc
def test_c_export_two_sided_state_bounds_match_evaluate(tmp_path):
    """Two-sided state bounds merge into units whose width lo(x) <= hi(x) the export checks too."""
    from lurie_cert.build import build_network
    from lurie_cert.fasteval import evaluate_batch
    from lurie_cert.mpc import MPCProblem
    from lurie_cert.polish import Polisher

    problem = MPCProblem.from_arrays([[1.0, 1.0], [0.0, 1.0]], [[0.0], [1.0]], np.diag([1.0, 0.0]), [[0.1]],
                                     N=5, u_min=-1, u_max=1, x_min=[-np.inf, -1.0], x_max=[np.inf, 1.0])
    lo, hi = np.array([-4.0, -0.8]), np.array([4.0, 0.8])
    built = build_network(problem, tol=1e-6, box_lo=lo, box_hi=hi, check_samples=100, cache_samples=300).built
    assert Polisher(built.net).width_units.size > 0
    export_c(built, tmp_path / "c")
    X = np.random.default_rng(8).uniform(lo, hi, size=(150, 2))
    layers, status, bound, U = _compile_and_run(tmp_path / "c", X)
    ref = evaluate_batch(built, X)
    assert np.abs(U - ref.U).max() <= 1e-9
    np.testing.assert_array_equal(status == 3, ref.infeasible)
    assert _close_bounds(bound, ref.bound, built.tol)
