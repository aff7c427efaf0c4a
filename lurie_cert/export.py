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
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["c_source", "export_c", "onnx_model", "export_onnx", "certificate_lines", "FORMATS"]

FORMATS = ("c", "onnx")


def _first_rows(built):
    net = built.net
    return np.asarray(net.Yf)[: net.m], np.asarray(net.Wf)[: net.m]


def certificate_lines(built):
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
    sched = built.polish
    lines.append(f"verified polish: from layer {sched.first}, every {sched.every}, up to {sched.steps} "
                 "active-set solves; a point is accepted only with its duality-gap bound <= the tolerance"
                 if sched.steps else "verified polish: off")
    return lines


# --------------------------------------------------------------------------
# C
# --------------------------------------------------------------------------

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


def _c_array(name, a, ctype="double"):
    a = np.asarray(a).reshape(-1)
    fmt = _g if ctype == "double" else ((lambda v: f"{int(v)}ULL") if ctype == "uint64_t"
                                        else (lambda v: str(int(v))))
    if a.size == 0:
        a = np.zeros(1)
    body = ",\n    ".join(", ".join(fmt(v) for v in a[i:i + 8]) for i in range(0, a.size, 8))
    return f"static const {ctype} {name}[{a.size}] = {{\n    {body}\n}};"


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
        "first_lo": pol.first_lo, "first_hi": pol.first_hi, "LH": pol.LH, "sqrt_Mii": pol.sqrt_Mii, "region_lo": built.region_lo,
        "region_hi": built.region_hi,
    }
    i32 = {"var": pol.var, "gen": pol.gen if pol.gen.size else np.zeros(1), "has_lower": pol.has_lower}
    other = {}  # the active-set cache (lurie_cert.polish.ActiveSetCache.c_tables)
    if built.cache is not None:
        t = built.cache.c_tables()
        f64["claw"] = t["claw"]
        f64["ccert"] = t["ccert"]
        i32.update(ctable=t["ctable"], clists=t["clists"])
        other = {"ckeys": ("uint64_t", t["ckeys"]), "csets": ("int8_t", t["csets"]),
                 "claw_off": ("int64_t", t["claw_off"]), "ccert_off": ("int64_t", t["ccert_off"]), "cdims": (int(t["cwords"]), int(t["csize"]),
                                                                  int(t["cper"]))}
    return const, pol, f64, i32, other


def c_source(built):
    """``(header, source, core)`` text of the C export (``core`` is ``lurie_polish_core.h``)."""
    net = built.net
    n, m, p = net.n, net.m, net.n_units
    const, pol, f64, i32, other = _c_arrays(built)
    cwords, csize, cper = other.pop("cdims", (1, 0, 0))
    sched = built.polish
    comment = "\n".join(" * " + line for line in certificate_lines(built))
    header = f"""/* lurie_net.h: unrolled MPC network, exported by lurie-cert.
 *
{comment}
 *
 * Entry points (no dynamic memory, no dependency but libm; C99):
 *   lurie_net_control(x, u)           first control move u[{m}] at state x[{n}]
 *   lurie_net_evaluate(x, u, bound)   the same; returns the status below and, if
 *                                     bound != NULL, the certified bound on
 *                                     |u - u*|_inf at x (INFINITY if none)
 * Status: LURIE_NET_CERTIFIED (bound <= tolerance, by the network's certificate),
 * LURIE_NET_POLISHED (certified exact by the verified polish), or
 * LURIE_NET_UNCERTIFIED (no bound within the tolerance at the cap: fall back to an
 * exact QP solve of your own; u is then the network's output, inside the input bounds).
 */
#ifndef LURIE_NET_H
#define LURIE_NET_H

#define LURIE_NET_N {n}
#define LURIE_NET_M {m}
#define LURIE_NET_UNITS {p}
#define LURIE_NET_DEPTH {built.depth}
#define LURIE_NET_TOL {_g(built.tol)}

#define LURIE_NET_CERTIFIED 0
#define LURIE_NET_POLISHED 1
#define LURIE_NET_UNCERTIFIED 2

#ifdef __cplusplus
extern "C" {{
#endif

void lurie_net_control(const double *x, double *u);
int lurie_net_evaluate(const double *x, double *u, double *bound);
int lurie_net_layers(void);

#ifdef __cplusplus
}}
#endif

#endif /* LURIE_NET_H */
"""
    arrays = [_c_array(f"ln_{k}", v) for k, v in f64.items()]
    arrays += [_c_array(f"ln_{k}", v, "int32_t") for k, v in i32.items()]
    arrays += [_c_array(f"ln_{k}", v, ct) for k, (ct, v) in other.items()]
    nH, nF, nG = pol.norms
    fields = ", ".join(f".{k} = ln_{k}" for k in f64 if not k.startswith("region"))
    fields += ", " + ", ".join(f".{k} = ln_{k}" for k in [*i32, *other])
    source = f"""/* lurie_net.c: unrolled MPC network, exported by lurie-cert.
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
#include "lurie_polish_core.h"

#ifndef LURIE_NET_EARLY_EXIT
#define LURIE_NET_EARLY_EXIT 1
#endif

{chr(10).join(arrays)}

static const lc_weights ln_w = {{{fields}}};

static int ln_last_layers = 0;

int lurie_net_evaluate(const double *x, double *u, double *bound)
{{
    const lc_dims d = {{
        .N = 1, .n = {n}, .p = {p}, .m = {m}, .nu = {pol.H.shape[0]}, .ng = {int(pol.gen.size)},
        .depth = {int(built.depth)}, .early = LURIE_NET_EARLY_EXIT, .kzero = {int(const["kzero"])},
        .const_thr = {int(const["const_thr"])}, .certified = {int(built.certified)},
        .pfirst = {sched.first}, .pevery = {sched.every}, .psteps = LURIE_NET_EARLY_EXIT ? {sched.steps} : 0,
        .factor = {_g(const["factor"])}, .factor1 = {_g(const["factor1"])}, .tol = {_g(built.tol)},
        .eb = {_g(built.error_bound if built.certified else np.inf)}, .cheap = 0.0,
        .inv_sqrt_lam = {_g(pol.inv_sqrt_lam)}, .h_first = {_g(pol.h_first)}, .gamma = {_g(pol.gamma)},
        .nH = {_g(nH)}, .nF = {_g(nF)}, .nG = {_g(nG)}, .tri_fac = {_g(pol.tri_fac)},
        .dM = {_g(pol.dM)}, .lam_max_M = {_g(pol.lam_max_M)},
        .cwords = {cwords}, .csize = {csize}, .cper = {cper}}};
    double b = INFINITY;
    int inside = 1, polished = 0, k;
    int32_t solves = 0;
    for (k = 0; k < {n}; k++)
        if (!(x[k] >= ln_region_lo[k] - 1e-12 && x[k] <= ln_region_hi[k] + 1e-12)) inside = 0;
    ln_last_layers = lc_eval_one(&d, &ln_w, x, inside, u, &b, &polished, &solves);
    if (bound != NULL) *bound = b;
    if (polished) return LURIE_NET_POLISHED;
    return b <= {_g(built.tol)} ? LURIE_NET_CERTIFIED : LURIE_NET_UNCERTIFIED;
}}

int lurie_net_layers(void)
{{
    return ln_last_layers;
}}

void lurie_net_control(const double *x, double *u)
{{
    (void)lurie_net_evaluate(x, u, NULL);
}}
"""
    core = (Path(__file__).with_name("_polish_core.h")).read_text()
    return header, source, core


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
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".lurie-", suffix=path.suffix)
            with os.fdopen(fd, "wb") as fh:
                fh.write(content.encode() if isinstance(content, str) else content)
            tmps.append((tmp, path))
        for tmp, path in tmps:
            os.replace(tmp, path)
    finally:
        for tmp, _ in tmps:
            if os.path.exists(tmp):
                os.unlink(tmp)


def export_c(built, out_dir):
    """Write ``lurie_net.h``, ``lurie_net.c`` and ``lurie_polish_core.h`` into ``out_dir``.

    Returns the paths of the header and the source.  ``out_dir`` is created
    if its parent exists.
    """
    out = _out_dir(out_dir)
    header, source, core = c_source(built)
    created = not out.exists()
    out.mkdir(exist_ok=True)
    h, c, k = out / "lurie_net.h", out / "lurie_net.c", out / "lurie_polish_core.h"
    try:
        _write_all({h: header, c: source, k: core})
    except OSError as exc:
        if created:
            try:
                out.rmdir()
            except OSError:
                pass
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    return h, c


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


def onnx_model(built, *, opset=17):
    """The network as an ``onnx.ModelProto`` (float64, unrolled to the a priori depth)."""
    onnx = _need_onnx()
    from onnx import TensorProto, helper, numpy_helper

    net = built.net
    n, m = net.n, net.m
    A1, B1, C1, c0 = built.layer_matrices(np.float64)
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


def export_onnx(built, out):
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
