"""Verified active-set polish of a network evaluation, and its certificate.

A network iterate ``v`` names an active set: the units beyond their
thresholds (``v_i > hi_i``: upper bound active, ``v_i < lo_i``: lower).  On
that set the fixed point is the solution of a linear system in the unit
space (the Schur complement of the QP's KKT system on the active rows)::

    (I - D)_AA σ_A = ζ_A(x) - t_A(x),     σ_i = 0 off A,

and ``u(σ) = Y_f x + W_f σ`` is the minimiser of the Lagrangian at the
multipliers that ``σ`` encodes.  The result is accepted only with a
certificate (``lurie_cert._qp.gap_bound``): the point ``ū`` (``u(σ)``
projected onto the simple bounds, active ones snapped exactly onto their
bound) is primal feasible, the multipliers have the right sign, and the
duality gap bounds ``||ū - u*||_H``, hence every entry of the first move.
Where it fails, one primal-dual active-set step (Hintermüller, Ito &
Kunisch, SIAM J. Optim. 2002; a semismooth Newton step on the network's
fixed-point equation) proposes the next set: the pattern of ``D σ + ζ``.
With more units than variables (state constraints) that step jumps among
dependent sets; there the search moves one unit per solve instead
(``search="pivot"``, ``Polisher._pivot_search``).  Either search only
proposes sets: what is returned is certified the same way.

The same certificate applies to any iterate (``σ = σ(v)``), polished or
not, so a state is certified at run time whether or not the network has a
convergence certificate (state constraints).

This module is numpy only (the deployment path); the C kernel implements
the same steps (``_kernel.c``) and is tested against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _qp
from ._util import check_choice, jsonable

__all__ = ["Polisher", "PolishResult", "ActiveSetCache", "unit_pattern", "pack_patterns", "law_certificate",
           "law_certificates", "SINGULAR", "SEARCHES"]

# ``singular=``: dependent active rows solved by least squares, or the state marked wrong
SINGULAR = ("lstsq", "fail")
# ``search=``: primal-dual active-set (Newton) steps, or single pivots (see Polisher.polish)
SEARCHES = ("pdas", "pivot")
# a unit whose pivot in the Cholesky factor of (I - D)_AA falls below this share of its
# diagonal depends on the active units before it (the kernel's LC_DEPENDENT)
_DEPENDENT = 1e-10


def _forward(L, R):
    """``L^-1 r`` for each row r of R (L lower triangular), by forward substitution as the kernel does."""
    Y = np.empty_like(R)
    for k in range(L.shape[0]):
        Y[:, k] = (R[:, k] - Y[:, :k] @ L[k, :k]) / L[k, k]
    return Y


def unique_rows(P, *, counts=False) -> tuple:
    """``np.unique(P, axis=0, return_inverse=True)`` for int8 patterns, by their bytes (much faster).

    Returns ``(rows, inverse)`` (and the counts with ``counts=True``); the
    order of ``rows`` is that of their bytes, which is all callers need.
    """
    P = np.ascontiguousarray(np.atleast_2d(P), dtype=np.int8)
    if P.shape[0] == 0:
        return (P, np.zeros(0, dtype=np.int64)) + ((np.zeros(0, dtype=np.int64),) if counts else ())
    keys = P.view(np.dtype((np.void, P.shape[1]))).reshape(-1)
    out = np.unique(keys, return_index=True, return_inverse=True, return_counts=counts)
    rows = P[out[1]]
    inv = np.asarray(out[2]).reshape(-1)
    return (rows, inv, out[3]) if counts else (rows, inv)


def unit_pattern(V, lo, hi) -> np.ndarray:
    """+1 where a unit is above its upper threshold, -1 below its lower one, 0 inside."""
    return (V > hi).astype(np.int8) - (V < lo).astype(np.int8)


@dataclass(frozen=True)
class PolishResult:
    """Outcome of :meth:`Polisher.polish` for a batch of states.

    Attributes
    ----------
    U : (batch, Nm) the certified point ``ū`` (first move ``U[:, :m]``)
    bound : (batch,) certified bound on ``|ū_0 - u*_0|_inf`` (inf if none)
    sigma : (batch, units) the unit activations used
    steps : (batch,) active-set solves spent
    """

    U: np.ndarray
    bound: np.ndarray
    sigma: np.ndarray
    steps: np.ndarray

    def summary(self) -> str:
        s = len(self.bound)
        ok = int(np.sum(np.isfinite(self.bound)))
        return f"polish of {s} states: {ok} certified, {int(np.sum(self.steps))} active-set solves"

    def to_json(self) -> dict:
        """Strict-JSON data (NaN as null, an infinite bound as "inf")."""
        return jsonable({"U": self.U, "bound": self.bound, "sigma": self.sigma, "steps": self.steps})


_FNV_OFFSET, _FNV_PRIME, _MASK = 14695981039346656037, 1099511628211, (1 << 64) - 1


def pack_patterns(P) -> np.ndarray:
    """Unit patterns (rows of -1/0/+1) packed two bits per unit into uint64 words (the kernel's keys)."""
    P = np.atleast_2d(np.asarray(P, dtype=np.int8))
    p = P.shape[1]
    W = max(1, (2 * p + 63) // 64)
    bits = np.zeros((P.shape[0], 64 * W), dtype=np.uint8)
    bits[:, 0:2 * p:2] = P > 0
    bits[:, 1:2 * p:2] = P < 0
    weights = (np.uint64(1) << np.arange(64, dtype=np.uint64))
    return (bits.reshape(P.shape[0], W, 64).astype(np.uint64) * weights).sum(axis=2, dtype=np.uint64)


def _fnv(words):
    h = _FNV_OFFSET
    for w in words:
        h = ((h ^ int(w)) * _FNV_PRIME) & _MASK
    return h


class ActiveSetCache:
    """A partial explicit MPC of sampled states, located by the network's first layers.

    The optimal active sets met on sampled states are kept with their
    affine laws on the state (re-derived from the QP on load; only the
    patterns are stored): the unit activations ``σ_A(x) = E x + e`` and the
    fixed point ``v*(x) = D σ(x) + ζ(x)``.  A state lies in a set's region
    exactly when the pattern of ``v*(x)`` is that set (the signs of ``σ_A``
    and the feasibility of the other units).  The regions are looked for in
    a short list: the units' pattern after the schedule's first layers is a
    key (a *bucket*), and each bucket lists the sets met from it, most
    frequent first.  This only guesses: the set found is certified like any
    other polished point, and a miss falls back to the active-set steps.
    """

    def __init__(self, net, sets, keys, lists):
        p, n = net.n_units, net.n
        sets = np.asarray(sets, dtype=np.int8).reshape(-1, p)
        keys = np.asarray(keys, dtype=np.int8).reshape(-1, p)
        lists = np.asarray(lists, dtype=np.int64).reshape(keys.shape[0], -1)
        for P in (keys, sets):
            if P.size and not np.all(np.isin(P, (-1, 0, 1))):
                raise ValueError("a cached pattern has entries other than -1, 0, 1")
        if lists.size and (lists.max() >= sets.shape[0] or lists.min() < -1):
            raise ValueError("a bucket lists a set that is not in the cache")
        M = np.eye(p) - np.asarray(net.D)
        D = np.asarray(net.D)
        Zx, z0 = np.asarray(net.Zx), np.asarray(net.z0)
        self.sets, self.keys, self.lists = sets, keys, lists
        self.E, self.V = [], []
        listed = np.zeros(sets.shape[0], dtype=bool)
        listed[lists[lists >= 0]] = True
        for pat, used in zip(sets, listed):
            A = np.flatnonzero(pat)
            up, dn = pat[A] > 0, pat[A] < 0
            # t_A(x) = t0 + T x on the active side
            t0 = np.where(up, net.hi0[A], net.lo0[A])
            T = np.where(up[:, None], net.hix[A], net.lox[A])
            if np.any(~np.isfinite(t0)):
                raise ValueError("a cached set activates a side that has no bound")
            if not used:  # no bucket lists it: never tried (files written before the pruning)
                self.E.append(np.zeros((A.size, n + 1)))
                self.V.append(np.zeros((p, n + 1)))
                continue
            try:
                E = np.linalg.solve(M[np.ix_(A, A)], np.c_[Zx[A] - T, z0[A] - t0]) if A.size \
                    else np.zeros((0, n + 1))
            except np.linalg.LinAlgError:
                raise ValueError("a cached active set has dependent units") from None
            Vx = np.c_[Zx, z0] + (D[:, A] @ E if A.size else 0.0)
            self.E.append(E)
            self.V.append(Vx)
        self._bucket = {k.tobytes(): i for i, k in enumerate(keys)}
        self.laws = None  # per-set law certificates, once attached to a Polisher
        self._law_net = None

    def attach(self, pol) -> None:
        """Derive each set's law certificate for the polisher ``pol`` (see :func:`law_certificate`)."""
        if self._law_net is pol.net and self.laws is not None:
            return
        listed = np.zeros(self.sets.shape[0], dtype=bool)
        listed[self.lists[self.lists >= 0]] = True
        self.laws = [_no_law(pol, pat) for pat in self.sets]
        for j, law in zip(np.flatnonzero(listed), law_certificates(pol, self.sets[listed])):
            self.laws[j] = law
        self._law_net = pol.net
        self._c_tables = None

    def _tries(self, keys, found):
        """``(set, rows)`` in bucket order: column c of every bucket's list, for the states not yet
        ``found`` when the column starts (the caller marks them between yields)."""
        b = np.array([self._bucket.get(k.tobytes(), -1) for k in np.atleast_2d(keys)], dtype=np.int64)
        for c in range(self.lists.shape[1]):
            cand = np.where(b >= 0, self.lists[np.maximum(b, 0), c], -1)
            todo = np.flatnonzero(~found & (cand >= 0))
            for j in np.unique(cand[todo]):
                yield j, todo[cand[todo] == j]

    def certify_laws(self, pol, X, keys, tol) -> tuple:
        """``(U, bound, σ, found)``: the first cached set, in bucket order, whose law certificate holds.

        The certificate (:func:`law_certificate`) needs no solve and no
        residual at run time: only the set's affine laws at ``x`` and
        margins linear in ``|x|``.  ``U`` is the full point ``ū(x)`` with its
        first move clipped onto the input bounds; ``bound`` is inf where no
        set is certified within ``tol``.
        """
        X = np.atleast_2d(X)
        s, p = X.shape[0], self.sets.shape[1]
        nu = pol.H.shape[0]
        U = np.full((s, nu), np.nan)
        sigma = np.zeros((s, p))
        bound = np.full(s, np.inf)
        found = np.zeros(s, dtype=bool)
        if self.laws is None or s == 0:
            return U, bound, sigma, found
        Xa = np.c_[X, np.ones(s)]
        xn = np.linalg.norm(X, axis=1) * (1 + 1e-12)
        xi = np.abs(X).max(axis=1, initial=0.0)
        found |= ~pol.state_feasibility(X)[0]  # never certified: the law's QP is not the MPC's there
        for j, rows in self._tries(keys, found):
            L = self.laws[j]
            a_s, b_s, a_u, b_u = L["consts"]
            if not np.isfinite(a_s):
                continue
            e_sig = a_s * xn[rows] + b_s
            e_u = a_u * xn[rows] + b_u
            xr = xi[rows][:, None]
            sg = Xa[rows] @ L["E"].T
            ok = np.all(L["sign"] * sg - (L["act"][:, 0] * xr + L["act"][:, 1]) > e_sig[:, None], axis=1)
            sl = Xa[rows] @ L["slack"].T
            ok &= np.all(sl - (L["slack_err"][:, 0] * xr + L["slack_err"][:, 1])
                         > e_u[:, None] * L["slack_err"][:, 2], axis=1)
            uf = Xa[rows] @ L["first"].T
            dmax = np.max(L["first_err"][:, 0] * xr + L["first_err"][:, 1], axis=1, initial=0.0)
            bb = (e_u * pol.h_first + dmax) * (1 + 1e-12)
            ok &= bb <= tol
            r = rows[ok]
            if r.size == 0:
                continue
            U[r] = Xa[r] @ L["U"].T
            U[r, :pol.m] = np.clip(uf[ok], pol.first_lo, pol.first_hi)
            A = np.flatnonzero(self.sets[j])
            if A.size:
                sigma[np.ix_(r, A)] = sg[ok]
            bound[r] = bb[ok]
            found[r] = True
        found &= np.isfinite(bound)
        return U, bound, sigma, found

    @property
    def n_sets(self) -> int:
        return int(self.sets.shape[0])

    @classmethod
    def from_samples(cls, net, guesses, optimal, *, max_sets=4096, max_doubles=4_000_000, per_bucket=128,
                     min_count=1) -> ActiveSetCache | None:
        """The cache of sampled (guess pattern, optimal pattern) pairs.

        Keeps the most frequent optimal sets within ``max_sets`` and
        ``max_doubles`` (their laws' size); each guess pattern becomes a
        bucket listing up to ``per_bucket`` kept sets met from it at least
        ``min_count`` times, most frequent first.  A wrong set costs little
        now: its law certificate fails at its first violated row, with no
        solve; so every set met is listed (a coarse key such as the first
        layer's pattern can lead to a hundred regions).
        """
        guesses = np.asarray(guesses, dtype=np.int8)
        optimal = np.asarray(optimal, dtype=np.int8)
        p, n = net.n_units, net.n
        if optimal.shape[0] == 0:
            return None
        sets, inv, counts = unique_rows(optimal, counts=True)
        kept, size = [], 0
        for j in np.argsort(-counts, kind="stable"):
            k = int(np.count_nonzero(sets[j]))
            if len(kept) >= max_sets or size + (p + k) * (n + 1) > max_doubles:
                break
            kept.append(int(j))
            size += (p + k) * (n + 1)
        new = {j: i for i, j in enumerate(kept)}
        votes = {}
        for g, o in zip(guesses, inv):
            if int(o) in new:
                d = votes.setdefault(g.tobytes(), {})
                d[new[int(o)]] = d.get(new[int(o)], 0) + 1
        keys = np.array([np.frombuffer(k, dtype=np.int8) for k in votes], dtype=np.int8).reshape(-1, p)
        lists = np.full((len(votes), per_bucket), -1, dtype=np.int64)
        for i, d in enumerate(votes.values()):
            order = [s for s in sorted(d, key=lambda s: -d[s]) if d[s] >= min_count][:per_bucket]
            lists[i, :len(order)] = order
        keep = lists[:, 0] >= 0
        if not keep.any():
            return None  # no bucket met one set twice: nothing worth guessing from
        lists = lists[keep]
        lists = lists[:, : max(1, int((lists >= 0).sum(axis=1).max()))]  # as wide as the longest list
        # only the sets some bucket lists are worth their laws (and their load time)
        used = np.unique(lists[lists >= 0])
        remap = np.full(len(kept) + 1, -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        lists = np.where(lists >= 0, remap[lists], -1)
        return cls(net, sets[kept][used].reshape(-1, p), keys[keep], lists)

    def locate(self, X, keys, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """``(σ, found)``: the cached set whose region holds each state, tried in its bucket's order."""
        X = np.atleast_2d(X)
        s, p = X.shape[0], self.sets.shape[1]
        sigma = np.zeros((s, p))
        found = np.zeros(s, dtype=bool)
        Xa = np.c_[X, np.ones(s)]
        for j, rows in self._tries(keys, found):
            Vs = Xa[rows] @ self.V[j].T
            hit = np.all(unit_pattern(Vs, lo[rows], hi[rows]) == self.sets[j], axis=1)
            r = rows[hit]
            A = np.flatnonzero(self.sets[j])
            if A.size:
                sigma[np.ix_(r, A)] = Xa[r] @ self.E[j].T
            found[r] = True
        return sigma, found

    def c_tables(self) -> dict:
        """Arrays for the kernel: packed bucket keys, an FNV-1a open-addressing table, lists, laws."""
        p = self.sets.shape[1]
        keys = pack_patterns(self.keys) if self.keys.size else np.zeros((0, max(1, (2 * p + 63) // 64)),
                                                                          dtype=np.uint64)
        T = 1
        while T < 2 * max(1, keys.shape[0]):
            T *= 2
        table = np.full(T, -1, dtype=np.int32)
        for i, words in enumerate(keys):
            h = _fnv(words) & (T - 1)
            while table[h] >= 0:
                h = (h + 1) & (T - 1)
            table[h] = i
        ks = np.array([e.shape[0] for e in self.E], dtype=np.int64)
        n1 = self.V[0].shape[1] if self.V else 1
        off = np.concatenate([[0], np.cumsum((p + ks) * n1)]).astype(np.int64)
        flat = np.concatenate([np.r_[v.reshape(-1), e.reshape(-1)] for v, e in zip(self.V, self.E)]) \
            if self.V else np.zeros(1)
        blocks = [_law_block(L) for L in self.laws] if self.laws is not None else \
            [np.r_[0.0, e.shape[0], np.inf, np.inf, np.inf, np.inf] for e in self.E]  # never certified
        coff = np.concatenate([[0], np.cumsum([bl.size for bl in blocks])]).astype(np.int64)
        return {"ckeys": np.ascontiguousarray(keys, dtype=np.uint64), "ctable": table,
                "clists": np.ascontiguousarray(self.lists, dtype=np.int32), "csets": np.ascontiguousarray(self.sets),
                "claw_off": off, "claw": np.ascontiguousarray(flat, dtype=np.float64),
                "ccert_off": coff[:-1] if blocks else np.zeros(1, dtype=np.int64),
                "ccert": np.ascontiguousarray(np.concatenate(blocks) if blocks else np.zeros(1), dtype=np.float64),
                "cwords": keys.shape[1], "csize": T, "cper": self.lists.shape[1]}


def law_certificate(pol, pat) -> dict:
    """The run-time certificate of one cached set's affine laws (no solve, no residual at run time).

    A cached set ``A`` carries its unit activations ``σ̄(x) = E [x; 1]`` and
    the point ``ū(x) = U [x; 1]`` (``U = [Y_f 0] + W_f Σ``, exact units
    snapped), both with coefficients stored in floating point.  The KKT
    certificate of :meth:`Polisher.certify_kkt` holds for the *real*
    values of these laws, and its residuals are affine in ``x`` with
    coefficients fixed by the set:

    ``r_u(x) = (H U + [F 0] + g'Σ) [x; 1]``, ``r_b(x) = (g_A U - [T_A t_A]) [x; 1]``.

    Computed here once, with the rounding of the products bounded by
    ``γ (|H||U| + |F| + |g'||Σ|)`` (Higham 2002, §3.5), they give
    ``||r_u||_{H^-1} <= a_u ||x||_2 + b_u`` and ``||r_b|| <= a_b ||x||_2 + b_b``,
    hence the error bounds ``e_σ`` and ``e_u`` of the KKT certificate as
    ``α ||x||_2 + β``.  At run time the laws are evaluated at ``x``: every
    active ``σ̄_a`` must keep its side's sign by more than ``e_σ``, and every
    inactive side's slack ``s_i(x) = S_i [x; 1]`` (coefficients computed here,
    with their rounding) must exceed ``sqrt(S_ii) e_u``; the evaluation's own
    rounding, ``γ (||c_x||_1 ||x||_inf + |c_1|)`` per row, is taken off each
    side.  Then ``ū(x)`` is the optimum of its set and the QP's, and
    ``|ū_0(x) - u*_0| <= e_u sqrt((H^-1)_jj) + rounding``.  A set whose
    Gram matrix has no positive eigenvalue bound gets infinite constants
    (never certified).
    """
    pat = np.asarray(pat, dtype=np.int8).reshape(-1)
    try:
        return _law_batch(pol, pat[None], int(np.count_nonzero(pat)))[0]
    except np.linalg.LinAlgError:  # dependent active rows, or a Gram matrix not positive definite
        return _no_law(pol, pat)


def law_certificates(pol, sets) -> list:
    """:func:`law_certificate` of many sets at once (the same arithmetic, batched by active-set size).

    Start-up of a network file derives every cached set's law; one set at a
    time costs tens of small numpy calls each.  A batch whose factorisation
    fails anywhere is redone one set at a time.
    """
    sets = np.asarray(sets, dtype=np.int8).reshape(-1, pol.net.n_units)
    out = [None] * sets.shape[0]
    ks = np.count_nonzero(sets, axis=1)
    for k in np.unique(ks):
        idx = np.flatnonzero(ks == k)
        for start in range(0, idx.size, 256):
            part = idx[start:start + 256]
            try:
                laws = _law_batch(pol, sets[part], int(k))
            except np.linalg.LinAlgError:
                laws = [law_certificate(pol, pat) for pat in sets[part]]
            for j, law in zip(part, laws):
                out[j] = law
    return out


def _law_batch(pol, sets, k):
    """:func:`law_certificate` of a stack of sets with k active units each (raises LinAlgError)."""
    net = pol.net
    p, n, m = net.n_units, net.n, pol.m
    n1 = n + 1
    nu = pol.H.shape[0]
    gam = 2.0 * pol.gamma
    c = pol.law_data()
    b = sets.shape[0]
    A = np.nonzero(sets)[1].reshape(b, k)
    pats = np.take_along_axis(sets, A, axis=1)
    T = np.where((pats > 0)[:, :, None], c["THi"][A], c["TLo"][A])  # (b, k, n1)
    finite = np.all(np.isfinite(T), axis=(1, 2))
    T = np.where(np.isfinite(T), T, 0.0)
    g, ag = pol.g, c["ag"]
    gA = g[A]                                  # (b, k, nu)
    PA = np.transpose(c["P"][:, A], (1, 0, 2))  # (b, nu, k)

    lam = np.full(b, 1.0)
    if k:
        Lg = np.linalg.cholesky(c["S"][A[:, :, None], A[:, None, :]])
        E = -_cho_solve(Lg, T + c["W"][A])
        Ls = np.linalg.cholesky(pol.M[A[:, :, None], A[:, None, :]])
        fro = np.linalg.norm(np.linalg.inv(Ls), axis=(1, 2)) * 1.01
        lam = 1.0 / fro ** 2 - 4 * k * _qp.EPS * pol.lam_max_M - pol.dM
        U = -c["Q"][None] - PA @ E
        Ru = pol.H @ U + c["Fa"] + np.swapaxes(gA, 1, 2) @ E
        HRu = _cho_solve(pol.LH, Ru)
        dE = _cho_solve(Lg, gA @ U - T - gA @ HRu)
        U = U - HRu - PA @ dE
        E = E + dE
    else:
        E = np.zeros((b, 0, n1))
        U = np.repeat(-c["Q"][None], b, axis=0)
    ex_s, ex_a = np.nonzero(pol.exact[A])
    if ex_s.size:
        ui = A[ex_s, ex_a]
        vi = pol.var[ui]
        U[ex_s, vi, :] = 0.0
        U[ex_s, vi, n] = np.where(pats[ex_s, ex_a] > 0, pol.snap_hi[ui], pol.snap_lo[ui])
    aU = np.abs(U)
    aE = np.abs(E)
    Ru = pol.H @ U + c["Fa"] + np.swapaxes(gA, 1, 2) @ E
    ERu = gam * (c["aH"] @ aU + c["aFa"] + np.swapaxes(ag[A], 1, 2) @ aE)
    gU = g @ U
    agU = ag @ aU
    up = 1 + 1e-10

    def split(R, ER, scale=1.0):
        return (scale * (np.linalg.norm(R[:, :, :n], axis=(1, 2)) + np.linalg.norm(ER[:, :, :n], axis=(1, 2))) * up,
                scale * (np.linalg.norm(R[:, :, n], axis=1) + np.linalg.norm(ER[:, :, n], axis=1)) * up)

    a_u, b_u = split(Ru, ERu, pol.inv_sqrt_lam)
    if k:
        gUA = np.take_along_axis(gU, A[:, :, None], axis=1)
        agUA = np.take_along_axis(agU, A[:, :, None], axis=1)
        a_b, b_b = split(gUA - T, gam * (agUA + np.abs(T)))
        with np.errstate(invalid="ignore", divide="ignore"):
            sl = np.sqrt(np.maximum(lam, 0.0))
            consts = np.stack([(a_u / sl + a_b / lam) * up, (b_u / sl + b_b / lam) * up,
                               (a_u + a_b / sl) * up, (b_u + b_b / sl) * up], axis=1)
    else:
        consts = np.stack([np.zeros(b), np.zeros(b), a_u, b_u], axis=1)
    good = finite & (lam > 0) & np.all(np.isfinite(E), axis=(1, 2)) & np.all(np.isfinite(consts), axis=1)
    act = gam * np.stack([aE[:, :, :n].sum(axis=2), aE[:, :, n]], axis=2)
    rows_hi = c["THi"][None] - gU
    rows_lo = gU - c["TLo"][None]
    er_hi = gam * (agU + c["aTHi"][None])
    er_lo = gam * (agU + c["aTLo"][None])
    laws = []
    for s in range(b):
        pat = sets[s]
        if not good[s]:
            laws.append(_no_law(pol, pat))
            continue
        inact = pat == 0
        hi_i = np.flatnonzero(inact & c["hi_ok"])
        lo_i = np.flatnonzero(inact & c["lo_ok"])
        rows = np.concatenate([rows_hi[s, hi_i], rows_lo[s, lo_i]])
        er = np.concatenate([er_hi[s, hi_i], er_lo[s, lo_i]])
        ar = np.abs(rows)
        errs = np.stack([gam * ar[:, :n].sum(axis=1) + er[:, :n].sum(axis=1), gam * ar[:, n] + er[:, n],
                         pol.sqrt_Mii[np.concatenate([hi_i, lo_i])]], axis=1)
        first = U[s, :m]
        af = aU[s, :m]
        laws.append({"U": U[s], "first": first, "E": E[s], "sign": pats[s].astype(float),
                     "consts": tuple(float(v) for v in consts[s]), "act": act[s],
                     "first_err": gam * np.stack([af[:, :n].sum(axis=1), af[:, n]], axis=1),
                     "slack": rows.reshape(-1, n1), "slack_err": errs.reshape(-1, 3)})
    return laws


def _no_law(pol, pat):
    """A set that no bucket lists: never tried, never certified."""
    n, m, k = pol.net.n, pol.m, int(np.count_nonzero(pat))
    return {"U": np.zeros((pol.H.shape[0], n + 1)), "first": np.zeros((m, n + 1)), "E": np.zeros((k, n + 1)),
            "sign": pat[pat != 0].astype(float), "consts": (np.inf,) * 4, "act": np.zeros((k, 2)),
            "first_err": np.zeros((m, 2)), "slack": np.zeros((0, n + 1)), "slack_err": np.zeros((0, 3))}


def _cho_solve(L, B):
    """``(L L')^-1 B`` for a lower Cholesky factor ``L`` (or a stack of them; numpy only)."""
    return np.linalg.solve(np.swapaxes(L, -1, -2), np.linalg.solve(L, B))


def _law_block(L):
    """One set's law certificate, flat for the kernel: q, k, the four constants, the first-move law
    (m x (n+1)) and its rounding (m x 2), the active laws (k x (n+1)) and their rounding (k x 2), the
    slack rows (q x (n+4))."""
    q, k = L["slack"].shape[0], L["act"].shape[0]
    return np.concatenate([[q, k], np.asarray(L["consts"], dtype=float), L["first"].ravel(),
                           L["first_err"].ravel(), L["E"].ravel(), L["act"].ravel(),
                           np.c_[L["slack"], L["slack_err"]].ravel()])


class Polisher:
    """The polish and its certificate for one implicit network (with its QP).

    Everything here is derived from the network's QP and scaling, never
    read from a file: the certificate uses ``H``, ``F`` and the constraint
    rows themselves.

    Two kinds of unit are told apart.  An *exact* unit is a simple bound
    ``±u_k`` within constant limits, the only unit on its variable: its
    slack is computed without rounding, so the certificate snaps an active
    exact unit's variable onto its bound (exactly representable) and its
    complementarity term is exactly zero.  Every other unit is *general*
    (state constraints, general rows): its slack is computed with a
    rounding bound, and a polished active set is solved with its general
    thresholds moved inward by a few rounding units, so that ``ū`` is
    strictly feasible; its complementarity term is then of the order of
    ``σ · eps``, which enters the bound under a square root.
    """

    def __init__(self, net, cache=None):
        qp = net.qp
        if qp is None:
            raise ValueError("the polish needs the network's QP")
        self.net = net
        self.cache = cache
        self.m = m = net.m
        H = np.asarray(qp.H)
        self.H, self.F = H, np.asarray(qp.F)
        self.Yf, self.Wf = np.asarray(net.Yf), np.asarray(net.Wf)
        nu, p, n = H.shape[0], net.n_units, net.n
        ev = np.linalg.eigvalsh(H)
        # a lower bound on λ_min(H): eigvalsh is backward stable (error a few
        # eps ||H||); take 100 of them off
        lam_min = float(ev[0] - 100 * _qp.EPS * ev[-1])
        if not lam_min > 0:
            raise ValueError("H is too badly conditioned to certify a polish")
        self.inv_sqrt_lam = 1.0 / np.sqrt(lam_min)
        Hinv = np.linalg.inv(H)
        # |e_i| <= ||e||_H sqrt((H^-1)_ii); 1e-8 relative covers the inverse's rounding
        self.h_first = float(np.sqrt(np.diag(Hinv)[:m].max()) * (1 + 1e-8))
        self.scale = np.asarray(net.scale)
        self.M = np.eye(p) - np.asarray(net.D)
        G, S, w = np.asarray(qp.G), np.asarray(qp.S_u), np.asarray(qp.w)
        up = np.array([a for a, _, _ in net.units], dtype=int)
        low = np.array([b for _, b, _ in net.units], dtype=int)
        c = np.array([cc for _, _, cc in net.units], dtype=float)
        pos = {int(r): j for j, r in enumerate(qp.network_rows)}
        self._rows = (np.array([pos[a] for a in up]), np.array([pos[b] if b >= 0 else -1 for b in low]),
                      c, len(pos))
        self.g = self.scale[:, None] * G[up]  # scaled unit rows: g u in [lo(x), hi(x)]
        self.has_lower = low >= 0
        # exact units: ±u_k <= w_a (and the lower side ∓u_k <= w_b with c = 1), no state term
        var = np.full(p, -1, dtype=int)
        coef = np.zeros(p)
        for i in range(p):
            row = G[up[i]]
            nz = np.flatnonzero(row)
            if nz.size != 1 or abs(row[nz[0]]) != 1.0 or np.any(S[up[i]] != 0):
                continue
            if low[i] >= 0 and (c[i] != 1.0 or np.any(S[low[i]] != 0) or G[low[i], nz[0]] != -row[nz[0]]):
                continue
            var[i], coef[i] = nz[0], row[nz[0]]
        counts = np.bincount(var[var >= 0], minlength=nu)
        var[(var >= 0) & (counts[np.maximum(var, 0)] > 1)] = -1  # two units on one variable: general
        self.exact = var >= 0
        self.var = var
        # variable bounds of exact units, and the snapped values: σ > 0 puts e u_k on w_a,
        # σ < 0 on -w_b (exactly representable: only a negation)
        wa = w[up]
        wb = np.where(self.has_lower, w[np.maximum(low, 0)], np.inf)
        self.snap_hi = np.where(coef > 0, wa, -wa)      # value of u_k when the upper side is active
        self.snap_lo = np.where(coef > 0, -wb, wb)      # ... when the lower side is active
        self.var_lo = np.where(coef > 0, -wb, -wa)
        self.var_hi = np.where(coef > 0, wa, wb)
        # the first move's projection box (what the plant can apply)
        self.first_lo = np.full(m, -np.inf)
        self.first_hi = np.full(m, np.inf)
        for i in np.flatnonzero(self.exact & (var < m)):
            self.first_lo[var[i]], self.first_hi[var[i]] = self.var_lo[i], self.var_hi[i]
        self.gen = np.flatnonzero(~self.exact)
        self.gnorm = np.linalg.norm(self.g, axis=1)
        self.lox_abs, self.hix_abs = np.abs(np.asarray(net.lox)), np.abs(np.asarray(net.hix))
        k = nu + p + n + 2
        self.gamma = k * _qp.EPS / (1 - k * _qp.EPS)
        # spectral norms of |H|, |F|, |g| bound the rounding of r = H ū + F x + g'σ
        # (||(|A| |y|)||_2 <= || |A| ||_2 ||y||_2), up to a factor 1 + 1e-8 for their own rounding
        self.norms = tuple(float(np.linalg.norm(np.abs(A), 2)) * (1 + 1e-8) if A.size else 0.0
                           for A in (H, self.F, self.g))
        # ||ū - ũ||_H = ||L^-1 r|| with H = L L': the exact H^-1-norm of the residual, rounded
        # up by 2 nu eps kappa(L) for the triangular solve (Higham 2002, Thm 8.5)
        self.LH = np.linalg.cholesky(H)
        self.tri_fac = 1.0 + 2.0 * nu * _qp.EPS * float(np.sqrt(ev[-1] / ev[0])) + 1e-12
        # for the KKT certificate: how far the computed M = I - D is from the unit Gram matrix
        # g H^-1 g' of the rows themselves (B = L^-1 g' is backward stable, B'B accurate to
        # 2 nu eps ||B||^2), and an upper bound on lambda_max of any of its principal submatrices
        B = np.linalg.solve(self.LH, self.g.T)
        S = B.T @ B
        nb = float(np.linalg.norm(B, 2)) ** 2
        self.dM = float(np.linalg.norm(self.M - S, 2)) + 2.0 * (nu + p) * _qp.EPS * nb
        self.lam_max_M = float(np.linalg.eigvalsh(0.5 * (self.M + self.M.T))[-1]) * (1 + 1e-8) + self.dM
        self.sqrt_Mii = np.sqrt(np.maximum(np.diag(self.M), 0.0) + self.dM)
        # what the units do not cover: rows of G that are identically zero constrain x alone
        # (S_r x + w_r >= 0), and a two-sided unit is feasible only where lo(x) <= hi(x)
        zr = np.asarray(qp.state_only_rows, dtype=int)
        self.zero_S, self.zero_w = np.asarray(qp.S_u)[zr], np.asarray(qp.w)[zr]
        lox, hix = np.asarray(net.lox), np.asarray(net.hix)
        lo0, hi0 = np.asarray(net.lo0), np.asarray(net.hi0)
        two = np.isfinite(lo0) & np.isfinite(hi0) & ~self.exact
        # an equality (lo and hi the same affine function) has width exactly 0: feasible
        same = two & (lo0 == hi0) & np.all(lox == hix, axis=1)
        self.width_units = np.flatnonzero(two & ~same)
        if cache is not None:
            cache.attach(self)

    def state_feasibility(self, X) -> tuple[np.ndarray, np.ndarray]:
        """``(proven, refuted)``: the conditions on ``x`` alone, with their rounding.

        The units' certificates prove that a point is the optimum of the QP
        the units stand for.  That QP is the MPC's only where every row of
        ``G`` that is identically zero holds (``S_r x + w_r >= 0``: a bound
        no input can move) and every two-sided unit has ``lo(x) <= hi(x)``
        (two parallel rows with a gap between them).  A KKT point of the
        units puts an active unit exactly on one side, so its other side's
        slack is exactly ``hi(x) - lo(x)``: this check is the opposite side's
        check too.  ``proven``: every such condition holds beyond its
        rounding (the computed value is at least its error bound ``γ (|a| |x| + |b|)``);
        ``refuted``: one fails beyond it (no input sequence is feasible).
        States in neither are undecided: no certificate, and not called infeasible.
        """
        X = np.atleast_2d(X)
        s = X.shape[0]
        ax = np.abs(X)
        proven = np.ones(s, dtype=bool)
        refuted = np.zeros(s, dtype=bool)
        g = self.gamma
        if self.zero_w.size:
            sl = X @ self.zero_S.T + self.zero_w
            err = g * (ax @ np.abs(self.zero_S).T + np.abs(self.zero_w))
            proven &= np.all(sl >= err, axis=1)
            refuted |= np.any(sl < -err, axis=1)
        wu = self.width_units
        if wu.size:
            lo, hi = self.net.thresholds(X)
            lo, hi = lo[:, wu], hi[:, wu]
            err = g * (np.abs(lo) + np.abs(hi) + ax @ (self.lox_abs[wu] + self.hix_abs[wu]).T)
            width = hi - lo
            proven &= np.all(width >= err, axis=1)
            refuted |= np.any(width < -err, axis=1)
        bad = ~np.all(np.isfinite(X), axis=1)
        proven &= ~bad
        return proven, refuted & ~bad

    def law_data(self) -> dict:
        """The QP's matrices the law certificates share (computed once): ``P = H^-1 g'``,
        ``Q = H^-1 [F 0]``, the Gram matrix ``S = g P``, ``W = g Q``, the thresholds' laws."""
        if getattr(self, "_law_data", None) is None:
            net, n, nu = self.net, self.net.n, self.H.shape[0]
            Fa = np.c_[self.F, np.zeros(nu)]
            P = _cho_solve(self.LH, self.g.T)
            Q = _cho_solve(self.LH, Fa)
            THi, TLo = np.c_[net.hix, net.hi0], np.c_[net.lox, net.lo0]
            self._law_data = {"P": P, "Q": Q, "S": self.g @ P, "W": self.g @ Q, "Fa": Fa, "aFa": np.abs(Fa),
                              "aH": np.abs(self.H), "ag": np.abs(self.g), "THi": THi, "TLo": TLo,
                              "aTHi": np.abs(THi), "aTLo": np.abs(TLo),
                              "hi_ok": np.all(np.isfinite(THi), axis=1), "lo_ok": np.all(np.isfinite(TLo), axis=1)}
        return self._law_data

    # -- certificate -------------------------------------------------------
    def multipliers(self, sigma) -> tuple[np.ndarray, np.ndarray]:
        """Multipliers ``λ >= 0`` of the QP's network rows that ``σ`` encodes, and a wrong-sign flag."""
        up, low, c, nrows = self._rows
        nu_raw = np.atleast_2d(sigma) * self.scale
        lam = np.zeros((nu_raw.shape[0], nrows))
        lam[:, up] = np.maximum(nu_raw, 0.0)
        hl = self.has_lower
        lam[:, low[hl]] = np.maximum(-nu_raw[:, hl], 0.0) / c[hl]
        return lam, np.any((nu_raw < 0) & ~hl, axis=1)

    def point(self, X, sigma) -> np.ndarray:
        """``ū``: the Lagrangian minimiser ``Y_f x + W_f σ`` with its exact units clipped or snapped."""
        U = np.atleast_2d(X) @ self.Yf.T + np.atleast_2d(sigma) @ self.Wf.T
        ex = np.flatnonzero(self.exact)
        if ex.size:
            k = self.var[ex]
            S = np.atleast_2d(sigma)[:, ex]
            U[:, k] = np.where(S > 0, self.snap_hi[ex], np.where(
                S < 0, self.snap_lo[ex], np.clip(U[:, k], self.var_lo[ex], self.var_hi[ex])))
        return U

    def certify(self, X, sigma, *, pattern=None, tol=None) -> tuple[np.ndarray, np.ndarray]:
        """``(ū, bound)``: the certified point and the bound on its first move's error.

        The bound is the duality-gap one below; where it exceeds ``tol`` (or
        everywhere, without ``tol``) the KKT certificate of the active set
        ``pattern`` (default: the signs of ``σ``) is tried too
        (:meth:`certify_kkt`) and the smaller bound kept.

        The duality gap of ``ū`` and the multipliers encoded by ``σ`` bounds
        ``||ū - u*||_H`` (see :mod:`lurie_cert.polish`):
        ``||ū - u*||_H <= ||L^-1 r||_2 + sqrt(2 Σ_i σ_i s_i)`` (``H = L L'``)
        with the stationarity residual ``r = H ū + F x + g'σ`` and the unit
        slacks ``s_i`` on the active side; the rounding of ``r`` (``γ_k`` times
        the norms of the absolute values, Higham 2002, §3.5) enters through
        ``1 / sqrt(λ_min(H))``, that of the slacks through ``err``.  ``bound = inf`` where
        ``ū`` is not feasible or a multiplier has the wrong sign.
        """
        X, sigma = np.atleast_2d(X), np.atleast_2d(sigma)
        Ub = self.point(X, sigma)
        gamma = self.gamma
        proven = self.state_feasibility(X)[0]
        bad = np.any((sigma < 0) & ~self.has_lower, axis=1) | ~proven
        comp = np.zeros(X.shape[0])
        xn = np.linalg.norm(X, axis=1)
        un = np.linalg.norm(Ub, axis=1)
        if self.gen.size:
            gi = self.gen
            gu = Ub @ self.g[gi].T
            lo, hi = self.net.thresholds(X)
            lo, hi = lo[:, gi], hi[:, gi]
            ax = np.abs(X)
            with np.errstate(invalid="ignore"):
                err = gamma * (self.gnorm[gi] * un[:, None]
                               + np.where(np.isfinite(hi), np.abs(hi) + ax @ self.hix_abs[gi].T, 0.0)
                               + np.where(np.isfinite(lo), np.abs(lo) + ax @ self.lox_abs[gi].T, 0.0))
                su = hi - gu
                sl = gu - lo
            # feasibility must be proven: the computed slack at least its rounding bound
            feasible = np.all((su - err >= 0) & (sl - err >= 0), axis=1)
            sg = sigma[:, gi]
            with np.errstate(invalid="ignore"):
                comp = np.sum(np.where(sg > 0, sg * (np.maximum(su, 0) + err), 0.0)
                              + np.where(sg < 0, -sg * (np.maximum(sl, 0) + err), 0.0), axis=1)
            bad |= ~feasible
        r = Ub @ self.H.T + X @ self.F.T + sigma @ self.g
        nH, nF, nG = self.norms
        r_err = gamma * (nH * un + nF * xn + nG * np.linalg.norm(sigma, axis=1))
        y = _forward(self.LH, r)
        rho_u = np.linalg.norm(y, axis=1) * self.tri_fac + r_err * self.inv_sqrt_lam
        eH = (rho_u + np.sqrt(2.0 * np.maximum(comp, 0.0))) * (1 + 1e-12)
        bound = np.where(bad, np.inf, eH * self.h_first)
        pattern = np.sign(sigma).astype(np.int8) if pattern is None else np.atleast_2d(pattern)
        want = ~(bound <= tol) if tol is not None else np.ones(X.shape[0], dtype=bool)
        if want.any():
            kkt = self.certify_kkt(X[want], sigma[want], pattern[want], Ub[want], rho_u[want], un[want],
                                   proven=proven[want])
            bound[want] = np.minimum(bound[want], kkt)
        return Ub, bound

    def certify_kkt(self, X, sigma, pattern, Ub, rho_u, un, *, proven=None) -> np.ndarray:
        """The KKT certificate of an active set: a bound linear in the residuals, or inf.

        Let ``u_A`` solve the equality-constrained QP of the active set A
        (``g_A u = t_A``) exactly, with multipliers ``σ*_A``.  The residuals
        of the computed point, ``r_u = H ū + F x + g'σ`` and ``r_b = g_A ū - t_A``,
        give ``e_σ = S^-1 (g_A H^-1 r_u - r_b)`` and ``e_u = H^-1 (r_u - g_A' e_σ)``
        for the errors, with ``S = g_A H^-1 g_A'``.  With ``B = H^-1/2 g_A'``,
        ``H^1/2 e_u = (I - B S^-1 B') H^-1/2 r_u + B S^-1 r_b``, a projection
        plus a term of norm ``||S^-1/2 r_b||``; so
        ``||e_u||_H <= ||r_u||_{H^-1} + ||r_b|| / sqrt(λ_min(S))`` and
        ``||e_σ|| <= ||r_u||_{H^-1} / sqrt(λ_min(S)) + ||r_b|| / λ_min(S)``.
        If every active multiplier keeps its sign within ``||e_σ||`` and every
        inactive unit stays within its bounds by more than
        ``sqrt(S_ii) ||e_u||_H``, then ``(u_A, σ*_A)`` satisfies every KKT
        condition of the MPC's QP, so ``u_A = u*`` and
        ``|ū_j - u*_j| <= ||e_u||_H sqrt((H^-1)_jj)``.  ``λ_min(S)`` is bounded
        below by ``1/||L_S^-1||_F^2`` from the Cholesky factor of the computed
        ``(I - D)_AA``, less its rounding and the distance ``dM`` of ``I - D``
        from ``g H^-1 g'``.  Unlike the duality gap, this does not lose a
        square root to the slack of general constraints.  ``proven``: the first
        output of :meth:`state_feasibility` at ``X``, when the caller has it.
        """
        gamma = self.gamma
        s = X.shape[0]
        out = np.full(s, np.inf)
        if proven is None:  # the zero rows, and every active unit's other side (certify passes its own)
            proven = self.state_feasibility(X)[0]
        lo, hi = self.net.thresholds(X)
        ax = np.abs(X)
        gu = Ub @ self.g.T
        with np.errstate(invalid="ignore"):
            err = gamma * (self.gnorm[None, :] * un[:, None]
                           + np.where(np.isfinite(hi), np.abs(hi) + ax @ self.hix_abs.T, 0.0)
                           + np.where(np.isfinite(lo), np.abs(lo) + ax @ self.lox_abs.T, 0.0))
        t = np.where(pattern > 0, hi, np.where(pattern < 0, lo, 0.0))
        pats, inv = unique_rows(pattern)
        for g, pat in enumerate(pats):
            A = np.flatnonzero(pat)
            rows = np.flatnonzero(inv == g)
            if A.size:
                try:
                    Ls = np.linalg.cholesky(self.M[np.ix_(A, A)])
                except np.linalg.LinAlgError:
                    continue
                fro = float(np.linalg.norm(np.linalg.inv(Ls))) * 1.01  # rounding of the inverse
                lam = 1.0 / fro ** 2 - 4 * A.size * _qp.EPS * self.lam_max_M - self.dM
                if not lam > 0:
                    continue
                rb = np.linalg.norm(np.abs(gu[np.ix_(rows, A)] - t[np.ix_(rows, A)]) + err[np.ix_(rows, A)], axis=1)
                e_sig = rho_u[rows] / np.sqrt(lam) + rb / lam
                e_u = rho_u[rows] + rb / np.sqrt(lam)
            else:
                e_sig = np.zeros(rows.size)
                e_u = rho_u[rows]
            sides = pat[A][None, :] * sigma[np.ix_(rows, A)]
            signs = np.all(sides > e_sig[:, None], axis=1) if A.size else np.ones(rows.size, bool)
            I = np.flatnonzero(pat == 0)
            with np.errstate(invalid="ignore"):
                margin = np.minimum(hi[np.ix_(rows, I)] - gu[np.ix_(rows, I)],
                                    gu[np.ix_(rows, I)] - lo[np.ix_(rows, I)]) - err[np.ix_(rows, I)]
            inside = np.all(margin > e_u[:, None] * self.sqrt_Mii[I][None, :], axis=1)
            ok = signs & inside & proven[rows]
            out[rows[ok]] = e_u[ok] * self.h_first * (1 + 1e-12)
        return out

    def project_first(self, U) -> np.ndarray:
        """The first move clipped onto the input bounds (never farther from u*_0, which lies in them)."""
        return np.clip(np.atleast_2d(U)[:, : self.m], self.first_lo, self.first_hi)

    # -- polish ------------------------------------------------------------
    def solve(self, X, pattern, *, singular="lstsq") -> tuple:
        """Unit activations of the fixed point on each state's pattern (batched by pattern).

        Returns ``(σ, wrong, ζ, lo, hi)``: ``wrong`` marks states whose
        solution has a multiplier of the wrong sign (or, with
        ``singular="fail"``, a singular system: dependent active rows).
        General active units are solved with their threshold moved inward
        by ``16 γ (1 + |t| + |ζ|)`` so that the point is strictly feasible.

        """
        check_choice(singular, SINGULAR, "singular")
        net = self.net
        X = np.atleast_2d(X)
        pattern = np.atleast_2d(pattern).copy()
        zeta = net.zeta(X)
        lo, hi = net.thresholds(X)
        t = np.where(pattern > 0, hi, np.where(pattern < 0, lo, 0.0))
        if self.gen.size:
            gi = self.gen
            eta = 16 * self.gamma * (1.0 + np.abs(t[:, gi]) + np.abs(zeta[:, gi]))
            t[:, gi] -= np.sign(pattern[:, gi]) * eta
        sigma = np.zeros_like(zeta)
        wrong = np.zeros(X.shape[0], dtype=bool)
        pats, inv = unique_rows(pattern)
        for g, pat in enumerate(pats):
            A = np.flatnonzero(pat)
            if A.size == 0:
                continue
            members = np.flatnonzero(inv == g)
            MAA = self.M[np.ix_(A, A)]
            rhs = (zeta[np.ix_(members, A)] - t[np.ix_(members, A)]).T
            if singular == "fail":
                try:
                    L = np.linalg.cholesky(MAA)
                except np.linalg.LinAlgError:
                    wrong[members] = True
                    continue
                sol = np.linalg.solve(L.T, np.linalg.solve(L, rhs))
            else:
                sol = _qp.solve_or_lstsq(MAA, rhs)
            sigma[np.ix_(members, A)] = sol.T
        # a unit must have the sign of its side; else the set is not the optimum's
        wrong |= np.any(((pattern > 0) & (sigma < 0)) | ((pattern < 0) & (sigma > 0)), axis=1)
        return sigma, wrong, zeta, lo, hi

    def _pivot_search(self, x, zeta, lo, hi, pat, steps, tol) -> tuple:
        """The single-pivot search from ``pat`` at one state: ``(U, bound, σ, solves)`` or ``bound = inf``.

        Each of up to ``steps`` solves takes the units of ``pat`` that are
        linearly independent of those before them (in index order: a unit
        whose Cholesky pivot in ``(I - D)_AA`` falls below ``_DEPENDENT``
        of its diagonal leaves the set), solves for ``σ_A`` as
        :meth:`solve` does, and moves the one unit of largest violation:
        an active unit whose ``σ`` has the wrong sign leaves, an inactive
        one whose ``v = D σ + ζ`` is beyond a threshold enters.  With no
        violation the point is certified (:meth:`certify`), and the search
        ends either way; it ends too at a pattern met before.  One unit per
        step, unlike the Newton step of the ``"pdas"`` search, which moves
        every violated unit at once and, with more units than variables
        (state constraints: many dependent sets), jumps among sets that
        never settle.  The kernel's ``lc_pivot`` runs the same steps.
        """
        from scipy.linalg import solve_triangular

        M, D, p = self.M, np.asarray(self.net.D), pat.size
        seen = []
        for step in range(steps):
            L = np.zeros((p, p))
            A, t = [], []
            for i in np.flatnonzero(pat):
                k = len(A)
                r = solve_triangular(L[:k, :k], M[i, A], lower=True) if k else np.zeros(0)
                piv = M[i, i] - r @ r
                if not piv > _DEPENDENT * M[i, i]:
                    pat[i] = 0
                    continue
                L[k, :k], L[k, k] = r, np.sqrt(piv)
                ti = hi[i] if pat[i] > 0 else lo[i]
                if self.var[i] < 0:  # general unit: threshold moved inward, as in solve
                    ti -= np.sign(pat[i]) * 16 * self.gamma * (1.0 + abs(ti) + abs(zeta[i]))
                t.append(zeta[i] - ti)
                A.append(i)
            sig = np.zeros(p)
            k = len(A)
            if k:
                y = solve_triangular(L[:k, :k], np.array(t), lower=True)
                sig[A] = solve_triangular(L[:k, :k].T, y, lower=False)
            vn = zeta + D[:, A] @ sig[A]
            with np.errstate(invalid="ignore"):
                viol = np.where(pat > 0, -sig, np.where(pat < 0, sig, np.maximum(vn - hi, lo - vn)))
            j = int(np.argmax(np.where(np.isnan(viol), -np.inf, viol)))
            if not viol[j] > 0:
                Ub, b = self.certify(x[None], sig[None], pattern=pat[None], tol=tol)
                return Ub[0], float(b[0]), sig, step + 1  # Ub: the point even where b is inf
            pat[j] = 0 if pat[j] else (1 if vn[j] > hi[j] else -1)
            key = pat.tobytes()
            if key in seen:
                return None, np.inf, sig, step + 1
            seen.append(key)
        return None, np.inf, np.zeros(p), steps

    def polish(self, X, V, *, steps=3, tol=np.inf, singular="lstsq", search="pdas") -> PolishResult:
        """Polish each state from its iterate ``V``; up to ``steps`` active-set solves.

        A state stops at the first certified point with bound ``<= tol``
        (with ``tol=0``, it runs until the active set stops moving, keeping
        the best point).  Returns a :class:`PolishResult`; states never
        certified keep ``bound = inf``.  ``search="pivot"`` moves one unit
        per solve (``_pivot_search``; networks without a convergence
        certificate, whose many dependent sets defeat the Newton steps).
        """
        check_choice(singular, SINGULAR, "singular")
        check_choice(search, SEARCHES, "search")
        net = self.net
        X = np.atleast_2d(X)
        lo, hi = net.thresholds(X)
        pattern = unit_pattern(V, lo, hi)
        s = X.shape[0]
        Uout = np.full((s, self.H.shape[0]), np.nan)
        bound = np.full(s, np.inf)
        sig_out = np.zeros((s, net.n_units))
        used = np.zeros(s, dtype=int)
        todo = np.arange(s)
        steps = max(0, int(steps))
        if self.cache is not None and steps and todo.size:
            # a cached set whose law certificate holds: no solve, no residual (counted as a solve)
            Ul, bl, sl, hit = self.cache.certify_laws(self, X, pattern, tol)
            hi_ = np.flatnonzero(hit)
            if hi_.size:
                used[hi_] += 1
                Uout[hi_], bound[hi_], sig_out[hi_] = Ul[hi_], bl[hi_], sl[hi_]
                todo = np.setdiff1d(todo, hi_)
        if self.cache is not None and steps and todo.size:
            # the cached region that holds the state, if any: one certificate (counted as a solve)
            sig_c, found = self.cache.locate(X[todo], pattern[todo], lo[todo], hi[todo])
            found = np.isin(np.arange(s), todo[found])
            sig_c_full = np.zeros((s, net.n_units))
            sig_c_full[todo] = sig_c
            sig_c = sig_c_full
            fi = np.flatnonzero(found)
            if fi.size:
                used[fi] += 1
                Ub, b = self.certify(X[fi], sig_c[fi], pattern=np.sign(sig_c[fi]).astype(np.int8), tol=tol)
                Uout[fi], bound[fi], sig_out[fi] = Ub, b, sig_c[fi]
                todo = np.setdiff1d(todo, fi[b <= tol])
        if search == "pivot" and steps and todo.size:
            zeta = net.zeta(X[todo])
            for i, z in zip(todo, zeta):
                Ub, b, sg, k = self._pivot_search(X[i], z, lo[i], hi[i], pattern[i].copy(), steps, tol)
                used[i] += k
                if Ub is not None and (b <= tol or (tol == 0 and b < bound[i])):
                    Uout[i], bound[i], sig_out[i] = Ub, b, sg
            return PolishResult(Uout, bound, sig_out, used)
        for it in range(steps):
            if todo.size == 0:
                break
            sigma, wrong, zeta, lo_t, hi_t = self.solve(X[todo], pattern[todo], singular=singular)
            used[todo] += 1
            # next set: the pattern of D σ + ζ (one semismooth Newton step).  A set that
            # moves has a violated bound or a wrong sign, so its point is certified only
            # at the last step (a nearly degenerate bound can still certify there).
            Vn = sigma @ np.asarray(net.D).T + zeta
            nxt = unit_pattern(Vn, lo_t, hi_t)
            moved = np.any(nxt != pattern[todo], axis=1)
            test = ~wrong & (~moved | (it == steps - 1))
            b = np.full(todo.size, np.inf)
            Ub = np.full((todo.size, self.H.shape[0]), np.nan)
            if test.any():
                Ub[test], b[test] = self.certify(X[todo[test]], sigma[test], pattern=pattern[todo[test]],
                                                 tol=tol)
            ok = b <= tol
            better = b < bound[todo]
            upd = todo[better]
            Uout[upd], bound[upd], sig_out[upd] = Ub[better], b[better], sigma[better]
            pattern[todo] = nxt
            todo = todo[~ok & moved]
        return PolishResult(Uout, bound, sig_out, used)
