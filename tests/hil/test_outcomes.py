"""Every way a run ends, as a script sees it: exit status, last line, metrics.json (issue 15).

The commands run as subprocesses against the fake-inverter process over a private socket-bus
channel, and are interrupted, starved of their drive or left alone:

- SIGINT and SIGTERM of ``immhil run`` (lockstep and real time): 130 / 143, the last line says
  "interrupted", ``metrics.json`` has ``completed: false`` and ``stop_reason: "signal"``;
- three signals within 10 ms end the run just the same (the handlers take no lock), with the
  status of one of them and a last line that names it;
- no drive on the bus: status 4 within the node timeout, one line, a metrics.json that says
  the run failed;
- the drive killed mid-run: a safe stop (3) for the lost node, no traceback, and no SDO
  waiting for the dead drive ("the drive is gone");
- ``immhil log`` ends with 0 on signals, with its file complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
from hilspy import long_scenario

from immhil.testing.hil import FakeInverterHandle

SCENARIO = "form-injection"  # 2.8 s of cycle time


def _immhil(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "immhil", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _send(p: subprocess.Popen, sigs: list[int]) -> None:
    """The signals in a row, 3 ms apart (three of them within 10 ms)."""
    for s in sigs:
        p.send_signal(s)
        time.sleep(0.003)


def _statuses(sigs: list[int]) -> set[int]:
    """The exit statuses a run may end with after ``sigs``: the first one's, and with more
    than one signal any of them. Signals 3 ms apart reach a process that the host did not
    schedule in between (a loaded CI machine) in no order it can observe: the kernel hands the
    second to another thread, whose handler writes the wakeup fd first (CI: SIGINT, SIGTERM,
    SIGINT ended a demo with 143). What must hold is that the status is one of them and the
    last line names the same signal (docs/design.md section 5)."""
    return {128 + s for s in sigs}


def _named(last: str) -> int:
    """The exit status the outcome line's ``interrupted by SIGxxx`` stands for."""
    for s in (signal.SIGINT, signal.SIGTERM):
        if f"interrupted by {s.name}" in last:
            return 128 + s
    raise AssertionError(f"no signal named in {last!r}")


def _wait_for_cycles(out: Path, proc: subprocess.Popen, rows: int = 200) -> None:
    """Until cycles.csv has ``rows`` rows (the cycle is running)."""
    deadline = time.monotonic() + 120
    csv = out / "cycles.csv"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"ended early: {proc.returncode} {proc.communicate()}")
        if csv.exists() and csv.read_text().count("\n") > rows:
            return
        time.sleep(0.02)
    raise AssertionError("the cycle never started")


def _signalled_run(
    fake_inverter: Callable[..., FakeInverterHandle], tmp_path: Path, sigs: list[int], *mode: str
) -> tuple[int, str, str, dict]:
    # no record: its CSV row per SYNC is time a real-time fake inverter does not have here
    chan = fake_inverter(seed=0, record=False).channel
    out = tmp_path / "run"
    p = _immhil(
        "run", "--bus", "local", "--channel", chan, "--scenario", long_scenario(tmp_path),
        "--controller", "mpc", "--out", str(out), *mode,
    )  # fmt: skip
    _wait_for_cycles(out, p)
    _send(p, sigs)
    stdout, stderr = p.communicate(timeout=60)
    return p.returncode, stdout, stderr, json.loads((out / "metrics.json").read_text())


@pytest.mark.parametrize(
    ("sigs", "status"),
    [
        ([signal.SIGINT], 130),
        ([signal.SIGTERM], 143),
        ([signal.SIGTERM, signal.SIGINT, signal.SIGTERM], 143),  # three within 10 ms
    ],
    ids=["sigint", "sigterm", "three-signals"],
)
def test_an_interrupted_lockstep_run_says_so(fake_inverter, tmp_path, sigs, status):
    code, stdout, stderr, m = _signalled_run(fake_inverter, tmp_path, sigs, "--lockstep")
    assert code in _statuses(sigs), stderr
    assert len(sigs) > 1 or code == status, stderr
    assert "Traceback" not in stderr
    last = stdout.strip().splitlines()[-1]
    assert last.startswith("outcome: interrupted by SIG"), last
    assert _named(last) == code, last
    assert m["completed"] is False and m["stop_reason"] == "signal"
    assert m["safety"]["stop_reason"] is None  # no trip: a controlled ramp-down
    assert 200 < m["cycles"] < 20000


TOLERANT = """\
name: tolerant
max_missing: 100000
missing_window: 100
max_missing_rate: 0.99
max_overruns: 100000
heartbeat_timeout_ms: 5000
p_trip_bar: 1000
"""
"""Safety limits that a loaded 2-core machine cannot trip in real time: the test is about the
signal, not about the machine's timing (the pressure trip too: a long held burst while filling
trips the blind worst case, the pump's flow into a blocked screw)."""


@pytest.mark.realtime
def test_an_interrupted_real_time_run_says_so(fake_inverter, tmp_path):
    safety = tmp_path / "tolerant.yaml"
    safety.write_text(TOLERANT)
    code, stdout, stderr, m = _signalled_run(
        fake_inverter, tmp_path, [signal.SIGINT], "--safety", str(safety)
    )
    assert code == 130, stderr
    assert stdout.strip().splitlines()[-1].startswith("outcome: interrupted by SIGINT")
    assert m["completed"] is False and m["stop_reason"] == "signal"


def test_no_drive_is_unreachable_within_the_node_timeout(tmp_path):
    chan = str(tmp_path / "can")
    os.mkdir(chan)
    out = tmp_path / "run"
    p = _immhil(
        "run", "--bus", "local", "--channel", chan, "--scenario", SCENARIO, "--lockstep",
        "--out", str(out), "--node-timeout", "1",
    )  # fmt: skip
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 4, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("immhil: error: drive node 1 does not answer on bus 'local'")
    assert "no boot-up or heartbeat within --node-timeout 1 s" in lines[-1]
    assert "Traceback" not in stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False and m["stop_reason"] == "NodeUnreachable"


def test_a_drive_killed_mid_run_is_a_safe_stop_without_traceback(fake_inverter, tmp_path):
    fake = fake_inverter(seed=0)
    out = tmp_path / "run"
    p = _immhil(
        "run", "--bus", "local", "--channel", fake.channel, "--scenario",
        long_scenario(tmp_path), "--controller", "mpc", "--out", str(out), "--lockstep",
    )  # fmt: skip
    _wait_for_cycles(out, p)
    fake.process.proc.kill()  # the raw process: a drive gone without a word
    stdout, stderr = p.communicate(timeout=60)
    assert fake.stop() == -9  # it died of the SIGKILL (by the test: no teardown failure)
    assert p.returncode == 3, stderr
    assert "Traceback" not in stderr
    assert "the drive is gone" in stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["safety"]["stop_reason"] in ("tpdo_loss", "heartbeat_loss")
    assert m["stop_reason"] == m["safety"]["stop_reason"] and m["completed"] is False
    assert stdout.strip().splitlines()[-1].startswith("outcome: SAFE STOP in cycle")


def test_log_ends_cleanly_on_repeated_signals(tmp_path):
    chan = str(tmp_path / "can")
    os.mkdir(chan)
    path = tmp_path / "bus.log"
    p = _immhil("log", "--bus", "local", "--channel", chan, str(path))
    bus = can.Bus(interface="immhil_unix", channel=chan)
    try:
        deadline = time.monotonic() + 60
        while not bus.peers and time.monotonic() < deadline:  # the logger is on the bus
            time.sleep(0.05)
        for i in range(50):
            bus.send(can.Message(arbitration_id=0x181, data=[i], is_extended_id=False))
        time.sleep(0.5)
        _send(p, [signal.SIGINT, signal.SIGTERM, signal.SIGINT])
        stdout, stderr = p.communicate(timeout=30)
    finally:
        bus.shutdown()
    assert p.returncode == 0, stderr
    assert "logged 50 frames" in stdout + stderr
    assert [m.data[0] for m in can.LogReader(str(path))] == list(range(50))


def test_fake_inverter_ends_on_any_number_of_signals(tmp_path):
    """Three signals within 10 ms (the handler takes no lock: it cannot deadlock on itself)."""
    chan = str(tmp_path / "can")
    os.mkdir(chan)
    for sigs in ([signal.SIGTERM] * 3, [signal.SIGINT, signal.SIGTERM, signal.SIGINT]):
        p = _immhil(
            "fake-inverter", "--bus", "local", "--channel", chan, "--machine", "default",
            "--mold", "plate",
        )  # fmt: skip
        bus = can.Bus(interface="immhil_unix", channel=chan)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:  # its boot-up: the handlers are installed
                msg = bus.recv(0.2)
                if msg is not None and msg.arbitration_id in (0x701, 0x702):
                    break
            _send(p, sigs)
            stdout, stderr = p.communicate(timeout=30)
        finally:
            bus.shutdown()
        assert p.returncode == 128 + sigs[0], stderr  # the first signal's status
        assert f"fake inverter: stopped by {sigs[0].name} after" in stdout + stderr
        assert "Traceback" not in stderr


@pytest.mark.parametrize(
    ("sigs", "status"),
    [([signal.SIGINT], 130), ([signal.SIGINT, signal.SIGTERM, signal.SIGINT], 130)],
    ids=["sigint", "three-signals"],
)
def test_an_interrupted_demo_says_its_results_are_partial(tmp_path, sigs, status):
    out = tmp_path / "demo"
    p = _immhil("demo", "--out", str(out))
    deadline = time.monotonic() + 180
    csv = out / "form-injection" / "cycles.csv"
    while time.monotonic() < deadline and p.poll() is None:
        if csv.exists() and csv.read_text().count("\n") > 200:
            break
        time.sleep(0.05)
    _send(p, sigs)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode in _statuses(sigs), stderr
    assert len(sigs) > 1 or p.returncode == status, stderr
    assert "Traceback" not in stderr
    last = stdout.strip().splitlines()[-1]
    assert last.startswith("partial results in"), last
    assert _named(last) == p.returncode, last
    assert "PARTIAL: the demo was interrupted" in (out / "report.md").read_text()


def test_ctrl_c_in_a_terminal_reaches_the_demo_alone(tmp_path):
    """A terminal's Ctrl-C signals the whole foreground process group: the fake inverter
    child stopped too, while the demo still switched the drive off by SDO ("could not switch
    the drive's power stage off ... No SDO response", a fault that was none). The child has a
    group of its own: the demo ramps down, switches the drive off (ready to switch on), then
    stops the child (SIGTERM, 143)."""
    out = tmp_path / "demo"
    p = subprocess.Popen(
        [sys.executable, "-m", "immhil", "demo", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        csv = out / "form-injection" / "cycles.csv"
        while time.monotonic() < deadline and p.poll() is None:
            if csv.exists() and csv.read_text().count("\n") > 200:
                break
            time.sleep(0.05)
        os.killpg(p.pid, signal.SIGINT)  # as the terminal sends it
        stdout, stderr = p.communicate(timeout=120)
    finally:  # nothing of the group outlives a failed test
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, stderr
    assert "could not switch" not in stderr and "ERROR" not in stderr, stderr[-2000:]
    m = json.loads((out / "form-injection" / "metrics.json").read_text())
    assert m["stop_reason"] == "signal" and m["fake_inverter_exit"] == 143
    from immhil.bus.cia402 import DriveState, state_from_statusword

    last = (out / "form-injection" / "plant.csv").read_text().strip().splitlines()[-1]
    assert last.endswith(",exit")
    statusword = int(last.split(",")[4])  # cycle, k, t_s, sync_counter, statusword, ...
    assert state_from_statusword(statusword) is DriveState.READY_TO_SWITCH_ON


def test_the_fake_inverter_child_ends_with_its_parent(tmp_path):
    """Out of the gateway's process group, the child still ends when its parent dies, even
    by SIGKILL (the parent-death signal: SIGTERM)."""
    code = (
        "import sys, time\n"
        "from immhil.gateway.hil import FakeInverterProcess\n"
        f"f = FakeInverterProcess('local', 'default', 'plate', channel={str(tmp_path)!r})\n"
        "f.__enter__(); print(f.proc.pid, flush=True); time.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    alive = True
    try:
        assert os.getpgid(child) == child != os.getpgid(parent.pid)  # a group of its own
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 60
        while alive and time.monotonic() < deadline:
            try:
                with open(f"/proc/{child}/stat") as f:
                    alive = f.read().split(")")[-1].split()[0] != "Z"  # a zombie has exited
            except FileNotFoundError:
                alive = False
            time.sleep(0.1)
    finally:  # whatever failed, neither process outlives the test
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child, signal.SIGKILL)
    assert not alive, "the fake inverter outlived its parent"


def test_the_readmes_fault_example_gives_what_it_promises(tmp_path):
    """README: fake inverter with --faults tpdo-loss, lockstep run -> SAFE STOP in cycle 310."""
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    fi_line = next(ln for ln in readme.splitlines() if "--faults tpdo-loss" in ln)
    run_line = next(ln for ln in readme.splitlines() if "runs/faulty" in ln)
    promise = run_line.split("# -> ")[1].strip()
    chan = str(tmp_path / "can")
    os.mkdir(chan)
    fi_args = fi_line.split("#")[0].split()[1:] + ["--channel", chan]
    fi_args[fi_args.index("faults.csv")] = str(tmp_path / "faults.csv")
    run_args = run_line.split("#")[0].split()[1:] + ["--channel", chan]
    run_args[run_args.index("runs/faulty")] = str(tmp_path / "faulty")
    fake = _immhil(*fi_args)
    try:
        p = _immhil(*run_args)
        stdout, stderr = p.communicate(timeout=300)
    finally:
        fake.send_signal(signal.SIGTERM)
        fake.communicate(timeout=30)
    assert p.returncode == 3, stderr
    assert promise in stdout, (promise, stdout[-1500:])


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
