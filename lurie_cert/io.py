"""Reading problems and states from files, writing arrays atomically.

Problem files (all give the same :class:`~lurie_cert.mpc.MPCProblem` or
:class:`~lurie_cert.mpc.QP`):

* TOML with tables ``[system] A, B``, ``[cost] Q, R, P``, ``[horizon] N``,
  ``[constraints] u_min, u_max, x_min, x_max`` (each optional, ``inf`` and
  ``-inf`` allowed), or a raw ``[qp] H, F, G, S_u, w`` (optional ``m``);
* ``.npz`` (loaded with ``allow_pickle=False``) and ``.mat`` (scipy.io)
  with the same names at top level.

A TOML file with a ``[lurie]`` table is a general Lurie system (see
:mod:`lurie_cert.lurie`).  Pickles are never loaded.

A ``[meta]`` table is documentation only (the benchmark suite's name,
source, kind and state box, read by :mod:`lurie_cert.suite`): every loader
here ignores it.  Any other unknown table is an error.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ._util import check_choice
from .errors import DimensionError, InputError
from .mpc import QP, MPCProblem

__all__ = [
    "read_table_file",
    "load_problem",
    "load_model",
    "problem_from_mapping",
    "load_states",
    "load_matrix",
    "temp_beside",
    "npz_has_format",
    "lurie_cert_file_kind",
    "save_array",
    "atomic_write",
]

_MPC_KEYS = {"A", "B", "Q", "R", "P", "N", "u_min", "u_max", "x_min", "x_max"}
_QP_KEYS = {"H", "F", "G", "S_u", "w", "m"}


def _fix_inf(value):
    """Accept "inf"/"-inf" strings inside TOML arrays as floats."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("inf", "+inf", "infinity"):
            return np.inf
        if v in ("-inf", "-infinity"):
            return -np.inf
        return value
    if isinstance(value, list):
        return [_fix_inf(v) for v in value]
    return value


def read_table_file(path) -> dict:
    """Read a TOML, .npz or .mat file into a flat or nested dict of plain data."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected a file")
    suffix = path.suffix.lower()
    if suffix == ".toml":
        import tomllib

        try:
            with open(path, "rb") as fh:
                return tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{path}: malformed TOML ({exc})") from None
        except UnicodeDecodeError:
            raise InputError(f"{path}: not a text TOML file") from None
    if suffix == ".npz":
        # np.load reads anything that is not a zip archive as .npy or as a
        # pickle; an .npz must be a zip archive.
        if not zipfile.is_zipfile(path):
            raise InputError(f"{path}: malformed .npz file (not a zip archive)")
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        except ValueError as exc:
            if "pickle" not in str(exc).lower():
                raise InputError(f"{path}: malformed .npz file ({exc})") from None
            raise InputError(f"{path}: refused to load ({exc}); pickled objects are never loaded") from None
        except (OSError, zipfile.BadZipFile, EOFError) as exc:
            raise InputError(f"{path}: malformed .npz file ({exc})") from None
    if suffix == ".mat":
        import scipy.io

        try:
            raw = scipy.io.loadmat(path, squeeze_me=False)
        except Exception as exc:  # scipy raises many types for corrupt files
            raise InputError(f"{path}: malformed .mat file ({exc})") from None
        return {k: v for k, v in raw.items() if not k.startswith("__")}
    raise InputError(f"{path}: unknown file type {suffix!r} (expected .toml, .npz or .mat)")


def _flatten(data, path):
    """Turn TOML tables (system/cost/horizon/constraints/qp) into one flat dict.

    A ``[meta]`` table is skipped: it documents the problem and defines
    none of it.
    """
    flat = {}
    known_tables = {"system", "cost", "horizon", "constraints", "qp"}
    for key, value in data.items():
        if isinstance(value, dict):
            if key == "meta":
                continue
            if key not in known_tables:
                raise InputError(f"{path}: unknown table [{key}]")
            for k, v in value.items():
                if k in flat:
                    raise InputError(f"{path}: {k} is given twice")
                flat[k] = _fix_inf(v)
        else:
            flat[key] = _fix_inf(value)
    return flat


def _plain(v):
    """A numpy scalar as the Python value it holds (messages print 10.5, not np.float64(10.5))."""
    return v.item() if isinstance(v, np.generic) else v


def _check_numeric(value, name, source):
    """Refuse text and booleans where numbers belong: ``R = "10"`` is not 10 (``"inf"`` and
    ``"-inf"`` inside arrays are numbers, converted by :func:`_fix_inf` before)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            what = "booleans" if value.dtype.kind == "b" else f"dtype {value.dtype}"
            raise InputError(f"{source}: {name} must be numeric, found {what}")
        return
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, (list, tuple)):
            stack.extend(v)
        elif isinstance(v, (bool, np.bool_)):
            raise InputError(f"{source}: {name} must be numeric, found the boolean {_plain(v)}")
        elif isinstance(v, (str, np.str_, bytes)):
            raise InputError(f"{source}: {name} must be numeric, found the text {str(v)!r}")
        elif not isinstance(v, (int, float, np.integer, np.floating)):
            raise InputError(f"{source}: {name} must be numeric, found {type(v).__name__} {v!r}")


def _scalar_int(value, name):
    arr = np.asarray(value)
    if arr.size != 1:
        raise InputError(f"{name} must be a single integer, found shape {arr.shape}")
    v = _plain(arr.reshape(-1)[0])
    if isinstance(v, (bool, np.bool_)):
        raise InputError(f"{name} must be an integer, found a boolean ({bool(v)})")
    if isinstance(v, (str, np.str_)):
        raise InputError(f"{name} must be an integer, found {v!r}")
    try:
        fv = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be an integer, found {v!r}") from None
    if not np.isfinite(fv) or fv != int(fv):
        raise InputError(f"{name} must be an integer, found {v!r}")
    return int(fv)


def problem_from_mapping(flat, *, source="input", require_cost=True) -> Any:
    """Build an MPCProblem or QP from a flat mapping of names to arrays (with ``require_cost=False``,
    the model tuple of :func:`load_model`)."""
    keys = set(flat)
    for k in sorted(keys & (_MPC_KEYS | _QP_KEYS) - {"N", "m"}):
        _check_numeric(flat[k], k, source)
    if keys & {"H", "G"} and keys & {"A", "B"}:
        raise InputError(f"{source}: give either an MPC ([system], [cost], ...) or a raw [qp], not both")
    if "H" in keys or "G" in keys:
        missing = [k for k in ("H", "F", "G", "S_u", "w") if k not in keys]
        if missing:
            raise InputError(f"{source}: raw QP is missing {', '.join(missing)}")
        unknown = keys - _QP_KEYS
        if unknown:
            raise InputError(f"{source}: unknown entries {', '.join(sorted(unknown))} for a raw QP")
        m = _scalar_int(flat["m"], "m") if "m" in flat else None
        return QP.from_arrays(flat["H"], flat["F"], flat["G"], flat["S_u"],
                              _as_vector(flat["w"], "w"), m=m)
    need = ["A", "B", "N"] + (["Q", "R"] if require_cost else [])
    missing = [k for k in need if k not in keys]
    if missing:
        raise InputError(f"{source}: missing {', '.join(missing)}")
    unknown = keys - _MPC_KEYS
    if unknown:
        raise InputError(f"{source}: unknown entries {', '.join(sorted(unknown))}")
    N = _scalar_int(flat["N"], "N")
    kw = {k: _as_vector(flat[k], k) if k in flat else None for k in ("u_min", "u_max", "x_min", "x_max")}
    if not require_cost:
        return flat["A"], flat["B"], N, kw
    return MPCProblem.from_arrays(flat["A"], flat["B"], flat["Q"], flat["R"], N=N,
                                  P=flat.get("P"), **kw)


def _as_vector(value, name):
    arr = np.asarray(value)
    if arr.dtype.kind in "USO":
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"{name} must be numeric (found a non-numeric entry)") from None
    if arr.ndim == 2 and 1 in arr.shape:  # .mat files store vectors as 1 x k
        arr = arr.reshape(-1)
    return arr


def lurie_cert_file_kind(path) -> str | None:
    """``"network file"``, ``"gain file"`` (or another lurie-cert format) for an ``.npz`` that
    carries a ``format`` entry, else None (a problem file, or not ours)."""
    if not npz_has_format(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            fmt = str(data["format"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return "lurie-cert file"
    return {"lurie-cert-network": "network file", "lurie-cert-gain": "gain file"}.get(fmt, f"{fmt} file")


_NOT_A_PROBLEM = {
    "network file": "(from 'lurie-cert build'), not a problem file: give the problem it was built from "
                    "(a network file is read by evaluate, export and verify)",
    "gain file": "(from 'lurie-cert synthesize --out'), not a problem file: give it with --gain, and the "
                 "problem as the first argument",
}


def load_problem(path) -> MPCProblem | QP:
    """Load an MPC problem or a raw QP from a TOML, .npz or .mat file."""
    kind = lurie_cert_file_kind(path)
    if kind is not None:
        raise InputError(f"{path}: this is a {kind} {_NOT_A_PROBLEM.get(kind, ', not a problem file')}")
    data = read_table_file(path)
    if "lurie" in data:
        raise InputError(f"{path}: this is a Lurie-system file ([lurie]); this command needs an MPC problem")
    return problem_from_mapping(_flatten(data, path), source=str(path))


def load_model(path, *, costs: str = "ignore") -> tuple:
    """Load a cost-free MPC model: returns (A, B, N, bounds dict).

    ``costs``: what to do with a ``[cost]`` table (Q, R, P): ``"ignore"`` it
    (a problem file read as its model) or ``"refuse"`` the file (``recover``,
    whose answer the costs are).
    """
    check_choice(costs, ("ignore", "refuse"), "costs")
    kind = lurie_cert_file_kind(path)
    if kind is not None:
        raise InputError(f"{path}: this is a {kind}, not a model file ([system], [horizon], [constraints])")
    data = read_table_file(path)
    flat = _flatten(data, path)
    given = [k for k in ("Q", "R", "P") if k in flat]
    if given and costs == "refuse":
        raise InputError(f"{path}: the model gives costs ({', '.join(given)}), which are what 'recover' finds: "
                         "remove the [cost] table (the model is [system], [horizon] and [constraints])")
    for k in given:
        flat.pop(k)
    return problem_from_mapping(flat, source=str(path), require_cost=False)


def npz_has_format(path) -> bool:
    """True when ``path`` is an ``.npz`` archive holding a ``format`` entry (every lurie-cert file:
    network files and gain files), read from the zip directory alone."""
    import zipfile

    if not str(path).lower().endswith(".npz"):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            return "format.npy" in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def load_matrix(path, *, name="matrix") -> np.ndarray:
    """Load a 2-D float array from .npy (no pickles) or .csv (no header)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise InputError(f"{path}: refused to load ({exc}); pickled objects are never loaded") from None
        except (OSError, EOFError) as exc:
            raise InputError(f"{path}: malformed .npy file ({exc})") from None
        if arr.dtype.kind not in "fiu":
            raise InputError(f"{path}: {name} must be numeric, found dtype {arr.dtype}")
        arr = arr.astype(float, copy=False)  # no copy of a float64 file (1e6 states: 16 MB)
    elif suffix in (".csv", ".txt"):
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            raise InputError(f"{path}: not a text CSV file") from None
        rows = [r for r in text.splitlines() if r.strip()]
        if not rows:
            raise InputError(f"{path}: empty file")
        out = []
        for i, line in enumerate(rows, 1):
            parts = [p.strip() for p in line.split(",")]
            try:
                out.append([float(p) for p in parts])
            except ValueError:
                raise InputError(f"{path}: line {i}: non-numeric entry in {line.strip()!r}") from None
        widths = {len(r) for r in out}
        if len(widths) != 1:
            raise InputError(f"{path}: rows have different numbers of columns ({sorted(widths)})")
        arr = np.array(out)
    else:
        raise InputError(f"{path}: unknown file type {suffix!r} (expected .npy or .csv)")
    return arr


def load_states(path, n) -> np.ndarray:
    """Load states (one per row) and check they have ``n`` finite columns."""
    X = load_matrix(path, name="states")
    if X.ndim == 1:
        X = X.reshape(1, -1) if X.size == n else X.reshape(-1, 1)
    if X.ndim != 2:
        raise DimensionError(f"{path}: states must be a 2-D array, found {X.ndim}-D")
    if X.shape[0] == 0:
        raise InputError(f"{path}: no states")
    if X.shape[1] != n:
        raise DimensionError(f"{path}: states must have {n} columns (the state dimension), found {X.shape[1]}")
    bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
    if bad.size:
        raise InputError(f"{path}: state {bad[0]} (numbered from 0) is not finite (NaN or inf)")
    return X


def temp_beside(path) -> str:
    """A new empty temporary file beside ``path`` (``O_EXCL``), mode 0666 less the user's umask.

    ``tempfile.mkstemp`` would force 0600 on every output; this file gets the
    mode ``open(path, "w")`` would give ``path``.  The caller renames or removes it.
    """
    import secrets

    path = Path(path)
    tmp = str((path.parent or Path(".")) / f".{path.name}.{secrets.token_hex(6)}.tmp{path.suffix}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    except OSError as exc:
        raise InputError(f"{path}: cannot write here ({exc.strerror})") from None
    os.close(fd)
    return tmp


def atomic_write(path, writer) -> None:
    """Call ``writer(tmp_path)`` and move the result to ``path`` only on success.

    The temporary file is created beside ``path`` with ``O_EXCL`` and mode
    0666 less the user's umask, as ``open(path, "w")`` would create ``path``
    (``tempfile.mkstemp`` would force 0600 on every output).
    """
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise InputError(f"{path}: directory {path.parent} does not exist")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected a file name")
    tmp = temp_beside(path)
    try:
        writer(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"{path}: cannot write ({exc.strerror})") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def save_array(path, arr) -> None:
    """Write an array to .npy or .csv, atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    arr = np.asarray(arr)
    if suffix == ".npy":
        def writer(tmp):
            with open(tmp, "wb") as fh:
                np.save(fh, arr, allow_pickle=False)
    elif suffix == ".csv":
        def writer(tmp):
            np.savetxt(tmp, np.atleast_2d(arr), delimiter=",", fmt="%.17g")
    else:
        raise InputError(f"{path}: output must end in .npy or .csv")
    atomic_write(path, writer)
