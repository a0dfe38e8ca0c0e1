"""NMT commands to the two emulated nodes and what they do to the drive.

An NMT frame (COB-ID 0, node 0 for all) moves each addressed node's NMT state machine
(:meth:`immhil.emulator.node.CanopenNode.nmt_command`); the PDOs follow the new states. A reset
clears the node's data store (the communication area, or all of it with the application) and
reboots it (boot-up message, PRE-OPERATIONAL); a reset of the drive's application also resets
its limits, frame codec, option codes and CiA 402 state. The drive node leaving OPERATIONAL
while the power stage is on is a loss of the connection: the drive reacts as its abort
connection option code 0x6007 says (default 1: a fault, EMCY 0x8100). Entering OPERATIONAL
again ends the warning of a reaction without fault.
"""

from __future__ import annotations

from collections.abc import Callable

from immhil.bus.cia301 import NmtCommand, NmtReset, NmtState
from immhil.bus.cia402 import DriveState
from immhil.emulator.cycles import InjectionCycles
from immhil.emulator.emcy import EmcyCause
from immhil.emulator.limits import DriveLimits
from immhil.emulator.node import CanopenNode
from immhil.emulator.od import DriveObjects, pressure_offset
from immhil.emulator.pdo import PdoExchange
from immhil.emulator.servo import ServoDrive

__all__ = ["NmtSlaves"]

_COMMANDS = frozenset(int(c) for c in NmtCommand)


class NmtSlaves:
    """The NMT slave side of the drive and the sensor node.

    Parameters
    ----------
    drive, sensor
        The two nodes.
    servo
        The drive's CiA 402 device.
    cycles
        The emulation (the pressure offset is read back after every reset).
    drive_objects
        The drive's object handlers (application reset).
    pdo
        The cyclic exchange (which PDOs flow).
    defaults, rated_torque_Nm
        The drive limits and rated torque [Nm] an application reset returns to.
    clock
        Monotonic clock [s].
    """

    def __init__(
        self,
        drive: CanopenNode,
        sensor: CanopenNode,
        servo: ServoDrive,
        cycles: InjectionCycles,
        drive_objects: DriveObjects,
        pdo: PdoExchange,
        defaults: DriveLimits,
        rated_torque_Nm: float,
        clock: Callable[[], float],
    ) -> None:
        self._drive = drive
        self._sensor = sensor
        self._servo = servo
        self._cycles = cycles
        self._drive_objects = drive_objects
        self._pdo = pdo
        self._defaults = defaults
        self._rated_torque_Nm = rated_torque_Nm
        self._clock = clock

    def on_frame(self, data: bytes | bytearray) -> bool:
        """An NMT frame: command byte, node id (0: all nodes); False (and ignored) if it is
        malformed: not 2 bytes, a command CiA 301 does not define, a node id over 127."""
        if len(data) != 2:
            return False
        command, node_id = data[0], data[1]
        if command not in _COMMANDS or node_id > 127:
            return False
        for node in (self._drive, self._sensor):
            if node_id in (0, node.node_id):
                self._command(node, command)
        return True

    def _command(self, node: CanopenNode, command: int) -> None:
        was_operational = node.operational
        transition = node.nmt_command(command)
        if transition is None:
            return
        if transition.reset is not None:
            self._reset(node, transition.reset)
        self._pdo.update()
        if (
            node is self._drive
            and was_operational
            and node.nmt.state is not NmtState.OPERATIONAL
            and transition.reset is None
            and self._servo.state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
        ):
            self._servo.abort_connection(EmcyCause.LEFT_OPERATIONAL, self._clock())
        elif node is self._drive and node.operational and self._servo.warning:
            self._servo.clear_warning(EmcyCause.LEFT_OPERATIONAL)

    def _reset(self, node: CanopenNode, kind: NmtReset) -> None:
        node.reset(kind)
        self._cycles.drive.p_offset = pressure_offset(self._sensor)
        if node is self._drive and kind is NmtReset.APPLICATION:
            self._drive_objects.reset_application(self._defaults, self._rated_torque_Nm)
        node.boot()
