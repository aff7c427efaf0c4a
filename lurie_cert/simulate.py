"""Closed-loop simulation of MPC and of unrolled networks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._util import jsonable
from .errors import DimensionError
from .network import unroll

__all__ = ["ClosedLoop", "simulate_mpc", "simulate_network"]


@dataclass(frozen=True)
class ClosedLoop:
    """A closed-loop trajectory.

    Attributes
    ----------
    x : (steps+1, n) states
    u : (steps, m) applied first moves
    residuals : list of (depth+1,) arrays, the per-layer residuals of each
        step (networks only)
    """

    x: np.ndarray
    u: np.ndarray
    residuals: list | None = None

    def summary(self) -> str:
        return (f"closed loop, {self.u.shape[0]} steps from x0 = {np.asarray(self.x[0]).tolist()}: "
                f"final |x|_inf {float(np.max(np.abs(self.x[-1]))):.3g}, max |u|_inf "
                f"{float(np.max(np.abs(self.u))) if self.u.size else 0.0:.3g}")

    def to_json(self) -> dict:
        return jsonable({"x": self.x, "u": self.u, "residuals": self.residuals})


def _plant(problem):
    return np.asarray(problem.A), np.asarray(problem.B)


def simulate_mpc(problem, x0, steps) -> ClosedLoop:
    """Apply the exact MPC law for ``steps`` steps from ``x0``."""
    from .exact import solve_exact

    A, B = _plant(problem)
    x = np.asarray(x0, dtype=float).reshape(-1)
    if x.shape != (A.shape[0],):
        raise DimensionError(f"x0 must have {A.shape[0]} entries, found {x.size}")
    xs, us = [x], []
    for _ in range(steps):
        sol = solve_exact(problem, x[None, :], raise_infeasible=True)
        u = np.asarray(sol.u)[0, : B.shape[1]]
        x = A @ x + B @ u
        xs.append(x)
        us.append(u)
    return ClosedLoop(np.array(xs), np.array(us))


def simulate_network(problem, net, x0, steps, *, depth, gain=0.0, warm_start=True, V0=None) -> ClosedLoop:
    """Apply an unrolled network for ``steps`` steps from ``x0``.

    With ``warm_start`` the first iterate of each step is the last iterate of
    the previous step (the paper's Figure 3d); otherwise every step starts
    from ``V0`` (zero by default).
    """
    A, B = _plant(problem)
    x = np.asarray(x0, dtype=float).reshape(-1)
    if x.shape != (A.shape[0],):
        raise DimensionError(f"x0 must have {A.shape[0]} entries, found {x.size}")
    V = None if V0 is None else np.atleast_2d(V0)
    xs, us, res = [x], [], []
    for _ in range(steps):
        out = unroll(net, x[None, :], depth=depth, gain=gain, V0=V, record=True)
        u = out.u[0, : B.shape[1]]
        res.append(out.residuals[:, 0])
        if warm_start:
            V = out.V
        x = A @ x + B @ u
        xs.append(x)
        us.append(u)
    return ClosedLoop(np.array(xs), np.array(us), res)
