"""The loop's timing (issue 17 item 3): the receive deadline follows the protocol, and TPDO
time-outs, late TPDOs, late RPDOs and late SYNCs are counted apart, each cycle once.

The real-time loop runs here on a virtual clock (every reading advances it 1 us) against a
scripted drive that answers every SYNC at once, so what happens in which cycle is chosen by
the test, not by the load of the machine.
"""

from __future__ import annotations

import time

import can
import numpy as np
import pytest
from emuspy import Master, operational

from immhil.bus.codec import FrameCodec
from immhil.config import SafetyParams, load_machine, load_scenario
from immhil.control.references import Phase
from immhil.gateway.loop import (
    BUDGET_FLOOR_S,
    BUDGET_INITIAL_S,
    BUDGET_MARGIN_S,
    ControlBudget,
    CyclicLoop,
    LoopOptions,
)
from immhil.gateway.safety import RX_COMPLETE, RX_OTHER, RX_TPDO, SafetyMonitor
from immhil.units import RPM

CODEC = FrameCodec.from_devices()
MACHINE = load_machine("default")
T = MACHINE.drive.T_s
LAX = SafetyParams(max_missing=10**6, max_missing_rate=1.0, heartbeat_timeout=100.0)


class _Clock:
    """Virtual time: each reading advances it 1 us; waiting jumps to the deadline."""

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        self.t += 1e-6
        return self.t

    def wait_until(self, t: float) -> None:
        self.t = max(self.t, t)


def _msg(aid: int, data: bytes, stamp: float) -> can.Message:
    return can.Message(arbitration_id=aid, data=data, is_extended_id=False, timestamp=stamp)


class _Drive:
    """A cyclic bus whose drive answers each SYNC with its three TPDOs at once; cycle ``k``'s
    sensor TPDO is ``drop``-ped or held back until the next SYNC (``late``)."""

    def __init__(
        self, drop: set[int], late: set[int], old: set[int] = frozenset(), stamp: bool = False
    ) -> None:
        self.drop, self.late, self.old, self.stamp = drop, late, old, stamp
        self.queue: list[can.Message] = []
        self.held: list[can.Message] = []
        self.k = -1
        self.rpdo_counters: list[int] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == CODEC.rpdo_id:
            self.rpdo_counters.append(CODEC.decode_setpoint(bytes(msg.data))[2])
            return
        if msg.arbitration_id != CODEC.sync_id:
            return
        self.k += 1
        c = msg.data[0]
        self.queue += self.held  # the frames held back come after this SYNC
        self.held = []
        frames = [
            (CODEC.drive_tpdo1_id, CODEC.encode_drive_tpdo1(0x0027, 0.0, c)),
            (CODEC.drive_tpdo2_id, CODEC.encode_drive_tpdo2(0.0, 0.0, c)),
            (CODEC.sensor_tpdo_id, CODEC.encode_sensor(0.05, 30e5, 0, c)),
        ]
        if self.k in self.old:  # a backlog frame with this SYNC's echo, 1253 ms old
            forged = CODEC.encode_sensor(0.05, 70e5, 0, c)  # a plausible jump
            t_old = time.time() - 1.253
            self.queue.append(_msg(CODEC.sensor_tpdo_id, forged, t_old))
        for aid, data in frames:
            m = _msg(aid, data, time.time() if self.stamp else 0.0)
            if aid == CODEC.sensor_tpdo_id and self.k in self.drop:
                continue
            (
                self.held if aid == CODEC.sensor_tpdo_id and self.k in self.late else self.queue
            ).append(m)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.queue.pop(0) if self.queue else None


class _Controller:
    """Sets 0 rev/s; cycle ``k`` in ``slow`` takes ``slow_s`` of (virtual) time."""

    name = "stub"
    phase = Phase.FILL
    logic = None
    last = None

    def __init__(self, clock: _Clock, slow: set[int], slow_s: float) -> None:
        self.clock, self.slow, self.slow_s = clock, slow, slow_s

    def warm_up(self) -> None:
        pass

    def step(self, m: object) -> float:
        if m.k in self.slow:
            self.clock.t += self.slow_s
        return 0.0

    def predicted_p_h(self) -> float:
        return float("nan")


def _run(drop=(), late=(), slow=(), slow_s=1.7e-3, old=(), stamp=False, safety=LAX, **options):
    clock = _Clock()
    bus = _Drive(set(drop), set(late), set(old), stamp)
    opts = LoopOptions(safety=safety, fill_timeout=0.3, ramp_down_cycles=0, **options)
    loop = CyclicLoop(
        bus, CODEC, MACHINE, load_scenario("form-injection"),
        _Controller(clock, set(slow), slow_s), opts, clock=clock,
    )  # fmt: skip
    return loop, loop.run(), bus


def test_each_kind_of_lateness_is_counted_apart_and_a_cycle_once():
    # 50: a TPDO never comes; 100: it comes after the deadline; 150: the controller takes
    # 1.7 ms (its RPDO after SYNC 151 was due, and SYNC 151 late); 200: both of 100 and 150
    # (a deadline miss once)
    loop, res, _ = _run(drop={50}, late={100, 200}, slow={150, 200})
    s, m = res.stats, res.metrics
    assert s.cycles == 301
    assert (s.tpdo_timeouts, s.tpdo_late, s.rpdo_late, s.sync_late) == (1, 2, 2, 2)
    assert s.rx_timeouts == 3
    assert s.deadline_misses == 4  # 50, 100, 150, 200: cycle 200 counts once
    assert {k: m[k] for k in ("tpdo_timeouts", "tpdo_late", "rpdo_late", "sync_late")} == {
        "tpdo_timeouts": 1, "tpdo_late": 2, "rpdo_late": 2, "sync_late": 2,
    }  # fmt: skip
    assert m["deadline_misses"] == 4 and m["rx_timeouts"] == 3
    rec = res.record
    assert np.flatnonzero(rec["rx_complete"] == 0).tolist() == [50, 100, 200]
    assert np.flatnonzero(rec["tpdo_late"] == 1).tolist() == [100, 200]
    assert np.flatnonzero(rec["slack_us"] < 0).tolist() == [150, 200]
    late_sync = rec["sync_s"] - rec["slot_s"] > 0.5e-3
    # SYNC 201 came more than a period late (0.85 ms of waiting, 1.7 ms of work): its slot
    # was skipped (the record's slot is when it went out), and it counts as late
    assert np.flatnonzero(late_sync).tolist() == [151]
    assert loop.sync_skips == 1
    assert res.safety["held_cycles"] == 3
    # a time-out has no latency (0 in the record) and stays out of the latency figures
    assert rec["rx_latency_us"][50] == 0.0
    assert m["timing"]["rx_latency_median_us"] > 0.0


def test_the_receive_deadline_is_the_next_slot_minus_the_control_budget():
    loop, res, _ = _run()
    rec = res.record
    deadline = rec["sync_s"] + rec["rx_deadline_us"] * 1e-6
    budget = rec["slot_s"] + T - deadline
    # the first cycle waits like lockstep; then the initial budget until it is measured
    assert rec["rx_deadline_us"][0] == pytest.approx(LoopOptions().lockstep_timeout_s * 1e6)
    np.testing.assert_allclose(budget[1:128], BUDGET_INITIAL_S, atol=1e-9)
    # measured: a few us of work here, so the floor
    np.testing.assert_allclose(budget[130:], BUDGET_FLOOR_S, atol=1e-9)
    assert res.metrics["timing"]["control_budget_us"] == pytest.approx(BUDGET_FLOOR_S * 1e6)
    assert res.metrics["timing"]["rx_deadline_median_us"] == pytest.approx(
        (T - BUDGET_FLOOR_S) * 1e6, abs=5.0
    )


def test_a_slow_controller_moves_the_deadline_earlier():
    # every cycle 0.3 ms of work (virtual): the budget becomes its p99 plus the margin
    loop, res, _ = _run(slow=set(range(301)), slow_s=0.3e-3)
    assert loop.control.value == pytest.approx(0.3e-3 + BUDGET_MARGIN_S, abs=20e-6)
    assert res.stats.deadline_misses == 0 and res.stats.rpdo_late == 0


def test_a_fixed_deadline_and_a_fixed_budget_are_kept():
    _, res, _ = _run(rx_deadline_s=0.8e-3)
    np.testing.assert_allclose(res.record["rx_deadline_us"][1:], 800.0)
    loop, res, _ = _run(control_budget_s=0.25e-3)
    rec = res.record
    budget = rec["slot_s"] + T - (rec["sync_s"] + rec["rx_deadline_us"] * 1e-6)
    np.testing.assert_allclose(budget[1:], 0.25e-3, atol=1e-9)


def test_lockstep_has_no_deadline_misses_but_counts_lost_tpdos():
    loop, res, _ = _run(drop={20}, late={40}, lockstep=True, lockstep_timeout_s=0.01)
    s = res.stats
    assert (s.deadline_misses, s.rpdo_late, s.sync_late) == (0, 0, 0)
    assert (s.tpdo_timeouts, s.tpdo_late, s.rx_timeouts) == (1, 1, 2)


# -- the budget ---------------------------------------------------------------------------------


def test_the_budget_is_the_running_p99_plus_margin_between_floor_and_cap():
    b = ControlBudget(initial=4e-4, margin=1e-4, floor=1.5e-4, cap=6e-4, window=200, every=100)
    for _ in range(99):
        b.add(2e-4)
    assert b.value == 4e-4  # not measured yet
    b.add(2e-4)
    assert b.value == pytest.approx(3e-4)
    for i in range(100):  # one outlier in 200: above the p99
        b.add(5e-3 if i == 3 else 1e-5)
    assert b.value == pytest.approx(3e-4)  # p99 of 100 x 2e-4 and 99 x 1e-5 + margin
    for _ in range(200):
        b.add(1e-5)
    assert b.value == 1.5e-4  # the floor
    for _ in range(200):
        b.add(1e-3)
    assert b.value == 6e-4  # the cap
    fixed = ControlBudget(2e-4, initial=4e-4)
    for _ in range(300):
        fixed.add(1e-3)
    assert fixed.value == 2e-4


# -- late frames in the monitor -----------------------------------------------------------------


def _frames(counter: int) -> list[tuple[int, bytes]]:
    return [
        (CODEC.drive_tpdo1_id, CODEC.encode_drive_tpdo1(0x0027, 0.0, counter)),
        (CODEC.drive_tpdo2_id, CODEC.encode_drive_tpdo2(0.0, 0.0, counter)),
        (CODEC.sensor_tpdo_id, CODEC.encode_sensor(0.05, 30e5, 0, counter)),
    ]


def test_a_stale_frame_of_an_incomplete_cycle_marks_it_late_once():
    mon = SafetyMonitor(LAX, MACHINE, CODEC)
    mon.begin_cycle(1, 1)
    f1 = _frames(1)
    assert [mon.frame(a, d, 0.0) for a, d in f1[:2]] == [RX_TPDO, RX_TPDO]
    mon.begin_cycle(2, 2)  # cycle 1 incomplete
    assert mon.frame(*f1[2], 0.0) == RX_OTHER  # its sensor frame, now: stale, late
    assert mon.frame(*f1[2], 0.0) == RX_OTHER  # again: still stale, counted once
    assert [mon.frame(a, d, 0.0) for a, d in _frames(2)] == [RX_TPDO, RX_TPDO, RX_COMPLETE]
    mon.begin_cycle(3, 3)  # cycle 2 complete; cycle 3 gets nothing
    mon.begin_cycle(4, 4)
    assert mon.frame(*_frames(1)[0], 0.0) == RX_OTHER  # stale, but of a complete cycle
    assert mon.late_cycles == [1]
    assert mon.counters.rejected["stale"] == 3


def test_without_an_echo_a_duplicate_after_an_incomplete_cycle_marks_it_late():
    mon = SafetyMonitor(LAX, MACHINE, CODEC)
    mon.echo_at = (None, None, None)  # a drive without the SYNC counter echo
    mon.begin_cycle(1, 1)
    f = _frames(1)
    mon.frame(*f[0], 0.0)
    mon.frame(*f[1], 0.0)
    mon.begin_cycle(2, 2)
    mon.frame(*f[2], 0.0)  # cycle 1's sensor frame, taken for cycle 2's
    got = [mon.frame(a, d, 0.0) for a, d in _frames(2)]
    assert got == [RX_TPDO, RX_COMPLETE, RX_OTHER]  # the drive's own sensor frame: duplicate
    assert mon.late_cycles == [1]


# -- the drive's side: an RPDO after the next SYNC --------------------------------------------


def test_the_drive_latches_an_rpdo_after_the_next_sync_a_sync_later_and_counts_it(
    master: Master, inverter: object
) -> None:
    operational(master)
    master.enable()
    master.drain_all()
    target = -500.0 * RPM
    master.sync(1)
    master.setpoint(target, 0x0F, 1)  # before SYNC 2: on time
    master.sync(2)  # latches it
    master.sync(3)  # nothing came since SYNC 2: the drive holds the last setpoint
    master.setpoint(target, 0x0F, 2)  # for SYNC 2, after SYNC 3: late
    master.sync(4)  # latches the late one
    master.barrier()
    emulation = inverter.drive
    a, b = emulation.latched_cycles[-2:]
    assert b == a + 2  # one SYNC later than meant
    assert inverter.counters.late_rpdos == 1


def test_a_backlog_frame_with_the_right_echo_never_reaches_the_controller():
    """Issue 26: freshness by time. The sensor frame queued ahead of the drive's answer
    echoes this SYNC's counter (as a backlog does every 240 SYNCs) but entered the bus 1253 ms
    before the SYNC: rejected as ``old`` (the drive's genuine answer is taken), counted as a
    second producer, and the third trips the machine."""
    safety = SafetyParams(max_missing=10**6, max_missing_rate=1.0, heartbeat_timeout=100.0)
    loop, res, _ = _run(old={40, 60, 80}, stamp=True, safety=safety, lockstep=True)
    rec = res.record
    assert rec["p_h"].max() < 50e5  # the forged 70 bar never reached the controller
    assert rec["fresh"][:81].all()  # the genuine answers were taken each time
    assert res.safety["rejected"]["old"] == 3
    assert res.safety["stop_reason"] == "second_producer" and res.safety["stop_cycle"] == 80
    assert "3 x 0x182 before its SYNC" in res.safety["stop_detail"]


def test_the_same_backlog_on_a_bus_without_stamps_is_taken_and_the_run_says_why():
    """The limit of the echo (a bus whose stamps are no wall-clock time, 0 here): the old
    frame with the right echo comes first and is taken, the genuine answer is read a cycle
    later as stale. What the run can do is say that time could not be checked (the event
    ``stamps`` and a warning): the reason the check by time exists."""
    safety = SafetyParams(max_missing=10**6, max_missing_rate=1.0, heartbeat_timeout=100.0)
    loop, res, _ = _run(old={40, 60, 80}, stamp=False, safety=safety, lockstep=True)
    assert res.record["p_h"][40] == pytest.approx(70e5, abs=0.1e5)
    assert res.safety["rejected"]["old"] == 0
    assert any(e.kind == "stamps" for e in loop.monitor.events)
