"""The ``ewr`` dispatcher: every registered subcommand and benchmark resolves to a real entry point."""

from __future__ import annotations

import importlib

import pytest

from agent.cli.main import COMMANDS, main
from bench.cli import BENCHES


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_imports_and_has_its_entry_point(name):
    mod, func, help_ = COMMANDS[name]
    assert callable(getattr(importlib.import_module(mod), func)), f"ewr {name}: {mod}.{func}"
    assert help_


@pytest.mark.parametrize("name", sorted(BENCHES))
def test_every_benchmark_imports(name):
    assert callable(importlib.import_module(BENCHES[name]).main)


def test_usage_and_unknown_command(capsys):
    assert main([]) == 2 and "usage: ewr" in capsys.readouterr().out
    assert main(["--help"]) == 0
    assert main(["fly-to-the-moon"]) == 2
    assert "unknown command 'fly-to-the-moon'" in capsys.readouterr().err
