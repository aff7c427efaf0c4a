"""Closed-loop certificates: the plant under an MPC network, as a user deploys it.

Two loops are certified here (the theory is ``docs/closed-loop.md``):

* the loop under a **network file** (:func:`certify_network_loop`): every
  move is the file's certified evaluation (polish, law certificates, the
  exact fallback), so the deployed loop is the MPC loop up to a certified
  per-sample error ε.  Regions are sublevel sets of the MPC value function
  (``lurie_cert.closed_loop.value``, Limon, Alamo, Salas & Camacho, IEEE
  TAC 2006) and invariant ellipsoids of the exact loop made robust to ε; the
  result is a certificate document that ``lurie-cert verify`` re-checks;
* the loop under an **unpolished J-layer network**
  (:func:`certify_closed_loop`): the plant and the ``J`` layers lifted to one
  Lurie system (``lurie_cert.closed_loop.lift``), certified by one LMI
  (``lurie_cert.closed_loop.sdp``, ``lurie_cert.closed_loop.certificate``),
  with :func:`min_layers` searching the fewest layers.
"""

from .deployed import FALLBACKS, NetworkLoopCertificate, certify_network_loop
from .certificate import MAX_CHANNELS, MULTIPLIERS, ClosedLoopCertificate, certify_closed_loop
from .lift import ClosedLoop, LoopTrajectory, NotStraddling, StateDependentThresholds, closed_loop
from .sdp import supply_matrix, verify_loop_point
from .search import LayerSearch, min_layers
from .value import NoValueRegion, ValueRegion, value_region, value_upper_bound

__all__ = [
    "ClosedLoop",
    "ClosedLoopCertificate",
    "LoopTrajectory",
    "LayerSearch",
    "closed_loop",
    "certify_closed_loop",
    "min_layers",
    "verify_loop_point",
    "supply_matrix",
    "MULTIPLIERS",
    "MAX_CHANNELS",
    "NotStraddling",
    "StateDependentThresholds",
    "NetworkLoopCertificate",
    "certify_network_loop",
    "FALLBACKS",
    "ValueRegion",
    "NoValueRegion",
    "value_region",
    "value_upper_bound",
]
