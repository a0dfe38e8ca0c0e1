"""EDS -> PDO compiler: device descriptions read with canopen, PDO mappings compiled to structs.

The device descriptions in ``devices/`` are the source of the bus layout. :func:`load_device`
reads one EDS (with python-canopen, ``$NODEID`` resolved) into a :class:`DeviceDescription`:
its RPDOs and TPDOs with the EDS default mapping, the SYNC, EMCY and heartbeat parameters and
the object dictionary. A PDO is compiled once, from its mapping entries (``index << 16 |
subindex << 8 | bits``) and the object metadata of the EDS (data type, access, ``PDOMapping``,
limits) and of its units file (``factor``, ``unit``, ``description``: :func:`read_od`), into a
:class:`PdoLayout`: one precompiled little-endian :class:`struct.Struct` with ``pack`` and
``unpack`` of the raw values (:func:`compile_pdo`; its refusals carry the CiA 301 SDO abort
code a device answers the same mapping with). This is the
one PDO packer of immhil: the fake inverter compiles a PDO a master remaps with it, the DBC tool
(:mod:`immhil.bus.dbc`, ``immhil devices dbc``) reads the EDS through it, and immhil's frame codec
(:class:`immhil.bus.codec.FrameCodec`) builds its cyclic frames on it.

Nothing here knows immhil's cyclic frames: any EDS with byte-aligned integer objects compiles.
:func:`default_devices_dir` and :func:`resolve_devices_dir` find the directories of device
descriptions (the ones shipped inside the package, or any directory).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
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
    cob_emcy,
    cob_heartbeat,
)
from immhil.config import read_yaml
from immhil.config.files import DEVICES_PACKAGE, shipped_dir
from immhil.errors import ConfigError, FrameError

__all__ = [
    "DeviceDescription",
    "PdoEntry",
    "PdoLayout",
    "PdoMappingError",
    "compile_pdo",
    "default_devices_dir",
    "load_device",
    "mapped_entry",
    "read_od",
    "resolve_devices_dir",
    "units_file",
]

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
        Physical value per raw count (``factor`` of the units file, 1 if absent).
    unit
        Physical unit (``unit`` of the units file, ``""`` if absent).
    raw_min, raw_max
        Raw field range: ``LowLimit``/``HighLimit`` if given, else the data type's range.
    limits_given
        True if the range came from ``LowLimit``/``HighLimit`` (a measuring range).
    description
        ``description`` of the units file (``""`` if absent).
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
        ``ABORT_NO_OBJECT`` if the object does not exist, ``ABORT_NOT_MAPPABLE`` if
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
        name=var.name if parent is var or parent is None else f"{parent.name} {var.name}",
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


UNITS_SUFFIX = ".units.yaml"
"""The project's file beside an EDS (``drive.eds`` -> ``drive.units.yaml``) with what CiA 306
has no EDS keys for: per object section (``"606C"``, ``"60C2sub1"``) the ``factor``
(physical value = raw value * factor), ``unit`` and ``description``."""
_UNIT_KEYS = frozenset({"factor", "unit", "description"})


def units_file(eds: str | Path) -> Path:
    """The units file of ``eds`` (:data:`UNITS_SUFFIX`; it need not exist)."""
    eds = Path(eds)
    return eds.with_name(eds.stem + UNITS_SUFFIX)


def read_od(path: str | Path, node_id: int) -> Any:
    """The canopen object dictionary of an EDS with the units file beside it applied
    (:data:`UNITS_SUFFIX`: ``factor``, ``unit``, ``description`` of the objects).

    Raises
    ------
    ConfigError
        If the EDS cannot be read, or the units file names an object the EDS lacks or a key
        other than those three.
    """
    import canopen  # deferred: canopen is only needed at start-up

    path = Path(path)
    try:
        od = canopen.import_od(str(path), node_id)
    except Exception as err:  # canopen raises configparser, KeyError, ValueError, OSError ...
        raise ConfigError(f"cannot read EDS: {err}", file=str(path)) from err
    units = units_file(path)
    if not units.is_file():
        return od
    table = read_yaml(units) or {}  # bounded, one ConfigError naming the file
    if not isinstance(table, dict):
        raise ConfigError("a mapping of EDS object sections is expected", file=str(units))
    for section, keys in table.items():
        index, _, sub = str(section).upper().partition("SUB")
        try:
            obj: Any = od[int(index, 16)]
            if sub:
                obj = obj[int(sub, 16)]
        except (KeyError, ValueError) as err:
            raise ConfigError(
                "no such object in the EDS", file=str(units), key=str(section)
            ) from err
        if not isinstance(keys, dict) or not set(keys) <= _UNIT_KEYS:
            raise ConfigError(
                f"the keys of an object are {', '.join(sorted(_UNIT_KEYS))}",
                file=str(units), key=str(section), value=keys,
            )  # fmt: skip
        for key, value in keys.items():
            setattr(obj, key, float(value) if key == "factor" else str(value))
    return od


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
    path = Path(path)
    if not 1 <= node_id <= 127:
        raise ConfigError("node id must be 1..127", file=str(path), key="node_id", value=node_id)
    od = read_od(path, node_id)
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
