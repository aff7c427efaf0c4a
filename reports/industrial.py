"""Input-bounded plants of industrial size: build, soundness against DAQP, speed, polytope regions.

    python reports/industrial.py                 # writes reports/industrial.md and .json
    python reports/industrial.py --states 20000  # fewer states (a quick run; labelled in the report)

For each plant of the suite at 18-50 states (``wood_berry`` 18, ``masses_15``
30, ``masses_25`` 50):

1. ``lurie-cert build PLANT --tol 1e-6 --state-box=-1:1,... --out NET.npz``
   in a child process: wall clock, CPU time and peak resident memory of
   that process (``os.wait4``);
2. the same random states of the box [-1, 1]^n (1e5 by default) through
   ``lurie-cert evaluate NET.npz --states X.npy --output U.npy --threads 1``
   (the whole command, timed: wall and CPU), then once more with
   ``--report`` for the per-state bounds;
3. DAQP (``daqp.solve``, simple-bound form: the inputs' bounds only, A empty)
   on the same states in the same run, cold, with its own C timer
   ``info["solve_time"]``; its solution is the independent reference: a
   state is *unsound* when ``|u - u_daqp|_inf`` exceeds the reported bound
   by more than DAQP's own error (measured on a subset against lurie-cert's
   exact solver, and at most 1e-9 allowed);
4. on ``wood_berry``, a polytope region (``--state-region``): the box
   [-1, 1]^18 cut by |xD| <= 0.5 and |xB| <= 0.5 mol% (xD = y11 + y12,
   xB = y21 + y22, the compositions) and by bounds on the sums of the
   reflux and steam moves already in the delay chains; the network's bounds
   are checked at polytope vertices (LPs with random objectives) and at
   random interior points (hit-and-run), against DAQP.

Every timing comes from a shared 2-core machine, one BLAS thread per
process; the ratios of times measured in the same run are what to compare.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
os.environ.update(THREAD_ENV)

from lurie_cert.exact import solve_exact  # noqa: E402
from lurie_cert.mpc import as_qp  # noqa: E402
from lurie_cert.netfile import load_network  # noqa: E402
from lurie_cert.region import StateRegion  # noqa: E402
from lurie_cert.suite import SUITE_DIR, load_suite_problem  # noqa: E402

PLANTS = ("wood_berry", "masses_15", "masses_25")
LIMITS = {"wood_berry": 300.0, "masses_15": 300.0, "masses_25": 900.0}  # build budgets (s)
TOL = 1e-6
SEED = 20261218
EXACT_SUBSET = 2000
DAQP_SLACK = 1e-9  # the most DAQP's own error may add to a comparison


def lurie_cmd():
    exe = Path(sys.executable).with_name("lurie-cert")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "lurie_cert.cli"]


def run_child(cmd, timeout=None):
    """``(returncode, stdout, stderr, wall_s, cpu_s, peak_rss_bytes)`` of one child process."""
    env = {**os.environ, **THREAD_ENV}
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env)
        deadline = None if timeout is None else t + timeout
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if deadline is not None and time.perf_counter() > deadline:
                proc.kill()
                pid, status, ru = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
        wall = time.perf_counter() - t
        code = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return (code, out.read().decode(), err.read().decode(), wall, ru.ru_utime + ru.ru_stime,
                ru.ru_maxrss * 1024)


def daqp_cold(qp, X):
    """DAQP on every state, simple-bound form, cold: ``(U, solve_time per state, flags, iterations)``."""
    from ctypes import c_int

    import daqp

    G = np.asarray(qp.G)
    rows = [i for i in qp.network_rows]
    lb, ub = np.full(qp.nu, -np.inf), np.full(qp.nu, np.inf)
    for i in rows:
        nz = np.flatnonzero(G[i])
        if nz.size != 1 or np.any(np.asarray(qp.S_u)[i]):
            raise ValueError("not an input-bounded QP (a row that is not a simple bound)")
        j, c = nz[0], G[i, nz[0]]
        if c > 0:
            ub[j] = min(ub[j], qp.w[i] / c)
        else:
            lb[j] = max(lb[j], qp.w[i] / c)
    H2 = np.ascontiguousarray(2 * np.asarray(qp.H))
    Fx2 = X @ (2 * np.asarray(qp.F)).T
    A = np.zeros((0, qp.nu))
    sense = np.zeros(qp.nu, dtype=c_int)
    U = np.empty((X.shape[0], qp.m))
    st, flags, iters = np.empty(X.shape[0]), np.empty(X.shape[0], int), np.empty(X.shape[0], int)
    for i in range(X.shape[0]):
        xs, _, flag, info = daqp.solve(H2, np.ascontiguousarray(Fx2[i]), A, ub, lb, sense)
        U[i], st[i], flags[i], iters[i] = xs[: qp.m], info["solve_time"], flag, info["iterations"]
    return U, st, flags, iters


_PROFILE = r"""
import json, sys, time
import numpy as np
t0 = time.process_time()
from lurie_cert.netfile import load_network
from lurie_cert.fasteval import evaluate_batch
t1 = time.process_time()
b = load_network(sys.argv[1])
t2 = time.process_time()
X = np.load(sys.argv[2])
evaluate_batch(b, X[:10], threads=1)
t3 = time.process_time()
r = evaluate_batch(b, X, threads=1)
t4 = time.process_time()
print(json.dumps({"import_s": t1 - t0, "load_network_s": t2 - t1, "first_batch_s": t3 - t2,
                  "kernel_us": (t4 - t3) / X.shape[0] * 1e6, "solves_mean": float(r.solves.mean()),
                  "cached_sets": 0 if b.cache is None else int(b.cache.n_sets)}))
"""


def kernel_profile(net, X):
    """Where the whole command's CPU time goes: imports, loading (re-derivation, cache laws), the first
    batch (law certificates attached), and the kernel per state (CPU time, in a child process)."""
    X_path = Path(net).with_name("profile_X.npy")
    np.save(X_path, X)
    code, out, err, *_ = run_child([sys.executable, "-c", _PROFILE, str(net), str(X_path)])
    return json.loads(out) if code == 0 else {"error": (err.strip().splitlines() or [""])[-1][:200]}


def evaluate_cmd(net, X_path, U_path, report=None):
    cmd = lurie_cmd() + ["evaluate", str(net), "--states", str(X_path), "--output", str(U_path),
                         "--threads", "1", "--json"]
    if report is not None:
        cmd += ["--report", str(report)]
    return run_child(cmd)


def soundness(built, qp, X, U, bound, U_daqp, flags):
    """Count states whose reported bound is below the error against DAQP (beyond DAQP's own error)."""
    n_sub = min(EXACT_SUBSET, X.shape[0])
    U_ex = np.asarray(solve_exact(qp, X[:n_sub]).u)[:, : qp.m]
    daqp_err = float(np.abs(U_daqp[:n_sub] - U_ex).max())
    slack = min(DAQP_SLACK, max(daqp_err, 1e-15) * 10)
    err = np.abs(U - U_daqp).max(axis=1)
    ok = flags == 1
    # a state where the bound is below the error against DAQP is arbitrated by the exact solver
    # (active set verified by its KKT conditions): either the network or DAQP is wrong there
    flagged = np.flatnonzero(~ok | (err > bound))
    unsound, daqp_wrong = 0, []
    if flagged.size:
        U_fx = np.asarray(solve_exact(qp, X[flagged]).u)[:, : qp.m]
        e_net = np.abs(U[flagged] - U_fx).max(axis=1)
        unsound = int(np.count_nonzero(e_net > bound[flagged]))
        daqp_wrong = np.abs(U_daqp[flagged] - U_fx).max(axis=1)[e_net <= bound[flagged]].tolist()
    return {"states": int(X.shape[0]), "daqp_not_optimal": int(np.count_nonzero(~ok)),
            "daqp_error_vs_exact_subset": daqp_err, "slack": slack,
            "above_bound_vs_daqp": int(np.count_nonzero(ok & (err > bound))),
            "daqp_wrong_there": daqp_wrong,
            "unsound": unsound,
            "unsound_strict": int(np.count_nonzero(ok & (err > bound))),
            "uncertified": int(np.count_nonzero(~(bound <= built.tol))),
            "error_max": float(err[ok].max()), "bound_max": float(bound.max()),
            "network_vs_exact_subset": float(np.abs(U[:n_sub] - U_ex).max())}


def bench_plant(name, states, work, log):
    path = SUITE_DIR / f"{name}.toml"
    problem, meta = load_suite_problem(path)
    n = problem.n
    qp = as_qp(problem)
    net = work / f"{name}.npz"
    box = "--state-box=" + ",".join(f"{a:g}:{b:g}" for a, b in zip(meta["state_box_lo"], meta["state_box_hi"]))
    cmd = lurie_cmd() + ["build", str(path), "--tol", str(TOL), box, "--out", str(net), "--json"]
    log(f"{name}: build ({n} states)")
    code, out, err, wall, cpu, rss = run_child(cmd, timeout=2 * LIMITS[name])
    row = {"name": name, "n": n, "m": problem.m, "N": problem.N, "units": problem.N * problem.m,
           "build": {"exit": code, "wall_s": wall, "cpu_s": cpu, "peak_rss_gb": rss / 1e9,
                     "limit_s": LIMITS[name], "command": "lurie-cert " + " ".join(cmd[len(lurie_cmd()):])}}
    if code != 0:
        row["build"]["error"] = (err.strip().splitlines() or [""])[-1][:300]
        return row
    b = json.loads(out)
    row["build"].update({k: b.get(k) for k in ("depth", "rate", "error_bound", "scaling", "lower_bound")})
    row["build"]["region_bound"] = b["chosen"].get("region_bound")
    row["build"]["schedule"] = b["chosen"].get("schedule")
    built = load_network(net)
    rng = np.random.default_rng(SEED)
    X = rng.uniform(meta["state_box_lo"], meta["state_box_hi"], size=(states, n))
    X_path, U_path, R_path = work / f"{name}_X.npy", work / f"{name}_U.npy", work / f"{name}_R.json"
    np.save(X_path, X)
    log(f"{name}: whole evaluate command on {states} states")
    best = None
    for _ in range(2):
        code, out, err, wall, cpu, _ = evaluate_cmd(net, X_path, U_path)
        if code not in (0, 1):
            row["evaluate_error"] = (err.strip().splitlines() or [""])[-1][:300]
            return row
        if best is None or wall < best[0]:
            best = (wall, cpu, json.loads(out))
    wall, cpu, ev = best
    code, out, err, *_ = evaluate_cmd(net, X_path, work / f"{name}_U2.npy", report=R_path)
    rep = json.loads(R_path.read_text())
    U = np.load(U_path)
    bound = np.asarray(rep["bound"], float)
    log(f"{name}: DAQP on the same {states} states")
    U_d, st, flags, iters = daqp_cold(qp, X)
    row["evaluate"] = {"states": states, "whole_us": wall / states * 1e6, "whole_cpu_us": cpu / states * 1e6,
                       "layers_mean": ev.get("layers_mean"), "polished": ev.get("polished"),
                       "uncertified": ev.get("uncertified"), "outside_region": ev.get("outside_region")}
    med = np.median(st)
    quiet = st <= max(10 * med, med + 50e-6)  # a solve far above the median waited for a core (loaded machine)
    row["daqp"] = {"solve_us": float(st.mean() * 1e6), "solve_us_median": float(med * 1e6),
                   "solve_us_quiet": float(st[quiet].mean() * 1e6), "preempted": float(1 - quiet.mean()),
                   "iterations_mean": float(iters.mean()), "not_optimal": int(np.count_nonzero(flags != 1))}
    row["ratio_whole_to_daqp"] = row["evaluate"]["whole_us"] / row["daqp"]["solve_us"]
    row["ratio_cpu_to_daqp"] = row["evaluate"]["whole_cpu_us"] / row["daqp"]["solve_us"]
    row["ratio_cpu_to_daqp_quiet"] = row["evaluate"]["whole_cpu_us"] / row["daqp"]["solve_us_quiet"]
    row["kernel"] = kernel_profile(net, X)
    row["soundness"] = soundness(built, qp, X, U, bound, U_d, flags)
    return row


def wood_berry_polytope(n):
    """|x_i| <= 1, |xD|, |xB| <= 0.5 (compositions), |chain sums| <= 2 per input (moves in the pipeline)."""
    H, h = [np.eye(n), -np.eye(n)], [np.ones(n), np.ones(n)]
    comp = np.zeros((2, n))
    comp[0, [0, 1]] = 1.0
    comp[1, [2, 3]] = 1.0
    # chains: 11 (state 4), 12 (5-7), 21 (8-14), 22 (15-17); reflux feeds 11 and 21, steam 12 and 22
    reflux, steam = np.zeros(n), np.zeros(n)
    reflux[[4] + list(range(8, 15))] = 1.0
    steam[list(range(5, 8)) + list(range(15, 18))] = 1.0
    for row, lim in ((comp[0], 0.5), (comp[1], 0.5), (reflux, 2.0), (steam, 2.0)):
        H += [row[None], -row[None]]
        h += [np.array([lim]), np.array([lim])]
    return np.vstack(H), np.concatenate(h)


def bench_polytope(work, states, log):
    name = "wood_berry"
    path = SUITE_DIR / f"{name}.toml"
    problem, meta = load_suite_problem(path)
    n = problem.n
    qp = as_qp(problem)
    H, h = wood_berry_polytope(n)
    region_file = work / "wood_berry_region.toml"
    region_file.write_text("[polytope]\nH = [" + ",\n     ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in H)
                           + "]\nh = [" + ", ".join(repr(float(v)) for v in h) + "]\n")
    net = work / "wood_berry_polytope.npz"
    cmd = lurie_cmd() + ["build", str(path), "--tol", str(TOL), "--state-region", str(region_file),
                         "--out", str(net), "--json"]
    log("wood_berry: build over the polytope")
    code, out, err, wall, cpu, rss = run_child(cmd, timeout=900)
    row = {"name": name, "n": n, "facets": int(H.shape[0]),
           "build": {"exit": code, "wall_s": wall, "cpu_s": cpu, "peak_rss_gb": rss / 1e9}}
    if code != 0:
        row["build"]["error"] = (err.strip().splitlines() or [""])[-1][:300]
        return row
    b = json.loads(out)
    row["build"].update({k: b.get(k) for k in ("depth", "rate", "error_bound")})
    row["build"]["region_bound"] = b["chosen"].get("region_bound")
    built = load_network(net)
    reg = StateRegion.polytope(H, h)
    rng = np.random.default_rng(SEED + 1)
    V = reg.extreme_points(rng, 256)
    inside = reg.sample(rng, states)
    corners = np.where(rng.random((1000, n)) < 0.5, 1.0, -1.0)  # box corners: most outside the polytope
    out_rows = {}
    for label, X in (("vertices", V), ("inside", inside), ("box corners", corners)):
        X_path, U_path, R_path = work / "p_X.npy", work / "p_U.npy", work / "p_R.json"
        np.save(X_path, X)
        code, out, err, wall, cpu, _ = evaluate_cmd(net, X_path, U_path, report=R_path)
        ev = json.loads(out)
        bound = np.asarray(json.loads(R_path.read_text())["bound"], float)
        U_d, st, flags, _ = daqp_cold(qp, X)
        s = soundness(built, qp, X, np.load(U_path), bound, U_d, flags)
        s.update({"outside_region": ev.get("outside_region"), "in_region": int(np.count_nonzero(built.in_region(X)))})
        out_rows[label] = s
        log(f"wood_berry polytope, {label}: {s}")
    # the a priori bound alone (full depth, no early exit, no polish) at the vertices
    from lurie_cert.fasteval import evaluate_batch

    res = evaluate_batch(built, V, early_exit=False)
    U_d, *_ = daqp_cold(qp, V)
    row["apriori_at_vertices"] = {"error_max": float(np.abs(res.U - U_d).max()), "error_bound": built.error_bound}
    row["checks"] = out_rows
    return row


def render(data):
    L = ["# Industrial-size plants: build, soundness against DAQP, speed", "",
         f"Generated by `{data['command']}` (do not edit by hand); started {data['started']}, "
         f"{data['seconds'] / 60:.1f} min on a shared 2-core machine (load average at start "
         f"{data['loadavg_start']}, at the end {data['loadavg_end']}), one BLAS thread per process. "
         "Timings from a loaded machine: compare the ratios measured in the same run.", "",
         "## Builds (`lurie-cert build PLANT --tol 1e-6 --state-box=-1:1,... --out NET.npz`)", "",
         "| plant | n | units | build wall | CPU | peak memory | budget | certified depth | rate | region bound | schedule |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["plants"]:
        b = r["build"]
        if b["exit"] != 0:
            L.append(f"| {r['name']} | {r['n']} | {r['units']} | {b['wall_s']:.0f} s (exit {b['exit']}: "
                     f"{b.get('error', '')}) | | | {b['limit_s']:.0f} s | | | | |")
            continue
        L.append(f"| {r['name']} | {r['n']} | {r['units']} | {b['wall_s']:.0f} s | {b['cpu_s']:.0f} s | "
                 f"{b['peak_rss_gb']:.2f} GB | {b['limit_s']:.0f} s | {b['depth']} | {b['rate']:.4f} | "
                 f"{b['region_bound']} | {b['schedule']} |")
    L += ["", "*region bound*: how the maximum of ||T_x(0)||_P over the box was bounded: `lagrangian` is the "
          "verified dual of the Shor relaxation (`lurie_cert.bounds.affine_norm_max`; its looseness against the "
          "vertex maximum where 2^n is small is in [region_bounds.md](region_bounds.md)).", "",
          "## Evaluation on random states of the box, against DAQP (same states, same run)", "",
          "| plant | states | whole command per state (wall / CPU) | DAQP C solve (own timer, mean / quiet mean / "
          "median) | CPU / DAQP quiet | layers mean | polished | uncertified | bound below error vs DAQP | unsound | "
          "max error vs DAQP | max bound | DAQP error (subset vs exact) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["plants"]:
        if "evaluate" not in r:
            continue
        e, d, s = r["evaluate"], r["daqp"], r["soundness"]
        L.append(f"| {r['name']} | {e['states']} | {e['whole_us']:.2f} / {e['whole_cpu_us']:.2f} µs | "
                 f"{d['solve_us']:.2f} / {d['solve_us_quiet']:.2f} / {d['solve_us_median']:.2f} µs | "
                 f"{r['ratio_cpu_to_daqp_quiet']:.2f} | "
                 f"{e['layers_mean']:.2f} | {100 * e['polished']:.1f}% | {e['uncertified']} | "
                 f"{s['above_bound_vs_daqp']} | {s['unsound']} | {s['error_max']:.3g} | {s['bound_max']:.3g} | "
                 f"{s['daqp_error_vs_exact_subset']:.2g} |")
    wrong = [e for r in data["plants"] if "soundness" in r for e in r["soundness"]["daqp_wrong_there"]]
    L += ["", "*bound below error vs DAQP*: states whose reported bound is below |u - u_daqp|_inf (DAQP "
          "status optimal). Each is re-solved by lurie-cert's exact solver (active set verified by its KKT "
          "conditions); *unsound*: states where the network's error against that solution exceeds its "
          "bound. " + (f"At the {len(wrong)} flagged state(s) DAQP itself was off the exact solution by "
                       f"{min(wrong):.2g} to {max(wrong):.2g} (its mean error on the first 2000 states is in the "
                       "last column). " if wrong else "") + "*whole command*: the `evaluate` process from start to exit (loading and re-checking "
          "the network file, reading the states, writing U.npy), divided by the states; on a loaded machine "
          "its CPU time is the figure to compare with DAQP's C timer, whose *quiet mean* leaves out the solves "
          "above max(10 x median, median + 50 µs), which waited for a core.", "",
          "Where the whole command's CPU time goes (a child process, CPU time):", "",
          "| plant | imports | load_network (re-derivation, cached laws) | first batch (law certificates) | "
          "kernel per state | solves per state | cached sets |", "|---|---|---|---|---|---|---|"]
    for r in data["plants"]:
        k = r.get("kernel")
        if not k or "error" in k:
            continue
        L.append(f"| {r['name']} | {k['import_s']:.2f} s | {k['load_network_s']:.2f} s | {k['first_batch_s']:.2f} s | "
                 f"{k['kernel_us']:.2f} µs | {k['solves_mean']:.2f} | {k['cached_sets']} |")
    L += [""]
    p = data.get("polytope")
    if p:
        b = p["build"]
        L += ["## A polytope region on the 18-state column (`--state-region`)", "",
              f"The box [-1, 1]^18 cut by |xD|, |xB| <= 0.5 mol% and by |sum of the reflux (steam) moves in the "
              f"delay chains| <= 2 lb/min: {p['facets']} facets. Build: exit {b['exit']}, {b['wall_s']:.0f} s, "
              f"peak {b['peak_rss_gb']:.2f} GB" + (f", certified depth {b['depth']} (rate {b['rate']:.4f}, region "
                                                   f"bound {b['region_bound']})." if b["exit"] == 0 else
                                                   f": {b.get('error', '')}."), ""]
        if "checks" in p:
            L += ["| states | count | in the region | outside_region (evaluate) | bound below error vs DAQP | "
                  "unsound | max error | max bound |", "|---|---|---|---|---|---|---|---|"]
            for label, s in p["checks"].items():
                L.append(f"| {label} | {s['states']} | {s['in_region']} | {s['outside_region']} | "
                         f"{s['above_bound_vs_daqp']} | {s['unsound']} | {s['error_max']:.3g} | {s['bound_max']:.3g} |")
            a = p["apriori_at_vertices"]
            L += ["", f"At the polytope's vertices, the full certified depth without early exit or polish gives "
                      f"error {a['error_max']:.3g} against DAQP, within the a priori bound {a['error_bound']:.3g}. "
                      "The vertices are those found by LPs with random objectives; the inside states by hit-and-run.",
                  ""]
    return "\n".join(L)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=100_000)
    ap.add_argument("--plants", default=",".join(PLANTS))
    ap.add_argument("--no-polytope", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.time()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    log = lambda s: print(f"[{time.time() - t0:7.1f} s] {s}", flush=True)  # noqa: E731
    data = {"command": "python reports/industrial.py" + (f" --states {args.states}" if args.states != 100_000 else ""),
            "started": started, "loadavg_start": [round(v, 2) for v in os.getloadavg()], "plants": []}
    with tempfile.TemporaryDirectory(prefix="lurie-industrial-") as d:
        work = Path(d)
        for name in args.plants.split(","):
            data["plants"].append(bench_plant(name, args.states, work, log))
            log(json.dumps({k: v for k, v in data["plants"][-1].items() if k != "build"}))
        if not args.no_polytope:
            data["polytope"] = bench_polytope(work, min(args.states, 20_000), log)
    data["seconds"] = time.time() - t0
    data["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    out = Path(__file__).with_suffix("")
    out.with_suffix(".json").write_text(json.dumps(data, indent=1, default=float) + "\n")
    out.with_suffix(".md").write_text(render(data))
    log(f"wrote {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
