"""The drive side of one SYNC, in frames (its gateway side is :mod:`immhil.gateway.decode`).

Together with :class:`~immhil.gateway.decode.GatewayCodec` this is the whole per-cycle
behaviour of the HIL loop (docs/design.md section 2):

* :class:`DriveEmulation` is what the fake inverter does on SYNC ``k``: advance plant and
  drive from ``t_{k-1}`` to ``t_k``, sample (with the seeded sensor noise), encode the TPDOs,
  then latch the RPDO received since SYNC ``k-1`` into the delay line (a missing RPDO holds
  the last setpoint; the cycle of every latch is recorded).
* :class:`GatewayCodec` is what the gateway does with the frames of cycle ``k``: decode them
  into a :class:`~immhil.control.controller.Measurement` and encode the setpoint.

The offline simulation calls both directly (function calls through the codec); the fake
inverter process and the gateway process call them from their bus loops. So the bus adds
transport, never behaviour: a lockstep HIL run and a simulation of the same scenario produce
the same setpoint frames.
"""

from __future__ import annotations

from immhil.bus.cia402 import STATUSWORD_OPERATION_ENABLED
from immhil.bus.codec import DriveFrames, FrameCodec
from immhil.config import MachineParams, MoldParams
from immhil.jit import compile_report
from immhil.plant.drive import InjectionUnit, Sample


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
        machine: MachineParams,
        mold: MoldParams,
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
        self.last_sample: Sample | None = None
        """The true sample of the last SYNC (None before the first)."""

    def sync(self, counter: int) -> DriveFrames:
        """SYNC ``k``: advance, sample and encode, then latch the pending setpoint."""
        frames = self.answer(counter)
        self.latch()
        return frames

    def answer(self, counter: int) -> DriveFrames:
        """The first half of SYNC ``k``: advance, sample and encode (the fake inverter sends
        the frames before it calls :meth:`latch`, which they do not depend on)."""
        u = self.unit
        c = self.codec
        u.advance()
        self.k += 1
        s = u.sample()
        self.last_sample = s
        x_m, p_m = u.noisy(s)
        return DriveFrames(
            c.encode_drive_tpdo1(self.statusword, s.n_p, counter),
            c.encode_drive_tpdo2(s.tau_el, s.n_demand, counter),
            c.encode_sensor(x_m, p_m + self.p_offset, self.sensor_status, counter),
        )

    def latch(self) -> None:
        """The second half of SYNC ``k``: latch the setpoint received since SYNC ``k-1`` into
        the delay line (none: hold the last one)."""
        u = self.unit
        if self._pending is None:
            self.missed_latches += 1
            u.latch(self._last)
        else:
            u.latch(self._pending)
            self._last = self._pending
            self._pending = None
            self.latched_cycles.append(self.k)

    def receive_setpoint(self, data: bytes) -> None:
        """An RPDO arrived: it is latched at the next SYNC (a later one replaces it)."""
        n_d, _, _ = self.codec.decode_setpoint(data)
        self._pending = n_d

    def receive_target(self, n_d: float) -> None:
        """A target velocity [rev/s] from an RPDO of another mapping than the codec's setpoint
        frame: latched at the next SYNC like :meth:`receive_setpoint`."""
        self._pending = float(n_d)


def warm_up_plant(
    machine: MachineParams, mold: MoldParams, codec: FrameCodec, x_start: float
) -> None:
    """Compile (or load from numba's cache) the plant and drive code a SYNC runs, on a spare
    emulation: two SYNCs with a setpoint between them, so the drive's speed loop runs too.
    Says what it compiles (:func:`immhil.jit.compile_report`)."""
    with compile_report("the plant and drive (fake inverter)"):
        spare = DriveEmulation(machine, mold, codec, x_start, seed=0)
        spare.sync(1)
        spare.receive_setpoint(codec.encode_setpoint(-1.0, 0x0F, 1))
        spare.sync(2)
        _ = spare.unit.q_no
