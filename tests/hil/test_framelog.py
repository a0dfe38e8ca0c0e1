"""The frame log is a tap on the bus: complete, in bus order, with direction and channel.

One lockstep HIL run (the short scenario of tests/hil/test_hil.py) with spies on the gateway's two
buses is checked against its ``frames.log``: the gateway's own frames as sent, the whole
service traffic of bring-up and shut-down, every SDO response after its request, every TPDO
after the SYNC it answers. An error frame put on the bus during the run is skipped and counted
by the loop, and logged by the tap. Then ``--frame-log`` (an ``.asc`` read back, a wrong
extension refused), the loop's error-frame path on its own, :class:`RunLogger` with a tap, and
``immhil log --list`` and its warning.
"""

from __future__ import annotations

import csv
import json
import os
import secrets
import shutil
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import can
import pytest
from hilspy import assert_causal_order, spied_lockstep_run

from immhil.bus.busconfig import load_bus, open_bus
from immhil.bus.codec import FrameCodec
from immhil.bus.errframes import is_rx_overrun
from immhil.bus.unixcan import UnixCanBus, channel_directory
from immhil.cli import main
from immhil.config import load_machine, load_scenario
from immhil.gateway.loop import CyclicLoop, LoopOptions
from immhil.gateway.runlog import RunLogger

SCENARIO = "melt-cushion-stiff"  # short (2.5 s of cycle time); uses filling and packing
CODEC = FrameCodec.from_devices()
SDO_REQ = {0x601: 1, 0x602: 2}
SDO_RESP = {0x581: 1, 0x582: 2}
TPDO_IDS = (CODEC.drive_tpdo1_id, CODEC.drive_tpdo2_id, CODEC.sensor_tpdo_id)
INJECT_AT_SYNC = 100  # the error frame goes onto the bus right after this SYNC


def _overrun_frame() -> can.Message:
    """An error frame in SocketCAN form: controller problem, receive buffer overflow."""
    return can.Message(
        arbitration_id=0x004,
        is_error_frame=True,
        is_extended_id=False,
        dlc=8,
        data=bytes([0, 0x01, 0, 0, 0, 0, 0, 0]),
    )


@pytest.fixture(scope="module")
def spied_run(tmp_path_factory):
    """A lockstep run with ``out_dir``; the gateway's buses spied on, an error frame injected
    on the bus right after SYNC number :data:`INJECT_AT_SYNC`."""
    chan = str(tmp_path_factory.mktemp("can"))
    out = tmp_path_factory.mktemp("framelog")
    injector = open_bus(load_bus("local"), channel=chan)
    syncs = [0]

    def after_send(msg: can.Message) -> None:
        if msg.arbitration_id == CODEC.sync_id:
            syncs[0] += 1
            if syncs[0] == INJECT_AT_SYNC:
                injector.send(_overrun_frame())

    try:
        m, spies = spied_lockstep_run(chan, out, SCENARIO, after_send)
    finally:
        injector.shutdown()
    frames = list(can.LogReader(str(out / "frames.log")))
    return {"metrics": m, "out": out, "chan": chan, "frames": frames, "spies": spies}


def test_the_gateways_own_frames_are_logged_as_sent_with_the_channel(spied_run):
    frames, chan = spied_run["frames"], spied_run["chan"]
    cyclic = spied_run["spies"]["cyclic"]
    own = [f for f in frames if f.arbitration_id in (CODEC.sync_id, CODEC.rpdo_id)]
    sent = [(aid, d) for aid, d in cyclic.sent if aid in (CODEC.sync_id, CODEC.rpdo_id)]
    assert [(f.arbitration_id, bytes(f.data)) for f in own] == sent  # all, in order
    assert len(sent) > 2 * spied_run["metrics"]["cycles"]  # the ramp-down included
    assert all(not f.is_rx for f in own), "the gateway's SYNC/RPDO must be marked as sent"
    assert all(f.channel == chan for f in frames if not f.is_error_frame)
    tpdos = [f for f in frames if f.arbitration_id in TPDO_IDS]
    assert tpdos and all(f.is_rx for f in tpdos)  # the fake inverter's: received


def test_the_whole_service_traffic_is_logged_in_order(spied_run):
    frames = spied_run["frames"]
    service = spied_run["spies"]["service"]
    # the NMT start of both nodes, sent by the gateway
    nmt = [f for f in frames if f.arbitration_id == 0x000 and not f.is_error_frame]
    assert [bytes(f.data)[0] for f in nmt if bytes(f.data)[0] == 0x01], "no NMT start logged"
    assert all(not f.is_rx for f in nmt)
    # every SDO request the service bus sent, in the order it sent them, and no other
    requests = [(aid, d) for aid, d in service.sent if aid in SDO_REQ]
    assert len(requests) > 20  # identity, limits, mode, CiA 402 steps, 0x2200, disable
    logged = [(f.arbitration_id, bytes(f.data)) for f in frames if f.arbitration_id in SDO_REQ]
    assert logged == requests
    assert all(not f.is_rx for f in frames if f.arbitration_id in SDO_REQ)
    # every response the gateway got is there, each after its request (one outstanding per
    # node: requests and responses alternate)
    responses = [(aid, d) for aid, d in service.received if aid in SDO_RESP]
    assert len(responses) == len(requests)
    assert [
        (f.arbitration_id, bytes(f.data)) for f in frames if f.arbitration_id in SDO_RESP
    ] == responses
    outstanding = {1: 0, 2: 0}
    for f in frames:
        if f.arbitration_id in SDO_REQ:
            node = SDO_REQ[f.arbitration_id]
            assert outstanding[node] == 0, "a second request before the response"
            outstanding[node] = 1
        elif f.arbitration_id in SDO_RESP:
            node = SDO_RESP[f.arbitration_id]
            assert outstanding[node] == 1, "an SDO response before its request"
            assert f.is_rx
            outstanding[node] = 0
    assert outstanding == {1: 0, 2: 0}
    assert any(f.arbitration_id in (0x701, 0x702) and f.is_rx for f in frames)  # heartbeats


def test_every_tpdo_follows_the_sync_it_answers_and_time_runs_forward(spied_run):
    n_sync = assert_causal_order(spied_run["frames"], CODEC)
    assert n_sync == sum(1 for aid, _ in spied_run["spies"]["cyclic"].sent if aid == 0x080)


def test_an_error_frame_on_the_cyclic_bus_is_skipped_counted_and_logged(spied_run):
    m, out, frames = spied_run["metrics"], spied_run["out"], spied_run["frames"]
    assert m["completed"] and m["safety"]["stop_reason"] is None
    assert m["bus_errors"] == 1
    assert m["safety"]["rejected"]["unknown_id"] == 0  # not mistaken for COB-ID 0x004
    assert m["safety"]["held_cycles"] == 0
    with (out / "events.csv").open() as fh:
        kinds = [row["kind"] for row in csv.DictReader(fh)]
    assert kinds.count("bus:overrun") == 1
    errors = [f for f in frames if f.is_error_frame]
    assert len(errors) == 1  # the injected one: the tap itself lost nothing
    fl = m["frame_log"]
    assert fl["file"] == str(out / "frames.log")
    assert fl["frames"] == len(frames) and fl["error_frames"] == 1
    assert fl.get("rx_lost", 0) == 0
    assert not any(f.arbitration_id == 0x004 for f in frames if not f.is_error_frame)


def test_a_frame_log_in_asc_and_a_wrong_extension(fake_inverter, tmp_path_factory, capsys):
    out = tmp_path_factory.mktemp("asc")
    fake = fake_inverter(mold=load_scenario(SCENARIO).mold, seed=1)
    status = main([
        "run", "--bus", "local", "--channel", fake.channel, "--scenario", SCENARIO,
        "--lockstep", "--no-realtime", "--out", str(out), "--frame-log", "x.asc", "--json",
    ])  # fmt: skip
    captured = capsys.readouterr()
    assert status == 0, captured.err[-2000:]
    m = json.loads(captured.out)
    assert m["frame_log"]["file"] == str(out / "x.asc")
    assert f"wrote {out / 'x.asc'}" in captured.err
    assert not (out / "frames.log").exists()
    with can.ASCReader(str(out / "x.asc")) as reader:
        back = list(reader)
    assert len(back) == m["frame_log"]["frames"]
    syncs = [f for f in back if f.arbitration_id == 0x080]
    assert len(syncs) >= m["cycles"] and all(not f.is_rx for f in syncs)
    assert sum(1 for f in back if f.arbitration_id == 0x601) > 20  # the bring-up's SDO
    ts = [f.timestamp for f in back]
    assert all(a <= b for a, b in zip(ts, ts[1:], strict=False))


@pytest.mark.parametrize("command", ["run", "demo"])
@pytest.mark.parametrize("name", ["x.txt", "sub/x.log", "x"])
def test_a_frame_log_name_that_is_no_log_is_a_usage_error(command, name, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--out", str(tmp_path / "o"), "--frame-log", name])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and repr(name) in lines[0] and ".log, .asc, .blf" in lines[0]
    assert not (tmp_path / "o").exists()  # before any work


def test_the_cli_refuses_a_txt_frame_log_in_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "immhil.cli", "run", "--out", str(tmp_path / "o"),
         "--frame-log", "x.txt"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert [ln for ln in r.stderr.splitlines() if "error:" in ln] == [
        "immhil run: error: argument --frame-log: 'x.txt' is not a frame log file name: give "
        "a plain file name (no directory) ending in .log, .asc, .blf, e.g. --frame-log "
        "frames.asc"
    ]
    # without --out the frame log goes to the run's new directory
    # (tests/hil/test_run_dirs.py::test_without_out_a_run_gets_a_new_directory_and_says_which)


# -- the loop's error-frame path on its own ------------------------------------------------------


class _ScriptedBus:
    """A cyclic bus that delivers a fixed list of frames, then nothing."""

    def __init__(self, frames: list[can.Message]) -> None:
        self.frames = list(frames)
        self.sent: list[can.Message] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.frames.pop(0) if self.frames else None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)


def test_the_loop_skips_and_counts_an_error_frame_among_the_tpdos():
    machine = load_machine("default")
    sc = load_scenario(SCENARIO)
    counter = 7

    def frame(aid: int, data: bytes) -> can.Message:  # stamped as a bus stamps: now
        return can.Message(
            arbitration_id=aid, data=data, is_extended_id=False, timestamp=time.time()
        )

    other = can.Message(
        arbitration_id=0x004, is_error_frame=True, dlc=8, data=bytes([0x10, 0, 0, 0, 0, 0, 0, 0])
    )
    bus = _ScriptedBus([
        _overrun_frame(),
        frame(CODEC.drive_tpdo1_id, CODEC.encode_drive_tpdo1(0x0027, 0.0, counter)),
        other,
        frame(CODEC.drive_tpdo2_id, CODEC.encode_drive_tpdo2(1.0, 0.0, counter)),
        frame(CODEC.sensor_tpdo_id, CODEC.encode_sensor(0.05, 30e5, 0, counter)),
    ])  # fmt: skip
    loop = CyclicLoop(
        bus, CODEC, machine, sc, SimpleNamespace(name="stub", phase=None, logic=None),
        LoopOptions(lockstep=True, lockstep_timeout_s=0.5),
    )  # fmt: skip
    loop.monitor.begin_cycle(3, counter)
    t_sent = loop.clock.now()
    t_rx = loop._receive(3, t_sent)
    assert t_rx > t_sent  # the set completed despite the error frames in between
    assert loop.stats.bus_errors == 2 and loop.stats.frames_received == 3
    assert loop.monitor.counters.rejected["unknown_id"] == 0
    kinds = [e.kind for e in loop.monitor.events]
    assert kinds == ["bus:overrun", "bus:error"]
    m, _ = loop.monitor.measurement(3)
    assert m is not None and m.fresh
    assert is_rx_overrun(_overrun_frame()) and not is_rx_overrun(other)
    assert not is_rx_overrun(frame(0x004, bytes([0, 1])))  # a data frame with id 0x004


# -- RunLogger with a tap -----------------------------------------------------------------------


def test_run_logger_writes_what_its_tap_receives_and_closes_it(unix_channel, tmp_path):
    sender = UnixCanBus(unix_channel)
    try:
        tap = UnixCanBus(unix_channel)
        logger = RunLogger(tmp_path, "bus.log", tap=tap)
        sent = [
            can.Message(arbitration_id=0x100 + i, data=bytes([i]), is_extended_id=False)
            for i in range(6)
        ]
        for i, msg in enumerate(sent):
            sender.send(msg)
            if i == 2:
                sender.send(_overrun_frame())
        logger.close()
        logger.close()  # idempotent
    finally:
        sender.shutdown()
    with pytest.raises(can.CanError):
        tap.recv(0)  # the logger shut its tap down
    back = list(can.LogReader(str(tmp_path / "bus.log")))
    data = [(f.arbitration_id, bytes(f.data)) for f in back if not f.is_error_frame]
    assert data == [(m.arbitration_id, bytes(m.data)) for m in sent]
    assert [f.is_error_frame for f in back].index(True) == 3  # where it was on the bus
    assert all(f.channel == unix_channel for f in back if not f.is_error_frame)
    assert logger.summary() == {
        "file": str(tmp_path / "bus.log"), "frames": 7, "error_frames": 1,
        "rx_overruns": 0, "rx_lost": 0,
    }  # fmt: skip
    assert (tmp_path / "events.csv").read_text().startswith("cycle,kind,detail")


def test_run_logger_without_a_tap_writes_no_frame_log(tmp_path):
    logger = RunLogger(tmp_path)
    logger.close()
    assert logger.frames_path is None and logger.summary() is None
    assert not list(tmp_path.glob("frames.*"))
    assert (tmp_path / "cycles.csv").exists() and (tmp_path / "events.csv").exists()


def test_run_logger_refuses_a_frame_log_name_and_shuts_its_tap(unix_channel, tmp_path):
    from immhil.errors import ConfigError

    tap = UnixCanBus(unix_channel)
    with pytest.raises(ConfigError, match="x.txt"):
        RunLogger(tmp_path, "x.txt", tap=tap)
    with pytest.raises(can.CanError):
        tap.recv(0)


# -- immhil log --------------------------------------------------------------------------------


def test_immhil_log_lists_live_channels_and_warns_when_alone(tmp_path, capsys):
    name = f"immhil-test-{os.getpid()}-{secrets.token_hex(4)}"
    bus = UnixCanBus(name)  # a named channel: listed while a bus is on it
    try:
        assert main(["log", "--bus", "local", "--list", "--json"]) == 0
        listed = json.loads(capsys.readouterr().out)
        assert listed["interface"] == "immhil_unix" and name in listed["channels"]
        bus.shutdown()
        assert main(["log", "--bus", "local", "--list", "--json"]) == 0
        assert name not in json.loads(capsys.readouterr().out)["channels"]
    finally:
        bus.shutdown()
        shutil.rmtree(channel_directory(name), ignore_errors=True)
    # nobody on the channel: a warning, and it records anyway
    chan = str(tmp_path / "empty")
    log_file = tmp_path / "bus.log"
    args = ["log", "--bus", "local", "--channel", chan, "--duration", "0.2", str(log_file)]
    assert main(args) == 0
    err_lines = capsys.readouterr()
    warnings = [ln for ln in err_lines.err.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and "nobody is on channel" in warnings[0] and chan in warnings[0]
    assert "logged 0 frames" in err_lines.out and log_file.exists()


def test_immhil_log_counts_error_frames_and_does_not_warn_with_a_peer(tmp_path, capsys):
    chan = str(tmp_path / "can")
    peer = UnixCanBus(chan)
    log_file = tmp_path / "bus.log"
    try:

        def send_soon() -> None:
            t_end = time.monotonic() + 30.0
            while not peer.peers and time.monotonic() < t_end:  # until the logger is there
                time.sleep(0.01)
            peer.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            peer.send(_overrun_frame())

        th = threading.Thread(target=send_soon)
        th.start()
        status = main(["log", "--bus", "local", "--channel", chan, "--duration", "1.0",
                       str(log_file)])  # fmt: skip
        th.join()
    finally:
        peer.shutdown()
    assert status == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    assert f"logged 2 frames (1 error frames: receiver overrun) to {log_file}" in captured.out
    back = list(can.LogReader(str(log_file)))
    assert [f.is_error_frame for f in back] == [False, True]


def test_immhil_log_needs_a_file_unless_list(capsys):
    assert main(["log", "--bus", "local"]) == 2
    assert "give the output log file" in capsys.readouterr().err


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
