"""State-constrained MPC: the two routes of the toolbox, compared on the suite (issue 8).

For every ``kind = "state-constrained"`` problem of ``examples/suite/`` this
script runs, through the command line in this process, over the suite's
``[meta]`` state box:

Route 1, hard constraints, a network with run-time certificates::

    lurie-cert build PROBLEM --tol 1e-6 --state-box BOX --samples S --out NET.npz --json
    lurie-cert evaluate NET.npz --states X.npy --output U.npy --report R.csv --json
    lurie-cert evaluate NET.npz --states X.npy --output U.npy --report R.csv --fallback exact --json

No slope-class certificate can exist (more units than variables), so the
depth is a cap measured on the build's samples, and every evaluation is
certified at run time (verified polish, duality gap) or counted.

Route 2, soft constraints, for each weight W::

    lurie-cert build PROBLEM --soft W --tol 1e-6 --state-box BOX --samples S --out SOFT.npz --json
    lurie-cert evaluate SOFT.npz --states X.npy --output U.npy --report R.csv --json

a certified network of another problem (the soft MPC), with an a priori
certified depth and a certified bound on the violation of the state bounds.

Both are measured on the same ``--states`` random states of the box (the
ones where the hard MPC is feasible; the count of the others is reported),
against exact solutions (:func:`lurie_cert.exact.solve_exact`, KKT
verified): the hard MPC for route 1 and for the soft-vs-hard difference,
the network's own soft QP for route 2.  Soundness checks (the script exits 1
if one fails, after writing the report): no state's reported bound is below
its actual error, in either route; with ``--fallback exact`` every state
is within its tolerance; no measured violation exceeds its certified bound.

Usage::

    python reports/state_constraints.py                 # the full report (minutes to hours)
    python reports/state_constraints.py --quick --out DIR   # double_integrator_velocity, small

Writes ``OUT/state_constraints.md``, ``OUT/state_constraints.json`` (every
number) and ``OUT/figures/state_constraints_*.png`` (default OUT: ``reports/``).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from lurie_cert.bounds import box_vertices  # noqa: E402
from lurie_cert.cli import main as cli_main  # noqa: E402
from lurie_cert.exact import solve_exact  # noqa: E402
from lurie_cert.mpc import as_qp  # noqa: E402
from lurie_cert.netfile import load_network  # noqa: E402
from lurie_cert.suite import SUITE_DIR, load_suite_problem  # noqa: E402

#: smallest first: the report is written after each problem, so a long run still leaves a report
PROBLEMS = ("double_integrator_velocity", "double_integrator_state", "afti16_pitch", "quadcopter",
            "masses_position", "masses_state")
WEIGHTS = (10.0, 1e3, 1e5)
TOL = 1e-6
FALLBACK_TOL = 1e-9  # issue 8: with --fallback exact every state correct to 1e-9, relative to max(1, |u|)


# ---------------------------------------------------------------------------------------------
# running the command line


#: CPU seconds of the last :func:`cli` call (this process; the C backend runs in it, one thread)
LAST_CPU = [0.0]


def cli(argv):
    """Run ``lurie-cert ARGV --json`` in this process: ``(exit code, JSON object, seconds)``.

    The wall-clock seconds are returned; the process's CPU seconds of the
    same call are left in ``LAST_CPU[0]`` (on shared cores the wall clock
    counts the time other jobs ran, the CPU time does not).
    """
    out, err = io.StringIO(), io.StringIO()
    t0, c0 = time.perf_counter(), time.process_time()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli_main([str(a) for a in argv] + ["--json"])
    seconds = time.perf_counter() - t0
    LAST_CPU[0] = time.process_time() - c0
    try:
        data = json.loads(out.getvalue())
    except json.JSONDecodeError:
        raise RuntimeError(f"lurie-cert {' '.join(map(str, argv))}: no JSON (exit {code}); stderr:\n"
                           f"{err.getvalue()[-2000:]}") from None
    return code, data, seconds


def box_arg(lo, hi):
    """``--state-box=lo:hi,...`` (one argument, so that a leading minus is not read as an option)."""
    return "--state-box=" + ",".join(f"{a:.17g}:{b:.17g}" for a, b in zip(lo, hi))


def read_report(path):
    """Per-state ``(layers, bound, method)`` from ``evaluate --report R.csv``."""
    layers, bound, method = [], [], []
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            layers.append(int(row["layers"]))
            bound.append(float(row["bound"]))
            method.append(row["method"])
    return np.array(layers), np.array(bound), np.array(method)


def evaluate(net, X_path, tmp, tag, *, fallback=False):
    U_path, R_path = Path(tmp) / f"U_{tag}.npy", Path(tmp) / f"R_{tag}.csv"
    argv = ["evaluate", net, "--states", X_path, "--output", U_path, "--report", R_path]
    if fallback:
        argv += ["--fallback", "exact"]
    code, data, seconds = cli(argv)
    data["cpu_seconds"] = LAST_CPU[0]
    layers, bound, method = read_report(R_path)
    return code, data, seconds, np.load(U_path), layers, bound, method


# ---------------------------------------------------------------------------------------------
# the states and the exact MPC


def feasible_states(problem, lo, hi, k, seed):
    """``k`` random feasible states of the box (uniform, the infeasible ones redrawn).

    Returns the states, the hard MPC's exact solution there, the count of
    drawn states where the hard MPC was infeasible, and the largest KKT residual.
    """
    rng = np.random.default_rng(seed)
    qp = as_qp(problem)
    Xs, Us, kkt, infeasible = [], [], 0.0, 0
    while sum(x.shape[0] for x in Xs) < k:
        X = rng.uniform(lo, hi, size=(k, lo.size))
        sol = solve_exact(qp, X, raise_infeasible=False)
        ok = np.asarray(sol.feasible, bool)
        infeasible += int(np.count_nonzero(~ok))
        if not ok.any() and infeasible > 100 * k:
            raise RuntimeError(f"{k} feasible states: the hard MPC is infeasible almost everywhere in the box")
        Xs.append(X[ok])
        Us.append(np.asarray(sol.u)[ok])
        kkt = max(kkt, float(np.max(sol.kkt_residual[ok], initial=0.0)))
    return np.vstack(Xs)[:k], np.vstack(Us)[:k], infeasible, kkt


def predicted_violation(problem, X, U):
    """Largest violation of the state bounds by the plans ``U`` (predicted x_1..x_N), per state (>= 0)."""
    Phi, Gam = problem.prediction_matrices()
    Xp = X @ Phi.T + U @ Gam.T
    hi, lo = np.tile(problem.x_max, problem.N), np.tile(problem.x_min, problem.N)
    with np.errstate(invalid="ignore"):
        over = np.where(np.isfinite(hi), Xp - hi, -np.inf)
        under = np.where(np.isfinite(lo), lo - Xp, -np.inf)
    return np.maximum(0.0, np.maximum(over, under).max(axis=1))


def vertexwise_violation_gap(problem, lo, hi):
    """``max over the box's vertices of f_hard*(x) - f_unc*(x)`` (QP costs ``u'Hu + 2(Fx)'u``).

    ``f_hard*(x) - f_unc*(x) = min over the hard-feasible u of ||u - u_unc(x)||_H²``
    (complete the square, ``u_unc = -H^-1 F x``): a partial minimisation of a
    jointly convex function over the convex set ``{(u, x): G u <= S x + w}``,
    hence convex in x, and its maximum over the box sits at a vertex.  The
    soft optimum costs at most the hard one and at least ``f_unc*``, so
    ``weight ||s*||² <= max over the vertices`` (the argument of
    :func:`lurie_cert.build.soft_violation_bound`, which bounds the two
    terms separately; this difference is never larger).
    """
    qp = as_qp(problem)
    V = box_vertices(lo, hi)
    U = np.asarray(solve_exact(qp, V, raise_infeasible=True).u)
    H, F = np.asarray(qp.H), np.asarray(qp.F)
    FX = V @ F.T
    f_hard = np.einsum("si,ij,sj->s", U, H, U) + 2 * np.einsum("si,si->s", FX, U)
    f_unc = -np.einsum("si,si->s", FX, np.linalg.solve(H, FX.T).T)
    return max(0.0, float((f_hard - f_unc).max())), float(f_hard.max())


def f_hard_at(problem, x):
    """The hard QP's optimal cost ``f_hard*(x)`` (without the constant x-terms) at one state."""
    qp = as_qp(problem)
    x = np.asarray(x, float).reshape(1, -1)
    u = np.asarray(solve_exact(qp, x, raise_infeasible=True).u)[0]
    return float(u @ np.asarray(qp.H) @ u + 2 * (np.asarray(qp.F) @ x[0]) @ u)


def condition_number(D):
    """Condition number of the scaled unit Gram matrix ``S M S = I - D`` of a network."""
    mu = np.linalg.eigvalsh(np.eye(D.shape[0]) - np.asarray(D))
    return float(mu.max() / mu.min()) if mu.min() > 0 else float("inf")


# ---------------------------------------------------------------------------------------------
# DAQP, the reference: its own C timer on the same states


def daqp_data(qp):
    """The QP ``min u'Hu + 2(Fx)'u, G u <= S_u x + w`` in DAQP's form, simple bounds apart.

    DAQP solves ``min 1/2 u'(2H)u + (2Fx)'u`` subject to simple bounds on the
    first variables and two-sided general rows.  The rows ``±u_k <= w`` go to
    the simple bounds (:func:`lurie_cert.mpc._simple_bound_rows`, the rule
    :func:`lurie_cert.mpc.soften` uses), and the two sides ``g u <= a``,
    ``-c g u <= b`` of a general bound are paired into one row
    ``-b / c <= g u <= a``, so DAQP sees each state bound once, as a user
    would write it.  Returns a function ``x -> (f, bupper, blower)`` and the
    fixed ``(2H, A)``.
    """
    from lurie_cert.mpc import _simple_bound_rows

    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    H, F, nu = np.asarray(qp.H), np.asarray(qp.F), int(qp.nu)
    simple = _simple_bound_rows(qp)
    rs = np.flatnonzero(simple)
    col = np.argmax(np.abs(G[rs]), axis=1)
    sgn = G[rs, col]
    gen = np.flatnonzero(~simple & np.any(G != 0, axis=1))
    dirs = G[gen] / np.linalg.norm(G[gen], axis=1, keepdims=True) if gen.size else G[gen]
    used, upper, lower, scale = set(), [], [], []
    for i in range(gen.size):
        if i in used:
            continue
        used.add(i)
        j = next((j for j in range(i + 1, gen.size)
                  if j not in used and np.abs(dirs[i] + dirs[j]).max() <= 1e-10), None)
        upper.append(gen[i])
        lower.append(-1 if j is None else gen[j])
        scale.append(1.0 if j is None else np.linalg.norm(G[gen[j]]) / np.linalg.norm(G[gen[i]]))
        if j is not None:
            used.add(j)
    upper, lower, scale = np.array(upper, int), np.array(lower, int), np.array(scale)
    A = G[upper] if upper.size else np.zeros((0, nu))
    up, dn = sgn > 0, sgn < 0

    def data(x):
        b = S @ x + w
        ub, lb = np.full(nu, 1e30), np.full(nu, -1e30)  # DAQP's infinity is 1e30
        np.minimum.at(ub, col[up], b[rs[up]])
        np.maximum.at(lb, col[dn], -b[rs[dn]])
        gl = np.where(lower >= 0, -b[np.maximum(lower, 0)] / scale, -1e30)
        return 2 * F @ x, np.concatenate([ub, b[upper]]), np.concatenate([lb, gl])

    return data, 2 * H, A


def daqp_times(qp, X, U_ref, m):
    """DAQP on every state of ``X``, cold: its own timer ``info["solve_time"]`` per state.

    One ``daqp.Model`` (workspace set up once, as a deployment would), then
    per state ``update`` of the linear term and the bounds with the working
    set reset (``sense`` zero: a cold start, no warm start from the previous
    state) and ``solve``.  ``solve_time`` is DAQP's internal C timer: the
    solve alone, without the Python call or the update.  Returns the times
    (s), the first-move error against ``U_ref`` and the count of exit flags
    other than 1 (optimal).
    """
    import daqp
    from ctypes import c_int

    data, H2, A = daqp_data(qp)
    f, bu, bl = data(X[0])
    sense = np.zeros(bu.size, dtype=c_int)
    model = daqp.Model()
    model.setup(H2, f, A, bu, bl, sense.copy())
    t, err, bad = np.empty(X.shape[0]), np.empty(X.shape[0]), 0
    for i, x in enumerate(X):
        f, bu, bl = data(x)
        model.update(f=f, bupper=bu, blower=bl, sense=sense.copy())
        u, _, flag, info = model.solve()
        t[i], err[i] = info["solve_time"], np.abs(np.asarray(u)[:m] - U_ref[i, :m]).max()
        bad += int(flag != 1)
    return t, err, bad


def daqp_summary(t, err, bad):
    return {"us_mean": 1e6 * float(t.mean()), "us_median": 1e6 * float(np.median(t)),
            "us_p99": 1e6 * float(np.quantile(t, 0.99)), "us_max": 1e6 * float(t.max()),
            "error_max": float(err.max()), "not_optimal": int(bad)}


# ---------------------------------------------------------------------------------------------
# the two routes


def route1(name, path, m, lo, hi, X, X_path, U_hard, samples, tmp, say):
    net = Path(tmp) / f"{name}_hard.npz"
    code, b, t_build = cli(["build", path, "--tol", TOL, box_arg(lo, hi), "--samples", samples,
                            "--out", net])
    row = {"build_exit": code, "build_status": b.get("status"), "build_seconds": t_build,
           "samples": samples, "build_states": b.get("check", {}).get("states")}
    if code != 0:
        row["build_reason"] = b.get("reason")
        say(f"  route 1: build exit {code}: {b.get('reason')}")
        return row
    code_e, e, t_eval, U, layers, bound, method = evaluate(net, X_path, tmp, f"{name}_hard")
    u_star = U_hard[:, :m]
    err = np.abs(U - u_star).max(axis=1)
    cert = bound <= TOL
    finite = np.isfinite(bound)
    code_f, ef, t_fb, Uf, _, bound_f, method_f = evaluate(net, X_path, tmp, f"{name}_hard_fb", fallback=True)
    rel = (np.abs(Uf - u_star) / np.maximum(1.0, np.abs(u_star))).max(axis=1)
    cap = int(b["depth"])
    curve_L = np.unique(np.concatenate([np.arange(1, min(cap, 64) + 1),
                                        np.geomspace(1, cap, 200).astype(int), [cap]]))
    curve = [float(np.mean(cert & (layers <= L))) for L in curve_L]
    row.update({
        "units": int(b["units"]), "claim": b["claim"], "cap": cap, "scaling": b["scaling"],
        "schedule": b["chosen"]["schedule"], "cached_sets": b["chosen"]["cached_sets"],
        "build_uncertified_share": b["check"]["uncertified_share"],
        "eval_exit": code_e, "eval_status": e["status"], "eval_seconds": t_eval,
        "states": int(X.shape[0]), "certified_share": float(cert.mean()),
        "uncertified": int(np.count_nonzero(~cert)), "uncertified_reported": int(e["uncertified"]),
        "uncertified_at_cap": int(np.count_nonzero(~cert & (layers >= cap))),
        "polished_share": float(e["polished"]), "layers_mean": float(layers.mean()),
        "layers_max": int(layers.max()),
        "layers_max_certified": int(layers[cert].max(initial=0)),
        "bound_max_certified": float(bound[cert].max(initial=0.0)),
        "bound_max_finite": float(bound[finite].max(initial=0.0)),
        "error_max": float(err.max()), "error_max_certified": float(err[cert].max(initial=0.0)),
        "unsound": int(np.count_nonzero(err > bound)),
        "fallback_exit": code_f, "fallback_status": ef["status"], "fallback_seconds": t_fb,
        "fallback_exact": int(ef["fallback_exact"]), "fallback_rel_error_max": float(rel.max()),
        "fallback_above_1e-9": int(np.count_nonzero(rel > FALLBACK_TOL)),
        "fallback_above_tol": int(np.count_nonzero(np.abs(Uf - u_star).max(axis=1) > TOL)),
        "fallback_above_1e-9_by_method": {k: int(np.count_nonzero((rel > FALLBACK_TOL) & (method_f == k)))
                                          for k in ("network", "polished", "exact")},
        "curve_layers": curve_L.tolist(), "curve_certified": curve,
        "us_per_state": 1e6 * t_eval / X.shape[0], "us_per_state_fallback": 1e6 * t_fb / X.shape[0],
        "cpu_us_per_state": 1e6 * e["cpu_seconds"] / X.shape[0],
        "cpu_us_per_state_fallback": 1e6 * ef["cpu_seconds"] / X.shape[0],
        "error_max_fallback": float(np.abs(Uf - u_star).max()),
    })
    say(f"  route 1: cap {cap}, {100 * row['certified_share']:.2f}% certified, "
        f"{100 * row['polished_share']:.1f}% polished, layers mean {row['layers_mean']:.2f} max "
        f"{row['layers_max']}, unsound {row['unsound']}, fallback max rel error {rel.max():.2g} "
        f"(build {t_build:.0f} s)")
    return row


def route2(name, path, problem, lo, hi, X, X_path, U_hard, weight, samples, gap_vertex, tmp, say):
    net = Path(tmp) / f"{name}_soft_{weight:g}.npz"
    code, b, t_build = cli(["build", path, "--soft", weight, "--tol", TOL, box_arg(lo, hi),
                            "--samples", samples, "--out", net])
    row = {"weight": weight, "build_exit": code, "build_status": b.get("status"), "build_seconds": t_build}
    if code != 0:
        row["build_reason"] = b.get("reason")
        say(f"  route 2, weight {weight:g}: build exit {code}: {b.get('reason')}")
        return row
    built = load_network(net)
    m = problem.m
    soft_qp = built.net.qp  # exactly the QP the network was built for
    sol = solve_exact(soft_qp, X, raise_infeasible=True)
    U_soft = np.asarray(sol.u)
    nu = problem.N * m
    viol = predicted_violation(problem, X, U_soft[:, :nu])
    code_e, e, t_eval, U, layers, bound, _ = evaluate(net, X_path, tmp, f"{name}_soft_{weight:g}")
    err = np.abs(U - U_soft[:, :m]).max(axis=1)
    sf = b["soft"]
    t_daqp, err_daqp, bad_daqp = daqp_times(soft_qp, X, U_soft, m)
    row.update({
        "units": int(b["units"]), "variables": int(soft_qp.nu), "softened_bounds": int(sf["softened_bounds"]),
        "certified": bool(b["certified"]), "rate": b["rate"], "lower_bound": b["lower_bound"],
        "depth": int(b["depth"]), "scaling": b["scaling"], "gain": b["chosen"]["gain"],
        "condition": condition_number(built.net.D),
        "violation_bound": float(sf["violation_bound"]),
        "violation_bound_vertexwise": float(np.sqrt(gap_vertex / weight)),
        "violation_max": float(viol.max()), "violating_share": float(np.mean(viol > 1e-6)),
        "first_move_soft_vs_hard_max": float(np.abs(U_soft[:, :m] - U_hard[:, :m]).max()),
        "first_move_soft_vs_hard_mean": float(np.abs(U_soft[:, :m] - U_hard[:, :m]).max(axis=1).mean()),
        "first_move_net_vs_hard_max": float(np.abs(U - U_hard[:, :m]).max()),
        "first_move_soft_vs_hard_build_samples": float(sf["first_move_soft_vs_hard_max"]),
        "eval_exit": code_e, "eval_status": e["status"], "eval_seconds": t_eval,
        "layers_mean": float(layers.mean()), "layers_max": int(layers.max()),
        "polished_share": float(e["polished"]), "uncertified": int(e["uncertified"]),
        "bound_max": float(bound.max()), "error_max": float(err.max()),
        "unsound": int(np.count_nonzero(err > bound)),
        "violation_unsound": int(np.count_nonzero(viol > sf["violation_bound"])),
        "violation_unsound_vertexwise": int(np.count_nonzero(viol > np.sqrt(gap_vertex / weight))),
        "soft_kkt_residual_max": float(np.max(sol.kkt_residual)),
        "us_per_state": 1e6 * t_eval / X.shape[0], "cpu_us_per_state": 1e6 * e["cpu_seconds"] / X.shape[0],
        "daqp_soft": daqp_summary(t_daqp, err_daqp, bad_daqp),
    })
    say(f"  route 2, weight {weight:g}: depth {row['depth']} (rate {row['rate']:.6g}, cond "
        f"{row['condition']:.3g}), violation bound {row['violation_bound']:.3g} (vertex-wise "
        f"{row['violation_bound_vertexwise']:.3g}), measured {row['violation_max']:.3g}, soft vs hard "
        f"{row['first_move_soft_vs_hard_max']:.3g} (build {t_build:.0f} s)")
    return row


# ---------------------------------------------------------------------------------------------
# the report


def fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, float) and not np.isfinite(v):
        return "inf"
    return format(v, spec)


def checks(results):
    """The soundness checks, each ``(description, passed)``."""
    out = []
    for r in results:
        n = r["name"]
        r1 = r.get("route1", {})
        if r1.get("build_exit") == 0:
            out.append((f"{n}, route 1: no reported bound below the actual error against the exact MPC "
                        f"({r1['unsound']} of {r1['states']} states)", r1["unsound"] == 0))
            out.append((f"{n}, route 1: with --fallback exact every state within tol {TOL:g} "
                        f"({r1['fallback_above_tol']} above)", r1["fallback_above_tol"] == 0
                        and r1["fallback_status"] == "ok"))
        for s in r.get("route2", []):
            if s.get("build_exit") != 0:
                continue
            w = s["weight"]
            out.append((f"{n}, route 2 (weight {w:g}): no reported bound below the actual error against "
                        f"the exact soft MPC ({s['unsound']} states)", s["unsound"] == 0))
            out.append((f"{n}, route 2 (weight {w:g}): no measured violation above the certified bound "
                        f"({s['violation_unsound']} states)", s["violation_unsound"] == 0))
            out.append((f"{n}, route 2 (weight {w:g}): no measured violation above the vertex-wise bound "
                        f"({s['violation_unsound_vertexwise']} states)", s["violation_unsound_vertexwise"] == 0))
            out.append((f"{n}, route 2 (weight {w:g}): every state certified ({s['uncertified']} not)",
                        s["uncertified"] == 0))
    return out


#: the problems issue 8's "Done when" names (the suite has two more state-constrained ones)
ISSUE_PROBLEMS = ("afti16_pitch", "masses_position", "quadcopter", "double_integrator_state")


def depth_label(r1):
    """Route 1's depth, labelled as what it is: a certified depth or a cap measured on samples."""
    return f"{r1['cap']} ({'certified' if r1['claim'] == 'certified' else 'measured cap, not a bound'})"


def targets(results, skipped=()):
    """Issue 8's "Done when", item by item, each ``(description, met)`` (``met`` None: not checked here)."""
    out = []
    have = {r["name"]: r for r in results}
    why = {s.split(":", 1)[0].strip(): s.split(":", 1)[1].strip() for s in skipped if ":" in s}
    for n in ISSUE_PROBLEMS:
        if n not in have:
            out.append((f"{n}: not run in this report" + (f" ({why[n]})" if n in why else ""), None))
    for r in results:
        n, r1 = r["name"], r.get("route1", {})
        n = n if n in ISSUE_PROBLEMS else f"{n} (not in the issue's list)"
        built = r1.get("build_exit") == 0
        out.append((f"{n}: `build` succeeds (exit {r1.get('build_exit')}, status {r1.get('build_status')}, "
                    f"depth {depth_label(r1) if built else '-'})", built))
        if built:
            short = r1["uncertified"] - int(np.floor(0.01 * r1["states"]))
            out.append((f"{n}: at least 99% of the {r1['states']} states certified at tol 1e-6 within the cap: "
                        f"{100 * r1['certified_share']:.2f}% ({r1['uncertified']} not"
                        + (f", {short} too many" if short > 0 else "") + ")", r1["certified_share"] >= 0.99))
            out.append((f"{n}: no state with a reported bound below its actual error against the exact MPC: "
                        f"{r1['unsound']} such states", r1["unsound"] == 0))
            out.append((f"{n}: with `--fallback exact` every state correct to 1e-9: largest absolute error "
                        f"{r1['error_max_fallback']:.2g} (relative to max(1, |u*|): "
                        f"{r1['fallback_rel_error_max']:.2g}, {r1['fallback_above_1e-9']} states above 1e-9)",
                        r1["error_max_fallback"] <= FALLBACK_TOL))
        ok2 = [s for s in r.get("route2", []) if s.get("build_exit") == 0]
        if r.get("incomplete"):
            n = f"{n} (run stopped during route 2: weights {', '.join(f'{s:g}' for s in [x['weight'] for x in r.get('route2', [])]) or 'none'} finished)"
        out.append((f"{n}: the soft formulation reports its depth and its violation bound: "
                    + ("; ".join(f"W = {s['weight']:g}: depth {s['depth']} "
                                 f"({'certified' if s['certified'] else 'NOT certified'}), violation bound "
                                 f"{s['violation_bound']:.3g}" for s in ok2) or "no weight built"),
                    bool(ok2) and all(s["certified"] for s in ok2)))
    both = [r["name"] for r in results if r.get("route1", {}).get("build_exit") == 0
            and any(s.get("build_exit") == 0 for s in r.get("route2", []))]
    out.append((f"the report compares both routes (side-by-side table below) on {len(both)} problems", bool(both)))
    out.append(("every regional certificate holds for the network it names, and an adversarial search in "
                "the tests never finds a slower decay: not checked by this report (it concerns `certify`; "
                "neither route here uses a regional certificate: route 1 has none, route 2's is global); the "
                "search is in tests/test_certify_network.py::test_regional_certificate_of_the_auto_network_"
                "names_it_and_holds_against_adversarial_gains, on a small random problem, not on the suite", None))
    return out


def timing_section(results):
    """Time per state of each route's whole `evaluate` command against DAQP's own C solve time."""
    L = ["## Time per state, against DAQP's C solve", "",
         "| problem | DAQP, hard MPC: C solve median / p99 / mean (µs) | route 1: `evaluate`, CPU (wall) "
         "µs / state | route 1 CPU / DAQP median | route 1 with `--fallback exact`, CPU (wall) | route 2 (W): "
         "`evaluate`, CPU (wall) µs / state | route 2 CPU / DAQP median (hard MPC) | DAQP on the same soft "
         "QP: median / p99 (µs) |",
         "|---|---|---|---|---|---|---|---|"]
    for r in results:
        d, r1 = r.get("daqp_hard"), r.get("route1", {})
        if d is None:
            continue
        a = (f"{r1['cpu_us_per_state']:.3g} ({r1['us_per_state']:.3g}) | "
             f"{r1['cpu_us_per_state'] / d['us_median']:.2g}x | "
             f"{r1['cpu_us_per_state_fallback']:.3g} ({r1['us_per_state_fallback']:.3g})"
             if r1.get("build_exit") == 0 else "- | - | -")
        rows2 = [s for s in r.get("route2", []) if s.get("build_exit") == 0]
        b = " | ".join([
            "<br>".join(f"W = {s['weight']:g}: {s['cpu_us_per_state']:.3g} ({s['us_per_state']:.3g})" for s in rows2),
            "<br>".join(f"{s['cpu_us_per_state'] / d['us_median']:.2g}x" for s in rows2),
            "<br>".join(f"{s['daqp_soft']['us_median']:.3g} / {s['daqp_soft']['us_p99']:.3g}" for s in rows2),
        ]) if rows2 else "- | - | -"
        L.append(f"| {r['name']} | {d['us_median']:.3g} / {d['us_p99']:.3g} / {d['us_mean']:.3g} | {a} | {b} |")
    L += ["", "Measured in the same run on the same states, one process, one BLAS thread, on 2 cores "
          "shared with other jobs. **What each figure includes.** The network's figure is the whole "
          "`lurie-cert evaluate NET.npz --states X.npy --output U.npy --report R.csv` command, run in this "
          "process, divided by the states: loading and re-checking the network file, the layers (C "
          "backend), the verified polish, the certificates, and writing the outputs; CPU is the "
          "process's CPU time (`time.process_time`), wall in brackets (it also counts the time other "
          "jobs held the cores). DAQP's is its own C timer (`info[\"solve_time\"]`) alone, cold (working "
          "set reset per state), through one `daqp.Model` set up once, input bounds as simple bounds and "
          "each state bound as one two-sided row; it excludes the Python call and the update, so it is "
          "the per-QP cost a deployed DAQP would pay. Its timer is a wall clock: the median is the "
          "solve's own cost, the mean is inflated by the solves during which the process was preempted. "
          "The ratios compare the network's CPU time with DAQP's median (above 1x: the network is "
          "slower). DAQP's first move agrees with the exact MPC to "
          + ", ".join(f"{r['daqp_hard']['error_max']:.1g} ({r['name']})" for r in results if r.get("daqp_hard"))
          + ".", ""]
    return L


def write_report(out_dir, results, config, figures, elapsed):
    ck = checks(results)
    passed = all(ok for _, ok in ck)
    cmd = "python reports/state_constraints.py" + (" --quick" if config["quick"] else "")
    if config["argv"]:
        cmd = "python reports/state_constraints.py " + " ".join(config["argv"])
    if config.get("runs"):  # several runs side by side, then --combine
        cmd = "`, `".join(config["runs"]) + "` side by side, then `python reports/state_constraints.py --combine DIR..."
    L = ["# State-constrained MPC: hard constraints with run-time certificates, or soft constraints "
         "with a certified depth", "",
         f"Generated by `{cmd}` ({elapsed / 60:.1f} min on this machine, 2 shared cores, one BLAS "
         "thread). Every command below ran through the command line, in the script's process. "
         f"States: {config['states']} random states of each problem's `[meta]` box "
         f"(seed {config['seed']}), uniform, redrawn where the hard MPC is infeasible (counted below the "
         f"route 1 table where any were); the same states for both routes and for DAQP; tolerance {TOL:g} on the first move, |u0 - u0*|_inf. Exact solutions: "
         "`lurie_cert.exact.solve_exact` (active set identified, KKT verified to near machine precision).",
         "",
         "- **Route 1** (hard constraints): `lurie-cert build PROBLEM --tol 1e-6 --state-box BOX "
         "--samples S --out NET.npz`, then `lurie-cert evaluate NET.npz --states X.npy --output U.npy "
         "--report R.csv`, and again with `--fallback exact`. With more units than variables no "
         "slope-class certificate can exist (D has eigenvalue 1 on null(G'S)): the network is the K = 0 "
         "unrolling scaled so that lambda_max(I - D) = 1, its depth is a cap **measured** on the build's "
         "samples (not a bound), and every evaluation is certified at run time (verified polish, duality "
         "gap) or counted as uncertified.",
         "- **Route 2** (soft constraints): `lurie-cert build PROBLEM --soft W ...`: every state bound "
         "becomes `lo <= g u + s <= hi` with a free slack penalised by `W s^2`. Units = variables, so a "
         "global circle certificate exists; the depth is **certified a priori** over the box, and the "
         "violation of the state bounds by the soft MPC's plan is bounded (certified, over the box). "
         "The network computes the soft MPC, not the hard one.",
         ""]
    for note in config.get("notes") or []:
        L += [f"**Note.** {note}", ""]
    L += ["## Route 1: the hard MPC, certified state by state", "",
          "| problem | units / variables | build states (vertices + random) | build s | depth | certified at 1e-6 "
          "| certified exact (polished) | layers mean / max | max reported bound | max error vs exact MPC "
          "| bound < actual error | uncertified (at the cap) | `--fallback exact`: max error (rel. max(1,abs(u))) "
          "| states above 1e-9 (rel.) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        r1 = r.get("route1")
        if r1 is None:
            continue
        if r1.get("build_exit") != 0:
            L.append(f"| {r['name']} | {r['units']} / {r['variables']} | {r1['samples']} | "
                     f"{r1['build_seconds']:.0f} | build failed: {r1.get('build_reason')} |" + " |" * 10)
            continue
        L.append(f"| {r['name']} | {r1['units']} / {r['variables']} | "
                 f"{r1['build_states'] - r1['samples']} + {r1['samples']} | "
                 f"{r1['build_seconds']:.0f} | {depth_label(r1)} | {100 * r1['certified_share']:.2f}% | "
                 f"{100 * r1['polished_share']:.2f}% | {r1['layers_mean']:.2f} / {r1['layers_max']} | "
                 f"{fmt(r1['bound_max_certified'])} | {fmt(r1['error_max'])} | {r1['unsound']} | "
                 f"{r1['uncertified']} ({r1['uncertified_at_cap']}) | {fmt(r1['error_max_fallback'])} "
                 f"({fmt(r1['fallback_rel_error_max'])}) | {r1['fallback_above_1e-9']} |")
    L += ["", "\"depth\": what `build` reports, labelled as it labels it (`claim` in its JSON): with more "
          "units than variables no certificate can exist and the depth is a cap measured on the build's "
          "states, not a bound. \"certified at 1e-6\": share of the states whose run-time bound is at "
          "most 1e-6 within the cap (issue 8's target: at least 99%). \"certified exact\": share whose "
          "output is the verified KKT polish (the exact optimum, up to its verified residual); the other "
          "certified states carry a duality-gap bound. \"max reported bound\": over the certified "
          "states. \"max error vs exact MPC\": over all states, certified or not, without fallback. "
          "\"bound < actual error\": states whose reported bound is below their actual error against "
          "the exact MPC (must be 0). The last two columns are the `--fallback exact` run, in which the "
          "uncertified states are solved exactly: the largest error of any state relative to "
          "max(1, |u*|), and the number of states above 1e-9 (issue 8 asks for 0; a state certified "
          "by the network's bound alone, not polished, is only guaranteed to within 1e-6).", ""]
    infeas = [r for r in results if r.get("infeasible")]
    if infeas:
        L += ["Drawn states where the hard MPC is infeasible (redrawn, so every problem has its full count): "
              + ", ".join(f"{r['name']} {r['infeasible']}" for r in infeas) + ".", ""]
    L += ["## Route 2: the soft MPC, certified a priori", "",
          "| problem | weight W | units = variables | condition number | certified rate (vertex lower "
          "bound) | depth | layers mean / max (measured) | certified exact (polished) | max error vs exact "
          "soft MPC | bound < actual error | certified violation bound "
          "| vertex-wise bound | max violation (measured) | states violating by > 1e-6 | first move soft - hard, "
          "max / mean (measured) | network - hard MPC, max (measured) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for s in r.get("route2", []):
            if s.get("build_exit") != 0:
                L.append(f"| {r['name']} | {s['weight']:g} | build failed: {s.get('build_reason')} |"
                         + " |" * 13)
                continue
            L.append(f"| {r['name']} | {s['weight']:g} | {s['units']} | {s['condition']:.3g} | "
                     f"{s['rate']:.6g} ({s['lower_bound']:.6g}) | {s['depth']} "
                     f"({'certified, box' if s['certified'] else 'NOT certified'}) | "
                     f"{s['layers_mean']:.2f} / {s['layers_max']} | {100 * s['polished_share']:.2f}% | "
                     f"{fmt(s['error_max'])} | {s['unsound']} | {fmt(s['violation_bound'])} | "
                     f"{fmt(s['violation_bound_vertexwise'])} | {fmt(s['violation_max'])} | "
                     f"{100 * s['violating_share']:.1f}% | {fmt(s['first_move_soft_vs_hard_max'])} / "
                     f"{fmt(s['first_move_soft_vs_hard_mean'])} | {fmt(s['first_move_net_vs_hard_max'])} |")
    L += ["", "\"condition number\": of the scaled unit Gram matrix I - D of the network built (its "
          "scaling is the one `build` chose); the optimal gain's certified rate is (sqrt(c) - 1)/(sqrt(c) "
          "+ 1) under the geometric centring. \"certified violation bound\": `build`'s, in the JSON "
          "`soft.violation_bound`: no softened bound is violated by more than this, at any state of the "
          "box, by the soft MPC's plan (in the units of the bounded quantity). \"vertex-wise bound\": "
          "the same argument with the difference f_hard* - f_unc* maximised at the vertices (it is "
          "convex, see the notes below); sound, and never larger. \"max violation\": the largest "
          "violation of a state bound by the predicted states x_1..x_N of the soft QP's exact plan, "
          "over the states. \"first move soft - hard\": |u0_soft* - u0_hard*|_inf, both exact. \"layers\": "
          "with the certified early exit and the verified polish, on the same states.", ""]
    L += ["## The two routes side by side", "",
          "| problem | route 1: solves | route 1: depth | route 1: certified at 1e-6 | route 1: layers "
          "mean | route 2 (W): solves | route 2: depth | route 2: layers mean | route 2: violation "
          "(bound / measured) | route 2: first move off the hard MPC by (max) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        r1 = r.get("route1", {})
        ok2 = [s for s in r.get("route2", []) if s.get("build_exit") == 0]
        s = max(ok2, key=lambda s: s["weight"]) if ok2 else None
        a = (f"the hard MPC | {depth_label(r1)} | {100 * r1['certified_share']:.2f}% | "
             f"{r1['layers_mean']:.2f}" if r1.get("build_exit") == 0 else "build failed | - | - | -")
        bpart = (f"the soft MPC (W = {s['weight']:g}) | {s['depth']} "
                 f"({'certified, box' if s['certified'] else 'NOT certified'}) | {s['layers_mean']:.2f} | "
                 f"{fmt(s['violation_bound'])} / {fmt(s['violation_max'])} | "
                 f"{fmt(s['first_move_soft_vs_hard_max'])}" if s else "- | - | - | - | -")
        L.append(f"| {r['name']} | {a} | {bpart} |")
    L += ["", "Route 2 is shown at its largest weight (the one closest to the hard MPC); the other "
          "weights are in the table above.", ""]
    L += timing_section(results)
    tg = targets(results, config.get("skipped") or ())
    L += ["## Issue 8's \"Done when\"", "",
          f"{sum(ok is True for _, ok in tg)} of {sum(ok is not None for _, ok in tg)} checked items met "
          "(on the states and networks of this run; \"certified\" is the run-time certificate of each "
          "evaluation).", ""]
    L += [f"- {'not checked here' if ok is None else 'met' if ok else '**NOT MET**'}: {d}" for d, ok in tg]
    L += ["", "## Soundness checks", "",
          f"**{'All passed' if passed else 'FAILED'}** ({sum(ok for _, ok in ck)} of {len(ck)}).", ""]
    L += [f"- {'pass' if ok else '**FAIL**'}: {d}" for d, ok in ck]
    skipped = config.get("skipped") or []
    if skipped:
        L += ["", "Not run: " + "; ".join(skipped) + "."]
    L += ["", "## Figures", ""]
    for f, caption in figures:
        L += [f"![{caption}](figures/{f})", "", f"*{caption}*", ""]
    L += config.get("discussion", [])
    L += growth(results)
    L += inactive_notes(results)
    L += notes(results)
    (out_dir / "state_constraints.md").write_text("\n".join(L) + "\n")
    (out_dir / "state_constraints.json").write_text(json.dumps(
        {"config": {k: v for k, v in config.items() if k != "discussion"}, "results": results,
         "checks": [{"check": d, "passed": bool(ok)} for d, ok in ck], "checks_passed": bool(passed),
         "targets": [{"target": d, "met": None if ok is None else bool(ok)} for d, ok in tg],
         "elapsed_seconds": elapsed}, indent=1, default=float))
    return passed


DISCUSSION = [
    "## When to choose which", "",
    "- **Route 1 keeps the hard constraints.** The network computes the MPC the user wrote, and "
    "every output comes with its own certificate, checked at run time (the verified polish gives the "
    "exact optimum on almost every state, the duality gap bounds the rest). What it cannot give is an "
    "a priori depth: with more units than variables no certificate over the slope class exists, the "
    "cap is measured on samples, and a state that reaches it uncertified needs a fallback (an exact "
    "solver, `--fallback exact`, or a safe backup law). Choose it when the constraints are safety "
    "limits that must not be crossed in the prediction and a fallback path is acceptable for the rare "
    "uncertified state.",
    "- **Route 2 has an a priori certified depth**, a real-time budget that holds for every state of "
    "the box with no fallback, and a certified bound on the constraint violation. But it solves another "
    "problem: the soft MPC's first move differs from the hard one (measured above), and the "
    "violation bound shrinks only like 1/sqrt(W) while the conditioning and the certified depth grow "
    "with W (measured growth below). Choose it when the state bounds are soft limits by nature (comfort, wear, "
    "tracking envelopes), when a hard real-time bound on the computation matters more than exact "
    "constraint satisfaction, or when the problem may be infeasible (the soft MPC is always feasible).",
    "- In practice the two certified depths are worst cases over the slope class: with the verified "
    "polish both routes need a few layers on average (tables above), so the deployed cost is dominated "
    "by the polish solves, not by the depth.", "",
]


def inactive_notes(results):
    """Problems whose state bounds never bind on the states drawn (the soft MPC equals the hard one)."""
    L = []
    for r in results:
        ok = [s for s in r.get("route2", []) if s.get("build_exit") == 0]
        if ok and all(s["violation_max"] == 0 and s["first_move_soft_vs_hard_max"] < 1e-9 for s in ok):
            L.append(f"- **{r['name']}: the state bounds do not bind on the states drawn.** At every weight "
                     f"(down to W = {min(s['weight'] for s in ok):g}) the soft plans violate no bound and the "
                     f"soft first move equals the hard one to "
                     f"{max(s['first_move_soft_vs_hard_max'] for s in ok):.1g}, so no state bound has a nonzero "
                     "multiplier there: on this box the problem is state-constrained in name, and its route 1 "
                     "figures are those of an input-bounded problem written with more units than variables.")
    return (["## Where the state bounds bind", ""] + L + [""]) if L else []


def growth(results):
    """Measured growth of route 2's condition number, depth and violation bound per decade of W."""
    L = []
    for r in results:
        ok = sorted((s for s in r.get("route2", []) if s.get("build_exit") == 0), key=lambda s: s["weight"])
        if len(ok) < 2:
            continue
        a, b = ok[0], ok[-1]
        dec = np.log10(b["weight"] / a["weight"])
        per = lambda k: (b[k] / a[k]) ** (1 / dec) if a[k] > 0 else float("inf")  # noqa: E731
        L.append(f"- {r['name']}, W = {a['weight']:g} to {b['weight']:g}, per decade of W: condition "
                 f"number x{per('condition'):.3g}, certified depth x{per('depth'):.3g}, violation bound "
                 f"x{per('violation_bound'):.3g}, measured max violation x{per('violation_max'):.3g} "
                 f"(1/sqrt(W) would be x{10 ** -0.5:.3g}; W: x10).")
    return (["Measured growth (route 2, geometric mean per decade of W over the weights built):", ""]
            + L + [""]) if L else []


def notes(results):
    """What the measurements say about the violation bound's argument (lurie_cert.build.soft_violation_bound)."""
    L = ["## Notes on the violation bound", "",
         "`lurie_cert.build.soft_violation_bound` argues: the hard optimum is feasible for the soft QP "
         "(s = 0) and the soft optimum costs at least the unconstrained one, so W ||s*||^2 <= f_hard*(x) - "
         "f_unc*(x) (QP costs u'Hu + 2(Fx)'u, without the constant terms in x). That inequality is right. "
         "It then bounds max f_hard* and min f_unc* over the box separately, at the vertices, saying that "
         "f_hard* is convex in x. **f_hard* alone is not convex**: the MPC value function is, but f_hard* is "
         "it minus the convex quadratic x'Yx of the constant terms, and wherever no constraint is active it "
         "equals f_unc*(x) = -(Fx)'H^-1(Fx), which is concave (lurie_cert/build.py, docstring of "
         "`soft_violation_bound`). Measured (f_hard* at the box's centre "
         "against its largest value at a vertex):", "",
         "| problem | max over the vertices of f_hard* | f_hard* at the centre | vertex-wise max of "
         "f_hard* - f_unc* | ratio of the two bounds |", "|---|---|---|---|---|"]
    for r in results:
        ok = [s for s in r.get("route2", []) if s.get("build_exit") == 0]
        ratio = (ok[0]["violation_bound"] / ok[0]["violation_bound_vertexwise"]
                 if ok and ok[0]["violation_bound_vertexwise"] > 0 else float("inf"))
        L.append(f"| {r['name']} | {r['vertex_f_hard_max']:.6g} | {r['centre_f_hard']:.6g} | "
                 f"{r['vertex_gap']:.6g} | {fmt(ratio, '.3g')} |")
    L += ["", "Where the centre's value exceeds every vertex's, the maximum of f_hard* is not at a vertex. "
          "The bound printed is still sound, for another reason: f_hard*(x) - f_unc*(x) = "
          "min over the hard-feasible u of ||u - u_unc(x)||_H^2 (complete the square, u_unc = -H^-1 F x), a "
          "partial minimisation of a jointly convex function over the convex set {(u, x): G u <= S x + w}, "
          "so the difference is convex and its maximum over the box is at a vertex; the separate bound "
          "max f_hard* - min f_unc* over the vertices is never below the largest vertex value of the "
          "difference. Maximising the difference itself (the \"vertex-wise bound\" column) is sound too "
          "and tighter by the ratio above; the measured violations stay below both (soundness checks).", ""]
    return L


# ---------------------------------------------------------------------------------------------
# figures


def make_figures(out_dir, results):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    figures = []

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for r in results:
        r1 = r.get("route1", {})
        if r1.get("build_exit") != 0:
            continue
        line, = ax.step(r1["curve_layers"], 100 * np.array(r1["curve_certified"]), where="post",
                        label=f"{r['name']} (cap {r1['cap']})")
        ax.plot([r1["cap"]], [100 * r1["certified_share"]], "o", color=line.get_color())
    ax.axhline(99, color="0.5", lw=0.8, ls="--")
    ax.text(1.05, 99.1, "issue 8 target: 99%", color="0.4", fontsize=8, va="bottom")
    ax.set_xscale("log")
    ax.set_xlabel("layers (network, K = 0, verified polish after each layer as scheduled)")
    ax.set_ylabel("states certified at tol 1e-6 (%)")
    # from the lowest share at one layer (so that every curve is seen whole), at most 95%
    ax.set_ylim(max(0.0, min([95.0] + [100 * r["route1"]["curve_certified"][0] - 2 for r in results
                                       if r.get("route1", {}).get("build_exit") == 0])), 100.3)
    ax.set_title("Route 1 (hard constraints): share certified within L layers\n"
                 "(measured on random states of each box; dot: at the measured cap)", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    f = "state_constraints_route1_certified.png"
    fig.savefig(fig_dir / f, dpi=130)
    plt.close(fig)
    figures.append((f, "Route 1: share of the states certified at 1e-6 within L layers (cumulative, "
                       "measured); the dot is the share at the measured cap. The few states below 100% "
                       "reach the cap uncertified and are counted, or solved by --fallback exact."))

    fig, axes = plt.subplots(2, 2, figsize=(10, 7.6))
    handles = []
    for i, r in enumerate(results):
        ok = [s for s in r.get("route2", []) if s.get("build_exit") == 0]
        if not ok:
            continue
        w = np.array([s["weight"] for s in ok])
        c = f"C{i}"
        h, = axes[0, 0].plot(w, [s["violation_bound"] for s in ok], "-o", color=c, label=r["name"])
        handles.append(h)
        axes[0, 0].plot(w, [s["violation_bound_vertexwise"] for s in ok], ":s", color=c, ms=4)
        axes[0, 0].plot(w, [max(s["violation_max"], 1e-12) for s in ok], "--x", color=c)
        axes[0, 1].plot(w, [max(s["first_move_soft_vs_hard_max"], 1e-16) for s in ok], "-o", color=c)
        axes[1, 0].plot(w, [s["depth"] for s in ok], "-o", color=c)
        axes[1, 0].plot(w, [max(s["layers_max"], 1) for s in ok], "--x", color=c)
        axes[1, 1].plot(w, [s["condition"] for s in ok], "-o", color=c)
    titles = [("violation of a state bound: certified bound (solid),\nvertex-wise bound (dotted), "
               "measured max (dashed; 0 drawn at 1e-12)", "violation"),
              ("first move, soft vs hard MPC (measured max; 0 drawn at 1e-16)", "|u0 soft - u0 hard|_inf"),
              ("certified a priori depth (solid),\nmeasured max layers with early exit and polish (dashed)",
               "layers"),
              ("condition number of the scaled I - D (network built)", "condition number")]
    for ax, (t, yl) in zip(axes.flat, titles):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("soft-constraint weight W")
        ax.set_ylabel(yl)
        ax.set_title(t, fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    fig.legend(handles=handles, loc="lower center", ncol=min(3, max(1, len(handles))), fontsize=8)
    fig.suptitle("Route 2 (soft constraints): what the weight buys and costs", fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    f = "state_constraints_route2_weight.png"
    fig.savefig(fig_dir / f, dpi=130)
    plt.close(fig)
    figures.append((f, "Route 2 against the weight W: the violation bound falls like 1/sqrt(W) (certified, "
                       "over the box) above the measured violation; the soft first move approaches the "
                       "hard one; the certified depth and the conditioning grow, while the measured "
                       "layers with the polish stay small."))

    timed = [r for r in results if r.get("daqp_hard") and r.get("route1", {}).get("cpu_us_per_state")]
    if timed:
        fig, ax = plt.subplots(figsize=(10, 4.2))
        xs = np.arange(len(timed))
        series = [("DAQP, hard MPC (C timer, median)", [r["daqp_hard"]["us_median"] for r in timed]),
                  ("route 1: evaluate (CPU)", [r["route1"]["cpu_us_per_state"] for r in timed]),
                  ("route 1 with --fallback exact (CPU)",
                   [r["route1"]["cpu_us_per_state_fallback"] for r in timed])]
        for wi, w in enumerate(sorted({s["weight"] for r in timed for s in r.get("route2", [])
                                       if s.get("build_exit") == 0})):
            series.append((f"route 2, W = {w:g}: evaluate (CPU)",
                           [next((s["cpu_us_per_state"] for s in r.get("route2", [])
                                  if s.get("weight") == w and s.get("build_exit") == 0), np.nan) for r in timed]))
        width = 0.8 / len(series)
        for k, (lab, vals) in enumerate(series):
            ax.bar(xs + (k - (len(series) - 1) / 2) * width, vals, width, label=lab,
                   color="k" if k == 0 else f"C{k - 1}")
        ax.set_yscale("log")
        ax.set_xticks(xs, [r["name"] for r in timed], rotation=15, fontsize=8)
        ax.set_ylabel("µs per state")
        ax.set_title("Time per state, same states, same run (network: whole evaluate command, CPU time;\n"
                     "DAQP: its own C solve timer, cold, median)", fontsize=9)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
        ax.grid(True, axis="y", which="both", alpha=0.3)
        fig.tight_layout()
        f = "state_constraints_time.png"
        fig.savefig(fig_dir / f, dpi=130)
        plt.close(fig)
        figures.append((f, "Time per state: each route's whole `evaluate` command (CPU time per state) "
                           "against DAQP's own C solve time (median, cold) on the same states."))
    return figures


# ---------------------------------------------------------------------------------------------


def combine(dirs, out_dir, not_run=(), notes_=()):
    """One report from several runs' JSON (same states, seed, weights; disjoint problems)."""
    docs = [json.loads((Path(d) / "state_constraints.json").read_text()) for d in dirs]
    keys = ("states", "seed", "tol", "quick")  # the weights may differ: each route 2 row names its own
    for d, doc in zip(dirs[1:], docs[1:]):
        if any(doc["config"][k] != docs[0]["config"][k] for k in keys):
            raise SystemExit(f"{d}: run with other {', '.join(keys)} than {dirs[0]}")
    order = {n: i for i, n in enumerate(PROBLEMS)}
    results = sorted((r for doc in docs for r in doc["results"]), key=lambda r: order.get(r["name"], 99))
    names = [r["name"] for r in results]
    if len(set(names)) != len(names):
        raise SystemExit(f"a problem appears in more than one run: {names}")
    config = dict(docs[0]["config"], problems=names, discussion=DISCUSSION,
                  runs=[" ".join(["python reports/state_constraints.py"] + doc["config"]["argv"])
                        for doc in docs],
                  skipped=[s for doc in docs for s in doc["config"].get("skipped") or []] + list(not_run),
                  notes=list(notes_))
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = make_figures(out_dir, results)
    passed = write_report(out_dir, results, config, figures,
                          max(doc["elapsed_seconds"] for doc in docs))
    return 0 if passed else 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="double_integrator_velocity only, 300 states, 100 build samples, weights 10 and 1e3")
    ap.add_argument("--out", type=Path, default=HERE, help="output directory (default: reports/)")
    ap.add_argument("--problems", help="comma-separated suite names (default: all state-constrained ones)")
    ap.add_argument("--states", type=int, help="random states per problem (default 10000; --quick 300)")
    ap.add_argument("--samples", type=int, help="build --samples (default 2000, 300 for more than 4 "
                                                "states; --quick 100)")
    ap.add_argument("--weights", help="comma-separated soft weights (default 10,1e3,1e5)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the evaluation states (default 1)")
    ap.add_argument("--combine", nargs="+", type=Path, metavar="DIR",
                    help="write one report into --out from the state_constraints.json of earlier runs "
                         "(each with its own --problems, run side by side); runs nothing")
    ap.add_argument("--note", action="append", default=[], metavar="TEXT",
                    help="with --combine: a paragraph under the report's header, e.g. the library "
                         "version measured (repeatable)")
    ap.add_argument("--not-run", action="append", default=[], metavar="NAME: REASON",
                    help="with --combine: a problem that was not run to the end, and why (repeatable)")
    args = ap.parse_args(argv)
    if args.combine:
        return combine(args.combine, args.out, args.not_run, args.note)
    names = (args.problems.split(",") if args.problems else
             ["double_integrator_velocity"] if args.quick else list(PROBLEMS))
    k = args.states or (300 if args.quick else 10000)
    weights = ([float(w) for w in args.weights.split(",")] if args.weights else
               [10.0, 1e3] if args.quick else list(WEIGHTS))
    out_dir = args.out
    out_dir.mkdir(parents=True, exist_ok=True)

    def say(s):
        print(s, file=sys.stderr, flush=True)

    config = {"quick": bool(args.quick), "argv": list(argv if argv is not None else sys.argv[1:]),
              "states": k, "seed": args.seed, "weights": weights, "tol": TOL, "problems": names,
              "discussion": DISCUSSION}
    results = []
    t0 = time.perf_counter()
    passed = True
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            path = SUITE_DIR / f"{name}.toml"
            problem, meta = load_suite_problem(path)
            lo, hi = np.asarray(meta["state_box_lo"]), np.asarray(meta["state_box_hi"])
            qp = as_qp(problem)
            say(f"{name}: {qp.nu} variables; {k} random states of the box")
            X, U_hard, infeasible, kkt = feasible_states(problem, lo, hi, k, args.seed)
            X_path = Path(tmp) / f"{name}_X.npy"
            np.save(X_path, X)
            # the build checks every vertex of the box besides the samples: 2^12 of them on the
            # 12-state problems, which dominate its time there, so fewer random samples suffice
            samples = args.samples or (100 if args.quick else 2000 if problem.n <= 4 else 300)
            r = {"name": name, "variables": int(qp.nu), "units": None, "states": int(X.shape[0]),
                 "infeasible": infeasible, "hard_kkt_residual_max": kkt,
                 "box": [lo.tolist(), hi.tolist()]}
            r["daqp_hard"] = daqp_summary(*daqp_times(qp, X, U_hard, problem.m))
            say(f"  DAQP (hard MPC, its C timer): median {r['daqp_hard']['us_median']:.3g} us, mean "
                f"{r['daqp_hard']['us_mean']:.3g} us per state, max error {r['daqp_hard']['error_max']:.2g}")
            r["route1"] = route1(name, path, problem.m, lo, hi, X, X_path, U_hard, samples, tmp, say)
            r["units"] = r["route1"].get("units")
            gap, fmax = vertexwise_violation_gap(problem, lo, hi)
            r["vertex_gap"], r["vertex_f_hard_max"] = gap, fmax
            r["centre_f_hard"] = f_hard_at(problem, (lo + hi) / 2)
            # the report is rewritten after every route, so that a long run that is stopped
            # still leaves every finished measurement ("incomplete" marks the problem in progress)
            r["route2"], r["incomplete"] = [], True
            results.append(r)
            for w in weights:
                passed = write_report(out_dir, results, config, make_figures(out_dir, results),
                                      time.perf_counter() - t0)
                r["route2"].append(route2(name, path, problem, lo, hi, X, X_path, U_hard, w, samples, gap,
                                          tmp, say))
            r["incomplete"] = False
            passed = write_report(out_dir, results, config, make_figures(out_dir, results),
                                  time.perf_counter() - t0)
            say(f"{name}: done, report written ({time.perf_counter() - t0:.0f} s so far)")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
