"""One emulated CANopen node: SDO server, EMCY, heartbeat, NMT slave, SYNC and PDO parameters.

Per node, python-canopen's :class:`canopen.LocalNode` with the EDS object dictionary
(``devices/drive.eds``, ``devices/sensor.eds``) is the SDO server (expedited and segmented)
and the EMCY producer, and its NMT slave produces boot-up and heartbeat (0x1017, writable);
the heartbeat frames are sent from the fake inverter's receive loop, not from python-can
threads (:class:`LoopNetwork`). The NMT state machine itself is
:class:`immhil.bus.cia402.NmtStateMachine` (canopen's lacks the resets and the service gating,
see :mod:`immhil.bus.cia402`): SDO in PRE-OPERATIONAL and OPERATIONAL, PDOs only in
OPERATIONAL, EMCY not in STOPPED (docs/design.md section 3).

Communication objects a master may write (:meth:`CanopenNode.write_comm`, CiA 301; any other
value aborts the SDO with the code given, docs/canopen.md lists them all):

==================  ==========================================================================
0x1005              COB-ID SYNC: an 11-bit CAN-ID that is not restricted; bit 30 (the node
                    generates the SYNC) and bit 29 (29-bit CAN-ID) abort 0x06090030
0x1006              communication cycle period [us]: any value; only gates 0x1019
0x1019              SYNC counter overflow: 0 (SYNC without counter) or 2..240, only while
                    0x1006 is 0 (else 0x08000022); 1 and > 240 abort 0x06090030
0x1400+ / 0x1800+   PDO communication: COB-ID (bits 0-10 only while bit 31 "not valid" is
                    set, else 0x06090030; bit 30 "no RTR"), transmission type 0..240, 254, 255,
                    inhibit time and SYNC start value only while the PDO is not valid, event
                    timer any time (:class:`Pdo`)
0x1600+ / 0x1A00+   PDO mapping by the CiA 301 procedure (PDO not valid, sub 0 = 0, entries,
                    sub 0 = n, valid): a change while the PDO is valid, or of an entry while
                    sub 0 is not 0, aborts 0x06010000; an object that does not exist
                    0x06020000, one that cannot be mapped (not PDO mappable, wrong access for
                    the direction, another length than its data type) 0x06040041, more than
                    the slots or 64 bits 0x06040042. Writing the value a PDO object already
                    has is always accepted.
==================  ==========================================================================

An NMT reset of the communication returns all of them to the EDS defaults.

SDO requests reach canopen's SDO server only in a form it can parse
(:meth:`CanopenNode.sdo_request`): 8 bytes, a command specifier of CiA 301, a segment only in
a segmented transfer. Any other request is answered with abort 0x05040001 (command specifier
not valid or unknown) where its multiplexer is known (bytes 1-3 of an initiate request, the
transfer's for a segment), else dropped; an abort request is never answered. A block upload
gets a normal upload only if the client's protocol switch threshold allows it (CiA 301), else
abort 0x05040001 (docs/canopen.md).
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
from canopen import LocalNode, Network
from canopen.objectdictionary import ObjectDictionary, ODVariable

from immhil.bus.cia301 import (
    ABORT_COMMAND,
    ABORT_DEVICE_STATE,
    ABORT_PDO_LENGTH,
    ABORT_RANGE,
    ABORT_UNSUPPORTED,
    COB_ID_CAN_ID,
    COB_ID_EXTENDED,
    COB_ID_INVALID,
    COB_ID_NO_RTR,
    COB_ID_RESERVED,
    COB_SYNC,
    NmtCommand,
    NmtReset,
    NmtService,
    NmtState,
    NmtStateMachine,
    NmtTransition,
    abort_frame,
    restricted_cob_id,
)
from immhil.bus.eds import PdoLayout, PdoMappingError, compile_pdo, mapped_entry, read_od
from immhil.emulator.aborts import abort
from immhil.errors import ConfigError

__all__ = [
    "TRANSMISSION_TYPES",
    "CanopenNode",
    "LoopNetwork",
    "Pdo",
    "PeriodicFrame",
    "od_variable",
]

logger = logging.getLogger(__name__)

_NMT_CODES = {
    NmtState.OPERATIONAL: int(NmtCommand.START_REMOTE_NODE),
    NmtState.STOPPED: int(NmtCommand.STOP_REMOTE_NODE),
    NmtState.PRE_OPERATIONAL: int(NmtCommand.ENTER_PRE_OPERATIONAL),
}


def od_variable(od: ObjectDictionary, index: int, subindex: int = 0) -> ODVariable:
    """The variable ``index``/``subindex`` of an object dictionary (a VAR object is its own
    variable, whatever the subindex)."""
    obj = od[index]
    return obj if isinstance(obj, ODVariable) else obj[subindex]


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


SDO_LENGTH = 8
"""Every SDO frame of CiA 301 has 8 data bytes."""
_SDO_CCS_ABORT = 4
_SDO_CCS_BLOCK_UPLOAD = 5
_SDO_CCS_INVALID = 7
_SDO_INITIATE = frozenset((1, 2, 5, 6, _SDO_CCS_INVALID))
"""Client command specifiers whose request carries the multiplexer: initiate download (1),
upload (2), block upload (5), block download (6), and the one CiA 301 does not define (7)."""

TRANSMISSION_TYPES = frozenset((*range(241), 254, 255))
"""PDO transmission types the emulated nodes take: 0 (synchronous acyclic), 1..240 (every
n-th SYNC), 254/255 (event driven: the event timer)."""


class Pdo:
    """Communication and mapping parameters of one PDO, written by the CiA 301 rules.

    Parameters
    ----------
    od
        The node's object dictionary.
    kind
        ``"RPDO"`` or ``"TPDO"``.
    number
        PDO number, 1 based.
    path
        The EDS (error messages).

    Raises
    ------
    ConfigError
        If the EDS default mapping cannot be compiled.
    """

    def __init__(self, od: Any, kind: str, number: int, path: Path | None = None) -> None:
        self.kind = kind
        self.number = number
        self.comm_index = (0x1400 if kind == "RPDO" else 0x1800) + number - 1
        self.map_index = self.comm_index + 0x200
        self._od = od
        self._path = path
        comm = od[self.comm_index]
        mapping = od[self.map_index]
        self.comm_defaults = {sub: int(comm[sub].default) for sub in comm.subindices}
        self.map_defaults = {sub: int(mapping[sub].default) for sub in mapping.subindices}
        self.slots = max((sub for sub in self.map_defaults if sub), default=0)
        """Mapping entries the EDS provides (highest sub-index of 0x1600+/0x1A00+)."""
        self.reset()

    def reset(self) -> None:
        """Back to the EDS defaults (NMT reset)."""
        d = self.comm_defaults
        self.cob_raw = d[1]
        """0x1400+/0x1800+ sub 1 (bit 31 not valid, bit 30 no RTR, bits 0-10 CAN-ID)."""
        self.transmission_type = d.get(2, 255)
        self.inhibit_100us = d.get(3, 0)
        self.event_timer_ms = d.get(5, 0)
        self.sync_start = d.get(6, 0)
        self.entries = [self.map_defaults.get(sub, 0) for sub in range(1, self.slots + 1)]
        self.count = self.map_defaults.get(0, 0)
        self.layout = self._compile(self.count)
        """The compiled mapping (None while sub 0 is 0)."""

    @property
    def name(self) -> str:
        """``"TPDO1"`` etc."""
        return f"{self.kind}{self.number}"

    @property
    def cob_id(self) -> int:
        """The 11-bit CAN-ID."""
        return self.cob_raw & COB_ID_CAN_ID

    @property
    def valid(self) -> bool:
        """COB-ID bit 31 clear: the PDO exists."""
        return not self.cob_raw & COB_ID_INVALID

    @property
    def rtr_allowed(self) -> bool:
        """COB-ID bit 30 clear: a remote request triggers the TPDO."""
        return not self.cob_raw & COB_ID_NO_RTR

    @property
    def active(self) -> bool:
        """True if the PDO is valid and mapped."""
        return self.valid and self.layout is not None

    def _compile(self, count: int) -> PdoLayout | None:
        if count == 0:
            return None
        return compile_pdo(
            self._od,
            self.kind,
            self.number,
            self.entries[:count],
            cob_id=self.cob_id,
            enabled=self.valid,
            transmission_type=self.transmission_type,
            path=self._path,
        )

    def write(self, index: int, subindex: int, value: int) -> None:
        """Validate and apply a write to the PDO's communication or mapping object.

        Raises
        ------
        canopen.sdo.SdoAbortedError
            With the CiA 301 abort code of the module docstring.
        """
        if index == self.comm_index:
            self._write_comm(subindex, value)
        else:
            self._write_map(subindex, value)

    def _write_comm(self, sub: int, value: int) -> None:
        where = f"0x{self.comm_index:04X}sub{sub}"
        if sub == 1:
            if value & COB_ID_EXTENDED:
                raise abort(ABORT_RANGE, f"{where}: 29-bit CAN-IDs are not supported")
            if value & COB_ID_RESERVED:
                raise abort(ABORT_RANGE, f"{where}: bits 11-28 must be 0 (11-bit CAN-ID)")
            cob_id, valid = value & COB_ID_CAN_ID, not value & COB_ID_INVALID
            if self.valid and valid and cob_id != self.cob_id:
                raise abort(ABORT_RANGE, f"{where}: the CAN-ID changes only while bit 31 is set")
            if valid and restricted_cob_id(cob_id):
                raise abort(ABORT_RANGE, f"{where}: CAN-ID 0x{cob_id:03X} is restricted")
            self.cob_raw = value
        elif sub == 2:
            if value not in TRANSMISSION_TYPES:
                raise abort(ABORT_RANGE, f"{where}: transmission type {value} not supported")
            self.transmission_type = value
        elif sub == 3:
            if self.valid and value != self.inhibit_100us:
                raise abort(ABORT_RANGE, f"{where}: inhibit time only while the PDO is invalid")
            self.inhibit_100us = value
        elif sub == 5:
            self.event_timer_ms = value
        elif sub == 6:
            if value > 240:
                raise abort(ABORT_RANGE, f"{where}: SYNC start value {value} > 240")
            if self.valid and value != self.sync_start:
                raise abort(ABORT_RANGE, f"{where}: SYNC start only while the PDO is invalid")
            self.sync_start = value
        # sub 4 (compatibility entry): stored, no effect

    def _write_map(self, sub: int, value: int) -> None:
        where = f"0x{self.map_index:04X}sub{sub}"
        if sub == 0:
            if value == self.count:
                return
            if self.valid:
                raise abort(ABORT_UNSUPPORTED, f"{where}: {self.name} exists (set bit 31 first)")
            if value > self.slots:
                raise abort(ABORT_PDO_LENGTH, f"{where}: at most {self.slots} mapped objects")
            try:
                layout = self._compile(value)
            except PdoMappingError as err:
                raise abort(err.abort_code, f"{where}: {err.message}") from err
            self.count = value
            self.layout = layout
            return
        if value == self.entries[sub - 1]:
            return
        if self.valid or self.count:
            raise abort(
                ABORT_UNSUPPORTED,
                f"{where}: change the mapping only while {self.name} is invalid and sub 0 is 0",
            )
        if value:
            try:
                mapped_entry(self._od, self.kind, value, where=self.name, path=self._path)
            except PdoMappingError as err:
                raise abort(err.abort_code, f"{where}: {err.message}") from err
        self.entries[sub - 1] = value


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
            self.local = LocalNode(node_id, read_od(eds, node_id))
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
        """The PDOs by communication index (0x1400+, 0x1800+)."""
        for comm in (*range(0x1400, 0x1600), *range(0x1800, 0x1A00)):
            if comm in self.od and comm + 0x200 in self.od:
                rpdo = comm < 0x1800
                number = comm - (0x1400 if rpdo else 0x1800) + 1
                self.pdos[comm] = Pdo(self.od, "RPDO" if rpdo else "TPDO", number, eds)
        self._sync_defaults = (
            self._default(0x1005, COB_SYNC),
            self._default(0x1006, 0),
            self._default(0x1019, 0),
        )
        self.reset_sync()

    def _default(self, index: int, fallback: int) -> int:
        return self.default(index) if index in self.od else fallback

    def default(self, index: int) -> int:
        """The EDS default value of the VAR object ``index`` (an integer object)."""
        value = od_variable(self.od, index).default
        assert value is not None, f"0x{index:04X} has a DefaultValue in the device description"
        return int(value)

    def reset_sync(self) -> None:
        """SYNC parameters back to the EDS defaults."""
        cob, period, overflow = self._sync_defaults
        self.sync_id = cob & COB_ID_CAN_ID
        """0x1005 COB-ID SYNC (11 bit)."""
        self.cycle_period_us = period
        """0x1006 communication cycle period [us]."""
        self.sync_overflow = overflow
        """0x1019: 0 (SYNC without counter) or 2..240."""

    @property
    def operational(self) -> bool:
        """True in NMT OPERATIONAL."""
        return self.nmt.state is NmtState.OPERATIONAL

    @property
    def rpdos(self) -> list[Pdo]:
        """The RPDOs in number order."""
        return [pdo for comm, pdo in sorted(self.pdos.items()) if comm < 0x1800]

    @property
    def tpdos(self) -> list[Pdo]:
        """The TPDOs in number order."""
        return [pdo for comm, pdo in sorted(self.pdos.items()) if comm >= 0x1800]

    def write_comm(self, index: int, subindex: int, value: Any) -> bool:
        """Validate and apply a write to a communication object; True if ``index`` is one
        (0x1005, 0x1006, 0x1019, PDO communication and mapping objects).

        Raises
        ------
        canopen.sdo.SdoAbortedError
            For a value the module docstring's table refuses.
        """
        comm = index - 0x200 if 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00 else index
        pdo = self.pdos.get(comm)
        if pdo is not None:
            pdo.write(index, subindex, int(value))
            return True
        if index == 0x1005:
            value = int(value)
            if value & COB_ID_NO_RTR:  # of 0x1005: the node generates the SYNC
                raise abort(ABORT_RANGE, "0x1005: the node cannot generate the SYNC (bit 30)")
            if value & (COB_ID_EXTENDED | COB_ID_RESERVED):
                raise abort(ABORT_RANGE, "0x1005: only 11-bit CAN-IDs (bits 11-29 must be 0)")
            if restricted_cob_id(value & COB_ID_CAN_ID):
                raise abort(
                    ABORT_RANGE, f"0x1005: CAN-ID 0x{value & COB_ID_CAN_ID:03X} is restricted"
                )
            self.sync_id = value & COB_ID_CAN_ID
            return True
        if index == 0x1006:
            self.cycle_period_us = int(value)
            return True
        if index == 0x1019:
            value = int(value)
            if self.cycle_period_us != 0:
                raise abort(ABORT_DEVICE_STATE, "0x1019: only while 0x1006 is 0")
            if value == 1 or value > 240:
                raise abort(ABORT_RANGE, f"0x1019: {value} (0 or 2..240)")
            self.sync_overflow = value
            return True
        return False

    def sdo_request(self, data: bytes | bytearray, timestamp: float) -> bool:
        """Serve an SDO request; False if it is malformed (the module docstring: answered
        with abort 0x05040001 or dropped, never passed on)."""
        n = len(data)
        if not n:
            return False
        server = self.local.sdo
        ccs = data[0] >> 5
        if ccs in _SDO_INITIATE:  # carries the multiplexer in bytes 1-3
            if n < 4:
                return False
            if n != SDO_LENGTH or ccs == _SDO_CCS_INVALID:
                self._sdo_abort(data[1] | data[2] << 8, data[3], "not a request of CiA 301")
                return False
            if ccs == _SDO_CCS_BLOCK_UPLOAD and not self._may_switch_to_upload(data):
                self._sdo_abort(
                    data[1] | data[2] << 8, data[3], "block upload, and the client's protocol "
                    "switch threshold does not allow a normal upload instead",
                )  # fmt: skip
                return True
        elif ccs == _SDO_CCS_ABORT:
            if n != SDO_LENGTH:
                return False  # an abort is never answered
        else:  # a segment: the multiplexer is the transfer's
            index, subindex = server._index, server._subindex  # None: no transfer ever
            if index is None or subindex is None:
                return False
            if n != SDO_LENGTH or server._buffer is None:
                self._sdo_abort(index, subindex, "segment outside a transfer or not 8 bytes")
                return False
        try:
            server.on_request(self.sdo_rx_id, data, timestamp)
        except struct.error:  # canopen's own parsing (its abort of a request it cannot read)
            logger.info("%s node %d: SDO request %s not parsed", self.name, self.node_id, data)
            return False
        return True

    def _may_switch_to_upload(self, data: bytes | bytearray) -> bool:
        """CiA 301: a server without block transfer may answer a block upload initiate with a
        normal upload only if the client's protocol switch threshold (byte 5) is > 0 and the
        object is no larger; canopen's own client sends 0. Other block upload sub-commands and
        an object that cannot be read go on to canopen's server (its abort)."""
        if data[0] & 0x03:  # not the initiate
            return True
        pst = data[5]
        if pst == 0:
            return False
        try:
            size = len(self.local.get_data(data[1] | data[2] << 8, data[3], check_readable=True))
        except Exception:  # canopen's server answers with its abort code
            return True
        return size <= pst

    def _sdo_abort(self, index: int, subindex: int, why: str) -> None:
        logger.info(
            "%s node %d: SDO abort 0x%08X of 0x%04X sub%d: %s",
            self.name,
            self.node_id,
            ABORT_COMMAND,
            index,
            subindex,
            why,
        )
        server = self.local.sdo
        try:
            server.network.send_message(
                server.tx_cobid, abort_frame(index, subindex, ABORT_COMMAND)
            )
        except can.CanError:
            logger.warning("%s node %d: SDO abort not sent", self.name, self.node_id)

    def store(self, index: int, subindex: int, value: int) -> None:
        """Put a value into the node's data store (as if written by SDO, no callbacks)."""
        raw = od_variable(self.od, index, subindex).encode_raw(value)
        self.local.data_store.setdefault(index, {})[subindex] = raw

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
        self.reset_sync()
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
