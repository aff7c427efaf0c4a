"""CLI subcommands, one module each.

Each module defines ``register(subparsers)``, which adds its parser and sets
``func`` to a handler ``handler(args) -> Outcome``.  Handlers call the
public API and never print; :mod:`lurie_cert.cli` formats the outcome.
"""

from dataclasses import dataclass, field

__all__ = ["Outcome", "COMMANDS"]

# Order is the order of ``lurie-cert --help``.
COMMANDS = ("condense", "evaluate", "certify", "synthesize", "build", "export", "recover", "example", "verify",
            "closed_loop", "feasible_set")


@dataclass
class Outcome:
    """What a subcommand produced.

    ``code``: 0 ok, 1 ran but not certified / refused with a reason.
    ``data``: must hold ``status`` and ``reason`` (:mod:`lurie_cert.cli` fills them in if a
    handler forgets).
    ``data``: the JSON object printed with ``--json``.
    ``text``: the human-readable report.
    """

    code: int
    data: dict = field(default_factory=dict)
    text: str = ""
