"""Soundness at the feasibility boundary: the adversarial search, larger than the tests run it.

    python reports/feasibility_boundary.py [--problems 60] [--out reports]

Two parts, written to ``feasibility_boundary.md`` and ``.json``:

1. The adversarial search of ``tests/test_adversarial.py`` (its problem
   generator, state chooser and independent reference: DAQP refined on its
   active set, HiGHS for feasibility) over many more random problems:
   input-bounded, state-constrained, single-input parallel rows and raw QPs
   with duplicate and nearly parallel rows; float64 and float32; the C
   kernel and numpy.  It counts infeasible states given a finite bound and
   feasible states whose bound is below their error.
2. AFTI-16 with its pitch bound, built with ``--feasible-part`` over three
   times the suite's box (at twice the suite's box every state is feasible:
   the largest feasible box of that shape around 0 is 2.16 times it, by
   ``lurie-cert feasible-set``'s LP), then evaluated at random states of the
   box with ``--fallback exact``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import numpy as np

from lurie_cert.build import build_network
from lurie_cert.errors import LurieCertError
from lurie_cert.exact import feasible_states, solve_exact
from lurie_cert.fasteval import evaluate_batch
from lurie_cert.feasible import largest_box
from lurie_cert.mpc import as_qp
from lurie_cert.suite import load_suite_problem

ROOT = Path(__file__).resolve().parent.parent


def _search_module():
    spec = importlib.util.spec_from_file_location("adversarial", ROOT / "tests" / "test_adversarial.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def search(problems, seed0=5000):
    adv = _search_module()
    rows, totals = [], {"problems": 0, "refused": 0, "states": 0, "infeasible_states": 0,
                        "false_feasible": 0, "unsound": 0, "checked": 0}
    for s in range(problems):
        rng = np.random.default_rng(seed0 + s)
        kind = adv.KINDS[s % len(adv.KINDS)]
        problem = adv.random_problem(rng, kind)
        qp = as_qp(problem)
        box = 0.2
        try:
            built = build_network(problem, tol=adv.TOL, box_lo=np.full(qp.n, -box), box_hi=np.full(qp.n, box),
                                  check_samples=150, cache_samples=300, seed=s, feasible_part=True).built
        except LurieCertError as exc:
            totals["refused"] += 1
            rows.append({"seed": seed0 + s, "kind": kind, "refused": str(exc)[:160]})
            continue
        X = adv.adversarial_states(qp, rng, box, k=80)
        infeas = int(sum(adv.lp_violation(qp, x) > 1e-9 for x in X))
        for dtype in (np.float64, np.float32):
            for backend in ("c", "numpy"):
                res = evaluate_batch(built, X, dtype=dtype, backend=backend)
                ff, un, checked = adv.check(qp, res, X)
                totals["false_feasible"] += len(ff)
                totals["unsound"] += len(un)
                totals["checked"] += checked
                totals["states"] += X.shape[0]
                totals["infeasible_states"] += infeas
                if ff or un:
                    rows.append({"seed": seed0 + s, "kind": kind, "dtype": dtype.__name__, "backend": backend,
                                 "false_feasible": ff[:3], "unsound": un[:3]})
        totals["problems"] += 1
    return totals, rows


def afti_feasible_part(samples=10000):
    problem, meta = load_suite_problem(ROOT / "examples" / "suite" / "afti16_pitch.toml")
    lo, hi = 3 * meta["state_box_lo"], 3 * meta["state_box_hi"]
    half = (meta["state_box_hi"] - meta["state_box_lo"]) / 2
    t_box = largest_box(problem, np.zeros(problem.n), half)[2]
    t0 = time.process_time()
    res = build_network(problem, tol=1e-6, box_lo=lo, box_hi=hi, check_samples=1000, feasible_part=True)
    build_cpu = time.process_time() - t0
    X = np.random.default_rng(1).uniform(lo, hi, (samples, problem.n))
    feas = feasible_states(problem, X)
    out = evaluate_batch(res.built, X)
    false_bound = int(np.count_nonzero(np.isfinite(out.bound) & ~feas))
    sol = solve_exact(problem, X[feas])
    ok = np.asarray(sol.feasible)
    err = np.abs(out.U[feas][ok] - np.asarray(sol.u)[ok, : problem.m]).max(axis=1)
    below = int(np.count_nonzero(err > out.bound[feas][ok] + 1e-12))
    return {"box_factor": 3, "largest_feasible_box_factor": float(t_box),
            "feasible_fraction_build": res.extra["feasible_fraction"],
            "feasible_fraction_samples": float(feas.mean()), "states": samples,
            "infeasible_with_finite_bound": false_bound, "bound_below_error": below,
            "certified_within_tol": float(np.mean(out.bound[feas] <= 1e-6)),
            "build_cpu_s": build_cpu}


def render(totals, rows, afti, problems):
    lines = ["# Soundness at the feasibility boundary", "",
             "Generated by `python reports/feasibility_boundary.py "
             f"--problems {problems}`. Reference: DAQP refined on its active set (extended-precision "
             "residuals), feasibility by HiGHS; neither is the toolbox's own exact path.", "",
             "## Adversarial search", "",
             "Random problems (input-bounded, state-constrained, single-input parallel rows, raw QPs with "
             "duplicate and nearly parallel rows, general random QPs), states at the feasibility boundary (bisection), near "
             "active-set changes, random and far outside the build box (x10, x1000); each state in float64 "
             "and float32, C kernel and numpy.", "",
             "| problems built | refused | evaluations | of infeasible states | states checked against DAQP "
             "| infeasible with a finite bound | bound below the error |",
             "|---|---|---|---|---|---|---|",
             f"| {totals['problems']} | {totals['refused']} | {totals['states']} | {totals['infeasible_states']} | "
             f"{totals['checked']} | {totals['false_feasible']} | {totals['unsound']} |", ""]
    if rows:
        lines += ["Problems refused or failing:", ""] + [f"- `{json.dumps(r)}`" for r in rows[:20]] + [""]
    lines += ["## AFTI-16 with its pitch bound, `build --feasible-part`", "",
              f"Box: {afti['box_factor']} times the suite's (at twice the suite's box every state is feasible: "
              f"the largest feasible box of that shape around 0 is {afti['largest_feasible_box_factor']:.3g} "
              f"times it). Build: {afti['build_cpu_s']:.0f} s CPU.", "",
              "| feasible fraction (build's samples) | feasible fraction (evaluation states) | states | "
              "infeasible with a finite bound | bound below the error | feasible states certified at 1e-6 |",
              "|---|---|---|---|---|---|",
              f"| {afti['feasible_fraction_build']:.3f} | {afti['feasible_fraction_samples']:.3f} | "
              f"{afti['states']} | {afti['infeasible_with_finite_bound']} | {afti['bound_below_error']} | "
              f"{100 * afti['certified_within_tol']:.2f}% |", ""]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=60)
    ap.add_argument("--states", type=int, default=10000)
    ap.add_argument("--out", default=str(ROOT / "reports"))
    args = ap.parse_args(argv)
    totals, rows = search(args.problems)
    afti = afti_feasible_part(args.states)
    out = Path(args.out)
    (out / "feasibility_boundary.json").write_text(json.dumps({"search": totals, "rows": rows, "afti": afti},
                                                              indent=1, default=str))
    (out / "feasibility_boundary.md").write_text(render(totals, rows, afti, args.problems) + "\n")
    print(render(totals, rows, afti, args.problems))


if __name__ == "__main__":
    main()
