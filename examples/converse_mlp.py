"""Recover the MPC behind an approximate controller: a ReLU MLP trained on MPC samples.

An *approximate MPC* (as in do-mpc's ApproxMPC) is a neural network trained
to imitate an MPC.  This example

1. samples the seed MPC (L4DC 2024: A = [[4/3, -2/3], [1, 0]], B = [0; 1],
   N = 10, |u| <= 10) at states drawn uniformly from [-box, box]^2;
2. trains a 64x64 ReLU MLP on them (scikit-learn ``MLPRegressor``; install
   the optional extra: ``pip install lurie-cert[converse]``);
3. exports it as ``.npz`` weights ``W0, b0, W1, b1, W2, b2`` (W_k of shape
   (out, in), the input and output scalings folded into the first and last
   layers), the format ``lurie-cert recover --network`` reads;
4. recovers the costs from the network file, sampling the same box
   (``recover_from_network``; on the command line
   ``lurie-cert recover --model examples/converse_seed.toml --network mlp.npz
   --state-box=-200:200,-200:200 --json``);
5. prints the MLP's error against the MPC, the recovered MPC's error against
   the MLP and against the true MPC (on fresh states), and the costs against
   the true ones (both in the canonical form: scale and gauge removed).

Run::

    python examples/converse_mlp.py                  # 20 000 samples over [-200, 200]^2 (a few minutes)
    python examples/converse_mlp.py --samples 4000   # quicker

What theory says: the MLP is not an MPC law (its thousands of activation
pieces are not the MPC's), so its error against the MPC acts as noise.  The
re-solved MPC with the recovered costs is an MPC law; where the MLP's error
is unbiased noise around the MPC it should be *closer* to the true MPC than
the MLP itself.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lurie_cert import MPCProblem, solve_exact  # noqa: E402
from lurie_cert.converse import _canonical, model_iv, recover_from_network  # noqa: E402
from lurie_cert.pwa import load_relu_network  # noqa: E402

SEED = dict(A=[[4 / 3, -2 / 3], [1.0, 0.0]], B=[[0.0], [1.0]], Q=[[1.0, -2 / 3], [-2 / 3, 1.5]], R=[[1.0]],
            P=[[7.1667, -4.2222], [-4.2222, 4.6852]], N=10, u_min=[-10.0], u_max=[10.0])


def seed_problem():
    d = SEED
    return MPCProblem.from_arrays(d["A"], d["B"], d["Q"], d["R"], N=d["N"], P=d["P"], u_min=d["u_min"],
                                  u_max=d["u_max"])


def train_mlp(X, U, *, hidden=(64, 64), seed=0, epochs=(200, 100, 100, 60), rates=(2e-3, 5e-4, 1e-4, 2e-5)):
    """Train a ReLU MLP on (X, U) and return its weights (W_k (out, in), b_k) on raw inputs and outputs.

    Adam, mean squared error, inputs standardised and outputs scaled by
    ``max |u|``; the learning rate is lowered in steps (``rates``, each for
    ``epochs``) by warm restarts, which scikit-learn's Adam lacks otherwise.
    """
    import warnings

    try:
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.neural_network import MLPRegressor
    except ImportError:
        raise SystemExit("this example needs scikit-learn: pip install 'lurie-cert[converse]'") from None
    mu, sd = X.mean(axis=0), X.std(axis=0)
    us = float(np.abs(U).max())
    mlp = MLPRegressor(hidden_layer_sizes=hidden, activation="relu", solver="adam", alpha=0.0,
                       batch_size=256, tol=0.0, n_iter_no_change=10 ** 6, random_state=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # a fixed budget of epochs, by design
        for k, (ep, lr) in enumerate(zip(epochs, rates)):
            mlp.set_params(learning_rate_init=lr, max_iter=ep, warm_start=k > 0)
            mlp.fit((X - mu) / sd, U[:, 0] / us)
    Ws = [W.T.copy() for W in mlp.coefs_]  # scikit-learn stores (in, out)
    bs = [b.copy() for b in mlp.intercepts_]
    # fold the scalings into the first and the last layer: the file maps raw x to raw u
    bs[0] = bs[0] - Ws[0] @ (mu / sd)
    Ws[0] = Ws[0] / sd[None, :]
    Ws[-1] = us * Ws[-1]
    bs[-1] = us * bs[-1]
    return Ws, bs, int(sum(epochs))


def export_npz(path, Ws, bs):
    np.savez(path, **{f"W{k}": W for k, W in enumerate(Ws)}, **{f"b{k}": b for k, b in enumerate(bs)})
    return path


def canonical(mdl, Q, R, P):
    Q, R, P = _canonical(mdl, np.asarray(Q, float), np.asarray(R, float), np.asarray(P, float))
    c = np.trace(R) / R.shape[0]
    return Q / c, R / c, P / c


def run(*, samples=20000, box=200.0, seed=0, out=None, network_samples=400, fresh=2000, verbose=True):
    """Train, export, recover; returns a dict of the measured numbers."""
    say = print if verbose else (lambda *a, **k: None)
    pr = seed_problem()
    mdl = model_iv(pr)
    rng = np.random.default_rng(seed)
    X = rng.uniform(-box, box, (samples, 2))
    U = np.asarray(solve_exact(pr, X).u)[:, :1]
    t0 = time.time()
    Ws, bs, iters = train_mlp(X, U, seed=seed)
    t_train = time.time() - t0
    out = Path(out) if out is not None else Path("converse_mlp.npz")
    export_npz(out, Ws, bs)
    net = load_relu_network(out)  # what `lurie-cert recover --network` reads
    Xf = np.random.default_rng(seed + 1).uniform(-box, box, (fresh, 2))
    Uf = np.asarray(solve_exact(pr, Xf).u)[:, :1]
    u_net = np.clip(net(Xf)[:, :1], -10, 10)  # the plant applies the clipped output
    mlp_err = float(np.abs(u_net - Uf).max())
    say(f"MLP 64x64 ReLU, {samples} samples over [-{box:g}, {box:g}]^2, {iters} epochs ({t_train:.0f} s), "
        f"written to {out}")
    say(f"  MLP error against the MPC on {fresh} fresh states: max {mlp_err:.3e}, "
        f"RMS {float(np.sqrt(np.mean((u_net - Uf) ** 2))):.3e} (u in [-10, 10])")
    t0 = time.time()
    rec = recover_from_network(mdl, net, box=([-box, -box], [box, box]), samples=network_samples, seed=seed)
    t_rec = time.time() - t0
    prob = mdl.problem(rec.Q, rec.R, rec.P)
    u_rec = np.asarray(solve_exact(prob, Xf).u)[:, :1]
    rec_vs_mlp = float(np.abs(u_rec - u_net).max())
    rec_vs_mpc = float(np.abs(u_rec - Uf).max())
    Qt, Rt, Pt = canonical(mdl, pr.Q, pr.R, pr.P)
    signs = bool(np.all(np.sign(rec.Q) == np.sign(Qt)))
    say(f"recover_from_network ({network_samples} states over the same box, {t_rec:.0f} s): {rec.status}; "
        f"noise {rec.noise:.2e} of the input range ({rec.noise_source})")
    say(f"  recovered MPC vs the MLP:      max {rec_vs_mlp:.3e}  (the MLP's own error: {mlp_err:.3e})")
    say(f"  recovered MPC vs the true MPC: max {rec_vs_mpc:.3e}  (closer than the MLP: {rec_vs_mpc < mlp_err})")
    np.set_printoptions(precision=4, suppress=True)
    say(f"  Q recovered {rec.Q.round(4).tolist()}  true (canonical) {Qt.round(4).tolist()}  "
        f"signs agree: {signs}")
    say(f"  R recovered {rec.R.round(4).tolist()}  true {Rt.round(4).tolist()}")
    say(f"  P recovered {rec.P.round(4).tolist()}  true {Pt.round(4).tolist()}")
    say(f"  relative error of Q: {float(np.abs(rec.Q - Qt).max() / np.abs(Qt).max()):.2e}")
    return dict(samples=samples, box=box, iters=iters, t_train=t_train, t_recover=t_rec, mlp_err=mlp_err,
                rec_vs_mlp=rec_vs_mlp, rec_vs_mpc=rec_vs_mpc, signs=signs, recovery=rec, Qt=Qt, Rt=Rt, Pt=Pt,
                path=out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--samples", type=int, default=20000, help="MPC samples to train on (default 20000)")
    p.add_argument("--box", type=float, default=200.0, help="states in [-box, box]^2 (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="converse_mlp.npz", help="network file to write (default converse_mlp.npz)")
    args = p.parse_args(argv)
    run(samples=args.samples, box=args.box, seed=args.seed, out=args.out)


if __name__ == "__main__":
    main()
