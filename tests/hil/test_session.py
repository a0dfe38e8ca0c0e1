"""Every way out of a gateway session leaves the drive safe (immhil.gateway.session).

Stage by stage, an exception is raised (and, in other rows, SIGINT is sent) from the session's
``on_stage`` hook or from inside the cycle, against a fake-inverter process of its own, for a
HIL run, an identification and the commissioning commands alike. The verdict is the drive's
own: the CiA 402 state and the torque of the last row of the fake inverter's ``--record``,
written when the fake inverter exits (after the gateway has gone), not anything the gateway
says about itself.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml
from hilspy import Wrapped

from immhil.bus.busconfig import load_bus
from immhil.bus.cia402 import state_from_statusword
from immhil.bus.target import Target
from immhil.commissioning import identify as idf
from immhil.commissioning.checks import drive_command, params_command, sensor_check
from immhil.config import load_machine, load_scenario
from immhil.control.controller import Measurement
from immhil.control.factory import build_controller
from immhil.errors import Interrupted
from immhil.gateway.hil import run_hil
from immhil.gateway.loop import LoopOptions
from immhil.gateway.session import Ending, Session, Stage
from immhil.signals import StopRequest, stop_on_signals
from immhil.testing.hil import FakeInverterHandle

pytestmark = pytest.mark.slow

ON = "ready to switch on"  # disabled after a normal end: power stage off
OFF = "switch on disabled"  # secured after a trip or an error, and the state at power-on


class Boom(RuntimeError):
    """The exception the rows raise."""


def _short_scenario(tmp: Path) -> str:
    """form-injection from 40 mm with 0.1 s of packing: ~350 cycles."""
    src = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "form-injection.yaml"
    sc = yaml.safe_load(src.read_text())
    sc.update(name="form-injection-short", x_start_mm=40.0,
              packing_profile=[[0.0, 30.0], [0.1, 30.0]])  # fmt: skip
    path = tmp / "short.yaml"
    path.write_text(yaml.safe_dump(sc))
    return str(path)


def _final(record: Path) -> tuple[str, float]:
    """The drive's CiA 402 state and torque [Nm] in the last row of the record."""
    with record.open() as f:
        rows = list(csv.DictReader(f))
    assert rows, "the fake inverter wrote no record"
    last = rows[-1]
    return state_from_statusword(int(last["statusword"])).value, float(last["tau_el_Nm"])


class _Faulty(Wrapped):
    """A controller that does ``act()`` in the step of cycle ``k`` (a bug, a Ctrl-C)."""

    def __init__(self, inner, k: int, act: Callable[[], None]) -> None:
        super().__init__(inner)
        self.k, self.act = k, act

    def step(self, m: Measurement) -> float:
        if m.k == self.k:
            self.act()
        return self.inner.step(m)


def _raise() -> None:
    raise Boom("injected")


def _sigint(stop: StopRequest) -> Callable[[], None]:
    def send() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.wait(2.0)  # the handler ran: the request is set

    return send


def _at(stage: Stage, act: Callable[[], None], nth: int = 1) -> Callable[[Stage], None]:
    seen = {"n": 0}

    def hook(s: Stage) -> None:
        if s is stage:
            seen["n"] += 1
            if seen["n"] == nth:
                act()

    return hook


@pytest.fixture
def bench(fake_inverter):
    """A fake inverter of its own (the ``fake_inverter`` fixture's: lockstep watchdog, a
    record, a private channel), up once its heartbeat is on the bus."""
    made: list[FakeInverterHandle] = []

    def start(mold: str = "plate") -> tuple[Target, FakeInverterHandle]:
        fake = fake_inverter(mold=mold, seed=0)
        made.append(fake)
        target = Target(load_bus("local"), channel=fake.channel)
        bus = target.open()  # its heartbeat: it is up, its signal handlers and record open
        try:
            deadline = time.monotonic() + 120.0
            while time.monotonic() < deadline:
                fake.process.check_alive()
                msg = bus.recv(0.5)
                if msg is not None and msg.arbitration_id == 0x700 + target.drive_node:
                    break
            else:
                pytest.fail("the fake inverter sent no heartbeat within 120 s")
        finally:
            bus.shutdown()
        return target, fake

    def final() -> tuple[str, float]:
        for fake in made:
            assert fake.stop() == 143  # it ended on SIGTERM by itself, its record closed
        return _final(made[-1].record)

    return start, final


# -- a HIL run -----------------------------------------------------------------------------------

RUN_ROWS = [
    # (id, where: stage or "cycle", what: "raise" | "signal" | None, ending, final state)
    ("done", None, None, Ending.DONE, ON),
    ("trip", "trip", None, Ending.SAFE_STOP, OFF),
    ("raise-open", Stage.OPEN, "raise", Ending.UNTOUCHED, OFF),
    ("raise-nodes", Stage.NODES, "raise", Ending.UNTOUCHED, OFF),
    ("raise-bring-up", Stage.BRING_UP, "raise", Ending.UNTOUCHED, OFF),
    ("raise-run", Stage.RUN, "raise", Ending.ERROR, OFF),
    ("raise-cycle", "cycle", "raise", Ending.ERROR, OFF),
    ("raise-shut-down", Stage.SHUT_DOWN, "raise", Ending.ERROR, OFF),
    ("signal-nodes", Stage.NODES, "signal", Ending.UNTOUCHED, OFF),
    ("signal-bring-up", Stage.BRING_UP, "signal", Ending.UNTOUCHED, OFF),
    ("signal-run", Stage.RUN, "signal", Ending.DONE, ON),
    ("signal-cycle", "cycle", "signal", Ending.DONE, ON),
    ("signal-shut-down", Stage.SHUT_DOWN, "signal", Ending.DONE, ON),
]


@pytest.mark.parametrize(("where", "what", "ending", "state"),
                         [r[1:] for r in RUN_ROWS], ids=[r[0] for r in RUN_ROWS])  # fmt: skip
def test_a_hil_run_leaves_the_drive_safe(bench, tmp_path, where, what, ending, state):
    start, final = bench
    target, fake = start()
    machine = load_machine("default")
    sc = load_scenario(_short_scenario(tmp_path))
    ctrl = build_controller("soa", machine, sc)
    with stop_on_signals() as stop:
        act = _raise if what == "raise" else _sigint(stop)
        hook = _at(where, act) if isinstance(where, Stage) else None
        if where == "cycle":
            ctrl = _Faulty(ctrl, 150, act)
        elif where == "trip":
            ctrl = _Faulty(ctrl, 150, lambda: None)
            ctrl.step = lambda m: float("nan")  # three invalid setpoints: controller_invalid
        session = Session(target, machine, log_dir=tmp_path / "run", stop=stop,
                          check_alive=fake.process.check_alive, on_stage=hook)  # fmt: skip
        try:
            m = run_hil(session, sc, ctrl, LoopOptions(lockstep=True))
        except (Boom, Interrupted) as err:
            assert what is not None, err
            assert isinstance(err, Boom) == (what == "raise")
            m = None
    assert session.ending is ending
    if m is not None:
        assert m["shut_down"]["ending"] == ending.value
        assert m["completed"] == (where in (None, Stage.SHUT_DOWN))  # a signal after the end
    got, tau = final()
    assert got == state
    assert tau == 0.0  # the power stage is off either way


# -- an identification --------------------------------------------------------------------------

ID_ROWS = [
    ("done", None, None, 1, Ending.DONE, ON),
    ("raise-bring-up", Stage.BRING_UP, "raise", 1, Ending.UNTOUCHED, OFF),
    ("raise-second-experiment", Stage.RUN, "raise", 2, Ending.ERROR, OFF),
    ("raise-enable", Stage.ENABLE, "raise", 1, Ending.ERROR, OFF),
    ("raise-shut-down", Stage.SHUT_DOWN, "raise", 1, Ending.ERROR, OFF),
    ("signal-second-experiment", Stage.RUN, "signal", 2, Ending.DONE, ON),
]


@pytest.mark.parametrize(("where", "what", "nth", "ending", "state"),
                         [r[1:] for r in ID_ROWS], ids=[r[0] for r in ID_ROWS])  # fmt: skip
def test_an_identification_leaves_the_drive_safe(bench, tmp_path, where, what, nth, ending,
                                                 state):  # fmt: skip
    start, final = bench
    target, fake = start("melt-cushion")
    machine = load_machine("default")
    step = idf.default_experiments(machine)[-1]  # the speed steps: 0.5 s each
    exps = (step, dataclasses.replace(step, name="speed-step-2"))
    with stop_on_signals() as stop:
        act = _raise if what == "raise" else _sigint(stop)
        hook = _at(where, act, nth) if where is not None else None
        session = Session(target, machine, stop=stop, check_alive=fake.process.check_alive,
                          on_stage=hook)  # fmt: skip
        try:
            records = idf.run_experiments(session, exps, out_dir=tmp_path / "id")
            assert what is None and len(records) == 2
        except (Boom, Interrupted) as err:
            assert isinstance(err, Boom) == (what == "raise"), err
    assert session.ending is ending
    got, tau = final()
    assert got == state
    assert tau == 0.0


# -- the commissioning commands -----------------------------------------------------------------


def test_drive_enable_leaves_it_enabled_and_an_error_on_the_way_secures_it(bench, tmp_path):
    start, final = bench
    target, fake = start()
    assert drive_command(target, "enable")["state"] == "operation enabled"
    assert drive_command(target, "state")["state"] == "operation enabled"  # left as asked
    with pytest.MonkeyPatch.context() as mp:  # the same command, failing at its shut-down
        real = Session.__init__

        def failing(self, *a, **kw):
            real(self, *a, **kw, on_stage=_at(Stage.SHUT_DOWN, _raise))

        mp.setattr(Session, "__init__", failing)
        with pytest.raises(Boom):
            drive_command(target, "enable")
    got, tau = final()
    assert got == OFF and tau == 0.0


@pytest.mark.parametrize("command", ["params verify", "sensors check"])
def test_a_reading_command_that_fails_leaves_the_drive_as_it_was(bench, tmp_path, command):
    start, final = bench
    target, fake = start()
    machine = load_machine("default")
    drive_command(target, "enable")  # the drive is running: a reading command keeps it so
    with pytest.MonkeyPatch.context() as mp:
        real = Session.__init__

        def failing(self, *a, **kw):
            real(self, *a, **kw, on_stage=_at(Stage.SHUT_DOWN, _raise))

        mp.setattr(Session, "__init__", failing)
        with pytest.raises(Boom):
            if command == "params verify":
                params_command(target, "verify", machine)
            else:
                sensor_check(target, machine, duration=0.1)
    got, _ = final()
    assert got == "operation enabled"  # no controlword written: nothing was shut down


def test_a_session_that_never_reached_the_nodes_says_where_it_looked(tmp_path):
    chan = tmp_path / "can"
    chan.mkdir()
    target = Target(load_bus("local"), channel=str(chan), drive_node=5, sensor_node=6)
    s = Session(target, load_machine("default"), node_timeout=0.3)
    with pytest.raises(Exception, match=r"drive node 5 does not answer on bus 'local'") as e:
        s.__enter__()
    assert "--node-timeout 0.3 s" in str(e.value) and "--drive-node 5" in str(e.value)
    assert s.ending is Ending.UNTOUCHED and not s.reached
