"""Built networks: certified depth, tolerance met on samples, early exit, file integrity."""

import json
import zipfile

import numpy as np
import pytest

from lurie_cert import solve_exact
from lurie_cert.build import build_network
from lurie_cert.errors import InputError
from lurie_cert.io import load_problem
from lurie_cert.netfile import load_network, save_network

BOX = (np.array([-200.0, -200.0]), np.array([200.0, 200.0]))


@pytest.fixture(scope="module")
def seed():
    return load_problem("examples/paper.toml")


@pytest.fixture(scope="module")
def result(seed):
    return build_network(seed, tol=1e-6, box_lo=BOX[0], box_hi=BOX[1], check_samples=200)


@pytest.fixture(scope="module")
def built(result):
    return result.built


def _worst(row):
    return row["depth"] * row["layer_cost"]


def test_seed_build_depth_and_rate(result, built):
    cands = [r for r in result.candidates if r.get("certified")]
    fastest = min(cands, key=lambda r: r["rate"])
    # issue 3: the synthesised gain with the auto scaling certifies 0.4882, 29 layers (reference: 52)
    assert fastest["rate"] <= 0.4883 and fastest["depth"] <= 52
    assert built.error_bound <= 1e-6 and built.depth == result.chosen["depth"]
    # the chosen network's certified worst case (depth x layer cost) is within twice the smallest,
    # and among those candidates its measured work is the least
    smallest = min(_worst(r) for r in cands)
    assert _worst(result.chosen) <= 2 * smallest
    assert all(result.chosen["work"] <= r["work"] for r in cands
               if _worst(r) <= 2 * smallest and r["uncertified"] == 0 and r["unsound"] == 0)


def test_built_network_meets_tolerance_on_sampled_states(seed, built):
    rng = np.random.default_rng(11)
    X = rng.uniform(*BOX, size=(3000, 2))
    exact = np.asarray(solve_exact(seed, X).u)[:, :1]
    for early in (False, True):
        U, rep = built.evaluate(X, early_exit=early)
        err = np.abs(U - exact)[:, 0]
        assert err.max() <= 1e-6
        # each state's certified bound really bounds its error
        assert np.all(err <= rep.bound + 1e-12)
        assert rep.layers.max() <= built.depth
    assert rep.layers.mean() < built.depth  # early exit saves layers on average


def test_early_exit_with_tighter_tolerance_is_still_sound(seed, built):
    X = np.random.default_rng(5).uniform(*BOX, size=(500, 2))
    exact = np.asarray(solve_exact(seed, X).u)[:, :1]
    U, rep = built.evaluate(X, tol=1e-9)
    err = np.abs(U - exact)[:, 0]
    assert np.all(err <= rep.bound + 1e-12)


def test_network_file_roundtrip(tmp_path, built):
    path = tmp_path / "net.npz"
    save_network(path, built)
    loaded = load_network(path)
    X = np.random.default_rng(0).uniform(*BOX, size=(100, 2))
    assert np.array_equal(loaded.evaluate(X)[0], built.evaluate(X)[0])
    assert loaded.depth == built.depth and loaded.rate == built.rate


def _rewrite(path, out, **changes):
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d.update(changes)
    np.savez(out, **d)
    return d


def test_tampered_weight_is_refused(tmp_path, built):
    path = tmp_path / "net.npz"
    save_network(path, built)
    with np.load(path) as z:
        K = z["K"].copy()
    K[0, 1] += 1e-3
    bad = tmp_path / "bad.npz"
    _rewrite(path, bad, K=K)
    with pytest.raises(InputError, match="checksum"):
        load_network(bad)


def test_tampered_weight_with_recomputed_digest_fails_certificate(tmp_path, built):
    from lurie_cert.netfile import _digest

    path = tmp_path / "net.npz"
    save_network(path, built)
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    d["rate"] = np.array(0.3)  # claim a faster rate than certified
    d["sha256"] = np.array(_digest(d))
    bad = tmp_path / "bad.npz"
    np.savez(bad, **d)
    with pytest.raises(InputError, match="certificate does not verify"):
        load_network(bad)


def test_corrupt_and_pickled_network_files_are_refused(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 this is not a zip file")
    with pytest.raises(InputError):
        load_network(junk)
    pick = tmp_path / "pickle.npz"
    np.savez(pick, D=np.array([object()], dtype=object))
    with pytest.raises(InputError):
        load_network(pick)


STATE_CONSTRAINED = """
[system]
A = [[1.1, 0.2], [0.0, 0.95]]
B = [[0.0], [0.1]]
[cost]
Q = [[1.0, 0.0], [0.0, 1.0]]
R = [[0.1]]
[horizon]
N = 5
[constraints]
u_min = [-1.0]
u_max = [1.0]
x_min = [-5.0, -5.0]
x_max = [5.0, 5.0]
"""


def test_state_constraints_build_a_measured_network_certified_at_run_time(tmp_path, capsys):
    """Issue 8: no slope-class certificate exists (more units than variables), so build writes a
    network whose depth is a measured cap and whose every evaluation is certified at run time."""
    from lurie_cert.cli import main

    prob = tmp_path / "sc.toml"
    prob.write_text(STATE_CONSTRAINED)
    out = tmp_path / "net.npz"
    rc = main(["build", str(prob), "--tol", "1e-6", "--state-box", "-1:1,-1:1", "--out", str(out),
               "--json", "--samples", "300"])
    data = json.loads(capsys.readouterr().out)
    assert rc == 0 and data["status"] == "measured" and data["claim"] == "measured"
    assert data["certified"] is False and data["rate"] is None and data["error_bound"] is None
    assert "measured" in data["depth_is"] and "no convergence certificate can exist" in data["reason"]
    assert data["check"]["unsound"] == 0
    built = load_network(out)
    assert built.claim == "measured"
    problem = load_problem(prob)
    X = np.random.default_rng(3).uniform(-1, 1, size=(400, 2))
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    U, rep = built.evaluate(X)
    err = np.abs(U - exact)[:, 0]
    assert np.all(err <= rep.bound)  # every reported bound holds, certified or not
    assert np.mean(rep.bound <= 1e-6) >= 0.99
    np.save(tmp_path / "x.npy", X)
    rc = main(["evaluate", str(out), "--states", str(tmp_path / "x.npy"), "--fallback", "exact", "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["uncertified"] == 0
    assert np.abs(np.array(res["u"]) - exact).max() <= 1e-9 * max(1.0, np.abs(exact).max())


def test_build_cli_json_keys(tmp_path, capsys):
    from lurie_cert.cli import main

    out = tmp_path / "net.npz"
    rc = main(["build", "examples/paper.toml", "--tol", "1e-6", "--state-box", "-200:200,-200:200",
               "--out", str(out), "--json", "--scaling", "jacobi"])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("certified", "depth", "rate", "error_bound", "reason"):
        assert key in data
    assert data["certified"] is True and data["reason"] is None and data["status"] == "certified"
    assert data["scaling"] == "jacobi" and len(data["scale"]) == 10
    k_star = [c for c in data["candidates"] if c["gain"].startswith("K*")]
    assert k_star and k_star[0]["depth"] <= 52  # issue 3: K* with Jacobi scaling, 50 layers
    smallest = min(c["depth"] * c["layer_cost"] for c in data["candidates"] if c.get("certified"))
    assert data["depth"] * data["chosen"]["layer_cost"] <= 2 * smallest
    assert zipfile.is_zipfile(out)


def test_recover_costs_from_built_network_file(tmp_path, built, capsys):
    """Issue 4: the converse works from a network file written by build."""
    from lurie_cert.cli import main

    path = tmp_path / "net.npz"
    save_network(path, built)
    rc = main(["recover", "--model", "examples/converse_seed.toml", "--network", str(path),
               "--state-box", "-60:60,-60:60", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 1)
    # the network is accurate to 1e-6 of the exact law, so the re-solved MPC matches it to about that
    assert out["mismatch"] <= 1e-4
    assert out["pieces"] >= 4


def test_soft_constraints_certified_network_and_violation_bound(tmp_path, capsys):
    """Issue 8: the soft formulation has units = variables, a global certificate, and a certified
    bound on the constraint violation over the box; certify and synthesize take --soft too."""
    from lurie_cert.cli import main
    from lurie_cert.mpc import soften

    prob = tmp_path / "sc.toml"
    prob.write_text(STATE_CONSTRAINED)
    problem = load_problem(prob)
    qp, k = soften(problem, 100.0)
    assert k > 0 and qp.nu == problem.N * problem.m + k
    out = tmp_path / "soft.npz"
    rc = main(["build", str(prob), "--tol", "1e-6", "--state-box", "-1:1,-1:1", "--out", str(out), "--soft", "100",
               "--samples", "200", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert rc == 0 and data["status"] == "certified" and data["rate"] < 1
    soft = data["soft"]
    assert soft["weight"] == 100.0 and soft["violation_bound"] > 0
    # the bound holds: the soft MPC's plan violates the softened bounds by at most it, on samples
    from lurie_cert.exact import solve_exact

    X = np.random.default_rng(9).uniform(-1, 1, size=(300, 2))
    z = np.asarray(solve_exact(qp, X).u)
    assert np.abs(z[:, problem.N * problem.m:]).max() <= soft["violation_bound"]
    for cmd in (["certify", str(prob), "--soft", "100", "--json"],
                ["synthesize", str(prob), "--soft", "100", "--json"]):
        rc = main(cmd)
        res = json.loads(capsys.readouterr().out)
        assert rc == 0 and res["status"] == "certified" and res["soft"] == {"weight": 100.0}
