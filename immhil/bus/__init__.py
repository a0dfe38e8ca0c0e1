"""The fieldbus: transports, bus files, device descriptions, frame codec, CANopen words.

Submodules
----------
unixcan
    ``immhil_unix``: a python-can interface over shared-memory rings and AF_UNIX wake-up
    sockets, one bus order for every listener (the default transport of tests and demo).
errframes
    Error frames in SocketCAN's form (the receive overrun), made and recognised.
eds
    The EDS -> PDO compiler: :func:`~immhil.bus.eds.load_device` reads an EDS with canopen,
    :func:`~immhil.bus.eds.compile_pdo` compiles a PDO mapping into one
    :class:`~immhil.bus.eds.PdoLayout` (a precompiled struct); generic, no immhil frame in it.
dbc
    The DBC of any EDS set (``immhil devices dbc``, ``immhil log --decode``):
    :func:`~immhil.bus.dbc.build_database` of :func:`~immhil.bus.dbc.load_devices`.
codec
    :class:`~immhil.bus.codec.FrameCodec`: SI values <-> the bytes of immhil's cyclic frames
    (setpoint, drive and sensor TPDOs), built on the PDOs of ``devices/*.eds``.
busconfig
    Bus YAML files (``configs/bus/*.yaml``): :func:`~immhil.bus.busconfig.load_bus`,
    :func:`~immhil.bus.busconfig.open_bus`.
cia301
    The CiA 301 words: the NMT slave state machine, the SDO abort codes and their meaning,
    the COB-IDs of the predefined connection set and the bits of a COB-ID entry.
cia402
    CiA 402 controlwords, statuswords and the power drive state machine.

The two are the one definition the gateway, the commissioning commands, the safety monitor and
the emulated drive use.
sdo
    SDO read/write helpers with one-line errors.
driveparams
    The one table of drive parameters (object, scale, machine field) for bring-up and
    ``immhil params``.

The names below are imported lazily, so that loading the ``immhil_unix`` interface through
python-can's entry point does not import canopen or cantools.
"""

from __future__ import annotations

from immhil.lazy import lazy_getattr

__all__ = ["BusConfig", "FrameCodec", "UnixCanBus", "load_bus", "open_bus", "vcan_available"]

_LAZY = {
    "BusConfig": "immhil.bus.busconfig",
    "load_bus": "immhil.bus.busconfig",
    "open_bus": "immhil.bus.busconfig",
    "vcan_available": "immhil.bus.busconfig",
    "FrameCodec": "immhil.bus.codec",
    "UnixCanBus": "immhil.bus.unixcan",
}


__getattr__ = lazy_getattr(__name__, _LAZY)
