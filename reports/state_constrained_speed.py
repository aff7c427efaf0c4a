"""State-constrained builds and evaluation at 12 states: build time, and the network against DAQP.

For each problem (default: ``masses_state`` and ``quadcopter`` of
``examples/suite/``, over the state box of its ``[meta]`` table) this script
runs, as separate processes with one BLAS thread:

1. ``lurie-cert build PROBLEM --tol 1e-6 --state-box BOX --samples S --out NET.npz --json``:
   wall-clock and CPU seconds of the whole command (the child's own
   ``getrusage``), its peak memory, and what it chose;
2. ``lurie-cert evaluate NET.npz --states X.npy --output U.npy --report R.csv --threads 1 --json``
   on ``--states`` random feasible states of the box (infeasible ones
   redrawn), wall-clock and CPU of the whole command, the same with
   ``--fallback exact``, and the whole command again on the states
   repeated ``--repeat`` times (its fixed cost spread as in a batch run);
3. ``lurie-cert certify PROBLEM --state-box BOX --json`` (regional), against
   its ``--time-budget`` (default 60 s);

and in this process: the kernel alone (``evaluate_batch``, one thread, the
second of two calls: the first one also derives the cache's law
certificates; the least of three runs), and DAQP's C solve on the same
states (simple-bound / general-row form, its own timer
``info["solve_time"]``, cold start, as :func:`state_constraints.daqp_times`;
per state the least of three solves).  Soundness: no reported bound below
the actual error, against the exact MPC (:func:`lurie_cert.exact.solve_exact`,
KKT verified) and against DAQP's solution (an independent solver); with
``--fallback exact`` every first move within 1e-9 of the exact one
(relative to ``max(1, |u|)``).

The layers, the active-set solves per state and the cache's hit rate (the
share of states whose pattern at the schedule's first polish layer leads to
a cached set whose law certificate or region holds, measured with the
numpy reference of the cache) are reported per problem.

The machine may be shared: every time is given as CPU seconds too, and the
ratios to DAQP are of times measured in the same run.

Usage::

    python reports/state_constrained_speed.py                     # masses_state, quadcopter
    python reports/state_constrained_speed.py --quick --out DIR   # double_integrator_state, small

Writes ``OUT/state_constrained_speed.md`` and ``OUT/state_constrained_speed.json``
(default OUT: ``reports/``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from lurie_cert.fasteval import evaluate_batch  # noqa: E402
from lurie_cert.mpc import as_qp  # noqa: E402
from lurie_cert.netfile import load_network  # noqa: E402
from lurie_cert.suite import SUITE_DIR, load_suite_problem  # noqa: E402
from state_constraints import box_arg, daqp_data, feasible_states, read_report  # noqa: E402

PROBLEMS = ("masses_state", "quadcopter")
TOL = 1e-6
FALLBACK_TOL = 1e-9
TARGETS = {"masses_state": 180.0, "quadcopter": 300.0}  # build seconds, the "Done when"


def run_cli(argv):
    """``lurie-cert ARGV --json`` in a child process: ``(exit, JSON, wall s, CPU s, peak MiB)``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "LURIE_CERT_QUIET_COMPILE": "1"}
    cmd = [sys.executable, "-c", "import sys; from lurie_cert.cli import main; sys.exit(main())",
           *map(str, argv), "--json"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    try:
        data = json.loads(proc.stdout)
    except json.JSONDecodeError:
        raise RuntimeError(f"lurie-cert {' '.join(map(str, argv))}: no JSON (exit {proc.returncode}); "
                           f"stderr:\n{proc.stderr[-2000:]}") from None
    return proc.returncode, data, wall, cpu, after.ru_maxrss / 1024


def daqp_solve(qp, X, m, repeats=3):
    """DAQP, cold, on every state: its own solve times (s), first moves, and non-optimal exits.

    Each state is solved ``repeats`` times, each a cold start; its time is the least of them (DAQP's
    timer is a clock: on shared cores a solve descheduled half-way counts the other job's time).
    """
    import daqp
    from ctypes import c_int

    data, H2, A = daqp_data(qp)
    f, bu, bl = data(X[0])
    sense = np.zeros(bu.size, dtype=c_int)
    model = daqp.Model()
    model.setup(H2, f, A, bu, bl, sense.copy())
    t, t1, U, bad = np.empty(X.shape[0]), np.empty(X.shape[0]), np.empty((X.shape[0], m)), 0
    for i, x in enumerate(X):
        f, bu, bl = data(x)
        times = []
        for _ in range(repeats):
            model.update(f=f, bupper=bu, blower=bl, sense=sense.copy())
            u, _, flag, info = model.solve()
            times.append(info["solve_time"])
        t[i], t1[i], U[i] = min(times), times[0], np.asarray(u)[:m]
        bad += int(flag != 1)
    return t, t1, U, bad


def cache_hit_rate(built, X, tol):
    """Share of ``X`` whose pattern at the schedule's first polish layer finds a cached set that holds."""
    from lurie_cert.network import unroll
    from lurie_cert.polish import Polisher, unit_pattern

    cache, net = built.cache, built.net
    if cache is None:
        return 0.0
    V = unroll(net, X, depth=built.polish.first, gain=np.asarray(built.gain)).V
    lo, hi = net.thresholds(X)
    pat = unit_pattern(V, lo, hi)
    pol = Polisher(net, cache)
    _, bound, _, law = cache.certify_laws(pol, X, pat, tol)
    rest = np.flatnonzero(~law)
    _, found = cache.locate(X[rest], pat[rest], lo[rest], hi[rest])
    return float((law.sum() + found.sum()) / X.shape[0])


def one_problem(name, states, samples, seed, repeat, tmp, say):
    problem, meta = load_suite_problem(SUITE_DIR / f"{name}.toml")
    qp = as_qp(problem)
    lo, hi = np.asarray(meta["state_box_lo"], float), np.asarray(meta["state_box_hi"], float)
    path = SUITE_DIR / f"{name}.toml"
    net = Path(tmp) / f"{name}.npz"
    row = {"name": name, "n": int(problem.n), "samples": samples}
    say(f"{name}: build (--samples {samples})")
    code, b, wall, cpu, mem = run_cli(["build", path, "--tol", TOL, box_arg(lo, hi), "--samples", samples,
                                       "--out", net])
    row.update(build_exit=code, build_status=b.get("status"), build_wall_s=wall, build_cpu_s=cpu,
               build_peak_mib=mem, build_target_s=TARGETS.get(name))
    if code != 0:
        row["build_reason"] = b.get("reason")
        return row
    ch = b["chosen"]
    row.update(units=int(b["units"]), cap=int(b["depth"]), schedule=ch["schedule"],
               cached_sets=int(ch["cached_sets"]), build_uncertified=int(b["check"]["uncertified"]),
               build_states=int(b["check"]["states"]),
               schedules_measured=[{k: c[k] for k in ("schedule", "layers_mean", "solves_mean", "uncertified",
                                                      "work", "measured_states", "cpu_us_per_state")}
                                   for c in b["candidates"]])
    say(f"  build {wall:.0f} s wall, {cpu:.0f} s CPU, {mem:.0f} MiB; {ch['schedule']}, cap {b['depth']}")

    X, U_exact, infeasible, kkt = feasible_states(problem, lo, hi, states, seed)
    m = problem.m
    u_star = U_exact[:, :m]
    X_path = Path(tmp) / f"{name}_X.npy"
    np.save(X_path, X)
    U_path, R_path = Path(tmp) / f"{name}_U.npy", Path(tmp) / f"{name}_R.csv"
    say(f"  evaluate on {X.shape[0]} feasible states ({infeasible} infeasible draws redrawn)")
    code_e, e, wall_e, cpu_e, _ = run_cli(["evaluate", net, "--states", X_path, "--output", U_path,
                                           "--report", R_path, "--threads", 1])
    U = np.load(U_path)
    layers, bound, method = read_report(R_path)
    code_f, ef, wall_f, cpu_f, _ = run_cli(["evaluate", net, "--states", X_path, "--output", U_path,
                                            "--report", R_path, "--threads", 1, "--fallback", "exact"])
    Uf = np.load(U_path)
    # the whole command again on the states repeated: the fixed cost (Python, loading the file) spread
    # over more states, as in a batch run; the kernel's work per state does not depend on the others
    Xr_path = Path(tmp) / f"{name}_Xr.npy"
    np.save(Xr_path, np.tile(X, (repeat, 1)))
    _, _, wall_r, cpu_r, _ = run_cli(["evaluate", net, "--states", Xr_path, "--output", U_path, "--threads", 1])

    built = load_network(net)
    evaluate_batch(built, X[:8], threads=1)  # the cache's law certificates, once
    k_cpu = np.inf
    for _ in range(3):  # the least of three runs, as for DAQP
        c0 = time.process_time()
        res = evaluate_batch(built, X, threads=1)
        k_cpu = min(k_cpu, time.process_time() - c0)
    say("  DAQP on the same states")
    t_daqp, t_daqp1, U_daqp, bad = daqp_solve(qp, X, m)

    err = np.abs(U - u_star).max(axis=1)
    err_daqp = np.abs(U - U_daqp).max(axis=1)
    cert = bound <= TOL
    rel = (np.abs(Uf - u_star) / np.maximum(1.0, np.abs(u_star))).max(axis=1)
    daqp_us = 1e6 * float(t_daqp.mean())
    row.update({
        "states": int(X.shape[0]), "infeasible_draws": int(infeasible), "exact_kkt_max": kkt,
        "eval_exit": code_e, "eval_wall_us": 1e6 * wall_e / X.shape[0], "eval_cpu_us": 1e6 * cpu_e / X.shape[0],
        "kernel_cpu_us": 1e6 * k_cpu / X.shape[0],
        "daqp_us_mean": daqp_us, "daqp_us_median": 1e6 * float(np.median(t_daqp)),
        "daqp_first_solve_us_mean": 1e6 * float(t_daqp1.mean()),
        "daqp_first_solve_us_median": 1e6 * float(np.median(t_daqp1)),
        "ratio_kernel_cpu_vs_first_solve": 1e6 * k_cpu / X.shape[0] / (1e6 * float(t_daqp1.mean())),
        "daqp_not_optimal": int(bad), "daqp_vs_exact_max": float(np.abs(U_daqp - u_star).max()),
        "ratio_whole_cpu": 1e6 * cpu_e / X.shape[0] / daqp_us,
        "repeat": int(repeat), "eval_repeat_states": int(repeat * X.shape[0]),
        "eval_repeat_cpu_us": 1e6 * cpu_r / (repeat * X.shape[0]),
        "eval_repeat_wall_us": 1e6 * wall_r / (repeat * X.shape[0]),
        "ratio_whole_repeat_cpu": 1e6 * cpu_r / (repeat * X.shape[0]) / daqp_us,
        "ratio_kernel_cpu": 1e6 * k_cpu / X.shape[0] / daqp_us,
        "layers_mean": float(layers.mean()), "layers_median": float(np.median(layers)),
        "layers_max": int(layers.max()), "solves_mean": float(res.solves.mean()),
        "solves_max": int(res.solves.max()), "polished_share": float(np.mean(method == "polished")),
        "cache_hit_rate": cache_hit_rate(built, X, TOL),
        "certified_share": float(cert.mean()), "uncertified": int(np.count_nonzero(~cert)),
        "unsound_vs_exact": int(np.count_nonzero(err > bound)),
        "unsound_vs_daqp": int(np.count_nonzero(err_daqp > bound)),
        "error_max_certified": float(err[cert].max(initial=0.0)),
        "bound_max_certified": float(bound[cert].max(initial=0.0)),
        "fallback_exit": code_f, "fallback_exact": int(ef.get("fallback_exact", 0)),
        "fallback_rel_error_max": float(rel.max()),
        "fallback_above_1e-9": int(np.count_nonzero(rel > FALLBACK_TOL)),
        "fallback_cpu_us": 1e6 * cpu_f / X.shape[0],
    })
    say(f"  {100 * row['certified_share']:.2f}% certified, unsound {row['unsound_vs_exact']} (exact) "
        f"{row['unsound_vs_daqp']} (DAQP); whole {row['eval_cpu_us']:.1f} us CPU, kernel "
        f"{row['kernel_cpu_us']:.1f} us, DAQP {daqp_us:.1f} us")

    say("  regional certify")
    code_c, c, wall_c, cpu_c, _ = run_cli(["certify", path, box_arg(lo, hi)])
    row.update(certify_exit=code_c, certify_status=c.get("status"), certify_wall_s=wall_c,
               certify_cpu_s=cpu_c, certify_budget_s=float(c.get("time_budget", 60.0) or 60.0),
               certify_reason=c.get("reason"))
    return row


def render(rows, argv, started):
    L = ["# State-constrained problems: build time and evaluation against DAQP", "",
         f"Generated by `python reports/state_constrained_speed.py {' '.join(argv)}` (started {started}; do "
         "not edit by hand). One BLAS thread per process, `evaluate --threads 1`; the machine may be shared "
         "with other jobs, so CPU seconds are given beside wall-clock ones, and every ratio to DAQP is of "
         "CPU or DAQP-timer times measured in the same run. Every figure is measured (on samples of the "
         "suite's `[meta]` state box), not certified: these networks have no convergence certificate (state "
         "constraints: more units than variables), every evaluation is certified at run time or counted.", "",
         "## Build (`lurie-cert build PROBLEM --tol 1e-6 --state-box BOX --samples S`)", "",
         "| problem | states | units | samples | wall | CPU | peak memory | target | schedule chosen | measured cap |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("build_exit") != 0:
            L.append(f"| {r['name']} | {r['n']} | - | {r['samples']} | {r['build_wall_s']:.0f} s | "
                     f"{r['build_cpu_s']:.0f} s | - | - | build exit {r['build_exit']}: {r.get('build_reason')} | - |")
            continue
        tgt = r.get("build_target_s")
        met = "" if tgt is None else (f"<= {tgt:.0f} s: **{'met' if r['build_wall_s'] <= tgt else 'missed'}**")
        L.append(f"| {r['name']} | {r['n']} | {r['units']} | {r['samples']} | {r['build_wall_s']:.0f} s | "
                 f"{r['build_cpu_s']:.0f} s | {r['build_peak_mib']:.0f} MiB | {met} | {r['schedule']} | "
                 f"{r['cap']} layers |")
    L += ["", "## Evaluation on random feasible states of the box (`lurie-cert evaluate NET.npz --states X.npy "
          "--threads 1`)", "",
          "| problem | states | whole command (CPU) | whole, states repeated (CPU) | kernel (CPU) | DAQP (its "
          "timer, best of 3: mean / median; first solve: mean / median) | whole / DAQP (repeated) | kernel / DAQP "
          "(vs first solves) | layers mean / median / max | solves "
          "mean / max | cache hit | certified at 1e-6 | unsound (exact / DAQP) | `--fallback exact` max rel. error |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "states" not in r:
            continue
        L.append(f"| {r['name']} | {r['states']} | {r['eval_cpu_us']:.1f} µs (wall {r['eval_wall_us']:.1f}) | "
                 f"{r['eval_repeat_cpu_us']:.1f} µs ({r['eval_repeat_states']} states; wall "
                 f"{r['eval_repeat_wall_us']:.1f}) | {r['kernel_cpu_us']:.1f} µs | {r['daqp_us_mean']:.1f} / "
                 f"{r['daqp_us_median']:.1f} µs; {r['daqp_first_solve_us_mean']:.1f} / "
                 f"{r['daqp_first_solve_us_median']:.1f} µs | **{r['ratio_whole_cpu']:.2f}** "
                 f"({r['ratio_whole_repeat_cpu']:.2f}) | **{r['ratio_kernel_cpu']:.2f}** "
                 f"({r['ratio_kernel_cpu_vs_first_solve']:.2f}) | {r['layers_mean']:.2f} / "
                 f"{r['layers_median']:.0f} / {r['layers_max']} | {r['solves_mean']:.2f} / {r['solves_max']} | "
                 f"{100 * r['cache_hit_rate']:.1f}% | {100 * r['certified_share']:.2f}% | "
                 f"{r['unsound_vs_exact']} / {r['unsound_vs_daqp']} | {r['fallback_rel_error_max']:.2g} |")
    L += ["", "The whole command's time includes starting Python, loading the file (and re-deriving the "
          "cache's laws and certificates from the QP, where the network has a cache), the kernel, and writing "
          "the outputs (with `--report R.csv`; the repeated run writes the controls only); the kernel's "
          "is `evaluate_batch` alone, one thread, after a first call. DAQP's is its own C timer on the cold "
          "solve (no warm start), simple bounds on the inputs and two-sided general rows, per state the least "
          "of three cold solves (its timer is a clock: a solve descheduled on shared cores counts the other "
          "job's time; but the second and third solves of a state also find its data in the caches, which "
          "favours DAQP; the first solves are given too); the kernel's likewise the least of three runs over "
          "all the states. The ratios use the best-of-3 figure. Cache hit: the "
          "share of the states whose pattern at the schedule's first polish layer finds a cached set whose "
          "law certificate or region holds (numpy reference of the cache).", "",
          "## Regional certificate (`lurie-cert certify PROBLEM --state-box BOX`)", "",
          "| problem | status | wall | CPU | time budget |", "|---|---|---|---|---|"]
    for r in rows:
        if "certify_exit" in r:
            L.append(f"| {r['name']} | {r['certify_status']} (exit {r['certify_exit']}) | {r['certify_wall_s']:.1f} s "
                     f"| {r['certify_cpu_s']:.1f} s | {r['certify_budget_s']:.0f} s |")
    L += ["", "## The schedules measured by the build", ""]
    for r in rows:
        for c in r.get("schedules_measured", []):
            L.append(f"- {r['name']}: {c['schedule']}: {c['layers_mean']:.2f} layers, {c['solves_mean']:.2f} "
                     f"solves, {c['uncertified']} uncertified of {c.get('measured_states')} states, "
                     f"{c.get('cpu_us_per_state', float('nan')):.1f} µs CPU per certified state")
    return "\n".join(L) + "\n"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", default=",".join(PROBLEMS))
    ap.add_argument("--states", type=int, default=10000, help="feasible states evaluated (default 1e4)")
    ap.add_argument("--samples", type=int, default=2000, help="build --samples (default 2000, the CLI's)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=10, help="the whole command timed again on the states "
                                                            "repeated this many times (default 10)")
    ap.add_argument("--quick", action="store_true", help="double_integrator_state, 300 states, 200 samples")
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args(argv)
    if args.quick:
        args.problems, args.states, args.samples, args.repeat = "double_integrator_state", 300, 200, 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows, fails = [], 0

    def say(s):
        print(s, file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        for name in args.problems.split(","):
            r = one_problem(name, args.states, args.samples, args.seed, args.repeat, tmp, say)
            rows.append(r)
            fails += int(r.get("unsound_vs_exact", 0) > 0 or r.get("fallback_above_1e-9", 0) > 0)
            (out / "state_constrained_speed.json").write_text(json.dumps(
                {"argv": argv, "started": started, "tol": TOL, "rows": rows}, indent=1, default=float))
            (out / "state_constrained_speed.md").write_text(render(rows, argv, started))
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main())
