"""The object dictionaries' behaviour: SDO read and write handlers of the drive and sensor node.

canopen's :class:`~canopen.LocalNode` serves every object of the EDS; the handlers here answer
the objects whose value the emulation owns and act on writes (docs/design.md section 3).

Objects with behaviour (drive node)
-----------------------------------

======================  ===================================================================
0x6040 controlword      SDO write or RPDO: CiA 402 commands; read gives the last word
0x6041 statusword       state bits 0-6, bit 4 voltage enabled, bit 7 warning (a malformed
                        SYNC or RPDO since the last good one), bit 9 remote, bit 12 (drive
                        follows the target velocity) in OPERATION_ENABLED
0x6060 / 0x6061         modes of operation: only 9 (cyclic synchronous velocity); any other
                        value aborts with 0x06090030; 0x6061 mirrors it
0x6072 max torque       per mille of 0x6076; torque limit = 0x6072 * 0x6076 (starts at the
                        machine's ``tau_max``)
0x6076 rated torque     mNm; torque fields (0x6077, TPDO2) scale with it, so a write rebuilds
                        the frame codec (a gateway must use the same rated torque)
0x6080 max motor speed  rpm, the drive's speed limit ``n_max``
0x60C2 interp. period   value * 10^index s: the plant time of one SYNC (``T_s``)
0x2200 screw start      um: starts a new injection cycle (fresh emulation at ``x_start``,
                        noise re-seeded), see :mod:`immhil.emulator.cycles`
0x2201 accel. limits    rpm/s: slew limits ``dn_min`` < 0 < ``dn_max`` of the reference ramp
0x2202 delay cycles     setpoint delay line ``D``; applies from the next cycle start (0x2200)
                        or when the power stage is switched off
0x606B/606C/6077       read: demand speed, speed, torque of the last sample
0x60FF target velocity  SDO write in OPERATION_ENABLED is a setpoint like an RPDO's
0x603F / 0x1001         error code and error register of the active fault
0x605A / 0x605E         quick stop and fault reaction option codes, 0x6007 abort connection
0x6007                  option code: select the reactions (:mod:`immhil.emulator.servo`);
                        other values abort 0x06090030
0x2010 / 0x2011         counter of the last SYNC (the node's own count for a SYNC
                        without counter), setpoint counter of the last RPDO or SDO write
======================  ===================================================================

The sensor node serves position, pressure, status and counter of the last sample (0x2100 to
0x2103) and the pressure offset 0x2104 (0.01 bar, added to every pressure sample). The
limits objects are :mod:`immhil.emulator.limits`; the communication objects (SYNC, PDO
parameters and mappings) are validated and applied by
:meth:`immhil.emulator.node.CanopenNode.write_comm` on both nodes. An object that a remapped
TPDO carries is read through the same handlers when the TPDO is built.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

from canopen.sdo import SdoAbortedError

from immhil.bus.cia301 import ABORT_GENERAL, ABORT_RANGE, ABORT_TOO_HIGH, ABORT_TOO_LOW
from immhil.bus.cia402 import DriveState
from immhil.bus.driveparams import period_to_60c2
from immhil.emulator.aborts import abort
from immhil.emulator.cycles import InjectionCycles
from immhil.emulator.limits import DriveLimits
from immhil.emulator.node import CanopenNode, od_variable
from immhil.emulator.servo import (
    ABORT_CONNECTION_OPTIONS,
    FAULT_REACTION_OPTIONS,
    MODE_CSV,
    QUICK_STOP_OPTIONS,
    ServoDrive,
)
from immhil.errors import ImmHilError
from immhil.units import BAR, RPM, UM

__all__ = ["MAX_DELAY_CYCLES", "DriveObjects", "SensorObjects", "pressure_offset"]

logger = logging.getLogger(__name__)

MAX_DELAY_CYCLES = 1000
"""Longest setpoint delay line (0x2202 and the ``delay_cycles`` argument)."""


def _clamp_i32(value: int) -> int:
    return max(-0x80000000, min(0x7FFFFFFF, value))


def pressure_offset(sensor: CanopenNode) -> float:
    """The sensor node's pressure offset 0x2104 [Pa] (EDS default after a reset)."""
    local = sensor.local
    if 0x2104 not in local.object_dictionary:
        return 0.0
    raw = od_variable(local.object_dictionary, 0x2104).decode_raw(local.get_data(0x2104, 0))
    assert isinstance(raw, int), "0x2104 is an INTEGER16 in the sensor's device description"
    return raw * 0.01 * BAR


# -- the limits objects: (limits, subindex, raw value) -> new limits, or an SDO abort ------------


def _max_torque(limits: DriveLimits, subindex: int, value: int) -> DriveLimits:
    if value <= 0:
        raise abort(ABORT_TOO_LOW, "0x6072: max torque must be positive")
    return limits.with_torque(tau_permille=value)


def _rated_torque(limits: DriveLimits, subindex: int, value: int) -> DriveLimits:
    if value <= 0:
        raise abort(ABORT_TOO_LOW, "0x6076: rated torque must be positive")
    return limits.with_torque(rated_mNm=value)


def _max_speed(limits: DriveLimits, subindex: int, value: int) -> DriveLimits:
    if value <= 0:
        raise abort(ABORT_TOO_LOW, "0x6080: max motor speed must be positive")
    return dataclasses.replace(limits, n_max=value * RPM)


def _period(limits: DriveLimits, subindex: int, value: int) -> DriveLimits:
    current = period_to_60c2(limits.T_s)
    period_value, period_index = (value, current[1]) if subindex == 1 else (current[0], value)
    period = period_value * 10.0**period_index
    if not 1e-5 <= period <= 1.0:
        raise abort(ABORT_RANGE, f"0x60C2: period {period!r} s outside 10 us..1 s")
    return dataclasses.replace(limits, T_s=period)


def _acceleration(limits: DriveLimits, subindex: int, value: int) -> DriveLimits:
    if subindex == 1 and value >= 0:
        raise abort(ABORT_TOO_HIGH, "0x2201sub1: dn_min must be negative")
    if subindex == 2 and value <= 0:
        raise abort(ABORT_TOO_LOW, "0x2201sub2: dn_max must be positive")
    if subindex == 1:
        return dataclasses.replace(limits, dn_min=value * RPM)
    return dataclasses.replace(limits, dn_max=value * RPM)


def _delay(limits: DriveLimits, subindex: int, value: int) -> DriveLimits:
    if value > MAX_DELAY_CYCLES:
        raise abort(ABORT_TOO_HIGH, f"0x2202: at most {MAX_DELAY_CYCLES} cycles")
    return dataclasses.replace(limits, delay_cycles=int(value))


_LIMIT_OBJECTS: dict[int, Callable[[DriveLimits, int, int], DriveLimits]] = {
    0x6072: _max_torque,
    0x6076: _rated_torque,
    0x6080: _max_speed,
    0x60C2: _period,
    0x2201: _acceleration,
    0x2202: _delay,
}


_OPTIONS = {
    0x605A: ("quick stop option code", QUICK_STOP_OPTIONS),
    0x605E: ("fault reaction option code", FAULT_REACTION_OPTIONS),
    0x6007: ("abort connection option code", ABORT_CONNECTION_OPTIONS),
}


class DriveObjects:
    """SDO read and write handlers of the drive node (the table of the module docstring).

    Parameters
    ----------
    node
        The drive's CANopen node.
    servo
        The CiA 402 device.
    cycles
        The emulation (limits, codec, frames).
    x_max
        Longest screw stroke [m] (0x2200 range).
    start_cycle
        Starts an injection cycle at a screw position [m] (a 0x2200 write).
    on_pdo_change
        Called after a write to a communication object.
    """

    def __init__(
        self,
        node: CanopenNode,
        servo: ServoDrive,
        cycles: InjectionCycles,
        x_max: float,
        start_cycle: Callable[[float], None],
        on_pdo_change: Callable[[], None],
    ) -> None:
        self._node = node
        self._servo = servo
        self._cycles = cycles
        self._x_max = float(x_max)
        self._start_cycle = start_cycle
        self._on_pdo_change = on_pdo_change
        node.local.add_read_callback(self.read)
        node.local.add_write_callback(self.write)

    def populate(self) -> None:
        """Put the configurable objects' values (the current limits) into the data store."""
        limits = self._cycles.limits
        store = self._node.store
        store(0x6072, 0, limits.tau_permille)
        store(0x6076, 0, limits.rated_mNm)
        store(0x6080, 0, round(limits.n_max / RPM))
        store(0x2201, 1, round(limits.dn_min / RPM))
        store(0x2201, 2, round(limits.dn_max / RPM))
        store(0x2202, 0, limits.delay_cycles)
        value, index = period_to_60c2(limits.T_s)
        store(0x60C2, 1, value)
        store(0x60C2, 2, index)

    def reset_application(self, defaults: DriveLimits, rated_torque_Nm: float) -> None:
        """NMT reset of the drive's application: limits, codec and CiA 402 state from the
        start (``defaults``, rated torque [Nm]), then the data store."""
        cycles = self._cycles
        if cycles.codec.rated_torque_Nm != rated_torque_Nm:
            cycles.set_rated_torque(rated_torque_Nm)
        cycles.set_limits(defaults)
        self._servo.reset_application()
        self.populate()

    def read(self, *, index: int, subindex: int, od: Any) -> int | None:
        """canopen read callback: the value of an object the emulation owns, else None."""
        servo = self._servo
        if index == 0x6041:
            return servo.statusword
        if index == 0x6040:
            return servo.controlword
        if index == 0x6061:
            return servo.mode
        if index == 0x603F:
            return servo.error_code
        if index == 0x1001:
            return self._node.error_register
        if index == 0x60FF:
            return _clamp_i32(round(servo.target_n / RPM * 100.0))
        if index == 0x2010:
            return servo.watchdog.counter
        if index == 0x2011:
            return servo.setpoint_counter
        if index == 0x605A:
            return servo.sm.quick_stop_option_code
        if index == 0x605E:
            return servo.fault_reaction_option
        if index == 0x6007:
            return servo.abort_connection_option
        if index in (0x606C, 0x606B, 0x6077):
            codec = self._cycles.codec
            frames = self._cycles.current_frames()
            _, n_p, _ = codec.decode_drive_tpdo1(frames.drive1)
            tau, n_demand, _ = codec.decode_drive_tpdo2(frames.drive2)
            if index == 0x6077:
                raw = round(tau / codec.rated_torque_Nm * 1000.0)
                return max(-0x8000, min(0x7FFF, raw))
            return _clamp_i32(round((n_p if index == 0x606C else n_demand) / RPM * 100.0))
        return None

    def write(self, *, index: int, subindex: int, od: Any, data: bytes) -> None:
        """canopen write callback: validate and apply (an invalid value aborts the SDO)."""
        try:
            value = od.decode_raw(bytes(data))
            self._write_value(index, subindex, value)
        except SdoAbortedError:
            raise
        except ImmHilError as err:
            logger.warning("SDO write 0x%04X sub%d failed: %s", index, subindex, err)
            raise SdoAbortedError(ABORT_GENERAL) from err

    def _write_value(self, index: int, subindex: int, value: Any) -> None:
        if self._node.write_comm(index, subindex, value):
            self._on_pdo_change()
            return
        servo = self._servo
        cycles = self._cycles
        limit = _LIMIT_OBJECTS.get(index)
        if limit is not None:
            limits = limit(cycles.limits, subindex, value)
            if index == 0x6076:
                cycles.set_rated_torque(value * 1e-3)
            cycles.set_limits(limits)
        elif index == 0x6040:
            servo.apply_controlword(int(value))
        elif index == 0x6060:
            if value != MODE_CSV:
                raise abort(ABORT_RANGE, f"0x6060: mode {value} (only 9, cyclic sync velocity)")
            servo.mode = MODE_CSV
        elif index == 0x60FF:
            servo.target_n = value * 0.01 * RPM
            if servo.state is DriveState.OPERATION_ENABLED:
                data = cycles.codec.encode_setpoint(servo.target_n, servo.controlword, 0)
                cycles.receive_setpoint(data, servo.target_n, 0)
        elif index == 0x2011:
            servo.setpoint_counter = int(value)
        elif index in _OPTIONS:
            name, options = _OPTIONS[index]
            if value not in options:
                raise abort(
                    ABORT_RANGE, f"0x{index:04X}: {name} {value} (takes {sorted(options)})"
                )
            if index == 0x605A:
                servo.sm.quick_stop_option_code = int(value)
            elif index == 0x605E:
                servo.fault_reaction_option = int(value)
            else:
                servo.abort_connection_option = int(value)
        elif index == 0x2200:
            x_start = value * UM
            if not 0.0 < x_start <= self._x_max:
                raise abort(
                    ABORT_RANGE, f"0x2200: {value} um outside 0..{round(self._x_max / UM)} um"
                )
            self._start_cycle(x_start)


class SensorObjects:
    """SDO read and write handlers of the sensor node.

    Parameters
    ----------
    node
        The sensor's CANopen node.
    cycles
        The emulation (frames, codec, pressure offset).
    on_pdo_change
        Called after a write to a communication object.
    """

    def __init__(
        self, node: CanopenNode, cycles: InjectionCycles, on_pdo_change: Callable[[], None]
    ) -> None:
        self._node = node
        self._cycles = cycles
        self._on_pdo_change = on_pdo_change
        node.local.add_read_callback(self.read)
        node.local.add_write_callback(self.write)

    def read(self, *, index: int, subindex: int, od: Any) -> int | None:
        """canopen read callback: the last sample's values, else None."""
        if index == 0x1001:
            return self._node.error_register
        if index in (0x2100, 0x2101, 0x2102, 0x2103):
            cycles = self._cycles
            x_s, p_h, status, counter = cycles.codec.decode_sensor(cycles.current_frames().sensor)
            return {
                0x2100: round(x_s / UM),
                0x2101: round(p_h / BAR * 100.0),
                0x2102: status,
                0x2103: counter,
            }[index]
        return None

    def write(self, *, index: int, subindex: int, od: Any, data: bytes) -> None:
        """canopen write callback: communication objects and the pressure offset 0x2104."""
        value = od.decode_raw(bytes(data))
        if self._node.write_comm(index, subindex, value):
            self._on_pdo_change()
            return
        if index == 0x2104:  # pressure offset, 0.01 bar: added to every pressure sample
            self._cycles.drive.p_offset = value * 0.01 * BAR
