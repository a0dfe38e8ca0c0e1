"""The emulated injection unit across injection cycles: emulation, plant time, noise seeds.

Writing 0x2200 starts an injection cycle: a fresh :class:`~immhil.emulator.sync.DriveEmulation`
at ``x_start`` with noise seed ``seed + i`` for the ``i``-th cycle started (``i = 0`` first), so
cycle 0 of a HIL run reproduces ``immhil sim --seed S`` (which creates
``DriveEmulation(seed=S)``) frame for frame. The drive limits written by SDO carry over
(:class:`~immhil.emulator.limits.DriveLimits`), and so does the sensor's pressure offset; the
power stage follows the CiA 402 state (:meth:`immhil.emulator.servo.ServoDrive.refresh`). For
bit-exact reproduction no SYNC may run between the 0x2200 write and the cycle's first SYNC
while the power stage is off (SYNCs advance the plant).
"""

from __future__ import annotations

from collections.abc import Callable

from immhil.bus.codec import DriveFrames, FrameCodec
from immhil.config import MachineParams, MoldParams
from immhil.emulator.counters import InverterCounters
from immhil.emulator.limits import DriveLimits
from immhil.emulator.sync import DriveEmulation, warm_up_plant

__all__ = ["InjectionCycles"]


class InjectionCycles:
    """The current :class:`DriveEmulation`, its plant time, its frame codec and its limits.

    Parameters
    ----------
    machine, mold
        :class:`immhil.config.MachineParams` and :class:`immhil.config.MoldParams`.
    codec
        The frame codec.
    make_codec
        Builds the frame codec for a rated torque [Nm] (0x6076 writes).
    limits
        The drive limits.
    seed
        Noise seed of cycle 0 (cycle ``i`` uses ``seed + i``); None: noise free.
    counters
        The fake inverter's counters (``cycles`` counts the cycles started).
    x_start, p_offset
        Screw position [m] and pressure offset [Pa] of the emulation before the first cycle
        (noise seed ``seed``).
    """

    def __init__(
        self,
        machine: MachineParams,
        mold: MoldParams,
        codec: FrameCodec,
        make_codec: Callable[[float], FrameCodec],
        limits: DriveLimits,
        seed: int | None,
        counters: InverterCounters,
        x_start: float,
        p_offset: float,
    ) -> None:
        self.machine = machine
        self.mold = mold
        self.codec = codec
        self._make_codec = make_codec
        self.limits = limits
        self.seed = seed
        self._counters = counters
        self.index = -1
        """Number of the current injection cycle (-1 before the first 0x2200 write)."""
        self.t = 0.0
        """Plant time since the start of the emulation [s]."""
        self.frames: DriveFrames | None = None
        """The TPDO payloads of the last SYNC (None after a step without SYNC)."""
        self._pending: tuple[float, int] | None = None
        self.drive = self.new_emulation(x_start, seed, p_offset)

    def new_emulation(self, x_start: float, seed: int | None, p_offset: float) -> DriveEmulation:
        """A fresh emulation at ``x_start`` [m] with the current limits and codec."""
        drive = DriveEmulation(
            self.machine,
            self.mold,
            self.codec,
            x_start,
            seed=seed,
            delay_cycles=self.limits.delay_cycles,
        )
        self.drive = drive
        drive.p_offset = p_offset  # a sensor calibration outlives the cycle
        self.limits.apply(drive.unit)
        self.frames = None
        self._pending = None
        self.t = 0.0
        return drive

    def start(self, x_start: float, p_offset: float) -> int | None:
        """Start the next injection cycle at ``x_start`` [m]; returns its noise seed."""
        self.index = self._counters.cycles
        seed = None if self.seed is None else self.seed + self.index
        self._counters.cycles += 1
        self.new_emulation(x_start, seed, p_offset)
        return seed

    def warm_up(self, x_start: float) -> None:
        """Load the compiled plant code now, not at the first SYNC (how long that takes:
        docs/realtime.md, "The default arrangement")."""
        warm_up_plant(self.machine, self.mold, self.codec, x_start)

    def set_limits(self, limits: DriveLimits) -> None:
        """New drive limits, applied to the running emulation at once."""
        self.limits = limits
        limits.apply(self.drive.unit)

    def set_rated_torque(self, rated_torque_Nm: float) -> None:
        """Rebuild the frame codec for a rated torque [Nm] (the torque fields scale with it)."""
        codec = self._make_codec(rated_torque_Nm)
        self.codec = codec
        self.drive.codec = codec

    # -- one SYNC, or one step on the drive's own clock ------------------------------------------

    def sync(self, counter: int) -> DriveFrames:
        """SYNC: advance, sample, encode, latch (:meth:`DriveEmulation.sync`)."""
        frames = self.answer(counter)
        self.drive.latch()
        return frames

    def answer(self, counter: int) -> DriveFrames:
        """The first half of a SYNC: advance, sample, encode
        (:meth:`DriveEmulation.answer`); then the frames go out, then :meth:`latch`."""
        frames = self.drive.answer(counter)
        self.frames = frames
        self.t += self.limits.T_s
        return frames

    def latch(self) -> None:
        """The second half of a SYNC: the pending setpoint into the delay line."""
        self.drive.latch()

    def step_without_sync(self) -> None:
        """Advance the plant by ``T_s`` without SYNC (a fault reaction on the drive's clock)."""
        self.drive.unit.advance()
        self.t += self.limits.T_s
        self.frames = None  # SDO reads: the state now, not the last SYNC's frames

    def receive_setpoint(self, data: bytes, n_d: float, counter: int) -> None:
        """A setpoint for the delay line (latched at the next SYNC): RPDO ``data`` holding
        ``n_d`` [rev/s] and setpoint counter ``counter``."""
        self.drive.receive_setpoint(data)
        self._pending = (n_d, counter)

    def receive_target(self, n_d: float, counter: int) -> None:
        """A target velocity ``n_d`` [rev/s] with setpoint counter ``counter`` from an RPDO of
        another mapping (latched at the next SYNC)."""
        self.drive.receive_target(n_d)
        self._pending = (n_d, counter)

    def take_setpoint(self) -> tuple[float, int] | None:
        """The setpoint ``(n_d, counter)`` received last and not yet recorded as latched."""
        sp, self._pending = self._pending, None
        return sp

    def current_frames(self) -> DriveFrames:
        """The frames of the last SYNC, or of the plant now after a step without SYNC."""
        if self.frames is not None:
            return self.frames
        drive = self.drive
        s = drive.unit.sample()
        c = self.codec
        return DriveFrames(
            c.encode_drive_tpdo1(drive.statusword, s.n_p, 0),
            c.encode_drive_tpdo2(s.tau_el, s.n_demand, 0),
            c.encode_sensor(s.x_s, s.p_h + drive.p_offset, drive.sensor_status, 0),
        )
