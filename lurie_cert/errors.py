"""Exception hierarchy.

One base class, :class:`LurieCertError`, and a few subclasses of the right
builtins.  The CLI maps :class:`InputError` (and its subclasses) to exit
code 2, :class:`NotCertifiable` to exit code 1 and :class:`EnvironmentFailure`
(the machine, not the input: e.g. no compiled kernel) to exit code 3.
"""

__all__ = [
    "LurieCertError",
    "InputError",
    "DimensionError",
    "InfeasibleStateError",
    "SolverFailure",
    "NotCertifiable",
    "EnvironmentFailure",
    "KernelUnavailable",
    "NotStraddling",
    "StateDependentThresholds",
]


class LurieCertError(Exception):
    """Base class of every error raised by lurie-cert."""


class InputError(LurieCertError, ValueError):
    """Bad user input: a malformed file, a non-finite matrix, a wrong value."""


class DimensionError(InputError):
    """A matrix or vector has the wrong shape."""


class InfeasibleStateError(LurieCertError, ValueError):
    """The MPC problem has no feasible input sequence at some state (docs/design-notes.md §9)."""

    def __init__(self, message, states=None):
        super().__init__(message)
        self.states = states


class SolverFailure(LurieCertError, RuntimeError):
    """A numerical solver failed in a way that is not the user's fault."""


class NotCertifiable(LurieCertError):
    """No certificate can exist, or none was found; ``reason`` says why."""

    def __init__(self, reason):
        super().__init__(reason)
        self.reason = reason


class EnvironmentFailure(LurieCertError, RuntimeError):
    """The environment cannot do what was asked (a missing or broken installed part), not bad input."""

    def __init__(self, reason):
        super().__init__(reason)
        self.reason = reason


class KernelUnavailable(EnvironmentFailure):
    """The compiled evaluation kernel cannot be loaded; ``reason`` says why and what to do."""


class NotStraddling(InputError):
    """The input bounds exclude 0: the origin is not an equilibrium of the closed loop."""


class StateDependentThresholds(NotCertifiable):
    """The network's thresholds depend on the state (state constraints): the closed-loop
    certificate does not cover the problem; ``reason`` says why."""
