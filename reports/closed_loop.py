"""Regenerate reports/closed_loop.md: the plant under a J-layer network, warm- and cold-started.

Run from the repository root::

    MPLBACKEND=Agg OPENBLAS_NUM_THREADS=1 python reports/closed_loop.py [--suite DIR]

``--suite`` is the benchmark suite's directory (default ``examples/suite``;
without it the seed ``examples/paper.toml`` and the input-bounded AFTI-16 of
the tests are used).  Every number in the report is computed here: the
certificates (:func:`lurie_cert.closed_loop.certify_closed_loop`, verified in
numpy), the simulations of the actual network loop (``unroll`` + actuator clip
+ plant) and of the exact MPC loop (:func:`lurie_cert.simulate.simulate_mpc`
for single trajectories, :func:`lurie_cert.exact.solve_exact` batched).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lurie_cert.closed_loop import certify_closed_loop, closed_loop  # noqa: E402
from lurie_cert.errors import SolverFailure  # noqa: E402
from lurie_cert.exact import solve_exact  # noqa: E402
from lurie_cert.io import load_problem, read_table_file  # noqa: E402

FIG = ROOT / "reports" / "figures"
OUT = ROOT / "reports" / "closed_loop.md"

#: Layers per sample certified, per problem and start (the lifted SDP grows with J: J p + m channels).
CERT_LAYERS = {"seed": {"warm": (1, 2, 3, 4), "cold": (1, 2, 3, 4)},
               "double_integrator": {"warm": (1, 2, 3), "cold": (1, 2, 3, 4)},
               "afti16": {"warm": (1,), "cold": (1, 2)},
               "masses": {"warm": (), "cold": ()}}
#: Layers per sample simulated for the convergence test.
SIM_LAYERS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)


def problems(suite):
    """(name, problem, state box) for the seed and the suite's input-bounded problems."""
    out = []
    if suite is not None and Path(suite).is_dir():
        for path in sorted(Path(suite).glob("*.toml")):
            meta = read_table_file(path).get("meta", {})
            if meta.get("kind") != "input-bounded" or meta.get("name") == "masses_long":
                continue
            out.append((meta["name"], load_problem(path), np.array(meta["state_box_lo"]),
                        np.array(meta["state_box_hi"]), str(path.relative_to(ROOT) if path.is_relative_to(ROOT)
                                                            else path)))
        out.sort(key=lambda t: (t[0] != "seed", t[0]))
        return out
    seed = load_problem(ROOT / "examples" / "paper.toml")
    sys.path.insert(0, str(ROOT / "tests"))
    from test_closed_loop import afti16  # the tests' AFTI-16 (Q = C'C + 1e-3 I, R = 0.1 I)

    return [("seed", seed, np.full(2, -200.0), np.full(2, 200.0), "examples/paper.toml"),
            ("afti16", afti16(), np.array([-10, -0.5, -5, -10.0]), np.array([10, 0.5, 5, 10.0]),
             "tests/test_closed_loop.py::afti16")]


def sample_states(lo, hi, count, seed=0):
    """Box vertices (up to 16) and uniform random states of the box."""
    n = lo.size
    rng = np.random.default_rng(seed)
    V = np.array([[hi[i] if (k >> i) & 1 else lo[i] for i in range(n)] for k in range(2 ** n)])
    if V.shape[0] > 16:
        V = V[rng.choice(V.shape[0], 16, replace=False)]
    return np.vstack([V, rng.uniform(lo, hi, size=(count, n))])


def exact_loop(problem, X0, steps):
    """The exact MPC loop from every row of X0 (batched exact QP per sample); (steps+1, batch, n).

    Rows where the exact solver fails are marked NaN from there on and counted.
    """
    A, B, m = np.asarray(problem.A), np.asarray(problem.B), problem.m
    X = X0.copy()
    out = [X.copy()]
    alive = np.ones(X.shape[0], bool)
    failures = 0
    for _ in range(steps):
        U = np.full((X.shape[0], m), np.nan)
        idx = np.flatnonzero(alive)
        try:
            sol = solve_exact(problem, X[idx], raise_infeasible=False)
            U[idx] = np.asarray(sol.u)[:, :m]
        except SolverFailure:
            for i in idx:  # one by one: keep the states the solver handles
                try:
                    U[i] = np.asarray(solve_exact(problem, X[i:i + 1], raise_infeasible=False).u)[0, :m]
                except SolverFailure:
                    failures += 1
                    alive[i] = False
        alive &= np.all(np.isfinite(U), axis=1)
        X = np.where(alive[:, None], X @ A.T + np.nan_to_num(U) @ B.T, np.nan)
        out.append(X.copy())
    return np.array(out), failures


def decay(traj, k):
    """Per-sample decay (||x_k|| / ||x_0||)^(1/k) of each trajectory (NaN if it failed)."""
    n0 = np.linalg.norm(traj[0], axis=1)
    nk = np.linalg.norm(traj[k], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (nk / n0) ** (1.0 / k)


def certify_scan(name, problem, log):
    rows = []
    for start in ("warm", "cold"):
        for J in CERT_LAYERS.get(name, {}).get(start, ()):
            t0 = time.perf_counter()
            cert = certify_closed_loop(problem, layers_per_step=J, warm_start=start == "warm")
            secs = time.perf_counter() - t0
            rows.append({"start": start, "J": J, "cert": cert, "seconds": secs})
            log(f"{name} {start} J={J}: {cert.status} rate {cert.rate} "
                f"{'regional' if cert.region else 'global'} ({secs:.0f} s)")
    return rows


def convergence_scan(problem, X0, steps, mask, log, name):
    """Fraction of the states (where the exact MPC converges) from which the J-layer loop converges."""
    res = {}
    for start in ("warm", "cold"):
        for J in SIM_LAYERS:
            loop = closed_loop(problem, layers_per_step=J, warm_start=start == "warm")
            XK = loop.simulate_many(X0[mask], steps)
            with np.errstate(invalid="ignore"):
                ok = np.linalg.norm(XK, axis=1) <= 1e-3 * np.linalg.norm(X0[mask], axis=1)
            res[(start, J)] = float(np.mean(ok))
        log(f"{name} {start}: converged fraction " + ", ".join(f"J={J}: {res[(start, J)]:.2f}" for J in SIM_LAYERS))
    return res


def fewest(res, start):
    """Fewest J of SIM_LAYERS from which every sampled state converges (and every larger J too)."""
    good = [J for J in SIM_LAYERS if res[(start, J)] == 1.0]
    for J in good:
        if all(res[(start, K)] == 1.0 for K in SIM_LAYERS if K >= J):
            return J
    return None


def fmt(v, d=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{d}g}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default=str(ROOT / "examples" / "suite"))
    ap.add_argument("--samples", type=int, default=48, help="random states per problem (plus box vertices)")
    args = ap.parse_args(argv)
    FIG.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    started = time.perf_counter()
    probs = problems(args.suite)
    results = {}
    for name, problem, lo, hi, src in probs:
        rho_a = float(max(abs(np.linalg.eigvals(problem.A))))
        X0 = sample_states(lo, hi, args.samples)
        loop1 = closed_loop(problem, layers_per_step=1)
        rho_unc = float(max(abs(np.linalg.eigvals(problem.A + problem.B @ np.asarray(loop1.net.Yf)[:problem.m]))))
        # samples: long enough for the exact loop to shrink by 1e-4 at its rate at the origin
        steps = int(min(30000, max(60, math.ceil(math.log(1e-4) / math.log(max(rho_unc, 1e-3))))))
        t0 = time.perf_counter()
        ex, failures = exact_loop(problem, X0, steps)
        with np.errstate(invalid="ignore"):
            ex_ok = np.linalg.norm(ex[-1], axis=1) <= 1e-3 * np.linalg.norm(X0, axis=1)
        k_dec = min(30, steps)
        ex_decay = decay(ex, k_dec)
        log(f"{name}: rho(A) {rho_a:.6g}, unconstrained loop {rho_unc:.6g}, exact MPC converges from "
            f"{ex_ok.sum()}/{len(X0)} ({failures} exact-solver failures), {steps} samples "
            f"({time.perf_counter() - t0:.0f} s)")
        conv = convergence_scan(problem, X0, steps, ex_ok, log, name)
        certs = certify_scan(name, problem, log)
        exact_cert = None
        if loop1.net.n_units <= 30:
            exact_cert = certify_closed_loop(problem, layers_per_step=None)
            log(f"{name} exact loop: {exact_cert.status} rate {exact_cert.rate}")
        results[name] = dict(problem=problem, src=src, lo=lo, hi=hi, rho_a=rho_a, rho_unc=rho_unc, X0=X0,
                             steps=steps, ex=ex, ex_ok=ex_ok, ex_decay=ex_decay, k_dec=k_dec,
                             failures=failures, conv=conv, certs=certs, exact_cert=exact_cert,
                             units=loop1.net.n_units)
    figures(results)
    write_report(results, probs, time.perf_counter() - started, args)


def figures(results):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # 1. the seed: certified rate per J against the bounds; the certificate along trajectories
    if "seed" in results:
        r = results["seed"]
        fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
        for start, mk in (("warm", "o-"), ("cold", "s--")):
            rows = [c for c in r["certs"] if c["start"] == start and c["cert"].certified]
            ax[0].plot([c["J"] for c in rows], [c["cert"].rate for c in rows], mk, label=f"certified, {start} start")
            ax[0].plot([c["J"] for c in rows], [c["cert"].simulated_rate for c in rows], mk, alpha=0.4,
                       label=f"simulated worst (P-norm), {start}")
        ax[0].axhline(r["rho_a"], color="k", lw=0.8, ls=":", label=r"$\rho(A)$: every global rate with bounded inputs")
        if r["exact_cert"] is not None and r["exact_cert"].certified:
            ax[0].axhline(r["exact_cert"].rate, color="C3", lw=1, label="exact MPC loop, certified")
        ax[0].axhline(r["rho_unc"], color="C2", lw=1, ls="-.", label="exact MPC loop at the origin")
        ax[0].set_xlabel("layers per sample J")
        ax[0].set_ylabel("rate per sample")
        ax[0].set_title("seed: global certificates of the network loop")
        ax[0].legend(fontsize=7)
        c1 = next(c["cert"] for c in r["certs"] if c["start"] == "warm" and c["J"] == 1)
        rng = np.random.default_rng(1)
        for i in range(12):
            x0 = rng.uniform(r["lo"], r["hi"]) * (10.0 if i % 3 == 0 else 1.0)
            tr = c1.loop.simulate(x0, 40)
            v = c1.norm(tr.xi)
            ax[1].semilogy(v / v[0], color="C0", alpha=0.5)
        k = np.arange(41)
        ax[1].semilogy(k, c1.rate ** k, "k--", label=f"certified bound {c1.rate:.4f}$^k$")
        ax[1].set_xlabel("sample k")
        ax[1].set_ylabel(r"$\|\xi_k\|_P / \|\xi_0\|_P$")
        ax[1].set_title("J = 1, warm start: simulated loops (x0 in the box and 10x it)")
        ax[1].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(FIG / "closed_loop_seed.png", dpi=120)
        plt.close(fig)

    # 2. AFTI-16: the certified region against the simulated basin, in the (attack, pitch) plane
    if "afti16" in results:
        r = results["afti16"]
        cert = next((c["cert"] for c in r["certs"] if c["start"] == "cold" and c["J"] == 1), None)
        if cert is not None and cert.certified:
            P = np.asarray(cert.region["lyapunov"])
            Pp = P[np.ix_([1, 3], [1, 3])]  # the slice x1 = x3 = 0
            ev, U = np.linalg.eigh(Pp)
            t = np.linspace(0, 2 * np.pi, 400)
            ell = (U / np.sqrt(ev)) @ np.vstack([np.cos(t), np.sin(t)])
            span = 4 * max(np.abs(ell).max(axis=1))
            g = np.linspace(-span, span, 41)
            G = np.array([[0.0, a, 0.0, b] for b in g for a in g])
            loop = cert.loop
            XK = loop.simulate_many(G, r["steps"])
            with np.errstate(invalid="ignore"):
                ok = np.linalg.norm(XK, axis=1) <= 1e-3 * np.maximum(np.linalg.norm(G, axis=1), 1e-12)
            fig, ax = plt.subplots(figsize=(6, 5))
            ax.scatter(G[ok, 1], G[ok, 3], s=6, c="C2", label="J = 1 cold loop converges")
            ax.scatter(G[~ok, 1], G[~ok, 3], s=6, c="C3", label="does not converge")
            ax.plot(ell[0], ell[1], "k", lw=2, label=f"certified region (rate {cert.rate:.5f})")
            ax.set_xlabel("attack angle x2 [deg]")
            ax.set_ylabel("pitch angle x4 [deg]")
            ax.set_title("AFTI-16, 1 layer per sample (slice x1 = x3 = 0)")
            ax.legend(fontsize=8, loc="upper right")
            fig.tight_layout()
            fig.savefig(FIG / "closed_loop_afti16.png", dpi=120)
            plt.close(fig)

    # 3. simulated convergence against layers per sample
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (name, r) in enumerate(results.items()):
        for start, ls in (("warm", "-"), ("cold", "--")):
            ax.semilogx(SIM_LAYERS, [r["conv"][(start, J)] for J in SIM_LAYERS], ls, marker="o", ms=3,
                        color=f"C{i}", label=f"{name}, {start}")
    ax.set_xlabel("layers per sample J")
    ax.set_ylabel("fraction of sampled states that converge")
    ax.set_title("network loops (states where the exact MPC loop converges)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(FIG / "closed_loop_convergence.png", dpi=120)
    plt.close(fig)


def write_report(results, probs, seconds, args):
    L = []
    w = L.append
    w("# Closed-loop certificates: the plant under a J-layer network")
    w("")
    w("Generated by `reports/closed_loop.py` (" + ("suite `" + str(Path(args.suite).name) + "`"
      if any(not r['src'].startswith(('examples/paper', 'tests/')) for r in results.values()) else
      "no suite directory: the seed and the tests' AFTI-16") + f"; {seconds / 60:.0f} min on this machine). "
      "Every certificate below was verified in numpy (relative margin 1e-8) and checked against "
      "simulations of the actual network loop: the network code (`unroll`), the first move clipped to "
      "the input bounds, the plant. K = 0, Jacobi scaling, merged units, the `repeated` multiplier.")
    w("")
    w("Sources: " + ", ".join(f"{n} `{r['src']}`" for n, r in results.items()) + ".")
    w("")
    w("## Summary per problem")
    w("")
    w("| problem | rho(A) | fewest certified J, warm | fewest certified J, cold | fewest J converging in simulation, warm / cold | exact MPC loop: rate at the origin / simulated decay (worst) / certified |")
    w("|---|---|---|---|---|---|")
    for name, r in results.items():
        cells = []
        for start in ("warm", "cold"):
            rows = [c for c in r["certs"] if c["start"] == start]
            good = [c for c in rows if c["cert"].certified]
            if not rows:
                cells.append("not run")
            elif not good:
                cells.append(f"none of J = {', '.join(str(c['J']) for c in rows)}")
            else:
                c = good[0]
                cert = c["cert"]
                kind = (f"regional, ball ||x0|| <= {fmt(cert.region['x_radius'], 3)}" if cert.region else "global")
                cells.append(f"{c['J']}: rate {fmt(cert.rate, 6)} ({kind})")
        fw, fc = fewest(r["conv"], "warm"), fewest(r["conv"], "cold")
        ec = r["exact_cert"]
        ec_txt = "-" if ec is None else (f"{fmt(ec.rate, 5)} ({'regional' if ec.region else 'global'})"
                                          if ec.certified else "not certified")
        dec = r["ex_decay"][r["ex_ok"]]
        w(f"| {name} | {fmt(r['rho_a'], 5)} | {cells[0]} | {cells[1]} | {fw or '> 64'} / {fc or '> 64'} | "
          f"{fmt(r['rho_unc'], 5)} / {fmt(float(np.nanmax(dec)) if dec.size else None, 4)} / {ec_txt} |")
    w("")
    w("*fewest certified J*: the smallest J of the scan below with a verified certificate (J = 1 is the "
      "smallest there is). *fewest J converging*: the smallest J of "
      f"{', '.join(map(str, SIM_LAYERS))} from which the loop, network started at zero, reaches "
      "||x_K|| <= 1e-3 ||x_0|| from every sampled state of the problem's box from which the exact MPC "
      "loop does (box vertices and random states, seed 0), and does so for every larger J of that list. "
      "*exact MPC loop*: its spectral radius at the origin (no constraint active), the worst "
      "per-sample decay (||x_30|| / ||x_0||)^(1/30) over the same states, and its certificate "
      "(`layers_per_step=None`: the fixed point as an implicit channel, lem:imp_NN).")
    w("")
    for name, r in results.items():
        w(f"## {name}")
        w("")
        ok = r["ex_ok"]
        w(f"rho(A) = {fmt(r['rho_a'], 6)}; {r['units']} units; the exact MPC loop converges from "
          f"{int(ok.sum())} of {ok.size} sampled states of the box "
          f"[{', '.join(f'{a:g}..{b:g}' for a, b in zip(r['lo'], r['hi']))}] within {r['steps']} samples"
          + (f" ({r['failures']} states dropped: `solve_exact` failed)" if r["failures"] else "") + ".")
        w("")
        w("| start | J | certified | rate | region | lower bound | simulated worst decay (P-norm) | time |")
        w("|---|---|---|---|---|---|---|---|")
        for c in r["certs"]:
            cert = c["cert"]
            region = "-"
            if cert.certified:
                region = ("global" if cert.region is None else
                          f"ellipsoid, theta {cert.region['theta']:g}, ball ||x0|| <= {fmt(cert.region['x_radius'], 3)}")
            w(f"| {c['start']} | {c['J']} | {'yes' if cert.certified else 'no'} | {fmt(cert.rate, 6)} | {region} | "
              f"{fmt(cert.lower_bound, 5)} | {fmt(cert.simulated_rate, 5)} | {c['seconds']:.0f} s |")
        reasons = {c["cert"].reason or "; ".join(c["cert"].notes[:1]) for c in r["certs"]}
        reasons = [x for x in reasons if x]
        if reasons:
            w("")
            for x in sorted(reasons):
                w(f"- {x}")
        w("")
        w("Converged fraction of the sampled states, network started at zero (warm / cold): "
          + ", ".join(f"J = {J}: {r['conv'][('warm', J)]:.2f} / {r['conv'][('cold', J)]:.2f}" for J in SIM_LAYERS) + ".")
        w("")
    w("## Figures")
    w("")
    for fig, cap in (("closed_loop_seed.png", "Seed. Left: certified global rate per sample against J, beside "
                      "rho(A) (a lower bound for every loop with bounded inputs), the exact MPC loop's "
                      "certified rate and its rate at the origin, and the slowest simulated per-sample decay "
                      "in the certificate's norm. Right: J = 1 warm-started loops from states of the box and "
                      "ten times it against the certified bound."),
                     ("closed_loop_afti16.png", "AFTI-16, one layer per sample, cold start: the certified "
                      "invariant ellipsoid (slice x1 = x3 = 0) against the states from which the loop "
                      "converges in simulation."),
                     ("closed_loop_convergence.png", "Fraction of sampled states from which the network loop "
                      "converges, against layers per sample.")):
        if (FIG / fig).exists():
            w(f"![{fig}](figures/{fig})")
            w("")
            w(cap)
            w("")
    OUT.write_text("\n".join(L) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
