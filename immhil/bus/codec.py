"""Frame codec: SI values <-> the bytes of the cyclic CANopen frames, compiled from the EDS files.

The device descriptions in ``devices/`` are the source of the bus layout. A PDO is compiled
once, from its mapping entries (``index << 16 | subindex << 8 | bits``) and the object metadata
of the EDS (data type, access, ``PDOMapping``, ``Factor``, ``Unit``, limits), into a
:class:`PdoLayout`: one precompiled little-endian :class:`struct.Struct` with ``pack`` and
``unpack`` of the raw values (:func:`compile_pdo`; its refusals carry the CiA 301 SDO abort
code a device answers the same mapping with). This is the one PDO packer of immhil: the fake
inverter compiles a PDO a master remaps with it, and the frame codec builds on it.

:class:`FrameCodec` turns four such PDOs into the cyclic frames of the control loop: it checks
that each maps exactly the objects the loop needs (in any order, the SYNC counter echo
optional) and adds a permutation and a scale per field. The hot-path methods then do one
``pack``/``unpack`` and a few multiplications; no dictionaries, no per-frame parsing. It is
built from

* :meth:`FrameCodec.from_devices`: the PDOs of ``drive.eds`` and ``sensor.eds`` with their EDS
  default mapping, or with the mappings a gateway chose and writes into the devices
  (``mappings={"drive_tpdo1": (0x60410010, 0x606C0020)}``);
* :meth:`FrameCodec.from_layouts`: any four compiled PDOs (e.g.
  :meth:`DeviceDescription.layout` of another drive's EDS with the mapping to write).

A frame without its SYNC counter echo (a drive without an echo object) decodes the counter
as None and ignores it when encoding; a codec with ``sync_overflow`` 0 sends the SYNC without
counter (CiA 301: 0x1019 = 0), and :meth:`FrameCodec.next_sync_counter` is then the caller's own
count 1..240 (the count the fake inverter puts into its echo objects).

Cyclic frames with the EDS default mappings (default node ids: drive 1, sensor interface 2),
all little endian:

======  ==================  ====  ===========================================================
COB-ID  frame               DLC   content (object, type, resolution)
======  ==================  ====  ===========================================================
0x080   SYNC                1     SYNC counter 1..240 (0x1019 overflow value, CiA 301);
                            (0)   no data if 0x1019 is 0
0x201   drive RPDO1         7     0x6040 controlword u16, 0x60FF target velocity i32
                                  0.01 rpm, 0x2011 setpoint counter u8
0x181   drive TPDO1         7     0x6041 statusword u16, 0x606C velocity actual i32 0.01 rpm,
                                  0x2010 SYNC counter echo u8
0x281   drive TPDO2         7     0x6077 torque actual i16 0.1 % of 0x6076, 0x606B velocity
                                  demand i32 0.01 rpm, 0x2010 SYNC counter echo u8
0x182   sensor TPDO1        8     0x2100 screw position i32 1 um, 0x2101 hydraulic pressure u16
                                  0.01 bar absolute, 0x2102 status u8, 0x2103 SYNC echo u8
======  ==================  ====  ===========================================================

Scaling comes from the EDS keys ``Factor`` and ``Unit`` (physical: raw times Factor in Unit; keys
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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from types import MappingProxyType
from typing import Any

from immhil.bus.cia301 import (
    ABORT_NO_OBJECT,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    COB_ID_CAN_ID,
    COB_ID_EXTENDED,
    COB_ID_INVALID,
    COB_SYNC,
    cob_emcy,
    cob_heartbeat,
)
from immhil.config.files import DEVICES_PACKAGE, shipped_dir
from immhil.errors import ConfigError, FrameError
from immhil.units import BAR, MM, RPM, UM

__all__ = [
    "FRAME_NAMES",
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
    "PdoMappingError",
    "compile_pdo",
    "default_devices_dir",
    "load_device",
    "mapped_entry",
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


def resolve_devices_dir(value: str | Path) -> Path:
    """The directory of a drive's ``drive.eds`` and ``sensor.eds`` named by ``value``.

    An existing directory wins; otherwise a plain name is looked up among the descriptions
    shipped with immhil (``vendor`` is ``devices/vendor/``, inside an installed package too).

    Raises
    ------
    ConfigError
        If neither exists; the message lists the shipped names.
    """
    path = Path(value)
    if path.is_dir():
        return path
    shipped = default_devices_dir()
    if path.parent == Path(".") and (shipped / path.name / "drive.eds").is_file():
        return shipped / path.name
    names = sorted(d.name for d in shipped.iterdir() if (d / "drive.eds").is_file())
    raise ConfigError(
        "no such directory of device descriptions; shipped: "
        + (", ".join(names) if names else "(none)")
        + " (or the built-in default: leave --devices out)",
        key="devices",
        value=str(value),
    )


# -- device descriptions ----------------------------------------------------------------------


class PdoMappingError(ConfigError):
    """A PDO mapping that cannot be compiled.

    Attributes
    ----------
    abort_code
        The CiA 301 SDO abort code a device answers the mapping with:
        :data:`~immhil.bus.cia301.ABORT_NO_OBJECT`, :data:`~immhil.bus.cia301.ABORT_NOT_MAPPABLE`
        or :data:`~immhil.bus.cia301.ABORT_PDO_LENGTH`.
    """

    def __init__(self, message: str, *, abort_code: int, **where: Any) -> None:
        super().__init__(message, **where)
        self.abort_code = abort_code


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

    @property
    def mapping(self) -> int:
        """The CiA 301 mapping entry of the object: ``index << 16 | subindex << 8 | bits``."""
        return self.index << 16 | self.subindex << 8 | self.bits


@dataclass(frozen=True)
class PdoLayout:
    """One PDO: communication parameters and the compiled mapping (from an EDS or a mapping a
    master wrote, see :func:`compile_pdo`).

    The frame is one precompiled little-endian :class:`struct.Struct` (:attr:`packer`):
    :meth:`pack` and :meth:`unpack` convert between the raw values of the mapped objects (in
    mapping order) and the frame bytes. This is the one PDO packer of immhil: the frame codec's
    cyclic frames and the fake inverter's remapped PDOs both use it.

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
    packer
        The compiled frame (derived from ``entries``).
    """

    kind: str
    number: int
    cob_id: int
    enabled: bool
    transmission_type: int
    entries: tuple[PdoEntry, ...]
    packer: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "packer", struct.Struct(self.struct_format()))

    @property
    def name(self) -> str:
        """``"TPDO1"`` etc."""
        return f"{self.kind}{self.number}"

    @property
    def length(self) -> int:
        """Frame length in bytes."""
        return sum(e.bits for e in self.entries) // 8

    @property
    def mapping(self) -> tuple[int, ...]:
        """The mapping entries (what 0x1600+/0x1A00+ sub 1..n hold)."""
        return tuple(e.mapping for e in self.entries)

    def struct_format(self) -> str:
        """The little-endian :mod:`struct` format of the frame."""
        return "<" + "".join(e.struct_code for e in self.entries)

    def position(self, index: int, subindex: int = 0) -> int | None:
        """Frame position of the mapped object ``index``/``subindex`` (None if not mapped)."""
        for k, e in enumerate(self.entries):
            if e.index == index and e.subindex == subindex:
                return k
        return None

    def pack(self, *raw: int) -> bytes:
        """Frame bytes from the raw values of the mapped objects, in mapping order.

        Raises
        ------
        FrameError
            If a value does not fit its object's data type.
        """
        try:
            return self.packer.pack(*raw)
        except struct.error as err:
            raise FrameError(f"{self.name} 0x{self.cob_id:03X}: {err}") from err

    def unpack(self, data: bytes) -> tuple[int, ...]:
        """Raw values of the mapped objects from the frame bytes, in mapping order.

        Raises
        ------
        FrameError
            If ``data`` has another length than the mapping.
        """
        if len(data) != self.packer.size:
            raise FrameError(
                f"frame 0x{self.cob_id:03X} ({self.name}): {len(data)} data bytes, "
                f"expected {self.packer.size}"
            )
        return self.packer.unpack(data)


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
        The PDOs in number order, with the EDS default mapping.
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
        """Return the PDO called ``name`` (``"TPDO1"``) as the EDS defines it."""
        for pdo in (*self.rpdos, *self.tpdos):
            if pdo.name == name:
                return pdo
        raise ConfigError(f"the device has no {name}", file=str(self.path), key=name)

    def layout(
        self,
        name: str,
        mapping: Sequence[int] | None = None,
        *,
        cob_id: int | None = None,
        transmission_type: int | None = None,
    ) -> PdoLayout:
        """The PDO called ``name`` with another mapping and/or communication parameters.

        Parameters
        ----------
        name
            ``"RPDO1"``, ``"TPDO2"``, ...
        mapping
            Mapping entries ``index << 16 | subindex << 8 | bits`` in frame order (what a
            master writes into 0x1600+/0x1A00+); default the EDS default mapping.
        cob_id, transmission_type
            Default the EDS values.

        Raises
        ------
        PdoMappingError
            If the mapping names an object the EDS lacks, that cannot be mapped into this
            PDO, or that is longer than a CAN frame.
        ConfigError
            If the device has no such PDO.
        """
        pdo = self.pdo(name)
        if mapping is None and cob_id is None and transmission_type is None:
            return pdo
        return compile_pdo(
            self.od,
            pdo.kind,
            pdo.number,
            pdo.mapping if mapping is None else mapping,
            cob_id=pdo.cob_id if cob_id is None else cob_id,
            transmission_type=(
                pdo.transmission_type if transmission_type is None else transmission_type
            ),
            path=self.path,
        )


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
    if raw & COB_ID_EXTENDED:
        raise ConfigError(
            f"{where}: 29-bit COB-IDs are not supported", file=str(path), value=hex(raw)
        )
    return raw & COB_ID_CAN_ID, not raw & COB_ID_INVALID


def mapped_entry(
    od: Any, kind: str, value: int, offset_bits: int = 0, *, where: str = "", path: Any = None
) -> PdoEntry:
    """Check one mapping entry against the object dictionary and describe the object.

    Parameters
    ----------
    od
        The canopen object dictionary of the device.
    kind
        ``"RPDO"`` (the object must be writable) or ``"TPDO"`` (readable).
    value
        The mapping entry ``index << 16 | subindex << 8 | bits``.
    offset_bits
        Position of the object in the frame.
    where, path
        For the error message.

    Raises
    ------
    PdoMappingError
        :data:`ABORT_NO_OBJECT` if the object does not exist, :data:`ABORT_NOT_MAPPABLE` if
        it is not PDO mappable, has the wrong access for the direction, or is mapped with
        another length than its data type's (only whole byte-aligned integers are mapped).
    """
    index, subindex, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
    file = None if path is None else str(path)
    key = f"0x{index:04X}sub{subindex}"
    parent = od.get(index) if index else None
    var = od.get_variable(index, subindex) if parent is not None else None
    if var is parent and subindex != 0:
        var = None
    if var is None:
        raise PdoMappingError(
            f"{where} maps object {key}, which the EDS lacks",
            abort_code=ABORT_NO_OBJECT,
            file=file,
            value=hex(value),
        )
    code = _STRUCT_CODES.get(var.data_type)
    if code is None or code[1] != bits:
        raise PdoMappingError(
            f"{where} maps {key} with {bits} bits; its data type 0x{var.data_type:04X} is not "
            "a byte-aligned integer of that size",
            abort_code=ABORT_NOT_MAPPABLE,
            file=file,
            value=hex(value),
        )
    if not var.pdo_mappable:
        raise PdoMappingError(
            f"{where} maps {key}, which is not PDO mappable",
            abort_code=ABORT_NOT_MAPPABLE,
            file=file,
            value=hex(value),
        )
    if not (var.writable if kind == "RPDO" else var.readable):
        raise PdoMappingError(
            f"{where} maps {key} ({var.access_type}), which a {kind} cannot "
            + ("write" if kind == "RPDO" else "read"),
            abort_code=ABORT_NOT_MAPPABLE,
            file=file,
            value=hex(value),
        )
    type_min, type_max = _type_range(var.data_type, bits)
    return PdoEntry(
        index=index,
        subindex=subindex,
        name=var.name if parent is var else f"{parent.name} {var.name}",
        data_type=var.data_type,
        bits=bits,
        offset_bits=offset_bits,
        signed=var.data_type in _SIGNED_TYPES,
        factor=float(getattr(var, "factor", 1) or 1),
        unit=str(getattr(var, "unit", "") or ""),
        raw_min=type_min if var.min is None else max(type_min, int(var.min)),
        raw_max=type_max if var.max is None else min(type_max, int(var.max)),
        limits_given=var.min is not None or var.max is not None,
        description=str(getattr(var, "description", "") or ""),
    )


def compile_pdo(
    od: Any,
    kind: str,
    number: int,
    mapping: Sequence[int],
    *,
    cob_id: int,
    enabled: bool = True,
    transmission_type: int = 1,
    path: Any = None,
) -> PdoLayout:
    """Compile a PDO from its mapping entries and the object metadata of the EDS.

    Parameters
    ----------
    od
        The canopen object dictionary of the device.
    kind
        ``"RPDO"`` or ``"TPDO"``.
    number
        PDO number, 1 based.
    mapping
        Mapping entries ``index << 16 | subindex << 8 | bits`` in frame order.
    cob_id, enabled, transmission_type
        Communication parameters (11-bit COB-ID).
    path
        The EDS file, for error messages.

    Returns
    -------
    PdoLayout

    Raises
    ------
    PdoMappingError
        For an entry :func:`mapped_entry` refuses, or :data:`ABORT_PDO_LENGTH` for more than
        the 64 bits of a CAN frame.
    """
    comm = (0x1400 if kind == "RPDO" else 0x1800) + number - 1
    where = f"{kind}{number} (0x{comm:04X}/0x{comm + 0x200:04X})"
    entries = []
    offset = 0
    for value in mapping:
        entry = mapped_entry(od, kind, int(value), offset, where=where, path=path)
        entries.append(entry)
        offset += entry.bits
    if offset > 64:
        raise PdoMappingError(
            f"{where} maps {offset} bits, more than the 64 of a CAN frame",
            abort_code=ABORT_PDO_LENGTH,
            file=None if path is None else str(path),
        )
    return PdoLayout(kind, number, cob_id, enabled, transmission_type, tuple(entries))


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
        mapping = [_int_value(od, map_index, sub, path, None) for sub in range(1, count + 1)]
        pdos.append(
            compile_pdo(
                od,
                kind,
                n + 1,
                mapping,
                cob_id=cob_id,
                enabled=enabled,
                transmission_type=transmission_type,
                path=path,
            )
        )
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
        sync_cob_id = _int_value(od, 0x1005, 0, path, None) & COB_ID_CAN_ID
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
        emcy_cob_id=_int_value(od, 0x1014, 0, path, cob_emcy(node_id)) & COB_ID_CAN_ID,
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
        The mapped fields in the codec's argument order (not necessarily frame order); the
        SYNC counter echo only if the PDO maps it.
    layout
        The precompiled little-endian struct (fields in frame order): ``pdo.packer``.
    pdo
        The compiled PDO the frame is (None for the SYNC).
    """

    name: str
    cob_id: int
    length: int
    fields: tuple[FieldLayout, ...]
    layout: struct.Struct
    pdo: PdoLayout | None = None

    @property
    def has_echo(self) -> bool:
        """True if the frame carries a SYNC counter (echo) field."""
        return any(f.name == "counter" for f in self.fields)


# Per cyclic frame: the objects it must map, in the codec's argument order (index, name,
# physical), and the optional SYNC counter echo object (argument "counter", last).
_FRAME_SPECS: tuple[tuple[str, str, str, tuple[tuple[int, str, bool], ...], int], ...] = (
    (
        "setpoint",
        "drive",
        "RPDO1",
        ((0x60FF, "n_p_d", True), (0x6040, "controlword", False)),
        0x2011,
    ),
    (
        "drive_tpdo1",
        "drive",
        "TPDO1",
        ((0x6041, "statusword", False), (0x606C, "n_p", True)),
        0x2010,
    ),
    (
        "drive_tpdo2",
        "drive",
        "TPDO2",
        ((0x6077, "tau_el", True), (0x606B, "n_p_demand", True)),
        0x2010,
    ),
    (
        "sensor",
        "sensor",
        "TPDO1",
        ((0x2100, "x_s", True), (0x2101, "p_h", True), (0x2102, "status", False)),
        0x2103,
    ),
)

FRAME_NAMES = tuple(spec[0] for spec in _FRAME_SPECS)
"""The cyclic PDO frames of the codec: ``setpoint`` (drive RPDO1), ``drive_tpdo1``,
``drive_tpdo2``, ``sensor`` (sensor TPDO1)."""

_NO_ECHO = (None,)
_OWN_SYNC_CYCLE = 240  # the count of a SYNC without counter (a device's own count)


def _compile(
    name: str,
    pdo: PdoLayout,
    spec: tuple[tuple[int, str, bool], ...],
    echo: int,
    unit_to_si: Mapping[str, float],
    where: str,
    file: str | None,
) -> tuple[FrameLayout, Callable[[Any], tuple[Any, ...]], Callable[[Any], tuple[Any, ...]]]:
    """Check a PDO against the fields the codec needs and compile it.

    Returns the layout, the permutation from argument order to frame order and back (the
    latter gives None for a counter the frame does not carry).
    """
    where = f"{where} {pdo.name} (0x{pdo.cob_id:03X})"
    if not pdo.enabled:
        raise ConfigError(f"{where} is disabled (COB-ID bit 31 set)", file=file)
    mapped = [(e.index, e.subindex) for e in pdo.entries]
    wanted = [(index, 0) for index, _, _ in spec]
    with_echo = (echo, 0) in mapped
    if with_echo:
        spec = (*spec, (echo, "counter", False))
        wanted.append((echo, 0))
    if sorted(mapped) != sorted(wanted):
        raise ConfigError(
            f"{where} must map exactly {', '.join(f'0x{i:04X}' for i, _ in wanted)}"
            + ("" if with_echo else f" (and optionally the SYNC counter echo 0x{echo:04X})"),
            file=file,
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
                    file=file,
                    key=f"{index:04X}.Unit",
                    value=entry.unit,
                )
            si_per_raw = entry.factor * unit_si
        elif entry.factor != 1.0 or entry.unit:
            raise ConfigError(
                f"{where}: integer field 0x{index:04X} must not carry Factor/Unit",
                file=file,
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
        layout=pdo.packer,
        pdo=pdo,
    )
    # itemgetter with >= 2 items returns a tuple; every cyclic frame has >= 2 fields.
    to_frame = operator.itemgetter(*inverse)
    to_args: Callable[[Any], tuple[Any, ...]] = operator.itemgetter(*order)
    if not with_echo:  # the counter argument reads the None appended to the frame values
        getter = operator.itemgetter(*order, len(order))

        def to_args(values: Any, _get: Any = getter) -> tuple[Any, ...]:
            return _get(values + _NO_ECHO)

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

    Build it with :meth:`from_devices` (the EDS default mappings, or mappings a gateway chose)
    or :meth:`from_layouts` (compiled PDOs from anywhere); the constructor takes the compiled
    frames.

    Attributes
    ----------
    sync_id, rpdo_id, drive_tpdo1_id, drive_tpdo2_id, sensor_tpdo_id : int
        COB-IDs of the cyclic frames.
    sync_overflow : int
        SYNC counter overflow value (0x1019): counters run 1..sync_overflow; 0: the SYNC
        carries no counter (:meth:`next_sync_counter` then counts 1..240 for the caller).
    rated_torque_Nm : float
        Motor rated torque that the % torque fields refer to.
    frames : Mapping[int, FrameLayout]
        The compiled layouts by COB-ID.
    layouts : Mapping[str, FrameLayout]
        The compiled layouts by frame name (:data:`FRAME_NAMES`).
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
        self._cycle = sync_overflow or _OWN_SYNC_CYCLE
        self.rated_torque_Nm = rated_torque_Nm
        self._sync = struct.Struct("<B" if sync_overflow else "<")
        self._layouts = dict(frames)
        self.layouts: Mapping[str, FrameLayout] = MappingProxyType(self._layouts)
        sp, t1, t2, se = (frames[k] for k in FRAME_NAMES)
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
        if not self.sync_overflow:
            return FrameLayout("sync", sync_id, 0, (), self._sync)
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
    def from_layouts(
        cls,
        layouts: Mapping[str, PdoLayout],
        *,
        sync_cob_id: int = COB_SYNC,
        sync_overflow: int = 240,
        rated_torque_Nm: float = 220.0,
        where: str = "",
        file: str | None = None,
    ) -> FrameCodec:
        """Compile the codec from one PDO per cyclic frame.

        This is how a gateway builds the codec for the mapping it writes into a drive (the
        EDS default mapping or not): each :class:`PdoLayout` (from :func:`compile_pdo` or
        :meth:`DeviceDescription.layout`) must map exactly the objects of its frame, in any
        order, and may leave out the frame's SYNC counter echo (a drive without an echo
        object: the decoders then return None for the counter, the encoders ignore it).

        ============  ==================================  ==========================
        frame         must map                            optional echo
        ============  ==================================  ==========================
        setpoint      0x6040, 0x60FF                      0x2011 setpoint counter
        drive_tpdo1   0x6041, 0x606C                      0x2010 SYNC counter echo
        drive_tpdo2   0x6077, 0x606B                      0x2010 SYNC counter echo
        sensor        0x2100, 0x2101, 0x2102              0x2103 SYNC counter echo
        ============  ==================================  ==========================

        Parameters
        ----------
        layouts
            The PDO of each frame name of :data:`FRAME_NAMES`.
        sync_cob_id
            COB-ID SYNC (0x1005).
        sync_overflow
            0x1019: 0 (SYNC without counter) or 2..240.
        rated_torque_Nm
            Motor rated torque (Nm) that the drive's torque fields (0.1 % units) refer to.
        where, file
            For error messages (device name, EDS file).

        Raises
        ------
        ConfigError
            If a frame is missing or does not map what it must, or the SYNC parameters are
            out of range.
        """
        origins = {name: (where or name, file) for name in FRAME_NAMES}
        return cls._build(layouts, origins, sync_cob_id, sync_overflow, rated_torque_Nm)

    @classmethod
    def _build(
        cls,
        layouts: Mapping[str, PdoLayout],
        origins: Mapping[str, tuple[str, str | None]],
        sync_cob_id: int,
        sync_overflow: int,
        rated_torque_Nm: float,
    ) -> FrameCodec:
        """:meth:`from_layouts` with a ``(device name, file)`` per frame for the messages."""
        file = origins[FRAME_NAMES[0]][1]
        if not rated_torque_Nm > 0.0:
            raise ConfigError(
                "rated torque must be positive", key="rated_torque_Nm", value=rated_torque_Nm
            )
        if sync_overflow != 0 and not 1 < sync_overflow <= 240:
            raise ConfigError(
                "0x1019 SYNC counter overflow must be 0 (no counter) or 2..240",
                file=file,
                key="1019",
                value=sync_overflow,
            )
        missing = [name for name in FRAME_NAMES if name not in layouts]
        if missing:
            raise ConfigError(f"no PDO for the frames {', '.join(missing)}", file=file)
        unit_to_si = {**_UNIT_TO_SI, "%": rated_torque_Nm / 100.0}
        frames = {}
        permutations = {}
        for frame_name, _, _, spec, echo in _FRAME_SPECS:
            where, frame_file = origins[frame_name]
            layout, to_frame, to_args = _compile(
                frame_name, layouts[frame_name], spec, echo, unit_to_si, where, frame_file
            )
            frames[frame_name] = layout
            permutations[frame_name] = (to_frame, to_args)
        return cls(
            frames, permutations, sync_cob_id & COB_ID_CAN_ID, sync_overflow, rated_torque_Nm
        )

    @classmethod
    def from_devices(
        cls,
        devices_dir: Path | None = None,
        drive_node: int = 1,
        sensor_node: int = 2,
        rated_torque_Nm: float = 220.0,
        *,
        mappings: Mapping[str, Sequence[int]] | None = None,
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
        mappings
            Per frame name (:data:`FRAME_NAMES`) the mapping entries ``index << 16 |
            subindex << 8 | bits`` that replace the EDS default mapping of its PDO (what a
            gateway writes into the device by the CiA 301 procedure); see
            :meth:`from_layouts` for what each frame must map.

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
        unknown = sorted(set(mappings or ()) - set(FRAME_NAMES))
        if unknown:
            raise ConfigError(
                f"unknown frames {', '.join(unknown)}; the frames are {', '.join(FRAME_NAMES)}"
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
        layouts = {}
        origins = {}
        for frame_name, device_name, pdo_name, _, _ in _FRAME_SPECS:
            device = devices[device_name]
            mapping = None if mappings is None else mappings.get(frame_name)
            layouts[frame_name] = device.layout(pdo_name, mapping)
            origins[frame_name] = (device.name, str(device.path))
        codec = cls._build(
            layouts, origins, drive.sync_cob_id, drive.sync_overflow, rated_torque_Nm
        )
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
        """The SYNC counter after ``counter``: 1, 2, ..., sync_overflow, 1, ... (CiA 301); for a
        SYNC without counter (``sync_overflow`` 0) the caller's own count 1..240."""
        return counter % self._cycle + 1

    # -- SYNC ---------------------------------------------------------------------------------

    def encode_sync(self, counter: int) -> bytes:
        """SYNC frame data: the 1-byte counter, 1..sync_overflow (no data if ``sync_overflow``
        is 0: the counter is then only the caller's count and is not sent).

        Raises
        ------
        FrameError
            If the counter is outside 1..sync_overflow.
        """
        if not self.sync_overflow:
            return b""
        if not 1 <= counter <= self.sync_overflow:
            raise FrameError(f"SYNC counter {counter!r} outside 1..{self.sync_overflow}")
        try:
            return self._sync.pack(counter)
        except struct.error as err:  # 1.5: in range but no integer
            raise FrameError(f"SYNC counter {counter!r} is not an integer") from err

    def decode_sync(self, data: bytes) -> int | None:
        """SYNC frame data -> counter (None for the SYNC without counter of ``sync_overflow``
        0).

        Raises
        ------
        FrameError
            On a length other than 1 (0 without counter) or a counter outside
            1..sync_overflow.
        """
        expected = 1 if self.sync_overflow else 0
        if len(data) != expected:
            raise self._wrong_length(self.sync_id, "SYNC", data, expected)
        if not expected:
            return None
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
