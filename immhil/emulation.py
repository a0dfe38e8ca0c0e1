"""The drive side of one SYNC and the gateway side of one cycle, in frames.

These two classes are the whole per-cycle behaviour of the HIL loop (DESIGN.md section 2):

* :class:`DriveEmulation` is what the fake inverter does on SYNC ``k``: advance plant and
  drive from ``t_{k-1}`` to ``t_k``, sample (with the seeded sensor noise), encode the TPDOs,
  then latch the RPDO received since SYNC ``k-1`` into the delay line (a missing RPDO holds
  the last setpoint; the cycle of every latch is recorded).
* :class:`GatewayCodec` is what the gateway does with the frames of cycle ``k``: decode them
  into a :class:`~immhil.controller.Measurement` and encode the setpoint.

The offline simulation calls both directly (function calls through the codec); the fake
inverter process and the gateway process call them from their bus loops. So the bus adds
transport, never behaviour: a lockstep HIL run and a simulation of the same scenario produce
the same setpoint frames.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from immhil.bus.codec import FrameCodec
from immhil.controller import Measurement
from immhil.drive import InjectionUnit

CONTROLWORD_ENABLE_OPERATION = 0x000F
"""CiA 402 controlword 'enable operation' (switch on, enable voltage, quick stop off, enable)."""
STATUSWORD_OPERATION_ENABLED = 0x0027
"""CiA 402 statusword 'operation enabled' (ready, switched on, op. enabled, quick stop off)."""


@dataclass(frozen=True, slots=True)
class DriveFrames:
    """The three TPDO payloads of one SYNC."""

    drive1: bytes
    drive2: bytes
    sensor: bytes


class DriveEmulation:
    """Drive and sensor interface of the injection unit on the bus, one SYNC at a time.

    Parameters
    ----------
    machine, mold
        The true machine and mold (the plant).
    codec
        The frame codec.
    x_start
        Screw position at the start of the cycle [m].
    seed
        Seed of the sensor noise (``None``: no noise).
    delay_cycles
        Override of the machine's delay line length ``D``.
    """

    def __init__(
        self,
        machine: object,
        mold: object,
        codec: FrameCodec,
        x_start: float,
        *,
        seed: int | None = None,
        delay_cycles: int | None = None,
    ) -> None:
        self.codec = codec
        self.unit = InjectionUnit(machine, mold, x_start, seed=seed, delay_cycles=delay_cycles)
        self.statusword = STATUSWORD_OPERATION_ENABLED
        self.sensor_status = 0
        self.p_offset = 0.0
        """Added to the measured pressure [Pa] (sensor zero calibration, object 0x2104)."""
        self._pending: float | None = None
        self._last = 0.0
        self.k = 0
        self.latched_cycles: list[int] = []
        """SYNC number at which each received setpoint was latched (in order of arrival)."""
        self.missed_latches = 0
        """SYNCs at which no new setpoint had arrived (the last one was held)."""
        self.last_sample = None

    def sync(self, counter: int) -> DriveFrames:
        """SYNC ``k``: advance, sample and encode, then latch the pending setpoint."""
        u = self.unit
        c = self.codec
        u.advance()
        self.k += 1
        s = u.sample()
        self.last_sample = s
        x_m, p_m = u.noisy(s)
        frames = DriveFrames(
            c.encode_drive_tpdo1(self.statusword, s.n_p, counter),
            c.encode_drive_tpdo2(s.tau_el, s.n_demand, counter),
            c.encode_sensor(x_m, p_m + self.p_offset, self.sensor_status, counter),
        )
        if self._pending is None:
            self.missed_latches += 1
            u.latch(self._last)
        else:
            u.latch(self._pending)
            self._last = self._pending
            self._pending = None
            self.latched_cycles.append(self.k)
        return frames

    def receive_setpoint(self, data: bytes) -> None:
        """An RPDO arrived: it is latched at the next SYNC (a later one replaces it)."""
        n_d, _, _ = self.codec.decode_setpoint(data)
        self._pending = n_d


def decode_cycle(codec: FrameCodec, k: int, frames: DriveFrames) -> tuple[Measurement, int]:
    """The measurement of cycle ``k`` from its three TPDOs, and the sensor status byte.

    Raises
    ------
    FrameError
        If a payload has the wrong length.
    """
    _, n_p, _ = codec.decode_drive_tpdo1(frames.drive1)
    tau, _, _ = codec.decode_drive_tpdo2(frames.drive2)
    x_s, p_h, status, _ = codec.decode_sensor(frames.sensor)
    return Measurement(k, x_s, p_h, n_p, tau), status


class GatewayCodec:
    """Decode a cycle's frames into a measurement; encode setpoints and hash them."""

    def __init__(self, codec: FrameCodec) -> None:
        self.codec = codec
        self._hash = hashlib.sha256()
        self.setpoints = 0

    def measurement(self, k: int, frames: DriveFrames) -> Measurement:
        """The :class:`~immhil.controller.Measurement` of cycle ``k`` from its three TPDOs."""
        return decode_cycle(self.codec, k, frames)[0]

    def setpoint(
        self, n_p_d: float, counter: int, controlword: int = CONTROLWORD_ENABLE_OPERATION
    ) -> bytes:
        """The RPDO payload for ``n_p_d`` [rev/s]; it enters ``setpoints_sha256``."""
        data = self.codec.encode_setpoint(n_p_d, controlword, counter)
        self._hash.update(data)
        self.setpoints += 1
        return data

    @property
    def setpoints_sha256(self) -> str:
        """SHA-256 over every setpoint payload encoded so far, in order."""
        return self._hash.hexdigest()
