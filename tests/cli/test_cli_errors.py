"""Every user-error class gives one line on stderr and exit status 2 (docs/design.md section 5).

The real CLI runs in a subprocess, as a user runs it. Without ``--debug`` no traceback may
reach the user; with it the traceback is the point.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from immhil.config import resolve_config


def _cli(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "immhil.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def _error_line(r: subprocess.CompletedProcess, status: int = 2) -> str:
    """The one error line: exit ``status`` (2 usage or config, 4 bus or node not reachable),
    no traceback, the message on a line of its own."""
    assert r.returncode == status, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_missing_config_file_names_the_file(tmp_path):
    missing = tmp_path / "nope" / "machine.yaml"
    line = _error_line(_cli("params", "check", "--machine", str(missing), cwd=tmp_path))
    assert line.startswith("immhil: error:")
    assert str(missing) in line
    assert "no machines config found" in line


def test_unknown_config_name_suggests_the_close_one(tmp_path):
    line = _error_line(_cli("params", "check", "--machine", "defualt", cwd=tmp_path))
    assert "'defualt'" in line
    assert "did you mean 'default'?" in line
    line = _error_line(_cli("sim", "--scenario", "form-injektion", cwd=tmp_path))
    assert "did you mean 'form-injection'?" in line
    line = _error_line(_cli("sim", "--controller", "mpc-papr", cwd=tmp_path))
    assert "did you mean 'mpc-paper'?" in line and "mpc, mpc-paper, soa" in line


def test_invalid_yaml_value_names_file_key_and_value(tmp_path):
    text = resolve_config("machines", "default").read_text()
    assert "  n_max_rpm: 3000.0 " in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("  n_max_rpm: 3000.0 ", "  n_max_rpm: -5 "))
    line = _error_line(_cli("params", "check", "--machine", str(bad), cwd=tmp_path))
    assert str(bad) in line
    assert "drive.n_max_rpm" in line
    assert "-5" in line


def test_unknown_yaml_key_is_a_one_line_error(tmp_path):
    text = resolve_config("machines", "default").read_text()
    bad = tmp_path / "typo.yaml"
    bad.write_text(text.replace("  n_max_rpm: 3000.0 ", "  n_maxx_rpm: 3000.0 "))
    line = _error_line(_cli("params", "check", "--machine", str(bad), cwd=tmp_path))
    assert str(bad) in line and "n_maxx_rpm" in line


def test_wrong_bus_name_lists_the_buses(tmp_path):
    line = _error_line(_cli("bus", "check", "--bus", "locl", cwd=tmp_path))
    assert "'locl'" in line
    assert "did you mean 'local'?" in line
    assert "vcan" in line  # the available ones are listed


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("frobnicate",), "invalid choice: 'frobnicate'"),
        (("sim", "--bogus"), "unrecognized arguments: --bogus"),
        (("sim", "--seed", "one"), "invalid int value: 'one'"),
        (("params",), "the following arguments are required"),
    ],
)
def test_argparse_errors_exit_2(tmp_path, args, needle):
    line = _error_line(_cli(*args, cwd=tmp_path))
    assert needle in line


@pytest.mark.parametrize(
    "args",
    [
        ("drive", "state", "--timeout", "0.3"),
        ("params", "verify", "--timeout", "0.3"),
        ("sensors", "check", "--timeout", "0.3"),
    ],
)
def test_node_not_answering_is_a_one_line_error(tmp_path, args):
    chan = tmp_path / "can"
    chan.mkdir()
    r = _cli(*args, "--bus", "local", "--channel", str(chan), cwd=tmp_path)
    line = _error_line(r, status=4)  # not reachable
    assert "drive node 1 does not answer" in line
    assert str(chan) in line and "0.3 s" in line


def test_bus_check_of_an_empty_bus_is_a_verdict_not_an_error(tmp_path):
    chan = tmp_path / "can"
    chan.mkdir()
    r = _cli(
        "bus", "check", "--bus", "local", "--channel", str(chan), "--timeout", "0.3", cwd=tmp_path
    )
    assert r.returncode == 1  # the check ran; its verdict is negative
    assert "[FAIL] drive   answers" in r.stdout
    assert "Traceback" not in r.stderr


def test_run_against_a_missing_fake_inverter(tmp_path):
    chan = tmp_path / "can"
    chan.mkdir()
    r = _cli(
        "run",
        "--bus",
        "local",
        "--channel",
        str(chan),
        "--lockstep",
        "--node-timeout",
        "0.5",
        cwd=tmp_path,
    )
    line = _error_line(r, status=4)
    assert "does not answer" in line and "--node-timeout 0.5 s" in line
    assert "fake inverter" in line


def test_report_on_a_directory_that_is_not_a_run(tmp_path):
    empty = tmp_path / "not-a-run"
    empty.mkdir()
    line = _error_line(_cli("report", str(empty), cwd=tmp_path))
    assert str(empty) in line and "cycles.csv" in line


def test_debug_shows_the_traceback(tmp_path):
    r = _cli("--debug", "params", "check", "--machine", "defualt", cwd=tmp_path)
    assert r.returncode != 0
    assert "Traceback" in r.stderr
    assert "ConfigError" in r.stderr and "did you mean 'default'?" in r.stderr


def _parsers(parser, path=("immhil",)):
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def test_every_subcommand_help_has_an_example():
    from immhil.cli import build_parser

    seen = []
    for path, p in _parsers(build_parser()):
        seen.append(" ".join(path))
        text = p.format_help()
        assert "Example" in text, f"{' '.join(path)} --help has no example"
        if len(path) > 1:  # the example shows the command itself
            assert " ".join(path) in (p.epilog or ""), " ".join(path)
    for cmd in (
        "immhil params download",
        "immhil params upload",
        "immhil params verify",
        "immhil sensors check",
        "immhil bus check",
        "immhil run",
        "immhil demo",
    ):
        assert cmd in seen


def test_a_misspelt_name_gets_a_did_you_mean_whatever_its_case(tmp_path):
    line = _error_line(_cli("sim", "--controller", "MPC", "--json", cwd=tmp_path))
    assert "did you mean 'mpc'?" in line


def _bomb_machine(tmp_path: Path) -> Path:
    """The default machine with ``m_s_kg`` an alias bomb of 9 levels (9^9 scalars)."""
    items = ["&a0 [x, x, x, x, x, x, x, x, x]"]
    items += [f"&a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    text = resolve_config("machines", "default").read_text(encoding="utf-8")
    path = tmp_path / "bomb.yaml"
    path.write_text(text.replace("  m_s_kg: 194.0 ", f"  m_s_kg: [{', '.join(items)}] "))
    return path


def test_an_alias_bomb_is_one_short_line(tmp_path):
    """Before: 2.3 GB, 35-50 s and a MemoryError traceback (the message printed the value)."""
    path = _bomb_machine(tmp_path)
    line = _error_line(_cli("params", "check", "--machine", str(path), cwd=tmp_path))
    assert str(path) in line and "expand to more than 100000" in line and len(line) < 400


def test_a_5_mb_config_is_one_short_line(tmp_path):
    text = resolve_config("machines", "default").read_text(encoding="utf-8")
    path = tmp_path / "big.yaml"
    values = ", ".join(["1.0"] * 1_250_000)
    path.write_text(text.replace("  m_s_kg: 194.0 ", f"  m_s_kg: [{values}] "))
    line = _error_line(_cli("params", "check", "--machine", str(path), cwd=tmp_path))
    assert "larger than 256 KiB" in line and len(line) < 400


def _scenario_file(tmp_path: Path, name: str, **changes: object) -> Path:
    import yaml

    raw = yaml.safe_load(resolve_config("scenarios", "form-injection").read_text())
    raw.update(changes)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def test_sim_refuses_a_start_outside_the_stroke(tmp_path):
    """``x_start_mm: 400`` with a 150 mm stroke: before, accepted, and exit 0."""
    path = _scenario_file(tmp_path, "far", x_start_mm=400.0)
    line = _error_line(_cli("sim", "--scenario", str(path), "--controller", "soa", cwd=tmp_path))
    assert "key 'x_start_mm', value 400.0" in line and "screw.x_max_mm = 150" in line


def test_run_refuses_a_horizon_the_cycle_time_does_not_allow(tmp_path):
    """N = 10000 tripped the drive's watchdog at cycle 1; now refused before the bus opens."""
    import yaml

    raw = yaml.safe_load(resolve_config("controllers", "mpc").read_text())
    raw["mpc"]["N"] = 10000
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    chan = tmp_path / "can"
    chan.mkdir()
    r = _cli("run", "--bus", "local", "--channel", str(chan), "--controller", str(path),
             "--lockstep", "--node-timeout", "0.5", cwd=tmp_path)  # fmt: skip
    line = _error_line(r)  # 2, not 4: the bus was never opened
    assert "key 'mpc.N', value 10000" in line and "N <= 100" in line


@pytest.mark.slow
def test_sim_exits_1_when_the_cycle_does_not_complete(tmp_path):
    """A screw told to stand still never reaches the switch-over: 10 s fill time-out."""
    path = _scenario_file(
        tmp_path, "stand", velocity_profile=[[120.0, 0.0], [0.0, 0.0]],
        packing_profile=[[0.0, 30.0], [0.1, 30.0]],
    )  # fmt: skip
    r = _cli("-q", "sim", "--scenario", str(path), "--controller", "soa", "--no-noise",
             "--json", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1, r.stderr[-2000:]
    assert "note: the cycle did not complete (fill_timeout)" in r.stderr
    import json

    m = json.loads(r.stdout)
    assert m["completed"] is False and m["stop_reason"] == "fill_timeout"
