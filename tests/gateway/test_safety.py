"""The safety supervision and the safe stop on their own: no MPC, no estimator, no processes."""

from __future__ import annotations

import math

import can
import pytest

from immhil.bus.codec import SENSOR_PRESSURE_ERROR, FrameCodec
from immhil.config import SafetyParams, load_machine, load_safety
from immhil.errors import ConfigError
from immhil.gateway.safety import (
    CW_QUICK_STOP,
    RX_COMPLETE,
    RX_OTHER,
    RX_TPDO,
    SafetyMonitor,
    StopReason,
    safe_stop,
)
from immhil.units import BAR, MM, RPM

CODEC = FrameCodec.from_devices()
MACHINE = load_machine("default")
SW_OP = 0x0027


def _monitor(**kw) -> SafetyMonitor:
    return SafetyMonitor(SafetyParams(**kw), MACHINE, CODEC, now=0.0)


def _frames(counter, x=0.1, p=30 * BAR, n=0.0, sw=SW_OP, status=0):
    return [
        (CODEC.drive_tpdo1_id, CODEC.encode_drive_tpdo1(sw, n, counter)),
        (CODEC.drive_tpdo2_id, CODEC.encode_drive_tpdo2(10.0, n, counter)),
        (CODEC.sensor_tpdo_id, CODEC.encode_sensor(x, p, status, counter)),
    ]


def _cycle(mon, k, frames, now=None):
    counter = CODEC.next_sync_counter(k)  # any counter in 1..sync_overflow
    mon.begin_cycle(k, counter)
    res = [mon.frame(aid, data, k * 1e-3 if now is None else now) for aid, data in frames(counter)]
    mon.check_heartbeats(k * 1e-3 if now is None else now)
    return res, mon.measurement(k)[0]


def _hb(mon, t):
    for node in (1, 2):
        mon.frame(0x700 + node, b"\x05", t)


def test_a_complete_set_is_accepted_and_decoded():
    mon = _monitor()
    res, m = _cycle(mon, 0, lambda c: _frames(c, x=50 * MM, p=42 * BAR))
    assert res == [RX_TPDO, RX_TPDO, RX_COMPLETE]
    assert m.fresh and m.x_s == pytest.approx(50 * MM, abs=1e-6)
    assert m.p_h == pytest.approx(42 * BAR, abs=0.01 * BAR)
    assert mon.trip is None and mon.counters.held_cycles == 0


def test_stale_duplicate_and_wrong_dlc_frames_are_rejected_and_counted():
    mon = _monitor()
    _cycle(mon, 0, _frames)
    mon.begin_cycle(1, 7)
    old = _frames(6)
    good = _frames(7)
    assert mon.frame(*old[2], 0.0) == RX_OTHER  # echo of SYNC 6: stale
    assert mon.frame(*good[0], 0.0) == RX_TPDO
    assert mon.frame(*good[0], 0.0) == RX_OTHER  # duplicate
    assert mon.frame(good[1][0], good[1][1][:5], 0.0) == RX_OTHER  # cut
    assert mon.frame(0x555, b"\x01", 0.0) == RX_OTHER  # unknown id
    m, _ = mon.measurement(1)
    assert not m.fresh  # no valid sensor/TPDO2 frame this cycle: held
    r = mon.counters.rejected
    assert (r["stale"], r["duplicate"], r["wrong_dlc"], r["unknown_id"], r["missing"]) == (
        1, 1, 1, 1, 1,
    )  # fmt: skip


def test_invalid_cycles_hold_the_last_measurement_then_trip_after_max_missing():
    mon = _monitor(max_missing=3)
    _, m0 = _cycle(mon, 0, lambda c: _frames(c, x=60 * MM))
    for k in (1, 2, 3):
        _, m = _cycle(mon, k, lambda c: _frames(c)[:2])  # the sensor frame is lost
        assert not m.fresh and m.x_s == m0.x_s and mon.trip is None
    _cycle(mon, 4, lambda c: _frames(c)[:2])
    assert mon.trip.reason is StopReason.TPDO_LOSS and mon.trip.k == 4
    assert mon.counters.held_cycles == 4


def test_a_good_cycle_resets_the_count_but_the_rate_check_still_trips():
    mon = _monitor(max_missing=3, missing_window=10, max_missing_rate=0.3)
    pattern = [True, False, True, False, True, False, True, False, True, False]
    for k, ok in enumerate(pattern):
        _cycle(mon, k, _frames if ok else (lambda c: _frames(c)[:2]))
        if mon.trip:
            break
    assert mon.trip.reason is StopReason.TPDO_RATE and mon.trip.k == 9


@pytest.mark.parametrize(
    ("kw", "why"),
    [
        ({"status": SENSOR_PRESSURE_ERROR}, "sensor_error"),
        ({"p": 450 * BAR}, "sensor_error"),  # saturates at 400 bar: overrange bit
        ({"x": 180 * MM}, "out_of_range"),  # encoder -5..155 mm
        ({"x": 70 * MM}, "implausible"),  # 10 mm in one cycle
        ({"p": 100 * BAR}, "implausible"),  # 70 bar in one cycle
    ],
)
def test_bad_values_never_reach_the_controller(kw, why):
    mon = _monitor()
    _, m0 = _cycle(mon, 0, lambda c: _frames(c, x=60 * MM, p=30 * BAR))
    _, m = _cycle(mon, 1, lambda c: _frames(c, **{"x": 60 * MM, "p": 30 * BAR, **kw}))
    assert not m.fresh and (m.x_s, m.p_h) == (m0.x_s, m0.p_h)
    assert mon.counters.rejected[why] == 1
    assert mon.trip is None


def test_pressure_and_stroke_trips_are_immediate():
    mon = _monitor()
    _cycle(mon, 0, lambda c: _frames(c, p=205 * BAR))
    assert mon.trip is None
    _cycle(mon, 1, lambda c: _frames(c, p=211 * BAR))  # p_h_max of the default machine: 210
    assert mon.trip.reason is StopReason.PRESSURE_TRIP and mon.trip.k == 1
    mon = SafetyMonitor(SafetyParams(max_dx=0.1), MACHINE, CODEC)
    _cycle(mon, 0, lambda c: _frames(c, x=100 * MM))
    _cycle(mon, 1, lambda c: _frames(c, x=MACHINE.screw.x_max + 2 * MM))
    assert mon.trip.reason is StopReason.STROKE and mon.trip.k == 1


def test_stuck_reading_trips_only_while_the_pump_turns():
    mon = _monitor(stuck_cycles=5)
    for k in range(10):  # at rest: the same reading is normal
        _cycle(mon, k, lambda c: _frames(c, n=0.0))
    assert mon.trip is None
    for k in range(10, 20):
        _cycle(mon, k, lambda c: _frames(c, n=-1000 * RPM))
        if mon.trip:
            break
    assert mon.trip.reason is StopReason.STUCK_SENSOR and mon.trip.k == 14


def test_emcy_fault_statusword_and_node_state_trip():
    mon = _monitor()
    _cycle(mon, 0, _frames)
    mon.frame(0x081, bytes([0x00, 0x00, 0, 0, 0, 0, 0, 0]), 0.0)  # error reset: no trip
    assert mon.trip is None
    mon.frame(0x081, bytes([0x10, 0x23, 0x01, 0, 0, 0, 0, 0]), 0.0)
    assert mon.trip.reason is StopReason.EMCY and "0x2310" in mon.trip.detail
    mon = _monitor()
    _cycle(mon, 0, lambda c: _frames(c, sw=0x0008))
    assert mon.trip.reason is StopReason.DRIVE_FAULT
    mon = _monitor()
    _cycle(mon, 0, lambda c: _frames(c, sw=0x0007))  # quick stop active
    assert mon.trip.reason is StopReason.DRIVE_FAULT
    mon = _monitor()
    mon.frame(0x702, b"\x7f", 0.0)  # sensor interface back in PRE-OPERATIONAL
    assert mon.trip.reason is StopReason.NODE_STATE


def test_heartbeat_loss_trips_after_the_timeout():
    mon = _monitor(heartbeat_timeout=0.35)
    mon.start(0.0)
    for k in range(300):
        t = k * 1e-3
        if k % 100 == 0:
            _hb(mon, t)
        _cycle(mon, k, _frames, now=t)
    assert mon.trip is None
    mon.frame(0x701, b"\x05", 0.31)  # only the drive goes on
    _cycle(mon, 500, _frames, now=0.54)  # sensor heartbeat 340 ms old
    assert mon.trip is None
    _cycle(mon, 560, _frames, now=0.56)  # 360 ms
    assert mon.trip.reason is StopReason.HEARTBEAT_LOSS and "sensor" in mon.trip.detail


def test_bad_setpoints_are_replaced_by_a_ramp_to_zero_and_then_trip():
    mon = _monitor(max_invalid_setpoints=3)
    step = abs(MACHINE.drive.dn_min) * MACHINE.drive.T_s
    assert mon.setpoint(-20.0, 1e-5, None) == -20.0
    sent = [mon.setpoint(v, 1e-5, None) for v in (math.nan, 10**400, "x")]
    assert all(math.isfinite(v) for v in sent)
    assert sent == pytest.approx([-20.0 + step, -20.0 + 2 * step, -20.0 + 3 * step])
    assert (
        mon.trip.reason is StopReason.CONTROLLER_INVALID
        and mon.counters.rejected["bad_setpoint"] == 3
    )
    # a value the drive clamps itself is passed on
    assert _monitor().setpoint(1.5 * MACHINE.drive.n_max, 1e-5, None) == 1.5 * MACHINE.drive.n_max


def test_repeated_overruns_trip_a_single_one_does_not():
    mon = _monitor(max_overruns=5)
    for _ in range(4):
        mon.setpoint(-1.0, 2e-3, 0.9e-3)
    mon.setpoint(-1.0, 1e-4, 0.9e-3)  # one in time resets the run
    assert mon.trip is None and mon.counters.overruns == 4
    for _ in range(5):
        mon.setpoint(-1.0, 2e-3, 0.9e-3)
    assert mon.trip.reason is StopReason.CONTROLLER_OVERRUN
    lock = _monitor(max_overruns=1)
    lock.setpoint(-1.0, 1.0, None)  # lockstep: no deadline
    assert lock.trip is None


def test_safe_stop_sends_sync_and_quick_stop_with_target_zero():
    a = can.Bus(interface="virtual", channel="safe-stop-test", receive_own_messages=False)
    b = can.Bus(interface="virtual", channel="safe-stop-test", receive_own_messages=False)
    try:
        logged = []
        last = safe_stop(a, CODEC, 250, cycles=5, T_s=1e-3, lockstep=True, on_frame=logged.append)
        got = [b.recv(0.1) for _ in range(10)]
    finally:
        a.shutdown()
        b.shutdown()
    assert [m.arbitration_id for m in got] == [CODEC.sync_id, CODEC.rpdo_id] * 5
    counters = [CODEC.decode_sync(bytes(m.data)) for m in got[::2]]
    assert counters == [CODEC.next_sync_counter(c) for c in [250, *counters[:-1]]]
    assert last == counters[-1]
    for m in got[1::2]:
        n_d, word, _ = CODEC.decode_setpoint(bytes(m.data))
        assert n_d == 0.0 and word == CW_QUICK_STOP == 0x0002
    assert len(logged) == 10


def test_safety_file_loads_and_rejects_bad_values(tmp_path):
    p = load_safety("default")
    assert p == SafetyParams(name="default", source=p.source)
    assert p.p_trip is None  # derived from the machine
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nmax_missing: 0\n")
    with pytest.raises(ConfigError, match="max_missing"):
        load_safety(bad)
    bad.write_text("name: x\np_sensor_max_bar: -1\n")
    with pytest.raises(ConfigError, match="p_sensor_max_bar"):
        load_safety(bad)


def test_held_cycles_are_interpolated_for_the_metrics():
    import numpy as np

    from immhil.record.metrics import interpolate_held

    k = np.arange(10.0)
    x = 0.1 - 1e-4 * k  # the screw moves at 0.1 m/s
    held = x.copy()
    held[4:7] = held[3]  # three cycles hold the measurement of cycle 3
    fresh = np.ones(10)
    fresh[4:7] = 0.0
    cols = {"x_s": held, "p_h": np.full(10, 3e6), "n_p": np.zeros(10), "tau_el": np.zeros(10)}
    out = interpolate_held({**cols, "fresh": fresh})
    assert np.allclose(out["x_s"], x)
    assert np.array_equal(cols["x_s"], held)  # the record itself is not changed


def test_a_statusword_that_encodes_no_state_is_rejected_not_a_trip():
    mon = _monitor()
    _cycle(mon, 0, _frames)
    _, m = _cycle(mon, 1, lambda c: _frames(c, sw=0x65C2))  # a damaged frame's statusword
    assert mon.trip is None and not m.fresh
    assert mon.counters.rejected["implausible"] == 1


def test_a_second_producer_of_a_tpdo_trips_after_max_foreign_frames():
    """Two payloads on one TPDO id for one SYNC (with its echo): a second producer. An
    identical repetition is a duplicate only (the fault injection's duplicates)."""
    mon = _monitor(max_foreign_frames=3)
    for k in range(5):
        res, m = _cycle(mon, k, lambda c: _frames(c, p=30 * BAR))
        assert res[-1] == RX_COMPLETE
        same = _frames(CODEC.next_sync_counter(k), p=30 * BAR)[2]
        assert mon.frame(*same, k * 1e-3) == RX_OTHER  # the same frame again: a duplicate
    assert mon.trip is None and mon.counters.foreign == {}
    for k in range(5, 8):
        counter = CODEC.next_sync_counter(k)
        mon.begin_cycle(k, counter)
        for aid, data in _frames(counter, p=30 * BAR):
            mon.frame(aid, data, k * 1e-3)
        forged = _frames(counter, p=25 * BAR)[2]  # fresh-looking, 5 bar less
        mon.frame(*forged, k * 1e-3)
        assert (mon.trip is not None) == (k == 7)  # the third one trips
    assert mon.trip.reason.value == "second_producer"
    assert "3 x 0x182 second producer" in mon.trip.detail


@pytest.mark.parametrize(
    ("aid", "what"),
    [(0x080, "SYNC"), (0x201, "RPDO (the drive's setpoint)"), (0x000, "NMT"),
     (0x601, "SDO request to the drive"), (0x602, "SDO request to the sensor")],
)  # fmt: skip
def test_frames_only_a_master_sends_trip_another_master(aid, what):
    mon = _monitor(max_foreign_frames=2)
    _cycle(mon, 0, _frames)
    assert mon.frame(aid, b"\x01", 0.0) == RX_OTHER
    assert mon.trip is None and mon.counters.foreign == {f"0x{aid:03X} {what}": 1}
    mon.frame(aid, b"\x01", 0.0)
    assert mon.trip is not None and mon.trip.reason.value == "another_master"
    assert f"2 x 0x{aid:03X} {what}" in mon.trip.detail
    assert mon.summary()["foreign"] == {f"0x{aid:03X} {what}": 2}


# -- freshness by time (issue 26): the bus's stamps, not the echo alone ---------------------------


def _timed_cycle(mon, k, sent_at, stamps, frames=_frames, until=None):
    """Cycle ``k``: SYNC sent at ``sent_at`` (wall clock), the three TPDOs stamped ``stamps``."""
    counter = CODEC.next_sync_counter(k)
    mon.begin_cycle(k, counter, sent_at)
    if until is not None:
        mon.receive_until(until)
    res = [
        mon.frame(aid, data, k * 1e-3, st)
        for (aid, data), st in zip(frames(counter), stamps, strict=True)
    ]
    return res, mon.measurement(k)[0]


def test_a_frame_older_than_its_sync_is_rejected_although_its_echo_is_right():
    """A backlog frame that echoes this SYNC's counter (8 bits repeat every 240 SYNCs) but
    entered the bus before the SYNC was sent: ``old``, never given to the controller; with
    the echo of this very SYNC it claims to answer a SYNC not yet sent: a second producer."""
    import time

    mon = _monitor(max_foreign_frames=3)
    t = time.time()
    res, m = _timed_cycle(mon, 0, t, (t + 1e-4,) * 3)  # answers after the SYNC: fresh
    assert res[-1] == RX_COMPLETE and m.fresh
    for k in (1, 2, 3):
        t = time.time()
        old = (t - 1.253, t + 1e-4, t + 1e-4)  # TPDO1 1253 ms older than the SYNC
        res, m = _timed_cycle(mon, k, t, old, lambda c: _frames(c, p=99 * BAR))
        assert res[0] == RX_OTHER and not m.fresh  # held: the old frame is not this cycle's
        assert m.p_h == pytest.approx(30 * BAR, abs=0.01 * BAR)
    r = mon.counters.rejected
    assert r["old"] == 3 and r["stale"] == 0 and mon.stamps is True
    ev = [e for e in mon.events if e.kind == "old"]
    assert "0x181 entered the bus 1253.0" in ev[0].detail and "before SYNC" in ev[0].detail
    assert mon.trip is not None and mon.trip.reason is StopReason.SECOND_PRODUCER
    assert "3 x 0x181 before its SYNC" in mon.trip.detail


def test_without_a_sync_counter_an_old_frame_is_stale_by_time_not_foreign():
    """A SYNC without counter (0x1019 = 0): no echo; an answer to the SYNC before that came
    late is rejected by its stamp, and it is no other producer's."""
    import time

    from immhil.bus.eds import default_devices_dir, load_device

    drive = load_device(default_devices_dir() / "drive.eds", 1)
    sensor = load_device(default_devices_dir() / "sensor.eds", 2)
    layouts = {
        "setpoint": drive.pdo("RPDO1"), "drive_tpdo1": drive.pdo("TPDO1"),
        "drive_tpdo2": drive.pdo("TPDO2"), "sensor": sensor.pdo("TPDO1"),
    }  # fmt: skip
    codec = FrameCodec.from_layouts(layouts, sync_overflow=0)
    mon = SafetyMonitor(SafetyParams(), MACHINE, codec, now=0.0)
    t = time.time()
    mon.begin_cycle(0, 0, t)
    frames = _frames(0)
    assert [mon.frame(a, d, 0.0, t + 1e-4) for a, d in frames] == [RX_TPDO, RX_TPDO, RX_COMPLETE]
    mon.measurement(0)
    t2 = t + 1e-3
    mon.begin_cycle(1, 0, t2)
    assert mon.frame(*frames[2], 0.0, t2 - 2e-4) == RX_OTHER  # cycle 0's, read now
    assert mon.counters.rejected["old"] == 1 and mon.counters.foreign == {}


def test_a_frame_after_the_receive_deadline_is_late():
    import time

    mon = _monitor()
    _cycle(mon, 0, _frames)
    t = time.time()
    res, m = _timed_cycle(mon, 1, t, (t + 1e-4, t + 2e-4, t + 1.2e-3), until=t + 0.85e-3)
    assert res == [RX_TPDO, RX_TPDO, RX_OTHER] and not m.fresh
    assert mon.counters.rejected["late"] == 1
    assert "after the deadline" in [e for e in mon.events if e.kind == "late"][0].detail


def test_the_stamp_slack_widens_the_window():
    import time

    mon = _monitor(stamp_slack=0.5e-3)  # an adapter whose stamps drift 0.3 ms from the host
    t = time.time()
    res, m = _timed_cycle(mon, 0, t, (t - 0.3e-3,) * 3)
    assert res[-1] == RX_COMPLETE and m.fresh


def test_a_bus_that_stamps_in_another_clock_leaves_the_echo_alone_and_says_so():
    """Stamps seconds off the wall clock (an adapter's own counter, or 0): no time check."""
    mon = _monitor()
    res, m = _timed_cycle(mon, 0, 1.7e9, (12.5, 12.5, 12.5))
    assert res[-1] == RX_COMPLETE and m.fresh and mon.stamps is False
    (ev,) = [e for e in mon.events if e.kind == "stamps"]
    assert "off the wall clock" in ev.detail and "SYNC echo alone" in ev.detail


def test_the_stamp_slack_is_bounded_in_the_safety_file(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("name: s\nstamp_slack_ms: 500\n")
    with pytest.raises(ConfigError, match="stamp_slack_ms"):
        load_safety(f)


# -- blind is not safe (issue 26): the prediction is supervised while frames are held -------------


def test_a_predicted_pressure_above_the_trip_trips_while_the_measurement_is_held():
    mon = _monitor(max_missing=1000)
    _cycle(mon, 0, lambda c: _frames(c, p=55 * BAR))
    _, m = _cycle(mon, 1, lambda c: _frames(c)[:2])  # the sensor frame is missing: held
    assert not m.fresh and m.p_h == pytest.approx(55 * BAR, abs=0.01 * BAR)
    mon.held_prediction(float("nan"), 0.0)  # no model, pump at rest: nothing to add
    mon.held_prediction(mon.p_trip - 1.0, 0.0)  # predicted below the trip
    assert mon.trip is None
    mon.held_prediction(mon.p_trip + 2 * BAR, 0.0)
    assert mon.trip is not None and mon.trip.reason is StopReason.PRESSURE_TRIP
    assert "predicted p_h" in mon.trip.detail and "held (1 cycles" in mon.trip.detail
    assert "last measured 55.00 bar" in mon.trip.detail


def test_the_worst_case_pressure_trips_a_long_blind_injection():
    """The supervision's own bound: all the pump's flow into a blocked screw (eq. (4), v_s =
    0), 8.9 bar per ms at 3000 rpm on the default machine; from 55 bar at 1500 rpm
    injecting, the 210-bar trip is 35 held cycles away. Decompressing adds nothing."""
    mon = _monitor(max_missing=1000)
    _cycle(mon, 0, lambda c: _frames(c, p=55 * BAR))
    per_cycle = mon.dp_per_rev * 25.0 * MACHINE.drive.T_s
    assert per_cycle == pytest.approx(4.45 * BAR, rel=0.01)
    for k in range(1, 36):
        _, m = _cycle(mon, k, lambda c: _frames(c)[:2])  # held
        mon.held_prediction(float("nan"), 10.0 if k < 5 else -25.0)  # 4 cycles decompressing
        assert (mon.trip is not None) == (k >= 4 + 35), k
    for k in range(36, 40):
        _cycle(mon, k, lambda c: _frames(c)[:2])
        mon.held_prediction(float("nan"), -25.0)
    assert mon.trip is not None and "worst-case p_h" in mon.trip.detail
    assert mon.trip.k == 39 and "(39 cycles, last measured 55.00 bar)" in mon.trip.detail
    mon2 = _monitor(max_missing=1000)
    _cycle(mon2, 0, lambda c: _frames(c, p=55 * BAR))
    for k in range(1, 30):
        held = k % 10 != 0
        _, m = _cycle(mon2, k, lambda c, held=held: _frames(c)[:2] if held else _frames(c))
        if not m.fresh:  # fresh every 10 cycles; the loop asks only in held cycles
            mon2.held_prediction(float("nan"), -25.0)
    assert mon2.trip is None  # the bound starts again from each fresh measurement


def test_a_second_answer_read_a_cycle_late_is_a_second_producer():
    """Issue 26's forger: its sensor frame with the right echo comes first and completes the
    set; the drive's own answer is read in the next cycle, stale. Its payload differs from
    the one taken for that SYNC: two producers (an identical late copy is only stale)."""
    mon = _monitor(max_foreign_frames=3)
    prev = None
    for k in range(6):
        counter = CODEC.next_sync_counter(k)
        mon.begin_cycle(k, counter)
        if prev is not None:  # the late copy of the last cycle's genuine sensor frame
            mon.frame(*prev, k * 1e-3)
        d1, d2, genuine = _frames(counter, p=30 * BAR)
        forged = _frames(counter, p=35 * BAR)[2]
        first = forged if k >= 3 else genuine  # from cycle 3 on the forger is first
        for aid, data in (d1, d2, first):
            mon.frame(aid, data, k * 1e-3)
        mon.measurement(k)
        prev = genuine
    assert mon.counters.rejected["stale"] == 5
    assert mon.counters.foreign == {"0x182 second producer": 2}  # cycles 3, 4 read in 4, 5
    assert mon.trip is None
    mon.begin_cycle(6, CODEC.next_sync_counter(6))
    mon.frame(*prev, 6e-3)
    assert mon.trip is not None and mon.trip.reason is StopReason.SECOND_PRODUCER
    assert (
        "0x182 with two payloads for SYNC"
        in [e for e in mon.events if e.kind == "foreign"][0].detail
    )
