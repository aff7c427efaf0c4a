"""Build a network for a tolerance over a box of states: candidates, certificates, measured work.

``build_network`` is the pipeline behind ``lurie-cert build``:

1. the merged implicit network (docs/design-notes.md §3) under each candidate row
   scaling (§4): Jacobi, and the minimum-condition-number scaling centred
   arithmetically (best for K = 0) or geometrically (best for the optimal
   gain, :mod:`lurie_cert.spectral`);
2. refusal, with the reason, where no certificate can exist (§2);
3. for each scaling, the candidate gains allowed by ``structure``: K = 0,
   the optimal scalar gain, the fastest certified gain; each with a circle
   certificate verified in numpy (incremental, so Banach bounds hold) and
   its a priori depth for the tolerance over the box (§5);
4. the work each candidate actually needs on sampled states, with the
   verified polish (:mod:`lurie_cert.polish`) on a few schedules: the gain
   that certifies fastest is not the one that identifies the active set
   fastest (docs/design-notes.md §8), and every candidate is sound, so the cheapest
   is kept;
5. a check of the chosen network against the exact MPC on sampled states:
   every reported bound must hold, or nothing is built.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ._util import check_choice, format_state
from .bounds import apriori_depth, box_vertices
from .errors import InfeasibleStateError, InputError, NotCertifiable
from .netfile import BuiltNetwork, PolishSchedule
from .network import FORMULATIONS, SCALINGS, implicit_network, obstruction

__all__ = ["build_network", "synthesize_network", "BuildResult", "NetworkSynthesis", "SCHEDULES",
           "MEASURED_SCHEDULES", "STRUCTURES"]

STRUCTURES = ("full", "diagonal", "scalar")  # the gains ``structure=`` allows

# Polish schedules tried on the samples: (first layer, every, active-set steps).  Every
# candidate is measured with the first; the best three with all of them.
SCHEDULES = (PolishSchedule(1, 1, 8), PolishSchedule(1, 1, 4), PolishSchedule(2, 1, 8),
             PolishSchedule(4, 1, 8), PolishSchedule(8, 2, 8), PolishSchedule(16, 4, 8))
OBJECTIVES = ("mean", "worst-case")
_SIMD = 4  # a layer runs over SIMD lanes of states; the polish is scalar
# Schedules tried for a network without a convergence certificate, each with and without the
# active-set cache: its single-pivot search moves one unit per solve, so it needs more steps,
# and predicts a nearly right set from fewer layers.
MEASURED_SCHEDULES = (PolishSchedule(1, 1, 32), PolishSchedule(2, 1, 16), PolishSchedule(4, 4, 16),
                      PolishSchedule(16, 4, 16))
_TIMING_REPEATS = 3
_TIMING_STATES = 1500  # certified sampled states (repeated) per timed run
_NO_CACHE_MARGIN = 1.1  # a network without a cache is kept unless one with a cache is this much faster


_SCALING_NAMES = {"none": "none", "jacobi": "jacobi", "auto": "min-condition (geometric)"}


@dataclass(frozen=True)
class NetworkSynthesis:
    """Outcome of :func:`synthesize_network`: the network (named by the scaling it uses) and its gain.

    Attributes
    ----------
    net : ImplicitNetwork
        ``net.scaling`` names the scaling actually used (``none``, ``jacobi``,
        ``min-condition (geometric)``).
    synthesis : Synthesis
        The gain, its certificate (may be uncertified) and the lower bound.
    """

    net: object
    synthesis: object

    @property
    def certified(self) -> bool:
        return bool(self.synthesis.certified)

    @property
    def gain(self) -> np.ndarray:
        return np.asarray(self.synthesis.gain)

    def summary(self) -> str:
        return (f"{self.net.formulation} formulation, {self.net.scaling} scaling\n" + self.synthesis.summary())

    def to_json(self) -> dict:
        return {**self.synthesis.to_json(), "scaling": self.net.scaling,
                "scale": np.asarray(self.net.scale).tolist(), "formulation": self.net.formulation}


def synthesize_network(problem, *, formulation="merged", scaling="auto", structure="full",
                       multiplier="circle", fir_order=1, progress=None) -> NetworkSynthesis:
    """Fastest certified gain for the network of ``problem``, over the candidate scalings.

    ``scaling="auto"`` tries Jacobi and the minimum-condition-number scaling
    (centred geometrically, which suits a synthesised gain;
    :mod:`lurie_cert.spectral`) and keeps the faster certified rate, Jacobi
    on ties, so it is never worse than Jacobi.  Raises
    :class:`NotCertifiable` where no certificate can exist.  Returns a
    :class:`NetworkSynthesis`; the synthesis may be uncertified.
    """
    from .multipliers import Multiplier
    from .synthesize import synthesize_gain

    _check_options(formulation, scaling, structure)
    Multiplier.from_options(multiplier, fir_order)  # the one validation of multiplier= and fir_order=
    names = ["jacobi", "auto"] if scaling == "auto" else [scaling]
    best = None
    for name in names:
        net = implicit_network(problem, formulation=formulation, scaling=name, centring="geometric")
        net = net.with_scale(net.scale, _SCALING_NAMES.get(name, name))
        obs = obstruction(net)
        if obs is not None:
            raise NotCertifiable(obs.reason)
        syn = synthesize_gain(net.D, structure=structure, multiplier=multiplier, fir_order=fir_order,
                              progress=progress)
        if best is None or (syn.certified and (not best.certified or syn.rate < best.synthesis.rate - 1e-9)):
            best = NetworkSynthesis(net, syn)
    return best


@dataclass(frozen=True)
class BuildResult:
    """Outcome of :func:`build_network`.

    Attributes
    ----------
    built : BuiltNetwork
    chosen : dict
        The candidate kept (scaling, gain, rate, lower bound, depth, schedule,
        measured work) and ``why``.
    candidates : tuple of dict
        Every candidate tried, with its certificate and measured work.
    check : dict
        The sampled check against the exact MPC: states, worst error, worst
        bound, unsound states (must be 0), polished fraction.
    """

    built: BuiltNetwork
    chosen: dict
    candidates: tuple
    check: dict
    status: str = "certified"
    reason: str | None = None
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        b = self.built
        return {
            "status": self.status, "certified": b.certified, "reason": self.reason,
            "depth_is": "certified a priori depth" if b.certified else "measured cap (not a bound)",
            "claim": b.claim, "depth": int(b.depth), "tol": float(b.tol),
            "rate": b.rate, "error_bound": b.error_bound,
            "lower_bound": self.chosen.get("lower_bound"),
            "scaling": b.net.scaling, "scale": np.asarray(b.net.scale).tolist(),
            "formulation": b.net.formulation, "units": int(b.net.n_units),
            "state_box": [np.asarray(b.region_lo).tolist(), np.asarray(b.region_hi).tolist()],
            "state_region": b.state_region.to_json(),
            "region_multipliers": (None if b.region_multipliers is None
                                   else np.asarray(b.region_multipliers).tolist()),
            "polish": b.polish.to_json(), "chosen": self.chosen, "candidates": list(self.candidates),
            "check": self.check, **self.extra,
        }

    def summary(self) -> str:
        b, c, k = self.built, self.chosen, self.check
        if not b.certified:
            box = b.state_region.describe()
            part = ""
            if "feasible_fraction" in self.extra:
                part = (f" (its feasible part: {100 * self.extra['feasible_fraction']:.1f}% of it, "
                        f"{self.extra['feasible_fraction_scope']})")
            return "\n".join([
                f"NETWORK WITHOUT A CONVERGENCE CERTIFICATE (measured): {b.net.n_units} units, K = 0, "
                f"{b.net.scaling} scaling",
                f"  {self.reason}",
                f"  on {k['states']} sampled states of {box}{part} (measured): "
                f"{100 * (1 - k['uncertified_share']):.2f}% certified within tol {b.tol:g} by the cap of "
                f"{b.depth} layers, {100 * k['polished']:.1f}% polished exactly, {k['layers_mean']:.2f} "
                f"layers on average; every reported bound held against the exact MPC",
                "  evaluate counts the uncertified states (exit 1) or solves them exactly with "
                "--fallback exact"])
        box = b.state_region.describe()
        lines = [f"CERTIFIED network: {b.net.n_units} units ({b.net.formulation}, {b.net.scaling} "
                 f"scaling), gain {c['gain']}",
                 f"  certificate: circle rate {b.rate:.6g} (vertex lower bound {c['lower_bound']:.6g}); "
                 f"a priori depth {b.depth} layers gives |u0 - u0*| <= {b.error_bound:.3g} <= tol "
                 f"{b.tol:g} for every state in the box {box}",
                 f"  evaluation: certified early exit and verified polish ({c['schedule']}); on "
                 f"{k['states']} sampled states (measured): {k['layers_mean']:.2f} layers on average, "
                 f"{k['layers_max']} at most, {100 * k['polished']:.1f}% polished exactly, worst error "
                 f"{k['error_max']:.3g} against the exact MPC, every reported bound held",
                 f"  chosen because: {c['why']}"]
        if "feasible_fraction" in self.extra:
            lines.insert(1, f"  over the FEASIBLE PART of the box only: {100 * self.extra['feasible_fraction']:.1f}% "
                            f"of its states are feasible ({self.extra['feasible_fraction_scope']}); "
                            f"infeasible states are reported as such at run time, never with a bound")
        if "soft" in self.extra:
            sf = self.extra["soft"]
            lines.insert(1, f"  for the SOFT MPC: {sf['softened_bounds']} state/general bounds penalised by "
                            f"{sf['weight']:g} s^2; over the box every softened bound is violated by at most "
                            f"{sf['violation_bound']:.3g} (certified); the soft first move differs from the hard "
                            f"MPC's by {sf['first_move_soft_vs_hard_max']:.3g} at most on the samples (measured)")
        return "\n".join(lines)


def _check_options(formulation, scaling, structure):
    """Validate the string options of :func:`build_network` and :func:`synthesize_network` by name."""
    check_choice(formulation, FORMULATIONS, "formulation")
    check_choice(scaling, SCALINGS, "scaling")
    check_choice(structure, STRUCTURES, "structure")


def _candidates(problem, formulation, scaling, structure):
    """(label, net) for each candidate scaling."""
    if scaling == "auto":
        specs = [("jacobi", "jacobi", "arithmetic"),
                 ("min-condition (arithmetic)", "auto", "arithmetic"),
                 ("min-condition (geometric)", "auto", "geometric")]
    elif scaling in ("none", "jacobi"):
        specs = [(scaling, scaling, "arithmetic")]
    else:
        raise InputError(f"scaling must be 'auto', 'jacobi' or 'none', found {scaling!r}")
    nets = []
    for label, name, centring in specs:
        net = implicit_network(problem, formulation=formulation, scaling=name, centring=centring)
        nets.append((label, net.with_scale(net.scale, label)))
    return nets


def _gains(D, structure):
    """(label, K) candidates allowed by ``structure``: gains diagonal in D's eigenbasis (closed forms)."""
    from .spectral import optimal_gain, optimal_scalar_gain

    p = D.shape[0]
    out = [("0", np.zeros((p, p)))]
    k, _ = optimal_scalar_gain(D)
    if abs(k) > 1e-9:
        out.append((f"{k:.6g} I (optimal scalar)", k * np.eye(p)))
    if structure == "full":
        out.append(("K* = I - 2(2I - D)^-1 (optimal full)", optimal_gain(D)[0]))
    elif structure == "diagonal":
        pass  # diagonal gains that are not scalar do not commute with D: only 0 and k I here
    elif structure != "scalar":
        raise InputError(f"structure must be 'full', 'diagonal' or 'scalar', found {structure!r}")
    return out


def _certificate(K, D):
    """``(rate, lower_bound, P, T)`` of the circle certificate of K (verified), or None."""
    from .certify import certify_rate
    from .lurie import LurieSystem

    cert = certify_rate(LurieSystem.from_network_error(K, D), multiplier="circle")
    if not cert.certified:
        return None
    T = np.asarray(cert.multiplier["coefficients"]["T"], dtype=float)
    return float(cert.rate), float(cert.lower_bound), np.asarray(cert.lyapunov, dtype=float), T


def _layer_cost(p, K):
    """Multiply-adds of one layer per state, over SIMD lanes (a cost model)."""
    return p * p * (1 if not np.any(K) else 2) / _SIMD


def _work(net, K, schedule_result, problem_sizes):
    """Multiply-adds per state (a cost model): layers (SIMD) and polish solves (scalar)."""
    p, nu, n = problem_sizes
    solve = (p / 2) ** 3 / 6 + nu * nu + nu * (n + p)
    return float(np.mean(schedule_result.layers) * _layer_cost(p, K)
                 + np.mean(schedule_result.solves) * solve)


def _worst_work(row, depth, sched, problem_sizes):
    """Certified worst-case multiply-adds per state (the cost model of _work): every layer to the
    depth, and every polish attempt the schedule allows with its every step solved, all units active."""
    p, nu, n = problem_sizes
    calls = len(range(sched.first, depth, sched.every)) if sched.steps else 0
    per_call = sched.steps + (1 if row["cached_sets"] else 0)
    solve = p ** 3 / 6 + nu * nu + nu * (n + p)
    return float(depth * row["layer_cost"] + calls * per_call * solve)


_MEASURE_CAP = 4096  # layers run on the samples to measure a network without a certificate
#: Extreme points of the region among the checked states: every vertex of a box of at most
#: 12 states, else this many random vertices (LP vertices of a polytope, boundary points of an ellipsoid).
_EXTREME_POINTS = 1024


def _region_iv(region, box_lo, box_hi, n):
    """The region of a build as a :class:`~lurie_cert.region.StateRegion` of ``n`` states."""
    from .region import StateRegion

    if region is not None:
        if box_lo is not None or box_hi is not None:
            raise InputError("give either a state box (box_lo, box_hi) or a region, not both")
        if not isinstance(region, StateRegion):
            raise InputError(f"region must be a StateRegion, found {type(region).__name__}")
        if region.n != n:
            raise InputError(f"the state region has {region.n} states, the problem {n}")
        return region
    if box_lo is None or box_hi is None:
        raise InputError("a build needs a state region: box_lo and box_hi, or region")
    box_lo = np.asarray(box_lo, float).reshape(-1)
    box_hi = np.asarray(box_hi, float).reshape(-1)
    if box_lo.shape != (n,) or box_hi.shape != (n,):
        raise InputError(f"the state box needs {n} intervals, found {box_lo.size}")
    if not (np.all(np.isfinite(box_lo)) and np.all(np.isfinite(box_hi))) or np.any(box_lo > box_hi):
        raise InputError("the state box must be finite with lo <= hi")
    return StateRegion.box(box_lo, box_hi)


class _Reference:
    """The exact MPC at the sampled states, as the build's self-check uses it.

    The check compares each answer's error with its certified bound.  The
    reference is itself a floating-point solution, and a certified answer
    can be more accurate than it (bounds of 1e-13 against a reference off by
    1e-13), so wherever an error exceeds its bound the reference is first
    refined on its own active set (:func:`lurie_cert.exact.refine_on_active_set`,
    residuals in extended precision) and the error measured again; a state
    whose reference cannot be refined keeps the plain comparison.
    """

    def __init__(self, qp, X, U_full):
        self.qp, self.X = qp, X
        self.U = np.array(U_full, dtype=float)
        self.refined = np.zeros(X.shape[0], dtype=bool)

    @property
    def first(self) -> np.ndarray:
        """The reference's first moves (as refined so far)."""
        return self.U[:, : self.qp.m]

    def error(self, U_first, bound, rows=None) -> np.ndarray:
        """``|u - u*|_inf`` per state of ``rows`` (all states by default), refined where above ``bound``."""
        from .exact import refine_on_active_set

        rows = np.arange(self.X.shape[0]) if rows is None else np.asarray(rows)
        err = np.abs(np.asarray(U_first) - self.first[rows]).max(axis=1)
        sus = np.flatnonzero((err > np.asarray(bound)) & ~self.refined[rows])
        if sus.size:
            idx = rows[sus]
            Ur, ok = refine_on_active_set(self.qp, self.X[idx], self.U[idx])
            self.U[idx[ok]] = Ur[ok]
            self.refined[idx] = True
            err = np.abs(np.asarray(U_first) - self.first[rows]).max(axis=1)
        return err

    def describe(self, U_first, bound, rows=None, k=3) -> str:
        """The failing states (0-based), their coordinates, errors and bounds, for a message."""
        rows = np.arange(self.X.shape[0]) if rows is None else np.asarray(rows)
        err = self.error(U_first, bound, rows)
        bad = np.flatnonzero(err > np.asarray(bound))
        parts = [f"state {int(rows[i])} x = {format_state(self.X[rows[i]], k=6)} error {err[i]:.3g} > bound "
                 f"{np.asarray(bound)[i]:.3g}" for i in bad[:k]]
        return "; ".join(parts) + (" ..." if bad.size > k else "")

    def __getitem__(self, rows) -> "_Reference":
        """The reference at a subset of its states (refinements carried over)."""
        sub = _Reference(self.qp, self.X[rows], self.U[rows])
        sub.refined = self.refined[rows].copy()
        return sub


_MEASURE_STATES = 400  # sampled states on which each schedule is measured (the chosen one: on all)


def _measure_schedule(net, mpc, tol, box_lo, box_hi, X, U_star, cache, sched, sizes):
    """``(row, built, res, err)``: the network ``sched`` polishes, its cap measured on ``X``.

    The cap is twice the most layers a certified state of ``X`` needed
    (within [32, ``_MEASURE_CAP``]).  One run at ``_MEASURE_CAP`` gives it;
    a state's evaluation up to layer ``cap - 1`` does not depend on the
    depth, so only the states that reached ``cap`` are run again with it.
    """
    from .fasteval import evaluate_batch

    p = net.n_units
    K = np.zeros((p, p))
    probe = BuiltNetwork(net=net, gain=K, depth=_MEASURE_CAP, tol=float(tol), region_lo=box_lo,
                         region_hi=box_hi, claim="measured", problem=mpc, polish=sched, cache=cache)
    res = evaluate_batch(probe, X)
    ok = res.bound <= tol
    cap = int(min(_MEASURE_CAP, max(32, 2 * int(res.layers[ok].max(initial=0)))))
    cand = replace(probe, depth=cap)
    redo = np.flatnonzero(res.layers >= cap)
    if redo.size:
        again = evaluate_batch(cand, X[redo])
        fields = {k: np.array(getattr(res, k)) for k in ("U", "layers", "bound", "inside", "polished", "solves")}
        for k in fields:
            fields[k][redo] = getattr(again, k)
        res = replace(res, **fields)
    # CPU time per certified state, one thread, the least of a few runs (other jobs on the cores
    # only add time); the uncertified states, which run to the cap, are counted apart
    # (repeated to _TIMING_STATES, less the time of one state: the call's own fixed cost)
    good = X[res.bound <= tol]
    good = np.tile(good, (-(-_TIMING_STATES // max(1, good.shape[0])), 1))
    cpu = np.inf
    for _ in range(_TIMING_REPEATS if good.shape[0] else 0):
        t0 = time.process_time()
        evaluate_batch(cand, good[:1], threads=1)
        t1 = time.process_time()
        evaluate_batch(cand, good, threads=1)
        cpu = min(cpu, max(0.0, (time.process_time() - t1) - (t1 - t0)))
    err = U_star.error(res.U, res.bound)
    row = {"scaling": net.scaling, "gain": "0", "certified": False, "claim": "measured",
           "rate": None, "lower_bound": None, "depth": cap, "layer_cost": _layer_cost(p, K),
           "schedule": f"first {sched.first}, every {sched.every}, {sched.steps} steps"
                       + ("" if cache is not None else ", no cache"),
           "cached_sets": 0 if cand.cache is None else cand.cache.n_sets,
           "measured_states": int(X.shape[0]), "cpu_us_per_state": 1e6 * cpu / max(1, good.shape[0]),
           "layers_mean": float(res.layers.mean()), "layers_max": int(res.layers.max()),
           "solves_mean": float(res.solves.mean()), "polished": float(res.polished.mean()),
           "work": _work(net, K, res, sizes),
           "unsound": int(np.count_nonzero(err > res.bound)),
           "uncertified": int(np.count_nonzero(~(res.bound <= tol))), "error_max": float(err.max())}
    return row, cand, res, err


def _build_measured(qp, mpc, obs, tol, box_lo, box_hi, X, U_star, Xc, optimal, formulation, say,
                    scheduler=None):
    """A network without a convergence certificate: every evaluation is certified at run time.

    No slope-class certificate can exist here (``obs``: docs/design-notes.md §2).
    The network is the K = 0 unrolling with the unit scaling that puts the
    spectrum of ``I - D`` in [0, 1] (its layer map is then averaged and its
    iterates converge, without a rate); the polish certifies each state by
    its duality gap.  The cap on the layers is measured: twice the most
    layers a sampled state needed to be certified (at least 32, at most
    ``_MEASURE_CAP``); it is labelled as measured, not certified.

    Each schedule of ``MEASURED_SCHEDULES``, with and without the cache, is
    measured on the first ``_MEASURE_STATES`` samples
    (independent runs: on a Dask cluster with ``scheduler``); the chosen one
    then runs on every sample, which gives its cap and the check.  No state
    is solved per box vertex: with no a priori bound to certify over the
    box, its vertices are states like any other (and run to the cap where
    the state bounds bind at a corner), so the samples are random states.
    """
    from .network import unroll
    from .polish import ActiveSetCache, unit_pattern

    net = implicit_network(qp, formulation=formulation, scaling="auto")
    net = net.with_scale(net.scale, "lambda_max-normalised (no certificate exists)")
    p = net.n_units
    K = np.zeros((p, p))
    sizes = (p, qp.nu, qp.n)
    caches = {}
    for first in sorted({sched.first for sched in SCHEDULES}):
        if Xc.shape[0]:
            Vg = unroll(net, Xc, depth=first, gain=K).V
            caches[first] = ActiveSetCache.from_samples(net, unit_pattern(Vg, *net.thresholds(Xc)), optimal)
    few = np.arange(min(X.shape[0], _MEASURE_STATES))
    trials = [(sched, caches.get(sched.first)) for sched in MEASURED_SCHEDULES]
    trials += [(sched, None) for sched in MEASURED_SCHEDULES if caches.get(sched.first) is not None]
    say(f"build: no certificate can exist; measuring {len(trials)} polish schedules on {few.size} "
        f"sampled states" + (f" (Dask scheduler {scheduler})" if scheduler else ""))
    jobs = [(net, mpc, tol, box_lo, box_hi, X[few], U_star[few], cache, sched, sizes) for sched, cache in trials]
    measured = _run_jobs(_measure_schedule, jobs, scheduler)
    rows = [m[0] for m in measured]
    # the fewest uncertified states, then the least measured CPU time (the cost model's solves do not
    # price a single pivot or a cached law); no cache unless one is clearly faster (it costs a
    # derivation of its laws on every load)
    least = min(r["uncertified"] for r in rows if r["unsound"] == 0) if any(r["unsound"] == 0 for r in rows) \
        else min(r["uncertified"] for r in rows)
    slack = max(1, int(0.0025 * few.size))  # a state or two apart is sampling noise, not coverage
    fit = [i for i, r in enumerate(rows) if r["unsound"] == 0 and r["uncertified"] <= least + slack] \
        or list(range(len(rows)))
    fastest = min(rows[i]["cpu_us_per_state"] for i in fit)
    plain = [i for i in fit if trials[i][1] is None and rows[i]["cpu_us_per_state"] <= _NO_CACHE_MARGIN * fastest]
    best = min(plain or fit, key=lambda i: rows[i]["cpu_us_per_state"])
    sched, cache = trials[best]
    if few.size == X.shape[0]:
        row, built, res, err = measured[best]
    else:
        say(f"build: the schedule {rows[best]['schedule']} on all {X.shape[0]} sampled states (its cap and "
            f"the check)")
        row, built, res, err = _measure_schedule(net, mpc, tol, box_lo, box_hi, X, U_star, cache, sched, sizes)
    if row["unsound"]:
        raise NotCertifiable(f"internal check failed: {row['unsound']} sampled states have an error above "
                             f"their reported bound, against the exact MPC refined on its active set "
                             f"({U_star.describe(res.U, res.bound)}); refusing to build (please report "
                             f"this: a certified bound below its error is a bug)")
    share = row["uncertified"] / X.shape[0]
    why = (f"no slope-class certificate can exist ({obs.reason.split(':')[0]}); the schedule with the "
           f"fewest uncertified states (within {slack}: {rows[best]['uncertified']} of {few.size} measured), "
           f"then the least measured CPU time per state (without the cache unless one is "
           f"{_NO_CACHE_MARGIN:g}x faster); the cap of {row['depth']} layers is measured on the "
           f"{X.shape[0]} samples (twice the most a certified state needed, within [32, {_MEASURE_CAP}])")
    built = replace(built, provenance={"built_by": "lurie-cert build", "chosen": row, "claim": "measured",
                                       "samples": int(X.shape[0]), "cache_samples": int(Xc.shape[0]),
                                       "obstruction": obs.reason})
    check = {"states": int(X.shape[0]), "error_max": float(err[res.bound <= tol].max(initial=0.0)),
             "bound_max": float(res.bound[res.bound <= tol].max(initial=0.0)),
             "unsound": row["unsound"], "uncertified": row["uncertified"], "uncertified_share": share,
             "polished": float(res.polished.mean()), "layers_mean": float(res.layers.mean()),
             "layers_max": int(res.layers.max()), "measured": "on the sampled states only"}
    reason = (f"no convergence certificate can exist: {obs.reason}. Every evaluation is certified at run "
              f"time (duality gap of the polished point) or counted as uncertified; the depth is a cap "
              f"measured on {X.shape[0]} sampled states, not a bound")
    return BuildResult(built, {**row, "why": why}, tuple(rows), check, status="measured", reason=reason)


def _run_jobs(fn, jobs, scheduler):
    """``[fn(*job) for job in jobs]``, in this process or, with ``scheduler``, on a Dask cluster.

    ``scheduler`` is a Dask scheduler's address (``tcp://host:8786``) or
    ``"local"`` for a local cluster of this machine's cores; Dask is an
    optional dependency (``pip install lurie-cert[dask]``).
    """
    if not scheduler:
        return [fn(*job) for job in jobs]
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("a Dask scheduler was given but dask[distributed] is not installed "
                         "(pip install 'lurie-cert[dask]')") from None
    if scheduler == "local":
        with LocalCluster(processes=True, threads_per_worker=1) as cluster, Client(cluster) as client:
            return client.gather(client.map(fn, *zip(*jobs), pure=False))
    with Client(scheduler) as client:
        return client.gather(client.map(fn, *zip(*jobs), pure=False))


def soft_violation_bound(problem, weight, box_lo, box_hi) -> tuple[float, dict]:
    """Certified bound on the soft MPC's constraint violation over a box of states.

    With the bounds softened by ``weight * s²`` (:func:`lurie_cert.mpc.soften`),
    the hard optimum is feasible for the soft QP with ``s = 0``, and the
    soft optimum costs at least the unconstrained one, so
    ``weight ||s*||² <= f_hard*(x) - f_unc*(x)`` (QP costs
    ``u'Hu + 2(Fx)'u``).  The difference is the squared H-distance from the
    unconstrained minimiser ``-H^-1 F x`` to the feasible set
    ``{u : G u <= w + S x}``: a minimum over u of a function jointly convex
    in (u, x) on a convex set, hence convex in x (``f_hard*`` alone is not:
    where no bound is active it equals the concave ``f_unc*``).  Its maximum
    over the box sits at a vertex, where both costs are solved exactly (KKT
    verified).
    Returns ``(bound, detail)``: every softened bound is violated by at most
    ``bound`` (in its own units) at every state of the box.
    """
    from .exact import solve_exact
    from .mpc import as_qp

    qp = as_qp(problem)
    V = box_vertices(box_lo, box_hi)
    sol = solve_exact(qp, V, raise_infeasible=True)
    U = np.asarray(sol.u)
    H, F = np.asarray(qp.H), np.asarray(qp.F)
    f_hard = np.einsum("si,ij,sj->s", U, H, U) + 2 * np.einsum("si,si->s", V @ F.T, U)
    FX = V @ F.T
    f_unc = -np.einsum("si,si->s", FX, np.linalg.solve(H, FX.T).T)
    gap = max(0.0, float((f_hard - f_unc).max()))
    return float(np.sqrt(gap / weight)) * (1 + 1e-9), {
        "weight": float(weight), "max_cost_gap": gap,
        "vertices": int(V.shape[0]),
        "how": "weight ||s*||^2 <= f_hard*(x) - f_unc*(x), maximised over the box at its vertices"}


def build_network(problem, *, tol, box_lo=None, box_hi=None, region=None, formulation="merged",
                  scaling="auto", structure="full", check_samples=2000, cache_samples=None, seed=0,
                  soft=None, feasible_part=False, scheduler=None, objective="mean", progress=None) -> BuildResult:
    """Build a network with a certified depth and the cheapest measured work; raise if it cannot.

    Parameters
    ----------
    problem : MPCProblem or QP
    tol : float
        Bound on the first-move error ``|u_J - u*|_inf`` over the box.
    box_lo, box_hi : (n,) arrays
        The state box over which the depth bound is certified (or ``region``).
    region : StateRegion, optional
        A box, polytope or ellipsoid of states instead of ``box_lo, box_hi``
        (:mod:`lurie_cert.region`).  The depth's region bound is exact at the
        vertices of a box of at most 12 states, and otherwise the verified
        Lagrangian bound of :func:`lurie_cert.bounds.affine_norm_max`.
    formulation : {"merged", "paper"}
    scaling : {"auto", "jacobi", "none"}
        ``"auto"`` tries Jacobi and both minimum-condition scalings.
    structure : {"full", "diagonal", "scalar"}
        The gains allowed.
    check_samples : int
        Random states of the region (besides extreme points: all vertices of
        a box of at most 12 states, else random vertices, LP vertices of a
        polytope or boundary points of an ellipsoid) for the measured work
        and the check against the exact MPC.
    soft : float, optional
        Make the state (and other general) bounds soft, penalised by
        ``soft * s²`` (``lurie_cert.mpc.soften``): the network is then
        that of the soft MPC, with a global certificate where one exists,
        and the result reports a certified bound on the constraint
        violation over the box (``soft_violation_bound`` in this module).
    cache_samples : int, optional
        Other random states whose optimal active sets fill the active-set
        cache (:class:`lurie_cert.polish.ActiveSetCache`; default
        ``5 * check_samples``, ``check_samples`` for a network without a
        convergence certificate; 0 for no cache).  The work is measured on the
        check states, which the cache has not seen.
    feasible_part : bool
        Build over the feasible part of the box: sampled states where the MPC
        has no feasible input sequence are dropped (by default they make the
        build fail).  Every sampled and measured statement is then about the
        feasible states of the box, and the result reports
        ``feasible_fraction``, measured on the random states.  At run time an
        infeasible state is reported as such, never with a bound.
    scheduler : str, optional
        Where a network without a convergence certificate (state
        constraints) measures its polish schedules: a Dask scheduler's
        address, or ``"local"`` for a local Dask cluster (``dask`` extra);
        default: in this process.
    objective : {"mean", "worst-case"}
        ``"mean"``: the least measured mean work among the candidates whose
        certified layer count (depth x layer cost) is within twice the
        smallest; ``"worst-case"``: the least certified worst-case work,
        depth x layer cost plus every polish attempt the schedule allows
        (no polish is a candidate too), then the least mean work.
    progress : callable, optional
        Called with one-line strings (the CLI prints them on stderr).

    Returns
    -------
    BuildResult
    """
    from .exact import fixed_point, solve_exact
    from .fasteval import evaluate_batch
    from .network import layer_map
    from .polish import ActiveSetCache, unit_pattern

    _check_options(formulation, scaling, structure)
    if objective not in OBJECTIVES:
        raise InputError(f"objective must be one of {', '.join(OBJECTIVES)}, found {objective!r}")
    say = progress or (lambda s: None)
    if not (np.isfinite(tol) and tol > 0):
        raise InputError(f"the tolerance must be positive and finite, found {tol}")
    probe = implicit_network(problem, formulation=formulation, scaling="none")
    region = _region_iv(region, box_lo, box_hi, probe.n)
    box_lo, box_hi = region.lo, region.hi
    soft_info = None
    if soft is not None:
        from .mpc import soften

        hard = problem
        problem, n_soft = soften(problem, soft)
        if n_soft == 0:
            raise InputError("soft constraints: the problem has no state or general bounds to soften")
        say(f"build: {n_soft} bounds made soft (weight {soft:g}); bounding their violation over the box")
        bound, detail = soft_violation_bound(hard, soft, box_lo, box_hi)
        soft_info = {"weight": float(soft), "softened_bounds": int(n_soft), "violation_bound": bound, **detail}
        probe = implicit_network(problem, formulation=formulation, scaling="none")
    obs = obstruction(probe)
    from .mpc import MPCProblem, as_qp

    qp = as_qp(problem)
    mpc = problem if isinstance(problem, MPCProblem) else None
    rng = np.random.default_rng(seed)
    # the a priori bound is certified over the region: its extreme points are checked too (a network
    # without a convergence certificate has no a priori bound, and its states are only sampled)
    extreme = region.extreme_points(rng, _EXTREME_POINTS)
    if obs is not None:
        extreme = extreme[:0]
    X = np.vstack([extreme, region.sample(rng, int(check_samples))])
    # without a convergence certificate the single-pivot search finds most sets without the
    # cache, which is then worth fewer exact solves at build time
    n_cache = (5 if obs is None else 1) * int(check_samples) if cache_samples is None else int(cache_samples)
    Xc = region.sample(rng, n_cache)
    n_cache = Xc.shape[0]
    say(f"build: exact MPC at {X.shape[0] + n_cache} sampled states")
    sol = solve_exact(qp, X)
    feas, U_exact = np.asarray(sol.feasible), np.asarray(sol.u)
    feasible_info = kept_vertices = None
    if feasible_part:
        n_vert = extreme.shape[0]
        frac = float(feas[n_vert:].mean()) if check_samples else float(feas.mean())
        if not feas.any():
            raise NotCertifiable("no sampled state of the region is feasible: the MPC has no input sequence "
                                 "that meets its constraints anywhere in it ('lurie-cert feasible-set' "
                                 "computes the feasible states' region)")
        say(f"build: {int(feas.sum())} of {feas.size} sampled states are feasible; building over them")
        kept_vertices = int(feas[:n_vert].sum())
        X, U_exact = X[feas], U_exact[feas]
        feasible_info = {"feasible_fraction": frac,
                         "feasible_fraction_scope": f"measured on {int(check_samples)} random states of the region",
                         "claims": "about the feasible states of the region only; infeasible states are "
                                   "reported as infeasible at run time, never with a bound"}
    elif not feas.all():
        bad = np.flatnonzero(~feas)
        raise InfeasibleStateError(
            f"{bad.size} of {X.shape[0]} sampled states of the region are infeasible (the MPC has no input "
            f"sequence that meets its constraints there), first: state {bad[0]} (0-based) x = "
            f"{format_state(X[bad[0]])}; use "
            f"--feasible-part to build over the feasible part of the box, or 'lurie-cert feasible-set' to "
            f"find a region of feasible states", states=bad)
    U_star = _Reference(qp, X, U_exact)
    Vc = None
    if n_cache:  # the cache's samples: the infeasible ones dropped with --feasible-part, refused without
        Vc, _, csol = fixed_point(probe, Xc, raise_infeasible=not feasible_part)
        keep = np.asarray(csol.feasible)
        Xc, Vc = Xc[keep], Vc[keep]
        n_cache = Xc.shape[0]
    optimal = unit_pattern(Vc, *probe.thresholds(Xc)) if n_cache else None
    if obs is not None:
        res = _build_measured(qp, mpc, obs, tol, box_lo, box_hi, X, U_star, Xc, optimal, formulation, say,
                              scheduler=scheduler)
        if region.kind != "box":
            res = replace(res, built=replace(res.built, region=region))
        return _with_feasible_part(res, feasible_info)
    rows, ok_rows, bases = [], [], []
    for label, net in _candidates(qp, formulation, scaling, structure):
        D = np.asarray(net.D)
        for gname, K in _gains(D, structure):
            say(f"build: {label} scaling, gain {gname}: certificate")
            cert = _certificate(K, D)
            if cert is None:
                rows.append({"scaling": label, "gain": gname, "certified": False})
                continue
            rate, lb, P, T = cert
            bound = apriori_depth(net, K, P, rate, region, tol)
            rb = bound.region_bound
            base = BuiltNetwork(net=net, gain=K, depth=bound.depth, tol=float(tol), region_lo=box_lo,
                                region_hi=box_hi, rate=rate, error_bound=bound.error_bound, P=P, T=T,
                                problem=mpc, region=None if region.kind == "box" else region,
                                region_multipliers=rb.multipliers if rb.multipliers.size else None)
            bases.append(({"scaling": label, "gain": gname, "certified": True, "rate": rate,
                           "lower_bound": lb, "depth": int(bound.depth), "region_bound": rb.method,
                           "layer_cost": _layer_cost(net.n_units, K)}, base, {}))

    firsts = sorted({sched.first for sched in SCHEDULES})

    held = {}  # the one active-set cache alive: (candidate, first layer) -> cache (each can be 100s of MB)

    def candidate(i, sched):
        info, base, caches = bases[i]
        net, K = base.net, base.gain
        if not sched.steps:  # no polish: no cache to carry
            return replace(base, polish=sched, cache=None)
        if n_cache and (i, sched.first) not in held:
            held.clear()
            # the guesses at the schedules' first layers, continuing one run as far as needed
            run = caches.setdefault("run", {"step": layer_map(net, Xc, gain=K), "j": 0,
                                            "V": np.zeros((Xc.shape[0], net.n_units)), "patterns": {}})
            while run["j"] < sched.first:
                run["V"] = run["step"](run["V"])
                run["j"] += 1
                if run["j"] in firsts:
                    run["patterns"][run["j"]] = unit_pattern(run["V"], run["step"].lo, run["step"].hi)
            held[(i, sched.first)] = ActiveSetCache.from_samples(net, run["patterns"][sched.first], optimal)
        return replace(base, polish=sched, cache=held.get((i, sched.first)))

    def measure(i, sched):
        info, base, _ = bases[i]
        net, K = base.net, base.gain
        cand = candidate(i, sched)
        res = evaluate_batch(cand, X[measure_rows])  # the work on random states; the box's vertices
        err = U_star.error(res.U, res.bound, measure_rows)  # are checked once, for the choice
        row = {**info, "schedule": f"first {sched.first}, every {sched.every}, {sched.steps} steps",
               "cached_sets": 0 if cand.cache is None else cand.cache.n_sets,
               "layers_mean": float(res.layers.mean()), "layers_max": int(res.layers.max()),
               "solves_mean": float(res.solves.mean()), "polished": float(res.polished.mean()),
               "work": _work(net, K, res, (net.n_units, qp.nu, qp.n)),
               "unsound": int(np.count_nonzero(err > res.bound)),
               "uncertified": int(np.count_nonzero(~(res.bound <= tol))), "error_max": float(err.max())}
        rows.append(row)
        if row["unsound"] == 0 and row["uncertified"] == 0:
            ok_rows.append((row, i, sched))
        return row["work"] if row["uncertified"] == 0 else np.inf

    n_vert = extreme.shape[0] if kept_vertices is None else kept_vertices
    measure_rows = np.arange(n_vert, min(X.shape[0], n_vert + min(int(check_samples), 1000)))
    if measure_rows.size == 0:
        measure_rows = np.arange(X.shape[0])
    say(f"build: measuring the work of each candidate on {measure_rows.size} sampled states")
    first = [measure(i, SCHEDULES[0]) for i in range(len(bases))]
    for i in np.argsort(first)[3:]:
        bases[int(i)][2].clear()
    for i in np.argsort(first)[:3]:
        for sched in SCHEDULES[1:]:
            measure(int(i), sched)
        bases[int(i)][2].clear()  # the layer run of this candidate is no longer needed
    if not ok_rows:
        raise NotCertifiable("no candidate gain has a verified certificate that meets the tolerance "
                             "on every sampled state")
    if objective == "worst-case":  # the polish only adds to the worst case: no polish is a candidate
        for i in range(len(bases)):
            measure(i, PolishSchedule(1, 1, 0))
    for r in ok_rows:
        base = bases[r[1]][1]
        r[0]["worst_work"] = _worst_work(r[0], base.depth, r[2], (base.net.n_units, qp.nu, qp.n))
    if objective == "worst-case":
        best = min(ok_rows, key=lambda r: (r[0]["worst_work"], r[0]["work"]))
    else:
        # keep the candidates within twice the smallest certified layer count, then the least
        # measured work among them
        worst = min(r[0]["depth"] * r[0]["layer_cost"] for r in ok_rows)
        near = [r for r in ok_rows if r[0]["depth"] * r[0]["layer_cost"] <= 2.0 * worst]
        best = min(near, key=lambda r: (r[0]["work"], r[0]["depth"] * r[0]["layer_cost"]))
    least = min(r[0]["work"] for r in ok_rows)
    row, i_best, sched_best = best
    built = candidate(i_best, sched_best)  # the same cache as measured (deterministic from the samples)
    res = evaluate_batch(built, X)  # the chosen network on every sampled state and vertex
    err = U_star.error(res.U, res.bound)
    fastest = min((r for r in rows if r.get("certified")), key=lambda r: r["rate"])
    if objective == "worst-case":
        why = (f"the least certified worst-case work ({row['worst_work']:.0f} multiply-adds per state: "
               f"{row['depth']} layers and every polish attempt of its schedule, {row['schedule']}), then the "
               f"least measured work ({row['work']:.0f}; {least:.0f} for the cheapest candidate); cost model: "
               f"layers x units^2 (x2 for K != 0) / {_SIMD} SIMD lanes + solves x (units^3/6 + nu^2 + "
               f"nu (n + units)) in the worst case, (units/2)^3/6 in place of units^3/6 on average")
    else:
        why = (f"the least measured work on the sampled states ({row['work']:.0f} multiply-adds per state; "
               f"{least:.0f} for the cheapest candidate of any worst case) among the candidates whose "
               f"certified worst case is within twice the smallest ({row['depth']} layers here; cost model: "
               f"layers x units^2 (x2 for K != 0) / {_SIMD} SIMD lanes + solves x ((units/2)^3/6 + nu^2 + "
               f"nu (n + units)))")
    if fastest["rate"] < row["rate"] - 1e-12:
        why += (f"; the fastest certified rate {fastest['rate']:.4g} ({fastest['scaling']}, gain "
                f"{fastest['gain']}) needs more work")
    chosen = {**row, "why": why, "objective": objective}
    built = replace(built, provenance={"built_by": "lurie-cert build", "chosen": row,
                                       "samples": int(X.shape[0]), "cache_samples": n_cache,
                                       "seed": int(seed), "structure": structure})
    check = {"states": int(X.shape[0]), "error_max": float(err.max()), "bound_max": float(res.bound.max()),
             "unsound": int(np.count_nonzero(err > res.bound)), "polished": float(res.polished.mean()),
             "layers_mean": float(res.layers.mean()), "layers_max": int(res.layers.max()),
             "measured": "on the sampled states only"}
    if not (check["unsound"] == 0 and err.max() <= tol):
        raise NotCertifiable(f"internal check failed: the network misses the tolerance or its bound at a "
                             f"sampled state (error {err.max():.3g}, tol {tol:.3g}; "
                             f"{U_star.describe(res.U, np.minimum(res.bound, tol))}); refusing to build")
    extra = {"objective": objective}
    if soft_info is not None:
        U_hard = np.asarray(solve_exact(hard, X, raise_infeasible=True).u)[:, : qp.m]
        soft_info["first_move_soft_vs_hard_max"] = float(np.abs(U_star.first - U_hard).max())
        soft_info["first_move_soft_vs_hard_note"] = "measured on the sampled states"
        built = replace(built, provenance={**built.provenance, "soft": soft_info})
        extra["soft"] = soft_info
    return _with_feasible_part(BuildResult(built, chosen, tuple(rows), check, extra=extra), feasible_info)


def _with_feasible_part(result, info):
    """The build's result scoped to the feasible part of its box (``build --feasible-part``)."""
    if info is None:
        return result
    built = replace(result.built, provenance={**result.built.provenance, "feasible_part": info})
    return replace(result, built=built, extra={**result.extra, **info},
                   check={**result.check, "measured": "on the feasible sampled states only"})
