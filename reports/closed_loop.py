"""Regenerate reports/closed_loop.md: the plant under a J-layer network, warm- and cold-started.

Run from the repository root::

    MPLBACKEND=Agg OPENBLAS_NUM_THREADS=1 python reports/closed_loop.py [--suite DIR] [--cache FILE]

``--suite`` is the benchmark suite's directory (default ``examples/suite``):
the seed and every input-bounded problem but ``masses_long``.  ``--cache
FILE`` keeps the computed results in a pickle: if FILE exists the report and
figures are rewritten from it without recomputing.  Every number in the report is computed here: the
certificates (:func:`lurie_cert.closed_loop.certify_closed_loop`, verified in
numpy), the simulations of the actual network loop (``unroll`` + actuator clip
+ plant) and of the exact MPC loop (:func:`lurie_cert.simulate.simulate_mpc`
for single trajectories, :func:`lurie_cert.exact.solve_exact` batched).
"""

from __future__ import annotations

import argparse
import math
import pickle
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
from lurie_cert.network import implicit_network  # noqa: E402
from lurie_cert.spectral import optimal_scalar_gain  # noqa: E402

FIG = ROOT / "reports" / "figures"
OUT = ROOT / "reports" / "closed_loop.md"

#: Layers per sample certified, per problem and start (the lifted SDP grows with J: J p + m channels).
CERT_LAYERS = {"seed": {"warm": (1, 2, 3, 4), "cold": (1, 2, 3, 4)},
               "double_integrator": {"warm": (1, 2, 3), "cold": (1, 2, 3, 4)},
               "afti16": {"warm": (1,), "cold": (1, 2)},
               "masses": {"warm": (), "cold": ()}}
#: Why a problem's certificates were not run (measured on this machine, 2 cores shared).
NOT_RUN = {"masses": ("the lifted SDP at J = 1 has 93 channels (90 units + 3 inputs; SCS above 60 "
                      "channels); in a trial run at K = 0 (the same SDP size) its first regional solve "
                      "did not finish in 10 minutes on this machine (2 shared cores) and was stopped, so "
                      "no J was certified or refused here")}
#: Layers per sample simulated for the convergence test.
SIM_LAYERS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)


def problems(suite):
    """(name, problem, state box lo, hi, source) for the seed and the suite's input-bounded problems."""
    if not Path(suite).is_dir():
        raise SystemExit(f"{suite}: not a directory (the benchmark suite, examples/suite)")
    out = []
    for path in sorted(Path(suite).glob("*.toml")):
        meta = read_table_file(path).get("meta", {})
        if meta.get("kind") != "input-bounded" or meta.get("name") == "masses_long":
            continue
        src = path.resolve().relative_to(ROOT) if path.resolve().is_relative_to(ROOT) else path
        out.append((meta["name"], load_problem(path), np.array(meta["state_box_lo"], float),
                    np.array(meta["state_box_hi"], float), str(src)))
    out.sort(key=lambda t: (t[0] != "seed", t[0]))
    return out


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


def network_gain(problem):
    """The unrolling gain of every network here: the fastest K = k I (closed form,
    :func:`lurie_cert.spectral.optimal_scalar_gain`), and the spectral radius of D at K = 0.

    K = 0 diverges as an iteration wherever D (merged, Jacobi) has an eigenvalue
    below -1 (double integrator, AFTI-16), so a K = 0 network of J layers is no
    approximation of the MPC there.
    """
    D = np.asarray(implicit_network(problem, formulation="merged", scaling="jacobi").D)
    k, layer_rate = optimal_scalar_gain(D)
    return float(k), float(layer_rate), float(max(abs(np.linalg.eigvals(D))))


def certify_scan(name, problem, gain, log):
    rows = []
    for start in ("warm", "cold"):
        for J in CERT_LAYERS.get(name, {}).get(start, ()):
            t0 = time.perf_counter()
            cert = certify_closed_loop(problem, layers_per_step=J, warm_start=start == "warm", gain=gain)
            secs = time.perf_counter() - t0
            rows.append({"start": start, "J": J, "cert": cert, "seconds": secs})
            log(f"{name} {start} J={J}: {cert.status} rate {cert.rate} "
                f"{'regional' if cert.region else 'global'} ({secs:.0f} s)")
    return rows


def convergence_scan(problem, gain, X0, steps, mask, log, name):
    """Fraction of the states (where the exact MPC converges) from which the J-layer loop converges."""
    res = {}
    for start in ("warm", "cold"):
        for J in SIM_LAYERS:
            loop = closed_loop(problem, layers_per_step=J, warm_start=start == "warm", gain=gain)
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
    ap.add_argument("--cache", help="pickle of the computed results: read if it exists, else written")
    args = ap.parse_args(argv)
    FIG.mkdir(parents=True, exist_ok=True)
    if args.cache and Path(args.cache).exists():
        with open(args.cache, "rb") as fh:
            results, seconds = pickle.load(fh)
        print(f"results from {args.cache} (computed in {seconds / 60:.0f} min)")
        figures(results)
        write_report(results, seconds, args)
        return
    log = lambda s: print(s, flush=True)  # noqa: E731
    started = time.perf_counter()
    probs = problems(args.suite)
    results = {}
    for name, problem, lo, hi, src in probs:
        rho_a = float(max(abs(np.linalg.eigvals(problem.A))))
        X0 = sample_states(lo, hi, args.samples)
        gain, layer_rate, rho_d0 = network_gain(problem)
        log(f"{name}: K = {gain:.6g} I (spectral rate per layer {layer_rate:.6g}; rho(D) = {rho_d0:.6g} at K = 0)")
        loop1 = closed_loop(problem, layers_per_step=1, gain=gain)
        rho_unc = float(max(abs(np.linalg.eigvals(problem.A + problem.B @ np.asarray(loop1.net.Yf)[:problem.m]))))
        # samples: long enough for the exact loop to shrink by 1e-4 at its rate at the origin
        steps = int(min(30000, max(60, math.ceil(math.log(1e-4) / math.log(max(rho_unc, 1e-3))))))
        t0 = time.perf_counter()
        ex, failures = exact_loop(problem, X0, steps)
        with np.errstate(invalid="ignore"):
            ex_ok = np.linalg.norm(ex[-1], axis=1) <= 1e-3 * np.linalg.norm(X0, axis=1)
            ex_grew = np.linalg.norm(ex[-1], axis=1) > 1e3 * np.linalg.norm(X0, axis=1)
        k_dec = min(30, steps)
        ex_decay = decay(ex, k_dec)
        log(f"{name}: rho(A) {rho_a:.6g}, unconstrained loop {rho_unc:.6g}, exact MPC converges from "
            f"{ex_ok.sum()}/{len(X0)} ({failures} exact-solver failures), {steps} samples "
            f"({time.perf_counter() - t0:.0f} s)")
        conv = convergence_scan(problem, gain, X0, steps, ex_ok, log, name)
        certs = certify_scan(name, problem, gain, log)
        exact_cert = None
        if loop1.net.n_units <= 30:
            exact_cert = certify_closed_loop(problem, layers_per_step=None)
            log(f"{name} exact loop: {exact_cert.status} rate {exact_cert.rate}")
        results[name] = dict(problem=problem, src=src, lo=lo, hi=hi, rho_a=rho_a, rho_unc=rho_unc, X0=X0,
                             steps=steps, ex_ok=ex_ok, ex_grew=ex_grew, ex_decay=ex_decay, k_dec=k_dec,
                             failures=failures, conv=conv, certs=certs, exact_cert=exact_cert,
                             gain=gain, layer_rate=layer_rate, rho_d0=rho_d0,
                             units=loop1.net.n_units)
    seconds = time.perf_counter() - started
    if args.cache:
        with open(args.cache, "wb") as fh:
            pickle.dump((results, seconds), fh)
    figures(results)
    write_report(results, seconds, args)


def figures(results):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # 1. the seed: certified rate per J against the bounds; the certificate along trajectories
    if "seed" in results:
        r = results["seed"]
        fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
        for start, mk, col in (("warm", "o-", "C0"), ("cold", "s--", "C1")):
            rows = [c for c in r["certs"] if c["start"] == start and c["cert"].certified]
            ax[0].plot([c["J"] for c in rows], [c["cert"].rate for c in rows], mk, color=col,
                       label=f"certified, {start} start")
            ax[0].plot([c["J"] for c in rows], [c["cert"].simulated_rate for c in rows], mk, color=col, alpha=0.35,
                       label=f"simulated worst (P-norm), {start}")
        ax[0].set_xticks(sorted({c["J"] for c in r["certs"]}))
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
                nk, n0 = np.linalg.norm(XK, axis=1), np.maximum(np.linalg.norm(G, axis=1), 1e-12)
                ok = nk <= 1e-3 * n0
                down = ~ok & (nk < n0)
            bad = ~ok & ~down
            fig, ax = plt.subplots(figsize=(6.4, 5.2))
            ax.scatter(G[ok, 1], G[ok, 3], s=6, c="C2", label=f"reaches 1e-3 ||x0|| in {r['steps']} samples")
            ax.scatter(G[down, 1], G[down, 3], s=6, c="C1", label="smaller than ||x0||, not 1e-3")
            ax.scatter(G[bad, 1], G[bad, 3], s=6, c="C3", label="not smaller than ||x0|| (diverges)")
            ax.plot(ell[0], ell[1], "k", lw=2, label=f"certified region (rate {cert.rate:.5f})")
            ax.set_xlabel("attack angle x2 [deg]")
            ax.set_ylabel("pitch angle x4 [deg]")
            ax.set_title("AFTI-16, J = 1 cold-started network loop (slice x1 = x3 = 0)", fontsize=10)
            ax.legend(fontsize=7, loc="upper left", framealpha=0.9)
            fig.tight_layout()
            fig.savefig(FIG / "closed_loop_afti16.png", dpi=120)
            plt.close(fig)

    # 3. simulated convergence against layers per sample, one panel per problem
    names = list(results)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.4), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names):
        r = results[name]
        for start, ls, col in (("warm", "-", "C0"), ("cold", "--", "C1")):
            ax.semilogx(SIM_LAYERS, [r["conv"][(start, J)] for J in SIM_LAYERS], ls, marker="o", ms=3,
                        color=col, label=f"{start} start")
        ax.set_title(f"{name} ({int(r['ex_ok'].sum())} states)", fontsize=9)
        ax.set_xlabel("layers per sample J")
        ax.set_ylim(-0.03, 1.03)
    axes[0][0].set_ylabel("fraction that converges")
    axes[0][0].legend(fontsize=8)
    fig.suptitle("network loops from the sampled box states where the exact MPC loop converges", fontsize=10)
    fig.tight_layout()
    fig.savefig(FIG / "closed_loop_convergence.png", dpi=120)
    plt.close(fig)


def _kind(cert):
    """A certificate's scope, in words, for the tables."""
    if not cert.certified:
        return "not certified"
    if cert.region is None:
        return "global"
    if cert.layers_per_step is None:  # the exact MPC loop: no network state
        return f"regional: only ||x0||_2 <= {fmt(cert.region['x_radius'], 3)}"
    return f"regional: only ||x0||_2 <= {fmt(cert.region['x_radius'], 3)}, network cold at the first sample"


def _inside(cert, X0):
    """How many of the states X0 (network started at zero) the certificate covers."""
    return int(sum(cert.contains(x) for x in X0))


def write_report(results, seconds, args):
    L = []
    w = L.append
    w("# Closed-loop certificates: the plant under a J-layer network")
    w("")
    w(f"Generated by `reports/closed_loop.py` (suite `{Path(args.suite).name}`, {args.samples} random states "
      f"per problem plus up to 16 box vertices, seed 0; {seconds / 60:.0f} min on this machine). "
      "The *network loop* is what a user deploys: at every sample the merged network (Jacobi "
      "scaling, gain K = k I with the fastest scalar k of `lurie_cert.spectral.optimal_scalar_gain`, "
      "given per problem) runs J layers, warm-started from the previous sample's last iterate or cold-started "
      "from zero, its first move is clipped to the input bounds, and the plant steps "
      "(`lurie_cert.closed_loop`, simulated with the network code `unroll`). Certificates use the "
      "`repeated` multiplier; each was verified in numpy at the returned point (relative margin 1e-8) "
      "and refused if any simulated trajectory of the network loop decayed slower than its rate.")
    w("")
    w("Two kinds of certificate. *Global*: ||xi_k||_P <= rate^k ||xi_0||_P for every initial plant "
      "state and network state (xi = (x, w) warm, x cold). *Regional*: the same inequality only inside "
      "the invariant ellipsoid xi' P xi <= 1; the tables give the radius r of the ball of plant states "
      "||x0||_2 <= r that it contains when the network starts at zero. A regional rate says nothing "
      "outside that ball. With bounded inputs a global rate can never be below rho(A), and an "
      "open-loop unstable (or marginally stable) plant has none.")
    w("")
    w("Sources: " + ", ".join(f"{n} `{r['src']}`" for n, r in results.items()) + ".")
    w("")
    w("## Summary per problem")
    w("")
    w("| problem | rho(A) | fewest certified J, warm | fewest certified J, cold | fewest J converging in "
      "simulation, warm / cold | exact MPC loop: rate at the origin / worst simulated decay / certificate |")
    w("|---|---|---|---|---|---|")
    for name, r in results.items():
        cells = []
        for start in ("warm", "cold"):
            rows = [c for c in r["certs"] if c["start"] == start]
            good = [c for c in rows if c["cert"].certified]
            if not rows:
                cells.append("not run (below)")
            elif not good:
                cells.append(f"none of J = {', '.join(str(c['J']) for c in rows)}")
            else:
                c = good[0]
                cells.append(f"{c['J']}: rate {fmt(c['cert'].rate, 6)} ({_kind(c['cert'])})")
        fw, fc = fewest(r["conv"], "warm"), fewest(r["conv"], "cold")
        ec = r["exact_cert"]
        ec_txt = "not run (over 30 units)" if ec is None else (f"{fmt(ec.rate, 5)} ({_kind(ec)})" if ec.certified
                                                               else "not certified")
        dec = r["ex_decay"][r["ex_ok"]]
        w(f"| {name} | {fmt(r['rho_a'], 5)} | {cells[0]} | {cells[1]} | {fw or '> 64'} / {fc or '> 64'} "
          f"(over {int(r['ex_ok'].sum())} states) | {fmt(r['rho_unc'], 5)} / "
          f"{fmt(float(np.nanmax(dec)) if dec.size else None, 4)} / {ec_txt} |")
    w("")
    w("*fewest certified J*: the smallest J of the scan in the problem's section with a verified "
      "certificate (J = 1 is the smallest there is), with its rate per sample and its scope. "
      "*fewest J converging*: the smallest J of "
      f"{', '.join(map(str, SIM_LAYERS))} at which the network loop, network started at zero, reaches "
      "||x_K|| <= 1e-3 ||x_0|| within the problem's K samples from *every* sampled state of its box "
      "from which the exact MPC loop does (their number is given), and does so at every larger J of that "
      "list; it is measured, not certified. *exact MPC loop*: the spectral radius at the origin of "
      "A + B Y_f, Y_f the unconstrained MPC law (no constraint active), the worst per-sample decay "
      "(||x_30|| / ||x_0||)^(1/30) of its simulations from those same states (above 1: the 2-norm grows "
      "over the first 30 samples while the input saturates), and its certificate "
      "(`layers_per_step=None`: the network's fixed point as one implicit channel, lem:imp_NN).")
    w("")
    w("## Scope of the regional claims")
    w("")
    any_regional = False
    for name, r in results.items():
        regional = [c for c in r["certs"] if c["cert"].certified and c["cert"].region is not None]
        if r["exact_cert"] is not None and r["exact_cert"].certified and r["exact_cert"].region is not None:
            regional.append({"start": "exact", "J": None, "cert": r["exact_cert"]})
        for c in regional:
            any_regional = True
            cert = c["cert"]
            what = "the exact MPC loop" if c["J"] is None else f"J = {c['J']}, {c['start']} start"
            w(f"- {name}, {what}: rate {fmt(cert.rate, 6)} per sample only inside its ellipsoid, which "
              f"contains the ball ||x0||_2 <= {fmt(cert.region['x_radius'], 3)} (network cold at the first "
              f"sample); it covers {_inside(cert, r['X0'])} of the {len(r['X0'])} sampled states of the box "
              f"[{', '.join(f'{a:g}..{b:g}' for a, b in zip(r['lo'], r['hi']))}]. The loop's rate at the "
              f"origin is {fmt(cert.lower_bound, 6)}: no rate near the origin can be faster.")
    if not any_regional:
        w("No certificate in this report is regional.")
    w("")
    for name, r in results.items():
        w(f"## {name}")
        w("")
        ok, grew = r["ex_ok"], r["ex_grew"]
        w(f"Network: K = {r['gain']:.6g} I, spectral rate {fmt(r['layer_rate'], 6)} per layer towards the MPC "
          f"(at K = 0, rho(D) = {fmt(r['rho_d0'], 5)}"
          + (": the K = 0 iteration diverges" if r["rho_d0"] > 1 else "") + ").")
        w("")
        w(f"rho(A) = {fmt(r['rho_a'], 6)}; {r['units']} units. The exact MPC loop converges "
          f"(||x_K|| <= 1e-3 ||x_0||, K = {r['steps']} samples) from {int(ok.sum())} of {ok.size} sampled states "
          f"of the box [{', '.join(f'{a:g}..{b:g}' for a, b in zip(r['lo'], r['hi']))}]"
          + (f"; from {int(grew.sum())} its state grows by more than 1e3" if grew.any() else "")
          + (f"; from {int((~ok & ~grew).sum())} it neither reaches 1e-3 nor grows by 1e3 within those "
             f"samples (slow, not shown divergent: its rate at the origin is {fmt(r['rho_unc'], 5)})"
             if (~ok & ~grew).any() else "")
          + (f" ({r['failures']} states dropped: `solve_exact` failed)" if r["failures"] else "") + ".")
        w("")
        if name in NOT_RUN:
            w(f"Certificates not run: {NOT_RUN[name]}.")
            w("")
        if r["certs"]:
            w("| start | J | certified | rate | scope | lower bound | simulated worst decay (P-norm) | time |")
            w("|---|---|---|---|---|---|---|---|")
            for c in r["certs"]:
                cert = c["cert"]
                w(f"| {c['start']} | {c['J']} | {'yes' if cert.certified else 'no'} | {fmt(cert.rate, 6)} | "
                  f"{_kind(cert)} | {fmt(cert.lower_bound, 5)} | {fmt(cert.simulated_rate, 5)} | "
                  f"{c['seconds']:.0f} s |")
            w("")
            w("*lower bound*: global certificates, the largest of rho(A) (inputs bounded) and the spectral "
              "radius of the lifted loop over linear gains in the multiplier's class; regional ones, the "
              "loop's spectral radius at the origin. *simulated worst decay*: the slowest "
              "(||xi_k||_P / ||xi_0||_P)^(1/k) over 24 simulated trajectories of the network loop in the "
              "certificate's norm, from random lifted states at 0.1 to 100 times the size where a unit "
              "leaves its dead zone (global) or inside the ellipsoid, half near its boundary (regional); "
              "it can never exceed the rate.")
            reasons = [(c, c["cert"].reason or "; ".join(c["cert"].notes[:1])) for c in r["certs"]]
            reasons = [(c, x) for c, x in reasons if x]
            if reasons:
                w("")
                w("Reasons and notes:")
                w("")
                for c, x in reasons:
                    w(f"- {c['start']} J = {c['J']} ({'certified' if c['cert'].certified else 'not certified'}): {x}")
            w("")
        if r["exact_cert"] is not None:
            ec = r["exact_cert"]
            w(f"Exact MPC loop: {'certified, rate ' + fmt(ec.rate, 6) + ' (' + _kind(ec) + ')' if ec.certified else 'not certified: ' + str(ec.reason)}"
              f"; simulated worst decay in its norm {fmt(ec.simulated_rate, 5)}.")
            w("")
        w("Converged fraction of those states, network started at zero (warm / cold): "
          + ", ".join(f"J = {J}: {r['conv'][('warm', J)]:.2f} / {r['conv'][('cold', J)]:.2f}" for J in SIM_LAYERS)
          + ".")
        w("")
    w("## Figures")
    w("")
    for fig, cap in (("closed_loop_seed.png",
                      "Seed (examples/suite/seed.toml). Left: the certified global rate per sample against J "
                      "for the warm- and cold-started network loops, with the slowest simulated decay in each "
                      "certificate's norm (the 24 trajectories of the table), rho(A) (below which no global "
                      "rate with bounded inputs can go), the exact MPC loop's certified rate and its spectral "
                      "radius at the origin. Right: 12 simulated J = 1 warm-started loops, from random states "
                      "of the box [-200, 200]^2 and ten times it (every third), ||xi_k||_P / ||xi_0||_P against "
                      "the certified bound rate^k."),
                     ("closed_loop_afti16.png",
                      "AFTI-16 (examples/suite/afti16.toml), the J = 1 cold-started network loop of the table, "
                      "in the plane of attack angle x2 and pitch angle x4 (x1 = x3 = 0): the slice of its "
                      "certified invariant ellipsoid (the only states where its rate is claimed) and a 41 x 41 "
                      "grid of states coloured by what the simulated loop does within the report's K samples: "
                      "reaches 1e-3 of its start, ends smaller than its start, or not. At the certified rate "
                      "0.9999 per sample the P-norm need only shrink by about 10 in those samples, so states "
                      "of the ellipsoid may be orange; colours outside it are measured, not certified."),
                     ("closed_loop_convergence.png",
                      "One panel per problem: the fraction of the sampled box states (those from which the "
                      "exact MPC loop converges; their number in the title) from which the network loop "
                      "reaches 1e-3 of its start within the problem's K samples, against layers per sample, "
                      "warm and cold; measured, not certified.")):
        if (FIG / fig).exists():
            w(f"![{fig}](figures/{fig})")
            w("")
            w(cap)
            w("")
    OUT.write_text("\n".join(L) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
