"""Every CLI option has help text that states its default, and parse errors have one prefix."""

import argparse

import pytest

from lurie_cert.cli import build_parser, main


def _subparsers():
    parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    raise AssertionError("no subcommands")


def test_every_option_has_help_with_its_default():
    missing = []
    for name, sub in _subparsers().items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction) or not action.option_strings:
                continue
            flag = f"{name} {action.option_strings[-1]}"
            text = action.help or ""
            if not text.strip():
                missing.append(f"{flag}: no help")
                continue
            has_default = action.default not in (None, False, argparse.SUPPRESS)
            if has_default and "default" not in text and not action.required:
                missing.append(f"{flag}: default {action.default!r} not stated")
            if action.required and "required" not in text:
                missing.append(f"{flag}: required, not stated")
    assert not missing, "\n".join(missing)


def test_parse_errors_have_one_prefix(capsys):
    assert main(["build", "examples/paper.toml"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lurie-cert: error: build: ") and err.count("lurie-cert") == 1, err
    assert main([]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("lurie-cert") == 1, err


@pytest.mark.parametrize("command", ["condense", "evaluate", "certify", "synthesize", "build", "export",
                                     "recover", "verify", "example"])
def test_help_of_every_command_runs(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    assert "usage: lurie-cert" in capsys.readouterr().out
