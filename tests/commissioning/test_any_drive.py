"""Every command that talks to a drive, against a drive at node 5 that is not immhil's own
(issue 27), each as a user runs it (``python -m immhil.cli ... --devices vendor --drive-node 5
--sensor-node 6``), against two stand-ins:

* ``standin``: a drive written with the canopen library only (tests/standin.py:
  ``canopen.LocalNode`` from the vendor EDS at nodes 5 and 6, a minimal CiA 402 state
  machine, synchronous PDOs, no plant);
* ``fake-inverter``: ``immhil fake-inverter --devices vendor --drive-node 5 --sensor-node 6``.

Each test prints its table of commands and outcomes (``pytest -s``).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from standin import StandInDrive

pytestmark = pytest.mark.slow  # processes on the bus, as tests/commissioning/test_commissioning.py

TARGET = ["--bus", "local", "--devices", "vendor", "--drive-node", "5", "--sensor-node", "6"]

# (command, arguments, exit status against the stand-in, against the fake inverter, what the
# output must say): in this order (enable before disable)
COMMANDS: tuple[tuple[str, tuple[str, ...], int, int, str], ...] = (
    ("bus check", ("bus", "check", "--timeout", "10"), 0, 0, "verdict: OK"),
    ("drive state", ("drive", "state", "--timeout", "10"), 0, 0, "switch on disabled"),
    ("drive enable", ("drive", "enable", "--timeout", "10"), 0, 0, "-> operation enabled"),
    ("drive disable", ("drive", "disable", "--timeout", "10"), 0, 0, "-> ready to switch on"),
    ("drive fault-reset", ("drive", "fault-reset", "--timeout", "10"), 0, 0, "drive:"),
    ("params verify", ("params", "verify", "--machine", "default"), 0, 0, "verdict: OK"),
    ("params upload", ("params", "upload"), 0, 0, "drive node 5"),
    ("params download", ("params", "download", "--machine", "default"), 0, 0, "verdict: OK"),
    ("sensors check", ("sensors", "check", "--timeout", "10"), 0, 0, "verdict: OK"),
    ("log --decode", ("log", "--decode", "--duration", "1", "{tmp}/bus.log"), 0, 0,
     "'nmt_state'"),
    # no plant behind the stand-in: the screw never moves, the supervision stops the machine
    ("run --lockstep", ("run", "--lockstep", "--out", "{tmp}/run"), 3, 0, "outcome:"),
)  # fmt: skip


def _cli(channel: str, args: tuple[str, ...], tmp: Path) -> subprocess.CompletedProcess:
    argv = [a.format(tmp=tmp) for a in args]
    return subprocess.run(
        [sys.executable, "-m", "immhil.cli", "-q", *argv, *TARGET, "--channel", channel],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def _run_all(channel: str, column: int, tmp: Path, label: str) -> list[str]:
    table, wrong = [], []
    for name, args, *want, text in COMMANDS:
        r = _cli(channel, args, tmp)
        expected = want[column]
        out = r.stdout + r.stderr
        lines = [ln.strip() for ln in out.splitlines() if ln.strip()] or [""]
        said = next((ln for ln in reversed(lines) if text in ln), lines[-1])
        table.append(f"  {label:<14} immhil {name:<18} exit {r.returncode}: {said[:110]}")
        if r.returncode != expected or text not in out:
            wrong.append(f"{name}: exit {r.returncode}, expected {expected} and {text!r}:\n{out}")
    print("\n" + "\n".join(table))
    assert not wrong, "\n".join(wrong)
    return table


@pytest.fixture
def standin() -> Iterator[StandInDrive]:
    # a short channel of its own (AF_UNIX socket paths have 107 bytes)
    with StandInDrive(tempfile.mkdtemp(prefix="immhil-standin-")) as drive:
        yield drive


def test_every_command_against_a_canopen_stand_in_drive(standin, tmp_path):
    _run_all(standin.channel, 0, tmp_path, "standin")
    # the bring-up of 'run' wrote immhil's mapping and SYNC counter into the stand-in
    assert standin.syncs > 1000 and standin.counter != 0
    # the safe stop's shut-down: 'disable voltage' (docs/design.md section 2.4)
    assert standin.state == "switch on disabled"


def test_every_command_against_the_vendor_fake_inverter(fake_inverter, tmp_path):
    handle = fake_inverter(
        seed=0, record=False, devices="vendor", drive_node=5, sensor_node=6
    )  # lockstep: the SYNC watchdog relaxed for 'run --lockstep'
    _run_all(handle.channel, 1, tmp_path, "fake-inverter")


IDENTIFY = ("identify", "--no-progress", "--out", "{tmp}/identify")


def test_identify_against_both_stand_ins(standin, fake_inverter, tmp_path):
    """The identification: against the stand-in (no plant) its second experiment refuses the
    screw that did not move with the pressure (exit 2, 'is the nozzle closed?'); against the
    vendor fake inverter with the closed nozzle it fits the parameters (exit 0)."""
    r = _cli(standin.channel, IDENTIFY, tmp_path / "standin")
    assert r.returncode == 2 and "is the nozzle closed?" in r.stderr, r.stdout + r.stderr
    handle = fake_inverter(
        seed=0, record=False, devices="vendor", drive_node=5, sensor_node=6,
        mold="melt-cushion", sync_timeout_ms=120000,
    )  # fmt: skip
    r = _cli(handle.channel, IDENTIFY, tmp_path / "fake")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "| beta_p (4) | bar |" in r.stdout
    print("\n  standin        immhil identify exit 2\n  fake-inverter  immhil identify exit 0")
