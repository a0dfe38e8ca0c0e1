"""Frame codec: SI values <-> the bytes of the cyclic CANopen frames, compiled from the EDS files.

The device descriptions in ``devices/`` are the source of the bus layout. At start-up
:meth:`FrameCodec.from_devices` reads the PDO communication and mapping objects of the drive
and sensor EDS (through canopen's EDS parser), checks that each PDO maps exactly the objects
the control loop needs, and compiles every frame into one precompiled :class:`struct.Struct`
plus a permutation and a scale per field. The hot-path methods then do one ``pack``/``unpack``
and a few multiplications; no dictionaries, no per-frame parsing.

Cyclic frames (default node ids: drive 1, sensor interface 2), all little endian:

======  ==================  ====  ===========================================================
COB-ID  frame               DLC   content (object, type, resolution)
======  ==================  ====  ===========================================================
0x080   SYNC                1     SYNC counter 1..240 (0x1019 overflow value, CiA 301)
0x201   drive RPDO1         7     0x6040 controlword u16, 0x60FF target velocity i32
                                  0.01 rpm, 0x2011 setpoint counter u8
0x181   drive TPDO1         7     0x6041 statusword u16, 0x606C velocity actual i32 0.01 rpm,
                                  0x2010 SYNC counter echo u8
0x281   drive TPDO2         7     0x6077 torque actual i16 0.1 % of 0x6076, 0x606B velocity
                                  demand i32 0.01 rpm, 0x2010 SYNC counter echo u8
0x182   sensor TPDO1        8     0x2100 screw position i32 1 um, 0x2101 hydraulic pressure u16
                                  0.01 bar absolute, 0x2102 status u8, 0x2103 SYNC echo u8
======  ==================  ====  ===========================================================

Scaling comes from the EDS keys ``Factor`` and ``Unit`` (physical = raw * Factor in Unit; keys
that python-canopen reads and writes, see ``tools/eds2dbc.py``), the field range from
``LowLimit``/``HighLimit`` or else from the data type. The codec converts to SI: position m,
pressure Pa (absolute), speed rev/s, torque Nm (the EDS gives torque in % of the rated torque,
so the codec needs ``rated_torque_Nm``).

Rules
-----
- Encoding rounds half to even (Python's :func:`round`).
- A physical value outside its field range saturates to the range. The sensor encoder also sets
  the overrange status bits (bit 2 position, bit 3 pressure) when it saturates.
- Integer fields (controlword, statusword, status byte, counters) are never saturated: a value
  that does not fit raises :class:`~immhil.errors.FrameError` (a wrapped counter or a clipped
  bit field would be a silent bug). NaN raises :class:`~immhil.errors.FrameError` too.
- Decoding a frame of the wrong length raises :class:`~immhil.errors.FrameError` naming the
  COB-ID and both lengths; :meth:`FrameCodec.decode` raises it for an unknown COB-ID.
"""

from __future__ import annotations

import logging
import operator
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import MappingProxyType
from typing import Any

from immhil.bus.cia402 import cob_emcy, cob_heartbeat
from immhil.config.files import DEVICES_PACKAGE, shipped_dir
from immhil.errors import ConfigError, FrameError
from immhil.units import BAR, MM, RPM, UM

__all__ = [
    "SENSOR_POSITION_ERROR",
    "SENSOR_POSITION_OVERRANGE",
    "SENSOR_PRESSURE_ERROR",
    "SENSOR_PRESSURE_OVERRANGE",
    "DeviceDescription",
    "DriveFrames",
    "FieldLayout",
    "FrameCodec",
    "FrameLayout",
    "PdoEntry",
    "PdoLayout",
    "default_devices_dir",
    "load_device",
]

logger = logging.getLogger(__name__)

SENSOR_POSITION_ERROR = 0x01
"""Sensor status bit 0: position sensor error."""
SENSOR_PRESSURE_ERROR = 0x02
"""Sensor status bit 1: pressure sensor error."""
SENSOR_POSITION_OVERRANGE = 0x04
"""Sensor status bit 2: position outside the measuring range (value saturated)."""
SENSOR_PRESSURE_OVERRANGE = 0x08
"""Sensor status bit 3: pressure outside the measuring range (value saturated)."""

# CiA 301 data types that a PDO of this project may map: data type -> (struct code, bits).
_STRUCT_CODES: Mapping[int, tuple[str, int]] = MappingProxyType(
    {
        0x0001: ("?", 8),  # BOOLEAN
        0x0002: ("b", 8),  # INTEGER8
        0x0003: ("h", 16),  # INTEGER16
        0x0004: ("i", 32),  # INTEGER32
        0x0005: ("B", 8),  # UNSIGNED8
        0x0006: ("H", 16),  # UNSIGNED16
        0x0007: ("I", 32),  # UNSIGNED32
    }
)
_SIGNED_TYPES = frozenset({0x0002, 0x0003, 0x0004})

# EDS unit -> SI per unit. "%" (of rated torque) depends on the motor and is added per codec.
_UNIT_TO_SI: Mapping[str, float] = MappingProxyType(
    {"um": UM, "mm": MM, "m": 1.0, "bar": BAR, "Pa": 1.0, "rpm": RPM, "rev/s": 1.0, "Nm": 1.0}
)

_COB_ID_MASK = 0x7FF
_COB_ID_INVALID = 0x80000000
_COB_ID_EXTENDED = 0x20000000


@dataclass(frozen=True, slots=True)
class DriveFrames:
    """The three TPDO payloads of one SYNC."""

    drive1: bytes
    drive2: bytes
    sensor: bytes


def default_devices_dir() -> Path:
    """Return the device descriptions shipped with immhil (``devices/`` of the source tree).

    They are installed inside the package as ``immhil._devices``
    (:func:`immhil.config.files.shipped_dir`), so an installed immhil finds them from any
    directory.
    """
    return shipped_dir(DEVICES_PACKAGE)


# -- device descriptions ----------------------------------------------------------------------


@dataclass(frozen=True)
class PdoEntry:
    """One object mapped into a PDO, with what the EDS says about it.

    Attributes
    ----------
    index, subindex
        Object dictionary address.
    name
        ``ParameterName`` of the object (for a record member: record name and member name).
    data_type
        CiA 301 data type code.
    bits
        Mapped length in bits.
    offset_bits
        Position of the first bit in the PDO.
    signed
        True for INTEGERn types.
    factor
        Physical value per raw count (EDS key ``Factor``, 1 if absent).
    unit
        Physical unit (EDS key ``Unit``, ``""`` if absent).
    raw_min, raw_max
        Raw field range: ``LowLimit``/``HighLimit`` if given, else the data type's range.
    limits_given
        True if the range came from ``LowLimit``/``HighLimit`` (a measuring range).
    description
        EDS key ``Description`` (``""`` if absent).
    """

    index: int
    subindex: int
    name: str
    data_type: int
    bits: int
    offset_bits: int
    signed: bool
    factor: float
    unit: str
    raw_min: int
    raw_max: int
    limits_given: bool
    description: str

    @property
    def struct_code(self) -> str:
        """The :mod:`struct` format character of the field."""
        return _STRUCT_CODES[self.data_type][0]


@dataclass(frozen=True)
class PdoLayout:
    """One PDO of a device as its EDS defines it.

    Attributes
    ----------
    kind
        ``"RPDO"`` (received by the device) or ``"TPDO"`` (sent by the device).
    number
        PDO number, 1 based (RPDO1 = 0x1400/0x1600, TPDO1 = 0x1800/0x1A00).
    cob_id
        11-bit COB-ID (node id resolved).
    enabled
        False if bit 31 (PDO not valid) of the COB-ID entry is set.
    transmission_type
        0x1400/0x1800 sub 2 (1 = synchronous, every SYNC).
    entries
        Mapped objects in frame order.
    """

    kind: str
    number: int
    cob_id: int
    enabled: bool
    transmission_type: int
    entries: tuple[PdoEntry, ...]

    @property
    def name(self) -> str:
        """``"TPDO1"`` etc."""
        return f"{self.kind}{self.number}"

    @property
    def length(self) -> int:
        """Frame length in bytes."""
        return sum(e.bits for e in self.entries) // 8

    def struct_format(self) -> str:
        """The little-endian :mod:`struct` format of the frame."""
        return "<" + "".join(e.struct_code for e in self.entries)


@dataclass(frozen=True)
class DeviceDescription:
    """What the codec and the DBC tool need from one EDS.

    Attributes
    ----------
    name
        Short device name: the EDS file stem (``"drive"``).
    path
        The EDS file.
    node_id
        CANopen node id used to resolve ``$NODEID``.
    device_name
        0x1008 manufacturer device name.
    rpdos, tpdos
        The PDOs in number order.
    sync_cob_id
        0x1005 COB-ID SYNC (11 bit), or None if the device has no 0x1005.
    sync_overflow
        0x1019 synchronous counter overflow value (0 = SYNC without counter).
    cycle_period_us
        0x1006 communication cycle period in us (0 if absent).
    emcy_cob_id
        0x1014 COB-ID EMCY (default 0x80 + node).
    heartbeat_cob_id
        0x700 + node.
    od
        The canopen object dictionary (for anything else).
    """

    name: str
    path: Path
    node_id: int
    device_name: str
    rpdos: tuple[PdoLayout, ...]
    tpdos: tuple[PdoLayout, ...]
    sync_cob_id: int | None
    sync_overflow: int
    cycle_period_us: int
    emcy_cob_id: int
    heartbeat_cob_id: int
    od: Any

    def pdo(self, name: str) -> PdoLayout:
        """Return the PDO called ``name`` (``"TPDO1"``)."""
        for pdo in (*self.rpdos, *self.tpdos):
            if pdo.name == name:
                return pdo
        raise ConfigError(f"the device has no {name}", file=str(self.path), key=name)


def _od_value(var: Any) -> Any:
    """Parameter value of an OD variable: ParameterValue (DCF) if set, else DefaultValue."""
    return var.value if var.value is not None else var.default


def _int_value(od: Any, index: int, subindex: int, path: Path, default: int | None) -> int:
    var = od.get_variable(index, subindex)
    if var is None:
        if default is None:
            raise ConfigError(
                f"object 0x{index:04X}sub{subindex} is missing", file=str(path), key=f"{index:04X}"
            )
        return default
    value = _od_value(var)
    if not isinstance(value, int):
        raise ConfigError(
            f"object 0x{index:04X}sub{subindex} has no integer default value",
            file=str(path),
            key=f"{index:04X}sub{subindex}",
            value=value,
        )
    return value


def _type_range(data_type: int, bits: int) -> tuple[int, int]:
    if data_type in _SIGNED_TYPES:
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


def _cob_id(raw: int, where: str, path: Path) -> tuple[int, bool]:
    if raw & _COB_ID_EXTENDED:
        raise ConfigError(
            f"{where}: 29-bit COB-IDs are not supported", file=str(path), value=hex(raw)
        )
    return raw & _COB_ID_MASK, not raw & _COB_ID_INVALID


def _read_pdos(od: Any, kind: str, path: Path) -> tuple[PdoLayout, ...]:
    comm_base, map_base = (0x1400, 0x1600) if kind == "RPDO" else (0x1800, 0x1A00)
    pdos = []
    for n in range(512):
        comm_index, map_index = comm_base + n, map_base + n
        if comm_index not in od:
            continue
        where = f"{kind}{n + 1} (0x{comm_index:04X}/0x{map_index:04X})"
        if map_index not in od:
            raise ConfigError(f"{where}: mapping object missing", file=str(path))
        cob_id, enabled = _cob_id(_int_value(od, comm_index, 1, path, None), where, path)
        transmission_type = _int_value(od, comm_index, 2, path, None)
        count = _int_value(od, map_index, 0, path, None)
        entries = []
        offset = 0
        for sub in range(1, count + 1):
            value = _int_value(od, map_index, sub, path, None)
            index, subindex, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
            key = f"{map_index:04X}sub{sub}"
            parent = od.get(index)
            var = od.get_variable(index, subindex)
            if var is parent and subindex != 0:
                var = None
            if var is None:
                raise ConfigError(
                    f"{where} maps object 0x{index:04X}sub{subindex}, which the EDS lacks",
                    file=str(path),
                    key=key,
                    value=hex(value),
                )
            code = _STRUCT_CODES.get(var.data_type)
            if code is None or code[1] != bits:
                raise ConfigError(
                    f"{where} maps 0x{index:04X}sub{subindex} with {bits} bits; its data type "
                    f"0x{var.data_type:04X} is not a byte-aligned integer of that size",
                    file=str(path),
                    key=key,
                    value=hex(value),
                )
            if not var.pdo_mappable:
                raise ConfigError(
                    f"{where} maps 0x{index:04X}sub{subindex}, which is not PDO mappable",
                    file=str(path),
                    key=key,
                    value=hex(value),
                )
            type_min, type_max = _type_range(var.data_type, bits)
            name = var.name if parent is var else f"{parent.name} {var.name}"
            entries.append(
                PdoEntry(
                    index=index,
                    subindex=subindex,
                    name=name,
                    data_type=var.data_type,
                    bits=bits,
                    offset_bits=offset,
                    signed=var.data_type in _SIGNED_TYPES,
                    factor=float(getattr(var, "factor", 1) or 1),
                    unit=str(getattr(var, "unit", "") or ""),
                    raw_min=type_min if var.min is None else max(type_min, int(var.min)),
                    raw_max=type_max if var.max is None else min(type_max, int(var.max)),
                    limits_given=var.min is not None or var.max is not None,
                    description=str(getattr(var, "description", "") or ""),
                )
            )
            offset += bits
        if offset > 64:
            raise ConfigError(
                f"{where} maps {offset} bits, more than the 64 of a CAN frame", file=str(path)
            )
        pdos.append(PdoLayout(kind, n + 1, cob_id, enabled, transmission_type, tuple(entries)))
    return tuple(pdos)


def load_device(path: str | Path, node_id: int) -> DeviceDescription:
    """Read an EDS into a :class:`DeviceDescription`.

    Parameters
    ----------
    path
        The EDS file.
    node_id
        CANopen node id (1..127), substituted for ``$NODEID``.

    Returns
    -------
    DeviceDescription

    Raises
    ------
    ConfigError
        If the file cannot be read or parsed, or a PDO is inconsistent.
    """
    import canopen  # deferred: canopen is only needed at start-up

    path = Path(path)
    if not 1 <= node_id <= 127:
        raise ConfigError("node id must be 1..127", file=str(path), key="node_id", value=node_id)
    try:
        od = canopen.import_od(str(path), node_id)
    except Exception as err:  # canopen raises configparser, KeyError, ValueError, OSError ...
        raise ConfigError(f"cannot read EDS: {err}", file=str(path)) from err
    device_name = od.get_variable(0x1008)
    sync_var = od.get_variable(0x1005)
    sync_cob_id = None
    if sync_var is not None:
        sync_cob_id = _int_value(od, 0x1005, 0, path, None) & _COB_ID_MASK
    return DeviceDescription(
        name=path.stem,
        path=path,
        node_id=node_id,
        device_name=str(_od_value(device_name)) if device_name is not None else path.stem,
        rpdos=_read_pdos(od, "RPDO", path),
        tpdos=_read_pdos(od, "TPDO", path),
        sync_cob_id=sync_cob_id,
        sync_overflow=_int_value(od, 0x1019, 0, path, 0),
        cycle_period_us=_int_value(od, 0x1006, 0, path, 0),
        emcy_cob_id=_int_value(od, 0x1014, 0, path, cob_emcy(node_id)) & _COB_ID_MASK,
        heartbeat_cob_id=cob_heartbeat(node_id),
        od=od,
    )


# -- compiled frames --------------------------------------------------------------------------


@dataclass(frozen=True)
class FieldLayout:
    """One field of a compiled frame.

    Attributes
    ----------
    name
        The codec's argument name (``"n_p"``).
    entry
        The EDS mapping entry it comes from.
    si_per_raw
        SI units per raw count for a physical field, None for an integer field.
    """

    name: str
    entry: PdoEntry
    si_per_raw: float | None


@dataclass(frozen=True)
class FrameLayout:
    """A compiled cyclic frame.

    Attributes
    ----------
    name
        ``"setpoint"``, ``"drive_tpdo1"``, ``"drive_tpdo2"``, ``"sensor"`` or ``"sync"``.
    cob_id
        11-bit COB-ID.
    length
        Data length in bytes (the DLC).
    fields
        In the codec's argument order (not necessarily frame order).
    layout
        The precompiled little-endian struct (fields in frame order).
    """

    name: str
    cob_id: int
    length: int
    fields: tuple[FieldLayout, ...]
    layout: struct.Struct


# Which objects each cyclic frame must map, in the codec's argument order: (index, name, phys).
_FRAME_SPECS: tuple[tuple[str, str, str, tuple[tuple[int, str, bool], ...]], ...] = (
    (
        "setpoint",
        "drive",
        "RPDO1",
        ((0x60FF, "n_p_d", True), (0x6040, "controlword", False), (0x2011, "counter", False)),
    ),
    (
        "drive_tpdo1",
        "drive",
        "TPDO1",
        ((0x6041, "statusword", False), (0x606C, "n_p", True), (0x2010, "counter", False)),
    ),
    (
        "drive_tpdo2",
        "drive",
        "TPDO2",
        ((0x6077, "tau_el", True), (0x606B, "n_p_demand", True), (0x2010, "counter", False)),
    ),
    (
        "sensor",
        "sensor",
        "TPDO1",
        (
            (0x2100, "x_s", True),
            (0x2101, "p_h", True),
            (0x2102, "status", False),
            (0x2103, "counter", False),
        ),
    ),
)


def _compile(
    name: str,
    device: DeviceDescription,
    pdo: PdoLayout,
    spec: tuple[tuple[int, str, bool], ...],
    unit_to_si: Mapping[str, float],
) -> tuple[FrameLayout, Callable[[Any], tuple[Any, ...]], Callable[[Any], tuple[Any, ...]]]:
    """Check a PDO against the fields the codec needs and compile it.

    Returns the layout, the permutation from argument order to frame order and back.
    """
    where = f"{device.name} {pdo.name} (0x{pdo.cob_id:03X})"
    if not pdo.enabled:
        raise ConfigError(f"{where} is disabled (COB-ID bit 31 set)", file=str(device.path))
    mapped = [(e.index, e.subindex) for e in pdo.entries]
    wanted = [(index, 0) for index, _, _ in spec]
    if sorted(mapped) != sorted(wanted):
        raise ConfigError(
            f"{where} must map exactly {', '.join(f'0x{i:04X}' for i, _ in wanted)}",
            file=str(device.path),
            key=pdo.name,
            value=", ".join(f"0x{i:04X}sub{s}" for i, s in mapped),
        )
    fields = []
    for index, field_name, physical in spec:
        entry = pdo.entries[mapped.index((index, 0))]
        si_per_raw = None
        if physical:
            unit_si = unit_to_si.get(entry.unit)
            if unit_si is None:
                raise ConfigError(
                    f"{where}: object 0x{index:04X} has unit {entry.unit!r}; known units: "
                    f"{', '.join(sorted(unit_to_si))}",
                    file=str(device.path),
                    key=f"{index:04X}.Unit",
                    value=entry.unit,
                )
            si_per_raw = entry.factor * unit_si
        elif entry.factor != 1.0 or entry.unit:
            raise ConfigError(
                f"{where}: integer field 0x{index:04X} must not carry Factor/Unit",
                file=str(device.path),
                key=f"{index:04X}",
            )
        fields.append(FieldLayout(field_name, entry, si_per_raw))
    order = [mapped.index((index, 0)) for index, _, _ in spec]  # frame position of arg k
    inverse = [order.index(k) for k in range(len(order))]  # arg position of frame slot k
    layout = FrameLayout(
        name=name,
        cob_id=pdo.cob_id,
        length=pdo.length,
        fields=tuple(fields),
        layout=struct.Struct(pdo.struct_format()),
    )
    # itemgetter with >= 2 items returns a tuple; every cyclic frame has >= 3 fields.
    to_frame = operator.itemgetter(*inverse)
    to_args = operator.itemgetter(*order)
    return layout, to_frame, to_args


_INF = float("inf")


def _raw(value: float, raw_per_si: float, lo: int, hi: int, field: str) -> int:
    """SI value -> raw count, rounded half to even and saturated to ``[lo, hi]``."""
    return _raw_flag(value, raw_per_si, lo, hi, field)[0]


def _raw_flag(value: float, raw_per_si: float, lo: int, hi: int, field: str) -> tuple[int, bool]:
    """Like :func:`_raw`, and whether the value was outside ``[lo, hi]`` (saturated)."""
    try:
        r = value * raw_per_si
    except OverflowError:  # an int too large for a float saturates like an infinity
        r = _INF if value > 0 else -_INF
    except TypeError as err:
        raise FrameError(f"{field}: {value!r} is not a number") from err
    if r >= hi:
        return hi, r > hi
    if r <= lo:
        return lo, r < lo
    if r != r:
        raise FrameError(f"{field}: NaN cannot be encoded")
    return round(r), False


def _rational(x: float) -> Fraction:
    """A float scale as the small rational it stands for (0.01 -> 1/100, 1/60 -> 1/60)."""
    return Fraction(x).limit_denominator(10**9)


class FrameCodec:
    """Encode and decode the cyclic frames of the bus (see the module docstring).

    Build it with :meth:`from_devices`; the constructor takes the compiled layouts.

    Attributes
    ----------
    sync_id, rpdo_id, drive_tpdo1_id, drive_tpdo2_id, sensor_tpdo_id : int
        COB-IDs of the cyclic frames.
    sync_overflow : int
        SYNC counter overflow value (0x1019): counters run 1..sync_overflow.
    rated_torque_Nm : float
        Motor rated torque that the % torque fields refer to.
    frames : Mapping[int, FrameLayout]
        The compiled layouts by COB-ID.
    """

    def __init__(
        self,
        frames: Mapping[str, FrameLayout],
        permutations: Mapping[str, tuple[Callable[[Any], Any], Callable[[Any], Any]]],
        sync_id: int,
        sync_overflow: int,
        rated_torque_Nm: float,
    ) -> None:
        self.sync_id = sync_id
        self.sync_overflow = sync_overflow
        self.rated_torque_Nm = rated_torque_Nm
        self._sync = struct.Struct("<B")
        self._layouts = dict(frames)
        sp, t1, t2, se = (frames[k] for k in ("setpoint", "drive_tpdo1", "drive_tpdo2", "sensor"))
        self.rpdo_id = sp.cob_id
        self.drive_tpdo1_id = t1.cob_id
        self.drive_tpdo2_id = t2.cob_id
        self.sensor_tpdo_id = se.cob_id
        ids = [sync_id, sp.cob_id, t1.cob_id, t2.cob_id, se.cob_id]
        if len(set(ids)) != len(ids):
            raise ConfigError(
                "the cyclic frames need distinct COB-IDs",
                value=", ".join(f"0x{i:03X}" for i in ids),
            )
        self.frames: Mapping[int, FrameLayout] = MappingProxyType(
            {sync_id: self._sync_layout(sync_id), **{f.cob_id: f for f in frames.values()}}
        )

        # Flattened constants for the hot path (read once per call from instance attributes).
        self._sp_pack, self._sp_unpack = sp.layout.pack, sp.layout.unpack
        self._sp_to, self._sp_from = permutations["setpoint"]
        self._sp_len = sp.length
        self._sp_n = _field_consts(sp.fields[0])

        self._t1_pack, self._t1_unpack = t1.layout.pack, t1.layout.unpack
        self._t1_to, self._t1_from = permutations["drive_tpdo1"]
        self._t1_len = t1.length
        self._t1_n = _field_consts(t1.fields[1])

        self._t2_pack, self._t2_unpack = t2.layout.pack, t2.layout.unpack
        self._t2_to, self._t2_from = permutations["drive_tpdo2"]
        self._t2_len = t2.length
        self._t2_tau = _field_consts(t2.fields[0])
        self._t2_n = _field_consts(t2.fields[1])

        self._se_pack, self._se_unpack = se.layout.pack, se.layout.unpack
        self._se_to, self._se_from = permutations["sensor"]
        self._se_len = se.length
        self._se_x = _field_consts(se.fields[0])
        self._se_p = _field_consts(se.fields[1])

        self._decoders: dict[int, Callable[[bytes], Any]] = {
            sync_id: self.decode_sync,
            sp.cob_id: self.decode_setpoint,
            t1.cob_id: self.decode_drive_tpdo1,
            t2.cob_id: self.decode_drive_tpdo2,
            se.cob_id: self.decode_sensor,
        }

    def _sync_layout(self, sync_id: int) -> FrameLayout:
        entry = PdoEntry(
            index=0x1005,
            subindex=0,
            name="SYNC counter",
            data_type=0x0005,
            bits=8,
            offset_bits=0,
            signed=False,
            factor=1.0,
            unit="",
            raw_min=1,
            raw_max=self.sync_overflow,
            limits_given=True,
            description="CiA 301 SYNC counter, 1..0x1019",
        )
        return FrameLayout("sync", sync_id, 1, (FieldLayout("counter", entry, None),), self._sync)

    @classmethod
    def from_devices(
        cls,
        devices_dir: Path | None = None,
        drive_node: int = 1,
        sensor_node: int = 2,
        rated_torque_Nm: float = 220.0,
    ) -> FrameCodec:
        """Compile the codec from ``drive.eds`` and ``sensor.eds``.

        Parameters
        ----------
        devices_dir
            Directory with the EDS files; default :func:`default_devices_dir`.
        drive_node, sensor_node
            CANopen node ids of drive and sensor interface.
        rated_torque_Nm
            Motor rated torque (Nm) that the drive's torque fields (0.1 % units) refer to.

        Returns
        -------
        FrameCodec

        Raises
        ------
        ConfigError
            If an EDS is missing or invalid, or a PDO does not map what the codec needs.
        """
        directory = default_devices_dir() if devices_dir is None else Path(devices_dir)
        if not rated_torque_Nm > 0.0:
            raise ConfigError(
                "rated torque must be positive", key="rated_torque_Nm", value=rated_torque_Nm
            )
        devices = {}
        for name, node in (("drive", drive_node), ("sensor", sensor_node)):
            path = directory / f"{name}.eds"
            if not path.is_file():
                raise ConfigError("device description not found", file=str(path))
            devices[name] = load_device(path, node)
        drive = devices["drive"]
        if drive.sync_cob_id is None:
            raise ConfigError("the drive EDS has no 0x1005 COB-ID SYNC", file=str(drive.path))
        if not 1 < drive.sync_overflow <= 240:
            raise ConfigError(
                "0x1019 SYNC counter overflow must be 2..240 (the frames echo the counter)",
                file=str(drive.path),
                key="1019",
                value=drive.sync_overflow,
            )
        unit_to_si = {**_UNIT_TO_SI, "%": rated_torque_Nm / 100.0}
        frames = {}
        permutations = {}
        for frame_name, device_name, pdo_name, spec in _FRAME_SPECS:
            device = devices[device_name]
            layout, to_frame, to_args = _compile(
                frame_name, device, device.pdo(pdo_name), spec, unit_to_si
            )
            frames[frame_name] = layout
            permutations[frame_name] = (to_frame, to_args)
        codec = cls(frames, permutations, drive.sync_cob_id, drive.sync_overflow, rated_torque_Nm)
        logger.debug(
            "frame codec from %s: %s",
            directory,
            ", ".join(f"{f.name} 0x{f.cob_id:03X}/{f.length}" for f in codec.frames.values()),
        )
        return codec

    # -- helpers ------------------------------------------------------------------------------

    def _wrong_length(self, cob_id: int, name: str, data: bytes, expected: int) -> FrameError:
        return FrameError(
            f"frame 0x{cob_id:03X} ({name}): {len(data)} data bytes, expected {expected}"
        )

    def next_sync_counter(self, counter: int) -> int:
        """The SYNC counter after ``counter``: 1, 2, ..., sync_overflow, 1, ... (CiA 301)."""
        return counter % self.sync_overflow + 1

    # -- SYNC ---------------------------------------------------------------------------------

    def encode_sync(self, counter: int) -> bytes:
        """SYNC frame data: the 1-byte counter, 1..sync_overflow.

        Raises
        ------
        FrameError
            If the counter is outside 1..sync_overflow.
        """
        if not 1 <= counter <= self.sync_overflow:
            raise FrameError(f"SYNC counter {counter!r} outside 1..{self.sync_overflow}")
        try:
            return self._sync.pack(counter)
        except struct.error as err:  # 1.5: in range but no integer
            raise FrameError(f"SYNC counter {counter!r} is not an integer") from err

    def decode_sync(self, data: bytes) -> int:
        """SYNC frame data -> counter.

        Raises
        ------
        FrameError
            On a length other than 1 or a counter outside 1..sync_overflow.
        """
        if len(data) != 1:
            raise self._wrong_length(self.sync_id, "SYNC", data, 1)
        counter = data[0]
        if not 1 <= counter <= self.sync_overflow:
            raise FrameError(
                f"frame 0x{self.sync_id:03X} (SYNC): counter {counter} outside "
                f"1..{self.sync_overflow}"
            )
        return counter

    # -- drive RPDO1 --------------------------------------------------------------------------

    def encode_setpoint(self, n_p_d: float, controlword: int, counter: int) -> bytes:
        """Drive RPDO1 data.

        Parameters
        ----------
        n_p_d
            Target pump speed, rev/s (0x60FF, 0.01 rpm, saturated).
        controlword
            0x6040, 0..0xFFFF.
        counter
            SYNC counter of the cycle the setpoint was computed in (0x2011), 0..255.

        Raises
        ------
        FrameError
            For NaN or an integer field out of range.
        """
        k, _, _, lo, hi = self._sp_n
        raw = _raw(n_p_d, k, lo, hi, "n_p_d")
        try:
            return self._sp_pack(*self._sp_to((raw, controlword, counter)))
        except struct.error as err:
            raise FrameError(
                f"setpoint: controlword {controlword!r} or counter {counter!r} out of range"
            ) from err

    def decode_setpoint(self, data: bytes) -> tuple[float, int, int]:
        """Drive RPDO1 data -> ``(n_p_d [rev/s], controlword, counter)``."""
        if len(data) != self._sp_len:
            raise self._wrong_length(self.rpdo_id, "drive RPDO1", data, self._sp_len)
        raw, controlword, counter = self._sp_from(self._sp_unpack(data))
        _, num, den, _, _ = self._sp_n
        return raw * num / den, controlword, counter

    # -- drive TPDO1 --------------------------------------------------------------------------

    def encode_drive_tpdo1(self, statusword: int, n_p: float, counter: int) -> bytes:
        """Drive TPDO1 data: statusword 0x6041, speed ``n_p`` [rev/s] (0x606C), SYNC echo."""
        k, _, _, lo, hi = self._t1_n
        raw = _raw(n_p, k, lo, hi, "n_p")
        try:
            return self._t1_pack(*self._t1_to((statusword, raw, counter)))
        except struct.error as err:
            raise FrameError(
                f"drive TPDO1: statusword {statusword!r} or counter {counter!r} out of range"
            ) from err

    def decode_drive_tpdo1(self, data: bytes) -> tuple[int, float, int]:
        """Drive TPDO1 data -> ``(statusword, n_p [rev/s], counter)``."""
        if len(data) != self._t1_len:
            raise self._wrong_length(self.drive_tpdo1_id, "drive TPDO1", data, self._t1_len)
        statusword, raw, counter = self._t1_from(self._t1_unpack(data))
        _, num, den, _, _ = self._t1_n
        return statusword, raw * num / den, counter

    # -- drive TPDO2 --------------------------------------------------------------------------

    def encode_drive_tpdo2(self, tau_el: float, n_p_demand: float, counter: int) -> bytes:
        """Drive TPDO2 data: torque ``tau_el`` [Nm] (0x6077), speed demand [rev/s] (0x606B)."""
        k, _, _, lo, hi = self._t2_tau
        raw_tau = _raw(tau_el, k, lo, hi, "tau_el")
        k, _, _, lo, hi = self._t2_n
        raw_n = _raw(n_p_demand, k, lo, hi, "n_p_demand")
        try:
            return self._t2_pack(*self._t2_to((raw_tau, raw_n, counter)))
        except struct.error as err:
            raise FrameError(f"drive TPDO2: counter {counter!r} out of range") from err

    def decode_drive_tpdo2(self, data: bytes) -> tuple[float, float, int]:
        """Drive TPDO2 data -> ``(tau_el [Nm], n_p_demand [rev/s], counter)``."""
        if len(data) != self._t2_len:
            raise self._wrong_length(self.drive_tpdo2_id, "drive TPDO2", data, self._t2_len)
        raw_tau, raw_n, counter = self._t2_from(self._t2_unpack(data))
        _, num_t, den_t, _, _ = self._t2_tau
        _, num_n, den_n, _, _ = self._t2_n
        return raw_tau * num_t / den_t, raw_n * num_n / den_n, counter

    # -- sensor TPDO1 -------------------------------------------------------------------------

    def encode_sensor(self, x_s: float, p_h: float, status: int, counter: int) -> bytes:
        """Sensor TPDO1 data.

        Parameters
        ----------
        x_s
            Screw position, m (0x2100, 1 um). Outside the measuring range it saturates and
            sets :data:`SENSOR_POSITION_OVERRANGE`.
        p_h
            Absolute hydraulic pressure, Pa (0x2101, 0.01 bar). Outside the measuring range it
            saturates and sets :data:`SENSOR_PRESSURE_OVERRANGE`.
        status
            Status bits to send (0x2102); the overrange bits are added.
        counter
            SYNC counter echo (0x2103).
        """
        k, _, _, lo, hi = self._se_x
        raw_x, over = _raw_flag(x_s, k, lo, hi, "x_s")
        if over:
            status |= SENSOR_POSITION_OVERRANGE
        k, _, _, lo, hi = self._se_p
        raw_p, over = _raw_flag(p_h, k, lo, hi, "p_h")
        if over:
            status |= SENSOR_PRESSURE_OVERRANGE
        try:
            return self._se_pack(*self._se_to((raw_x, raw_p, status, counter)))
        except struct.error as err:
            raise FrameError(
                f"sensor TPDO1: status {status!r} or counter {counter!r} out of range"
            ) from err

    def decode_sensor(self, data: bytes) -> tuple[float, float, int, int]:
        """Sensor TPDO1 data -> ``(x_s [m], p_h [Pa], status, counter)``."""
        if len(data) != self._se_len:
            raise self._wrong_length(self.sensor_tpdo_id, "sensor TPDO1", data, self._se_len)
        raw_x, raw_p, status, counter = self._se_from(self._se_unpack(data))
        _, num_x, den_x, _, _ = self._se_x
        _, num_p, den_p, _, _ = self._se_p
        return raw_x * num_x / den_x, raw_p * num_p / den_p, status, counter

    # -- dispatch and quantization ------------------------------------------------------------

    def decode(self, arbitration_id: int, data: bytes) -> Any:
        """Decode any cyclic frame by its COB-ID (the matching ``decode_*`` result).

        Raises
        ------
        FrameError
            For an unknown COB-ID or a malformed frame.
        """
        decoder = self._decoders.get(arbitration_id)
        if decoder is None:
            raise FrameError(f"frame 0x{arbitration_id:X} is not a cyclic frame of this bus")
        return decoder(data)

    def quantize_measurement(
        self, x_s: float, p_h: float, n_p: float, tau_el: float
    ) -> tuple[float, float, float, float]:
        """The measurements as the gateway receives them: encode, then decode.

        Parameters
        ----------
        x_s, p_h, n_p, tau_el
            Screw position [m], hydraulic pressure [Pa], pump speed [rev/s], torque [Nm].

        Returns
        -------
        tuple
            ``(x_s, p_h, n_p, tau_el)`` after the frames' rounding and saturation.
        """
        x, p, _, _ = self.decode_sensor(self.encode_sensor(x_s, p_h, 0, 0))
        _, n, _ = self.decode_drive_tpdo1(self.encode_drive_tpdo1(0, n_p, 0))
        tau, _, _ = self.decode_drive_tpdo2(self.encode_drive_tpdo2(tau_el, 0.0, 0))
        return x, p, n, tau


def _field_consts(field: FieldLayout) -> tuple[float, int, int, int, int]:
    """Hot-path constants of a physical field: ``(raw_per_si, num, den, raw_min, raw_max)``.

    Encoding multiplies by ``raw_per_si`` and rounds. Decoding computes ``raw * num / den`` in
    integers, which Python rounds correctly: 400000 um decodes to exactly 0.4 m.
    """
    if field.si_per_raw is None:  # pragma: no cover - guarded by _FRAME_SPECS
        raise ConfigError(f"field {field.name} is not physical")
    scale = _rational(field.si_per_raw)
    return (
        float(1 / scale),
        scale.numerator,
        scale.denominator,
        field.entry.raw_min,
        field.entry.raw_max,
    )
