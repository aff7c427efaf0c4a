"""The benchmark suite: MPC problems from the literature, in ``examples/suite/``.

Each suite file is an ordinary problem file (see :mod:`lurie_cert.io`) with
one more table, ``[meta]``, which every problem loader ignores::

    [meta]
    name = "afti16"                       # the file's stem
    source = "Kapasouris, Athans & Stein 1990; MATLAB MPC Toolbox demo afti16"
    kind = "input-bounded"                # or "state-constrained"
    state_box_lo = [-10.0, -0.5, -5.0, -10.0]
    state_box_hi = [10.0, 0.5, 5.0, 10.0]

``state_box_lo <= x <= state_box_hi`` is the box of states over which the
suite's builds and benchmarks are run.  For state-constrained problems it
lies inside the set of states where the MPC is feasible (the file's comment
says how that was checked).  The comment block of each file gives the full
source, the units of every state and input, the sampling and the weights.

The suite lives in the repository, not in the installed package: the
default directory is ``examples/suite`` of the checkout this module was
imported from.  An installed copy has no such directory; pass
``directory`` explicitly then.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DimensionError, InputError
from .io import load_problem, read_table_file
from .mpc import MPCProblem

__all__ = ["SUITE_DIR", "KINDS", "META_KEYS", "suite_paths", "load_suite_problem"]

#: ``examples/suite`` of the repository checkout this file belongs to.
SUITE_DIR = Path(__file__).resolve().parent.parent / "examples" / "suite"

KINDS = ("input-bounded", "state-constrained")
META_KEYS = ("name", "source", "kind", "state_box_lo", "state_box_hi")


def suite_paths(directory: str | Path | None = None) -> list[Path]:
    """The suite's problem files (``*.toml``), sorted by name.

    Parameters
    ----------
    directory : path, optional
        Where the suite lives; default :data:`SUITE_DIR` (the repository's
        ``examples/suite``, which an installed package does not have).
    """
    directory = SUITE_DIR if directory is None else Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: no benchmark suite here (the suite ships with the repository, "
                         "not with the installed package; pass the directory of examples/suite)")
    paths = sorted(directory.glob("*.toml"))
    if not paths:
        raise InputError(f"{directory}: no .toml problem files")
    return paths


def load_suite_problem(path: str | Path) -> tuple[MPCProblem, dict]:
    """Load a suite file: the MPC problem and its validated ``[meta]`` table.

    Returns
    -------
    problem : MPCProblem
    meta : dict
        ``name``, ``source``, ``kind`` (str) and ``state_box_lo``,
        ``state_box_hi`` (float arrays of length n).

    Raises
    ------
    InputError
        If ``[meta]`` is missing, incomplete, has unknown keys, or declares a
        kind that the constraints contradict ("input-bounded" with a finite
        state bound, or "state-constrained" without one).
    DimensionError
        If the box does not have one entry per state.
    """
    path = Path(path)
    problem = load_problem(path)
    if not isinstance(problem, MPCProblem):
        raise InputError(f"{path}: a suite file must be an MPC problem, not a raw [qp]")
    meta = read_table_file(path).get("meta")
    if not isinstance(meta, dict):
        raise InputError(f"{path}: no [meta] table (a suite file needs {', '.join(META_KEYS)})")
    return problem, _meta_iv(meta, problem, path)


def _meta_iv(meta, problem, path):
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise InputError(f"{path}: [meta] is missing {', '.join(missing)}")
    unknown = sorted(set(meta) - set(META_KEYS))
    if unknown:
        raise InputError(f"{path}: [meta] has unknown entries {', '.join(unknown)}")
    out = {}
    for key in ("name", "source", "kind"):
        if not isinstance(meta[key], str) or not meta[key].strip():
            raise InputError(f"{path}: [meta] {key} must be a non-empty string")
        out[key] = meta[key]
    if out["kind"] not in KINDS:
        raise InputError(f"{path}: [meta] kind must be one of {', '.join(KINDS)}, found {out['kind']!r}")
    n = problem.n
    for key in ("state_box_lo", "state_box_hi"):
        try:
            box = np.array(meta[key], dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"{path}: [meta] {key} must be a list of numbers") from None
        if box.shape != (n,):
            raise DimensionError(f"{path}: [meta] {key} must have {n} entries (one per state), "
                                 f"found shape {box.shape}")
        if not np.isfinite(box).all():
            raise InputError(f"{path}: [meta] {key} must be finite")
        box.setflags(write=False)
        out[key] = box
    bad = np.flatnonzero(out["state_box_lo"] > out["state_box_hi"])
    if bad.size:
        raise InputError(f"{path}: [meta] state_box_lo[{bad[0]}] > state_box_hi[{bad[0]}]")
    bounded = bool(np.isfinite(problem.x_min).any() or np.isfinite(problem.x_max).any())
    declared = out["kind"] == "state-constrained"
    if bounded != declared:
        has = "has finite state bounds" if bounded else "has no finite state bound"
        raise InputError(f"{path}: [meta] kind is {out['kind']!r} but the problem {has}")
    return out
