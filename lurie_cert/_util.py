"""Small private helpers shared by the package: one implementation each.

* :func:`readonly` freezes arrays held by result objects;
* :func:`check_shape` raises the one error style for a wrong shape;
* :func:`check_choice` validates an option by name (the error lists the allowed values);
* :func:`format_state` writes a state's coordinates into a message;
* :func:`jsonable` turns results into strict JSON data, with one
  convention: arrays become nested lists, NaN becomes ``None`` (no value),
  and infinities become the strings ``"inf"`` and ``"-inf"`` (an infinite
  bound is a value, and its sign matters).
"""

from __future__ import annotations

import math

from typing import Any

import numpy as np

from .errors import DimensionError, InputError

__all__: list[str] = []


def format_state(x, *, k=8) -> str:
    """``[x0, x1, ...]`` for a message: the first ``k`` coordinates, 6 significant digits."""
    x = np.asarray(x, dtype=float).reshape(-1)
    return "[" + ", ".join(f"{v:.6g}" for v in x[:k]) + (", ..." if x.size > k else "") + "]"


def readonly(*arrays) -> np.ndarray | tuple:
    """Make every numpy array among ``arrays`` read-only (others are left alone)."""
    for a in arrays:
        if isinstance(a, np.ndarray):
            a.setflags(write=False)
    return arrays[0] if len(arrays) == 1 else arrays


def check_shape(arr, shape, name) -> None:
    """Raise :class:`DimensionError` naming ``name`` unless ``arr`` has ``shape``."""
    if np.shape(arr) != tuple(shape):
        raise DimensionError(f"{name} must have shape {tuple(shape)}, found {np.shape(arr)}")


def jsonable(obj) -> Any:
    """Strict-JSON data from results: lists for arrays, None for NaN, "inf"/"-inf" for infinities."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        if math.isnan(f):
            return None
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return f
    return obj


def check_choice(value, allowed, name) -> str:
    """``value`` if it is one of ``allowed``; else :class:`InputError` (a ``ValueError``) naming
    the option and every allowed value, so that a typo such as ``solver="clarabl"`` fails loudly."""
    if not isinstance(value, str) or value not in allowed:
        raise InputError(f"{name}: expected one of {', '.join(map(repr, allowed))}, found {value!r}")
    return value
