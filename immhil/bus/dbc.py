"""The DBC of a set of EDS files: every frame of the bus they describe, for cantools and log
viewers (``immhil devices dbc``, ``immhil log --decode``; ``devices/immhil.dbc`` is its output
for immhil's own drive and sensor at nodes 1 and 2).

What goes into the DBC
----------------------
- ``SYNC`` (0x1005 of the devices, sender ``GATEWAY``): immhil's SYNC, the 1-byte counter
  1..:data:`~immhil.bus.codec.GATEWAY_SYNC_OVERFLOW` that the bring-up writes into 0x1019 of a
  device that has it (no data for devices without 0x1019).
- one message per enabled PDO, named ``<DEVICE>_<TPDOn|RPDOn>`` (device = EDS file stem in
  upper case), with one little-endian signal per mapped object at its bit offset. The signal
  name is the object's ``ParameterName`` in snake case (``Velocity actual value`` ->
  ``velocity_actual_value``); TPDOs are sent by the device to ``GATEWAY``, RPDOs the other way.
  Synchronous PDOs (transmission type 1..240) get the cycle time of 0x1006.
- ``<DEVICE>_EMCY`` (0x1014, CiA 301 layout) and ``<DEVICE>_HEARTBEAT`` (0x700 + node) so
  that log viewers can name every frame of the bus. SDO and NMT are left out: they are not
  signals.

Scaling and units
-----------------
CiA 306 EDS files have no keys for scaling; immhil keeps ``factor``, ``unit`` and
``description`` of the objects in the units file beside each EDS
(:data:`immhil.bus.eds.UNITS_SUFFIX`), read with the EDS by :func:`immhil.bus.eds.load_device`,
so this module and the frame codec have one parser. ``factor`` becomes the DBC scale (offset is
always 0), ``unit`` the DBC unit, ``LowLimit``/``HighLimit`` (raw) times ``factor`` the
signal's minimum/maximum (the codec saturates there), ``description`` the signal comment. A
``%`` unit on a torque object means percent of the motor rated torque 0x6076 (CiA 402 per mille
with factor 0.1).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from immhil.bus.codec import GATEWAY_SYNC_OVERFLOW
from immhil.bus.eds import DeviceDescription, PdoLayout, default_devices_dir, load_device
from immhil.errors import ConfigError

if TYPE_CHECKING:
    from cantools.database.can import Database, Message

__all__ = [
    "DEFAULT_DEVICES",
    "MASTER",
    "build_database",
    "compare_databases",
    "dbc_text",
    "load_devices",
    "snake",
]

DEFAULT_DEVICES: tuple[tuple[str, int], ...] = (("drive.eds", 1), ("sensor.eds", 2))
"""immhil's own devices and their node ids: the EDS set of ``devices/immhil.dbc``."""
MASTER = "GATEWAY"
"""The DBC node of the master (NMT, SYNC, RPDOs)."""

NMT_STATES = {0: "boot_up", 4: "stopped", 5: "operational", 127: "pre_operational"}


def snake(name: str) -> str:
    """``"Velocity actual value"`` -> ``"velocity_actual_value"``."""
    return re.sub(r"[^0-9a-z]+", "_", name.lower()).strip("_")


def _number(x: float) -> float | int:
    """Keep integral scales integral so that the DBC reads ``(1,0)`` not ``(1.0,0)``."""
    return int(x) if float(x).is_integer() else x


def _pdo_message(device: DeviceDescription, pdo: PdoLayout) -> Message:
    from cantools.database.can import Message, Signal
    from cantools.database.conversion import BaseConversion

    node = device.name.upper()
    signals = []
    for entry in pdo.entries:
        minimum = maximum = None
        if entry.limits_given:
            minimum = _number(entry.raw_min * entry.factor)
            maximum = _number(entry.raw_max * entry.factor)
        where = f"0x{entry.index:04X}" + (f"sub{entry.subindex}" if entry.subindex else "")
        comment = f"{where} {entry.name}"
        if entry.description:
            comment += f": {entry.description}"
        signals.append(
            Signal(
                name=snake(entry.name),
                start=entry.offset_bits,
                length=entry.bits,
                byte_order="little_endian",
                is_signed=entry.signed,
                conversion=BaseConversion.factory(scale=_number(entry.factor), offset=0),
                minimum=minimum,
                maximum=maximum,
                unit=entry.unit or None,
                comment=comment,
                receivers=[node] if pdo.kind == "RPDO" else [MASTER],
            )
        )
    comm = (0x1400 if pdo.kind == "RPDO" else 0x1800) + pdo.number - 1
    synchronous = 1 <= pdo.transmission_type <= 240
    cycle_ms = device.cycle_period_us * pdo.transmission_type // 1000 if synchronous else 0
    return Message(
        frame_id=pdo.cob_id,
        name=f"{node}_{pdo.name}",
        length=pdo.length,
        signals=signals,
        comment=(
            f"{device.path.name} 0x{comm:04X}/0x{comm + 0x200:04X} {pdo.name} of node "
            f"{device.node_id}, transmission type {pdo.transmission_type}"
            + (" (synchronous)" if synchronous else "")
        ),
        senders=[MASTER] if pdo.kind == "RPDO" else [node],
        cycle_time=cycle_ms or None,
    )


def _sync_message(devices: Sequence[DeviceDescription]) -> Message | None:
    from cantools.database.can import Message, Signal

    consumers = [d for d in devices if d.sync_cob_id is not None]
    if not consumers:
        return None
    ids = {d.sync_cob_id for d in consumers}
    # immhil's SYNC: the counter the gateway writes into 0x1019 (the EDS default is 0)
    counted = {d.name: GATEWAY_SYNC_OVERFLOW if 0x1019 in d.od else 0 for d in consumers}
    overflows = set(counted.values())
    if len(ids) != 1 or len(overflows) != 1:
        raise ConfigError(
            "devices disagree on COB-ID SYNC 0x1005 or on having 0x1019",
            value=", ".join(f"{d.name}: {d.sync_cob_id}/{counted[d.name]}" for d in consumers),
        )
    overflow = overflows.pop()
    signals = []
    if overflow:
        signals.append(
            Signal(
                name="sync_counter",
                start=0,
                length=8,
                minimum=1,
                maximum=overflow,
                comment=f"CiA 301 SYNC counter, 1..{overflow} (0x1019)",
                receivers=[d.name.upper() for d in consumers],
            )
        )
    period_ms = max(d.cycle_period_us for d in consumers) // 1000
    frame_id = ids.pop()
    assert frame_id is not None, "the consumers have a 0x1005"
    return Message(
        frame_id=frame_id,
        name="SYNC",
        length=1 if overflow else 0,
        signals=signals,
        comment="CiA 301 SYNC (0x1005) produced by the gateway",
        senders=[MASTER],
        cycle_time=period_ms or None,
    )


def _emcy_message(device: DeviceDescription) -> Message:
    from cantools.database.can import Message, Signal

    node = device.name.upper()
    return Message(
        frame_id=device.emcy_cob_id,
        name=f"{node}_EMCY",
        length=8,
        signals=[
            Signal(
                "emcy_error_code",
                0,
                16,
                comment="CiA 301 emergency error code",
                receivers=[MASTER],
            ),
            Signal("error_register", 16, 8, comment="0x1001 error register", receivers=[MASTER]),
            Signal(
                "manufacturer_error_field",
                24,
                40,
                comment="manufacturer-specific",
                receivers=[MASTER],
            ),
        ],
        comment=f"CiA 301 EMCY (0x1014) of node {device.node_id}",
        senders=[node],
    )


def _nmt_choices() -> Any:
    """:data:`NMT_STATES` as cantools' signal choices."""
    from collections import OrderedDict

    return OrderedDict(NMT_STATES)


def _heartbeat_message(device: DeviceDescription) -> Message:
    from cantools.database.can import Message, Signal
    from cantools.database.conversion import BaseConversion

    node = device.name.upper()
    return Message(
        frame_id=device.heartbeat_cob_id,
        name=f"{node}_HEARTBEAT",
        length=1,
        signals=[
            Signal(
                "nmt_state",
                0,
                7,
                conversion=BaseConversion.factory(scale=1, offset=0, choices=_nmt_choices()),
                comment="CiA 301 NMT state",
                receivers=[MASTER],
            )
        ],
        comment=f"CiA 301 heartbeat of node {device.node_id}, period 0x1017",
        senders=[node],
    )


def build_database(
    devices: Sequence[DeviceDescription],
    pdos: Mapping[tuple[str, str], PdoLayout] | None = None,
) -> Database:
    """Build the DBC database for a set of devices.

    Parameters
    ----------
    devices
        The device descriptions (see :func:`immhil.bus.eds.load_device`).
    pdos
        PDOs that replace the EDS default of ``(device name, PDO name)``, e.g. the mapping a
        gateway writes (``("drive", "TPDO1")``); default none.

    Returns
    -------
    cantools.database.can.Database
        Messages sorted by COB-ID.
    """
    from cantools.database.can import Database, Node

    messages: list[Message] = []
    sync = _sync_message(devices)
    if sync is not None:
        messages.append(sync)
    for device in devices:
        own = (*device.rpdos, *device.tpdos)
        chosen = [(pdos or {}).get((device.name, p.name), p) for p in own]
        messages.extend(_pdo_message(device, p) for p in chosen if p.enabled)
        messages.append(_emcy_message(device))
        messages.append(_heartbeat_message(device))
    seen: dict[int, str] = {}
    for msg in messages:
        if msg.frame_id in seen:
            raise ConfigError(
                f"COB-ID 0x{msg.frame_id:03X} used by {seen[msg.frame_id]} and {msg.name}"
            )
        seen[msg.frame_id] = msg.name
    messages.sort(key=lambda m: m.frame_id)
    nodes = [Node(MASTER, comment="immhil gateway: NMT master, SYNC producer")]
    nodes += [Node(d.name.upper(), comment=f"{d.device_name}, node {d.node_id}") for d in devices]
    return Database(messages=messages, nodes=nodes, version="")


def load_devices(specs: Sequence[str] | None = None) -> list[DeviceDescription]:
    """Read ``EDS[:NODE]`` specs (default: immhil's own drive and sensor, nodes 1 and 2); a
    ``drive.eds`` or ``sensor.eds`` without a node id gets 1 or 2.

    Raises
    ------
    ConfigError
        For a spec without a node id that needs one, or an EDS that does not load.
    """
    if not specs:
        return [load_device(default_devices_dir() / name, node) for name, node in DEFAULT_DEVICES]
    devices = []
    for spec in specs:
        path, _, node = spec.rpartition(":") if ":" in spec else (spec, "", "")
        if not node:
            defaults = dict(DEFAULT_DEVICES)
            if Path(path).name not in defaults:
                raise ConfigError("give the node id as EDS:NODE", value=spec)
            node = str(defaults[Path(path).name])
        try:
            node_id = int(node, 0)
        except ValueError as err:
            raise ConfigError("node id is not an integer", value=spec) from err
        devices.append(load_device(path, node_id))
    return devices


def dbc_text(db: Database) -> str:
    """The DBC file text of a database (LF line ends, so that git diffs stay readable)."""
    return db.as_dbc_string().replace("\r\n", "\n")


def compare_databases(expected: Database, actual: Database) -> list[str]:
    """List the differences that matter between two DBC databases (empty if they agree).

    Compares message ids, names, lengths, senders and cycle times and, per signal, name, start
    bit, length, byte order, signedness, scale, offset, minimum, maximum, unit and choices.
    """
    diffs: list[str] = []
    exp = {m.frame_id: m for m in expected.messages}
    act = {m.frame_id: m for m in actual.messages}
    for frame_id in sorted(exp.keys() - act.keys()):
        diffs.append(f"0x{frame_id:03X} {exp[frame_id].name}: missing")
    for frame_id in sorted(act.keys() - exp.keys()):
        diffs.append(f"0x{frame_id:03X} {act[frame_id].name}: unexpected")
    for frame_id in sorted(exp.keys() & act.keys()):
        a, b = exp[frame_id], act[frame_id]
        where = f"0x{frame_id:03X} {a.name}"
        for attr in ("name", "length", "senders", "cycle_time", "is_extended_frame"):
            if getattr(a, attr) != getattr(b, attr):
                diffs.append(f"{where}: {attr} {getattr(a, attr)!r} != {getattr(b, attr)!r}")
        sa = {s.name: s for s in a.signals}
        sb = {s.name: s for s in b.signals}
        if list(sa) != list(sb):
            diffs.append(f"{where}: signals {list(sa)} != {list(sb)}")
        for name in sa.keys() & sb.keys():
            x, y = sa[name], sb[name]
            for attr in (
                "start",
                "length",
                "byte_order",
                "is_signed",
                "scale",
                "offset",
                "minimum",
                "maximum",
                "unit",
                "choices",
            ):
                vx, vy = getattr(x, attr), getattr(y, attr)
                if attr == "choices":
                    vx = {int(k): str(v) for k, v in (vx or {}).items()}
                    vy = {int(k): str(v) for k, v in (vy or {}).items()}
                if vx != vy:
                    diffs.append(f"{where}.{name}: {attr} {vx!r} != {vy!r}")
    return diffs
