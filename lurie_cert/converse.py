"""Converse MPC: recover the costs Q, R, P from a piecewise-affine law.

Section 5 of the paper ("Converse results") proposes the region LMIs

    Φ_i' P_i Φ_i - P_i ≺ -(Q + E_i' R E_i),   Φ_i = A + B E_i,

printed there with ``P_i, Q, R ≺ 0`` (and ``≻`` in the LMI): the signs are
wrong, the decrease condition needs ``P_i ≻ 0, Q ⪰ 0, R ≻ 0``
(:func:`region_lmis`).  Even with the right signs they are only a decrease
condition: any stabilising law satisfies them with small enough ``Q, R``,
so they do not pin the costs down (docs/design-notes.md §7).  This module instead
recovers costs that *reproduce the law*:

1. **PWA law** (:mod:`lurie_cert.pwa`): pieces from samples, an MPC or a
   network.
2. **Inverse LQR on the interior piece** ``u0 = E x`` (:func:`inverse_lqr`):
   ``(R + B'PB) E = -B'PA`` and ``Q = P - A_E'PA_E - E'RE`` with
   ``A_E = A + BE``, ``Q ⪰ 0``, ``R ≻ 0``.  These are linear in ``(P, R)``;
   their solutions form a linear space whose dimension, less one for the
   scale, is the *family dimension*.  The trivial solution is excluded by
   ``I ⪯ blkdiag(Q, R) ⪯ αI`` with α minimised (or ``R ⪰ I`` when no
   member has ``Q ≻ 0``).  The family assumes a stationary cost-to-go
   (``P`` = DARE(Q, R)); the seed's ``P~`` is *not* DARE(Q~, R~), so the
   family only gives the starting point.
3. **Noise** (issue 10): ``σ``, the standard deviation of the noise on
   ``u0`` relative to the input range, is given or estimated from the data
   (:func:`lurie_cert.pwa.pwa_with_noise`); it sets the piece tolerances, the
   weight of the data in the fit and the reproduction test.  Inputs beyond
   a bound by at most ``6σ`` are clipped (what the plant applies).
4. **Refinement** over all of ``(Q, R, P)``, ``P`` a free terminal cost: a
   maximum a posteriori fit of the re-solved MPC's first moves at the
   training states, in units of ``σ``, with the prior ``P ≈ DARE(Q, R)``
   where the data do not see ``P`` (``_converse_fit._refine`` says why this
   prior and not a condition-number penalty).  ``Q = L_Q L_Q'``,
   ``R = L_R L_R'`` with ``L_R[0, 0] = 1`` (the scale, never identifiable, is
   fixed there), ``P = L_P L_P'`` keep ``Q, P ⪰ 0`` and ``R ≻ 0``.  The MPC
   law is piecewise affine in x and, on a fixed active set, smooth in the
   costs: the Jacobian is the exact derivative of the active set's KKT
   system (the QP core ``lurie_cert._qp``).
5. **Validation**: the MPC is re-solved with the recovered costs
   (:meth:`MPCProblem.from_arrays` and :func:`solve_exact`) at held-out
   states; errors are relative to ``u_max - u_min`` (or the sample range of
   u when unbounded), and the data are *reproduced* when they are consistent
   with the noise.
6. **Identifiability**: the posterior covariance of the cost directions,
   scale and gauge projected out; directions of ``(Q, R)`` the data do not
   determine make the status "reproduced (equivalence class)" (the costs returned are one member
   of the class that reproduces the data, exit 0), terminal-cost directions
   set by the prior are reported.

The returned costs are normalised to ``trace(R) = m``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from ._converse_fit import _identifiability, _refine, _Solver
from ._converse_inverse import (InverseLQR, _canonical, equivalent_costs, gauge_basis, inverse_lqr,
                                region_lmis)
from .errors import DimensionError, InputError, SolverFailure
from .mpc import QP, MPCProblem, condense
from .pwa import PWALaw, input_scale, pwa_from_samples

__all__ = [
    "Recovery",
    "InverseLQR",
    "inverse_lqr",
    "region_lmis",
    "recover",
    "recover_from_law",
    "recover_from_network",
    "piece_map",
    "validate",
    "gauge_basis",
    "equivalent_costs",
    "check_saturation",
    "clip_to_bounds",
    "STATUSES",
    "model_iv",
]


# --------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class _Model:
    """A cost-free MPC model with its (cost-independent) constraint rows."""

    A: np.ndarray
    B: np.ndarray
    N: int
    u_min: np.ndarray
    u_max: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    qp0: QP
    Phi: np.ndarray
    Gam: np.ndarray

    @property
    def n(self):
        return self.A.shape[0]

    @property
    def m(self):
        return self.B.shape[1]

    @property
    def bounds(self):
        return {"u_min": self.u_min, "u_max": self.u_max, "x_min": self.x_min, "x_max": self.x_max}

    @property
    def input_bounded(self):
        return bool(np.any(np.isfinite(self.u_min)) or np.any(np.isfinite(self.u_max)))

    def problem(self, Q, R, P):
        return MPCProblem.from_arrays(self.A, self.B, Q, R, N=self.N, P=P, **self.bounds)

    def HF(self, Q, R, P):
        """Condensed H and F; linear in (Q, R, P) (docs/design-notes.md §1)."""
        n, N = self.n, self.N
        G3 = self.Gam.reshape(N, n, -1)
        P3 = self.Phi.reshape(N, n, -1)
        H = (np.einsum("iak,ab,ibl->kl", G3[:-1], Q, G3[:-1]) + G3[-1].T @ P @ G3[-1]
             + np.kron(np.eye(N), R))
        F = np.einsum("iak,ab,ibl->kl", G3[:-1], Q, P3[:-1]) + G3[-1].T @ P @ P3[-1]
        return 0.5 * (H + H.T), F


def model_iv(model):
    """Canonical model from ``(A, B, N, bounds)`` (as :func:`lurie_cert.io.load_model` returns) or an MPCProblem."""
    if isinstance(model, MPCProblem):
        A, B, N = model.A, model.B, model.N
        bounds = {"u_min": model.u_min, "u_max": model.u_max, "x_min": model.x_min, "x_max": model.x_max}
    else:
        try:
            A, B, N, bounds = model
        except (TypeError, ValueError):
            raise InputError("model must be (A, B, N, bounds) or an MPCProblem") from None
    bounds = {k: v for k, v in (bounds or {}).items() if v is not None}
    unknown = set(bounds) - {"u_min", "u_max", "x_min", "x_max"}
    if unknown:
        raise InputError(f"unknown bounds {', '.join(sorted(unknown))}")
    A = np.atleast_2d(np.asarray(A, dtype=float))
    n = A.shape[0]
    B0 = np.asarray(B, dtype=float)
    m = B0.reshape(n, -1).shape[1] if B0.size % max(n, 1) == 0 and B0.size else 1
    dummy = MPCProblem.from_arrays(A, B, np.eye(n), np.eye(m), N=N, P=np.eye(n), **bounds)
    qp0 = condense(dummy)
    Phi, Gam = dummy.prediction_matrices()
    return _Model(np.array(dummy.A), np.array(dummy.B), dummy.N, np.array(dummy.u_min), np.array(dummy.u_max),
                  np.array(dummy.x_min), np.array(dummy.x_max), qp0, Phi, Gam)


def _samples_iv(X, U, model, *, min_samples=None):
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    if X.ndim == 1:
        X = X.reshape(-1, 1)
    if U.ndim == 1:
        U = U.reshape(-1, 1)
    n, m = model.n, model.m
    if X.ndim != 2 or X.shape[1] != n:
        raise DimensionError(f"states must have {n} columns (the state dimension), found shape {X.shape}")
    if U.ndim != 2 or U.shape[1] != m:
        raise DimensionError(f"inputs must have {m} columns (the number of inputs), found shape {U.shape}")
    if X.shape[0] != U.shape[0]:
        raise DimensionError(f"{X.shape[0]} states but {U.shape[0]} inputs")
    bad = np.flatnonzero(~(np.isfinite(X).all(axis=1) & np.isfinite(U).all(axis=1)))
    if bad.size:
        raise InputError(f"sample {bad[0] + 1} is not finite (NaN or inf)")
    need = min_samples if min_samples is not None else max(10, 4 * (n + 1) * m)
    if X.shape[0] < need:
        raise InputError(f"too few samples: {X.shape[0]} (at least {need} for {n} states and {m} inputs)")
    return X, U


def clip_to_bounds(U: np.ndarray, model, *, noise: float = 0.0) -> tuple[np.ndarray, int]:
    """Clip inputs beyond the model's bounds by at most the noise; refuse larger violations.

    The plant applies ``clip(u)``: a logged or fitted value a little beyond
    a bound (a fitted network's 10.0000013 for ``u_max = 10``, measurement
    noise on a saturated input) is what the plant would have clipped.  A
    violation larger than ``max(1e-7, 6 noise)`` of the input range cannot
    be noise: the model's bounds are then not the data's, and that is bad
    input.  Returns ``(clipped U, number of entries clipped)``.
    """
    U = np.array(U, dtype=float)
    scale = input_scale(U, model.u_min, model.u_max)
    tol = max(1e-7, 6.0 * float(noise)) * scale
    over = U - model.u_max[None, :]
    under = model.u_min[None, :] - U
    bad = (over > tol[None, :]) | (under > tol[None, :])
    if bad.any():
        r, j = (int(v[0]) for v in np.nonzero(bad))
        side, bound, by = (("above", "u_max", over[r, j]) if over[r, j] > 0 else ("below", "u_min", under[r, j]))
        val = model.u_max[j] if side == "above" else model.u_min[j]
        raise InputError(f"sample {r + 1} has u[{j}] = {U[r, j]:.8g}, {by:.3g} {side} the model's bound "
                         f"{bound} = {val:g} ({by / scale[j]:.1e} of the input range, more than the "
                         f"{tol[j] / scale[j]:.1e} clipped as noise): the model's bounds do not match the data")
    clipped = int(np.sum((over > 0) | (under > 0)))
    return np.clip(U, model.u_min, model.u_max), clipped


def check_saturation(U: np.ndarray, model, *, noise: float = 0.0) -> None:
    """Refuse data that saturate where the model has no bound, or outside its bounds.

    A saturation is a constant extreme value shared by many samples
    (:func:`lurie_cert.pwa.detect_saturation`).  Values beyond a bound by at
    most the noise are clipped first (:func:`clip_to_bounds`).
    """
    from .pwa import detect_saturation

    U, _ = clip_to_bounds(U, model, noise=noise)
    scale = input_scale(U, model.u_min, model.u_max)
    for j, val, cnt, side in detect_saturation(U):
        bound = model.u_max[j] if side > 0 else model.u_min[j]
        if not np.isfinite(bound):
            raise InputError(f"the samples saturate: {cnt} of {U.shape[0]} share u[{j}] = {val:.6g}, but the "
                             f"model has no {'upper' if side > 0 else 'lower'} bound on input {j}; add "
                             f"{'u_max' if side > 0 else 'u_min'} to [constraints]")
        if abs(val - bound) > 1e-7 * scale[j]:
            raise InputError(f"the samples saturate at u[{j}] = {val:.6g} ({cnt} samples), but the model's "
                             f"bound is {bound:g}")


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------

def validate(model, Q: np.ndarray, R: np.ndarray, P: np.ndarray, X: np.ndarray, U: np.ndarray, *,
             u_scale: np.ndarray | None = None, rms: bool = False):
    """Re-solve the MPC with (Q, R, P) at X and return the relative first-move mismatch.

    The mismatch is ``max |u0 - U| / (u_max - u_min)`` per input (the
    sample range of ``U`` for an unbounded input), maximised over states
    and inputs; with ``rms=True`` the pair ``(max, RMS)``.  Every first move
    is an exact, KKT-verified solution (:func:`lurie_cert.exact.solve_exact`);
    an infeasible state gives ``inf``.
    """
    from .exact import solve_exact

    mdl = model if isinstance(model, _Model) else model_iv(model)
    X = np.atleast_2d(np.asarray(X, float))
    U = np.asarray(U, float).reshape(X.shape[0], mdl.m)
    if not X.shape[0]:
        return (float("nan"), float("nan")) if rms else float("nan")
    prob = mdl.problem(Q, R, P)
    sol = solve_exact(prob, X)
    if not np.all(sol.feasible):
        return (np.inf, np.inf) if rms else np.inf
    scale = input_scale(U, mdl.u_min, mdl.u_max) if u_scale is None else u_scale
    err = (np.asarray(sol.u)[:, :mdl.m] - U) / scale
    worst = float(np.abs(err).max(initial=0))
    return (worst, float(np.sqrt(np.mean(err ** 2)))) if rms else worst


# --------------------------------------------------------------------------
# the result
# --------------------------------------------------------------------------

#: statuses of a recovery, and the exit code of ``lurie-cert recover`` for each
# Exit codes: the data reproduced is a right answer, unique or not (then the costs returned are one member
# of the class that reproduces them, of dimension equivalence_class_dimension); only a law not reproduced fails.
STATUSES = {"reproduced": 0, "reproduced (equivalence class)": 0, "not reproduced": 1, "solver_failure": 1}


@dataclass(frozen=True)
class Recovery:
    """Recovered MPC costs and how well they reproduce the law.

    Attributes
    ----------
    Q, R, P : recovered costs.  Among the costs the law cannot tell apart
        (scale and the gauge of :func:`gauge_basis`) the member with the
        best-conditioned ``blkdiag(Q, R)`` is returned, scaled to
        ``trace(R) = m``.
    mismatch : largest first-move error of the re-solved MPC on held-out
        states, relative to ``u_max - u_min`` (sample range if unbounded)
    mismatch_train : the same on the training states
    family_dimension : dimension (modulo scale) of the inverse-LQR family of
        the interior piece (None if no interior piece was found)
    unidentified_dimension : directions of ``(Q, R)``, beyond scale and
        gauge, that the data do not determine to ``IDENTIFY_TOL`` (0: Q and R
        identified)
    pieces : tuple of :class:`~lurie_cert.pwa.Piece`
    reason : why the costs are not identifiable or not reproduced, or what
        the prior (not the data) decided; None when there is nothing to add
    fitting_residuals : largest fitting residual of each piece (relative)
    status : "reproduced" (the re-solved MPC reproduces the data within the
        noise, and the data determine Q and R), "reproduced (equivalence class)" (it
        reproduces them, and so do other stage costs: the costs returned are
        one member of a class of dimension :attr:`equivalence_class_dimension`),
        "not reproduced" (no cost found reproduces the data within the noise)
        or "solver_failure"
    interior : :class:`InverseLQR` of the interior piece (or None)
    initial_mismatch : held-out mismatch of the inverse-LQR member (P the
        stationary cost-to-go, i.e. DARE(Q, R)) before the refinement
    singular_values : sensitivity of the first moves to the costs along each
        singular direction: RMS change of u0, as a share of the input range,
        per 100 % change of the costs (zero for scale and the gauge)
    gauge_dimension : dimension of the gauge (never identifiable, like scale)
    cost_uncertainty : largest standard deviation (relative) of a direction
        of ``(Q, R)`` beyond scale and gauge, given the noise
    terminal_uncertainty : the same for ``P`` (bounded by the prior)
    prior_directions : cost directions where the prior ``P ≈ DARE(Q, R)``
        carries more information than the data (there the prior sets P)
    noise : standard deviation of the noise on u, relative to the input range
    noise_source : "given", "estimated" (local affine fits), "network (exact)"
        (our networks: exact up to their certified error) or "estimated
        (fitted network)" (a feed-forward ReLU network's outputs)
    noise_floor : the noise assumed for exact data (rounding of the data and
        of the re-solved QPs); the fit and the tests use ``max(noise,
        noise_floor)``
    mismatch_rms, residual_rms : RMS error on the held-out and the training
        states, relative
    tolerance : the largest held-out error still consistent with the noise
        (see :func:`recover`)
    duplicates : sample rows dropped as exact duplicates
    clipped : entries of u beyond a bound by at most the noise, clipped
    """

    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    mismatch: float
    mismatch_train: float
    family_dimension: int | None
    unidentified_dimension: int
    pieces: tuple
    reason: str | None
    fitting_residuals: np.ndarray
    status: str
    interior: InverseLQR | None = None
    initial_mismatch: float = float("nan")
    law: PWALaw | None = field(default=None, repr=False)
    train: int = 0
    held_out: int = 0
    singular_values: np.ndarray = field(default=None, repr=False)
    evaluations: int = 0
    gauge_dimension: int = 0
    model: object = field(default=None, repr=False)
    cost_uncertainty: float = float("nan")
    terminal_uncertainty: float = float("nan")
    prior_directions: int = 0
    noise: float = 0.0
    noise_source: str = "estimated"
    noise_floor: float = 0.0
    mismatch_rms: float = float("nan")
    residual_rms: float = float("nan")
    tolerance: float = float("nan")
    duplicates: int = 0
    clipped: int = 0

    def __post_init__(self):
        for a in (self.Q, self.R, self.P, self.fitting_residuals, self.singular_values):
            if isinstance(a, np.ndarray):
                a.setflags(write=False)

    @property
    def reproduced(self):
        """Whether the re-solved MPC reproduces the data within the noise (Q, R may still be a family)."""
        return self.status in ("reproduced", "reproduced (equivalence class)")

    @property
    def identified(self):
        return self.status == "reproduced"

    @property
    def equivalence_class_dimension(self) -> int:
        """Dimension of the set of stage costs (Q, R) that reproduce the data as the returned ones do:
        scale, the gauge, and the directions the data do not determine."""
        return 1 + int(self.gauge_dimension) + int(self.unidentified_dimension)

    def contains(self, Q, R, P, *, rtol=1e-8):
        """Whether (Q, R, P) gives the same law as the recovered costs (same QP up to scale)."""
        return equivalent_costs(self.model, (self.Q, self.R, self.P), (Q, R, P), rtol=rtol)

    def to_json(self):
        return {
            "status": self.status, "reason": self.reason,
            "Q": self.Q.tolist(), "R": self.R.tolist(), "P": self.P.tolist(),
            "noise": float(self.noise), "noise_source": self.noise_source,
            "noise_floor": float(self.noise_floor),
            "mismatch": float(self.mismatch), "mismatch_rms": float(self.mismatch_rms),
            "mismatch_train": float(self.mismatch_train), "residual_rms": float(self.residual_rms),
            "tolerance": float(self.tolerance),
            "family_dimension": self.family_dimension,
            "unidentified_dimension": int(self.unidentified_dimension),
            "equivalence_class_dimension": self.equivalence_class_dimension,
            "unique": self.identified,
            "gauge_dimension": int(self.gauge_dimension),
            "prior_directions": int(self.prior_directions),
            "cost_uncertainty": float(self.cost_uncertainty),
            "terminal_uncertainty": float(self.terminal_uncertainty),
            "pieces": len(self.pieces),
            "piece_kinds": {k: sum(p.kind == k for p in self.pieces)
                            for k in ("interior", "affine", "partly saturated", "saturated")},
            "fitting_residual_max": float(np.max(self.fitting_residuals, initial=0.0)),
            "unassigned_samples": int(self.law.unassigned) if self.law is not None else 0,
            "initial_mismatch": float(self.initial_mismatch),
            "train": int(self.train), "held_out": int(self.held_out),
            "duplicates": int(self.duplicates), "clipped": int(self.clipped),
            "evaluations": int(self.evaluations),
            "normalisation": "best-conditioned blkdiag(Q, R) within scale and gauge, trace(R) = m",
            "prior": "P - DARE(Q, R) ~ 100 % of |DARE(Q, R)|, where the data do not determine P",
        }

    def summary(self):
        def mat(M):
            return "[" + "; ".join(", ".join(f"{v:.6g}" for v in row) for row in np.atleast_2d(M)) + "]"

        k = {kk: v for kk, v in self.to_json()["piece_kinds"].items() if v}
        lines = [f"converse MPC: {self.status}",
                 f"  pieces: {len(self.pieces)} ({', '.join(f'{v} {kk}' for kk, v in k.items())}; "
                 f"largest fitting residual {np.max(self.fitting_residuals, initial=0):.2e})",
                 f"  Q = {mat(self.Q)}", f"  R = {mat(self.R)}", f"  P = {mat(self.P)}",
                 f"  noise: {self.noise:.2e} of the input range ({self.noise_source})",
                 f"  error on {self.held_out} held-out states: max {self.mismatch:.3e}, RMS "
                 f"{self.mismatch_rms:.3e} of the input range (consistent with the noise up to max "
                 f"{self.tolerance:.2e}; training, {self.train} states: max {self.mismatch_train:.3e}, RMS "
                 f"{self.residual_rms:.3e})"]
        if np.isfinite(self.cost_uncertainty):
            lines.append(f"  Q, R determined to ±{self.cost_uncertainty:.1e} (relative, one standard deviation; "
                         f"P to ±{self.terminal_uncertainty:.1e})")
        if self.family_dimension is not None:
            lines.append(f"  inverse-LQR family of the interior piece: dimension {self.family_dimension} "
                         "(modulo scale)")
        if np.isfinite(self.initial_mismatch):
            lines.append(f"  inverse-LQR member with P = DARE(Q, R), before refinement: mismatch "
                         f"{self.initial_mismatch:.3e}")
        if self.gauge_dimension:
            lines.append(f"  never identifiable: scale and a {self.gauge_dimension}-dimensional gauge "
                         "(Q + S - A'SA, R - B'SB, P + S with B'SA = 0 gives the same QP)")
        if self.duplicates or self.clipped:
            lines.append(f"  data: {self.duplicates} duplicate rows dropped, {self.clipped} inputs beyond a "
                         "bound by at most the noise clipped")
        if self.status == "reproduced (equivalence class)":
            lines.append(f"  the costs above are one member of the {self.equivalence_class_dimension}-dimensional "
                         "class of (Q, R) that reproduces the data (scale, gauge and the directions the data do "
                         "not see)")
        if self.reason:
            lines.append(f"  reason: {self.reason}")
        return "\n".join(lines)


# --------------------------------------------------------------------------
# recovery
# --------------------------------------------------------------------------

#: noise assumed for exact data, relative to the input range: the rounding of
#: the data and of the re-solved QPs, amplified by the fit's conditioning
NOISE_FLOOR = 1e-9
#: the floor of the reproduction test for exact data (relative): laws that
#: differ by less are not told apart by any test here
REPRODUCE_FLOOR = 1e-6
#: a direction of (Q, R) whose standard deviation exceeds this (relative) is
#: not determined by the data
IDENTIFY_TOL = 0.1


def _dedupe(X, U):
    """Drop exact duplicate rows (x, u); returns (X, U, dropped, group of each row by state)."""
    XU = np.c_[X, U]
    _, first = np.unique(XU, axis=0, return_index=True)
    first = np.sort(first)
    X, U = X[first], U[first]
    _, group = np.unique(X, axis=0, return_inverse=True)
    return X, U, XU.shape[0] - first.size, np.asarray(group).reshape(-1)


def _split(s, holdout, seed, groups=None):
    """Train / held-out indices; rows of one state (``groups``) never straddle the split."""
    groups = np.arange(s) if groups is None else np.asarray(groups)
    labels = np.unique(groups)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(labels.size)
    h = int(round(holdout * labels.size))
    h = min(max(h, 1 if labels.size > 1 else 0), labels.size - 1) if holdout > 0 else 0
    held = np.isin(groups, labels[perm[:h]])
    return np.flatnonzero(~held), np.flatnonzero(held)


def max_tolerance(noise: float, count: int) -> float:
    """Largest error among ``count`` samples still consistent with Gaussian noise ``noise``.

    ``(z + 1) noise`` with ``z`` the two-sided normal quantile at which the
    largest of ``count`` errors exceeds it with probability 1e-3; the ``+ 1``
    covers an estimated noise level (about 10 % off).  Never below
    :data:`REPRODUCE_FLOOR`.
    """
    from scipy.stats import norm

    z = float(norm.isf(0.5e-3 / max(int(count), 1)))
    return max(REPRODUCE_FLOOR, (z + 1.0) * float(noise))


def rms_tolerance(noise: float, count: int) -> float:
    """Largest RMS error of ``count`` samples consistent with noise: ``noise (1 + 3 / sqrt(count)) + floor``.

    The RMS of ``count`` Gaussian errors has a relative spread of about
    ``1 / sqrt(2 count)``; ``3 / sqrt(count)`` is four of them, with room for
    an estimated noise level.
    """
    return float(noise) * (1.0 + 3.0 / np.sqrt(max(int(count), 1))) + REPRODUCE_FLOOR


def _initial_costs(mdl, law):
    """Starting costs: the inverse-LQR member of the interior piece, else Q = I, R = I."""
    ii = law.interior()
    if ii is not None:
        try:
            inv = inverse_lqr(mdl.A, mdl.B, law.pieces[ii].E)
            return inv, (inv.Q, inv.R, inv.P)
        except (InputError, SolverFailure):
            pass  # no inverse-LQR member: start from the identity costs
    Q0, R0 = np.eye(mdl.n), np.eye(mdl.m)
    try:
        P0 = scipy.linalg.solve_discrete_are(mdl.A, mdl.B, Q0, R0)
    except (np.linalg.LinAlgError, ValueError):
        P0 = np.eye(mdl.n)
    return None, (Q0, R0, P0)


def recover(model, X: np.ndarray, U: np.ndarray, *, noise: float | None = None, holdout: float = 0.2,
            seed: int = 0, rtol: float = 1e-7, law: PWALaw | None = None, max_nfev: int = 200,
            prior_width: float | None = None, check_data: bool = True, X_held: np.ndarray | None = None,
            U_held: np.ndarray | None = None, noise_source: str | None = None) -> Recovery:
    """Recover (Q, R, P) from first moves ``U`` of an MPC at states ``X``.

    1. **Data.** Exact duplicate rows are dropped; rows of one state never
       straddle the split.  The noise ``σ`` (standard deviation, relative to
       ``u_max - u_min``) is ``noise`` or estimated from local affine fits
       (:func:`lurie_cert.pwa.estimate_noise`); inputs beyond a bound by at
       most ``6σ`` are clipped (what the plant applies), larger violations
       refused.  The piece tolerances follow ``σ``
       (:func:`lurie_cert.pwa.pwa_from_samples`).
    2. **Start.** Inverse LQR on the interior piece (its ``P`` is
       DARE(Q, R)).
    3. **Fit.** Maximum a posteriori over ``(Q, R, P)``: the first moves of
       the re-solved MPC against the data in units of ``max(σ, NOISE_FLOOR)``,
       with the prior ``P ≈ DARE(Q, R)`` (``_converse_fit._refine``), by a
       homotopy in the data: the states nearest the origin (fewest active
       constraints, closest to the interior law) first, then wider shares,
       each from the previous solution, and at the full data set from three
       starts (the homotopy's end, the inverse-LQR member and the latter with
       ``3 P``): the best is kept.
    4. **Normalisation.** The best-conditioned member of the scale-and-gauge
       class, ``trace(R) = m``.
    5. **Validation.** The MPC is re-solved exactly at the held-out states
       (or ``X_held``) and at the training states; the data are reproduced
       when both errors are consistent with the noise: the largest below
       ``max_tolerance``, the RMS below ``rms_tolerance`` (in this module).
    6. **Identification.** The posterior standard deviations of the cost
       directions (``_converse_fit._uncertainty``): ``(Q, R)`` is identified
       when every direction beyond scale and gauge is determined to
       ``IDENTIFY_TOL`` with ``P`` held within the prior's width of DARE.

    Parameters
    ----------
    model : (A, B, N, bounds) as :func:`lurie_cert.io.load_model` returns,
        or an MPCProblem (its costs are ignored)
    X : (s, n) states
    U : (s, m) first moves
    noise : standard deviation of the noise on ``U``, relative to the input
        range (``u_max - u_min``, the sample range of an unbounded input);
        ``None``: estimated from the data; 0: exact data
    holdout : share of the samples kept out of the fit for validation
        (ignored when ``X_held`` and ``U_held`` are given)
    seed : seed of the train / held-out split
    rtol : relative tolerance of the piece fits for exact data
    law : a PWALaw already extracted from these samples (else it is fitted)
    max_nfev : evaluations allowed to each least-squares start
    prior_width : width of the prior on ``P`` relative to ``|DARE(Q, R)|``
        (default ``_converse_fit.PRIOR_WIDTH`` = 1)
    check_data : refuse saturation the model cannot explain (InputError)
    noise_source : label of the noise in the result (default "given" or
        "estimated")

    Returns
    -------
    Recovery
    """
    from ._converse_fit import PRIOR_WIDTH, _uncertainty
    from .pwa import estimate_noise, pwa_with_noise

    prior_width = PRIOR_WIDTH if prior_width is None else float(prior_width)
    if not (np.isfinite(prior_width) and prior_width > 0):
        raise InputError(f"prior_width {prior_width}: must be positive and finite")
    mdl = model if isinstance(model, _Model) else model_iv(model)
    X, U = _samples_iv(X, U, mdl)
    n, m = mdl.n, mdl.m
    s_in = X.shape[0]
    X, U, duplicates, groups = _dedupe(X, U)
    if X.shape[0] < s_in:
        _samples_iv(X, U, mdl)  # still enough samples after dropping the duplicates
    if noise is None:
        if law is None:
            law, sigma = pwa_with_noise(X, np.clip(U, mdl.u_min, mdl.u_max), u_min=mdl.u_min,
                                        u_max=mdl.u_max, rtol=rtol)
        else:
            sigma = estimate_noise(X, U, u_min=mdl.u_min, u_max=mdl.u_max)
        source = noise_source or "estimated"
    else:
        sigma = float(noise)
        if not (np.isfinite(sigma) and sigma >= 0):
            raise InputError(f"noise {noise}: must be a finite number >= 0 (a share of the input range)")
        source = noise_source or "given"
    U, clipped = clip_to_bounds(U, mdl, noise=sigma)
    if check_data:
        check_saturation(U, mdl, noise=sigma)
    noise_eff = max(sigma, NOISE_FLOOR)
    scale = input_scale(U, mdl.u_min, mdl.u_max)
    if X_held is not None:
        tr = np.arange(X.shape[0])
        Xh = np.atleast_2d(np.asarray(X_held, float))
        Uh, _ = clip_to_bounds(np.asarray(U_held, float).reshape(-1, m), mdl, noise=sigma)
    else:
        tr, ho = _split(X.shape[0], holdout, seed, groups)
        Xh, Uh = X[ho], U[ho]
    Xt, Ut = X[tr], U[tr]
    if law is None:
        law = pwa_from_samples(X, U, u_min=mdl.u_min, u_max=mdl.u_max, rtol=rtol, noise=sigma)
    sat_tol = max(1e-9, 4.0 * sigma) * scale
    at_bound = ((np.isfinite(mdl.u_max) & (np.abs(Ut - mdl.u_max) <= sat_tol))
                | (np.isfinite(mdl.u_min) & (np.abs(Ut - mdl.u_min) <= sat_tol)))
    informative = bool(np.any(~at_bound))
    interior, start = _initial_costs(mdl, law)
    Q0, R0, P0 = start
    initial_mismatch = validate(mdl, Q0, R0, P0, Xh, Uh, u_scale=scale) if interior is not None else float("nan")
    evaluations = 0
    if informative:
        # homotopy in the data: the states nearest the origin first (fewer
        # pieces, closest to the interior law), then wider shares
        order = np.argsort(np.linalg.norm(Xt / np.maximum(np.abs(Xt).max(axis=0), 1e-300), axis=1))
        cur = start
        for frac in (0.25, 0.5, 1.0):
            sel = np.sort(order[: max(int(frac * order.size), min(order.size, 4 * (n + 1)))])
            if frac < 1.0 and not np.any(~at_bound[sel]):
                continue
            starts = [cur] if frac < 1.0 else [cur, start, (start[0], start[1], 3.0 * start[2])]
            th, par, ev, rms_fit, solver = _refine(mdl, Xt[sel], Ut[sel], scale, starts, noise=noise_eff,
                                                   max_nfev=max_nfev, prior_width=prior_width)
            evaluations += ev
            cur = par.matrices(th)
        # the data may be more precise than the noise estimate (kinks inflate
        # the local fits of exact data): then the residual is the better
        # measure, and one more pass weighs the data against the prior by it
        # The reverse: a residual far above the noise (a fitted network's
        # systematic error, a law no MPC of this model generates) gets the
        # data weighed by the residual it leaves, as in classical regression,
        # so that the prior still bounds P along the directions the data barely
        # see.  The status still compares the residual with the noise.
        fit_noise = noise_eff
        if rms_fit < 0.5 * noise_eff or rms_fit > 2.0 * noise_eff:
            fit_noise = max(rms_fit, NOISE_FLOOR)
            th, par, ev, rms_fit, solver = _refine(mdl, Xt, Ut, scale, [cur], noise=fit_noise,
                                                   max_nfev=max_nfev, prior_width=prior_width)
            evaluations += ev
            cur = par.matrices(th)
        Q, R, P = cur
    else:
        Q, R, P = start
        solver = _Solver(mdl, Xt)
        fit_noise = noise_eff
    Q, R, P = (0.5 * (M + M.T) for M in (Q, R, P))
    Q, R, P = _canonical(mdl, Q, R, P)
    c = np.trace(R) / m
    Q, R, P = Q / c, R / c, P / c
    # every reported error from a fresh MPCProblem and solve_exact (KKT-verified)
    mismatch_train, residual_rms = validate(mdl, Q, R, P, Xt, Ut, u_scale=scale, rms=True)
    mismatch, mismatch_rms = validate(mdl, Q, R, P, Xh, Uh, u_scale=scale, rms=True)
    Uf = solver.solve(*mdl.HF(Q, R, P))
    sv, _, dirs = _identifiability(mdl, solver, Q, R, P, Uf, scale)
    g = len(gauge_basis(mdl.A, mdl.B))
    # the posterior spread of the costs, with the noise the residual shows
    # (the classical estimate) where the data are more precise than assumed
    unc = _uncertainty(mdl, solver, Q, R, P, Uf, scale, max(min(fit_noise, noise_eff), residual_rms, NOISE_FLOOR),
                       prior_width=prior_width)
    qr_std, p_std = unc["qr_std"], unc["p_std"]
    cost_uncertainty = float(qr_std.max(initial=0.0))
    terminal_uncertainty = float(p_std.max(initial=0.0))
    unident = int(np.sum(qr_std > IDENTIFY_TOL))
    tol_max_h = max_tolerance(noise_eff, Uh.size)
    tol_rms_h = rms_tolerance(noise_eff, Uh.size)
    reproduced = bool(mismatch_train <= max_tolerance(noise_eff, Ut.size)
                      and residual_rms <= rms_tolerance(noise_eff, Ut.size))
    if Xh.shape[0]:
        reproduced &= bool(mismatch <= tol_max_h and mismatch_rms <= tol_rms_h)
    kinds = law.kinds()
    noise_text = (f"noise {sigma:.1e} of the input range ({source})" if sigma > NOISE_FLOOR
                  else f"exact data (noise {sigma:.0e}, {source}; floor {NOISE_FLOOR:.0e})")
    reason, status = None, "reproduced"
    if not informative:
        reason = ("every sample is saturated: the law is constant on each piece and carries no "
                  "information about Q, R or P (nothing is identifiable)")
        status = "reproduced (equivalence class)"
        unident = len(dirs) - 1 - g
    elif not reproduced:
        reason = (f"no cost found reproduces the data within the noise: held-out error max {mismatch:.2e}, "
                  f"RMS {mismatch_rms:.2e}; training max {mismatch_train:.2e}, RMS {residual_rms:.2e}; "
                  f"{noise_text} allows max {tol_max_h:.1e}, RMS {tol_rms_h:.1e}. The law may not come "
                  "from an MPC of this model (horizon, bounds), or the noise is larger than assumed"
                  + ("; a fitted network's error against the MPC it imitates is systematic, not seen by the "
                     "noise estimate: give it with --noise if it is known" if "fitted" in source else ""))
        status = "not reproduced"
    elif unident > 0:
        only_interior = kinds["affine"] == 0 and kinds["partly saturated"] == 0
        what = ("only the interior piece (and saturated ones) were sampled" if only_interior
                else "the pieces sampled do not determine every stage-cost entry")
        reason = (f"{what}: {unident} direction{'s' if unident > 1 else ''} of (Q, R) besides scale"
                  f"{' and the ' + str(g) + '-dimensional gauge' if g else ''} are determined only to "
                  f"±{cost_uncertainty:.1e} (relative, one standard deviation; {noise_text}), even with the "
                  f"terminal cost held near DARE(Q, R). The costs returned reproduce the data (held-out max "
                  f"{mismatch:.1e}), and so do other stage costs")
        status = "reproduced (equivalence class)"
    elif unc["prior_directions"]:
        k = unc["prior_directions"]
        reason = (f"the data, reproduced within the noise ({noise_text}; held-out max {mismatch:.1e}, "
                  f"RMS {mismatch_rms:.1e}), determine Q and R to ±{cost_uncertainty:.1e}; {k} direction"
                  f"{'s' if k > 1 else ''} of the terminal cost barely move the first moves at these states "
                  f"and {'are' if k > 1 else 'is'} set by the prior P ≈ DARE(Q, R) (P determined to "
                  f"±{terminal_uncertainty:.1e}, relative)")
    return Recovery(Q, R, P, float(mismatch), float(mismatch_train),
                    interior.family_dimension if interior is not None else None, int(unident),
                    tuple(law.pieces), reason, law.fitting_residuals(), status, interior,
                    float(initial_mismatch), law, int(Xt.shape[0]), int(Xh.shape[0]), sv, evaluations,
                    g, mdl, cost_uncertainty, terminal_uncertainty, int(unc["prior_directions"]),
                    float(sigma), source, NOISE_FLOOR, float(mismatch_rms), float(residual_rms),
                    float(tol_max_h), int(duplicates), int(clipped))


def recover_from_law(model, law, **kwargs):
    """Recover costs from a :class:`~lurie_cert.pwa.PWALaw` (its samples are the data)."""
    return recover(model, law.X, law.U, law=law, **kwargs)


# --------------------------------------------------------------------------
# from networks
# --------------------------------------------------------------------------

def _network_law(network, m):
    """``(first-move function, PWA-law function or None, n, declared box, kind)`` of a network object.

    ``kind`` is "exact" for our networks (their law is the MPC's, to their
    certified error: activation patterns give its exact pieces) and "fitted"
    for a feed-forward ReLU network (an approximation of some law: its
    thousands of activation pieces are not the MPC's, so its outputs are
    treated as samples, with a noise level, and the PWA law is fitted to
    them).
    """
    from .network import ImplicitNetwork, unroll
    from .pwa import ReLUNetwork, network_fixed_point, pwa_from_network

    if isinstance(network, ReLUNetwork):
        if network.outputs < m:
            raise DimensionError(f"the network has {network.outputs} outputs, the model {m} inputs")

        def f(X):
            return network(X)[:, :m]

        return f, None, network.n, None, "fitted"
    built = network if (hasattr(network, "net") and not isinstance(network, ImplicitNetwork)) else None
    net = built.net if built is not None else network
    if not isinstance(net, ImplicitNetwork):
        raise InputError(f"unsupported network object {type(network).__name__}")
    if net.m != m:
        raise DimensionError(f"the network has {net.m} inputs per stage, the model {m}")
    if built is not None:
        depth, gain = int(built.depth), np.asarray(built.gain)
        box = ((np.asarray(built.region_lo, float), np.asarray(built.region_hi, float))
               if hasattr(built, "region_lo") else None)

        def f(X):
            return unroll(net, X, depth=depth, gain=gain).u[:, :m]

        def pieces(X, u_min, u_max):
            return pwa_from_network(net, X, depth=depth, gain=gain, u_min=u_min, u_max=u_max)

        return f, pieces, net.n, box, "exact"

    def f(X):
        return network_fixed_point(net, X)[0][:, :m]

    def pieces(X, u_min, u_max):
        return pwa_from_network(net, X, u_min=u_min, u_max=u_max)

    return f, pieces, net.n, None, "exact"


def recover_from_network(model, network, *, box=None, samples: int = 400, held_out: int = 200, seed: int = 0,
                         noise: float | None = None, **kwargs) -> Recovery:
    """Recover costs from a network's law of the first move.

    The network's outputs are clipped to the input bounds (what the plant
    applies: a fitted network's 10.0000013 for ``u_max = 10`` is 10).
    States are drawn uniformly from ``box``, which is never grown.

    Parameters
    ----------
    model : (A, B, N, bounds) or MPCProblem
    network : an :class:`~lurie_cert.network.ImplicitNetwork` (its limit law:
        the exact fixed point), a built network (an object with ``.net``,
        ``.gain``, ``.depth``, as :func:`lurie_cert.netfile.load_network`
        returns: the unrolled law at that depth) or a
        :class:`~lurie_cert.pwa.ReLUNetwork` (a fitted approximation, read as
        samples)
    box : (lo, hi) state box to sample; default: the network file's
        declared region (``region_lo``, ``region_hi``); a network without one
        needs ``box`` (InputError otherwise)
    samples, held_out : training and fresh validation states
    noise : as in :func:`recover`; default 0 for our networks (exact up to
        their certified error) and estimated from the outputs for a fitted
        ReLU network
    """
    mdl = model if isinstance(model, _Model) else model_iv(model)
    f, pieces, n_net, declared, kind = _network_law(network, mdl.m)
    if n_net != mdl.n:
        raise DimensionError(f"the network takes {n_net} states, the model has {mdl.n}")
    if box is None:
        if declared is None:
            raise InputError("the network declares no state region: give the box to sample "
                             "(--state-box lo:hi,...), for example the region it was trained on")
        box = declared
    lo, hi = (np.asarray(b, float).reshape(mdl.n) for b in box)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise InputError(f"the state box must be finite with lo < hi, found lo = {lo.tolist()}, hi = {hi.tolist()}")
    rng = np.random.default_rng(seed)
    X = rng.uniform(lo, hi, (int(samples), mdl.n))
    Xh = rng.uniform(lo, hi, (int(held_out), mdl.n))
    Uh = np.clip(f(Xh), mdl.u_min, mdl.u_max)
    if kind == "exact":
        law = pieces(X, mdl.u_min, mdl.u_max)
        U = np.clip(law.U, mdl.u_min, mdl.u_max)
        return recover(mdl, X, U, law=law, X_held=Xh, U_held=Uh, check_data=False,
                       noise=0.0 if noise is None else noise,
                       noise_source="network (exact)" if noise is None else None, **kwargs)
    U = np.clip(f(X), mdl.u_min, mdl.u_max)
    return recover(mdl, X, U, X_held=Xh, U_held=Uh, check_data=False, noise=noise,
                   noise_source="estimated (fitted network)" if noise is None else None, **kwargs)


def piece_map(recovery, X, *, rtol=1e-6):
    """Piece of the recovered law at each state of ``X`` (for partition plots).

    The MPC is re-solved with the recovered costs (batched, each KKT point
    verified) and each state gets the first piece of the data's PWA law
    whose affine law matches its first move to ``rtol`` of the input scale;
    -1 where none does (a piece the data never met).
    """
    mdl = recovery.model
    X = np.atleast_2d(np.asarray(X, float))
    solver = _Solver(mdl, X)
    H, F = mdl.HF(recovery.Q, recovery.R, recovery.P)
    U = solver.solve(H, F)[:, :mdl.m]
    law = recovery.law
    scale = input_scale(law.U, mdl.u_min, mdl.u_max)
    out = np.full(X.shape[0], -1)
    for i, p in enumerate(law.pieces):
        hit = (out < 0) & np.all(np.abs(p(X) - U) <= rtol * scale, axis=1)
        out[hit] = i
    return out
