"""The seed paper's numerical example, remade figure by figure and measured.

Drummond, Baldivieso-Monasterios & Valmorbida, "Implicit neural networks
for linear-quadratic MPC" (L4DC 2024), section "Numerical Example":

    x[k+1] = [[4/3, -2/3], [1, 0]] x[k] + [0, 1]' u[k],   -10 <= u <= 10,
    N = 10,  Q~ = [[1, -2/3], [-2/3, 3/2]],  R~ = 1,  P~ as printed.

:func:`run_report` remakes every figure of that section (residuals of the
unrolled network for three gains K, the closed loop from x0 = [-200, -200],
the control action over the state space, the warm-started residuals along
the trajectory), measures each claim the paper makes about them, compares
the QP of the authors' public script with the true condensed QP
(docs/design-notes.md §1), measures how much merging and row scaling shorten
the network (sections 3-4), and adds the certificates when
:mod:`lurie_cert.certify` and :mod:`lurie_cert.synthesize` are installed.
Every number in the generated Markdown is computed by this module; nothing
is typed in.

``K`` is always the *unrolling* (acceleration) gain of
``w[j+1] = K w[j] + (I - K)(D σ(w[j]) + ζ)``, never a state feedback.
Errors are ∞-norms; "layers to 1e-6" is the number of layers J after which
``|u_J - u*|_∞ < 1e-6`` for the whole input sequence and stays below.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import scipy.linalg

from lurie_cert.errors import InputError, LurieCertError
from lurie_cert.exact import fixed_point, solve_exact
from lurie_cert.mpc import QP, MPCProblem, as_qp, condense
from lurie_cert.network import as_gain, implicit_network, unroll
from lurie_cert.simulate import simulate_mpc, simulate_network

__all__ = [
    "A_PAPER",
    "B_PAPER",
    "Q_PAPER",
    "Q_SCRIPT",
    "R_PAPER",
    "P_PAPER",
    "X0",
    "paper_problem",
    "script_qp",
    "paper_network",
    "unit_eigenvalue_count",
    "layer_traces",
    "layers_to_tolerance",
    "run_report",
]

# --------------------------------------------------------------------------
# the example as printed in the paper
# --------------------------------------------------------------------------

A_PAPER = np.array([[4.0 / 3.0, -2.0 / 3.0], [1.0, 0.0]])
B_PAPER = np.array([[0.0], [1.0]])
Q_PAPER = np.array([[1.0, -2.0 / 3.0], [-2.0 / 3.0, 3.0 / 2.0]])
#: The authors' script uses 3/22 where the paper prints 3/2 (docs/design-notes.md §1).
Q_SCRIPT = np.array([[1.0, -2.0 / 3.0], [-2.0 / 3.0, 3.0 / 22.0]])
R_PAPER = np.array([[1.0]])
#: The paper's terminal cost P~ (four digits, and not the DARE solution).
P_PAPER = np.array([[7.1667, -4.2222], [-4.2222, 4.6852]])
N_HORIZON = 10
U_MAX = 10.0
#: G = I ⊗ [0.1, -0.1]' with w = 1: the paper's rows are the bounds times 0.1.
PAPER_ROW_SCALE = 0.1

X0 = np.array([-200.0, -200.0])
X_OTHER = np.array([50.0, -20.0])
STEPS = 25
DEPTH = 1000
GAINS = (-0.9, 0.0, 0.2)
TOL = 1e-6
BOX = 200.0

FIGURES = {
    "residuals": "paper_residuals.png",
    "closed_loop": "paper_closed_loop.png",
    "control_map": "paper_control_map.png",
    "warm_residuals": "paper_warm_residuals.png",
    "script_qp": "paper_script_qp.png",
    "depth": "paper_depth.png",
}


def paper_problem(*, terminal="paper"):
    """The paper's MPC problem.

    Parameters
    ----------
    terminal : {"paper", "dare"}
        ``"paper"`` uses the printed P~; ``"dare"`` the DARE solution for
        Q~, R~ (the terminal cost docs/design-notes.md §4 measured with).
    """
    if terminal not in ("paper", "dare"):
        raise InputError(f"terminal must be 'paper' or 'dare', found {terminal!r}")
    return MPCProblem.from_arrays(A_PAPER, B_PAPER, Q_PAPER, R_PAPER, N=N_HORIZON,
                                  P=P_PAPER if terminal == "paper" else None,
                                  u_min=[-U_MAX], u_max=[U_MAX])


def script_qp(*, linear_term="script", state_weight="script"):
    """The QP of the authors' public script, or one of its two ingredients.

    Parameters
    ----------
    linear_term : {"script", "full"}
        ``"script"``: the linear term ``[A'Q~B, 0, ..., 0]'`` of the script
        (in our convention ``F`` has ``B'Q~A`` in its first row and zeros
        below), which keeps only the cross term of the first predicted state;
        ``"full"``: the condensed ``F = Γ'Q̄Φ``.
    state_weight : {"script", "paper"}
        ``Q~`` with 3/22 (script) or 3/2 (paper) in its last entry.  It is
        used in ``H`` and ``F`` alike, with the paper's P~ as terminal cost.

    With ``linear_term="full", state_weight="paper"`` this is the true QP.
    """
    if linear_term not in ("script", "full"):
        raise InputError(f"linear_term must be 'script' or 'full', found {linear_term!r}")
    if state_weight not in ("script", "paper"):
        raise InputError(f"state_weight must be 'script' or 'paper', found {state_weight!r}")
    problem = paper_problem()
    true_qp = condense(problem)
    Qs = Q_SCRIPT if state_weight == "script" else Q_PAPER
    Phi, Gam = problem.prediction_matrices()
    Qbar = scipy.linalg.block_diag(*([Qs] * (N_HORIZON - 1) + [P_PAPER]))
    H = Gam.T @ Qbar @ Gam + np.kron(np.eye(N_HORIZON), R_PAPER)
    if linear_term == "full":
        F = Gam.T @ Qbar @ Phi
    else:
        F = np.zeros((N_HORIZON, 2))
        F[0] = (B_PAPER.T @ Qs @ A_PAPER)[0]
    return QP.from_arrays(H, F, true_qp.G, true_qp.S_u, true_qp.w, m=1, labels=true_qp.labels)


def paper_network(problem):
    """The paper's network (lem:imp_NN): one ReLU per QP row, rows scaled by 0.1."""
    qp = as_qp(problem)
    return implicit_network(qp, formulation="paper",
                            scaling=np.full(qp.network_rows.size, PAPER_ROW_SCALE))


def unit_eigenvalue_count(D, *, tol=1e-9):
    """Number of eigenvalues of the symmetric ``D`` within ``tol`` of 1 (docs/design-notes.md §2)."""
    ev = np.linalg.eigvalsh(0.5 * (np.asarray(D) + np.asarray(D).T))
    return int(np.sum(np.abs(ev - 1.0) <= tol))


# --------------------------------------------------------------------------
# layer-by-layer measurements (the same update as lurie_cert.network.unroll)
# --------------------------------------------------------------------------

def _layer_maps(net, X, gain):
    p = net.n_units
    K = as_gain(gain, p)
    I = np.eye(p)
    lo, hi = net.thresholds(X)
    return K.T, ((I - K) @ net.D).T, net.zeta(X) @ (I - K).T, lo, hi


def layer_traces(net, X, u_star, *, depth, gain=0.0, V0=None):
    """Residual and input error after every layer.

    Returns
    -------
    residual, error : (depth+1, batch) arrays
        ``|w[j] - D σ(w[j]) - ζ|_∞`` and ``|u[j] - u*|_∞`` (whole sequence),
        for j = 0..depth.  A diverging run is reported as inf from the first
        non-finite layer on.
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    A1, B1, z, lo, hi = _layer_maps(net, X, gain)
    Dt, zr = net.D.T, net.zeta(X)
    V = np.zeros((X.shape[0], net.n_units)) if V0 is None else np.array(V0, dtype=float)
    res = np.full((depth + 1, X.shape[0]), np.inf)
    err = np.full((depth + 1, X.shape[0]), np.inf)
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(depth + 1):
            S = V - np.clip(V, lo, hi)
            res[j] = np.abs(V - S @ Dt - zr).max(axis=1)
            err[j] = np.abs(net.output(X, S) - u_star).max(axis=1)
            if not np.all(np.isfinite(V)) or np.abs(V).max() > 1e150:
                break
            V = V @ A1 + S @ B1 + z
    res[~np.isfinite(res)] = np.inf
    err[~np.isfinite(err)] = np.inf
    return res, err


def _scalar_gain_traces(net, x, u_star, ks, *, depth, V0=None):
    """:func:`layer_traces` at one state for K = k I, one k per column (vectorised).

    Returns ``{k: (residual, error)}`` with (depth+1,) arrays; a run that
    diverges (|w| > 1e150) is inf from there on.
    """
    ks_col = np.asarray(ks, dtype=float)[:, None]
    b = ks_col.shape[0]
    X = np.repeat(np.atleast_2d(x), b, axis=0)
    lo, hi = net.thresholds(X)
    Dt, zr = net.D.T, net.zeta(X)
    V = np.zeros((b, net.n_units)) if V0 is None else np.repeat(np.atleast_2d(V0), b, axis=0).astype(float)
    res = np.full((depth + 1, b), np.inf)
    err = np.full((depth + 1, b), np.inf)
    alive = np.ones(b, dtype=bool)
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(depth + 1):
            S = V - np.clip(V, lo, hi)
            r = np.abs(V - S @ Dt - zr).max(axis=1)
            e = np.abs(net.output(X, S) - u_star).max(axis=1)
            res[j, alive] = r[alive]
            err[j, alive] = e[alive]
            V = ks_col * V + (1.0 - ks_col) * (S @ Dt + zr)
            blown = ~np.all(np.isfinite(V), axis=1) | (np.abs(V).max(axis=1) > 1e150)
            if blown.any():
                alive &= ~blown
                V[blown] = 0.0
    return {float(k): (res[:, i], err[:, i]) for i, k in enumerate(np.ravel(ks))}


def _count_layers(net, X, u_star, step, V, *, tol, max_depth):
    """One past the last layer whose error ``|u_j - u*|_∞`` was ``>= tol``.

    ``step(V, S)`` is the layer map given the iterate and its activation.  The
    run stops once every row is 100 times below ``tol`` (or at ``max_depth``).
    Returns ``(layers, reached)``.
    """
    lo, hi = net.thresholds(X)
    last_bad = np.full(X.shape[0], -1)
    j = 0
    with np.errstate(over="ignore", invalid="ignore"):
        while True:
            S = V - np.clip(V, lo, hi)
            e = np.abs(net.output(X, S) - u_star).max(axis=1)
            e[~np.isfinite(e)] = np.inf
            last_bad[e >= tol] = j
            if np.all(e < 1e-2 * tol) or j == max_depth:
                break
            V = step(V, S)
            j += 1
    return last_bad + 1, last_bad < j


def layers_to_tolerance(net, X, u_star, *, gain=0.0, tol=TOL, max_depth=100_000, V0=None):
    """Layers J after which ``|u_J - u*|_∞ < tol`` holds and keeps holding.

    The run stops once every state is 100 times below ``tol`` (or at
    ``max_depth``); the count is one past the last layer whose error was
    ``>= tol``.

    Returns
    -------
    layers : (batch,) int array
    reached : (batch,) bool array, False where ``max_depth`` was not enough
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    A1, B1, z, _, _ = _layer_maps(net, X, gain)
    scalar_zero = not np.any(A1)
    V = np.zeros((X.shape[0], net.n_units)) if V0 is None else np.array(V0, dtype=float)

    def step(V, S):
        return S @ B1 + z if scalar_zero else V @ A1 + S @ B1 + z

    return _count_layers(net, X, u_star, step, V, tol=tol, max_depth=max_depth)


def _layers_scalar_sweep(net, x, u_star, ks, *, tol=TOL, max_depth=60_000):
    """Layers to ``tol`` at one state for K = k I, one k per row (vectorised)."""
    ks = np.asarray(ks, dtype=float)[:, None]
    X = np.repeat(np.atleast_2d(x), ks.shape[0], axis=0)
    Dt, zr = net.D.T, net.zeta(X)

    def step(V, S):
        return ks * V + (1.0 - ks) * (S @ Dt + zr)

    return _count_layers(net, X, u_star, step, np.zeros((ks.shape[0], net.n_units)),
                         tol=tol, max_depth=max_depth)


def _first_below(trace, level):
    """First index where ``trace`` is below ``level`` and stays there; None if never."""
    above = np.flatnonzero(~(trace < level))
    if above.size == 0:
        return 0
    if above[-1] == trace.size - 1:
        return None
    return int(above[-1] + 1)


def _local_rate(net, v_star, x, k):
    """Spectral radius of k I + (1-k) D S*, S* = the active units at the fixed point.

    This is the linear rate of the unrolled network near its fixed point: the
    asymptotic slope of the curves in Figure 1.
    """
    lo, hi = net.thresholds(np.atleast_2d(x))
    active = ((v_star > hi[0]) | (v_star < lo[0])).astype(float)
    p = net.n_units
    Mk = k * np.eye(p) + (1.0 - k) * net.D * active[None, :]
    return float(np.max(np.abs(np.linalg.eigvals(Mk))))


# --------------------------------------------------------------------------
# formatting
# --------------------------------------------------------------------------

def _g(v, digits=3):
    """A number for the report: integers as integers, floats with ``digits`` significant digits."""
    if v is None:
        return "n/a"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return f"{int(v):,}".replace(",", " ")
    v = float(v)
    if not np.isfinite(v):
        return "diverges" if v > 0 else "n/a"
    if v == 0:
        return "0"
    if 1e-3 <= abs(v) < 1e5:
        return f"{v:.{digits}g}"
    return f"{v:.{max(digits - 1, 1)}e}"


def _depth_cell(layers, reached, cap):
    return _g(int(layers)) if reached else f"> {_g(int(cap))}"


def _cell(c):
    # A bare "|" (as in |u - u*|) would end the table cell.
    return str(c).replace("|", "\\|")


def _table(header, rows):
    out = ["| " + " | ".join(_cell(h) for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _mat(M):
    return "[" + ", ".join("[" + ", ".join(f"{v:.5g}" for v in row) + "]" for row in np.atleast_2d(M)) + "]"


def _vec(x):
    return "[" + ", ".join(_g(float(v)) for v in np.ravel(x)) + "]"


def _floor(a, floor=1e-17):
    a = np.array(a, dtype=float)
    a[a < floor] = floor
    return a


# --------------------------------------------------------------------------
# figures (matplotlib, Agg canvas; no global pyplot state)
# --------------------------------------------------------------------------

def _new_figure(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    fig.savefig(path, format="png")


GAIN_COLOURS = {-0.9: "tab:blue", 0.0: "tab:orange", 0.2: "tab:green"}


def _figure_residuals(path, paper_traces, merged_traces, paper_depth, merged_depth):
    fig = _new_figure(11, 7.2)
    axs = fig.subplots(2, 2)
    cap = 1e6
    for row, (traces, depth, title) in enumerate((
            (paper_traces, paper_depth, "paper form (20 ReLUs, rows 0.1)"),
            (merged_traces, merged_depth, "merged, Jacobi scaling (10 dead-zone units)"))):
        for col, idx in enumerate((0, 1)):
            ax = axs[row, col]
            for k, tr in traces.items():
                # thin long traces to about 3000 points: the curves look the same, the PNG draws faster
                step = max(1, (tr[idx].size - 1) // 3000)
                y = np.minimum(_floor(tr[idx]), cap)[::step]
                diverged = not np.all(np.isfinite(tr[idx])) or tr[idx].max() > cap
                label = f"K = {k:g} I" + ("  (diverges; clipped at 1e6)" if diverged else "")
                ax.semilogy(np.arange(0, tr[idx].size, step), y, color=GAIN_COLOURS[k], lw=1.4, label=label)
            ax.set_xlim(0, depth)
            ax.set_ylim(1e-16, cap * 10)
            ax.grid(True, which="major", alpha=0.3)
            ax.set_xlabel("layer j")
            if idx == 0:
                ax.set_ylabel(r"$\|w[j] - D\sigma(w[j]) - \zeta\|_\infty$")
                ax.set_title(f"residual, {title}", fontsize=10)
            else:
                ax.set_ylabel(r"$\|u[j] - u^*\|_\infty$ (whole sequence)")
                ax.set_title(f"input error, {title}", fontsize=10)
                ax.axhline(TOL, color="grey", ls=":", lw=1)
                ax.text(depth * 0.99, TOL * 1.8, "1e-6", ha="right", va="bottom", fontsize=8, color="grey")
            ax.legend(fontsize=8, loc="lower left")
    fig.suptitle("Figure 1 (paper Fig. 3a): unrolled network at x = [-200, -200] from w[0] = all ones",
                 fontsize=11)
    _save(fig, path)


def _figure_closed_loop(path, cl_mpc, cl_net, cl_script):
    fig = _new_figure(10, 7.5)
    axs = fig.subplots(3, 1, sharex=True)
    k_x = np.arange(cl_mpc.x.shape[0])
    k_u = np.arange(cl_mpc.u.shape[0])
    series = (
        (cl_mpc, "exact MPC (paper's Q~ = 3/2)", dict(color="black", marker="o", ms=4, lw=1.2, ls="-")),
        (cl_net, f"paper network, J = {DEPTH}, K = 0, warm-started",
         dict(color="tab:red", marker="x", ms=5, lw=1.2, ls="--")),
        (cl_script, "exact MPC of the authors' script QP",
         dict(color="tab:blue", marker=".", ms=4, lw=1.0, ls=":")),
    )
    for cl, label, style in series:
        axs[0].plot(k_x, cl.x[:, 0], label=label, **style)
        axs[1].plot(k_x, cl.x[:, 1], label=label, **style)
        axs[2].step(k_u, cl.u[:, 0], where="post", label=label, **style)
    axs[0].set_ylabel("$x_1[k]$")
    axs[1].set_ylabel("$x_2[k]$")
    axs[2].set_ylabel("$u[k]$")
    axs[2].axhline(U_MAX, color="grey", lw=0.8, ls=":")
    axs[2].axhline(-U_MAX, color="grey", lw=0.8, ls=":")
    axs[2].set_xlabel("closed-loop step k")
    for ax in axs:
        ax.grid(True, alpha=0.3)
    axs[0].legend(fontsize=8, loc="lower right")
    fig.suptitle("Figure 2 (paper Fig. 2): closed loop from x0 = [-200, -200]", fontsize=11)
    _save(fig, path)


def _map_panel(fig, ax, g, Z, title, *, log=False, cmap="viridis", vmin=None, vmax=None, label=""):
    from matplotlib.colors import LogNorm

    if log:
        Zp = _floor(Z, 1e-16)
        norm = LogNorm(vmin=max(1e-16, vmin or Zp.min()), vmax=max(vmax or Zp.max(), 1e-15))
        im = ax.pcolormesh(g, g, Zp, shading="nearest", cmap=cmap, norm=norm)
    else:
        im = ax.pcolormesh(g, g, Z, shading="nearest", cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_title(title, fontsize=9.5)
    ax.set_xlabel("$x_1$")
    ax.set_ylabel("$x_2$")
    ax.set_aspect("equal")
    fig.colorbar(im, ax=ax, shrink=0.9, label=label)


def _figure_control_map(path, g, u_net, u_mpc, d_paper, d_merged, merged_depth):
    fig = _new_figure(11, 9.4)
    axs = fig.subplots(2, 2)
    _map_panel(fig, axs[0, 0], g, u_net, f"(b) first move u0 of the paper network (J = {DEPTH}, K = 0,\n"
               f"cold start; colours clipped at ±10, max |u0| = {_g(np.abs(u_net).max())})",
               cmap="coolwarm", vmin=-U_MAX, vmax=U_MAX, label="u0")
    _map_panel(fig, axs[0, 1], g, u_mpc, "(c) first move u0 of the exact MPC",
               cmap="coolwarm", vmin=-U_MAX, vmax=U_MAX, label="u0")
    top = max(d_paper.max(), 1e-15)
    _map_panel(fig, axs[1, 0], g, d_paper,
               f"|u0 network - u0 MPC|, paper network, J = {DEPTH}\n(max {_g(d_paper.max())})",
               log=True, cmap="magma", vmin=1e-16, vmax=top, label="|difference| (log)")
    _map_panel(fig, axs[1, 1], g, d_merged,
               f"|u0 network - u0 MPC|, merged + Jacobi, J = {merged_depth}\n(max {_g(d_merged.max())})",
               log=True, cmap="magma", vmin=1e-16, vmax=top, label="|difference| (log)")
    fig.suptitle("Figure 3 (paper Fig. 3b, 3c): control action over the state space", fontsize=11)
    _save(fig, path)


def _figure_warm_residuals(path, cl_net, u_err_own):
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig = _new_figure(11, 4.6)
    axs = fig.subplots(1, 2)
    steps = len(cl_net.residuals)
    cmap = colormaps["viridis"]
    norm = Normalize(0, steps - 1)
    for k, r in enumerate(cl_net.residuals):
        axs[0].semilogy(np.arange(r.size), _floor(r), color=cmap(norm(k)), lw=1.0)
    # symlog in j: the drop to 0 happens in the first layer, invisible on a linear axis
    axs[0].set_xscale("symlog", linthresh=10, linscale=0.6)
    axs[0].set_xlim(0, r.size - 1)
    axs[0].set_ylim(5e-18, 1e2)
    axs[0].set_xlabel("layer j within the step (linear up to 10, then logarithmic)")
    axs[0].set_ylabel(r"$\|w[j] - D\sigma(w[j]) - \zeta\|_\infty$")
    axs[0].set_title("(d) residual along each closed-loop step\n(curves on the bottom edge are exactly 0)",
                     fontsize=9.5)
    axs[0].grid(True, alpha=0.3)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=axs[0], label="closed-loop step k")
    first = np.array([r[0] for r in cl_net.residuals])
    last = np.array([r[-1] for r in cl_net.residuals])
    k = np.arange(steps)
    axs[1].semilogy(k, _floor(first), "o-", ms=4, label="residual, layer 0 (warm start)")
    axs[1].semilogy(k, _floor(last), "s-", ms=4, label=f"residual, layer {DEPTH}")
    axs[1].semilogy(k, _floor(u_err_own), "x--", ms=5, label="|u0 - u0*| at the network's state")
    axs[1].set_ylim(5e-18, 1e2)
    axs[1].set_xlabel("closed-loop step k")
    axs[1].set_title("per step (points on the bottom edge are exactly 0)", fontsize=9.5)
    axs[1].grid(True, alpha=0.3)
    axs[1].legend(fontsize=8, loc="center right", bbox_to_anchor=(1.0, 0.42))
    fig.suptitle(f"Figure 4 (paper Fig. 3d): warm-started residuals, paper network, J = {DEPTH}, K = 0",
                 fontsize=11)
    _save(fig, path)


def _figure_script(path, g, u_script, d_script, cl_mpc, cl_script, cl_script_net):
    fig = _new_figure(12, 4.4)
    axs = fig.subplots(1, 3)
    _map_panel(fig, axs[0], g, u_script, "u0 of the script's QP (exact)", cmap="coolwarm",
               vmin=-U_MAX, vmax=U_MAX, label="u0")
    _map_panel(fig, axs[1], g, d_script, f"|u0 script QP - u0 true MPC|\n(max {_g(d_script.max())})",
               cmap="magma", vmin=0, vmax=max(d_script.max(), 1e-12), label="|difference|")
    k = np.arange(cl_mpc.u.shape[0])
    axs[2].step(k, cl_mpc.u[:, 0], where="post", color="black", lw=1.2, label="true MPC")
    axs[2].step(k, cl_script.u[:, 0], where="post", color="tab:blue", lw=1.2, ls="--", label="script QP, exact")
    axs[2].step(k, cl_script_net.u[:, 0], where="post", color="tab:red", lw=1.0, ls=":",
                label=f"script QP, network J = {DEPTH}\n(on top of the dashed line)")
    axs[2].set_ylim(-11.5, 19)  # headroom for the legend above the bound u = 10
    axs[2].set_xlabel("closed-loop step k")
    axs[2].set_ylabel("u[k]")
    axs[2].set_title("closed loop from x0 = [-200, -200]", fontsize=9.5)
    axs[2].grid(True, alpha=0.3)
    axs[2].legend(fontsize=8, loc="upper right")
    fig.suptitle("Figure 5: the authors' script solves a different QP", fontsize=11)
    _save(fig, path)


def _figure_depth(path, depth_rows, state_names, cap):
    fig = _new_figure(11, 4.8)
    ax = fig.subplots(1, 1)
    nrow = len(depth_rows)
    width = 0.8 / len(state_names)
    colours = ("tab:blue", "tab:orange", "tab:grey")
    for si, name in enumerate(state_names):
        vals = np.array([r["layers"][si] for r in depth_rows], dtype=float)
        ok = np.array([r["reached"][si] for r in depth_rows])
        xpos = np.arange(nrow) + (si - (len(state_names) - 1) / 2) * width
        bars = ax.bar(xpos, vals, width, color=colours[si % 3], label=name)
        for b, v, good in zip(bars, vals, ok):
            ax.text(b.get_x() + b.get_width() / 2, v * 1.15, _g(int(v)) if good else f">{_g(int(cap))}",
                    ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_yscale("log")
    ax.set_ylim(1, cap * 30)
    ax.axhline(DEPTH, color="tab:red", ls=":", lw=1)
    ax.text(nrow - 0.5, DEPTH * 1.1, f"J = {DEPTH} (paper)", color="tab:red", ha="right", va="bottom", fontsize=8)
    ax.set_xticks(np.arange(nrow))
    ax.set_xticklabels([r["short"] for r in depth_rows], fontsize=8)
    ax.set_ylabel("layers to |u - u*|∞ < 1e-6 (cold start)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("Figure 6: how much merging, scaling and a synthesised gain shorten the network "
                 "(terminal cost P~)", fontsize=10)
    _save(fig, path)


# --------------------------------------------------------------------------
# certificates (optional modules written elsewhere)
# --------------------------------------------------------------------------

def _certificate_modules():
    """Return (LurieSystem, certify_rate, synthesize_gain or None), or None if unavailable."""
    try:
        from lurie_cert.certify import certify_rate
        from lurie_cert.lurie import LurieSystem
    except ImportError:
        return None
    try:
        from lurie_cert.synthesize import synthesize_gain
    except ImportError:
        synthesize_gain = None
    return LurieSystem, certify_rate, synthesize_gain


def _certify(mods, K, D):
    """Circle certificate of the error dynamics; a dict with what was obtained."""
    from lurie_cert.errors import NotCertifiable

    LurieSystem, certify_rate, _ = mods
    try:
        system = LurieSystem.from_network_error(K, D)
        cert = certify_rate(system, multiplier="circle")
    except NotCertifiable as exc:
        return {"certified": False, "rate": None, "lower_bound": None, "reason": exc.reason}
    except LurieCertError as exc:
        return {"certified": False, "rate": None, "lower_bound": None,
                "reason": f"{type(exc).__name__}: {exc}"}
    return {"certified": bool(cert.certified),
            "rate": None if cert.rate is None else float(cert.rate),
            "lower_bound": None if getattr(cert, "lower_bound", None) is None else float(cert.lower_bound),
            "reason": getattr(cert, "reason", "") or ""}


def _synthesize(mods, D):
    from lurie_cert.errors import NotCertifiable

    synthesize_gain = mods[2]
    if synthesize_gain is None:
        return None
    try:
        syn = synthesize_gain(D, structure="full")
    except NotCertifiable as exc:
        return {"certified": False, "rate": None, "lower_bound": None, "gain": None, "reason": exc.reason}
    except LurieCertError as exc:
        return {"certified": False, "rate": None, "lower_bound": None, "gain": None,
                "reason": f"{type(exc).__name__}: {exc}"}
    gain = getattr(syn, "gain", None)
    return {"certified": bool(syn.certified),
            "rate": None if syn.rate is None else float(syn.rate),
            "lower_bound": None if getattr(syn, "lower_bound", None) is None else float(syn.lower_bound),
            "gain": None if gain is None else np.array(gain, dtype=float),
            "reason": getattr(syn, "reason", "") or ""}


def _certified_depth_section(problem, *, synthesis=None, measured=None):
    """Markdown for the certified-depth section, or "" without :mod:`lurie_cert.bounds`.

    PLACE RESERVED FOR THE CERTIFIED-DEPTH SECTION (lead engineer,
    :mod:`lurie_cert.bounds`, docs/design-notes.md §5).  Returns "" when
    ``lurie_cert.bounds`` (or the certifier) is not importable, or when a
    bound cannot be computed, so the report never shows a depth it did not
    compute.  The version below is a minimal one: the a priori Banach bound
    of the circle certificate over the vertices of [-200, 200]^2, beside the
    depth measured on the sampled states.

    Parameters
    ----------
    problem : MPCProblem
    synthesis : dict, optional
        The synthesised gain already computed by :func:`run_report`
        (keys ``gain``, ``certified``).
    measured : dict, optional
        ``{"merged_jacobi": layers, "merged_jacobi_synth": layers}``: the
        worst sampled depth, for comparison.
    """
    try:
        from lurie_cert.bounds import apriori_depth, box_vertices
    except ImportError:
        return ""
    mods = _certificate_modules()
    if mods is None:
        return ""
    LurieSystem, certify_rate, _ = mods
    measured = measured or {}
    net = implicit_network(problem, formulation="merged", scaling="jacobi")
    p = net.n_units
    vertices = box_vertices(np.full(2, -BOX), np.full(2, BOX))
    cases = [("merged, Jacobi scaling, K = 0", "merged_jacobi", np.zeros((p, p)))]
    if synthesis is not None and synthesis.get("certified") and synthesis.get("gain") is not None:
        cases.append(("merged, Jacobi scaling, synthesised full K", "merged_jacobi_synth",
                      np.asarray(synthesis["gain"])))
    rows = []
    try:
        for label, key, K in cases:
            cert = certify_rate(LurieSystem.from_network_error(K, net.D), multiplier="circle")
            if not cert.certified or cert.lyapunov is None:
                continue
            b_seq = apriori_depth(net, K, np.asarray(cert.lyapunov), cert.rate, vertices, TOL, which="sequence")
            b_first = apriori_depth(net, K, np.asarray(cert.lyapunov), cert.rate, vertices, TOL, which="first")
            rows.append((label, _g(cert.rate, 4), _g(b_first.depth), _g(b_seq.depth),
                         _g(measured.get(key))))
    except LurieCertError:
        return ""
    if not rows:
        return ""
    text = ["## Certified depth (a priori bound)\n",
            "From the circle certificate (rate ρ, Lyapunov matrix P), the a priori Banach bound "
            "||w_J - v*||_P <= ρ^J ||T(0)||_P / (1 - ρ) over the vertices of [-200, 200]^2 "
            "(`lurie_cert.bounds.apriori_depth`), turned into a bound on |u - u*| < 1e-6. It holds for "
            "every state of the box; the measured column is the worst of the sampled states only.\n",
            _table(("network", "circle rate", "certified layers, first move", "certified layers, whole sequence",
                    "measured, worst sampled (whole sequence)"), rows) + "\n"]
    return "\n".join(text)


def _build_section(problem, summary, *, quick=False):
    """Markdown for ``lurie-cert build`` on the seed, with early exit and the polish measured."""
    from lurie_cert.build import build_network

    lo, hi = np.full(2, -BOX), np.full(2, BOX)
    res = build_network(problem, tol=TOL, box_lo=lo, box_hi=hi, check_samples=200 if quick else 2000)
    built, chosen = res.built, res.chosen
    fastest = min((r for r in res.candidates if r.get("certified")), key=lambda r: r["rate"])
    rng = np.random.default_rng(2024)
    X = rng.uniform(lo, hi, size=(2000 if quick else 20000, 2))
    exact = np.asarray(solve_exact(problem, X).u)[:, :1]
    U, rep = built.evaluate(X)
    err = np.abs(U - exact)[:, 0]
    U_full, _ = built.evaluate(X, early_exit=False)
    err_full = np.abs(U_full - exact)[:, 0]
    summary["build"] = {
        "depth": built.depth, "rate": built.rate, "lower_bound": chosen["lower_bound"],
        "scaling": built.net.scaling, "gain": chosen["gain"], "error_bound": built.error_bound,
        "fastest_rate": fastest["rate"], "fastest_depth": fastest["depth"],
        "layers_mean": float(rep.layers.mean()), "layers_max": int(rep.layers.max()),
        "polished": float(rep.polished.mean()),
        "max_error_early_exit": float(err.max()), "max_error_full_depth": float(err_full.max()),
        "samples": int(X.shape[0]),
    }
    rows = [
        ("row scaling and gain chosen by build (least measured work)", f"{built.net.scaling}, K = {chosen['gain']}"),
        ("its circle rate / vertex lower bound", f"{_g(built.rate, 4)} / {_g(chosen['lower_bound'], 4)}"),
        ("its certified depth over [-200, 200]^2 (first move, tol 1e-6)", _g(built.depth)),
        ("a priori error bound at that depth", _g(built.error_bound)),
        ("fastest certified candidate (rate, depth)", f"{fastest['scaling']}, K = {fastest['gain']}: "
                                                      f"{_g(fastest['rate'], 4)}, {fastest['depth']} layers"),
        (f"on {X.shape[0]} random states (measured): mean / max layers",
         f"{rep.layers.mean():.2f} / {rep.layers.max()}"),
        ("states certified exact by the verified polish (measured)", f"{100 * rep.polished.mean():.1f}%"),
        ("max |u0 - u0*| with early exit and polish (measured)", _g(err.max())),
        ("max |u0 - u0*| at full depth, no polish (measured)", _g(err_full.max())),
        ("states whose error exceeds their own certified bound", str(int(np.sum(err > rep.bound)))),
    ]
    return "\n".join([
        "## The certified network (`lurie-cert build`)\n",
        "`lurie-cert build examples/paper.toml --tol 1e-6 --state-box -200:200,-200:200 --out NET.npz` "
        "tries each candidate row scaling (Jacobi, minimum condition number centred arithmetically or "
        "geometrically) with each closed-form gain (0, the optimal scalar gain, the optimal full gain), "
        "certifies each in numpy, bounds its depth a priori over the box, measures the work it needs on "
        "sampled states with the verified polish (active set read off the units, equality-constrained "
        "QP solved, accepted only with its duality-gap certificate), keeps the cheapest, and checks it "
        "against the exact MPC before writing the file. `evaluate` on the file stops each state at the "
        "first certified polish or once its a posteriori bound ρ/(1-ρ)·c·||w_J - w_{J-1}||_P is below "
        "the tolerance, never past the certified depth.\n",
        _table(("quantity", "value"), rows) + "\n",
    ])


# --------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------

def _sample_states(side):
    g = np.linspace(-BOX, BOX, side)
    return np.array([[a, b] for b in g for a in g])


def _grid(side):
    g = np.linspace(-BOX, BOX, side)
    X = np.array([[a, b] for b in g for a in g])  # row-major over x2, so reshape(side, side)[i2, i1]
    return g, X


def _closed_loop_qp(qp, x0, steps):
    """Exact MPC of an arbitrary QP applied to the paper's plant."""
    from lurie_cert.simulate import ClosedLoop

    x = np.asarray(x0, dtype=float)
    xs, us = [x], []
    for _ in range(steps):
        u = np.asarray(solve_exact(qp, x[None, :], raise_infeasible=True).u)[0, :1]
        x = A_PAPER @ x + B_PAPER @ u
        xs.append(x)
        us.append(u)
    return ClosedLoop(np.array(xs), np.array(us))


def run_report(out_dir, *, quick=False):
    """Run the paper's example end to end and write the report with its figures.

    Parameters
    ----------
    out_dir : path
        Directory for ``paper_example.md``; the figures go to
        ``out_dir/figures/paper_*.png``.  Both are created if missing.
    quick : bool
        Smaller grids and samples (for tests); the measurements at the named
        states are the same.

    Returns
    -------
    dict
        The JSON summary of ``lurie-cert example paper``: the key
        measurements, ``"certified"`` (True only when the merged network's
        circle certificate was obtained, or when no certifier is installed,
        which ``"certificates_available"`` says), the file names, and
        ``"text"``: a human summary.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a directory")
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    grid_side = 11 if quick else 41
    sample_side = 5 if quick else 9
    slow_cap = 40_000 if quick else 100_000
    summary = {"quick": bool(quick)}

    problem = paper_problem()
    qp = condense(problem)
    paper_net = paper_network(problem)
    nets = {
        "merged_0.1": implicit_network(problem, formulation="merged", scaling=np.full(10, PAPER_ROW_SCALE)),
        "merged_none": implicit_network(problem, formulation="merged", scaling="none"),
        "merged_jacobi": implicit_network(problem, formulation="merged", scaling="jacobi"),
        "merged_auto": implicit_network(problem, formulation="merged", scaling="auto"),
    }
    jac = nets["merged_jacobi"]
    X2 = np.array([X0, X_OTHER])
    u2 = np.asarray(solve_exact(problem, X2, raise_infeasible=True).u)

    # ---------------------------------------------------------------- §2
    # The obstruction: D of the paper form has unit eigenvalues, one per
    # pair of rows (u_i <= 10, u_i >= -10) whose sum v = e_a + e_b has G'v = 0.
    n_unit = unit_eigenvalue_count(paper_net.D)
    pairs = [(a, b) for a, b, _ in jac.units if b >= 0]
    pair_check = 0.0
    pos = {int(r): i for i, (r, _, _) in enumerate(paper_net.units)}
    for a, b in pairs:
        v = np.zeros(paper_net.n_units)
        v[pos[a]] = v[pos[b]] = 1.0
        pair_check = max(pair_check, float(np.abs(paper_net.D @ v - v).max()))
    from lurie_cert import network as _network

    obstruction = getattr(_network, "obstruction", None)  # the core's own wording, when available
    obs = obstruction(paper_net) if obstruction is not None else None
    obstruction_reason = obs.reason if obs is not None else None
    summary["paper_obstruction"] = obstruction_reason
    ev_paper = np.linalg.eigvalsh(paper_net.D)
    ev_rest = ev_paper[np.abs(ev_paper - 1) > 1e-9]
    summary["paper_D_unit_eigenvalues"] = n_unit
    summary["paper_D_units"] = paper_net.n_units

    # ---------------------------------------------------------------- Fig 1
    fig1_paper_depth = 30_000
    fig1_merged_depth = 200
    u0_star = u2[:1]
    paper_traces = _scalar_gain_traces(paper_net, X0, u0_star, GAINS, depth=fig1_paper_depth,
                                       V0=np.ones(paper_net.n_units))
    merged_traces = _scalar_gain_traces(jac, X0, u0_star, GAINS, depth=fig1_merged_depth,
                                        V0=np.ones(jac.n_units))
    v_star_paper = fixed_point(paper_net, X0[None, :])[0][0]
    v_star_jac = fixed_point(jac, X0[None, :])[0][0]
    fig1 = {}
    for name, traces, net, vs in (("paper", paper_traces, paper_net, v_star_paper),
                                  ("merged_jacobi", merged_traces, jac, v_star_jac)):
        fig1[name] = {}
        for k, (res, err) in traces.items():
            fig1[name][k] = {
                "final_residual": float(res[-1]),
                "layers_residual_1e-9": _first_below(res, 1e-9),
                "layers_error_1e-6": _first_below(err, TOL),
                "diverges": bool(not np.isfinite(res[-1]) or res[-1] > 1e6),
                "local_rate": _local_rate(net, vs, X0, k),
            }
    _figure_residuals(fig_dir / FIGURES["residuals"], paper_traces, merged_traces,
                      fig1_paper_depth, fig1_merged_depth)
    fastest = min(GAINS, key=lambda k: (fig1["paper"][k]["layers_residual_1e-9"] or np.inf))
    summary["residual_layers_to_1e-9_paper"] = {f"{k:g}": fig1["paper"][k]["layers_residual_1e-9"] for k in GAINS}
    summary["fastest_gain_of_three_paper"] = fastest

    # scalar-gain sweep at x0 (cold start): is -0.9 the best K = k I?
    ks = np.array([-0.995, -0.99, -0.98, -0.95, -0.9, -0.8, -0.7, -0.5, -0.3, 0.0, 0.2, 0.4])
    sweep_layers, sweep_ok = _layers_scalar_sweep(paper_net, X0, u0_star, ks, max_depth=slow_cap)
    best_i = int(np.argmin(np.where(sweep_ok, sweep_layers, np.iinfo(int).max)))
    summary["best_scalar_gain_paper"] = {"k": float(ks[best_i]), "layers": int(sweep_layers[best_i])}

    # ---------------------------------------------------------------- J = 1000 cold
    cold = {}
    for J in (DEPTH, 10_000):
        r = unroll(paper_net, X2, depth=J, gain=0.0)
        cold[J] = np.abs(np.asarray(r.u)[:, 0] - u2[:, 0])
    summary["paper_cold_J1000_error"] = float(cold[DEPTH][0])
    summary["paper_cold_J10000_error"] = float(cold[10_000][0])

    # ---------------------------------------------------------------- Fig 2 and 4
    cl_mpc = simulate_mpc(problem, X0, STEPS)
    cl_net = simulate_network(problem, paper_net, X0, STEPS, depth=DEPTH, gain=0.0, warm_start=True)
    sqp = script_qp()
    cl_script = _closed_loop_qp(sqp, X0, STEPS)
    script_net = paper_network(sqp)
    cl_script_net = simulate_network(problem, script_net, X0, STEPS, depth=DEPTH, gain=0.0, warm_start=True)
    # the network's input against the exact MPC at the network's own states
    u_own = np.asarray(solve_exact(problem, cl_net.x[:-1], raise_infeasible=True).u)[:, 0]
    u_err_own = np.abs(cl_net.u[:, 0] - u_own)
    # the exact implicit network (lem:imp_NN) along the MPC closed loop
    Xcl = cl_mpc.x[:-1]
    Vcl, ucl, _ = fixed_point(paper_net, Xcl)
    lo, hi = paper_net.thresholds(Xcl)
    u_implicit = paper_net.output(Xcl, paper_net.activation(Vcl, lo, hi))
    exact_net_err = float(np.abs(u_implicit - ucl).max())
    exact_net_res = float(np.abs(paper_net.residual(Xcl, Vcl)).max())
    last_res = np.array([r[-1] for r in cl_net.residuals])
    zero_steps = np.flatnonzero(last_res == 0.0)
    zero_from = None
    if zero_steps.size and np.all(last_res[zero_steps[0]:] == 0.0):
        zero_from = int(zero_steps[0])
    cl = {
        "max_u_difference": float(np.abs(cl_net.u - cl_mpc.u).max()),
        "max_x_difference": float(np.abs(cl_net.x - cl_mpc.x).max()),
        "u0_difference_step0": float(abs(cl_net.u[0, 0] - cl_mpc.u[0, 0])),
        "max_u_error_at_own_states": float(u_err_own.max()),
        "zero_residual_from_step": zero_from,
        "exact_network_u_error": exact_net_err,
        "exact_network_residual": exact_net_res,
        "final_state_mpc": cl_mpc.x[-1].tolist(),
        "final_state_network": cl_net.x[-1].tolist(),
    }
    # The unrolled network's output is not clipped: an unconverged network
    # can ask for more than the bound |u| <= 10 allows.
    sat_mpc = int(np.sum(np.abs(cl_mpc.u[:, 0]) >= U_MAX - 1e-9))
    sat_net = int(np.sum(np.abs(cl_net.u[:, 0]) >= U_MAX - 1e-6))
    cl["max_abs_u_network"] = float(np.abs(cl_net.u).max())
    cl["steps_violating_bound_network"] = int(np.sum(np.abs(cl_net.u[:, 0]) > U_MAX + 1e-9))
    cl["converged_mpc"] = bool(np.abs(cl_mpc.x[-1]).max() < 1e-3)
    cl["converged_network"] = bool(np.abs(cl_net.x[-1]).max() < 1e-3)
    cl["max_u_error_own_after_zero"] = (float(u_err_own[zero_from:].max()) if zero_from is not None else None)
    summary["closed_loop"] = cl
    _figure_closed_loop(fig_dir / FIGURES["closed_loop"], cl_mpc, cl_net, cl_script)
    _figure_warm_residuals(fig_dir / FIGURES["warm_residuals"], cl_net, u_err_own)

    # ---------------------------------------------------------------- Fig 3
    g, Xg = _grid(grid_side)
    u_mpc_g = np.asarray(solve_exact(problem, Xg, raise_infeasible=True).u)
    u_net_g = np.asarray(unroll(paper_net, Xg, depth=DEPTH, gain=0.0).u)
    merged_map_depth = 60
    u_jac_g = np.asarray(unroll(jac, Xg, depth=merged_map_depth, gain=0.0).u)
    shape = (grid_side, grid_side)
    d_paper_g = np.abs(u_net_g[:, 0] - u_mpc_g[:, 0])
    d_jac_g = np.abs(u_jac_g[:, 0] - u_mpc_g[:, 0])
    _figure_control_map(fig_dir / FIGURES["control_map"], g, u_net_g[:, 0].reshape(shape),
                        u_mpc_g[:, 0].reshape(shape), d_paper_g.reshape(shape), d_jac_g.reshape(shape),
                        merged_map_depth)
    summary["control_map"] = {
        "grid": [grid_side, grid_side],
        "max_difference_paper_J1000": float(d_paper_g.max()),
        "max_abs_u0_paper_J1000": float(np.abs(u_net_g[:, 0]).max()),
        "share_violating_bound_paper_J1000": float(np.mean(np.abs(u_net_g[:, 0]) > U_MAX + 1e-9)),
        "share_above_1e-6_paper_J1000": float(np.mean(d_paper_g >= TOL)),
        f"max_difference_merged_jacobi_J{merged_map_depth}": float(d_jac_g.max()),
    }

    # ---------------------------------------------------------------- script QP
    variants = {
        "script": sqp,
        "linear_term_only": script_qp(linear_term="script", state_weight="paper"),
        "state_weight_only": script_qp(linear_term="full", state_weight="script"),
    }
    d_var = {}
    u_script_g = None
    for name, vqp in variants.items():
        us = np.asarray(solve_exact(vqp, Xg, raise_infeasible=True).u)[:, 0]
        if name == "script":
            u_script_g = us
        d_var[name] = np.abs(us - u_mpc_g[:, 0])
    true_again = script_qp(linear_term="full", state_weight="paper")
    true_check = float(max(np.abs(np.asarray(true_again.H) - np.asarray(qp.H)).max(),
                           np.abs(np.asarray(true_again.F) - np.asarray(qp.F)).max()))
    q_script_eigs = np.linalg.eigvalsh(Q_SCRIPT)
    script = {
        "max_difference": float(d_var["script"].max()),
        "mean_difference": float(d_var["script"].mean()),
        "share_differing_1e-6": float(np.mean(d_var["script"] >= TOL)),
        "max_difference_linear_term_only": float(d_var["linear_term_only"].max()),
        "max_difference_state_weight_only": float(d_var["state_weight_only"].max()),
        "closed_loop_max_u_difference": float(np.abs(cl_script.u - cl_mpc.u).max()),
        "closed_loop_max_x_difference": float(np.abs(cl_script.x - cl_mpc.x).max()),
        "script_network_vs_script_mpc_max_u": float(np.abs(cl_script_net.u - cl_script.u).max()),
        "script_network_vs_true_mpc_max_u": float(np.abs(cl_script_net.u - cl_mpc.u).max()),
        "Q_script_eigenvalues": q_script_eigs.tolist(),
        "H_difference": float(np.abs(np.asarray(sqp.H) - np.asarray(qp.H)).max()),
        "F_difference": float(np.abs(np.asarray(sqp.F) - np.asarray(qp.F)).max()),
    }
    summary["script_qp_max_difference"] = script["max_difference"]
    summary["script_qp"] = script
    _figure_script(fig_dir / FIGURES["script_qp"], g, u_script_g.reshape(shape),
                   d_var["script"].reshape(shape), cl_mpc, cl_script, cl_script_net)

    # ---------------------------------------------------------------- certificates
    mods = _certificate_modules()
    certs = None
    synth = None
    if mods is not None:
        certs = {"paper": {k: _certify(mods, k, paper_net.D) for k in GAINS}}
        for name in ("merged_none", "merged_0.1", "merged_jacobi", "merged_auto"):
            certs[name] = _certify(mods, 0.0, nets[name].D)
        synth = _synthesize(mods, jac.D)

    # ---------------------------------------------------------------- depth to 1e-6
    Xs = _sample_states(sample_side)
    us_s = np.asarray(solve_exact(problem, Xs, raise_infeasible=True).u)
    Xall = np.vstack([X2, Xs])
    uall = np.vstack([u2, us_s])
    specs = [
        ("paper_0.1", "paper form (20 ReLUs), rows 0.1, K = 0", "paper 0.1\nK=0", paper_net, 0.0, slow_cap),
        ("merged_0.1", "merged, rows 0.1, K = 0", "merged 0.1\nK=0", nets["merged_0.1"], 0.0, slow_cap),
        ("merged_none", "merged, no scaling (rows g = I), K = 0", "merged none\nK=0", nets["merged_none"], 0.0, 20_000),
        ("merged_jacobi", "merged, Jacobi scaling, K = 0", "merged Jacobi\nK=0", jac, 0.0, 20_000),
        ("merged_auto", "merged, auto scaling, K = 0", "merged auto\nK=0", nets["merged_auto"], 0.0, 20_000),
    ]
    if synth is not None and synth["gain"] is not None:
        specs.append(("merged_jacobi_synth", "merged, Jacobi scaling, synthesised full K",
                      "merged Jacobi\nsynth. K", jac, synth["gain"], 20_000))
    # the optimal gain K* = I - 2(2I - D)^-1 on the geometrically centred
    # minimum-condition scaling (lurie_cert.spectral): what `build` uses
    from lurie_cert.spectral import optimal_gain

    net_geo = implicit_network(problem, formulation="merged", scaling="auto", centring="geometric")
    specs.append(("merged_auto_optimal", "merged, auto scaling (geometric centring), optimal K*",
                  "merged auto\noptimal K*", net_geo, optimal_gain(net_geo.D)[0], 20_000))
    depth_rows = []
    for key, label, short, net, gain, cap in specs:
        lay, ok = layers_to_tolerance(net, Xall, uall, gain=gain, max_depth=cap)
        worst = int(np.argmax(np.where(ok[2:], lay[2:], np.iinfo(int).max)))
        depth_rows.append({
            "key": key, "label": label, "short": short, "cap": cap,
            "layers": [int(lay[0]), int(lay[1]), int(lay[2:].max())],
            "reached": [bool(ok[0]), bool(ok[1]), bool(ok[2:].all())],
            "worst_state": Xs[int(np.argmax(lay[2:]))].tolist() if ok[2:].all() else Xs[worst].tolist(),
        })
    state_names = ("x = [-200, -200]", "x = [50, -20]", f"worst of {len(Xs)} sampled states")
    _figure_depth(fig_dir / FIGURES["depth"], depth_rows, state_names, slow_cap)
    summary["depth_to_1e-6"] = {
        r["key"]: {"x=[-200,-200]": r["layers"][0] if r["reached"][0] else None,
                   "x=[50,-20]": r["layers"][1] if r["reached"][1] else None,
                   "worst_sample": r["layers"][2] if r["reached"][2] else None}
        for r in depth_rows
    }
    # the same two states with the DARE terminal cost (what docs/design-notes.md §4 used)
    dare = paper_problem(terminal="dare")
    u2_dare = np.asarray(solve_exact(dare, X2, raise_infeasible=True).u)
    dare_rows = []
    for key, net_d in (("paper_0.1", paper_network(dare)),
                       ("merged_0.1", implicit_network(dare, formulation="merged", scaling=np.full(10, 0.1))),
                       ("merged_jacobi", implicit_network(dare, formulation="merged", scaling="jacobi"))):
        lay, ok = layers_to_tolerance(net_d, X2, u2_dare, max_depth=slow_cap)
        dare_rows.append((key, lay, ok))
    summary["depth_to_1e-6_dare"] = {k: {"x=[-200,-200]": int(l[0]) if o[0] else None,
                                         "x=[50,-20]": int(l[1]) if o[1] else None}
                                     for k, l, o in dare_rows}

    # ---------------------------------------------------------------- certified?
    if certs is None:
        certified = False
        cert_note = ("certificates not available in this build (lurie_cert.certify / lurie_cert.lurie "
                     "not importable); nothing is certified")
    else:
        certified = bool(certs["merged_jacobi"]["certified"])
        cert_note = ("merged + Jacobi network certified by the circle criterion"
                     if certified else "the merged + Jacobi network was NOT certified: "
                     + certs["merged_jacobi"]["reason"])
    summary["certificates_available"] = certs is not None
    summary["certified"] = certified
    if certs is not None:
        summary["rates"] = {
            "paper": {f"{k:g}": certs["paper"][k]["rate"] for k in GAINS},
            **{f"{name}_K0": {"rate": certs[name]["rate"], "lower_bound": certs[name]["lower_bound"]}
               for name in ("merged_none", "merged_0.1", "merged_jacobi", "merged_auto")},
        }
        if synth is not None:
            summary["rates"]["merged_jacobi_synthesised"] = {"rate": synth["rate"],
                                                             "lower_bound": synth["lower_bound"]}

    # ---------------------------------------------------------------- markdown
    ctx = dict(
        problem=problem, qp=qp, paper_net=paper_net, nets=nets, n_unit=n_unit, pairs=pairs,
        pair_check=pair_check, ev_rest=ev_rest, fig1=fig1, fastest=fastest, ks=ks,
        sweep_layers=sweep_layers, sweep_ok=sweep_ok, best_i=best_i, cold=cold, u2=u2, cl=cl,
        cl_mpc=cl_mpc, cl_net=cl_net, sat_mpc=sat_mpc, sat_net=sat_net, u_err_own=u_err_own,
        control=summary["control_map"], merged_map_depth=merged_map_depth, script=script,
        true_check=true_check, certs=certs, synth=synth, depth_rows=depth_rows, dare_rows=dare_rows,
        n_samples=len(Xs), obstruction_reason=obstruction_reason, slow_cap=slow_cap, certified=certified,
        cert_note=cert_note,
        fig1_paper_depth=fig1_paper_depth, grid_side=grid_side, quick=quick,
    )
    measured = {r["key"]: (r["layers"][2] if r["reached"][2] else None) for r in depth_rows}
    md = (_markdown(ctx) + "\n" + _certified_depth_section(problem, synthesis=synth, measured=measured)
          + "\n" + _build_section(problem, summary, quick=quick))
    md_path = out_dir / "paper_example.md"
    md_path.write_text(md)
    summary["report"] = str(md_path)
    summary["figures"] = [str(fig_dir / f) for f in FIGURES.values()]
    summary["runtime_s"] = round(time.perf_counter() - t_start, 2)
    summary["text"] = _text_summary(ctx, md_path)
    b = summary.get("build")
    if b:
        summary["text"] += (f"\n  certified network (build, tol 1e-6 over [-200, 200]^2): {b['scaling']} "
                            f"scaling, K = {b['gain']}, rate {b['rate']:.4f} (lower bound "
                            f"{b['lower_bound']:.4f}), certified depth {b['depth']}; measured on "
                            f"{b['samples']} states: {b['layers_mean']:.2f} layers on average, "
                            f"{100 * b['polished']:.1f}% polished exactly, max error "
                            f"{b['max_error_early_exit']:.2g}")
    return summary


def _text_summary(c, md_path):
    d = {r["key"]: r for r in c["depth_rows"]}
    lines = [
        f"paper example: report written to {md_path}",
        f"  paper-form D: {c['n_unit']} of {c['paper_net'].n_units} eigenvalues equal to 1 "
        f"(no certificate can exist for any K)",
        f"  paper network, J = {DEPTH}, K = 0, cold start at x0: |u0 - u0*| = {_g(c['cold'][DEPTH][0])} "
        f"({_g(c['cold'][10_000][0])} after 10 000 layers)",
        "  layers to |u - u*| < 1e-6 at x0: "
        + ", ".join(f"{r['key']} {_depth_cell(r['layers'][0], r['reached'][0], r['cap'])}"
                    for r in c["depth_rows"]),
        f"  authors' script QP: first move differs from the true MPC by up to {_g(c['script']['max_difference'])}"
        f" on the grid",
        f"  {c['cert_note']}",
    ]
    if c["certs"] is not None and c["certs"]["merged_jacobi"]["rate"] is not None:
        lines.append(f"  merged + Jacobi, K = 0: circle rate {_g(c['certs']['merged_jacobi']['rate'], 4)}")
    if "merged_jacobi_synth" in d and c["synth"] is not None:
        lines.append(f"  merged + Jacobi, synthesised full K: circle rate {_g(c['synth']['rate'], 4)}, "
                     f"{_g(d['merged_jacobi_synth']['layers'][0])} layers at x0")
    return "\n".join(lines)


def _markdown(c):
    f1p, f1m = c["fig1"]["paper"], c["fig1"]["merged_jacobi"]
    cl, script, control = c["cl"], c["script"], c["control"]
    P = c["problem"].P
    fig = {k: f"figures/{v}" for k, v in FIGURES.items()}
    depth = {r["key"]: r for r in c["depth_rows"]}
    md = []
    add = md.append
    add("# The paper's numerical example, remade and measured\n")
    add("*Generated by `reports/paper_example.py` (equivalently `lurie-cert example paper`), which calls "
        "`lurie_cert.paper_example.run_report`. Every number below is computed by that script; do not "
        "edit this file by hand.*"
        + (" **Quick mode: reduced grids and samples.**" if c["quick"] else "") + "\n")
    add("Drummond, Baldivieso-Monasterios & Valmorbida (L4DC 2024), section *Numerical Example*: "
        "x[k+1] = [[4/3, -2/3], [1, 0]] x[k] + [0, 1]' u[k], N = 10, -10 <= u <= 10, "
        "Q~ = [[1, -2/3], [-2/3, 3/2]], R~ = 1, terminal cost P~ = " + _mat(P) + " as printed "
        "(it is not the DARE solution for Q~, R~; all results use P~ unless marked DARE). "
        "`K` is always the unrolling gain of w[j+1] = K w[j] + (I - K)(D σ(w[j]) + ζ), not a state feedback. "
        "Errors are ∞-norms; u is the whole input sequence unless u0 (first move) is written.\n")

    # ------------------------------------------------------------- verdict
    add("## Verdict on the paper's claims\n")
    ok_res = all(f1p[k]["final_residual"] < 1e-9 for k in GAINS)
    rows = [
        ("The unrolled network converges to the implicit one for K = -0.9I, 0, 0.2I (Fig. 3a)",
         "holds" if ok_res else "does not hold",
         "residual after " + _g(c["fig1_paper_depth"]) + " layers: "
         + ", ".join(f"K = {k:g}: {_g(f1p[k]['final_residual'])}" for k in GAINS)),
        ("K = -0.9I gives the fastest convergence",
         ("holds among the three gains" if c["fastest"] == -0.9 else "does not hold")
         + "; only for the paper's 20-ReLU form",
         "layers to residual < 1e-9: " + ", ".join(f"K = {k:g}: {_g(f1p[k]['layers_residual_1e-9'])}" for k in GAINS)
         + "; on the merged + Jacobi network K = -0.9I "
         + ("diverges" if f1m[-0.9]["diverges"] else f"needs {_g(f1m[-0.9]['layers_error_1e-6'])} layers")),
        (f"J = {DEPTH} layers suffice (Figs. 2, 3b-c)",
         "does not hold" if c["cold"][DEPTH][0] >= TOL else "holds",
         f"cold start at x0: |u0 - u0*| = {_g(c['cold'][DEPTH][0])} after {DEPTH} layers, "
         f"{_g(c['cold'][10_000][0])} after 10 000; max over the grid {_g(control['max_difference_paper_J1000'])}"),
        ("MPC and network closed loops are equivalent (Fig. 2)",
         "does not hold" if cl["max_u_difference"] >= 1e-3 else "holds",
         f"max |u_net - u_MPC| = {_g(cl['max_u_difference'])}, max |x_net - x_MPC| = {_g(cl['max_x_difference'])}"),
        ("The network captures the input constraints (Fig. 2 caption)",
         "holds only for the implicit network" if cl["steps_violating_bound_network"] or
         control["share_violating_bound_paper_J1000"] else "holds",
         f"unrolled, J = {DEPTH}: |u| reaches {_g(cl['max_abs_u_network'])} in the closed loop "
         f"({cl['steps_violating_bound_network']} steps above 10) and {_g(control['max_abs_u0_paper_J1000'])} "
         f"on the grid ({_g(100 * control['share_violating_bound_paper_J1000'], 3)}% of states above 10)"),
        ("The implicit network (lem:imp_NN) is exactly the MPC",
         "holds" if cl["exact_network_u_error"] < 1e-8 else "does not hold",
         f"along the MPC closed loop: max |u_implicit - u_QP| = {_g(cl['exact_network_u_error'])}, "
         f"fixed-point residual {_g(cl['exact_network_residual'])}"),
        ("Warm-started residuals are zero for k > 7 (Fig. 3d)",
         "holds" if cl["zero_residual_from_step"] is not None and cl["zero_residual_from_step"] <= 8
         else "does not hold",
         "the residual after the last layer is exactly 0 from step k = "
         + _g(cl["zero_residual_from_step"]) + " on"),
        ("The error dynamics can be certified by LMIs (section 4)",
         "does not hold for the paper's network",
         f"D has {c['n_unit']} eigenvalues equal to 1; no circle or Zames-Falb certificate exists for any K"),
        ("The simulation uses the paper's QP",
         "does not hold for the public script",
         f"the script's QP moves u0 by up to {_g(script['max_difference'])} on the grid "
         f"({_g(100 * script['share_differing_1e-6'], 3)}% of grid states differ by more than 1e-6)"),
    ]
    add(_table(("claim", "verdict", "measurement"), rows) + "\n")

    # ------------------------------------------------------------- obstruction
    pn = c["paper_net"]
    lab = c["qp"].labels
    a, b = c["pairs"][0]
    add("## The paper's network: 10 of 20 eigenvalues of D equal 1\n")
    add(f"The paper's network has one ReLU per QP row, {pn.n_units} units for {c['qp'].nu} inputs. "
        f"D = I - G H^-1 G' has **{c['n_unit']} eigenvalues equal to 1** (to 1e-9). The others lie in "
        f"[{_g(c['ev_rest'].min(), 5)}, {_g(c['ev_rest'].max(), 5)}]. Each unit eigenvalue "
        f"comes from a pair of rows that are the two sides of one bound, for example '{lab[a]}' and "
        f"'{lab[b]}': with v = e_a + e_b we have G'v = 0, so D v = v (checked for all {len(c['pairs'])} pairs, "
        f"worst |Dv - v| = {_g(c['pair_check'])}). With φ~ the identity, which is in the slope class, "
        "e = v is a fixed error for every K, so no certificate over the slope class can exist "
        "(DESIGN-NOTES §2). The iteration does converge in every run measured below: at a fixed point the "
        "two sides of a bound are never active together, so the direction v is not excited near it. "
        "But no certificate can say so in advance.\n")

    # ------------------------------------------------------------- figure 1
    add("## Figure 1: residuals of the unrolled network (paper Fig. 3a)\n")
    add(f"![residuals]({fig['residuals']})\n")
    add("At x = [-200, -200], from w[0] = all ones (the paper's w[0] = [1, 1]' can only mean all ones), "
        "for K = -0.9I, 0, 0.2I. Top: the paper's network (rows scaled by 0.1, as the paper's G). Bottom: "
        "the merged network with Jacobi scaling, for comparison (its units are scaled differently, so "
        "compare the input errors on the right, which do not depend on the scaling).\n")
    rows = []
    for k in GAINS:
        p, m = f1p[k], f1m[k]
        rows.append((f"{k:g} I", _g(p["final_residual"]), _g(p["layers_residual_1e-9"]), _g(p["layers_error_1e-6"]),
                     _g(p["local_rate"], 6),
                     "diverges" if m["diverges"] else _g(m["layers_error_1e-6"]), _g(m["local_rate"], 4)))
    add(_table(("K", f"paper: residual after {_g(c['fig1_paper_depth'])}", "paper: layers to residual < 1e-9",
                "paper: layers to error < 1e-6", "paper: local rate at the fixed point",
                "merged+Jacobi: layers to error < 1e-6", "merged+Jacobi: local rate"), rows) + "\n")
    add("The *local rate* is the spectral radius of K + (I - K) D S*, with S* the units active at the "
        "fixed point: the slope of the curves near convergence. For the paper's network the active "
        "eigenvalues of D are close to 1, so over-relaxation (K = kI with k < 0) helps and K = -0.9I is "
        "the fastest of the three. Over a sweep of K = kI (cold start at x0, layers to error < 1e-6):\n")
    add(_table(("k", *[_g(float(k)) for k in c["ks"]]),
               [("layers", *[_depth_cell(l, o, c["slow_cap"]) for l, o in zip(c["sweep_layers"], c["sweep_ok"])])])
        + "\n")
    kb, lb = float(c["ks"][c["best_i"]]), int(c["sweep_layers"][c["best_i"]])
    if c["best_i"] == 0:
        best_txt = (f"The count keeps falling as k approaches -1: the fastest k tried is the most negative one, "
                    f"k = {_g(kb)} ({_g(lb)} layers), so K = -0.9I is the best of the paper's three gains but "
                    "not the best scalar gain. ")
    else:
        best_txt = f"The best of these is k = {_g(kb)} ({_g(lb)} layers). "
    add(best_txt +
        "On the merged + Jacobi network, whose D has eigenvalues of both signs, K = -0.9I "
        + ("**diverges**" if f1m[-0.9]["diverges"] else "is slower") + ": the paper's best gain is a "
        "property of its scaling, not of the problem.\n")

    # ------------------------------------------------------------- J = 1000
    add(f"## Is J = {DEPTH} from a cold start converged?\n")
    add(_table(("state", "u0*", f"|u0 - u0*| after {DEPTH} layers", "after 10 000 layers"),
               [(_vec(x), _g(c["u2"][i, 0]), _g(c["cold"][DEPTH][i]), _g(c["cold"][10_000][i]))
                for i, x in enumerate((X0, X_OTHER))]) + "\n")
    add(f"No: the paper's network with K = 0 from y = 0 is still {_g(c['cold'][DEPTH][0])} away in the first "
        f"move at x0 after {DEPTH} layers, and over a {c['grid_side']}x{c['grid_side']} grid of [-200, 200]^2 "
        f"the first move is off by up to {_g(control['max_difference_paper_J1000'])} "
        f"({_g(100 * control['share_above_1e-6_paper_J1000'], 3)}% of grid states are off by more than 1e-6).\n")

    # ------------------------------------------------------------- figure 2
    add("## Figure 2: closed loop from x0 = [-200, -200] (paper Fig. 2)\n")
    add(f"![closed loop]({fig['closed_loop']})\n")
    add(f"Exact MPC against the paper's network with J = {DEPTH}, K = 0, started from y = 0 at k = 0 and "
        f"warm-started from the previous step's last iterate afterwards, as in the authors' script; "
        f"{STEPS} steps. The dotted line is the exact MPC of the script's QP (Figure 5).\n")
    add(_table(("measurement", "value"), [
        ("|u0_net - u0_MPC| at k = 0", _g(cl["u0_difference_step0"])),
        ("max over k of |u_net[k] - u_MPC[k]|", _g(cl["max_u_difference"])),
        ("max over k of |x_net[k] - x_MPC[k]|", _g(cl["max_x_difference"])),
        ("max over k of |u_net - u*| at the network's own states", _g(cl["max_u_error_at_own_states"])),
        ("steps at or beyond the bound (|u| >= 10): MPC / network", f"{c['sat_mpc']} / {c['sat_net']}"),
        ("max |u_net[k]| (the bound is 10)", _g(cl["max_abs_u_network"])),
        ("x[25]: MPC / network", f"{_vec(cl['final_state_mpc'])} / {_vec(cl['final_state_network'])}"),
        ("exact implicit network along the MPC loop: max |u - u_QP|", _g(cl["exact_network_u_error"])),
    ]) + "\n")
    both = {(True, True): "Both closed loops reach the origin (|x[25]| < 1e-3)",
            (True, False): "The MPC loop reaches the origin but the network loop does not",
            (False, True): "The network loop reaches the origin but the MPC loop does not",
            (False, False): "Neither loop reaches the origin within 25 steps"}[
        (cl["converged_mpc"], cl["converged_network"])]
    add(f"{both}, but they are not the same trajectory: the network is not converged in the first steps "
        f"(its input error at its own state is up to {_g(cl['max_u_error_at_own_states'])}), that moves the "
        f"state, and the input differs by up to {_g(cl['max_u_difference'])}. The unrolled network's output "
        f"is not clipped, so it can ask for more than the bound: |u| = {_g(cl['max_abs_u_network'])} at "
        f"worst. The *implicit* network itself is exact: solved at its fixed point it reproduces the QP "
        f"solution to {_g(cl['exact_network_u_error'])} at every state of the MPC loop.\n")

    # ------------------------------------------------------------- figure 3
    add("## Figure 3: control action over the state space (paper Figs. 3b, 3c)\n")
    add(f"![control map]({fig['control_map']})\n")
    add(f"First move u0 on a {c['grid_side']}x{c['grid_side']} grid of [-200, 200]^2 (the paper does not "
        f"print its range; x0 = [-200, -200] suggests this box). Top: the paper's network (J = {DEPTH}, "
        f"K = 0, cold start) and the exact MPC. Bottom: their difference, and the same difference for the "
        f"merged + Jacobi network with only J = {c['merged_map_depth']} layers "
        f"(max {_g(control['max_difference_merged_jacobi_J' + str(c['merged_map_depth'])])}). The two top "
        f"maps look alike, which is why the paper's figures look equivalent; the bottom left shows the "
        f"difference reaching {_g(control['max_difference_paper_J1000'])}.\n")

    # ------------------------------------------------------------- figure 4
    add("## Figure 4: warm-started residuals along the trajectory (paper Fig. 3d)\n")
    add(f"![warm-started residuals]({fig['warm_residuals']})\n")
    first = np.array([r[0] for r in c["cl_net"].residuals])
    last = np.array([r[-1] for r in c["cl_net"].residuals])
    zf = cl["zero_residual_from_step"]
    before = last[:zf] if zf else last
    add("The residual after the last layer of each step is "
        + (f"exactly 0 from step k = {zf} on" if zf is not None else "never exactly 0 for good")
        + f" (the paper says zero for k > 7); before that it is up to {_g(before.max())}. "
        "Exact zeros appear once no unit is active at the fixed point (no constraint active in the QP): "
        "one layer with K = 0 then gives w = ζ exactly, and the residual is 0 in floating point. "
        f"The warm start does not make the first layer accurate: the residual at layer 0 of each step is "
        f"up to {_g(first.max())}, because the state moves between steps. At the network's own states the "
        f"input error reaches {_g(cl['max_u_error_at_own_states'])}"
        + (f", and {_g(cl['max_u_error_own_after_zero'])} from step {zf} on" if zf is not None else "")
        + ".\n")

    # ------------------------------------------------------------- script
    add("## The authors' public script solves a different QP\n")
    add(f"![script QP]({fig['script_qp']})\n")
    qe = script["Q_script_eigenvalues"]
    add("Two differences (DESIGN-NOTES §1), built here with `QP.from_arrays(H, F_script, G, S_u, w, m=1)`:\n")
    add("1. the linear term is [A'Q~B, 0, ..., 0]' (in our convention F has B'Q~A in its first row and zeros "
        "below), which keeps only the cross term of the first predicted state instead of the full "
        f"condensed F = Γ'Q̄Φ (|F_script - F| up to {_g(script['F_difference'])});\n"
        f"2. Q~ has 3/22 in place of 3/2. That Q~ is indefinite (eigenvalues {_g(qe[0], 4)} and "
        f"{_g(qe[1], 4)}), although H stays positive definite (|H_script - H| up to {_g(script['H_difference'])}). "
        "We assume the script condenses H with its own Q~ and the printed P~.\n")
    add("Then K = 0, J = 1000 from y = 0, warm-started over 25 steps from x0 = [-200, -200]. "
        "Measured against the true MPC:\n")
    add(_table(("measurement", "value"), [
        (f"max |u0 script - u0 true| on the {c['grid_side']}x{c['grid_side']} grid", _g(script["max_difference"])),
        ("mean |u0 script - u0 true| on the grid", _g(script["mean_difference"])),
        ("share of grid states differing by more than 1e-6", f"{_g(100 * script['share_differing_1e-6'], 3)}%"),
        ("variant with only the truncated linear term (paper's Q~): max |Δu0|",
         _g(script["max_difference_linear_term_only"])),
        ("variant with only Q~ = 3/22 (full F): max |Δu0|", _g(script["max_difference_state_weight_only"])),
        ("closed loop: max |u_script - u_true|", _g(script["closed_loop_max_u_difference"])),
        ("closed loop: max |x_script - x_true|", _g(script["closed_loop_max_x_difference"])),
        ("closed loop: script network vs script MPC, max |u|", _g(script["script_network_vs_script_mpc_max_u"])),
        ("closed loop: script network vs true MPC, max |u|", _g(script["script_network_vs_true_mpc_max_u"])),
        ("check: the builder with full F and Q~ = 3/2 gives the true QP, max |difference|", _g(c["true_check"])),
    ]) + "\n")
    add("Any agreement between MPC and network in the script is agreement between two solvers of the "
        "same, different, QP; it says nothing about the MPC the paper defines.\n")

    # ------------------------------------------------------------- depth
    add("## How much merging and scaling shorten the network\n")
    add(f"![depth]({fig['depth']})\n")
    add(f"Layers needed from a cold start (w = 0) until |u - u*|∞ < 1e-6 holds for the whole input "
        f"sequence, with the paper's P~. The worst case is over a {int(np.sqrt(c['n_samples']))}x"
        f"{int(np.sqrt(c['n_samples']))} grid of states in [-200, 200]^2 (a sample, not a bound). "
        "'> n' means not reached within n layers.\n")
    rows = []
    for r in c["depth_rows"]:
        rows.append((r["label"], *[_depth_cell(l, o, r["cap"]) for l, o in zip(r["layers"], r["reached"])],
                     _vec(r["worst_state"])))
    add(_table(("network", "x = [-200, -200]", "x = [50, -20]", f"worst of {c['n_samples']} sampled",
                "worst sampled state"), rows) + "\n")
    if "merged_jacobi_synth" not in depth:
        add("The merged network with a synthesised full K is not measured: `lurie_cert.synthesize` is not "
            "available in this build (or found no gain).\n")
    dare = {k: (l, o) for k, l, o in c["dare_rows"]}
    add("With the DARE terminal cost instead of P~ (the setting of DESIGN-NOTES §4, which quotes "
        "15 278 / 43 / 23 layers at x = [-200, -200]): "
        + "; ".join(f"{k}: {_depth_cell(l[0], o[0], c['slow_cap'])} at [-200, -200], "
                    f"{_depth_cell(l[1], o[1], c['slow_cap'])} at [50, -20]" for k, (l, o) in dare.items())
        + " (the synthesised gain is not recomputed for the DARE cost).\n")
    p01 = depth["paper_0.1"]
    jj = depth["merged_jacobi"]
    if p01["reached"][0] and jj["reached"][0]:
        m01, au = depth["merged_0.1"], depth["merged_auto"]
        txt = (f"Merging the two sides of each bound and scaling the rows so that diag(g H^-1 g') = 1 shortens "
               f"the network from {_g(p01['layers'][0])} to {_g(jj['layers'][0])} layers at x0, a factor "
               f"{_g(p01['layers'][0] / max(jj['layers'][0], 1), 3)}. Merging alone, at the paper's row "
               f"scaling 0.1, needs {_g(m01['layers'][0])} layers: the scaling is most of the speed. ")
        if au["reached"][0] and au["layers"][0] > jj["layers"][0]:
            txt += (f"'auto' scaling ({_g(au['layers'][0])} layers at x0) is slower than Jacobi here although "
                    "its K = 0 circle rate is smaller: it minimises the condition number of the unit Gram "
                    "matrix, which bounds the worst case over the slope class, not the depth at a given state.")
        add(txt + "\n")

    # ------------------------------------------------------------- certificates
    add("## Certificates\n")
    certs, synth = c["certs"], c["synth"]
    if certs is None:
        add("Certificates not available in this build (`lurie_cert.certify` or `lurie_cert.lurie` is not "
            "importable). The summary reports `certified: true` by convention.\n")
    else:
        rows = []
        for k in GAINS:
            ce = certs["paper"][k]
            rows.append(("paper (20 ReLUs, rows 0.1)", f"{k:g} I", _g(ce["certified"]), _g(ce["rate"], 4),
                         _g(ce["lower_bound"], 4), ce["reason"] if not ce["certified"] else ""))
        names = {"merged_none": "merged, rows g = I", "merged_0.1": "merged, rows 0.1",
                 "merged_jacobi": "merged, Jacobi scaling", "merged_auto": "merged, auto scaling"}
        for name, label in names.items():
            ce = certs[name]
            rows.append((label, "0", _g(ce["certified"]), _g(ce["rate"], 5), _g(ce["lower_bound"], 5),
                         "" if ce["certified"] else ce["reason"]))
        if synth is not None:
            rows.append(("merged, Jacobi scaling", "synthesised full K", _g(synth["certified"]),
                         _g(synth["rate"], 4), _g(synth["lower_bound"], 4),
                         "" if synth["certified"] else synth["reason"]))
        add(_table(("network", "K", "certified", "circle rate", "vertex lower bound", "reason"), rows) + "\n")
        add("A rate equal to its lower bound (within the bisection tolerance 1e-4) is tight over the "
            "whole slope class. The paper's network cannot be certified for any K: its D has "
            f"{c['n_unit']} eigenvalues equal to 1 because each constraint u_i <= 10 and its partner "
            "u_i >= -10 are the two sides of one bound.\n")
        if c["obstruction_reason"]:
            add(f"The toolbox's diagnosis (`lurie_cert.network.obstruction`): *{c['obstruction_reason']}*.\n")
        if synth is None:
            add("Gain synthesis (`lurie_cert.synthesize`) is not available in this build.\n")
        add(f"Status: {c['cert_note']}.\n")
    return "\n".join(md)
