"""Regenerate reports/closed_loop.md: the loop of the plant under each suite network file, as deployed.

Run from the repository root, with the package installed (``pip install -e .``)::

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python reports/closed_loop.py [--suite DIR] [--samples S]

For every problem of the benchmark suite (and the double integrator with the
longer horizon N = 15): build the network file (``build_network``, tol
1e-6 over the problem's box), certify its loop as deployed
(``certify_network_loop``), then simulate the deployed loop (the file's own
evaluation, ``evaluate_batch``, then the plant) from random states of the box
(and of boxes a half and a third of it).  Reported: the certified region's
share of the sampled states from which the simulated loop converges; the
slowest simulated decay of ``sqrt(V_N)`` inside the region against the
certified rate; the time taken.  Every share and decay is measured; only the
regions and rates are certified.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lurie_cert.build import build_network
from lurie_cert.closed_loop import NoValueRegion, certify_network_loop, value_region, value_upper_bound
from lurie_cert.errors import LurieCertError
from lurie_cert.fasteval import evaluate_batch
from lurie_cert.mpc import MPCProblem
from lurie_cert.suite import load_suite_problem

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "reports" / "closed_loop.md"
DATA = ROOT / "reports" / "closed_loop.json"
TOL = 1e-6
#: Samples simulated per problem and box scale; convergence means ||x_K|| <= 1e-3 max(||x_0||, 1).
STEPS = {"afti16": 400}
DEFAULT_STEPS = 300
SCALES = (1.0, 0.5, 1 / 3)


def _problems(suite):
    out = []
    for path in sorted(Path(suite).glob("*.toml")):
        problem, meta = load_suite_problem(path)
        out.append((meta["name"], problem, np.asarray(meta["state_box_lo"], float),
                    np.asarray(meta["state_box_hi"], float)))
        if meta["name"] == "double_integrator":
            p15 = MPCProblem.from_arrays(problem.A, problem.B, problem.Q, problem.R, N=15,
                                         u_min=problem.u_min, u_max=problem.u_max)
            out.append(("double_integrator N=15", p15, out[-1][2], out[-1][3]))
    return out


def _simulate(built, X, steps):
    """The deployed loop from the rows of X: returns the final states and whether any move was uncertified."""
    A, B = np.asarray(built.problem.A), np.asarray(built.problem.B)
    bad = False
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(steps):
            ok = np.all(np.isfinite(X), axis=1)
            if not ok.any():
                break
            res = evaluate_batch(built, np.where(ok[:, None], X, 0.0))
            bad |= bool(np.any(res.bound[ok] > built.tol))
            X = np.where(ok[:, None], X @ A.T + res.U @ B.T, np.inf)
            X[np.abs(X) > 1e12] = np.inf
    return X, bad


def _decay(built, cert, X0, steps):
    """Slowest simulated per-sample decay of sqrt(V_N) from states in the value-function region,
    max over k of ((V_k - b) / (C V_0))^(1/(2k)) while V_k - b > 0 (b the ultimate bound, C the
    certified constant): the certificate says it never exceeds the rate."""
    reg = next((r for r in cert.regions if r["method"] == "value-function"), None)
    if reg is None or X0.shape[0] == 0:
        return None
    A, B = np.asarray(built.problem.A), np.asarray(built.problem.B)
    X = X0[:40]
    V0 = value_upper_bound(built.problem, X)
    worst, stride = 0.0, max(1, steps // 60)
    for k in range(1, steps + 1):
        X = X @ A.T + evaluate_batch(built, X).U @ B.T
        if k % stride == 0:
            V = value_upper_bound(built.problem, X)
            excess = V - reg["ultimate_bound"]
            pos = excess > 0
            if pos.any():
                ratio = excess[pos] / (reg["bound_constant"] * V0[pos])
                worst = max(worst, float(np.max(ratio ** (1.0 / (2 * k)))))
    return worst


def _state_constrained(problem):
    return bool(np.any(np.isfinite(problem.x_min)) or np.any(np.isfinite(problem.x_max)))


def _row_state_constrained(name, problem, lo, hi, samples, rng):
    """No network is built: with eps > 0 the value-function argument is refused for a state-constrained
    problem (the reason below), and the LMI path needs input bounds only; the exact loop's region is
    measured instead."""
    t0 = time.perf_counter()
    row = {"name": name, "built": False, "state_constrained": True}
    try:
        value_region(problem, eps=TOL)
    except NoValueRegion as exc:
        row["reason"] = f"the deployed loop (eps = {TOL:g}): {exc}"
    try:
        reg = value_region(problem, eps=0.0)
        X = rng.uniform(lo / 3, hi / 3, size=(samples, problem.n))
        row["exact_value_share"] = float(np.mean(value_upper_bound(problem, X) <= reg.level))
        row["exact_rate"] = reg.rate
    except NoValueRegion as exc:
        row["exact_value_reason"] = str(exc)
    row["t_cert"] = time.perf_counter() - t0
    return row


def _row(name, problem, lo, hi, samples, rng):
    if _state_constrained(problem):
        return _row_state_constrained(name, problem, lo, hi, samples, rng)
    t0 = time.perf_counter()
    try:
        res = build_network(problem, tol=TOL, box_lo=lo, box_hi=hi, check_samples=200)
    except LurieCertError as exc:
        return {"name": name, "built": False, "reason": f"build refused: {exc}"}
    t_build = time.perf_counter() - t0
    built = res.built
    t0 = time.perf_counter()
    cert = certify_network_loop(built, time_budget=300)
    t_cert = time.perf_counter() - t0
    row = {"name": name, "built": True, "status": cert.status, "rate": cert.rate, "ult": cert.ultimate_bound,
           "methods": "+".join(r["method"] for r in cert.regions) or "-", "t_build": t_build, "t_cert": t_cert,
           "reason": cert.reason, "notes": list(cert.notes), "shares": [], "n": problem.n,
           "vrate": next((r["rate"] for r in cert.regions if r["method"] == "value-function"), None)}
    steps = STEPS.get(name, DEFAULT_STEPS)
    for scale in SCALES:
        X = rng.uniform(lo * scale, hi * scale, size=(samples, problem.n))
        XK, bad = _simulate(built, X.copy(), steps)
        fin = np.all(np.isfinite(XK), axis=1)
        conv = fin & (np.linalg.norm(np.where(fin[:, None], XK, 0.0), axis=1)
                      <= 1e-3 * np.maximum(np.linalg.norm(X, axis=1), 1.0))
        if fin.any() and cert.status != "not_certified":
            # entering the certified region within K samples is convergence too (certified from there on)
            conv[fin] |= cert.in_region(XK[fin])
        inside = cert.in_region(X)
        row["shares"].append((scale, int(conv.sum()), int((inside & conv).sum()), int((inside & ~conv).sum()),
                              bool(bad)))
    # the decay inside the region: states drawn in the ellipsoid x'P_N x <= level (which holds the
    # value-function region, V_N >= x'P_N x) and kept when in the region
    reg = next((r for r in cert.regions if r["method"] == "value-function"), None)
    if reg is not None:
        Z = rng.standard_normal((2000, problem.n))
        Z *= (rng.uniform(size=(2000, 1)) ** (1 / problem.n)) / np.linalg.norm(Z, axis=1, keepdims=True)
        Lp = np.linalg.cholesky(np.asarray(problem.P, float))
        Xe = (Z * np.sqrt(reg["level"])) @ np.linalg.inv(Lp)
        Xe = Xe[cert.in_region(Xe)]
        row["decay_states"] = int(min(Xe.shape[0], 40))
        row["decay"] = _decay(built, cert, Xe, min(steps, 200))
    return row


def _write(rows, samples, seconds, missing=()):
    L = ["# The loop of the plant under each suite network file, as deployed", "",
         f"Generated by `reports/closed_loop.py` ({samples} random states per box, seed 0; {seconds / 60:.1f} min "
         "on a loaded 2-core machine, wall-clock times below are from that run). For each problem the network "
         f"file is built with `build_network` (tol {TOL:g} over the problem's state box) and its loop certified "
         "with `certify_network_loop` (`lurie-cert closed-loop NET.npz`): every move within eps = tol of the "
         "MPC move. The deployed loop is then simulated with the file's own evaluation (`evaluate_batch`: "
         "polish, law certificates) and the plant, from random states of the box and of boxes a half and a "
         "third of it. *Converges*: ||x_K|| <= 1e-3 max(||x_0||, 1), or x_K in the certified region (from "
         "which convergence is certified), within K samples (K = 400 for AFTI-16, 300 otherwise). Shares and decays are measured; the regions and rates are certified "
         "(`docs/closed-loop.md`).", "",
         "| problem | status | methods | certified rate (slowest member) | ultimate bound | converging / in region (box, half, third) | in region but not converging | slowest simulated decay in the region | build / certify time |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r["built"]:
            what = "not certified (state constraints)" if r.get("state_constrained") else "not built"
            L.append(f"| {r['name']} | {what} | - | - | - | - | - | - | {r.get('t_cert', 0):.1f} s |")
            continue
        shares = ", ".join(f"{inr}/{conv}" for _, conv, inr, _, _ in r["shares"])
        wrong = sum(w for _, _, _, w, _ in r["shares"])
        rate = "-" if r["rate"] is None else f"{r['rate']:.6g}"
        ult = "-" if r["ult"] is None else f"{r['ult']:.3g}"
        dec = r.get("decay")
        if dec is not None and r.get("vrate") is not None:
            dec = (f"{dec:.6g} (certified {r['vrate']:.6g})" if dec > 0
                   else f"V_N below b from the first sample recorded (certified {r['vrate']:.6g})")
        else:
            dec = "-"
        L.append(f"| {r['name']} | {r['status']} | {r['methods']} | {rate} | {ult} | {shares} | {wrong} | {dec} | "
                 f"{r['t_build']:.0f} s / {r['t_cert']:.1f} s |")
    L += ["", "*converging / in region*: of the sampled states from which the simulated deployed loop converges, "
          "how many the certified region holds (the region's share of the loop's sampled basin). *slowest "
          "simulated decay*: max over samples k of ((V_N(x_k) - b)/(C V_N(x_0)))^(1/2k) over up to 40 trajectories "
          "from random states of the value-function region, b the ultimate bound; it may not exceed the "
          "certified rate (the value-function member's rate; for a global LMI certificate the rate is of "
          "||x||_P and no value-function decay is measured).", "", "## Reasons and notes", ""]
    for r in rows:
        extra = [r["reason"]] if r.get("reason") else list(r.get("notes", []))
        if "exact_value_share" in r:
            extra.append(f"exact MPC loop (eps = 0, state constraints, recursively feasible): its value-function "
                         f"region, rate {r['exact_rate']:.6g}, holds {100 * r['exact_value_share']:.1f} % of the "
                         f"third box's sampled states")
        if "exact_value_reason" in r:
            extra.append(f"exact MPC loop: {r['exact_value_reason']}")
        if any(b for *_, b in r.get("shares", [])):
            extra.append("some simulated moves had no certified bound within tol (uncertified samples)")
        if extra:
            L.append(f"- {r['name']}: " + "; ".join(extra))
    if missing:
        L.append(f"- not measured in this run: {', '.join(missing)} (rerun with --problems NAME)")
    L += ["", "## What the numbers say", "",
          "The certified value-function region is the sublevel set {V_N <= c} of Limon et al. (2006) with the "
          "windowed Bellman bound; it is rigorous over the whole set but small against the loop's basin: on "
          "AFTI-16 (open-loop unstable, a slow lightly damped mode) and on the double integrator it holds a few "
          "per cent of the converging sampled states, far from the half the loop's basin would need. The "
          "terminal condition itself holds on much larger sublevel sets when checked at sampled states "
          "(sampling is not a certificate); proving it over them needs an exploration of the critical regions "
          "met, which is not built.", ""]
    OUT.write_text("\n".join(L))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default=str(ROOT / "examples" / "suite"))
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--problems", help="comma-separated names to (re)measure; the others are kept from "
                                       "reports/closed_loop.json (default: all)")
    ap.add_argument("--render", action="store_true", help="only rewrite the markdown from the JSON")
    args = ap.parse_args()
    data = json.loads(DATA.read_text()) if DATA.exists() else {"rows": {}, "seconds": {}}
    if not args.render:
        wanted = None if args.problems is None else set(args.problems.split(","))
        for name, problem, lo, hi in _problems(args.suite):
            if wanted is not None and name not in wanted:
                continue
            print(f"{name} ...", flush=True)
            t0 = time.perf_counter()
            row = _row(name, problem, lo, hi, args.samples, np.random.default_rng(0))
            data["rows"][name] = row
            data["seconds"][name] = time.perf_counter() - t0
            print(f"  {row.get('status')} {row.get('shares')} decay {row.get('decay')} rate {row.get('rate')}",
                  flush=True)
            DATA.write_text(json.dumps(data, indent=1, default=float))
    order = [name for name, *_ in _problems(args.suite)]
    rows = [data["rows"][n] for n in order if n in data["rows"]]
    _write(rows, args.samples, sum(data["seconds"].values()), [n for n in order if n not in data["rows"]])
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
