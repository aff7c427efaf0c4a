"""``lurie-cert export NET.npz --format c|onnx --out PATH [--max-bytes B] [--dtype float64|float32]``."""

from ..errors import InputError
from . import Outcome
from ._common import add_json, require_network_file

__all__ = ["register", "run"]


def register(sub):
    from ..export import DEFAULT_MAX_BYTES, DTYPES

    p = sub.add_parser(
        "export", help="export a built network as C (lurie_net.h/.c) or ONNX",
        description="Export a certified network file. C: DIR/lurie_net.h and DIR/lurie_net.c (C99, "
                    "no dynamic memory, no variable-length array, no recursion, libm only; entry point "
                    "lurie_net_control(x, u); the certificate, the footprint and the certified worst case "
                    "are in the header). ONNX: a float64 model x -> u unrolled to the a priori depth "
                    "(needs pip install 'lurie-cert[export]').")
    p.add_argument("target", metavar="NET.npz", help="network file from 'lurie-cert build'")
    p.add_argument("--format", required=True, choices=("c", "onnx"), help="output format (required)")
    p.add_argument("--out", required=True, metavar="DIR|FILE.onnx",
                   help="C: output directory (created if its parent exists); ONNX: a .onnx file or a directory "
                        "(required)")
    p.add_argument("--max-bytes", type=int, default=DEFAULT_MAX_BYTES, metavar="B",
                   help="C: budget for code plus constant data, in bytes; the active-set cache keeps its most "
                        "frequent sets that fit, and the polish is dropped if its data does not fit "
                        f"(default: {DEFAULT_MAX_BYTES}, 256 KiB: half the flash of a small controller)")
    p.add_argument("--dtype", choices=DTYPES, default="float64",
                   help="C: arithmetic (float32: single precision throughout, its bound includes the float32 "
                        "rounding; default: float64)")
    p.add_argument("--samples", type=int, default=1000,
                   help="C: random states of the region on which the export's mean work is measured "
                        "(default: 1000; 0: not measured)")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    from ..export import c_export, export_onnx, mean_work, write_c
    from ..netfile import load_network

    if args.format == "onnx":
        from ..export import _need_onnx

        _need_onnx()  # before loading anything: a missing extra is a one-line error
    if args.max_bytes is not None and args.max_bytes < 1:
        raise InputError(f"--max-bytes must be positive, found {args.max_bytes}")
    if args.samples < 0:
        raise InputError(f"--samples must be >= 0, found {args.samples}")
    require_network_file(args.target)
    built = load_network(args.target)
    if built.region is not None and built.region.kind != "box":
        from ..errors import NotCertifiable

        # the exported code tests membership in the box region_lo..region_hi only; over the bounding
        # box of a polytope or an ellipsoid it would apply the a priori bound outside the region
        raise NotCertifiable(f"{args.target}: the network is certified over {built.region.describe()}; the "
                             "exported code can only test a box, so it is not exported (build over a box)")
    extra, text_extra = {}, ""
    if args.format == "c":
        ex = c_export(built, max_bytes=args.max_bytes, dtype=args.dtype)
        h, c = write_c(ex, args.out)
        files = [str(h), str(c)]
        extra = ex.to_json()
        if args.samples:
            extra["mean_work"] = mean_work(built, ex, samples=args.samples)
        w = ex.wcet
        text_extra = (f"\n  form {ex.form} ({ex.dtype}), {ex.cached_sets} of {ex.cache_sets_available} cached sets; "
                      f"code <= {ex.code_bytes} + data {ex.data_bytes} bytes (budget {ex.max_bytes}), "
                      f"stack <= {ex.stack_bytes}, static workspace {ex.workspace_bytes}"
                      f"\n  certified worst case per call: {w['layers']} layers, {w['solves']} solves, "
                      f"{w['flops']} flops")
        if args.samples:
            mw = extra["mean_work"]
            text_extra += (f"\n  measured mean on {mw['states']} random states of the region: "
                           f"{mw['export']['layers_mean']:.2f} layers, {mw['export']['solves_mean']:.2f} solves "
                           f"(the network file with its whole cache: {mw['network_file']['layers_mean']:.2f}, "
                           f"{mw['network_file']['solves_mean']:.2f}); work x{mw['flops_ratio']:.3g}")
    elif args.format == "onnx":
        files = [str(export_onnx(built, args.out))]
    else:  # argparse already refuses; keep the library call safe too
        raise InputError(f"--format must be c or onnx, found {args.format!r}")
    cert = built.certified  # a "measured" network (no convergence certificate) has no rate or bound
    data = {"status": "ok", "reason": None, "format": args.format, "files": files, "claim": built.claim,
            "depth": int(built.depth), "rate": float(built.rate) if cert else None,
            "tol": float(built.tol), "error_bound": float(built.error_bound) if cert else None,
            "early_exit": args.format == "c", **extra}
    what = (f"the certified network ({built.depth} layers, rate {built.rate:.6g}, tolerance {built.tol:.3g})"
            if cert else f"the network (no convergence certificate: cap {built.depth} layers measured on "
                         f"samples, tolerance {built.tol:.3g} certified per state at run time)")
    text = f"exported {what} as {args.format.upper()}: " + ", ".join(files) + text_extra
    return Outcome(0, data, text)
