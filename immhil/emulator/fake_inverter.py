"""The fake inverter: a CANopen slave process that emulates drive, sensor interface and plant.

One process plays two CANopen nodes on one bus (docs/design.md sections 1-3): the servo drive of
the pump motor (CiA 402, cyclic synchronous velocity, default node 1) and the sensor interface
of the injection unit (default node 2). Behind them runs the injection unit itself
(:class:`~immhil.emulator.sync.DriveEmulation`: delay line, speed PI and limits, complete plant
model, mold, seeded sensor noise), the same object the offline simulation uses, so the bus
adds transport, never behaviour. What of CiA 301 and CiA 402 the two nodes implement, and what
not, is the table of docs/canopen.md.

This module is the process entry point (``python -m immhil.emulator.fake_inverter``) and keeps
the names other modules import; the parts live in :mod:`immhil.emulator`:

============================================  ===================================================
:mod:`~immhil.emulator.inverter`              :class:`FakeInverter`: composes the parts, routes
                                              the frames, life cycle (boot, serve, thread)
:mod:`~immhil.emulator.node`                  one CANopen node: SDO server, EMCY, heartbeat,
                                              NMT state machine, SYNC and PDO parameters
                                              (dynamic mapping, CiA 301)
:mod:`~immhil.emulator.nmt`                   NMT commands and resets of the two nodes
:mod:`~immhil.emulator.od`                    SDO read/write handlers (objects with behaviour)
:mod:`~immhil.emulator.limits`                the drive limits the objects set
:mod:`~immhil.emulator.pdo`                   SYNC -> DriveEmulation -> TPDOs, RPDOs;
                                              transmission types, event timer, RTR
:mod:`~immhil.emulator.servo`                 CiA 402 device: state machine, power stage,
                                              statusword, faults, option codes (0x605A,
                                              0x605E, 0x6007), quick stop / fault ramps
:mod:`~immhil.emulator.watchdog`              the SYNC watchdog
:mod:`~immhil.emulator.emcy`                  EMCY codes, error register, EMCY payload
:mod:`~immhil.emulator.cycles`                injection cycles, plant time, noise seeds
:mod:`~immhil.emulator.recorder`              the record CSV
:mod:`~immhil.emulator.counters`              what the fake inverter has seen and done
:mod:`~immhil.emulator.faults`                the seeded fault injection (``--faults``)
:mod:`~immhil.emulator.process`               options, signals, bus, ``main``
============================================  ===================================================

Command line (the same as ``immhil fake-inverter``)::

    python -m immhil.emulator.fake_inverter --bus local --machine default --mold plate \\
        [--channel C] [--delay-cycles 2] [--seed N | --no-noise] [--record FILE]

runs until SIGINT or SIGTERM (bus shut down, exit status 130 or 143; 2 for a bad option or
configuration, 4 for a bus that cannot be opened); see :func:`add_arguments` and
:func:`run_fake_inverter`.
"""

from __future__ import annotations

import sys

from immhil.emulator.counters import InverterCounters
from immhil.emulator.emcy import (
    EMCY_COMMUNICATION,
    EMCY_PDO_LENGTH,
    EMCY_SYNC_LENGTH,
    EMCY_SYNC_LOST,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    EmcyCause,
)
from immhil.emulator.inverter import FakeInverter
from immhil.emulator.process import add_arguments, main, run_fake_inverter
from immhil.emulator.recorder import RECORD_COLUMNS

__all__ = [
    "EMCY_COMMUNICATION",
    "EMCY_PDO_LENGTH",
    "EMCY_SYNC_LENGTH",
    "EMCY_SYNC_LOST",
    "ERROR_REGISTER_COMMUNICATION",
    "ERROR_REGISTER_GENERIC",
    "RECORD_COLUMNS",
    "EmcyCause",
    "FakeInverter",
    "InverterCounters",
    "add_arguments",
    "main",
    "run_fake_inverter",
]

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
