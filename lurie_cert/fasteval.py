"""Fast batched evaluation of a network file: certified early exit and verified polish.

Layers ``v+ = v K' + σ(v) ((I-K) D)' + ζ(x)`` run from ``v = 0``.  A state
stops at the first layer where either

* (certified networks) the a posteriori bound ``c ρ/(1-ρ) ||v_j - v_{j-1}||_P``
  (docs/design-notes.md §5) is below the tolerance, or
* the verified polish (:mod:`lurie_cert.polish`), tried on the schedule of
  the file when the units' active set has changed, returns a point whose
  duality-gap bound is below the tolerance (``polished``);

and never runs past the cap ``depth`` (for a certified network, the a priori
depth, where the a priori bound holds inside the region).  The first move is
projected onto the input bounds, which never increases its error.  A state
whose best bound at the cap is above the tolerance is *uncertified* and
reported so.  Two more points, so that every reported bound really holds:

* a state **outside the certified state region** gets its a posteriori
  bound only (the a priori bound was certified over the region);
* in **float32** the bound is recomputed in float64 from the float32 iterate
  ``w``: ``||w - v*||_P <= ||T(w) - w||_P / (1-ρ)`` holds for any ``w``, so
  the rounding of every float32 layer is included (the float32 exit test
  itself is the reference's).

The numpy backend is the reference; the C kernel runs the same steps.

Backends: a small C kernel (``_kernel.c``), compiled when the package is
built and loaded by :mod:`lurie_cert.kernel`, called through ctypes over
chunks of states run on a thread pool (ctypes releases the GIL); the numpy
reference when the kernel cannot be loaded (the result's ``backend_reason``
says why) or ``LURIE_CERT_NO_KERNEL=1``.
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass

import numpy as np

from .bounds import _sqrtm_psd, input_error_gains
from ._util import check_choice, jsonable
from .errors import InputError, KernelUnavailable

__all__ = ["BatchResult", "evaluate_batch", "kernel_status", "float32_error_effect", "BACKENDS"]

BACKENDS = ("auto", "c", "numpy", "c-scalar")
_CHUNK = 65536


@dataclass(frozen=True)
class BatchResult:
    """Per-state outcome of :func:`evaluate_batch`.

    Attributes
    ----------
    U : (batch, m) first control moves (inside the input bounds)
    layers : (batch,) int32, layers used
    bound : (batch,) certified bound on ``|u - u*|_inf`` (inf: none)
    inside : (batch,) bool, state in the certified region
    polished : (batch,) bool, certified by the verified polish
    solves : (batch,) int32, active-set solves spent by the polish
    backend : "c", "c-scalar" or "numpy"
    dtype : "float64" or "float32"
    infeasible : (batch,) bool, states proven infeasible from the state alone (a row of the
        QP that no input can move, or a two-sided bound with lo(x) > hi(x)); their bound is
        inf.  Other infeasible states also get ``bound = inf`` (no certificate proves
        feasibility there), and only an exact solver tells them from uncertified ones.
    backend_reason : why the numpy backend ran although the kernel was allowed (None otherwise)
    """

    U: np.ndarray
    layers: np.ndarray
    bound: np.ndarray
    inside: np.ndarray
    polished: np.ndarray
    solves: np.ndarray
    backend: str
    dtype: str
    infeasible: np.ndarray | None = None
    backend_reason: str | None = None

    def __post_init__(self):
        if self.infeasible is None:
            object.__setattr__(self, "infeasible", np.zeros(self.bound.shape[0], dtype=bool))

    def uncertified(self, tol) -> np.ndarray:
        """States whose bound is above ``tol``."""
        return ~(self.bound <= tol)

    def summary(self) -> str:
        s = self.U.shape[0]
        worst = float(np.max(self.bound)) if s else float("nan")
        return (f"{s} states ({self.backend}, {self.dtype}): {float(np.mean(self.layers)) if s else 0:.2f} layers "
                f"on average, {int(np.max(self.layers)) if s else 0} at most; worst certified bound {worst:.3g}; "
                f"{int(np.sum(~self.inside))} outside the certified region, {int(np.sum(self.polished))} polished")

    def to_json(self) -> dict:
        """Strict-JSON data (an infinite bound is "inf")."""
        return jsonable({"U": self.U, "layers": self.layers, "bound": self.bound, "inside": self.inside,
                         "polished": self.polished, "solves": self.solves, "backend": self.backend,
                         "dtype": self.dtype, "infeasible": self.infeasible,
                         "backend_reason": self.backend_reason})


# --------------------------------------------------------------------------
# the compiled kernel (lurie_cert.kernel: found, checked and loaded there)
# --------------------------------------------------------------------------

def kernel_status() -> dict:
    """``{"available": bool, "path": str | None, "reason": str | None, ...}``
    (:func:`lurie_cert.kernel.kernel_status`)."""
    from .kernel import kernel_status as status

    return status()


# --------------------------------------------------------------------------
# shared preparation
# --------------------------------------------------------------------------

def _iv(built, X, tol, dtype, backend):
    X = np.ascontiguousarray(np.atleast_2d(np.asarray(X, dtype=np.float64)))
    if X.ndim != 2 or X.shape[1] != built.n:
        raise InputError(f"states must have {built.n} columns, found {X.shape[-1]}")
    if not np.all(np.isfinite(X)):
        raise InputError("states must be finite")
    tol = built.tol if tol is None else float(tol)
    if not (tol > 0 and np.isfinite(tol)):
        raise InputError(f"tol must be positive and finite, found {tol}")
    dtype = np.dtype(dtype)
    if dtype not in (np.float64, np.float32):
        raise InputError(f"dtype must be float64 or float32, found {dtype}")
    check_choice(backend, BACKENDS, "backend")
    return X, tol, dtype


def _constants(built):
    """Everything the evaluation needs, derived from the (already verified) network."""
    from .polish import Polisher

    net = built.net
    m = net.m
    A1, B1, C1, c0 = built.layer_matrices(dtype=np.float64)
    const = {
        "A1": A1, "B1": B1, "C1": C1, "c0": c0,
        "kzero": not np.any(built.gain),
        "const_thr": not net.state_dependent,
        "polisher": Polisher(net, built.cache),
        "factor": 0.0, "factor1": 0.0, "R": None, "L": None, "lam_min": None,
    }
    if built.certified:
        P = 0.5 * (np.asarray(built.P) + np.asarray(built.P).T)
        c = float(input_error_gains(np.asarray(net.Wf)[:m], P).max())
        const.update(R=_sqrtm_psd(P), L=np.linalg.cholesky(P), lam_min=float(np.linalg.eigvalsh(P)[0]),
                     factor=c * built.rate / (1 - built.rate), factor1=c / (1 - built.rate))
    return const


def evaluate_batch(built, X, *, tol=None, early_exit=True, dtype=np.float64, chunk=_CHUNK,
                   threads=None, backend="auto", polish=True) -> BatchResult:
    """First control move at every state of ``X``, with certified early exit and polish.

    Parameters
    ----------
    built : BuiltNetwork
    X : (batch, n) states
    tol : float, optional
        Exit tolerance on the first-move error (default: the built one).
    early_exit : bool
        ``False`` runs every state for the full depth, without polish
        (the fixed-depth network, as exported to ONNX).
    dtype : numpy.float64 or numpy.float32
        Arithmetic of the layers (the polish and the output are float64).
    chunk : int
        States per chunk; working memory is ``O(chunk)`` beyond the outputs.
    threads : int, optional
        Worker threads for the C kernel (default: the usable cores).
    backend : {"auto", "c", "numpy", "c-scalar"}
        ``"c"`` raises :class:`~lurie_cert.errors.KernelUnavailable` if the
        kernel cannot be loaded; ``"c-scalar"`` runs the
        one-state C code of the C export (float64), as a reference.
    polish : bool
        Use the file's polish schedule (``False``: layers only).

    Returns
    -------
    BatchResult
    """
    X, tol, dtype = _iv(built, X, tol, dtype, backend)
    chunk = max(1, int(chunk))
    inside = built.in_region(X)
    lib, reason = None, None
    if backend != "numpy":
        from .kernel import load_kernel

        try:
            lib = load_kernel()
        except KernelUnavailable as exc:
            if backend in ("c", "c-scalar"):
                raise KernelUnavailable(f"backend {backend!r} asked for, but the C kernel is not available: "
                                        f"{exc.reason}") from None
            reason = exc.reason
    N = X.shape[0]
    U = np.empty((N, built.m))
    layers = np.empty(N, dtype=np.int32)
    bound = np.empty(N)
    polished = np.zeros(N, dtype=np.uint8)
    solves = np.zeros(N, dtype=np.int32)
    const = _constants(built)
    steps = built.polish.steps if (polish and early_exit) else 0
    if lib is None:
        for start in range(0, N, chunk):
            sl = slice(start, start + chunk)
            U[sl], layers[sl], bound[sl], polished[sl], solves[sl] = _numpy_chunk(
                built, const, X[sl], inside[sl], tol, early_exit, dtype, steps)
        name = "numpy"
    else:
        if backend == "c-scalar" and dtype != np.float64:
            raise InputError("the scalar C path (that of the C export) runs in float64 only")
        _c_eval(lib, built, const, X, inside, tol, early_exit, dtype, chunk, threads, steps,
                U, layers, bound, polished, solves, scalar=backend == "c-scalar")
        name = "c-scalar" if backend == "c-scalar" else "c"
    # Every bound above is about the QP of the network's units.  It is the MPC's only where the
    # conditions on x alone hold (Polisher.state_feasibility); elsewhere no bound is given, whatever
    # the backend (the kernel's own certificates cover the units, this covers the rest).
    proven, refuted = const["polisher"].state_feasibility(X)
    bound[~proven] = np.inf
    polished[~proven] = 0
    return BatchResult(U, layers, bound, inside, polished.astype(bool), solves, name, dtype.name,
                       infeasible=refuted, backend_reason=reason if name == "numpy" else None)


def _c_eval(lib, built, const, X, inside, tol, early_exit, dtype, chunk, threads, steps,
            U, layers, bound, polished, solves, scalar=False):
    net = built.net
    pol = const["polisher"]
    p, n, m = net.n_units, net.n, net.m
    nu = pol.H.shape[0]
    real = np.float32 if dtype == np.float32 else np.float64
    if built.certified and const["factor"] > 0:
        # no exit is possible while ||d||_2^2 > (tol/factor)^2 / lambda_min(P); the
        # margin absorbs the rounding of both sides, so decisions are the reference's
        margin = 1e-3 if real is np.float32 else 1e-7
        cheap = (tol / const["factor"]) ** 2 / (const["lam_min"] * (1 - margin)) * (1 + margin)
        Lc = const["L"]
        Rd = const["R"]
    else:
        cheap = np.inf if built.certified else -1.0  # factor 0: the first move does not depend on v
        Lc = np.eye(p)
        Rd = np.eye(p)
    keep = []

    def arr(a, dt):
        a = np.ascontiguousarray(np.asarray(a, dtype=dt))
        keep.append(a)
        return a.ctypes.data

    f64, i32 = np.float64, np.int32
    gen = pol.gen.astype(i32) if pol.gen.size else np.zeros(1, dtype=i32)
    w = _struct("lc_weights", dict(
        A1=arr(const["A1"], real), B1=arr(const["B1"], real), C1=arr(const["C1"], real),
        c0=arr(const["c0"], real), L=arr(Lc, real),
        lo0=arr(net.lo0, f64), lox=arr(net.lox, f64), hi0=arr(net.hi0, f64), hix=arr(net.hix, f64),
        Yf=arr(net.Yf, f64), WfT=arr(np.asarray(net.Wf).T, f64),
        A1d=arr(const["A1"], f64), B1d=arr(const["B1"], f64), C1d=arr(const["C1"], f64),
        c0d=arr(const["c0"], f64), Rd=arr(Rd, f64),
        M=arr(pol.M, f64), D=arr(net.D, f64), Zx=arr(net.Zx, f64), z0=arr(net.z0, f64),
        H=arr(pol.H, f64), F=arr(pol.F, f64), g=arr(pol.g, f64), gnorm=arr(pol.gnorm, f64),
        loxa=arr(pol.lox_abs, f64), hixa=arr(pol.hix_abs, f64), var=arr(pol.var, i32), gen=arr(gen, i32),
        has_lower=arr(pol.has_lower, i32), snap_hi=arr(pol.snap_hi, f64), snap_lo=arr(pol.snap_lo, f64),
        var_lo=arr(pol.var_lo, f64), var_hi=arr(pol.var_hi, f64),
        first_lo=arr(pol.first_lo, f64), first_hi=arr(pol.first_hi, f64), Ld=arr(Lc, f64), LH=arr(pol.LH, f64),
        sqrt_Mii=arr(pol.sqrt_Mii, f64),
        **_cache_pointers(built.cache, arr)))
    ins = np.ascontiguousarray(inside.astype(np.uint8))
    fn = lib.lc_eval_scalar if scalar else (lib.lc_eval_f32 if real is np.float32 else lib.lc_eval_f64)
    nH, nF, nG = pol.norms
    sched = built.polish

    def ptr(a):
        return a.ctypes.data_as(ctypes.c_void_p)

    fixed = dict(n=n, p=p, m=m, nu=nu, ng=int(pol.gen.size), depth=int(built.depth), early=int(bool(early_exit)),
                 kzero=int(const["kzero"]), const_thr=int(const["const_thr"]), certified=int(built.certified),
                 pfirst=int(sched.first), pevery=int(sched.every), psteps=int(steps),
                 factor=const["factor"], factor1=const["factor1"], tol=tol,
                 eb=float(built.error_bound) if built.certified else np.inf, cheap=cheap,
                 inv_sqrt_lam=pol.inv_sqrt_lam, h_first=pol.h_first, gamma=pol.gamma, nH=nH, nF=nF, nG=nG,
                 tri_fac=pol.tri_fac, dM=pol.dM, lam_max_M=pol.lam_max_M, **_cache_dims(built.cache))

    def run(start):
        stop = min(start + chunk, X.shape[0])
        dims = _struct("lc_dims", dict(fixed, N=stop - start))
        fn(ctypes.byref(dims), ctypes.byref(w), ptr(X[start:stop]), ptr(ins[start:stop]),
           ptr(U[start:stop]), ptr(layers[start:stop]), ptr(bound[start:stop]), ptr(polished[start:stop]),
           ptr(solves[start:stop]))

    starts = range(0, X.shape[0], chunk)
    workers = threads or _usable_cores()
    workers = max(1, min(int(workers), len(starts)))
    if workers == 1:
        for s in starts:
            run(s)
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(run, starts))


def _struct(name, values):
    """The header's struct ``name`` filled from ``values``, which must name every field (ctypes would
    leave a forgotten one zero: a null pointer in the kernel)."""
    from .kernel import struct_type

    cls = struct_type(name)
    fields = [f for f, _ in cls._fields_]
    if set(values) != set(fields):
        raise KernelUnavailable(f"{name}: the header's fields and the values given differ: missing "
                                f"{sorted(set(fields) - set(values))}, unknown {sorted(set(values) - set(fields))}")
    return cls(**values)


def _cache_tables(cache):
    if cache is None:
        return None
    if getattr(cache, "_c_tables", None) is None:
        cache._c_tables = cache.c_tables()
    return cache._c_tables


def _cache_dims(cache):
    t = _cache_tables(cache)
    if t is None:
        return {"cwords": 1, "csize": 0, "cper": 0}
    return {"cwords": int(t["cwords"]), "csize": int(t["csize"]), "cper": int(t["cper"])}


def _cache_pointers(cache, arr):
    t = _cache_tables(cache)
    if t is None:
        z64, z32 = np.zeros(1, dtype=np.uint64), np.zeros(1, dtype=np.int32)
        return {"ckeys": arr(z64, np.uint64), "ctable": arr(z32, np.int32), "clists": arr(z32, np.int32),
                "csets": arr(np.zeros(1, dtype=np.int8), np.int8), "claw_off": arr(np.zeros(1, np.int64), np.int64),
                "claw": arr(np.zeros(1), np.float64), "ccert_off": arr(np.zeros(1, np.int64), np.int64),
                "ccert": arr(np.zeros(1), np.float64)}
    return {"ckeys": arr(t["ckeys"], np.uint64), "ctable": arr(t["ctable"], np.int32),
            "clists": arr(t["clists"], np.int32), "csets": arr(t["csets"], np.int8),
            "claw_off": arr(t["claw_off"], np.int64), "claw": arr(t["claw"], np.float64),
            "ccert_off": arr(t["ccert_off"], np.int64), "ccert": arr(t["ccert"], np.float64)}


def _usable_cores():
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


# --------------------------------------------------------------------------
# numpy backend (the reference)
# --------------------------------------------------------------------------

def _numpy_chunk(built, const, X, inside, tol, early_exit, dtype, steps):
    from .polish import unit_pattern

    net = built.net
    pol = const["polisher"]
    A1, B1, C1, c0 = (np.asarray(const[k], dtype=dtype) for k in ("A1", "B1", "C1", "c0"))
    Xd = X.astype(dtype)
    zeta = Xd @ C1 + c0
    lo64, hi64 = net.thresholds(X)
    lo, hi = lo64.astype(dtype), hi64.astype(dtype)
    k_zero = const["kzero"]
    certified = built.certified
    factor = const["factor"]
    R = const["R"].astype(dtype) if certified else None
    N, p = X.shape[0], net.n_units
    depth = int(built.depth)
    eb = float(built.error_bound) if certified else np.inf
    U = np.empty((N, built.m))
    layers = np.full(N, depth, dtype=np.int32)
    bound = np.full(N, np.inf)
    polished = np.zeros(N, dtype=np.uint8)
    solves = np.zeros(N, dtype=np.int32)
    sched = built.polish

    def step(Va, za, la, ha):
        S = Va - np.clip(Va, la, ha)
        return S @ B1 + za if k_zero else Va @ A1 + S @ B1 + za

    def finish(ids, V, b_lip, at_cap):
        """Output of the states ``ids`` at iterate ``V`` with their Lipschitz bound (or inf).

        The output map runs in float64 from the iterate and the float64 thresholds: it is the
        map whose error the bounds are about (float32 thresholds would move σ by ``|t| eps32``).
        """
        V64 = V.astype(np.float64)
        S = V64 - np.clip(V64, lo64[ids], hi64[ids])
        Ub, b_gap = pol.certify(X[ids], S, tol=tol) if at_cap else (None, None)
        Ufull = X[ids] @ net.Yf.T + S @ net.Wf.T
        b = np.asarray(b_lip, dtype=np.float64)
        if dtype == np.float32 and certified:
            b = np.where(np.isfinite(b), _honest_bound(const, X[ids], V64, lo64[ids], hi64[ids])
                         + _output_rounding(net, X[ids], S), b)
        if at_cap:
            if certified and dtype == np.float64:  # the a priori bound is for exact layers, not float32
                b = np.where(inside[ids], np.minimum(b, eb), b)
            use_gap = b_gap < b
            b = np.minimum(b, b_gap)
            Ufull = np.where(use_gap[:, None], Ub, Ufull)
        U[ids] = pol.project_first(Ufull)
        bound[ids] = b

    V = np.zeros((N, p), dtype=dtype)
    if depth == 0:
        finish(np.arange(N), V, np.full(N, np.inf), True)
        return U, np.zeros(N, dtype=np.int32), bound, polished, solves
    if not early_exit:
        for _ in range(depth - 1):
            V = step(V, zeta, lo, hi)
        Vn = step(V, zeta, lo, hi)
        b = factor * np.linalg.norm((Vn - V) @ R, axis=1) if certified else np.full(N, np.inf)
        if certified:
            b = np.where(inside, eb, b)
        V64 = Vn.astype(np.float64)
        S = V64 - np.clip(V64, lo64, hi64)
        U[:] = pol.project_first(X @ net.Yf.T + S @ net.Wf.T)
        bound[:] = b
        if dtype == np.float32 and certified:
            bound[:] = _honest_bound(const, X, V64, lo64, hi64) + _output_rounding(net, X, S)
        return U, layers, bound, polished, solves
    idx = np.arange(N)
    last = np.full((N, p), 2, dtype=np.int8)  # the last active set polished (none yet)
    Va, za, la, ha = V, zeta, lo, hi
    for j in range(1, depth + 1):
        Vn = step(Va, za, la, ha)
        if certified:
            b = factor * np.linalg.norm((Vn - Va) @ R, axis=1)
        else:
            b = np.full(idx.size, np.inf)
        done = b <= tol
        if j == depth:
            finish(idx[~done], Vn[~done], b[~done], True)
            layers[idx[~done]] = j
            done[:] = True
        elif steps and j >= sched.first and (j - sched.first) % sched.every == 0:
            pat = unit_pattern(Vn, la, ha)
            due = ~done & np.any(pat != last[idx], axis=1)
            if due.any():
                di = idx[due]
                last[di] = pat[due]
                r = pol.polish(X[di], Vn[due].astype(np.float64), steps=steps, tol=tol, singular="fail")
                solves[di] += r.steps.astype(np.int32)
                ok = r.bound <= tol
                if ok.any():
                    oi = di[ok]
                    U[oi] = r.U[ok, :built.m]
                    bound[oi] = r.bound[ok]
                    polished[oi] = 1
                    layers[oi] = j
                    done[np.flatnonzero(due)[ok]] = True
        lip = done & (b <= tol)
        if lip.any():
            ids = idx[lip]
            finish(ids, Vn[lip], b[lip], False)
            layers[ids] = j
        keep = ~done
        idx, Va, za, la, ha = idx[keep], Vn[keep], za[keep], la[keep], ha[keep]
        if idx.size == 0:
            break
    return U, layers, bound, polished, solves


def _honest_bound(const, X, W, lo, hi):
    """``c/(1-ρ) ||T(w) - w||_P`` in float64: holds for any iterate ``w``."""
    S = W - np.clip(W, lo, hi)
    TW = S @ const["B1"] + X @ const["C1"] + const["c0"]
    if not const["kzero"]:
        TW = TW + W @ const["A1"]
    return const["factor1"] * np.linalg.norm((TW - W) @ const["R"], axis=1) * (1 + 1e-12)


def _output_rounding(net, X, S):
    """Rounding of the float64 output map ``Y_f x + W_f σ`` (first move): ``γ_k Σ |terms|``, max over moves."""
    m = net.m
    mag = np.abs(X) @ np.abs(np.asarray(net.Yf)[:m]).T + np.abs(S) @ np.abs(np.asarray(net.Wf)[:m]).T
    k = X.shape[1] + S.shape[1] + 2
    return mag.max(axis=1) * k * 2.220446049250313e-16 * 1.01


def float32_error_effect(built, X, U32, *, sample=20000, seed=0, tol=None, backend="auto") -> tuple[float, int]:
    """``max |u_float32 - u_float64|`` over a random sample of the states.

    Returns ``(effect, sample_size)``.  The float64 run uses the same
    tolerance and early exit, so the difference is the rounding effect.
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    k = min(int(sample), X.shape[0])
    rows = np.random.default_rng(seed).choice(X.shape[0], size=k, replace=False) if k < X.shape[0] \
        else np.arange(X.shape[0])
    ref = evaluate_batch(built, X[rows], tol=tol, backend=backend)
    return float(np.abs(np.asarray(U32)[rows] - ref.U).max()), k
