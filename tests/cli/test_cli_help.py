"""``immhil <command> --help`` exits 0 with usage and an example for every (sub)command.

The commands come from the parser itself (docs/design.md section 5), so a new one is covered.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from immhil.cli import build_parser, main


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


COMMANDS = list(_commands(build_parser()))


def test_the_commands_are_all_there():
    names = {" ".join(c) for c in COMMANDS}
    assert {"sim", "run", "demo", "fake-inverter", "log", "bus check", "montecarlo"} <= names
    assert {"identify", "params check", "params upload", "sensors check", "drive"} <= names
    assert "devices dbc" in names
    # the top level, 15 commands, 7 actions of params/bus/sensors/devices
    assert len(COMMANDS) == 23


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "immhil")
def test_help_exits_0_with_usage_and_an_example(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {' '.join(('immhil', *command))} ")
    assert "Example" in text
    examples = [ln.split() for ln in text.splitlines() if ln.lstrip().startswith("immhil ")]
    if command:  # an example line runs the command itself
        assert any(ex[: 1 + len(command)] == ["immhil", *command] for ex in examples), text


def test_python_m_immhil_cli_help():
    r = subprocess.run(
        [sys.executable, "-m", "immhil.cli", "--help"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: immhil ") and "COMMAND" in r.stdout
