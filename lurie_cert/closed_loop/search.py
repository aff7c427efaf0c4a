"""The fewest layers per sample whose loop is certified (doubling, then bisection)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._util import jsonable
from ..errors import InputError
from ..mpc import MPCProblem
from .certificate import ClosedLoopCertificate, _number, certify_closed_loop
from .lift import _flag, _progress_iv

__all__ = ["LayerSearch", "min_layers"]


@dataclass(frozen=True)
class LayerSearch:
    """Result of :func:`min_layers`: the fewest layers per sample that certify, and every ``J`` tried.

    Attributes
    ----------
    certificate : ClosedLoopCertificate or None
        The verified certificate at the fewest layers found (None: none up to ``max_layers``).
    tried : tuple of (int, bool)
        Every ``J`` tried, in increasing order, with whether it certified.
    max_layers : int
    warm_start : bool
    x_radius : float or None
        A regional certificate counted only if its ball of plant states had at least this radius.
    """

    certificate: ClosedLoopCertificate | None
    tried: tuple
    max_layers: int
    warm_start: bool
    x_radius: float | None = None

    METHOD = ("doubling from J = 1, then bisection between the last failure and the first success "
              "(assumes certifiability is monotone in J there)")

    @property
    def certified(self) -> bool:
        """True when some ``J <= max_layers`` certified."""
        return self.certificate is not None

    @property
    def layers_per_step(self) -> int | None:
        """The fewest layers per sample found (None when none certified)."""
        return None if self.certificate is None else self.certificate.layers_per_step

    @property
    def reason(self) -> str | None:
        """Why no layer count was found (None when one was)."""
        if self.certificate is not None:
            return None
        where = f" from every ||x0|| <= {self.x_radius:g}" if self.x_radius is not None else ""
        start = "warm-started" if self.warm_start else "cold-started"
        return f"no layer count up to {self.max_layers} certifies the {start} loop{where}"

    def summary(self) -> str:
        """The search for people: the fewest ``J`` found and every ``J`` tried."""
        marks = ", ".join(f"J = {j} {'certified' if ok else 'not'}" for j, ok in self.tried)
        if self.certificate is None:
            return f"NOT CERTIFIED: {self.reason}\n  tried {marks}"
        return (f"fewest layers per sample that certify: {self.layers_per_step} ({marks})\n"
                + self.certificate.summary())

    def to_json(self) -> dict:
        """The certificate's keys (``status`` ... ``reason``; all None but ``warm_start`` when none
        certified), plus ``search``: the method, ``max_layers`` and every ``J`` tried."""
        if self.certificate is not None:
            out = self.certificate.to_json()
        else:
            out = {"status": "not_certified", "certified": False, "rate": None, "layers_per_step": None,
                   "warm_start": self.warm_start, "region": None, "lower_bound": None, "reason": self.reason}
        out["search"] = {"method": self.METHOD, "max_layers": self.max_layers, "x_radius": self.x_radius,
                         "tried": [{"layers_per_step": j, "certified": ok} for j, ok in self.tried]}
        return jsonable(out)


def min_layers(problem: MPCProblem, *, warm_start: bool = True, max_layers: int = 16, x_radius: float | None = None,
               progress: Callable[[str], Any] | None = None, **options: Any) -> LayerSearch:
    """Fewest layers per sample whose loop is certified (doubling, then bisection).

    Doubles ``J = 1, 2, 4, ...`` up to ``max_layers`` until a certificate is
    found, then bisects between the last failure and the first success.
    The bisection assumes that certifiability is monotone in ``J`` between
    those two; the ``J`` returned is certified (verified) either way.

    Parameters
    ----------
    problem : MPCProblem
    warm_start : bool, optional
        Warm-started loops (default) or cold-started.
    max_layers : int, optional
        The largest ``J`` tried (default 16).
    x_radius : float, optional
        A regional certificate counts only if its ball of plant states
        (``region["x_radius"]``) has at least this radius.
    progress : callable, optional
        Called with one-line strings.
    **options
        Passed to :func:`certify_closed_loop` (``gain``, ``scaling``,
        ``multiplier``, ...).

    Returns
    -------
    LayerSearch
    """
    warm_start = _flag(warm_start, "warm_start")
    if isinstance(max_layers, bool) or not isinstance(max_layers, (int, np.integer)) or max_layers < 1:
        raise InputError(f"max_layers: expected a positive integer, found {max_layers!r}")
    if x_radius is not None:
        x_radius = _number(x_radius, "x_radius")
        if not (0 < x_radius < math.inf):
            raise InputError(f"x_radius: expected a positive finite number, found {x_radius}")
    _progress_iv(progress)
    if "layers_per_step" in options:
        raise InputError("layers_per_step: min_layers searches it; give max_layers instead")
    tried = {}

    def ok(J):
        if J not in tried:
            if progress is not None:
                progress(f"min-layers: trying J = {J}")
            cert = certify_closed_loop(problem, layers_per_step=J, warm_start=warm_start, progress=progress,
                                       **options)
            good = cert.certified and (x_radius is None or cert.region is None
                                       or cert.region["x_radius"] >= x_radius)
            tried[J] = (good, cert)
        return tried[J][0]

    J, last_bad = 1, 0
    while J <= max_layers and not ok(J):
        last_bad = J
        J = min(2 * J, max_layers) if J < max_layers else J + 1
    marks = lambda: tuple(sorted((j, g) for j, (g, _) in tried.items()))  # noqa: E731
    if J > max_layers:
        return LayerSearch(None, marks(), int(max_layers), warm_start, x_radius)
    lo, hi = last_bad, J
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return LayerSearch(tried[hi][1], marks(), int(max_layers), warm_start, x_radius)
