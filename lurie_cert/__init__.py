"""lurie-cert: certified unrolled networks for linear-quadratic MPC."""

from . import errors as _errors
from .errors import *  # noqa: F401,F403
from .mpc import MPCProblem, QP, condense, as_qp
from .exact import ExactSolution, fixed_point, solve_exact
from .network import ImplicitNetwork, implicit_network, scaling_vector, as_gain, unroll, UnrolledResult, Obstruction


# The rest of the API loads on first use (PEP 562): the certificate tools pull
# in CVXPY and the converse tools scipy.optimize, which the deployment path
# (``lurie-cert evaluate NET.npz``) does not need.
_LAZY = {
    "LurieSystem": "lurie", "Certificate": "certify", "certify_rate": "certify",
    "vertex_lower_bound": "certify", "Synthesis": "synthesize", "synthesize_gain": "synthesize",
    "optimal_gain": "spectral", "NetworkCertificate": "certify_network",
    "certify_network": "certify_network", "obstruction": "network", "build_network": "build",
    "BuiltNetwork": "netfile", "load_network": "netfile", "save_network": "netfile",
    "apriori_depth": "bounds", "aposteriori_bound": "bounds", "affine_norm_max": "bounds",
    "StateRegion": "region", "load_region": "region", "export_c": "export",
    "export_onnx": "export", "simulate_mpc": "simulate", "simulate_network": "simulate",
    "load_problem": "io",
    "Recovery": "converse", "recover": "converse", "recover_from_network": "converse",
    "inverse_lqr": "converse", "gauge_basis": "converse",
    "PWALaw": "pwa", "pwa_from_samples": "pwa", "pwa_from_mpc": "pwa", "pwa_from_network": "pwa",
    "Verification": "verify", "verify_file": "verify", "verify_certificate": "verify",
    "GainFile": "gainfile", "load_gain": "gainfile", "save_gain": "gainfile", "qp_fingerprint": "gainfile",
    "ClosedLoop": "closed_loop", "ClosedLoopCertificate": "closed_loop", "certify_closed_loop": "closed_loop",
    "NetworkLoopCertificate": "closed_loop", "certify_network_loop": "closed_loop", "min_layers": "closed_loop",
    # result objects (each with summary() and to_json()) and the functions that return them
    "BuildResult": "build", "NetworkSynthesis": "build", "synthesize_network": "build",
    "EvaluationReport": "netfile", "DepthBound": "bounds", "BatchResult": "fasteval", "evaluate_batch": "fasteval",
    "PolishResult": "polish",
    "FeasibleSet": "feasible", "feasible_set": "feasible", "largest_box": "feasible",
}


__all__ = [*_errors.__all__, "MPCProblem", "QP", "condense", "as_qp", "ExactSolution", "solve_exact", "fixed_point",
           "ImplicitNetwork", "implicit_network", "scaling_vector", "as_gain", "unroll", "UnrolledResult",
           "Obstruction",
           *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__version__ = "0.1.0"
