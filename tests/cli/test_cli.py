"""The dispatcher: help, unknown commands, error-to-exit-code contract."""

from __future__ import annotations

import argparse
import sys
import types

import pytest

from softsense import cli
from softsense.errors import FormatError


def test_help_lists_every_registered_command(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["no-such-command"])
    assert exc.value.code == 2


def test_every_registered_command_resolves():
    for name, (target, _) in cli.COMMANDS.items():
        configure, run = cli._resolve(target)
        parser = argparse.ArgumentParser(prog=name)
        configure(parser)  # must not raise
        assert callable(run)


def test_softsense_error_becomes_one_message_and_exit_2(monkeypatch, capsys):
    mod = types.ModuleType("softsense_fake_cmd")

    def configure(p):
        p.add_argument("path")

    def run(args):
        raise FormatError(args.path, "not numeric", line=7, expected="a number")

    mod.configure, mod.run = configure, run
    monkeypatch.setitem(sys.modules, "softsense_fake_cmd", mod)
    monkeypatch.setitem(cli.COMMANDS, "fake", ("softsense_fake_cmd", "fake"))
    assert cli.main(["fake", "x.csv"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "x.csv, line 7: not numeric (expected a number)" in err
