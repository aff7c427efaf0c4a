"""Export a certified network file as dependency-free C or as ONNX.

C (:func:`export_c`) writes ``lurie_net.h``, ``lurie_net.c`` and
``lurie_polish_core.h``: static weights printed with ``%.17g``, no dynamic
memory, no dependency but libm, C99 (clean under ``-std=c99 -Wall -Wextra
-pedantic -Werror``).  It runs the same layers, certified early exit and
verified polish as :func:`lurie_cert.fasteval.evaluate_batch` (the one-state
code of the batch kernel, ``_polish_core.h``), and returns a status: certified,
polished, or uncertified (the caller's exact solver is the fallback).
Compile with ``-DLURIE_NET_EARLY_EXIT=0`` for a fixed number of layers
without polish (constant time).  The claim is in the header comment.

:func:`c_export` fits the export into a footprint budget (code plus
constant data): the active-set cache keeps its most frequent sets that
fit, else the polish is dropped (the layers, the certified exit and the a
priori bound remain).  No variable-length array and no recursion: every
work array is static (``LC_STATIC_WORK`` in ``_polish_core.h``), so the
stack is a small fixed figure.  It states the certified worst case per call
(layers, active-set solves, flops, counted from the code's loops).
``dtype="float32"`` writes a single-precision export whose bound includes
the float32 rounding (docs/design-notes.md, 'The float32 export').

ONNX (:func:`export_onnx`) writes a float64 model ``x`` (batch x n) ->
``u`` (batch x m, clipped onto the input bounds) unrolled to the fixed depth
(no early exit and no polish: a batch graph has no per-row exit), from Gemm/MatMul/Add/Sub and Max/Min (a clip
with per-unit bounds; ONNX Clip takes scalar bounds only).  The
certificate is in the model's metadata.  Needs the optional ``onnx``
package (``pip install lurie-cert[export]``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import temp_beside

__all__ = ["c_source", "c_export", "CExport", "export_c", "write_c", "mean_work", "onnx_model", "export_onnx",
           "certificate_lines", "FORMATS", "DTYPES", "DEFAULT_MAX_BYTES"]

FORMATS = ("c", "onnx")


def _first_rows(built):
    net = built.net
    return np.asarray(net.Yf)[: net.m], np.asarray(net.Wf)[: net.m]


def certificate_lines(built, *, dtype="float64") -> list[str]:
    """Human-readable claim of a network, one fact per line (every entry re-verified on load)."""
    net = built.net
    region = ", ".join(f"[{a:.17g}, {b:.17g}]" for a, b in zip(built.region_lo, built.region_hi))
    k_desc = "0 (plain unrolling)" if not np.any(built.gain) else (
        "diagonal" if np.count_nonzero(built.gain - np.diag(np.diag(built.gain))) == 0 else "full matrix")
    lines = [
        f"formulation: {net.formulation} ({net.n_units} units), row scaling: {net.scaling}",
        f"states n = {net.n}, inputs m = {net.m} (first control move, clipped onto the input bounds)",
        f"unrolling gain K: {k_desc}",
    ]
    if built.certified:
        lines += [
            f"certificate: circle (incremental), contraction rate {built.rate:.17g} in the P-norm",
            f"state region (box): {region}",
            f"tolerance: {built.tol:.17g} on |u - u*|_inf (first move)",
            f"a priori depth: {built.depth} layers; a priori error bound at that depth: "
            f"{built.error_bound:.17g} (holds for x in the region)",
            "early exit: a state stops at the first layer whose a posteriori bound "
            "c*rate/(1-rate)*||v_j - v_j-1||_P is <= the tolerance",
        ]
    else:
        lines += [
            "no convergence certificate (claim: measured): the cap of "
            f"{built.depth} layers was met on sampled states of {region}, it is not a bound",
            f"tolerance: {built.tol:.17g} on |u - u*|_inf (first move), certified per state at run time",
        ]
    if dtype == "float32":
        lines.append("float32: layers in single precision; the exit bound adds a bound on the float32 "
                     "rounding of the last layer and of the output (no a priori bound, no polish)")
        return lines
    sched = built.polish
    lines.append(f"verified polish: from layer {sched.first}, every {sched.every}, up to {sched.steps} "
                 "active-set solves; a point is accepted only with its duality-gap bound <= the tolerance"
                 if sched.steps else "verified polish: off")
    return lines


# --------------------------------------------------------------------------
# C
# --------------------------------------------------------------------------

#: The default footprint budget of the C export: code plus constant data, in bytes.  A quarter
#: of a megabyte is half the flash of the smallest controllers that run an MPC of this size
#: (0.5 to 2 MB on Cortex-M4F/M7 parts), leaving the other half to the application.
DEFAULT_MAX_BYTES = 262_144

DTYPES = ("float64", "float32")

# Upper estimates of the machine code (with the two descriptor structs) of each form of the
# export, in bytes; tests compile every form with gcc -Os on this machine and check them.
_CODE_BYTES = {"polish": 16_384, "layers": 4_096, "float32": 6_144}
# Stack: no variable-length array and no recursion, every work array static, so a frame holds
# scalars and spilled registers only; this allowance per frame of the deepest call chain is
# checked against gcc -fstack-usage at -O0, -O2 and -Os by the tests.
_FRAME_BYTES = 512
# the deepest call chains: lurie_net_evaluate, lc_eval_one, lc_polish, lc_certify, lc_certify_kkt (+ one);
# lurie_net_evaluate, lc_eval_one, lc_output; lurie_net_evaluate, ln_bound, ln_add, ln_two_sum
_CHAIN = {"polish": 6, "layers": 3, "float32": 4}

_U32 = 2.0 ** -24  # unit roundoff of IEEE single precision


def _g(v):
    v = float(v)
    if np.isposinf(v):
        return "INFINITY"
    if np.isneginf(v):
        return "-INFINITY"
    s = "%.17g" % v
    if not any(ch in s for ch in ".eEn"):
        s += ".0"
    return s


def _f(v):
    """A float32 literal (the value is already a float32: %.9g round-trips it)."""
    v = np.float32(v)
    if np.isposinf(v):
        return "INFINITY"
    if np.isneginf(v):
        return "-INFINITY"
    s = "%.9g" % float(v)
    if not any(ch in s for ch in ".eEn"):
        s += ".0"
    return s + "f"


def _up32(v):
    """The smallest float32 >= v (v a nonnegative double): constants of a bound round up."""
    v = float(v)
    f = np.float32(v)
    if float(f) < v:
        f = np.nextafter(f, np.float32(np.inf))
    return f


def _gamma32(k):
    return k * _U32 / (1 - k * _U32)


_CTYPE_BYTES = {"double": 8, "float": 4, "int32_t": 4, "int64_t": 8, "uint64_t": 8, "int8_t": 1}


def _c_array(name, a, ctype="double"):
    a = np.asarray(a).reshape(-1)
    fmt = {"double": _g, "float": _f, "uint64_t": lambda v: f"{int(v)}ULL"}.get(ctype, lambda v: str(int(v)))
    if a.size == 0:
        a = np.zeros(1)
    body = ",\n    ".join(", ".join(fmt(v) for v in a[i:i + 8]) for i in range(0, a.size, 8))
    return f"static const {ctype} {name}[{a.size}] = {{\n    {body}\n}};"


def _array_bytes(arrays):
    return sum(max(1, np.asarray(a).size) * _CTYPE_BYTES[ct] for ct, a in arrays.values())


def _dedupe(fields):
    """``{field: (ctype, array)}`` -> (arrays to emit, {field: emitted name}): equal arrays are emitted once."""
    seen, emit, names = {}, {}, {}
    for k, (ct, a) in fields.items():
        a = np.ascontiguousarray(np.asarray(a).reshape(-1))
        key = (ct, a.size, a.tobytes())
        if key not in seen:
            seen[key] = f"ln_{k}"
            emit[f"ln_{k}"] = (ct, a)
        names[k] = seen[key]
    return emit, names


def _c_arrays(built):
    """Every array the one-state evaluation reads, named as the fields of ``lc_weights``."""
    from .fasteval import _constants

    const = _constants(built)
    pol = const["polisher"]
    net = built.net
    p = net.n_units
    Ld = const["L"] if built.certified else np.eye(p)
    f64 = {
        "A1d": const["A1"], "B1d": const["B1"], "C1d": const["C1"], "c0d": const["c0"], "Ld": Ld,
        "lo0": net.lo0, "lox": net.lox, "hi0": net.hi0, "hix": net.hix, "Yf": net.Yf,
        "WfT": np.asarray(net.Wf).T, "M": pol.M, "D": net.D, "Zx": net.Zx, "z0": net.z0, "H": pol.H,
        "F": pol.F, "g": pol.g, "gnorm": pol.gnorm, "loxa": pol.lox_abs, "hixa": pol.hix_abs,
        "snap_hi": pol.snap_hi, "snap_lo": pol.snap_lo, "var_lo": pol.var_lo, "var_hi": pol.var_hi,
        "first_lo": pol.first_lo, "first_hi": pol.first_hi, "LH": pol.LH, "sqrt_Mii": pol.sqrt_Mii,
    }
    i32 = {"var": pol.var, "gen": pol.gen if pol.gen.size else np.zeros(1), "has_lower": pol.has_lower}
    other = {}  # the active-set cache (lurie_cert.polish.ActiveSetCache.c_tables)
    dims = {"cwords": 1, "csize": 0, "cper": 0}
    if built.cache is not None:
        t = built.cache.c_tables()
        f64["claw"] = t["claw"]
        f64["ccert"] = t["ccert"]
        i32.update(ctable=t["ctable"], clists=t["clists"])
        other = {"ckeys": ("uint64_t", t["ckeys"]), "csets": ("int8_t", t["csets"]),
                 "claw_off": ("int64_t", t["claw_off"]), "ccert_off": ("int64_t", t["ccert_off"])}
        dims = {"cwords": int(t["cwords"]), "csize": int(t["csize"]), "cper": int(t["cper"])}
    fields = {**{k: ("double", v) for k, v in f64.items()}, **{k: ("int32_t", v) for k, v in i32.items()},
              **other}
    return const, pol, fields, dims


def _layers_arrays(built):
    """The arrays of the layers-only form: layers, Lipschitz exit, thresholds, the first move."""
    from .fasteval import _constants

    from .polish import Polisher

    const = _constants(built)
    net = built.net
    p, m = net.n_units, net.m
    Ld = const["L"] if built.certified else np.eye(p)
    pol = Polisher(net)
    kzero = bool(const["kzero"])
    fields = {"A1d": np.zeros(1) if kzero else const["A1"], "B1d": const["B1"], "C1d": const["C1"],
              "c0d": const["c0"], "Ld": Ld, "lo0": net.lo0, "lox": net.lox, "hi0": net.hi0, "hix": net.hix,
              "Yf": np.asarray(net.Yf)[:m], "WfT": np.asarray(net.Wf)[:m].T,
              "first_lo": pol.first_lo, "first_hi": pol.first_hi}
    return const, pol, {k: ("double", v) for k, v in fields.items()}


# ---- worst case, counted from the loops of _polish_core.h (floating-point operations) -----

def _polish_calls(built):
    """Layers at which lc_eval_one may call the polish: from ``first``, every ``every``, before the cap."""
    s = built.polish
    if not s.steps:
        return 0
    return len(range(s.first, built.depth, s.every)) if s.first < built.depth else 0


def _layer_flops(p, kzero, lipschitz):
    f = p + 2 * p * p + (0 if kzero else 2 * p * p)  # dead zone, B1 (and A1) products
    if lipschitz:
        f += 3 * p * (p + 1) // 2 + 2 * p + 2  # ||L' d||: triangular product, squares, sqrt
    return f


def _output_flops(n, p, m):
    return p + m * (2 * n + 2 * p + 1)


def _certify_flops(n, p, nu, m, ng):
    """lc_certify then lc_certify_kkt with every unit active (the largest active set)."""
    base = (2 * nu * n + 2 * p * nu + m + ng * (2 * nu + 4 * n + 12) + 2 * nu + 2 * n + 2
            + 2 * nu * nu + 2 * nu * n + 2 * p * nu + 2 * p + 3 + nu * (nu + 3) + 12)
    chol = p * (p + 1) * (2 * p + 1) // 6 + p * (p + 1)
    # ||L^-1||_F column by column: p columns, each a full forward substitution (2a + 3 for row a)
    kkt = n + p * (2 * nu + 4 * n + 6) + chol + p * (p * p + 2 * p) + p + 8 + 4 * p + 4 * p
    return base + kkt


def _solve_flops(p):
    chol = p * (p + 1) * (2 * p + 1) // 6 + p * (p + 1)
    return 8 * p + chol + 2 * p * (p + 1) + 2 * p * p + p  # thresholds, factor, two solves, next set


def _law_flops(n, m, k, q):
    return 4 * n + 2 + k * (2 * n + 6) + q * (2 * n + 6) + m * (2 * n + 5) + 4


def _feasibility_flops(net, compensated=False):
    """The state-only checks (ln_feasible): the zero rows' slacks and the two-sided units' widths."""
    from .polish import Polisher

    pol = Polisher(net)
    n = net.n
    nz, nw = int(np.asarray(pol.zero_w).size), int(np.asarray(pol.width_units).size)
    per_row = 8 * (2 + 2 * n) + 6 if compensated else 4 * n + 6
    return nz * per_row + nw * (8 if compensated else 6 * n + 8)


def _wcet_polish(built, dims, tables):
    from .polish import Polisher

    net = built.net
    n, p, m = net.n, net.n_units, net.m
    pol = Polisher(net)
    nu, ng = pol.H.shape[0], int(pol.gen.size)
    kzero = not np.any(built.gain)
    depth = int(built.depth)
    certify = _certify_flops(n, p, nu, m, ng)
    calls = _polish_calls(built)
    steps = built.polish.steps
    per_call = steps * (_solve_flops(p) + certify)
    solves_per_call = steps
    if tables is not None:  # the cache: every set of a bucket tried, each by its law, then located
        cper = dims["cper"]
        ccert, coff = tables["ccert"], tables["ccert_off"]
        law = max(_law_flops(n, m, int(ccert[o + 1]), int(ccert[o])) for o in coff) if coff.size else 0
        loc = 2 * p * (n + 1) + p * (2 * n + 2)
        per_call += 4 * p * dims["cwords"] + cper * (law + loc) + certify
        solves_per_call += 1
    flops = (8 * p * n + depth * (_layer_flops(p, kzero, built.certified) + p)
             + calls * (p + per_call) + 2 * _output_flops(n, p, m) + certify + _feasibility_flops(net))
    return {"layers": depth, "solves": calls * solves_per_call, "flops": int(flops)}


def _wcet_layers(built):
    net = built.net
    n, p, m = net.n, net.n_units, net.m
    kzero = not np.any(built.gain)
    depth = int(built.depth)
    flops = (4 * p * n + 2 * p * n + depth * _layer_flops(p, kzero, built.certified) + _output_flops(n, p, m)
             + _feasibility_flops(net))
    return {"layers": depth, "solves": 0, "flops": int(flops)}


def _wcet_float32(built):
    net = built.net
    n, p, m = net.n, net.n_units, net.m
    kzero = not np.any(built.gain)
    depth = int(built.depth)
    add = 8  # flops of one compensated multiply-add (ln_add: TwoProduct by fmaf, TwoSum, |h|)
    terms = 3 + 2 * n + (4 if kzero else 6) * p
    check = (16 * p + p * (add * terms + 2 * p + 8) + 3 * p * (p + 1) + 6 * p + 8
             + m * (add * (2 * n + 4 * p) + 2 * p + 12) + 12)
    per_state = p * (add * (4 + 4 * n) + 2 * n + 12)
    flops = per_state + depth * (_layer_flops(p, kzero, True) + p + check) + _feasibility_flops(net, True)
    return {"layers": depth, "solves": 0, "flops": int(flops)}


# ---- the active-set cache under a budget ------------------------------------------------------

def _cache_prefix(cache, net, k):
    """The cache of the first ``k`` sets (most frequent first, as build writes them), or None."""
    from .polish import ActiveSetCache

    if cache is None or k <= 0:
        return None
    if k >= cache.n_sets:
        return cache
    lists = np.asarray(cache.lists)
    rows = []
    for row in lists:
        kept = [int(s) for s in row if 0 <= s < k]
        rows.append(kept)
    keep = [i for i, r in enumerate(rows) if r]
    if not keep:
        return None
    width = max(len(rows[i]) for i in keep)
    new = np.full((len(keep), width), -1, dtype=np.int64)
    for j, i in enumerate(keep):
        new[j, :len(rows[i])] = rows[i]
    return ActiveSetCache(net, np.asarray(cache.sets)[:k], np.asarray(cache.keys)[keep], new)


def _cache_bytes(cache, tables, k):
    """Bytes of the cache tables of the first ``k`` sets (computed from the full tables, no rebuild)."""
    if k <= 0:
        return 0
    lists = np.asarray(cache.lists)
    inside = (lists >= 0) & (lists < k)
    widths = inside.sum(axis=1)
    buckets = int(np.count_nonzero(widths))
    if buckets == 0:
        return 0
    T = 1
    while T < 2 * buckets:
        T *= 2
    coff, loff = tables["ccert_off"], tables["claw_off"]
    cend = coff[k] if k < coff.size else tables["ccert"].size
    p = cache.sets.shape[1]
    return int(8 * loff[k] + 8 * cend + 8 * buckets * tables["cwords"] + 4 * T + 4 * buckets * int(widths.max())
               + p * k + 8 * (k + 1) + 8 * k)


# ---- the export -------------------------------------------------------------------------------

@dataclass(frozen=True)
class CExport:
    """A C export: its files' text and what it costs.

    ``form``: ``"polish"`` (layers, Lipschitz exit, verified polish and the
    cached sets that fit), ``"layers"`` (layers, Lipschitz exit and the a
    priori bound only: the polish's data did not fit the budget) or
    ``"float32"`` (layers in single precision, the exit bound with the
    float32 rounding).  Sizes in bytes: ``data_bytes`` is exact (the
    constant arrays), ``code_bytes`` an upper estimate (checked with
    gcc -Os on x86-64), ``workspace_bytes`` the static work arrays (RAM,
    not counted in the budget), ``stack_bytes`` an allowance for the
    deepest call chain (no variable-length array, no recursion).
    ``wcet``: the most ``layers``, ``solves`` and ``flops`` one call can
    take, counted from the code's loops.
    """

    header: str
    source: str
    core: str | None
    form: str
    dtype: str
    max_bytes: int | None
    code_bytes: int
    data_bytes: int
    workspace_bytes: int
    stack_bytes: int
    wcet: dict
    cached_sets: int
    cache_sets_available: int

    @property
    def footprint_bytes(self) -> int:
        return self.code_bytes + self.data_bytes

    def to_json(self) -> dict:
        return {"form": self.form, "dtype": self.dtype, "max_bytes": self.max_bytes,
                "code_bytes": self.code_bytes, "data_bytes": self.data_bytes,
                "footprint_bytes": self.footprint_bytes, "workspace_bytes": self.workspace_bytes,
                "stack_bytes": self.stack_bytes, "wcet": dict(self.wcet), "cached_sets": self.cached_sets,
                "cache_sets_available": self.cache_sets_available,
                "sizes_note": "data exact; code an upper estimate for gcc -Os (checked on x86-64); "
                              "stack an allowance per frame of the deepest call chain (checked against "
                              "gcc -fstack-usage); workspace: static RAM, outside the budget"}


def _workspace(form, p, n, nu, m, cwords):
    """Bytes of the static work arrays (RAM), with 32 bytes of alignment per array and 64 for scalars."""
    if form == "float32":  # 14 arrays of p floats
        return 4 * 14 * p + 32 * 14 + 64
    if form == "layers":  # lc_eval_one: 6 p doubles and m
        return 8 * (6 * p + max(m, 1)) + 32 * 7 + 64
    # lc_eval_one 7 p doubles + p bytes; lc_polish 4 p doubles, 2 p bytes, p ints, p^2 (shared) and m;
    # lc_certify 2 nu + n; lc_certify_kkt 3 p doubles, p ints, p bytes and n; the cache key
    doubles = 7 * p + 4 * p + p * p + max(m, 1) + 2 * nu + n + 3 * p + n + max(m, 1)
    return 8 * doubles + 4 * 2 * p + 4 * p + 8 * max(cwords, 1) + 32 * 32 + 64


def _header(built, form, dtype, m, n, p, sizes, wcet, note):
    comment = "\n".join(" * " + line for line in certificate_lines(built, dtype=dtype))
    real = "float" if dtype == "float32" else "double"
    return f"""/* lurie_net.h: unrolled MPC network, exported by lurie-cert.
 *
{comment}
 *
 * Entry points (no dynamic memory, no variable-length array, no recursion, no
 * dependency but libm; C99; not reentrant: the work arrays are static):
 *   lurie_net_control(x, u)           first control move u[{m}] at state x[{n}]
 *   lurie_net_evaluate(x, u, bound)   the same; returns the status below and, if
 *                                     bound != NULL, the certified bound on
 *                                     |u - u*|_inf at x (INFINITY if none)
 * Status: LURIE_NET_CERTIFIED (bound <= tolerance, by the network's certificate),
 * LURIE_NET_POLISHED (certified exact by the verified polish), or
 * LURIE_NET_UNCERTIFIED (no bound within the tolerance at the cap: fall back to an
 * exact QP solve of your own; u is then the network's output, inside the input bounds), or
 * LURIE_NET_INFEASIBLE (proven from x alone: no input sequence meets the constraints;
 * bound INFINITY, u the network's output, inside the input bounds, with no meaning).
 *
 * Form: {form}; {note}
 * Footprint (bytes): code <= {sizes['code']} (estimate, gcc -Os), constant data {sizes['data']}
 * (exact), static workspace {sizes['workspace']} (RAM), stack <= {sizes['stack']}.
 * Worst case per call (counted from the code's loops): {wcet['layers']} layers,
 * {wcet['solves']} active-set solves, {wcet['flops']} floating-point operations.
 */
#ifndef LURIE_NET_H
#define LURIE_NET_H

#define LURIE_NET_REAL {real}
#define LURIE_NET_N {n}
#define LURIE_NET_M {m}
#define LURIE_NET_UNITS {p}
#define LURIE_NET_DEPTH {built.depth}
#define LURIE_NET_TOL {_f(built.tol) if dtype == "float32" else _g(built.tol)}

#define LURIE_NET_CERTIFIED 0
#define LURIE_NET_POLISHED 1
#define LURIE_NET_UNCERTIFIED 2
#define LURIE_NET_INFEASIBLE 3

#define LURIE_NET_WCET_LAYERS {wcet['layers']}
#define LURIE_NET_WCET_SOLVES {wcet['solves']}
#define LURIE_NET_WCET_FLOPS {wcet['flops']}L
#define LURIE_NET_STACK_BYTES {sizes['stack']}
#define LURIE_NET_CODE_BYTES {sizes['code']}
#define LURIE_NET_DATA_BYTES {sizes['data']}
#define LURIE_NET_WORKSPACE_BYTES {sizes['workspace']}

#ifdef __cplusplus
extern "C" {{
#endif

void lurie_net_control(const LURIE_NET_REAL *x, LURIE_NET_REAL *u);
int lurie_net_evaluate(const LURIE_NET_REAL *x, LURIE_NET_REAL *u, LURIE_NET_REAL *bound);
int lurie_net_layers(void);
int lurie_net_solves(void);

#ifdef __cplusplus
}}
#endif

#endif /* LURIE_NET_H */
"""


def _feasibility_parts(pol, n):
    """Arrays and C text of the state-only checks (double): the rows of G that are identically zero,
    S_r x + w_r >= 0, and the width hi(x) - lo(x) >= 0 of every two-sided unit, each proven beyond
    its rounding (Polisher.state_feasibility).  ln_feasible returns 1 proven, 0 undecided, -1 refuted."""
    zS = np.asarray(pol.zero_S, dtype=float).reshape(-1, n)
    zw = np.asarray(pol.zero_w, dtype=float).reshape(-1)
    wu = np.asarray(pol.width_units, dtype=np.int32).reshape(-1)
    arrays = {}
    body = ["    int proven = 1, k;", "    for (k = 0; k < N_STATES; k++)", "        if (!isfinite(x[k])) return 0;"]
    if zw.size:
        arrays.update(zero_S=("double", zS), zero_w=("double", zw))
        body += [f"    for (int r = 0; r < {zw.size}; r++) {{",
                 "        double sl = ln_zero_w[r], e = fabs(ln_zero_w[r]);",
                 "        for (k = 0; k < N_STATES; k++) {",
                 "            sl += ln_zero_S[r * N_STATES + k] * x[k];",
                 "            e += fabs(ln_zero_S[r * N_STATES + k]) * fabs(x[k]);",
                 "        }",
                 "        e *= LN_GAMMA;",
                 "        if (sl < -e) return -1;",
                 "        if (!(sl >= e)) proven = 0;",
                 "    }"]
    if wu.size:
        arrays["width"] = ("int32_t", wu)
        body += [f"    for (int q = 0; q < {wu.size}; q++) {{",
                 "        const int i = ln_width[q];",
                 "        double lo = ln_w.lo0[i], hi = ln_w.hi0[i], e = 0, width;",
                 "        for (k = 0; k < N_STATES; k++) {",
                 "            lo += ln_w.lox[i * N_STATES + k] * x[k];",
                 "            hi += ln_w.hix[i * N_STATES + k] * x[k];",
                 "            e += fabs(x[k]) * (fabs(ln_w.lox[i * N_STATES + k]) + fabs(ln_w.hix[i * N_STATES + k]));",
                 "        }",
                 "        e = LN_GAMMA * (fabs(lo) + fabs(hi) + e);",
                 "        width = hi - lo;",
                 "        if (width < -e) return -1;",
                 "        if (!(width >= e)) proven = 0;",
                 "    }"]
    body.append("    return proven;")
    text = (f"#define N_STATES {n}\n#define LN_GAMMA {_g(pol.gamma)}\n\n"
            "/* What the units leave out, from x alone: 1 proven feasible, 0 undecided, -1 infeasible. */\n"
            "static int ln_feasible(const double *x)\n{\n" + "\n".join(body) + "\n}\n")
    return arrays, text


def _core_source(built, form, pol, const, names, emit, dims, n, m, p):
    comment = "\n".join(" * " + line for line in certificate_lines(built))
    sched = built.polish
    polish = form == "polish"
    nu = pol.H.shape[0] if polish else m
    feas_arrays, feas_text = _feasibility_parts(pol, n)
    arrays = "\n".join([*(_c_array(name, a, ct) for name, (ct, a) in emit.items()),
                        *(_c_array(f"ln_{k}", a, ct) for k, (ct, a) in feas_arrays.items())])
    fields = ", ".join(f".{k} = {v}" for k, v in names.items())
    if polish:
        nH, nF, nG = pol.norms
        pconst = (f".inv_sqrt_lam = {_g(pol.inv_sqrt_lam)}, .h_first = {_g(pol.h_first)}, "
                  f".gamma = {_g(pol.gamma)}, .nH = {_g(nH)}, .nF = {_g(nF)}, .nG = {_g(nG)}, "
                  f".tri_fac = {_g(pol.tri_fac)}, .dM = {_g(pol.dM)}, .lam_max_M = {_g(pol.lam_max_M)},")
        ng = int(pol.gen.size)
    else:
        pconst, ng = "", 0
    defines = (f"#define LC_STATIC_WORK 1\n#define LC_P {p}\n#define LC_N {n}\n#define LC_NU {nu}\n"
               f"#define LC_M1 {max(m, 1)}\n#define LC_CW {max(dims['cwords'], 1)}\n"
               f"#define LC_POLISH {1 if polish else 0}\n#define LC_PS {max(sched.steps if polish else 1, 1)}")
    region = (_c_array("ln_region_lo", built.region_lo) + "\n" + _c_array("ln_region_hi", built.region_hi))
    return f"""/* lurie_net.c: unrolled MPC network, exported by lurie-cert.
 *
{comment}
 *
 * Layers (row form): zeta = x C1 + c0, v_0 = 0, s = v - clip(v, lo, hi),
 * v+ = v A1 + s B1 + zeta (A1 = K', B1 = ((I-K) D)'); the exit tests, the verified
 * polish and the certificate are in lurie_polish_core.h, the code the batch kernel
 * of lurie-cert runs (lc_eval_one).
 * Define LURIE_NET_EARLY_EXIT=0 for a fixed {built.depth} layers without polish.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include "lurie_net.h"
{defines}
#include "lurie_polish_core.h"

#ifndef LURIE_NET_EARLY_EXIT
#define LURIE_NET_EARLY_EXIT 1
#endif

{arrays}
{region}

static const lc_weights ln_w = {{{fields}}};

static const lc_dims ln_d = {{
    .N = 1, .n = {n}, .p = {p}, .m = {m}, .nu = {nu}, .ng = {ng},
    .depth = {int(built.depth)}, .early = LURIE_NET_EARLY_EXIT, .kzero = {int(const["kzero"])},
    .const_thr = {int(const["const_thr"])}, .certified = {int(built.certified)},
    .pfirst = {sched.first}, .pevery = {sched.every}, .psteps = LURIE_NET_EARLY_EXIT ? {sched.steps if polish else 0} : 0,
    .factor = {_g(const["factor"])}, .factor1 = {_g(const["factor1"])}, .tol = {_g(built.tol)},
    .eb = {_g(built.error_bound if built.certified else np.inf)}, .cheap = 0.0, {pconst}
    .cwords = {dims['cwords']}, .csize = {dims['csize']}, .cper = {dims['cper']}}};

static int ln_last_layers = 0;
static int ln_last_solves = 0;

{feas_text}
int lurie_net_evaluate(const double *x, double *u, double *bound)
{{
    double b = INFINITY;
    int inside = 1, polished = 0, k, feasible;
    int32_t solves = 0;
    for (k = 0; k < {n}; k++)
        if (!(x[k] >= ln_region_lo[k] - 1e-12 && x[k] <= ln_region_hi[k] + 1e-12)) inside = 0;
    ln_last_layers = lc_eval_one(&ln_d, &ln_w, x, inside, u, &b, &polished, &solves);
    ln_last_solves = (int)solves;
    /* every bound above is about the QP of the units: the MPC's only where the state-only
     * conditions hold (proven with their rounding); never a bound elsewhere */
    feasible = ln_feasible(x);
    if (feasible <= 0) b = INFINITY;
    if (bound != NULL) *bound = b;
    if (feasible < 0) return LURIE_NET_INFEASIBLE;
    if (feasible == 0) return LURIE_NET_UNCERTIFIED;
    if (polished) return LURIE_NET_POLISHED;
    return b <= {_g(built.tol)} ? LURIE_NET_CERTIFIED : LURIE_NET_UNCERTIFIED;
}}

int lurie_net_layers(void)
{{
    return ln_last_layers;
}}

int lurie_net_solves(void)
{{
    return ln_last_solves;
}}

void lurie_net_control(const double *x, double *u)
{{
    (void)lurie_net_evaluate(x, u, NULL);
}}
"""


def _float32_constants(built, const, pol):
    """The float32 bound's constants (docs/design-notes.md, 'The float32 export'), rounded up."""
    net = built.net
    n, p = net.n, net.n_units
    u = _U32
    P = 0.5 * (np.asarray(built.P) + np.asarray(built.P).T)
    L = np.linalg.cholesky(P)
    ln = float(np.sqrt(np.linalg.eigvalsh(P)[-1])) * (1 + 1e-9)      # ||L||_2
    kappa = float(np.linalg.norm(np.abs(L), 2)) * (1 + 1e-9)        # || |L| ||_2
    g_norm = _gamma32(p + 3)                                        # a float sum of squares, then sqrt
    terms = 2 * (2 + 2 * n + 6 * p + 1)                             # products of the longest compensated sum
    bounds = np.r_[pol.first_lo, pol.first_hi]
    fin = np.abs(bounds[np.isfinite(bounds)])
    return {
        "FACTOR": _up32(const["factor"] * (1 + 1e-12)),
        "FACTOR1": _up32(const["factor1"] * (1 + 1e-12)),
        "NORM": _up32(1 + g_norm + 1e-12),
        "NORM_R": _up32((_gamma32(p + 2) * kappa + 2 * u * ln) * (1 + g_norm) * (1 + 1e-12)),
        "NORM_E": _up32(ln * (1 + g_norm) * (1 + 1e-12)),
        "C2": _up32(4 * _gamma32(terms) ** 2 * (1 + _gamma32(terms)) + 4 * u * u),
        "U2": _up32(2 * u * (1 + 1e-6)),
        "U4SQ": _up32(4 * u * u * (1 + 1e-6)),
        "PROP": _up32((1 + 4 * u) * (1 + _gamma32(2 * p + 2))),
        "ETA": _up32(terms * 2.0 ** -120),
        "CLIP": _up32(u * (float(fin.max()) if fin.size else 0.0) * 2),
        "FINAL": _up32(1 + 16 * u),
        "TOL": np.float32(built.tol) if float(np.float32(built.tol)) <= built.tol
        else np.nextafter(np.float32(built.tol), np.float32(0)),
    }


def _split32(a):
    """``(hi, lo)`` float32 arrays with hi + lo = a to about 2^-48 relatively (the double weights as float pairs)."""
    a = np.asarray(a, dtype=np.float64)
    hi = a.astype(np.float32)
    with np.errstate(invalid="ignore"):
        lo = np.where(np.isfinite(a), a - hi.astype(np.float64), 0.0).astype(np.float32)
    return hi, lo


def _float32_emit(built, const, pol):
    """The float32 form's arrays: each weight as a float pair hi + lo (L and the input bounds: hi only)."""
    fields = {}
    extra = {}
    if np.asarray(pol.zero_w).size:
        extra = {"zero_S": np.asarray(pol.zero_S, dtype=float), "zero_w": np.asarray(pol.zero_w, dtype=float)}
    if np.asarray(pol.width_units).size:
        fields["width"] = ("int32_t", np.asarray(pol.width_units, dtype=np.int32))
    for k, v in {**_float32_fields(built, const, pol), **extra}.items():
        hi, lo = _split32(v)
        fields[k] = ("float", hi)
        if k not in ("L", "first_lo", "first_hi"):
            fields[k + "_lo"] = ("float", lo)
    return _dedupe(fields)


def _feasibility_text32(pol):
    """The state-only checks in float (compensated, as the bound): 1 proven, 0 undecided, -1 refuted."""
    nz, nw = int(np.asarray(pol.zero_w).size), int(np.asarray(pol.width_units).size)
    body = ["    int proven = 1, k;", "    (void)k;", "    for (k = 0; k < N; k++)",
            "        if (!isfinite(x[k])) return 0;"]
    if nz:
        body += [f"    for (int r = 0; r < {nz}; r++) {{",
                 "        ln_acc acc = {0.0f, 0.0f, 0.0f};",
                 "        float sl, e;",
                 "        ln_add(&acc, 1.0f, W_zero_w[r]);",
                 "        ln_add(&acc, 1.0f, W_zero_w_lo[r]);",
                 "        for (k = 0; k < N; k++) {",
                 "            ln_add(&acc, x[k], W_zero_S[r * N + k]);",
                 "            ln_add(&acc, x[k], W_zero_S_lo[r * N + k]);",
                 "        }",
                 "        sl = acc.p + acc.s;",
                 "        e = U2 * fabsf(sl) + C2 * acc.mag + ETA;",
                 "        if (sl < -e) return -1;",
                 "        if (!(sl >= e)) proven = 0;",
                 "    }"]
    if nw:
        body += [f"    for (int q = 0; q < {nw}; q++) {{",
                 "        const int i = W_width[q];",
                 "        const float t1 = hi[i] - lo[i], t2 = hi2[i] - lo2[i], width = t1 + t2;",
                 "        const float e = 2.0f * dthr[i] + U2 * (fabsf(t1) + fabsf(t2) + fabsf(width));",
                 "        if (width < -e) return -1;",
                 "        if (!(width >= e)) proven = 0;",
                 "    }"]
    body.append("    return proven;")
    return ("/* What the units leave out, from x alone: 1 proven feasible, 0 undecided, -1 infeasible. */\n"
            "static int ln_feasible(const LURIE_NET_REAL *x)\n{\n" + "\n".join(body) + "\n}\n")


def _float32_source(built, const, pol, n, m, p):
    """lurie_net.c of the float32 form: float throughout, no polish, the exit bound with its rounding."""
    comment = "\n".join(" * " + line for line in certificate_lines(built, dtype="float32"))
    kzero = bool(const["kzero"])
    emit, names = _float32_emit(built, const, pol)
    arrays = "\n".join(_c_array(name, a, ct) for name, (ct, a) in emit.items())
    aliases = "\n".join(f"#define W_{k} {v}" for k, v in names.items())
    c = _float32_constants(built, const, pol)
    consts = "\n".join(f"#define {k} {_f(v)}" for k, v in c.items())
    feas = _feasibility_text32(pol)
    a1 = "" if kzero else "                acc += v[k] * W_A1[k * P + i];\n"
    a1c = "" if kzero else ("            ln_add(&acc, w[k], W_A1[k * P + i]);\n"
                            "            ln_add(&acc, w[k], W_A1_lo[k * P + i]);\n")
    return f"""/* lurie_net.c: unrolled MPC network in single precision, exported by lurie-cert.
 *
{comment}
 *
 * Layers (row form, float): zeta = x C1 + c0, v_0 = 0, s = v - clip(v, lo, hi),
 * v+ = v A1 + s B1 + zeta.  When the step ||v+ - v||_P is small enough, the exit
 * test evaluates the residual r = T(w) - w of the exact network (the double weights as
 * float pairs hi + lo) at the iterate w by compensated sums (TwoSum, TwoProduct by
 * fmaf; Ogita, Rump & Oishi 2005, Dot2), with a bound on what is left of its rounding,
 * and bounds |u(w) - u*|_inf <= c/(1-rate) ||r||_P (Banach) plus the output's rounding
 * (docs/design-notes.md, 'The float32 export').  Needs IEEE single precision with
 * round-to-nearest and no reassociation (no -ffast-math).  No polish, no active-set
 * cache: their certificates are derived for double rounding.
 */
#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include "lurie_net.h"

/* the compensated sums need float operations rounded to float, in program order */
#ifdef __FAST_MATH__
#error "lurie_net.c (float32) must not be compiled with -ffast-math: its bound relies on exact TwoSum"
#endif
#if defined(FLT_EVAL_METHOD) && FLT_EVAL_METHOD != 0
#error "lurie_net.c (float32) needs float arithmetic evaluated in float (FLT_EVAL_METHOD 0)"
#endif

#ifndef LURIE_NET_EARLY_EXIT
#define LURIE_NET_EARLY_EXIT 1
#endif

#define N {n}
#define M {m}
#define P {p}
#define DEPTH {int(built.depth)}
{consts}

{arrays}
{aliases}

/* work arrays: static (no variable-length array; not reentrant) */
static float lo[P], hi[P], lo2[P], hi2[P], dthr[P], z[P], v[P], vn[P], s[P];
static float sh[P], sl[P], ds[P], r[P], er[P];

static int ln_last_layers = 0;

typedef struct {{ float p, s, mag; }} ln_acc;   /* p + s: the sum; mag: the sum of |terms| */

static void ln_two_sum(float a, float b, float *x, float *e)   /* x + e = a + b exactly (Knuth) */
{{
    const float t = a + b, z2 = t - a;
    *x = t;
    *e = (a - (t - z2)) + (b - z2);
}}

static void ln_add(ln_acc *c, float a, float b)   /* c += a b, the product split exactly by fmaf */
{{
    const float h = a * b, e = fmaf(a, b, -h);
    float q;
    ln_two_sum(c->p, h, &c->p, &q);
    c->s += q + e;
    c->mag += fabsf(h);
}}

/* The dead zone of w against the exact thresholds (pairs), as a pair sh + sl, and its error. */
static void ln_deadzone(const float *w)
{{
    int i;
    for (i = 0; i < P; i++) {{
        float a, b, c;
        sh[i] = 0.0f;
        sl[i] = 0.0f;
        ds[i] = dthr[i];
        if (!isinf(lo[i])) {{
            ln_two_sum(w[i], -lo[i], &a, &b);
            c = b - lo2[i];
            if (a + c < 0.0f) {{ sh[i] = a; sl[i] = c; }}
            ds[i] += U4SQ * (fabsf(w[i]) + fabsf(lo[i]));
        }}
        if (!isinf(hi[i])) {{
            ln_two_sum(w[i], -hi[i], &a, &b);
            c = b - hi2[i];
            if (a + c > 0.0f) {{ sh[i] = a; sl[i] = c; }}
            ds[i] += U4SQ * (fabsf(w[i]) + fabsf(hi[i]));
        }}
    }}
}}

/* The certified bound at the iterate w, and the first move u from it. */
static float ln_bound(const float *x, const float *w, LURIE_NET_REAL *u)
{{
    float nr = 0.0f, rr = 0.0f, ee = 0.0f, ue = 0.0f;
    int i, k;
    ln_deadzone(w);
    for (i = 0; i < P; i++) {{   /* r = T(w) - w, compensated */
        ln_acc acc = {{0.0f, 0.0f, 0.0f}};
        float prop = 0.0f;
        ln_add(&acc, 1.0f, W_c0[i]);
        ln_add(&acc, 1.0f, W_c0_lo[i]);
        for (k = 0; k < N; k++) {{
            ln_add(&acc, x[k], W_C1[k * P + i]);
            ln_add(&acc, x[k], W_C1_lo[k * P + i]);
        }}
        for (k = 0; k < P; k++) {{
            ln_add(&acc, sh[k], W_B1[k * P + i]);
            ln_add(&acc, sh[k], W_B1_lo[k * P + i]);
            ln_add(&acc, sl[k], W_B1[k * P + i]);
            ln_add(&acc, sl[k], W_B1_lo[k * P + i]);
{a1c}            prop += fabsf(W_B1[k * P + i]) * ds[k];
        }}
        ln_add(&acc, -1.0f, w[i]);
        r[i] = acc.p + acc.s;
        er[i] = U2 * fabsf(r[i]) + C2 * acc.mag + PROP * prop + ETA;
    }}
    for (k = 0; k < P; k++) {{   /* ||L' r||_2, ||r||_2, ||err||_2 */
        float y = 0.0f;
        for (i = k; i < P; i++) y += r[i] * W_L[i * P + k];
        nr += y * y;
        rr += r[k] * r[k];
        ee += er[k] * er[k];
    }}
    for (k = 0; k < M; k++) {{   /* the first move from w, compensated, clipped */
        ln_acc acc = {{0.0f, 0.0f, 0.0f}};
        float prop = 0.0f, uk, e;
        for (i = 0; i < N; i++) {{
            ln_add(&acc, x[i], W_Yf[k * N + i]);
            ln_add(&acc, x[i], W_Yf_lo[k * N + i]);
        }}
        for (i = 0; i < P; i++) {{
            ln_add(&acc, sh[i], W_WfT[i * M + k]);
            ln_add(&acc, sh[i], W_WfT_lo[i * M + k]);
            ln_add(&acc, sl[i], W_WfT[i * M + k]);
            ln_add(&acc, sl[i], W_WfT_lo[i * M + k]);
            prop += fabsf(W_WfT[i * M + k]) * ds[i];
        }}
        uk = acc.p + acc.s;
        e = U2 * fabsf(uk) + C2 * acc.mag + PROP * prop + ETA + CLIP;
        uk = uk < W_first_lo[k] ? W_first_lo[k] : uk;
        u[k] = uk > W_first_hi[k] ? W_first_hi[k] : uk;
        ue = e > ue ? e : ue;
    }}
    return (FACTOR1 * (NORM * sqrtf(nr) + NORM_R * sqrtf(rr) + NORM_E * sqrtf(ee)) + ue) * FINAL;
}}

{feas}
int lurie_net_evaluate(const LURIE_NET_REAL *x, LURIE_NET_REAL *u, LURIE_NET_REAL *bound)
{{
    float b = INFINITY;
    int i, k, j, next = 1, gap = 1, feasible;
    for (i = 0; i < P; i++) {{   /* thresholds (pairs, compensated) and zeta (float, for the layers) */
        ln_acc al = {{0.0f, 0.0f, 0.0f}}, ah = {{0.0f, 0.0f, 0.0f}};
        float zz = W_c0[i];
        ln_add(&al, 1.0f, W_lo0[i]);
        ln_add(&al, 1.0f, W_lo0_lo[i]);
        ln_add(&ah, 1.0f, W_hi0[i]);
        ln_add(&ah, 1.0f, W_hi0_lo[i]);
        for (k = 0; k < N; k++) {{
            if (!isinf(W_lo0[i])) {{
                ln_add(&al, x[k], W_lox[i * N + k]);
                ln_add(&al, x[k], W_lox_lo[i * N + k]);
            }}
            if (!isinf(W_hi0[i])) {{
                ln_add(&ah, x[k], W_hix[i * N + k]);
                ln_add(&ah, x[k], W_hix_lo[i * N + k]);
            }}
            zz += x[k] * W_C1[k * P + i];
        }}
        if (isinf(W_lo0[i])) {{ lo[i] = W_lo0[i]; lo2[i] = 0.0f; al.mag = 0.0f; }}
        else ln_two_sum(al.p, al.s, &lo[i], &lo2[i]);
        if (isinf(W_hi0[i])) {{ hi[i] = W_hi0[i]; hi2[i] = 0.0f; ah.mag = 0.0f; }}
        else ln_two_sum(ah.p, ah.s, &hi[i], &hi2[i]);
        dthr[i] = C2 * (al.mag > ah.mag ? al.mag : ah.mag) + ETA;
        z[i] = zz;
        v[i] = 0.0f;
    }}
    feasible = ln_feasible(x);
    for (j = 1; j <= DEPTH; j++) {{
        const int cap = (j == DEPTH);
        float ss = 0.0f;
        for (i = 0; i < P; i++) {{
            float c = v[i] < lo[i] ? lo[i] : v[i];
            c = c > hi[i] ? hi[i] : c;
            s[i] = v[i] - c;
        }}
        for (i = 0; i < P; i++) {{
            float acc = z[i];
            for (k = 0; k < P; k++) {{
                acc += s[k] * W_B1[k * P + i];
{a1}            }}
            vn[i] = acc;
        }}
        for (k = 0; k < P; k++) {{   /* ||L' d||_2, d = v+ - v: when to test (not a bound) */
            float y = 0.0f;
            for (i = k; i < P; i++) y += (vn[i] - v[i]) * W_L[i * P + k];
            ss += y * y;
        }}
        for (i = 0; i < P; i++) v[i] = vn[i];
        if (cap || (LURIE_NET_EARLY_EXIT && j >= next && FACTOR * sqrtf(ss) <= TOL)) {{
            b = ln_bound(x, v, u);
            ln_last_layers = j;
            if (b <= TOL) break;
            next = j + gap;   /* the float iterate may not get closer: test less often */
            gap *= 2;
        }}
    }}
    if (feasible <= 0) b = INFINITY;   /* the units' QP is the MPC's only where x passes the checks */
    if (bound != NULL) *bound = b;
    if (feasible < 0) return LURIE_NET_INFEASIBLE;
    return b <= TOL ? LURIE_NET_CERTIFIED : LURIE_NET_UNCERTIFIED;
}}

int lurie_net_layers(void)
{{
    return ln_last_layers;
}}

int lurie_net_solves(void)
{{
    return 0;
}}

void lurie_net_control(const LURIE_NET_REAL *x, LURIE_NET_REAL *u)
{{
    (void)lurie_net_evaluate(x, u, NULL);
}}
"""


def _polish_form(built, max_bytes):
    """``(built with the cache that fits, CExport pieces)`` of the polish form, or None if it cannot fit."""
    const, pol, fields, dims = _c_arrays(replace(built, cache=None))
    base = (_array_bytes(_dedupe(fields)[0]) + _array_bytes(_feasibility_parts(pol, built.net.n)[0])
            + 16 * built.net.n)  # + the state-only checks and the region's box
    code = _CODE_BYTES["polish"]
    cache = built.cache
    if max_bytes is not None and code + base > max_bytes:
        return None
    k = 0 if cache is None else cache.n_sets
    if cache is not None and max_bytes is not None:
        tables = _cache_tables(built)
        room = max_bytes - code - base
        lo, hi = 0, cache.n_sets  # the most sets whose tables fit the room left
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if _cache_bytes(cache, tables, mid) <= room:
                lo = mid
            else:
                hi = mid - 1
        k = lo
    kept = _cache_prefix(cache, built.net, k)
    return replace(built, cache=kept), (0 if kept is None else kept.n_sets)


def _cache_tables(built):
    """The C tables of the network's active-set cache (its law certificates attached), or None."""
    if built.cache is None:
        return None
    from .polish import Polisher

    Polisher(built.net, built.cache)  # attaches the law certificates the tables carry
    return built.cache.c_tables()


def c_export(built, *, max_bytes=DEFAULT_MAX_BYTES, dtype="float64") -> CExport:
    """The C export of ``built`` within ``max_bytes`` of code plus constant data.

    float64: the polish form with as many cached active sets as fit (most
    frequent first), else the layers-only form (no polish: its data did
    not fit); float32: the single-precision layers-only form.  The
    certificate is kept in every form.  ``max_bytes=None``: no budget.

    Raises
    ------
    InputError
        Unknown ``dtype`` or a budget that is not a positive integer.
    NotCertifiable
        When even the smallest form does not fit, or ``dtype="float32"``
        for a network without a convergence certificate.
    """
    from .errors import NotCertifiable

    if dtype not in DTYPES:
        raise InputError(f"dtype must be one of {', '.join(DTYPES)}, found {dtype!r}")
    if max_bytes is not None and (int(max_bytes) != max_bytes or max_bytes < 1):
        raise InputError(f"max_bytes must be a positive integer, found {max_bytes!r}")
    if built.depth < 1:
        raise InputError("the network has no layer to export (depth 0)")
    net = built.net
    n, m, p = net.n, net.m, net.n_units
    available = 0 if built.cache is None else built.cache.n_sets
    if dtype == "float32":
        if not built.certified:
            raise NotCertifiable("the float32 export's bound is the a posteriori Lipschitz bound, which needs "
                                 "a convergence certificate; this network has none (export it as float64)")
        from .fasteval import _constants

        const = _constants(built)
        from .polish import Polisher

        pol = Polisher(net)
        source = _float32_source(built, const, pol, n, m, p)
        data = _array_bytes(_float32_emit(built, const, pol)[0])
        form, core, kept, wcet = "float32", None, 0, _wcet_float32(built)
        workspace = _workspace(form, p, n, m, m, 1)
        note = ("single precision throughout, no polish and no cache (their certificates are derived "
                "for double rounding); the bound includes the float32 rounding")
    else:
        # a certified network without polish needs no polish data (its a priori bound covers the region)
        fit = None if (built.certified and not built.polish.steps) else _polish_form(built, max_bytes)
        if fit is None and not built.certified:
            raise NotCertifiable("the network has no convergence certificate: its only certificates are the "
                                 "polish's, whose data does not fit the budget; pass a larger --max-bytes")
        if fit is not None:
            chosen, kept = fit
            const, pol, fields, dims = _c_arrays(chosen)
            emit, names = _dedupe(fields)
            form = "polish"
            tables = None if chosen.cache is None else chosen.cache.c_tables()
            wcet = _wcet_polish(chosen, dims, tables)
            note = (f"layers, certified exit and verified polish; {kept} of {available} cached active sets "
                    "(most frequent first)")
            nu = pol.H.shape[0]
        else:
            chosen, kept = replace(built, cache=None, polish=replace(built.polish, steps=0)), 0
            const, pol, fields = _layers_arrays(built)
            dims = {"cwords": 1, "csize": 0, "cper": 0}
            emit, names = _dedupe(fields)
            form = "layers"
            wcet = _wcet_layers(built)
            note = ("layers, certified exit and the a priori bound only: " + (
                "the network has no polish" if not built.polish.steps else "the polish's data does not fit the budget"))
            nu = m
        source = _core_source(chosen, form, pol, const, names, emit, dims, n, m, p)
        data = _array_bytes(emit) + _array_bytes(_feasibility_parts(pol, n)[0]) + 16 * n
        core = (Path(__file__).with_name("_polish_core.h")).read_text()
        workspace = _workspace(form, p, n, nu, m, dims["cwords"])
    code = _CODE_BYTES[form]
    if max_bytes is not None and code + data > max_bytes:
        raise NotCertifiable(f"the export needs about {code + data} bytes of code and constant data "
                             f"({data} of data, in its smallest form '{form}'), more than the budget of "
                             f"{max_bytes} bytes; pass a larger --max-bytes")
    stack = _FRAME_BYTES * _CHAIN[form]
    sizes = {"code": code, "data": data, "workspace": workspace, "stack": stack}
    header = _header(built, form, dtype, m, n, p, sizes, wcet, note)
    return CExport(header=header, source=source, core=core, form=form, dtype=dtype, max_bytes=max_bytes,
                   code_bytes=code, data_bytes=data, workspace_bytes=workspace, stack_bytes=stack, wcet=wcet,
                   cached_sets=kept, cache_sets_available=available)


def _float32_fields(built, const, pol):
    net, m = built.net, built.net.m
    out = {"B1": const["B1"], "C1": const["C1"], "c0": const["c0"], "L": const["L"], "lo0": net.lo0,
           "lox": net.lox, "hi0": net.hi0, "hix": net.hix, "Yf": np.asarray(net.Yf)[:m],
           "WfT": np.asarray(net.Wf)[:m].T, "first_lo": pol.first_lo, "first_hi": pol.first_hi}
    if not const["kzero"]:
        out["A1"] = const["A1"]
    return out


def c_source(built, *, max_bytes=None, dtype="float64") -> tuple[str, str, str | None]:
    """``(header, source, core)`` text of the C export (``core``: ``lurie_polish_core.h``, None for float32).

    No footprint budget unless ``max_bytes`` is given, as :func:`export_c`.
    """
    ex = c_export(built, max_bytes=max_bytes, dtype=dtype)
    return ex.header, ex.source, ex.core


def mean_work(built, export, *, samples=1000, seed=0) -> dict:
    """Measured mean work of the network file and of its export, on random states of the region.

    The export's polish (its cache cut to the budget, or dropped) is run by
    :func:`lurie_cert.fasteval.evaluate_batch`; flops per layer and per
    solve are those of the worst-case count.  Measured, on the samples only.
    """
    from .fasteval import evaluate_batch

    X = np.random.default_rng(seed).uniform(built.region_lo, built.region_hi, (int(samples), built.net.n))
    net = built.net
    p = net.n_units
    kzero = not np.any(built.gain)
    layer = _layer_flops(p, kzero, built.certified)
    solve = _solve_flops(p)

    def run(b, dtype, polish):
        r = evaluate_batch(b, X, dtype=dtype, polish=polish)
        lm, sm = float(np.mean(r.layers)), float(np.mean(r.solves)) if polish else 0.0
        return {"layers_mean": lm, "solves_mean": sm, "flops_mean": lm * layer + sm * solve,
                "certified": float(np.mean(r.bound <= built.tol))}

    full = run(built, np.float64, True)
    if export.form == "polish":
        ex = run(replace(built, cache=_cache_prefix(built.cache, net, export.cached_sets)), np.float64, True)
    elif export.form == "layers":
        ex = run(built, np.float64, False)
    else:
        ex = run(built, np.float32, False)
    return {"states": int(samples), "seed": int(seed), "network_file": full, "export": ex,
            "flops_ratio": ex["flops_mean"] / full["flops_mean"] if full["flops_mean"] > 0 else 1.0,
            "note": "measured on random states of the region (evaluate_batch; float32: its float32 layers, "
                    "whose exit test is the kernel's, not the export's rounding-aware one)"}


def _out_dir(path):
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a directory")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{out}: parent directory {parent} does not exist")
    return out


def _write_all(files):
    """Write ``{path: text or bytes}`` so that either every file appears or none does."""
    tmps = []
    try:
        for path, content in files.items():
            tmp = temp_beside(path)  # the user's umask, as every other output
            tmps.append((tmp, path))
            with open(tmp, "wb") as fh:
                fh.write(content.encode() if isinstance(content, str) else content)
        for tmp, path in tmps:
            os.replace(tmp, path)
    finally:
        for tmp, _ in tmps:
            if os.path.exists(tmp):
                os.unlink(tmp)


def write_c(export, out_dir) -> tuple[Path, Path]:
    """Write a :class:`CExport`'s files into ``out_dir`` (created if its parent exists): either all or none.

    Returns the paths of ``lurie_net.h`` and ``lurie_net.c`` (``lurie_polish_core.h`` beside them
    unless the form is float32).
    """
    out = _out_dir(out_dir)
    created = not out.exists()
    out.mkdir(exist_ok=True)
    h, c, k = out / "lurie_net.h", out / "lurie_net.c", out / "lurie_polish_core.h"
    files = {h: export.header, c: export.source}
    if export.core is not None:
        files[k] = export.core
    try:
        _write_all(files)
    except OSError as exc:
        if created:
            try:
                out.rmdir()
            except OSError:
                pass
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    return h, c


def export_c(built, out_dir, *, max_bytes=None, dtype="float64") -> tuple[Path, Path]:
    """Write the C export of ``built`` into ``out_dir``; returns the paths of the header and the source.

    As :func:`c_export`, but with no footprint budget unless ``max_bytes`` is
    given (the whole network file, as evaluate runs it); ``lurie-cert export``
    applies :data:`DEFAULT_MAX_BYTES`.
    """
    return write_c(c_export(built, max_bytes=max_bytes, dtype=dtype), out_dir)


# --------------------------------------------------------------------------
# ONNX
# --------------------------------------------------------------------------

def _need_onnx():
    try:
        import onnx  # noqa: F401
        from onnx import TensorProto, helper, numpy_helper  # noqa: F401
    except ImportError:
        raise InputError("ONNX export needs the optional package onnx: pip install "
                         "'lurie-cert[export]'") from None
    return onnx


def onnx_model(built, *, opset=17) -> onnx.ModelProto:
    """The network as an ``onnx.ModelProto`` (float64, unrolled to the a priori depth)."""
    onnx = _need_onnx()
    from onnx import TensorProto, helper, numpy_helper

    net = built.net
    n, m = net.n, net.m
    A1, B1, C1, c0 = built.layer_matrices(dtype=np.float64)
    Yf, Wf = _first_rows(built)
    kzero = not np.any(built.gain)
    state_thr = net.state_dependent
    inits = {"C1": C1, "c0": c0, "B1": B1, "YfT": Yf.T, "WfT": Wf.T}
    if not kzero:
        inits["A1"] = A1
    nodes = [helper.make_node("Gemm", ["x", "C1", "c0"], ["zeta"], name="zeta")]
    if state_thr:
        # rows of infinite thresholds stay infinite (as BuiltNetwork's thresholds)
        lox = np.where(np.isinf(net.lo0)[:, None], 0.0, net.lox)
        hix = np.where(np.isinf(net.hi0)[:, None], 0.0, net.hix)
        inits.update(loxT=lox.T, lo0=np.asarray(net.lo0), hixT=hix.T, hi0=np.asarray(net.hi0))
        nodes += [helper.make_node("Gemm", ["x", "loxT", "lo0"], ["lo"], name="lo"),
                  helper.make_node("Gemm", ["x", "hixT", "hi0"], ["hi"], name="hi")]
    else:
        inits.update(lo=np.asarray(net.lo0), hi=np.asarray(net.hi0))
    nodes.append(helper.make_node("Sub", ["zeta", "zeta"], ["v0"], name="v0"))

    def deadzone(v, tag):
        nodes.extend([helper.make_node("Max", [v, "lo"], [f"lo_{tag}"], name=f"max{tag}"),
                      helper.make_node("Min", [f"lo_{tag}", "hi"], [f"clip_{tag}"], name=f"min{tag}"),
                      helper.make_node("Sub", [v, f"clip_{tag}"], [f"s{tag}"], name=f"sigma{tag}")])
        return f"s{tag}"

    v = "v0"
    for j in range(1, built.depth + 1):
        s = deadzone(v, j - 1)
        if kzero:
            nodes.append(helper.make_node("Gemm", [s, "B1", "zeta"], [f"v{j}"], name=f"layer{j}"))
        else:
            nodes += [helper.make_node("MatMul", [v, "A1"], [f"k{j}"], name=f"gain{j}"),
                      helper.make_node("Gemm", [s, "B1", f"k{j}"], [f"t{j}"], name=f"layer{j}"),
                      helper.make_node("Add", [f"t{j}", "zeta"], [f"v{j}"], name=f"bias{j}")]
        v = f"v{j}"
    s = deadzone(v, "out")
    # the first move clipped onto the input bounds (never farther from u*, which lies in them)
    from .polish import Polisher

    pol = Polisher(net)
    inits.update(u_lo=pol.first_lo, u_hi=pol.first_hi)
    nodes += [helper.make_node("MatMul", ["x", "YfT"], ["ux"], name="u_state"),
              helper.make_node("MatMul", [s, "WfT"], ["us"], name="u_units"),
              helper.make_node("Add", ["ux", "us"], ["u_raw"], name="u_raw"),
              helper.make_node("Max", ["u_raw", "u_lo"], ["u_up"], name="u_clip_lo"),
              helper.make_node("Min", ["u_up", "u_hi"], ["u"], name="u")]
    graph = helper.make_graph(
        nodes, "lurie_net",
        [helper.make_tensor_value_info("x", TensorProto.DOUBLE, ["batch", n])],
        [helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["batch", m])],
        initializer=[numpy_helper.from_array(np.ascontiguousarray(a, dtype=np.float64), name=k)
                     for k, a in inits.items()])
    model = helper.make_model(graph, producer_name="lurie-cert",
                              opset_imports=[helper.make_opsetid("", opset)])
    model.doc_string = ("Unrolled MPC network at its fixed depth (no early exit, no polish: a batch graph "
                        "has no per-row exit).\n" + "\n".join(certificate_lines(built)))
    meta = {"claim": built.claim, "rate": built.rate, "depth": built.depth, "tol": built.tol,
            "error_bound": built.error_bound, "region_lo": list(map(float, built.region_lo)),
            "region_hi": list(map(float, built.region_hi)), "formulation": net.formulation,
            "scaling": net.scaling, "early_exit": False, "polish": False}
    helper.set_model_props(model, {k: json.dumps(v) for k, v in meta.items()})
    onnx.checker.check_model(model)
    return model


def export_onnx(built, out) -> Path:
    """Write the ONNX model to ``out`` (a ``.onnx`` file, or a directory); returns the path."""
    out = Path(out)
    if out.suffix.lower() != ".onnx":
        out = _out_dir(out) / "lurie_net.onnx"
        target_dir = out.parent
    else:
        target_dir = out.parent if str(out.parent) else Path(".")
        if not target_dir.is_dir():
            raise InputError(f"{out}: directory {target_dir} does not exist")
        if out.is_dir():
            raise InputError(f"{out}: is a directory")
    model = onnx_model(built)
    created = not target_dir.exists()
    target_dir.mkdir(exist_ok=True)
    try:
        _write_all({out: model.SerializeToString()})
    except OSError as exc:
        if created:
            try:
                target_dir.rmdir()
            except OSError:
                pass
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    return out
