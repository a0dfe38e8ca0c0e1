"""The fake inverter as a CANopen master sees it, over the real immhil_unix socket transport.

The master side is python-canopen (RemoteNode: SDO client, NMT master, EMCY consumer,
heartbeat consumer) on its own bus in the same channel directory; the fake inverter runs in a
thread (and, once, as a real ``python -m immhil.emulator.fake_inverter`` subprocess). Waiting is
done with timeouts and polling; an SDO round trip serves as a barrier ("every frame the inverter
sent before this response has been received"). No test asserts wall-clock precision.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from emuspy import Master, counted, operational
from hilspy import wait_until

from immhil.bus.busconfig import load_bus, open_bus
from immhil.bus.cia402 import DriveState, state_from_statusword
from immhil.bus.codec import FrameCodec
from immhil.bus.cyclic import cyclic_io, raw_can_id
from immhil.bus.eds import default_devices_dir
from immhil.bus.unixcan import RAW_EFF_FLAG, RAW_ERR_FLAG, RAW_RTR_FLAG, direct_path
from immhil.config import load_faults
from immhil.emulator.fake_inverter import (
    EMCY_PDO_LENGTH,
    EMCY_SYNC_LENGTH,
    EMCY_SYNC_LOST,
    RECORD_COLUMNS,
    FakeInverter,
    main,
)
from immhil.emulator.process import stop_line
from immhil.emulator.sync import DriveEmulation
from immhil.plant.drive import D_N_MAX, D_T_S, D_TAU_MAX
from immhil.units import RPM

S = DriveState
DEVICES = default_devices_dir()
WAIT = 3.0  # s: generous upper bound for any single frame to arrive
TPDOS = (0x181, 0x281, 0x182)


# -- NMT, heartbeat, boot-up --------------------------------------------------------------------


def test_boot_up_then_heartbeat(master: Master, inverter: FakeInverter) -> None:
    for cob in (0x701, 0x702):
        assert master.get(cob) == b"\x00"  # boot-up first
        assert master.get(cob) == b"\x7f"  # then heartbeats in PRE-OPERATIONAL
    # default 0x1017 = 100 ms: about 10 heartbeats a second
    assert master.drive.sdo[0x1017].raw == 100
    master.drain(0x701)
    t0 = time.monotonic()
    time.sleep(1.0)
    n = len(master.drain(0x701))
    assert 4 <= n <= 20, (n, time.monotonic() - t0)


def test_heartbeat_period_is_writable(master: Master, inverter: FakeInverter) -> None:
    master.drive.sdo[0x1017].raw = 20
    assert master.drive.sdo[0x1017].raw == 20
    master.drain(0x701)
    time.sleep(0.5)
    n = len(master.drain(0x701))
    assert 10 <= n <= 60, n
    master.drive.sdo[0x1017].raw = 0  # 0 stops the heartbeat
    master.barrier()
    time.sleep(0.05)
    master.drain(0x701)
    time.sleep(0.3)
    assert master.drain(0x701) == []
    assert len(master.drain(0x702)) >= 1  # the sensor node is not affected


def test_nmt_pdos_only_when_operational(master: Master, inverter: FakeInverter) -> None:
    master.sync()  # PRE-OPERATIONAL: the plant advances, no TPDOs
    master.barrier()
    assert all(master.drain(cob) == [] for cob in TPDOS)
    assert inverter.counters.syncs == 1

    master.nmt(0x01, 1)  # start the drive only
    assert wait_until(lambda: master.drive.nmt.state == "OPERATIONAL")
    counter = master.sync()
    assert master.get(0x181)[-1] == counter
    assert master.get(0x281)[-1] == counter
    master.barrier()
    assert master.drain(0x182) == []

    master.nmt(0x01)  # start all
    counter, frames = master.sync_frames()
    assert all(frames[cob][-1] == counter for cob in TPDOS)

    master.nmt(0x02, 1)  # stop the drive: the sensor TPDO (sent last) proves none came
    assert wait_until(lambda: master.drive.nmt.state == "STOPPED")
    master.drain_all()
    counter = master.sync()
    assert master.get(0x182)[-1] == counter
    assert master.drain(0x181) == [] and master.drain(0x281) == []
    # no SDO in STOPPED
    master.drive.sdo.RESPONSE_TIMEOUT = 0.2
    with pytest.raises(SdoCommunicationError):
        master.drive.sdo[0x1000].raw  # noqa: B018
    master.drive.sdo.RESPONSE_TIMEOUT = 2.0
    assert inverter.counters.sdo_dropped >= 1

    master.nmt(0x80, 1)  # pre-operational: SDO again, still no PDOs
    assert wait_until(lambda: master.drive.nmt.state == "PRE-OPERATIONAL")
    master.barrier()
    master.nmt(0x01, 1)
    counter, frames = master.sync_frames()
    assert frames[0x181][-1] == counter


def test_nmt_reset_node_and_communication(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    assert master.get(0x701) == b"\x00"
    drive.sdo[0x6072].raw = 700
    drive.sdo[0x1017].raw = 50
    master.nmt(0x01, 1)
    assert wait_until(lambda: drive.nmt.state == "OPERATIONAL")

    master.drain(0x701)
    master.nmt(0x82, 1)  # reset communication: communication area only
    master.wait_for(0x701, b"\x00")  # boot-up again
    assert wait_until(lambda: drive.nmt.state == "PRE-OPERATIONAL")
    assert drive.sdo[0x1017].raw == 100
    assert drive.sdo[0x6072].raw == 700

    drive.sdo[0x1017].raw = 50
    master.controlword(0x06)
    master.drain(0x701)
    master.nmt(0x81, 1)  # reset node: everything, CiA 402 back to switch on disabled
    master.wait_for(0x701, b"\x00")
    assert drive.sdo[0x1017].raw == 100
    assert drive.sdo[0x6072].raw == 1000
    assert master.state is S.SWITCH_ON_DISABLED
    master.nmt(0x50, 1)  # not a CiA 301 NMT command: ignored
    master.barrier()
    assert drive.nmt.state == "PRE-OPERATIONAL"


# -- SDO ----------------------------------------------------------------------------------------


def test_sdo_identity_and_device_objects(master: Master, inverter: FakeInverter) -> None:
    drive, sensor = master.drive, master.sensor
    assert drive.sdo[0x1000].raw == 0x00020192
    assert [drive.sdo[0x1018][i].raw for i in range(1, 5)] == [0, 0x402, 0x00010000, 1]
    assert [sensor.sdo[0x1018][i].raw for i in range(1, 5)] == [0, 0x2, 0x00010000, 1]
    assert drive.sdo[0x1008].raw == "immhil servo-pump drive"  # segmented upload
    assert sensor.sdo[0x1008].raw == "immhil sensor interface"
    assert drive.sdo[0x6502].raw == 0x100
    assert drive.sdo[0x1001].raw == 0
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x6041].raw = 0
    assert err.value.code == 0x06010002  # read only
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo.upload(0x5000, 0)
    assert err.value.code == 0x06020000  # no such object


def test_sdo_limits_read_back_and_apply(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    dp = inverter.drive.unit.DP
    assert drive.sdo[0x6076].raw == 220_000  # mNm = machine tau_max
    assert drive.sdo[0x6072].raw == 1000  # per mille of 0x6076
    assert drive.sdo[0x6080].raw == 3000
    assert drive.sdo[0x2201][1].raw == -50_000
    assert drive.sdo[0x2201][2].raw == 30_000
    assert drive.sdo[0x2202].raw == 2
    assert (drive.sdo[0x60C2][1].raw, drive.sdo[0x60C2][2].raw) == (1, -3)

    drive.sdo[0x6072].raw = 800
    assert drive.sdo[0x6072].raw == 800
    assert dp[D_TAU_MAX] == pytest.approx(0.8 * 220.0)
    drive.sdo.download(0x6072, 0, struct.pack("<H", 900), force_segment=True)  # segmented
    assert drive.sdo[0x6072].raw == 900
    drive.sdo[0x6076].raw = 200_000
    assert drive.sdo[0x6076].raw == 200_000
    assert inverter.codec.rated_torque_Nm == pytest.approx(200.0)
    assert dp[D_TAU_MAX] == pytest.approx(0.9 * 200.0)
    drive.sdo[0x6080].raw = 2500
    assert drive.sdo[0x6080].raw == 2500
    assert dp[D_N_MAX] == pytest.approx(2500 * RPM)
    drive.sdo[0x60C2][1].raw = 2
    assert drive.sdo[0x60C2][1].raw == 2
    assert dp[D_T_S] == pytest.approx(2e-3)
    drive.sdo[0x60C2][1].raw = 1
    assert dp[D_T_S] == pytest.approx(1e-3)
    with pytest.raises(SdoAbortedError):
        drive.sdo[0x6072].raw = 0
    with pytest.raises(SdoAbortedError):
        drive.sdo[0x6080].raw = 0
    with pytest.raises(SdoAbortedError):
        drive.sdo[0x2201][1].raw = 10  # dn_min must be negative
    with pytest.raises(SdoAbortedError):
        drive.sdo[0x60C2][1].raw = 0  # period 0
    assert drive.sdo[0x6072].raw == 900


def test_sdo_modes_of_operation(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    assert drive.sdo[0x6060].raw == 9
    drive.sdo[0x6060].raw = 9
    assert drive.sdo[0x6061].raw == 9
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x6060].raw = 3  # profile velocity: not supported
    assert err.value.code == 0x06090030
    assert drive.sdo[0x6060].raw == 9
    assert drive.sdo[0x6061].raw == 9


def test_sdo_pdo_remap_by_the_cia301_procedure(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    operational(master)
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1A00][0].raw = 0  # the PDO exists: disable it first
    assert err.value.code == 0x06010000
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1800][1].raw = 0x40000191  # another CAN-ID while valid
    assert err.value.code == 0x06090030
    drive.sdo[0x1800][1].raw = 0xC0000181  # TPDO1 invalid
    counter = master.sync()
    assert master.get(0x281)[-1] == counter
    master.barrier()
    assert master.drain(0x181) == []
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1A00][1].raw = 0x60610008  # an entry while sub 0 is not 0
    assert err.value.code == 0x06010000
    drive.sdo[0x1A00][0].raw = 0
    for entry, code in (
        (0x50000008, 0x06020000),  # no such object
        (0x60760020, 0x06040041),  # not PDO mappable
        (0x606C0010, 0x06040041),  # another length than the data type's
    ):
        with pytest.raises(SdoAbortedError) as err:
            drive.sdo[0x1A00][1].raw = entry
        assert err.value.code == code, hex(entry)
    entries = (0x60410010, 0x60610008, 0x606C0020, 0x20100008)
    for sub, entry in enumerate(entries, 1):
        drive.sdo[0x1A00][sub].raw = entry
    drive.sdo[0x1A00][5].raw = 0x60770010  # 80 bits with it
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1A00][0].raw = 5
    assert err.value.code == 0x06040042
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1A00][0].raw = 9  # more than the 8 entries
    assert err.value.code == 0x06040042
    drive.sdo[0x1A00][0].raw = 4
    master.frames[0x191] = queue.Queue()
    master.network.subscribe(0x191, master._collector(master.frames[0x191]))
    drive.sdo[0x1800][1].raw = 0xC0000191  # a new CAN-ID while invalid, then valid
    drive.sdo[0x1800][1].raw = 0x40000191
    assert [drive.sdo[0x1A00][k].raw for k in range(5)] == [4, *entries]
    counter = master.sync()
    data = master.get(0x191)
    status, mode, n, echo = struct.unpack("<HbiB", data)
    assert (status, mode, echo) == (master.statusword, 9, counter)
    assert n == drive.sdo[0x606C].raw
    assert master.drain(0x181) == []
    master.nmt(0x82, 1)  # reset communication: the EDS mapping again
    master.wait_for(0x701, b"\x00")
    assert drive.sdo[0x1800][1].raw == 0x40000181
    assert [drive.sdo[0x1A00][k].raw for k in range(4)] == [3, 0x60410010, 0x606C0020, 0x20100008]
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x1019].raw = 100  # only while 0x1006 is 0
    assert err.value.code == 0x08000022


def test_2200_starts_a_cycle(master: Master, inverter: FakeInverter) -> None:
    drive = master.drive
    assert drive.sdo[0x2200].raw == 120_000
    assert inverter.cycle == -1
    drive.sdo[0x2200].raw = 100_000
    assert drive.sdo[0x2200].raw == 100_000
    assert inverter.cycle == 0 and inverter.counters.cycles == 1
    assert inverter.drive.unit.X[0] == pytest.approx(0.1)
    drive.sdo[0x2200].raw = 110_000
    assert inverter.cycle == 1
    with pytest.raises(SdoAbortedError) as err:
        drive.sdo[0x2200].raw = 200_000  # beyond the stroke end x_max = 150 mm
    assert err.value.code == 0x06090030
    assert drive.sdo[0x2200].raw == 110_000
    operational(master)
    _, frames = master.sync_frames()
    x_s, _, _, _ = master.codec.decode_sensor(frames[0x182])
    assert x_s == pytest.approx(0.110, abs=20e-6)


# -- CiA 402 ------------------------------------------------------------------------------------


def test_every_cia402_transition_by_sdo(master: Master, inverter: FakeInverter) -> None:
    m = master
    assert m.statusword == 0x0250
    steps = [
        (0x06, S.READY_TO_SWITCH_ON, 0x0231),  # 2
        (0x07, S.SWITCHED_ON, 0x0233),  # 3
        (0x0F, S.OPERATION_ENABLED, 0x1237),  # 4
        (0x07, S.SWITCHED_ON, None),  # 5
        (0x06, S.READY_TO_SWITCH_ON, None),  # 6
        (0x00, S.SWITCH_ON_DISABLED, 0x0250),  # 7 (disable voltage)
        (0x06, S.READY_TO_SWITCH_ON, None),
        (0x02, S.SWITCH_ON_DISABLED, None),  # 7 (quick stop)
        (0x06, S.READY_TO_SWITCH_ON, None),
        (0x0F, S.OPERATION_ENABLED, None),  # 3 + 4
        (0x06, S.READY_TO_SWITCH_ON, None),  # 8
        (0x0F, S.OPERATION_ENABLED, None),
        (0x00, S.SWITCH_ON_DISABLED, None),  # 9
        (0x06, S.READY_TO_SWITCH_ON, None),
        (0x07, S.SWITCHED_ON, None),
        (0x00, S.SWITCH_ON_DISABLED, None),  # 10 (disable voltage)
        (0x06, S.READY_TO_SWITCH_ON, None),
        (0x07, S.SWITCHED_ON, None),
        (0x02, S.SWITCH_ON_DISABLED, None),  # 10 (quick stop)
        (0x06, S.READY_TO_SWITCH_ON, None),
        (0x07, S.SWITCHED_ON, None),
        (0x0F, S.OPERATION_ENABLED, None),
        (0x02, S.QUICK_STOP_ACTIVE, 0x0217),  # 11
        (0x0F, S.QUICK_STOP_ACTIVE, None),  # 16 needs quick stop option code 5..8
        (0x00, S.SWITCH_ON_DISABLED, None),  # 12 (disable voltage)
        (0x0F, S.SWITCH_ON_DISABLED, None),  # illegal here: ignored
    ]
    for word, state, status in steps:
        assert m.controlword(word) is state, hex(word)
        assert inverter.drive.unit.enabled is (state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE))
        if status is not None:
            assert m.statusword == status
        assert m.drive.sdo[0x6040].raw == word

    # 12 (quick stop completed): the drive stops the pump on SYNCs, then switch on disabled
    operational(master)
    m.controlword(0x06, 0x07, 0x0F, 0x02)
    for _ in range(200):
        _, frames = m.sync_frames()
        if state_from_statusword(m.codec.decode_drive_tpdo1(frames[0x181])[0]) is not (
            S.QUICK_STOP_ACTIVE
        ):
            break
    assert m.state is S.SWITCH_ON_DISABLED

    # 13 + 14: a fault (the drive node leaves OPERATIONAL while enabled), 15: fault reset
    m.controlword(0x06, 0x07, 0x0F)
    m.nmt(0x80, 1)
    assert wait_until(lambda: any(e.code == 0x8100 for e in m.drive.emcy.log))
    assert wait_until(lambda: m.state is S.FAULT)  # fault reaction: no SYNC, own clock
    assert m.statusword == 0x0218
    assert m.controlword(0x0F, 0x06) is S.FAULT  # only a fault reset leaves FAULT
    assert m.controlword(0x80) is S.SWITCH_ON_DISABLED  # rising edge of bit 7
    assert m.controlword(0x80, 0x06) is S.READY_TO_SWITCH_ON


def test_cia402_by_rpdo_and_statusword_in_tpdo1(master: Master, inverter: FakeInverter) -> None:
    operational(master)
    seen = []
    for word in (0x00, 0x06, 0x07, 0x0F, 0x07, 0x0F, 0x02):
        master.setpoint(0.0, word)
        _, frames = master.sync_frames()
        status, _, _ = master.codec.decode_drive_tpdo1(frames[0x181])
        seen.append(state_from_statusword(status))
    assert seen == [
        S.SWITCH_ON_DISABLED,
        S.READY_TO_SWITCH_ON,
        S.SWITCHED_ON,
        S.OPERATION_ENABLED,
        S.SWITCHED_ON,
        S.OPERATION_ENABLED,
        S.QUICK_STOP_ACTIVE,  # the pump was at rest: switch on disabled at this SYNC
    ]
    assert master.state is S.SWITCH_ON_DISABLED


# -- SYNC and setpoints -------------------------------------------------------------------------


def test_sync_gives_three_tpdos_with_the_counter(master: Master, inverter: FakeInverter) -> None:
    operational(master)
    master.enable()
    c = master.codec
    for counter in (1, 2, 3, 239, 240, 1):
        master.sync(counter)
        status, n_p, echo1 = c.decode_drive_tpdo1(master.get(0x181))
        tau, n_demand, echo2 = c.decode_drive_tpdo2(master.get(0x281))
        x_s, p_h, sensor_status, echo3 = c.decode_sensor(master.get(0x182))
        assert echo1 == echo2 == echo3 == counter
        assert status == 0x1237
        assert x_s == pytest.approx(0.120, abs=20e-6)
        assert p_h == pytest.approx(1.0e5, abs=0.5e5)
        assert sensor_status == 0
    assert inverter.counters.syncs == 6
    assert master.drive.sdo[0x2010].raw == 1


def test_setpoints_latched_only_when_enabled(master: Master, inverter: FakeInverter) -> None:
    operational(master)
    assert master.controlword(0x06, 0x07) is S.SWITCHED_ON
    c = master.codec
    target = -1500.0 * RPM
    for k in range(5):
        master.setpoint(target, 0x07, k)
        _, frames = master.sync_frames()
        assert c.decode_drive_tpdo2(frames[0x281])[1] == 0.0  # no speed demand
    assert inverter.drive.latched_cycles == []
    assert inverter.counters.rpdos_ignored == 5

    master.setpoint(target, 0x0F, 5)  # this RPDO enables, and its target is taken
    demands = []
    for k in range(6, 12):
        _, frames = master.sync_frames()
        demands.append(c.decode_drive_tpdo2(frames[0x281])[1])
        master.setpoint(target, 0x0F, k)
    master.barrier()  # the inverter latches after it sent a SYNC's frames: wait for that
    assert len(inverter.drive.latched_cycles) == 6
    # latched at SYNC k, active from SYNC k + D (D = 2), seen in the sample after it
    assert demands[:3] == [0.0, 0.0, 0.0]
    assert demands[3] < 0.0 and demands[-1] < demands[3]  # then the ramp toward the target
    assert master.drive.sdo[0x60FF].raw == round(target / RPM * 100)
    assert master.drive.sdo[0x2011].raw == 11


def test_sync_loss_quick_stop_emcy_fault_and_reset(
    master: Master, start_inverter: Callable[..., FakeInverter]
) -> None:
    inverter = start_inverter(sync_timeout_ms=100.0)
    operational(master)
    master.enable()
    for k in range(60):  # pump running at ~ -1000 rpm
        master.setpoint(-1000.0 * RPM, 0x0F, k)
        master.sync_frames()
    assert inverter.drive.unit.sample().n_p < -500.0 * RPM
    # stop sending SYNC: the watchdog fires without any frame arriving
    assert wait_until(lambda: any(e.code == EMCY_SYNC_LOST for e in master.drive.emcy.log))
    emcy = next(e for e in master.drive.emcy.log if e.code == EMCY_SYNC_LOST)
    assert emcy.register == 0x11  # generic + communication
    cause, ms, last_counter, _ = struct.unpack("<BHBB", emcy.data)
    assert cause == 0x01 and ms >= 100 and last_counter == master.counter
    assert master.state is S.FAULT
    assert master.drive.sdo[0x1001].raw == 0x11
    assert master.drive.sdo[0x603F].raw == EMCY_SYNC_LOST
    assert abs(master.drive.sdo[0x606C].raw) <= 1000  # quick stop ramp: |n_p| <= 10 rpm
    assert not inverter.drive.unit.enabled
    assert inverter.counters.fault_reaction_steps > 10

    master.setpoint(-1000.0 * RPM, 0x0F)  # ignored in FAULT
    assert master.controlword(0x00) is S.FAULT
    assert master.controlword(0x80) is S.SWITCH_ON_DISABLED
    assert wait_until(lambda: master.drive.emcy.log[-1].code == 0x0000)  # error reset
    assert master.drive.sdo[0x1001].raw == 0
    assert master.drive.sdo[0x603F].raw == 0
    master.controlword(0x00)
    master.enable()  # and the drive runs again
    counter, frames = master.sync_frames()
    assert frames[0x181][-1] == counter


def test_malformed_frames_give_emcy_and_warning(master: Master, inverter: FakeInverter) -> None:
    operational(master)
    master.send(0x201, b"\x0f\x00\x00")
    master.send(0x201, b"\x0f\x00\x00")
    assert wait_until(lambda: any(e.code == EMCY_PDO_LENGTH for e in master.drive.emcy.log))
    assert master.statusword & 0x0080  # warning
    master.setpoint(0.0, 0x00)
    master.barrier()
    assert not master.statusword & 0x0080
    master.send(0x080, b"")
    assert wait_until(lambda: any(e.code == EMCY_SYNC_LENGTH for e in master.drive.emcy.log))
    assert [e.code for e in master.drive.emcy.log].count(EMCY_PDO_LENGTH) == 1
    assert inverter.counters.bad_rpdos == 2 and inverter.counters.bad_syncs == 1
    assert master.state is S.SWITCH_ON_DISABLED  # events, not faults


# -- cycles, seeds, record ----------------------------------------------------------------------


def test_hil_cycles_reproduce_the_offline_emulation(
    master: Master,
    start_inverter: Callable[..., FakeInverter],
    machine: Any,
    mold: Any,
    codec: FrameCodec,
) -> None:
    """Cycle i over the bus gives the frames of a fresh DriveEmulation(seed=S + i)."""
    start_inverter(seed=7)
    operational(master)
    master.enable()

    def profile(k: int) -> float:
        return -2500.0 * RPM if k < 40 else -800.0 * RPM

    for cycle in range(2):
        master.drive.sdo[0x2200].raw = 120_000
        offline = DriveEmulation(machine, mold, codec, 0.120, seed=7 + cycle)
        for k in range(80):
            counter = codec.next_sync_counter(k)
            _, frames = master.sync_frames()
            expected = offline.sync(counter)
            assert frames[0x182] == expected.sensor, (cycle, k)
            assert frames[0x281] == expected.drive2, (cycle, k)
            assert frames[0x181][2:] == expected.drive1[2:], (cycle, k)  # after statusword
            setpoint = codec.encode_setpoint(profile(k), 0x0F, counter)
            master.send(0x201, setpoint)
            offline.receive_setpoint(setpoint)
        master.counter = 0
        x_s, _, _, _ = codec.decode_sensor(frames[0x182])
        assert x_s < 0.119  # the screw moved


def test_record_csv(
    master: Master, start_inverter: Callable[..., FakeInverter], tmp_path: Path
) -> None:
    path = tmp_path / "truth.csv"
    inverter = start_inverter(record_path=path)
    operational(master)
    master.drive.sdo[0x2200].raw = 120_000
    master.enable()
    for k in range(10):
        master.sync_frames()
        if k % 2 == 0:
            master.setpoint(-600.0 * RPM, 0x0F, k)
    master.barrier()
    inverter.close()
    with path.open() as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == RECORD_COLUMNS
    body = [dict(zip(RECORD_COLUMNS, r, strict=True)) for r in rows[1:]]
    *body, last = body
    assert (last["event"], last["sync_counter"], last["k"]) == ("exit", "0", "10")
    assert len(body) == 10 and all(r["event"] == "sync" for r in body)
    assert [int(r["k"]) for r in body] == list(range(1, 11))
    assert [int(r["sync_counter"]) for r in body] == list(range(1, 11))
    assert float(body[-1]["t_s"]) == pytest.approx(10e-3)
    latched = [int(r["k"]) for r in body if r["latched"] == "1"]
    assert latched == [2, 4, 6, 8, 10]
    assert latched == inverter.drive.latched_cycles
    assert float(body[1]["n_latched_rpm"]) == pytest.approx(-600.0)
    assert all(r["cycle"] == "0" for r in body)
    assert float(body[0]["x_s_mm"]) == pytest.approx(120.0, abs=1e-3)


def test_the_stop_line_counts_what_the_fault_log_lists(
    master: Master, start_inverter: Callable[..., FakeInverter], tmp_path: Path
) -> None:
    """``N faults injected`` is the number of lines of the fault log; ``1 injection cycle`` the
    0x2200 write (not the 320 SYNCs); ``0 drive faults`` the drive's own (none here)."""
    log = tmp_path / "faults.csv"
    inverter = start_inverter(faults=load_faults("tpdo-loss"), fault_log=log)
    operational(master)
    master.drive.sdo[0x2200].raw = 120_000
    master.enable()
    for k in range(320):  # the plan's faults lie within 0.05..0.301 s of cycle time
        master.sync()
        if k % 40 == 39:
            master.barrier()
    master.barrier()
    inverter.close()
    with log.open() as f:
        injected = len(list(csv.DictReader(f)))
    assert injected > 20  # the burst of 20 lost sensor frames and some single ones
    assert stop_line(inverter) == (
        f"stopped after 320 SYNCs, 0 setpoints, 1 injection cycle, 0 drive faults, "
        f"{injected} faults injected"
    )


def _exit_row(path: Path) -> dict[str, str]:
    """The record's last row, which must be the one written at exit."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    assert rows and rows[-1]["event"] == "exit", rows[-3:]
    assert [r["event"] for r in rows].count("exit") == 1
    return rows[-1]


@pytest.mark.parametrize(
    ("words", "state", "torque"),
    [
        ((), S.OPERATION_ENABLED, True),  # left running: the torque of its speed loop
        ((0x07,), S.SWITCHED_ON, False),  # disable operation: the power stage is off
        ((0x00,), S.SWITCH_ON_DISABLED, False),  # disable voltage
    ],
    ids=["enabled", "switched-on", "disabled"],
)
def test_the_record_ends_with_the_drive_at_exit(
    master: Master,
    start_inverter: Callable[..., FakeInverter],
    tmp_path: Path,
    words: tuple[int, ...],
    state: DriveState,
    torque: bool,
) -> None:
    """The last row: the statusword after the last SDO write, and the torque applied then."""
    path = tmp_path / "plant.csv"
    inverter = start_inverter(record_path=path)
    operational(master)
    master.drive.sdo[0x2200].raw = 120_000
    master.enable()
    for _ in range(20):
        counter, _ = master.sync_frames()
        master.setpoint(-2500.0 * RPM, 0x0F, counter)
    master.barrier()
    assert master.controlword(*words) is state
    inverter.close()
    row = _exit_row(path)
    assert state_from_statusword(int(row["statusword"])) is state
    assert int(row["statusword"]) == inverter.statusword
    assert (row["sync_counter"], row["k"], row["cycle"]) == ("0", "20", "0")
    tau = float(row["tau_el_Nm"])
    if torque:
        assert tau != 0.0 and tau == pytest.approx(inverter.drive.unit.sample().tau_el)
    else:
        assert tau == 0.0 and float(row["n_active_rpm"]) == 0.0


# -- deterministic watchdog with an injected clock (virtual bus, no threads) --------------------


def test_watchdog_with_injected_clock(machine: Any, mold: Any, codec: FrameCodec) -> None:
    bus, probe = _virtual_pair("fi")
    now = [100.0]
    inv = counted(
        FakeInverter(bus, machine, mold, codec=codec, sync_timeout_ms=50.0, clock=lambda: now[0])
    )
    try:
        inv.boot()

        def frame(cob: int, data: bytes) -> None:
            inv.handle(can.Message(arbitration_id=cob, is_extended_id=False, data=data), now[0])

        frame(0x000, bytes([0x01, 0x00]))
        for word in (0x06, 0x07, 0x0F):
            frame(0x201, codec.encode_setpoint(-20.0, word, 0))
        assert inv.state is S.OPERATION_ENABLED
        now[0] += 10.0
        inv.check()
        assert inv.state is S.OPERATION_ENABLED  # armed by the first SYNC, not the enable
        for k in range(1, 40):
            now[0] += 0.001
            frame(0x080, bytes([k]))
            frame(0x201, codec.encode_setpoint(-20.0, 0x0F, k))
            inv.check()
        assert inv.state is S.OPERATION_ENABLED
        now[0] += 0.0495
        inv.check()
        assert inv.state is S.OPERATION_ENABLED
        now[0] += 0.001
        inv.check()  # 50.5 ms after the last SYNC, no frame in between
        assert inv.state is S.FAULT
        assert inv.error_code == EMCY_SYNC_LOST and inv.error_register == 0x11
        emcy = [m for m in iter(lambda: probe.recv(0.0), None) if m.arbitration_id == 0x081]
        assert len(emcy) == 1 and emcy[0].data[:3] == bytes([0x00, 0x87, 0x11])
        assert abs(inv.drive.unit.sample().n_p) <= 10.0 * RPM
    finally:
        inv.close()
        bus.shutdown()
        probe.shutdown()


def _virtual_pair(prefix: str) -> tuple[can.BusABC, can.BusABC]:
    """Two python-can virtual buses on a channel of their own (the inverter's and a peer)."""
    channel = f"{prefix}-{os.getpid()}-{time.monotonic_ns()}"
    return (
        can.Bus(interface="virtual", channel=channel, ignore_config=True),
        can.Bus(interface="virtual", channel=channel, ignore_config=True),
    )


def _write(node: Any, index: int, subindex: int, value: int) -> None:
    """What an SDO download does in the node (write callbacks, then the data store)."""
    obj = node.od[index]
    var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]
    node.local.set_data(index, subindex, var.encode_raw(value), check_writable=True)


def test_pdo_transmission_types_with_injected_clock(
    machine: Any, mold: Any, codec: FrameCodec
) -> None:
    bus, probe = _virtual_pair("fi-pdo")
    now = [10.0]
    inv = counted(
        FakeInverter(bus, machine, mold, codec=codec, sync_timeout_ms=None, clock=lambda: now[0])
    )
    drive, sensor = inv.drive_node, inv.sensor_node

    def frame(cob: int, data: bytes) -> None:
        inv.handle(can.Message(arbitration_id=cob, is_extended_id=False, data=data), now[0])

    def sent() -> list[tuple[int, bytes]]:
        frames = [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: probe.recv(0.0), None)]
        return [(cob, data) for cob, data in frames if cob in (0x181, 0x281, 0x182)]

    try:
        inv.boot()
        # TPDO1: SYNC start value 4, every 3rd SYNC; TPDO2 mapped across both default frames
        # plus an object no frame carries; sensor TPDO1 type 0 (only changed data)
        _write(drive, 0x1800, 1, 0xC0000181)
        _write(drive, 0x1800, 2, 3)
        _write(drive, 0x1800, 6, 4)
        _write(drive, 0x1800, 1, 0x40000181)
        _write(drive, 0x1801, 1, 0xC0000281)
        _write(drive, 0x1A01, 0, 0)
        for sub, entry in enumerate((0x60410010, 0x60770010, 0x10010008, 0x20100008), 1):
            _write(drive, 0x1A01, sub, entry)
        _write(drive, 0x1A01, 0, 4)
        _write(drive, 0x1801, 1, 0x40000281)
        _write(sensor, 0x1800, 2, 0)
        frame(0x000, bytes([0x01, 0x00]))
        sent()
        seen = []
        for counter in range(1, 12):
            frame(0x080, bytes([counter]))
            seen.append(sent())
        tpdo1 = [data[-1] for frames in seen for cob, data in frames if cob == 0x181]
        assert tpdo1 == [4, 7, 10]
        tpdo2 = [data for frames in seen for cob, data in frames if cob == 0x281]
        assert len(tpdo2) == 11
        status, torque, register, echo = struct.unpack("<HhBB", tpdo2[-1])
        assert (status, register, echo) == (inv.statusword, 0, 11)
        assert torque == struct.unpack_from("<h", inv._cycles.frames.drive2)[0]
        sensor_frames = [data for frames in seen for cob, data in frames if cob == 0x182]
        assert len(sensor_frames) == 11  # the echo changes every SYNC
        # event driven with the injected clock: every 10 ms, none faster than the inhibit
        _write(drive, 0x1801, 1, 0xC0000281)
        _write(drive, 0x1801, 2, 254)
        _write(drive, 0x1801, 3, 150)  # 15 ms inhibit > 10 ms timer
        _write(drive, 0x1801, 5, 10)
        _write(drive, 0x1801, 1, 0x40000281)
        _write(sensor, 0x1800, 1, 0xC0000182)  # sensor TPDO off
        for _ in range(100):  # 1 s in 10 ms steps
            now[0] += 0.010
            inv.check()
        events = [data for cob, data in sent() if cob == 0x281]
        assert 45 <= len(events) <= 70  # every 15 ms (the inhibit time): about 66
        assert all(data[-1] == 11 for data in events)  # the last SYNC's values
        # SYNC without counter: the node's own count 1..240 in the echo
        _write(drive, 0x1006, 0, 0)
        _write(drive, 0x1019, 0, 0)
        _write(drive, 0x1800, 1, 0xC0000181)
        _write(drive, 0x1800, 2, 1)
        _write(drive, 0x1800, 6, 0)
        _write(drive, 0x1800, 1, 0x40000181)
        for _ in range(3):
            frame(0x080, b"")
        assert [data[-1] for cob, data in sent() if cob == 0x181] == [1, 2, 3]
        assert inv.counters.bad_syncs == 0
    finally:
        inv.close()
        bus.shutdown()
        probe.shutdown()


# -- one dispatch: handle(msg) and handle_raw, serve on both receive paths ----------------------

STATUSWORD_UPLOAD = bytes([0x40, 0x41, 0x60, 0x00, 0, 0, 0, 0])  # SDO upload of 0x6041


def _std(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, is_extended_id=False, data=data)


def _remote(cob: int) -> can.Message:
    return can.Message(arbitration_id=cob, is_extended_id=False, is_remote_frame=True, dlc=8)


def _download(node: int, index: int, sub: int, value: int, n: int) -> can.Message:
    """An expedited SDO download of ``n`` bytes."""
    head = bytes([0x23 | ((4 - n) << 2), index & 0xFF, index >> 8, sub])
    return _std(0x600 + node, head + value.to_bytes(n, "little") + bytes(4 - n))


def _dispatch_frames(codec: FrameCodec) -> list[tuple[str, can.Message]]:
    """Every kind of frame the dispatch tells apart, labelled."""
    frames = [
        ("nmt start", _std(0x000, bytes([0x01, 0x00]))),
        ("rtr on", _download(1, 0x1800, 1, 0x181, 4)),  # TPDO1 answers remote requests
        *((f"cw {w}", _download(1, 0x6040, 0, w, 2)) for w in (0x06, 0x07, 0x0F)),
    ]
    for k in range(1, 6):
        frames.append((f"sync {k}", _std(0x080, bytes([k]))))
        frames.append((f"rpdo {k}", _std(0x201, codec.encode_setpoint(-20.0, 0x0F, k))))
    frames += [
        ("rtr 0x181", _remote(0x181)),
        ("rtr 0x281", _remote(0x281)),  # COB-ID bit 30 set (default): no answer
        ("extended sync", can.Message(arbitration_id=0x080, is_extended_id=True, data=b"\x06")),
        ("extended sdo", can.Message(arbitration_id=0x601, data=STATUSWORD_UPLOAD)),
        ("error frame", can.Message(arbitration_id=0x080, is_error_frame=True, data=bytes(8))),
        ("sdo upload", _std(0x601, STATUSWORD_UPLOAD)),
        ("nmt stop drive", _std(0x000, bytes([0x02, 0x01]))),
        ("sdo stopped", _std(0x601, STATUSWORD_UPLOAD)),  # STOPPED: no SDO
        ("sync stopped", _std(0x080, bytes([6]))),  # the sensor still answers
        ("nobody's", _std(0x123, bytes(2))),
    ]
    return frames


def _sent(probe: can.BusABC) -> list[tuple[int, bytes, bool]]:
    return [
        (m.arbitration_id, bytes(m.data), m.is_remote_frame)
        for m in iter(lambda: probe.recv(0.0), None)
    ]


def _feed(
    machine: Any, mold: Any, codec: FrameCodec, raw: bool
) -> tuple[dict[str, list[tuple[int, bytes, bool]]], tuple[Any, ...]]:
    """The frames of :func:`_dispatch_frames` into a fresh inverter by ``handle`` or
    ``handle_raw``: what it sent for each, and its state at the end."""
    bus, probe = _virtual_pair("fi-raw")
    now = [50.0]
    inv = counted(
        FakeInverter(bus, machine, mold, codec=codec, sync_timeout_ms=None, clock=lambda: now[0])
    )
    answers = {}
    try:
        inv.boot()
        _sent(probe)  # the boot-ups
        for label, msg in _dispatch_frames(codec):
            now[0] += 0.001
            if raw:
                inv.handle_raw(raw_can_id(msg), msg.data, msg.timestamp, now[0])
            else:
                inv.handle(msg, now[0])
            answers[label] = _sent(probe)
        state = (dataclasses.asdict(inv.counters), inv.state, inv.statusword, inv.drive.k)
    finally:
        inv.close()
        bus.shutdown()
        probe.shutdown()
    return answers, state


def test_raw_dispatch_and_handle_agree(machine: Any, mold: Any, codec: FrameCodec) -> None:
    by_message = _feed(machine, mold, codec, raw=False)
    answers, (counters, state, _, k) = by_raw = _feed(machine, mold, codec, raw=True)
    assert by_raw == by_message  # the same frames answered with the same bytes, the same state
    for label in ("rtr on", "cw 6", "cw 7", "cw 15"):
        assert [(cob, data[0]) for cob, data, _ in answers[label]] == [(0x581, 0x60)]
    for i in range(1, 6):
        sync = answers[f"sync {i}"]
        assert [cob for cob, _, _ in sync] == list(TPDOS)
        assert all(data[-1] == i for _, data, _ in sync)
        assert answers[f"rpdo {i}"] == []
    assert answers["rtr 0x181"] == [answers["sync 5"][0]]  # the last SYNC's TPDO1, as data
    for label in ("rtr 0x281", "extended sync", "extended sdo", "error frame", "nobody's"):
        assert answers[label] == [], label
    ((cob, data, _),) = answers["sdo upload"]
    assert (cob, data[:4]) == (0x581, bytes([0x4B, 0x41, 0x60, 0x00]))
    assert struct.unpack_from("<H", data, 4)[0] == 0x1237
    assert answers["sdo stopped"] == []
    assert [cob for cob, _, _ in answers["sync stopped"]] == [0x182]
    assert (counters["syncs"], counters["rpdos"], counters["sdo_dropped"]) == (6, 5, 1)
    assert counters["bad_syncs"] == 0 and counters["faults"] == 1  # stopped while enabled
    assert state is S.FAULT_REACTION_ACTIVE and k == 6


def test_raw_can_id_and_the_python_can_receive_of_cyclic_io() -> None:
    bus, peer = _virtual_pair("fi-io")
    try:
        send, recv, direct = cyclic_io(bus)
        assert direct is False
        sent = [
            _std(0x080, b"\x05"),
            _remote(0x181),
            can.Message(arbitration_id=0x12345, is_extended_id=True, data=b"\x01"),
            can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)),
        ]
        for msg in sent:
            peer.send(msg)
        got = [recv(1.0) for _ in sent]
        assert [rx[0] for rx in got if rx] == [
            0x080, 0x181 | RAW_RTR_FLAG, 0x12345 | RAW_EFF_FLAG, 0x004 | RAW_ERR_FLAG
        ]  # fmt: skip
        assert [raw_can_id(m) for m in sent] == [rx[0] for rx in got if rx]
        assert got[1] is not None and got[1][1] == 8 and bytes(got[1][2]) == b""  # dlc asked
        assert recv(0.0) is None
        send(0x201, b"\x01\x02")
        back = peer.recv(1.0)
        assert back is not None and back.arbitration_id == 0x201 and not back.is_extended_id
        assert bytes(back.data) == b"\x01\x02"
    finally:
        bus.shutdown()
        peer.shutdown()


def test_serve_on_the_direct_path_answers_sync_rpdo_and_rtr(
    unix_channel: str, master: Master, machine: Any, mold: Any, codec: FrameCodec
) -> None:
    bus = open_bus(load_bus("local"), channel=unix_channel)
    received = []
    recv_raw = bus.recv_raw

    def spy(timeout: float | None = 0.0) -> Any:
        rx = recv_raw(timeout)
        if rx is not None:
            received.append(rx[0])
        return rx

    bus.recv_raw = spy  # still the direct path: only send and recv replaced would leave it
    inverter = counted(FakeInverter(bus, machine, mold, codec=codec, sync_timeout_ms=10_000.0))
    try:
        assert direct_path(bus) is bus
        inverter.start()
        operational(master)
        master.drive.sdo[0x1800][1].raw = 0x181  # TPDO1 answers remote requests
        master.enable()
        counter, frames = master.sync_frames()
        assert all(frames[cob][-1] == counter for cob in TPDOS)
        master.setpoint(-20.0, 0x0F, counter)
        master.barrier()
        assert inverter.counters.rpdos == 1 and inverter.counters.late_rpdos == 0
        master.network.send_message(0x181, b"", remote=True)
        assert master.get(0x181) == frames[0x181]  # the last SYNC's values
        assert 0x181 | RAW_RTR_FLAG in received and 0x080 in received and 0x201 in received
    finally:
        inverter.close()
        bus.shutdown()
    assert inverter.exception is None


def test_serve_through_python_can_answers_sync_and_rtr_and_ignores_error_frames(
    machine: Any, mold: Any, codec: FrameCodec
) -> None:
    bus, probe = _virtual_pair("fi-serve")
    inverter = counted(FakeInverter(bus, machine, mold, codec=codec, sync_timeout_ms=None))

    def answers(cob: int, n: int = 1) -> list[bytes]:
        out: list[bytes] = []
        end = time.monotonic() + WAIT
        while len(out) < n and time.monotonic() < end:
            m = probe.recv(0.05)
            if m is not None and m.arbitration_id == cob:
                out.append(bytes(m.data))
        return out

    try:
        inverter.start()
        probe.send(_std(0x000, bytes([0x01, 0x00])))
        probe.send(_download(1, 0x1800, 1, 0x181, 4))
        assert [d[0] for d in answers(0x581)] == [0x60]
        probe.send(_std(0x080, b"\x07"))
        (tpdo1,) = answers(0x181)
        assert tpdo1[-1] == 7
        probe.send(can.Message(arbitration_id=0x080, is_error_frame=True, data=bytes(8)))
        probe.send(_remote(0x181))
        assert answers(0x181) == [tpdo1]
        probe.send(_std(0x601, STATUSWORD_UPLOAD))  # a barrier: the frames before are handled
        assert len(answers(0x581)) == 1
        assert inverter.counters.syncs == 1 and inverter.counters.bad_syncs == 0
    finally:
        inverter.close()
        bus.shutdown()
        probe.shutdown()
    assert inverter.exception is None


# -- the real process ---------------------------------------------------------------------------


def test_subprocess_runs_and_exits_cleanly_on_sigterm(master: Master, unix_channel: str) -> None:
    cmd = [
        sys.executable, "-m", "immhil.emulator.fake_inverter", "--bus", "local", "--channel",
        unix_channel, "--machine", "default", "--mold", "plate", "--delay-cycles", "2",
        "--seed", "3",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert master.get(0x701, timeout=60.0) == b"\x00", "no boot-up from the subprocess"
        assert master.drive.sdo[0x1018][2].raw == 0x402
        master.sync_counter(240)
        operational(master)
        counter, frames = master.sync_frames()
        assert all(frames[cob][-1] == counter for cob in TPDOS)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
        _, err = proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 143, err  # 128 + SIGTERM
    assert "fake inverter: stopped by SIGTERM after 1 SYNC, " in err
    leftovers = [p for p in Path(unix_channel).iterdir() if p.name.startswith(f"{proc.pid}-")]
    assert leftovers == []  # the bus was shut down (socket file removed)


def test_main_reports_config_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["--machine", "no-such-machine", "--channel", str(tmp_path)]) == 2
    assert "no-such-machine" in capsys.readouterr().err


# the two spellings of the one entry: the same options, the same run, the same exit statuses
SPELLINGS = {
    "python -m immhil.emulator.fake_inverter": (
        sys.executable,
        "-m",
        "immhil.emulator.fake_inverter",
    ),
    "immhil fake-inverter": (sys.executable, "-m", "immhil", "fake-inverter"),
}


def _error_of(r: subprocess.CompletedProcess) -> str:
    """The one error line of a process that did not start (no traceback)."""
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.mark.parametrize("spelling", SPELLINGS)
def test_a_bad_configuration_exits_with_2(spelling: str, tmp_path: Path) -> None:
    r = subprocess.run(
        [*SPELLINGS[spelling], "--machine", "no-such-machine", "--channel", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "no-such-machine" in _error_of(r)


@pytest.mark.parametrize("spelling", SPELLINGS)
def test_a_bus_that_cannot_be_opened_exits_with_4(spelling: str, tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")  # no channel directory can be made below a file
    channel = tmp_path / "file" / "can"
    r = subprocess.run(
        [*SPELLINGS[spelling], "--bus", "local", "--channel", str(channel)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 4, r.stderr
    assert f"channel '{channel}'" in _error_of(r)


@pytest.mark.parametrize("spelling", SPELLINGS)
@pytest.mark.parametrize(
    ("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["sigint", "sigterm"]
)
def test_a_signal_stops_it_with_the_status_of_the_signal(
    spelling: str, sig: signal.Signals, status: int, unix_channel: str
) -> None:
    record = Path(unix_channel) / "plant.csv"
    proc = subprocess.Popen(
        [*SPELLINGS[spelling], "--bus", "local", "--channel", unix_channel, "--faults",
         "tpdo-loss", "--record", str(record)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    bus = can.Bus(interface="immhil_unix", channel=unix_channel)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the boot-up: the signal handlers are installed
            msg = bus.recv(0.2)
            if msg is not None and msg.arbitration_id == 0x701:
                break
        else:
            pytest.fail("no boot-up from the fake inverter")
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        bus.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == status, err
    assert "Traceback" not in err
    assert (
        f"fake inverter: stopped by {sig.name} after 0 SYNCs, 0 setpoints, 0 injection "
        "cycles, 0 drive faults, 0 faults injected"
    ) in out + err
    row = _exit_row(record)  # written on the way out after the signal
    assert state_from_statusword(int(row["statusword"])) is S.SWITCH_ON_DISABLED
    assert float(row["tau_el_Nm"]) == 0.0


def test_serve_handles_the_frames_received_before_the_stop(
    machine: Any, mold: Any, codec: FrameCodec, tmp_path: Path
) -> None:
    """An NMT command that came just before the stop acts before the record's exit row."""
    bus, probe = _virtual_pair("fi-drain")
    path = tmp_path / "plant.csv"
    inv = counted(FakeInverter(bus, machine, mold, codec=codec, record_path=path))
    try:
        probe.send(_std(0x000, bytes([0x01, 0x00])))  # start both nodes
        probe.send(_std(0x000, bytes([0x02, 0x01])))  # stop the drive
        stop = threading.Event()
        stop.set()  # already: serve only boots and handles what was received
        inv.serve(stop)
        assert inv.sensor_node.operational and not inv.drive_node.operational
    finally:
        inv.close()
        bus.shutdown()
        probe.shutdown()
    assert _exit_row(path)["k"] == "0"


def test_heartbeat_follows_the_injected_clock(machine: Any, mold: Any, codec: FrameCodec) -> None:
    bus, probe = _virtual_pair("fi-hb")
    now = [0.0]
    inv = counted(FakeInverter(bus, machine, mold, codec=codec, clock=lambda: now[0]))
    try:
        inv.boot()  # boot-up, then the first heartbeat at once
        for _ in range(100):  # 1 s of fake time in 10 ms steps: 10 more heartbeats
            now[0] += 0.010
            inv.check()
        now[0] += 0.005  # clear of the last due time whatever the rounding
        inv.check()
        frames = [(m.arbitration_id, bytes(m.data)) for m in iter(lambda: probe.recv(0.0), None)]
        node1 = [d for cob, d in frames if cob == 0x701]
        assert node1[0] == b"\x00"
        assert node1[1:] == [b"\x7f"] * 11
        assert [d for cob, d in frames if cob == 0x702] == node1
    finally:
        inv.close()
        bus.shutdown()
        probe.shutdown()


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
