"""The fewest layers per sample whose loop is certified (doubling, then bisection)."""

from __future__ import annotations

import math
import time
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
    stopped: str | None = None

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
        if self.stopped:
            return f"no layer count tried certifies the {start} loop{where}: {self.stopped}"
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
                         "stopped": self.stopped,
                         "tried": [{"layers_per_step": j, "certified": ok} for j, ok in self.tried]}
        return jsonable(out)


def min_layers(problem: MPCProblem, *, warm_start: bool = True, max_layers: int = 16, x_radius: float | None = None,
               progress: Callable[[str], Any] | None = None, time_budget: float | None = None,
               **options: Any) -> LayerSearch:
    """Fewest layers per sample whose loop is certified (doubling, then bisection).

    Doubles ``J = 1, 2, 4, ...`` up to ``max_layers`` until a certificate is
    found, then bisects between the last failure and the first success.
    The bisection assumes that certifiability is monotone in ``J`` between
    those two; the ``J`` returned is certified (verified) either way.
    With ``x_radius``, the doubling stops when the regional radius levels off
    (it grows by less than 5 % from one ``J`` to the next, still short of
    ``x_radius``): more layers then bring the ball no nearer.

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
    time_budget : float, optional
        Seconds; no further ``J`` is tried (nor SDP solved) once they are spent.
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
    if time_budget is not None:
        time_budget = _number(time_budget, "time_budget")
        if not time_budget > 0:
            raise InputError(f"time_budget: expected a positive number of seconds, found {time_budget}")
    deadline = None if time_budget is None else time.monotonic() + time_budget
    tried = {}
    stopped = None

    def radius(J):
        cert = tried[J][1]
        return cert.region["x_radius"] if cert.certified and cert.region is not None else None

    def ok(J):
        if J not in tried:
            if progress is not None:
                progress(f"min-layers: trying J = {J}")
            cert = certify_closed_loop(problem, layers_per_step=J, warm_start=warm_start, progress=progress,
                                       deadline=deadline, **options)
            good = cert.certified and (x_radius is None or cert.region is None
                                       or cert.region["x_radius"] >= x_radius)
            tried[J] = (good, cert)
            if progress is not None:
                r = radius(J)
                progress(f"min-layers: J = {J} " + ("certified" if good else "not certified")
                         + ("" if r is None else f" (regional, ||x0|| <= {r:.4g})"))
        return tried[J][0]

    J, last_bad = 1, 0
    while J <= max_layers and not ok(J):
        last_bad = J
        if deadline is not None and time.monotonic() > deadline:
            stopped = f"the time budget of {time_budget:g} s ended the search after J = {J}"
            break
        prev = [j for j in tried if j < J]
        if x_radius is not None and prev and radius(J) is not None and radius(max(prev)) is not None \
                and radius(J) < 1.05 * radius(max(prev)):
            stopped = (f"the regional radius levels off ({radius(max(prev)):.4g} at J = {max(prev)}, "
                       f"{radius(J):.4g} at J = {J}) below the {x_radius:g} asked")
            break
        J = min(2 * J, max_layers) if J < max_layers else J + 1
    marks = lambda: tuple(sorted((j, g) for j, (g, _) in tried.items()))  # noqa: E731
    if stopped is not None or J > max_layers:
        return LayerSearch(None, marks(), int(max_layers), warm_start, x_radius, stopped)
    lo, hi = last_bad, J
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return LayerSearch(tried[hi][1], marks(), int(max_layers), warm_start, x_radius)
