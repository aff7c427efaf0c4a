"""Batched certified evaluation: the fast path against the numpy reference.

The reference is ``_reference`` below, a plain numpy loop; the
fast path (``lurie_cert.fasteval``: compiled kernel, numpy fallback) must
run the same layers and take the same exit decisions.  Soundness is checked
against the exact MPC law (``solve_exact``): every reported bound must hold.

Networks: the seed example (examples/paper.toml), merged, Jacobi scaling,
with a circle certificate built here (synthesis is not needed for that):
K = 0 with P = I, rate ||D|| (1 + 1e-6), T = 2 rate^2 I; and a small full
gain K with P = I and T found by a small LMI.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lurie_cert.bounds import _sqrtm_psd, box_vertices, input_error_gains
from lurie_cert.cli import main
from lurie_cert.exact import solve_exact
from lurie_cert.fasteval import evaluate_batch, float32_error_effect, kernel_status
from lurie_cert.netfile import load_network
from lurie_cert.polish import Polisher

from _net_helpers import BOX, net_files, problem  # noqa: F401 (fixtures)


@pytest.fixture(scope="module")
def nets(net_files):
    return {k: load_network(v) for k, v in net_files.items()}


def _states(seed, count, scale=BOX):
    return np.random.default_rng(seed).uniform(-scale, scale, (count, 2))


import os  # noqa: E402
import shutil  # noqa: E402

# The kernel tests run wherever a C compiler exists (the install compiled the kernel); there a kernel
# that did not build is a failure (test_kernel_builds_where_a_compiler_exists), not a skip.
HAVE_CC = bool(os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc"))
needs_kernel = pytest.mark.skipif(not HAVE_CC, reason="no C compiler on this machine")


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler on this machine")
def test_kernel_builds_where_a_compiler_exists():
    status = kernel_status()
    assert status["available"], f"the C kernel did not build: {status['reason']}"


def _reference(built, X, tol, early_exit, dtype):
    """Plain numpy evaluation with the exit rule, written independently of fasteval.

    Layers only (the networks here have the polish off); the first move is
    clipped onto the input bounds, and a state that reaches the cap also
    gets the duality-gap bound of its last iterate (``Polisher.certify``,
    tested against the exact MPC in test_polish.py) where that is smaller.
    """
    net = built.net
    A1, B1, C1, c0 = built.layer_matrices(dtype=dtype)
    Xd = X.astype(dtype)
    zeta = Xd @ C1 + c0
    lo, hi = net.thresholds(X)
    lo, hi = lo.astype(dtype), hi.astype(dtype)
    k_zero = not np.any(built.gain)
    V = np.zeros((X.shape[0], net.n_units), dtype=dtype)
    layers = np.full(X.shape[0], built.depth, dtype=np.int32)
    bound = np.full(X.shape[0], built.error_bound)
    capped = np.zeros(X.shape[0], dtype=bool)
    if not early_exit or built.depth == 0:
        for _ in range(built.depth):
            S = V - np.clip(V, lo, hi)
            V = S @ B1 + zeta if k_zero else V @ A1 + S @ B1 + zeta
    else:
        R = _sqrtm_psd(built.P).astype(dtype)
        c = float(input_error_gains(np.asarray(net.Wf)[: net.m], built.P).max())
        factor = c * built.rate / (1 - built.rate)
        idx = np.arange(X.shape[0])
        Va, za, la, ha = V, zeta, lo, hi
        out_V = V
        for j in range(1, built.depth + 1):
            S = Va - np.clip(Va, la, ha)
            Vn = S @ B1 + za if k_zero else Va @ A1 + S @ B1 + za
            b = factor * np.linalg.norm((Vn - Va) @ R, axis=1)
            done = b <= tol
            if j == built.depth:
                capped[idx[~done]] = True
                done[:] = True
            if done.any():
                ids = idx[done]
                out_V[ids] = Vn[done]
                layers[ids] = j
                # the a priori bound also holds; report the smaller
                bound[ids] = np.minimum(b[done], built.error_bound if j == built.depth else np.inf)
                keep = ~done
                idx, Va, za, la, ha = idx[keep], Vn[keep], za[keep], la[keep], ha[keep]
                if idx.size == 0:
                    break
            else:
                Va = Vn
        V = out_V
    S = (V - np.clip(V, lo, hi)).astype(np.float64)
    U = X @ np.asarray(net.Yf)[: net.m].T + S @ np.asarray(net.Wf)[: net.m].T
    U = np.clip(U, built.problem.u_min, built.problem.u_max)
    if capped.any():
        Ub, bg = Polisher(net).certify(X[capped], S[capped])
        better = bg < bound[capped]
        ids = np.flatnonzero(capped)[better]
        bound[ids], U[ids] = bg[better], Ub[better, : net.m]
    return U, layers, bound


# --------------------------------------------------------------------------
# same mathematics as the reference
# --------------------------------------------------------------------------

@pytest.mark.parametrize("backend", [pytest.param("c", marks=needs_kernel), "numpy"])
@pytest.mark.parametrize("gain", ["zero", "full"])
@pytest.mark.parametrize("early_exit", [True, False])
def test_float64_matches_reference(nets, backend, gain, early_exit):
    built = nets[gain]
    X = _states(1, 3000)
    Ur, Lr, Br = _reference(built, X, built.tol, early_exit, np.float64)
    res = evaluate_batch(built, X, early_exit=early_exit, backend=backend)
    assert res.backend == backend
    scale = max(1.0, np.abs(Ur).max())
    assert np.abs(res.U - Ur).max() <= 1e-12 * scale
    np.testing.assert_array_equal(res.layers, Lr)
    np.testing.assert_allclose(res.bound, Br, rtol=1e-5, atol=0)
    if early_exit:
        assert res.layers.min() < built.depth  # the early exit really happens
    else:
        assert np.all(res.layers == built.depth)


@needs_kernel
def test_chunks_and_threads_do_not_change_results(nets):
    built = nets["full"]
    X = _states(2, 1001)
    a = evaluate_batch(built, X, chunk=65536, threads=1, backend="c")
    b = evaluate_batch(built, X, chunk=7, threads=3, backend="c")
    np.testing.assert_array_equal(a.U, b.U)
    np.testing.assert_array_equal(a.layers, b.layers)
    np.testing.assert_array_equal(a.bound, b.bound)


def test_evaluate_method_uses_the_same_path(nets):
    built = nets["zero"]
    X = _states(3, 500)
    U, rep = built.evaluate(X)
    res = evaluate_batch(built, X)
    np.testing.assert_array_equal(U, res.U)
    np.testing.assert_array_equal(rep.layers, res.layers)
    assert rep.depth == built.depth


# --------------------------------------------------------------------------
# soundness against the exact MPC law
# --------------------------------------------------------------------------

@pytest.mark.parametrize("gain", ["zero", "full"])
def test_bounds_hold_against_exact_mpc(problem, nets, gain):
    built = nets[gain]
    X = np.vstack([_states(4, 400), box_vertices(np.full(2, -BOX), np.full(2, BOX))])
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    res = evaluate_batch(built, X)
    err = np.abs(res.U - exact).max(axis=1)
    assert np.all(err <= res.bound + 1e-12)
    assert np.all(res.bound <= built.tol)  # inside the region: within tolerance
    assert np.all(res.layers <= built.depth)


def test_outside_region_keeps_a_posteriori_bound(problem, nets):
    built = nets["zero"]
    X = np.array([[350.0, -320.0], [-600.0, 10.0], [20.0, 30.0]])
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    for backend in ["numpy"] + (["c"] if HAVE_CC else []):
        for early_exit in (True, False):
            res = evaluate_batch(built, X, early_exit=early_exit, backend=backend)
            np.testing.assert_array_equal(res.inside, [False, False, True])
            err = np.abs(res.U - exact).max(axis=1)
            assert np.all(np.isfinite(res.bound))
            assert np.all(err <= res.bound + 1e-12)
            if not early_exit:  # the a priori bound is only claimed inside the region
                assert res.bound[2] == built.error_bound
                assert np.all(res.bound[:2] != built.error_bound)


@pytest.mark.parametrize("backend", [pytest.param("c", marks=needs_kernel), "numpy"])
def test_float32_bound_includes_rounding(problem, nets, backend):
    built = nets["zero"]
    X = _states(5, 300)
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    r32 = evaluate_batch(built, X, dtype=np.float32, backend=backend)
    r64 = evaluate_batch(built, X, backend=backend)
    assert r32.dtype == "float32"
    err32 = np.abs(r32.U - exact).max(axis=1)
    assert np.all(err32 <= r32.bound * (1 + 1e-9))  # honest: holds for the float32 output
    # float32 cannot reach 1e-6 on this example: the honest bound says so
    assert r32.bound.max() > built.tol
    effect, k = float32_error_effect(built, X, r32.U, sample=100)
    assert k == 100 and 0 < effect <= r32.bound.max()
    assert np.abs(r32.U - r64.U).max() <= r32.bound.max() + r64.bound.max()


def test_bad_arguments_are_refused(nets):
    from lurie_cert.errors import InputError

    built = nets["zero"]
    with pytest.raises(InputError, match="columns"):
        evaluate_batch(built, np.zeros((3, 5)))
    with pytest.raises(InputError, match="tol"):
        evaluate_batch(built, np.zeros((3, 2)), tol=-1.0)
    with pytest.raises(InputError, match="dtype"):
        evaluate_batch(built, np.zeros((3, 2)), dtype=np.int32)
    with pytest.raises(InputError, match="backend"):
        evaluate_batch(built, np.zeros((3, 2)), backend="gpu")


def test_kernel_falls_back_to_numpy_and_says_why(tmp_path):
    """With the kernel disabled the numpy path runs, and the status carries the reason (fresh interpreter)."""
    code = ("import numpy as np; from lurie_cert import fasteval as f; s = f.kernel_status(); "
            "print(s['available'], s['reason'])")
    env = {"LURIE_CERT_NO_KERNEL": "1", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "disabled", "by", "LURIE_CERT_NO_KERNEL"]


# --------------------------------------------------------------------------
# the CLI
# --------------------------------------------------------------------------

def _cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_evaluate_network(net_files, nets, tmp_path, capsys):
    X = np.vstack([_states(6, 50), [[400.0, 0.0]]])
    np.save(tmp_path / "x.npy", X)
    code, out, err = _cli(capsys, "evaluate", net_files["zero"], "--states", tmp_path / "x.npy",
                          "--json", "--report", tmp_path / "r.csv")
    assert code == 0, err
    data = json.loads(out)
    U, rep = nets["zero"].evaluate(X)
    np.testing.assert_allclose(np.array(data["u"]), U, rtol=0, atol=1e-12)
    assert data["apriori_depth"] == nets["zero"].depth
    assert data["layers_max"] == rep.layers.max()
    assert data["layers_mean"] == pytest.approx(rep.layers.mean())
    assert data["bound_max"] == pytest.approx(rep.bound.max())
    assert data["outside_region"] == 1
    assert "float32_error_effect" not in data
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert lines[0] == "state,layers,bound,method,inside_region,status"
    rows = [line.split(",") for line in lines[1:]]
    assert len(rows) == 51
    np.testing.assert_array_equal([int(r[1]) for r in rows], rep.layers)
    assert {r[3] for r in rows} <= {"network", "polished"}
    assert {r[5] for r in rows} <= {"certified", "polished"}
    assert data["infeasible"] == 0 and data["statuses"]["uncertified"] == 0
    np.testing.assert_array_equal([int(r[4]) for r in rows], [1] * 50 + [0])


def test_cli_output_float32_and_json_report(net_files, tmp_path, capsys):
    X = _states(7, 40)
    np.savetxt(tmp_path / "x.csv", X, delimiter=",")
    code, out, err = _cli(capsys, "evaluate", net_files["zero"], "--states", tmp_path / "x.csv",
                          "--json", "--float32", "--output", tmp_path / "u.npy",
                          "--report", tmp_path / "r.json", "--tol", "1e-3")
    assert code == 0, err
    data = json.loads(out)
    assert "u" not in data
    assert data["dtype"] == "float32" and data["tol"] == 1e-3
    assert data["float32_error_effect"] > 0
    U = np.load(tmp_path / "u.npy")
    assert U.shape == (40, 1)
    rep = json.loads((tmp_path / "r.json").read_text())
    assert len(rep["layers"]) == 40 and max(rep["bound"]) == pytest.approx(data["bound_max"])


def _tampered(src, dst, *, recompute_digest):
    from lurie_cert.netfile import _digest

    with np.load(src, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["K"] = d["K"].copy()
    d["K"][0, 0] += 0.5  # breaks the contraction certificate
    if recompute_digest:
        d["sha256"] = np.array(_digest(d))
    np.savez(dst, **d)


@pytest.mark.parametrize("kind", ["random", "truncated", "weight", "weight+digest", "missing"])
def test_cli_refuses_corrupt_network(net_files, tmp_path, capsys, kind):
    bad = tmp_path / "bad.npz"
    raw = Path(net_files["zero"]).read_bytes()
    if kind == "random":
        bad.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "truncated":
        bad.write_bytes(raw[: len(raw) // 2])
    elif kind == "weight":
        _tampered(net_files["zero"], bad, recompute_digest=False)
    elif kind == "weight+digest":
        _tampered(net_files["zero"], bad, recompute_digest=True)
    else:
        bad = tmp_path / "nothere.npz"
    np.save(tmp_path / "x.npy", _states(8, 5))
    # "random" and "truncated" are not recognisable as network files: refused as (bad) problem files
    code, out, err = _cli(capsys, "evaluate", bad, "--states", tmp_path / "x.npy",
                          "--output", tmp_path / "u.npy")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "u.npy").exists()


def test_cli_bad_destinations_leave_nothing(net_files, tmp_path, capsys):
    np.save(tmp_path / "x.npy", _states(9, 5))
    code, _, err = _cli(capsys, "evaluate", net_files["zero"], "--states", tmp_path / "x.npy",
                        "--output", tmp_path / "no" / "u.npy")
    assert code == 2 and "does not exist" in err
    code, _, err = _cli(capsys, "evaluate", net_files["zero"], "--states", tmp_path / "x.npy",
                        "--output", tmp_path / "u.npy", "--report", tmp_path / "r.txt")
    assert code == 2 and "--report" in err
    assert not (tmp_path / "u.npy").exists()
    code, _, err = _cli(capsys, "evaluate", net_files["zero"], "--states", tmp_path / "x.npy",
                        "--depth", "5")
    assert code == 2 and "--depth" in err


def test_evaluate_network_imports_numpy_alone(net_files, tmp_path):
    """Issue 14: the deployment path (evaluate NET.npz) loads no scipy, CVXPY or Clarabel, so that it
    starts fast; measured start-up figures are in reports/benchmarks.md."""
    np.save(tmp_path / "x.npy", _states(12, 3))
    code = ("import sys\n"
            "from lurie_cert.cli import main\n"
            f"rc = main(['evaluate', {str(net_files['polish'])!r}, '--states', {str(tmp_path / 'x.npy')!r},"
            f" '--output', {str(tmp_path / 'u.npy')!r}])\n"
            "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'cvxpy', 'clarabel', 'scs'})\n"
            "print(rc, heavy)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[-2] == "0 []", out.stdout
