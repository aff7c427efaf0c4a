"""Embedded C export: footprint, certified worst case and measured cycles, for the suite.

For every ``kind = "input-bounded"`` problem of ``examples/suite/`` this
script, over the suite's ``[meta]`` state box:

1. builds the network (or reuses ``--nets DIR/NAME_TOL.npz``)::

       lurie-cert build PROBLEM --tol 1e-6 --state-box BOX --out NET.npz            (float64 export)
       lurie-cert build PROBLEM --tol 1e-4 --state-box BOX --out NET32.npz          (float32 export)
       lurie-cert build PROBLEM --tol 1e-6 --objective worst-case ...               (worst-case build)

2. exports it with ``lurie_cert.export.c_export`` under the default budget
   (``--max-bytes 262144``); a network that does not fit is reported with the
   bytes its smallest form needs, then exported without a budget;
3. compiles it with ``gcc -Os -std=c99 -Wall -Wextra -pedantic -Werror -Wvla``
   (float32: also ``-Wdouble-promotion -fsingle-precision-constant``) and reads
   ``size`` (code + constant data) and ``-fstack-usage`` (the sum of every
   function's frame, at least any call chain);
4. runs it on ``--states`` states: box vertices (all, or a random subset when
   there are more than half of them) and random states of the box, and checks
   every answer against an independent exact QP solver (DAQP; the QP
   ``min u'Hu + 2(Fx)'u s.t. G u <= S_u x + w``): certified answers within
   their bound (+1e-12 for the solvers' own rounding) and within the
   tolerance (an uncertified answer is the caller's to solve exactly: its
   error is reported, not checked);
5. times each call with the time-stamp counter (``__rdtsc``: reference
   cycles of this machine's TSC, not core cycles; the median of 5 calls per
   state), at the vertices and at the random states, beside the certified
   worst case (layers, solves, flops).

Timings are from a shared, loaded machine (2 cores, several jobs): read the
ratios, not the absolute numbers.  The script exits 1 if any check fails,
after writing the report.

Usage::

    python reports/embedded.py --nets /tmp/nets           # all input-bounded problems (tens of minutes)
    python reports/embedded.py --only seed --nets /tmp/nets --update   # rerun one problem's rows

Writes ``OUT/embedded.md`` and ``OUT/embedded.json`` (default OUT: ``reports/``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

STRICT = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-Wvla"]
FLOAT = ["-Wdouble-promotion", "-fsingle-precision-constant"]

TIMER = r"""
#include <stdio.h>
#include <stdint.h>
#include <x86intrin.h>
#include "lurie_net.h"
int main(void) {
    double xd[LURIE_NET_N];
    LURIE_NET_REAL x[LURIE_NET_N], u[LURIE_NET_M], b = 0;
    for (;;) {
        int i, r, status = 0;
        uint64_t best[5];
        for (i = 0; i < LURIE_NET_N; i++) {
            if (scanf("%lf", &xd[i]) != 1) return 0;
            x[i] = (LURIE_NET_REAL)xd[i];
        }
        for (r = 0; r < 5; r++) {
            uint64_t t0 = __rdtsc();
            status = lurie_net_evaluate(x, u, &b);
            best[r] = __rdtsc() - t0;
        }
        for (r = 1; r < 5; r++) {  /* sort the five, keep the median */
            uint64_t t = best[r];
            int q = r;
            while (q > 0 && best[q - 1] > t) { best[q] = best[q - 1]; q--; }
            best[q] = t;
        }
        printf("%d %d %d %llu %.17g", lurie_net_layers(), lurie_net_solves(), status,
               (unsigned long long)best[2], (double)b);
        for (i = 0; i < LURIE_NET_M; i++) printf(" %.17g", (double)u[i]);
        printf("\n");
    }
}
"""


def daqp_first_moves(qp, X):
    """The first move of the exact QP at each state, by DAQP (independent of lurie-cert's solvers)."""
    import daqp
    from ctypes import c_int

    H2 = np.array(2 * np.asarray(qp.H), order="C")
    A = np.array(qp.G, dtype=float, order="C")  # a writable copy (DAQP takes a buffer)
    sense = np.zeros(A.shape[0], dtype=c_int)
    out = np.empty((X.shape[0], qp.m))
    for i, x in enumerate(X):
        f = np.ascontiguousarray(2 * np.asarray(qp.F) @ x)
        bu = np.ascontiguousarray(np.asarray(qp.S_u) @ x + np.asarray(qp.w))
        bl = np.full(A.shape[0], -1e30)
        xs, _, flag, _ = daqp.solve(H2, f, A, bu, bl, sense)
        if flag != 1:
            raise RuntimeError(f"DAQP failed at state {i} (flag {flag})")
        out[i] = np.asarray(xs)[: qp.m]
    return out


def build(path, meta, tol, nets, objective="mean"):
    from lurie_cert.build import build_network
    from lurie_cert.io import load_problem
    from lurie_cert.netfile import load_network, save_network

    tag = f"{meta['name']}_{tol:g}" + ("_wc" if objective == "worst-case" else "")
    target = Path(nets) / f"{tag}.npz"
    if not target.exists():
        print(f"  building {tag}", flush=True)
        res = build_network(load_problem(path), tol=tol, box_lo=meta["state_box_lo"], box_hi=meta["state_box_hi"],
                            objective=objective)
        save_network(target, res.built)
    return load_network(target)


def states(meta, count, rng):
    from lurie_cert.bounds import box_vertices

    lo, hi = np.asarray(meta["state_box_lo"]), np.asarray(meta["state_box_hi"])
    n = lo.size
    if 2 ** n <= count // 2:
        V = box_vertices(lo, hi)
    else:
        V = np.where(rng.integers(0, 2, (count // 2, n)) > 0, hi, lo)
    R = rng.uniform(lo, hi, (count - V.shape[0], n))
    return V, R


def run_export(built, problem, V, R, dtype, work, budget):
    from lurie_cert.errors import NotCertifiable
    from lurie_cert.export import c_export, write_c

    row = {"dtype": dtype, "budget": budget}
    while True:  # the default budget, then doubled until the export fits (the refusal is reported)
        try:
            ex = c_export(built, max_bytes=budget, dtype=dtype)
            break
        except NotCertifiable as exc:
            row.setdefault("refused", str(exc))
            budget *= 2
    row["budget"] = budget
    out = Path(work) / dtype
    if out.exists():
        shutil.rmtree(out)
    write_c(ex, out)
    row.update(ex.to_json())
    flags = STRICT + (FLOAT if dtype == "float32" else [])
    cc = shutil.which("gcc") or shutil.which("cc")
    obj = out / "lurie_net.o"
    subprocess.run([cc, *flags, "-Os", "-fstack-usage", "-c", str(out / "lurie_net.c"), "-o", str(obj)],
                   check=True, capture_output=True, text=True)
    f = subprocess.run(["size", str(obj)], capture_output=True, text=True, check=True).stdout.splitlines()[1].split()
    su = obj.with_suffix(".su").read_text().splitlines()
    row["measured"] = {"size_text_plus_data": int(f[0]) + int(f[1]), "size_bss": int(f[2]),
                       "stack_usage_sum": sum(int(s.split("\t")[1]) for s in su),
                       "stack_usage_kinds": sorted({s.split("\t")[2] for s in su})}
    (out / "timer.c").write_text(TIMER)
    exe = out / "timer"
    subprocess.run([cc, *flags, "-O2", "-I", str(out), str(out / "lurie_net.c"), str(out / "timer.c"), "-o", str(exe),
                    "-lm"], check=True, capture_output=True, text=True)
    for label, X in (("vertices", V), ("random", R)):
        Xc = X.astype(np.float32).astype(np.float64) if dtype == "float32" else X
        stdin = "\n".join(" ".join("%.17g" % v for v in x) for x in Xc) + "\n"
        res = subprocess.run([str(exe)], input=stdin, capture_output=True, text=True, check=True, timeout=3600)
        D = np.array([[float(t) for t in line.split()] for line in res.stdout.splitlines()])
        layers, solves, status, cyc, bound, U = D[:, 0], D[:, 1], D[:, 2], D[:, 3], D[:, 4], D[:, 5:]
        exact = daqp_first_moves(problem, Xc)
        err = np.abs(U - exact).max(axis=1)
        cert = status <= 1
        lim = built.tol if dtype == "float64" else 1e-4
        row[label] = {"states": int(X.shape[0]), "certified": float(cert.mean()),
                      "unsound": int(np.count_nonzero(err[cert] > bound[cert] + 1e-12)),
                      "error_max": float(err.max()),
                      "error_max_certified": float(err[cert].max()) if cert.any() else None,
                      # certified answers within the tolerance; an uncertified one is the caller's to solve
                      "within_tolerance": bool(np.all(err[cert] <= lim)),
                      "layers_mean": float(layers.mean()), "layers_max": int(layers.max()),
                      "solves_mean": float(solves.mean()), "solves_max": int(solves.max()),
                      "cycles_median": float(np.median(cyc)), "cycles_max": float(cyc.max()),
                      "cycles_mean": float(cyc.mean())}
    return row


def ok(row):
    m = row["measured"]
    fine = (m["size_text_plus_data"] <= row["footprint_bytes"] and m["stack_usage_sum"] <= row["stack_bytes"]
            and m["size_bss"] <= row["workspace_bytes"] and "dynamic" not in " ".join(m["stack_usage_kinds"]))
    for label in ("vertices", "random"):
        r = row[label]
        fine &= r["unsound"] == 0 and r["within_tolerance"] and r["layers_max"] <= row["wcet"]["layers"] \
            and r["solves_max"] <= row["wcet"]["solves"]
    return bool(fine)


def max_c(*parts):
    vals = [p["error_max_certified"] for p in parts if p["error_max_certified"] is not None]
    return max(vals) if vals else None


def _certified_share(*parts):
    return sum(p["certified"] * p["states"] for p in parts) / sum(p["states"] for p in parts)


def _fmt(v):
    return "-" if v is None else f"{v:.2g}"


def markdown(rows):
    L = ["# Embedded C export: footprint, certified worst case, cycles", "",
         "Written by `python reports/embedded.py` (every number in `embedded.json`). For every input-bounded",
         "problem of `examples/suite/`, over its state box: the network built at the tolerance shown",
         "(`lurie-cert build`, default objective unless *worst-case*), exported with `lurie-cert export --format c`",
         "under the default budget of 262144 bytes (or, where it does not fit, under the budget doubled until",
         "it fits: the row says so), compiled with `gcc -Os -std=c99 -Wall -Wextra -pedantic -Werror",
         "-Wvla` (float32: also `-Wdouble-promotion -fsingle-precision-constant`).", "",
         "*code+data*: `size` of the object (text + data); *est.*: the export's own figure (code an upper",
         "estimate, data exact); *stack*: the sum of every frame `gcc -fstack-usage` reports (all `static`),",
         "beside the export's `stack_bytes`; *RAM*: the static work arrays (`size` bss). *Worst case*: the",
         "export's certified maximum per call (layers, active-set solves, flops), counted from its loops.",
         "*cycles*: time-stamp-counter ticks per call (median of 5 calls per state; reference cycles of this",
         "x86-64 machine, shared with other jobs: measured, not a bound), median / max over the box's vertices",
         "and over random states. *certified*: share of states whose answer carries a bound within the",
         "tolerance; *unsound*: certified answers farther from DAQP's exact first move than their bound",
         "(must be 0); *err max*: the largest difference from DAQP, over the certified states / over all states",
         "(an uncertified answer, status UNCERTIFIED, is the caller's to solve exactly).", "",
         "| problem | units | states | tol | dtype | form | cached sets | code+data (est.) | stack (est.) | RAM | "
         "worst case: layers / solves / Mflop | vertices: cycles med / max, layers mean | random: cycles med / max, "
         "layers mean | certified | unsound | err max |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v, x = r["vertices"], r["random"]
        form = r["form"] + (" (worst-case build)" if r.get("objective") == "worst-case" else "")
        refused = f" (refused at 262144; budget {r['budget']})" if "refused" in r else ""
        L.append(
            f"| {r['problem']} | {r['units']} | {v['states'] + x['states']} | {r['tol']:g} | {r['dtype']} | {form} | "
            f"{r['cached_sets']} of {r['cache_sets_available']} | {r['measured']['size_text_plus_data']} "
            f"({r['footprint_bytes']}){refused} | {r['measured']['stack_usage_sum']} ({r['stack_bytes']}) | "
            f"{r['measured']['size_bss']} | {r['wcet']['layers']} / {r['wcet']['solves']} / "
            f"{r['wcet']['flops'] / 1e6:.3g} | {v['cycles_median']:.0f} / {v['cycles_max']:.0f}, "
            f"{v['layers_mean']:.1f} | {x['cycles_median']:.0f} / {x['cycles_max']:.0f}, {x['layers_mean']:.1f} | "
            f"{100 * _certified_share(v, x):.1f}% | "
            f"{v['unsound'] + x['unsound']} | {_fmt(max_c(v, x))} / {max(v['error_max'], x['error_max']):.2g} |")
    L += ["", "A refused export (the default budget cannot hold even its smallest form) is exported again with",
          "the budget doubled until it fits; the row says which budget. The float32 form carries no polish",
          "(its certificates are derived for double rounding): its bound is the compensated a posteriori bound of",
          "docs/design-notes.md, 'The float32 export'; states it cannot certify return UNCERTIFIED.", ""]
    return "\n".join(L)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nets", default=None, help="directory of network files to reuse / write (default: temporary)")
    ap.add_argument("--only", nargs="*", default=None, help="problem names (default: every input-bounded one)")
    ap.add_argument("--states", type=int, default=2000, help="states per problem: vertices + random (default 2000)")
    ap.add_argument("--out", default=str(HERE), help="output directory (default: reports/)")
    ap.add_argument("--no-build", action="store_true",
                    help="only the networks already in --nets (the others are left out and listed)")
    ap.add_argument("--update", action="store_true",
                    help="keep the rows of OUT/embedded.json for the problems not run now (default: replace)")
    args = ap.parse_args(argv)
    from lurie_cert.io import load_problem
    from lurie_cert.mpc import as_qp
    from lurie_cert.suite import load_suite_problem, suite_paths

    nets = args.nets or tempfile.mkdtemp(prefix="lurie-nets-")
    Path(nets).mkdir(parents=True, exist_ok=True)
    rows, failed = [], []
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as work:
        for path in suite_paths():
            problem, meta = load_suite_problem(path)
            if meta["kind"] != "input-bounded" or (args.only and meta["name"] not in args.only):
                continue
            qp = as_qp(load_problem(path))
            V, R = states(meta, args.states, rng)
            for tol, dtype, objective in ((1e-6, "float64", "mean"), (1e-6, "float64", "worst-case"),
                                          (1e-4, "float32", "mean")):
                print(f"{meta['name']}: tol {tol:g}, {dtype}, {objective}", flush=True)
                tag = f"{meta['name']}_{tol:g}" + ("_wc" if objective == "worst-case" else "")
                if args.no_build and not (Path(nets) / f"{tag}.npz").exists():
                    print(f"  left out: {tag} not built", flush=True)
                    continue
                built = build(path, meta, tol, nets, objective)
                row = {"problem": meta["name"], "units": int(built.net.n_units), "tol": tol, "objective": objective,
                       **run_export(built, qp, V, R, dtype, work, 262_144)}
                row["ok"] = ok(row)
                if not row["ok"]:
                    failed.append(f"{meta['name']} {dtype} {objective}")
                rows.append(row)
    out = Path(args.out)
    if args.update and (out / "embedded.json").exists():
        ran = {r["problem"] for r in rows}
        old = [r for r in json.loads((out / "embedded.json").read_text()) if r["problem"] not in ran]
        rows = sorted(old + rows, key=lambda r: r["problem"])
        failed += [f"{r['problem']} {r['dtype']} {r['objective']}" for r in old if not r["ok"]]
    (out / "embedded.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "embedded.md").write_text(markdown(rows))
    print(markdown(rows))
    if failed:
        print("CHECK FAILED: " + ", ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
