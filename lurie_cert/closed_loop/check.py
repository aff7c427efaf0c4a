"""Re-checking a closed-loop certificate document in numpy (what ``lurie-cert verify`` runs).

Every region of the document is re-derived for the problem stored in it:
a value-function region by :func:`lurie_cert.closed_loop.value.check_value_region`,
an LMI member by :func:`lurie_cert.closed_loop.sdp.verify_loop_point` on the
exact loop rebuilt from the problem, its ellipsoid inside its sector slabs,
and its robustness to the per-move error recomputed.
"""

from __future__ import annotations

import math

import numpy as np

from .value import check_value_region

__all__ = ["check_loop_document"]

#: Relative margin of the numpy re-check of an LMI member (as certificate documents: lurie_cert.verify).
_LMI_MARGIN = 1e-9


def check_loop_document(doc: dict, problem) -> list:
    """Re-check the regions of a closed-loop document for ``problem`` in numpy.

    Returns a list of ``(name, ok, detail)``; the first failure ends it.
    """
    from .lift import closed_loop
    from .sdp import _region_level, verify_loop_point

    out = []
    regions = doc.get("regions")
    if not isinstance(regions, list) or not regions:
        return [("regions", False, "missing or empty")]
    eps = doc.get("eps")
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not (eps >= 0 and math.isfinite(eps)):
        return [("eps", False, "missing or not a non-negative number")]
    rates, ults = [], []
    for i, reg in enumerate(regions):
        name = f"regions[{i}]"
        method = reg.get("method") if isinstance(reg, dict) else None
        if method == "value-function":
            if reg.get("eps") != eps:
                return out + [(f"{name}.eps", False, f"{reg.get('eps')!r} is not the document's eps {eps!r}")]
            ok, detail, _ = check_value_region(problem, reg)
            out.append((name, ok, detail))
            if not ok:
                return out
        elif method == "lmi-ellipsoid":
            try:
                spec = doc.get("loop")
                if spec is None:  # the exact MPC loop (the loop under a network file)
                    loop = closed_loop(problem, layers_per_step=None)
                else:
                    J = spec["layers_per_step"]
                    loop = closed_loop(problem, layers_per_step=None if J is None else int(J),
                                       warm_start=bool(spec["warm_start"]), saturate=bool(spec["saturate"]),
                                       gain=np.array(spec["gain"], dtype=float),
                                       scaling=np.array(spec["scale"], dtype=float))
                P = np.array(reg["lyapunov"], dtype=float)
                rate = float(reg["rate"])
                point = {"P": P, "N": [np.array(n, dtype=float) for n in reg["N"]],
                         "tau": None if reg.get("tau") is None else np.array(reg["tau"], dtype=float),
                         "theta": float(reg.get("theta", 0.0))}
            except (KeyError, TypeError, ValueError) as exc:
                return out + [(name, False, f"malformed LMI member ({exc})")]
            if not (0 < rate < 1):
                return out + [(f"{name}.rate", False, f"{rate} is not in (0, 1)")]
            if point["tau"] is not None and np.any(point["tau"] < 0):
                return out + [(f"{name}.tau", False, "has a negative entry")]
            ok, margins = verify_loop_point(loop, point, rate, _LMI_MARGIN)
            if not ok:
                return out + [(f"{name}.rate/lyapunov", False, f"the loop LMI does not hold at rate {rate:.9g} "
                                                              f"(margin {margins['lmi']:.3g}, P {margins['lyapunov']:.3g})")]
            if reg.get("region") is not None:
                beta = _region_level(loop, P, point["theta"])
                if not beta >= 1.0:
                    return out + [(f"{name}.lyapunov", False, f"the ellipsoid leaves the sector slabs (level {beta:.6g} "
                                                             "< 1)")]
            Lp = np.linalg.cholesky(0.5 * (P + P.T))
            e_p = eps * float(np.sum(np.linalg.norm(Lp.T @ np.asarray(problem.B, float), axis=0)))
            if reg.get("region") is not None and rate + e_p > 1.0:
                return out + [(name, False, f"rate {rate:.6g} + error reach {e_p:.3g} > 1: not invariant")]
            ub = reg.get("ultimate_bound")
            want = e_p / (1 - rate) if e_p else 0.0
            if not isinstance(ub, (int, float)) or ub < want * (1 - 1e-9):
                return out + [(f"{name}.ultimate_bound", False, f"{ub!r} is below the re-derived {want:.6g}")]
            out.append((name, True, f"loop LMI at rate {rate:.9g} holds in numpy (margin {margins['lmi']:.3g})"
                                    + ("" if reg.get("region") is None else ", ellipsoid inside its sector slabs")))
        else:
            return out + [(f"{name}.method", False, f"{method!r} is not value-function or lmi-ellipsoid")]
        rates.append(float(reg["rate"]))
        ults.append(float(reg["ultimate_bound"]))
    rate = doc.get("rate")
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or rate < max(rates) * (1 - 1e-12):
        return out + [("rate", False, f"{rate!r} is below the slowest region rate {max(rates)!r}")]
    ub = doc.get("ultimate_bound")
    if not isinstance(ub, (int, float)) or isinstance(ub, bool) or ub < max(ults) * (1 - 1e-12):
        return out + [("ultimate_bound", False, f"{ub!r} is below the largest region bound {max(ults)!r}")]
    glob = any(r.get("method") == "lmi-ellipsoid" and r.get("region") is None for r in regions)
    if doc.get("certified") is True and not glob:
        return out + [("certified", False, "a global claim, but every region is bounded (the status is regional)")]
    return out
