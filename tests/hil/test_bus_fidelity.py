"""The socket transport is one CAN bus for every listener, seen by tools nobody here wrote.

During one lockstep HIL run (fake-inverter process, gateway, MPC) three ``python -m
can.logger`` processes record the bus, as a commissioning engineer would start them, and one
listener in this process reads it with a small buffer. They must record:

- the same frames in the same order with the same timestamps (two loggers), which hold the
  gateway's frame log (its tap) as one contiguous stretch;
- exactly the frames the gateway sent and received (spied on its two buses) plus the drive's
  other service traffic, in an order where every TPDO follows the SYNC it echoes and every SDO
  response its request;
- a logger that is stopped (SIGSTOP) for 100 ms with a 64-frame buffer: one overrun error frame
  at the gap, the order intact on both sides of it; the listener here, which stops reading for
  600 SYNCs with a 1024-frame buffer, counts the frames it lost (``rx_lost``), and the count is
  the size of its gap.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import can
import pytest
from hilspy import assert_causal_order, spied_lockstep_run
from tooling import start_can_logger

from immhil.bus.codec import FrameCodec
from immhil.bus.unixcan import UnixCanBus

SCENARIO = "melt-cushion-stiff"  # short: 2.5 s of cycle time, filling and packing
CODEC = FrameCodec.from_devices()
TPDO_IDS = (CODEC.drive_tpdo1_id, CODEC.drive_tpdo2_id, CODEC.sensor_tpdo_id)
SDO_REQ = {0x601: 1, 0x602: 2}
SDO_RESP = {0x581: 1, 0x582: 2}
PAUSE_AT_SYNC = 400  # the slow listeners stop after this SYNC: the logger for 100 ms, ...
PAUSE_SYNCS = 600  # ... the listener here for this many SYNCs (>= 5 frames each)
SMALL_BUFFER = 64  # the logger's buffer
HERE_BUFFER = 1024  # the listener's: deep enough for a busy machine, far less than the pause


@pytest.fixture(scope="module")
def listened(tmp_path_factory):
    chan = str(tmp_path_factory.mktemp("can"))
    out = tmp_path_factory.mktemp("fidelity")
    loggers = {
        "a": start_can_logger(chan, out / "a.log"),
        "b": start_can_logger(chan, out / "b.log"),
        "slow": start_can_logger(
            chan, out / "slow.log", "--bus-kwargs", f"rx_buffer_frames={SMALL_BUFFER}"
        ),
    }
    here = UnixCanBus(chan, rx_buffer_frames=HERE_BUFFER)
    paused = threading.Event()
    here_frames: list[can.Message] = []
    done = threading.Event()

    def read_here() -> None:
        while not done.is_set():
            if paused.is_set():
                time.sleep(0.005)  # not reading until PAUSE_SYNCS more SYNCs went out
                continue
            msg = here.recv(0.05)
            if msg is not None:
                here_frames.append(msg)

    reader = threading.Thread(target=read_here, daemon=True)
    reader.start()
    n_sync = [0]

    def after_send(msg: can.Message) -> None:
        if msg.arbitration_id == CODEC.sync_id:
            n_sync[0] += 1
            if n_sync[0] == PAUSE_AT_SYNC:
                slow = loggers["slow"]
                os.kill(slow.pid, signal.SIGSTOP)
                paused.set()
                threading.Timer(0.1, os.kill, (slow.pid, signal.SIGCONT)).start()
            elif n_sync[0] == PAUSE_AT_SYNC + PAUSE_SYNCS:
                paused.clear()

    try:
        m, spies = spied_lockstep_run(chan, out / "run", SCENARIO, after_send)
        time.sleep(0.5)  # the loggers read the last frames
    finally:
        for p in loggers.values():
            os.kill(p.pid, signal.SIGCONT)
            p.send_signal(signal.SIGINT)
        killed = []
        for name, p in loggers.items():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                killed.append(name)
        done.set()
        reader.join(5)
        here.shutdown()
    assert not killed, f"can.logger {killed} ignored SIGINT and was killed: its log is cut short"
    logs = {k: list(can.LogReader(str(out / f"{k}.log"))) for k in loggers}
    return {
        "metrics": m, "logs": logs, "tap": list(can.LogReader(str(out / "run" / "frames.log"))),
        "spies": spies, "here": here_frames, "here_bus": here, "syncs": n_sync[0],
    }  # fmt: skip


def _key(f: can.Message) -> tuple:
    return (f.arbitration_id, bytes(f.data), f.is_error_frame, round(f.timestamp, 6))


def test_two_loggers_record_the_same_sequence(listened):
    a, b = listened["logs"]["a"], listened["logs"]["b"]
    assert listened["metrics"]["completed"]
    assert len(a) > 5 * listened["metrics"]["cycles"]
    assert [_key(f) for f in a] == [_key(f) for f in b]
    assert not any(f.is_error_frame for f in a), "a logger that keeps up loses nothing"


def test_the_gateways_frame_log_is_a_stretch_of_what_a_third_party_logger_saw(listened):
    a = [_key(f) for f in listened["logs"]["a"]]
    tap = [_key(f) for f in listened["tap"]]
    start = a.index(tap[0])
    assert a[start : start + len(tap)] == tap


def test_the_logger_holds_exactly_the_gateways_frames_plus_the_service_traffic(listened):
    a = listened["logs"]["a"]
    spies = listened["spies"]
    sent_by_gateway = spies["cyclic"].sent + spies["service"].sent
    gateway_ids = {aid for aid, _ in sent_by_gateway}
    logged = [(f.arbitration_id, bytes(f.data)) for f in a if f.arbitration_id in gateway_ids]
    # the ids the gateway sends (SYNC, RPDO, NMT, SDO requests) come from nobody else, so
    # the logger's frames with those ids are exactly the gateway's, in the order sent per bus
    assert sorted(logged) == sorted(sent_by_gateway)
    for spy in spies.values():
        ids = {aid for aid, _ in spy.sent}
        assert [x for x in logged if x[0] in ids] == spy.sent
    assert sum(1 for aid, _ in logged if aid == CODEC.sync_id) == listened["syncs"]
    # every TPDO the gateway received is in the logger's log, in the same order; the ones the
    # logger has beyond them answer the ramp-down's last SYNCs, which the gateway does not read
    got = [x for x in spies["cyclic"].received if x[0] in TPDO_IDS]
    seen = [(f.arbitration_id, bytes(f.data)) for f in a if f.arbitration_id in TPDO_IDS]
    assert len(got) >= 3 * listened["metrics"]["cycles"]
    assert seen[: len(got)] == got and len(seen) - len(got) <= 3 * 50
    kinds = {f.arbitration_id for f in a} - gateway_ids - set(TPDO_IDS)
    assert {0x581, 0x582, 0x701, 0x702} <= kinds  # SDO responses and heartbeats


def test_tpdos_follow_their_sync_and_sdo_responses_their_request(listened):
    assert assert_causal_order(listened["logs"]["a"], CODEC) == listened["syncs"]


def _pieces(seq: list[tuple], ref: list[tuple]) -> list[tuple[int, int]]:
    """``seq`` as contiguous stretches ``ref[i:j]``: their (i, j), in order."""
    out: list[tuple[int, int]] = []
    pos = {k: i for i, k in enumerate(ref)}  # keys are unique: each carries a timestamp
    for k in seq:
        i = pos[k]
        if out and out[-1][1] == i:
            out[-1] = (out[-1][0], i + 1)
        else:
            out.append((i, i + 1))
    return out


def _gaps(msgs: list[can.Message], ref: list[tuple]) -> tuple[list[int], list[int], bool]:
    """Where the error frames sit in ``msgs``, the size of each gap between two stretches in
    the bus order ``ref``, and whether the last gap is at the end (frames lost after the last
    one received, then nothing more); asserts that between the gaps the frames are contiguous
    stretches of ``ref`` and that every gap has its error frame, exactly where it is."""
    errors = [i for i, f in enumerate(msgs) if f.is_error_frame]
    frames = [_key(f) for f in msgs if not f.is_error_frame]
    pieces = _pieces(frames, ref)
    at_end = bool(errors) and errors[-1] == len(msgs) - 1
    assert len(pieces) == len(errors) + 1 - at_end, "every gap has its error frame, no other"
    sizes = [nxt[0] - cur[1] for cur, nxt in zip(pieces, pieces[1:], strict=False)]
    assert all(n > 0 for n in sizes), "frames lost in a gap, none repeated or reordered"
    if at_end:
        assert pieces[-1][1] < len(ref), "frames lost at the end"
    ends = [cur[1] - cur[0] for cur in pieces]
    assert errors == [sum(ends[: g + 1]) + g for g in range(len(errors))]
    return errors, sizes, at_end


def test_a_paused_logger_gets_an_overrun_error_frame_and_its_order_is_intact(listened):
    """The 100 ms stop overruns a 64-frame buffer; a busy 2-core machine may add gaps of its
    own, which must be reported the same way."""
    a = [_key(f) for f in listened["logs"]["a"]]
    errors, _, _ = _gaps(listened["logs"]["slow"], a)
    assert errors, "the pause must overrun the small buffer"


def test_a_paused_listener_counts_exactly_the_frames_it_lost(listened):
    a = [_key(f) for f in listened["logs"]["a"]]
    here, bus = listened["here"], listened["here_bus"]
    errors, sizes, at_end = _gaps(here, a)
    assert errors and all(
        here[i].arbitration_id == 0x004 and here[i].data[1] == 0x01 for i in errors
    )
    assert not at_end, "it read on to the end of the run"
    assert bus.rx_overruns == len(errors)
    assert bus.rx_lost == sum(sizes)


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
