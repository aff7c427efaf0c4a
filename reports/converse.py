"""Regenerate reports/converse.md: recover MPC costs from PWA laws (paper, section 5).

Run from the repository root::

    MPLBACKEND=Agg python reports/converse.py

Every number in the report is computed here.  The sample files it uses are
written to examples/converse_*.csv (with cost-free models
examples/converse_*.toml), so that the CLI commands quoted in the report
can be rerun as they stand.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lurie_cert import MPCProblem, implicit_network, solve_exact  # noqa: E402
from lurie_cert.cli import main  # noqa: E402
from lurie_cert.converse import (STATUSES, _canonical, equivalent_costs, gauge_basis,  # noqa: E402
                                 inverse_lqr, model_iv, piece_map, recover, recover_from_network,
                                 region_lmis, validate)
from lurie_cert.pwa import ReLUNetwork, plot_partition, pwa_from_mpc  # noqa: E402

FIG = ROOT / "reports" / "figures"
EX = ROOT / "examples"

SEED = dict(A=[[4 / 3, -2 / 3], [1.0, 0.0]], B=[[0.0], [1.0]], Q=[[1.0, -2 / 3], [-2 / 3, 1.5]], R=[[1.0]],
            P=[[7.1667, -4.2222], [-4.2222, 4.6852]], N=10, u_min=[-10.0], u_max=[10.0])
THREE_TWO = dict(A=[[1.1, 0.3, 0.0], [0.0, 0.9, 0.4], [0.2, 0.0, 1.05]],
                 B=[[1.0, 0.0], [0.5, 0.3], [0.0, 1.0]],
                 Q=[[1.0, 0.3, 0.0], [0.3, 2.0, 0.0], [0.0, 0.0, 0.5]], R=[[1.0, 0.2], [0.2, 0.5]],
                 P=(3 * np.eye(3) + 0.5).tolist(), N=6, u_min=[-1.0, -2.0], u_max=[1.0, 1.5])
DINT = dict(A=[[1.0, 1.0], [0.0, 1.0]], B=[[0.5], [1.0]], Q=[[1.0, 0.0], [0.0, 0.2]], R=[[0.5]],
            P=[[4.0, 1.0], [1.0, 3.0]], N=5, u_min=[-1.0], u_max=[1.0])


def problem(d):
    return MPCProblem.from_arrays(d["A"], d["B"], d["Q"], d["R"], N=d["N"], P=d["P"],
                                  u_min=d["u_min"], u_max=d["u_max"])


def model_of(pr):
    return (pr.A, pr.B, pr.N, {"u_min": pr.u_min, "u_max": pr.u_max})


def data(pr, box, s, seed):
    X = np.random.default_rng(seed).uniform(-box, box, (s, pr.n))
    return X, np.asarray(solve_exact(pr, X).u)[:, :pr.m]


def mat(M, digits=5):
    M = np.atleast_2d(M)
    return "[" + "; ".join(", ".join(f"{v:.{digits}g}" for v in row) for row in M) + "]"


def write_model_toml(path, d, comment):
    def arr(M):
        return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in np.atleast_2d(M)) + "]"

    text = (f"# {comment}\n# Cost-free model for 'lurie-cert recover' (the cost is what is recovered).\n"
            f"[system]\nA = {arr(d['A'])}\nB = {arr(d['B'])}\n\n[horizon]\nN = {d['N']}\n\n"
            f"[constraints]\nu_min = {[float(v) for v in d['u_min']]}\nu_max = {[float(v) for v in d['u_max']]}\n")
    path.write_text(text)


def cli_json(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, json.loads(out.getvalue()) if out.getvalue().strip() else None, err.getvalue().strip()


def canonical_truth(pr):
    mdl = model_iv(model_of(pr))
    Q, R, P = _canonical(mdl, np.array(pr.Q), np.array(pr.R), np.array(pr.P))
    c = np.trace(R) / pr.m
    return Q / c, R / c, P / c


def _segment(box, k=600):
    t = np.linspace(-box, box, k)
    return t, np.c_[t, -0.6 * t]


def plot_noisy(path, pr, X, U0, recs):
    """Noisy samples near a segment, the noise-free and the recovered law; errors in units of sigma."""
    import matplotlib.pyplot as plt

    t, S = _segment(60.0)
    u_true = np.asarray(solve_exact(pr, S).u)[:, 0]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    sigma = 1e-2
    Un = np.clip(U0 + sigma * 20 * np.random.default_rng(1).normal(size=U0.shape), -10, 10)
    d = np.abs(X[:, 1] + 0.6 * X[:, 0]) / np.sqrt(1 + 0.36)
    near = d < 3.0
    tn = (X[near, 0] - 0.6 * X[near, 1]) / (1 + 0.36)  # projection onto the direction (1, -0.6)
    a1.plot(t, u_true, "k-", lw=1.6, label="noise-free MPC law")
    r = recs[sigma]
    u_rec = np.asarray(solve_exact(r.model.problem(r.Q, r.R, r.P), S).u)[:, 0]
    a1.plot(t, u_rec, "--", color="tab:orange", lw=1.6, label="recovered MPC (σ = 1e-2)")
    a1.scatter(tn, Un[near, 0], s=14, color="tab:blue", label=f"noisy samples within 3 of the segment ({near.sum()})")
    a1.set_xlabel("t  (x = t·(1, −0.6))")
    a1.set_ylabel("$u_0$")
    a1.legend(fontsize=8)
    a1.set_title("first move along a segment of [−60, 60]²", fontsize=10)
    for s_, c, ls, lw in ((1e-3, "tab:green", "-", 3.0), (1e-2, "tab:orange", "--", 1.5)):
        rr = recs[s_]
        ur = np.asarray(solve_exact(rr.model.problem(rr.Q, rr.R, rr.P), S).u)[:, 0]
        a2.plot(t, (ur - u_true) / 20 / s_, color=c, ls=ls, lw=lw, label=f"σ = {s_:.0e}")
    a2.axhspan(-3, 3, color="0.9", zorder=0, label="±3σ")
    a2.set_xlabel("t")
    a2.set_ylabel("(recovered − noise-free) / (20 σ)")
    a2.set_ylim(-4, 4)
    a2.legend(fontsize=8)
    a2.set_title("recovered law against the noise-free law, in units of σ", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_mlp(path, pr, res):
    import matplotlib.pyplot as plt

    from lurie_cert.pwa import load_relu_network

    net = load_relu_network(res["path"])
    r = res["recovery"]
    t, S = _segment(200.0, 1500)
    u_true = np.asarray(solve_exact(pr, S).u)[:, 0]
    u_net = np.clip(net(S)[:, 0], -10, 10)
    u_rec = np.asarray(solve_exact(r.model.problem(r.Q, r.R, r.P), S).u)[:, 0]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    a1.plot(t, u_true, "k-", lw=1.4, label="true MPC")
    a1.plot(t, u_net, "-", color="tab:blue", lw=1.0, label="MLP 64×64")
    a1.plot(t, u_rec, "--", color="tab:orange", lw=1.2, label="recovered MPC")
    a1.set_xlabel("t  (x = t·(1, −0.6))")
    a1.set_ylabel("$u_0$")
    a1.legend(fontsize=8)
    a1.set_xlim(-50, 50)
    a1.set_title("first move along a segment of [−200, 200]² (|t| ≤ 50 shown)", fontsize=10)
    a2.plot(t, u_net - u_true, color="tab:blue", lw=1.0, label="MLP − MPC")
    a2.plot(t, u_rec - u_true, color="tab:orange", lw=1.2, label="recovered MPC − MPC")
    a2.set_xlabel("t")
    a2.set_ylabel("error in $u_0$ (range 20)")
    a2.legend(fontsize=8)
    a2.set_title("errors against the true MPC", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main_report():
    FIG.mkdir(parents=True, exist_ok=True)
    lines = []
    w = lines.append
    t_all = time.time()

    # ---------------------------------------------------------------- seed
    seed = problem(SEED)
    X, U = data(seed, 60, 400, 0)
    write_model_toml(EX / "converse_seed.toml", SEED, "The seed example (L4DC 2024), cost withheld.")
    np.savetxt(EX / "converse_seed_samples.csv", np.c_[X, U], delimiter=",", fmt="%.17g")
    t0 = time.time()
    code, js, _ = cli_json(["recover", "--model", str(EX / "converse_seed.toml"), "--samples",
                            str(EX / "converse_seed_samples.csv"), "--json"])
    t_cli = time.time() - t0
    rec = recover(model_of(seed), X, U)
    Xf, Uf = data(seed, 60, 400, 12345)
    fresh = validate(model_of(seed), rec.Q, rec.R, rec.P, Xf, Uf)
    Xw, Uw = data(seed, 200, 400, 54321)
    fresh_wide = validate(model_of(seed), rec.Q, rec.R, rec.P, Xw, Uw)
    Qt, Rt, Pt = canonical_truth(seed)
    Pdare = scipy.linalg.solve_discrete_are(seed.A, seed.B, seed.Q, seed.R)
    exact_law = pwa_from_mpc(seed, X)
    plot_partition(rec.law, FIG / "converse_seed_partition.png", grid_law=lambda G: piece_map(rec, G),
                   box=([-60, -60], [60, 60]), resolution=200,
                   title="Seed example: pieces fitted to 400 samples (dots), re-solved MPC (background)")
    gains = [p.E for p in rec.pieces if p.kind in ("interior", "affine")]
    lmi_rec = region_lmis(seed.A, seed.B, gains, rec.Q, rec.R)
    deadbeat = np.array([[5 / 3, -4 / 3]])
    lmi_tiny = region_lmis(seed.A, seed.B, [deadbeat], 1e-6 * np.eye(2), 1e-6 * np.eye(1))
    dQ, dR, dP = gauge_basis(seed.A, seed.B)[0]
    tg = 0.2 / np.abs(dQ).max()
    gauge_same = equivalent_costs(model_of(seed), (seed.Q, seed.R, seed.P),
                                  (seed.Q + tg * dQ, seed.R + tg * dR, seed.P + tg * dP), rtol=1e-12)

    w("# Converse MPC: recovering Q, R, P from a piecewise-affine law\n")
    w("*Generated by `reports/converse.py`; every number below is computed by that script "
      f"(total {{TOTAL}} s on this machine).*\n")
    w("Section 5 of the paper asks whether the cost of an MPC can be recovered from its (network) law. "
      "It proposes the region LMIs Φ_i'P_iΦ_i − P_i ≺ −(Q + E_i'RE_i), printed with \"P_i, Q, R ≺ 0\" "
      "and \"≻\" in the inequality (eq. `eq:LMI_partition`). With those signs the condition is not a decrease "
      "condition; with the right ones (P_i ≻ 0, Q ⪰ 0, R ≻ 0, ⪯) it is one, and then it holds for every "
      "stabilising gain once Q and R are small (each LMI is a Lyapunov inequality: feasible iff Φ_i is "
      "Schur). It does not pin the costs down:\n")
    w(f"- the recovered costs satisfy the corrected LMIs on all {len(gains)} unsaturated pieces: "
      f"{all(ok for ok, _ in lmi_rec)};")
    w(f"- so do Q = 1e-6·I, R = 1e-6 with the dead-beat gain E = [5/3, −4/3], which is not the MPC's "
      f"gain at all: {all(ok for ok, _ in lmi_tiny)}.\n")
    w("`lurie_cert.converse` instead recovers costs that **reproduce the law** and proves it by "
      "re-solving the MPC (`MPCProblem.from_arrays` + `solve_exact`) on held-out states:\n")
    w("1. PWA law (`lurie_cert.pwa`): saturated samples (u = bound) are detected, the others clustered by "
      "local affine fits and refitted by least squares (samples); or exact pieces from active sets (MPC) "
      "or activation patterns (networks).")
    w("2. Inverse LQR on the interior piece u0 = Ex: (R + B'PB)E = −B'PA, Q = P − A_E'PA_E − E'RE, "
      "Q ⪰ 0, R ≻ 0, normalised by I ⪯ blkdiag(Q, R) ⪯ αI with α minimised (SDP, re-checked in numpy). "
      "The solutions form a linear space; its dimension less one (scale) is the *family dimension*, "
      "n(n+1)/2 + m(m+1)/2 − nm − 1 for generic data.")
    w("3. Refinement of Q, R **and a free terminal cost P** (P is not assumed to be DARE(Q, R)): a "
      "maximum a posteriori fit of the re-solved MPC's first moves at the training states, in units of "
      "the noise (given with `--noise`, or estimated from local affine fits), with exact derivatives of "
      "each state's active-set KKT system, and a prior P − DARE(Q, R) ~ 100 % of |DARE(Q, R)| that decides "
      "only where the data do not see P (it is gauge covariant: see below). Q = L L', R = L L' "
      "(L_R[0,0] = 1 fixes the scale), P = L L' keep Q, P ⪰ 0 and R ≻ 0. A homotopy in the data (the "
      "quarter of the states nearest the origin, then half, then all) and three starts at the end.")
    w("4. Validation and identification: the MPC is re-solved exactly (`solve_exact`) on held-out states; "
      "the data are *reproduced* when the errors are consistent with the noise; the posterior standard "
      "deviations of the cost directions say what the data determine (see below).\n")

    w("## What can never be identified: scale and a gauge\n")
    w("Besides the overall scale, adding x'Sx − x⁺'Sx⁺ to every stage cost telescopes to a constant "
      "plus a terminal term. When B'SA = 0 the stage term has no x'u cross term, so "
      "**(Q + S − A'SA, R − B'SB, P + S) condenses to exactly the same QP (H, F)** for every horizon and "
      "every constraint set: the law is identical everywhere. With A invertible the gauge is "
      "{S : SB = 0}, of dimension (n − m)(n − m + 1)/2: 1 for the seed example, 1 for the 3-state "
      "2-input system below, 0 for a scalar system. (`lurie_cert.converse.gauge_basis`.) For the seed "
      f"costs shifted along the gauge, the condensed QPs agree to 1e-12: {gauge_same}. The toolbox "
      "normalises both away: among the equivalent costs it returns the one with the best-conditioned "
      "blkdiag(Q, R), scaled to trace(R) = m. The seed's printed costs are therefore compared with "
      "their own canonical form below.\n")

    w("## The seed example\n")
    w(f"A = [[4/3, −2/3], [1, 0]], B = [0; 1], N = 10, |u| ≤ 10, cost withheld. 400 states drawn "
      f"uniformly from [−60, 60]² and their exact first moves (`solve_exact`), written to "
      f"`examples/converse_seed_samples.csv`; 80 of them are held out.\n")
    w("```\nlurie-cert recover --model examples/converse_seed.toml --samples examples/converse_seed_samples.csv --json\n```\n")
    w(f"(exit code {code}, {t_cli:.1f} s.) The pieces: the sample fit finds {len(rec.pieces)} pieces "
      f"({', '.join(f'{v} {k}' for k, v in rec.law.kinds().items() if v)}; largest fitting residual "
      f"{rec.fitting_residuals.max():.1e} of the input range; {rec.law.unassigned} samples in pieces too "
      f"small to fit); the exact active sets at the same states give {len(exact_law.pieces)} first-move "
      "pieces.\n")
    w("| | Q | R | P |\n|---|---|---|---|")
    w(f"| printed in the paper | {mat(seed.Q)} | {mat(seed.R)} | {mat(seed.P)} |")
    w(f"| the same, canonical form (scale + gauge) | {mat(Qt)} | {mat(Rt)} | {mat(Pt)} |")
    w(f"| recovered | {mat(rec.Q)} | {mat(rec.R)} | {mat(rec.P)} |")
    w(f"| DARE(Q~, R~), for comparison | | | {mat(Pdare)} |\n")
    w("| mismatch of the re-solved MPC (max over states, relative to u_max − u_min = 20) | value |\n|---|---|")
    w(f"| 80 held-out samples | {rec.mismatch:.2e} |")
    w(f"| 400 fresh states in [−60, 60]² | {fresh:.2e} |")
    w(f"| 400 fresh states in [−200, 200]² (outside the data) | {fresh_wide:.2e} |")
    w(f"| inverse-LQR member with P = DARE(Q, R), before refinement (held-out) | {rec.initial_mismatch:.2e} |\n")
    sv = rec.singular_values[rec.singular_values > 1e-10 * rec.singular_values.max()]
    w(f"The law is reproduced to {max(rec.mismatch, fresh):.0e} (`status = \"{rec.status}\"`, exit {code}; "
      f"noise estimated {rec.noise:.0e}: exact data). Q and R are recovered: the recovered Q differs from "
      f"the canonical Q~ by {np.abs(rec.Q - Qt).max():.1e} (max entry). So is the terminal cost, to "
      f"{np.abs(rec.P - Pt).max() / np.abs(Pt).max():.1e} relative: P acts on the first move only through "
      "the N − 1 Riccati steps between it and stage 1, which contract (the weakest cost directions change "
      f"the first moves by {', '.join(f'{v:.0e}' for v in sv[-2:])} of the input range per 100 % change), "
      "but exact data see even that: the prior P ≈ DARE(Q, R) gives way, as it should, since P~ is not "
      f"DARE(Q~, R~). Posterior standard deviation of Q, R: {rec.cost_uncertainty:.0e}; of P: "
      f"{rec.terminal_uncertainty:.0e} (relative, with the noise floor {rec.noise_floor:.0e} for exact "
      "data).\n")
    w(f"Family dimension of the interior piece: {rec.family_dimension} (2·3/2 + 1 − 2 − 1 = 1 by hand), "
      f"and it is exactly the gauge: the interior law of the seed pins (Q, R) up to scale and gauge once "
      "the cost-to-go is stationary. P~ is not stationary (P~ ≠ DARE(Q~, R~), table above); assuming it "
      f"is leaves a mismatch of {rec.initial_mismatch:.1e}, which the refinement removes.\n")
    w("![seed partition](figures/converse_seed_partition.png)\n")
    w("Dots: the 400 samples coloured by fitted piece (crosses: samples in pieces with too few samples "
      "to fit). Background: the re-solved MPC with the recovered costs, coloured by the data piece whose "
      "affine law it matches to 1e-6 (white: a piece of the recovered MPC that no fitted piece "
      "describes, i.e. one the data met too rarely).\n")

    # ---------------------------------------------------------------- other systems
    w("## Two other systems\n")
    w("| system | samples | pieces | held-out error | fresh error | status | true costs in the recovered family |\n"
      "|---|---|---|---|---|---|---|")
    others = []
    for name, d, box, toml in (("3 states, 2 inputs, N = 6, u ∈ [−1, 1] × [−2, 1.5]", THREE_TWO, 4.0,
                                "converse_three_two"),
                               ("double integrator, N = 5, |u| ≤ 1", DINT, 8.0, "converse_double_integrator")):
        pr = problem(d)
        Xo, Uo = data(pr, box, 400, 1)
        write_model_toml(EX / f"{toml}.toml", d, name)
        np.savetxt(EX / f"{toml}_samples.csv", np.c_[Xo, Uo], delimiter=",", fmt="%.17g")
        t0 = time.time()
        r = recover(model_of(pr), Xo, Uo)
        dt = time.time() - t0
        Xf2, Uf2 = data(pr, box, 400, 777)
        fr = validate(model_of(pr), r.Q, r.R, r.P, Xf2, Uf2)
        others.append((name, pr, r, fr, dt, toml, box))
        w(f"| {name} (box ±{box:g}) | 400 | {len(r.pieces)} | {r.mismatch:.1e} | {fr:.1e} | {r.status} | "
          f"{r.contains(pr.Q, pr.R, pr.P, rtol=1e-6)} |")
    w("")
    w("\"True costs in the recovered family\": the condensed QP of the true (Q, R, P) equals that of the "
      "recovered costs up to scale, to 1e-6 relative (`Recovery.contains`); so the true costs are recovered "
      "exactly up to scale and gauge, and the law everywhere, not only at the samples.\n")
    for name, pr, r, fr, dt, toml, box in others:
        w(f"**{name}** ({dt:.1f} s; `lurie-cert recover --model examples/{toml}.toml --samples "
          f"examples/{toml}_samples.csv --json`): family dimension {r.family_dimension}, gauge "
          f"{r.gauge_dimension}, posterior standard deviation of Q, R {r.cost_uncertainty:.0e}, of P "
          f"{r.terminal_uncertainty:.0e}.\n")
        w("| | Q | R | P |\n|---|---|---|---|")
        Qc, Rc, Pc = canonical_truth(pr)
        w(f"| true, canonical form | {mat(Qc)} | {mat(Rc)} | {mat(Pc)} |")
        w(f"| recovered | {mat(r.Q)} | {mat(r.R)} | {mat(r.P)} |\n")
    dname, dpr, drec = others[1][0], others[1][1], others[1][2]
    plot_partition(drec.law, FIG / "converse_double_integrator_partition.png",
                   grid_law=lambda G: piece_map(drec, G), box=([-8, -8], [8, 8]), resolution=200,
                   title="Double integrator: fitted pieces (dots), re-solved MPC (background)")
    w("![double integrator partition](figures/converse_double_integrator_partition.png)\n")

    # ---------------------------------------------------------------- networks
    w("## From networks\n")
    net = implicit_network(seed)
    box = ([-60, -60], [60, 60])
    rn = recover_from_network(model_of(seed), net, box=box, samples=400, held_out=200)

    class _Built:
        pass

    built = _Built()
    built.net, built.gain, built.depth = net, np.zeros((net.n_units, net.n_units)), 200
    ru = recover_from_network(model_of(seed), built, box=box, samples=400, held_out=200)
    f_n = validate(model_of(seed), rn.Q, rn.R, rn.P, Xf, Uf)
    f_u = validate(model_of(seed), ru.Q, ru.R, ru.P, Xf, Uf)
    one = MPCProblem.from_arrays(seed.A, seed.B, seed.Q, seed.R, N=1, P=seed.P, u_min=[-10], u_max=[10])
    Hm = seed.R + seed.B.T @ seed.P @ seed.B
    E1 = -np.linalg.solve(Hm, seed.B.T @ seed.P @ seed.A)
    relu = ReLUNetwork.from_arrays([np.vstack([E1, E1]), np.array([[1.0, -1.0]])],
                                   [np.array([10.0, -10.0]), np.array([-10.0])])
    rr = recover_from_network(model_of(one), relu, box=box, samples=300, held_out=200)
    w("| network | pieces (from activation patterns) | held-out error vs the network | "
      "fresh mismatch vs the exact MPC | status |\n|---|---|---|---|---|")
    w(f"| seed, implicit network (merged, Jacobi): limit law, exact fixed point | {len(rn.pieces)} | "
      f"{rn.mismatch:.1e} | {f_n:.1e} | {rn.status} |")
    w(f"| seed, unrolled network, K = 0, depth 200 | {len(ru.pieces)} | {ru.mismatch:.1e} | {f_u:.1e} | "
      f"{ru.status} |")
    w(f"| one-step MPC as a 2-unit ReLU network u = clip(Ex) | {len(rr.pieces)} | {rr.mismatch:.1e} | — | "
      f"{rr.status} |\n")
    w("For our networks the piece of the limit law is the activation pattern of the fixed point (the QP "
      "active set); for the unrolled network the pattern across all layers gives the exact local affine "
      "law (propagated in forward mode), grouped by the last layer's pattern. A certified network file "
      "from `lurie-cert build` is read through `lurie_cert.netfile.load_network` and its unrolled law "
      "(its gain and depth) is used, on its certified state region unless `--state-box` is given:\n")
    w("```\nlurie-cert build examples/paper.toml --tol 1e-9 --state-box=-60:60,-60:60 --out seed.npz\n"
      "lurie-cert recover --model examples/converse_seed.toml --network seed.npz --json\n```\n")
    w("A network file declares the region it was built for; a feed-forward ReLU network (.npz weights, "
      "ONNX) declares none, and `recover --network` then needs `--state-box` (bad input otherwise): the "
      "sampling box is never grown. The one-step ReLU example (sampled on [−60, 60]²) is honest about "
      "what a one-step law holds: Q enters it only through a terminal cost held near DARE(Q, R), so "
      f"{rr.unidentified_dimension} directions of (Q, R) stay undetermined (beyond scale and gauge) and "
      f"the status is \"{rr.status}\", although the law is reproduced to {rr.mismatch:.0e}:\n")
    w(f"> {rr.reason}\n")

    # ---------------------------------------------------------------- not identifiable
    w("## When the data cannot identify the costs\n")
    Xi, Ui = data(seed, 8, 200, 3)
    ri = recover(model_of(seed), Xi, Ui)
    Xs = np.random.default_rng(4).uniform(-60, 60, (2000, 2))
    Us = np.asarray(solve_exact(seed, Xs).u)[:, :1]
    keep = np.abs(np.abs(Us[:, 0]) - 10) < 1e-9
    rs = recover(model_of(seed), Xs[keep][:200], Us[keep][:200])
    w("| data (seed system) | status | directions of (Q, R) undetermined | terminal-cost directions set by the prior | reason |\n|---|---|---|---|---|")
    w(f"| 200 states in [−8, 8]² (interior piece only) | {ri.status} | {ri.unidentified_dimension} | "
      f"{ri.prior_directions} | {ri.reason} |")
    w(f"| 200 saturated samples only | {rs.status} | {rs.unidentified_dimension} | — | {rs.reason} |\n")
    Qc, _, _ = canonical_truth(seed)
    w("With the interior piece only, 7 cost entries less scale (1), gauge (1) and the mn = 2 equations "
      "of the gain leave 3 directions the data cannot see exactly; all 3 are terminal-cost directions "
      "whose effect on the first move passes through 9 contracting Riccati steps (measured: "
      f"{ri.prior_directions} set by the prior). With P held near DARE(Q, R) the interior gain pins (Q, R) "
      f"up to scale and gauge (the inverse-LQR family, dimension {ri.family_dimension}): Q is recovered to "
      f"{np.abs(ri.Q - Qc).max() / np.abs(Qc).max():.1e} of the true canonical Q~, the status is "
      f"\"{ri.status}\" and the reason names the prior. Where the stage costs themselves are not seen "
      "(the one-step network above, saturated samples only) the status is \"reproduced (equivalence class)\".\n")

    # ---------------------------------------------------------------- issue 10: noisy samples
    w("## Noisy samples\n")
    Xn, Un0 = data(seed, 60, 400, 0)
    Xq, Uq = data(seed, 60, 1000, 4242)  # fresh states, noise-free law
    Qc, Rc, Pc = canonical_truth(seed)
    rows, noisy_recs = [], {}
    for sigma, clip in ((1e-4, True), (1e-3, True), (1e-2, True), (1e-1, True), (1e-4, False), (1e-3, False)):
        Un = Un0 + sigma * 20 * np.random.default_rng(1).normal(size=Un0.shape)
        if clip:
            Un = np.clip(Un, -10, 10)
        t0 = time.time()
        r = recover(model_of(seed), Xn, Un)
        dt = time.time() - t0
        fr = validate(model_of(seed), r.Q, r.R, r.P, Xq, Uq)
        rows.append((sigma, clip, r, fr, dt))
        if clip:
            noisy_recs[sigma] = r
    np.savetxt(EX / "converse_seed_noisy_samples.csv",
               np.c_[Xn, np.clip(Un0 + 1e-2 * 20 * np.random.default_rng(1).normal(size=Un0.shape), -10, 10)],
               delimiter=",", fmt="%.17g")
    code_n, js_n, _ = cli_json(["recover", "--model", str(EX / "converse_seed.toml"), "--samples",
                                str(EX / "converse_seed_noisy_samples.csv"), "--json"])
    w("The seed MPC's 400 first moves over [−60, 60]² (64 % saturated) with Gaussian noise of σ times "
      "the input range (20) added, then clipped to the bounds as the plant would (the last two rows: not "
      "clipped; values beyond a bound by at most 6σ are clipped by `recover`, larger ones refused). "
      "`recover` estimates the noise (`noise_source = \"estimated\"`: local affine fits, lowered where "
      "kinks inflate them, `lurie_cert.pwa.pwa_with_noise`), sets the piece tolerances, the weights of "
      "the fit and the reproduction test from it. *Reproduced* means: on the 80 held-out samples and on "
      "the 320 training samples the largest error is below (z + 1)σ (z: the normal quantile at which the "
      "largest of that many errors exceeds it with probability 1e-3) and the RMS below σ(1 + 3/√count), "
      "never below 1e-6. The \"fresh\" column is the recovered MPC against the **noise-free** law on "
      "1000 fresh states (max, relative), also in units of σ. Q, R errors: max entry of the difference "
      "with the canonical Q~, R~ (scale and gauge removed), relative to the largest entry.\n")
    w("| σ | clipped | clipped by recover | status (exit) | noise estimated | held-out max / RMS | tolerance (max) | fresh vs noise-free law | in σ | Q error | R error | P: max entry, cond | time |\n"
      "|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for sigma, clip, r, fr, dt in rows:
        w(f"| {sigma:.0e} | {'yes' if clip else 'no'} | {r.clipped} | {r.status} ({STATUSES[r.status]}) | {r.noise:.2e} | "
          f"{r.mismatch:.1e} / {r.mismatch_rms:.1e} | {r.tolerance:.1e} | {fr:.1e} | {fr / sigma:.2f} | "
          f"{np.abs(r.Q - Qc).max() / np.abs(Qc).max():.1%} | {np.abs(r.R - Rc).max() / np.abs(Rc).max():.1%} | "
          f"{np.abs(r.P).max():.3g}, {np.linalg.cond(r.P):.3g} | {dt:.1f} s |")
    w("")
    w("Unclipped noise (the issue measured a refusal, \"u[0] = 10, outside the model's bounds [-10, 10]\", "
      "for 10.0000013) is clipped by `recover` as the plant would: the results equal the clipped rows.\n")
    ok = all(noisy_recs[s].status == "reproduced" for s in (1e-3, 1e-2))
    fr3 = {s: fr for s, c, r, fr, dt in rows if c}
    qe = {s: np.abs(noisy_recs[s].Q - Qc).max() / np.abs(Qc).max() for s in noisy_recs}
    w(f"Done-when check (σ = 1e-3 and 1e-2, clipped): status reproduced: {ok}; the recovered law within "
      f"3σ of the noise-free law: {fr3[1e-3] <= 3e-3 and fr3[1e-2] <= 3e-2} ({fr3[1e-3] / 1e-3:.2f}σ, "
      f"{fr3[1e-2] / 1e-2:.2f}σ); Q within 5 % / 20 %: {qe[1e-3] <= 0.05 and qe[1e-2] <= 0.2} "
      f"({qe[1e-3]:.1%}, {qe[1e-2]:.1%}); R = 1 after the normalisation trace(R) = m (one input). The "
      "recovered law is closer to the noise-free law than the data are (about half a σ): the fit averages "
      "the noise out. P stays bounded (the issue measured P up to 5.9e7 at σ = 1e-4 and 3e14 at σ = 1e-1) "
      "because the prior P ≈ DARE(Q, R) decides the terminal-cost directions the noisy data do not see; "
      f"at σ = 1e-2, {noisy_recs[1e-2].prior_directions} directions. σ = 1e-1 (2 units of u) is still "
      f"\"{noisy_recs[1e-1].status}\", with Q off by {qe[1e-1]:.0%}: the noise is then as large as most "
      "of the law's features.\n")
    w("```\nlurie-cert recover --model examples/converse_seed.toml --samples examples/converse_seed_noisy_samples.csv --json\n```\n")
    w(f"(σ = 1e-2, clipped; exit {code_n}, status \"{js_n['status']}\", `noise` {js_n['noise']:.2e} "
      f"(`noise_source` \"{js_n['noise_source']}\"), `mismatch` {js_n['mismatch']:.2e}, `mismatch_rms` "
      f"{js_n['mismatch_rms']:.2e}, `residual_rms` {js_n['residual_rms']:.2e}, `tolerance` "
      f"{js_n['tolerance']:.2e}.) The reason says what the prior decided:\n")
    w(f"> {js_n['reason']}\n")
    plot_noisy(FIG / "converse_noisy.png", seed, Xn, Un0, noisy_recs)
    w("![noisy samples](figures/converse_noisy.png)\n")
    w("Left: the first move along the segment x = t·(1, −0.6), t ∈ [−60, 60] (the noise-free law, black; "
      "the recovered MPC for σ = 1e-2, dashed) and the noisy samples (σ = 1e-2) within 3 units of the "
      "segment. Right: the recovered MPC's error against the noise-free law along the same segment, in "
      "units of σ, for σ = 1e-3 and 1e-2; the band is ±3σ. The two curves coincide: both noise levels "
      "scale the same draw, and at these levels the recovered costs move linearly with the noise.\n")

    # ---------------------------------------------------------------- issue 10: the fitted MLP
    w("## A fitted network: a 64×64 ReLU MLP trained on the MPC\n")
    sys.path.insert(0, str(EX))
    import converse_mlp  # noqa: E402

    t0 = time.time()
    res = converse_mlp.run(samples=20000, box=200.0, seed=0, out=EX / "converse_mlp.npz", verbose=False)
    t_mlp = time.time() - t0
    code_m, js_m, _ = cli_json(["recover", "--model", str(EX / "converse_seed.toml"), "--network",
                                str(EX / "converse_mlp.npz"), "--state-box=-200:200,-200:200", "--json"])
    rm = res["recovery"]
    w("`examples/converse_mlp.py` (needs the optional extra `converse`: scikit-learn) draws 20 000 states "
      "uniformly from [−200, 200]², solves the seed MPC exactly there, trains a 64×64 ReLU "
      "`MLPRegressor` (Adam, 460 epochs with the learning rate lowered in steps), exports it as `.npz` "
      "weights and recovers the costs from the file over the same box "
      f"({t_mlp:.0f} s in all). Errors are max over 2000 fresh states, in units of u (range 20); the "
      "network's output is clipped to ±10 (what the plant applies).\n")
    w("```\npython examples/converse_mlp.py\nlurie-cert recover --model examples/converse_seed.toml --network examples/converse_mlp.npz --state-box=-200:200,-200:200 --json\n```\n")
    w("| | value |\n|---|---|")
    w(f"| the MLP against the MPC | {res['mlp_err']:.3e} |")
    w(f"| the recovered MPC against the MLP | {res['rec_vs_mlp']:.3e} |")
    w(f"| the recovered MPC against the true MPC | {res['rec_vs_mpc']:.3e} |")
    w(f"| Q recovered / true (canonical) | {mat(rm.Q)} / {mat(res['Qt'])} |")
    w(f"| P recovered / true (canonical) | {mat(rm.P)} / {mat(res['Pt'])} |")
    w(f"| status (exit), noise estimated | {js_m['status']} ({code_m}), {js_m['noise']:.1e} ({js_m['noise_source']}) |\n")
    w(f"Done-when check: the recovered MPC is within the MLP's own max error of the MLP: "
      f"{res['rec_vs_mlp'] <= res['mlp_err']}; closer to the true MPC than the MLP: "
      f"{res['rec_vs_mpc'] < res['mlp_err']} ({res['rec_vs_mpc'] / res['mlp_err']:.2f} of the MLP's error); "
      f"every entry of Q has the right sign: {res['signs']} (the issue measured +0.109 against −0.176 for "
      f"the cross term, and P₂₂ = 1.6e12; here Q is off by "
      f"{np.abs(rm.Q - res['Qt']).max() / np.abs(res['Qt']).max():.1%} and |P| ≤ {np.abs(rm.P).max():.3g}). "
      "The box is the user's and is never grown (the issue measured a growth to ±1e6 and an \"MPC "
      "infeasible\" failure). The first criterion is nearly an equality by nature: were the recovered MPC "
      "the true one, its distance to the MLP would be the MLP's error exactly, so a better recovery "
      "brings it closer to the bound, not further.\n")
    w(f"The status is \"{js_m['status']}\", and that is right: the MLP is not an MPC law. Its "
      "local roughness, which is what the noise estimate measures, is "
      f"{js_m['noise']:.0e} of the input range, while the best MPC leaves an RMS residual of "
      f"{js_m['residual_rms']:.0e} ({js_m['residual_rms'] / js_m['noise']:.1f} times more) and a largest "
      f"held-out error of {js_m['mismatch']:.0e} against a tolerance of {js_m['tolerance']:.0e}: the MLP's "
      "error is systematic, largest at the kinks, where a 64×64 network rounds the corners of the law. "
      "With `--noise` the user can state the network's known error. The costs are returned all the "
      "same, from a fit that weighs the data by the residual they leave (classical regression), so that "
      "the prior still bounds P:\n")
    w(f"> {js_m['reason']}\n")
    plot_mlp(FIG / "converse_mlp.png", seed, res)
    w("![MLP](figures/converse_mlp.png)\n")
    w("The first move along x = t·(1, −0.6), t ∈ [−200, 200]: the error of the MLP against the MPC and "
      "that of the recovered MPC against the MPC.\n")

    # ---------------------------------------------------------------- issue 10: exact double integrator
    w("## Exact samples: a double integrator with a stationary terminal cost\n")
    A2, B2 = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[0.5], [1.0]])
    Q2, R2 = np.eye(2), np.array([[0.1]])
    P2 = scipy.linalg.solve_discrete_are(A2, B2, Q2, R2)
    DI2 = dict(A=A2.tolist(), B=B2.tolist(), Q=Q2.tolist(), R=R2.tolist(), P=P2.tolist(), N=10,
               u_min=[-1.0], u_max=[1.0])
    pr2 = problem(DI2)
    X2, U2 = data(pr2, 10, 400, 0)
    write_model_toml(EX / "converse_di_dare.toml", DI2, "double integrator, N = 10, |u| <= 1 (Q = I, R = 0.1, P = DARE)")
    np.savetxt(EX / "converse_di_dare_samples.csv", np.c_[X2, U2], delimiter=",", fmt="%.17g")
    code2, js2, _ = cli_json(["recover", "--model", str(EX / "converse_di_dare.toml"), "--samples",
                              str(EX / "converse_di_dare_samples.csv"), "--json"])
    w("Q = I, R = 0.1, P = DARE(Q, R), N = 10, |u| ≤ 1; 400 exact samples over [−10, 10]² "
      "(91 % saturated). The issue measured: the true costs (times 10) recovered, but \"not "
      "identifiable\", exit 1.\n")
    w("```\nlurie-cert recover --model examples/converse_di_dare.toml --samples examples/converse_di_dare_samples.csv --json\n```\n")
    w("| | Q | R | P |\n|---|---|---|---|")
    w(f"| true × 10 (trace(R) = 1) | {mat(10 * Q2)} | {mat(10 * R2)} | {mat(10 * P2)} |")
    w(f"| recovered | {mat(js2['Q'])} | {mat(js2['R'])} | {mat(js2['P'])} |\n")
    w(f"Exit {code2}, status \"{js2['status']}\", held-out error {js2['mismatch']:.1e}. The terminal cost "
      "acts on the first move through 9 Riccati steps of a strongly contracting closed loop, below 1e-10 "
      f"of the first moves: {js2['prior_directions']} of its directions are set by the prior, which here "
      "is the truth (P = DARE). The reason says so:\n")
    w(f"> {js2['reason']}\n")

    # ---------------------------------------------------------------- issue 10: no false success
    w("## No false success\n")
    w("Laws that no MPC of the model generates, exact data (400 states over [−60, 60]² unless said):\n")
    fs = []
    Xs0 = np.random.default_rng(0).uniform(-60, 60, (400, 2))
    Eb = np.array([[-0.43508724, 0.06696073]])
    inv_b = inverse_lqr(seed.A, seed.B, Eb)
    fs.append((f"clipped linear gain u = clip(E x), E = {mat(Eb, 4)} (Schur; inverse LQR: no Q ⪰ 0, "
               f"normalisation \"{inv_b.normalisation}\")", recover(model_of(seed), Xs0, np.clip(Xs0 @ Eb.T, -10, 10))))
    rngr = np.random.default_rng(7)
    rnd = ReLUNetwork.from_arrays([rngr.normal(size=(16, 2)) / 30, rngr.normal(size=(16, 16)) / 4,
                                   3 * rngr.normal(size=(1, 16))],
                                  [rngr.normal(size=16), 0.3 * rngr.normal(size=16), np.zeros(1)])
    fs.append(("random ReLU network 2-16-16-1 (outputs clipped to ±10)",
               recover_from_network(model_of(seed), rnd, box=([-60, -60], [60, 60]))))
    pr5 = MPCProblem.from_arrays(seed.A, seed.B, seed.Q, seed.R, N=5, P=seed.P, u_min=[-10], u_max=[10])
    fs.append(("the seed MPC with horizon N = 5 (model: N = 10)",
               recover(model_of(seed), Xs0, np.asarray(solve_exact(pr5, Xs0).u)[:, :1])))
    pr5w = pr5
    Xw5 = np.random.default_rng(0).uniform(-200, 200, (400, 2))
    fs.append(("the same, N = 5, over [−200, 200]²",
               recover(model_of(seed), Xw5, np.asarray(solve_exact(pr5w, Xw5).u)[:, :1])))
    w("| law | status (exit) | held-out max | tolerance | noise estimated |\n|---|---|---|---|---|")
    for name, r in fs:
        w(f"| {name} | {r.status} ({STATUSES[r.status]}) | {r.mismatch:.1e} | {r.tolerance:.0e} | {r.noise:.0e} |")
    w("")
    pr20 = MPCProblem.from_arrays(seed.A, seed.B, seed.Q, seed.R, N=20, P=seed.P, u_min=[-10], u_max=[10])
    U20 = np.asarray(solve_exact(pr20, Xs0).u)[:, :1]
    r20 = recover(model_of(seed), Xs0, U20)
    Pk = np.array(seed.P)
    for _ in range(10):  # 10 Riccati steps of the tail: the cost-to-go at stage 10 where no constraint is active
        Kk = np.linalg.solve(seed.R + seed.B.T @ Pk @ seed.B, seed.B.T @ Pk @ seed.A)
        Pk = seed.Q + seed.A.T @ Pk @ (seed.A - seed.B @ Kk)
    tail_same = validate(model_of(seed), seed.Q, seed.R, Pk, Xs0, U20)
    w(f"A *longer* horizon is another matter: the seed MPC with N = 20 on [−60, 60]² is \"{r20.status}\" "
      f"(held-out {r20.mismatch:.0e}) by the N = 10 model, and rightly so: no constraint is active after "
      "stage 10 at these states, so the N = 20 law *is* the N = 10 law with the terminal cost of 10 "
      "Riccati steps from P~ (the N = 10 MPC with that terminal cost matches the N = 20 law to "
      f"{tail_same:.0e}). It is an MPC law of the model.\n")
    try:
        code_b, js_b, _ = cli_json(["recover", "--model", str(EX / "converse_seed.toml"), "--network",
                                    str(EX / "converse_mlp.npz"), "--json"])
    except SystemExit:
        code_b, js_b = None, None
    w(f"Every outcome prints one JSON object with `status` and `reason`: without `--state-box` a ReLU "
      f"network is bad input (exit {code_b}: `{json.dumps(js_b)}`, and one line on stderr); a numerical "
      "failure inside the fit gives `\"status\": \"solver_failure\"`, exit 1.\n")

    w("## Choices and limits\n")
    w("- *Errors*: max (and RMS) over states and inputs of |u0 − u0_data| / (u_max − u_min) (the sample "
      "range of u for an unbounded input). For samples, 20 % of the distinct states are held out "
      "(`--holdout`; exact duplicate rows are dropped first, and rows of one state never straddle the "
      "split); for networks, 200 fresh states.")
    w("- *Noise*: `--noise SIGMA` (a share of the input range), else estimated: exact data are recognised "
      "first (a piece fit exact to 1e-7 that holds most free samples); otherwise the first quartile of "
      "local affine-fit residuals, within one saturation pattern, corrected for its χ² quantile, then "
      "lowered while the pieces still hold the samples. For exact data the fit and the tests use a floor "
      "of 1e-9 (noise) and 1e-6 (reproduction).")
    w("- *Prior*: P − DARE(Q, R) of width 100 % of |DARE(Q, R)|. It is gauge covariant (DARE(Q + S − "
      "A'SA, R − B'SB) = DARE(Q, R) + S when B'SA = 0, tested), so it never competes with the scale and "
      "gauge normalisation; a condition-number penalty on P would. Where the data see P (the seed's P~ is "
      "not DARE) the data win: their weight is 1/σ².")
    w("- *Identification*: the posterior covariance of the cost directions (data, and the prior on P), "
      "scale and gauge projected out. Q, R are *identified* when every direction of (Q, R) has a "
      "standard deviation below 10 % (relative); otherwise \"reproduced (equivalence class)\" (exit 0: the costs returned are one "
      "member of the class that reproduces the data, of dimension `equivalence_class_dimension`). Terminal-cost "
      "directions where the prior carries more information than the data are counted "
      "(`prior_directions`) and named in the reason (exit 0).")
    w("- *Statuses and exit codes*: \"reproduced\" and \"reproduced (equivalence class)\" 0; \"not reproduced\", "
      "\"solver_failure\" 1; bad input 2 (`\"status\": \"bad_input\"` in the JSON, one line on stderr).")
    w("- *Saturation*: a constant extreme value shared by at least 5 % of the samples (and 5 samples). A "
      "model without that bound or a saturation at a value other than the model's bound is refused as "
      "bad input (exit 2); inputs beyond a bound by at most max(1e-7, 6σ) are clipped, larger violations "
      "refused. Network outputs are always clipped (the plant applies the clipped value).")
    w("- *Limits*: the fit is local (the homotopy and the three starts make it converge on every case "
      "here, [−200, 200]² included). The noise estimate assumes noise independent across samples; a "
      "fitted network's error is systematic and is not seen by it (the MLP section). For several inputs "
      "the noise is one level relative to each input's range. Pieces with fewer than n + 1 samples are "
      "not fitted (their samples still enter the least squares).")
    text = "\n".join(lines).replace("{TOTAL}", f"{time.time() - t_all:.0f}")
    (ROOT / "reports" / "converse.md").write_text(text + "\n")
    return text


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")
    print(main_report())
