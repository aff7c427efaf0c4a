"""The plant under a J-layer network as one lifted Lurie system, warm-started across samples.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .._util import readonly
from ..errors import DimensionError, InputError, NotStraddling, StateDependentThresholds
from ..lurie import LurieSystem
from ..mpc import MPCProblem
from ..network import as_gain, implicit_network, unroll

__all__ = ["ClosedLoop", "LoopTrajectory", "closed_loop", "NotStraddling", "StateDependentThresholds"]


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
        from ..simulate import simulate_mpc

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
