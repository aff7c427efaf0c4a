"""``lurie-cert recover``: recover Q, R, P from a PWA law and prove it by re-solving the MPC."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DimensionError, InputError
from . import Outcome
from ._common import add_json, parse_box

__all__ = ["register", "run", "load_samples", "load_any_network"]


def register(sub):
    p = sub.add_parser(
        "recover", help="recover MPC costs (Q, R, P) that reproduce a piecewise-affine law",
        description="Converse MPC (paper, section 5): fit the pieces of a PWA law of the first move, "
                    "solve inverse LQR on the interior piece, refine Q, R and the terminal cost P by "
                    "least squares on the re-solved MPC (the first moves weighed by the noise, the terminal "
                    "cost held near DARE(Q, R) where the data do not see it), and report the error on held-out "
                    "states beside the noise (all relative to u_max - u_min). Exit 0: status 'reproduced' (the "
                    "re-solved MPC reproduces the data within the noise, and the data determine Q and R) or "
                    "'reproduced (equivalence class)' (reproduced, and so do other costs: the costs returned are "
                    "one member of a class of dimension 'equivalence_class_dimension'); 1: 'not reproduced' or "
                    "'solver_failure' (see 'reason'); 2: bad input.")
    p.add_argument("--model", required=True, metavar="MODEL.toml",
                   help="cost-free model: [system] A, B; [horizon] N; [constraints] (no [cost]) (required)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--samples", metavar="FILE",
                     help="samples (.csv without header, or .npy): the n state columns, then the m "
                          "columns of the first move u0")
    src.add_argument("--network", metavar="FILE",
                     help="a lurie-cert network file (.npz), feed-forward ReLU weights (.npz with W0, b0, "
                          "W1, b1, ...; W_k of shape (out, in)) or ONNX (Gemm/MatMul/Add/Relu)")
    p.add_argument("--noise", metavar="SIGMA", default="auto",
                   help="standard deviation of the noise on u0, as a share of the input range u_max - u_min "
                        "(the unit of every error reported); 0 for exact data; default 'auto': estimated from "
                        "the residuals of local affine fits (samples, fitted ReLU networks) or 0 (lurie-cert "
                        "network files, exact up to their certified error)")
    p.add_argument("--holdout", type=float, default=0.2,
                   help="(samples) share kept out of the fit for validation (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split or of the network samples")
    p.add_argument("--state-box", metavar="lo:hi,...",
                   help="(network) state box to sample, never grown; default: the network file's declared "
                        "region (a ReLU network from .npz weights or ONNX declares none: give the region it "
                        "was trained on)")
    p.add_argument("--network-samples", type=int, default=400, metavar="S",
                   help="(network) training states (default 400; 200 more are held out)")
    p.add_argument("--plot", metavar="FILE.png", help="write the PWA partition (2-D states only)")
    add_json(p)
    p.set_defaults(func=run)


def load_samples(path, n, m):
    """Samples file -> (X, U), checking the column count."""
    from ..io import load_matrix

    data = load_matrix(path, name="samples")
    if data.ndim != 2:
        raise DimensionError(f"{path}: samples must be a 2-D table, found {data.ndim}-D")
    if data.shape[1] != n + m:
        raise DimensionError(f"{path}: samples must have {n + m} columns ({n} state columns, then {m} "
                             f"input columns), found {data.shape[1]}")
    return data[:, :n], data[:, n:]


def load_any_network(path):
    """A network file: ours (.npz from 'build'), ReLU weights (.npz) or ONNX."""
    from ..io import read_table_file
    from ..pwa import load_relu_network

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.suffix.lower() == ".npz":
        data = read_table_file(path)
        if "format" in data:
            try:
                from ..netfile import load_network
            except ImportError:
                raise InputError(f"{path}: a lurie-cert network file, but this installation cannot read "
                                 "them (lurie_cert.netfile is missing)") from None
            return load_network(path)
    return load_relu_network(path)


def _noise_arg(text):
    if text is None or str(text).strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"--noise {text}: not a number (a share of the input range, or 'auto')") from None
    if not (np.isfinite(value) and value >= 0):
        raise InputError(f"--noise {text}: must be finite and >= 0")
    return value


def run(args):
    from ..converse import STATUSES, model_iv, recover, recover_from_network
    from ..errors import InfeasibleStateError, LurieCertError, SolverFailure
    from ..io import load_model

    if not 0.0 < args.holdout < 1.0:
        raise InputError(f"--holdout {args.holdout}: must be between 0 and 1")
    noise = _noise_arg(args.noise)
    A, B, N, bounds = load_model(args.model, costs="refuse")
    mdl = model_iv((A, B, N, bounds))
    if args.samples:
        X, U = load_samples(args.samples, mdl.n, mdl.m)
    else:
        if args.network_samples < 10:
            raise InputError(f"--network-samples {args.network_samples}: at least 10")
        net = load_any_network(args.network)
        box = parse_box(args.state_box, mdl.n) if args.state_box else None
    try:
        if args.samples:
            rec = recover(mdl, X, U, holdout=args.holdout, seed=args.seed, noise=noise)
        else:
            rec = recover_from_network(mdl, net, box=box, samples=args.network_samples, seed=args.seed,
                                       noise=noise)
    except (InputError, InfeasibleStateError):
        raise
    except (SolverFailure, LurieCertError, np.linalg.LinAlgError) as exc:
        # a numerical failure inside the fit is not the user's fault: one JSON
        # object with the status and the reason, exit 1
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())
        return Outcome(1, {"status": "solver_failure", "reason": reason, "noise": noise},
                       f"converse MPC: solver_failure\n  reason: {reason}")
    data = rec.to_json()
    if args.plot:
        if mdl.n != 2:
            raise InputError(f"--plot needs a 2-D state, the model has {mdl.n}")
        from ..converse import piece_map
        from ..pwa import plot_partition

        plot_partition(rec.law, args.plot, grid_law=lambda G: piece_map(rec, G), resolution=150,
                       title="PWA pieces of the data (dots) and of the re-solved MPC (background)")
        data["plot"] = args.plot
    return Outcome(STATUSES.get(rec.status, 1), data, rec.summary())
