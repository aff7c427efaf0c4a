"""``lurie-cert verify``: certificate documents (schema lurie-cert-certificate/1) and network files.

The documents are the real JSON of ``certify``, ``synthesize`` and ``build``;
each must verify as written and be refused after a one-entry change to P or
K (a certificate at the vertex lower bound is tight, so any real change
breaks the LMI; an off-diagonal change breaks P's symmetry).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lurie_cert.cli import main
from lurie_cert.errors import InputError
from lurie_cert.verify import SCHEMA, verify_certificate, verify_file

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
SUITE = ROOT / "examples" / "suite"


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
def docs(tmp_path_factory):
    """Certificate documents written by the commands, and a built network file."""
    d = tmp_path_factory.mktemp("docs")
    out = {}
    for name, argv in {
        "certify": ["certify", PAPER, "--json"],
        "certify_gain": ["certify", PAPER, "--gain", "0.3", "--scaling", "jacobi", "--json"],
        "synthesize": ["synthesize", PAPER, "--out", d / "K.npz", "--json"],
        "build": ["build", PAPER, "--tol", "1e-6", "--state-box", "-200:200,-200:200", "--samples", "100",
                  "--out", d / "net.npz", "--json"],
        "lurie_zf": ["certify", ROOT / "examples" / "heavy_ball.toml", "--multiplier", "zames-falb",
                     "--fir-order", "2", "--json"],
        "regional": ["certify", SUITE / "double_integrator_velocity.toml", "--json"],
    }.items():
        code, data, text, err = cli(argv)
        # a regional certificate is not one of the network: exit 1, status "regional"
        assert code == (1 if name == "regional" else 0), (name, err)
        assert data["status"] == ("regional" if name == "regional" else "certified")
        path = d / f"{name}.json"
        path.write_text(text)
        out[name] = (path, data)
    out["net"] = d / "net.npz"
    out["gain"] = d / "K.npz"
    return out


def _write(tmp_path, doc, name="doc.json"):
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("name", ["certify", "certify_gain", "synthesize", "build", "lurie_zf", "regional"])
def test_documents_as_written_verify(docs, name):
    path, data = docs[name]
    assert data["schema"] == SCHEMA
    code, res, text, err = cli(["verify", path, "--json"])
    assert code == 0, res
    assert res["status"] == "verified" and res["verified"] is True and res["reason"] is None
    names = {c["name"] for c in res["checks"]}
    assert "LMI" in names or any(n.endswith(" LMI") for n in names)
    if data["kind"] == "network":
        assert {"problem", "weights"} <= names
    code, _, text, _ = cli(["verify", path])
    assert code == 0 and "VERIFIED" in text and "margin" in text


def test_document_names_the_network_exactly(docs):
    _, d = docs["synthesize"]
    for key in ("D", "gain", "scale", "formulation", "lyapunov", "multiplier", "rate", "problem", "fingerprint"):
        assert d.get(key) is not None, key
    assert d["scaling"] == "min-condition (geometric)" and len(d["scale"]) == d["units"] == 10
    assert d["multiplier"]["coefficients"]["T"] and d["problem"]["source"] == "mpc"
    _, b = docs["build"]
    assert b["depth"] > 0 and b["state_box"] == [[-200.0, -200.0], [200.0, 200.0]]


def _edit(doc, path, f):
    """``doc`` with the entry at ``path`` (keys/indices) replaced by ``f(entry)``."""
    e = copy.deepcopy(doc)
    target = e
    for k in path[:-1]:
        target = target[k]
    target[path[-1]] = f(target[path[-1]])
    return e


ONE_ENTRY = {
    "P diagonal": (("lyapunov", 0, 0), lambda v: v * 1.001),
    "P last diagonal": (("lyapunov", -1, -1), lambda v: v * 0.999),
    "P off-diagonal": (("lyapunov", 0, 1), lambda v: v + 1e-3),
    "K diagonal": (("gain", 0, 0), lambda v: v + 1e-3),
    "K off-diagonal": (("gain", 2, 3), lambda v: v + 1e-3),
    "rate": (("rate",), lambda v: v * 0.999),
    "T": (("multiplier", "coefficients", "T", 0), lambda v: v * 1.01),
    "D": (("D", 0, 0), lambda v: v + 1e-6),
    "scale": (("scale", 0), lambda v: v * 1.01),
    "problem A": (("problem", "A", 0, 0), lambda v: v * 1.01),
}


@pytest.mark.parametrize("name", ["certify", "synthesize", "build"])
@pytest.mark.parametrize("edit", sorted(ONE_ENTRY))
def test_one_entry_change_is_refused(docs, tmp_path, name, edit):
    _, doc = docs[name]
    key, f = ONE_ENTRY[edit]
    forged = _edit(doc, key, f)
    code, res, _, _ = cli(["verify", _write(tmp_path, forged), "--json"])
    assert code == 1 and res["status"] == "refused" and res["verified"] is False, (edit, res)
    assert res["reason"] and not res["checks"][-1]["ok"]


@pytest.mark.parametrize("edit", ["depth", "tol", "error_bound", "state_box"])
def test_forged_depth_arithmetic_in_build_json_is_refused(docs, tmp_path, edit):
    _, doc = docs["build"]
    forged = copy.deepcopy(doc)
    if edit == "depth":
        forged["depth"] = 3
    elif edit == "tol":
        forged["tol"] = 1e-12
    elif edit == "error_bound":
        forged["error_bound"] = doc["tol"] * 2
    else:
        forged["state_box"] = [[-400.0, -400.0], [400.0, 400.0]]
    code, res, _, _ = cli(["verify", _write(tmp_path, forged), "--json"])
    assert code == 1 and res["checks"][-1]["name"] in ("depth", "error_bound"), res


def test_zames_falb_lags_are_checked(docs, tmp_path):
    _, doc = docs["lurie_zf"]
    assert doc["multiplier"]["effective_order"] == 2 and len(doc["lyapunov"]) == 6
    neg = _edit(doc, ("multiplier", "coefficients", "causal", 0, 0), lambda v: -1.0)
    code, res, _, _ = cli(["verify", _write(tmp_path, neg), "--json"])
    assert code == 1 and "negative" in res["reason"]
    big = _edit(doc, ("multiplier", "coefficients", "causal", 0, 0), lambda v: v + 10 * max(doc["multiplier"]["coefficients"]["h0"]))
    code, res, _, _ = cli(["verify", _write(tmp_path, big), "--json"])
    assert code == 1 and "sum condition" in res["reason"]


def test_regional_groups_are_checked(docs, tmp_path):
    _, doc = docs["regional"]
    groups = doc["region"]["active_sets"]
    assert all("active_units" in g and ("T" in g or not g["certified"]) for g in groups)
    # below the spectral radius of the local dynamics no certificate exists: the LMI must fail
    k = int(np.argmax([g["lower_bound"] for g in groups]))
    lb = groups[k]["lower_bound"]
    assert 0.5 < lb < groups[k]["rate"]
    forged = _edit(doc, ("region", "active_sets", k, "rate"), lambda v: 0.9 * lb)
    code, res, _, _ = cli(["verify", _write(tmp_path, forged), "--json"])
    assert code == 1 and f"active_sets[{k}]" in res["reason"] and "LMI" in res["reason"], res["reason"]
    forged = _edit(doc, ("region", "active_sets", 0, "lyapunov", 0, 0), lambda v: -v)
    code, res, _, _ = cli(["verify", _write(tmp_path, forged), "--json"])
    assert code == 1 and "positive definite" in res["reason"]
    slower = max(g["rate"] for g in groups if g["certified"])
    forged = _edit(doc, ("region", "local_rate_max"), lambda v: 0.5 * slower)
    code, res, _, _ = cli(["verify", _write(tmp_path, forged), "--json"])
    assert code == 1 and "local_rate_max" in res["reason"]
    forged = _edit(doc, ("rate",), lambda v: 0.5 * slower)  # a top-level rate would read as global
    code, res, _, _ = cli(["verify", _write(tmp_path, forged), "--json"])
    assert code == 1 and res["reason"].startswith("rate")
    code, res, _, _ = cli(["verify", docs["regional"][0], "--json"])
    assert any(u["name"] == "region" for u in res["unverified"])


def test_claims_without_certificate_and_other_schemas(docs, tmp_path):
    _, doc = docs["certify"]
    code, res, _, _ = cli(["verify", _write(tmp_path, {**doc, "certified": False, "reason": "x"}), "--json"])
    assert code == 1 and res["reason"].startswith("certified")
    code, res, _, _ = cli(["verify", _write(tmp_path, {**doc, "schema": "lurie-cert-certificate/9"}), "--json"])
    assert code == 1 and res["reason"].startswith("schema")
    no_p = {k: v for k, v in doc.items() if k != "lyapunov"}
    code, res, _, _ = cli(["verify", _write(tmp_path, no_p), "--json"])
    assert code == 1 and res["reason"] == "lyapunov: missing"


@pytest.mark.parametrize("case", ["missing", "not json", "no schema", "directory", "other npz", "gain file"])
def test_unreadable_exits_2(docs, tmp_path, case):
    if case == "missing":
        path = tmp_path / "nope.json"
    elif case == "not json":
        path = tmp_path / "x.json"
        path.write_text("{not json")
    elif case == "no schema":
        path = _write(tmp_path, {"rate": 0.5})
    elif case == "directory":
        path = tmp_path
    elif case == "other npz":
        path = tmp_path / "w.npz"
        np.savez(path, W=np.eye(2))
    else:
        path = docs["gain"]
    code, res, _, err = cli(["verify", path, "--json"])
    assert code == 2 and res["status"] == "bad_input" and res["reason"]
    assert err.count("\n") == 1 and "Traceback" not in err


def test_library_refuses_non_documents():
    with pytest.raises(InputError, match="schema"):
        verify_certificate({"rate": 0.5})
    with pytest.raises(InputError, match="no such file"):
        verify_file("/nonexistent/cert.json")


def test_genuine_network_file_verifies_and_reports_what_is_unverified(docs):
    code, res, text, _ = cli(["verify", docs["net"], "--json"])
    assert code == 0 and res["status"] == "verified"
    names = [c["name"] for c in res["checks"]]
    for need in ("digest", "problem", "weights", "LMI", "Lyapunov", "multiplier", "depth", "fields"):
        assert need in names, need
    unverified = {u["name"] for u in res["unverified"]}
    assert {"provenance", "signature"} <= unverified
    assert res["claim"]["depth"] == docs["build"][1]["depth"]
    assert res["claim"]["rate"] == docs["build"][1]["rate"]


def test_verify_imports_no_cvxpy(docs):
    """The verifier runs in numpy (and scipy.sparse) alone: no CVXPY, no SDP solver."""
    files = [str(docs["net"])] + [str(docs[k][0]) for k in ("certify", "synthesize", "build", "lurie_zf",
                                                              "regional")]
    code = (
        "import sys\n"
        "from lurie_cert.verify import verify_file\n"
        f"for f in {files!r}:\n"
        "    assert verify_file(f).verified, f\n"
        "from lurie_cert.cli import main\n"
        f"assert main(['verify', {files[0]!r}]) == 0\n"
        "bad = [m for m in ('cvxpy', 'clarabel', 'scs') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "print('ok')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("ok")


def test_measured_network_build_json_and_file(tmp_path):
    """A state-constrained build (issue 8) claims no convergence certificate: its JSON has nothing
    to verify (exit 1, saying so), its file verifies as 'measured', and its outputs stay in bounds."""
    problem = SUITE / "double_integrator_velocity.toml"
    net = tmp_path / "m.npz"
    code, data, text, err = cli(["build", problem, "--tol", "1e-6", "--state-box", "-15:15,-1.5:1.5",
                                 "--samples", "100", "--out", net, "--json"])
    assert code == 0 and data["claim"] == "measured" and data["status"] == "measured", err
    doc = _write(tmp_path, data)
    code, res, _, _ = cli(["verify", doc, "--json"])
    assert code == 1 and "measured network" in res["reason"]
    code, res, _, _ = cli(["verify", net, "--json"])
    assert code == 0 and res["claim"]["claim"] == "measured"
    assert any(c["name"] == "claim" and "not a certificate" in c["detail"] for c in res["checks"])
    X = np.random.default_rng(5).uniform([-15, -1.5], [15, 1.5], (200, 2))
    xs = tmp_path / "x.npy"
    np.save(xs, X)
    code, res, _, _ = cli(["evaluate", net, "--states", xs, "--json"])
    U = np.array(res["u"])
    assert code in (0, 1) and np.all((U >= -1.0) & (U <= 1.0))
