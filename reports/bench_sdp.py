"""Benchmark: certificates at scale -- time and peak memory of certify / synthesize vs unit count.

Problems (issue 11): random 4-state MPC problems with input bounds only
(``A`` random with spectral radius 0.8, ``B`` random, ``Q = I``, ``R = 10 I``,
DARE terminal cost, ``|u| <= 1``), ``m`` inputs over a horizon ``N`` with
``units = m N`` merged units (``m = 4``; ``m = 2`` when 4 does not divide the
units), Jacobi scaling.  The gain is ``K = K* + Delta``: the optimal gain
``K* = I - 2 (2I - D)^-1`` of :mod:`lurie_cert.spectral` plus a random
matrix of spectral norm 0.02, so it does not commute with ``D`` and no
closed form applies.

Cases, each in its own subprocess (wall time measured around it, peak
resident memory from ``os.wait4``'s rusage of that child):

* ``certify (riccati)``: ``certify_rate`` with ``solver="riccati"``, the
  KYP/Riccati path of :mod:`lurie_cert.kyp` (what ``"auto"`` uses beyond 16
  units);
* ``certify (clarabel SDP)`` and ``certify (scs SDP)``: the same system
  through the SDP in Schur form (the interior-point and the first-order
  solver), where they finish within the timeout;
* ``certify diagonal K (...)``: the same with the diagonal gain of the
  minimum-condition scaling, for which the circle rate exceeds the vertex
  bound (the multiplier search has to work);
* ``CLI certify``: ``lurie-cert certify PROBLEM --scaling jacobi --gain K.npy --json``,
  the whole command (import, network, vertex bound, certificate, simulation);
* ``CLI synthesize diagonal``: ``lurie-cert synthesize PROBLEM --structure diagonal --json``
  (default ``--scaling auto``: Jacobi and the minimum-condition scaling);
* ``CLI build``: ``lurie-cert build PROBLEM --tol 1e-6 --state-box -1:1,-1:1,-1:1,-1:1 --out NET.npz
  --json`` (the issue's build row: candidate scalings and gains, certificates, a priori depth,
  measured work and the check against the exact MPC on 2000 sampled states), from ``--build-min``
  units on.

Usage::

    python reports/bench_sdp.py [--units 50 100 200 400] [--anchor-units 12]
                                [--sdp-max 50] [--sdp-diagonal-max 50] [--build-min 100]
                                [--timeout 900]

Writes ``reports/bench_sdp.md`` and ``reports/bench_sdp.png``; raw results
go to ``reports/bench_sdp.json`` (one object per case) so that the report
can be re-rendered with ``--render``.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

PERTURBATION = 0.02
SEED = 0
BUILD_BOX = "-1:1,-1:1,-1:1,-1:1"

API_CHILD = r"""
import json, sys, time
sys.path.insert(0, {root!r})
import numpy as np
from lurie_cert.io import load_problem
from lurie_cert.network import implicit_network
from lurie_cert.lurie import LurieSystem
from lurie_cert.certify import certify_rate
net = implicit_network(load_problem({problem!r}), scaling="jacobi")
K = np.load({gain!r})
t0 = time.perf_counter()
c = certify_rate(LurieSystem.from_network_error(K, net.D), solver={solver!r})
out = dict(seconds=time.perf_counter() - t0, rate=c.rate, lower_bound=c.lower_bound, solver=c.solver,
           certified=bool(c.certified), margins=c.margins)
print("RESULT " + json.dumps(out, default=float))
"""


def plant(n_inputs, *, seed=SEED, n_states=4, radius=0.8):
    """The random plant of ``tests/_lurie_helpers.random_mpc_D`` (same seed, same draws)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n_states, n_states))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n_states, n_inputs))
    return A, B


def write_case_files(units, folder):
    """The problem file, the gain ``K* + Delta`` and the diagonal gain for ``units``; their paths
    (files already in ``folder`` are reused: they are deterministic)."""
    import numpy as np

    names = [os.path.join(folder, f) for f in (f"random{units}.toml", f"gain{units}.npy", f"diag{units}.npy")]
    if all(os.path.exists(f) for f in names):
        return tuple(names)

    from lurie_cert.io import load_problem
    from lurie_cert.network import implicit_network
    from lurie_cert.spectral import optimal_gain
    from lurie_cert.synthesize import _scaled_diagonal_gain

    m = 4 if units % 4 == 0 else 2
    A, B = plant(m)

    def mat(M):
        return "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in M) + "]"

    def vec(v):
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    path = os.path.join(folder, f"random{units}.toml")
    with open(path, "w") as fh:
        fh.write(f"# random 4-state plant, {m} inputs, N = {units // m}, input bounds only ({units} units)\n"
                 f"[system]\nA = {mat(A)}\nB = {mat(B)}\n\n[cost]\nQ = {mat(np.eye(4))}\n"
                 f"R = {mat(10.0 * np.eye(m))}\n\n[horizon]\nN = {units // m}\n\n"
                 f"[constraints]\nu_min = {vec(-np.ones(m))}\nu_max = {vec(np.ones(m))}\n")
    net = implicit_network(load_problem(path), scaling="jacobi")
    if net.n_units != units:
        raise RuntimeError(f"expected {units} units, the network has {net.n_units}")
    G = np.random.default_rng(1).normal(size=(units, units))
    K = optimal_gain(net.D)[0] + PERTURBATION * G / np.linalg.norm(G, 2)
    gain = os.path.join(folder, f"gain{units}.npy")
    np.save(gain, K)
    Kd, _ = _scaled_diagonal_gain(net.D)
    diag = os.path.join(folder, f"diag{units}.npy")
    np.save(diag, Kd)
    return path, gain, diag


def run_child(argv, timeout):
    """Run ``argv``; return ``(returncode, stdout, stderr, wall seconds, peak RSS MB, CPU seconds)``
    (returncode None on a timeout).  CPU is the child's user + system time: with one BLAS thread it
    is what the wall time would be on an idle machine, whatever the load of the shared cores."""
    t0 = time.perf_counter()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, env=env, cwd=ROOT)
        deadline = t0 + timeout
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                proc.kill()
                _, status, usage = os.wait4(proc.pid, 0)
                return (None, "", f"timeout after {timeout:.0f} s", time.perf_counter() - t0,
                        usage.ru_maxrss / 1024, usage.ru_utime + usage.ru_stime)
            time.sleep(0.05)
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return (proc.returncode, out.read(), err.read(), time.perf_counter() - t0, usage.ru_maxrss / 1024,
                usage.ru_utime + usage.ru_stime)


def run_case(units, case, files, timeout):
    problem, gain, diag = files
    row = {"units": units, "case": case}
    if case.startswith("certify"):
        solver = case.split("(")[1].split()[0].rstrip(")")
        code = API_CHILD.format(root=ROOT, problem=problem, gain=diag if "diagonal" in case else gain,
                                solver=solver)
        rc, out, err, wall, mb, cpu = run_child([sys.executable, "-c", code], timeout)
        row.update(wall=wall, peak_mb=mb, cpu=cpu)
        res = [json.loads(line[7:]) for line in out.splitlines() if line.startswith("RESULT ")]
        if not res:
            row["error"] = (err.strip().splitlines() or ["no output"])[-1][:120]
            return row
        r = res[0]
        row.update(seconds=r["seconds"], rate=r["rate"], lower_bound=r["lower_bound"],
                   solver=r["solver"]["name"], n_solves=r["solver"]["n_solves"], certified=r["certified"])
        return row
    cli = [sys.executable, "-m", "lurie_cert.cli"]
    if case == "CLI certify":
        argv = cli + ["certify", problem, "--scaling", "jacobi", "--gain", gain, "--json"]
    elif case == "CLI build":
        argv = cli + ["build", problem, "--tol", "1e-6", "--state-box", BUILD_BOX, "--json",
                      "--out", os.path.join(os.path.dirname(problem), f"net{units}.npz")]
    else:
        argv = cli + ["synthesize", problem, "--structure", "diagonal", "--json"]
    rc, out, err, wall, mb, cpu = run_child(argv, timeout)
    row.update(wall=wall, peak_mb=mb, seconds=wall, cpu=cpu)
    if rc is None:
        row["error"] = err
        return row
    try:
        data = json.loads(out)
    except ValueError:
        row["error"] = (err.strip().splitlines() or ["no output"])[-1][:120]
        return row
    cert = data.get("certificate", data)
    if case == "CLI build":
        row["depth"] = data.get("depth")
    row.update(rate=data.get("rate"), lower_bound=data.get("lower_bound"), exit=rc,
               solver=(cert.get("solver") or {}).get("name"), n_solves=(cert.get("solver") or {}).get("n_solves"),
               certified=bool(data.get("certified")))
    return row


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


#: The "Done when" table of issue 11: (case, units, limit in seconds of wall time).
TARGETS = [("CLI certify", 100, 5.0), ("CLI certify", 200, 30.0), ("CLI certify", 400, 180.0),
           ("CLI synthesize diagonal", 200, 60.0), ("CLI build", 200, 60.0), ("CLI build", 400, 300.0)]
MEMORY_LIMIT_MB = 2048.0
RATE_TOL = 1e-3


def done_when(results, sdp, family):
    """Lines of the report comparing the measured rows with the issue's targets (wall time of the
    whole command; memory and SDP agreement for certify)."""
    rows = {(r["units"], r["case"]): r for r in results}
    out = ["## Issue 11 \"Done when\", measured", "",
           "Wall time of the whole command (interpreter start and imports included), this run, and its "
           "CPU time (user + system, one BLAS thread: the wall time the command needs on an idle core). "
           "The verdict is on the wall time; where only the load made it miss, it says so.", "",
           "| command | units | target | wall | CPU | peak (MB) | verdict |", "|---|---|---|---|---|---|---|"]
    for case, units, limit in TARGETS:
        r = rows.get((units, case))
        if r is None:
            out.append(f"| {case} | {units} | <= {limit:g} s | not run | - | - | - |")
            continue
        if "error" in r:
            out.append(f"| {case} | {units} | <= {limit:g} s | {r['error']} ({r['wall']:.0f} s) | "
                       f"{_fmt(r.get('cpu'), '.0f')} | {_fmt(r.get('peak_mb'), '.0f')} | missed |")
            continue
        ok = r["wall"] <= limit and r.get("certified")
        verdict = "met" if ok else (f"missed by {r['wall'] - limit:.1f} s ({r['wall'] / limit:.2f} x)"
                                    if r["wall"] > limit else "not certified")
        if r["wall"] > limit and r.get("cpu") is not None:
            verdict += ("; CPU within the target (the load)" if r["cpu"] <= limit
                        else f"; CPU also over, by {r['cpu'] - limit:.1f} s")
        if case == "CLI certify" and r["peak_mb"] > MEMORY_LIMIT_MB:
            verdict += f"; memory over {MEMORY_LIMIT_MB:.0f} MB"
        out.append(f"| {case} | {units} | <= {limit:g} s | {r['wall']:.1f} s | {_fmt(r.get('cpu'), '.1f')} s | "
                   f"{r['peak_mb']:.0f} | {verdict} |")
    agree = []
    for r in results:
        if ("riccati" in r["case"] or r["case"] == "CLI certify") and r.get("rate") is not None:
            key = (r["units"], family(r["case"]))
            if key in sdp:
                d = r["rate"] - sdp[key][1]
                agree.append(f"{r['units']} units {r['case']}: {d:+.1e} against {sdp[key][0]} "
                             f"({'within' if abs(d) <= RATE_TOL else 'OUTSIDE'} {RATE_TOL:g})")
    if agree:
        out += ["", "Rate against the SDP where the SDP finished (riccati minus SDP; negative: the KYP "
                "path certified a faster rate, both verified in numpy): " + "; ".join(agree) + "."]
    return out + [""]


def write_report(results, meta, path_md, path_png):
    def family(case):
        return "diagonal" if "diagonal K" in case else "perturbed"

    sdp = {}
    for r in results:
        if "SDP" in r["case"] and r.get("rate") is not None:
            key = (r["units"], family(r["case"]))
            name = r["case"].split("(")[1].split()[0]
            if key not in sdp or name == "clarabel":
                sdp[key] = (name, r["rate"])
    lines = [
        "# Certificates at scale (issue 11): certify and synthesize vs units", "",
        f"Generated by `python reports/bench_sdp.py {meta['argv']}` on {meta['date']} "
        f"({meta['cores']} cores, shared; load average {meta['load']} at the start). Each case ran in its own "
        "subprocess with one BLAS thread; *wall* is the whole subprocess (interpreter start and imports "
        "included), *inside* the timed call alone (for the CLI rows the two are the same), *CPU* the "
        "child's user + system time (with one BLAS thread, what the wall time would be on an idle "
        "machine: the cores were shared, see the load), *peak* the child's maximum resident set size.", "",
        "Problems: random 4-state MPC, input bounds only, 4 inputs (2 for 50 units) over the horizon "
        "that gives the unit count, Jacobi-scaled merged units. Gain K = K* + Delta, K* = I - 2(2I - D)^-1 "
        f"and ||Delta||_2 = {PERTURBATION} (random, seed 1): it does not commute with D, so no closed "
        "form applies. The *diagonal K* rows certify the diagonal gain of the minimum-condition "
        "scaling (`synthesize._scaled_diagonal_gain`, the diagonal synthesis candidate), another gain "
        "that does not commute with D and for which the circle rate is not the vertex bound, so the "
        "multiplier search has to work.", "",
        "`riccati` is `certify_rate(solver='riccati')` (what 'auto' picks above 16 units): the KYP path of `lurie_cert.kyp` "
        "(multipliers searched in the frequency domain by a log-barrier method, P from one Riccati "
        "equation per rate by the doubling algorithm, every point re-verified by "
        "`multipliers.verify_point`). The SDP rows are the same bisection with the Schur-form LMI in "
        "CVXPY (Clarabel: interior point; SCS: first order). *vs SDP* is the riccati rate minus the "
        "SDP's rate at the same size (Clarabel where it finished, else SCS). The lower bound is the "
        "vertex bound (`vertex_lower_bound`); no certified rate can be below it.", "",
        "| units | case | solver | solves | inside (s) | wall (s) | CPU (s) | peak (MB) | rate | lower bound | vs SDP |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['units']} | {r['case']} | - | - | - | {_fmt(r.get('wall'), '.1f')} | "
                         f"{_fmt(r.get('cpu'), '.1f')} | {_fmt(r.get('peak_mb'), '.0f')} | {r['error']} | - | - |")
            continue
        rate = "not certified" if r.get("rate") is None else f"{r['rate']:.5f}"
        vs = "-"
        key = (r["units"], family(r["case"]))
        if ("riccati" in r["case"] or r["case"] == "CLI certify") and r.get("rate") is not None and key in sdp:
            vs = f"{r['rate'] - sdp[key][1]:+.1e} ({sdp[key][0]})"
        label = r["case"] + (f" (depth {r['depth']})" if r.get("depth") is not None else "")
        lines.append(f"| {r['units']} | {label} | {r.get('solver') or '-'} | {_fmt(r.get('n_solves'), 'd')} | "
                     f"{_fmt(r.get('seconds'), '.1f')} | {_fmt(r.get('wall'), '.1f')} | {_fmt(r.get('cpu'), '.1f')} | "
                     f"{_fmt(r.get('peak_mb'), '.0f')} | "
                     f"{rate} | {_fmt(r.get('lower_bound'), '.5f')} | {vs} |")
    lines += ["", "Targets (issue 11, benchmarks): certify with a non-commuting gain at most 5 s at 100 units, "
              "30 s at 200, 180 s at 400, each under 2 GB, the rate within 1e-3 of the SDP's where that "
              "finishes; synthesize --structure diagonal at most 60 s at 200 units; build at most 60 s at "
              "200 units and 300 s at 400.", ""]
    lines += done_when(results, sdp, family)
    if meta.get("load_end"):
        lines += [f"Load average at the end: {meta['load_end']} (2 cores shared with other engineers' jobs: "
                  "wall times above 2 x the load-free figure are possible when the load exceeds 2).", ""]
    if meta.get("note"):
        lines += [meta["note"], ""]
    with open(path_md, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    if path_png is None:
        return
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    cases = []
    for r in results:
        if r["case"] not in cases:
            cases.append(r["case"])
    for case in cases:
        rs = sorted((r for r in results if r["case"] == case and "error" not in r), key=lambda r: r["units"])
        if rs:
            ax1.plot([r["units"] for r in rs], [r["wall"] for r in rs], "o-", label=case)
            ax2.plot([r["units"] for r in rs], [r["peak_mb"] for r in rs], "o-", label=case)
    ax1.plot([100, 200, 400], [5, 30, 180], "k_", markersize=16, markeredgewidth=2,
             label="certify targets (issue 11)")
    ax1.plot([200], [60], "kx", markersize=8, label="synthesize target")
    ax1.plot([200, 400], [60, 300], "k+", markersize=10, markeredgewidth=1.5, label="build targets")
    units = sorted({r["units"] for r in results})
    ax1.set(xlabel="units", ylabel="wall time (s)", xscale="log", yscale="log",
            title=f"wall time (2 shared cores, load {meta['load'].split()[0]} at the start)")
    ax2.set(xlabel="units", ylabel="peak RSS (MB)", xscale="log", yscale="log", title="peak memory")
    for ax in (ax1, ax2):
        ax.set_xticks(units)
        ax.set_xticklabels([str(u) for u in units])
        ax.minorticks_off()
        ax.grid(True, alpha=0.3)
    ax1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path_png, dpi=100)


PREPARE_CHILD = r"""
import json, sys
sys.path.insert(0, {root!r}); sys.path.insert(0, {here!r})
from bench_sdp import write_case_files
print(json.dumps({{u: write_case_files(u, {folder!r}) for u in {units!r}}}))
"""


def prepare(units, folder):
    """Write the case files in a subprocess: the parent stays small, and so does the floor of the
    children's peak memory (Linux counts a child's resident set before ``exec`` in its maximum)."""
    code = PREPARE_CHILD.format(root=ROOT, here=HERE, folder=folder, units=sorted(units))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    return {int(k): tuple(v) for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--anchor-units", type=int, nargs="*", default=[12],
                    help="sizes at which the interior-point SDP (Clarabel) is run as the reference")
    ap.add_argument("--sdp-max", type=int, default=50, help="largest size at which SCS is tried")
    ap.add_argument("--sdp-diagonal-max", type=int, default=50,
                    help="largest size at which SCS is tried on the diagonal gain")
    ap.add_argument("--build-min", type=int, default=100, help="smallest size at which build is run")
    ap.add_argument("--quick", action="store_true",
                    help="beyond --sdp-max units only the commands of the issue's targets (CLI certify, "
                         "synthesize diagonal, build), not the library-call rows")
    ap.add_argument("--case-dir", help="keep the problem and gain files here and reuse them (default: a "
                                       "temporary folder)")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--out", default=os.path.join(HERE, "bench_sdp"))
    ap.add_argument("--render", action="store_true", help="re-render the report from the .json file")
    ap.add_argument("--note", default="")
    args = ap.parse_args(argv)
    if args.render:
        with open(args.out + ".json") as fh:
            saved = json.load(fh)
        write_report(saved["results"], saved["meta"], args.out + ".md", args.out + ".png")
        return 0
    meta = {"argv": " ".join(argv if argv is not None else sys.argv[1:]),
            "date": time.strftime("%Y-%m-%d"), "cores": os.cpu_count(),
            "load": " ".join(f"{x:.1f}" for x in os.getloadavg()), "note": args.note}
    plan = [(u, c) for u in args.anchor_units for c in ("certify (riccati)", "certify (clarabel SDP)",
                                                         "certify diagonal K (riccati)",
                                                         "certify diagonal K (clarabel SDP)")]
    for u in args.units:
        api = not args.quick or u <= max(args.sdp_max, args.sdp_diagonal_max)
        if api:
            plan.append((u, "certify (riccati)"))
        if u <= args.sdp_max:
            plan.append((u, "certify (scs SDP)"))
        if api:
            plan.append((u, "certify diagonal K (riccati)"))
        if u <= args.sdp_diagonal_max:
            plan.append((u, "certify diagonal K (scs SDP)"))
        plan += [(u, "CLI certify"), (u, "CLI synthesize diagonal")]
        if u >= args.build_min:
            plan.append((u, "CLI build"))
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.case_dir or tmp
        os.makedirs(folder, exist_ok=True)
        files = prepare({u for u, _ in plan}, folder)
        for units, case in plan:
            r = run_case(units, case, files[units], args.timeout)
            results.append(r)
            print(json.dumps(r), file=sys.stderr, flush=True)
            with open(args.out + ".json", "w") as fh:
                json.dump({"meta": meta, "results": results}, fh, indent=1)
            write_report(results, meta, args.out + ".md", None)
    meta["load_end"] = " ".join(f"{x:.1f}" for x in os.getloadavg())
    with open(args.out + ".json", "w") as fh:
        json.dump({"meta": meta, "results": results}, fh, indent=1)
    write_report(results, meta, args.out + ".md", args.out + ".png")  # matplotlib only after the runs
    return 0


if __name__ == "__main__":
    sys.exit(main())
