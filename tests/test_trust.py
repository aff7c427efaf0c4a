"""The trust chain (issue 9): forged network files, signatures, gains that carry their scaling,
outputs inside the input bounds, one JSON object per outcome, the declared Python version.

A forged field of a network file (its digest recomputed, as a forger would)
must be refused both by ``evaluate`` (exit 2, one line naming the field) and
by ``verify`` (exit 1, the failed check naming the field).  What no
mathematics checks (provenance, the problem being the one you mean) is
reported by ``verify`` as unverified, and a signature or ``--problem``
closes it.
"""

from __future__ import annotations

import ast
import contextlib
import io
import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from lurie_cert.build import build_network
from lurie_cert.cli import main
from lurie_cert.errors import InputError
from lurie_cert.exact import solve_exact
from lurie_cert.io import load_problem
from lurie_cert.mpc import MPCProblem, condense
from lurie_cert.netfile import _digest, load_network, save_network

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
SUITE = ROOT / "examples" / "suite"
BOX = ("-200:200,-200:200", np.array([-200.0, -200.0]), np.array([200.0, 200.0]))
CC = shutil.which("gcc") or shutil.which("cc")


def cli(argv):
    """``(exit code, parsed JSON or None, stdout, stderr)`` of ``lurie-cert ARGV``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    text = out.getvalue()
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        data = None
    return code, data, text, err.getvalue()


@pytest.fixture(scope="module")
def seed():
    return load_problem(PAPER)


@pytest.fixture(scope="module")
def genuine(seed, tmp_path_factory):
    """A network file built by build_network on the seed, and its arrays."""
    d = tmp_path_factory.mktemp("trust")
    res = build_network(seed, tol=1e-6, box_lo=BOX[1], box_hi=BOX[2], check_samples=100)
    path = d / "net.npz"
    save_network(path, res.built)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return path, arrays


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    """Random states of the region, and some far outside it (where the input bounds are active)."""
    X = np.vstack([np.random.default_rng(3).uniform(-200, 200, (300, 2)),
                   np.random.default_rng(4).uniform(-600, 600, (100, 2))])
    path = tmp_path_factory.mktemp("states") / "X.npy"
    np.save(path, X)
    return path, X


def _forge(base, tmp_path, edit, *, name="forged.npz", keep=("signature",)):
    d = {k: v.copy() for k, v in base.items()}
    edit(d)
    d["sha256"] = np.array(_digest(d))  # the documented digest, recomputed: it stops no forger
    path = tmp_path / name
    with open(path, "wb") as fh:
        np.savez(fh, **d)
    return path


def _set(key, value):
    return lambda d: d.__setitem__(key, np.array(value))


def _scale(key, index, factor=1.0, add=0.0):
    def edit(d):
        a = d[key].astype(float).copy()
        a[index] = a[index] * factor + add
        d[key] = a
    return edit


def _labels_from_problem(edit):
    """Apply ``edit`` to the problem's fields, and re-derive the labels, as a careful forger would."""
    def full(d):
        edit(d)
        p = MPCProblem.from_arrays(d["A"], d["B"], d["Q"], d["R"], N=int(d["N"]), P=d["Pcost"],
                                   u_min=d["u_min"], u_max=d["u_max"], x_min=d["x_min"], x_max=d["x_max"])
        d["labels_json"] = np.array(json.dumps(list(condense(p).labels)))
    return full


def _cache_value(d):
    a = d["cache_sets"].copy()
    a[0, 0] = 5
    d["cache_sets"] = a


def _cache_list(d):
    a = d["cache_lists"].copy()
    a[0, 0] = 10 ** 6
    d["cache_lists"] = a


# forged field -> (edit, the field the refusal names)
FORGERIES = {
    "depth = 3": (_set("depth", 3), "depth"),
    "error_bound = 1e-12": (_set("error_bound", 1e-12), "error_bound"),
    "tol = 1e-12": (_set("tol", 1e-12), "depth"),
    "tol = 1e-3": (_set("tol", 1e-3), "depth"),
    "rate x 0.99": (_scale("rate", (), 0.99), "rate/P/T/K"),
    "P[0,0] x 1.001": (_scale("P", (0, 0), 1.001), "rate/P/T/K"),
    "K[0,0] + 1e-3": (_scale("K", (0, 0), add=1e-3), "rate/P/T/K"),
    "T[0] x 1.01": (_scale("T", 0, 1.01), "rate/P/T/K"),
    "scale[0] x 1.01": (_scale("scale", 0, 1.01), "rate/P/T/K"),
    "A[0,0] x 1.01": (_scale("A", (0, 0), 1.01), "rate/P/T/K"),
    "B x 1.5": (_scale("B", (1, 0), 1.5), "rate/P/T/K"),
    "Q[0,0] x 1.5": (_scale("Q", (0, 0), 1.5), "rate/P/T/K"),
    "R x 1.5": (_scale("R", (0, 0), 1.5), "rate/P/T/K"),
    "terminal cost x 1.5": (_scale("Pcost", (0, 0), 1.5), "rate/P/T/K"),
    "u_max + 3 (labels stale)": (_scale("u_max", 0, add=3.0), "labels_json"),
    "N = 9": (_labels_from_problem(_set("N", 9)), "scale"),
    # a larger region: the recomputed depth grows, or at the same depth the bound exceeds the claim
    "region_hi + 100": (_scale("region_hi", 0, add=100.0), ("depth", "error_bound")),
    "region_lo - 0.01": (_scale("region_lo", 0, add=-0.01), ("depth", "error_bound")),
    "polish first 0": (_set("polish", [0, 1, 4]), "polish"),
    "polish 5000 steps": (_set("polish", [1, 1, 5000]), "polish"),
    "cache pattern value": (_cache_value, "cache_sets"),
    "cache pattern shape": (lambda d: d.__setitem__("cache_keys", d["cache_keys"][:, :-1]), "cache_keys"),
    "cache bucket list": (_cache_list, "cache_sets"),
    "labels": (_set("labels_json", json.dumps(["x"] * 20)), "labels_json"),
    "formulation": (_set("formulation", "paper"), "scale"),
    "claim measured": (_set("claim", "measured"), "claim"),
    "version 1": (_set("version", 1), "version"),
}


@pytest.mark.parametrize("forgery", sorted(FORGERIES))
def test_forged_field_is_refused_by_evaluate_and_verify(genuine, states, tmp_path, forgery):
    _, base = genuine
    edit, fields = FORGERIES[forgery]
    fields = (fields,) if isinstance(fields, str) else fields
    path = _forge(base, tmp_path, edit)
    with pytest.raises(InputError, match="refused: (" + "|".join(map(re.escape, fields)) + "):"):
        load_network(path)
    code, data, out, err = cli(["evaluate", path, "--states", states[0], "--json"])
    assert code == 2 and data["status"] == "bad_input" and any(f"refused: {f}:" in data["reason"] for f in fields)
    assert err.count("\n") == 1 and "Traceback" not in err
    code, data, _, _ = cli(["verify", path, "--json"])
    field = data["checks"][-1]["name"]
    assert code == 1 and data["status"] == "refused" and field in fields, data["reason"]
    assert data["checks"][-1] == {"name": field, "ok": False, "detail": data["reason"][len(field) + 2:]}


def test_genuine_file_verifies_and_evaluates(genuine, states):
    path, _ = genuine
    code, data, _, _ = cli(["verify", path, "--json"])
    assert code == 0 and data["status"] == "verified"
    code, data, _, _ = cli(["evaluate", path, "--states", states[0], "--json"])
    assert code == 0 and data["status"] == "ok" and data["reason"] is None


def test_weights_cannot_be_forged_they_are_not_read(genuine, states, tmp_path):
    """The issue's W_f x 1.5 / Y_f x 1.5 / Z_x x 10 / z0 + 5: a v2 file stores no weights. Added as
    extra fields they would change nothing that runs; both evaluate and verify refuse them as
    outside the format."""
    path, base = genuine

    def add_weights(d):
        d["W_f"] = np.full((10, 10), 1.5)
        d["Y_f"] = np.ones((10, 2))
        d["certificate_json"] = np.array(json.dumps({"rate": 1e-3, "error_bound": 1e-12}))

    forged = _forge(base, tmp_path, add_weights)
    with pytest.raises(InputError, match="W_f: is not a field of format version 3"):
        load_network(forged)
    code, data, _, _ = cli(["verify", forged, "--json"])
    assert code == 1 and data["reason"].startswith("W_f:") and "certificate_json" in data["reason"]


def test_scaling_name_must_match_its_vector(genuine, tmp_path):
    _, base = genuine
    forged = _forge(base, tmp_path, _set("scaling", "jacobi"))
    code, data, _, _ = cli(["verify", forged, "--json"])
    assert code == 1 and data["reason"].startswith("scaling:")


def test_self_consistent_forgery_is_true_for_its_own_problem(seed, genuine, states, tmp_path):
    """u_max + 3 with the labels re-derived: every claim now holds, for *another* problem. The
    mathematics cannot know which problem you meant: verify says so, and --problem refuses it."""
    _, base = genuine
    forged = _forge(base, tmp_path, _labels_from_problem(_scale("u_max", 0, add=3.0)))
    built = load_network(forged)
    assert built.problem.u_max[0] == 13.0
    X = states[1][:300]
    U, rep = built.evaluate(X)
    exact = solve_exact(built.problem, X).first_move
    assert np.all(np.abs(U - exact) <= rep.bound + 1e-12)  # the claim is true ... for u_max = 13
    assert np.abs(U).max() > 10.5  # ... which is not the seed's controller
    code, data, _, _ = cli(["verify", forged, "--json"])
    assert code == 0
    assert any(u["name"] == "intended problem" for u in data["unverified"])
    code, data, _, _ = cli(["verify", forged, "--problem", PAPER, "--json"])
    assert code == 1 and data["reason"].startswith("problem:") and "another problem" in data["reason"]
    code, data, _, _ = cli(["verify", genuine[0], "--problem", PAPER, "--json"])
    assert code == 0 and any(c["name"] == "intended problem" and c["ok"] for c in data["checks"])


def test_forged_provenance_loads_and_is_reported_unverified(genuine, tmp_path):
    """Provenance is informational: no mathematics checks it; only a signature protects it (README)."""
    _, base = genuine
    forged = _forge(base, tmp_path, _set("provenance_json", json.dumps({"built_by": "someone else"})))
    assert load_network(forged).provenance == {"built_by": "someone else"}
    code, data, _, _ = cli(["verify", forged, "--json"])
    assert code == 0
    prov = [u for u in data["unverified"] if u["name"] == "provenance"]
    assert prov and "signature" in prov[0]["detail"]
    readme = (ROOT / "README.md").read_text()
    assert "only a signature protects" in readme and "provenance" in readme


# --------------------------------------------------------------------------
# signatures (the optional 'sign' extra)
# --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    d = tmp_path_factory.mktemp("keys")
    out = {}
    for name in ("mine", "other"):
        key = Ed25519PrivateKey.generate()
        (d / f"{name}.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                          serialization.PrivateFormat.PKCS8,
                                                          serialization.NoEncryption()))
        (d / f"{name}.pub.pem").write_bytes(key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
        out[name] = (d / f"{name}.pem", d / f"{name}.pub.pem")
    return out


@pytest.fixture(scope="module")
def signed(keys, tmp_path_factory):
    path = tmp_path_factory.mktemp("signed") / "signed.npz"
    code, data, _, err = cli(["build", PAPER, "--tol", "1e-6", "--state-box", BOX[0], "--samples", "100",
                              "--sign", keys["mine"][0], "--out", path, "--json"])
    assert code == 0 and data["signed"] is True, err
    return path


def test_valid_signature(signed, keys, states):
    code, data, _, _ = cli(["evaluate", signed, "--states", states[0], "--public-key", keys["mine"][1], "--json"])
    assert code == 0 and data["status"] == "ok"
    code, data, _, _ = cli(["verify", signed, "--public-key", keys["mine"][1], "--json"])
    assert code == 0
    ok = {c["name"]: c["detail"] for c in data["checks"] if c["ok"]}
    assert "verifies" in ok["signature"] and "provenance" in ok and "intended problem" in ok
    assert not any(u["name"] in ("provenance", "signature") for u in data["unverified"])
    # signed but no key given: loads, and verify says the signature was not checked
    code, data, _, _ = cli(["verify", signed, "--json"])
    assert code == 0 and any(u["name"] == "signature" and "no --public-key" in u["detail"]
                             for u in data["unverified"])


def test_wrong_key_is_refused(signed, keys, states):
    code, data, _, _ = cli(["evaluate", signed, "--states", states[0], "--public-key", keys["other"][1], "--json"])
    assert code == 2 and "refused: signature:" in data["reason"]
    code, data, _, _ = cli(["verify", signed, "--public-key", keys["other"][1], "--json"])
    assert code == 1 and data["reason"].startswith("signature:")


@pytest.mark.parametrize("edit", ["provenance", "u_max"])
def test_modified_signed_file_is_refused(signed, keys, states, tmp_path, edit):
    with np.load(signed) as z:
        base = {k: z[k] for k in z.files}
    if edit == "provenance":
        change = _set("provenance_json", json.dumps({"built_by": "someone else"}))
    else:  # the self-consistent forgery that mathematics alone cannot see
        change = _labels_from_problem(_scale("u_max", 0, add=3.0))
    forged = _forge(base, tmp_path, change)
    assert "signature" in np.load(forged).files
    code, data, _, _ = cli(["evaluate", forged, "--states", states[0], "--public-key", keys["mine"][1], "--json"])
    assert code == 2 and "refused: signature:" in data["reason"]
    code, data, _, _ = cli(["verify", forged, "--public-key", keys["mine"][1], "--json"])
    assert code == 1 and data["reason"].startswith("signature:")


def test_unsigned_file_or_bad_key_is_refused(genuine, signed, keys, states, tmp_path):
    code, data, _, _ = cli(["evaluate", genuine[0], "--states", states[0], "--public-key", keys["mine"][1],
                            "--json"])
    assert code == 2 and "not signed" in data["reason"]
    code, data, _, _ = cli(["verify", genuine[0], "--public-key", keys["mine"][1], "--json"])
    assert code == 1 and "not signed" in data["reason"]
    bad = tmp_path / "bad.pem"
    bad.write_text("not a key")
    code, data, _, _ = cli(["verify", signed, "--public-key", bad, "--json"])
    assert code == 1 and "PEM" in data["reason"]


# --------------------------------------------------------------------------
# issue 9.8: a raw QP whose first move touches no constraint
# --------------------------------------------------------------------------

@pytest.mark.parametrize("F", [[[0.0, 0.0], [0.0, 0.0]], [[1.0, 0.0], [0.0, 1.0]]])
def test_first_move_free_of_constraints_builds_and_evaluates(tmp_path, F):
    qp = tmp_path / "qp.toml"
    qp.write_text("[qp]\nH = [[1.0, 0.0], [0.0, 2.0]]\nF = " + json.dumps(F) + "\n"
                  "G = [[0.0, 1.0], [0.0, -1.0]]\nS_u = [[0.0, 0.0], [0.0, 0.0]]\nw = [1.0, 1.0]\nm = 1\n")
    net = tmp_path / "net.npz"
    code, data, _, err = cli(["build", qp, "--tol", "1e-6", "--state-box", "-3:3,-3:3", "--out", net,
                              "--samples", "50", "--json"])
    assert code == 0 and data["status"] == "certified", err
    X = np.random.default_rng(0).uniform(-3, 3, (40, 2))
    xs = tmp_path / "x.npy"
    np.save(xs, X)
    code, data, _, err = cli(["evaluate", net, "--states", xs, "--json"])
    assert code == 0 and data["status"] == "ok", err
    # u0* = -(F x)_0 / H_00 whatever u1 does: the constraints bound u1 only
    np.testing.assert_allclose(np.array(data["u"])[:, 0], -(X @ np.array(F).T)[:, 0], atol=1e-6)
    assert data["bound_max"] <= 1e-6
    code, data, _, _ = cli(["verify", net, "--json"])
    assert code == 0


# --------------------------------------------------------------------------
# outputs inside the input bounds
# --------------------------------------------------------------------------

def test_network_and_exact_outputs_stay_inside_the_input_bounds(genuine, states, tmp_path):
    path, _ = genuine
    X = states[1]
    for extra in ([], ["--float32"], ["--fallback", "exact"]):
        code, data, _, _ = cli(["evaluate", path, "--states", states[0], "--json", *extra])
        assert code in (0, 1)
        U = np.array(data["u"])
        assert U.shape == (X.shape[0], 1) and np.all((U >= -10.0) & (U <= 10.0)), extra
        assert np.abs(U).max() == 10.0  # saturated somewhere: the bound is met, not avoided
    code, data, _, _ = cli(["evaluate", PAPER, "--states", states[0], "--exact", "--json"])
    assert code == 0 and data["input_box"] == [[-10.0], [10.0]]
    U = np.array(data["u"])
    assert np.all((U >= -10.0) & (U <= 10.0)) and np.abs(U).max() == 10.0
    # the projection never moves the move away from u*: it agrees with the solver's to rounding
    np.testing.assert_allclose(U, solve_exact(load_problem(PAPER), X).first_move, atol=1e-12, rtol=0)


def test_exact_outputs_of_a_two_input_problem_stay_inside(tmp_path):
    problem = SUITE / "afti16.toml"
    p = load_problem(problem)
    X = np.random.default_rng(1).uniform([-10, -0.5, -5, -10], [10, 0.5, 5, 10], (400, 4))
    xs = tmp_path / "x.npy"
    np.save(xs, X)
    code, data, _, _ = cli(["evaluate", problem, "--states", xs, "--exact", "--json"])
    assert code == 0
    U = np.array(data["u"])
    assert np.all((U >= p.u_min) & (U <= p.u_max))
    raw = solve_exact(p, X).first_move
    assert np.max(raw - p.u_max) > 0 or np.max(p.u_min - raw) > 0  # the solver's rounding leaves the box
    assert np.all(np.abs(U - raw) <= np.abs(raw - np.clip(raw, p.u_min, p.u_max)) + 1e-15)


_DRIVER = r"""
#include <stdio.h>
#include "lurie_net.h"
int main(void) {
    double x[LURIE_NET_N], u[LURIE_NET_M], b;
    for (;;) {
        int i;
        for (i = 0; i < LURIE_NET_N; i++)
            if (scanf("%lf", &x[i]) != 1) return 0;
        lurie_net_evaluate(x, u, &b);
        for (i = 0; i < LURIE_NET_M; i++) printf("%.17g ", u[i]);
        printf("\n");
    }
}
"""


@pytest.mark.skipif(CC is None, reason="no C compiler on this machine")
def test_c_export_stays_inside_the_input_bounds(genuine, states, tmp_path):
    out = tmp_path / "c"
    code, data, _, _ = cli(["export", genuine[0], "--format", "c", "--out", out, "--json"])
    assert code == 0 and data["status"] == "ok"
    (out / "driver.c").write_text(_DRIVER)
    exe = out / "driver"
    proc = subprocess.run([CC, "-std=c99", "-O2", "-I", str(out), str(out / "lurie_net.c"), str(out / "driver.c"),
                           "-o", str(exe), "-lm"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    X = states[1]
    run = subprocess.run([str(exe)], input="\n".join("%.17g %.17g" % tuple(x) for x in X) + "\n",
                         capture_output=True, text=True, timeout=60)
    U = np.array([[float(t) for t in line.split()] for line in run.stdout.splitlines()])
    assert U.shape == (X.shape[0], 1) and np.all((U >= -10.0) & (U <= 10.0)) and np.abs(U).max() == 10.0


def test_onnx_export_stays_inside_the_input_bounds(genuine, states, tmp_path):
    import onnxruntime as ort  # the 'export' extra, installed by 'test'
    out = tmp_path / "net.onnx"
    code, data, _, _ = cli(["export", genuine[0], "--format", "onnx", "--out", out, "--json"])
    assert code == 0 and data["status"] == "ok"
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    U = np.asarray(sess.run(None, {name: states[1].astype(np.float64)})[0])
    assert np.all((U >= -10.0) & (U <= 10.0)) and np.abs(U).max() == 10.0


# --------------------------------------------------------------------------
# gains that carry their network
# --------------------------------------------------------------------------

ROUND_TRIP = [PAPER] + [SUITE / f"{name}.toml" for name in ("seed", "afti16", "double_integrator", "masses",
                                                              "masses_long")]


@pytest.mark.parametrize("problem", ROUND_TRIP, ids=lambda p: p.stem)
def test_synthesize_certify_round_trip(problem, tmp_path):
    from lurie_cert.gainfile import load_gain

    gain = tmp_path / "K.npz"
    code, syn, _, err = cli(["synthesize", problem, "--out", gain, "--json"])
    assert code == 0 and syn["status"] == "certified", err
    code, cert, text, err = cli(["certify", problem, "--gain", gain, "--json"])
    assert code == 0 and cert["status"] == "certified", err
    assert abs(cert["rate"] - syn["rate"]) <= 1e-9
    g = load_gain(gain)
    for d in (syn, cert):
        assert d["scaling"] == g.scaling and "auto" not in d["scaling"]
        np.testing.assert_array_equal(np.array(d["scale"]), g.scale)
    assert cert["gain_source"] == "gain file"
    assert g.rate == syn["rate"] and g.units == syn["units"]


def test_gain_for_another_problem_is_refused(tmp_path):
    gain = tmp_path / "K.npz"
    assert cli(["synthesize", PAPER, "--out", gain, "--json"])[0] == 0
    # another problem and another unit count
    code, data, _, err = cli(["certify", SUITE / "afti16.toml", "--gain", gain, "--json"])
    assert code == 2 and data["status"] == "bad_input"
    assert "another problem" in data["reason"] and "10 units" in data["reason"] and "20" in data["reason"]
    assert err.count("\n") == 1
    # the same unit count, another problem (a different weight)
    other = tmp_path / "other.toml"
    other.write_text(PAPER.read_text().replace("R = [[1.0]]", "R = [[2.0]]"))
    code, data, _, _ = cli(["certify", other, "--gain", gain, "--json"])
    assert code == 2 and "another problem" in data["reason"] and "units" not in data["reason"]
    # a formulation the gain was not made for
    code, data, _, _ = cli(["certify", PAPER, "--gain", gain, "--formulation", "paper", "--json"])
    assert code == 2 and "merged formulation" in data["reason"]


def test_gain_file_scaling_wins_and_says_so(tmp_path):
    gain = tmp_path / "K.npz"
    cli(["synthesize", PAPER, "--out", gain, "--json"])
    code, data, text, _ = cli(["certify", PAPER, "--gain", gain, "--scaling", "jacobi"])
    assert code == 0 and "min-condition (geometric) scaling" in text and "--scaling jacobi ignored" in text
    code, data, _, _ = cli(["certify", PAPER, "--gain", gain, "--scaling", "jacobi", "--json"])
    assert data["scaling"] == "min-condition (geometric)"


def test_bare_matrix_is_certified_under_the_named_scaling(tmp_path):
    from lurie_cert.gainfile import load_gain

    gain = tmp_path / "K.npz"
    _, syn, _, _ = cli(["synthesize", PAPER, "--scaling", "jacobi", "--out", gain, "--json"])
    bare = tmp_path / "K.npy"
    np.save(bare, load_gain(gain).K)
    code, data, text, _ = cli(["certify", PAPER, "--gain", bare, "--scaling", "jacobi"])
    assert code == 0 and "bare matrix" in text and "jacobi scaling" in text
    code, data, _, _ = cli(["certify", PAPER, "--gain", bare, "--scaling", "jacobi", "--json"])
    assert data["gain_source"] == "matrix" and data["scaling"] == "jacobi"
    assert abs(data["rate"] - syn["rate"]) <= 1e-9
    # the same matrix under another scaling is another network: it certifies another rate
    code, other, _, _ = cli(["certify", PAPER, "--gain", bare, "--scaling", "none", "--json"])
    assert other["scaling"] == "none" and (other["rate"] is None or abs(other["rate"] - syn["rate"]) > 1e-3)


def test_synthesize_writes_gain_files_only(tmp_path):
    code, data, _, err = cli(["synthesize", PAPER, "--out", tmp_path / "K.npy", "--json"])
    assert code == 2 and ".npz" in data["reason"] and not (tmp_path / "K.npy").exists()
    gain = tmp_path / "K.npz"
    cli(["synthesize", PAPER, "--out", gain, "--json"])
    xs = tmp_path / "x.npy"
    np.save(xs, np.zeros((1, 2)))
    code, data, _, _ = cli(["evaluate", PAPER, "--states", xs, "--depth", "5", "--gain", gain, "--json"])
    assert code == 2 and "gain file" in data["reason"]


@pytest.mark.parametrize("argv, names", [
    (["certify", PAPER], {"jacobi", "min-condition (arithmetic)"}),
    (["certify", PAPER, "--scaling", "jacobi"], {"jacobi"}),
    (["certify", PAPER, "--scaling", "none"], {"none"}),
    (["synthesize", PAPER], {"jacobi", "min-condition (geometric)"}),
    (["synthesize", PAPER, "--scaling", "none"], {"none"}),
])
def test_output_names_the_scaling_used(argv, names):
    code, data, _, _ = cli([*argv, "--json"])
    assert code == 0 and data["scaling"] in names and len(data["scale"]) == data["units"]
    code, _, text, _ = cli(argv)
    assert "auto" not in text.split("\n")[0] and f"{data['scaling']} scaling" in text


# --------------------------------------------------------------------------
# one JSON object with status and reason for every outcome
# --------------------------------------------------------------------------

def _outcome(argv, code, status):
    c, data, out, err = cli([*argv, "--json"])
    assert c == code, (argv, err)
    assert isinstance(data, dict) and out.count("\n") == 1, out
    assert data["status"] == status and "reason" in data, data
    if status not in ("ok", "certified", "verified"):
        assert data["reason"], data
    return data


def test_json_outcomes_condense_evaluate(states, genuine, tmp_path):
    _outcome(["condense", PAPER], 0, "ok")
    _outcome(["condense", tmp_path / "missing.toml"], 2, "bad_input")
    _outcome(["evaluate", PAPER, "--states", states[0], "--exact"], 0, "ok")
    _outcome(["evaluate", PAPER, "--states", states[0], "--depth", "20"], 0, "ok")
    _outcome(["evaluate", genuine[0], "--states", states[0]], 0, "ok")
    _outcome(["evaluate", genuine[0], "--states", states[0], "--tol", "1e-14"], 1, "uncertified")
    _outcome(["evaluate", genuine[0], "--states", tmp_path / "missing.npy"], 2, "bad_input")


def test_json_outcomes_certify_synthesize(tmp_path):
    _outcome(["certify", PAPER], 0, "certified")
    _outcome(["certify", PAPER, "--formulation", "paper", "--gain", "-0.9"], 1, "not_certified")
    _outcome(["certify", ROOT / "examples" / "heavy_ball.toml"], 0, "certified")
    _outcome(["certify", PAPER, "--gain", "nonsense"], 2, "bad_input")
    _outcome(["synthesize", PAPER, "--structure", "scalar"], 0, "certified")
    data = _outcome(["synthesize", PAPER, "--formulation", "paper"], 1, "not_certified")
    assert data["certified"] is False


def test_json_outcomes_build_export_recover_verify(genuine, tmp_path, monkeypatch):
    import lurie_cert.build
    from lurie_cert.errors import NotCertifiable

    out = tmp_path / "n.npz"
    _outcome(["build", PAPER, "--tol", "1e-6", "--state-box", BOX[0], "--samples", "50", "--out", out], 0,
             "certified")
    out.unlink()
    _outcome(["build", PAPER, "--tol", "-1", "--state-box", BOX[0], "--out", out], 2, "bad_input")
    with monkeypatch.context() as mp:
        def refuse(*a, **k):
            raise NotCertifiable("no candidate gain meets the tolerance")

        mp.setattr(lurie_cert.build, "build_network", refuse)
        data = _outcome(["build", PAPER, "--tol", "1e-6", "--state-box", BOX[0], "--out", out], 1,
                        "not_certified")
        assert data["certified"] is False and not out.exists()
    _outcome(["export", genuine[0], "--format", "c", "--out", tmp_path / "c"], 0, "ok")
    _outcome(["export", tmp_path / "missing.npz", "--format", "c", "--out", tmp_path / "c2"], 2, "bad_input")
    _outcome(["recover", "--model", tmp_path / "missing.toml", "--samples", tmp_path / "s.csv"], 2, "bad_input")
    _outcome(["verify", genuine[0]], 0, "verified")
    _outcome(["verify", tmp_path / "missing.npz"], 2, "bad_input")
    _outcome(["nonsense-command"], 2, "bad_input")


def test_json_outcomes_example(monkeypatch, tmp_path):
    from lurie_cert import paper_example as paper

    monkeypatch.setattr(paper, "run_report", lambda out, **kw: {"certified": True, "text": "report"})
    _outcome(["example", "paper", "--out", tmp_path / "r"], 0, "ok")
    monkeypatch.setattr(paper, "run_report", lambda out, **kw: {"certified": False, "text": "report"})
    _outcome(["example", "paper", "--out", tmp_path / "r"], 1, "not_certified")
    f = tmp_path / "file"
    f.write_text("")
    _outcome(["example", "paper", "--out", f], 2, "bad_input")


def test_json_solver_failure_and_internal_error(monkeypatch):
    from lurie_cert import certify_network as cn
    from lurie_cert.errors import SolverFailure

    def fail(*a, **k):
        raise SolverFailure("Clarabel: numerical error")

    monkeypatch.setattr(cn, "certify_network", fail)
    data = _outcome(["certify", PAPER], 1, "solver_failure")
    assert "Clarabel" in data["reason"]

    def bug(*a, **k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cn, "certify_network", bug)
    c, data, _, err = cli(["certify", PAPER, "--json"])
    assert c == 1 and data == {"status": "internal_error", "reason": "RuntimeError: a bug"}
    assert "Traceback" in err


# --------------------------------------------------------------------------
# the declared Python version is honest
# --------------------------------------------------------------------------

#: Standard-library modules newer than 3.8, with the version that introduced them.
_NEW_STDLIB = {"zoneinfo": (3, 9), "graphlib": (3, 9), "tomllib": (3, 11), "wsgiref.types": (3, 12)}


def test_declared_python_minimum_matches_the_code():
    spec = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    m = re.fullmatch(r">=\s*3\.(\d+)", spec.strip())
    assert m, f"requires-python should be '>=3.X', found {spec!r}"
    declared = (3, int(m.group(1)))
    needed = (3, 8)
    for path in sorted((ROOT / "lurie_cert").rglob("*.py")):
        src = path.read_text()
        # the syntax must parse as the declared minimum version's
        tree = ast.parse(src, filename=str(path), feature_version=declared)
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                if name in _NEW_STDLIB:
                    needed = max(needed, _NEW_STDLIB[name])
    assert needed == (3, 11)  # tomllib, in lurie_cert/io.py
    assert declared >= needed, f"requires-python {spec} but the code needs {needed}"
    assert declared == needed, f"requires-python {spec} is stricter than the code needs ({needed})"
    assert sys.version_info[:2] >= declared


def test_a_box_of_the_wrong_size_is_refused_before_anything_is_written(seed, tmp_path):
    """Issue 9.4: build_network(box_hi=[200]) on a 2-state problem used to write an unreadable file."""
    with pytest.raises(InputError, match="2 intervals"):
        build_network(seed, tol=1e-6, box_lo=[-200.0], box_hi=[200.0], check_samples=10)
    out = tmp_path / "n.npz"
    code, data, _, _ = cli(["build", PAPER, "--tol", "1e-6", "--state-box", "-200:200", "--out", out, "--json"])
    assert code == 2 and data["status"] == "bad_input" and not out.exists()
