"""Exception hierarchy.

One base class, :class:`LurieCertError`, and a few subclasses of the right
builtins.  The CLI maps :class:`InputError` (and its subclasses) to exit
code 2 and :class:`NotCertifiable` to exit code 1.
"""

__all__ = [
    "LurieCertError",
    "InputError",
    "DimensionError",
    "InfeasibleStateError",
    "SolverFailure",
    "NotCertifiable",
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
