"""Pieces shared by several subcommands."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import load_matrix

__all__ = ["require_network_file", "check_destination", "add_json", "add_soft", "soft_problem", "gain_option",
           "gain_value", "parse_gain",
           "parse_box", "add_region", "state_region", "fmt_matrix"]


def require_network_file(path) -> None:
    """Refuse, naming the kind of file, anything but a network file where one is needed."""
    from ..io import lurie_cert_file_kind

    kind = lurie_cert_file_kind(path)
    if kind == "network file" or not Path(path).is_file():
        return  # the loader says what is wrong with a missing or broken network file
    if kind is not None:
        raise InputError(f"{path}: this is a {kind}, not a network file (make one with 'lurie-cert build')")
    if Path(path).suffix.lower() in (".toml", ".mat", ".npz"):
        raise InputError(f"{path}: this is a problem file, not a network file: make one with "
                         f"'lurie-cert build {path} --tol TOL --state-box lo:hi,... --out NET.npz'")


def check_destination(path, suffixes, flag) -> None:
    """Refuse a bad output path before any work, so nothing is half written."""
    if path is None:
        return
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise InputError(f"{flag} {path}: must end in {' or '.join(suffixes)}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{flag} {path}: directory {parent} does not exist")
    if p.is_dir():
        raise InputError(f"{flag} {path}: is a directory")


def add_json(parser):
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def add_soft(parser):
    parser.add_argument("--soft", type=float, metavar="WEIGHT",
                        help="make the state bounds soft, penalised by WEIGHT * s^2 (lurie_cert.mpc.soften): "
                             "the network of the soft MPC, with no more units than variables (default: hard "
                             "bounds)")


def soft_problem(problem, weight):
    """The problem, or its softened QP (``--soft WEIGHT``)."""
    if weight is None:
        return problem
    from ..mpc import soften

    qp, k = soften(problem, weight)
    if k == 0:
        raise InputError("--soft: the problem has no state or general bounds to soften")
    return qp


def gain_option(value):
    """``--gain`` as given: a :class:`~lurie_cert.gainfile.GainFile` when it names a gain file
    (``synthesize --out K.npz``, which carries its scaling), else the text itself."""
    from ..gainfile import is_gain_file, load_gain

    if value is not None and is_gain_file(value):
        return load_gain(value)
    return value


def gain_value(value):
    """``--gain`` text as library data: None, a number, or the matrix of a bare .npy/.csv file.

    (A gain file is read by :func:`gain_option`.)  The shape is checked by
    the library against the network's unit count.
    """
    if value is None:
        return None
    try:
        k = float(value)
    except ValueError:
        from pathlib import Path

        if not Path(value).exists():
            raise InputError(f"--gain {value}: neither a number nor an existing .npy/.csv file") from None
        K = load_matrix(value, name="gain")
        if not np.all(np.isfinite(K)):
            raise InputError(f"{value}: the gain contains NaN or inf") from None
        if K.ndim == 2 and 1 in K.shape:
            K = K.reshape(-1)  # a row or a column: the diagonal of K
        return K
    if not np.isfinite(k):
        raise InputError(f"--gain {value}: must be finite")
    return k


def parse_gain(value, n_units):
    """``--gain``: a number (K = number·I) or a bare .npy/.csv matrix file (no scaling attached)."""
    from ..network import as_gain

    if value is None:
        return np.zeros((n_units, n_units))
    try:
        k = float(value)
    except ValueError:
        from pathlib import Path

        from ..gainfile import is_gain_file

        if not Path(value).exists():
            raise InputError(f"--gain {value}: neither a number nor an existing .npy/.csv file") from None
        if is_gain_file(value):
            raise InputError(f"--gain {value}: a gain file carries the row scaling it was synthesised for, "
                             "and only 'certify --gain' reads it; here give a number or a bare .npy/.csv "
                             "matrix (np.load(FILE)['K'])") from None
        K = load_matrix(value, name="gain")
        if not np.all(np.isfinite(K)):
            raise InputError(f"{value}: the gain contains NaN or inf") from None
        if K.ndim == 2 and 1 in K.shape and K.size == n_units:
            K = K.reshape(-1)
        try:
            return as_gain(K, n_units)
        except InputError as exc:
            raise InputError(f"--gain {value}: {exc} (the network has {n_units} units)") from None
    if not np.isfinite(k):
        raise InputError(f"--gain {value}: must be finite")
    return k * np.eye(n_units)


def parse_box(text, n):
    """``--state-box "lo:hi,lo:hi,..."`` -> (lo, hi) arrays of length n."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != n:
        raise InputError(f"--state-box needs {n} intervals (one per state), found {len(parts)}")
    lo, hi = [], []
    for i, p in enumerate(parts):
        bits = p.split(":")
        if len(bits) != 2:
            raise InputError(f"--state-box interval {i + 1} {p!r} must be lo:hi")
        try:
            a, b = float(bits[0]), float(bits[1])
        except ValueError:
            raise InputError(f"--state-box interval {i + 1} {p!r} is not numeric") from None
        if not (np.isfinite(a) and np.isfinite(b)):
            raise InputError(f"--state-box interval {i + 1} {p!r} must be finite")
        if a > b:
            raise InputError(f"--state-box interval {i + 1} {p!r} has lo > hi")
        lo.append(a)
        hi.append(b)
    return np.array(lo), np.array(hi)


def add_region(p, *, box_help, required=False):
    """``--state-box lo:hi,...`` and ``--state-region FILE.toml`` (one of them; ``required``: exactly one)."""
    p.add_argument("--state-box", metavar="lo:hi,lo:hi,...", help=box_help)
    p.add_argument("--state-region", metavar="REGION.toml",
                   help="a region file instead of --state-box: [polytope] H, h (H x <= h) or [ellipsoid] "
                        "center, E ((x - center)' E (x - center) <= 1)")
    p.set_defaults(_region_required=required)


def state_region(args, n):
    """The :class:`~lurie_cert.region.StateRegion` of ``--state-box`` or ``--state-region``, or None."""
    from ..region import StateRegion, load_region

    box, path = getattr(args, "state_box", None), getattr(args, "state_region", None)
    if box and path:
        raise InputError("give --state-box or --state-region, not both")
    if path:
        return load_region(path, n=n)
    if box:
        return StateRegion.box(*parse_box(box, n))
    if getattr(args, "_region_required", False):
        raise InputError("a state region is required: --state-box lo:hi,... or --state-region REGION.toml")
    return None


def fmt_matrix(M, digits=6):
    M = np.atleast_2d(np.asarray(M))
    return "\n".join("  [" + ", ".join(f"{v: .{digits}g}" for v in row) + "]" for row in M)


def progress_printer():
    """A progress callback writing to stderr, only when stderr is a terminal."""
    import sys

    if not sys.stderr.isatty():
        return None

    def report(line):
        print(f"\r\033[K{line}", end="", file=sys.stderr, flush=True)

    import atexit

    atexit.register(lambda: print("\r\033[K", end="", file=sys.stderr, flush=True))
    return report
