"""``lurie-cert kernel``: which compiled evaluation kernel loads here, and the opt-in rebuild."""

from . import Outcome
from ._common import add_json

__all__ = ["register", "run"]


def register(sub):
    p = sub.add_parser(
        "kernel", help="show the compiled evaluation kernel, or rebuild it for this machine",
        description="Show which compiled kernel 'evaluate NET.npz' uses (the one built with the package, or "
                    "one rebuilt here), its SIMD variant, or why none loads. With --rebuild, compile it with "
                    "the system C compiler ($CC, e.g. CC='ccache gcc'; else cc or gcc) into a directory you "
                    "own ($LURIE_CERT_CACHE, else $XDG_CACHE_HOME/lurie-cert, else ~/.cache/lurie-cert; "
                    "created mode 0700). Nothing is compiled unless asked.")
    p.add_argument("--rebuild", action="store_true", help="compile the kernel into the user kernel directory")
    p.add_argument("--native", action="store_true",
                   help="(with --rebuild) compile for this CPU only (-march=native) instead of the portable "
                        "build with SIMD variants chosen at load time")
    p.add_argument("--force", action="store_true",
                   help="(with --rebuild) retry a compilation that failed before with the same compiler and flags")
    add_json(p)
    p.set_defaults(func=run)


def run(args):
    from ..errors import InputError, KernelUnavailable
    from ..kernel import kernel_status, rebuild_kernel

    if (args.native or args.force) and not args.rebuild:
        raise InputError("--native and --force apply to --rebuild only")
    status = rebuild_kernel(native=args.native, force=args.force) if args.rebuild else kernel_status()
    if not status["available"]:  # an environment failure: exit 3, status environment_error
        raise KernelUnavailable(f"no C kernel: {status['reason']} ('evaluate' runs the numpy backend)")
    text = f"C kernel: {status['path']} (ABI {status['abi']}, {status['simd']})"
    if args.rebuild:
        text = f"rebuilt the kernel: {text}"
    return Outcome(0, {"status": "ok", "reason": None, **status}, text, notes=list(status["notes"]))
