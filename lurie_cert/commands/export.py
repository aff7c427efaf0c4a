"""``lurie-cert export NET.npz --format c|onnx --out PATH``."""

from ..errors import InputError
from . import Outcome
from ._common import add_json, require_network_file

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser(
        "export", help="export a built network as C (lurie_net.h/.c) or ONNX",
        description="Export a certified network file. C: DIR/lurie_net.h and DIR/lurie_net.c (C99, "
                    "no dynamic memory, libm only; entry point lurie_net_control(x, u); the "
                    "certificate is in the header comment). ONNX: a float64 model x -> u unrolled "
                    "to the a priori depth (needs pip install 'lurie-cert[export]').")
    p.add_argument("target", metavar="NET.npz", help="network file from 'lurie-cert build'")
    p.add_argument("--format", required=True, choices=("c", "onnx"), help="output format (required)")
    p.add_argument("--out", required=True, metavar="DIR|FILE.onnx",
                   help="C: output directory (created if its parent exists); ONNX: a .onnx file or a directory "
                        "(required)")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    from ..export import export_c, export_onnx
    from ..netfile import load_network

    if args.format == "onnx":
        from ..export import _need_onnx

        _need_onnx()  # before loading anything: a missing extra is a one-line error
    require_network_file(args.target)
    built = load_network(args.target)
    if built.region is not None and built.region.kind != "box":
        from ..errors import NotCertifiable

        # the exported code tests membership in the box region_lo..region_hi only; over the bounding
        # box of a polytope or an ellipsoid it would apply the a priori bound outside the region
        raise NotCertifiable(f"{args.target}: the network is certified over {built.region.describe()}; the "
                             "exported code can only test a box, so it is not exported (build over a box)")
    if args.format == "c":
        h, c = export_c(built, args.out)
        files = [str(h), str(c)]
    elif args.format == "onnx":
        files = [str(export_onnx(built, args.out))]
    else:  # argparse already refuses; keep the library call safe too
        raise InputError(f"--format must be c or onnx, found {args.format!r}")
    cert = built.certified  # a "measured" network (no convergence certificate) has no rate or bound
    data = {"status": "ok", "reason": None, "format": args.format, "files": files, "claim": built.claim,
            "depth": int(built.depth), "rate": float(built.rate) if cert else None,
            "tol": float(built.tol), "error_bound": float(built.error_bound) if cert else None,
            "early_exit": args.format == "c"}
    what = (f"the certified network ({built.depth} layers, rate {built.rate:.6g}, tolerance {built.tol:.3g})"
            if cert else f"the network (no convergence certificate: cap {built.depth} layers measured on "
                         f"samples, tolerance {built.tol:.3g} certified per state at run time)")
    text = f"exported {what} as {args.format.upper()}: " + ", ".join(files)
    return Outcome(0, data, text)
