"""Check every problem of the benchmark suite and write examples/suite/README.md.

    python examples/suite/check_suite.py [--samples 2000] [--no-vertices] [--no-write]

For each examples/suite/*.toml file this

* loads it with ``lurie_cert.io.load_problem`` and ``lurie_cert.suite.load_suite_problem``
  (the [meta] table complete, the box of the right size, the kind matching the bounds);
* where P is omitted, checks that the DARE solution is stabilising (spectral
  radius of A - B K below 1);
* runs ``lurie-cert condense FILE --json`` and compares its H with the Python condensation;
* solves the MPC exactly (``lurie_cert.exact.solve_exact``) at random states of the
  box and reports the feasible fraction, how often any / a state constraint is active,
  and, for state-constrained problems, how often the law differs from the same problem
  without state bounds;
* for state-constrained problems proves that the box lies inside the feasible set: the
  feasible set is convex and contains the origin, so the box lies inside it iff every
  vertex v is feasible, i.e. the largest feasible multiple t(v) of v (one LP, HiGHS) is >= 1;
  for a problem symmetric under x -> -x only one vertex of each pair +-v is solved;
* counts the units of the merged network, the decision variables and the state rows,
  checks the obstruction (none for input-bounded problems; present for state-constrained
  ones, which have more units than variables), and the condition number of the
  Jacobi-scaled unit Gram matrix M = I - D;
* checks the claims made in the file comments (AFTI-16's pitch range, the masses' closed loop
  under the paper's noise, the double integrator's feasible velocity).

The vertex LPs take a few minutes in all (masses_state: 2048 LPs).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import tomllib
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.linalg
from scipy.optimize import linprog

from lurie_cert.errors import SolverFailure
from lurie_cert.exact import solve_exact
from lurie_cert.io import load_problem
from lurie_cert.mpc import condense
from lurie_cert.network import implicit_network, obstruction
from lurie_cert.suite import load_suite_problem, suite_paths

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent


def solve_robust(qp, X, chunk=200):
    """solve_exact in chunks; a chunk that raises SolverFailure is redone state by state.

    Returns (u, lam, feasible, failed): states where the exact solver raised
    are flagged in ``failed`` and left NaN / infeasible.
    """
    U = np.full((len(X), qp.nu), np.nan)
    LAM = np.full((len(X), qp.G.shape[0]), np.nan)
    feas = np.zeros(len(X), dtype=bool)
    failed = np.zeros(len(X), dtype=bool)
    for k in range(0, len(X), chunk):
        idx = np.arange(k, min(k + chunk, len(X)))
        try:
            sols = [(idx, solve_exact(qp, X[idx]))]
        except SolverFailure:
            sols = []
            for i in idx:
                try:
                    sols.append((np.array([i]), solve_exact(qp, X[i:i + 1])))
                except SolverFailure:
                    failed[i] = True
        for ii, s in sols:
            U[ii], LAM[ii], feas[ii] = s.u, s.lam, s.feasible
    return U, LAM, feas, failed


def lp_feasible(qp, x):
    """Is there u with G u <= S_u x + w? (HiGHS LP, for states solve_exact could not settle)."""
    r = linprog(np.zeros(qp.nu), A_ub=qp.G, b_ub=qp.S_u @ x + qp.w,
                bounds=[(None, None)] * qp.nu, method="highs")
    return r.status == 0


def vertex_radius(qp, v, tmax=1e3):
    """Largest t in [0, tmax] such that the state t v is feasible (one LP)."""
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    A_ub = np.hstack([G, -(S @ v)[:, None]])
    c = np.zeros(qp.nu + 1)
    c[-1] = -1.0
    r = linprog(c, A_ub=A_ub, b_ub=w, bounds=[(None, None)] * qp.nu + [(0.0, tmax)], method="highs")
    return float(r.x[-1]) if r.status == 0 else 0.0


def box_vertices(lo, hi, *, symmetric):
    n = len(lo)
    bits = ((np.arange(2 ** n)[:, None] >> np.arange(n)) & 1).astype(float)
    V = lo + bits * (hi - lo)
    if symmetric:
        V = V[bits[:, -1] == 1]  # one of each pair +-v
    return V


def is_symmetric(problem, meta):
    """x -> -x, u -> -u maps the problem and its box to themselves."""
    return bool(np.array_equal(problem.u_min, -problem.u_max) and np.array_equal(problem.x_min, -problem.x_max)
                and np.array_equal(meta["state_box_lo"], -meta["state_box_hi"]))


def input_bounded_twin(problem):
    n = problem.n
    return replace(problem, x_min=np.full(n, -np.inf), x_max=np.full(n, np.inf))


def check_file(path, *, samples, vertices, rng):
    t0 = time.perf_counter()
    raw = tomllib.loads(path.read_text())
    problem = load_problem(path)
    p2, meta = load_suite_problem(path)
    assert np.array_equal(p2.A, problem.A) and meta["name"] == path.stem, path
    r = {"file": path.name, "name": meta["name"], "source": meta["source"], "kind": meta["kind"],
         "n": problem.n, "m": problem.m, "N": problem.N,
         "box_lo": meta["state_box_lo"].tolist(), "box_hi": meta["state_box_hi"].tolist()}

    # DARE where P is omitted: recompute, check it is the loaded P and that it stabilises.
    r["P_given"] = "P" in raw.get("cost", {})
    if not r["P_given"]:
        A, B, Q, R = problem.A, problem.B, problem.Q, problem.R
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        r["dare_closed_loop_radius"] = float(max(abs(np.linalg.eigvals(A - B @ K))))
        r["dare_residual"] = float(np.abs(A.T @ P @ A - P - A.T @ P @ B @ K + Q).max() / max(1, np.abs(P).max()))
        assert r["dare_closed_loop_radius"] < 1 and np.allclose(P, problem.P, rtol=1e-10, atol=1e-12), path

    # the command line
    script = Path(sys.executable).with_name("lurie-cert")  # the installed command, else the module
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "lurie_cert.cli"]
    out = subprocess.run(cmd + ["condense", str(path), "--json"], capture_output=True, text=True, cwd=ROOT)
    qp = condense(problem)
    cli = json.loads(out.stdout) if out.returncode == 0 else {}
    r["cli_condense"] = bool(out.returncode == 0 and np.allclose(np.array(cli["H"]), qp.H, rtol=1e-13, atol=0))

    # network size
    net = implicit_network(problem, scaling="jacobi")
    labels = np.array(qp.labels)
    is_state = np.array([lab.startswith("x") for lab in labels])
    r["units"] = int(net.n_units)
    r["variables"] = int(qp.nu)
    # units from state bounds: those whose (upper) QP row bounds a predicted state
    r["state_rows"] = int(sum(labels[u[0]].startswith("x") for u in net.units))
    r["state_only_rows"] = int(len(qp.state_only_rows))
    r["obstruction"] = obstruction(net) is not None
    r["cond_M_jacobi"] = float(np.linalg.cond(net.M))

    # exact MPC on random states of the box
    lo, hi = meta["state_box_lo"], meta["state_box_hi"]
    X = lo + rng.random((samples, problem.n)) * (hi - lo)
    U, LAM, feas, failed = solve_robust(qp, X)
    r["samples"] = samples
    r["solver_failures"] = int(failed.sum())
    r["solver_failure_states"] = X[failed].tolist()
    if failed.any():  # settle feasibility of those by LP
        feas_lp = np.array([lp_feasible(qp, x) for x in X[failed]])
        r["solver_failures_feasible_by_lp"] = int(feas_lp.sum())
        feas = feas.copy()
        feas[failed] = feas_lp
    r["feasible_fraction"] = float(feas.mean())
    ok = ~np.isnan(U).any(axis=1)
    act = np.nan_to_num(LAM[ok]) > 1e-9
    r["active_fraction"] = float(act.any(axis=1).mean())
    r["mean_active_rows"] = float(act.sum(axis=1).mean())
    r["state_active_fraction"] = float(act[:, is_state].any(axis=1).mean()) if is_state.any() else 0.0
    # degenerate optima: the active rows are linearly dependent (LICQ fails), so the multipliers
    # are not unique; always possible once there are more units than variables
    G = np.asarray(qp.G)
    r["degenerate_fraction"] = float(np.mean([np.linalg.matrix_rank(G[a_]) < a_.sum() for a_ in act]))
    r["max_active_rows"] = int(act.sum(axis=1).max())
    if meta["kind"] == "state-constrained":
        twin = condense(input_bounded_twin(problem))
        Ui, _, _, _ = solve_robust(twin, X[ok])
        d = np.abs(Ui - U[ok]).max(axis=1)
        r["law_differs_from_input_bounded"] = float((d > 1e-8 * max(1.0, np.abs(U[ok]).max())).mean())

    # the box inside the feasible set (state-constrained problems; input-bounded ones are always feasible)
    if meta["kind"] == "state-constrained" and vertices:
        sym = is_symmetric(problem, meta)
        V = box_vertices(lo, hi, symmetric=sym)
        t = np.array([vertex_radius(qp, v) for v in V])
        r["vertex_lps"] = int(len(V))
        r["vertex_symmetric"] = sym
        r["min_vertex_radius"] = float(t.min())
        r["box_inside_feasible_set"] = bool(t.min() >= 1.0)
    r["seconds"] = time.perf_counter() - t0
    return r


# States inside the boxes where lurie_cert.exact.solve_exact raised SolverFailure on random samples
# (afti16_pitch: sample 117 of 500 on the box [5, 0.25, 1, 5], seed 0; quadcopter: sample 1885 of an
# earlier run of this script with one seed for all files). Rechecked on every run.
HARD_STATES = [
    ("afti16_pitch", [0.05972634065183513, 0.1577552033295057, -0.5658656378557476, -4.2486730512721635]),
    ("quadcopter", [-0.16615719890924993, -0.20659260857588146, -0.42609182136746004, -1.834416991509488,
                    1.6564508901129136, 0.2648560978072204, -0.7397628481232972, -0.47657316705502417,
                    -0.8229795824267869, -0.12312259822849225, 0.9798012840983987, -0.44675845704067685]),
]


def hard_state(stem, x):
    """solve_exact at x, LP feasibility, and Clarabel's optimum: its tight rows and their rank."""
    import cvxpy as cp

    p, meta = load_suite_problem(HERE / f"{stem}.toml")
    qp = condense(p)
    x = np.array(x)
    res = {"problem": stem, "x": x.tolist(),
           "in_box": bool(np.all(meta["state_box_lo"] <= x) and np.all(x <= meta["state_box_hi"]))}
    try:
        solve_exact(qp, x[None])
        res["solve_exact"] = "solved"
    except SolverFailure as exc:
        res["solve_exact"] = f"SolverFailure: {exc}"
    res["feasible_by_lp"] = lp_feasible(qp, x)
    u = cp.Variable(qp.nu)
    cons = [qp.G @ u <= qp.S_u @ x + qp.w]
    cp.Problem(cp.Minimize(cp.quad_form(u, qp.H) + 2 * (qp.F @ x) @ u), cons).solve(
        solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    tight = (qp.S_u @ x + qp.w - qp.G @ u.value) < 1e-7
    res["tight_rows"] = int(tight.sum())
    res["tight_rank"] = int(np.linalg.matrix_rank(qp.G[tight]))
    res["variables"] = int(qp.nu)
    return res


def extra_claims(rng):
    """The measured statements of the file comments, recomputed."""
    out = {}
    # AFTI-16: the input-bounded MPC's predicted pitch over random box states (the |pitch| <= 100 bound).
    p, meta = load_suite_problem(HERE / "afti16.toml")
    X = meta["state_box_lo"] + rng.random((2000, 4)) * (meta["state_box_hi"] - meta["state_box_lo"])
    sol = solve_exact(condense(p), X)
    Phi, Gam = p.prediction_matrices()
    pred = (X @ Phi.T + sol.u @ Gam.T).reshape(len(X), p.N, p.n)
    out["afti16_max_predicted_pitch_deg"] = float(np.abs(pred[:, :, 3]).max())
    out["afti16_min_PBH_singular_value"] = float(min(
        np.linalg.svd(np.vstack([lam * np.eye(4) - p.A, np.array([[0, 1, 0, 0], [0, 0, 0, 1.0]])]),
                      compute_uv=False)[-1] for lam in np.linalg.eigvals(p.A)))
    # masses: closed loop from 0 under the paper's noise (uniform [-0.5, 0.5] on the velocities).
    p, _ = load_suite_problem(HERE / "masses.toml")
    qp = condense(p)
    noise = np.random.default_rng(0)
    peaks = []
    for _ in range(5):
        x, peak = np.zeros(12), 0.0
        for _ in range(100):
            u = solve_exact(qp, x[None]).u[0, :3]
            x = p.A @ x + p.B @ u + np.r_[np.zeros(6), noise.uniform(-0.5, 0.5, 6)]
            peak = max(peak, np.abs(x).max())
        peaks.append(peak)
    out["masses_closed_loop_peak_abs_x"] = [round(v, 3) for v in peaks]
    # states of the boxes where solve_exact raised SolverFailure (found on random samples)
    out["hard_states"] = [hard_state(stem, x) for stem, x in HARD_STATES]
    # double integrator with |x| <= 10: the largest feasible velocity at position 0.
    p, _ = load_suite_problem(HERE / "double_integrator_state.toml")
    out["double_integrator_state_max_velocity_at_0"] = vertex_radius(condense(p), np.array([0.0, 1.0]))
    return out


def _box(r):
    lo, hi = np.array(r["box_lo"]), np.array(r["box_hi"])
    if np.allclose(lo, lo[0]) and np.allclose(hi, hi[0]):
        return f"[{lo[0]:g}, {hi[0]:g}]^{len(lo)}"
    return " x ".join(f"[{a:g}, {b:g}]" for a, b in zip(lo, hi))


def _hard(h):
    return (f"  - `{h['problem']}.toml`, x = ({', '.join(repr(v) for v in h['x'])}) (in the box: {h['in_box']}):"
            f" {h['solve_exact']}; feasible by LP: {h['feasible_by_lp']}; {h['tight_rows']} tight rows of rank"
            f" {h['tight_rank']} on {h['variables']} variables.")


def readme(results, claims, args):
    hard = "\n".join(_hard(h) for h in claims["hard_states"])
    rows = ["| file | source | n | m | N | units | decision variables | state rows | kind | state box |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        rows.append(f"| `{r['file']}` | {r['source']} | {r['n']} | {r['m']} | {r['N']} | {r['units']} | "
                    f"{r['variables']} | {r['state_rows']} | {r['kind']} | {_box(r)} |")
    checks = ["| file | feasible on the box | box inside the feasible set | any bound active | "
              "state bound active | law differs without state bounds | obstruction | cond(M), Jacobi |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r["kind"] == "state-constrained":
            inside = (f"yes: min t(v) = {r['min_vertex_radius']:.5g} over {r['vertex_lps']} vertex LPs"
                      if r.get("box_inside_feasible_set") else
                      ("NO" if "box_inside_feasible_set" in r else "not checked"))
            differs = f"{100 * r['law_differs_from_input_bounded']:.1f}%"
            state = f"{100 * r['state_active_fraction']:.1f}%"
        else:
            inside, differs, state = "always (input bounds only)", "-", "-"
        fails = (f" ({r['solver_failures']} where solve_exact failed: "
                 f"{r['solver_failures_feasible_by_lp']} feasible by LP)" if r["solver_failures"] else "")
        checks.append(f"| `{r['file']}` | {100 * r['feasible_fraction']:.1f}% of {r['samples']}{fails} | {inside} | "
                      f"{100 * r['active_fraction']:.1f}% | {state} | {differs} | "
                      f"{'yes' if r['obstruction'] else 'none'} | {r['cond_M_jacobi']:.3g} |")
    text = f"""# Benchmark suite: MPC problems from the literature

Each `*.toml` file here is an ordinary lurie-cert problem file (see the repository README) with a
`[meta]` table (`name`, `source`, `kind`, `state_box_lo`, `state_box_hi`) that the problem loaders
ignore. Its comment block gives the source (paper or toolbox, equation or demo), the meaning and
units of every state and input, the sampling time and discretisation, the weights and where they
come from, and what was changed from the source and why. From Python:

```python
from lurie_cert.suite import load_suite_problem, suite_paths
for path in suite_paths():          # examples/suite of this checkout
    problem, meta = load_suite_problem(path)
```

The files are written by `make_suite.py` (edit it, not the .toml files); the tables below are
written by `check_suite.py` (`python examples/suite/check_suite.py`: about {sum(r['seconds'] for r in results) / 60:.0f} minutes
on one core, {args.samples} random states per problem, seed {args.seed}; all numbers in `check_suite.json`).

## Problems

{chr(10).join(rows)}

*units*: units of the merged network (`lurie_cert.network.implicit_network(problem).n_units`): one per
input bound and one per predicted-state bound that depends on the inputs; *state rows*: the units
that come from state bounds (rows that u_0 cannot reach decide feasibility only and are dropped).
*decision variables*: N m.

## Checks

{chr(10).join(checks)}

Every file loads with `lurie_cert.io.load_problem`; `lurie-cert condense FILE --json` reproduces
the Python condensation ({'all' if all(r['cli_condense'] for r in results) else 'NOT all'} files); where P is omitted, the DARE solution is
stabilising (closed-loop spectral radius {', '.join(f"{r['name']} {r['dare_closed_loop_radius']:.5f}" for r in results if 'dare_closed_loop_radius' in r)}).

*feasible on the box*: the exact MPC (`lurie_cert.exact.solve_exact`) at random states of the box.
*box inside the feasible set*: the feasible set is convex and contains the origin, so the box lies
inside it iff each vertex v is feasible, i.e. iff the largest feasible multiple t(v) of v (one LP)
is at least 1; for problems symmetric under x -> -x one vertex of each pair is solved.
*any bound / state bound active*: a positive multiplier at the exact solution, fraction of the
random states. *law differs without state bounds*: the optimal input sequence differs (by more
than 1e-8) from that of the same problem with its state bounds removed.
*obstruction*: `lurie_cert.network.obstruction(net)`: D has an eigenvalue 1, so no certificate over
the whole slope class can exist (see `lurie_cert.network.Obstruction`); for state-constrained
problems this is forced by having more units than decision variables. *cond(M)*: `np.linalg.cond(net.M)` for
`implicit_network(problem, scaling="jacobi")`, the condition number of the Jacobi-scaled unit Gram
matrix M = I - D; it is infinite in exact arithmetic when there is an obstruction (M is singular),
so the large finite values printed there are rounding.

## Findings worth knowing

- On a box inside the feasible set, state bounds can be inert. For the double integrator with
  |x| <= 10 the MPC law equals the input-bounded law at every random state (the state bounds only
  shrink the feasible set: at position 0 the largest feasible velocity is {claims['double_integrator_state_max_velocity_at_0']:.4g});
  the Hybrid Toolbox's own bound x2 >= -1 (`double_integrator_velocity.toml`) does change the law.
  For the oscillating masses with |x| <= 4 the largest cube inside the feasible set is [-t, t]^12
  with t = {next((r['min_vertex_radius'] for r in results if r['name'] == 'masses_state'), float('nan')):.5g}, and at the random states of [-1, 1]^12 no state bound is
  active: uniform samples of a 12-dimensional box stay far from its corners, where the bounds bind.
- `lurie_cert.exact.solve_exact` can fail on state-constrained problems, at states inside the boxes
  (Clarabel solves them; the tight rows of its solution and their rank are given; rank below the
  count means linearly dependent tight rows, a degenerate optimum):
{hard}
  Such states are rare: {', '.join(f"{r['name']} {r['solver_failures']}" for r in results if r['solver_failures']) or 'none'} of the {args.samples} random states per problem of this run (counted in the table,
  feasibility settled by an LP, the states listed in `check_suite.json`). Degenerate optima (linearly dependent active rows with
  positive multipliers) were met on {', '.join(f"{r['name']} {100 * r['degenerate_fraction']:.1f}%" for r in results if r['degenerate_fraction'] > 0) or 'none'} of the random states.
- AFTI-16's input-bounded MPC predicts |pitch| <= {claims['afti16_max_predicted_pitch_deg']:.3g} deg over 2000 random states of its
  box, far from the demo's |pitch| <= 100 deg bound, which is therefore left out of
  `afti16_pitch.toml`; its (A, C) pair is observable (smallest PBH singular value {claims['afti16_min_PBH_singular_value']:.2g}).
- The masses' closed loop under the paper's noise (5 runs of 100 steps from x = 0) peaks at
  max |x_i| = {', '.join(f'{v:g}' for v in claims['masses_closed_loop_peak_abs_x'])}: it leaves the box [-1, 1]^12, which is
  chosen to fit inside the feasible set of `masses_state.toml`.
"""
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-vertices", action="store_true", help="skip the vertex LPs")
    ap.add_argument("--no-write", action="store_true", help="print, do not write README.md")
    ap.add_argument("--only", nargs="*", help="file stems to check")
    ap.add_argument("--merge", action="store_true",
                    help="with --only: keep the other files' results from check_suite.json and rewrite README.md "
                         "(each file's states are seeded by its name, so this equals a full run)")
    args = ap.parse_args(argv)
    results = []
    for path in suite_paths(HERE):
        if args.only and path.stem not in args.only:
            continue
        rng = np.random.default_rng([args.seed, zlib.crc32(path.stem.encode())])  # per file: --only reproduces
        r = check_file(path, samples=args.samples, vertices=not args.no_vertices, rng=rng)
        results.append(r)
        print(json.dumps({k: v for k, v in r.items() if k not in ("source", "box_lo", "box_hi")}), flush=True)
    claims = extra_claims(np.random.default_rng(args.seed + 1))  # independent of --only
    print(json.dumps(claims))
    if args.merge and args.only and not args.no_vertices:
        old = json.loads((HERE / "check_suite.json").read_text())["results"]
        fresh = {r["file"] for r in results}
        stems = {p.name for p in suite_paths(HERE)}
        results = sorted([r for r in old if r["file"] not in fresh and r["file"] in stems] + results,
                         key=lambda r: r["file"])
        args.only = None
    if not args.no_write and not args.only and not args.no_vertices:
        (HERE / "README.md").write_text(readme(results, claims, args))
        (HERE / "check_suite.json").write_text(json.dumps({"results": results, "claims": claims}, indent=1) + "\n")
        print("wrote", HERE / "README.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
