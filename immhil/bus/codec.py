"""Frame codec: SI values <-> the bytes of immhil's cyclic CANopen frames.

:class:`FrameCodec` turns four PDOs, compiled from the EDS files by :mod:`immhil.bus.eds`
(:class:`~immhil.bus.eds.PdoLayout`, one precompiled :class:`struct.Struct` each), into the
cyclic frames of the control loop: the setpoint (drive RPDO1), the drive's two TPDOs and the
sensor's TPDO.

It checks that each maps exactly the objects the loop needs (in any order, the SYNC counter echo
optional) and adds a permutation and a scale per field. The hot-path methods then do one
``pack``/``unpack`` and a few multiplications; no dictionaries, no per-frame parsing. It is
built from

* :meth:`FrameCodec.from_devices`: the PDOs of ``drive.eds`` and ``sensor.eds`` with their EDS
  default mapping, or with the mappings a gateway chose and writes into the devices
  (``mappings={"drive_tpdo1": (0x60410010, 0x606C0020)}``), and immhil's SYNC (counter
  1..:data:`GATEWAY_SYNC_OVERFLOW` if the drive has 0x1019, which the bring-up writes; the
  EDS default of 0x1019 is 0);
* :meth:`FrameCodec.from_layouts`: any four compiled PDOs (e.g.
  :meth:`~immhil.bus.eds.DeviceDescription.layout` of another drive's EDS with the mapping to
  write).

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

Scaling comes from the ``factor`` and ``unit`` of the object in the units file beside the EDS
(physical: raw times factor in unit; :data:`immhil.bus.eds.UNITS_SUFFIX`), the field range from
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
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import MappingProxyType
from typing import Any

from immhil.bus.cia301 import COB_ID_CAN_ID
from immhil.bus.eds import PdoEntry, PdoLayout, default_devices_dir, load_device
from immhil.errors import ConfigError, FrameError
from immhil.units import BAR, MM, RPM, UM

__all__ = [
    "FRAME_NAMES",
    "GATEWAY_SYNC_OVERFLOW",
    "SENSOR_POSITION_ERROR",
    "SENSOR_POSITION_OVERRANGE",
    "SENSOR_PRESSURE_ERROR",
    "SENSOR_PRESSURE_OVERRANGE",
    "DriveFrames",
    "FieldLayout",
    "FrameCodec",
    "FrameLayout",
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
GATEWAY_SYNC_OVERFLOW = 240
"""The SYNC counter overflow (0x1019) of immhil's SYNC: the gateway writes it at bring-up into
a node that has 0x1019 (counters 1..240, echoed by immhil's frames); the EDS files default to
CiA 301's 0 (a SYNC without counter), as a typical drive does."""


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
                f"{where}: integer field 0x{index:04X} must not carry a factor or unit",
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
        sync_cob_id: int = 0x080,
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
        sync_id = sync_cob_id & COB_ID_CAN_ID
        return cls(frames, permutations, sync_id, sync_overflow, rated_torque_Nm)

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
        overflow = GATEWAY_SYNC_OVERFLOW if 0x1019 in drive.od else 0
        codec = cls._build(layouts, origins, drive.sync_cob_id, overflow, rated_torque_Nm)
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
