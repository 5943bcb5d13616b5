"""Every command of ``efficientfuser`` (the table in efficientfuser/cli.py) names a function that
imports, and a parser can be built from its signature."""

from __future__ import annotations

import importlib

import pytest

from efficientfuser import cli


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_command_target_imports_and_gets_a_parser(name):
    module, _, function = cli.COMMANDS[name].partition(":")
    target = getattr(importlib.import_module(module), function, None)
    assert callable(target), f"{name}: {cli.COMMANDS[name]} is not a function"
    parser, chosen = cli.build_parser(name.split(" "))
    assert chosen is target
    with pytest.raises(SystemExit) as done:
        parser.parse_args([*name.split(" "), "--help"])
    assert done.value.code == 0


def test_the_command_table_names_each_target_once():
    assert len(set(cli.COMMANDS.values())) == len(cli.COMMANDS)
