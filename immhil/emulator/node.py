"""One emulated CANopen node: SDO server, EMCY, heartbeat, NMT slave and fixed PDO layout.

Per node, python-canopen's :class:`canopen.LocalNode` with the EDS object dictionary
(``devices/drive.eds``, ``devices/sensor.eds``) is the SDO server (expedited and segmented)
and the EMCY producer, and its NMT slave produces boot-up and heartbeat (0x1017, writable);
the heartbeat frames are sent from the fake inverter's receive loop, not from python-can
threads (:class:`LoopNetwork`). The NMT state machine itself is
:class:`immhil.bus.cia402.NmtStateMachine` (canopen's lacks the resets and the service gating,
see :mod:`immhil.bus.cia402`): SDO in PRE-OPERATIONAL and OPERATIONAL, PDOs only in
OPERATIONAL, EMCY not in STOPPED (docs/design.md section 3).

PDO communication and mapping objects, 0x1005 and 0x1019 are fixed by the EDS (the frame
codec is compiled from it): a write that keeps the EDS layout is accepted (so a master's usual
PDO configuration sequence works), the COB-ID "PDO invalid" bit 31 and a mapping count of 0
switch a PDO off and back on; any other value aborts with 0x06090030
(:meth:`CanopenNode.write_comm`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
from canopen import LocalNode, Network
from canopen.objectdictionary import ODVariable

from immhil.bus.cia402 import (
    NmtCommand,
    NmtReset,
    NmtService,
    NmtState,
    NmtStateMachine,
    NmtTransition,
)
from immhil.emulator.aborts import ABORT_RANGE, abort
from immhil.errors import ConfigError

__all__ = ["CanopenNode", "LoopNetwork", "PeriodicFrame", "Pdo"]

logger = logging.getLogger(__name__)

_NMT_CODES = {
    NmtState.OPERATIONAL: int(NmtCommand.START_REMOTE_NODE),
    NmtState.STOPPED: int(NmtCommand.STOP_REMOTE_NODE),
    NmtState.PRE_OPERATIONAL: int(NmtCommand.ENTER_PRE_OPERATIONAL),
}


class PeriodicFrame:
    """A periodic frame (the heartbeat) sent from the fake inverter's receive loop.

    Has the interface of :class:`canopen.network.PeriodicMessageTask` that canopen's NMT
    slave uses (``update``, ``stop``).
    """

    def __init__(
        self, network: LoopNetwork, can_id: int, data: bytes, period: float, now: float
    ) -> None:
        self.network = network
        self.can_id = can_id
        self.data = bytes(data)
        self.period = float(period)
        self.due = now  # the first frame goes out at once, as python-can's tasks do

    def update(self, data: bytes) -> None:
        self.data = bytes(data)

    def stop(self) -> None:
        self.network.remove_periodic(self)


class LoopNetwork(Network):
    """A canopen network whose periodic frames are sent by the owner's loop, not by threads.

    python-can's thread-based cyclic tasks are not joined on ``stop()``: a heartbeat thread
    could still be inside ``bus.send`` when the bus shuts down. Sending the heartbeat from
    the fake inverter's own receive loop (:meth:`run_periodic`, called at least every
    ``poll_s``) avoids that, needs no thread, and follows the injected clock.
    """

    def __init__(self, bus: can.BusABC, clock: Callable[[], float]) -> None:
        super().__init__(bus)
        self._clock = clock
        self._periodic: list[PeriodicFrame] = []
        self.tx_errors = 0

    def send_periodic(  # type: ignore[override]
        self, can_id: int, data: bytes, period: float, remote: bool = False
    ) -> PeriodicFrame:
        task = PeriodicFrame(self, can_id, data, period, self._clock())
        self._periodic.append(task)
        return task

    def remove_periodic(self, task: PeriodicFrame) -> None:
        if task in self._periodic:
            self._periodic.remove(task)

    def run_periodic(self, now: float) -> None:
        """Send the periodic frames that are due at ``now``."""
        for task in self._periodic:
            if now >= task.due:
                task.due += task.period
                if task.due <= now:  # after a stall: no burst, start again from now
                    task.due = now + task.period
                try:
                    self.send_message(task.can_id, task.data)
                except can.CanError:
                    self.tx_errors += 1
                    if self.tx_errors == 1:
                        logger.warning("periodic frame 0x%03X not sent", task.can_id)


class Pdo:
    """Communication and mapping parameters of one PDO as the EDS fixes them."""

    def __init__(self, od: Any, comm_index: int, map_index: int) -> None:
        self.comm_index = comm_index
        self.map_index = map_index
        comm = od[comm_index]
        mapping = od[map_index]
        self.comm_defaults = {sub: int(comm[sub].default) for sub in comm.subindices}
        self.map_defaults = {sub: int(mapping[sub].default) for sub in mapping.subindices}
        self.cob_id = self.comm_defaults[1] & 0x7FF
        self.valid = not self.comm_defaults[1] & 0x80000000
        self.mapped = self.map_defaults[0] != 0

    @property
    def active(self) -> bool:
        """True if the PDO is valid (COB-ID bit 31 clear) and mapped."""
        return self.valid and self.mapped

    def reset(self) -> None:
        """Back to the EDS defaults (NMT reset)."""
        self.valid = not self.comm_defaults[1] & 0x80000000
        self.mapped = self.map_defaults[0] != 0

    def check_write(self, index: int, subindex: int, value: int) -> None:
        """Validate a write to the PDO's objects and apply the valid/mapped flags."""
        if index == self.comm_index:
            default = self.comm_defaults.get(subindex)
            if subindex == 1:
                # bits 0-29: COB-ID and frame format fixed; bit 30 (RTR) may differ
                if value & 0x3FFFFFFF != default & 0x3FFFFFFF:
                    raise abort(ABORT_RANGE, f"0x{index:04X}sub1: COB-ID is fixed by the EDS")
                self.valid = not value & 0x80000000
                return
            if value != default:
                raise abort(ABORT_RANGE, f"0x{index:04X}sub{subindex}: fixed by the EDS")
            return
        default = self.map_defaults.get(subindex)
        if subindex == 0:
            if value not in (0, default):
                raise abort(ABORT_RANGE, f"0x{index:04X}sub0: mapping is fixed by the EDS")
            self.mapped = value != 0
            return
        if value != default:
            raise abort(ABORT_RANGE, f"0x{index:04X}sub{subindex}: mapping fixed by the EDS")


class CanopenNode:
    """One CANopen node: canopen LocalNode (SDO server, EMCY, heartbeat) + NMT state machine.

    Parameters
    ----------
    network
        The network of the fake inverter's bus.
    node_id
        The node id, 1..127.
    eds
        The device description.
    name
        ``"drive"`` or ``"sensor"`` (logs and errors).

    Raises
    ------
    ConfigError
        For a bad node id or device description.
    """

    def __init__(self, network: LoopNetwork, node_id: int, eds: Path, name: str) -> None:
        if not 1 <= node_id <= 127:
            raise ConfigError("CANopen node ids are 1..127", key=f"{name}_node", value=node_id)
        if not eds.is_file():
            raise ConfigError("device description not found", file=str(eds))
        self.name = name
        self.node_id = node_id
        try:
            self.local = LocalNode(node_id, str(eds))
        except Exception as err:  # canopen raises plain exceptions for a broken EDS
            raise ConfigError(f"cannot load the object dictionary: {err}", file=str(eds)) from err
        network.add_node(self.local)
        # NMT commands are dispatched by the fake inverter (immhil.bus.cia402.NmtStateMachine)
        network.unsubscribe(0, self.local.nmt.on_command)
        self.od = self.local.object_dictionary
        self.nmt = NmtStateMachine()
        self.sdo_rx_id = self.local.sdo.rx_cobid
        self.error_register = 0
        """The error register 0x1001."""
        self.pdos: dict[int, Pdo] = {}
        for comm in (*range(0x1400, 0x1600), *range(0x1800, 0x1A00)):
            if comm in self.od and comm + 0x200 in self.od:
                self.pdos[comm] = Pdo(self.od, comm, comm + 0x200)
        self._fixed = {
            index: int(self.od[index].default) for index in (0x1005, 0x1019) if index in self.od
        }

    @property
    def operational(self) -> bool:
        """True in NMT OPERATIONAL."""
        return self.nmt.state is NmtState.OPERATIONAL

    def write_comm(self, index: int, subindex: int, value: Any) -> bool:
        """Validate a write to the fixed communication objects; True if ``index`` is one.

        Raises
        ------
        canopen.sdo.SdoAbortedError
            0x06090030 for a value that changes what the EDS fixes.
        """
        comm = index - 0x200 if 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00 else index
        pdo = self.pdos.get(comm)
        if pdo is not None:
            pdo.check_write(index, subindex, int(value))
            return True
        if index in self._fixed:
            fixed = self._fixed[index]
            if index == 0x1005:
                if value & 0x400007FF != fixed & 0x400007FF:
                    raise abort(ABORT_RANGE, "0x1005: the SYNC COB-ID is fixed by the EDS")
            elif value != fixed:
                raise abort(ABORT_RANGE, f"0x{index:04X}: fixed by the EDS")
            return True
        return False

    def store(self, index: int, subindex: int, value: int) -> None:
        """Put a value into the node's data store (as if written by SDO, no callbacks)."""
        obj = self.od[index]
        if not isinstance(obj, ODVariable):
            obj = obj[subindex]
        self.local.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    def boot(self) -> None:
        """Initialisation done: boot-up message, PRE-OPERATIONAL, heartbeat per 0x1017."""
        nmt = self.local.nmt
        nmt.send_command(int(NmtCommand.RESET_NODE))  # canopen: state 0 + boot-up message
        self.nmt.boot()
        nmt.send_command(int(NmtCommand.ENTER_PRE_OPERATIONAL))  # starts the heartbeat

    def nmt_command(self, command: int) -> NmtTransition | None:
        """Apply an NMT command; the transition if it changed the state, else None.

        A state change other than a reset is mirrored into canopen's heartbeat producer at
        once; after a reset the caller calls :meth:`reset` and :meth:`boot`.
        """
        transition = self.nmt.command(command)
        if transition is None or not transition.changes_state:
            return None
        logger.info(
            "%s node %d: NMT %s -> %s",
            self.name,
            self.node_id,
            transition.source.name,
            transition.target.name
            if transition.reset is None
            else "reset " + transition.reset.value,
        )
        if transition.reset is None:
            self.local.nmt.send_command(_NMT_CODES[transition.target])
        return transition

    def reset(self, kind: NmtReset) -> None:
        """Reset the application and/or communication area of the data store (and the error
        register with the application)."""
        store = self.local.data_store
        if kind is NmtReset.APPLICATION:
            store.clear()
        else:
            for index in [i for i in store if 0x1000 <= i < 0x2000]:
                del store[index]
        for pdo in self.pdos.values():
            pdo.reset()
        if kind is NmtReset.APPLICATION:
            self.error_register = 0

    def allows(self, service: NmtService) -> bool:
        """True if the NMT state allows ``service``."""
        return self.nmt.allows(service)

    def emcy(self, code: int, register: int, data: bytes) -> bool:
        """Send an EMCY if the NMT state allows it; True if sent."""
        if not self.nmt.allows(NmtService.EMCY):
            return False
        try:
            self.local.emcy.send(code, register, data)
        except can.CanError:
            logger.warning("%s node %d: EMCY 0x%04X not sent", self.name, self.node_id, code)
            return False
        return True

    def stop(self) -> None:
        """Stop the heartbeat."""
        self.local.nmt.stop_heartbeat()
