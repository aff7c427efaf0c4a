"""Closed-loop certificates: the plant under a J-layer network, warm-started across samples.

The loop that a user deploys
----------------------------
At sample ``k`` the plant is at ``x_k``.  The network (merged formulation,
row scaling ``s``, unrolling gain ``K``; :mod:`lurie_cert.network`) runs
``J`` layers from its start ``v^0``::

    v^{j+1} = K v^j + (I - K)(D σ(v^j) + ζ(x_k)),     j = 0 .. J-1,
    u_net   = E_0 (Y_f x_k + W_f σ(v^J)),              (first move)
    u_k     = sat(u_net) = u_net - dz(u_net),           (actuator bounds)
    x_{k+1} = A x_k + B u_k.

Warm start (the paper's closed loop, docs/design-notes.md §1): ``v^0`` of sample
``k+1`` is ``v^J`` of sample ``k``.  Cold start: ``v^0 = 0`` at every sample.
The first move is clipped to the input bounds before it reaches the plant
(``saturate=True``, the default): an unrolled network's output need not
satisfy the bounds (the paper's network asks for ``|u| = 18.7`` against a
bound of 10, ``reports/paper_example.md``), and a real actuator cannot
exceed them.  ``saturate=False`` certifies the unclipped command instead
(what :func:`lurie_cert.simulate.simulate_network` applies).

The Lurie system
----------------
The units are dead zones ``σ_i(v) = v - clip(v, lo_i, hi_i)`` and so is the
actuator, ``dz(u) = u - clip(u, u_min, u_max)``.  Lifting the ``J`` layers
of one sample gives a discrete-time Lurie system (:class:`LurieSystem`)
``ξ+ = A ξ + B φ``, ``y = C ξ + D φ``, ``φ = diag(dead zones)(y)`` with a
strictly lower-triangular ``D`` (layer ``j`` only uses layers ``< j``):

* warm start: ``ξ_k = (x_k, w_k)``, ``w_k`` the last iterate of sample ``k``
  (it produced ``u_k`` and is carried into sample ``k+1``).  Channels per
  sample: ``σ(w_k)`` (used for ``u_k`` *and* as layer 0 of sample ``k+1``:
  one channel, not two, so the class knows they are equal), ``dz(u_net)``,
  then the units of layers ``1 .. J-1`` of sample ``k+1``;
  ``w_{k+1} = v^J``.  ``J p + m`` channels, ``n + p`` states.
* cold start: ``ξ_k = x_k``; channels: the units of layers ``1 .. J``
  (layer 0 is ``σ(0) = 0``) and ``dz(u_net)``.  ``J p + m`` channels.
* the exact MPC loop (``layers_per_step=None``, the limit ``J → ∞``): one
  implicit channel block ``y* = ζ(x) + D σ(y*)`` (the fixed point,
  lem:imp_NN) and ``dz``; its ``D`` is not triangular.

Which class applies.  With constant thresholds (input bounds only) every
channel is a dead zone with fixed ``lo_i <= 0 <= hi_i``.  A dead zone is
slope-restricted in [0, 1] (its slope is 0 or 1), and ``σ(0) = 0``, so it
is also sector-bounded in [0, 1] about the origin.  The origin is an
equilibrium of the loop: ``x = 0`` gives ``ζ = 0``, ``v = 0`` is the fixed
point (``σ(0) = 0``) and ``u = 0``.  The MPC map itself is that fixed
point (lem:imp_NN), so the exact MPC loop is the same interconnection
with the implicit channel.  Stability of the origin needs only the sector
bounds (circle criterion); Zames–Falb needs the slope bounds, which hold.

Channels that apply the *same* scalar function (every layer uses the same
unit; every unit of one input component is the same dead zone up to its
scale ``hi_i``, and so is the actuator's) satisfy more: for two evaluations
``a, b`` of one slope-restricted ``g``, ``(g(a) - g(b))((a - b) - (g(a) -
g(b))) >= 0``.  The ``"repeated"`` multiplier adds these pairwise
constraints (a symmetric ``N`` per group with non-positive off-diagonal
entries and non-negative row sums; the row sums are the circle terms), so
it is never worse than the circle criterion.  It is what lets the
certificate see that the layers of one sample iterate one map instead of
``J`` unrelated ones; the circle criterion alone fails from ``J = 2``
(warm) on the seed.  The LMI is the one Lyapunov inequality of
:mod:`lurie_cert.multipliers` in its direct form (the one
``dissipation_matrix`` checks), with the supply convention of that module;
only the supply has an extra block.

State-dependent thresholds (state constraints).  Then ``lo(x)``, ``hi(x)``
move with ``x``: the fixed point at a state is not the origin's, the
dead zone of a unit is centred at an ``x``-dependent point, and the sector
description has to be written about the moving equilibrium ``v*(x)``
(``σ(v) - σ(v*(x))`` is slope-restricted, but ``v*(x)`` is a PWA function
of the plant state, not a state of the loop).  With more units than
decision variables ``D`` also has eigenvalue 1 (docs/design-notes.md §2), a
neutral direction of the carried network state.  This module refuses such
problems with that reason; it certifies input-bounded problems.

Certificates
------------
*Global* exponential stability with rate ρ: ``V(ξ) = ξ' P ξ`` with
``V(ξ_{k+1}) <= ρ² V(ξ_k)`` for every trajectory, verified in numpy with a
margin (:func:`lurie_cert.multipliers.dissipation_matrix`, or
:func:`lurie_cert.certify.certify_rate` for ``multiplier="circle"`` /
``"zames-falb"``).  With bounded inputs a global certificate needs a
Schur-stable plant: far from the origin the input is saturated and
``x_k ≈ A^k x_0``, so every global rate is at least ``ρ(A)``, and for
``ρ(A) >= 1`` there is none (an exponentially unstable plant cannot be
globally stabilised with bounded inputs; a marginally stable one decays at
best linearly).  ``ρ(A)`` is reported as a lower bound beside the vertex
bound.

*Regional*: where no global certificate exists or none is found, the
generalized sector condition (Tarbouriech, Garcia, Gomes da Silva &
Queinnec, *Stability and Stabilization of Linear Systems with Saturating
Actuators*, Springer 2011) ``φ_c (y_c - φ_c - θ C_c ξ) >= 0`` holds
wherever ``|θ C_c ξ| <= d_c = min(hi_c, -lo_c)``: if ``|y_c| <= d_c`` then
``φ_c = 0``; if ``y_c > hi_c`` then ``0 < φ_c = y_c - hi_c <= y_c - θ C_c ξ``.
A dissipation certificate with this supply makes every level set
``{ξ' P ξ <= β}`` inside the slab ``|θ C_c ξ| <= d_c`` invariant, with the
rate inside it (the largest such β is computed exactly from ``P``).
``θ = 0`` is the global sector; ``θ = 1`` keeps the first channel blocks in
their dead zones (near the origin no constraint is active, the network's
output is the unconstrained MPC law ``Y_f x`` and the loop is linear).
The ellipsoid is in the lifted state ``(x, w)``; ``region["x_radius"]``
is the radius of the ball of plant states from which the loop, started
cold at its first sample (``v^0 = 0``), is inside it.

Anchors: time-distributed optimisation (Liao-McPherson, Nicotra &
Kolmanovsky, Automatica 2020, arXiv 1903.02605) analyses the coupled
plant–optimiser system with input-to-state stability and establishes a
joint region of attraction for the state and the solution estimate; for
input-constrained linear MPC, Liao-McPherson, Skibik, Leung, Kolmanovsky &
Nicotra (arXiv 2009.12294) derive a bound on the optimiser iterations per
sample that guarantees closed-loop stability.  Those are small-gain bounds
on the iterations; here the plant and the ``J`` layers are one Lurie
system and the certificate is one LMI with its rate, in the spirit of the
IQC analysis of algorithms (Lessard, Recht & Packard 2016) closed around
a plant.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._util import jsonable, readonly
from .errors import DimensionError, InputError
from .lurie import LurieSystem
from .mpc import MPCProblem
from .network import as_gain, implicit_network, unroll

__all__ = [
    "ClosedLoop",
    "ClosedLoopCertificate",
    "LoopTrajectory",
    "LayerSearch",
    "closed_loop",
    "certify_closed_loop",
    "min_layers",
    "verify_loop_point",
    "supply_matrix",
    "MULTIPLIERS",
]

#: Multipliers of :func:`certify_closed_loop`.
MULTIPLIERS = ("repeated", "circle", "zames-falb")
#: Above this many channels the SDP uses SCS instead of Clarabel (docs/design-notes.md §6).
CLARABEL_MAX_CHANNELS = 60
#: Refuse SDPs larger than this many channels (the LMI has 2 n_state + channels rows).
MAX_CHANNELS = 400
_SCS_OPTIONS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iters": 20000}
#: Clarabel for the region problem: stop short of the degenerate optimum (the
#: point is verified anyway; pushing the gap to 1e-8 ends in NumericalError).
_CLARABEL_REGION = {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-4, "tol_feas": 1e-7, "max_iter": 100}
_THETAS = (1.0, 0.75, 0.5)


def _readonly(a):
    """A read-only float copy (the arrays a result holds)."""
    return readonly(np.array(a, dtype=float))


def _flag(value, name):
    """``value`` as a bool; anything but True/False is refused, naming the option."""
    if not isinstance(value, (bool, np.bool_)):
        raise InputError(f"{name}: expected True or False, found {value!r}")
    return bool(value)


def _progress_iv(progress):
    if progress is not None and not callable(progress):
        raise InputError("progress: expected a callable taking one string, or None")
    return progress


# --------------------------------------------------------------------------
# the lifted system


@dataclass(frozen=True)
class ClosedLoop:
    """The plant under a ``J``-layer network as one Lurie system (module docstring).

    Build it with :func:`closed_loop`.

    Attributes
    ----------
    A, B, C, D : ndarray
        The lifted system ``ξ+ = A ξ + B φ``, ``y = C ξ + D φ`` (read-only).
    lo, hi : ndarray
        Thresholds of each channel's dead zone ``φ_c = y_c - clip(y_c, lo_c, hi_c)``.
    group, alpha : ndarray
        Channels with the same ``group`` apply the same function ``g`` up to
        scale: ``φ_c = g(alpha_c y_c) / alpha_c``.
    kind : tuple of str
        Per channel: ``"unit L<j> <label>"``, ``"actuator u[k]"`` or ``"fixed point <label>"``.
    layers_per_step : int or None
        ``J`` (None: the exact MPC loop).
    warm_start, saturate : bool
    n_plant : int
        Plant states ``n``; the lifted state is ``(x, w)`` (warm) or ``x``.
    """

    problem: object = field(repr=False)
    net: object = field(repr=False)
    gain: np.ndarray
    layers_per_step: int | None
    warm_start: bool
    saturate: bool
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    group: np.ndarray
    alpha: np.ndarray
    kind: tuple
    bounded_inputs: np.ndarray
    n_plant: int

    def __post_init__(self):
        for name in ("gain", "A", "B", "C", "D", "lo", "hi", "alpha"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))
        g = np.array(self.group, dtype=int)
        g.setflags(write=False)
        object.__setattr__(self, "group", g)
        b = np.array(self.bounded_inputs, dtype=int)
        b.setflags(write=False)
        object.__setattr__(self, "bounded_inputs", b)

    @property
    def n_state(self) -> int:
        """Lifted states: ``n + p`` (warm start) or ``n``."""
        return self.A.shape[0]

    @property
    def n_channels(self) -> int:
        """Channels (dead zones) of the lifted system: ``J p + m`` (bounded inputs ``m``)."""
        return self.B.shape[1]

    @property
    def exact(self) -> bool:
        """True for the exact MPC loop (the network's fixed point, ``J → ∞``)."""
        return self.layers_per_step is None

    @property
    def label(self) -> str:
        """What the loop is, in words (``"2 layers per sample, warm-started"``)."""
        if self.exact:
            return "exact MPC loop"
        start = "warm-started" if self.warm_start else "cold-started"
        return f"{self.layers_per_step} layer{'s' if self.layers_per_step != 1 else ''} per sample, {start}"

    def lurie(self) -> LurieSystem:
        """The lifted system as a :class:`~lurie_cert.lurie.LurieSystem` (slope [0, 1])."""
        return LurieSystem(self.A, self.B, self.C, self.D, (0.0, 1.0), f"closed loop ({self.label})")

    def phi(self, y: np.ndarray) -> np.ndarray:
        """The channels' dead zones at ``y`` (``(channels,)`` or ``(batch, channels)``)."""
        y = np.asarray(y, dtype=float)
        return y - np.clip(y, self.lo, self.hi)

    def outputs(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Solve ``y = C ξ + D φ(y)`` by forward substitution; return ``(y, φ)``.

        Channels are ordered so that ``D`` is strictly lower triangular
        (layer ``j`` uses layers ``< j`` only).  Not for the exact loop.
        """
        if self.exact:
            raise InputError("outputs(): the exact MPC loop has an implicit channel; use simulate()")
        xi = np.asarray(xi, dtype=float)
        y = np.zeros(self.n_channels)
        f = np.zeros(self.n_channels)
        cx = self.C @ xi
        for c in range(self.n_channels):
            y[c] = cx[c] + self.D[c, :c] @ f[:c]
            f[c] = y[c] - min(max(y[c], self.lo[c]), self.hi[c])
        return y, f

    def step(self, xi: np.ndarray) -> np.ndarray:
        """One sample of the lifted system with the true dead zones (for checks)."""
        _, f = self.outputs(xi)
        return self.A @ np.asarray(xi, dtype=float) + self.B @ f

    def initial_state(self, x0: np.ndarray, v0: np.ndarray | None = None) -> np.ndarray:
        """Lifted state ``ξ_0`` after the first sample's network evaluation.

        Warm start: ``(x0, w_0)`` with ``w_0`` the last iterate of the ``J``
        layers run at ``x0`` from ``v0`` (zero when omitted).  Cold start and
        the exact loop: ``x0``.
        """
        x0 = self._state_iv(x0)
        if not self.warm_start or self.exact:
            return x0.copy()
        V0 = None if v0 is None else np.atleast_2d(np.asarray(v0, dtype=float))
        out = unroll(self.net, x0[None, :], depth=self.layers_per_step, gain=self.gain, V0=V0)
        return np.concatenate([x0, out.V[0]])

    def _state_iv(self, x0):
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (self.n_plant,):
            raise DimensionError(f"x0 must have {self.n_plant} entries, found {x0.size}")
        if not np.all(np.isfinite(x0)):
            raise InputError("x0 must be finite")
        return x0

    def simulate(self, x0: np.ndarray | None, steps: int, *, v0: np.ndarray | None = None,
                 xi0: np.ndarray | None = None) -> LoopTrajectory:
        """Run the loop with the actual network code (:func:`lurie_cert.network.unroll`).

        Parameters
        ----------
        x0 : (n,) array_like
            Initial plant state (ignored when ``xi0`` is given).
        steps : int
            Samples.
        v0 : (p,) array_like, optional
            Start of the first sample's network (zero when omitted).
        xi0 : array_like, optional
            Start from a lifted state instead: ``(x_0, w_0)`` (warm start)
            gives ``u_0`` from ``σ(w_0)`` directly and carries ``w_0`` into
            sample 1.

        Returns
        -------
        LoopTrajectory
        """
        A, B = np.asarray(self.problem.A), np.asarray(self.problem.B)
        m = B.shape[1]
        umin, umax = np.asarray(self.problem.u_min), np.asarray(self.problem.u_max)
        steps = _count_iv(steps, "steps")
        if self.exact:
            return self._simulate_exact(x0 if xi0 is None else np.asarray(xi0)[: self.n_plant], steps)
        if xi0 is not None:
            xi0 = np.asarray(xi0, dtype=float).reshape(-1)
            if xi0.shape != (self.n_state,):
                raise DimensionError(f"xi0 must have {self.n_state} entries, found {xi0.size}")
            x = xi0[: self.n_plant].copy()
            V = xi0[self.n_plant:][None, :] if self.warm_start else None
            first_depth = 0 if self.warm_start else self.layers_per_step
        else:
            x = self._state_iv(x0)
            V = None if v0 is None else np.atleast_2d(np.asarray(v0, dtype=float))
            first_depth = self.layers_per_step
        xs, us, unets, xis = [], [], [], []
        for k in range(steps + 1):
            depth = first_depth if k == 0 else self.layers_per_step
            out = unroll(self.net, x[None, :], depth=depth, gain=self.gain, V0=V if self.warm_start or k == 0 else None)
            xs.append(x)
            xis.append(np.concatenate([x, out.V[0]]) if self.warm_start else x.copy())
            if k == steps:
                break
            u_net = out.u[0, :m]
            u = np.clip(u_net, umin, umax) if self.saturate else u_net
            if self.warm_start:
                V = out.V
            unets.append(u_net)
            us.append(u)
            x = A @ x + B @ u
            if not np.all(np.isfinite(x)):
                break
        return LoopTrajectory(np.array(xs), np.array(us).reshape(-1, m), np.array(unets).reshape(-1, m),
                              np.array(xis))

    def simulate_many(self, X0: np.ndarray, steps: int, *, record: bool = False) -> np.ndarray:
        """Run the loop from many plant states at once (network started at zero).

        The same code path as :meth:`simulate` (``unroll``, clip, plant),
        batched over the rows of ``X0``.  Returns the final states ``(batch, n)``,
        or every state ``(steps+1, batch, n)`` with ``record=True``.  Not for
        the exact loop.
        """
        if self.exact:
            raise InputError("simulate_many(): use lurie_cert.simulate.simulate_mpc for the exact loop")
        A, B = np.asarray(self.problem.A), np.asarray(self.problem.B)
        m = B.shape[1]
        umin, umax = np.asarray(self.problem.u_min), np.asarray(self.problem.u_max)
        steps, record = _count_iv(steps, "steps"), _flag(record, "record")
        X = np.array(np.atleast_2d(X0), dtype=float)
        if X.shape[1] != self.n_plant:
            raise DimensionError(f"states must have {self.n_plant} columns, found {X.shape[1]}")
        V = None
        out_x = [X.copy()] if record else None
        with np.errstate(over="ignore", invalid="ignore"):
            for _ in range(steps):
                out = unroll(self.net, X, depth=self.layers_per_step, gain=self.gain, V0=V)
                u = out.u[:, :m]
                if self.saturate:
                    u = np.clip(u, umin, umax)
                if self.warm_start:
                    V = out.V
                X = X @ A.T + u @ B.T
                X[~np.isfinite(X)] = np.inf
                if record:
                    out_x.append(X.copy())
        return np.array(out_x) if record else X

    def _simulate_exact(self, x0, steps):
        from .simulate import simulate_mpc

        cl = simulate_mpc(self.problem, self._state_iv(x0), steps)
        return LoopTrajectory(cl.x, cl.u, cl.u, cl.x.copy())


@dataclass(frozen=True)
class LoopTrajectory:
    """A simulated closed loop.

    Attributes
    ----------
    x : (steps+1, n) plant states
    u : (steps, m) applied (clipped) first moves
    u_net : (steps, m) the network's first moves before clipping
    xi : (steps+1, n_state) lifted states (``(x_k, w_k)`` when warm-started)
    """

    x: np.ndarray
    u: np.ndarray
    u_net: np.ndarray
    xi: np.ndarray


def _count_iv(value, name):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InputError(f"{name}: expected a non-negative integer, found {value!r}")
    return int(value)


def _channel_key(lo, hi):
    """Group key and scale of a dead zone: ``φ(y) = g(α y)/α`` with ``g`` fixed by the key."""
    if np.isfinite(hi) and hi > 0:
        r = lo / hi
        return ("h", -math.inf if not np.isfinite(r) else float(f"{r:.12g}")), 1.0 / hi
    if np.isfinite(lo) and lo < 0:
        r = hi / -lo
        return ("l", math.inf if not np.isfinite(r) else float(f"{r:.12g}")), 1.0 / -lo
    return ("identity",), 1.0


def _loop_iv(problem, layers_per_step, warm_start, saturate):
    if not isinstance(problem, MPCProblem):
        raise InputError("the closed loop needs the plant: give an MPC problem ([system], [cost], ...), "
                         "not a raw QP")
    if layers_per_step is not None:
        if isinstance(layers_per_step, bool) or not isinstance(layers_per_step, (int, np.integer)):
            raise InputError(f"layers_per_step must be a positive integer, found {layers_per_step!r}")
        if layers_per_step < 1:
            raise InputError(f"layers_per_step must be at least 1, found {layers_per_step}")
    umin, umax = np.asarray(problem.u_min), np.asarray(problem.u_max)
    if not (np.all(umin <= 0) and np.all(umax >= 0)):
        k = int(np.flatnonzero((umin > 0) | (umax < 0))[0])
        raise NotStraddling(f"the input bounds of u[{k}] ([{umin[k]:g}, {umax[k]:g}]) exclude 0, so the "
                            "origin is not an equilibrium of the loop; the certificates here are about "
                            "the origin")
    return _flag(warm_start, "warm_start"), _flag(saturate, "saturate")


class NotStraddling(InputError):
    """Input bounds exclude 0: the origin is not an equilibrium."""


class StateDependentThresholds(Exception):
    """The network's thresholds depend on x (state constraints): refused with the reason."""


def closed_loop(problem: MPCProblem, *, layers_per_step: int | None, warm_start: bool = True,
                gain: float | np.ndarray = 0.0, scaling: str | np.ndarray = "jacobi",
                saturate: bool = True) -> ClosedLoop:
    """Build the lifted Lurie system of the plant under a ``J``-layer network.

    Parameters
    ----------
    problem : MPCProblem
        Input bounds only (state constraints make the thresholds move with
        the state; see the module docstring).
    layers_per_step : int or None
        Layers ``J`` per sample; None gives the exact MPC loop.
    warm_start : bool, optional
        Carry the last iterate into the next sample (default) or restart
        from zero.
    gain : float, (p,) or (p, p) array_like, optional
        The unrolling gain ``K`` (default 0).
    scaling : {"jacobi", "auto", "none"} or array, optional
        Row scaling of the units (:func:`lurie_cert.network.implicit_network`).
    saturate : bool, optional
        Clip the first move to the input bounds before the plant (default).

    Returns
    -------
    ClosedLoop

    Raises
    ------
    InputError
        On bad options or a raw QP.
    StateDependentThresholds
        When a threshold depends on the state (state constraints).
    """
    warm_start, saturate = _loop_iv(problem, layers_per_step, warm_start, saturate)
    net = implicit_network(problem, formulation="merged", scaling=scaling)
    if np.abs(net.lox).max(initial=0.0) > 0 or np.abs(net.hix).max(initial=0.0) > 0:
        raise StateDependentThresholds(
            "the problem has state constraints: the units' thresholds move with the plant state, so the "
            "fixed point and the sector description move with x (module docstring); the closed-loop "
            "certificate covers input-bounded problems only")
    p = net.n_units
    K = as_gain(gain, p)
    A, B = np.asarray(problem.A, float), np.asarray(problem.B, float)
    n, m = B.shape
    umin, umax = np.asarray(problem.u_min, float), np.asarray(problem.u_max, float)
    bounded = np.flatnonzero(np.isfinite(umin) | np.isfinite(umax)) if saturate else np.zeros(0, int)
    ms = bounded.size
    J = layers_per_step
    exact = J is None
    warm = warm_start and not exact
    nx = n + p if warm else n
    I = np.eye(p)
    D, Zx, Yf0, Wf0 = (np.asarray(net.D), np.asarray(net.Zx), np.asarray(net.Yf)[:m], np.asarray(net.Wf)[:m])
    lo_u, hi_u = np.asarray(net.lo0), np.asarray(net.hi0)
    labels = net.labels

    # channel layout (offsets into φ), in an order that makes D strictly lower triangular
    blocks = []  # (name, size, lo, hi, kinds)
    unit_kinds = lambda tag: [f"{tag} {labels[i]}" for i in range(p)]
    if exact:
        blocks.append(("F", p, lo_u, hi_u, unit_kinds("fixed point")))
        blocks.append(("sat", ms, umin[bounded], umax[bounded], [f"actuator u[{k}]" for k in bounded]))
    elif warm:
        blocks.append(("L0", p, lo_u, hi_u, unit_kinds("unit L0")))
        blocks.append(("sat", ms, umin[bounded], umax[bounded], [f"actuator u[{k}]" for k in bounded]))
        for j in range(1, J):
            blocks.append((f"L{j}", p, lo_u, hi_u, unit_kinds(f"unit L{j}")))
    else:
        for j in range(1, J + 1):
            blocks.append((f"L{j}", p, lo_u, hi_u, unit_kinds(f"unit L{j}")))
        blocks.append(("sat", ms, umin[bounded], umax[bounded], [f"actuator u[{k}]" for k in bounded]))
    offs, off = {}, 0
    for name, size, *_ in blocks:
        offs[name] = off
        off += size
    nch = off
    width = nx + nch

    # An affine expression in (ξ, φ) is a matrix with `width` columns.
    def phi(name, M):
        E = np.zeros((M.shape[0], width))
        E[:, nx + offs[name]: nx + offs[name] + M.shape[1]] = M
        return E

    X = np.zeros((n, width))
    X[:, :n] = np.eye(n)
    Sb = np.eye(m)[bounded]  # selects the bounded input components
    rows = {}

    def actuator(u_net):
        """Applied move ``u_net - dz(u_net)`` on the bounded components (the ``sat`` channels)."""
        if not ms:
            return u_net
        rows["sat"] = Sb @ u_net
        return u_net - phi("sat", Sb.T)

    if exact:
        rows["F"] = Zx @ X + phi("F", D)  # y* = ζ(x) + D σ(y*)  (lem:imp_NN)
        u_net = Yf0 @ X + phi("F", Wf0)
        x_next = A @ X + B @ actuator(u_net)
        state_next = x_next
    elif warm:
        W = np.zeros((p, width))
        W[:, n:n + p] = I
        rows["L0"] = W
        u_net = Yf0 @ X + phi("L0", Wf0)  # u_k from σ(w_k)
        x_next = A @ X + B @ actuator(u_net)
        z_next = Zx @ x_next
        v, prev = W, "L0"
        for j in range(1, J + 1):
            v = K @ v + (I - K) @ (phi(prev, D) + z_next)
            if j < J:
                rows[f"L{j}"] = v
                prev = f"L{j}"
        state_next = np.vstack([x_next, v])
    else:
        z = Zx @ X
        v = np.zeros((p, width))
        prev = None
        for j in range(1, J + 1):
            v = K @ v + (I - K) @ (z + (phi(prev, D) if prev else 0.0))
            rows[f"L{j}"] = v
            prev = f"L{j}"
        u_net = Yf0 @ X + phi(prev, Wf0)
        x_next = A @ X + B @ actuator(u_net)
        state_next = x_next

    Y = np.vstack([rows[name] for name, size, *_ in blocks if size])
    lo = np.concatenate([b[2] for b in blocks if b[1]])
    hi = np.concatenate([b[3] for b in blocks if b[1]])
    kinds = tuple(k for b in blocks if b[1] for k in b[4])
    keys, alpha = zip(*(_channel_key(a, b) for a, b in zip(lo, hi)))
    index = {}
    group = np.array([index.setdefault(k, len(index)) for k in keys])
    return ClosedLoop(problem, net, K, J, warm, saturate, state_next[:, :nx], state_next[:, nx:],
                      Y[:, :nx], Y[:, nx:], lo, hi, group, np.array(alpha), kinds, bounded, n)


# --------------------------------------------------------------------------
# the SDP: the one Lyapunov inequality with the repeated-nonlinearity supply


class _LoopSDP:
    """(LMI) of :mod:`lurie_cert.multipliers` for a closed loop, ``ρ`` a parameter.

    Supply: per group ``q_g' Λ N_g Λ p_g`` (``p = y - φ``, ``q = φ``,
    ``N_g`` symmetric, off-diagonal ``<= 0``, row sums ``>= 0``: the
    pairwise slope constraints and the circle terms, module docstring),
    plus, for a regional certificate at ``θ > 0``, ``Σ τ_c φ_c (y_c - φ_c -
    θ C_c ξ)``.  With ``repeated=False`` only the diagonal of ``N`` is free
    (the circle criterion).  ``objective="slack"`` maximises the slack of
    the Schur form under ``trace(P) = n`` (bisection on ρ);
    ``objective="region"`` minimises ``t`` with ``L' P L <= t I`` (the
    largest ellipsoid over the states of interest ``ξ = L x``).
    """

    def __init__(self, loop, *, repeated, theta, objective, L=None, solver):
        import cvxpy as cp

        self.loop, self.theta, self.repeated, self.solver = loop, float(theta), repeated, solver
        # Conditioning (an exact change of coordinates; the point is mapped back and
        # verified on the original data): every channel divided by its threshold
        # margin d_c, so that the slabs become |θ C'_c ξ| <= 1.  (A state
        # transform to the origin's Lyapunov coordinates made Clarabel fail.)
        T = Tinv = np.eye(loop.n_state)
        d = np.array([_margin_of(a, b) for a, b in zip(loop.lo, loop.hi)])
        dsc = np.where(np.isfinite(d) & (d > 0), d, 1.0)
        self.T, self.Tinv, self.dsc = T, Tinv, dsc
        A = Tinv @ loop.A @ T
        B = (Tinv @ loop.B) * dsc[None, :]
        C = (loop.C @ T) / dsc[:, None]
        Dm = loop.D * (dsc[None, :] / dsc[:, None])
        alpha = loop.alpha * dsc
        dn = d / dsc
        nx, nch = B.shape
        self.nx, self.nch = nx, nch
        self.Ep = np.hstack([C, Dm - np.eye(nch)])  # p = y - φ (slope L = 1)
        self.Eq = np.hstack([np.zeros((nch, nx)), np.eye(nch)])  # q = φ (slope m = 0)
        self.groups = [np.flatnonzero(loop.group == g) for g in np.unique(loop.group)]
        self.P = cp.Variable((nx, nx), symmetric=True, name="P")
        W = 0
        cons = []
        self.N = []
        for idx in self.groups:
            al = alpha[idx]
            Epg, Eqg = al[:, None] * self.Ep[idx], al[:, None] * self.Eq[idx]
            if repeated and idx.size > 1:
                N = cp.Variable((idx.size, idx.size), symmetric=True)
                off = 1.0 - np.eye(idx.size)
                cons += [cp.multiply(off, N) <= 0, cp.sum(N, axis=1) >= 0]
                W = W + Eqg.T @ N @ Epg
            else:
                N = cp.Variable(idx.size, nonneg=True)
                W = W + Eqg.T @ cp.diag(N) @ Epg
            self.N.append(N)
        self.tau = None
        th = _theta_vector(loop, self.theta)
        if th.any():
            self.tau = cp.Variable(nch, nonneg=True, name="tau")
            self.Ec = self.Ep.copy()
            self.Ec[:, :nx] -= th[:, None] * C  # y - φ - θ_c C_c ξ
            W = W + self.Eq.T @ cp.diag(self.tau) @ self.Ec
        # z' W z = σ >= 0 along trajectories (in the region when θ > 0): the
        # supply of (LMI) in the convention of lurie_cert.multipliers.
        W = 0.5 * (W + W.T)
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        AB = np.hstack([A, B])
        # -(LMI) in the direct form [A B]'P[A B] - blkdiag(ρ²P, 0) + W <= 0 of
        # multipliers.dissipation_matrix: nx + nch rows instead of the Schur
        # form's 2 nx + nch (lmi_expression), which matters for Clarabel, whose
        # cost grows with the sixth power of a cone's size (docs/design-notes.md §6).
        Z = np.zeros((nx, nch))
        R = cp.bmat([[self.rho2 * self.P, Z], [Z.T, np.zeros((nch, nch))]])
        M = R - AB.T @ self.P @ AB - W
        M = 0.5 * (M + M.T)
        dim = M.shape[0]
        if objective == "slack":
            self.t = cp.Variable(name="t")
            cons += [M >> self.t * np.eye(dim), cp.trace(self.P) == nx]
            obj = cp.Maximize(self.t)
        else:
            L = Tinv @ (np.eye(nx) if L is None else L)
            self.t = cp.Variable(name="t")
            # strictness in the channel-normalised units, so that the numpy check's
            # relative margin (1e-8) is met at the point returned
            self.eps = 1e-6
            cons += [M >> self.eps * np.eye(dim), self.P >> self.eps * np.eye(nx),
                     L.T @ self.P @ L << self.t * np.eye(L.shape[1])]
            for c in range(nch):  # ellipsoid {ξ'Pξ <= 1} inside |θ C_c ξ| <= d_c (checked exactly later)
                if th[c] > 0:
                    row = (th[c] * C[c])[None, :]
                    cons.append(cp.bmat([[self.P, row.T], [row, np.array([[dn[c] ** 2]])]]) >> 0)
            obj = cp.Minimize(self.t)
        self.problem = cp.Problem(obj, cons)
        self.options = _CLARABEL_REGION if objective == "region" else {}

    def solve(self, rho):
        import cvxpy as cp

        self.rho2.value = float(rho) ** 2
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if self.solver == "clarabel":
                    self.problem.solve(solver=cp.CLARABEL, **self.options)
                else:
                    self.problem.solve(solver=cp.SCS, **_SCS_OPTIONS)
            status = self.problem.status
        except cp.error.SolverError as exc:
            status = f"solver_error: {str(exc).splitlines()[0][:80]}"
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            status = f"solver_error: {type(exc).__name__}"
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001 -- Clarabel's Rust panics derive from BaseException
            status = f"solver_error: {type(exc).__name__}"
        return status, time.perf_counter() - t0

    def point(self):
        """The solver's point projected onto the exact multiplier set (numpy)."""
        if self.P.value is None:
            return None
        P = self.Tinv.T @ self.P.value @ self.Tinv  # back to ξ = T ξ'
        P = 0.5 * (P + P.T)
        Ns = []
        for idx, N in zip(self.groups, self.N):
            v = np.asarray(N.value, dtype=float)
            if v.ndim == 2:
                v = 0.5 * (v + v.T)
                off = ~np.eye(v.shape[0], dtype=bool)
                v[off] = np.minimum(v[off], 0.0)
                v[np.diag_indices_from(v)] += np.maximum(-v.sum(axis=1), 0.0)  # row sums >= 0
            else:
                v = np.maximum(v, 0.0)
            Ns.append(v)
        tau = None if self.tau is None else np.maximum(np.asarray(self.tau.value, dtype=float), 0.0) / self.dsc ** 2
        return {"P": P, "N": Ns, "tau": tau, "theta": self.theta}


def _margin_of(lo, hi):
    """Distance from 0 to the nearer threshold of a dead zone."""
    return float(min(hi, -lo))


def supply_matrix(loop: ClosedLoop, point: dict) -> np.ndarray:
    """Numeric supply ``W`` (``z' W z >= 0`` along trajectories in the region) at a projected point."""
    nx, nch = loop.n_state, loop.n_channels
    Ep = np.hstack([loop.C, loop.D - np.eye(nch)])
    Eq = np.hstack([np.zeros((nch, nx)), np.eye(nch)])
    W = np.zeros((nx + nch, nx + nch))
    groups = [np.flatnonzero(loop.group == g) for g in np.unique(loop.group)]
    for idx, N in zip(groups, point["N"]):
        al = loop.alpha[idx]
        Nm = N if N.ndim == 2 else np.diag(N)
        W += (al[:, None] * Eq[idx]).T @ Nm @ (al[:, None] * Ep[idx])
    if point.get("tau") is not None and point["theta"] > 0:
        Ec = Ep.copy()
        Ec[:, :nx] -= _theta_vector(loop, point["theta"])[:, None] * loop.C
        W += Eq.T @ np.diag(point["tau"]) @ Ec
    return 0.5 * (W + W.T)


def verify_loop_point(loop: ClosedLoop, point: dict, rho: float, margin: float) -> tuple[bool, dict]:
    """Independent numpy check of (LMI) at ``rho`` for a projected point.

    Returns ``(ok, margins)``: ``lmi = -λ_max(Q)/scale`` and
    ``lyapunov = λ_min(P)/||P||`` must both be at least ``margin``
    (:func:`lurie_cert.multipliers.dissipation_matrix`).
    """
    from .multipliers import dissipation_matrix

    P = point["P"]
    if not np.all(np.isfinite(P)):
        return False, {"lmi": -math.inf, "lyapunov": -math.inf, "required": margin}
    W = supply_matrix(loop, point)
    Q, scale = dissipation_matrix(P, loop.A, loop.B, W, rho)
    lam = float(np.linalg.eigvalsh(Q)[-1])
    ev = np.linalg.eigvalsh(P)
    norm_p = float(max(abs(ev[0]), abs(ev[-1])))
    margins = {"lmi": -lam / scale if scale > 0 else -math.inf,
               "lyapunov": float(ev[0]) / norm_p if norm_p > 0 else -math.inf, "required": margin}
    return margins["lmi"] >= margin and margins["lyapunov"] >= margin, margins


def _verify_or_repair(loop, point, rho, margin, steps=30):
    """Verify at ``rho``; else the smallest ``rho' < 1`` at which exactly this point verifies.

    (LMI) only relaxes as ρ grows, so the check is monotone in ρ.
    """
    ok, margins = verify_loop_point(loop, point, rho, margin)
    if ok:
        return rho, margins
    hi = 1.0 - 1e-9
    ok, m_hi = verify_loop_point(loop, point, hi, margin)
    if not ok:
        return None, margins
    lo, best = rho, (hi, m_hi)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        ok, m = verify_loop_point(loop, point, mid, margin)
        if ok:
            hi, best = mid, (mid, m)
        else:
            lo = mid
        if hi - lo < 1e-7:
            break
    return best


# --------------------------------------------------------------------------
# the certificate


@dataclass(frozen=True)
class ClosedLoopCertificate:
    """Result of :func:`certify_closed_loop`.

    Attributes
    ----------
    certified : bool
        True when a verified certificate (global, or regional with
        ``region``) with ``rate < 1`` was found.
    rate : float or None
        ``V(ξ_{k+1}) <= rate² V(ξ_k)`` with ``V(ξ) = ξ' P ξ`` (inside the
        region when regional).
    lower_bound : float
        A lower bound on the rate reported.  Global (or not certified): the
        largest of the vertex lower bound (linear gains in the class) and,
        with all inputs bounded, ``ρ(A)`` (far from the origin the input is
        saturated, so every global rate is at least that).  Regional: the
        loop's spectral radius at the origin (no constraint active there,
        and the region contains a neighbourhood of it).
    vertex_lower_bound : float
        The vertex lower bound of the lifted slope class.
    layers_per_step : int or None
    warm_start : bool
    region : dict or None
        None for a global certificate; else the invariant ellipsoid
        ``{ξ : ξ' P ξ <= 1}`` (``lyapunov`` is that ``P``), its ``theta``,
        ``x_radius`` and a ``description``.
    reason : str or None
    multiplier : str
    lyapunov : ndarray or None
    margins : dict
    simulated_rate : float or None
        Slowest per-sample decay of simulated trajectories of the actual
        network loop in the certificate's norm, ``max (||ξ_k||_P /
        ||ξ_0||_P)^(1/k)``: it can never exceed a certified rate.
    plant_spectral_radius : float
    notes : tuple of str
    loop : ClosedLoop or None
    """

    certified: bool
    rate: float | None
    lower_bound: float
    layers_per_step: int | None
    warm_start: bool
    region: dict | None
    reason: str | None
    multiplier: str
    lyapunov: np.ndarray | None
    margins: dict
    solver: dict
    simulated_rate: float | None
    plant_spectral_radius: float
    notes: tuple = ()
    loop: ClosedLoop | None = field(default=None, repr=False, compare=False)
    bound_constant: float = 1.0
    point: dict | None = field(default=None, repr=False, compare=False)
    vertex_lower_bound: float | None = None

    def __post_init__(self):
        if self.lyapunov is not None:
            object.__setattr__(self, "lyapunov", _readonly(self.lyapunov))

    @property
    def status(self) -> str:
        """``"certified"`` or ``"not_certified"`` (the CLI's status words)."""
        return "certified" if self.certified else "not_certified"

    @property
    def regional(self) -> bool:
        """True for a regional certificate (an invariant ellipsoid), False for a global one or none."""
        return self.region is not None

    def norm(self, xi: np.ndarray) -> np.ndarray:
        """``||ξ||_P`` (rows of a 2-D array each)."""
        P = self.lyapunov
        xi = np.asarray(xi, dtype=float)
        return np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", xi, P, xi), 0.0))

    def contains(self, x0: np.ndarray, v0: np.ndarray | None = None) -> bool:
        """True if the loop started at ``x0`` (network from ``v0``) is inside the certified set."""
        if not self.certified:
            return False
        if self.region is None:
            return True
        xi = self.loop.initial_state(x0, v0)
        return bool(self.norm(xi) <= 1.0)

    def summary(self) -> str:
        """The certificate for people: kind, rate, region or reason, bounds and margins."""
        what = self.loop.label if self.loop is not None else "closed loop"
        lines = []
        if self.certified:
            kind = "regional" if self.region is not None else "global"
            lines.append(f"CERTIFIED ({kind}): {what}: rate {self.rate:.6g} per sample "
                         f"({self.multiplier} multiplier)")
            if self.region is None:
                c = "" if self.bound_constant == 1.0 else f"{self.bound_constant:.4g} "
                lines.append(f"  ||xi_k||_P <= {c}{self.rate:.6g}^k ||xi_0||_P for every initial state; "
                             f"lower bound {self.lower_bound:.6g}")
            else:
                lines.append("  " + self.region["description"])
                lines.append(f"  lower bound {self.lower_bound:.6g} (the loop's rate at the origin)")
            lines.append(f"  margins: LMI {self.margins.get('lmi', float('nan')):.2e}, "
                         f"P {self.margins.get('lyapunov', float('nan')):.2e}")
        else:
            lines.append(f"NOT CERTIFIED: {what}: {self.reason}")
            lines.append(f"  lower bound {self.lower_bound:.6g}")
        lines.append(f"  plant spectral radius rho(A) = {self.plant_spectral_radius:.6g}")
        if self.simulated_rate is not None:
            lines.append(f"  simulated worst decay of the actual network loop: {self.simulated_rate:.6g}")
        lines.extend(f"  {n}" for n in self.notes)
        return "\n".join(lines)

    def to_json(self) -> dict:
        """Strict-JSON data: ``status``, ``certified``, ``rate``, ``layers_per_step``, ``warm_start``,
        ``region`` (None when global), ``lower_bound``, ``reason``, then the details."""
        out = {
            "status": self.status,
            "certified": bool(self.certified),
            "rate": self.rate,
            "layers_per_step": self.layers_per_step,
            "warm_start": bool(self.warm_start),
            "region": self.region,
            "lower_bound": self.lower_bound,
            "vertex_lower_bound": self.vertex_lower_bound,
            "reason": self.reason,
            "multiplier": self.multiplier,
            "lyapunov": self.lyapunov,
            "margins": self.margins,
            "solver": self.solver,
            "simulated_rate": self.simulated_rate,
            "plant_spectral_radius": self.plant_spectral_radius,
            "bound_constant": self.bound_constant,
            "notes": list(self.notes),
        }
        if self.loop is not None:
            out.update({"saturate": bool(self.loop.saturate), "channels": int(self.loop.n_channels),
                        "lifted_states": int(self.loop.n_state),
                        "scaling": self.loop.net.scaling, "units": int(self.loop.net.n_units)})
        return jsonable(out)


def _spectral_radius(M):
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


def _pick_solver(solver, nch):
    if solver not in ("auto", "clarabel", "scs"):
        raise InputError(f"solver: expected 'auto', 'clarabel' or 'scs', found {solver!r}")
    if solver == "auto":
        return "clarabel" if nch <= CLARABEL_MAX_CHANNELS else "scs"
    return solver


def _initial_map(loop):
    """``L`` with ``ξ_0 = L x_0`` when the first (cold) evaluation stays in its dead zones, and the
    rows ``M`` (with their margins ``d``) that must stay within ``d`` for that.

    Warm start: ``w_0 = v^J(x_0)`` from ``v^0 = 0``; in the dead zones ``σ = 0``
    so ``v^{j+1} = K v^j + (I - K) Zx x``, linear in ``x_0``.
    """
    n = loop.n_plant
    if not loop.warm_start or loop.exact:
        return np.eye(n), np.zeros((0, n)), np.zeros(0)
    net, K = loop.net, np.asarray(loop.gain)
    p = net.n_units
    Z = np.asarray(net.Zx)
    v = np.zeros((p, n))
    rows = []
    for _ in range(loop.layers_per_step):
        v = K @ v + (np.eye(p) - K) @ Z
        rows.append(v)
    d = np.tile(np.minimum(np.asarray(net.hi0), -np.asarray(net.lo0)), len(rows))
    return np.vstack([np.eye(n), v]), np.vstack(rows), d


def _x_radius(P, L, M, d):
    """Radius of the ball of plant states whose lifted start ``L x`` lies in ``{ξ'Pξ <= 1}``,
    within the dead-zone region of the first evaluation (rows ``M``, margins ``d``)."""
    lam = float(np.linalg.eigvalsh(L.T @ P @ L)[-1])
    r = 1.0 / math.sqrt(lam) if lam > 0 else math.inf
    if M.shape[0]:
        nrm = np.linalg.norm(M, axis=1)
        with np.errstate(divide="ignore"):
            r = min(r, float(np.min(np.where(nrm > 0, d / nrm, np.inf))))
    return r


def _theta_vector(loop, theta):
    """θ per channel: θ where the margin ``0 < d_c < inf``, else 0 (the global sector)."""
    d = np.array([_margin_of(a, b) for a, b in zip(loop.lo, loop.hi)])
    return np.where(np.isfinite(d) & (d > 0), float(theta), 0.0)


def _region_level(loop, P, theta):
    """Largest β with ``{ξ'Pξ <= β}`` inside every slab ``|θ_c C_c ξ| <= d_c`` (exact, numpy)."""
    th = _theta_vector(loop, theta)
    if not th.any():
        return math.inf
    Pinv = np.linalg.inv(P)
    Pinv = 0.5 * (Pinv + Pinv.T)
    beta = math.inf
    for c in np.flatnonzero(th):
        g = th[c] * loop.C[c]
        s = float(g @ Pinv @ g)
        if s <= 0:
            continue
        d = _margin_of(loop.lo[c], loop.hi[c])
        beta = min(beta, d * d / s)
    return beta


def _simulated_rate(loop, P, starts, steps, const=1.0):
    """Slowest ``(||ξ_k||_P / (c ||ξ_0||_P))^(1/k)`` over simulated trajectories of the actual loop.

    A certificate ``||ξ_k||_P <= c ρ^k ||ξ_0||_P`` means this never exceeds ρ.
    """
    worst = 0.0
    for xi0 in starts:
        traj = loop.simulate(None, steps, xi0=xi0)
        v = np.sqrt(np.maximum(np.einsum("ki,ij,kj->k", traj.xi, P, traj.xi), 0.0))
        if v[0] <= 0:
            continue
        k = np.arange(1, v.size)
        ratio = v[1:] / (const * v[0])
        pos = ratio > 0
        if pos.any():
            worst = max(worst, float(np.max(ratio[pos] ** (1.0 / k[pos]))))
    return worst


def certify_closed_loop(problem: MPCProblem, *, layers_per_step: int | None, warm_start: bool = True,
                        gain: float | np.ndarray = 0.0, scaling: str | np.ndarray = "jacobi",
                        multiplier: str = "repeated", saturate: bool = True, regional: bool = True,
                        regional_rate: float | None = None, rate_tol: float = 1e-3, margin: float = 1e-8,
                        solver: str = "auto", simulate: bool = True, seed: int = 0,
                        progress: Callable[[str], Any] | None = None) -> ClosedLoopCertificate:
    """Certify the closed loop of ``problem``'s plant under a ``J``-layer network.

    Parameters
    ----------
    problem : MPCProblem
        Input bounds only.
    layers_per_step : int or None
        Layers per sample (None: the exact MPC loop).
    warm_start : bool, optional
        Carry the last iterate across samples (default) or restart from 0.
    gain : float or array_like, optional
        Unrolling gain ``K`` (default 0).
    scaling : str or array, optional
        Row scaling of the units (default ``"jacobi"``).
    multiplier : {"repeated", "circle", "zames-falb"}, optional
        ``"repeated"`` (default): pairwise slope constraints between channels
        that apply the same function, plus the circle terms; never worse
        than ``"circle"``.  ``"circle"`` and ``"zames-falb"`` run
        :func:`lurie_cert.certify.certify_rate` on :meth:`ClosedLoop.lurie`
        (global certificates only).
    saturate : bool, optional
        Clip the first move to the input bounds (default).
    regional : bool, optional
        Look for a regional certificate when no global one exists or is
        found (default True).
    regional_rate : float, optional
        The rate at which the regional ellipsoid is maximised; default
        halfway between the loop's rate at the origin and 1.
    rate_tol, margin : float, optional
        Bisection tolerance on the global rate; relative margin of the
        numpy verification.
    solver : {"auto", "clarabel", "scs"}, optional
    simulate : bool, optional
        Measure the simulated worst decay of the actual network loop in the
        certificate's norm (default True).
    seed : int, optional
    progress : callable, optional
        Called with one-line strings.

    Returns
    -------
    ClosedLoopCertificate
    """
    rate_tol, margin, regional_rate = _certify_iv(multiplier, regional, regional_rate, rate_tol, margin,
                                                  simulate, seed, progress)
    A = np.asarray(problem.A, float) if hasattr(problem, "A") else None
    rho_a = _spectral_radius(A) if A is not None else math.nan
    try:
        loop = closed_loop(problem, layers_per_step=layers_per_step, warm_start=warm_start, gain=gain,
                           scaling=scaling, saturate=saturate)
    except (StateDependentThresholds, NotStraddling) as exc:
        return ClosedLoopCertificate(False, None, 1.0, layers_per_step, bool(warm_start), None, str(exc),
                                     multiplier, None, {}, {}, None, rho_a)
    solver_name = _pick_solver(solver, loop.n_channels)
    if loop.n_channels > MAX_CHANNELS:
        return ClosedLoopCertificate(
            False, None, 1.0, loop.layers_per_step, loop.warm_start, None,
            f"the lifted loop has {loop.n_channels} channels ({loop.layers_per_step} layers x "
            f"{loop.net.n_units} units + {loop.bounded_inputs.size}); the SDP here is limited to "
            f"{MAX_CHANNELS}: use fewer layers per sample", multiplier, None, {}, {}, None, rho_a, (), loop)
    stats = {"name": solver_name, "n_solves": 0, "solve_time": 0.0}
    notes = []

    def say(msg):
        if progress is not None:
            progress(msg)

    # ---- lower bounds: linear gains in the class certified; with all inputs bounded, ρ(A)
    rho_origin = _spectral_radius(loop.A)  # every channel in its dead zone: the loop at the origin
    lb_vertex = _class_lower_bound(loop, multiplier)
    bounded_all = loop.saturate and loop.bounded_inputs.size == loop.problem.m
    lower = max(lb_vertex, rho_a if bounded_all else 0.0)
    if not loop.exact:
        # With every unit active the layer map is v -> (K + (I - K) D) v + ...: if that is not a
        # contraction the iteration diverges there, and J layers are no approximation of the MPC
        # (the certificate is still about this network's loop).
        p = loop.net.n_units
        K = np.asarray(loop.gain)
        rho_layer = _spectral_radius(K + (np.eye(p) - K) @ np.asarray(loop.net.D))
        if rho_layer >= 1.0:
            notes.append(f"the network's layer map with every unit active has spectral radius "
                         f"{rho_layer:.6g} >= 1 at this gain: its iteration diverges there, so J layers do "
                         f"not approximate the MPC (try --gain with lurie_cert.spectral.optimal_scalar_gain)")

    global_reason = None
    if bounded_all and rho_a >= 1.0:
        what = "exponentially unstable" if rho_a > 1.0 + 1e-12 else "not asymptotically stable"
        global_reason = (f"no global certificate can exist: the plant is open-loop {what} "
                         f"(rho(A) = {rho_a:.6g} >= 1) and its inputs are bounded, so far from the "
                         f"origin the saturated input cannot stabilise it; only regional stability "
                         f"can hold")
    elif lb_vertex >= 1.0:
        global_reason = (f"no global certificate with the {multiplier} multiplier can exist: a linear "
                         f"gain in its class gives the lifted loop spectral radius {lb_vertex:.6g} >= 1")

    def refuse(reason):
        return ClosedLoopCertificate(False, None, lower, loop.layers_per_step, loop.warm_start, None,
                                     reason, multiplier, None, {}, stats, None, rho_a, tuple(notes), loop,
                                     vertex_lower_bound=lb_vertex)

    best = None  # (rate, P, margins, region, multiplier label, bound constant)
    if global_reason is None:
        say(f"{loop.label}: global certificate ({multiplier})")
        best = _global(loop, multiplier, lower, rate_tol, margin, solver_name, stats, say)
        if best is None:
            global_reason = (f"no verified global certificate with the {multiplier} multiplier "
                             f"(bisection on the rate in ({lower:.4g}, 1) to {rate_tol:g})")
    if best is None and not regional:
        return refuse(global_reason)
    if best is None:
        if rho_origin >= 1.0:
            return refuse(f"{global_reason}; and no regional certificate exists either: the loop at the "
                          f"origin (no constraint active) has spectral radius {rho_origin:.6g} >= 1")
        rate_r = 0.5 * (1.0 + rho_origin) if regional_rate is None else float(regional_rate)
        if rate_r <= rho_origin:
            raise InputError(f"regional_rate {rate_r:g} is not above the loop's rate at the origin "
                             f"{rho_origin:.6g} (no constraint active): no certificate can give it")
        say(f"{loop.label}: regional certificate at rate {rate_r:.6g}")
        best = _regional(loop, multiplier, rate_r, margin, solver_name, stats, say)
        if best is None:
            return refuse(f"{global_reason}; and no verified regional certificate at rate {rate_r:.6g}")
        notes.append(global_reason)
    rate, P, margins, region, mult_label, const, point = best
    sim = None
    if simulate:
        # the exact loop solves one QP per sample: fewer, shorter trajectories
        starts = _simulation_starts(loop, P, region, seed=seed, count=6 if loop.exact else 24)
        sim = _simulated_rate(loop, P, starts, 40 if loop.exact else 120 if region is not None else 60, const)
        if sim > rate * (1 + 1e-9) + 1e-12:
            # A simulated trajectory slower than a verified rate would be a bug in the
            # lifting or the check: never report such a certificate.
            return refuse(f"internal check failed: a simulated trajectory of the actual network loop "
                          f"decays at {sim:.9g} per sample, slower than the verified rate {rate:.9g}; "
                          f"refusing to certify")
    if const != 1.0:
        notes.append(f"Zames-Falb: ||xi_k||_P <= {const:.4g} rate^k ||xi_0||_P (filter started at zero)")
    return ClosedLoopCertificate(True, float(rate), lower if region is None else rho_origin,
                                 loop.layers_per_step, loop.warm_start, region, None, mult_label, P, margins,
                                 stats, sim, rho_a, tuple(notes), loop, const, point, lb_vertex)


def _number(value, name):
    if isinstance(value, bool):
        raise InputError(f"{name}: expected a number, found {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, found {value!r}") from None


def _certify_iv(multiplier, regional, regional_rate, rate_tol, margin, simulate, seed, progress):
    """The options of :func:`certify_closed_loop` (the loop's own are checked by :func:`closed_loop`)."""
    if multiplier not in MULTIPLIERS:
        raise InputError(f"multiplier: expected one of {', '.join(MULTIPLIERS)}, found {multiplier!r}")
    _flag(regional, "regional")
    _flag(simulate, "simulate")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"seed: expected an integer, found {seed!r}")
    _progress_iv(progress)
    rate_tol, margin = _number(rate_tol, "rate_tol"), _number(margin, "margin")
    if not (0 < rate_tol < 0.5):
        raise InputError(f"rate_tol: expected a number in (0, 0.5), found {rate_tol}")
    if not (0 < margin < 1e-2):
        raise InputError(f"margin: expected a relative margin in (0, 1e-2), found {margin}")
    if regional_rate is not None:
        regional_rate = _number(regional_rate, "regional_rate")
        if not (0 < regional_rate < 1):
            raise InputError(f"regional_rate: expected a number in (0, 1), found {regional_rate}")
    return rate_tol, margin, regional_rate


def _class_lower_bound(loop, multiplier):
    """Largest spectral radius of the lifted loop over linear gains in the class certified.

    ``"circle"`` / ``"zames-falb"`` treat every channel as its own function:
    diagonal gains ``S`` in ``{0, 1}^channels``
    (:func:`lurie_cert.certify.vertex_lower_bound`).  ``"repeated"`` knows that
    the channels of a group apply one function ``g``; ``g(z) = s z`` with
    ``s`` in [0, 1] is in its class, one ``s`` per group, so its vertices are
    ``{0, 1}^groups`` (a diagonal ``S`` that mixes slopes within a group is
    not one function and is no lower bound for it).
    """
    from .certify import vertex_lower_bound

    if loop.exact:
        # the implicit channel: g linear with slope s gives y* = (I - s D)^-1 ζ(x) (s < 1 here)
        return _spectral_radius(loop.A)
    if multiplier != "repeated":
        return vertex_lower_bound(loop.lurie())
    system = loop.lurie()
    groups = np.unique(loop.group)
    best = 0.0
    for bits in range(2 ** min(groups.size, 12)):
        s = np.zeros(loop.n_channels)
        for i, g in enumerate(groups):
            if (bits >> i) & 1:
                s[loop.group == g] = 1.0
        best = max(best, _spectral_radius(system.gain_system(s)))
    return best


def _simulation_starts(loop, P, region, *, seed, count=24):
    """Initial lifted states for the simulated worst decay.

    Regional: random points of the ellipsoid (half of them near its
    boundary).  Global: random directions at sizes from 0.1 to 100 times
    the size at which a channel leaves its dead zone, so that the
    saturated regime is exercised.
    """
    rng = np.random.default_rng(seed)
    Z = rng.standard_normal((count, loop.n_state))
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    if region is not None:
        ev, U = np.linalg.eigh(P)
        R = U / np.sqrt(ev)  # ξ = R z maps the unit ball onto {ξ'Pξ <= 1}
        return (Z * rng.uniform(0.5, 1.0, size=(count, 1))) @ R.T
    d = np.array([_margin_of(a, b) for a, b in zip(loop.lo, loop.hi)])
    c = np.linalg.norm(loop.C, axis=1)
    ok = np.isfinite(d) & (d > 0) & (c > 0)
    base = float(np.max(d[ok] / c[ok])) if ok.any() else 1.0
    return Z * base * 10.0 ** rng.uniform(-1.0, 2.0, size=(count, 1))


def _global(loop, multiplier, lower, rate_tol, margin, solver_name, stats, say):
    if multiplier in ("circle", "zames-falb"):
        from .certify import certify_rate

        try:
            system = loop.lurie()
        except InputError as exc:
            raise InputError(f"the {multiplier} path needs a well-posed Lurie system: {exc}; use "
                             f"multiplier='repeated'") from None
        cert = certify_rate(system, multiplier=multiplier, fir_order=1, rho_tol=rate_tol,
                            margin=margin, progress=say)
        stats["n_solves"] += cert.solver.get("n_solves", 0)
        stats["solve_time"] += cert.solver.get("solve_time", 0.0)
        stats["name"] = cert.solver.get("name")
        if not cert.certified:
            return None
        if cert.multiplier.get("effective_order", 0):
            # Zames-Falb: V is on (ξ, filter); with the filter started at zero
            # ||ξ_k||_Pxx <= c ρ^k ||ξ_0||_Pxx (lurie_cert.certify, bound_constant).
            n = loop.n_state
            Pxx = np.asarray(cert.lyapunov)[:n, :n]
            return (cert.rate, 0.5 * (Pxx + Pxx.T), cert.margins, None, "zames-falb",
                    float(cert.bound_constant), {"certificate": cert})
        return cert.rate, np.asarray(cert.lyapunov), cert.margins, None, multiplier, 1.0, {"certificate": cert}
    sdp = _LoopSDP(loop, repeated=True, theta=0.0, objective="slack", solver=solver_name)

    def attempt(rho):
        status, secs = sdp.solve(rho)
        stats["n_solves"] += 1
        stats["solve_time"] += secs
        if status != "optimal" or sdp.t.value is None or sdp.t.value <= 0:
            say(f"  rate {rho:.6f}: not certified ({status})")
            return None
        pt = sdp.point()
        r, margins = _verify_or_repair(loop, pt, rho, margin)
        say(f"  rate {rho:.6f}: " + ("not certified (verification)" if r is None else f"verified at {r:.6f}"))
        return None if r is None else (r, pt["P"], margins, pt)

    hi = 1.0 - 1e-6
    top = attempt(hi)
    if top is None:
        return None
    best = top
    lo = lower
    hi = best[0]
    probe = lo + rate_tol  # the lower bound is often nearly tight
    if probe < hi:
        res = attempt(probe)
        if res is not None:
            return res[0], res[1], res[2], None, "repeated", 1.0, res[3]
        lo = probe
    while hi - lo > rate_tol:
        mid = 0.5 * (lo + hi)
        res = attempt(mid)
        if res is not None and res[0] < best[0]:
            best = res
        if res is not None and res[0] <= mid:
            hi = mid
        else:
            lo = mid
            hi = min(hi, best[0])
    return best[0], best[1], best[2], None, "repeated", 1.0, best[3]


def _regional(loop, multiplier, rate, margin, solver_name, stats, say):
    """Largest verified invariant ellipsoid at ``rate`` over θ in a grid (module docstring)."""
    L, M, d = _initial_map(loop)
    rho_origin = _spectral_radius(loop.A)
    best = None
    for theta in _THETAS:
        sdp = _LoopSDP(loop, repeated=multiplier == "repeated", theta=theta, objective="region", L=L,
                       solver=solver_name)
        # Solve a little below the rate asked and verify at the rate asked: the
        # point then has margin in the state directions too.
        status, secs = sdp.solve(rate - 0.1 * (rate - rho_origin))
        stats["n_solves"] += 1
        stats["solve_time"] += secs
        if status not in ("optimal", "optimal_inaccurate"):
            say(f"  theta {theta:g}: {status}")
            continue
        pt = sdp.point()
        if pt is None:
            continue
        r, margins = _verify_or_repair(loop, pt, rate, margin)
        if r is None:
            say(f"  theta {theta:g}: verification failed (LMI margin {margins['lmi']:.2e})")
            continue
        beta = _region_level(loop, pt["P"], theta)
        if not (np.isfinite(beta) and beta > 0):
            continue
        # Region {ξ' P_reg ξ <= 1}: (LMI) is homogeneous in (P, N, τ), so the whole
        # point is divided by β and still verifies (checked again below).
        point = {"P": pt["P"] / beta, "N": [N / beta for N in pt["N"]],
                 "tau": None if pt["tau"] is None else pt["tau"] / beta, "theta": theta, "rate": r}
        ok, margins = verify_loop_point(loop, point, r, margin)
        if not ok:
            continue
        rx = _x_radius(point["P"], L, M, d)
        say(f"  theta {theta:g}: verified at rate {r:.6g}, x-radius {rx:.4g}")
        if best is None or rx > best[0]:
            best = (rx, theta, point["P"], margins, point)
    if best is None:
        return None
    rx, theta, P_reg, margins, point = best
    state = "(x, w), w the network's last iterate" if loop.warm_start and not loop.exact else "x"
    region = {
        "kind": "ellipsoid",
        "state": state,
        "lyapunov": P_reg.tolist(),
        "theta": theta,
        "x_radius": rx,
        "rate_at_origin": _spectral_radius(loop.A),
        "description": (
            f"regional: inside the ellipsoid xi' P xi <= 1 in the lifted state {state} the loop stays "
            f"and contracts at rate {point['rate']:.6g} per sample (generalized sector condition with theta = "
            f"{theta:g}: |theta C_c xi| <= d_c keeps each unit within its local sector); it contains "
            f"every plant state with ||x0||_2 <= {rx:.4g} started cold (v0 = 0) at the first sample"),
    }
    return point["rate"], P_reg, margins, region, multiplier if multiplier == "repeated" else "circle", 1.0, point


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
