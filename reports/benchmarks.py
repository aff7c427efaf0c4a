"""Online speed across the benchmark suite, against DAQP, OSQP and explicit MPC, in one run.

Writes ``reports/benchmarks.md`` and ``reports/figures/bench_*.png`` (or the
same names under ``--out DIR``).  Run, from the checkout with its venv::

    # the whole suite, unattended (builds every network first; the builds and PPOPT's offline
    # solves are kept in .bench-build and reused while the library source is unchanged)
    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python reports/benchmarks.py --build-dir .bench-build

    # builds (and PPOPT offline) only, e.g. ahead of a timed run
    .venv/bin/python reports/benchmarks.py --build-only --build-dir .bench-build
    .venv/bin/python reports/benchmarks.py --quick                            # smoke run (~1 min)
    .venv/bin/python reports/benchmarks.py --problems seed,afti16 --states-count 100000

The headline is the issue's comparison: per problem, the time ratios whole
command / DAQP C solve and kernel / DAQP, 1 core each, on the same states in
the same run, and for every missed target by how much and why.  1e6 states per
input-bounded problem and 1e5 per state-constrained one, except that a problem
whose 1-thread kernel would take more than ``--state-budget`` seconds (40) per
pass runs on the largest power of ten of states that fits (at least 1e4),
which the report says.

For every problem of ``examples/suite`` (:func:`lurie_cert.suite.suite_paths`):

1. ``lurie-cert build PROBLEM --tol 1e-6 --state-box <its [meta] box>`` as a
   subprocess (offline time, build JSON).  A problem that does not build is
   reported with the reason the command gave (state-constrained problems
   until issue 8 lands), and picked up automatically once it does.
2. The same uniform states of the box, for every method below.  On
   state-constrained problems these are feasible: the suite checks that the
   box lies inside the feasible set (``examples/suite/README.md``), and the
   exact solve below counts infeasible states (must be 0).
3. Per state, 1 core each unless stated:

   * the **whole command** ``lurie-cert evaluate NET.npz --states X.npy
     --output U.npy --threads 1 --json``, wall clock of the subprocess, best
     of 3 (one pass where a pass takes more than 15 s);
   * the **kernel** in-process (``lurie_cert.fasteval.evaluate_batch``) on
     1 thread and on all usable cores;
   * the **start-up**: the whole command on 1 state, with a breakdown;
   * **DAQP**: its own timer ``info["solve_time"]`` averaged over the states,
     cold (a new ``daqp.solve`` per state), simple-bound form; warm started
     (``dual_start``: the previous state's multipliers, and the state's own
     optimal ones), reported apart; and the wall clock of the Python call;
   * **OSQP**: one setup, then ``update`` + ``solve`` per state, warm
     started, eps_abs = eps_rel = 1e-8, its own timer;
   * **PPOPT** (explicit MPC) in a subprocess with a timeout;
   * the **C export**, one call per state from a C driver.

4. Beside them: the network's work (units, certified depth, layers, solves,
   polished fraction) and its soundness against the exact MPC
   (``lurie_cert.exact.solve_exact``) on a subset: the max error, and the
   number of states whose reported bound is below their actual error (must
   be 0).

BLAS runs on one thread (threadpoolctl in-process, ``OPENBLAS_NUM_THREADS=1``
and friends in every subprocess); ``--pin CPU`` also pins the single-core
measurements to one CPU with ``taskset`` / ``sched_setaffinity``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lurie_cert.exact import solve_exact  # noqa: E402
from lurie_cert.fasteval import evaluate_batch, kernel_status  # noqa: E402
from lurie_cert.mpc import as_qp  # noqa: E402
from lurie_cert.netfile import load_network  # noqa: E402
from lurie_cert.suite import load_suite_problem, suite_paths  # noqa: E402

TOL = 1e-6
OSQP_EPS = 1e-8
DAQP_INF = 1e30  # DAQP's infinity (DAQP_INF in its constants.h)
# Issue 14's targets for the whole command on 1e6 states against DAQP's C solve time, as the largest
# allowed time ratio whole command / DAQP C solve (the seed: at least 5x faster).
TARGET = {"seed": 0.2}
TARGET_DEFAULT = 1.0

# state_budget_s: a problem whose kernel would take longer than this on 1 thread for its count of states
# runs on the largest power of ten of states that fits (at least 1e4), labelled in the report.
FULL = {"states": 1_000_000, "states_constrained": 100_000, "solver_states": 10_000, "exact_states": 10_000, "repeats": 3,
        "ppopt_timeout": 600.0, "ppopt_eval": 500, "c_seconds": 3.0, "build_samples": None,
        "osqp_budget": 15.0, "state_budget_s": 40.0}
QUICK = {"states": 20_000, "states_constrained": 20_000, "solver_states": 500, "exact_states": 500, "repeats": 1,
         "ppopt_timeout": 60.0, "ppopt_eval": 200, "c_seconds": 0.5, "build_samples": 200,
         "osqp_budget": 10.0, "state_budget_s": float("inf")}
MIN_STATES = 10_000
SEED = 20261216  # of the uniform states (the same array for every method)
QUICK_PROBLEMS = ("seed", "double_integrator", "double_integrator_state")

THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}


# --------------------------------------------------------------------------
# machine, processes
# --------------------------------------------------------------------------

def machine_info():
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    blas = "unknown"
    try:
        cfg = np.__config__.CONFIG["Build Dependencies"]["blas"]
        blas = f"{cfg.get('name')} {cfg.get('version')}"
    except Exception:  # numpy's build config layout varies between versions
        pass
    cc = shutil.which("gcc") or shutil.which("cc")
    ccv = (subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines() or ["?"])[0] \
        if cc else "none"
    versions = {}
    for mod in ("daqp", "osqp", "ppopt"):
        try:
            from importlib.metadata import version

            versions[mod] = version(mod)
        except Exception:  # not installed
            versions[mod] = None
    return {"cpu": cpu, "logical_cores": os.cpu_count(), "usable_cores": usable,
            "python": platform.python_version(), "numpy": np.__version__, "blas": blas, "cc": ccv,
            "versions": versions, "kernel": kernel_status()}


def uptime():
    """``uptime``'s line (load averages over 1, 5, 15 min), or the load averages alone."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return f"load average {loadavg()}"


def loadavg():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return [float("nan")] * 3


def sub_env():
    env = dict(os.environ)
    env.update(THREAD_ENV)
    return env


def lurie_cmd():
    exe = Path(sys.executable).with_name("lurie-cert")
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from lurie_cert.cli import main; sys.exit(main())"]


class Pinning:
    """Optional pinning of single-core measurements to one CPU."""

    def __init__(self, cpu):
        self.cpu = cpu
        self._saved = None

    def prefix(self):
        if self.cpu is None or not shutil.which("taskset"):
            return []
        return ["taskset", "-c", str(self.cpu)]

    def __enter__(self):
        if self.cpu is not None and hasattr(os, "sched_setaffinity"):
            self._saved = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {self.cpu})
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            os.sched_setaffinity(0, self._saved)
            self._saved = None


def best_of(fn, repeats):
    best, out = np.inf, None
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def box_arg(lo, hi):
    return ",".join(f"{a:.17g}:{b:.17g}" for a, b in zip(lo, hi))


# --------------------------------------------------------------------------
# 1. build
# --------------------------------------------------------------------------

def code_key(path, samples):
    """What a build depends on: the library's source, the problem file, the options."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted((ROOT / "lurie_cert").rglob("*")):
        if f.suffix in (".py", ".c", ".h") and f.is_file():
            h.update(f.relative_to(ROOT).as_posix().encode())
            h.update(f.read_bytes())
    h.update(Path(path).read_bytes())
    h.update(repr((TOL, samples)).encode())
    return h.hexdigest()[:16]


@contextlib.contextmanager
def cache_lock(path):
    """Hold ``path`` (a lock file with this pid) while filling a cache entry; wait while another live run holds it.

    A build-only run can then fill ``--build-dir`` while a timed run starts: the timed run waits for an
    entry being made instead of making it twice.
    """
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            try:
                pid = int(Path(path).read_text() or "0")
                os.kill(pid, 0)
            except (ValueError, ProcessLookupError, FileNotFoundError):
                Path(path).unlink(missing_ok=True)  # left by a run that died
                continue
            except PermissionError:
                pass
            time.sleep(2)
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        yield
    finally:
        Path(path).unlink(missing_ok=True)


def build_cached(path, meta, net_path, samples, build_dir):
    """``build``, or its earlier result from ``build_dir`` if the same code built the same problem."""
    if build_dir is None:
        return build(path, meta, net_path, samples)
    build_dir.mkdir(parents=True, exist_ok=True)
    with cache_lock(build_dir / f"{meta['name']}.lock"):
        return _build_cached(path, meta, net_path, samples, build_dir)


def _build_cached(path, meta, net_path, samples, build_dir):
    key = code_key(path, samples)
    side, net = build_dir / f"{meta['name']}.build.json", build_dir / f"{meta['name']}.npz"
    if side.exists():
        old = json.loads(side.read_text())
        if old.get("key") == key and (not old["build"]["ok"] or net.exists()):
            if old["build"]["ok"]:
                shutil.copyfile(net, net_path)
            return {**old["build"], "reused": key}
    b = build(path, meta, net_path, samples)
    if b["ok"]:
        shutil.copyfile(net_path, net)
    side.write_text(json.dumps({"key": key, "build": b}, default=str))
    return b


def build(path, meta, net_path, samples):
    cmd = lurie_cmd() + ["build", str(path), "--tol", repr(TOL),
                         f"--state-box={box_arg(meta['state_box_lo'], meta['state_box_hi'])}",
                         "--out", str(net_path), "--json"]
    if samples is not None:
        cmd += ["--samples", str(samples)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=sub_env())
    elapsed = time.perf_counter() - t
    try:
        data = json.loads(proc.stdout)
    except json.JSONDecodeError:
        data = {}
    if proc.returncode != 0 or not net_path.exists():
        reason = data.get("reason") or (proc.stderr.strip().splitlines() or ["no reason given"])[-1]
        return {"ok": False, "code": proc.returncode, "reason": reason, "seconds": elapsed, "json": data}
    return {"ok": True, "code": 0, "seconds": elapsed, "json": data,
            "command": " ".join(["lurie-cert"] + cmd[len(lurie_cmd()):])}


# --------------------------------------------------------------------------
# 2. the network: whole command, kernel, start-up
# --------------------------------------------------------------------------

class CommandFailed(RuntimeError):
    """The evaluate command crashed or refused: recorded in the report, not fatal to the run."""


def _describe(code):
    if code < 0:
        import signal

        try:
            return f"killed by signal {-code} ({signal.Signals(-code).name})"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit {code}"


def whole_command(net_path, x_path, u_path, *, repeats, fallback, pin):
    cmd = lurie_cmd() + ["evaluate", str(net_path), "--states", str(x_path), "--output", str(u_path),
                         "--threads", "1", "--json"]
    if fallback:
        cmd += ["--fallback", "exact"]
    best, data, cpu = np.inf, None, np.inf
    for rep in range(max(1, repeats)):
        if rep and best > 15:  # a pass of more than 15 s is its own average: one is enough
            break
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        proc = subprocess.run(pin.prefix() + cmd, capture_output=True, text=True, env=sub_env())
        el = time.perf_counter() - t
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode not in (0, 1):
            last = (proc.stderr.strip().splitlines() or [""])[-1][:200]
            raise CommandFailed(f"{_describe(proc.returncode)}{': ' + last if last else ''}")
        best = min(best, el)
        # CPU time (user + sys) of the child: what the command cost the machine, whatever else ran
        cpu = min(cpu, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
        data = json.loads(proc.stdout)
    data["_cpu_s"] = cpu
    shown = ["lurie-cert"] + cmd[len(lurie_cmd()):]
    return best, data, " ".join(pin.prefix() + shown)


_STARTUP = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
t1 = time.perf_counter()
from lurie_cert.cli import main
from lurie_cert.commands import evaluate, evaluate_network
t2 = time.perf_counter()
from lurie_cert.io import load_states, save_array
from lurie_cert.netfile import load_network
from lurie_cert.fasteval import evaluate_batch
t3 = time.perf_counter()
b = load_network(sys.argv[1])
t4 = time.perf_counter()
X = load_states(sys.argv[2], b.n)
r = evaluate_batch(b, X, threads=1)
save_array(sys.argv[3], r.U)
t5 = time.perf_counter()
heavy = sorted(m for m in ("scipy", "cvxpy", "clarabel", "scs", "control", "matplotlib")
               if m in sys.modules)
print(json.dumps({"numpy": t1 - t0, "cli": t2 - t1, "evaluate_path": t3 - t2, "load_network": t4 - t3,
                  "evaluate_one": t5 - t4, "heavy_after_phases": heavy}))
"""


def startup(net_path, x1_path, u1_path, *, repeats, fallback, pin, X):
    """The whole command on 1 state (best of repeats), and where its time goes.

    If one state crashes the command (a bug to report, not to hide), the
    crash is recorded and the start-up is measured on the smallest batch
    that runs, labelled so.
    """
    crash, states = None, 1
    for k in (1, 2, 4, 8, 16):
        np.save(x1_path, X[:k])
        try:
            t, data, _ = whole_command(net_path, x1_path, u1_path, repeats=repeats, fallback=fallback, pin=pin)
            states = k
            break
        except CommandFailed as exc:
            crash = crash or {"states": k, "error": str(exc)}
            crash["largest_failing"] = k
    else:
        return {"error": crash["error"], "crash": crash}
    bare, _ = best_of(lambda: subprocess.run(pin.prefix() + [sys.executable, "-c", "pass"], env=sub_env()),
                      repeats)
    phases = None
    for _ in range(max(1, repeats)):
        proc = subprocess.run(pin.prefix() + [sys.executable, "-c", _STARTUP, str(net_path), str(x1_path),
                                              str(u1_path)], capture_output=True, text=True, env=sub_env())
        if proc.returncode:
            phases = {"error": proc.stderr.strip().splitlines()[-1:]}
            break
        cur = json.loads(proc.stdout)
        total = sum(v for k, v in cur.items() if k != "heavy_after_phases")
        if phases is None or total < phases["_total"]:
            phases = {**cur, "_total": total}
    # modules imported by the real command (python -X importtime on the command itself)
    cmd = [sys.executable, "-X", "importtime", "-c", "import sys; from lurie_cert.cli import main; "
           "sys.exit(main(sys.argv[1:]))", "evaluate", str(net_path), "--states", str(x1_path), "--output",
           str(u1_path), "--threads", "1", "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=sub_env())
    top = set()
    for line in proc.stderr.splitlines():
        if "|" in line and not line.startswith("import time: self"):
            name = line.rsplit("|", 1)[1].strip()
            top.add(name.split(".")[0])
    heavy = sorted(top & {"scipy", "cvxpy", "clarabel", "scs", "control", "matplotlib", "numba"})
    return {"seconds": t, "states": states, "python_bare": bare, "phases": phases, "heavy_imports": heavy,
            "json": data, "crash": crash}


def states_for(built, X, N, cfg, *, pin, log, name):
    """The count of states to run: N, or the largest power of ten (>= MIN_STATES) whose kernel pass fits the budget.

    The estimate is the kernel on 1 thread over the first 2e4 states (or N).
    """
    budget = cfg.get("state_budget_s", float("inf"))
    if not np.isfinite(budget):
        return N
    k = min(N, 20_000)
    evaluate_batch(built, X[: min(1000, k)], threads=1)  # load the compiled kernel first
    with pin:
        t = time.perf_counter()
        evaluate_batch(built, X[:k], threads=1)
        per = (time.perf_counter() - t) / k
    if per * N <= budget:
        return N
    count = N
    while count > MIN_STATES and per * count > budget:
        count //= 10
    count = max(count, min(N, MIN_STATES))
    log(f"[{name}] kernel {per * 1e6:.3g} µs/state: {count} states instead of {N} (budget {budget:.0f} s a pass)")
    return count


def layer_cost(built, X, *, pin, seconds=3.0):
    """Per state, the time of one layer: the kernel at fixed depth without polish, divided by the depth.

    Beside the early-exit kernel time, ``layers_mean * layer_us`` is the time its layers take; the rest
    is the polish (active-set solves, cache look-ups, KKT checks) and per-state overhead.
    """
    with pin:
        k = min(200, X.shape[0])
        t = time.perf_counter()
        evaluate_batch(built, X[:k], threads=1, early_exit=False)
        per = (time.perf_counter() - t) / k
        k = int(np.clip(seconds / max(per, 1e-9), k, min(50_000, X.shape[0])))
        t, _ = best_of(lambda: evaluate_batch(built, X[:k], threads=1, early_exit=False), 2)
    return t / k / max(1, built.depth) * 1e6, k


def kernel_times(built, X, *, repeats, pin):
    """In-process kernel, 1 thread (optionally pinned) and all usable cores; repeats shrink if slow."""
    evaluate_batch(built, X[: min(1000, X.shape[0])], threads=1)  # load the compiled kernel first
    t1, cpu1, res = np.inf, np.inf, None
    with pin:
        for rep in range(max(1, repeats)):
            if rep and t1 >= 15:
                break
            c, t = time.process_time(), time.perf_counter()
            out = evaluate_batch(built, X, threads=1)
            t, c = time.perf_counter() - t, time.process_time() - c
            res = res or out
            # CPU time of this process over the pass (the kernel's thread included): the wall clock less
            # the time it waited for a core on a loaded machine
            t1, cpu1 = min(t1, t), min(cpu1, c)
    reps = repeats if t1 < 15 else 1
    tall, _ = best_of(lambda: evaluate_batch(built, X, threads=None), reps)
    return t1, tall, res, cpu1


# --------------------------------------------------------------------------
# 3. the QP solvers: DAQP, OSQP
# --------------------------------------------------------------------------

def solver_form(qp):
    """The QP in the two-sided form solvers want, ``lb <= u <= ub``, ``lo(x) <= A u <= hi(x)``.

    Rows of G that are ±(unit vector) with a constant right-hand side become
    simple bounds on one variable (DAQP's and OSQP's cheapest constraints);
    every other row that depends on u is paired with its negation, if any, into
    one two-sided row.  Rows that do not depend on u decide feasibility only
    and are dropped (the states are feasible; the exact solve checks it).
    """
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    nu, n = qp.nu, qp.n
    lb, ub = np.full(nu, -np.inf), np.full(nu, np.inf)
    general = []
    for i in qp.network_rows:
        g = G[i]
        nz = np.flatnonzero(np.abs(g) > 0)
        if nz.size == 1 and not np.any(S[i]):
            j, c = nz[0], g[nz[0]]
            if c > 0:
                ub[j] = min(ub[j], w[i] / c)
            else:
                lb[j] = max(lb[j], w[i] / c)
        else:
            general.append(i)
    used, A, Lx, l0, Ux, u0 = set(), [], [], [], [], []
    scale = max(1.0, np.abs(G).max(initial=0.0))
    for k, i in enumerate(general):
        if i in used:
            continue
        used.add(i)
        partner = next((j for j in general[k + 1:] if j not in used
                        and np.allclose(G[j], -G[i], rtol=0, atol=1e-12 * scale)), None)
        A.append(G[i])
        Ux.append(S[i])
        u0.append(w[i])
        if partner is None:
            Lx.append(np.zeros(n))
            l0.append(-np.inf)
        else:
            used.add(partner)
            Lx.append(-S[partner])
            l0.append(-w[partner])
    k = len(A)
    return {"lb": lb, "ub": ub, "A": np.array(A).reshape(k, nu), "Lx": np.array(Lx).reshape(k, n),
            "l0": np.array(l0, dtype=float), "Ux": np.array(Ux).reshape(k, n), "u0": np.array(u0, dtype=float),
            "simple_only": k == 0}


def daqp_times(qp, form, X, exact_u, *, pin, repeats=1):
    """DAQP: its own solve/setup timers and the Python call; cold, and warm started two ways.

    *cold*: a new ``daqp.solve`` per state, no start.  *warm, previous state*:
    ``dual_start`` = the multipliers of the previous state of the list (what a
    controller carries from one sampling instant to the next; the states here
    are independent draws, so the start is an unrelated state's active set).
    *warm, own active set*: ``dual_start`` = this state's optimal multipliers
    from the cold pass, DAQP's best case (a perfect active-set predictor).
    """
    try:
        import daqp
    except ImportError as exc:
        return {"error": f"DAQP is not installed ({exc}); pip install -e '.[bench]'"}
    from ctypes import c_int

    H2 = np.ascontiguousarray(2 * np.asarray(qp.H))
    Fx2 = X @ (2 * np.asarray(qp.F)).T
    A = np.ascontiguousarray(form["A"])
    k = A.shape[0]
    fin = lambda v: np.clip(v, -DAQP_INF, DAQP_INF)  # noqa: E731
    bu = np.hstack([np.broadcast_to(fin(form["ub"]), (X.shape[0], qp.nu)), fin(X @ form["Ux"].T + form["u0"])])
    bl = np.hstack([np.broadcast_to(fin(form["lb"]), (X.shape[0], qp.nu)), fin(X @ form["Lx"].T + form["l0"])])
    bu, bl = np.ascontiguousarray(bu), np.ascontiguousarray(bl)
    sense = np.zeros(qp.nu + k, dtype=c_int)
    m, count = qp.m, X.shape[0]
    lams = [None] * count

    def run(start):
        """One pass over the states; ``start(i)`` is the dual start of state i (None: cold)."""
        U = np.empty((count, m))
        solve_t, setup_t = np.empty(count), np.empty(count)
        flags, iters = np.empty(count, dtype=int), np.empty(count, dtype=int)
        t = time.perf_counter()
        for i in range(count):
            d0 = start(i)
            if d0 is None:
                xs, _, flag, info = daqp.solve(H2, Fx2[i], A, bu[i], bl[i], sense)
            else:
                xs, _, flag, info = daqp.solve(H2, Fx2[i], A, bu[i], bl[i], sense, dual_start=d0)
            U[i] = xs[:m]
            solve_t[i], setup_t[i] = info["solve_time"], info["setup_time"]
            flags[i], iters[i] = flag, info["iterations"]
            lams[i] = info["lam"]
        wall = time.perf_counter() - t
        return {"wall": wall, "solve": solve_t, "setup": setup_t, "flags": flags, "iters": iters, "U": U}

    def best(start, passes):
        runs = [run(start)]
        while len(runs) < passes and runs[-1]["wall"] < 10:  # a pass of 10 s is its own average
            runs.append(run(start))
        r = min(runs, key=lambda z: z["solve"].mean())
        ne = min(exact_u.shape[0], count)
        # a solve that took more than 10x the median and 50 µs more waited for a core (a time slice of a
        # loaded machine is milliseconds): the mean without them is what an idle machine would show
        med = np.median(r["solve"])
        quiet = r["solve"] <= max(10 * med, med + 50e-6)
        return {"solve_us": float(r["solve"].mean() * 1e6),
                "solve_us_quiet": float(r["solve"][quiet].mean() * 1e6),
                "preempted": float(1 - quiet.mean()),
                "solve_us_median": float(min(np.median(z["solve"]) for z in runs) * 1e6),
                "setup_us": float(min(z["setup"].mean() for z in runs) * 1e6),
                "python_us": float(min(z["wall"] for z in runs) / count * 1e6),
                "iterations_mean": float(r["iters"].mean()), "not_optimal": int(np.count_nonzero(r["flags"] != 1)),
                "err": float(np.abs(r["U"][:ne] - exact_u[:ne]).max())}

    with pin:
        cold = best(lambda i: None, repeats)  # passes over the same states; each solve cold
        own = [np.array(v) for v in lams]  # the optimal multipliers of the last cold pass
        warm_passes = repeats if cold["python_us"] * count < 3e6 else 1  # long passes: one of each warm start
        warm_prev = best(lambda i: lams[i - 1] if i else None, warm_passes)
        warm_own = best(lambda i: own[i], warm_passes)
    out = {"states": int(count), "passes": max(1, repeats), **cold,
           "warm_prev": warm_prev, "warm_own": warm_own,
           "warm_prev_us": warm_prev["solve_us"], "warm_own_us": warm_own["solve_us"],
           "form": "simple bounds only (A empty)" if k == 0 else
           f"simple bounds on the {qp.nu} inputs + {k} two-sided general rows"}
    return out


def osqp_times(qp, form, X, exact_u, *, pin, repeats=1, budget_s=np.inf):
    """OSQP: one setup, then update + solve per state, warm started, eps 1e-8; its own timers."""
    try:
        import osqp
        import scipy.sparse as sp
    except ImportError as exc:
        return {"error": f"OSQP is not installed ({exc})"}
    nu, m = qp.nu, qp.m
    P = sp.csc_matrix(np.triu(2 * np.asarray(qp.H)))
    A = sp.csc_matrix(np.vstack([np.eye(nu), form["A"]]))
    Fx2 = X @ (2 * np.asarray(qp.F)).T
    L = np.hstack([np.broadcast_to(form["lb"], (X.shape[0], nu)), X @ form["Lx"].T + form["l0"]])
    Uu = np.hstack([np.broadcast_to(form["ub"], (X.shape[0], nu)), X @ form["Ux"].T + form["u0"]])
    solver = osqp.OSQP()
    solver.setup(P, Fx2[0], A, L[0], Uu[0], verbose=False, eps_abs=OSQP_EPS, eps_rel=OSQP_EPS,
                 max_iter=200000, polishing=False, warm_starting=True)
    state_dependent = not form["simple_only"]
    U = np.empty((X.shape[0], m))
    own = np.empty(X.shape[0])
    status = np.empty(X.shape[0], dtype=int)
    iters = np.empty(X.shape[0], dtype=int)
    best_own, best_wall = np.inf, np.inf
    count = X.shape[0]
    with pin:
        for rep in range(max(1, repeats)):  # passes over the same states, warm start carried along
            t = time.perf_counter()
            for i in range(count):
                if rep == 0 and i and time.perf_counter() - t > budget_s:
                    count = i  # OSQP at eps 1e-8 can take 1e5 iterations a state: keep the run bounded
                    break
                if state_dependent:
                    solver.update(q=Fx2[i], l=L[i], u=Uu[i])
                else:
                    solver.update(q=Fx2[i])
                r = solver.solve()
                U[i] = r.x[:m]
                info = r.info
                own[i] = info.solve_time + info.update_time + info.polish_time
                status[i] = info.status_val
                iters[i] = info.iter
            best_wall = min(best_wall, time.perf_counter() - t)
            best_own = min(best_own, own[:count].mean())
    ne = min(exact_u.shape[0], count)
    return {"states": int(count), "passes": max(1, repeats), "own_us": float(best_own * 1e6),
            "python_us": float(best_wall / count * 1e6), "budget_s": budget_s,
            "cut": count < X.shape[0],
            "iterations_mean": float(iters[:count].mean()),
            "not_solved": int(np.count_nonzero(status[:count] != 1)),
            "err": float(np.abs(U[:ne] - exact_u[:ne]).max())}


# --------------------------------------------------------------------------
# 4. explicit MPC (PPOPT)
# --------------------------------------------------------------------------

_PPOPT = r"""
import json, sys, time
import numpy as np
d = np.load(sys.argv[1])
t = time.perf_counter()
from ppopt.mpqp_program import MPQP_Program
from ppopt.mp_solvers.solve_mpqp import solve_mpqp, mpqp_algorithm
t_import = time.perf_counter() - t
# PPOPT: min 1/2 u'Q u + theta'H'u + c'u  s.t.  A u <= b + F theta,  A_t theta <= b_t.
# Ours: min u'Hu + 2(Fx)'u  s.t.  G u <= w + S_u x  (Q = 2H, H_ppopt = 2F).
t = time.perf_counter()
prog = MPQP_Program(d["G"], d["w"].reshape(-1, 1), np.zeros((d["H"].shape[0], 1)), 2 * d["F"], 2 * d["H"],
                    d["At"], d["bt"].reshape(-1, 1), d["S"])
sol = solve_mpqp(prog, getattr(mpqp_algorithm, sys.argv[3]))
offline = time.perf_counter() - t
regs = sol.critical_regions
m = int(d["m"])
X = d["X"]
t = time.perf_counter()
U = np.array([np.asarray(sol.evaluate(x.reshape(-1, 1))).ravel()[:m] for x in X])
per = (time.perf_counter() - t) / max(1, X.shape[0])
out = {"offline": offline, "import": t_import, "per": per, "U": U, "regions": len(regs)}
for i, r in enumerate(regs):
    out[f"LA{i}"] = np.asarray(r.A)[:m]
    out[f"Lb{i}"] = np.asarray(r.b).ravel()[:m]
    out[f"RE{i}"] = np.asarray(r.E)
    out[f"Rf{i}"] = np.asarray(r.f).ravel()
np.savez(sys.argv[2], **out)
"""


def ppopt_run(qp, meta, X_eval, X_locate, exact_eval, exact_locate, *, timeout, algorithm="graph", cache=None):
    if cache is None:
        return _ppopt_run(qp, meta, X_eval, X_locate, exact_eval, exact_locate, timeout=timeout, algorithm=algorithm)
    with cache_lock(f"{cache}.ppopt.lock"):
        return _ppopt_run(qp, meta, X_eval, X_locate, exact_eval, exact_locate, timeout=timeout,
                          algorithm=algorithm, cache=cache)


def _ppopt_run(qp, meta, X_eval, X_locate, exact_eval, exact_locate, *, timeout, algorithm="graph", cache=None):
    """Explicit MPC with PPOPT, offline and online, in a subprocess with a timeout.

    ``cache``: a path prefix (in ``--build-dir``) where the offline result (regions, or the timeout) is kept
    and reused while the problem, PPOPT's version, the timeout and the states are unchanged; the numpy
    point location is timed in every run.
    """
    try:
        import ppopt  # noqa: F401
    except ImportError as exc:
        return {"error": f"PPOPT is not installed ({exc}); `pip install ppopt`"}
    G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
    rows, srows = qp.network_rows, qp.state_only_rows
    n = qp.n
    lo, hi = np.asarray(meta["state_box_lo"]), np.asarray(meta["state_box_hi"])
    # the parameter set: the state box, and the rows that do not depend on u (-S x <= w)
    At = np.vstack([np.eye(n), -np.eye(n)] + ([-S[srows]] if srows.size else []))
    bt = np.concatenate([hi, -lo] + ([w[srows]] if srows.size else []))
    with tempfile.TemporaryDirectory() as tmp:
        inp, out, src = Path(tmp) / "in.npz", Path(tmp) / "out.npz", Path(tmp) / "run.py"
        np.savez(inp, G=G[rows], w=w[rows], S=S[rows], H=np.asarray(qp.H), F=np.asarray(qp.F), At=At, bt=bt,
                 m=qp.m, X=X_eval)
        side = None
        if cache is not None:
            import hashlib
            from importlib.metadata import version

            key = hashlib.sha256(inp.read_bytes() + repr((version("ppopt"), timeout, algorithm)).encode())
            key = key.hexdigest()[:16]
            side, out = Path(f"{cache}.ppopt.json"), Path(f"{cache}.ppopt.npz")
            old = json.loads(side.read_text()) if side.exists() else {}
            if old.get("key") != key or (not old.get("error") and not out.exists()):
                side.unlink(missing_ok=True)
                out.unlink(missing_ok=True)
                old = {}
        if side is not None and old:
            if old.get("error"):
                when = f"{old['when']}, load {old['load'][0]}" if old.get("when") else "an earlier run"
                return {**old["result"], "error": f"{old['result']['error']} ({when}; kept in --build-dir)",
                        "reused": True}
            wall, reused = old["wall"], True
        else:
            src.write_text(_PPOPT)
            t = time.perf_counter()
            try:
                proc = subprocess.run([sys.executable, str(src), str(inp), str(out), algorithm],
                                      capture_output=True, text=True, timeout=timeout, env=sub_env())
                wall = time.perf_counter() - t
                failed = None if proc.returncode == 0 else {"error": "PPOPT failed: " + (
                    proc.stderr.strip().splitlines()[-1][:200] if proc.stderr.strip() else "no message")}
            except subprocess.TimeoutExpired:
                failed = {"error": f"did not finish within {timeout:.0f} s", "timeout": True}
            if side is not None:
                side.write_text(json.dumps({"key": key, "error": failed is not None, "result": failed,
                                            "wall": None if failed else wall,
                                            "when": time.strftime("%Y-%m-%d %H:%M %Z"), "load": loadavg()}))
            if failed:
                return failed
            reused = False
        z = np.load(out)
        k = int(z["regions"])
        res = {"algorithm": algorithm, "offline_s": float(z["offline"]), "wall_s": wall, "regions": k,
               "reused": reused,
               "evaluate_us": float(z["per"]) * 1e6, "evaluate_states": int(X_eval.shape[0]),
               "evaluate_err": float(np.abs(z["U"] - exact_eval).max()) if k else float("nan")}
        regs = [(z[f"RE{i}"], z[f"Rf{i}"], z[f"LA{i}"], z[f"Lb{i}"]) for i in range(k)]
    res["bytes"] = int(sum(E.size + f.size + LA.size + Lb.size for E, f, LA, Lb in regs) * 8)

    def locate():
        # sequential search over the regions, vectorised over the batch of states
        U = np.full((X_locate.shape[0], qp.m), np.nan)
        todo = np.arange(X_locate.shape[0])
        for E, f, LA, Lb in regs:
            if todo.size == 0:
                break
            inside = np.all(X_locate[todo] @ E.T <= f + 1e-9, axis=1)
            hit = todo[inside]
            U[hit] = X_locate[hit] @ LA.T + Lb
            todo = todo[~inside]
        return U

    t, U = best_of(locate, 2)
    res["locate_us"] = t / X_locate.shape[0] * 1e6
    res["locate_states"] = int(X_locate.shape[0])
    ne = min(exact_locate.shape[0], X_locate.shape[0])
    res["locate_err"] = float(np.nanmax(np.abs(U[:ne] - exact_locate[:ne]))) if k else float("nan")
    res["unlocated"] = int(np.isnan(U).any(axis=1).sum())
    return res


# --------------------------------------------------------------------------
# 5. the C export
# --------------------------------------------------------------------------

C_DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "lurie_net.h"
int main(int argc, char **argv) {
    long n = atol(argv[2]), i, status[3] = {0, 0, 0}, layers = 0;
    int passes = atoi(argv[3]);
    double *x = malloc(sizeof(double) * n * LURIE_NET_N), u[LURIE_NET_M], acc = 0, best = 1e30, b;
    FILE *f = fopen(argv[1], "rb");
    if (!f || fread(x, sizeof(double), n * LURIE_NET_N, f) != (size_t)(n * LURIE_NET_N)) return 1;
    fclose(f);
    for (int rep = 0; rep < passes; rep++) {
        struct timespec t0, t1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (i = 0; i < n; i++) { lurie_net_control(x + i * LURIE_NET_N, u); acc += u[0]; }
        clock_gettime(CLOCK_MONOTONIC, &t1);
        double el = (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
        if (el < best) best = el;
    }
    for (i = 0; i < n; i++) {
        int s = lurie_net_evaluate(x + i * LURIE_NET_N, u, &b);
        if (s >= 0 && s < 3) status[s]++;
        layers += lurie_net_layers();
    }
    printf("%.6g %ld %ld %ld %.6g %.17g\n", best / n * 1e9, status[0], status[1], status[2],
           (double)layers / n, acc);
    return 0;
}
"""


C_BIG = 16 * 2**20  # bytes of C source above which only the default variant is compiled


def c_export_times(built, X, *, per_state_s, budget_s, pin):
    """Per-call time of the C export from a C driver: early exit at -O2 and -O3 -march=native, fixed depth."""
    from lurie_cert.export import export_c

    cc = shutil.which("gcc") or shutil.which("cc")
    if not cc:
        return {"error": "no C compiler"}
    # the scalar export is a few times slower than the SIMD kernel: size the run for ~budget_s
    k = int(np.clip(budget_s / max(4 * per_state_s, 1e-8), 200, min(20000, X.shape[0])))
    out = {"states": k}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        export_c(built, tmp)
        (tmp / "drv.c").write_text(C_DRIVER)
        X[:k].astype(np.float64).tofile(tmp / "x.bin")
        out["source_bytes"] = (tmp / "lurie_net.c").stat().st_size
        fixed_k = max(20, min(k, int(budget_s / max(per_state_s * built.depth / 2, 1e-8))))
        variants = (("early exit, -O2", ["-O2", "-std=c99"], k, 3),
                    ("early exit, -O3 -march=native", ["-O3", "-march=native", "-std=c99"], k, 3),
                    (f"fixed depth {built.depth}, no polish, -O2", ["-O2", "-std=c99", "-DLURIE_NET_EARLY_EXIT=0"],
                     fixed_k, 1))
        big = out["source_bytes"] > C_BIG
        for label, flags, count, passes in variants:
            if big and label != variants[0][0]:
                # a cache of thousands of active sets is tens of MB of C literals: one compile takes
                # minutes, so only the default build is timed
                out[label] = {"skipped": f"not compiled: {out['source_bytes'] / 2**20:.0f} MiB of source"}
                continue
            exe = tmp / "drv"
            t = time.perf_counter()
            try:
                subprocess.run([cc, *flags, "-I", str(tmp), str(tmp / "lurie_net.c"), str(tmp / "drv.c"),
                                "-o", str(exe), "-lm"], check=True, capture_output=True, timeout=600)
            except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
                out[label] = {"error": f"compile failed: {str(exc)[:200]}"}
                continue
            compile_s = time.perf_counter() - t
            r = subprocess.run(pin.prefix() + [str(exe), str(tmp / "x.bin"), str(count), str(passes)],
                               capture_output=True, text=True, check=True).stdout.split()
            out[label] = {"ns": float(r[0]), "certified": int(r[1]), "polished": int(r[2]),
                          "uncertified": int(r[3]), "layers_mean": float(r[4]), "states": count,
                          "compile_s": compile_s}
    return out


# --------------------------------------------------------------------------
# one problem
# --------------------------------------------------------------------------

def bench_problem(path, cfg, work, *, pin, skip_ppopt, ppopt_skip_reason, log, c_export=True):
    """Everything for one suite problem; the peers run even where the network does not build yet."""
    problem, meta = load_suite_problem(path)
    name = meta["name"]
    qp = as_qp(problem)
    row = {"name": name, "kind": meta["kind"], "source": meta["source"], "n": problem.n, "m": problem.m,
           "N": problem.N, "nu": qp.nu, "rows": int(qp.network_rows.size),
           "box": (np.asarray(meta["state_box_lo"]).tolist(), np.asarray(meta["state_box_hi"]).tolist()),
           "load_start": loadavg()}
    d = work / name
    d.mkdir(parents=True, exist_ok=True)
    net_path = d / "net.npz"
    log(f"[{name}] build")
    b = build_cached(path, meta, net_path, cfg["build_samples"], cfg.get("build_dir"))
    row["build"] = b
    row["status"] = "built" if b["ok"] else "no build"
    N = cfg["states"] if meta["kind"] == "input-bounded" else cfg["states_constrained"]
    row["states"] = N
    ns = min(cfg["solver_states"], N)
    ne = min(cfg["exact_states"], N)
    kl = min(100_000, N)  # states for the explicit-MPC point location
    # the first rows of one uniform draw: the same states for every method (a smaller draw with the
    # same seed gives the same first rows, so problems that do not build need not draw all N)
    lo, hi = np.asarray(meta["state_box_lo"]), np.asarray(meta["state_box_hi"])
    X = np.random.default_rng(SEED).uniform(lo, hi, size=(N if b["ok"] else max(ns, ne, kl), problem.n))

    log(f"[{name}] exact MPC on {ne} states")
    ex = solve_exact(qp, X[:ne])
    feasible = np.asarray(ex.feasible)
    exact_u = np.asarray(ex.u)[:, : qp.m]
    row["infeasible"] = int(np.count_nonzero(~feasible))
    row["exact_states"] = ne

    if b["ok"]:
        N = states_for(load_network(net_path), X, N, cfg, pin=pin, log=log, name=name)
        X = X[:N]  # the first rows: still the same states for every method
        row["states"] = N
        row["states_asked"] = cfg["states"] if meta["kind"] == "input-bounded" else cfg["states_constrained"]
        _bench_network(row, net_path, X, exact_u, feasible, cfg, d, pin=pin, log=log)

    form = solver_form(qp)
    log(f"[{name}] DAQP on {ns} states")
    row["daqp"] = daqp_times(qp, form, X[:ns], exact_u, pin=pin, repeats=cfg["repeats"])
    if b["ok"] and "solve_us" in row["daqp"]:
        # the kernel on DAQP's own states, right after it: a ratio that load drift within the run moves less
        built = load_network(net_path)
        evaluate_batch(built, X[: min(1000, ns)], threads=1)
        with pin:
            t, _ = best_of(lambda: evaluate_batch(built, X[:ns], threads=1), max(3, cfg["repeats"]))
        row["kernel_paired_us"] = t / ns * 1e6
    log(f"[{name}] OSQP on {ns} states")
    row["osqp"] = osqp_times(qp, form, X[:ns], exact_u, pin=pin, repeats=cfg["repeats"],
                             budget_s=cfg["osqp_budget"])

    reason = skip_ppopt or ppopt_skip_reason(name, qp)
    if reason:
        row["ppopt"] = {"error": reason, "skipped": True}
    else:
        log(f"[{name}] PPOPT (timeout {cfg['ppopt_timeout']:.0f} s)")
        k = min(cfg["ppopt_eval"], ne)
        bd = cfg.get("build_dir")
        row["ppopt"] = ppopt_run(qp, meta, X[:k], X[:kl], exact_u[:k], exact_u, timeout=cfg["ppopt_timeout"],
                                 cache=None if bd is None else bd / name)

    if b["ok"]:
        if not c_export:
            row["c_export"] = {"error": "skipped (--no-c-export)"}
        else:
            log(f"[{name}] C export")
            try:
                row["c_export"] = c_export_times(load_network(net_path), X, per_state_s=row["kernel_1t_us"] * 1e-6,
                                                 budget_s=cfg["c_seconds"], pin=pin)
            except Exception as exc:  # one figure among many: report its failure, do not stop the run
                row["c_export"] = {"error": f"{type(exc).__name__}: {str(exc)[:200]}"}
    row["load_end"] = loadavg()
    return row


def _bench_network(row, net_path, X, exact_u, feasible, cfg, d, *, pin, log):
    """The network's figures: kernel, whole command, start-up, soundness against the exact MPC."""
    name, N, ne = row["name"], X.shape[0], exact_u.shape[0]
    built = load_network(net_path)
    row["units"] = int(built.net.n_units)
    row["claim"] = built.claim
    row["depth"] = int(built.depth)
    row["polish"] = built.polish.to_json()
    row["cached_sets"] = 0 if built.cache is None else int(built.cache.n_sets)
    row["gain_zero"] = not bool(np.any(built.gain))
    x_path, u_path = d / "x.npy", d / "u.npy"
    np.save(x_path, X)
    fallback = not built.certified  # measured networks: every state certified at run time, or solved
    row["fallback"] = fallback

    log(f"[{name}] kernel in-process on {N} states")
    t1, tall, res, cpu1 = kernel_times(built, X, repeats=cfg["repeats"], pin=pin)
    row["kernel_1t_us"] = t1 / N * 1e6
    row["kernel_1t_cpu_us"] = cpu1 / N * 1e6
    row["kernel_all_us"] = tall / N * 1e6
    row["usable_cores"] = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    row["layers_mean"] = float(res.layers.mean())
    row["layers_max"] = int(res.layers.max())
    row["solves_mean"] = float(res.solves.mean())
    row["polished"] = float(res.polished.mean())
    first = int(built.polish.first)
    pol_all = res.polished
    # polished at the first polish layer with one solve: the cached region (or the first active-set
    # step) certified at the first try
    row["first_exit"] = (float(np.mean((res.layers[pol_all] == first) & (res.solves[pol_all] == 1)))
                         if pol_all.any() else None)
    row["solves_max"] = int(res.solves.max())
    row["uncertified"] = int(np.count_nonzero(res.uncertified(built.tol)))
    row["outside"] = int(np.count_nonzero(~res.inside))
    row["backend"] = res.backend
    err = np.abs(res.U[:ne] - exact_u).max(axis=1)
    ok = feasible
    cert = ok & (res.bound[:ne] <= built.tol)  # an uncertified state reports no bound (inf): not an error claim
    row["err_max"] = float(err[cert].max()) if cert.any() else None
    row["err_max_uncertified"] = float(err[ok & ~cert].max()) if (ok & ~cert).any() else None
    finite = res.bound[np.isfinite(res.bound)]
    row["bound_max"] = float(finite.max()) if finite.size else None
    row["unsound"] = int(np.count_nonzero(err[ok] > res.bound[:ne][ok]))
    pol = res.polished[:ne] & ok
    rel = err / np.maximum(1.0, np.abs(exact_u).max(axis=1))
    row["polished_rel_err_max"] = float(rel[pol].max()) if pol.any() else None
    U_kernel = res.U
    del res
    log(f"[{name}] cost of one layer (fixed depth, no polish)")
    row["layer_us"], row["layer_states"] = layer_cost(built, X, pin=pin)
    if built.cache is not None:
        # the same kernel without the active-set cache, on a subset: what the cache saves
        import dataclasses

        k = int(np.clip(3.0 / max(5 * row["kernel_1t_us"] * 1e-6, 1e-9), 1000, min(20_000, N)))
        with pin:
            t, r0 = best_of(lambda: evaluate_batch(dataclasses.replace(built, cache=None), X[:k], threads=1), 1)
        row["nocache"] = {"states": k, "us": t / k * 1e6, "layers_mean": float(r0.layers.mean()),
                          "solves_mean": float(r0.solves.mean()), "polished": float(r0.polished.mean())}

    log(f"[{name}] whole command on {N} states")
    try:
        tw, wj, wcmd = whole_command(net_path, x_path, u_path, repeats=cfg["repeats"], fallback=fallback, pin=pin)
        row["whole_s"] = tw
        row["whole_us"] = tw / N * 1e6
        row["whole_json"] = wj
        row["whole_cmd"] = wcmd
        Uc = np.load(u_path)
        row["whole_vs_kernel"] = float(np.abs(Uc - U_kernel).max()) if not fallback else None
        e = np.abs(Uc[:ne] - exact_u).max(axis=1)
        row["whole_err_max"] = float(e[feasible].max()) if feasible.any() else None
        del Uc
    except CommandFailed as exc:
        row["whole_us"] = None
        row["whole_error"] = str(exc)
        row["whole_json"] = {}
    log(f"[{name}] start-up")
    row["startup"] = startup(net_path, d / "x1.npy", d / "u1.npy", repeats=cfg["repeats"], fallback=fallback,
                             pin=pin, X=X)


# --------------------------------------------------------------------------
# what a miss is made of
# --------------------------------------------------------------------------

def target_of(name):
    return TARGET.get(name, TARGET_DEFAULT)


def ratio(r, key="whole_us"):
    """Time ratio network / DAQP's C solve (cold), per state: below 1 the network is faster."""
    d = r.get("daqp", {})
    if "solve_us" not in d or not r.get(key):
        return None
    return r[key] / d["solve_us"]


def missed(r):
    q, tgt = ratio(r), target_of(r["name"])
    return r["kind"] == "input-bounded" and q is not None and q > tgt


def explain(r):
    """Why the whole command misses its target against DAQP's C solve (generated from the measured figures)."""
    N = r["states"]
    d = r["daqp"]["solve_us"]
    tgt = target_of(r["name"])
    lines = []
    if r.get("whole_us") is None:
        return f"the whole command failed on {_n(N)} states ({r.get('whole_error')})."
    q = ratio(r)
    lines.append(f"whole command / DAQP = {q:.2f} against a target of at most {tgt:g}: missed by a factor "
                 f"{q / tgt:.2f} ({r['whole_us']:.3g} µs/state against DAQP's {d:.3g} µs, on {_n(N)} states"
                 f"{'' if N >= 1_000_000 else ', not 1e6: see the state counts'}).")
    st = r.get("startup", {})
    fixed_us = st["seconds"] / N * 1e6 if "seconds" in st else None
    if fixed_us is not None:
        lines.append(f"Of the {r['whole_us']:.3g} µs, the command's fixed start-up ({st['seconds']:.2f} s on one "
                     f"state) is {fixed_us:.3g} µs/state at {_n(N)} states; the kernel alone takes "
                     f"{r['kernel_1t_us']:.3g} µs/state (kernel / DAQP = {ratio(r, 'kernel_1t_us'):.2f}).")
    p = r["units"]
    layer_part = r["layers_mean"] * r["layer_us"] if r.get("layer_us") else None
    lines.append(f"The kernel runs {r['layers_mean']:.2f} layers per state on average (max {r['layers_max']}, "
                 f"{'certified depth' if r['claim'] == 'certified' else 'measured cap'} {r['depth']}) of {p} units, "
                 f"{r['solves_mean']:.2f} active-set solves per state (polish first at layer "
                 f"{r['polish']['first']}, then every {r['polish']['every']}; {r['cached_sets']} cached active sets), "
                 f"{100 * r['polished']:.1f}% of the states polished"
                 + (f", {100 * r['first_exit']:.1f}% of them done at the first polish layer" if r.get("first_exit")
                    is not None else "") + ".")
    if layer_part is not None:
        rest = r["kernel_1t_us"] - layer_part
        share = layer_part / r["kernel_1t_us"]
        lines.append(f"One layer costs {r['layer_us']:.3g} µs/state (fixed depth, no polish), so the layers take "
                     f"about {layer_part:.3g} µs/state ({100 * share:.0f}% of the kernel) and the polish "
                     f"(solves, cache look-up, KKT checks) and per-state overhead the other "
                     f"{max(rest, 0):.3g} µs: {'the layers dominate' if share >= 0.5 else 'the polish dominates'}.")
    if fixed_us is not None and r["kernel_1t_us"] <= tgt * d:
        lines.append("The kernel alone meets the target: what misses is the command's fixed start-up and I/O.")
    else:
        lines.append(f"The kernel alone misses too: it takes {ratio(r, 'kernel_1t_us') / tgt:.2f} times the allowed "
                     f"time; DAQP needs {r['daqp']['iterations_mean']:.2f} active-set iterations per state on "
                     f"{r['nu']} variables.")
    return " ".join(lines)


# --------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------

METHODS = (("whole command (1 thread)", "whole_us", "tab:green"),
           ("kernel, 1 thread", "kernel_1t_us", "yellowgreen"),
           ("kernel, all cores", "kernel_all_us", "darkseagreen"),
           ("DAQP C solve (own timer), cold", ("daqp", "solve_us"), "tab:blue"),
           ("DAQP C solve, warm (own active set)", ("daqp", "warm_own_us"), "cornflowerblue"),
           ("DAQP Python call", ("daqp", "python_us"), "lightsteelblue"),
           ("OSQP (own timer, eps 1e-8)", ("osqp", "own_us"), "tab:orange"),
           ("explicit MPC (PPOPT, numpy search)", ("ppopt", "locate_us"), "tab:purple"))


def _get(r, key):
    if isinstance(key, tuple):
        v = r.get(key[0], {})
        return v.get(key[1]) if isinstance(v, dict) else None
    return r.get(key)


MARKERS = "o^sDvPX*"


def fig_speed(path, rows):
    """One row per problem, one marker per method, µs per state on a log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    built = [r for r in rows if r["status"] == "built"]
    if not built:
        return False
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(built) + 2.6))
    y = np.arange(len(built))
    vals = []
    for j, (label, key, color) in enumerate(METHODS):
        ys, vs = [], []
        for i, r in enumerate(built):
            v = _get(r, key)
            if v is not None and np.isfinite(v):
                ys.append(i)
                vs.append(v)
        vals += vs
        ax.scatter(vs, ys, marker=MARKERS[j % len(MARKERS)], s=42, color=color, label=label, zorder=3,
                   edgecolors="k", linewidths=0.4)
    for yi in y:
        ax.axhline(yi, color="0.9", lw=0.6, zorder=1)
    ax.set_yticks(y)
    ax.set_yticklabels([f"{r['name']} ({r['units']} units, {_n(r['states'])} states)" for r in built], fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("µs per state (log scale; same states, same run; 1 core unless 'all cores')")
    ax.set_title("First control move: time per state across the suite", fontsize=9, pad=58)
    ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3, frameon=False)
    if vals:
        ax.set_xlim(min(vals) / 2, max(vals) * 2)
    ax.grid(axis="x", which="major", color="0.85", lw=0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return True


def fig_ratio(path, rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    built = [r for r in rows if r["status"] == "built" and "solve_us" in r.get("daqp", {})]
    if not built:
        return False
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(built) + 2.2))
    y = np.arange(len(built))
    whole = [ratio(r) or np.nan for r in built]
    kern = [ratio(r, "kernel_1t_us") or np.nan for r in built]
    ax.barh(y - 0.18, whole, height=0.34, color="tab:green", label="whole command (start-up included)")
    ax.barh(y + 0.18, kern, height=0.34, color="yellowgreen", label="kernel, 1 thread")
    for yi, r in zip(y, built):
        if r["kind"] == "input-bounded":
            ax.plot([target_of(r["name"])] * 2, [yi - 0.42, yi + 0.42], color="k", lw=1.5)
    for yi, v in zip(y, whole):
        if np.isfinite(v):
            ax.text(v * 1.08, yi - 0.18, f"{v:.2g}", va="center", fontsize=7)
        else:
            ax.text(0.6, yi - 0.18, "whole command failed", va="center", fontsize=7, color="red")
    for yi, v in zip(y, kern):
        if np.isfinite(v):
            ax.text(v * 1.08, yi + 0.18, f"{v:.2g}", va="center", fontsize=7)
    ax.set_yticks(y)
    ax.set_yticklabels([f"{r['name']} ({_n(r['states'])} states)" + ("" if r["kind"] == "input-bounded"
                                                                      else "\nstate-constrained")
                        for r in built], fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.axvline(1, color="gray", lw=0.6, ls=":")
    ax.set_xlabel("network time / DAQP C solve time per state (< 1: the network is faster)\n"
                  "black: issue 14's target (input-bounded problems)", fontsize=8)
    ax.set_title("Time against DAQP's own solve timer (cold, simple bounds), 1 core each, same states",
                 fontsize=9, pad=24)
    ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2, frameon=False)
    vals = [v for v in whole + kern if np.isfinite(v)] + [0.2, 1.0]
    ax.set_xlim(min(vals) / 3, max(vals) * 5)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return True


def fig_work(path, rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    built = [r for r in rows if r["status"] == "built"]
    if not built:
        return False
    fig, ax = plt.subplots(figsize=(8.5, 0.5 * len(built) + 2.0))
    y = np.arange(len(built))
    ax.barh(y, [r["depth"] for r in built], color="lightgray",
            label="certified depth (a priori, worst case) / measured cap (no certificate)")
    ax.barh(y, [r["layers_max"] for r in built], height=0.5, color="tab:green", label="layers used, max")
    ax.plot([r["layers_mean"] for r in built], y, "k|", ms=14, mew=2, label="layers used, mean")
    for yi, r in zip(y, built):
        ax.text(r["depth"] * 1.1, yi, f"{'depth' if r['claim'] == 'certified' else 'measured cap'} {r['depth']}, "
                f"max {r['layers_max']}, mean {r['layers_mean']:.2f}; "
                f"{100 * r['polished']:.1f}% polished", va="center", fontsize=7)
    ax.set_yticks(y)
    ax.set_yticklabels([f"{r['name']} ({r['units']} units)" for r in built], fontsize=8)
    for bar, r in zip(ax.patches[: len(built)], built):
        if r["claim"] != "certified":
            bar.set_hatch("//")
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlim(0.7, max(r["depth"] for r in built) * 800)
    ax.set_xlabel("layers (log scale)")
    ax.set_title("Work per state: certified depth against layers used (verified polish, active-set cache)",
                 fontsize=9, pad=24)
    ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return True


# --------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------

def _n(count):
    """A count of states as people write it: 1e6, 2e4, 500."""
    count = int(count)
    if count < 1000:
        return str(count)
    mant, exp = f"{count:.0e}".split("e")
    return f"{mant}e{int(exp)}" if float(f"{count:.0e}") == count else f"{count:,}".replace(",", " ")


def _f(v, fmt=".3g", none="-"):
    if v is None:
        return none
    if isinstance(v, float) and not np.isfinite(v):
        return none
    return format(v, fmt)


def _ppopt_cell(p):
    if "error" not in p:
        return f"{p['locate_us']:.3g} µs"
    if p.get("timeout"):
        return "timeout"
    if p.get("skipped") or p["error"].startswith("skipped"):
        return "not run"
    if "not installed" in p["error"]:
        return "not installed"
    return "failed"


def failures(rows):
    """Everything that went wrong in the run, one line each."""
    out = []
    for r in rows:
        name = r["name"]
        if r["infeasible"]:
            out.append(f"`{name}`: {r['infeasible']} sampled states are infeasible for the exact MPC")
        for solver, key in (("daqp", "not_optimal"), ("osqp", "not_solved")):
            v = r.get(solver, {})
            if "error" in v:
                out.append(f"`{name}`: {solver.upper()}: {v['error']}")
            elif v.get(key):
                out.append(f"`{name}`: {solver.upper()} did not report optimal on {v[key]} states")
        p = r.get("ppopt", {})
        if "error" in p and not (p.get("timeout") or p.get("skipped") or "not installed" in p["error"]):
            out.append(f"`{name}`: PPOPT: {p['error']}")
        if r["status"] != "built":
            continue
        if r.get("whole_us") is None:
            out.append(f"`{name}`: the whole command failed on {r.get('whole_error')}")
        st = r["startup"]
        if st.get("crash"):
            c = st["crash"]
            out.append(f"`{name}`: `lurie-cert evaluate NET.npz` on {c['states']} state(s) ("
                       f"and every batch up to {c['largest_failing']}): {c['error']}; larger batches run")
        if r["unsound"]:
            out.append(f"`{name}`: **{r['unsound']} states with a reported bound below their actual error**")
        if r["polished_rel_err_max"] is not None and r["polished_rel_err_max"] > 1e-9:
            out.append(f"`{name}`: a polished state is off by {r['polished_rel_err_max']:.2g} relative (> 1e-9)")
        c = r.get("c_export", {})
        if "error" in c and not c["error"].startswith("skipped"):
            out.append(f"`{name}`: C export: {c['error']}")
        for k, v in c.items():
            if isinstance(v, dict) and "error" in v:
                out.append(f"`{name}`: C export, {k}: {v['error']}")
    return out


def headline(L, rows, cfg, args, started, finished):
    """The issue's comparison first: per problem, whole command and kernel over DAQP's C solve, 1 core each."""
    built = [r for r in rows if r["status"] == "built" and "solve_us" in r.get("daqp", {})]
    L.append("## Headline: the network against DAQP's own C solve time, 1 core each, same states, same run\n")
    L.append("Time ratios per state, **network / DAQP C solve** (below 1: the network is faster). *whole command*: "
             "`lurie-cert evaluate NET.npz --states X.npy --output U.npy --threads 1 --json` as a subprocess, "
             "start-up included; *kernel*: `evaluate_batch(built, X, threads=1)` in-process; *DAQP*: its own "
             "timer `info[\"solve_time\"]` (setup excluded), simple-bound form on input-bounded problems, cold "
             "(no start), on the first " + _n(cfg["solver_states"]) + " of the same states; *DAQP warm*: "
             "`dual_start` = the previous state's multipliers, and = the state's own optimal multipliers "
             "(DAQP's best case: a perfect active-set guess); *on DAQP's states right after it*: the kernel "
             "timed again on DAQP's states just after DAQP (best of 3), so that a change of the machine's load "
             "between the two moves the ratio less (a short pass is also likelier to fall in a quiet moment, "
             "so it favours the kernel; the 1e6-state pass favours DAQP, whose passes are short). *CPU*: the "
             "process's CPU time per state over the same pass (the wall clock less the waits for a core); "
             "ratios use the wall clock, as DAQP's timer does. *kernel CPU / DAQP without preempted solves*: the "
             "same comparison with the waits for a core taken out of both (DAQP's solves longer than 10x its "
             "median and 50 µs more dropped from its mean): what a quiet machine would show; in brackets the "
             "same over DAQP's median solve time, which no wait moves (but a median is below a mean). 1 core each: every process is single-threaded "
             "(`--threads 1` / `threads=1`; BLAS limited to 1 thread by threadpoolctl in this process and "
             "OPENBLAS/OMP/MKL_NUM_THREADS=1 in every subprocess; DAQP and OSQP are single-threaded)"
             + (f", and pinned to CPU {args.pin} with `taskset -c {args.pin}` / `sched_setaffinity`."
                if args.pin is not None else "; not pinned to a CPU (`--pin CPU` does), so the OS may move a "
                "process between the 2 cores, never run it on both.")
             + f" Machine load (`uptime`) at the start: `{started['uptime']}`; at the end: "
               f"`{finished['uptime']}`.\n")
    L.append("| problem | kind | states | whole command | kernel, 1 thread | DAQP C solve, cold | DAQP warm: "
             "previous state / own active set | **whole / DAQP** | **kernel / DAQP** | kernel / DAQP, on DAQP's "
             "states right after it | kernel CPU / DAQP without preempted solves (/ DAQP median) | kernel / DAQP warm (own set) | "
             "target whole / DAQP | verdict |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in built:
        d = r["daqp"]
        q, qk = ratio(r), ratio(r, "kernel_1t_us")
        wo = d.get("warm_own", {}).get("solve_us")
        wp = d.get("warm_prev", {}).get("solve_us")
        tgt = target_of(r["name"]) if r["kind"] == "input-bounded" else None
        if tgt is None:
            verdict = "no target (state-constrained)"
        elif q is None:
            verdict = "**whole command failed**"
        elif q <= tgt:
            verdict = f"met ({tgt / q:.2f}x margin)"
        else:
            verdict = f"**missed by {q / tgt:.2f}x**"
        asked = r.get("states_asked", r["states"])
        states = _n(r["states"]) + ("" if r["states"] >= asked else f" (of {_n(asked)}: time budget)")
        w = r.get("whole_json") or {}
        whole = (f"{r['whole_us']:.3g} µs (CPU {w['_cpu_s'] / r['whole_s'] * r['whole_us']:.3g})"
                 if r.get("whole_us") and "_cpu_s" in w else "failed")
        kcpu = f" (CPU {r['kernel_1t_cpu_us']:.3g})" if r.get("kernel_1t_cpu_us") else ""
        L.append(f"| {r['name']} | {r['kind']} | {states} | {whole} | {r['kernel_1t_us']:.3g} µs{kcpu} | "
                 f"{d['solve_us']:.3g} µs | {_f(wp)} / {_f(wo)} µs | **{_f(q, '.2f')}** | **{_f(qk, '.2f')}** | "
                 f"{_f(ratio(r, 'kernel_paired_us'), '.2f')} | "
                 f"{_f(r['kernel_1t_cpu_us'] / d['solve_us_quiet'] if d.get('solve_us_quiet') and r.get('kernel_1t_cpu_us') else None, '.2f')} "
                 f"({_f(r['kernel_1t_cpu_us'] / d['solve_us_median'] if d.get('solve_us_median') and r.get('kernel_1t_cpu_us') else None, '.2f')}) | "
                 f"{_f(r['kernel_1t_us'] / wo if wo else None, '.2f')} | "
                 f"{'<= ' + format(tgt, 'g') if tgt else '-'} | {verdict} |")
    L.append("")
    small = [r for r in built if r["states"] < r.get("states_asked", r["states"])]
    if small:
        L.append(f"States: the issue asks for 1e6 per input-bounded problem. A problem whose 1-thread kernel "
                 f"would take more than {cfg['state_budget_s']:.0f} s per pass on that count (estimated on 2e4 "
                 f"states) ran on the largest power of ten that fits, at least {_n(MIN_STATES)}: "
                 + ", ".join(f"`{r['name']}` {_n(r['states'])}" for r in small)
                 + ". On fewer states the command's fixed start-up weighs more per state: the kernel ratio is "
                   "the one that does not depend on the count. `--state-budget inf` runs every problem on its "
                   "full count.\n")
    ib = [r for r in built if r["kind"] == "input-bounded"]
    miss = [r for r in ib if missed(r)]
    if ib:
        L.append("### Where the target is missed, by how much and why\n")
        if not miss:
            L.append("Met on every input-bounded problem run here.\n")
        for r in miss:
            L.append(f"- **{r['name']}**: {explain(r)}")
        if miss:
            L.append("")
    L.append("What the kernel's time is made of, per problem (all measured in this run, 1 thread):\n")
    L.append("| problem | units | layers mean / max | one layer | layers' share of the kernel | solves per state "
             "(mean / max) | polished | polished at the first try | cached sets | kernel without the cache "
             "(layers, solves) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for r in built:
        lu = r.get("layer_us")
        share = _f(100 * r["layers_mean"] * lu / r["kernel_1t_us"], ".0f") + "%" if lu else "-"
        nc = r.get("nocache")
        ncs = (f"{nc['us']:.3g} µs ({nc['layers_mean']:.2f}, {nc['solves_mean']:.2f}; {_n(nc['states'])} states)"
               if nc else "no cache")
        L.append(f"| {r['name']} | {r['units']} | {r['layers_mean']:.2f} / {r['layers_max']} | {_f(lu)} µs | "
                 f"{share} | {r['solves_mean']:.2f} / {r.get('solves_max', '-')} | {100 * r['polished']:.2f}% | "
                 f"{_f(100 * r['first_exit'] if r.get('first_exit') is not None else None, '.1f')}% | "
                 f"{r['cached_sets']} | {ncs} |")
    L.append("")
    L.append("*one layer*: the kernel at fixed depth without polish on a subset, per state and layer; *layers' "
             "share*: layers mean x one layer / kernel time (the rest is the polish: cache look-up, active-set "
             "solves, KKT certificate, and per-state overhead); *polished at the first try*: of the polished "
             "states, those certified at the first polish layer with one solve (the cached region or the first "
             "active-set step).\n")


def write_report(out_dir, rows, mach, cfg, args, started, finished, figs, cmdline):
    N = cfg["states"]
    L = []
    L.append("# Benchmarks: the certified network across the suite, against DAQP, OSQP and explicit MPC\n")
    if cfg.get("_runs"):
        L.append("Generated by " + " and ".join(
            f"`{x['cmdline']}` ({', '.join(x['problems'])}; {x['minutes']:.1f} min)" for x in cfg["_runs"])
            + f", rendered together with `--render` (do not edit by hand); started {started['time']}. "
            "The SDP cost of certificates is in [bench_sdp.md](bench_sdp.md).\n")
    else:
        L.append(f"Generated by `{cmdline}` (do not edit by hand); "
                 f"started {started['time']}, took {(finished['t'] - started['t']) / 60:.1f} min. "
                 "The SDP cost of certificates is in [bench_sdp.md](bench_sdp.md).\n")
    missing = sorted(set(suite_paths_stems()) - {r["name"] for r in rows})
    if missing:
        L.append(f"**Not in this report**: {', '.join(f'`{m}`' for m in missing)} (not run here; see the "
                 "command line above).\n")
    headline(L, rows, cfg, args, started, finished)
    L.append("## Machine\n")
    L.append(f"- CPU: {mach['cpu']}; {mach['logical_cores']} logical cores, {mach['usable_cores']} usable by this "
             f"process. **Shared machine**: load average (1, 5, 15 min) {started['load']} at the start and "
             f"{finished['load']} at the end; per problem in the detail table. Times are minima over repeats, "
             f"but a loaded machine slows every method in the same run alike only on average.")
    L.append(f"- Python {mach['python']}, numpy {mach['numpy']}, BLAS {mach['blas']}; C compiler: {mach['cc']}; "
             + ", ".join(f"{k} {v or 'not installed'}" for k, v in mach["versions"].items()) + ".")
    ks = mach["kernel"]
    L.append(f"- lurie-cert C kernel: {'compiled (' + str(ks.get('path')) + ')' if ks.get('available') else 'unavailable: ' + str(ks.get('reason'))}.")
    L.append("- BLAS threads limited to 1 (threadpoolctl in this process; OPENBLAS_NUM_THREADS = OMP_NUM_THREADS "
             "= MKL_NUM_THREADS = 1 in every subprocess). "
             + (f"Single-core measurements pinned to CPU {args.pin} (`taskset -c {args.pin}`, "
                f"`sched_setaffinity`)." if args.pin is not None else
                "Not pinned to a CPU (`--pin CPU` does it; on a shared machine a pinned process "
                "cannot move away from a busy core)."))
    L.append("")
    L.append("## What each figure includes\n")
    L.append(f"- **whole command**: `lurie-cert evaluate NET.npz --states X.npy --output U.npy --threads 1 --json` "
             f"on {_n(N)} states per input-bounded problem ({_n(cfg['states_constrained'])} per state-constrained "
             f"one: issue 8 asks for 1e4, and their networks are slower; fewer where the headline says), wall clock "
             f"of the subprocess, best of {max(1, cfg['repeats'])} (1 where a pass takes over 15 s): Python start-up, "
             "imports (numpy and the package), loading the network file and re-verifying its certificate in "
             "numpy (LMI at the stored rate, depth bound, cache laws re-derived), reading X.npy, the kernel on 1 "
             "thread, writing U.npy and the JSON line. State-constrained (\"measured\") networks add "
             "`--fallback exact`, so that every state has a certified answer.")
    L.append("- **kernel**: `lurie_cert.fasteval.evaluate_batch(built, X, threads=1)` in-process on the same states "
             "(and `threads=None`: all usable cores), the network already loaded; early exit, verified polish "
             "and the active-set cache as in the file.")
    L.append(f"- **start-up**: the whole command on 1 state (best of {max(1, cfg['repeats'])}).")
    L.append(f"- **DAQP C solve**: DAQP's own timer `info[\"solve_time\"]`, averaged over the first "
             f"{_n(cfg['solver_states'])} of the same states (best of {max(1, cfg['repeats'])} pass(es), as for the "
             "network), cold: `daqp.solve(2H, 2Fx, A, bupper, blower, sense)`, a new workspace per state. Input-bounded problems in the simple-bound form (A empty: the bounds "
             "are DAQP's simple bounds on the variables); state-constrained ones with the input bounds as simple "
             "bounds and the state rows as two-sided general rows. `solve_time` excludes DAQP's setup "
             "(`setup_time`, the factorisation of H, reported apart): a C deployment factorises once. "
             "**DAQP warm** (headline): the same call with `dual_start` = the previous state's multipliers "
             "(the states are independent draws, so this is an unrelated state's active set), and with "
             "`dual_start` = the state's own optimal multipliers from the cold pass (a perfect guess). "
             "**DAQP Python call**: the wall clock of the `daqp.solve` loop per state (setup, solve, the "
             "call's overhead).")
    L.append(f"- **OSQP**: one `setup`, then `update(q=...)` (and `l`, `u` where the bounds depend on the state) "
             f"and `solve()` per state, warm started from the previous state, eps_abs = eps_rel = {OSQP_EPS:g}, "
             "no polishing (it printed per call and did not improve the error here), its own timers "
             "(`solve_time + update_time + polish_time`); same subset and passes as DAQP, except that its "
             f"first pass stops after {cfg['osqp_budget']:.0f} s (the states it reached are given in the table).")
    L.append("- Every time is wall clock (DAQP's and OSQP's timers are too), so on a loaded machine each "
             "includes the time the process waited for a core; a pass over many states averages that out, "
             "a best of several passes keeps the least disturbed one. The detail table adds the whole command's "
             "CPU time (user + sys of the child) and DAQP's median per state, which the load hardly moves.")
    L.append("- **explicit MPC**: PPOPT (`solve_mpqp`, graph algorithm) over the state box, in a subprocess with "
             f"a timeout of {cfg['ppopt_timeout']:.0f} s; online, the sequential search over its regions "
             "vectorised in numpy over a batch of states (per state), and PPOPT's own `evaluate` (per call).")
    L.append(f"- **error**: max |u0 - u0*|_inf against the exact MPC (`lurie_cert.exact.solve_exact`, active set "
             f"verified) on the first {_n(cfg['exact_states'])} states; **unsound**: states whose reported bound "
             "is below their actual error (must be 0).")
    L.append("")

    built = [r for r in rows if r["status"] == "built"]
    L.append(f"## Every method per state (the headline's state counts; solvers on the first "
             f"{_n(cfg['solver_states'])})\n")
    L.append("| problem | kind | whole command | kernel, 1 thread | kernel, all cores | DAQP C solve | "
             "DAQP Python call | OSQP, eps 1e-8 | explicit MPC | whole command / DAQP C | target |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        d, o, p = r["daqp"], r["osqp"], r["ppopt"]
        cut = f", {o['states']} states" if o.get("cut") else ""
        peers = (f"{_f(d.get('solve_us'))} µs (median {_f(d.get('solve_us_median'))}) | {_f(d.get('python_us'))} µs | {_f(o.get('own_us'))} µs "
                 f"(error {_f(o.get('err'), '.1g')}{cut}) | {_ppopt_cell(p)}")
        if r["status"] != "built":
            L.append(f"| {r['name']} | {r['kind']} | does not build yet | - | - | {peers} | - | - |")
            continue
        q = ratio(r)
        tgt = target_of(r["name"]) if r["kind"] == "input-bounded" else None
        met = "" if tgt is None or q is None else (" (met)" if q <= tgt else " (**missed**)")
        whole = (f"{r['whole_us']:.3g} µs" if r.get("whole_us") is not None
                 else f"failed: {r.get('whole_error', '?')[:60]}")
        L.append(f"| {r['name']} | {r['kind']} | {whole} | {r['kernel_1t_us']:.3g} µs | "
                 f"{r['kernel_all_us']:.3g} µs ({r['usable_cores']}) | {peers} | **{_f(q, '.2f')}** | "
                 f"{'<= ' + format(tgt, 'g') + met if tgt else '-'} |")
    L.append("")
    if any(r["status"] != "built" for r in rows):
        L.append("Problems that do not build yet (the reason `lurie-cert build` gave; they are benchmarked "
                 "as soon as the build succeeds):\n")
        for r in rows:
            if r["status"] != "built":
                reason = r["build"]["reason"]
                L.append(f"- `{r['name']}` ({r['kind']}): exit {r['build']['code']}: {reason[:400]}"
                         f"{'...' if len(reason) > 400 else ''}")
        L.append("")
    for name, ok in figs.items():
        if ok:
            L.append(f"![{name}](figures/{name}.png)\n")

    L.append("## The network's work and soundness\n")
    L.append("| problem | units | claim | certified depth / measured cap | layers mean / max | solves per state | "
             "polished | cached sets | uncertified | max error, certified states | max finite bound | unsound | "
             "polished rel. error max | "
             "whole command max error | build (offline) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in built:
        depth = str(r["depth"]) if r["claim"] == "certified" else f"cap {r['depth']} (measured)"
        L.append(f"| {r['name']} | {r['units']} | {r['claim']} | {depth} | {r['layers_mean']:.2f} / "
                 f"{r['layers_max']} | {r['solves_mean']:.2f} | {100 * r['polished']:.2f}% | {r['cached_sets']} | "
                 f"{r['uncertified']} of {_n(r['states'])} | {_f(r['err_max'], '.2g')} | {_f(r['bound_max'], '.2g')} | "
                 f"**{r['unsound']}** of {_n(r['exact_states'])} | {_f(r['polished_rel_err_max'], '.2g')} | "
                 f"{_f(r.get('whole_err_max'), '.2g')}{' (fallback exact)' if r['fallback'] else ''} | "
                 f"{r['build']['seconds']:.0f} s |")
    L.append("")
    L.append("*layers, solves, polished, uncertified*: on all the states, from the in-process kernel without "
             "fallback (the whole command's JSON gives the same layers and polished fraction, listed in the "
             "detail table). *max error, max finite bound, unsound*: the kernel's output and reported bound on "
             "the exact subset; an uncertified state's bound is above the tolerance (inf where the polish "
             "found nothing), which it reports, so its error is not in the max error (issue 8's table has it). *whole command max error*: the command's U.npy on the exact subset (with "
             "`--fallback exact` for measured networks: uncertified states solved exactly). "
             "*certified depth / measured cap*: a certified network never runs past its a priori depth, "
             "inside which its bound holds over the box; a measured network (no convergence certificate can "
             "exist: state constraints, DESIGN-NOTES §2) stops at a cap met on the build's samples, and "
             "each of its answers is certified at run time or counted as uncertified. "
             "*polished rel. error*: |u0 - u0*|_inf / max(1, |u0*|_inf) over the polished states of the exact "
             "subset (issue 14: at most 1e-9). *build*: wall clock of `lurie-cert build` "
             + ("with `--samples " + str(cfg["build_samples"]) + "`" if cfg["build_samples"] else
                "with its default 2000 samples")
             + ("; networks built earlier by the same library source (`--build-dir`, key "
                + ", ".join(sorted({r["build"]["reused"] for r in built if r["build"].get("reused")}))
                + ") are reused, with their original build time" if any(r["build"].get("reused") for r in built)
                else "") + ".\n")

    sc = [r for r in built if r["kind"] == "state-constrained"]
    L.append("## Targets (issue 8, state-constrained problems)\n")
    L.append(f"On random feasible states of the box: at least 99% certified at tol 1e-6 within the cap, no state "
             f"with a reported bound below its actual error, and with `--fallback exact` every state correct to "
             f"1e-9 (here on the exact subset of {_n(cfg['exact_states'])} states).\n")
    if not sc:
        L.append("No state-constrained problem built in this run.\n")
    else:
        L.append("| problem | certified within the cap | unsound | max error of the uncertified states (network "
                 "output at the cap) | whole command (fallback exact) max error | verdict |")
        L.append("|---|---|---|---|---|---|")
        for r in sc:
            share = 1 - r["uncertified"] / r["states"]
            we = r.get("whole_err_max")
            ok = share >= 0.99 and r["unsound"] == 0 and we is not None and we <= 1e-9
            L.append(f"| {r['name']} | {100 * share:.3f}% ({r['uncertified']} of {_n(r['states'])} uncertified) | "
                     f"{r['unsound']} | {_f(r.get('err_max_uncertified'), '.2g')} | {_f(we, '.2g')} | "
                     f"{'met' if ok else '**missed**'} |")
        L.append("")

    L.append("## Start-up\n")
    L.append("The whole command on one state (target: at most 0.3 s). *phases* are timed inside one Python process "
             "that runs the same steps as the command: importing numpy, the CLI and the evaluate path, "
             "`load_network` (reading the file, re-deriving the network and re-verifying its certificate), and "
             "evaluating and writing one state. *bare Python*: `python -c pass`.\n")
    L.append("| problem | whole command, 1 state | bare Python | numpy | CLI + commands | evaluate path | "
             "load_network (re-verify) | evaluate + write 1 state | heavy modules imported |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for r in built:
        s = r["startup"]
        if "error" in s:
            L.append(f"| {r['name']} | failed on every batch up to 16 states: {s['error']} | | | | | | | |")
            continue
        ph = s["phases"] or {}
        what = f"**{s['seconds']:.3f} s**" + ("" if s["states"] == 1 else
                                              f" ({s['states']} states: 1 state {s['crash']['error']})")
        if "error" in ph:
            L.append(f"| {r['name']} | {what} | {s['python_bare']:.3f} s | phases failed: "
                     f"{ph['error']} | | | | | |")
            continue
        L.append(f"| {r['name']} | {what} | {s['python_bare']:.3f} s | {ph['numpy']:.3f} s | "
                 f"{ph['cli']:.3f} s | {ph['evaluate_path']:.3f} s | {ph['load_network']:.3f} s | "
                 f"{ph['evaluate_one']:.3f} s | {', '.join(s['heavy_imports']) or 'none'} |")
    L.append("")

    L.append("## Explicit MPC (PPOPT)\n")
    L.append("| problem | outcome | offline | regions | storage | per state, numpy search | PPOPT `evaluate` | "
             "error (search / evaluate) | network: kernel, 1 thread |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p = r["ppopt"]
        kern = f"{r['kernel_1t_us']:.3g} µs" if r["status"] == "built" else "does not build yet"
        if "error" in p:
            L.append(f"| {r['name']} | {p['error']} | | | | | | | {kern} |")
            continue
        L.append(f"| {r['name']} | solved ({p['algorithm']}) | {p['offline_s']:.1f} s | {p['regions']} | "
                 f"{p['bytes'] / 1024:.0f} KiB | {p['locate_us']:.3g} µs ({_n(p['locate_states'])} states; "
                 f"{p['unlocated']} in no region) | {p['evaluate_us']:.3g} µs ({p['evaluate_states']} states) | "
                 f"{p['locate_err']:.2g} / {p['evaluate_err']:.2g} | {kern} |")
    L.append("")
    L.append("PPOPT's LPs and QPs run in gurobipy (its default; pip's gurobipy carries a size-limited licence). "
             "Its `evaluate` is a Python loop over the regions; the numpy search is the same sequential "
             "search, vectorised over the batch, and is the fairer online figure for Python.\n")

    L.append("## C export (one call per state)\n")
    L.append("`lurie-cert export NET.npz --format c` (`lurie_cert.export.export_c`), called once per state "
             "from a C driver over the first states of the same set, min of 3 passes (fixed depth: 1 pass). "
             "The status counts come from `lurie_net_evaluate` on the same states.\n")
    L.append("| problem | states | early exit, -O2 | early exit, -O3 -march=native | fixed depth, no polish, -O2 | "
             "certified / polished / uncertified | source |")
    L.append("|---|---|---|---|---|---|---|")
    for r in built:
        c = r["c_export"]
        if "error" in c:
            L.append(f"| {r['name']} | {c['error']} | | | | | |")
            continue
        keys = [k for k in c if isinstance(c[k], dict)]

        def cell(k):
            v = c.get(k, {})
            if "ns" in v:
                return f"{v['ns'] / 1000:.3g} µs (compile {v['compile_s']:.0f} s)"
            return v.get("error") or v.get("skipped") or "?"

        e = c.get(keys[0], {})
        counts = (f"{e['certified']} / {e['polished']} / {e['uncertified']}" if "ns" in e else "-")
        fixed = cell(keys[2]) + (f" ({c[keys[2]]['states']} states)" if "ns" in c[keys[2]] else "")
        size = c["source_bytes"]
        size = f"{size / 2**20:.1f} MiB" if size >= 2**20 else f"{size / 1024:.0f} KiB"
        L.append(f"| {r['name']} | {c['states']} | {cell(keys[0])} | {cell(keys[1])} | {fixed} | {counts} | "
                 f"{size} |")
    L.append("")
    L.append("One state per call is scalar code; the batch kernel runs several states side by side in SIMD "
             "lanes, which is most of the gap between the two.\n")

    fails = failures(rows)
    L.append("## Failures met in this run\n")
    if fails:
        L.append("Listed so that the figures above are read with them:\n")
        L.extend(f"- {f}" for f in fails)
    else:
        L.append("None: every command ran, every solver reported optimal, every bound held.")
    L.append("")

    L.append("## Detail\n")
    L.append("| problem | load avg at start / end | whole command: wall, CPU per state | DAQP: median solve, setup, "
             "iterations, not optimal, error | OSQP: iterations, not solved, error | whole command JSON: layers "
             "mean / max, polished, uncertified, fallback | build chose |")
    L.append("|---|---|---|---|---|---|---|")
    for r in rows:
        d, o, w = r["daqp"], r["osqp"], r.get("whole_json", {})
        ch = r["build"]["json"].get("chosen", {})
        dc = ("; ".join([f"{_f(d.get('solve_us_median'))} µs", f"{_f(d.get('setup_us'))} µs", f"{_f(d.get('iterations_mean'), '.2f')}",
                         f"{d.get('not_optimal')}", f"{_f(d.get('err'), '.2g')}", d.get("form", "")])
              if "error" not in d else d["error"])
        oc = ("; ".join([f"{_f(o.get('iterations_mean'), '.1f')}", f"{o.get('not_solved')}",
                         f"{_f(o.get('err'), '.2g')}"]) if "error" not in o else o["error"])
        if w:
            wc = (f"{w['layers_mean']:.2f} / {w['layers_max']}, {100 * w['polished']:.2f}%, {w['uncertified']}, "
                  f"{w['fallback_exact']}")
        else:
            wc = "does not build yet" if r["status"] != "built" else f"failed: {r.get('whole_error')}"
        bc = (f"{r['build']['json'].get('scaling')} scaling, gain {ch.get('gain')}, {ch.get('schedule')}"
              if r["status"] == "built" else "-")
        cpu = (f"{r['whole_us']:.3g} µs, {w['_cpu_s'] / r['whole_s'] * r['whole_us']:.3g} µs"
               if w and r.get("whole_s") else "-")
        L.append(f"| {r['name']} | {r['load_start']} / {r['load_end']} | {cpu} | {dc} | {oc} | {wc} | {bc} |")
    L.append("")
    L.append("Commands run (per problem, in a temporary directory):\n")
    for r in [r for r in built if r.get("whole_cmd")][:1]:
        L.append(f"    {r['build']['command']}\n    {r['whole_cmd']}\n")
    L.append("The states: uniform in the problem's `[meta]` box (`examples/suite/*.toml`), seed 20261216, the "
             "same array for every method (solvers and the exact check take its first rows).\n")
    (out_dir / "benchmarks.md").write_text("\n".join(L) + "\n")


# --------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------

def main(argv=None):
    ap = argparse.ArgumentParser(description="Benchmark the suite's networks against DAQP, OSQP and PPOPT.")
    ap.add_argument("--quick", action="store_true",
                    help=f"small sizes and the problems {', '.join(QUICK_PROBLEMS)} (a smoke run)")
    ap.add_argument("--problems", help="comma-separated suite names (default: all; with --quick: a few)")
    ap.add_argument("--states-count", type=int, help="states per input-bounded problem (default 1e6; --quick 2e4)")
    ap.add_argument("--states-count-constrained", type=int,
                    help="states per state-constrained problem (default 1e5; --quick 2e4)")
    ap.add_argument("--solver-states", type=int, help="states for DAQP and OSQP (default 2e4)")
    ap.add_argument("--exact-states", type=int, help="states for the exact check (default 1e4)")
    ap.add_argument("--repeats", type=int, help="repeats of each timing (default 3; --quick 1)")
    ap.add_argument("--ppopt-timeout", type=float, help="seconds per PPOPT run (default 600)")
    ap.add_argument("--state-budget", type=float, metavar="SECONDS",
                    help="a problem whose 1-thread kernel pass would exceed this runs on fewer states, a power of "
                         "ten >= 1e4 (default 40; inf: never)")
    ap.add_argument("--osqp-budget", type=float, metavar="SECONDS",
                    help="OSQP's first pass stops after this (default 15)")
    ap.add_argument("--no-ppopt", action="store_true", help="skip explicit MPC")
    ap.add_argument("--ppopt-all", action="store_true",
                    help="run PPOPT even where a smaller problem of the same system (A, B) timed out")
    ap.add_argument("--no-c-export", action="store_true", help="skip the C export timing")
    ap.add_argument("--build-dir", type=Path,
                    help="keep the built networks here and reuse them while the library source, the problem "
                         "file and the options are unchanged (the build time reported is the original one)")
    ap.add_argument("--build-only", action="store_true", help="build (into --build-dir) and stop")
    ap.add_argument("--pin", type=int, metavar="CPU", help="pin single-core measurements to this CPU")
    ap.add_argument("--out", type=Path, default=ROOT / "reports",
                    help="directory for benchmarks.md and figures/ (default: reports/)")
    ap.add_argument("--render", type=Path, metavar="JSON", nargs="+",
                    help="only rewrite benchmarks.md and the figures (in --out) from a run's benchmarks.json "
                         "(several: their problems together, in suite order, each row from the run that measured it)")
    args = ap.parse_args(argv)
    if args.render is not None:
        runs = [_load_run(f, args) for f in args.render]
        run = runs[-1]
        if len(runs) > 1:
            order = {p: i for i, p in enumerate(sorted(suite_paths_stems()))}
            rows = {r["name"]: r for x in runs for r in x["rows"]}  # a later run's row replaces an earlier one
            run = {**run, "rows": sorted(rows.values(), key=lambda r: order.get(r["name"], 1e9)),
                   "started": {**runs[0]["started"], "time": "; ".join(x["started"]["time"] for x in runs),
                               "uptime": " / ".join(x["started"]["uptime"] for x in runs)},
                   "finished": {**run["finished"], "uptime": " / ".join(x["finished"]["uptime"] for x in runs)},
                   "cmdline": " and ".join(f"`{x['cmdline']}`" for x in runs).strip("`"),
                   "runs": [y for x in runs for y in (x["runs"] if x.get("runs") else  # a merged run: its runs
                             [{"cmdline": x["cmdline"], "problems": [r["name"] for r in x["rows"]],
                               "minutes": (x["finished"]["t"] - x["started"]["t"]) / 60}])]}
            (args.out / "benchmarks.json").write_text(json.dumps(slim(run), indent=1, default=str))  # merged
        render(args.out, run)
        return 0

    cfg = dict(QUICK if args.quick else FULL)
    for key, val in (("states", args.states_count), ("states_constrained", args.states_count_constrained),
                     ("solver_states", args.solver_states),
                     ("exact_states", args.exact_states), ("repeats", args.repeats),
                     ("ppopt_timeout", args.ppopt_timeout), ("state_budget_s", args.state_budget),
                     ("osqp_budget", args.osqp_budget)):
        if val is not None:
            cfg[key] = val
    cfg["build_dir"] = args.build_dir
    paths = {p.stem: p for p in suite_paths()}
    if args.problems:
        names = [s.strip() for s in args.problems.split(",") if s.strip()]
    else:
        names = list(QUICK_PROBLEMS) if args.quick else sorted(paths)
    unknown = [s for s in names if s not in paths]
    if unknown:
        ap.error(f"unknown problem(s) {', '.join(unknown)}; the suite has {', '.join(sorted(paths))}")
    out_dir = args.out
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # threadpoolctl comes with scikit-learn and scipy's test deps; BLAS env vars still apply
        threadpool_limits = None
    pin = Pinning(args.pin)
    started = {"t": time.perf_counter(), "load": loadavg(), "time": time.strftime("%Y-%m-%d %H:%M %Z"),
               "uptime": uptime()}
    mach = machine_info()
    work = Path(tempfile.mkdtemp(prefix="lurie-bench-"))

    def log(msg):
        print(f"{time.strftime('%H:%M:%S')} {msg} (load {loadavg()[0]})", file=sys.stderr, flush=True)

    timed_out = []  # (name, problem, qp) of problems whose PPOPT run timed out

    def ppopt_skip(name, qp):
        # The same system (A, B) with no fewer decision variables and constraint rows has at least
        # as many critical regions in practice: the mpQP of the smaller horizon embeds in it.
        if args.ppopt_all:
            return None
        prob = load_suite_problem(paths[name])[0]
        for other, oprob, oqp in timed_out:
            same = (oprob.A.shape == prob.A.shape and oprob.B.shape == prob.B.shape
                    and np.array_equal(oprob.A, prob.A) and np.array_equal(oprob.B, prob.B))
            if same and qp.nu >= oqp.nu and qp.network_rows.size >= oqp.network_rows.size:
                return (f"not run: PPOPT timed out on {other}, the same system with no more decision "
                        f"variables ({oqp.nu} against {qp.nu}) or constraint rows ({oqp.network_rows.size} against "
                        f"{qp.network_rows.size}); --ppopt-all runs it anyway")
        return None

    if args.build_only:
        if args.build_dir is None:
            ap.error("--build-only needs --build-dir")
        for name in names:
            problem, meta = load_suite_problem(paths[name])
            log(f"[{name}] build")
            d = work / name
            d.mkdir(parents=True, exist_ok=True)
            b = build_cached(paths[name], meta, d / "net.npz", cfg["build_samples"], args.build_dir)
            log(f"[{name}] {'built' if b['ok'] else 'no build'} in {b['seconds']:.0f} s"
                f"{' (reused)' if b.get('reused') else ''}")
        for name in [] if args.no_ppopt else names:  # PPOPT's offline solve is kept in --build-dir too
            problem, meta = load_suite_problem(paths[name])
            qp = as_qp(problem)
            reason = ppopt_skip(name, qp)
            if reason:
                log(f"[{name}] PPOPT {reason}")
                continue
            k = min(cfg["ppopt_eval"], cfg["exact_states"])
            X = np.random.default_rng(SEED).uniform(meta["state_box_lo"], meta["state_box_hi"], size=(k, problem.n))
            log(f"[{name}] PPOPT offline (timeout {cfg['ppopt_timeout']:.0f} s)")
            z = np.zeros((k, qp.m))
            p = ppopt_run(qp, meta, X, X, z, z, timeout=cfg["ppopt_timeout"], cache=args.build_dir / name)
            if p.get("timeout"):
                timed_out.append((name, problem, qp))
            log(f"[{name}] PPOPT: {p.get('error') or str(p['regions']) + ' regions'}")
        return 0

    rows = []
    with contextlib.ExitStack() as stack:
        if threadpool_limits is not None:
            stack.enter_context(threadpool_limits(1))
        for name in names:
            r = bench_problem(paths[name], cfg, work, pin=pin,
                              skip_ppopt="skipped (--no-ppopt)" if args.no_ppopt else None,
                              ppopt_skip_reason=ppopt_skip, log=log, c_export=not args.no_c_export)
            if r.get("ppopt", {}).get("timeout"):
                prob = load_suite_problem(paths[name])[0]
                timed_out.append((name, prob, as_qp(prob)))
            rows.append(r)
            (work / "summary.json").write_text(json.dumps(rows, indent=1, default=str))
    finished = {"t": time.perf_counter(), "load": loadavg(), "uptime": uptime()}
    given = list(argv if argv is not None else sys.argv[1:])
    shown = ["reports/benchmarks.py"]
    skip = False
    for a in given:  # the output directory is where this run wrote, not how to rerun it
        if skip:
            skip = False
            continue
        if a == "--out":
            skip = True
            continue
        if not a.startswith("--out="):
            shown.append(a)
    run = {"rows": rows, "machine": mach, "cfg": cfg, "pin": args.pin, "started": started, "finished": finished,
           "cmdline": " ".join(shown)}
    (out_dir / "benchmarks.json").write_text(json.dumps(slim(run), indent=1, default=str))
    render(out_dir, run)
    print(f"wrote {out_dir / 'benchmarks.md'} and its raw figures {out_dir / 'benchmarks.json'}", file=sys.stderr)
    return 0


def slim(run):
    """The run without the build JSON's matrices (D, the gain, P, ...): what the report reads, in kilobytes."""
    keep = {"chosen", "candidates", "scaling", "status", "reason", "claim", "depth", "rate", "polish"}
    rows = []
    for r in run["rows"]:
        b = dict(r.get("build", {}))
        if isinstance(b.get("json"), dict):
            b["json"] = {k: v for k, v in b["json"].items() if k in keep or len(json.dumps(v, default=str)) < 2000}
        rows.append({**r, "build": b})
    return {**run, "rows": rows}


def suite_paths_stems():
    return [p.stem for p in suite_paths()]


def _load_run(path, args):
    """A run's benchmarks.json, or the per-problem summary.json of an interrupted run."""
    run = json.loads(path.read_text())
    if isinstance(run, list):
        t = path.stat().st_mtime
        cfg = {**(QUICK if args.quick else FULL), "build_dir": args.build_dir}
        run = {"rows": run, "machine": machine_info(), "cfg": cfg, "pin": args.pin,
               "started": {"t": 0.0, "load": run[0]["load_start"], "time": time.strftime(
                   "%Y-%m-%d %H:%M %Z", time.localtime(t)) + " (interrupted run: time of its last problem)",
                   "uptime": f"load average {run[0]['load_start']}"},
               "finished": {"t": 0.0, "load": run[-1]["load_end"], "uptime": f"load average {run[-1]['load_end']}"},
               "cmdline": f"reports/benchmarks.py --build-dir .bench-build (interrupted after "
                          f"{', '.join(r['name'] for r in run)})"}
    return run


def render(out_dir, run):
    """benchmarks.md and the figures from a run's raw figures (``--render benchmarks.json``)."""
    rows = run["rows"]
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    figs = {"bench_speed": fig_speed(out_dir / "figures" / "bench_speed.png", rows),
            "bench_ratio": fig_ratio(out_dir / "figures" / "bench_ratio.png", rows),
            "bench_work": fig_work(out_dir / "figures" / "bench_work.png", rows)}
    cfg = {**run["cfg"], "_runs": run.get("runs")}
    write_report(out_dir, rows, run["machine"], cfg, argparse.Namespace(pin=run["pin"]), run["started"],
                 run["finished"], figs, run["cmdline"])


if __name__ == "__main__":
    sys.exit(main())
