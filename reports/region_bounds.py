"""How loose is the region bound of the a priori depth, where the exact maximum can still be computed?

    python reports/region_bounds.py            # writes reports/region_bounds.md and .json

The a priori depth needs ``max ||A x + b||_2`` over the state region
(``A = P^1/2 (I-K) Zx``, :func:`lurie_cert.bounds.initial_distance`).  Over a
box of n states the exact maximum takes 2^n vertices; the build uses it up to
12 states and the verified Lagrangian (Shor) bound of
:func:`lurie_cert.bounds.affine_norm_max` beyond.  This script measures the
ratio Lagrangian / exact (>= 1; at most sqrt(pi/2) = 1.2533 for a box, Nesterov
1998) and the time of each:

* on the suite's problems with at most 14 states, with the circle
  certificate of K = 0 under Jacobi scaling and the problem's [meta] box;
* on random input-bounded MPC plants (n = 2..14 states), same construction,
  box [-1, 1]^n;
* on random affine maps over random boxes (n = 2..14);
* on random ellipsoids (exact maximum by the secular equation of the trust-
  region problem) and random polytopes of 3-6 states (exact maximum over
  their vertices, enumerated by scipy's HalfspaceIntersection).

Timings are wall clock on a shared 2-core machine (one BLAS thread), for
orientation only; the ratios do not depend on the machine.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lurie_cert.bounds import _sqrtm_psd, affine_norm_max, box_vertices  # noqa: E402
from lurie_cert.region import StateRegion  # noqa: E402

MAX_STATES = 14
SEED = 0


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def _row(kind, name, n, A, b, region, exact, t_exact):
    lag, t_lag = _timed(lambda: affine_norm_max(A, b, region, vertex_states=0))
    return {"kind": kind, "name": name, "n": int(n), "exact": float(exact), "lagrangian": float(lag.value),
            "ratio": float(lag.value / exact), "sound": bool(lag.value >= exact * (1 - 1e-12)),
            "method": lag.method, "t_exact_s": float(t_exact), "t_lagrangian_s": float(t_lag)}


def _vertex_max(A, b, lo, hi):
    V = box_vertices(lo, hi, max_vertices=1 << MAX_STATES)
    return float(np.linalg.norm(V @ A.T + b, axis=1).max())


def _network_map(problem):
    """``(A, b)`` of the a priori bound at K = 0 with its circle certificate (Jacobi scaling)."""
    from lurie_cert.certify import certify_rate
    from lurie_cert.lurie import LurieSystem
    from lurie_cert.network import implicit_network

    net = implicit_network(problem, scaling="jacobi")
    p = net.n_units
    K = np.zeros((p, p))
    cert = certify_rate(LurieSystem.from_network_error(K, net.D), multiplier="circle")
    P = np.asarray(cert.lyapunov) if cert.certified else np.eye(p)
    R = _sqrtm_psd(P)
    sig0 = -np.clip(np.zeros(p), net.lo0, net.hi0)
    sig0 = np.where(np.isfinite(sig0), sig0, 0.0)
    return R @ np.asarray(net.Zx), R @ (np.asarray(net.D) @ sig0 + np.asarray(net.z0)), bool(cert.certified)


def suite_rows():
    from lurie_cert.suite import load_suite_problem, suite_paths

    rows = []
    for path in suite_paths():
        problem, meta = load_suite_problem(path)
        if problem.n > MAX_STATES:
            continue
        lo, hi = np.asarray(meta["state_box_lo"]), np.asarray(meta["state_box_hi"])
        A, b, ok = _network_map(problem)
        exact, t = _timed(lambda: _vertex_max(A, b, lo, hi))
        rows.append({**_row("suite", path.stem, problem.n, A, b, StateRegion.box(lo, hi), exact, t),
                     "certified_P": ok})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def random_plant_rows(rng):
    from lurie_cert.mpc import MPCProblem

    rows = []
    for n in range(2, MAX_STATES + 1, 2):
        for trial in range(2):
            m = max(1, n // 4)
            A = rng.standard_normal((n, n))
            A *= rng.uniform(0.8, 1.05) / max(abs(np.linalg.eigvals(A)))
            B = rng.standard_normal((n, m))
            problem = MPCProblem.from_arrays(A, B, np.eye(n), np.eye(m), N=10, u_min=[-1.0] * m,
                                             u_max=[1.0] * m)
            M, b, ok = _network_map(problem)
            lo, hi = -np.ones(n), np.ones(n)
            exact, t = _timed(lambda: _vertex_max(M, b, lo, hi))
            rows.append({**_row("random plant", f"n={n} #{trial}", n, M, b, StateRegion.box(lo, hi), exact, t),
                         "certified_P": ok})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def random_map_rows(rng):
    rows = []
    for n in range(2, MAX_STATES + 1):
        for trial in range(3):
            A = rng.standard_normal((3 * n, n))
            b = rng.standard_normal(3 * n) * rng.uniform(0, 2)
            lo, hi = -rng.uniform(0.2, 3, n), rng.uniform(0.2, 3, n)
            exact, t = _timed(lambda: _vertex_max(A, b, lo, hi))
            rows.append(_row("random map, box", f"n={n} #{trial}", n, A, b, StateRegion.box(lo, hi), exact, t))
    return rows


def _trust_region_max(W, g, c0):
    """max y'Wy + 2 g'y + c0 over ||y|| <= 1 (W psd): the boundary maximiser from the secular equation."""
    from scipy.optimize import brentq

    w, U = np.linalg.eigh(W)
    gt = U.T @ g
    f = lambda lam: np.sum(gt ** 2 / (lam - w) ** 2) - 1.0  # noqa: E731
    lam = brentq(f, w[-1] + 1e-12 * (1 + abs(w[-1])), w[-1] + np.linalg.norm(g) + 1.0, xtol=1e-15, rtol=1e-15)
    y = U @ (gt / (lam - w))
    return float(y @ W @ y + 2 * g @ y + c0)


def ellipsoid_rows(rng):
    rows = []
    for n in (2, 5, 10, 20, 50):
        A = rng.standard_normal((2 * n, n))
        b = rng.standard_normal(2 * n)
        Q = rng.standard_normal((n, n))
        E = Q @ Q.T + 0.1 * np.eye(n)
        c = rng.standard_normal(n)
        L = np.linalg.cholesky(E)
        M = A @ np.linalg.inv(L.T)
        d = A @ c + b
        exact, t = _timed(lambda: np.sqrt(_trust_region_max(M.T @ M, M.T @ d, d @ d)))
        lag, t_lag = _timed(lambda: affine_norm_max(A, b, StateRegion.ellipsoid(c, E)))
        rows.append({"kind": "random map, ellipsoid", "name": f"n={n}", "n": n, "exact": float(exact),
                     "lagrangian": float(lag.value), "ratio": float(lag.value / exact),
                     "sound": bool(lag.value >= exact * (1 - 1e-12)), "method": lag.method,
                     "t_exact_s": t, "t_lagrangian_s": t_lag})
    return rows


def polytope_rows(rng):
    from scipy.spatial import HalfspaceIntersection

    rows = []
    for n in (3, 4, 5, 6):
        for trial in range(3):
            q = 3 * n
            # random facets, closed by a box of half-width 3 so that the polytope is bounded
            H = np.vstack([rng.standard_normal((q, n)), np.eye(n), -np.eye(n)])
            h = np.r_[rng.uniform(0.5, 2.0, q), np.full(2 * n, 3.0)]
            reg = StateRegion.polytope(H, h)
            V = HalfspaceIntersection(np.c_[H, -h], np.zeros(n)).intersections
            A = rng.standard_normal((2 * n, n))
            b = rng.standard_normal(2 * n)
            exact = float(np.linalg.norm(V @ A.T + b, axis=1).max())
            lag, t_lag = _timed(lambda: affine_norm_max(A, b, reg))
            box = affine_norm_max(A, b, StateRegion.box(reg.lo, reg.hi), vertex_states=0)
            rows.append({"kind": "random map, polytope", "name": f"n={n}, {q} + {2 * n} facets #{trial}", "n": n,
                         "exact": exact, "lagrangian": float(lag.value), "ratio": float(lag.value / exact),
                         "bounding_box_ratio": float(box.value / exact), "vertices": int(V.shape[0]),
                         "sound": bool(lag.value >= exact * (1 - 1e-9)), "method": lag.method,
                         "t_exact_s": float("nan"), "t_lagrangian_s": t_lag})
    return rows


def _summary(rows):
    r = np.array([x["ratio"] for x in rows])
    return {"count": len(rows), "ratio_max": float(r.max()), "ratio_median": float(np.median(r)),
            "ratio_min": float(r.min()), "all_sound": all(x["sound"] for x in rows)}


def render(data):
    L = ["# Region bounds: the Lagrangian bound against the exact maximum", "",
         "Generated by `python reports/region_bounds.py` (do not edit by hand). "
         f"Started {data['started']}; {data['seconds']:.0f} s on a shared 2-core machine (1 BLAS thread).", "",
         "The a priori depth needs the maximum of ||A x + b||_2 over the state region "
         "(`lurie_cert.bounds.initial_distance`). `build` takes it exactly over the 2^n vertices of a box of "
         "at most 12 states, and otherwise from the dual of the Shor relaxation, verified in numpy "
         "(`lurie_cert.bounds.affine_norm_max`: the dual matrix's smallest eigenvalue is lifted above a rounding "
         "margin by a shift that the bound pays for). *ratio* = Lagrangian bound / exact maximum (>= 1 means "
         "sound; over a box at most sqrt(pi/2) = 1.2533 by Nesterov's 1998 bound for PSD forms on the cube). "
         "A ratio r costs log(r)/log(1/rate) extra layers of certified depth.", "",
         "| set | cases | ratio median | ratio max | all sound |", "|---|---|---|---|---|"]
    for kind, s in data["summary"].items():
        L.append(f"| {kind} | {s['count']} | {s['ratio_median']:.4f} | {s['ratio_max']:.4f} | "
                 f"{'yes' if s['all_sound'] else '**NO**'} |")
    L += ["", "## Suite problems (at most 14 states; K = 0, circle certificate, Jacobi scaling, the [meta] box)", "",
          "| problem | n | exact (vertices) | Lagrangian | ratio | vertices time | Lagrangian time |",
          "|---|---|---|---|---|---|---|"]
    for r in data["rows"]["suite"]:
        L.append(f"| {r['name']} | {r['n']} | {r['exact']:.6g} | {r['lagrangian']:.6g} | {r['ratio']:.4f} | "
                 f"{1e3 * r['t_exact_s']:.1f} ms | {1e3 * r['t_lagrangian_s']:.0f} ms |")
    L += ["", "## Random input-bounded plants (N = 10, Q = I, R = I, |u| <= 1, box [-1, 1]^n)", "",
          "*P*: the circle certificate's Lyapunov matrix at K = 0 where `certify_rate` returned one, else I "
          "(the comparison is between two maxima of the same map, so any P serves).", "",
          "| plant | n | P | exact | Lagrangian | ratio | vertices time | Lagrangian time |",
          "|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]["random plant"]:
        L.append(f"| {r['name']} | {r['n']} | {'certificate' if r['certified_P'] else 'I'} | {r['exact']:.6g} | "
                 f"{r['lagrangian']:.6g} | {r['ratio']:.4f} | "
                 f"{1e3 * r['t_exact_s']:.1f} ms | {1e3 * r['t_lagrangian_s']:.0f} ms |")
    L += ["", "## Random affine maps: time against the number of states (box)", "",
          "| n | cases | ratio max | vertices time (mean) | Lagrangian time (mean) |", "|---|---|---|---|---|"]
    by_n = {}
    for r in data["rows"]["random map, box"]:
        by_n.setdefault(r["n"], []).append(r)
    for n, rs in sorted(by_n.items()):
        L.append(f"| {n} | {len(rs)} | {max(r['ratio'] for r in rs):.4f} | "
                 f"{1e3 * np.mean([r['t_exact_s'] for r in rs]):.1f} ms | "
                 f"{1e3 * np.mean([r['t_lagrangian_s'] for r in rs]):.0f} ms |")
    L += ["", "The vertex maximum doubles with every state; the Lagrangian bound is one semidefinite program "
          "of size n + 1 (Clarabel through CVXPY), polynomial in n.", "",
          "## Ellipsoids (exact maximum: the trust-region problem's secular equation) and polytopes "
          "(exact: their vertices by scipy's HalfspaceIntersection)", "",
          "| case | n | exact | Lagrangian | ratio | bounding box instead |", "|---|---|---|---|---|---|"]
    for r in data["rows"]["random map, ellipsoid"] + data["rows"]["random map, polytope"]:
        bb = f"{r['bounding_box_ratio']:.4f}" if "bounding_box_ratio" in r else "-"
        L.append(f"| {r['kind'].split(', ')[1]} {r['name']} | {r['n']} | {r['exact']:.6g} | {r['lagrangian']:.6g} | "
                 f"{r['ratio']:.4f} | {bb} |")
    L += ["", "Over an ellipsoid the relaxation is exact (the S-lemma): the ratio is 1 up to the solver's "
          "accuracy and the verification margin. Over a polytope it uses one slab per facet (l_k <= H_k x <= h_k, "
          "l_k from an LP) and the bounding box; *bounding box instead* is the Lagrangian bound over the "
          "polytope's bounding box alone.", ""]
    return "\n".join(L)


def main():
    rng = np.random.default_rng(SEED)
    t0 = time.time()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = {"suite": suite_rows(), "random plant": random_plant_rows(rng), "random map, box": random_map_rows(rng),
            "random map, ellipsoid": ellipsoid_rows(rng), "random map, polytope": polytope_rows(rng)}
    data = {"started": started, "seconds": time.time() - t0, "seed": SEED,
            "summary": {k: _summary(v) for k, v in rows.items()}, "rows": rows}
    out = Path(__file__).with_suffix("")
    out.with_suffix(".json").write_text(json.dumps(data, indent=1) + "\n")
    out.with_suffix(".md").write_text(render(data))
    print("wrote", out.with_suffix(".md"))
    return 0 if all(s["all_sound"] for s in data["summary"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
