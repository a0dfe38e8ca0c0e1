"""Seeded fault injection in the fake inverter (``immhil fake-inverter --faults F``).

A :class:`~immhil.config.FaultPlan` (``configs/faults/*.yaml``) lists faults with a time window
in cycle time (the SYNCs since the 0x2200 write that started the injection cycle). On every
SYNC the fake inverter hands the three TPDO payloads it would send to
:meth:`FaultInjector.on_sync`, which returns the frames to put on the bus instead and the
one-shot events (inverter fault, heartbeat loss, process death) that are due. Every injected
fault is counted and, with a fault log, written as one CSV line (flushed per line, so the log
survives the SIGKILL of a ``die`` fault).

Frame faults (``tpdo_loss``, ``tpdo_late``, ``duplicate``, ``stale``, ``corrupt``,
``wrong_dlc``) start in a cycle of their window with probability ``rate`` and then last
``burst`` cycles (also beyond the end of the window).
Random decisions of fault ``j`` in injection cycle ``c`` come from the generator seeded with
``(seed, c, j)``, so a plan replays exactly whatever the timing of the bus.

Decisions where the issue leaves a gap:

* ``tpdo_late`` holds frames back by whole SYNCs (``late_cycles``): a frame that arrives
  after the next SYNC carries the previous SYNC counter, which is what the gateway can tell; a
  delay within the cycle only shows up as latency in real time and is not a fault.
* ``corrupt`` XORs every payload byte with a random non-zero byte, the SYNC echo included; a
  corruption that keeps the echo intact but changes a value is what the gateway's range and
  jump plausibility checks catch (tested on the gateway side with ``sensor_out_of_range``).
* Sensor faults act on the sensor frame's values before the frame faults and re-encode it
  with the codec, so they keep a valid frame (only the values are wrong).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from immhil.bus.codec import (
    SENSOR_POSITION_ERROR,
    SENSOR_PRESSURE_ERROR,
    FrameCodec,
)
from immhil.config import FaultFrames, FaultKind, FaultPlan, FaultSignal, FaultSpec
from immhil.emulator.csvlog import CsvLog
from immhil.errors import FrameError
from immhil.units import BAR, MM

FRAME_FAULTS = frozenset(
    {
        FaultKind.TPDO_LOSS,
        FaultKind.TPDO_LATE,
        FaultKind.DUPLICATE,
        FaultKind.STALE,
        FaultKind.CORRUPT,
        FaultKind.WRONG_DLC,
    }
)
SENSOR_FAULTS = frozenset(
    {FaultKind.SENSOR_STUCK, FaultKind.SENSOR_OUT_OF_RANGE, FaultKind.SENSOR_ERROR}
)
EVENT_FAULTS = frozenset({FaultKind.INVERTER_FAULT, FaultKind.DIE, FaultKind.HEARTBEAT_LOSS})

_FRAME_INDEX = {FaultFrames.DRIVE1: 0, FaultFrames.DRIVE2: 1, FaultFrames.SENSOR: 2}


class Event(enum.Enum):
    """One-shot actions the fake inverter performs when the injector says so."""

    INVERTER_FAULT = "inverter_fault"
    DIE = "die"
    HEARTBEAT_LOSS = "heartbeat_loss"


@dataclass
class _State:
    """Per-fault runtime state of one injection cycle."""

    rng: np.random.Generator
    remaining: int = 0  # cycles left of the current burst
    fired: bool = False  # one-shot faults
    stuck: float | None = None  # sensor_stuck: the frozen value


@dataclass
class SyncResult:
    """What to send for one SYNC and what else to do."""

    frames: list[tuple[int, bytes]] = field(default_factory=list)
    events: list[tuple[Event, FaultSpec]] = field(default_factory=list)


class FaultInjector:
    """The runtime of a :class:`~immhil.config.FaultPlan` on the fake inverter's side.

    Parameters
    ----------
    plan
        The faults.
    codec
        The frame codec (ids and the sensor frame layout).
    x_max
        Stroke of the machine [m] (default out-of-range position ``x_max + 50 mm``).
    T_s
        Cycle time [s].
    log_path
        CSV of injected faults (``cycle, sync, counter, t_s, kind, frames, detail``; ``sync``
        counts the SYNCs the fake inverter received in the injection cycle, ``counter`` is the
        SYNC counter they carried), or None.
    """

    def __init__(
        self,
        plan: FaultPlan,
        codec: FrameCodec,
        x_max: float,
        T_s: float,
        log_path: str | Path | None = None,
    ) -> None:
        self.plan = plan
        self.codec = codec
        self.x_max = x_max
        self.T_s = T_s
        self.ids = (codec.drive_tpdo1_id, codec.drive_tpdo2_id, codec.sensor_tpdo_id)
        self.counts: dict[str, int] = {k.value: 0 for k in FaultKind}
        self._cycle = -1
        self._i = 0
        self._echo = 0
        self._states: list[_State] = []
        self._late: list[tuple[int, int, bytes]] = []  # (due SYNC index, cob id, data)
        self._prev: list[bytes | None] = [None, None, None]
        self._log = None
        if log_path is not None:  # every row flushed: the log survives a kill of the process
            self._log = CsvLog(
                log_path, ("cycle", "sync", "counter", "t_s", "kind", "frames", "detail"),
                what="fault log",
            )  # fmt: skip
        self.start_cycle(0)

    def start_cycle(self, cycle: int) -> None:
        """A new injection cycle (0x2200 write): windows restart at t = 0."""
        self._cycle = cycle
        self._i = 0
        self._late = []
        self._prev = [None, None, None]
        self._states = [
            _State(np.random.default_rng([self.plan.seed, max(cycle, 0), j]))
            for j in range(len(self.plan.faults))
        ]

    def close(self) -> None:
        """Close the fault log."""
        if self._log is not None:
            self._log.close()
            self._log = None

    # -- per SYNC -------------------------------------------------------------------------------

    def on_sync(self, drive1: bytes, drive2: bytes, sensor: bytes) -> SyncResult:
        """The frames to send for this SYNC instead of ``drive1, drive2, sensor``."""
        i = self._i
        self._i += 1
        self._echo = drive1[-1] if drive1 else 0  # the SYNC counter these frames answer
        t = i * self.T_s
        out = SyncResult()
        if self._late:
            due = [f for f in self._late if f[0] <= i]
            self._late = [f for f in self._late if f[0] > i]
            out.frames.extend((cob, data) for _, cob, data in due)
        frames: list[bytes | None] = [drive1, drive2, sensor]
        current = [drive1, drive2, sensor]
        dups: set[int] = set()
        for j, spec in enumerate(self.plan.faults):
            st = self._states[j]
            active = spec.start_s <= t < spec.end_s
            kind = spec.kind
            if kind in EVENT_FAULTS:
                if active and not st.fired:
                    st.fired = True
                    out.events.append((Event(kind.value), spec))
                    self._count(spec, i, t, f"emcy 0x{spec.emcy_code:04X}")
                continue
            if kind in SENSOR_FAULTS:
                if active and frames[2] is not None:
                    frames[2] = self._sensor_fault(spec, st, frames[2])
                    self._count(spec, i, t, "")
                continue
            # frame faults: start with probability rate inside the window, then last burst
            # cycles (a burst that starts inside the window runs to its end)
            if active:
                draw = st.rng.random()  # drawn every active cycle: replays exactly
                if st.remaining == 0 and draw < spec.rate:
                    st.remaining = spec.burst
            if st.remaining == 0:
                continue
            st.remaining -= 1
            hit = False
            for f in self._selected(spec):
                data = frames[f]
                if data is None:
                    continue
                hit = True
                if kind is FaultKind.DUPLICATE:
                    dups.add(f)
                else:
                    frames[f] = self._frame_fault(spec, st, f, data, i)
            if hit:
                self._count(spec, i, t, "")
        for f, data in enumerate(frames):
            if data is None:
                continue
            out.frames.append((self.ids[f], data))
            if f in dups:
                out.frames.append((self.ids[f], data))
        self._prev = list(current)
        return out

    def _selected(self, spec: FaultSpec) -> tuple[int, ...]:
        if spec.frames is FaultFrames.ALL:
            return (0, 1, 2)
        return (_FRAME_INDEX[spec.frames],)

    def _frame_fault(
        self, spec: FaultSpec, st: _State, f: int, data: bytes, i: int
    ) -> bytes | None:
        kind = spec.kind
        if kind is FaultKind.TPDO_LOSS:
            return None
        if kind is FaultKind.TPDO_LATE:
            self._late.append((i + spec.late_cycles, self.ids[f], data))
            return None
        if kind is FaultKind.STALE:
            return self._prev[f]  # None in the first cycle: nothing to repeat, frame lost
        if kind is FaultKind.CORRUPT:
            mask = st.rng.integers(1, 256, size=len(data), dtype=np.uint8)
            return bytes(np.frombuffer(data, dtype=np.uint8) ^ mask)
        if kind is FaultKind.WRONG_DLC:
            return (data + bytes(8))[: spec.dlc]
        raise AssertionError(kind)  # pragma: no cover - FRAME_FAULTS is exhaustive

    def _sensor_fault(self, spec: FaultSpec, st: _State, data: bytes) -> bytes:
        c = self.codec
        try:
            x_s, p_h, status, counter = c.decode_sensor(data)
        except FrameError:  # cut or padded by an earlier wrong_dlc fault: leave it so
            return data
        position = spec.signal is FaultSignal.POSITION
        if spec.kind is FaultKind.SENSOR_STUCK:
            if st.stuck is None:
                st.stuck = x_s if position else p_h
            if position:
                x_s = st.stuck
            else:
                p_h = st.stuck
        elif spec.kind is FaultKind.SENSOR_OUT_OF_RANGE:
            if position:
                x_s = spec.value * MM if spec.value is not None else self.x_max + 50.0 * MM
            else:
                p_h = spec.value * BAR if spec.value is not None else 600.0 * BAR
        else:  # SENSOR_ERROR
            status |= SENSOR_POSITION_ERROR if position else SENSOR_PRESSURE_ERROR
        return c.encode_sensor(x_s, p_h, status, counter)

    def _count(self, spec: FaultSpec, i: int, t: float, detail: str) -> None:
        self.counts[spec.kind.value] += 1
        if self._log is not None:
            self._log.row(
                (
                    self._cycle,
                    i,
                    self._echo,
                    f"{t:.4f}",
                    spec.kind.value,
                    spec.frames.value,
                    detail,
                )
            )

    @property
    def injected(self) -> int:
        """Faults injected so far (frame faults count once per cycle they hit)."""
        return sum(self.counts.values())


__all__ = ["EVENT_FAULTS", "FRAME_FAULTS", "SENSOR_FAULTS", "Event", "FaultInjector", "SyncResult"]
