"""CLI subcommands, one module each.

Each module defines ``register(subparsers)``, which adds its parser and sets
``func`` to a handler ``handler(args) -> Outcome``.  Handlers call the
public API and never print; :mod:`lurie_cert.cli` formats the outcome.
"""

from dataclasses import dataclass, field

__all__ = ["Outcome", "COMMANDS"]

# Order is the order of ``lurie-cert --help``.
COMMANDS = ("condense", "evaluate", "certify", "synthesize", "build", "export", "recover", "example", "verify",
            "closed_loop", "feasible_set", "kernel")


@dataclass
class Outcome:
    """What a subcommand produced.

    ``code``: 0 ok, 1 ran but not certified / refused with a reason.
    ``data``: the JSON object printed with ``--json``; must hold ``status`` and ``reason``
    (:mod:`lurie_cert.cli` fills them in if a handler forgets).
    ``text``: the human-readable report.
    ``notes``: lines for stderr, with or without ``--json`` (e.g. why the numpy backend ran).
    """

    code: int
    data: dict = field(default_factory=dict)
    text: str = ""
    notes: list[str] = field(default_factory=list)
