"""State regions of a claim: a box, a polytope ``H x <= h``, or an ellipsoid ``(x-c)' E (x-c) <= 1``.

A certified network's a priori depth holds for the states of one region.
Every region knows its bounding box (for a polytope, computed by 2n linear
programs), tests membership with the same absolute slack as boxes always
had (1e-12), samples its interior, and gives the quadratic constraints
``q(x) >= 0`` that :func:`lurie_cert.bounds.affine_norm_max` uses to bound a
convex maximum over it without enumerating vertices:

* ``1 - y_i^2 >= 0`` for each coordinate of the bounding box, normalised to
  ``y = (x - c) / r`` (every region has them);
* for a polytope, one slab ``l_k <= H_k x <= h_k`` per facet, ``l_k`` its
  minimum over the polytope (an LP), written as ``(h_k - H_k x)(H_k x - l_k) >= 0``;
* for an ellipsoid, ``1 - (x-c)' E (x-c) >= 0`` itself (with the S-lemma, the
  maximum of a quadratic over an ellipsoid is then exact: Yakubovich 1971).

A region file is TOML with one of the tables::

    [polytope]              # H x <= h
    H = [[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]
    h = [1.0, 1.0, 1.0]

    [ellipsoid]             # (x - center)' E (x - center) <= 1
    center = [0.0, 0.0]
    E = [[1.0, 0.0], [0.0, 4.0]]

or ``[box]`` with ``lo`` and ``hi``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["StateRegion", "load_region", "region_from_mapping", "REGION_KINDS"]

REGION_KINDS = ("box", "polytope", "ellipsoid")
#: Absolute slack of the membership test (the one boxes have always had).
MEMBERSHIP_SLACK = 1e-12


def _matrix(value, name, *, where):
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {name} must be a numeric array") from None
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: {name} must be finite")
    return a


def _lp(c, H, h, bounds=None):
    from scipy.optimize import linprog

    return linprog(c, A_ub=H, b_ub=h, bounds=bounds if bounds is not None else (None, None), method="highs")


@dataclass(frozen=True, eq=False)
class StateRegion:
    """A region of states.

    Attributes
    ----------
    kind : {"box", "polytope", "ellipsoid"}
    lo, hi : (n,) arrays
        The box itself, or the bounding box of the polytope or ellipsoid.
    H, h : (q, n), (q,) arrays or None
        The polytope ``H x <= h``.
    center, E : (n,), (n, n) arrays or None
        The ellipsoid ``(x - center)' E (x - center) <= 1``.
    facet_lo : (q,) array or None
        For a polytope, ``min H_k x`` over the polytope (LPs), for the slabs.
    """

    kind: str
    lo: np.ndarray
    hi: np.ndarray
    H: np.ndarray | None = None
    h: np.ndarray | None = None
    center: np.ndarray | None = None
    E: np.ndarray | None = None
    facet_lo: np.ndarray | None = None

    # -- construction ------------------------------------------------------
    @classmethod
    def box(cls, lo, hi, *, where="state box") -> StateRegion:
        """The box ``lo <= x <= hi`` (finite, ``lo <= hi``)."""
        lo, hi = _matrix(lo, "lo", where=where).reshape(-1), _matrix(hi, "hi", where=where).reshape(-1)
        if lo.shape != hi.shape:
            raise InputError(f"{where}: lo has {lo.size} entries and hi {hi.size}")
        if np.any(lo > hi):
            raise InputError(f"{where}: lo[{int(np.flatnonzero(lo > hi)[0])}] > hi")
        return cls("box", lo, hi)

    @classmethod
    def polytope(cls, H, h, *, where="polytope") -> StateRegion:
        """The polytope ``H x <= h``; refused unless it is non-empty and bounded (checked by LPs)."""
        H = _matrix(H, "H", where=where)
        h = _matrix(h, "h", where=where).reshape(-1)
        if H.ndim != 2 or H.shape[0] == 0 or H.shape[1] == 0:
            raise InputError(f"{where}: H must be a non-empty matrix (one row per inequality), found shape "
                             f"{H.shape}")
        if h.shape != (H.shape[0],):
            raise InputError(f"{where}: h needs {H.shape[0]} entries (one per row of H), found {h.size}")
        if np.any(np.all(H == 0, axis=1)):
            raise InputError(f"{where}: row {int(np.flatnonzero(np.all(H == 0, axis=1))[0])} of H is zero")
        n = H.shape[1]
        lo, hi = np.empty(n), np.empty(n)
        for i in range(n):
            for sign, out in ((1.0, lo), (-1.0, hi)):
                c = np.zeros(n)
                c[i] = sign
                res = _lp(c, H, h)
                if res.status == 2:
                    raise InputError(f"{where}: H x <= h is empty (no state satisfies every row)")
                if res.status == 3:
                    raise InputError(f"{where}: H x <= h is unbounded along state {i + 1}; a region must "
                                     "be bounded")
                if res.status != 0:
                    raise InputError(f"{where}: the linear program for its bounding box failed "
                                     f"({res.message})")
                out[i] = sign * res.fun
        # outward slack: an LP optimum is exact only to the solver's tolerances (HiGHS: 1e-7)
        pad = 1e-7 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
        lo, hi = lo - pad, hi + pad
        box = [(a, b) for a, b in zip(lo, hi)]
        flo = np.empty(H.shape[0])
        for k in range(H.shape[0]):
            res = _lp(H[k], H, h, bounds=box)
            if res.status != 0:
                raise InputError(f"{where}: the linear program for facet {k + 1} failed ({res.message})")
            # any lower bound is valid for the slab; take the LP's, less a margin, and never
            # above the interval bound over the bounding box
            ivl = float(np.minimum(H[k] * lo, H[k] * hi).sum())
            slack = 1e-7 * (1.0 + abs(float(res.fun)) + np.abs(H[k]) @ (np.abs(lo) + np.abs(hi)))
            flo[k] = max(ivl, float(res.fun) - slack)
        return cls("polytope", lo, hi, H=H, h=h, facet_lo=flo)

    @classmethod
    def ellipsoid(cls, center, E, *, where="ellipsoid") -> StateRegion:
        """The ellipsoid ``(x - center)' E (x - center) <= 1`` (E symmetric positive definite)."""
        c = _matrix(center, "center", where=where).reshape(-1)
        E = _matrix(E, "E", where=where)
        n = c.size
        if n == 0:
            raise InputError(f"{where}: center must not be empty")
        if E.shape != (n, n):
            raise InputError(f"{where}: E must be {n} x {n} (the size of center), found shape {E.shape}")
        scale = max(1.0, float(np.abs(E).max()))
        if np.abs(E - E.T).max() > 1e-12 * scale:
            raise InputError(f"{where}: E must be symmetric")
        E = 0.5 * (E + E.T)
        ev = np.linalg.eigvalsh(E)
        if not ev.min() > 1e-12 * ev.max():
            raise InputError(f"{where}: E must be positive definite (smallest eigenvalue {ev.min():.3g})")
        # half-widths sqrt((E^-1)_ii), with a relative margin for the rounding of the inverse
        r = np.sqrt(np.diag(np.linalg.inv(E))) * (1 + 1e-9)
        return cls("ellipsoid", c - r, c + r, center=c, E=E)

    # -- use ---------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.lo.size)

    def contains(self, X) -> np.ndarray:
        """Whether each row of ``X`` lies in the region (absolute slack 1e-12)."""
        X = np.atleast_2d(np.asarray(X, float))
        s = MEMBERSHIP_SLACK
        inside = np.all((X >= self.lo - s) & (X <= self.hi + s), axis=1)
        if self.kind == "polytope":
            inside &= np.all(X @ self.H.T <= self.h + s, axis=1)
        elif self.kind == "ellipsoid":
            Y = X - self.center
            inside &= np.einsum("si,ij,sj->s", Y, self.E, Y) <= 1.0 + s
        return inside

    def sample(self, rng, k) -> np.ndarray:
        """``k`` random states of the region (uniform for a box and an ellipsoid, hit-and-run in a polytope)."""
        k = int(k)
        n = self.n
        if k == 0:
            return np.zeros((0, n))
        if self.kind == "box":
            return rng.uniform(self.lo, self.hi, size=(k, n))
        if self.kind == "ellipsoid":
            # uniform in the unit ball, then x = c + L'^-1 y with E = L L'
            Y = rng.standard_normal((k, n))
            Y *= (rng.random(k) ** (1.0 / n) / np.linalg.norm(Y, axis=1))[:, None]
            L = np.linalg.cholesky(self.E)
            X = self.center + np.linalg.solve(L.T, Y.T).T
            return X[self.contains(X)] if not np.all(self.contains(X)) else X
        return self._hit_and_run(rng, k)

    def _hit_and_run(self, rng, k):
        """Hit-and-run (Smith 1984), ``k`` chains in parallel from the Chebyshev centre."""
        H, h = self.H, self.h
        n = self.n
        norms = np.linalg.norm(H, axis=1)
        res = _lp(np.r_[np.zeros(n), -1.0], np.column_stack([H, norms]), h,
                  bounds=[(None, None)] * n + [(0, None)])
        x0 = res.x[:n] if res.status == 0 else 0.5 * (self.lo + self.hi)
        X = np.tile(x0, (k, 1))
        for _ in range(20 + 3 * n):
            d = rng.standard_normal((k, n))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            Hd = d @ H.T
            slack = h - X @ H.T
            with np.errstate(divide="ignore", invalid="ignore"):
                t = slack / Hd
            tmax = np.where(Hd > 0, t, np.inf).min(axis=1)
            tmin = np.where(Hd < 0, t, -np.inf).max(axis=1)
            tmax, tmin = np.maximum(tmax, 0.0), np.minimum(tmin, 0.0)
            X = X + (tmin + (tmax - tmin) * rng.random(k))[:, None] * d
        keep = self.contains(X)
        return X[keep]

    def extreme_points(self, rng, k) -> np.ndarray:
        """Extreme points: all vertices of a box of at most 12 states (else ``k`` random ones),
        vertices of a polytope found by LPs with up to 256 random objectives, or ``k`` boundary
        points of an ellipsoid."""
        n = self.n
        if self.kind == "box":
            if n <= 12:
                return box_vertices(self.lo, self.hi)
            bits = rng.random((k, n)) < 0.5
            return np.where(bits, self.hi, self.lo)
        if self.kind == "ellipsoid":
            Y = rng.standard_normal((k, n))
            Y /= np.linalg.norm(Y, axis=1, keepdims=True)
            L = np.linalg.cholesky(self.E)
            X = self.center + np.linalg.solve(L.T, Y.T).T / (1 + 1e-12)
            return X[self.contains(X)]
        out = []
        for _ in range(min(k, 256)):
            res = _lp(rng.standard_normal(n), self.H, self.h)
            if res.status == 0:
                out.append(res.x)
        X = np.unique(np.round(np.array(out).reshape(-1, n), 12), axis=0)
        # an LP vertex is feasible only to the solver's tolerance: pull it a hair towards the interior
        X = X[self.contains(X)] if X.size else X
        return X.reshape(-1, n)

    def vertices(self, *, max_vertices=1 << 12) -> np.ndarray | None:
        """All vertices of a box with at most ``max_vertices`` of them, else None."""
        if self.kind == "box" and self.n <= 30 and 2 ** self.n <= max_vertices:
            return box_vertices(self.lo, self.hi)
        return None

    def quadratic_constraints(self) -> tuple:
        """``(c, r, Cs)``: the normalisation ``x = c + r * y`` and the constraints ``[y;1]' C [y;1] >= 0``
        other than the bounding box's ``1 - y_i^2 >= 0`` (which every region has)."""
        c, r = 0.5 * (self.hi + self.lo), 0.5 * (self.hi - self.lo)
        n = self.n
        Cs = []
        if self.kind == "polytope":
            for k in range(self.H.shape[0]):
                a = self.H[k] * r
                u, lw = self.h[k] - self.H[k] @ c, self.facet_lo[k] - self.H[k] @ c
                half = 0.5 * (u - lw)
                if not half > 0 or not np.any(a):
                    continue
                # (u - a'y)(a'y - l) / half^2 >= 0
                C = np.zeros((n + 1, n + 1))
                C[:n, :n] = -np.outer(a, a)
                C[:n, n] = C[n, :n] = 0.5 * (u + lw) * a
                C[n, n] = -u * lw
                Cs.append(C / half ** 2)
        elif self.kind == "ellipsoid":
            Et = self.E * np.outer(r, r)
            C = np.zeros((n + 1, n + 1))
            d = (self.center - c) / np.where(r > 0, r, 1.0)
            C[:n, :n] = -Et
            C[:n, n] = C[n, :n] = Et @ d
            C[n, n] = 1.0 - d @ Et @ d
            Cs.append(C)
        return c, r, Cs

    def describe(self) -> str:
        if self.kind == "box":
            return "the box " + " x ".join(f"[{a:g}, {b:g}]" for a, b in zip(self.lo, self.hi))
        if self.kind == "polytope":
            return f"the polytope H x <= h ({self.H.shape[0]} inequalities in {self.n} states)"
        return f"the ellipsoid (x - c)' E (x - c) <= 1 in {self.n} states"

    def to_json(self) -> dict:
        out = {"kind": self.kind, "bounding_box": [self.lo.tolist(), self.hi.tolist()]}
        if self.kind == "polytope":
            out.update({"H": self.H.tolist(), "h": self.h.tolist()})
        elif self.kind == "ellipsoid":
            out.update({"center": self.center.tolist(), "E": self.E.tolist()})
        return out

    def same_as(self, other) -> bool:
        """The same set description (kind and data, exactly)."""
        if other is None or self.kind != other.kind:
            return False
        if self.kind == "box":
            return np.array_equal(self.lo, other.lo) and np.array_equal(self.hi, other.hi)
        if self.kind == "polytope":
            return (self.H.shape == other.H.shape and np.array_equal(self.H, other.H)
                    and np.array_equal(self.h, other.h))
        return np.array_equal(self.center, other.center) and np.array_equal(self.E, other.E)


def box_vertices(lo, hi) -> np.ndarray:
    """All ``2^n`` vertices of the box ``[lo, hi]`` (bit ``i`` of the row index picks ``hi_i``)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = lo.size
    bits = (np.arange(2 ** n)[:, None] >> np.arange(n)[::-1]) & 1
    return np.where(bits.astype(bool), hi, lo)


def region_from_mapping(data, *, n=None, where="state region") -> StateRegion:
    """A :class:`StateRegion` from a parsed TOML mapping with one ``[polytope]``, ``[ellipsoid]`` or ``[box]``."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a table")
    tables = [k for k in data if k in REGION_KINDS]
    other = sorted(set(data) - set(REGION_KINDS) - {"meta"})
    if other:
        raise InputError(f"{where}: unknown table [{other[0]}] (expected one of [polytope], [ellipsoid], [box])")
    if len(tables) != 1:
        raise InputError(f"{where}: expected exactly one of [polytope], [ellipsoid], [box], found "
                         f"{len(tables)}")
    kind = tables[0]
    t = data[kind]
    if not isinstance(t, dict):
        raise InputError(f"{where}: [{kind}] must be a table")
    keys = {"polytope": ("H", "h"), "ellipsoid": ("center", "E"), "box": ("lo", "hi")}[kind]
    for k in keys:
        if k not in t:
            raise InputError(f"{where}: [{kind}] needs {k!r}")
    extra = sorted(set(t) - set(keys))
    if extra:
        raise InputError(f"{where}: [{kind}] has an unknown key {extra[0]!r} (expected {', '.join(keys)})")
    sub = f"{where} [{kind}]"
    if kind == "polytope":
        H = _matrix(t["H"], "H", where=sub)
        if n is not None and (H.ndim != 2 or H.shape[1] != n):
            raise InputError(f"{sub}: H needs {n} columns (one per state), found shape {H.shape}")
        return StateRegion.polytope(H, t["h"], where=sub)
    if kind == "ellipsoid":
        c = _matrix(t["center"], "center", where=sub).reshape(-1)
        if n is not None and c.size != n:
            raise InputError(f"{sub}: center needs {n} entries (one per state), found {c.size}")
        return StateRegion.ellipsoid(c, t["E"], where=sub)
    lo = _matrix(t["lo"], "lo", where=sub).reshape(-1)
    if n is not None and lo.size != n:
        raise InputError(f"{sub}: lo needs {n} entries (one per state), found {lo.size}")
    return StateRegion.box(lo, t["hi"], where=sub)


def load_region(path, *, n=None) -> StateRegion:
    """Read a region TOML file (see the module docstring); ``n`` checks the dimension."""
    from .io import read_table_file

    if not str(path).lower().endswith(".toml"):
        raise InputError(f"{path}: a state region file must be TOML (.toml)")
    return region_from_mapping(read_table_file(path), n=n, where=str(path))
