"""What the plugin's fixtures do: a fake inverter of the test's own, a gateway run as ``immhil
run`` does it, and the result a test asserts on (docs/testing.md).

The run is ``immhil run`` itself (:func:`immhil.cli.main`, in the test's process): the same
name lookup (shipped names, the user's ``./configs/``, a path), the same exit statuses, the
same run directory. Nothing here is a second implementation of the gateway.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from immhil.gateway.hil import FakeInverterProcess

__all__ = ["FakeInverterHandle", "HilResult", "run_gateway", "start_fake_inverter"]

LOCKSTEP_SYNC_TIMEOUT_MS = 10000.0
"""The drive's SYNC watchdog the fixtures set for lockstep runs: virtual time has no bound
between two SYNCs, and a loaded CI machine may pause a process for longer than the drive's
100 ms default (real-time runs keep the default)."""

TIMING_KEYS = ("deadline_misses", "tpdo_timeouts", "tpdo_late", "rpdo_late", "sync_late")
"""The machine's timing of a real-time run, as :attr:`HilResult.timing` reports it."""


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def _options(options: Mapping[str, Any]) -> list[str]:
    """``{"node_timeout": 5, "no_noise": True}`` -> ``["--node-timeout", "5", "--no-noise"]``."""
    out: list[str] = []
    for key, value in options.items():
        if value is None or value is False:
            continue
        out.append(_option(key))
        if value is not True:
            out.append(str(value))
    return out


@dataclass
class FakeInverterHandle:
    """A fake-inverter process on a private channel (the ``fake_inverter`` fixture's).

    Attributes
    ----------
    channel
        Its channel: ``can.Bus(interface="immhil_unix", channel=handle.channel)`` listens in.
    bus
        What ``--bus`` takes for it (``"local"``, or the bus file given).
    record
        The CSV of the true plant states it writes (``--record``; its last row is the drive's
        state at exit); None when started with ``record=False``.
    fault_log
        The CSV of the faults it injected, None without a fault plan.
    process
        The raw :class:`~immhil.gateway.hil.FakeInverterProcess`: ``process.proc`` is the
        ``Popen`` (for a test that signals it itself), ``process.check_alive`` what a
        :class:`~immhil.gateway.session.Session` takes as ``check_alive``.
    """

    channel: str
    bus: str
    record: Path | None
    fault_log: Path | None
    process: FakeInverterProcess
    private: bool = False
    """The channel is a directory of its own, removed by :meth:`stop`."""
    _stopped: bool = field(default=False, repr=False)

    @property
    def alive(self) -> bool:
        """Whether the process still runs."""
        p = self.process.proc
        return p is not None and p.poll() is None

    def stop(self) -> int:
        """SIGTERM and wait (SIGKILL after 10 s); returns its exit status (143: it ended on
        the SIGTERM by itself, the table of ``immhil --help``)."""
        self._stopped = True
        status = self.process.stop()
        if self.private:
            shutil.rmtree(self.channel, ignore_errors=True)
        return -1 if status is None else status

    def stderr(self) -> str:
        """What it wrote on stderr (its lines and its stop line): after :meth:`stop`, or
        once it died; "" while it runs."""
        p = self.process.proc
        if p is not None and p.stderr is not None and not p.stderr.closed:
            return p.stderr.read() if p.poll() is not None else ""
        return self.process.stderr_text

    def check(self) -> None:
        """Raise AssertionError if the process died on its own (not by :meth:`stop`)."""
        p = self.process.proc
        if not self._stopped and p is not None and p.poll() is not None:
            err = p.stderr.read() if p.stderr is not None and not p.stderr.closed else ""
            raise AssertionError(
                f"the fake inverter died on its own with exit status {p.returncode}: "
                f"{err.strip()[-2000:]}"
            )


def start_fake_inverter(
    root: Path,
    *,
    machine: str = "default",
    mold: str = "plate",
    faults: str | None = None,
    devices: str | None = None,
    drive_node: int | None = None,
    sensor_node: int | None = None,
    bus: str = "local",
    channel: str | None = None,
    lockstep: bool = True,
    record: bool = True,
    **options: Any,
) -> FakeInverterHandle:
    """Start a fake inverter with its channel, record and fault log under ``root``.

    Names and paths as ``immhil fake-inverter`` takes them; ``options`` are further options of
    it (``seed=3`` -> ``--seed 3``). ``channel``: a channel the caller made (listeners already
    on it), kept by :meth:`FakeInverterHandle.stop`; None: on ``bus="local"`` a private one
    removed by it, on other buses the bus file's. With ``lockstep`` (the default) the drive's
    SYNC watchdog is :data:`LOCKSTEP_SYNC_TIMEOUT_MS` unless ``sync_timeout_ms`` is given, and
    it does not pace (``--no-pace``) unless ``pace`` is given: lockstep SYNCs keep no pace, and a
    pacer runs as SCHED_FIFO on the CPU a real-time run beside it paces on.
    ``record=False`` writes no record: a CSV row per SYNC is time the fake inverter spends in
    its cycle, which a real-time run on a loaded machine may not have.
    """
    root.mkdir(parents=True, exist_ok=True)
    # a channel of its own, short: AF_UNIX socket paths have 107 bytes (a test's tmp_path is
    # often longer); removed by stop()
    private = channel is None and bus == "local"
    if private:
        channel = tempfile.mkdtemp(prefix="immhil-")
    record_path = root / "plant.csv" if record else None
    fault_log = root / "faults.csv" if faults is not None else None
    extra = _options({"devices": devices, "drive_node": drive_node, "sensor_node": sensor_node})
    if faults is not None:
        extra += ["--faults", str(faults), "--fault-log", str(fault_log)]
    sync_timeout = options.pop("sync_timeout_ms", LOCKSTEP_SYNC_TIMEOUT_MS if lockstep else None)
    # lockstep SYNCs have no pace to keep: as SCHED_FIFO 51 a lockstep fake inverter took
    # 30-60 % of the pacing CPU from the real-time runs beside it (docs/realtime.md)
    pace = options.pop("pace", False if lockstep else None)
    extra += _options(options)
    proc = FakeInverterProcess(
        bus, machine, mold, channel=channel, seed=None, record=record_path,
        sync_timeout_ms=sync_timeout, pace=pace, extra=extra,
    ).__enter__()  # fmt: skip
    from immhil.bus.busconfig import load_bus

    ch = channel if channel is not None else str(load_bus(bus).channel)
    return FakeInverterHandle(ch, bus, record_path, fault_log, proc, private=private)


@dataclass(frozen=True)
class HilResult:
    """What one ``hil_run`` did.

    Attributes
    ----------
    exit_status
        ``immhil run``'s exit status (0 done, 1 not completed, 2 usage or config error, 3 safe
        stop, 4 bus or node not reachable, 5 output not writable, 130/143 interrupted).
    completed
        The injection cycle ran to its end (``metrics.json`` ``completed``).
    stop_reason
        Why the run ended early: the safe stop's trip reason (``tpdo_loss``, ...), else
        ``metrics.json``'s ``stop_reason``; None when it completed.
    metrics
        ``metrics.json`` as a dict (empty if the run wrote none).
    events
        The rows of ``events.csv`` as dicts (``cycle``, ``kind``, ``detail``).
    cycles
        The run record: column name as in ``cycles.csv`` -> values (edge units, as the file).
    out
        The run directory.
    output
        What the command printed (its lines for a human).
    fake_inverter_exit
        The fake inverter's exit status (143: stopped by SIGTERM as it should).
    """

    exit_status: int
    completed: bool
    stop_reason: str | None
    metrics: dict[str, Any]
    events: list[dict[str, str]]
    cycles: dict[str, np.ndarray]
    out: Path
    output: str = ""
    fake_inverter_exit: int | None = None

    @property
    def stop_cycle(self) -> int | None:
        """The cycle of the safe stop, None without one."""
        return (self.metrics.get("safety") or {}).get("stop_cycle")

    @property
    def timing(self) -> dict[str, Any]:
        """The machine's timing of a real-time run: deadline misses, TPDO time-outs, late
        TPDOs, late RPDOs, late SYNCs, the receive latency p99 [us] (all 0 in lockstep)."""
        m = self.metrics
        out = {k: m.get(k, 0) for k in TIMING_KEYS}
        out["rx_latency_p99_us"] = (m.get("timing") or {}).get("rx_latency_p99_us")
        return out

    def describe(self) -> str:
        """A few lines for a failing assertion: status, outcome, stop, the last events."""
        lines = [f"exit status {self.exit_status}, completed {self.completed}"]
        if self.stop_reason:
            lines.append(f"stop: {self.stop_reason} in cycle {self.stop_cycle}")
        detail = (self.metrics.get("safety") or {}).get("stop_detail")
        if detail:
            lines.append(f"detail: {detail}")
        for e in self.events[-5:]:
            lines.append(f"event: cycle {e.get('cycle')} {e.get('kind')}: {e.get('detail')}")
        tail = [ln for ln in self.output.splitlines() if ln.strip()][-3:]
        lines += [f"output: {ln}" for ln in tail]
        lines.append(f"run directory: {self.out}")
        return "\n  ".join(lines)

    def expect(self, status: int = 0, *, stop_reason: str | None = None) -> HilResult:
        """Assert the exit status (and the trip reason); the failure shows :meth:`describe`.
        Returns the result, so ``hil_run(...).expect(3, stop_reason="tpdo_loss")`` reads."""
        if self.exit_status != status or (
            stop_reason is not None and self.stop_reason != stop_reason
        ):
            want = f"exit status {status}" + (f", stop {stop_reason}" if stop_reason else "")
            raise AssertionError(f"expected {want}; got\n  {self.describe()}")
        return self


def _read_events(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _read_cycles(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    header, body = rows[0], [r for r in rows[1:] if len(r) == len(rows[0])]
    data = np.array(body, dtype=float).reshape(len(body), len(header))
    return {name: data[:, i].copy() for i, name in enumerate(header)}


@contextlib.contextmanager
def _captured() -> Iterator[io.StringIO]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        yield buf


def run_gateway(
    fake: FakeInverterHandle,
    out: Path,
    *,
    scenario: str,
    controller: str = "mpc",
    machine: str = "default",
    safety: str | None = None,
    devices: str | None = None,
    drive_node: int | None = None,
    sensor_node: int | None = None,
    realtime: bool = False,
    **run_options: Any,
) -> HilResult:
    """``immhil run`` against ``fake`` into ``out`` (lockstep unless ``realtime``); the
    fake inverter is stopped after it, on every exit. ``run_options`` are further options of
    ``immhil run`` (``node_timeout=5``, ``frame_log="frames.asc"``)."""
    from immhil.cli import main

    argv = ["-q", "run", "--bus", fake.bus, "--channel", fake.channel, "--scenario", scenario,
            "--controller", controller, "--machine", machine, "--out", str(out)]  # fmt: skip
    argv += _options({"safety": safety, "devices": devices, "drive_node": drive_node,
                      "sensor_node": sensor_node, "lockstep": not realtime})  # fmt: skip
    argv += _options(run_options)
    try:
        fake.check()
        with _captured() as printed:
            try:
                status = main(argv)
            except SystemExit as err:  # argparse: a bad option (its message is on stderr)
                status = err.code if isinstance(err.code, int) else 2
    finally:
        fake_exit = fake.stop()
    metrics_path = out / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    trip = (metrics.get("safety") or {}).get("stop_reason")
    completed = bool(metrics.get("completed"))
    reason = trip or (None if completed else metrics.get("stop_reason"))
    return HilResult(
        exit_status=status, completed=completed, stop_reason=reason, metrics=metrics,
        events=_read_events(out / "events.csv"), cycles=_read_cycles(out / "cycles.csv"),
        out=out, output=printed.getvalue(), fake_inverter_exit=fake_exit,
    )  # fmt: skip
