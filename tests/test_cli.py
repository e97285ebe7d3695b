"""The ``mpcot`` entry point: help, version, command dispatch and bad input."""

from __future__ import annotations

import importlib.util

import pytest

from mpcot_rl import cli


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == "mpcot-rl 0.1.0"


def test_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_is_rejected(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as err:
        cli.main(["no-such-command"])
    assert err.value.code == 2
    assert "no-such-command" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_command_module_has_the_cli_protocol(name: str) -> None:
    module_name = cli.COMMANDS[name][0]
    assert importlib.util.find_spec(module_name) is not None, f"{module_name} is missing"
    module = importlib.import_module(module_name)
    assert callable(module.add_arguments)
    assert callable(module.run)
