"""The pacing fake inverter (issue 31): ``FakeInverter.serve`` with a pacing side sleeps until
shortly before each SYNC it expects and polls from then on, blocks until the next frame while
it learns their pace and while no SYNC comes, all as SCHED_FIFO, and polls by its poll window
as SCHED_OTHER only when they come faster than a sleep is worth (lockstep).

Deterministic: a scripted bus whose receive advances an injected clock (to the next frame, or
by the timeout asked for; an empty poll costs 10 us), and the policy switches recorded instead
of made. The real processes under load are measured by tools/bench_loop.py (docs/realtime.md).
"""

from __future__ import annotations

import threading
from typing import Any

import can
import pytest

from immhil import rt
from immhil.emulator import inverter as inverter_module
from immhil.emulator.fake_inverter import FakeInverter

POLL_COST_S = 10e-6
T = 1e-3
SIDE = rt.Side(0, rt.FIFO, rt.INVERTER_PRIORITY, poll=True, pace=True)


class ScriptedBus(can.BusABC):
    """Frames at given times on an injected clock; every receive is logged as
    ``(now, timeout, the frame's time or None)``; the stop event is set once the script is
    done."""

    def __init__(self, now: list[float], frames: list[tuple[float, int, bytes]], stop):
        self.now, self.frames, self.stop = now, sorted(frames), stop
        self.calls: list[tuple[float, float | None, float | None]] = []
        self.sent: list[can.Message] = []
        super().__init__(channel="scripted")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """One receive on the script's clock (python-can's own ``recv`` would retry on the
        wall clock)."""
        now = self.now[0]
        if not self.frames:
            self.stop.set()
            return None
        t, cob, data = self.frames[0]
        wait = 1.0 if timeout is None else timeout
        if t <= now + wait:
            self.frames.pop(0)
            self.now[0] = max(now, t)
            self.calls.append((now, timeout, t))
            msg = can.Message(arbitration_id=cob, data=data, is_extended_id=False)
            msg.timestamp = self.now[0]
            return msg
        self.now[0] = now + (wait if wait > 0 else POLL_COST_S)
        self.calls.append((now, timeout, None))
        return None


@pytest.fixture
def policies(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The policies ``serve`` switched to (recorded, not made)."""
    made: list[str] = []

    def record(policy: str, priority: int = 0) -> None:
        made.append(policy)

    monkeypatch.setattr(inverter_module, "set_policy", record)
    return made


def _serve(machine: Any, mold: Any, codec: Any, syncs: list[float], *, pace=SIDE, t0=10.0):
    now = [t0]
    stop = threading.Event()
    frames = [(t0 + 0.5e-3, 0x000, bytes([0x01, 0x00]))]  # NMT start: SYNCs are answered
    frames += [(t, 0x080, b"") for t in syncs]  # SYNC without a counter (0x1019 = 0)
    bus = ScriptedBus(now, frames, stop)
    inv = FakeInverter(
        bus, machine, mold, codec=codec, sync_timeout_ms=None, clock=lambda: now[0],
        poll_window_s=0.5, pace=pace,
    )  # fmt: skip
    try:
        inv.serve(stop)
    finally:
        inv.close()
        bus.shutdown()
    return inv, bus


def _receives_before(bus: ScriptedBus, t: float) -> list[tuple[float, float | None, float | None]]:
    """The receives after the frame before the one at ``t``, up to the one that took it."""
    end = next(i for i, c in enumerate(bus.calls) if c[2] == t)
    start = max(i for i in range(end) if bus.calls[i][2] is not None)
    return bus.calls[start + 1 : end + 1]


def test_regular_syncs_are_paced_sleep_then_poll_from_the_lead(machine, mold, codec, policies):
    syncs = [10.01 + k * T for k in range(40)]
    inv, bus = _serve(machine, mold, codec, syncs)
    c = inv.counters
    assert c.syncs == 40
    assert c.syncs_paced == 40 - rt.PACE_HISTORY - 1  # from the 10th SYNC on it expects them
    assert c.syncs_early == 0
    assert policies == []  # SCHED_FIFO throughout: blocking, learning their pace, pacing
    # before the last SYNC: one sleep up to the lead, then polls until it comes
    calls = _receives_before(bus, syncs[-1])
    sleeps = [c for c in calls if c[1]]
    assert len(sleeps) == 1
    (t_sleep, timeout, _) = sleeps[0]
    assert t_sleep + timeout == pytest.approx(syncs[-1] - rt.PACE_LEAD_S)
    polls = [c for c in calls if c[1] == 0.0]
    assert polls and polls[0][0] == pytest.approx(syncs[-1] - rt.PACE_LEAD_S)
    assert polls[-1][2] == syncs[-1]  # the SYNC came in a poll


def test_a_sync_earlier_than_expected_is_counted(machine, mold, codec, policies):
    syncs = [10.01 + k * T for k in range(20)]
    syncs[15] -= 0.5e-3  # a master that moved its grid, or a second producer
    inv, _ = _serve(machine, mold, codec, syncs)
    assert inv.counters.syncs_early == 1


def test_lockstep_syncs_are_not_paced_and_poll_as_other(machine, mold, codec, policies):
    syncs = [10.01 + k * 0.3e-3 for k in range(40)]  # faster than lead + the shortest sleep
    inv, bus = _serve(machine, mold, codec, syncs)
    assert inv.counters.syncs_paced == 0
    # idle and after one SYNC (which tells no pace) it blocks as SCHED_FIFO; from the second
    # on it polls as SCHED_OTHER
    assert policies == [rt.OTHER]
    frames = [i for i, c in enumerate(bus.calls) if c[2] is not None]
    between = bus.calls[frames[2] + 1 : frames[-1]]
    assert between and all(timeout == 0.0 for _, timeout, _ in between)  # its poll window


def test_when_the_syncs_stop_it_blocks_as_fifo(machine, mold, codec, policies):
    syncs = [10.01 + k * T for k in range(20)] + [10.5]  # a pause of ~480 periods
    inv, bus = _serve(machine, mold, codec, syncs)
    assert policies == []  # never SCHED_OTHER: no poll as SCHED_OTHER when idle either
    assert inv.counters.syncs_paced == 20 - rt.PACE_HISTORY - 1
    gone = syncs[19] + rt.PACE_WAKE_S + 1e-3
    idle = [c for c in bus.calls if gone < c[0] < syncs[-1]]
    assert idle and all(timeout == inv.poll_s for _, timeout, _ in idle)  # blocking receives


def test_without_a_pacing_side_nothing_is_switched(machine, mold, codec, policies):
    inv, _ = _serve(machine, mold, codec, [10.01 + k * T for k in range(20)], pace=None)
    assert policies == [] and inv.counters.syncs_paced == 0


def test_the_stop_line_of_a_pacer_counts_the_paced_and_the_early_syncs(
    machine, mold, codec, policies
):
    from immhil.emulator.process import stop_line

    syncs = [10.01 + k * T for k in range(20)]
    syncs[15] -= 0.5e-3
    inv, _ = _serve(machine, mold, codec, syncs)
    assert ", 11 SYNCs paced (1 of them early)" in stop_line(inv)
    plain, _ = _serve(machine, mold, codec, syncs, pace=None)
    assert "paced" not in stop_line(plain)
