"""Command-line interface: ``lurie-cert SUBCOMMAND ...``.

A thin layer: parse, call the public API (through one module per
subcommand in :mod:`lurie_cert.commands`), format, and map exceptions to
exit codes: 0 ok, 1 ran but not certified or refused with a reason, 2 bad
input, 3 an environment failure (the installation or the machine, not the
input: e.g. ``--backend c`` without a compiled kernel).  Bad input gets
exactly one line on stderr, never a traceback.  With ``--json`` every
outcome prints exactly one JSON object on stdout with at least ``status``
and ``reason``: the command's own (``ok``, ``certified``, ``not_certified``,
``verified``, ``refused``, ``uncertified``, ...), or ``bad_input`` (exit 2),
``environment_error`` (exit 3), ``not_certified``, ``solver_failure``,
``error`` or ``internal_error`` (exit 1).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import traceback

from ._util import jsonable
from .commands import COMMANDS
from .errors import EnvironmentFailure, InfeasibleStateError, InputError, LurieCertError, NotCertifiable, SolverFailure

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error and exit code 2."""

    def error(self, message):
        # one prefix: "lurie-cert: error: build: ..." (the CLI adds "lurie-cert: error:")
        where = self.prog[len("lurie-cert"):].strip() if self.prog.startswith("lurie-cert") else self.prog
        raise InputError(f"{where}: {message}" if where else message)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``only``, just that subcommand's (its module alone is imported:
    start-up of ``evaluate NET.npz`` loads no other command's library code)."""
    parser = _Parser(prog="lurie-cert",
                     description="Certified unrolled-MPC networks: certify, synthesise, bound, build, export, recover.")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMANDS:
        if only is not None and name != only:
            continue
        # a subcommand whose module fails to import is a broken installation: fail loudly
        importlib.import_module(f".commands.{name}", __package__).register(sub)
    return parser


def _version():
    from . import __version__

    return f"lurie-cert {__version__}"


# Options whose values may start with "-" (argparse would read "-200:200,..."
# as an option): glue them to their value.  A negative number after any option
# is glued too: argparse takes "-5" and "-.5" for numbers but "-1e-6" for an
# option ("expected one argument"), so "--tol -1e-6" would never reach the
# option's own check.
_DASH_VALUES = ("--state-box", "--gain")


def _negative_number(text):
    if not text.startswith("-") or text.startswith("--"):
        return False
    try:
        float(text)
    except ValueError:
        return False
    return True


def _glue_dash_values(argv):
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if i + 1 < len(argv) and a.startswith("--") and "=" not in a and (
                a in _DASH_VALUES or _negative_number(argv[i + 1])):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    argv = _glue_dash_values(list(sys.argv[1:] if argv is None else argv))
    want_json = "--json" in argv
    try:
        first = next((a for a in argv if not a.startswith("-")), None)
        parser = build_parser(only=first if first in COMMANDS and "--version" not in argv else None)
        args = parser.parse_args(argv)
        outcome = args.func(args)
    except NotCertifiable as exc:
        if want_json:
            print(json.dumps({"status": "not_certified", "certified": False, "reason": exc.reason}))
        print(f"lurie-cert: not certified: {exc.reason}", file=sys.stderr)
        return 1
    except (InputError, InfeasibleStateError) as exc:
        if want_json:  # one JSON object for every outcome, bad input included
            print(json.dumps({"status": "bad_input", "reason": _one_line(exc)}))
        print(f"lurie-cert: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except EnvironmentFailure as exc:
        if want_json:
            print(json.dumps({"status": "environment_error", "reason": _one_line(exc)}))
        print(f"lurie-cert: environment error: {_one_line(exc)}", file=sys.stderr)
        return 3
    except LurieCertError as exc:
        if want_json:
            status = "solver_failure" if isinstance(exc, SolverFailure) else "error"
            print(json.dumps({"status": status, "reason": _one_line(exc)}))
        print(f"lurie-cert: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("lurie-cert: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: still one JSON object for scripts, and the traceback for us
        if want_json:
            print(json.dumps({"status": "internal_error", "reason": f"{type(exc).__name__}: {_one_line(exc)}"}))
        traceback.print_exc(file=sys.stderr)
        print(f"lurie-cert: internal error (a bug, please report it): {type(exc).__name__}: {_one_line(exc)}",
              file=sys.stderr)
        return 1
    for note in outcome.notes:
        print(f"lurie-cert: note: {note}", file=sys.stderr)
    try:
        if getattr(args, "json", False):
            data = dict(outcome.data)
            # every outcome carries at least a status and a reason
            data.setdefault("status", "ok" if outcome.code == 0 else "failed")
            data.setdefault("reason", None)
            print(json.dumps(jsonable(data), allow_nan=False))
        elif outcome.text:
            print(outcome.text)
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. piped into head
        sys.stderr.close()
    return outcome.code


def _one_line(exc):
    return " ".join(str(exc).split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
