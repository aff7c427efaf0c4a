"""Quick start: the seed example through the Python API.

Run:  python examples/quickstart.py

Prints each computed quantity beside what theory says it must be.
"""

import numpy as np

from lurie_cert import fixed_point, implicit_network, solve_exact, unroll
from lurie_cert.build import build_network
from lurie_cert.certify import certify_rate
from lurie_cert.io import load_problem
from lurie_cert.lurie import LurieSystem
from lurie_cert.network import obstruction

problem = load_problem("examples/paper.toml")

# 1. The paper's network (one ReLU per row) has D v = v for the two sides of
#    each bound: no certificate over the slope class can exist.
paper = implicit_network(problem, formulation="paper", scaling="none")
print("paper formulation:", obstruction(paper).reason[:120], "...")

# 2. The merged, Jacobi-scaled network.  With K = 0 and symmetric D the
#    circle rate must equal ||D||_2, which is also the vertex lower bound.
net = implicit_network(problem, scaling="jacobi")
cert = certify_rate(LurieSystem.from_network_error(np.zeros((net.n_units,) * 2), net.D))
print(f"circle rate at K = 0: {cert.rate:.5f}   theory ||D||_2 = {np.linalg.norm(net.D, 2):.5f}"
      f"   vertex lower bound {cert.lower_bound:.5f}")

# 3. The exact fixed point reproduces the QP, and the unrolled network converges to it.
X = np.array([[-200.0, -200.0], [50.0, -20.0]])
V, U, _ = fixed_point(net, X)
print("exact first moves:", U[:, 0], "  unrolled, 60 layers:", unroll(net, X, depth=60).first_move[:, 0])

# 4. A certified network for |u0 - u0*| <= 1e-6 over [-200, 200]^2.
built, syn, bound = build_network(problem, tol=1e-6, box_lo=[-200, -200], box_hi=[200, 200])
rng = np.random.default_rng(0)
Xs = rng.uniform(-200, 200, size=(2000, 2))
Un, rep = built.evaluate(Xs)
err = np.abs(Un[:, 0] - solve_exact(problem, Xs).first_move[:, 0]).max()
print(f"built: rate {built.rate:.4f} (lower bound {syn.lower_bound:.4f}), certified depth {built.depth}, "
      f"error bound {built.error_bound:.2e}; measured max error on 2000 states {err:.2e} "
      f"(must be <= 1e-6); layers used: mean {rep.layers.mean():.1f}, max {rep.layers.max()}")
