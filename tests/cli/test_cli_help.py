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


def _parser_of(command: tuple[str, ...]) -> argparse.ArgumentParser:
    parser = build_parser()
    for name in command:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "immhil")
def test_every_option_states_its_default_at_most_once(command):
    """``(default: 1) (default: 1)`` and ``(default: the scenario's mold) (default: None)``
    were in ``--help``: a help that says its default gets none appended, None is never
    shown."""
    parser = _parser_of(command)
    formatter = parser._get_formatter()
    for action in parser._actions:
        if not action.help or action.help == argparse.SUPPRESS:
            continue
        text = formatter._expand_help(action)
        assert "(default: None)" not in text, (action.dest, text)
        assert text.count("(default") <= 1, (action.dest, text)


@pytest.mark.parametrize(
    ("args", "usage", "suggestion"),
    [
        (["sim", "--seeed", "3"], "usage: immhil sim ", "did you mean --seed?"),
        (["run", "--lokstep"], "usage: immhil run ", "did you mean --lockstep?"),
        (["params", "check", "--mashine", "x"], "usage: immhil params check ",
         "did you mean --machine?"),
        (["report", "a", "b"], "usage: immhil report ", None),
    ],
)  # fmt: skip
def test_a_mistyped_option_gets_its_command_usage_and_a_suggestion(
    args, usage, suggestion, capsys
):
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage), err  # not the top-level usage, which names no option
    (line,) = [ln for ln in err.splitlines() if "error:" in ln]
    assert "unrecognized arguments: " in line
    if suggestion:
        assert line.endswith(suggestion)
    else:
        assert "did you mean" not in line


def test_demo_realtime_says_its_placement_first(capsys, monkeypatch, tmp_path):
    """The README promises the placement line for ``immhil demo --realtime``: it is the
    first line, before any test runs (here the run itself is replaced by an error)."""
    import immhil.experiments.demo as demo
    from immhil.errors import ConfigError

    def no_run(*args, **kwargs):
        raise ConfigError("not run in this test")

    monkeypatch.setattr(demo, "run_demo", no_run)
    assert main(["demo", "--realtime", "--out", str(tmp_path / "d")]) == 2
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("real time: fake inverter ") and "; gateway loop " in first


def test_the_docs_give_the_exit_statuses_of_the_table():
    """docs/faults.md said ``immhil run`` returns 0 on SIGINT: its line of statuses, the
    README's and the design's table are those of EXIT_STATUS_HELP (130/143 for signals)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    faults = " ".join((root / "docs" / "faults.md").read_text().split())
    assert (
        "Exit status of `immhil run`: 0 cycle done, 1 cycle not completed, 2 usage or "
        "configuration error, 3 safe stop, 4 bus or node not reachable"
    ) in faults
    assert "130/143 interrupted by SIGINT/SIGTERM" in faults
    assert "ready to switch on, 130 / 143" in faults  # the SIGINT / SIGTERM row of the table
    readme = " ".join((root / "README.md").read_text().split())
    assert "130/143 interrupted by SIGINT/SIGTERM" in readme
    design = (root / "docs" / "design.md").read_text()
    assert "| 130 / 143 | interrupted by SIGINT / SIGTERM" in design
