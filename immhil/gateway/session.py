"""One gateway session with a drive: the start-up and, on every way out, the shut-down.

:class:`Session` is the one place that opens the gateway's buses, waits for the nodes with a
deadline, brings the drive up and, however the session ends, does the one right thing for the
drive before it closes the buses (docs/design.md section 2.4):

========================  ===============================================================
how the session ended     what the drive gets (:class:`Ending`)
========================  ===============================================================
no controlword written    nothing: a session that only read (``params verify``, ``sensors
                          check``) leaves the drive as it found it
done                      the cycle ended or ramped down (a signal included), or a signal
                          came between two stages: disable operation, shutdown (CiA 402
                          transitions 5, 8): power stage off, 'ready to switch on'
safe stop                 the loop's quick stop ran: 'disable voltage' unless the drive is in
                          'fault' or 'switch on disabled' (:func:`secure`: transitions 7, 9,
                          10 or 12), which ends in 'switch on disabled'
error                     an exception in any stage, the cycle included: a quick stop by
                          SDO if the drive is still in 'operation enabled' (transition 11:
                          it brakes on its own quick stop ramp), then :func:`secure`
drive gone                a safe stop for a lost node and no heartbeat for
                          :data:`NODE_GONE_S`: nothing can reach it; one warning
========================  ===============================================================

The first stage that a stop request (SIGINT, SIGTERM: :class:`~immhil.signals.StopRequest`)
finds set raises :class:`~immhil.errors.Interrupted`; inside the cycle the loop itself ramps
down. ``on_stage`` is called at the start of every :class:`Stage`; the stage-by-stage tests
raise from it (tests/hil/test_session.py).

No other module writes a shut-down sequence: :func:`disable` and :func:`secure` are the
commands' ``drive disable`` and the identification's power stage off between two experiments.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from immhil.bus.cia402 import (
    CONTROLWORD_DISABLE_VOLTAGE,
    CONTROLWORD_QUICK_STOP,
    CONTROLWORD_SHUTDOWN,
    CONTROLWORD_SWITCH_ON,
    DriveState,
    state_from_statusword,
)
from immhil.bus.sdo import sdo_read, sdo_write
from immhil.bus.target import DEVICE_NAMES, Target
from immhil.errors import BusBusy, BusError, DriveFault, Interrupted, NodeUnreachable

if TYPE_CHECKING:
    import can
    import canopen

    from immhil.config import MachineParams, ScenarioParams
    from immhil.control.controller import Controller
    from immhil.gateway.bringup import Gateway
    from immhil.gateway.loop import LoopOptions, LoopResult
    from immhil.gateway.runlog import RunLogger
    from immhil.signals import StopRequest

log = logging.getLogger(__name__)

__all__ = [
    "NODE_GONE_S",
    "Ending",
    "Session",
    "Stage",
    "disable",
    "open_frame_tap",
    "secure",
    "service_filters",
]

NODE_GONE_S = 1.0
"""A node whose last heartbeat is older than this is gone (its heartbeat period is 0.1 s)."""

LISTEN_S = 0.25
"""How long the session listens before it takes the bus for another master: a SYNC producer
at 1 kHz sends 250 frames meanwhile, a master's SDO or NMT traffic of a bring-up a few."""

QUICK_STOP_WAIT_S = 1.0
"""How long the shut-down after an error waits for the drive's own quick stop ramp to end
before it switches the voltage off (the fake inverter's ramp from full speed takes ~0.2 s)."""

_LOST_NODE = frozenset({"tpdo_loss", "heartbeat_loss", "node_state"})
"""Trip reasons that say the drive itself may be gone."""


class Stage(enum.Enum):
    """The stages of a session, in order; ``on_stage`` is called at the start of each."""

    OPEN = "opening the buses"
    NODES = "waiting for the nodes"
    BRING_UP = "bring-up"
    ENABLE = "enable"
    RUN = "the cycle"
    SHUT_DOWN = "shut-down"


class Ending(enum.Enum):
    """How a session ended: what its shut-down did to the drive (module docstring)."""

    UNTOUCHED = "untouched"
    DONE = "done"
    SAFE_STOP = "safe stop"
    ERROR = "error"
    GONE = "drive gone"


# -- the drive's commands of the shut-down --------------------------------------------------


def drive_state(drive: canopen.RemoteNode) -> DriveState:
    """The drive's CiA 402 state, from its statusword 0x6041 read by SDO."""
    return state_from_statusword(sdo_read(drive, 0x6041))


def disable(drive: canopen.RemoteNode) -> None:
    """CiA 402: disable operation (5), then shutdown (8): power stage off, 'ready to switch
    on', from where an enable needs no fault reset."""
    sdo_write(drive, 0x6040, 0, CONTROLWORD_SWITCH_ON, 2)
    sdo_write(drive, 0x6040, 0, CONTROLWORD_SHUTDOWN, 2)


def secure(drive: canopen.RemoteNode) -> None:
    """After a safe stop: the power stage off without stepping toward 'switched on'. A drive
    in 'fault' or 'switch on disabled' is left alone (a fault needs the operator's fault
    reset); any other state gets 'disable voltage' (CiA 402 transitions 7, 9, 10 or 12), which
    ends in 'switch on disabled'."""
    if drive_state(drive) in (DriveState.FAULT, DriveState.SWITCH_ON_DISABLED):
        return
    sdo_write(drive, 0x6040, 0, CONTROLWORD_DISABLE_VOLTAGE, 2)


def _quick_stop(drive: canopen.RemoteNode, wait_s: float = QUICK_STOP_WAIT_S) -> None:
    """A drive still in 'operation enabled' gets the quick stop command (transition 11) and
    up to ``wait_s`` for its quick stop ramp (it leaves 'quick stop active' by itself with the
    quick stop option codes 1-3; with 5-7 it stays, and :func:`secure` ends it)."""
    if drive_state(drive) is not DriveState.OPERATION_ENABLED:
        return
    sdo_write(drive, 0x6040, 0, CONTROLWORD_QUICK_STOP, 2)
    t_end = time.monotonic() + wait_s
    while drive_state(drive) is DriveState.QUICK_STOP_ACTIVE and time.monotonic() < t_end:
        time.sleep(0.01)


# -- the buses --------------------------------------------------------------------------------


def service_filters(nodes: Sequence[int]) -> list[dict[str, Any]]:
    """CAN filters of the service bus: SDO responses, heartbeats, EMCY and boot-up of
    ``nodes`` only.

    The canopen notifier thread then never wakes for the 5 cyclic frames per millisecond,
    which would compete with the loop thread for the GIL.
    """
    from immhil.bus.cia301 import cob_emcy, cob_heartbeat, cob_sdo_tx

    ids = [f(node) for node in nodes for f in (cob_sdo_tx, cob_heartbeat, cob_emcy)]
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def open_frame_tap(target: Target) -> can.BusABC:
    """The frame log's tap: a plain, unfiltered listener on the target's channel.

    Opened before the gateway's buses, it sees every frame on the bus (the gateway's own, the
    drive's, anyone else's) in the order the bus delivers them; the
    :class:`~immhil.gateway.runlog.RunLogger` it is given to reads it and shuts it down.
    """
    return target.open()


class Session:
    """One session of the gateway with a drive (context manager; module docstring).

    ``with Session(...) as s:`` opens the buses and waits for the nodes; :meth:`bring_up`,
    :meth:`enable`, :meth:`run` and :meth:`disable` work inside; the exit shuts the drive down
    (:class:`Ending`) and closes the buses and the logs, whatever happened.

    Parameters
    ----------
    target
        Bus, channel, EDS files and node ids of the drive (:class:`~immhil.bus.target.Target`).
    machine
        The machine (limits written at bring-up, rated torque of the frames); None for the
        sessions that only read or write parameters (a bring-up then raises ConfigError).
    wait_for
        The nodes that must answer (boot-up or heartbeat) before the session starts.
    node_timeout
        Seconds to wait for them; then :class:`~immhil.errors.NodeUnreachable`.
    sdo_timeout
        canopen's SDO response timeout of the nodes.
    log_dir, frame_log
        With ``log_dir``, a :class:`~immhil.gateway.runlog.RunLogger` over the whole session
        (:attr:`logger`: the frame log ``frame_log`` from a tap opened before the gateway's
        buses and closed after the shut-down, so bring-up and shut-down are in it, in bus
        order; ``cycles.csv`` and ``events.csv`` of :meth:`run`).
    stop
        The stop request of SIGINT/SIGTERM; a stage that finds it set raises
        :class:`~immhil.errors.Interrupted`, the cycle ramps down.
    check_alive
        Called while waiting for the nodes (the fake inverter's
        :meth:`~immhil.gateway.hil.FakeInverterProcess.check_alive`: it raises if the child
        died, instead of waiting out the deadline).
    on_stage
        Called with each :class:`Stage` as it starts (the tests raise from it).
    leave_enabled
        At a normal end leave the drive as it is (``drive enable``); an error still secures.
    """

    def __init__(
        self,
        target: Target,
        machine: MachineParams | None = None,
        *,
        wait_for: Sequence[str] = DEVICE_NAMES,
        node_timeout: float = 10.0,
        sdo_timeout: float = 1.0,
        log_dir: Path | None = None,
        frame_log: str = "frames.log",
        stop: StopRequest | None = None,
        check_alive: Callable[[], None] | None = None,
        on_stage: Callable[[Stage], None] | None = None,
        leave_enabled: bool = False,
        listen_s: float = LISTEN_S,
    ) -> None:
        self.target, self.machine = target, machine
        self.wait_for = tuple(wait_for)
        self.node_timeout, self.sdo_timeout = node_timeout, sdo_timeout
        self.log_dir, self.frame_log = log_dir, frame_log
        self.stop, self.check_alive, self.on_stage = stop, check_alive, on_stage
        self.leave_enabled = leave_enabled
        self.listen_s = listen_s
        self.logger: RunLogger | None = None
        self._gateway: Gateway | None = None
        self._buses: tuple[can.BusABC, ...] = ()
        self.reached = False
        """The nodes answered."""
        self.touched = False
        """A controlword was (or may have been) written: there is something to shut down."""
        self.ending: Ending | None = None
        """How the session ended (set by the exit)."""
        self.final_state: DriveState | None = None
        """The drive's state read after the shut-down (None: not read)."""

    # -- the stages ---------------------------------------------------------------------------
    def _stage(self, stage: Stage) -> None:
        if self.on_stage is not None:
            self.on_stage(stage)
        if self.stop is not None and self.stop.is_set() and stage is not Stage.SHUT_DOWN:
            raise Interrupted(self.stop.signum, stage.value)

    @property
    def gateway(self) -> Gateway:
        """The gateway of the session (bring-up, the cycle, the nodes)."""
        if self._gateway is None:
            raise RuntimeError("the session is not open: use it in a 'with' block")
        return self._gateway

    @property
    def drive(self) -> canopen.RemoteNode:
        """The drive's canopen node."""
        return self.gateway.drive

    @property
    def nodes(self) -> dict[str, canopen.RemoteNode]:
        """``{"drive": node, "sensor": node}`` (canopen remote nodes)."""
        return {"drive": self.gateway.drive, "sensor": self.gateway.sensor}

    @property
    def cyclic(self) -> can.BusABC:
        """The cyclic bus (SYNC out, PDOs; owned by the loop thread during :meth:`run`)."""
        return self.gateway.cyclic

    def __enter__(self) -> Session:
        from immhil.gateway.bringup import Gateway
        from immhil.gateway.runlog import RunLogger

        try:
            self._stage(Stage.OPEN)
            if self.log_dir is not None:  # the tap first: it sees every frame of the session
                self.logger = RunLogger(
                    self.log_dir, self.frame_log, tap=open_frame_tap(self.target)
                )
            filters = service_filters(list(self.target.nodes.values()))
            service = self.target.open(can_filters=filters)
            self._buses = (service,)
            cyclic = self.target.open()
            self._buses = (cyclic, service)
            self._gateway = Gateway(
                service, cyclic, self.target, self.machine, sdo_timeout=self.sdo_timeout
            )
            self._claim_bus()  # before the session's own first frame: the cyclic bus sees it
            self._stage(Stage.NODES)
            self._wait_for_nodes()
            self.reached = True
        except BaseException:
            self._shut_down(self._ending(error=True))  # nothing was touched yet: no command
            self._close()
            raise
        return self

    def _wait_for_nodes(self) -> None:
        gw = self.gateway
        t_end = time.monotonic() + self.node_timeout
        while True:
            try:
                gw.wait_for_nodes(self.wait_for, timeout=min(0.5, self.node_timeout))
                return
            except DriveFault as err:
                if self.check_alive is not None:
                    self.check_alive()
                if self.stop is not None and self.stop.is_set():
                    raise Interrupted(self.stop.signum, Stage.NODES.value) from None
                if time.monotonic() > t_end:
                    t = self.target
                    what = str(err).split(" (", 1)[0]  # "drive node 1 does not answer"
                    raise NodeUnreachable(
                        f"{what} on {t.where()}: no boot-up or heartbeat within --node-timeout "
                        f"{self.node_timeout:g} s; is the fake inverter or the drive running, "
                        f"at --drive-node {t.drive_node} / --sensor-node {t.sensor_node}?"
                    ) from err

    def _claim_bus(self) -> None:
        """When the session opens, before it sends anything: listen :data:`LISTEN_S` on the
        bus for another master (SYNC, the drive's RPDO, NMT, SDO requests to the target's
        nodes: frames only a master sends) and refuse with :class:`~immhil.errors.BusBusy`
        (exit status 4) naming what was seen. A running gateway is not disturbed by this one:
        even an SDO read of a reading command (``drive state``, ``params verify``) would be
        another master's frame to it, which it stops the machine for. Works on any python-can
        bus; done when the session opens (its own SDO requests come later, and the cyclic bus
        sees them)."""
        t = self.target
        ids = {0x000: "NMT", 0x080: "SYNC", 0x200 + t.drive_node: "RPDO of the drive",
               0x600 + t.drive_node: "SDO request to the drive",
               0x600 + t.sensor_node: "SDO request to the sensor"}  # fmt: skip
        if self.machine is not None:  # the target's own SYNC and RPDO ids (its EDS)
            codec = self.gateway.codec
            ids[codec.sync_id], ids[codec.rpdo_id] = "SYNC", "RPDO of the drive"
        seen: dict[int, int] = {}
        bus = self.cyclic
        t_end = time.monotonic() + self.listen_s
        while (left := t_end - time.monotonic()) > 0:
            msg = bus.recv(left)
            if msg is not None and not msg.is_error_frame and msg.arbitration_id in ids:
                seen[msg.arbitration_id] = seen.get(msg.arbitration_id, 0) + 1
        if seen:
            what = ", ".join(f"{n} x {ids[i]} (0x{i:03X})" for i, n in sorted(seen.items()))
            raise BusBusy(
                f"another master is on {t.where()}: {what} in {self.listen_s:g} s; the gateway "
                "does not share the bus with one (stop the other gateway, PLC or tool first)"
            )

    def bring_up(self) -> dict[str, Any]:
        """:meth:`~immhil.gateway.bringup.Gateway.bring_up`: identity, SYNC, PDO mapping,
        limits, mode, NMT operational, 'operation enabled'; returns what it read back."""
        self._stage(Stage.BRING_UP)
        self.touched = True
        return self.gateway.bring_up()

    def enable(self) -> None:
        """CiA 402 to 'operation enabled' (fault reset if needed)."""
        self._stage(Stage.ENABLE)
        self.touched = True
        self.gateway.enable()

    def disable(self) -> None:
        """Power stage off (:func:`disable`), e.g. between two cycles."""
        self.touched = True
        disable(self.drive)

    def fault_reset(self) -> None:
        """CiA 402 fault reset: 'disable voltage', then the rising edge of controlword bit 7
        (transition 15, to 'switch on disabled')."""
        self.touched = True
        self.gateway.fault_reset()

    def run(
        self,
        scenario: ScenarioParams,
        controller: Controller,
        options: LoopOptions | None = None,
        *,
        logger: RunLogger | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> LoopResult:
        """One injection cycle (:meth:`~immhil.gateway.bringup.Gateway.run`), logged to
        ``logger`` (default the session's); the drive must be enabled."""
        self._stage(Stage.RUN)
        self.touched = True
        return self.gateway.run(
            scenario, controller, options, logger=logger or self.logger, stop=self.stop,
            progress=progress,
        )  # fmt: skip

    # -- the way out --------------------------------------------------------------------------
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: Any) -> None:  # fmt: skip
        try:
            try:
                self._stage(Stage.SHUT_DOWN)
            except BaseException:
                self._shut_down(self._ending(error=True))
                raise
            self._shut_down(self._ending(error=exc is not None and
                                         not isinstance(exc, Interrupted)))  # fmt: skip
        finally:
            self._close()

    def _ending(self, *, error: bool) -> Ending:
        if not self.touched:
            return Ending.UNTOUCHED
        mon = self._gateway.monitor if self._gateway is not None else None
        if mon is not None and mon.trip is not None:
            return Ending.SAFE_STOP  # the loop's quick stop ran, whatever came after it
        return Ending.ERROR if error else Ending.DONE

    def _drive_gone(self) -> bool:
        """A safe stop for a lost node with no heartbeat for :data:`NODE_GONE_S`: an SDO to
        the drive would only wait for its time-outs."""
        gw = self._gateway
        trip = gw.monitor.trip if gw is not None and gw.monitor is not None else None
        if gw is None or trip is None or trip.reason.value not in _LOST_NODE:
            return False
        age = gw.heartbeat_age("drive")
        if age is not None and age <= NODE_GONE_S:
            return False
        seen = "never" if age is None else f"{age:.1f} s ago"
        log.warning(
            "the drive is gone (last heartbeat %s): its power stage cannot be switched off "
            "from here; check the drive", seen,
        )  # fmt: skip
        return True

    def _shut_down(self, ending: Ending) -> None:
        """The one shut-down of the drive (module docstring); problems are one log line
        each, never a traceback: the buses and the logs must still close."""
        if not self.reached or ending is Ending.UNTOUCHED:
            self.ending = Ending.UNTOUCHED
            return
        if self._drive_gone():
            self.ending = Ending.GONE
            return
        self.ending = ending
        drive = self.drive
        try:
            if ending is Ending.DONE:
                if not self.leave_enabled:
                    disable(drive)
            else:
                if ending is Ending.ERROR:
                    _quick_stop(drive)
                secure(drive)
            self.final_state = drive_state(drive)
        except Exception as err:  # the drive may have died just now
            log.warning(
                "could not switch the drive's power stage off (%s shut-down): %s; check the "
                "drive", ending.value, err,
            )  # fmt: skip

    def _close(self) -> None:
        if self._gateway is not None:
            self._gateway.close()
        for b in self._buses:
            with contextlib.suppress(BusError, OSError):
                b.shutdown()
        self._buses = ()
        if self.logger is not None:
            self.logger.close()  # after the shut-down: what the tap still holds, then flushed

    def summary(self) -> dict[str, Any]:
        """``{"ending", "state"}`` of the shut-down, for ``metrics.json``."""
        return {
            "ending": None if self.ending is None else self.ending.value,
            "state": None if self.final_state is None else self.final_state.value,
        }
