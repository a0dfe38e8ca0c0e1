"""HIL orchestration: the fake-inverter child process and one gateway run against a drive.

Used by ``immhil run``, ``immhil demo`` and the HIL tests. The fake inverter always runs as a
separate process (as a real drive is a separate device); :class:`FakeInverterProcess` starts
it and makes sure it ends on every exit path.
"""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import threading
import time
from contextlib import nullcontext
from pathlib import Path

from immhil.bus.busconfig import BusConfig, open_bus
from immhil.bus.cia301 import cob_emcy, cob_heartbeat, cob_sdo_tx
from immhil.errors import BusError, DriveFault, NodeUnreachable
from immhil.gateway.bringup import Gateway
from immhil.gateway.loop import LoopOptions
from immhil.gateway.runlog import RunLogger
from immhil.rt import normal_scheduling, off_the_inverter

log = logging.getLogger(__name__)


class FakeInverterProcess:
    """``python -m immhil.emulator.fake_inverter`` as a child process (context manager).

    Parameters
    ----------
    bus
        Bus config name or path.
    machine, mold
        Names or paths of the emulated machine and mold.
    channel
        Override of the bus channel (tests use a private directory).
    seed, delay_cycles, record
        Passed through to the fake inverter.
    sync_timeout_ms
        The drive's SYNC watchdog. Lockstep runs have no wall-clock guarantee between two
        SYNCs (virtual time), so they pass a generous value; real time keeps the default.
    cpu, poll, policy
        Overrides of the child's real-time placement (``--cpu N``, ``--poll``/``--block``,
        ``--policy``); None each: the child decides (:func:`immhil.rt.decide`: with two CPUs
        or more it busy-polls as SCHED_OTHER on the first one, with one CPU it blocks).
    realtime, spin
        Deprecated: ``--realtime`` (= ``policy="fifo", poll=False``) and ``--spin``
        (= ``poll=True``).
    """

    def __init__(
        self,
        bus: str,
        machine: str,
        mold: str,
        *,
        channel: str | None = None,
        seed: int | None = 0,
        delay_cycles: int | None = None,
        record: Path | None = None,
        sync_timeout_ms: float | None = None,
        cpu: int | None = None,
        poll: bool | None = None,
        policy: str | None = None,
        realtime: bool = False,
        spin: bool = False,
        extra: list[str] | None = None,
    ) -> None:
        cmd = [
            sys.executable,
            "-m",
            "immhil.emulator.fake_inverter",
            "--bus",
            str(bus),
            "--machine",
            str(machine),
            "--mold",
            str(mold),
        ]
        if channel is not None:
            cmd += ["--channel", str(channel)]
        if seed is not None:
            cmd += ["--seed", str(seed)]
        if delay_cycles is not None:
            cmd += ["--delay-cycles", str(delay_cycles)]
        if record is not None:
            cmd += ["--record", str(record)]
        if sync_timeout_ms is not None:
            cmd += ["--sync-timeout-ms", str(sync_timeout_ms)]
        if cpu is not None:
            cmd += ["--cpu", "any" if cpu < 0 else str(cpu)]
        if poll is not None:
            cmd += ["--poll" if poll else "--block"]
        if policy is not None:
            cmd += ["--policy", str(policy)]
        if realtime:
            cmd += ["--realtime"]
        if spin:
            cmd += ["--spin"]
        self.cmd = cmd + list(extra or [])
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> FakeInverterProcess:
        self.proc = subprocess.Popen(
            self.cmd,
            preexec_fn=normal_scheduling,  # not the parent's SCHED_FIFO / CPU pinning
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        return self

    def check_alive(self) -> None:
        """Raise :class:`DriveFault` with the child's stderr if it has exited."""
        if self.proc is not None and self.proc.poll() is not None:
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise DriveFault(
                f"the fake inverter exited with status {self.proc.returncode}: "
                f"{err.strip()[-2000:]}"
            )

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, wait, SIGKILL if needed; returns the exit status."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout)
        for f in (p.stdout, p.stderr):
            if f is not None:
                f.close()
        return p.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()


def service_filters(drive_node: int = 1, sensor_node: int = 2) -> list[dict]:
    """CAN filters of the service bus: SDO responses, heartbeats, EMCY and boot-up only.

    The canopen notifier thread then never wakes for the 5 cyclic frames per millisecond,
    which would compete with the loop thread for the GIL.
    """
    ids = []
    for node in (drive_node, sensor_node):
        ids += [cob_sdo_tx(node), cob_heartbeat(node), cob_emcy(node)]
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def open_gateway_buses(
    cfg: BusConfig, channel: str | None = None, drive_node: int = 1, sensor_node: int = 2
):
    """The service and the cyclic bus of the gateway on the same channel."""
    kw = {} if channel is None else {"channel": channel}
    service = open_bus(cfg, can_filters=service_filters(drive_node, sensor_node), **kw)
    try:
        cyclic = open_bus(cfg, **kw)
    except BusError:
        service.shutdown()
        raise
    return service, cyclic


def open_frame_tap(cfg: BusConfig, channel: str | None = None):
    """The frame log's tap: a plain, unfiltered listener on the gateway's channel.

    Opened before the gateway's buses, it sees every frame on the bus (the gateway's own, the
    drive's, anyone else's) in the order the bus delivers them; the
    :class:`~immhil.gateway.runlog.RunLogger` it is given to reads it and shuts it down.
    """
    kw = {} if channel is None else {"channel": channel}
    return open_bus(cfg, **kw)


def run_hil(
    cfg: BusConfig,
    machine: object,
    scenario: object,
    controller: object,
    *,
    lockstep: bool,
    out_dir: Path | None,
    channel: str | None = None,
    frame_log: str = "frames.log",
    stop: threading.Event | None = None,
    node_timeout: float = 10.0,
    realtime_sched: bool = True,
    placement: object | None = None,
    progress=None,
    fake: FakeInverterProcess | None = None,
    safety: object | None = None,
    lockstep_timeout_s: float = 2.0,
    devices_dir: Path | None = None,
    drive_node: int = 1,
    sensor_node: int = 2,
) -> dict:
    """Bring the drive up, run one injection cycle, shut the drive down; returns metrics.

    Logs go to ``out_dir`` (frame log ``frame_log``, ``cycles.csv``, ``events.csv``; the
    caller writes ``metrics.json``): the frame log is read from a tap opened before the
    gateway's buses and closed after the drive is disabled, so bring-up (NMT, SDO), heartbeats,
    EMCY, the cycle, the ramp-down and the disable are all in it, in bus order;
    ``metrics["frame_log"]`` says where it is, how many frames and how many error frames
    (receiver overruns of the tap) it holds. The drive is left with its power stage off
    ('ready to switch on') on every exit path that can reach it; the logs are closed and
    flushed on every exit path. ``safety`` is the :class:`~immhil.config.SafetyParams` of
    the supervision (default: the built-in defaults); ``metrics["safety"]["stop_reason"]``
    says whether and why the gateway stopped the machine. ``devices_dir``, ``drive_node`` and
    ``sensor_node`` describe the target (its ``drive.eds`` and ``sensor.eds``, default immhil's
    own, nodes 1 and 2): the bring-up writes the PDO mapping of
    :func:`~immhil.gateway.bringup.gateway_codec` for it (``metrics["bring_up"]["pdos"]``
    is what it read back). ``placement`` (:class:`immhil.rt.Placement`) places the loop
    thread with ``realtime_sched`` (None: the default decision, ``LoopOptions.placement``);
    in real time the run's other threads (the log writer) stay off the CPU the fake inverter
    polls on (:func:`immhil.rt.off_the_inverter`).
    """
    away = off_the_inverter(placement) if realtime_sched and not lockstep else nullcontext([])
    with away as notes:  # the log writer and the other threads, off the poller's CPU
        for note in notes:
            log.warning("real time: %s", note)
        logger = None
        if out_dir is not None:  # the tap first: it sees every frame of the gateway's buses
            logger = RunLogger(out_dir, frame_log, tap=open_frame_tap(cfg, channel))
        buses: tuple = ()
        gw = None
        reached = False  # the nodes answered: the drive is there to be disabled on the way out
        try:
            service, cyclic = open_gateway_buses(cfg, channel, drive_node, sensor_node)
            buses = (cyclic, service)
            gw = Gateway(
                service, cyclic, machine, drive_node=drive_node, sensor_node=sensor_node,
                devices_dir=devices_dir,
            )  # fmt: skip
            t_end = time.monotonic() + node_timeout
            while True:
                try:
                    gw.wait_for_nodes(timeout=0.5)
                    break
                except DriveFault as err:
                    if fake is not None:
                        fake.check_alive()
                    if time.monotonic() > t_end:
                        raise NodeUnreachable(
                            f"{err} and not within --node-timeout {node_timeout:g} s: is the fake "
                            f"inverter or the drive on bus '{cfg.name}' (channel "
                            f"{channel or cfg.channel}) running?"
                        ) from err
            reached = True
            warm_up = getattr(controller, "warm_up", None)
            if warm_up is not None:
                warm_up()  # JIT / cache load before the drive is enabled and SYNC supervised
            info = gw.bring_up()
            opts = LoopOptions(
                lockstep=lockstep, realtime_sched=realtime_sched, safety=safety,
                lockstep_timeout_s=lockstep_timeout_s, placement=placement,
            )  # fmt: skip
            res = gw.run(scenario, controller, opts, logger=logger, stop=stop, progress=progress)
            metrics = res.metrics
            metrics["bring_up"] = info
        finally:
            if gw is not None:
                tripped = gw.monitor is not None and gw.monitor.trip is not None
                if reached:
                    _shut_down(gw, tripped)
                gw.close()
            for b in buses:
                b.shutdown()
            if logger is not None:
                logger.close()  # after the disable: what the tap still holds, then flushed
        if logger is not None:
            metrics["frame_log"] = logger.summary()
        return metrics


NODE_GONE_S = 1.0
"""A node whose last heartbeat is older than this is gone (its heartbeat period is 0.1 s)."""


_LOST_NODE = frozenset({"tpdo_loss", "heartbeat_loss", "node_state"})


def _shut_down(gw: Gateway, tripped: bool) -> None:
    """Power stage off at the end of a run: 'disable' after a normal end, 'secure' after a
    safe stop; nothing if the safe stop was for a lost node and the drive is gone (no
    heartbeat for :data:`NODE_GONE_S`): an SDO to it would only wait for its time-outs.
    Problems are one log line each, never a traceback."""
    trip = gw.monitor.trip if gw.monitor is not None else None
    age = gw.heartbeat_age("drive")
    lost = trip is not None and trip.reason.value in _LOST_NODE
    if lost and (age is None or age > NODE_GONE_S):
        seen = "never" if age is None else f"{age:.1f} s ago"
        log.warning(
            "the drive is gone (last heartbeat %s): its power stage cannot be switched off "
            "from here; check the drive", seen,
        )  # fmt: skip
        return
    try:
        if tripped:
            gw.secure()  # leave it where the quick stop put it, power stage off
        else:
            gw.disable()
    except Exception as err:  # the drive may have died just now; the logs must still close
        log.warning("could not switch the drive's power stage off: %s", err)


def write_metrics(metrics: dict, out_dir: Path) -> Path:
    """``metrics.json`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    p = out_dir / "metrics.json"
    p.write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    return p
