"""The gateway: bring-up of a CiA 402 drive, the 1 kHz cyclic loop, supervision, logs, HIL.

Submodules
----------
bringup
    :class:`~.bringup.Gateway`: boot-up, identity, limits, mode, NMT, CiA 402 by SDO; runs
    one injection cycle with :meth:`~.bringup.Gateway.run`.
loop
    :class:`~.loop.CyclicLoop` (SYNC, receive, supervise, control, record, stop),
    :class:`~.loop.LoopOptions`, :class:`~.loop.LoopResult`, :class:`~.loop.RealClock`.
decode
    :class:`~.decode.GatewayCodec`: the frames of a cycle -> measurement; setpoint -> RPDO.
safety
    :class:`~.safety.SafetyMonitor`: every frame and setpoint checked; the safe stop.
runlog
    :class:`~.runlog.RunLogger`: the writer thread of ``frames.log``, ``cycles.csv`` and
    ``events.csv``.
hil
    :func:`~.hil.run_hil`: one HIL run against a drive or a fake-inverter process
    (:class:`~.hil.FakeInverterProcess`).

The names of the former module ``immhil.gateway`` and the main names above are importable
from here; they are imported on first use (PEP 562).
"""

from __future__ import annotations

from immhil.lazy import lazy_getattr

_LAZY = {
    "Gateway": "immhil.gateway.bringup",
    "CycleStats": "immhil.gateway.loop",
    "CyclicLoop": "immhil.gateway.loop",
    "LoopOptions": "immhil.gateway.loop",
    "LoopResult": "immhil.gateway.loop",
    "RealClock": "immhil.gateway.loop",
    "RunLogger": "immhil.gateway.runlog",
    "GatewayCodec": "immhil.gateway.decode",
    "SafetyMonitor": "immhil.gateway.safety",
    "FakeInverterProcess": "immhil.gateway.hil",
    "run_hil": "immhil.gateway.hil",
    "interpolate_held": "immhil.record.metrics",
}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)
