"""Gain files: an unrolling gain together with the network it was synthesised for.

A gain ``K`` means nothing without the row scaling of the units it acts on:
scaling unit i by ``s_i`` changes ``D`` to ``I - diag(s) M diag(s)``
(docs/design-notes.md §4), and the same matrix ``K`` then certifies a different
rate, or none.  ``lurie-cert synthesize --out K.npz`` therefore writes a
*gain file* (``.npz``, no pickle), format ``lurie-cert-gain`` version 1:

============================== ==================================================================
``K``                          (p, p) the unrolling gain
``scale``                      (p,) the row-scaling vector ``s`` of the units
``scaling``                    its name: ``none``, ``jacobi``, ``min-condition (arithmetic)``,
                               ``min-condition (geometric)`` (informational: ``scale`` is used)
``formulation``                ``merged`` or ``paper``
``units``                      p
``rate``                       the certified rate when it was synthesised (NaN if none)
``structure``, ``multiplier``  how it was synthesised
``fingerprint``                :func:`qp_fingerprint` of the problem's condensed QP
``sha256``                     digest of all the other fields (corruption only)
============================== ==================================================================

``lurie-cert certify PROBLEM --gain K.npz`` rebuilds the network of PROBLEM
with the file's formulation and scaling vector, and refuses a gain whose
fingerprint or unit count does not match PROBLEM.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["GainFile", "save_gain", "load_gain", "is_gain_file", "qp_fingerprint", "GAIN_FORMAT",
           "GAIN_VERSION"]

GAIN_FORMAT = "lurie-cert-gain"
GAIN_VERSION = 1


def qp_fingerprint(qp) -> str:
    """SHA-256 (hex) of a condensed QP: the problem a gain or certificate was made for.

    The hash runs over, in this order, for each of ``H, F, G, S_u, w``: the
    name, the shape (as text, e.g. ``(10, 10)``) and the float64 values in C
    order, little-endian; then ``m=<inputs per stage>``.  Two problems with
    the same condensed QP (hence the same network, for a given formulation
    and scaling) have the same fingerprint.
    """
    h = hashlib.sha256()
    for name in ("H", "F", "G", "S_u", "w"):
        a = np.ascontiguousarray(np.asarray(getattr(qp, name), dtype="<f8"))
        h.update(name.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(f"m={int(qp.m)}".encode())
    return h.hexdigest()


@dataclass(frozen=True)
class GainFile:
    """An unrolling gain and the network it belongs to (see the module docstring)."""

    K: np.ndarray
    scale: np.ndarray
    scaling: str
    formulation: str
    fingerprint: str
    rate: float | None = None
    structure: str = ""
    multiplier: str = "circle"
    path: str = ""

    @property
    def units(self) -> int:
        return int(self.K.shape[0])

    def to_arrays(self) -> dict:
        d = {"format": np.array(GAIN_FORMAT), "version": np.array(GAIN_VERSION),
             "K": np.asarray(self.K, float), "scale": np.asarray(self.scale, float),
             "scaling": np.array(self.scaling), "formulation": np.array(self.formulation),
             "units": np.array(self.units), "fingerprint": np.array(self.fingerprint),
             "rate": np.array(np.nan if self.rate is None else float(self.rate)),
             "structure": np.array(self.structure), "multiplier": np.array(self.multiplier)}
        d["sha256"] = np.array(_digest(d))
        return d

    def check_problem(self, qp, n_units) -> None:
        """Refuse (:class:`InputError`) when this gain was made for another problem or unit count."""
        fp = qp_fingerprint(qp)
        where = f"--gain {self.path}" if self.path else "the gain"
        problems = []
        if fp != self.fingerprint:
            problems.append(f"it was synthesised for another problem (its condensed QP has fingerprint "
                            f"{self.fingerprint[:12]}..., this problem's is {fp[:12]}...)")
        if n_units != self.units:
            problems.append(f"it has {self.units} units and this problem's {self.formulation} network has "
                            f"{n_units}")
        if problems:
            raise InputError(f"{where}: refused: " + "; and ".join(problems))


def _digest(d):
    h = hashlib.sha256()
    for key in sorted(d):
        if key == "sha256":
            continue
        a = np.asarray(d[key])
        h.update(key.encode())
        h.update(a.dtype.str.encode())
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def save_gain(path, gain: GainFile) -> None:
    """Write a gain file (``.npz``), atomically."""
    from .io import atomic_write

    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise InputError(f"{path}: a gain file must end in .npz")
    arrays = gain.to_arrays()

    def writer(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    atomic_write(path, writer)


def is_gain_file(path) -> bool:
    """True when ``path`` is an ``.npz`` holding a ``format`` entry (a lurie-cert gain file or other)."""
    from .io import npz_has_format

    return npz_has_format(path)


def load_gain(path) -> GainFile:
    """Read and check a gain file; raises :class:`InputError` naming the field."""
    import zipfile

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except ValueError as exc:
        raise InputError(f"{path}: corrupt gain file ({exc}); pickles are never loaded") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise InputError(f"{path}: corrupt gain file ({exc})") from None

    def text(k):
        if k not in d or d[k].dtype.kind != "U" or d[k].ndim != 0:
            raise InputError(f"{path}: gain file field {k!r} missing or not a string")
        return str(d[k])

    def num(k, shape):
        if k not in d or d[k].dtype.kind not in "fiu":
            raise InputError(f"{path}: gain file field {k!r} missing or not numeric")
        a = d[k].astype(float)
        if a.shape != tuple(shape):
            raise InputError(f"{path}: gain file field {k!r} has shape {a.shape}, expected {tuple(shape)}")
        return a

    if "format" not in d or text("format") != GAIN_FORMAT:
        fmt = str(d["format"]) if "format" in d else None
        hint = " (a network file: its gain is inside, use 'lurie-cert verify' or 'evaluate')" \
            if fmt == "lurie-cert-network" else ""
        raise InputError(f"{path}: not a lurie-cert gain file (format {fmt!r}){hint}")
    version = num("version", ())
    if version != GAIN_VERSION:
        raise InputError(f"{path}: gain file version {version:g} is not supported (this is version "
                         f"{GAIN_VERSION})")
    if text("sha256") != _digest(d):
        raise InputError(f"{path}: checksum mismatch (the gain file is corrupt or was edited)")
    units = num("units", ())
    if units != int(units) or units < 1:
        raise InputError(f"{path}: gain file field 'units' must be a positive integer")
    p = int(units)
    K, scale = num("K", (p, p)), num("scale", (p,))
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(scale))):
        raise InputError(f"{path}: the gain or its scaling vector is not finite")
    if np.any(scale <= 0):
        raise InputError(f"{path}: the scaling vector must be positive")
    fp = text("fingerprint")
    if len(fp) != 64 or any(c not in "0123456789abcdef" for c in fp):
        raise InputError(f"{path}: gain file field 'fingerprint' is not a SHA-256 hex digest")
    formulation = text("formulation")
    if formulation not in ("merged", "paper"):
        raise InputError(f"{path}: unknown formulation {formulation!r}")
    rate = float(num("rate", ()))
    return GainFile(K=K, scale=scale, scaling=text("scaling"), formulation=formulation, fingerprint=fp,
                    rate=None if np.isnan(rate) else rate, structure=text("structure"),
                    multiplier=text("multiplier"), path=str(path))
